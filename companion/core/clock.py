"""The vehicle's clock against the companion's. Pure: the caller passes both intervals.

A sample's interval comes from the vehicle's clock (time_boot_ms); its arrival interval
from the companion's monotonic clock. They agree, over a window, up to the link's
jitter, at the rate the vehicle's clock is expected to run against the companion's:
1 for a real autopilot, S for `lpvftc sitl --speed S`; a lockstep simulator has no such
rate (the vehicle waits for each command), so there the check is off (rate None).

    watch(state, sample_dt_s, arrival_dt_s, rate, tolerance) -> (state, dt_s, change)

keeps the sums of both intervals over the last WINDOW samples. Once the window is full,
the measured rate r = sum(sample) / sum(arrival) outside rate (1 +- tolerance) is a
disagreement (it ends inside rate (1 +- tolerance / 2)): the vehicle's clock runs fast or slow (or the samples are stamped
wrongly, 0.9 s apart while they arrive at 100 Hz). While it lasts, the step integrates
over the sample's interval rescaled to the arrival clock, dt = sample_dt rate / r, so
that the estimator and the integrators do not wind up on a clock that is not time;
`change` is the line to say (on entering and on leaving the disagreement), else "".
"""
from __future__ import annotations

from dataclasses import dataclass

WINDOW = 100                 # samples (1 s at 100 Hz)


@dataclass(frozen=True)
class ClockWatch:
    samples: tuple = ()      # the last WINDOW sample intervals, s (vehicle clock)
    arrivals: tuple = ()     # the last WINDOW arrival intervals, s (companion clock)
    disagree: bool = False
    measured_rate: float = 1.0
    episodes: int = 0        # disagreements entered so far


def watch(state: ClockWatch, sample_dt_s: float, arrival_dt_s: float, rate: float | None,
          tolerance: float) -> tuple[ClockWatch, float, str]:
    """(new state, the interval the step integrates over, the change to say or "")."""
    if rate is None or not (sample_dt_s > 0.0) or not (arrival_dt_s >= 0.0):
        return state, sample_dt_s, ""
    samples = (state.samples + (sample_dt_s,))[-WINDOW:]
    arrivals = (state.arrivals + (arrival_dt_s,))[-WINDOW:]
    total_arrival = sum(arrivals)
    if len(samples) < WINDOW or total_arrival <= 0.0:
        return ClockWatch(samples, arrivals, state.disagree, state.measured_rate,
                          state.episodes), sample_dt_s, ""
    measured = sum(samples) / total_arrival
    # hysteresis: a disagreement ends only inside half the tolerance
    bound = tolerance / 2.0 if state.disagree else tolerance
    disagree = abs(measured / rate - 1.0) > bound
    change = ""
    episodes = state.episodes
    if disagree and not state.disagree:
        episodes += 1
        change = (f"vehicle clock runs at {measured / rate:.3g}x the expected rate against "
                  f"the companion's (tolerance {tolerance:g}): integrating over intervals "
                  "rescaled to the arrival clock")
    elif state.disagree and not disagree:
        change = f"vehicle clock agrees again ({measured / rate:.3g}x the expected rate)"
    dt = sample_dt_s * rate / measured if disagree else sample_dt_s
    return ClockWatch(samples, arrivals, disagree, measured, episodes), dt, change

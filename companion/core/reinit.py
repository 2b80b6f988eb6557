"""When the controller state starts again, and which command a step regresses on: the
one rule of the live companion and of log replay (so that a replayed companion log
re-initialises where the live companion did, and its estimates are the live ones).

State: the controller state before a sample (None before the first, or after the shell
dropped it: an autopilot restart), the vehicle time of the previous sample, s.
Input: the sample (`control.Measurement`), whether the shell has its own reason to start
again (`again`: the live companion's stale link, a wall-clock judgement; in replay, the
live companion's logged "reinit" at this sample), and what the shell knows of the
command that drove the motors over the period ending at the sample (`Applied`, PWM).
Output (`Start`): the state the step starts from, the interval it takes, s (the nominal
one after a re-initialisation), and whether the state is new and whether it carried
what still holds from before.

Rule: the state starts again at the first sample, after a gap in the sample time line
(`link.telemetry.sample_interval`: time going back, or over MAX_SAMPLE_GAP_S) and when
the shell says so. It carries the state from before
(`control.initial_state(..., carry=...)`: the announced mass, the fault estimate and the
detection) whichever way the time line went: a vehicle clock that wraps (time_boot_ms
at 2^32 ms) or goes back is a new time line of the same vehicle, not a new vehicle
(the shell keeps its mission clock going and rejoins, companion.apps.companion). The motor-lag
model starts from the applied command when the vehicle reported it (not from a command
of our own, which the failsafe may have overridden), else from the hover trim.
"""
from __future__ import annotations

import math
from typing import NamedTuple, Sequence

from .control import ControllerParams, ControllerState, Measurement, initial_state

N_MOTORS = 4


class Applied(NamedTuple):
    """The command that drove the motors over the period ending at a sample, as far as
    the shell knows it."""
    u_pwm: list[float] | None   # (4,) PWM; None: the shell has none (the step then
                                # assumes its own last command); NaN entries: unknown
    reported: bool              # the vehicle's report of it (ACTUATOR_CONTROL_TARGET
                                # matched to the sample, a SITL log's /applied, an
                                # autopilot's logged motor outputs), not a command the
                                # companion sent

    @property
    def known(self) -> bool:
        """All four PWM values are known (finite)."""
        return self.u_pwm is not None and all(map(math.isfinite, self.u_pwm))


NOT_KNOWN = Applied(None, False)
NO_INPUT = (math.nan,) * N_MOTORS       # what a step regresses on when its input is unknown


def reported(applied_norm: Sequence[float] | None, pwm_max: float) -> Applied:
    """The vehicle's report matched to the sample (`TelemetryAssembler.applied_norm`,
    normalised controls in [0, 1]) as PWM = control * pwm_max; NOT_KNOWN without one."""
    if applied_norm is None:
        return NOT_KNOWN
    return Applied([v * pwm_max for v in applied_norm], True)


def regressor_input(a: Applied) -> list[float] | tuple[float, ...] | None:
    """The `u_applied` a step regresses on: the command when all four are known; None
    when the shell has none (the step assumes its own last command, as live without a
    report); NO_INPUT (all NaN) when it has one that is partly unknown (a log's motor
    outputs with holes): the step then estimates nothing from the input."""
    if a.u_pwm is None:
        return None
    return a.u_pwm if a.known else NO_INPUT


def lag_start(a: Applied) -> list[float] | None:
    """What the motor-lag model starts from at a re-initialisation: the reported applied
    command when known, else None (the hover trim)."""
    return a.u_pwm if a.reported and a.known else None


class Start(NamedTuple):
    state: ControllerState      # the state the step starts from
    dt_s: float                 # the interval the step takes, s
    new: bool                   # the state was (re-)initialised at this sample
    carried: bool               # ... keeping what still holds from the state before


def start_step(state: ControllerState | None, meas: Measurement, last_t_s: float,
               dt_s: float | None, p: ControllerParams, dt_nom_s: float, again: bool,
               applied: Applied) -> Start:
    """The state and interval of the step at `meas` (see the module docstring). `dt_s`:
    the interval since the sample at `last_t_s` by the shell's sample-interval rule
    (`link.telemetry.sample_interval`), None where that rule says start again."""
    if state is not None and dt_s is not None and not again:
        return Start(state, dt_s, False, False)
    carry = state
    new = initial_state(p, meas, carry=carry, u_applied=lag_start(applied))
    return Start(new, dt_nom_s, True, carry is not None)

"""The controller kinds as data: one `ControllerSpec` per kind in CONTROLLER_SPECS says
what the kind does, and the control step (companion.core.control) reads only these
fields, never the name.

Adding a controller: one row in CONTROLLER_SPECS, plus the code of whatever is new
about it (a new field here and the branch of the step that reads it). The names the
command line offers (`CONTROLLERS`) follow from the table.

The distinctions the step makes:
- scheduled: the trim follows the mass the controller believes and the allocation
  (and the Kalman filter's B) the effectiveness it believes (voltage-derived, times
  the fault estimate). Not scheduled: the trim of the mass announced at start and a
  healthy allocation (the paper's baseline).
- schedules_gain: the gain is the vertex interpolation K(delta) of (51)-(54) at that
  belief (the fault estimate joins it once a fault is detected). Otherwise the fixed
  healthy gain K_b: the Riccati (LQR) gain of the design weights at the healthy vertex
  and nominal mass, recorded in the gain file ("baseline").
- smooth_switching: after the detection the gain moves from the one in use to the
  scheduled one by (50); without it, it switches at once.
- estimates_faults: runs the observer (16)-(17) and the adaptive law (25)-(29), detects
  a fault from the estimate (band and dwell time), and schedules on it.
- sliding_mode: the adaptive law keeps the finite-time term of R(t) (29); without it,
  the paper's comparison law.
- reads_truth: believes the plant's truth (OracleTruth: fault, mass, voltage) instead of
  any estimate, unclipped (not projected on the estimator's [eff_min, 1]), and
  "detects" at the instant the truth departs from the healthy announced vehicle (an
  upper bound on what estimation can give).
- voltage_comp: ArduPilot's whole compensation chain from the battery voltage
  (1/lift_max in the mixer, then lift_max and 1/v in the output stage:
  companion.core.voltage).
Outside the step, `in_all` says whether `--controller all` flies the kind (the paper's
comparison set), and `reads_truth` that a kind cannot run from a link or a log
(LINK_CONTROLLERS are the others).
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ControllerSpec:
    name: str
    summary: str
    scheduled: bool          # trim and allocation follow the belief; else healthy, announced
    schedules_gain: bool     # K(delta) at the belief; else the fixed LQR gain K_b
    smooth_switching: bool   # (50) after the detection; else the gain switches at once
    estimates_faults: bool   # observer (16)-(17) and adaptive law (25)-(29)
    sliding_mode: bool       # R(t)'s finite-time term in (29)
    reads_truth: bool        # schedules on the plant's truth (OracleTruth)
    voltage_comp: bool       # ArduPilot's voltage compensation of the command
    in_all: bool = True      # flown by `--controller all` (the paper's comparison set)

    def __post_init__(self):
        if self.sliding_mode and not self.estimates_faults:
            raise ValueError(f"{self.name}: sliding_mode needs estimates_faults")
        if self.reads_truth and (self.estimates_faults or not self.scheduled):
            raise ValueError(f"{self.name}: reads_truth is a scheduled kind without an "
                             "estimator")
        if self.estimates_faults and not self.scheduled:
            raise ValueError(f"{self.name}: an estimate is only used by a scheduled kind")
        if self.schedules_gain and not self.scheduled:
            raise ValueError(f"{self.name}: schedules_gain needs scheduled (a belief)")
        if self.smooth_switching and not self.schedules_gain:
            raise ValueError(f"{self.name}: smooth_switching needs schedules_gain")


CONTROLLER_SPECS: tuple[ControllerSpec, ...] = (
    ControllerSpec("baseline", "fixed healthy LQR gain K_b and trim, no estimation (the "
                   "paper's comparison)", scheduled=False, schedules_gain=False,
                   smooth_switching=False, estimates_faults=False, sliding_mode=False,
                   reads_truth=False, voltage_comp=False),
    ControllerSpec("voltage-comp", "baseline with ArduPilot's voltage compensation chain "
                   "(lift_max and the voltage ratio)", scheduled=False, schedules_gain=False,
                   smooth_switching=False, estimates_faults=False, sliding_mode=False,
                   reads_truth=False, voltage_comp=True),
    ControllerSpec("alloc-only", "baseline's fixed gain K_b with lpv's estimator, "
                   "estimate-driven trim and allocation: no gain schedule", scheduled=True,
                   schedules_gain=False, smooth_switching=False, estimates_faults=True,
                   sliding_mode=True, reads_truth=False, voltage_comp=False),
    ControllerSpec("lpv", "the paper's method: scheduled on voltage, mass and the fault "
                   "estimate, with smooth switching (50)", scheduled=True, schedules_gain=True,
                   smooth_switching=True, estimates_faults=True, sliding_mode=True,
                   reads_truth=False, voltage_comp=False),
    ControllerSpec("lpv-nosm", "lpv with the adaptive law without the sliding-mode term "
                   "R(t)", scheduled=True, schedules_gain=True, smooth_switching=True,
                   estimates_faults=True, sliding_mode=False, reads_truth=False,
                   voltage_comp=False, in_all=False),
    ControllerSpec("oracle", "lpv given the true fault, mass and voltage the instant they "
                   "change, unclipped, the gain switched at once", scheduled=True,
                   schedules_gain=True, smooth_switching=False, estimates_faults=False,
                   sliding_mode=False, reads_truth=True, voltage_comp=False),
)

SPECS_BY_NAME: dict[str, ControllerSpec] = {s.name: s for s in CONTROLLER_SPECS}
CONTROLLERS: tuple[str, ...] = tuple(SPECS_BY_NAME)
# The kinds `--controller all` flies, in the table's order.
ALL_CONTROLLERS: tuple[str, ...] = tuple(s.name for s in CONTROLLER_SPECS if s.in_all)
# The kinds that can run from a log or a live link: those that need no plant truth.
LINK_CONTROLLERS: tuple[str, ...] = tuple(s.name for s in CONTROLLER_SPECS
                                          if not s.reads_truth)


def controller_spec(name: str) -> ControllerSpec:
    """The spec of controller `name`; ValueError naming the choices for another."""
    spec = SPECS_BY_NAME.get(name)
    if spec is None:
        raise ValueError(f"unknown controller '{name}' (choose from {', '.join(CONTROLLERS)})")
    return spec

"""Failure detection of a flown run: the one judge of "did it survive". Pure.

A run has failed, from the first control period on which any of these holds:
    non-finite state      the plant state is not finite;
    tip-over              tilt (the angle between body up and world up, acos(cos phi
                          cos theta)) beyond `max_tilt_rad` in the air, or a touchdown
                          with tilt beyond `touchdown_tilt_rad` (the plant's ground rests
                          the vehicle level, so a tip-over at contact is judged on the
                          state just before it);
    hard touchdown        a touchdown with a sink rate above `touchdown_speed_m_s`;
    forced landing        a touchdown while the reference is more than `ground_ref_m`
                          above the ground, or resting on the ground for longer than
                          `ground_grace_s` while the reference is (a take-off that never
                          happens, a landing that stays);
    spin                  |yaw rate| above `max_yaw_rate_rad_s`, unless the controller
                          has declared yaw given up (then spinning is its stated choice);
    fly-away              position error beyond `fly_away_m`.

`step` is called once per control period with the plant states at its start and end;
it returns the new monitor state and the failure's name ('' while the run survives).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from companion.core.config import spec

_X, _Y, _Z, _VZ, _PHI, _THETA, _R = 0, 2, 4, 5, 6, 8, 11

FAILURES = ("non-finite state", "tip-over", "hard touchdown", "forced landing", "spin",
            "fly-away")


@dataclass(frozen=True)
class FailureLimits:
    """The optional [failure] table of a scenario; the defaults below hold without it."""
    max_tilt_rad: float = spec("rad", 0.1, 3.2, doc="tilt in the air counted as a tip-over")
    touchdown_tilt_rad: float = spec("rad", 0.05, 3.2,
                                     doc="tilt at ground contact counted as a tip-over")
    touchdown_speed_m_s: float = spec("m/s", 0.1, 50.0, doc="sink rate of a hard touchdown")
    ground_ref_m: float = spec("m", 0.01, 100.0,
                               doc="reference height above which ground contact fails")
    ground_grace_s: float = spec("s", 0.0, 600.0,
                                 doc="time on the ground allowed with the reference above")
    max_yaw_rate_rad_s: float = spec("rad/s", 0.1, 1e4, doc="yaw rate of a spin")
    fly_away_m: float = spec("m", 0.1, 1e5, doc="position error of a fly-away")


DEFAULT_LIMITS = FailureLimits(max_tilt_rad=1.2, touchdown_tilt_rad=0.5,
                               touchdown_speed_m_s=2.0, ground_ref_m=0.2,
                               ground_grace_s=3.0, max_yaw_rate_rad_s=20.0, fly_away_m=10.0)


@dataclass(frozen=True)
class MonitorState:
    """ground_since_s: when the vehicle came to rest with the reference above the
    ground (NaN when it is not in that situation)."""
    ground_since_s: float = math.nan


def tilt_rad(phi: float, theta: float) -> float:
    """Angle between the body z axis and the world z axis, rad in [0, pi]."""
    return math.acos(max(-1.0, min(1.0, math.cos(phi) * math.cos(theta))))


def _resting(s) -> bool:
    return float(s[_Z]) <= 0.0 and float(s[_VZ]) == 0.0


def step(state: MonitorState, t_s: float, s_before, s_after, ref_pos,
         limits: FailureLimits = DEFAULT_LIMITS, yaw_given_up: bool = False
         ) -> tuple[MonitorState, str]:
    """Judge the control period that took the plant from s_before to s_after (states
    of at least 12 entries, paper frame) with ref_pos (3,) the reference at its start."""
    x = [float(v) for v in s_after[:12]]
    if not all(math.isfinite(v) for v in x):
        return state, "non-finite state"
    ref_z = float(ref_pos[2])
    touchdown = float(s_before[_Z]) > 0.0 and _resting(s_after)
    if touchdown:
        if tilt_rad(float(s_before[_PHI]), float(s_before[_THETA])) > limits.touchdown_tilt_rad:
            return state, "tip-over"
        if float(s_before[_VZ]) < -limits.touchdown_speed_m_s:
            return state, "hard touchdown"
        if ref_z > limits.ground_ref_m:
            return state, "forced landing"
    if tilt_rad(x[_PHI], x[_THETA]) > limits.max_tilt_rad:
        return state, "tip-over"
    if not yaw_given_up and abs(x[_R]) > limits.max_yaw_rate_rad_s:
        return state, "spin"
    err = math.dist((x[_X], x[_Y], x[_Z]), (float(v) for v in ref_pos))
    if err > limits.fly_away_m:
        return state, "fly-away"
    if _resting(s_after) and ref_z > limits.ground_ref_m:
        since = state.ground_since_s if math.isfinite(state.ground_since_s) else t_s
        if t_s - since > limits.ground_grace_s:
            return MonitorState(since), "forced landing"
        return MonitorState(since), ""
    return MonitorState(), ""


def held_error_ise(err_last_m2: float, t_fail_s: float, horizon_s: float) -> float:
    """ISE added by holding the squared position error at failure to the horizon: a
    failed run is scored over the full horizon, never better for stopping early."""
    return float(err_last_m2) * max(0.0, float(horizon_s) - float(t_fail_s))

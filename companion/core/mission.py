"""The reference the companion flies: piecewise-linear waypoints (paper frame).

Input: a TOML file with one or more [[waypoint]] tables {t_s (s), pos_m [x, y, z] (m,
paper frame: x north, y west, z up), yaw_rad}. A scenario file is also a mission file:
its [[waypoint]] tables are read and its other sections are left to the simulator.
Output: `reference_at(waypoints, t)` -> (pos_m (3,), vel_m_s (3,), yaw_rad).
"""
from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .config import ConfigError, load_table, read_toml, spec

MAX_TIME_S = 1e6


@dataclass(frozen=True)
class Waypoint:
    """One [[waypoint]] table (paper frame)."""
    t_s: float = spec("s", 0.0, MAX_TIME_S)
    pos_m: tuple[float, ...] = spec("m", -1000.0, 1000.0, n=3)
    yaw_rad: float = spec("rad", -2.0 * math.pi, 2.0 * math.pi)


def parse_waypoints(tables, where: str) -> tuple[Waypoint, ...]:
    if not isinstance(tables, list) or not tables:
        raise ConfigError(f"{where}: expected one or more [[waypoint]] tables")
    wps = tuple(load_table(Waypoint, t, f"{where}: waypoint[{i}]") for i, t in enumerate(tables))
    for i in range(1, len(wps)):
        if not wps[i].t_s > wps[i - 1].t_s:
            raise ConfigError(f"{where}: waypoint[{i}].t_s must be later than waypoint[{i - 1}]")
    return wps


def load_mission(path: Path) -> tuple[Waypoint, ...]:
    doc = read_toml(Path(path))
    if "waypoint" not in doc:
        raise ConfigError(f"{path}: no [[waypoint]] tables")
    return parse_waypoints(doc["waypoint"], str(path))


def reference_at(wps: tuple[Waypoint, ...], t: float):
    """(pos_m (3,), vel_m_s (3,), yaw_rad) at time t: piecewise linear through the
    waypoints; vel is the slope of the segment containing t (the one starting at t at a
    waypoint time), zero before the first and from the last waypoint on."""
    times = [w.t_s for w in wps]
    k = bisect.bisect_right(times, t) - 1      # wps[k].t_s <= t < wps[k+1].t_s
    if k < 0:
        w = wps[0]
        return np.array(w.pos_m), np.zeros(3), w.yaw_rad
    if k >= len(wps) - 1:
        w = wps[-1]
        return np.array(w.pos_m), np.zeros(3), w.yaw_rad
    a, b = wps[k], wps[k + 1]
    span = b.t_s - a.t_s
    frac = (t - a.t_s) / span
    pa, pb = np.array(a.pos_m), np.array(b.pos_m)
    return pa + frac * (pb - pa), (pb - pa) / span, a.yaw_rad + frac * (b.yaw_rad - a.yaw_rad)


# Rejoining the mission after a re-initialisation: the setpoint starts where the vehicle
# is, moving as it moves (the failsafe levels it but lets it drift), and joins the
# mission's reference smoothly; the duration keeps the mean speed of the move near the
# mission's own pace (its moves are ~1.5 m in 4 s) and the deceleration from the drift
# (4 |dv| / T at the start of a cubic) under REJOIN_ACC_M_S2.
REJOIN_SPEED_M_S = 0.4
REJOIN_ACC_M_S2 = 1.0
REJOIN_MIN_S = 1.0



def rejoin_duration(start_pos_m, start_vel_m_s, ref_pos_m, ref_vel_m_s) -> float:
    """Seconds to rejoin the reference from (start_pos_m, start_vel_m_s) (paper frame)."""
    d = float(np.linalg.norm(np.asarray(ref_pos_m, dtype=float) - np.asarray(start_pos_m)))
    dv = float(np.linalg.norm(np.asarray(ref_vel_m_s, dtype=float) - np.asarray(start_vel_m_s)))
    return max(REJOIN_MIN_S, d / REJOIN_SPEED_M_S, 4.0 * dv / REJOIN_ACC_M_S2)


def rejoin_setpoint(ref, start, t_s: float):
    """The setpoint while rejoining the mission: (pos_m (3,), vel_m_s (3,), yaw_rad).

    ref = (pos, vel, yaw) of the mission at t_s; start = (t0_s, dur_s, e0 (3,), de0 (3,),
    e_yaw0): the offsets from the mission's reference at t0, position e0 = p0 - ref_pos
    (m), velocity de0 = v0 - ref_vel (m/s), yaw e_yaw0 (rad, wrapped). The offset decays
    along the cubic Hermite curve with e(0) = e0, e'(0) = de0, e(T) = e'(T) = 0:
        e(tau) = h00(tau) e0 + h10(tau) T de0,   tau = (t - t0) / T in [0, 1],
        h00 = 2 tau^3 - 3 tau^2 + 1,   h10 = tau^3 - 2 tau^2 + tau,
    pos = ref_pos + e, vel = ref_vel + e'; the yaw offset decays as h00 (the setpoint has
    no yaw rate). From tau >= 1 on it is ref itself. Pure."""
    pos, vel, yaw = ref
    t0, dur, e0, de0, e_yaw0 = start
    tau = (t_s - t0) / dur
    if tau >= 1.0:
        return pos, vel, yaw
    tau = max(tau, 0.0)
    h00 = (2.0 * tau - 3.0) * tau * tau + 1.0
    h10 = ((tau - 2.0) * tau + 1.0) * tau
    dh00 = (6.0 * tau - 6.0) * tau / dur
    dh10 = (3.0 * tau - 4.0) * tau + 1.0
    e0 = np.asarray(e0, dtype=float)
    de0 = np.asarray(de0, dtype=float)
    return (np.asarray(pos, dtype=float) + h00 * e0 + h10 * dur * de0,
            np.asarray(vel, dtype=float) + dh00 * e0 + dh10 * de0,
            yaw + h00 * e_yaw0)

"""The reference the companion flies: piecewise-linear waypoints (paper frame).

Input: a TOML file with one or more [[waypoint]] tables {t_s (s), pos_m [x, y, z] (m,
paper frame: x north, y west, z up), yaw_rad}. A scenario file is also a mission file:
its [[waypoint]] tables are read and its other sections are left to the simulator.
Output: `reference_at(waypoints, t)` -> (pos_m (3,), vel_m_s (3,), yaw_rad), a bisection
over the waypoint times kept with the mission (`Waypoints`), so a step costs the same
for 10 or 100,000 waypoints.

A mission is refused (ConfigError naming the segment and the limit) unless every
segment is feasible for the airframe (`check_feasible`, its FlightLimits): the speed
of each segment within max_speed_m_s, and the change of reference velocity at each
waypoint (the reference is held before the first and after the last) reached within
half of the shorter segment beside it at max_accel_m_s2. Sections other than
[[waypoint]] and the simulator's own (SIMULATOR_SECTIONS) are refused.
"""
from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .config import (DEFAULT_FLIGHT_LIMITS, ConfigError, FlightLimits, check_sections,
                     load_table, read_toml, spec)

MAX_TIME_S = 1e6
# The sections a scenario file adds for the simulator (sitl.sim.scenario_config checks
# their contents); a mission file may hold them beside its [[waypoint]] tables.
SIMULATOR_SECTIONS = ("scenario", "noise", "battery", "fault", "payload", "plant", "failure")


@dataclass(frozen=True)
class Waypoint:
    """One [[waypoint]] table (paper frame)."""
    t_s: float = spec("s", 0.0, MAX_TIME_S)
    pos_m: tuple[float, ...] = spec("m", -1000.0, 1000.0, n=3)
    yaw_rad: float = spec("rad", -2.0 * math.pi, 2.0 * math.pi)


class Waypoints(tuple):
    """The waypoints of a mission (a tuple of Waypoint) with their times, kept once for
    the lookup of `reference_at`."""

    def __new__(cls, wps):
        obj = super().__new__(cls, wps)
        obj.times = [w.t_s for w in obj]
        return obj


def parse_waypoints(tables, where: str,
                    limits: FlightLimits | None = DEFAULT_FLIGHT_LIMITS) -> Waypoints:
    """The [[waypoint]] tables, checked key by key, in time order and, unless limits is
    None, feasible for the airframe (`check_feasible`)."""
    if not isinstance(tables, list) or not tables:
        raise ConfigError(f"{where}: expected one or more [[waypoint]] tables")
    wps = Waypoints(load_table(Waypoint, t, f"{where}: waypoint[{i}]")
                    for i, t in enumerate(tables))
    for i in range(1, len(wps)):
        if not wps[i].t_s > wps[i - 1].t_s:
            raise ConfigError(f"{where}: waypoint[{i}].t_s must be later than waypoint[{i - 1}]")
    if limits is not None:
        check_feasible(wps, limits, where)
    return wps


def check_feasible(wps, limits: FlightLimits, where: str) -> None:
    """ConfigError naming the first segment or waypoint the airframe cannot fly: a
    segment faster than max_speed_m_s, or a velocity change at a waypoint larger than
    max_accel_m_s2 times half the shorter segment beside it."""
    vel = [np.zeros(3)]
    spans = [math.inf]
    for i in range(1, len(wps)):
        a, b = wps[i - 1], wps[i]
        span = b.t_s - a.t_s
        v = (np.array(b.pos_m) - np.array(a.pos_m)) / span
        speed = float(np.linalg.norm(v))
        if speed > limits.max_speed_m_s:
            raise ConfigError(f"{where}: segment waypoint[{i - 1}] -> waypoint[{i}] needs "
                              f"{speed:.3g} m/s, beyond the airframe's max_speed_m_s = "
                              f"{limits.max_speed_m_s:g} m/s")
        vel.append(v)
        spans.append(span)
    vel.append(np.zeros(3))
    spans.append(math.inf)
    for k in range(len(wps)):
        window = 0.5 * min(spans[k], spans[k + 1])
        if not math.isfinite(window):
            continue                                   # a one-waypoint mission
        acc = float(np.linalg.norm(vel[k + 1] - vel[k])) / window
        if acc > limits.max_accel_m_s2:
            raise ConfigError(f"{where}: waypoint[{k}] changes the reference velocity at "
                              f"{acc:.3g} m/s^2, beyond the airframe's max_accel_m_s2 = "
                              f"{limits.max_accel_m_s2:g} m/s^2")


def load_mission(path: Path, limits: FlightLimits | None = DEFAULT_FLIGHT_LIMITS
                 ) -> Waypoints:
    """The mission of a TOML file (a scenario file is one too); limits: the airframe's."""
    doc = read_toml(Path(path))
    if "waypoint" not in doc:
        raise ConfigError(f"{path}: no [[waypoint]] tables")
    check_sections(doc, Path(path), ("waypoint",), SIMULATOR_SECTIONS)
    return parse_waypoints(doc["waypoint"], str(path), limits)


def reference_at(wps, t: float):
    """(pos_m (3,), vel_m_s (3,), yaw_rad) at time t: piecewise linear through the
    waypoints; vel is the slope of the segment containing t (the one starting at t at a
    waypoint time), zero before the first and from the last waypoint on. With a
    `Waypoints` the times are not rebuilt (a bisection, whatever the length)."""
    times = getattr(wps, "times", None)
    if times is None:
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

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

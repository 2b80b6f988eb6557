"""ULog reader (PX4), with pyulog (imported only for a ULog).

Shell code (owns the file). t_s = ULog timestamp (us) relative to the header's start
timestamp, in s. Topics used (instance 0): vehicle_attitude (q, and the rates of
vehicle_angular_velocity: the latest sample at or before each attitude sample, at most
ULOG_RATE_MAX_AGE_S old, else NaN) -> ATTITUDE; vehicle_local_position (xy_valid and
z_valid) -> LOCAL_POSITION_NED; battery_status voltage_v -> BATTERY_STATUS;
actuator_outputs -> MOTORS; logged messages -> STATUSTEXT. Every other topic is counted
as ignored (``name[i]`` for instance i > 0).

actuator_outputs are taken as us when any finite value of the mapped channels exceeds 2
(PX4 writes us, 900 when disarmed, in SITL and on PWM outputs); otherwise as normalised
values, [0, 1] as they are, or [-1, 1] (old PX4 mixers) mapped to [0, 1] when any value
is negative.

A cut last message is one bad message and one `Damage` (pyulog stops silently there);
pyulog's corrupt-data flag is one more bad message.
"""
from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace
from typing import Iterator

import numpy as np

from companion.link.battery import battery_voltages_mv

from .records import (Clock, Damage, LogError, Record, SourceStats,
                      bump, euler_zyx_from_quat, normalise_pwm, text, voltage_out_of_range)

FORMAT = "ulog"
ULOG_MAGIC = b"ULog\x01\x12\x35"
ULOG_RATE_MAX_AGE_S = 0.1       # vehicle_angular_velocity older than this -> NaN rates
ULOG_EPOCH_US = 10**15          # ULog timestamps above this (31 years) are Unix time


def sniff(head: bytes, file_size: int) -> bool:
    return head.startswith(ULOG_MAGIC)


def _cut_bytes(path: Path) -> int:
    """Bytes of an incomplete last message of a ULog (0 if it ends on a message
    boundary): walks the [uint16 size][uint8 type][payload] messages after the 16-byte
    header (pyulog stops silently at a cut message)."""
    with path.open("rb") as fh:
        data = fh.read()
    pos, n = 16, len(data)
    while pos + 3 <= n:
        end = pos + 3 + int.from_bytes(data[pos:pos + 2], "little")
        if end > n:
            break
        pos = end
    return n - pos


def _topic(ulog, name: str):
    return next((d for d in ulog.data_list if d.name == name and d.multi_id == 0), None)


class _Items:
    """What is read from one ULog: the records by time, (timestamp_us, topic order,
    sample index, Record), and the names of the topics used."""

    def __init__(self, ulog, stats: SourceStats, vehicle: tuple[int, int]):
        self.ulog, self.stats, self.vehicle = ulog, stats, vehicle
        self.t0_us = int(ulog.start_timestamp)
        self.items: list[tuple[int, int, int, Record]] = []
        self.used_names: set[str] = set()

    def t_of(self, ts_us) -> float:
        return (int(ts_us) - self.t0_us) / 1e6

    def topic(self, name: str):
        t = _topic(self.ulog, name)
        if t is not None:
            self.used_names.add(t.name)
        return t

    def add(self, ts_us, order: int, k: int, kind: str, data: SimpleNamespace) -> None:
        self.items.append((int(ts_us), order, int(k),
                           Record(self.t_of(ts_us), self.vehicle, kind, data)))


def _rates(it: _Items, ts: np.ndarray) -> np.ndarray:
    """(N, 3) body rates for the attitude samples at ts: the latest
    vehicle_angular_velocity sample at or before each (causal, as live), NaN where none
    is at most ULOG_RATE_MAX_AGE_S old."""
    stats, notes = it.stats, it.stats.notes
    rates = np.full((len(ts), 3), np.nan)
    av = it.topic("vehicle_angular_velocity")
    if av is None:
        notes.append("no vehicle_angular_velocity: ATTITUDE rates are NaN")
        return rates
    av_ts = av.data["timestamp"].astype(np.int64)
    av_xyz = np.stack([av.data[f"xyz[{i}]"] for i in range(3)], axis=-1).astype(float)
    j = np.searchsorted(av_ts, ts, side="right") - 1
    ok = (j >= 0)
    ok[ok] &= (ts[ok] - av_ts[j[ok]]) <= ULOG_RATE_MAX_AGE_S * 1e6
    rates[ok] = av_xyz[j[ok]]
    stats.messages_used[av.name] = int(np.unique(j[ok]).size)
    bump(stats.ignored, av.name, len(av_ts) - stats.messages_used[av.name])
    if (~ok).any():
        notes.append(f"{int((~ok).sum())} ATTITUDE samples without a "
                     f"vehicle_angular_velocity sample in the "
                     f"{ULOG_RATE_MAX_AGE_S:g} s before: rates NaN")
    return rates


def _attitude(it: _Items) -> None:
    """vehicle_attitude -> ATTITUDE."""
    att = it.topic("vehicle_attitude")
    if att is None:
        it.stats.notes.append("no vehicle_attitude topic: no ATTITUDE")
        return
    d = att.data
    ts = d["timestamp"].astype(np.int64)
    q = np.stack([d[f"q[{i}]"] for i in range(4)], axis=-1).astype(float)
    roll, pitch, yaw = euler_zyx_from_quat(q)
    if "rollspeed" in d:            # PX4 before v1.9 logged the rates here
        rates = np.stack([d["rollspeed"], d["pitchspeed"], d["yawspeed"]],
                         axis=-1).astype(float)
    else:
        rates = _rates(it, ts)
    for k in range(len(ts)):
        it.add(ts[k], 0, k, "ATTITUDE", SimpleNamespace(
            time_boot_ms=int(ts[k]) // 1000, roll=float(roll[k]), pitch=float(pitch[k]),
            yaw=float(yaw[k]), rollspeed=float(rates[k, 0]), pitchspeed=float(rates[k, 1]),
            yawspeed=float(rates[k, 2])))
    it.stats.messages_used[att.name] = len(ts)


def _local_position(it: _Items) -> None:
    """vehicle_local_position -> LOCAL_POSITION_NED (position valid only)."""
    lp = it.topic("vehicle_local_position")
    if lp is None:
        return
    d = lp.data
    ts = d["timestamp"].astype(np.int64)
    pos = np.stack([d["x"], d["y"], d["z"]], axis=-1).astype(float)
    vel = np.stack([d["vx"], d["vy"], d["vz"]], axis=-1).astype(float)
    valid = np.ones(len(ts), bool)
    for f in ("xy_valid", "z_valid"):
        if f in d:
            valid &= d[f].astype(bool)
    if "v_xy_valid" in d:
        vel[~d["v_xy_valid"].astype(bool), 0:2] = np.nan
    if "v_z_valid" in d:
        vel[~d["v_z_valid"].astype(bool), 2] = np.nan
    for k in np.flatnonzero(valid):
        it.add(ts[k], 1, k, "LOCAL_POSITION_NED", SimpleNamespace(
            time_boot_ms=int(ts[k]) // 1000, x=float(pos[k, 0]), y=float(pos[k, 1]),
            z=float(pos[k, 2]), vx=float(vel[k, 0]), vy=float(vel[k, 1]),
            vz=float(vel[k, 2])))
    stats = it.stats
    stats.messages_used[lp.name] = int(valid.sum())
    if (~valid).any():
        stats.ignored[f"{lp.name} (xy or z not valid)"] = int((~valid).sum())
        stats.notes.append(f"{int((~valid).sum())} vehicle_local_position samples skipped: "
                           "xy_valid or z_valid false")


def _battery(it: _Items) -> None:
    """battery_status -> BATTERY_STATUS."""
    bat = it.topic("battery_status")
    if bat is None:
        return
    d = bat.data
    key = "voltage_v" if "voltage_v" in d else "voltage_filtered_v"
    ts = d["timestamp"].astype(np.int64)
    for k in range(len(ts)):
        v = float(d[key][k])
        if voltage_out_of_range(v):
            it.stats.voltage_out_of_range += 1
        it.add(ts[k], 2, k, "BATTERY_STATUS",
               SimpleNamespace(voltages=battery_voltages_mv(v)))
    it.stats.messages_used[bat.name] = len(ts)
    if key != "voltage_v":
        it.stats.notes.append("battery_status has no voltage_v: voltage_filtered_v used")


def _motors(it: _Items, pwm_range_us, motor_map) -> None:
    """actuator_outputs -> MOTORS (units judged as the module doc says)."""
    ao = it.topic("actuator_outputs")
    if ao is None:
        return
    d, notes = ao.data, it.stats.notes
    ts = d["timestamp"].astype(np.int64)
    raw = np.stack([d[f"output[{ch - 1}]"] for ch in motor_map], axis=-1).astype(float)
    finite = raw[np.isfinite(raw)]
    if finite.size and np.max(np.abs(finite)) > 2.0:
        norm = normalise_pwm(raw, pwm_range_us)
        notes.append(f"actuator_outputs taken as PWM us, mapped from "
                     f"{pwm_range_us[0]:g}-{pwm_range_us[1]:g} us to [0, 1] (range in "
                     f"the log {finite.min():g}-{finite.max():g})")
    elif finite.size and finite.min() < 0.0:
        norm = np.clip((raw + 1.0) / 2.0, 0.0, 1.0)
        notes.append("actuator_outputs taken as normalised [-1, 1], mapped to [0, 1]")
    else:
        norm = np.clip(raw, 0.0, 1.0)
        notes.append("actuator_outputs taken as normalised [0, 1]")
    for k in range(len(ts)):
        it.add(ts[k], 3, k, "MOTORS", SimpleNamespace(
            norm=tuple(float(x) for x in norm[k]), raw=tuple(float(x) for x in raw[k])))
    it.stats.messages_used[ao.name] = len(ts)
    it.stats.has_motor_outputs = len(ts) > 0


def _texts_and_counts(it: _Items) -> None:
    """logged messages -> STATUSTEXT; every other topic counted as ignored."""
    ulog, stats = it.ulog, it.stats
    logged = list(ulog.logged_messages)
    for k, m in enumerate(logged):
        it.add(m.timestamp, 4, k, "STATUSTEXT", SimpleNamespace(text=text(m.message)))
    if logged:
        stats.messages_used["logged_messages"] = len(logged)
    tagged = sum(len(v) for v in getattr(ulog, "logged_messages_tagged", {}).values())
    if tagged:
        stats.ignored["logged_messages_tagged"] = tagged
    for dset in ulog.data_list:
        n = len(dset.data["timestamp"])
        stats.messages_total += n
        if dset.name in it.used_names and dset.multi_id == 0:
            continue
        bump(stats.ignored, dset.name if dset.multi_id == 0
             else f"{dset.name}[{dset.multi_id}]", n)
    stats.messages_total += len(logged) + tagged


def _notes(it: _Items, path: Path) -> None:
    ulog, stats, notes, items, t0_us = it.ulog, it.stats, it.stats.notes, it.items, it.t0_us
    if items and items[0][0] < t0_us:
        notes.append(f"{sum(1 for x in items if x[0] < t0_us)} samples stamped before the "
                     "log start: t_s clamped to 0")
    if items and t0_us > ULOG_EPOCH_US:
        notes.append("ULog clock is Unix time (SITL): time_boot_ms = timestamp // 1000 is "
                     f"{t0_us // 1000} ms at the start, beyond MAVLink's uint32")
    cut = _cut_bytes(path)
    if cut:
        stats.messages_total += 1
        stats.messages_bad += 1
        notes.append(f"file ends inside a message ({cut} bytes left): truncated, counted as "
                     "one bad message")
        last = max((x[3].t_s for x in items), default=-math.inf)
        stats.damage.append(Damage(max(last, 0.0), math.inf,
                                   f"file ends inside a message ({cut} bytes left)", {}))
    if ulog.file_corruption:
        stats.messages_bad += 1
        notes.append("pyulog found corrupt data (skipped; counted once: pyulog gives no count)")
    if ulog.dropouts:
        notes.append(f"{len(ulog.dropouts)} logging dropouts, "
                     f"{sum(x.duration for x in ulog.dropouts)} ms in all")


def _parse(path: Path):
    try:
        from pyulog import ULog
    except ImportError:
        raise LogError(f"{path}: reading a ULog needs the pyulog package "
                       "(pip install pyulog)") from None
    try:
        return ULog(str(path))
    except OSError as exc:
        raise LogError(f"{path}: {exc.strerror or exc}") from None
    except Exception as exc:            # noqa: BLE001
        # pyulog raises whatever its parser hits on a damaged header (struct.error,
        # IndexError, ValueError, UnicodeDecodeError...)
        raise LogError(f"{path}: cannot parse ULog ({type(exc).__name__}: "
                       f"{str(exc).splitlines()[0] if str(exc) else ''})") from None


def open_source(path: Path, vehicle, pwm_range_us, motor_map):
    """(lazy record iterator, stats) of a ULog (read whole by pyulog here)."""
    ulog = _parse(path)
    vehicle = (1, 1) if vehicle is None else vehicle
    stats = SourceStats(format=FORMAT, vehicle=vehicle)
    it = _Items(ulog, stats, vehicle)
    _attitude(it)
    _local_position(it)
    _battery(it)
    _motors(it, pwm_range_us, motor_map)
    _texts_and_counts(it)
    it.items.sort(key=lambda x: x[:3])
    _notes(it, path)
    items = it.items

    def records() -> Iterator[Record]:
        clock = Clock(relative=False)
        for _, _, _, rec in items:
            t = clock(max(rec.t_s, 0.0))
            yield rec if t == rec.t_s else Record(t, rec.src, rec.kind, rec.data)
        stats.duration_s = clock.duration_s

    return records(), stats


__all__ = ["FORMAT", "ULOG_MAGIC", "open_source", "sniff"]

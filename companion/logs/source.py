"""Log sources for replay: one uniform, time-ordered stream of `Record`s from a log file.

Shell code (owns files, knows wire formats and units). Three formats, told apart by
their content, not by the file name:

- MCAP (magic ``\\x89MCAP0\\r\\n``): this project's logs. The companion's: topics
  ``/mavlink/<TYPE>`` hold the vehicle's MAVLink messages as JSON dicts (null = NaN),
  ``/command`` holds ``u_pwm`` (4 motor PWM values in [0, 0.05]) and ``time_usec``. The
  SITL's (sitl/vehicle/app.py): ``/measurement`` {t_s, x_paper_noisy (12, paper frame),
  voltage_v}, what the vehicle sent the companion, becomes LOCAL_POSITION_NED, ATTITUDE
  (NED / FRD through companion.link.frames, time_boot_ms = round(1000 t_s)) and BATTERY_STATUS
  (mV) at every step; ``/applied`` {t_s, u_pwm, controls, source}, the command the
  vehicle applied over the period ending at t_s (what an autopilot's actuator-output
  log holds), becomes MOTORS (norm = controls, raw = u_pwm as PWM in [0, 0.05]).
  ``/truth`` (the plant's ground truth) is never read. The other topics (``/estimate``,
  ``/truth``, ``/events``, ``/stats``, ``/config``) are counted as ignored.
  t_s = the MCAP log_time (s), as written (not made relative).
- tlog (a sequence of [8-byte big-endian timestamp, us][MAVLink 1 or 2 frame]): the
  records are framed here and only the vehicle's messages replay converts are decoded
  (`_tlog_events`): those whose fields are all numbers to the values pymavlink's decode
  gives, by its own definitions (struct format, field order, zero-extension of a
  truncated payload: `_value_decoders`), the others by pymavlink; damage goes to
  pymavlink's own reader, so that every count is pymavlink's. t_s = tlog timestamp (s)
  relative to the first valid message.
- ULog (magic ``ULog\\x01\\x12\\x35``), read with pyulog (imported only for a ULog).
  t_s = ULog timestamp (us) relative to the header's start timestamp, in s.

Output: `open_log(path)` returns ``(records, stats)``; ``records`` is a lazy iterator of
`Record(t_s, src, kind, data)`, t_s non-decreasing (a step back of the log clock is
clamped and counted in the notes). ``data`` is a SimpleNamespace holding exactly the
fields listed in `KIND_FIELDS`, named and scaled as the MAVLink fields that
`link.TelemetryAssembler` reads (rad, rad/s, m, m/s, mV, FRD body, NED earth).

Kinds and where they come from:

=================== ======================================= ==========================
kind                tlog / own MCAP (/mavlink/<TYPE>)        ULog
=================== ======================================= ==========================
ATTITUDE            ATTITUDE                                 vehicle_attitude q + rates
LOCAL_POSITION_NED  LOCAL_POSITION_NED; GLOBAL_POSITION_INT  vehicle_local_position
                    while no real one for 1 s (see below)    (xy_valid and z_valid)
BATTERY_STATUS      BATTERY_STATUS                           battery_status voltage_v
SYS_STATUS          SYS_STATUS                               --
NAMED_VALUE_FLOAT   NAMED_VALUE_FLOAT                        --
HEARTBEAT           HEARTBEAT                                --
MOTORS              SERVO_OUTPUT_RAW (port 0)                actuator_outputs
COMMAND             /command (MCAP only)                     --
RESTART             time_boot_ms went back (autopilot restarted)
REINIT              /events "reinit" (own MCAP only: the      --
                    companion re-initialised its state at
                    the sample of time ``t_s``)
STATUSTEXT          STATUSTEXT                               logged messages
ACTUATOR_CONTROL_   ACTUATOR_CONTROL_TARGET (the SITL vehicle's  --
TARGET              report of its applied command)
=================== ======================================= ==========================

MOTORS: ``raw`` = the 4 output values driving paper motors 1..4 (``motor_map[i]`` is the
1-based output channel of paper motor i+1), ``norm`` = raw PWM (us) mapped from
``pwm_range_us`` to [0, 1] and clipped (NaN passes through). ULog actuator_outputs are
taken as us when any finite value of the mapped channels exceeds 2 (PX4 writes us, 900
when disarmed, in SITL and on PWM outputs); otherwise as normalised values, [0, 1] as
they are, or [-1, 1] (old PX4 mixers) mapped to [0, 1] when any value is negative.

Vehicle: MAVLink logs may hold several systems. ``vehicle=None`` selects the
(system, component) with the most HEARTBEATs of a type other than GCS (6) and onboard
controller (18), found by a fast scan of the raw bytes for CRC-valid HEARTBEAT frames
before the stream starts (fallback: the source of the most ATTITUDE frames). Messages of
every other source are not passed on; they are counted in ``stats.other_sources``
("sys/comp" -> count) and in ``stats.ignored`` under their type. ULog and MCAP records
carry ``src = vehicle`` ((1, 1) unless given).

Restarts: each vehicle message type that has a time_boot_ms is followed; when one goes
back by more than RESTART_MIN_JUMP_MS, a RESTART record is emitted before that message
(once per restart: the other types that go back afterwards belong to the same restart).
time_boot_ms is passed on as in the file: replay clocks run on t_s.

Position from GLOBAL_POSITION_INT (tlog / MCAP): while no real LOCAL_POSITION_NED has
been seen for LPN_FRESH_S of log time, a LOCAL_POSITION_NED is synthesised from each
GLOBAL_POSITION_INT with a fix: flat earth about the first fix (north = dlat R,
east = dlon R cos(lat0), R = 6378137 m), z = -relative_alt, velocities cm/s -> m/s.
Departure from a plain first-fix origin: once a real LOCAL_POSITION_NED has arrived,
later synthesised samples are shifted by the offset between it and the GPS position
propagated to its time_boot_ms, so a gap in the real position does not make the
position jump by the distance between the two origins (metres in the dronekit log).

Values are passed on as they are (NaN, inf, 0 V): the core rejects them. Pack voltages
outside [VOLTAGE_MIN_V, VOLTAGE_MAX_V] (NaN included; 65535 = "not sent" excluded) are
counted in ``stats.voltage_out_of_range``.

Statistics: `SourceStats` is filled while the stream is consumed; ``vehicle`` and
``format`` are known at once, every count is complete when the iterator is exhausted.
``messages_used`` / ``ignored`` are keyed by the type name in the file: MAVLink type
(also for MCAP ``/mavlink/<TYPE>``), MCAP topic otherwise, ULog topic (``name[i]`` for
instance i > 0). A cut last record and (tlog) each block of bytes pymavlink skipped
while re-synchronising count as one message, bad. ULog vehicle_angular_velocity
samples used for an ATTITUDE are "used", the others "ignored".
Errors: a missing, unreadable or unrecognised file raises `LogError` (a ConfigError)
with one line naming the file, from `open_log` itself (the format is checked there and
the first valid message is read before it returns); a read error later in the file
raises LogError from the iterator. Corrupt frames inside a file are counted
(``messages_bad``) and skipped, never raised.
"""
from __future__ import annotations

import math
from math import hypot
import mmap
import re
import struct
from collections import Counter
from dataclasses import dataclass, field
from itertools import chain
from operator import itemgetter
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Iterator

import numpy as np

from companion.core.config import ConfigError
from companion.link.frames import ned_from_paper_state_floats

MCAP_MAGIC = b"\x89MCAP0\r\n"
ULOG_MAGIC = b"ULog\x01\x12\x35"
MAVLINK1_STX, MAVLINK2_STX = 0xFE, 0xFD
UINT16_MAX = 65535
MAV_TYPE_GCS = 6
MAV_TYPE_ONBOARD_CONTROLLER = 18

HEAD_BYTES = 65536              # bytes read for format detection
TLOG_SYNC_SCAN_BYTES = 4096     # offsets tried to find two consecutive tlog records
TLOG_SYNC_MAX_DT_US = 86_400_000_000   # consecutive tlog timestamps closer than 1 day
RESTART_MIN_JUMP_MS = 1000      # time_boot_ms going back by more than this = restart
LPN_FRESH_S = 1.0               # a real LOCAL_POSITION_NED suppresses synthesis this long
ANCHOR_MAX_DT_S = 1.0           # GPS sample at most this far from the LPN used to anchor
EARTH_RADIUS_M = 6378137.0      # WGS-84 equatorial radius (flat-earth scaling)
VOLTAGE_MIN_V, VOLTAGE_MAX_V = 3.0, 60.0
ULOG_RATE_MAX_AGE_S = 0.1       # vehicle_angular_velocity older than this -> NaN rates
ULOG_EPOCH_US = 10**15          # ULog timestamps above this (31 years) are Unix time

KINDS = ("ATTITUDE", "LOCAL_POSITION_NED", "BATTERY_STATUS", "SYS_STATUS",
         "NAMED_VALUE_FLOAT", "HEARTBEAT", "MOTORS", "COMMAND", "RESTART", "STATUSTEXT",
         "ACTUATOR_CONTROL_TARGET")
# The fields of Record.data, per kind (MAVLink names and units).
KIND_FIELDS = {
    "ATTITUDE": ("time_boot_ms", "roll", "pitch", "yaw", "rollspeed", "pitchspeed",
                 "yawspeed"),
    "LOCAL_POSITION_NED": ("time_boot_ms", "x", "y", "z", "vx", "vy", "vz"),
    "BATTERY_STATUS": ("voltages",),
    "SYS_STATUS": ("voltage_battery",),
    "NAMED_VALUE_FLOAT": ("name", "value"),
    "HEARTBEAT": ("type", "autopilot"),
    "MOTORS": ("norm", "raw"),
    "COMMAND": ("u_pwm", "time_usec"),
    "RESTART": ("reason",),
    "STATUSTEXT": ("text",),
    "ACTUATOR_CONTROL_TARGET": ("time_usec", "group_mlx", "controls"),
}
# MAVLink messages passed on unchanged (the fields of KIND_FIELDS copied).
_PASS_THROUGH = ("ATTITUDE", "LOCAL_POSITION_NED", "BATTERY_STATUS", "SYS_STATUS",
                 "NAMED_VALUE_FLOAT", "HEARTBEAT", "STATUSTEXT")
# ... and, in this project's own MCAP logs only: the vehicle's report of the command it
# applied (sitl/vehicle/app.py sends it; companion/link/telemetry.py matches it to its sample by
# time_usec == 1000 time_boot_ms). Not from a tlog: there an autopilot's own group-0
# ACTUATOR_CONTROL_TARGET (PX4: roll, pitch, yaw, thrust) must never be taken for
# motor outputs, and nothing tells a tlog of this SITL from one of PX4 for sure.
_MAV_PASS_THROUGH = _PASS_THROUGH + ("ACTUATOR_CONTROL_TARGET",)


class LogError(ConfigError):
    """A log file is missing, unreadable or not a MCAP, tlog or ULog file (one line)."""


@dataclass(frozen=True)
class Record:
    t_s: float                  # log time, s, non-decreasing over the stream
    src: tuple[int, int]        # (system, component) of the sender
    kind: str                   # one of KINDS
    data: SimpleNamespace       # the fields of KIND_FIELDS[kind]


@dataclass
class SourceStats:
    """What was read. Complete once the record iterator is exhausted."""
    format: str                                 # "mcap" | "tlog" | "ulog"
    vehicle: tuple[int, int]                    # the vehicle selected
    messages_total: int = 0                     # every message / sample read
    messages_bad: int = 0                       # corrupt frames: counted, skipped
    messages_used: dict[str, int] = field(default_factory=dict)   # type -> count
    ignored: dict[str, int] = field(default_factory=dict)         # type -> count
    restarts: int = 0
    other_sources: dict[str, int] = field(default_factory=dict)   # "sys/comp" -> count
    duration_s: float = 0.0                     # last t_s - first t_s
    has_motor_outputs: bool = False             # at least one MOTORS record
    voltage_out_of_range: int = 0               # pack voltages outside [3, 60] V or NaN
    notes: list[str] = field(default_factory=list)

    def summary(self) -> str:
        """Several lines for a human."""
        def fmt(d: dict[str, int]) -> str:
            return ", ".join(f"{k} {v}" for k, v in sorted(d.items(), key=lambda kv: -kv[1]))
        lines = [f"format {self.format}, vehicle {self.vehicle[0]}/{self.vehicle[1]}, "
                 f"{self.duration_s:.1f} s",
                 f"messages: {self.messages_total} read, {self.messages_bad} bad, "
                 f"restarts {self.restarts}, motor outputs {self.has_motor_outputs}, "
                 f"voltages out of range {self.voltage_out_of_range}",
                 f"used: {fmt(self.messages_used)}",
                 f"ignored: {fmt(self.ignored)}",
                 f"other sources: {fmt(self.other_sources) or 'none'}"]
        lines += [f"note: {n}" for n in self.notes]
        return "\n".join(lines)


_new_object = object.__new__
_set_attribute = object.__setattr__


def _record(t_s: float, src: tuple[int, int], kind: str, data: SimpleNamespace) -> Record:
    """Record(t_s, src, kind, data), without the frozen dataclass __init__ (it sets each
    field through object.__setattr__: most of the cost of a record)."""
    r = _new_object(Record)
    _set_attribute(r, "__dict__", {"t_s": t_s, "src": src, "kind": kind, "data": data})
    return r


def _bump(d: dict[str, int], key: str, n: int = 1) -> None:
    d[key] = d.get(key, 0) + n


# --------------------------------------------------------------------------- pure helpers


def euler_zyx_from_quat(q_wxyz) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(roll, pitch, yaw) rad, ZYX, of the rotation q = (w, x, y, z) (Hamilton, body to
    earth: PX4's FRD-to-NED attitude). q: (4,) or (N, 4); normalised first.
        roll  = atan2(2 (w x + y z), 1 - 2 (x^2 + y^2))
        pitch = asin(2 (w y - z x))           (argument clipped to [-1, 1])
        yaw   = atan2(2 (w z + x y), 1 - 2 (y^2 + z^2))
    NaN passes through."""
    q = np.asarray(q_wxyz, dtype=float)
    with np.errstate(invalid="ignore", divide="ignore"):
        q = q / np.linalg.norm(q, axis=-1, keepdims=True)
        w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
        roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
        pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
        yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def normalise_pwm(raw_us, pwm_range_us: tuple[float, float]) -> np.ndarray:
    """PWM (us) -> [0, 1]: (raw - lo) / (hi - lo), clipped; NaN passes through."""
    lo, hi = pwm_range_us
    return np.clip((np.asarray(raw_us, dtype=float) - lo) / (hi - lo), 0.0, 1.0)


def _normalise_pwm_ints(raw: tuple, pwm_range_us: tuple[float, float]) -> tuple:
    """tuple(float(v) for v in normalise_pwm(raw, pwm_range_us)) for PWM values that are
    ints (a decoded SERVO_OUTPUT_RAW), on floats: the same subtraction and division in
    float64, and numpy's clip (below 0 -> 0, above 1 -> 1, NaN kept), bit for bit
    (tests/test_logsource.py)."""
    lo, hi = pwm_range_us
    span = hi - lo
    if len(raw) == 4:                           # the motors: unrolled
        a, b, c, d = ((float(raw[0]) - lo) / span, (float(raw[1]) - lo) / span,
                      (float(raw[2]) - lo) / span, (float(raw[3]) - lo) / span)
        return (0.0 if a < 0.0 else (1.0 if a > 1.0 else a),
                0.0 if b < 0.0 else (1.0 if b > 1.0 else b),
                0.0 if c < 0.0 else (1.0 if c > 1.0 else c),
                0.0 if d < 0.0 else (1.0 if d > 1.0 else d))
    out = []
    for r in raw:
        v = (float(r) - lo) / span
        out.append(0.0 if v < 0.0 else (1.0 if v > 1.0 else v))
    return tuple(out)


def battery_voltages_mv(voltage_v: float) -> list:
    """BATTERY_STATUS.voltages for a pack voltage: [mV, 65535 x 9]; above 65534 mV,
    voltages[0] = 65534 and the excess goes into voltages[1] (MAVLink rule). A NaN or
    infinite voltage is passed on as it is (a float in voltages[0])."""
    cells: list = [UINT16_MAX] * 10
    if not math.isfinite(voltage_v):
        cells[0] = float(voltage_v)
        return cells
    mv = int(round(voltage_v * 1000.0))
    if mv > UINT16_MAX - 1:
        cells[0], cells[1] = UINT16_MAX - 1, mv - (UINT16_MAX - 1)
    else:
        cells[0] = mv
    return cells


def _voltage_out_of_range(v: float) -> bool:
    return not (VOLTAGE_MIN_V <= v <= VOLTAGE_MAX_V)       # NaN counts as out of range


def _text(v: Any) -> str:
    if isinstance(v, (bytes, bytearray)):
        v = bytes(v).decode(errors="replace")
    return str(v).rstrip("\x00")


def _none_to_nan(v: Any) -> Any:
    """JSON null (the MCAP writer's NaN) back to NaN, also inside lists."""
    if v is None:
        return math.nan
    if isinstance(v, list):
        return [math.nan if x is None else _none_to_nan(x) if isinstance(x, list) else x
                for x in v]
    return v


class _Clock:
    """Log time relative to the first value, kept non-decreasing (steps back clamped)."""

    def __init__(self, relative: bool):
        self.relative = relative
        self.t0: float | None = None
        self.first: float | None = None
        self.last = -math.inf
        self.steps_back = 0
        self.largest_step_back_s = 0.0

    def __call__(self, t_raw: float) -> float:
        if self.t0 is None:
            self.t0 = t_raw if self.relative else 0.0
        t = t_raw - self.t0
        if t < self.last:
            self.steps_back += 1
            self.largest_step_back_s = max(self.largest_step_back_s, self.last - t)
            t = self.last
        if self.first is None:
            self.first = t
        self.last = t
        return t

    @property
    def duration_s(self) -> float:
        return 0.0 if self.first is None else self.last - self.first

    def note(self) -> str | None:
        if not self.steps_back:
            return None
        return (f"log clock went back {self.steps_back} times (largest "
                f"{self.largest_step_back_s:.3f} s): t_s held (clamped) to stay monotonic")


# --------------------------------------------------------------------------- MAVLink


class _MavlinkHandler:
    """Turns the vehicle's MAVLink messages (pymavlink messages or namespaces from the
    MCAP dicts) into Records; shared by the tlog and the MCAP readers."""

    def __init__(self, stats: SourceStats, motor_map: tuple[int, ...],
                 pwm_range_us: tuple[float, float], pass_through: tuple = _PASS_THROUGH):
        self.pass_through = frozenset(pass_through)
        self.pass_fields = {k: KIND_FIELDS[k] for k in pass_through}
        self.stats = stats
        self.vehicle = stats.vehicle
        self.motor_map = motor_map
        self.pwm_range_us = pwm_range_us
        self._boot: dict[str, tuple[float, int]] = {}   # type -> (time_boot_ms, epoch)
        self._epoch = 0
        self._restart_times: list[float] = []
        self._last_real_lpn_t = -math.inf
        self._first_real_lpn_t: float | None = None
        self._gps_origin: tuple[float, float] | None = None   # lat, lon (deg)
        self._gps_origin_t: float | None = None
        self._gps_last: tuple | None = None    # (time_boot_ms, epoch, pos (3,), vel (3,))
        self._gps_offset = np.zeros(3)
        self._gps_anchored = False
        self._gps_synth = 0
        self._gps_synth_first_t: float | None = None
        self._bad_fields = 0

    # one message -> 0..2 records
    def handle(self, t_s: float, src: tuple[int, int], mtype: str, msg: Any) -> list[Record]:
        st = self.stats
        if src != self.vehicle:
            _bump(st.other_sources, f"{src[0]}/{src[1]}")
            _bump(st.ignored, mtype)
            return []
        try:
            out: list[Record] = []
            tb = getattr(msg, "time_boot_ms", None)
            if isinstance(tb, (int, float)) and math.isfinite(tb):
                r = self._restart(t_s, mtype, tb)
                if r is not None:
                    out.append(r)
            rec = self._convert(t_s, mtype, msg)
        except (AttributeError, TypeError, ValueError, IndexError):
            # a message that lacks a field or holds the wrong type (an MCAP dict written
            # by something else): counted as bad, skipped
            st.messages_bad += 1
            self._bad_fields += 1
            return []
        if rec is None:
            _bump(st.ignored, mtype)
        else:
            _bump(st.messages_used, mtype)
            out.append(rec)
        return out

    def _restart(self, t_s: float, mtype: str, tb: float) -> Record | None:
        prev = self._boot.get(mtype)
        self._boot[mtype] = (tb, self._epoch)
        if prev is None or tb >= prev[0] - RESTART_MIN_JUMP_MS or prev[1] < self._epoch:
            return None          # no jump back, or one already announced for this restart
        self._epoch += 1
        self._boot[mtype] = (tb, self._epoch)
        self.stats.restarts += 1
        self._restart_times.append(t_s)
        reason = (f"autopilot restarted: {mtype}.time_boot_ms went back from "
                  f"{int(prev[0])} to {int(tb)} ms")
        return Record(t_s, self.vehicle, "RESTART", SimpleNamespace(reason=reason))

    def handle_dict(self, t_s: float, mtype: str, d: dict) -> list[Record]:
        """`handle` for a message of the vehicle given as the dict of its fields (an MCAP
        /mavlink/<TYPE> record, JSON null already NaN): the same records and counts,
        without a namespace of every field (a missing field is a bad message)."""
        fields = self.pass_fields.get(mtype)
        if fields is None:
            return self.handle(t_s, self.vehicle, mtype, SimpleNamespace(**d))
        restart = None
        try:
            tb = d.get("time_boot_ms")
            if isinstance(tb, (int, float)) and math.isfinite(tb):
                # _restart's no-jump case inline
                prev = self._boot.get(mtype)
                if prev is None or tb >= prev[0] - RESTART_MIN_JUMP_MS or prev[1] < self._epoch:
                    self._boot[mtype] = (tb, self._epoch)
                else:
                    restart = self._restart(t_s, mtype, tb)
            # the dict itself when it holds just the fields, in their order (this
            # project's logs): the same dict as the one built from it
            rec = self._pass(t_s, mtype, d if len(d) == len(fields) and tuple(d) == fields
                             else {f: d[f] for f in fields})
        except (KeyError, AttributeError, TypeError, ValueError, IndexError):
            self.stats.messages_bad += 1
            self._bad_fields += 1
            return []
        used = self.stats.messages_used
        used[mtype] = used.get(mtype, 0) + 1
        return [rec] if restart is None else [restart, rec]

    def value_spec(self, mtype: str, fieldnames) -> tuple:
        """How `handle_values` converts a message of type mtype given as the tuple of its
        values in pymavlink's `fieldnames` order: (time_boot_ms index or None, "pass" |
        "servo" | "other", and what that needs)."""
        names = list(fieldnames)
        tb = names.index("time_boot_ms") if "time_boot_ms" in names else None
        if mtype in self.pass_through:
            fields = self.pass_fields[mtype]
            idx = [names.index(f) for f in fields]
            pick = None if idx == list(range(len(names))) else \
                (lambda v, i=idx: tuple(v[k] for k in i)) if len(idx) == 1 else itemgetter(*idx)
            return tb, "pass", fields, pick
        if mtype == "SERVO_OUTPUT_RAW":
            return tb, "servo", names.index("port"), \
                itemgetter(*[names.index(f"servo{ch}_raw") for ch in self.motor_map])
        return tb, "other", tuple(names), None

    def handle_values(self, t_s: float, mtype: str, vals: tuple, spec: tuple) -> list[Record]:
        """`handle` for a message of the vehicle given as the tuple of its values in
        pymavlink's fieldnames order (`_tlog_events`' own decode), `spec` = its
        `value_spec`: the same records and counts, without a message object."""
        st = self.stats
        tb_i, how, a, b = spec
        try:
            out: list[Record] = []
            if tb_i is not None:
                tb = vals[tb_i]
                # _restart's no-jump case inline
                prev = self._boot.get(mtype)
                if prev is None or tb >= prev[0] - RESTART_MIN_JUMP_MS or prev[1] < self._epoch:
                    self._boot[mtype] = (tb, self._epoch)
                else:
                    out.append(self._restart(t_s, mtype, tb))
            if how == "pass":
                rec = self._pass(t_s, mtype, dict(zip(a, vals if b is None else b(vals))))
            elif how == "servo":
                if vals[a] != 0:
                    rec = None            # servos 9..16 of a second port: not motors
                else:
                    raw = b(vals)
                    self.stats.has_motor_outputs = True
                    rec = _record(t_s, self.vehicle, "MOTORS", SimpleNamespace(
                        norm=_normalise_pwm_ints(raw, self.pwm_range_us), raw=raw))
            else:
                rec = self._convert(t_s, mtype, SimpleNamespace(**dict(zip(a, vals))))
        except (AttributeError, TypeError, ValueError, IndexError):
            st.messages_bad += 1
            self._bad_fields += 1
            return []
        if rec is None:
            _bump(st.ignored, mtype)
        else:
            used = st.messages_used
            used[mtype] = used.get(mtype, 0) + 1
            out.append(rec)
        return out

    def _pass(self, t_s: float, mtype: str, d: dict) -> Record:
        """The Record of a _PASS_THROUGH message from the dict of its KIND_FIELDS."""
        if mtype == "ATTITUDE":
            pass
        elif mtype == "LOCAL_POSITION_NED":
            if self._gps_last is None and self._first_real_lpn_t is not None:
                self._last_real_lpn_t = t_s     # all _on_real_lpn does then
            else:
                self._on_real_lpn(t_s, d)
        elif mtype == "BATTERY_STATUS":
            d["voltages"] = list(d["voltages"])
            v = d["voltages"]
            if v[0] != UINT16_MAX:
                extra = v[1] if v[0] >= UINT16_MAX - 1 and v[1] != UINT16_MAX else 0
                if _voltage_out_of_range((v[0] + extra) / 1000.0):
                    self.stats.voltage_out_of_range += 1
        elif mtype == "SYS_STATUS":
            if d["voltage_battery"] != UINT16_MAX and \
                    _voltage_out_of_range(d["voltage_battery"] / 1000.0):
                self.stats.voltage_out_of_range += 1
        elif mtype in ("NAMED_VALUE_FLOAT", "STATUSTEXT"):
            key = "name" if mtype == "NAMED_VALUE_FLOAT" else "text"
            d[key] = _text(d[key])
        elif mtype == "ACTUATOR_CONTROL_TARGET":
            d["controls"] = list(d["controls"])
        r = _new_object(Record)                 # _record, inline
        _set_attribute(r, "__dict__", {"t_s": t_s, "src": self.vehicle, "kind": mtype,
                                       "data": SimpleNamespace(**d)})
        return r

    def _convert(self, t_s: float, mtype: str, m: Any) -> Record | None:
        if mtype in self.pass_through:
            return self._pass(t_s, mtype, {f: getattr(m, f) for f in KIND_FIELDS[mtype]})
        if mtype == "GLOBAL_POSITION_INT":
            return self._from_gps(t_s, m)
        if mtype == "SERVO_OUTPUT_RAW":
            if getattr(m, "port", 0) != 0:
                return None               # servos 9..16 of a second port: not motors
            raw = tuple(getattr(m, f"servo{ch}_raw") for ch in self.motor_map)
            norm = tuple(float(x) for x in normalise_pwm(raw, self.pwm_range_us))
            self.stats.has_motor_outputs = True
            return Record(t_s, self.vehicle, "MOTORS", SimpleNamespace(norm=norm, raw=raw))
        return None

    def _on_real_lpn(self, t_s: float, d: dict) -> None:
        self._last_real_lpn_t = t_s
        if self._first_real_lpn_t is None:
            self._first_real_lpn_t = t_s
        g = self._gps_last
        if g is None or g[1] != self._epoch:
            return
        dt = (d["time_boot_ms"] - g[0]) / 1000.0
        real = np.array([d["x"], d["y"], d["z"]], dtype=float)
        if abs(dt) <= ANCHOR_MAX_DT_S and np.all(np.isfinite(real)):
            # offset between the real position and the GPS one propagated to its time
            off = real - (g[2] + g[3] * dt)
            if np.all(np.isfinite(off)):
                self._gps_offset = off
                self._gps_anchored = True

    def _from_gps(self, t_s: float, m: Any) -> Record | None:
        lat, lon = m.lat, m.lon
        if lat == 0 and lon == 0:
            return None                   # no fix
        lat_deg, lon_deg = lat * 1e-7, lon * 1e-7
        if self._gps_origin is None:
            self._gps_origin, self._gps_origin_t = (lat_deg, lon_deg), t_s
        lat0, lon0 = self._gps_origin
        pos = np.array([math.radians(lat_deg - lat0) * EARTH_RADIUS_M,
                        math.radians(lon_deg - lon0) * EARTH_RADIUS_M
                        * math.cos(math.radians(lat0)),
                        -m.relative_alt / 1000.0])
        vel = np.array([m.vx, m.vy, m.vz], dtype=float) / 100.0
        self._gps_last = (m.time_boot_ms, self._epoch, pos, vel)
        if t_s - self._last_real_lpn_t <= LPN_FRESH_S:
            return None                   # a real LOCAL_POSITION_NED is recent
        p = pos + self._gps_offset
        self._gps_synth += 1
        if self._gps_synth_first_t is None:
            self._gps_synth_first_t = t_s
        return Record(t_s, self.vehicle, "LOCAL_POSITION_NED", SimpleNamespace(
            time_boot_ms=m.time_boot_ms, x=float(p[0]), y=float(p[1]), z=float(p[2]),
            vx=float(vel[0]), vy=float(vel[1]), vz=float(vel[2])))

    def finish(self) -> None:
        st = self.stats
        if self._gps_synth:
            first = ("none in the log" if self._first_real_lpn_t is None
                     else f"the first at t={self._first_real_lpn_t:.1f} s")
            st.notes.append(
                f"{self._gps_synth} LOCAL_POSITION_NED synthesised from GLOBAL_POSITION_INT "
                f"from t={self._gps_synth_first_t:.1f} s, while no real one for "
                f"{LPN_FRESH_S:g} s (real LOCAL_POSITION_NED: {first}); flat earth about "
                f"the first fix at t={self._gps_origin_t:.1f} s"
                + ("; after a real one, shifted onto its origin" if self._gps_anchored
                   else ""))
        if self._restart_times:
            st.notes.append("autopilot restarts (time_boot_ms went back) at t="
                            + ", ".join(f"{t:.1f}" for t in self._restart_times) + " s")
        if self._bad_fields:
            st.notes.append(f"{self._bad_fields} messages with missing or malformed fields "
                            "counted as bad")
        if not st.messages_used:
            st.notes.append(f"nothing used from vehicle {self.vehicle[0]}/{self.vehicle[1]}")


# --------------------------------------------------------------------------- tlog


def _mavlink2_module():
    # The MAVLink 2 parser reads MAVLink 1 frames too; using it directly leaves
    # pymavlink's global dialect (mavutil.mavlink, MAVLINK20) untouched.
    from pymavlink.dialects.v20 import ardupilotmega
    return ardupilotmega


def _mav_frame_len(buf, i: int) -> int | None:
    """Length of the MAVLink frame starting at buf[i] (STX), or None if not a STX."""
    stx = buf[i]
    if stx == MAVLINK1_STX:
        return 8 + buf[i + 1]
    if stx == MAVLINK2_STX:
        return 12 + buf[i + 1] + (13 if buf[i + 2] & 0x01 else 0)
    return None


def _looks_like_tlog(head: bytes, file_size: int) -> bool:
    """Two consecutive [8-byte timestamp][frame] records with timestamps within a day
    (or a single record filling the file), at one of the first offsets."""
    n = len(head)
    for off in range(0, min(n, TLOG_SYNC_SCAN_BYTES)):
        if off + 11 > n:
            break
        flen = _mav_frame_len(head, off + 8)
        if flen is None:
            continue
        nxt = off + 8 + flen
        if nxt == file_size:
            return True
        if nxt + 11 <= n and _mav_frame_len(head, nxt + 8) is not None:
            t1 = int.from_bytes(head[off:off + 8], "big")
            t2 = int.from_bytes(head[nxt:nxt + 8], "big")
            if abs(t2 - t1) < TLOG_SYNC_MAX_DT_US:
                return True
    return False


def _scan_frames(buf, msgid: int, payload_len: int, crc_extra: int) -> Iterator[tuple]:
    """(sys, comp, payload padded to payload_len) of every CRC-valid frame of one
    message id found anywhere in buf (MAVLink 1 and 2; unsynchronised, so a damaged log
    is scanned as well as a clean one)."""
    from pymavlink.generator.mavcrc import x25crc

    def crc_ok(start: int, end: int) -> bool:
        c = x25crc(bytes(buf[start:end]))
        c.accumulate(bytes([crc_extra]))
        return end + 2 <= len(buf) and c.crc == buf[end] | (buf[end + 1] << 8)

    # One pass over buf for every candidate head (MAVLink 1: STX, payload_len; MAVLink 2
    # trims trailing zero bytes: STX, 1..payload_len; a length byte is never a STX, so
    # the matches do not overlap), then the frames in the order of a search per head:
    # MAVLink 1 first, then MAVLink 2 by length, each in file order.
    heads = re.compile(b"\\x%02x\\x%02x|\\x%02x[\\x01-\\x%02x]"
                       % (MAVLINK1_STX, payload_len, MAVLINK2_STX, payload_len))
    found = []
    size = len(buf)
    for match in heads.finditer(buf):
        i = match.start()
        if buf[i] == MAVLINK1_STX:
            if i + 8 + payload_len <= size and buf[i + 5] == msgid \
                    and crc_ok(i + 1, i + 6 + payload_len):
                found.append(((0, i), buf[i + 3], buf[i + 4],
                              bytes(buf[i + 6:i + 6 + payload_len])))
        else:
            n = buf[i + 1]
            if i + 12 + n <= size and buf[i + 2] & 0xFE == 0 \
                    and buf[i + 7] | (buf[i + 8] << 8) | (buf[i + 9] << 16) == msgid \
                    and crc_ok(i + 1, i + 10 + n):
                payload = bytes(buf[i + 10:i + 10 + n]).ljust(payload_len, b"\x00")
                found.append(((n, i), buf[i + 5], buf[i + 6], payload))
    found.sort(key=lambda f: f[0])
    for _, sysid, comp, payload in found:
        yield sysid, comp, payload


def _select_vehicle(path: Path, notes: list[str]) -> tuple[int, int]:
    mod = _mavlink2_module()
    with path.open("rb") as fh, mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as buf:
        hb_cls = mod.MAVLink_heartbeat_message
        hbs: Counter = Counter()
        others: Counter = Counter()
        for sysid, comp, payload in _scan_frames(buf, hb_cls.id, 9, hb_cls.crc_extra):
            mav_type = payload[4]
            if mav_type in (MAV_TYPE_GCS, MAV_TYPE_ONBOARD_CONTROLLER):
                others[(sysid, comp, mav_type)] += 1
            else:
                hbs[(sysid, comp)] += 1
        if hbs:
            best = min(hbs, key=lambda k: (-hbs[k], k))
            also = [f"{s}/{c} ({n})" for (s, c), n in hbs.most_common() if (s, c) != best]
            also += [f"{s}/{c} type {t} ({n})" for (s, c, t), n in others.most_common()]
            notes.append(f"vehicle {best[0]}/{best[1]} selected: {hbs[best]} heartbeats"
                         + (f"; other heartbeats: {', '.join(also)}" if also else ""))
            return best
        att_cls = mod.MAVLink_attitude_message
        atts = Counter((s, c) for s, c, _ in
                       _scan_frames(buf, att_cls.id, 28, att_cls.crc_extra))
    if atts:
        best = min(atts, key=lambda k: (-atts[k], k))
        notes.append(f"no vehicle HEARTBEAT: vehicle {best[0]}/{best[1]} selected by its "
                     f"{atts[best]} ATTITUDE messages")
        return best
    notes.append("no vehicle HEARTBEAT nor ATTITUDE found: vehicle 1/1 assumed")
    return (1, 1)


class _TlogConnection:
    """pymavlink's tlog reader (mavutil.mavlogfile, what mavutil.mavlink_connection
    returns for a tlog; created directly it does not route by file name: ".bin" would
    go to the DataFlash reader) with the MAVLink 2 parser `mav`, the reader opened on
    first use: the framed fast path of `_tlog_events` needs only `mav`, and a clean log
    never needs the reader (whose import is 40 ms of a replay's start-up). Any other
    attribute is the reader's."""

    def __init__(self, path: Path):
        mod = _mavlink2_module()
        mav = mod.MAVLink(None, srcSystem=255, srcComponent=0)   # mavlogfile's defaults
        mav.robust_parsing = True
        self.__dict__.update(path=path, mav=mav, _conn=None)

    def _open(self):
        conn = self.__dict__["_conn"]
        if conn is None:
            from pymavlink import mavutil
            conn = mavutil.mavlogfile(str(self.path), robust_parsing=True)
            mav = self.__dict__["mav"]
            mav.file = conn
            conn.mav = mav
            conn.WIRE_PROTOCOL_VERSION = "2.0"
            conn.first_byte = False         # no auto switch (it would set MAVLINK20 globally)
            self.__dict__["_conn"] = conn
        return conn

    def __getattr__(self, name: str):
        return getattr(self._open(), name)

    def __setattr__(self, name: str, value) -> None:
        setattr(self._open(), name, value)

    def close(self) -> None:
        if self.__dict__["_conn"] is not None:
            self.__dict__["_conn"].close()


def _tlog_messages(conn, path: Path, tail: dict[str, int]) -> Iterator[tuple[Any, int]]:
    """(message, bytes skipped before it), by pymavlink alone. pymavlink re-synchronises
    after damage by scanning for a plausible timestamp, dropping the bytes in between
    without a BAD_DATA: those are found as file bytes not accounted for by 8 timestamp
    bytes plus the frame (or bad data) of each message. At the end, tail["bytes"] = the
    bytes after the last message (a cut record). `_tlog_events` is the fast form."""
    pos, buffered = 0, 0
    try:
        while True:
            msg = conn.recv_msg()
            if msg is None:
                tail["bytes"] = conn.filesize - pos
                return
            now, now_buffered = conn.f.tell(), conn.mav.buf_len()
            skipped = (now - pos) - (now_buffered - buffered) - 8 - len(msg.get_msgbuf())
            pos, buffered = now, now_buffered
            yield msg, max(skipped, 0)
    except OSError as exc:
        raise LogError(f"{path}: read error: {exc.strerror or exc}") from None


_NO_STAMP = object()        # a vehicle message without time_boot_ms, not converted


class _Stamp:
    """A vehicle message replay does not convert, reduced to its time_boot_ms (for the
    restart rule)."""
    __slots__ = ("time_boot_ms",)

    def __init__(self, time_boot_ms: int):
        self.time_boot_ms = time_boot_ms


def _time_boot_offsets(mavlink_map: dict) -> dict[int, int]:
    """msgid -> byte offset of the uint32 time_boot_ms in the payload (wire order), for
    every message that has one."""
    out = {}
    for msgid, cls in mavlink_map.items():
        names = list(getattr(cls, "ordered_fieldnames", ()))
        if "time_boot_ms" not in names:
            continue
        codes = re.findall(r"\d*[a-zA-Z?]", cls.unpacker.format.lstrip("<"))
        k = names.index("time_boot_ms")
        if len(codes) != len(names) or codes[k] != "I":
            continue                       # not the plain layout: decoded in full instead
        out[msgid] = struct.calcsize("<" + "".join(codes[:k]))
    return out


_VALUE_DECODERS: dict = {}


def _value_decoders(mod, wanted: frozenset) -> dict:
    """msgid -> (struct, reorder) for the `wanted` types whose fields are all numbers (no
    char or byte arrays: those pymavlink's message constructors convert): the values of
    a payload as pymavlink's decode gives them, in its `fieldnames` order, by its own
    definitions: the class's struct (`unpacker`, wire order, the payload zero-extended to
    its size), then its `orders` and `lengths` (an array field as a list). reorder is
    None when the wire order is the fieldnames order."""
    key = (mod.__name__, wanted)
    if key in _VALUE_DECODERS:
        return _VALUE_DECODERS[key]
    out = {}
    for msgid, cls in mod.mavlink_map.items():
        if cls.msgname not in wanted or "s" in cls.unpacker.format or "char" in cls.fieldtypes:
            continue
        orders, lengths = list(cls.orders), list(cls.lengths)
        if len(orders) != len(cls.fieldnames):
            continue
        if all(n == 1 for n in lengths):
            reorder = None if orders == list(range(len(orders))) else \
                (lambda t, o=orders: tuple(t[k] for k in o)) if len(orders) == 1 \
                else itemgetter(*orders)
        else:
            spans = [(sum(lengths[:o]), lengths[o]) for o in orders]

            def reorder(t, spans=spans):
                return tuple(t[a] if n == 1 else list(t[a:a + n]) for a, n in spans)
        out[msgid] = (cls.unpacker, reorder)
    _VALUE_DECODERS[key] = out
    return out


# How `_tlog_events` passes on a framed message of the vehicle, by message id.
_DECODE_VALUES, _DECODE_PYMAVLINK, _DECODE_STAMP, _DECODE_NOTHING = range(4)
# A tlog record's head: its time (big-endian us), then MAVLink 1: STX, len, seq, sys,
# comp, id; MAVLink 2: STX, len, incompat, compat, seq, sys, comp, id (3 bytes, LE).
_TLOG_HEAD_V1 = struct.Struct(">QBBBBBB")
_TLOG_HEAD_V2 = struct.Struct(">QBBBBBBBBBB")
_U32_LE = struct.Struct("<I")
_TLOG_TABLES: dict = {}


def _tlog_table(mod, wanted: frozenset, decode_values: bool) -> dict:
    """msgid -> (type name, CRC extra byte, how it is passed on, what that needs) for
    `_tlog_events`: _DECODE_VALUES (the values decoder of `_value_decoders`),
    _DECODE_PYMAVLINK (a wanted type, or time_boot_ms not at a plain offset),
    _DECODE_STAMP (the byte offset of time_boot_ms in the payload), _DECODE_NOTHING."""
    key = (mod.__name__, wanted, decode_values)
    table = _TLOG_TABLES.get(key)
    if table is not None:
        return table
    mmap_ = mod.mavlink_map
    tb_off = _time_boot_offsets(mmap_)
    values = _value_decoders(mod, wanted) if decode_values else {}
    table = {}
    for k, c in mmap_.items():
        if k in values:
            how, arg = _DECODE_VALUES, values[k]
        elif c.msgname in wanted or ("time_boot_ms" in getattr(c, "ordered_fieldnames", ())
                                     and k not in tb_off):
            how, arg = _DECODE_PYMAVLINK, None
        elif k in tb_off:
            how, arg = _DECODE_STAMP, tb_off[k]
        else:
            how, arg = _DECODE_NOTHING, None
        table[k] = (c.msgname, bytes([c.crc_extra]), how, arg)
    _TLOG_TABLES[key] = table
    return table


def _tlog_events(conn, path: Path, tail: dict[str, int], vehicle: tuple[int, int],
                 wanted: frozenset, decode_values: bool = False) -> Iterator[tuple]:
    """What `_tlog_messages` yields, as (type, t_s, src, message, skipped, bad_bytes),
    without letting pymavlink parse every record.

    Each tlog record is [8-byte big-endian us timestamp][MAVLink frame]. Where
    pymavlink's reader is in step with the records (its buffer empty after a valid
    message), a record it would read as one valid message is framed here: STX, length,
    a known message id, a frame no shorter than pymavlink's first read (`expected_length`,
    else it reads into the next record), no incompat flag (signed frames go to pymavlink)
    and a valid CRC. Of those, only the vehicle's messages of the `wanted` types are
    decoded, by pymavlink's own decode, or with decode_values, for the types whose fields
    are all numbers, as the tuple of the values that decode gives, in its fieldnames
    order (`_value_decoders`: no message object); the vehicle's other messages pass as
    their time_boot_ms only (`_Stamp`), everything else as its type name (message None).
    Anything else (damage, a cut, an unknown id, a signature) is handed to pymavlink at
    that record, in the state it would be in there, until it is in step again: the
    messages, BAD_DATA and skipped bytes are exactly pymavlink's. bad_bytes is the size
    of a BAD_DATA (type "BAD_DATA", t_s None)."""
    from pymavlink.generator import mavcrc
    crc = mavcrc.mcrf4xx          # fastcrc's CRC-16/MCRF4XX, what pymavlink's x25crc uses
    if crc is None:
        def crc(buf: bytes, acc: int) -> int:
            c = mavcrc.x25crc()
            c.crc = acc
            c.accumulate(buf)
            return c.crc
    mod = _mavlink2_module()
    mav = conn.mav
    decode = mav.decode
    info = _tlog_table(mod, wanted, decode_values)
    unpack_v1, unpack_v2 = _TLOG_HEAD_V1.unpack_from, _TLOG_HEAD_V2.unpack_from
    unpack_u32 = _U32_LE.unpack_from
    vsys, vcomp = vehicle
    vehicle = (vsys, vcomp)
    try:
        fh = path.open("rb")
        data = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
    except (OSError, ValueError) as exc:
        raise LogError(f"{path}: {getattr(exc, 'strerror', None) or exc}") from None
    n = len(data)
    pos = 0
    expected = mav.expected_length        # pymavlink's first read of the next frame
    last_t = None                         # timestamp of the last valid message
    last_msg = None
    try:
        while True:
            # ---- records framed here while pymavlink would read them as valid
            while pos + 11 <= n:
                f0 = pos + 8
                stx = data[f0]
                if stx == MAVLINK2_STX:
                    if pos + 18 > n:        # then the frame would end beyond n too
                        break
                    ts, _, ln, incompat, _, _, sysid, comp, m0, m1, m2 = unpack_v2(data, pos)
                    if incompat:
                        break
                    end, p0 = f0 + 12 + ln, f0 + 10
                    msgid = m0 | (m1 << 8) | (m2 << 16)
                elif stx == MAVLINK1_STX:
                    if pos + 14 > n:
                        break
                    ts, _, ln, _, sysid, comp, msgid = unpack_v1(data, pos)
                    end, p0 = f0 + 8 + ln, f0 + 6
                else:
                    break
                if end - f0 < expected or end > n:
                    break
                inf = info.get(msgid)
                if inf is None:
                    break
                if crc(inf[1], crc(data[f0 + 1:end - 2], 0xFFFF)) != \
                        data[end - 2] | (data[end - 1] << 8):
                    break
                t = ts * 1.0e-6
                if sysid == vsys and comp == vcomp:
                    name, _, how, arg = inf
                    if how == _DECODE_VALUES:
                        # pymavlink's decode of the payload, as values (_value_decoders)
                        unpacker, reorder = arg
                        if end - 2 - p0 >= unpacker.size:
                            msg = unpacker.unpack_from(data, p0)
                        else:
                            msg = unpacker.unpack(
                                bytes(data[p0:end - 2]).ljust(unpacker.size, b"\x00"))
                        if reorder is not None:
                            msg = reorder(msg)
                    elif how == _DECODE_PYMAVLINK:
                        try:
                            msg = decode(bytearray(data[f0:end]))
                        except Exception:       # noqa: BLE001 - pymavlink's to judge
                            break
                        msg._timestamp = t
                    elif how == _DECODE_STAMP:
                        o = p0 + arg            # the uint32, zero-extended
                        if o + 4 <= end - 2:
                            msg = _Stamp(unpack_u32(data, o)[0])
                        else:
                            msg = _Stamp(int.from_bytes(
                                bytes(data[o:end - 2]).ljust(4, b"\x00"), "little"))
                    else:
                        msg = _NO_STAMP
                    yield name, t, vehicle, msg, 0, 0
                else:
                    yield inf[0], t, (sysid, comp), None, 0, 0
                last_t, last_msg = t, True
                expected = p0 - f0 + 2
                pos = end
            if pos == n:            # the end, where pymavlink would find nothing more
                tail["bytes"] = 0
                return
            # ---- pymavlink from this record on, in the state it would have here
            conn.f.seek(pos)
            mav.buf = bytearray()
            mav.buf_index = 0
            mav.expected_length = expected
            mav.have_prefix_error = False
            conn._last_timestamp = last_t
            if last_t is not None:
                conn._timestamp = last_t
            if last_msg is True:                # a valid message was the last one
                last_msg = mod.MAVLink_heartbeat_message(0, 0, 0, 0, 0, 0)
            conn._last_message = last_msg
            fpos, buffered = pos, 0
            while True:
                msg = conn.recv_msg()
                if msg is None:
                    tail["bytes"] = conn.filesize - fpos
                    return
                now, now_buffered = conn.f.tell(), mav.buf_len()
                skipped = max((now - fpos) - (now_buffered - buffered) - 8
                              - len(msg.get_msgbuf()), 0)
                fpos, buffered = now, now_buffered
                mtype = msg.get_type()
                if mtype == "BAD_DATA":
                    yield mtype, None, None, msg, skipped, len(msg.get_msgbuf())
                    continue
                yield mtype, msg._timestamp, (msg.get_srcSystem(), msg.get_srcComponent()), \
                    msg, skipped, 0
                if now_buffered == 0:        # in step again
                    pos, expected = now, mav.expected_length
                    last_t, last_msg = msg._timestamp, msg
                    break
    except OSError as exc:
        raise LogError(f"{path}: read error: {exc.strerror or exc}") from None
    finally:
        data.close()
        fh.close()


# The MAVLink types `_MavlinkHandler` converts (the others only count, and give their
# time_boot_ms to the restart rule).
_TLOG_DECODED = frozenset(_PASS_THROUGH) | {"GLOBAL_POSITION_INT", "SERVO_OUTPUT_RAW"}


def _open_tlog(path: Path, vehicle, pwm_range_us, motor_map):
    notes: list[str] = []
    if vehicle is None:
        vehicle = _select_vehicle(path, notes)
    stats = SourceStats(format="tlog", vehicle=vehicle, notes=notes)
    conn = _TlogConnection(path)
    tail: dict[str, int] = {"bytes": 0}
    events = _tlog_events(conn, path, tail, vehicle, _TLOG_DECODED, decode_values=True)
    head = []
    for ev in events:                   # read up to the first valid message now
        head.append(ev)
        if ev[0] != "BAD_DATA":
            break
    else:
        conn.close()
        raise LogError(f"{path}: no valid MAVLink message: not a MCAP, tlog or ULog file")
    handler = _MavlinkHandler(stats, motor_map, pwm_range_us, _PASS_THROUGH)

    def records() -> Iterator[Record]:
        clock = _Clock(relative=True)
        # _Clock's state, kept in locals while reading
        t0, first, last, steps_back, largest_back = None, None, -math.inf, 0, 0.0
        handle = handler.handle
        handle_values = handler.handle_values
        restart = handler._restart
        boot = handler._boot
        specs: dict[str, tuple] = {}          # type -> handler.value_spec
        classes = {c.msgname: c for c in _mavlink2_module().mavlink_map.values()}
        src_keys: dict[tuple, str] = {}       # (sys, comp) -> "sys/comp"
        other, ignored = stats.other_sources, stats.ignored
        bad_frames = bad_bytes = skips = skipped_bytes = 0
        try:
            for mtype, t_raw, src, msg, skipped, nbad in chain(head, events):
                if skipped:             # an unparseable block: one bad "message"
                    stats.messages_total += 1
                    stats.messages_bad += 1
                    skips += 1
                    skipped_bytes += skipped
                stats.messages_total += 1
                if mtype == "BAD_DATA":
                    stats.messages_bad += 1
                    bad_frames += 1
                    bad_bytes += nbad
                    continue
                if t0 is None:          # _Clock, inline
                    t0 = t_raw
                t = t_raw - t0
                if t < last:
                    steps_back += 1
                    if last - t > largest_back:
                        largest_back = last - t
                    t = last
                if first is None:
                    first = t
                last = t
                if msg is None:         # not the vehicle's: what handle does with it
                    key = src_keys.get(src)
                    if key is None:
                        key = src_keys[src] = f"{src[0]}/{src[1]}"
                    other[key] = other.get(key, 0) + 1
                    ignored[mtype] = ignored.get(mtype, 0) + 1
                    continue
                if type(msg) is tuple:  # the vehicle's, decoded to values
                    spec = specs.get(mtype)
                    if spec is None:
                        spec = specs[mtype] = handler.value_spec(mtype,
                                                                 classes[mtype].fieldnames)
                    yield from handle_values(t, mtype, msg, spec)
                    continue
                if msg is _NO_STAMP or type(msg) is _Stamp:
                    # the vehicle's, not converted: what handle does with it
                    if msg is not _NO_STAMP:
                        tb = msg.time_boot_ms   # _restart, its no-jump case inline
                        prev = boot.get(mtype)
                        if prev is None or tb >= prev[0] - RESTART_MIN_JUMP_MS or \
                                prev[1] < handler._epoch:
                            boot[mtype] = (tb, handler._epoch)
                        else:
                            yield restart(t, mtype, tb)
                    ignored[mtype] = ignored.get(mtype, 0) + 1
                    continue
                yield from handle(t, src, mtype, msg)
            if tail["bytes"]:
                stats.messages_total += 1
                stats.messages_bad += 1
                notes.append(f"file ends inside a record ({tail['bytes']} bytes left): "
                             "truncated, counted as one bad message")
        finally:
            events.close()
            conn.close()
            clock.t0, clock.first, clock.last = t0, first, last
            clock.steps_back, clock.largest_step_back_s = steps_back, largest_back
        stats.duration_s = clock.duration_s
        if bad_frames:
            notes.append(f"{bad_frames} corrupt frames (BAD_DATA) skipped, {bad_bytes} bytes")
        if skips:
            notes.append(f"{skips} unparseable blocks skipped while re-synchronising on the "
                         f"tlog timestamps, {skipped_bytes} bytes (each counted as one bad "
                         "message)")
        if stats.other_sources:
            notes.append("messages of other sources ignored: " + ", ".join(
                f"{k} ({v})" for k, v in sorted(stats.other_sources.items())))
        if clock.note():
            notes.append(clock.note())
        handler.finish()

    return records(), stats


# --------------------------------------------------------------------------- MCAP


# Topics of the SITL's own log (sitl/vehicle/app.py) that replay reads: what the vehicle
# sent to the companion (/measurement) and what drove its motors (/applied). /truth (the
# plant's ground truth) is never read: it is counted as ignored like /events and /stats.
SITL_MEASUREMENT, SITL_APPLIED = "/measurement", "/applied"
# The companion's /events: its "reinit" records (the controller state re-initialised
# after stale telemetry, at the sample of time t_s) become REINIT records, so that
# replay re-initialises where the live companion did; its other events are counted as
# ignored.
COMPANION_EVENTS = "/events"


def _mcap_used(topic: str, encoding: str) -> bool:
    """The MCAP channels whose messages are decoded: JSON MAVLink, /command, /events
    (the companion's re-initialisations), and the SITL log's /measurement and
    /applied."""
    return encoding == "json" and (topic.startswith("/mavlink/") or topic in (
        "/command", COMPANION_EVENTS, SITL_MEASUREMENT, SITL_APPLIED))


def _nan_list(v, n: int) -> list:
    """n floats from a JSON list (null = NaN); ValueError if it is not n numbers."""
    if type(v) is not list or len(v) != n:
        raise ValueError(f"expected {n} numbers")
    return [math.nan if x is None else float(x) for x in v]


def _sitl_measurement(t_s: float, vehicle, d: dict, stats: SourceStats) -> list[Record]:
    """A SITL /measurement record {t_s, x_paper_noisy (12, paper frame, null where not
    measured), voltage_v, payload_kg [announcements, kg]} as the telemetry the vehicle
    sends for it: NAMED_VALUE_FLOAT payload_kg, LOCAL_POSITION_NED and ATTITUDE (NED /
    FRD, companion.link.frames), BATTERY_STATUS (mV), time_boot_ms from the sim time as the
    vehicle stamps it (round(1000 t))."""
    x = _nan_list(d["x_paper_noisy"], 12)
    t_sim = float(d["t_s"])
    v = d.get("voltage_v")
    v = math.nan if v is None else float(v)
    if not math.isfinite(t_sim):
        raise ValueError("t_s not finite")
    tb = int(round(t_sim * 1000.0))
    pos, vel, att, rates = ned_from_paper_state_floats(x)     # ned_from_paper_state's
    if _voltage_out_of_range(v):
        stats.voltage_out_of_range += 1
    # Payload announcements sent with this step (logs written before they were logged
    # have none), ahead of the ATTITUDE that ends the step, as on the wire.
    payload = d.get("payload_kg")
    announced = [_record(t_s, vehicle, "NAMED_VALUE_FLOAT",
                         SimpleNamespace(name="payload_kg", value=float(p)))
                 for p in payload if p is not None] if payload else None
    step = [
        _record(t_s, vehicle, "LOCAL_POSITION_NED", SimpleNamespace(
            time_boot_ms=tb, x=pos[0], y=pos[1], z=pos[2], vx=vel[0], vy=vel[1], vz=vel[2])),
        _record(t_s, vehicle, "BATTERY_STATUS", SimpleNamespace(
            voltages=battery_voltages_mv(v))),
        _record(t_s, vehicle, "ATTITUDE", SimpleNamespace(
            time_boot_ms=tb, roll=att[0], pitch=att[1], yaw=att[2], rollspeed=rates[0],
            pitchspeed=rates[1], yawspeed=rates[2]))]
    return announced + step if announced else step


def _open_mcap(path: Path, vehicle, pwm_range_us, motor_map):
    from .mcaplog import CHANNEL, PLAIN_MAX, json_loads, plain_reader, scan_blocks
    from orjson import JSONDecodeError as orjson_error, loads as orjson_loads
    vehicle = (1, 1) if vehicle is None else vehicle
    stats = SourceStats(format="mcap", vehicle=vehicle)
    handler = _MavlinkHandler(stats, motor_map, pwm_range_us, _MAV_PASS_THROUGH)
    try:
        fh = path.open("rb")
    except OSError as exc:
        raise LogError(f"{path}: {exc.strerror or exc}") from None

    def records() -> Iterator[Record]:
        clock = _Clock(relative=False)
        # _Clock's state, kept in locals while reading (t0 = 0: the log time as it is)
        first, last, steps_back, largest_back = None, -math.inf, 0, 0.0
        # channel id -> (topic, what it is: MAVLink type for /mavlink/<TYPE>, "" for
        # /command, the topic for the SITL's, None for a topic not read), and for the
        # hot MAVLink types a `plain_reader` of their payloads)
        channels: dict[int, tuple] = {}
        unknown = ("?", None, None)
        plain_readers = {k: plain_reader(KIND_FIELDS[k], lists) for k, lists in (
            ("ATTITUDE", ()), ("LOCAL_POSITION_NED", ()),
            ("ACTUATOR_CONTROL_TARGET", ("controls",)))}
        ignored, used = stats.ignored, stats.messages_used
        handle_dict = handler.handle_dict
        nan = math.nan
        sitl_notes = set()
        try:
            try:
                # mcaplog.scan_blocks reads the file as mcap's StreamReader does, without
                # copying the payload of the messages of other topics (counted only)
                for block in scan_blocks(fh, _mcap_used):
                    for ev in block:
                        if ev[0] == CHANNEL:
                            topic = ev[2]
                            what = None
                            if _mcap_used(topic, ev[3]):
                                what = (topic[9:] if topic.startswith("/mavlink/")
                                        else "" if topic == "/command" else topic)
                            channels[ev[1]] = (topic, what, plain_readers.get(what))
                            continue
                        stats.messages_total += 1
                        topic, what, plain = channels.get(ev[1], unknown)
                        t = ev[2] / 1e9             # _Clock, inline
                        if t < last:
                            steps_back += 1
                            if last - t > largest_back:
                                largest_back = last - t
                            t = last
                        if first is None:
                            first = t
                        last = t
                        if what is None:
                            ignored[topic] = ignored.get(topic, 0) + 1
                            continue
                        pl = ev[3]
                        if plain is not None:
                            # numbers only (the usual payload): json.loads' dict, without
                            # nulls to turn back into NaN
                            d = plain(pl)
                            if d is not None:
                                yield from handle_dict(t, what, d)
                                continue
                        d = None
                        if not what:
                            # /command: orjson's reading when the two fields used are
                            # numbers below 2**63 (then json's; see mcaplog.plain_reader)
                            try:
                                d = orjson_loads(pl)
                                if type(d) is not dict or \
                                        not hypot(d["time_usec"], *d["u_pwm"]) < PLAIN_MAX:
                                    d = None
                            except (orjson_error, KeyError, TypeError, ValueError,
                                    OverflowError):
                                d = None
                        if d is None:
                            try:
                                d = json_loads(pl)
                                if type(d) is not dict:
                                    raise ValueError("not a JSON object")
                            except (ValueError, UnicodeDecodeError):
                                stats.messages_bad += 1
                                continue
                        if what:
                            if what[0] != "/":
                                # JSON null back to NaN (_none_to_nan), common values
                                # directly; nothing to do without a null, but copying
                                # lists (one list, not nested: just a copy)
                                if b"null" in pl or pl.count(b"[") > 1:
                                    for k, v in d.items():
                                        if v is None:
                                            d[k] = nan
                                        elif type(v) is list:
                                            d[k] = _none_to_nan(v)
                                yield from handle_dict(t, what, d)
                                continue
                            if what == COMPANION_EVENTS:
                                tr = d.get("t_s")
                                if (d.get("kind") != "reinit" or type(tr) not in (int, float)
                                        or not math.isfinite(tr)):
                                    ignored[topic] = ignored.get(topic, 0) + 1
                                    continue
                                used[topic] = used.get(topic, 0) + 1
                                yield _record(t, vehicle, "REINIT",
                                              SimpleNamespace(t_s=float(tr)))
                                continue
                            try:
                                if what == SITL_MEASUREMENT:
                                    recs = _sitl_measurement(t, vehicle, d, stats)
                                else:                # SITL_APPLIED: the vehicle's outputs
                                    norm = tuple(_nan_list(d["controls"], 4))
                                    raw = tuple(_nan_list(d["u_pwm"], 4))
                                    recs = [_record(t, vehicle, "MOTORS", SimpleNamespace(
                                        norm=norm, raw=raw))]
                                    stats.has_motor_outputs = True
                            except (KeyError, AttributeError, TypeError, ValueError,
                                    OverflowError):
                                stats.messages_bad += 1
                                continue
                            if what not in sitl_notes:
                                sitl_notes.add(what)
                            used[topic] = used.get(topic, 0) + 1
                            yield from recs
                            continue
                        try:
                            u = d["u_pwm"]
                            if type(u) is list and len(u) == 4:
                                u0, u1, u2, u3 = u      # the general case's conversions
                                u = (float(nan if u0 is None else u0),
                                     float(nan if u1 is None else u1),
                                     float(nan if u2 is None else u2),
                                     float(nan if u3 is None else u3))
                            else:
                                u = tuple(float(nan if x is None else x) for x in u)
                                if len(u) != 4:
                                    raise ValueError("u_pwm: expected 4 values")
                            tu = d["time_usec"]
                            cmd = SimpleNamespace(u_pwm=u, time_usec=nan if tu is None else tu)
                        except (KeyError, AttributeError, TypeError, ValueError):
                            stats.messages_bad += 1
                            continue
                        used[topic] = used.get(topic, 0) + 1
                        stats.has_motor_outputs = True
                        yield _record(t, vehicle, "COMMAND", cmd)
            except OSError as exc:
                raise LogError(f"{path}: read error: {exc.strerror or exc}") from None
            except Exception as exc:    # noqa: BLE001
                # The mcap reader and its decompressors raise many types on a damaged
                # or cut file (McapError, EOFError, struct.error, lz4 RuntimeError...):
                # the stream ends there, as for a log cut short by a kill.
                stats.messages_bad += 1
                stats.notes.append(f"file damaged or truncated after {stats.messages_total} "
                                   f"messages ({type(exc).__name__}): rest skipped")
        finally:
            fh.close()
            clock.t0, clock.first, clock.last = 0.0, first, last
            clock.steps_back, clock.largest_step_back_s = steps_back, largest_back
        stats.duration_s = clock.duration_s
        if clock.note():
            stats.notes.append(clock.note())
        if SITL_MEASUREMENT in sitl_notes:
            stats.notes.append(
                "SITL log: telemetry from /measurement (what the vehicle sent the companion, "
                "as LOCAL_POSITION_NED, ATTITUDE and BATTERY_STATUS at every step, and the "
                "payload announcements sent with it), motor commands from /applied"
                + ("" if SITL_APPLIED in sitl_notes else " (none in this log)")
                + "; /truth (the plant's ground truth) not read")
        handler.finish()

    return records(), stats


# --------------------------------------------------------------------------- ULog


def _ulog_cut_bytes(path: Path) -> int:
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


def _ulog_topic(ulog, name: str):
    return next((d for d in ulog.data_list if d.name == name and d.multi_id == 0), None)


def _open_ulog(path: Path, vehicle, pwm_range_us, motor_map):
    try:
        from pyulog import ULog
    except ImportError:
        raise LogError(f"{path}: reading a ULog needs the pyulog package "
                       "(pip install pyulog)") from None
    try:
        ulog = ULog(str(path))
    except OSError as exc:
        raise LogError(f"{path}: {exc.strerror or exc}") from None
    except Exception as exc:            # noqa: BLE001
        # pyulog raises whatever its parser hits on a damaged header (struct.error,
        # IndexError, ValueError, UnicodeDecodeError...)
        raise LogError(f"{path}: cannot parse ULog ({type(exc).__name__}: "
                       f"{str(exc).splitlines()[0] if str(exc) else ''})") from None
    vehicle = (1, 1) if vehicle is None else vehicle
    stats = SourceStats(format="ulog", vehicle=vehicle)
    notes = stats.notes
    t0_us = int(ulog.start_timestamp)
    # (timestamp_us, topic order, sample index, Record)
    items: list[tuple[int, int, int, Record]] = []

    def t_of(ts_us: int) -> float:
        return (int(ts_us) - t0_us) / 1e6

    used_names = set()

    # -- vehicle_attitude -> ATTITUDE
    att = _ulog_topic(ulog, "vehicle_attitude")
    if att is not None:
        used_names.add(att.name)
        d = att.data
        ts = d["timestamp"].astype(np.int64)
        q = np.stack([d[f"q[{i}]"] for i in range(4)], axis=-1).astype(float)
        roll, pitch, yaw = euler_zyx_from_quat(q)
        if "rollspeed" in d:            # PX4 before v1.9 logged the rates here
            rates = np.stack([d["rollspeed"], d["pitchspeed"], d["yawspeed"]],
                             axis=-1).astype(float)
        else:
            rates = np.full((len(ts), 3), np.nan)
            av = _ulog_topic(ulog, "vehicle_angular_velocity")
            if av is None:
                notes.append("no vehicle_angular_velocity: ATTITUDE rates are NaN")
            else:
                used_names.add(av.name)
                av_ts = av.data["timestamp"].astype(np.int64)
                av_xyz = np.stack([av.data[f"xyz[{i}]"] for i in range(3)],
                                  axis=-1).astype(float)
                # latest rate sample at or before each attitude sample (causal, as live)
                j = np.searchsorted(av_ts, ts, side="right") - 1
                ok = (j >= 0)
                ok[ok] &= (ts[ok] - av_ts[j[ok]]) <= ULOG_RATE_MAX_AGE_S * 1e6
                rates[ok] = av_xyz[j[ok]]
                stats.messages_used[av.name] = int(np.unique(j[ok]).size)
                _bump(stats.ignored, av.name, len(av_ts) - stats.messages_used[av.name])
                if (~ok).any():
                    notes.append(f"{int((~ok).sum())} ATTITUDE samples without a "
                                 f"vehicle_angular_velocity sample in the "
                                 f"{ULOG_RATE_MAX_AGE_S:g} s before: rates NaN")
        for k in range(len(ts)):
            items.append((int(ts[k]), 0, k, Record(t_of(ts[k]), vehicle, "ATTITUDE",
                          SimpleNamespace(time_boot_ms=int(ts[k]) // 1000,
                                          roll=float(roll[k]), pitch=float(pitch[k]),
                                          yaw=float(yaw[k]), rollspeed=float(rates[k, 0]),
                                          pitchspeed=float(rates[k, 1]),
                                          yawspeed=float(rates[k, 2])))))
        stats.messages_used[att.name] = len(ts)
    else:
        notes.append("no vehicle_attitude topic: no ATTITUDE")

    # -- vehicle_local_position -> LOCAL_POSITION_NED (position valid only)
    lp = _ulog_topic(ulog, "vehicle_local_position")
    if lp is not None:
        used_names.add(lp.name)
        d = lp.data
        ts = d["timestamp"].astype(np.int64)
        n = len(ts)
        pos = np.stack([d["x"], d["y"], d["z"]], axis=-1).astype(float)
        vel = np.stack([d["vx"], d["vy"], d["vz"]], axis=-1).astype(float)
        valid = np.ones(n, bool)
        for f in ("xy_valid", "z_valid"):
            if f in d:
                valid &= d[f].astype(bool)
        if "v_xy_valid" in d:
            vel[~d["v_xy_valid"].astype(bool), 0:2] = np.nan
        if "v_z_valid" in d:
            vel[~d["v_z_valid"].astype(bool), 2] = np.nan
        for k in np.flatnonzero(valid):
            items.append((int(ts[k]), 1, int(k), Record(
                t_of(ts[k]), vehicle, "LOCAL_POSITION_NED",
                SimpleNamespace(time_boot_ms=int(ts[k]) // 1000, x=float(pos[k, 0]),
                                y=float(pos[k, 1]), z=float(pos[k, 2]), vx=float(vel[k, 0]),
                                vy=float(vel[k, 1]), vz=float(vel[k, 2])))))
        stats.messages_used[lp.name] = int(valid.sum())
        if (~valid).any():
            stats.ignored[f"{lp.name} (xy or z not valid)"] = int((~valid).sum())
            notes.append(f"{int((~valid).sum())} vehicle_local_position samples skipped: "
                         "xy_valid or z_valid false")

    # -- battery_status -> BATTERY_STATUS
    bat = _ulog_topic(ulog, "battery_status")
    if bat is not None:
        used_names.add(bat.name)
        d = bat.data
        key = "voltage_v" if "voltage_v" in d else "voltage_filtered_v"
        ts = d["timestamp"].astype(np.int64)
        for k in range(len(ts)):
            v = float(d[key][k])
            if _voltage_out_of_range(v):
                stats.voltage_out_of_range += 1
            items.append((int(ts[k]), 2, k, Record(t_of(ts[k]), vehicle, "BATTERY_STATUS",
                          SimpleNamespace(voltages=battery_voltages_mv(v)))))
        stats.messages_used[bat.name] = len(ts)
        if key != "voltage_v":
            notes.append("battery_status has no voltage_v: voltage_filtered_v used")

    # -- actuator_outputs -> MOTORS
    ao = _ulog_topic(ulog, "actuator_outputs")
    if ao is not None:
        used_names.add(ao.name)
        d = ao.data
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
            items.append((int(ts[k]), 3, k, Record(t_of(ts[k]), vehicle, "MOTORS",
                          SimpleNamespace(norm=tuple(float(x) for x in norm[k]),
                                          raw=tuple(float(x) for x in raw[k])))))
        stats.messages_used[ao.name] = len(ts)
        stats.has_motor_outputs = len(ts) > 0

    # -- logged messages -> STATUSTEXT
    logged = list(ulog.logged_messages)
    for k, m in enumerate(logged):
        items.append((int(m.timestamp), 4, k, Record(t_of(m.timestamp), vehicle, "STATUSTEXT",
                      SimpleNamespace(text=_text(m.message)))))
    if logged:
        stats.messages_used["logged_messages"] = len(logged)
    tagged = sum(len(v) for v in getattr(ulog, "logged_messages_tagged", {}).values())
    if tagged:
        stats.ignored["logged_messages_tagged"] = tagged

    for dset in ulog.data_list:
        n = len(dset.data["timestamp"])
        stats.messages_total += n
        if dset.name in used_names and dset.multi_id == 0:
            continue
        _bump(stats.ignored, dset.name if dset.multi_id == 0
              else f"{dset.name}[{dset.multi_id}]", n)
    stats.messages_total += len(logged) + tagged

    items.sort(key=lambda it: it[:3])
    if items and items[0][0] < t0_us:
        notes.append(f"{sum(1 for it in items if it[0] < t0_us)} samples stamped before the "
                     "log start: t_s clamped to 0")
    if items and t0_us > ULOG_EPOCH_US:
        notes.append("ULog clock is Unix time (SITL): time_boot_ms = timestamp // 1000 is "
                     f"{t0_us // 1000} ms at the start, beyond MAVLink's uint32")
    cut = _ulog_cut_bytes(path)
    if cut:
        stats.messages_total += 1
        stats.messages_bad += 1
        notes.append(f"file ends inside a message ({cut} bytes left): truncated, counted as "
                     "one bad message")
    if ulog.file_corruption:
        stats.messages_bad += 1
        notes.append("pyulog found corrupt data (skipped; counted once: pyulog gives no count)")
    if ulog.dropouts:
        notes.append(f"{len(ulog.dropouts)} logging dropouts, "
                     f"{sum(x.duration for x in ulog.dropouts)} ms in all")

    def records() -> Iterator[Record]:
        clock = _Clock(relative=False)
        for _, _, _, rec in items:
            t = clock(max(rec.t_s, 0.0))
            yield rec if t == rec.t_s else Record(t, rec.src, rec.kind, rec.data)
        stats.duration_s = clock.duration_s

    return records(), stats


# --------------------------------------------------------------------------- entry point


def _check_args(vehicle, pwm_range_us, motor_map) -> None:
    if vehicle is not None and (len(vehicle) != 2 or not all(
            isinstance(v, (int, np.integer)) and 0 <= v <= 255 for v in vehicle)):
        raise ConfigError(f"vehicle {vehicle!r}: expected (system, component), ints 0..255")
    lo, hi = (float(x) for x in pwm_range_us)
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise ConfigError(f"pwm_range_us {pwm_range_us!r}: expected (min, max) us, min < max")
    if len(motor_map) != 4 or len(set(motor_map)) != 4 or not all(
            isinstance(c, (int, np.integer)) and 1 <= c <= 16 for c in motor_map):
        raise ConfigError(f"motor_map {motor_map!r}: expected 4 distinct output channels "
                          "1..16")


def detect_format(path: Path) -> str:
    """The format of a log file from its content: "mcap", "ulog" or "tlog"; LogError
    if it is none of them (or missing, a directory, unreadable, empty)."""
    path = Path(path)
    if not path.exists():
        raise LogError(f"{path}: no such file")
    if path.is_dir():
        raise LogError(f"{path}: is a directory, not a log file")
    try:
        size = path.stat().st_size
        with path.open("rb") as fh:
            head = fh.read(HEAD_BYTES)
    except OSError as exc:
        raise LogError(f"{path}: {exc.strerror or exc}") from None
    if size == 0:
        raise LogError(f"{path}: empty file")
    if head.startswith(MCAP_MAGIC):
        return "mcap"
    if head.startswith(ULOG_MAGIC):
        return "ulog"
    if _looks_like_tlog(head, size):
        return "tlog"
    raise LogError(f"{path}: not a MCAP, tlog or ULog file")


def open_log(path, *, vehicle: tuple[int, int] | None = None,
             pwm_range_us: tuple[float, float] = (1000.0, 2000.0),
             motor_map: tuple[int, int, int, int] = (1, 2, 3, 4),
             ) -> tuple[Iterator[Record], SourceStats]:
    """Open a MCAP, tlog or ULog file: (lazy record iterator, stats filled as it runs).

    vehicle: (system, component) to take telemetry from; None = the one with the most
    non-GCS heartbeats (MAVLink logs). pwm_range_us: (min, max) PWM of the motor outputs,
    us. motor_map[i]: 1-based output channel that drives paper motor i+1.
    Raises LogError (missing, unreadable or unrecognised file), ConfigError (bad
    arguments)."""
    _check_args(vehicle, pwm_range_us, motor_map)
    path = Path(path)
    fmt = detect_format(path)
    vehicle = None if vehicle is None else (int(vehicle[0]), int(vehicle[1]))
    pwm = (float(pwm_range_us[0]), float(pwm_range_us[1]))
    mm = tuple(int(c) for c in motor_map)
    opener = {"mcap": _open_mcap, "tlog": _open_tlog, "ulog": _open_ulog}[fmt]
    try:
        return opener(path, vehicle, pwm, mm)
    except OSError as exc:
        raise LogError(f"{path}: {exc.strerror or exc}") from None


def read_all(path, **kwargs) -> tuple[list[Record], SourceStats]:
    """All records in a list, and the complete stats."""
    it, stats = open_log(path, **kwargs)
    return list(it), stats


__all__ = ["KINDS", "KIND_FIELDS", "LogError", "Record", "SourceStats", "battery_voltages_mv",
           "detect_format", "euler_zyx_from_quat", "normalise_pwm", "open_log", "read_all"]

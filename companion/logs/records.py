"""The common types of the log readers: `Record`, `Damage`, `SourceStats`, `LogError`.

Shell code (no I/O here, but the units of the wire). Every format module
(`mcap_source`, `tlog`, `ulog`) turns its file into one time-ordered stream of
`Record(t_s, src, kind, data)`, with `data` a SimpleNamespace holding exactly the fields
of `KIND_FIELDS[kind]`, named and scaled as the MAVLink fields that
`link.TelemetryAssembler` reads (rad, rad/s, m, m/s, mV, FRD body, NED earth), and fills
a `SourceStats` as the stream is consumed.

Damage: a stretch of a file that could not be read (a damaged MCAP chunk, bytes of a
tlog that frame no valid record, a file cut inside a record) is one `Damage` in
`SourceStats.damage`, in file order, complete when the stream is exhausted:

    Damage(t_start_s, t_end_s, what, lost)

- t_start_s: the log time (the stream's t_s clock) of the last message read before the
  stretch, or -inf when the stretch is at the start of the file;
- t_end_s: the log time of the first message read after it, or +inf when nothing could
  be read after it (a cut file);
- every message lost in the stretch has its log time in [t_start_s, t_end_s];
- what: one line (where in the file, how many bytes, why);
- lost: messages known to be lost in it, by type or topic, where the file tells (an
  MCAP chunk's message index records, when they survived); {} where it does not.

Each stretch also counts as one bad message (`messages_bad`). Where the file says how
many messages it held in all (an MCAP's summary, when it survived), the messages lost
in all are in `SourceStats.messages_lost` (topic -> count).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any, NamedTuple

import numpy as np

from companion.core.config import ConfigError

VOLTAGE_MIN_V, VOLTAGE_MAX_V = 3.0, 60.0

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


class LogError(ConfigError):
    """A log file is missing, unreadable or not a MCAP, tlog or ULog file (one line)."""


class Record(NamedTuple):
    t_s: float                  # log time, s, non-decreasing over the stream
    src: tuple[int, int]        # (system, component) of the sender
    kind: str                   # one of KINDS
    data: SimpleNamespace       # the fields of KIND_FIELDS[kind]


class Damage(NamedTuple):
    """A stretch of the file that could not be read (see the module doc)."""
    t_start_s: float            # log time of the last message read before it (-inf: none)
    t_end_s: float              # log time of the first message read after it (+inf: none)
    what: str                   # one line: where, how many bytes, why
    lost: dict                  # messages known lost, type or topic -> count ({}: unknown)

    def describe(self) -> str:
        span = f"t={self.t_start_s:.3f}..{self.t_end_s:.3f} s"
        lost = ", ".join(f"{k} {v}" for k, v in sorted(self.lost.items()))
        return f"{span}: {self.what}" + (f" (lost: {lost})" if lost else "")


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
    damage: list[Damage] = field(default_factory=list)   # unreadable stretches, in order
    # messages lost in all, by type or topic, where the file says how many it held (an
    # MCAP's summary statistics against the messages read); {}: none lost, or unknown
    messages_lost: dict[str, int] = field(default_factory=dict)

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
        lines += [f"damage: {d.describe()}" for d in self.damage[:5]]
        if len(self.damage) > 5:
            lines.append(f"damage: and {len(self.damage) - 5} more stretches")
        if self.messages_lost:
            lines.append("lost: " + fmt(self.messages_lost))
        return "\n".join(lines)


def bump(d: dict[str, int], key: str, n: int = 1) -> None:
    d[key] = d.get(key, 0) + n


class DamageLog:
    """Collects the unreadable stretches of one file as it is read: `damaged(what,
    t_last_good)` where damage is met (t_last_good: the log time of the last good
    message, -inf for none), `good(t_s)` at the next good message while one is `open`;
    consecutive damage is one stretch. `finish()` closes an open one at +inf."""

    def __init__(self, stats: SourceStats):
        self.stats = stats
        self.open = False
        self._start = -math.inf
        self._parts: list[str] = []
        self._lost: dict[str, int] = {}

    def damaged(self, what: str, t_last_good: float) -> None:
        if not self.open:
            self.open = True
            self._start, self._parts, self._lost = t_last_good, [], {}
            self.stats.messages_bad += 1
        self._parts.append(what)

    def add_lost(self, lost: dict) -> None:
        """Messages known lost in the open stretch (an MCAP message index after a bad
        chunk)."""
        if self.open:
            for k, v in lost.items():
                self._lost[k] = self._lost.get(k, 0) + v

    def good(self, t_s: float) -> None:
        """Close the open stretch at the log time of the first good message after it."""
        if self.open:
            self.open = False
            parts = self._parts
            what = parts[0] if len(parts) == 1 else f"{parts[0]}; and {len(parts) - 1} more"
            self.stats.damage.append(Damage(self._start, t_s, what, self._lost))

    def finish(self) -> None:
        self.good(math.inf)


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


def normalise_pwm_ints(raw: tuple, pwm_range_us: tuple[float, float]) -> tuple:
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


def voltage_out_of_range(v: float) -> bool:
    return not (VOLTAGE_MIN_V <= v <= VOLTAGE_MAX_V)       # NaN counts as out of range


def text(v: Any) -> str:
    if isinstance(v, (bytes, bytearray)):
        v = bytes(v).decode(errors="replace")
    return str(v).rstrip("\x00")


def none_to_nan(v: Any) -> Any:
    """JSON null (the MCAP writer's NaN) back to NaN, also inside lists."""
    if v is None:
        return math.nan
    if isinstance(v, list):
        return [math.nan if x is None else none_to_nan(x) if isinstance(x, list) else x
                for x in v]
    return v


class Clock:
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

"""A wire fuzzer for the two processes: malformed and hostile MAVLink datagrams into
`lpvftc companion` and `lpvftc sitl` through their real UDP sockets, on loopback only.

Generators (pure: functions of a seeded `numpy.random.Generator` and a context):
    `companion_hostile(kind, rng, ctx)` what a hostile vehicle side sends the companion;
    `sitl_hostile(kind, rng, ctx)`      what a hostile companion side sends the vehicle.
    Each returns a list of `Hostile(kind, sub, data, expect)`: the datagram bytes, the
    sub-kind (what exactly was done), and `expect`, the rejection the receiving process
    must count for it (a key of COMPANION_COUNTERS / SITL_COUNTERS), or None when the
    datagram may be accepted (then only liveness and the output are checked).
    Valid parts are built with pymavlink (MAVLink 2, dialect common), then corrupted.

Kinds (KINDS): garbage, bad_crc, truncated, oversized (up to MAX_DATAGRAM bytes),
unknown_msgid, wrong_source, non_finite, battery (0 V, 60 V, 65535 mV "unknown"; the
companion only), bad_text (invalid UTF-8 in char fields; the companion only),
bad_command (negative, > 1, wrong target, wrong group; the vehicle only), time_back,
time_stall, time_forward, duplicate, reorder, flood (10x the normal rate), mavlink1,
signed (signed frames while signing is off).

Sessions against the real processes (sockets, a child process, wall clock) are in
`sitl.tools.fuzz_session`, which checks what these datagrams must not do.
"""
from __future__ import annotations

import math
import os
import struct
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from companion.core.mission import reference_at  # noqa: E402
from companion.link.battery import UINT16_MAX  # noqa: E402
from companion.link.framing import MAX_DATAGRAM_BYTES, frame_length  # noqa: E402
from companion.link.frames import ned_from_paper_state  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
LOOPBACK = "127.0.0.1"
GAINS = ROOT / "gains" / "scenario2.json"
SCENARIO = ROOT / "sitl" / "scenarios" / "scenario2.toml"
PAYLOAD_KG = 0.2                  # scenario 2: 1.6 kg at take-off, airframe 1.4 kg
VEHICLE = (1, 1)                  # system, component of the vehicle
COMPANION = (1, 191)              # system, component of the companion
STEP_MS = 10                      # one step of the 100 Hz control loop
MAX_DATAGRAM = 65507              # largest UDP payload over IPv4
MAX_FRAME_V2 = 10 + 255 + 2 + 13  # header, payload, CRC, signature
STALL_S = 1.0                     # no output this long while fed = a stall
LOCKSTEP_TIMEOUT_S = 0.5          # sitl: wall s it waits for a step's command (its default)
STEP_WAIT_S = 0.02                # companion: wait at most this long for a step's command
RECOVER_STEPS = 10                # clean steps answered in a row after the fuzz = recovered
RECOVER_MAX_S = 15.0              # longest wait for that
START_TIMEOUT_S = 90.0            # process start-up on a loaded machine
STOP_TIMEOUT_S = 30.0             # SIGTERM to exit, /stats written
FLOOD_FACTOR = 10                 # flood: 10x the normal datagrams of a step
REPRO_KEEP = 40                   # datagrams kept as a crash reproducer
HOSTILE_PER_STEP = 5              # mean hostile datagrams per step
HEADER_V2 = 10
HEADER_V1 = 6

COMMON_KINDS = ("garbage", "bad_crc", "truncated", "oversized", "unknown_msgid",
                "wrong_source", "non_finite", "time_back", "time_stall", "duplicate",
                "reorder", "flood", "mavlink1", "signed")
COMPANION_KINDS = COMMON_KINDS + ("battery", "bad_text", "time_forward")
SITL_KINDS = COMMON_KINDS + ("bad_command", "time_forward")
KINDS = tuple(dict.fromkeys(COMPANION_KINDS + SITL_KINDS))

# Rejection vocabulary -> where each process counts it in its /stats record.
COMPANION_COUNTERS = {
    "bad_data": ("rejected", "bad data"),
    "other_source": ("other_sources",),
    "attitude_not_increasing": ("rejected", "attitude timestamp not increasing"),
    "battery_unknown": ("rejected", "battery_status without pack voltage"),
    "partial_frame": ("rejections", "framing", "partial frame dropped"),
    "oversized_datagram": ("rejections", "framing", "oversized datagram"),
}
SITL_COUNTERS = {
    "bad_data": [("bad_data", "companion"), ("ignored", "BAD_DATA")],
    "unknown_id": ("ignored", "UNKNOWN*"),
    "wrong_source": ("commands_rejected", "wrong_source"),
    "partial_frame": ("rejections", "framing", "partial frame dropped"),
    "oversized_datagram": ("rejections", "framing", "oversized datagram"),
    "non_finite": ("commands_rejected", "non_finite"),
    "out_of_range": ("commands_rejected", "out_of_range"),
    "wrong_target": ("commands_rejected", "wrong_target"),
    "wrong_group": ("commands_rejected", "wrong_group"),
    # a command for another step: before its step is due it is "future", once the
    # step has its command (the genuine one went first) it is "stale"
    "other_step": {("commands_stale",), ("commands_future",)},
}
NASTY_FLOATS = (math.nan, math.inf, -math.inf, -math.nan)
HUGE_FLOAT = 3.4e38               # largest float32, finite


@dataclass(frozen=True)
class Hostile:
    kind: str
    sub: str
    data: bytes
    expect: str | None = None


# --------------------------------------------------------------------------- frames


def pack(msg, src: tuple[int, int], seq: int = 0, mavlink1: bool = False,
         rng: np.random.Generator | None = None) -> bytes:
    """One frame of `msg` as (system, component) src: MAVLink 2 (signed with a random
    key, link id and timestamp from `rng` if given) or MAVLink 1."""
    mav = mavlink2.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
    mav.seq = seq % 256
    if rng is not None:
        mav.signing.secret_key = rng.integers(0, 256, 32, dtype=np.uint8).tobytes()
        mav.signing.sign_outgoing = True
        mav.signing.link_id = int(rng.integers(0, 256))
        mav.signing.timestamp = int(rng.integers(1, 1 << 40))
    return bytes(msg.pack(mav, force_mavlink1=mavlink1))


def declared_length(frame: bytes) -> int:
    """Frame length its header announces (header + payload + CRC [+ signature])."""
    return frame_length(frame, 0)


def crc_of(frame: bytes, crc_extra: int) -> int:
    """X.25 CRC over the frame's header (without the magic) and payload, plus crc_extra."""
    n = (HEADER_V2 if frame[0] == mavlink2.PROTOCOL_MARKER_V2 else HEADER_V1) + frame[1]
    crc = mavlink2.x25crc(bytes(frame[1:n]))
    crc.accumulate(bytes([crc_extra]))
    return crc.crc


def with_bad_crc(frame: bytes, rng: np.random.Generator) -> bytes:
    """The frame with its CRC replaced by a different 16-bit value."""
    n = (HEADER_V2 if frame[0] == mavlink2.PROTOCOL_MARKER_V2 else HEADER_V1) + frame[1]
    old = int.from_bytes(frame[n:n + 2], "little")
    new = (old + int(rng.integers(1, 65536))) % 65536
    return frame[:n] + new.to_bytes(2, "little") + frame[n + 2:]


def truncated(frame: bytes, rng: np.random.Generator) -> bytes:
    """The first 3..len-1 bytes of the frame: shorter than its header says."""
    return frame[:int(rng.integers(3, len(frame)))]


def unknown_frame(rng: np.random.Generator, src: tuple[int, int]) -> bytes:
    """A MAVLink 2 frame with a message id the common dialect does not define, a random
    payload and a CRC computed with a random crc_extra (no one can know the right one)."""
    while True:
        msg_id = int(rng.integers(0, 1 << 24))
        if msg_id not in mavlink2.mavlink_map:
            break
    payload = rng.integers(0, 256, int(rng.integers(0, 256)), dtype=np.uint8).tobytes()
    hdr = struct.pack("<BBBBBBB", mavlink2.PROTOCOL_MARKER_V2, len(payload), 0, 0,
                      int(rng.integers(0, 256)), src[0], src[1]) + msg_id.to_bytes(3, "little")
    frame = hdr + payload
    return frame + crc_of(frame + b"\0\0", int(rng.integers(0, 256))).to_bytes(2, "little")


def garbage(rng: np.random.Generator, n: int) -> bytes:
    """n random bytes; a few of them MAVLink start markers, so that the parser tries
    to read headers out of it."""
    b = rng.integers(0, 256, n, dtype=np.uint8)
    marks = rng.integers(0, n, max(1, n // 64))
    b[marks] = rng.choice([mavlink2.PROTOCOL_MARKER_V1, mavlink2.PROTOCOL_MARKER_V2],
                          marks.size)
    return b.tobytes()


def _nasty(rng: np.random.Generator, n: int, huge: bool = True) -> list[float]:
    """n float fields of which at least one is NaN or +-inf (and maybe +-HUGE_FLOAT)."""
    pool = list(NASTY_FLOATS) + ([HUGE_FLOAT, -HUGE_FLOAT] if huge else [])
    vals = [float(v) for v in rng.normal(0.0, 0.1, n)]
    k = int(rng.integers(1, n + 1))
    for i in rng.choice(n, k, replace=False):
        vals[int(i)] = float(pool[int(rng.integers(0, len(pool)))])
    j = int(rng.integers(0, n))
    if math.isfinite(vals[j]):
        vals[j] = float(NASTY_FLOATS[int(rng.integers(0, len(NASTY_FLOATS)))])
    return vals


def _src_other(rng: np.random.Generator, expected: tuple[int, int]) -> tuple[int, int]:
    while True:
        src = (int(rng.integers(0, 256)), int(rng.integers(0, 256)))
        if src != expected:
            return src


# --------------------------------------------------------------------------- contexts


@dataclass
class VehicleStep:
    """The fuzzer's vehicle at one step: the genuine datagrams it has sent."""
    t_ms: int
    genuine: list              # datagrams of this step, ATTITUDE last
    previous: list             # those of the step before (for reorder)
    seq: int = 0


@dataclass
class CommandStep:
    """The fuzzer's companion at one step of the vehicle."""
    t_ms: int                  # time_boot_ms of the vehicle's step being answered
    controls: list             # the genuine 8 controls
    genuine: bytes             # the genuine command datagram
    previous: list             # earlier genuine command datagrams (most recent last)
    seq: int = 0


def _attitude(t_ms, vals=None, rng=None):
    v = vals if vals is not None else [float(x) for x in rng.normal(0.0, 0.01, 6)]
    return mavlink2.MAVLink_attitude_message(t_ms, *v)


def _command_msg(time_usec, controls, target=VEHICLE, group=0):
    return mavlink2.MAVLink_set_actuator_control_target_message(
        time_usec, group, target[0], target[1], list(controls))


# ------------------------------------------------------------- hostile: to the companion


def _companion_message(kind, rng, ctx: VehicleStep):
    """(message, src, expect) for the kinds carried by one well-formed message."""
    t, v = ctx.t_ms, VEHICLE
    between = t + int(rng.integers(1, STEP_MS))           # strictly between two steps
    if kind == "wrong_source":
        src = _src_other(rng, VEHICLE)
        choice = int(rng.integers(0, 4))
        if choice == 0:
            m = _attitude(between, [float(x) for x in rng.uniform(-3, 3, 6)])
        elif choice == 1:
            m = mavlink2.MAVLink_local_position_ned_message(
                between, *[float(x) for x in rng.uniform(-100, 100, 6)])
        elif choice == 2:
            m = mavlink2.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3)
        else:
            m = mavlink2.MAVLink_battery_status_message(
                0, 0, 0, 32767, [0] + [UINT16_MAX] * 9, -1, -1, -1, -1)
        return m, src, "other_source", ("attitude", "position", "heartbeat", "battery")[choice]
    if kind == "non_finite":
        choice = int(rng.integers(0, 3))
        if choice == 0:
            return _attitude(between, _nasty(rng, 6)), v, None, "attitude"
        if choice == 1:
            return (mavlink2.MAVLink_local_position_ned_message(between, *_nasty(rng, 6)),
                    v, None, "position")
        value = float(NASTY_FLOATS[int(rng.integers(0, len(NASTY_FLOATS)))])
        return (mavlink2.MAVLink_named_value_float_message(between, b"payload_kg", value),
                v, None, "payload_kg")
    if kind == "battery":
        mv = int([0, 60000, UINT16_MAX][int(rng.integers(0, 3))])
        sub = {0: "0V", 60000: "60V", UINT16_MAX: "unknown"}[mv]
        if rng.random() < 0.5:
            return (mavlink2.MAVLink_battery_status_message(
                0, 0, 0, 32767, [mv] + [UINT16_MAX] * 9, -1, -1, -1, -1), v,
                "battery_unknown" if mv == UINT16_MAX else None, f"battery_status {sub}")
        return (mavlink2.MAVLink_sys_status_message(0, 0, 0, 0, mv, -1, -1, 0, 0, 0, 0, 0, 0),
                v, None, f"sys_status {sub}")
    if kind == "bad_text":
        bad = bytes(int(b) for b in rng.integers(0xF8, 256, 10))     # never in UTF-8
        if rng.random() < 0.5:
            return (mavlink2.MAVLink_named_value_float_message(between, bad, 0.1), v, None,
                    "named_value_float name")
        return mavlink2.MAVLink_statustext_message(4, bad * 5), v, None, "statustext"
    if kind == "time_back":
        back = int(rng.integers(1, 1000)) * STEP_MS
        return _attitude(max(t - back, 0), rng=rng), v, "attitude_not_increasing", "attitude"
    if kind == "time_stall":
        return _attitude(t, rng=rng), v, "attitude_not_increasing", "attitude"
    if kind == "time_forward":
        ahead = int(rng.integers(10, 100_000)) * 1000
        return _attitude(t + ahead, rng=rng), v, None, "attitude"
    raise ValueError(kind)


def _repacked(kind: str, inner: str, m, src, expect, sub: str, rng, ctx) -> Hostile:
    """The message of an `inner` kind sent as MAVLink 1 or signed (kind "mavlink1" or
    "signed", when signing is off), with the rejection the inner kind expects."""
    data = pack(m, src, ctx.seq, mavlink1=kind == "mavlink1",
                rng=rng if kind == "signed" else None)
    return Hostile(kind, f"{inner} {sub}", data, expect)


def _oversized(rng, frame: bytes) -> Hostile:
    n = int(rng.integers(MAX_FRAME_V2 + 1, MAX_DATAGRAM + 1))
    if rng.random() < 0.5:
        # Over companion.link.framing.MAX_DATAGRAM_BYTES it is dropped whole, unparsed.
        return Hostile("oversized", "random", garbage(rng, n),
                       "oversized_datagram" if n > MAX_DATAGRAM_BYTES else "bad_data")
    reps = max(n // len(frame), 2)                     # one datagram, many frames
    return Hostile("oversized", "repeated frames", (frame * reps)[:MAX_DATAGRAM], None)


# ---------------------------------------------------------------- hostile: to the vehicle


def _sitl_message(kind, rng, ctx: CommandStep):
    usec = ctx.t_ms * 1000
    c, src = ctx.controls, COMPANION
    if kind == "wrong_source":
        vals = [float(x) for x in rng.uniform(0.0, 1.0, 4)] + [0.0] * 4
        return _command_msg(usec, vals), _src_other(rng, COMPANION), "wrong_source", "command"
    if kind == "non_finite":
        return _command_msg(usec, _nasty(rng, 4, huge=False) + [0.0] * 4), src, \
            "non_finite", "command"
    if kind == "bad_command":
        choice = int(rng.integers(0, 4))
        if choice < 2:                  # one motor negative, or above one
            vals = list(c[:4])
            over = float(10 ** rng.uniform(-2, 6))
            vals[int(rng.integers(0, 4))] = -over if choice == 0 else 1.0 + over
            return (_command_msg(usec, vals + [0.0] * 4), src, "out_of_range",
                    ("negative", "above one")[choice])
        if choice == 2:
            target = _src_other(rng, VEHICLE)
            return _command_msg(usec, c, target=target), src, "wrong_target", "wrong target"
        return (_command_msg(usec, c, group=int(rng.integers(1, 256))), src, "wrong_group",
                "wrong group")
    if kind == "time_back":
        back = int(rng.integers(1, 1000)) * STEP_MS * 1000
        return _command_msg(max(usec - back, 0), c), src, "other_step", "command"
    if kind == "time_stall":
        return _command_msg(usec, c), src, "other_step", "command again"
    if kind == "time_forward":
        ahead = int(rng.integers(1, 100_000)) * STEP_MS * 1000
        return _command_msg(usec + ahead, c), src, "other_step", "command"
    raise ValueError(kind)


@dataclass(frozen=True)
class _Side:
    """A hostile peer of one process, for the kinds both peers build alike: its own id,
    the message that bad_crc and truncated corrupt, its HEARTBEAT, the rejection an
    unknown message id gets, the inner kinds that mavlink1 and signed repack, and the
    builder of the kinds carried by one well-formed message."""
    src: tuple[int, int]
    carrier_sub: str
    carrier: object            # (rng, ctx) -> message
    heartbeat: tuple           # MAVLink_heartbeat_message arguments
    unknown_expect: str
    repacked: tuple
    message: object            # (kind, rng, ctx) -> (message, src, expect, sub)


_TO_COMPANION = _Side(VEHICLE, "attitude", lambda rng, ctx: _attitude(ctx.t_ms + 1, rng=rng),
                      (2, 12, 0, 0, 4, 3), "other_source",
                      ("wrong_source", "non_finite", "time_back", "time_stall", "battery"),
                      _companion_message)
_TO_SITL = _Side(COMPANION, "command",
                 lambda rng, ctx: _command_msg(ctx.t_ms * 1000, [0.0] * 8),
                 (18, 8, 0, 0, 4, 3), "unknown_id",
                 ("non_finite", "bad_command", "time_back", "time_forward"), _sitl_message)


def _hostile(kind: str, rng: np.random.Generator, ctx, side: _Side) -> list[Hostile]:
    """The datagrams of a kind that both peers build alike, with `side`'s ids and
    messages."""
    if kind == "garbage":
        return [Hostile(kind, "random", garbage(rng, int(rng.integers(1, 300))), "bad_data")]
    if kind in ("bad_crc", "truncated"):
        frame = pack(side.carrier(rng, ctx), side.src, ctx.seq)
        if kind == "bad_crc":
            return [Hostile(kind, side.carrier_sub, with_bad_crc(frame, rng), "bad_data")]
        return [Hostile(kind, side.carrier_sub, truncated(frame, rng), "partial_frame")]
    if kind == "oversized":
        hb = mavlink2.MAVLink_heartbeat_message(*side.heartbeat)
        return [_oversized(rng, pack(hb, side.src, ctx.seq))]
    if kind == "unknown_msgid":
        src = side.src if rng.random() < 0.5 else _src_other(rng, side.src)
        return [Hostile(kind, "unknown id", unknown_frame(rng, src), side.unknown_expect)]
    if kind in ("mavlink1", "signed"):
        inner = side.repacked[int(rng.integers(0, len(side.repacked)))]
        return [_repacked(kind, inner, *side.message(inner, rng, ctx), rng, ctx)]
    m, src, expect, sub = side.message(kind, rng, ctx)
    return [Hostile(kind, sub, pack(m, src, ctx.seq), expect)]


def companion_hostile(kind: str, rng: np.random.Generator, ctx: VehicleStep) -> list[Hostile]:
    """Hostile datagrams for the companion at step ctx (sent after the step's genuine
    datagrams, before its command is awaited)."""
    att = ctx.genuine[-1]
    if kind == "duplicate":
        return [Hostile(kind, "attitude", att, "attitude_not_increasing")]
    if kind == "reorder":
        late = [d for d in ctx.previous if d[0] == mavlink2.PROTOCOL_MARKER_V2]
        return [Hostile(kind, "previous step", d,
                        "attitude_not_increasing" if d is ctx.previous[-1] else None)
                for d in late]
    if kind == "flood":
        return [Hostile(kind, "copy of the step", d,
                        "attitude_not_increasing" if d is att else None)
                for d in (ctx.genuine * FLOOD_FACTOR)]
    return _hostile(kind, rng, ctx, _TO_COMPANION)


def sitl_hostile(kind: str, rng: np.random.Generator, ctx: CommandStep) -> list[Hostile]:
    """Hostile datagrams for the vehicle at step ctx. The fuzzer sends them after the
    genuine command of the step (so those that repeat it are stale), except
    `wrong_source` ones, sent before it: a vehicle that took a command from anyone would
    apply them."""
    if kind == "duplicate":
        return [Hostile(kind, "command", ctx.genuine, "other_step")]
    if kind == "reorder":
        return [Hostile(kind, "earlier command", d, "other_step") for d in ctx.previous[-2:]]
    if kind != "flood":
        return _hostile(kind, rng, ctx, _TO_SITL)
    out = []
    for i in range(FLOOD_FACTOR * 2):
        if i % 3 == 0:
            out.append(Hostile(kind, "command copy", ctx.genuine, "other_step"))
        elif i % 3 == 1:
            hb = mavlink2.MAVLink_heartbeat_message(*_TO_SITL.heartbeat)
            out.append(Hostile(kind, "heartbeat", pack(hb, COMPANION, ctx.seq + i)))
        else:
            ts = mavlink2.MAVLink_timesync_message(0, int(rng.integers(1, 1 << 62)))
            out.append(Hostile(kind, "timesync request", pack(ts, COMPANION, ctx.seq + i)))
    return out


class KindPicker:
    """Chooses kinds so that each gets about the same number of datagrams: the kind
    with the fewest so far, ties broken by the generator."""

    def __init__(self, kinds, rng: np.random.Generator):
        self.kinds = list(kinds)
        self.rng = rng
        self.sent = Counter({k: 0 for k in self.kinds})

    def pick(self) -> str:
        low = min(self.sent[k] for k in self.kinds)
        tied = [k for k in self.kinds if self.sent[k] == low]
        return tied[int(self.rng.integers(0, len(tied)))]

    def count(self, kind: str, n: int) -> None:
        self.sent[kind] += n


def _batch(picker: KindPicker, make, n: int, room: int) -> list[Hostile]:
    """About n hostile datagrams (never more than room), kinds from the picker. A kind
    that has nothing to send at this step (reorder at the first) is skipped; at most
    4 n + 4 attempts, so the batch always ends."""
    items: list[Hostile] = []
    for _ in range(4 * n + 4):
        if len(items) >= min(n, room):
            break
        kind = picker.pick()
        new = make(kind)[:room - len(items)]
        picker.count(kind, max(len(new), 1))
        items += new
    return items


# --------------------------------------------------------------------------- results


@dataclass
class SessionResult:
    target: str                                   # "companion" or "sitl"
    kinds: list
    seed: int
    tried: Counter = field(default_factory=Counter)          # datagrams per kind
    expected: Counter = field(default_factory=Counter)       # must-count per counter key
    counted: dict = field(default_factory=dict)              # counter key -> counted
    stats: dict = field(default_factory=dict)                # the process's /stats
    crashed: bool = False
    exit_code: int | None = None
    stalls: list = field(default_factory=list)    # [{"at_s", "gap_s", "kinds"}]
    bad_out: list = field(default_factory=list)   # [{"why", "controls"...}] bad commands
    foreign_applied: int = 0                      # sitl: commands applied not from us
    steps: int = 0                                # genuine steps sent
    recovered: bool = False                       # answered RECOVER_STEPS clean steps after
    recovery_s: float = 0.0                       # ... within this many seconds
    max_gap_s: float = 0.0                        # longest time without output
    lost: int = 0                                 # genuine steps unanswered / lockstep timeouts
    late: int = 0                                 # companion: answers > STALL_S after the sample
    latencies: list = field(default_factory=list)  # companion: s from sample to its answer
    answered: int = 0                             # genuine steps answered
    outputs: int = 0                              # commands (companion) / steps (sitl)
    failsafe: int = 0
    wall_s: float = 0.0
    stderr_tail: str = ""
    reproducer: list = field(default_factory=list)   # [(kind, sub, hex)] before a crash
    log_readable: bool = False

    def as_dict(self) -> dict:
        return {"target": self.target, "kinds": self.kinds, "seed": self.seed,
                "tried": dict(self.tried), "total_tried": sum(self.tried.values()),
                "expected": dict(self.expected), "counted": self.counted,
                "crashed": self.crashed, "exit_code": self.exit_code,
                "stalls": self.stalls, "bad_out": self.bad_out[:20],
                "n_bad_out": len(self.bad_out), "foreign_applied": self.foreign_applied,
                "steps": self.steps, "answered": self.answered, "outputs": self.outputs,
                "recovered": self.recovered, "recovery_s": self.recovery_s,
                "max_gap_s": self.max_gap_s, "late": self.late, "lost": self.lost,
                "latency_p50_s": _pct(self.latencies, 50), "latency_max_s": _pct(self.latencies, 100),
                "failsafe": self.failsafe, "wall_s": round(self.wall_s, 2),
                "log_readable": self.log_readable, "stderr_tail": self.stderr_tail,
                "reproducer": self.reproducer, "stats": _short(self.stats)}


def _short(stats: dict, keep: int = 40) -> dict:
    """/stats with every dict of more than `keep` entries (one per unknown message id)
    summarised as {"keys": n, "total": sum}."""
    out = {}
    for k, v in stats.items():
        if isinstance(v, dict) and len(v) > keep:
            out[k] = {"keys": len(v), "total": sum(x for x in v.values()
                                                  if isinstance(x, (int, float)))}
        elif isinstance(v, dict):
            out[k] = _short(v, keep)
        else:
            out[k] = v
    return out


def _pct(xs, q):
    return round(float(np.percentile(xs, q)), 4) if xs else None


def _present(stats: dict, path: tuple) -> bool:
    v = stats
    for k in path:
        if not isinstance(v, dict) or (k not in v and not k.endswith("*")):
            return False
        v = v.get(k)
    return True


def counter_value(stats: dict, path: tuple) -> int:
    """A count from a /stats record; '*' at the end of a key sums the keys it prefixes.
    A list of paths: the first one present in the record; a set of paths: their sum."""
    if isinstance(path, (set, frozenset)):
        return sum(counter_value(stats, p) for p in path)
    if isinstance(path, list):
        return next((counter_value(stats, p) for p in path if _present(stats, p)), 0)
    v = stats
    for i, k in enumerate(path):
        if not isinstance(v, dict):
            return 0
        if k.endswith("*") and i == len(path) - 1:
            return int(sum(n for name, n in v.items() if name.startswith(k[:-1])))
        v = v.get(k, 0)
    return int(v) if isinstance(v, (int, float)) else 0


def check_command(controls, target) -> str | None:
    """Why a companion's SET_ACTUATOR_CONTROL_TARGET is bad, or None."""
    c = [float(x) for x in controls]
    if not all(math.isfinite(x) for x in c):
        return "non-finite control"
    if any(x < 0.0 or x > 1.0 for x in c[:4]):
        return "motor control outside [0, 1]"
    if any(x != 0.0 for x in c[4:]):
        return "controls[4..7] not 0"
    if tuple(target) != VEHICLE:
        return f"addressed to {tuple(target)}"
    return None


# --------------------------------------------------------------------------- genuine traffic


def _vehicle_step(rng, mission, t_ms: int, k: int, seq: int) -> list[bytes]:
    """The genuine datagrams of one step of a vehicle hovering on the mission's
    reference with small noise: LOCAL_POSITION_NED, BATTERY_STATUS and SYS_STATUS at
    10 Hz, HEARTBEAT at 1 Hz, ATTITUDE last."""
    pos, vel, yaw = reference_at(mission, t_ms / 1000.0)
    x = np.zeros(12)
    x[0::2][:3] = pos
    x[1::2][:3] = vel
    x[10] = yaw
    x = x + rng.normal(0.0, 0.005, 12)
    p, v, att, rates = ned_from_paper_state(x)
    out = [pack(mavlink2.MAVLink_local_position_ned_message(t_ms, *p, *v), VEHICLE, seq)]
    if k % 10 == 0:
        out.append(pack(mavlink2.MAVLink_battery_status_message(
            0, 0, 0, 32767, [12500] + [UINT16_MAX] * 9, -1, -1, -1, -1), VEHICLE, seq + 1))
        out.append(pack(mavlink2.MAVLink_sys_status_message(
            0, 0, 0, 0, 12500, -1, -1, 0, 0, 0, 0, 0, 0), VEHICLE, seq + 2))
    if k % 100 == 0:
        out.append(pack(mavlink2.MAVLink_heartbeat_message(2, 12, 129, 0, 4, 3), VEHICLE,
                        seq + 3))
    out.append(pack(mavlink2.MAVLink_attitude_message(t_ms, *att, *rates), VEHICLE, seq + 4))
    return out


def stabiliser_controls(x12, af, mass_kg: float, z_target_m: float) -> list[float]:
    """The harness's own genuine commands for the vehicle fuzz: level, hold altitude,
    from the telemetry (paper frame): the vehicle's fallback law with a fixed hover
    collective. Normalised to [0, 1]."""
    from sitl.vehicle.app import fallback_pwm
    x = np.nan_to_num(np.asarray(x12, dtype=float))
    pwm = fallback_pwm(x, af.hover_pwm(mass_kg), z_target_m, af)
    return [float(u) for u in np.clip(pwm / af.pwm_max, 0.0, 1.0)] + [0.0] * 4

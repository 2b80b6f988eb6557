"""`lpvftc replay LOG --out DIR`: run the companion's estimator over logged telemetry.

Input: this project's own MCAP logs (the companion's, and the SITL's: its /measurement
and /applied, never its /truth), MAVLink telemetry logs (.tlog, MAVLink 1 or 2) or PX4
ULog (.ulg), read by `companion.logs.source` into one ordered stream. Each ATTITUDE sample
goes through the same `TelemetryAssembler` and the estimation part of the control step
(`control.estimate_step`, the estimates of `control.control_step` bit for bit) as in
the live companion, in log time (the vehicle's time_boot_ms for the sample intervals,
the log's own clock for the time axis), with the command that really drove the motors:
- the vehicle's report of it, matched to the sample by the assembler as live
  (ACTUATOR_CONTROL_TARGET in a companion log), else:
- this project's logs: the logged command (/command; the SITL's /applied), so that
  replaying a companion log reproduces the estimates it logged live, sample for sample;
- foreign logs: the autopilot's motor outputs (SERVO_OUTPUT_RAW in us, ULog
  actuator_outputs) normalised with --pwm-range-us (default 1000-2000 us) and mapped
  to the paper's motors with --motor-map;
- no motor outputs at all: the parts that need the commanded input (fault and mass
  estimation) are skipped, which the summary says; the voltage map still runs.
The command part of the step (gain schedule, control law, allocation) does not enter
the estimates except through the command a step assumes when its input is unknown: for
such a step the steps since the last whole one are re-run with control_step, so the
estimates are those of the whole step everywhere. Gaps re-initialise the state as the
live companion does (control.initial_state keeps the announced mass, the fault
estimate and the detection, and starts the lag model from a reported applied command),
and so do the live companion's own re-initialisations after stale telemetry (its
/events "reinit" in a companion log); a restart (time going back) starts from scratch.
Output in DIR: estimates.csv, estimates.mcap, replay.png, summary.json, written under
.partial names and renamed when all is written.

Processes (the shell around the same functions): on Linux with two cores or more, the
log is read and assembled in a child process and the outputs written by another, the
estimation in this one, overlapping (`--reader`); the samples and rows cross the pipes
as float64, so the results are the same bytes as inline.
"""
from __future__ import annotations

import argparse
from array import array
import json
import math
import os
import pickle
import signal
import struct
import sys
import tempfile
import time
import traceback
from pathlib import Path
from typing import Iterator

import numpy as np

from companion.core.config import (ConfigError, DEFAULT_AIRFRAME, DEFAULT_CONTROLLER, load_airframe,
                     load_controller)
from companion.core.control import (CONTROLLERS, Measurement, Setpoint, control_step, estimate_step,
                      initial_state, make_params)
from companion.core.gainfile import load_gains, shipped_gain_files
from companion.link.telemetry import TelemetryAssembler, sample_interval
from companion.logs.source import LogError
from companion.logs.mcaplog import McapLog

DEFAULT_GAINS = "scenario2.json"
GAP_S = 1.0          # no sample for longer than this is a gap (and restarts the state)


def _nan_to_num(v: float) -> float:
    """np.nan_to_num of one float: NaN -> 0, +-inf -> +-the largest float."""
    if math.isfinite(v):
        return v
    return 0.0 if v != v else math.copysign(sys.float_info.max, v)


_ZERO_VEL = np.zeros(3)
_ZERO_VEL.flags.writeable = False


def _hold(meas) -> Setpoint:
    """Hold the vehicle where it is: the setpoint of a replayed step (it does not enter
    the estimates, only the command part of the step)."""
    x = meas.x.tolist()
    return Setpoint(np.array([_nan_to_num(x[0]), _nan_to_num(x[2]), _nan_to_num(x[4])]),
                    _ZERO_VEL, _nan_to_num(x[10]))


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="lpvftc replay", description=__doc__.split("\n\n")[0])
    ap.add_argument("log", type=Path, help="MCAP, tlog or ULog file")
    ap.add_argument("--out", type=Path, required=True, help="output folder")
    ap.add_argument("--gains", type=Path, default=None,
                    help=f"gain file (default: the one an own log names, else {DEFAULT_GAINS})")
    ap.add_argument("--controller", default=None,
                    help="controller whose estimator runs (default: the own log's, else lpv)")
    ap.add_argument("--payload-kg", type=float, default=None,
                    help="payload at take-off, kg (default: the own log's, else 0)")
    ap.add_argument("--airframe", type=Path, default=DEFAULT_AIRFRAME)
    ap.add_argument("--config", type=Path, default=DEFAULT_CONTROLLER)
    ap.add_argument("--control-hz", type=float, default=100.0)
    ap.add_argument("--pwm-range-us", type=float, nargs=2, default=(1000.0, 2000.0),
                    metavar=("MIN", "MAX"), help="motor output range of foreign logs, us")
    ap.add_argument("--motor-map", type=int, nargs=4, default=(1, 2, 3, 4),
                    metavar=("M1", "M2", "M3", "M4"),
                    help="output channel (1-based) driving paper motors 1..4 "
                         "(1 rear, 2 front, 3 left, 4 right)")
    ap.add_argument("--vehicle", type=int, nargs=2, default=None, metavar=("SYS", "COMP"),
                    help="vehicle to follow in a log with several (default: most heartbeats)")
    ap.add_argument("--no-plot", action="store_true")
    ap.add_argument("--reader", choices=("auto", "on", "off"), default="auto",
                    help="read the log in a second process, overlapping the estimation: "
                         "auto (on with two cores or more, for logs of 256 KB and over), on, "
                         "off; the results are the same")
    return ap


_CONFIG_WITHIN = 64      # the companion writes /config among its first messages


def _own_config(path: Path) -> dict:
    """The /config record of this project's companion log, or {}: looked for among the
    first messages only, decoding nothing else; a damaged file gives {} (the reader
    then reports the damage)."""
    from companion.logs.mcaplog import CHANNEL, json_loads, scan
    try:
        with path.open("rb") as fh:
            if fh.read(8) != b"\x89MCAP0\r\n":
                return {}
            fh.seek(0)
            seen = 0
            for ev in scan(fh, lambda topic, encoding: topic == "/config"):
                if ev[0] == CHANNEL:
                    continue
                if ev[3] is not None:
                    msg = json_loads(ev[3])
                    return msg if type(msg) is dict else {}
                seen += 1
                if seen >= _CONFIG_WITHIN:
                    break
    except Exception:           # noqa: BLE001 - any damage: not read here
        return {}
    return {}


def _own_settings(own: dict) -> tuple[dict, list[str]]:
    """The settings of an own log's /config that replay takes over (controller,
    payload_kg, control_hz, gains), each kept only when it is of a usable type and
    value; with a note for each that is not (a damaged or hand-edited record: the
    command-line default is used instead)."""
    good: dict = {}
    notes: list[str] = []
    for key, ok in (("controller", lambda v: v in CONTROLLERS and v != "oracle"),
                    ("payload_kg", lambda v: _finite(v) and 0.0 <= v < 100.0),
                    ("control_hz", lambda v: _finite(v) and 1.0 <= v <= 10_000.0),
                    ("gains", lambda v: isinstance(v, str) and v != "" and "\0" not in v)):
        if key not in own:
            continue
        v = own[key]
        if ok(v):
            good[key] = v
        else:
            notes.append(f"the log's /config {key} {v!r} is not usable: ignored")
    return good, notes


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _resolve_gains(arg: Path | None, own: dict) -> Path:
    if arg is not None:
        return arg
    try:
        if own.get("gains") and Path(own["gains"]).exists():
            return Path(own["gains"])
    except (OSError, ValueError):       # a name the system refuses: not that file
        pass
    for p in shipped_gain_files():
        if p.name == DEFAULT_GAINS:
            return p
    raise ConfigError(f"no gain file given and {DEFAULT_GAINS} is not installed")


class Progress:
    """A one-line progress bar on a terminal (stderr), silent otherwise, and silent for
    replays that take under a second. `total_s`: the log's span (`log_span`), 0 when it
    is not known: then the line counts the log time done instead."""

    def __init__(self, total_s: float, enabled: bool | None = None):
        self.total = total_s
        self.on = sys.stderr.isatty() if enabled is None else enabled
        self.start = time.monotonic()
        self.next = self.start + 1.0
        self.t0: float | None = None
        self.drawn = False

    def update(self, t_s: float) -> None:
        if self.t0 is None:
            self.t0 = t_s
        if not self.on:
            return
        now = time.monotonic()
        if now < self.next:
            return
        self.next = now + 0.2
        done = t_s - self.t0
        if self.total > 0:
            frac = min(1.0, max(0.0, done / self.total))
            line = f"replay [{'#' * int(frac * 40):<40s}] {100 * frac:5.1f} %"
        else:
            line = f"replay: {done:9.1f} s of log"
        print(f"\r{line}", end="", file=sys.stderr, flush=True)
        self.drawn = True

    def done(self) -> None:
        if self.drawn:
            line = f"replay [{'#' * 40}] 100.0 %" if self.total > 0 else "replay: done"
            print(f"\r{line}", file=sys.stderr, flush=True)
            self.drawn = False

    def abandon(self) -> None:
        """Clear a drawn line (the replay failed or was interrupted: its message goes on
        a clean line)."""
        if self.drawn:
            print("\r\x1b[K", end="", file=sys.stderr, flush=True)
            self.drawn = False


def log_span(path: Path, fmt: str) -> float:
    """The log's time span, s, from what can be read without reading the log: an MCAP's
    summary statistics, a tlog's first and last record timestamps; 0 when not known
    (a cut file, another format). Used only for the progress bar."""
    try:
        with path.open("rb") as fh:
            if fmt == "mcap":
                from mcap.reader import make_reader
                st = make_reader(fh).get_summary().statistics
                return max(0.0, (st.message_end_time - st.message_start_time) / 1e9)
            if fmt == "tlog":
                first = int.from_bytes(fh.read(8), "big")
                size = fh.seek(0, os.SEEK_END)
                tail_at = max(0, size - 4096)
                fh.seek(tail_at)
                tail = fh.read()
                # the last record: [8-byte time][frame] ending exactly at the end
                for p in range(len(tail) - 8 - 8, -1, -1):
                    stx = tail[p + 8]
                    if stx == 0xFE:
                        n = 8 + tail[p + 9]
                    elif stx == 0xFD and p + 10 < len(tail):
                        n = 12 + tail[p + 9] + (13 if tail[p + 10] & 1 else 0)
                    else:
                        continue
                    if p + 8 + n == len(tail):
                        last = int.from_bytes(tail[p:p + 8], "big")
                        if 0 <= last - first <= 10 * 86400 * 1_000_000:
                            return (last - first) / 1e6
                return 0.0
    except Exception:           # noqa: BLE001 - no span, no bar: the replay goes on
        return 0.0
    return 0.0


# --------------------------------------------------------------------------- the samples
#
# Replay is two stages: the records of the log through the telemetry assembler, giving
# the samples with the command that drove the motors over the period each ends
# (`_sample_stream`), then the estimator over the samples (`replay`). With two cores the
# first stage runs in a child process (`_forked_stream`) and hands its samples over a
# pipe as float64 (bit for bit the same numbers), so the reading and the estimation
# overlap; the samples, and so every estimate, are the same either way.

_SAMPLE = struct.Struct("<24d")     # t_log, t_s, x (12), voltage, payload, inputs (4), flags
_BATCH = 512                        # samples per hand-over, once under way
_FIRST_BATCH = 16                   # the first ones, doubling: the estimation starts early
_FORK_MIN_BYTES = 256 * 1024        # smaller logs are read inline (a fork costs more)


def _sample_stream(records, pwm_max: float, tally: dict) -> Iterator[tuple]:
    """(t_log, meas, inputs (PWM, 4 floats), known, reported, restarted, reinit) per
    sample of the records: `inputs` is the vehicle's applied-command report matched to
    the sample (reported), else the last logged command or motor outputs; `known`
    whether all four are finite; `restarted` whether the autopilot restarted since the
    previous sample; `reinit` whether the live companion re-initialised its state at
    this sample (its /events "reinit", logged just before the sample's messages).
    Counts into `tally`: restarts, reports_matched, rejected, timeline_resets."""
    asm = TelemetryAssembler()
    on_message = asm.on_message
    u_applied = [math.nan] * 4     # the command that drove the motors (PWM), as floats
    u_known = False                # ... and whether all four are finite
    u_reported = False             # u_applied is the vehicle's report (MOTORS), not a command
    restarted = False
    reinit_at = None            # the sample at which the live companion re-initialised
    rejected = tally["rejected"]
    for rec in records:
        kind = rec.kind
        if kind == "MOTORS":
            u_applied = [float(v) * pwm_max for v in rec.data.norm]
            u_known = all(map(math.isfinite, u_applied))
            u_reported = True
            continue
        if kind == "COMMAND":
            u_applied = [float(v) for v in rec.data.u_pwm]
            u_known = all(map(math.isfinite, u_applied))
            u_reported = False
            continue
        if kind == "REINIT":
            reinit_at = rec.data.t_s
            continue
        if kind == "RESTART":
            tally["restarts"] += 1
            for why, n in asm.rejected.items():      # kept over the new assembler
                rejected[why] = rejected.get(why, 0) + n
            tally["timeline_resets"] += asm.timeline_resets
            asm = TelemetryAssembler()
            on_message = asm.on_message
            restarted = True
            continue
        meas = on_message(kind, rec.data)
        if meas is None:
            continue
        # The vehicle's report of the command it applied over the period ending at this
        # sample (ACTUATOR_CONTROL_TARGET, matched by the assembler, as live), else the
        # log's: the autopilot's outputs (foreign logs) or the companion's command.
        applied = asm.applied_norm
        reinit = reinit_at is not None and meas.t_s == reinit_at
        if applied is not None:
            tally["reports_matched"] += 1
            yield (float(rec.t_s), meas, [v * pwm_max for v in applied], True, True,
                   restarted, reinit)
        else:
            yield float(rec.t_s), meas, u_applied, u_known, u_reported, restarted, reinit
        restarted = False
        reinit_at = None
    for why, n in asm.rejected.items():
        rejected[why] = rejected.get(why, 0) + n
    tally["timeline_resets"] += asm.timeline_resets


# Pipe ends of the forked output writer, closed in the reader's child (which is forked
# after it) so that the writer sees the end of its input when the parent closes it.
_WRITER_FDS: set[int] = set()


def _in_child() -> None:
    """What a forked child does first: leave Ctrl-C and SIGTERM to the parent, which
    stops the children through their pipes (a terminal's Ctrl-C reaches the whole
    process group)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


_PIPE_BYTES = 1 << 20      # what Linux lets a process give a pipe (fs/pipe-max-size)


def _pipe() -> tuple[int, int]:
    """os.pipe(), its buffer grown to 1 MiB where the system allows (Linux): a batch
    (512 samples, about 100 kB) then goes in without waiting for the other side to be
    scheduled, which the default 64 kB makes every writer do (a replay is about 7 %
    faster so). Left as it is where it cannot be grown."""
    r, w = os.pipe()
    try:
        import fcntl
        fcntl.fcntl(w, fcntl.F_SETPIPE_SZ, _PIPE_BYTES)
    except (ImportError, AttributeError, OSError):
        pass
    return r, w


def _write_frame(fd: int, tag: bytes, payload: bytes) -> None:
    data = tag + len(payload).to_bytes(8, "little") + payload
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view):]


def _child(records, stats, pwm_max: float, fd: int) -> None:
    """The first stage in the child: samples to the pipe in batches, then the counts."""
    tally = _new_tally()
    pack = _SAMPLE.pack
    batch: list[bytes] = []
    size = _FIRST_BATCH
    try:
        for t_log, meas, inputs, known, reported, restarted, reinit in _sample_stream(
                records, pwm_max, tally):
            batch.append(pack(t_log, meas.t_s, *meas.x.tolist(), meas.voltage_v,
                              meas.payload_kg, *inputs, known, reported, restarted, reinit))
            if len(batch) == size:
                _write_frame(fd, b"S", b"".join(batch))
                batch = []
                size = min(2 * size, _BATCH)
        if batch:
            _write_frame(fd, b"S", b"".join(batch))
        _write_frame(fd, b"E", pickle.dumps((stats, tally)))
    except Exception as exc:    # noqa: BLE001 - handed to the parent, which raises it
        if isinstance(exc, ConfigError):
            message = str(exc)
        else:                   # a bug: the parent raises it with this traceback
            message = f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}"
        _write_frame(fd, b"X", pickle.dumps((isinstance(exc, ConfigError), message)))


class _Truncated(Exception):
    """A pipe ended inside a frame: the process at its other end is gone."""


def _read_exact(fh, n: int) -> bytes:
    data = fh.read(n)
    if len(data) != n:
        raise _Truncated
    return data


def _forked_stream(records, stats, pwm_max: float, tally: dict, done: dict
                   ) -> Iterator[tuple]:
    """`_sample_stream` run in a child process (fork), its samples read back here; at
    the end `stats` and `tally` are updated with the child's counts and done["ok"] set."""
    r, w = _pipe()
    pid = os.fork()
    if pid == 0:                                       # the child
        code = 1
        try:
            _in_child()
            os.close(r)
            for fd in _WRITER_FDS:
                os.close(fd)
            _child(records, stats, pwm_max, w)
            os.close(w)
            code = 0
        finally:
            os._exit(code)
    fh = None
    try:
        os.close(w)
        fh = os.fdopen(r, "rb", buffering=1 << 20)
        new = object.__new__
        x_slice = slice(2, 14)
        while True:
            try:
                head = _read_exact(fh, 9)
                payload = _read_exact(fh, int.from_bytes(head[1:], "little"))
            except _Truncated:
                _, status = os.waitpid(pid, 0)
                pid = None
                raise LogError("the log reader process ended without finishing "
                               f"({_status_text(status)})") from None
            tag = head[:1]
            if tag == b"S":
                arr = np.frombuffer(bytearray(payload), dtype="<f8").reshape(-1, 24)
                xs = arr[:, x_slice]
                for i, row in enumerate(arr.tolist()):
                    meas = new(Measurement)
                    meas.__dict__.update(t_s=row[1], x=xs[i], voltage_v=row[14],
                                         payload_kg=row[15])
                    yield (row[0], meas, row[16:20], row[20] != 0.0, row[21] != 0.0,
                           row[22] != 0.0, row[23] != 0.0)
            elif tag == b"E":
                child_stats, child_tally = pickle.loads(payload)
                stats.__dict__.update(child_stats.__dict__)
                tally.update(child_tally)
                done["ok"] = True
                return
            else:
                is_config, message = pickle.loads(payload)
                if is_config:
                    raise LogError(message)
                raise RuntimeError(f"the log reader process failed: {message}")
    finally:
        if fh is not None:
            fh.close()
        else:
            os.close(r)
        if pid is not None:
            try:
                if not done.get("ok"):
                    os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            os.waitpid(pid, 0)


def _status_text(status: int) -> str:
    if os.WIFSIGNALED(status):
        sig = os.WTERMSIG(status)
        try:
            name = signal.Signals(sig).name
        except ValueError:
            name = str(sig)
        return f"killed by {name}"
    return f"exit status {os.WEXITSTATUS(status)}"


def _new_tally() -> dict:
    return {"restarts": 0, "reports_matched": 0, "rejected": {}, "timeline_resets": 0}


def _use_process(mode: str, log_path: Path) -> bool:
    """Whether the reading and the writing run in child processes (fork: Linux only;
    elsewhere forking a process that holds numpy and its BLAS is not safe)."""
    if mode == "off" or not hasattr(os, "fork") or not sys.platform.startswith("linux"):
        return False
    if mode == "on":
        return True
    try:
        cpus = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cpus = os.cpu_count() or 1
    try:
        big = log_path.stat().st_size >= _FORK_MIN_BYTES
    except OSError:
        big = False
    return cpus >= 2 and big


def replay(log_path: Path, args, estimate_only: bool = True, reader: str = "auto",
           sink=None) -> tuple[dict, list[dict]]:
    """Run the estimator over the log; returns (summary, rows). `estimate_only=False`
    takes the whole control step at every sample (the same estimates, slower: the
    reference the estimate-only path is tested against). `reader`: "auto" reads the log
    in a child process on a machine with two cores or more (logs of 256 KB and over),
    "on" always, "off" never; the samples, and so the results, are the same. `sink`:
    where the rows go, in float64 batches (`OutputWriter`); the rows returned are then
    empty."""
    from companion.logs.source import open_log
    own, own_notes = _own_settings(_own_config(log_path))
    controller = args.controller or own.get("controller") or "lpv"
    if controller == "oracle":
        raise ConfigError("--controller oracle needs the plant's truth, which a log does not hold")
    if controller not in CONTROLLERS:
        raise ConfigError(f"--controller {controller!r}: choose from "
                          + ", ".join(c for c in CONTROLLERS if c != "oracle"))
    if args.payload_kg is not None and not 0.0 <= args.payload_kg < 100.0:
        raise ConfigError(f"--payload-kg {args.payload_kg:g}: expected 0 <= kg < 100")
    if not 1.0 <= args.control_hz <= 10_000.0:      # NaN fails too
        raise ConfigError(f"--control-hz {args.control_hz:g}: expected 1 to 10000 Hz")
    payload = args.payload_kg if args.payload_kg is not None else float(own.get("payload_kg", 0.0))
    control_hz = float(own.get("control_hz", args.control_hz))
    af = load_airframe(args.airframe)
    ctrl = load_controller(args.config)
    gains_path = _resolve_gains(args.gains, own)
    gains = load_gains(gains_path)
    dt_nom = 1.0 / control_hz
    params = make_params(controller, af, ctrl, gains, dt_nom, af.airframe.mass_kg + payload)
    pwm_max = af.airframe.pwm_max

    records, stats = open_log(log_path, vehicle=tuple(args.vehicle) if args.vehicle else None,
                              pwm_range_us=tuple(args.pwm_range_us),
                              motor_map=tuple(args.motor_map))
    progress = Progress(log_span(log_path, stats.format) or float(stats.duration_s or 0.0))
    tally = _new_tally()
    forked = _use_process(reader, log_path)
    if forked:
        stream = _forked_stream(records, stats, pwm_max, tally, {})
    else:
        stream = _sample_stream(records, pwm_max, tally)
    band = ctrl.detection.band
    state = None
    last_t = math.nan          # vehicle time of the previous sample
    last_log_t = math.nan      # log time of the previous sample
    no_input = [math.nan] * 4
    collect = _Collect() if sink is None else None
    sink = collect if sink is None else sink
    batch: list[bytes] = []
    keep = batch.append
    pack_row = _ROW.pack
    effs: list[float] = []
    keep_eff = effs.append
    gaps: list[list[float]] = []
    detections: list[dict] = []
    skipped_no_input = 0
    reinits = 0                # the live companion's re-initialisations followed
    out_of_range_s = 0.0
    was_detected = False
    # Estimate-only steps (control.estimate_step) where the log gives the input. The
    # command part of the step matters to the estimates only through u_prev, which a
    # step reads when its input is unknown; for such a step the steps since the last
    # full-step state (`anchor`) are re-run with control_step first (`pending`), so
    # the estimates and the state are those of control_step at every step.
    anchor = carry = None
    pending = _Pending()
    try:
        for n, (t_log, meas, inputs, known, reported, restarted, reinit) in enumerate(stream):
            if restarted:
                state = carry = None
            if not n & 255:
                progress.update(t_log)
            dt = sample_interval(meas.t_s, last_t)
            if reinit and state is not None:
                reinits += 1
            if state is not None and (dt is None or reinit):
                # A gap (or time going back), or where the live companion re-initialised
                # (stale telemetry, a wall-clock judgement the log shows only by its
                # event): start again keeping what still holds, as the live companion
                # does (control.initial_state's carry).
                carry, state = (state if meas.t_s > last_t else None), None
            if state is None:
                state = anchor = initial_state(params, meas, carry=carry,
                                               u_applied=inputs if reported and known else None)
                # a carried state keeps its detection (initial_state keeps t_detect): not
                # a new one; from scratch, a detection is new again
                was_detected = was_detected and carry is not None
                carry = None
                pending.clear()
                dt = dt_nom
            last_t = meas.t_s
            if t_log - last_log_t > GAP_S:             # False while last_log_t is NaN
                gaps.append([last_log_t, t_log])
            if not known:
                inputs = no_input
                skipped_no_input += 1
            if estimate_only and (known or state.steps == 0):
                out, state = estimate_step(state, meas, params, dt, inputs)
                pending.add(meas, dt, inputs)
            else:
                if pending:
                    state = anchor
                    for meas_k, dt_k, inputs_k in pending:
                        _, state = control_step(state, meas_k, _hold(meas_k), params, dt_k,
                                                u_applied=inputs_k)
                    pending.clear()
                out, state = control_step(state, meas, _hold(meas), params, dt,
                                          u_applied=inputs)
                anchor = state
            outside = out.eff_v_outside
            if outside:
                out_of_range_s += dt
            detected = out.detected
            if detected and not was_detected:
                l_hat = out.l_hat.tolist()
                detections.append({"t_s": t_log, "l_hat": l_hat,
                                   "motors": [i + 1 for i, v in enumerate(l_hat)
                                              if abs(v - 1.0) > band]})
            was_detected = detected
            eff_v = out.eff_v
            keep_eff(eff_v)
            keep(pack_row(t_log, meas.t_s, out.voltage_v, eff_v, outside, *out.l_hat.tolist(),
                          out.mass_kg, out.mass_est_kg, detected, known, *out.x_hat.tolist()))
            if len(batch) == _BATCH:
                sink.add(b"".join(batch))
                batch.clear()
            last_log_t = t_log
    except BaseException:
        progress.abandon()
        raise
    finally:
        close = getattr(stream, "close", None)
        if close is not None:
            close()
    if batch:
        sink.add(b"".join(batch))
    progress.done()
    rows = collect.rows() if collect is not None else []
    reports_matched = tally["reports_matched"]
    eff = np.array(effs)
    has_outputs = bool(stats.has_motor_outputs) or reports_matched > 0
    summary = {
        "log": str(log_path), "format": stats.format,
        "duration_s": float(stats.duration_s), "samples": len(effs),
        "messages_total": stats.messages_total,
        "messages_used": dict(stats.messages_used), "messages_bad": stats.messages_bad,
        "messages_ignored": dict(stats.ignored), "other_sources": dict(stats.other_sources),
        "vehicle": list(stats.vehicle) if stats.vehicle else None,
        "restarts": tally["restarts"], "gaps": gaps,
        "time_out_of_range_s": round(out_of_range_s, 6),
        "effectiveness": ({"min": float(eff.min()), "max": float(eff.max()),
                           "final": float(eff[-1])} if eff.size else
                          {"min": None, "max": None, "final": None}),
        "detections": detections,
        "has_motor_outputs": has_outputs,
        "applied_reports_matched": reports_matched,
        "samples_without_input": skipped_no_input,
        "estimation": ("fault and mass estimates from the logged motor commands"
                       if has_outputs else
                       "no motor outputs in the log: fault and mass estimation skipped, "
                       "voltage map only"),
        "rejected": dict(tally["rejected"]),
        "timeline_resets": tally["timeline_resets"],
        "companion_reinits": reinits,
        "controller": controller, "gains": str(gains_path), "payload_kg": payload,
        "pwm_range_us": list(args.pwm_range_us), "motor_map": list(args.motor_map),
        "notes": list(stats.notes) + own_notes + [
            f"estimates use the airframe {args.airframe} (Km, mass, inertias, arm): on a "
            "vehicle of another airframe the per-motor estimates are indicative only, and "
            "the motor map must match its geometry"],
        "airframe": str(args.airframe),
    }
    if hasattr(stats, "voltage_out_of_range"):
        summary["voltage_readings_out_of_range"] = stats.voltage_out_of_range
    return summary, rows


class _Pending:
    """The estimate-only steps since the last full-step state, to be re-run with
    control_step when a step's input turns out unknown (see `replay`): (meas, dt,
    inputs) per step, kept packed as 20 float64 (t_s, x (12), voltage_v, payload_kg, dt,
    the input (4)) rather than as objects, about a fifth of their memory (they are every
    step of a log whose input is known throughout: a 100 Hz log of an hour is 360,000
    of them). The steps come back as they went in, bit for bit."""

    _N = 20

    def __init__(self):
        self.data = array("d")

    def add(self, meas: Measurement, dt: float, inputs) -> None:
        self.data.extend((meas.t_s, *meas.x.tolist(), meas.voltage_v, meas.payload_kg, dt,
                          *inputs))

    def __len__(self) -> int:
        return len(self.data) // self._N

    def __iter__(self) -> Iterator[tuple[Measurement, float, list[float]]]:
        d, n = self.data, self._N
        for i in range(0, len(d), n):
            row = d[i:i + n]
            yield (Measurement(t_s=row[0], x=np.array(row[1:13], dtype=float),
                               voltage_v=row[13], payload_kg=row[14]), row[15],
                   row[16:20].tolist())

    def clear(self) -> None:
        self.data = array("d")


# --------------------------------------------------------------------------- the outputs
#
# The estimates leave the loop as float64 rows (`_ROW`) in batches, to a sink: the
# collecting sink of `replay` (the rows as dicts, for callers and tests), or the output
# writer, in this process or in a child (`_ForkedWriter`) so that writing overlaps the
# estimation; either writes the same bytes.

_ROW = struct.Struct("<25d")
_ROW_FIELDS = ("t_s", "vehicle_t_s", "voltage_v", "eff_v", "eff_v_outside", "l_hat",
               "mass_kg", "mass_est_kg", "detected", "inputs_known", "x_hat")
_CSV_HEADER = ("t_s,vehicle_t_s,voltage_v,eff_v,eff_v_outside,l_hat_1,l_hat_2,l_hat_3,"
               "l_hat_4,mass_kg,mass_est_kg,detected,inputs_known\r\n")
_CSV_ROW = "%.6f,%.3f,%.4f,%.6f,%d,%.6f,%.6f,%.6f,%.6f,%.4f,%.4f,%d,%d\r\n"


def _row_dicts(batch: np.ndarray) -> list[dict]:
    """The rows of a (n, 25) batch as the dicts of the CSV and MCAP."""
    return [{"t_s": r[0], "vehicle_t_s": r[1], "voltage_v": r[2], "eff_v": r[3],
             "eff_v_outside": r[4] != 0.0, "l_hat": r[5:9], "mass_kg": r[9],
             "mass_est_kg": r[10], "detected": r[11] != 0.0, "inputs_known": r[12] != 0.0,
             "x_hat": r[13:25]} for r in batch.tolist()]


def _batch_array(data: bytes) -> np.ndarray:
    return np.frombuffer(data, dtype="<f8").reshape(-1, 25)


class _Collect:
    """The sink of `replay` when none is given: keeps the rows."""

    def __init__(self):
        self.batches: list[bytes] = []

    def add(self, data: bytes) -> None:
        self.batches.append(data)

    def rows(self) -> list[dict]:
        return _row_dicts(_batch_array(b"".join(self.batches))) if self.batches else []


class OutputError(ConfigError):
    """The outputs cannot be written (one line, exit status 2)."""


class OutputWriter:
    """Writes the outputs into `out` as the rows come: estimates.csv and estimates.mcap
    row by row, then at `finish` the summary record, summary.json and replay.png. Each
    file is written under a ".partial" name and renamed at `finish`, so a replay that
    fails (or is interrupted) leaves the outputs of an earlier one as they were; one
    that succeeds leaves only its own (an earlier run's plot goes when this one makes
    none)."""

    NAMES = ("estimates.csv", "estimates.mcap", "summary.json", "replay.png")

    def __init__(self, out: Path, plot: bool):
        self.out = out
        self.plot = plot
        self.written: set[str] = set()
        self.csv = None
        self.mcap = None
        self.csv = self._part("estimates.csv").open("w", newline="")
        self.written.add("estimates.csv")
        self.csv.write(_CSV_HEADER)
        self.mcap = McapLog(self._part("estimates.mcap"), quiet=True)
        self.written.add("estimates.mcap")
        if self.mcap.error:
            self.abort()
            raise OutputError(f"--out {self.out}: {self.mcap.error}")
        self.plot_cols: list[np.ndarray] = []
        self.last_t = 0.0

    def _part(self, name: str) -> Path:
        return self.out / f"{name}.partial"

    def add(self, data: bytes) -> None:
        try:
            self._add(data)
        except OSError as exc:
            raise OutputError(f"--out {self.out}: {exc.strerror or exc}") from None

    def _add(self, data: bytes) -> None:
        batch = _batch_array(data)
        rows = batch.tolist()
        csv_row = _CSV_ROW
        self.csv.write("".join([csv_row % tuple(r[:13]) for r in rows]))
        log = self.mcap.log_plain
        for r in rows:
            log("/replay/estimate", r[0], {
                "t_s": r[0], "vehicle_t_s": r[1], "voltage_v": r[2], "eff_v": r[3],
                "eff_v_outside": r[4] != 0.0, "l_hat": r[5:9], "mass_kg": r[9],
                "mass_est_kg": r[10], "detected": r[11] != 0.0, "inputs_known": r[12] != 0.0,
                "x_hat": r[13:25]})                           # the keys of _row_dicts
        if self.mcap.error:                           # the disk is full, say
            raise OSError(self.mcap.error)
        if rows:
            self.last_t = rows[-1][0]
        if self.plot:
            self.plot_cols.append(batch[:, :13].copy())

    def finish(self, summary: dict) -> None:
        try:
            self.csv.close()
            self.mcap.log("/replay/summary", self.last_t, summary)
            self.mcap.close()
            if self.mcap.error:
                raise OSError(self.mcap.error)
            self.written.add("summary.json")
            self._part("summary.json").write_text(json.dumps(summary, indent=2) + "\n")
            if self.plot and self.plot_cols:
                self.written.add("replay.png")
                if not _plot(self._part("replay.png"), summary,
                             np.concatenate(self.plot_cols)):
                    self.written.discard("replay.png")
            for name in self.NAMES:
                if name in self.written:
                    os.replace(self._part(name), self.out / name)
                else:                     # an earlier run's, which would not match
                    for stale in (self.out / name, self._part(name)):
                        try:
                            stale.unlink()
                        except FileNotFoundError:
                            pass
        except OSError as exc:
            self.abort()
            raise OutputError(f"--out {self.out}: {exc.strerror or exc}") from None
        except BaseException:
            self.abort()
            raise

    def abort(self) -> None:
        """Drop what was written (the .partial files); the folder is as it was."""
        try:
            if self.csv is not None:
                self.csv.close()
        except OSError:
            pass
        if self.mcap is not None:
            self.mcap.close()
        for name in self.written:
            try:
                self._part(name).unlink()
            except OSError:
                pass


class _ForkedWriter:
    """OutputWriter in a child process: `add` hands the batch over a pipe, `finish`
    waits for the child to have written everything (its error, if any, raised here)."""

    def __init__(self, out: Path, plot: bool):
        r, self.w = _pipe()
        back_r, back_w = os.pipe()
        self.pid = os.fork()
        if self.pid == 0:                               # the child
            code = 1
            try:
                _in_child()
                os.close(self.w)
                os.close(back_r)
                _writer_child(out, plot, os.fdopen(r, "rb", buffering=1 << 20), back_w)
                code = 0
            finally:
                os._exit(code)
        os.close(r)
        os.close(back_w)
        self.back = back_r
        _WRITER_FDS.update((self.w, self.back))

    _GONE = "the output writer process ended before the replay did"

    def add(self, data: bytes) -> None:
        try:
            _write_frame(self.w, b"S", data)
        except BrokenPipeError:
            raise OutputError(self._GONE) from None

    def finish(self, summary: dict | None) -> None:
        """Write the summary and wait; None: stop without finishing (replay failed)."""
        answer = b""
        try:
            if summary is not None:
                try:
                    _write_frame(self.w, b"E", pickle.dumps(summary))
                except BrokenPipeError:
                    summary = {}            # the error below, once the child is waited for
            os.close(self.w)
            with os.fdopen(self.back, "rb") as fh:
                answer = fh.read()
        finally:
            _WRITER_FDS.difference_update((self.w, self.back))
            os.waitpid(self.pid, 0)
        if summary is not None and answer != b"ok":
            raise OutputError(answer.decode(errors="replace") or self._GONE)


def _writer_child(out: Path, plot: bool, fh, back: int) -> None:
    """The output writer's loop in its child: batches until the summary ("E"), then
    "ok" or the one-line error back to the parent. The end of the input without a
    summary (the replay failed, or its process is gone), inside a frame or between
    frames, drops the .partial files, as does any failure here."""
    writer = error = None
    try:
        writer = OutputWriter(out, plot)
    except OSError as exc:
        error = OutputError(f"--out {out}: {exc.strerror or exc}")
    except OutputError as exc:
        error = exc
    try:
        while True:
            try:
                head = _read_exact(fh, 9)
                payload = _read_exact(fh, int.from_bytes(head[1:], "little"))
            except _Truncated:
                if writer is not None and error is None:
                    writer.abort()                      # stopped without a summary
                return
            last = head[:1] == b"E"
            if error is None:
                try:
                    if last:
                        writer.finish(pickle.loads(payload))
                    else:
                        writer.add(payload)
                except OutputError as exc:
                    error = exc
                except Exception as exc:    # noqa: BLE001 - a bug: one line, and no traces
                    error = OutputError(f"--out {out}: writing failed: "
                                        f"{type(exc).__name__}: {exc}")
                if error is not None:
                    writer.abort()
            # after an error: drained to the end, so that the parent never blocks
            if last:
                break
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    os.write(back, b"ok" if error is None else str(error).encode())


def _plot(path: Path, summary: dict, cols: np.ndarray) -> bool:
    """The PNG of the estimates; False when matplotlib is not installed."""
    try:
        import matplotlib
    except ImportError:
        print("lpvftc replay: matplotlib not installed, no plot", file=sys.stderr)
        return False
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    t = cols[:, 0]
    fig, ax = plt.subplots(4, 1, figsize=(9, 9), sharex=True)
    ax[0].plot(t, cols[:, 2], lw=0.8)
    ax[0].set_ylabel("pack [V]")
    ax[1].plot(t, cols[:, 3], lw=0.8)
    out_t = t[cols[:, 4] != 0.0]
    if out_t.size:
        ax[1].plot(out_t, np.full(out_t.size, 0.4), "|", color="tab:red",
                   label="outside range")
        ax[1].legend(fontsize=8)
    ax[1].set_ylabel("eff from V")
    for i in range(4):
        ax[2].plot(t, cols[:, 5 + i], lw=0.8, label=f"motor {i + 1}")
    ax[2].set_ylabel("l_hat")
    ax[2].legend(fontsize=8, ncol=4)
    ax[3].plot(t, cols[:, 10], lw=0.8, label="mass estimate")
    ax[3].plot(t, (cols[:, 11] != 0.0).astype(float), lw=0.8, label="detected")
    ax[3].set_ylabel("kg / flag")
    ax[3].legend(fontsize=8)
    ax[3].set_xlabel("log time [s]")
    for a in ax:
        a.grid(alpha=0.3)
    fig.suptitle(f"replay of {Path(summary['log']).name} ({summary['format']})")
    fig.tight_layout()
    fig.savefig(path, dpi=100, format="png")
    plt.close(fig)
    return True


def _same_file(a: Path, b: Path) -> bool:
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt


def _on_sigterm_interrupt():
    """SIGTERM raises KeyboardInterrupt from here on (in the main thread only); returns
    the handler to put back, or None."""
    try:
        return signal.signal(signal.SIGTERM, _raise_interrupt)
    except ValueError:          # not the main thread: left as it is
        return None


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    if not args.pwm_range_us[0] < args.pwm_range_us[1]:
        raise ConfigError("--pwm-range-us: MIN must be below MAX")
    if sorted(args.motor_map) != [1, 2, 3, 4] and len(set(args.motor_map)) != 4:
        raise ConfigError("--motor-map: four distinct output channels")
    plot = not args.no_plot
    for name in OutputWriter.NAMES:
        for target in (args.out / name, args.out / f"{name}.partial"):
            if _same_file(args.log, target):
                raise ConfigError(f"{args.log}: is one of the outputs of --out {args.out}; "
                                  "replay it into another folder")
    try:
        args.out.mkdir(parents=True, exist_ok=True)
        # a child writer would only tell at the end: find out now whether it can write
        tempfile.TemporaryFile(dir=args.out).close()
        writer = (_ForkedWriter(args.out, plot) if _use_process(args.reader, args.log)
                  else OutputWriter(args.out, plot))
    except OSError as exc:
        raise ConfigError(f"--out {args.out}: {exc.strerror or exc}") from None
    t0 = time.perf_counter()
    # SIGTERM (a service manager, `timeout`) stops a replay as Ctrl-C does: the outputs
    # of an earlier run stay as they were
    old_term = _on_sigterm_interrupt()
    try:
        try:
            summary, _ = replay(args.log, args, reader=args.reader, sink=writer)
            wall = time.perf_counter() - t0
            n = summary["samples"]
            summary["replay_wall_s"] = round(wall, 3)
            summary["samples_per_s"] = round(n / wall, 1) if wall > 0 else None
        except BaseException:
            if isinstance(writer, _ForkedWriter):
                writer.finish(None)
            else:
                writer.abort()
            raise
        writer.finish(summary)
    finally:
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
    total = time.perf_counter() - t0
    print(f"lpvftc replay: {summary['format']} log, {n} samples over "
          f"{summary['duration_s']:.1f} s, {summary['messages_bad']} bad messages, "
          f"{len(summary['gaps'])} gaps, {summary['restarts']} restarts, "
          f"{len(summary['detections'])} detections; {n / max(wall, 1e-9):.0f} "
          f"samples/s ({summary['duration_s'] / max(total, 1e-9):.0f}x real time with the "
          f"outputs); wrote {args.out}")
    return 0

"""The shell of the wire fuzzer (`sitl.tools.fuzz` holds the pure generators): one fuzz
session against a real `lpvftc companion` or `lpvftc sitl --lockstep` process, through
its UDP socket on loopback only.

    `fuzz_companion(...)`: plays the vehicle (HEARTBEAT, LOCAL_POSITION_NED, BATTERY_STATUS,
        SYS_STATUS, ATTITUDE per 10 ms step, as sitl/vehicle/app.py does), interleaved with
        hostile datagrams, one step at a time (it waits up to STEP_WAIT_S for the
        command answering each step). Checks every SET_ACTUATOR_CONTROL_TARGET: finite,
        controls[0..3] in [0, 1], controls[4..7] = 0, addressed to the vehicle (1, 1).
    `fuzz_sitl(...)`: plays the companion (HEARTBEAT, and per step the lockstep command
        time_usec = 1000 * time_boot_ms, from a harness stabiliser), interleaved with
        hostile datagrams; afterwards reads the vehicle's MCAP /truth (this is a test
        harness: the applied command is what is checked) for non-finite or out-of-range
        applied commands, and for commands applied that the companion never sent.

Both return a `fuzz.SessionResult`: crash = the process exits by itself (its stderr tail
is kept, and the last datagrams sent, in hex, as a reproducer); stall = no output
(command, or telemetry) for more than STALL_S while valid input kept going in. The
rejections each process counted come from its /stats record (written at exit, on
SIGTERM). Bounded: `n_hostile` datagrams at most, and `max_wall_s` wall seconds at most.
"""
from __future__ import annotations

import math
import socket
import sys
import time
from collections import deque
from pathlib import Path

import numpy as np

from companion.core.config import DEFAULT_AIRFRAME, load_airframe
from companion.core.mission import load_mission
from companion.link.frames import paper_state_from_ned
from companion.logs.mcaplog import read_messages
from sitl.sim.udp_run import free_udp_port

from .child import Child
from .fuzz import (COMPANION, COMPANION_COUNTERS, COMPANION_KINDS, GAINS, HOSTILE_PER_STEP,
                   LOCKSTEP_TIMEOUT_S, LOOPBACK, PAYLOAD_KG, RECOVER_MAX_S, RECOVER_STEPS,
                   REPRO_KEEP, SCENARIO, SITL_COUNTERS, SITL_KINDS, STALL_S,
                   START_TIMEOUT_S, STEP_MS, STEP_WAIT_S, STOP_TIMEOUT_S, VEHICLE, CommandStep,
                   Hostile, KindPicker, SessionResult, VehicleStep, _batch, _command_msg,
                   _vehicle_step, check_command, companion_hostile, counter_value, mavlink2,
                   pack, sitl_hostile, stabiliser_controls)


# Before a process's first output, a stall counts only after this much more (its first
# step may wait for work a loaded machine does slowly: 1.3 s was seen); then STALL_S.
FIRST_OUTPUT_GRACE_S = 10.0


def _udp_socket() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    s.bind((LOOPBACK, 0))
    return s


def _parse_datagram(data: bytes) -> list:
    """The messages of one datagram (a fresh parser each time: UDP carries whole
    frames)."""
    mav = mavlink2.MAVLink(None)
    mav.robust_parsing = True
    try:
        msgs = mav.parse_buffer(data) or []
    except Exception:          # a peer's bug must not stop the fuzzer
        return []
    return [m for m in msgs if m.get_type() != "BAD_DATA"]


def _stats_from(log: Path) -> tuple[dict, bool]:
    try:
        stats = [m for t, _, m in read_messages(log) if t == "/stats"]
    except OSError:
        return {}, False
    return (stats[-1] if stats else {}), bool(stats)


class _Sender:
    """Sends datagrams from one socket, counts them per kind, keeps the last few."""

    def __init__(self, sock, result: SessionResult):
        self.sock = sock
        self.result = result
        self.recent: deque = deque(maxlen=REPRO_KEEP)
        self.recent_kinds: deque = deque()       # (wall, kind) for stall attribution

    def send(self, data: bytes, addr, item: Hostile | None = None) -> None:
        try:
            self.sock.sendto(data, addr)
        except OSError:
            pass
        if item is not None:
            self.result.tried[item.kind] += 1
            if item.expect:
                self.result.expected[item.expect] += 1
            now = time.monotonic()
            self.recent.append((item.kind, item.sub, data.hex()))
            self.recent_kinds.append((now, item.kind))
            while self.recent_kinds and now - self.recent_kinds[0][0] > 3 * STALL_S:
                self.recent_kinds.popleft()

    def kinds_since(self, t0: float) -> list:
        return sorted({k for t, k in self.recent_kinds if t >= t0 - STALL_S})


def _fuzz(res: SessionResult, child: Child, sock, sender, start, run, log: Path,
          counters: dict) -> bool:
    """One session, whatever happens: start() -> what run(...) needs, or None when the
    process never talked; at the end stop the process, keep the tail of its stderr (and
    the last datagrams sent when it crashed or printed a traceback), read its /stats.
    False when it never talked (then nothing is read)."""
    t_start = time.monotonic()
    try:
        first = start()
        if first is None:
            res.crashed = not child.alive()
            return False
        run(first)
        if not child.alive():
            res.crashed = True
    finally:
        res.wall_s = time.monotonic() - t_start
        res.exit_code = child.stop(STOP_TIMEOUT_S)
        sock.close()
        res.stderr_tail = child.stderr()[-2000:]
        if res.crashed or "Traceback" in res.stderr_tail:
            res.crashed = True
            res.reproducer = list(sender.recent)
    res.stats, res.log_readable = _stats_from(log)
    res.counted = {key: counter_value(res.stats, path) for key, path in counters.items()}
    return True


def _wait_first_datagram(sock, child: Child, timeout_s: float):
    """The address of the first datagram from the child (its HEARTBEAT), or None."""
    end = time.monotonic() + timeout_s
    sock.settimeout(0.2)
    while time.monotonic() < end and child.alive():
        try:
            _, addr = sock.recvfrom(65535)
            return addr
        except socket.timeout:
            continue
    return None


def _recv_all(sock, deadline: float) -> list:
    """Messages of every datagram waiting, waiting for the first until `deadline`."""
    msgs = []
    sock.settimeout(max(0.0, min(deadline - time.monotonic(), 0.05)) or 0.0001)
    try:
        data, _ = sock.recvfrom(65535)
    except OSError:            # socket.timeout and BlockingIOError among them
        return msgs
    msgs += _parse_datagram(data)
    sock.setblocking(False)
    for _ in range(1000):
        try:
            data, _ = sock.recvfrom(65535)
        except (BlockingIOError, OSError):
            break
        msgs += _parse_datagram(data)
    return msgs


class _Clock:
    """The fuzz's phases in wall time: fuzzing until `n_hostile` datagrams are sent or
    `max_wall_s` has passed, then clean steps only, for RECOVER_MAX_S at most."""

    def __init__(self, n_hostile: int, max_wall_s: float):
        self.n_hostile, self.max_wall_s = n_hostile, max_wall_s
        self.t0 = time.monotonic()
        self.t_end = None                   # wall time the fuzz ended
        self.sent = 0                       # hostile datagrams sent

    def tick(self) -> bool:
        """Advance the phase; False once the recovery time is over."""
        now = time.monotonic()
        if self.t_end is None and (self.sent >= self.n_hostile or now - self.t0 >= self.max_wall_s):
            self.t_end = now
        return self.t_end is None or now - self.t_end <= RECOVER_MAX_S

    def room(self) -> int:
        return self.n_hostile - self.sent


def _note_stall(res: SessionResult, sender: _Sender, last_out: float, stalled_since,
                t_wall0: float):
    """Opens or extends the stall record when no output came for STALL_S; returns the
    start of the current stall (or the one given)."""
    now = time.monotonic()
    if now - last_out > STALL_S and stalled_since is None:
        stalled_since = last_out
        res.stalls.append({"at_s": round(last_out - t_wall0, 3), "gap_s": 0.0,
                           "kinds": sender.kinds_since(last_out)})
    if stalled_since is not None:
        res.stalls[-1]["gap_s"] = round(now - stalled_since, 3)
    return stalled_since


class _Session:
    """What both sides of a session keep: the socket, the sender, the peer's address,
    the generator and the kind picker, the sequence number, the previous genuine step."""

    def __init__(self, res, sock, sender, addr, rng, per_step: float, kinds):
        self.res, self.sock, self.sender, self.addr, self.rng = res, sock, sender, addr, rng
        self.per_step = per_step
        self.picker = KindPicker(kinds, rng)
        self.seq = 0
        self.previous: list = []

    def going(self, child: Child, clock: _Clock) -> bool:
        """False once the process has exited by itself (a crash) or the recovery time is
        over."""
        if not child.alive():
            self.res.crashed = True
            return False
        return clock.tick()

    def hostile(self, clock: _Clock, make) -> list[Hostile]:
        """This step's hostile datagrams (none once the fuzz phase is over)."""
        n_now = 0 if clock.t_end is not None else int(self.rng.poisson(self.per_step))
        items = _batch(self.picker, make, n_now, clock.room())
        clock.sent += len(items)
        self.seq += len(items)
        return items


class _CompanionSession(_Session):
    """The vehicle's side of a companion fuzz: one genuine step plus hostile datagrams,
    then the wait for the command answering that step."""

    def __init__(self, *args):
        super().__init__(*args)
        self.mission = load_mission(SCENARIO)
        self.genuine_usec: dict = {}        # time_usec of each genuine step -> wall sent
        self.answered_usec: set = set()

    def send_step(self, k: int, clock: _Clock) -> int:
        t_ms = 1000 + k * STEP_MS           # the clock starts at 1 s
        self.genuine_usec[t_ms * 1000] = time.monotonic()
        genuine = _vehicle_step(self.rng, self.mission, t_ms, k, self.seq)
        self.seq += len(genuine)
        for d in genuine:
            self.sender.send(d, self.addr)
        self.res.steps += 1
        ctx = VehicleStep(t_ms, genuine, self.previous, self.seq)
        for it in self.hostile(clock, lambda kind: companion_hostile(kind, self.rng, ctx)):
            self.sender.send(it.data, self.addr, it)
        self.previous = genuine
        return t_ms

    def await_answer(self, t_ms: int, child: Child) -> tuple[bool, float | None]:
        """Checks every command arriving within STEP_WAIT_S; (answered, last output)."""
        res = self.res
        deadline = time.monotonic() + STEP_WAIT_S
        answered, last_out = False, None
        while time.monotonic() < deadline and not answered:
            for msg in _recv_all(self.sock, deadline):
                if msg.get_type() != "SET_ACTUATOR_CONTROL_TARGET":
                    continue
                res.outputs += 1
                last_out = time.monotonic()
                why = check_command(msg.controls, (msg.target_system, msg.target_component))
                if why:
                    res.bad_out.append({"why": why, "controls": list(msg.controls),
                                        "time_usec": msg.time_usec})
                if msg.time_usec in self.genuine_usec and msg.time_usec not in self.answered_usec:
                    self.answered_usec.add(msg.time_usec)
                    lag = time.monotonic() - self.genuine_usec[msg.time_usec]
                    res.latencies.append(lag)
                    res.late += lag > STALL_S and len(self.answered_usec) > 1
                if msg.time_usec == t_ms * 1000:
                    answered = True
            if not child.alive():
                break
        return answered, last_out

    def run(self, child: Child, clock: _Clock) -> None:
        res = self.res
        hb = pack(mavlink2.MAVLink_heartbeat_message(2, 12, 129, 0, 4, 3), VEHICLE, self.seq)
        self.sender.send(hb, self.addr)
        t_wall0 = time.monotonic()
        last_out = t_wall0 + FIRST_OUTPUT_GRACE_S      # the first answer may take start-up work
        stalled_since = None
        k = drain = 0                       # drain: clean steps answered in a row after
        while drain < RECOVER_STEPS and self.going(child, clock):
            t_ms = self.send_step(k, clock)
            answered, out_at = self.await_answer(t_ms, child)
            last_out = out_at if out_at is not None else last_out
            if clock.t_end is not None:
                drain = drain + 1 if answered else 0
                res.recovery_s = round(time.monotonic() - clock.t_end, 3)
            res.max_gap_s = max(res.max_gap_s, round(time.monotonic() - last_out, 3))
            if time.monotonic() - last_out > STALL_S:
                stalled_since = _note_stall(res, self.sender, last_out, stalled_since, t_wall0)
            elif answered:
                stalled_since = None
            k += 1
        res.answered = len(self.answered_usec)
        res.lost = res.steps - res.answered
        res.recovered = drain >= RECOVER_STEPS


def fuzz_companion(out_dir: Path, n_hostile: int, seed: int, kinds=COMPANION_KINDS,
                   max_wall_s: float = 120.0, per_step: float = HOSTILE_PER_STEP,
                   controller: str = "lpv") -> SessionResult:
    """Fuzz `lpvftc companion` through its UDP socket; see the module docstring."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    res = SessionResult("companion", list(kinds), seed)
    sock = _udp_socket()
    port = sock.getsockname()[1]
    log = out_dir / f"companion_fuzz_{seed}.mcap"
    child = Child([sys.executable, "-m", "companion.cli", "companion", "--connect",
                   f"udpout:{LOOPBACK}:{port}", "--controller", controller, "--gains",
                   str(GAINS), "--mission", str(SCENARIO), "--payload-kg", repr(PAYLOAD_KG),
                   "--log", str(log), "--wait", str(START_TIMEOUT_S)],
                  out_dir / f"companion_fuzz_{seed}.stderr", start_new_session=True)
    sender = _Sender(sock, res)

    def run(addr):
        session = _CompanionSession(res, sock, sender, addr, rng, per_step, kinds)
        session.run(child, _Clock(n_hostile, max_wall_s))
    _fuzz(res, child, sock, sender, lambda: _wait_first_datagram(sock, child, START_TIMEOUT_S),
          run, log, COMPANION_COUNTERS)
    return res


class _SitlSession(_Session):
    """The companion's side of a vehicle fuzz: per step, the harness's genuine command
    (wrong-source hostile datagrams before it, the others after), then the wait for the
    next step's telemetry."""

    def __init__(self, *args):
        super().__init__(*args)
        self.af = load_airframe(DEFAULT_AIRFRAME).airframe
        self.mass = self.af.mass_kg + PAYLOAD_KG
        self.hb = mavlink2.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3)
        self.sent: dict[int, list] = {}     # t_ms -> genuine controls
        self.foreign: dict[int, list] = {}  # t_ms -> [controls of wrong-source commands]
        self.pos = None
        self.last_hb = time.monotonic()
        self.stalled_since = None           # start of the current stall, wall

    def heartbeat(self) -> None:
        self.sender.send(pack(self.hb, COMPANION, self.seq), self.addr)
        self.seq += 1

    def first_attitude(self, child: Child):
        """Heartbeats until the vehicle talks back; its first ATTITUDE, or None."""
        end = time.monotonic() + START_TIMEOUT_S
        while time.monotonic() < end and child.alive():
            self.heartbeat()
            for msg in _recv_all(self.sock, time.monotonic() + 0.5):
                if msg.get_type() == "ATTITUDE":
                    return msg
        return None

    def send_step(self, att, clock: _Clock, z_target: float) -> tuple[int, bytes]:
        pos = self.pos
        t_ms = att.time_boot_ms
        x = paper_state_from_ned(
            [pos.x, pos.y, pos.z] if pos is not None else [0.0, 0.0, -z_target],
            [pos.vx, pos.vy, pos.vz] if pos is not None else [0.0, 0.0, 0.0],
            [att.roll, att.pitch, att.yaw], [att.rollspeed, att.pitchspeed, att.yawspeed])
        controls = stabiliser_controls(x, self.af, self.mass, z_target)
        genuine = pack(_command_msg(t_ms * 1000, controls), COMPANION, self.seq)
        self.seq += 1
        ctx = CommandStep(t_ms, controls, genuine, self.previous, self.seq)
        items = self.hostile(clock, lambda kind: sitl_hostile(kind, self.rng, ctx))
        for it in (it for it in items if it.kind == "wrong_source"):
            self.sender.send(it.data, self.addr, it)
            m = _parse_datagram(it.data)
            if m:
                self.foreign.setdefault(t_ms, []).append(list(m[0].controls[:4]))
        self.sender.send(genuine, self.addr)
        self.sent[t_ms] = controls[:4]
        for it in (it for it in items if it.kind != "wrong_source"):
            self.sender.send(it.data, self.addr, it)
        self.previous = (self.previous + [genuine])[-4:]
        self.res.steps += 1
        if time.monotonic() - self.last_hb >= 1.0:
            self.heartbeat()
            self.last_hb = time.monotonic()
        return t_ms, genuine

    def await_next(self, t_ms: int, genuine: bytes, child: Child, last_out: float,
                   t_wall0: float):
        """The next step's ATTITUDE (or None after 2 STALL_S), keeping LOCAL_POSITION_NED,
        noting stalls, feeding heartbeats and the command again while waiting."""
        nxt = None
        deadline = time.monotonic() + 2 * STALL_S
        while nxt is None and time.monotonic() < deadline and child.alive():
            for msg in _recv_all(self.sock, deadline):
                typ = msg.get_type()
                if typ == "LOCAL_POSITION_NED":
                    self.pos = msg
                elif typ == "ATTITUDE" and msg.time_boot_ms > t_ms:
                    nxt = msg
            self.stalled_since = _note_stall(self.res, self.sender, last_out,
                                             self.stalled_since, t_wall0)
            now = time.monotonic()
            if nxt is None and now - self.last_hb >= 1.0:    # keep feeding while waiting
                self.heartbeat()
                self.sender.send(genuine, self.addr)
                self.last_hb = now
        return nxt

    def run(self, child: Child, clock: _Clock, att) -> None:
        res = self.res
        t_wall0 = self.last_hb = time.monotonic()
        last_out = t_wall0 + FIRST_OUTPUT_GRACE_S      # the first step may take start-up work
        fast = 0                            # clean steps in a row answered at once
        while fast < RECOVER_STEPS and self.going(child, clock):
            t_step = time.monotonic()
            t_ms, genuine = self.send_step(att, clock, z_target=1.0)
            nxt = self.await_next(t_ms, genuine, child, last_out, t_wall0)
            if nxt is None:
                continue
            res.outputs += 1
            last_out = time.monotonic()
            res.max_gap_s = max(res.max_gap_s, round(last_out - t_step, 3))
            if clock.t_end is not None:
                # A step answered well inside the lockstep timeout: our command was taken.
                fast = fast + 1 if last_out - t_step < LOCKSTEP_TIMEOUT_S / 2 else 0
                res.recovery_s = round(last_out - clock.t_end, 3)
            self.stalled_since = None
            att = nxt
        res.recovered = fast >= RECOVER_STEPS


def fuzz_sitl(out_dir: Path, n_hostile: int, seed: int, kinds=SITL_KINDS,
              max_wall_s: float = 120.0, per_step: float = HOSTILE_PER_STEP) -> SessionResult:
    """Fuzz `lpvftc sitl --lockstep` through its UDP socket; see the module docstring."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    res = SessionResult("sitl", list(kinds), seed)
    port = free_udp_port()
    log = out_dir / f"sitl_fuzz_{seed}.mcap"
    child = Child([sys.executable, "-m", "companion.cli", "sitl", "--scenario", "2",
                   "--lockstep", "--listen", f"udpin:{LOOPBACK}:{port}", "--gcs", "none",
                   "--duration", "3600", "--log", str(log),
                   "--lockstep-timeout", repr(LOCKSTEP_TIMEOUT_S),
                   "--wait-companion", str(START_TIMEOUT_S)],
                  out_dir / f"sitl_fuzz_{seed}.stderr", start_new_session=True)
    sock = _udp_socket()
    sender = _Sender(sock, res)
    session = _SitlSession(res, sock, sender, (LOOPBACK, port), rng, per_step, kinds)
    if _fuzz(res, child, sock, sender, lambda: session.first_attitude(child),
             lambda first: session.run(child, _Clock(n_hostile, max_wall_s), first), log,
             SITL_COUNTERS):
        res.answered = counter_value(res.stats, ("commands_accepted",))
        res.lost = counter_value(res.stats, ("lockstep_timeouts",))
        _check_truth(res, log, session.af.pwm_max, session.sent, session.foreign)
    return res


def _check_truth(res: SessionResult, log: Path, pwm_max: float, sent: dict,
                 foreign: dict) -> None:
    """From the vehicle's /truth: every applied command finite and in [0, pwm_max];
    steps whose applied command is one of the wrong-source commands of that step (and
    not the genuine one)."""
    try:
        truth = [m for t, _, m in read_messages(log) if t == "/truth"]
    except OSError:
        return
    f32 = np.float32
    for m in truth:
        pwm = [math.nan if v is None else float(v) for v in m["pwm"]]
        if not all(math.isfinite(v) and -1e-12 <= v <= pwm_max + 1e-12 for v in pwm):
            res.bad_out.append({"why": "applied command non-finite or out of range",
                                "t_s": m["t_s"], "pwm": pwm})
        res.failsafe += bool(m.get("failsafe"))
        t_ms = int(round(m["t_s"] * 1000.0))
        if m.get("failsafe") or t_ms not in foreign:
            continue
        applied = np.array(pwm) / pwm_max
        genuine = np.asarray(sent.get(t_ms, [math.nan] * 4), dtype=f32)
        if np.allclose(applied, genuine, atol=1e-6):
            continue
        if any(np.allclose(applied, np.asarray(c, dtype=f32), atol=1e-6)
               for c in foreign[t_ms]):
            res.foreign_applied += 1

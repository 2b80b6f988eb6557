"""Stage loop_latency: telemetry datagram in to command datagram out over loopback UDP.

Against a real `lpvftc companion` process. The bench plays the vehicle with its own UDP
socket and pymavlink: the telemetry of the recorded closed-loop flight, as
sitl.vehicle sends it (HEARTBEAT, LOCAL_POSITION_NED, BATTERY_STATUS, SYS_STATUS,
NAMED_VALUE_FLOAT, ATTITUDE last); the companion steps on each ATTITUDE and answers
with a SET_ACTUATOR_CONTROL_TARGET whose time_usec = 1000 * time_boot_ms. At 100 Hz,
then searching up in rate for the highest rate sustained without missing deadlines (a
sample's answer arriving after the next sample is due, or none; a sample the bench
itself sent late still gets one full period). The sample times on the wire advance
10 ms per sample as in the recorded flight whatever the wall rate, so the companion
does the same work per sample as in flight, only faster.

Reference: a bare UDP echo process (sitl.tools.bench.echo) sent the same datagrams at
100 Hz right after each companion trial at 100 Hz; its latency is the echoed ATTITUDE's
arrival. The ratio companion / echo is what the operating system and the machine leave
to the companion.
"""
from __future__ import annotations

import math
import select
import socket
import subprocess
import sys
import time
from pathlib import Path

from companion.core import control
from companion.core.config import DEFAULT_AIRFRAME, load_airframe
from sitl.sim import runner
from sitl.sim.scenario_config import load_scenario

from ..child import Child
from .common import (GAINS_DIR, STEP_SCENARIO, Progress, _recorded, patched,
                     percentiles, ratio, runner_step_functions, scenario_setup)

COMPANION_START_S = 90.0        # wall seconds a companion may take to start (loaded box)
ANSWER_DRAIN_S = 2.0            # after the last sample, wait at most this for answers
TRIAL_GAP_MS = 500              # sample-time step between trials: within the assembler's
                                # 1 s rule (a longer jump costs refused samples)
TRIAL_PAUSE_S = 0.6             # wall pause before a trial: beyond the companion's stale
                                # timeout (0.3 s), so each trial starts from a fresh state
SAMPLE_MS = 10                  # sample-time step on the wire (the 100 Hz flight)
WARMUP_SAMPLES = 100
RATE_START_HZ = 100.0
RATE_MAX_HZ = 4000.0


class BenchVehicle:
    """The vehicle's end of the link: a UDP socket on loopback and pymavlink's MAVLink 2
    encoder and parser (system 1, component 1, as sitl.vehicle.app)."""

    def __init__(self):
        from pymavlink.dialects.v20 import common as mavlink2
        self.m = mavlink2
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.tx = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        self.rx = mavlink2.MAVLink(None)
        self.rx.robust_parsing = True
        self.peer = None

    @property
    def port(self) -> int:
        return self.sock.getsockname()[1]

    def close(self) -> None:
        self.sock.close()

    def receive(self) -> list:
        """(perf_counter_ns at arrival, message) of every datagram queued now."""
        got = []
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return got
            t = time.perf_counter_ns()
            self.peer = addr
            for msg in self.rx.parse_buffer(data) or []:
                got.append((t, msg))

    def wait_peer(self, timeout_s: float, alive) -> bool:
        """Wait for the companion's HEARTBEAT (it learns nothing before we know it)."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end and alive():
            select.select([self.sock], [], [], 0.1)
            for _, msg in self.receive():
                if msg.get_type() == "HEARTBEAT":
                    return True
        return False

    def encode(self, tel, time_boot_ms: int, applied=None) -> list[bytes]:
        """The datagrams of one step, in sitl.vehicle.app.Vehicle.send_telemetry's order;
        applied: the 8 controls of the command applied over the period that just ended
        (ACTUATOR_CONTROL_TARGET, before ATTITUDE), or None for no report."""
        from sitl.vehicle.app import INT16_MAX, PAYLOAD_NAME
        m, tx = self.m, self.tx
        out = [tx.local_position_ned_encode(time_boot_ms, *tel.pos_ned_m,
                                            *tel.vel_ned_m_s).pack(tx)]
        if tel.battery_due:
            out.append(tx.battery_status_encode(0, 0, 0, INT16_MAX, list(tel.cells_mv), -1,
                                                -1, -1, -1).pack(tx))
            out.append(tx.sys_status_encode(0, 0, 0, 0, tel.voltage_mv, -1, -1, 0, 0, 0, 0,
                                            0, 0).pack(tx))
        if tel.slow_due:
            out.append(tx.system_time_encode(int(time.time() * 1e6), time_boot_ms).pack(tx))
            out.append(tx.heartbeat_encode(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_GENERIC,
                                           m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
                                           | m.MAV_MODE_FLAG_SAFETY_ARMED, 0,
                                           m.MAV_STATE_ACTIVE).pack(tx))
        for _, value in tel.payloads:
            out.append(tx.named_value_float_encode(time_boot_ms, PAYLOAD_NAME, value).pack(tx))
        if applied is not None:
            out.append(tx.actuator_control_target_encode(time_boot_ms * 1000, 0,
                                                         list(applied)).pack(tx))
        out.append(tx.attitude_encode(time_boot_ms, *tel.att_frd_rad,
                                      *tel.rates_frd_rad_s).pack(tx))       # last
        return out


def command_key(msg):
    """The sample a companion's answer belongs to: its time_usec, or None."""
    return msg.time_usec if msg.get_type() == "SET_ACTUATOR_CONTROL_TARGET" else None


def echo_key(msg):
    """The sample an echoed datagram closes: the ATTITUDE's time_boot_ms in us, or None."""
    return msg.time_boot_ms * 1000 if msg.get_type() == "ATTITUDE" else None


def latency_trial(veh: BenchVehicle, packets: list[list[bytes]], stamps_usec: list[int],
                  rate_hz: float, answer=command_key) -> dict:
    """Send sample k at t0 + k / rate_hz (its ATTITUDE last) and time its answer.

    latency_k = arrival of the command with time_usec == stamps_usec[k] - end of the
    ATTITUDE's sendto; a deadline is missed when that answer arrives after sample k+1 is
    due (t0 + (k+1) / rate_hz), or never (within ANSWER_DRAIN_S after the last). When the
    bench itself sent sample k late (it shares the machine), the companion still gets one
    full period from the moment the sample went out: the bench's lateness is counted
    apart (sender_late: samples sent more than half a period after they were due)."""
    n = len(packets)
    period_ns = 1e9 / rate_hz
    index = {u: k for k, u in enumerate(stamps_usec)}
    sent = [0] * n
    got: list[int | None] = [None] * n
    other = {"duplicates": 0, "unknown": 0}

    def handle(msgs):
        for t, msg in msgs:
            key = answer(msg)
            if key is None:
                continue
            k = index.get(key)
            if k is None:
                other["unknown"] += 1
            elif got[k] is not None:
                other["duplicates"] += 1
            else:
                got[k] = t

    sock, peer = veh.sock, veh.peer
    t0 = time.perf_counter_ns() + 20_000_000
    for k in range(n):
        due = t0 + int(k * period_ns)
        while True:
            now = time.perf_counter_ns()
            if now >= due:
                break
            ready, _, _ = select.select([sock], [], [], (due - now) / 1e9)
            if ready:
                handle(veh.receive())
        for buf in packets[k]:
            sock.sendto(buf, peer)
        sent[k] = time.perf_counter_ns()
    end = time.monotonic() + ANSWER_DRAIN_S
    while None in got and time.monotonic() < end:
        select.select([sock], [], [], 0.01)
        handle(veh.receive())
    handle(veh.receive())
    lat_us, late, missing = [], 0, 0
    for k in range(n):
        if got[k] is None:
            missing += 1
            continue
        lat_us.append((got[k] - sent[k]) / 1000.0)
        if got[k] > max(t0 + (k + 1) * period_ns, sent[k] + period_ns):
            late += 1
    lag_us = [(sent[k] - (t0 + k * period_ns)) / 1000.0 for k in range(n)]
    sender_late = sum(1 for v in lag_us if v > 0.5e6 / rate_hz)
    return {"rate_hz": rate_hz, "samples": n, "answered": n - missing, "late": late,
            "missing": missing, "missed": late + missing, "sender_late": sender_late, **other,
            "latency_us": percentiles(lat_us),
            "sender_lag_us": {k: v for k, v in percentiles(lag_us).items()
                              if k in ("p50", "p99", "max")}}


class CompanionProcess(Child):
    """A real `lpvftc companion` on loopback, flying the bench's vehicle."""

    def __init__(self, veh: BenchVehicle, controller: str, workdir: Path, log: bool):
        sc = load_scenario(STEP_SCENARIO)
        af = load_airframe(DEFAULT_AIRFRAME)
        cmd = [sys.executable, "-m", "companion.cli", "companion", "--connect",
               f"udpout:127.0.0.1:{veh.port}", "--controller", controller, "--gains",
               str(GAINS_DIR / sc.gains), "--mission", str(sc.source), "--payload-kg",
               repr(sc.announced_mass_kg - af.airframe.mass_kg), "--control-hz",
               str(sc.control_hz), "--wait", str(COMPANION_START_S)]
        if log:
            cmd += ["--log", str(workdir / f"companion_{controller}_latency.mcap")]
        super().__init__(cmd, workdir / f"companion_{controller}{'_log' if log else ''}.stderr")

    def tail(self) -> str:
        return " ".join(self.stderr().split())[-300:]


class EchoProcess(Child):
    """The reference of the loop: a bare UDP echo (sitl.tools.bench.echo) on loopback,
    sending every datagram back to where it came from; veh.peer is set to it."""

    def __init__(self, veh: BenchVehicle):
        super().__init__([sys.executable, "-m", "sitl.tools.bench.echo"],
                         stdout=subprocess.PIPE, text=True)
        ready, _, _ = select.select([self.proc.stdout], [], [], COMPANION_START_S)
        line = self.proc.stdout.readline() if ready else ""
        if not line.strip().isdigit():
            self.stop()
            raise RuntimeError("the UDP echo process did not start")
        veh.peer = ("127.0.0.1", int(line))


def _flight_telemetry(number: int, seed: int) -> list:
    """(wire values of sitl.vehicle.app.telemetry, applied controls or None) of each sample
    of the lpv closed loop: the telemetry a vehicle would have sent in that flight, with
    the command that drove the motors over the period before each sample (the one the
    controller sent at the previous sample; none reported before the first)."""
    from companion.link.telemetry import command_controls
    from sitl.vehicle.app import telemetry
    sc, af, ctrl, gains = scenario_setup(number)
    calls = []
    reps = [(runner, name, _recorded(fn, calls)) for name, fn in runner_step_functions().items()]
    with patched(reps):
        log = runner.run(sc, "lpv", seed, af, ctrl, gains)
    ms = [next(a for a in args if isinstance(a, control.Measurement)) for args, _, _ in calls]
    pwm_max = af.airframe.pwm_max
    return [(telemetry(m.x, m.voltage_v, k, sc, af.airframe.mass_kg),
             command_controls(log.u_pwm[k - 1], pwm_max) if k > 0 else None)
            for k, m in enumerate(ms)]


class _Clock:
    """Sample times on the wire, increasing across trials by less than the assembler's
    1 s limit (the wall pause between trials restarts the companion's state).
    They start after the mission's last waypoint (hold_ms), where its reference is
    constant, so the reference the companion flies to is the one the recorded flight had
    for every sample of a trial window (those start there too)."""

    def __init__(self, hold_ms: int):
        self.next_ms = hold_ms + TRIAL_GAP_MS

    def stamps(self, n: int) -> list[int]:
        ms = [self.next_ms + SAMPLE_MS * j for j in range(n)]
        self.next_ms = ms[-1] + TRIAL_GAP_MS
        return ms


def _trial_window(n_flight: int, n: int, fault_k: int, hold_k: int) -> int:
    """First flight sample of a trial of n samples: from the hold on (sample hold_k), and
    spanning the fault (sample fault_k) where the flight is long enough."""
    return max(hold_k, min(n_flight - n, fault_k - n // 4))


def _run_trial(veh, tel, clock: _Clock, n: int, rate_hz: float, i0: int,
               answer=command_key) -> dict:
    n = min(n, len(tel) - i0)
    ms = clock.stamps(n)
    packets = [veh.encode(tel[i0 + j][0], ms[j], tel[i0 + j][1]) for j in range(n)]
    end = time.monotonic() + TRIAL_PAUSE_S
    while time.monotonic() < end:                  # the companion goes stale, and restarts
        select.select([veh.sock], [], [], 0.05)
        veh.receive()
    res = latency_trial(veh, packets, [t * 1000 for t in ms], rate_hz, answer)
    res["flight_samples"] = [i0, i0 + n]
    return res


def companion_work(tel: list, n: int, i0: int, hold_ms: int) -> dict:
    """The companion's work per sample without the operating system's wake-up: the
    sample's datagrams are queued on an in-process pymavlink udpin connection first, then
    timed from the first recv_match to the end of the command's send, through the same
    calls as companion.apps.companion (recv_match, TelemetryAssembler, mission reference,
    control_step, command_controls, set_actuator_control_target_send)."""
    from pymavlink import mavutil
    from companion.link.telemetry import TelemetryAssembler, command_controls
    from companion.core.mission import load_mission, reference_at
    from sitl.sim.udp_run import free_udp_port
    sc, af, ctrl, gains = scenario_setup(STEP_SCENARIO)
    params = control.make_params("lpv", af, ctrl, gains, 1.0 / sc.control_hz,
                                 sc.announced_mass_kg)
    mission = load_mission(sc.source)
    port = free_udp_port()
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=1,
                                      source_component=191, dialect="common")
    veh = BenchVehicle()
    veh.peer = ("127.0.0.1", port)
    asm, state, last_t = TelemetryAssembler(), None, math.nan
    clock = time.perf_counter_ns
    ns = []
    matched = 0
    try:
        for j in range(min(n, len(tel) - i0)):
            tel_j, applied = tel[i0 + j]
            for buf in veh.encode(tel_j, hold_ms + SAMPLE_MS * j, applied):
                veh.sock.sendto(buf, veh.peer)
            t0 = clock()
            meas = None
            while meas is None:
                msg = conn.recv_match(blocking=False)
                if msg is None:
                    break
                meas = asm.on_message(msg.get_type(), msg)
            if meas is None:
                raise RuntimeError("companion_work: a sample without its ATTITUDE")
            dt = meas.t_s - last_t
            if state is None:
                state, dt = control.initial_state(params, meas), 1.0 / sc.control_hz
            last_t = meas.t_s
            applied = getattr(asm, "applied_norm", None)
            matched += applied is not None
            u_applied = None if applied is None else [v * af.airframe.pwm_max for v in applied]
            pos, vel, yaw = reference_at(mission, meas.t_s)
            out, state = control.control_step(state, meas, control.Setpoint(pos, vel, yaw),
                                              params, dt, u_applied=u_applied)
            conn.mav.set_actuator_control_target_send(
                int(round(meas.t_s * 1000.0)) * 1000, 0, 1, 1,
                command_controls(out.u_pwm, af.airframe.pwm_max))
            ns.append(clock() - t0)
            veh.receive()
    finally:
        conn.close()
        veh.close()
    return {"how": " ".join(companion_work.__doc__.split()), "applied_matched": matched,
            "flight_samples": [i0, i0 + len(ns)],
            **{k: (v / 1000.0 if k != "n" and v is not None else v)
               for k, v in percentiles(ns).items()}}


def _rate_search(out: dict, veh, comp, tel, clock: _Clock, n_rate: int, i_rate: int,
                 tolerance: float, bisections: int, prog: Progress) -> None:
    """Up in rate, doubling while sustained, then bisecting the last step."""
    def trial(rate: float) -> dict:
        if not comp.alive():
            raise RuntimeError(f"the companion stopped: {comp.tail()}")
        res = _run_trial(veh, tel, clock, n_rate, rate, i_rate)
        res["sustained"] = res["missed"] <= math.floor(tolerance * res["samples"])
        out["search"].append(res)
        prog.step(f"{rate:.0f} Hz: {res['missed']} missed")
        return res
    lo, hi, rate = None, None, RATE_START_HZ
    while rate <= RATE_MAX_HZ:
        if not trial(rate)["sustained"]:
            hi = rate
            break
        lo, rate = rate, rate * 2.0
    for _ in range(bisections if lo is not None and hi is not None else 0):
        rate = round(math.sqrt(lo * hi))
        if rate in (lo, hi):
            break
        lo, hi = (rate, hi) if trial(float(rate))["sustained"] else (lo, rate)
    out["max_sustained_hz"] = lo
    out["first_failing_hz"] = hi
    out["rate_capped"] = hi is None
    zero = [r["rate_hz"] for r in out["search"] if r["missed"] == 0]
    out["max_hz_zero_misses"] = max(zero) if zero else None


def _echo_reference(res: dict, echo_veh, echo_clock: _Clock, tel, n: int, i0: int) -> dict:
    """The echo's trial on the same samples right after the companion's (res), and the
    companion's latency as a ratio to it."""
    ref = _run_trial(echo_veh, tel, echo_clock, n, res["rate_hz"], i0, answer=echo_key)
    res["ratio_to_echo_p50"] = ratio(res["latency_us"]["p50"], ref["latency_us"]["p50"])
    res["ratio_to_echo_p99"] = ratio(res["latency_us"]["p99"], ref["latency_us"]["p99"])
    return ref


def bench_loop_latency(quick: bool, workdir: Path, tolerance: float) -> dict:
    sc, _, _, _ = scenario_setup(STEP_SCENARIO)
    tel = _flight_telemetry(STEP_SCENARIO, 1)
    fault_k = int(round(sc.t_fault_s * sc.control_hz))
    hold_k = int(math.ceil(sc.waypoints[-1].t_s * sc.control_hz))   # reference constant
    hold_ms = hold_k * SAMPLE_MS
    n100 = 300 if quick else 2000
    n_rate = 200 if quick else 2000
    bisections = 1 if quick else 3
    variants = [("lpv", False)] if quick else [("lpv", False), ("lpv", True),
                                                ("baseline", False)]
    out = {"scenario": STEP_SCENARIO, "transport": "loopback UDP, MAVLink 2 (pymavlink)",
           "timer": "perf_counter_ns after the ATTITUDE's sendto to after the command's "
                    "recvfrom, in the bench process",
           "deadline": "answer before the next sample is due", "miss_tolerance": tolerance,
           "reference": "a bare UDP echo process (sitl.tools.bench.echo) sent the same "
                        "datagrams at 100 Hz right after each companion trial at 100 Hz; "
                        "latency to the echoed ATTITUDE", "at_100hz": {},
           "echo_at_100hz": {}, "search": []}
    prog = Progress("loop_latency", 2 * len(variants) + 7 + bisections)
    i0 = _trial_window(len(tel), n100, fault_k, hold_k)
    i_rate = _trial_window(len(tel), n_rate, fault_k, hold_k)
    out["companion_work_in_process_us"] = companion_work(tel, n100, i0, hold_ms)
    prog.step("companion work in process")
    echo_veh = BenchVehicle()
    echo = EchoProcess(echo_veh)
    echo_clock = _Clock(hold_ms)
    try:
        for controller, log in variants:
            veh = BenchVehicle()
            comp = CompanionProcess(veh, controller, workdir, log)
            try:
                if not veh.wait_peer(COMPANION_START_S, comp.alive):
                    raise RuntimeError(f"the companion did not start: {comp.tail()}")
                clock = _Clock(hold_ms)
                _run_trial(veh, tel, clock, WARMUP_SAMPLES, 100.0, hold_k)
                key = controller + (" --log" if log else "")
                res = out["at_100hz"][key] = _run_trial(veh, tel, clock, n100, 100.0, i0)
                prog.step(key + " at 100 Hz")
                out["echo_at_100hz"][key] = _echo_reference(res, echo_veh, echo_clock, tel,
                                                            n100, i0)
                prog.step(key + ": echo at 100 Hz")
                if (controller, log) == ("lpv", False):
                    _rate_search(out, veh, comp, tel, clock, n_rate, i_rate, tolerance,
                                 bisections, prog)
            finally:
                comp.stop()
                veh.close()
    finally:
        echo.stop()
        echo_veh.close()
    prog.total = prog.done
    return out

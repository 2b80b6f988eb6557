"""The MAVLink chain: the companion process against the SITL vehicle or a scripted
vehicle, over real loopback UDP with real pymavlink on both ends."""
from __future__ import annotations

import csv
import json
import math
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from companion.link import frames  # noqa: E402
from companion.link.telemetry import TelemetryAssembler, command_controls  # noqa: E402
from companion.logs.mcaplog import read_messages  # noqa: E402
from conftest import ROOT  # noqa: E402
from sitl.sim.udp_run import free_udp_port  # noqa: E402
from sitl.vehicle.app import STATUS_DISARMED, STATUS_LOST  # noqa: E402

PY = sys.executable
GAINS2 = ROOT / "gains" / "scenario2.json"
SCEN2 = ROOT / "sitl" / "scenarios" / "scenario2.toml"


# --------------------------------------------------------------------------- pure parts


def _att(t_ms, roll=0.0, pitch=0.0, yaw=0.0, rates=(0.0, 0.0, 0.0)):
    return SimpleNamespace(time_boot_ms=t_ms, roll=roll, pitch=pitch, yaw=yaw,
                           rollspeed=rates[0], pitchspeed=rates[1], yawspeed=rates[2])


def _pos(t_ms, xyz=(0.0, 0.0, -1.0), v=(0.0, 0.0, 0.0)):
    return SimpleNamespace(time_boot_ms=t_ms, x=xyz[0], y=xyz[1], z=xyz[2],
                           vx=v[0], vy=v[1], vz=v[2])


def test_assembler_converts_frames_and_units():
    a = TelemetryAssembler()
    a.on_message("LOCAL_POSITION_NED", _pos(1000, (1.0, 2.0, -3.0), (0.1, 0.2, -0.3)))
    a.on_message("SYS_STATUS", SimpleNamespace(voltage_battery=12000))
    m = a.on_message("ATTITUDE", _att(1000, 0.1, 0.2, 0.3, (0.01, 0.02, 0.03)))
    expect = frames.paper_state_from_ned(np.array([1.0, 2.0, -3.0]), np.array([0.1, 0.2, -0.3]),
                                         np.array([0.1, 0.2, 0.3]), np.array([0.01, 0.02, 0.03]))
    np.testing.assert_allclose(m.x, expect)
    assert m.x[4] == pytest.approx(3.0) and m.x[2] == pytest.approx(-2.0)   # z up, y west
    assert m.voltage_v == pytest.approx(12.0) and m.t_s == pytest.approx(1.0)


def test_battery_status_wins_over_sys_status_and_extends_above_65_V():
    a = TelemetryAssembler()
    a.on_message("BATTERY_STATUS", SimpleNamespace(voltages=[11700] + [65535] * 9))
    a.on_message("SYS_STATUS", SimpleNamespace(voltage_battery=9000))
    a.on_message("LOCAL_POSITION_NED", _pos(10))
    assert a.on_message("ATTITUDE", _att(10)).voltage_v == pytest.approx(11.7)
    a.on_message("BATTERY_STATUS", SimpleNamespace(voltages=[65534, 1000] + [65535] * 8))
    assert a.on_message("ATTITUDE", _att(20)).voltage_v == pytest.approx(66.534)
    # No fresh voltage since the last sample: NaN, not a repeat.
    assert np.isnan(a.on_message("ATTITUDE", _att(30)).voltage_v)


def test_stale_position_is_not_used_and_time_must_increase():
    a = TelemetryAssembler()
    a.on_message("LOCAL_POSITION_NED", _pos(0))
    m = a.on_message("ATTITUDE", _att(500))
    assert np.all(np.isnan(m.x[[0, 1, 2, 3, 4, 5]])) and np.all(np.isfinite(m.x[6:]))
    assert a.on_message("ATTITUDE", _att(400)) is None
    assert a.rejected["attitude timestamp not increasing"] == 1


def test_payload_announcement_reaches_one_sample():
    a = TelemetryAssembler()
    a.on_message("NAMED_VALUE_FLOAT", SimpleNamespace(name="payload_kg", value=0.2))
    assert a.on_message("ATTITUDE", _att(10)).payload_kg == pytest.approx(0.2)
    assert np.isnan(a.on_message("ATTITUDE", _att(20)).payload_kg)


def _act(t_ms, controls, group=0):
    return SimpleNamespace(time_usec=1000 * t_ms, group_mlx=group,
                           controls=list(controls) + [0.0] * (8 - len(controls)))


def test_applied_report_matched_only_to_its_own_sample():
    a = TelemetryAssembler()
    c = [0.25, 0.5, 0.75, 1.0]
    # Matched: the report of the period ending at 10 ms, before that ATTITUDE.
    a.on_message("ACTUATOR_CONTROL_TARGET", _act(10, c))
    assert a.on_message("ATTITUDE", _att(10)) is not None
    assert a.applied_norm == tuple(c)
    # Missing: nothing reported for 20 ms; the 10 ms report is not used again.
    a.on_message("ATTITUDE", _att(20))
    assert a.applied_norm is None
    # Late (reordered): the 30 ms report after its ATTITUDE serves neither that sample
    # nor the next one.
    a.on_message("ATTITUDE", _att(30))
    a.on_message("ACTUATOR_CONTROL_TARGET", _act(30, c))
    assert a.applied_norm is None and a.applied_late == 1
    a.on_message("ATTITUDE", _att(40))
    assert a.applied_norm is None
    # A report of another sample (here the next one, arrived early) is not this one's,
    # and is kept for its own.
    a.on_message("ACTUATOR_CONTROL_TARGET", _act(60, c))
    a.on_message("ATTITUDE", _att(50))
    assert a.applied_norm is None
    a.on_message("ATTITUDE", _att(60))
    assert a.applied_norm == tuple(c)
    # A rejected ATTITUDE (time going back) clears the match: nothing stepped.
    a.on_message("ACTUATOR_CONTROL_TARGET", _act(70, c))
    assert a.on_message("ATTITUDE", _att(55)) is None and a.applied_norm is None
    assert a.on_message("ATTITUDE", _att(70)) is not None and a.applied_norm == tuple(c)
    assert a.rejected == {"attitude timestamp not increasing": 1}


@pytest.mark.parametrize("controls, group, kind", [
    ([0.5, float("nan"), 0.5, 0.5], 0, "actuator_control_target non-finite"),
    ([0.5, 0.5, float("inf"), 0.5], 0, "actuator_control_target non-finite"),
    ([0.5, 0.5, 0.5, 1.01], 0, "actuator_control_target out of range"),
    ([-0.01, 0.5, 0.5, 0.5], 0, "actuator_control_target out of range"),
    ([0.5, 0.5, 0.5, 0.5], 1, "actuator_control_target wrong group"),
])
def test_invalid_applied_report_is_rejected_and_counted(controls, group, kind):
    a = TelemetryAssembler()
    a.on_message("ACTUATOR_CONTROL_TARGET", _act(10, [0.5] * 4))
    a.on_message("ACTUATOR_CONTROL_TARGET", _act(20, controls, group))
    assert a.rejected == {kind: 1}
    a.on_message("ATTITUDE", _att(10))
    assert a.applied_norm == (0.5,) * 4         # the earlier valid one still serves
    a.on_message("ATTITUDE", _att(20))
    assert a.applied_norm is None               # the invalid one never does
    # Within the 1e-6 tolerance of the wire's float32: accepted and clipped.
    a.on_message("ACTUATOR_CONTROL_TARGET", _act(30, [1.0 + 5e-7, -5e-7, 0.5, 0.5]))
    a.on_message("ATTITUDE", _att(30))
    assert a.applied_norm == (1.0, 0.0, 0.5, 0.5)


def test_command_controls_are_normalised_and_bounded():
    c = command_controls(np.array([0.025, 0.05, 0.0, 0.07]), 0.05)
    assert c[:4] == [0.5, 1.0, 0.0, 1.0] and c[4:] == [0.0] * 4


# --------------------------------------------------------------------------- end to end


def _metrics(out):
    return json.loads((out / "metrics.json").read_text())


@pytest.fixture(scope="module")
def udp_and_inproc(tmp_path_factory):
    # The nominal plant: the transports are compared in the paper's setting. (On the
    # mismatched plant the pack's voltage moves with the load, and the wire carries it
    # at 10 Hz in mV where the in-process loop passes every step's reading.)
    out = {}
    for transport in ("udp", "inproc"):
        d = tmp_path_factory.mktemp(transport)
        res = subprocess.run([PY, "-m", "companion.cli", "scenario", "1", "--transport", transport,
                              "--controller", "baseline,lpv", "--seed", "1", "--out", str(d),
                              "--no-plots", "--nominal-plant"],
                             capture_output=True, text=True, timeout=600)
        assert res.returncode == 0, res.stderr[-2000:]
        out[transport] = (d, _metrics(d))
    return out


def test_udp_run_agrees_with_inproc_within_10_percent(udp_and_inproc):
    udp, inproc = udp_and_inproc["udp"][1], udp_and_inproc["inproc"][1]
    for name in ("baseline", "lpv"):
        for key in ("z_max_dev_after_fault_m", "ise_pos_m2s"):
            a, b = udp["runs"][name][key], inproc["runs"][name][key]
            assert abs(a - b) <= 0.1 * abs(b), (name, key, a, b)
    assert udp["runs"]["lpv"]["z_max_dev_after_fault_m"] < \
        udp["runs"]["baseline"]["z_max_dev_after_fault_m"]


def test_udp_run_logs_hold_the_channels(udp_and_inproc):
    d = udp_and_inproc["udp"][0]
    comp = {t for t, _, _ in read_messages(d / "companion_lpv.mcap")}
    assert {"/estimate", "/command", "/mavlink/ATTITUDE", "/mavlink/LOCAL_POSITION_NED",
            "/mavlink/BATTERY_STATUS", "/mavlink/HEARTBEAT", "/stats"} <= comp
    sitl = {t for t, _, _ in read_messages(d / "sitl_lpv.mcap")}
    assert {"/truth", "/events", "/stats"} <= sitl
    est = [m for t, _, m in read_messages(d / "companion_lpv.mcap") if t == "/estimate"]
    assert {"x_hat", "l_hat", "eff_v", "mu", "mass_kg", "switch_factor"} <= set(est[0])
    # The scheduling weights, from which the gain in use is rebuilt with the gain file.
    assert all(abs(sum(e["mu"]) - 1.0) < 1e-9 and min(e["mu"]) >= 0.0 for e in est)


def test_lockstep_is_deterministic(tmp_path):
    runs = []
    for i in range(2):
        d = tmp_path / f"r{i}"
        res = subprocess.run([PY, "-m", "companion.cli", "scenario", "2", "--transport", "udp",
                              "--controller", "lpv", "--seed", "5", "--out", str(d),
                              "--no-plots"], capture_output=True, text=True, timeout=600)
        assert res.returncode == 0, res.stderr[-2000:]
        runs.append(_metrics(d)["runs"]["lpv"])
    assert runs[0] == runs[1]


def _companion(port, log, *extra, stderr=subprocess.PIPE):
    """lpvftc companion (lpv, scenario 2's gains and mission) sending to `port`."""
    return subprocess.Popen([PY, "-m", "companion.cli", "companion", "--connect",
                             f"udpout:127.0.0.1:{port}", "--controller", "lpv", "--gains",
                             str(GAINS2), "--mission", str(SCEN2), "--payload-kg", "0.2",
                             "--log", str(log), *extra],
                            stdout=subprocess.DEVNULL, stderr=stderr, text=True)


class _Relay:
    """A loopback UDP relay between the companion (which connects to `port`) and the
    vehicle (listening on `to`), passing every datagram unchanged and noting, with the
    wall time it passed, what the test waits for: the companion's commands (time_usec),
    the vehicle's time (ATTITUDE time_boot_ms) and its STATUSTEXTs."""

    def __init__(self, to: int):
        self.side_c = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.side_c.bind(("127.0.0.1", 0))
        self.port = self.side_c.getsockname()[1]
        self.side_v = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.side_v.bind(("127.0.0.1", 0))
        self.to = ("127.0.0.1", to)
        self.from_companion = 0                          # datagrams from the companion
        self.commands: list[tuple[float, int]] = []      # (wall s, time_usec) passed
        self.vehicle_ms = -1                             # last ATTITUDE time_boot_ms passed
        self.texts: list[tuple[float, str]] = []         # (wall s, STATUSTEXT) passed
        self.lock = threading.Lock()
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        parse = {sock: mavutil.mavlink.MAVLink(None) for sock in (self.side_c, self.side_v)}
        companion = None
        while not self.done.is_set():
            ready, _, _ = select.select([self.side_c, self.side_v], [], [], 0.05)
            for sock in ready:
                try:
                    data, addr = sock.recvfrom(65536)
                    if sock is self.side_c:
                        companion = addr
                        self.from_companion += 1
                        self.side_v.sendto(data, self.to)
                    elif companion is not None:
                        self.side_c.sendto(data, companion)
                except OSError:
                    continue                 # the companion's port is gone once it is killed
                now = time.monotonic()
                with self.lock:
                    for m in parse[sock].parse_buffer(data) or []:
                        kind = m.get_type()
                        if kind == "SET_ACTUATOR_CONTROL_TARGET":
                            self.commands.append((now, int(m.time_usec)))
                        elif kind == "ATTITUDE":
                            self.vehicle_ms = int(m.time_boot_ms)
                        elif kind == "STATUSTEXT":
                            text = m.text
                            if isinstance(text, bytes):
                                text = text.decode(errors="replace")
                            self.texts.append((now, text))

    def wait(self, what, timeout_s: float = 120.0) -> bool:
        """Wait (bounded, a guard and not a measurement) until what() holds."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            with self.lock:
                if what():
                    return True
            time.sleep(0.02)
        return False

    def close(self) -> None:
        self.done.set()
        self.thread.join(timeout=5)
        self.side_c.close()
        self.side_v.close()


def _teardown(procs, relay, errs, tmp_path) -> str:
    """Kill what still runs, close the relay and the stderr files; the tails of the
    two processes' stderr (sitl.err, comp.err) for an assertion's message."""
    for p in procs:
        if p is not None and p.poll() is None:
            p.kill()
            p.wait(timeout=30)
    relay.close()
    for f in errs:
        f.close()
    return "".join((tmp_path / n).read_text()[-1500:] for n in ("sitl.err", "comp.err"))


def test_kill_companion_triggers_failsafe_and_leaves_a_readable_log(tmp_path):
    """Timed by what it waits for, never by process start-up (which takes from one to
    twenty seconds on a loaded machine): the vehicle is started once the companion is
    up (its first heartbeat), the companion killed once the vehicle has received 200 of
    its commands, and the failsafe measured from the kill on the vehicle's own clock."""
    port = free_udp_port()
    sitl_log, comp_log = tmp_path / "sitl.mcap", tmp_path / "comp.mcap"
    relay = _Relay(port)
    errs = [open(tmp_path / name, "w") for name in ("sitl.err", "comp.err")]
    comp = _companion(relay.port, comp_log, "--wait", "600", stderr=errs[1])
    sitl = None
    try:
        up = relay.wait(lambda: relay.from_companion > 0)
        sitl = subprocess.Popen([PY, "-m", "companion.cli", "sitl", "--scenario", "2",
                                 "--listen", f"udpin:127.0.0.1:{port}", "--gcs", "none",
                                 "--speed", "1.0", "--duration", "600", "--log", str(sitl_log)],
                                stdout=subprocess.DEVNULL, stderr=errs[0])
        flying = up and relay.wait(lambda: len(relay.commands) >= 200)
        with relay.lock:
            t_kill = relay.vehicle_ms / 1000.0      # the vehicle's time as last passed on
            killed_wall = time.monotonic()
            comp.send_signal(signal.SIGKILL)
        comp.wait(timeout=30)
        failsafe = flying and relay.wait(lambda: any(
            wall >= killed_wall and text == STATUS_LOST for wall, text in relay.texts))
        sitl.send_signal(signal.SIGTERM)            # its log is closed on the way out
        sitl.wait(timeout=60)
    finally:
        report = _teardown((sitl, comp), relay, errs, tmp_path)
    assert up and flying and failsafe, report
    assert sitl.returncode == 0, report
    sent = [usec for _, usec in relay.commands]
    t_sent = sent[-1] / 1e6                  # the sample the last command answered
    events = [m for t, _, m in read_messages(sitl_log) if t == "/events"]
    fs = [e for e in events if e["kind"] == "failsafe"]
    # Commands lost to load before the kill may have had their own failsafe and
    # recovery; the one that counts is the last, which nothing ended.
    assert fs and fs[-1]["text"] in (STATUS_LOST, STATUS_DISARMED), events
    t_fs = max(e["t_s"] for e in fs if e["text"] == STATUS_LOST)
    # On the vehicle's clock: the failsafe came its --offboard-timeout (0.5 s) after the
    # last command, which arrived after the sample it answered; and measured from the
    # kill, within that timeout plus the time a command in flight at the kill took to
    # arrive (a period or two; up to a second on a loaded machine).
    assert t_fs >= t_sent + OFFBOARD_S - 1e-9
    assert t_kill <= t_fs <= t_kill + OFFBOARD_S + 1.0
    # The killed companion's log is readable and holds what it sent, in order, up to the
    # last chunk it flushed (every 0.5 s of wall time): all but about a flush interval.
    logged = [m["time_usec"] for t, _, m in read_messages(comp_log) if t == "/command"]
    assert len(logged) > 50
    assert logged == sent[:len(logged)]
    assert t_sent - logged[-1] / 1e6 <= 1.5
    truth = [m["t_s"] for t, _, m in read_messages(sitl_log) if t == "/truth"]
    assert truth[-1] >= t_fs


def _reinit_setup(airframe_cfg, controller_cfg, lqr_gains):
    from companion.core.control import Measurement, control_step, make_params, Setpoint
    af = airframe_cfg
    p = make_params("lpv", af, controller_cfg, lqr_gains(2), 0.01, af.airframe.mass_kg + 0.2)
    sp = Setpoint(np.array([0.0, 0.0, 1.0]), np.zeros(3), 0.0)

    def meas(t):
        return Measurement(t_s=t, x=np.zeros(12))
    return p, sp, meas, control_step


def test_reinit_rule_continues_carries_or_starts_from_scratch(airframe_cfg, controller_cfg,
                                                              lqr_gains):
    # Given a state after a few steps with a fault estimate, when the next sample comes
    # in time, late (a gap), after the shell's own reason (a stale link), or earlier (a
    # restart), then the one rule of the companion and of replay (core.reinit) goes on
    # with the same state and the sample interval, or carries the fault estimate and the
    # announced mass into a new state at the nominal interval (a restart too: a new time
    # line of the same vehicle); only the first sample starts from scratch.
    import dataclasses
    from companion.core.reinit import NOT_KNOWN, reported, start_step
    from companion.link.telemetry import sample_interval
    p, sp, meas, control_step = _reinit_setup(airframe_cfg, controller_cfg, lqr_gains)
    first = start_step(None, meas(1.0), math.nan, sample_interval(1.0, math.nan), p, 0.01,
                       False, NOT_KNOWN)
    assert first.new and not first.carried and first.dt_s == 0.01
    _, s = control_step(first.state, meas(1.0), sp, p, first.dt_s)
    faulty = np.array([1.0, 0.6, 1.0, 1.0])
    s = dataclasses.replace(s, est=dataclasses.replace(s.est, l_hat=faulty),
                            mass_announced=1.234)

    def at(t, again=False, applied=NOT_KNOWN):
        return start_step(s, meas(t), 1.0, sample_interval(t, 1.0), p, 0.01, again, applied)
    on = at(1.02)
    assert on.state is s and not on.new and on.dt_s == pytest.approx(0.02)
    pwm = p.af.airframe.pwm_max
    for late in (at(2.5), at(1.02, again=True), at(2.5, applied=reported([0.3] * 4, pwm))):
        assert late.new and late.carried and late.dt_s == 0.01
        assert late.state.steps == 0 and late.state.mass_announced == 1.234
        np.testing.assert_array_equal(late.state.est.l_hat, faulty)
    # the lag model starts from the vehicle's report, else from the hover trim
    np.testing.assert_allclose(at(2.5, applied=reported([0.3] * 4, pwm)).state.lag,
                               [0.3 * pwm] * 4)
    np.testing.assert_allclose(at(2.5).state.lag, p.af.airframe.hover_pwm(1.234))
    back = at(0.5)
    assert back.new and back.carried and back.state.steps == 0
    np.testing.assert_array_equal(back.state.est.l_hat, faulty)
    assert back.state.mass_announced == 1.234


def test_applied_command_rule_says_what_a_step_regresses_on():
    # Given what a shell knows of the command that drove the motors, then a step
    # regresses on it when all four are known, on its own last command when the shell
    # has none (None), and on nothing (all NaN) when part of it is unknown; the lag
    # model starts only from a vehicle's report.
    from companion.core.reinit import (NO_INPUT, NOT_KNOWN, Applied, lag_start,
                                       regressor_input, reported)
    rep = reported([0.25, 0.5, 0.75, 1.0], 0.05)
    assert rep.reported and rep.known
    assert rep.u_pwm == [v * 0.05 for v in (0.25, 0.5, 0.75, 1.0)]     # PWM = control * pwm_max
    assert regressor_input(rep) == rep.u_pwm and lag_start(rep) == rep.u_pwm
    assert regressor_input(NOT_KNOWN) is None and lag_start(NOT_KNOWN) is None
    holes = Applied([0.01, math.nan, 0.01, 0.01], True)
    assert not holes.known and regressor_input(holes) == NO_INPUT
    assert all(map(math.isnan, NO_INPUT)) and lag_start(holes) is None
    ours = Applied([0.01] * 4, False)               # a logged command, not a report
    assert regressor_input(ours) == ours.u_pwm and lag_start(ours) is None


@pytest.mark.parametrize("restart", [False, True])
def test_companion_notices_stale_telemetry_and_recovers(tmp_path, restart):
    """A scripted vehicle: heartbeat and telemetry, a 0.8 s silence, telemetry again: on
    the same time line (a link gap), or from time 0 (the vehicle's clock restarted: a
    new time line): either way the controller state is re-initialised keeping what
    still holds and rejoins; after the restart the mission clock goes on, never from
    its t = 0."""
    port = free_udp_port()
    veh = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=1,
                                     source_component=1, dialect="common")
    comp = _companion(port, tmp_path / "c.mcap", "--stale-timeout", "0.3")
    got = {"before": 0, "during": 0, "after": 0}
    phase = "before"
    t_ms, rebooted = 0, False
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and veh.recv_match(type="HEARTBEAT", blocking=True,
                                                              timeout=0.5) is None:
            pass
        veh.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_QUADROTOR,
                               mavutil.mavlink.MAV_AUTOPILOT_GENERIC, 0, 0, 4)
        start = time.monotonic()
        while time.monotonic() - start < 3.0:
            el = time.monotonic() - start
            phase = "before" if el < 1.0 else ("during" if el < 1.8 else "after")
            if restart and phase == "after" and not rebooted:
                t_ms, rebooted = 0, True     # rebooted once: its clock starts again
            if phase != "during":
                t_ms += 10
                veh.mav.local_position_ned_send(t_ms, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0)
                veh.mav.attitude_send(t_ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
                if t_ms % 1000 == 0:
                    veh.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_QUADROTOR,
                                           mavutil.mavlink.MAV_AUTOPILOT_GENERIC, 0, 0, 4)
            end = time.monotonic() + 0.01
            while time.monotonic() < end:
                m = veh.recv_match(type="SET_ACTUATOR_CONTROL_TARGET", blocking=True,
                                   timeout=max(0.0, end - time.monotonic()))
                if m is not None:
                    got[phase] += 1
                    assert all(0.0 <= c <= 1.0 for c in m.controls)
    finally:
        comp.send_signal(signal.SIGTERM)
        _, err = comp.communicate(timeout=20)
        veh.close()
    assert comp.returncode == 0
    assert "telemetry stale" in err and "telemetry resumed" in err
    assert got["before"] > 20 and got["after"] > 20
    assert got["during"] <= 2            # at most what was in flight when it stopped
    events = [m for t, _, m in read_messages(tmp_path / "c.mcap") if t == "/events"]
    reinits = [e for e in events if e["kind"] == "reinit"]
    rejoins = [e for e in events if "rejoining" in e["text"]]
    assert len(reinits) == 1 and len(rejoins) == 1
    lines = [e for e in events if "new time line" in e["text"]]
    assert len(lines) == (1 if restart else 0)
    if restart:
        # SCEN2 holds (0, 0, 1) until its 2 s, then moves. The new clock runs about 1.2 s,
        # so the reference moves after the restart only if the mission clock went on.
        cmds = [m for t, _, m in read_messages(tmp_path / "c.mcap") if t == "/command"]
        k = next(i for i in range(1, len(cmds)) if cmds[i]["t_s"] < cmds[i - 1]["t_s"])
        after = cmds[k:]
        assert max(m["t_s"] for m in after) < 2.0
        assert any(m["ref_pos_m"][0] > 1e-3 for m in after), [m["ref_pos_m"] for m in after[-3:]]


# --------------------------------------------------------------------------- blackouts
# Lockstep, scenario 2 (fault and payload drop at 12 s, announced), the companion link
# dead from 13 s: blackouts in sim time from the vehicle itself (lpvftc sitl
# --link-blackout, used by `lpvftc scenario --blackout` in lockstep), paced at real time
# so that the companion's stale timeout (0.3 s of wall time) sees the gap as in flight,
# while the vehicle's failsafe (0.5 s of sim time) falls on the same step in every run.

BLACKOUT_T0_S = 13.0
STALE_S = 0.3                 # the companion's default --stale-timeout
OFFBOARD_S = 0.5              # the vehicle's default --offboard-timeout
H10_MAX = 4.0 / 27.0          # max of the Hermite basis h10 on [0, 1] (companion.apps.companion)


def _scenario_run(out, *extra):
    # The nominal plant: these runs judge the link and the companion against the
    # paper's setting (the fault estimate ends on the fault, the vehicle's own truth).
    res = subprocess.run([PY, "-m", "companion.cli", "scenario", "2", "--transport", "udp",
                          "--controller", "lpv", "--seed", "3", "--out", str(out),
                          "--no-plots", "--nominal-plant", *extra],
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    sitl = list(read_messages(out / "sitl_lpv.mcap"))
    comp = list(read_messages(out / "companion_lpv.mcap"))
    return SimpleNamespace(
        dir=out, metrics=_metrics(out)["runs"]["lpv"],
        truth=[m for t, _, m in sitl if t == "/truth"],
        sitl_events=[m for t, _, m in sitl if t == "/events"],
        sitl_stats=[m for t, _, m in sitl if t == "/stats"][0],
        comp_events=[m for t, _, m in comp if t == "/events"],
        comp_stats=[m for t, _, m in comp if t == "/stats"][0],
        estimates=[m for t, _, m in comp if t == "/estimate"])


@pytest.fixture(scope="module")
def blackout_runs(tmp_path_factory):
    d = tmp_path_factory.mktemp("blackouts")
    return {name: _scenario_run(d / name, *extra) for name, extra in (
        ("clean", ()), ("short", ("--blackout", f"{BLACKOUT_T0_S}:0.2")),
        ("long", ("--blackout", f"{BLACKOUT_T0_S}:1.5")))}


def test_sitl_log_replay_sees_the_payload_drop_and_finds_the_fault(blackout_runs, tmp_path):
    """The vehicle's own log replayed (its /measurement, with the payload announcements
    it sent, and /applied; never /truth): the mass schedule follows the announced drop
    and the fault estimate ends on the truth, as the live companion's did."""
    clean = blackout_runs["clean"]
    res = subprocess.run([PY, "-m", "companion.cli", "replay", str(clean.dir / "sitl_lpv.mcap"),
                          "--out", str(tmp_path / "r"), "--no-plot"],
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    rows = list(csv.DictReader((tmp_path / "r" / "estimates.csv").open()))
    truth = clean.truth[-1]
    final = rows[-1]
    assert float(final["mass_kg"]) == pytest.approx(truth["mass_kg"])
    l_hat = [float(final[f"l_hat_{i}"]) for i in range(1, 5)]
    assert np.allclose(l_hat, truth["fault"], atol=0.03), (l_hat, truth["fault"])
    assert np.allclose(l_hat, clean.estimates[-1]["l_hat"], atol=0.03)


def _z_err(run, t_from, t_to=math.inf):
    return max(abs(r["x_paper"][4] - r["ref_pos_m"][2]) for r in run.truth
               if t_from <= r["t_s"] <= t_to)


def test_200_ms_blackout_is_ridden_through(blackout_runs):
    clean, short = blackout_runs["clean"], blackout_runs["short"]
    assert short.sitl_stats["blackout_steps"] == 20
    # 0.2 s < the stale timeout (wall, paced at real time) and < the failsafe's.
    texts = [e["text"] for e in short.comp_events]
    assert not any("stale" in t for t in texts), texts
    assert short.sitl_stats["failsafe_entries"] == 0 and short.comp_stats["reinits"] == 0
    assert not any(e["kind"] == "failsafe" for e in short.sitl_events)
    # The vehicle held the last command for 0.2 s: a held command is off the thrust
    # the vehicle needs by well under 10 % of its weight (1 m/s^2), which moves it by
    # at most 1/2 a T^2 = 0.02 m over T = 0.2 s more than on the clean link.
    drift = 0.5 * 1.0 * 0.2 ** 2
    m, c = short.metrics, clean.metrics
    assert not m["crashed"]
    assert m["z_max_dev_after_fault_m"] <= c["z_max_dev_after_fault_m"] + drift
    assert m["xy_max_dev_after_fault_m"] <= c["xy_max_dev_after_fault_m"] + drift
    assert m["fdd"]["t_conv_s"] is not None
    assert np.allclose(m["fdd"]["est_final"], m["fdd"]["true"], atol=0.03)


def test_long_blackout_trips_stale_and_failsafe_then_recovers(blackout_runs):
    from companion.link.telemetry import TIMELINE_SWITCH
    clean, long = blackout_runs["clean"], blackout_runs["long"]
    # The first sample after a gap over MAX_SAMPLE_GAP_S starts a time line that the
    # companion follows at its TIMELINE_SWITCH-th sample (link.py): it resumes then.
    t_end = BLACKOUT_T0_S + 1.5 + 0.01 * (TIMELINE_SWITCH - 1)
    assert long.sitl_stats["blackout_steps"] == 150
    # Both sides noticed: the companion's stale handling, the vehicle's failsafe 0.5 s
    # (sim) after the last command (the answer to step 12.99 s), ended by the first
    # command after the gap.
    ctexts = [(e["t_s"], e["text"]) for e in long.comp_events]
    stale = [t for t, x in ctexts if "telemetry stale" in x]
    resumed = [t for t, x in ctexts if "telemetry resumed" in x]
    assert len(stale) == 1 and len(resumed) == 1 and resumed[0] == pytest.approx(t_end)
    assert [e["kind"] for e in long.comp_events].count("reinit") == 1
    fs = [(e["t_s"], e["text"]) for e in long.sitl_events if e["kind"] == "failsafe"]
    assert fs == [(pytest.approx(BLACKOUT_T0_S - 0.01 + OFFBOARD_S), "offboard lost: failsafe"),
                  (pytest.approx(t_end), "offboard regained")]
    assert long.sitl_stats["failsafe_entries"] == 1
    assert not long.metrics["crashed"] and long.sitl_stats["impacts"] == 0
    # The fault estimate and the detection survive the re-initialisation.
    est = {round(e["t_s"], 2): e for e in long.estimates}
    before, after = est[round(BLACKOUT_T0_S - 0.01, 2)], est[round(t_end, 2)]
    assert after["l_hat"] == pytest.approx(before["l_hat"], abs=1e-9)
    assert after["detected"] and after["t_detect_s"] == before["t_detect_s"]
    assert after["mass_kg"] == pytest.approx(1.4)        # the drop announced at 12 s
    m = long.metrics
    assert m["fdd"]["t_conv_s"] is not None
    assert np.allclose(m["fdd"]["est_final"], m["fdd"]["true"], atol=0.03)
    # While rejoining: the setpoint leaves the vehicle's state at the resume along a
    # cubic that overshoots by at most H10_MAX T |vz| (companion.core.mission.rejoin_setpoint),
    # so the altitude error stays below the error at the resume plus that, plus a
    # tracking margin of 0.05 m.
    rejoin = [x for _, x in ctexts if x.startswith("rejoining")]
    assert len(rejoin) == 1
    dur = float(rejoin[0].rsplit("over ", 1)[1].split(" s")[0])
    r0 = next(r for r in long.truth if r["t_s"] == pytest.approx(t_end))
    e0 = abs(r0["x_paper"][4] - r0["ref_pos_m"][2])
    assert _z_err(long, t_end, t_end + dur) <= e0 + H10_MAX * dur * abs(r0["x_paper"][5]) + 0.05
    # Once rejoined (and 2 s to settle), as on the clean link.
    t_back = t_end + dur + 2.0
    assert t_back < 28.0
    assert _z_err(long, t_back) <= 3.0 * _z_err(clean, t_back)


# --------------------------------------------------------------------------- lossy link


def _short_scenario2(tmp_path):
    """Scenario 2 shortened: hover at 1 m, the fault and the announced drop at 3 s, 9 s."""
    text = SCEN2.read_text()
    text = text.replace("duration_s = 30.0", "duration_s = 9.0")
    text = text.replace("t_fault_s = 12.0", "t_fault_s = 3.0").replace("t_s = 12.0", "t_s = 3.0")
    text = text[:text.index("[[waypoint]]\nt_s = 2.0")]
    assert text.count("t_s = 3.0") == 3 and "[[waypoint]]" in text   # t_fault_s, fault, drop
    f = tmp_path / "scenario2_short.toml"
    f.write_text(text)
    return f


def _lhat_errors(out):
    """(t, |l_hat - true| per motor) at every vehicle step, the companion's latest
    estimate held between its samples (what it believed then)."""
    truth = [m for t, _, m in read_messages(out / "sitl_lpv.mcap") if t == "/truth"]
    est = sorted((m["t_s"], m["l_hat"]) for t, _, m in read_messages(out / "companion_lpv.mcap")
                 if t == "/estimate")
    ts, rows, j = [], [], -1
    for r in truth:
        while j + 1 < len(est) and est[j + 1][0] <= r["t_s"] + 1e-9:
            j += 1
        if j >= 0:
            ts.append(r["t_s"])
            rows.append(np.abs(np.array(est[j][1]) - np.array(r["fault"])))
    return np.array(ts), np.array(rows)


def test_lossy_link_the_companion_uses_what_the_vehicle_applied(tmp_path):
    """10 % loss and 20 ms jitter both ways: lost commands make the vehicle hold the
    previous one; the companion's regressor gets the vehicle's report whenever it came
    before its ATTITUDE, and the fault estimate converges as on a clean link."""
    scen = _short_scenario2(tmp_path)
    runs = {}
    for name, extra in (("clean", ()), ("lossy", ("--loss", "0.1", "--jitter-ms", "20"))):
        out = tmp_path / name
        res = subprocess.run([PY, "-m", "companion.cli", "scenario", str(scen), "--transport",
                              "udp", "--controller", "lpv", "--seed", "1", "--out", str(out),
                              "--no-plots", "--nominal-plant", *extra],
                             capture_output=True, text=True, timeout=600)
        assert res.returncode == 0, res.stderr[-2000:]
        runs[name] = out
    lossy = runs["lossy"]
    applied = {round(m["t_s"], 6): m for t, _, m in read_messages(lossy / "sitl_lpv.mcap")
               if t == "/applied"}
    cmds = [m for t, _, m in read_messages(lossy / "companion_lpv.mcap") if t == "/command"]
    matched = [c for c in cmds if c["u_applied"][0] is not None]
    assert len(cmds) > 300 and len(matched) > 100          # about half come in time
    held = 0
    for c in matched:
        a = applied[round(c["t_s"], 6)]
        np.testing.assert_allclose(c["u_applied"], a["u_pwm"], rtol=1e-6, atol=1e-12)
        held += a["source"] != "companion"
    assert held > 0          # lost commands happened, and the companion knew what was held
    stats = [m for t, _, m in read_messages(lossy / "sitl_lpv.mcap") if t == "/stats"][0]
    assert stats["lockstep_timeouts"] > 0
    # Convergence as on a clean link: after the first second from the fault, the RMS
    # error of the estimate at most twice the clean run's, and the last second's mean
    # estimate within the convergence tolerance (0.03) of the truth.
    rms = {}
    for name, out in runs.items():
        t, err = _lhat_errors(out)
        rms[name] = float(np.sqrt(np.mean(err[t >= 4.0] ** 2)))
        assert np.all(np.mean(err[t >= 8.0], axis=0) <= 0.03), name
    assert rms["lossy"] <= 2.0 * rms["clean"], rms


def test_time_line_rules_of_the_assembler():
    """A stray ATTITUDE stamped far in the future is refused without disturbing the
    genuine samples; a real jump (restart, the link back after a long gap) is followed
    once TIMELINE_SWITCH samples agree on it; duplicates and a stalled clock never are."""
    from companion.link.telemetry import MAX_SAMPLE_GAP_S, TIMELINE_SWITCH
    a = TelemetryAssembler()
    assert a.on_message("ATTITUDE", _att(1000)) is not None
    assert a.on_message("ATTITUDE", _att(4_000_000)) is None          # the stray one
    assert all(a.on_message("ATTITUDE", _att(1000 + 10 * k)) is not None for k in range(1, 20))
    assert a.rejected == {"attitude timestamp jumped ahead": 1}
    # The link back after a gap longer than MAX_SAMPLE_GAP_S: followed at the
    # TIMELINE_SWITCH-th sample of the new line.
    t0 = 1190 + int(1000 * MAX_SAMPLE_GAP_S) + 500
    got = [a.on_message("ATTITUDE", _att(t0 + 10 * k)) for k in range(2 * TIMELINE_SWITCH)]
    assert [m is not None for m in got] == [False] * (TIMELINE_SWITCH - 1) + \
        [True] * (TIMELINE_SWITCH + 1)
    assert a.timeline_resets == 1
    assert a.rejected["attitude timestamp jumped ahead"] == 1 + TIMELINE_SWITCH - 1
    # An autopilot restart (time back to 0), likewise.
    got = [a.on_message("ATTITUDE", _att(10 * k)) for k in range(2 * TIMELINE_SWITCH)]
    assert sum(m is not None for m in got) == TIMELINE_SWITCH + 1
    assert a.timeline_resets == 2
    # A stalled clock (the same stamp again and again) never becomes a time line.
    b = TelemetryAssembler()
    b.on_message("ATTITUDE", _att(5000))
    assert all(b.on_message("ATTITUDE", _att(4000)) is None for _ in range(5 * TIMELINE_SWITCH))
    assert b.timeline_resets == 0

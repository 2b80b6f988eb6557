"""`lpvftc sitl` (sitl.vehicle.app): the pure pieces against independent references, and the
vehicle process over real UDP sockets on 127.0.0.1 with pymavlink on both ends.

Every socket test starts `python -m sitl.vehicle.app` with a short --duration, talks to it as
a companion would (system 1, component 191, HEARTBEAT first) and bounds every loop by a
wall-clock deadline.
"""
from __future__ import annotations

import math
import re
import signal
import socket
import subprocess
import sys
import time
from collections import Counter

import numpy as np
import pytest

from sitl.vehicle import app as vehicle  # sets MAVLINK20 before pymavlink.mavutil is imported
from pymavlink import mavutil  # noqa: E402

from companion.core.config import load_airframe
from companion.link.frames import paper_state_from_ned
from companion.logs.mcaplog import read_messages
from conftest import ROOT
from sitl.sim import plant
from sitl.sim.scenario_config import load_scenario, truth_at

AF = load_airframe()
PWM_MAX = AF.airframe.pwm_max
SC2 = load_scenario(2)
HOVER_16 = AF.airframe.hover_pwm(1.6) / PWM_MAX      # normalized hover command, 1.6 kg
COMPANION_COMP = 191
WALL_LIMIT_S = 20.0                                  # no socket test waits longer


# --------------------------------------------------------------------------- pure core


def _cmd(controls, ts=1, tc=1, group=0, time_usec=0):
    return {"time_usec": time_usec, "group_mlx": group, "target_system": ts,
            "target_component": tc, "controls": list(controls) + [0.0] * (8 - len(controls))}


def test_parse_command_accepts_unit_range_and_scales_to_pwm():
    pwm, reason = vehicle.parse_command(_cmd([0.0, 0.25, 0.5, 1.0]), PWM_MAX)
    assert reason == "ok"
    np.testing.assert_allclose(pwm, [0.0, 0.25 * PWM_MAX, 0.5 * PWM_MAX, PWM_MAX])
    # Within the tolerance: accepted and clipped to [0, pwm_max].
    pwm, reason = vehicle.parse_command(_cmd([-5e-7, 0.5, 0.5, 1.0 + 5e-7]), PWM_MAX)
    assert reason == "ok" and pwm[0] == 0.0 and pwm[3] == PWM_MAX


@pytest.mark.parametrize("fields, reason", [
    (_cmd([0.5, math.nan, 0.5, 0.5]), "non_finite"),
    (_cmd([0.5, 0.5, math.inf, 0.5]), "non_finite"),
    (_cmd([0.5, 1.5, 0.5, 0.5]), "out_of_range"),
    (_cmd([0.5, 0.5, 0.5, -2e-6]), "out_of_range"),
    (_cmd([0.5] * 4, ts=2), "wrong_target"),
    (_cmd([0.5] * 4, tc=191), "wrong_target"),
    (_cmd([0.5] * 4, group=1), "wrong_group"),
    ({"target_system": 1}, "malformed"),
])
def test_parse_command_rejects(fields, reason):
    assert vehicle.parse_command(fields, PWM_MAX) == (None, reason)


def test_rates_of_the_slow_streams():
    hz = 100
    ks = range(0, 301)
    assert [k for k in ks if vehicle.due(k, hz, 1)] == [0, 100, 200, 300]
    assert [k for k in ks if vehicle.due(k, hz, 10)] == list(range(0, 301, 10))
    assert all(vehicle.due(k, 5, 10) for k in range(20))    # faster than control: every step


def test_telemetry_converts_frames_and_round_trips():
    y = np.array([1.0, 0.1, 2.0, 0.2, 3.0, 0.3, 0.05, 0.5, 0.04, 0.4, 0.3, 0.03])
    y[9] = np.nan                                 # an unmeasured state goes out as NaN
    tel = vehicle.telemetry(y, 12.4, 250, SC2, AF.airframe.mass_kg)
    assert tel.time_boot_ms == 2500
    # PAPER-NOTES section 7, independently: north = x, east = -y, down = -z,
    # roll = phi, pitch = -theta, yaw = -psi (and the rates alike).
    np.testing.assert_allclose(tel.pos_ned_m, [1.0, -2.0, -3.0])
    np.testing.assert_allclose(tel.vel_ned_m_s, [0.1, -0.2, -0.3])
    np.testing.assert_allclose(tel.att_frd_rad, [0.05, -0.04, -0.3])
    assert tel.rates_frd_rad_s[0] == 0.5 and math.isnan(tel.rates_frd_rad_s[1])
    assert tel.rates_frd_rad_s[2] == -0.03
    back = paper_state_from_ned(tel.pos_ned_m, tel.vel_ned_m_s, tel.att_frd_rad,
                                tel.rates_frd_rad_s)
    np.testing.assert_array_equal(np.isnan(back), np.isnan(y))
    np.testing.assert_allclose(back[~np.isnan(y)], y[~np.isnan(y)])
    assert tel.voltage_mv == 12400 and tel.battery_due and not tel.slow_due


def test_payload_announcement_window():
    # Scenario 2: announced drop to 1.4 kg at 12 s: steps 1200..1204 carry it.
    hz = SC2.control_hz
    carrying = [k for k in range(1190, 1215)
                if vehicle.payload_announcements(SC2, k, AF.airframe.mass_kg)]
    assert carrying == [1200, 1201, 1202, 1203, 1204]
    (ms, kg), = vehicle.payload_announcements(SC2, 1203, AF.airframe.mass_kg)
    assert ms == 12000 and kg == pytest.approx(1.4 - 1.4)
    assert vehicle.payload_announcements(SC2, 0, AF.airframe.mass_kg) == ()
    assert hz == 100


def test_fallback_at_its_target_and_level_commands_equal_motors_below_hover():
    s = plant.hover_state(AF.airframe, AF.battery, truth_at(SC2, 0.0))
    hold = HOVER_16 * PWM_MAX
    pwm = vehicle.fallback_pwm(s, hold, s[4], AF.airframe)
    # At the altitude target and at rest only the descent-speed term acts:
    # u_z = T_hold (1 - kd_z v_d / g), shared equally by the four motors.
    fb, g = vehicle.FALLBACK, AF.airframe.gravity_m_s2
    np.testing.assert_allclose(pwm, hold * (1.0 - fb.z_kd_1_s * fb.descent_m_s / g) * np.ones(4),
                               rtol=1e-12)


def test_fallback_levels_descends_and_lands_softly():
    """Closed loop with the nonlinear plant: from a 0.3 rad roll and -0.2 rad pitch, rolling
    and yawing, it levels within 2 s, descends near 0.3 m/s and touches down below the
    impact speed."""
    a, bat = AF.airframe, AF.battery
    truth = truth_at(SC2, 0.0)
    s = plant.hover_state(a, bat, truth, pos_m=(0.0, 0.0, 2.0))
    s[6], s[7], s[8], s[11] = 0.3, 1.0, -0.2, 1.0
    collective = float(np.mean(plant.hover_pwm(a, bat, truth)))
    dt, z0 = 0.01, s[4]
    vz_seen, touchdown = [], None
    for k in range(1500):
        t = k * dt
        if plant.on_ground(s):
            touchdown = t
            break
        z_target = z0 - vehicle.FALLBACK.descent_m_s * t
        before = s
        s = plant.advance(s, vehicle.fallback_pwm(s, collective, z_target, a), dt, 10, a, bat,
                          truth)
        assert not plant.impact(before, s)
        if t >= 2.0:
            # level, but for the braking tilt against the drift the upset left
            assert max(abs(s[6]), abs(s[8])) < vehicle.FALLBACK.max_tilt_rad
            vz_seen.append(s[5])
        if t >= 4.0:
            assert abs(s[6]) < 0.02 and abs(s[8]) < 0.02
    assert touchdown is not None and touchdown < 12.0
    assert np.median(vz_seen) == pytest.approx(-0.3, abs=0.05)


@pytest.mark.parametrize("heading", [0.0, 1.2, -2.5])
def test_fallback_brakes_a_drifting_vehicle(heading):
    """From 2 m/s along x and -1.5 m/s along y, level, at any heading: the horizontal
    speed decays at about brake_1_s (e^-1 per second) within the tilt limit."""
    a, bat = AF.airframe, AF.battery
    fb = vehicle.FALLBACK
    truth = truth_at(SC2, 0.0)
    s = plant.hover_state(a, bat, truth, pos_m=(0.0, 0.0, 5.0))
    s[1], s[3], s[10] = 2.0, -1.5, heading
    collective = float(np.mean(plant.hover_pwm(a, bat, truth)))
    dt, z0 = 0.01, s[4]
    speed = []
    for k in range(600):
        z_target = z0 - fb.descent_m_s * k * dt
        s = plant.advance(s, vehicle.fallback_pwm(s, collective, z_target, a), dt, 10, a, bat,
                          truth)
        assert max(abs(s[6]), abs(s[8])) < fb.max_tilt_rad + 0.05
        speed.append(math.hypot(s[1], s[3]))
    # v_dot = -brake v: e^-1 per second once the tilt follows (its loop, 4 rad/s, lags
    # the reference by ~0.5 s and overshoots a little): under a tenth of the initial
    # 2.5 m/s after 2.5 s, and stopped after 5 s.
    assert speed[250] < 0.1 * 2.5 and max(speed[500:]) < 0.02


# --------------------------------------------------------------------------- bad input


def test_bad_arguments_one_line_exit_2(capsys, tmp_path):
    cases = [(["--scenario", "7"], "out of range"),
             (["--speed", "-1"], "--speed"),
             (["--listen", "tcp:1.2.3.4"], "--listen"),
             (["--lockstep", "--speed", "2"], "not allowed"),
             (["--airframe", str(tmp_path / "missing.toml")], "no such file")]
    for argv, needle in cases:
        assert vehicle.main(argv) == 2
        err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
        assert len(err) == 1 and err[0].startswith("lpvftc sitl: ") and needle in err[0], err


def test_listen_port_in_use_is_refused(capsys):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
        busy.bind(("127.0.0.1", 0))
        port = busy.getsockname()[1]
        assert vehicle.main(["--listen", f"udpin:127.0.0.1:{port}", "--gcs", "none"]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1 and err[0].startswith("lpvftc sitl: cannot open a link"), err


# --------------------------------------------------------------------------- processes


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Sitl:
    """The vehicle subprocess on fresh loopback ports."""

    def __init__(self, tmp_path, *args, gcs=True):
        self.port = free_port()
        self.gcs_port = free_port()
        self.log = tmp_path / f"sitl_{self.port}.mcap"
        self.out = (tmp_path / f"sitl_{self.port}.out").open("w")
        cmd = [sys.executable, "-m", "sitl.vehicle.app", "--listen",
               f"udpin:127.0.0.1:{self.port}",
               "--gcs", f"udpout:127.0.0.1:{self.gcs_port}" if gcs else "none",
               "--log", str(self.log), *args]
        self.proc = subprocess.Popen(cmd, cwd=ROOT, stdout=self.out, stderr=subprocess.STDOUT)

    def wait(self, timeout=10.0) -> int:
        try:
            return self.proc.wait(timeout=timeout)
        finally:
            self.out.close()

    def kill(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=5)

    def records(self, topic):
        return [m for tp, _, m in read_messages(self.log) if tp == topic]


@pytest.fixture
def sitl(tmp_path):
    started = []

    def start(*args, gcs=True):
        v = Sitl(tmp_path, *args, gcs=gcs)
        started.append(v)
        return v
    yield start
    for v in started:
        v.kill()


class Peer:
    """A pymavlink endpoint in the test: the companion (udpout) or a GCS (udpin)."""

    def __init__(self, device):
        mavutil.set_dialect("common")
        self.conn = mavutil.mavlink_connection(device, source_system=1,
                                               source_component=COMPANION_COMP)
        self.next_hb = 0.0

    def heartbeat(self, every_s=0.2):
        if time.monotonic() >= self.next_hb:
            m = mavutil.mavlink
            self.conn.mav.heartbeat_send(m.MAV_TYPE_ONBOARD_CONTROLLER, m.MAV_AUTOPILOT_INVALID,
                                         0, 0, m.MAV_STATE_ACTIVE)
            self.next_hb = time.monotonic() + every_s

    def recv(self, timeout=0.05):
        m = self.conn.recv_match(blocking=True, timeout=timeout)
        return None if m is None or m.get_type() == "BAD_DATA" else m

    def queued(self):
        """Every message queued now, without waiting (BAD_DATA left out)."""
        got = []
        while (m := self.conn.recv_match(blocking=False)) is not None:
            if m.get_type() != "BAD_DATA":
                got.append(m)
        return got

    def command(self, time_boot_ms, controls, ts=1, tc=1, src=None):
        c = list(controls) + [0.0] * (8 - len(controls))
        mav = self.conn.mav
        own = (mav.srcSystem, mav.srcComponent)
        if src is not None:                       # sent as someone else
            mav.srcSystem, mav.srcComponent = src
        try:
            mav.set_actuator_control_target_send(int(time_boot_ms) * 1000, 0, ts, tc, c)
        finally:
            mav.srcSystem, mav.srcComponent = own

    def close(self):
        self.conn.close()


def fly(peer, respond, until=None, wall_s=WALL_LIMIT_S, hb_every_s=0.2):
    """Companion loop: answer each ATTITUDE with respond(k, msg) -> list of command kwargs
    (or None). Stops at 'scenario complete', when until(msgs) is true, or after wall_s.
    Returns every message received, in order."""
    msgs = []
    end = time.monotonic() + wall_s
    while time.monotonic() < end:
        peer.heartbeat(hb_every_s)
        m = peer.recv()
        if m is None:
            continue
        msgs.append(m)
        if m.get_type() == "ATTITUDE":
            for kw in respond(int(round(m.time_boot_ms / 10)), m) or []:
                peer.command(m.time_boot_ms, **kw)
        if m.get_type() == "STATUSTEXT" and m.text == vehicle.STATUS_COMPLETE:
            # Collect what follows (the repeats) for a moment; bounded.
            tail_end = time.monotonic() + 0.2
            while time.monotonic() < tail_end:
                if (m := peer.recv(0.02)) is not None:
                    msgs.append(m)
            break
        if until is not None and until(msgs):
            break
    return msgs


def hover(k, m):
    return [{"controls": [HOVER_16] * 4}]


def of(msgs, kind):
    return [m for m in msgs if m.get_type() == kind]


# What the real-time test waits for on the companion link: two HEARTBEATs (1 Hz sim), a
# SYSTEM_TIME, two BATTERY_STATUS and SYS_STATUS (10 Hz) and more than 50 ATTITUDEs;
# besides, a TIMESYNC reply on each link and a HEARTBEAT and an ATTITUDE on the GCS link.
REALTIME_NEEDS = {"HEARTBEAT": 2, "SYSTEM_TIME": 1, "BATTERY_STATUS": 2, "SYS_STATUS": 2,
                  "ATTITUDE": 51}
TIMESYNC_RETRY_S = 1.0          # a TIMESYNC request without reply is sent again


class _Collector:
    """Messages of one link as they come, counted by kind, with the TIMESYNC requests
    sent on it (again after TIMESYNC_RETRY_S until one is answered)."""

    def __init__(self, peer, ts1: int):
        self.peer, self.ts1 = peer, ts1
        self.msgs, self.kinds = [], Counter()
        self.requests, self.next_request = 0, 0.0
        # the test reads in bursts on a loaded machine: room for seconds of telemetry
        peer.conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)

    def take(self, msgs) -> None:
        self.msgs += msgs
        self.kinds.update(m.get_type() for m in msgs)
        if self.msgs and not self.replies() and time.monotonic() >= self.next_request:
            self.peer.conn.mav.timesync_send(0, self.ts1)
            self.requests += 1
            self.next_request = time.monotonic() + TIMESYNC_RETRY_S

    def replies(self) -> list:
        return of(self.msgs, "TIMESYNC") if self.kinds["TIMESYNC"] else []


def test_realtime_telemetry_heartbeat_battery_timesync_and_gcs(sitl):
    # Given a vehicle in real time, whose flight (10 s sim, longer than the test needs)
    # starts whenever its process is up, when the test has found it and collected what
    # it waits for (or the flight ended), then the vehicle is stopped by a signal: the
    # waiting is counted from what is waited for, not from the process start, so a
    # loaded machine only makes it later. The nominal plant: the map battery reads the
    # scenario's 12.5 V (the physics pack would read its loaded voltage).
    v = sitl("--speed", "1", "--duration", "10", "--nominal-plant")
    peer = Peer(f"udpout:127.0.0.1:{v.port}")
    gcs = Peer(f"udpin:127.0.0.1:{v.gcs_port}")
    sent_ts = 123456789
    comp, ground = _Collector(peer, sent_ts), _Collector(gcs, sent_ts + 1)

    def done() -> bool:
        return (all(comp.kinds[k] >= n for k, n in REALTIME_NEEDS.items()) and comp.replies()
                and ground.kinds["HEARTBEAT"] and ground.kinds["ATTITUDE"]
                and ground.replies())
    try:
        complete = False
        end = time.monotonic() + WALL_LIMIT_S
        while time.monotonic() < end and not done() and not complete:
            peer.heartbeat()
            first = peer.recv(0.02)
            got = ([first] if first is not None else []) + peer.queued()
            complete = any(m.get_type() == "STATUSTEXT" and m.text == vehicle.STATUS_COMPLETE
                           for m in got)
            comp.take(got)
            ground.take(gcs.queued())
        if not complete:
            v.proc.send_signal(signal.SIGINT)
        assert v.wait(timeout=WALL_LIMIT_S) == 0
    finally:
        peer.close()
        gcs.close()
    assert done(), (comp.kinds, ground.kinds)
    msgs, gcs_msgs = comp.msgs, ground.msgs

    m = mavutil.mavlink
    hbs = of(msgs, "HEARTBEAT")
    assert hbs, "no HEARTBEAT"
    for hb in hbs:
        assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)
        assert hb.type == m.MAV_TYPE_QUADROTOR and hb.autopilot == m.MAV_AUTOPILOT_GENERIC
        assert hb.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED
        assert hb.system_status == m.MAV_STATE_ACTIVE
    assert all(msg.get_msgbuf()[0] == 0xFD for msg in msgs)        # MAVLink 2 frames
    att, lpos = of(msgs, "ATTITUDE"), of(msgs, "LOCAL_POSITION_NED")
    assert len(att) > 50 and len(lpos) >= len(att)
    # Hovering at 1 m on the initial trim (no command yet: no failsafe): NED down = -1 m.
    assert np.median([p.z for p in lpos]) == pytest.approx(-1.0, abs=0.02)
    # ATTITUDE closes each step: the LOCAL_POSITION_NED of a step comes before it.
    seen_pos = set()
    for msg in msgs:
        if msg.get_type() == "LOCAL_POSITION_NED":
            seen_pos.add(msg.time_boot_ms)
        elif msg.get_type() == "ATTITUDE":
            assert msg.time_boot_ms in seen_pos
    bats, syss = of(msgs, "BATTERY_STATUS"), of(msgs, "SYS_STATUS")
    assert bats and syss
    for b in bats:     # 12.5 V, voltage noise 0.02 V: within 5 sigma = 100 mV
        assert abs(b.voltages[0] - 12500) <= 100 and list(b.voltages[1:]) == [65535] * 9
        assert b.current_battery == -1 and b.battery_remaining == -1
        assert b.temperature == 32767
    assert all(abs(s.voltage_battery - 12500) <= 100 for s in syss)
    assert np.std([b.voltages[0] for b in bats]) > 0          # noisy, not a constant
    replies = comp.replies()
    assert 1 <= len(replies) <= comp.requests
    assert all(r.ts1 == sent_ts and r.tc1 > 0 for r in replies)
    assert of(msgs, "SYSTEM_TIME")
    # The ground station sees the same vehicle.
    gtypes = {g.get_type() for g in gcs_msgs}
    assert {"HEARTBEAT", "ATTITUDE"} <= gtypes
    g_hb = of(gcs_msgs, "HEARTBEAT")[0]
    assert g_hb.type == m.MAV_TYPE_QUADROTOR and g_hb.get_srcSystem() == 1
    g_replies = ground.replies()
    assert 1 <= len(g_replies) <= ground.requests
    assert all(r.ts1 == sent_ts + 1 and r.tc1 > 0 for r in g_replies)
    stats = v.records("/stats")[0]
    assert len(replies) + len(g_replies) <= stats["timesync_answered"] \
        <= comp.requests + ground.requests
    assert stats["completed"] or not complete
    assert stats["steps"] >= len(att) and stats["failsafe_entries"] == 0


def test_lockstep_holds_without_commands_then_runs_fast(sitl):
    timeout_s = 0.25
    v = sitl("--lockstep", "--lockstep-timeout", str(timeout_s), "--duration", "2",
             "--seed", "3")
    peer = Peer(f"udpout:127.0.0.1:{v.port}")
    try:
        silent_s = 1.2
        # Silent from the first step on (however long the process took to start)...
        silent = fly(peer, lambda k, m: None, until=lambda ms: bool(of(ms, "ATTITUDE")))
        silent += fly(peer, lambda k, m: None, wall_s=silent_s)
        n_silent = len(of(silent, "ATTITUDE"))
        # ...one step per timeout at most (plus the first, the one it waited on and one
        # in flight).
        assert 2 <= n_silent <= silent_s / timeout_s + 3
        t0 = time.monotonic()
        rest = fly(peer, hover)
        wall = time.monotonic() - t0
        assert v.wait() == 0
    finally:
        peer.close()
    ms = [a.time_boot_ms for a in of(silent + rest, "ATTITUDE")]
    assert ms == list(range(0, 2001, 10))
    # once answered, no step waits out its timeout (a loaded machine may still be slower
    # than real time, so the bound is the timeouts the answered steps did not wait)
    assert wall < 0.5 * len(of(rest, "ATTITUDE")) * timeout_s
    stats = v.records("/stats")[0]
    assert n_silent - 1 <= stats["lockstep_timeouts"] <= n_silent + 1
    assert stats["steps"] == 201 and stats["commands_accepted"] >= 201 - stats["lockstep_timeouts"]


def _pattern(k, m):
    """Deterministic, slightly varying commands near hover."""
    d = 0.01 * math.sin(0.1 * k)
    return [{"controls": [HOVER_16 + d, HOVER_16 - d, HOVER_16 + 0.5 * d, HOVER_16 - 0.5 * d]}]


def _attitudes(msgs):
    return [tuple(getattr(a, f) for f in ("time_boot_ms", "roll", "pitch", "yaw",
                                          "rollspeed", "pitchspeed", "yawspeed"))
            for a in of(msgs, "ATTITUDE")]


def test_lockstep_same_seed_same_commands_same_stream(sitl):
    # The nominal plant (the same vehicle for every seed), then seed 6's own mismatched one.
    streams, truths = [], []
    for seed, plant_args in ((5, ["--nominal-plant"]), (5, ["--nominal-plant"]),
                             (6, ["--nominal-plant"]), (6, [])):
        v = sitl("--lockstep", "--lockstep-timeout", "3", "--duration", "0.8",
                 "--seed", str(seed), *plant_args, gcs=False)
        peer = Peer(f"udpout:127.0.0.1:{v.port}")
        try:
            msgs = fly(peer, _pattern)
            assert v.wait() == 0
        finally:
            peer.close()
        streams.append(_attitudes(msgs))
        truths.append([r["x_paper"] for r in v.records("/truth")])
        assert v.records("/stats")[0]["lockstep_timeouts"] == 0
    assert len(streams[0]) == 81
    assert streams[0] == streams[1] and truths[0] == truths[1]
    assert streams[0] != streams[2]              # another seed, other noise
    assert truths[0] == truths[2]                # but the same truth: noise is not fed back
    assert truths[3] != truths[2]                # seed 6's vehicle is not the model


@pytest.mark.parametrize("axis", ["pitch", "roll"])
def test_motor_signs_across_the_wire(sitl, axis):
    """Paper (2): u_theta = L (u1 - u2), u_phi = L (u3 - u4). More on motor 2 (front) than
    motor 1: theta_p < 0, so FRD pitch = -theta_p > 0 (nose up), and the vehicle
    accelerates backwards (south, v_N < 0). More on motor 3 (left) than motor 4:
    phi_p > 0 = FRD roll (right side down), accelerating east (v_E > 0)."""
    d = 0.02
    c = [HOVER_16] * 4
    if axis == "pitch":
        c[1], c[0] = HOVER_16 + d, HOVER_16 - d
    else:
        c[2], c[3] = HOVER_16 + d, HOVER_16 - d
    # The nominal plant: on a mismatched one the nominal hover trim is not level.
    v = sitl("--lockstep", "--lockstep-timeout", "3", "--duration", "0.5", "--nominal-plant",
             gcs=False)
    peer = Peer(f"udpout:127.0.0.1:{v.port}")
    try:
        msgs = fly(peer, lambda k, m: [{"controls": c}])
        assert v.wait() == 0
    finally:
        peer.close()
    att = of(msgs, "ATTITUDE")[-10:]
    lpos = of(msgs, "LOCAL_POSITION_NED")[-10:]
    roll, pitch = np.mean([a.roll for a in att]), np.mean([a.pitch for a in att])
    v_n, v_e = np.mean([p.vx for p in lpos]), np.mean([p.vy for p in lpos])
    if axis == "pitch":
        assert pitch > 0.05 and abs(roll) < 0.02 and v_n < -0.03 and abs(v_e) < 0.02
    else:
        assert roll > 0.05 and abs(pitch) < 0.02 and v_e > 0.03 and abs(v_n) < 0.02


PAYLOAD_SCENARIO = """
[scenario]
number = 2
title = "short payload test"
duration_s = 0.5
t_fault_s = 0.2
metrics_from = "fault"
gains = "scenario2.json"
physics_hz = 1000
control_hz = 100
start_on_ground = false
initial_pos_m = [0.0, 0.0, 1.0]
initial_mass_kg = 1.6
announced_mass_kg = 1.6

[noise]
std = [0.01, 0.01, 0.01, 0.01, 0.01, 0.01, 0.01, 0.01, 0.01, 0.01, 0.01, 0.01]
measured = ["x", "vx", "y", "vy", "z", "vz", "phi", "p", "theta", "q", "psi", "r"]

[battery]
v_start_v = 12.5
v_end_v = 12.5
drain_start_s = 0.0
drain_end_s = 0.0

[[payload]]
t_s = 0.2
mass_kg = 1.5
announced = true

[[waypoint]]
t_s = 0.0
pos_m = [0.0, 0.0, 1.0]
yaw_rad = 0.0

[plant]
nominal = true          # the scenario's own masses fly (no mass mismatch)
"""


def test_payload_announcement_on_the_wire(sitl, tmp_path):
    f = tmp_path / "payload.toml"
    f.write_text(PAYLOAD_SCENARIO)
    v = sitl("--lockstep", "--lockstep-timeout", "3", "--scenario", str(f), gcs=False)
    peer = Peer(f"udpout:127.0.0.1:{v.port}")
    try:
        msgs = fly(peer, hover)
        assert v.wait() == 0
    finally:
        peer.close()
    step_of, step = [], None
    for m in msgs:
        if m.get_type() == "LOCAL_POSITION_NED":
            step = m.time_boot_ms
        if m.get_type() == "NAMED_VALUE_FLOAT":
            step_of.append(step)
            assert m.name == "payload_kg" and m.value == pytest.approx(1.5 - 1.4, abs=1e-6)
            assert m.time_boot_ms == 200 and (m.get_srcSystem(), m.get_srcComponent()) == (1, 1)
    assert step_of == [200, 210, 220, 230, 240]      # the event step and the next 4
    truth = v.records("/truth")
    assert [r["mass_kg"] for r in truth if r["t_s"] in (0.19, 0.2)] == [1.6, 1.5]
    assert any(e["kind"] == "payload" and e["t_s"] == 0.2 for e in v.records("/events"))


def test_invalid_commands_are_rejected_and_the_last_valid_one_held(sitl):
    bad = {10: {"controls": [HOVER_16, math.nan, HOVER_16, HOVER_16]},
           11: {"controls": [HOVER_16, 1.5, HOVER_16, HOVER_16]},
           12: {"controls": [HOVER_16] * 4, "tc": COMPANION_COMP},
           13: {"controls": [HOVER_16] * 4, "ts": 2},
           14: {"controls": [HOVER_16 * 0.5] * 4, "src": (1, 1)},       # another id
           15: {"controls": [HOVER_16 * 0.5] * 4, "src": (2, COMPANION_COMP)}}
    last_valid = [HOVER_16 * 0.99] * 4

    v = sitl("--lockstep", "--lockstep-timeout", "0.1", "--duration", "0.4", "--nominal-plant",
             gcs=False)
    peer = Peer(f"udpout:127.0.0.1:{v.port}")

    def respond(k, m):
        if k == 5:
            peer.conn.mav.param_request_list_send(1, 1)    # an unrelated message type
        return [bad[k]] if k in bad else [{"controls": last_valid}]
    try:
        msgs = fly(peer, respond)
        assert v.wait() == 0
    finally:
        peer.close()
    stats = v.records("/stats")[0]
    assert stats["commands_rejected"] == {"malformed": 0, "wrong_target": 2, "wrong_group": 0,
                                          "non_finite": 1, "out_of_range": 1,
                                          "wrong_source": 2}
    assert stats["lockstep_timeouts"] == 6 and stats["commands_accepted"] == 41 - 6
    assert stats["failsafe_entries"] == 0 and stats["ignored"] == {"PARAM_REQUEST_LIST": 1}
    truth = v.records("/truth")
    for r in truth[10:16]:                     # the last valid command was held
        np.testing.assert_allclose(r["pwm"], np.array(last_valid) * PWM_MAX, rtol=1e-6)
    assert not any(r["failsafe"] for r in truth)
    assert max(abs(r["x_paper"][6]) + abs(r["x_paper"][8]) for r in truth) < 1e-6
    events = [e["text"] for e in v.records("/events") if e["kind"] == "commands"]
    assert ("rejected 6 commands: wrong_target 2, non_finite 1, out_of_range 1, "
            "wrong_source 2") in events
    # The periodic status: each rejection told once in some line (and its /events
    # record), and the last line's totals list every group by kind.
    told = [int(re.search(r"rejected (\d+) since", e).group(1)) for e in events
            if "since the last report" in e]
    assert sum(told) == 6
    lines = [ln for ln in (v.log.parent / f"sitl_{v.port}.out").read_text().splitlines()
             if "since the last report" in ln]
    assert len(lines) == len(told) and all(ln.startswith("lpvftc sitl: rejected") for ln in lines)
    assert ("commands: rejected 6 (wrong_target 2, non_finite 1, out_of_range 1, "
            "wrong_source 2)" in lines[-1])
    assert "bad data: rejected 0 (none)" in lines[-1]
    assert stats["rejections"]["commands"] == stats["commands_rejected"]
    assert len(of(msgs, "ATTITUDE")) == 41


def test_failsafe_on_loss_and_regain_in_lockstep(sitl):
    """Answer until t = 0.29 s, stay silent (heartbeats only) for 31 steps, then answer
    again: the failsafe fires after 0.2 s of sim time without a command and ends at the
    first valid command."""
    def respond(k, m):
        return None if 30 <= k < 61 else [{"controls": [HOVER_16] * 4}]
    v = sitl("--lockstep", "--lockstep-timeout", "0.03", "--offboard-timeout", "0.2",
             "--duration", "0.8", "--nominal-plant", gcs=False)
    peer = Peer(f"udpout:127.0.0.1:{v.port}")
    try:
        msgs = fly(peer, respond)
        assert v.wait() == 0
    finally:
        peer.close()
    texts = [(m.severity, m.text) for m in of(msgs, "STATUSTEXT")]
    assert (mavutil.mavlink.MAV_SEVERITY_WARNING, vehicle.STATUS_LOST) in texts
    assert vehicle.STATUS_REGAINED in [t for _, t in texts]
    assert texts.index((mavutil.mavlink.MAV_SEVERITY_WARNING, vehicle.STATUS_LOST)) < \
        [t for _, t in texts].index(vehicle.STATUS_REGAINED)
    assert [t for _, t in texts].count(vehicle.STATUS_COMPLETE) == 3
    truth = v.records("/truth")
    on = [round(r["t_s"] * 100) for r in truth if r["failsafe"]]
    assert on == list(range(49, 61))           # 0.29 s + 0.2 s -> step 49 .. until step 61
    for r in truth[49:61]:                     # level, descending on the fallback
        assert abs(r["x_paper"][6]) < 0.01 and abs(r["x_paper"][8]) < 0.01
    assert truth[60]["x_paper"][5] < -0.02
    ev = [e["text"] for e in v.records("/events") if e["kind"] == "failsafe"]
    assert ev == [vehicle.STATUS_LOST, vehicle.STATUS_REGAINED]
    stats = v.records("/stats")[0]
    assert stats["failsafe_entries"] == 1 and stats["lockstep_timeouts"] == 31


def test_failsafe_lands_and_disarms_in_real_time(sitl):
    """Real time: hover commands for the first 0.5 s of sim time the test sees, then
    heartbeats only: the vehicle announces the failsafe, descends about 1 m at 0.3 m/s
    and disarms on the ground. The offboard timeout (1 s, sim and wall) is what the
    test's own answers may lag on a loaded machine without a false failsafe."""
    v = sitl("--speed", "1", "--offboard-timeout", "1.0", "--duration", "8")
    peer = Peer(f"udpout:127.0.0.1:{v.port}")
    first = []

    def respond(k, m):
        first.append(k)
        return hover(k, m) if k < first[0] + 50 else None
    try:
        msgs = fly(peer, respond)
        assert v.wait() == 0
    finally:
        peer.close()
    texts = [m.text for m in of(msgs, "STATUSTEXT")]
    assert texts[:2] == [vehicle.STATUS_LOST, vehicle.STATUS_DISARMED]
    hbs = of(msgs, "HEARTBEAT")
    armed = mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert hbs[0].base_mode & armed and not hbs[-1].base_mode & armed
    assert hbs[-1].system_status == mavutil.mavlink.MAV_STATE_STANDBY
    truth = v.records("/truth")
    assert truth[-1]["x_paper"][4] == 0.0 and truth[-1]["pwm"] == [0.0] * 4
    assert not truth[-1]["armed"]
    stats = v.records("/stats")[0]
    assert stats["failsafe_entries"] == 1 and stats["impacts"] == 0
    assert stats["completed"]


def test_sigterm_stops_cleanly_and_closes_the_log(sitl):
    v = sitl("--speed", "1", "--duration", "60", gcs=False)
    peer = Peer(f"udpout:127.0.0.1:{v.port}")
    try:
        got = fly(peer, hover, until=lambda ms: len(of(ms, "ATTITUDE")) >= 20)
        assert len(of(got, "ATTITUDE")) >= 20
        v.proc.send_signal(signal.SIGTERM)
        assert v.wait(timeout=5) == 0
    finally:
        peer.close()
    stats = v.records("/stats")
    assert len(stats) == 1 and not stats[0]["completed"] and stats[0]["steps"] >= 20


def test_lockstep_without_companion_exits_2(sitl):
    v = sitl("--lockstep", "--wait-companion", "0.3", gcs=False)
    assert v.wait() == 2
    text = (v.log.parent / f"sitl_{v.port}.out").read_text()
    lines = [ln for ln in text.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("lpvftc sitl: no HEARTBEAT")


# --------------------------------------------------------------------------- applied command


def test_applied_report_is_the_command_or_its_time_weighted_mean():
    a, b = np.array([0.01, 0.02, 0.03, 0.04]), np.array([0.05, 0.0, 0.01, 0.02])
    pwm, controls, source = vehicle.applied_report([(10, a, "companion")], b, "hold", PWM_MAX)
    assert pwm.tolist() == a.tolist() and source == "companion"     # exactly, one segment
    assert controls[:4] == (a / PWM_MAX).tolist() and controls[4:] == [0.0] * 4
    pwm, _, _ = vehicle.applied_report([(3, a, "hold"), (7, a.copy(), "companion")], b,
                                       "hold", PWM_MAX)
    assert pwm.tolist() == a.tolist()                                # same command: exact
    pwm, controls, source = vehicle.applied_report([(3, a, "hold"), (7, b, "companion")], a,
                                                   "hold", PWM_MAX)
    np.testing.assert_allclose(pwm, 0.3 * a + 0.7 * b, rtol=1e-15)   # substep-weighted
    assert source == "companion" and all(0.0 <= c <= 1.0 for c in controls)
    # Nothing integrated yet (step 0): the held command and its source.
    pwm, _, source = vehicle.applied_report([], b, "failsafe", PWM_MAX)
    assert pwm.tolist() == b.tolist() and source == "failsafe"


@pytest.mark.parametrize("text", ["1.5", "a:1", "1:0", "-1:1", "1:nan", "1:4000"])
def test_bad_link_blackout_is_one_line(text):
    with pytest.raises(vehicle.ConfigError, match="--link-blackout"):
        vehicle.parse_blackout(text)
    assert vehicle.parse_blackout("13:1.5") == (13.0, 14.5)
    assert vehicle.in_blackout(13.0, [(13.0, 14.5)]) and vehicle.in_blackout(14.49, [(13.0, 14.5)])
    assert not vehicle.in_blackout(14.5, [(13.0, 14.5)])
    assert not vehicle.in_blackout(12.99, [(13.0, 14.5)])


def _reports_by_step(msgs):
    """{k: controls} of ACTUATOR_CONTROL_TARGET, each checked to precede its ATTITUDE."""
    out, pending = {}, {}
    for m in msgs:
        if m.get_type() == "ACTUATOR_CONTROL_TARGET":
            assert m.group_mlx == 0 and list(m.controls[4:]) == [0.0] * 4
            assert (m.get_srcSystem(), m.get_srcComponent()) == (1, 1)
            pending[m.time_usec] = list(m.controls[:4])
        elif m.get_type() == "ATTITUDE":
            k = int(round(m.time_boot_ms / 10))
            out[k] = pending.pop(m.time_boot_ms * 1000)      # sent before this ATTITUDE
    return out


def test_vehicle_reports_the_command_it_applied_held_and_failsafe(sitl):
    """Answer steps 0..19, stay silent for 25 steps (the command is held for 0.1 s, then
    the vehicle stabilises itself, then the failsafe flies from t = 0.19 + 0.2 s),
    answer again: the report of each period is the command that drove the motors over
    it, whoever made it."""
    silent = range(20, 45)
    sent = {}

    def respond(k, m):
        if k in silent:
            return None
        sent[k] = _pattern(k, m)[0]["controls"]
        return [{"controls": sent[k]}]
    v = sitl("--lockstep", "--lockstep-timeout", "0.03", "--offboard-timeout", "0.2",
             "--duration", "0.7", gcs=False)
    peer = Peer(f"udpout:127.0.0.1:{v.port}")
    try:
        msgs = fly(peer, respond)
        assert v.wait() == 0
    finally:
        peer.close()
    rep = _reports_by_step(msgs)
    assert sorted(rep) == list(range(71))
    truth, applied = v.records("/truth"), v.records("/applied")
    assert [a["t_s"] for a in applied] == [r["t_s"] for r in truth]
    f32 = np.float32
    for k in range(1, 71):
        # /truth of step k-1 logs the command of the period (t_{k-1}, t_k].
        np.testing.assert_array_equal(f32(rep[k]), f32(np.array(truth[k - 1]["pwm"]) / PWM_MAX))
        np.testing.assert_array_equal(f32(applied[k]["controls"]), f32(rep[k]))
        np.testing.assert_allclose(applied[k]["u_pwm"], np.array(applied[k]["controls"]) * PWM_MAX,
                                   rtol=1e-12)
        if k - 1 in sent:            # the companion's command, as it went on the wire
            assert applied[k]["source"] == "companion"
            np.testing.assert_array_equal(f32(rep[k]), f32(sent[k - 1]))
        elif truth[k - 1]["failsafe"]:
            assert applied[k]["source"] == "failsafe"
        elif applied[k]["source"] == "hold":    # lost: the previous one held
            assert rep[k] == rep[k - 1] and truth[k - 1]["t_s"] - 0.19 < 0.1 + 1e-9
        else:                        # lost for the hold timeout: stabilising
            assert applied[k]["source"] == "stabilise"
            assert truth[k - 1]["t_s"] - 0.19 >= 0.1 - 1e-9
    sources = [a["source"] for a in applied]
    assert sources[0] == "hold" and "failsafe" in sources and sources.count("hold") >= 2
    # Held, then stabilising, then the failsafe, in that order over the silence.
    quiet = [sources[k] for k in range(21, 46)]
    assert quiet == sorted(quiet, key=["hold", "stabilise", "failsafe"].index)
    assert {"hold", "stabilise", "failsafe"} <= set(quiet)
    # The stabilising and failsafe commands are the vehicle's own, not the held one.
    own = [k for k in range(1, 71) if applied[k]["source"] in ("stabilise", "failsafe")]
    assert any(rep[k] != rep[19 + 1] for k in own)


def test_link_blackout_silences_the_companion_link_only(sitl):
    v = sitl("--lockstep", "--lockstep-timeout", "1", "--offboard-timeout", "0.1",
             "--duration", "0.6", "--link-blackout", "0.2:0.2")
    peer = Peer(f"udpout:127.0.0.1:{v.port}")
    gcs = Peer(f"udpin:127.0.0.1:{v.gcs_port}")
    try:
        msgs = fly(peer, hover, hb_every_s=0.01)
        assert v.wait() == 0
        gcs_msgs = []
        while (g := gcs.recv(0.05)) is not None and len(gcs_msgs) < 10000:
            gcs_msgs.append(g)
    finally:
        peer.close()
        gcs.close()
    ms = [a.time_boot_ms for a in of(msgs, "ATTITUDE")]
    assert ms == [t for t in range(0, 601, 10) if not 200 <= t < 400]
    assert [a.time_boot_ms for a in of(gcs_msgs, "ATTITUDE")] == list(range(0, 601, 10))
    stats = v.records("/stats")[0]
    assert stats["blackout_steps"] == 20 and stats["blackout_dropped"] >= 1   # heartbeats
    assert stats["lockstep_timeouts"] == 0 and stats["commands_accepted"] == 41
    # 0.1 s after the last command (step 19) the failsafe flies; the first command
    # after the blackout (step 40) ends it.
    truth = v.records("/truth")
    assert [round(r["t_s"] * 100) for r in truth if r["failsafe"]] == list(range(29, 40))
    ev = [e["text"] for e in v.records("/events") if e["kind"] == "failsafe"]
    assert ev == [vehicle.STATUS_LOST, vehicle.STATUS_REGAINED]


FAILING_SCENARIO = PAYLOAD_SCENARIO.replace('title = "short payload test"',
                                            'title = "motor 1 lost at 0.1 s"').replace(
    "duration_s = 0.5", "duration_s = 0.6").replace("t_fault_s = 0.2", "t_fault_s = 0.1").replace(
    """[[payload]]
t_s = 0.2
mass_kg = 1.5
announced = true""", """[[fault]]
t_s = 0.1
eff = [0.0, 1.0, 1.0, 1.0]""")


def test_the_vehicle_judges_a_failure_once_and_udp_metrics_report_it(sitl, tmp_path):
    # Motor 1 (rear, clockwise) lost under the open-loop hover trim: the yaw torque of
    # the other three, Cm m g / 4 = 3.9 N m on Iz = 0.04 kg m^2, spins the vehicle past
    # 20 rad/s within some 0.25 s. Its judge (sitl.sim.flight) logs one failure;
    # udp_run's metrics take it and cut the log there, as in process.
    from companion.core.config import load_controller
    from companion.logs.mcaplog import McapLog
    from sitl.sim import runner, udp_run
    f = tmp_path / "failing.toml"
    f.write_text(FAILING_SCENARIO)
    v = sitl("--lockstep", "--lockstep-timeout", "3", "--scenario", str(f), gcs=False)
    peer = Peer(f"udpout:127.0.0.1:{v.port}")
    try:
        fly(peer, lambda k, m: [{"controls": [HOVER_16] * 4}])
        assert v.wait() == 0
    finally:
        peer.close()
    failures = [e for e in v.records("/events") if e["kind"] == "failure"]
    assert [e["text"] for e in failures] == ["spin"]
    t_fail = failures[0]["t_s"]
    truth = v.records("/truth")
    assert truth[-1]["t_s"] > t_fail                  # the vehicle flies on: judged once
    rows = [r for r in truth if r["t_s"] < t_fail - 1e-9]
    # The period that failed ends at t_fail: the yaw rate crossed 20 rad/s within it.
    r_end = next(r for r in truth if r["t_s"] >= t_fail - 1e-9)["x_paper"][11]
    assert abs(rows[-1]["x_paper"][11]) <= 20.0 < abs(r_end)
    comp = tmp_path / "companion.mcap"
    McapLog(comp).close()                             # a companion that logged nothing
    sc = load_scenario(f)
    log = udp_run.log_from_mcap(sc, "baseline", v.log, comp, PWM_MAX,
                                load_controller().detection)
    m = runner.metrics(sc, log)
    assert m["failed"] and m["crashed"] and m["failure"] == {"name": "spin", "t_s": t_fail}
    assert log.t_s[-1] == pytest.approx(t_fail - 0.01) and len(log.t_s) == len(rows)


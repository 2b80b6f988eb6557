"""Issue 14: after a stall the companion answers only the newest sample.

The real chain at speed 1 (lpvftc sitl and lpvftc companion, two processes, loopback
UDP through the relay of test_chain); the companion is stopped (SIGSTOP) for 2 s while
the vehicle keeps sending, then continued. Timed by what it waits for.
"""
import signal
import subprocess
import time

from companion.logs.mcaplog import read_messages
from sitl.sim.udp_run import free_udp_port
from test_chain import PY, _companion, _Relay, _teardown

STALL_S = 2.0
PERIOD_US = 10_000


def test_a_stalled_companion_answers_the_newest_sample_not_the_backlog(tmp_path):
    port = free_udp_port()
    comp_log = tmp_path / "comp.mcap"
    relay = _Relay(port)
    errs = [open(tmp_path / n, "w") for n in ("sitl.err", "comp.err")]
    comp = _companion(relay.port, comp_log, "--wait", "600", "--stale-timeout", "10",
                      stderr=errs[1])
    sitl = None
    try:
        up = relay.wait(lambda: relay.from_companion > 0)
        sitl = subprocess.Popen([PY, "-m", "companion.cli", "sitl", "--scenario", "2",
                                 "--listen", f"udpin:127.0.0.1:{port}", "--gcs", "none",
                                 "--speed", "1.0", "--duration", "600"],
                                stdout=subprocess.DEVNULL, stderr=errs[0])
        flying = up and relay.wait(lambda: len(relay.commands) >= 200)
        comp.send_signal(signal.SIGSTOP)
        time.sleep(STALL_S)
        with relay.lock:
            v_resume_us = relay.vehicle_ms * 1000      # the vehicle's clock as the stall ends
            n_before = len(relay.commands)
        comp.send_signal(signal.SIGCONT)
        resumed = flying and relay.wait(lambda: len(relay.commands) >= n_before + 100)
        comp.send_signal(signal.SIGINT)
        comp.wait(timeout=60)
    finally:
        report = _teardown((sitl, comp), relay, errs, tmp_path)
    assert up and flying and resumed, report
    after = [usec for _, usec in relay.commands[n_before:]]
    # answers to samples taken more than two periods before the stall ended: the backlog
    old = [u for u in after if u < v_resume_us - 2 * PERIOD_US]
    assert len(old) <= 1, (len(old), v_resume_us, after[:5])
    stats = [m for t, _, m in read_messages(comp_log) if t == "/stats"]
    # the backlog the socket kept (the kernel drops the rest) was taken in, not answered
    assert stats and stats[-1]["dropped_old_samples"] >= 20, stats


HOVER = [0.45, 0.45, 0.45, 0.45, 0.0, 0.0, 0.0, 0.0]


def _scripted_companion(tmp_path, answers, n: int) -> tuple[int, dict]:
    """Real time (speed 1, --command-max-age 0.1): a scripted companion that sends, for
    each ATTITUDE (after 0.4 s), the hover command stamped with each time_usec of
    answers(usec, previous usec or None), until it has answered n samples; returns
    (samples answered, the vehicle's last /stats)."""
    import os
    from pymavlink import mavutil
    os.environ.setdefault("MAVLINK20", "1")
    port = free_udp_port()
    log = tmp_path / "sitl.mcap"
    sitl = subprocess.Popen([PY, "-m", "companion.cli", "sitl", "--scenario", "2", "--listen",
                             f"udpin:127.0.0.1:{port}", "--gcs", "none", "--speed", "1.0",
                             "--duration", "600", "--command-max-age", "0.1", "--log", str(log)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    comp = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1,
                                      source_component=191, dialect="common")
    done, prev = 0, None
    try:
        deadline = time.monotonic() + 120
        while done < n and time.monotonic() < deadline:
            comp.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                                    mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 4)
            m = comp.recv_match(type="ATTITUDE", blocking=True, timeout=0.5)
            if m is None or m.time_boot_ms < 400:
                continue
            usec = int(m.time_boot_ms) * 1000
            stamps = answers(usec, prev)
            for stamp in stamps:
                comp.mav.set_actuator_control_target_send(stamp, 0, 1, 1, HOVER)
            done += len(stamps) > 1
            prev = usec
        sitl.send_signal(signal.SIGTERM)
        sitl.wait(timeout=60)
    finally:
        if sitl.poll() is None:
            sitl.kill()
            sitl.wait(timeout=30)
        comp.close()
    assert done == n, sitl.stderr.read()
    return done, [m for t, _, m in read_messages(log) if t == "/stats"][-1]


def test_the_vehicle_refuses_a_command_for_a_sample_older_than_its_max_age(tmp_path):
    """A scripted companion answers each ATTITUDE twice, once for the sample itself and
    once for a sample 0.3 s older; the vehicle (--command-max-age 0.1) accepts the first
    and counts the second stale."""
    fresh, stats = _scripted_companion(tmp_path, lambda usec, _: (usec, usec - 300_000), 100)
    old = fresh
    # no old answer taken, (nearly) every fresh one: the last pair may be in flight at
    # the stop, and a fresh answer delayed past the age by load would be refused too
    assert fresh - 5 <= stats["commands_accepted"] <= fresh, stats
    assert stats["commands_stale"] >= old - 2, stats


def test_the_vehicle_refuses_a_command_overtaken_by_a_later_one(tmp_path):
    """A scripted companion answers each ATTITUDE, then sends again its answer to the
    sample before (10 ms older, within --command-max-age): arriving after the newer
    answer, that one is counted reordered and not obeyed."""
    sent, stats = _scripted_companion(
        tmp_path, lambda usec, prev: (usec,) if prev is None else (usec, prev), 100)
    assert stats["commands_reordered"] >= sent - 2, stats
    assert stats["commands_accepted"] <= sent + 3, stats

"""The vehicle's clock against the companion's (companion/core/clock.py), and the real
chain at a speed the companion was not told."""
import signal
import subprocess

import pytest

from companion.core.clock import WINDOW, ClockWatch, watch
from companion.logs.mcaplog import read_messages
from sitl.sim.udp_run import free_udp_port
from test_chain import PY, _companion, _Relay, _teardown

DT = 0.01


def _feed(state, sample_dt, arrival_dt, n, rate=1.0, tol=0.1):
    dts, changes = [], []
    for _ in range(n):
        state, dt, change = watch(state, sample_dt, arrival_dt, rate, tol)
        dts.append(dt)
        if change:
            changes.append(change)
    return state, dts, changes


def test_agreeing_clocks_with_jitter_pass_unchanged():
    import random
    rng = random.Random(4)
    s, changes, last = ClockWatch(), [], 0.0
    for k in range(1, 5 * WINDOW):
        # up to 20 ms late each, in order (a sample overtaken is dropped as old)
        arrives = max(last, k * DT + rng.uniform(0.0, 0.020))
        s, dt, change = watch(s, DT, arrives - last, 1.0, 0.1)
        last = arrives
        assert dt == DT
        changes += [change] if change else []
    assert changes == [] and not s.disagree and s.episodes == 0


def test_stamps_far_apart_arriving_at_100_hz_are_rescaled_and_said():
    # samples stamped 0.9 s apart arriving every 10 ms: detected once the window is
    # full, the interval rescaled to the arrival clock, said once
    s, dts, changes = _feed(ClockWatch(), 0.9, DT, 2 * WINDOW)
    assert dts[:WINDOW - 1] == [0.9] * (WINDOW - 1)
    assert all(d == pytest.approx(DT) for d in dts[WINDOW:])
    assert len(changes) == 1 and "90x" in changes[0] and s.episodes == 1


@pytest.mark.parametrize("rate", [0.8, 1.25])
def test_a_clock_running_slow_or_fast_is_detected_and_ends_with_hysteresis(rate):
    s, dts, changes = _feed(ClockWatch(), DT * rate, DT, 2 * WINDOW)
    assert s.disagree and len(changes) == 1
    assert dts[-1] == pytest.approx(DT)                 # integrated over the arrival clock
    # back to agreeing: the disagreement ends once the window is inside half the tolerance
    s, dts, changes = _feed(s, DT, DT, 2 * WINDOW)
    assert not s.disagree and len(changes) == 1 and "agrees again" in changes[0]
    assert dts[-1] == DT


def test_the_expected_rate_of_a_sped_up_simulator_is_no_disagreement():
    s, dts, changes = _feed(ClockWatch(), 2 * DT, DT, 3 * WINDOW, rate=2.0)
    assert changes == [] and dts[-1] == 2 * DT


def test_no_rate_no_check():
    s, dts, changes = _feed(ClockWatch(), 0.9, DT, 2 * WINDOW, rate=None)
    assert dts == [0.9] * (2 * WINDOW) and changes == [] and s.samples == ()


def test_a_vehicle_at_another_speed_is_said_by_the_companion(tmp_path):
    """The real chain at speed 0.7 (the vehicle's clock runs at 0.7 of the wall clock)
    with a companion told --clock-rate 1: it says the disagreement in /events and counts
    it in /stats; told --clock-rate 0.7, it says nothing."""
    results = {}
    for told in ("1.0", "0.7"):
        port = free_udp_port()
        log = tmp_path / f"comp_{told}.mcap"
        relay = _Relay(port)
        run = tmp_path / told
        run.mkdir()
        errs = [open(run / n, "w") for n in ("sitl.err", "comp.err")]
        comp = _companion(relay.port, log, "--wait", "600", "--clock-rate", told,
                          "--clock-tolerance", "0.1", stderr=errs[1])
        sitl = None
        try:
            up = relay.wait(lambda: relay.from_companion > 0)
            sitl = subprocess.Popen([PY, "-m", "companion.cli", "sitl", "--scenario", "2",
                                     "--listen", f"udpin:127.0.0.1:{port}", "--gcs", "none",
                                     "--speed", "0.7", "--duration", "600"],
                                    stdout=subprocess.DEVNULL, stderr=errs[0])
            flying = up and relay.wait(lambda: len(relay.commands) >= 3 * WINDOW)
            comp.send_signal(signal.SIGINT)
            comp.wait(timeout=60)
        finally:
            report = _teardown((sitl, comp), relay, errs, run)
        assert up and flying, report
        recs = list(read_messages(log))
        said = [m["text"] for t, _, m in recs if t == "/events" and "clock" in m["text"]]
        stats = [m for t, _, m in recs if t == "/stats"][-1]
        results[told] = (said, stats["clock_disagreements"])
    said, n = results["1.0"]
    assert n == 1 and len(said) == 1, said
    assert abs(float(said[0].split(" runs at ")[1].split("x")[0]) - 0.7) < 0.05, said
    assert results["0.7"] == ([], 0)

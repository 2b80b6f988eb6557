"""A log that cannot be written (full disk, unwritable path) is reported once and never
stops the control loop: McapLog alone, and the companion process flying the SITL
vehicle over loopback UDP with its log on /dev/full (writes fail with ENOSPC) or under a
path that cannot be a folder."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from companion.logs.mcaplog import McapLog, read_messages
from conftest import ROOT
from sitl.sim.udp_run import free_udp_port

DEV_FULL = Path("/dev/full")
needs_dev_full = pytest.mark.skipif(not DEV_FULL.exists(), reason="no /dev/full here")


@needs_dev_full
def test_full_disk_disables_the_log_with_one_message_and_never_raises(capsys):
    log = McapLog(DEV_FULL, flush_s=0.0)
    for k in range(2000):           # past any write buffer: the OS write must happen
        log.log("/estimate", k * 0.01, {"t_s": k * 0.01, "l_hat": [1.0, 0.9, 1.0, 1.0]})
    log.close()
    assert not log.ok
    assert "No space left" in log.error and str(DEV_FULL) in log.error
    err = capsys.readouterr().err
    assert err.count("log disabled") == 1, err


def test_unwritable_path_disables_the_log_and_a_good_log_still_reads(tmp_path, capsys):
    blocker = tmp_path / "not_a_folder"
    blocker.write_text("x")
    bad = McapLog(blocker / "run.mcap")
    assert not bad.ok and str(blocker) in bad.error
    bad.log("/x", 0.0, {"a": 1})                  # a no-op, no exception
    bad.close()
    assert capsys.readouterr().err.count("log disabled") == 1
    # The same calls on a writable path keep every message (the failing one lost none).
    good = McapLog(tmp_path / "ok.mcap")
    for k in range(50):
        good.log("/x", k * 0.01, {"k": k})
    good.close()
    assert [m["k"] for _, _, m in read_messages(tmp_path / "ok.mcap")] == list(range(50))


def _fly(tmp_path: Path, companion_log: Path, duration_s: float = 2.0):
    """The SITL in lockstep (its own log readable) against a companion logging to
    `companion_log`; returns (companion rc, companion stderr, vehicle /stats)."""
    port = free_udp_port()
    sitl_log = tmp_path / "sitl.mcap"
    py = sys.executable
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    sitl = subprocess.Popen(
        [py, "-m", "companion.cli", "sitl", "--scenario", "2", "--lockstep",
         "--listen", f"udpin:127.0.0.1:{port}", "--gcs", "none", "--duration",
         str(duration_s), "--log", str(sitl_log)],
        cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    comp = subprocess.Popen(
        [py, "-m", "companion.cli", "companion", "--connect", f"udpout:127.0.0.1:{port}",
         "--gains", str(ROOT / "gains" / "scenario2.json"),
         "--mission", str(ROOT / "sitl" / "scenarios" / "scenario2.toml"),
         "--payload-kg", "0.2", "--log", str(companion_log), "--exit-on-complete"],
        cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        sitl.wait(timeout=300)
        _, comp_err = comp.communicate(timeout=60)
    finally:
        for p in (sitl, comp):
            if p.poll() is None:
                p.kill()
                p.wait()
    stats = [m for topic, _, m in read_messages(sitl_log) if topic == "/stats"]
    assert sitl.returncode == 0 and stats, sitl.stderr.read() if sitl.stderr else ""
    return comp.returncode, comp_err, stats[-1]


def _assert_flew_every_step(stats: dict) -> None:
    # Every step but possibly the last was answered by the companion in time: the loop
    # never stopped for the log.
    assert stats["completed"]
    assert stats["commands_accepted"] >= stats["steps"] - 2, stats
    assert stats.get("lockstep_timeouts", 0) <= 2, stats
    assert stats.get("failsafe_entries", 0) == 0, stats


@needs_dev_full
def test_companion_flies_on_with_its_log_on_a_full_disk(tmp_path):
    rc, err, stats = _fly(tmp_path, DEV_FULL)
    assert rc == 0, err
    assert "log disabled" in err and "No space left" in err, err
    assert "Traceback" not in err
    _assert_flew_every_step(stats)


def test_companion_flies_on_with_an_unwritable_log_path(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    rc, err, stats = _fly(tmp_path, blocker / "companion.mcap")
    assert rc == 0, err
    assert "log disabled" in err and str(blocker) in err, err
    assert "Traceback" not in err
    _assert_flew_every_step(stats)


def _plain_jsonable(v):
    """The plain recursive form McapLog's converter must equal (its fast paths aside)."""
    import math
    import numpy as np
    if isinstance(v, np.ndarray):
        return [_plain_jsonable(x) for x in v.tolist()]
    if isinstance(v, (list, tuple)):
        return [_plain_jsonable(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _plain_jsonable(x) for k, x in v.items()}
    if isinstance(v, (np.floating, float)):
        return float(v) if math.isfinite(float(v)) else None
    if isinstance(v, np.bool_):
        return bool(v)
    if isinstance(v, np.integer):
        return int(v)
    return v


def test_record_conversion_matches_the_plain_form():
    import json
    import numpy as np
    from hypothesis import given, settings, strategies as st
    from companion.logs.mcaplog import _jsonable
    floats = st.floats(allow_nan=True, allow_infinity=True)
    leaf = st.one_of(floats, st.integers(-10**6, 10**6), st.booleans(), st.none(),
                     st.text(max_size=5),
                     st.lists(floats, max_size=6).map(np.array),
                     st.lists(st.integers(-5, 5), max_size=6).map(lambda x: np.array(x, dtype=int)),
                     floats.map(np.float64), st.booleans().map(np.bool_))
    tree = st.recursive(leaf, lambda c: st.one_of(st.lists(c, max_size=4),
                                                  st.tuples(c, c),
                                                  st.dictionaries(st.text(max_size=3), c,
                                                                  max_size=3)),
                        max_leaves=12)

    @settings(max_examples=300, deadline=None)
    @given(tree)
    def check(v):
        assert json.dumps(_jsonable(v)) == json.dumps(_plain_jsonable(v))
    check()


def test_plain_messages_are_written_as_log_writes_them(tmp_path):
    # Given messages of floats (NaN and infinities among them), ints, bools, None and
    # lists of them, when one log writes them with `log` and another with `log_plain`
    # (the replay's fast path), then both files hold the same payload bytes.
    from hypothesis import given, settings, strategies as st
    from companion.logs.mcaplog import MESSAGE, scan
    floats = st.floats(allow_nan=True, allow_infinity=True)
    leaf = st.one_of(floats, st.integers(-10**6, 10**6), st.booleans(), st.none())
    value = st.one_of(leaf, st.lists(leaf, max_size=5))
    keys = st.sampled_from(["t_s", "l_hat", "x_hat", "mass_kg", "detected", "eff_v"])
    msgs = st.lists(st.dictionaries(keys, value, min_size=1, max_size=6), min_size=1,
                    max_size=20)
    n = [0]

    def payloads(path):
        with path.open("rb") as fh:
            return [ev[3] for ev in scan(fh, lambda t, e: True) if ev[0] == MESSAGE]

    @settings(max_examples=150, deadline=None)
    @given(msgs)
    def check(batch):
        n[0] += 1
        a, b = McapLog(tmp_path / f"a{n[0]}.mcap"), McapLog(tmp_path / f"b{n[0]}.mcap")
        for k, m in enumerate(batch):
            a.log("/x", 0.01 * k, m)
            b.log_plain("/x", 0.01 * k, m)
        a.close()
        b.close()
        assert payloads(tmp_path / f"a{n[0]}.mcap") == payloads(tmp_path / f"b{n[0]}.mcap")
    check()

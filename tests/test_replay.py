"""`lpvftc replay`: own logs reproduce the live estimates; real logs replay cleanly."""
from __future__ import annotations

import json
import os
import struct
import subprocess
import sys

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from companion.mcaplog import read_messages  # noqa: E402
from conftest import SHARED_DATA  # noqa: E402

PY = sys.executable
TLOG = SHARED_DATA / "dronekit-flight.tlog"
ULOG = SHARED_DATA / "px4-sitl-takeoff.ulg"


def lpvftc(*args, timeout=600):
    return subprocess.run([PY, "-m", "companion.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture(scope="module")
def live_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("live")
    res = lpvftc("scenario", "1", "--transport", "udp", "--controller", "lpv", "--seed", "2",
                 "--out", str(d), "--no-plots")
    assert res.returncode == 0, res.stderr[-2000:]
    return d


def test_replaying_own_log_reproduces_live_estimates(live_run, tmp_path):
    log = live_run / "companion_lpv.mcap"
    res = lpvftc("replay", str(log), "--out", str(tmp_path / "r"), "--no-plot")
    assert res.returncode == 0, res.stderr
    live = [m for t, _, m in read_messages(log) if t == "/estimate"]
    rep = [m for t, _, m in read_messages(tmp_path / "r" / "estimates.mcap")
           if t == "/replay/estimate"]
    assert len(rep) == len(live) > 1000
    for a, b in zip(live, rep):
        assert a["t_s"] == b["vehicle_t_s"]
        assert a["l_hat"] == b["l_hat"]
        assert a["x_hat"] == b["x_hat"]
        assert a["eff_v"] == b["eff_v"]
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert summary["format"] == "mcap" and summary["samples"] == len(live)
    assert summary["detections"] and summary["detections"][0]["motors"] == [1, 2]


def test_real_ardupilot_tlog_replays(tmp_path, shared_data):
    res = lpvftc("replay", str(shared_data / TLOG.name), "--out", str(tmp_path / "r"))
    assert res.returncode == 0, res.stderr
    s = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert s["format"] == "tlog"
    assert s["messages_bad"] > 0 and s["restarts"] >= 1
    assert s["vehicle"] == [1, 1] and s["other_sources"]
    # Every sample is one accepted ATTITUDE of the vehicle.
    assert s["samples"] == s["messages_used"]["ATTITUDE"] - sum(s["rejected"].values())
    # A 3S pack sagging to ~8.4 V is far below the map's range: flagged, and clamped.
    assert s["time_out_of_range_s"] > 0 and s["effectiveness"]["min"] >= 0.4 - 1e-12
    assert (tmp_path / "r" / "replay.png").stat().st_size > 10_000
    rows = (tmp_path / "r" / "estimates.csv").read_text().splitlines()
    assert len(rows) == s["samples"] + 1
    t = np.array([float(r.split(",")[0]) for r in rows[1:]])
    assert np.all(np.diff(t) >= 0)


def test_px4_ulog_replays(tmp_path, shared_data):
    res = lpvftc("replay", str(shared_data / ULOG.name), "--out", str(tmp_path / "r"), "--no-plot")
    assert res.returncode == 0, res.stderr
    s = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert s["format"] == "ulog" and s["samples"] > 100
    assert s["effectiveness"]["final"] is not None


def _tlog(path, messages):
    """Write a tlog: [8-byte big-endian us timestamp][MAVLink 2 frame] per message."""
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    with path.open("wb") as fh:
        for t_us, msg in messages:
            fh.write(struct.pack(">Q", t_us) + msg.pack(mav))


def test_log_without_motor_outputs_skips_estimation_and_says_so(tmp_path):
    msgs = []
    for k in range(300):
        t_ms = 10 * k
        if k % 100 == 0:
            msgs.append((t_ms * 1000, mavlink2.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3)))
        if k % 10 == 0:
            msgs.append((t_ms * 1000, mavlink2.MAVLink_sys_status_message(
                0, 0, 0, 0, 12100, -1, -1, 0, 0, 0, 0, 0, 0)))
        msgs.append((t_ms * 1000, mavlink2.MAVLink_attitude_message(t_ms, 0.0, 0.0, 0.0,
                                                                     0.0, 0.0, 0.0)))
    f = tmp_path / "att_only.tlog"
    _tlog(f, msgs)
    res = lpvftc("replay", str(f), "--out", str(tmp_path / "r"), "--no-plot")
    assert res.returncode == 0, res.stderr
    s = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert s["samples"] == 300 and not s["has_motor_outputs"]
    assert s["samples_without_input"] == 300 and "skipped" in s["estimation"]
    assert s["effectiveness"]["final"] == pytest.approx(0.9, abs=0.01)   # 12.1 V on the map


@pytest.mark.parametrize("content", [b"", b"hello, this is not a log\n" * 20,
                                     bytes(range(256)) * 40])
def test_not_a_log_is_refused_with_one_line(tmp_path, content):
    f = tmp_path / "x.tlog"
    f.write_bytes(content)
    res = lpvftc("replay", str(f), "--out", str(tmp_path / "r"))
    assert res.returncode == 2 and "Traceback" not in res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and str(f) in lines[0]

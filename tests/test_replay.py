"""`lpvftc replay`: own logs reproduce the live estimates; real logs replay cleanly."""
from __future__ import annotations

import json
import math
import os
import struct
import subprocess
import sys

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from companion.logs.mcaplog import read_messages  # noqa: E402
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
    # Every sample is one accepted ATTITUDE of the vehicle: those the assembler refused
    # are counted by kind (a sample that starts a new time line is taken, and counted
    # in timeline_resets, not as refused).
    rej = s["rejected"]
    refused = sum(v for k, v in rej.items() if k.startswith("attitude"))
    assert s["samples"] == s["messages_used"]["ATTITUDE"] - refused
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


# --------------------------------------------------------------------------- estimate-only


def _dump(v) -> str:
    """Exact text of rows or a summary (float repr round-trips; NaN equals NaN)."""
    return json.dumps(v, sort_keys=True)


def _args(log, out):
    from companion.apps.replay import build_parser
    return build_parser().parse_args([str(log), "--out", str(out), "--no-plot"])


def _servo(t_us, pwm):
    return {"time_usec": t_us, "port": 0,
            **{f"servo{i}_raw": (None if pwm is None else pwm[i - 1]) for i in range(1, 17)}}


def _own_mcap_with_input_stretches(path):
    """A made-up own MCAP of a vehicle hovering with motor outputs that are unknown at
    the start, known, unknown again (JSON null = NaN), known: the estimate-only path
    must hand over to the whole step where the input is unknown."""
    from companion.logs.mcaplog import McapLog
    rng = np.random.default_rng(7)
    log = McapLog(path)
    log.log("/mavlink/HEARTBEAT", 0.0, {"type": 2, "autopilot": 12})
    for k in range(400):
        t = 0.01 * k
        tb = 10 * k
        if k % 10 == 0:
            log.log("/mavlink/SYS_STATUS", t, {"voltage_battery": 12300 - k})
        unknown = k < 20 or 150 <= k < 170 or k == 300
        pwm = None if unknown else [1450 + int(rng.integers(-30, 30)) for _ in range(16)]
        log.log("/mavlink/SERVO_OUTPUT_RAW", t, _servo(1000 * tb, pwm))
        log.log("/mavlink/LOCAL_POSITION_NED", t, {
            "time_boot_ms": tb, "x": 0.01 * rng.normal(), "y": 0.01 * rng.normal(),
            "z": -1.0 + 0.01 * rng.normal(), "vx": 0.0, "vy": 0.0, "vz": 0.02 * rng.normal()})
        log.log("/mavlink/ATTITUDE", t, {
            "time_boot_ms": tb, "roll": 0.01 * rng.normal(), "pitch": 0.01 * rng.normal(),
            "yaw": 0.3, "rollspeed": 0.05 * rng.normal(), "pitchspeed": 0.05 * rng.normal(),
            "yawspeed": 0.0})
    log.close()


@pytest.mark.parametrize("which", ["stretches", "no_outputs", "dronekit"])
def test_estimate_only_replay_is_the_whole_step_replay(tmp_path, which):
    # Given logs with the input known throughout, unknown at times, never known, and a
    # real flight (gaps, a restart, irregular intervals), when replay runs estimate-only
    # and with the whole control step at every sample, then every row and the summary
    # are identical (estimates equal as floats).
    from companion.apps.replay import replay
    if which == "stretches":
        log = tmp_path / "stretches.mcap"
        _own_mcap_with_input_stretches(log)
    elif which == "no_outputs":
        log = tmp_path / "att_only.tlog"
        msgs = []
        for k in range(200):
            if k % 100 == 0:
                msgs.append((10_000 * k, mavlink2.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3)))
            msgs.append((10_000 * k, mavlink2.MAVLink_attitude_message(
                10 * k, 0.01 * math.sin(k / 9), 0.0, 0.0, 0.0, 0.0, 0.0)))
        _tlog(log, msgs)
    else:
        if not TLOG.exists():
            pytest.skip("shared fixture missing")
        log = TLOG
    fast, rows_fast = replay(log, _args(log, tmp_path / "a"))
    full, rows_full = replay(log, _args(log, tmp_path / "b"), estimate_only=False)
    assert _dump(rows_fast) == _dump(rows_full) and len(rows_fast) > 100
    assert _dump(fast) == _dump(full)
    if which == "stretches":
        # the input was unknown at 41 samples, 40 of them after known ones
        assert fast["samples_without_input"] == 41 and fast["has_motor_outputs"]
        assert [r["inputs_known"] for r in rows_fast].count(False) == 41


# --------------------------------------------------------------------------- SITL's log


def _rewrite(src, dst, keep=lambda topic, msg: msg):
    """Copy an MCAP log record by record; keep(topic, msg) returns the message to write
    or None to leave it out."""
    from companion.logs.mcaplog import McapLog
    out = McapLog(dst)
    for topic, t, msg in read_messages(src):
        m = keep(topic, msg)
        if m is not None:
            out.log(topic, t, m)
    out.close()


@pytest.fixture(scope="module")
def sitl_log(tmp_path_factory):
    """A few seconds of sim time of `lpvftc sitl --lockstep` flown by `lpvftc companion`
    on free loopback ports, the SITL's own MCAP log."""
    from conftest import ROOT
    from sitl.sim.udp_run import free_udp_port
    d = tmp_path_factory.mktemp("sitl")
    port = free_udp_port()
    sitl_cmd = [PY, "-m", "companion.cli", "sitl", "--scenario", "2", "--seed", "3",
                "--listen", f"udpin:127.0.0.1:{port}", "--gcs", "none", "--lockstep",
                "--duration", "3", "--log", str(d / "sitl.mcap")]
    comp_cmd = [PY, "-m", "companion.cli", "companion", "--connect",
                f"udpout:127.0.0.1:{port}", "--gains", str(ROOT / "gains" / "scenario2.json"),
                "--mission", str(ROOT / "sitl" / "scenarios" / "scenario2.toml"),
                "--payload-kg", "0.2", "--exit-on-complete"]
    sitl = subprocess.Popen(sitl_cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    comp = subprocess.Popen(comp_cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        _, err = sitl.communicate(timeout=300)
        comp.wait(timeout=60)
    finally:
        for p in (sitl, comp):
            if p.poll() is None:
                p.kill()
                p.wait()
    assert sitl.returncode == 0, err.decode()[-2000:]
    return d / "sitl.mcap"


def _topics(path):
    from collections import Counter
    return Counter(topic for topic, _, _ in read_messages(path))


def test_sitl_log_replays_from_its_measurements_and_applied_commands(sitl_log, tmp_path):
    res = lpvftc("replay", str(sitl_log), "--out", str(tmp_path / "r"), "--no-plot",
                 "--payload-kg", "0.2")
    assert res.returncode == 0, res.stderr
    s = json.loads((tmp_path / "r" / "summary.json").read_text())
    n = _topics(sitl_log)
    assert n["/measurement"] > 250 and n["/applied"] == n["/measurement"]
    # one sample per /measurement record, each with the /applied command before it
    assert s["format"] == "mcap" and s["samples"] == n["/measurement"]
    assert s["messages_used"] == {"/measurement": n["/measurement"], "/applied": n["/applied"]}
    assert s["messages_ignored"] == {k: v for k, v in n.items()
                                     if k not in ("/measurement", "/applied")}
    assert "/truth" in s["messages_ignored"]
    assert s["messages_total"] == sum(n.values()) and s["messages_bad"] == 0
    assert s["has_motor_outputs"] and s["samples_without_input"] == 0
    assert s["duration_s"] == pytest.approx(3.0, abs=0.011) and not s["gaps"]
    rows = [m for t, _, m in read_messages(tmp_path / "r" / "estimates.mcap")
            if t == "/replay/estimate"]
    meas = [m for t, _, m in read_messages(sitl_log) if t == "/measurement"]
    assert [r["vehicle_t_s"] for r in rows] == pytest.approx([m["t_s"] for m in meas],
                                                             abs=5e-4)
    # the vehicle hovers healthy at 1.6 kg for these 3 s: the estimate stays near 1
    l_hat = np.array([r["l_hat"] for r in rows])
    assert np.all(np.abs(l_hat[50:] - 1.0) < 0.1) and not s["detections"]


def test_sitl_log_truth_never_reaches_the_estimator(sitl_log, tmp_path):
    # Given the same log with the plant's ground truth scrambled, the estimates are
    # identical: replay reads /truth for nothing.
    from companion.apps.replay import replay
    rng = np.random.default_rng(11)

    def scramble(topic, msg):
        if topic != "/truth":
            return msg
        return {k: (rng.normal(size=len(v)).tolist() if isinstance(v, list)
                    else float(rng.normal()) if isinstance(v, float) else v)
                for k, v in msg.items()}
    other = tmp_path / "scrambled.mcap"
    _rewrite(sitl_log, other, scramble)
    assert _topics(other) == _topics(sitl_log)
    _, rows = replay(sitl_log, _args(sitl_log, tmp_path / "a"))
    _, rows_scrambled = replay(other, _args(other, tmp_path / "b"))
    assert len(rows) > 250
    # (t_s, the log time, may differ by 1 ns: the copy rewrites it from floats)
    assert _dump([{k: v for k, v in r.items() if k != "t_s"} for r in rows]) == \
        _dump([{k: v for k, v in r.items() if k != "t_s"} for r in rows_scrambled])


def test_sitl_log_without_applied_commands_skips_estimation(sitl_log, tmp_path):
    f = tmp_path / "no_applied.mcap"
    _rewrite(sitl_log, f, lambda topic, msg: None if topic == "/applied" else msg)
    res = lpvftc("replay", str(f), "--out", str(tmp_path / "r"), "--no-plot")
    assert res.returncode == 0, res.stderr
    s = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert s["samples"] == _topics(f)["/measurement"] > 250
    assert not s["has_motor_outputs"] and "skipped" in s["estimation"]
    assert s["samples_without_input"] == s["samples"]
    assert s["effectiveness"]["final"] is not None        # the voltage map still runs


# --------------------------------------------------------------------------- reader process


def _logs_for_reader(kind, tmp_path, live_run):
    if kind == "own_mcap":
        return live_run / "companion_lpv.mcap"
    if kind == "sitl_mcap":
        return live_run / "sitl_lpv.mcap"
    if kind == "stretches":
        log = tmp_path / "stretches.mcap"
        _own_mcap_with_input_stretches(log)
        return log
    if not TLOG.exists():
        pytest.skip("shared fixture missing")
    return TLOG


@pytest.mark.parametrize("kind", ["own_mcap", "stretches", "dronekit"])
def test_reader_option_is_accepted_and_changes_nothing(kind, tmp_path, live_run,
                                                       monkeypatch):
    # Given own logs, a log with unknown inputs at times and a messy real flight (bad
    # frames, a restart, gaps), when replay runs with each --reader value, then it
    # starts no process and every row and the whole summary (counts, notes,
    # rejections) are identical.
    from companion.apps.replay import replay
    log = _logs_for_reader(kind, tmp_path, live_run)
    forks = []
    monkeypatch.setattr(os, "fork", lambda: forks.append(1) or -1)
    runs = [replay(log, _args(log, tmp_path / mode), reader=mode)
            for mode in ("on", "off", "auto")]
    assert forks == []
    assert len(runs[0][1]) > 100
    wall = ("replay_wall_s", "samples_per_s", "outputs_wall_s")
    for s, rows in runs[1:]:
        assert _dump(rows) == _dump(runs[0][1])
        assert _dump({k: v for k, v in s.items() if k not in wall}) == \
            _dump({k: v for k, v in runs[0][0].items() if k not in wall})


def _log_failing_part_way(tmp_path, monkeypatch, fail):
    """An own MCAP whose reading calls fail(path) at its 900th record (open_log
    patched); returns the log's path."""
    from companion.logs import source as logsource
    log = tmp_path / "stretches.mcap"
    _own_mcap_with_input_stretches(log)
    real_open = logsource.open_log

    def failing_open(path, **kw):
        records, stats = real_open(path, **kw)

        def cut():
            for k, rec in enumerate(records):
                if k == 900:
                    fail(path)
                yield rec
        return cut(), stats
    monkeypatch.setattr(logsource, "open_log", failing_open)
    return log


def test_reader_error_is_raised_in_the_replay(tmp_path, monkeypatch):
    # Given a log whose reading fails part way (a read error), when it is replayed
    # (whatever --reader says), then replay raises the reader's error (one line at the
    # CLI), and no child process was made.
    from companion.logs import source as logsource
    from companion.apps import replay as rp

    def read_error(path):
        raise logsource.LogError(f"{path}: read error: Input/output error")
    log = _log_failing_part_way(tmp_path, monkeypatch, read_error)
    with pytest.raises(logsource.LogError, match="Input/output error"):
        rp.replay(log, _args(log, tmp_path / "a"), reader="on")
    with pytest.raises(logsource.LogError, match="Input/output error"):
        rp.replay(log, _args(log, tmp_path / "b"), reader="off")
    with pytest.raises(ChildProcessError):
        os.waitpid(-1, os.WNOHANG)          # no child of this process remains


def test_log_span_reads_the_ends_of_mcap_and_tlog(tmp_path):
    from companion.logs.mcaplog import McapLog
    from companion.apps.replay import log_span
    m = McapLog(tmp_path / "a.mcap")
    for k in range(50):
        m.log("/x", 2.0 + 0.1 * k, {"k": k})
    m.close()
    assert log_span(tmp_path / "a.mcap", "mcap") == pytest.approx(4.9, abs=1e-9)
    msgs = [(T0 + 10_000 * k, mavlink2.MAVLink_attitude_message(10 * k, 0, 0, 0, 0, 0, 0))
            for k in range(300) for T0 in [1_700_000_000_000_000]]
    _tlog(tmp_path / "a.tlog", msgs)
    assert log_span(tmp_path / "a.tlog", "tlog") == pytest.approx(2.99, abs=1e-9)
    cut = tmp_path / "cut.tlog"
    cut.write_bytes((tmp_path / "a.tlog").read_bytes()[:-5])
    assert log_span(cut, "tlog") == 0.0                       # unknown: no bar, a count
    assert log_span(tmp_path / "nothing.tlog", "tlog") == 0.0


def test_progress_bar_draws_only_after_a_second(monkeypatch, capsys):
    from companion.apps import replay as rp
    now = [100.0]
    monkeypatch.setattr(rp.time, "monotonic", lambda: now[0])
    p = rp.Progress(10.0, enabled=True)
    p.update(5.0)                            # the first sample: sets the origin
    now[0] += 0.5
    p.update(7.0)
    assert capsys.readouterr().err == ""     # short replays stay silent
    now[0] += 0.6
    p.update(10.0)
    err = capsys.readouterr().err
    assert "50.0 %" in err and "#" * 20 in err
    p.done()
    assert "100.0 %" in capsys.readouterr().err
    q = rp.Progress(0.0, enabled=True)       # span unknown: log time done
    q.update(0.0)
    now[0] += 2.0
    q.update(42.0)
    assert "42.0 s of log" in capsys.readouterr().err


# --------------------------------------------------------------------------- tlog export


def test_exported_tlog_replays_like_the_sitl_log(live_run, tmp_path):
    # Given the SITL's own log of a flight and the 100 Hz ground-station tlog made from
    # it (sitl.tools.tlog_export: SERVO_OUTPUT_RAW in us, MAVLink 2, a GCS heartbeat), when
    # both replay, then the tlog has one sample per step, its counts are what was
    # written, and the estimates agree to the tlog's quantisation (1 us of 1000).
    from companion.apps.replay import replay
    from sitl.tools.tlog_export import export_tlog
    sitl = live_run / "sitl_lpv.mcap"
    tl = tmp_path / "gcs.tlog"
    info = export_tlog(sitl, tl)
    s_t, rows_t = replay(tl, _args(tl, tmp_path / "a"))
    s_m, rows_m = replay(sitl, _args(sitl, tmp_path / "b"))
    n = info["steps"]
    assert s_t["format"] == "tlog" and s_t["samples"] == n == s_m["samples"]
    used = s_t["messages_used"]
    assert used["ATTITUDE"] == used["LOCAL_POSITION_NED"] == used["SERVO_OUTPUT_RAW"] == n
    assert s_t["messages_total"] == info["messages"] and s_t["messages_bad"] == 0
    assert s_t["other_sources"] == {"255/190": used["HEARTBEAT"]}
    assert s_t["samples_without_input"] == 0 and s_t["has_motor_outputs"]
    lt = np.array([r["l_hat"] for r in rows_t])
    lm = np.array([r["l_hat"] for r in rows_m])
    assert np.max(np.abs(lt - lm)) < 0.02
    assert bool(s_t["detections"]) == bool(s_m["detections"])


@pytest.mark.parametrize("log_name", ["companion_lpv.mcap", "sitl_lpv.mcap"])
def test_outputs_are_the_same_whatever_the_reader_option(live_run, tmp_path, log_name):
    # Given a log, when `lpvftc replay` runs with --reader on and off (accepted, and
    # ignored: one process), then the CSV is the same byte for byte, the MCAP holds the
    # same messages and the summaries agree (but for the wall times).
    log = live_run / log_name
    out = {}
    for mode in ("on", "off"):
        res = lpvftc("replay", str(log), "--out", str(tmp_path / mode), "--reader", mode)
        assert res.returncode == 0, res.stderr
        out[mode] = tmp_path / mode
    assert (out["on"] / "estimates.csv").read_bytes() == (out["off"] / "estimates.csv").read_bytes()
    wall = ("replay_wall_s", "samples_per_s", "outputs_wall_s")

    def messages(d):
        return [(t, ts, {k: v for k, v in m.items() if k not in wall})
                for t, ts, m in read_messages(d / "estimates.mcap")]
    a, b = messages(out["on"]), messages(out["off"])
    assert a == b and len(a) > 1000
    sa, sb = (json.loads((out[m] / "summary.json").read_text()) for m in ("on", "off"))
    assert {k: v for k, v in sa.items() if k not in wall} == \
        {k: v for k, v in sb.items() if k not in wall}
    assert (out["on"] / "replay.png").stat().st_size > 10_000


def _file_size_limit(n_bytes):
    """preexec_fn: files of the child may not grow over n_bytes (EFBIG, as a full disk
    would refuse a write; SIGXFSZ ignored so that the write fails instead)."""
    import resource
    import signal

    def limit():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (n_bytes, n_bytes))
    return limit


@pytest.mark.parametrize("mode", ["on", "off"])
def test_output_that_cannot_be_written_is_one_error(live_run, tmp_path, mode):
    # Given an output folder holding an earlier replay's outputs and files that cannot
    # grow past 100 kB (as on a full disk), when replay runs, then it ends with exit
    # status 2 and the error on its last line, no traceback, whether the outputs are
    # written from a child process or not; the earlier outputs are left as they were
    # and nothing half-written stays behind.
    out = tmp_path / "r"
    out.mkdir()
    (out / "estimates.csv").write_text("an earlier replay\n")
    res = subprocess.run([PY, "-m", "companion.cli", "replay",
                          str(live_run / "companion_lpv.mcap"), "--out", str(out),
                          "--no-plot", "--reader", mode], capture_output=True, text=True,
                         timeout=600, preexec_fn=_file_size_limit(100_000))
    assert res.returncode == 2 and "Traceback" not in res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert "--out" in lines[0] and "File too large" in lines[0]
    assert sorted(p.name for p in out.iterdir()) == ["estimates.csv"]
    assert (out / "estimates.csv").read_text() == "an earlier replay\n"


def test_replay_of_a_file_that_is_not_a_log_keeps_earlier_outputs(tmp_path):
    out = tmp_path / "r"
    out.mkdir()
    (out / "summary.json").write_text("{}\n")
    bad = tmp_path / "big.tlog"
    bad.write_bytes(b"not a log at all " * 40_000)         # over the size read in a child
    for mode in ("on", "off"):
        res = lpvftc("replay", str(bad), "--out", str(out), "--reader", mode)
        assert res.returncode == 2 and "Traceback" not in res.stderr
        assert len(res.stderr.strip().splitlines()) == 1
        assert sorted(p.name for p in out.iterdir()) == ["summary.json"]


# --------------------------------------------------------------------------- damaged logs


def _mutations(data: bytes, seed: int):
    """Seeded damage of a log: cut short, bits flipped, a block overwritten with noise,
    a block zeroed, a block repeated."""
    import random
    rng = random.Random(seed)
    n = len(data)
    d = bytearray(data)
    for _ in range(max(1, n // 2000)):
        d[rng.randrange(n)] ^= 1 << rng.randrange(8)
    i = rng.randrange(n)
    block = bytes(rng.randrange(256) for _ in range(4096))
    noise = data[:i] + block + data[i + 4096:]
    j = rng.randrange(n)
    return {"cut": data[:rng.randrange(n)], "flipped": bytes(d), "noise": noise,
            "zeroed": data[:j] + bytes(min(20000, n - j)) + data[j + 20000:],
            "repeated": data[:i] + data[i:i + 50000] + data[i:]}


@pytest.mark.parametrize("which", ["dronekit", "ulog", "own_mcap", "sitl_mcap"])
def test_damaged_logs_replay_or_are_refused_in_one_line(which, live_run, tmp_path):
    # Given a real or own log damaged five ways, when replay reads it (in a child
    # process and inline, alternately), then it either replays, counting what it could
    # not read, or refuses the file with a ConfigError (one line, exit status 2 at the
    # CLI); nothing else escapes.
    from companion.core.config import ConfigError
    from companion.apps.replay import replay
    src = {"dronekit": TLOG, "ulog": ULOG, "own_mcap": live_run / "companion_lpv.mcap",
           "sitl_mcap": live_run / "sitl_lpv.mcap"}[which]
    if not src.exists():
        pytest.skip("shared fixture missing")
    data = src.read_bytes()
    replayed = 0
    for k, (how, damaged) in enumerate(_mutations(data, seed=len(data)).items()):
        f = tmp_path / f"{how}{src.suffix}"
        f.write_bytes(damaged)
        try:
            s, rows = replay(f, _args(f, tmp_path / how), reader=("on", "off")[k % 2])
        except ConfigError as exc:
            assert "\n" not in str(exc)
            continue
        replayed += 1
        assert s["samples"] == len(rows)
        if how == "flipped" and which != "ulog":
            # bits flipped all through the file: damage is met and counted (a noise
            # block may fall where the reader does not look: the summary, an index)
            assert s["messages_bad"] > 0, how
    assert replayed >= 2


def _replay_cli(log, out, *extra):
    res = lpvftc("replay", str(log), "--out", str(out), "--no-plot", *extra)
    s = (json.loads((out / "summary.json").read_text())
         if (out / "summary.json").exists() else None)
    return res, s


def _sample_times(log):
    """Log times of the ATTITUDE samples of an own companion log (as replay dates them:
    the MCAP log time of the record)."""
    from mcap.reader import make_reader
    with open(log, "rb") as fh:
        return [m.log_time / 1e9 for _, ch, m in make_reader(fh).iter_messages(
            topics=["/mavlink/ATTITUDE"])]


def test_clean_logs_lose_no_samples(live_run, tmp_path):
    # Given the live run's own logs (companion and SITL), undamaged, when they replay,
    # then no sample is lost, and --strict exits 0.
    for name in ("companion_lpv.mcap", "sitl_lpv.mcap"):
        res, s = _replay_cli(live_run / name, tmp_path / name, "--strict")
        assert res.returncode == 0, res.stderr
        assert s["samples_lost"] == 0 and s["samples_lost_spans"] == []
        assert "lost" not in res.stderr


def test_mcap_altered_in_the_middle_says_where_samples_were_lost(live_run, tmp_path):
    # Given the live run's companion MCAP with 4 KB in its middle overwritten with noise,
    # when it replays, then the summary counts the samples lost, their span lies over
    # the damage (the samples of the uncut log missing from the replay fall in it), the
    # count is the samples missing, stderr says it in a line per span and a total, and
    # --strict makes the exit status 1 with the outputs written.
    # The noise goes into the Chunk record nearest the middle (a record of another kind
    # there, a MessageIndex, is not read in order and would lose nothing).
    import random
    import struct
    src = live_run / "companion_lpv.mcap"
    data = src.read_bytes()
    rng = random.Random(12)
    chunks, pos = [], 8                       # records after the 8-byte magic
    while pos + 9 <= len(data) - 8:
        op, n = data[pos], struct.unpack_from("<Q", data, pos + 1)[0]
        if op == 0x06:                        # Chunk
            chunks.append((pos + 9, n))
        pos += 9 + n
    start, n = min(chunks, key=lambda c: abs(c[0] + c[1] // 2 - len(data) // 2))
    width = min(4096, n - 200)
    i = start + 100
    bad = tmp_path / "altered.mcap"
    bad.write_bytes(data[:i] + bytes(rng.randrange(256) for _ in range(width))
                    + data[i + width:])
    res, s = _replay_cli(bad, tmp_path / "r")
    assert res.returncode == 0, res.stderr
    res_strict, s_strict = _replay_cli(bad, tmp_path / "strict", "--strict")
    assert res_strict.returncode == 1 and "Traceback" not in res_strict.stderr
    assert s_strict["samples_lost"] == s["samples_lost"]
    all_t = _sample_times(src)
    rep_t = {r["t_s"] for _, _, r in read_messages(tmp_path / "r" / "estimates.mcap")
             if "vehicle_t_s" in r}
    missing = [t for t in all_t if t not in rep_t]
    assert s["samples_lost"] > 0 and missing
    assert abs(s["samples_lost"] - len(missing)) <= 2
    for t in missing:
        assert any(a < t <= b + 1e-9 for a, b, _ in s["samples_lost_spans"]), t
    lines = [ln for ln in res.stderr.splitlines() if "samples lost" in ln]
    assert len(lines) == len(s["samples_lost_spans"][:5]) + 1
    assert f"{s['samples_lost']} samples lost in all" in lines[-1]


@pytest.mark.parametrize("fmt", ["mcap", "tlog"])
def test_log_with_its_middle_third_cut_says_where_samples_were_lost(fmt, live_run,
                                                                    tmp_path):
    # Given a 100 Hz log (the live run's companion MCAP, the tlog exported from its SITL
    # log) with its middle third of bytes cut out, when it replays, then the samples of
    # the cut stretch are counted lost, in a span that lies over the cut.
    from companion.logs import source
    from sitl.tools.tlog_export import export_tlog
    if fmt == "mcap":
        if not hasattr(source, "Damage"):
            pytest.skip("this reader reports no damaged stretches (source.Damage)")
        src = live_run / "companion_lpv.mcap"
    else:
        src = tmp_path / "full.tlog"
        export_tlog(live_run / "sitl_lpv.mcap", src)
    data = src.read_bytes()
    n = len(data)
    bad = tmp_path / f"cut.{fmt}"
    bad.write_bytes(data[:n // 3] + data[2 * n // 3:])
    res, s = _replay_cli(src, tmp_path / "full")
    assert res.returncode == 0 and s["samples_lost"] == 0, res.stderr
    res, s_cut = _replay_cli(bad, tmp_path / "cut", "--strict")
    assert res.returncode == 1, res.stderr
    full_t = [r["t_s"] for _, _, r in read_messages(tmp_path / "full" / "estimates.mcap")
              if "vehicle_t_s" in r]
    cut_t = {r["t_s"] for _, _, r in read_messages(tmp_path / "cut" / "estimates.mcap")
             if "vehicle_t_s" in r}
    missing = [t for t in full_t if t not in cut_t]
    assert len(missing) > len(full_t) // 5          # about a third of the samples
    assert abs(s_cut["samples_lost"] - len(missing)) <= 0.02 * len(missing) + 2
    for t in missing:
        assert any(a < t <= b + 1e-9 for a, b, _ in s_cut["samples_lost_spans"]), t


def test_sample_line_counts_holes_and_the_end_in_both_clocks():
    # Given sample times at 100 Hz with 8 samples missing in both clocks (1.00 to
    # 1.07 s), a jump of the vehicle clock alone, a pause of the log clock alone and a
    # restart (time back), and a log whose summary ends 0.5 s after the last sample,
    # then 8 + 50 samples are lost, in those two spans only.
    from companion.apps.replay_lost import SampleLine
    line = SampleLine()
    t_log = [0.01 * k for k in range(100)] + [0.01 * k for k in range(108, 200)]
    t_veh = list(t_log)
    t_veh[150:] = [t + 5.0 for t in t_veh[150:]]          # the vehicle clock jumps alone
    t_log[170:] = [t + 0.3 for t in t_log[170:]]          # the log clock pauses alone
    t_veh[180:] = [t - 100.0 for t in t_veh[180:]]        # a restart
    for a, b in zip(t_log, t_veh):
        line.add(a, b)
    n, spans = line.lost(log_end_s=t_log[-1] + 0.5)
    assert n == 58
    assert spans == [[pytest.approx(0.99), pytest.approx(1.08), 8],
                     [pytest.approx(t_log[-1]), pytest.approx(t_log[-1] + 0.5), 50]]
    assert SampleLine().lost(log_end_s=10.0) == (0, [])


# --------------------------------------------------------------------------- stale link


START_WAIT_S = 300          # s either process may wait for the other to start


def test_replay_follows_the_live_companions_reinitialisation_after_stale_telemetry(tmp_path):
    # Given a flight whose companion link is dead for 0.6 s of sim time (the companion,
    # with no sample for 0.3 s of wall time, stops and re-initialises when the
    # telemetry resumes: a wall-clock judgement, the sample interval itself is under
    # the 1 s gap rule), when its companion log is replayed, then replay re-initialises
    # at the same sample (the companion's /events "reinit") and every estimate after it
    # is the live one, as before it. The vehicle runs in lockstep: its sim time starts
    # with the companion's heartbeat and advances with its commands, so the blackout
    # falls 2 s of flight after the companion found the vehicle however slowly the
    # processes start; the blacked-out steps are paced at real time (lpvftc sitl
    # --link-blackout), so the companion's wall-clock stale timeout sees them. Each
    # side waits as long as the other may take to start on a loaded machine (with two
    # CPU-bound processes beside the tests, the companion's first heartbeat came over
    # 30 s after its start).
    from conftest import ROOT
    from sitl.sim.udp_run import free_udp_port
    port = free_udp_port()
    sitl_cmd = [PY, "-m", "companion.cli", "sitl", "--scenario", "2", "--seed", "4",
                "--listen", f"udpin:127.0.0.1:{port}", "--gcs", "none", "--lockstep",
                "--duration", "4", "--link-blackout", "2:0.6",
                "--wait-companion", str(START_WAIT_S)]
    comp_log = tmp_path / "companion.mcap"
    comp_cmd = [PY, "-m", "companion.cli", "companion", "--connect",
                f"udpout:127.0.0.1:{port}", "--gains", str(ROOT / "gains" / "scenario2.json"),
                "--mission", str(ROOT / "sitl" / "scenarios" / "scenario2.toml"),
                "--payload-kg", "0.2", "--exit-on-complete", "--log", str(comp_log),
                "--wait", str(START_WAIT_S)]
    sitl = subprocess.Popen(sitl_cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    comp = subprocess.Popen(comp_cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        _, err = sitl.communicate(timeout=2 * START_WAIT_S)
        _, cerr = comp.communicate(timeout=START_WAIT_S)
    finally:
        for p in (sitl, comp):
            if p.poll() is None:
                p.kill()
                p.wait()
    assert sitl.returncode == 0, err.decode()[-2000:]
    events = [m for t, _, m in read_messages(comp_log) if t == "/events"]
    reinit_t = [e["t_s"] for e in events if e["kind"] == "reinit"]
    # one for the blackout; a loaded machine can stall the companion for 0.3 s more
    assert len(reinit_t) >= 1, events
    live = [m for t, _, m in read_messages(comp_log) if t == "/estimate"]
    times = [m["t_s"] for m in live]
    k = times.index(reinit_t[0])
    assert 0.3 < times[k] - times[k - 1] < 1.0          # stale, not a gap
    res = lpvftc("replay", str(comp_log), "--out", str(tmp_path / "r"), "--no-plot")
    assert res.returncode == 0, res.stderr
    rep = [m for t, _, m in read_messages(tmp_path / "r" / "estimates.mcap")
           if t == "/replay/estimate"]
    assert [r["vehicle_t_s"] for r in rep] == times
    for a, b in zip(live, rep):
        assert (a["l_hat"], a["x_hat"], a["eff_v"]) == (b["l_hat"], b["x_hat"], b["eff_v"]), \
            a["t_s"]
    s = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert s["companion_reinits"] == len(reinit_t) == s["messages_used"]["/events"]


# --------------------------------------------------------------------------- interruptions


def _long_tlog(live_run, path, repeat=20):
    """A 100 Hz ground-station tlog of the live run's flight repeated (10 min of log):
    a replay of a few seconds, long enough to interrupt."""
    from sitl.tools.tlog_export import export_tlog
    export_tlog(live_run / "sitl_lpv.mcap", path, repeat=repeat)
    return path


def _processes_naming(text: str) -> list[int]:
    """Pids of the processes whose command line holds `text` (a replay's forked children
    have their parent's command line)."""
    pids = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/cmdline", "rb") as fh:
                    if text.encode() in fh.read():
                        pids.append(int(d))
            except OSError:
                pass
    return pids


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("how", ["ctrl-c", "sigterm"])
@pytest.mark.parametrize("mode", ["on", "off"])
def test_interrupted_replay_keeps_earlier_outputs_and_leaves_no_process(
        live_run, tmp_path, how, mode):
    # Given an output folder with an earlier replay's outputs, when a long replay is
    # stopped part way, by Ctrl-C at a terminal (SIGINT to the whole process group,
    # its children included) or by SIGTERM to the command (a service manager,
    # `timeout`), then it says so in one line (status 130), the earlier outputs are as
    # they were, nothing half-written stays behind and none of its processes is left.
    import signal
    import time
    log = _long_tlog(live_run, tmp_path / "long.tlog")
    out = tmp_path / f"out_{how}_{mode}"
    out.mkdir()
    (out / "summary.json").write_text('{"earlier": true}\n')
    proc = subprocess.Popen([PY, "-m", "companion.cli", "replay", str(log), "--out",
                             str(out), "--no-plot", "--reader", mode],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        partial = out / "estimates.csv.partial"
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            if partial.exists() and partial.stat().st_size > 50_000:    # under way
                break
            time.sleep(0.01)
        assert proc.poll() is None, "the replay ended before it could be interrupted"
        if how == "ctrl-c":
            os.killpg(proc.pid, signal.SIGINT)
        else:
            proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 130, err
    assert err.strip().splitlines() == ["lpvftc replay: interrupted"], err
    assert sorted(p.name for p in out.iterdir()) == ["summary.json"]
    assert (out / "summary.json").read_text() == '{"earlier": true}\n'
    time.sleep(0.2)
    assert _processes_naming(str(out)) == []


# --------------------------------------------------------------------------- settings


def test_unusable_settings_in_an_own_logs_config_are_ignored_and_noted(live_run, tmp_path):
    # Given an own log whose /config was damaged or hand-edited (a zero or text control
    # rate, a gain file that is a number, no payload, an unknown controller), when it
    # replays, then it replays as with no /config at all (the command-line defaults),
    # with a note for each unusable setting, never a traceback.
    from companion.apps.replay import replay
    src = live_run / "companion_lpv.mcap"
    bad = {"control_hz": 0, "gains": 5, "payload_kg": None, "controller": "foo"}
    notes_for = {}
    for key, value in list(bad.items()) + [("control_hz", "x")]:
        dst = tmp_path / f"{key}_{value}.mcap"
        _rewrite(src, dst, lambda topic, msg, key=key, value=value:
                 {**msg, key: value} if topic == "/config" else msg)
        res = lpvftc("replay", str(dst), "--out", str(tmp_path / f"o_{key}"), "--no-plot")
        assert res.returncode == 0 and "Traceback" not in res.stderr, res.stderr
        s = json.loads((tmp_path / f"o_{key}" / "summary.json").read_text())
        notes_for[key] = [n for n in s["notes"] if f"/config {key}" in n]
        assert len(notes_for[key]) == 1, s["notes"]
    # all of them at once: the same estimates as a log without a /config
    dst = tmp_path / "all_bad.mcap"
    _rewrite(src, dst, lambda topic, msg: {**msg, **bad} if topic == "/config" else msg)
    none = tmp_path / "no_config.mcap"
    _rewrite(src, none, lambda topic, msg: None if topic == "/config" else msg)
    s_bad, rows_bad = replay(dst, _args(dst, tmp_path / "a"))
    s_none, rows_none = replay(none, _args(none, tmp_path / "b"))
    assert _dump(rows_bad) == _dump(rows_none) and len(rows_bad) > 1000
    assert s_bad["controller"] == s_none["controller"] == "lpv"


@pytest.mark.parametrize("option", [["--control-hz", "0"], ["--control-hz", "nan"],
                                    ["--payload-kg", "nan"], ["--payload-kg", "-1"],
                                    ["--controller", "foo"]])
def test_bad_command_line_values_are_one_line(tmp_path, option):
    res = lpvftc("replay", str(tmp_path / "missing.tlog"), "--out", str(tmp_path / "o"),
                 *option)
    assert res.returncode == 2 and "Traceback" not in res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and option[0] in lines[0], res.stderr


# --------------------------------------------------------------------------- outputs


def test_detection_is_reported_once_across_a_gap(live_run, tmp_path):
    # Given the live run's log (a fault at 12 s, detected once) with 1.5 s of telemetry
    # cut out two seconds after the detection (a gap: the state re-initialises keeping
    # the fault estimate and the detection), when it replays, then the summary holds
    # the gap and still one detection, at the time of the uncut log's.
    from companion.apps.replay import replay
    src = live_run / "companion_lpv.mcap"
    s0, _ = replay(src, _args(src, tmp_path / "a"))
    assert len(s0["detections"]) == 1 and s0["gaps"] == []
    t_det = s0["detections"][0]["t_s"]
    cut = tmp_path / "cut.mcap"
    _rewrite(src, cut, lambda topic, msg: None if topic.startswith("/mavlink/") and
             t_det + 2.0 <= _record_t(msg) < t_det + 3.5 else msg)
    s1, _ = replay(cut, _args(cut, tmp_path / "b"))
    assert len(s1["gaps"]) == 1
    assert [d["t_s"] for d in s1["detections"]] == [t_det]


def _record_t(msg) -> float:
    tb = msg.get("time_boot_ms")
    return math.nan if tb is None else tb / 1000.0


def test_successful_replay_leaves_only_its_own_outputs(live_run, tmp_path):
    # Given a folder with an earlier run's plot and a half-written one from a killed run,
    # when a replay without a plot succeeds there, then neither remains (they would not
    # match the new estimates) and the new outputs are all there.
    out = tmp_path / "r"
    out.mkdir()
    (out / "replay.png").write_bytes(b"an earlier plot")
    (out / "replay.png.partial").write_bytes(b"a killed run's plot")
    res = lpvftc("replay", str(live_run / "companion_lpv.mcap"), "--out", str(out), "--no-plot")
    assert res.returncode == 0, res.stderr
    assert sorted(p.name for p in out.iterdir()) == ["estimates.csv", "estimates.mcap",
                                                     "summary.json"]


def test_log_that_is_one_of_the_outputs_is_refused(live_run, tmp_path):
    out = tmp_path / "r"
    out.mkdir()
    log = out / "estimates.mcap"
    data = (live_run / "companion_lpv.mcap").read_bytes()
    log.write_bytes(data)
    res = lpvftc("replay", str(log), "--out", str(out))
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert "one of the outputs" in res.stderr
    assert log.read_bytes() == data and sorted(p.name for p in out.iterdir()) == [
        "estimates.mcap"]


def test_exported_tlog_clock_wraps_as_an_autopilots(tmp_path):
    # Given a SITL log running past 71.6 minutes (SERVO_OUTPUT_RAW's uint32 time_usec),
    # when it is exported, then the export succeeds and the field wraps modulo 2^32.
    from companion.logs.mcaplog import McapLog
    from pymavlink import mavutil
    from sitl.tools.tlog_export import export_tlog
    src = tmp_path / "sitl.mcap"
    log = McapLog(src)
    t0 = 4294.0
    for k in range(300):
        t = t0 + 0.01 * k
        log.log("/applied", t, {"controls": [0.5, 0.5, 0.5, 0.5]})
        log.log("/measurement", t, {"t_s": t, "x_paper_noisy": [0.0] * 12, "voltage_v": 12.4})
    log.close()
    tl = tmp_path / "wrap.tlog"
    info = export_tlog(src, tl)
    assert info["steps"] == 300
    mlog = mavutil.mavlink_connection(str(tl))
    stamps = []
    while (m := mlog.recv_match(type="SERVO_OUTPUT_RAW")) is not None:
        stamps.append(m.time_usec)
    assert len(stamps) == 300
    expected = [round((t0 + 0.01 * k) * 1000) * 1000 % 2**32 for k in range(300)]
    assert stamps == expected and min(stamps) < 10_000_000 < max(stamps)


def test_pending_steps_come_back_bit_for_bit():
    """The estimate-only steps kept for a re-run (replay's `_Pending`, packed floats)
    come back as the Measurement, interval and input that went in: NaN where nothing was
    measured or the input is unknown, and the extremes of float64."""
    from companion.core.control import Measurement
    from companion.apps.replay import _Pending
    rng = np.random.default_rng(5)
    steps = []
    for k in range(300):
        x = rng.normal(size=12) * 10.0 ** rng.integers(-300, 300)
        x[rng.random(12) < 0.2] = np.nan
        x[0] = -0.0 if k % 3 == 0 else x[0]
        x[1] = struct.unpack("<d", struct.pack("<Q", 0x7FF8_0000_0000_0000 | k))[0]   # NaN payload
        inputs = [float(v) for v in rng.uniform(0, 1e4, 4)] if k % 7 else [math.nan] * 4
        steps.append((Measurement(t_s=0.01 * k, x=x, voltage_v=math.nan if k % 5 else 12.3,
                                  payload_kg=5e-324 if k == 3 else math.nan),
                      1.7976931348623157e308 if k == 4 else 0.01, inputs))
    p = _Pending()
    for m, dt, u in steps:
        p.add(m, dt, u)
    assert len(p) == len(steps) and p
    back = list(p)
    for (m, dt, u), (m2, dt2, u2) in zip(steps, back):
        assert m.x.tobytes() == m2.x.tobytes() and m2.x.dtype == np.float64
        assert struct.pack("<4d", m.t_s, m.voltage_v, m.payload_kg, dt) == \
            struct.pack("<4d", m2.t_s, m2.voltage_v, m2.payload_kg, dt2)
        assert struct.pack("<4d", *u) == struct.pack("<4d", *u2) and type(u2) is list
    p.clear()
    assert len(p) == 0 and not p and list(p) == []

"""`lpvftc bench --quick`: the structure and the internal consistency of its JSON.

The figures themselves are times on a shared machine: nothing here asserts a speed.
What is asserted would fail if the bench were wrong: counts as asked, p50 <= p99,
every statistic and every lpv/peer ratio recomputed from the raw per-seed values the
JSON holds, every target's verdict recomputed from its figure and limit.
"""
from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from conftest import ROOT
from sitl.tools import bench
from sitl.tools.bench import cases as bench_cases

BENCH_TIMEOUT_S = 1200          # the quick run takes about a minute; a loaded box more
WALL_S = 20.0                   # longest wait for a socket answer


def lpvftc(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "companion.cli", *args], capture_output=True,
                          text=True, timeout=timeout, cwd=ROOT)


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "bench.json"
    res = lpvftc("bench", "--quick", "--json", str(out), timeout=BENCH_TIMEOUT_S)
    assert res.returncode == 0, res.stderr[-2000:]
    return json.loads(out.read_text()), res.stdout


def close(a, b, rel=1e-12):
    return a is None and b is None or (a is not None and b is not None
                                       and math.isclose(a, b, rel_tol=rel, abs_tol=1e-300))


def walk_percentiles(node, where=""):
    """Every dict holding both p50 and p99, with where it is."""
    if isinstance(node, dict):
        if "p50" in node and "p99" in node:
            yield where, node
        for k, v in node.items():
            yield from walk_percentiles(v, f"{where}.{k}")
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from walk_percentiles(v, f"{where}[{i}]")


def test_stages_machine_and_table(quick):
    doc, stdout = quick
    assert doc["quick"] is True
    assert "synth" not in doc["stages"] and "synth_s" not in doc          # --quick
    for key in ("control_step_us", "loop_latency_us", "sim_rtf", "lockstep_rtf",
                "replay_rate", "quality", "targets"):
        assert key in doc, key
    m = doc["machine"]
    assert m["cores"] >= 1 and m["python"] and m["numpy"] == np.__version__
    assert m["git_commit"] is None or len(m["git_commit"]) == 40
    for title in ("## control_step_us", "## loop_latency_us", "## sim_rtf", "## quality",
                  "## targets"):
        assert title in stdout
    # every speed table carries its ratio to the reference timed in the same run
    for column in ("p50 / baseline p50", "p50 / baseline step p50", "p50 / echo p50",
                   "rtf / bare plant rtf", "samples/s / library's"):
        assert f"| {column} |" in stdout, column


def test_every_p50_at_most_its_p99(quick):
    doc, _ = quick
    found = list(walk_percentiles(doc))
    assert len(found) >= 10
    for where, s in found:
        if s["p50"] is None:
            continue
        assert s["p50"] <= s["p99"], where
        if "min" in s and "max" in s:
            assert s["min"] <= s["p50"] and s["p99"] <= s["max"], where


def test_control_step_counts_and_parts(quick):
    doc, _ = quick
    cs = doc["control_step_us"]
    assert cs["seeds"] == [1]
    for c in ("lpv", "baseline"):
        s = cs["controllers"][c]
        # one timing per step of the closed loop, all of them
        assert s["n"] == sum(s["steps_per_run"]) == 3001
        assert close(s["fraction_of_period_p50"], s["p50"] / cs["period_us"])
        assert 0.0 < s["share_of_sim_wall"] < 1.0
    assert close(cs["ratio_lpv_to_baseline_p50"],
                 cs["controllers"]["lpv"]["p50"] / cs["controllers"]["baseline"]["p50"])
    parts = cs["parts"]
    assert parts["recorded_from"]["same_flight_as_timed_run"] is True
    for p in bench.PARTS:
        s = parts[p]
        assert "skipped" not in s, (p, s)
        # whole passes over the recorded inputs, at least min_samples calls
        assert s["n"] >= parts["min_samples"] and s["n"] % s["inputs"] == 0, p
        assert s["inputs"] >= 2999, p              # one call per step (not the first)
    for s in [parts[p] for p in bench.PARTS] + [parts["estimation_part"],
                                                 cs["controllers"]["lpv"]["replayed"]]:
        # each input's fastest pass is no slower than the slowest call
        assert s["passes"] >= 2 and s["p99_best_of_passes"] <= s["max"]
    rep = cs["controllers"]["lpv"]["replayed"]
    assert rep["inputs"] == 3001 and rep["n"] == rep["passes"] * 3001
    slow = rep["slowest_inputs"]
    best = [r["best_us"] for r in slow]
    assert len(slow) == 12 and best == sorted(best, reverse=True)
    assert best[0] <= rep["max"]
    assert sum(r["saturated"] for r in slow) <= parts["allocation"]["saturated_inputs"]
    assert all(0.0 <= r["t_s"] <= 30.0 and 0 <= r["step"] < 3001 for r in slow)
    assert parts["gain"]["matches_step_K"] == parts["gain"]["inputs"]
    assert close(parts["sum_of_p50"], sum(parts[p]["p50"] for p in bench.PARTS))
    base_p50 = cs["controllers"]["baseline"]["p50"]
    for p in list(bench.PARTS) + ["estimation_part"]:
        assert close(parts[p]["ratio_p50_to_baseline_step_p50"], parts[p]["p50"] / base_p50), p


def test_loop_latency_counts_and_rate_search(quick):
    doc, _ = quick
    ll = doc["loop_latency_us"]
    runs = list(ll["at_100hz"].values()) + ll["search"]
    assert "lpv" in ll["at_100hz"] and ll["search"]
    # on loopback a sample goes unanswered only when a newer one was already queued
    # (the companion answers the newest after a stall): at 100 Hz that is rare even under
    # load; the rate search goes on beyond what the companion keeps up with
    at100 = list(ll["at_100hz"].values())
    assert all(r["missing"] <= 0.01 * r["samples"] for r in at100), [r["missing"] for r in at100]
    for r in runs:
        assert r["answered"] + r["missing"] == r["samples"]
        assert r["missed"] == r["late"] + r["missing"] and r["late"] <= r["answered"]
        assert r["latency_us"]["n"] == r["answered"]
        assert 0 <= r["sender_late"] <= r["samples"]
    assert ll["search"][0]["rate_hz"] == bench.RATE_START_HZ
    work = ll["companion_work_in_process_us"]
    assert work["n"] == ll["at_100hz"]["lpv"]["samples"]
    assert work["applied_matched"] == work["n"]     # each sample's applied-command report
    # every window of the flight lies where the mission's reference holds (after 6 s)
    for r in runs + [work]:
        i0, i1 = r["flight_samples"]
        assert 600 <= i0 < i1 <= 3001
    # the reference: the echo, on the same samples right after each companion trial
    assert set(ll["echo_at_100hz"]) == set(ll["at_100hz"])
    for key, echo in ll["echo_at_100hz"].items():
        res = ll["at_100hz"][key]
        assert echo["samples"] == echo["answered"] == res["samples"]
        assert echo["flight_samples"] == res["flight_samples"]
        assert echo["duplicates"] == echo["unknown"] == 0        # one ATTITUDE per sample
        assert close(res["ratio_to_echo_p50"], res["latency_us"]["p50"] / echo["latency_us"]["p50"])
        assert close(res["ratio_to_echo_p99"], res["latency_us"]["p99"] / echo["latency_us"]["p99"])
    tol = ll["miss_tolerance"]
    for r in ll["search"]:
        assert r["sustained"] == (r["missed"] <= math.floor(tol * r["samples"]))
    sustained = [r["rate_hz"] for r in ll["search"] if r["sustained"]]
    assert ll["max_sustained_hz"] == (max(sustained) if sustained else None)
    failing = [r["rate_hz"] for r in ll["search"] if not r["sustained"]]
    assert all(f > ll["max_sustained_hz"] for f in failing if sustained)
    zero = [r["rate_hz"] for r in ll["search"] if r["missed"] == 0]
    assert ll["max_hz_zero_misses"] == (max(zero) if zero else None)


def test_rtf_and_replay(quick):
    doc, _ = quick
    sr = doc["sim_rtf"]
    assert set(sr["controllers"]) == set(bench.QUALITY_CONTROLLERS)
    for v in sr["controllers"].values():
        assert len(v["wall_s"]) == sr["repeats"] == 1
        assert all(close(r, sr["sim_s"] / w) for r, w in zip(v["rtf"], v["wall_s"]))
        assert close(v["median"], float(np.median(v["rtf"])))
    lpv = doc["lockstep_rtf"]["controllers"]["lpv"]
    assert lpv["steps"] == 3001 and lpv["rtf"] > 0
    rp = doc["replay_rate"]
    assert rp["companion_mcap"]["samples"] == lpv["steps"]      # one sample per step
    assert rp["tlog_100hz"]["samples"] == 2 * lpv["steps"]      # the flight twice over
    assert rp["companion_mcap_long"]["samples"] == 6001         # 60 s at 100 Hz, t = 0 too
    assert rp["companion_mcap_long"]["duration_s"] == pytest.approx(60.0, abs=0.05)
    assert "skipped" in rp["tlog"] or rp["tlog"]["samples"] > 0
    for v in rp.values():
        if "skipped" in v:
            continue
        assert close(v["samples_per_s"], float(np.median(v["runs"])))
        lib = v["library_parse"]
        # the library parses every message; a sample takes several of them
        assert lib["messages"] > v["samples"]
        assert len(lib["wall_s"]) == len(lib["samples_per_s"]) == len(v["runs"])
        want = [r / (v["samples"] / w) for r, w in zip(v["runs"], lib["wall_s"])]
        assert all(close(a, b, 1e-9) for a, b in zip(v["ratio_to_library_parse"], want))
        assert close(v["ratio_to_library_parse_median"], float(np.median(want)), 1e-9)
        assert "end_to_end_samples_per_s" not in v and "cpu_us_per_sample" not in v


def test_rtf_ratios_to_the_bare_plant(quick):
    doc, _ = quick
    for c, v in doc["sim_rtf"]["controllers"].items():
        # one bare-plant run before each controller run, paired
        assert len(v["bare_plant_rtf"]) == len(v["rtf"]) == 1 and v["bare_plant_rtf"][0] > 0
        assert all(close(r, a / b) for r, a, b in zip(v["ratio_to_bare_plant"], v["rtf"],
                                                    v["bare_plant_rtf"])), c
        assert close(v["ratio_to_bare_plant_median"], float(np.median(v["ratio_to_bare_plant"])))
    lpv = doc["lockstep_rtf"]["controllers"]["lpv"]
    assert close(lpv["ratio_to_bare_plant"], lpv["rtf"] / lpv["bare_plant_rtf"])


def test_quality_statistics_recomputed_from_per_seed_values(quick):
    """Survival counts, the survivors' statistics and the paired ratios, each recomputed
    from the per-seed values and survival flags the JSON holds."""
    doc, stdout = quick
    q = doc["quality"]
    assert q["seeds"] == [1, 2, 3]
    keys = [c.key for c in bench_cases.quality_cases(quick=True)]
    assert list(q["cases"]) == keys
    assert q["runs"] == 3 * len(keys) * len(bench.QUALITY_CONTROLLERS)
    assert {c["plant"] for c in q["cases"].values()} == {"mismatched", "nominal"}
    for key, case in q["cases"].items():
        assert set(case["controllers"]) == set(bench.QUALITY_CONTROLLERS), key
        for c, v in case["controllers"].items():
            alive = v["survived_per_seed"]
            assert len(alive) == 3 and v["survival"]["survived"] == sum(alive)
            assert sum(v["survival"]["failures"].values()) == 3 - sum(alive)
            for k in bench.SCALAR_METRICS:
                got = [x for x, ok in zip(v["per_seed"][k], alive) if ok and x is not None]
                s = v["stats_survivors"][k]
                assert s["n"] == len(got), (key, c, k)
                if got:
                    assert close(s["mean"], float(np.mean(got)))
                    assert close(s["std"], float(np.std(got, ddof=1)) if len(got) > 1 else 0.0)
                    assert s["min"] == min(got) and s["max"] == max(got)
        lpv = case["controllers"]["lpv"]
        for peer in bench.PEERS:
            pv = case["controllers"][peer]
            both = [a and b for a, b in zip(lpv["survived_per_seed"], pv["survived_per_seed"])]
            assert case["ratios_lpv_to"][peer]["survival"]["both"] == sum(both)
            for k in bench.RATIO_METRICS:
                r = case["ratios_lpv_to"][peer][k]
                want = [None if (not ok or a is None or b is None or b == 0.0) else a / b
                        for a, b, ok in zip(lpv["per_seed"][k], pv["per_seed"][k], both)]
                assert all(close(x, y) for x, y in zip(r["per_seed"], want)), (key, peer, k)
                ok = [x for x in want if x is not None]
                assert r["pairs"] == len(ok)
                assert close(r["median"], float(np.median(ok)) if ok else None)
        assert f"### {key}:" in stdout
    d = q["delay_survival"]
    assert list(d) == ["2"] and d["2"]["delays_ms"] == list(bench_cases.QUICK_DELAYS_MS)
    for v in d["2"]["controllers"].values():
        assert [r["delay_ms"] for r in v["per_delay"]] == d["2"]["delays_ms"]
        assert all(r["total"] == len(d["2"]["seeds"]) for r in v["per_delay"])


def test_targets_recomputed(quick):
    doc, _ = quick
    names = {t["target"] for t in doc["targets"]}
    assert "control_step_us p50 (lpv)" in names and "sustained loop rate" in names
    assert not any(t["target"].startswith("synth_s") for t in doc["targets"])     # skipped
    paper = [k for k, c in doc["quality"]["cases"].items() if c["source"] in ("1", "2", "3")]
    assert sum(1 for t in doc["targets"] if "ise_pos_m2s" in t["target"]) == 3 * len(paper)
    for t in doc["targets"]:
        value = bench._dig(doc, tuple(t["figure"].split(".")))
        assert close(t["value"], value), t["target"]
        if value is None:
            continue
        ok = {"<=": value <= t["limit"], "<": value < t["limit"],
              ">=": value >= t["limit"]}[t["op"]]
        assert t["pass"] is ok, t["target"]
        assert close(t["ratio_to_limit"], value / t["limit"])


# ---------------------------------------------------------------- helpers and bad input


def test_paired_ratios_and_spread():
    assert bench.paired_ratios([1.0, 2.0, None, 3.0], [2.0, 0.0, 1.0, None]) == \
        [0.5, None, None, None]
    s = bench.spread([1.0, None, 3.0])
    assert (s["n"], s["n_none"], s["mean"], s["min"], s["max"]) == (2, 1, 2.0, 1.0, 3.0)
    assert close(s["std"], math.sqrt(2.0))
    assert bench.spread([None])["mean"] is None
    p = bench.percentiles(range(101))
    assert (p["p50"], p["p99"], p["n"]) == (50.0, 99.0, 101)


@pytest.mark.parametrize("value, op, limit, ok", [
    (100.0, "<=", 100.0, True), (100.5, "<=", 100.0, False), (1.0, "<", 1.0, False),
    (0.99, "<", 1.0, True), (500.0, ">=", 500.0, True), (499.0, ">=", 500.0, False)])
def test_check_target_boundaries(value, op, limit, ok):
    r = bench.check_target(value, op, limit)
    assert r["pass"] is ok and close(r["diff"], value - limit)


def test_failed_write_keeps_the_results_and_the_earlier_file(tmp_path):
    doc = {"a": 1.5, "b": [float("nan"), np.float64(2.0)]}
    folder = tmp_path / "results"
    folder.mkdir()                       # the target is a folder: the rename must fail
    with pytest.raises(bench.ConfigError) as exc:
        bench.write_json(folder, doc)
    kept = str(exc.value).rsplit("the results are in ", 1)[1]
    try:
        assert json.loads(open(kept).read()) == {"a": 1.5, "b": [None, 2.0]}
    finally:
        import os
        os.unlink(kept)
    earlier = tmp_path / "bench.json"
    earlier.write_text('{"old": true}\n')
    bench.write_json(earlier, doc)
    assert json.loads(earlier.read_text())["a"] == 1.5
    assert not list(tmp_path.glob(".bench.json.*"))


@pytest.mark.parametrize("args, needle", [
    (["--only", "nope"], "unknown stage"),
    (["--quick", "--only", "synth"], "nothing left"),
    (["--jobs", "0"], "--jobs"),
    (["--seeds", "0"], "--seeds"),
])
def test_bad_options_one_line(tmp_path, args, needle):
    res = lpvftc("bench", "--json", str(tmp_path / "b.json"), *args)
    assert res.returncode == 2 and "Traceback" not in res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("lpvftc bench:") and needle in lines[0]
    assert not (tmp_path / "b.json").exists()


def test_missing_json_folder_refused_before_running(tmp_path):
    target = tmp_path / "nowhere" / "b.json"
    res = lpvftc("bench", "--quick", "--json", str(target))
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert "does not exist" in res.stderr and str(target) in res.stderr
    assert "bench control_step" not in res.stderr          # nothing ran


def test_failed_stage_is_recorded_and_the_others_kept(tmp_path):
    """A stage that fails (here replay of a file that is no log) is an error entry in
    the JSON, one line on stderr and exit status 1; the stages before it keep their
    figures."""
    bad = tmp_path / "bad.tlog"
    bad.write_bytes(b"not a log at all\n" * 10)
    out = tmp_path / "b.json"
    res = lpvftc("bench", "--only", "sim_rtf,replay", "--quick", "--tlog", str(bad),
                 "--json", str(out), timeout=600)
    assert res.returncode == 1, res.stderr[-2000:]
    assert "Traceback" not in res.stderr
    assert sum("stage replay failed" in ln for ln in res.stderr.splitlines()) == 1
    doc = json.loads(out.read_text())
    assert doc["failed_stages"] == ["replay"] and "error" in doc["replay_rate"]
    assert str(bad.name) in doc["replay_rate"]["error"]
    assert set(doc["sim_rtf"]["controllers"]) == set(bench.QUALITY_CONTROLLERS)
    t = [t for t in doc["targets"] if t["target"] == "replay_rate 100 Hz tlog"]
    assert t and t[0]["value"] is None and t[0]["pass"] is None
    assert "## replay_rate: FAILED" in res.stdout


# ---------------------------------------------------------------- references


def test_echo_sends_every_datagram_back_unchanged():
    import socket as socketlib
    from sitl.tools.bench.loop import BenchVehicle, EchoProcess
    veh = BenchVehicle()
    echo = EchoProcess(veh)
    try:
        sent = [bytes([i]) * (1 + 37 * i) for i in range(20)]
        veh.sock.setblocking(True)
        veh.sock.settimeout(WALL_S)
        got = []
        for buf in sent:
            veh.sock.sendto(buf, veh.peer)
            data, addr = veh.sock.recvfrom(65535)
            got.append(data)
            assert addr == veh.peer
        assert got == sent
    except socketlib.timeout:
        pytest.fail("the echo did not answer")
    finally:
        echo.stop()
        veh.close()
    assert echo.proc.returncode is not None


def test_library_parse_counts_every_message_of_an_mcap_and_a_tlog(tmp_path):
    # Given logs written here with a known number of messages, the reference parse
    # (mcap's reader, pymavlink's tlog reader) counts each one once.
    import struct
    from pymavlink.dialects.v20 import common as mavlink2
    from companion.logs.mcaplog import McapLog
    from sitl.tools.bench.replay import library_parse
    mcap_path = tmp_path / "few.mcap"
    log = McapLog(mcap_path, profile="lpvftc-test")
    for k in range(37):
        log.log("/a" if k % 3 else "/b", k * 0.01, {"t_s": k * 0.01, "k": k})
    log.close()
    assert library_parse(mcap_path)["messages"] == 37
    tx = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    tlog = tmp_path / "few.tlog"
    with tlog.open("wb") as f:
        for k in range(29):
            msg = (tx.attitude_encode(10 * k, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0) if k % 2
                   else tx.heartbeat_encode(2, 0, 0, 0, 4))
            f.write(struct.pack(">Q", 1_700_000_000_000_000 + 10_000 * k) + msg.pack(tx))
    res = library_parse(tlog)
    assert res["messages"] == 29 and res["wall_s"] > 0

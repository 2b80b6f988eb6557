"""What `lpvftc bench` writes: the machine, the targets judged, the markdown tables and
the JSON file. The targets are those of issue 6 (`TARGETS`), and lpv against the peers
on ise_pos_m2s in the paper's scenarios (median over the seeds where both survived).

`python -m sitl.tools.bench.regen BENCH.json` prints the markdown of a written JSON
again (as `lpvftc bench` printed it), for BENCHMARKS.md.
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import platform
import subprocess
import tempfile
from importlib import metadata
from pathlib import Path

import numpy as np

from companion.core.config import ConfigError

from .common import ROOT, fmt as _f, md_table as _table
from .quality_report import report_quality
from .step import PARTS

# Targets: (name, JSON path, op, limit, unit)
TARGETS = (
    ("control_step_us p50 (lpv)", ("control_step_us", "controllers", "lpv", "p50"), "<=",
     100.0, "us"),
    ("control_step_us p99 (lpv)", ("control_step_us", "controllers", "lpv", "p99"), "<=",
     500.0, "us"),
    ("sustained loop rate", ("loop_latency_us", "max_sustained_hz"), ">=", 500.0, "Hz"),
    ("sim_rtf (lpv)", ("sim_rtf", "controllers", "lpv", "median"), ">=", 50.0, "x"),
    ("sim_rtf (baseline)", ("sim_rtf", "controllers", "baseline", "median"), ">=", 50.0,
     "x"),
    ("lockstep_rtf (lpv)", ("lockstep_rtf", "controllers", "lpv", "rtf"), ">=", 10.0, "x"),
    ("synth_s scenario 2 paper", ("synth_s", "scenario2", "paper", "wall_s"), "<=", 10.0,
     "s"),
    ("synth_s scenario 2 common", ("synth_s", "scenario2", "common", "wall_s"), "<=", 10.0,
     "s"),
    # reading and estimating in one process (replay's summary.json samples_per_s)
    ("replay_rate 100 Hz tlog", ("replay_rate", "tlog_100hz", "samples_per_s"), ">=",
     10000.0, "samples/s"),
    ("replay_rate 100 Hz companion MCAP", ("replay_rate", "companion_mcap_long",
                                           "samples_per_s"), ">=", 10000.0, "samples/s"),
)
ORACLE_RATIO_MAX = 1.25          # lpv within 25 % of the oracle on ise_pos_m2s
PAPER_SOURCES = ("1", "2", "3")  # quality cases of the paper's scenarios (both plants)


def check_target(value, op: str, limit: float) -> dict:
    """pass/miss of value `op` limit, and by how much (value / limit, value - limit)."""
    if value is None:
        return {"value": None, "pass": None, "ratio_to_limit": None, "diff": None}
    ok = value <= limit if op == "<=" else (value < limit if op == "<" else value >= limit)
    return {"value": value, "pass": bool(ok), "ratio_to_limit": value / limit,
            "diff": value - limit}


def _dig(doc: dict, path: tuple):
    for key in path:
        if not isinstance(doc, dict) or key not in doc:
            return None
        doc = doc[key]
    return doc


def evaluate_targets(doc: dict) -> list[dict]:
    """Every target whose stage ran, checked against the figures of `doc`."""
    rows = []
    for name, path, op, limit, unit in TARGETS:
        if path[0] not in doc:
            continue
        rows.append({"target": name, "figure": ".".join(path), "op": op, "limit": limit,
                     "unit": unit, **check_target(_dig(doc, path), op, limit)})
    for key, case in (_dig(doc, ("quality", "cases")) or {}).items():
        if case["source"] not in PAPER_SOURCES:
            continue                            # the targets are the paper's scenarios
        for peer, op, limit in (("baseline", "<", 1.0), ("voltage-comp", "<", 1.0),
                                ("oracle", "<=", ORACLE_RATIO_MAX)):
            if peer not in case["ratios_lpv_to"]:
                continue                            # a peer the stage did not fly
            r = case["ratios_lpv_to"][peer]["ise_pos_m2s"]
            rows.append({"target": f"{key}: lpv/{peer} ise_pos_m2s (median over seeds both "
                                   "survived)",
                         "figure": f"quality.cases.{key}.ratios_lpv_to.{peer}.ise_pos_m2s"
                                   ".median", "op": op, "limit": limit, "unit": "ratio",
                         **check_target(r["median"], op, limit)})
    return rows


# --------------------------------------------------------------------------- machine


def _version(dist: str):
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def _git(*args) -> str | None:
    try:
        res = subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True,
                             timeout=30)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return res.stdout.strip() if res.returncode == 0 else None


def machine() -> dict:
    cpu = platform.processor() or None
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    status = _git("status", "--porcelain", "--untracked-files=no")
    return {"cpu_model": cpu, "cores": os.cpu_count(),
            "cores_usable": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
            else os.cpu_count(),
            "platform": platform.platform(), "python": platform.python_version(),
            "numpy": np.__version__,
            **{dist: _version(dist) for dist in ("scipy", "pymavlink", "mcap", "cvxpy", "osqp")},
            "git_commit": _git("rev-parse", "HEAD"),
            "git_dirty": None if status is None else bool(status),
            "load_avg_start": list(os.getloadavg()) if hasattr(os, "getloadavg") else None}


# --------------------------------------------------------------------------- report


def _ok(doc: dict, key: str):
    """A stage's figures, or None when it did not run or failed."""
    v = doc.get(key)
    return None if not isinstance(v, dict) or "error" in v else v


def _header(doc: dict) -> list[str]:
    mc = doc["machine"]
    return [f"# lpvftc bench{' --quick' if doc['quick'] else ''}", "",
            f"{mc['cpu_model']}, {mc['cores']} cores; Python {mc['python']}, numpy "
            f"{mc['numpy']}; commit {(mc['git_commit'] or '?')[:10]}"
            f"{' (dirty)' if mc['git_dirty'] else ''}; load average at start "
            f"{', '.join(f'{x:.2f}' for x in mc['load_avg_start'] or [])}", "",
            "Every speed figure also as a ratio to a reference timed in the same run, "
            "alternated with it (absolute figures differ 2-3x between machines).", ""]


def _report_step(cs: dict) -> list[str]:
    out = [f"## control_step_us (scenario {cs['scenario']}, closed loop, seeds "
           f"{cs['seeds'][0]}-{cs['seeds'][-1]}; reference: baseline's step)", ""]
    ref = cs["controllers"]["baseline"]
    rows = [[c, s["n"], s["p50"], s["p99"], s["max"], 100 * s["fraction_of_period_p50"],
             100 * s["fraction_of_period_p99"], s["p50"] / ref["p50"], s["p99"] / ref["p99"]]
            for c, s in cs["controllers"].items()]
    out += _table(["controller", "steps", "p50 us", "p99 us", "max us", "p50 % of 10 ms",
                   "p99 % of 10 ms", "p50 / baseline p50", "p99 / baseline p99"], rows)
    parts = cs["parts"]
    names = list(PARTS) + ["estimation_part"]
    rows = [[p, parts[p].get("n", "-"), parts[p].get("p50"), parts[p].get("p99"),
             parts[p].get("p99_best_of_passes"), parts[p].get("ratio_p50_to_baseline_step_p50"),
             parts[p].get("via", parts[p].get("skipped", ""))] for p in names if p in parts]
    rep = cs["controllers"]["lpv"].get("replayed")
    if rep:
        rows.append(["whole step (lpv)", rep["n"], rep["p50"], rep["p99"],
                     rep.get("p99_best_of_passes"), rep["p50"] / ref["p50"], rep["via"]])
    rows.append(["sum of the five part p50", "", parts["sum_of_p50"], "", "", "", ""])
    out += [f"Parts alone (lpv), re-timed in passes on the inputs they got in the closed "
            f"loop (seed {parts['recorded_from']['seed']}); best of passes: the p99 over "
            "inputs of each input's fastest pass (preemption removed):", ""]
    out += _table(["part", "calls", "p50 us", "p99 us", "p99 best of passes us",
                   "p50 / baseline step p50", "timed"], rows)
    slow = (rep or {}).get("slowest_inputs") or []
    if slow:
        sat = [r for r in slow if r["saturated"]]
        out += ["Slowest steps in their fastest pass: "
                + ", ".join(f"t = {_f(r['t_s'])} s {_f(r['best_us'])} us"
                            + (" (saturated)" if r["saturated"] else "") for r in slow[:8])
                + f"; {len(sat)} of the {len(slow)} slowest saturated the allocation "
                f"({parts['allocation'].get('saturated_inputs')} saturated steps in all).", ""]
    return out


def _report_loop(ll: dict) -> list[str]:
    out = ["## loop_latency_us (loopback UDP, real companion process; reference: a bare "
           "UDP echo process)", ""]
    trials = list(ll["at_100hz"].items()) + [(f"(echo after {k})", r) for k, r
                                             in ll.get("echo_at_100hz", {}).items()]
    rows = [[k, r["samples"], r["latency_us"]["p50"], r["latency_us"]["p99"],
             r["latency_us"]["max"], r["late"], r["missing"], r.get("ratio_to_echo_p50", ""),
             r.get("ratio_to_echo_p99", "")] for k, r in trials]
    w = ll.get("companion_work_in_process_us")
    if w:
        rows.append(["(lpv work in process, no wake-up)", w["n"], w["p50"], w["p99"],
                     w["max"], "", "", "", ""])
    out += _table(["companion at 100 Hz", "samples", "p50 us", "p99 us", "max us", "late",
                   "missing", "p50 / echo p50", "p99 / echo p99"], rows)
    rows = [[r["rate_hz"], r["samples"], r["latency_us"]["p50"], r["latency_us"]["p99"],
             r["late"], r["missing"], r["sender_lag_us"]["p99"], r.get("sender_late"),
             "yes" if r["sustained"] else "no"] for r in ll["search"]]
    out += _table(["rate Hz", "samples", "p50 us", "p99 us", "late", "missing",
                   "sender lag p99 us", "sent late", "sustained"], rows)
    out += [f"Highest rate sustained: {_f(ll.get('max_sustained_hz'))} Hz (missed <= "
            f"{ll['miss_tolerance']:.1%} of samples; with no miss at all: "
            f"{_f(ll.get('max_hz_zero_misses'))} Hz).", ""]
    return out


def _report_rtf(sr: dict | None, lr: dict | None) -> list[str]:
    out = []
    if sr:
        out += [f"## sim_rtf (scenario {sr['scenario']} in process, plant at "
                f"{sr['physics_hz']} Hz, median of {sr['repeats']}; reference: the bare "
                "plant's RK4)", ""]
        out += _table(["controller", "rtf", "bare plant rtf", "rtf / bare plant rtf"],
                      [[c, v["median"], float(np.median(v["bare_plant_rtf"])),
                        v["ratio_to_bare_plant_median"]] for c, v in sr["controllers"].items()])
    if lr:
        out += ["## lockstep_rtf (UDP lockstep, two processes; reference: the bare plant's "
                "RK4)", ""]
        out += _table(["controller", "rtf", "rtf with process start", "lockstep timeouts",
                       "bare plant rtf", "rtf / bare plant rtf"],
                      [[c, v["rtf"], v["rtf_with_process_start"], v["lockstep_timeouts"],
                        v["bare_plant_rtf"], v["ratio_to_bare_plant"]]
                       for c, v in lr["controllers"].items()])
    return out


def _report_synth(sy: dict) -> list[str]:
    out = ["## synth_s (gains.synth.synthesize, wall)", ""]
    return out + _table(["design", "mode", "wall s", "controller solve s", "observer solve s"],
                        [[d, m, r.get("wall_s"), r.get("controller_solve_s"),
                          r.get("observer_solve_s")] for d, row in sy.items()
                         for m, r in row.items()])


def _report_replay(rp: dict) -> list[str]:
    out = ["## replay_rate (lpvftc replay, one process; reference: the library's parse of "
           "the same log)", ""]
    rows = []
    for k, v in rp.items():
        if "skipped" in v:
            rows.append([k, v["skipped"], None, None, None, None, None])
            continue
        lib = v["library_parse"]
        rows.append([k, v["samples"], v["duration_s"], v["samples_per_s"], v["realtime_x"],
                     float(np.median([x for x in lib["samples_per_s"] if x is not None])),
                     v["ratio_to_library_parse_median"]])
    return out + _table(["log", "samples", "log s", "samples/s", "x real time",
                         "library parse samples/s", "samples/s / library's"], rows)


def format_report(doc: dict) -> str:
    """The tables of a bench document, in markdown."""
    out = _header(doc)
    sections = ((("control_step_us",), _report_step), (("loop_latency_us",), _report_loop),
                (("sim_rtf", "lockstep_rtf"), None), (("synth_s",), _report_synth),
                (("replay_rate",), _report_replay), (("quality",), report_quality))
    for keys, fn in sections:
        if fn is None:
            out += _report_rtf(_ok(doc, keys[0]), _ok(doc, keys[1]))
        elif (v := _ok(doc, keys[0])):
            out += fn(v)
    for key, v in doc.items():
        if isinstance(v, dict) and "error" in v:
            out += [f"## {key}: FAILED", "", v["error"], ""]
    if doc.get("targets"):
        out += ["## targets", ""]
        out += _table(["target", "limit", "value", "result", "value / limit"],
                      [[t["target"], f"{t['op']} {_f(t['limit'])} {t['unit']}", t["value"],
                        "-" if t["pass"] is None else ("pass" if t["pass"] else "MISS"),
                        t["ratio_to_limit"]] for t in doc["targets"]])
    return "\n".join(out)


def _clean(v):
    """JSON-safe: numpy scalars to Python, non-finite floats to None."""
    if isinstance(v, dict):
        return {str(k): _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    if isinstance(v, np.ndarray):
        return _clean(v.tolist())
    if isinstance(v, (np.bool_, bool)):
        return bool(v)
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, (float, np.floating)):
        f = float(v)
        return f if math.isfinite(f) else None
    return v


def write_json(path: Path, doc: dict) -> None:
    """Write atomically (a temporary file beside it, then rename), so a failed write
    leaves any earlier file whole."""
    text = json.dumps(_clean(doc), indent=1) + "\n"
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    except OSError as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        fd, keep = tempfile.mkstemp(prefix="lpvftc-bench-", suffix=".json")
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        raise ConfigError(f"--json {path}: cannot write ({exc.strerror or exc}); "
                          f"the results are in {keep}") from None


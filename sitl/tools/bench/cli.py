"""The command line of `lpvftc bench`: options, the stages run in order, main.

Bad options are one-line ConfigErrors before anything runs (exit status 2 through
companion.cli); a stage that fails is an {"error": ...} entry, the others still run.
"""
from __future__ import annotations

import argparse
import math
import os
import subprocess
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

from companion.core.config import ConfigError

from .common import DEFAULT_TLOG, STAGES, say
from .loop import bench_loop_latency
from .quality import bench_quality
from .replay import REPLAY_REPEATS, bench_replay, replay_logs
from .report import _dig, evaluate_targets, format_report, machine, write_json
from .sim import bench_lockstep_rtf, bench_sim_rtf
from .step import bench_control_step
from .synth import bench_synth

DESCRIPTION = ("measure hot-path speed and flight quality against the peers, every speed "
               "figure also as a ratio to a reference timed in the same run")


class _ArgParser(argparse.ArgumentParser):
    def error(self, message):
        raise ConfigError(message)


def build_parser() -> argparse.ArgumentParser:
    ap = _ArgParser(prog="lpvftc bench", description=DESCRIPTION)
    ap.add_argument("--json", type=Path, required=True, metavar="FILE",
                    help="write every figure here (JSON)")
    ap.add_argument("--quick", action="store_true",
                    help="reduced: fewer steps and samples, 3 seeds, fewer quality cases and "
                         "delays, no synthesis")
    ap.add_argument("--only", default=None,
                    help=f"comma-separated stages out of {', '.join(STAGES)}")
    ap.add_argument("--seeds", type=int, default=None,
                    help="quality seeds per case (default 20, 3 with --quick)")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1,
                    help="processes for the quality campaign (default: all cores)")
    ap.add_argument("--tlog", type=Path, default=DEFAULT_TLOG,
                    help="MAVLink tlog for replay_rate (default ../shared/data/"
                         "dronekit-flight.tlog)")
    ap.add_argument("--miss-tolerance", type=float, default=0.001,
                    help="loop rate: fraction of samples allowed to miss their deadline")
    return ap


def parse_options(argv: list[str]) -> argparse.Namespace:
    """The options, checked; `stages` (a tuple) and `seeds` with their defaults filled."""
    a = build_parser().parse_args(argv)
    stages = STAGES if a.only is None else tuple(s.strip() for s in a.only.split(",")
                                                 if s.strip())
    bad = [s for s in stages if s not in STAGES]
    if bad or not stages:
        raise ConfigError(f"--only: unknown stage '{bad[0] if bad else a.only}' (choose from "
                          f"{', '.join(STAGES)})")
    if a.quick:
        stages = tuple(s for s in stages if s != "synth")
        if not stages:
            raise ConfigError("--quick skips the synthesis: nothing left to run")
    a.stages = stages
    a.seeds = a.seeds if a.seeds is not None else (3 if a.quick else 20)
    if not 1 <= a.seeds <= 1000:
        raise ConfigError(f"--seeds {a.seeds} is out of range [1, 1000]")
    if not 1 <= a.jobs <= 256:
        raise ConfigError(f"--jobs {a.jobs} is out of range [1, 256]")
    if not (math.isfinite(a.miss_tolerance) and 0.0 <= a.miss_tolerance < 0.5):
        raise ConfigError(f"--miss-tolerance {a.miss_tolerance} is out of range [0, 0.5)")
    target = a.json
    if target.is_dir():
        raise ConfigError(f"--json {target}: is a folder")
    parent = target.parent if str(target.parent) else Path(".")
    if not parent.is_dir():
        raise ConfigError(f"--json {target}: folder {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise ConfigError(f"--json {target}: folder {parent} is not writable")
    return a


def _run_stages(opt: argparse.Namespace, doc: dict, workdir: Path) -> list[str]:
    """Run the chosen stages into `doc`; a stage that fails (a process that does not
    start, a run that fails) is recorded as {"error": ...} and the others still run.
    Returns the names of the failed stages."""
    steps = [1] if opt.quick else [1, 2, 3, 4]

    def replay():
        comp = _dig(doc, ("lockstep_rtf", "controllers", "lpv", "companion_log"))
        sitl = _dig(doc, ("lockstep_rtf", "controllers", "lpv", "sitl_log"))
        logs = replay_logs(opt.tlog, comp and Path(comp), sitl and Path(sitl), opt.quick,
                           workdir)
        return bench_replay(logs, 1 if opt.quick else REPLAY_REPEATS, workdir)

    table = (
        ("control_step", "control_step_us",
         lambda: bench_control_step(steps, 6000 if opt.quick else 10000)),
        ("loop_latency", "loop_latency_us",
         lambda: bench_loop_latency(opt.quick, workdir, opt.miss_tolerance)),
        ("sim_rtf", "sim_rtf", lambda: bench_sim_rtf(1 if opt.quick else 3)),
        ("lockstep_rtf", "lockstep_rtf",
         lambda: bench_lockstep_rtf(["lpv"] if opt.quick else ["lpv", "baseline"], workdir)),
        ("synth", "synth_s", bench_synth),
        ("replay", "replay_rate", replay),
        ("quality", "quality", lambda: bench_quality(opt.seeds, opt.jobs, opt.quick)),
    )
    failed = []
    for stage, key, run in table:
        if stage not in opt.stages:
            continue
        try:
            doc[key] = run()
        except (RuntimeError, OSError, subprocess.SubprocessError, ConfigError) as exc:
            text = " ".join(str(exc).split())[:300] or type(exc).__name__
            doc[key] = {"error": text}
            failed.append(stage)
            say(f"stage {stage} failed: {text}")
    for v in (_dig(doc, ("lockstep_rtf", "controllers")) or {}).values():
        for key in ("companion_log", "sitl_log"):
            if isinstance(v, dict) and key in v:
                v[key] = Path(v[key]).name                        # in the temporary folder
    return failed


def main(argv: list[str]) -> int:
    """0: every stage ran (targets missed or not); 1: a stage failed (its error is in
    the JSON, the other stages' figures too); 2: bad options."""
    opt = parse_options(argv)
    t0 = time.perf_counter()
    doc = {"format": "lpvftc-bench/1", "quick": opt.quick,
           "command": " ".join(["lpvftc", "bench", *argv]),
           "started_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
           "stages": list(opt.stages), "machine": machine()}
    say(f"stages {', '.join(opt.stages)}{' (quick)' if opt.quick else ''}")
    try:
        with tempfile.TemporaryDirectory(prefix="lpvftc-bench-") as tmp:
            failed = _run_stages(opt, doc, Path(tmp))
    except KeyboardInterrupt:
        doc["interrupted"] = True
        write_json(opt.json, doc)
        say(f"interrupted: the stages done so far are in {opt.json}")
        raise
    doc["failed_stages"] = failed
    doc["targets"] = evaluate_targets(doc)
    doc["wall_s"] = time.perf_counter() - t0
    doc["machine"]["load_avg_end"] = list(os.getloadavg()) if hasattr(os, "getloadavg") \
        else None
    print(format_report(doc))
    write_json(opt.json, doc)
    met = sum(1 for t in doc["targets"] if t["pass"] is True)
    missed = sum(1 for t in doc["targets"] if t["pass"] is False)
    say(f"wrote {opt.json} in {doc['wall_s']:.0f} s; {met} targets met, {missed} missed"
        + (f"; failed stages: {', '.join(failed)}" if failed else ""))
    return 1 if failed else 0

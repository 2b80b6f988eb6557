"""Stage replay: samples per second of `lpvftc replay` (reading and estimating in one
process, its summary.json samples_per_s), on a 100 Hz log of this project's MCAP and a
100 Hz tlog alike; the target is >= 10,000 samples/s on both.

Logs: the real tlog in ../shared/data; the companion MCAP of the lockstep run (30 s) and
of a 300 s lockstep flight flown for it (60 s with --quick); a 100 Hz ground-station
tlog of the 30 s flight (sitl.tools.tlog_export, repeated to 300 s, 60 s with --quick).

Reference: the library's own parse of the same log, timed in this process right after
each replay run: for a tlog `pymavlink.mavutil.mavlink_connection(tlog)` and a
recv_match loop over every message; for an MCAP `mcap.reader.make_reader(f)` and
iter_messages over every message (undecoded). ratio_to_library_parse = replay's
samples_per_s / (samples / the parse's wall): how much of the library's bare reading
speed replay keeps while it also assembles and estimates (over 1 is possible: replay
reads only the topics or messages it uses).
"""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from companion.core.config import DEFAULT_AIRFRAME, DEFAULT_CONTROLLER

from .common import (GAINS_DIR, ROOT, STEP_SCENARIO, Progress, median_ratio,
                     paired_ratios)

LONG_FLIGHT_S = 300.0           # the long companion flight of replay_rate (60 s --quick)
REPLAY_REPEATS = 5              # runs of each replay (one with --quick); the median counts


def _replay_once(log: Path, out: Path) -> dict:
    res = subprocess.run([sys.executable, "-m", "companion.cli", "replay", str(log), "--out",
                          str(out), "--no-plot"], cwd=ROOT, capture_output=True, text=True,
                         timeout=900)
    if res.returncode != 0:
        raise RuntimeError(f"lpvftc replay {log.name} failed: {res.stderr.strip()[-300:]}")
    summary = json.loads((out / "summary.json").read_text())
    return {"samples": summary["samples"], "samples_per_s": summary["samples_per_s"],
            "duration_s": summary["duration_s"], "replay_wall_s": summary["replay_wall_s"]}


def library_parse(log: Path) -> dict:
    """Messages and wall s of the library's own parse of every message of `log`."""
    t0 = time.perf_counter()
    n = 0
    if log.suffix.lower() == ".mcap":
        from mcap.reader import make_reader
        with log.open("rb") as f:
            for _ in make_reader(f).iter_messages():
                n += 1
        how = "mcap.reader.make_reader(f).iter_messages()"
    else:
        os.environ.setdefault("MAVLINK20", "1")
        from pymavlink import mavutil
        mavutil.set_dialect("common")
        conn = mavutil.mavlink_connection(str(log))
        try:
            while conn.recv_match() is not None:
                n += 1
        finally:
            conn.close()
        how = "pymavlink.mavutil.mavlink_connection(tlog) + recv_match()"
    return {"messages": n, "wall_s": time.perf_counter() - t0, "how": how}


def _fly_lpv(workdir: Path, name: str, duration_s: float | None) -> tuple[Path, Path]:
    """(companion MCAP, SITL MCAP) of an lpv lockstep flight of scenario STEP_SCENARIO,
    its duration changed to duration_s (a copy of its TOML) unless None."""
    from sitl.sim.scenario_config import SCENARIO_DIR, load_scenario
    from sitl.sim.udp_run import run_udp
    d = workdir / name
    d.mkdir(exist_ok=True)
    arg = str(STEP_SCENARIO)
    if duration_s is not None:
        text = (SCENARIO_DIR / f"scenario{STEP_SCENARIO}.toml").read_text()
        text, n = re.subn(r"(?m)^duration_s\s*=.*$", f"duration_s = {duration_s!r}", text)
        if n != 1:
            raise RuntimeError("the scenario file has no single duration_s line")
        arg = str(d / f"scenario{STEP_SCENARIO}_{duration_s:g}s.toml")
        Path(arg).write_text(text)
    sc = load_scenario(Path(arg) if duration_s is not None else STEP_SCENARIO)
    _, info = run_udp(sc, arg, "lpv", 1, d, GAINS_DIR / sc.gains, DEFAULT_AIRFRAME,
                      DEFAULT_CONTROLLER)
    return d / info["companion_log"], d / info["sitl_log"]


def replay_logs(opt_tlog: Path, comp_log: Path | None, sitl_log: Path | None, quick: bool,
                workdir: Path) -> dict:
    """The logs replay_rate times: the real tlog; the companion's MCAP of the lockstep
    flight (30 s, flown here when the lockstep stage did not run) and of a long one
    flown here (scenario 2 lengthened to 300 s, 60 s with --quick: the rate once under
    way, where the 30 s log shows the fixed costs too); a 100 Hz ground-station tlog of
    the 30 s flight (sitl.tools.tlog_export, the flight repeated to 300 s, 60 s with
    --quick)."""
    from sitl.tools.tlog_export import export_tlog
    if comp_log is None or sitl_log is None:
        comp_log, sitl_log = _fly_lpv(workdir, "replay_flight", None)
    long_comp, _ = _fly_lpv(workdir, "replay_long_flight",
                            60.0 if quick else LONG_FLIGHT_S)
    tlog100 = workdir / "gcs_100hz.tlog"
    export_tlog(Path(sitl_log), tlog100, repeat=2 if quick else 10)
    return {"tlog": opt_tlog, "companion_mcap": Path(comp_log),
            "companion_mcap_long": long_comp, "tlog_100hz": tlog100}


def _bench_log(name: str, path: Path, repeats: int, workdir: Path, prog: Progress) -> dict:
    """Replay runs of one log, each followed by the library's parse of it."""
    runs, parses = [], []
    for r in range(repeats):
        runs.append(_replay_once(path, workdir / f"replay_{name}_{r}"))
        parses.append(library_parse(path))
        prog.step(name)
    rates = [x["samples_per_s"] for x in runs]
    n = runs[0]["samples"]
    ref_rates = [n / p["wall_s"] if p["wall_s"] > 0 else None for p in parses]
    dur = runs[0]["duration_s"]
    return {"log": path.name, "samples": n, "duration_s": dur,
            "samples_per_s": float(np.median(rates)), "runs": rates,
            "realtime_x": float(np.median([dur / x["replay_wall_s"] for x in runs])),
            "library_parse": {"how": parses[0]["how"], "messages": parses[0]["messages"],
                              "wall_s": [p["wall_s"] for p in parses],
                              "samples_per_s": ref_rates},
            "ratio_to_library_parse": paired_ratios(rates, ref_rates),
            "ratio_to_library_parse_median": median_ratio(rates, ref_rates),
            "how": "summary.json samples_per_s of lpvftc replay --no-plot (samples / wall "
                   "of reading and estimating, one process; median of runs); realtime_x = "
                   "log duration / that wall; reference: the library's parse of the same "
                   "log (messages per run in library_parse), timed after each run"}


def bench_replay(logs: dict, repeats: int, workdir: Path) -> dict:
    out = {}
    prog = Progress("replay", repeats * len(logs))
    for name, path in logs.items():
        if path is None or not Path(path).is_file():
            out[name] = {"skipped": f"{path} not found"}
            continue
        out[name] = _bench_log(name, Path(path), repeats, workdir, prog)
    return out

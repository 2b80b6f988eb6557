"""Stage quality: every case of cases.py (the paper's three on the mismatched and the
nominal plant, the fault library on the mismatched plant), seeds 1..N, every controller
of companion.core.controllers.ALL_CONTROLLERS, in process (sitl.sim.runner.run and
.metrics, as `lpvftc scenario`), over `jobs` processes; then the delay-survival grid.

Output (tables.py builds the tables): per case, per controller survival, statistics over
the surviving runs, per-event figures; lpv / peer ratios paired by seed over the seeds
where both survived; the oracle check. Per delay scenario, survival per delay.
No speed is judged here (the run walls are kept for information only).
"""
from __future__ import annotations

import contextlib
import multiprocessing
import time

import numpy as np

from sitl.sim import runner

from . import tables
from .cases import DELAY_SEEDS, QUICK_DELAY_SEEDS, Case, case_setup, delay_cases, \
    quality_cases
from .common import QUALITY_CONTROLLERS, Progress

PEERS = tuple(c for c in QUALITY_CONTROLLERS if c != tables.LEAD)   # lpv against each


def _quality_job(job: tuple) -> tuple:
    case, controller, seed = job
    sc, af, ctrl, gains = case_setup(case)
    t0 = time.perf_counter()
    log = runner.run(sc, controller, seed, af, ctrl, gains)
    wall = time.perf_counter() - t0
    return case, controller, seed, tables.run_values(runner.metrics(sc, log)), wall


def fly(work: list[tuple], jobs: int, label: str) -> list[tuple]:
    """Run every (case, controller, seed) of `work`, over `jobs` processes (fork)."""
    prog = Progress(label, len(work))
    results = []
    with (multiprocessing.get_context("fork").Pool(jobs) if jobs > 1
          else contextlib.nullcontext()) as pool:
        for r in (pool.imap_unordered(_quality_job, work) if pool else map(_quality_job, work)):
            results.append(r)
            prog.step(f"{r[0].key} {r[1]} seed {r[2]}")
    return results


def summarise_cases(results: list[tuple], cases: list[Case], controllers: list[str],
                    seeds: list[int]) -> dict:
    """Per case key: its plant, title and tables.case_summary, with the median run wall."""
    out = {}
    for case in cases:
        by = {(c, s): v for k, c, s, v, _ in results if k == case}
        walls = {c: [w for k, cc, _, _, w in results if k == case and cc == c]
                 for c in controllers}
        sc = case_setup(case)[0]
        summary = tables.case_summary(by, controllers, seeds)
        for c in controllers:
            summary["controllers"][c]["run_wall_s_median"] = float(np.median(walls[c]))
        out[case.key] = {"title": sc.title, "source": str(case.source),
                         "plant": "nominal" if case.nominal else "mismatched", **summary}
    return out


def summarise_delays(results: list[tuple], cases: list[Case], controllers: list[str],
                     seeds: list[int]) -> dict:
    """Per scenario number: tables.delay_summary over its delay cases."""
    out = {}
    for number in dict.fromkeys(c.source for c in cases):
        mine = [c for c in cases if c.source == number]
        by = {(c, k.delay_ms, s): v for k, c, s, v, _ in results if k in mine}
        out[str(number)] = {"title": case_setup(mine[0])[0].title,
                            "delays_ms": [k.delay_ms for k in mine], "seeds": list(seeds),
                            "controllers": tables.delay_summary(
                                by, controllers, [k.delay_ms for k in mine], seeds)}
    return out


def bench_quality(n_seeds: int, jobs: int, quick: bool = False) -> dict:
    controllers = list(QUALITY_CONTROLLERS)
    seeds = list(range(1, n_seeds + 1))
    cases = quality_cases(quick)
    d_cases = delay_cases(quick)
    d_seeds = list(range(1, (QUICK_DELAY_SEEDS if quick else DELAY_SEEDS) + 1))
    t0 = time.perf_counter()
    results = fly([(k, c, s) for k in cases for s in seeds for c in controllers], jobs,
                  "quality")
    wall_cases = time.perf_counter() - t0
    d_results = fly([(k, c, s) for k in d_cases for s in d_seeds for c in controllers], jobs,
                    "quality delay")
    return {"controllers": controllers, "lead": tables.LEAD, "peers": list(PEERS),
            "metrics": list(tables.SCALAR_METRICS),
            "ratio_metrics": list(tables.RATIO_METRICS),
            "event_metrics": list(tables.EVENT_METRICS),
            "seeds": seeds, "jobs": jobs, "runs": len(results),
            "wall_s": wall_cases, "delay_runs": len(d_results),
            "delay_wall_s": time.perf_counter() - t0 - wall_cases,
            "std": "sample standard deviation (ddof 1)",
            "statistics": "over the surviving runs only",
            "ratio": "lpv / peer on the same seed, over the seeds where both survived",
            "cases": summarise_cases(results, cases, controllers, seeds),
            "delay_survival": summarise_delays(d_results, d_cases, controllers, d_seeds)}

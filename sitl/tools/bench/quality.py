"""Stage quality: scenarios 1-3, seeds 1..N, baseline, voltage-comp, lpv and oracle in
process (sitl.sim.runner.metrics, as `lpvftc scenario`), over all cores: mean, std
(ddof 1), min, max per metric, and the ratio of lpv to each peer seed by seed.
No speed is judged here (the run walls are kept for information only)."""
from __future__ import annotations

import contextlib
import multiprocessing
import time

import numpy as np

from sitl.sim import runner

from .common import QUALITY_CONTROLLERS, Progress, paired_ratios, scenario_setup, spread

QUALITY_SCENARIOS = (1, 2, 3)
QUALITY_METRICS = ("z_max_dev_after_fault_m", "ise_pos_m2s", "z_final_err_m", "t_conv_s",
                   "detection_delay_s")
PEERS = tuple(c for c in QUALITY_CONTROLLERS if c != "lpv")     # lpv is compared with each


def _quality_job(job: tuple) -> tuple:
    number, controller, seed = job
    sc, af, ctrl, gains = scenario_setup(number)
    t0 = time.perf_counter()
    log = runner.run(sc, controller, seed, af, ctrl, gains)
    wall = time.perf_counter() - t0
    m = runner.metrics(sc, log)
    values = {k: m[k] for k in QUALITY_METRICS if k in m}
    values["t_conv_s"] = m["fdd"]["t_conv_s"]
    values["crashed"] = m["crashed"]
    return number, controller, seed, values, wall


def summarise_quality(results: list[tuple], seeds: list[int]) -> dict:
    """Per scenario: per controller the per-seed values (in the order of `seeds`) and
    their spread; the lpv/peer ratios seed by seed and their spread."""
    by = {(n, c, s): v for n, c, s, v, _ in results}
    walls = {}
    for n, c, _, _, w in results:
        walls.setdefault((n, c), []).append(w)
    out = {}
    for n in sorted({r[0] for r in results}):
        sc, _, _, _ = scenario_setup(n)
        ctrls = {}
        for c in QUALITY_CONTROLLERS:
            per_seed = {k: [by[(n, c, s)][k] for s in seeds] for k in QUALITY_METRICS}
            ctrls[c] = {"per_seed": per_seed,
                        "crashes": sum(1 for s in seeds if by[(n, c, s)]["crashed"]),
                        "stats": {k: spread(v) for k, v in per_seed.items()},
                        "run_wall_s_median": float(np.median(walls[(n, c)]))}
        ratios = {}
        for peer in PEERS:
            ratios[peer] = {}
            for k in QUALITY_METRICS:
                r = paired_ratios(ctrls["lpv"]["per_seed"][k], ctrls[peer]["per_seed"][k])
                ratios[peer][k] = {"per_seed": r, **spread(r),
                                   "lpv_lower_frac": (sum(1 for x in r if x is not None
                                                          and x < 1.0) / len(r))}
        out[str(n)] = {"title": sc.title, "seeds": list(seeds), "controllers": ctrls,
                       "ratios_lpv_to": ratios}
    return out


def bench_quality(n_seeds: int, jobs: int) -> dict:
    seeds = list(range(1, n_seeds + 1))
    work = [(n, c, s) for n in QUALITY_SCENARIOS for s in seeds for c in QUALITY_CONTROLLERS]
    prog = Progress("quality", len(work))
    results = []
    t0 = time.perf_counter()
    with (multiprocessing.get_context("fork").Pool(jobs) if jobs > 1
          else contextlib.nullcontext()) as pool:
        for r in (pool.imap_unordered(_quality_job, work) if pool else map(_quality_job, work)):
            results.append(r)
            prog.step(f"scenario {r[0]} {r[1]} seed {r[2]}")
    return {"controllers": list(QUALITY_CONTROLLERS), "metrics": list(QUALITY_METRICS),
            "seeds": seeds, "jobs": jobs, "runs": len(results),
            "wall_s": time.perf_counter() - t0, "std": "sample standard deviation (ddof 1)",
            "ratio": "lpv / peer on the same seed, then median and spread of the ratios",
            "scenarios": summarise_quality(results, seeds)}

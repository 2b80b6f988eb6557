"""The quality tables of `lpvftc bench`, from the values of each run. Pure.

A run's values (`run_values` of its metrics.json entry):
    failed (bool), failure (its name or None), t_fail_s, the SCALAR_METRICS, and
    events: [{t_s, kinds, detection_delay_s, settle_s, false_motors (a count)}].

Rules every table follows:
- survival first: survived / total and the failures counted by name;
- statistics of a metric over the surviving runs only (a failed run's ISE is held to
  the horizon, but it is still never ranked by it);
- ratios lpv / peer seed by seed, only over the seeds where both survived (`pairs`
  says how many), and the survival of each pair (both, only lpv, only the peer, neither);
- a metric that does not apply (None) is counted as n_none, not as a value.
"""
from __future__ import annotations

from collections import Counter

import numpy as np

from .common import ratio, spread

LEAD = "lpv"
SCALAR_METRICS = ("ise_pos_m2s", "z_max_dev_after_fault_m", "xy_max_dev_after_fault_m",
                  "z_final_err_m", "rms_est_err")
RATIO_METRICS = ("ise_pos_m2s", "z_max_dev_after_fault_m")
EVENT_METRICS = ("detection_delay_s", "settle_s", "false_motors")


def run_values(m: dict) -> dict:
    """What the tables keep of one run's metrics (the runner.metrics dict)."""
    failure = m["failure"]
    return {"failed": bool(m["failed"]),
            "failure": None if failure is None else failure["name"],
            "t_fail_s": None if failure is None else failure["t_s"],
            **{k: m[k] for k in SCALAR_METRICS},
            "events": [{"t_s": e["t_s"], "kinds": list(e["kinds"]),
                        "detection_delay_s": e["detection_delay_s"],
                        "settle_s": e["settle_s"], "false_motors": len(e["false_motors"])}
                       for e in m["events"]]}


def survival(runs: list[dict]) -> dict:
    """survived / total, the rate, and the failures by name (most frequent first)."""
    failed = Counter(v["failure"] for v in runs if v["failed"])
    n = sum(1 for v in runs if not v["failed"])
    return {"survived": n, "total": len(runs), "rate": n / len(runs) if runs else None,
            "failures": dict(failed.most_common())}


def event_stats(runs: list[dict]) -> list[dict]:
    """Per event of the schedule (the same for every seed of a case): its time and kinds,
    and the spread of each EVENT_METRICS over the given runs."""
    n_events = max((len(v["events"]) for v in runs), default=0)
    out = []
    for i in range(n_events):
        these = [v["events"][i] for v in runs if len(v["events"]) > i]
        out.append({"t_s": these[0]["t_s"], "kinds": these[0]["kinds"],
                    **{k: spread([e[k] for e in these]) for k in EVENT_METRICS}})
    return out


def controller_summary(runs: list[dict]) -> dict:
    """One controller on one case, its runs in seed order."""
    alive = [v for v in runs if not v["failed"]]
    return {"survival": survival(runs),
            "survived_per_seed": [not v["failed"] for v in runs],
            "failure_per_seed": [v["failure"] for v in runs],
            "per_seed": {k: [v[k] for v in runs] for k in SCALAR_METRICS},
            "stats_survivors": {k: spread([v[k] for v in alive]) for k in SCALAR_METRICS},
            "events_survivors": event_stats(alive)}


def pair_summary(lead: list[dict], peer: list[dict]) -> dict:
    """lpv against one peer, run i of each on the same seed: the survival of each pair,
    and per RATIO_METRICS the ratio seed by seed where both survived (None elsewhere)."""
    both = [not a["failed"] and not b["failed"] for a, b in zip(lead, peer)]
    out = {"survival": {
        "both": sum(both),
        "only_lpv": sum(1 for a, b in zip(lead, peer) if not a["failed"] and b["failed"]),
        "only_peer": sum(1 for a, b in zip(lead, peer) if a["failed"] and not b["failed"]),
        "neither": sum(1 for a, b in zip(lead, peer) if a["failed"] and b["failed"])}}
    for k in RATIO_METRICS:
        r = [ratio(a[k], b[k]) if ok else None for a, b, ok in zip(lead, peer, both)]
        got = [x for x in r if x is not None]
        s = spread(got)
        out[k] = {"per_seed": r, "pairs": len(got), "median": s["median"], "min": s["min"],
                  "max": s["max"], "mean": s["mean"],
                  "lpv_lower_frac": sum(1 for x in got if x < 1.0) / len(got) if got else None}
    return out


def oracle_check(lead: list[dict], oracle: list[dict]) -> dict:
    """oracle at least as good as lpv: it survives at least as often, and its median ISE
    over the seeds where both survived is no larger. pass None without such seeds."""
    pairs = [(a["ise_pos_m2s"], b["ise_pos_m2s"]) for a, b in zip(lead, oracle)
             if not a["failed"] and not b["failed"] and a["ise_pos_m2s"] is not None
             and b["ise_pos_m2s"] is not None]
    surv_l = sum(1 for v in lead if not v["failed"])
    surv_o = sum(1 for v in oracle if not v["failed"])
    med_l = float(np.median([a for a, _ in pairs])) if pairs else None
    med_o = float(np.median([b for _, b in pairs])) if pairs else None
    ok = None if not pairs else bool(surv_o >= surv_l and med_o <= med_l)
    return {"pass": ok, "pairs": len(pairs), "lpv_survived": surv_l,
            "oracle_survived": surv_o, "lpv_median_ise": med_l, "oracle_median_ise": med_o}


def case_summary(by: dict, controllers: list[str], seeds: list[int]) -> dict:
    """One case: `by[(controller, seed)]` the values of each run."""
    runs = {c: [by[(c, s)] for s in seeds] for c in controllers}
    out = {"seeds": list(seeds),
           "controllers": {c: controller_summary(runs[c]) for c in controllers}}
    if LEAD in runs:
        out["ratios_lpv_to"] = {p: pair_summary(runs[LEAD], runs[p])
                                for p in controllers if p != LEAD}
        if "oracle" in runs:
            out["oracle_check"] = oracle_check(runs[LEAD], runs["oracle"])
    return out


def delay_summary(by: dict, controllers: list[str], delays: list[float],
                  seeds: list[int]) -> dict:
    """One scenario over the delay grid: `by[(controller, delay_ms, seed)]` the values.
    Per controller, survived / total at each delay, and the largest delay of the grid
    up to which every seed survived (every smaller delay of the grid too; None when a
    seed fails at the smallest)."""
    out = {}
    for c in controllers:
        rows = [{"delay_ms": d, **survival([by[(c, d, s)] for s in seeds])} for d in delays]
        best = None
        for row in rows:
            if row["survived"] < row["total"]:
                break
            best = row["delay_ms"]
        out[c] = {"per_delay": rows, "max_delay_ms_every_seed": best}
    return out

"""The markdown of the quality stage (quality.py's JSON), survival first everywhere:
a summary over the cases, the oracle check, then per case its survival and statistics
over the surviving runs, the per-event figures, the lpv / peer pairs; then the
delay-survival table."""
from __future__ import annotations

from .common import fmt as _f, md_table as _table


def spread_cell(s: dict, middle: str = "median") -> str:
    """median [min, max] (or mean ± std [min, max]); "-" without values."""
    if s[middle] is None:
        return "-"
    std = f" ± {_f(s['std'], 2)}" if middle == "mean" else ""
    return f"{_f(s[middle])}{std} [{_f(s['min'])}, {_f(s['max'])}]"


def _seeds(seeds: list[int]) -> str:
    return f"seed {seeds[0]}" if len(seeds) == 1 else f"seeds {seeds[0]}-{seeds[-1]}"


def _surv(s: dict) -> str:
    return f"{s['survived']}/{s['total']}"


def _failures(s: dict) -> str:
    return ", ".join(f"{name} {n}" for name, n in s["failures"].items()) or "-"


def _summary(q: dict) -> list[str]:
    ctrls, peers = q["controllers"], q["peers"]
    out = ["Survival (survived / seeds) per case, and lpv / peer median ISE over the seeds "
           "where both survived (pairs in brackets):", ""]
    rows = []
    for key, case in q["cases"].items():
        rk = case["ratios_lpv_to"]
        rows.append([key, case["plant"]]
                    + [_surv(case["controllers"][c]["survival"]) for c in ctrls]
                    + [f"{_f(rk[p]['ise_pos_m2s']['median'])} ({rk[p]['ise_pos_m2s']['pairs']})"
                       for p in peers])
    out += _table(["case", "plant"] + ctrls + [f"ISE lpv/{p}" for p in peers], rows)
    out += ["Oracle at least as good as lpv (survives as often, median ISE over the seeds "
            "where both survived no larger):", ""]
    out += _table(["case", "lpv survived", "oracle survived", "pairs", "lpv median ISE",
                   "oracle median ISE", "check"],
                  [[key, o["lpv_survived"], o["oracle_survived"], o["pairs"],
                    o["lpv_median_ise"], o["oracle_median_ise"],
                    "-" if o["pass"] is None else ("pass" if o["pass"] else "FAIL")]
                   for key, o in ((k, c["oracle_check"]) for k, c in q["cases"].items())])
    return out


def _case(key: str, case: dict, q: dict) -> list[str]:
    metrics = q["metrics"]
    out = [f"### {key}: {case['title']} ({case['plant']} plant)", ""]
    out += _table(["controller", "survived", "failures"]
                  + [f"{k} (survivors)" for k in metrics],
                  [[c, _surv(v["survival"]), _failures(v["survival"])]
                   + [spread_cell(v["stats_survivors"][k], "mean") for k in metrics]
                   for c, v in case["controllers"].items()])
    rows = []
    for c, v in case["controllers"].items():
        for e in v["events_survivors"]:
            det = e["detection_delay_s"]
            rows.append([c, f"{_f(e['t_s'])} s {'+'.join(e['kinds'])}", spread_cell(det),
                         det["n_none"], spread_cell(e["settle_s"]), e["settle_s"]["n_none"],
                         e["false_motors"]["mean"], e["false_motors"]["max"]])
    if rows:
        out += ["Per event, over the surviving runs: median [min, max]; never: runs "
                "without a detection or a settled estimate:", ""]
        out += _table(["controller", "event", "detection delay s", "never detected",
                       "settle s", "never settled", "false motors mean", "false motors max"],
                      rows)
    out += ["lpv against each peer, seed by seed: survival of the pairs, and ratios over "
            "the seeds where both survived, median [min, max]:", ""]
    rmet = q["ratio_metrics"]
    out += _table(["pair", "both", "only lpv", "only peer", "neither"]
                  + [f"{k} ratio" for k in rmet] + ["pairs"],
                  [[f"lpv / {p}", r["survival"]["both"], r["survival"]["only_lpv"],
                    r["survival"]["only_peer"], r["survival"]["neither"]]
                   + [spread_cell(r[k]) for k in rmet] + [r[rmet[0]]["pairs"]]
                   for p, r in case["ratios_lpv_to"].items()])
    return out


def _delays(q: dict) -> list[str]:
    out = []
    for n, d in q["delay_survival"].items():
        out += [f"### delay survival, scenario {n}: {d['title']} (mismatched plant, "
                f"{_seeds(d['seeds'])}, survived / seeds per sample-to-actuation "
                "delay)", ""]
        out += _table(["controller"] + [f"{x:g} ms" for x in d["delays_ms"]]
                      + ["largest delay, every seed (ms)"],
                      [[c] + [_surv(r) for r in v["per_delay"]] + [v["max_delay_ms_every_seed"]]
                       for c, v in d["controllers"].items()])
    return out


def report_quality(q: dict) -> list[str]:
    out = [f"## quality (in process, {_seeds(q['seeds'])} paired by seed; "
           "statistics over the surviving runs only)", ""]
    out += _summary(q)
    for key, case in q["cases"].items():
        out += _case(key, case, q)
    return out + _delays(q)

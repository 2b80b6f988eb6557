"""The quality tables of `lpvftc bench` (sitl/tools/bench/tables.py, quality.py, cases.py,
quality_report.py) on synthetic metrics, where the right answer is known by
construction, and one tiny real run through the process pool.

What would fail if the tables were wrong: a failed run whose (held) ISE is the
smallest of all never enters the survivors' statistics nor a ratio; ratios are
paired by seed and only over the seeds where both survived; survival counts and
failure names add up; the oracle check turns on survival and on the median ISE.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from sitl.sim import runner, scenario_config
from sitl.tools.bench import cases, quality, tables
from sitl.tools.bench.quality_report import report_quality


def metrics(ise, zdev=0.1, failed=False, name="tip-over", events=None):
    """A runner.metrics-shaped dict with the keys the tables read."""
    return {"failed": failed, "crashed": failed,
            "failure": {"name": name, "t_s": 7.5} if failed else None,
            "ise_pos_m2s": ise, "z_max_dev_after_fault_m": zdev,
            "xy_max_dev_after_fault_m": 0.05, "z_final_err_m": None if failed else 0.01,
            "rms_est_err": 0.02,
            "events": events if events is not None else
            [{"t_s": 5.0, "kinds": ["fault"], "detection_delay_s": 0.2, "settle_s": 1.0,
              "false_motors": []}]}


def values(*args, **kw):
    return tables.run_values(metrics(*args, **kw))


def test_failed_run_never_in_survivor_statistics():
    # the failed run's ISE (0.001) is the smallest: ranking it would make it the best
    runs = [values(4.0), values(0.001, failed=True), values(2.0), values(3.0)]
    s = tables.controller_summary(runs)
    assert s["survival"] == {"survived": 3, "total": 4, "rate": 0.75,
                             "failures": {"tip-over": 1}}
    ise = s["stats_survivors"]["ise_pos_m2s"]
    assert ise["n"] == 3 and ise["min"] == 2.0 and ise["median"] == 3.0
    assert math.isclose(ise["mean"], 3.0) and math.isclose(ise["std"], 1.0)
    assert s["survived_per_seed"] == [True, False, True, True]
    assert s["per_seed"]["ise_pos_m2s"][1] == 0.001          # kept, for the record only
    assert s["events_survivors"][0]["detection_delay_s"]["n"] == 3


def test_failures_counted_by_name_most_frequent_first():
    runs = [values(1.0, failed=True, name="spin"), values(1.0, failed=True, name="forced landing"),
            values(1.0, failed=True, name="forced landing"), values(1.0)]
    s = tables.survival(runs)
    assert (s["survived"], s["total"]) == (1, 4)
    assert list(s["failures"].items()) == [("forced landing", 2), ("spin", 1)]
    assert sum(s["failures"].values()) == s["total"] - s["survived"]


def test_ratios_paired_by_seed_only_where_both_survived():
    lpv = [values(1.0, 0.2), values(1.0, failed=True), values(3.0, 0.3), values(0.5),
           values(2.0, failed=True)]
    peer = [values(2.0, 0.4), values(4.0), values(1.0, failed=True), values(1.0),
            values(9.0, failed=True)]
    p = tables.pair_summary(lpv, peer)
    assert p["survival"] == {"both": 2, "only_lpv": 1, "only_peer": 1, "neither": 1}
    r = p["ise_pos_m2s"]
    assert r["per_seed"] == [0.5, None, None, 0.5, None]
    assert r["pairs"] == 2 and r["median"] == 0.5 and r["lpv_lower_frac"] == 1.0
    z = p["z_max_dev_after_fault_m"]
    assert z["per_seed"] == [0.5, None, None, 1.0, None] and z["median"] == 0.75
    # pairing is by seed: the same values in another seed order give other ratios
    shuffled = tables.pair_summary(lpv, peer[::-1])
    assert shuffled["ise_pos_m2s"]["per_seed"] != r["per_seed"]


def test_ratio_against_zero_or_missing_is_not_a_pair():
    p = tables.pair_summary([values(1.0), values(None)], [values(0.0), values(2.0)])
    assert p["survival"]["both"] == 2
    assert p["ise_pos_m2s"]["pairs"] == 0 and p["ise_pos_m2s"]["median"] is None


@pytest.mark.parametrize("lpv_ise, oracle_ise, oracle_fails, ok", [
    ([2.0, 3.0, 4.0], [1.0, 3.0, 5.0], 0, True),       # equal medians: at least as good
    ([2.0, 3.0, 4.0], [2.5, 3.5, 4.5], 0, False),      # worse median
    ([2.0, 3.0, 4.0], [1.0, 1.0, 1.0], 1, False),      # better ISE, but fails more often
])
def test_oracle_check(lpv_ise, oracle_ise, oracle_fails, ok):
    lpv = [values(x) for x in lpv_ise]
    oracle = [values(x, failed=i < oracle_fails) for i, x in enumerate(oracle_ise)]
    c = tables.oracle_check(lpv, oracle)
    assert c["pass"] is ok
    assert c["pairs"] == 3 - oracle_fails
    assert c["oracle_survived"] == 3 - oracle_fails and c["lpv_survived"] == 3
    both = [i for i in range(3) if i >= oracle_fails]
    assert c["lpv_median_ise"] == float(np.median([lpv_ise[i] for i in both]))


def test_oracle_check_without_pairs_is_undecided():
    c = tables.oracle_check([values(1.0, failed=True)], [values(1.0)])
    assert c["pass"] is None and c["pairs"] == 0


def test_events_grouped_by_index_and_false_motors_counted():
    ev = lambda det, fm: [{"t_s": 5.0, "kinds": ["fault"], "detection_delay_s": 0.1,
                          "settle_s": 0.5, "false_motors": []},
                         {"t_s": 15.0, "kinds": ["fault", "payload"], "detection_delay_s": det,
                          "settle_s": None, "false_motors": fm}]
    runs = [values(1.0, events=ev(0.3, [2])), values(1.0, events=ev(None, [2, 4]))]
    e = tables.controller_summary(runs)["events_survivors"]
    assert [x["t_s"] for x in e] == [5.0, 15.0] and e[1]["kinds"] == ["fault", "payload"]
    assert e[1]["detection_delay_s"]["n"] == 1 and e[1]["detection_delay_s"]["n_none"] == 1
    assert e[1]["settle_s"]["n_none"] == 2
    assert e[1]["false_motors"]["mean"] == 1.5 and e[0]["false_motors"]["max"] == 0


def test_delay_survival_largest_delay_every_seed():
    delays, seeds = [0.0, 5.0, 10.0, 15.0], [1, 2]
    fails = {(5.0, 2), (15.0, 1)}            # seed 2 fails at 5 ms: the largest is 0 ms
    by = {("lpv", d, s): values(1.0, failed=(d, s) in fails) for d in delays for s in seeds}
    by.update({("oracle", d, s): values(1.0, failed=d >= 10.0) for d in delays for s in seeds})
    by.update({("baseline", d, s): values(1.0, failed=True) for d in delays for s in seeds})
    out = tables.delay_summary(by, ["lpv", "oracle", "baseline"], delays, seeds)
    assert [r["survived"] for r in out["lpv"]["per_delay"]] == [2, 1, 2, 1]
    assert out["lpv"]["max_delay_ms_every_seed"] == 0.0
    assert out["oracle"]["max_delay_ms_every_seed"] == 5.0
    assert out["baseline"]["max_delay_ms_every_seed"] is None


def test_case_summary_and_report_lead_with_survival():
    ctrls, seeds = ["baseline", "lpv", "oracle"], [1, 2, 3]
    by = {(c, s): values(float(s) * (0.5 if c == "lpv" else 1.0), failed=(c == "baseline"
                                                                         and s == 2))
          for c in ctrls for s in seeds}
    case = tables.case_summary(by, ctrls, seeds)
    assert set(case["ratios_lpv_to"]) == {"baseline", "oracle"}
    assert case["ratios_lpv_to"]["baseline"]["ise_pos_m2s"]["per_seed"] == [0.5, None, 0.5]
    assert case["oracle_check"]["pass"] is False             # lpv's ISE is half the oracle's
    q = {"controllers": ctrls, "peers": ["baseline", "oracle"], "seeds": seeds,
         "metrics": list(tables.SCALAR_METRICS), "ratio_metrics": list(tables.RATIO_METRICS),
         "cases": {"x": {"title": "t", "plant": "mismatched", **case}},
         "delay_survival": {"2": {"title": "t", "delays_ms": [0.0], "seeds": seeds,
                                  "controllers": tables.delay_summary(
                                      {(c, 0.0, s): by[(c, s)] for c in ctrls for s in seeds},
                                      ctrls, [0.0], seeds)}}}
    text = "\n".join(report_quality(q))
    assert "| x | mismatched | 2/3 | 3/3 | 3/3 |" in text
    assert "| baseline | 2/3 | tip-over 1 |" in text
    assert "| lpv / baseline | 2 | 1 | 0 | 0 |" in text
    assert "FAIL" in text


def test_cases_cover_the_library_and_both_plants():
    lib = sorted(p.stem for p in cases.LIBRARY_DIR.glob("*.toml"))
    full = cases.quality_cases(quick=False)
    keys = [c.key for c in full]
    assert len(set(keys)) == len(keys)
    assert {c.key for c in full if c.source in (1, 2, 3) and c.nominal} == \
        {"scenario1 nominal", "scenario2 nominal", "scenario3 nominal"}
    assert {c.key for c in full if c.source in (1, 2, 3) and not c.nominal} == \
        {"scenario1", "scenario2", "scenario3"}
    assert [c.key for c in full if isinstance(c.source, str)] == lib
    assert all(not c.nominal for c in full if isinstance(c.source, str))
    quick = cases.quality_cases(quick=True)
    assert set(quick) < set(full) and any(c.nominal for c in quick)
    d = cases.delay_cases(quick=False)
    assert [c.delay_ms for c in d if c.source == 2] == [5.0 * k for k in range(9)]
    assert {c.source for c in d} == {1, 2} and not any(c.nominal for c in d)


@pytest.fixture
def plant_interface(monkeypatch):
    """Until the mismatched plant (with_plant, the failure and event keys of metrics)
    is on this branch, a stand-in that flies the nominal plant and maps `crashed`;
    with it there, nothing is replaced."""
    if hasattr(scenario_config, "with_plant"):
        return
    monkeypatch.setattr(scenario_config, "with_plant",
                        lambda sc, nominal=None, delay_ms=None: sc, raising=False)
    real = runner.metrics

    def with_failure_keys(sc, log):
        m = real(sc, log)
        return {**m, "failed": m["crashed"], "events": [], "rms_est_err": None,
                "failure": {"name": m["crash_reason"], "t_s": float(log.t_s[-1])}
                if m["crashed"] else None}
    monkeypatch.setattr(runner, "metrics", with_failure_keys)


def test_tiny_real_run_through_the_pool(plant_interface):
    """1 case, 1 seed, 2 controllers over 2 processes: the pool's values are those of
    the same run flown here, and the summary counts them."""
    case = cases.paper_case(2, nominal=True)
    ctrls = ["lpv", "baseline"]
    res = quality.fly([(case, c, 1) for c in ctrls], 2, "test")
    assert sorted((r[1], r[2]) for r in res) == [("baseline", 1), ("lpv", 1)]
    sc, af, ctrl, gains = cases.case_setup(case)
    here = tables.run_values(runner.metrics(sc, runner.run(sc, "lpv", 1, af, ctrl, gains)))
    assert [r[3] for r in res if r[1] == "lpv"][0] == here
    out = quality.summarise_cases(res, [case], ctrls, [1])[case.key]
    assert out["plant"] == "nominal" and out["seeds"] == [1]
    for c in ctrls:
        surv = out["controllers"][c]["survival"]
        assert surv["total"] == 1 and surv["survived"] == (0 if [r[3] for r in res
                                                               if r[1] == c][0]["failed"] else 1)
    r = out["ratios_lpv_to"]["baseline"]["ise_pos_m2s"]
    assert r["pairs"] == out["ratios_lpv_to"]["baseline"]["survival"]["both"]


def test_regen_prints_the_report_of_a_json_and_refuses_a_bad_file(tmp_path, capsys):
    from sitl.tools.bench import regen, report
    by = {(c, s): values(1.0 + s) for c in ("lpv", "oracle") for s in (1, 2)}
    q = {"controllers": ["lpv", "oracle"], "peers": ["oracle"], "seeds": [1, 2],
         "metrics": list(tables.SCALAR_METRICS), "ratio_metrics": list(tables.RATIO_METRICS),
         "cases": {"scenario2": {"title": "t", "source": "2", "plant": "mismatched",
                                 **tables.case_summary(by, ["lpv", "oracle"], [1, 2])}},
         "delay_survival": {}}
    doc = {"quick": True, "machine": {"cpu_model": "x", "cores": 2, "python": "3", "numpy": "2",
                                      "git_commit": None, "git_dirty": None,
                                      "load_avg_start": None},
           "quality": q}
    doc["targets"] = report.evaluate_targets(doc)
    path = tmp_path / "b.json"
    report.write_json(path, doc)
    assert regen.main([str(path)]) == 0
    assert capsys.readouterr().out == report.format_report(doc) + "\n"
    assert [t["value"] for t in doc["targets"]] == [1.0]        # lpv/oracle, the only peer
    path.write_text("{}")
    assert regen.main([str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a bench JSON" in err[0]

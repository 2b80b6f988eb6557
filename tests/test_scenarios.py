"""The paper's three scenarios in process with the shipped gain files (seed 1):
the claims of issue 2 that a run can check. They are claims about the paper's setting,
so they fly the nominal plant (the controller's own model, `with_plant(sc, nominal=True)`)."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from companion.core.gainfile import load_gains
from sitl.sim import runner
from sitl.sim.scenario_config import load_scenario, with_plant
from conftest import ROOT

CONTROLLERS = ("baseline", "voltage-comp", "lpv", "oracle")


@pytest.fixture(scope="module")
def results(airframe_cfg, controller_cfg):
    out = {}
    for n in (1, 2, 3):
        sc = with_plant(load_scenario(n), nominal=True)
        gains = load_gains(ROOT / "gains" / sc.gains)
        out[n] = {c: runner.metrics(sc, runner.run(sc, c, 1, airframe_cfg, controller_cfg, gains))
                  for c in CONTROLLERS}
    return out


@pytest.mark.parametrize("n", [1, 2, 3])
def test_nothing_crashes(results, n):
    assert not any(r["crashed"] for r in results[n].values())


@pytest.mark.parametrize("n", [1, 2])
def test_lpv_dips_less_than_baseline(results, n):
    r = results[n]
    assert r["lpv"]["z_max_dev_after_fault_m"] < r["baseline"]["z_max_dev_after_fault_m"]


def test_lpv_tracks_the_takeoff_better_than_baseline(results):
    r = results[3]
    assert r["lpv"]["ise_pos_m2s"] < r["baseline"]["ise_pos_m2s"]
    assert r["lpv"]["ise_pos_m2s"] < r["voltage-comp"]["ise_pos_m2s"]


@pytest.mark.parametrize("n", [1, 2])
def test_fault_estimate_converges_within_2s_under_noise(results, n):
    t = results[n]["lpv"]["fdd"]["t_conv_s"]
    assert t is not None and t <= 2.0


@pytest.mark.parametrize("n", [1, 2, 3])
def test_no_false_detection_before_the_fault(results, n):
    d = results[n]["lpv"]["detection_delay_s"]
    assert d is None or d >= 0.0


def test_oracle_is_the_bound(results):
    # Given the truth at once, the oracle dips least in scenario 1. In scenario 2 (all
    # motors and the payload at once) it jumps at once to the faulted vertices' gain,
    # weaker at the wrench level than the healthy one lpv still blends from (README
    # Results): there it stays within a quarter of lpv's dip.
    r = results[1]
    assert r["oracle"]["z_max_dev_after_fault_m"] <= r["lpv"]["z_max_dev_after_fault_m"]
    r = results[2]
    assert r["oracle"]["z_max_dev_after_fault_m"] <= 1.25 * r["lpv"]["z_max_dev_after_fault_m"]


def test_scenario_command_writes_metrics(tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "companion.cli", "scenario", "1", "--controller",
           "baseline,lpv", "--seed", "3", "--out", str(out), "--no-plots"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["scenario"] == 1 and doc["seed"] == 3 and doc["transport"] == "inproc"
    assert set(doc["runs"]) == {"baseline", "lpv"}
    for r in doc["runs"].values():
        assert {"failed", "failure", "events", "rms_est_err", "crashed", "z_max_dev_after_fault_m", "xy_max_dev_after_fault_m", "ise_pos_m2s",
                "z_final_err_m", "pwm_sat_frac", "fdd"} <= set(r)
        assert {"true", "est_final", "t_conv_s"} <= set(r["fdd"])
    assert doc["runs"]["baseline"]["fdd"]["est_final"] is None
    assert doc["runs"]["baseline"]["rms_est_err"] is None
    assert doc["plant"] == {"nominal": False, "battery": "physics", "delay_ms": 5.0}
    assert len(doc["runs"]["lpv"]["fdd"]["est_final"]) == 4
    header = (out / "timeseries_lpv.csv").read_text().splitlines()[0]
    assert header.startswith("t_s,") and "l_hat_1" in header


def test_same_seed_same_metrics(airframe_cfg, controller_cfg):
    sc = load_scenario(2)
    gains = load_gains(ROOT / "gains" / sc.gains)
    a = runner.metrics(sc, runner.run(sc, "lpv", 7, airframe_cfg, controller_cfg, gains))
    b = runner.metrics(sc, runner.run(sc, "lpv", 7, airframe_cfg, controller_cfg, gains))
    c = runner.metrics(sc, runner.run(sc, "lpv", 8, airframe_cfg, controller_cfg, gains))
    assert a == b
    assert a["ise_pos_m2s"] != c["ise_pos_m2s"]

"""The design's [robustness] section (gains/synth.py, companion.core.certificate check 6):
least-norm vertex gains, and the sampled loop's delay margin with the motor lag, stated
in the gain file's "loop" section, required by the synthesis and rebuilt by
`lpvftc verify`."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from companion.core import certificate, margins, model
from companion.core.config import ConfigError, load_airframe, load_design
from companion.core.gainfile import load_gains
from gains import synth

DESIGN = """\
[[polytope.variable]]
name = "eff_12"
kind = "eff"
lo = 0.4
hi = 1.0
motors = [1, 2]

[design]
q_diag = [1.0, 1.0, 60.0, 0.5, 4.0, 1.0, 4.0, 1.0, 120.0, 10.0, 10.0, 0.5, 10.0, 0.5, 2.0, 0.2]
r_diag = [10.0, 10.0, 10.0, 10.0]
gamma = 1000.0
margin = 1e-6
nominal_mass_kg = 1.4

[observer]
decay_1_s = 2.0
max_eig_1_s = 40.0
measured = ["x", "y", "z", "phi", "theta", "psi"]
"""
ROBUST = """
[robustness]
gain_regularization = {reg}
motor_lag = {lag}
rotor_weight = 0.001
rate_hz = 100.0
delay_ms = 5.0
min_delay_margin_ms = {need}
"""


def _design(tmp_path: Path, name: str, reg=None, need=5.0, lag=False) -> Path:
    text = DESIGN if reg is None else DESIGN + ROBUST.format(reg=reg, need=need,
                                                              lag=str(lag).lower())
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def robust_file(tmp_path_factory):
    folder = tmp_path_factory.mktemp("robust")
    cfg = _design(folder, "robust", reg=0.01, need=10.0)
    assert synth.main(["--config", str(cfg), "--out", str(folder / "robust.json"),
                       "--mode", "common"]) == 0
    return folder / "robust.json"


def test_loop_section_states_margins_that_verify_rebuilds(robust_file):
    doc = json.loads(robust_file.read_text())
    loop = doc["loop"]
    assert loop["rate_hz"] == 100.0 and loop["min_delay_margin_ms"] == 10.0
    assert {r["gain"] for r in loop["gains"]} >= {"baseline"}
    assert len(loop["gains"]) == len(doc["vertices"]) + 1
    report = certificate.certify_file(robust_file)
    rows = {r.check: r for r in report.rows if r.section == "loop"}
    assert len(rows) == 2 and all(r.ok for r in rows.values()), rows
    # the stated margin is where the flown loop (lag, 100 Hz) loses stability
    af = load_airframe().airframe
    gs = load_gains(robust_file)
    for vx, K, row in zip(gs.vertices, gs.K, loop["gains"]):
        A, B, _ = model.augmented(af, vx.mass_kg, vx.eff, scaled=True)
        Al, Bl = margins.with_motor_lag(A, B, af.omega_m_rad_s)
        KL = np.hstack([K, np.zeros((4, 4))])
        d = row["delay_margin_ms"] / 1e3
        assert margins.spectral_radius(margins.closed_loop(Al, Bl, KL, 0.01, d - 2e-4)) < 1
        assert margins.spectral_radius(margins.closed_loop(Al, Bl, KL, 0.01, d + 2e-4)) > 1


def test_verify_fails_a_tampered_or_unmet_loop_section(robust_file, tmp_path):
    doc = json.loads(robust_file.read_text())
    def claim_more(loop):           # every stated margin raised: not what is rebuilt
        loop["worst_delay_margin_ms"] = 500.0
        for row in loop["gains"]:
            row["delay_margin_ms"] = 500.0

    def need_more(loop):            # a requirement the gains do not meet
        loop["min_delay_margin_ms"] = 500.0

    for change, failing in ((claim_more, "reproduces"), (need_more, "delay margin >=")):
        bad = json.loads(json.dumps(doc))
        change(bad["loop"])
        path = tmp_path / "bad.json"
        path.write_text(json.dumps(bad))
        failed = [r.check for r in certificate.certify_file(path, check_design=False).rows
                  if not r.ok]
        assert len(failed) == 1 and failing in failed[0], failed


def test_synthesis_refuses_gains_below_the_required_margin(tmp_path, capsys):
    cfg = _design(tmp_path, "greedy", reg=0.01, need=150.0)
    out = tmp_path / "greedy.json"
    assert synth.main(["--config", str(cfg), "--out", str(out), "--mode", "common"]) == 1
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert "delay margin" in last and "150" in last
    assert not out.exists()


def test_regularization_keeps_the_certificate_with_smaller_vertex_gains(tmp_path):
    """Common mode leaves the Y_i of inactive vertices free; the least-norm choice has no
    larger gain at any vertex, a certificate that verifies, and no less delay margin at
    the weakest vertex."""
    plain = synth.synthesize(load_design(_design(tmp_path, "plain")), "common")
    reg = synth.synthesize(load_design(_design(tmp_path, "reg", reg=0.01, need=1.0)),
                           "common")
    assert "loop" not in plain and "loop" in reg
    af = load_airframe().airframe
    worst = {}
    for name, doc in (("plain", plain), ("reg", reg)):
        Ks = [np.array(v["K"]) for v in doc["vertices"]]
        worst[name] = min(margins.point_delay_margin_ms(af, v["mass_kg"], v["eff"], K, 0.01)
                          for v, K in zip(doc["vertices"], Ks))
        worst[name + "_norm"] = max(np.linalg.norm(K) for K in Ks)
    assert worst["reg_norm"] < worst["plain_norm"]
    assert worst["reg"] >= worst["plain"]


def test_robustness_section_keys_are_checked(tmp_path):
    path = _design(tmp_path, "typo", reg=0.01)
    path.write_text(path.read_text().replace("delay_ms = 5.0", "delay_msec = 5.0"))
    with pytest.raises(ConfigError, match="robustness"):
        load_design(path)


@pytest.fixture(scope="module")
def lag_file(tmp_path_factory):
    folder = tmp_path_factory.mktemp("lag")
    cfg = _design(folder, "lag", reg=0.01, need=20.0, lag=True)
    assert synth.main(["--config", str(cfg), "--out", str(folder / "lag.json"),
                       "--mode", "common"]) == 0
    return folder / "lag.json"


def test_motor_lag_design_verifies_and_carries_rotor_gains(lag_file):
    doc = json.loads(lag_file.read_text())
    assert doc["rotor_states"]["coordinates"] == "mixer"
    assert len(doc["Q"]) == 20 and np.array(doc["vertices"][0]["X"]).shape == (20, 20)
    gs = load_gains(lag_file)
    assert gs.K.shape == (2, 4, 16) and gs.K_rotor.shape == (2, 4, 4)
    assert gs.K_rotor_baseline.shape == (4, 4) and np.abs(gs.K_rotor).max() > 0
    report = certificate.certify_file(lag_file)
    assert report.ok, report.reason


def test_lag_aware_baseline_is_the_riccati_gain_in_motor_coordinates(lag_file):
    """Independent reference: the LQR of the lag model in motor space (rotor states T,
    margins.with_motor_lag), with the rotor weight carried over from the mixer's
    channels (r = Mix T: tw r'r = T' (tw Mix'Mix) T), gives the file's baseline."""
    import scipy.linalg
    doc = json.loads(lag_file.read_text())
    af = load_airframe().airframe
    A, B, _ = model.augmented(af, 1.4, np.ones(4), scaled=True)
    Al, Bl = margins.with_motor_lag(A, B, af.omega_m_rad_s)
    mix = model.mixer(af)
    Q = scipy.linalg.block_diag(np.diag(doc["Q"][:16]), doc["Q"][16] * mix.T @ mix)
    R = np.diag(doc["R"])
    P = scipy.linalg.solve_continuous_are(Al, Bl, Q, R)
    K = -np.linalg.solve(R, Bl.T @ P)
    gs = load_gains(lag_file)
    assert np.allclose(gs.K_baseline, K[:, :16], rtol=1e-6, atol=1e-9 * np.abs(K).max())
    assert np.allclose(gs.K_rotor_baseline, K[:, 16:], rtol=1e-6, atol=1e-9 * np.abs(K).max())


def test_tampered_rotor_gain_fails_the_certificate(lag_file, tmp_path):
    doc = json.loads(lag_file.read_text())
    doc["vertices"][1]["K_rotor"][0][0] *= 1.5
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(doc))
    failed = [r.check for r in certificate.certify_file(path, check_design=False).rows
              if not r.ok]
    assert "K = Y X^-1" in failed

"""Gain files: the runtime loader (companion/core/gainfile.py) and `lpvftc verify`.

A small one-variable design (effectiveness of motors 1 and 2, partial measurement) is
synthesised once through `lpvftc synth`'s main into a temporary folder; every test works
on a copy. Verify must pass on it and fail (exit 1) when a gain is destabilised, when
the certificate is tampered with, or when the design file changed; unreadable files give
a one-line GainFileError and exit 2.
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from companion.core.config import ConfigError, load_design
from companion.core.gainfile import GainFileError, load_gains, shipped_gain_files
from gains import synth, verify

SMALL_DESIGN = """\
# Test design: one scheduling variable, partial measurement.
[[polytope.variable]]
name = "eff_12"
kind = "eff"
lo = 0.4
hi = 1.0
motors = [1, 2]

[design]
q_diag = [1.0, 1.0, 2.0, 0.5, 4.0, 1.0, 4.0, 1.0, 8.0, 1.0, 10.0, 0.5, 10.0, 0.5, 2.0, 0.2]
r_diag = [10.0, 10.0, 10.0, 10.0]
gamma = 1000.0
margin = 1e-6
nominal_mass_kg = 1.4

[observer]
decay_1_s = 2.0
max_eig_1_s = 40.0
measured = ["x", "y", "z", "phi", "theta", "psi"]
"""
MEASURED_IDX = (0, 2, 4, 6, 8, 10)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """(folder, gain file name) of a freshly synthesised gain file with its design."""
    folder = tmp_path_factory.mktemp("built")
    (folder / "config").mkdir()
    (folder / "config" / "small.toml").write_text(SMALL_DESIGN)
    rc = synth.main(["--config", str(folder / "config" / "small.toml"),
                     "--out", str(folder / "small.json"), "--mode", "common"])
    assert rc == 0
    return folder


@pytest.fixture
def copy(built, tmp_path):
    """A private copy of the built folder; returns the gain file path in it."""
    shutil.copytree(built, tmp_path, dirs_exist_ok=True)
    return tmp_path / "small.json"


def edit(path: Path, change) -> None:
    doc = json.loads(path.read_text())
    change(doc)
    path.write_text(json.dumps(doc))


def rows_by_check(path):
    return {r.check: r for r in verify.verify_file(path).rows}


# --------------------------------------------------------------------------- loader


def test_loaded_gain_set_matches_design(copy):
    design = load_design(copy.parent / "config" / "small.toml")
    gs = load_gains(copy)
    assert gs.mode == "common"
    assert gs.K.shape == (2, 4, 16) and gs.Ko.shape == (2, 12, 6) and gs.P_obs.shape == (2, 12, 12)
    assert gs.measured == ("x", "y", "z", "phi", "theta", "psi")
    assert gs.measured_idx == MEASURED_IDX
    assert gs.config_hash == design.hash
    assert gs.input_scale_pwm == design.airframe.airframe.pwm_max
    assert [v.bits for v in gs.vertices] == [(0,), (1,)]
    assert np.array_equal(gs.vertices[0].eff, [0.4, 0.4, 1.0, 1.0])
    assert gs.worst_real_part < 0
    doc = json.loads(copy.read_text())
    assert doc["config"]["design_file"] == "config/small.toml"
    # Numbers round-trip exactly through the file.
    assert np.array_equal(gs.K[1], np.array(doc["vertices"][1]["K"]))


def test_gain_interpolates_between_vertices(copy):
    gs = load_gains(copy)
    assert np.array_equal(gs.gain(np.array([1.0, 0.0])), gs.K[0])
    assert np.array_equal(gs.gain(np.array([0.0, 1.0])), gs.K[1])
    assert np.allclose(gs.gain(np.array([0.25, 0.75])), 0.25 * gs.K[0] + 0.75 * gs.K[1])
    with pytest.raises(ValueError):
        gs.gain(np.ones(3) / 3)


def test_gain_file_error_is_a_config_error():
    assert issubclass(GainFileError, ConfigError)


def _drop_vertex(doc):
    doc["vertices"].pop()


def _swap_vertices(doc):
    doc["vertices"].reverse()


def _nan_in_K(doc):
    doc["vertices"][0]["K"][0][0] = float("nan")


def _short_K(doc):
    doc["vertices"][0]["K"].pop()


def _no_key(doc):
    del doc["vertices"][1]["Ko"]


def _no_top(doc):
    del doc["observer"]


def _bad_format(doc):
    doc["format"] = "lpvftc-gains/0"


def _bad_mode(doc):
    doc["mode"] = "robust"


def _bad_measured(doc):
    doc["observer"]["measured"] = ["x", "altitude"]


def _string_entry(doc):
    doc["vertices"][1]["P_obs"][3][3] = "1.0"


def _no_baseline(doc):
    del doc["baseline"]


def _baseline_short(doc):
    doc["baseline"]["K"] = doc["baseline"]["K"][:3]


def _baseline_kind(doc):
    doc["baseline"]["kind"] = "lmi"


def _baseline_nan(doc):
    doc["baseline"]["K"][0][0] = float("nan")


@pytest.mark.parametrize("change, words", [
    (_no_baseline, "re-run lpvftc synth"),
    (_baseline_short, "baseline.K: shape"),
    (_baseline_kind, "baseline.kind"),
    (_baseline_nan, "non-finite"),
    (_drop_vertex, "2**1"),
    (_swap_vertices, "canonical vertex order"),
    (_nan_in_K, "non-finite"),
    (_short_K, "shape"),
    (_no_key, "missing key 'Ko'"),
    (_no_top, "missing key 'observer'"),
    (_bad_format, "format"),
    (_bad_mode, "mode"),
    (_bad_measured, "observer.measured"),
    (_string_entry, "expected numbers"),
])
def test_loader_rejects_malformed_file(copy, change, words):
    edit(copy, change)
    with pytest.raises(GainFileError) as exc:
        load_gains(copy)
    msg = str(exc.value)
    assert "\n" not in msg
    assert str(copy) in msg
    assert words in msg


@pytest.mark.parametrize("content, words", [
    (None, "no such file"),
    ("not json at all", "not valid JSON"),
    ("[1, 2, 3]", "expected a JSON object"),
    ("", "not valid JSON"),
])
def test_loader_rejects_unreadable_file(tmp_path, content, words):
    path = tmp_path / "g.json"
    if content is not None:
        path.write_text(content)
    with pytest.raises(GainFileError) as exc:
        load_gains(path)
    msg = str(exc.value)
    assert "\n" not in msg and str(path) in msg and words in msg


def test_loader_rejects_truncated_file(copy):
    text = copy.read_text()
    copy.write_text(text[: len(text) // 2])
    with pytest.raises(GainFileError, match="not valid JSON") as exc:
        load_gains(copy)
    assert str(copy) in str(exc.value)


def test_shipped_gain_files_are_in_the_gains_package():
    import gains
    folder = Path(gains.__file__).resolve().parent
    for f in shipped_gain_files():
        assert f.parent == folder and f.suffix == ".json"


def test_shipped_gain_files_verify():
    for f in shipped_gain_files():
        report = verify.verify_file(f)
        assert report.ok, [r for r in report.rows if not r.ok]


# --------------------------------------------------------------------------- verify


def test_verify_passes_on_fresh_file(copy, capsys):
    assert verify.main([str(copy)]) == 0
    out = capsys.readouterr().out
    assert "FAIL" not in out
    checks = rows_by_check(copy)
    for name in ("file consistency", "Hurwitz at vertices", "Hurwitz on grid 21^1",
                 "controller LMIs (43)-(44)", "X > 0, W >= X^-1", "K = Y X^-1", "common X",
                 "observer LMIs (23) + disk, T >= I", "Ko = T^-1 F", "observer poles",
                 "config hash"):
        assert checks[name].ok, checks[name]


def test_verify_fails_on_destabilising_gain(copy, capsys):
    # Raise one entry of K_0 (motor 1 on vz) until trace(A_a + B_a K_0) > 0: with
    # trace(A_a) = 0 the closed loop then has an eigenvalue in the right half plane.
    gs = load_gains(copy)
    design = load_design(copy.parent / "config" / "small.toml")
    from companion.core import model
    Aa, Ba, _ = model.augmented(design.airframe.airframe, gs.vertices[0].mass_kg,
                                gs.vertices[0].eff)
    ivz = 4 + 5
    tr = np.trace(Aa + Ba @ gs.K[0])
    assert tr < 0
    bump = 2 * abs(tr) / Ba[ivz, 0]

    def change(doc):
        doc["vertices"][0]["K"][0][ivz] += bump
    edit(copy, change)
    assert verify.main([str(copy)]) == 1
    checks = rows_by_check(copy)
    assert not checks["Hurwitz at vertices"].ok
    assert not checks["Hurwitz on grid 21^1"].ok
    assert "FAIL" in capsys.readouterr().out


def test_verify_fails_on_tampered_lmi_certificate(copy):
    # Y and K scaled together: K = Y X^-1 still holds, the LMIs (43)-(44) do not.
    def change(doc):
        for v in doc["vertices"]:
            v["Y"] = (3 * np.array(v["Y"])).tolist()
            v["K"] = (3 * np.array(v["K"])).tolist()
    edit(copy, change)
    assert verify.main([str(copy)]) == 1
    checks = rows_by_check(copy)
    assert checks["K = Y X^-1"].ok
    assert not checks["controller LMIs (43)-(44)"].ok


def test_verify_fails_on_tampered_cost_bound(copy):
    # X and Y halved: K and the closed loop unchanged, but W no longer bounds X^-1.
    def change(doc):
        for v in doc["vertices"]:
            v["X"] = (0.5 * np.array(v["X"])).tolist()
            v["Y"] = (0.5 * np.array(v["Y"])).tolist()
    edit(copy, change)
    assert verify.main([str(copy)]) == 1
    checks = rows_by_check(copy)
    assert checks["Hurwitz on grid 21^1"].ok
    assert not checks["X > 0, W >= X^-1"].ok


def test_verify_fails_on_tampered_observer(copy):
    def change(doc):
        v = doc["vertices"][1]
        v["P_obs"] = (np.array(v["P_obs"]) + np.eye(12)).tolist()
    edit(copy, change)
    assert verify.main([str(copy)]) == 1
    assert not rows_by_check(copy)["Ko = T^-1 F"].ok


def test_verify_fails_when_design_file_changed(copy, capsys):
    design = copy.parent / "config" / "small.toml"
    design.write_text(design.read_text().replace("margin = 1e-6", "margin = 2e-6"))
    assert verify.main([str(copy)]) == 1
    row = rows_by_check(copy)["config hash"]
    assert not row.ok and "changed" in row.worst
    # Comments and formatting do not count.
    design.write_text(SMALL_DESIGN + "\n# a comment\n")
    assert verify.main([str(copy)]) == 0


def test_verify_fails_when_design_file_missing(copy):
    (copy.parent / "config" / "small.toml").unlink()
    assert verify.main([str(copy)]) == 1
    assert not rows_by_check(copy)["config hash"].ok


@pytest.mark.parametrize("damage", ["garbage", "truncate"])
def test_verify_unreadable_file_exits_2(copy, capsys, damage):
    text = copy.read_text()
    copy.write_text("{{{ not json" if damage == "garbage" else text[: len(text) // 3])
    with pytest.raises(GainFileError):
        verify.verify_file(copy)
    assert verify.main([str(copy)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(copy) in err and err.startswith("lpvftc verify:")


# --------------------------------------------------------------------------- synth CLI


def test_synth_cli_bad_config_exits_2(tmp_path, capsys):
    rc = synth.main(["--config", str(tmp_path / "none.toml"), "--out",
                     str(tmp_path / "g.json"), "--mode", "common"])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("lpvftc synth: ") and "none.toml" in err[-1]
    assert not (tmp_path / "g.json").exists()


def test_synth_cli_infeasible_exits_1(tmp_path, capsys):
    cfg = tmp_path / "low_gamma.toml"
    cfg.write_text(SMALL_DESIGN.replace("gamma = 1000.0", "gamma = 1.0"))
    rc = synth.main(["--config", str(cfg), "--out", str(tmp_path / "g.json"), "--mode", "paper"])
    assert rc == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("lpvftc synth: ") and "infeasible" in err[-1]
    assert not (tmp_path / "g.json").exists()


def test_synth_cli_reports_progress(built, capsys, tmp_path):
    # Paper mode, gain file outside the design's folder: design_file is kept as given.
    design = built / "config" / "small.toml"
    out = tmp_path / "p.json"
    assert synth.main(["--config", str(design), "--out", str(out), "--mode", "paper"]) == 0
    captured = capsys.readouterr()
    for step in ("building", "solving controller LMIs", "solving observer LMIs", "grid check"):
        assert step in captured.err
    assert captured.out.count("\n") == 1 and "worst grid real part" in captured.out
    assert json.loads(out.read_text())["config"]["design_file"] == str(design)
    assert load_gains(out).mode == "paper"
    assert verify.main([str(out)]) == 0


def test_baseline_is_the_lqr_of_the_design(copy):
    # Given a freshly synthesised file, its baseline is the Riccati gain of its weights
    # at the healthy vertex and nominal mass (the verify rows say so); another gain
    # (the healthy LMI vertex gain, which also stabilises) fails the LQR row only.
    rows = rows_by_check(copy)
    assert rows["baseline Hurwitz"].ok and rows["baseline = LQR(Q, R)"].ok
    gs = load_gains(copy)
    assert gs.baseline_point[0] == 1.4 and np.array_equal(gs.baseline_point[1], np.ones(4))

    def lmi_gain(doc):
        doc["baseline"]["K"] = doc["vertices"][1]["K"]
    edit(copy, lmi_gain)
    rows = rows_by_check(copy)
    assert rows["baseline Hurwitz"].ok and not rows["baseline = LQR(Q, R)"].ok
    assert verify.main([str(copy)]) == 1


def test_destabilising_baseline_fails_verify(copy):
    def flip(doc):
        doc["baseline"]["K"] = (-np.array(doc["baseline"]["K"])).tolist()
    edit(copy, flip)
    rows = rows_by_check(copy)
    assert not rows["baseline Hurwitz"].ok and not rows["baseline = LQR(Q, R)"].ok

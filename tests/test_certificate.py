"""The companion-side certificate check (companion/core/certificate.py).

Works on copies of the shipped scenario-2 gain file (with its design file beside it, as
in gains/): the shipped file certifies; one scaled entry of K fails the controller
check K = Y X^-1 by name while the Lyapunov certificate itself still holds; a tampered
hash fails the consistency and hash checks; a singular X is a failed check, not a
traceback; unreadable files raise a one-line GainFileError naming the file.
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from companion.core import certificate
from companion.core.config import ConfigError
from companion.core.gainfile import GainFileError, load_gains, parse_document, read_gain_document
from conftest import ROOT

SHIPPED = ROOT / "gains" / "scenario2.json"
DESIGN = ROOT / "gains" / "config" / "scenario2.toml"


@pytest.fixture
def gain_copy(tmp_path) -> Path:
    """gains/scenario2.json and its design file, laid out as in gains/."""
    (tmp_path / "config").mkdir()
    shutil.copy(DESIGN, tmp_path / "config" / DESIGN.name)
    dst = tmp_path / SHIPPED.name
    shutil.copy(SHIPPED, dst)
    return dst


def edit(path: Path, change) -> None:
    doc = json.loads(path.read_text())
    change(doc)
    path.write_text(json.dumps(doc))


def failed_checks(report) -> dict:
    return {r.check: r for r in report.failed}


def test_shipped_file_certifies(gain_copy):
    report = certificate.certify_file(gain_copy)
    assert report.ok and report.failed == [] and report.reason == ""
    # Every section is covered, each row names the file.
    assert {r.section for r in report.rows} == set(certificate.SECTIONS)
    assert all(r.file == str(gain_copy) for r in report.rows)
    # The report carries the gain set the companion flies with.
    assert np.array_equal(report.gains.K, load_gains(gain_copy).K)


def test_check_document_is_pure(gain_copy):
    """Checks 1-6 need the document only: the same rows for a path that does not exist."""
    doc = read_gain_document(gain_copy)
    rows = certificate.check_document(doc, parse_document(doc, "nowhere/g.json"), "g",
                                      loop=True)
    full = certificate.certify_file(gain_copy).rows
    assert [(r.check, r.ok, r.worst) for r in rows] == [(r.check, r.ok, r.worst)
                                                        for r in full[:-1]]
    assert full[-1].section == "hash"


def test_scaled_gain_entry_fails_the_controller_check(gain_copy):
    K = np.array(json.loads(gain_copy.read_text())["vertices"][2]["K"])
    row, col = np.unravel_index(np.abs(K).argmax(), K.shape)

    def change(doc):
        doc["vertices"][2]["K"][row][col] *= 1.5
    edit(gain_copy, change)
    report = certificate.certify_file(gain_copy)
    assert not report.ok
    failed = failed_checks(report)
    assert list(failed) == ["K = Y X^-1"]
    assert failed["K = Y X^-1"].section == "controller"
    # The gain no longer comes from its certificate, which still holds by itself.
    rows = {r.check: r for r in report.rows}
    assert rows["controller LMIs (43)-(44)"].ok and rows["X > 0, W >= X^-1"].ok
    reason = report.reason
    assert "\n" not in reason and str(gain_copy) in reason and "K = Y X^-1" in reason


def test_tampered_hash_fails_the_hash_checks(gain_copy):
    def change(doc):
        h = doc["config"]["hash"]
        doc["config"]["hash"] = ("0" if h[0] != "0" else "1") + h[1:]
    edit(gain_copy, change)
    report = certificate.certify_file(gain_copy)
    failed = failed_checks(report)
    assert set(failed) == {"file consistency", "config hash"}
    assert "stored hash does not match" in failed["file consistency"].worst
    assert "changed" in failed["config hash"].worst
    # Without the design file check, the stored documents still expose the tampering.
    light = certificate.certify_file(gain_copy, check_design=False)
    assert list(failed_checks(light)) == ["file consistency"]


def test_missing_design_file_fails_only_the_design_check(gain_copy):
    (gain_copy.parent / "config" / DESIGN.name).unlink()
    report = certificate.certify_file(gain_copy)
    assert list(failed_checks(report)) == ["config hash"]
    assert certificate.certify_file(gain_copy, check_design=False).ok


def test_singular_lyapunov_matrix_is_a_failed_check(gain_copy):
    def change(doc):
        doc["vertices"][1]["X"] = np.zeros_like(np.array(doc["vertices"][1]["X"])).tolist()
    edit(gain_copy, change)
    report = certificate.certify_file(gain_copy)
    failed = failed_checks(report)
    assert {"K = Y X^-1", "X > 0, W >= X^-1", "common X"} <= set(failed)
    assert "inf" in failed["K = Y X^-1"].worst


@pytest.mark.parametrize("damage", ["truncate", "not json", "empty"])
def test_unreadable_file_raises_one_line_naming_it(gain_copy, damage):
    text = gain_copy.read_text()
    gain_copy.write_text({"truncate": text[: len(text) // 2], "not json": "gains = 1\n",
                          "empty": ""}[damage])
    with pytest.raises(GainFileError) as exc:
        certificate.certify_file(gain_copy)
    assert isinstance(exc.value, ConfigError)
    msg = str(exc.value)
    assert "\n" not in msg and str(gain_copy) in msg and "not valid JSON" in msg


def test_missing_file_raises_one_line_naming_it(tmp_path):
    path = tmp_path / "absent.json"
    with pytest.raises(GainFileError, match="no such file") as exc:
        certificate.certify_file(path)
    assert str(path) in str(exc.value)


@pytest.mark.parametrize("change", [
    lambda d: d["vertices"][1]["F_obs"][2].__setitem__(0, 1e308),
    lambda d: d["vertices"][0]["X"][0].__setitem__(0, 1e308),
    lambda d: d["vertices"][1]["eff"].__setitem__(0, 1e308),
    lambda d: d["Q"].__setitem__(0, -1.0),
    lambda d: d["vertices"][0].__setitem__("mass_kg", -0.0),
])
def test_absurd_numbers_fail_the_certificate_instead_of_raising(gain_copy, change):
    """A file that parses but holds numbers numpy cannot work with (found by mutating a
    shipped file): a failed report, which the companion refuses in one line."""
    edit(gain_copy, change)
    try:
        report = certificate.certify_file(gain_copy)
    except GainFileError as exc:                 # refused while parsing: also one line
        assert str(gain_copy) in str(exc) and "\n" not in str(exc)
        return
    assert not report.ok and "\n" not in report.reason

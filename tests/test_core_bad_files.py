"""Files nested too deeply for the parsers (a TOML array 50,000 deep, a gain file of
200,000 '['): every command that reads them says so in one line and exits 2, as for
any other bad file, without a traceback.

Given such a file in tmp_path, when `lpvftc verify`, `scenario`, `companion` or `sitl`
reads it, then the exit status is 2 and stderr is one line naming the file.
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from companion.core.config import ConfigError, read_toml
from companion.core.gainfile import GainFileError, read_gain_document

ROOT = Path(__file__).resolve().parents[1]
MISSION = ROOT / "sitl" / "scenarios" / "scenario1.toml"
GAINS = ROOT / "gains" / "scenario1.json"
TOML_DEPTH = 50_000
JSON_DEPTH = 200_000


def lpvftc(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "companion.cli", *args], capture_output=True,
                          text=True, timeout=timeout, cwd=ROOT)


def one_line_error(res) -> str:
    assert res.returncode == 2, (res.returncode, res.stderr[-2000:])
    assert "Traceback" not in res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, res.stderr[-2000:]
    return lines[0]


@pytest.fixture
def deep_toml(tmp_path) -> Path:
    f = tmp_path / "deep.toml"
    f.write_text("pos_m = " + "[" * TOML_DEPTH + "]" * TOML_DEPTH + "\n")
    return f


@pytest.fixture
def deep_json(tmp_path) -> Path:
    f = tmp_path / "deep.json"
    f.write_text("[" * JSON_DEPTH)
    return f


def test_readers_raise_their_one_line_errors(deep_toml, deep_json, tmp_path):
    with pytest.raises(ConfigError, match="nested too deeply"):
        read_toml(deep_toml)
    with pytest.raises(GainFileError, match="nested too deeply"):
        read_gain_document(deep_json)
    # a deep value under a key of a real gain file, and deep objects, alike
    doc = GAINS.read_text(encoding="utf-8")
    f = tmp_path / "deep_value.json"
    f.write_text(doc.replace('"Q":', '"Q": ' + "[" * JSON_DEPTH + "]" * JSON_DEPTH
                             + ', "Q_old":', 1))
    with pytest.raises(GainFileError, match="nested too deeply"):
        read_gain_document(f)
    f.write_text('{"a":' * JSON_DEPTH + "1" + "}" * JSON_DEPTH)
    with pytest.raises(GainFileError, match="nested too deeply"):
        read_gain_document(f)


def test_verify_of_a_deep_gain_file(deep_json):
    line = one_line_error(lpvftc("verify", str(deep_json)))
    assert str(deep_json) in line and "nested too deeply" in line


def test_scenario_of_a_deep_scenario_file(deep_toml, tmp_path):
    line = one_line_error(lpvftc("scenario", str(deep_toml), "--out", str(tmp_path / "o")))
    assert str(deep_toml) in line and "nested too deeply" in line


def test_scenario_with_a_deep_gain_file_or_airframe(deep_json, deep_toml, tmp_path):
    for extra, bad in ((("--gains", str(deep_json)), deep_json),
                       (("--airframe", str(deep_toml)), deep_toml)):
        line = one_line_error(lpvftc("scenario", "1", *extra, "--out", str(tmp_path / "o"),
                                     "--no-plots"))
        assert str(bad) in line and "nested too deeply" in line


def test_companion_with_a_deep_gain_file_or_mission(deep_json, deep_toml):
    for gains, mission, bad in ((deep_json, MISSION, deep_json), (GAINS, deep_toml, deep_toml)):
        line = one_line_error(lpvftc("companion", "--gains", str(gains), "--mission",
                                     str(mission), "--wait", "1"))
        assert str(bad) in line and "nested too deeply" in line


def test_sitl_with_a_deep_scenario_or_airframe(deep_toml):
    for opt in ("--scenario", "--airframe"):
        line = one_line_error(lpvftc("sitl", opt, str(deep_toml), "--duration", "1"))
        assert str(deep_toml) in line and "nested too deeply" in line

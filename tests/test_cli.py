"""Bad input: one line on stderr, exit status 2, no traceback."""
from __future__ import annotations

import subprocess
import sys

import pytest


def lpvftc(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "companion.cli", *args], capture_output=True,
                          text=True, timeout=timeout)


def one_line_error(res):
    assert res.returncode == 2, (res.returncode, res.stderr)
    assert "Traceback" not in res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, res.stderr
    return lines[0]


def test_unknown_subcommand():
    res = lpvftc("fly")
    assert res.returncode == 2 and "unknown subcommand" in res.stderr


@pytest.mark.parametrize("content, needle", [
    ("[airframe]\nmass_kg = 1.4\n", "missing"),
    ("not toml at all [", "not valid TOML"),
])
def test_bad_airframe_file(tmp_path, content, needle):
    f = tmp_path / "airframe.toml"
    f.write_text(content)
    line = one_line_error(lpvftc("scenario", "1", "--airframe", str(f), "--out",
                                 str(tmp_path / "o")))
    assert needle in line and str(f) in line


def test_out_of_range_key_names_key_unit_and_range(tmp_path):
    from conftest import ROOT
    text = (ROOT / "companion" / "config" / "airframe.toml").read_text()
    f = tmp_path / "airframe.toml"
    f.write_text(text.replace("km_n = 120.0", "km_n = -3.0"))
    line = one_line_error(lpvftc("scenario", "1", "--airframe", str(f), "--out",
                                 str(tmp_path / "o")))
    assert "km_n" in line and "[N]" in line and "out of range" in line


def test_unknown_key_is_refused(tmp_path):
    from conftest import ROOT
    text = (ROOT / "companion" / "config" / "controller.toml").read_text()
    f = tmp_path / "controller.toml"
    f.write_text(text.replace("[detection]\n", "[detection]\nbandd = 0.1\n"))
    line = one_line_error(lpvftc("scenario", "1", "--config", str(f), "--out",
                                 str(tmp_path / "o")))
    assert "unknown key 'bandd'" in line


def test_unknown_controller(tmp_path):
    line = one_line_error(lpvftc("scenario", "1", "--controller", "pid", "--out",
                                 str(tmp_path / "o")))
    assert "pid" in line


def test_corrupt_gain_file(tmp_path):
    f = tmp_path / "g.json"
    f.write_text('{"format": "lpvftc-gains/1", "mode": ')
    line = one_line_error(lpvftc("scenario", "1", "--gains", str(f), "--out",
                                 str(tmp_path / "o")))
    assert str(f) in line


def _tampered_gains(tmp_path):
    """gains/scenario2.json with one gain entry scaled: its certificate fails."""
    import json
    from conftest import ROOT
    doc = json.loads((ROOT / "gains" / "scenario2.json").read_text())
    doc["vertices"][0]["K"][0][0] *= 1.5
    f = tmp_path / "tampered.json"
    f.write_text(json.dumps(doc))
    return f, doc


def _companion(gains, *extra):
    from conftest import ROOT
    # Nothing listens on the discard port: a companion that gets past its checks waits
    # --wait seconds for a heartbeat and exits 1.
    return lpvftc("companion", "--connect", "udpout:127.0.0.1:9", "--gains", str(gains),
                  "--mission", str(ROOT / "sitl" / "scenarios" / "scenario2.toml"),
                  "--wait", "0.5", *extra)


def test_companion_refuses_a_gain_file_whose_certificate_fails(tmp_path):
    f, _ = _tampered_gains(tmp_path)
    line = one_line_error(_companion(f))
    assert str(f) in line and "K = Y X^-1" in line and "--force-gains" in line
    # Forced, it goes on (and waits for a vehicle), saying what it flies.
    res = _companion(f, "--force-gains")
    assert res.returncode == 1, res.stderr
    assert "WARNING" in res.stderr and "K = Y X^-1" in res.stderr
    assert "no heartbeat" in res.stderr and "Traceback" not in res.stderr


def test_companion_refuses_gains_designed_for_another_airframe(tmp_path):
    from conftest import ROOT
    text = (ROOT / "companion" / "config" / "airframe.toml").read_text()
    assert "km_n = 120.0" in text
    af = tmp_path / "airframe.toml"
    af.write_text(text.replace("km_n = 120.0", "km_n = 110.0"))
    line = one_line_error(_companion(ROOT / "gains" / "scenario2.json", "--airframe", str(af)))
    assert "another airframe" in line and str(af) in line
    # The shipped file with its own airframe is accepted (and waits for a vehicle).
    res = _companion(ROOT / "gains" / "scenario2.json")
    assert res.returncode == 1 and "no heartbeat" in res.stderr, res.stderr


def test_scenario_refuses_uncertified_gains_unless_forced(tmp_path):
    """In process and over UDP alike (the companion would refuse the file)."""
    f, _ = _tampered_gains(tmp_path)
    for transport in ("inproc", "udp"):
        line = one_line_error(lpvftc("scenario", "2", "--transport", transport, "--controller",
                                     "lpv", "--gains", str(f), "--no-plots", "--out",
                                     str(tmp_path / "o")))
        assert str(f) in line and "K = Y X^-1" in line and "--force-gains" in line
    res = lpvftc("scenario", "1", "--controller", "baseline", "--gains", str(f), "--force-gains",
                 "--no-plots", "--out", str(tmp_path / "o"), timeout=300)
    assert res.returncode == 0, res.stderr


def test_small_matrix_subcommands_run_on_one_blas_thread():
    """replay, companion, sitl, scenario, bench, synth and verify get one BLAS thread
    before numpy is imported, unless the user chose a count in any of the variables
    (OpenBLAS reads OPENBLAS_NUM_THREADS, then OMP_NUM_THREADS: setting one of them must
    not be undone by setting the other); an empty value is no choice; a subcommand not
    in the list keeps the environment."""
    code = ("import os, sys, companion.cli as c; assert 'numpy' not in sys.modules; "
            "[os.environ.pop(v, None) for v in c.BLAS_THREAD_VARIABLES]; "
            "os.environ.update(dict(a.split('=') for a in sys.argv[2:])); "
            "c.single_thread_blas(sys.argv[1]); "
            "print(*[repr(os.environ.get(v)) for v in c.BLAS_THREAD_VARIABLES])")
    cases = [(("replay",), "'1' '1' '1'"), (("companion", "OPENBLAS_NUM_THREADS="), "'1' '1' '1'"),
             (("replay", "OMP_NUM_THREADS=2"), "None '2' None"),
             (("sitl", "MKL_NUM_THREADS=3"), "None None '3'"),
             (("scenario", "OPENBLAS_NUM_THREADS=4"), "'4' None None"),
             (("synth",), "'1' '1' '1'"), (("verify", "OMP_NUM_THREADS=2"), "None '2' None"),
             (("no-such-subcommand",), "None None None")]
    for args, want in cases:
        out = subprocess.run([sys.executable, "-c", code, *args], capture_output=True,
                             text=True, check=True).stdout.strip()
        assert out == want, (args, out)

"""Dependency direction: the companion runtime loads neither the simulator, the
synthesis nor the plotting code (a small board runs it with precomputed gains). The
set-up around the code: pinned dependencies, the real-log folder, a quiet bootstrap."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

from conftest import ROOT


def test_companion_imports_neither_sitl_gains_cvxpy_nor_matplotlib():
    modules = sorted(".".join(p.relative_to(ROOT).with_suffix("").parts)
                     for p in (ROOT / "companion").rglob("*.py") if p.stem != "__init__")
    code = ("import importlib, sys\n"
            f"for m in {modules!r}: importlib.import_module(m)\n"
            "bad = [m for m in sys.modules if m.split('.')[0] in "
            "('sitl', 'gains', 'cvxpy', 'matplotlib', 'clarabel')]\n"
            "print(','.join(sorted(bad)))\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == ""
    assert len(modules) >= 10



def test_installed_dependencies_lie_in_the_pinned_ranges():
    """The suite runs against the releases pyproject.toml admits: a bound moved without
    the environment, or an environment moved past a bound, shows here by name."""
    import tomllib
    from importlib.metadata import PackageNotFoundError, version

    from packaging.requirements import Requirement      # pytest's own dependency

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    reqs = [Requirement(r) for r in project["dependencies"]]
    bounded = {r.name for r in reqs if not r.specifier.contains("999")}
    assert bounded >= {"mcap", "pymavlink"}      # the two the issue names, bounded above
    for extra in project["optional-dependencies"].values():
        reqs += [Requirement(r) for r in extra]
    outside = []
    for r in reqs:
        try:
            v = version(r.name)
        except PackageNotFoundError:
            outside.append(f"{r.name} is not installed")
            continue
        if not r.specifier.contains(v, prereleases=True):
            outside.append(f"{r.name} {v} is outside {r.specifier}")
    assert outside == []


def test_shared_data_folder_follows_the_environment_variable(tmp_path):
    code = "import conftest; print(conftest.SHARED_DATA)"
    env = {k: v for k, v in os.environ.items() if k != "LPVFTC_SHARED_DATA"}
    run = lambda env: subprocess.run([sys.executable, "-c", code], capture_output=True,  # noqa: E731
                                     text=True, cwd=ROOT / "tests", env=env, timeout=120)
    res = run(env)
    assert res.returncode == 0, res.stderr
    assert Path(res.stdout.strip()) == ROOT.parent / "shared" / "data"
    res = run({**env, "LPVFTC_SHARED_DATA": str(tmp_path / "logs")})
    assert res.returncode == 0, res.stderr
    assert Path(res.stdout.strip()) == (tmp_path / "logs").resolve()


def test_bootstrap_is_quiet_and_shows_the_log_only_when_the_install_fails(tmp_path):
    """scripts/bootstrap on a project whose install fails (a build backend that does not
    exist; nothing is fetched): one line before, then the failure with the log's tail
    and path, exit 1, and no stamp (the next run installs again)."""
    (tmp_path / "scripts").mkdir()
    shutil.copy(ROOT / "scripts" / "bootstrap", tmp_path / "scripts" / "bootstrap")
    (tmp_path / "pyproject.toml").write_text(
        '[build-system]\nrequires = []\nbuild-backend = "no_such_backend_lpvftc"\n'
        '[project]\nname = "broken"\nversion = "0"\n')
    env = {**os.environ, "PYTHON": sys.executable, "PIP_NO_INDEX": "1"}
    res = subprocess.run(["bash", "-c", 'source scripts/bootstrap'], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=300)
    log = tmp_path / ".venv" / "install.log"
    assert res.returncode == 1, res.stderr
    lines = res.stderr.splitlines()
    assert lines[0].startswith("installing lpvftc and its dependencies into .venv")
    assert f"failed; the end of {log}:" in lines[1]
    assert log.is_file() and "no_such_backend_lpvftc" in log.read_text()
    tail = log.read_text().splitlines()[-25:]
    assert lines[2:] == tail
    assert res.stdout == ""
    assert not (tmp_path / ".venv" / ".lpvftc-installed").exists()

"""Dependency direction: the companion runtime loads neither the simulator, the
synthesis nor the plotting code (a small board runs it with precomputed gains)."""
from __future__ import annotations

import subprocess
import sys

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


"""`lpvftc` command line: one console script, one subcommand per job.

Subcommands are looked up by module name and imported only when used, so a companion
board that runs `lpvftc companion` never loads the simulator, the synthesis (cvxpy) or
the plotting (matplotlib) code. Every subcommand's `main(argv) -> int` returns the exit
status: 0 success, 1 a check failed, 2 bad input (with a one-line message, no traceback).
"""
from __future__ import annotations

import importlib
import os
import sys

from companion.core.config import ConfigError

SUBCOMMANDS = {
    "synth": ("gains.synth", "synthesise LMI gains for a scheduling polytope"),
    "verify": ("gains.verify", "re-check gain files with numpy and scipy only"),
    "scenario": ("sitl.sim.scenario_cmd", "run one of the paper's scenarios"),
    "sitl": ("sitl.vehicle.app", "run the simulated quadrotor as a MAVLink vehicle over UDP"),
    "companion": ("companion.apps.companion", "fly a vehicle over MAVLink (SITL or a real autopilot)"),
    "replay": ("companion.apps.replay", "run the estimator over a logged flight (MCAP, tlog, ULog)"),
    "bench": ("sitl.tools.bench", "measure hot-path speed and flight quality against the peers"),
}

# Subcommands whose linear algebra is on 12x12 matrices and smaller, where BLAS threads
# only cost: OpenBLAS's pool, started by the numpy import, spins on the other cores
# (a replay on two cores: up to 14 % more CPU, 2-4 % more wall time, with it). One
# thread each, unless the user chose a thread count in any of the variables (OpenBLAS
# reads OPENBLAS_NUM_THREADS first, then OMP_NUM_THREADS). `lpvftc synth` and `verify`
# too: their sampled-loop margins take matrix exponentials of size 24, which on this
# 2-core machine under load took 8.2 ms each with the default pool against 0.045 ms on
# one thread; the synthesis itself is no slower on one thread (scenario 2, mode paper:
# 0.998 s against 1.022 s with the default, medians of 4 alternated runs).
SINGLE_THREAD_BLAS = ("replay", "companion", "sitl", "scenario", "bench", "synth", "verify")
BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def single_thread_blas(name: str) -> None:
    """Before numpy is imported: one BLAS thread for the subcommand `name` if it is one
    of SINGLE_THREAD_BLAS (its child processes inherit it), unless one of the
    BLAS_THREAD_VARIABLES is set (an empty value counts as not set, as OpenBLAS reads
    it): then the user's choice stands as it is."""
    if name in SINGLE_THREAD_BLAS and not any(os.environ.get(v) for v in BLAS_THREAD_VARIABLES):
        for var in BLAS_THREAD_VARIABLES:
            os.environ[var] = "1"


USAGE = "usage: lpvftc {" + ",".join(SUBCOMMANDS) + "} [options]\n\n" + "\n".join(
    f"  {name:10s} {text}" for name, (_, text) in SUBCOMMANDS.items())


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(USAGE)
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in SUBCOMMANDS:
        print(f"lpvftc: unknown subcommand '{name}'\n{USAGE}", file=sys.stderr)
        return 2
    module_name = SUBCOMMANDS[name][0]
    single_thread_blas(name)
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        print(f"lpvftc {name}: needs a package that is not installed ({exc.name}); "
              f"install the project's extras (pip install 'lpvftc[synth,plots]')",
              file=sys.stderr)
        return 2
    try:
        return int(module.main(rest))
    except ConfigError as exc:
        print(f"lpvftc {name}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"lpvftc {name}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

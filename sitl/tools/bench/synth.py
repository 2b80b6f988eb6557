"""Stage synth: wall time of gains.synth.synthesize per design config and mode (not
with --quick). No reference is timed: the solver's time is reported as it is, with the
controller and observer solve times the gain file records."""
from __future__ import annotations

import time

from .common import DESIGN_DIR, Progress

SYNTH_MODES = ("paper", "common")


def bench_synth() -> dict:
    from companion.core.config import load_design
    from gains import synth
    designs = sorted(DESIGN_DIR.glob("scenario*.toml"))
    out = {}
    prog = Progress("synth", len(designs) * len(SYNTH_MODES))
    for path in designs:
        design = load_design(path)
        row = {}
        for mode in SYNTH_MODES:
            t0 = time.perf_counter()
            try:
                doc = synth.synthesize(design, mode)
            except synth.SynthesisError as exc:
                row[mode] = {"wall_s": None, "error": str(exc).splitlines()[0]}
            else:
                row[mode] = {"wall_s": time.perf_counter() - t0,
                             "controller_solve_s": doc["solver"]["controller_solve_s"],
                             "observer_solve_s": doc["solver"]["observer_solve_s"],
                             "vertices": len(doc["vertices"]),
                             "status": doc["solver"]["status"]}
            prog.step(f"{path.stem} {mode}")
        out[path.stem] = row
    return out

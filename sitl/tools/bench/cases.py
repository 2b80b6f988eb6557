"""The cases of the quality stage of `lpvftc bench`, and the set-up of each.

A case is a scenario file flown on one plant:
    the paper's scenarios 1-3 under the mismatched plant (`sitl.sim.mismatch.DEFAULT_PLANT`:
    parameters drawn from the seed, the physics pack, a 5 ms sample-to-actuation delay)
    and under the controller's own model (nominal = True, the paper's setting), and
    every file of sitl/scenarios/library/ (found in the folder) under the mismatched plant.
The delay table flies scenarios 2 and 1 under the mismatched plant with the delay set.

`case_setup(case)` -> (scenario with its plant, airframe config, controller config, gains),
cached per process (the pool's workers each load a case once).
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

from companion.core.config import (DEFAULT_AIRFRAME, DEFAULT_CONTROLLER, load_airframe,
                                   load_controller)
from companion.core.gainfile import load_gains
from sitl.sim import scenario_config

from .common import GAINS_DIR, SCENARIO_DIR

LIBRARY_DIR = SCENARIO_DIR / "library"
PAPER_SCENARIOS = (1, 2, 3)
QUICK_PAPER_SCENARIOS = (2,)     # --quick: scenario 2 on both plants,
QUICK_LIBRARY_CASES = 1          # and the first library file (sorted by name)
DELAY_SCENARIOS = (2, 1)
DELAYS_MS = tuple(float(d) for d in range(0, 45, 5))          # 0, 5, ..., 40 ms
QUICK_DELAYS_MS = (0.0, 20.0, 40.0)
DELAY_SEEDS = 3
QUICK_DELAY_SEEDS = 1


@dataclass(frozen=True)
class Case:
    """One scenario on one plant. `source`: a paper scenario number or a file path;
    `nominal`: the controller's own model (True) or the mismatched plant (False);
    `delay_ms`: sample to actuation, None for the plant's own default."""
    key: str
    source: int | str
    nominal: bool
    delay_ms: float | None = None


def paper_case(number: int, nominal: bool, delay_ms: float | None = None) -> Case:
    key = f"scenario{number}" + (" nominal" if nominal else "") \
        + ("" if delay_ms is None else f" delay {delay_ms:g} ms")
    return Case(key, number, nominal, delay_ms)


def library_cases(folder: Path = LIBRARY_DIR) -> list[Case]:
    """Every *.toml of the fault library, sorted by name, under the mismatched plant."""
    return [Case(p.stem, str(p), False) for p in sorted(folder.glob("*.toml"))]


def quality_cases(quick: bool) -> list[Case]:
    """The paper's three on the mismatched then on the nominal plant, then the library
    (with --quick: QUICK_PAPER_SCENARIOS on both plants, the first library file)."""
    paper = QUICK_PAPER_SCENARIOS if quick else PAPER_SCENARIOS
    lib = library_cases()
    return [paper_case(n, nominal) for nominal in (False, True) for n in paper] \
        + (lib[:QUICK_LIBRARY_CASES] if quick else lib)


def delay_cases(quick: bool) -> list[Case]:
    """Scenario 2 (and 1 without --quick), mismatched plant, each delay of the grid."""
    scenarios = DELAY_SCENARIOS[:1] if quick else DELAY_SCENARIOS
    delays = QUICK_DELAYS_MS if quick else DELAYS_MS
    return [paper_case(n, False, d) for n in scenarios for d in delays]


@functools.lru_cache(maxsize=None)
def case_setup(case: Case):
    """(scenario on the case's plant, airframe config, controller config, gains)."""
    sc = scenario_config.load_scenario(case.source)
    sc = scenario_config.with_plant(sc, nominal=case.nominal, delay_ms=case.delay_ms)
    return sc, load_airframe(DEFAULT_AIRFRAME), load_controller(DEFAULT_CONTROLLER), \
        load_gains(GAINS_DIR / sc.gains)

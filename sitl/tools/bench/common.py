"""What every stage of `lpvftc bench` shares: paths, the scenario set-up, statistics,
progress lines and the instruments (timing and recording wrappers of module functions).

A ratio to a reference is reported beside every speed figure (`ratio`): absolute
figures differ 2-3x between machines, a ratio to a reference timed in the same run,
alternated with it, much less.
"""
from __future__ import annotations

import contextlib
import functools
import inspect
import sys
import time
from pathlib import Path

import numpy as np

from companion.core.controllers import ALL_CONTROLLERS
from companion.core import control
from companion.core.config import (DEFAULT_AIRFRAME, DEFAULT_CONTROLLER, load_airframe,
                                   load_controller)
from companion.core.gainfile import load_gains
from sitl.sim import runner
from sitl.sim.scenario_config import load_scenario

ROOT = Path(__file__).resolve().parents[3]
GAINS_DIR = ROOT / "gains"
DESIGN_DIR = GAINS_DIR / "config"
SCENARIO_DIR = ROOT / "sitl" / "scenarios"
DEFAULT_TLOG = ROOT.parent / "shared" / "data" / "dronekit-flight.tlog"

STAGES = ("control_step", "loop_latency", "sim_rtf", "lockstep_rtf", "synth", "replay",
          "quality")
QUALITY_CONTROLLERS = ALL_CONTROLLERS       # the paper's comparison set
STEP_SCENARIO = 2


# --------------------------------------------------------------------------- statistics


def percentiles(values) -> dict:
    """n, p50 (median), p99, mean, min, max of a sample (linear interpolation)."""
    v = np.asarray(list(values), dtype=float)
    if v.size == 0:
        return {"n": 0, "p50": None, "p99": None, "mean": None, "min": None, "max": None}
    p50, p99 = np.percentile(v, [50.0, 99.0])
    return {"n": int(v.size), "p50": float(p50), "p99": float(p99), "mean": float(v.mean()),
            "min": float(v.min()), "max": float(v.max())}


def spread(values) -> dict:
    """n, mean, std (ddof 1; 0 for one value), min, max, median of the non-None values,
    and how many were None (a metric that does not apply, or a crash)."""
    v = np.array([x for x in values if x is not None], dtype=float)
    out = {"n": int(v.size), "n_none": sum(1 for x in values if x is None)}
    if v.size == 0:
        return {**out, "mean": None, "std": None, "min": None, "max": None, "median": None}
    return {**out, "mean": float(v.mean()), "std": float(v.std(ddof=1)) if v.size > 1 else 0.0,
            "min": float(v.min()), "max": float(v.max()), "median": float(np.median(v))}


def ratio(num, den):
    """num / den, None where either is None or den is 0 (a figure to its reference)."""
    return None if (num is None or den is None or den == 0.0) else num / den


def paired_ratios(num: list, den: list) -> list:
    """num[i] / den[i] seed by seed (`ratio` of each pair)."""
    return [ratio(a, b) for a, b in zip(num, den)]


def median_ratio(nums: list, dens: list):
    """Median of the paired ratios num[i] / den[i] (runs alternated with their
    reference), None when no pair has both."""
    r = [x for x in paired_ratios(nums, dens) if x is not None]
    return float(np.median(r)) if r else None


def fmt(v, digits: int = 3) -> str:
    """A number for a markdown table: 3 significant digits, "-" for None."""
    if v is None:
        return "-"
    if isinstance(v, int):                    # bool among them
        return str(v)
    if v == 0 or 1e-3 <= abs(v) < 1e6:
        return f"{v:.{digits}g}" if abs(v) < 10 ** digits else f"{v:.0f}"
    return f"{v:.{digits}g}"


def md_table(head: list[str], rows: list[list]) -> list[str]:
    """A markdown table (numbers through fmt), and a blank line."""
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    lines += ["| " + " | ".join(fmt(c) if not isinstance(c, str) else c for c in r) + " |"
              for r in rows]
    return lines + [""]


@functools.lru_cache(maxsize=None)
def scenario_setup(number: int):
    """(scenario, airframe config, controller config, gains) of a shipped scenario."""
    sc = load_scenario(number)
    return sc, load_airframe(DEFAULT_AIRFRAME), load_controller(DEFAULT_CONTROLLER), \
        load_gains(GAINS_DIR / sc.gains)


class Progress:
    """Progress of one stage on stderr: a rewritten line on a terminal, else a line at
    about every 10 %."""

    def __init__(self, label: str, total: int):
        self.label, self.total, self.done = label, max(total, 1), 0
        self.tty = sys.stderr.isatty()
        self.t0 = time.monotonic()
        self.shown = -1

    def step(self, what: str = "") -> None:
        self.done += 1
        pct = int(100 * self.done / self.total)
        line = (f"bench {self.label}: {self.done}/{self.total} ({pct} %) "
                f"{time.monotonic() - self.t0:.0f} s {what}")
        if self.tty:
            print("\r" + line.ljust(78), end="" if self.done < self.total else "\n",
                  file=sys.stderr, flush=True)
        elif pct // 10 != self.shown or self.done == self.total:
            self.shown = pct // 10
            print(line, file=sys.stderr, flush=True)


def say(text: str) -> None:
    print(f"bench: {text}", file=sys.stderr, flush=True)


@contextlib.contextmanager
def patched(replacements: list[tuple[object, str, object]]):
    """Set module attributes for the duration of a block, and restore them. The bench's
    instruments: each replacement calls the real function and only times or records."""
    old = [(obj, name, getattr(obj, name)) for obj, name, _ in replacements]
    try:
        for obj, name, value in replacements:
            setattr(obj, name, value)
        yield
    finally:
        for obj, name, value in old:
            setattr(obj, name, value)


def _timed(fn, sink: list):
    clock = time.perf_counter_ns

    def timed(*args, **kwargs):
        t0 = clock()
        out = fn(*args, **kwargs)
        sink.append(clock() - t0)
        return out
    return timed


def _recorded(fn, sink: list):
    def recorded(*args, **kwargs):
        out = fn(*args, **kwargs)
        sink.append((args, kwargs, out))
        return out
    return recorded


def runner_step_functions() -> dict:
    """The functions of companion.core.control that sitl.sim.runner calls in its loop (today
    `control_step`; after a split of the step, its parts): every function of
    companion.core.control that runner imported, but the set-up ones."""
    found = {name: obj for name, obj in vars(runner).items()
             if inspect.isfunction(obj) and obj.__module__ == control.__name__
             and name not in ("make_params", "initial_state")}
    if not found:
        raise RuntimeError("sitl.sim.runner calls no step function of companion.core.control")
    return found

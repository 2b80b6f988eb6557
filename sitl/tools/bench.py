"""`lpvftc bench [--quick] --json FILE`: speed of every hot path and flight quality
against every peer, measured side by side (issue 6).

Peers are measured in the same process and the same run, interleaved where they are
repeated, so that their ratios hold on a loaded machine; every time figure is a
distribution (p50 = median, p99) or the median of repeated runs.

Stages (`--only` picks some; all by default):
- control_step: the companion's step in closed loop (sitl.sim.runner, scenario 2), every
  call timed, >= 10,000 steps per controller (lpv and baseline); then each part alone
  (state estimate, fault estimate, scheduling weights, gain interpolation, allocation)
  re-timed on the very inputs the step gave it in that closed loop, recorded by probes
  on the public functions the step calls.
- loop_latency: telemetry datagram in to command datagram out over loopback UDP, against
  a real `lpvftc companion` process. The bench plays the vehicle with its own UDP socket
  and pymavlink: the telemetry of the recorded closed-loop flight, as sitl.vehicle.app sends
  it (HEARTBEAT, LOCAL_POSITION_NED, BATTERY_STATUS, SYS_STATUS, NAMED_VALUE_FLOAT,
  ATTITUDE last); the companion steps on each ATTITUDE and answers with a
  SET_ACTUATOR_CONTROL_TARGET whose time_usec = 1000 * time_boot_ms. At 100 Hz, then
  searching up in rate for the highest rate sustained without missing deadlines (a
  sample's answer arriving after the next sample is due, or none; a sample the bench
  itself sent late still gets one full period). The sample times on
  the wire advance 10 ms per sample as in the recorded flight whatever the wall rate,
  so the companion does the same work per sample as in flight, only faster.
- sim_rtf: sim seconds per wall second of sitl.sim.runner.run (plant at its physics rate
  plus the controller), per controller; lockstep_rtf: the vehicle's steps per wall
  second over UDP in lockstep (sitl.sim.udp_run), divided by the control rate.
- synth: wall time of gains.synth.synthesize per design config and mode (not --quick).
- replay: samples per second of `lpvftc replay` (its summary.json samples_per_s) and
  the log time replayed per wall second, on the real tlog in ../shared/data, on the
  companion MCAP of the lockstep run (30 s) and of a 300 s lockstep flight flown for it
  (60 s with --quick), and on a 100 Hz ground-station tlog of the 30 s flight
  (sitl.tools.tlog_export, repeated to 300 s); also end to end (the whole command, start-up
  and outputs included: what the 200x target of the 100 Hz logs is judged on).
- quality: scenarios 1-3, seeds 1..N, baseline, voltage-comp, lpv and oracle in process
  (sitl.sim.runner.metrics, as `lpvftc scenario`), over all cores: mean, std (ddof 1), min,
  max per metric, and the ratio of lpv to each peer seed by seed.
Then each target of issue 6 is checked (pass or miss, and by how much).

Output: markdown tables on stdout, progress on stderr, every figure and the machine in
the JSON file. Bad options are one-line ConfigErrors before anything runs.
"""
from __future__ import annotations

import argparse
import contextlib
import functools
import inspect
import json
import math
import multiprocessing
import os
import platform
import select
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path

import numpy as np

from companion.core import allocation, control, estimator, scheduling, state_estimator
from companion.core.config import (DEFAULT_AIRFRAME, DEFAULT_CONTROLLER, ConfigError,
                              load_airframe, load_controller)
from companion.core.gainfile import load_gains
from companion.logs.mcaplog import read_messages
from sitl.sim import runner
from sitl.sim.scenario_config import load_scenario

ROOT = Path(__file__).resolve().parents[2]
GAINS_DIR = ROOT / "gains"
DESIGN_DIR = GAINS_DIR / "config"
SCENARIO_DIR = ROOT / "sitl" / "scenarios"
DEFAULT_TLOG = ROOT.parent / "shared" / "data" / "dronekit-flight.tlog"

STAGES = ("control_step", "loop_latency", "sim_rtf", "lockstep_rtf", "synth", "replay",
          "quality")
QUALITY_CONTROLLERS = ("baseline", "voltage-comp", "lpv", "oracle")
QUALITY_SCENARIOS = (1, 2, 3)
QUALITY_METRICS = ("z_max_dev_after_fault_m", "ise_pos_m2s", "z_final_err_m", "t_conv_s",
                   "detection_delay_s")
PEERS = ("baseline", "voltage-comp", "oracle")     # lpv is compared with each
STEP_SCENARIO = 2
STEP_CONTROLLERS = ("lpv", "baseline")
SYNTH_MODES = ("paper", "common")
PERIOD_US = 1e6 / 100.0                            # the control period, us (100 Hz)

# The parts of the step, each probed on the public function the step calls.
PART_PROBES = (("state_estimate", state_estimator, "step_steady"),
               ("fault_estimate", estimator, "update_fast"),
               ("weights", control, "_weights_fast"),
               ("allocation", allocation, "allocate_pwm"))
PARTS = ("state_estimate", "fault_estimate", "weights", "gain", "allocation")

# Loop latency
COMPANION_START_S = 90.0        # wall seconds a companion may take to start (loaded box)
ANSWER_DRAIN_S = 2.0            # after the last sample, wait at most this for answers
TRIAL_GAP_MS = 500              # sample-time step between trials: within the assembler's
                                # 1 s rule (a longer jump costs refused samples)
TRIAL_PAUSE_S = 0.6             # wall pause before a trial: beyond the companion's stale
                                # timeout (0.3 s), so each trial starts from a fresh state
SAMPLE_MS = 10                  # sample-time step on the wire (the 100 Hz flight)
WARMUP_SAMPLES = 100
RATE_START_HZ = 100.0
RATE_MAX_HZ = 4000.0

# Targets of issue 6: (name, JSON path, op, limit, unit)
TARGETS = (
    ("control_step_us p50 (lpv)", ("control_step_us", "controllers", "lpv", "p50"), "<=",
     100.0, "us"),
    ("control_step_us p99 (lpv)", ("control_step_us", "controllers", "lpv", "p99"), "<=",
     500.0, "us"),
    ("sustained loop rate", ("loop_latency_us", "max_sustained_hz"), ">=", 500.0, "Hz"),
    ("sim_rtf (lpv)", ("sim_rtf", "controllers", "lpv", "median"), ">=", 50.0, "x"),
    ("sim_rtf (baseline)", ("sim_rtf", "controllers", "baseline", "median"), ">=", 50.0,
     "x"),
    ("lockstep_rtf (lpv)", ("lockstep_rtf", "controllers", "lpv", "rtf"), ">=", 10.0, "x"),
    ("synth_s scenario 2 paper", ("synth_s", "scenario2", "paper", "wall_s"), "<=", 10.0,
     "s"),
    ("synth_s scenario 2 common", ("synth_s", "scenario2", "common", "wall_s"), "<=", 10.0,
     "s"),
    # the whole `lpvftc replay` command, interpreter start-up and outputs included
    ("replay_rate 100 Hz tlog", ("replay_rate", "tlog_100hz", "end_to_end_realtime_x"),
     ">=", 200.0, "x real time"),
    ("replay_rate 100 Hz companion MCAP", ("replay_rate", "companion_mcap_long",
                                           "end_to_end_realtime_x"), ">=", 200.0,
     "x real time"),
)
ORACLE_RATIO_MAX = 1.25          # lpv within 25 % of the oracle on ise_pos_m2s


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


def paired_ratios(num: list, den: list) -> list:
    """num[i] / den[i] seed by seed; None where either is None or den[i] is 0."""
    return [None if (a is None or b is None or b == 0.0) else a / b for a, b in zip(num, den)]


def check_target(value, op: str, limit: float) -> dict:
    """pass/miss of value `op` limit, and by how much (value / limit, value - limit)."""
    if value is None:
        return {"value": None, "pass": None, "ratio_to_limit": None, "diff": None}
    ok = value <= limit if op == "<=" else (value < limit if op == "<" else value >= limit)
    return {"value": value, "pass": bool(ok), "ratio_to_limit": value / limit,
            "diff": value - limit}


def _dig(doc: dict, path: tuple):
    for key in path:
        if not isinstance(doc, dict) or key not in doc:
            return None
        doc = doc[key]
    return doc


def evaluate_targets(doc: dict) -> list[dict]:
    """Every target of issue 6 whose stage ran, checked against the figures of `doc`."""
    rows = []
    for name, path, op, limit, unit in TARGETS:
        if path[0] not in doc:
            continue
        rows.append({"target": name, "figure": ".".join(path), "op": op, "limit": limit,
                     "unit": unit, **check_target(_dig(doc, path), op, limit)})
    for n, sc in doc.get("quality", {}).get("scenarios", {}).items():
        for peer, op, limit in (("baseline", "<", 1.0), ("voltage-comp", "<", 1.0),
                                ("oracle", "<=", ORACLE_RATIO_MAX)):
            r = sc["ratios_lpv_to"][peer]["ise_pos_m2s"]
            rows.append({"target": f"scenario {n}: lpv/{peer} ise_pos_m2s (median of seeds)",
                         "figure": f"quality.scenarios.{n}.ratios_lpv_to.{peer}.ise_pos_m2s"
                                   ".median", "op": op, "limit": limit, "unit": "ratio",
                         **check_target(r["median"], op, limit)})
    return rows


# --------------------------------------------------------------------------- set-up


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


# --------------------------------------------------------------------------- control step


def _closed_loop_timed(number: int, controller: str, seed: int) -> dict:
    """One in-process run with every step call timed; per-step ns is the sum of the
    k-th call of each step function (one call each per step)."""
    sc, af, ctrl, gains = scenario_setup(number)
    sinks = {name: [] for name in runner_step_functions()}
    reps = [(runner, name, _timed(fn, sinks[name]))
            for name, fn in runner_step_functions().items()]
    with patched(reps):
        t0 = time.perf_counter()
        log = runner.run(sc, controller, seed, af, ctrl, gains)
        wall = time.perf_counter() - t0
    lengths = {len(s) for s in sinks.values()}
    if len(lengths) != 1:
        raise RuntimeError(f"step functions called unequally often: "
                           f"{ {k: len(v) for k, v in sinks.items()} }")
    per_step = [sum(ts) for ts in zip(*sinks.values())]
    return {"ns": per_step, "wall_s": wall, "steps": len(log.t_s),
            "ise_pos_m2s": runner.metrics(sc, log)["ise_pos_m2s"]}


def _record_parts(number: int, seed: int) -> tuple[dict, list, float]:
    """Run lpv once with probes on the parts and the step; returns (calls per part,
    step outputs, ise) of that closed loop."""
    sc, af, ctrl, gains = scenario_setup(number)
    calls = {part: [] for part, _, _ in PART_PROBES}
    reps = [(mod, attr, _recorded(getattr(mod, attr), calls[part]))
            for part, mod, attr in PART_PROBES if hasattr(mod, attr)]
    steps: list = []
    for name, fn in runner_step_functions().items():
        reps.append((runner, name, _recorded(fn, steps)))
    with patched(reps):
        log = runner.run(sc, "lpv", seed, af, ctrl, gains)
    outs = []
    for _, _, result in steps:
        first = result[0] if isinstance(result, tuple) else result
        if hasattr(first, "mu") and hasattr(first, "K"):
            outs.append(first)
    return calls, steps, outs, runner.metrics(sc, log)["ise_pos_m2s"]


def _time_calls(fn, arg_list: list, min_samples: int) -> list[int]:
    """ns of fn(*args, **kwargs) for each recorded input, in passes over all of them
    until at least min_samples calls were timed."""
    clock = time.perf_counter_ns
    out: list[int] = []
    if not arg_list:
        return out
    while len(out) < min_samples:
        for args, kwargs in arg_list:
            t0 = clock()
            fn(*args, **kwargs)
            out.append(clock() - t0)
    return out


def timing_stats(ns: list[int], inputs: int) -> dict:
    """percentiles in us of calls timed in whole passes over `inputs` recorded inputs,
    plus p99_best_of_passes: the p99 over inputs of each input's fastest pass. A tail
    that the inputs cause stays in it; one that preemption by other processes causes
    (a different call in each pass) leaves it."""
    out = {k: (v / 1000.0 if k != "n" and v is not None else v)
           for k, v in percentiles(ns).items()}
    if inputs and ns and len(ns) % inputs == 0 and len(ns) // inputs >= 2:
        best = np.asarray(ns, dtype=float).reshape(-1, inputs).min(axis=0)
        out["p99_best_of_passes"] = float(np.percentile(best, 99.0)) / 1000.0
        out["passes"] = len(ns) // inputs
    return out


def _slowest(ns: list[int], rec: list, outs: list, count: int = 12) -> list[dict]:
    """The inputs slowest in their fastest pass (what the code, not preemption, makes
    slow): step index, sample time, best-of-passes us, and whether the step's allocation
    saturated (the OSQP fallback)."""
    if not rec or len(ns) % len(rec) or len(outs) != len(rec):
        return []
    best = np.asarray(ns, dtype=float).reshape(-1, len(rec)).min(axis=0)
    rows = []
    for i in np.argsort(best)[::-1][:count]:
        meas = next((a for a in rec[i][0] if isinstance(a, control.Measurement)), None)
        rows.append({"step": int(i), "t_s": None if meas is None else meas.t_s,
                     "best_us": best[i] / 1000.0, "saturated": bool(outs[i].saturated),
                     "detected": bool(outs[i].detected)})
    return rows


def _gain_inputs(outs: list, gains) -> list:
    """The scheduling weights mu of each step that scheduled the gain (lpv: all)."""
    return [o.mu for o in outs if len(o.mu) == gains.K.shape[0] and np.any(o.mu)]


def _interpolate_gain(mu, K_stack, vertex_eff, km_mix_v):
    """The step's gain interpolation through the public function:
    K = sum mu_i K_i (scheduling.interpolate), G = Km pwm_max Mix diag(sum mu_i l_i) K."""
    K = scheduling.interpolate(mu, K_stack)
    return K, (km_mix_v * (mu @ vertex_eff)) @ K


def _weights_public(gains, battery, eff, mass_kg):
    t, outside = scheduling.coordinates(gains.variables, battery, eff, mass_kg)
    return scheduling.weights_from_coordinates(t), outside


def bench_control_step(seeds: list[int], min_part_samples: int) -> dict:
    sc, af, ctrl, gains = scenario_setup(STEP_SCENARIO)
    period_us = 1e6 / sc.control_hz
    prog = Progress("control_step", len(seeds) * len(STEP_CONTROLLERS) + 1 + len(PARTS))
    runs = {c: [] for c in STEP_CONTROLLERS}
    for seed in seeds:                                 # interleaved: the peers share the load
        for c in STEP_CONTROLLERS:
            runs[c].append(_closed_loop_timed(STEP_SCENARIO, c, seed))
            prog.step(f"{c} seed {seed}")
    out = {"scenario": STEP_SCENARIO, "seeds": seeds, "period_us": period_us,
           "timer": "time.perf_counter_ns around each call of "
                    + ", ".join(f"sitl.sim.runner.{n}" for n in runner_step_functions()),
           "controllers": {}}
    for c, rs in runs.items():
        ns = [t for r in rs for t in r["ns"]]
        stats = {k: (v / 1000.0 if k not in ("n",) and v is not None else v)
                 for k, v in percentiles(ns).items()}
        wall = sum(r["wall_s"] for r in rs)
        stats.update(fraction_of_period_p50=stats["p50"] / period_us,
                     fraction_of_period_p99=stats["p99"] / period_us,
                     share_of_sim_wall=sum(ns) / 1e9 / wall if wall > 0 else None,
                     steps_per_run=[r["steps"] for r in rs])
        out["controllers"][c] = stats
    lpv, base = out["controllers"]["lpv"], out["controllers"]["baseline"]
    out["ratio_lpv_to_baseline_p50"] = lpv["p50"] / base["p50"]
    out["ratio_lpv_to_baseline_p99"] = lpv["p99"] / base["p99"]

    # Each part alone, on the inputs it got in closed loop (lpv, the first seed).
    calls, steps, outs, ise_rec = _record_parts(STEP_SCENARIO, seeds[0])
    prog.step("parts recorded")
    timed_ise = runs["lpv"][0]["ise_pos_m2s"]
    parts = {"recorded_from": {"controller": "lpv", "scenario": STEP_SCENARIO,
                               "seed": seeds[0], "steps": len(outs),
                               # the probes only record: the flight must be the same
                               "same_flight_as_timed_run": ise_rec == timed_ise},
             "min_samples": min_part_samples}
    p_lpv = control.make_params("lpv", af, ctrl, gains, 1.0 / sc.control_hz,
                                sc.announced_mass_kg)
    for part, mod, attr in PART_PROBES:
        recorded = [(a, k) for a, k, _ in calls[part]]
        if part == "weights" and not recorded:
            # Not called through the probe (renamed or moved): the public equivalent on
            # the scheduling point each step reported.
            recorded = [((gains, af.battery, o.eff_used if o.detected
                          else np.full(4, o.eff_v), o.mass_kg), {}) for o in outs]
            fn, via = _weights_public, "companion.core.scheduling.coordinates + " \
                "weights_from_coordinates (fallback: no call of control._weights_fast seen)"
        elif not recorded:
            parts[part] = {"skipped": f"no call of {mod.__name__}.{attr} during the step"}
            prog.step(part)
            continue
        else:
            fn, via = getattr(mod, attr), f"{mod.__name__}.{attr}"
        ns = _time_calls(fn, recorded, min_part_samples)
        parts[part] = {"via": via, "inputs": len(recorded), **timing_stats(ns, len(recorded))}
        if part == "allocation":
            sat = [(a, k) for a, k, r in calls[part] if r[1]]
            parts[part]["saturated_inputs"] = len(sat)
            parts[part]["saturated_only"] = timing_stats(
                _time_calls(fn, sat, 20 * len(sat)), len(sat)) if sat else None
        prog.step(part)
    mus = _gain_inputs(outs, gains)
    args = [((mu, gains.K, p_lpv.vertex_eff, p_lpv.km_mix_v), {}) for mu in mus]
    ns = _time_calls(_interpolate_gain, args, min_part_samples)
    same = sum(1 for o in outs if len(o.mu) == gains.K.shape[0] and np.any(o.mu)
               and np.allclose(_interpolate_gain(o.mu, gains.K, p_lpv.vertex_eff,
                                                 p_lpv.km_mix_v)[0], o.K, rtol=1e-12,
                               atol=1e-12))
    parts["gain"] = {"via": "companion.core.scheduling.interpolate (K) and the wrench gain G",
                     "inputs": len(mus), "matches_step_K": same, **timing_stats(ns, len(mus))}
    prog.step("gain")
    # The whole step again, replayed on its recorded inputs (the same calls, in passes),
    # and the estimation part alone (control.estimate_step) on the same inputs.
    fns = runner_step_functions()
    if len(fns) == 1:
        (name, fn), = fns.items()
        rec = [(a, k) for a, k, _ in steps]
        ns = _time_calls(fn, rec, min_part_samples)
        out["controllers"]["lpv"]["replayed"] = {"via": f"sitl.sim.runner.{name}", "inputs": len(rec),
                                                 **timing_stats(ns, len(rec)),
                                                 "slowest_inputs": _slowest(ns, rec, outs)}
        if name == "control_step" and hasattr(control, "estimate_step"):
            est_rec = [((a[0], a[1], a[3], a[4]), {}) for a, _, _ in steps]
            try:
                ns = _time_calls(control.estimate_step, est_rec, min_part_samples)
            except TypeError as exc:      # its signature changed: say so, time the rest
                parts["estimation_part"] = {"skipped": f"control.estimate_step: {exc}"}
            else:
                parts["estimation_part"] = {
                    "via": "companion.core.control.estimate_step (state, fault estimate, voltage, "
                           "detection; overlaps the parts above)", "inputs": len(est_rec),
                    **timing_stats(ns, len(est_rec))}
    done = [p for p in PARTS if "p50" in parts.get(p, {})]
    parts["sum_of_p50"] = sum(parts[p]["p50"] for p in done)
    parts["step_p50_minus_sum_of_part_p50"] = lpv["p50"] - parts["sum_of_p50"]
    clock = time.perf_counter_ns
    overhead = []
    for _ in range(10000):
        t0 = clock()
        overhead.append(clock() - t0)
    parts["timer_overhead_us_p50"] = float(np.median(overhead)) / 1000.0
    out["parts"] = parts
    return out


# --------------------------------------------------------------------------- loop latency


class BenchVehicle:
    """The vehicle's end of the link: a UDP socket on loopback and pymavlink's MAVLink 2
    encoder and parser (system 1, component 1, as sitl.vehicle.app)."""

    def __init__(self):
        from pymavlink.dialects.v20 import common as mavlink2
        self.m = mavlink2
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.tx = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        self.rx = mavlink2.MAVLink(None)
        self.rx.robust_parsing = True
        self.peer = None

    @property
    def port(self) -> int:
        return self.sock.getsockname()[1]

    def close(self) -> None:
        self.sock.close()

    def receive(self) -> list:
        """(perf_counter_ns at arrival, message) of every datagram queued now."""
        got = []
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return got
            t = time.perf_counter_ns()
            self.peer = addr
            for msg in self.rx.parse_buffer(data) or []:
                got.append((t, msg))

    def wait_peer(self, timeout_s: float, alive) -> bool:
        """Wait for the companion's HEARTBEAT (it learns nothing before we know it)."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end and alive():
            select.select([self.sock], [], [], 0.1)
            for _, msg in self.receive():
                if msg.get_type() == "HEARTBEAT":
                    return True
        return False

    def encode(self, tel, time_boot_ms: int, applied=None) -> list[bytes]:
        """The datagrams of one step, in sitl.vehicle.app.Vehicle.send_telemetry's order;
        applied: the 8 controls of the command applied over the period that just ended
        (ACTUATOR_CONTROL_TARGET, before ATTITUDE), or None for no report."""
        from sitl.vehicle.app import INT16_MAX, PAYLOAD_NAME
        m, tx = self.m, self.tx
        out = [tx.local_position_ned_encode(time_boot_ms, *tel.pos_ned_m,
                                            *tel.vel_ned_m_s).pack(tx)]
        if tel.battery_due:
            out.append(tx.battery_status_encode(0, 0, 0, INT16_MAX, list(tel.cells_mv), -1,
                                                -1, -1, -1).pack(tx))
            out.append(tx.sys_status_encode(0, 0, 0, 0, tel.voltage_mv, -1, -1, 0, 0, 0, 0,
                                            0, 0).pack(tx))
        if tel.slow_due:
            out.append(tx.system_time_encode(int(time.time() * 1e6), time_boot_ms).pack(tx))
            out.append(tx.heartbeat_encode(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_GENERIC,
                                           m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
                                           | m.MAV_MODE_FLAG_SAFETY_ARMED, 0,
                                           m.MAV_STATE_ACTIVE).pack(tx))
        for _, value in tel.payloads:
            out.append(tx.named_value_float_encode(time_boot_ms, PAYLOAD_NAME, value).pack(tx))
        if applied is not None:
            out.append(tx.actuator_control_target_encode(time_boot_ms * 1000, 0,
                                                         list(applied)).pack(tx))
        out.append(tx.attitude_encode(time_boot_ms, *tel.att_frd_rad,
                                      *tel.rates_frd_rad_s).pack(tx))       # last
        return out


def latency_trial(veh: BenchVehicle, packets: list[list[bytes]], stamps_usec: list[int],
                  rate_hz: float) -> dict:
    """Send sample k at t0 + k / rate_hz (its ATTITUDE last) and time its answer.

    latency_k = arrival of the command with time_usec == stamps_usec[k] - end of the
    ATTITUDE's sendto; a deadline is missed when that answer arrives after sample k+1 is
    due (t0 + (k+1) / rate_hz), or never (within ANSWER_DRAIN_S after the last). When the
    bench itself sent sample k late (it shares the machine), the companion still gets one
    full period from the moment the sample went out: the bench's lateness is counted
    apart (sender_late: samples sent more than half a period after they were due)."""
    n = len(packets)
    period_ns = 1e9 / rate_hz
    index = {u: k for k, u in enumerate(stamps_usec)}
    sent = [0] * n
    got: list[int | None] = [None] * n
    other = {"duplicates": 0, "unknown": 0}

    def handle(msgs):
        for t, msg in msgs:
            if msg.get_type() != "SET_ACTUATOR_CONTROL_TARGET":
                continue
            k = index.get(msg.time_usec)
            if k is None:
                other["unknown"] += 1
            elif got[k] is not None:
                other["duplicates"] += 1
            else:
                got[k] = t

    sock, peer = veh.sock, veh.peer
    t0 = time.perf_counter_ns() + 20_000_000
    for k in range(n):
        due = t0 + int(k * period_ns)
        while True:
            now = time.perf_counter_ns()
            if now >= due:
                break
            ready, _, _ = select.select([sock], [], [], (due - now) / 1e9)
            if ready:
                handle(veh.receive())
        for buf in packets[k]:
            sock.sendto(buf, peer)
        sent[k] = time.perf_counter_ns()
    end = time.monotonic() + ANSWER_DRAIN_S
    while None in got and time.monotonic() < end:
        select.select([sock], [], [], 0.01)
        handle(veh.receive())
    handle(veh.receive())
    lat_us, late, missing = [], 0, 0
    for k in range(n):
        if got[k] is None:
            missing += 1
            continue
        lat_us.append((got[k] - sent[k]) / 1000.0)
        if got[k] > max(t0 + (k + 1) * period_ns, sent[k] + period_ns):
            late += 1
    lag_us = [(sent[k] - (t0 + k * period_ns)) / 1000.0 for k in range(n)]
    sender_late = sum(1 for v in lag_us if v > 0.5e6 / rate_hz)
    return {"rate_hz": rate_hz, "samples": n, "answered": n - missing, "late": late,
            "missing": missing, "missed": late + missing, "sender_late": sender_late, **other,
            "latency_us": percentiles(lat_us),
            "sender_lag_us": {k: v for k, v in percentiles(lag_us).items()
                              if k in ("p50", "p99", "max")}}


class CompanionProcess:
    """A real `lpvftc companion` on loopback, flying the bench's vehicle."""

    def __init__(self, veh: BenchVehicle, controller: str, workdir: Path, log: bool):
        sc = load_scenario(STEP_SCENARIO)
        af = load_airframe(DEFAULT_AIRFRAME)
        self.stderr_path = workdir / f"companion_{controller}{'_log' if log else ''}.stderr"
        cmd = [sys.executable, "-m", "companion.cli", "companion", "--connect",
               f"udpout:127.0.0.1:{veh.port}", "--controller", controller, "--gains",
               str(GAINS_DIR / sc.gains), "--mission", str(sc.source), "--payload-kg",
               repr(sc.announced_mass_kg - af.airframe.mass_kg), "--control-hz",
               str(sc.control_hz), "--wait", str(COMPANION_START_S)]
        if log:
            cmd += ["--log", str(workdir / f"companion_{controller}_latency.mcap")]
        self.err = self.stderr_path.open("w")
        self.proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=self.err)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def tail(self) -> str:
        self.err.flush()
        return " ".join(self.stderr_path.read_text().split())[-300:]

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.err.close()


def _flight_telemetry(number: int, seed: int) -> list:
    """(wire values of sitl.vehicle.app.telemetry, applied controls or None) of each sample
    of the lpv closed loop: the telemetry a vehicle would have sent in that flight, with
    the command that drove the motors over the period before each sample (the one the
    controller sent at the previous sample; none reported before the first)."""
    from companion.link.telemetry import command_controls
    from sitl.vehicle.app import telemetry
    sc, af, ctrl, gains = scenario_setup(number)
    calls = []
    reps = [(runner, name, _recorded(fn, calls)) for name, fn in runner_step_functions().items()]
    with patched(reps):
        log = runner.run(sc, "lpv", seed, af, ctrl, gains)
    ms = [next(a for a in args if isinstance(a, control.Measurement)) for args, _, _ in calls]
    pwm_max = af.airframe.pwm_max
    return [(telemetry(m.x, m.voltage_v, k, sc, af.airframe.mass_kg),
             command_controls(log.u_pwm[k - 1], pwm_max) if k > 0 else None)
            for k, m in enumerate(ms)]


class _Clock:
    """Sample times on the wire, increasing across trials by less than the assembler's
    1 s limit (the wall pause between trials restarts the companion's state).
    They start after the mission's last waypoint (hold_ms), where its reference is
    constant, so the reference the companion flies to is the one the recorded flight had
    for every sample of a trial window (those start there too)."""

    def __init__(self, hold_ms: int):
        self.next_ms = hold_ms + TRIAL_GAP_MS

    def stamps(self, n: int) -> list[int]:
        ms = [self.next_ms + SAMPLE_MS * j for j in range(n)]
        self.next_ms = ms[-1] + TRIAL_GAP_MS
        return ms


def _trial_window(n_flight: int, n: int, fault_k: int, hold_k: int) -> int:
    """First flight sample of a trial of n samples: from the hold on (sample hold_k), and
    spanning the fault (sample fault_k) where the flight is long enough."""
    return max(hold_k, min(n_flight - n, fault_k - n // 4))


def _run_trial(veh, tel, clock: _Clock, n: int, rate_hz: float, i0: int) -> dict:
    n = min(n, len(tel) - i0)
    ms = clock.stamps(n)
    packets = [veh.encode(tel[i0 + j][0], ms[j], tel[i0 + j][1]) for j in range(n)]
    end = time.monotonic() + TRIAL_PAUSE_S
    while time.monotonic() < end:                  # the companion goes stale, and restarts
        select.select([veh.sock], [], [], 0.05)
        veh.receive()
    res = latency_trial(veh, packets, [t * 1000 for t in ms], rate_hz)
    res["flight_samples"] = [i0, i0 + n]
    return res


def companion_work(tel: list, n: int, i0: int, hold_ms: int) -> dict:
    """The companion's work per sample without the operating system's wake-up: the
    sample's datagrams are queued on an in-process pymavlink udpin connection first, then
    timed from the first recv_match to the end of the command's send, through the same
    calls as companion.apps.companion (recv_match, TelemetryAssembler, mission reference,
    control_step, command_controls, set_actuator_control_target_send)."""
    from pymavlink import mavutil
    from companion.link.telemetry import TelemetryAssembler, command_controls
    from companion.core.mission import load_mission, reference_at
    from sitl.sim.udp_run import free_udp_port
    sc, af, ctrl, gains = scenario_setup(STEP_SCENARIO)
    params = control.make_params("lpv", af, ctrl, gains, 1.0 / sc.control_hz,
                                 sc.announced_mass_kg)
    mission = load_mission(sc.source)
    port = free_udp_port()
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=1,
                                      source_component=191, dialect="common")
    veh = BenchVehicle()
    veh.peer = ("127.0.0.1", port)
    asm, state, last_t = TelemetryAssembler(), None, math.nan
    clock = time.perf_counter_ns
    ns = []
    matched = 0
    try:
        for j in range(min(n, len(tel) - i0)):
            tel_j, applied = tel[i0 + j]
            for buf in veh.encode(tel_j, hold_ms + SAMPLE_MS * j, applied):
                veh.sock.sendto(buf, veh.peer)
            t0 = clock()
            meas = None
            while meas is None:
                msg = conn.recv_match(blocking=False)
                if msg is None:
                    break
                meas = asm.on_message(msg.get_type(), msg)
            if meas is None:
                raise RuntimeError("companion_work: a sample without its ATTITUDE")
            dt = meas.t_s - last_t
            if state is None:
                state, dt = control.initial_state(params, meas), 1.0 / sc.control_hz
            last_t = meas.t_s
            applied = getattr(asm, "applied_norm", None)
            matched += applied is not None
            u_applied = None if applied is None else [v * af.airframe.pwm_max for v in applied]
            pos, vel, yaw = reference_at(mission, meas.t_s)
            out, state = control.control_step(state, meas, control.Setpoint(pos, vel, yaw),
                                              params, dt, u_applied=u_applied)
            conn.mav.set_actuator_control_target_send(
                int(round(meas.t_s * 1000.0)) * 1000, 0, 1, 1,
                command_controls(out.u_pwm, af.airframe.pwm_max))
            ns.append(clock() - t0)
            veh.receive()
    finally:
        conn.close()
        veh.close()
    return {"how": " ".join(companion_work.__doc__.split()), "applied_matched": matched,
            "flight_samples": [i0, i0 + len(ns)],
            **{k: (v / 1000.0 if k != "n" and v is not None else v)
               for k, v in percentiles(ns).items()}}


def _sustained(res: dict, tolerance: float) -> bool:
    return res["missed"] <= math.floor(tolerance * res["samples"])


def bench_loop_latency(quick: bool, workdir: Path, tolerance: float) -> dict:
    sc, _, _, _ = scenario_setup(STEP_SCENARIO)
    tel = _flight_telemetry(STEP_SCENARIO, 1)
    fault_k = int(round(sc.t_fault_s * sc.control_hz))
    hold_k = int(math.ceil(sc.waypoints[-1].t_s * sc.control_hz))   # reference constant
    hold_ms = hold_k * SAMPLE_MS
    n100 = 300 if quick else 2000
    n_rate = 200 if quick else 2000
    bisections = 1 if quick else 3
    variants = [("lpv", False)] if quick else [("lpv", False), ("lpv", True),
                                                ("baseline", False)]
    out = {"scenario": STEP_SCENARIO, "transport": "loopback UDP, MAVLink 2 (pymavlink)",
           "timer": "perf_counter_ns after the ATTITUDE's sendto to after the command's "
                    "recvfrom, in the bench process",
           "deadline": "answer before the next sample is due", "miss_tolerance": tolerance,
           "at_100hz": {}, "search": []}
    prog = Progress("loop_latency", len(variants) + 7 + bisections)
    i0 = _trial_window(len(tel), n100, fault_k, hold_k)
    i_rate = _trial_window(len(tel), n_rate, fault_k, hold_k)
    out["companion_work_in_process_us"] = companion_work(tel, n100, i0, hold_ms)
    prog.step("companion work in process")
    for controller, log in variants:
        veh = BenchVehicle()
        comp = CompanionProcess(veh, controller, workdir, log)
        try:
            if not veh.wait_peer(COMPANION_START_S, comp.alive):
                raise RuntimeError(f"the companion did not start: {comp.tail()}")
            clock = _Clock(hold_ms)
            _run_trial(veh, tel, clock, WARMUP_SAMPLES, 100.0, hold_k)
            key = controller + (" --log" if log else "")
            out["at_100hz"][key] = _run_trial(veh, tel, clock, n100, 100.0, i0)
            prog.step(key + " at 100 Hz")
            if (controller, log) != ("lpv", False):
                continue
            # Up in rate, doubling while sustained, then bisecting the last step.
            lo, hi, rate = None, None, RATE_START_HZ
            while rate <= RATE_MAX_HZ:
                if not comp.alive():
                    raise RuntimeError(f"the companion stopped: {comp.tail()}")
                res = _run_trial(veh, tel, clock, n_rate, rate, i_rate)
                res["sustained"] = _sustained(res, tolerance)
                out["search"].append(res)
                prog.step(f"{rate:.0f} Hz: {res['missed']} missed")
                if not res["sustained"]:
                    hi = rate
                    break
                lo, rate = rate, rate * 2.0
            for _ in range(bisections if lo is not None and hi is not None else 0):
                rate = round(math.sqrt(lo * hi))
                if rate in (lo, hi):
                    break
                res = _run_trial(veh, tel, clock, n_rate, float(rate), i_rate)
                res["sustained"] = _sustained(res, tolerance)
                out["search"].append(res)
                prog.step(f"{rate:.0f} Hz: {res['missed']} missed")
                lo, hi = (rate, hi) if res["sustained"] else (lo, rate)
            out["max_sustained_hz"] = lo
            out["first_failing_hz"] = hi
            out["rate_capped"] = hi is None
            zero = [r["rate_hz"] for r in out["search"] if r["missed"] == 0]
            out["max_hz_zero_misses"] = max(zero) if zero else None
        finally:
            comp.stop()
            veh.close()
    prog.total = prog.done
    return out


# --------------------------------------------------------------------------- rtf


def bench_sim_rtf(repeats: int) -> dict:
    sc, af, ctrl, gains = scenario_setup(STEP_SCENARIO)
    walls = {c: [] for c in QUALITY_CONTROLLERS}
    prog = Progress("sim_rtf", repeats * len(QUALITY_CONTROLLERS))
    for r in range(repeats):
        for c in QUALITY_CONTROLLERS:                  # interleaved
            t0 = time.perf_counter()
            runner.run(sc, c, r + 1, af, ctrl, gains)
            walls[c].append(time.perf_counter() - t0)
            prog.step(c)
    return {"scenario": STEP_SCENARIO, "sim_s": sc.duration_s, "physics_hz": sc.physics_hz,
            "control_hz": sc.control_hz, "repeats": repeats,
            "controllers": {c: {"wall_s": w, "rtf": [sc.duration_s / x for x in w],
                                "median": float(np.median([sc.duration_s / x for x in w]))}
                            for c, w in walls.items()}}


def bench_lockstep_rtf(controllers: list[str], workdir: Path) -> dict:
    from sitl.sim.udp_run import run_udp
    sc, af, _, _ = scenario_setup(STEP_SCENARIO)
    out = {"scenario": STEP_SCENARIO, "how": "sitl.sim.udp_run.run_udp (lpvftc sitl --lockstep "
           "and lpvftc companion, both logging MCAP); rtf = the vehicle's /stats "
           "steps_per_wall_s / control_hz", "controllers": {}}
    lockdir = workdir / "lockstep"
    lockdir.mkdir(exist_ok=True)
    prog = Progress("lockstep_rtf", len(controllers))
    for c in controllers:
        log, info = run_udp(sc, str(STEP_SCENARIO), c, 1, lockdir, GAINS_DIR / sc.gains,
                            DEFAULT_AIRFRAME, DEFAULT_CONTROLLER)
        stats = next((m for topic, _, m in read_messages(lockdir / info["sitl_log"])
                      if topic == "/stats"), {})
        sps = stats.get("steps_per_wall_s")
        out["controllers"][c] = {
            "rtf": sps / sc.control_hz if sps else None, "steps": stats.get("steps"),
            "lockstep_timeouts": stats.get("lockstep_timeouts"),
            "rtf_with_process_start": info["sim_s"] / info["wall_s"],
            "ise_pos_m2s": runner.metrics(sc, log)["ise_pos_m2s"],
            "companion_log": str(lockdir / info["companion_log"]),
            "sitl_log": str(lockdir / info["sitl_log"])}
        prog.step(c)
    return out


# --------------------------------------------------------------------------- synth, replay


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


def _replay_once(log: Path, out: Path) -> dict:
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-m", "companion.cli", "replay", str(log), "--out",
                          str(out), "--no-plot"], cwd=ROOT, capture_output=True, text=True,
                         timeout=900)
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise RuntimeError(f"lpvftc replay {log.name} failed: {res.stderr.strip()[-300:]}")
    summary = json.loads((out / "summary.json").read_text())
    return {"samples": summary["samples"], "samples_per_s": summary["samples_per_s"],
            "duration_s": summary["duration_s"], "replay_wall_s": summary["replay_wall_s"],
            "command_wall_s": wall}


LONG_FLIGHT_S = 300.0           # the long companion flight of replay_rate (60 s --quick)
REPLAY_REPEATS = 5              # runs of each replay (one with --quick); the median counts


def _fly_lpv(workdir: Path, name: str, duration_s: float | None) -> tuple[Path, Path]:
    """(companion MCAP, SITL MCAP) of an lpv lockstep flight of scenario STEP_SCENARIO,
    its duration changed to duration_s (a copy of its TOML) unless None."""
    import re
    from sitl.sim.scenario_config import SCENARIO_DIR
    from sitl.sim.udp_run import run_udp
    d = workdir / name
    d.mkdir(exist_ok=True)
    arg = str(STEP_SCENARIO)
    if duration_s is not None:
        text = (SCENARIO_DIR / f"scenario{STEP_SCENARIO}.toml").read_text()
        text, n = re.subn(r"(?m)^duration_s\s*=.*$", f"duration_s = {duration_s!r}", text)
        if n != 1:
            raise RuntimeError("the scenario file has no single duration_s line")
        arg = str(d / f"scenario{STEP_SCENARIO}_{duration_s:g}s.toml")
        Path(arg).write_text(text)
    sc = load_scenario(Path(arg) if duration_s is not None else STEP_SCENARIO)
    _, info = run_udp(sc, arg, "lpv", 1, d, GAINS_DIR / sc.gains, DEFAULT_AIRFRAME,
                      DEFAULT_CONTROLLER)
    return d / info["companion_log"], d / info["sitl_log"]


def _replay_cpu(log: Path, workdir: Path) -> dict:
    """CPU time per sample of each replay process, us: the estimation (this process),
    the reader child (reading and assembling the samples) and the output writer (on the
    same rows, alone, in this process), from resource.getrusage around companion.apps.replay."""
    import resource
    from companion.apps import replay as rp
    args = rp.build_parser().parse_args([str(log), "--out", str(workdir), "--no-plot"])

    class Keep:
        def __init__(self):
            self.batches = []

        def add(self, data):
            self.batches.append(data)

    def cpu(who):
        r = resource.getrusage(who)
        return r.ru_utime + r.ru_stime
    keep = Keep()
    self0, child0 = cpu(resource.RUSAGE_SELF), cpu(resource.RUSAGE_CHILDREN)
    summary, _ = rp.replay(log, args, reader="on", sink=keep)
    self1, child1 = cpu(resource.RUSAGE_SELF), cpu(resource.RUSAGE_CHILDREN)
    out = workdir / f"replay_cpu_{log.stem}"
    out.mkdir(exist_ok=True)
    writer = rp.OutputWriter(out, False)
    w0 = cpu(resource.RUSAGE_SELF)
    for b in keep.batches:
        writer.add(b)
    writer.finish(summary)
    w1 = cpu(resource.RUSAGE_SELF)
    n = max(1, summary["samples"])
    return {"estimation": (self1 - self0) / n * 1e6, "reader": (child1 - child0) / n * 1e6,
            "writer": (w1 - w0) / n * 1e6,
            "how": "CPU us per sample (resource.getrusage): this process running "
                   "companion.apps.replay.replay with the reader in a child (estimation, and "
                   "opening the log and the gains), the child (reading, assembling), then "
                   "OutputWriter alone on the same rows (writing CSV and MCAP)"}


def replay_logs(opt_tlog: Path, comp_log: Path | None, sitl_log: Path | None, quick: bool,
                workdir: Path) -> dict:
    """The logs replay_rate times: the real tlog; the companion's MCAP of the lockstep
    flight (30 s, flown here when the lockstep stage did not run) and of a long one
    flown here (scenario 2 lengthened to 300 s, 60 s with --quick: the rate once under
    way, where the 30 s log shows the fixed costs too); a 100 Hz ground-station tlog of
    the 30 s flight (sitl.tools.tlog_export, the flight repeated to 300 s, 60 s with --quick)."""
    from .tlog_export import export_tlog
    if comp_log is None or sitl_log is None:
        comp_log, sitl_log = _fly_lpv(workdir, "replay_flight", None)
    long_comp, _ = _fly_lpv(workdir, "replay_long_flight",
                            60.0 if quick else LONG_FLIGHT_S)
    tlog100 = workdir / "gcs_100hz.tlog"
    export_tlog(Path(sitl_log), tlog100, repeat=2 if quick else 10)
    return {"tlog": opt_tlog, "companion_mcap": Path(comp_log),
            "companion_mcap_long": long_comp, "tlog_100hz": tlog100}


def bench_replay(logs: dict, repeats: int, workdir: Path) -> dict:
    out = {}
    prog = Progress("replay", repeats * len(logs))
    for name, path in logs.items():
        if path is None or not Path(path).is_file():
            out[name] = {"skipped": f"{path} not found"}
            continue
        runs = []
        for r in range(repeats):
            runs.append(_replay_once(Path(path), workdir / f"replay_{name}_{r}"))
            prog.step(name)
        rates = [x["samples_per_s"] for x in runs]
        dur = runs[0]["duration_s"]
        cpu = _replay_cpu(Path(path), workdir) if runs[0]["samples"] >= 5_000 else None
        out[name] = {"log": Path(path).name, "samples": runs[0]["samples"], "duration_s": dur,
                     "cpu_us_per_sample": cpu,
                     "samples_per_s": float(np.median(rates)), "runs": rates,
                     "realtime_x": float(np.median([dur / x["replay_wall_s"] for x in runs])),
                     "end_to_end_samples_per_s": float(np.median(
                         [x["samples"] / x["command_wall_s"] for x in runs])),
                     "end_to_end_realtime_x": float(np.median(
                         [dur / x["command_wall_s"] for x in runs])),
                     "how": "summary.json samples_per_s of lpvftc replay --no-plot (samples / "
                            "wall of reading and estimating; median of runs); realtime_x = "
                            "log duration / that wall; end to end: the whole command, "
                            "start-up and writing the outputs included"}
    return out


# --------------------------------------------------------------------------- quality


def _quality_job(job: tuple) -> tuple:
    number, controller, seed = job
    sc, af, ctrl, gains = scenario_setup(number)
    t0 = time.perf_counter()
    log = runner.run(sc, controller, seed, af, ctrl, gains)
    wall = time.perf_counter() - t0
    m = runner.metrics(sc, log)
    values = {k: m[k] for k in QUALITY_METRICS if k in m}
    values["t_conv_s"] = m["fdd"]["t_conv_s"]
    values["crashed"] = m["crashed"]
    return number, controller, seed, values, wall


def summarise_quality(results: list[tuple], seeds: list[int]) -> dict:
    """Per scenario: per controller the per-seed values (in the order of `seeds`) and
    their spread; the lpv/peer ratios seed by seed and their spread."""
    by = {(n, c, s): v for n, c, s, v, _ in results}
    walls = {}
    for n, c, _, _, w in results:
        walls.setdefault((n, c), []).append(w)
    out = {}
    for n in sorted({r[0] for r in results}):
        sc, _, _, _ = scenario_setup(n)
        ctrls = {}
        for c in QUALITY_CONTROLLERS:
            per_seed = {k: [by[(n, c, s)][k] for s in seeds] for k in QUALITY_METRICS}
            ctrls[c] = {"per_seed": per_seed,
                        "crashes": sum(1 for s in seeds if by[(n, c, s)]["crashed"]),
                        "stats": {k: spread(v) for k, v in per_seed.items()},
                        "run_wall_s_median": float(np.median(walls[(n, c)]))}
        ratios = {}
        for peer in PEERS:
            ratios[peer] = {}
            for k in QUALITY_METRICS:
                r = paired_ratios(ctrls["lpv"]["per_seed"][k], ctrls[peer]["per_seed"][k])
                ratios[peer][k] = {"per_seed": r, **spread(r),
                                   "lpv_lower_frac": (sum(1 for x in r if x is not None
                                                          and x < 1.0) / len(r))}
        out[str(n)] = {"title": sc.title, "seeds": list(seeds), "controllers": ctrls,
                       "ratios_lpv_to": ratios}
    return out


def bench_quality(n_seeds: int, jobs: int) -> dict:
    seeds = list(range(1, n_seeds + 1))
    work = [(n, c, s) for n in QUALITY_SCENARIOS for s in seeds for c in QUALITY_CONTROLLERS]
    prog = Progress("quality", len(work))
    results = []
    t0 = time.perf_counter()
    if jobs > 1:
        with multiprocessing.get_context("fork").Pool(jobs) as pool:
            for r in pool.imap_unordered(_quality_job, work):
                results.append(r)
                prog.step(f"scenario {r[0]} {r[1]} seed {r[2]}")
    else:
        for job in work:
            results.append(_quality_job(job))
            prog.step(f"scenario {job[0]} {job[1]} seed {job[2]}")
    return {"controllers": list(QUALITY_CONTROLLERS), "metrics": list(QUALITY_METRICS),
            "seeds": seeds, "jobs": jobs, "runs": len(results),
            "wall_s": time.perf_counter() - t0, "std": "sample standard deviation (ddof 1)",
            "ratio": "lpv / peer on the same seed, then median and spread of the ratios",
            "scenarios": summarise_quality(results, seeds)}


# --------------------------------------------------------------------------- machine


def _version(dist: str):
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def _git(*args) -> str | None:
    try:
        res = subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True,
                             timeout=30)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return res.stdout.strip() if res.returncode == 0 else None


def machine() -> dict:
    cpu = platform.processor() or None
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    status = _git("status", "--porcelain", "--untracked-files=no")
    return {"cpu_model": cpu, "cores": os.cpu_count(),
            "cores_usable": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
            else os.cpu_count(),
            "platform": platform.platform(), "python": platform.python_version(),
            "numpy": np.__version__, "scipy": _version("scipy"),
            "pymavlink": _version("pymavlink"), "cvxpy": _version("cvxpy"),
            "osqp": _version("osqp"), "git_commit": _git("rev-parse", "HEAD"),
            "git_dirty": None if status is None else bool(status),
            "load_avg_start": list(os.getloadavg()) if hasattr(os, "getloadavg") else None}


# --------------------------------------------------------------------------- report


def _f(v, digits: int = 3) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, int):
        return str(v)
    if v == 0 or 1e-3 <= abs(v) < 1e6:
        return f"{v:.{digits}g}" if abs(v) < 10 ** digits else f"{v:.0f}"
    return f"{v:.{digits}g}"


def _table(head: list[str], rows: list[list]) -> list[str]:
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    lines += ["| " + " | ".join(_f(c) if not isinstance(c, str) else c for c in r) + " |"
              for r in rows]
    return lines + [""]


def _ok(doc: dict, key: str):
    """A stage's figures, or None when it did not run or failed."""
    v = doc.get(key)
    return None if not isinstance(v, dict) or "error" in v else v


def format_report(doc: dict) -> str:
    """The tables of a bench document, in markdown."""
    mc = doc["machine"]
    out = [f"# lpvftc bench{' --quick' if doc['quick'] else ''}", "",
           f"{mc['cpu_model']}, {mc['cores']} cores; Python {mc['python']}, numpy "
           f"{mc['numpy']}; commit {(mc['git_commit'] or '?')[:10]}"
           f"{' (dirty)' if mc['git_dirty'] else ''}; load average at start "
           f"{', '.join(f'{x:.2f}' for x in mc['load_avg_start'] or [])}", ""]
    cs = _ok(doc, "control_step_us")
    if cs:
        out += [f"## control_step_us (scenario {cs['scenario']}, closed loop, seeds "
                f"{cs['seeds'][0]}-{cs['seeds'][-1]})", ""]
        rows = [[c, s["n"], s["p50"], s["p99"], s["max"], 100 * s["fraction_of_period_p50"],
                 100 * s["fraction_of_period_p99"]] for c, s in cs["controllers"].items()]
        out += _table(["controller", "steps", "p50 us", "p99 us", "max us",
                       "p50 % of 10 ms", "p99 % of 10 ms"], rows)
        parts = cs["parts"]
        names = list(PARTS) + ["estimation_part"]
        rows = [[p, parts[p].get("n", "-"), parts[p].get("p50"), parts[p].get("p99"),
                 parts[p].get("p99_best_of_passes"),
                 parts[p].get("via", parts[p].get("skipped", ""))] for p in names
                if p in parts]
        rep = cs["controllers"]["lpv"].get("replayed")
        if rep:
            rows.append(["whole step (lpv)", rep["n"], rep["p50"], rep["p99"],
                         rep.get("p99_best_of_passes"), rep["via"]])
        rows.append(["sum of the five part p50", "", parts["sum_of_p50"], "", "", ""])
        slow = (rep or {}).get("slowest_inputs") or []
        out += [f"Parts alone (lpv), re-timed in passes on the inputs they got in the closed "
                f"loop (seed {parts['recorded_from']['seed']}); best of passes: the p99 over "
                "inputs of each input's fastest pass (preemption removed):", ""]
        out += _table(["part", "calls", "p50 us", "p99 us", "p99 best of passes us", "timed"],
                      rows)
        if slow:
            sat = [r for r in slow if r["saturated"]]
            out += ["Slowest steps in their fastest pass: "
                    + ", ".join(f"t = {_f(r['t_s'])} s {_f(r['best_us'])} us"
                                + (" (saturated)" if r["saturated"] else "")
                                for r in slow[:8])
                    + f"; {len(sat)} of the {len(slow)} slowest saturated the allocation "
                    f"({parts['allocation'].get('saturated_inputs')} saturated steps in all).",
                    ""]
    ll = _ok(doc, "loop_latency_us")
    if ll:
        out += ["## loop_latency_us (loopback UDP, real companion process)", ""]
        rows = [[k, r["samples"], r["latency_us"]["p50"], r["latency_us"]["p99"],
                 r["latency_us"]["max"], r["late"], r["missing"]]
                for k, r in ll["at_100hz"].items()]
        w = ll.get("companion_work_in_process_us")
        if w:
            rows.append(["(lpv work in process, no wake-up)", w["n"], w["p50"], w["p99"],
                         w["max"], "", ""])
        out += _table(["companion at 100 Hz", "samples", "p50 us", "p99 us", "max us", "late",
                       "missing"], rows)
        rows = [[r["rate_hz"], r["samples"], r["latency_us"]["p50"], r["latency_us"]["p99"],
                 r["late"], r["missing"], r["sender_lag_us"]["p99"], r.get("sender_late"),
                 "yes" if r["sustained"] else "no"] for r in ll["search"]]
        out += _table(["rate Hz", "samples", "p50 us", "p99 us", "late", "missing",
                       "sender lag p99 us", "sent late", "sustained"], rows)
        out += [f"Highest rate sustained: {_f(ll.get('max_sustained_hz'))} Hz (missed <= "
                f"{ll['miss_tolerance']:.1%} of samples; with no miss at all: "
                f"{_f(ll.get('max_hz_zero_misses'))} Hz).", ""]
    sr = _ok(doc, "sim_rtf")
    if sr:
        out += [f"## sim_rtf (scenario {sr['scenario']} in process, plant at "
                f"{sr['physics_hz']} Hz, median of {sr['repeats']})", ""]
        out += _table(["controller", "rtf"], [[c, v["median"]]
                                             for c, v in sr["controllers"].items()])
    lr = _ok(doc, "lockstep_rtf")
    if lr:
        out += ["## lockstep_rtf (UDP lockstep, two processes)", ""]
        out += _table(["controller", "rtf", "rtf with process start", "lockstep timeouts"],
                      [[c, v["rtf"], v["rtf_with_process_start"], v["lockstep_timeouts"]]
                       for c, v in lr["controllers"].items()])
    sy = _ok(doc, "synth_s")
    if sy:
        out += ["## synth_s (gains.synth.synthesize, wall)", ""]
        out += _table(["design", "mode", "wall s", "controller solve s", "observer solve s"],
                      [[d, m, r.get("wall_s"), r.get("controller_solve_s"),
                        r.get("observer_solve_s")] for d, row in sy.items()
                       for m, r in row.items()])
    rp = _ok(doc, "replay_rate")
    if rp:
        out += ["## replay_rate (lpvftc replay)", ""]
        out += _table(["log", "samples", "log s", "samples/s", "x real time",
                       "end to end samples/s", "end to end x real time"],
                      [[k, v.get("samples"), v.get("duration_s"), v.get("samples_per_s"),
                        v.get("realtime_x"), v.get("end_to_end_samples_per_s"),
                        v.get("end_to_end_realtime_x")] if "skipped" not in v
                       else [k, v["skipped"], None, None, None, None, None]
                       for k, v in rp.items()])
        cpu_rows = [[k, c["estimation"], c["reader"], c["writer"],
                     c["estimation"] + c["reader"] + c["writer"]]
                    for k, v in rp.items() if (c := v.get("cpu_us_per_sample"))]
        if cpu_rows:
            out += ["CPU time per sample of each process (the logs of 5,000 samples and "
                    "more; resource.getrusage around companion.apps.replay):", ""]
            out += _table(["log", "estimation us", "reader child us", "writer us",
                           "sum us"], cpu_rows)
    q = _ok(doc, "quality")
    if q:
        out += [f"## quality (in process, seeds {q['seeds'][0]}-{q['seeds'][-1]}: mean ± "
                "std [min, max])", ""]
        for n, sc in q["scenarios"].items():
            out += [f"Scenario {n}: {sc['title']}", ""]
            rows = []
            for c, v in sc["controllers"].items():
                cells = [c, v["crashes"]]
                for k in QUALITY_METRICS:
                    s = v["stats"][k]
                    cells.append("-" if s["mean"] is None else
                                 f"{_f(s['mean'])} ± {_f(s['std'], 2)} "
                                 f"[{_f(s['min'])}, {_f(s['max'])}]")
                rows.append(cells)
            out += _table(["controller", "crashes"] + list(QUALITY_METRICS), rows)
            rows = []
            for peer, rk in sc["ratios_lpv_to"].items():
                cells = [f"lpv / {peer}"]
                for k in QUALITY_METRICS:
                    s = rk[k]
                    cells.append("-" if s["median"] is None else
                                 f"{_f(s['median'])} [{_f(s['min'])}, {_f(s['max'])}]")
                rows.append(cells)
            out += ["Ratios seed by seed, median [min, max]:", ""]
            out += _table(["ratio"] + list(QUALITY_METRICS), rows)
    for key, v in doc.items():
        if isinstance(v, dict) and "error" in v:
            out += [f"## {key}: FAILED", "", v["error"], ""]
    if doc.get("targets"):
        out += ["## targets (issue 6)", ""]
        out += _table(["target", "limit", "value", "result", "value / limit"],
                      [[t["target"], f"{t['op']} {_f(t['limit'])} {t['unit']}", t["value"],
                        "-" if t["pass"] is None else ("pass" if t["pass"] else "MISS"),
                        t["ratio_to_limit"]] for t in doc["targets"]])
    return "\n".join(out)


# --------------------------------------------------------------------------- CLI


class _ArgParser(argparse.ArgumentParser):
    def error(self, message):
        raise ConfigError(message)


def build_parser() -> argparse.ArgumentParser:
    ap = _ArgParser(prog="lpvftc bench", description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", type=Path, required=True, metavar="FILE",
                    help="write every figure here (JSON)")
    ap.add_argument("--quick", action="store_true",
                    help="reduced: fewer steps and samples, 3 seeds, no synthesis")
    ap.add_argument("--only", default=None,
                    help=f"comma-separated stages out of {', '.join(STAGES)}")
    ap.add_argument("--seeds", type=int, default=None,
                    help="quality seeds per scenario (default 20, 3 with --quick)")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1,
                    help="processes for the quality campaign (default: all cores)")
    ap.add_argument("--tlog", type=Path, default=DEFAULT_TLOG,
                    help="MAVLink tlog for replay_rate (default ../shared/data/"
                         "dronekit-flight.tlog)")
    ap.add_argument("--miss-tolerance", type=float, default=0.001,
                    help="loop rate: fraction of samples allowed to miss their deadline")
    return ap


@dataclass(frozen=True)
class Options:
    json: Path
    quick: bool
    stages: tuple
    seeds: int
    jobs: int
    tlog: Path
    miss_tolerance: float


def parse_options(argv: list[str]) -> Options:
    a = build_parser().parse_args(argv)
    stages = STAGES if a.only is None else tuple(s.strip() for s in a.only.split(",")
                                                 if s.strip())
    bad = [s for s in stages if s not in STAGES]
    if bad or not stages:
        raise ConfigError(f"--only: unknown stage '{bad[0] if bad else a.only}' (choose from "
                          f"{', '.join(STAGES)})")
    if a.quick:
        stages = tuple(s for s in stages if s != "synth")
        if not stages:
            raise ConfigError("--quick skips the synthesis: nothing left to run")
    seeds = a.seeds if a.seeds is not None else (3 if a.quick else 20)
    if not 1 <= seeds <= 1000:
        raise ConfigError(f"--seeds {seeds} is out of range [1, 1000]")
    if not 1 <= a.jobs <= 256:
        raise ConfigError(f"--jobs {a.jobs} is out of range [1, 256]")
    if not (math.isfinite(a.miss_tolerance) and 0.0 <= a.miss_tolerance < 0.5):
        raise ConfigError(f"--miss-tolerance {a.miss_tolerance} is out of range [0, 0.5)")
    target = a.json
    if target.is_dir():
        raise ConfigError(f"--json {target}: is a folder")
    parent = target.parent if str(target.parent) else Path(".")
    if not parent.is_dir():
        raise ConfigError(f"--json {target}: folder {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise ConfigError(f"--json {target}: folder {parent} is not writable")
    return Options(json=target, quick=a.quick, stages=stages, seeds=seeds, jobs=a.jobs,
                   tlog=a.tlog, miss_tolerance=a.miss_tolerance)


def _clean(v):
    """JSON-safe: numpy scalars to Python, non-finite floats to None."""
    if isinstance(v, dict):
        return {str(k): _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    if isinstance(v, np.ndarray):
        return _clean(v.tolist())
    if isinstance(v, (np.bool_, bool)):
        return bool(v)
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, (float, np.floating)):
        f = float(v)
        return f if math.isfinite(f) else None
    return v


def write_json(path: Path, doc: dict) -> None:
    """Write atomically (a temporary file beside it, then rename), so a failed write
    leaves any earlier file whole."""
    text = json.dumps(_clean(doc), indent=1) + "\n"
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    except OSError as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        fd, keep = tempfile.mkstemp(prefix="lpvftc-bench-", suffix=".json")
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        raise ConfigError(f"--json {path}: cannot write ({exc.strerror or exc}); "
                          f"the results are in {keep}") from None


def _run_stages(opt: Options, doc: dict, workdir: Path) -> list[str]:
    """Run the chosen stages into `doc`; a stage that fails (a process that does not
    start, a run that fails) is recorded as {"error": ...} and the others still run.
    Returns the names of the failed stages."""
    steps = [1] if opt.quick else [1, 2, 3, 4]

    def replay():
        comp = _dig(doc, ("lockstep_rtf", "controllers", "lpv", "companion_log"))
        sitl = _dig(doc, ("lockstep_rtf", "controllers", "lpv", "sitl_log"))
        logs = replay_logs(opt.tlog, comp and Path(comp), sitl and Path(sitl), opt.quick,
                           workdir)
        return bench_replay(logs, 1 if opt.quick else REPLAY_REPEATS, workdir)

    table = (
        ("control_step", "control_step_us",
         lambda: bench_control_step(steps, 6000 if opt.quick else 10000)),
        ("loop_latency", "loop_latency_us",
         lambda: bench_loop_latency(opt.quick, workdir, opt.miss_tolerance)),
        ("sim_rtf", "sim_rtf", lambda: bench_sim_rtf(1 if opt.quick else 3)),
        ("lockstep_rtf", "lockstep_rtf",
         lambda: bench_lockstep_rtf(["lpv"] if opt.quick else ["lpv", "baseline"], workdir)),
        ("synth", "synth_s", bench_synth),
        ("replay", "replay_rate", replay),
        ("quality", "quality", lambda: bench_quality(opt.seeds, opt.jobs)),
    )
    failed = []
    for stage, key, run in table:
        if stage not in opt.stages:
            continue
        try:
            doc[key] = run()
        except (RuntimeError, OSError, subprocess.SubprocessError, ConfigError) as exc:
            text = " ".join(str(exc).split())[:300] or type(exc).__name__
            doc[key] = {"error": text}
            failed.append(stage)
            say(f"stage {stage} failed: {text}")
    for v in (_dig(doc, ("lockstep_rtf", "controllers")) or {}).values():
        for key in ("companion_log", "sitl_log"):
            if isinstance(v, dict) and key in v:
                v[key] = Path(v[key]).name                        # in the temporary folder
    return failed


def main(argv: list[str]) -> int:
    """0: every stage ran (targets missed or not); 1: a stage failed (its error is in
    the JSON, the other stages' figures too); 2: bad options."""
    opt = parse_options(argv)
    t0 = time.perf_counter()
    doc = {"format": "lpvftc-bench/1", "quick": opt.quick,
           "command": " ".join(["lpvftc", "bench", *argv]),
           "started_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
           "stages": list(opt.stages), "machine": machine()}
    say(f"stages {', '.join(opt.stages)}{' (quick)' if opt.quick else ''}")
    try:
        with tempfile.TemporaryDirectory(prefix="lpvftc-bench-") as tmp:
            failed = _run_stages(opt, doc, Path(tmp))
    except KeyboardInterrupt:
        doc["interrupted"] = True
        write_json(opt.json, doc)
        say(f"interrupted: the stages done so far are in {opt.json}")
        raise
    doc["failed_stages"] = failed
    doc["targets"] = evaluate_targets(doc)
    doc["wall_s"] = time.perf_counter() - t0
    doc["machine"]["load_avg_end"] = list(os.getloadavg()) if hasattr(os, "getloadavg") \
        else None
    print(format_report(doc))
    write_json(opt.json, doc)
    met = sum(1 for t in doc["targets"] if t["pass"] is True)
    missed = sum(1 for t in doc["targets"] if t["pass"] is False)
    say(f"wrote {opt.json} in {doc['wall_s']:.0f} s; {met} targets met, {missed} missed"
        + (f"; failed stages: {', '.join(failed)}" if failed else ""))
    return 1 if failed else 0

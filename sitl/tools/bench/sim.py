"""Stages sim_rtf and lockstep_rtf: sim seconds per wall second of the whole loop.

sim_rtf: sitl.sim.runner.run (the plant at its physics rate plus the controller, in
process) per controller. lockstep_rtf: the vehicle's steps per wall second over UDP in
lockstep (sitl.sim.udp_run: two processes), divided by the control rate.

Reference: the bare plant, `bare_plant_rtf`: sitl.sim.plant.advance (RK4 at the physics
rate, with ground contact) on its own over the same scenario, at the hover trim,
without controller, sensing or logging. It is timed right before each controller run
(sim_rtf) and before and after the lockstep run, and every rtf is also given as a
ratio to it: the fraction of the bare plant's speed the whole loop keeps.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from companion.core.config import DEFAULT_AIRFRAME, DEFAULT_CONTROLLER
from companion.logs.mcaplog import read_messages
from sitl.sim import plant, runner
from sitl.sim.scenario_config import truth_at

from .common import (GAINS_DIR, QUALITY_CONTROLLERS, STEP_SCENARIO, Progress, median_ratio,
                     paired_ratios, scenario_setup)

BARE_HOW = ("sitl.sim.plant.advance on its own (RK4 at the physics rate, ground contact), "
            "hover trim of the scenario's start, no controller, sensing or logging")


def bare_plant_rtf(number: int) -> float:
    """Sim s per wall s of the plant alone over scenario `number`'s duration."""
    sc, af, _, _ = scenario_setup(number)
    a, battery = af.airframe, af.battery
    truth = truth_at(sc, 0.0)
    s = plant.hover_state(a, battery, truth, pos_m=np.asarray(sc.initial_pos_m, dtype=float))
    u = plant.hover_pwm(a, battery, truth)
    dt = 1.0 / sc.control_hz
    n = int(round(sc.duration_s * sc.control_hz)) + 1
    t0 = time.perf_counter()
    for _ in range(n):
        s = plant.advance(s, u, dt, sc.n_sub, a, battery, truth)
    return sc.duration_s / (time.perf_counter() - t0)


def bench_sim_rtf(repeats: int) -> dict:
    sc, af, ctrl, gains = scenario_setup(STEP_SCENARIO)
    walls = {c: [] for c in QUALITY_CONTROLLERS}
    bare = {c: [] for c in QUALITY_CONTROLLERS}
    prog = Progress("sim_rtf", repeats * len(QUALITY_CONTROLLERS))
    for r in range(repeats):
        for c in QUALITY_CONTROLLERS:                  # interleaved, each after its reference
            bare[c].append(bare_plant_rtf(STEP_SCENARIO))
            t0 = time.perf_counter()
            runner.run(sc, c, r + 1, af, ctrl, gains)
            walls[c].append(time.perf_counter() - t0)
            prog.step(c)
    ctrls = {}
    for c, w in walls.items():
        rtf = [sc.duration_s / x for x in w]
        ctrls[c] = {"wall_s": w, "rtf": rtf, "median": float(np.median(rtf)),
                    "bare_plant_rtf": bare[c],
                    "ratio_to_bare_plant": paired_ratios(rtf, bare[c]),
                    "ratio_to_bare_plant_median": median_ratio(rtf, bare[c])}
    every_bare = [x for c in QUALITY_CONTROLLERS for x in bare[c]]
    return {"scenario": STEP_SCENARIO, "sim_s": sc.duration_s, "physics_hz": sc.physics_hz,
            "control_hz": sc.control_hz, "repeats": repeats,
            "reference": {"how": BARE_HOW, "median_rtf": float(np.median(every_bare))},
            "controllers": ctrls}


def bench_lockstep_rtf(controllers: list[str], workdir: Path) -> dict:
    from sitl.sim.udp_run import run_udp
    sc, af, _, _ = scenario_setup(STEP_SCENARIO)
    out = {"scenario": STEP_SCENARIO, "how": "sitl.sim.udp_run.run_udp (lpvftc sitl --lockstep "
           "and lpvftc companion, both logging MCAP); rtf = the vehicle's /stats "
           "steps_per_wall_s / control_hz", "reference": BARE_HOW + "; timed before and "
           "after each lockstep run, their mean", "controllers": {}}
    lockdir = workdir / "lockstep"
    lockdir.mkdir(exist_ok=True)
    prog = Progress("lockstep_rtf", len(controllers))
    for c in controllers:
        bare_before = bare_plant_rtf(STEP_SCENARIO)
        log, info = run_udp(sc, str(STEP_SCENARIO), c, 1, lockdir, GAINS_DIR / sc.gains,
                            DEFAULT_AIRFRAME, DEFAULT_CONTROLLER)
        bare = 0.5 * (bare_before + bare_plant_rtf(STEP_SCENARIO))
        stats = next((m for topic, _, m in read_messages(lockdir / info["sitl_log"])
                      if topic == "/stats"), {})
        sps = stats.get("steps_per_wall_s")
        rtf = sps / sc.control_hz if sps else None
        out["controllers"][c] = {
            "rtf": rtf, "steps": stats.get("steps"),
            "lockstep_timeouts": stats.get("lockstep_timeouts"),
            "rtf_with_process_start": info["sim_s"] / info["wall_s"],
            "bare_plant_rtf": bare,
            "ratio_to_bare_plant": None if rtf is None else rtf / bare,
            "ise_pos_m2s": runner.metrics(sc, log)["ise_pos_m2s"],
            "companion_log": str(lockdir / info["companion_log"]),
            "sitl_log": str(lockdir / info["sitl_log"])}
        prog.step(c)
    return out

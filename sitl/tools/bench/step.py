"""Stage control_step: the companion's step in closed loop, and each of its parts.

The step of sitl.sim.runner (scenario 2) with every call timed, >= 3,001 steps per seed
for lpv and for its reference, baseline's step, flown seed by seed alternately (the
ratio lpv / baseline is what compares across machines); then each part alone (state
estimate, fault estimate, scheduling weights, gain interpolation, allocation) re-timed
on the very inputs the step gave it in that closed loop, recorded by probes on the
public functions the step calls.
"""
from __future__ import annotations

import time

import numpy as np

from companion.core import allocation, control, estimator, scheduling, state_estimator
from sitl.sim import runner

from .common import (STEP_SCENARIO, Progress, _recorded, _timed, patched, percentiles,
                     ratio, runner_step_functions, scenario_setup)

STEP_CONTROLLERS = ("lpv", "baseline")             # lpv and its reference
PART_PROBES = (("state_estimate", state_estimator, "step_steady_screened"),
               ("fault_estimate", estimator, "update_fast"),
               ("weights", control, "_weights_fast"),
               ("allocation", allocation, "allocate_pwm"))
PARTS = ("state_estimate", "fault_estimate", "weights", "gain", "allocation")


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


def _step_stats(rs: list, period_us: float) -> dict:
    """Percentiles in us of every timed step of the runs of one controller."""
    ns = [t for r in rs for t in r["ns"]]
    stats = {k: (v / 1000.0 if k not in ("n",) and v is not None else v)
             for k, v in percentiles(ns).items()}
    wall = sum(r["wall_s"] for r in rs)
    stats.update(fraction_of_period_p50=stats["p50"] / period_us,
                 fraction_of_period_p99=stats["p99"] / period_us,
                 share_of_sim_wall=sum(ns) / 1e9 / wall if wall > 0 else None,
                 steps_per_run=[r["steps"] for r in rs])
    return stats


def bench_control_step(seeds: list[int], min_part_samples: int) -> dict:
    sc, _, _, _ = scenario_setup(STEP_SCENARIO)
    period_us = 1e6 / sc.control_hz
    prog = Progress("control_step", len(seeds) * len(STEP_CONTROLLERS) + 1 + len(PARTS))
    runs = {c: [] for c in STEP_CONTROLLERS}
    for seed in seeds:                    # alternated: lpv and its reference share the load
        for c in STEP_CONTROLLERS:
            runs[c].append(_closed_loop_timed(STEP_SCENARIO, c, seed))
            prog.step(f"{c} seed {seed}")
    out = {"scenario": STEP_SCENARIO, "seeds": seeds, "period_us": period_us,
           "timer": "time.perf_counter_ns around each call of "
                    + ", ".join(f"sitl.sim.runner.{n}" for n in runner_step_functions()),
           "reference": "baseline's step in the same closed loop, seed by seed alternated "
                        "with lpv's", "controllers": {}}
    for c, rs in runs.items():
        out["controllers"][c] = _step_stats(rs, period_us)
    lpv, base = out["controllers"]["lpv"], out["controllers"]["baseline"]
    out["ratio_lpv_to_baseline_p50"] = lpv["p50"] / base["p50"]
    out["ratio_lpv_to_baseline_p99"] = lpv["p99"] / base["p99"]
    out["parts"] = _bench_parts(out, runs["lpv"][0]["ise_pos_m2s"], seeds[0],
                                min_part_samples, prog)
    return out


def _time_probed_parts(parts: dict, calls: dict, outs: list, min_samples: int,
                       prog: Progress) -> None:
    """Each probed part alone, on the inputs it got in closed loop, into parts."""
    _, af, _, gains = scenario_setup(STEP_SCENARIO)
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
        ns = _time_calls(fn, recorded, min_samples)
        parts[part] = {"via": via, "inputs": len(recorded), **timing_stats(ns, len(recorded))}
        if part == "allocation":
            sat = [(a, k) for a, k, r in calls[part] if r[1]]
            parts[part]["saturated_inputs"] = len(sat)
            parts[part]["saturated_only"] = timing_stats(
                _time_calls(fn, sat, 20 * len(sat)), len(sat)) if sat else None
        prog.step(part)


def _time_gain(parts: dict, outs: list, min_samples: int) -> None:
    sc, af, ctrl, gains = scenario_setup(STEP_SCENARIO)
    p_lpv = control.make_params("lpv", af, ctrl, gains, 1.0 / sc.control_hz,
                                sc.announced_mass_kg)
    mus = _gain_inputs(outs, gains)
    args = [((mu, gains.K, p_lpv.vertex_eff, p_lpv.km_mix_v), {}) for mu in mus]
    ns = _time_calls(_interpolate_gain, args, min_samples)
    same = sum(1 for o in outs if len(o.mu) == gains.K.shape[0] and np.any(o.mu)
               and np.allclose(_interpolate_gain(o.mu, gains.K, p_lpv.vertex_eff,
                                                 p_lpv.km_mix_v)[0], o.K, rtol=1e-12,
                               atol=1e-12))
    parts["gain"] = {"via": "companion.core.scheduling.interpolate (K) and the wrench gain G",
                     "inputs": len(mus), "matches_step_K": same, **timing_stats(ns, len(mus))}


def _time_whole_step(out: dict, parts: dict, steps: list, outs: list,
                     min_samples: int) -> None:
    """The whole step again, replayed on its recorded inputs (the same calls, in
    passes), and the estimation part alone (control.estimate_step) on the same inputs."""
    fns = runner_step_functions()
    if len(fns) != 1:
        return
    (name, fn), = fns.items()
    rec = [(a, k) for a, k, _ in steps]
    ns = _time_calls(fn, rec, min_samples)
    out["controllers"]["lpv"]["replayed"] = {"via": f"sitl.sim.runner.{name}",
                                             "inputs": len(rec), **timing_stats(ns, len(rec)),
                                             "slowest_inputs": _slowest(ns, rec, outs)}
    if name == "control_step" and hasattr(control, "estimate_step"):
        est_rec = [((a[0], a[1], a[3], a[4]), {}) for a, _, _ in steps]
        try:
            ns = _time_calls(control.estimate_step, est_rec, min_samples)
        except TypeError as exc:      # its signature changed: say so, time the rest
            parts["estimation_part"] = {"skipped": f"control.estimate_step: {exc}"}
        else:
            parts["estimation_part"] = {
                "via": "companion.core.control.estimate_step (state, fault estimate, voltage, "
                       "detection; overlaps the parts above)", "inputs": len(est_rec),
                **timing_stats(ns, len(est_rec))}


def _bench_parts(out: dict, timed_ise: float, seed: int, min_samples: int,
                 prog: Progress) -> dict:
    """Each part alone, on the inputs it got in closed loop (lpv, the first seed); each
    part's p50 also as a ratio to the reference step's (baseline's) p50."""
    calls, steps, outs, ise_rec = _record_parts(STEP_SCENARIO, seed)
    prog.step("parts recorded")
    parts = {"recorded_from": {"controller": "lpv", "scenario": STEP_SCENARIO,
                               "seed": seed, "steps": len(outs),
                               # the probes only record: the flight must be the same
                               "same_flight_as_timed_run": ise_rec == timed_ise},
             "min_samples": min_samples}
    _time_probed_parts(parts, calls, outs, min_samples, prog)
    _time_gain(parts, outs, min_samples)
    prog.step("gain")
    _time_whole_step(out, parts, steps, outs, min_samples)
    ref_p50 = out["controllers"]["baseline"]["p50"]
    for p in list(PARTS) + ["estimation_part"]:
        if "p50" in parts.get(p, {}):
            parts[p]["ratio_p50_to_baseline_step_p50"] = ratio(parts[p]["p50"], ref_p50)
    done = [p for p in PARTS if "p50" in parts.get(p, {})]
    parts["sum_of_p50"] = sum(parts[p]["p50"] for p in done)
    parts["step_p50_minus_sum_of_part_p50"] = \
        out["controllers"]["lpv"]["p50"] - parts["sum_of_p50"]
    clock = time.perf_counter_ns
    overhead = []
    for _ in range(10000):
        t0 = clock()
        overhead.append(clock() - t0)
    parts["timer_overhead_us_p50"] = float(np.median(overhead)) / 1000.0
    return parts

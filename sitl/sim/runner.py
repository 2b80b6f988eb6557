"""In-process scenario runs: the nonlinear plant and the companion's control step in one
loop, and the metrics of `metrics.json`.

The loop is the same as over MAVLink, without the wire: each control period the plant
is measured (noise from a seeded Generator), the measurement and any payload
announcement go to `companion.core.control.control_step`, and its command is held over the
period while the plant integrates at the physics rate. The truth (fault, mass, voltage)
is read here only to feed the `oracle` controller and to score; the vehicle itself (its
mismatch, pack, actuation delay and failure judge) is `sitl.sim.flight.Flight`, the
same object the MAVLink vehicle flies.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.core.config import STATE_NAMES, AirframeConfig, ControllerConfig
from companion.core.control import (Measurement, OracleTruth, Setpoint, control_step,
                                    initial_state, make_params)
from . import failure
from .event_metrics import per_event
from .flight import Flight
from .scenario_config import Scenario, announcements, events, reference_at
from .sensing import sense

CONV_TOL = 0.03                 # an estimate has converged within this of the truth
FINAL_WINDOW_S = 5.0            # z_final_err_m averages over the last 5 s


@dataclass(frozen=True)
class RunLog:
    """Time series of one run, one row per control period (arrays of shape (n, ...))."""
    controller: str
    t_s: np.ndarray
    x_true: np.ndarray       # (n, 12) plant state, paper frame
    x_hat: np.ndarray        # (n, 12) controller's state estimate
    ref_pos: np.ndarray      # (n, 3)
    ref_yaw: np.ndarray      # (n,)
    u_pwm: np.ndarray        # (n, 4)
    fault_true: np.ndarray   # (n, 4)
    mass_true: np.ndarray    # (n,)
    voltage_true: np.ndarray # (n,)
    l_hat: np.ndarray        # (n, 4) NaN where the controller does not estimate
    eff_used: np.ndarray     # (n, 4)
    mass_used: np.ndarray    # (n,)
    eff_v: np.ndarray        # (n,)
    detected: np.ndarray     # (n,) bool
    saturated: np.ndarray    # (n,) bool
    crashed: bool            # the run failed (sitl.sim.failure); kept under this name
    crash_reason: str        # the failure's name ('' while it survived)
    t_detect_s: float
    t_fail_s: float          # when the failure was seen (end of its period), NaN if none
    detect_band: float       # the companion's detection band and dwell (controller
    detect_dwell_s: float    # config [detection]), for the per-event metrics


def run(sc: Scenario, controller: str, seed: int, af: AirframeConfig, ctrl: ControllerConfig,
        gains) -> RunLog:
    """Fly scenario `sc` with `controller`; the same seed gives the same noise and the
    same vehicle (sitl.sim.flight) for every controller (the runs are paired)."""
    rng = np.random.default_rng(seed)
    a = af.airframe
    dt = 1.0 / sc.control_hz
    n = int(round(sc.duration_s * sc.control_hz)) + 1
    measured_idx = [STATE_NAMES.index(name) for name in sc.noise.measured]
    noise_std = np.asarray(sc.noise.std, dtype=float)
    flight = Flight(sc, af, seed)
    params = make_params(controller, af, ctrl, gains, dt, sc.announced_mass_kg)

    cols = {k: [] for k in ("t", "x", "xh", "rp", "ry", "u", "f", "m", "v", "l", "e", "mu",
                            "ev", "det", "sat")}
    cs = None
    t_detect = math.nan
    for k in range(n):
        t = k * dt
        truth = flight.begin_period(t)
        s = flight.s
        y, v_meas = sense(s, flight.voltage_v, rng, noise_std, measured_idx)
        ann = announcements(sc, t - dt, t) if k > 0 else []
        payload = ann[-1][1] - a.mass_kg if ann else math.nan
        meas = Measurement(t_s=t, x=y, voltage_v=v_meas, payload_kg=payload)
        pos_ref, vel_ref, yaw_ref = reference_at(sc, t)
        sp = Setpoint(pos_m=np.asarray(pos_ref), vel_m_s=np.asarray(vel_ref), yaw_rad=yaw_ref)
        oracle = OracleTruth(truth.fault, truth.mass_kg, truth.voltage_v) \
            if params.spec.reads_truth else None
        if cs is None:
            cs = initial_state(params, meas)
        out, cs = control_step(cs, meas, sp, params, dt, oracle)
        t_detect = out.t_detect

        cols["t"].append(t)
        cols["x"].append(s[:12].copy())
        cols["xh"].append(out.x_hat)
        cols["rp"].append(np.asarray(pos_ref, dtype=float))
        cols["ry"].append(yaw_ref)
        cols["u"].append(out.u_pwm)
        cols["f"].append(truth.fault)
        cols["m"].append((truth.mass_kg, out.mass_kg))
        cols["v"].append(truth.voltage_v)
        cols["l"].append(out.l_hat if params.spec.estimates_faults else np.full(4, np.nan))
        cols["e"].append(out.eff_used)
        cols["ev"].append(out.eff_v)
        cols["det"].append(out.detected)
        cols["sat"].append(bool(np.any(out.u_pwm <= 1e-12) or
                                np.any(out.u_pwm >= a.pwm_max - 1e-12)))
        if flight.period(out.u_pwm, pos_ref):
            break

    m = np.array(cols["m"])
    return RunLog(
        controller=controller, t_s=np.array(cols["t"]), x_true=np.array(cols["x"]),
        x_hat=np.array(cols["xh"]), ref_pos=np.array(cols["rp"]),
        ref_yaw=np.array(cols["ry"]), u_pwm=np.array(cols["u"]),
        fault_true=np.array(cols["f"]), mass_true=m[:, 0], voltage_true=np.array(cols["v"]),
        l_hat=np.array(cols["l"]), eff_used=np.array(cols["e"]), mass_used=m[:, 1],
        eff_v=np.array(cols["ev"]), detected=np.array(cols["det"]),
        saturated=np.array(cols["sat"]), crashed=bool(flight.failure),
        crash_reason=flight.failure, t_detect_s=t_detect, t_fail_s=flight.t_fail_s,
        detect_band=ctrl.detection.band, detect_dwell_s=ctrl.detection.dwell_s)


def metrics(sc: Scenario, log: RunLog) -> dict:
    """The per-controller entry of metrics.json. Fields that do not apply are None.

    A failed run (sitl.sim.failure) says which failure and when; its position ISE holds
    the squared error of its last period from the failure to the horizon (the end of
    the last period a surviving run flies), so stopping early never scores better."""
    t = log.t_s
    pos = log.x_true[:, [0, 2, 4]]
    err = pos - log.ref_pos
    after = t >= sc.t_fault_s - 1e-9
    dt = 1.0 / sc.control_hz
    start = sc.t_fault_s  # "fault" or, for metrics_from = "takeoff", the take-off time
    from_start = t >= start - 1e-9
    ise = float(np.sum(np.sum(err[from_start] ** 2, axis=1)) * dt) if from_start.any() else None
    if log.crashed and t.size:
        held = failure.held_error_ise(float(np.sum(err[-1] ** 2)), max(log.t_fail_s, start),
                                      sc.duration_s + dt)
        ise = (ise or 0.0) + held
    ev = per_event(t, log.l_hat, log.fault_true, log.mass_used, log.mass_true, log.detected,
                   events(sc), band=log.detect_band, dwell_s=log.detect_dwell_s, tol=CONV_TOL)
    out = {
        "failed": log.crashed,
        "failure": ({"name": log.crash_reason, "t_s": round(float(log.t_fail_s), 6)}
                    if log.crashed else None),
        "crashed": log.crashed,
        "crash_reason": log.crash_reason or None,
        "z_max_dev_after_fault_m": _maybe(np.max(np.abs(err[after, 2])) if after.any() else None),
        "xy_max_dev_after_fault_m": _maybe(np.max(np.linalg.norm(err[after, :2], axis=1))
                                           if after.any() else None),
        "ise_pos_m2s": ise,
        "z_final_err_m": None,
        "pwm_sat_frac": float(np.mean(log.saturated)),
        "detection_delay_s": None,
        "fdd": {"true": [float(v) for v in log.fault_true[-1]], "est_final": None,
                "t_conv_s": None},
        "events": ev["events"],
        "false_detections_before_events": ev["false_detections_before_events"],
        "rms_est_err": ev["rms_est_err"],
    }
    final = t >= t[-1] - FINAL_WINDOW_S + 1e-9
    if not log.crashed and t[-1] >= FINAL_WINDOW_S:
        out["z_final_err_m"] = float(np.mean(np.abs(err[final, 2])))
    if math.isfinite(log.t_detect_s) and sc.faults:
        out["detection_delay_s"] = float(log.t_detect_s - sc.faults[0].t_s)
    if not np.all(np.isnan(log.l_hat)):
        out["fdd"]["est_final"] = [float(v) for v in log.l_hat[-1]]
        if sc.faults:       # no fault happened: nothing to converge to
            out["fdd"]["t_conv_s"] = convergence_time(t, log.l_hat, log.fault_true,
                                                      sc.t_fault_s)
    return out


def convergence_time(t: np.ndarray, est: np.ndarray, true: np.ndarray,
                     t_fault_s: float) -> float | None:
    """Time after the fault from which every estimate stays within CONV_TOL of the
    truth until the end; None if that never happens."""
    ok = np.all(np.abs(est - true) <= CONV_TOL, axis=1)
    after = t >= t_fault_s - 1e-9
    if not after.any() or not ok[-1]:
        return None
    bad = np.nonzero(after & ~ok)[0]
    first_ok = bad[-1] + 1 if bad.size else np.nonzero(after)[0][0]
    return round(float(max(0.0, t[first_ok] - t_fault_s)), 6)


def _maybe(v):
    return None if v is None else float(v)

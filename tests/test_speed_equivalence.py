"""The fast forms of the control core and of the log reader against plain references.

The control step and the modules it calls are written for speed: Python floats for the
4-vector recursions, constants precomputed in make_params, the Kalman filter's input gain
Gd B from the structure of Gd, a screen in front of the estimator's divergence tests,
records filled without the dataclass __init__, OSQP set up without its conversions, and
an MCAP reader that cuts the records out of each chunk itself. Each is held here against
a straightforward implementation of the same equations written in this file (plain numpy,
filterpy's predict/update for the Kalman filter, explicit products and sums for the
scheduling weights and the interpolation, OSQP set up the ordinary way, mcap's own
StreamReader), on seeded random inputs, to 1e-10 (no stored numbers).

Given, when, then: given the same inputs and state, when the fast and the reference
forms run (over whole closed-loop runs for the step), then every output and every state
field agrees.
"""
from __future__ import annotations

import dataclasses
import json
import math
import struct

import numpy as np
import osqp
import pytest
import scipy.sparse as sp
from filterpy.kalman import predict as kf_predict, update as kf_update
from filterpy.kalman import predict_steadystate, update_steadystate

from companion.core import allocation, estimator, model, scheduling, state_estimator, voltage
from companion.core.control import (ControllerState, Measurement, OracleTruth, Setpoint, StepOutput,
                               control_step, estimate_step, initial_state, make_params)
from companion.core.model import IPSI, N_INTEGRALS, TRACKED

TOL = 1e-10
DT = 0.01
SEED = 20240611


def assert_same(a, b, what=""):
    """a and b agree to TOL: arrays (NaN where the other is NaN), floats, the rest ==."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        np.testing.assert_allclose(np.asarray(a, dtype=float), np.asarray(b, dtype=float),
                                   rtol=0.0, atol=TOL, err_msg=what)
    elif isinstance(a, float) or isinstance(b, float):
        if math.isnan(a) or math.isnan(b):
            assert math.isnan(a) and math.isnan(b), what
        else:
            assert abs(a - b) <= TOL, (what, a, b)
    elif isinstance(a, estimator.EstimatorState):
        # the fast state holds its matrices as flat tuples, the reference as arrays
        assert type(b) is type(a), what
        va, vb = ref_est_view(a), ref_est_view(b)
        for name in va:
            assert_same(va[name], vb[name], f"{what}.{name}")
    elif dataclasses.is_dataclass(a):
        assert type(a) is type(b), what
        for f in dataclasses.fields(a):
            assert_same(getattr(a, f.name), getattr(b, f.name), f"{what}.{f.name}")
    else:
        assert a == b, (what, a, b)


# The estimator state's numerical fields in the shapes the equations give them.
EST_SHAPES = {"l_hat": (4,), "x_f": (4,), "k_f": (4,), "phi_f": (4, 4), "M": (4, 4),
              "N": (4,), "x_obs": (12,)}


def ref_est_view(s) -> dict:
    """Every field of an EstimatorState, the numerical ones as float arrays of EST_SHAPES
    (whatever container the state keeps them in)."""
    out = {}
    for f in dataclasses.fields(s):
        v = getattr(s, f.name)
        if f.name in EST_SHAPES:
            v = np.asarray(v, dtype=float)
            assert v.size == math.prod(EST_SHAPES[f.name]), f.name
            v = v.reshape(EST_SHAPES[f.name])
        out[f.name] = v
    return out


def ref_initial_state(x0):
    """The estimator at rest on x0, in the reference's arrays."""
    x0 = np.asarray(x0, dtype=float)
    return estimator.EstimatorState(
        l_hat=np.ones(4), x_f=x0[list(model.DYNAMIC_ROWS)].copy(), k_f=np.zeros(4),
        phi_f=np.zeros((4, 4)), M=np.zeros((4, 4)), N=np.zeros(4), x_obs=x0.copy(),
        inv_mass_num=0.0, inv_mass_den=0.0, resets=0, last_reset="")


# --------------------------------------------------------------------------- references


def ref_regressor(p: estimator.EstimatorParams, x, u, eff_v, mass_kg):
    """Phi = diag(c/m, 1/Iy, 1/Ix, 1/Iz) Km Mix diag(eff_v u), k(x) of the estimator."""
    c = math.cos(x[model.ITHETA]) * math.cos(x[model.IPHI])
    b = np.array([c / mass_kg, p.inv_inertia[0], p.inv_inertia[1], p.inv_inertia[2]])
    phi = b[:, None] * p.km_mix * (eff_v * u)[None, :]
    known = np.array([-p.gravity_m_s2 - p.drag[0] * x[model.IVZ] / mass_kg,
                      -p.drag[1] * x[model.IQ] * p.inv_inertia[0],
                      -p.drag[2] * x[model.IP] * p.inv_inertia[1],
                      -p.drag[3] * x[model.IR] * p.inv_inertia[2]])
    return phi, known


def ref_divergence(p, s, residual):
    if not (np.all(np.isfinite(s.M)) and np.all(np.isfinite(s.N))
            and np.all(np.isfinite(s.x_obs)) and np.all(np.isfinite(s.phi_f))):
        return "non-finite estimator state"
    if residual > p.tuning.reset_residual:
        return f"residual {residual:.3g} above {p.tuning.reset_residual:g}"
    if np.max(np.abs(s.x_obs - s.x_obs.mean())) > 1e6:
        return "observer diverged"
    return ""


def ref_estimator_update(p, s, x_hat, y, u, x_prev, eff_v, mass_kg, use_vertical,
                         sliding=True, dt_s=None):
    """The estimator step of companion/core/estimator.py in plain numpy, 12-row B included.
    `s` may be the fast form's state (the chains start from the same initial state)."""
    s = estimator.EstimatorState(**ref_est_view(s))
    t = p.tuning
    rows = list(model.DYNAMIC_ROWS)
    dt = p.dt_s if dt_s is None else dt_s
    alpha = p.alpha if dt_s is None else 1.0 - math.exp(-dt / t.kappa_s)
    beta = p.beta if dt_s is None else 1.0 - math.exp(-t.k_ff_1_s * dt)
    beta_mass = p.beta_mass if dt_s is None else 1.0 - math.exp(-t.mass_k_ff_1_s * dt)
    phi_prev, known_prev = ref_regressor(p, x_prev, u, eff_v, mass_kg)
    phi_f = s.phi_f + alpha * (phi_prev - s.phi_f)
    k_f = s.k_f + alpha * (known_prev - s.k_f)
    x_r = x_hat[rows]
    y_r = alpha * (x_r - s.x_f) / dt - k_f
    x_f = s.x_f + alpha * (x_r - s.x_f)
    w = p.row_norm if use_vertical else p.row_norm * np.array([0.0, 1.0, 1.0, 1.0])
    phi_w = w[:, None] * phi_f
    y_w = w * y_r
    M = s.M + beta * (phi_w.T @ phi_w - s.M)
    N = s.N + beta * (phi_w.T @ y_w - s.N)
    B = np.zeros((12, 4))
    B[rows, :] = phi_prev
    innov = np.where(np.isnan(y), 0.0, s.x_obs - np.nan_to_num(y))
    if dt <= 1.5 * p.dt_s:
        k_full = np.zeros(12)
        k_full[rows] = known_prev
        x_obs = s.x_obs + dt * (p.A @ s.x_obs + B @ s.l_hat + k_full - p.Ko @ innov)
    else:
        x_obs = np.where(np.isnan(y), s.x_obs, y)
    res = M @ s.l_hat - N
    nrm = float(np.linalg.norm(res))
    c = t.omega_f2 + (t.omega_f1 / max(nrm, t.sliding_boundary) if sliding else 0.0)
    explicit = np.zeros(4)
    if t.observer_weight > 0.0:
        bw = np.zeros((12, 4))
        bw[rows, :] = w[:, None] * phi_prev
        explicit += t.observer_weight * (bw.T @ (p.P_obs @ innov))
    h = dt * t.gamma
    lhs = np.eye(4) + (h * c) * (M @ M)
    rhs = s.l_hat + (h * c) * (M @ N) - h * explicit
    l_hat = np.clip(np.linalg.solve(lhs, rhs), t.eff_min, 1.0)
    hm = phi_f[0] @ l_hat * mass_kg
    num = s.inv_mass_num + beta_mass * (hm * y_r[0] - s.inv_mass_num)
    den = s.inv_mass_den + beta_mass * (hm * hm - s.inv_mass_den)
    new = estimator.EstimatorState(l_hat=l_hat, x_f=x_f, k_f=k_f, phi_f=phi_f, M=M, N=N,
                                   x_obs=x_obs, inv_mass_num=num, inv_mass_den=den,
                                   resets=s.resets, last_reset=s.last_reset)
    reason = ref_divergence(p, new, nrm)
    if reason:
        return dataclasses.replace(ref_initial_state(x_hat), resets=s.resets + 1,
                                   last_reset=reason)
    return new


def ref_mass_estimate(s, lo, hi):
    if s.inv_mass_den <= 1e-9 or s.inv_mass_num <= 0.0:
        return float("nan")
    return float(np.clip(s.inv_mass_den / s.inv_mass_num, lo, hi))


def ref_kf_step(p: state_estimator.KFParams, x, P, B, u, y, dt_s=None):
    """The Kalman filter of companion/core/state_estimator.py through filterpy."""
    if dt_s is None and not np.isnan(y).any():
        x = predict_steadystate(x, F=p.F, u=u, B=p.Gd @ B) + p.g_d
        return update_steadystate(x, y, p.K_ss, np.eye(12)), p.P_ss
    F, Gd, Q, g_d = state_estimator.matrices(p, p.dt_s if dt_s is None else dt_s)
    x, P = kf_predict(x, P, F=F, Q=Q, u=u, B=Gd @ B)
    x = x + g_d
    ok = ~np.isnan(y)
    if not ok.any():
        return x, P
    return kf_update(x, P, y[ok], np.diag(p.R_diag[ok]), np.eye(12)[ok])


def ref_weights(gains, battery, eff, mass_kg):
    """Bounding-box weights by explicit products mu_v = prod_j (t_j or 1 - t_j)."""
    t = []
    for v in gains.variables:
        if v.kind == "mass":
            t.append((1.0 / v.lo - 1.0 / mass_kg) / (1.0 / v.lo - 1.0 / v.hi))
        else:
            lo, hi = scheduling.var_eff_range(v, battery)
            t.append((float(np.mean([eff[m - 1] for m in v.motors])) - lo) / (hi - lo))
    t = np.array(t)
    outside = bool(np.any(t < -1e-12) or np.any(t > 1.0 + 1e-12))
    t = np.clip(t, 0.0, 1.0)
    mu = np.ones(len(gains.vertices))
    for i, vert in enumerate(gains.vertices):
        for j, bit in enumerate(vert.bits):
            mu[i] *= t[j] if bit else 1.0 - t[j]
    return mu, outside


def ref_interpolate(mu, stack):
    """sum_i mu_i M_i, as an explicit sum."""
    out = np.zeros(stack.shape[1:])
    for m, s in zip(mu, stack):
        out = out + m * s
    return out


def ref_box_least_squares(E, w, pwm_max, weight):
    Es = np.diag(weight) @ E * pwm_max
    ws = weight * w
    solver = osqp.OSQP()
    solver.setup(P=sp.csc_matrix(Es.T @ Es), q=-Es.T @ ws, A=sp.identity(4, format="csc"),
                 l=np.zeros(4), u=np.ones(4), verbose=False, eps_abs=1e-9, eps_rel=1e-9,
                 polishing=True, max_iter=4000)
    v = solver.solve(raise_error=False).x
    if v is None or not np.all(np.isfinite(v)):
        v = np.clip(np.linalg.lstsq(Es, ws, rcond=None)[0], 0.0, 1.0)
    return np.clip(v, 0.0, 1.0) * pwm_max


def ref_allocate(km_mix, eff, w, pwm_max, weight):
    E = km_mix * eff[None, :]
    u = np.linalg.solve(E, w)
    if np.all(u >= 0.0) and np.all(u <= pwm_max) and np.all(np.isfinite(u)):
        return u, False
    return ref_box_least_squares(E, w, pwm_max, weight), True


def _wrap(a):
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def ref_control_step(s, meas, sp_, p, dt_s, oracle=None, u_applied=None):
    """companion.core.control.control_step in plain numpy on the references above."""
    a = p.af.airframe
    cfg = p.cfg
    kind = p.kind
    limit = np.array([1e4, 100.0, 1e4, 100.0, 1e4, 100.0, 4.0, 50.0, 4.0, 50.0, 4.0, 50.0])
    y = np.asarray(meas.x, dtype=float)
    rejected = int(np.count_nonzero(~np.isnan(y) & ~(np.abs(y) <= limit)))
    if rejected:
        y = np.where(np.abs(y) <= limit, y, np.nan)
    first = s.steps == 0
    u_last = s.u_prev if u_applied is None else np.asarray(u_applied, dtype=float)
    inputs_known = bool(np.all(np.isfinite(u_last)))
    if not inputs_known:
        u_last = s.u_prev
    dt_model = None if abs(dt_s - p.dt_s) < 1e-12 else dt_s
    if first:
        lag_mean, lag = s.lag, s.lag
    else:
        e = math.exp(-a.omega_m_rad_s * dt_s)
        lag = u_last + (s.lag - u_last) * e
        lag_mean = u_last + (s.lag - u_last) * ((1.0 - e) / (a.omega_m_rad_s * dt_s))
    if first:
        x_hat, P = np.where(np.isnan(y), s.x_hat, y), s.P
    else:
        B = model.input_matrix(a, s.mass_model, s.eff_model)
        x_hat, P = ref_kf_step(p.kf, s.x_hat, s.P, B, lag_mean, y, dt_model)
    v_filt = s.v_filt
    if voltage.valid(cfg.voltage, meas.voltage_v):
        v_filt = voltage.lowpass(s.v_filt, meas.voltage_v, cfg.voltage.lpf_tau_s, dt_s)
    if math.isfinite(v_filt):
        eff_v, eff_v_out = voltage.effectiveness(p.af.battery, v_filt, *p.eff_range)
    else:
        eff_v, eff_v_out = 1.0, False
    mass_announced = s.mass_announced
    if math.isfinite(meas.payload_kg) and 0.0 <= meas.payload_kg < 100.0:
        mass_announced = a.mass_kg + meas.payload_kg
    est = s.est
    reset = ""
    use_vertical = math.isfinite(mass_announced)
    mass_est = math.nan
    if est is not None:
        m_reg = mass_announced if use_vertical else s.mass_model
        x_est = np.where(np.isnan(y), x_hat, y)
        if not first and inputs_known:
            est = ref_estimator_update(p.est, est, x_est, y, lag_mean, s.x_est, eff_v, m_reg,
                                       use_vertical, sliding=(kind != "lpv-nosm"),
                                       dt_s=dt_model)
            if est.resets != s.est.resets:
                reset = est.last_reset
        mass_est = ref_mass_estimate(est, *p.mass_range)
        l_hat = est.l_hat
    else:
        l_hat = np.ones(4)
        x_est = x_hat
    t = meas.t_s
    suspect_since = s.suspect_since
    t_detect = s.t_detect
    if kind == "oracle":
        changed = (np.any(oracle.fault < 1.0) or
                   abs(oracle.mass_kg - p.announced_mass_kg) > 1e-9)
        if changed and not math.isfinite(t_detect):
            t_detect = t
    elif est is not None and not math.isfinite(t_detect):
        out = np.abs(l_hat - 1.0) > cfg.detection.band
        suspect_since = np.where(out, np.where(np.isnan(s.suspect_since), t,
                                               s.suspect_since), math.nan)
        if np.any(t - suspect_since[out] >= cfg.detection.dwell_s - 1e-9):
            t_detect = t
    detected = math.isfinite(t_detect)
    if kind in ("baseline", "voltage-comp"):
        eff_used = np.ones(4)
        mass_used, mass_source = p.announced_mass_kg, "announced"
    elif kind == "oracle":
        eff_b, _ = voltage.effectiveness(p.af.battery, oracle.voltage_v, *p.eff_range)
        eff_used = np.clip(eff_b * oracle.fault, p.eff_range[0], 1.0)
        mass_used, mass_source = oracle.mass_kg, "truth"
    else:
        eff_used = eff_v * l_hat
        eff_sched = eff_v * (l_hat if detected else np.ones(4))
        if use_vertical:
            mass_used, mass_source = mass_announced, "announced"
        elif math.isfinite(mass_est):
            mass_used, mass_source = mass_est, "estimated"
        else:
            mass_used, mass_source = p.gains.nominal_mass_kg, "nominal"
    if kind in ("baseline", "voltage-comp"):
        mu, outside = np.zeros(len(p.gains.vertices)), False
        K, G_sched = p.K_b, p.G_b
    else:
        mu, outside = ref_weights(p.gains, p.af.battery,
                                  eff_used if kind == "oracle" else eff_sched, mass_used)
        K = ref_interpolate(mu, p.gains.K)
        l_delta = ref_interpolate(mu, p.vertex_eff)
        G_sched = (p.km_mix_v * l_delta[None, :]) @ K
    D0 = s.D0
    switch_factor = 1.0
    if detected and kind not in ("baseline", "voltage-comp"):
        if D0 is None:
            D0 = (s.G_prev if s.G_prev is not None else G_sched) - G_sched
        switch_factor = math.exp(-cfg.switching.tau_1_s * max(0.0, t - t_detect))
        G = G_sched + D0 * switch_factor
    else:
        G = G_sched
    x_ref = np.zeros(12)
    x_ref[[0, 2, 4]] = sp_.pos_m
    x_ref[[1, 3, 5]] = sp_.vel_m_s
    x_ref[IPSI] = sp_.yaw_rad
    x_err = x_hat - x_ref
    x_err[IPSI] = _wrap(x_err[IPSI])
    eps = s.eps
    jump = (mass_announced != s.mass_announced or (detected and s.D0 is None)
            or (kind == "oracle" and not np.array_equal(eff_used, s.eff_model)))
    if (cfg.switching.bumpless and jump and s.G_prev is not None
            and not np.array_equal(G, s.G_prev)):
        target = s.G_prev[:, :N_INTEGRALS] @ eps + (s.G_prev[:, N_INTEGRALS:]
                                                     - G[:, N_INTEGRALS:]) @ x_err
        eps = np.linalg.lstsq(G[:, :N_INTEGRALS], target, rcond=None)[0]
    x_a = np.concatenate((eps, x_err))
    trim_mass = mass_used if cfg.switching.trim_feedforward else p.gains.nominal_mass_kg
    w = G @ x_a
    w[0] += trim_mass * a.gravity_m_s2
    alloc_eff = eff_used if kind not in ("baseline", "voltage-comp") else np.ones(4)
    u, saturated = ref_allocate(p.km_mix, alloc_eff, w, a.pwm_max, p.alloc_weight)
    vc_ratio = s.vc_ratio
    if kind == "voltage-comp" and math.isfinite(v_filt):
        ratio = voltage.comp_ratio(cfg.voltage_comp, meas.voltage_v
                                   if voltage.valid(cfg.voltage, meas.voltage_v) else v_filt)
        vc_ratio = voltage.lowpass(s.vc_ratio, ratio,
                                   1.0 / (2.0 * math.pi * cfg.voltage_comp.lpf_hz), dt_s)
        u_scaled = u / voltage.lift_max(cfg.voltage_comp, vc_ratio)
        saturated = saturated or bool(np.any(u_scaled > a.pwm_max))
        u = np.clip(u_scaled, 0.0, a.pwm_max)
    if not np.all(np.isfinite(u)):
        u = np.full(4, a.hover_pwm(trim_mass))
    u = np.clip(u, 0.0, a.pwm_max)
    if not (cfg.switching.antiwindup and saturated):
        e_int = (np.array([sp_.pos_m[0], sp_.pos_m[1], sp_.pos_m[2], sp_.yaw_rad])
                 - x_hat[list(TRACKED)])
        e_int[3] = _wrap(e_int[3])
        eps = eps + dt_s * e_int
    out = StepOutput(
        u_pwm=u, x_hat=x_hat, voltage_v=v_filt, eff_v=eff_v, eff_v_outside=eff_v_out,
        l_hat=l_hat, eff_used=eff_used, mass_kg=mass_used, mass_source=mass_source,
        mass_est_kg=mass_est, mu=mu, sched_outside=outside, K=K, G=G,
        switch_factor=switch_factor, detected=detected, t_detect=t_detect,
        saturated=saturated, estimator_reset=reset, rejected_fields=rejected)
    new = ControllerState(
        t_s=t, x_hat=x_hat, x_est=x_est, P=P, eps=eps, u_prev=u, lag=lag, eff_model=alloc_eff,
        mass_model=mass_used, v_filt=v_filt, vc_ratio=vc_ratio, est=est,
        mass_announced=mass_announced, suspect_since=suspect_since, t_detect=t_detect,
        G_prev=G, D0=D0, steps=s.steps + 1)
    return out, new


# --------------------------------------------------------------------------- the pieces


def test_input_rows_and_input_accel_are_the_full_products(airframe_cfg, controller_cfg,
                                                          lqr_gains):
    # Given random masses, effectiveness and commands, the 4-row B equals the rows
    # DYNAMIC_ROWS of input_matrix, and the step's B u on floats equals input_matrix @ u
    # there (and input_matrix @ u is zero on the other rows).
    from companion.core.control import _input_accel
    af = airframe_cfg.airframe
    d = make_params("lpv", airframe_cfg, controller_cfg, lqr_gains(2), DT, 1.6).derived
    rows = list(model.DYNAMIC_ROWS)
    rng = np.random.default_rng(SEED)
    for _ in range(300):
        m, eff = rng.uniform(0.5, 4.0), rng.uniform(0.2, 1.2, 4)
        u = rng.uniform(0.0, af.pwm_max, 4)
        B = model.input_matrix(af, m, eff)
        assert_same(model.input_rows(af, m, eff), B[rows])
        bu = B @ u
        assert_same(np.array(_input_accel(d, m, eff.tolist(), u.tolist())), bu[rows])
        assert not np.delete(bu, rows).any()


def test_kalman_steady_step_is_filterpy(airframe_cfg, controller_cfg):
    af = airframe_cfg.airframe
    kf = state_estimator.make_params(model.state_matrix(af), af.gravity_m_s2,
                                     controller_cfg.state_estimator, DT)
    rng = np.random.default_rng(SEED + 1)
    for k in range(200):
        scale = 100.0 if k % 4 == 0 else 1.0          # and far from the origin
        x, y = rng.normal(0, scale, 12), rng.normal(0, scale, 12)
        B = model.input_matrix(af, rng.uniform(1, 2), rng.uniform(0.4, 1, 4))
        u = rng.uniform(0, af.pwm_max, 4)
        P = np.diag(rng.uniform(1e-4, 1e-2, 12))
        bu = tuple((B @ u)[list(model.DYNAMIC_ROWS)].tolist())
        assert_same(state_estimator.step_steady(kf, x, bu, y),
                    ref_kf_step(kf, x, P, B, u, y)[0])
        # and the full recursion (a state unmeasured, an irregular interval)
        y[rng.integers(0, 12, 2)] = np.nan
        dt = None if rng.random() < 0.5 else 0.013
        xb, Pb = ref_kf_step(kf, x, P, B, u, y, dt)
        for xa, Pa in (state_estimator.step(kf, x, P, B, u, y, dt),
                       state_estimator.step_bu(kf, x, P, bu, y, dt)):
            assert_same(xa, xb)
            assert_same(Pa, Pb)


def test_weights_and_interpolation_are_explicit_products_and_sums(airframe_cfg, controller_cfg,
                                                                 lqr_gains):
    from companion.core.control import _weights_fast
    rng = np.random.default_rng(SEED + 2)
    for n in (1, 2, 3):
        gains = lqr_gains(n)
        p = make_params("lpv", airframe_cfg, controller_cfg, gains, DT, 1.6)
        for _ in range(200):
            eff = rng.uniform(0.3, 1.1, 4)
            mass = rng.uniform(1.0, 2.5)
            mu_ref, out_ref = ref_weights(gains, airframe_cfg.battery, eff, mass)
            mu, outside = _weights_fast(p.derived, eff.tolist(), mass)
            assert outside == out_ref
            assert_same(np.array(mu), mu_ref)
            assert abs(sum(mu) - 1.0) < 1e-12
            mu = np.array(mu)
            assert_same((mu @ p.derived.K_rows).reshape(p.derived.K_shape),
                        ref_interpolate(mu, gains.K))
            assert_same(scheduling.interpolate(mu, gains.K), ref_interpolate(mu, gains.K))


def test_solve_clip_and_records(airframe_cfg):
    rng = np.random.default_rng(SEED + 3)
    for _ in range(300):
        A, b = rng.normal(size=(4, 4)), rng.normal(size=4)
        assert_same(np.array(model.solve_list(A, b)), np.linalg.solve(A, b))
    with pytest.raises(np.linalg.LinAlgError), pytest.warns(RuntimeWarning):
        model.solve_list(np.zeros((4, 4)), np.ones(4))
    # frozen_new gives the record cls(**fields) gives
    fields = {f.name: rng.normal() for f in dataclasses.fields(OracleTruth)}
    made = model.frozen_new(OracleTruth, dict(fields))
    assert made == OracleTruth(**fields) and set(vars(made)) == set(fields)
    with pytest.raises(dataclasses.FrozenInstanceError):
        made.mass_kg = 1.0


def test_allocation_is_solve_then_osqp(airframe_cfg):
    # Unsaturated and saturated demands alike: the same commands as the plain form.
    af = airframe_cfg.airframe
    km_mix = af.km_n * model.mixer(af)
    weight = np.array([1.0, 10.0, 10.0, 0.1])
    rng = np.random.default_rng(SEED + 4)
    saturated = 0
    for _ in range(150):
        eff = rng.uniform(0.4, 1.0, 4)
        w = np.array([rng.uniform(5, 40), *rng.normal(0, 0.6, 2), rng.normal(0, 0.05)])
        al = allocation.allocate(km_mix, eff, w, af.pwm_max, weight)
        u_ref, sat_ref = ref_allocate(km_mix, eff, w, af.pwm_max, weight)
        assert al.saturated == sat_ref
        assert_same(al.u_pwm, u_ref)
        assert_same(al.wrench, (km_mix * eff[None, :]) @ u_ref)
        saturated += sat_ref
    assert 10 < saturated < 140
    for _ in range(100):
        X = rng.normal(size=(4, 4))
        H = X.T @ X
        H[0, 2] = H[2, 0] = 0.0
        ref = sp.triu(sp.csc_matrix(H), format="csc")
        ref.sort_indices()
        mine = allocation._upper_csc(H)
        assert np.array_equal(mine.indptr, ref.indptr)
        assert np.array_equal(mine.indices, ref.indices)
        assert_same(mine.data, ref.data)


def _lpv_params(airframe_cfg, controller_cfg, gains, observer_weight=0.0):
    cfg = controller_cfg
    if observer_weight:
        cfg = dataclasses.replace(cfg, estimator=dataclasses.replace(
            cfg.estimator, observer_weight=observer_weight))
    return make_params("lpv", airframe_cfg, cfg, gains, DT, 1.6)


@pytest.mark.filterwarnings("ignore:invalid value:RuntimeWarning")   # the inf inputs
@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")
@pytest.mark.parametrize("observer_weight", [0.0, 0.3])
def test_estimator_update_is_the_plain_numpy_one(airframe_cfg, controller_cfg, lqr_gains,
                                                 observer_weight):
    # Given a chain of random samples (measured and not, regular and irregular intervals,
    # with and without the vertical row and the sliding term, and inputs that make the
    # estimator reset), the fast update follows the plain one step for step.
    rng = np.random.default_rng(SEED + 5)
    p = _lpv_params(airframe_cfg, controller_cfg, lqr_gains(2), observer_weight).est
    af = airframe_cfg.airframe
    x = np.zeros(12)
    x[4] = 1.0
    s_fast = s_ref = estimator.initial_state(x)
    reasons = set()
    for k in range(600):
        x_prev = x
        x = x_prev + rng.normal(0, 0.02, 12)
        y = x + rng.normal(0, 0.01, 12)
        if k % 7 == 3:
            y[rng.integers(0, 12, 3)] = np.nan
        u = rng.uniform(0.2, 1.0, 4) * af.pwm_max
        dt = [None, None, None, 0.0123, 0.031][k % 5]
        args = (x, y, u, x_prev, rng.uniform(0.8, 1.0), rng.uniform(1.2, 2.0),
                bool(k % 3), bool(k % 4), dt)
        if k % 97 == 50:                       # an implausible sample: the residual explodes
            args = (x * 1e4,) + args[1:]
        if k % 131 == 70:                      # a non-finite one
            args = (x, y, u * np.inf) + args[3:]
        if k % 113 == 44:                      # a wild measurement: the observer diverges
            args = (x, y + 2e6 * (np.arange(12) % 2)) + args[2:]
        if k % 89 == 30:                       # infinite measurements (np.nan_to_num's part)
            y = y.copy()
            y[[1, 4, 7]] = [np.inf, -np.inf, np.nan]
            args = (x, y) + args[2:]
        s_fast = estimator.update(p, s_fast, *args[:7], sliding=args[7], dt_s=args[8])
        s_ref = ref_estimator_update(p, s_ref, *args[:7], sliding=args[7], dt_s=args[8])
        assert_same(s_fast, s_ref, f"step {k}")
        reasons.add(s_fast.last_reset.split(" ")[0])
        assert_same(estimator.mass_estimate(s_fast, 1.0, 3.0), ref_mass_estimate(s_ref, 1.0, 3.0))
    assert {"residual", "non-finite", "observer"} <= reasons     # the exact tests did run


def test_estimator_initial_state_is_the_reference_one():
    x0 = np.random.default_rng(SEED + 6).normal(size=12)
    s = estimator.initial_state(x0)
    assert_same(s, ref_initial_state(x0))
    assert s.x_obs is not x0 and s.l_hat.tolist() == [1.0] * 4


def test_solve_spd_is_numpys_solve():
    # Given symmetric positive definite systems of the adaptive law's form I + c M^2
    # (M = Phi^T Phi) and others, the elimination without pivoting gives np.linalg.solve's
    # solution; what it cannot solve goes to np.linalg.solve, which raises or returns NaN
    # as it does.
    rng = np.random.default_rng(SEED + 7)
    for k in range(400):
        X = rng.normal(size=(4, 4)) * rng.uniform(0.1, 3.0)
        M = X.T @ X
        A = np.eye(4) + rng.uniform(0.0, 5.0) * (M @ M) if k % 2 else M + 1e-3 * np.eye(4)
        A = (A + A.T) / 2.0
        b = rng.normal(size=4)
        want = np.linalg.solve(A, b)
        got = np.array(estimator.solve_spd(tuple(A.ravel().tolist()), tuple(b.tolist())))
        assert_same(got / max(1.0, np.abs(want).max()), want / max(1.0, np.abs(want).max()))

    def outcome(f, a):
        try:
            with np.errstate(all="ignore"):
                return "ok", np.asarray(f(a), dtype=float)
        except np.linalg.LinAlgError as exc:
            return "raises", str(exc)
    swap = np.eye(4)[[1, 0, 2, 3]]             # regular, but a zero first pivot
    cases = [np.zeros((4, 4)), np.full((4, 4), np.nan), np.diag([np.nan, 1.0, 1.0, 1.0]),
             np.diag([np.inf, 1.0, 1.0, 1.0]), np.diag([1.0, -2.0, 3.0, 1.0]), swap,
             np.ones((4, 4))]
    b = np.array([1.0, -2.0, 0.5, 3.0])
    for a in cases:
        want = outcome(lambda a: np.linalg.solve(a, b), a)
        got = outcome(lambda a: estimator.solve_spd(tuple(a.ravel().tolist()),
                                                    tuple(b.tolist())), a)
        assert got[0] == want[0], a
        if got[0] == "ok":
            assert_same(got[1], want[1])
        else:
            assert got[1] == want[1]


# --------------------------------------------------------------------------- the step


def _linear_plant(af, mass_kg, fault, dt=DT):
    from conftest import linear_plant
    return linear_plant(af, mass_kg, fault, dt)


@pytest.mark.parametrize("kind", ["baseline", "voltage-comp", "lpv", "lpv-nosm", "oracle"])
@pytest.mark.parametrize("scenario", [1, 2, 3])
def test_control_step_is_the_plain_numpy_step(airframe_cfg, controller_cfg, lqr_gains, kind,
                                              scenario):
    # Given a noisy closed loop on the linear model with a loss of effectiveness, a
    # battery sag, a payload announcement, missing and implausible measurements,
    # irregular sample intervals and (as in replay) known and unknown applied commands,
    # when the fast step and the plain one run side by side, then every output and every
    # state field agrees at every step.
    af = airframe_cfg.airframe
    rng = np.random.default_rng(SEED + 10 * scenario + len(kind))
    p = make_params(kind, airframe_cfg, controller_cfg, lqr_gains(scenario), DT, 1.4)
    fault = np.array([0.6, 0.75, 1.0, 0.9])
    plants = {False: _linear_plant(af, 1.4, np.ones(4)), True: _linear_plant(af, 1.4, fault)}
    z = np.zeros(16)
    z[4] = 1.0
    z[12:] = af.hover_pwm(1.4)
    sp_ = Setpoint(np.array([0.0, 0.0, 1.0]), np.zeros(3), 0.0)
    s_fast = s_ref = None
    t = 0.0
    events = set()
    for k in range(260):
        faulty = k >= 60
        volt_true = 12.4 - 0.004 * k
        volt = volt_true + rng.normal(0, 0.02)
        x = z[:12] + rng.normal(0, 0.005, 12)
        payload = math.nan
        if k == 150:
            payload = 0.3                                  # an announcement
        if k % 37 == 5:
            x[rng.integers(0, 12)] = np.nan                # a state not measured
        if k % 53 == 9:
            x[rng.integers(0, 12)] = 1e6                   # an implausible one
        if k % 17 == 8:
            volt = math.nan                                # no voltage in this sample
        dt = DT if k % 23 != 11 else 0.017                 # an irregular interval
        t += dt
        if k % 41 == 20:                                   # a hard manoeuvre: saturation
            sp_ = Setpoint(np.array([0.5, -0.5, 1.5]), np.zeros(3), 0.3)
        meas = Measurement(t, x, volt, payload)
        oracle = OracleTruth(fault if faulty else np.ones(4), 1.4, volt_true) \
            if kind == "oracle" else None
        u_applied = None
        if k > 200:                                         # replay-like
            u_applied = z[12:] if k % 3 else np.full(4, np.nan)
        if s_fast is None:
            s_fast = s_ref = initial_state(p, meas)
        out_f, s_fast = control_step(s_fast, meas, sp_, p, dt, oracle, u_applied)
        out_r, s_ref = ref_control_step(s_ref, meas, sp_, p, dt, oracle, u_applied)
        assert_same(out_f, out_r, f"step {k} output")
        assert_same(s_fast, s_ref, f"step {k} state")
        assert set(vars(out_f)) == {f.name for f in dataclasses.fields(StepOutput)}
        assert set(vars(s_fast)) == {f.name for f in dataclasses.fields(ControllerState)}
        events |= {("saturated", out_f.saturated), ("detected", out_f.detected),
                   ("rejected", out_f.rejected_fields > 0)}
        F, G, d = plants[faulty]
        z = F @ z + G @ out_f.u_pwm + d
    assert ("saturated", True) in events and ("rejected", True) in events
    if kind in ("lpv", "lpv-nosm", "oracle"):
        assert ("detected", True) in events


@pytest.mark.filterwarnings("ignore:invalid value:RuntimeWarning")   # the inf inputs
@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")
def test_plausibility_screen_is_the_elementwise_test(airframe_cfg, controller_cfg, lqr_gains):
    # Given measurements at and around the plausibility limits (every state near its
    # limit, all well inside, one on a limit, one just beyond, NaN, +-inf), when a step
    # runs, then the fields refused and everything else are those of the plain step.
    from companion.core.control import MEAS_LIMIT
    p = make_params("lpv", airframe_cfg, controller_cfg, lqr_gains(2), DT, 1.4)
    hover = np.zeros(12)
    hover[4] = 1.0
    sp_ = Setpoint(np.array([0.0, 0.0, 1.0]), np.zeros(3), 0.0)
    _, s1 = control_step(initial_state(p, Measurement(0.0, hover, 12.4)),
                         Measurement(DT, hover, 12.4), sp_, p, DT)
    signs = np.where(np.arange(12) % 3, 1.0, -1.0)

    def at(i, v):
        x = hover.copy()
        x[i] = v
        return x
    cases = {"near": 0.999 * MEAS_LIMIT * signs, "inside": 0.08 * MEAS_LIMIT * signs,
             "on": at(6, -MEAS_LIMIT[6]), "beyond": at(6, np.nextafter(MEAS_LIMIT[6], 9.0)),
             "nan": at(3, np.nan), "inf": at(7, np.inf), "-inf": at(9, -np.inf),
             "huge": at(0, 1e300)}
    for name, x in cases.items():
        meas = Measurement(2 * DT, x, 12.4)
        out_f, s_f = control_step(s1, meas, sp_, p, DT)
        out_r, s_r = ref_control_step(s1, meas, sp_, p, DT)
        assert_same(out_f, out_r, name)
        assert_same(s_f, s_r, name)
        assert out_f.rejected_fields == sum(
            1 for v, lim in zip(x.tolist(), MEAS_LIMIT.tolist()) if v == v and not abs(v) <= lim)
    assert [control_step(s1, Measurement(2 * DT, cases[c], 12.4), sp_, p, DT)[0]
            .rejected_fields for c in ("near", "on", "beyond", "inf")] == [0, 0, 1, 1]


# --------------------------------------------------------------------------- MCAP reading
# (the hand-written MCAP scan and the JSON long-integer guards are gone: the reader is
# mcap's records with orjson, tested in tests/test_mcaplog.py and test_logs_damage.py)


def test_replay_nan_to_num_is_numpys():
    from companion.apps.replay import _nan_to_num
    for v in (0.0, -0.0, 1.5, -2.0, math.nan, math.inf, -math.inf, 1e308):
        assert _nan_to_num(v) == float(np.nan_to_num(v))
    assert json.dumps(_nan_to_num(-0.0)) == json.dumps(float(np.nan_to_num(-0.0)))


# --------------------------------------------------------------------------- estimate_step

ESTIMATE_FIELDS = ("x_hat", "voltage_v", "eff_v", "eff_v_outside", "l_hat", "eff_used",
                   "mass_kg", "mass_source", "mass_est_kg", "detected", "t_detect",
                   "estimator_reset", "rejected_fields")
COMMAND_STATE_FIELDS = ("eps", "u_prev", "G_prev", "D0", "vc_ratio")


def bits(v):
    """A value as exact bits (arrays and floats by their bytes: NaN, -0.0 told apart)."""
    if isinstance(v, np.ndarray):
        return (v.dtype.str, v.shape, v.tobytes())
    if isinstance(v, float):
        return struct.pack("<d", v)
    if isinstance(v, tuple):
        return tuple(bits(e) for e in v)
    if dataclasses.is_dataclass(v):
        return tuple((f.name, bits(getattr(v, f.name))) for f in dataclasses.fields(v))
    return v


@pytest.mark.parametrize("kind", ["baseline", "voltage-comp", "lpv", "lpv-nosm", "oracle"])
@pytest.mark.parametrize("scenario", [2, 3])
def test_estimate_step_is_the_estimation_part_of_control_step(airframe_cfg, controller_cfg,
                                                              lqr_gains, kind, scenario):
    # Given the closed loop of the step test (faults, sag, announcements, missing and
    # implausible measurements, irregular intervals), when a replay-like chain of
    # estimate_step runs beside control_step on the same samples with the applied command
    # known, then the estimate equals control_step's outputs of the same names bit for
    # bit, and the states agree bit for bit in every field but the command part's.
    af = airframe_cfg.airframe
    rng = np.random.default_rng(SEED + 40 + scenario + len(kind))
    p = make_params(kind, airframe_cfg, controller_cfg, lqr_gains(scenario), DT, 1.4)
    fault = np.array([0.6, 0.75, 1.0, 0.9])
    plants = {False: _linear_plant(af, 1.4, np.ones(4)), True: _linear_plant(af, 1.4, fault)}
    z = np.zeros(16)
    z[4] = 1.0
    z[12:] = af.hover_pwm(1.4)
    sp_ = Setpoint(np.array([0.0, 0.0, 1.0]), np.zeros(3), 0.0)
    s_full = s_est = None
    t = 0.0
    u_applied = None
    seen = set()
    for k in range(240):
        faulty = k >= 60
        volt_true = 12.4 - 0.004 * k
        x = z[:12] + rng.normal(0, 0.005, 12)
        if k % 37 == 5:
            x[rng.integers(0, 12)] = np.nan
        if k % 53 == 9:
            x[rng.integers(0, 12)] = 1e6
        dt = DT if k % 23 != 11 else 0.017
        t += dt
        meas = Measurement(t, x, volt_true + rng.normal(0, 0.02) if k % 17 != 8 else math.nan,
                           0.3 if k == 150 else math.nan)
        oracle = OracleTruth(fault if faulty else np.ones(4), 1.4, volt_true) \
            if kind == "oracle" else None
        if s_full is None:
            s_full = s_est = initial_state(p, meas)
        out, s_full = control_step(s_full, meas, sp_, p, dt, oracle, u_applied)
        est, s_est = estimate_step(s_est, meas, p, dt, u_applied, oracle)
        assert len(est) == len(type(est)._fields)
        for f in ESTIMATE_FIELDS:
            assert bits(getattr(est, f)) == bits(getattr(out, f)), (k, f)
        for f in dataclasses.fields(ControllerState):
            if f.name not in COMMAND_STATE_FIELDS:
                assert bits(getattr(s_est, f.name)) == bits(getattr(s_full, f.name)), (k, f.name)
        if u_applied is not None:          # the applied command, not a command of its own
            assert bits(s_est.u_prev) == bits(u_applied)
        seen |= {("detected", est.detected), ("rejected", est.rejected_fields > 0)}
        F, G, d = plants[faulty]
        z = F @ z + G @ out.u_pwm + d
        u_applied = out.u_pwm.copy()       # the command that drove the motors, as logged
    assert ("rejected", True) in seen
    if kind in ("lpv", "lpv-nosm", "oracle"):
        assert ("detected", True) in seen


def test_estimate_step_state_holds_the_applied_command(airframe_cfg, controller_cfg, lqr_gains):
    # u_prev of an estimate-only state is the command that drove the motors (u_applied);
    # with the input unknown, the previous one is kept.
    p = make_params("lpv", airframe_cfg, controller_cfg, lqr_gains(2), DT, 1.4)
    x = np.zeros(12)
    x[4] = 1.0
    s = initial_state(p, Measurement(0.0, x, 12.4))
    u = np.array([0.02, 0.021, 0.022, 0.023])
    _, s1 = estimate_step(s, Measurement(DT, x, 12.4), p, DT, u)
    assert bits(s1.u_prev) == bits(u)
    _, s2 = estimate_step(s1, Measurement(2 * DT, x, 12.4), p, DT, np.full(4, np.nan))
    assert bits(s2.u_prev) == bits(u) and s2.est.l_hat.tolist() == s1.est.l_hat.tolist()
    for f in COMMAND_STATE_FIELDS[:1] + COMMAND_STATE_FIELDS[2:]:
        assert bits(getattr(s2, f)) == bits(getattr(s, f))

"""The control step in its plain form: `companion.core.control.control_step` written as
the equations read, in numpy, on the plain forms of the modules it calls
(state_estimator.step_plain, estimator.update_plain, scheduling's weights and
interpolation, allocation.allocate_plain). For reading, and for the tests that hold the
fast step to it (tests/test_plain_vs_fast.py: every output and state field to 1e-10,
step for step over closed loops). The fast step is the one every application runs.

    control_step_plain(state, meas, setpoint, params, dt_s, oracle=None, u_applied=None)
        -> (StepOutput, ControllerState)

Per step (PAPER-NOTES sections 3-4; what each controller kind does is its
ControllerSpec, companion.core.controllers):
 1. the measurement screened (beyond MEAS_LIMIT or infinite: not measured) and the
    motor-lag model (3) of the command that drove the motors over the last period;
 2. the Kalman filter on the design model (7) with the believed B(m, eff);
 3. the voltage, filtered and mapped to effectiveness; 4. payload announcements;
 5. the fault estimator, observer (16)-(17) and adaptive law (25)-(29);
 6. detection: the estimate outside the band for the dwell time;
 7. the scheduling point, the gain K(delta) = sum mu_i K_i (51)-(54) and its wrench
    gain, with smooth switching (50) from the gain in use at the detection instant;
 8. u = allocate(m g e_z + G x_a + G_rotor (eff / l) (lag - u_trim) / pwm_max, eff),
    x_a = [eps; x_hat - x_ref] (40), with bumpless transfer at the jumps of the schedule
    and anti-windup of the integrators (10)-(11); the rotor-state term (gains designed
    with the motor lag; skipped when its gain is zero) feeds back the motor-lag model's
    rotor command after step 1 about the trim command u_trim, Km Mix (eff u_trim) =
    m g e_z, its gain scheduled at once (no switch (50), no bumpless transfer).
"""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np

from . import allocation, estimator, model, scheduling, state_estimator, voltage
from .angles import wrap_pi
from .config import N_MOTORS
from .control import (MEAS_LIMIT, ControllerParams, ControllerState, Measurement,
                      OracleTruth, Setpoint, StepOutput, _weights)
from .rotor import own_rotor_model
from .plausibility import announcement
from .model import IPSI, N_INTEGRALS, TRACKED


def _estimate_plain(s: ControllerState, meas: Measurement, p: ControllerParams,
                    dt_s: float, oracle: OracleTruth | None, u_applied) -> SimpleNamespace:
    """Steps 1-6 and the scheduling point of 7, as `control._estimate`."""
    a, cfg = p.af.airframe, p.cfg
    y = np.asarray(meas.x, dtype=float)
    plausible = np.abs(y) <= MEAS_LIMIT
    rejected = int(np.count_nonzero(~np.isnan(y) & ~plausible))
    y = np.where(plausible, y, np.nan)
    first = s.steps == 0
    u_last = s.u_prev if u_applied is None else np.asarray(u_applied, dtype=float)
    inputs_known = bool(np.all(np.isfinite(u_last)))
    if not inputs_known:
        u_last = s.u_prev
    dt_model = None if abs(dt_s - p.dt_s) < 1e-12 else dt_s
    # 1. motor lag (3): lag+ = u + (lag - u) e^{-w dt}, and its mean over the period
    lag, lag_mean = s.lag, s.lag
    if not first:
        e = math.exp(-a.omega_m_rad_s * dt_s)
        lag = u_last + (s.lag - u_last) * e
        lag_mean = u_last + (s.lag - u_last) * ((1.0 - e) / (a.omega_m_rad_s * dt_s))
    # 2. Kalman filter behind the innovation gate
    gate_run, gated = s.gate_run, 0
    if first:
        x_hat, P = np.where(np.isnan(y), s.x_hat, y), s.P
    else:
        B = model.input_matrix(a, s.mass_model, s.eff_model)
        F, Gd, Q, g_d = state_estimator.matrices(p.kf, dt_s)
        innov = y - (F @ s.x_hat + Gd @ (B @ lag_mean) + g_d)
        if math.isfinite(innov[IPSI]):
            innov[IPSI] = wrap_pi(innov[IPSI])
        sd = state_estimator.innovation_sd(F, s.P, Q, p.kf.R_diag)
        refuse, restart, gate_run = state_estimator.gate(innov, sd, cfg.state_estimator,
                                                         s.gate_run)
        gated = int(np.count_nonzero(refuse))
        y = np.where(refuse, np.nan, y)
        x_hat, P = state_estimator.step_plain(p.kf, s.x_hat, s.P, B, lag_mean, y, dt_model)
        x_hat = np.where(restart, y, x_hat)
    # 3. voltage
    v_valid = voltage.valid(cfg.voltage, meas.voltage_v)
    v_filt = voltage.lowpass(s.v_filt, meas.voltage_v, cfg.voltage.lpf_tau_s, dt_s) \
        if v_valid else s.v_filt
    eff_v, eff_v_out = voltage.effectiveness(p.af.battery, v_filt, *p.eff_range) \
        if math.isfinite(v_filt) else (1.0, False)
    # 4. payload announcements, checked against the airframe and the gains
    mass_announced, refused = s.mass_announced, ""
    if math.isfinite(meas.payload_kg):
        mass_announced, refused = announcement(p, s.mass_announced, meas.payload_kg)
    # 5. fault and mass estimation (16)-(17), (25)-(29)
    est, reset, mass_est = s.est, "", math.nan
    use_vertical = math.isfinite(mass_announced)
    l_hat, x_est = np.ones(N_MOTORS), x_hat
    if est is not None:
        m_reg = mass_announced if use_vertical else s.mass_model
        x_est = np.where(np.isnan(y), x_hat, y)
        if not first and inputs_known:
            est = estimator.update_plain(p.est, est, x_est, y, lag_mean, s.x_est, eff_v,
                                         m_reg, use_vertical, p.spec.sliding_mode, dt_model)
            if est.resets != s.est.resets:
                reset = est.last_reset
        mass_est = estimator.mass_estimate(est, *p.mass_range)
        l_hat = np.asarray(est.l_hat, dtype=float)
    # 6. detection
    suspect_since, t_detect = _detect_plain(s, p, meas.t_s, l_hat, est is not None, oracle)
    return SimpleNamespace(
        x_hat=x_hat, P=P, lag=lag, v_filt=v_filt, v_valid=v_valid, eff_v=eff_v,
        eff_v_out=eff_v_out, mass_announced=mass_announced, est=est, reset=reset,
        mass_est=mass_est, l_hat=l_hat, x_est=x_est, suspect_since=suspect_since,
        t_detect=t_detect, detected=math.isfinite(t_detect), rejected=rejected, gated=gated,
        refused=refused, gate_run=gate_run, t=meas.t_s,
        lag_cmd=own_rotor_model(s, p, dt_s, u_applied, first))


def _detect_plain(s, p: ControllerParams, t: float, l_hat: np.ndarray, estimating: bool,
                  oracle):
    """(suspect_since, t_detect) as `control._detect`."""
    if p.spec.reads_truth:
        changed = (np.any(oracle.fault < 1.0)
                   or abs(oracle.mass_kg - p.announced_mass_kg) > 1e-9)
        return s.suspect_since, (t if changed and not math.isfinite(s.t_detect)
                                 else s.t_detect)
    if not estimating or math.isfinite(s.t_detect):
        return s.suspect_since, s.t_detect
    out = np.abs(l_hat - 1.0) > p.cfg.detection.band
    since = np.where(out, np.where(np.isnan(s.suspect_since), t, s.suspect_since), math.nan)
    hit = np.any(t - since[out] >= p.cfg.detection.dwell_s - 1e-9)
    return since, (t if hit else s.t_detect)


def _belief_plain(p: ControllerParams, e: SimpleNamespace, oracle):
    """(eff_used, eff_sched, mass_used, mass_source): step 7's scheduling point."""
    if not p.spec.scheduled:
        return np.ones(N_MOTORS), None, p.announced_mass_kg, "announced"
    if p.spec.reads_truth:
        eff_b, _ = voltage.effectiveness(p.af.battery, oracle.voltage_v, 0.0, 1.0)
        eff_used = eff_b * np.asarray(oracle.fault, dtype=float)    # unclipped truth
        return eff_used, eff_used, oracle.mass_kg, "truth"
    eff_sched = e.eff_v * (e.l_hat if e.detected else np.ones(N_MOTORS))
    if math.isfinite(e.mass_announced):
        mass_used, source = e.mass_announced, "announced"
    elif math.isfinite(e.mass_est):
        mass_used, source = e.mass_est, "estimated"
    else:
        mass_used, source = p.gains.nominal_mass_kg, "nominal"
    return e.eff_v * e.l_hat, eff_sched, mass_used, source


def _gain_plain(s: ControllerState, p: ControllerParams, e: SimpleNamespace, eff_sched,
                mass_used: float):
    """(mu, outside, K, G, switch_factor, D0): K(delta) = sum mu_i K_i (51)-(54), its
    wrench gain G = Km pwm_max Mix diag(l_delta) K, and the switch (50) (at once, D0 = 0,
    for a kind without smooth switching)."""
    if not p.spec.schedules_gain:
        return np.zeros(len(p.gains.vertices)), False, p.K_b, p.G_b, 1.0, s.D0
    mu, outside = _weights(p.gains, p.af, eff_sched, mass_used)
    K = scheduling.interpolate(mu, p.gains.K)
    G_sched = (p.km_mix_v * scheduling.interpolate(mu, p.vertex_eff)[None, :]) @ K
    if not e.detected:
        return mu, outside, K, G_sched, 1.0, s.D0
    if not p.spec.smooth_switching:
        return mu, outside, K, G_sched, 0.0, np.zeros_like(G_sched)
    D0 = s.D0 if s.D0 is not None else \
        (s.G_prev if s.G_prev is not None else G_sched) - G_sched
    factor = math.exp(-p.cfg.switching.tau_1_s * max(0.0, e.t - e.t_detect))
    return mu, outside, K, G_sched + D0 * factor, factor, D0


def _rotor_gain_plain(p: ControllerParams, mu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(G_rotor (4, 4), l (4,)): Km pwm_max Mix diag(l) K_rotor(delta), K_rotor(delta) =
    sum mu_i K_rotor_i and l = l_delta, for a kind that schedules the gain (the weights
    and effectiveness of G_sched), else the baseline's G_b_rotor and l_b; zeros for
    gains without rotor states."""
    if not p.spec.schedules_gain:
        return p.G_b_rotor, p.l_b
    l_sched = scheduling.interpolate(mu, p.vertex_eff)
    if p.gains.K_rotor is None:
        return np.zeros((N_MOTORS, N_MOTORS)), l_sched
    K_rotor = scheduling.interpolate(mu, np.asarray(p.gains.K_rotor, dtype=float))
    return (p.km_mix_v * l_sched[None, :]) @ K_rotor, l_sched


def _rotor_deviation_plain(p: ControllerParams, lag: np.ndarray, eff_used: np.ndarray,
                           trim_mass: float, l_sched: np.ndarray) -> np.ndarray:
    """(eff_used / l) (lag - u_trim) / pwm_max (4,): the rotor state about the trim
    command u_trim (the motor command of wrench Km Mix (eff_used u_trim) = [m g, 0, 0, 0],
    that is m g inv(Km Mix)[:, 0] / eff_used) in the units of the plant of effectiveness
    l the gain was designed for; 0 for a motor without effectiveness (no trim)."""
    a = p.af.airframe
    thrust_col = np.linalg.inv(p.km_mix)[:, 0] * (trim_mass * a.gravity_m_s2)
    alive = eff_used > 0.0
    u_trim = np.divide(thrust_col, eff_used, out=np.zeros(N_MOTORS), where=alive)
    return np.where(alive, (eff_used / l_sched) * (lag - u_trim) / a.pwm_max, 0.0)


def control_step_plain(s: ControllerState, meas: Measurement, sp: Setpoint,
                       p: ControllerParams, dt_s: float, oracle: OracleTruth | None = None,
                       u_applied: np.ndarray | None = None
                       ) -> tuple[StepOutput, ControllerState]:
    """`control.control_step` in plain numpy (the module docstring's steps)."""
    a, cfg = p.af.airframe, p.cfg
    e = _estimate_plain(s, meas, p, dt_s, oracle, u_applied)
    eff_used, eff_sched, mass_used, mass_source = _belief_plain(p, e, oracle)
    mu, outside, K, G, switch_factor, D0 = _gain_plain(s, p, e, eff_sched, mass_used)
    # 8. x_a = [eps; x_hat - x_ref] (40), yaw error wrapped
    x_ref = np.zeros(12)
    x_ref[[0, 2, 4]] = sp.pos_m
    x_ref[[1, 3, 5]] = sp.vel_m_s
    x_ref[IPSI] = sp.yaw_rad
    x_err = e.x_hat - x_ref
    x_err[IPSI] = wrap_pi(float(x_err[IPSI]))
    eps = s.eps
    # bumpless transfer: G x_a unchanged across a jump of the schedule
    jump = (e.mass_announced != s.mass_announced or (e.detected and s.D0 is None)
            or (p.spec.reads_truth and not np.array_equal(eff_used, s.eff_model)))
    if (cfg.switching.bumpless and jump and s.G_prev is not None
            and not np.array_equal(G, s.G_prev)):
        target = s.G_prev[:, :N_INTEGRALS] @ eps + (s.G_prev[:, N_INTEGRALS:]
                                                     - G[:, N_INTEGRALS:]) @ x_err
        eps = np.linalg.lstsq(G[:, :N_INTEGRALS], target, rcond=None)[0]
    trim_mass = mass_used if cfg.switching.trim_feedforward else p.gains.nominal_mass_kg
    w = G @ np.concatenate((eps, x_err))
    G_rotor, l_sched = _rotor_gain_plain(p, mu)
    if np.any(G_rotor):                                # rotor-state feedback
        rotors = e.lag if e.lag_cmd is None else e.lag_cmd     # the own-command model
        w = w + G_rotor @ _rotor_deviation_plain(p, rotors, eff_used, trim_mass, l_sched)
    w[0] += trim_mass * a.gravity_m_s2                 # hover trim m g on u_z
    u, saturated = allocation.allocate_plain(p.km_mix, eff_used, w, a.pwm_max, p.alloc_weight)
    vc_ratio = s.vc_ratio
    if p.spec.voltage_comp and math.isfinite(e.v_filt):
        ratio = voltage.comp_ratio(cfg.voltage_comp, meas.voltage_v if e.v_valid else e.v_filt)
        vc_ratio = voltage.lowpass(s.vc_ratio, ratio,
                                   1.0 / (2.0 * math.pi * cfg.voltage_comp.lpf_hz), dt_s)
        # ArduPilot's chain: T / lift_max (mixer), then curve^-1(lift_max T_c) / v with
        # the curve of this thrust-linear command (expo 0): net u / v
        lift = voltage.lift_max(cfg.voltage_comp, vc_ratio)
        u = voltage.thrust_curve_and_volt_scaling(voltage.LINEAR_ACTUATOR_EXPO, lift,
                                                  vc_ratio, u / lift)
        saturated = saturated or bool(np.any(u > a.pwm_max))
        u = np.clip(u, 0.0, a.pwm_max)
    if not np.all(np.isfinite(u)):
        u = np.full(N_MOTORS, a.hover_pwm(trim_mass))
    u = np.clip(u, 0.0, a.pwm_max)
    # integrators eps_dot = y_ref - S_r C x (10)-(11), frozen while saturated
    if not (cfg.switching.antiwindup and saturated):
        e_int = np.array([*np.asarray(sp.pos_m, dtype=float), sp.yaw_rad]) \
            - e.x_hat[list(TRACKED)]
        e_int[3] = wrap_pi(float(e_int[3]))
        eps = eps + dt_s * e_int
    out = StepOutput(
        u_pwm=u, x_hat=e.x_hat, voltage_v=e.v_filt, eff_v=e.eff_v, eff_v_outside=e.eff_v_out,
        l_hat=e.l_hat, eff_used=eff_used, mass_kg=mass_used, mass_source=mass_source,
        mass_est_kg=e.mass_est, mu=mu, sched_outside=outside, K=K, G=G,
        switch_factor=switch_factor, detected=e.detected, t_detect=e.t_detect,
        saturated=saturated, estimator_reset=e.reset, rejected_fields=e.rejected,
        gated_fields=e.gated, announcement_refused=e.refused)
    new = ControllerState(
        t_s=e.t, x_hat=e.x_hat, x_est=e.x_est, P=e.P, eps=eps, u_prev=u, lag=e.lag,
        eff_model=eff_used, mass_model=mass_used, v_filt=e.v_filt, vc_ratio=vc_ratio,
        est=e.est, mass_announced=e.mass_announced, suspect_since=e.suspect_since,
        t_detect=e.t_detect, G_prev=G, D0=D0, steps=s.steps + 1, gate_run=e.gate_run,
        lag_cmd=e.lag_cmd)
    return out, new

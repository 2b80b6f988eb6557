"""Rotor-state (motor-lag) feedback in the control step.

Gains designed on the model with the motor lag carry a second gain per vertex, K_rotor
(4x4) on the rotor-state deviation, and the baseline its own; step 8 adds
G_rotor (lag - u_trim) / pwm_max to the wrench, lag the motor-lag model's rotor command
after step 1 and u_trim the rotor command whose wrench is the hover trim.

Given, when, then: given a GainSet built in memory from the conftest LQR one with small
random rotor gains, when the fast and the plain steps fly the closed loop, then they agree
to 1e-10 (the term is really active); at hover with no error and the rotors at their trim
the command is the one without rotor gains, and a rotor deviation delta changes the
wrench by exactly G_rotor delta / pwm_max; gains without rotor states (None) or with zero
rotor gains give the same commands bit for bit and never run the term.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from companion.core import control
from companion.core.control import (Measurement, OracleTruth, Setpoint, baseline_gain,
                                    control_step, initial_state, make_params)
from companion.core.control_plain import control_step_plain
from companion.core.controllers import CONTROLLERS, controller_spec
from test_plain_vs_fast import DT, _faulty_hover, assert_same, bits, noisy_sample

SEED = 20240612


def with_rotor(gains, seed: int = SEED, scale: float = 0.05):
    """The GainSet with small random rotor gains: per vertex a damping-like -0.1 I plus
    noise, the baseline likewise."""
    rng = np.random.default_rng(seed)
    nv = gains.K.shape[0]
    K_rotor = -0.1 * np.eye(4)[None] + scale * rng.normal(size=(nv, 4, 4))
    K_rotor_b = -0.1 * np.eye(4) + scale * rng.normal(size=(4, 4))
    return dataclasses.replace(gains, K_rotor=K_rotor, K_rotor_baseline=K_rotor_b)


def closed_loop(p, kind, step, steps=240, seed=SEED, fault=None):
    """[(StepOutput, ControllerState)] of the closed loop of test_plain_vs_fast's step
    test (a fault from step 60, battery sag, an announcement, missing and implausible
    measurements, irregular intervals, hard manoeuvres, replay-like applied commands)
    flown by `step`; `fault` replaces its fault."""
    af = p.af.airframe
    rng = np.random.default_rng(seed)
    fault0, plants, z, sp_ = _faulty_hover(af)
    if fault is not None:
        from conftest import linear_plant
        fault0, plants[True] = fault, linear_plant(af, 1.4, fault, DT)
    s, t, trace = None, 0.0, []
    for k in range(steps):
        faulty = k >= 60
        dt, volt_true, meas = noisy_sample(rng, k, z, t)
        t = meas.t_s
        if k % 41 == 20:
            sp_ = Setpoint(np.array([0.5, -0.5, 1.5]), np.zeros(3), 0.3)
        oracle = OracleTruth(fault0 if faulty else np.ones(4), 1.4, volt_true) \
            if controller_spec(kind).reads_truth else None
        u_applied = None
        if k > 200:
            u_applied = z[12:] if k % 3 else np.full(4, np.nan)
        if s is None:
            s = initial_state(p, meas)
        out, s = step(s, meas, sp_, p, dt, oracle, u_applied)
        trace.append((out, s))
        F, G, d = plants[faulty]
        z = F @ z + G @ out.u_pwm + d
    return trace


# --------------------------------------------------------------------------- (a) fast = plain


@pytest.mark.parametrize("kind", CONTROLLERS)
@pytest.mark.parametrize("scenario", [1, 2, 3])
def test_fast_and_plain_agree_with_rotor_gains(airframe_cfg, controller_cfg, lqr_gains,
                                               kind, scenario):
    gains = with_rotor(lqr_gains(scenario), SEED + scenario)
    p = make_params(kind, airframe_cfg, controller_cfg, gains, DT, 1.4)
    assert p.derived.rotor
    fast = closed_loop(p, kind, control_step)
    plain = closed_loop(p, kind, control_step_plain)
    for k, ((out_f, s_f), (out_r, s_r)) in enumerate(zip(fast, plain)):
        assert_same(out_f, out_r, f"step {k} output")
        assert_same(s_f, s_r, f"step {k} state")
    # the term is active: the commands are not those of the gains without it
    p0 = make_params(kind, airframe_cfg, controller_cfg, lqr_gains(scenario), DT, 1.4)
    u0 = np.array([o.u_pwm for o, _ in closed_loop(p0, kind, control_step)])
    u = np.array([o.u_pwm for o, _ in fast])
    assert np.abs(u - u0).max() > 1e-6 * airframe_cfg.airframe.pwm_max
    assert np.all(np.isfinite(u))


def test_fast_and_plain_agree_with_a_dead_motor(airframe_cfg, controller_cfg, lqr_gains):
    # The oracle allocates with the true, unclipped effectiveness: a motor at 0 has no
    # trim and no rotor-state deviation in either form.
    gains = with_rotor(lqr_gains(2))
    p = make_params("oracle", airframe_cfg, controller_cfg, gains, DT, 1.4)
    dead = np.array([0.0, 1.0, 1.0, 1.0])
    fast = closed_loop(p, "oracle", control_step, steps=90, fault=dead)
    plain = closed_loop(p, "oracle", control_step_plain, steps=90, fault=dead)
    for k, ((out_f, s_f), (out_r, s_r)) in enumerate(zip(fast, plain)):
        assert_same(out_f, out_r, f"step {k} output")
        assert_same(s_f, s_r, f"step {k} state")
    assert fast[-1][0].eff_used[0] == 0.0
    assert all(np.all(np.isfinite(o.u_pwm)) for o, _ in fast)


# --------------------------------------------------------------------------- (b) analytic


def _rotor_gain(p, gains, kind, mu, af_cfg):
    """(G_rotor, l) from the definition: Km pwm_max Mix diag(l) K_rotor, l and K_rotor
    interpolated with mu for a kind that schedules the gain, else the baseline's."""
    if controller_spec(kind).schedules_gain:
        l_mu = sum(m * np.asarray(v.eff) for m, v in zip(mu, gains.vertices))
        K_mu = sum(m * k for m, k in zip(mu, gains.K_rotor))
    else:
        l_mu, K_mu = baseline_gain(gains, af_cfg)[1], gains.K_rotor_baseline
    return (p.km_mix_v * l_mu[None, :]) @ K_mu, l_mu


@pytest.mark.parametrize("kind", ["lpv", "baseline", "alloc-only", "oracle"])
@pytest.mark.parametrize("step", [control_step, control_step_plain],
                         ids=["fast", "plain"])
def test_hover_at_trim_and_a_rotor_deviation(airframe_cfg, controller_cfg, lqr_gains, kind,
                                             step):
    # Given hover on the setpoint (x_err = 0, eps = 0), the first step (the lag model
    # holds its state), when the rotors are at the trim command u_trim (Km Mix (eff u_trim)
    # = [m g, 0, 0, 0]), then the command is that of the gains without rotor feedback;
    # with lag = u_trim + delta the wrench changes by G_rotor (eff / l) delta / pwm_max:
    # the rotors' wrench deviation in the units of the plant (effectiveness l) the gain
    # was designed for.
    af = airframe_cfg.airframe
    base = lqr_gains(2)
    gains = with_rotor(base)
    p = make_params(kind, airframe_cfg, controller_cfg, gains, DT, 1.4)
    p0 = make_params(kind, airframe_cfg, controller_cfg, base, DT, 1.4)
    x = np.zeros(12)
    x[4] = 1.0
    sp_ = Setpoint(np.array([0.0, 0.0, 1.0]), np.zeros(3), 0.0)
    meas = Measurement(DT, x)                          # no voltage: no compensation chain
    fault = np.array([0.7, 1.0, 0.85, 1.0])
    oracle = OracleTruth(fault, 1.4, 12.4) if controller_spec(kind).reads_truth else None
    s0 = initial_state(p, meas)
    assert not s0.eps.any()
    out0, _ = step(s0, meas, sp_, p0, DT, oracle)       # without rotor gains
    eff, m = out0.eff_used, out0.mass_kg
    E = p.km_mix * eff[None, :]
    u_trim = np.linalg.solve(E, np.array([m * af.gravity_m_s2, 0.0, 0.0, 0.0]))
    out, s1 = step(dataclasses.replace(s0, lag=u_trim), meas, sp_, p, DT, oracle)
    assert not out.saturated and not out0.saturated
    np.testing.assert_allclose(out.u_pwm, out0.u_pwm, rtol=0, atol=1e-12 * af.pwm_max)
    assert bits(s1.lag) == bits(u_trim)                 # the lag the step fed back
    G_rotor, l_gain = _rotor_gain(p, gains, kind, out.mu, airframe_cfg)
    assert np.abs(G_rotor).max() > 0.0
    rng = np.random.default_rng(SEED + 1)
    for _ in range(5):
        delta = rng.normal(0.0, 0.02, 4) * af.pwm_max
        out_d, _ = step(dataclasses.replace(s0, lag=u_trim + delta), meas, sp_, p, DT, oracle)
        assert not out_d.saturated
        dw = E @ (out_d.u_pwm - out0.u_pwm)
        want = G_rotor @ (eff / l_gain * delta) / af.pwm_max
        assert np.abs(want).max() > 0.0
        np.testing.assert_allclose(dw, want, rtol=1e-9, atol=1e-12)


# --------------------------------------------------------------------------- (c) no rotor gains


@pytest.mark.parametrize("kind", CONTROLLERS)
def test_zero_or_no_rotor_gains_fly_as_before(airframe_cfg, controller_cfg, lqr_gains, kind,
                                              monkeypatch):
    # Given gains without rotor states (None) and with zero rotor gains, when they fly
    # the closed loop, then the term is never computed (the fast step's flag is off) and
    # every output and state is the same bit for bit, in the fast and the plain form.
    def never(*args):
        raise AssertionError("rotor term computed with zero rotor gains")
    monkeypatch.setattr(control, "_rotor_wrench", never)
    base = lqr_gains(2)
    assert base.K_rotor is None and base.K_rotor_baseline is None
    zeros = dataclasses.replace(base, K_rotor=np.zeros((base.K.shape[0], 4, 4)),
                                K_rotor_baseline=np.zeros((4, 4)))
    runs = {}
    for name, g in (("none", base), ("zeros", zeros)):
        p = make_params(kind, airframe_cfg, controller_cfg, g, DT, 1.4)
        assert not p.derived.rotor and not p.G_b_rotor.any()
        for step in (control_step, control_step_plain):
            runs[name, step] = [(bits(o), bits(s)) for o, s in closed_loop(p, kind, step)]
    for step in (control_step, control_step_plain):
        assert runs["none", step] == runs["zeros", step]


def test_rotor_flag_follows_the_gains_the_kind_flies(airframe_cfg, controller_cfg, lqr_gains):
    # Vertex rotor gains alone switch the term on for the kinds that schedule the gain,
    # a baseline rotor gain alone for the others; wrong shapes are refused.
    base = lqr_gains(2)
    nv = base.K.shape[0]
    only_vertex = dataclasses.replace(base, K_rotor=with_rotor(base).K_rotor)
    only_base = dataclasses.replace(base, K_rotor_baseline=with_rotor(base).K_rotor_baseline)
    for kind in CONTROLLERS:
        sched = controller_spec(kind).schedules_gain
        assert make_params(kind, airframe_cfg, controller_cfg, only_vertex, DT,
                           1.4).derived.rotor == sched
        assert make_params(kind, airframe_cfg, controller_cfg, only_base, DT,
                           1.4).derived.rotor == (not sched)
    for bad in (dataclasses.replace(base, K_rotor=np.zeros((nv, 4, 3))),
                dataclasses.replace(base, K_rotor_baseline=np.zeros(4))):
        with pytest.raises(ValueError, match="rotor gains"):
            make_params("lpv", airframe_cfg, controller_cfg, bad, DT, 1.4)


# --------------------------------------------------------------------------- (d) own model


@pytest.mark.parametrize("step", [control_step, control_step_plain], ids=["fast", "plain"])
def test_rotor_feedback_acts_on_the_own_command_model_not_the_reported_one(
        airframe_cfg, controller_cfg, lqr_gains, step):
    # Given the vehicle reporting the commands it applied two periods late (a link's
    # delay), the estimator's lag model follows the reported commands while the rotor
    # feedback's model follows this controller's own: lag_cmd is the motor-lag
    # recursion of u_prev, and a controller told nothing has lag_cmd None (= lag).
    af = airframe_cfg.airframe
    p = make_params("lpv", airframe_cfg, controller_cfg, with_rotor(lqr_gains(2)), DT, 1.4)
    x = np.zeros(12)
    x[4] = 1.0
    sp_ = Setpoint(np.array([0.0, 0.3, 1.2]), np.zeros(3), 0.0)
    e = np.exp(-af.omega_m_rad_s * DT)
    s_told = s_own = initial_state(p, Measurement(0.0, x))
    sent = []
    for k in range(30):
        meas = Measurement(k * DT, x + 0.001 * k)
        applied = sent[-3] if len(sent) >= 3 else None
        prev_cmd = s_told.lag if s_told.lag_cmd is None else s_told.lag_cmd
        out, new = step(s_told, meas, sp_, p, DT, None, applied)
        if k > 0 and (applied is not None or s_told.lag_cmd is not None):
            np.testing.assert_allclose(new.lag_cmd, s_told.u_prev + (prev_cmd - s_told.u_prev) * e,
                                       rtol=0, atol=1e-12)
        s_told = new
        sent.append(out.u_pwm)
        _, s_own = step(s_own, meas, sp_, p, DT)
        assert s_own.lag_cmd is None
    assert s_told.lag_cmd is not None
    assert np.abs(s_told.lag_cmd - s_told.lag).max() > 1e-6 * af.pwm_max

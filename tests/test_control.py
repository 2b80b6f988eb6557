"""The control core: estimator, allocation, voltage map, control step properties."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import scipy.optimize
from hypothesis import given, settings, strategies as st

from companion.core import allocation, model, voltage
from companion.core.control import (CONTROLLERS, Measurement, Setpoint, control_step,
                               initial_state, make_params)
from companion.core.model import mixer
import conftest

DT = 0.01


def linear_plant(af, mass_kg, fault, dt=DT):
    return conftest.linear_plant(af, mass_kg, fault, dt)


def hover_z(af, mass_kg, fault):
    """Linear-plant state at hover: the lag states at the trim command for the fault."""
    z = np.zeros(16)
    z[4] = 1.0
    z[12:] = af.hover_pwm(mass_kg) / np.asarray(fault)
    return z


def fly_linear(af_cfg, ctrl_cfg, gains, kind, fault_after, t_fault=1.0, t_end=3.0,
               mass_kg=1.4):
    """Closed loop on the exact linear model, no noise; returns (t, l_hat) arrays."""
    af = af_cfg.airframe
    healthy = np.ones(4)
    plants = {False: linear_plant(af, mass_kg, healthy), True: linear_plant(af, mass_kg, fault_after)}
    p = make_params(kind, af_cfg, ctrl_cfg, gains, DT, mass_kg)
    z = hover_z(af, mass_kg, healthy)
    sp = Setpoint(np.array([0.0, 0.0, 1.0]), np.zeros(3), 0.0)
    cs = None
    ts, ls = [], []
    for k in range(int(round(t_end / DT)) + 1):
        t = k * DT
        meas = Measurement(t, z[:12].copy(), 12.5)
        cs = cs or initial_state(p, meas)
        out, cs = control_step(cs, meas, sp, p, DT)
        F, G, d = plants[t >= t_fault - 1e-9]
        z = F @ z + G @ out.u_pwm + d
        ts.append(t)
        ls.append(out.l_hat)
    return np.array(ts), np.array(ls)


@pytest.mark.parametrize("fault", [(0.7, 0.7, 1.0, 1.0), (0.6, 1.0, 0.8, 1.0), (0.7,) * 4])
def test_estimator_converges_on_linear_model(airframe_cfg, controller_cfg, lqr_gains, fault):
    # Given the exact linear model and a step loss of effectiveness at t = 1 s,
    t, l = fly_linear(airframe_cfg, controller_cfg, lqr_gains(2), "lpv", np.array(fault))
    # then the estimate is healthy before the fault and within 1 % of it 1 s after.
    assert np.all(np.abs(l[t < 0.99] - 1.0) < 1e-6)
    assert np.max(np.abs(l[t >= 2.0] - np.array(fault))) < 0.01


def test_estimator_without_sliding_term_converges_too(airframe_cfg, controller_cfg, lqr_gains):
    fault = np.array([0.7, 0.7, 1.0, 1.0])
    t, l = fly_linear(airframe_cfg, controller_cfg, lqr_gains(2), "lpv-nosm", fault)
    assert np.max(np.abs(l[t >= 2.5] - fault)) < 0.01


def test_sliding_term_speeds_up_convergence(airframe_cfg, controller_cfg, lqr_gains):
    # The finite-time term adds drive far from the solution: the estimate gets within
    # 0.05 of the truth sooner than with the linear term alone (same tuning otherwise).
    fault = np.array([0.7, 0.7, 0.7, 0.7])

    def reach(kind):
        t, l = fly_linear(airframe_cfg, controller_cfg, lqr_gains(2), kind, fault)
        ok = np.all(np.abs(l - fault) < 0.05, axis=1) & (t > 1.0)
        return t[np.argmax(ok)]
    assert reach("lpv") < reach("lpv-nosm")


def test_estimator_converges_on_nonlinear_plant_without_noise(airframe_cfg, controller_cfg,
                                                             lqr_gains):
    from sitl.sim import runner
    from sitl.sim.scenario_config import load_scenario, with_plant
    sc = with_plant(load_scenario(1), nominal=True)     # the truth is the model's here
    sc = dataclasses.replace(sc, noise=dataclasses.replace(sc.noise, std=(0.0,) * 12),
                             duration_s=16.0)
    log = runner.run(sc, "lpv", 1, airframe_cfg, controller_cfg, lqr_gains(1))
    m = runner.metrics(sc, log)
    assert not m["crashed"]
    assert np.max(np.abs(np.array(m["fdd"]["est_final"]) - np.array(m["fdd"]["true"]))) < 0.01
    assert m["fdd"]["t_conv_s"] is not None and m["fdd"]["t_conv_s"] < 1.0


# --------------------------------------------------------------------------- allocation


def test_allocation_exact_when_unsaturated(airframe_cfg):
    af = airframe_cfg.airframe
    km_mix = af.km_n * mixer(af)
    eff = np.array([0.7, 0.9, 1.0, 0.5])
    u = np.array([0.03, 0.02, 0.025, 0.04])
    w = km_mix @ (eff * u)
    al = allocation.allocate(km_mix, eff, w, af.pwm_max, np.ones(4))
    assert not al.saturated
    np.testing.assert_allclose(al.u_pwm, u, rtol=1e-12)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-30.0, 60.0), min_size=4, max_size=4),
       st.lists(st.floats(0.3, 1.0), min_size=4, max_size=4))
def test_allocation_saturated_matches_bounded_least_squares(airframe_cfg, w, eff):
    # The OSQP solution equals scipy's bounded least squares, an independent solver.
    af = airframe_cfg.airframe
    km_mix = af.km_n * mixer(af)
    w, eff = np.array(w), np.array(eff)
    weight = np.array([1.0, 10.0, 10.0, 0.1])
    al = allocation.allocate(km_mix, eff, w, af.pwm_max, weight)
    assert np.all(al.u_pwm >= 0.0) and np.all(al.u_pwm <= af.pwm_max)
    E = np.diag(weight) @ km_mix * eff[None, :]
    ref = scipy.optimize.lsq_linear(E, weight * w, bounds=(0.0, af.pwm_max), tol=1e-12)
    cost = lambda u: float(np.sum((E @ u - weight * w) ** 2))  # noqa: E731
    assert cost(al.u_pwm) <= cost(ref.x) * (1 + 1e-6) + 1e-9


# --------------------------------------------------------------------------- voltage


def test_voltage_map_two_points_and_clamp(airframe_cfg):
    b = airframe_cfg.battery
    assert b.eff(12.5) == pytest.approx(1.0)
    assert b.eff(11.7) == pytest.approx(0.8)
    assert voltage.effectiveness(b, 12.1, 0.4, 1.0) == (pytest.approx(0.9), False)
    assert voltage.effectiveness(b, 13.0, 0.4, 1.0) == (1.0, True)
    assert voltage.effectiveness(b, 8.4, 0.4, 1.0) == (0.4, True)


def test_lift_max_is_arduplilots_formula(controller_cfg):
    t = controller_cfg.voltage_comp
    assert voltage.lift_max(t, 1.0) == pytest.approx(1.0)
    v = voltage.comp_ratio(t, 11.7)
    assert v == pytest.approx(11.7 / 12.6)
    assert voltage.lift_max(t, v) == pytest.approx(v * (1 - t.expo) + t.expo * v * v)
    assert voltage.comp_ratio(t, 5.0) == pytest.approx(t.v_min_v / t.v_max_v)


# --------------------------------------------------------------------------- the step


def _hover_inputs(af, t=0.0, x=None, volt=12.5, payload=math.nan):
    x = np.zeros(12) if x is None else x
    if x is not None and x[4] == 0.0:
        x = x.copy()
        x[4] = 1.0
    return Measurement(t, x, volt, payload), Setpoint(np.array([0, 0, 1.0]), np.zeros(3), 0.0)


@pytest.mark.parametrize("kind", [k for k in CONTROLLERS if k != "oracle"])
def test_step_is_pure(airframe_cfg, controller_cfg, lqr_gains, kind):
    # The same state and inputs give the same output, and the inputs are not mutated.
    p = make_params(kind, airframe_cfg, controller_cfg, lqr_gains(2), DT, 1.6)
    meas, sp = _hover_inputs(airframe_cfg.airframe)
    s0 = initial_state(p, meas)
    _, s1 = control_step(s0, meas, sp, p, DT)
    x = meas.x.copy()
    x[4] += 0.05
    m2 = dataclasses.replace(meas, t_s=DT, x=x)
    snapshot = {f.name: np.copy(getattr(s1, f.name)) if isinstance(getattr(s1, f.name), np.ndarray)
                else getattr(s1, f.name) for f in dataclasses.fields(s1)}
    a, sa = control_step(s1, m2, sp, p, DT)
    b, sb = control_step(s1, m2, sp, p, DT)
    np.testing.assert_array_equal(a.u_pwm, b.u_pwm)
    np.testing.assert_array_equal(sa.eps, sb.eps)
    for name, value in snapshot.items():
        if isinstance(value, np.ndarray):
            np.testing.assert_array_equal(getattr(s1, name), value)


def test_hover_command_is_the_trim(airframe_cfg, controller_cfg, lqr_gains):
    # At the reference, at rest, healthy: every controller commands m g / (4 Km).
    af = airframe_cfg.airframe
    for kind in ("baseline", "voltage-comp", "lpv"):
        p = make_params(kind, airframe_cfg, controller_cfg, lqr_gains(2), DT, 1.6)
        meas, sp = _hover_inputs(af, volt=12.6)
        out, _ = control_step(initial_state(p, meas), meas, sp, p, DT)
        expect = af.hover_pwm(1.6)
        if kind == "voltage-comp":
            expect /= voltage.lift_max(controller_cfg.voltage_comp, 1.0)
        np.testing.assert_allclose(out.u_pwm, expect, rtol=1e-9)


def test_lpv_trim_compensates_the_battery(airframe_cfg, controller_cfg, lqr_gains):
    # At 11.7 V the map says effectiveness 0.8: the lpv trim is m g / (4 Km 0.8).
    af = airframe_cfg.airframe
    p = make_params("lpv", airframe_cfg, controller_cfg, lqr_gains(3), DT, 1.6)
    meas, sp = _hover_inputs(af, volt=11.7)
    out, _ = control_step(initial_state(p, meas), meas, sp, p, DT)
    np.testing.assert_allclose(out.u_pwm, af.hover_pwm(1.6) / 0.8, rtol=1e-9)
    assert out.eff_v == pytest.approx(0.8)


def test_bumpless_transfer_keeps_feedback_continuous(airframe_cfg, controller_cfg, lqr_gains):
    # Given an lpv controller away from its reference (so the state feedback matters),
    # when a payload announcement changes the scheduled gain, the command changes by
    # the trim step only; without bumpless transfer it also jumps by (K_new - K_old) x.
    af = airframe_cfg.airframe
    km_mix = af.km_n * mixer(af)
    trim_step = np.linalg.solve(km_mix, np.array([0.2 * af.gravity_m_s2, 0, 0, 0]))

    def jump(bumpless: bool) -> float:
        cfg = dataclasses.replace(controller_cfg, switching=dataclasses.replace(
            controller_cfg.switching, bumpless=bumpless))
        p = make_params("lpv", airframe_cfg, cfg, lqr_gains(2), DT, 1.6)
        x = np.zeros(12)
        x[[0, 2, 4, 5, 6]] = [0.05, -0.03, 1.03, 0.05, 0.005]
        meas, sp = _hover_inputs(af, x=x)
        s = initial_state(p, meas)
        _, s = control_step(s, meas, sp, p, DT)
        _, s = control_step(s, dataclasses.replace(meas, t_s=DT), sp, p, DT)
        # The same step with and without the announcement: the difference is what the
        # announcement did to the command.
        plain, _ = control_step(s, dataclasses.replace(meas, t_s=2 * DT), sp, p, DT)
        after, _ = control_step(s, dataclasses.replace(meas, t_s=2 * DT, payload_kg=0.4),
                                sp, p, DT)
        assert not np.allclose(after.G, plain.G)                  # the gain did change
        return float(np.max(np.abs(after.u_pwm - plain.u_pwm - trim_step)))

    with_bumpless = jump(True)
    without = jump(False)
    # With bumpless transfer the announcement moves the command by the trim step only
    # (up to its effect on the estimator's vertical row); without it, the feedback part
    # jumps too, by an amount an order of magnitude larger.
    assert with_bumpless < 2e-5
    assert without > 10 * with_bumpless


@settings(max_examples=60, deadline=None)
@given(st.lists(st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                          st.floats(-1e6, 1e6)), min_size=12, max_size=12),
       st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.just(0.0), st.just(60.0)),
       st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.just(-5.0)),
       st.sampled_from([k for k in CONTROLLERS if k != "oracle"]))
def test_command_always_finite_and_in_range(airframe_cfg, controller_cfg, lqr_gains,
                                            xs, volt, payload, kind):
    # Whatever arrives, what leaves is finite and inside [0, pwm_max].
    af = airframe_cfg.airframe
    p = make_params(kind, airframe_cfg, controller_cfg, lqr_gains(2), DT, 1.6)
    meas, sp = _hover_inputs(af)
    s = initial_state(p, meas)
    _, s = control_step(s, meas, sp, p, DT)
    bad = Measurement(DT, np.array(xs, dtype=float), volt, payload)
    for k in range(3):
        out, s = control_step(s, dataclasses.replace(bad, t_s=(k + 2) * DT), sp, p, DT)
        assert np.all(np.isfinite(out.u_pwm))
        assert np.all(out.u_pwm >= 0.0) and np.all(out.u_pwm <= af.pwm_max)
        assert np.all(out.l_hat >= controller_cfg.estimator.eff_min - 1e-12)
        assert np.all(out.l_hat <= 1.0 + 1e-12)


def test_unknown_controller_is_refused(airframe_cfg, controller_cfg, lqr_gains):
    with pytest.raises(ValueError, match="unknown controller"):
        make_params("pid", airframe_cfg, controller_cfg, lqr_gains(2), DT, 1.6)


def test_kalman_steady_state_is_the_converged_full_filter(airframe_cfg, controller_cfg):
    # The full covariance recursion (filterpy predict/update) converges to the stored
    # steady state, and from there both forms give the same estimates.
    from filterpy.kalman import predict, update
    from companion.core import state_estimator as se
    af = airframe_cfg.airframe
    p = se.make_params(model.state_matrix(af), af.gravity_m_s2,
                       controller_cfg.state_estimator, DT)
    P = se.initial_covariance(p)
    x = np.zeros(12)
    for _ in range(2000):
        x, P = predict(x, P, F=p.F, Q=p.Q)
        x, P = update(x, P, np.zeros(12), np.diag(p.R_diag), np.eye(12))
    np.testing.assert_allclose(P, p.P_ss, atol=1e-12 * np.abs(p.P_ss).max() + 1e-18)
    rng = np.random.default_rng(4)
    B = model.input_matrix(af, 1.4)
    xs, xf, Pf = np.zeros(12), np.zeros(12), P
    for _ in range(50):
        u, y = rng.uniform(0, 0.05, 4), rng.normal(0, 0.01, 12)
        xs, _ = se.step(p, xs, p.P_ss, B, u, y)
        xf, Pf = se.step(p, xf, Pf, B, u, np.where(np.arange(12) == 0, y, y), dt_s=DT + 1e-13)
    np.testing.assert_allclose(xs, xf, atol=1e-9)


def test_reinit_keeps_what_is_still_true_and_starts_from_the_applied_command(airframe_cfg, controller_cfg, lqr_gains):
    """After a telemetry gap the shell re-initialises with `carry`: the announced mass and
    the fault estimate survive, the integrators and filters restart, and the lag model
    starts from the command the vehicle reports applying, not from the hover trim."""
    af, ctrl = airframe_cfg, controller_cfg
    p = make_params("lpv", af, ctrl, lqr_gains(2), DT, af.airframe.mass_kg + 0.2)
    meas = Measurement(t_s=0.0, x=np.zeros(12))
    s = initial_state(p, meas)
    dropped = af.airframe.mass_kg + 0.05
    faulty = np.array([1.0, 0.7, 1.0, 1.0])
    before = dataclasses.replace(
        s, mass_announced=dropped, eps=np.ones(4),
        est=dataclasses.replace(s.est, l_hat=faulty), t_detect=3.0)
    applied = np.array([0.01, 0.02, 0.03, 0.5])         # 0.5 is beyond pwm_max: clipped
    s2 = initial_state(p, meas, carry=before, u_applied=applied)
    assert s2.mass_announced == dropped and s2.mass_model == dropped
    np.testing.assert_array_equal(s2.est.l_hat, faulty)
    assert s2.t_detect == 3.0
    np.testing.assert_array_equal(s2.eps, np.zeros(4))
    np.testing.assert_allclose(s2.lag, np.clip(applied, 0.0, af.airframe.pwm_max))
    np.testing.assert_allclose(s2.u_prev, s2.lag)
    # Without a report the start is the trim at the carried (not the take-off) mass.
    s3 = initial_state(p, meas, carry=before)
    np.testing.assert_allclose(s3.lag, af.airframe.hover_pwm(dropped))
    # A non-finite report is ignored.
    s4 = initial_state(p, meas, u_applied=np.array([np.nan, 0.0, 0.0, 0.0]))
    np.testing.assert_allclose(s4.lag, af.airframe.hover_pwm(p.announced_mass_kg))


def test_solvers_load_on_first_use_or_at_preload():
    # Given a fresh interpreter, importing the replay path loads neither OSQP nor
    # filterpy (start-up cost); control.preload, which the live companion calls at
    # start, loads both, so no control step waits for an import mid-flight.
    import subprocess
    import sys
    code = ("import sys, companion.apps.replay, companion.apps.companion; "
            "a = [m in sys.modules for m in ('osqp', 'filterpy')]; "
            "from companion.core.control import preload; preload(); "
            "b = [m in sys.modules for m in ('osqp', 'filterpy')]; print(a, b)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "[False, False] [True, True]"

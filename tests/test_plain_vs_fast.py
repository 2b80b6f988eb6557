"""The fast forms of the control core against the plain forms beside them in the library.

The control step and the modules it calls are written for speed: Python floats for the
4-vector recursions, constants precomputed in make_params, the Kalman filter's input gain
Gd B from the structure of Gd, a screen in front of the estimator's divergence tests,
records filled without the dataclass __init__, OSQP set up without its conversions. Each
fast form has its plain form in the library, written as the equations read (the paper's
numbers in its comments): control_plain.control_step_plain for the step,
estimator.update_plain for (16)-(17) and (25)-(29), state_estimator.step_plain
(filterpy's predict/update), allocation.allocate_plain, scheduling's weights and
interpolation. They are held equal here on seeded random inputs and closed loops, to
1e-10 (no stored numbers).

Given, when, then: given the same inputs and state, when the fast and the plain forms run
(over whole closed-loop runs for the step), then every output and every state field
agrees.
"""
from __future__ import annotations

import dataclasses
import math
import struct

import numpy as np
import pytest
import scipy.sparse as sp

from companion.core import allocation, estimator, model, scheduling, state_estimator
from companion.core.control import (ControllerState, Measurement, OracleTruth, Setpoint,
                                    StepOutput, _weights, control_step, estimate_step,
                                    initial_state, make_params)
from companion.core.control_plain import control_step_plain
from companion.core.controllers import CONTROLLERS, controller_spec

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
        # the fast state holds its matrices as flat tuples, the plain one as arrays
        assert type(b) is type(a), what
        va, vb = estimator.as_arrays(a), estimator.as_arrays(b)
        for name in va:
            assert_same(va[name], vb[name], f"{what}.{name}")
    elif dataclasses.is_dataclass(a):
        assert type(a) is type(b), what
        for f in dataclasses.fields(a):
            assert_same(getattr(a, f.name), getattr(b, f.name), f"{what}.{f.name}")
    else:
        assert a == b, (what, a, b)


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


def test_kalman_fast_steps_are_the_plain_filterpy_step(airframe_cfg, controller_cfg):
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
                    state_estimator.step_plain(kf, x, P, B, u, y)[0])
        # and the full recursion (a state unmeasured, an irregular interval)
        y[rng.integers(0, 12, 2)] = np.nan
        dt = None if rng.random() < 0.5 else 0.013
        xb, Pb = state_estimator.step_plain(kf, x, P, B, u, y, dt)
        for xa, Pa in (state_estimator.step(kf, x, P, B, u, y, dt),
                       state_estimator.step_bu(kf, x, P, bu, y, dt)):
            assert_same(xa, xb)
            assert_same(Pa, Pb)


def test_weights_and_interpolation_are_the_plain_ones(airframe_cfg, controller_cfg, lqr_gains):
    # The fast weights equal scheduling's (coordinates, then the products), sum to one
    # and reproduce each vertex at its own coordinates; the interpolation on the flat
    # rows is scheduling.interpolate and an explicit sum.
    from companion.core.control import _weights_fast
    rng = np.random.default_rng(SEED + 2)
    for n in (1, 2, 3):
        gains = lqr_gains(n)
        p = make_params("lpv", airframe_cfg, controller_cfg, gains, DT, 1.6)
        for _ in range(200):
            eff = rng.uniform(0.3, 1.1, 4)
            mass = rng.uniform(1.0, 2.5)
            mu_ref, out_ref = _weights(gains, airframe_cfg, eff, mass)
            mu, outside = _weights_fast(p.derived, eff.tolist(), mass)
            assert outside == out_ref
            assert_same(np.array(mu), mu_ref)
            assert abs(sum(mu) - 1.0) < 1e-12
            mu = np.array(mu)
            explicit = sum(m * k for m, k in zip(mu, gains.K))
            assert_same((mu @ p.derived.K_rows).reshape(p.derived.K_shape), explicit)
            assert_same(scheduling.interpolate(mu, gains.K), explicit)
        for i, v in enumerate(gains.vertices):         # at a vertex, that vertex's gain
            mu, outside = _weights_fast(p.derived, list(v.eff), v.mass_kg)
            assert not outside and max(abs(m - (j == i)) for j, m in enumerate(mu)) < 1e-12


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


def test_allocation_is_the_plain_solve_then_osqp(airframe_cfg):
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
        u_ref, sat_ref = allocation.allocate_plain(km_mix, eff, w, af.pwm_max, weight)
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
def test_estimator_update_is_the_plain_one(airframe_cfg, controller_cfg, lqr_gains,
                                                 observer_weight):
    # Given a chain of random samples (measured and not, regular and irregular intervals,
    # with and without the vertical row and the sliding term, and inputs that make the
    # estimator reset), the fast update follows the plain one step for step.
    rng = np.random.default_rng(SEED + 5)
    p = _lpv_params(airframe_cfg, controller_cfg, lqr_gains(2), observer_weight).est
    af = airframe_cfg.airframe
    x = np.zeros(12)
    x[4] = 1.0
    s_fast, s_ref = estimator.initial_state(x), estimator.initial_state_plain(x)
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
        s_ref = estimator.update_plain(p, s_ref, *args[:7], sliding=args[7], dt_s=args[8])
        assert_same(s_fast, s_ref, f"step {k}")
        reasons.add(s_fast.last_reset.split(" ")[0])
        assert_same(estimator.mass_estimate(s_fast, 1.0, 3.0),
                    estimator.mass_estimate(s_ref, 1.0, 3.0))
    assert {"residual", "non-finite", "observer"} <= reasons     # the exact tests did run


def test_estimator_initial_state_is_the_plain_one():
    x0 = np.random.default_rng(SEED + 6).normal(size=12)
    s = estimator.initial_state(x0)
    assert_same(s, estimator.initial_state_plain(x0))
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


def _faulty_hover(af):
    """(fault, plants, z, setpoint) of the closed loops below: the linear model healthy
    and with `fault` (keyed by whether the fault is on), hovering at 1 m at 1.4 kg."""
    fault = np.array([0.6, 0.75, 1.0, 0.9])
    plants = {False: _linear_plant(af, 1.4, np.ones(4)), True: _linear_plant(af, 1.4, fault)}
    z = np.zeros(16)
    z[4] = 1.0
    z[12:] = af.hover_pwm(1.4)
    return fault, plants, z, Setpoint(np.array([0.0, 0.0, 1.0]), np.zeros(3), 0.0)


@pytest.mark.parametrize("kind", CONTROLLERS)
@pytest.mark.parametrize("scenario", [1, 2, 3])
def test_control_step_is_the_plain_step(airframe_cfg, controller_cfg, lqr_gains, kind,
                                              scenario):
    # Given a noisy closed loop on the linear model with a loss of effectiveness, a
    # battery sag, a payload announcement, missing and implausible measurements,
    # irregular sample intervals and (as in replay) known and unknown applied commands,
    # when the fast step and the plain one run side by side, then every output and every
    # state field agrees at every step.
    af = airframe_cfg.airframe
    rng = np.random.default_rng(SEED + 10 * scenario + len(kind))
    p = make_params(kind, airframe_cfg, controller_cfg, lqr_gains(scenario), DT, 1.4)
    fault, plants, z, sp_ = _faulty_hover(af)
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
            if controller_spec(kind).reads_truth else None
        u_applied = None
        if k > 200:                                         # replay-like
            u_applied = z[12:] if k % 3 else np.full(4, np.nan)
        if s_fast is None:
            s_fast = s_ref = initial_state(p, meas)
        out_f, s_fast = control_step(s_fast, meas, sp_, p, dt, oracle, u_applied)
        out_r, s_ref = control_step_plain(s_ref, meas, sp_, p, dt, oracle, u_applied)
        assert_same(out_f, out_r, f"step {k} output")
        assert_same(s_fast, s_ref, f"step {k} state")
        assert set(vars(out_f)) == {f.name for f in dataclasses.fields(StepOutput)}
        assert set(vars(s_fast)) == {f.name for f in dataclasses.fields(ControllerState)}
        events |= {("saturated", out_f.saturated), ("detected", out_f.detected),
                   ("rejected", out_f.rejected_fields > 0)}
        F, G, d = plants[faulty]
        z = F @ z + G @ out_f.u_pwm + d
    assert ("saturated", True) in events and ("rejected", True) in events
    if controller_spec(kind).scheduled:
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
        out_r, s_r = control_step_plain(s1, meas, sp_, p, DT)
        assert_same(out_f, out_r, name)
        assert_same(s_f, s_r, name)
        assert out_f.rejected_fields == sum(
            1 for v, lim in zip(x.tolist(), MEAS_LIMIT.tolist()) if v == v and not abs(v) <= lim)
    assert [control_step(s1, Measurement(2 * DT, cases[c], 12.4), sp_, p, DT)[0]
            .rejected_fields for c in ("near", "on", "beyond", "inf")] == [0, 0, 1, 1]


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


def noisy_sample(rng, k: int, z: np.ndarray, t: float):
    """(dt, true voltage, Measurement) of step k of a noisy closed loop on the linear
    model's state z: noise on every state, one state unmeasured every 37 steps and one
    implausible every 53, a 1.7x interval every 23, no voltage every 17, a sagging
    pack, the payload announced at step 150."""
    volt_true = 12.4 - 0.004 * k
    x = z[:12] + rng.normal(0, 0.005, 12)
    if k % 37 == 5:
        x[rng.integers(0, 12)] = np.nan
    if k % 53 == 9:
        x[rng.integers(0, 12)] = 1e6
    dt = DT if k % 23 != 11 else 0.017
    meas = Measurement(t + dt, x,
                       volt_true + rng.normal(0, 0.02) if k % 17 != 8 else math.nan,
                       0.3 if k == 150 else math.nan)
    return dt, volt_true, meas


@pytest.mark.parametrize("kind", CONTROLLERS)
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
    fault, plants, z, sp_ = _faulty_hover(af)
    s_full = s_est = None
    t = 0.0
    u_applied = None
    seen = set()
    for k in range(240):
        faulty = k >= 60
        dt, volt_true, meas = noisy_sample(rng, k, z, t)
        t = meas.t_s
        oracle = OracleTruth(fault if faulty else np.ones(4), 1.4, volt_true) \
            if controller_spec(kind).reads_truth else None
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
    if controller_spec(kind).scheduled:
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

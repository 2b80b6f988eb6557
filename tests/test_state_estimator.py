"""The Kalman filter's offline parts (companion/core/state_estimator.py) against independent
references: scipy's matrix exponential (Van Loan) and discrete Riccati solver, and the
scalar random walk's closed-form steady state. The companion computes them with numpy
only (a start-up without scipy); these tests are what ties them to scipy's."""
import dataclasses
import itertools
import math

import numpy as np
import pytest
import scipy.linalg

from companion.core import model, state_estimator
from companion.core.config import (ConfigError, DEFAULT_AIRFRAME, DEFAULT_CONTROLLER, load_airframe,
                              load_controller)

AF = load_airframe(DEFAULT_AIRFRAME).airframe
TUNING = load_controller(DEFAULT_CONTROLLER).state_estimator


def van_loan(A, dt):
    n = len(A)
    big = np.zeros((2 * n, 2 * n))
    big[:n, :n] = A
    big[:n, n:] = np.eye(n)
    E = scipy.linalg.expm(big * dt)
    return E[:n, :n], E[:n, n:]


@pytest.mark.parametrize("dt", [0.001, 0.01, 0.0137, 0.5, 3.0])
def test_discretise_is_the_matrix_exponential(dt):
    A = model.state_matrix(AF)
    F, Gd = state_estimator.discretise(A, dt)
    F_ref, Gd_ref = van_loan(A, dt)
    assert np.allclose(F, F_ref, rtol=1e-12, atol=1e-14)
    assert np.allclose(Gd, Gd_ref, rtol=1e-12, atol=1e-14 * dt)


def test_discretise_refuses_a_model_the_series_does_not_hold_for():
    A = model.state_matrix(AF).copy()
    A[0, 0] = -1.0                 # a pole: A is no longer nilpotent
    with pytest.raises(ValueError, match="nilpotent"):
        state_estimator.discretise(A, 0.01)


@pytest.mark.parametrize("dt", [0.002, 0.01, 0.05])
def test_steady_state_covariance_solves_the_riccati_equation_as_scipy_does(dt):
    kf = state_estimator.make_params(model.state_matrix(AF), AF.gravity_m_s2, TUNING, dt)
    R = np.diag(kf.R_diag)
    P = state_estimator.dare_filter(kf.F, kf.Q, R)
    P_ref = scipy.linalg.solve_discrete_are(kf.F.T, np.eye(12), kf.Q, R)
    scale = np.abs(P_ref).max()
    assert np.abs(P - P_ref).max() <= 1e-10 * scale
    F = kf.F
    residual = F @ P @ F.T - F @ P @ np.linalg.solve(P + R, P) @ F.T + kf.Q - P
    assert np.abs(residual).max() <= 1e-10 * scale
    assert np.array_equal(P, P.T)
    assert np.linalg.eigvalsh(P).min() > 0.0
    # the filter's steady gain and posterior are made from it
    K = P @ np.linalg.inv(P + R)
    assert np.allclose(kf.K_ss, K, rtol=1e-9, atol=1e-15)
    assert np.allclose(kf.P_ss, (np.eye(12) - K) @ P, rtol=1e-9, atol=1e-18)


@pytest.mark.parametrize("q, r", [(1.0, 1.0), (1e-6, 1e-2), (4.0, 1e-4)])
def test_random_walk_steady_state_is_the_closed_form(q, r):
    # x+ = x + w (var q), y = x + v (var r): P^2 / (P + r) = q
    P = state_estimator.dare_filter(np.eye(1), np.array([[q]]), np.array([[r]]))
    assert P[0, 0] == pytest.approx((q + math.sqrt(q * q + 4.0 * q * r)) / 2.0, rel=1e-12)


def test_a_riccati_equation_without_a_solution_is_refused():
    # an unstable state that is never measured (infinite measurement variance): its
    # covariance grows without bound, there is no steady state
    with pytest.raises(ValueError, match="did not converge"):
        state_estimator.dare_filter(np.array([[2.0]]), np.array([[1.0]]),
                                    np.array([[np.inf]]))


def test_a_singular_doubling_step_is_a_value_error(monkeypatch):
    def singular(*_):
        raise np.linalg.LinAlgError("Singular matrix")
    monkeypatch.setattr(state_estimator.np.linalg, "solve", singular)
    with pytest.raises(ValueError, match="did not converge"):
        state_estimator.dare_filter(np.eye(2), np.eye(2), np.eye(2))


def test_scipy_takes_over_where_the_doubling_fails(monkeypatch):
    A = model.state_matrix(AF)
    kf = state_estimator.make_params(A, AF.gravity_m_s2, TUNING, 0.01)

    def fails(*_, **__):
        raise ValueError("the Kalman filter's Riccati equation did not converge")
    monkeypatch.setattr(state_estimator, "dare_filter", fails)
    kf2 = state_estimator.make_params(A, AF.gravity_m_s2, TUNING, 0.01)
    assert np.abs(kf2.K_ss - kf.K_ss).max() <= 1e-9 * np.abs(kf.K_ss).max()
    monkeypatch.setattr(scipy.linalg, "solve_discrete_are", fails)
    with pytest.raises(ConfigError, match="no steady state"):
        state_estimator.make_params(A, AF.gravity_m_s2, TUNING, 0.01)


def test_tuning_corners_give_a_stable_steady_filter_or_a_config_error():
    """Over the corners of the tuning ranges and periods from 0.1 ms to 1 s, make_params
    either gives a finite steady-state gain whose filter is stable (spectral radius of
    (I - K) F below 1, as the steady Kalman filter's must be) or a ConfigError: no other
    exception (a traceback for the user)."""
    A = model.state_matrix(AF)
    solved = 0
    for acc, ang, meas, dt in itertools.product([1e-6, 1.0, 100.0], [1e-6, 1.0, 1000.0],
                                                [1e-6, 1e-2, 10.0], [1e-4, 0.01, 0.2, 1.0]):
        t = dataclasses.replace(TUNING, accel_noise_m_s2=acc, ang_accel_noise_rad_s2=ang,
                                meas_noise_std=(meas,) * 12)
        try:
            kf = state_estimator.make_params(A, AF.gravity_m_s2, t, dt)
        except ConfigError as exc:
            assert "no steady state" in str(exc)
            continue
        assert np.all(np.isfinite(kf.K_ss)) and np.all(np.isfinite(kf.P_ss))
        closed = (np.eye(12) - kf.K_ss) @ kf.F
        assert np.abs(np.linalg.eigvals(closed)).max() < 1.0, (acc, ang, meas, dt)
        solved += 1
    assert solved >= 90

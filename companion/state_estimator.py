"""Kalman filter of the 12-state design model over the noisy measurements (filterpy).

State x (12, paper frame, model.py order); input: the modelled rotor command over the
last period (PWM, motor-lag model), with the effectiveness and mass the controller
currently believes; measurement y (12,), NaN where a state is not measured.
Discrete model, exact for the linear design model with a zero-order hold:
    x_{k+1} = F x_k + Gd (B(m, eff) u_k + G g),  F = expm(A dt),  Gd = int_0^dt expm(A s) ds
Process noise: white accelerations (accel_noise on vx, vy, vz; ang_accel_noise on p, q,
r), mapped through Gd. The paper used a Luenberger observer and a 30/(s+30) low-pass;
a Kalman filter with the same model is the standard form of that observer.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
from filterpy.kalman import predict as kf_predict, update as kf_update

from .config import StateEstimatorTuning, N_STATES
from .model import IP, IQ, IR, IVX, IVY, IVZ, gravity_vector


@dataclass(frozen=True)
class KFParams:
    F: np.ndarray      # (12,12)
    Gd: np.ndarray     # (12,12)
    Q: np.ndarray      # (12,12)
    R_diag: np.ndarray # (12,)
    g_d: np.ndarray    # (12,) Gd G g


def make_params(A: np.ndarray, gravity_m_s2: float, tuning: StateEstimatorTuning,
                dt_s: float) -> KFParams:
    n = N_STATES
    # Van Loan: expm([[A, I], [0, 0]] dt) = [[F, Gd], [0, I]].
    big = np.zeros((2 * n, 2 * n))
    big[:n, :n] = A
    big[:n, n:] = np.eye(n)
    E = scipy.linalg.expm(big * dt_s)
    F, Gd = E[:n, :n], E[:n, n:]
    q = np.zeros(n)
    q[[IVX, IVY, IVZ]] = tuning.accel_noise_m_s2 ** 2 / dt_s
    q[[IP, IQ, IR]] = tuning.ang_accel_noise_rad_s2 ** 2 / dt_s
    Q = Gd @ np.diag(q) @ Gd.T
    R_diag = np.asarray(tuning.meas_noise_std, dtype=float) ** 2
    return KFParams(F=F, Gd=Gd, Q=Q, R_diag=R_diag,
                    g_d=Gd @ gravity_vector()[:, 0] * gravity_m_s2)


def initial_covariance(p: KFParams) -> np.ndarray:
    return np.diag(p.R_diag * 100.0)


def step(p: KFParams, x: np.ndarray, P: np.ndarray, B: np.ndarray, u_pwm: np.ndarray,
         y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Predict over the last period with input u_pwm, then update with y."""
    x, P = kf_predict(x, P, F=p.F, Q=p.Q, u=u_pwm, B=p.Gd @ B)
    x = x + p.g_d
    ok = ~np.isnan(y)
    if not ok.any():
        return x, P
    H = np.eye(N_STATES)[ok]
    x, P = kf_update(x, P, y[ok], np.diag(p.R_diag[ok]), H)
    return x, P

"""Effectiveness-aware allocation of a wrench demand to the four motors.

Input: wrench demand w (4,) [u_z N, u_theta N.m, u_phi N.m, u_psi N.m], per-motor
effectiveness eff (4,) in (0, 1], the airframe. Output: PWM commands in [0, pwm_max].
Unsaturated case: the exact solution of  Km Mix diag(eff) u = w  (Mix is invertible).
When that solution leaves [0, pwm_max], the box-constrained weighted least squares
    min_u || W (Km Mix diag(eff) u - w) ||^2   s.t. 0 <= u <= pwm_max
is solved with OSQP, so the produced wrench is the closest to the demanded one in the
priority weights W (roll and pitch first by default).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import osqp
import scipy.sparse as sp

from .config import N_MOTORS


@dataclass(frozen=True)
class Allocation:
    u_pwm: np.ndarray     # (4,) within [0, pwm_max]
    saturated: bool       # the exact solution was out of range
    wrench: np.ndarray    # (4,) wrench the commands produce with eff


def allocate(km_mix: np.ndarray, eff: np.ndarray, w: np.ndarray, pwm_max: float,
             weight: np.ndarray) -> Allocation:
    """Allocate wrench `w` with effectiveness `eff`; km_mix = Km * Mix (4x4)."""
    E = km_mix * eff[None, :]
    u = np.linalg.solve(E, w)
    if np.all(u >= 0.0) and np.all(u <= pwm_max) and np.all(np.isfinite(u)):
        return Allocation(u_pwm=u, saturated=False, wrench=E @ u)
    u = box_least_squares(E, w, pwm_max, weight)
    return Allocation(u_pwm=u, saturated=True, wrench=E @ u)


def box_least_squares(E: np.ndarray, w: np.ndarray, pwm_max: float,
                      weight: np.ndarray) -> np.ndarray:
    """argmin ||diag(weight) (E u - w)||^2 over 0 <= u <= pwm_max, with OSQP.
    Solved in the scaled variable v = u / pwm_max for conditioning."""
    Es = np.diag(weight) @ E * pwm_max
    ws = weight * w
    P = sp.csc_matrix(Es.T @ Es)
    q = -Es.T @ ws
    solver = osqp.OSQP()
    solver.setup(P=P, q=q, A=sp.identity(N_MOTORS, format="csc"), l=np.zeros(N_MOTORS),
                 u=np.ones(N_MOTORS), verbose=False, eps_abs=1e-9, eps_rel=1e-9,
                 polishing=True, max_iter=4000)
    res = solver.solve(raise_error=False)
    v = res.x
    if v is None or not np.all(np.isfinite(v)):
        # OSQP failed (should not happen for a 4-variable box QP): fall back to clipping.
        v = np.clip(np.linalg.lstsq(Es, ws, rcond=None)[0], 0.0, 1.0)
    return np.clip(v, 0.0, 1.0) * pwm_max

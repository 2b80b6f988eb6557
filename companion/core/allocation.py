"""Effectiveness-aware allocation of a wrench demand to the four motors.

Input: wrench demand w (4,) [u_z N, u_theta N.m, u_phi N.m, u_psi N.m], per-motor
effectiveness eff (4,) in [0, 1] (a motor at 0 makes the exact system singular: the box
least squares below allocates it), the airframe. Output: PWM commands in [0, pwm_max].
Unsaturated case: the exact solution of  Km Mix diag(eff) u = w  (Mix is invertible).
When that solution leaves [0, pwm_max], the box-constrained weighted least squares
    min_u || W (Km Mix diag(eff) u - w) ||^2   s.t. 0 <= u <= pwm_max
is solved with OSQP, so the produced wrench is the closest to the demanded one in the
priority weights W (roll and pitch first by default).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import N_MOTORS
from .model import solve_list

_SOLVER: dict = {}


def _osqp() -> dict:
    """OSQP, scipy.sparse and the box 0 <= v <= 1 of `box_least_squares`, imported on
    the first saturated step (they take a third of a second to import, and most runs
    and every estimate-only replay never need them; the live companion imports them at
    start, `preload`, so that no control step waits). The box is the same for every
    call (OSQP copies what it is given, so it is never modified)."""
    if not _SOLVER:
        import osqp
        import scipy.sparse as sp
        box_l, box_u = np.zeros(N_MOTORS), np.ones(N_MOTORS)
        for a in (box_l, box_u):
            a.flags.writeable = False
        try:
            # osqp >= 1 looks for its linear-algebra backends (importing each) on every
            # OSQP(); the default one, named once, is the one it would find.
            from osqp.interface import default_algebra
            options = {"algebra": default_algebra()}
        except (ImportError, AttributeError):        # pragma: no cover - osqp 0.6
            options = {}
        _SOLVER.update(osqp=osqp, sp=sp, A=sp.identity(N_MOTORS, format="csc"), l=box_l,
                       u=box_u, options=options)
    return _SOLVER


def preload() -> None:
    """Import what the saturated case needs now rather than at its first step."""
    _osqp()


@dataclass(frozen=True)
class Allocation:
    u_pwm: np.ndarray     # (4,) within [0, pwm_max]
    saturated: bool       # the exact solution was out of range
    wrench: np.ndarray    # (4,) wrench the commands produce with eff


def allocate(km_mix: np.ndarray, eff: np.ndarray, w: np.ndarray, pwm_max: float,
             weight: np.ndarray) -> Allocation:
    """Allocate wrench `w` with effectiveness `eff`; km_mix = Km * Mix (4x4)."""
    eff = np.asarray(eff, dtype=float)
    u, saturated = allocate_pwm(km_mix, eff, np.asarray(w, dtype=float), pwm_max, weight)
    u = np.array(u)
    return Allocation(u_pwm=u, saturated=saturated, wrench=(km_mix * eff[None, :]) @ u)


def allocate_pwm(km_mix: np.ndarray, eff: np.ndarray, w: np.ndarray, pwm_max: float,
                 weight: np.ndarray) -> tuple[list[float], bool]:
    """(u_pwm as 4 floats, saturated) of `allocate`, without the produced wrench; eff and
    w float64 arrays (4,)."""
    E = km_mix * eff
    if not eff.all():                    # a motor at effectiveness 0: E is singular
        return box_least_squares(E, w, pwm_max, weight).tolist(), True
    u = solve_list(E, w)
    u1, u2, u3, u4 = u
    if (0.0 <= u1 <= pwm_max and 0.0 <= u2 <= pwm_max and 0.0 <= u3 <= pwm_max
            and 0.0 <= u4 <= pwm_max):           # also false for NaN
        return u, False
    return box_least_squares(E, w, pwm_max, weight).tolist(), True


def box_least_squares(E: np.ndarray, w: np.ndarray, pwm_max: float,
                      weight: np.ndarray) -> np.ndarray:
    """argmin ||diag(weight) (E u - w)||^2 over 0 <= u <= pwm_max, with OSQP.
    Solved in the scaled variable v = u / pwm_max for conditioning."""
    Es = np.diag(weight) @ E * pwm_max
    ws = weight * w
    P = _upper_csc(Es.T @ Es)
    q = -Es.T @ ws
    s = _osqp()
    solver = s["osqp"].OSQP(**s["options"])
    solver.setup(P=P, q=q, A=s["A"], l=s["l"], u=s["u"], verbose=False, eps_abs=1e-9,
                 eps_rel=1e-9, polishing=True, max_iter=4000)
    res = solver.solve(raise_error=False)
    v = res.x
    if v is None or not np.all(np.isfinite(v)):
        # OSQP failed (should not happen for a 4-variable box QP): fall back to clipping.
        v = np.clip(np.linalg.lstsq(Es, ws, rcond=None)[0], 0.0, 1.0)
    return np.clip(v, 0.0, 1.0) * pwm_max


def _upper_csc(H: np.ndarray):
    """The upper triangle of the symmetric H as the CSC matrix OSQP works on: the same
    non-zeros, in the same order, as OSQP's own sp.triu(sp.csc_matrix(H)), formed
    directly (the conversions cost more than the solve)."""
    n = H.shape[0]
    rows = H.T.tolist()                     # column j of H is row j of H.T
    data, indices, indptr = [], [], [0]
    for j in range(n):
        col = rows[j]
        for i in range(j + 1):
            if col[i] != 0.0:
                data.append(col[i])
                indices.append(i)
        indptr.append(len(data))
    return _osqp()["sp"].csc_matrix((np.array(data, dtype=float),
                                     np.array(indices, dtype=np.int32),
                                     np.array(indptr, dtype=np.int32)), shape=(n, n))


def allocate_plain(km_mix: np.ndarray, eff: np.ndarray, w: np.ndarray, pwm_max: float,
                   weight: np.ndarray) -> tuple[np.ndarray, bool]:
    """(u_pwm, saturated) of `allocate_pwm` in its plain form, for reading and for the
    tests that hold the fast form to it: u = (Km Mix diag(eff))^-1 w when that lies in
    [0, pwm_max], else the box-constrained least squares with OSQP set up the ordinary
    way (scipy's triu of the dense Hessian, OSQP's own defaults for the rest)."""
    import osqp
    import scipy.sparse as sp
    eff, w = np.asarray(eff, dtype=float), np.asarray(w, dtype=float)
    E = km_mix * eff[None, :]
    # a motor at effectiveness 0 makes E singular: straight to the least squares
    u = np.linalg.solve(E, w) if np.all(eff != 0.0) else np.full(N_MOTORS, np.nan)
    if np.all(u >= 0.0) and np.all(u <= pwm_max) and np.all(np.isfinite(u)):
        return u, False
    Es = np.diag(weight) @ E * pwm_max          # v = u / pwm_max for conditioning
    ws = weight * w
    solver = osqp.OSQP()
    solver.setup(P=sp.csc_matrix(Es.T @ Es), q=-Es.T @ ws, A=sp.identity(N_MOTORS, format="csc"),
                 l=np.zeros(N_MOTORS), u=np.ones(N_MOTORS), verbose=False, eps_abs=1e-9,
                 eps_rel=1e-9, polishing=True, max_iter=4000)
    v = solver.solve(raise_error=False).x
    if v is None or not np.all(np.isfinite(v)):
        v = np.clip(np.linalg.lstsq(Es, ws, rcond=None)[0], 0.0, 1.0)
    return np.clip(v, 0.0, 1.0) * pwm_max, True

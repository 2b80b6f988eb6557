"""Per-motor loss-of-effectiveness estimator: the observer (16)-(17) and the finite-time
adaptive law (25)-(29), in the corrected form of PAPER-NOTES defects 2 and 3.

Inputs per step (all things a companion knows):
    x_hat (12,)       state estimate, paper frame (only vz, q, p, r, phi, theta are used
                      by the regression; the observer uses the measured components)
    y (12,)           measurement, NaN where not measured (observer only)
    u_mean_pwm (4,)   modelled rotor command over the last period (motor-lag model of the
                      commands actually sent), PWM
    eff_v             voltage-derived effectiveness (applies to all motors)
    mass_kg           mass used in the vertical row (announced, or estimated)
    use_vertical      whether the vertical row takes part (False when the mass is unknown:
                      then l is identified from the rotational rows only, see below)
Output: l_hat (4,) fault effectiveness in [eff_min, 1] (1 healthy), and the diagnostics.

Regression (defect 3). For the rows that carry the input, in wrench order
r = [vz, q, p, r] (model.DYNAMIC_ROWS),
    d/dt x_r = k(x) + Phi(t) l,   Phi = diag(c/m, 1/Iy, 1/Ix, 1/Iz) Mix diag(Km eff_v u)
with c = cos(theta) cos(phi) on the vertical row and k(x) = [-g - K3 vz/m, -K5 q/Iy,
-K4 p/Ix, -K6 r/Iz] the known part (gravity and the assumed drag). No derivative is taken:
with a first-order filter of time constant kappa on x_r, k and Phi,
    y_k = (x_r,k - x_f,k)/kappa - k_f,k = Phi_f,k l
holds exactly in discrete time for constant l when the filters are updated with
alpha = 1 - exp(-dt/kappa) (the derivative term then reads alpha (x_r - x_f)/dt) and
Phi_{k-1} is the mean over the last period (the order of updates in `update` is what
makes it exact, at any sample interval). Each row is normalised by its value at
hover (so that the four rows carry comparable information) and weighted by row_weight.
Then (26), with forgetting factor k_FF, in the normalised units:
    M <- M + beta (Phi_f^T Phi_f - M),   N <- N + beta (Phi_f^T y - N),  beta = 1 - e^{-k_FF dt}
so that N = M l for constant l, from measured signals only (never the true fault).
Adaptive law (28)-(29) with the per-actuator regressor (defect 2), Euler-discretised:
    l_dot = -Gamma [w_o Phi_x^T P e_x + M Omega_f1 (M l - N)/||M l - N|| + M Omega_f2 (M l - N)]
e_x = x_obs - y is the error of the scheduled observer (16)-(17),
    x_obs_dot = A x_obs + B(m) diag(eff_v u) l + G g - Ko (C x_obs - y),
and l is projected onto [eff_min, 1] after each step. Setting omega_f1 = 0 gives the
comparison variant without the sliding-mode term R(t).

What is identifiable from what (the rows are orthogonal in the motor space):
- the roll, pitch and yaw rows (known inertias) identify the differences between motors
  at every instant, and the common scale only through the rotational dynamics'
  response to changes in the commands;
- the vertical row identifies (common effectiveness) / mass: with the mass announced it
  gives the common effectiveness; with the mass unknown the vertical row is left out of
  the fault regression (use_vertical=False) and instead gives the mass from the
  effectiveness found on the rotational rows (`update_mass`). In steady hover, where the
  commands hardly vary, a common loss of effectiveness and a heavier payload cannot be
  told apart: both show only as more thrust for the same acceleration.

Two forms of the same step: `update_plain` writes the equations above as they read, in
numpy; `update_fast` (what the control step runs) writes them out on Python floats, in
parts (_regression_fast, _moments_fast, _observer_fast, _adaptive_law_fast).
tests/test_plain_vs_fast.py holds the two equal to 1e-10.
"""
from __future__ import annotations

import math
import sys
from dataclasses import dataclass, replace

import numpy as np

from .config import Airframe, EstimatorTuning, N_MOTORS
from .model import DYNAMIC_ROWS, IP, IPHI, IQ, IR, ITHETA, IVZ, frozen_new, mixer

_ROWS = np.array(DYNAMIC_ROWS)
# ||x_obs||^2 below this keeps every |x_obs| under 2.5e5, so max |x_obs - mean(x_obs)|
# (at most twice that) under the divergence threshold of 1e6: the exact test is skipped.
_OBS_SAFE_SQ = 2.5e5 ** 2
_FLOAT_MAX = sys.float_info.max       # what np.nan_to_num puts for +inf
_ZEROS4 = (0.0,) * 4
_ZEROS16 = (0.0,) * 16


@dataclass(frozen=True)
class EstimatorParams:
    tuning: EstimatorTuning
    dt_s: float
    gravity_m_s2: float
    km_mix: np.ndarray          # (4,4) Km * Mix
    inv_inertia: np.ndarray     # (3,) 1/Iy, 1/Ix, 1/Iz for rows q, p, r
    drag: np.ndarray            # (4,) K3, K5, K4, K6 for rows vz, q, p, r
    row_norm: np.ndarray        # (4,) 1/(hover scale of the row) * row_weight
    alpha: float                # 1 - exp(-dt / kappa), at the nominal period
    beta: float                 # 1 - exp(-k_FF dt)
    beta_mass: float
    # Observer (16)-(17), on the 12 states, with the gains of the gain file.
    A: np.ndarray               # (12,12)
    Ko: np.ndarray              # (12,12) gain on the full innovation (zero columns unmeasured)
    P_obs: np.ndarray           # (12,12)
    # Derived once for the step (the same numbers as above, in the forms it uses):
    row_w: tuple                # row weights as floats: row_w[use_vertical], the vertical
                                # row's weight 0 in row_w[False] (left out)
    consts: tuple               # (g, K3, K5, K4, K6, 1/Iy, 1/Ix, 1/Iz) as Python floats
    km_row0: tuple              # (4,) Km Mix[0] (times c/m in the step), floats
    km_rot: tuple               # (12,) diag(1/Iy, 1/Ix, 1/Iz) Km Mix[1:], row-major floats
    P_obs_rows: np.ndarray      # (4,12) the rows DYNAMIC_ROWS of P_obs, read only
    # The observer's Euler step as one product on z = [x_obs; e_x; B l + k on the rows
    # vz, q, p, r] (28): x_obs+ = x_obs + dt obs_rate z = obs_step z at the nominal period.
    obs_rate: np.ndarray        # (12,28) [A, -Ko, S], S (12,4) puts row r at DYNAMIC_ROWS[r]
    obs_step: np.ndarray        # (12,28) [I + dt A, -dt Ko, dt S], nominal dt; read only


def make_params(af: Airframe, tuning: EstimatorTuning, dt_s: float, nominal_mass_kg: float,
                A: np.ndarray, Ko_full: np.ndarray, P_obs: np.ndarray) -> EstimatorParams:
    """Precompute the constants. The row normalisation is the regressor's size at hover."""
    km_mix = af.km_n * mixer(af)
    inv_inertia = np.array([1.0 / af.iy_kg_m2, 1.0 / af.ix_kg_m2, 1.0 / af.iz_kg_m2])
    u_hover = np.full(N_MOTORS, af.hover_pwm(nominal_mass_kg))
    b = np.concatenate(([1.0 / nominal_mass_kg], inv_inertia))
    phi_hover = b[:, None] * km_mix * u_hover[None, :]
    scale = np.linalg.norm(phi_hover, axis=1)
    k1, k2, k3 = af.drag_lin_n_s_m
    k4, k5, k6 = af.drag_rot_n_m_s_rad
    drag = np.array([k3, k5, k4, k6])
    row_norm = np.asarray(tuning.row_weight) / scale
    row_norm_rot = row_norm * np.array([0.0, 1.0, 1.0, 1.0])
    S = np.zeros((len(A), N_MOTORS))
    S[_ROWS, np.arange(N_MOTORS)] = 1.0
    return EstimatorParams(
        tuning=tuning, dt_s=dt_s, gravity_m_s2=af.gravity_m_s2, km_mix=km_mix,
        inv_inertia=inv_inertia, drag=drag,
        row_norm=row_norm,
        alpha=1.0 - math.exp(-dt_s / tuning.kappa_s),
        beta=1.0 - math.exp(-tuning.k_ff_1_s * dt_s),
        beta_mass=1.0 - math.exp(-tuning.mass_k_ff_1_s * dt_s),
        A=A, Ko=Ko_full, P_obs=P_obs,
        row_w=(tuple(row_norm_rot.tolist()), tuple(row_norm.tolist())),
        consts=(float(af.gravity_m_s2), *drag.tolist(), *inv_inertia.tolist()),
        km_row0=tuple(km_mix[0].tolist()),
        km_rot=tuple((inv_inertia[:, None] * km_mix[1:]).ravel().tolist()),
        P_obs_rows=_read_only(np.array(P_obs[_ROWS], dtype=float)),
        obs_rate=_read_only(np.hstack([A, -Ko_full, S])),
        obs_step=_read_only(np.hstack([np.eye(len(A)) + dt_s * A, -dt_s * Ko_full,
                                       dt_s * S])))


def _read_only(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


@dataclass(frozen=True)
class EstimatorState:
    """The 4x4 matrices are tuples of 16 floats, row-major (np.reshape(s.M, (4, 4))), the
    4-vectors tuples of 4 floats: the step works on Python floats (see `update_fast`)."""
    l_hat: np.ndarray       # (4,) estimate, fault effectiveness
    x_f: tuple              # (4,) filtered x_r
    k_f: tuple              # (4,) filtered known part
    phi_f: tuple            # (16,) = (4,4) filtered regressor (unnormalised)
    M: tuple                # (16,) = (4,4), symmetric
    N: tuple                # (4,)
    x_obs: np.ndarray       # (12,) observer state
    inv_mass_num: float     # mass estimate: filtered sum y*h and h*h on the vertical row
    inv_mass_den: float
    resets: int
    last_reset: str


def initial_state(x0: np.ndarray) -> EstimatorState:
    """Healthy estimate, filters at rest on the first state estimate."""
    x0 = np.asarray(x0, dtype=float)
    return EstimatorState(
        l_hat=np.ones(N_MOTORS), x_f=tuple(x0[_ROWS].tolist()), k_f=_ZEROS4,
        phi_f=_ZEROS16, M=_ZEROS16, N=_ZEROS4,
        x_obs=x0.copy(), inv_mass_num=0.0, inv_mass_den=0.0, resets=0, last_reset="")


def regressor(p: EstimatorParams, x: np.ndarray, u_pwm: np.ndarray, eff_v: float,
              mass_kg: float) -> tuple[np.ndarray, np.ndarray]:
    """(Phi (4,4), k (4,)) of the rows vz, q, p, r at state x and rotor commands u."""
    c = math.cos(x[ITHETA]) * math.cos(x[IPHI])
    b = np.array([c / mass_kg, p.inv_inertia[0], p.inv_inertia[1], p.inv_inertia[2]])
    phi = b[:, None] * p.km_mix * (eff_v * u_pwm)[None, :]
    known = np.array([-p.gravity_m_s2 - p.drag[0] * x[IVZ] / mass_kg,
                      -p.drag[1] * x[IQ] * p.inv_inertia[0],
                      -p.drag[2] * x[IP] * p.inv_inertia[1],
                      -p.drag[3] * x[IR] * p.inv_inertia[2]])
    return phi, known


def update(p: EstimatorParams, s: EstimatorState, x_hat: np.ndarray, y: np.ndarray,
           u_mean_pwm: np.ndarray, x_prev: np.ndarray, eff_v: float, mass_kg: float,
           use_vertical: bool, sliding: bool = True, dt_s: float | None = None
           ) -> EstimatorState:
    """One estimator step at the new sample, dt_s after the previous one (default: the
    nominal period). `x_prev` is the state of the previous sample, with which the last
    period's regressor Phi_{k-1} is formed.

    The filters use alpha = 1 - exp(-dt/kappa); with D = alpha (x_k - x_f,k) the
    recursions of D/dt and of the filtered k + Phi l are the same for any alpha, so
    y = alpha (x_k - x_f,k)/dt - k_f = Phi_f l holds exactly at any sample interval
    (log replay has irregular ones)."""
    y = np.asarray(y, dtype=float)
    return update_fast(p, s, np.asarray(x_hat, dtype=float), y,
                       np.asarray(u_mean_pwm, dtype=float).tolist(),
                       np.asarray(x_prev, dtype=float).tolist(),
                       eff_v, mass_kg, use_vertical, sliding, dt_s,
                       bool(np.isfinite(y).all()))


def solve_spd(a, b) -> list[float]:
    """np.linalg.solve(a, b) for a symmetric positive definite 4x4 a (flat, row-major;
    the upper triangle is read) and a 4-vector b, by Gaussian elimination without
    pivoting (a = L D L^T), which is backward stable for such matrices (no pivot growth;
    the adaptive law's I + c M^2, c >= 0, is one). A system it cannot solve (a zero
    pivot, or a result that is not finite: singular or non-finite) goes to
    np.linalg.solve itself, so that it raises or returns exactly as that does."""
    x = _solve_spd(a[0], a[1], a[2], a[3], a[5], a[6], a[7], a[10], a[11], a[15], *b)
    if x is not None:
        return list(x)
    return np.linalg.solve(np.reshape(np.array(a, dtype=float), (4, 4)),
                           np.array(b, dtype=float)).tolist()


def _solve_spd(a00, a01, a02, a03, a11, a12, a13, a22, a23, a33, b0, b1, b2, b3):
    """`solve_spd` on the upper triangle and b as floats: the solution as a tuple, or
    None when the elimination meets a zero pivot or ends on a value that is not finite."""
    try:
        # column 0
        l1, l2, l3 = a01 / a00, a02 / a00, a03 / a00
        a11 -= l1 * a01
        a12 -= l1 * a02
        a13 -= l1 * a03
        a22 -= l2 * a02
        a23 -= l2 * a03
        a33 -= l3 * a03
        b1 -= l1 * b0
        b2 -= l2 * b0
        b3 -= l3 * b0
        # column 1
        l2, l3 = a12 / a11, a13 / a11
        a22 -= l2 * a12
        a23 -= l2 * a13
        a33 -= l3 * a13
        b2 -= l2 * b1
        b3 -= l3 * b1
        # column 2
        l3 = a23 / a22
        a33 -= l3 * a23
        b3 -= l3 * b2
        # back substitution on the upper triangle
        x3 = b3 / a33
        x2 = (b2 - a23 * x3) / a22
        x1 = (b1 - a12 * x2 - a13 * x3) / a11
        x0 = (b0 - a01 * x1 - a02 * x2 - a03 * x3) / a00
    except ZeroDivisionError:
        return None
    if math.isfinite(x0 + x1 + x2 + x3):
        return x0, x1, x2, x3
    return None


def update_fast(p: EstimatorParams, s: EstimatorState, x_hat: np.ndarray, y: np.ndarray,
                u_mean_pwm: list, x_prev: list, eff_v: float, mass_kg: float,
                use_vertical: bool, sliding: bool, dt_s: float | None,
                y_complete: bool) -> EstimatorState:
    """`update` for x_hat and y float64 (12,) arrays, u_mean_pwm (4) and x_prev (12) lists
    of floats, told whether y is finite everywhere (`y_complete`).

    The equations above written out on Python floats for the 4x4 and 4-vector algebra
    (Phi, its filter, the weighted rows, M = Phi_w^T Phi_w (symmetric: its upper
    triangle), N, the residual M l - N and its norm, M^2 = M^T M, M N, the 4x4 solve,
    the projection, the mass filters), each sum of products in its own order (so the
    rounding differs from numpy's in the last bits, not the numbers); numpy only for the
    observer's 12x12 products. B l, zero outside the rows vz, q, p, r, is formed on those
    four rows only, and of P_obs e_x the rows the observer term reads. Matrix entries
    are named after their row and column (f12 = Phi_f[1, 2])."""
    t = p.tuning
    dt, alpha, beta, beta_mass = _rates(p, dt_s)
    q, f, kn, k_f, x_f, yr = _regression_fast(p, s, x_hat, x_prev, u_mean_pwm, eff_v, mass_kg,
                                             alpha, dt)
    w, m, nv = _moments_fast(p, s, f, yr, use_vertical, beta)
    l_prev = s.l_hat.tolist()
    x_obs, obs_term = _observer_fast(p, s, y, y_complete, q, kn, w, l_prev, dt, dt_s)
    (l0, l1, l2, l3), nrm = _adaptive_law_fast(p, m, nv, obs_term, l_prev, dt, sliding)
    f00, f01, f02, f03 = f[:4]
    m00, m01, m02, m03, m11, m12, m13, m22, m23, m33 = m
    n0, n1, n2, n3 = nv

    # Mass: the vertical row y_vz = (1/m) h with h the filtered specific thrust times m.
    h = (f00 * l0 + f01 * l1 + f02 * l2 + f03 * l3) * mass_kg
    num = s.inv_mass_num + beta_mass * (h * yr[0] - s.inv_mass_num)
    den = s.inv_mass_den + beta_mass * (h * h - s.inv_mass_den)

    new = frozen_new(EstimatorState, {
        "l_hat": np.array((l0, l1, l2, l3)), "x_f": x_f, "k_f": k_f, "phi_f": f,
        "M": (m00, m01, m02, m03, m01, m11, m12, m13, m02, m12, m22, m23,
              m03, m13, m23, m33),
        "N": nv, "x_obs": x_obs, "inv_mass_num": num, "inv_mass_den": den,
        "resets": s.resets, "last_reset": s.last_reset})
    # What `divergence` finds, without its tests when they cannot fire: a sum that is
    # finite has finite terms (a false alarm, an overflow, only costs the exact test; the
    # lower triangle of M is the upper one), and a finite M has a finite phi_f (each
    # non-finite phi_f[i, j] reaches M[j, j]).
    if (nrm <= t.reset_residual and x_obs.dot(x_obs) < _OBS_SAFE_SQ
            and math.isfinite(m00 + m01 + m02 + m03 + m11 + m12 + m13 + m22 + m23 + m33
                              + n0 + n1 + n2 + n3)):
        return new
    reason = divergence(p, new, nrm)
    if reason:
        fresh = initial_state(x_hat)
        return replace(fresh, resets=s.resets + 1, last_reset=reason)
    return new



def _regression_fast(p: EstimatorParams, s: EstimatorState, x_hat: np.ndarray, x_prev: list,
                     u_mean_pwm: list, eff_v: float, mass_kg: float, alpha: float, dt: float):
    """(Phi_{k-1}, Phi_f, k_{k-1}, k_f, x_f, y_r) of `update_fast`, as flat tuples (the 4x4
    ones row-major): the regressor of the period that just ended and the filters."""
    g, d_vz, d_q, d_p, d_r, i_y, i_x, i_z = p.consts
    xp = x_prev
    # Phi_{k-1} and k_{k-1} (`regressor`), the regressor over the period that just ended:
    # Phi = diag(c/m, 1/Iy, 1/Ix, 1/Iz) Km Mix diag(e), e = eff_v u; then the filter
    # Phi_f <- Phi_f + alpha (Phi_{k-1} - Phi_f).
    b0 = math.cos(xp[ITHETA]) * math.cos(xp[IPHI]) / mass_kg
    u0, u1, u2, u3 = u_mean_pwm
    e0, e1, e2, e3 = eff_v * u0, eff_v * u1, eff_v * u2, eff_v * u3
    k0, k1, k2, k3 = p.km_row0
    c10, c11, c12, c13, c20, c21, c22, c23, c30, c31, c32, c33 = p.km_rot
    q00, q01, q02, q03 = b0 * k0 * e0, b0 * k1 * e1, b0 * k2 * e2, b0 * k3 * e3
    q10, q11, q12, q13 = c10 * e0, c11 * e1, c12 * e2, c13 * e3
    q20, q21, q22, q23 = c20 * e0, c21 * e1, c22 * e2, c23 * e3
    q30, q31, q32, q33 = c30 * e0, c31 * e1, c32 * e2, c33 * e3
    f00, f01, f02, f03, f10, f11, f12, f13, f20, f21, f22, f23, f30, f31, f32, f33 = s.phi_f
    f00 += alpha * (q00 - f00)
    f01 += alpha * (q01 - f01)
    f02 += alpha * (q02 - f02)
    f03 += alpha * (q03 - f03)
    f10 += alpha * (q10 - f10)
    f11 += alpha * (q11 - f11)
    f12 += alpha * (q12 - f12)
    f13 += alpha * (q13 - f13)
    f20 += alpha * (q20 - f20)
    f21 += alpha * (q21 - f21)
    f22 += alpha * (q22 - f22)
    f23 += alpha * (q23 - f23)
    f30 += alpha * (q30 - f30)
    f31 += alpha * (q31 - f31)
    f32 += alpha * (q32 - f32)
    f33 += alpha * (q33 - f33)
    kn0 = -g - d_vz * xp[IVZ] / mass_kg
    kn1 = -d_q * xp[IQ] * i_y
    kn2 = -d_p * xp[IP] * i_x
    kn3 = -d_r * xp[IR] * i_z
    # x_r, its filter and that of k, and y = alpha (x_r - x_f)/dt - k_f = Phi_f l
    xh = x_hat.tolist()
    xr0, xr1, xr2, xr3 = xh[IVZ], xh[IQ], xh[IP], xh[IR]
    kf0, kf1, kf2, kf3 = s.k_f
    kf0 += alpha * (kn0 - kf0)
    kf1 += alpha * (kn1 - kf1)
    kf2 += alpha * (kn2 - kf2)
    kf3 += alpha * (kn3 - kf3)
    xf0, xf1, xf2, xf3 = s.x_f
    yr0 = alpha * (xr0 - xf0) / dt - kf0
    yr1 = alpha * (xr1 - xf1) / dt - kf1
    yr2 = alpha * (xr2 - xf2) / dt - kf2
    yr3 = alpha * (xr3 - xf3) / dt - kf3
    xf0 += alpha * (xr0 - xf0)
    xf1 += alpha * (xr1 - xf1)
    xf2 += alpha * (xr2 - xf2)
    xf3 += alpha * (xr3 - xf3)
    return ((q00, q01, q02, q03, q10, q11, q12, q13, q20, q21, q22, q23, q30, q31, q32, q33),
            (f00, f01, f02, f03, f10, f11, f12, f13, f20, f21, f22, f23, f30, f31, f32, f33),
            (kn0, kn1, kn2, kn3), (kf0, kf1, kf2, kf3), (xf0, xf1, xf2, xf3),
            (yr0, yr1, yr2, yr3))


def _moments_fast(p: EstimatorParams, s: EstimatorState, f: tuple, yr: tuple,
                  use_vertical: bool, beta: float):
    """(row weights, M's upper triangle (10), N) of `update_fast`: (26) on the weighted
    rows."""
    f00, f01, f02, f03, f10, f11, f12, f13, f20, f21, f22, f23, f30, f31, f32, f33 = f
    yr0, yr1, yr2, yr3 = yr
    # Row weights (the vertical row's 0 when it is left out): Phi_w, y_w. Then (26):
    # M <- M + beta (Phi_w^T Phi_w - M), N <- N + beta (Phi_w^T y_w - N).
    w0, w1, w2, w3 = p.row_w[bool(use_vertical)]
    a00, a01, a02, a03 = w0 * f00, w0 * f01, w0 * f02, w0 * f03
    a10, a11, a12, a13 = w1 * f10, w1 * f11, w1 * f12, w1 * f13
    a20, a21, a22, a23 = w2 * f20, w2 * f21, w2 * f22, w2 * f23
    a30, a31, a32, a33 = w3 * f30, w3 * f31, w3 * f32, w3 * f33
    yw0, yw1, yw2, yw3 = w0 * yr0, w1 * yr1, w2 * yr2, w3 * yr3
    m00, m01, m02, m03, _, m11, m12, m13, _, _, m22, m23, _, _, _, m33 = s.M
    m00 += beta * (a00 * a00 + a10 * a10 + a20 * a20 + a30 * a30 - m00)
    m01 += beta * (a00 * a01 + a10 * a11 + a20 * a21 + a30 * a31 - m01)
    m02 += beta * (a00 * a02 + a10 * a12 + a20 * a22 + a30 * a32 - m02)
    m03 += beta * (a00 * a03 + a10 * a13 + a20 * a23 + a30 * a33 - m03)
    m11 += beta * (a01 * a01 + a11 * a11 + a21 * a21 + a31 * a31 - m11)
    m12 += beta * (a01 * a02 + a11 * a12 + a21 * a22 + a31 * a32 - m12)
    m13 += beta * (a01 * a03 + a11 * a13 + a21 * a23 + a31 * a33 - m13)
    m22 += beta * (a02 * a02 + a12 * a12 + a22 * a22 + a32 * a32 - m22)
    m23 += beta * (a02 * a03 + a12 * a13 + a22 * a23 + a32 * a33 - m23)
    m33 += beta * (a03 * a03 + a13 * a13 + a23 * a23 + a33 * a33 - m33)
    n0, n1, n2, n3 = s.N
    n0 += beta * (a00 * yw0 + a10 * yw1 + a20 * yw2 + a30 * yw3 - n0)
    n1 += beta * (a01 * yw0 + a11 * yw1 + a21 * yw2 + a31 * yw3 - n1)
    n2 += beta * (a02 * yw0 + a12 * yw1 + a22 * yw2 + a32 * yw3 - n2)
    n3 += beta * (a03 * yw0 + a13 * yw1 + a23 * yw2 + a33 * yw3 - n3)
    return ((w0, w1, w2, w3), (m00, m01, m02, m03, m11, m12, m13, m22, m23, m33),
            (n0, n1, n2, n3))


def _observer_fast(p: EstimatorParams, s: EstimatorState, y: np.ndarray, y_complete: bool,
                   q: tuple, kn: tuple, w: tuple, l_prev: list, dt: float, dt_s: float | None):
    """(x_obs+, observer term) of `update_fast`: the observer (16)-(17) at l_prev =
    s.l_hat, and the adaptive law's observer term dt Gamma w_o Phi_x^T P e_x (4 floats;
    None when w_o = 0), Phi_x = the weighted Phi_{k-1} (row weights w) on the rows
    vz, q, p, r."""
    q00, q01, q02, q03, q10, q11, q12, q13, q20, q21, q22, q23, q30, q31, q32, q33 = q
    kn0, kn1, kn2, kn3 = kn
    # Observer (16)-(17), Euler step; e_x on the measured components only.
    x_obs0 = s.x_obs
    l0, l1, l2, l3 = l_prev
    if y_complete:
        innov = x_obs0 - y
    else:
        # np.where(np.isnan(y), 0.0, x_obs - np.nan_to_num(y)), element by element
        innov = np.array([0.0 if v != v else
                          xo - (v if -_FLOAT_MAX <= v <= _FLOAT_MAX else
                                math.copysign(_FLOAT_MAX, v))
                          for xo, v in zip(x_obs0.tolist(), y.tolist())])
    if dt <= 1.5 * p.dt_s:
        # x_obs + dt ((A x_obs + B l + k) - Ko e_x), B l + k on the rows vz, q, p, r only
        # (B = Phi_{k-1})
        bk0 = (q00 * l0 + q01 * l1 + q02 * l2 + q03 * l3) + kn0
        bk1 = (q10 * l0 + q11 * l1 + q12 * l2 + q13 * l3) + kn1
        bk2 = (q20 * l0 + q21 * l1 + q22 * l2 + q23 * l3) + kn2
        bk3 = (q30 * l0 + q31 * l1 + q32 * l2 + q33 * l3) + kn3
        if y_complete:
            # as the one product x_obs + dt [A, -Ko, S] [x_obs; e_x; B l + k], at the
            # nominal period [I + dt A, -dt Ko, dt S] [x_obs; e_x; B l + k]
            z = np.concatenate((x_obs0, innov, np.array((bk0, bk1, bk2, bk3))))
            x_obs = p.obs_step.dot(z) if dt_s is None else x_obs0 + dt * p.obs_rate.dot(z)
        else:
            # in the equation's order, so that an infinite measurement (the largest float
            # in e_x) overflows Ko e_x where it does there
            drift = p.A.dot(x_obs0).tolist()
            drift[IVZ] += bk0
            drift[IQ] += bk1
            drift[IP] += bk2
            drift[IR] += bk3
            x_obs = x_obs0 + dt * (np.array(drift) - p.Ko.dot(innov))
    else:
        # A sample gap longer than the Euler step the observer gains were checked for:
        # restart the observer on the measurement rather than integrate unstably.
        x_obs = np.where(np.isnan(y), x_obs0, y)
    t = p.tuning
    if not t.observer_weight > 0.0:
        return x_obs, None
    pe0, pe1, pe2, pe3 = p.P_obs_rows.dot(innov).tolist()
    hw = dt * t.gamma * t.observer_weight
    w0, w1, w2, w3 = w
    pe0, pe1, pe2, pe3 = w0 * pe0, w1 * pe1, w2 * pe2, w3 * pe3
    return x_obs, (hw * (q00 * pe0 + q10 * pe1 + q20 * pe2 + q30 * pe3),
                   hw * (q01 * pe0 + q11 * pe1 + q21 * pe2 + q31 * pe3),
                   hw * (q02 * pe0 + q12 * pe1 + q22 * pe2 + q32 * pe3),
                   hw * (q03 * pe0 + q13 * pe1 + q23 * pe2 + q33 * pe3))


def _adaptive_law_fast(p: EstimatorParams, m: tuple, nv: tuple, obs_term: tuple | None,
                       l_prev: list, dt: float, sliding: bool):
    """((l0, l1, l2, l3), ||M l - N||) of `update_fast`: the adaptive law (28)-(29) from
    l_prev = s.l_hat, with the observer term of `_observer_fast`, and the projection
    onto [eff_min, 1]."""
    t = p.tuning
    m00, m01, m02, m03, m11, m12, m13, m22, m23, m33 = m
    n0, n1, n2, n3 = nv
    l0, l1, l2, l3 = l_prev
    # Adaptive law (28)-(29), semi-implicit. Both terms of R(t) are M c (M l - N) with
    # c = Omega_f2 + Omega_f1 / ||M l - N||; c is frozen at the previous residual (with a
    # boundary layer, so that near zero the finite-time term turns linear instead of
    # chattering) and the step is backward Euler,
    #     (I + dt Gamma c M^2) l+ = l + dt Gamma c M N - dt Gamma (observer term),
    # stable for any size of M (forward Euler oscillates once dt Gamma c lambda_max(M)^2
    # exceeds 2) and with l = M^-1 N as its fixed point. M is symmetric, so M^2 = M^T M
    # and, with c >= 0, I + dt Gamma c M^2 is symmetric positive definite (`solve_spd`).
    r0 = m00 * l0 + m01 * l1 + m02 * l2 + m03 * l3 - n0
    r1 = m01 * l0 + m11 * l1 + m12 * l2 + m13 * l3 - n1
    r2 = m02 * l0 + m12 * l1 + m22 * l2 + m23 * l3 - n2
    r3 = m03 * l0 + m13 * l1 + m23 * l2 + m33 * l3 - n3
    nrm = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2 + r3 * r3)     # np.linalg.norm(res)
    bl = t.sliding_boundary
    c = t.omega_f2 + (t.omega_f1 / (bl if bl > nrm else nrm) if sliding else 0.0)  # max()
    h = dt * t.gamma
    hc = h * c
    # lhs I + hc M^2 (its upper triangle s_ij; (M^2)_ij = M[i] . M[j], rows of M) and
    # rhs l + hc M N, less the observer term below
    s00 = 1.0 + hc * (m00 * m00 + m01 * m01 + m02 * m02 + m03 * m03)
    s01 = hc * (m00 * m01 + m01 * m11 + m02 * m12 + m03 * m13)
    s02 = hc * (m00 * m02 + m01 * m12 + m02 * m22 + m03 * m23)
    s03 = hc * (m00 * m03 + m01 * m13 + m02 * m23 + m03 * m33)
    s11 = 1.0 + hc * (m01 * m01 + m11 * m11 + m12 * m12 + m13 * m13)
    s12 = hc * (m01 * m02 + m11 * m12 + m12 * m22 + m13 * m23)
    s13 = hc * (m01 * m03 + m11 * m13 + m12 * m23 + m13 * m33)
    s22 = 1.0 + hc * (m02 * m02 + m12 * m12 + m22 * m22 + m23 * m23)
    s23 = hc * (m02 * m03 + m12 * m13 + m22 * m23 + m23 * m33)
    s33 = 1.0 + hc * (m03 * m03 + m13 * m13 + m23 * m23 + m33 * m33)
    rh0 = l0 + hc * (m00 * n0 + m01 * n1 + m02 * n2 + m03 * n3)
    rh1 = l1 + hc * (m01 * n0 + m11 * n1 + m12 * n2 + m13 * n3)
    rh2 = l2 + hc * (m02 * n0 + m12 * n1 + m22 * n2 + m23 * n3)
    rh3 = l3 + hc * (m03 * n0 + m13 * n1 + m23 * n2 + m33 * n3)
    if obs_term is not None:                  # - dt Gamma w_o Phi_x^T P e_x
        o0, o1, o2, o3 = obs_term
        rh0 -= o0
        rh1 -= o1
        rh2 -= o2
        rh3 -= o3
    x = _solve_spd(s00, s01, s02, s03, s11, s12, s13, s22, s23, s33, rh0, rh1, rh2, rh3)
    if x is None:
        x = solve_spd((s00, s01, s02, s03, s01, s11, s12, s13,
                       s02, s12, s22, s23, s03, s13, s23, s33), (rh0, rh1, rh2, rh3))
    l0, l1, l2, l3 = x
    # np.clip(l, lo, 1) is min(max(l, lo), 1), NaN kept; lo <= 1
    lo = t.eff_min
    l0 = 1.0 if l0 > 1.0 else (lo if lo > l0 else l0)
    l1 = 1.0 if l1 > 1.0 else (lo if lo > l1 else l1)
    l2 = 1.0 if l2 > 1.0 else (lo if lo > l2 else l2)
    l3 = 1.0 if l3 > 1.0 else (lo if lo > l3 else l3)
    return (l0, l1, l2, l3), nrm


def divergence(p: EstimatorParams, s: EstimatorState, residual: float) -> str:
    """Reason to reset the estimator, or '' when it is sound."""
    if not (np.all(np.isfinite(s.M)) and np.all(np.isfinite(s.N))
            and np.all(np.isfinite(s.x_obs)) and np.all(np.isfinite(s.phi_f))):
        return "non-finite estimator state"
    if residual > p.tuning.reset_residual:
        return f"residual {residual:.3g} above {p.tuning.reset_residual:g}"
    if np.max(np.abs(s.x_obs - s.x_obs.mean())) > 1e6:
        return "observer diverged"
    return ""


def mass_estimate(s: EstimatorState, lo_kg: float, hi_kg: float) -> float:
    """Online mass estimate from the vertical channel, clamped to [lo_kg, hi_kg];
    NaN until the vertical row has carried enough thrust information."""
    if s.inv_mass_den <= 1e-9 or s.inv_mass_num <= 0.0:
        return float("nan")
    return float(min(max(s.inv_mass_den / s.inv_mass_num, lo_kg), hi_kg))     # np.clip


# --------------------------------------------------------------------------- plain form
# The same estimator written as the equations read, in numpy (4x4 matrices and
# 4-vectors as arrays, B as the full 12x4 matrix), for reading and for the tests that
# hold `update_fast` to it (tests/test_plain_vs_fast.py, to 1e-10 over seeded random
# chains and closed loops). `update_fast` is what the step runs.

EST_SHAPES = {"l_hat": (4,), "x_f": (4,), "k_f": (4,), "phi_f": (4, 4), "M": (4, 4),
              "N": (4,), "x_obs": (12,)}


def as_arrays(s: EstimatorState) -> dict:
    """Every field of an EstimatorState, the numerical ones as float arrays of the shapes
    the equations give them (EST_SHAPES), whichever container the state keeps them in
    (the fast form's tuples, the plain form's arrays)."""
    out = {}
    for name in EstimatorState.__dataclass_fields__:
        v = getattr(s, name)
        if name in EST_SHAPES:
            v = np.asarray(v, dtype=float).reshape(EST_SHAPES[name])
        out[name] = v
    return out


def initial_state_plain(x0: np.ndarray) -> EstimatorState:
    """`initial_state` with the matrices as arrays: healthy estimate l = 1, filters and
    (26)'s M(0) = 0, N(0) = 0, the observer (16) and x_f at rest on x0."""
    x0 = np.asarray(x0, dtype=float)
    return EstimatorState(
        l_hat=np.ones(N_MOTORS), x_f=x0[_ROWS].copy(), k_f=np.zeros(N_MOTORS),
        phi_f=np.zeros((N_MOTORS, N_MOTORS)), M=np.zeros((N_MOTORS, N_MOTORS)),
        N=np.zeros(N_MOTORS), x_obs=x0.copy(), inv_mass_num=0.0, inv_mass_den=0.0,
        resets=0, last_reset="")


def _rates(p: EstimatorParams, dt_s: float | None) -> tuple[float, float, float, float]:
    """(dt, alpha, beta, beta_mass) at the interval dt_s (None: the nominal period):
    alpha = 1 - e^{-dt/kappa}, beta = 1 - e^{-k_FF dt}, beta_mass likewise."""
    if dt_s is None:
        return p.dt_s, p.alpha, p.beta, p.beta_mass
    t = p.tuning
    return (dt_s, 1.0 - math.exp(-dt_s / t.kappa_s), 1.0 - math.exp(-t.k_ff_1_s * dt_s),
            1.0 - math.exp(-t.mass_k_ff_1_s * dt_s))


def _observer_plain(p: EstimatorParams, s: EstimatorState, y: np.ndarray, phi: np.ndarray,
                    known: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """(x_obs+, e_x): the scheduled observer (16)-(17), Euler-discretised,
        x_obs+ = x_obs + dt (A x_obs + B l + k - Ko e_x),   e_x = C x_obs - y
    with B = Phi_{k-1} and k on the rows vz, q, p, r (zero elsewhere) and e_x zero
    where y is not measured (an infinite y is taken as the largest float). A gap longer
    than 1.5 periods (beyond the Euler step the gains were checked for) restarts the
    observer on the measurement."""
    innov = np.where(np.isnan(y), 0.0, s.x_obs - np.nan_to_num(y))
    if dt > 1.5 * p.dt_s:
        return np.where(np.isnan(y), s.x_obs, y), innov
    B = np.zeros((len(s.x_obs), N_MOTORS))
    B[_ROWS, :] = phi
    k_full = np.zeros(len(s.x_obs))
    k_full[_ROWS] = known
    return s.x_obs + dt * (p.A @ s.x_obs + B @ s.l_hat + k_full - p.Ko @ innov), innov


def update_plain(p: EstimatorParams, s: EstimatorState, x_hat: np.ndarray, y: np.ndarray,
                 u_mean_pwm: np.ndarray, x_prev: np.ndarray, eff_v: float, mass_kg: float,
                 use_vertical: bool, sliding: bool = True, dt_s: float | None = None
                 ) -> EstimatorState:
    """`update` as the equations read (the module docstring's), in numpy. `s` may be
    either form's state; the result keeps its matrices as arrays."""
    s = EstimatorState(**as_arrays(s))
    t = p.tuning
    x_hat, y = np.asarray(x_hat, dtype=float), np.asarray(y, dtype=float)
    dt, alpha, beta, beta_mass = _rates(p, dt_s)
    # Regressor of the period that just ended, Phi_{k-1} = diag(c/m, 1/Iy, 1/Ix, 1/Iz)
    # Km Mix diag(eff_v u) (defect 2), and its first-order filters (defect 3):
    # y_r = alpha (x_r - x_f)/dt - k_f = Phi_f l for constant l.
    phi, known = regressor(p, np.asarray(x_prev, dtype=float),
                           np.asarray(u_mean_pwm, dtype=float), eff_v, mass_kg)
    phi_f = s.phi_f + alpha * (phi - s.phi_f)
    k_f = s.k_f + alpha * (known - s.k_f)
    x_r = x_hat[_ROWS]
    y_r = alpha * (x_r - s.x_f) / dt - k_f
    x_f = s.x_f + alpha * (x_r - s.x_f)
    # (26) on the weighted rows (the vertical row's weight 0 when it is left out):
    # M <- M + beta (Phi_w^T Phi_w - M), N <- N + beta (Phi_w^T y_w - N), so N = M l.
    w = p.row_norm if use_vertical else p.row_norm * np.array([0.0, 1.0, 1.0, 1.0])
    phi_w = w[:, None] * phi_f
    M = s.M + beta * (phi_w.T @ phi_w - s.M)
    N = s.N + beta * (phi_w.T @ (w * y_r) - s.N)
    # Observer (16)-(17).
    x_obs, innov = _observer_plain(p, s, y, phi, known, dt)
    # Adaptive law (28) with R(t) of (29), backward Euler with c frozen at the previous
    # residual (and a boundary layer on ||M l - N||):
    #   R = M Omega_f1 (M l - N)/||M l - N|| + M Omega_f2 (M l - N) = c M (M l - N),
    #   (I + dt Gamma c M^2) l+ = l + dt Gamma c M N - dt Gamma w_o Phi_x^T P e_x.
    res = M @ s.l_hat - N
    nrm = float(np.linalg.norm(res))
    c = t.omega_f2 + (t.omega_f1 / max(nrm, t.sliding_boundary) if sliding else 0.0)
    observer_term = np.zeros(N_MOTORS)
    if t.observer_weight > 0.0:
        phi_x = np.zeros((len(s.x_obs), N_MOTORS))
        phi_x[_ROWS, :] = w[:, None] * phi
        observer_term = t.observer_weight * (phi_x.T @ (p.P_obs @ innov))
    h = dt * t.gamma
    lhs = np.eye(N_MOTORS) + (h * c) * (M @ M)
    rhs = s.l_hat + (h * c) * (M @ N) - h * observer_term
    l_hat = np.clip(np.linalg.solve(lhs, rhs), t.eff_min, 1.0)     # projection
    # Mass: the vertical row y_vz = (1/m) h, h the filtered specific thrust times m.
    hm = phi_f[0] @ l_hat * mass_kg
    num = s.inv_mass_num + beta_mass * (hm * y_r[0] - s.inv_mass_num)
    den = s.inv_mass_den + beta_mass * (hm * hm - s.inv_mass_den)
    new = EstimatorState(l_hat=l_hat, x_f=x_f, k_f=k_f, phi_f=phi_f, M=M, N=N, x_obs=x_obs,
                         inv_mass_num=num, inv_mass_den=den, resets=s.resets,
                         last_reset=s.last_reset)
    reason = divergence(p, new, nrm)
    if reason:
        return replace(initial_state_plain(x_hat), resets=s.resets + 1, last_reset=reason)
    return new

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
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from .config import Airframe, EstimatorTuning, N_MOTORS
from .model import DYNAMIC_ROWS, IP, IPHI, IQ, IR, ITHETA, IVZ, frozen_new, mixer, solve_list

_ROWS = np.array(DYNAMIC_ROWS)
_EYE4 = np.eye(N_MOTORS)
_EYE4.flags.writeable = False
# ||x_obs||^2 below this keeps every |x_obs| under 2.5e5, so max |x_obs - mean(x_obs)|
# (at most twice that) under the divergence threshold of 1e6: the exact test is skipped.
_OBS_SAFE_SQ = 2.5e5 ** 2
_add_reduce = np.add.reduce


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
    row_norm_rot: np.ndarray    # (4,) row_norm * [0, 1, 1, 1] (vertical row left out)
    row_w: tuple                # (row_norm_rot, row_norm) as (4,1) columns: row_w[use_vertical]
    row_w_list: tuple           # the same as lists of floats
    consts: tuple               # (g, K3, K5, K4, K6, 1/Iy, 1/Ix, 1/Iz) as Python floats
    b_col: np.ndarray           # (4,1) [0 (c/m goes here), 1/Iy, 1/Ix, 1/Iz], read only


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
    return EstimatorParams(
        tuning=tuning, dt_s=dt_s, gravity_m_s2=af.gravity_m_s2, km_mix=km_mix,
        inv_inertia=inv_inertia, drag=drag,
        row_norm=row_norm,
        alpha=1.0 - math.exp(-dt_s / tuning.kappa_s),
        beta=1.0 - math.exp(-tuning.k_ff_1_s * dt_s),
        beta_mass=1.0 - math.exp(-tuning.mass_k_ff_1_s * dt_s),
        A=A, Ko=Ko_full, P_obs=P_obs,
        row_norm_rot=row_norm_rot,
        row_w=(row_norm_rot[:, None].copy(), row_norm[:, None].copy()),
        row_w_list=(row_norm_rot.tolist(), row_norm.tolist()),
        consts=(float(af.gravity_m_s2), *drag.tolist(), *inv_inertia.tolist()),
        b_col=_read_only(np.concatenate(([0.0], inv_inertia))[:, None]))


def _read_only(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


@dataclass(frozen=True)
class EstimatorState:
    l_hat: np.ndarray       # (4,) estimate, fault effectiveness
    x_f: np.ndarray         # (4,) filtered x_r
    k_f: np.ndarray         # (4,) filtered known part
    phi_f: np.ndarray       # (4,4) filtered regressor (unnormalised)
    M: np.ndarray           # (4,4)
    N: np.ndarray           # (4,)
    x_obs: np.ndarray       # (12,) observer state
    inv_mass_num: float     # mass estimate: filtered sum y*h and h*h on the vertical row
    inv_mass_den: float
    resets: int
    last_reset: str


def initial_state(x0: np.ndarray) -> EstimatorState:
    """Healthy estimate, filters at rest on the first state estimate."""
    x0 = np.asarray(x0, dtype=float)
    return EstimatorState(
        l_hat=np.ones(N_MOTORS), x_f=x0[_ROWS].copy(), k_f=np.zeros(4),
        phi_f=np.zeros((4, N_MOTORS)), M=np.zeros((4, 4)), N=np.zeros(4),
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
                       np.asarray(u_mean_pwm, dtype=float), np.asarray(x_prev, dtype=float),
                       eff_v, mass_kg, use_vertical, sliding, dt_s,
                       bool(np.isfinite(y).all()))


def update_fast(p: EstimatorParams, s: EstimatorState, x_hat: np.ndarray, y: np.ndarray,
                u_mean_pwm: np.ndarray, x_prev: np.ndarray, eff_v: float, mass_kg: float,
                use_vertical: bool, sliding: bool, dt_s: float | None,
                y_complete: bool) -> EstimatorState:
    """`update` for float64 arrays, told whether y is finite everywhere (`y_complete`).

    The same operations in the same order as the equations above, so the same numbers
    bit for bit: the products of matrices (where the rounding depends on the BLAS) are
    the same numpy products; the 4-vector recursions, which round element by element,
    run on Python floats; the observer's B l, zero outside the rows vz, q, p, r, is
    formed on those four rows only."""
    t = p.tuning
    if dt_s is None:
        dt, alpha, beta, beta_mass = p.dt_s, p.alpha, p.beta, p.beta_mass
    else:
        dt = dt_s
        alpha = 1.0 - math.exp(-dt / t.kappa_s)
        beta = 1.0 - math.exp(-t.k_ff_1_s * dt)
        beta_mass = 1.0 - math.exp(-t.mass_k_ff_1_s * dt)
    g, d_vz, d_q, d_p, d_r, i_y, i_x, i_z = p.consts
    xp = x_prev.tolist()
    # Phi_{k-1} and k_{k-1} (`regressor`): the regressor over the period that just ended.
    c = math.cos(xp[ITHETA]) * math.cos(xp[IPHI])
    b = p.b_col.copy()                            # [c/m, 1/Iy, 1/Ix, 1/Iz] as a column
    b[0, 0] = c / mass_kg
    phi_prev = b * p.km_mix * (eff_v * u_mean_pwm)
    known = (-g - d_vz * xp[IVZ] / mass_kg, -d_q * xp[IQ] * i_y, -d_p * xp[IP] * i_x,
             -d_r * xp[IR] * i_z)
    phi_f = s.phi_f + alpha * (phi_prev - s.phi_f)
    xh = x_hat.tolist()
    x_r = (xh[IVZ], xh[IQ], xh[IP], xh[IR])
    k_f = [kf + alpha * (kn - kf) for kf, kn in zip(s.k_f.tolist(), known)]
    x_f0 = s.x_f.tolist()
    y_r = [alpha * (xr - xf) / dt - kf for xr, xf, kf in zip(x_r, x_f0, k_f)]
    x_f = [xf + alpha * (xr - xf) for xr, xf in zip(x_r, x_f0)]

    vertical = bool(use_vertical)
    w = p.row_norm if vertical else p.row_norm_rot
    phi_w = p.row_w[vertical] * phi_f
    y_w = np.array([wi * yi for wi, yi in zip(p.row_w_list[vertical], y_r)])
    M = s.M + beta * (phi_w.T @ phi_w - s.M)
    N_list = [n + beta * (v - n) for n, v in zip(s.N.tolist(), (phi_w.T @ y_w).tolist())]
    N = np.array(N_list)

    # Observer (16)-(17), Euler step; e_x on the measured components only.
    if y_complete:
        innov = s.x_obs - y
    else:
        innov = np.where(np.isnan(y), 0.0, s.x_obs - np.nan_to_num(y))
    if dt <= 1.5 * p.dt_s:
        # (A x_obs + B l) + [k on the rows vz, q, p, r]: B l and k are +0 elsewhere.
        ax = (p.A @ s.x_obs).tolist()
        drift = [v + 0.0 for v in ax]
        bl = (phi_prev @ s.l_hat).tolist()
        for r, i in enumerate(DYNAMIC_ROWS):
            drift[i] = (ax[i] + bl[r]) + known[r]
        x_obs = np.array([x + dt * (dr - k) for x, dr, k in
                          zip(s.x_obs.tolist(), drift, (p.Ko @ innov).tolist())])
    else:
        # A sample gap longer than the Euler step the observer gains were checked for:
        # restart the observer on the measurement rather than integrate unstably.
        x_obs = np.where(np.isnan(y), s.x_obs, y)

    # Adaptive law (28)-(29), semi-implicit. Both terms of R(t) are M c (M l - N) with
    # c = Omega_f2 + Omega_f1 / ||M l - N||; c is frozen at the previous residual (with a
    # boundary layer, so that near zero the finite-time term turns linear instead of
    # chattering) and the step is backward Euler,
    #     (I + dt Gamma c M^2) l+ = l + dt Gamma c M N - dt Gamma (observer term),
    # stable for any size of M (forward Euler oscillates once dt Gamma c lambda_max(M)^2
    # exceeds 2) and with l = M^-1 N as its fixed point.
    res = M @ s.l_hat - N
    nrm = math.sqrt(res.dot(res))                 # np.linalg.norm(res)
    c = t.omega_f2 + (t.omega_f1 / max(nrm, t.sliding_boundary) if sliding else 0.0)
    h = dt * t.gamma
    lhs = _EYE4 + (h * c) * (M @ M)
    if t.observer_weight > 0.0:
        B = np.zeros((12, N_MOTORS))
        B[_ROWS, :] = w[:, None] * phi_prev
        explicit = t.observer_weight * (B.T @ (p.P_obs @ innov))
        rhs = s.l_hat + (h * c) * (M @ N) - h * explicit
    else:
        # the observer term is zero: subtracting h * 0 changes no bit
        hc = h * c
        rhs = np.array([li + hc * v for li, v in zip(s.l_hat.tolist(), (M @ N).tolist())])
    lo = t.eff_min           # np.clip(l, lo, 1) is min(max(l, lo), 1), NaN kept; lo <= 1
    l_hat = np.array([1.0 if v > 1.0 else (lo if lo > v else v) for v in solve_list(lhs, rhs)])

    # Mass: the vertical row y_vz = (1/m) h with h the filtered specific thrust times m.
    h = float(phi_f[0] @ l_hat) * mass_kg
    y_vz = y_r[0]
    num = s.inv_mass_num + beta_mass * (h * y_vz - s.inv_mass_num)
    den = s.inv_mass_den + beta_mass * (h * h - s.inv_mass_den)

    new = frozen_new(EstimatorState, {
        "l_hat": l_hat, "x_f": np.array(x_f), "k_f": np.array(k_f), "phi_f": phi_f, "M": M,
        "N": N, "x_obs": x_obs, "inv_mass_num": num, "inv_mass_den": den,
        "resets": s.resets, "last_reset": s.last_reset})
    # What `divergence` finds, without its tests when they cannot fire: a sum that is
    # finite has finite terms (a false alarm, an overflow, only costs the exact test), and
    # a finite M has a finite phi_f (each non-finite phi_f[i, j] reaches M[j, j]).
    if (nrm <= t.reset_residual and x_obs.dot(x_obs) < _OBS_SAFE_SQ
            and math.isfinite(_add_reduce(M, None) + sum(N_list))):
        return new
    reason = divergence(p, new, nrm)
    if reason:
        fresh = initial_state(x_hat)
        return replace(fresh, resets=s.resets + 1, last_reset=reason)
    return new


def known_prev_full(known: np.ndarray) -> np.ndarray:
    out = np.zeros(12)
    out[_ROWS] = known
    return out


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

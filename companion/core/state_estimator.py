"""Kalman filter of the 12-state design model over the noisy measurements (filterpy).

State x (12, paper frame, model.py order); input: the modelled rotor command over the
last period (PWM, motor-lag model), with the effectiveness and mass the controller
currently believes; measurement y (12,), NaN where a state is not measured.
Discrete model, exact for the linear design model with a zero-order hold:
    x_{k+1} = F x_k + Gd (B(m, eff) u_k + G g),  F = expm(A dt),  Gd = int_0^dt expm(A s) ds
Process noise: white accelerations (accel_noise on vx, vy, vz; ang_accel_noise on p, q,
r), mapped through Gd. The paper used a Luenberger observer and a 30/(s+30) low-pass;
a Kalman filter with the same model is the standard form of that observer.
`step_plain` is the textbook form through filterpy; `step_steady` and `step_bu`, what
the control step runs, are held to it by tests/test_plain_vs_fast.py.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import ConfigError, StateEstimatorTuning, N_STATES
from .model import DYNAMIC_ROWS, IP, IQ, IR, IVX, IVY, IVZ, gravity_vector


@dataclass(frozen=True)
class KFParams:
    F: np.ndarray      # (12,12) at the nominal period
    Gd: np.ndarray     # (12,12)
    Q: np.ndarray      # (12,12)
    R_diag: np.ndarray # (12,)
    g_d: np.ndarray    # (12,) Gd G g
    A: np.ndarray      # (12,12) design model
    q_cont: np.ndarray # (12,) continuous white-acceleration intensities
    G_g: np.ndarray    # (12,) G g
    dt_s: float        # nominal period
    K_ss: np.ndarray   # (12,12) steady-state gain, every state measured, nominal period
    P_ss: np.ndarray   # (12,12) steady-state posterior covariance
    gate_sd: np.ndarray        # (12,) std of the predicted measurement in steady state,
                               # sqrt(diag(F P_ss F^T + Q) + R), read only (`innovation_sd`)
    gate_limit: np.ndarray     # (12,) the gate's bound in steady state (`gate`), read only
    gate_inv_limit: np.ndarray # (12,) 1 / gate_limit: sum |innovation_i| / limit_i <= 1
                               # puts every field inside the gate (one product to check)
    pred_W: np.ndarray         # (12, 16) [F, Gd[:, DYNAMIC_ROWS]]: x- = pred_W [x; bu] + g_d


def matrices(p: KFParams, dt_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(F, Gd, Q, g_d) for a sample interval dt_s (`discretise`)."""
    if abs(dt_s - p.dt_s) < 1e-12:
        return p.F, p.Gd, p.Q, p.g_d
    F, Gd = discretise(p.A, dt_s)
    Q = Gd @ np.diag(p.q_cont / dt_s) @ Gd.T
    return F, Gd, Q, Gd @ p.G_g


def discretise(A: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(F, Gd) = (expm(A dt), int_0^dt expm(A s) ds) of the design model. Its A is
    nilpotent (A^4 = 0: the longest chain is x <- vx <- theta <- q), so the series are
    exact: F = I + A dt + A^2 dt^2/2 + A^3 dt^3/6, Gd = I dt + A dt^2/2 + A^2 dt^3/6 +
    A^3 dt^4/24 (Van Loan's expm([[A, I], [0, 0]] dt) = [[F, Gd], [0, I]] gives the same
    to rounding; tests/test_state_estimator.py checks both facts)."""
    A2 = A @ A
    A3 = A2 @ A
    if np.any(A3 @ A):
        raise ValueError("the design model's A is not nilpotent of order 4")
    eye = np.eye(len(A))
    F = eye + A * dt_s + A2 * (dt_s ** 2 / 2) + A3 * (dt_s ** 3 / 6)
    Gd = eye * dt_s + A * (dt_s ** 2 / 2) + A2 * (dt_s ** 3 / 6) + A3 * (dt_s ** 4 / 24)
    return F, Gd


def dare_filter(F: np.ndarray, Q: np.ndarray, R: np.ndarray, tol: float = 1e-13,
                max_iter: int = 60) -> np.ndarray:
    """The prior covariance P of the steady-state Kalman filter with every state
    measured (H = I): the stabilising solution of the discrete Riccati equation
        P = F P F^T - F P (P + R)^-1 P F^T + Q
    (scipy.linalg.solve_discrete_are(F.T, I, Q, R)), by the structured doubling
    algorithm (Chu, Fan & Lin 2005), which converges quadratically: with A0 = F^T,
    G0 = R^-1, H0 = Q and W = I + G_k H_k,
        A+ = A W^-1 A,  G+ = G + A W^-1 G A^T,  H+ = H + A^T H W^-1 A,  H_k -> P.
    numpy only (a start-up without scipy.linalg's import, about 0.2 s)."""
    n = len(F)
    eye = np.eye(n)
    a, g, h = np.array(F.T, dtype=float), np.linalg.inv(R), np.array(Q, dtype=float)
    with np.errstate(over="ignore", invalid="ignore"):
        for _ in range(max_iter):
            w = eye + g @ h
            try:
                wa = np.linalg.solve(w, a)
                wg = np.linalg.solve(w, g)
            except np.linalg.LinAlgError:        # I + G H numerically singular
                break
            h_new = h + a.T @ h @ wa
            g = g + a @ wg @ a.T
            a = a @ wa
            if not np.all(np.isfinite(h_new)):
                break
            done = np.max(np.abs(h_new - h)) <= tol * max(np.max(np.abs(h_new)), 1e-300)
            h = h_new
            if done:
                return (h + h.T) / 2.0
    raise ValueError("the Kalman filter's Riccati equation did not converge")


def _covariance(P: np.ndarray) -> bool:
    """Finite and positive semidefinite to rounding (eigenvalues >= -1e-9 of the largest)."""
    if not np.all(np.isfinite(P)):
        return False
    ev = np.linalg.eigvalsh((P + P.T) / 2.0)
    return bool(ev[-1] > 0.0 and ev[0] >= -1e-9 * ev[-1])


def _steady_state(F: np.ndarray, Q: np.ndarray, R: np.ndarray, tuning: StateEstimatorTuning,
                  dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(prior covariance, gain K = P (P + R)^-1) of the steady-state filter (`dare_filter`).
    Corners of the tuning ranges (tiny measurement noise with huge process noise, long
    periods) can defeat the doubling (I + G H numerically singular); scipy's Schur method,
    imported only then, is tried next. A ConfigError naming the tuning when neither gives
    a covariance (`_covariance`) with an invertible P + R and a stable filter (the
    spectral radius of (I - K) F below 1, as the stabilising solution's is)."""
    n = len(F)
    why = ""
    for solve in ("doubling", "scipy"):
        try:
            with np.errstate(all="ignore"):
                if solve == "doubling":
                    P = dare_filter(F, Q, R)
                else:
                    import scipy.linalg
                    P = scipy.linalg.solve_discrete_are(F.T, np.eye(n), Q, R)
                if not _covariance(P):
                    raise ValueError("no positive semidefinite solution")
                K = P @ np.linalg.inv(P + R)
                if not np.all(np.isfinite(K)):
                    raise ValueError("gain not finite")
                # the stabilising solution's filter is stable: x+ = (I - K) F x + ...
                if np.abs(np.linalg.eigvals((np.eye(n) - K) @ F)).max() >= 1.0:
                    raise ValueError("the steady filter would be unstable")
            return P, K
        except (ValueError, np.linalg.LinAlgError) as exc:
            why = str(exc)
    raise ConfigError(
        f"state_estimator tuning (accel_noise_m_s2 {tuning.accel_noise_m_s2:g}, "
        f"ang_accel_noise_rad_s2 {tuning.ang_accel_noise_rad_s2:g}, meas_noise_std "
        f"{min(tuning.meas_noise_std):g}..{max(tuning.meas_noise_std):g}) at a {dt_s:g} s "
        f"period: the Kalman filter has no steady state ({why})")


def make_params(A: np.ndarray, gravity_m_s2: float, tuning: StateEstimatorTuning,
                dt_s: float) -> KFParams:
    n = N_STATES
    F, Gd = discretise(A, dt_s)
    q = np.zeros(n)
    q[[IVX, IVY, IVZ]] = tuning.accel_noise_m_s2 ** 2
    q[[IP, IQ, IR]] = tuning.ang_accel_noise_rad_s2 ** 2
    Q = Gd @ np.diag(q / dt_s) @ Gd.T
    R_diag = np.asarray(tuning.meas_noise_std, dtype=float) ** 2
    G_g = gravity_vector()[:, 0] * gravity_m_s2
    # Steady state of the filter when every state is measured at the nominal period:
    # the discrete Riccati equation gives the prior covariance, K = P (P + R)^-1.
    R = np.diag(R_diag)
    P_prior, K_ss = _steady_state(F, Q, R, tuning, dt_s)
    P_ss = (np.eye(n) - K_ss) @ P_prior
    gate_sd = innovation_sd(F, P_ss, Q, R_diag)
    gate_limit = gate_bound(gate_sd, tuning)
    pred_W = np.hstack([F, Gd[:, list(DYNAMIC_ROWS)]])
    gate_inv_limit = 1.0 / gate_limit
    for m in (gate_sd, gate_limit, gate_inv_limit, pred_W):
        m.flags.writeable = False
    return KFParams(F=F, Gd=Gd, Q=Q, R_diag=R_diag, g_d=Gd @ G_g, A=A, q_cont=q, G_g=G_g,
                    dt_s=dt_s, K_ss=K_ss, P_ss=P_ss,
                    gate_sd=gate_sd, gate_limit=gate_limit, gate_inv_limit=gate_inv_limit,
                    pred_W=pred_W)


# --------------------------------------------------------------------------- innovation gate


def innovation_sd(F: np.ndarray, P: np.ndarray, Q: np.ndarray, R_diag: np.ndarray) -> np.ndarray:
    """Standard deviation of each field of the next measurement as the filter predicts
    it (H = I): sqrt(diag(F P F^T + Q) + R), P the posterior covariance now."""
    return np.sqrt(np.einsum("ij,jk,ik->i", F, P, F) + np.diag(Q) + R_diag)


def predict(F: np.ndarray, Gd: np.ndarray, g_d: np.ndarray, x: np.ndarray, bu_dyn) -> np.ndarray:
    """The filter's prediction x- = F x + Gd[:, DYNAMIC_ROWS] bu_dyn + Gd G g."""
    return F.dot(x) + Gd[:, list(DYNAMIC_ROWS)].dot(np.array(bu_dyn)) + g_d


def gate_bound(sd: np.ndarray, tuning: StateEstimatorTuning) -> np.ndarray:
    """The gate's bound per field: the larger of gate_sigma * sd and gate_floor."""
    return np.maximum(tuning.gate_sigma * sd, np.asarray(tuning.gate_floor, dtype=float))


def gate(innovation: np.ndarray, sd: np.ndarray, tuning: StateEstimatorTuning,
         run: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The innovation gate on one measurement: (refuse, restart, run), bool and int (12,).

    A field is out when |innovation| exceeds both gate_sigma * sd and gate_floor (NaN,
    an unmeasured field, is never out). An out field is refused unless it has been out
    gate_reinit_samples - 1 times in a row before: then it restarts its state from the
    measurement (`restart`), as after a restart, and its count starts again. `run` counts
    the refusals in a row per field (None: none); a field inside the gate sets it to 0,
    an unmeasured one leaves it; the run returned is None when every count is 0."""
    limit = gate_bound(sd, tuning)
    out = np.abs(innovation) > limit           # NaN compares False, without a warning
    inside = np.abs(innovation) <= limit
    run = np.zeros(len(innovation), dtype=int) if run is None else run
    restart = out & (run + 1 >= tuning.gate_reinit_samples)
    refuse = out & ~restart
    new_run = np.where(refuse, run + 1, np.where(inside | restart, 0, run))
    return refuse, restart, (new_run if new_run.any() else None)


def initial_covariance(p: KFParams) -> np.ndarray:
    return np.diag(p.R_diag * 100.0)


def predict_steady(p: KFParams, x: np.ndarray, bu_dyn) -> np.ndarray:
    """The prediction at the nominal period, x- = F x + Gd B u + Gd G g, given bu_dyn (4)
    = B u on the rows vz, q, p, r (DYNAMIC_ROWS; B is zero elsewhere), as one product
    with pred_W = [F, Gd[:, DYNAMIC_ROWS]] (bu_dyn made an array first: np.concatenate
    converts a tuple at twice the cost)."""
    return p.pred_W.dot(np.concatenate((x, np.array(bu_dyn)))) + p.g_d


def step_steady_screened(p: KFParams, x: np.ndarray, bu_dyn, y: np.ndarray):
    """`step_steady` when every innovation is well inside the innovation gate: x+ (12,),
    or None when sum_i |y_i - x-_i| / gate_limit_i > 1 (then `gate` decides field by
    field). A sum of at most 1 puts every field inside its own bound."""
    x_minus = predict_steady(p, x, bu_dyn)
    innov = y - x_minus
    if np.abs(innov).dot(p.gate_inv_limit) > 1.0:
        return None
    return x_minus + p.K_ss.dot(innov)


def step_steady(p: KFParams, x: np.ndarray, bu_dyn, y: np.ndarray) -> np.ndarray:
    """The steady-state step of `step` (nominal period, every state measured):
    filterpy's predict_steadystate and update_steadystate with H = I,
        x- = F x + Gd B u + Gd G g,   x+ = x- + K_ss (y - x-)."""
    x_minus = predict_steady(p, x, bu_dyn)
    return x_minus + p.K_ss.dot(y - x_minus)


def step(p: KFParams, x: np.ndarray, P: np.ndarray, B: np.ndarray, u_pwm: np.ndarray,
         y: np.ndarray, dt_s: float | None = None, mats: tuple | None = None
         ) -> tuple[np.ndarray, np.ndarray]:
    """Predict over the last period (dt_s, default nominal) with input u_pwm through the
    design model's B (12x4, zero outside DYNAMIC_ROWS: model.input_matrix), then update
    with y: `step_bu` with B u on those rows."""
    return step_bu(p, x, P, B[list(DYNAMIC_ROWS)] @ np.asarray(u_pwm, dtype=float), y,
                   dt_s, mats)


_KF: tuple = ()


def preload() -> tuple:
    """filterpy's predict and update, imported on the first step that needs the full
    recursion (filterpy imports scipy.stats: half a second of every start-up, which a
    replay of a regular log never needs). The live companion calls this at start so
    that no control step waits for the import."""
    global _KF
    if not _KF:
        from filterpy.kalman import predict, update
        _KF = (predict, update)
    return _KF


def step_bu(p: KFParams, x: np.ndarray, P: np.ndarray, bu_dyn, y: np.ndarray,
            dt_s: float | None = None, mats: tuple | None = None
            ) -> tuple[np.ndarray, np.ndarray]:
    """Predict over the last period (dt_s, default nominal) with the input's
    acceleration bu_dyn (4) = B u on the rows vz, q, p, r (the rows of the design
    model's B that are not zero: Gd B u = Gd[:, DYNAMIC_ROWS] bu_dyn), then update
    with y. With every state measured at the nominal period the filter runs on its
    steady-state gain (the covariance has converged there; filterpy's steady-state form,
    `step_steady`), otherwise on the full covariance recursion. `mats`: what
    matrices(p, dt_s) returns, when the caller keeps it (log replay meets the same
    irregular intervals again and again)."""
    if dt_s is None and not np.isnan(y).any():
        return step_steady(p, x, bu_dyn, y), p.P_ss
    F, Gd, Q, g_d = mats if mats is not None else matrices(p, p.dt_s if dt_s is None else dt_s)
    kf_predict, kf_update = _KF or preload()
    x, P = kf_predict(x, P, F=F, Q=Q, u=np.asarray(bu_dyn, dtype=float),
                      B=Gd[:, list(DYNAMIC_ROWS)])
    x = x + g_d
    ok = ~np.isnan(y)
    if not ok.any():
        return x, P
    H = np.eye(N_STATES)[ok]
    x, P = kf_update(x, P, y[ok], np.diag(p.R_diag[ok]), H)
    return x, P


def step_plain(p: KFParams, x: np.ndarray, P: np.ndarray, B: np.ndarray, u_pwm: np.ndarray,
               y: np.ndarray, dt_s: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """`step` in its textbook form, through filterpy with the full 12x4 B, for reading
    and for the tests that hold `step_steady` and `step_bu` to it:
        predict  x- = F x + Gd B u + Gd G g,   P- = F P F^T + Q
        update   K = P- H^T (H P- H^T + R)^-1, x+ = x- + K (y - H x-), H the measured rows
    with, at the nominal period and every state measured, the steady-state gain K_ss
    (filterpy's predict_steadystate / update_steadystate) and P = P_ss."""
    from filterpy.kalman import predict, predict_steadystate, update, update_steadystate
    u = np.asarray(u_pwm, dtype=float)
    if dt_s is None and not np.isnan(y).any():
        x = predict_steadystate(x, F=p.F, u=u, B=p.Gd @ B) + p.g_d
        return update_steadystate(x, y, p.K_ss, np.eye(N_STATES)), p.P_ss
    F, Gd, Q, g_d = matrices(p, p.dt_s if dt_s is None else dt_s)
    x, P = predict(x, P, F=F, Q=Q, u=u, B=Gd @ B)
    x = x + g_d
    ok = ~np.isnan(y)
    if not ok.any():
        return x, P
    return update(x, P, y[ok], np.diag(p.R_diag[ok]), np.eye(N_STATES)[ok])

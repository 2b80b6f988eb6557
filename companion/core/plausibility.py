"""What the control step believes of a measurement and an announcement. Pure.

- `screen`: plausibility bounds per field (MEAS_LIMIT): a value beyond them, or not
  finite, is not measured in this sample.
- `kalman`: step 2 of the control step, the Kalman filter (state_estimator) behind the
  innovation gate (`state_estimator.gate`): a field whose innovation is beyond the gate
  is refused for the sample; refusals in a row restart that state from the measurement.
- `announcement`: a payload announcement checked against the airframe (what it lifts)
  and the gains (their mass range).

`s` and `p` are the control step's ControllerState and ControllerParams
(companion.core.control); `mats` its memo of state_estimator.matrices for an irregular
interval (None at the nominal period).
"""
from __future__ import annotations

import math

import numpy as np

from . import state_estimator
from .angles import wrap_pi
from .config import N_MOTORS
from .model import IPSI

# Plausibility bounds of a measurement, per state (m, m/s, rad, rad/s): a value beyond
# them, or not finite, is treated as not measured in this sample.
MEAS_LIMIT = np.array([1e4, 100.0, 1e4, 100.0, 1e4, 100.0, 4.0, 50.0, 4.0, 50.0, 4.0, 50.0])
# sum_i |y_i| / MEAS_LIMIT_i below _PLAUSIBLE_SCREEN (NaN and inf are not) keeps every
# |y_i| below its limit, rounding included: the element-wise test is then skipped.
_INV_LIMIT = 1.0 / MEAS_LIMIT
_PLAUSIBLE_SCREEN = 0.99


def screen(meas) -> tuple[np.ndarray, bool, int]:
    """(y, complete, rejected): the measurement with implausible fields (beyond
    MEAS_LIMIT, or infinite) set to NaN, whether every state is measured and plausible,
    and how many fields were refused."""
    y = np.asarray(meas.x, dtype=float)
    rejected = 0
    complete = np.abs(y).dot(_INV_LIMIT) < _PLAUSIBLE_SCREEN     # every state plausible
    if not complete:
        plausible = np.abs(y) <= MEAS_LIMIT
        complete = np.count_nonzero(plausible) == y.size     # every state measured, plausible
        if not complete:
            rejected = int(np.count_nonzero(~np.isnan(y) & ~plausible))
            if rejected:
                y = np.where(plausible, y, np.nan)
    return y, bool(complete), rejected


def kalman(s, p, y: np.ndarray, complete: bool, bu, dt_model: float | None, mats):
    """Step 2, the Kalman filter behind the innovation gate: (x_hat, P, y as used,
    complete, gate_run, refused). The common case (nominal period, every field
    measured, steady covariance, no refusal pending, sum_i |innovation_i| / limit_i <= 1,
    which puts every field inside the gate) is the steady step x+ = x- + K_ss (y - x-);
    anything else goes through `_gate` (the exact test, the yaw wrapped) and the full
    recursion. A yaw innovation beyond pi fails the sum when the yaw bound is below pi,
    and is inside the gate once wrapped otherwise."""
    kf = p.kf
    if dt_model is None and complete and s.gate_run is None and s.P is kf.P_ss:
        x_hat = state_estimator.step_steady_screened(kf, s.x_hat, bu, y)
        if x_hat is not None:
            return x_hat, kf.P_ss, y, True, None, 0
    y, complete, run, n, restart = _gate(s, p, y, complete, bu, dt_model, mats)
    if dt_model is None and complete:
        x_hat, P = state_estimator.step_steady(kf, s.x_hat, bu, y), kf.P_ss
    else:
        x_hat, P = state_estimator.step_bu(kf, s.x_hat, s.P, bu, y, dt_model, mats)
    if restart is not None:
        x_hat = np.where(restart, y, x_hat)
    return x_hat, P, y, complete, run, n


def _gate(s, p, y: np.ndarray, complete: bool, bu, dt_model: float | None, mats):
    """The innovation gate of step 2 (state_estimator.gate) on the screened measurement:
    (y with the refused fields NaN, complete, gate_run, refused count, the fields to
    restart from the measurement or None; gate_run None when no refusal is pending). The
    yaw innovation is wrapped."""
    kf = p.kf
    if dt_model is None and s.P is kf.P_ss:
        innov = y - state_estimator.predict_steady(kf, s.x_hat, bu)
        sd = kf.gate_sd
    elif dt_model is None:
        innov = y - state_estimator.predict(kf.F, kf.Gd, kf.g_d, s.x_hat, bu)
        sd = state_estimator.innovation_sd(kf.F, s.P, kf.Q, kf.R_diag)
    else:
        F, Gd, Q, g_d = mats
        innov = y - state_estimator.predict(F, Gd, g_d, s.x_hat, bu)
        sd = state_estimator.innovation_sd(F, s.P, Q, kf.R_diag)
    d = innov[IPSI]
    if d > math.pi or d < -math.pi:
        innov[IPSI] = wrap_pi(d)
    refuse, restart, run = state_estimator.gate(innov, sd, p.cfg.state_estimator, s.gate_run)
    n = int(np.count_nonzero(refuse))
    if n:
        y, complete = np.where(refuse, np.nan, y), False
    return y, complete, run, n, (restart if restart.any() else None)


def announcement(p, mass_now: float, payload_kg: float) -> tuple[float, str]:
    """(announced total mass, refusal): a payload announcement is taken unless the
    total is negative, beyond what the airframe lifts at full thrust (N Km pwm_max / g)
    or outside the gains' mass range (their vertices'); refused, the mass stays."""
    a = p.af.airframe
    total = a.mass_kg + payload_kg
    lift = N_MOTORS * a.km_n * a.pwm_max / a.gravity_m_s2
    masses = [v.mass_kg for v in p.gains.vertices]
    lo, hi = min(masses), max(masses)
    if not payload_kg >= 0.0:
        why = "a payload cannot be negative"
    elif total > lift:
        why = f"{total:.3g} kg is beyond the {lift:.3g} kg the airframe lifts"
    elif not lo - 1e-9 <= total <= hi + 1e-9:
        why = f"{total:.3g} kg is outside the gains' mass range [{lo:g}, {hi:g}] kg"
    else:
        return total, ""
    return mass_now, f"payload announcement {payload_kg:g} kg refused: {why}"

"""Rotor-state feedback: the part of the control law that gains designed on the model
with the motor lag have (gains/synth.py, `[robustness] motor_lag`; model.augmented_lag).
Pure; called by the step (companion.core.control), whose types it takes.

    w += G_rotor (eff / l) (lag_cmd - u_trim) / pwm_max

with lag_cmd the rotor model driven by this controller's own commands (own_rotor_model)
and G_rotor = Km pwm_max Mix diag(l) K_rotor(delta) (rotor_wrench). The plain form is
in companion.core.control_plain.
"""
from __future__ import annotations

import math

import numpy as np

from .config import N_MOTORS


def rotor_gains(gains) -> tuple[np.ndarray, np.ndarray]:
    """(vertex rotor gains stacked (nv * 4, 4), baseline rotor gain (4, 4)): the gain
    file's rotor-state gains, zeros where it has none (None)."""
    nv = gains.K.shape[0]
    K_r = np.zeros((nv, N_MOTORS, N_MOTORS)) if gains.K_rotor is None else \
        np.asarray(gains.K_rotor, dtype=float)
    K_rb = np.zeros((N_MOTORS, N_MOTORS)) if gains.K_rotor_baseline is None else \
        np.asarray(gains.K_rotor_baseline, dtype=float)
    if K_r.shape != (nv, N_MOTORS, N_MOTORS) or K_rb.shape != (N_MOTORS, N_MOTORS):
        raise ValueError(f"rotor gains of shapes {K_r.shape} and {K_rb.shape}, expected "
                         f"({nv}, 4, 4) and (4, 4)")
    return np.ascontiguousarray(K_r.reshape(nv * N_MOTORS, N_MOTORS)), K_rb


def own_rotor_model(s, p, dt_s: float, u_applied, first: bool) -> np.ndarray | None:
    """The rotor model the rotor-state feedback acts on: the motor-lag model (3) driven
    by the commands this controller sent (u_prev), not by the ones the vehicle reports
    having applied. The gains are certified for feedback on this own model
    (companion.core.margins, model_lag): fed back, the reported (delayed) rotors would
    put the link's delay in the fast rotor loop as well (scenario 2's healthy vertices:
    18.8 ms of delay margin instead of 30.5). None while it is `lag` itself: no
    reported command so far, or gains without rotor feedback (nothing computed)."""
    if not p.derived.rotor or (u_applied is None and s.lag_cmd is None):
        return None
    prev = s.lag if s.lag_cmd is None else s.lag_cmd
    if first:
        return prev
    e = math.exp(-p.af.airframe.omega_m_rad_s * dt_s)
    u = s.u_prev
    return u + (prev - u) * e


def rotor_wrench(p, e, mu: np.ndarray, weight_n: float):
    """G_rotor dev (4,): the rotor-state feedback of step 8. G_rotor = Km pwm_max Mix
    diag(l) K_rotor(delta) with l = l_delta and the weights mu of G_sched for a kind that
    schedules the gain, else G_b_rotor with the baseline's l_b. dev is the rotor state
    about the trim in the units of the plant the gain was designed for (effectiveness
    l): dev_i = (eff_i / l_i) (lag_i - u_trim_i) / pwm_max, lag the rotor model driven
    by this controller's own commands (own_rotor_model; PWM), u_trim = weight_n inv(Km Mix)[:, 0] / eff_used the
    command whose wrench Km Mix (eff_used u_trim) is the trim [weight_n, 0, 0, 0]. So
    the gain sees the rotors' wrench deviation, not their command's: the allocation
    divides the command by eff_used, and without the factor a gain designed at l = 1
    acted 1/eff times too strongly (alloc-only tipped over at 18 ms of delay). A motor
    without effectiveness: 0. Scheduled at once: no smooth switching (50), no bumpless
    transfer."""
    g0, g1, g2, g3 = (e.lag if e.lag_cmd is None else e.lag_cmd).tolist()
    c0, c1, c2, c3 = p.derived.trim_col
    f0, f1, f2, f3 = e.eff_used.tolist()
    if p.spec.schedules_gain:
        l_sched = mu.dot(p.vertex_eff)
    else:
        l_sched = p.l_b
    l0, l1, l2, l3 = (l_sched * p.af.airframe.pwm_max).tolist()
    dev = np.array(((g0 * f0 - weight_n * c0) / l0 if f0 > 0.0 else 0.0,
                    (g1 * f1 - weight_n * c1) / l1 if f1 > 0.0 else 0.0,
                    (g2 * f2 - weight_n * c2) / l2 if f2 > 0.0 else 0.0,
                    (g3 * f3 - weight_n * c3) / l3 if f3 > 0.0 else 0.0))
    if not p.spec.schedules_gain:
        return p.G_b_rotor.dot(dev)
    # Km pwm_max Mix (l_delta * (K_rotor(delta) dev)), K_rotor(delta) dev = sum_i mu_i
    # (K_rotor_i dev): the products of G_rotor dev in the cheaper order
    return p.km_mix_v.dot(l_sched * mu.dot(p.derived.K_rotor_stack.dot(dev)
                                           .reshape(-1, N_MOTORS)))

"""The control step: one pure function shared by the in-process simulation, the MAVLink
companion and log replay.

    control_step(state, meas, setpoint, params, dt_s, oracle=None) -> (StepOutput, state)

Inputs
    meas      Measurement: t_s (s), x (12,) paper frame with NaN where not measured,
              voltage_v (V, NaN when the sample has none), payload_kg (kg above the
              airframe's own mass, NaN when no announcement arrived with this sample)
    setpoint  Setpoint: pos_m (3,) and vel_m_s (3,) paper frame, yaw_rad
    params    ControllerParams (make_params): controller spec, airframe, tuning, gains
    dt_s      time since the previous sample (s), derived and clamped by the shell
    oracle    OracleTruth, read only by a kind whose spec reads_truth (the plant's truth)
Output
    StepOutput: u_pwm (4,) in [0, pwm_max] and everything worth logging.

Controllers, all through this function: what each kind does is its ControllerSpec
(companion.core.controllers, one row per kind: baseline, voltage-comp, alloc-only, lpv,
lpv-nosm, oracle); the step reads the spec's fields (scheduled, schedules_gain,
smooth_switching, estimates_faults, sliding_mode, reads_truth, voltage_comp), never the
name. A kind that does not schedule the gain flies K_b, the gain file's LQR baseline.

Control law, per step (PAPER-NOTES section 4 plus the pieces that make it work):
    x_a = [eps; x_hat - x_ref]                      (eps_dot = y_ref - [x, y, z, psi])
    G   = Km pwm_max Mix diag(l_delta) K(delta)     wrench gain of the scheduled vertex
          model; after a switch G = G_sched + (G(t0) - G_sched(t0)) e^{-tau (t - t0)} (50)
    w   = [m g, 0, 0, 0] + G x_a                    hover trim scheduled on the mass
          + G_r (eff/l) (lag - u_trim) / pwm_max  rotor-state feedback (gains with it)
    u   = allocate(w, eff)                          effectiveness-aware, OSQP if saturated
so the trim is m g / (4 Km eff) per motor (u_trim of the issue) and the integrators only
carry the residual. For gains designed on the model with the motor lag, lag is the
motor-lag model's rotor command at this sample (step 1) and u_trim = m g inv(Km Mix)[:, 0]
/ eff the rotor command whose wrench is the trim; G_r = Km pwm_max Mix diag(l_delta)
K_r(delta) is scheduled at once (no switch (50), no bumpless transfer). With rotor gains
all zero (every file without rotor states) the term is skipped. When G jumps (payload
announcement, detection), eps is re-initialised so that G x_a, and with it the command,
stays continuous (bumpless transfer); eps is frozen while the allocation saturates
(anti-windup).

The plain form of this step, the same equations in numpy on the plain forms of the
modules, is `companion.core.control_plain.control_step_plain`.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from . import allocation, estimator, scheduling, state_estimator, voltage
from .angles import wrap_pi
from .config import AirframeConfig, ControllerConfig, N_MOTORS, N_STATES
from .controllers import CONTROLLERS, ControllerSpec, controller_spec
from .model import IPSI, N_INTEGRALS, frozen_new, mixer, state_matrix
from .scheduling import var_eff_range
from .plausibility import MEAS_LIMIT, announcement, kalman, screen
from .rotor import own_rotor_model, rotor_gains, rotor_wrench as _rotor_wrench

__all__ = ["CONTROLLERS", "ControllerSpec"]  # re-exported: the CLI's choices (controllers.py)


@dataclass(frozen=True)
class Measurement:
    t_s: float
    x: np.ndarray                 # (12,) paper frame, NaN = not measured
    voltage_v: float = math.nan   # V
    payload_kg: float = math.nan  # kg above the airframe mass, NaN = no announcement


@dataclass(frozen=True)
class Setpoint:
    pos_m: np.ndarray             # (3,) paper frame
    vel_m_s: np.ndarray           # (3,) paper frame
    yaw_rad: float = 0.0


@dataclass(frozen=True)
class OracleTruth:
    fault: np.ndarray             # (4,)
    mass_kg: float
    voltage_v: float


@dataclass(frozen=True)
class ControllerParams:
    spec: ControllerSpec          # what this kind of controller does (controllers.py)
    af: AirframeConfig
    cfg: ControllerConfig
    gains: object                 # companion.core.gainfile.GainSet
    dt_s: float
    announced_mass_kg: float      # total mass the operator announced at start
    kf: state_estimator.KFParams
    est: estimator.EstimatorParams
    km_mix: np.ndarray            # (4,4) Km Mix (N per PWM)
    km_mix_v: np.ndarray          # (4,4) Km pwm_max Mix (N per unit scaled command)
    vertex_eff: np.ndarray        # (nv, 4)
    K_b: np.ndarray               # (4,16) baseline gain
    G_b: np.ndarray               # (4,16) baseline wrench gain
    G_b_rotor: np.ndarray         # (4,4) baseline rotor-state wrench gain (zeros: none)
    l_b: np.ndarray               # (4,) the effectiveness the baseline gain was designed at
    eff_range: tuple[float, float]
    mass_range: tuple[float, float]
    alloc_weight: np.ndarray
    derived: "Derived"            # the same constants in the forms the step uses

    @property
    def kind(self) -> str:
        """The controller's name (its spec's)."""
        return self.spec.name


@dataclass(frozen=True)
class Derived:
    """Constants of the step derived once by `make_params` from the fields of
    ControllerParams (nothing new: each is what the step would otherwise recompute)."""
    sched: tuple                  # per scheduling variable, `scheduling.coordinates` parts:
                                  # (True, 1/lo, 1/lo - 1/hi, ()) for mass, (False, lo,
                                  # hi - lo, motor indices) for effectiveness (eff, voltage)
    K_rows: np.ndarray            # (nv, 64) the vertex gains gains.K, one row per vertex
    K_shape: tuple                # (4, 16), the shape of one vertex gain
    km_rows: tuple                # (16,) Km Mix[0], then diag(1/Iy, 1/Ix, 1/Iz) Km Mix[1:],
                                  # row-major floats: B u on the rows vz, q, p, r is
                                  # diag(1/m, 1, 1, 1) km_rows (eff u) (`_input_accel`)
    rotor: bool                   # this kind's rotor-state gains are not all zero
    K_rotor_stack: np.ndarray     # (nv * 4, 4) the vertex rotor gains gains.K_rotor
                                  # stacked (zeros for gains without rotor states)
    trim_col: tuple               # (4,) inv(Km Mix)[:, 0], PWM per N of thrust (floats)
    kf_mats: dict                 # memo dt_s -> state_estimator.matrices(kf, dt_s) of the
                                  # irregular intervals met (see _kf_matrices)
    eff_v_last: list              # memo [(v_filt, voltage.effectiveness(...) of it)], the
                                  # last filtered voltage mapped; pure memoisation


@dataclass(frozen=True)
class ControllerState:
    t_s: float
    x_hat: np.ndarray
    x_est: np.ndarray             # (12,) what the fault estimator saw last step
    P: np.ndarray
    eps: np.ndarray
    u_prev: np.ndarray
    lag: np.ndarray
    eff_model: np.ndarray         # effectiveness the last command was computed with
    mass_model: float
    v_filt: float
    vc_ratio: float
    est: estimator.EstimatorState | None
    mass_announced: float
    suspect_since: np.ndarray     # (4,) s, NaN while inside the band
    t_detect: float               # NaN until a fault is detected
    G_prev: np.ndarray | None
    D0: np.ndarray | None
    steps: int
    gate_run: np.ndarray | None   # (12,) innovation-gate refusals in a row per field;
                                  # None while no field has a refusal pending
    # (4,) the rotor model the rotor-state feedback acts on, driven by the commands this
    # controller sent (own_rotor_model); None while it is `lag` (no command reported)
    lag_cmd: np.ndarray | None = None


@dataclass(frozen=True)
class StepOutput:
    u_pwm: np.ndarray             # (4,) PWM in [0, pwm_max]
    x_hat: np.ndarray             # (12,)
    voltage_v: float              # filtered, NaN if never received
    eff_v: float                  # voltage-derived effectiveness (clamped)
    eff_v_outside: bool           # the map fell outside the scheduling range
    l_hat: np.ndarray             # (4,) fault estimate (ones when not estimating)
    eff_used: np.ndarray          # (4,) effectiveness used to schedule and allocate
    mass_kg: float                # mass used
    mass_source: str              # announced | estimated | nominal | truth
    mass_est_kg: float            # online estimate (NaN until available)
    mu: np.ndarray                # scheduling weights
    sched_outside: bool
    K: np.ndarray                 # (4,16) scheduled vertex-interpolated gain, scaled units
    G: np.ndarray                 # (4,16) wrench gain in use (N, N.m per unit of x_a)
    switch_factor: float          # e^{-tau (t - t0)} (1 before a switch, 0 long after)
    detected: bool
    t_detect: float
    saturated: bool
    estimator_reset: str          # reason, '' when none this step
    rejected_fields: int          # measurement fields refused as implausible this step
    gated_fields: int             # fields refused by the innovation gate this step
    announcement_refused: str     # why this step's payload announcement was refused, or ''


def make_params(kind: str | ControllerSpec, af: AirframeConfig, cfg: ControllerConfig, gains,
                dt_s: float, announced_mass_kg: float) -> ControllerParams:
    """Precompute everything the step needs. `kind` is a name of CONTROLLERS or a spec;
    raises ValueError for an unknown name."""
    spec = kind if isinstance(kind, ControllerSpec) else controller_spec(kind)
    a = af.airframe
    A = state_matrix(a)
    Ko_full = np.zeros((N_STATES, N_STATES))
    P_obs = np.eye(N_STATES)
    if gains.Ko.shape[0]:
        Ko_full[:, list(gains.measured_idx)] = gains.Ko[0]
        P_obs = gains.P_obs[0]
    vertex_eff = np.array([v.eff for v in gains.vertices])
    masses = [v.mass_kg for v in gains.vertices]
    eff_lo = min(float(vertex_eff.min()), cfg.estimator.eff_min)
    K_b, l_b = baseline_gain(gains, af)
    km_mix = a.km_n * mixer(a)
    km_mix_v = a.km_n * a.pwm_max * mixer(a)
    K_rotor_stack, K_rotor_b = rotor_gains(gains)
    G_b_rotor = (km_mix_v * l_b[None, :]) @ K_rotor_b
    kf = state_estimator.make_params(A, a.gravity_m_s2, cfg.state_estimator, dt_s)
    sched = []
    for v in gains.variables:
        if v.kind == "mass":
            sched.append((True, 1.0 / v.lo, 1.0 / v.lo - 1.0 / v.hi, ()))
        else:
            lo, hi = var_eff_range(v, af.battery)
            sched.append((False, lo, hi - lo, tuple(m - 1 for m in v.motors)))
    derived = Derived(
        sched=tuple(sched), K_rows=np.ascontiguousarray(gains.K.reshape(gains.K.shape[0], -1)),
        K_shape=tuple(gains.K.shape[1:]),
        km_rows=tuple(km_mix[0].tolist() + (np.array([[1.0 / a.iy_kg_m2], [1.0 / a.ix_kg_m2],
                                                      [1.0 / a.iz_kg_m2]])
                                            * km_mix[1:]).ravel().tolist()),
        rotor=bool(np.any(K_rotor_stack if spec.schedules_gain else G_b_rotor)),
        K_rotor_stack=K_rotor_stack, trim_col=tuple(np.linalg.inv(km_mix)[:, 0].tolist()),
        kf_mats={}, eff_v_last=[(math.nan, None)])
    return ControllerParams(
        spec=spec, af=af, cfg=cfg, gains=gains, dt_s=dt_s,
        announced_mass_kg=announced_mass_kg,
        kf=kf,
        est=estimator.make_params(a, cfg.estimator, dt_s, announced_mass_kg, A, Ko_full, P_obs),
        km_mix=km_mix, km_mix_v=km_mix_v, vertex_eff=vertex_eff,
        K_b=K_b, G_b=(km_mix_v * l_b[None, :]) @ K_b, G_b_rotor=G_b_rotor, l_b=l_b,
        eff_range=(eff_lo, 1.0), mass_range=(min(masses + [a.mass_kg]), max(masses) * 1.5),
        alloc_weight=np.asarray(cfg.allocation.wrench_weight, dtype=float), derived=derived)


def baseline_gain(gains, af: AirframeConfig) -> tuple[np.ndarray, np.ndarray]:
    """(K_b (4, 16), eff (4,) it was designed at): the gain file's LQR baseline; for a
    GainSet built in memory without one, the healthy vertex gain at the nominal mass."""
    if gains.K_baseline is not None:
        return gains.K_baseline, np.asarray(gains.baseline_point[1], dtype=float)
    mu, _ = _weights(gains, af, np.ones(N_MOTORS), gains.nominal_mass_kg)
    return (scheduling.interpolate(mu, gains.K),
            scheduling.interpolate(mu, np.array([v.eff for v in gains.vertices])))



def _weights(gains, af: AirframeConfig, eff: np.ndarray, mass_kg: float):
    t, outside = scheduling.coordinates(gains.variables, af.battery, eff, mass_kg)
    return scheduling.weights_from_coordinates(t), outside


def _weights_fast(d: Derived, eff: list[float], mass_kg: float) -> tuple[list[float], bool]:
    """`_weights` from the precomputed variables: the same operations, on Python floats
    (the mean of the motors' effectiveness summed in order, as numpy sums so few)."""
    mu = [1.0]
    outside = False
    for is_mass, lo, span, motors in d.sched:
        if is_mass:
            tj = (lo - 1.0 / mass_kg) / span
        else:
            e = eff[motors[0]]
            for m in motors[1:]:
                e += eff[m]
            tj = (e / len(motors) - lo) / span
        outside = outside or tj < -1e-12 or tj > 1.0 + 1e-12
        tj = 1.0 if tj > 1.0 else (0.0 if 0.0 > tj else tj)      # np.clip(t, 0, 1)
        t0 = 1.0 - tj
        nxt = []            # [w * f for w in mu for f in (1 - tj, tj)], without its frame
        for w in mu:
            nxt += (w * t0, w * tj)
        mu = nxt
    return mu, outside


def initial_state(p: ControllerParams, meas: Measurement,
                  carry: ControllerState | None = None,
                  u_applied: np.ndarray | None = None) -> ControllerState:
    """State before the first step, at rest on the first measurement.

    After a gap in the telemetry (the shell re-initialises on a stale link, a restart or
    a long gap), `carry` is the state from before it: what is still true of the vehicle
    is kept (the announced mass, the fault estimate and whether a fault was detected),
    everything tied to the old time line (filters, integrators, the gain in use) starts
    afresh. `u_applied` (PWM, 4) is what the motors are known to be driven with at this
    instant (the vehicle's report of its applied command, e.g. its failsafe's): the
    motor-lag model and the previous command start from it instead of the hover trim,
    so the first regressions see the input that really acted."""
    x = np.asarray(meas.x, dtype=float)
    x0 = np.where(np.abs(x) <= MEAS_LIMIT, x, 0.0)
    a = p.af.airframe
    mass = p.announced_mass_kg
    if carry is not None and math.isfinite(carry.mass_announced):
        mass = carry.mass_announced
    u0 = None if u_applied is None else np.asarray(u_applied, dtype=float)
    if u0 is not None and u0.shape == (N_MOTORS,) and np.all(np.isfinite(u0)):
        u_start = np.clip(u0, 0.0, a.pwm_max)
    else:
        u_start = np.full(N_MOTORS, a.hover_pwm(mass))
    est = estimator.initial_state(x0) if p.spec.estimates_faults else None
    t_detect = math.nan
    if carry is not None and est is not None and carry.est is not None:
        l_keep = np.clip(np.asarray(carry.est.l_hat, dtype=float), p.cfg.estimator.eff_min, 1.0)
        if np.all(np.isfinite(l_keep)):
            est = dataclasses.replace(est, l_hat=l_keep)
            t_detect = carry.t_detect
    return ControllerState(
        t_s=meas.t_s, x_hat=x0, x_est=x0, P=state_estimator.initial_covariance(p.kf),
        eps=np.zeros(N_INTEGRALS), u_prev=u_start, lag=u_start.copy(),
        eff_model=np.ones(N_MOTORS), mass_model=mass,
        v_filt=math.nan if carry is None else carry.v_filt, vc_ratio=math.nan,
        est=est, mass_announced=mass, suspect_since=np.full(N_MOTORS, math.nan),
        t_detect=t_detect, G_prev=None, D0=None, steps=0, gate_run=None, lag_cmd=None)


def _input_accel(d: Derived, mass_kg: float, eff: list, u: list) -> tuple:
    """B(m, eff) u on the rows vz, q, p, r (model.input_rows(m, eff) @ u, the rows of
    B that are not zero): diag(1/m, 1/Iy, 1/Ix, 1/Iz) Km Mix (eff u), on floats."""
    r = d.km_rows
    e0, e1, e2, e3 = eff[0] * u[0], eff[1] * u[1], eff[2] * u[2], eff[3] * u[3]
    return ((r[0] * e0 + r[1] * e1 + r[2] * e2 + r[3] * e3) / mass_kg,
            r[4] * e0 + r[5] * e1 + r[6] * e2 + r[7] * e3,
            r[8] * e0 + r[9] * e1 + r[10] * e2 + r[11] * e3,
            r[12] * e0 + r[13] * e1 + r[14] * e2 + r[15] * e3)


class Estimate(NamedTuple):
    """What the estimation part of the step (`estimate_step`) finds: the fields of
    StepOutput of the same names, then the ones the command part and the next step
    take over (state fields and the scheduling point)."""
    x_hat: np.ndarray             # (12,)
    voltage_v: float              # filtered, NaN if never received
    eff_v: float                  # voltage-derived effectiveness (clamped)
    eff_v_outside: bool
    l_hat: np.ndarray             # (4,) fault estimate (ones when not estimating)
    eff_used: np.ndarray          # (4,) effectiveness used to allocate (and model B)
    mass_kg: float                # mass used
    mass_source: str
    mass_est_kg: float
    detected: bool
    t_detect: float
    estimator_reset: str
    rejected_fields: int
    gated_fields: int
    announcement_refused: str
    # for the command part and the next step
    t_s: float
    P: np.ndarray                 # (12,12) Kalman covariance
    x_est: np.ndarray             # (12,) what the fault estimator saw
    lag: np.ndarray               # (4,) motor-lag model state
    u_last: list                  # (4,) the command that drove the motors, PWM floats
    est: estimator.EstimatorState | None
    mass_announced: float
    suspect_since: np.ndarray
    eff_sched: list | None        # (4,) effectiveness of the gain schedule (floats)
    eff_model: np.ndarray         # (4,) effectiveness the command is allocated with
    v_valid: bool                 # this sample carried a valid voltage
    gate_run: np.ndarray | None   # (12,) innovation-gate refusals in a row per field;
                                  # None while no field has a refusal pending
    lag_cmd: np.ndarray | None    # (4,) the own-command rotor model (own_rotor_model)


_new_tuple = tuple.__new__     # Estimate(*fields) without its __new__'s argument handling
_NOT_SUSPECT = np.full(N_MOTORS, math.nan)      # suspect_since while no motor is suspect
_NOT_SUSPECT.flags.writeable = False
_NO_SWITCH = np.zeros((N_MOTORS, N_STATES + N_INTEGRALS))   # D0 of a kind without (50)
_NO_SWITCH.flags.writeable = False


def _motor_lag(s: ControllerState, p: ControllerParams, dt_s: float, u_applied, first: bool):
    """(u_last, inputs_known, lag, lag_mean): the command that drove the motors over the
    last period (u_applied where known, else u_prev) and the first-order motor-lag model
    (3) over it, lag = u + (lag - u) e, e = exp(-w dt), with its mean over the period
    u + (lag - u) (1 - e)/(w dt)."""
    u_last = s.u_prev.tolist() if u_applied is None else \
        np.asarray(u_applied, dtype=float).tolist()
    inputs_known = all(map(math.isfinite, u_last))
    if not inputs_known:
        u_last = s.u_prev.tolist()
    if first:
        return u_last, inputs_known, s.lag, s.lag.tolist()
    w = p.af.airframe.omega_m_rad_s
    e = math.exp(-w * dt_s)
    f = (1.0 - e) / (w * dt_s)
    u0, u1, u2, u3 = u_last
    g0, g1, g2, g3 = s.lag.tolist()
    lag = np.array((u0 + (g0 - u0) * e, u1 + (g1 - u1) * e, u2 + (g2 - u2) * e,
                    u3 + (g3 - u3) * e))
    lag_mean = [u0 + (g0 - u0) * f, u1 + (g1 - u1) * f, u2 + (g2 - u2) * f,
                u3 + (g3 - u3) * f]
    return u_last, inputs_known, lag, lag_mean


def _voltage(s: ControllerState, meas: Measurement, p: ControllerParams, dt_s: float):
    """(v_filt, v_valid, eff_v, eff_v_outside): the voltage validated, low-pass filtered
    and mapped to effectiveness (voltage.effectiveness, kept for the last v_filt: a
    sample without a voltage leaves it as it was)."""
    cfg = p.cfg
    v_filt = s.v_filt
    v_valid = voltage.valid(cfg.voltage, meas.voltage_v)
    if v_valid:
        v_filt = voltage.lowpass(s.v_filt, meas.voltage_v, cfg.voltage.lpf_tau_s, dt_s)
    if not math.isfinite(v_filt):
        return v_filt, v_valid, 1.0, False
    memo = p.derived.eff_v_last
    last = memo[0]
    if last[0] == v_filt:
        eff_v, eff_v_out = last[1]
    else:
        eff_v, eff_v_out = voltage.effectiveness(p.af.battery, v_filt, *p.eff_range)
        memo[0] = (v_filt, (eff_v, eff_v_out))
    return v_filt, v_valid, eff_v, eff_v_out


def _detect(s: ControllerState, p: ControllerParams, t: float, l_hat: list,
            estimating: bool, oracle: OracleTruth | None) -> tuple[np.ndarray, float]:
    """(suspect_since, t_detect): a fault estimate outside the band for the dwell time
    (latched); for a kind that reads the truth, the instant the truth departs from the
    healthy announced vehicle."""
    suspect_since = s.suspect_since
    t_detect = s.t_detect
    if p.spec.reads_truth:
        assert oracle is not None, "the oracle controller needs the plant's truth"
        changed = (np.any(oracle.fault < 1.0) or
                   abs(oracle.mass_kg - p.announced_mass_kg) > 1e-9)
        if changed and not math.isfinite(t_detect):
            t_detect = t
        return suspect_since, t_detect
    if not estimating or math.isfinite(t_detect):
        return suspect_since, t_detect
    band = p.cfg.detection.band
    l0, l1, l2, l3 = l_hat
    if not (abs(l0 - 1.0) > band or abs(l1 - 1.0) > band or abs(l2 - 1.0) > band
            or abs(l3 - 1.0) > band):
        return _NOT_SUSPECT, t_detect                       # every motor inside the band
    dwell = p.cfg.detection.dwell_s - 1e-9
    since = []
    for li, si in zip(l_hat, s.suspect_since.tolist()):
        if abs(li - 1.0) > band:
            since.append(t if si != si else si)      # NaN: suspect from now
            if t - since[-1] >= dwell:
                t_detect = t
        else:
            since.append(math.nan)
    return np.array(since, dtype=float), t_detect


def _belief(p: ControllerParams, eff_v: float, l_hat: list, detected: bool,
            mass_announced: float, mass_est: float, oracle: OracleTruth | None):
    """Step 7's scheduling point, what this controller believes: (eff_used, eff_sched,
    mass_used, mass_source). eff_used is the effectiveness the command is allocated
    with (and the next step's model B), eff_sched the gain schedule's (None: not
    scheduled)."""
    if not p.spec.scheduled:
        return np.ones(N_MOTORS), None, p.announced_mass_kg, "announced"
    if p.spec.reads_truth:
        eff_used = true_effectiveness(p, oracle)
        return eff_used, eff_used.tolist(), oracle.mass_kg, "truth"
    # The allocation, the trim and the state estimator use the estimate at every step;
    # the gain schedule takes it once a fault is detected.
    l0, l1, l2, l3 = l_hat
    eff_list = [eff_v * l0, eff_v * l1, eff_v * l2, eff_v * l3]
    eff_sched = eff_list if detected else [eff_v] * N_MOTORS     # eff_v * 1
    if math.isfinite(mass_announced):
        mass_used, mass_source = mass_announced, "announced"
    elif math.isfinite(mass_est):
        mass_used, mass_source = mass_est, "estimated"
    else:
        mass_used, mass_source = p.gains.nominal_mass_kg, "nominal"
    return np.array(eff_list), eff_sched, mass_used, mass_source


def true_effectiveness(p: ControllerParams, oracle: OracleTruth) -> np.ndarray:
    """The plant's effectiveness per motor from its truth, unclipped by the estimator's
    [eff_min, 1]: the battery's (the airframe's map at the true voltage, within the
    physical [0, 1]) times the true fault. A motor at 0 is allocated by the box least
    squares (allocation.allocate_pwm)."""
    eff_b, _ = voltage.effectiveness(p.af.battery, oracle.voltage_v, 0.0, 1.0)
    return eff_b * np.asarray(oracle.fault, dtype=float)


def _estimate(s: ControllerState, meas: Measurement, p: ControllerParams, dt_s: float,
              oracle: OracleTruth | None, u_applied) -> Estimate:
    """Steps 1-6 and the scheduling point of step 7 of `control_step`: everything that
    does not depend on the command computed in this step."""
    y, complete, rejected = screen(meas)
    first = s.steps == 0
    dt_model = None if abs(dt_s - p.dt_s) < 1e-12 else dt_s

    # 1. Motor-lag model of what the rotors did over the last period (command u_prev).
    u_last, inputs_known, lag, lag_mean = _motor_lag(s, p, dt_s, u_applied, first)

    # 2. State estimate (Kalman filter on the design model with the believed B), behind
    # the innovation gate.
    gate_run, gated = s.gate_run, 0
    if first:
        x_hat, P = (y.copy() if complete else np.where(np.isnan(y), s.x_hat, y)), s.P
    else:
        bu = _input_accel(p.derived, s.mass_model, s.eff_model.tolist(), lag_mean)
        x_hat, P, y, complete, gate_run, gated = kalman(s, p, y, complete, bu, dt_model,
                                                        _kf_matrices(p, dt_model))

    # 3. Voltage: validated, filtered, mapped to effectiveness.
    v_filt, v_valid, eff_v, eff_v_out = _voltage(s, meas, p, dt_s)

    # 4. Payload announcements, checked against the airframe and the gains.
    mass_announced, refused = s.mass_announced, ""
    if math.isfinite(meas.payload_kg):
        mass_announced, refused = announcement(p, s.mass_announced, meas.payload_kg)

    # 5. Fault and mass estimation (16)-(17), (25)-(29).
    est = s.est
    reset = ""
    use_vertical = math.isfinite(mass_announced)
    mass_est = math.nan
    if est is not None:
        m_reg = mass_announced if use_vertical else s.mass_model
        # The regression takes the measurement itself where there is one (it is linear
        # in x, so the noise averages out, and it cannot inherit a bias from the Kalman
        # filter's model of B), the state estimate elsewhere.
        x_est = y.copy() if complete else np.where(np.isnan(y), x_hat, y)
        if not first and inputs_known:
            est = estimator.update_fast(p.est, est, x_est, y, lag_mean, s.x_est.tolist(),
                                        eff_v, m_reg, use_vertical, p.spec.sliding_mode,
                                        dt_model, complete)
            if est.resets != s.est.resets:
                reset = est.last_reset
        mass_est = estimator.mass_estimate(est, *p.mass_range)
        l_hat = est.l_hat
    else:
        l_hat = np.ones(N_MOTORS)
        x_est = x_hat
    l_list = l_hat.tolist()

    # 6. Fault detection.
    t = meas.t_s
    suspect_since, t_detect = _detect(s, p, t, l_list, est is not None, oracle)
    detected = math.isfinite(t_detect)

    # 7. Scheduling point: what this controller believes.
    eff_used, eff_sched, mass_used, mass_source = _belief(p, eff_v, l_list, detected,
                                                          mass_announced, mass_est, oracle)
    return _new_tuple(Estimate, (x_hat, v_filt, eff_v, eff_v_out, l_hat, eff_used, mass_used,
                                 mass_source, mass_est, detected, t_detect, reset, rejected,
                                 gated, refused, t, P, x_est, lag, u_last, est, mass_announced,
                                 suspect_since, eff_sched, eff_used, v_valid, gate_run,
                                 own_rotor_model(s, p, dt_s, u_applied, first)))


def _schedule(s: ControllerState, e: Estimate, p: ControllerParams):
    """(mu, outside, K, G, switch_factor, D0): the rest of step 7, the gain at the
    scheduling point, K(delta) = sum_i mu_i K_i (51)-(54) with its wrench gain
    G = Km pwm_max Mix diag(l_delta) K, and the smooth switching (50) from the gain in
    use at the detection instant, G(t) = G_sched + (G(t0) - G_sched(t0)) e^{-tau (t-t0)}.
    A kind that does not schedule the gain flies K_b; one without smooth switching
    takes the scheduled gain at once (D0 = 0, switch factor 0 from the detection on)."""
    if not p.spec.schedules_gain:
        return np.zeros(len(p.gains.vertices)), False, p.K_b, p.G_b, 1.0, s.D0
    d = p.derived
    mu_list, outside = _weights_fast(d, e.eff_sched, e.mass_kg)
    mu = np.array(mu_list)
    # ndarray.dot rather than @: the same BLAS products, at half the call overhead
    K = mu.dot(d.K_rows).reshape(d.K_shape)               # scheduling.interpolate
    G_sched = (p.km_mix_v * mu.dot(p.vertex_eff)).dot(K)  # Km pwm_max Mix diag(l) K
    if not e.detected:
        return mu, outside, K, G_sched, 1.0, s.D0
    if not p.spec.smooth_switching:
        return mu, outside, K, G_sched, 0.0, _NO_SWITCH
    D0 = s.D0
    if D0 is None:
        D0 = (s.G_prev if s.G_prev is not None else G_sched) - G_sched
    switch_factor = math.exp(-p.cfg.switching.tau_1_s * max(0.0, e.t_s - e.t_detect))
    return mu, outside, K, G_sched + D0 * switch_factor, switch_factor, D0


def _clip_pwm(u, pwm_max: float) -> tuple:
    """np.clip(u, 0, pwm_max) of 4 floats, that is min(max(u, 0), pwm_max), NaN kept."""
    u0, u1, u2, u3 = u
    return (pwm_max if u0 > pwm_max else (0.0 if 0.0 > u0 else u0),
            pwm_max if u1 > pwm_max else (0.0 if 0.0 > u1 else u1),
            pwm_max if u2 > pwm_max else (0.0 if 0.0 > u2 else u2),
            pwm_max if u3 > pwm_max else (0.0 if 0.0 > u3 else u3))


def _voltage_comp(s: ControllerState, e: Estimate, meas: Measurement, p: ControllerParams,
                  dt_s: float, u: list, saturated: bool) -> tuple[tuple, bool, float]:
    """(u, saturated, vc_ratio): ArduPilot's voltage compensation chain on the command,
    1/lift_max in the mixer then lift_max and 1/v in the output stage, of the filtered
    voltage ratio v (voltage.command_scale: net 1/v on this thrust-linear command)."""
    cfg = p.cfg
    pwm_max = p.af.airframe.pwm_max
    ratio = voltage.comp_ratio(cfg.voltage_comp, meas.voltage_v if e.v_valid else e.voltage_v)
    vc_ratio = voltage.lowpass(s.vc_ratio, ratio, 1.0 / (2.0 * math.pi * cfg.voltage_comp.lpf_hz),
                               dt_s)
    scale = voltage.command_scale(cfg.voltage_comp, vc_ratio)
    u = [v * scale for v in u]
    saturated = saturated or any(v > pwm_max for v in u)
    u = _clip_pwm(u, pwm_max)
    return u, saturated, vc_ratio


def _command(s: ControllerState, e: Estimate, meas: Measurement, sp: Setpoint,
             p: ControllerParams, dt_s: float) -> tuple[StepOutput, ControllerState]:
    """The rest of step 7 and step 8 of `control_step`: gain schedule, smooth switching,
    control law (with the rotor-state term of gains that have one, `_rotor_wrench`),
    allocation, voltage compensation and integrators, from the estimate."""
    a = p.af.airframe
    cfg = p.cfg
    pwm_max = a.pwm_max
    x_hat, detected, t_detect, t = e.x_hat, e.detected, e.t_detect, e.t_s
    mass_used, eff_used = e.mass_kg, e.eff_used
    mass_announced, v_filt = e.mass_announced, e.voltage_v
    mu, outside, K, G, switch_factor, D0 = _schedule(s, e, p)

    # 8. Control law with bumpless transfer, trim feedforward and allocation.
    #    x_err = x_hat - x_ref, x_ref = [x, vx, y, vy, z, vz] of the setpoint and its yaw
    #    (x - 0 is x: the other states are copied).
    xh = x_hat.tolist()
    p0, p1, p2 = np.asarray(sp.pos_m, dtype=float).tolist()
    v0, v1, v2 = np.asarray(sp.vel_m_s, dtype=float).tolist()
    yaw = float(sp.yaw_rad)
    x_err = [xh[0] - p0, xh[1] - v0, xh[2] - p1, xh[3] - v1, xh[4] - p2, xh[5] - v2,
             xh[6], xh[7], xh[8], xh[9], wrap_pi(xh[IPSI] - yaw), xh[11]]
    eps = s.eps
    # Bumpless transfer at the discrete changes of the schedule: a payload announcement,
    # the detection instant (the start of the switch (50)), a change of the truth a kind
    # reads. The gain's continuous drift with the estimate is left alone: re-solving the
    # integrators every step would feed the estimate's noise into them and leave a
    # steady offset.
    jump = (mass_announced != s.mass_announced
            or (detected and s.D0 is None)
            or (p.spec.reads_truth and not np.array_equal(eff_used, s.eff_model)))
    if (cfg.switching.bumpless and jump and s.G_prev is not None
            and not np.array_equal(G, s.G_prev)):
        target = s.G_prev[:, :N_INTEGRALS] @ eps + (s.G_prev[:, N_INTEGRALS:]
                                                     - G[:, N_INTEGRALS:]) @ np.array(x_err)
        eps = np.linalg.lstsq(G[:, :N_INTEGRALS], target, rcond=None)[0]
    eps_list = eps.tolist()
    x_a = np.array(eps_list + x_err)
    trim_mass = mass_used if cfg.switching.trim_feedforward else p.gains.nominal_mass_kg
    w = G.dot(x_a)
    if p.derived.rotor:
        w += _rotor_wrench(p, e, mu, trim_mass * a.gravity_m_s2)
    w[0] += trim_mass * a.gravity_m_s2
    u, saturated = allocation.allocate_pwm(p.km_mix, eff_used, w, pwm_max, p.alloc_weight)
    vc_ratio = s.vc_ratio
    if p.spec.voltage_comp and math.isfinite(v_filt):
        u, saturated, vc_ratio = _voltage_comp(s, e, meas, p, dt_s, u, saturated)
    # The command that leaves is finite and inside [0, pwm_max], whatever came in.
    if not all(map(math.isfinite, u)):
        u = [a.hover_pwm(trim_mass)] * N_MOTORS
    u = np.array(_clip_pwm(u, pwm_max))

    # Integral states: eps_dot = y_ref - S_r C x, frozen while saturated (anti-windup).
    if not (cfg.switching.antiwindup and saturated):
        e0, e1, e2, e3 = eps_list                     # e_int: model.TRACKED
        eps = np.array((e0 + dt_s * (p0 - xh[0]), e1 + dt_s * (p1 - xh[2]),
                        e2 + dt_s * (p2 - xh[4]), e3 + dt_s * wrap_pi(yaw - xh[IPSI])))

    out = frozen_new(StepOutput, {
        "u_pwm": u, "x_hat": x_hat, "voltage_v": v_filt, "eff_v": e.eff_v,
        "eff_v_outside": e.eff_v_outside, "l_hat": e.l_hat, "eff_used": eff_used,
        "mass_kg": mass_used, "mass_source": e.mass_source, "mass_est_kg": e.mass_est_kg,
        "mu": mu, "sched_outside": outside, "K": K, "G": G, "switch_factor": switch_factor,
        "detected": detected, "t_detect": t_detect, "saturated": saturated,
        "estimator_reset": e.estimator_reset, "rejected_fields": e.rejected_fields,
        "gated_fields": e.gated_fields, "announcement_refused": e.announcement_refused})
    new = frozen_new(ControllerState, {
        "t_s": t, "x_hat": x_hat, "x_est": e.x_est, "P": e.P, "eps": eps, "u_prev": u,
        "lag": e.lag, "eff_model": e.eff_model, "mass_model": mass_used, "v_filt": v_filt,
        "vc_ratio": vc_ratio, "est": e.est, "mass_announced": mass_announced,
        "suspect_since": e.suspect_since, "t_detect": t_detect, "G_prev": G, "D0": D0,
        "steps": s.steps + 1, "gate_run": e.gate_run, "lag_cmd": e.lag_cmd})
    return out, new


_KF_MATS_MAX = 2048         # intervals kept in Derived.kf_mats (ms-stamped logs: < 1001)


def _kf_matrices(p: ControllerParams, dt_model: float | None) -> tuple | None:
    """state_estimator.matrices(p.kf, dt_model), kept per interval (read only); None for
    the nominal period (step takes p.kf's own)."""
    if dt_model is None:
        return None
    memo = p.derived.kf_mats
    mats = memo.get(dt_model)
    if mats is None:
        mats = state_estimator.matrices(p.kf, dt_model)
        for m in mats:
            m.flags.writeable = False
        if len(memo) < _KF_MATS_MAX:
            memo[dt_model] = mats
    return mats


def preload() -> None:
    """Import now what some steps import on first use (OSQP for a saturated allocation,
    filterpy for the full Kalman recursion): a process that must not pause mid-run (the
    live companion) calls this at start."""
    allocation.preload()
    state_estimator.preload()


def control_step(s: ControllerState, meas: Measurement, sp: Setpoint, p: ControllerParams,
                 dt_s: float, oracle: OracleTruth | None = None,
                 u_applied: np.ndarray | None = None
                 ) -> tuple[StepOutput, ControllerState]:
    """One step: the estimation part (`estimate_step`'s), then the command part from its
    estimate. `u_applied` (PWM, 4) is the command that actually drove the motors over
    the last period when it is known from elsewhere (log replay: the logged command or
    the autopilot's motor outputs); None means the one this controller sent; NaN values
    mean unknown, and then the estimator, which needs the input, is not updated.

    The 4x4 and 4-vector algebra runs on Python floats and the 12-state products on
    numpy, in the order of the equations but for the order of some sums, so the results
    are those of the plain form, `control_plain.control_step_plain`, up to rounding
    (tests/test_plain_vs_fast.py holds them to 1e-10); live and replay run this same
    code, so they agree bit for bit."""
    return _command(s, _estimate(s, meas, p, dt_s, oracle, u_applied), meas, sp, p, dt_s)


def estimate_step(s: ControllerState, meas: Measurement, p: ControllerParams, dt_s: float,
                  u_applied: np.ndarray | None = None, oracle: OracleTruth | None = None
                  ) -> tuple[Estimate, ControllerState]:
    """The estimation part of `control_step` alone (log replay: the command that drove
    the motors comes from the log, so the gain schedule, the control law and the
    allocation are not needed). The estimate is control_step's, bit for bit.

    The new state is the one control_step returns in every field the estimation reads
    at the next step (the estimates and filters, mass_model and eff_model = the mass and
    effectiveness used), except u_prev: here it is the command that drove the motors
    (u_applied, or the previous u_prev when that is unknown), where control_step holds
    its own command. The next step reads u_prev only when its own u_applied is unknown;
    a caller that may step on with an unknown input must take control_step for the
    steps before (companion.apps.replay does, by re-running them). The command part's own
    fields (eps, G_prev, D0, vc_ratio) are carried unchanged."""
    e = _estimate(s, meas, p, dt_s, oracle, u_applied)
    new = frozen_new(ControllerState, {
        "t_s": e.t_s, "x_hat": e.x_hat, "x_est": e.x_est, "P": e.P, "eps": s.eps,
        "u_prev": np.array(e.u_last), "lag": e.lag, "eff_model": e.eff_model,
        "mass_model": e.mass_kg, "v_filt": e.voltage_v, "vc_ratio": s.vc_ratio,
        "est": e.est, "mass_announced": e.mass_announced, "suspect_since": e.suspect_since,
        "t_detect": e.t_detect, "G_prev": s.G_prev, "D0": s.D0, "steps": s.steps + 1,
        "gate_run": e.gate_run, "lag_cmd": e.lag_cmd})
    return e, new

"""Nonlinear quadrotor plant, equations (1)-(3) of the paper, in the paper frame.

This is the "truth" side of the simulation: the controller never imports it.

State s (16,), float64, paper frame (x north, y west, z up; body forward-left-up):
    s[0:12]  the 12 states of `companion.core.config.STATE_NAMES`
             [x m, vx m/s, y m, vy m/s, z m, vz m/s, phi rad, p rad/s,
              theta rad, q rad/s, psi rad, r rad/s]
             (p, q, r are the Euler-angle rates phi_dot, theta_dot, psi_dot, as in (1));
    s[12:16] the actual rotor thrusts u_1..u_4 in N, the states of the motor lags (3).
Input u_c (4,): motor PWM commands, saturated to [0, pwm_max] inside the plant
    (`saturate`). Motor numbering and the wrench order are those of `companion.core.model`:
    1 rear, 2 front (clockwise), 3 left, 4 right (counter-clockwise).
Output: `measure` returns the 12 states plus Gaussian noise, NaN where not measured.
Parameters: `companion.core.config.Airframe` (Table 3 plus the assumed drag K1..K6),
    `companion.core.config.BatteryMap` (pack voltage -> effectiveness) and `Truth` (the true
    per-motor fault effectiveness l_i in [0, 1], the true total mass in kg and the true
    pack voltage in V). The plant is the only place these true values are read.

Equations:
    motor lag (3):  u_i_dot = omega_m (Km * km_scale_i * eff_batt * l_i * sat(u_ci) - u_i)
                    eff_batt = Truth.thrust_scale (a pack with physics) or
                               BatteryMap.eff(voltage) clamped to [0, 1] (the map)
    wrench (2):     [u_z, u_theta, u_phi, u_psi] = companion.core.model.mixer(af) @ [u_1..u_4]
    dynamics (1):   x''     = ((sin psi sin phi + cos psi sin theta cos phi) u_z - K1 vx) / m
                    y''     = ((sin psi sin theta cos phi - cos psi sin phi) u_z - K2 vy) / m
                    z''     = (cos theta cos phi u_z - K3 vz) / m - g
                    phi''   = (u_phi - K4 p) / Ix      (Ix with roll: PAPER-NOTES defect 7)
                    theta'' = (u_theta - K5 q) / Iy
                    psi''   = (u_psi - K6 r) / Iz

Ground (take-off scenarios): the ground is z = 0. `ground_contact` is a projection
applied after every RK4 substep, so that the derivative itself stays smooth: on the
ground with the vehicle pushed down (or moving down) it rests level on its gear.
`impact(s_before, s_after)` flags a touchdown faster than IMPACT_SPEED_M_S.

Speed: `derivative` is written with Python floats and the math module (small numpy
operations cost about a microsecond each); `advance` runs its substeps on lists and
converts to an ndarray once.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from companion.core.config import Airframe, BatteryMap, N_MOTORS, N_STATES
from companion.core.model import mixer

N_PLANT = N_STATES + N_MOTORS      # 16: the 12 states and the 4 rotor thrusts
THRUST = slice(N_STATES, N_PLANT)  # the motor-lag states in s
IMPACT_SPEED_M_S = 2.0             # touchdown faster than this is flagged by `impact`

# Indices into s (the first 12 follow companion.core.model).
_IZ, _IVZ = 4, 5


@dataclass(frozen=True, eq=False)
class Truth:
    """True plant parameters at one instant (never visible to the controller).

    fault        (4,) per-motor effectiveness l_i in [0, 1] (1 healthy, 0 failed), float64;
    mass_kg      true total mass, kg (> 0);
    voltage_v    true pack voltage, V (> 0);
    km_scale     (4,) each motor's thrust coefficient over the airframe's km_n (the
                 vehicle's own motors, sitl.sim.mismatch; ones for the nominal plant);
    thrust_scale the pack's factor on every commanded thrust, (V / v_ref)^2 of
                 sitl.sim.battery_pack; None: the airframe's map at voltage_v, clamped to
                 [0, 1] (`battery_eff`, the paper's setting).
    """
    fault: np.ndarray
    mass_kg: float
    voltage_v: float
    km_scale: tuple = (1.0,) * N_MOTORS
    thrust_scale: float | None = None

    def __post_init__(self):
        fault = np.array(self.fault, dtype=float).reshape(-1)
        if fault.shape != (N_MOTORS,):
            raise ValueError(f"Truth.fault: expected {N_MOTORS} values, got {fault.shape}")
        if not np.all((fault >= 0.0) & (fault <= 1.0)):
            raise ValueError(f"Truth.fault: effectiveness must lie in [0, 1], got {fault}")
        if not (math.isfinite(self.mass_kg) and self.mass_kg > 0.0):
            raise ValueError(f"Truth.mass_kg must be positive, got {self.mass_kg}")
        if not (math.isfinite(self.voltage_v) and self.voltage_v > 0.0):
            raise ValueError(f"Truth.voltage_v must be positive, got {self.voltage_v}")
        km = tuple(float(k) for k in self.km_scale)
        if len(km) != N_MOTORS or not all(math.isfinite(k) and k > 0.0 for k in km):
            raise ValueError(f"Truth.km_scale: expected {N_MOTORS} positive values, got {km}")
        ts = self.thrust_scale
        if ts is not None and not (math.isfinite(ts) and ts >= 0.0):
            raise ValueError(f"Truth.thrust_scale must be None or >= 0, got {ts}")
        fault.flags.writeable = False
        object.__setattr__(self, "fault", fault)
        object.__setattr__(self, "km_scale", km)
        object.__setattr__(self, "mass_kg", float(self.mass_kg))
        object.__setattr__(self, "voltage_v", float(self.voltage_v))


@dataclass(frozen=True)
class PlantConstants:
    """Airframe constants as Python floats, for the float-only derivative.

    mix: the 16 entries of companion.core.model.mixer(af), row-major (wrench order
    [u_z, u_theta, u_phi, u_psi], columns motors 1..4).
    """
    g: float            # m/s^2
    km: float           # N per unit PWM
    omega_m: float      # rad/s
    pwm_max: float      # PWM
    k_lin: tuple        # (K1, K2, K3) N.s/m
    k_rot: tuple        # (K4, K5, K6) N.m.s/rad
    inertia: tuple      # (Ix, Iy, Iz) kg.m^2
    mix: tuple          # 16 floats

    @classmethod
    def from_airframe(cls, af: Airframe) -> "PlantConstants":
        return cls(g=float(af.gravity_m_s2), km=float(af.km_n),
                   omega_m=float(af.omega_m_rad_s), pwm_max=float(af.pwm_max),
                   k_lin=tuple(float(k) for k in af.drag_lin_n_s_m),
                   k_rot=tuple(float(k) for k in af.drag_rot_n_m_s_rad),
                   inertia=(float(af.ix_kg_m2), float(af.iy_kg_m2), float(af.iz_kg_m2)),
                   mix=tuple(float(v) for v in np.asarray(mixer(af), dtype=float).ravel()))


@functools.lru_cache(maxsize=32)
def _constants(af: Airframe) -> PlantConstants:
    return PlantConstants.from_airframe(af)


# --------------------------------------------------------------------------- inputs


def saturate(u_c, af: Airframe) -> np.ndarray:
    """PWM commands clipped to the actuator range [0, pwm_max] (4,)."""
    return np.clip(np.asarray(u_c, dtype=float), 0.0, af.pwm_max)


def battery_eff(battery: BatteryMap, voltage_v: float) -> float:
    """Battery effectiveness at the true pack voltage, clamped to [0, 1]."""
    return min(max(battery.eff(voltage_v), 0.0), 1.0)


def thrust_scale(battery: BatteryMap, truth: Truth) -> float:
    """The battery's factor on every commanded thrust: the pack's own (V / v_ref)^2 when
    the truth carries one, else the airframe's map at the true voltage (`battery_eff`)."""
    if truth.thrust_scale is not None:
        return truth.thrust_scale
    return battery_eff(battery, truth.voltage_v)


def _target_list(u_c, c: PlantConstants, battery: BatteryMap, truth: Truth) -> list:
    """Steady-state thrust of each motor, Km km_scale_i eff_batt l_i sat(u_ci), in N
    (list of 4). With km_scale_i = 1 the product is the nominal Km eff_batt exactly."""
    u = [float(v) for v in u_c]
    if len(u) != N_MOTORS:
        raise ValueError(f"u_c: expected {N_MOTORS} PWM commands, got {len(u)}")
    if not all(math.isfinite(v) for v in u):
        raise ValueError(f"u_c: PWM commands must be finite, got {u}")
    eff = thrust_scale(battery, truth)
    hi = c.pwm_max
    return [c.km * k * eff * l * min(max(v, 0.0), hi)
            for k, l, v in zip(truth.km_scale, truth.fault.tolist(), u)]


# --------------------------------------------------------------------------- dynamics


def _rates(s, tgt, c: PlantConstants, inv_m: float) -> list:
    """Right-hand side of (1)-(3) on Python floats. s: 16 floats, tgt: 4 target thrusts."""
    (_x, vx, _y, vy, _z, vz, phi, p, theta, q, psi, r, t1, t2, t3, t4) = s
    m00, m01, m02, m03, m10, m11, m12, m13, m20, m21, m22, m23, m30, m31, m32, m33 = c.mix
    k1, k2, k3 = c.k_lin
    k4, k5, k6 = c.k_rot
    ix, iy, iz = c.inertia
    wm = c.omega_m
    # Wrench (2) from the actual rotor thrusts, through companion.core.model.mixer.
    u_z = m00 * t1 + m01 * t2 + m02 * t3 + m03 * t4
    u_theta = m10 * t1 + m11 * t2 + m12 * t3 + m13 * t4
    u_phi = m20 * t1 + m21 * t2 + m22 * t3 + m23 * t4
    u_psi = m30 * t1 + m31 * t2 + m32 * t3 + m33 * t4
    sphi, cphi = math.sin(phi), math.cos(phi)
    sth, cth = math.sin(theta), math.cos(theta)
    spsi, cpsi = math.sin(psi), math.cos(psi)
    return [
        vx, ((spsi * sphi + cpsi * sth * cphi) * u_z - k1 * vx) * inv_m,
        vy, ((spsi * sth * cphi - cpsi * sphi) * u_z - k2 * vy) * inv_m,
        vz, (cth * cphi * u_z - k3 * vz) * inv_m - c.g,
        p, (u_phi - k4 * p) / ix,
        q, (u_theta - k5 * q) / iy,
        r, (u_psi - k6 * r) / iz,
        wm * (tgt[0] - t1), wm * (tgt[1] - t2), wm * (tgt[2] - t3), wm * (tgt[3] - t4),
    ]


def _rk4(s, tgt, h, c, inv_m) -> list:
    """One classical RK4 step of length h on lists (input held constant)."""
    h2 = 0.5 * h
    a = _rates(s, tgt, c, inv_m)
    b = _rates([v + h2 * d for v, d in zip(s, a)], tgt, c, inv_m)
    e = _rates([v + h2 * d for v, d in zip(s, b)], tgt, c, inv_m)
    f = _rates([v + h * d for v, d in zip(s, e)], tgt, c, inv_m)
    h6 = h / 6.0
    return [v + h6 * (da + 2.0 * (db + de) + df)
            for v, da, db, de, df in zip(s, a, b, e, f)]


def _ground(s, c: PlantConstants, inv_m: float, prev=None) -> list:
    """Ground projection on a list state (see `ground_contact`); returns s if airborne."""
    if s[_IZ] > 0.0:
        return s
    s = list(s)
    phi, theta, vz = s[6], s[8], s[_IVZ]
    m = c.mix
    u_z = m[0] * s[12] + m[1] * s[13] + m[2] * s[14] + m[3] * s[15]
    az = (math.cos(theta) * math.cos(phi) * u_z - c.k_lin[2] * vz) * inv_m - c.g
    s[_IZ] = 0.0
    if vz < 0.0 or az <= 0.0:
        # Resting level on the gear: no translation, roll and pitch held at zero,
        # yaw held where it is (friction), yaw rate zero. Thrust states untouched.
        s[1] = s[3] = s[5] = 0.0          # vx, vy, vz
        s[6] = s[7] = s[8] = s[9] = 0.0   # phi, p, theta, q
        s[11] = 0.0                        # r
        if prev is not None and prev[_IZ] <= 0.0 and prev[_IVZ] == 0.0:
            # Resting through the whole substep: the RK4 stages moved x, y, psi a
            # little before the projection; a vehicle at rest does not move at all.
            s[0], s[2], s[10] = prev[0], prev[2], prev[10]
    return s


def _state_list(s) -> list:
    s = np.asarray(s, dtype=float)
    if s.shape != (N_PLANT,):
        raise ValueError(f"plant state: expected shape ({N_PLANT},), got {s.shape}")
    return s.tolist()


def derivative(s, u_c, af: Airframe, battery: BatteryMap, truth: Truth) -> np.ndarray:
    """s_dot (16,) of equations (1)-(3); u_c is saturated first. No ground contact."""
    c = _constants(af)
    return np.array(_rates(_state_list(s), _target_list(u_c, c, battery, truth), c,
                           1.0 / truth.mass_kg))


def rk4_step(s, u_c, dt, af: Airframe, battery: BatteryMap, truth: Truth) -> np.ndarray:
    """One RK4 step of length dt (s), u_c held; no ground projection (see `advance`)."""
    c = _constants(af)
    return np.array(_rk4(_state_list(s), _target_list(u_c, c, battery, truth), float(dt),
                         c, 1.0 / truth.mass_kg))


def ground_contact(s, af: Airframe, mass_kg: float, s_prev=None) -> np.ndarray:
    """Project a state onto the ground constraint z >= 0.

    Airborne (z > 0): unchanged. At or below the ground: z is set to 0; if the vehicle
    moves down (vz < 0) or the net vertical acceleration of (1) would push it down
    (thrust below weight), it rests: vx = vy = vz = 0, phi = theta = p = q = 0, r = 0,
    psi kept. Otherwise (lifting off) only z is set to 0. Thrust states are untouched.
    s_prev (optional): the state before the substep; if it was resting too, x, y and
    psi are restored from it (a resting vehicle does not creep).
    """
    c = _constants(af)
    prev = None if s_prev is None else _state_list(s_prev)
    return np.array(_ground(_state_list(s), c, 1.0 / float(mass_kg), prev))


def advance(s, u_c, dt_total, n_sub: int, af: Airframe, battery: BatteryMap,
            truth: Truth) -> np.ndarray:
    """State after dt_total seconds: n_sub RK4 steps, u_c zero-order held, truth fixed.

    `ground_contact` is applied after every substep. Use `impact(s, result)` to find
    out whether the interval ended in a hard touchdown.
    """
    if isinstance(n_sub, bool) or int(n_sub) != n_sub or n_sub < 1:
        raise ValueError(f"n_sub must be a positive integer, got {n_sub!r}")
    dt_total = float(dt_total)
    if not (math.isfinite(dt_total) and dt_total > 0.0):
        raise ValueError(f"dt_total must be positive, got {dt_total}")
    c = _constants(af)
    tgt = _target_list(u_c, c, battery, truth)
    inv_m = 1.0 / truth.mass_kg
    h = dt_total / int(n_sub)
    x = _state_list(s)
    for _ in range(int(n_sub)):
        x_next = _rk4(x, tgt, h, c, inv_m)
        if x_next[_IZ] <= 0.0:
            x_next = _ground(x_next, c, inv_m, x)
        x = x_next
    return np.array(x)


def on_ground(s) -> bool:
    """True when the state rests on the ground (z = 0 and vz = 0)."""
    return float(s[_IZ]) <= 0.0 and float(s[_IVZ]) == 0.0


def impact(s_before, s_after, speed_m_s: float = IMPACT_SPEED_M_S) -> bool:
    """True when an interval ended in a touchdown faster than speed_m_s.

    s_before, s_after: the states at the start and end of one `advance` call (keep the
    interval short, e.g. one control period: the sink rate at contact is taken as the
    vz of s_before). A touchdown is: airborne before (z > 0), resting after.
    """
    return (float(s_before[_IZ]) > 0.0 and on_ground(s_after)
            and float(s_before[_IVZ]) < -float(speed_m_s))


# --------------------------------------------------------------------------- trim


def hover_pwm(af: Airframe, battery: BatteryMap, truth: Truth) -> np.ndarray:
    """Per-motor PWM (4,) that holds hover: thrust m g / 4 on every motor.

    Hover needs equal thrusts (the mixer is invertible and the torques must vanish),
    so a weaker motor needs a larger command: u_ci = m g / (4 Km eff_batt l_i).
    Raises ValueError when some motor cannot deliver it within [0, pwm_max].
    """
    c = _constants(af)
    thrust = truth.mass_kg * c.g / N_MOTORS
    eff = c.km * np.asarray(truth.km_scale) * thrust_scale(battery, truth) * truth.fault
    if np.any(eff <= 0.0):
        raise ValueError(f"no hover trim: motor effectiveness {eff / c.km} has a zero")
    pwm = thrust / eff
    if np.any(pwm > c.pwm_max):
        raise ValueError(f"no hover trim within [0, {c.pwm_max}]: needs PWM {pwm}")
    return pwm


def hover_state(af: Airframe, battery: BatteryMap, truth: Truth,
                pos_m=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Trim state (16,): at pos_m (paper frame, m), at rest, level, yaw 0, each rotor
    thrust at m g / 4 (independent of faults and battery: the PWM differs, see
    `hover_pwm`)."""
    pos = np.asarray(pos_m, dtype=float)
    if pos.shape != (3,):
        raise ValueError(f"pos_m: expected 3 values, got {pos.shape}")
    s = np.zeros(N_PLANT)
    s[0], s[2], s[4] = pos
    s[THRUST] = truth.mass_kg * af.gravity_m_s2 / N_MOTORS
    return s


# --------------------------------------------------------------------------- sensors


def measure(s, rng: np.random.Generator, noise_std, measured_idx) -> np.ndarray:
    """Measurement (12,): the 12 states plus N(0, noise_std**2), NaN where not measured.

    noise_std: (12,) standard deviations in the state units (the paper: covariance 1e-4,
    std 0.01). measured_idx: indices into the 12 states. Noise is drawn for all 12
    states every call, so the random stream does not depend on which are measured.
    """
    if not isinstance(rng, np.random.Generator):
        raise TypeError("measure needs an explicit numpy.random.Generator")
    std = np.asarray(noise_std, dtype=float)
    if std.shape != (N_STATES,) or np.any(std < 0.0):
        raise ValueError(f"noise_std: expected {N_STATES} non-negative values, got {std}")
    x = np.asarray(s, dtype=float)[:N_STATES] + std * rng.standard_normal(N_STATES)
    mask = np.zeros(N_STATES, dtype=bool)
    mask[np.asarray(measured_idx, dtype=int)] = True
    x[~mask] = np.nan
    return x

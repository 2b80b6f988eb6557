"""Design model of the paper, equations (4)-(11), in the paper frame.

State x (12), paper frame (x north, y west, z up; body forward-left-up):
    [x m, vx m/s, y m, vy m/s, z m, vz m/s, phi rad, p rad/s, theta rad, q rad/s,
     psi rad, r rad/s]
Input u (4): motor PWM commands u_c1..u_c4 in [0, pwm_max]. The synthesis works in the
scaled input v = u / pwm_max in [0, 1] (PAPER-NOTES defect 9); `scaled=True` selects it.
Augmented state x_a (16) = [integrals of (y_ref - [x, y, z, psi]) ; x], equation (10).

Motor numbering, fixed here and nowhere else (PAPER-NOTES defect 4, worked out in the
paper frame): motor 1 rear, motor 2 front (the pitch pair, spinning clockwise), motor 3
left, motor 4 right (the roll pair, counter-clockwise). From (2):
    u_z = u1 + u2 + u3 + u4,  u_theta = L (u1 - u2),  u_phi = L (u3 - u4),
    u_psi = Cm (u1 + u2 - u3 - u4)
so more thrust on motor 2 gives theta_ddot < 0: the nose goes up.

Wrench order used throughout: [u_z N, u_theta N.m, u_phi N.m, u_psi N.m].
"""
from __future__ import annotations

import math

import numpy as np

from .config import Airframe, N_MOTORS, N_STATES

try:
    # The gufunc behind np.linalg.solve: the same LAPACK gesv call without the wrapper's
    # per-call checks (about 3 us of a 4x4 solve). Private to numpy, hence the fallback.
    from numpy.linalg import _umath_linalg as _la
    _SOLVE1 = _la.solve1
except (ImportError, AttributeError):     # pragma: no cover - other numpy layouts
    _SOLVE1 = None

N_INTEGRALS = 4
N_AUG = N_INTEGRALS + N_STATES
# Indices into the 12-state vector.
IX, IVX, IY, IVY, IZ, IVZ, IPHI, IP, ITHETA, IQ, IPSI, IR = range(N_STATES)
TRACKED = (IX, IY, IZ, IPSI)        # S_r C: the outputs with integral action
DYNAMIC_ROWS = (IVZ, IQ, IP, IR)    # rows of B that carry the input, in wrench order

def mixer(af: Airframe) -> np.ndarray:
    """Mix (4x4): wrench [u_z, u_theta, u_phi, u_psi] = Mix @ thrusts_n, equation (2)."""
    L, cm = af.arm_m, af.cm_m
    return np.array([[1.0, 1.0, 1.0, 1.0],
                     [L, -L, 0.0, 0.0],
                     [0.0, 0.0, L, -L],
                     [cm, cm, -cm, -cm]])


def wrench_to_accel(af: Airframe, mass_kg: float) -> np.ndarray:
    """Diagonal map from the wrench to [vz_dot, q_dot, p_dot, r_dot] (Ix for roll, (1))."""
    return np.diag([1.0 / mass_kg, 1.0 / af.iy_kg_m2, 1.0 / af.ix_kg_m2, 1.0 / af.iz_kg_m2])


def state_matrix(af: Airframe) -> np.ndarray:
    """A of (7): kinematic chains and the small-angle coupling x_ddot = g theta, y_ddot = -g phi."""
    g = af.gravity_m_s2
    A = np.zeros((N_STATES, N_STATES))
    for pos, vel in ((IX, IVX), (IY, IVY), (IZ, IVZ), (IPHI, IP), (ITHETA, IQ), (IPSI, IR)):
        A[pos, vel] = 1.0
    A[IVX, ITHETA] = g
    A[IVY, IPHI] = -g
    return A


def input_matrix(af: Airframe, mass_kg: float, eff=1.0, *, scaled: bool = False) -> np.ndarray:
    """B(delta) L_f of (7) and (13): 12x4, for total mass and per-motor effectiveness."""
    eff = np.broadcast_to(np.asarray(eff, dtype=float), (N_MOTORS,))
    B = np.zeros((N_STATES, N_MOTORS))
    B[list(DYNAMIC_ROWS), :] = wrench_to_accel(af, mass_kg) @ mixer(af) * af.km_n * eff
    return B * af.pwm_max if scaled else B


def input_rows(af: Airframe, mass_kg: float, eff=1.0) -> np.ndarray:
    """The rows DYNAMIC_ROWS of `input_matrix` (4x4, unscaled), equal to them bit for bit:
    diag(1/m, 1/Iy, 1/Ix, 1/Iz) Mix is formed as the row scaling it is (the matrix product
    with a diagonal has a single non-zero term per entry), then times Km and eff."""
    b = np.array([[1.0 / mass_kg], [1.0 / af.iy_kg_m2], [1.0 / af.ix_kg_m2],
                  [1.0 / af.iz_kg_m2]])
    return b * mixer(af) * af.km_n * np.asarray(eff, dtype=float)


def solve_list(a: np.ndarray, b: np.ndarray) -> list[float]:
    """np.linalg.solve(a, b).tolist() for a float64 (n, n) matrix and (n,) vector, through
    the same LAPACK call. A result that is not finite (a singular or non-finite system) is
    recomputed by np.linalg.solve itself, so that it raises or returns exactly as it does."""
    if _SOLVE1 is not None:
        x = _SOLVE1(a, b, signature="dd->d").tolist()
        if all(map(math.isfinite, x)):
            return x
    return np.linalg.solve(a, b).tolist()


def frozen_new(cls, fields: dict):
    """cls(**fields) for a frozen dataclass without defaults or __post_init__, made by
    taking `fields` (a new dict, not used afterwards) as the instance dict: the generated
    __init__ sets each field through object.__setattr__, most of the cost of the step's
    three records. Every field must be given (tests/test_plain_vs_fast.py checks the
    records against cls(**fields))."""
    obj = _new_object(cls)
    _set_attribute(obj, "__dict__", fields)
    return obj


_new_object = object.__new__
_set_attribute = object.__setattr__


def gravity_vector() -> np.ndarray:
    """G of (7): the disturbance g enters as -1 on the vz row."""
    G = np.zeros((N_STATES, 1))
    G[IVZ, 0] = -1.0
    return G


def tracking_matrix() -> np.ndarray:
    """S_r C (4x12): picks x, y, z, psi."""
    S = np.zeros((N_INTEGRALS, N_STATES))
    for i, k in enumerate(TRACKED):
        S[i, k] = 1.0
    return S


def augmented(af: Airframe, mass_kg: float, eff=1.0, *, scaled: bool = True):
    """(A_a, B_a, G_a) of (11) for x_a = [eps; x] with eps_dot = y_ref - S_r C x.

    G_a maps the exogenous input omega_a = [g; y_ref] (5).
    """
    A = state_matrix(af)
    S = tracking_matrix()
    Aa = np.zeros((N_AUG, N_AUG))
    Aa[:N_INTEGRALS, N_INTEGRALS:] = -S
    Aa[N_INTEGRALS:, N_INTEGRALS:] = A
    Ba = np.zeros((N_AUG, N_MOTORS))
    Ba[N_INTEGRALS:, :] = input_matrix(af, mass_kg, eff, scaled=scaled)
    Ga = np.zeros((N_AUG, 1 + N_INTEGRALS))
    Ga[:N_INTEGRALS, 1:] = np.eye(N_INTEGRALS)
    Ga[N_INTEGRALS:, :1] = gravity_vector()
    return Aa, Ba, Ga



N_ROTOR = N_MOTORS          # rotor states of the design model with the motor lag


def augmented_lag(af: Airframe, mass_kg: float, eff=1.0, *, scaled: bool = True):
    """(A, B, G) of the design model with the motor lag (3) between the command and
    the rotors: x_r = [x_a; r] (20 states), r = Mix T the rotors' lagged commands T
    (scaled units, T_dot = omega_m (v - T)) in the mixer's wrench channels
    (thrust, pitch, roll, yaw sums), so that with equal effectiveness each channel's
    rotor state couples only to that channel:
        x_a_dot = A_a x_a + B_a Mix^-1 r + G_a omega_a,   r_dot = -omega_m r + omega_m Mix v.
    A gain on x_r acts as v = K[:, :16] x_a + (K[:, 16:] Mix) T: `rotor_gain` gives
    the motor-space part."""
    Aa, Ba, Ga = augmented(af, mass_kg, eff, scaled=scaled)
    mix = mixer(af)
    n, m, w = N_AUG, N_ROTOR, Ga.shape[1]
    A = np.zeros((n + m, n + m))
    A[:n, :n] = Aa
    A[:n, n:] = Ba @ np.linalg.inv(mix)
    A[n:, n:] = -af.omega_m_rad_s * np.eye(m)
    B = np.zeros((n + m, N_MOTORS))
    B[n:, :] = af.omega_m_rad_s * mix
    G = np.zeros((n + m, w))
    G[:n] = Ga
    return A, B, G


def rotor_gain(af: Airframe, K_design: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(K on x_a (4, 16), K_rotor on the rotors' commands T (4, 4)) of a gain on the
    state of `augmented_lag`: v = K x_a + K_rotor T with K_rotor = K_design[:, 16:] Mix
    (a gain on x_a alone: (K, None))."""
    K_design = np.asarray(K_design, dtype=float)
    if K_design.shape[1] == N_AUG:
        return K_design, None
    return K_design[:, :N_AUG], K_design[:, N_AUG:] @ mixer(af)


def design_gain(af: Airframe, K: np.ndarray, K_rotor: np.ndarray | None) -> np.ndarray:
    """The gain on the design state: K (on x_a) alone, or with K_rotor (on the rotors'
    commands) [K, K_rotor Mix^-1] on the state of `augmented_lag` (rotor_gain's inverse)."""
    K = np.asarray(K, dtype=float)
    if K_rotor is None:
        return K
    return np.hstack([K, np.asarray(K_rotor, dtype=float) @ np.linalg.inv(mixer(af))])

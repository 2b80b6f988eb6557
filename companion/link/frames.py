"""Frame conversions between MAVLink (NED / FRD) and the paper frame (NWU / FLU).

The one place frames are converted (PAPER-NOTES section 7). Pure functions.

MAVLink: position and velocity in NED (x north, y east, z down), in m and m/s;
attitude as ZYX Euler angles roll, pitch, yaw of the FRD body (forward-right-down)
relative to NED, in rad; rates in rad/s.
Paper: earth frame x north, y west, z up; body forward-left-up; ZYX Euler angles
phi, theta, psi (the rotation in (1) is Rz(psi) Ry(theta) Rx(phi)).

Both frame pairs differ by the same rotation of pi about the x (north / forward) axis,
D = diag(1, -1, -1). Conjugating the ZYX rotation by D flips the signs of the y and z
angles, so:
    x_p = x_N,     y_p = -y_E,        z_p = -z_D         (positions, velocities)
    phi_p = phi,   theta_p = -theta,  psi_p = -psi        (attitude; yaw wrapped to [-pi, pi))
    and the same signs for the rates.
These are exact for positions, velocities and Euler angles. For rates they are exact
component by component both for Euler-angle rates and for body rates (D maps FRD body
rates to FLU body rates). The paper's state holds Euler-angle rates, which equal the
body rates only near hover; `euler_rates_from_body_rates` / `body_rates_from_euler_rates`
do the exact kinematic conversion when it matters (MAVLink ATTITUDE reports body rates).

Inputs of the vector functions may be (3,) or (..., 3); angles may be floats or arrays.
NaN passes through unchanged (unmeasured components).
"""
from __future__ import annotations

import numpy as np

from companion.core.angles import wrap_pi
from companion.core.config import N_STATES

_D = np.array([1.0, -1.0, -1.0])   # diag of the NED <-> NWU (and FRD <-> FLU) rotation
_F64 = np.dtype(np.float64)


def _vec3(v, name: str) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    if v.shape[-1:] != (3,):
        raise ValueError(f"{name}: expected shape (..., 3), got {v.shape}")
    return v


def _out(a):
    a = np.asarray(a, dtype=float)
    return float(a) if a.ndim == 0 else a


def _neg(a):
    return _out(-np.asarray(a, dtype=float))


# --------------------------------------------------------------------------- earth frame


def ned_to_paper_pos(pos_ned_m) -> np.ndarray:
    """[north, east, down] m -> paper [x, y, z] m = [north, -east, -down]."""
    return _vec3(pos_ned_m, "pos_ned_m") * _D


def ned_to_paper_vel(vel_ned_m_s) -> np.ndarray:
    """[v_N, v_E, v_D] m/s -> paper [vx, vy, vz] m/s = [v_N, -v_E, -v_D]."""
    return _vec3(vel_ned_m_s, "vel_ned_m_s") * _D


def paper_to_ned_pos(pos_paper_m) -> np.ndarray:
    """Paper [x, y, z] m -> [north, east, down] m (inverse of ned_to_paper_pos)."""
    return _vec3(pos_paper_m, "pos_paper_m") * _D


def paper_to_ned_vel(vel_paper_m_s) -> np.ndarray:
    """Paper [vx, vy, vz] m/s -> [v_N, v_E, v_D] m/s (inverse of ned_to_paper_vel)."""
    return _vec3(vel_paper_m_s, "vel_paper_m_s") * _D


# --------------------------------------------------------------------------- body frame


def frd_to_paper_att(roll_rad, pitch_rad, yaw_rad):
    """FRD/NED ZYX angles (rad) -> paper (phi, theta, psi) = (roll, -pitch, -yaw), psi
    wrapped to [-pi, pi) (companion.core.angles)."""
    return _out(roll_rad), _neg(pitch_rad), wrap_pi(_neg(yaw_rad))


def paper_to_frd_att(phi_rad, theta_rad, psi_rad):
    """Paper (phi, theta, psi) rad -> FRD (roll, pitch, yaw) = (phi, -theta, -psi), yaw
    wrapped to [-pi, pi) (companion.core.angles)."""
    return _out(phi_rad), _neg(theta_rad), wrap_pi(_neg(psi_rad))


def frd_to_paper_rates(roll_rate_rad_s, pitch_rate_rad_s, yaw_rate_rad_s):
    """FRD rates (rad/s) -> paper (p, q, r) = (roll rate, -pitch rate, -yaw rate)."""
    return _out(roll_rate_rad_s), _neg(pitch_rate_rad_s), _neg(yaw_rate_rad_s)


def paper_to_frd_rates(p_rad_s, q_rad_s, r_rad_s):
    """Paper (p, q, r) rad/s -> FRD rates (p, -q, -r) (inverse of frd_to_paper_rates)."""
    return _out(p_rad_s), _neg(q_rad_s), _neg(r_rad_s)


def euler_rates_from_body_rates(att_rad, body_rates_rad_s) -> np.ndarray:
    """ZYX Euler-angle rates (phi_dot, theta_dot, psi_dot) from body rates (p, q, r).

    Frame-agnostic (FRD angles with FRD rates, or paper angles with FLU rates):
        phi_dot   = p + (q sin phi + r cos phi) tan theta
        theta_dot = q cos phi - r sin phi
        psi_dot   = (q sin phi + r cos phi) / cos theta       (singular at theta = +-pi/2)
    """
    att = _vec3(att_rad, "att_rad")
    w = _vec3(body_rates_rad_s, "body_rates_rad_s")
    phi, theta = att[..., 0], att[..., 1]
    p, q, r = w[..., 0], w[..., 1], w[..., 2]
    sphi, cphi, cth = np.sin(phi), np.cos(phi), np.cos(theta)
    a = q * sphi + r * cphi
    return np.stack([p + a * np.sin(theta) / cth, q * cphi - r * sphi, a / cth], axis=-1)


def body_rates_from_euler_rates(att_rad, euler_rates_rad_s) -> np.ndarray:
    """Body rates (p, q, r) from ZYX Euler-angle rates; inverse of the function above:
        p = phi_dot - psi_dot sin theta
        q = theta_dot cos phi + psi_dot cos theta sin phi
        r = -theta_dot sin phi + psi_dot cos theta cos phi
    """
    att = _vec3(att_rad, "att_rad")
    e = _vec3(euler_rates_rad_s, "euler_rates_rad_s")
    phi, theta = att[..., 0], att[..., 1]
    dphi, dth, dpsi = e[..., 0], e[..., 1], e[..., 2]
    sphi, cphi, sth, cth = np.sin(phi), np.cos(phi), np.sin(theta), np.cos(theta)
    return np.stack([dphi - dpsi * sth,
                     dth * cphi + dpsi * cth * sphi,
                     -dth * sphi + dpsi * cth * cphi], axis=-1)


# --------------------------------------------------------------------------- whole state


def paper_state_from_ned(pos_ned_m, vel_ned_m_s, att_frd_rad, rates_frd_rad_s) -> np.ndarray:
    """Paper state (12,) in companion.core.config.STATE_NAMES order from NED/FRD quantities.

    pos_ned_m, vel_ned_m_s: (3,) NED; att_frd_rad: (roll, pitch, yaw); rates_frd_rad_s:
    (roll, pitch, yaw) rates, mapped with the signs of `frd_to_paper_rates`.
    Four float64 arrays of shape (3,) (what the telemetry assembler passes, at every
    sample) take a path on Python floats: the signs are exact negations, so the result
    is that of the array path bit for bit (tests/test_frames.py).
    """
    if (type(pos_ned_m) is np.ndarray and type(vel_ned_m_s) is np.ndarray
            and type(att_frd_rad) is np.ndarray and type(rates_frd_rad_s) is np.ndarray
            and pos_ned_m.shape == vel_ned_m_s.shape == att_frd_rad.shape
            == rates_frd_rad_s.shape == (3,)
            and pos_ned_m.dtype == vel_ned_m_s.dtype == att_frd_rad.dtype
            == rates_frd_rad_s.dtype == _F64):
        return paper_state_from_ned_floats(*pos_ned_m.tolist(), *vel_ned_m_s.tolist(),
                                           *att_frd_rad.tolist(), *rates_frd_rad_s.tolist())
    pos = ned_to_paper_pos(pos_ned_m)
    vel = ned_to_paper_vel(vel_ned_m_s)
    att = _vec3(att_frd_rad, "att_frd_rad")
    rates = _vec3(rates_frd_rad_s, "rates_frd_rad_s")
    if pos.shape != (3,) or vel.shape != (3,) or att.shape != (3,) or rates.shape != (3,):
        raise ValueError("paper_state_from_ned: every argument must have shape (3,)")
    phi, theta, psi = frd_to_paper_att(*att)
    p, q, r = frd_to_paper_rates(*rates)
    x = np.empty(N_STATES)
    x[0::2] = [pos[0], pos[1], pos[2], phi, theta, psi]
    x[1::2] = [vel[0], vel[1], vel[2], p, q, r]
    return x


def paper_state_from_ned_floats(n_m: float, e_m: float, d_m: float, vn_m_s: float,
                                ve_m_s: float, vd_m_s: float, roll_rad: float,
                                pitch_rad: float, yaw_rad: float, roll_rate_rad_s: float,
                                pitch_rate_rad_s: float, yaw_rate_rad_s: float) -> np.ndarray:
    """`paper_state_from_ned` of twelve Python floats (NED position and velocity, FRD
    attitude and rates), bit for bit: the signs are exact negations and the yaw wrap is
    `wrap_pi`'s float path. For a caller that holds the wire values as floats (the
    telemetry assembler), without building four arrays first."""
    return np.fromiter((n_m, vn_m_s, -e_m, -ve_m_s, -d_m, -vd_m_s, roll_rad, roll_rate_rad_s,
                        -pitch_rad, -pitch_rate_rad_s, wrap_pi(-yaw_rad),
                        -yaw_rate_rad_s), _F64, N_STATES)


def ned_from_paper_state(x12):
    """Inverse of paper_state_from_ned: (pos_ned_m, vel_ned_m_s, att_frd_rad,
    rates_frd_rad_s), each (3,)."""
    x = np.asarray(x12, dtype=float)
    if x.shape != (N_STATES,):
        raise ValueError(f"ned_from_paper_state: expected shape ({N_STATES},), got {x.shape}")
    pos = paper_to_ned_pos(x[[0, 2, 4]])
    vel = paper_to_ned_vel(x[[1, 3, 5]])
    att = np.array(paper_to_frd_att(x[6], x[8], x[10]))
    rates = np.array(paper_to_frd_rates(x[7], x[9], x[11]))
    return pos, vel, att, rates


def ned_from_paper_state_floats(x12) -> tuple:
    """`ned_from_paper_state` of 12 Python floats, as its four arrays' `tolist()` (tuples
    here), bit for bit, on floats: the same products by the signs of D for position and
    velocity (x * 1.0, x * -1.0: a NaN keeps its sign, as in numpy's multiply), the same
    negations for attitude and rates, the yaw wrap by `wrap_pi` (its float path)
    (tests/test_frames.py)."""
    x0, x1, x2, x3, x4, x5, x6, x7, x8, x9, x10, x11 = x12
    return ((x0 * 1.0, x2 * -1.0, x4 * -1.0), (x1 * 1.0, x3 * -1.0, x5 * -1.0),
            (x6, -x8, wrap_pi(-x10)), (x7, -x9, -x11))

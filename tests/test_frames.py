"""Frame conversions (companion.link.frames): round trips, exactness of the sign rule, and
the physical sign pin against the plant (PAPER-NOTES section 7)."""
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.link import frames
from companion.core.config import load_airframe
from sitl.sim import plant

CFG = load_airframe()
AF, BAT = CFG.airframe, CFG.battery
HEALTHY = plant.Truth(fault=np.ones(4), mass_kg=1.4, voltage_v=12.5)

finite = st.floats(-1e3, 1e3, allow_nan=False)
vec3 = st.tuples(finite, finite, finite).map(np.array)
roll = st.floats(-math.pi, math.pi)
pitch = st.floats(-1.5, 1.5)
yaw = st.floats(-10.0, 10.0)
rate = st.floats(-20.0, 20.0)


def angle_diff(a, b):
    return abs(math.remainder(a - b, 2 * math.pi))


def rot_zyx(phi, theta, psi):
    """Rz(psi) Ry(theta) Rx(phi), the rotation of (1) (body to earth)."""
    c, s = math.cos, math.sin
    rz = np.array([[c(psi), -s(psi), 0], [s(psi), c(psi), 0], [0, 0, 1]])
    ry = np.array([[c(theta), 0, s(theta)], [0, 1, 0], [-s(theta), 0, c(theta)]])
    rx = np.array([[1, 0, 0], [0, c(phi), -s(phi)], [0, s(phi), c(phi)]])
    return rz @ ry @ rx


# --------------------------------------------------------------------------- round trips


@given(vec3)
def test_position_and_velocity_round_trip(v):
    np.testing.assert_array_equal(frames.paper_to_ned_pos(frames.ned_to_paper_pos(v)), v)
    np.testing.assert_array_equal(frames.paper_to_ned_vel(frames.ned_to_paper_vel(v)), v)


@given(roll, pitch, yaw)
def test_attitude_round_trip(r, p, y):
    back = frames.paper_to_frd_att(*frames.frd_to_paper_att(r, p, y))
    assert back[0] == r and back[1] == p
    assert angle_diff(back[2], y) < 1e-12
    assert -math.pi <= back[2] < math.pi            # core.angles.wrap_pi: [-pi, pi)


@given(rate, rate, rate)
def test_rates_round_trip(p, q, r):
    assert frames.paper_to_frd_rates(*frames.frd_to_paper_rates(p, q, r)) == (p, q, r)


@given(vec3, vec3, roll, pitch, yaw, rate, rate, rate)
def test_whole_state_round_trip(pos, vel, r, p, y, wr, wp, wy):
    x = frames.paper_state_from_ned(pos, vel, (r, p, y), (wr, wp, wy))
    assert x.shape == (12,)
    pos2, vel2, att2, rates2 = frames.ned_from_paper_state(x)
    np.testing.assert_array_equal(pos2, pos)
    np.testing.assert_array_equal(vel2, vel)
    np.testing.assert_array_equal(att2[:2], [r, p])
    assert angle_diff(att2[2], y) < 1e-12
    np.testing.assert_array_equal(rates2, [wr, wp, wy])


@given(roll, pitch, yaw, rate, rate, rate)
def test_body_euler_rate_round_trip(r, p, y, wx, wy, wz):
    att, w = np.array([r, p, y]), np.array([wx, wy, wz])
    e = frames.euler_rates_from_body_rates(att, w)
    np.testing.assert_allclose(frames.body_rates_from_euler_rates(att, e), w, atol=1e-9)


def test_frames_wrap_the_yaw_into_the_one_convention():
    # frames takes its wrap from companion.core.angles: [-pi, pi), -pi kept, +pi to -pi.
    from companion.core import angles
    assert frames.wrap_pi is angles.wrap_pi
    assert frames.frd_to_paper_att(0.0, 0.0, -math.pi)[2] == -math.pi     # psi = +pi
    assert frames.frd_to_paper_att(0.0, 0.0, math.pi)[2] == -math.pi      # psi = -pi
    assert frames.paper_to_frd_att(0.0, 0.0, 3 * math.pi / 2)[2] == pytest.approx(math.pi / 2)


def test_state_order_follows_state_names():
    x = frames.paper_state_from_ned([1.0, 2.0, 3.0], [4.0, 5.0, 6.0], (0.1, 0.2, 0.3),
                                    (0.4, 0.5, 0.6))
    np.testing.assert_allclose(x, [1, 4, -2, -5, -3, -6, 0.1, 0.4, -0.2, -0.5, -0.3, -0.6])


# --------------------------------------------------------------------------- exactness


@settings(max_examples=50)
@given(roll, pitch, yaw)
def test_sign_rule_is_the_conjugation_by_diag_1_m1_m1(r, p, y):
    # R_paper (FLU -> NWU) must equal D R_ned (FRD -> NED) D for D = diag(1, -1, -1).
    D = np.diag([1.0, -1.0, -1.0])
    phi, theta, psi = frames.frd_to_paper_att(r, p, y)
    np.testing.assert_allclose(rot_zyx(phi, theta, psi), D @ rot_zyx(r, p, y) @ D,
                               atol=1e-12)


@settings(max_examples=50)
@given(roll, pitch, yaw, rate, rate, rate)
def test_euler_rate_conversion_commutes_with_the_frame_change(r, p, y, wx, wy, wz):
    # Converting body rates to Euler rates in FRD and then flipping signs equals
    # flipping first (FRD -> FLU body rates, FRD -> paper angles) and converting.
    e_frd = frames.euler_rates_from_body_rates([r, p, y], [wx, wy, wz])
    e_paper_a = np.array(frames.frd_to_paper_rates(*e_frd))
    att_p = frames.frd_to_paper_att(r, p, y)
    w_flu = frames.frd_to_paper_rates(wx, wy, wz)
    e_paper_b = frames.euler_rates_from_body_rates(att_p, w_flu)
    np.testing.assert_allclose(e_paper_a, e_paper_b, atol=1e-9)


# --------------------------------------------------------------------------- physical pin


def _fly_from_ned_attitude(att_frd, t_s=0.5):
    """Hover thrust, attitude given in FRD; the plant's velocity after t_s, in NED."""
    x12 = frames.paper_state_from_ned([0.0, 0.0, -5.0], [0.0, 0.0, 0.0], att_frd,
                                      (0.0, 0.0, 0.0))
    s = plant.hover_state(AF, BAT, HEALTHY)
    s[:12] = x12
    u = plant.hover_pwm(AF, BAT, HEALTHY)
    s1 = plant.advance(s, u, t_s, 500, AF, BAT, HEALTHY)
    _, vel_ned, _, _ = frames.ned_from_paper_state(s1[:12])
    return vel_ned


def test_positive_frd_roll_accelerates_east():
    v_n, v_e, _ = _fly_from_ned_attitude((0.1, 0.0, 0.0))
    assert v_e > 0.1 and abs(v_n) < 1e-6


def test_positive_frd_pitch_nose_up_accelerates_south():
    v_n, v_e, _ = _fly_from_ned_attitude((0.0, 0.1, 0.0))
    assert v_n < -0.1 and abs(v_e) < 1e-6


def test_frd_roll_with_heading_east_accelerates_south():
    # Heading east (FRD yaw +pi/2), right side down: the vehicle slides to its right,
    # which is south.
    v_n, v_e, _ = _fly_from_ned_attitude((0.1, 0.0, math.pi / 2))
    assert v_n < -0.1 and abs(v_e) < 1e-6


# --------------------------------------------------------------------------- the fast path

any_float = st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                      st.sampled_from([0.0, -0.0, math.pi, -math.pi, 2 * math.pi,
                                       -2 * math.pi, 1e-300, -1e-300, 3 * math.pi]))
any_vec3 = st.tuples(any_float, any_float, any_float).map(np.array)


def _array_path(pos, vel, att, rates):
    """paper_state_from_ned's general path (taken for inputs that are not four float64
    (3,) arrays): here through lists."""
    return frames.paper_state_from_ned(list(pos), list(vel), list(att), list(rates))


@settings(max_examples=400)
@given(any_vec3, any_vec3, any_vec3, any_vec3)
def test_fast_whole_state_is_the_array_path_bit_for_bit(pos, vel, att, rates):
    # Given any floats (NaN, infinities, signed zeros, multiples of pi), when the
    # assembler's input (four float64 arrays) takes the float path, then every element
    # has the bits of the numpy path's, wrap_pi included.
    with np.errstate(invalid="ignore"):
        fast = frames.paper_state_from_ned(pos, vel, att, rates)
        ref = _array_path(pos, vel, att, rates)
    floats = frames.paper_state_from_ned_floats(*pos.tolist(), *vel.tolist(), *att.tolist(),
                                                *rates.tolist())
    assert fast.tobytes() == floats.tobytes()
    assert fast.dtype == ref.dtype and fast.shape == ref.shape == (12,)
    assert fast.tobytes() == ref.tobytes() or all(
        (a != a and b != b) or np.float64(a).tobytes() == np.float64(b).tobytes()
        for a, b in zip(fast.tolist(), ref.tolist()))


@settings(max_examples=400)
@given(st.lists(any_float, min_size=12, max_size=12))
def test_fast_inverse_is_ned_from_paper_state_bit_for_bit(x):
    # Given any 12 floats, when the SITL log's reader takes the float path, then each
    # value has the bits of ned_from_paper_state's arrays (NaN signs included: the
    # products by D's signs, the negations and the yaw wrap are the same operations).
    with np.errstate(invalid="ignore"):
        ref = [a.tolist() for a in frames.ned_from_paper_state(np.array(x))]
    got = frames.ned_from_paper_state_floats(x)
    assert [len(v) for v in got] == [3, 3, 3, 3]
    for g, r in zip(got, ref):
        assert all(type(a) is float for a in g)
        assert np.array(g).tobytes() == np.array(r).tobytes()

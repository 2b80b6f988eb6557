"""companion.core.angles.wrap_pi, the one angle wrap: [-pi, pi), floats and arrays alike.

Given any float (NaN, infinities, signed zeros, multiples of pi, the neighbours of -pi),
when it is wrapped as a float and inside an array, then both give the same bits, the
result lies in [-pi, pi) and differs from the input by a multiple of 2 pi.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from companion.core.angles import wrap_pi

EDGES = [math.pi, -math.pi, np.nextafter(math.pi, 0.0), np.nextafter(-math.pi, -4.0),
         np.nextafter(-math.pi, 0.0), 3 * math.pi, -3 * math.pi, 0.0, -0.0, -1e-300, 1e-300,
         2 * math.pi, -2 * math.pi, 7.0, -7.0, 1e16, -1e16]


def test_the_interval_is_half_open_at_minus_pi():
    assert wrap_pi(-math.pi) == -math.pi
    assert wrap_pi(math.pi) == -math.pi
    assert wrap_pi(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    assert wrap_pi(-3 * math.pi / 2) == pytest.approx(math.pi / 2)
    w = wrap_pi(np.array(EDGES))
    assert np.all((w >= -math.pi) & (w < math.pi))
    assert math.isnan(wrap_pi(float("nan")))
    assert math.isnan(wrap_pi(math.inf)) and math.isnan(wrap_pi(-math.inf))


def test_types_follow_the_input():
    assert type(wrap_pi(1.0)) is float and type(wrap_pi(1)) is float
    assert type(wrap_pi(np.float64(1.0))) is float
    assert wrap_pi(np.zeros((2, 3))).shape == (2, 3)


def test_the_wrap_is_the_control_laws_form_inside_the_range():
    # The form the yaw error always had, (a + pi) mod 2 pi - pi, bit for bit, so the
    # step's results are unchanged by the move to one wrap.
    rng = np.random.default_rng(12)
    for a in rng.uniform(-20.0, 20.0, 2000).tolist():
        assert wrap_pi(a) == (a + math.pi) % (2.0 * math.pi) - math.pi or \
            (a + math.pi) % (2.0 * math.pi) - math.pi >= math.pi


any_float = st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                      st.sampled_from([float(e) for e in EDGES]),
                      st.integers(-40, 40).map(lambda k: k * math.pi))


@settings(max_examples=500)
@given(any_float)
def test_float_and_array_paths_agree_bit_for_bit(a):
    with np.errstate(invalid="ignore"):
        arr = wrap_pi(np.array([a]))[0]
        zero_d = wrap_pi(np.float64(a))
    got = wrap_pi(a)
    for ref in (arr, zero_d):
        assert (got != got and ref != ref) or \
            np.float64(got).tobytes() == np.float64(ref).tobytes()
    if math.isfinite(a):
        assert -math.pi <= got < math.pi
        if abs(a) < 1e6:                      # a multiple of 2 pi away, to rounding
            k = (a - got) / (2.0 * math.pi)
            assert abs(k - round(k)) < 1e-6

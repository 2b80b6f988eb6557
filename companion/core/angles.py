"""The one angle wrap of the project.

    wrap_pi(a) -> a + 2 pi k in [-pi, pi)   (rad; float in, float out; array in, array out)

Convention: the half-open interval [-pi, pi), so -pi is kept and +pi maps to -pi. It is
computed as (a + pi) mod 2 pi - pi, the form the control law's yaw error and the
integrators have always used (so their results are unchanged bit for bit); the mod is
Python's float % for a float and np.mod for an array, which are the same operation
(fmod, then + 2 pi when the signs differ), so the two paths agree bit for bit. Near
a = -pi from below, the mod can round up to exactly 2 pi: that one case is brought back
to -pi, so the result is always inside [-pi, pi). NaN stays NaN; an infinite angle gives
NaN (np.mod warns about it, Python's % does not).
"""
from __future__ import annotations

import math

import numpy as np

_PI = math.pi
_TWO_PI = 2.0 * math.pi


def wrap_pi(a):
    """a wrapped to [-pi, pi), rad. A Python float (or int) gives a float, anything else
    a float64 array (a 0-d input a float)."""
    if type(a) is float or type(a) is int:
        w = (a + _PI) % _TWO_PI - _PI
        return w - _TWO_PI if w >= _PI else w
    arr = np.asarray(a, dtype=float)
    w = np.mod(arr + _PI, _TWO_PI) - _PI
    w = np.where(w >= _PI, w - _TWO_PI, w)
    return float(w) if w.ndim == 0 else w

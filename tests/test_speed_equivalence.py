"""Replay's hand-tuned nan_to_num against numpy's (the control core's fast forms are held
to the plain forms beside them in the library: tests/test_plain_vs_fast.py; the log
readers are tested against mcap's and pymavlink's own readers in tests/test_mcaplog.py,
tests/test_logsource.py and tests/test_logs_damage.py).

Given, when, then: given the same value, when both forms convert it, then the results
are the same float (and the same JSON, -0.0 included).
"""
from __future__ import annotations

import json
import math

import numpy as np


def test_replay_nan_to_num_is_numpys():
    from companion.apps.replay import _nan_to_num
    for v in (0.0, -0.0, 1.5, -2.0, math.nan, math.inf, -math.inf, 1e308):
        assert _nan_to_num(v) == float(np.nan_to_num(v))
    assert json.dumps(_nan_to_num(-0.0)) == json.dumps(float(np.nan_to_num(-0.0)))

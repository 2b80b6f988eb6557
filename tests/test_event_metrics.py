"""Per-event metrics against an analytic first-order estimate."""
import math

import numpy as np
import pytest

from sitl.sim.event_metrics import per_event

TAU = 0.1
DT = 0.01


def _series():
    t = np.round(np.arange(0.0, 8.0, DT), 6)
    true = np.ones((t.size, 4))
    true[(t >= 2.0) & (t < 5.0), 0] = 0.7
    est = np.ones((t.size, 4))
    # motor 1: first-order lag of TAU after each truth change
    for k in range(1, t.size):
        est[k, 0] = est[k - 1, 0] + (true[k, 0] - est[k - 1, 0]) * (1 - math.exp(-DT / TAU))
    # motor 3 (healthy): a false dip of 0.1 s after the fault, a 0.03 s blip after
    # the recovery, both over before motor 1 settles
    est[(t >= 2.05) & (t < 2.15), 2] = 0.85
    est[(t >= 5.05) & (t < 5.08), 2] = 0.85
    return t, est, true


EVENTS = [(0.0, "metrics", ""), (2.0, "fault", ""), (5.0, "fault", ""), (1.0, "waypoint", "")]


def _expected_first(frac, strict):
    """First grid time after the step at which the discrete lag (which moves on the
    step's own sample) has covered more than (strict) or at least frac of the step:
    the smallest n with 1 - exp(-(n + 1) DT / TAU) beyond frac."""
    n = 0
    while not ((1 - math.exp(-(n + 1) * DT / TAU)) > frac if strict
               else (1 - math.exp(-(n + 1) * DT / TAU)) >= frac - 1e-12):
        n += 1
    return n * DT


def test_fault_and_recovery_are_judged_each_on_their_own():
    t, est, true = _series()
    det = np.zeros(t.size, dtype=bool)
    out = per_event(t, est, true, np.full(t.size, 1.4), np.full(t.size, 1.4), det, EVENTS,
                    band=0.1, dwell_s=0.05, tol=0.03)
    fault, recovery = out["events"]
    assert fault["t_s"] == 2.0 and recovery["t_s"] == 5.0
    # leaving the old truth by 0.1 of a 0.3 step; within 0.03 of the new one: 0.9 of it
    assert fault["detection_delay_s"] == pytest.approx(_expected_first(1 / 3, True))
    assert fault["settle_s"] == pytest.approx(_expected_first(0.9, False))
    assert recovery["settle_s"] == pytest.approx(_expected_first(0.9, False))
    # the 0.1 s dip on healthy motor 3 is a false diagnosis; the 0.03 s blip is not
    assert fault["false_motors"] == [3] and recovery["false_motors"] == []
    assert out["false_detections_before_events"] == 0
    assert out["rms_est_err"] == pytest.approx(float(np.sqrt(np.mean((est - true) ** 2))))


def test_detections_before_any_event_are_false_and_counted_per_onset():
    t, est, true = _series()
    det = np.zeros(t.size, dtype=bool)
    det[(t >= 0.5) & (t < 0.6)] = True
    det[(t >= 1.0) & (t < 1.2)] = True
    det[t >= 2.1] = True
    out = per_event(t, est, true, np.full(t.size, 1.4), np.full(t.size, 1.4), det, EVENTS,
                    band=0.1, dwell_s=0.05, tol=0.03)
    assert out["false_detections_before_events"] == 2


def test_unannounced_payload_detection_follows_the_mass_in_use():
    t = np.round(np.arange(0.0, 4.0, DT), 6)
    mass_true = np.where(t >= 1.0, 1.7, 1.4)
    mass_used = np.where(t >= 1.5, 1.7, 1.4)
    nan = np.full((t.size, 4), np.nan)
    out = per_event(t, nan, np.ones((t.size, 4)), mass_used, mass_true,
                    np.zeros(t.size, bool), [(1.0, "payload", "")], band=0.1, dwell_s=0.05, tol=0.03)
    ev = out["events"][0]
    assert ev["detection_delay_s"] == pytest.approx(0.5) and ev["settle_s"] is None
    assert out["rms_est_err"] is None

"""The controller kinds as data (companion.core.controllers): the table, and a step that
reads only the spec's fields.

Given the table, when a kind is made from its name, from its spec or from a copy of its
spec under another name, then the step flies the same commands bit for bit (the name is
read nowhere); a new row of flags flies without any other change; inconsistent rows are
refused.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from companion.core import controllers
from companion.core.control import Measurement, Setpoint, control_step, initial_state, make_params
from companion.core.controllers import (CONTROLLER_SPECS, CONTROLLERS, ControllerSpec,
                                        controller_spec)
from companion.core.control_plain import control_step_plain
import conftest

DT = 0.01


def test_the_names_come_from_the_table():
    assert CONTROLLERS == tuple(s.name for s in CONTROLLER_SPECS)
    assert len(set(CONTROLLERS)) == len(CONTROLLERS)
    assert set(controllers.ALL_CONTROLLERS) | {"lpv-nosm"} == set(CONTROLLERS)
    assert all(not controller_spec(n).reads_truth for n in controllers.LINK_CONTROLLERS)
    for s in CONTROLLER_SPECS:
        assert controller_spec(s.name) is s
    with pytest.raises(ValueError, match="unknown controller 'pid'.*baseline"):
        controller_spec("pid")


_OK = dict(scheduled=True, schedules_gain=True, smooth_switching=True, estimates_faults=True,
           sliding_mode=True, reads_truth=False)


@pytest.mark.parametrize("flags", [
    dict(scheduled=False, schedules_gain=False, smooth_switching=False,
         estimates_faults=False, sliding_mode=True, reads_truth=False),
    dict(scheduled=False, schedules_gain=False, smooth_switching=False,
         estimates_faults=False, sliding_mode=False, reads_truth=True),
    dict(_OK, reads_truth=True),
    dict(_OK, scheduled=False, schedules_gain=False, smooth_switching=False),
    dict(_OK, scheduled=False),                     # a gain schedule without a belief
    dict(_OK, schedules_gain=False),                # (50) without a gain schedule
])
def test_inconsistent_rows_are_refused(flags):
    ControllerSpec("ok", "", voltage_comp=False, **_OK)
    with pytest.raises(ValueError):
        ControllerSpec("x", "", voltage_comp=False, **flags)


def _fly(p, af, steps=220, plain=False):
    """A closed loop on the linear model with a fault at step 60, a battery sag and a
    payload announcement: the commands and estimates, step by step."""
    fault = np.array([0.7, 0.7, 1.0, 1.0])
    plants = {False: conftest.linear_plant(af, 1.4, np.ones(4), DT),
              True: conftest.linear_plant(af, 1.4, fault, DT)}
    z = np.zeros(16)
    z[4] = 1.0
    z[12:] = af.hover_pwm(1.4)
    sp = Setpoint(np.array([0.0, 0.0, 1.0]), np.zeros(3), 0.0)
    from companion.core.control import OracleTruth
    s, rows = None, []
    for k in range(steps):
        meas = Measurement(k * DT, z[:12].copy(), 12.4 - 0.003 * k,
                           0.2 if k == 150 else math.nan)
        oracle = OracleTruth(fault if k >= 60 else np.ones(4), 1.4, 12.4 - 0.003 * k)
        s = s or initial_state(p, meas)
        out, s = (control_step_plain if plain else control_step)(s, meas, sp, p, DT, oracle)
        rows.append((out.u_pwm.tobytes(), out.l_hat.tobytes(), out.eff_used.tobytes(),
                     out.detected, out.mass_source))
        F, G, d = plants[k >= 60]
        z = F @ z + G @ out.u_pwm + d
    return rows


@pytest.mark.parametrize("name", CONTROLLERS)
def test_the_step_reads_the_spec_not_the_name(airframe_cfg, controller_cfg, lqr_gains, name):
    gains = lqr_gains(2)
    spec = controller_spec(name)
    renamed = dataclasses.replace(spec, name="renamed-" + name)
    by_name = make_params(name, airframe_cfg, controller_cfg, gains, DT, 1.4)
    by_copy = make_params(renamed, airframe_cfg, controller_cfg, gains, DT, 1.4)
    assert by_name.spec is spec and by_name.kind == name and by_copy.kind == renamed.name
    assert _fly(by_name, airframe_cfg.airframe) == _fly(by_copy, airframe_cfg.airframe)


def test_what_each_flag_does(airframe_cfg, controller_cfg, lqr_gains):
    # Given the shipped kinds flown on the same loop: a kind that is not scheduled never
    # leaves the healthy allocation, one that does not estimate reports l = 1, and only
    # the scheduled ones detect the fault.
    af = airframe_cfg.airframe
    ones = np.ones(4).tobytes()
    for name in CONTROLLERS:
        spec = controller_spec(name)
        rows = _fly(make_params(name, airframe_cfg, controller_cfg, lqr_gains(2), DT, 1.4), af)
        if not spec.scheduled:
            assert all(r[2] == ones and r[4] == "announced" for r in rows)
        if not spec.estimates_faults:
            assert all(r[1] == ones for r in rows)
        else:
            assert any(r[1] != ones for r in rows)
        assert any(r[3] for r in rows) == spec.scheduled
        assert any(r[4] == "truth" for r in rows) == spec.reads_truth


def test_a_new_row_flies_without_other_code(airframe_cfg, controller_cfg, lqr_gains):
    # A kind the table does not ship (scheduled on the voltage and the mass only, no fault
    # estimator, with ArduPilot's compensation) is one ControllerSpec: it flies, its
    # fast and plain steps agree, and it allocates on the voltage-derived effectiveness.
    spec = ControllerSpec("lpv-voltage", "voltage and mass only", scheduled=True,
                          schedules_gain=True, smooth_switching=True, estimates_faults=False, sliding_mode=False, reads_truth=False,
                          voltage_comp=True)
    p = make_params(spec, airframe_cfg, controller_cfg, lqr_gains(3), DT, 1.4)
    fast = _fly(p, airframe_cfg.airframe, steps=120)
    plain = _fly(p, airframe_cfg.airframe, steps=120, plain=True)
    u_fast = np.array([np.frombuffer(r[0]) for r in fast])
    u_plain = np.array([np.frombuffer(r[0]) for r in plain])
    assert np.all(np.isfinite(u_fast))
    np.testing.assert_allclose(u_fast, u_plain, rtol=0.0, atol=1e-10)
    eff = np.array([np.frombuffer(r[2]) for r in fast])
    assert np.all(eff[:, 0] < 1.0) and np.all(eff == eff[:, :1])    # eff_v on every motor

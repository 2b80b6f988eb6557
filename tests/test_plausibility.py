"""Issue 14: one glitched sample or one wild announcement must not move the vehicle.

Each case flies the paper's hover (scenario 2's vehicle and gains, 1.6 kg at 1 m) with
the nonlinear plant in a loop of its own, once clean and once with the glitch on one
sample, with the same noise; the glitch may move the true position by < 0.05 m.
"""
import math

import numpy as np
import pytest

from companion.core.control import Measurement, Setpoint, control_step, initial_state, make_params
from companion.core.gainfile import load_gains
from sitl.sim import plant
from sitl.sim.scenario_config import SCENARIO_DIR, load_scenario
from sitl.sim.sensing import sense

SC = load_scenario(SCENARIO_DIR / "scenario2.toml")
DT = 1.0 / SC.control_hz
T_GLITCH = 1.0


def _fly(af_cfg, ctrl_cfg, kind, glitch=None, payload_at=None, duration=3.0):
    """(true positions (n, 3), outputs): hover at 1 m; glitch(y) alters the sample at
    T_GLITCH; payload_at = (t, kg) announces a payload once."""
    gains = load_gains(SCENARIO_DIR.parents[1] / "gains" / SC.gains)
    a, battery = af_cfg.airframe, af_cfg.battery
    truth = plant.Truth(np.ones(4), 1.6, 12.5)
    s = plant.hover_state(a, battery, truth, pos_m=(0.0, 0.0, 1.0))
    params = make_params(kind, af_cfg, ctrl_cfg, gains, DT, 1.6)
    rng = np.random.default_rng(7)
    idx = list(range(12))
    sp = Setpoint(pos_m=np.array([0.0, 0.0, 1.0]), vel_m_s=np.zeros(3), yaw_rad=0.0)
    cs, pos, outs = None, [], []
    for k in range(int(round(duration / DT))):
        t = k * DT
        y, v = sense(s, truth.voltage_v, rng, np.full(12, 0.01), idx)
        if glitch is not None and abs(t - T_GLITCH) < 1e-9:
            y = glitch(y.copy())
        payload = payload_at[1] if payload_at and abs(t - payload_at[0]) < 1e-9 else math.nan
        meas = Measurement(t_s=t, x=y, voltage_v=v, payload_kg=payload)
        cs = cs or initial_state(params, meas)
        out, cs = control_step(cs, meas, sp, params, DT)
        outs.append(out)
        s = plant.advance(s, out.u_pwm, DT, 10, a, battery, truth)
        pos.append(s[[0, 2, 4]].copy())
    return np.array(pos), outs


def _shift(i, by):
    def f(y):
        y[i] += by
        return y
    return f


@pytest.mark.parametrize("kind", ["lpv", "baseline"])
@pytest.mark.parametrize("name,glitch", [
    ("position x + 500 m", _shift(0, 500.0)), ("position z + 20 m", _shift(4, 20.0)),
    ("attitude roll + 1 rad", _shift(6, 1.0)), ("velocity vy + 5 m/s", _shift(3, 5.0)),
    ("yaw rate + 30 rad/s", _shift(11, 30.0))])
def test_one_glitched_sample_is_refused_and_moves_the_vehicle_less_than_5_cm(
        airframe_cfg, controller_cfg, kind, name, glitch):
    clean, _ = _fly(airframe_cfg, controller_cfg, kind)
    hit, outs = _fly(airframe_cfg, controller_cfg, kind, glitch)
    k = int(round(T_GLITCH / DT))
    assert outs[k].gated_fields >= 1, name
    assert sum(o.gated_fields for o in outs) == outs[k].gated_fields   # nothing else refused
    assert np.max(np.linalg.norm(hit - clean, axis=1)) < 0.05, name


def test_a_real_jump_restarts_the_state_from_the_measurement(airframe_cfg, controller_cfg):
    """A position that stays 3 m off (a GNSS re-acquisition) is refused
    gate_reinit_samples - 1 times, then the state restarts from it."""
    n = controller_cfg.state_estimator.gate_reinit_samples
    a, battery = airframe_cfg.airframe, airframe_cfg.battery
    gains = load_gains(SCENARIO_DIR.parents[1] / "gains" / SC.gains)
    params = make_params("lpv", airframe_cfg, controller_cfg, gains, DT, 1.6)
    truth = plant.Truth(np.ones(4), 1.6, 12.5)
    s = plant.hover_state(a, battery, truth, pos_m=(0.0, 0.0, 1.0))
    rng = np.random.default_rng(7)
    sp = Setpoint(pos_m=np.array([0.0, 0.0, 1.0]), vel_m_s=np.zeros(3), yaw_rad=0.0)
    k_jump = int(round(T_GLITCH / DT))
    cs, gated, x_hat, x_true = None, [], [], []
    for k in range(k_jump + n + 5):
        y, v = sense(s, 12.5, rng, np.full(12, 0.01), list(range(12)))
        if k >= k_jump:
            y[0] += 3.0
        meas = Measurement(t_s=k * DT, x=y, voltage_v=v, payload_kg=math.nan)
        cs = cs or initial_state(params, meas)
        out, cs = control_step(cs, meas, sp, params, DT)
        gated.append(out.gated_fields)
        x_hat.append(out.x_hat[0])
        x_true.append(s[0])
        s = plant.advance(s, out.u_pwm, DT, 10, a, battery, truth)
    assert gated[k_jump:k_jump + n - 1] == [1] * (n - 1)
    k = k_jump + n - 1
    assert gated[k] == 0 and abs(x_hat[k] - (x_true[k] + 3.0)) < 0.05
    assert sum(gated[k + 1:]) == 0


@pytest.mark.parametrize("kg,why", [(20.0, "lifts"), (1.0, "mass range"), (-0.5, "negative")])
def test_an_impossible_payload_announcement_is_refused_and_changes_nothing(
        airframe_cfg, controller_cfg, kg, why):
    clean, _ = _fly(airframe_cfg, controller_cfg, "lpv")
    hit, outs = _fly(airframe_cfg, controller_cfg, "lpv", payload_at=(T_GLITCH, kg))
    k = int(round(T_GLITCH / DT))
    assert why in outs[k].announcement_refused
    assert all(not o.announcement_refused for i, o in enumerate(outs) if i != k)
    assert all(o.mass_kg == pytest.approx(1.6) for o in outs)
    assert np.max(np.linalg.norm(hit - clean, axis=1)) < 0.05


def test_a_payload_within_the_airframe_and_the_gains_is_taken(airframe_cfg, controller_cfg):
    _, outs = _fly(airframe_cfg, controller_cfg, "lpv", payload_at=(T_GLITCH, 0.3))
    k = int(round(T_GLITCH / DT))
    assert outs[k].announcement_refused == "" and outs[-1].mass_kg == pytest.approx(1.7)

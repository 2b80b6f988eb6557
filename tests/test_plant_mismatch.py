"""The vehicle apart from the model: failure judge, pack physics, actuation delay, draws."""
import math

import numpy as np
import pytest

from companion.core.config import load_airframe
from sitl.sim import actuation, battery_pack as bp, failure, mismatch


def _state(z=1.0, vz=0.0, phi=0.0, theta=0.0, r=0.0, x=0.0):
    s = np.zeros(16)
    s[0], s[4], s[5], s[6], s[8], s[11] = x, z, vz, phi, theta, r
    return s


REF_UP = np.array([0.0, 0.0, 1.0])
REF_GROUND = np.array([0.0, 0.0, 0.0])
RESTING = _state(z=0.0)


@pytest.mark.parametrize("phi,theta", [(0.3, 0.0), (0.0, -0.7), (0.5, 0.5), (1.0, 1.0)])
def test_tilt_is_the_angle_between_body_and_world_up(phi, theta):
    # body z in the world frame for roll phi then pitch theta: its z component is cos phi cos theta
    up = np.array([math.cos(phi) * math.sin(theta), -math.sin(phi), math.cos(phi) * math.cos(theta)])
    assert failure.tilt_rad(phi, theta) == pytest.approx(math.acos(up[2] / np.linalg.norm(up)))


def test_touchdown_judged_on_the_state_before_the_ground_levels_it():
    st = failure.MonitorState()
    # tilted contact: the ground rests it level, yet it tipped
    assert failure.step(st, 5.0, _state(z=0.01, vz=-0.5, phi=0.8), RESTING, REF_GROUND)[1] == "tip-over"
    assert failure.step(st, 5.0, _state(z=0.01, vz=-3.0), RESTING, REF_GROUND)[1] == "hard touchdown"
    # a gentle level contact while the reference is in the air is a forced landing
    assert failure.step(st, 5.0, _state(z=0.01, vz=-1.2), RESTING, REF_UP)[1] == "forced landing"
    # the same contact with the reference on the ground is a landing
    assert failure.step(st, 5.0, _state(z=0.01, vz=-1.2), RESTING, REF_GROUND)[1] == ""


def test_resting_with_the_reference_above_fails_after_the_grace_time():
    lim = failure.DEFAULT_LIMITS
    st, name = failure.MonitorState(), ""
    t = 0.0
    while t < lim.ground_grace_s - 0.05:
        st, name = failure.step(st, t, RESTING, RESTING, REF_UP)
        assert name == ""
        t += 0.01
    for _ in range(20):
        st, name = failure.step(st, t, RESTING, RESTING, REF_UP)
        t += 0.01
    assert name == "forced landing"
    # lifting off resets the clock
    st, name = failure.step(st, t, RESTING, _state(z=0.05, vz=0.2), REF_UP)
    assert (name, math.isnan(st.ground_since_s)) == ("", True)


def test_spin_tilt_flyaway_and_nan_are_failures_and_a_declared_yaw_loss_is_not_a_spin():
    st = failure.MonitorState()
    hover = _state()
    assert failure.step(st, 1.0, hover, hover, REF_UP)[1] == ""
    assert failure.step(st, 1.0, hover, _state(r=25.0), REF_UP)[1] == "spin"
    assert failure.step(st, 1.0, hover, _state(r=-25.0), REF_UP, yaw_given_up=True)[1] == ""
    assert failure.step(st, 1.0, hover, _state(phi=1.3), REF_UP)[1] == "tip-over"
    assert failure.step(st, 1.0, hover, _state(x=10.5), REF_UP)[1] == "fly-away"
    bad = _state()
    bad[1] = math.nan
    assert failure.step(st, 1.0, hover, bad, REF_UP)[1] == "non-finite state"


def test_a_failed_run_is_scored_over_the_full_horizon():
    assert failure.held_error_ise(0.25, 10.0, 30.0) == pytest.approx(5.0)
    assert failure.held_error_ise(0.25, 30.0, 30.0) == 0.0


def test_pack_terminal_voltage_solves_the_circuit_and_recovers_when_eased():
    cfg = bp.DEFAULT_PACK
    v_oc = bp.open_circuit_v(cfg, 0.9)
    assert bp.loaded_v(cfg, v_oc, 0.0) == pytest.approx(v_oc)
    prev = v_oc
    for p in (50.0, 150.0, 300.0, 600.0):
        v = bp.loaded_v(cfg, v_oc, p)
        assert v == pytest.approx(v_oc - p / v * cfg.r_int_ohm, rel=1e-12)   # V = Voc - I R
        assert v < prev
        prev = v
    assert bp.loaded_v(cfg, v_oc, 1e7) == pytest.approx(v_oc / 2)   # beyond max power


def test_pack_rest_curve_inverts_and_the_charge_drawn_integrates_the_current():
    cfg = bp.DEFAULT_PACK
    for soc in (0.1, 0.37, 0.63, 0.93):
        assert bp.soc_at_rest_v(cfg, bp.open_circuit_v(cfg, soc)) == pytest.approx(soc)
    thrusts = [4.0] * 4
    r = bp.pack_step(cfg, 0.0, 12.5, thrusts, 0.01)
    assert r.current_a == pytest.approx(bp.power_w(cfg, thrusts) / r.voltage_v)
    assert r.q_used_ah == pytest.approx(r.current_a * 0.01 / 3600)
    assert r.thrust_scale == pytest.approx((r.voltage_v / cfg.v_ref_v) ** 2)
    # charge drawn lowers the rest voltage, hence the loaded one
    later = bp.pack_step(cfg, 1.0, 12.5, thrusts, 0.01)
    assert later.voltage_v < r.voltage_v
    # one rotor: momentum theory, P = T^1.5 / (FM eta sqrt(2 rho A))
    area = math.pi * (cfg.rotor_diameter_m / 2) ** 2
    assert bp.power_w(cfg, [9.0]) == pytest.approx(
        27.0 / (cfg.figure_of_merit * cfg.drive_efficiency * math.sqrt(2 * cfg.air_density_kg_m3 * area)))


def test_actuator_without_delay_acts_on_the_sample_and_with_delay_periods_later():
    a = actuation.Actuator(np.zeros(4), 0.0)
    a.push(0.0, np.ones(4))
    seg = a.segments(0.0, 0.01)
    assert len(seg) == 1 and seg[0][0] == pytest.approx(0.01) and np.all(seg[0][1] == 1.0)
    d = actuation.Actuator(np.zeros(4), 0.025)
    seen = []
    for k in range(6):
        d.push(k * 0.01, np.full(4, float(k + 1)))
        seg = d.segments(k * 0.01, (k + 1) * 0.01)
        assert sum(s for s, _ in seg) == pytest.approx(0.01)
        seen.append([(round(s, 6), float(u[0])) for s, u in seg])
    # the command of sample k acts from k*10 ms + 25 ms on
    assert seen[0] == [(0.01, 0.0)] and seen[1] == [(0.01, 0.0)]
    assert seen[2] == [(0.005, 0.0), (0.005, 1.0)]
    assert seen[3] == [(0.005, 1.0), (0.005, 2.0)]


def test_mismatch_draws_are_per_seed_within_tolerance_and_nominal_is_the_model():
    af = load_airframe().airframe
    cfg = mismatch.DEFAULT_PLANT
    a, b, c = mismatch.draw(af, cfg, 1), mismatch.draw(af, cfg, 1), mismatch.draw(af, cfg, 2)
    assert a == b and a != c
    for seed in range(1, 30):
        t = mismatch.draw(af, cfg, seed)
        assert all(abs(k - 1.0) <= cfg.km_tol for k in t.km_scale)
        assert abs(t.airframe.omega_m_rad_s / af.omega_m_rad_s - 1.0) <= cfg.lag_tol
        assert abs(t.airframe.arm_m / af.arm_m - 1.0) <= cfg.arm_tol
        assert abs(t.mass_offset_kg) <= cfg.mass_tol * af.mass_kg
        assert abs(t.airframe.iz_kg_m2 / af.iz_kg_m2 - 1.0) <= cfg.inertia_tol
    n = mismatch.draw(af, mismatch.NOMINAL_PLANT, 1)
    assert n.airframe == af and n.km_scale == (1.0,) * 4 and n.delay_s == 0.0
    assert not n.physics_battery and n.mass_offset_kg == 0.0


def test_plant_table_overrides_defaults_and_rejects_unknown_keys():
    from companion.core.config import ConfigError
    cfg = mismatch.load_plant({"delay_ms": 20.0, "battery_pack": {"r_int_ohm": 0.05}}, "s.toml [plant]")
    assert cfg.delay_ms == 20.0 and cfg.pack.r_int_ohm == 0.05 and cfg.km_tol == mismatch.DEFAULT_PLANT.km_tol
    with pytest.raises(ConfigError, match="unknown key 'dealy_ms'"):
        mismatch.load_plant({"dealy_ms": 20.0}, "s.toml [plant]")

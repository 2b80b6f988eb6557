"""Scenario files (sitl.sim.scenario_config): the shipped files load, the schedule behaves
at its boundaries, and bad files are refused with a message naming the key."""
import math
import re

import numpy as np
import pytest

from companion.core.config import STATE_NAMES, ConfigError, load_airframe
from sitl.sim import plant
from sitl.sim.scenario_config import (SCENARIO_DIR, announcements, events, load_scenario,
                                  reference_at, truth_at, voltage_at)

DRAIN = SCENARIO_DIR / "scenario3_drain.toml"
CFG = load_airframe()


@pytest.mark.parametrize("which", [1, 2, 3, DRAIN], ids=["1", "2", "3", "3_drain"])
def test_shipped_scenarios_load(which):
    sc = load_scenario(which)
    assert sc.number == (which if isinstance(which, int) else 3)
    assert sc.gains == f"scenario{sc.number}.json"
    assert sc.physics_hz % sc.control_hz == 0 and sc.n_sub == sc.physics_hz // sc.control_hz
    assert 0.0 <= sc.t_fault_s <= sc.duration_s
    assert len(sc.noise.std) == 12 and set(sc.noise.measured) <= set(STATE_NAMES)
    # The start matches the first reference point.
    pos0, _, _ = reference_at(sc, 0.0)
    np.testing.assert_array_equal(pos0, sc.initial_pos_m)
    # Every truth along the flight can be trimmed within the PWM range.
    for t in np.linspace(0.0, sc.duration_s, 61):
        plant.hover_pwm(CFG.airframe, CFG.battery, truth_at(sc, t))
    assert [e[0] for e in events(sc)] == sorted(e[0] for e in events(sc))


def test_scenario_1_fault_boundary():
    sc = load_scenario(1)
    before, at = truth_at(sc, 12.0 - 1e-9), truth_at(sc, 12.0)
    np.testing.assert_array_equal(before.fault, np.ones(4))
    np.testing.assert_array_equal(at.fault, [0.7, 0.7, 1.0, 1.0])
    assert before.mass_kg == at.mass_kg == sc.initial_mass_kg == sc.announced_mass_kg == 1.4
    assert at.voltage_v == 12.5
    assert sc.metrics_from == "fault" and sc.t_fault_s == 12.0
    assert announcements(sc, 0.0, sc.duration_s) == []


def test_scenario_1_reference_moves_before_fault_and_holds_around_it():
    sc = load_scenario(1)
    p_start, v_start, _ = reference_at(sc, 1.0)
    p_mid, v_mid, _ = reference_at(sc, 4.0)
    p_fault, v_fault, yaw = reference_at(sc, 12.0)
    np.testing.assert_array_equal(v_start, 0.0)
    assert np.linalg.norm(v_mid) > 0.0
    # Midpoint of a linear segment is the mean of its ends; slope is their difference.
    p_a, _, _ = reference_at(sc, 2.0)
    p_b, _, _ = reference_at(sc, 6.0)
    np.testing.assert_allclose(p_mid, (p_a + p_b) / 2)
    np.testing.assert_allclose(v_mid, (p_b - p_a) / 4.0)
    np.testing.assert_array_equal(p_fault, p_b)
    np.testing.assert_array_equal(v_fault, 0.0)
    assert yaw == 0.0


def test_scenario_2_payload_and_announcement():
    sc = load_scenario(2)
    assert truth_at(sc, 11.99).mass_kg == 1.6 and truth_at(sc, 12.0).mass_kg == 1.4
    np.testing.assert_array_equal(truth_at(sc, 12.0).fault, np.full(4, 0.7))
    assert announcements(sc, 11.99, 12.0) == [(12.0, 1.4)]
    assert announcements(sc, 12.0, 12.01) == []      # t0 < t_s <= t1
    assert announcements(sc, 0.0, 11.99) == []


def test_scenario_3_takeoff_from_ground():
    sc = load_scenario(3)
    assert sc.start_on_ground and sc.initial_pos_m[2] == 0.0
    assert sc.metrics_from == "takeoff" and sc.t_fault_s == 1.0
    assert truth_at(sc, 0.0).voltage_v == 11.7 and truth_at(sc, 0.0).mass_kg == 1.6
    assert plant.battery_eff(CFG.battery, truth_at(sc, 0.0).voltage_v) == pytest.approx(0.8)
    _, v_climb, _ = reference_at(sc, 2.0)
    assert v_climb[2] > 0.0 and v_climb[0] == v_climb[1] == 0.0


def test_drain_voltage_profile():
    sc = load_scenario(DRAIN)
    b = sc.battery
    assert voltage_at(sc, 0.0) == voltage_at(sc, b.drain_start_s) == b.v_start_v == 12.5
    assert voltage_at(sc, b.drain_end_s) == voltage_at(sc, sc.duration_s) == b.v_end_v == 11.7
    mid = 0.5 * (b.drain_start_s + b.drain_end_s)
    assert voltage_at(sc, mid) == pytest.approx(0.5 * (12.5 + 11.7))


def test_reference_after_last_waypoint_is_held():
    sc = load_scenario(3)
    last = sc.waypoints[-1]
    pos, vel, yaw = reference_at(sc, last.t_s)
    np.testing.assert_array_equal(pos, last.pos_m)
    np.testing.assert_array_equal(vel, 0.0)
    pos2, vel2, _ = reference_at(sc, sc.duration_s + 100.0)
    np.testing.assert_array_equal(pos2, last.pos_m)
    np.testing.assert_array_equal(vel2, 0.0)
    # At an interior waypoint the segment starting there gives the slope.
    k = 2   # the waypoint at 4 s, start of the hover
    _, vel_k, _ = reference_at(sc, sc.waypoints[k].t_s)
    np.testing.assert_array_equal(vel_k, 0.0)
    _, vel_before, _ = reference_at(sc, sc.waypoints[k].t_s - 1e-6)
    assert vel_before[2] > 0.0


# --------------------------------------------------------------------------- bad files


def _write(tmp_path, text, name="bad.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def _shipped(n=2):
    return (SCENARIO_DIR / f"scenario{n}.toml").read_text()


def _sub(text, pattern, repl):
    new, count = re.subn(pattern, repl, text, count=1, flags=re.M)
    assert count == 1, pattern
    return new


def test_unknown_key_named(tmp_path):
    path = _write(tmp_path, _sub(_shipped(), r"^\[scenario\]$", "[scenario]\nbogus_key = 1"))
    with pytest.raises(ConfigError, match="bogus_key"):
        load_scenario(path)


def test_missing_key_named(tmp_path):
    path = _write(tmp_path, _sub(_shipped(), r"^physics_hz = .*$", ""))
    with pytest.raises(ConfigError, match=r"physics_hz.*missing"):
        load_scenario(path)


@pytest.mark.parametrize("pattern, repl, key", [
    (r"^duration_s = .*$", "duration_s = -1.0", "duration_s"),
    (r"^eff = .*$", "eff = [0.7, 1.5, 0.7, 0.7]", "eff"),
    (r"^mass_kg = .*$", "mass_kg = 0.0", "mass_kg"),
    (r"^t_fault_s = .*$", "t_fault_s = 31.0", "t_fault_s"),
    (r"^measured = .*$", 'measured = ["x", "altitude"]', "measured"),
    (r"^drain_end_s = .*$", "drain_end_s = -1.0", "drain_end_s"),
    (r"^control_hz = .*$", "control_hz = 300", "physics_hz"),
    (r"^metrics_from = .*$", 'metrics_from = "never"', "metrics_from"),
    (r"^std = .*$", "std = [0.01, 0.01]", "std"),
])
def test_out_of_range_value_named(tmp_path, pattern, repl, key):
    path = _write(tmp_path, _sub(_shipped(), pattern, repl))
    with pytest.raises(ConfigError, match=key) as err:
        load_scenario(path)
    assert str(path) in str(err.value)


def test_drain_end_before_start_refused(tmp_path):
    text = _sub(_shipped(3), r"^drain_start_s = .*$", "drain_start_s = 5.0")
    text = _sub(text, r"^drain_end_s = .*$", "drain_end_s = 2.0")
    with pytest.raises(ConfigError, match="drain_end_s"):
        load_scenario(_write(tmp_path, text))


def test_waypoints_must_increase(tmp_path):
    text = _sub(_shipped(1), r"^t_s = 6\.0$", "t_s = 1.0")
    with pytest.raises(ConfigError, match=r"waypoint\[2\]\.t_s"):
        load_scenario(_write(tmp_path, text))


def test_ground_start_needs_zero_altitude(tmp_path):
    text = _sub(_shipped(3), r"^initial_pos_m = .*$", "initial_pos_m = [0.0, 0.0, 1.0]")
    with pytest.raises(ConfigError, match="initial_pos_m"):
        load_scenario(_write(tmp_path, text))


def test_missing_waypoints_and_unknown_section(tmp_path):
    text = _shipped(1)
    no_wp = text[:text.index("[[waypoint]]")]
    with pytest.raises(ConfigError, match="waypoint"):
        load_scenario(_write(tmp_path, no_wp, "a.toml"))
    with pytest.raises(ConfigError, match="extra"):
        load_scenario(_write(tmp_path, text + "\n[extra]\nx = 1\n", "b.toml"))


def test_bad_number_and_missing_file(tmp_path):
    with pytest.raises(ConfigError):
        load_scenario(4)
    with pytest.raises(ConfigError, match="no such file"):
        load_scenario(tmp_path / "absent.toml")


def test_no_fault_means_healthy_and_events_sorted(tmp_path):
    text = _shipped(1)
    start = text.index("[[fault]]")
    end = text.index("# Reference")
    sc = load_scenario(_write(tmp_path, text[:start] + text[end:]))
    np.testing.assert_array_equal(truth_at(sc, 20.0).fault, np.ones(4))
    kinds = [e[1] for e in events(sc)]
    assert "fault" not in kinds and "metrics" in kinds
    assert math.isclose(voltage_at(sc, 20.0), 12.5)


# ------------------------------------------------------------ rejoining after a gap


def test_rejoin_setpoint_starts_at_the_vehicle_and_ends_on_the_mission():
    """The cubic Hermite offset: at the start the setpoint is where the vehicle is and
    moves as it moves; at the end it is the mission's reference, at rest relative to it;
    its velocity is the derivative of its position (checked by differences)."""
    from companion.core.angles import wrap_pi as wrap_angle
    from companion.core.mission import rejoin_duration, rejoin_setpoint
    ref_p, ref_v, ref_yaw = np.array([1.0, 1.0, 1.5]), np.array([0.2, 0.0, 0.0]), 0.3
    p0, v0 = np.array([-0.5, 3.2, 1.6]), np.array([-1.5, 2.3, -0.2])

    def ref_at(t):     # a mission moving at ref_v
        return ref_p + ref_v * t, ref_v, ref_yaw
    t0 = 2.0
    dur = rejoin_duration(p0, v0, *ref_at(t0)[:2])
    assert dur >= 1.0
    start = (t0, dur, p0 - ref_at(t0)[0], v0 - ref_v, wrap_angle(-3.0 - ref_yaw))
    pos, vel, yaw = rejoin_setpoint(ref_at(t0), start, t0)
    np.testing.assert_allclose(pos, p0, atol=1e-12)
    np.testing.assert_allclose(vel, v0, atol=1e-12)
    assert yaw == pytest.approx(ref_yaw + wrap_angle(-3.0 - ref_yaw))
    pos, vel, yaw = rejoin_setpoint(ref_at(t0 + dur - 1e-9), start, t0 + dur - 1e-9)
    np.testing.assert_allclose(pos, ref_at(t0 + dur)[0], atol=1e-6)
    np.testing.assert_allclose(vel, ref_v, atol=1e-6)
    after = rejoin_setpoint(ref_at(t0 + dur + 0.5), start, t0 + dur + 0.5)
    np.testing.assert_array_equal(after[0], ref_at(t0 + dur + 0.5)[0])   # the mission itself
    assert after[2] == ref_yaw
    h = 1e-6
    for tau in (0.1, 0.4, 0.8):
        t = t0 + tau * dur
        a = rejoin_setpoint(ref_at(t - h), start, t - h)[0]
        b = rejoin_setpoint(ref_at(t + h), start, t + h)[0]
        np.testing.assert_allclose((b - a) / (2 * h), rejoin_setpoint(ref_at(t), start, t)[1],
                                   atol=1e-5)
    # The start's deceleration is 4 |dv| / T (h10''(0) = -4 / T), within the bound.
    from companion.core.mission import REJOIN_ACC_M_S2
    assert 4.0 * np.linalg.norm(v0 - ref_v) / dur <= REJOIN_ACC_M_S2 + 1e-12



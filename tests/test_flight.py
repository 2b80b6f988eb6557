"""sitl.sim.flight.Flight, the physics of one run, flown in process: the nominal plant is
the old plant loop bit for bit, the mismatch is per seed and shared by the controllers,
the pack sags under load, commands act delay_s late, and the failure judge catches a
forced landing, a spin and a tip-over at touchdown, which are never reported as survival."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from companion.core.config import ConfigError, load_airframe, load_controller
from companion.core.gainfile import load_gains
from conftest import ROOT
from sitl.sim import battery_pack, flight as flight_mod, mismatch, plant, runner
from sitl.sim.flight import Flight
from sitl.sim.scenario_config import (SCENARIO_DIR, load_scenario, reference_at, truth_at,
                                      with_plant)

AF = load_airframe()
CTRL = load_controller()


def _hover_scenario(**kw):
    """Scenario 1 without its fault, hovering at 1 m, nominal plant unless told."""
    sc = with_plant(load_scenario(1), nominal=True)
    return dataclasses.replace(sc, faults=(), **kw)


def _commands(n, seed=3):
    """n PWM command vectors around the 1.4 kg hover trim (a wandering open loop)."""
    rng = np.random.default_rng(seed)
    return AF.airframe.hover_pwm(1.4) * (1.0 + 0.05 * rng.standard_normal((n, 4)))


def _fly(fl: Flight, sc, cmds):
    states, names = [], []
    for k, u in enumerate(cmds):
        t = k / sc.control_hz
        fl.begin_period(t)
        names.append(fl.period(u, reference_at(sc, t)[0]))
        states.append(fl.s.copy())
    return np.array(states), names


def test_nominal_flight_is_the_old_plant_loop_bit_for_bit():
    # The reference: the runner's loop before Flight (truth_at, plant.advance over dt).
    sc = load_scenario(1)               # with its fault at 12 s: start at 11.8 s
    sc = with_plant(dataclasses.replace(sc, initial_pos_m=(0.0, 0.0, 1.0)), nominal=True)
    cmds = _commands(40)
    dt, t0 = 1.0 / sc.control_hz, 11.8
    s = plant.hover_state(AF.airframe, AF.battery, truth_at(sc, 0.0), pos_m=(0.0, 0.0, 1.0))
    ref = []
    for k, u in enumerate(cmds):
        s = plant.advance(s, u, dt, sc.n_sub, AF.airframe, AF.battery, truth_at(sc, t0 + k * dt))
        ref.append(s)
    fl = Flight(sc, AF, seed=1)
    got = []
    for k, u in enumerate(cmds):
        fl.begin_period(t0 + k * dt)
        fl.push(t0 + k * dt, u)
        fl.integrate(sc.n_sub)
        got.append(fl.s.copy())
    assert np.array_equal(np.array(got), np.array(ref))


def test_no_mismatch_map_battery_and_no_delay_is_the_nominal_plant():
    sc = _hover_scenario()
    zero = dataclasses.replace(mismatch.DEFAULT_PLANT, mass_tol=0.0, inertia_tol=0.0,
                               km_tol=0.0, lag_tol=0.0, arm_tol=0.0, drag_tol=0.0,
                               battery="map", delay_ms=0.0)
    assert not zero.nominal
    cmds = _commands(60)
    a, _ = _fly(Flight(sc, AF, seed=5), sc, cmds)
    b, _ = _fly(Flight(dataclasses.replace(sc, plant=zero), AF, seed=5), sc, cmds)
    assert np.array_equal(a, b)


def test_the_mismatched_vehicle_of_a_seed_is_the_same_for_every_controller(monkeypatch):
    drawn = []
    real = flight_mod.mismatch.draw

    def draw(af, cfg, seed):
        drawn.append(real(af, cfg, seed))
        return drawn[-1]
    monkeypatch.setattr(flight_mod.mismatch, "draw", draw)
    sc = dataclasses.replace(load_scenario(1), duration_s=0.05)
    gains = load_gains(ROOT / "gains" / sc.gains)
    for c in ("baseline", "lpv", "oracle"):
        runner.run(sc, c, 4, AF, CTRL, gains)
    runner.run(sc, "lpv", 5, AF, CTRL, gains)
    assert drawn[0] == drawn[1] == drawn[2] != drawn[3]
    assert drawn[0].airframe != AF.airframe and drawn[0].km_scale != (1.0,) * 4


def test_the_physics_pack_sags_under_load_in_flight():
    sc = dataclasses.replace(load_scenario(1), duration_s=1.0)   # default plant, 12.5 V rest
    assert sc.plant.battery == "physics"
    log = runner.run(sc, "baseline", 1, AF, CTRL, load_gains(ROOT / "gains" / sc.gains))
    pack = sc.plant.pack
    rest = battery_pack.open_circuit_v(pack, battery_pack.soc_at_rest_v(pack, 12.5))
    # Hover draws about 150 W: with 25 mOhm the pack sags by some 0.3 V.
    assert not log.crashed
    assert np.all(log.voltage_true < rest - 0.1)
    assert np.all(log.voltage_true > rest - 1.0)


def test_a_command_acts_delay_s_after_its_sample():
    sc = _hover_scenario()
    sc = with_plant(sc, nominal=True, delay_ms=20.0)
    fl = Flight(sc, AF, seed=1)
    hover_thrust = fl.s[plant.THRUST].copy()
    thrusts = []
    for k in range(4):
        fl.begin_period(k / sc.control_hz)
        fl.period(np.zeros(4), reference_at(sc, 0.0)[0])   # motors off from t = 0
        thrusts.append(fl.s[plant.THRUST].copy())
    # Two periods (20 ms) still under the hover trim, then the lag decays.
    assert np.allclose(thrusts[0], hover_thrust) and np.allclose(thrusts[1], hover_thrust)
    assert np.all(thrusts[2] < hover_thrust) and np.all(thrusts[3] < thrusts[2])


def test_a_drain_below_the_map_ends_in_a_forced_landing_never_counted_as_survival():
    # The library's deep drain (12.5 V to 11.0 V, map effectiveness 0.625 at 1.6 kg:
    # full thrust 15 N against 15.7 N of weight) with the paper's map battery.
    sc = with_plant(load_scenario(SCENARIO_DIR / "library" / "deep_drain.toml"), nominal=True)
    log = runner.run(sc, "baseline", 1, AF, CTRL, load_gains(ROOT / "gains" / sc.gains))
    m = runner.metrics(sc, log)
    assert m["failed"] and m["crashed"] and m["failure"]["name"] == "forced landing"
    assert m["crash_reason"] == "forced landing"
    assert sc.battery.drain_start_s < m["failure"]["t_s"] <= sc.duration_s
    assert m["z_final_err_m"] is None
    # Scored over the whole horizon: at least the run cut at the failure, plus the
    # held error of its last period to the end.
    dt = 1.0 / sc.control_hz
    err2 = np.sum((log.x_true[:, [0, 2, 4]] - log.ref_pos) ** 2, axis=1)
    cut = float(np.sum(err2[log.t_s >= sc.t_fault_s - 1e-9]) * dt)
    held = err2[-1] * (sc.duration_s + dt - m["failure"]["t_s"])
    assert m["ise_pos_m2s"] >= cut + 0.99 * held and held > 0.0


def test_a_yaw_torque_it_cannot_hold_is_a_spin():
    # Open loop: motors 1, 2 (clockwise) well above 3, 4, the pitch and roll pairs
    # balanced, the total at the weight: pure yaw torque, Cm (u1 + u2 - u3 - u4) = 2 N m.
    sc = _hover_scenario()
    fl = Flight(sc, AF, seed=1)
    km = AF.airframe.km_n
    u = np.array([4.43, 4.43, 2.43, 2.43]) / km
    names = _fly(fl, sc, [u] * 100)[1]
    k = next(i for i, n in enumerate(names) if n)
    assert names[k] == "spin" and fl.failure == "spin"
    assert abs(fl.s[11]) > sc.failure.max_yaw_rate_rad_s
    assert all(n == "spin" for n in names[k:])          # a failure stays


def test_a_tilted_touchdown_is_a_tip_over_although_the_ground_levels_the_vehicle():
    # From 0.3 m: a roll kick of 80 ms (motor 3 up, 4 down), then the motors off: it
    # lands rolled by about 0.7 rad, below the in-air tip-over limit of 1.2 rad (and
    # sinking at 2.3 m/s: the tilt is judged first).
    sc = _hover_scenario(initial_pos_m=(0.0, 0.0, 0.3))
    fl = Flight(sc, AF, seed=1)
    hover = AF.airframe.hover_pwm(1.4)
    kick = np.array([hover, hover, 1.6 * hover, 0.4 * hover])
    states, names = _fly(fl, sc, [kick] * 8 + [np.zeros(4)] * 60)
    k = next(i for i, n in enumerate(names) if n)
    assert names[k] == "tip-over"
    assert plant.on_ground(states[k]) and states[k][6] == 0.0    # resting level now
    assert 0.5 < abs(states[k - 1][6]) < 1.2                     # but it landed rolled


def test_scenario_tables_plant_and_failure_load_and_refuse_unknown_keys(tmp_path):
    text = (SCENARIO_DIR / "scenario1.toml").read_text()
    good = tmp_path / "s.toml"
    good.write_text(text + "\n[plant]\nnominal = true\ndelay_ms = 10.0\n"
                    "[plant.battery_pack]\nr_int_ohm = 0.05\n[failure]\nmax_yaw_rate_rad_s = 5.0\n")
    sc = load_scenario(good)
    assert sc.plant.nominal and sc.plant.battery == "map" and sc.plant.delay_ms == 10.0
    assert sc.plant.pack.r_int_ohm == 0.05 and sc.failure.max_yaw_rate_rad_s == 5.0
    assert mismatch.draw(AF.airframe, sc.plant, 1).delay_s == pytest.approx(0.01)
    assert load_scenario(1).plant == mismatch.DEFAULT_PLANT
    for extra, word in (("[plant]\nkm_tool = 0.1\n", "km_tool"),
                        ("[failure]\nmax_spin = 1.0\n", "max_spin"),
                        ("[plantt]\nnominal = true\n", "plantt")):
        bad = tmp_path / "bad.toml"
        bad.write_text(text + "\n" + extra)
        with pytest.raises(ConfigError, match=word):
            load_scenario(bad)
    with pytest.raises(ConfigError, match="delay"):
        with_plant(sc, delay_ms=-1.0)
    assert with_plant(sc, nominal=False).plant.nominal is False

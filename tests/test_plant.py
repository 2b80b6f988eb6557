"""Nonlinear plant (sitl.sim.plant): trim, motor signs, agreement with the design model,
integrator order, motor lag, ground contact and measurements."""
import dataclasses
import math

import numpy as np
import pytest

from companion.core import model
from companion.core.config import N_STATES, load_airframe
from sitl.sim import plant

CFG = load_airframe()
AF, BAT = CFG.airframe, CFG.battery
HEALTHY = plant.Truth(fault=np.ones(4), mass_kg=1.4, voltage_v=12.5)
FAULT_12 = plant.Truth(fault=np.array([0.7, 0.7, 1.0, 1.0]), mass_kg=1.4, voltage_v=12.5)
LOW_BATT = plant.Truth(fault=np.ones(4), mass_kg=1.4, voltage_v=11.7)
HEAVY_LOW = plant.Truth(fault=np.ones(4), mass_kg=1.6, voltage_v=11.7)
# Indices of the plant state.
IX, IVX, IY, IVY, IZ, IVZ, IPHI, IP, ITHETA, IQ, IPSI, IR = range(N_STATES)
T1, T2, T3, T4 = range(12, 16)


def no_drag(af):
    return dataclasses.replace(af, drag_lin_n_s_m=(0.0, 0.0, 0.0),
                               drag_rot_n_m_s_rad=(0.0, 0.0, 0.0))


# --------------------------------------------------------------------------- trim


@pytest.mark.parametrize("truth", [HEALTHY, FAULT_12, LOW_BATT, HEAVY_LOW],
                         ids=["healthy", "fault_0.7_0.7_1_1", "battery_11.7V", "1.6kg_11.7V"])
def test_hover_trim_gives_zero_derivative(truth):
    # Given the trim state and the trim PWM, when the derivative is evaluated,
    # then every one of the 16 rates vanishes.
    s = plant.hover_state(AF, BAT, truth, pos_m=(0.3, -0.2, 1.5))
    u = plant.hover_pwm(AF, BAT, truth)
    np.testing.assert_allclose(plant.derivative(s, u, AF, BAT, truth), 0.0, atol=1e-12)


def test_hover_pwm_independent_reference():
    # u_ci = m g / (4 Km eff_batt l_i), the battery map giving 0.8 at 11.7 V.
    truth = plant.Truth(fault=np.array([0.8, 0.9, 1.0, 1.0]), mass_kg=1.4, voltage_v=11.7)
    expected = 1.4 * 9.81 / (4 * 120.0 * 0.8 * np.array([0.8, 0.9, 1.0, 1.0]))
    np.testing.assert_allclose(plant.hover_pwm(AF, BAT, truth), expected, rtol=1e-12)
    # Trim thrust is m g / 4 on every motor, whatever the faults.
    np.testing.assert_allclose(plant.hover_state(AF, BAT, truth)[12:], 1.4 * 9.81 / 4)


def test_hover_pwm_refuses_impossible_trim():
    with pytest.raises(ValueError):
        plant.hover_pwm(AF, BAT, plant.Truth(np.array([0.0, 1, 1, 1]), 1.4, 12.5))
    with pytest.raises(ValueError):   # needs more than pwm_max
        plant.hover_pwm(AF, BAT, plant.Truth(np.array([0.3, 1, 1, 1]), 1.4, 12.5))


def test_hover_holds_over_time():
    truth = FAULT_12
    s0 = plant.hover_state(AF, BAT, truth)
    s1 = plant.advance(s0, plant.hover_pwm(AF, BAT, truth), 2.0, 2000, AF, BAT, truth)
    np.testing.assert_allclose(s1, s0, atol=1e-9)


def test_battery_effectiveness_clamped():
    assert plant.battery_eff(BAT, 13.5) == 1.0
    assert plant.battery_eff(BAT, 11.7) == pytest.approx(0.8)
    assert plant.battery_eff(BAT, 5.0) == 0.0


def test_input_saturated():
    truth = HEALTHY
    s = plant.hover_state(AF, BAT, truth)
    d_hi = plant.derivative(s, [1.0, 1.0, 1.0, 1.0], AF, BAT, truth)
    d_max = plant.derivative(s, [AF.pwm_max] * 4, AF, BAT, truth)
    d_lo = plant.derivative(s, [-1.0, -1.0, -1.0, -1.0], AF, BAT, truth)
    d_zero = plant.derivative(s, [0.0] * 4, AF, BAT, truth)
    np.testing.assert_array_equal(d_hi, d_max)
    np.testing.assert_array_equal(d_lo, d_zero)
    np.testing.assert_array_equal(plant.saturate([-0.1, 0.02, 0.07, 0.05], AF),
                                  [0.0, 0.02, AF.pwm_max, 0.05])


# --------------------------------------------------------------------------- motor signs


def _rates_with_extra_thrust(extra):
    s = plant.hover_state(AF, BAT, HEALTHY)
    s[12:] += np.asarray(extra, dtype=float)
    # Command the same thrust, so the lag states stay where they are.
    u = s[12:] / AF.km_n
    return plant.derivative(s, u, AF, BAT, HEALTHY)


def test_motor_2_pitches_nose_up_and_motor_1_nose_down():
    # Paper frame: positive theta is nose down (x'' = g theta), so nose up is theta'' < 0.
    assert _rates_with_extra_thrust([0, 0.5, 0, 0])[IQ] < 0.0
    assert _rates_with_extra_thrust([0.5, 0, 0, 0])[IQ] > 0.0


def test_motor_3_rolls_positive_motor_4_negative():
    # Left motor (3) up: right side down, positive roll in the paper frame.
    assert _rates_with_extra_thrust([0, 0, 0.5, 0])[IP] > 0.0
    assert _rates_with_extra_thrust([0, 0, 0, 0.5])[IP] < 0.0


def test_yaw_sign_of_equation_2():
    # u_psi = Cm (u1 + u2 - u3 - u4): the clockwise pair (1, 2) yaws positive (z up).
    assert _rates_with_extra_thrust([0.5, 0.5, 0, 0])[IR] > 0.0
    assert _rates_with_extra_thrust([0, 0, 0.5, 0.5])[IR] < 0.0


def test_more_pwm_on_motor_2_tilts_nose_up_and_flies_south():
    # Through the whole chain PWM -> lag -> torque -> attitude -> translation.
    truth = HEALTHY
    s = plant.hover_state(AF, BAT, truth)
    u = plant.hover_pwm(AF, BAT, truth)
    u[1] += 0.0005
    u[0] -= 0.0005
    s1 = plant.advance(s, u, 0.5, 500, AF, BAT, truth)
    assert s1[ITHETA] < 0.0
    assert s1[IVX] < 0.0          # x is north: nose up flies backwards, south


# --------------------------------------------------------------------------- design model


def _jacobian(f, x0, eps):
    cols = []
    for k in range(len(x0)):
        dx = np.zeros_like(x0)
        dx[k] = eps
        cols.append((f(x0 + dx) - f(x0 - dx)) / (2 * eps))
    return np.stack(cols, axis=1)


@pytest.mark.parametrize("truth", [HEALTHY, FAULT_12, LOW_BATT],
                         ids=["healthy", "fault_12", "battery_11.7V"])
def test_design_model_is_the_plant_jacobian_at_hover(truth):
    af = no_drag(AF)
    s0 = plant.hover_state(af, BAT, truth)
    u0 = plant.hover_pwm(af, BAT, truth)
    J = _jacobian(lambda s: plant.derivative(s, u0, af, BAT, truth), s0, 1e-6)
    # The 12 states: A of (7).
    np.testing.assert_allclose(J[:12, :12], model.state_matrix(af), atol=1e-7)
    # Thrust states mapped back to PWM: steady thrust = Km eff_batt l_i u_ci.
    eff = plant.battery_eff(BAT, truth.voltage_v) * truth.fault
    B_plant = J[:12, 12:] * (af.km_n * eff)
    B_model = model.input_matrix(af, truth.mass_kg, eff, scaled=False)
    np.testing.assert_allclose(B_plant, B_model, rtol=1e-7, atol=1e-7)
    # The lag rows: -omega_m on the thrust, omega_m Km eff on the PWM.
    np.testing.assert_allclose(J[12:, 12:], -af.omega_m_rad_s * np.eye(4), atol=1e-7)
    Ju = _jacobian(lambda u: plant.derivative(s0, u, af, BAT, truth), u0, 1e-7)
    np.testing.assert_allclose(Ju[12:], np.diag(af.omega_m_rad_s * af.km_n * eff), rtol=1e-6)
    np.testing.assert_allclose(Ju[:12], 0.0, atol=1e-6)


def test_with_drag_the_jacobian_differs_only_by_the_drag_terms():
    truth = HEALTHY
    s0 = plant.hover_state(AF, BAT, truth)
    u0 = plant.hover_pwm(AF, BAT, truth)
    J = _jacobian(lambda s: plant.derivative(s, u0, AF, BAT, truth), s0, 1e-6)
    k1, k2, k3 = AF.drag_lin_n_s_m
    k4, k5, k6 = AF.drag_rot_n_m_s_rad
    drag = np.zeros((12, 12))
    for vel, coef in ((IVX, k1 / 1.4), (IVY, k2 / 1.4), (IVZ, k3 / 1.4),
                      (IP, k4 / AF.ix_kg_m2), (IQ, k5 / AF.iy_kg_m2), (IR, k6 / AF.iz_kg_m2)):
        drag[vel, vel] = -coef
    np.testing.assert_allclose(J[:12, :12] - model.state_matrix(AF), drag, atol=1e-7)


# --------------------------------------------------------------------------- integration


def _busy_state():
    s = np.zeros(16)
    s[:12] = [0.5, 0.4, -0.3, -0.6, 5.0, 0.8, 0.2, 0.3, -0.15, -0.2, 0.5, 0.4]
    s[12:] = [3.0, 4.0, 3.5, 2.5]
    return s


def test_rk4_is_fourth_order():
    # Given a trajectory away from trim, when dt is halved, the error against a much
    # finer solution falls by about 2**4 = 16.
    truth = FAULT_12
    s0, u, T = _busy_state(), np.array([0.03, 0.02, 0.035, 0.025]), 1.0
    ref = plant.advance(s0, u, T, 2560, AF, BAT, truth)
    errs = [np.max(np.abs(plant.advance(s0, u, T, n, AF, BAT, truth) - ref))
            for n in (40, 80, 160)]
    for coarse, fine in zip(errs, errs[1:]):
        assert 12.0 < coarse / fine < 20.0, errs


def test_rk4_step_matches_advance_one_substep():
    truth = FAULT_12
    s0, u = _busy_state(), np.array([0.03, 0.02, 0.035, 0.025])
    np.testing.assert_array_equal(plant.rk4_step(s0, u, 1e-3, AF, BAT, truth),
                                  plant.advance(s0, u, 1e-3, 1, AF, BAT, truth))


def test_motor_lag_reaches_63_percent_after_one_time_constant():
    truth = LOW_BATT
    s0 = np.zeros(16)
    s0[IZ] = 10.0
    u = np.array([0.01, 0.02, 0.03, 0.04])
    tau = 1.0 / AF.omega_m_rad_s
    s1 = plant.advance(s0, u, tau, 200, AF, BAT, truth)
    final = AF.km_n * 0.8 * u
    np.testing.assert_allclose(s1[12:] / final, 1.0 - math.exp(-1.0), rtol=1e-9)


# --------------------------------------------------------------------------- ground


def test_resting_on_ground_with_zero_thrust_stays():
    truth = HEALTHY
    s0 = np.zeros(16)
    s0[IPSI] = 0.3
    s1 = plant.advance(s0, np.zeros(4), 1.0, 1000, AF, BAT, truth)
    np.testing.assert_array_equal(s1[[IX, IVX, IY, IVY, IZ, IVZ, IPHI, IP, ITHETA, IQ]], 0.0)
    assert s1[IPSI] == 0.3 and s1[IR] == 0.0
    assert plant.on_ground(s1)


def test_ground_below_hover_thrust_stays_level():
    # Thrust below weight, with a roll and pitch torque: the gear holds the vehicle.
    truth = HEALTHY
    s0 = np.zeros(16)
    u = np.array([0.02, 0.01, 0.025, 0.005])
    s1 = plant.advance(s0, u, 1.0, 1000, AF, BAT, truth)
    np.testing.assert_array_equal(s1[:12], 0.0)


def test_full_thrust_lifts_off():
    truth = HEALTHY
    s0 = np.zeros(16)
    s1 = plant.advance(s0, np.full(4, AF.pwm_max), 1.0, 1000, AF, BAT, truth)
    assert s1[IZ] > 0.1 and s1[IVZ] > 0.0
    assert not plant.on_ground(s1)


def test_ground_contact_projection():
    # Below ground moving down: rest. At ground lifting off: only z set to 0.
    s = _busy_state()
    s[IZ], s[IVZ] = -0.01, -1.0
    r = plant.ground_contact(s, AF, 1.4)
    assert r[IZ] == 0.0 and r[IVZ] == 0.0 and r[IPHI] == 0.0 and r[IPSI] == s[IPSI]
    np.testing.assert_array_equal(r[12:], s[12:])
    s2 = np.zeros(16)
    s2[IVZ] = 0.5
    s2[12:] = 6.0                       # 24 N > 1.4 kg * g
    np.testing.assert_array_equal(plant.ground_contact(s2, AF, 1.4), s2)
    s3 = _busy_state()                  # airborne: unchanged
    np.testing.assert_array_equal(plant.ground_contact(s3, AF, 1.4), s3)


def test_impact_flagged_for_a_fall_not_for_a_rest():
    truth = HEALTHY
    s = np.zeros(16)
    s[IZ] = 1.0                          # dropped from 1 m with the motors off
    hard = False
    for _ in range(100):                 # 1 s at the 100 Hz control period
        s_next = plant.advance(s, np.zeros(4), 0.01, 10, AF, BAT, truth)
        hard |= plant.impact(s, s_next)
        s = s_next
    assert hard and plant.on_ground(s)
    rest = np.zeros(16)
    assert not plant.impact(rest, plant.advance(rest, np.zeros(4), 0.01, 10, AF, BAT, truth))


def test_slow_touchdown_is_not_an_impact():
    s = np.zeros(16)
    s[IZ], s[IVZ] = 0.005, -0.5
    s[12:] = 1.4 * 9.81 / 4
    u = np.full(4, s[12] / AF.km_n)
    s1 = plant.advance(s, u, 0.02, 20, AF, BAT, HEALTHY)
    assert plant.on_ground(s1) and not plant.impact(s, s1)


# --------------------------------------------------------------------------- sensors


def test_measure_reproducible_noise_and_nan():
    s = _busy_state()
    std = np.linspace(0.005, 0.05, 12)
    idx = [0, 2, 4, 6, 8, 10]
    a = plant.measure(s, np.random.default_rng(7), std, idx)
    b = plant.measure(s, np.random.default_rng(7), std, idx)
    np.testing.assert_array_equal(a, b)
    assert np.all(np.isnan(a[[1, 3, 5, 7, 9, 11]]))
    assert np.all(np.isfinite(a[idx]))
    rng = np.random.default_rng(11)
    samples = np.array([plant.measure(s, rng, std, range(12)) for _ in range(20000)])
    err = samples - s[:12]
    # Standard error of a std estimate from n samples is std / sqrt(2 n) ~ 0.5 %.
    np.testing.assert_allclose(err.std(axis=0), std, rtol=0.03)
    np.testing.assert_allclose(err.mean(axis=0), 0.0, atol=4 * std.max() / math.sqrt(20000))


def test_measure_needs_a_generator():
    with pytest.raises(TypeError):
        plant.measure(_busy_state(), None, np.full(12, 0.01), range(12))


def test_truth_validates():
    with pytest.raises(ValueError):
        plant.Truth(fault=np.array([1.2, 1, 1, 1]), mass_kg=1.4, voltage_v=12.5)
    with pytest.raises(ValueError):
        plant.Truth(fault=np.ones(3), mass_kg=1.4, voltage_v=12.5)
    with pytest.raises(ValueError):
        plant.Truth(fault=np.ones(4), mass_kg=0.0, voltage_v=12.5)


def test_sense_draws_the_states_then_the_voltage():
    # Given one seed, when sense is called, then its readings are plant.measure's with
    # the same stream, followed by exactly one more standard normal for the voltage.
    from sitl.sim.sensing import VOLTAGE_NOISE_STD_V, sense
    s, std, idx = _busy_state(), np.linspace(0.005, 0.05, 12), [0, 2, 4, 6, 8, 10]
    got = sense(s, 12.3, np.random.default_rng(5), std, idx)
    ref_rng = np.random.default_rng(5)
    x = plant.measure(s, ref_rng, std, idx)
    np.testing.assert_array_equal(got.x_paper_noisy, x)
    assert got.voltage_v == 12.3 + VOLTAGE_NOISE_STD_V * ref_rng.standard_normal()


def test_runner_measures_as_sense_does(monkeypatch):
    # Given an in-process run (sitl.sim.runner), whatever form its sensing takes, when
    # each step's Generator state before its measurement is replayed through
    # sitl.sim.sensing.sense, then sense gives the Measurement the runner built, bit for
    # bit, and leaves the Generator where the runner's next step found it (the same
    # draws in the same order); the vehicle measures through sense.
    from conftest import ROOT
    from companion.core import config as cfg
    from companion.core.gainfile import load_gains
    from sitl.sim import runner
    from sitl.sim.scenario_config import load_scenario, truth_at, with_plant
    from sitl.sim.sensing import sense
    # The map battery (nominal plant): the voltage read is the scripted one.
    sc = with_plant(dataclasses.replace(load_scenario(3), duration_s=0.3), nominal=True)
    before, made = [], []
    real_measure, real_meas = plant.measure, runner.Measurement

    def measure(s, rng, noise_std, measured_idx):
        before.append((np.array(s, dtype=float), rng.bit_generator.state, rng))
        return real_measure(s, rng, noise_std, measured_idx)

    def measurement(**kw):
        made.append(kw)
        return real_meas(**kw)
    monkeypatch.setattr(plant, "measure", measure)
    monkeypatch.setattr(runner, "Measurement", measurement)
    runner.run(sc, "baseline", 4, cfg.load_airframe(), cfg.load_controller(),
               load_gains(ROOT / "gains" / sc.gains))
    monkeypatch.undo()                    # sense below measures unrecorded
    assert len(before) == len(made) == int(round(sc.duration_s * sc.control_hz)) + 1
    std = np.asarray(sc.noise.std, dtype=float)
    for k, ((s, state, rng), meas) in enumerate(zip(before, made)):
        replay = np.random.Generator(type(rng.bit_generator)())
        replay.bit_generator.state = state
        got = sense(s, truth_at(sc, meas["t_s"]).voltage_v, replay, std,
                    sc.noise.measured_idx)
        assert got.x_paper_noisy.tobytes() == np.asarray(meas["x"]).tobytes(), k
        assert got.voltage_v == meas["voltage_v"], k
        if k + 1 < len(before):
            assert replay.bit_generator.state == before[k + 1][1], k

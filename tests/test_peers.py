"""The peers lpv is compared with (companion.core.controllers): alloc-only, the LQR
baseline, ArduPilot's voltage compensation chain, the unclipped oracle.

Given each peer flown on the linear model (conftest.linear_plant) with the shipped gain
files, when a fault, a payload announcement or a voltage drop happens, then: alloc-only
keeps the baseline's gain while its trim and allocation follow the estimate; the
baseline gain is the Riccati solution of the design weights (checked against an
independent solve through the Hamiltonian's stable subspace); voltage-comp's factor at
11.7 V is ArduPilot's 12.6 / 11.7; the oracle allocates on the true, unclipped
effectiveness (a motor at 0 included) and takes the scheduled gain at once.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

import conftest
from companion.core import model, voltage
from companion.core.control import (Measurement, OracleTruth, Setpoint, control_step,
                                    initial_state, make_params)
from companion.core.control_plain import control_step_plain
from companion.core.controllers import ALL_CONTROLLERS, CONTROLLER_SPECS, controller_spec
from companion.core.gainfile import load_gains
from sitl.sim.scenario_cmd import parse_controllers

DT = 0.01
GAINS = conftest.ROOT / "gains"
SHIPPED = sorted(GAINS.glob("*.json"))
SP = Setpoint(np.array([0.0, 0.0, 1.0]), np.zeros(3), 0.0)


def _hover(af, mass=1.4):
    z = np.zeros(16)
    z[4] = 1.0
    z[12:] = af.hover_pwm(mass)
    return z


def _fly(p, af, fault, steps, t_fault=60, payload_step=None, voltage_v=12.4, plain=False):
    """Closed loop on the linear model with `fault` from step t_fault: the outputs."""
    plants = {False: conftest.linear_plant(af, 1.4, np.ones(4), DT),
              True: conftest.linear_plant(af, 1.4, fault, DT)}
    z, s, outs = _hover(af), None, []
    for k in range(steps):
        meas = Measurement(k * DT, z[:12].copy(), voltage_v,
                           0.2 if k == payload_step else math.nan)
        oracle = OracleTruth(fault if k >= t_fault else np.ones(4), 1.4, voltage_v)
        s = s or initial_state(p, meas)
        out, s = (control_step_plain if plain else control_step)(s, meas, SP, p, DT, oracle)
        outs.append(out)
        F, G, d = plants[k >= t_fault]
        z = F @ z + G @ out.u_pwm + d
    return outs


def hamiltonian_lqr(A, B, q, r):
    """-R^-1 B' P with P from the stable invariant subspace of the Hamiltonian
    [[A, -B R^-1 B'], [-Q, -A']] (P = U21 U11^-1): a Riccati solve independent of
    scipy's solve_continuous_are."""
    n = A.shape[0]
    Ri = np.diag(1.0 / np.asarray(r))
    H = np.block([[A, -B @ Ri @ B.T], [-np.diag(q), -A.T]])
    lam, V = np.linalg.eig(H)
    U = V[:, lam.real < 0]
    assert U.shape[1] == n
    P = np.real(U[n:] @ np.linalg.inv(U[:n]))
    return -Ri @ B.T @ (P + P.T) / 2


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_baseline_is_the_riccati_gain_of_the_design_weights(path, airframe_cfg,
                                                           controller_cfg):
    # Given a shipped gain file, the baseline gain it records and that the baseline step
    # flies are the LQR gain of its Q, R at the healthy vertex and nominal mass, on its
    # design model (with rotor states: model.augmented_lag, the gain split into the part
    # on x_a and the rotor gain in motor space).
    gs = load_gains(path)
    mass, eff = gs.baseline_point
    assert mass == gs.nominal_mass_kg and np.array_equal(eff, np.ones(4))
    plant = model.augmented_lag if gs.K_rotor is not None else model.augmented
    Aa, Ba, _ = plant(airframe_cfg.airframe, mass, eff, scaled=True)
    import json
    doc = json.loads(Path(path).read_text())
    K_ref, K_rotor_ref = model.rotor_gain(airframe_cfg.airframe,
                                          hamiltonian_lqr(Aa, Ba, doc["Q"], doc["R"]))
    np.testing.assert_allclose(gs.K_baseline, K_ref, rtol=0, atol=1e-7 * np.abs(K_ref).max())
    if K_rotor_ref is not None:
        np.testing.assert_allclose(gs.K_rotor_baseline, K_rotor_ref, rtol=0,
                                   atol=1e-7 * np.abs(K_rotor_ref).max())
    for kind in ("baseline", "voltage-comp", "alloc-only"):
        p = make_params(kind, airframe_cfg, controller_cfg, gs, DT, 1.6)
        assert np.array_equal(p.K_b, gs.K_baseline)


def test_alloc_only_keeps_the_gain_and_follows_the_estimate(airframe_cfg, controller_cfg):
    # Given alloc-only flying through a 30 % loss on motors 1 and 2 and a payload
    # announcement, its gain is the baseline's at every step, while the effectiveness
    # it allocates with follows the fault estimate and the trim the announced mass
    # (scenario 2's gains: their mass range takes the announcement).
    af = airframe_cfg.airframe
    gs = load_gains(GAINS / "scenario2.json")
    p = make_params("alloc-only", airframe_cfg, controller_cfg, gs, DT, 1.4)
    fault = np.array([0.7, 0.7, 1.0, 1.0])
    outs = _fly(p, af, fault, 320, t_fault=50, payload_step=300)
    assert all(np.array_equal(o.K, gs.K_baseline) and np.array_equal(o.G, p.G_b) for o in outs)
    assert outs[-1].detected
    late = outs[280]
    assert np.all(np.abs(late.eff_used[:2] - 0.7) < 0.05) and np.all(late.eff_used[2:] > 0.95)
    np.testing.assert_array_equal(late.eff_used, late.eff_v * late.l_hat)
    assert outs[299].mass_kg == 1.4 and outs[300].mass_kg == pytest.approx(af.mass_kg + 0.2)
    # lpv on the same loop does schedule its gain: the two kinds differ there
    lpv = _fly(make_params("lpv", airframe_cfg, controller_cfg, gs, DT, 1.4), af, fault, 120,
               t_fault=50)
    assert not np.array_equal(lpv[-1].K, gs.K_baseline)


def test_alloc_only_allocation_meets_the_baselines_wrench(airframe_cfg, controller_cfg):
    # Given alloc-only steps before and after the detection, whenever the allocation is
    # not saturated, Km Mix diag(eff_used) u = [m g, 0, 0, 0] + G_b x_a (+ the rotor
    # term G_b_rotor (eff_used / l_b) (lag - u_trim) / pwm_max) exactly: the baseline's
    # wrench, delivered by motors believed weakened.
    af = airframe_cfg.airframe
    gs = load_gains(GAINS / "scenario1.json")
    p = make_params("alloc-only", airframe_cfg, controller_cfg, gs, DT, 1.4)
    fault = np.array([0.7, 0.7, 1.0, 1.0])
    plants = {False: conftest.linear_plant(af, 1.4, np.ones(4), DT),
              True: conftest.linear_plant(af, 1.4, fault, DT)}
    z, s, checked, weakened = _hover(af), None, 0, 0
    for k in range(250):
        meas = Measurement(k * DT, z[:12].copy(), 12.4)
        s = s or initial_state(p, meas)
        out, s_new = control_step(s, meas, SP, p, DT)
        if not out.saturated:
            x_err = out.x_hat - np.array([0, 0, 0, 0, 1.0, 0, 0, 0, 0, 0, 0, 0])
            w = p.G_b @ np.concatenate((s.eps, x_err))
            weight = out.mass_kg * af.gravity_m_s2
            u_trim = weight * np.linalg.inv(p.km_mix)[:, 0] / out.eff_used
            w += p.G_b_rotor @ (out.eff_used / p.l_b * (s_new.lag - u_trim) / af.pwm_max)
            w[0] += weight
            np.testing.assert_allclose((p.km_mix * out.eff_used[None, :]) @ out.u_pwm, w,
                                       rtol=1e-9, atol=1e-9)
            checked += 1
            weakened += bool(out.eff_used[0] < 0.8)
        s = s_new
        z = plants[k >= 50][0] @ z + plants[k >= 50][1] @ out.u_pwm + plants[k >= 50][2]
    assert checked > 200 and weakened > 50


def test_voltage_comp_factor_is_ardupilots(controller_cfg):
    # Hand-computed at 11.7 V with MOT_BAT_VOLT_MAX 12.6 V, MOT_THST_EXPO 0.65:
    # v = 11.7 / 12.6 = 0.928571..., lift_max = 0.35 v + 0.65 v^2 = 0.885459...,
    # 1 / lift_max = 1.129358..., and the whole chain on a thrust-linear command 1 / v.
    t = controller_cfg.voltage_comp
    assert (t.v_max_v, t.v_min_v, t.expo) == (12.6, 9.9, 0.65)
    v = voltage.comp_ratio(t, 11.7)
    assert v == pytest.approx(0.9285714285714286, abs=1e-15)
    lift = voltage.lift_max(t, v)
    assert lift == pytest.approx(0.8854591836734694, abs=1e-12)
    assert voltage.compensation_gain(lift) == pytest.approx(1.129357533851916, abs=1e-12)
    assert voltage.command_scale(t, v) == pytest.approx(12.6 / 11.7, abs=1e-12)
    assert round(voltage.command_scale(t, v), 3) == 1.077
    # the curve inverse with expo: throttle t solves (1 - e) t + e t^2 = lift thrust
    thr = voltage.thrust_curve_and_volt_scaling(0.65, 1.0, 1.0, 0.5)
    assert thr == pytest.approx(0.64822003, abs=1e-8)   # (-0.35 + sqrt(1.4225)) / 1.3
    assert 0.35 * thr + 0.65 * thr ** 2 == pytest.approx(0.5, abs=1e-12)
    # and 1 / v outside: a pack at 0.9 of full voltage needs 1/0.9 of the throttle
    assert voltage.thrust_curve_and_volt_scaling(0.65, 1.0, 0.9, 0.5) == \
        pytest.approx(thr / 0.9, abs=1e-12)
    assert voltage.compensation_gain(0.0) == 1.0


def test_voltage_comp_step_scales_baselines_command(airframe_cfg, controller_cfg):
    # Given the same state and a pack at 11.7 V (the filter starts on the first reading),
    # voltage-comp's command is the baseline's times 12.6 / 11.7.
    af = airframe_cfg.airframe
    gs = load_gains(GAINS / "scenario1.json")
    x = _hover(af)[:12]
    x[4] = 0.97
    u = {}
    for kind in ("baseline", "voltage-comp"):
        p = make_params(kind, airframe_cfg, controller_cfg, gs, DT, 1.4)
        m = Measurement(0.0, x, 11.7)
        out, _ = control_step(initial_state(p, m), m, SP, p, DT)
        u[kind] = out.u_pwm
    assert np.all(u["baseline"] * 12.6 / 11.7 < af.pwm_max)
    np.testing.assert_allclose(u["voltage-comp"], u["baseline"] * 12.6 / 11.7, rtol=1e-12)


@pytest.mark.parametrize("fault", [[0.2, 1.0, 1.0, 1.0], [0.0, 1.0, 1.0, 1.0]])
def test_oracle_is_not_clipped_and_switches_at_once(airframe_cfg, controller_cfg, fault):
    # Given the oracle told of a fault below the estimator's eff_min (0.4), or of a
    # motor at 0, it allocates on exactly the true effectiveness (battery x fault),
    # its command stays finite and in range, and from the fault on its gain is the
    # scheduled one (switch factor 0, no (50)); the plain step agrees.
    af = airframe_cfg.airframe
    fault = np.array(fault)
    gs = load_gains(GAINS / "scenario1.json")
    p = make_params("oracle", airframe_cfg, controller_cfg, gs, DT, 1.4)
    assert controller_cfg.estimator.eff_min > 0.2
    outs = _fly(p, af, fault, 90, t_fault=50, voltage_v=12.5)
    plain = _fly(p, af, fault, 90, t_fault=50, voltage_v=12.5, plain=True)
    for o, q in zip(outs, plain):
        np.testing.assert_allclose(o.u_pwm, q.u_pwm, rtol=0, atol=1e-10)
        np.testing.assert_array_equal(o.eff_used, q.eff_used)
        np.testing.assert_allclose(o.G, q.G, rtol=0, atol=1e-10)
    eff_b = min(max(af_battery_eff(airframe_cfg, 12.5), 0.0), 1.0)
    for k, o in enumerate(outs):
        assert np.all(np.isfinite(o.u_pwm)) and np.all((0 <= o.u_pwm) & (o.u_pwm <= af.pwm_max))
        if k >= 50:
            np.testing.assert_array_equal(o.eff_used, eff_b * fault)
            assert o.detected and o.switch_factor == 0.0
            G_sched = (p.km_mix_v * (o.mu @ p.vertex_eff)[None, :]) @ o.K
            np.testing.assert_allclose(o.G, G_sched, rtol=1e-14, atol=1e-14)


def af_battery_eff(af_cfg, v):
    return af_cfg.battery.eff(v)


@pytest.mark.parametrize("kind", ["baseline", "voltage-comp", "alloc-only"])
def test_fixed_gain_kinds_plain_and_fast_agree_on_a_shipped_file(airframe_cfg,
                                                                 controller_cfg, kind):
    # Given the LQR baseline of a shipped file (not the in-memory LQR sets of the other
    # plain/fast tests), a voltage below the map and a fault, the fast step is the plain.
    gs = load_gains(GAINS / "scenario2.json")
    p = make_params(kind, airframe_cfg, controller_cfg, gs, DT, 1.4)
    fault = np.array([0.6, 1.0, 1.0, 1.0])
    fast = _fly(p, airframe_cfg.airframe, fault, 150, t_fault=40, voltage_v=11.9)
    plain = _fly(p, airframe_cfg.airframe, fault, 150, t_fault=40, voltage_v=11.9, plain=True)
    for o, q in zip(fast, plain):
        np.testing.assert_allclose(o.u_pwm, q.u_pwm, rtol=0, atol=1e-10)
        np.testing.assert_array_equal(o.K, q.K)
        np.testing.assert_allclose(o.eff_used, q.eff_used, rtol=0, atol=1e-10)


def test_the_table_drives_controller_all():
    # `--controller all` flies the table's in_all rows in the table's order: five kinds,
    # alloc-only between voltage-comp and lpv.
    assert parse_controllers("all") == list(ALL_CONTROLLERS)
    assert list(ALL_CONTROLLERS) == [s.name for s in CONTROLLER_SPECS if s.in_all]
    assert list(ALL_CONTROLLERS) == ["baseline", "voltage-comp", "alloc-only", "lpv", "oracle"]
    spec = controller_spec("alloc-only")
    assert spec.scheduled and spec.estimates_faults and not spec.schedules_gain

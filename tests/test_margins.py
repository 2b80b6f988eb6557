"""Sampled-loop margins against analytic cases and a brute-force delayed simulation."""
import math

import numpy as np
import pytest
from scipy.linalg import expm

from companion.core import margins
from sitl.sim.actuation import Actuator

K_GAIN = 10.0
A1, B1, K1 = np.array([[0.0]]), np.array([[1.0]]), np.array([[-K_GAIN]])


def test_integrator_delay_margin_is_pi_over_2k_less_the_hold():
    dt = 1e-3
    d = margins.delay_margin(A1, B1, K1, dt, max_delay_s=0.5, step_s=4e-3)
    # continuous x' = -k x(t - d) loses stability at d = pi / (2k); the hold adds dt / 2
    assert d == pytest.approx(math.pi / (2 * K_GAIN) - dt / 2, abs=1.5e-3)


def test_integrator_phase_and_gain_margin_with_delay():
    dt, d = 1e-3, 0.05
    gm, pm = margins.loop_margins(A1, B1, K1, dt, d, channel=0, n_freq=20000)
    eff = d + dt / 2
    # L(s) = k e^{-s d} / s: unity gain at w = k, phase -90 - k d; -180 at w = pi / (2 d)
    assert pm == pytest.approx(90.0 - math.degrees(K_GAIN * eff), abs=0.5)
    assert gm == pytest.approx((math.pi / (2 * eff)) / K_GAIN, rel=0.02)


def test_delayed_system_matches_a_simulation_through_the_actuation_queue():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(3, 3)) - 2.0 * np.eye(3)
    B = rng.normal(size=(3, 2))
    dt = 0.01
    for delay in (0.0, 0.004, 0.01, 0.017, 0.03):
        F, H, n_line = margins.delayed_system(A, B, dt, delay)
        xi = np.zeros(F.shape[0])
        x = np.zeros(3)
        act = Actuator(np.zeros(2), delay)
        for k in range(12):
            u = rng.normal(size=2)
            act.push(k * dt, u)
            for dur, uu in act.segments(k * dt, (k + 1) * dt):
                M = np.zeros((5, 5))
                M[:3, :3], M[:3, 3:] = A * dur, B * dur
                E = expm(M)
                x = E[:3, :3] @ x + E[:3, 3:] @ uu
            xi = F @ xi + H @ u
            assert np.allclose(xi[:3], x, atol=1e-10), (delay, k)


def test_motor_lag_costs_delay_margin_and_a_slower_gain_buys_it_back():
    dt = 0.01
    A, B = margins.with_motor_lag(A1, B1, 15.0)
    K_lag = np.zeros((1, 2))
    K_lag[0, 0] = -K_GAIN
    d_lag = margins.delay_margin(A, B, K_lag, dt)
    assert d_lag < margins.delay_margin(A1, B1, K1, dt)
    K_slow = K_lag * 0.3
    assert margins.delay_margin(A, B, K_slow, dt) > d_lag
    assert margins.damping(A, B, K_slow, dt, 0.0) > margins.damping(A, B, K_lag, dt, 0.0)


def test_gain_file_report_margins_are_where_the_flown_loop_loses_stability():
    from companion.core.config import load_airframe
    from companion.core.gainfile import load_gains
    from companion.core.model import augmented
    root = __import__("pathlib").Path(__file__).resolve().parents[1]
    af = load_airframe().airframe
    gs = load_gains(root / "gains" / "scenario2.json")
    rows = margins.gain_report(gs, af, 0.01, 0.005)
    assert len(rows) == len(gs.vertices) + 1 and rows[-1]["gain"] == "baseline"
    assert gs.K_rotor is not None          # designed on the model with the motor lag
    for row, vx, K, Kr in zip(rows, gs.vertices, gs.K, gs.K_rotor):
        A, B, _ = augmented(af, vx.mass_kg, vx.eff, scaled=True)
        Al, Bl = margins.with_motor_lag(A, B, af.omega_m_rad_s)
        K_lag = np.hstack([K, np.zeros((4, 4))])
        ml = (Kr, af.omega_m_rad_s)            # the rotor gain acts on the own rotor model
        d = row["delay_margin_ms"] * 1e-3
        for f, stable in ((0.97, True), (1.03, False)):
            rho = margins.spectral_radius(margins.closed_loop(Al, Bl, K_lag, 0.01, f * d, ml))
            assert (rho < 1) == stable, (row["gain"], f, rho)
        for axis in margins.CHANNELS:
            gm, pm = row[axis]
            assert gm > 1 and pm > 0          # stable at 5 ms: some margin on every axis
    # the weaker gain of a faulted vertex leaves more delay margin than the healthy one
    healthy = [r for r, v in zip(rows, gs.vertices) if np.all(v.eff == 1.0)]
    faulted = [r for r, v in zip(rows, gs.vertices) if np.all(v.eff < 1.0)]
    assert min(r["delay_margin_ms"] for r in faulted) > max(r["delay_margin_ms"] for r in healthy)


def test_verify_margins_reports_every_gain_and_refuses_a_bad_rate():
    import subprocess
    import sys
    root = __import__("pathlib").Path(__file__).resolve().parents[1]
    f = str(root / "gains" / "scenario1.json")
    res = subprocess.run([sys.executable, "-m", "companion.cli", "verify", f, "--margins"],
                         cwd=root, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    lines = [ln for ln in res.stdout.splitlines() if "delay margin " in ln
             and "PASS" not in ln and "FAIL" not in ln]
    assert len(lines) == 3 and lines[-1].strip().startswith("baseline")   # 2 vertices + K_b
    bad = subprocess.run([sys.executable, "-m", "companion.cli", "verify", f, "--margins",
                          "--rate-hz", "0"], cwd=root, capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1


def test_rotor_model_loop_matches_a_simulation_of_the_controller_and_the_queue():
    """loop_matrices with model_lag: the controller feeds back its own first-order model
    of the rotors, driven by the commands it computes, while the plant (with its own
    lag) gets them through the actuation queue; propagating z must give the same plant
    state and the same commands as simulating both sides step by step."""
    rng = np.random.default_rng(5)
    A0 = rng.normal(size=(2, 2)) - 2.0 * np.eye(2)
    B0 = rng.normal(size=(2, 2))
    om, dt = 15.0, 0.01
    A, B = margins.with_motor_lag(A0, B0, om)
    K = np.hstack([rng.normal(size=(2, 2)) * 0.3, np.zeros((2, 2))])
    K_rotor = rng.normal(size=(2, 2)) * 0.3
    e = math.exp(-om * dt)
    for delay in (0.0, 0.006, 0.02):
        M = margins.closed_loop(A, B, K, dt, delay, model_lag=(K_rotor, om))
        z = np.zeros(M.shape[0])
        z[:4] = x = rng.normal(size=4)
        t_hat = np.zeros(2)
        act = Actuator(np.zeros(2), delay)
        for k in range(15):
            u = K @ x + K_rotor @ t_hat           # the controller's command
            act.push(k * dt, u)
            for dur, uu in act.segments(k * dt, (k + 1) * dt):
                E = expm(np.block([[A * dur, B * dur], [np.zeros((2, 6))]]))
                x = E[:4, :4] @ x + E[:4, 4:] @ uu
            t_hat = e * t_hat + (1.0 - e) * u
            z = M @ z
            assert np.allclose(z[:4], x, atol=1e-9), (delay, k)
            assert np.allclose(z[-2:], t_hat, atol=1e-9), (delay, k)


def test_rotor_feedback_buys_delay_margin_at_the_same_gain_on_the_plant_state():
    """A rotor gain from the lag-aware Riccati design keeps the first-order loop's gain
    on x but adds its own-model feedback: more delay margin than the lag-blind gain."""
    import scipy.linalg
    om, dt = 15.0, 0.01
    A, B = margins.with_motor_lag(A1, B1, om)
    P = scipy.linalg.solve_continuous_are(A, B, np.diag([100.0, 1e-3]), np.eye(1))
    K_full = -B.T @ P
    K = np.array([[K_full[0, 0], 0.0]])
    blind = margins.delay_margin(A, B, K, dt)
    aware = margins.delay_margin(A, B, K, dt, model_lag=(K_full[:, 1:], om))
    assert aware > 1.2 * blind

"""LMI synthesis (gains/synth.py): independent references and closed-loop properties.

- one vertex: the LMI gain of (43) with the trace(W) objective equals the gain of the
  game Riccati equation, solved here from the Hamiltonian's stable subspace, and with a
  very large gamma the plain LQR gain of scipy;
- the shipped scenario-2 design, both modes: A_a + B_a(delta) K(delta) Hurwitz over a
  grid and at random points of the box, evaluated here, not by gains.verify;
- scheduling weights: non-negative, summing to one, one-hot at the vertices, and the
  1/m mass coordinate makes sum mu_i B_i the exact B(m, eff);
- observer (LMI (23) + disk): decay >= alpha, poles in the disk, Euler step Schur;
- block decomposition: the blocks are the physical channels, a coupled plant stays whole,
  and the block solution is the optimum of the full 41x41 LMIs and satisfies them.
"""
from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings, strategies as st

import gains
from companion.core import certificate, model, scheduling
from companion.core.config import STATE_NAMES, load_airframe, load_design
from companion.core.gainfile import parse_document
from gains import synth

DESIGN_DIR = Path(gains.__file__).resolve().parent / "config"
GRID = 21
EULER_DT_S = 0.01
# Weights of the one-vertex reference tests (independent of the shipped configs).
Q_TEST = np.array([1.0, 1.0, 60.0, 0.5, 4.0, 1.0, 4.0, 1.0, 120.0, 10.0, 10.0, 0.5,
                   10.0, 0.5, 2.0, 0.2])
R_TEST = np.full(4, 10.0)
GAMMA_GAME = 200.0          # about 1.5 x the smallest feasible gamma at hover: the game term matters
GAMMA_LQR = 1e7             # G G' / gamma negligible: plain LQR
MARGIN_TEST = 1e-7


def game_are_hamiltonian(A, B, G, Q, R, gamma):
    """Stabilising P of P A + A'P - P (B R^-1 B' - G G'/gamma) P + Q = 0 from the stable
    invariant subspace of the Hamiltonian [[A, -S], [-Q, -A']] (ordered real Schur)."""
    n = A.shape[0]
    S = B @ np.linalg.solve(R, B.T) - G @ G.T / gamma
    H = np.block([[A, -S], [-Q, -A.T]])
    T, U, sdim = scipy.linalg.schur(H, output="real", sort="lhp")
    assert sdim == n, "Hamiltonian has eigenvalues on the imaginary axis"
    P = U[n:, :n] @ np.linalg.inv(U[:n, :n])
    return (P + P.T) / 2


def rel(a, b):
    return np.linalg.norm(a - b) / np.linalg.norm(b)


@pytest.fixture(scope="module")
def hover_plant():
    af = load_airframe().airframe
    return model.augmented(af, 1.4, 1.0, scaled=True)


def test_one_vertex_lmi_gain_matches_game_riccati(hover_plant):
    A, B, G = hover_plant
    Q, R = np.diag(Q_TEST), np.diag(R_TEST)
    P = game_are_hamiltonian(A, B, G, Q, R, GAMMA_GAME)
    # Given: the reference solves the game Riccati equation and stabilises.
    res = P @ A + A.T @ P - P @ (B @ np.linalg.solve(R, B.T) - G @ G.T / GAMMA_GAME) @ P + Q
    assert np.abs(res).max() < 1e-8 * np.abs(P).max() * 100
    K_ref = -np.linalg.solve(R, B.T @ P)
    assert np.linalg.eigvals(A + B @ K_ref).real.max() < 0
    # When: one vertex, as printed, min trace(W).
    sol = synth.solve_controller([hover_plant], Q_TEST, R_TEST, GAMMA_GAME, MARGIN_TEST, "paper")
    # Then: K -> -R^-1 B' P_are, and trace(W) -> trace(P_are).
    assert rel(sol.K[0], K_ref) < 0.02
    assert sol.objective == pytest.approx(np.trace(P), rel=0.02)
    # The game term matters at this gamma: plain LQR is far from the reference.
    P_lqr = scipy.linalg.solve_continuous_are(A, B, Q, R)
    assert rel(-np.linalg.solve(R, B.T @ P_lqr), K_ref) > 0.1


def test_one_vertex_lmi_gain_matches_lqr_for_large_gamma(hover_plant):
    A, B, G = hover_plant
    Q, R = np.diag(Q_TEST), np.diag(R_TEST)
    P = scipy.linalg.solve_continuous_are(A, B, Q, R)
    K_lqr = -np.linalg.solve(R, B.T @ P)
    sol = synth.solve_controller([hover_plant], Q_TEST, R_TEST, GAMMA_LQR, MARGIN_TEST, "common")
    assert rel(sol.K[0], K_lqr) < 0.02


def test_infeasible_gamma_is_reported(hover_plant):
    # Below the smallest gamma of the game Riccati equation no X satisfies Xi_ii < 0.
    with pytest.raises(synth.SynthesisError, match="infeasible"):
        synth.solve_controller([hover_plant], Q_TEST, R_TEST, 50.0, MARGIN_TEST, "paper")


# --------------------------------------------------------------------------- scenario 2


@pytest.fixture(scope="module", params=["common", "paper"])
def scenario2(request):
    design = load_design(DESIGN_DIR / "scenario2.toml")
    doc = synth.synthesize(design, request.param)
    return design, doc, parse_document(doc, f"scenario2 ({request.param})")


def closed_loop_max_real(design, gs, mass_kg, eff):
    af, bat = design.airframe.airframe, design.airframe.battery
    t, outside = scheduling.coordinates(gs.variables, bat, eff, mass_kg)
    assert not outside
    Aa, Ba, K = design_loop(af, gs, mass_kg, eff, scheduling.weights_from_coordinates(t))
    return np.linalg.eigvals(Aa + Ba @ K).real.max()


def design_loop(af, gs, mass_kg, eff, mu):
    """(A, B, K(mu)) on the gain file's design model: with rotor states (the motor lag
    in the design) model.augmented_lag and the gain on [x_a; rotor channels]."""
    K = gs.gain(mu)
    if gs.K_rotor is None:
        return (*model.augmented(af, mass_kg, eff, scaled=True)[:2], K)
    K_rotor = scheduling.interpolate(mu, gs.K_rotor)
    return (*model.augmented_lag(af, mass_kg, eff)[:2], model.design_gain(af, K, K_rotor))


def test_scenario2_closed_loop_hurwitz_on_grid(scenario2):
    design, doc, gs = scenario2
    (vm, ve) = design.variables
    assert (vm.kind, ve.kind) == ("mass", "eff")
    worst = max(closed_loop_max_real(design, gs, m, np.full(4, e))
                for m in np.linspace(vm.lo, vm.hi, GRID) for e in np.linspace(ve.lo, ve.hi, GRID))
    assert worst < 0
    assert doc["check"]["worst_real_part"] == pytest.approx(worst, rel=1e-9)
    assert doc["mode"] == gs.mode


@settings(max_examples=40, deadline=None)
@given(st.floats(0, 1), st.floats(0, 1))
def test_scenario2_closed_loop_hurwitz_at_random_points(scenario2, a, b):
    design, _, gs = scenario2
    vm, ve = design.variables
    m = vm.lo + a * (vm.hi - vm.lo)
    e = ve.lo + b * (ve.hi - ve.lo)
    assert closed_loop_max_real(design, gs, m, np.full(4, e)) < 0


def test_scenario2_vertex_gains_reproduced_at_vertices(scenario2):
    design, _, gs = scenario2
    bat = design.airframe.battery
    for i, v in enumerate(gs.vertices):
        t, _ = scheduling.coordinates(gs.variables, bat, v.eff, v.mass_kg)
        mu = scheduling.weights_from_coordinates(t)
        assert np.array_equal(mu, np.eye(len(gs.vertices))[i])
        assert np.array_equal(gs.gain(mu), gs.K[i])


def test_common_mode_shares_one_lyapunov_matrix(scenario2):
    _, doc, gs = scenario2
    X = [np.array(v["X"]) for v in doc["vertices"]]
    if gs.mode == "common":
        assert all(np.array_equal(Xi, X[0]) for Xi in X)
        # One X: X A_cl(delta)' + A_cl(delta) X < 0 at every grid point (quadratic stability).
        design = load_design(DESIGN_DIR / "scenario2.toml")
        af, bat = design.airframe.airframe, design.airframe.battery
        vm, ve = design.variables
        for m in np.linspace(vm.lo, vm.hi, 5):
            for e in np.linspace(ve.lo, ve.hi, 5):
                eff = np.full(4, e)
                t, _ = scheduling.coordinates(gs.variables, bat, eff, m)
                Aa, Ba, K = design_loop(af, gs, m, eff, scheduling.weights_from_coordinates(t))
                Acl = Aa + Ba @ K
                L = Acl @ X[0] + X[0] @ Acl.T
                assert np.linalg.eigvalsh(L).max() < 0
    else:
        assert not all(np.array_equal(Xi, X[0]) for Xi in X)


# --------------------------------------------------------------------------- weights


@settings(max_examples=100, deadline=None)
@given(st.lists(st.floats(0, 1), min_size=1, max_size=3))
def test_weights_nonnegative_sum_to_one(t):
    mu = scheduling.weights_from_coordinates(np.array(t))
    assert mu.shape == (2 ** len(t),)
    assert np.all(mu >= 0)
    assert mu.sum() == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize("name", ["scenario1", "scenario2", "scenario3"])
def test_weights_one_hot_at_vertices(name):
    design = load_design(DESIGN_DIR / f"{name}.toml")
    bat = design.airframe.battery
    verts = scheduling.vertex_table(design.variables, bat, design.weights.nominal_mass_kg)
    assert [v.bits for v in verts] == list(itertools.product((0, 1), repeat=len(verts[0].bits)))
    for i, v in enumerate(verts):
        t, outside = scheduling.coordinates(design.variables, bat, v.eff, v.mass_kg)
        assert not outside
        assert np.allclose(scheduling.weights_from_coordinates(t), np.eye(len(verts))[i],
                           atol=1e-12)


@pytest.mark.parametrize("name", ["scenario1", "scenario2", "scenario3"])
@settings(max_examples=50, deadline=None)
@given(a=st.floats(0, 1), b=st.floats(0, 1))
def test_interpolated_B_is_exact(name, a, b):
    """With the 1/m mass coordinate, sum mu_i B_i == B(m, eff) anywhere in the box."""
    design = load_design(DESIGN_DIR / f"{name}.toml")
    af, bat = design.airframe.airframe, design.airframe.battery
    verts = scheduling.vertex_table(design.variables, bat, design.weights.nominal_mass_kg)
    B_stack = np.stack([model.input_matrix(af, v.mass_kg, v.eff, scaled=True) for v in verts])
    mass, eff = design.weights.nominal_mass_kg, np.ones(4)
    for frac, v in zip((a, b), design.variables):
        value = v.lo + frac * (v.hi - v.lo)
        if v.kind == "mass":
            mass = value
        else:
            e = value if v.kind == "eff" else bat.eff(value)
            eff[[m - 1 for m in v.motors]] = e
    t, _ = scheduling.coordinates(design.variables, bat, eff, mass)
    mu = scheduling.weights_from_coordinates(t)
    B = model.input_matrix(af, mass, eff, scaled=True)
    assert np.allclose(scheduling.interpolate(mu, B_stack), B, rtol=1e-12, atol=1e-12)


# --------------------------------------------------------------------------- observer


@pytest.mark.parametrize("measured", [
    STATE_NAMES,
    ("x", "y", "z", "phi", "theta", "psi"),          # positions and angles only
    ("x", "vx", "y", "vy", "z", "vz", "phi", "theta", "psi"),
])
def test_observer_decay_disk_and_euler_step(measured):
    af = load_airframe().airframe
    A = model.state_matrix(af)
    C = np.eye(12)[[STATE_NAMES.index(s) for s in measured]]
    alpha, radius = 2.0, 40.0
    sol = synth.solve_observer(A, C, alpha, radius, 1e-6)
    assert sol.Ko.shape == (12, len(measured))
    assert np.allclose(sol.Ko, np.linalg.solve(sol.T, sol.F))
    assert np.linalg.eigvalsh(sol.T).min() >= 1 - 1e-6
    lam = np.linalg.eigvals(A - sol.Ko @ C)
    assert lam.real.max() <= -alpha * (1 - 1e-6)
    assert np.abs(lam).max() <= radius * (1 + 1e-6)
    # The companion integrates the observer with a forward-Euler step of 0.01 s.
    assert np.abs(np.linalg.eigvals(np.eye(12) + EULER_DT_S * (A - sol.Ko @ C))).max() < 1


def test_scenario2_observer_gains(scenario2):
    design, doc, gs = scenario2
    A = model.state_matrix(design.airframe.airframe)
    C = np.eye(12)[list(gs.measured_idx)]
    alpha, radius = design.observer.decay_1_s, design.observer.max_eig_1_s
    assert doc["observer"]["form"] == "continuous (23)"
    for Ko in gs.Ko:
        lam = np.linalg.eigvals(A - Ko @ C)
        assert lam.real.max() <= -alpha * (1 - 1e-6)
        assert np.abs(lam).max() <= radius * (1 + 1e-6)
        assert np.abs(np.linalg.eigvals(np.eye(12) + EULER_DT_S * (A - Ko @ C))).max() < 1


@pytest.mark.parametrize("name", ["scenario1", "scenario2", "scenario3"])
def test_shipped_design_is_feasible_at_every_vertex(name):
    """Xi_ii < 0 needs a stabilising solution of the game Riccati equation at each vertex
    (checked here on the Hamiltonian); a gamma below that bound makes (43) infeasible."""
    design = load_design(DESIGN_DIR / f"{name}.toml")
    af, w = design.airframe.airframe, design.weights
    for v in scheduling.vertex_table(design.variables, design.airframe.battery,
                                     w.nominal_mass_kg):
        A, B, G = model.augmented(af, v.mass_kg, v.eff, scaled=True)
        S = B @ np.diag(1 / np.array(w.r_diag)) @ B.T - G @ G.T / w.gamma
        H = np.block([[A, -S], [-np.diag(w.q_diag), -A.T]])
        lam = np.linalg.eigvals(H)
        assert np.abs(lam.real).min() > 1e-6 * np.abs(lam).max(), (
            f"{name}: gamma = {w.gamma:g} is too small at vertex {v.bits} (the Hamiltonian "
            "has eigenvalues on the imaginary axis)")
        P = game_are_hamiltonian(A, B, G, np.diag(w.q_diag), np.diag(w.r_diag), w.gamma)
        assert np.linalg.eigvalsh(P).min() > 0, f"{name}: vertex {v.bits}: P not positive"


# --------------------------------------------------------------------------- decomposition


def _vertex_plants(name):
    design = load_design(DESIGN_DIR / f"{name}.toml")
    af, w = design.airframe.airframe, design.weights
    verts = scheduling.vertex_table(design.variables, design.airframe.battery,
                                    w.nominal_mass_kg)
    return design, [model.augmented(af, v.mass_kg, v.eff, scaled=True) for v in verts]


def _channel(*names):
    """Indices into x_a = [int e_x, int e_y, int e_z, int e_psi; x] of a channel's states."""
    integral = {"x": 0, "y": 1, "z": 2, "psi": 3}
    out = []
    for s in names:
        out.append(integral[s[4:]] if s.startswith("int_") else
                   model.N_INTEGRALS + STATE_NAMES.index(s))
    return tuple(sorted(out))


X_CHANNEL = _channel("int_x", "x", "vx", "theta", "q")
Y_CHANNEL = _channel("int_y", "y", "vy", "phi", "p")
Z_CHANNEL = _channel("int_z", "z", "vz")
PSI_CHANNEL = _channel("int_psi", "psi", "r")


@pytest.mark.parametrize("name, channels", [
    # All four motors share one effectiveness: the four wrench channels decouple.
    ("scenario2", [X_CHANNEL, Y_CHANNEL, Z_CHANNEL, PSI_CHANNEL]),
    ("scenario3", [X_CHANNEL, Y_CHANNEL, Z_CHANNEL, PSI_CHANNEL]),
    # Motors 1, 2 alone lose effectiveness: thrust and yaw stay coupled.
    ("scenario1", [X_CHANNEL, Y_CHANNEL, tuple(sorted(Z_CHANNEL + PSI_CHANNEL))]),
])
def test_decouple_finds_the_physical_channels(name, channels):
    design, plants = _vertex_plants(name)
    T, blocks = synth.decouple(plants, design.weights.r_diag)
    assert sorted(b.states for b in blocks) == sorted(channels)
    assert abs(np.linalg.det(T)) > 1e-6
    # Each block's inputs and exogenous inputs drive its states only, at every vertex.
    for A, B, G in plants:
        for b in blocks:
            rest = [k for k in range(model.N_AUG) if k not in b.states]
            BT = B @ T
            assert np.abs(A[np.ix_(rest, b.states)]).max() == 0
            assert np.abs(BT[np.ix_(rest, b.inputs)]).max() < 1e-12 * np.abs(BT).max()
            assert np.abs(G[np.ix_(rest, b.exo)]).max() == 0


def test_decouple_keeps_a_coupled_plant_whole(hover_plant):
    # A random change of state coordinates couples every state with every other.
    A, B, G = hover_plant
    V = np.linalg.qr(np.random.default_rng(3).standard_normal((16, 16)))[0]
    T, blocks = synth.decouple([(V.T @ A @ V, V.T @ B, V.T @ G)], R_TEST)
    assert len(blocks) == 1 and blocks[0].states == tuple(range(16))


@pytest.fixture(scope="module")
def scenario1_both_ways():
    design, plants = _vertex_plants("scenario1")
    w = design.weights
    return design, plants, [synth.solve_controller(plants, w.q_diag, w.r_diag, w.gamma,
                                                   w.margin, "paper", decompose=d)
                            for d in (True, False)]


def test_decomposed_lmis_have_the_optimum_of_the_full_lmis(scenario1_both_ways):
    """Paper mode (a unique optimum): the block solution equals the one of the full
    41x41 LMIs, and it satisfies the full printed LMIs with their margin."""
    design, plants, (blockwise, full) = scenario1_both_ways
    assert len(blockwise.blocks) == 3 and len(full.blocks) == 1
    assert blockwise.objective == pytest.approx(full.objective, rel=1e-4)
    for Kb, Kf in zip(blockwise.K, full.K):
        assert rel(Kb, Kf) < 1e-3
    w = design.weights
    worst = certificate.controller_lmi_worst(plants, blockwise.X, blockwise.Y, w.q_diag,
                                        w.r_diag, w.gamma, w.margin)
    assert worst <= certificate.LMI_TOL
    # X is block diagonal on the channels, not merely close to it.
    X = blockwise.X[0]
    for b in blockwise.blocks:
        rest = [k for k in range(model.N_AUG) if k not in b.states]
        assert np.abs(X[np.ix_(b.states, rest)]).max() == 0

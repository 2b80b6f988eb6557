"""Vertex gains of the LPV controller (43)-(44) and of the FDD observer (23), by LMIs.

Input: a design config (`gains/config/*.toml`, `companion.core.config.load_design`): the
scheduling polytope, the guaranteed-cost weights Q (16, for x_a = [4 integrals; 12
states]), R (4, scaled input v = u_pwm / pwm_max in [0, 1]), the fixed gamma, the
strictness margin, and the observer's decay rate alpha [1/s], disk radius r [1/s] and
measured states. Output: a gain-file document (format "lpvftc-gains/1", read at run time
by `companion.core.gainfile`) holding per vertex the controller gain K_i (4x16, v = K x_a),
its certificate (X_i, Y_i, W_i), the observer gain Ko_i (12 x n_meas) and its Lyapunov
matrix T (P_obs) with F_obs, plus what produced them (config hash and documents, solver,
status, times) and the worst closed-loop real part over a dense grid.

Controller, LMIs (43)-(44) as printed (PAPER-NOTES defect 9), for plant vertex j and
gain vertex i:
    Xi_ij = [[A_j X_i + B_j Y_i + (.)',  G_j,      Y_i' R^1/2,  X_i Q^1/2],
             [ *,                       -gamma I,  0,           0        ],
             [ *,                        *,       -I,           0        ],
             [ *,                        *,        *,          -I        ]]
    Xi_ii <= -margin I,  Xi_ij + Xi_ji <= -margin I (i < j),  X_i >= margin I,
    K_i = Y_i X_i^-1.
By Schur complements Xi_ii < 0 is A X + B Y + (.)' + G G'/gamma + Y' R Y + X Q X < 0, a
guaranteed-cost bound, not the bounded real lemma. Minimising gamma would drive the gains
to huge values, so gamma is fixed by the config and the objective bounds the cost:
    minimise sum_i trace(W_i)  with  [[W_i, I], [I, X_i]] >= 0   (W_i >= X_i^-1).
For one vertex, with P = X^-1, this is min trace(P) subject to the Riccati inequality
P A + A'P - P (B R^-1 B' - G G'/gamma) P + Q < 0, whose infimum is the stabilising
solution of that Riccati equation, so K tends to -R^-1 B' P_are (tests/test_synth.py).

Before solving, that Riccati equation is solved at every vertex (scipy): if it has no
stabilising solution for the configured gamma, Xi_ii < 0 is infeasible there and the
synthesis stops with the smallest gamma that vertex would need. The solutions also set
a diagonal state scaling that conditions the SDP (see solve_controller).

Modes: "paper" keeps one X_i per vertex, as published; "common" uses one X for every
vertex (quadratic stability, PAPER-NOTES defect 8), so that sum mu_i Y_i X^-1 =
sum mu_i K_i holds exactly and the guarantee holds for any variation of delta in the box.
In mode "common" the objective depends on X only, so the Y_i of vertices whose LMIs are
not active at the optimum are not unique: the solver returns one feasible choice (the
gains differ by a few per cent between runs with different solver tolerances).

Observer, the continuous-time LMI (23), not the discrete Stein form (19) (defect 1):
    A'T + TA - C'F' - FC + 2 alpha T <= -margin I,   T >= I,
    [[-r T, (TA - FC)'], [TA - FC, -r T]] <= 0       (poles of A - Ko C in |s| <= r),
    minimise ||F||_2 (the LMIs are homogeneous in (T, F); T >= I fixes the scale),
Ko = T^-1 F. The disk bounds the observer poles for its 0.01 s Euler step. The disk
|s| <= r alone does not make I + dt (A - Ko C) Schur (a pole at -alpha + j r would not
be), so that property is checked after the solve (companion.core.certificate, tests).
A = model.state_matrix(af) (12x12) does not depend on mass or effectiveness, so the
observer LMI is the same at every vertex; it is solved once.

Speed: the controller LMIs are solved in independent blocks (solve_controller, decouple):
with equal effectiveness on all motors the design model splits, in the input basis of the
wrench channels, into the x, y, z and psi channels, and the optimum over block-diagonal
X, W and block-structured Y is the optimum of the full problem (a symmetry argument, not
an approximation). For scenario 2 that is LMIs of size 12, 12, 9 and 8 instead of ten of
size 41: about a second (0.97 s common, 1.03 s paper in BENCHMARKS.md) instead of
17-35 s, with the same objective.

Robustness (the design's optional [robustness] section): gain_regularization adds
lambda sum_i ||Y~_i||^2 to the objective (least-norm vertex gains, see
solve_controller), and the result must keep a delay margin of min_delay_margin_ms with
the airframe's motor lag in the loop sampled at rate_hz, at every vertex, for the
baseline and on a grid of K(delta) (companion.core.margins); the margins go into the
gain file's "loop" section, which `lpvftc verify` rebuilds. The design model itself
stays the paper's (no lag, no delay): the margin is a check on the result, not a term
of the LMIs.

Solver: cvxpy with CLARABEL. This module is never imported by `companion`.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import cvxpy as cp
import numpy as np
import scipy.linalg

from companion.core import model, scheduling
from companion.core.config import ConfigError, DesignConfig, STATE_NAMES, load_design, read_toml
from companion.core.gainfile import FORMAT, MODES, GainFileError, parse_document
from companion.core import certificate, margins
from companion.core.certificate import xi_blocks as xi

SOLVER = "CLARABEL"
OBSERVER_FORM = "continuous (23)"
ACCEPTED_STATUS = (cp.OPTIMAL, cp.OPTIMAL_INACCURATE)
# CLARABEL stops at a relative duality gap of 1e-6 (default 1e-8, which it stalls just
# short of on these LMIs in mode "common", reporting "inaccurate", decomposed or not);
# feasibility stays at its 1e-8 default.
# The result is re-checked with numpy (companion.core.certificate) before it is accepted.
SOLVER_SETTINGS = {"tol_gap_rel": 1e-6}
# Entries of the vertex data below this, relative to the matrix's largest, are round-off
# (of B T) when the coupling graph of the block decomposition is built.
COUPLING_TOL = 1e-12


class SynthesisError(RuntimeError):
    """An LMI is infeasible, the solver failed, or the result does not verify."""


@dataclass(frozen=True)
class ControllerSolution:
    X: list          # per vertex, 16x16 (all the same object's value in mode "common")
    Y: list          # per vertex, 4x16
    W: list          # per vertex, 16x16, W_i >= X_i^-1
    K: list          # per vertex, 4x16, K_i = Y_i X_i^-1
    status: str
    objective: float
    solve_s: float
    blocks: tuple = ()   # the independent blocks the LMIs were solved in (Block)


@dataclass(frozen=True)
class ObserverSolution:
    T: np.ndarray    # 12x12 Lyapunov matrix (P_obs), T >= I
    F: np.ndarray    # 12 x n_meas
    Ko: np.ndarray   # 12 x n_meas, Ko = T^-1 F
    status: str
    solve_s: float


def _sym(M):
    """Explicit symmetric part: cvxpy only accepts << on expressions it sees as symmetric."""
    return (M + M.T) / 2


def game_riccati(A, B, G, q_diag, r_diag, gamma: float):
    """Stabilising solution P > 0 of P A + A'P - P (B R^-1 B' - G G'/gamma) P + Q = 0, or None.

    A strictly feasible Xi_ii < 0 exists iff this solution exists (P = X^-1 at the
    optimum), so it serves as a feasibility pre-check and as the scaling of the states.
    """
    w = G.shape[1]
    try:
        P = scipy.linalg.solve_continuous_are(
            A, np.hstack([B, G]), np.diag(q_diag),
            scipy.linalg.block_diag(np.diag(r_diag), -gamma * np.eye(w)))
    except (np.linalg.LinAlgError, ValueError):
        return None
    P = (P + P.T) / 2
    if not np.all(np.isfinite(P)) or np.linalg.eigvalsh(P)[0] <= 0:
        return None
    return P


def design_plant(design: DesignConfig, mass_kg: float, eff):
    """(A, B, G) of the design model at one point: the paper's (11), or with the
    [robustness] motor_lag, model.augmented_lag (the rotor states in the mixer's
    channels)."""
    af = design.airframe.airframe
    if has_rotor_states(design):
        return model.augmented_lag(af, mass_kg, eff, scaled=True)
    return model.augmented(af, mass_kg, eff, scaled=True)


def has_rotor_states(design: DesignConfig) -> bool:
    return design.loop is not None and design.loop.motor_lag


def design_q(design: DesignConfig) -> tuple:
    """Q of the design model: the weights of x_a, then the rotor weight per rotor state."""
    q = tuple(design.weights.q_diag)
    if has_rotor_states(design):
        q = q + (design.loop.rotor_weight,) * model.N_ROTOR
    return q


def baseline_lqr(design: DesignConfig) -> dict:
    """The "baseline" section: the Riccati (LQR) gain of the design weights at the
    healthy vertex (effectiveness 1 on every motor) and the nominal mass, in the scaled
    input the LMIs use: with P the stabilising solution of
    A'P + P A - P B R^-1 B' P + Q = 0 on the design model (design_plant), K_b = -R^-1 B'P,
    v = K_b x_a (+ K_rotor T with rotor states, "K_rotor" in motor space)."""
    af, w = design.airframe.airframe, design.weights
    eff = np.ones(model.N_AUG - model.N_STATES)
    A, B, _ = design_plant(design, w.nominal_mass_kg, eff)
    R = np.diag(w.r_diag)
    P = scipy.linalg.solve_continuous_are(A, B, np.diag(design_q(design)), R)
    K = -np.linalg.solve(R, B.T @ P)
    doc = {"K": K[:, :model.N_AUG].tolist(), "kind": "lqr",
           "vertex": {"mass_kg": w.nominal_mass_kg, "eff": eff.tolist()}}
    if has_rotor_states(design):
        doc["K_rotor"] = model.rotor_gain(af, K)[1].tolist()
    return doc


def min_gamma(A, B, G, q_diag, r_diag) -> float:
    """Smallest gamma (to 1 %) for which game_riccati has a solution at this vertex."""
    lo, hi = 1e-6, 1e12
    if game_riccati(A, B, G, q_diag, r_diag, hi) is None:
        return math.inf
    while hi / lo > 1.01:
        mid = math.sqrt(lo * hi)
        if game_riccati(A, B, G, q_diag, r_diag, mid) is None:
            lo = mid
        else:
            hi = mid
    return hi


def _solve(prob, what: str) -> float:
    """Solve with the project's solver; returns the wall time. The status is checked
    (and reported) by the caller, so the solver's own warnings are silenced."""
    t0 = time.perf_counter()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            prob.solve(solver=SOLVER, **SOLVER_SETTINGS)
    except cp.error.SolverError as exc:
        raise SynthesisError(f"{what}: solver failed ({exc})") from None
    return time.perf_counter() - t0


# --------------------------------------------------------------------------- controller


@dataclass(frozen=True)
class Block:
    """One independent piece of the controller LMIs: indices of the augmented states
    (into x_a), of the exogenous inputs (into omega_a) and of the transformed inputs
    (into w, v = T w) that only couple among themselves at every vertex."""
    states: tuple[int, ...]
    exo: tuple[int, ...]
    inputs: tuple[int, ...]


def _nonzero(M: np.ndarray) -> np.ndarray:
    """Entries that are not round-off: |M_ab| > COUPLING_TOL max |M|."""
    M = np.abs(np.asarray(M, dtype=float))
    return M > COUPLING_TOL * max(float(M.max(initial=0.0)), 1e-300)


def _partition(plants, T: np.ndarray, r_diag: np.ndarray) -> list[Block]:
    """Connected components of the coupling graph (states, exogenous inputs, inputs
    w = T^-1 v): an edge wherever A_j, B_j T, G_j (any vertex j) or T' R T couples two
    nodes. One block with everything when some piece would lack an input or an
    exogenous input (nothing to decouple then)."""
    n, m = plants[0][1].shape
    w = plants[0][2].shape[1]
    parent = list(range(n + w + m))          # nodes: states, then exo, then inputs

    def find(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    def join(rows, cols, mask):
        for a, b in zip(*np.nonzero(mask)):
            ra, rb = find(rows + a), find(cols + b)
            if ra != rb:
                parent[max(ra, rb)] = min(ra, rb)

    for A, B, G in plants:
        join(0, 0, _nonzero(A) | _nonzero(A).T)
        join(0, n + w, _nonzero(B @ T))
        join(0, n, _nonzero(G))
    join(n + w, n + w, _nonzero(T.T @ np.diag(r_diag) @ T))
    groups: dict[int, list[int]] = {}
    for node in range(n + w + m):
        groups.setdefault(find(node), []).append(node)
    blocks = []
    for nodes in groups.values():
        st = tuple(k for k in nodes if k < n)
        ex = tuple(k - n for k in nodes if n <= k < n + w)
        ins = tuple(k - n - w for k in nodes if k >= n + w)
        if not st or not ex or not ins:
            return [Block(tuple(range(n)), tuple(range(w)), tuple(range(m)))]
        blocks.append(Block(st, ex, ins))
    return sorted(blocks, key=lambda b: b.states[0])


def decouple(plants, r_diag) -> tuple[np.ndarray, list[Block]]:
    """Input basis T (v = T w, unit columns) and the finest partition of the controller
    LMIs into independent blocks (see solve_controller).

    Candidates for T: the identity and, for each vertex j, the inverse of B_j on its
    input-carrying rows (when there are as many such rows as inputs), which maps the
    inputs onto the wrench channels. The candidate with the most blocks wins. With equal
    effectiveness on all motors (scenarios 2, 3) that is the four channels x (int e_x,
    x, vx, theta, q), y (int e_y, y, vy, phi, p), z (int e_z, z, vz) and psi (int e_psi,
    psi, r); with motors 1, 2 scheduled alone (scenario 1), z and psi stay coupled.
    """
    n, m = plants[0][1].shape
    r = np.asarray(r_diag, dtype=float)
    rows = np.flatnonzero(np.any([_nonzero(B).any(axis=1) for _, B, _ in plants], axis=0))
    candidates = [np.eye(m)]
    if len(rows) == m:
        for _, B, _ in plants:
            Bs = B[rows]
            if np.linalg.cond(Bs) < 1e8:
                T = np.linalg.inv(Bs)
                candidates.append(T / np.linalg.norm(T, axis=0))
    best = None
    for T in candidates:
        blocks = _partition(plants, T, r)
        if best is None or len(blocks) > len(best[1]):
            best = (T, blocks)
    return best


def _sym_sqrt(M: np.ndarray) -> np.ndarray:
    """Symmetric square root of a symmetric positive definite matrix."""
    lam, V = np.linalg.eigh((M + M.T) / 2)
    return (V * np.sqrt(lam)) @ V.T


def solve_controller(plants, q_diag, r_diag, gamma: float, margin: float, mode: str,
                     progress: Callable[[str], None] | None = None,
                     decompose: bool = True, regularization: float = 0.0
                     ) -> ControllerSolution:
    """Solve (43)-(44) over the plant vertices [(A_a, B_a, G_a), ...] in `mode`.

    Numerics: the LMIs are solved in diagonally scaled states x~ = S^-1 x, with
    S = diag(s), s_k = 1 / sqrt(mean over vertices of P_kk) from the vertex Riccati
    solutions, so that X~ has a unit-order diagonal. With A~ = S^-1 A S, B~ = S^-1 B,
    G~ = S^-1 G, Q~^1/2 = S Q^1/2, X = S X~ S, Y = Y~ S, the printed Xi is the
    congruence diag(S, I, I, I) Xi~ diag(S, I, I, I): the same LMIs, better conditioned.
    The margins are mapped so that the unscaled LMIs keep -margin I, and the objective
    is trace(W) = trace(S^-1 W~ S^-1) of the unscaled problem.

    Block decomposition (`decompose`, exact): in the input basis v = T w of `decouple`,
    with Y = T Y_w and R_w = T' R T, the column Y' R^1/2 of Xi becomes Y_w' R_w^1/2 up
    to an orthogonal factor (both have the Gram matrix Y' R Y), so Xi keeps its
    eigenvalues. When every vertex's A, B T, G and R_w (Q is diagonal) are block diagonal
    on a partition of states, exogenous and transformed inputs, flipping the sign of one
    block's states, inputs and exogenous inputs maps the problem onto itself; the LMIs
    are convex and the objective linear, so the average of a solution over these sign
    flips is a solution with the same objective, with X, W block diagonal and Y_w block
    structured. Restricted to such solutions, every Xi is (after a permutation) the
    direct sum of the blocks' Xi, so Xi <= -margin I holds iff it holds on every block:
    the same optimum, in LMIs of size 12, 12, 9 and 8 instead of 41 for scenario 2.

    Regularization (`regularization` = lambda >= 0): the objective gains
    lambda sum_i ||Y~_i||_F^2 (Y~ in the scaled states and the input basis w, each
    block's share). In mode "common" trace(W) depends on X only, so without it the Y_i
    of vertices whose LMIs are not active are any feasible point the solver stops at;
    for scenario 2 that left the healthy vertices with 8x the gain the faulted ones
    need and a delay margin of 7 ms with the motor lag (31.8 ms at the faulted ones).
    With it each vertex gets the least gain that keeps the common certificate. The
    penalty is convex and the sign-flip argument above still holds (it is invariant
    under the flips), so the decomposition stays exact.
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    nv = len(plants)
    n, m = plants[0][1].shape
    q = np.asarray(q_diag, dtype=float)
    r = np.asarray(r_diag, dtype=float)
    s = _riccati_scaling(plants, q, r, gamma)
    si = 1.0 / s
    scaled = [(si[:, None] * A * s[None, :], si[:, None] * B, si[:, None] * G)
              for A, B, G in plants]
    if decompose:
        T, blocks = decouple(scaled, r)
    else:
        w = plants[0][2].shape[1]
        T, blocks = np.eye(m), [Block(tuple(range(n)), tuple(range(w)), tuple(range(m)))]
    nx = 1 if mode == "common" else nv
    lmis = [_block_lmis(bi, blk, scaled, T, q, r, s, gamma, margin, nx, regularization)
            for bi, blk in enumerate(blocks)]
    prob = cp.Problem(cp.Minimize(sum(b.objective for b in lmis)),
                      [c for b in lmis for c in b.constraints])
    if progress is not None:
        sizes = [b.size for b in lmis]
        progress(f"solving controller LMIs (43)-(44) with {SOLVER}: {nv * (nv + 1) // 2} LMIs "
                 f"of size {sum(sizes)}, {nx} X, {nv} Y, in {len(blocks)} independent "
                 f"block(s) of size {', '.join(map(str, sizes))} ...")
    solve_s = _solve(prob, "controller LMIs")
    if prob.status not in ACCEPTED_STATUS:
        raise SynthesisError(f"controller LMIs (43)-(44) are {prob.status} for these Q, R, "
                             f"gamma = {gamma:g}, margin = {margin:g}")
    Xl, Yl, Wl = _full_solution(blocks, lmis, T, s, n, m, nv, mode)
    # K_i = Y_i X_i^-1 (49); X symmetric, so K' = X^-1 Y'.
    Kl = [np.linalg.solve(Xi, Yi.T).T for Xi, Yi in zip(Xl, Yl)]
    return ControllerSolution(X=Xl, Y=Yl, W=Wl, K=Kl, status=prob.status,
                              objective=float(prob.value), solve_s=solve_s,
                              blocks=tuple(blocks))


def _riccati_scaling(plants, q: np.ndarray, r: np.ndarray, gamma: float) -> np.ndarray:
    """The state scaling s of solve_controller, s_k = 1 / sqrt(mean over vertices of
    P_kk) of the vertex game Riccati solutions; SynthesisError where one has none."""
    riccati = [game_riccati(A, B, G, q, r, gamma) for A, B, G in plants]
    bad = [i for i, P in enumerate(riccati) if P is None]
    if bad:
        A, B, G = plants[bad[0]]
        raise SynthesisError(
            f"controller LMIs (43)-(44) are infeasible: at vertex {bad[0]} the Riccati "
            f"inequality has no solution for gamma = {gamma:g} (needs gamma > "
            f"{min_gamma(A, B, G, q, r):.4g} at that vertex; raise gamma or lower Q)")
    return 1.0 / np.sqrt(np.mean([np.diag(P) for P in riccati], axis=0))


@dataclass
class _BlockLmis:
    """The variables, constraints and objective term of one block of (43)-(44):
    X[k], W[k] over the distinct X (one in common mode), Y[i] over the vertices."""
    X: list
    W: list
    Y: list
    constraints: list
    objective: object
    size: int                       # the size of the block's Xi


def _block_lmis(bi: int, blk: Block, scaled, T, q, r, s, gamma: float, margin: float,
                nx: int, regularization: float = 0.0) -> _BlockLmis:
    """(43)-(44) restricted to one block of `decouple`, in the scaled coordinates."""
    si = 1.0 / s
    nv = len(scaled)
    Rw = T.T @ np.diag(r) @ T
    # Xi = L Xi~ L' with L = diag(S, I, I, I) >= min(1, min s) I, so Xi~ <= -margin~ I
    # implies Xi <= -margin I; X = S X~ S >= margin I iff X~ >= margin S^-2.
    margin_s = margin / min(1.0, float(s.min())) ** 2
    st, ex, ins = list(blk.states), list(blk.exo), list(blk.inputs)
    nb = len(st)
    Xb = [cp.Variable((nb, nb), symmetric=True, name=f"X{k}_{bi}") for k in range(nx)]
    Wb = [cp.Variable((nb, nb), symmetric=True, name=f"W{k}_{bi}") for k in range(nx)]
    Yb = [cp.Variable((len(ins), nb), name=f"Y{i}_{bi}") for i in range(nv)]
    sub = [(A[np.ix_(st, st)], (B @ T)[np.ix_(st, ins)], G[np.ix_(st, ex)])
           for A, B, G in scaled]
    Qh = np.diag(np.sqrt(q[st]) * s[st])
    Rh = _sym_sqrt(Rw[np.ix_(ins, ins)])
    size = 2 * nb + len(ex) + len(ins)
    cons, objective = [], 0
    for k in range(nx):
        cons.append(_sym(Xb[k]) >> np.diag(margin * si[st] ** 2))
        # [[W, I], [I, X]] >= 0 holds in either coordinates (congruence by diag(S, S^-1)).
        cons.append(_sym(cp.bmat([[Wb[k], np.eye(nb)], [np.eye(nb), Xb[k]]])) >> 0)
        # trace(W) with W = S^-1 W~ S^-1.
        objective = objective + cp.sum(cp.multiply(cp.diag(Wb[k]), si[st] ** 2))
    for i in range(nv):
        for j in range(i, nv):
            # Xi_ij of (43) as a cvxpy expression (plant vertex j, gain vertex i).
            M = xi(*sub[j], Xb[0 if nx == 1 else i], Yb[i], Qh, Rh, gamma, cp.bmat)
            if j != i:
                M = M + xi(*sub[i], Xb[0 if nx == 1 else j], Yb[j], Qh, Rh, gamma, cp.bmat)
            cons.append(_sym(M) << -margin_s * np.eye(size))
    if regularization > 0:
        objective = objective + regularization * sum(cp.sum_squares(Y) for Y in Yb)
    return _BlockLmis(Xb, Wb, Yb, cons, objective, size)


def _full_solution(blocks, lmis, T, s, n: int, m: int, nv: int, mode: str):
    """The solved blocks back to full, unscaled matrices: X~, W~ block diagonal,
    Y~ = T Y_w; X = S X~ S, W = S^-1 W~ S^-1, Y = T Y_w S. Returns (X, Y, W) per vertex."""
    nx = 1 if mode == "common" else nv
    Xt = [np.zeros((n, n)) for _ in range(nx)]
    Wt = [np.zeros((n, n)) for _ in range(nx)]
    Yw = [np.zeros((m, n)) for _ in range(nv)]
    for blk, b in zip(blocks, lmis):
        ss = np.ix_(blk.states, blk.states)
        for k in range(nx):
            Xt[k][ss] = (b.X[k].value + b.X[k].value.T) / 2
            Wt[k][ss] = (b.W[k].value + b.W[k].value.T) / 2
        for i in range(nv):
            Yw[i][np.ix_(blk.inputs, blk.states)] = b.Y[i].value
    S, Si = np.diag(s), np.diag(1.0 / s)
    Xv = [S @ Xk @ S for Xk in Xt]
    Wv = [Si @ Wk @ Si for Wk in Wt]
    # W enters no other constraint: where the solver's tolerance leaves W - X^-1 slightly
    # indefinite, raise W by that amount times I (a valid, negligibly looser cost bound).
    for k in range(nx):
        gap = float(np.linalg.eigvalsh(Wv[k] - np.linalg.inv(Xv[k]))[0])
        if gap < 0:
            Wv[k] = Wv[k] + (-gap * (1 + 1e-6) + 1e-12 * np.abs(Wv[k]).max()) * np.eye(n)
    Xl = [Xv[0 if mode == "common" else i] for i in range(nv)]
    Wl = [Wv[0 if mode == "common" else i] for i in range(nv)]
    Yl = [T @ Yi @ S for Yi in Yw]
    return Xl, Yl, Wl


def solve_observer(A: np.ndarray, C: np.ndarray, decay_1_s: float, max_eig_1_s: float,
                   margin: float) -> ObserverSolution:
    """LMI (23) with decay rate alpha and the disk of radius r; Ko = T^-1 F."""
    n, nm = A.shape[0], C.shape[0]
    T = cp.Variable((n, n), symmetric=True, name="T")
    F = cp.Variable((n, nm), name="F")
    s = cp.Variable(name="s")
    D = T @ A - F @ C
    cons = [
        _sym(D + D.T + 2.0 * decay_1_s * T) << -margin * np.eye(n),
        _sym(cp.bmat([[-max_eig_1_s * T, D.T], [D, -max_eig_1_s * T]])) << 0,
        T >> np.eye(n),
        # ||F||_2 <= s
        _sym(cp.bmat([[s * np.eye(nm), F.T], [F, s * np.eye(n)]])) >> 0,
    ]
    prob = cp.Problem(cp.Minimize(s), cons)
    solve_s = _solve(prob, "observer LMI (23)")
    if prob.status not in ACCEPTED_STATUS:
        raise SynthesisError(f"observer LMI (23) is {prob.status} for decay "
                             f"{decay_1_s:g} 1/s and disk radius {max_eig_1_s:g} 1/s")
    Tv = (T.value + T.value.T) / 2
    Fv = np.array(F.value)
    return ObserverSolution(T=Tv, F=Fv, Ko=np.linalg.solve(Tv, Fv), status=prob.status,
                            solve_s=solve_s)


# --------------------------------------------------------------------------- document


def _variable_doc(v) -> dict:
    return {"name": v.name, "kind": v.kind, "lo": v.lo, "hi": v.hi, "motors": list(v.motors)}


def synthesize(design: DesignConfig, mode: str,
               progress: Callable[[str], None] | None = None) -> dict:
    """Solve the controller and observer LMIs for `design` and return the gain document.

    `progress`, if given, is called with one line per step (with elapsed seconds).
    Raises SynthesisError when an LMI is infeasible, the solver fails, or the result
    does not pass the numpy checks of companion.core.certificate (stability, certificates).
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    t0 = time.perf_counter()

    def say(msg: str) -> None:
        if progress is not None:
            progress(f"[{time.perf_counter() - t0:6.1f} s] {msg}")

    af = design.airframe.airframe
    bat = design.airframe.battery
    w = design.weights
    vertices = scheduling.vertex_table(design.variables, bat, w.nominal_mass_kg)
    plants = [design_plant(design, v.mass_kg, v.eff) for v in vertices]
    nv = len(vertices)
    say(f"building controller LMIs: {nv} vertices, mode {mode}, gamma = {w.gamma:g} "
        "(Riccati pre-check and state scaling first)")
    ctrl = solve_controller(plants, design_q(design), w.r_diag, w.gamma, w.margin, mode, say,
                            regularization=(design.loop.gain_regularization
                                            if design.loop is not None else 0.0))
    say(f"controller LMIs {ctrl.status} in {ctrl.solve_s:.2f} s, "
        f"objective sum trace(W) = {ctrl.objective:.6g}")

    obs = _solve_observer_once(design, nv, say)

    say(f"grid check: {certificate.GRID_POINTS} points per variable ...")
    K = np.stack(ctrl.K)
    points = certificate.grid_points(design.variables, bat, w.nominal_mass_kg)
    worst = certificate.closed_loop_worst(af, design.variables, bat, K, points,
                                          rotor_states=has_rotor_states(design))
    say(f"grid check done: {len(points)} points, worst real part {worst:.4g}")

    doc = _gain_document(design, mode, vertices, ctrl, obs, worst)
    if design.loop is not None:
        _add_loop(doc, design, say)
    _self_check(doc, design.source)
    say("certificate re-checked with numpy: all checks pass")
    return doc


def _solve_observer_once(design: DesignConfig, n_vertices: int, say) -> ObserverSolution:
    """The observer LMI (23), solved once: the design model's A does not depend on the
    vertex (mass and effectiveness enter only B), so one solution serves every vertex."""
    measured_idx = [STATE_NAMES.index(s) for s in design.observer.measured]
    C = certificate.measurement_matrix(measured_idx)
    say(f"solving observer LMIs ({OBSERVER_FORM}), {len(measured_idx)} measured states ...")
    obs = solve_observer(model.state_matrix(design.airframe.airframe), C,
                         design.observer.decay_1_s, design.observer.max_eig_1_s,
                         design.weights.margin)
    say(f"observer LMIs {obs.status} in {obs.solve_s:.2f} s "
        f"(1 distinct problem(s) for {n_vertices} vertices)")
    return obs


def _gain_document(design: DesignConfig, mode: str, vertices, ctrl: ControllerSolution,
                   obs: ObserverSolution, worst: float) -> dict:
    """The gain file's document (format "lpvftc-gains/1", companion.core.gainfile)."""
    af, w = design.airframe.airframe, design.weights
    return {
        "format": FORMAT,
        "mode": mode,
        "config": {"design_file": design.source, "hash": design.hash,
                   "design_doc": read_toml(Path(design.source)),
                   "airframe_doc": design.airframe.doc},
        "variables": [_variable_doc(v) for v in design.variables],
        "nominal_mass_kg": w.nominal_mass_kg,
        "input_scale_pwm": af.pwm_max,
        "Q": list(design_q(design)), "R": list(w.r_diag), "gamma": w.gamma,
        "margin": w.margin,
        "vertices": [_vertex_doc(design, v, ctrl, obs, i) for i, v in enumerate(vertices)],
        "baseline": baseline_lqr(design),
        "observer": {"form": OBSERVER_FORM, "measured": list(design.observer.measured),
                     "decay_1_s": design.observer.decay_1_s,
                     "max_eig_1_s": design.observer.max_eig_1_s},
        "solver": {"name": SOLVER, "status": ctrl.status,
                   "controller_solve_s": ctrl.solve_s, "observer_solve_s": obs.solve_s,
                   "objective": ctrl.objective, "cvxpy_version": cp.__version__},
        "check": {"grid_points_per_var": certificate.GRID_POINTS, "worst_real_part": worst},
    } | ({"rotor_states": {"omega_m_rad_s": af.omega_m_rad_s, "coordinates": "mixer"}}
         if has_rotor_states(design) else {})


def _vertex_doc(design: DesignConfig, v, ctrl: ControllerSolution, obs: ObserverSolution,
                i: int) -> dict:
    """One vertex of the gain file: K on x_a (and with rotor states K_rotor on the
    rotors' commands, model.rotor_gain), the certificate X, Y, W on the design state."""
    K, K_rotor = model.rotor_gain(design.airframe.airframe, ctrl.K[i])
    doc = {"bits": list(v.bits), "values": list(v.values), "mass_kg": v.mass_kg,
           "eff": v.eff.tolist(), "K": K.tolist()}
    if has_rotor_states(design):
        doc["K_rotor"] = K_rotor.tolist()
    doc |= {"Y": ctrl.Y[i].tolist(), "X": ctrl.X[i].tolist(), "W": ctrl.W[i].tolist(),
            "Ko": obs.Ko.tolist(), "P_obs": obs.T.tolist(), "F_obs": obs.F.tolist()}
    return doc


def _add_loop(doc: dict, design: DesignConfig, say) -> None:
    """The "loop" section: the sampled loop's margins with the motor lag at the design's
    [robustness] rate and delay (companion.core.margins); SynthesisError when a vertex,
    the baseline or a grid point keeps less than its min_delay_margin_ms."""
    lp = design.loop
    gs = parse_document(doc, design.source)
    say(f"sampled-loop margins at {lp.rate_hz:g} Hz with the motor lag, delay "
        f"{lp.delay_ms:g} ms ...")
    section = certificate.loop_section(gs, design.airframe.airframe, design.airframe.battery,
                                       lp.rate_hz, lp.delay_ms, lp.min_delay_margin_ms)
    worst = margins.loop_worst_ms(section)
    weakest = min(section["gains"], key=lambda r: r["delay_margin_ms"])
    say(f"delay margin {worst:.4g} ms at worst (grid {section['worst_delay_margin_ms']:.4g} "
        f"ms; weakest gain {weakest['gain']}, {weakest['delay_margin_ms']:.4g} ms)")
    if worst < lp.min_delay_margin_ms:
        raise SynthesisError(
            f"the sampled loop keeps {worst:.3g} ms of delay margin, below "
            f"[robustness] min_delay_margin_ms = {lp.min_delay_margin_ms:g} (weakest: "
            f"{weakest['gain']}); raise R or lower Q")
    doc["loop"] = section


def _self_check(doc: dict, source: str) -> None:
    """The numpy checks 1-5 of `lpvftc verify`: a document synthesize returns verifies
    (check 6, the loop's margins, is `_add_loop`'s own computation)."""
    try:
        gs = parse_document(doc, source)
        # the "loop" section was just computed by the same function (_add_loop, which
        # enforces its minimum): rebuilding it here would only double its cost
        rows = certificate.check_document(doc, gs, source)
    except GainFileError as exc:  # pragma: no cover - a bug in _gain_document
        raise SynthesisError(f"generated document is malformed: {exc}") from None
    failed = [r for r in rows if not r.ok]
    if failed:
        raise SynthesisError("result fails its own check: " +
                             "; ".join(f"{r.check} ({r.worst})" for r in failed))


# --------------------------------------------------------------------------- writing


def _encode(obj, indent: int) -> str:
    """JSON with one matrix row per line (numbers as repr, so they round-trip exactly)."""
    pad, inner = " " * indent, " " * (indent + 2)
    if isinstance(obj, dict):
        if not obj:
            return "{}"
        items = [f"{inner}{json.dumps(str(k))}: {_encode(v, indent + 2)}" for k, v in obj.items()]
        return "{\n" + ",\n".join(items) + "\n" + pad + "}"
    if isinstance(obj, (list, tuple)):
        if all(x is None or isinstance(x, (int, float, str)) for x in obj):   # bool is int
            return "[" + ", ".join(_encode(x, 0) for x in obj) + "]"
        return "[\n" + ",\n".join(inner + _encode(x, indent + 2) for x in obj) + "\n" + pad + "]"
    if isinstance(obj, float) and not math.isfinite(obj):
        raise ValueError(f"non-finite number {obj!r} in gain document")
    if isinstance(obj, (np.floating, np.integer)):
        return _encode(obj.item(), indent)
    return json.dumps(obj, ensure_ascii=False)


def write_gain_file(path, doc: dict) -> None:
    """Write `doc` as UTF-8 JSON. config.design_file is stored relative to the gain file's
    folder when the design file lies inside it, else as given."""
    path = Path(path)
    doc = dict(doc)
    cfg = dict(doc["config"])
    design = Path(cfg["design_file"])
    try:
        cfg["design_file"] = design.resolve().relative_to(path.parent.resolve()).as_posix()
    except ValueError:
        pass
    doc["config"] = cfg
    path.write_text(_encode(doc, 0) + "\n", encoding="utf-8")


# --------------------------------------------------------------------------- CLI


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="lpvftc synth",
        description="Synthesise the LPV vertex gains (LMIs (43)-(44)) and observer gains "
                    "(LMI (23)) for a design config and write a gain file.")
    parser.add_argument("--config", required=True, metavar="FILE", help="design TOML")
    parser.add_argument("--out", required=True, metavar="FILE", help="gain file to write")
    parser.add_argument("--mode", required=True, choices=MODES,
                        help="paper: one X per vertex (as published); common: one X for "
                             "all vertices (quadratic stability)")
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)

    def progress(msg: str) -> None:
        print(f"lpvftc synth: {msg}", file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    try:
        design = load_design(Path(args.config))
    except ConfigError as exc:
        print(f"lpvftc synth: {str(exc).splitlines()[0]}", file=sys.stderr)
        return 2
    try:
        doc = synthesize(design, args.mode, progress)
    except SynthesisError as exc:
        print(f"lpvftc synth: {str(exc).splitlines()[0]}", file=sys.stderr)
        return 1
    try:
        write_gain_file(args.out, doc)
    except OSError as exc:
        print(f"lpvftc synth: cannot write {args.out}: {exc.strerror}", file=sys.stderr)
        return 1
    kmax = max(float(np.abs(np.array(v["K"])).max()) for v in doc["vertices"])
    print(f"lpvftc synth: wrote {args.out} (mode {args.mode}, {len(doc['vertices'])} vertices, "
          f"status {doc['solver']['status']}, solve {doc['solver']['controller_solve_s']:.2f} s "
          f"+ observer {doc['solver']['observer_solve_s']:.2f} s, total "
          f"{time.perf_counter() - t0:.1f} s, worst grid real part "
          f"{doc['check']['worst_real_part']:.4g}, max |K| {kmax:.4g})")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

"""The certificate of a gain file, re-checked with numpy (and the companion's own model).

Input: a gain file (format "lpvftc-gains/1", `companion.core.gainfile`) or its parsed document.
Output: one `Row` per check (check name, pass/fail, worst value, section) in a `Report`;
`Report.ok` when all hold, `Report.reason` a one-line account of what failed. Nothing here
imports cvxpy, gains/ or sitl/, so the companion runs it at start-up and `lpvftc verify`
(gains/verify.py) prints the same rows as a table. Cost: for gains/scenario2.json about
40 times that of `load_gains` alone (well under a second), four fifths of it the 21 x 21
stability grid (441 eigenvalue problems of size 16).

Checks, all rebuilt from what the file stores (the airframe it was designed for, its
polytope, its weights and its certificate), never from the solver; section in brackets:
1. [consistency] the stored vertices are the polytope's vertices (scheduling
   .vertex_table), the input scale is the airframe's pwm_max, and the stored hash is the
   hash of the stored design and airframe documents;
2. [stability] A_a + B_a(delta) K(delta) Hurwitz at every vertex and on a grid of
   GRID_POINTS points per scheduling variable (mass gridded in kg, voltage in V);
3. [controller] every LMI (43)-(44) rebuilt from X_i, Y_i, Q, R, gamma is <= -margin I
   (up to LMI_TOL relative to its norm), X_i > 0, W_i >= X_i^-1, K_i = Y_i X_i^-1, and in
   mode "common" all X_i equal;
4. [baseline] the fixed gain K_b of the kinds that do not schedule it: A_a + B_a K_b
   Hurwitz at the point it was designed for, and K_b equal (to BASELINE_TOL) to the
   Riccati (LQR) gain of the stored Q, R re-computed there with scipy;
5. [observer] the continuous-time LMI (23) with decay alpha and the disk LMI rebuilt from
   P_obs = T and F_obs, T >= I, Ko = T^-1 F, and the observer poles (decay >= alpha,
   |lambda| <= radius, Euler step OBSERVER_DT_S Schur);
6. [loop] (`lpvftc verify` and the synthesis, with a "loop" section: the design's [robustness])
   the sampled loop's delay margin with the motor lag, rebuilt by companion.core.margins
   at every vertex, for the baseline and on a LOOP_GRID_POINTS grid of K(delta), is at
   least the stated minimum, and the stated margins reproduce (to LOOP_TOL_MS);
7. [hash] the design file named in the gain file (relative to the gain file's folder)
   still hashes to the stored hash. This one reads a second file; `certify_file(...,
   check_design=False)` leaves it out where the design files are not deployed (check 1
   still ties the stored hash to the stored documents).

`check_document` (checks 1-5, and 6 with loop=True) is a pure function of the parsed document; `certify_file`
(every check, `lpvftc verify`) and `flight_check` (what stands against flying a file, at
the companion's and the scenario's start) are the thin shells that read the files.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import margins, model, scheduling
from .config import Airframe, BatteryMap, ConfigError, STATE_NAMES, config_hash, load_design, load_table
from .gainfile import GainFileError, GainSet, as_array, parse_document, read_gain_document

GRID_POINTS = 21            # grid points per scheduling variable
LMI_TOL = 1e-7              # LMI max eigenvalue allowed above its bound, relative to its norm
EQ_TOL = 1e-8               # relative error allowed on K = Y X^-1 and Ko = T^-1 F
OBSERVER_DT_S = 0.01        # Euler step the companion integrates the observer with
POLE_TOL = 1e-6             # relative slack on the observer pole bounds
BASELINE_TOL = 1e-6         # relative error allowed between K_b and the re-computed LQR

SECTIONS = ("consistency", "stability", "controller", "baseline", "observer", "loop", "hash")


@dataclass(frozen=True)
class Row:
    file: str
    check: str                 # e.g. "K = Y X^-1"
    ok: bool
    worst: str                 # the worst value found, or what is wrong
    section: str               # one of SECTIONS


@dataclass(frozen=True)
class Report:
    path: str
    rows: list                 # list[Row]
    gains: GainSet | None = None   # the parsed gain set the rows are about

    @property
    def ok(self) -> bool:
        return all(r.ok for r in self.rows)

    @property
    def failed(self) -> list:
        return [r for r in self.rows if not r.ok]

    @property
    def reason(self) -> str:
        """One line naming the file and every failed check with its worst value; "" if ok."""
        if self.ok:
            return ""
        return (f"{self.path}: certificate fails: "
                + "; ".join(f"{r.check} ({r.worst})" for r in self.failed))


# --------------------------------------------------------------------------- rebuilding


def airframe_from_doc(doc: dict, path) -> tuple[Airframe, BatteryMap]:
    """Airframe and battery map from the airframe document stored in a gain file."""
    ad = doc["config"]["airframe_doc"]
    try:
        if "airframe" not in ad or "battery" not in ad:
            raise ConfigError(f"{path}: config.airframe_doc: needs [airframe] and [battery]")
        af = load_table(Airframe, ad["airframe"], f"{path}: config.airframe_doc.airframe")
        bat = load_table(BatteryMap, ad["battery"], f"{path}: config.airframe_doc.battery")
    except ConfigError as exc:
        raise GainFileError(str(exc).splitlines()[0]) from None
    return af, bat


def grid_points(variables, battery: BatteryMap, nominal_mass_kg: float,
                n_per_var: int = GRID_POINTS) -> list[tuple[float, np.ndarray]]:
    """(mass_kg, eff (4,)) on a uniform grid of each variable in its own unit."""
    axes = [np.linspace(v.lo, v.hi, n_per_var) for v in variables]
    points = []
    for combo in itertools.product(*axes):
        mass = nominal_mass_kg
        eff = np.ones(4)
        for value, v in zip(combo, variables):
            if v.kind == "mass":
                mass = float(value)
            else:
                e = value if v.kind == "eff" else battery.eff(value)
                for m in v.motors:
                    eff[m - 1] = e
        points.append((mass, eff))
    return points


def closed_loop_worst(af: Airframe, variables, battery: BatteryMap, K: np.ndarray,
                      points, rotor_states: bool = False) -> float:
    """max Re eig(A_a + B_a(m, eff) K(mu)) over the points, K(mu) = sum mu_i K_i (on the
    design model with the motor lag, model.augmented_lag, with `rotor_states`).

    The closed-loop matrices are stacked and their eigenvalues taken in one call (the
    same LAPACK routine per matrix as a loop of eigvals)."""
    if not points:
        return -np.inf
    plant = model.augmented_lag if rotor_states else model.augmented
    n = K.shape[-1]
    Acl = np.empty((len(points), n, n))
    for k, (mass, eff) in enumerate(points):
        t, _ = scheduling.coordinates(variables, battery, eff, mass)
        mu = scheduling.weights_from_coordinates(t)
        Aa, Ba, _ = plant(af, mass, eff, scaled=True)
        Acl[k] = Aa + Ba @ scheduling.interpolate(mu, K)
    return float(np.linalg.eigvals(Acl).real.max())


def xi_blocks(A, B, G, X, Y, Qh, Rh, gamma, bmat=np.block):
    """Xi of (43) for plant vertex (A, B, G) and gain vertex (X, Y), as printed (defect 9),
    with Q^1/2 = Qh and R^1/2 = Rh; `bmat` joins the blocks (np.block here, cvxpy's bmat
    for the synthesis's variables in gains/synth.py)."""
    n, m, w = A.shape[0], B.shape[1], G.shape[1]
    AXBY = A @ X + B @ Y
    Z = np.zeros
    return bmat([[AXBY + AXBY.T, G, Y.T @ Rh, X @ Qh],
                 [G.T, -gamma * np.eye(w), Z((w, m)), Z((w, n))],
                 [Rh @ Y, Z((m, w)), -np.eye(m), Z((m, n))],
                 [Qh @ X, Z((n, w)), Z((n, m)), -np.eye(n)]])


def xi_matrix(A, B, G, X, Y, q_diag, r_diag, gamma) -> np.ndarray:
    """Xi of (43) with the diagonal weights Q, R of a gain file."""
    return xi_blocks(A, B, G, X, Y, np.diag(np.sqrt(q_diag)), np.diag(np.sqrt(r_diag)), gamma)


def lmi_excess(M: np.ndarray, bound: float) -> float:
    """(lambda_max(sym M) - bound) / max(1, ||M||_2): <= LMI_TOL means M <= bound I holds."""
    S = (M + M.T) / 2
    lam = np.linalg.eigvalsh(S)
    return float((lam[-1] - bound) / max(1.0, np.abs(lam).max()))


def controller_lmi_worst(plants, X, Y, q_diag, r_diag, gamma, margin) -> float:
    """Worst lmi_excess over Xi_ii (all i) and Xi_ij + Xi_ji (i < j), bound -margin."""
    worst = -np.inf
    nv = len(plants)
    for i in range(nv):
        for j in range(i, nv):
            Aj, Bj, Gj = plants[j]
            M = xi_matrix(Aj, Bj, Gj, X[i], Y[i], q_diag, r_diag, gamma)
            if j != i:
                Ai, Bi, Gi = plants[i]
                M = M + xi_matrix(Ai, Bi, Gi, X[j], Y[j], q_diag, r_diag, gamma)
            worst = max(worst, lmi_excess(M, -margin))
    return worst


def observer_lmis(A, C, T, F, alpha, radius) -> tuple[np.ndarray, np.ndarray]:
    """LMI (23) with decay alpha, A'T + TA - C'F' - FC + 2 alpha T, and the disk LMI
    [[-r T, (TA - FC)'], [TA - FC, -r T]] (poles of A - Ko C within radius r)."""
    D = T @ A - F @ C
    decay = D + D.T + 2.0 * alpha * T
    disk = np.block([[-radius * T, D.T], [D, -radius * T]])
    return decay, disk


def measurement_matrix(measured_idx) -> np.ndarray:
    """C: the rows of the 12x12 identity for the measured states."""
    return np.eye(len(STATE_NAMES))[list(measured_idx), :]


def rel_err(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-300))


def _solve_err(M: np.ndarray, rhs: np.ndarray, expected: np.ndarray) -> float:
    """rel_err(M^-1 rhs, expected); inf when M is singular (a tampered certificate)."""
    try:
        return rel_err(np.linalg.solve(M, rhs), expected)
    except np.linalg.LinAlgError:
        return np.inf


# --------------------------------------------------------------------------- checks


def _fmt(x: float) -> str:
    return f"{x:.3g}"


# What numpy and the model raise on a document that parses but holds absurd numbers
# (1e308 entries, a zero or negative mass or weight): a failed check, not a traceback.
_NUMERIC_ERRORS = (np.linalg.LinAlgError, ValueError, ZeroDivisionError, FloatingPointError,
                   OverflowError)


def check_document(doc: dict, gs: GainSet, name: str, loop: bool = False) -> list[Row]:
    """Checks 1-5 on a parsed gain document (`gs = parse_document(doc, path)`), one Row
    each, named `name` in the file column. Pure: check 6 needs the file system
    (hash_row). Raises GainFileError when the document cannot be rebuilt at all; numbers
    the checks cannot evaluate give one failed row "certificate evaluation"."""
    try:
        with np.errstate(all="ignore"):
            rows = _check_document(doc, gs, name)
            if loop and gs.loop is not None:
                _loop_rows(rows, gs, name, *airframe_from_doc(doc, gs.path))
            return rows
    except GainFileError:
        raise
    except _NUMERIC_ERRORS as exc:
        text = " ".join(f"{type(exc).__name__}: {exc}".split())[:120]
        return [Row(name, "certificate evaluation", False, f"cannot be evaluated ({text})",
                    "consistency")]


def _check_document(doc: dict, gs: GainSet, name: str) -> list[Row]:
    """The rows of every check, section by section: file consistency, stability at the
    vertices and on the grid, the controller certificate, the observer certificate."""
    af, bat = airframe_from_doc(doc, gs.path)
    rows: list[Row] = []
    _consistency_rows(rows, doc, gs, name, af, bat)
    _stability_rows(rows, gs, name, af, bat)
    _controller_rows(rows, doc, gs, name, af)
    _baseline_rows(rows, doc, gs, name, af)
    _observer_rows(rows, doc, gs, name, af)
    return rows


LOOP_TOL_MS = 0.1           # stated vs rebuilt delay margin (the scan's bisection is 0.05 ms)


def loop_grid(gs: GainSet, bat: BatteryMap) -> list:
    """[(mass_kg, eff, K(delta))] on margins.LOOP_GRID_POINTS points per variable."""
    out = []
    for mass, eff in grid_points(gs.variables, bat, gs.nominal_mass_kg,
                                 margins.LOOP_GRID_POINTS):
        t, _ = scheduling.coordinates(gs.variables, bat, eff, mass)
        mu = scheduling.weights_from_coordinates(t)
        out.append((mass, eff, scheduling.interpolate(mu, gs.K),
                    None if gs.K_rotor is None else scheduling.interpolate(mu, gs.K_rotor)))
    return out


def loop_section(gs: GainSet, af: Airframe, bat: BatteryMap, rate_hz: float,
                 delay_ms: float, min_delay_margin_ms: float) -> dict:
    """The gain file's "loop" section for `gs` (margins.loop_section on loop_grid)."""
    return margins.loop_section(gs, af, rate_hz, delay_ms, min_delay_margin_ms,
                                loop_grid(gs, bat))


def _loop_rows(rows: list, gs: GainSet, name: str, af, bat) -> None:
    """6. The sampled loop keeps the stated delay margin."""
    stated = gs.loop
    again = loop_section(gs, af, bat, stated["rate_hz"], stated["delay_ms"],
                         stated["min_delay_margin_ms"])
    worst, need = margins.loop_worst_ms(again), float(stated["min_delay_margin_ms"])
    rows.append(Row(name, f"delay margin >= {need:g} ms at {stated['rate_hz']:g} Hz",
                    worst >= need, f"{worst:.4g} ms", "loop"))
    claimed = margins.loop_worst_ms(stated)
    rows.append(Row(name, "stated delay margin reproduces",
                    abs(claimed - worst) <= LOOP_TOL_MS,
                    f"stated {claimed:.4g} ms, rebuilt {worst:.4g} ms", "loop"))


def lqr_gain(Aa: np.ndarray, Ba: np.ndarray, q_diag, r_diag) -> np.ndarray:
    """K = -R^-1 B' P, P the stabilising solution of A'P + P A - P B R^-1 B' P + Q = 0
    (scipy, imported here: the companion's start-up check is the only other caller)."""
    import scipy.linalg
    R = np.diag(np.asarray(r_diag, dtype=float))
    P = scipy.linalg.solve_continuous_are(Aa, Ba, np.diag(np.asarray(q_diag, dtype=float)), R)
    return -np.linalg.solve(R, Ba.T @ P)


def design_model(gs: GainSet):
    """The design model function of a gain file: model.augmented, or with rotor
    states model.augmented_lag."""
    return model.augmented_lag if gs.K_rotor is not None else model.augmented


def design_gains(af, gs: GainSet) -> np.ndarray:
    """(nv, 4, n) vertex gains on the design state (model.design_gain)."""
    if gs.K_rotor is None:
        return gs.K
    return np.stack([model.design_gain(af, K, Kr) for K, Kr in zip(gs.K, gs.K_rotor)])


def _baseline_rows(rows: list, doc: dict, gs: GainSet, name: str, af) -> None:
    """4. The baseline gain: stable where it was designed, and the LQR of the weights."""
    mass, eff = gs.baseline_point
    Aa, Ba, _ = design_model(gs)(af, mass, eff, scaled=True)
    K_b = model.design_gain(af, gs.K_baseline, gs.K_rotor_baseline)
    worst = float(np.linalg.eigvals(Aa + Ba @ K_b).real.max())
    rows.append(Row(name, "baseline Hurwitz", worst < 0, f"max Re {_fmt(worst)}", "baseline"))
    q = as_array(doc["Q"], (Aa.shape[0],), gs.path, "Q")
    r = as_array(doc["R"], (4,), gs.path, "R")
    err = rel_err(K_b, lqr_gain(Aa, Ba, q, r))
    rows.append(Row(name, "baseline = LQR(Q, R)", err <= BASELINE_TOL, f"rel err {_fmt(err)}",
                    "baseline"))


def _consistency_rows(rows: list, doc: dict, gs: GainSet, name: str, af, bat) -> None:
    """1. The vertices are the polytope's, the input scale the airframe's, the stored
    hash that of the stored documents."""
    path = gs.path
    problems = []
    try:
        table = scheduling.vertex_table(gs.variables, bat, gs.nominal_mass_kg)
    except ValueError as exc:
        raise GainFileError(f"{path}: variables: {exc}") from None
    for i, (a, b) in enumerate(zip(table, gs.vertices)):
        if not (np.isclose(a.mass_kg, b.mass_kg, rtol=1e-12) and
                np.allclose(a.eff, b.eff, rtol=1e-12, atol=1e-12)):
            problems.append(f"vertex {i} is not the polytope's")
    if not np.isclose(gs.input_scale_pwm, af.pwm_max, rtol=1e-12):
        problems.append("input_scale_pwm != airframe pwm_max")
    cfg = doc["config"]
    if config_hash({"design": cfg["design_doc"], "airframe": cfg["airframe_doc"]}) != gs.config_hash:
        problems.append("stored hash does not match stored documents")
    rows.append(Row(name, "file consistency", not problems,
                    "; ".join(problems) if problems else f"{len(table)} vertices", "consistency"))


def _stability_rows(rows: list, gs: GainSet, name: str, af, bat) -> None:
    """2. The closed loop is Hurwitz at the vertices and on the grid."""
    for check, points in (
            ("Hurwitz at vertices", [(v.mass_kg, v.eff) for v in gs.vertices]),
            (f"Hurwitz on grid {GRID_POINTS}^{len(gs.variables)}",
             grid_points(gs.variables, bat, gs.nominal_mass_kg))):
        worst = closed_loop_worst(af, gs.variables, bat, design_gains(af, gs), points,
                                  rotor_states=gs.K_rotor is not None)
        rows.append(Row(name, check, worst < 0, f"max Re {_fmt(worst)}", "stability"))


def _controller_rows(rows: list, doc: dict, gs: GainSet, name: str, af) -> None:
    """3. The controller certificate: LMIs (43)-(44), X > 0 and W >= X^-1, K = Y X^-1,
    and one X in common mode."""
    path = gs.path
    plant = design_model(gs)
    plants = [plant(af, v.mass_kg, v.eff, scaled=True) for v in gs.vertices]
    nd = plants[0][0].shape[0]
    q = as_array(doc["Q"], (nd,), path, "Q")
    r = as_array(doc["R"], (4,), path, "R")
    gamma, margin = float(doc["gamma"]), float(doc["margin"])
    nv = len(gs.vertices)
    verts = doc["vertices"]
    X, Y, W = ([as_array(verts[i][k], shape, path, f"vertices[{i}].{k}") for i in range(nv)]
               for k, shape in (("X", (nd, nd)), ("Y", (4, nd)), ("W", (nd, nd))))
    worst_lmi = controller_lmi_worst(plants, X, Y, q, r, gamma, margin)
    rows.append(Row(name, "controller LMIs (43)-(44)", worst_lmi <= LMI_TOL,
                    f"excess {_fmt(worst_lmi)}", "controller"))
    # X > 0 (bound margin) and W - X^-1 >= 0, i.e. [[W, I], [I, X]] >= 0.
    worst_x = -np.inf
    for Xi, Wi in zip(X, W):
        worst_x = max(worst_x, lmi_excess(-Xi, -margin))
        # W >= X^-1 as the Schur form the synthesis imposes, so the tolerance is
        # relative to the size of W and X rather than to the (small) W - X^-1.
        eye = np.eye(Xi.shape[0])
        worst_x = max(worst_x, lmi_excess(-np.block([[Wi, eye], [eye, Xi]]), 0.0))
    rows.append(Row(name, "X > 0, W >= X^-1", worst_x <= LMI_TOL, f"excess {_fmt(worst_x)}",
                    "controller"))
    # K' = X^-1 Y' (X symmetric).
    worst_k = max(_solve_err(Xi, Yi.T, Ki.T)
                  for Xi, Yi, Ki in zip(X, Y, design_gains(af, gs)))
    rows.append(Row(name, "K = Y X^-1", worst_k <= EQ_TOL, f"rel err {_fmt(worst_k)}",
                    "controller"))
    if gs.mode == "common":
        worst_c = max(rel_err(Xi, X[0]) for Xi in X)
        rows.append(Row(name, "common X", worst_c == 0.0, f"rel diff {_fmt(worst_c)}",
                        "controller"))


def _observer_rows(rows: list, doc: dict, gs: GainSet, name: str, af) -> None:
    """4. The observer certificate: LMIs (23) with the disk, T >= I, Ko = T^-1 F and the
    observer's poles (decay, disk, the Euler step's spectral radius)."""
    path = gs.path
    nv = len(gs.vertices)
    verts = doc["vertices"]
    margin = float(doc["margin"])
    obs = doc["observer"]
    alpha, radius = float(obs["decay_1_s"]), float(obs["max_eig_1_s"])
    A = model.state_matrix(af)
    C = measurement_matrix(gs.measured_idx)
    nm = len(gs.measured)
    worst_o, worst_t, worst_ko = -np.inf, -np.inf, 0.0
    decay_min, mag_max, euler_max = np.inf, 0.0, 0.0
    for i in range(nv):
        T = gs.P_obs[i]
        F = as_array(verts[i]["F_obs"], (12, nm), path, f"vertices[{i}].F_obs")
        decay, disk = observer_lmis(A, C, T, F, alpha, radius)
        worst_o = max(worst_o, lmi_excess(decay, -margin), lmi_excess(disk, 0.0))
        worst_t = max(worst_t, lmi_excess(-(T - np.eye(12)), 0.0))
        worst_ko = max(worst_ko, _solve_err(T, F, gs.Ko[i]))
        Ao = A - gs.Ko[i] @ C
        lam = np.linalg.eigvals(Ao)
        decay_min = min(decay_min, float(-lam.real.max()))
        mag_max = max(mag_max, float(np.abs(lam).max()))
        euler_max = max(euler_max, float(np.abs(np.linalg.eigvals(
            np.eye(12) + OBSERVER_DT_S * Ao)).max()))
    rows.append(Row(name, "observer LMIs (23) + disk, T >= I",
                    worst_o <= LMI_TOL and worst_t <= LMI_TOL,
                    f"excess {_fmt(max(worst_o, worst_t))}", "observer"))
    rows.append(Row(name, "Ko = T^-1 F", worst_ko <= EQ_TOL, f"rel err {_fmt(worst_ko)}",
                    "observer"))
    poles_ok = (decay_min >= alpha * (1 - POLE_TOL) and mag_max <= radius * (1 + POLE_TOL)
                and euler_max < 1.0)
    rows.append(Row(name, "observer poles", poles_ok,
                    f"decay {_fmt(decay_min)} >= {_fmt(alpha)}, |eig| {_fmt(mag_max)} <= "
                    f"{_fmt(radius)}, Euler {OBSERVER_DT_S} s rho {_fmt(euler_max)}",
                    "observer"))


def resolve_design_file(gain_path: Path, design_file: str) -> Path:
    """The design file a gain file names: relative to the gain file's folder, else as given."""
    p = Path(design_file)
    if p.is_absolute():
        return p
    beside = Path(gain_path).parent / p
    return beside if beside.exists() or not p.exists() else p


def hash_row(gain_path: Path, design_file: str, stored_hash: str, name: str) -> Row:
    """Check 6: the design file named in the gain file still hashes to the stored hash."""
    design_path = resolve_design_file(gain_path, design_file)
    try:
        current = load_design(design_path).hash
    except ConfigError as exc:
        return Row(name, "config hash", False, str(exc).splitlines()[0], "hash")
    if current != stored_hash:
        return Row(name, "config hash", False,
                   f"{design_file} changed: {current[:12]} != stored {stored_hash[:12]}", "hash")
    return Row(name, "config hash", True, f"{design_file} {current[:12]}", "hash")


def certify_file(path, *, check_design: bool = True) -> Report:
    """Read one gain file and run every check on it (check 6 only with `check_design`).

    Raises GainFileError (one line naming the file) when the file cannot be read or is
    malformed; a readable file whose certificate fails gives a Report with ok False."""
    path = Path(path)
    doc = read_gain_document(path)
    gs = parse_document(doc, path)
    name = str(path)
    rows = check_document(doc, gs, name, loop=True)
    if check_design:
        rows.append(hash_row(path, doc["config"]["design_file"], gs.config_hash, name))
    return Report(path=name, rows=rows, gains=gs)


def flight_check(path, af, force: bool = False):
    """(GainSet, problems): the gain file parsed, and what stands against flying it with
    the airframe `af` (an AirframeConfig): every failed check of its certificate (checks
    1-5; the design-file hash is left out, as design files are not deployed) and an
    airframe other than the one flown. Raises GainFileError when the file is unreadable,
    and ConfigError when it has problems unless `force` (`lpvftc companion` and `lpvftc
    scenario` --force-gains)."""
    path = Path(path)
    doc = read_gain_document(path)
    gains = parse_document(doc, path)
    problems = [f"{r.check} ({r.worst})" for r in check_document(doc, gains, str(path))
                if not r.ok]
    if airframe_from_doc(doc, path) != (af.airframe, af.battery):
        problems.append(f"designed for another airframe than {af.source}")
    if problems and not force:
        raise ConfigError(f"{path}: refused: {'; '.join(problems)} "
                          f"(--force-gains flies it anyway)")
    return gains, problems

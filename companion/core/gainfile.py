"""Runtime loader of gain files (format "lpvftc-gains/1"), numpy only.

Input: a JSON gain file written by `gains.synth` (`lpvftc synth`). Output: a frozen
`GainSet` holding what the companion needs at run time:
- K     (n_vertices, 4, 16): state-feedback vertex gains of (40), v = K x_a in the scaled
        input v = u_pwm / input_scale_pwm, x_a = [4 integrals; 12 states] (model.py);
- Ko    (n_vertices, 12, n_meas): observer vertex gains of (16)-(17), Ko_i = T^-1 F_i;
- P_obs (n_vertices, 12, 12): observer Lyapunov matrices T, used by the adaptive law (28);
- the scheduling variables and vertices, in the canonical order of
  `scheduling.vertex_table` (variable 0 the most significant bit, bit 0 = lo);
- K_baseline (4, 16): the fixed gain of the kinds that do not schedule it (baseline,
  voltage-comp, alloc-only), the Riccati (LQR) gain of the design weights at the healthy
  vertex and nominal mass, in the section "baseline" {"K", "kind": "lqr", "vertex":
  {"mass_kg", "eff"}}. A file without it (written before it existed) is refused,
  naming the file and telling to re-run `lpvftc synth`: falling back to a vertex gain
  would silently fly another baseline than the one every result is compared with.

The certificate stored beside the gains (X, Y, W, F_obs) is validated for shape and
finiteness here and re-checked numerically by `gains.verify`.

Every failure (missing file, not JSON, wrong format tag, missing or unknown key, wrong
shape, non-finite number, vertex count != 2**n, vertices out of order) raises
`GainFileError` with one line that names the file and the problem.
"""
from __future__ import annotations

import itertools
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from . import scheduling
from .config import ConfigError, N_MOTORS, N_STATES, STATE_NAMES, SchedVar, load_table
from .model import N_AUG

FORMAT = "lpvftc-gains/1"
MODES = ("paper", "common")

TOP_KEYS = ("format", "mode", "config", "variables", "nominal_mass_kg", "input_scale_pwm",
            "Q", "R", "gamma", "margin", "vertices", "baseline", "observer", "solver",
            "check")
# Optional top-level "loop": the sampled-loop margins the synthesis certified
# (gains/synth.py, companion.core.certificate.loop_section).
LOOP_KEYS = ("rate_hz", "delay_ms", "min_delay_margin_ms", "grid_points_per_var",
             "worst_delay_margin_ms", "gains")
# Optional top-level "rotor_states": the design model had the motor lag
# (model.augmented_lag): Q, X, Y, W are on its 20 states, and every vertex and the
# baseline carry "K_rotor" (4x4, motor space) beside "K" (4x16 on x_a).
OPTIONAL_TOP_KEYS = ("loop", "rotor_states")
ROTOR_KEYS = ("omega_m_rad_s", "coordinates")
BASELINE_KEYS = ("K", "kind", "vertex")
BASELINE_VERTEX_KEYS = ("mass_kg", "eff")
BASELINE_KINDS = ("lqr",)
VARIABLE_KEYS = ("name", "kind", "lo", "hi", "motors")
VERTEX_KEYS = ("bits", "values", "mass_kg", "eff", "K", "Y", "X", "W", "Ko", "P_obs", "F_obs")
# The sections of plain values: every key and the kind of its value (`_section`);
# observer.measured (list) is checked by `_observer`.
SECTION_KINDS = {
    "config": {"design_file": str, "hash": str, "design_doc": dict, "airframe_doc": dict},
    "observer": {"form": str, "measured": list, "decay_1_s": float, "max_eig_1_s": float},
    "solver": {"name": str, "status": str, "controller_solve_s": float,
               "observer_solve_s": float, "objective": float, "cvxpy_version": str},
    "check": {"grid_points_per_var": float, "worst_real_part": float},
}


class GainFileError(ConfigError):
    """A gain file is missing, unreadable or malformed."""


# --------------------------------------------------------------------------- helpers


def _reject_constant(name: str):
    # json accepts NaN, Infinity and -Infinity by default; a gain file may not hold them.
    raise ValueError(f"non-finite number {name}")


def read_gain_document(path) -> dict:
    """Read and JSON-parse a gain file and check its format tag (no other validation)."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"), parse_constant=_reject_constant)
    except FileNotFoundError:
        raise GainFileError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise GainFileError(f"{path}: is a directory, expected a gain file") from None
    except PermissionError:
        raise GainFileError(f"{path}: permission denied") from None
    except UnicodeDecodeError:          # (a ValueError: before it)
        raise GainFileError(f"{path}: not a UTF-8 text file") from None
    except MemoryError:
        raise GainFileError(f"{path}: too large to read") from None
    except OSError as exc:
        raise GainFileError(f"{path}: cannot read ({exc.strerror})") from None
    except json.JSONDecodeError as exc:     # (a ValueError: before it)
        raise GainFileError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno} "
                            f"column {exc.colno})") from None
    except RecursionError:
        raise GainFileError(f"{path}: not valid JSON (nested too deeply)") from None
    except ValueError as exc:           # a non-finite constant (_reject_constant)
        raise GainFileError(f"{path}: {exc}") from None
    if not isinstance(doc, dict):
        raise GainFileError(f"{path}: expected a JSON object at top level, "
                            f"got {type(doc).__name__}")
    if "format" not in doc:
        raise GainFileError(f"{path}: missing key 'format' (expected {FORMAT!r})")
    if doc["format"] != FORMAT:
        raise GainFileError(f"{path}: format is {doc['format']!r}, expected {FORMAT!r}")
    return doc


def check_keys(table: Any, keys: tuple[str, ...], path, where: str) -> dict:
    """`table` must be an object holding exactly `keys`."""
    if not isinstance(table, dict):
        raise GainFileError(f"{path}: {where}: expected an object, got {type(table).__name__}")
    missing = [k for k in keys if k not in table]
    if missing:
        raise GainFileError(f"{path}: {where}: missing key '{missing[0]}'")
    unknown = sorted(set(table) - set(keys))
    if unknown:
        raise GainFileError(f"{path}: {where}: unknown key '{unknown[0]}'")
    return table


def as_array(value: Any, shape: tuple[int, ...], path, where: str) -> np.ndarray:
    """Nested lists of finite numbers of exactly `shape` -> read-only float64 array."""
    try:
        arr = np.array(value)
    except ValueError:
        raise GainFileError(f"{path}: {where}: ragged array, expected shape {shape}") from None
    if arr.shape != shape:
        raise GainFileError(f"{path}: {where}: shape {arr.shape}, expected {shape}")
    if arr.size and arr.dtype.kind not in "iuf":
        raise GainFileError(f"{path}: {where}: expected numbers, got {arr.dtype.kind!r} data")
    arr = arr.astype(float)
    if not np.all(np.isfinite(arr)):
        raise GainFileError(f"{path}: {where}: non-finite number")
    arr.setflags(write=False)
    return arr


def as_number(value: Any, path, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise GainFileError(f"{path}: {where}: expected a number, got {value!r}")
    if not math.isfinite(value):
        raise GainFileError(f"{path}: {where}: non-finite number")
    return float(value)


def as_string(value: Any, path, where: str) -> str:
    if not isinstance(value, str):
        raise GainFileError(f"{path}: {where}: expected a string, got {value!r}")
    return value


# --------------------------------------------------------------------------- gain set


@dataclass(frozen=True, eq=False)
class GainSet:
    path: str
    mode: str                               # "paper" (X_i per vertex) or "common" (one X)
    variables: tuple[SchedVar, ...]
    vertices: list                          # list[scheduling.Vertex], canonical order
    K: np.ndarray                           # (nv, 4, 16), scaled input per x_a
    Ko: np.ndarray                          # (nv, 12, n_meas)
    P_obs: np.ndarray                       # (nv, 12, 12)
    measured: tuple[str, ...]
    measured_idx: tuple[int, ...]           # indices into config.STATE_NAMES
    nominal_mass_kg: float
    input_scale_pwm: float                  # PWM = input_scale_pwm * v
    config_hash: str
    worst_real_part: float                  # max Re eig of A_a + B_a K over the design grid
    # The fixed gain K_b (4, 16) of the kinds that do not schedule the gain, scaled input
    # per x_a, and the (mass kg, eff (4,)) it was designed at. A GainSet built in memory
    # without one (tests whose vertex gains are already Riccati gains) flies the healthy
    # vertex gain at the nominal mass instead (control.make_params).
    K_baseline: np.ndarray | None = None
    baseline_point: tuple | None = None
    # Rotor-state feedback (files with "rotor_states"): v = K x_a + K_rotor T, T the
    # rotors' modelled commands (ControllerState.lag, scaled); None means zeros.
    K_rotor: np.ndarray | None = None              # (nv, 4, 4)
    K_rotor_baseline: np.ndarray | None = None     # (4, 4)
    # The certified sampled loop (section "loop"): rate_hz, delay_ms, min_delay_margin_ms,
    # grid_points_per_var, worst_delay_margin_ms, gains (one row per vertex and the
    # baseline); None in a file without one.
    loop: dict | None = None

    def gain(self, mu: np.ndarray) -> np.ndarray:
        """K(delta) = sum_i mu_i K_i (4x16) for the weights mu over the vertices."""
        mu = np.asarray(mu, dtype=float)
        if mu.shape != (self.K.shape[0],):
            raise ValueError(f"expected {self.K.shape[0]} weights, got shape {mu.shape}")
        return scheduling.interpolate(mu, self.K)


def _variables(doc: dict, path) -> tuple[SchedVar, ...]:
    raw = doc["variables"]
    if not isinstance(raw, list) or not raw:
        raise GainFileError(f"{path}: variables: expected a non-empty list")
    out = []
    for i, v in enumerate(raw):
        where = f"variables[{i}]"
        check_keys(v, VARIABLE_KEYS, path, where)
        try:
            out.append(load_table(SchedVar, v, f"{path}: {where}"))
        except ConfigError as exc:
            raise GainFileError(str(exc)) from None
        if not out[-1].lo < out[-1].hi:
            raise GainFileError(f"{path}: {where}: lo must be below hi")
    variables = tuple(out)
    try:
        scheduling.check_variables(variables)
    except ValueError as exc:
        raise GainFileError(f"{path}: variables: {exc}") from None
    return variables


def _section(doc: dict, name: str, path) -> dict:
    """doc[name] holds exactly the keys of SECTION_KINDS[name], each of its kind."""
    table = check_keys(doc[name], tuple(SECTION_KINDS[name]), path, name)
    for key, kind in SECTION_KINDS[name].items():
        where = f"{name}.{key}"
        if kind is str:
            as_string(table[key], path, where)
        elif kind is float:
            as_number(table[key], path, where)
        elif kind is dict and not isinstance(table[key], dict):
            raise GainFileError(f"{path}: {where}: expected an object")
    return table


def _header(doc: dict, path) -> tuple[str, str]:
    """format, mode and the config section; returns (mode, config hash)."""
    if isinstance(doc, dict) and "baseline" not in doc:
        raise GainFileError(f"{path}: no 'baseline' gain (the LQR gain of the kinds that do "
                            "not schedule it): the file predates it, re-run lpvftc synth "
                            "with its design config")
    check_keys(doc, TOP_KEYS + tuple(k for k in OPTIONAL_TOP_KEYS if k in doc), path,
               "top level")
    if doc["format"] != FORMAT:
        raise GainFileError(f"{path}: format is {doc['format']!r}, expected {FORMAT!r}")
    mode = doc["mode"]
    if mode not in MODES:
        raise GainFileError(f"{path}: mode is {mode!r}, expected one of {', '.join(MODES)}")
    return mode, _section(doc, "config", path)["hash"]


def _observer(doc: dict, path) -> tuple[tuple[str, ...], tuple[int, ...]]:
    """The observer section; returns (measured state names, their indices)."""
    measured = _section(doc, "observer", path)["measured"]
    if (not isinstance(measured, list) or not measured
            or any(not isinstance(s, str) or s not in STATE_NAMES for s in measured)
            or len(set(measured)) != len(measured)):
        raise GainFileError(f"{path}: observer.measured: expected distinct state names "
                            f"from {', '.join(STATE_NAMES)}")
    return tuple(measured), tuple(STATE_NAMES.index(s) for s in measured)


def design_size(doc: dict) -> int:
    """States of the design model: N_AUG, or N_AUG + 4 with "rotor_states"."""
    return N_AUG + (N_MOTORS if "rotor_states" in doc else 0)


def _vertices(doc: dict, path, variables, nm: int) -> tuple[list, list, list, list, list]:
    """The vertices in canonical order; returns (Vertex list, K, Ko, P_obs, K_rotor per
    vertex; K_rotor empty without "rotor_states")."""
    raw = doc["vertices"]
    n = len(variables)
    if not isinstance(raw, list):
        raise GainFileError(f"{path}: vertices: expected a list")
    if len(raw) != 2 ** n:
        raise GainFileError(f"{path}: vertices: {len(raw)} vertices, expected 2**{n} = {2 ** n}")
    nd = design_size(doc)
    shapes = {"K": (N_MOTORS, N_AUG), "Y": (N_MOTORS, nd), "X": (nd, nd),
              "W": (nd, nd), "Ko": (N_STATES, nm), "P_obs": (N_STATES, N_STATES),
              "F_obs": (N_STATES, nm)}
    keys = VERTEX_KEYS
    if "rotor_states" in doc:
        shapes["K_rotor"] = (N_MOTORS, N_MOTORS)
        keys = VERTEX_KEYS + ("K_rotor",)
    vertices, K, Ko, P, K_rotor = [], [], [], [], []
    for i, (v, bits) in enumerate(zip(raw, itertools.product((0, 1), repeat=n))):
        where = f"vertices[{i}]"
        check_keys(v, keys, path, where)
        if v["bits"] != list(bits):
            raise GainFileError(f"{path}: {where}.bits is {v['bits']!r}, expected {list(bits)} "
                                "(canonical vertex order)")
        values = as_array(v["values"], (n,), path, f"{where}.values")
        for j, (b, var) in enumerate(zip(bits, variables)):
            if values[j] != (var.hi if b else var.lo):
                raise GainFileError(f"{path}: {where}.values[{j}] = {values[j]!r} is not the "
                                    f"{'hi' if b else 'lo'} end of variable {var.name!r}")
        mass = as_number(v["mass_kg"], path, f"{where}.mass_kg")
        eff = np.array(as_array(v["eff"], (N_MOTORS,), path, f"{where}.eff"))
        arrays = {k: as_array(v[k], s, path, f"{where}.{k}") for k, s in shapes.items()}
        vertices.append(scheduling.Vertex(bits=tuple(bits), values=tuple(float(x) for x in values),
                                          mass_kg=mass, eff=eff))
        K.append(arrays["K"])
        Ko.append(arrays["Ko"])
        P.append(arrays["P_obs"])
        if "K_rotor" in arrays:
            K_rotor.append(arrays["K_rotor"])
    return vertices, K, Ko, P, K_rotor


def _baseline(doc: dict, path) -> tuple[np.ndarray, tuple, np.ndarray | None]:
    """The "baseline" section: (K_b (4, 16), (mass_kg, eff (4,)), K_rotor (4, 4) or None)."""
    rotor = "rotor_states" in doc
    b = check_keys(doc["baseline"], BASELINE_KEYS + (("K_rotor",) if rotor else ()), path,
                   "baseline")
    if b["kind"] not in BASELINE_KINDS:
        raise GainFileError(f"{path}: baseline.kind is {b['kind']!r}, expected one of "
                            f"{', '.join(BASELINE_KINDS)}")
    vtx = check_keys(b["vertex"], BASELINE_VERTEX_KEYS, path, "baseline.vertex")
    mass = as_number(vtx["mass_kg"], path, "baseline.vertex.mass_kg")
    if mass <= 0:
        raise GainFileError(f"{path}: baseline.vertex.mass_kg must be positive")
    eff = as_array(vtx["eff"], (N_MOTORS,), path, "baseline.vertex.eff")
    K_rotor = (as_array(b["K_rotor"], (N_MOTORS, N_MOTORS), path, "baseline.K_rotor")
               if rotor else None)
    return as_array(b["K"], (N_MOTORS, N_AUG), path, "baseline.K"), (mass, eff), K_rotor


def _frozen_stack(mats) -> np.ndarray:
    arr = np.stack(mats)
    arr.setflags(write=False)
    return arr


def parse_document(doc: dict, path) -> GainSet:
    """Validate a parsed gain document and build the GainSet (`path` names it in errors).
    The sections are checked in the file's order, each by its own function."""
    mode, config_hash_ = _header(doc, path)
    variables = _variables(doc, path)
    nominal = as_number(doc["nominal_mass_kg"], path, "nominal_mass_kg")
    scale = as_number(doc["input_scale_pwm"], path, "input_scale_pwm")
    if nominal <= 0 or scale <= 0:
        raise GainFileError(f"{path}: nominal_mass_kg and input_scale_pwm must be positive")
    if "rotor_states" in doc:
        check_keys(doc["rotor_states"], ROTOR_KEYS, path, "rotor_states")
        as_number(doc["rotor_states"]["omega_m_rad_s"], path, "rotor_states.omega_m_rad_s")
        if doc["rotor_states"]["coordinates"] != "mixer":
            raise GainFileError(f"{path}: rotor_states.coordinates: expected 'mixer'")
    as_array(doc["Q"], (design_size(doc),), path, "Q")
    as_array(doc["R"], (N_MOTORS,), path, "R")
    as_number(doc["gamma"], path, "gamma")
    as_number(doc["margin"], path, "margin")
    measured, measured_idx = _observer(doc, path)
    _section(doc, "solver", path)
    worst = float(_section(doc, "check", path)["worst_real_part"])
    vertices, K, Ko, P, K_rotor = _vertices(doc, path, variables, len(measured))
    K_b, point, K_rotor_b = _baseline(doc, path)
    loop = _loop(doc, path)
    return GainSet(path=str(path), mode=mode, variables=variables, vertices=vertices,
                   K=_frozen_stack(K), Ko=_frozen_stack(Ko), P_obs=_frozen_stack(P),
                   measured=measured, measured_idx=measured_idx, nominal_mass_kg=nominal,
                   input_scale_pwm=scale, config_hash=config_hash_, worst_real_part=worst,
                   K_baseline=K_b, baseline_point=point, loop=loop,
                   K_rotor=_frozen_stack(K_rotor) if K_rotor else None,
                   K_rotor_baseline=K_rotor_b)


def _loop(doc: dict, path) -> dict | None:
    """The optional section "loop": its numbers finite, its rows objects."""
    if "loop" not in doc:
        return None
    table = check_keys(doc["loop"], LOOP_KEYS, path, "loop")
    for key in LOOP_KEYS[:-1]:
        as_number(table[key], path, f"loop.{key}")
    rows = table["gains"]
    if not isinstance(rows, list) or not all(isinstance(r, dict) for r in rows):
        raise GainFileError(f"{path}: loop.gains: expected a list of objects")
    return table


def load_gains(path) -> GainSet:
    """Load and validate a gain file; raises GainFileError (one line) on any problem."""
    return parse_document(read_gain_document(path), path)


def shipped_gain_files() -> list[Path]:
    """The *.json gain files in the installed `gains` package folder (without importing it)."""
    folder = Path(__file__).resolve().parents[2] / "gains"
    return sorted(folder.glob("*.json"))

"""Polytope vertices and bounding-box scheduling weights, equations (8), (9), (51), (54).

Inputs: the scheduling variables of a gain file (see `config.SchedVar`), the per-motor
effectiveness in [0, 1] (voltage-derived times fault estimate) and the total mass in kg.
Output: the weights mu (2**n, non-negative, summing to one) over the vertices, in the
vertex order of `vertex_table`: variable 0 is the most significant bit, bit 0 = lo.

Each variable j contributes a coordinate t_j in [0, 1] (0 at its lo vertex, 1 at hi):
- eff:     t = (e - lo) / (hi - lo), e the mean effectiveness of its motors;
- voltage: the same in effectiveness, with lo and hi mapped through the battery map
           (the map is affine, so this equals the fraction in volts);
- mass:    t = (1/lo - 1/m) / (1/lo - 1/hi). B depends on 1/m, so weights taken on 1/m
           make the interpolated B exactly the B of the scheduled point (a departure
           from interpolating on m, which is only approximate).
mu_v = prod_j (t_j if bit_j(v) else 1 - t_j). At a vertex the weights are one-hot, so
the interpolated gain equals that vertex's gain (PAPER-NOTES defect 5).
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from .config import BatteryMap, N_MOTORS, SchedVar


@dataclass(frozen=True)
class Vertex:
    bits: tuple[int, ...]       # 0 = lo, 1 = hi, per variable
    values: tuple[float, ...]   # the variable's own unit (1, V or kg)
    mass_kg: float
    eff: np.ndarray             # (4,) per-motor effectiveness at this vertex


def var_eff_range(var: SchedVar, battery: BatteryMap) -> tuple[float, float]:
    """Effectiveness at a variable's lo and hi ends (eff and voltage kinds)."""
    if var.kind == "eff":
        return var.lo, var.hi
    if var.kind == "voltage":
        return battery.eff(var.lo), battery.eff(var.hi)
    raise ValueError(f"variable {var.name} is a {var.kind} variable, not an effectiveness")


def check_variables(variables: tuple[SchedVar, ...]) -> None:
    """Effectiveness variables may not share a motor; at most one mass variable."""
    seen: set[int] = set()
    for v in variables:
        if v.kind == "mass":
            continue
        overlap = seen & set(v.motors)
        if overlap:
            raise ValueError(f"motor {min(overlap)} is covered by two effectiveness variables")
        seen |= set(v.motors)
    if sum(v.kind == "mass" for v in variables) > 1:
        raise ValueError("at most one mass variable")


def vertex_table(variables: tuple[SchedVar, ...], battery: BatteryMap,
                 nominal_mass_kg: float) -> list[Vertex]:
    """All 2**n vertices; mass is `nominal_mass_kg` when no variable schedules it."""
    check_variables(variables)
    out = []
    for bits in itertools.product((0, 1), repeat=len(variables)):
        mass = nominal_mass_kg
        eff = np.ones(N_MOTORS)
        values = []
        for b, v in zip(bits, variables):
            values.append(v.hi if b else v.lo)
            if v.kind == "mass":
                mass = v.hi if b else v.lo
            else:
                e = var_eff_range(v, battery)[b]
                for m in v.motors:
                    eff[m - 1] = e
        out.append(Vertex(bits=bits, values=tuple(values), mass_kg=mass, eff=eff))
    return out


def coordinates(variables: tuple[SchedVar, ...], battery: BatteryMap, eff: np.ndarray,
                mass_kg: float) -> tuple[np.ndarray, bool]:
    """Coordinates t (n,) clamped to [0, 1], and whether any had to be clamped."""
    t = np.empty(len(variables))
    for j, v in enumerate(variables):
        if v.kind == "mass":
            t[j] = (1.0 / v.lo - 1.0 / mass_kg) / (1.0 / v.lo - 1.0 / v.hi)
        else:
            lo, hi = var_eff_range(v, battery)
            e = float(np.mean([eff[m - 1] for m in v.motors]))
            t[j] = (e - lo) / (hi - lo)
    outside = bool(np.any(t < -1e-12) or np.any(t > 1.0 + 1e-12))
    return np.clip(t, 0.0, 1.0), outside


def weights_from_coordinates(t: np.ndarray) -> np.ndarray:
    """Multilinear bounding-box weights (2**n,) for coordinates t in [0, 1]^n."""
    mu = [1.0]
    for tj in t:
        # Most significant variable first: each weight splits into (1 - t, t), which
        # keeps the order of vertex_table.
        tj = float(tj)
        mu = [w * f for w in mu for f in (1.0 - tj, tj)]
    return np.array(mu)


def interpolate(mu: np.ndarray, stack: np.ndarray) -> np.ndarray:
    """sum_i mu_i M_i for a stack of vertex matrices (n_vertices, ...)."""
    return (mu @ stack.reshape(stack.shape[0], -1)).reshape(stack.shape[1:])

"""The vehicle that flies, drawn apart from the model the controller knows. Pure.

The controller keeps the nominal airframe (companion.core.config) and its two-point
voltage map. The plant of a run is the nominal airframe with each parameter scaled by
a factor drawn uniformly in [1 - tol, 1 + tol] from the run's seed:

    mass_tol      the airframe's mass (the payload is the scenario's)
    inertia_tol   Ix, Iy, Iz, each drawn on its own
    km_tol        each motor's thrust coefficient, on its own (4 draws)
    lag_tol       the motor bandwidth omega_m
    arm_tol       the arm length
    drag_tol      K1..K6, each on its own

plus the pack of sitl.sim.battery_pack (battery = "physics") or the controller's own
two-point map (battery = "map"), and a delay from sample to actuation (delay_ms,
any number of control periods). The draws come from a generator of their own, seeded
by (seed, MISMATCH_STREAM), so the measurement noise of a seed is the same with and
without mismatch and every controller flies the same vehicle for the same seed.

`nominal` (the scenario key [plant] nominal = true, or `--nominal-plant`) flies the
controller's own model: no draw; its other keys default to NOMINAL_PLANT's (the map
battery, no delay, as the paper's figures) and, when given, are honoured (a nominal
plant with a delay of 20 ms is `--nominal-plant --plant-delay-ms 20`).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np

from companion.core.config import Airframe, ConfigError, N_MOTORS, load_table, spec

from .battery_pack import DEFAULT_PACK, PackConfig

MISMATCH_STREAM = 13  # second word of the seed of the mismatch generator


@dataclass(frozen=True)
class PlantConfig:
    """The optional [plant] table of a scenario (defaults in DEFAULT_PLANT)."""
    nominal: bool = spec("-", doc="fly the controller's own model (the paper's setting)")
    mass_tol: float = spec("1", 0.0, 0.5)
    inertia_tol: float = spec("1", 0.0, 0.5)
    km_tol: float = spec("1", 0.0, 0.5)
    lag_tol: float = spec("1", 0.0, 0.9)
    arm_tol: float = spec("1", 0.0, 0.5)
    drag_tol: float = spec("1", 0.0, 0.9)
    battery: str = spec("-", choices=("physics", "map"))
    delay_ms: float = spec("ms", 0.0, 1000.0, doc="from the sample to the command's effect")
    pack: PackConfig = DEFAULT_PACK


DEFAULT_PLANT = PlantConfig(nominal=False, mass_tol=0.05, inertia_tol=0.10, km_tol=0.05,
                            lag_tol=0.20, arm_tol=0.03, drag_tol=0.30, battery="physics",
                            delay_ms=5.0)
NOMINAL_PLANT = replace(DEFAULT_PLANT, nominal=True, battery="map", delay_ms=0.0)


def load_plant(table, where: str) -> PlantConfig:
    """[plant] (with an optional [plant.battery_pack]) over the defaults (NOMINAL_PLANT's
    when the table says nominal = true, else DEFAULT_PLANT's); None: DEFAULT_PLANT."""
    if table is None:
        return DEFAULT_PLANT
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: expected a table, got {type(table).__name__}")
    table = dict(table)
    pack_table = table.pop("battery_pack", None)
    base = NOMINAL_PLANT if table.get("nominal") is True else DEFAULT_PLANT
    top = {k: v for k, v in asdict(base).items() if k != "pack"}
    cfg = load_table(PlantConfig, {**top, **table}, where)
    if pack_table is not None:
        if not isinstance(pack_table, dict):
            raise ConfigError(f"{where}.battery_pack: expected a table")
        pack = load_table(PackConfig, {**asdict(DEFAULT_PACK), **pack_table},
                          f"{where}.battery_pack")
        cfg = replace(cfg, pack=pack)
    return cfg


@dataclass(frozen=True)
class TruePlant:
    """The vehicle of one run: its airframe, per-motor thrust factors on km_n, the
    airframe mass added to the scenario's (kg, can be negative) and the delay."""
    airframe: Airframe
    km_scale: tuple[float, ...]
    mass_offset_kg: float
    delay_s: float
    physics_battery: bool
    pack: PackConfig


def draw(af: Airframe, cfg: PlantConfig, seed: int) -> TruePlant:
    """The vehicle flown with `seed`: the nominal airframe if cfg.nominal, else each
    factor drawn uniformly within its tolerance (the same for every controller); the
    battery and the delay are cfg's either way."""
    if cfg.nominal:
        return TruePlant(af, (1.0,) * N_MOTORS, 0.0, cfg.delay_ms * 1e-3,
                         cfg.battery == "physics", cfg.pack)
    rng = np.random.default_rng([int(seed), MISMATCH_STREAM])

    def f(tol, n=None):
        return 1.0 + tol * rng.uniform(-1.0, 1.0, size=n)

    mass, inertia, km = f(cfg.mass_tol), f(cfg.inertia_tol, 3), f(cfg.km_tol, N_MOTORS)
    lag, arm, drag = f(cfg.lag_tol), f(cfg.arm_tol), f(cfg.drag_tol, 6)
    true_af = replace(
        af, omega_m_rad_s=af.omega_m_rad_s * float(lag), arm_m=af.arm_m * float(arm),
        ix_kg_m2=af.ix_kg_m2 * float(inertia[0]), iy_kg_m2=af.iy_kg_m2 * float(inertia[1]),
        iz_kg_m2=af.iz_kg_m2 * float(inertia[2]),
        drag_lin_n_s_m=tuple(float(k * d) for k, d in zip(af.drag_lin_n_s_m, drag[:3])),
        drag_rot_n_m_s_rad=tuple(float(k * d) for k, d in zip(af.drag_rot_n_m_s_rad, drag[3:])))
    return TruePlant(true_af, tuple(float(k) for k in km), af.mass_kg * (float(mass) - 1.0),
                     cfg.delay_ms * 1e-3, cfg.battery == "physics", cfg.pack)

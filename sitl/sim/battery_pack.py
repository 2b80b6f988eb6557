"""A battery with physics of its own, for the plant that is not the controller's model. Pure.

The controller keeps its two-point voltage map (companion.core.voltage); the vehicle's
pack follows this model instead:

    open-circuit voltage   V_oc = cells * OCV_CELL(soc)        (a LiPo cell's rest curve)
    state of charge        soc = soc_scripted(t) - q_used / capacity
                           soc_scripted is the scenario's [battery] profile read as the
                           rest voltage (so old scenario files keep their drain), q_used
                           the charge the motors have drawn since t = 0
    electrical power       P = sum_i T_i^1.5 / (FM * eta * sqrt(2 rho A))  (momentum
                           theory: ideal induced power over the figure of merit FM and
                           the motor and ESC efficiency eta; A the rotor disc area)
    loaded voltage         V = V_oc - I R,  I = P / V  =>  V = (V_oc + sqrt(V_oc^2 - 4 P R)) / 2
                           (the pack sags under load and recovers when it is eased)
    thrust at a command    T_cmd(V) = T_cmd(v_ref) * (V / v_ref)^2: an ESC's duty cycle
                           sets the motor voltage, rotor speed follows it and thrust goes
                           with speed squared; v_ref is the voltage the airframe's Km holds at.

With 11.7 V loaded the thrust is (11.7 / 12.5)^2 = 0.876 of full, where the controller's
map says 0.80: the controllers' battery assumptions are now tested, not echoed.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.core.config import spec

# Rest voltage of one LiPo cell against state of charge 0, 0.05, ..., 1 (a typical
# published discharge curve at low rate).
OCV_CELL_V = (3.27, 3.61, 3.69, 3.71, 3.73, 3.75, 3.77, 3.79, 3.80, 3.82, 3.84, 3.85,
              3.87, 3.91, 3.95, 3.98, 4.02, 4.08, 4.11, 4.15, 4.20)
_SOC = np.linspace(0.0, 1.0, len(OCV_CELL_V))


@dataclass(frozen=True)
class PackConfig:
    """The [plant.battery_pack] table of a scenario (defaults in DEFAULT_PACK)."""
    cells: int = spec("-", 1, 14, doc="cells in series")
    capacity_mah: float = spec("mAh", 10.0, 1e6)
    r_int_ohm: float = spec("ohm", 0.0, 10.0, doc="internal resistance of the pack")
    v_ref_v: float = spec("V", 1.0, 100.0, doc="loaded voltage at which Km holds")
    rotor_diameter_m: float = spec("m", 0.01, 5.0)
    figure_of_merit: float = spec("1", 0.05, 1.0, doc="rotor figure of merit")
    drive_efficiency: float = spec("1", 0.05, 1.0, doc="motor and ESC efficiency")
    air_density_kg_m3: float = spec("kg/m^3", 0.1, 2.0)


DEFAULT_PACK = PackConfig(cells=3, capacity_mah=5000.0, r_int_ohm=0.025, v_ref_v=12.5,
                          rotor_diameter_m=0.254, figure_of_merit=0.6,
                          drive_efficiency=0.75, air_density_kg_m3=1.225)


def open_circuit_v(cfg: PackConfig, soc: float) -> float:
    """Pack rest voltage at state of charge soc (clamped to [0, 1])."""
    return cfg.cells * float(np.interp(min(max(soc, 0.0), 1.0), _SOC, OCV_CELL_V))


def soc_at_rest_v(cfg: PackConfig, voltage_v: float) -> float:
    """State of charge whose rest voltage is voltage_v (clamped to the curve's ends)."""
    return float(np.interp(voltage_v / cfg.cells, OCV_CELL_V, _SOC))


def power_w(cfg: PackConfig, thrusts_n) -> float:
    """Electrical power the rotors draw at thrusts_n (N each; negative counts as 0)."""
    area = math.pi * (0.5 * cfg.rotor_diameter_m) ** 2
    k = cfg.figure_of_merit * cfg.drive_efficiency * math.sqrt(2.0 * cfg.air_density_kg_m3 * area)
    return sum(max(float(t), 0.0) ** 1.5 for t in thrusts_n) / k


def loaded_v(cfg: PackConfig, v_oc: float, p_w: float) -> float:
    """Terminal voltage that delivers p_w through r_int: the upper root of
    V^2 - V_oc V + P R = 0; beyond the pack's maximum power (V_oc^2 / 4R) it holds V_oc / 2."""
    disc = v_oc * v_oc - 4.0 * p_w * cfg.r_int_ohm
    return 0.5 * (v_oc + math.sqrt(max(disc, 0.0)))


@dataclass(frozen=True)
class PackReading:
    voltage_v: float        # loaded terminal voltage, V
    current_a: float        # A drawn
    q_used_ah: float        # charge drawn since t = 0, after this period
    thrust_scale: float     # (V / v_ref)^2, the factor on every rotor's commanded thrust


def pack_step(cfg: PackConfig, q_used_ah: float, rest_v_scripted: float, thrusts_n,
              dt_s: float) -> PackReading:
    """The pack over one period of dt_s with the rotors at thrusts_n: its loaded
    voltage, current and the charge drawn, from the scenario's scripted rest voltage."""
    soc = soc_at_rest_v(cfg, rest_v_scripted) - q_used_ah / (cfg.capacity_mah * 1e-3)
    v_oc = open_circuit_v(cfg, soc)
    p = power_w(cfg, thrusts_n)
    v = loaded_v(cfg, v_oc, p)
    i = p / v if v > 0.0 else 0.0
    return PackReading(voltage_v=v, current_a=i, q_used_ah=q_used_ah + i * dt_s / 3600.0,
                       thrust_scale=(v / cfg.v_ref_v) ** 2)

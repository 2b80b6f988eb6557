"""Battery voltage to control effectiveness, and ArduPilot-style voltage compensation.

Input: pack voltage readings in V (NaN when a sample carries none). Output: the low-pass
filtered voltage, the effectiveness from the two-point map (12.5 V -> 1.0,
11.7 V -> 0.8 by default; PAPER-NOTES defect 11), clamped to [eff_lo, eff_hi] and flagged
while the map falls outside that range. All pure functions of their inputs.
"""
from __future__ import annotations

import math

from .config import BatteryMap, VoltageCompTuning, VoltageTuning


def valid(t: VoltageTuning, voltage_v: float) -> bool:
    """A reading that can be a pack voltage at all (0 V or 60 V readings are not)."""
    return math.isfinite(voltage_v) and t.valid_min_v <= voltage_v <= t.valid_max_v


def lowpass(prev_v: float, voltage_v: float, tau_s: float, dt_s: float) -> float:
    """First-order low-pass; the first valid reading initialises the filter."""
    if not math.isfinite(prev_v):
        return voltage_v
    if tau_s <= 0.0:
        return voltage_v
    a = 1.0 - math.exp(-dt_s / tau_s)
    return prev_v + a * (voltage_v - prev_v)


def effectiveness(battery: BatteryMap, voltage_v: float, eff_lo: float,
                  eff_hi: float) -> tuple[float, bool]:
    """(effectiveness clamped to [eff_lo, eff_hi], outside-range flag)."""
    e = battery.eff(voltage_v)
    return min(max(e, eff_lo), eff_hi), not (eff_lo <= e <= eff_hi)


def lift_max(t: VoltageCompTuning, filtered_ratio: float) -> float:
    """ArduPilot's lift_max = v (1 - expo) + expo v^2 for the filtered ratio v."""
    return filtered_ratio * (1.0 - t.expo) + t.expo * filtered_ratio ** 2


def comp_ratio(t: VoltageCompTuning, voltage_v: float) -> float:
    """v = clamp(V, Vmin, Vmax) / Vmax (before ArduPilot's 0.5 Hz filter)."""
    return min(max(voltage_v, t.v_min_v), t.v_max_v) / t.v_max_v

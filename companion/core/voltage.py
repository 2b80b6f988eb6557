"""Battery voltage to control effectiveness, and ArduPilot's voltage compensation.

Input: pack voltage readings in V (NaN when a sample carries none). Output: the low-pass
filtered voltage, the effectiveness from the two-point map (12.5 V -> 1.0,
11.7 V -> 0.8 by default; PAPER-NOTES defect 11), clamped to [eff_lo, eff_hi] and flagged
while the map falls outside that range. All pure functions of their inputs.

ArduPilot's compensation chain (AP_MotorsMulticopter::update_lift_max_from_batt_voltage,
AP_Motors_Thrust_Linearization get_compensation_gain / apply_thrust_curve_and_volt_scaling
/ thrust_to_actuator), with v the voltage ratio and e = MOT_THST_EXPO:
    v        = LPF_0.5Hz( clamp(V, MOT_BAT_VOLT_MIN, MOT_BAT_VOLT_MAX) / MOT_BAT_VOLT_MAX )
    lift_max = v (1 - e) + e v^2                      (the thrust available at v, of 1)
    T_c      = T / lift_max                           (mixer: get_compensation_gain)
    throttle = curve^-1(lift_max T_c) / v             (output: the thrust curve
               curve^-1(x) = ((e - 1) + sqrt((1 - e)^2 + 4 e x)) / (2 e), x for e = 0)
so the mixer sees thrust relative to what the pack can give, and the output stage undoes
that normalisation, linearises the motor curve and divides by the voltage ratio, as an
ESC's duty cycle scales the voltage. For a motor whose thrust is linear in its command
(curve expo 0, this project's Km u) the chain nets throttle = T / v: 1.077 at 11.7 V
with MOT_BAT_VOLT_MAX 12.6 V, where 1/lift_max alone is 1.129. ArduPilot filters the
resting-voltage estimate (sag removed with its current and resistance estimates); this
companion has no current reading and filters the measured voltage.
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


def compensation_gain(lift: float) -> float:
    """ArduPilot's get_compensation_gain: 1 / lift_max (1 when lift_max is not positive)."""
    return 1.0 / lift if lift > 0.0 else 1.0


def thrust_curve_and_volt_scaling(expo: float, lift: float, ratio: float,
                                  thrust: float) -> float:
    """ArduPilot's apply_thrust_curve_and_volt_scaling: the throttle in [0, 1] for the
    compensated thrust `thrust`, curve^-1(lift_max thrust) / v (unconstrained for e = 0,
    as ArduPilot's linear branch)."""
    battery_scale = 1.0 / ratio if ratio > 0.0 else 1.0
    e = min(max(expo, -1.0), 1.0)
    if e == 0.0:
        return lift * thrust * battery_scale
    throttle = ((e - 1.0) + math.sqrt(max((1.0 - e) ** 2 + 4.0 * e * lift * thrust, 0.0))) \
        / (2.0 * e)
    return min(max(throttle * battery_scale, 0.0), 1.0)


# The curve expo of this project's actuator: the command is thrust-linear (Km u), so
# ArduPilot's curve inversion has nothing to undo on it and the chain nets 1 / v.
LINEAR_ACTUATOR_EXPO = 0.0


def command_scale(t: VoltageCompTuning, filtered_ratio: float) -> float:
    """The factor the whole chain applies to a thrust-linear command at the filtered
    ratio v: compensation_gain(lift_max) then the output stage's lift_max / v (= 1 / v)."""
    lift = lift_max(t, filtered_ratio)
    return thrust_curve_and_volt_scaling(LINEAR_ACTUATOR_EXPO, lift, filtered_ratio,
                                         compensation_gain(lift))


def comp_ratio(t: VoltageCompTuning, voltage_v: float) -> float:
    """v = clamp(V, Vmin, Vmax) / Vmax (before ArduPilot's 0.5 Hz filter)."""
    return min(max(voltage_v, t.v_min_v), t.v_max_v) / t.v_max_v

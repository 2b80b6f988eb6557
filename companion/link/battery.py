"""Battery voltage on the MAVLink wire: BATTERY_STATUS.voltages and SYS_STATUS.voltage_battery,
encoded and decoded in one place (the vehicle, the tlog export and the log readers encode,
the telemetry assembler and the log readers decode).

Units: voltages in V in the functions' arguments and results, mV on the wire (uint16).
MAVLink rules: UINT16_MAX means "not sent" (no reading, or an unused cell); the cells are
unknown here, so voltages[0] carries the whole pack, and above MV_MAX (65.534 V)
voltages[0] = MV_MAX with the excess in voltages[1].
"""
from __future__ import annotations

import math

UINT16_MAX = 65535          # "not sent" in the uint16 voltage fields
MV_MAX = 65534              # largest voltage a uint16 mV field carries
N_CELLS = 10                # BATTERY_STATUS.voltages entries
WIRE_MAX_V = 2 * MV_MAX / 1000.0   # largest pack voltage voltages[0..1] can carry


def battery_voltages_mv(voltage_v: float) -> list:
    """BATTERY_STATUS.voltages for a pack voltage in V: [mV, UINT16_MAX x 9], above MV_MAX
    [MV_MAX, excess, UINT16_MAX x 8]. A NaN or infinite voltage is passed on as it is (a
    float in voltages[0]: what a log reader hands the assembler for a sample without a
    reading, never a frame on the wire); a finite one is not clamped (callers that send
    clamp to [0, WIRE_MAX_V] first, see `wire_battery`)."""
    cells: list = [UINT16_MAX] * N_CELLS
    if not math.isfinite(voltage_v):
        cells[0] = float(voltage_v)
        return cells
    mv = int(round(voltage_v * 1000.0))
    if mv > MV_MAX:
        cells[0], cells[1] = MV_MAX, mv - MV_MAX
    else:
        cells[0] = mv
    return cells


def wire_battery(voltage_v: float) -> tuple[int, tuple]:
    """(SYS_STATUS voltage_battery mV, BATTERY_STATUS voltages) of a pack voltage in V, as
    a vehicle sends them: the voltage clamped to [0, WIRE_MAX_V] so every field fits its
    uint16, voltage_battery at most MV_MAX."""
    v = min(max(float(voltage_v), 0.0), WIRE_MAX_V)
    cells = battery_voltages_mv(v)
    return min(int(round(v * 1000.0)), MV_MAX), tuple(cells)


def pack_voltage_v(voltages) -> float | None:
    """The pack voltage in V from BATTERY_STATUS.voltages, None when voltages[0] is
    UINT16_MAX (not sent); voltages[1] is added when voltages[0] is saturated and it is
    sent."""
    mv = voltages[0]
    if mv == UINT16_MAX:
        return None
    extra = voltages[1] if mv >= MV_MAX and voltages[1] != UINT16_MAX else 0
    return (mv + extra) / 1000.0


def sys_status_voltage_v(voltage_battery) -> float | None:
    """The pack voltage in V from SYS_STATUS.voltage_battery, None when not sent."""
    return None if voltage_battery == UINT16_MAX else voltage_battery / 1000.0

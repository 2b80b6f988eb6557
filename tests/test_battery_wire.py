"""The battery fields of the wire (companion.link.battery): encode then decode returns the
voltage to the mV for every voltage a uint16 pair carries, the saturation rule of
BATTERY_STATUS, and "not sent"."""
from __future__ import annotations

import math

import numpy as np

from companion.link.battery import (MV_MAX, UINT16_MAX, WIRE_MAX_V, battery_voltages_mv,
                                    pack_voltage_v, sys_status_voltage_v, wire_battery)


def test_round_trip_to_the_millivolt_over_the_whole_wire_range():
    rng = np.random.default_rng(7)
    volts = np.concatenate([rng.uniform(0.0, WIRE_MAX_V, 2000),
                            [0.0, 12.5, MV_MAX / 1000.0, (MV_MAX + 1) / 1000.0, WIRE_MAX_V]])
    for v in volts:
        sys_mv, cells = wire_battery(v)
        assert all(isinstance(c, int) and 0 <= c <= UINT16_MAX for c in cells)
        assert len(cells) == 10 and all(c == UINT16_MAX for c in cells[2:])
        assert abs(pack_voltage_v(cells) - v) <= 0.0005 + 1e-12
        assert sys_mv <= MV_MAX
        assert abs(sys_status_voltage_v(sys_mv) - min(v, MV_MAX / 1000.0)) <= 0.0005 + 1e-12


def test_saturated_first_cell_carries_the_excess_in_the_second():
    cells = battery_voltages_mv(70.0)
    assert cells[:2] == [MV_MAX, 70000 - MV_MAX]
    assert pack_voltage_v(cells) == 70.0
    # voltages[0] saturated but voltages[1] not sent: the pack is MV_MAX
    assert pack_voltage_v([MV_MAX, UINT16_MAX] + [UINT16_MAX] * 8) == MV_MAX / 1000.0


def test_wire_values_are_clamped_to_what_uint16_fields_carry():
    assert wire_battery(-3.0) == (0, (0,) + (UINT16_MAX,) * 9)
    sys_mv, cells = wire_battery(1000.0)
    assert sys_mv == MV_MAX and cells[:2] == (MV_MAX, MV_MAX)


def test_not_sent_and_non_finite():
    assert pack_voltage_v([UINT16_MAX] * 10) is None
    assert sys_status_voltage_v(UINT16_MAX) is None
    cells = battery_voltages_mv(math.nan)
    assert math.isnan(cells[0]) and cells[1:] == [UINT16_MAX] * 9
    assert math.isnan(pack_voltage_v(cells))

"""The estimate-only steps of a replay since its last whole-step state, kept to be
re-run with `control.control_step` when a step's input turns out unknown (see
`replay._Run`).

Each step is (Measurement, dt_s, inputs (4, PWM)), kept packed as 20 float64 (t_s,
x (12), voltage_v, payload_kg, dt_s, the inputs) rather than as objects: about a fifth
of their memory, and they are every step of a log whose input is known throughout (a
100 Hz log of an hour is 360,000 of them). The steps come back as they went in, bit
for bit.
"""
from __future__ import annotations

from array import array
from typing import Iterator

import numpy as np

from companion.core.control import Measurement


class Pending:
    _N = 20

    def __init__(self):
        self.data = array("d")

    def add(self, meas: Measurement, dt: float, inputs) -> None:
        self.data.extend((meas.t_s, *meas.x.tolist(), meas.voltage_v, meas.payload_kg, dt,
                          *inputs))

    def __len__(self) -> int:
        return len(self.data) // self._N

    def __iter__(self) -> Iterator[tuple[Measurement, float, list[float]]]:
        d, n = self.data, self._N
        for i in range(0, len(d), n):
            row = d[i:i + n]
            yield (Measurement(t_s=row[0], x=np.array(row[1:13], dtype=float),
                               voltage_v=row[13], payload_kg=row[14]), row[15],
                   row[16:20].tolist())

    def clear(self) -> None:
        self.data = array("d")

"""The sensing step: what the vehicle's sensors report of the plant at a control instant. Pure.

State: none (the noise comes from the caller's seeded numpy.random.Generator).
Inputs: the plant state s (16,) of `sitl.sim.plant` (paper frame, SI units), the true
    pack voltage (V), the Generator, the noise standard deviations (12,) in the state
    units and the indices of the measured states (`Scenario.noise`).
Output: `Sensed(x_paper_noisy (12,), voltage_v)`: the 12 states plus Gaussian noise, NaN
    where not measured (`plant.measure`), and the pack voltage plus N(0, VOLTAGE_NOISE_STD_V^2).

The in-process runner (sitl.sim.runner) and the MAVLink vehicle (sitl.vehicle) both
measure through `sense`, so one seed gives the same noise on both paths: per call, 12
standard normals for the states (drawn for all 12, measured or not) and then one for
the voltage, in that order.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from . import plant

VOLTAGE_NOISE_STD_V = 0.02      # V, noise of the pack voltage reading (ADC and sag)


class Sensed(NamedTuple):
    """One control instant's sensor readings."""
    x_paper_noisy: np.ndarray   # (12,) paper frame, state units, NaN where not measured
    voltage_v: float            # V, pack voltage reading


def sense(s, voltage_v: float, rng: np.random.Generator, noise_std,
          measured_idx) -> Sensed:
    """Readings of plant state s and true pack voltage voltage_v (V); draws 12 + 1
    standard normals from rng, states first."""
    x = plant.measure(s, rng, noise_std, measured_idx)
    return Sensed(x, voltage_v + VOLTAGE_NOISE_STD_V * rng.standard_normal())

"""Delay from sample to actuation: commands take effect delay_s after the sample they
answer, any number of control periods later. Pure.

`Actuator` holds the command in effect and the ones still in flight; `segments` splits
a plant interval [t0, t1) at the instants commands take effect, so the plant integrates
each piece under the command that really acts on it. With delay_s = 0 every command
acts from its own sample on and an interval is one segment, as without the queue.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

_EPS_S = 1e-9


@dataclass
class Actuator:
    """u_now: the command acting now; pending: (t_effect_s, command) in time order."""
    u_now: np.ndarray
    delay_s: float = 0.0
    pending: list = field(default_factory=list)

    def push(self, t_sample_s: float, u) -> None:
        """The command answering the sample of t_sample_s, acting from t + delay_s on."""
        self.pending.append((t_sample_s + self.delay_s, np.asarray(u, dtype=float)))

    def segments(self, t0_s: float, t1_s: float) -> list[tuple[float, np.ndarray]]:
        """[(duration_s, command)] covering [t0, t1), applying every command due in it."""
        out, t = [], t0_s
        while self.pending and self.pending[0][0] < t1_s - _EPS_S:
            t_eff, u = self.pending.pop(0)
            if t_eff > t + _EPS_S:
                out.append((t_eff - t, self.u_now))
                t = t_eff
            self.u_now = u
        out.append((t1_s - t, self.u_now))
        return out

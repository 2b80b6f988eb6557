"""The samples of a log: the records of `companion.logs.source` through the live
companion's `TelemetryAssembler`, each sample with the command that drove the motors
over the period it ends (`core.reinit.Applied`).

Input: the record stream (log time order) and the airframe's pwm_max (PWM per unit of
normalised control). Output, per sample: (t_log_s, Measurement, Applied, restarted,
reinit); `restarted`: the autopilot restarted since the previous sample (time line
dropped); `reinit`: the live companion re-initialised its state at this sample (its
/events "reinit", logged just before the sample's messages). The applied command is
the vehicle's report matched to the sample (as live), else the log's last command or
motor outputs (MOTORS records are the vehicle's own report: a SITL log's /applied, an
autopilot's logged motor outputs; COMMAND records are what the companion sent).

Counts go into a `Tally`: restarts, applied reports matched, assembler rejections and
time-line resets.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Iterator

from companion.core.reinit import Applied, reported
from companion.link.telemetry import TelemetryAssembler


@dataclass
class Tally:
    restarts: int = 0
    reports_matched: int = 0
    rejected: dict = field(default_factory=dict)
    timeline_resets: int = 0

    def take(self, asm: TelemetryAssembler) -> None:
        """Add an assembler's counts (at a restart, which starts a new one, and at the end)."""
        for why, n in asm.rejected.items():
            self.rejected[why] = self.rejected.get(why, 0) + n
        self.timeline_resets += asm.timeline_resets


def samples(records, pwm_max: float, tally: Tally) -> Iterator[tuple]:
    """(t_log_s, meas, applied, restarted, reinit) per sample (see the module doc)."""
    asm = TelemetryAssembler()
    on_message = asm.on_message
    applied = Applied([math.nan] * 4, False)   # the log's last command or motor outputs
    restarted = False
    reinit_at = None            # the sample at which the live companion re-initialised
    for t_s, _, kind, data in records:
        if kind == "MOTORS":
            applied = Applied([float(v) * pwm_max for v in data.norm], True)
            continue
        if kind == "COMMAND":
            applied = Applied([float(v) for v in data.u_pwm], False)
            continue
        if kind == "REINIT":
            reinit_at = data.t_s
            continue
        if kind == "RESTART":
            tally.restarts += 1
            tally.take(asm)                 # kept over the new assembler
            asm = TelemetryAssembler()
            on_message = asm.on_message
            restarted = True
            continue
        meas = on_message(kind, data)
        if meas is None:
            continue
        # The vehicle's report of the command it applied over the period ending at this
        # sample (ACTUATOR_CONTROL_TARGET, matched by the assembler, as live), else the
        # log's: the autopilot's outputs (foreign logs) or the companion's command.
        report = asm.applied_norm
        reinit = reinit_at is not None and meas.t_s == reinit_at
        if report is not None:
            tally.reports_matched += 1
            yield float(t_s), meas, reported(report, pwm_max), restarted, reinit
        else:
            yield float(t_s), meas, applied, restarted, reinit
        restarted = False
        reinit_at = None
    tally.take(asm)

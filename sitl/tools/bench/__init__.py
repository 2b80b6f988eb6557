"""`lpvftc bench [--quick] --json FILE`: speed of every hot path and flight quality
against every peer, measured side by side.

Every speed figure is also reported as a ratio to a reference timed in the same run,
alternated with it, because absolute figures differ 2-3x between machines; every time
figure is a distribution (p50 = median, p99) or the median of repeated runs.

Stages (`--only` picks some; all by default), one module each:
- control_step (step.py): the companion's step in closed loop, every call timed, lpv
  against its reference, baseline's step, seed by seed; then each part alone.
- loop_latency (loop.py): telemetry datagram in to command datagram out over loopback
  UDP against a real `lpvftc companion`, at 100 Hz and up in rate; reference: a bare
  UDP echo process (echo.py) answering the same datagrams.
- sim_rtf, lockstep_rtf (sim.py): sim seconds per wall second in process and over UDP
  in lockstep; reference: the bare plant (sitl.sim.plant's RK4 on its own).
- synth (synth.py): wall time of the gain synthesis (not --quick).
- replay (replay.py): samples/s of `lpvftc replay` on a 100 Hz MCAP and a 100 Hz tlog
  (target >= 10,000); reference: pymavlink's / mcap's own parse of the same log.
- quality (quality.py, cases.py, tables.py, quality_report.py): the paper's scenarios on
  the mismatched and the nominal plant and the fault library, over seeds, every
  controller: survival first, statistics over survivors, per-event figures, lpv/peer
  ratios paired by seed where both survived, the oracle check, survival against delay.
Then the targets are checked (report.py: pass or miss, and by how much).

Output: markdown tables on stdout, progress on stderr, every figure and the machine in
the JSON file (report.py). Bad options are one-line ConfigErrors before anything runs.
"""
from __future__ import annotations

from companion.core.config import ConfigError  # noqa: F401

from .cli import main  # noqa: F401
from .common import (QUALITY_CONTROLLERS, STAGES, paired_ratios, percentiles,  # noqa: F401
                     spread)
from .loop import RATE_START_HZ  # noqa: F401
from .quality import PEERS  # noqa: F401
from .tables import RATIO_METRICS, SCALAR_METRICS  # noqa: F401
from .report import TARGETS, _dig, check_target, evaluate_targets, write_json  # noqa: F401
from .step import PARTS  # noqa: F401

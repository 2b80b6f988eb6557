"""Samples a replay lost, and where: holes in the sample time line, a log's end past
its last sample, and the stretches the log reader reports as damaged.

Input: per sample its log time and vehicle time, s (`SampleLine.add`); at the end the
log's own last message time where the log tells it without being read (an MCAP's
summary statistics), and the stretches the reader could not read (`SourceStats.damage`:
Damage(t_start_s, t_end_s, what, lost), log time, t_end_s +inf when nothing could be
read after it; `lost` the messages known lost by type or topic, where the file tells).
Output (`SampleLine.lost`): the number of samples lost and the spans
[t_start_s, t_end_s, n] in log time: the last sample before the loss and the first
after it (the log's end for a loss at the end).

Rule: the nominal interval is the median of the positive intervals between samples, in
each clock. A hole is an interval of over LOST_FACTOR nominal intervals in both clocks
(a jump of the vehicle's clock alone is the autopilot's time line, refused or followed
by the assembler; a pause of the log clock alone is the link's jitter); it lost
round(interval / nominal) - 1 samples, the smaller count of the two clocks. Time going
back (an autopilot restart) is no hole; a damage stretch amid the samples shows as one.
At the end: a log whose last message (by its summary, or the end of a damage stretch)
lies over LOST_FACTOR log-clock intervals past the last sample lost round(gap / nominal)
samples there; a damage stretch open to the end (+inf) lost the samples its `lost`
says (SAMPLE_TOPICS), where the summary does not tell more (its end then estimated
at the nominal interval).
"""
from __future__ import annotations

from array import array

import numpy as np

LOST_FACTOR = 1.5           # an interval over this many nominal ones lost samples
SPANS_SHOWN = 5             # lines of spans on stderr (all are in summary.json)
SAMPLE_TOPICS = ("ATTITUDE", "/mavlink/ATTITUDE", "/measurement", "vehicle_attitude")


class SampleLine:
    """The sample times of a replay, for `lost`."""

    def __init__(self):
        self.t_log = array("d")
        self.t_vehicle = array("d")

    def add(self, t_log_s: float, t_vehicle_s: float) -> None:
        self.t_log.append(t_log_s)
        self.t_vehicle.append(t_vehicle_s)

    def lost(self, log_end_s: float | None = None, damage=()) -> tuple[int, list[list[float]]]:
        """(samples lost, spans [t_start_s, t_end_s, n]) by the module's rule; `damage`:
        the reader's Damage stretches."""
        tl = np.frombuffer(self.t_log, dtype=float)
        tv = np.frombuffer(self.t_vehicle, dtype=float)
        if tl.size < 3:
            return 0, []
        dl, dv = np.diff(tl), np.diff(tv)
        nom_l, nom_v = _nominal(dl), _nominal(dv)
        if nom_l is None or nom_v is None:
            return 0, []
        with np.errstate(invalid="ignore"):
            hole = (dl > LOST_FACTOR * nom_l) & (dv > LOST_FACTOR * nom_v)
        spans = []
        for k in np.flatnonzero(hole).tolist():
            n = min(round(dl[k] / nom_l), round(dv[k] / nom_v)) - 1
            spans.append([float(tl[k]), float(tl[k + 1]), int(n)])
        tail = _tail(float(tl[-1]), nom_l, log_end_s, damage)
        if tail is not None:
            spans.append(tail)
        return sum(s[2] for s in spans), spans


def _tail(t_last: float, nom: float, log_end_s: float | None, damage) -> list | None:
    """The span lost after the last sample, or None."""
    ends = [] if log_end_s is None else [log_end_s]
    open_lost = 0
    for d in damage:
        if d.t_end_s == np.inf:
            if d.t_start_s >= t_last - nom:
                open_lost += sum(d.lost.get(k, 0) for k in SAMPLE_TOPICS)
        else:
            ends.append(d.t_end_s)
    end = max(ends, default=-np.inf)
    n = round((end - t_last) / nom) if end - t_last > LOST_FACTOR * nom else 0
    if open_lost > n:
        return [t_last, t_last + open_lost * nom, int(open_lost)]
    return [t_last, float(end), int(n)] if n else None


def _nominal(d: np.ndarray) -> float | None:
    pos = d[d > 0.0]
    return float(np.median(pos)) if pos.size else None


def lost_lines(n: int, spans: list[list[float]]) -> list[str]:
    """The stderr lines of a loss: one per span (the first SPANS_SHOWN), then the total."""
    lines = [f"lpvftc replay: {s[2]} samples lost between {s[0]:.2f} s and {s[1]:.2f} s "
             "(log time)" for s in spans[:SPANS_SHOWN]]
    more = len(spans) - SPANS_SHOWN
    lines.append(f"lpvftc replay: {n} samples lost in all, in {len(spans)} spans"
                 + (f" ({more} more in summary.json)" if more > 0 else ""))
    return lines

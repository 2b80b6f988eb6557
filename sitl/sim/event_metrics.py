"""Metrics per event of a run: each fault, recovery, payload change or battery drain has
its own detection delay and settling time, and false detections are counted. Pure.

Events are the changes of the truth the scenario schedules (`scenario_config.events`,
kinds fault, payload, battery). The window of an event runs to the next one (or to the
end of the run). Per event:

    detection_delay_s  fault or recovery: first time after the event at which the
                       estimate of a motor whose truth changed has left its pre-event
                       truth by more than `band` (the companion's detection band);
                       payload: first time the mass the controller uses has moved by
                       half of the true change; battery: None (nothing to detect)
    settle_s           time after the event from which every motor's estimate stays
                       within `tol` of the truth to the end of the window (None if it
                       never does: a fault that recovers is judged on each event alone)
    false_motors       motors healthy before the event and through its window whose estimate left 1 by more
                       than `band` for longer than `dwell_s` (a false diagnosis)

and over the run: false detections before the first event (rising edges of the
companion's `detected` flag) and the RMS error of the per-motor estimate.
"""
from __future__ import annotations

import math

import numpy as np

TRUTH_EVENTS = ("fault", "payload", "battery")


def _first(t: np.ndarray, mask: np.ndarray, t0: float):
    idx = np.nonzero(mask)[0]
    return None if idx.size == 0 else round(float(t[idx[0]] - t0), 6)


def _settle(t, est, true, t0, ok_tol):
    ok = np.all(np.abs(est - true) <= ok_tol, axis=1)
    if ok.size == 0 or not ok[-1]:
        return None
    bad = np.nonzero(~ok)[0]
    first_ok = bad[-1] + 1 if bad.size else 0
    return round(float(max(0.0, t[first_ok] - t0)), 6)


def _longest_run_s(mask: np.ndarray, dt: float) -> float:
    best = run = 0
    for m in mask:
        run = run + 1 if m else 0
        best = max(best, run)
    return best * dt


def per_event(t, l_hat, fault_true, mass_used, mass_true, detected, events, *,
              band: float, dwell_s: float, tol: float) -> dict:
    """The per-event block of metrics.json; `events` as scenario_config.events(sc)."""
    t, est, true = np.asarray(t), np.asarray(l_hat), np.asarray(fault_true)
    dt = float(t[1] - t[0]) if t.size > 1 else 0.0
    estimates = not np.all(np.isnan(est))
    times = sorted({e[0] for e in events if e[1] in TRUTH_EVENTS})
    out = []
    for i, t0 in enumerate(times):
        t1 = times[i + 1] if i + 1 < len(times) else math.inf
        win = (t >= t0 - 1e-9) & (t < t1 - 1e-9)
        kinds = sorted({e[1] for e in events if e[1] in TRUTH_EVENTS and abs(e[0] - t0) < 1e-9})
        entry = {"t_s": t0, "kinds": kinds, "detection_delay_s": None, "settle_s": None,
                 "false_motors": []}
        if not win.any():
            out.append(entry)
            continue
        k0 = int(np.nonzero(win)[0][0])
        before = true[k0 - 1] if k0 > 0 else np.ones(true.shape[1])
        changed = np.nonzero(np.abs(true[k0] - before) > 1e-9)[0]
        if estimates and changed.size:
            left = np.any(np.abs(est[win][:, changed] - before[changed]) > band, axis=1)
            entry["detection_delay_s"] = _first(t[win], left, t0)
        elif "payload" in kinds:
            m_before = mass_true[k0 - 1] if k0 > 0 else mass_true[k0]
            step = float(mass_true[k0] - m_before)
            if abs(step) > 1e-9:
                moved = np.abs(np.asarray(mass_used)[win] - m_before) >= 0.5 * abs(step)
                entry["detection_delay_s"] = _first(t[win], moved, t0)
        if estimates:
            entry["settle_s"] = _settle(t[win], est[win], true[win], t0, tol)
            healthy = np.all(true[win] >= 1.0 - 1e-9, axis=0) & (before >= 1.0 - 1e-9)
            for m in np.nonzero(healthy)[0]:
                if _longest_run_s(np.abs(est[win][:, m] - 1.0) > band, dt) > dwell_s:
                    entry["false_motors"].append(int(m) + 1)
        out.append(entry)
    first = times[0] if times else math.inf
    det = np.asarray(detected, dtype=bool)
    pre = det[t < first - 1e-9]
    rises = int(np.sum(pre[1:] & ~pre[:-1]) + (1 if pre.size and pre[0] else 0))
    rms = float(np.sqrt(np.mean((est - true) ** 2))) if estimates else None
    return {"events": out, "false_detections_before_events": rises, "rms_est_err": rms}

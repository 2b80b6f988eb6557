"""`lpvftc replay LOG --out DIR`: run the companion's estimator over logged telemetry.

Input: this project's own MCAP logs (the companion's, and the SITL's: its /measurement
and /applied, never its /truth), MAVLink telemetry logs (.tlog, MAVLink 1 or 2) or PX4
ULog (.ulg), read by `companion.logs.source` into one ordered stream. Each ATTITUDE sample
goes through the same `TelemetryAssembler` and the estimation part of the control step
(`control.estimate_step`, the estimates of `control.control_step` bit for bit) as in
the live companion, in log time (the vehicle's time_boot_ms for the sample intervals,
the log's own clock for the time axis), with the command that really drove the motors:
- the vehicle's report of it, matched to the sample by the assembler as live
  (ACTUATOR_CONTROL_TARGET in a companion log), else:
- this project's logs: the logged command (/command; the SITL's /applied), so that
  replaying a companion log reproduces the estimates it logged live, sample for sample;
- foreign logs: the autopilot's motor outputs (SERVO_OUTPUT_RAW in us, ULog
  actuator_outputs) normalised with --pwm-range-us (default 1000-2000 us) and mapped
  to the paper's motors with --motor-map;
- no motor outputs at all: the parts that need the commanded input (fault and mass
  estimation) are skipped, which the summary says; the voltage map still runs.
The command part of the step (gain schedule, control law, allocation) does not enter
the estimates except through the command a step assumes when its input is unknown: for
such a step the steps since the last whole one are re-run with control_step, so the
estimates are those of the whole step everywhere. The controller state starts again by
the live companion's rule (`core.reinit`): after gaps, and where the live companion
re-initialised after stale telemetry (its /events "reinit" in a companion log); a
restart (time going back) starts from scratch.

Samples lost (`replay_lost`): holes in the sample time line, a log's end past its last
sample and the stretches the reader reports damaged are told on stderr (a line per span,
the first few, and the total) and in summary.json (samples_lost, samples_lost_spans);
with --strict any loss makes the exit status 1, after the outputs are written.

Output in DIR: estimates.csv, estimates.mcap, replay.png, summary.json, written under
.partial names and renamed when all is written (`replay_outputs`). summary.json's
samples_per_s is samples per wall second of reading and estimating (the time spent
writing the rows, outputs_wall_s, apart; replay_wall_s is the whole replay). One process: the
reading, the estimation and the writing take turns (--reader is accepted and ignored).
"""
from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np

from companion.core import state_estimator
from companion.core.config import (ConfigError, DEFAULT_AIRFRAME, DEFAULT_CONTROLLER,
                                   load_airframe, load_controller)
from companion.core.controllers import LINK_CONTROLLERS, SPECS_BY_NAME
from companion.core.control import (Setpoint, control_step, estimate_step,
                                    make_params)
from companion.core.gainfile import load_gains
from companion.core.reinit import regressor_input, start_step
from companion.link.telemetry import sample_interval
from .replay_lost import SampleLine, lost_lines
from .replay_outputs import Collect, OutputWriter, Progress
from .replay_own import (DEFAULT_GAINS, log_span, mcap_bounds, own_config, own_settings,
                         resolve_gains)
from .replay_pending import Pending
from .replay_samples import Tally, samples

GAP_S = 1.0          # no sample for longer than this is a gap (and restarts the state)
BATCH = 512          # rows handed to the output writer at a time
_Pending = Pending   # the name the tests know


def _nan_to_num(v: float) -> float:
    """np.nan_to_num of one float: NaN -> 0, +-inf -> +-the largest float."""
    if math.isfinite(v):
        return v
    return 0.0 if v != v else math.copysign(sys.float_info.max, v)


_ZERO_VEL = np.zeros(3)
_ZERO_VEL.flags.writeable = False


def _hold(meas) -> Setpoint:
    """Hold the vehicle where it is: the setpoint of a replayed step (it does not enter
    the estimates, only the command part of the step)."""
    x = meas.x.tolist()
    return Setpoint(np.array([_nan_to_num(x[0]), _nan_to_num(x[2]), _nan_to_num(x[4])]),
                    _ZERO_VEL, _nan_to_num(x[10]))


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="lpvftc replay", description=__doc__.split("\n\n")[0])
    ap.add_argument("log", type=Path, help="MCAP, tlog or ULog file")
    ap.add_argument("--out", type=Path, required=True, help="output folder")
    ap.add_argument("--gains", type=Path, default=None,
                    help=f"gain file (default: the one an own log names, else {DEFAULT_GAINS})")
    ap.add_argument("--controller", default=None,
                    help="controller whose estimator runs (default: the own log's, else lpv)")
    ap.add_argument("--payload-kg", type=float, default=None,
                    help="payload at take-off, kg (default: the own log's, else 0)")
    ap.add_argument("--airframe", type=Path, default=DEFAULT_AIRFRAME)
    ap.add_argument("--config", type=Path, default=DEFAULT_CONTROLLER)
    ap.add_argument("--control-hz", type=float, default=100.0)
    ap.add_argument("--pwm-range-us", type=float, nargs=2, default=(1000.0, 2000.0),
                    metavar=("MIN", "MAX"), help="motor output range of foreign logs, us")
    ap.add_argument("--motor-map", type=int, nargs=4, default=(1, 2, 3, 4),
                    metavar=("M1", "M2", "M3", "M4"),
                    help="output channel (1-based) driving paper motors 1..4 "
                         "(1 rear, 2 front, 3 left, 4 right)")
    ap.add_argument("--vehicle", type=int, nargs=2, default=None, metavar=("SYS", "COMP"),
                    help="vehicle to follow in a log with several (default: most heartbeats)")
    ap.add_argument("--no-plot", action="store_true")
    ap.add_argument("--strict", action="store_true",
                    help="exit with status 1 (after writing the outputs) when samples were "
                         "lost: holes in the sample time line, a damaged or cut log")
    ap.add_argument("--reader", choices=("auto", "on", "off"), default="auto",
                    help="ignored: replay runs in one process (kept so that earlier "
                         "command lines work)")
    return ap


class _Setup:
    """What a replay runs with: the controller's parameters from the command line and
    what an own log's /config says."""

    def __init__(self, log_path: Path, args):
        own, self.own_notes = own_settings(own_config(log_path))
        controller = args.controller or own.get("controller") or "lpv"
        spec = SPECS_BY_NAME.get(controller)
        if spec is not None and spec.reads_truth:
            raise ConfigError(f"--controller {controller} needs the plant's truth, which a "
                              "log does not hold")
        if controller not in LINK_CONTROLLERS:
            raise ConfigError(f"--controller {controller!r}: choose from "
                              + ", ".join(LINK_CONTROLLERS))
        if args.payload_kg is not None and not 0.0 <= args.payload_kg < 100.0:
            raise ConfigError(f"--payload-kg {args.payload_kg:g}: expected 0 <= kg < 100")
        if not 1.0 <= args.control_hz <= 10_000.0:      # NaN fails too
            raise ConfigError(f"--control-hz {args.control_hz:g}: expected 1 to 10000 Hz")
        self.controller = controller
        self.payload = (args.payload_kg if args.payload_kg is not None
                        else float(own.get("payload_kg", 0.0)))
        self.af = af = load_airframe(args.airframe)
        self.ctrl = load_controller(args.config)
        self.gains_path = resolve_gains(args.gains, own)
        self.dt_nom = 1.0 / float(own.get("control_hz", args.control_hz))
        self.params = make_params(controller, af, self.ctrl, load_gains(self.gains_path),
                                  self.dt_nom, af.airframe.mass_kg + self.payload)
        self.pwm_max = af.airframe.pwm_max


class _Run:
    """The estimator over the samples, one `sample` call each: the state, the re-runs
    of estimate-only steps where an input turns out unknown, and what the summary
    tells (gaps, detections, time out of the voltage map's range)."""

    def __init__(self, setup: _Setup, estimate_only: bool, sink):
        self.p = setup.params
        self.dt_nom = setup.dt_nom
        self.band = setup.ctrl.detection.band
        self.estimate_only = estimate_only
        self.sink = sink
        self.state = None
        self.last_t = math.nan          # vehicle time of the previous sample
        self.last_log_t = math.nan      # log time of the previous sample
        self.rows: list[tuple] = []
        self.effs: list[float] = []
        self.gaps: list[list[float]] = []
        self.detections: list[dict] = []
        self.line = SampleLine()
        self.skipped_no_input = 0
        self.reinits = 0                # the live companion's re-initialisations followed
        self.out_of_range_s = 0.0
        self.was_detected = False
        # Estimate-only steps (control.estimate_step) where the log gives the input. The
        # command part of the step matters to the estimates only through u_prev, which a
        # step reads when its input is unknown; for such a step the steps since the last
        # full-step state (`anchor`) are re-run with control_step first (`pending`), so
        # the estimates and the state are those of control_step at every step.
        self.anchor = None
        self.pending = Pending()

    def _step(self, meas, dt: float, inputs, known: bool):
        """One step from self.state: estimate-only where it can, else the whole step
        (after re-running the pending estimate-only steps with the whole step)."""
        p = self.p
        if self.estimate_only and (known or self.state.steps == 0):
            out, self.state = estimate_step(self.state, meas, p, dt, inputs)
            self.pending.add(meas, dt, inputs)
            return out
        if self.pending:
            state = self.anchor
            for meas_k, dt_k, inputs_k in self.pending:
                _, state = control_step(state, meas_k, _hold(meas_k), p, dt_k,
                                        u_applied=inputs_k)
            self.state = state
            self.pending.clear()
        out, self.state = control_step(self.state, meas, _hold(meas), p, dt, u_applied=inputs)
        self.anchor = self.state
        return out

    def sample(self, t_log: float, meas, applied, restarted: bool, reinit: bool) -> None:
        if restarted:
            self.state = None
        if reinit and self.state is not None:
            self.reinits += 1
        t = meas.t_s
        start = start_step(self.state, meas, self.last_t, sample_interval(t, self.last_t),
                           self.p, self.dt_nom, reinit, applied)
        self.state, dt = start.state, start.dt_s
        if start.new:
            self.anchor = start.state
            # a carried state keeps its detection (initial_state keeps t_detect): not a
            # new one; from scratch, a detection is new again
            self.was_detected = self.was_detected and start.carried
            self.pending.clear()
        self.last_t = t
        if t_log - self.last_log_t > GAP_S:            # False while last_log_t is NaN
            self.gaps.append([self.last_log_t, t_log])
        known = applied.known
        if not known:
            self.skipped_no_input += 1
        out = self._step(meas, dt, regressor_input(applied), known)
        self._keep(t_log, t, out, dt, known)
        self.last_log_t = t_log

    def _keep(self, t_log: float, t: float, out, dt: float, known: bool) -> None:
        outside = bool(out.eff_v_outside)
        if outside:
            self.out_of_range_s += dt
        detected = bool(out.detected)
        l_hat = out.l_hat.tolist()
        if detected and not self.was_detected:
            self.detections.append({"t_s": t_log, "l_hat": l_hat,
                                    "motors": [i + 1 for i, v in enumerate(l_hat)
                                               if abs(v - 1.0) > self.band]})
        self.was_detected = detected
        eff_v = float(out.eff_v)
        self.effs.append(eff_v)
        self.line.add(t_log, t)
        self.rows.append((t_log, t, float(out.voltage_v), eff_v, outside, *l_hat,
                          float(out.mass_kg), float(out.mass_est_kg), detected, known,
                          *out.x_hat.tolist()))
        if len(self.rows) == BATCH:
            self.flush()

    def flush(self) -> None:
        if self.rows:
            self.sink.add(self.rows)
            self.rows = []


def replay(log_path: Path, args, estimate_only: bool = True, reader: str = "auto",
           sink=None) -> tuple[dict, list[dict]]:
    """Run the estimator over the log; returns (summary, rows). `estimate_only=False`
    takes the whole control step at every sample (the same estimates, slower: the
    reference the estimate-only path is tested against). `reader`: ignored (replay
    runs in one process). `sink`: where the rows go, in batches of tuples
    (`OutputWriter`); the rows returned are then empty."""
    from companion.logs.source import open_log
    setup = _Setup(log_path, args)
    records, stats = open_log(log_path, vehicle=tuple(args.vehicle) if args.vehicle else None,
                              pwm_range_us=tuple(args.pwm_range_us),
                              motor_map=tuple(args.motor_map))
    progress = Progress(log_span(log_path, stats.format) or float(stats.duration_s or 0.0))
    tally = Tally()
    collect = Collect() if sink is None else None
    run = _Run(setup, estimate_only, collect if sink is None else sink)
    stream = samples(records, setup.pwm_max, tally)
    try:
        for n, (t_log, meas, applied, restarted, reinit) in enumerate(stream):
            if not n & 255:
                progress.update(t_log)
            run.sample(t_log, meas, applied, restarted, reinit)
        run.flush()
    except BaseException:
        progress.abandon()
        raise
    finally:
        stream.close()
    progress.done()
    summary = _summary(log_path, args, setup, stats, tally, run)
    return summary, (collect.rows() if collect is not None else [])


def _lost(log_path: Path, stats, run: _Run) -> tuple[int, list]:
    """Samples lost and their spans (`replay_lost`), from the sample line, the log's end
    by its summary (MCAP) and the stretches the reader reports damaged (its stats'
    `damage`, where the reader has it)."""
    end = mcap_bounds(log_path) if stats.format == "mcap" else None
    return run.line.lost(None if end is None else end[1], getattr(stats, "damage", ()))


def _summary(log_path: Path, args, setup: _Setup, stats, tally: Tally, run: _Run) -> dict:
    eff = np.array(run.effs)
    reports_matched = tally.reports_matched
    has_outputs = bool(stats.has_motor_outputs) or reports_matched > 0
    lost, spans = _lost(log_path, stats, run)
    summary = {
        "log": str(log_path), "format": stats.format,
        "duration_s": float(stats.duration_s), "samples": len(run.effs),
        "samples_lost": lost, "samples_lost_spans": spans,
        "messages_total": stats.messages_total,
        "messages_used": dict(stats.messages_used), "messages_bad": stats.messages_bad,
        "messages_ignored": dict(stats.ignored), "other_sources": dict(stats.other_sources),
        "vehicle": list(stats.vehicle) if stats.vehicle else None,
        "restarts": tally.restarts, "gaps": run.gaps,
        "time_out_of_range_s": round(run.out_of_range_s, 6),
        "effectiveness": ({"min": float(eff.min()), "max": float(eff.max()),
                           "final": float(eff[-1])} if eff.size else
                          {"min": None, "max": None, "final": None}),
        "detections": run.detections,
        "has_motor_outputs": has_outputs,
        "applied_reports_matched": reports_matched,
        "samples_without_input": run.skipped_no_input,
        "estimation": ("fault and mass estimates from the logged motor commands"
                       if has_outputs else
                       "no motor outputs in the log: fault and mass estimation skipped, "
                       "voltage map only"),
        "rejected": dict(tally.rejected),
        "timeline_resets": tally.timeline_resets,
        "companion_reinits": run.reinits,
        "controller": setup.controller, "gains": str(setup.gains_path),
        "payload_kg": setup.payload,
        "pwm_range_us": list(args.pwm_range_us), "motor_map": list(args.motor_map),
        "notes": list(stats.notes) + setup.own_notes + [
            f"estimates use the airframe {args.airframe} (Km, mass, inertias, arm): on a "
            "vehicle of another airframe the per-motor estimates are indicative only, and "
            "the motor map must match its geometry"],
        "airframe": str(args.airframe),
    }
    if hasattr(stats, "voltage_out_of_range"):
        summary["voltage_readings_out_of_range"] = stats.voltage_out_of_range
    return summary


def _same_file(a: Path, b: Path) -> bool:
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt


def _check(args) -> None:
    """Refuse what replay cannot do before reading anything (one line each)."""
    if not args.pwm_range_us[0] < args.pwm_range_us[1]:
        raise ConfigError("--pwm-range-us: MIN must be below MAX")
    if sorted(args.motor_map) != [1, 2, 3, 4] and len(set(args.motor_map)) != 4:
        raise ConfigError("--motor-map: four distinct output channels")
    for name in OutputWriter.NAMES:
        for target in (args.out / name, args.out / f"{name}.partial"):
            if _same_file(args.log, target):
                raise ConfigError(f"{args.log}: is one of the outputs of --out {args.out}; "
                                  "replay it into another folder")


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    _check(args)
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--out {args.out}: {exc.strerror or exc}") from None
    writer = OutputWriter(args.out, not args.no_plot)
    # filterpy (the full Kalman recursion a step takes when the innovation gate refuses a
    # field or a sample interval is irregular) imports scipy.stats, half a second: taken
    # now, at start-up, not in the middle of the samples (and of their timing)
    state_estimator.preload()
    t0 = time.perf_counter()
    # SIGTERM (a service manager, `timeout`) stops a replay as Ctrl-C does: the outputs
    # of an earlier run stay as they were
    try:
        old_term = signal.signal(signal.SIGTERM, _raise_interrupt)
    except ValueError:          # not the main thread: left as it is
        old_term = None
    try:
        try:
            summary, _ = replay(args.log, args, sink=writer)
            wall = time.perf_counter() - t0
            # the target is reading and estimating: the time in the writer apart
            busy = wall - writer.busy_s
            summary["replay_wall_s"] = round(wall, 3)
            summary["outputs_wall_s"] = round(writer.busy_s, 3)
            summary["samples_per_s"] = (round(summary["samples"] / busy, 1) if busy > 0
                                        else None)
        except BaseException:
            writer.abort()
            raise
        writer.finish(summary)
    finally:
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
    total = time.perf_counter() - t0
    n = summary["samples"]
    print(f"lpvftc replay: {summary['format']} log, {n} samples over "
          f"{summary['duration_s']:.1f} s, {summary['messages_bad']} bad messages, "
          f"{len(summary['gaps'])} gaps, {summary['restarts']} restarts, "
          f"{len(summary['detections'])} detections; {summary['samples_per_s'] or 0:.0f} "
          f"samples/s read and estimated ({summary['duration_s'] / max(total, 1e-9):.0f}x "
          f"real time with the outputs); wrote {args.out}")
    if summary["samples_lost"]:
        for line in lost_lines(summary["samples_lost"], summary["samples_lost_spans"]):
            print(line, file=sys.stderr)
        if args.strict:
            return 1
    return 0

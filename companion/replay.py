"""`lpvftc replay LOG --out DIR`: run the companion's estimator over logged telemetry.

Input: this project's own MCAP logs (the companion's, and the SITL's: its /measurement
and /applied, never its /truth), MAVLink telemetry logs (.tlog, MAVLink 1 or 2) or PX4
ULog (.ulg), read by `companion.logsource` into one ordered stream. Each ATTITUDE sample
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
estimates are those of the whole step everywhere. Gaps re-initialise the state as the
live companion does (control.initial_state keeps the announced mass, the fault
estimate and the detection, and starts the lag model from a reported applied command);
a restart (time going back) starts from scratch.
Output in DIR: estimates.csv, estimates.mcap, replay.png, summary.json.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from .config import (ConfigError, DEFAULT_AIRFRAME, DEFAULT_CONTROLLER, load_airframe,
                     load_controller)
from .control import Setpoint, control_step, estimate_step, initial_state, make_params
from .gainfile import load_gains, shipped_gain_files
from .link import TelemetryAssembler, sample_interval
from .mcaplog import McapLog

DEFAULT_GAINS = "scenario2.json"
GAP_S = 1.0          # no sample for longer than this is a gap (and restarts the state)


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
    return ap


def _own_config(path: Path) -> dict:
    """The /config record of this project's companion log, or {}."""
    from .mcaplog import read_messages
    try:
        with path.open("rb") as fh:
            if fh.read(8) != b"\x89MCAP0\r\n":
                return {}
    except OSError:
        return {}
    for topic, _, msg in read_messages(path):
        if topic == "/config":
            return msg
    return {}


def _resolve_gains(arg: Path | None, own: dict) -> Path:
    if arg is not None:
        return arg
    if own.get("gains") and Path(own["gains"]).exists():
        return Path(own["gains"])
    for p in shipped_gain_files():
        if p.name == DEFAULT_GAINS:
            return p
    raise ConfigError(f"no gain file given and {DEFAULT_GAINS} is not installed")


class Progress:
    """A one-line progress bar on a terminal (stderr), silent otherwise."""

    def __init__(self, total_s: float):
        self.total = total_s
        self.on = sys.stderr.isatty() and total_s > 0
        self.last = 0.0

    def update(self, t_s: float) -> None:
        now = time.monotonic()
        if not self.on or now - self.last < 0.2:
            return
        self.last = now
        frac = min(1.0, max(0.0, t_s / self.total))
        bar = "#" * int(frac * 40)
        print(f"\rreplay [{bar:<40s}] {100 * frac:5.1f} %", end="", file=sys.stderr)

    def done(self) -> None:
        if self.on:
            print(f"\rreplay [{'#' * 40}] 100.0 %", file=sys.stderr)


def replay(log_path: Path, args, estimate_only: bool = True) -> tuple[dict, list[dict]]:
    """Run the estimator over the log; returns (summary, rows). `estimate_only=False`
    takes the whole control step at every sample (the same estimates, slower: the
    reference the estimate-only path is tested against)."""
    from .logsource import open_log
    own = _own_config(log_path)
    controller = args.controller or own.get("controller") or "lpv"
    if controller == "oracle":
        raise ConfigError("--controller oracle needs the plant's truth, which a log does not hold")
    payload = args.payload_kg if args.payload_kg is not None else float(own.get("payload_kg", 0.0))
    control_hz = float(own.get("control_hz", args.control_hz))
    af = load_airframe(args.airframe)
    ctrl = load_controller(args.config)
    gains_path = _resolve_gains(args.gains, own)
    gains = load_gains(gains_path)
    dt_nom = 1.0 / control_hz
    params = make_params(controller, af, ctrl, gains, dt_nom, af.airframe.mass_kg + payload)
    pwm_max = af.airframe.pwm_max

    records, stats = open_log(log_path, vehicle=tuple(args.vehicle) if args.vehicle else None,
                              pwm_range_us=tuple(args.pwm_range_us),
                              motor_map=tuple(args.motor_map))
    progress = Progress(getattr(stats, "duration_s", 0.0) or 0.0)
    asm = TelemetryAssembler()
    on_message = asm.on_message
    band = ctrl.detection.band
    state = None
    last_t = math.nan          # vehicle time of the previous sample
    last_log_t = math.nan      # log time of the previous sample
    u_applied = [math.nan] * 4     # the command that drove the motors (PWM), as floats
    u_known = False                # ... and whether all four are finite
    no_input = [math.nan] * 4
    rows: list[dict] = []
    gaps: list[list[float]] = []
    detections: list[dict] = []
    restarts = 0
    skipped_no_input = 0
    out_of_range_s = 0.0
    was_detected = False
    # Estimate-only steps (control.estimate_step) where the log gives the input. The
    # command part of the step matters to the estimates only through u_prev, which a
    # step reads when its input is unknown; for such a step the steps since the last
    # full-step state (`anchor`) are re-run with control_step first (`pending`), so
    # the estimates and the state are those of control_step at every step.
    anchor = carry = None
    pending: list[tuple] = []
    u_reported = False         # u_applied is the vehicle's report (MOTORS), not a command
    reports_matched = 0        # samples with the vehicle's applied-command report
    rejected_before: dict[str, int] = {}   # the assemblers' rejections before a restart
    resets_before = 0                      # ... and their time-line resets
    for rec in records:
        kind = rec.kind
        if kind == "MOTORS":
            u_applied = [float(v) * pwm_max for v in rec.data.norm]
            u_known = all(map(math.isfinite, u_applied))
            u_reported = True
            continue
        if kind == "COMMAND":
            u_applied = [float(v) for v in rec.data.u_pwm]
            u_known = all(map(math.isfinite, u_applied))
            u_reported = False
            continue
        if kind == "RESTART":
            restarts += 1
            for why, n in asm.rejected.items():      # kept over the new assembler
                rejected_before[why] = rejected_before.get(why, 0) + n
            resets_before += asm.timeline_resets
            asm = TelemetryAssembler()
            on_message = asm.on_message
            state = carry = None
            continue
        meas = on_message(kind, rec.data)
        if meas is None:
            continue
        t_log = float(rec.t_s)
        progress.update(t_log)
        # The vehicle's report of the command it applied over the period ending at this
        # sample (ACTUATOR_CONTROL_TARGET, matched by the assembler, as live), else the
        # log's: the autopilot's outputs (foreign logs) or the companion's command.
        applied = getattr(asm, "applied_norm", None)
        if applied is not None:
            inputs = [v * pwm_max for v in applied]
            known, reported = True, True
            reports_matched += 1
        else:
            inputs, known, reported = u_applied, u_known, u_reported
        dt = sample_interval(meas.t_s, last_t)
        if state is not None and dt is None:
            # A gap (or time going back): start again keeping what still holds, as the
            # live companion does (control.initial_state's carry).
            carry, state = (state if meas.t_s > last_t else None), None
        if state is None:
            state = anchor = initial_state(params, meas, carry=carry,
                                           u_applied=inputs if reported and known else None)
            carry = None
            pending = []
            dt = dt_nom
            was_detected = False
        last_t = meas.t_s
        if t_log - last_log_t > GAP_S:             # False while last_log_t is NaN
            gaps.append([last_log_t, t_log])
        if not known:
            inputs = no_input
            skipped_no_input += 1
        if estimate_only and (known or state.steps == 0):
            out, state = estimate_step(state, meas, params, dt, inputs)
            pending.append((meas, dt, inputs))
        else:
            if pending:
                state = anchor
                for args_k in pending:
                    _, state = control_step(state, args_k[0], _hold(args_k[0]), params,
                                            args_k[1], u_applied=args_k[2])
                pending = []
            out, state = control_step(state, meas, _hold(meas), params, dt, u_applied=inputs)
            anchor = state
        if out.eff_v_outside:
            out_of_range_s += dt
        detected = out.detected
        if detected and not was_detected:
            l_hat = out.l_hat.tolist()
            detections.append({"t_s": t_log, "l_hat": l_hat,
                               "motors": [i + 1 for i, v in enumerate(l_hat)
                                          if abs(v - 1.0) > band]})
        was_detected = detected
        rows.append({"t_s": t_log, "vehicle_t_s": meas.t_s, "voltage_v": out.voltage_v,
                     "eff_v": out.eff_v, "eff_v_outside": out.eff_v_outside,
                     "l_hat": out.l_hat.tolist(), "mass_kg": out.mass_kg,
                     "mass_est_kg": out.mass_est_kg, "detected": detected,
                     "inputs_known": known, "x_hat": out.x_hat.tolist()})
        last_log_t = t_log
    progress.done()

    eff = np.array([r["eff_v"] for r in rows]) if rows else np.array([])
    has_outputs = bool(stats.has_motor_outputs) or reports_matched > 0
    summary = {
        "log": str(log_path), "format": stats.format,
        "duration_s": float(stats.duration_s), "samples": len(rows),
        "messages_total": stats.messages_total,
        "messages_used": dict(stats.messages_used), "messages_bad": stats.messages_bad,
        "messages_ignored": dict(stats.ignored), "other_sources": dict(stats.other_sources),
        "vehicle": list(stats.vehicle) if stats.vehicle else None,
        "restarts": restarts, "gaps": gaps,
        "time_out_of_range_s": round(out_of_range_s, 6),
        "effectiveness": ({"min": float(eff.min()), "max": float(eff.max()),
                           "final": float(eff[-1])} if eff.size else
                          {"min": None, "max": None, "final": None}),
        "detections": detections,
        "has_motor_outputs": has_outputs,
        "applied_reports_matched": reports_matched,
        "samples_without_input": skipped_no_input,
        "estimation": ("fault and mass estimates from the logged motor commands"
                       if has_outputs else
                       "no motor outputs in the log: fault and mass estimation skipped, "
                       "voltage map only"),
        "rejected": {why: rejected_before.get(why, 0) + asm.rejected.get(why, 0)
                     for why in {**rejected_before, **asm.rejected}},
        "timeline_resets": resets_before + asm.timeline_resets,
        "controller": controller, "gains": str(gains_path), "payload_kg": payload,
        "pwm_range_us": list(args.pwm_range_us), "motor_map": list(args.motor_map),
        "notes": list(stats.notes) + [
            f"estimates use the airframe {args.airframe} (Km, mass, inertias, arm): on a "
            "vehicle of another airframe the per-motor estimates are indicative only, and "
            "the motor map must match its geometry"],
        "airframe": str(args.airframe),
    }
    if hasattr(stats, "voltage_out_of_range"):
        summary["voltage_readings_out_of_range"] = stats.voltage_out_of_range
    return summary, rows


def write_outputs(out: Path, summary: dict, rows: list[dict], plot: bool) -> None:
    out.mkdir(parents=True, exist_ok=True)
    with (out / "estimates.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t_s", "vehicle_t_s", "voltage_v", "eff_v", "eff_v_outside", "l_hat_1",
                    "l_hat_2", "l_hat_3", "l_hat_4", "mass_kg", "mass_est_kg", "detected",
                    "inputs_known"])
        for r in rows:
            w.writerow([f"{r['t_s']:.6f}", f"{r['vehicle_t_s']:.3f}", f"{r['voltage_v']:.4f}",
                        f"{r['eff_v']:.6f}", int(r["eff_v_outside"])]
                       + [f"{v:.6f}" for v in r["l_hat"]]
                       + [f"{r['mass_kg']:.4f}", f"{r['mass_est_kg']:.4f}",
                          int(r["detected"]), int(r["inputs_known"])])
    log = McapLog(out / "estimates.mcap")
    for r in rows:
        log.log("/replay/estimate", r["t_s"], r)
    log.log("/replay/summary", rows[-1]["t_s"] if rows else 0.0, summary)
    log.close()
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    if plot and rows:
        try:
            import matplotlib
        except ImportError:
            print("lpvftc replay: matplotlib not installed, no plot", file=sys.stderr)
            return
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        t = np.array([r["t_s"] for r in rows])
        fig, ax = plt.subplots(4, 1, figsize=(9, 9), sharex=True)
        ax[0].plot(t, [r["voltage_v"] for r in rows], lw=0.8)
        ax[0].set_ylabel("pack [V]")
        ax[1].plot(t, [r["eff_v"] for r in rows], lw=0.8)
        out_t = [ti for ti, r in zip(t, rows) if r["eff_v_outside"]]
        if out_t:
            ax[1].plot(out_t, [0.4] * len(out_t), "|", color="tab:red", label="outside range")
            ax[1].legend(fontsize=8)
        ax[1].set_ylabel("eff from V")
        lh = np.array([r["l_hat"] for r in rows])
        for i in range(4):
            ax[2].plot(t, lh[:, i], lw=0.8, label=f"motor {i + 1}")
        ax[2].set_ylabel("l_hat")
        ax[2].legend(fontsize=8, ncol=4)
        ax[3].plot(t, [r["mass_est_kg"] for r in rows], lw=0.8, label="mass estimate")
        ax[3].plot(t, [1.0 if r["detected"] else 0.0 for r in rows], lw=0.8, label="detected")
        ax[3].set_ylabel("kg / flag")
        ax[3].legend(fontsize=8)
        ax[3].set_xlabel("log time [s]")
        for a in ax:
            a.grid(alpha=0.3)
        fig.suptitle(f"replay of {Path(summary['log']).name} ({summary['format']})")
        fig.tight_layout()
        fig.savefig(out / "replay.png", dpi=100)
        plt.close(fig)


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    if not args.pwm_range_us[0] < args.pwm_range_us[1]:
        raise ConfigError("--pwm-range-us: MIN must be below MAX")
    if sorted(args.motor_map) != [1, 2, 3, 4] and len(set(args.motor_map)) != 4:
        raise ConfigError("--motor-map: four distinct output channels")
    t0 = time.perf_counter()
    summary, rows = replay(args.log, args)
    wall = time.perf_counter() - t0
    summary["replay_wall_s"] = round(wall, 3)
    summary["samples_per_s"] = round(len(rows) / wall, 1) if wall > 0 else None
    try:
        write_outputs(args.out, summary, rows, plot=not args.no_plot)
    except OSError as exc:
        raise ConfigError(f"--out {args.out}: {exc.strerror or exc}") from None
    print(f"lpvftc replay: {summary['format']} log, {summary['samples']} samples over "
          f"{summary['duration_s']:.1f} s, {summary['messages_bad']} bad messages, "
          f"{len(summary['gaps'])} gaps, {summary['restarts']} restarts, "
          f"{len(summary['detections'])} detections; {len(rows) / max(wall, 1e-9):.0f} "
          f"samples/s; wrote {args.out}")
    return 0

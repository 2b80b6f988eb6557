"""`lpvftc scenario N`: run one of the paper's scenarios with one or more controllers.

Writes into --out: metrics.json, one CSV time series per controller, and PNG figures in
the manner of the paper's Figs. 4-16 (when matplotlib is installed).
"""
from __future__ import annotations

import argparse
import contextlib
import csv
import json
import multiprocessing
import os
import sys
import time
from pathlib import Path

import numpy as np

from companion.core.config import (ConfigError, DEFAULT_AIRFRAME, DEFAULT_CONTROLLER,
                              load_airframe, load_controller)
from companion.core.controllers import ALL_CONTROLLERS, CONTROLLERS, controller_spec
from companion.core.certificate import flight_check
from companion.core.mission import check_feasible

from . import runner
from .scenario_config import load_scenario, with_plant

GAINS_DIR = Path(__file__).resolve().parents[2] / "gains"


def parse_controllers(text: str) -> list[str]:
    names = list(ALL_CONTROLLERS) if text == "all" else [c.strip() for c in text.split(",") if c.strip()]
    bad = [c for c in names if c not in CONTROLLERS]
    if bad or not names:
        raise ConfigError(f"--controller: unknown controller '{bad[0] if bad else text}' "
                          f"(choose from {', '.join(CONTROLLERS)} or all)")
    return list(dict.fromkeys(names))


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="lpvftc scenario", description=__doc__)
    ap.add_argument("number", help="scenario number 1, 2 or 3, or a scenario TOML file")
    ap.add_argument("--transport", choices=("inproc", "udp"), default="inproc",
                    help="inproc: plant and controller in one process; udp: lpvftc sitl and "
                         "lpvftc companion as two processes on loopback, lockstep")
    ap.add_argument("--controller", default="all",
                    help=f"comma-separated names from {', '.join(CONTROLLERS)}, or all")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", type=Path, required=True, help="output folder")
    ap.add_argument("--gains", type=Path, default=None, help="gain file (default: the scenario's)")
    ap.add_argument("--force-gains", action="store_true",
                    help="fly a gain file whose certificate fails or that was designed for "
                         "another airframe (refused otherwise, as by lpvftc companion)")
    ap.add_argument("--airframe", type=Path, default=DEFAULT_AIRFRAME)
    ap.add_argument("--config", type=Path, default=DEFAULT_CONTROLLER,
                    help="controller tuning TOML")
    ap.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    ap.add_argument("--nominal-plant", action="store_true",
                    help="fly the controller's own model (no mismatch, the map battery, no "
                         "delay): the paper's setting; default: the scenario's [plant]")
    ap.add_argument("--plant-delay-ms", type=float, default=None, metavar="MS",
                    help="delay from sample to actuation in the plant, ms (default: the "
                         "scenario's; over udp the vehicle applies it)")
    link = ap.add_argument_group("udp link impairments (a loopback proxy between the processes)")
    link.add_argument("--loss", type=float, default=0.0, help="packet loss probability")
    link.add_argument("--delay-ms", type=float, default=0.0)
    link.add_argument("--jitter-ms", type=float, default=0.0)
    link.add_argument("--blackout", action="append", default=[], metavar="T0:DURATION",
                      help="drop everything from T0 s for DURATION s: sim time in lockstep "
                           "(the vehicle's --link-blackout), wall time since start with "
                           "--speed (the proxy)")
    link.add_argument("--speed", type=float, default=None,
                      help="udp: run in real time at this factor instead of lockstep")
    link.add_argument("--lockstep-timeout", type=float, default=None,
                      help="udp lockstep: wall seconds the vehicle waits for a command "
                           "(default 0.5, 0.05 with impairments)")
    ap.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1),
                    help="controllers run in parallel processes")
    return ap


def _load(args):
    sc = load_scenario(int(args.number) if args.number.isdigit() else Path(args.number))
    sc = with_plant(sc, nominal=True if args.nominal_plant else None,
                    delay_ms=args.plant_delay_ms)
    af = load_airframe(args.airframe)
    check_feasible(sc.waypoints, af.limits, sc.source)   # ConfigError: one line, exit 2
    ctrl = load_controller(args.config)
    gains_path = args.gains or GAINS_DIR / sc.gains
    gains, _ = flight_check(gains_path, af, args.force_gains)
    return sc, af, ctrl, gains, gains_path


def plant_args(nominal: bool, delay_ms: float | None) -> list[str]:
    """The vehicle's options that fly the same plant as in process."""
    return ((["--nominal-plant"] if nominal else [])
            + ([] if delay_ms is None else ["--plant-delay-ms", repr(float(delay_ms))]))


def _one(job):
    args, name = job
    sc, af, ctrl, gains, gains_path = _load(args)
    t0 = time.perf_counter()
    if args.transport == "udp":
        from .udp_run import run_udp
        link = [a for opt, v in (("--loss", args.loss), ("--delay-ms", args.delay_ms),
                                 ("--jitter-ms", args.jitter_ms)) if v for a in (opt, repr(v))]
        sim_blackouts = []
        for b in args.blackout:
            if args.speed:
                link += ["--blackout", b]      # real time: the proxy's wall clock
            else:
                sim_blackouts.append(b)        # lockstep: the vehicle's sim clock
        timeout = args.lockstep_timeout or (0.05 if link else 0.5)
        log, _ = run_udp(sc, args.number, name, args.seed, args.out, gains_path,
                         args.airframe, args.config, link=link or None, speed=args.speed,
                         lockstep_timeout_s=timeout, blackouts=sim_blackouts,
                         companion_args=["--force-gains"] if args.force_gains else None,
                         sitl_args=plant_args(args.nominal_plant, args.plant_delay_ms))
    else:
        log = runner.run(sc, name, args.seed, af, ctrl, gains)
    return name, log, time.perf_counter() - t0


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    names = parse_controllers(args.controller)
    if not 0.0 <= args.loss < 1.0:
        raise ConfigError(f"--loss {args.loss} is out of range [0, 1)")
    if args.transport == "inproc" and (args.loss or args.jitter_ms or args.delay_ms
                                       or args.blackout or args.speed):
        raise ConfigError("link impairments and --speed need --transport udp")
    if args.transport == "udp":
        if args.controller == "all":
            names = [n for n in names if not controller_spec(n).reads_truth]
        truth = [n for n in names if controller_spec(n).reads_truth]
        if truth:
            raise ConfigError(f"--controller {truth[0]} needs the plant's truth: use "
                              "--transport inproc")
    if args.blackout:       # (sitl.vehicle sets MAVLINK20: imported only when needed)
        from sitl.vehicle.options import parse_blackout
        for b in args.blackout:
            parse_blackout(b)                   # ConfigError on a malformed window
    sc, af, ctrl, gains, gains_path = _load(args)   # validate before forking
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--out {args.out}: cannot create ({exc.strerror})") from None
    args.out = args.out.resolve()
    t0 = time.perf_counter()
    jobs = [(args, n) for n in names]
    print(f"scenario {sc.number}: {sc.title}; controllers {', '.join(names)}; seed {args.seed}",
          file=sys.stderr)
    results = []
    parallel = args.jobs > 1 and len(jobs) > 1
    try:
        with (multiprocessing.get_context("fork").Pool(min(args.jobs, len(jobs))) if parallel
              else contextlib.nullcontext()) as pool:
            for r in (pool.imap(_one, jobs) if parallel else map(_one, jobs)):
                print(f"  {r[0]:13s} done in {r[2]:.1f} s", file=sys.stderr)
                results.append(r)
    except RuntimeError as exc:            # a udp run's processes failed: say why, once
        print(f"lpvftc scenario: {' '.join(str(exc).split())}", file=sys.stderr)
        return 1
    logs = {name: log for name, log, _ in results}
    doc = {
        "scenario": sc.number, "title": sc.title, "seed": args.seed, "transport": args.transport,
        "duration_s": sc.duration_s, "t_fault_s": sc.t_fault_s,
        "metrics_from": sc.metrics_from, "gains": str(gains_path.name),
        "gain_mode": gains.mode, "plant": plant_summary(sc), "wall_s": round(time.perf_counter() - t0, 2),
        "runs": {name: runner.metrics(sc, logs[name]) for name in names},
        "run_wall_s": {name: round(w, 2) for name, _, w in results},
    }
    (args.out / "metrics.json").write_text(json.dumps(doc, indent=2) + "\n")
    for name, log in logs.items():
        write_csv(args.out / f"timeseries_{name}.csv", log)
    if not args.no_plots:
        try:
            from . import plots
        except ImportError:
            print("lpvftc scenario: matplotlib not installed, no figures", file=sys.stderr)
        else:
            plots.figures(sc, logs, args.out)
    print(format_table(doc))
    return 0


def plant_summary(sc) -> dict:
    """What flew: nominal or mismatched, the battery kind and the delay."""
    p = sc.plant
    return {"nominal": p.nominal, "battery": p.battery, "delay_ms": p.delay_ms}


def format_table(doc: dict) -> str:
    cols = ("z_max_dev_after_fault_m", "xy_max_dev_after_fault_m", "ise_pos_m2s",
            "z_final_err_m", "pwm_sat_frac")
    head = f"{'controller':13s} {'failure':15s} " + " ".join(f"{c[:18]:>18s}" for c in cols) + \
        f" {'t_conv_s':>9s} {'detect_s':>9s}"
    lines = [f"scenario {doc['scenario']} seed {doc['seed']} ({doc['transport']})", head]
    for name, r in doc["runs"].items():
        vals = " ".join(f"{_fmt(r[c]):>18s}" for c in cols)
        fail = r["failure"]["name"] if r["failure"] else "-"
        lines.append(f"{name:13s} {fail[:15]:15s} {vals} "
                     f"{_fmt(r['fdd']['t_conv_s']):>9s} {_fmt(r['detection_delay_s']):>9s}")
    return "\n".join(lines)


def _fmt(v) -> str:
    return "-" if v is None else f"{v:.4f}"


def write_csv(path: Path, log: runner.RunLog) -> None:
    names = ["t_s"] + [f"true_{n}" for n in ("x", "vx", "y", "vy", "z", "vz", "phi", "p",
                                              "theta", "q", "psi", "r")]
    names += ["ref_x", "ref_y", "ref_z", "ref_psi"] + [f"pwm_{i}" for i in range(1, 5)]
    names += [f"fault_true_{i}" for i in range(1, 5)] + [f"l_hat_{i}" for i in range(1, 5)]
    names += [f"eff_used_{i}" for i in range(1, 5)]
    names += ["mass_true_kg", "mass_used_kg", "voltage_true_v", "eff_v", "detected", "saturated"]
    rows = np.column_stack([
        log.t_s, log.x_true, log.ref_pos, log.ref_yaw, log.u_pwm, log.fault_true, log.l_hat,
        log.eff_used, log.mass_true, log.mass_used, log.voltage_true, log.eff_v,
        log.detected.astype(float), log.saturated.astype(float)])
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(names)
        for r in rows:
            w.writerow([f"{v:.6g}" for v in r])

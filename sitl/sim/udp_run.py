"""A scenario over the MAVLink chain: `lpvftc sitl` and `lpvftc companion` as two OS
processes on loopback UDP (lockstep), then the same metrics as in process, computed
from the two MCAP logs (the vehicle's ground truth and the companion's estimates).

Blackouts: sitl.tools.netem drops everything in windows of *wall* time since the proxy
started. In real time (speed given) that is the flight's time line give or take the
start-up of the processes. In lockstep it is not: the sim runs several times faster
than real time while answered, and during a blackout each step waits
--lockstep-timeout wall seconds for a command, so a wall window of D s stands for about
D / timeout steps starting at an arbitrary sim time, and the vehicle's failsafe
(sim time) and the companion's stale timeout (wall time) no longer see the same gap.
Lockstep runs therefore take their blackouts in sim time from the vehicle itself
(`lpvftc sitl --link-blackout T0:DURATION`: the companion link dead from t = T0 for
DURATION s, paced at real time), which falls on the same steps in every run.
"""
from __future__ import annotations

import bisect
import math
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from companion.core.controllers import controller_spec
from companion.core.config import load_airframe, load_controller
from companion.logs.mcaplog import read_messages
from . import runner

RUN_TIMEOUT_S = 900.0


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


START_WAIT_S = 120.0        # how long each process waits for the other to start (a loaded
                            # machine took 20 s to start a companion)
LOCKSTEP_STALE_S = 10.0     # the companion's stale timeout in a clean lockstep run


def lockstep_stale_args(speed, link, blackouts) -> list[str]:
    """The companion's stale timeout for a clean lockstep run (no speed, lossy link or
    blackout): there the telemetry's wall-time gaps are the machine's scheduling, not the
    link's, so the default 0.3 s would let a busy machine re-initialise the controller
    and change the flight; a run with impairments keeps the companion's default."""
    return [] if (speed or link or blackouts) else ["--stale-timeout", repr(LOCKSTEP_STALE_S)]


def run_udp(sc, scenario_arg: str, controller: str, seed: int, out: Path, gains_path: Path,
            airframe: Path, config: Path, link: list[str] | None = None,
            speed: float | None = None, lockstep_timeout_s: float = 0.5,
            blackouts: list[str] | None = None, companion_args: list[str] | None = None,
            sitl_args: list[str] | None = None) -> tuple[runner.RunLog, dict]:
    """Fly one controller over UDP; returns (RunLog, info with paths and wall time).

    link: arguments for `sitl.tools.netem` (loss, jitter, wall-time blackouts) to put a lossy
    proxy between the two processes; speed: real time at that factor instead of
    lockstep; blackouts: "T0:DURATION" windows of sim time in which the vehicle's
    companion link is dead (`lpvftc sitl --link-blackout`); companion_args: more
    options for `lpvftc companion`; sitl_args: more options for `lpvftc sitl` (the
    plant: --nominal-plant, --plant-delay-ms)."""
    port = free_udp_port()
    comp_port = port
    proxy = None
    if link:
        comp_port = free_udp_port()
        with open(out / f"netem_{controller}.json", "w") as counts:
            proxy = subprocess.Popen([sys.executable, "-m", "sitl.tools.netem", "--listen",
                                      f"127.0.0.1:{comp_port}", "--to", f"127.0.0.1:{port}",
                                      "--seed", str(seed), *link],
                                     stdout=counts, stderr=subprocess.DEVNULL)
    sitl_log = out / f"sitl_{controller}.mcap"
    comp_log = out / f"companion_{controller}.mcap"
    py = sys.executable
    sitl_cmd = [py, "-m", "companion.cli", "sitl", "--scenario", scenario_arg, "--seed",
                str(seed), "--listen", f"udpin:127.0.0.1:{port}", "--gcs", "none",
                "--log", str(sitl_log), "--airframe", str(airframe),
                "--wait-companion", repr(START_WAIT_S)]
    sitl_cmd += (["--speed", repr(speed)] if speed else
                 ["--lockstep", "--lockstep-timeout", repr(lockstep_timeout_s)])
    for b in blackouts or ():
        sitl_cmd += ["--link-blackout", b]
    sitl_cmd += list(sitl_args or ())
    comp_cmd = [py, "-m", "companion.cli", "companion", "--connect",
                f"udpout:127.0.0.1:{comp_port}", "--controller", controller, "--gains",
                str(gains_path), "--mission", str(sc.source), "--payload-kg",
                repr(sc.announced_mass_kg - load_airframe(airframe).airframe.mass_kg),
                "--airframe",
                str(airframe), "--config", str(config), "--control-hz", str(sc.control_hz),
                "--log", str(comp_log), "--exit-on-complete", "--wait", repr(START_WAIT_S),
                *lockstep_stale_args(speed, link, blackouts),
                # real time: the vehicle's clock runs at the speed factor (clock.py)
                *(["--clock-rate", repr(float(speed))] if speed else []),
                *(companion_args or ())]
    t0 = time.perf_counter()
    with open(out / f"sitl_{controller}.stderr", "w") as e1, \
            open(out / f"companion_{controller}.stderr", "w") as e2:
        sitl = subprocess.Popen(sitl_cmd, stdout=subprocess.DEVNULL, stderr=e1)
        comp = subprocess.Popen(comp_cmd, stdout=subprocess.DEVNULL, stderr=e2)
        try:
            rc_sitl = sitl.wait(timeout=RUN_TIMEOUT_S)
            rc_comp = comp.wait(timeout=30.0)
        finally:
            for p in (sitl, comp) + ((proxy,) if proxy else ()):
                if p.poll() is None:
                    p.terminate()
                    try:
                        p.wait(timeout=5)
                    except subprocess.TimeoutExpired:
                        p.kill()
    wall = time.perf_counter() - t0
    if rc_sitl != 0 or rc_comp not in (0, None):
        err = (out / f"sitl_{controller}.stderr").read_text()[-500:] + \
              (out / f"companion_{controller}.stderr").read_text()[-500:]
        raise RuntimeError(f"udp run of {controller} failed (sitl {rc_sitl}, companion "
                           f"{rc_comp}): {err.strip()}")
    log = log_from_mcap(sc, controller, sitl_log, comp_log,
                        load_airframe(airframe).airframe.pwm_max,
                        load_controller(config).detection)
    return log, {"wall_s": wall, "sim_s": float(log.t_s[-1]) if log.t_s.size else 0.0,
                 "sitl_log": sitl_log.name, "companion_log": comp_log.name}


def log_from_mcap(sc, controller: str, sitl_log: Path, comp_log: Path,
                  pwm_max: float, detection) -> runner.RunLog:
    """Rebuild the in-process RunLog from the vehicle's truth and the companion's log.

    The failure is the vehicle's own judgement (its /events record of kind "failure",
    sitl.sim.flight); the log is cut after the period it happened in, as in process."""
    sitl_msgs = list(read_messages(sitl_log))
    fail = next((m for topic, _, m in sitl_msgs
                 if topic == "/events" and m["kind"] == "failure"), None)
    t_fail = math.nan if fail is None else float(fail["t_s"])
    truth = [m for topic, _, m in sitl_msgs if topic == "/truth"
             and not m["t_s"] > t_fail - 0.5 / sc.control_hz]
    est_list = sorted((round(m["t_s"], 6), i, m) for i, (topic, _, m)
                      in enumerate(read_messages(comp_log)) if topic == "/estimate")
    n = len(truth)
    t = np.array([m["t_s"] for m in truth])
    # What the companion believed at each step: its latest estimate at or before t_k.
    # A step without a sample of its own (telemetry lost, a blackout) holds the previous
    # estimate, as the companion does; before the first estimate there is none (NaN).
    # (Counting such steps as "no estimate" would make every lost packet look like a
    # departure from convergence.)
    est_t = [e[0] for e in est_list]
    est = {}
    for ti in t:
        j = bisect.bisect_right(est_t, round(float(ti), 6)) - 1
        if j >= 0:
            est[round(float(ti), 6)] = est_list[j][2]

    def col(key, width=None):
        return np.array([[np.nan if v is None else v for v in m[key]] if width else
                         (np.nan if m[key] is None else m[key]) for m in truth], dtype=float)

    def ecol(key, width, default=np.nan):
        rows = []
        for ti in t:
            e = est.get(round(float(ti), 6))
            v = None if e is None else e.get(key)
            if v is None:
                rows.append(np.full(width, default) if width else default)
            else:
                rows.append(np.array([np.nan if x is None else x for x in v], dtype=float)
                            if width else v)
        return np.array(rows, dtype=float)

    x_true = col("x_paper", 12)
    ref = col("ref_pos_m", 3)
    l_hat = (ecol("l_hat", 4) if controller_spec(controller).estimates_faults
             else np.full((n, 4), np.nan))
    detected = ecol("detected", None, 0.0)
    t_detect = next((float(ti) for ti, d in zip(t, detected) if d > 0.5), math.nan)
    pwm = col("pwm", 4)
    return runner.RunLog(
        controller=controller, t_s=t, x_true=x_true, x_hat=ecol("x_hat", 12), ref_pos=ref,
        ref_yaw=col("ref_yaw_rad"), u_pwm=pwm, fault_true=col("fault", 4),
        mass_true=col("mass_kg"), voltage_true=col("voltage_v"), l_hat=l_hat,
        eff_used=ecol("eff_used", 4), mass_used=ecol("mass_kg", None),
        eff_v=ecol("eff_v", None), detected=detected > 0.5,
        saturated=np.any((pwm <= 1e-12) | (pwm >= pwm_max - 1e-12), axis=1),
        crashed=fail is not None, crash_reason="" if fail is None else fail["text"],
        t_detect_s=t_detect, t_fail_s=t_fail, detect_band=detection.band,
        detect_dwell_s=detection.dwell_s)

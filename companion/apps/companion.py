"""`lpvftc companion`: the companion process that flies the vehicle over MAVLink.

Shell around `control.control_step`: it owns the link, the clock, the log and the
signals. Identity: system 1, component 191 (MAV_COMP_ID_ONBOARD_COMPUTER), HEARTBEAT at
1 Hz as MAV_TYPE_ONBOARD_CONTROLLER / MAV_AUTOPILOT_INVALID. It waits for the vehicle's
heartbeat, then runs one control step per ATTITUDE sample (see `link`), and sends
SET_ACTUATOR_CONTROL_TARGET to the vehicle. With no new telemetry for
--stale-timeout seconds it stops commanding and says so (the vehicle's own offboard-loss
failsafe takes over), and resumes when telemetry returns.

Applied command: the vehicle reports, before each ATTITUDE, the command that really
drove its motors over the period ending there (ACTUATOR_CONTROL_TARGET, matched to the
sample by `link.TelemetryAssembler.applied_norm`); the control step gets it as
`u_applied` (PWM = control * pwm_max), so the estimator's regressor sees the held
command after a lost one and the failsafe's after a gap. No matching report: None, the
step assumes its own last command.

Re-initialisation: after stale telemetry, or a gap longer than link.MAX_SAMPLE_GAP_S,
the controller state starts again from the first new sample with
`control.initial_state(..., carry=<the state before the gap>, u_applied=<the reported
applied command, if matched>)`: the announced mass, the fault estimate and the detection
survive; filters, integrators and the gain in use start afresh, the motor-lag model from
what the motors are being driven with. A time line going back (a vehicle restart) starts
from scratch.

With --signing-key FILE (see `signing`) it signs everything it sends (a random link id
per process, timestamps from the wall clock) and drops every message from the link that
is unsigned, wrongly signed, replayed or too far in the future, counting them by kind
(/stats "signing_rejected"). SETUP_SIGNING is never acted on nor logged (it carries a key).

Rejections: the telemetry assembler's (by kind, bad data included), messages from other
sources (other system, other component) and signing's (by kind) are told in one stderr
status line at most every 10 s while there are new ones, and at exit
(`signing.StatusReporter`), with one /events record per group with new rejections;
/stats holds them at exit as "rejections" {group: {kind: n}}.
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

from companion.core.config import (ConfigError, DEFAULT_AIRFRAME, DEFAULT_CONTROLLER, load_airframe,
                     load_controller)
from companion.core.control import (CONTROLLERS, Setpoint, control_step, initial_state, make_params,
                      preload)
from companion.core.certificate import flight_check
from companion.link.telemetry import TelemetryAssembler, command_controls, sample_interval
from companion.logs.mcaplog import McapLog
from companion.core.mission import (load_mission, reference_at, rejoin_duration, rejoin_setpoint,
                      wrap_angle)
from companion.core.model import IPSI
from companion.link.signing import (SETUP_SIGNING_ID, StatusReporter, guard_connection, load_key,
                      new_link_id, summary)
from companion.link.framing import align_datagrams

COMPONENT_ID = 191          # MAV_COMP_ID_ONBOARD_COMPUTER
STATUS_CHECK_S = 0.25       # wall s between checks of the status line
PENDING_MAX = 64            # vehicle messages kept for logging until the next command
def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="lpvftc companion", description=__doc__.split("\n\n")[0])
    ap.add_argument("--connect", default="udpout:127.0.0.1:14540",
                    help="pymavlink connection string (udpout:, udpin:, tcp:, "
                         "serial device:baud such as /dev/ttyAMA0:921600)")
    ap.add_argument("--controller", default="lpv",
                    help=f"one of {', '.join(c for c in CONTROLLERS if c != 'oracle')}")
    ap.add_argument("--gains", type=Path, required=True, help="gain file (JSON)")
    ap.add_argument("--mission", type=Path, required=True,
                    help="TOML with [[waypoint]] tables (a scenario file works)")
    ap.add_argument("--payload-kg", type=float, default=0.0,
                    help="payload mounted at take-off, kg above the airframe mass")
    ap.add_argument("--airframe", type=Path, default=DEFAULT_AIRFRAME)
    ap.add_argument("--config", type=Path, default=DEFAULT_CONTROLLER)
    ap.add_argument("--control-hz", type=float, default=100.0,
                    help="nominal control rate (dt is taken from the telemetry timestamps)")
    ap.add_argument("--vehicle-system", type=int, default=1)
    ap.add_argument("--vehicle-component", type=int, default=1)
    ap.add_argument("--system", type=int, default=1, help="own MAVLink system id")
    ap.add_argument("--wait", type=float, default=30.0,
                    help="seconds to wait for the vehicle's heartbeat")
    ap.add_argument("--stale-timeout", type=float, default=0.3,
                    help="seconds without new telemetry before commanding stops")
    ap.add_argument("--log", type=Path, default=None, help="MCAP log file")
    ap.add_argument("--exit-on-complete", action="store_true",
                    help="exit when the vehicle says 'scenario complete' (SITL runs)")
    ap.add_argument("--max-runtime", type=float, default=0.0,
                    help="exit after this many wall seconds (0: run until stopped)")
    ap.add_argument("--signing-key", type=Path, default=None, metavar="FILE",
                    help="MAVLink 2 signing: 32 raw bytes or 64 hex characters, mode 600; "
                         "sign everything sent, drop unsigned or badly signed input")
    ap.add_argument("--force-gains", action="store_true",
                    help="fly a gain file whose certificate fails (see lpvftc verify) or "
                         "that was designed for another airframe; a warning is logged")
    return ap


def _estimate_record(out, t: float) -> dict:
    """The /estimate record of one step. The scheduled gain is not in it: it is
    sum_i mu_i K_i of the gain file named in /config (the baseline kinds: the gain at
    effectiveness 1 and the announced mass), and encoding its 64 numbers every step cost
    about as much as the control step itself."""
    return {"t_s": t, "x_hat": out.x_hat, "voltage_v": out.voltage_v, "eff_v": out.eff_v,
            "eff_v_outside": out.eff_v_outside, "l_hat": out.l_hat, "eff_used": out.eff_used,
            "mass_kg": out.mass_kg, "mass_source": out.mass_source,
            "mass_est_kg": out.mass_est_kg, "mu": out.mu, "sched_outside": out.sched_outside,
            "switch_factor": out.switch_factor, "detected": out.detected,
            "t_detect_s": out.t_detect, "saturated": out.saturated,
            "estimator_reset": out.estimator_reset}


def _msg_record(msg) -> dict:
    d = msg.to_dict()
    d.pop("mavpackettype", None)
    return {k: (v.decode(errors="replace") if isinstance(v, bytes) else v) for k, v in d.items()}


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    if args.controller == "oracle":
        raise ConfigError("--controller oracle needs the plant's truth: it runs in process "
                          "only (lpvftc scenario --transport inproc)")
    if args.controller not in CONTROLLERS:
        raise ConfigError(f"--controller: unknown controller '{args.controller}'")
    if not (0.0 <= args.payload_kg < 100.0):
        raise ConfigError(f"--payload-kg {args.payload_kg} is out of range [0, 100) kg")
    key = load_key(args.signing_key) if args.signing_key is not None else None
    af = load_airframe(args.airframe)
    ctrl = load_controller(args.config)
    gains, problems = flight_check(args.gains, af)
    if problems and not args.force_gains:
        raise ConfigError(f"{args.gains}: refused: {'; '.join(problems)} "
                          f"(--force-gains flies it anyway)")
    mission = load_mission(args.mission)
    dt_nom = 1.0 / args.control_hz
    params = make_params(args.controller, af, ctrl, gains, dt_nom,
                         af.airframe.mass_kg + args.payload_kg)
    preload()      # the solvers some steps need, imported now rather than mid-flight

    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil
    try:
        conn = mavutil.mavlink_connection(args.connect, source_system=args.system,
                                          source_component=COMPONENT_ID, dialect="common",
                                          autoreconnect=True)
    except Exception as exc:  # pymavlink raises plain OSError/serial errors
        print(f"lpvftc companion: cannot open {args.connect}: {exc}", file=sys.stderr)
        return 2
    guard = None
    if key is not None:
        try:
            guard = guard_connection(conn, key, new_link_id())
        except ConfigError:
            conn.close()
            raise
    framing = align_datagrams(conn)       # UDP: one datagram at a time (udpframing)
    mav = conn.mav
    log = McapLog(args.log) if args.log else None

    stop = {"now": False}

    def _stop(signum, frame):
        stop["now"] = True
    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)

    def say(text: str, t: float) -> None:
        print(f"lpvftc companion: {text}", file=sys.stderr)
        if log:
            log.log("/events", t, {"t_s": t, "kind": "status", "text": text})

    vehicle = (args.vehicle_system, args.vehicle_component)
    if log:
        # What replay needs to rebuild the same controller (lpvftc replay on this log).
        log.log("/config", 0.0, {"controller": args.controller, "gains": str(args.gains),
                                 "gains_hash": gains.config_hash, "payload_kg": args.payload_kg,
                                 "airframe": str(args.airframe), "config": str(args.config),
                                 "control_hz": args.control_hz,
                                 "vehicle": list(vehicle)})
    wall0 = time.monotonic()
    last_hb = -math.inf
    healthy = True
    state = None
    asm = TelemetryAssembler()
    last_t = math.nan
    last_rx_wall = time.monotonic()
    stale = False
    carry = None               # the state before a gap, for the re-initialisation
    rejoin = None              # (t0, duration, e0, de0, e_yaw0) after a re-init (mission.py)
    t_log = 0.0
    steps = 0
    reinits = 0
    applied_matched = 0
    other_sources = {"other system": 0, "other component": 0}
    seen_vehicle = False
    exit_code = 0
    setup_signing_refused = 0
    pwm_max = af.airframe.pwm_max
    reporter = StatusReporter(wall0)
    next_status_check = wall0

    # The vehicle's messages are logged after the command they lead to has been sent
    # (converting and writing them costs more than the step): same records, same order.
    pending: list = []

    def flush_pending() -> None:
        for topic, t_rec, m in pending:
            log.log(topic, t_rec, _msg_record(m))
        pending.clear()

    def rejections() -> dict:
        groups = {"telemetry": dict(asm.rejected), "other sources": dict(other_sources)}
        if framing is not None:
            groups["framing"] = dict(framing.counts)
        if guard is not None:
            groups["signing"] = dict(guard.counts)
        return groups

    def status(final: bool) -> None:
        now = time.monotonic()
        rep = reporter.flush(rejections(), now) if final else reporter.poll(rejections(), now)
        if rep is not None:
            print(f"lpvftc companion: {rep.line}", file=sys.stderr)
            if log:
                for group, text in rep.parts.items():
                    log.log("/events", t_log, {"t_s": t_log, "kind": group, "text": text})

    if guard is not None:
        say(f"signing on: link id {guard.link_id}", t_log)
    if problems:
        say(f"WARNING: flying {args.gains} although {'; '.join(problems)} (--force-gains)",
            t_log)
    try:
        while not stop["now"]:
            now = time.monotonic()
            if args.max_runtime and now - wall0 > args.max_runtime:
                break
            if now - last_hb >= 1.0:
                mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                                   mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                   mavutil.mavlink.MAV_STATE_ACTIVE if healthy
                                   else mavutil.mavlink.MAV_STATE_CRITICAL)
                last_hb = now
            if not seen_vehicle and now - wall0 > args.wait:
                say(f"no heartbeat from vehicle {vehicle[0]}/{vehicle[1]} within {args.wait:g} s",
                    t_log)
                exit_code = 1
                break
            if now >= next_status_check:
                next_status_check = now + STATUS_CHECK_S
                if reporter.due(now):
                    status(final=False)
            msg = conn.recv_match(blocking=True, timeout=0.02)
            if msg is not None and guard is not None and guard.screen(msg):
                msg = None     # counted in guard.counts; as good as nothing received
            # Stale is judged on samples, not on datagrams: a flood of junk or of other
            # sources' messages must not hide that the vehicle's telemetry stopped.
            if seen_vehicle and not stale and time.monotonic() - last_rx_wall > args.stale_timeout:
                stale, healthy = True, False
                say(f"telemetry stale (none for {args.stale_timeout:g} s): not commanding",
                    t_log)
            if msg is None:
                continue
            mtype = msg.get_type()
            if msg.get_msgId() == SETUP_SIGNING_ID:
                setup_signing_refused += 1     # never acted on, never logged (a key)
                continue
            if mtype == "BAD_DATA":
                asm.rejected["bad data"] = asm.rejected.get("bad data", 0) + 1
                continue
            if (msg.get_srcSystem(), msg.get_srcComponent()) != vehicle:
                other_sources["other system" if msg.get_srcSystem() != vehicle[0]
                              else "other component"] += 1
                continue
            if not seen_vehicle and mtype == "HEARTBEAT":
                seen_vehicle = True
                say(f"vehicle {vehicle[0]}/{vehicle[1]} found", t_log)
            if log:
                # Logged after the command of the step goes out (see below), in order;
                # a full queue is written before this message joins it, so that an
                # ATTITUDE is always still queued when its step's events (a "reinit")
                # are logged: they precede it in the log, where replay looks for them.
                if len(pending) >= PENDING_MAX:
                    flush_pending()
                pending.append((f"/mavlink/{mtype}", t_log, msg))
            if mtype == "STATUSTEXT":
                text = msg.text.decode(errors="replace") if isinstance(msg.text, bytes) else msg.text
                if args.exit_on_complete and "scenario complete" in text:
                    break
                continue
            meas = asm.on_message(mtype, msg)
            if meas is None:
                continue
            last_rx_wall = time.monotonic()
            t = meas.t_s
            t_log = t
            # The command that drove the motors over the period ending at this sample,
            # as the vehicle reports it (None: not reported in time, assume our own).
            applied = asm.applied_norm
            u_applied = None if applied is None else [v * pwm_max for v in applied]
            if applied is not None:
                applied_matched += 1
            resumed = stale
            if stale:
                stale, healthy = False, True
                say("telemetry resumed: controller state re-initialised", t)
            dt = sample_interval(t, last_t)
            if state is not None and (dt is None or resumed):
                # A gap or a stale link: start again, keeping what still holds; time
                # going back (the vehicle restarted): from scratch.
                carry, state = (state if t > last_t else None), None
                if carry is None:
                    rejoin = None
            if state is None:
                if carry is not None:
                    reinits += 1
                    if log:
                        log.log("/events", t, {
                            "t_s": t, "kind": "reinit",
                            "text": "controller state re-initialised, keeping the announced "
                                    f"mass {carry.mass_announced:.3f} kg and the fault estimate; "
                                    "lag model from the "
                                    + ("reported applied command" if u_applied is not None
                                       else "hover trim (no applied command reported)")})
                    # Rejoin the mission from where the vehicle is: the failsafe
                    # let it drift, and a step in the tracking error with the
                    # integrators at zero saturates the motors.
                    x0 = meas.x
                    p0 = np.array([x0[0], x0[2], x0[4]], dtype=float)
                    v0 = np.nan_to_num(np.array([x0[1], x0[3], x0[5]], dtype=float))
                    if np.all(np.isfinite(p0)) and math.isfinite(x0[IPSI]):
                        r_pos, r_vel, r_yaw = reference_at(mission, t)
                        dur = rejoin_duration(p0, v0, r_pos, r_vel)
                        rejoin = (t, dur, p0 - r_pos, v0 - r_vel, wrap_angle(x0[IPSI] - r_yaw))
                        say(f"rejoining the mission from {np.round(p0, 2).tolist()} m, "
                            f"{np.round(v0, 2).tolist()} m/s over {dur:.1f} s", t)
                    else:
                        rejoin = None
                state = initial_state(params, meas, carry=carry, u_applied=u_applied)
                carry = None
                dt = dt_nom
            last_t = t
            pos, vel, yaw = reference_at(mission, t)
            if rejoin is not None:
                if t >= rejoin[0] + rejoin[1]:
                    rejoin = None
                else:
                    pos, vel, yaw = rejoin_setpoint((pos, vel, yaw), rejoin, t)
            out, state = control_step(state, meas, Setpoint(pos, vel, yaw), params, dt,
                                      u_applied=u_applied)
            controls = command_controls(out.u_pwm, af.airframe.pwm_max)
            time_usec = int(round(t * 1000.0)) * 1000
            mav.set_actuator_control_target_send(time_usec, 0, vehicle[0], vehicle[1], controls)
            steps += 1
            if log:
                flush_pending()
                log.log("/estimate", t, _estimate_record(out, t))
                log.log("/command", t, {"t_s": t, "time_usec": time_usec, "u_pwm": out.u_pwm,
                                        "controls": controls[:4],
                                        "u_applied": ([math.nan] * 4 if u_applied is None
                                                      else u_applied), "ref_pos_m": pos,
                                        "ref_yaw_rad": yaw})
                if out.estimator_reset:
                    log.log("/events", t, {"t_s": t, "kind": "estimator_reset",
                                           "text": out.estimator_reset})
    finally:
        status(final=True)
        if log:
            flush_pending()
            stats = {"steps": steps, "received": asm.counts, "rejected": asm.rejected,
                     "other_sources": sum(other_sources.values()),
                     "rejections": rejections(), "reinits": reinits,
                     "timeline_resets": asm.timeline_resets,
                     "applied_matched": applied_matched, "applied_late": asm.applied_late}
            if setup_signing_refused:
                stats["setup_signing_refused"] = setup_signing_refused
            if guard is not None:
                stats.update(signing_link_id=guard.link_id,
                             signing_rejected=dict(guard.counts))
            log.log("/stats", t_log, stats)
            log.close()
        conn.close()
    signed = (f", signing rejected {guard.total()} ({summary(guard.counts)})"
              if guard is not None else "")
    print(f"lpvftc companion: {steps} steps, rejected {sum(asm.rejected.values())}, "
          f"other sources {sum(other_sources.values())}{signed}", file=sys.stderr)
    return exit_code

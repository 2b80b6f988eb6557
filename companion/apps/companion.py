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

Re-initialisation (`core.reinit`, the rule replay follows too): after stale telemetry,
or a gap longer than link.MAX_SAMPLE_GAP_S, the controller state starts again from the
first new sample with `control.initial_state(..., carry=<the state before the gap>,
u_applied=<the reported applied command, if matched>)`: the announced mass, the fault
estimate and the detection survive; filters, integrators and the gain in use start
afresh, the motor-lag model from what the motors are being driven with. A time line
going back (a vehicle restart) starts from scratch. The mission is then rejoined from
where the vehicle is (`mission.rejoin_setpoint`).

Units of the shell: `_setup` (arguments, files, the controller's parameters), `_open`
(the link), `_Session.run` (the loop), `_Session._receive` (one message),
`_Session._sample` (one step's I/O), `_Session.close` (shutdown: status, /stats).

With --signing-key FILE (see `signing`) it signs everything it sends and drops every
message from the link that fails the guard, counted by kind (/stats "signing_rejected").
SETUP_SIGNING is never acted on nor logged (it carries a key). Rejections (the telemetry
assembler's, other sources', framing's, signing's) are told as the vehicle tells its
own (`signing.StatusReporter`: stderr, /events, /stats "rejections").
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np

from companion.core.config import (ConfigError, DEFAULT_AIRFRAME, DEFAULT_CONTROLLER, load_airframe,
                     load_controller)
from companion.core.angles import wrap_pi
from companion.core.clock import ClockWatch, watch
from companion.core.control import Setpoint, announcement, control_step, make_params, preload
from companion.core.controllers import LINK_CONTROLLERS, controller_spec
from companion.core.certificate import flight_check
from companion.core.reinit import regressor_input, reported, start_step
from companion.link.telemetry import TelemetryAssembler, command_controls, sample_interval
from companion.logs.mcaplog import McapLog
from companion.core.mission import load_mission, reference_at, rejoin_duration, rejoin_setpoint
from companion.core.model import IPSI
from companion.link.signing import (SETUP_SIGNING_ID, StatusReporter, add_key_option,
                                    guard_connection, load_key_option, new_link_id, summary)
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
                    help=f"one of {', '.join(LINK_CONTROLLERS)}")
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
    add_key_option(ap)
    ap.add_argument("--clock-rate", type=float, default=0.0, metavar="R",
                    help="the rate the vehicle's clock runs at against this computer's: 1 "
                         "for a real autopilot, S for lpvftc sitl --speed S; samples whose "
                         "intervals disagree with their arrival beyond --clock-tolerance "
                         "are said and integrated over the arrival clock (0: no check, as "
                         "for a lockstep simulator; default 0)")
    ap.add_argument("--clock-tolerance", type=float, default=0.1, metavar="FRACTION",
                    help="relative disagreement of the clock rates tolerated over 1 s of "
                         "samples (default 0.1)")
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


class _Setup:
    """What the companion flies with, from the command line and its files."""

    def __init__(self, args):
        try:
            spec = controller_spec(args.controller)
        except ValueError as exc:
            raise ConfigError(f"--controller: {exc}") from None
        if spec.reads_truth:
            raise ConfigError(f"--controller {spec.name} needs the plant's truth: it runs in "
                              "process only (lpvftc scenario --transport inproc)")
        if not (0.0 <= args.clock_rate <= 1000.0):
            raise ConfigError(f"--clock-rate {args.clock_rate} is out of range [0, 1000]")
        if not (0.0 < args.clock_tolerance < 1.0):
            raise ConfigError(f"--clock-tolerance {args.clock_tolerance} is out of range (0, 1)")
        self.clock_rate = args.clock_rate if args.clock_rate > 0.0 else None
        if not (0.0 <= args.payload_kg < 100.0):
            raise ConfigError(f"--payload-kg {args.payload_kg} is out of range [0, 100) kg")
        self.key = load_key_option(args.signing_key)
        self.af = load_airframe(args.airframe)
        ctrl = load_controller(args.config)
        self.gains, self.problems = flight_check(args.gains, self.af, args.force_gains)
        self.mission = load_mission(args.mission, self.af.limits)
        self.dt_nom = 1.0 / args.control_hz
        self.params = make_params(args.controller, self.af, ctrl, self.gains, self.dt_nom,
                                  self.af.airframe.mass_kg + args.payload_kg)
        _, refused = announcement(self.params, math.nan, args.payload_kg)
        if refused:
            raise ConfigError(f"--payload-kg: {refused}")
        preload()      # the solvers some steps need, imported now rather than mid-flight


def _open(args, setup: _Setup):
    """(connection, signing guard or None, datagram framing or None); None when the
    connection cannot be opened (said on stderr)."""
    from pymavlink import mavutil
    try:
        conn = mavutil.mavlink_connection(args.connect, source_system=args.system,
                                          source_component=COMPONENT_ID, dialect="common",
                                          autoreconnect=True)
    except Exception as exc:  # pymavlink raises plain OSError/serial errors
        print(f"lpvftc companion: cannot open {args.connect}: {exc}", file=sys.stderr)
        return None
    guard = None
    if setup.key is not None:
        try:
            guard = guard_connection(conn, setup.key, new_link_id())
        except ConfigError:
            conn.close()
            raise
    return conn, guard, align_datagrams(conn)   # UDP: one datagram at a time (framing)


class _Session:
    """The companion's loop over one link: its state between messages and its counts."""

    def __init__(self, args, setup: _Setup, link, log):
        from pymavlink import mavutil
        self.ml = mavutil.mavlink
        self.args, self.setup, self.log = args, setup, log
        self.conn, self.guard, self.framing = link
        self.mav = self.conn.mav
        self.vehicle = (args.vehicle_system, args.vehicle_component)
        self.pwm_max = setup.af.airframe.pwm_max
        self.stop = False
        self.wall0 = time.monotonic()
        self.last_hb = -math.inf
        self.healthy = True
        self.state = None
        self.asm = TelemetryAssembler()
        self.last_t = math.nan
        self.mission_dt = 0.0        # mission time = vehicle time + mission_dt (new time lines)
        self.last_rx_wall = time.monotonic()
        self.last_sample_wall = math.nan   # arrival of the last sample stepped (clock.py)
        self.clock = ClockWatch()
        self.stale = False
        self.rejoin = None         # (t0, duration, e0, de0, e_yaw0) after a re-init (mission.py)
        self.t_log = 0.0
        self.steps = self.reinits = self.applied_matched = self.gated = 0
        self.dropped_old = 0         # samples superseded unanswered (_newest)
        self.other_sources = {"other system": 0, "other component": 0}
        self.seen_vehicle = False
        self.exit_code = 0
        self.setup_signing_refused = 0
        self.reporter = StatusReporter(self.wall0)
        self.next_status_check = self.wall0
        # The vehicle's messages are logged after the command they lead to has been
        # sent (converting and writing them costs more than the step): same records,
        # same order.
        self.pending: list = []

    def say(self, text: str, t: float) -> None:
        print(f"lpvftc companion: {text}", file=sys.stderr)
        if self.log:
            self.log.log("/events", t, {"t_s": t, "kind": "status", "text": text})

    def flush_pending(self) -> None:
        for topic, t_rec, m in self.pending:
            self.log.log(topic, t_rec, _msg_record(m))
        self.pending.clear()

    def rejections(self) -> dict:
        groups = {"telemetry": dict(self.asm.rejected),
                  "other sources": dict(self.other_sources)}
        if self.framing is not None:
            groups["framing"] = dict(self.framing.counts)
        if self.guard is not None:
            groups["signing"] = dict(self.guard.counts)
        return groups

    def status(self, final: bool) -> None:
        def event(group, text):
            if self.log:
                self.log.log("/events", self.t_log, {"t_s": self.t_log, "kind": group,
                                                     "text": text})
        self.reporter.tell(self.rejections, time.monotonic(), final, "lpvftc companion", event)

    def start(self) -> None:
        """The first records: /config (what replay needs to rebuild the same
        controller), signing and a forced gain file said."""
        args, setup = self.args, self.setup
        if self.log:
            self.log.log("/config", 0.0, {
                "controller": args.controller, "gains": str(args.gains),
                "gains_hash": setup.gains.config_hash, "payload_kg": args.payload_kg,
                "airframe": str(args.airframe), "config": str(args.config),
                "control_hz": args.control_hz, "vehicle": list(self.vehicle)})
        if self.guard is not None:
            self.say(f"signing on: link id {self.guard.link_id}", self.t_log)
        if setup.problems:
            self.say(f"WARNING: flying {args.gains} although {'; '.join(setup.problems)} "
                     "(--force-gains)", self.t_log)

    def _tick(self, now: float) -> bool:
        """The loop's timed duties before each receive; False: stop."""
        args = self.args
        if args.max_runtime and now - self.wall0 > args.max_runtime:
            return False
        if now - self.last_hb >= 1.0:
            ml = self.ml
            self.mav.heartbeat_send(ml.MAV_TYPE_ONBOARD_CONTROLLER, ml.MAV_AUTOPILOT_INVALID,
                                    0, 0, ml.MAV_STATE_ACTIVE if self.healthy
                                    else ml.MAV_STATE_CRITICAL)
            self.last_hb = now
        if not self.seen_vehicle and now - self.wall0 > args.wait:
            self.say(f"no heartbeat from vehicle {self.vehicle[0]}/{self.vehicle[1]} within "
                     f"{args.wait:g} s", self.t_log)
            self.exit_code = 1
            return False
        if now >= self.next_status_check:
            self.next_status_check = now + STATUS_CHECK_S
            self.status(final=False)
        return True

    def run(self) -> None:
        conn, guard = self.conn, self.guard
        while not self.stop:
            if not self._tick(time.monotonic()):
                break
            msg = conn.recv_match(blocking=True, timeout=0.02)
            if msg is not None and guard is not None and guard.screen(msg):
                msg = None     # counted in guard.counts; as good as nothing received
            # Stale is judged on samples, not on datagrams: a flood of junk or of other
            # sources' messages must not hide that the vehicle's telemetry stopped.
            if (self.seen_vehicle and not self.stale
                    and time.monotonic() - self.last_rx_wall > self.args.stale_timeout):
                self.stale, self.healthy = True, False
                self.say(f"telemetry stale (none for {self.args.stale_timeout:g} s): "
                         "not commanding", self.t_log)
            if msg is None:
                continue
            meas = self._receive(msg)
            if meas is not None and meas is not _STOP:
                meas = self._newest(meas)
            if meas is _STOP:
                break
            if meas is not None:
                self._sample(meas)

    def _newest(self, meas):
        """The newest sample already received: every message queued behind `meas` is
        taken in (logged, assembled), and a sample it completes replaces the older one,
        which is dropped unanswered (counted): after a stall the companion answers only
        the newest sample, never a burst of old ones. A payload announcement of a
        dropped sample moves on to the newest. _STOP if the vehicle said complete."""
        conn, guard = self.conn, self.guard
        while True:
            msg = conn.recv_match(blocking=False)
            if msg is None:
                return meas
            if guard is not None and guard.screen(msg):
                continue
            newer = self._receive(msg)
            if newer is _STOP:
                return _STOP
            if newer is not None:
                self.dropped_old += 1
                if math.isfinite(meas.payload_kg) and not math.isfinite(newer.payload_kg):
                    newer = dataclasses.replace(newer, payload_kg=meas.payload_kg)
                meas = newer

    def _receive(self, msg):
        """One message: filtered, counted, queued for the log; the Measurement it
        completes, None, or _STOP (the vehicle said the scenario is complete)."""
        mtype = msg.get_type()
        if msg.get_msgId() == SETUP_SIGNING_ID:
            self.setup_signing_refused += 1     # never acted on, never logged (a key)
            return None
        if mtype == "BAD_DATA":
            self.asm.rejected["bad data"] = self.asm.rejected.get("bad data", 0) + 1
            return None
        vehicle = self.vehicle
        if (msg.get_srcSystem(), msg.get_srcComponent()) != vehicle:
            self.other_sources["other system" if msg.get_srcSystem() != vehicle[0]
                               else "other component"] += 1
            return None
        if not self.seen_vehicle and mtype == "HEARTBEAT":
            self.seen_vehicle = True
            self.say(f"vehicle {vehicle[0]}/{vehicle[1]} found", self.t_log)
        if self.log:
            # Logged after the command of the step goes out (see _sample), in order; a
            # full queue is written before this message joins it, so that an ATTITUDE
            # is always still queued when its step's events (a "reinit") are logged:
            # they precede it in the log, where replay looks for them.
            if len(self.pending) >= PENDING_MAX:
                self.flush_pending()
            self.pending.append((f"/mavlink/{mtype}", self.t_log, msg))
        if mtype == "STATUSTEXT":
            text = msg.text.decode(errors="replace") if isinstance(msg.text, bytes) else msg.text
            if self.args.exit_on_complete and "scenario complete" in text:
                return _STOP
            return None
        return self.asm.on_message(mtype, msg)

    def _interval(self, t: float) -> float | None:
        """The sample's interval by the vehicle's clock, checked against the arrival
        clock when --clock-rate is given (companion.core.clock: said on a change)."""
        dt = sample_interval(t, self.last_t)
        now = self.last_rx_wall
        arrival = now - self.last_sample_wall
        self.last_sample_wall = now
        if dt is None or self.setup.clock_rate is None:
            return dt
        self.clock, dt, change = watch(self.clock, dt, arrival, self.setup.clock_rate,
                                       self.args.clock_tolerance)
        if change:
            self.say(change, t)
        return dt

    def _sample(self, meas) -> None:
        """One step's I/O: the re-initialisation rule, the step, the command sent, the
        step's records logged."""
        self.last_rx_wall = time.monotonic()
        t = meas.t_s
        self.t_log = t
        # The command that drove the motors over the period ending at this sample, as
        # the vehicle reports it (not reported in time: the step assumes its own).
        applied = reported(self.asm.applied_norm, self.pwm_max)
        if applied.reported:
            self.applied_matched += 1
        resumed = self.stale
        if self.stale:
            self.stale, self.healthy = False, True
            self.say("telemetry resumed: controller state re-initialised", t)
        before = self.state
        start = start_step(before, meas, self.last_t, self._interval(t),
                           self.setup.params, self.setup.dt_nom, resumed, applied)
        if start.new and before is not None and t <= self.last_t:
            self._new_time_line(t)
        mt = t + self.mission_dt            # mission time
        if start.new:
            if start.carried:
                self._reinit_events(meas, before, applied, mt)
            else:
                self.rejoin = None          # from scratch: nothing to rejoin
        self.last_t = t
        pos, vel, yaw = reference_at(self.setup.mission, mt)
        if self.rejoin is not None:
            if mt >= self.rejoin[0] + self.rejoin[1]:
                self.rejoin = None
            else:
                pos, vel, yaw = rejoin_setpoint((pos, vel, yaw), self.rejoin, mt)
        u_applied = regressor_input(applied)
        out, self.state = control_step(start.state, meas, Setpoint(pos, vel, yaw),
                                       self.setup.params, start.dt_s, u_applied=u_applied)
        controls = command_controls(out.u_pwm, self.pwm_max)
        time_usec = int(round(t * 1000.0)) * 1000
        self.mav.set_actuator_control_target_send(time_usec, 0, self.vehicle[0],
                                                  self.vehicle[1], controls)
        self.steps += 1
        log = self.log
        if log:
            self.flush_pending()
            log.log("/estimate", t, _estimate_record(out, t))
            log.log("/command", t, {"t_s": t, "time_usec": time_usec, "u_pwm": out.u_pwm,
                                    "controls": controls[:4],
                                    "u_applied": ([math.nan] * 4 if u_applied is None
                                                  else u_applied), "ref_pos_m": pos,
                                    "ref_yaw_rad": yaw})
            if out.estimator_reset:
                log.log("/events", t, {"t_s": t, "kind": "estimator_reset",
                                       "text": out.estimator_reset})
            if out.gated_fields:
                log.log("/events", t, {"t_s": t, "kind": "innovation_gate",
                                       "text": f"{out.gated_fields} measured field(s) "
                                               "refused by the innovation gate"})
        self.gated += out.gated_fields
        if out.announcement_refused:
            self.say(out.announcement_refused, t)

    def _new_time_line(self, t: float) -> None:
        """The vehicle's clock went back (a wrap of time_boot_ms, a reset): the mission
        clock goes on from where it was, one period later, never from its t = 0."""
        mt = self.last_t + self.mission_dt + self.setup.dt_nom
        self.mission_dt = mt - t
        self.say(f"vehicle clock went back ({self.last_t:.3f} s -> {t:.3f} s): a new time "
                 f"line, the mission goes on at {mt:.3f} s", t)

    def _reinit_events(self, meas, carry, applied, mt: float) -> None:
        """A re-initialisation that kept the state before it (`carry`): counted, logged
        ("reinit", which replay follows) and the mission rejoined, at mission time mt,
        from where the vehicle is: the failsafe let it drift, and a step in the tracking
        error with the integrators at zero saturates the motors."""
        t = meas.t_s
        self.reinits += 1
        if self.log:
            self.log.log("/events", t, {
                "t_s": t, "kind": "reinit",
                "text": "controller state re-initialised, keeping the announced "
                        f"mass {carry.mass_announced:.3f} kg and the fault estimate; "
                        "lag model from the "
                        + ("reported applied command" if applied.reported
                           else "hover trim (no applied command reported)")})
        x0 = meas.x
        p0 = np.array([x0[0], x0[2], x0[4]], dtype=float)
        v0 = np.nan_to_num(np.array([x0[1], x0[3], x0[5]], dtype=float))
        if np.all(np.isfinite(p0)) and math.isfinite(x0[IPSI]):
            r_pos, r_vel, r_yaw = reference_at(self.setup.mission, mt)
            dur = rejoin_duration(p0, v0, r_pos, r_vel)
            self.rejoin = (mt, dur, p0 - r_pos, v0 - r_vel, wrap_pi(x0[IPSI] - r_yaw))
            self.say(f"rejoining the mission from {np.round(p0, 2).tolist()} m, "
                     f"{np.round(v0, 2).tolist()} m/s over {dur:.1f} s", t)
        else:
            self.rejoin = None

    def close(self) -> None:
        """Shutdown: the last status line, /stats, the log and the link closed."""
        self.status(final=True)
        log, guard, asm = self.log, self.guard, self.asm
        if log:
            self.flush_pending()
            stats = {"steps": self.steps, "gated": self.gated,
                     "dropped_old_samples": self.dropped_old, "received": asm.counts,
                     "rejected": asm.rejected,
                     "other_sources": sum(self.other_sources.values()),
                     "rejections": self.rejections(), "reinits": self.reinits,
                     "clock_disagreements": self.clock.episodes,
                     "positions_reordered": asm.positions_reordered,
                     "timeline_resets": asm.timeline_resets,
                     "applied_matched": self.applied_matched,
                     "applied_late": asm.applied_late}
            if self.setup_signing_refused:
                stats["setup_signing_refused"] = self.setup_signing_refused
            if guard is not None:
                stats.update(signing_link_id=guard.link_id,
                             signing_rejected=dict(guard.counts))
            log.log("/stats", self.t_log, stats)
            log.close()
        self.conn.close()

    def final_line(self) -> str:
        guard = self.guard
        signed = (f", signing rejected {guard.total()} ({summary(guard.counts)})"
                  if guard is not None else "")
        return (f"lpvftc companion: {self.steps} steps, rejected "
                f"{sum(self.asm.rejected.values())}, other sources "
                f"{sum(self.other_sources.values())}{signed}, old samples dropped "
                f"{self.dropped_old}, fields gated {self.gated}")


_STOP = object()      # _Session._receive: the vehicle said the scenario is complete


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    setup = _Setup(args)
    os.environ.setdefault("MAVLINK20", "1")
    link = _open(args, setup)
    if link is None:
        return 2
    session = _Session(args, setup, link, McapLog(args.log) if args.log else None)

    def _stop(signum, frame):
        session.stop = True
    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    session.start()
    try:
        session.run()
    finally:
        session.close()
    print(session.final_line(), file=sys.stderr)
    return session.exit_code

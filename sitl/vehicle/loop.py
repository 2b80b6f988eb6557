"""The vehicle's clock and loop: `Vehicle`, one instance per run.

Each control period k (t_k = k / control_hz): the period begun on the vehicle that
flies (sitl.sim.flight.Flight, the in-process runner's object: its mismatch, pack,
actuation delay and failure judge; the truth at t_k, the pack's loaded voltage), the
sensing step (sitl.sim.sensing.sense: the plant measured with the seeded Generator),
the telemetry of step k sent (telemetry.TelemetrySender), the records of step k - 1
logged, then the period flown: in lockstep waiting for the command answering step k
(`_period_lockstep`, or one period of wall time per step in a blackout), in real time
one period of wall time per step with each command taking effect at the physics
substep it arrives in (`_period_realtime`); the plant integrates the command of the
period (commands.CommandLaw._update_failsafe decides it) through the flight's
actuation delay, and the flight judges the period (its first failure: one /events
record of kind "failure"). The MCAP log gets /truth, /measurement, /applied, /events
and /stats (log time = sim time).
"""
from __future__ import annotations

import signal
import time
from collections import Counter

import numpy as np
from pymavlink import mavutil

from companion.core.config import N_MOTORS, N_STATES
from companion.link.signing import StatusReporter, guard_connection, new_link_id
from companion.logs.mcaplog import McapLog
from sitl.sim import plant
from sitl.sim.flight import Flight
from sitl.sim.scenario_config import events, reference_at
from sitl.sim.sensing import sense

from .commands import REJECT_REASONS, CommandLaw, in_blackout
from .link import POLL_MAX_S, LinkIO
from .options import Options
from .telemetry import TelemetrySender, applied_report, step_time_s, telemetry, time_boot_ms

COMPANION_LOST_WALL_S = 5.0       # lockstep: no message at all this long -> do not wait
RESYNC_BEHIND_S = 0.25            # real time: this far behind schedule -> restart clock
STATUS_COMPLETE = "scenario complete"


class _Stop:
    """SIGINT / SIGTERM set a flag; the loop checks it at least every POLL_MAX_S."""

    def __init__(self):
        self.flag = False
        self._old = {}

    def install(self):
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._old[sig] = signal.signal(sig, self._handler)
            except ValueError:      # not the main thread: leave signals alone
                pass

    def restore(self):
        for sig, old in self._old.items():
            signal.signal(sig, old)

    def _handler(self, signum, frame):
        self.flag = True



class Vehicle(TelemetrySender, LinkIO, CommandLaw):
    """The process loop around the pure core: one instance per run. Its parts: sending
    (telemetry.TelemetrySender), receiving (link.LinkIO), commands and modes
    (commands.CommandLaw); here the state, the clock, the periods and the log."""

    def __init__(self, opt: Options, companion, gcs, log: McapLog | None, stop: _Stop):
        self.opt = opt
        self.sc = opt.sc
        self.af = opt.af.airframe                 # the nominal airframe (its fallback law)
        self.links = [("companion", companion)] + ([("gcs", gcs)] if gcs is not None else [])
        self.log = log
        self.stop = stop
        self.rng = np.random.default_rng(opt.seed)
        self.hz = self.sc.control_hz
        self.dt = 1.0 / self.hz
        self.n_sub = self.sc.n_sub
        self.noise_std = np.asarray(self.sc.noise.std, dtype=float)
        self.measured_idx = list(self.sc.noise.measured_idx)
        # The vehicle that flies (its mismatch, pack, actuation delay and failure judge):
        # the same object as the in-process runner's (sitl.sim.flight).
        self.flight = Flight(self.sc, opt.af, opt.seed)
        # Before the first command the vehicle holds its hover trim (zero on the ground).
        self.cmd = self.flight.u_initial.copy()
        self.applied = self.cmd.copy()
        self.applied_source = "hold"              # or companion, stabilise, failsafe
        self.segments: list = []                  # this period: (substeps, pwm, source)
        self.blacked = False                      # the companion link is dead this step
        self.blackout_wall0 = 0.0                 # lockstep: wall time and step at the
        self.blackout_start_k = 0                 # current blackout's first step, and
        self.blackout_last_k = -2                 # the last blacked-out step
        self.t_last_cmd: float | None = None     # sim time of the last valid command
        self.failsafe = False
        self.disarmed = False
        self.fs_collective = 0.0
        self.hold_z: float | None = None          # altitude kept while stabilising
        self.fs_z0 = 0.0
        self.fs_t0 = 0.0
        self.k = 0
        self.t = 0.0
        self.tick_wall = time.monotonic()
        self.companion_seen = False
        self.last_companion_rx = time.monotonic()
        self.expect_usec: int | None = None       # lockstep: time_usec being waited for
        self.step_cmd = None                      # lockstep: this step's command
        self.arrivals: list = []                  # real time: (wall s, pwm) accepted
        self.last_cmd_usec = -1                   # real time: the newest command's time_usec
        self.event_i = 0
        self.events = list(events(self.sc))
        self.rejected = Counter({r: 0 for r in REJECT_REASONS})
        self.ignored: Counter = Counter()
        self.gcs_ignored: Counter = Counter()
        self.count = Counter({k: 0 for k in (
            "steps", "commands_accepted", "commands_stale", "commands_future",
            "commands_reordered",
            "commands_while_disarmed", "lockstep_timeouts", "timesync_answered",
            "heartbeats_received", "failsafe_entries", "overruns", "impacts",
            "setup_signing_refused", "blackout_steps", "blackout_dropped")})
        self.bad_data: Counter = Counter()        # undecodable input, per link
        # Signing: one guard per link, one link id for the process.
        self.guards: dict = {}
        if opt.signing_key is not None:
            link_id = new_link_id()
            self.guards = {name: guard_connection(link, opt.signing_key, link_id)
                           for name, link in self.links}
        self.reporter = StatusReporter(time.monotonic())
        self.next_status_check = 0.0

    @property
    def s(self) -> np.ndarray:
        """The plant state (16,), the flight's."""
        return self.flight.s

    @s.setter
    def s(self, value) -> None:
        self.flight.s = value

    @property
    def truth(self) -> plant.Truth:
        """The truth of the present period (the flight's)."""
        return self.flight.truth

    # ------------------------------------------------------------------ logging

    def _log(self, topic: str, t_s: float, msg: dict) -> None:
        if self.log is not None:
            self.log.log(topic, t_s, msg)

    def _event(self, t_s: float, kind: str, text: str) -> None:
        self._log("/events", t_s, {"t_s": t_s, "kind": kind, "text": text})

    def _scenario_events(self, t: float) -> None:
        while self.event_i < len(self.events) and self.events[self.event_i][0] <= t + 1e-12:
            t_s, kind, text = self.events[self.event_i]
            self._event(t_s, kind, text)
            self.event_i += 1

    def _integrate(self, n: int) -> None:
        """Advance the plant by n physics substeps with the applied command."""
        if n <= 0:
            return
        self.segments.append((n, self.applied, self.applied_source))
        if self.disarmed:
            return
        f = self.flight
        f.push(self.t + f.done * self.dt / self.n_sub, self.applied)
        f.integrate(n)

    # ------------------------------------------------------------------ periods

    def _begin_period(self) -> None:
        """A new period: nothing integrated yet; a command of an earlier period that
        keeps driving the motors is now held."""
        self.segments = []
        if self.applied_source == "companion":
            self.applied_source = "hold"

    def _poll_until(self, deadline: float, done=lambda: False) -> None:
        """Serve the links until the wall-clock deadline, done() or a signal."""
        while not done() and not self.stop.flag:
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                return
            self.poll(min(remaining, POLL_MAX_S))

    def _period_blackout_lockstep(self) -> None:
        """Lockstep, companion link dead: one period of wall time per step (no command
        can come), serving the GCS link meanwhile."""
        if self.blackout_last_k != self.k - 1:
            self.blackout_wall0 = time.monotonic()
            self.blackout_start_k = self.k
        self.blackout_last_k = self.k
        self._poll_until(self.blackout_wall0 + (self.k - self.blackout_start_k + 1) * self.dt)
        self._update_failsafe(self.t)
        self._integrate(self.n_sub)

    def _period_lockstep(self) -> None:
        if self.blacked:
            self._period_blackout_lockstep()
            return
        self.expect_usec = time_boot_ms(self.t) * 1000
        self.step_cmd = None
        now = time.monotonic()
        lost = now - self.last_companion_rx > COMPANION_LOST_WALL_S
        self._poll_until(now + (0.0 if lost else self.opt.lockstep_timeout_s),
                         lambda: self.step_cmd is not None)
        if lost:
            self.poll(0.0)
        self.expect_usec = None
        if self.step_cmd is not None:
            self._valid_command(self.step_cmd, self.t)
        else:
            self.count["lockstep_timeouts"] += 1
        self._update_failsafe(self.t)
        self._integrate(self.n_sub)

    def _period_realtime(self, start_wall: float) -> float:
        """One period in real time; returns the (possibly re-synchronised) start."""
        period_wall = self.dt / self.opt.speed
        tick = start_wall + self.k * period_wall
        deadline = tick + period_wall
        self.tick_wall = tick
        self._update_failsafe(self.t)
        done = 0
        while not self.stop.flag:
            now = time.monotonic()
            if now >= deadline:
                break
            self.poll(min(deadline - now, POLL_MAX_S))
            for wall, pwm in self.arrivals:
                j = min(max(int((wall - tick) / period_wall * self.n_sub), done), self.n_sub)
                self._integrate(j - done)
                done = j
                self._valid_command(pwm, self.t + j * self.dt / self.n_sub)
            self.arrivals.clear()
        self._integrate(self.n_sub - done)
        behind = time.monotonic() - deadline
        if behind > RESYNC_BEHIND_S:
            self.count["overruns"] += 1
            return time.monotonic() - (self.k + 1) * period_wall
        return start_wall

    # ------------------------------------------------------------------ run

    def wait_companion(self) -> bool:
        """Lockstep: wait for the companion's HEARTBEAT, sending ours at 1 Hz (wall)."""
        end = time.monotonic() + self.opt.wait_companion_s
        next_hb = 0.0
        while not self.companion_seen and not self.stop.flag:
            now = time.monotonic()
            if now >= end:
                return False
            if now >= next_hb:
                # Also on the companion link: with --listen udpout the companion learns
                # the vehicle's address from this heartbeat.
                self.heartbeat()
                next_hb = now + 1.0
            self.poll(min(end - now, next_hb - now, POLL_MAX_S))
        return True

    def run(self) -> dict:
        """Fly until the duration (or a signal); returns the /stats record."""
        n = int(round(self.opt.duration_s * self.hz)) + 1
        wall0 = time.monotonic()
        start_wall = wall0
        self.last_companion_rx = wall0
        step_records: list = []
        for k in range(n):
            if self.stop.flag:
                break
            self.k, self.t = k, step_time_s(k, self.hz)
            self.flight.begin_period(self.t)
            y, v_meas = sense(self.s, self.flight.voltage_v, self.rng, self.noise_std,
                              self.measured_idx)
            self._scenario_events(self.t)
            self.tick_wall = time.monotonic()
            u_pwm, controls, source = applied_report(self.segments, self.applied,
                                                     self.applied_source, self.af.pwm_max)
            self.blacked = in_blackout(self.t, self.opt.link_blackouts)
            if self.blacked:
                self.count["blackout_steps"] += 1
            tel = telemetry(y, v_meas, k, self.sc, self.af.mass_kg)
            self.send_telemetry(tel, controls)
            # The last step's records are written now, while the companion computes
            # (off the lockstep's critical path), in the same order as before.
            for topic, rec in step_records:
                self._log(topic, rec["t_s"], rec)
            self._log("/applied", self.t, {"t_s": self.t, "u_pwm": u_pwm,
                                           "controls": controls[:N_MOTORS], "source": source})
            self._begin_period()
            s_before = self.s
            if self.opt.lockstep:
                self._period_lockstep()
            else:
                start_wall = self._period_realtime(start_wall)
            if plant.impact(s_before, self.s):
                self.count["impacts"] += 1
                self._event(self.t, "impact", "hard touchdown")
            self._judge()
            step_records = self._step_records(s_before, y, v_meas, tel.payloads)
            self.count["steps"] += 1
        for topic, rec in step_records:
            self._log(topic, rec["t_s"], rec)
        self.blacked = False                      # the end is told on every link
        completed = self.count["steps"] == n
        if completed:
            for i in range(3):
                self.statustext(mavutil.mavlink.MAV_SEVERITY_INFO, STATUS_COMPLETE)
                if i < 2:
                    time.sleep(0.005)
        wall = time.monotonic() - wall0
        return self._finish(wall, completed)

    def _judge(self) -> None:
        """The failure judge on the period just flown; the first failure is logged as an
        /events record of kind "failure" (its time the end of the period), once."""
        had = self.flight.failure
        name = self.flight.end_period(reference_at(self.sc, self.t)[0])
        if name and not had:
            self._event(self.flight.t_fail_s, "failure", name)

    def _step_records(self, s_k, y, v_meas, payloads=()) -> list:
        """The /truth and /measurement records of the step just flown, as (topic, record),
        built now (every array in them is a fresh one: nothing changes them later)."""
        if self.log is None:
            return []
        pos_ref, _, yaw_ref = reference_at(self.sc, self.t)
        return [
            ("/truth", {
                "t_s": self.t, "x_paper": s_k[:N_STATES], "fault": self.truth.fault,
                "mass_kg": self.truth.mass_kg, "voltage_v": self.truth.voltage_v,
                "pwm": self.applied, "failsafe": bool(self.failsafe),
                "armed": not self.disarmed, "ref_pos_m": pos_ref,
                "ref_yaw_rad": float(yaw_ref)}),
            # What went on the wire this step: the noisy state, the pack voltage and the
            # payload announcements (NAMED_VALUE_FLOAT payload_kg values, kg).
            ("/measurement", {"t_s": self.t, "x_paper_noisy": y, "voltage_v": float(v_meas),
                              "payload_kg": [float(v) for _, v in payloads]})]

    def _finish(self, wall_s: float, completed: bool) -> dict:
        n_rej = sum(self.rejected.values())
        summary = ", ".join(f"{r} {c}" for r, c in self.rejected.items() if c) or "none"
        self._event(self.t, "commands", f"rejected {n_rej} commands: {summary}")
        stats = {"t_s": self.t, "completed": completed, **dict(self.count),
                 "commands_rejected": dict(self.rejected),
                 "ignored": dict(self.ignored), "gcs_ignored": dict(self.gcs_ignored),
                 "wall_s": wall_s,
                 "steps_per_wall_s": self.count["steps"] / wall_s if wall_s > 0 else 0.0}
        self._report_status(final=True)
        stats["rejections"] = self.rejections()
        stats["bad_data"] = dict(self.bad_data)
        if self.guards:
            stats["signing_link_id"] = self.guards["companion"].link_id
            stats["signing_rejected"] = dict(self.guards["companion"].counts)
            if "gcs" in self.guards:
                stats["gcs_signing_rejected"] = dict(self.guards["gcs"].counts)
        self._log("/stats", self.t, stats)
        return stats


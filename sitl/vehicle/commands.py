"""Command intake and the vehicle's own law when commands stop.

Pure part: `parse_command` validates a SET_ACTUATOR_CONTROL_TARGET (REJECT_REASONS),
`fallback_pwm` is the autopilot's fallback controller (`FALLBACK` descending, `STABILISE`
holding the altitude), `in_blackout` the link-blackout windows.
Shell part, `CommandLaw` (a part of sitl.vehicle.loop.Vehicle): a command accepted on
the link (`_command`: lockstep matching by time_usec, real-time arrival times), a valid
command taking effect (`_valid_command`), and the hold -> stabilise -> failsafe ->
disarm sequence of the offboard-loss failsafe (`_update_failsafe`), which sets the
command of the period (self.applied) and its source (logged in /applied; "companion"
when a command of the companion took effect in the period):
  the last valid command held as it was for --hold-timeout s of sim time ("hold");
  then `fallback_pwm` at the altitude it had ("stabilise");
  with no valid command for --offboard-timeout s: the same law descending at 0.3 m/s,
  then disarm on the ground ("failsafe"). A valid command while armed leaves either.
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np
from pymavlink import mavutil

from companion.core.config import N_MOTORS, Airframe
from companion.core.model import mixer
from sitl.sim import plant

SYSTEM_ID = 1                     # the vehicle's MAVLink system id
COMPONENT_ID = 1                  # MAV_COMP_ID_AUTOPILOT1
CONTROL_TOL = 1e-6                # accepted slack outside [0, 1] on a normalized command
STATUS_LOST = "offboard lost: failsafe"
STATUS_REGAINED = "offboard regained"
STATUS_DISARMED = "failsafe: landed, disarmed"
REJECT_REASONS = ("malformed", "wrong_target", "wrong_group", "non_finite", "out_of_range",
                  "wrong_source")


def parse_command(fields, pwm_max: float):
    """Validate a SET_ACTUATOR_CONTROL_TARGET given as a field mapping (msg.to_dict()).

    Returns (pwm (4,) in [0, pwm_max], "ok") or (None, reason), reason in
    REJECT_REASONS. Accepted: target (SYSTEM_ID, COMPONENT_ID), group_mlx 0, controls[0..3]
    (motors 1..4) finite and within [0, 1] up to CONTROL_TOL (then clipped). Channels
    4..7 are not motors and are not checked. time_usec is the shell's business.
    """
    try:
        target = (int(fields["target_system"]), int(fields["target_component"]))
        group = int(fields["group_mlx"])
        controls = [float(c) for c in fields["controls"]]
    except (KeyError, TypeError, ValueError):
        return None, "malformed"
    if target != (SYSTEM_ID, COMPONENT_ID):
        return None, "wrong_target"
    if group != 0:
        return None, "wrong_group"
    if len(controls) < N_MOTORS:
        return None, "malformed"
    c = np.array(controls[:N_MOTORS])
    if not np.all(np.isfinite(c)):
        return None, "non_finite"
    if np.any(c < -CONTROL_TOL) or np.any(c > 1.0 + CONTROL_TOL):
        return None, "out_of_range"
    return np.clip(c, 0.0, 1.0) * float(pwm_max), "ok"


def in_blackout(t_s: float, blackouts) -> bool:
    """True when t_s lies in one of the [t0, t1) windows (sim s)."""
    return any(t0 - 1e-9 <= t_s < t1 - 1e-9 for t0, t1 in blackouts)


@dataclass(frozen=True)
class FallbackGains:
    """Gains of the vehicle's own fallback controller (`fallback_pwm`).

    Attitude: critically damped at 4 rad/s, well inside the 15 rad/s motor lag.
    Horizontal: the velocity is braked at brake_1_s (1 rad/s, well below the attitude
    loop) through a tilt reference limited to max_tilt_rad (PX4's failsafe descends
    with its position controller holding; a level-only fallback kept the drift a
    companion's failure had left, 3 m/s in one campaign run).
    Vertical: PD on the error to a target descending at descent_m_s.
    """
    att_kp_1_s2: float = 16.0      # rad/s^2 per rad, roll and pitch
    att_kd_1_s: float = 8.0        # rad/s^2 per rad/s, roll and pitch
    yaw_rate_kd_1_s: float = 4.0   # rad/s^2 per rad/s, yaw rate damping (yaw angle free)
    z_kp_1_s2: float = 2.0         # m/s^2 per m
    z_kd_1_s: float = 2.5          # m/s^2 per m/s
    descent_m_s: float = 0.3       # m/s, descent speed
    min_tilt_cos: float = 0.5      # tilt compensation is limited to 1 / 0.5
    brake_1_s: float = 1.0         # m/s^2 per m/s, horizontal velocity braking
    max_tilt_rad: float = 0.2      # rad, limit of the braking tilt reference


FALLBACK = FallbackGains()
# Holding on its own between the hold timeout and the failsafe: the same law at the
# altitude it had, without descending.
STABILISE = dataclasses.replace(FALLBACK, descent_m_s=0.0)


def fallback_pwm(s, collective_pwm: float, z_target_m: float, af: Airframe,
                 gains: FallbackGains = FALLBACK) -> np.ndarray:
    """The autopilot's fallback: PWM (4,) that brakes the vehicle level and descends. Pure.

    s: true plant state (16,), paper frame (the autopilot knows its own state);
    collective_pwm: mean of the last valid command, the hover thrust it held, PWM;
    z_target_m: altitude target (paper z up), which the caller lowers at descent_m_s.
    Nominal model only (no knowledge of faults or battery):
        T_hold = 4 Km collective,  m_hat = T_hold / g
        u_z     = (T_hold + m_hat (kp_z (z_t - z) + kd_z (-v_d - vz))) / (cos phi cos theta)
        theta_r = clip(-brake (c vx + s vy) / g), phi_r = clip(-brake (s vx - c vy) / g)
                  (c, s of psi; clipped to +-max_tilt; small angles in (1) give
                  v_dot = -brake v in the world frame whatever the heading)
        u_phi   = Ix (kp (phi_r - phi) - kd p),   u_theta = Iy (kp (theta_r - theta) - kd q),
        u_psi   = Iz (-kd_r r)
        thrusts = Mix^-1 [u_z, u_theta, u_phi, u_psi],  PWM = thrust / Km, clipped.
    """
    x = np.asarray(s, dtype=float)
    vx, vy = x[1], x[3]
    z, vz, phi, p, theta, q, r = x[4], x[5], x[6], x[7], x[8], x[9], x[11]
    g = gains
    lim = g.max_tilt_rad
    # Small angles in (1): [x'', y''] = g [[c, s], [s, -c]] [theta, phi] (c, s of psi);
    # that matrix is its own inverse, so a = -brake v needs these tilts.
    cpsi, spsi = math.cos(x[10]), math.sin(x[10])
    k = g.brake_1_s / af.gravity_m_s2
    theta_r = min(max(-k * (cpsi * vx + spsi * vy), -lim), lim)
    phi_r = min(max(-k * (spsi * vx - cpsi * vy), -lim), lim)
    thrust_hold = N_MOTORS * af.km_n * max(float(collective_pwm), 0.0)
    m_hat = thrust_hold / af.gravity_m_s2
    tilt = max(math.cos(phi) * math.cos(theta), g.min_tilt_cos)
    acc_z = g.z_kp_1_s2 * (z_target_m - z) + g.z_kd_1_s * (-g.descent_m_s - vz)
    u_z = max(thrust_hold + m_hat * acc_z, 0.0) / tilt
    u_theta = af.iy_kg_m2 * (g.att_kp_1_s2 * (theta_r - theta) - g.att_kd_1_s * q)
    u_phi = af.ix_kg_m2 * (g.att_kp_1_s2 * (phi_r - phi) - g.att_kd_1_s * p)
    u_psi = af.iz_kg_m2 * (-g.yaw_rate_kd_1_s * r)
    thrusts = np.linalg.solve(mixer(af), np.array([u_z, u_theta, u_phi, u_psi]))
    return np.clip(thrusts / af.km_n, 0.0, af.pwm_max)



class CommandLaw:
    """Commands and modes, as a part of sitl.vehicle.loop.Vehicle."""

    def _command(self, msg) -> None:
        pwm, reason = parse_command(msg.to_dict(), self.af.pwm_max)
        if pwm is None:
            self.rejected[reason] += 1
            return
        if self.opt.lockstep:
            if self.expect_usec is None or self.step_cmd is not None:
                self.count["commands_stale"] += 1      # between steps or a duplicate
                return
            if msg.time_usec < self.expect_usec:
                self.count["commands_stale"] += 1
                return
            if msg.time_usec > self.expect_usec:
                self.count["commands_future"] += 1
                return
            self.step_cmd = pwm
        else:
            now = time.monotonic()
            # the vehicle's clock now: the period's start plus the wall time since, scaled
            t_now = self.t + (now - self.tick_wall) * self.opt.speed
            if t_now - msg.time_usec * 1e-6 > self.opt.command_max_age_s + 1e-9:
                self.count["commands_stale"] += 1      # answers a sample long gone
                return
            if msg.time_usec < self.last_cmd_usec and \
                    self.last_cmd_usec - msg.time_usec <= self.opt.command_max_age_s * 1e6:
                # overtaken on the link by the answer to a later sample: obeying it
                # now would step the motors back in time
                self.count["commands_reordered"] += 1
                return
            self.last_cmd_usec = msg.time_usec
            self.arrivals.append((now, pwm))
        self.count["commands_accepted"] += 1

    def _valid_command(self, pwm, t_cmd: float) -> None:
        """A valid command takes effect (not once disarmed); it ends the failsafe."""
        if self.disarmed:
            self.count["commands_while_disarmed"] += 1
            return
        self.cmd = pwm
        self.t_last_cmd = t_cmd
        self.applied = pwm
        self.applied_source = "companion"
        self.hold_z = None
        if self.failsafe:
            self.failsafe = False
            self.statustext(mavutil.mavlink.MAV_SEVERITY_NOTICE, STATUS_REGAINED)
            self._event(t_cmd, "failsafe", STATUS_REGAINED)

    def _update_failsafe(self, t: float) -> None:
        """Enter the failsafe when commands stopped; set the command of the period."""
        if self.disarmed:
            self.applied = np.zeros(N_MOTORS)
            self.applied_source = "failsafe"
            return
        if (not self.failsafe and self.t_last_cmd is not None
                and t - self.t_last_cmd >= self.opt.offboard_timeout_s - 1e-9):
            self.failsafe = True
            self.fs_collective = float(np.mean(self.cmd))
            self.fs_z0, self.fs_t0 = float(self.s[4]), t
            self.count["failsafe_entries"] += 1
            self.statustext(mavutil.mavlink.MAV_SEVERITY_WARNING, STATUS_LOST)
            self._event(t, "failsafe", STATUS_LOST)
        if not self.failsafe:
            hold = self.opt.hold_timeout_s
            if (hold > 0.0 and self.t_last_cmd is not None
                    and t - self.t_last_cmd >= hold - 1e-9):
                # A raw motor command held open loop tilts the vehicle further every
                # period (its differences are torques): stabilise on the autopilot's
                # own law, at the last collective, until commands or the failsafe.
                if self.hold_z is None:
                    self.hold_z = float(self.s[4])
                    self.count["stabilise_entries"] += 1
                    self._event(t, "hold", "no command: stabilising")
                self.applied = fallback_pwm(self.s, float(np.mean(self.cmd)), self.hold_z,
                                            self.af, STABILISE)
                self.applied_source = "stabilise"
            return
        if plant.on_ground(self.s):
            self.disarmed = True
            self.applied = np.zeros(N_MOTORS)
            self.applied_source = "failsafe"
            self.s = self.s.copy()
            self.s[plant.THRUST] = 0.0
            self.statustext(mavutil.mavlink.MAV_SEVERITY_WARNING, STATUS_DISARMED)
            self._event(t, "failsafe", STATUS_DISARMED)
            self.heartbeat()
            return
        z_target = self.fs_z0 - FALLBACK.descent_m_s * (t - self.fs_t0)
        self.applied = fallback_pwm(self.s, self.fs_collective, z_target, self.af)
        self.applied_source = "failsafe"


"""What the vehicle sends: the wire values of one control step and their encoding.

Pure part: `telemetry` turns the noisy paper-frame measurement of step k and the noisy
pack voltage into `Telemetry` (NED/FRD, MAVLink units; companion.link.frames does the
frame change; companion.link.battery the BATTERY_STATUS / SYS_STATUS voltage fields),
`payload_announcements` the NAMED_VALUE_FLOAT "payload_kg" values due at step k, and
`applied_report` the ACTUATOR_CONTROL_TARGET report of the command that drove the
motors over the period that just ended. The shell part, `TelemetrySender` (a part of
sitl.vehicle.loop.Vehicle), puts them on every link in the order of step k:
LOCAL_POSITION_NED; BATTERY_STATUS and SYS_STATUS (10 Hz); SYSTEM_TIME and HEARTBEAT
(1 Hz); NAMED_VALUE_FLOAT; ACTUATOR_CONTROL_TARGET; ATTITUDE last (the end of the step).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from pymavlink import mavutil

from companion.link.battery import wire_battery
from companion.link.frames import ned_from_paper_state_floats
from sitl.sim.scenario_config import Scenario, announcements

BATTERY_HZ = 10                   # BATTERY_STATUS and SYS_STATUS rate, sim time
SLOW_HZ = 1                       # HEARTBEAT and SYSTEM_TIME rate, sim time
PAYLOAD_REPEATS = 4               # a payload announcement is sent 1 + 4 times
PAYLOAD_NAME = b"payload_kg"      # NAMED_VALUE_FLOAT name (exactly char[10])
INT16_MAX = 32767                 # BATTERY_STATUS temperature: unknown


@dataclass(frozen=True)
class Telemetry:
    """Wire values of one control step (NED/FRD, MAVLink units).

    pos_ned_m, vel_ned_m_s, att_frd_rad, rates_frd_rad_s: 3 floats each (NaN where not
    measured); voltage_mv: SYS_STATUS voltage_battery; cells_mv: the 10 BATTERY_STATUS
    voltages; battery_due / slow_due: BATTERY_STATUS + SYS_STATUS, and HEARTBEAT +
    SYSTEM_TIME, go out this step; payloads: (time_boot_ms of the event, payload_kg) of
    each announcement sent this step.
    """
    time_boot_ms: int
    pos_ned_m: tuple
    vel_ned_m_s: tuple
    att_frd_rad: tuple
    rates_frd_rad_s: tuple
    voltage_mv: int
    cells_mv: tuple
    battery_due: bool
    slow_due: bool
    payloads: tuple


def step_time_s(k: int, control_hz: int) -> float:
    """t_k = k / control_hz, in s."""
    return k / control_hz


def time_boot_ms(t_s: float) -> int:
    """MAVLink time_boot_ms of sim time t_s."""
    return int(round(t_s * 1000.0))


def due(k: int, control_hz: int, rate_hz: int) -> bool:
    """True when a rate_hz stream sends at step k: at k = 0 and whenever
    floor(t_k * rate_hz) steps on (every step if rate_hz >= control_hz)."""
    return k == 0 or (k * rate_hz) // control_hz != ((k - 1) * rate_hz) // control_hz


def payload_announcements(sc: Scenario, k: int, airframe_mass_kg: float) -> tuple:
    """Announcements on the wire at step k: ((time_boot_ms of the event, payload_kg), ...).

    An announced payload event with t_{k-1} < t_s <= t_k is sent at step k and again at
    the next PAYLOAD_REPEATS steps, so step k sends the events in (t_{k-5}, t_k]. As in
    sitl.sim.runner, nothing is announced at k = 0 (the start mass is announced_mass_kg,
    known in advance), hence the lower bound is clipped at 0.
    """
    if k <= 0:
        return ()
    hz = sc.control_hz
    lo = max(step_time_s(k - 1 - PAYLOAD_REPEATS, hz), 0.0)
    return tuple((time_boot_ms(t_s), float(mass_kg) - float(airframe_mass_kg))
                 for t_s, mass_kg in announcements(sc, lo, step_time_s(k, hz)))


def telemetry(y_paper, voltage_v: float, k: int, sc: Scenario,
              airframe_mass_kg: float) -> Telemetry:
    """Wire values of step k from the noisy paper-frame measurement y_paper (12,) and
    the noisy pack voltage (V). Pure."""
    # frames.ned_from_paper_state as Python floats (the same bits, tests/test_frames.py)
    pos, vel, att, rates = ned_from_paper_state_floats(np.asarray(y_paper, dtype=float).tolist())
    hz = sc.control_hz
    v_mv, cells = wire_battery(voltage_v)
    return Telemetry(
        time_boot_ms=time_boot_ms(step_time_s(k, hz)),
        pos_ned_m=pos, vel_ned_m_s=vel, att_frd_rad=att, rates_frd_rad_s=rates,
        voltage_mv=v_mv, cells_mv=cells,
        battery_due=due(k, hz, BATTERY_HZ), slow_due=due(k, hz, SLOW_HZ),
        payloads=payload_announcements(sc, k, airframe_mass_kg))


def applied_report(segments, held_pwm, held_source: str, pwm_max: float):
    """What the motors were driven with over one control period. Pure.

    segments: ((n_substeps, pwm (4,), source), ...) in time order, as integrated; empty
    for a period not integrated yet (step 0), then (held_pwm, held_source) is reported.
    Returns (pwm (4,) PWM, controls: 8 floats of ACTUATOR_CONTROL_TARGET, source):
    the single command when all segments carry the same one (bit for bit), otherwise
    the substep-weighted mean sum n_i pwm_i / sum n_i; source of the last segment.
    """
    if not segments:
        pwm, source = np.asarray(held_pwm, dtype=float), held_source
    else:
        first = np.asarray(segments[0][1], dtype=float)
        if all(np.array_equal(first, seg[1]) for seg in segments[1:]):
            pwm = first
        else:
            n = sum(seg[0] for seg in segments)
            pwm = sum(seg[0] * np.asarray(seg[1], dtype=float) for seg in segments) / n
        source = segments[-1][2]
    pwm = np.clip(pwm, 0.0, pwm_max)
    controls = [float(v) for v in np.clip(pwm / pwm_max, 0.0, 1.0)] + [0.0] * 4
    return pwm, controls, source



class TelemetrySender:
    """Sending, as a part of sitl.vehicle.loop.Vehicle: every message goes on each link
    but the companion's while it is blacked out (self.links, self.blacked)."""

    def _each(self, send) -> None:
        for name, link in self.links:
            if self.blacked and name == "companion":
                continue                           # the companion link is dead
            send(link.mav)

    def statustext(self, severity: int, text: str) -> None:
        data = text.encode("ascii")[:50]
        self._each(lambda mav: mav.statustext_send(severity, data))

    def heartbeat(self) -> None:
        m = mavutil.mavlink
        base = m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.disarmed:
            status = m.MAV_STATE_STANDBY
        else:
            base |= m.MAV_MODE_FLAG_SAFETY_ARMED
            status = m.MAV_STATE_CRITICAL if self.failsafe else m.MAV_STATE_ACTIVE
        self._each(lambda mav: mav.heartbeat_send(m.MAV_TYPE_QUADROTOR,
                                                  m.MAV_AUTOPILOT_GENERIC, base, 0, status))

    def send_telemetry(self, tel: Telemetry, applied_controls=None) -> None:
        """Step k's telemetry; applied_controls: the 8 controls of the command applied
        over the period that just ended (ACTUATOR_CONTROL_TARGET, before ATTITUDE)."""
        ms = tel.time_boot_ms
        pos, vel = tel.pos_ned_m, tel.vel_ned_m_s
        self._each(lambda mav: mav.local_position_ned_send(ms, *pos, *vel))
        if tel.battery_due:
            self._each(lambda mav: mav.battery_status_send(
                0, 0, 0, INT16_MAX, list(tel.cells_mv), -1, -1, -1, -1))
            self._each(lambda mav: mav.sys_status_send(
                0, 0, 0, 0, tel.voltage_mv, -1, -1, 0, 0, 0, 0, 0, 0))
        if tel.slow_due:
            unix_us = int(time.time() * 1e6)
            self._each(lambda mav: mav.system_time_send(unix_us, ms))
            self.heartbeat()
        for ev_ms, value in tel.payloads:
            self._each(lambda mav: mav.named_value_float_send(ev_ms, PAYLOAD_NAME, value))
        if applied_controls is not None:
            self._each(lambda mav: mav.actuator_control_target_send(ms * 1000, 0,
                                                                    applied_controls))
        att, rates = tel.att_frd_rad, tel.rates_frd_rad_s
        self._each(lambda mav: mav.attitude_send(ms, *att, *rates))   # last: end of step


"""MAVLink side of the companion: what comes in becomes a `control.Measurement`, what
goes out is a SET_ACTUATOR_CONTROL_TARGET. The only module that knows message names,
wire units (mV, ms, us) and where the frame conversion is called.

Messages read (from the vehicle: system 1, component 1 by default):
    ATTITUDE             roll, pitch, yaw (rad, FRD in NED), body rates (rad/s); its
                         arrival triggers a control step (it ends the vehicle's step)
    LOCAL_POSITION_NED   x, y, z (m), vx, vy, vz (m/s), NED
    BATTERY_STATUS       voltages[0] = pack mV (+ voltages[1] above 65534 mV)
    SYS_STATUS           voltage_battery mV, used while no BATTERY_STATUS has arrived
    NAMED_VALUE_FLOAT    "payload_kg": payload mass above the airframe's, kg
Message written: SET_ACTUATOR_CONTROL_TARGET, group 0, controls[0..3] = motors 1..4 as
normalised commands in [0, 1] (PWM / pwm_max), controls[4..7] = 0, time_usec = the
time_boot_ms of the telemetry it answers, times 1000.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from . import frames
from .control import Measurement

UINT16_MAX = 65535
POSITION_MAX_AGE_S = 0.1    # a LOCAL_POSITION_NED older than this is not used
MAX_SAMPLE_GAP_S = 1.0      # a longer gap between samples restarts the controller state


def sample_interval(t_s: float, last_t_s: float) -> float | None:
    """Seconds since the previous sample, or None when the controller state must be
    re-initialised (first sample, time going back, or a gap over MAX_SAMPLE_GAP_S).
    The live companion and log replay use this same rule."""
    dt = t_s - last_t_s
    if not (0.0 < dt <= MAX_SAMPLE_GAP_S):
        return None
    return dt


@dataclass
class TelemetryAssembler:
    """Keeps the latest value of each input; `on_message` returns a Measurement when a
    new ATTITUDE completes a sample. Pure apart from its own fields (no I/O, no clock)."""
    pos_ned: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    vel_ned: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    pos_t_s: float = -math.inf
    voltage_v: float = math.nan
    voltage_fresh: bool = False
    have_battery_status: bool = False
    payload_kg: float = math.nan
    last_att_t_s: float = -math.inf
    counts: dict = field(default_factory=dict)
    rejected: dict = field(default_factory=dict)

    def _reject(self, why: str) -> None:
        self.rejected[why] = self.rejected.get(why, 0) + 1

    def on_message(self, mtype: str, m) -> Measurement | None:
        self.counts[mtype] = self.counts.get(mtype, 0) + 1
        if mtype == "LOCAL_POSITION_NED":
            self.pos_ned = np.array([m.x, m.y, m.z], dtype=float)
            self.vel_ned = np.array([m.vx, m.vy, m.vz], dtype=float)
            self.pos_t_s = m.time_boot_ms / 1000.0
        elif mtype == "BATTERY_STATUS":
            mv = m.voltages[0]
            if mv == UINT16_MAX:
                self._reject("battery_status without pack voltage")
                return None
            extra = m.voltages[1] if mv >= UINT16_MAX - 1 and m.voltages[1] != UINT16_MAX else 0
            self.voltage_v = (mv + extra) / 1000.0
            self.voltage_fresh = True
            self.have_battery_status = True
        elif mtype == "SYS_STATUS":
            if not self.have_battery_status and m.voltage_battery != UINT16_MAX:
                self.voltage_v = m.voltage_battery / 1000.0
                self.voltage_fresh = True
        elif mtype == "NAMED_VALUE_FLOAT":
            name = m.name.decode() if isinstance(m.name, bytes) else str(m.name)
            if name.rstrip("\x00") == "payload_kg":
                self.payload_kg = float(m.value)
        elif mtype == "ATTITUDE":
            t = m.time_boot_ms / 1000.0
            if t <= self.last_att_t_s:
                self._reject("attitude timestamp not increasing")
                return None
            self.last_att_t_s = t
            pos, vel = self.pos_ned, self.vel_ned
            if not (0.0 <= t - self.pos_t_s <= POSITION_MAX_AGE_S):
                pos, vel = np.full(3, np.nan), np.full(3, np.nan)
            x = frames.paper_state_from_ned(
                pos, vel, np.array([m.roll, m.pitch, m.yaw], dtype=float),
                np.array([m.rollspeed, m.pitchspeed, m.yawspeed], dtype=float))
            meas = Measurement(t_s=t, x=np.asarray(x, dtype=float),
                               voltage_v=self.voltage_v if self.voltage_fresh else math.nan,
                               payload_kg=self.payload_kg)
            self.voltage_fresh = False
            self.payload_kg = math.nan
            return meas
        return None


def command_controls(u_pwm: np.ndarray, pwm_max: float) -> list[float]:
    """The 8 controls of SET_ACTUATOR_CONTROL_TARGET for motor PWM u (clipped to [0, 1])."""
    c = np.clip(np.nan_to_num(np.asarray(u_pwm, dtype=float) / pwm_max, nan=0.0), 0.0, 1.0)
    return [float(v) for v in c] + [0.0] * 4

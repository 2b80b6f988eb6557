"""MAVLink side of the companion: what comes in becomes a `control.Measurement`, what
goes out is a SET_ACTUATOR_CONTROL_TARGET. The only module that knows message names,
wire units (mV, ms, us) and where the frame conversion is called.

Messages read (from the vehicle: system 1, component 1 by default):
    ATTITUDE             roll, pitch, yaw (rad, FRD in NED), body rates (rad/s); its
                         arrival triggers a control step (it ends the vehicle's step)
    LOCAL_POSITION_NED   x, y, z (m), vx, vy, vz (m/s), NED; used with an ATTITUDE up to
                         POSITION_MAX_AGE_S apart, its position carried to the
                         attitude's time at its velocity; one up to POSITION_MAX_AGE_S
                         older than the one held (overtaken on the link) is dropped and
                         counted
    BATTERY_STATUS       voltages[0] = pack mV (+ voltages[1] above 65534 mV)
    SYS_STATUS           voltage_battery mV, used while no BATTERY_STATUS has arrived
    NAMED_VALUE_FLOAT    "payload_kg": payload mass above the airframe's, kg
    ACTUATOR_CONTROL_TARGET  the command the vehicle reports it applied to the motors
                         over the period ending at the sample it precedes: group_mlx 0,
                         controls[0..3] = motors 1..4 normalised to [0, 1] (PWM /
                         pwm_max), time_usec = 1000 * time_boot_ms of that sample's
                         ATTITUDE (the vehicle sends it before the ATTITUDE)
Message written: SET_ACTUATOR_CONTROL_TARGET, group 0, controls[0..3] = motors 1..4 as
normalised commands in [0, 1] (PWM / pwm_max), controls[4..7] = 0, time_usec = the
time_boot_ms of the telemetry it answers, times 1000.

Time: a sample is taken when it is later than the last accepted one by at most
`max_jump_s` (MAX_SAMPLE_GAP_S); otherwise it is refused and counted ("attitude
timestamp not increasing": duplicates, reordering, stalls; "attitude timestamp jumped
ahead"). When TIMELINE_SWITCH refused samples in a row agree among themselves (each
later than the one before, by at most MAX_SAMPLE_GAP_S), theirs becomes the time line
(counted in `timeline_resets`; not a rejection): an autopilot restart, or the link back after a gap longer
than MAX_SAMPLE_GAP_S, costs that many samples, and a stray sample stamped in the
future (one ATTITUDE forged or corrupted, which used to lock every genuine sample after
it out) is refused without disturbing the genuine ones.

Matching the applied command to a sample (`TelemetryAssembler.applied_norm`): after
`on_message("ATTITUDE", m)` has returned a Measurement, `applied_norm` is the 4-tuple of
the last valid ACTUATOR_CONTROL_TARGET if, and only if, its time_usec equals
1000 * m.time_boot_ms; otherwise None (no report, a report of another sample, one that
arrives after the ATTITUDE: the shell then assumes its own last command). A report is
used for at most one sample; one that arrives after its sample is counted in
`applied_late`. A report is refused, and counted in `rejected` by kind, when
group_mlx is not 0, a motor control is not finite, or one lies outside [0, 1] by more
than CONTROL_TOL (within it, it is clipped).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from . import frames
from .battery import pack_voltage_v, sys_status_voltage_v
from companion.core.control import Measurement
from companion.core.model import frozen_new

POSITION_MAX_AGE_S = 0.1    # a LOCAL_POSITION_NED older than this is not used
MAX_SAMPLE_GAP_S = 1.0      # a longer gap between samples restarts the controller state
TIMELINE_SWITCH = 5         # consistent samples off the accepted time line that make
                            # theirs the new one (see the module docstring)
CONTROL_TOL = 1e-6          # accepted slack outside [0, 1] on a reported motor control
N_MOTOR_CONTROLS = 4        # controls[0..3] are motors 1..4


def sample_interval(t_s: float, last_t_s: float) -> float | None:
    """Seconds since the previous sample, or None when the controller state must be
    re-initialised (first sample, time going back, or a gap over MAX_SAMPLE_GAP_S).
    The live companion and log replay use this same rule."""
    dt = t_s - last_t_s
    if not (0.0 < dt <= MAX_SAMPLE_GAP_S):
        return None
    return dt


def _floats3(a, b, c) -> tuple:
    """Three wire values as float64 (numpy's conversion); Python floats, what every
    source gives, as they are, without building an array."""
    if type(a) is float and type(b) is float and type(c) is float:
        return a, b, c
    return tuple(np.array([a, b, c], dtype=float).tolist())


@dataclass
class TelemetryAssembler:
    """Keeps the latest value of each input; `on_message` returns a Measurement when a
    new ATTITUDE completes a sample. Pure apart from its own fields (no I/O, no clock)."""
    pos_ned: tuple = (math.nan, math.nan, math.nan)     # last position (3 floats), m
    vel_ned: tuple = (math.nan, math.nan, math.nan)     # ... and velocity, m/s
    pos_t_s: float = -math.inf
    positions_reordered: int = 0    # LOCAL_POSITION_NED older than the one held: dropped
    voltage_v: float = math.nan
    voltage_fresh: bool = False
    have_battery_status: bool = False
    payload_kg: float = math.nan
    last_att_t_s: float = -math.inf
    last_att_ms: int = -1
    max_jump_s: float = MAX_SAMPLE_GAP_S   # a sample further ahead waits for confirmation
    other_t_s: float = math.nan     # last sample of a time line other than the accepted one
    other_run: int = 0              # how many consistent samples it has had in a row
    timeline_resets: int = 0        # new time lines followed (see the module docstring)
    applied_usec: int = -1      # time_usec of the stored applied-command report
    applied_stored: tuple | None = None
    applied_norm: tuple | None = None   # the report matched to the last sample, or None
    applied_late: int = 0       # valid reports that came after their sample's ATTITUDE
    counts: dict = field(default_factory=dict)
    rejected: dict = field(default_factory=dict)

    def _reject(self, why: str) -> None:
        self.rejected[why] = self.rejected.get(why, 0) + 1

    def on_message(self, mtype: str, m) -> Measurement | None:
        counts = self.counts
        counts[mtype] = counts.get(mtype, 0) + 1
        # The hot types first; values as float64 (_floats3).
        if mtype == "ATTITUDE":
            return self._attitude(m)
        if mtype == "LOCAL_POSITION_NED":
            t_pos = m.time_boot_ms / 1000.0
            if 0.0 < self.pos_t_s - t_pos <= POSITION_MAX_AGE_S:
                # overtaken on the link by a newer one: not used (one further back is a
                # new time line, a restarted vehicle, and is taken)
                self.positions_reordered += 1
                return None
            self.pos_ned = _floats3(m.x, m.y, m.z)
            self.vel_ned = _floats3(m.vx, m.vy, m.vz)
            self.pos_t_s = t_pos
        elif mtype == "ACTUATOR_CONTROL_TARGET":
            self._applied(m)
        elif mtype == "BATTERY_STATUS":
            v = pack_voltage_v(m.voltages)
            if v is None:
                self._reject("battery_status without pack voltage")
                return None
            self.voltage_v = v
            self.voltage_fresh = True
            self.have_battery_status = True
        elif mtype == "SYS_STATUS":
            v = sys_status_voltage_v(m.voltage_battery)
            if not self.have_battery_status and v is not None:
                self.voltage_v = v
                self.voltage_fresh = True
        elif mtype == "NAMED_VALUE_FLOAT":
            name = m.name.decode() if isinstance(m.name, bytes) else str(m.name)
            if name.rstrip("\x00") == "payload_kg":
                self.payload_kg = float(m.value)
        return None

    def _attitude(self, m) -> Measurement | None:
        self.applied_norm = None
        t = m.time_boot_ms / 1000.0
        if not math.isfinite(t):
            self._reject("attitude timestamp not finite")
            return None
        last = self.last_att_t_s
        if last != -math.inf and not (last < t <= last + self.max_jump_s):
            if self.other_run and self.other_t_s < t <= self.other_t_s + MAX_SAMPLE_GAP_S:
                self.other_run += 1
            else:
                self.other_run = 1
            self.other_t_s = t
            if self.other_run < TIMELINE_SWITCH:
                self._reject("attitude timestamp not increasing" if t <= last
                             else "attitude timestamp jumped ahead")
                return None
            # A time line of its own: the vehicle restarted, the link came back after
            # a long gap, or the accepted line was a stray sample. Follow it (the
            # shell re-initialises its state on the jump).
            self.timeline_resets += 1
            self.last_att_ms = -1
        self.other_run = 0
        usec = 1000 * int(m.time_boot_ms)
        self.last_att_ms = int(m.time_boot_ms)
        if self.applied_stored is not None and self.applied_usec <= usec:
            if self.applied_usec == usec:
                self.applied_norm = self.applied_stored
            self.applied_stored = None      # a report serves one sample at most
        self.last_att_t_s = t
        age = t - self.pos_t_s
        if -POSITION_MAX_AGE_S <= age <= POSITION_MAX_AGE_S:
            # a position of another time than the attitude (streamed at its own rate, or
            # reordered on the link) is carried to the attitude's time at its velocity
            vn, ve, vd = self.vel_ned
            n, e, d = self.pos_ned
            if age != 0.0:
                n, e, d = n + vn * age, e + ve * age, d + vd * age
        else:
            n = e = d = vn = ve = vd = math.nan
        r, p, y = _floats3(m.roll, m.pitch, m.yaw)
        wr, wp, wy = _floats3(m.rollspeed, m.pitchspeed, m.yawspeed)
        # frames.paper_state_from_ned of these values (its float path, bit for bit)
        x = frames.paper_state_from_ned_floats(n, e, d, vn, ve, vd, r, p, y, wr, wp, wy)
        meas = frozen_new(Measurement, {
            "t_s": t, "x": x,
            "voltage_v": self.voltage_v if self.voltage_fresh else math.nan,
            "payload_kg": self.payload_kg})
        self.voltage_fresh = False
        self.payload_kg = math.nan
        return meas

    def _applied(self, m) -> None:
        """Validate and store an ACTUATOR_CONTROL_TARGET (see the module docstring)."""
        try:
            group = int(m.group_mlx)
            usec = int(m.time_usec)
            c = list(map(float, m.controls[:N_MOTOR_CONTROLS]))
        except (AttributeError, TypeError, ValueError, OverflowError):
            self._reject("actuator_control_target malformed")
            return
        if group != 0:
            self._reject("actuator_control_target wrong group")
            return
        if len(c) < N_MOTOR_CONTROLS:
            self._reject("actuator_control_target malformed")
            return
        if not all(map(math.isfinite, c)):
            self._reject("actuator_control_target non-finite")
            return
        if min(c) < -CONTROL_TOL or max(c) > 1.0 + CONTROL_TOL:     # all finite here
            self._reject("actuator_control_target out of range")
            return
        if usec <= 1000 * self.last_att_ms:
            self.applied_late += 1              # its sample has been stepped already
            return
        self.applied_usec = usec
        c0, c1, c2, c3 = c                      # N_MOTOR_CONTROLS, clipped to [0, 1]
        self.applied_stored = (1.0 if c0 > 1.0 else (0.0 if c0 < 0.0 else c0),
                               1.0 if c1 > 1.0 else (0.0 if c1 < 0.0 else c1),
                               1.0 if c2 > 1.0 else (0.0 if c2 < 0.0 else c2),
                               1.0 if c3 > 1.0 else (0.0 if c3 < 0.0 else c3))


def command_controls(u_pwm: np.ndarray, pwm_max: float) -> list[float]:
    """The 8 controls of SET_ACTUATOR_CONTROL_TARGET for motor PWM u (clipped to [0, 1])."""
    c = np.clip(np.nan_to_num(np.asarray(u_pwm, dtype=float) / pwm_max, nan=0.0), 0.0, 1.0)
    return [float(v) for v in c] + [0.0] * 4

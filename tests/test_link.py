"""The telemetry assembler (companion.link.telemetry.TelemetryAssembler) against a plain numpy
reference (the assembler as first written: arrays for every vector, the general frame
conversion, the dataclass constructor), message by message: the same Measurements bit
for bit, the same matched reports, rejections and counts, the same errors, over random
streams of every message type and odd value (NaN, ints, numpy float32, numeric strings,
duplicates, jumps, stale positions, malformed reports)."""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from companion.core.control import Measurement
from companion.link import frames
from companion.link.battery import UINT16_MAX
from companion.link.telemetry import (CONTROL_TOL, MAX_SAMPLE_GAP_S, N_MOTOR_CONTROLS,
                                      POSITION_MAX_AGE_S, TIMELINE_SWITCH, TelemetryAssembler)


class ReferenceAssembler:
    """TelemetryAssembler's rules, written plainly with numpy arrays."""

    def __init__(self):
        self.pos_ned = np.full(3, np.nan)
        self.vel_ned = np.full(3, np.nan)
        self.pos_t_s = -math.inf
        self.positions_reordered = 0
        self.voltage_v = math.nan
        self.voltage_fresh = False
        self.have_battery_status = False
        self.payload_kg = math.nan
        self.last_att_t_s = -math.inf
        self.last_att_ms = -1
        self.max_jump_s = MAX_SAMPLE_GAP_S
        self.other_t_s = math.nan
        self.other_run = 0
        self.timeline_resets = 0
        self.applied_usec = -1
        self.applied_stored = None
        self.applied_norm = None
        self.applied_late = 0
        self.counts = {}
        self.rejected = {}

    def _reject(self, why):
        self.rejected[why] = self.rejected.get(why, 0) + 1

    def on_message(self, mtype, m):
        self.counts[mtype] = self.counts.get(mtype, 0) + 1
        if mtype == "LOCAL_POSITION_NED":
            t_pos = m.time_boot_ms / 1000.0
            if 0.0 < self.pos_t_s - t_pos <= POSITION_MAX_AGE_S:
                self.positions_reordered += 1
                return None
            self.pos_ned = np.array([m.x, m.y, m.z], dtype=float)
            self.vel_ned = np.array([m.vx, m.vy, m.vz], dtype=float)
            self.pos_t_s = t_pos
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
        elif mtype == "ACTUATOR_CONTROL_TARGET":
            self._applied(m)
        elif mtype == "ATTITUDE":
            self.applied_norm = None
            t = m.time_boot_ms / 1000.0
            if not math.isfinite(t):
                self._reject("attitude timestamp not finite")
                return None
            if self.last_att_t_s != -math.inf and \
                    not (self.last_att_t_s < t <= self.last_att_t_s + self.max_jump_s):
                if self.other_run and self.other_t_s < t <= self.other_t_s + MAX_SAMPLE_GAP_S:
                    self.other_run += 1
                else:
                    self.other_run = 1
                self.other_t_s = t
                if self.other_run < TIMELINE_SWITCH:
                    self._reject("attitude timestamp not increasing" if t <= self.last_att_t_s
                                 else "attitude timestamp jumped ahead")
                    return None
                self.timeline_resets += 1
                self.last_att_ms = -1
            self.other_run = 0
            usec = 1000 * int(m.time_boot_ms)
            self.last_att_ms = int(m.time_boot_ms)
            if self.applied_stored is not None and self.applied_usec <= usec:
                if self.applied_usec == usec:
                    self.applied_norm = self.applied_stored
                self.applied_stored = None
            self.last_att_t_s = t
            pos, vel = self.pos_ned, self.vel_ned
            age = t - self.pos_t_s
            if not (-POSITION_MAX_AGE_S <= age <= POSITION_MAX_AGE_S):
                pos, vel = np.full(3, np.nan), np.full(3, np.nan)
            elif age != 0.0:
                pos = pos + vel * age          # carried to the attitude's time
            # the general (array) conversion: through lists
            x = frames.paper_state_from_ned(
                list(pos), list(vel), list(np.array([m.roll, m.pitch, m.yaw], dtype=float)),
                list(np.array([m.rollspeed, m.pitchspeed, m.yawspeed], dtype=float)))
            meas = Measurement(t_s=t, x=np.asarray(x, dtype=float),
                               voltage_v=self.voltage_v if self.voltage_fresh else math.nan,
                               payload_kg=self.payload_kg)
            self.voltage_fresh = False
            self.payload_kg = math.nan
            return meas
        return None

    def _applied(self, m):
        try:
            group = int(m.group_mlx)
            usec = int(m.time_usec)
            c = [float(v) for v in m.controls[:N_MOTOR_CONTROLS]]
        except (AttributeError, TypeError, ValueError, OverflowError):
            self._reject("actuator_control_target malformed")
            return
        if group != 0:
            self._reject("actuator_control_target wrong group")
            return
        if len(c) < N_MOTOR_CONTROLS:
            self._reject("actuator_control_target malformed")
            return
        if not all(math.isfinite(v) for v in c):
            self._reject("actuator_control_target non-finite")
            return
        if any(v < -CONTROL_TOL or v > 1.0 + CONTROL_TOL for v in c):
            self._reject("actuator_control_target out of range")
            return
        if usec <= 1000 * self.last_att_ms:
            self.applied_late += 1
            return
        self.applied_usec = usec
        self.applied_stored = tuple(min(max(v, 0.0), 1.0) if v != 0.0 else v for v in c)


def bits(v) -> bytes | None:
    return None if v is None else np.float64(v).tobytes()


def same_float(a, b) -> bool:
    """Bit for bit, or both NaN: the float path negates where numpy's general path may
    leave a NaN's sign (tests/test_frames.py)."""
    return bits(a) == bits(b) or (a != a and b != b)


def _value(rng, scale=1.0):
    r = rng.random()
    if r < 0.04:
        return math.nan
    if r < 0.06:
        return int(rng.integers(-3, 4))
    if r < 0.08:
        return np.float32(rng.normal() * scale)
    if r < 0.09:
        return f"{rng.normal() * scale:.6f}"
    if r < 0.10:
        return -0.0
    if r < 0.11:
        return math.inf
    return float(rng.normal() * scale)


def random_stream(rng, n=3000):
    """(type, message) of a vehicle's telemetry at 100 Hz with every odd case."""
    tb = 1000
    out = []
    for k in range(n):
        r = rng.random()
        if r < 0.02:
            tb -= int(rng.integers(0, 50))            # duplicate / back
        elif r < 0.03:
            tb += int(rng.integers(1500, 5000))       # jump ahead
        elif r < 0.035:
            tb = int(rng.integers(0, 100))            # a restart
        else:
            tb += 10
        if rng.random() < 0.9:
            out.append(("LOCAL_POSITION_NED", SimpleNamespace(
                time_boot_ms=tb - (int(rng.choice([200, 101, 100, 99, -1, 1]))
                                   if rng.random() < 0.2 else 0),
                x=_value(rng, 5), y=_value(rng, 5), z=_value(rng), vx=_value(rng),
                vy=_value(rng), vz=_value(rng))))
        if rng.random() < 0.15:
            mv = [int(rng.integers(9000, 13000)), 65535, 65534, 70000][int(rng.integers(4))]
            cells = [mv] + [65535] * 9
            if mv == 65534:
                cells[1] = int(rng.integers(0, 2000)) if rng.random() < 0.5 else 65535
            out.append(("BATTERY_STATUS", SimpleNamespace(voltages=cells)))
        if rng.random() < 0.1:
            out.append(("SYS_STATUS", SimpleNamespace(
                voltage_battery=[11800, 65535][int(rng.random() < 0.2)])))
        if rng.random() < 0.03:
            name = ["payload_kg", b"payload_kg\x00\x00", "other"][int(rng.integers(3))]
            out.append(("NAMED_VALUE_FLOAT", SimpleNamespace(name=name, value=_value(rng))))
        if rng.random() < 0.8:
            usec = 1000 * tb if rng.random() < 0.8 else 1000 * (tb + int(rng.integers(-30, 30)))
            ctl = [float(rng.uniform(0, 1)) for _ in range(8)]
            q = rng.random()
            if q < 0.03:
                ctl[int(rng.integers(4))] = math.nan
            elif q < 0.06:
                ctl[int(rng.integers(4))] = 1.0 + CONTROL_TOL * float(rng.uniform(0, 2))
            elif q < 0.09:
                ctl[int(rng.integers(4))] = -CONTROL_TOL * float(rng.uniform(0, 2))
            elif q < 0.10:
                ctl[int(rng.integers(4))] = [-0.0, 1.0 + CONTROL_TOL, -CONTROL_TOL, 1.0,
                                             0.0][int(rng.integers(5))]
            elif q < 0.11:
                ctl = ctl[:3]
            elif q < 0.12:
                ctl = "abcd"
            group = 0 if rng.random() < 0.95 else 1
            out.append(("ACTUATOR_CONTROL_TARGET", SimpleNamespace(
                time_usec=usec, group_mlx=group, controls=ctl)))
        att_tb = tb if rng.random() < 0.99 else math.nan
        out.append(("ATTITUDE", SimpleNamespace(
            time_boot_ms=att_tb, roll=_value(rng), pitch=_value(rng), yaw=_value(rng, 4),
            rollspeed=_value(rng), pitchspeed=_value(rng), yawspeed=_value(rng))))
    return out


def _outcome(asm, mtype, m):
    try:
        return asm.on_message(mtype, m), None
    except Exception as exc:                    # noqa: BLE001 - compared
        return None, type(exc)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_assembler_is_the_plain_numpy_one(seed):
    # Given a random stream with every odd case, when both assemblers take it, then after
    # every message the returned Measurement (bits), the matched report and the errors
    # are the same, and so are the counts at the end.
    rng = np.random.default_rng(seed)
    fast, ref = TelemetryAssembler(), ReferenceAssembler()
    n_meas = 0
    for i, (mtype, m) in enumerate(random_stream(rng)):
        a, ea = _outcome(fast, mtype, m)
        with np.errstate(invalid="ignore"):     # wrap_pi of an infinite yaw
            b, eb = _outcome(ref, mtype, m)
        assert ea == eb, (i, mtype, m)
        assert (a is None) == (b is None), (i, mtype)
        if a is not None:
            n_meas += 1
            assert type(a) is Measurement and set(vars(a)) == set(vars(b))
            assert bits(a.t_s) == bits(b.t_s)
            assert a.x.dtype == b.x.dtype and a.x.shape == b.x.shape == (12,)
            assert all(same_float(u, v) for u, v in zip(a.x.tolist(), b.x.tolist())), (i, a, b)
            assert same_float(a.voltage_v, b.voltage_v) and same_float(a.payload_kg,
                                                                        b.payload_kg)
            assert a == Measurement(a.t_s, a.x, a.voltage_v, a.payload_kg) or \
                not np.array_equal(a.x, a.x)     # dataclass equality holds (NaN aside)
        assert fast.applied_norm == ref.applied_norm, i
        assert [bits(v) for v in fast.applied_norm or ()] == \
            [bits(v) for v in ref.applied_norm or ()]
    assert n_meas > 1000
    for k in ("counts", "rejected", "applied_late", "timeline_resets", "last_att_ms",
              "last_att_t_s", "other_run", "applied_usec", "positions_reordered"):
        assert getattr(fast, k) == getattr(ref, k), k
    assert len(fast.rejected) >= 6


def test_assembler_state_holds_position_as_floats():
    a = TelemetryAssembler()
    a.on_message("LOCAL_POSITION_NED", SimpleNamespace(
        time_boot_ms=1000, x=np.float32(0.1), y=2, z="3.5", vx=0.0, vy=-0.0, vz=math.nan))
    assert a.pos_ned == (float(np.float32(0.1)), 2.0, 3.5)
    assert [type(v) for v in a.pos_ned + a.vel_ned] == [float] * 6
    with pytest.raises(ValueError):
        a.on_message("LOCAL_POSITION_NED", SimpleNamespace(
            time_boot_ms=1000, x="north", y=0.0, z=0.0, vx=0.0, vy=0.0, vz=0.0))


def test_an_older_position_is_carried_to_the_attitude_and_an_overtaken_one_dropped():
    a = TelemetryAssembler()
    pos = dict(x=1.0, y=2.0, z=-3.0, vx=0.5, vy=-1.0, vz=0.2)
    a.on_message("LOCAL_POSITION_NED", SimpleNamespace(time_boot_ms=1000, **pos))
    # an older one arriving after it (reordered on the link) is not used
    a.on_message("LOCAL_POSITION_NED", SimpleNamespace(
        time_boot_ms=990, x=9.0, y=9.0, z=9.0, vx=9.0, vy=9.0, vz=9.0))
    assert a.positions_reordered == 1 and a.pos_ned == (1.0, 2.0, -3.0)
    att = dict(roll=0.0, pitch=0.0, yaw=0.0, rollspeed=0.0, pitchspeed=0.0, yawspeed=0.0)
    m = a.on_message("ATTITUDE", SimpleNamespace(time_boot_ms=1020, **att))
    want = frames.paper_state_from_ned([1.0 + 0.5 * 0.02, 2.0 - 1.0 * 0.02, -3.0 + 0.2 * 0.02],
                                       [0.5, -1.0, 0.2], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    np.testing.assert_allclose(m.x, want, rtol=0, atol=1e-12)
    # beyond POSITION_MAX_AGE_S: not measured
    m = a.on_message("ATTITUDE", SimpleNamespace(
        time_boot_ms=1000 + int(1000 * POSITION_MAX_AGE_S) + 10, **att))
    assert np.isnan(m.x[[0, 1, 2, 3, 4, 5]]).all()
    # a restarted vehicle: its positions from time 0 are a new time line, taken
    a.on_message("LOCAL_POSITION_NED", SimpleNamespace(time_boot_ms=10, **pos))
    assert a.positions_reordered == 1 and a.pos_t_s == 0.01

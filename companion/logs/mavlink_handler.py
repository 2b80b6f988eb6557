"""The vehicle's MAVLink messages as `Record`s: shared by the tlog and the MCAP readers.

Shell code. A message (a pymavlink message, a namespace, the dict of an MCAP
/mavlink/<TYPE> record or the tuple of a tlog frame's values) of the selected vehicle
becomes 0..2 records: the pass-through kinds copied (KIND_FIELDS), SERVO_OUTPUT_RAW port
0 as MOTORS, GLOBAL_POSITION_INT as a synthesised LOCAL_POSITION_NED while no real one
is recent, and a RESTART before the first message whose time_boot_ms went back.

Restarts: each vehicle message type that has a time_boot_ms is followed; when one goes
back by more than RESTART_MIN_JUMP_MS, a RESTART record is emitted before that message
(once per restart: the other types that go back afterwards belong to the same restart).

Position from GLOBAL_POSITION_INT: while no real LOCAL_POSITION_NED has been seen for
LPN_FRESH_S of log time, a LOCAL_POSITION_NED is synthesised from each
GLOBAL_POSITION_INT with a fix: flat earth about the first fix (north = dlat R,
east = dlon R cos(lat0), R = 6378137 m), z = -relative_alt, velocities cm/s -> m/s.
Once a real LOCAL_POSITION_NED has arrived, later synthesised samples are shifted by the
offset between it and the GPS position propagated to its time_boot_ms, so a gap in the
real position does not make the position jump by the distance between the two origins.
"""
from __future__ import annotations

import math
from operator import itemgetter
from types import SimpleNamespace
from typing import Any

import numpy as np

from companion.link.battery import pack_voltage_v, sys_status_voltage_v

from .records import (KIND_FIELDS, Record, SourceStats, bump, normalise_pwm,
                      normalise_pwm_ints, text, voltage_out_of_range)

RESTART_MIN_JUMP_MS = 1000      # time_boot_ms going back by more than this = restart
LPN_FRESH_S = 1.0               # a real LOCAL_POSITION_NED suppresses synthesis this long
ANCHOR_MAX_DT_S = 1.0           # GPS sample at most this far from the LPN used to anchor
EARTH_RADIUS_M = 6378137.0      # WGS-84 equatorial radius (flat-earth scaling)

# MAVLink messages passed on unchanged (the fields of KIND_FIELDS copied).
PASS_THROUGH = ("ATTITUDE", "LOCAL_POSITION_NED", "BATTERY_STATUS", "SYS_STATUS",
                "NAMED_VALUE_FLOAT", "HEARTBEAT", "STATUSTEXT")
# ... and, in this project's own MCAP logs only: the vehicle's report of the command it
# applied (sitl/vehicle/app.py sends it; companion/link/telemetry.py matches it to its
# sample by time_usec == 1000 time_boot_ms). Not from a tlog: there an autopilot's own
# group-0 ACTUATOR_CONTROL_TARGET (PX4: roll, pitch, yaw, thrust) must never be taken
# for motor outputs, and nothing tells a tlog of this SITL from one of PX4 for sure.
MAV_PASS_THROUGH = PASS_THROUGH + ("ACTUATOR_CONTROL_TARGET",)
# The types converted (the others only count, and give their time_boot_ms to the
# restart rule).
DECODED = frozenset(PASS_THROUGH) | {"GLOBAL_POSITION_INT", "SERVO_OUTPUT_RAW"}


class MavlinkHandler:
    """Turns the vehicle's MAVLink messages (pymavlink messages or namespaces from the
    MCAP dicts) into Records; shared by the tlog and the MCAP readers."""

    def __init__(self, stats: SourceStats, motor_map: tuple[int, ...],
                 pwm_range_us: tuple[float, float], pass_through: tuple = PASS_THROUGH):
        self.pass_through = frozenset(pass_through)
        self.pass_fields = {k: KIND_FIELDS[k] for k in pass_through}
        self.stats = stats
        self.vehicle = stats.vehicle
        self.motor_map = motor_map
        self.pwm_range_us = pwm_range_us
        self._boot: dict[str, tuple[float, int]] = {}   # type -> (time_boot_ms, epoch)
        self._epoch = 0
        self._restart_times: list[float] = []
        self._last_real_lpn_t = -math.inf
        self._first_real_lpn_t: float | None = None
        self._gps_origin: tuple[float, float] | None = None   # lat, lon (deg)
        self._gps_origin_t: float | None = None
        self._gps_last: tuple | None = None    # (time_boot_ms, epoch, pos (3,), vel (3,))
        self._gps_offset = np.zeros(3)
        self._gps_anchored = False
        self._gps_synth = 0
        self._gps_synth_first_t: float | None = None
        self._bad_fields = 0

    def handle(self, t_s: float, mtype: str, msg: Any) -> list[Record]:
        """The 0..2 records of a message of the vehicle (a pymavlink message, a
        namespace): a RESTART first when its time_boot_ms went back, then its record."""
        try:
            tb = getattr(msg, "time_boot_ms", None)
            restart = (self.time_boot(t_s, mtype, tb)
                       if isinstance(tb, (int, float)) and math.isfinite(tb) else None)
            rec = self._convert(t_s, mtype, msg)
        except (AttributeError, TypeError, ValueError, IndexError):
            # a message that lacks a field or holds the wrong type (an MCAP dict written
            # by something else): counted as bad, skipped
            return self._bad()
        return self._counted(mtype, restart, rec)

    def _bad(self) -> list:
        self.stats.messages_bad += 1
        self._bad_fields += 1
        return []

    def _counted(self, mtype: str, restart: Record | None, rec: Record | None
                 ) -> list[Record]:
        """The records of a converted message, counted as used (or as ignored when it
        gives no record of its own)."""
        st = self.stats
        if rec is None:
            bump(st.ignored, mtype)
            return [] if restart is None else [restart]
        used = st.messages_used
        used[mtype] = used.get(mtype, 0) + 1
        return [rec] if restart is None else [restart, rec]

    def time_boot(self, t_s: float, mtype: str, tb: float) -> Record | None:
        """The restart rule for a message of type mtype stamped time_boot_ms = tb: the
        RESTART record to emit before it, or None (no jump back, or one already
        announced for this restart)."""
        prev = self._boot.get(mtype)
        if prev is None or tb >= prev[0] - RESTART_MIN_JUMP_MS or prev[1] < self._epoch:
            self._boot[mtype] = (tb, self._epoch)
            return None
        self._epoch += 1
        self._boot[mtype] = (tb, self._epoch)
        self.stats.restarts += 1
        self._restart_times.append(t_s)
        reason = (f"autopilot restarted: {mtype}.time_boot_ms went back from "
                  f"{int(prev[0])} to {int(tb)} ms")
        return Record(t_s, self.vehicle, "RESTART", SimpleNamespace(reason=reason))

    def handle_dict(self, t_s: float, mtype: str, d: dict) -> list[Record]:
        """`handle` for a message of the vehicle given as the dict of its fields (an MCAP
        /mavlink/<TYPE> record, JSON null already NaN): the same records and counts,
        without a namespace of every field (a missing field is a bad message)."""
        fields = self.pass_fields.get(mtype)
        if fields is None:
            return self.handle(t_s, mtype, SimpleNamespace(**d))
        restart = None
        try:
            tb = d.get("time_boot_ms")
            if isinstance(tb, (int, float)) and math.isfinite(tb):
                restart = self.time_boot(t_s, mtype, tb)
            # the dict itself when it holds just the fields, in their order (this
            # project's logs): the same dict as the one built from it
            rec = self._pass(t_s, mtype, d if len(d) == len(fields) and tuple(d) == fields
                             else {f: d[f] for f in fields})
        except (KeyError, AttributeError, TypeError, ValueError, IndexError):
            return self._bad()
        return self._counted(mtype, restart, rec)

    def value_spec(self, mtype: str, fieldnames) -> tuple:
        """How `handle_values` converts a message of type mtype given as the tuple of its
        values in pymavlink's `fieldnames` order: (time_boot_ms index or None, "pass" |
        "servo" | "other", and what that needs)."""
        names = list(fieldnames)
        tb = names.index("time_boot_ms") if "time_boot_ms" in names else None
        if mtype in self.pass_through:
            fields = self.pass_fields[mtype]
            idx = [names.index(f) for f in fields]
            pick = None if idx == list(range(len(names))) else \
                (lambda v, i=idx: tuple(v[k] for k in i)) if len(idx) == 1 else itemgetter(*idx)
            return tb, "pass", fields, pick
        if mtype == "SERVO_OUTPUT_RAW":
            return tb, "servo", names.index("port"), \
                itemgetter(*[names.index(f"servo{ch}_raw") for ch in self.motor_map])
        return tb, "other", tuple(names), None

    def handle_values(self, t_s: float, mtype: str, vals: tuple, spec: tuple) -> list[Record]:
        """`handle` for a message of the vehicle given as the tuple of its values in
        pymavlink's fieldnames order (the tlog reader's own decode), `spec` = its
        `value_spec`: the same records and counts, without a message object."""
        tb_i, how, a, b = spec
        try:
            restart = None if tb_i is None else self.time_boot(t_s, mtype, vals[tb_i])
            if how == "pass":
                rec = self._pass(t_s, mtype, dict(zip(a, vals if b is None else b(vals))))
            elif how == "servo":
                if vals[a] != 0:
                    rec = None            # servos 9..16 of a second port: not motors
                else:
                    raw = b(vals)
                    self.stats.has_motor_outputs = True
                    rec = Record(t_s, self.vehicle, "MOTORS", SimpleNamespace(
                        norm=normalise_pwm_ints(raw, self.pwm_range_us), raw=raw))
            else:
                rec = self._convert(t_s, mtype, SimpleNamespace(**dict(zip(a, vals))))
        except (AttributeError, TypeError, ValueError, IndexError):
            return self._bad()
        return self._counted(mtype, restart, rec)

    def _pass(self, t_s: float, mtype: str, d: dict) -> Record:
        """The Record of a PASS_THROUGH message from the dict of its KIND_FIELDS."""
        if mtype == "ATTITUDE":
            pass
        elif mtype == "LOCAL_POSITION_NED":
            if self._gps_last is None and self._first_real_lpn_t is not None:
                self._last_real_lpn_t = t_s     # all _on_real_lpn does then
            else:
                self._on_real_lpn(t_s, d)
        elif mtype == "BATTERY_STATUS":
            d["voltages"] = list(d["voltages"])
            v = pack_voltage_v(d["voltages"])
            if v is not None and voltage_out_of_range(v):
                self.stats.voltage_out_of_range += 1
        elif mtype == "SYS_STATUS":
            v = sys_status_voltage_v(d["voltage_battery"])
            if v is not None and voltage_out_of_range(v):
                self.stats.voltage_out_of_range += 1
        elif mtype in ("NAMED_VALUE_FLOAT", "STATUSTEXT"):
            key = "name" if mtype == "NAMED_VALUE_FLOAT" else "text"
            d[key] = text(d[key])
        elif mtype == "ACTUATOR_CONTROL_TARGET":
            d["controls"] = list(d["controls"])
        return Record(t_s, self.vehicle, mtype, SimpleNamespace(**d))

    def _convert(self, t_s: float, mtype: str, m: Any) -> Record | None:
        if mtype in self.pass_through:
            return self._pass(t_s, mtype, {f: getattr(m, f) for f in KIND_FIELDS[mtype]})
        if mtype == "GLOBAL_POSITION_INT":
            return self._from_gps(t_s, m)
        if mtype == "SERVO_OUTPUT_RAW":
            if getattr(m, "port", 0) != 0:
                return None               # servos 9..16 of a second port: not motors
            raw = tuple(getattr(m, f"servo{ch}_raw") for ch in self.motor_map)
            norm = tuple(float(x) for x in normalise_pwm(raw, self.pwm_range_us))
            self.stats.has_motor_outputs = True
            return Record(t_s, self.vehicle, "MOTORS", SimpleNamespace(norm=norm, raw=raw))
        return None

    def _on_real_lpn(self, t_s: float, d: dict) -> None:
        self._last_real_lpn_t = t_s
        if self._first_real_lpn_t is None:
            self._first_real_lpn_t = t_s
        g = self._gps_last
        if g is None or g[1] != self._epoch:
            return
        dt = (d["time_boot_ms"] - g[0]) / 1000.0
        real = np.array([d["x"], d["y"], d["z"]], dtype=float)
        if abs(dt) <= ANCHOR_MAX_DT_S and np.all(np.isfinite(real)):
            # offset between the real position and the GPS one propagated to its time
            off = real - (g[2] + g[3] * dt)
            if np.all(np.isfinite(off)):
                self._gps_offset = off
                self._gps_anchored = True

    def _from_gps(self, t_s: float, m: Any) -> Record | None:
        lat, lon = m.lat, m.lon
        if lat == 0 and lon == 0:
            return None                   # no fix
        lat_deg, lon_deg = lat * 1e-7, lon * 1e-7
        if self._gps_origin is None:
            self._gps_origin, self._gps_origin_t = (lat_deg, lon_deg), t_s
        lat0, lon0 = self._gps_origin
        pos = np.array([math.radians(lat_deg - lat0) * EARTH_RADIUS_M,
                        math.radians(lon_deg - lon0) * EARTH_RADIUS_M
                        * math.cos(math.radians(lat0)),
                        -m.relative_alt / 1000.0])
        vel = np.array([m.vx, m.vy, m.vz], dtype=float) / 100.0
        self._gps_last = (m.time_boot_ms, self._epoch, pos, vel)
        if t_s - self._last_real_lpn_t <= LPN_FRESH_S:
            return None                   # a real LOCAL_POSITION_NED is recent
        p = pos + self._gps_offset
        self._gps_synth += 1
        if self._gps_synth_first_t is None:
            self._gps_synth_first_t = t_s
        return Record(t_s, self.vehicle, "LOCAL_POSITION_NED", SimpleNamespace(
            time_boot_ms=m.time_boot_ms, x=float(p[0]), y=float(p[1]), z=float(p[2]),
            vx=float(vel[0]), vy=float(vel[1]), vz=float(vel[2])))

    def finish(self) -> None:
        st = self.stats
        if self._gps_synth:
            first = ("none in the log" if self._first_real_lpn_t is None
                     else f"the first at t={self._first_real_lpn_t:.1f} s")
            st.notes.append(
                f"{self._gps_synth} LOCAL_POSITION_NED synthesised from GLOBAL_POSITION_INT "
                f"from t={self._gps_synth_first_t:.1f} s, while no real one for "
                f"{LPN_FRESH_S:g} s (real LOCAL_POSITION_NED: {first}); flat earth about "
                f"the first fix at t={self._gps_origin_t:.1f} s"
                + ("; after a real one, shifted onto its origin" if self._gps_anchored
                   else ""))
        if self._restart_times:
            st.notes.append("autopilot restarts (time_boot_ms went back) at t="
                            + ", ".join(f"{t:.1f}" for t in self._restart_times) + " s")
        if self._bad_fields:
            st.notes.append(f"{self._bad_fields} messages with missing or malformed fields "
                            "counted as bad")
        if not st.messages_used:
            st.notes.append(f"nothing used from vehicle {self.vehicle[0]}/{self.vehicle[1]}")

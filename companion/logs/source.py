"""Log sources for replay: one uniform, time-ordered stream of `Record`s from a log file.

Shell code (owns files, knows wire formats and units). The format is told by the
file's content, not its name; one module per format, each with `FORMAT`,
`sniff(head, file_size)` and `open_source(path, vehicle, pwm_range_us, motor_map)`:

- `mcap_source`: MCAP, this project's companion and SITL logs;
- `ulog`: PX4 ULog, read with pyulog;
- `tlog`: MAVLink telemetry logs ([8-byte big-endian us timestamp][MAVLink frame]...).

Adding a format: a module with those three names, and one entry in `FORMATS` (sniffed
in that order; the tlog's sniff, the loosest, last). The common types are in `records`,
the MAVLink-to-Record conversion (restarts, GPS positions) in `mavlink_handler`.

Output: `open_log(path)` returns ``(records, stats)``; ``records`` is a lazy iterator of
`Record(t_s, src, kind, data)`, t_s non-decreasing (a step back of the log clock is
clamped and counted in the notes). ``data`` is a SimpleNamespace holding exactly the
fields listed in `KIND_FIELDS`, named and scaled as the MAVLink fields that
`link.TelemetryAssembler` reads (rad, rad/s, m, m/s, mV, FRD body, NED earth).

Kinds and where they come from:

=================== ======================================= ==========================
kind                tlog / own MCAP (/mavlink/<TYPE>)        ULog
=================== ======================================= ==========================
ATTITUDE            ATTITUDE                                 vehicle_attitude q + rates
LOCAL_POSITION_NED  LOCAL_POSITION_NED; GLOBAL_POSITION_INT  vehicle_local_position
                    while no real one for 1 s (see below)    (xy_valid and z_valid)
BATTERY_STATUS      BATTERY_STATUS                           battery_status voltage_v
SYS_STATUS          SYS_STATUS                               --
NAMED_VALUE_FLOAT   NAMED_VALUE_FLOAT                        --
HEARTBEAT           HEARTBEAT                                --
MOTORS              SERVO_OUTPUT_RAW (port 0)                actuator_outputs
COMMAND             /command (MCAP only)                     --
RESTART             time_boot_ms went back (autopilot restarted)
REINIT              /events "reinit" (own MCAP only: the      --
                    companion re-initialised its state at
                    the sample of time ``t_s``)
STATUSTEXT          STATUSTEXT                               logged messages
ACTUATOR_CONTROL_   ACTUATOR_CONTROL_TARGET (the SITL vehicle's  --
TARGET              report of its applied command)
=================== ======================================= ==========================

MOTORS: ``raw`` = the 4 output values driving paper motors 1..4 (``motor_map[i]`` is the
1-based output channel of paper motor i+1), ``norm`` = raw PWM (us) mapped from
``pwm_range_us`` to [0, 1] and clipped (NaN passes through). ULog actuator_outputs are
taken as us when any finite value of the mapped channels exceeds 2 (PX4 writes us, 900
when disarmed, in SITL and on PWM outputs); otherwise as normalised values, [0, 1] as
they are, or [-1, 1] (old PX4 mixers) mapped to [0, 1] when any value is negative.

Vehicle: MAVLink logs may hold several systems. ``vehicle=None`` selects the
(system, component) with the most HEARTBEATs of a type other than GCS (6) and onboard
controller (18), found by a fast scan of the raw bytes for CRC-valid HEARTBEAT frames
before the stream starts (fallback: the source of the most ATTITUDE frames). Messages of
every other source are not passed on; they are counted in ``stats.other_sources``
("sys/comp" -> count) and in ``stats.ignored`` under their type. ULog and MCAP records
carry ``src = vehicle`` ((1, 1) unless given).

Restarts: each vehicle message type that has a time_boot_ms is followed; when one goes
back by more than RESTART_MIN_JUMP_MS, a RESTART record is emitted before that message
(once per restart: the other types that go back afterwards belong to the same restart).
time_boot_ms is passed on as in the file: replay clocks run on t_s.

Position from GLOBAL_POSITION_INT (tlog / MCAP): while no real LOCAL_POSITION_NED has
been seen for LPN_FRESH_S of log time, a LOCAL_POSITION_NED is synthesised from each
GLOBAL_POSITION_INT with a fix: flat earth about the first fix (north = dlat R,
east = dlon R cos(lat0), R = 6378137 m), z = -relative_alt, velocities cm/s -> m/s.
Departure from a plain first-fix origin: once a real LOCAL_POSITION_NED has arrived,
later synthesised samples are shifted by the offset between it and the GPS position
propagated to its time_boot_ms, so a gap in the real position does not make the
position jump by the distance between the two origins (metres in the dronekit log).

Values are passed on as they are (NaN, inf, 0 V): the core rejects them. Pack voltages
outside [VOLTAGE_MIN_V, VOLTAGE_MAX_V] (NaN included; 65535 = "not sent" excluded) are
counted in ``stats.voltage_out_of_range``.

Statistics: `SourceStats` is filled while the stream is consumed; ``vehicle`` and
``format`` are known at once, every count is complete when the iterator is exhausted.
``messages_used`` / ``ignored`` are keyed by the type name in the file: MAVLink type
(also for MCAP ``/mavlink/<TYPE>``), MCAP topic otherwise, ULog topic (``name[i]`` for
instance i > 0). A cut last record and (tlog) each block of bytes skipped while
re-synchronising count as one message, bad. ULog vehicle_angular_velocity samples used
for an ATTITUDE are "used", the others "ignored".

Damage: every stretch of the file that could not be read is a `Damage(t_start_s,
t_end_s, what, lost)` in ``stats.damage`` (the log times of the good messages on either
side: every lost message's time is in [t_start_s, t_end_s]; +inf when the file ends in
it), and, where the file says how many messages it held (an MCAP's summary),
``stats.messages_lost`` counts the messages lost by topic (see `records`). How replay
tells how many samples it lost and where: the samples whose log time falls inside a
span are missing (for a 100 Hz log, about (t_end_s - t_start_s) * 100 - 1 of them per
span); a span to +inf is a cut end.

Errors: a missing, unreadable or unrecognised file raises `LogError` (a ConfigError)
with one line naming the file, from `open_log` itself (the format is checked there and
the first valid message is read before it returns); a read error later in the file
raises LogError from the iterator. Corrupt frames inside a file are counted
(``messages_bad``), reported (``damage``) and skipped, never raised.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Iterator

import numpy as np

from companion.core.config import ConfigError

from . import mcap_source, tlog, ulog
from .records import (KIND_FIELDS, KINDS, Damage, LogError, Record, SourceStats,
                      euler_zyx_from_quat, normalise_pwm)

FORMATS = (mcap_source, ulog, tlog)      # sniffed in this order
HEAD_BYTES = 65536                       # bytes read for format detection


def _check_args(vehicle, pwm_range_us, motor_map) -> None:
    if vehicle is not None and (len(vehicle) != 2 or not all(
            isinstance(v, (int, np.integer)) and 0 <= v <= 255 for v in vehicle)):
        raise ConfigError(f"vehicle {vehicle!r}: expected (system, component), ints 0..255")
    lo, hi = (float(x) for x in pwm_range_us)
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise ConfigError(f"pwm_range_us {pwm_range_us!r}: expected (min, max) us, min < max")
    if len(motor_map) != 4 or len(set(motor_map)) != 4 or not all(
            isinstance(c, (int, np.integer)) and 1 <= c <= 16 for c in motor_map):
        raise ConfigError(f"motor_map {motor_map!r}: expected 4 distinct output channels "
                          "1..16")


def _format_module(path: Path):
    if not path.exists():
        raise LogError(f"{path}: no such file")
    if path.is_dir():
        raise LogError(f"{path}: is a directory, not a log file")
    try:
        size = path.stat().st_size
        with path.open("rb") as fh:
            head = fh.read(HEAD_BYTES)
    except OSError as exc:
        raise LogError(f"{path}: {exc.strerror or exc}") from None
    if size == 0:
        raise LogError(f"{path}: empty file")
    for module in FORMATS:
        if module.sniff(head, size):
            return module
    raise LogError(f"{path}: not a MCAP, tlog or ULog file")


def detect_format(path: Path) -> str:
    """The format of a log file from its content: "mcap", "ulog" or "tlog"; LogError
    if it is none of them (or missing, a directory, unreadable, empty)."""
    return _format_module(Path(path)).FORMAT


def open_log(path, *, vehicle: tuple[int, int] | None = None,
             pwm_range_us: tuple[float, float] = (1000.0, 2000.0),
             motor_map: tuple[int, int, int, int] = (1, 2, 3, 4),
             ) -> tuple[Iterator[Record], SourceStats]:
    """Open a MCAP, tlog or ULog file: (lazy record iterator, stats filled as it runs).

    vehicle: (system, component) to take telemetry from; None = the one with the most
    non-GCS heartbeats (MAVLink logs). pwm_range_us: (min, max) PWM of the motor outputs,
    us. motor_map[i]: 1-based output channel that drives paper motor i+1.
    Raises LogError (missing, unreadable or unrecognised file), ConfigError (bad
    arguments)."""
    _check_args(vehicle, pwm_range_us, motor_map)
    path = Path(path)
    module = _format_module(path)
    vehicle = None if vehicle is None else (int(vehicle[0]), int(vehicle[1]))
    pwm = (float(pwm_range_us[0]), float(pwm_range_us[1]))
    mm = tuple(int(c) for c in motor_map)
    try:
        return module.open_source(path, vehicle, pwm, mm)
    except OSError as exc:
        raise LogError(f"{path}: {exc.strerror or exc}") from None


def read_all(path, **kwargs) -> tuple[list[Record], SourceStats]:
    """All records in a list, and the complete stats."""
    it, stats = open_log(path, **kwargs)
    return list(it), stats


__all__ = ["FORMATS", "KINDS", "KIND_FIELDS", "Damage", "LogError", "Record", "SourceStats",
           "detect_format", "euler_zyx_from_quat",
           "normalise_pwm", "open_log", "read_all"]

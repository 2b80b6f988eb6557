"""What replay reads from a log before reading it: the settings an own companion log
carries (its /config record: controller, payload, control rate, gain file) and the
log's extent from its ends (an MCAP's summary statistics, a tlog's first and last
record), for the progress bar and the samples lost at a log's end.

Input: the log's path (and its format, told by `companion.logs.source`). Output: plain
values; a damaged or foreign file gives the defaults ({}, 0 s, None), never an error:
the reader then reports the damage.
"""
from __future__ import annotations

import math
import os
from pathlib import Path

from companion.core.config import ConfigError
from companion.core.controllers import LINK_CONTROLLERS
from companion.link.framing import frame_length
from companion.core.gainfile import shipped_gain_files

DEFAULT_GAINS = "scenario2.json"
CONFIG_WITHIN = 64       # the companion writes /config among its first messages


def own_config(path: Path) -> dict:
    """The /config record of this project's companion log, or {}: looked for among the
    first messages only, decoding nothing else; a damaged file gives {} (the reader
    then reports the damage)."""
    from companion.logs.mcaplog import CHANNEL, json_loads, scan
    try:
        with path.open("rb") as fh:
            if fh.read(8) != b"\x89MCAP0\r\n":
                return {}
            fh.seek(0)
            seen = 0
            for ev in scan(fh, lambda topic, encoding: topic == "/config"):
                if ev[0] == CHANNEL:
                    continue
                if ev[3] is not None:
                    msg = json_loads(ev[3])
                    return msg if type(msg) is dict else {}
                seen += 1
                if seen >= CONFIG_WITHIN:
                    break
    except Exception:           # noqa: BLE001 - any damage: not read here
        return {}
    return {}


def own_settings(own: dict) -> tuple[dict, list[str]]:
    """The settings of an own log's /config that replay takes over (controller,
    payload_kg, control_hz, gains), each kept only when it is of a usable type and
    value; with a note for each that is not (a damaged or hand-edited record: the
    command-line default is used instead)."""
    good: dict = {}
    notes: list[str] = []
    for key, ok in (("controller", lambda v: v in LINK_CONTROLLERS),
                    ("payload_kg", lambda v: finite(v) and 0.0 <= v < 100.0),
                    ("control_hz", lambda v: finite(v) and 1.0 <= v <= 10_000.0),
                    ("gains", lambda v: isinstance(v, str) and v != "" and "\0" not in v)):
        if key not in own:
            continue
        v = own[key]
        if ok(v):
            good[key] = v
        else:
            notes.append(f"the log's /config {key} {v!r} is not usable: ignored")
    return good, notes


def finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def resolve_gains(arg: Path | None, own: dict) -> Path:
    """The gain file: the one given, else the one the own log names (if it exists
    here), else the shipped DEFAULT_GAINS."""
    if arg is not None:
        return arg
    try:
        if own.get("gains") and Path(own["gains"]).exists():
            return Path(own["gains"])
    except (OSError, ValueError):       # a name the system refuses: not that file
        pass
    for p in shipped_gain_files():
        if p.name == DEFAULT_GAINS:
            return p
    raise ConfigError(f"no gain file given and {DEFAULT_GAINS} is not installed")


def mcap_bounds(path: Path) -> tuple[float, float] | None:
    """(first, last) message log time of an MCAP, s, from its summary statistics; None
    when the summary cannot be read (a cut or damaged file)."""
    try:
        from mcap.reader import make_reader
        with path.open("rb") as fh:
            st = make_reader(fh).get_summary().statistics
            if st is None or st.message_count == 0:
                return None
            return st.message_start_time / 1e9, st.message_end_time / 1e9
    except Exception:           # noqa: BLE001 - not known
        return None


def _tlog_span(fh) -> float:
    """A tlog's first to last record timestamp, s; 0 when the last record is not whole."""
    first = int.from_bytes(fh.read(8), "big")
    size = fh.seek(0, os.SEEK_END)
    fh.seek(max(0, size - 4096))
    tail = fh.read()
    # the last record: [8-byte time][frame] ending exactly at the end
    for p in range(len(tail) - 8 - 8, -1, -1):
        n = frame_length(tail, p + 8)
        if n is not None and p + 8 + n == len(tail):
            last = int.from_bytes(tail[p:p + 8], "big")
            if 0 <= last - first <= 10 * 86400 * 1_000_000:
                return (last - first) / 1e6
    return 0.0


def log_span(path: Path, fmt: str) -> float:
    """The log's time span, s, from what can be read without reading the log: an MCAP's
    summary statistics, a tlog's first and last record timestamps; 0 when not known
    (a cut file, another format). Used for the progress bar."""
    if fmt == "mcap":
        b = mcap_bounds(path)
        return 0.0 if b is None else max(0.0, b[1] - b[0])
    if fmt == "tlog":
        try:
            with path.open("rb") as fh:
                return _tlog_span(fh)
        except Exception:       # noqa: BLE001 - no span, no bar: the replay goes on
            return 0.0
    return 0.0

"""MCAP log writer with JSON-schema channels (Foxglove opens them as they are).

Shell code: owns a file, written by mcap's own `mcap.writer.Writer` (LZ4 chunks of at
most 1 MiB, every index, the summary with statistics, CRCs). Messages are JSON objects
(orjson); each topic gets a JSON schema from the first message's keys (numbers,
strings, booleans, arrays). Chunks are flushed at
least every `flush_s` seconds of wall time, so a killed process loses at most that
much; `close()` writes the summary. An I/O error (full disk, a path that became
unwritable) is reported once on stderr and the log is disabled: logging never stops
the control loop.
"""
from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import orjson


def _jsonable(v: Any) -> Any:
    """v as JSON values: numpy to Python, tuples to lists, NaN and infinities to null
    (JSON has none). Exact type checks first: this runs on every field of every record."""
    t = type(v)
    if t is float:
        return v if math.isfinite(v) else None
    if t is int or t is str or t is bool or v is None:
        return v
    if t is dict:
        return {str(k): _jsonable(x) for k, x in v.items()}
    if t is list or t is tuple:
        return [_jsonable(x) for x in v]
    if t is np.ndarray:
        kind = v.dtype.kind
        if kind in "iub" or (kind == "f" and np.isfinite(v).all()):
            return v.tolist()                    # already Python ints, floats, bools
        return [_jsonable(x) for x in v.tolist()]
    if isinstance(v, (np.floating, float)):
        f = float(v)
        return f if math.isfinite(f) else None
    if isinstance(v, (np.bool_,)):
        return bool(v)
    if isinstance(v, (np.integer, int)):
        return int(v)
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    return v


def _dumps(v: Any) -> bytes:
    """Compact JSON of v (JSON values; orjson writes NaN and the infinities as null)."""
    return orjson.dumps(v)


def _schema_of(v: Any) -> dict:
    if isinstance(v, bool):
        return {"type": "boolean"}
    if isinstance(v, int):
        return {"type": "integer"}
    if isinstance(v, float) or v is None:
        return {"type": ["number", "null"]}
    if isinstance(v, str):
        return {"type": "string"}
    if isinstance(v, list):
        return {"type": "array", "items": _schema_of(v[0]) if v else {}}
    if isinstance(v, dict):
        return {"type": "object", "properties": {k: _schema_of(x) for k, x in v.items()}}
    return {}


class McapLog:
    def __init__(self, path: Path, profile: str = "lpvftc", flush_s: float = 0.5,
                 quiet: bool = False):
        """`quiet`: a failure is only kept in `error` (the caller reports it), not
        printed as "log disabled" (what a flight's log does: the flight goes on)."""
        self.path = Path(path)
        self.quiet = quiet
        self._fh = None
        self.flush_s = flush_s
        self._channels: dict[str, int] = {}
        self._last_flush = time.monotonic()
        self._seq = 0
        self.error = ""
        self.messages = 0
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fh = self.path.open("wb")
            # imported here: reading a log needs no writer
            from mcap.writer import CompressionType, Writer
            self._w = Writer(self._fh, compression=CompressionType.LZ4)
            self._w.start(profile=profile, library="lpvftc")
        except OSError as exc:
            self._fail(exc)

    def _fail(self, exc: OSError) -> None:
        self.error = f"{self.path}: {exc.strerror or exc}"
        if not self.quiet:
            print(f"log disabled: {self.error}", file=sys.stderr)
        self._w = None
        if self._fh is not None:
            try:
                self._fh.close()
            except OSError:
                pass

    @property
    def ok(self) -> bool:
        return self._w is not None

    def log(self, topic: str, t_s: float, msg: dict) -> None:
        """Write one message at log time t_s (seconds)."""
        if self._w is None:
            return
        try:
            data = _jsonable(msg)
            ch = self._channels.get(topic)
            if ch is None:
                schema = {"type": "object", "properties":
                          {k: _schema_of(v) for k, v in data.items()}}
                sid = self._w.register_schema(name=topic.strip("/").replace("/", "."),
                                              encoding="jsonschema",
                                              data=json.dumps(schema).encode())
                ch = self._w.register_channel(topic=topic, message_encoding="json",
                                              schema_id=sid)
                self._channels[topic] = ch
            self._add(ch, t_s, _dumps(data))
        except OSError as exc:
            self._fail(exc)

    def _add(self, ch: int, t_s: float, data: bytes) -> None:
        t_ns = int(max(0.0, t_s) * 1e9)
        self._w.add_message(ch, t_ns, data, t_ns, self._seq)
        self._seq += 1
        self.messages += 1
        now = time.monotonic()
        if now - self._last_flush >= self.flush_s:
            self._w.flush()
            self._last_flush = now

    def log_plain(self, topic: str, t_s: float, msg: dict) -> None:
        """`log` for a message of plain Python values only: float, int, bool, None and
        lists of them (a replay's estimate rows), without `log`'s conversion of each
        field: the same bytes (the encoder writes NaN and the infinities as the null
        that the conversion would make of them)."""
        if topic not in self._channels or self._w is None:
            self.log(topic, t_s, msg)
            return
        try:
            self._add(self._channels[topic], t_s, _dumps(msg))
        except OSError as exc:
            self._fail(exc)

    def close(self) -> None:
        if self._w is None:
            return
        try:
            self._w.finish()
            self._fh.close()
        except OSError as exc:
            self._fail(exc)
        self._w = None


# Reading (what other modules imported from here): the MCAP reader of the log sources.
from .mcap_source import CHANNEL, MESSAGE, read_messages  # noqa: E402,F401
from .mcap_source import loads as json_loads  # noqa: E402,F401


def scan(fh, want):
    """(CHANNEL, id, topic, message_encoding) per channel and (MESSAGE, channel_id,
    log_time_ns, payload or None) per message of the MCAP file open in `fh` (binary), in
    file order; the payload only for the channels where want(topic, encoding) is true.
    Damaged stretches are skipped (`mcap_source.mcap_events`)."""
    import mmap
    from .mcap_source import mcap_events
    try:
        data = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
    except (AttributeError, OSError, ValueError):     # not a file on disk, or empty
        fh.seek(0)
        data = fh.read()
    wanted: dict[int, bool] = {}
    try:
        for ev in mcap_events(data):
            if ev[0] is CHANNEL:
                wanted[ev[1]] = want(ev[2], ev[3])
                yield ev
            elif ev[0] is MESSAGE:
                yield ev if wanted.get(ev[1]) else (MESSAGE, ev[1], ev[2], None)
    finally:
        if isinstance(data, mmap.mmap):
            data.close()

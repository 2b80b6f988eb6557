"""MCAP log writer with JSON-schema channels (Foxglove opens them as they are).

Shell code: owns a file. Messages are JSON objects; each topic gets a JSON schema from
the first message's keys (numbers, strings, booleans, arrays). Chunks are flushed at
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
from mcap.writer import CompressionType, Writer


def _jsonable(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return [_jsonable(x) for x in v.tolist()]
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (np.floating, float)):
        f = float(v)
        return f if math.isfinite(f) else None      # JSON has no NaN: null
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (np.bool_,)):
        return bool(v)
    return v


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
    def __init__(self, path: Path, profile: str = "lpvftc", flush_s: float = 0.5):
        self.path = Path(path)
        self.flush_s = flush_s
        self._channels: dict[str, int] = {}
        self._last_flush = time.monotonic()
        self._seq = 0
        self.error = ""
        self.messages = 0
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fh = self.path.open("wb")
            self._w = Writer(self._fh, compression=CompressionType.LZ4)
            self._w.start(profile=profile, library="lpvftc")
        except OSError as exc:
            self._fail(exc)

    def _fail(self, exc: OSError) -> None:
        self.error = f"{self.path}: {exc.strerror or exc}"
        print(f"log disabled: {self.error}", file=sys.stderr)
        self._w = None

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
            t_ns = int(max(0.0, t_s) * 1e9)
            self._w.add_message(channel_id=ch, log_time=t_ns, publish_time=t_ns,
                                data=json.dumps(data, separators=(",", ":")).encode(),
                                sequence=self._seq)
            self._seq += 1
            self.messages += 1
            now = time.monotonic()
            if now - self._last_flush >= self.flush_s:
                self._w.flush()
                self._last_flush = now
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


def read_messages(path: Path):
    """Yield (topic, log_time_s, dict) from an MCAP file, also from one that was cut
    short by a kill (the stream reader stops at the last complete record)."""
    from mcap.exceptions import McapError
    from mcap.stream_reader import StreamReader
    from mcap.records import Channel, Message
    channels: dict[int, str] = {}
    with Path(path).open("rb") as fh:
        try:
            for rec in StreamReader(fh, skip_magic=False).records:
                if isinstance(rec, Channel):
                    channels[rec.id] = rec.topic
                elif isinstance(rec, Message):
                    yield channels.get(rec.channel_id, "?"), rec.log_time / 1e9, \
                        json.loads(rec.data)
        except (McapError, EOFError, ValueError, json.JSONDecodeError):
            return

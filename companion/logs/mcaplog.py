"""MCAP log writer with JSON-schema channels (Foxglove opens them as they are).

Shell code: owns a file. Messages are JSON objects; each topic gets a JSON schema from
the first message's keys (numbers, strings, booleans, arrays). Chunks are flushed at
least every `flush_s` seconds of wall time, so a killed process loses at most that
much; `close()` writes the summary. An I/O error (full disk, a path that became
unwritable) is reported once on stderr and the log is disabled: logging never stops
the control loop.
"""
from __future__ import annotations

import io
import json
import math
from math import hypot
import struct
import sys
import time
from operator import itemgetter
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


_json_dumps = json.JSONEncoder(separators=(",", ":"), check_circular=False).encode
_orjson_dumps = orjson.dumps


def _dumps(v: Any) -> bytes:
    """Compact JSON of v (JSON values, NaN and infinities as null): orjson, six times
    faster than json on the estimate records (the same numbers: both write the shortest
    text that reads back as the same float); json for what orjson refuses (an integer
    beyond 64 bits)."""
    try:
        return _orjson_dumps(v)
    except TypeError:
        return _json_dumps(_jsonable(v)).encode()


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
            # imported here: reading a log (replay's parent, its reader) needs no writer
            from .mcapwriter import Writer      # mcap's Writer's file, faster
            self._w = Writer(self._fh)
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


def read_messages(path: Path):
    """Yield (topic, log_time_s, dict) from an MCAP file, also from one that was cut
    short by a kill (the stream reader stops at the last complete record)."""
    from mcap.exceptions import McapError
    channels: dict[int, str] = {}
    with Path(path).open("rb") as fh:
        try:
            for ev in scan(fh, _everything):
                if ev[0] == CHANNEL:
                    channels[ev[1]] = ev[2]
                else:
                    yield channels.get(ev[1], "?"), ev[2] / 1e9, json_loads(ev[3])
        except (McapError, EOFError, ValueError, json.JSONDecodeError):
            return


def _everything(topic: str, encoding: str) -> bool:
    return True


_JSON_DECODER = json.JSONDecoder()          # json.loads' own decoder (no hooks)


_SCAN_ONCE = _JSON_DECODER.scan_once           # what its raw_decode calls


_orjson_loads = orjson.loads
_ORJSON_ERROR = orjson.JSONDecodeError
_DIGITS_AS_ZERO = bytes.maketrans(b"123456789", b"000000000")
_RUN19 = b"0" * 19


def _long_integer(data: bytes) -> bool:
    """Whether the JSON text holds an integer of 19 digits or more (one that orjson may
    read as a float): a run of 19 digits that is not a float's (a float's integer part
    has at most 16 digits in any writer's shortest form, and its run then meets a ".",
    an "e" or an "E"; a run after "." is a fraction)."""
    t = data.translate(_DIGITS_AS_ZERO)
    i = t.find(_RUN19)
    while i >= 0:
        j = i + 19
        n = len(t)
        while j < n and t[j] == 48:          # "0": the end of the run
            j += 1
        if (i == 0 or t[i - 1] != 46) and (j == n or t[j] not in b".eE"):
            return True
        i = t.find(_RUN19, j)
    return False


def json_loads(data: bytes):
    """json.loads(data) for a payload (bytes). orjson decodes it (five times faster) when
    it accepts it and holds no integer of 19 digits or more (`_long_integer`): what
    orjson accepts it reads as json does, but for integers beyond 64 bits (below -2**63
    or above 2**64 - 1), which it turns into floats. Anything else: a
    payload that opens like a JSON object, "{" and a non-zero byte (for which
    json.detect_encoding answers UTF-8), is decoded without that sniffing, and when the
    object ends the text (this project's payloads) without decode's whitespace and end
    checks (decode would return that same object); the rest goes to the decoder or
    json.loads itself, which raise as they do."""
    if type(data) is bytes and not _long_integer(data):
        try:
            return _orjson_loads(data)
        except _ORJSON_ERROR:
            pass
    if data[:1] == b"{" and len(data) > 1 and data[1]:
        s = data.decode("utf-8", "surrogatepass")
        try:
            obj, end = _SCAN_ONCE(s, 0)
        except StopIteration:
            end = -1
        if end == len(s):
            return obj
        return _JSON_DECODER.decode(s)
    return json.loads(data)


# Below this magnitude no float of orjson's comes from an integer token (orjson reads
# the integers of 64 bits, -2**63 .. 2**64 - 1, as ints, only those beyond as floats, all
# of magnitude 2**63 or more).
PLAIN_MAX = 9.2e18


def plain_reader(fields, list_fields=()):
    """A function of a payload (bytes) that returns json.loads(data) when that is a
    JSON object whose values are all numbers (bools included) of magnitude below
    9.2e18, but those of `list_fields`, which are lists of such numbers (with
    list_fields, the object's keys must be `fields`, in any order), and None for
    anything else (the caller decodes it the general way). Such a payload is orjson's
    without `json_loads`' scan of the text for long integers (orjson reads it as json
    does: an integer beyond 64 bits, the only difference, would have become a float of
    magnitude 2**63 or more in it), and it holds no null. One math.hypot of the values
    checks them all (it raises on anything but a number, or an int too large for a
    float); a third of the cost of `json_loads` and of looking for "null" in the text,
    on the hot MAVLink records."""
    fields = tuple(fields)
    list_fields = tuple(list_fields)
    loads, error, limit = _orjson_loads, _ORJSON_ERROR, PLAIN_MAX
    failed = (error, TypeError, ValueError, OverflowError, KeyError)
    if not list_fields:
        def read(data):
            try:
                d = loads(data)
                if type(d) is dict and hypot(*d.values()) < limit:
                    return d
            except failed:
                pass
            return None
        return read
    scalars = tuple(f for f in fields if f not in list_fields)
    n = len(scalars) + len(list_fields)
    if not scalars:
        pick = (lambda d: ())
    elif len(scalars) == 1:
        pick = (lambda d, f=scalars[0]: (d[f],))
    else:
        pick = itemgetter(*scalars)

    def read_lists(data):
        try:
            d = loads(data)
            if type(d) is dict and len(d) == n:
                values = list(pick(d))
                for f in list_fields:
                    v = d[f]
                    if type(v) is not list:
                        return None
                    values += v
                if hypot(*values) < limit:
                    return d
        except failed:
            pass
        return None
    return read_lists


# --------------------------------------------------------------------------- reading
#
# `scan` yields what mcap's StreamReader(fh, skip_magic=False).records yields, reduced to
# the two record types a reader of these logs needs, and raises what it raises, but about
# ten times faster on a log of this project: the records are cut out of each chunk with
# struct, and the payload of a message is not copied unless its channel is wanted. Each
# chunk (and each record outside chunks) is checked completely before any of its
# records is passed on; anything the fast path does not vouch for (a cut, a damaged
# chunk, a length that does not add up, an unusual compression) hands the file to
# mcap's own reader, which starts again from the beginning and skips the records
# already passed on, so that a damaged file ends exactly where and how it did.

CHANNEL, MESSAGE = "channel", "message"
MCAP_MAGIC = b"\x89MCAP0\r\n"
_OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK, _OP_MESSAGE_INDEX = 2, 3, 4, 5, 6, 7
_RECORD_SIZE_LIMIT = 4 * 2**30        # StreamReader's default record_size_limit
_HEAD = struct.Struct("<BQ")          # opcode, record length
# _HEAD, then a Message's channel id, sequence, log time (publish time follows)
_HEAD_MSG = struct.Struct("<BQHIQ")
_CHUNK = struct.Struct("<QQQII")      # start, end, uncompressed size, crc, compression length
_U16_U16_U32 = struct.Struct("<HHI")
_U16_U32 = struct.Struct("<HI")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")


class _Unsure(Exception):
    """The fast path does not vouch for this part of the file."""


class _Exact(io.BytesIO):
    """One record's bytes for mcap's record parsers: a read that would go past its end
    (where StreamReader would read on into the next record) is not vouched for."""

    def read(self, n=-1):
        data = super().read(n)
        if n is None or n < 0 or len(data) != n:
            raise _Unsure("read past the record")
        return data


def scan(fh, want):
    """Yield, in file order, (CHANNEL, id, topic, message_encoding) for each Channel
    record and (MESSAGE, channel_id, log_time_ns, data) for each Message record of the
    MCAP file open in `fh` (binary, at its start), exactly as mcap's
    StreamReader(fh, skip_magic=False).records reads them, and raising what it raises.
    `data` is the payload (bytes) when want(topic, message_encoding) of the message's
    channel (as registered before the message) is true, else None."""
    for block in scan_blocks(fh, want):
        yield from block


def scan_blocks(fh, want):
    """`scan`'s events, in sequences (a chunk's events at a time, one at a time where
    mcap's reader reads): for a reader that loops over them itself."""
    emitted = 0
    blocks = _fast_blocks(fh, want)
    try:
        while True:
            try:
                block = next(blocks)
            except StopIteration:
                return
            except Exception:      # noqa: BLE001 - _Unsure, a read error, a damaged chunk
                break
            emitted += len(block)
            yield block
    finally:
        blocks.close()
    for ev in _reader_records(fh, want, emitted):
        yield (ev,)


def _reader_records(fh, want, skip: int):
    """`scan` by mcap's StreamReader, from the start, leaving out the first `skip`
    events (those the fast path passed on)."""
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader
    fh.seek(0)
    wanted: dict[int, bool] = {}
    for rec in StreamReader(fh, skip_magic=False).records:
        if isinstance(rec, Channel):
            wanted[rec.id] = want(rec.topic, rec.message_encoding)
            ev = CHANNEL, rec.id, rec.topic, rec.message_encoding
        elif isinstance(rec, Message):
            ev = (MESSAGE, rec.channel_id, rec.log_time,
                  rec.data if wanted.get(rec.channel_id) else None)
        else:
            continue
        if skip:
            skip -= 1
        else:
            yield ev


def _fast_blocks(fh, want):
    """Lists of `scan` events, one per top-level record; raises _Unsure (or whatever a
    damaged input raises) where StreamReader might read anything else."""
    from mcap.data_stream import ReadDataStream
    from mcap.opcode import Opcode
    from mcap import records as R
    parsers = {Opcode.ATTACHMENT: R.Attachment, Opcode.ATTACHMENT_INDEX: R.AttachmentIndex,
               Opcode.CHANNEL: R.Channel, Opcode.CHUNK_INDEX: R.ChunkIndex,
               Opcode.DATA_END: R.DataEnd, Opcode.FOOTER: R.Footer, Opcode.HEADER: R.Header,
               Opcode.METADATA: R.Metadata, Opcode.METADATA_INDEX: R.MetadataIndex,
               Opcode.SCHEMA: R.Schema, Opcode.STATISTICS: R.Statistics,
               Opcode.SUMMARY_OFFSET: R.SummaryOffset}
    wanted: dict[int, bool] = {}
    read = fh.read
    if read(8) != MCAP_MAGIC:
        raise _Unsure("magic")
    while True:
        head = read(9)
        if len(head) != 9:
            raise _Unsure("cut before a record")
        op, length = _HEAD.unpack(head)
        if length > _RECORD_SIZE_LIMIT:
            raise _Unsure("record length")
        body = read(length)
        if len(body) != length:
            raise _Unsure("cut record")
        if op == _OP_CHUNK:
            yield _chunk_events(body, want, wanted)
        elif op == _OP_MESSAGE:
            yield _records_events(_HEAD.pack(op, length) + body, want, wanted)
        elif op == _OP_MESSAGE_INDEX:
            # MessageIndex.read: channel id, byte length, then (time, offset) pairs
            # while inside that length; it must end inside the record.
            if length < 6:
                raise _Unsure("message index")
            (n,) = _U32.unpack_from(body, 2)
            if 6 + -(-n // 16) * 16 > length:
                raise _Unsure("message index")
        elif op in parsers:
            stream = ReadDataStream(_Exact(body))
            rec = parsers[op].read(stream)       # raises where it would read past the end
            if op == _OP_CHANNEL:
                wanted[rec.id] = want(rec.topic, rec.message_encoding)
                yield [(CHANNEL, rec.id, rec.topic, rec.message_encoding)]
            elif op == _OP_FOOTER:
                if read(8) != MCAP_MAGIC:
                    raise _Unsure("end magic")
                return
        # unknown opcodes are skipped, as StreamReader does


def _chunk_events(body: bytes, want, wanted: dict) -> list:
    """Chunk.read and breakup_chunk of one chunk record."""
    if len(body) < 32:
        raise _Unsure("chunk header")
    _, _, size, _, n_comp = _CHUNK.unpack_from(body, 0)
    p = 32 + n_comp
    if p + 8 > len(body):
        raise _Unsure("chunk header")
    compression = str(body[32:p], "utf-8")
    (n_data,) = _U64.unpack_from(body, p)
    p += 8
    if p + n_data > len(body):
        raise _Unsure("chunk data")
    data = body[p:p + n_data]
    if compression == "lz4":
        import lz4.frame
        data = lz4.frame.decompress(data)
    elif compression == "zstd":
        import zstandard
        data = zstandard.decompress(data, size)
    return _records_events(data, want, wanted)


def _records_events(buf: bytes, want, wanted: dict) -> list:
    """breakup_chunk's loop over the records of `buf`: Channel and Schema records are
    parsed field by field (the next record starts where they end), a Message takes its
    length, other records are skipped by their length."""
    out = []
    n = len(buf)
    p = 0
    unpack_head = _HEAD.unpack_from
    unpack_head_msg = _HEAD_MSG.unpack_from
    append = out.append
    while p < n:
        if p + 23 <= n:             # a Message's head and fields, whatever the record is
            op, length, cid, _, log_time = unpack_head_msg(buf, p)
        elif p + 9 > n:
            raise _Unsure("cut record head")
        else:
            op, length = unpack_head(buf, p)
        p += 9
        if op == _OP_MESSAGE:
            end = p + length
            if length < 22 or end > n:      # (so the 23 bytes above were there)
                raise _Unsure("message length")
            append((MESSAGE, cid, log_time, buf[p + 22:end] if wanted.get(cid) else None))
            p = end
        elif op == _OP_CHANNEL:
            if p + 8 > n:
                raise _Unsure("channel")
            cid, _, k = _U16_U16_U32.unpack_from(buf, p)
            p, topic = _string(buf, p + 8, k)
            p, encoding = _string(buf, p + 4, _length(buf, p))
            m_end = p + 4 + _length(buf, p)
            p += 4
            while p < m_end:                     # metadata: key, value strings
                p, _ = _string(buf, p + 4, _length(buf, p))
                p, _ = _string(buf, p + 4, _length(buf, p))
            wanted[cid] = want(topic, encoding)
            out.append((CHANNEL, cid, topic, encoding))
        elif op == _OP_SCHEMA:
            if p + 6 > n:
                raise _Unsure("schema")
            _, k = _U16_U32.unpack_from(buf, p)
            p, _ = _string(buf, p + 6, k)            # name
            p, _ = _string(buf, p + 4, _length(buf, p))     # encoding
            p += 4 + _length(buf, p)                 # data
            if p > n:
                raise _Unsure("schema data")
        else:
            if length and p + length > n:
                raise _Unsure("record length")
            p += length
    return out


def _length(buf: bytes, p: int) -> int:
    if p + 4 > len(buf):
        raise _Unsure("cut length")
    return _U32.unpack_from(buf, p)[0]


def _string(buf: bytes, p: int, k: int) -> tuple[int, str]:
    """(end, the k-byte UTF-8 string at p): read_prefixed_string after its length."""
    if p + k > len(buf):
        raise _Unsure("cut string")
    return p + k, str(buf[p:p + k], "utf-8")

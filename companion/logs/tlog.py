"""tlog reader: a sequence of [8-byte big-endian timestamp, us][MAVLink 1 or 2 frame].

Shell code (owns the file). The records are framed here (`link.framing.frame_length`,
the CRC of each frame with its message's CRC extra byte), and only the vehicle's
messages that replay converts are decoded: those whose fields are all numbers to the
values pymavlink's decode gives, by its generated definitions (each message class's
struct `unpacker`, field `orders` and `lengths`: `_value_decoders`), the others by
pymavlink's public `MAVLink.decode`. No pymavlink parser state is used or set.
t_s = tlog timestamp (s) relative to the first valid message.

What counts as bad, one message each:
- a framed record whose frame fails its CRC or has an unknown message id, when the next
  record starts where it ends (what pymavlink reads as one BAD_DATA);
- a block of bytes that frames no valid record, skipped up to the next record whose
  frame is CRC-valid (re-synchronising);
- a file that ends inside a record ("truncated").
Each maximal run of bad input between two valid messages is one `records.Damage`
(`stats.damage`), spanning the log times of the valid messages on either side.

Vehicle: ``vehicle=None`` selects the (system, component) with the most HEARTBEATs of a
type other than GCS (6) and onboard controller (18), found by a scan of the raw bytes
for CRC-valid HEARTBEAT frames before the stream starts (fallback: the source of the
most ATTITUDE frames). Messages of every other source are counted in
``stats.other_sources`` ("sys/comp" -> count) and in ``stats.ignored`` under their type.
"""
from __future__ import annotations

import mmap
import re
import struct
from collections import Counter
from itertools import chain
from operator import itemgetter
from pathlib import Path
from typing import Iterator

from companion.link.framing import (CRC_BYTES, HEADER_V1, HEADER_V2, MAVLINK1_STX,
                                    MAVLINK2_STX, MAVLINK_IFLAG_SIGNED,
                                    frame_length)

from .mavlink_handler import DECODED, PASS_THROUGH, MavlinkHandler
from .records import Clock, DamageLog, LogError, Record, SourceStats

FORMAT = "tlog"
MAV_TYPE_GCS = 6
MAV_TYPE_ONBOARD_CONTROLLER = 18
TLOG_SYNC_SCAN_BYTES = 4096     # offsets tried to find two consecutive tlog records
TLOG_SYNC_MAX_DT_US = 86_400_000_000   # consecutive tlog timestamps closer than 1 day
STAMP_BYTES = 8
BAD = "BAD_DATA"                # the type of a bad event (pymavlink's name for it)


def _mavlink2_module():
    # The MAVLink 2 parser reads MAVLink 1 frames too; using it directly leaves
    # pymavlink's global dialect (mavutil.mavlink, MAVLINK20) untouched.
    from pymavlink.dialects.v20 import ardupilotmega
    return ardupilotmega


def _crc_function():
    """crc(data, accumulator) -> CRC-16/MCRF4XX (MAVLink's X.25): fastcrc's, what
    pymavlink uses when installed, else pymavlink's x25crc."""
    try:
        from fastcrc import crc16
        return crc16.mcrf4xx
    except ImportError:
        from pymavlink.generator.mavcrc import x25crc

        def crc(data: bytes, acc: int) -> int:
            c = x25crc()
            c.crc = acc
            c.accumulate(data)
            return c.crc
        return crc


# --------------------------------------------------------------------------- detection


def sniff(head: bytes, file_size: int) -> bool:
    """Two consecutive [8-byte timestamp][frame] records with timestamps within a day
    (or a single record filling the file), at one of the first offsets."""
    n = len(head)
    for off in range(0, min(n, TLOG_SYNC_SCAN_BYTES)):
        if off + 11 > n:
            break
        flen = frame_length(head, off + STAMP_BYTES)
        if flen is None:
            continue
        nxt = off + STAMP_BYTES + flen
        if nxt == file_size:
            return True
        if nxt + 11 <= n and frame_length(head, nxt + STAMP_BYTES) is not None:
            t1 = int.from_bytes(head[off:off + 8], "big")
            t2 = int.from_bytes(head[nxt:nxt + 8], "big")
            if abs(t2 - t1) < TLOG_SYNC_MAX_DT_US:
                return True
    return False


# --------------------------------------------------------------------------- vehicle


def _scan_frames(buf, msgid: int, payload_len: int, crc_extra: int) -> Iterator[tuple]:
    """(sys, comp, payload padded to payload_len) of every CRC-valid frame of one
    message id found anywhere in buf (MAVLink 1 and 2; unsynchronised, so a damaged log
    is scanned as well as a clean one)."""
    crc = _crc_function()
    extra = bytes([crc_extra])

    def crc_ok(start: int, end: int) -> bool:
        return end + 2 <= len(buf) and \
            crc(extra, crc(bytes(buf[start:end]), 0xFFFF)) == buf[end] | (buf[end + 1] << 8)

    # One pass over buf for every candidate head (MAVLink 1: STX, payload_len; MAVLink 2
    # trims trailing zero bytes: STX, 1..payload_len; a length byte is never a STX, so
    # the matches do not overlap), then the frames in the order of a search per head:
    # MAVLink 1 first, then MAVLink 2 by length, each in file order.
    heads = re.compile(b"\\x%02x\\x%02x|\\x%02x[\\x01-\\x%02x]"
                       % (MAVLINK1_STX, payload_len, MAVLINK2_STX, payload_len))
    found = []
    size = len(buf)
    for match in heads.finditer(buf):
        i = match.start()
        if buf[i] == MAVLINK1_STX:
            if i + 8 + payload_len <= size and buf[i + 5] == msgid \
                    and crc_ok(i + 1, i + 6 + payload_len):
                found.append(((0, i), buf[i + 3], buf[i + 4],
                              bytes(buf[i + 6:i + 6 + payload_len])))
        else:
            n = buf[i + 1]
            if i + 12 + n <= size and buf[i + 2] & 0xFE == 0 \
                    and buf[i + 7] | (buf[i + 8] << 8) | (buf[i + 9] << 16) == msgid \
                    and crc_ok(i + 1, i + 10 + n):
                payload = bytes(buf[i + 10:i + 10 + n]).ljust(payload_len, b"\x00")
                found.append(((n, i), buf[i + 5], buf[i + 6], payload))
    found.sort(key=lambda f: f[0])
    for _, sysid, comp, payload in found:
        yield sysid, comp, payload


def select_vehicle(buf, notes: list[str]) -> tuple[int, int]:
    """The vehicle of a tlog held in buf (see the module doc); a note says why."""
    mod = _mavlink2_module()
    hb_cls = mod.MAVLink_heartbeat_message
    hbs: Counter = Counter()
    others: Counter = Counter()
    for sysid, comp, payload in _scan_frames(buf, hb_cls.id, 9, hb_cls.crc_extra):
        mav_type = payload[4]
        if mav_type in (MAV_TYPE_GCS, MAV_TYPE_ONBOARD_CONTROLLER):
            others[(sysid, comp, mav_type)] += 1
        else:
            hbs[(sysid, comp)] += 1
    if hbs:
        best = min(hbs, key=lambda k: (-hbs[k], k))
        also = [f"{s}/{c} ({n})" for (s, c), n in hbs.most_common() if (s, c) != best]
        also += [f"{s}/{c} type {t} ({n})" for (s, c, t), n in others.most_common()]
        notes.append(f"vehicle {best[0]}/{best[1]} selected: {hbs[best]} heartbeats"
                     + (f"; other heartbeats: {', '.join(also)}" if also else ""))
        return best
    att_cls = mod.MAVLink_attitude_message
    atts = Counter((s, c) for s, c, _ in _scan_frames(buf, att_cls.id, 28, att_cls.crc_extra))
    if atts:
        best = min(atts, key=lambda k: (-atts[k], k))
        notes.append(f"no vehicle HEARTBEAT: vehicle {best[0]}/{best[1]} selected by its "
                     f"{atts[best]} ATTITUDE messages")
        return best
    notes.append("no vehicle HEARTBEAT nor ATTITUDE found: vehicle 1/1 assumed")
    return (1, 1)


# --------------------------------------------------------------------------- decoding


_NO_STAMP = object()        # a vehicle message without time_boot_ms, not converted


class _Stamp:
    """A vehicle message replay does not convert, reduced to its time_boot_ms (for the
    restart rule)."""
    __slots__ = ("time_boot_ms",)

    def __init__(self, time_boot_ms: int):
        self.time_boot_ms = time_boot_ms


def _time_boot_offsets(mavlink_map: dict) -> dict[int, int]:
    """msgid -> byte offset of the uint32 time_boot_ms in the payload (wire order), for
    every message that has one."""
    out = {}
    for msgid, cls in mavlink_map.items():
        names = list(getattr(cls, "ordered_fieldnames", ()))
        if "time_boot_ms" not in names:
            continue
        codes = re.findall(r"\d*[a-zA-Z?]", cls.unpacker.format.lstrip("<"))
        k = names.index("time_boot_ms")
        if len(codes) != len(names) or codes[k] != "I":
            continue                       # not the plain layout: decoded in full instead
        out[msgid] = struct.calcsize("<" + "".join(codes[:k]))
    return out


def _value_decoders(mod, wanted: frozenset) -> dict:
    """msgid -> (struct, reorder) for the `wanted` types whose fields are all numbers (no
    char or byte arrays: those pymavlink's message constructors convert): the values of
    a payload as pymavlink's decode gives them, in its `fieldnames` order, by its own
    definitions: the class's struct (`unpacker`, wire order, the payload zero-extended to
    its size), then its `orders` and `lengths` (an array field as a list). reorder is
    None when the wire order is the fieldnames order."""
    out = {}
    for msgid, cls in mod.mavlink_map.items():
        if cls.msgname not in wanted or "s" in cls.unpacker.format or "char" in cls.fieldtypes:
            continue
        orders, lengths = list(cls.orders), list(cls.lengths)
        if len(orders) != len(cls.fieldnames):
            continue
        if all(n == 1 for n in lengths):
            reorder = None if orders == list(range(len(orders))) else \
                (lambda t, o=orders: tuple(t[k] for k in o)) if len(orders) == 1 \
                else itemgetter(*orders)
        else:
            spans = [(sum(lengths[:o]), lengths[o]) for o in orders]

            def reorder(t, spans=spans):
                return tuple(t[a] if n == 1 else list(t[a:a + n]) for a, n in spans)
        out[msgid] = (cls.unpacker, reorder)
    return out


# How a valid frame of the vehicle is passed on, by message id.
_DECODE_VALUES, _DECODE_PYMAVLINK, _DECODE_STAMP, _DECODE_NOTHING = range(4)
_TABLES: dict = {}


def _table(mod, wanted: frozenset) -> dict:
    """msgid -> (type name, CRC extra byte, how it is passed on, what that needs):
    _DECODE_VALUES (a `_value_decoders` decoder), _DECODE_PYMAVLINK (a wanted type, or
    time_boot_ms not at a plain offset), _DECODE_STAMP (the byte offset of time_boot_ms
    in the payload), _DECODE_NOTHING."""
    key = (mod.__name__, wanted)
    if key in _TABLES:
        return _TABLES[key]
    tb_off = _time_boot_offsets(mod.mavlink_map)
    values = _value_decoders(mod, wanted)
    table = {}
    for k, c in mod.mavlink_map.items():
        if k in values:
            how, arg = _DECODE_VALUES, values[k]
        elif c.msgname in wanted or ("time_boot_ms" in getattr(c, "ordered_fieldnames", ())
                                     and k not in tb_off):
            how, arg = _DECODE_PYMAVLINK, None
        elif k in tb_off:
            how, arg = _DECODE_STAMP, tb_off[k]
        else:
            how, arg = _DECODE_NOTHING, None
        table[k] = (c.msgname, bytes([c.crc_extra]), how, arg)
    _TABLES[key] = table
    return table


# --------------------------------------------------------------------------- framing


_HEAD_V1 = struct.Struct(">QBBBBBB")     # stamp; STX, len, seq, sys, comp, id
_HEAD_V2 = struct.Struct(">QBBBBBBBBBB")  # stamp; STX, len, incompat, compat, seq, sys,
                                          # comp, id (3 bytes, little-endian)
_STX = re.compile(b"[\\xfd\\xfe]")


class _Framer:
    """The records of a tlog held in `data` (bytes or mmap), framed: `frame(pos)` tells
    what starts at pos."""

    def __init__(self, data, table: dict):
        self.data = data
        self.n = len(data)
        self.table = table
        self.crc = _crc_function()

    def frame(self, pos: int) -> tuple | None:
        """(stamp us, sys, comp, msgid, payload start, payload end, record end, CRC ok
        and known id) of the record at pos, or None if no whole frame starts at pos + 8."""
        data, f0 = self.data, pos + STAMP_BYTES
        flen = frame_length(data, f0)
        if flen is None or f0 + flen > self.n:
            return None
        if data[f0] == MAVLINK2_STX:
            if flen < HEADER_V2 + CRC_BYTES:
                return None
            ts, _, ln, incompat, _, _, sysid, comp, m0, m1, m2 = _HEAD_V2.unpack_from(data, pos)
            msgid = m0 | (m1 << 8) | (m2 << 16)
            p0 = f0 + HEADER_V2
            if incompat & ~MAVLINK_IFLAG_SIGNED:
                return ts, sysid, comp, msgid, p0, p0 + ln, f0 + flen, False
        else:
            if flen < HEADER_V1 + CRC_BYTES:
                return None
            ts, _, ln, _, sysid, comp, msgid = _HEAD_V1.unpack_from(data, pos)
            p0 = f0 + HEADER_V1
        p1 = p0 + ln
        inf = self.table.get(msgid)
        ok = inf is not None and self.crc(inf[1], self.crc(data[f0 + 1:p1], 0xFFFF)) == \
            data[p1] | (data[p1 + 1] << 8)
        return ts, sysid, comp, msgid, p0, p1, f0 + flen, ok

    def resync(self, pos: int) -> int | None:
        """The first offset after pos where a record with a valid frame starts, or None."""
        for m in _STX.finditer(self.data, pos + 1 + STAMP_BYTES):
            q = m.start() - STAMP_BYTES
            f = self.frame(q)
            if f is not None and f[7]:
                return q
        return None


def _decode(data, f0: int, f, inf, decode):
    """The message passed on for a valid frame of the vehicle (see `_table`), or raises
    what pymavlink's decode raises."""
    _, _, _, _, p0, p1, end, _ = f
    how, arg = inf[2], inf[3]
    if how == _DECODE_VALUES:
        unpacker, reorder = arg
        if p1 - p0 >= unpacker.size:
            vals = unpacker.unpack_from(data, p0)
        else:                                   # MAVLink 2 trims trailing zeros
            vals = unpacker.unpack(bytes(data[p0:p1]).ljust(unpacker.size, b"\x00"))
        return vals if reorder is None else reorder(vals)
    if how == _DECODE_PYMAVLINK:
        return decode(bytearray(data[f0:end]))
    if how == _DECODE_STAMP:
        o = p0 + arg                            # the uint32, zero-extended
        return _Stamp(int.from_bytes(bytes(data[o:min(o + 4, p1)]).ljust(4, b"\x00"),
                                     "little"))
    return _NO_STAMP


def frames(data, table: dict) -> Iterator[tuple]:
    """The records of the tlog in `data`, in file order: (pos, end, frame) per record
    with a valid frame (`_Framer.frame`'s tuple; its last item False for an id the
    dialect does not know, whose CRC cannot be checked, taken where the next record
    starts where it ends), (pos, end, None, why) per bad part: a framed record whose
    CRC fails, when the next record starts where it ends; a block of bytes up to the
    next valid record; the cut tail of the file."""
    fr = _Framer(data, table)
    n, pos = fr.n, 0
    while pos < n:
        f = fr.frame(pos)
        if f is not None and f[7]:
            yield pos, f[6], f
            pos = f[6]
            continue
        nxt = None if f is None else f[6]
        if f is not None and (nxt == n or fr.frame(nxt) is not None):
            if f[3] not in table:       # no CRC extra to check it by: passed on, as
                yield pos, nxt, f       # pymavlink does (an UNKNOWN_<id> message)
            else:
                yield pos, nxt, None, f"invalid CRC (msgid {f[3]}) at byte {pos}"
            pos = nxt
            continue
        q = fr.resync(pos)
        if q is None:
            yield pos, n, None, f"file ends inside a record at byte {pos}"
            return
        yield pos, q, None, f"{q - pos} bytes skipped at byte {pos}"
        pos = q


def tlog_events(data, vehicle: tuple[int, int], wanted: frozenset = DECODED
                ) -> Iterator[tuple]:
    """(type, t_s, src, message) per valid record of the tlog in `data`, in file order:
    message = the values tuple, a pymavlink message, a `_Stamp` or `_NO_STAMP` for the
    vehicle's, None for other sources'; and (BAD, t_s or None, bytes, why) per bad part
    of `frames` (for a whole frame: its record's stamp and the frame's bytes, as
    pymavlink's BAD_DATA holds them; else None and the bytes skipped)."""
    mod = _mavlink2_module()
    decode = mod.MAVLink(None, srcSystem=255, srcComponent=0).decode
    table = _table(mod, wanted)
    for ev in frames(data, table):
        pos, end, f = ev[0], ev[1], ev[2]
        if f is None:
            if ev[3].startswith("invalid"):     # a whole frame: its stamp, its bytes
                yield BAD, int.from_bytes(data[pos:pos + 8], "big") * 1e-6, \
                    end - pos - STAMP_BYTES, ev[3]
            else:
                yield BAD, None, end - pos, ev[3]
            continue
        ts, sysid, comp, msgid = f[0], f[1], f[2], f[3]
        inf = table.get(msgid) or (f"UNKNOWN_{msgid}", b"", _DECODE_NOTHING, None)
        if (sysid, comp) != vehicle:
            yield inf[0], ts * 1e-6, (sysid, comp), None
            continue
        try:
            if inf[2] == _DECODE_VALUES and f[5] - f[4] >= inf[3][0].size:
                unpacker, reorder = inf[3]          # _decode's common case, inline
                msg = unpacker.unpack_from(data, f[4])
                if reorder is not None:
                    msg = reorder(msg)
            else:
                msg = _decode(data, pos + STAMP_BYTES, f, inf, decode)
        except Exception as exc:        # noqa: BLE001 - pymavlink's to judge
            yield BAD, ts * 1e-6, end - pos, f"{type(exc).__name__} at byte {pos}"
            continue
        yield inf[0], ts * 1e-6, vehicle, msg


# --------------------------------------------------------------------------- records


def _open_data(path: Path):
    try:
        fh = path.open("rb")
        try:
            return fh, mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
        except ValueError:                  # an empty file cannot be mapped
            return fh, b""
    except OSError as exc:
        raise LogError(f"{path}: {exc.strerror or exc}") from None


class _TlogRecords:
    """The record stream of one tlog: the events of `tlog_events` through the
    MavlinkHandler, counted into the stats."""

    def __init__(self, stats: SourceStats, handler: MavlinkHandler):
        self.stats, self.handler = stats, handler
        self.damage = DamageLog(stats)
        self.clock = Clock(relative=True)
        self.specs: dict[str, tuple] = {}
        self.classes = {c.msgname: c for c in _mavlink2_module().mavlink_map.values()}
        self.bad_frames = self.bad_bytes = self.skips = self.skipped_bytes = 0
        self.cut = 0

    def bad(self, t_raw, nbytes: int, why: str) -> None:
        st = self.stats
        st.messages_total += 1
        if why.startswith("file ends"):
            self.cut = nbytes
        elif t_raw is None:
            self.skips += 1
            self.skipped_bytes += nbytes
        else:
            self.bad_frames += 1
            self.bad_bytes += nbytes
        was_open = self.damage.open
        self.damage.damaged(why, self.clock.last)
        if was_open:                    # the stretch counted once; each bad part too
            st.messages_bad += 1

    def records(self, events) -> Iterator[Record]:
        st, handler, clock = self.stats, self.handler, self.clock
        other, ignored = st.other_sources, st.ignored
        for mtype, t_raw, src, msg in events:
            if mtype is BAD:
                self.bad(t_raw, src, msg)
                continue
            st.messages_total += 1
            t = clock(t_raw)
            if self.damage.open:
                self.damage.good(t)
            if msg is None:             # not the vehicle's
                key = f"{src[0]}/{src[1]}"
                other[key] = other.get(key, 0) + 1
                ignored[mtype] = ignored.get(mtype, 0) + 1
            elif type(msg) is tuple:    # the vehicle's, decoded to values
                spec = self.specs.get(mtype)
                if spec is None:
                    spec = self.specs[mtype] = handler.value_spec(
                        mtype, self.classes[mtype].fieldnames)
                yield from handler.handle_values(t, mtype, msg, spec)
            elif msg is _NO_STAMP or type(msg) is _Stamp:   # the vehicle's, not converted
                if msg is not _NO_STAMP:
                    r = handler.time_boot(t, mtype, msg.time_boot_ms)
                    if r is not None:
                        yield r
                ignored[mtype] = ignored.get(mtype, 0) + 1
            else:
                yield from handler.handle(t, mtype, msg)

    def finish(self) -> None:
        st, notes = self.stats, self.stats.notes
        self.damage.finish()
        st.duration_s = self.clock.duration_s
        if self.cut:
            notes.append(f"file ends inside a record ({self.cut} bytes left): truncated, "
                         "counted as one bad message")
        if self.bad_frames:
            notes.append(f"{self.bad_frames} corrupt frames (BAD_DATA) skipped, "
                         f"{self.bad_bytes} bytes")
        if self.skips:
            notes.append(f"{self.skips} unparseable blocks skipped while re-synchronising "
                         f"on the next valid record, {self.skipped_bytes} bytes (each "
                         "counted as one bad message)")
        if st.other_sources:
            notes.append("messages of other sources ignored: " + ", ".join(
                f"{k} ({v})" for k, v in sorted(st.other_sources.items())))
        if self.clock.note():
            notes.append(self.clock.note())
        self.handler.finish()


def open_source(path: Path, vehicle, pwm_range_us, motor_map):
    """(lazy record iterator, stats) of a tlog; LogError if it holds no valid message."""
    fh, data = _open_data(path)
    notes: list[str] = []
    try:
        if vehicle is None:
            vehicle = select_vehicle(data, notes)
        events = tlog_events(data, vehicle)
        head = []
        for ev in events:                   # read up to the first valid message now
            head.append(ev)
            if ev[0] is not BAD:
                break
        else:
            raise LogError(f"{path}: no valid MAVLink message: not a MCAP, tlog or ULog "
                           "file")
    except BaseException:
        _close(fh, data)
        raise
    stats = SourceStats(format=FORMAT, vehicle=vehicle, notes=notes)
    reader = _TlogRecords(stats, MavlinkHandler(stats, motor_map, pwm_range_us,
                                                PASS_THROUGH))

    def records() -> Iterator[Record]:
        try:
            yield from reader.records(chain(head, events))
        except OSError as exc:
            raise LogError(f"{path}: read error: {exc.strerror or exc}") from None
        finally:
            events.close()
            _close(fh, data)
        reader.finish()

    return records(), stats


def _close(fh, data) -> None:
    if isinstance(data, mmap.mmap):
        data.close()
    fh.close()


__all__ = ["FORMAT", "frames", "open_source", "select_vehicle", "sniff", "tlog_events"]

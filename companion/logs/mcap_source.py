"""MCAP reader: this project's logs (companion and SITL), with mcap's own record classes.

Shell code (owns the file). The companion's log: topics ``/mavlink/<TYPE>`` hold the
vehicle's MAVLink messages as JSON dicts (null = NaN), ``/command`` holds ``u_pwm`` (4
motor PWM values in [0, 0.05]) and ``time_usec``, ``/events`` its "reinit" records (the
controller state re-initialised after stale telemetry, at the sample of time ``t_s``:
REINIT records, so that replay re-initialises where the live companion did). The
SITL's (sitl/vehicle/app.py): ``/measurement`` {t_s, x_paper_noisy (12, paper frame),
voltage_v}, what the vehicle sent the companion, becomes LOCAL_POSITION_NED, ATTITUDE
(NED / FRD through companion.link.frames, time_boot_ms = round(1000 t_s)) and
BATTERY_STATUS (mV) at every step; ``/applied`` {t_s, u_pwm, controls, source}, the
command the vehicle applied over the period ending at t_s, becomes MOTORS (norm =
controls, raw = u_pwm). ``/truth`` (the plant's ground truth) is never read; the other
topics are counted as ignored. t_s = the MCAP log_time (s), as written.

Reading: the top-level records are framed by their opcode and length (MCAP's record
framing); each is parsed by mcap's record classes, each chunk broken up by mcap's
`breakup_chunk` with its CRC checked. A record that does not frame or parse, or a chunk
whose CRC fails, is damage: the reader skips to the next record that parses (a chunk
whose CRC holds, or the data end), and reports the stretch as one `records.Damage`
spanning the log times of the good messages on either side, with the messages the
chunk's message index records (written after it) say it held, by topic; and, where the
summary survived, the messages lost in all by topic (`SourceStats.messages_lost`, its
statistics against the messages read). JSON payloads
are decoded by orjson; json reads only what orjson refuses (NaN and Infinity literals,
which other writers may write; this project writes null).
"""
from __future__ import annotations

import io
import json
import math
import mmap
import struct
from pathlib import Path
from types import SimpleNamespace
from typing import Iterator

import orjson

from companion.link.frames import ned_from_paper_state_floats

from .mavlink_handler import MAV_PASS_THROUGH, MavlinkHandler
from companion.link.battery import battery_voltages_mv

from .records import (Clock, DamageLog, LogError, Record, SourceStats,
                      none_to_nan, voltage_out_of_range)

FORMAT = "mcap"
MCAP_MAGIC = b"\x89MCAP0\r\n"
SITL_MEASUREMENT, SITL_APPLIED = "/measurement", "/applied"
COMPANION_EVENTS = "/events"

# events of `mcap_events`
CHANNEL, MESSAGE, DAMAGE, LOST = "channel", "message", "damage", "lost"

_OP_MESSAGE, _OP_CHUNK, _OP_MESSAGE_INDEX, _OP_CHANNEL = 0x05, 0x06, 0x07, 0x04
_OP_FOOTER, _OP_DATA_END = 0x02, 0x0F
_OP_LAST_KNOWN, _OP_PRIVATE = 0x0F, 0x80      # opcodes 0x80..0xFF: private, skipped
_HEAD = struct.Struct("<BQ")                   # opcode, record length


def sniff(head: bytes, file_size: int) -> bool:
    return head.startswith(MCAP_MAGIC)


def loads(data: bytes):
    """JSON of a payload: orjson; json for what orjson refuses (NaN, Infinity)."""
    try:
        return orjson.loads(data)
    except orjson.JSONDecodeError:
        return json.loads(data)


# --------------------------------------------------------------------------- records


def _stream(body: bytes):
    from mcap.data_stream import ReadDataStream
    return ReadDataStream(io.BytesIO(body))


def _frame(data, pos: int) -> tuple[int, int, int] | None:
    """(opcode, body start, end) of the top-level record at pos, or None if it does not
    frame (cut, or an opcode MCAP does not define)."""
    if pos + 9 > len(data):
        return None
    op, length = _HEAD.unpack_from(data, pos)
    end = pos + 9 + length
    if end > len(data) or op == 0 or _OP_LAST_KNOWN < op < _OP_PRIVATE:
        return None
    return op, pos + 9, end


_MESSAGE_HEAD = struct.Struct("<HIQQ")   # a Message record: channel, sequence, log and
                                         # publish time (ns), then the payload


def _chunk_data(body: bytes) -> bytes:
    """The records of a chunk record, decompressed and CRC-checked (mcap's Chunk.read
    and get_chunk_data_stream; raises what they raise on a damaged chunk)."""
    from mcap.records import Chunk
    from mcap.stream_reader import get_chunk_data_stream
    stream, length = get_chunk_data_stream(Chunk.read(_stream(body)), validate_crc=True)
    return stream.read(length)


def _chunk_events(buf: bytes, Channel) -> list:
    """The (CHANNEL, ...) and (MESSAGE, ...) events of a chunk's records: what mcap's
    breakup_chunk reads, with each Message record unpacked by one struct call instead
    of mcap's Message.read (field by field through a stream), Channel records by mcap's
    Channel.read; other records are skipped by their length. Why: breakup_chunk costs
    4.9 us per record against 1.2 here (CPU time, both decompressing and checking the
    CRC, the companion log of `lpvftc scenario 2 --transport udp`), 19 us of each
    100 Hz sample of that log (5.2 records a sample)."""
    out = []
    append = out.append
    unpack_head, unpack_msg = _HEAD.unpack_from, _MESSAGE_HEAD.unpack_from
    p, n = 0, len(buf)
    while p < n:
        op, length = unpack_head(buf, p)
        b0, end = p + 9, p + 9 + length
        if end > n:
            raise ValueError(f"chunk record at {p} runs past the chunk")
        if op == _OP_MESSAGE:
            if length < _MESSAGE_HEAD.size:
                raise ValueError(f"message record at {p} too short")
            cid, _, log_time, _ = unpack_msg(buf, b0)
            append((MESSAGE, cid, log_time, buf[b0 + _MESSAGE_HEAD.size:end]))
        elif op == _OP_CHANNEL:
            r = Channel.read(_stream(buf[b0:end]))
            append((CHANNEL, r.id, r.topic, r.message_encoding))
        p = end
    return out


def _resync(data, pos: int) -> int | None:
    """The first offset after pos where a chunk whose CRC holds, or the data end,
    starts; None if there is none."""
    q = pos
    while True:
        found = [x for x in (data.find(b"\x06", q + 1), data.find(b"\x0f", q + 1)) if x >= 0]
        if not found:
            return None
        q = min(found)
        f = _frame(data, q)
        if f is None:
            continue
        if f[0] == _OP_DATA_END and f[2] - f[1] == 4:
            return q
        if f[0] == _OP_CHUNK:
            try:
                _chunk_data(data[f[1]:f[2]])
                return q
            except Exception:       # noqa: BLE001 - not a chunk, or a damaged one
                continue


def mcap_events(data) -> Iterator[tuple]:
    """The MCAP file in `data` (bytes or mmap) as events, in file order:
    (CHANNEL, id, topic, message_encoding), (MESSAGE, channel_id, log_time_ns, payload),
    (DAMAGE, what) where a stretch could not be read, (LOST, channel_id, n) for the
    messages a damaged chunk's message index says it held."""
    from mcap.records import Channel, Message, MessageIndex
    n, pos = len(data), len(MCAP_MAGIC)
    if data[:pos] != MCAP_MAGIC:
        yield DAMAGE, "no MCAP magic at the start: not read"
        return
    after_bad_chunk = False
    while pos < n:
        f = _frame(data, pos)
        if f is None:
            q = _resync(data, pos)
            why = "does not frame an MCAP record" if q is not None else "ends the file"
            yield DAMAGE, f"{(q or n) - pos} bytes at byte {pos} skipped: {why}"
            if q is None:
                return
            pos, after_bad_chunk = q, False
            continue
        op, b0, end = f
        try:
            if op == _OP_CHUNK:
                events = _chunk_events(_chunk_data(data[b0:end]), Channel)
                after_bad_chunk = False
                yield from events
            elif op == _OP_MESSAGE_INDEX:
                if after_bad_chunk:
                    idx = MessageIndex.read(_stream(data[b0:end]))
                    yield LOST, idx.channel_id, len(idx.records)
            elif op == _OP_CHANNEL:
                r = Channel.read(_stream(data[b0:end]))
                yield CHANNEL, r.id, r.topic, r.message_encoding
            elif op == _OP_MESSAGE:
                r = Message.read(_stream(data[b0:end]), end - b0)
                yield MESSAGE, r.channel_id, r.log_time, r.data
            elif op in (_OP_DATA_END, _OP_FOOTER):
                return
        except Exception as exc:        # noqa: BLE001 - mcap's parsers raise many types
            yield DAMAGE, (f"record at byte {pos} ({end - pos} bytes, opcode {op}) "
                           f"unreadable: {type(exc).__name__}")
            nxt = _frame(data, end)
            after_bad_chunk = op == _OP_CHUNK and nxt is not None and nxt[0] in (
                _OP_MESSAGE_INDEX, _OP_CHUNK, _OP_DATA_END)
            if not after_bad_chunk:     # its length may be damaged too: look again
                end = _resync(data, pos)
                if end is None:
                    return
        pos = end


# --------------------------------------------------------------------------- conversion


def _used(topic: str, encoding: str) -> str | None:
    """What a channel is for replay: the MAVLink type for /mavlink/<TYPE>, "" for
    /command, the topic for /events, /measurement and /applied; None: not read."""
    if encoding != "json":
        return None
    if topic.startswith("/mavlink/"):
        return topic[9:]
    if topic == "/command":
        return ""
    if topic in (COMPANION_EVENTS, SITL_MEASUREMENT, SITL_APPLIED):
        return topic
    return None


def _nan_list(v, n: int) -> list:
    """n floats from a JSON list (null = NaN); ValueError if it is not n numbers."""
    if type(v) is not list or len(v) != n:
        raise ValueError(f"expected {n} numbers")
    return [math.nan if x is None else float(x) for x in v]


def _sitl_measurement(t_s: float, vehicle, d: dict, stats: SourceStats) -> list[Record]:
    """A SITL /measurement record {t_s, x_paper_noisy (12, paper frame, null where not
    measured), voltage_v, payload_kg [announcements, kg]} as the telemetry the vehicle
    sends for it: NAMED_VALUE_FLOAT payload_kg, LOCAL_POSITION_NED and ATTITUDE (NED /
    FRD, companion.link.frames), BATTERY_STATUS (mV), time_boot_ms from the sim time as
    the vehicle stamps it (round(1000 t))."""
    x = _nan_list(d["x_paper_noisy"], 12)
    t_sim = float(d["t_s"])
    v = d.get("voltage_v")
    v = math.nan if v is None else float(v)
    if not math.isfinite(t_sim):
        raise ValueError("t_s not finite")
    tb = int(round(t_sim * 1000.0))
    pos, vel, att, rates = ned_from_paper_state_floats(x)
    if voltage_out_of_range(v):
        stats.voltage_out_of_range += 1
    # Payload announcements sent with this step, ahead of the ATTITUDE that ends the
    # step, as on the wire.
    payload = d.get("payload_kg")
    out = [Record(t_s, vehicle, "NAMED_VALUE_FLOAT",
                       SimpleNamespace(name="payload_kg", value=float(p)))
           for p in payload if p is not None] if payload else []
    out += [
        Record(t_s, vehicle, "LOCAL_POSITION_NED", SimpleNamespace(
            time_boot_ms=tb, x=pos[0], y=pos[1], z=pos[2], vx=vel[0], vy=vel[1], vz=vel[2])),
        Record(t_s, vehicle, "BATTERY_STATUS", SimpleNamespace(
            voltages=battery_voltages_mv(v))),
        Record(t_s, vehicle, "ATTITUDE", SimpleNamespace(
            time_boot_ms=tb, roll=att[0], pitch=att[1], yaw=att[2], rollspeed=rates[0],
            pitchspeed=rates[1], yawspeed=rates[2]))]
    return out


def _command(t_s: float, vehicle, d: dict) -> Record:
    u = tuple(float(math.nan if x is None else x) for x in d["u_pwm"])
    if len(u) != 4:
        raise ValueError("u_pwm: expected 4 values")
    tu = d["time_usec"]
    return Record(t_s, vehicle, "COMMAND",
                       SimpleNamespace(u_pwm=u, time_usec=math.nan if tu is None else tu))


class _McapRecords:
    """The record stream of one MCAP file: `mcap_events` converted, counted into the
    stats, damage collected."""

    def __init__(self, stats: SourceStats, handler: MavlinkHandler, path: Path):
        self.stats, self.handler, self.path = stats, handler, path
        self.read_by_channel: dict[int, int] = {}
        self.vehicle = stats.vehicle
        self.damage = DamageLog(stats)
        self.clock = Clock(relative=False)
        self.channels: dict[int, tuple[str, str | None]] = {}
        self.sitl_topics: set[str] = set()

    def records(self, events) -> Iterator[Record]:
        st, channels, damage, clock = self.stats, self.channels, self.damage, self.clock
        ignored = st.ignored
        unknown = ("?", None)
        read = self.read_by_channel
        t = -math.inf                   # the log time of the last message read
        for ev in events:
            kind = ev[0]
            if kind is MESSAGE:
                st.messages_total += 1
                read[ev[1]] = read.get(ev[1], 0) + 1
                topic, what = channels.get(ev[1], unknown)
                t = clock(ev[2] / 1e9)
                if damage.open:
                    damage.good(t)
                if what is None:
                    ignored[topic] = ignored.get(topic, 0) + 1
                    continue
                yield from self.message(t, topic, what, ev[3])
            elif kind is CHANNEL:
                channels[ev[1]] = (ev[2], _used(ev[2], ev[3]))
            elif kind is DAMAGE:
                damage.damaged(ev[1], t)
            else:                                       # LOST
                damage.add_lost({channels.get(ev[1], (f"channel {ev[1]}",))[0]: ev[2]})

    def message(self, t: float, topic: str, what: str, payload: bytes) -> list[Record]:
        st = self.stats
        try:
            d = loads(payload)
            if type(d) is not dict:
                raise ValueError("not a JSON object")
            if what and what[0] != "/":             # /mavlink/<TYPE>
                if b"null" in payload:              # JSON null back to NaN
                    for k, v in d.items():
                        if v is None or type(v) is list:
                            d[k] = none_to_nan(v)
                return self.handler.handle_dict(t, what, d)
            recs = self._own(t, topic, what, d)
        except (KeyError, AttributeError, TypeError, ValueError, OverflowError):
            st.messages_bad += 1
            return []
        if recs:
            st.messages_used[topic] = st.messages_used.get(topic, 0) + 1
        return recs

    def _own(self, t: float, topic: str, what: str, d: dict) -> list[Record]:
        """/command, /events, /measurement, /applied (raises on a malformed one)."""
        st, vehicle = self.stats, self.vehicle
        if not what:
            st.has_motor_outputs = True
            return [_command(t, vehicle, d)]
        if what == COMPANION_EVENTS:
            tr = d.get("t_s")
            if d.get("kind") != "reinit" or type(tr) not in (int, float) \
                    or not math.isfinite(tr):
                st.ignored[topic] = st.ignored.get(topic, 0) + 1
                return []
            return [Record(t, vehicle, "REINIT", SimpleNamespace(t_s=float(tr)))]
        if what == SITL_MEASUREMENT:
            recs = _sitl_measurement(t, vehicle, d, st)
        else:                                       # SITL_APPLIED: the vehicle's outputs
            norm = tuple(_nan_list(d["controls"], 4))
            raw = tuple(_nan_list(d["u_pwm"], 4))
            recs = [Record(t, vehicle, "MOTORS", SimpleNamespace(norm=norm, raw=raw))]
            st.has_motor_outputs = True
        self.sitl_topics.add(what)
        return recs

    def lost_by_summary(self) -> dict[str, int]:
        """topic -> messages the summary's statistics count that were not read; {} when
        the summary is unreadable (a cut file) or does not add up (offsets moved by a
        cut)."""
        from mcap.reader import make_reader
        try:
            with self.path.open("rb") as fh:
                summary = make_reader(fh).get_summary()
            counts = summary.statistics.channel_message_counts
            topics = {cid: ch.topic for cid, ch in summary.channels.items()}
        except Exception:           # noqa: BLE001 - damaged: nothing known
            return {}
        read = self.read_by_channel
        if any(read.get(cid, 0) > n for cid, n in counts.items()) or \
                set(read) - set(counts):
            return {}
        return {topics.get(cid, f"channel {cid}"): n - read.get(cid, 0)
                for cid, n in counts.items() if n > read.get(cid, 0)}

    def finish(self) -> None:
        st = self.stats
        self.damage.finish()
        st.duration_s = self.clock.duration_s
        if st.damage:
            st.messages_lost = self.lost_by_summary()
            lost = sum(1 for d in st.damage if math.isinf(d.t_end_s))
            st.notes.append(f"file damaged or truncated: {len(st.damage)} stretches "
                            f"unreadable{', the last to the end' if lost else ''} "
                            "(stats.damage)")
        if self.clock.note():
            st.notes.append(self.clock.note())
        if SITL_MEASUREMENT in self.sitl_topics:
            st.notes.append(
                "SITL log: telemetry from /measurement (what the vehicle sent the companion, "
                "as LOCAL_POSITION_NED, ATTITUDE and BATTERY_STATUS at every step, and the "
                "payload announcements sent with it), motor commands from /applied"
                + ("" if SITL_APPLIED in self.sitl_topics else " (none in this log)")
                + "; /truth (the plant's ground truth) not read")
        self.handler.finish()


def open_data(path: Path):
    """(file, its bytes as an mmap, or b"" for an empty file); LogError if unreadable."""
    try:
        fh = path.open("rb")
    except OSError as exc:
        raise LogError(f"{path}: {exc.strerror or exc}") from None
    try:
        return fh, mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
    except ValueError:
        return fh, b""
    except OSError as exc:
        fh.close()
        raise LogError(f"{path}: {exc.strerror or exc}") from None


def close_data(fh, data) -> None:
    if isinstance(data, mmap.mmap):
        data.close()
    fh.close()


def open_source(path: Path, vehicle, pwm_range_us, motor_map):
    """(lazy record iterator, stats) of an MCAP file."""
    vehicle = (1, 1) if vehicle is None else vehicle
    stats = SourceStats(format=FORMAT, vehicle=vehicle)
    reader = _McapRecords(stats, MavlinkHandler(stats, motor_map, pwm_range_us,
                                                MAV_PASS_THROUGH), path)
    fh, data = open_data(path)

    def records() -> Iterator[Record]:
        try:
            yield from reader.records(mcap_events(data))
        except OSError as exc:
            raise LogError(f"{path}: read error: {exc.strerror or exc}") from None
        finally:
            close_data(fh, data)
        reader.finish()

    return records(), stats


def read_messages(path: Path) -> Iterator[tuple[str, float, dict]]:
    """(topic, log_time_s, payload JSON) of each message of an MCAP file, in file order;
    damaged stretches are skipped (what `open_source` reports as damage)."""
    fh, data = open_data(Path(path))
    try:
        topics: dict[int, str] = {}
        for ev in mcap_events(data):
            if ev[0] is CHANNEL:
                topics[ev[1]] = ev[2]
            elif ev[0] is MESSAGE:
                try:
                    msg = loads(ev[3])
                except ValueError:
                    continue
                yield topics.get(ev[1], "?"), ev[2] / 1e9, msg
    finally:
        close_data(fh, data)


__all__ = ["CHANNEL", "DAMAGE", "FORMAT", "LOST", "MCAP_MAGIC", "MESSAGE", "loads",
           "mcap_events", "open_source", "read_messages", "sniff"]

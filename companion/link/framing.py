"""MAVLink over UDP, one datagram at a time.

Over UDP a MAVLink frame never spans two datagrams. pymavlink's parser, written for byte
streams, keeps what is left of a datagram in its buffer and joins it to the next one: a
truncated frame, or garbage ending in something that looks like a header, then swallows
the valid frames of the datagrams after it (found by the wire fuzzer, sitl/tools/fuzz.py: a
bare 10-byte header before each step lost 17 of 20 ATTITUDE). `align_datagrams(conn)` makes a pymavlink UDP
connection parse each datagram on its own:

- the frames of a datagram are all handed out before the next datagram is read;
- what is left of a datagram that holds no complete frame is dropped
  ("partial frame dropped");
- a datagram longer than MAX_DATAGRAM_BYTES is dropped whole ("oversized datagram"):
  no MAVLink sender packs more than a network MTU, and one 64 KB datagram of 3000 tiny
  frames would otherwise cost seconds of parsing and logging;
- at most MAX_FRAMES_PER_DATAGRAM frames are taken from one datagram, the rest is
  dropped ("frames beyond cap").

Each kind is counted in `DatagramFraming.counts`. The frames are cut out of the datagram
here and handed to pymavlink's parser one whole frame at a time; everything else
(decoding, CRC, signing, message statistics, source address learning) stays pymavlink's:
the replacement calls the connection's own recv, pre_message, parse_char and
post_message, and never touches the parser's buffer. Serial and TCP links are byte
streams and are left alone.

`frame_length` is the project's one MAVLink frame-length parser (the datagram split,
the tlog reader and the wire fuzzer use it).
"""
from __future__ import annotations

from collections import deque

MAX_DATAGRAM_BYTES = 8192          # a jumbo frame's worth; MAVLink senders pack <= an MTU
MAX_FRAMES_PER_DATAGRAM = 128      # a 1500-byte MTU holds at most ~125 of the smallest frames
KINDS = ("partial frame dropped", "oversized datagram", "frames beyond cap")

MAVLINK1_STX, MAVLINK2_STX = 0xFE, 0xFD
HEADER_V1, HEADER_V2 = 6, 10       # bytes before the payload, STX included
CRC_BYTES, SIGNATURE_BYTES = 2, 13
MAVLINK_IFLAG_SIGNED = 0x01        # MAVLink 2 incompat flag: a signature follows the CRC


def frame_length(buf, i: int = 0) -> int | None:
    """Bytes of the MAVLink frame whose STX is buf[i], as its header announces it:
    header + payload + CRC, + the signature of a signed MAVLink 2 frame; None when buf[i]
    is not a STX or the header bytes needed (2 for MAVLink 1, 3 for MAVLink 2) are not
    in buf."""
    n = len(buf)
    if i + 1 >= n:
        return None
    stx = buf[i]
    if stx == MAVLINK1_STX:
        return HEADER_V1 + buf[i + 1] + CRC_BYTES
    if stx == MAVLINK2_STX and i + 2 < n:
        signed = SIGNATURE_BYTES if buf[i + 2] & MAVLINK_IFLAG_SIGNED else 0
        return HEADER_V2 + buf[i + 1] + CRC_BYTES + signed
    return None


def split_datagram(data: bytes, cap: int = MAX_FRAMES_PER_DATAGRAM
                   ) -> tuple[list[bytes], str | None]:
    """The MAVLink frames of one datagram, by their headers' lengths (`frame_length`),
    and what was dropped: None, "partial frame dropped" (the datagram ends inside a
    frame) or "frames beyond cap" (more than `cap` frames: the rest). Bytes between
    frames that are not a STX are skipped, as pymavlink's parser skips them."""
    frames: list[bytes] = []
    i, n = 0, len(data)
    while i < n:
        if data[i] != MAVLINK1_STX and data[i] != MAVLINK2_STX:
            i += 1
            continue
        flen = frame_length(data, i)
        if flen is None or i + flen > n:
            return frames, "partial frame dropped"
        if len(frames) >= cap:
            return frames, "frames beyond cap"
        frames.append(data[i:i + flen])
        i += flen
    return frames, None


class DatagramFraming:
    """Replaces `conn.recv_msg` of one pymavlink UDP connection (see the module doc): each
    datagram is split into its frames here (`split_datagram`) and each whole frame is
    handed to pymavlink's parser on its own, so that its buffer is empty between frames
    (nothing of one datagram is left to join the next) without touching its state."""

    def __init__(self, conn):
        self.conn = conn
        self.pending: deque[bytes] = deque()      # frames of this datagram not parsed yet
        self.counts = {k: 0 for k in KINDS}

    def recv_msg(self):
        conn = self.conn
        conn.pre_message()
        while True:
            while self.pending:
                # auto_mavlink_version may replace conn.mav (MAVLink 1 -> 2)
                m = conn.mav.parse_char(self.pending.popleft())
                if m is not None:
                    conn.post_message(m)
                    return m
            data = conn.recv()
            if not data:
                return None
            if len(data) > MAX_DATAGRAM_BYTES:
                self.counts["oversized datagram"] += 1
                continue
            if conn.first_byte:
                conn.auto_mavlink_version(data)
            frames, dropped = split_datagram(bytes(data))
            if dropped is not None:
                self.counts[dropped] += 1
            self.pending.extend(frames)


def align_datagrams(conn) -> DatagramFraming | None:
    """Make a pymavlink UDP connection parse datagram by datagram; None (and nothing
    changed) for any other kind of link."""
    from pymavlink import mavutil
    if not isinstance(conn, mavutil.mavudp):
        return None
    framing = DatagramFraming(conn)
    conn.recv_msg = framing.recv_msg
    return framing

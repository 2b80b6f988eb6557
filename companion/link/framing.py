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

Each kind is counted in `DatagramFraming.counts`.

`frame_length` is the project's one MAVLink frame-length parser (the tlog reader, the
wire fuzzer and the log-format detection use it). Everything else (signing, message
statistics, source address learning) stays pymavlink's: the replacement calls the
connection's own recv, pre_message and post_message. Serial and TCP links are byte
streams and are left alone.
"""
from __future__ import annotations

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


class DatagramFraming:
    """Replaces `conn.recv_msg` of one pymavlink UDP connection (see the module doc)."""

    def __init__(self, conn):
        self.conn = conn
        self.expected0 = conn.mav.expected_length      # the parser's state when empty
        self.frames = 0                                # frames taken from this datagram
        self.counts = {k: 0 for k in KINDS}

    def _drop_buffer(self, why: str) -> None:
        self.counts[why] += 1
        mav = self.conn.mav
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = self.expected0

    def recv_msg(self):
        conn = self.conn
        conn.pre_message()
        while True:
            mav = conn.mav           # auto_mavlink_version may replace it (MAVLink 1 -> 2)
            if mav.buf_len() > 0:
                if self.frames >= MAX_FRAMES_PER_DATAGRAM:
                    self._drop_buffer("frames beyond cap")
                else:
                    m = mav.parse_char(b"")
                    if m is not None:
                        self.frames += 1
                        conn.post_message(m)
                        return m
                    self._drop_buffer("partial frame dropped")
            data = conn.recv()
            if not data:
                return None
            if len(data) > MAX_DATAGRAM_BYTES:
                self.counts["oversized datagram"] += 1
                continue
            if conn.first_byte:
                conn.auto_mavlink_version(data)
                mav = conn.mav
            self.frames = 0
            m = mav.parse_char(data)
            if m is not None:
                self.frames = 1
                conn.post_message(m)
                return m
            # less than one frame in it: dropped at the top of the loop


def align_datagrams(conn) -> DatagramFraming | None:
    """Make a pymavlink UDP connection parse datagram by datagram; None (and nothing
    changed) for any other kind of link."""
    from pymavlink import mavutil
    if not isinstance(conn, mavutil.mavudp):
        return None
    framing = DatagramFraming(conn)
    conn.recv_msg = framing.recv_msg
    return framing

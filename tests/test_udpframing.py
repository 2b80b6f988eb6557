"""MAVLink over UDP parsed one datagram at a time (companion.link.framing), on a real
loopback socket with a real pymavlink connection: what is left of a broken datagram
never swallows the next one, and oversized datagrams are dropped whole."""
from __future__ import annotations

import os
import socket
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from companion.link import framing as udpframing  # noqa: E402
from sitl.sim.udp_run import free_udp_port  # noqa: E402


def attitude(ms: int) -> bytes:
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    return mavlink2.MAVLink_attitude_message(ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0).pack(mav)


def heartbeat() -> bytes:
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    return mavlink2.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3).pack(mav)


def exchange(datagrams: list[bytes], aligned: bool):
    """Send each datagram to a pymavlink udpin connection; returns (ATTITUDE times
    received, framing counts or None)."""
    port = free_udp_port()
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=1,
                                      source_component=191, dialect="common")
    framing = udpframing.align_datagrams(conn) if aligned else None
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    got = []
    try:
        for d in datagrams:
            tx.sendto(d, ("127.0.0.1", port))
        time.sleep(0.2)                               # all queued in the socket
        end = time.monotonic() + 5.0
        idle = 0
        while time.monotonic() < end and idle < 20:
            m = conn.recv_match(blocking=True, timeout=0.01)
            if m is None:
                idle += 1
                continue
            idle = 0
            if aligned:         # nothing of a datagram is left in the parser
                assert conn.mav.buf_len() == 0
            if m.get_type() == "ATTITUDE":
                got.append(m.time_boot_ms)
    finally:
        tx.close()
        conn.close()
    return got, (framing.counts if framing else None)


def test_a_header_left_at_the_end_of_a_datagram_does_not_swallow_the_next():
    header_only = attitude(0)[:10]                    # a header promising 28 bytes more
    truncated = attitude(0)[:-5]
    stream = []
    for k in range(1, 21):
        stream += [header_only if k % 2 else truncated, attitude(10 * k)]
    got, counts = exchange(stream, aligned=True)
    assert got == [10 * k for k in range(1, 21)]
    assert counts["partial frame dropped"] == 20
    # pymavlink alone (the stream parser) loses most of them: the test can fail.
    plain, _ = exchange(stream, aligned=False)
    assert len(plain) < 15


def test_several_frames_in_one_datagram_all_come_out_in_order():
    got, counts = exchange([attitude(10) + heartbeat() + attitude(20) + attitude(30),
                            attitude(40)], aligned=True)
    assert got == [10, 20, 30, 40] and sum(counts.values()) == 0


def test_oversized_datagrams_are_dropped_whole_and_frames_are_capped():
    flood = heartbeat() * (udpframing.MAX_DATAGRAM_BYTES // len(heartbeat()) + 1)
    assert len(flood) > udpframing.MAX_DATAGRAM_BYTES
    many = heartbeat() * (udpframing.MAX_FRAMES_PER_DATAGRAM + 5) + attitude(30)
    assert len(many) <= udpframing.MAX_DATAGRAM_BYTES
    got, counts = exchange([attitude(10), flood, attitude(20), many, attitude(40)], aligned=True)
    # The ATTITUDE behind the cap in `many` is dropped with the rest of that datagram.
    assert got == [10, 20, 40]
    assert counts["oversized datagram"] == 1 and counts["frames beyond cap"] == 1


def test_split_datagram_cuts_frames_by_their_headers():
    a, h = attitude(10), heartbeat()
    assert udpframing.split_datagram(a + h + a) == ([a, h, a], None)
    assert udpframing.split_datagram(b"\x00\x01" + a + b"\x07" + h) == ([a, h], None)
    assert udpframing.split_datagram(a + h[:5]) == ([a], "partial frame dropped")
    assert udpframing.split_datagram(h * 3, cap=2) == ([h, h], "frames beyond cap")
    assert udpframing.split_datagram(b"\xfd") == ([], "partial frame dropped")


def test_only_udp_links_are_changed(tmp_path):
    f = tmp_path / "x.tlog"
    f.write_bytes(b"")
    conn = mavutil.mavlink_connection(str(f))
    try:
        assert udpframing.align_datagrams(conn) is None
    finally:
        conn.close()


def test_pymavlink_bookkeeping_still_runs():
    """post_message and recv are pymavlink's: last messages and the peer are learnt."""
    port = free_udp_port()
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", dialect="common")
    udpframing.align_datagrams(conn)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        tx.bind(("127.0.0.1", 0))
        tx.sendto(attitude(10), ("127.0.0.1", port))
        m = conn.recv_match(type="ATTITUDE", blocking=True, timeout=5)
        assert m is not None and m.time_boot_ms == 10
        assert conn.sysid_state[1].messages["ATTITUDE"].time_boot_ms == 10  # post_message ran
        assert tx.getsockname() in conn.clients                 # recv learned the peer
    finally:
        tx.close()
        conn.close()

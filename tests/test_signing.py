"""MAVLink 2 signing (companion.link.signing, `--signing-key` on `lpvftc sitl` and
`lpvftc companion`).

Pure parts against independent references (the key file rules, the spec's timestamp
unit, pymavlink's own signer); the guard on bare pymavlink MAVLink objects, including
pymavlink 2.4.50's lock-out by one forged future timestamp, shown without the guard so
that the test of the defence can fail; then the two real processes over loopback UDP
with a relay in between (it records the genuine traffic, as an eavesdropper on the
link would) and an attacker socket sending to the vehicle's port. Every loop is bounded
by a wall-clock deadline.
"""
from __future__ import annotations

import datetime
import hashlib
import os
import random
import select
import signal
import socket
import subprocess
import sys
import threading
import time

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from companion.link import signing  # noqa: E402
from companion.core.config import ConfigError  # noqa: E402
from companion.logs.mcaplog import read_messages  # noqa: E402
from conftest import ROOT  # noqa: E402
from sitl.sim.udp_run import free_udp_port  # noqa: E402

PY = sys.executable
GAINS2 = ROOT / "gains" / "scenario2.json"
SCEN2 = ROOT / "sitl" / "scenarios" / "scenario2.toml"
KEY = bytes(range(1, 33))                      # the genuine key of the tests
OTHER_KEY = hashlib.sha256(b"attacker").digest()
NOW_UNIX_S = 1_750_000_000.0                   # a fixed wall clock for the bare tests
TEN_YEARS_TICKS = 10 * 365 * 86400 * signing.TICKS_PER_S
COMPANION = (1, 191)
VEHICLE = (1, 1)
WALL_LIMIT_S = 60.0                            # no process test waits longer
CONTROLS = [0.5, 0.5, 0.5, 0.5, 0.0, 0.0, 0.0, 0.0]
MSG_ID_SET_ACTUATOR = 139
N_ATTACK = 100                                 # attack packets per kind


def ticks(unix_s: float) -> int:
    return signing.ticks_from_unix(unix_s)


# --------------------------------------------------------------------------- key files


def key_file(tmp_path, content: bytes, mode: int = 0o600, name: str = "key"):
    p = tmp_path / name
    p.write_bytes(content)
    p.chmod(mode)
    return p


@pytest.mark.parametrize("content", [KEY, KEY.hex().encode(), KEY.hex().encode() + b"\n",
                                     KEY.hex().upper().encode() + b"\r\n"])
def test_key_file_accepts_raw_bytes_or_hex(tmp_path, content):
    assert signing.load_key(key_file(tmp_path, content)) == KEY


@pytest.mark.parametrize("content, needle", [
    (KEY[:31], "found 31 bytes"),
    (KEY + b"\n", "found 33 bytes"),
    (KEY.hex().encode()[:63], "found 63 bytes"),
    (KEY.hex().encode() + b"\n\n", "found 66 bytes"),
    (b"g" * 64, "not hexadecimal"),
    (b"0" * 64, "all zero"),
    (b"x" * 10000, "more than 4096"),
])
def test_key_file_rejects_bad_content(tmp_path, content, needle):
    p = key_file(tmp_path, content)
    with pytest.raises(ConfigError) as exc:
        signing.load_key(p)
    assert str(p) in str(exc.value) and needle in str(exc.value)
    assert "\n" not in str(exc.value)


@pytest.mark.parametrize("mode", [0o644, 0o640, 0o604, 0o660, 0o601])
def test_key_file_readable_by_others_is_refused(tmp_path, mode):
    p = key_file(tmp_path, KEY.hex().encode(), mode)
    with pytest.raises(ConfigError) as exc:
        signing.load_key(p)
    assert str(p) in str(exc.value) and f"chmod 600 {p}" in str(exc.value)


def test_key_file_missing_or_a_directory(tmp_path):
    for p in (tmp_path / "missing", tmp_path):
        with pytest.raises(ConfigError) as exc:
            signing.load_key(p)
        assert str(p) in str(exc.value)


BAD_FILES = {"wrong length": (b"ab" * 20 + b"\n", 0o600),
             "not hex": (b"z" * 64 + b"\n", 0o600),
             "world-readable": (KEY.hex().encode() + b"\n", 0o644)}


@pytest.mark.parametrize("prog", ["sitl", "companion"])
@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_bad_key_file_one_line_exit_2(tmp_path, prog, case):
    content, mode = BAD_FILES[case]
    p = key_file(tmp_path, content, mode, name=f"k_{case.replace(' ', '_')}")
    if prog == "sitl":
        extra = ["--listen", f"udpin:127.0.0.1:{free_udp_port()}", "--gcs", "none"]
    else:
        extra = ["--gains", str(GAINS2), "--mission", str(SCEN2), "--connect",
                 f"udpout:127.0.0.1:{free_udp_port()}"]
    res = subprocess.run([PY, "-m", "companion.cli", prog, *extra, "--signing-key", str(p)],
                         cwd=ROOT, capture_output=True, text=True, timeout=60)
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.returncode == 2, res.stderr
    assert len(lines) == 1 and lines[0].startswith(f"lpvftc {prog}: ") and str(p) in lines[0]
    if case == "world-readable":
        assert "chmod 600" in lines[0]


# --------------------------------------------------------------------------- pure parts


def test_timestamp_unit_is_10_us_since_2015():
    epoch = datetime.datetime(2015, 1, 1, tzinfo=datetime.timezone.utc).timestamp()
    assert ticks(epoch) == 0 and ticks(epoch + 1.0) == 100_000
    assert ticks(epoch + 86400.25) == 8_640_025_000
    assert ticks(epoch - 5.0) == 0


def _sender(key=KEY, link_id=7, ts=None, src=COMPANION):
    """A bare pymavlink MAVLink object that signs with pymavlink's own signer."""
    mav = mavlink2.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
    mav.signing.secret_key = key
    mav.signing.sign_outgoing = True
    mav.signing.link_id = link_id
    mav.signing.timestamp = ticks(NOW_UNIX_S) if ts is None else ts
    return mav


def _command(mav, time_usec=0, force_mavlink1=False) -> bytes:
    return mav.set_actuator_control_target_encode(time_usec, 0, 1, 1, CONTROLS).pack(
        mav, force_mavlink1=force_mavlink1)


def _unsigned(time_usec=0, src=COMPANION, force_mavlink1=False) -> bytes:
    return _command(mavlink2.MAVLink(None, srcSystem=src[0], srcComponent=src[1]), time_usec,
                    force_mavlink1)


def test_signature_matches_pymavlinks_signer():
    pkt = _command(_sender(link_id=9, ts=123456789))
    assert pkt[0] == 0xFD and pkt[2] & signing.IFLAG_SIGNED
    link_id, ts, sig = signing.signature_block(pkt)
    assert (link_id, ts) == (9, 123456789)
    assert signing.signature(KEY, pkt[:-6]) == sig
    assert signing.signature(OTHER_KEY, pkt[:-6]) != sig


# --------------------------------------------------------------------------- the guard


def _plain_receiver(key=KEY):
    """pymavlink alone, as mavfile.setup_signing leaves it: key, clock, no callback."""
    mav = mavlink2.MAVLink(None, srcSystem=VEHICLE[0], srcComponent=VEHICLE[1])
    mav.robust_parsing = True
    mav.signing.secret_key = key
    mav.signing.sign_outgoing = True
    mav.signing.link_id = 3
    mav.signing.timestamp = ticks(NOW_UNIX_S)
    return mav


def _guarded_receiver(key=KEY, clock=lambda: NOW_UNIX_S):
    mav = mavlink2.MAVLink(None, srcSystem=VEHICLE[0], srcComponent=VEHICLE[1])
    mav.robust_parsing = True
    return mav, signing.SigningGuard(mav, key, 3, clock=clock)


def accepted(mav, pkt: bytes) -> bool:
    msg = mav.parse_char(pkt)
    assert msg is not None
    return msg.get_type() != "BAD_DATA"


def with_crc(pkt: bytes, change) -> bytes:
    """`pkt` (a signed SET_ACTUATOR_CONTROL_TARGET) after change(bytearray) alters its
    header or payload, with the CRC recomputed and the signature block kept."""
    b = bytearray(pkt)
    change(b)
    n = 10 + b[1]                                     # header + payload
    crc = mavlink2.x25crc(bytes(b[1:n]))
    crc.accumulate(bytes([mavlink2.MAVLink_set_actuator_control_target_message.crc_extra]))
    b[n:n + 2] = crc.crc.to_bytes(2, "little")
    return bytes(b)


def forged_future(pkt: bytes, ahead_ticks: int = TEN_YEARS_TICKS) -> bytes:
    """The same packet with its timestamp moved ahead and its signature left as it was
    (so it no longer matches): what an attacker without the key can send."""
    _, ts, _ = signing.signature_block(pkt)
    b = bytearray(pkt)
    b[-12:-6] = (ts + ahead_ticks).to_bytes(6, "little")
    return bytes(b)


def test_without_the_guard_one_forged_packet_locks_the_sender_out():
    """pymavlink 2.4.50 alone: the forged packet is refused, but its timestamp is kept
    for the stream, and from then on every genuine packet is refused as 'old'."""
    tx, rx = _sender(), _plain_receiver()
    g1 = _command(tx)
    assert accepted(rx, g1)
    forged = forged_future(_command(tx))
    assert not accepted(rx, forged)
    stream = (7,) + COMPANION
    assert rx.signing.stream_timestamps[stream] == signing.signature_block(forged)[1]
    locked_out = [not accepted(rx, _command(tx)) for _ in range(50)]
    assert all(locked_out)


def test_with_the_guard_the_forged_packet_changes_nothing():
    tx = _sender()
    rx, guard = _guarded_receiver()
    assert accepted(rx, _command(tx))
    stream = (7,) + COMPANION
    before = dict(rx.signing.stream_timestamps)
    assert not accepted(rx, forged_future(_command(tx)))
    assert rx.signing.stream_timestamps == before
    assert all(accepted(rx, _command(tx)) for _ in range(50))
    assert guard.counts["bad_signature"] == 1 and guard.total() == 1
    assert rx.signing.stream_timestamps[stream] == tx.signing.timestamp - 1
    # A forged packet on a stream never seen before creates no stream either.
    assert not accepted(rx, forged_future(_command(_sender(link_id=200)), 1000))
    assert (200,) + COMPANION not in rx.signing.stream_timestamps


def test_guard_rejects_each_kind_and_counts_it():
    tx = _sender()
    rx, guard = _guarded_receiver()
    genuine = [_command(tx, 10_000 * i) for i in range(5)]
    assert all(accepted(rx, p) for p in genuine)
    assert not any(accepted(rx, p) for p in genuine)                       # replays
    assert not accepted(rx, _unsigned())
    assert not accepted(rx, _unsigned(force_mavlink1=True))                # MAVLink 1
    assert not accepted(rx, _command(_sender(key=OTHER_KEY, ts=tx.signing.timestamp + 5)))
    # Payload changed after signing, CRC recomputed (no secret needed for that).
    assert not accepted(rx, with_crc(_command(tx), lambda b: b.__setitem__(12, b[12] ^ 1)))
    assert accepted(rx, _command(tx))          # the genuine stream still goes on
    assert guard.counts["old_timestamp"] == 5 and guard.counts["unsigned"] == 2
    assert guard.counts["bad_signature"] == 2
    # New streams: more than 60 s behind the receiver's clock is refused (pymavlink's
    # rule), 59 s behind is not; more than 60 s ahead is refused (the guard's), 59 s is
    # not.
    assert not accepted(rx, _command(_sender(link_id=22, ts=ticks(NOW_UNIX_S - 61.0))))
    assert accepted(rx, _command(_sender(link_id=23, ts=ticks(NOW_UNIX_S - 59.0))))
    ahead = _command(_sender(link_id=20, ts=ticks(NOW_UNIX_S + 61.0)))
    assert not accepted(rx, ahead) and guard.counts["future_timestamp"] == 1
    assert accepted(rx, _command(_sender(link_id=21, ts=ticks(NOW_UNIX_S + 59.0))))
    assert guard.counts["old_timestamp"] == 6 and guard.total() == 11


def test_guard_keeps_its_clock_at_wall_time():
    """A receiver that has sent little for an hour still accepts a peer that starts now
    (its clock follows the wall clock, not only its own packet count)."""
    wall = {"t": NOW_UNIX_S}
    rx, guard = _guarded_receiver(clock=lambda: wall["t"])
    wall["t"] += 3600.0
    assert accepted(rx, _command(_sender(ts=ticks(wall["t"]))))
    assert rx.signing.timestamp >= ticks(wall["t"])
    # and what it sends is stamped from that clock
    out = _command(rx)
    assert signing.signature_block(out)[1] >= ticks(wall["t"])
    assert guard.total() == 0


def test_guard_drops_message_ids_pymavlink_cannot_check():
    rx, guard = _guarded_receiver()
    b = bytearray(_command(_sender()))
    b[7:10] = (0xFFFF00).to_bytes(3, "little")         # an id outside the dialect
    msg = rx.parse_char(bytes(b))
    assert msg.get_type().startswith("UNKNOWN") and not msg.get_signed()
    assert guard.screen(msg) and guard.counts["unverified"] == 1


def test_guard_decides_as_pymavlink_when_no_forgery_is_ahead_of_a_stream():
    """Differential check, seeded: genuine packets from two streams, replays of any
    earlier one, unsigned ones and wrongly keyed ones on a third stream. Where pymavlink's
    flaw is not triggered the guard must decide exactly as pymavlink does."""
    rng = random.Random(20240611)
    txs = [_sender(link_id=7), _sender(link_id=8, src=(2, 191))]
    wrong = _sender(key=OTHER_KEY, link_id=99)
    plain = _plain_receiver()
    rx, guard = _guarded_receiver()
    sent = []
    for i in range(600):
        kind = rng.choice(["genuine", "genuine", "replay", "unsigned", "wrong"])
        if kind == "genuine" or (kind == "replay" and not sent):
            pkt = _command(rng.choice(txs), i)
            sent.append(pkt)
        elif kind == "replay":
            pkt = rng.choice(sent)
        elif kind == "unsigned":
            pkt = _unsigned(i)
        else:
            pkt = _command(wrong, i)
        assert accepted(plain, pkt) == accepted(rx, pkt), (i, kind)
    assert guard.counts["old_timestamp"] > 50 and guard.counts["unsigned"] > 50
    assert guard.counts["bad_signature"] > 50


def test_guard_accepts_only_fresh_genuine_packets_under_forgery():
    """With forged future packets mixed in, what the guard accepts is genuine and, per
    stream, strictly newer than what it accepted before: never more than pymavlink's
    rules allow. And every fresh genuine packet is accepted."""
    rng = random.Random(7)
    tx = _sender()
    rx, guard = _guarded_receiver()
    last_ts, n_forged = -1, 0
    genuine = set()
    for i in range(400):
        if rng.random() < 0.3:
            pkt = forged_future(_command(tx, i), rng.randrange(1, TEN_YEARS_TICKS))
            n_forged += 1
            assert not accepted(rx, pkt)
            continue
        pkt = _command(tx, i)
        genuine.add(pkt)
        ts = signing.signature_block(pkt)[1]
        assert accepted(rx, pkt) and ts > last_ts
        last_ts = ts
    assert guard.counts["bad_signature"] == n_forged > 50


def test_reporter_at_most_every_10_s_and_only_after_new_rejections():
    r = signing.RejectionReporter(start_s=0.0)
    c = {"unsigned": 0, "bad_signature": 0}
    assert r.poll(c, 1.0) is None                      # nothing rejected yet
    c["unsigned"] = 3
    line = r.poll(c, 2.0)                              # the first one at once
    assert line and "rejected 3" in line and "unsigned 3" in line
    c["bad_signature"] = 1
    assert r.poll(c, 11.9) is None                     # under 10 s since the last line
    line = r.poll(c, 12.0)
    assert "rejected 1" in line and "bad_signature 1" in line and "total 4" in line
    assert r.poll(c, 30.0) is None                     # nothing new
    c["unsigned"] = 4
    line = r.poll(c, 31.0)                             # new, and 19 s since the last
    assert "rejected 1" in line and "unsigned 1" in line and "total 5" in line
    assert "\n" not in line


def test_reporter_flush_tells_the_rest():
    r = signing.RejectionReporter(start_s=0.0)
    c = {"unsigned": 1}
    assert r.poll(c, 0.5)
    c["unsigned"] = 2
    assert r.poll(c, 1.0) is None
    assert "rejected 1" in r.flush(c, 1.0)
    assert r.flush(c, 1.0) is None


# --------------------------------------------------------------------------- processes


class Relay:
    """UDP relay on loopback between the companion (udpout to `port`) and the vehicle,
    recording every datagram in each direction, in order, after it has been forwarded.
    Stands for someone who can read the link."""

    def __init__(self, vehicle_port: int, max_s: float = WALL_LIMIT_S):
        self.front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.front.bind(("127.0.0.1", 0))
        self.port = self.front.getsockname()[1]
        self.back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.back.bind(("127.0.0.1", 0))
        for s in (self.front, self.back):
            s.setblocking(False)
        self.vehicle = ("127.0.0.1", vehicle_port)
        self.to_vehicle: list[bytes] = []
        self.to_companion: list[bytes] = []
        self.lock = threading.Lock()
        self._stop = threading.Event()
        self._end = time.monotonic() + max_s
        self._peer = None
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        while not self._stop.is_set() and time.monotonic() < self._end:
            ready, _, _ = select.select([self.front, self.back], [], [], 0.05)
            for s in ready:
                for _ in range(1000):                 # bounded drain
                    try:
                        data, addr = s.recvfrom(65535)
                    except (BlockingIOError, ConnectionRefusedError):
                        break
                    if s is self.front:
                        self._peer = addr
                        self.back.sendto(data, self.vehicle)
                        with self.lock:
                            self.to_vehicle.append(data)
                    elif self._peer is not None:
                        try:
                            self.front.sendto(data, self._peer)
                        except ConnectionRefusedError:
                            pass
                        with self.lock:
                            self.to_companion.append(data)

    def commands(self) -> list[bytes]:
        with self.lock:
            return [d for d in self.to_vehicle if msg_id(d) == MSG_ID_SET_ACTUATOR]

    def close(self):
        self._stop.set()
        self._thread.join(timeout=5)
        self.front.close()
        self.back.close()


def msg_id(datagram: bytes) -> int:
    return datagram[7] | datagram[8] << 8 | datagram[9] << 16 if datagram[0] == 0xFD else -1


def start_sitl(tmp_path, port, key, duration_s, *extra, gcs="none"):
    log = tmp_path / "sitl.mcap"
    err = (tmp_path / "sitl.err").open("w")
    p = subprocess.Popen([PY, "-m", "companion.cli", "sitl", "--scenario", "2", "--listen",
                          f"udpin:127.0.0.1:{port}", "--gcs", gcs, "--lockstep",
                          "--duration", str(duration_s), "--log", str(log),
                          "--signing-key", str(key), *extra],
                         cwd=ROOT, stdout=subprocess.DEVNULL, stderr=err)
    return p, log, err


def start_companion(tmp_path, port, key, *extra):
    log = tmp_path / "companion.mcap"
    err = (tmp_path / "companion.err").open("w")
    p = subprocess.Popen([PY, "-m", "companion.cli", "companion", "--connect",
                          f"udpout:127.0.0.1:{port}", "--controller", "lpv", "--gains",
                          str(GAINS2), "--mission", str(SCEN2), "--payload-kg", "0.2",
                          "--log", str(log), "--signing-key", str(key), *extra],
                         cwd=ROOT, stdout=subprocess.DEVNULL, stderr=err)
    return p, log, err


def stats_of(log):
    (s,) = [m for t, _, m in read_messages(log) if t == "/stats"]
    return s


def stop_all(procs):
    for p in procs:
        if p.poll() is None:
            p.terminate()
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5)


class SignedFlight:
    """`sitl --lockstep --signing-key K` and `companion --signing-key K
    --exit-on-complete` through a Relay; `wait()` returns the two /stats."""

    def __init__(self, tmp_path, duration_s, gcs="none"):
        self.tmp = tmp_path
        self.key = key_file(tmp_path, KEY.hex().encode() + b"\n")
        self.port = free_udp_port()
        self.sitl, self.sitl_log, e1 = start_sitl(tmp_path, self.port, self.key, duration_s,
                                                  gcs=gcs)
        self.relay = Relay(self.port)
        self.comp, self.comp_log, e2 = start_companion(tmp_path, self.relay.port, self.key,
                                                       "--exit-on-complete")
        self._errs = (e1, e2)

    def wait_commands(self, n: int) -> list[bytes]:
        end = time.monotonic() + WALL_LIMIT_S
        while time.monotonic() < end and self.sitl.poll() is None:
            cmds = self.relay.commands()
            if len(cmds) >= n:
                return cmds
            time.sleep(0.002)
        raise AssertionError(f"fewer than {n} commands seen: "
                             + (self.tmp / "sitl.err").read_text()[-500:])

    def wait(self):
        """Both /stats records. The exit codes are checked by `assert_clean_exit`, after
        the test has looked at the stats (a locked-out companion may miss the vehicle's
        'scenario complete' and be stopped here instead: the stats say why)."""
        self.rc = {}
        try:
            for name, p, limit in (("sitl", self.sitl, WALL_LIMIT_S),
                                   ("companion", self.comp, 30.0)):
                try:
                    self.rc[name] = p.wait(timeout=limit)
                except subprocess.TimeoutExpired:
                    self.rc[name] = None
        finally:
            stop_all([self.sitl, self.comp])
            self.relay.close()
            for e in self._errs:
                e.close()
        return stats_of(self.sitl_log), stats_of(self.comp_log)

    def assert_clean_exit(self):
        assert self.rc == {"sitl": 0, "companion": 0}, \
            self.stderr("sitl")[-1000:] + self.stderr("companion")[-1000:]

    def stderr(self, who: str) -> str:
        return (self.tmp / f"{who}.err").read_text()

    def close(self):
        stop_all([self.sitl, self.comp])
        self.relay.close()


NO_REJECTIONS = {k: 0 for k in signing.REJECT_KINDS}


def test_signed_lockstep_flight(tmp_path):
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)     # a ground station
    gcs.bind(("127.0.0.1", 0))
    gcs.settimeout(0.05)
    f = SignedFlight(tmp_path, 3, gcs=f"udpout:127.0.0.1:{gcs.getsockname()[1]}")
    to_gcs = []
    try:
        end = time.monotonic() + WALL_LIMIT_S
        while time.monotonic() < end and f.sitl.poll() is None and len(to_gcs) < 20000:
            try:
                data, addr = gcs.recvfrom(65535)
            except socket.timeout:
                continue
            if not to_gcs:                  # an unsigned GCS heartbeat back: refused
                hb = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
                gcs.sendto(hb.heartbeat_encode(6, 8, 0, 0, 4).pack(hb), addr)
            to_gcs.append(data)
        sitl, comp = f.wait()
    finally:
        f.close()
        gcs.close()
    f.assert_clean_exit()
    assert sitl["gcs_signing_rejected"] == {**NO_REJECTIONS, "unsigned": 1}
    assert len(to_gcs) > 300 and all(
        d[2] & signing.IFLAG_SIGNED and signing.signature(KEY, d[:-6]) == d[-6:]
        for d in to_gcs)
    assert sitl["completed"] and sitl["steps"] == 301
    assert sitl["lockstep_timeouts"] == 0 and sitl["commands_accepted"] == 301
    assert sitl["failsafe_entries"] == 0
    assert sitl["signing_rejected"] == NO_REJECTIONS
    assert comp["steps"] == 301 and comp["signing_rejected"] == NO_REJECTIONS
    # Everything on the wire, both ways, is signed with the key, one link id per
    # process, timestamps strictly increasing per sender.
    for packets, link_id in ((f.relay.to_vehicle, comp["signing_link_id"]),
                             (f.relay.to_companion, sitl["signing_link_id"])):
        assert len(packets) > 300
        last = -1
        for d in packets:
            assert d[0] == 0xFD and d[2] & signing.IFLAG_SIGNED
            lid, ts, sig = signing.signature_block(d)
            assert lid == link_id and ts > last
            assert signing.signature(KEY, d[:-6]) == sig
            last = ts
    # and started from the wall clock (within a minute of now)
    assert abs(signing.signature_block(f.relay.to_vehicle[0])[1] - ticks(time.time())) \
        < 60 * signing.TICKS_PER_S


def _attacker():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    return s


def test_unsigned_wrong_key_and_replayed_commands_are_all_rejected(tmp_path):
    f = SignedFlight(tmp_path, 10)
    atk = _attacker()
    vehicle_addr = ("127.0.0.1", f.port)
    sent = {"unsigned": 0, "bad_signature": 0, "old_timestamp": 0}
    try:
        captured = f.wait_commands(30)
        link_id = signing.signature_block(captured[-1])[0]
        # Wrong key, but the companion's own stream id and a current timestamp.
        forger = _sender(key=OTHER_KEY, link_id=link_id, ts=ticks(time.time()))
        rng = random.Random(3)
        for i in range(N_ATTACK):
            t_usec = (i + 1) * 10_000
            # motors off, otherwise a valid command, from the companion's ids
            zero = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
            atk.sendto(zero.set_actuator_control_target_encode(
                t_usec, 0, 1, 1, [0.0] * 8).pack(zero), vehicle_addr)
            sent["unsigned"] += 1
            atk.sendto(forger.set_actuator_control_target_encode(
                t_usec, 0, 1, 1, [0.0] * 8).pack(forger), vehicle_addr)
            sent["bad_signature"] += 1
            atk.sendto(rng.choice(f.relay.commands()), vehicle_addr)   # already delivered
            sent["old_timestamp"] += 1
            time.sleep(0.001)
        # A correctly signed SETUP_SIGNING (new stream): still never acted on.
        insider = _sender(link_id=(link_id % 255) + 1, ts=ticks(time.time()))
        atk.sendto(insider.setup_signing_encode(1, 1, list(OTHER_KEY), 0).pack(insider),
                   vehicle_addr)
        n_at_attack_end = len(f.relay.commands())
        assert f.sitl.poll() is None, "the flight ended before the attack did"
        sitl, comp = f.wait()
    finally:
        atk.close()
        f.close()
    assert sitl["signing_rejected"] == {**NO_REJECTIONS, **sent}
    assert sent == {"unsigned": N_ATTACK, "bad_signature": N_ATTACK, "old_timestamp": N_ATTACK}
    assert sitl["setup_signing_refused"] == 1
    # The vehicle kept flying on the genuine companion's commands only.
    assert sitl["completed"] and sitl["lockstep_timeouts"] == 0
    assert sitl["commands_accepted"] == sitl["steps"] == 1001
    assert sitl["commands_stale"] == sitl["commands_future"] == 0
    assert sum(sitl["commands_rejected"].values()) == 0 and sitl["failsafe_entries"] == 0
    assert len(f.relay.commands()) - n_at_attack_end >= 100
    truth = [m for t, _, m in read_messages(f.sitl_log) if t == "/truth"]
    assert min(max(r["pwm"]) for r in truth) > 0.0 and sitl["impacts"] == 0
    assert comp["signing_rejected"] == NO_REJECTIONS
    err = f.stderr("sitl")
    assert "signing: rejected" in err
    assert [e for t, _, e in read_messages(f.sitl_log) if t == "/events"
            and e["kind"] == "signing"]
    f.assert_clean_exit()


def test_forged_future_timestamp_does_not_lock_out_the_companion(tmp_path):
    f = SignedFlight(tmp_path, 10)
    atk = _attacker()
    try:
        captured = f.wait_commands(50)
        genuine = captured[-1]
        forged = forged_future(genuine)
        assert signing.signature_block(forged)[0] == signing.signature_block(genuine)[0]
        assert forged[5:7] == bytes(COMPANION)        # the companion's (sys, comp)
        atk.sendto(forged, ("127.0.0.1", f.port))
        n_at_attack = len(f.relay.commands())
        assert f.sitl.poll() is None
        sitl, comp = f.wait()
    finally:
        atk.close()
        f.close()
    assert sitl["signing_rejected"] == {**NO_REJECTIONS, "bad_signature": 1}
    assert sitl["completed"] and sitl["lockstep_timeouts"] == 0
    assert sitl["commands_accepted"] == sitl["steps"] == 1001
    assert sitl["failsafe_entries"] == 0
    # Commands kept coming after the attack, and each step had its accepted command.
    assert len(f.relay.commands()) - n_at_attack >= 500
    f.assert_clean_exit()


def test_companion_rejects_unsigned_and_wrongly_signed_telemetry(tmp_path):
    """A scripted vehicle: 1.5 s of unsigned and wrongly keyed heartbeats and telemetry
    (the companion must never command), then 1 s of correctly signed ones (it must),
    then unsigned ATTITUDE only, about every 0.5 ms: a flood of rejected packets is no
    telemetry, so the companion must notice, while flooded, that telemetry stopped."""
    key = key_file(tmp_path, KEY)
    port = free_udp_port()
    veh = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=1,
                                     source_component=1, dialect="common")
    wrong = mavlink2.MAVLink(veh, srcSystem=1, srcComponent=1)
    wrong.signing.secret_key, wrong.signing.sign_outgoing = OTHER_KEY, True
    wrong.signing.link_id, wrong.signing.timestamp = 5, ticks(time.time())
    comp, log, err = start_companion(tmp_path, port, key, "--stale-timeout", "0.3")
    sent = {"unsigned": 0, "bad_signature": 0}
    got = {"bad phase": 0, "good phase": 0, "flood phase": 0}
    stale_while_flooded = False
    signed_heartbeats = []
    m = mavutil.mavlink

    def telemetry(mav, t_ms):
        if t_ms % 200 == 0:
            mav.heartbeat_send(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_GENERIC, 0, 0, 4)
        mav.local_position_ned_send(t_ms, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0)
        mav.attitude_send(t_ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        return 3 if t_ms % 200 == 0 else 2

    def listen(phase, until):
        while time.monotonic() < until:
            msg = veh.recv_match(blocking=True, timeout=max(0.0, until - time.monotonic()))
            if msg is None:
                continue
            if msg.get_type() == "SET_ACTUATOR_CONTROL_TARGET":
                got[phase] += 1
            elif msg.get_type() == "HEARTBEAT":
                signed_heartbeats.append(bool(msg.get_msgbuf()[2] & signing.IFLAG_SIGNED))

    try:
        end = time.monotonic() + WALL_LIMIT_S
        while time.monotonic() < end and veh.recv_match(type="HEARTBEAT", blocking=True,
                                                         timeout=0.5) is None:
            pass
        t_ms, start = 0, time.monotonic()
        while time.monotonic() - start < 1.5:
            t_ms += 10
            if (t_ms // 10) % 4 == 0:
                sent["bad_signature"] += telemetry(wrong, t_ms)
            else:
                sent["unsigned"] += telemetry(veh.mav, t_ms)
            listen("bad phase", time.monotonic() + 0.01)
        veh.setup_signing(KEY, sign_outgoing=True, link_id=6,
                          initial_timestamp=ticks(time.time()))
        start = time.monotonic()
        while time.monotonic() - start < 1.0:
            t_ms += 10
            telemetry(veh.mav, t_ms)
            listen("good phase", time.monotonic() + 0.01)
        # The flood: from a thread, one unsigned ATTITUDE every 0.5 ms or so, far
        # more often than the companion's 20 ms receive timeout.
        unsigned = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        flood = unsigned.attitude_encode(t_ms + 10, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0).pack(unsigned)
        (companion_addr,) = veh.clients
        n_flood, flooding = [], threading.Event()
        flooding.set()

        def flooder():
            n, end = 0, time.monotonic() + 3.0
            while flooding.is_set() and time.monotonic() < end:
                veh.port.sendto(flood, companion_addr)
                n += 1
                time.sleep(0.0005)
            n_flood.append(n)
        th = threading.Thread(target=flooder)
        th.start()
        end = time.monotonic() + 2.0
        while time.monotonic() < end and th.is_alive():
            listen("flood phase", time.monotonic() + 0.05)
            if "telemetry stale" in (tmp_path / "companion.err").read_text():
                stale_while_flooded = th.is_alive()
                break
        flooding.clear()
        th.join(timeout=10)
        sent["unsigned"] += n_flood[0]
    finally:
        comp.send_signal(signal.SIGTERM)
        try:
            comp.wait(timeout=20)
        finally:
            stop_all([comp])
            err.close()
            veh.close()
    text = (tmp_path / "companion.err").read_text()
    assert comp.returncode == 0, text
    assert got["bad phase"] == 0 and got["good phase"] > 20
    assert got["flood phase"] <= 2           # at most what was in flight
    assert stale_while_flooded and "telemetry stale" in text.split("vehicle 1/1 found")[1]
    assert signed_heartbeats and all(signed_heartbeats)
    stats = stats_of(log)
    assert stats["signing_rejected"] == {**NO_REJECTIONS, **sent}
    assert sent["unsigned"] > 100 and sent["bad_signature"] > 30
    assert stats["steps"] >= got["good phase"]       # some may be unread at the stop
    assert "signing: rejected" in text
    assert text.index("signing: rejected") < text.index("vehicle 1/1 found")

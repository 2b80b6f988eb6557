"""MAVLink 2 message signing for both processes: the key file, and a guard around
pymavlink's signature check.

Key file (`load_key`): exactly 32 raw bytes, or 64 hexadecimal characters with an
optional trailing newline; refused when group or others may access it (mode & 0o077,
as ssh refuses private keys) or when the key is all zero (SETUP_SIGNING's "signing
off" value).

Wire format (MAVLink 2 signing): a signed packet sets incompat flag 0x01 and appends
13 bytes: link id (uint8), timestamp (uint48, little endian, 10 us ticks since
2015-01-01 00:00:00 UTC), signature = first 6 bytes of
SHA-256(key + header + payload + crc + link id + timestamp). Receivers keep, per
stream (link id, system, component), the last accepted timestamp and accept only
larger ones.

`SigningGuard` (state: the receiver's `mav.signing` fields, its per-stream timestamps,
rejection counts by kind) sets a pymavlink `MAVLink` object to sign every packet it
sends and to refuse every packet it receives that is
    unsigned          no signature block (also MAVLink 1 frames);
    bad_signature     signed with another key, or altered after signing;
    old_timestamp     correctly signed but not newer than its stream's last packet
                      (a replay), or from a new stream more than 60 s behind (pymavlink);
    future_timestamp  correctly signed, from a new stream, more than MAX_AHEAD_S
                      (60 s) ahead of the receiver's own signing clock;
    unverified        a message id outside the dialect, which pymavlink returns
                      without checking any signature (`screen` drops it).

Why a guard: pymavlink 2.4.50's `MAVLink.check_signature` stores a stream's timestamp
*before* it verifies the signature, so one forged packet carrying a genuine sender's
stream id and a far-future timestamp makes every later genuine packet on that stream
"old", a lock-out from a single unauthenticated packet. The specification says a
timestamp is never taken from a badly signed packet. The guard verifies the signature
itself first and only then calls pymavlink's own check (which does the timestamp
rules and records the timestamp), so it accepts a subset of what pymavlink accepts and
a forged packet never moves a stream's timestamp. It works through pymavlink's normal
receive path (`recv_msg` / `recv_match` -> `parse_char` -> `decode` ->
`check_signature`), by shadowing `check_signature` on the one `MAVLink` instance.

Clock: the receiver's signing clock (`mav.signing.timestamp`, also the next outgoing
timestamp) is kept at or above the wall clock in ticks, so a process that has sent
little for a while does not see a peer's current timestamps as "future". Two peers'
clocks must therefore agree within 60 s: pymavlink already refuses a new stream more
than 60 s behind, and the guard one more than 60 s ahead.
"""
from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import stat
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Callable, Mapping, NamedTuple

from companion.core.config import ConfigError

KEY_LEN = 32                       # bytes
KEY_HEX_LEN = 2 * KEY_LEN          # characters
KEY_FILE_MAX_BYTES = 4096          # read no more than this from a key file
EPOCH_2015_UNIX_S = 1420070400     # 2015-01-01 00:00:00 UTC, s since 1970
TICKS_PER_S = 100_000              # signing timestamp unit: 10 us
MAX_AHEAD_S = 60.0                 # a new stream this far ahead of our clock is refused
SIGNATURE_BLOCK_LEN = 13           # link id (1) + timestamp (6) + signature (6)
SIGNATURE_LEN = 6
IFLAG_SIGNED = 0x01                # MAVLINK_IFLAG_SIGNED
SETUP_SIGNING_ID = 256             # never acted on, never forwarded, never logged
REPORT_EVERY_S = 10.0              # status line at most this often
REJECT_KINDS = ("unsigned", "bad_signature", "old_timestamp", "future_timestamp",
                "unverified")
_INVALID_SIGNATURE = "Invalid signature"   # pymavlink's MAVError / BAD_DATA reason


# --------------------------------------------------------------------------- pure parts


def parse_key(data: bytes, name: str) -> bytes:
    """The 32-byte key held in a key file's content `data`; `name` goes in the message.

    Accepted: exactly 32 raw bytes, or 64 hex digits optionally followed by one newline
    ("\\n" or "\\r\\n"). Raises ConfigError (one line naming the file) otherwise.
    """
    if len(data) == KEY_LEN:
        key = bytes(data)
    else:
        text = data
        if text.endswith(b"\r\n"):
            text = text[:-2]
        elif text.endswith(b"\n"):
            text = text[:-1]
        if len(text) != KEY_HEX_LEN:
            found = (f"more than {KEY_FILE_MAX_BYTES}" if len(data) > KEY_FILE_MAX_BYTES
                     else str(len(data)))
            raise ConfigError(f"signing key file {name}: expected {KEY_LEN} raw bytes or "
                              f"{KEY_HEX_LEN} hex characters, found {found} bytes")
        try:
            key = bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            raise ConfigError(f"signing key file {name}: {KEY_HEX_LEN} characters but not "
                              f"hexadecimal") from None
    if not any(key):
        raise ConfigError(f"signing key file {name}: the key is all zero (that value "
                          f"turns signing off)")
    return key


def load_key(path: Path) -> bytes:
    """Read and validate a signing key file (see `parse_key`); refuses a file that group
    or others may access (mode & 0o077 != 0), as ssh does. Raises ConfigError."""
    name = str(path)
    try:
        # O_NONBLOCK: a FIFO in place of the file must not hang the start-up.
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except OSError as exc:
        raise ConfigError(f"signing key file {name}: {(exc.strerror or str(exc)).lower()}"
                          ) from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise ConfigError(f"signing key file {name}: not a regular file")
        mode = stat.S_IMODE(st.st_mode)
        if mode & 0o077:
            raise ConfigError(f"signing key file {name}: permissions {mode:04o} let group "
                              f"or others access it; run: chmod 600 {name}")
        data = os.read(fd, KEY_FILE_MAX_BYTES + 1)
    finally:
        os.close(fd)
    return parse_key(data, name)


def add_key_option(ap) -> None:
    """The --signing-key option of both processes (an argparse parser)."""
    ap.add_argument("--signing-key", type=Path, default=None, metavar="FILE",
                    help="MAVLink 2 signing: 32 raw bytes or 64 hex characters, mode 600; "
                         "sign everything sent, drop unsigned or badly signed input")


def load_key_option(path: Path | None) -> bytes | None:
    """The key of --signing-key, or None when it is not given."""
    return None if path is None else load_key(path)


def ticks_from_unix(unix_s: float) -> int:
    """Signing timestamp (10 us ticks since 2015-01-01 UTC) of a Unix time in s."""
    return max(int((unix_s - EPOCH_2015_UNIX_S) * TICKS_PER_S), 0)


def signature(key: bytes, signed_part: bytes) -> bytes:
    """The 6-byte signature of a packet whose bytes up to the signature (header,
    payload, crc, link id, timestamp) are `signed_part`."""
    return hashlib.sha256(bytes(key) + bytes(signed_part)).digest()[:SIGNATURE_LEN]


def signature_block(msgbuf: bytes) -> tuple[int, int, bytes]:
    """(link id, timestamp in ticks, signature) of a signed MAVLink 2 packet."""
    block = bytes(msgbuf[-SIGNATURE_BLOCK_LEN:])
    return block[0], int.from_bytes(block[1:7], "little"), block[7:]


def new_link_id() -> int:
    """A link id for this process, 1..255 (0 is left out: pymavlink's mavfile adopts a
    peer's link id when its own is 0). Random, so a restarted process opens a new
    stream rather than continuing one whose last timestamp may be ahead of its clock."""
    return secrets.randbelow(255) + 1


# --------------------------------------------------------------------------- the guard


class SigningGuard:
    """Signing on one pymavlink `MAVLink` object (see the module docstring).

    mav: the `MAVLink` instance (a mavfile's `.mav`, or a bare one); key: 32 bytes;
    link_id: 0..255, the link id of every packet sent; clock: Unix time in s (wall),
    read at construction and at each signed packet received; max_ahead_s: limit for a
    new stream's timestamp above the receiver's clock, s.
    `counts` holds the rejections by kind (REJECT_KINDS).
    """

    def __init__(self, mav, key: bytes, link_id: int, clock: Callable[[], float] = time.time,
                 max_ahead_s: float = MAX_AHEAD_S):
        key = bytes(key)
        if len(key) != KEY_LEN:
            raise ValueError(f"signing key must be {KEY_LEN} bytes, not {len(key)}")
        if not 0 <= int(link_id) <= 255:
            raise ValueError(f"link id {link_id} is outside 0..255")
        original = getattr(mav, "check_signature", None)
        if not callable(original) or not hasattr(mav, "signing"):
            raise TypeError("not a pymavlink MAVLink object with signing support")
        self.link_id = int(link_id)
        self.counts: Counter = Counter({k: 0 for k in REJECT_KINDS})
        self._mav = mav
        self._key = key
        self._clock = clock
        self._ahead_ticks = int(max_ahead_s * TICKS_PER_S)
        self._pymavlink_check = original
        self._pending: str | None = None
        s = mav.signing
        s.secret_key = key
        s.sign_outgoing = True
        s.link_id = self.link_id
        s.timestamp = max(int(s.timestamp), ticks_from_unix(clock()))
        s.allow_unsigned_callback = self._refused
        # decode() calls self.check_signature(...): an instance attribute shadows the
        # class's method for this object only.
        mav.check_signature = self._check_signature

    def sync_clock(self) -> None:
        """Keep the signing clock (and so the next outgoing timestamp) >= wall time."""
        s = self._mav.signing
        s.timestamp = max(int(s.timestamp), ticks_from_unix(self._clock()))

    def _check_signature(self, msgbuf, src_system: int, src_component: int) -> bool:
        """Replacement for MAVLink.check_signature: verify first, then pymavlink's check."""
        self._pending = None
        self.sync_clock()
        link_id, ts, sig = signature_block(msgbuf)
        if not hmac.compare_digest(signature(self._key, bytes(msgbuf[:-SIGNATURE_LEN])), sig):
            self._pending = "bad_signature"        # no stream timestamp is touched
            return False
        s = self._mav.signing
        if (link_id, src_system, src_component) not in s.stream_timestamps and \
                ts > int(s.timestamp) + self._ahead_ticks:
            self._pending = "future_timestamp"
            return False
        if not self._pymavlink_check(msgbuf, src_system, src_component):
            # The signature is good, so pymavlink refused the timestamp: not newer than
            # the stream's last one, or a new stream more than a minute behind.
            self._pending = "old_timestamp"
            return False
        return True

    def _refused(self, mav, msg_id: int) -> bool:
        """pymavlink's allow_unsigned_callback: consulted for every packet that is
        unsigned or failed `_check_signature`. Counts it by kind; accepts nothing."""
        kind = self._pending or "unsigned"
        self._pending = None
        self.counts[kind] += 1
        return False

    def screen(self, msg) -> bool:
        """True when the shell must drop `msg` for signing reasons: a rejection pymavlink
        returned as BAD_DATA (already counted), or anything not verified as signed (a
        message id outside the dialect is returned unchecked by pymavlink; counted).
        Other BAD_DATA (a bad CRC, a bad prefix) is left to the shell."""
        if msg.get_type() == "BAD_DATA":
            return getattr(msg, "reason", "") == _INVALID_SIGNATURE
        if not msg.get_signed():
            self.counts["unverified"] += 1
            return True
        return False

    def total(self) -> int:
        return sum(self.counts.values())


def guard_connection(conn, key: bytes, link_id: int,
                     clock: Callable[[], float] = time.time) -> SigningGuard:
    """A SigningGuard on a pymavlink mavfile's MAVLink object.

    Signing needs MAVLink 2, so the connection must already speak it (MAVLINK20 set
    before the dialect was loaded). Protocol auto-detection is switched off: on a
    version change mavutil replaces `conn.mav` by a fresh MAVLink object, which would
    silently drop the key and accept unsigned packets.
    """
    if str(getattr(conn, "WIRE_PROTOCOL_VERSION", "")) != "2.0":
        raise ConfigError("signing needs MAVLink 2 (set MAVLINK20=1 before pymavlink loads)")
    conn.first_byte = False
    return SigningGuard(conn.mav, key, link_id, clock=clock)


# --------------------------------------------------------------------------- reporting


def summary(counts: Mapping[str, int]) -> str:
    """'unsigned 3, bad_signature 1' (kinds with a count), or 'none'."""
    return ", ".join(f"{k} {n}" for k, n in counts.items() if n) or "none"


class _Throttled:
    """A report at most every `every_s` seconds (monotonic time passed in), and only
    when some count grew since the previous one (`_report` returns None otherwise);
    `flush` at exit tells what is left, whatever the time."""

    def __init__(self, start_s: float, every_s: float = REPORT_EVERY_S):
        self.every_s = every_s
        self._last_s = start_s - every_s          # the first rejection is told at once

    def due(self, now_s: float) -> bool:
        """Whether `poll` may report now (so the caller can skip gathering counts)."""
        return now_s - self._last_s >= self.every_s

    def poll(self, counts, now_s: float):
        """The report to tell now, or None."""
        return self._report(counts, now_s) if self.due(now_s) else None

    def flush(self, counts, now_s: float):
        """At exit: a last report for anything not told yet, regardless of time."""
        return self._report(counts, now_s)


class RejectionReporter(_Throttled):
    """The status line of one set of counts {kind: n}. `label` opens the line
    ("signing: rejected 3 messages since the last report (unsigned 3); total 3")."""

    def __init__(self, start_s: float, every_s: float = REPORT_EVERY_S,
                 label: str = "signing"):
        super().__init__(start_s, every_s)
        self.label = label
        self._reported: Counter = Counter()

    def _report(self, counts: Mapping[str, int], now_s: float) -> str | None:
        new = Counter({k: int(n) - self._reported[k] for k, n in counts.items()})
        n_new = sum(v for v in new.values() if v > 0)
        if n_new == 0:
            return None
        self._reported = Counter({k: int(n) for k, n in counts.items()})
        self._last_s = now_s
        return (f"{self.label}: rejected {n_new} messages since the last report "
                f"({summary(+new)}); total {sum(self._reported.values())}")


class StatusReport(NamedTuple):
    """What StatusReporter tells: `line` for stderr, `parts` {group: text} for /events."""
    line: str
    parts: dict


class StatusReporter(_Throttled):
    """The periodic status line of a process over every kind of rejection it counts,
    in groups: {group: {kind: count}} (e.g. "telemetry", "signing", "commands").

    The line lists the new rejections and then the totals of ALL groups by kind, each
    group as "<group>: rejected N (kind n, ...)":
        rejected 3 since the last report (signing unsigned 2, telemetry bad data 1);
        totals: signing: rejected 2 (unsigned 2) | telemetry: rejected 1 (bad data 1)
    (one line). `parts` of the returned report holds, for each group with new
    rejections, its own text, for a per-group /events record."""

    def __init__(self, start_s: float, every_s: float = REPORT_EVERY_S):
        super().__init__(start_s, every_s)
        self._reported: dict[tuple[str, str], int] = {}

    def _report(self, groups: Mapping[str, Mapping[str, int]], now_s: float
                ) -> StatusReport | None:
        flat = {(g, k): int(n) for g, kinds in groups.items() for k, n in kinds.items()}
        new = {gk: n - self._reported.get(gk, 0) for gk, n in flat.items()}
        new = {gk: n for gk, n in new.items() if n > 0}
        if not new:
            return None
        self._reported = flat
        self._last_s = now_s
        totals = []
        parts = {}
        for g, kinds in groups.items():
            tot = sum(int(n) for n in kinds.values())
            totals.append(f"{g}: rejected {tot} ({summary(kinds)})")
            n_new = sum(n for (gg, _), n in new.items() if gg == g)
            if n_new:
                parts[g] = f"{g}: rejected {n_new} since the last report, total {tot} " \
                           f"({summary(kinds)})"
        told = ", ".join(f"{g} {k} {n}" for (g, k), n in new.items())
        line = (f"rejected {sum(new.values())} since the last report ({told}); "
                f"totals: " + " | ".join(totals))
        return StatusReport(line, parts)

    def tell(self, groups: Callable[[], Mapping[str, Mapping[str, int]]], now_s: float,
             final: bool, prog: str, event: Callable[[str, str], None]) -> None:
        """The shells' status line: the report due now (at exit, `final`, whatever is
        left) printed as "prog: line" on stderr, each group's text handed to
        event(group, text) for /events. `groups` is called only when a report is due."""
        if not final and not self.due(now_s):
            return
        rep = self._report(groups(), now_s)
        if rep is not None:
            print(f"{prog}: {rep.line}", file=sys.stderr, flush=True)
            for group, text in rep.parts.items():
                event(group, text)

"""The vehicle's MAVLink links: opening them, and receiving on them.

`open_link` makes a pymavlink connection (system 1, component 1, MAVLink 2, one
datagram at a time). `LinkIO` (a part of sitl.vehicle.loop.Vehicle) waits on every link
(`poll`), reads what is queued (`_drain`) and sorts each message (`_handle`): dropped
while the companion link is blacked out, screened by the signing guard, bad data,
SETUP_SIGNING refused, messages of an unknown id or from a source other than the
companion ignored; TIMESYNC answered on any link; HEARTBEAT and
SET_ACTUATOR_CONTROL_TARGET of the companion taken (commands.CommandLaw._command).
It also keeps the rejection counts and the stderr status line.
"""
from __future__ import annotations

import select
import socket
import time

from pymavlink import mavutil

from companion.link.framing import align_datagrams
from companion.link.signing import SETUP_SIGNING_ID

from .commands import COMPONENT_ID, SYSTEM_ID
from .options import _LINK_RE, PROG

UDP_CLIENT_TIMEOUT_S = 5.0        # udpin: forget a second client silent this long
POLL_MAX_S = 0.05                 # longest single select(), so signals are seen quickly
STATUS_CHECK_S = 0.25             # wall s between checks of the status line


def open_link(device: str):
    """A pymavlink connection as system 1, component 1, MAVLink 2, common dialect.

    pymavlink binds udpin sockets with SO_REUSEADDR, so on Linux a second vehicle could
    bind the same port and silently share its traffic: a plain bind first refuses a port
    in use (OSError).
    """
    m = _LINK_RE.match(device)
    if m and m.group(1) == "udpin":
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            probe.bind((m.group(2), int(m.group(3))))
    mavutil.set_dialect("common")
    conn = mavutil.mavlink_connection(device, source_system=SYSTEM_ID,
                                      source_component=COMPONENT_ID, robust_parsing=True,
                                      udp_timeout=UDP_CLIENT_TIMEOUT_S)
    conn.framing = align_datagrams(conn)      # one datagram at a time (udpframing)
    return conn



class LinkIO:
    """Receiving and the rejection counts, as a part of sitl.vehicle.loop.Vehicle."""

    def vehicle_time_ns(self) -> int:
        """Sim time now, ns: t_k, plus the elapsed part of the period in real time."""
        t = self.t
        if not self.opt.lockstep:
            t += min(max(time.monotonic() - self.tick_wall, 0.0) * self.opt.speed, self.dt)
        return int(round(t * 1e9))

    def poll(self, timeout_s: float) -> None:
        """Wait up to timeout_s for input on any link and handle everything queued."""
        fds = {link.port.fileno(): (name, link) for name, link in self.links}
        try:
            ready, _, _ = select.select(list(fds), [], [], max(timeout_s, 0.0))
        except InterruptedError:       # pragma: no cover - PEP 475 retries select
            return
        for fd in ready:
            name, link = fds[fd]
            self._drain(name, link)
        now = time.monotonic()
        if now >= self.next_status_check:
            self.next_status_check = now + STATUS_CHECK_S
            self._report_status(final=False)

    def _drain(self, name: str, link) -> None:
        for _ in range(10000):         # bounded: at most this many messages per call
            msg = link.recv_msg()
            if msg is None:
                # recv_msg reads one datagram per call; keep going while more are queued.
                more, _, _ = select.select([link.port], [], [], 0.0)
                if not more:
                    return
                continue
            self._handle(name, link, msg)

    def _handle(self, name: str, link, msg) -> None:
        if self.blacked and name == "companion":
            self.count["blackout_dropped"] += 1    # the radio is out: never seen
            return
        guard = self.guards.get(name)
        if guard is not None and guard.screen(msg):
            return                             # counted by the guard; not a sign of life
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self.bad_data[name] += 1
            return
        if msg.get_msgId() == SETUP_SIGNING_ID:
            self.count["setup_signing_refused"] += 1   # never acted on nor forwarded
            return
        if kind.startswith("UNKNOWN"):
            # An id outside the dialect: pymavlink gives it no source ids; never acted on.
            (self.ignored if name == "companion" else self.gcs_ignored)["UNKNOWN"] += 1
            return
        if name == "companion" and \
                (msg.get_srcSystem(), msg.get_srcComponent()) != self.opt.companion_id:
            # Someone else on the companion's port: never obeyed, no sign of life.
            if kind == "SET_ACTUATOR_CONTROL_TARGET":
                self.rejected["wrong_source"] += 1
            else:
                self.ignored["other source"] += 1
            return
        if kind == "TIMESYNC":
            if msg.tc1 == 0:
                link.mav.timesync_send(self.vehicle_time_ns(), msg.ts1)
                self.count["timesync_answered"] += 1
            else:
                (self.ignored if name == "companion" else self.gcs_ignored)["TIMESYNC_reply"] += 1
            if name == "companion":
                self.last_companion_rx = time.monotonic()
            return
        if name != "companion":
            if kind != "HEARTBEAT":
                self.gcs_ignored[kind] += 1
            return
        self.last_companion_rx = time.monotonic()
        if kind == "HEARTBEAT":
            self.companion_seen = True
            self.count["heartbeats_received"] += 1
        elif kind == "SET_ACTUATOR_CONTROL_TARGET":
            self._command(msg)
        else:
            self.ignored[kind] += 1

    def rejections(self) -> dict:
        """Every rejection count by group and kind: {group: {kind: n}}."""
        groups = {"commands": dict(self.rejected),
                  "bad data": {name: self.bad_data[name] for name, _ in self.links}}
        for name, link in self.links:
            framing = getattr(link, "framing", None)
            if framing is not None:
                groups["framing" if name == "companion" else f"{name} framing"] = \
                    dict(framing.counts)
        for name, guard in self.guards.items():
            groups["signing" if name == "companion" else f"{name} signing"] = dict(guard.counts)
        return groups

    def _report_status(self, final: bool) -> None:
        self.reporter.tell(self.rejections, time.monotonic(), final, PROG,
                           lambda group, text: self._event(self.t, group, text))

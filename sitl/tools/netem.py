"""A lossy UDP link between the companion and the vehicle, on loopback only: random
loss, delay with jitter (which reorders packets), duplicates and blackouts, in both
directions, from a seeded generator. Bounded: it exits after --max-s wall seconds or
when nothing has passed for --idle-s.

    python -m sitl.tools.netem --listen 127.0.0.1:A --to 127.0.0.1:B --loss 0.1 --jitter-ms 20

The companion connects to A (udpout), the vehicle listens on B (udpin). Counts of what
it did go to stdout as one JSON line at exit.
"""
from __future__ import annotations

import argparse
import heapq
import json
import random
import select
import signal
import socket
import sys
import time
from dataclasses import dataclass, field


@dataclass
class Impairment:
    loss: float = 0.0            # probability a packet is dropped
    delay_ms: float = 0.0        # fixed delay
    jitter_ms: float = 0.0       # extra uniform delay in [0, jitter]
    duplicate: float = 0.0       # probability a packet is sent twice
    blackouts: list = field(default_factory=list)   # [(t0_s, t1_s)] since start: drop all


RCVBUF_BYTES = 4 << 20      # receive buffer of each side (the kernel may cap it)


def _addr(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if host not in ("127.0.0.1", "localhost"):
        raise argparse.ArgumentTypeError(f"{text}: loopback addresses only")
    return "127.0.0.1", int(port)


def _blackout(text: str) -> tuple[float, float]:
    t0, _, dur = text.partition(":")
    return float(t0), float(t0) + float(dur)


def run(listen: tuple[str, int], to: tuple[str, int], imp: Impairment, seed: int,
        max_s: float, idle_s: float) -> dict:
    rng = random.Random(seed)
    side_c = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    side_v = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for s in (side_c, side_v):
        # room for a burst while the proxy is not scheduled: the losses are its own, drawn
        # from the seed, not a full socket buffer's
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF_BYTES)
    side_c.bind(listen)
    side_v.bind(("127.0.0.1", 0))
    companion = None
    queue: list = []
    seq = 0
    stats = {"to_vehicle": 0, "to_companion": 0, "dropped": 0, "blackout_dropped": 0,
             "duplicated": 0, "delivered": 0}
    start = last_traffic = time.monotonic()
    stop = {"now": False}
    signal.signal(signal.SIGTERM, lambda *_: stop.update(now=True))
    signal.signal(signal.SIGINT, lambda *_: stop.update(now=True))

    def schedule(data: bytes, sock, addr, now: float) -> None:
        nonlocal seq
        t = now - start
        if any(t0 <= t < t1 for t0, t1 in imp.blackouts):
            stats["blackout_dropped"] += 1
            return
        if rng.random() < imp.loss:
            stats["dropped"] += 1
            return
        copies = 2 if rng.random() < imp.duplicate else 1
        stats["duplicated"] += copies - 1
        for _ in range(copies):
            release = now + (imp.delay_ms + rng.uniform(0.0, imp.jitter_ms)) / 1000.0
            heapq.heappush(queue, (release, seq, sock, addr, data))
            seq += 1

    while not stop["now"]:
        now = time.monotonic()
        if now - start > max_s or now - last_traffic > idle_s:
            break
        timeout = 0.05 if not queue else max(0.0, min(0.05, queue[0][0] - now))
        ready, _, _ = select.select([side_c, side_v], [], [], timeout)
        now = time.monotonic()
        for sock in ready:
            try:
                data, addr = sock.recvfrom(65535)
            except OSError:
                continue
            last_traffic = now
            if sock is side_c:
                companion = addr
                stats["to_vehicle"] += 1
                schedule(data, side_v, to, now)
            elif companion is not None:
                stats["to_companion"] += 1
                schedule(data, side_c, companion, now)
        while queue and queue[0][0] <= time.monotonic():
            _, _, sock, addr, data = heapq.heappop(queue)
            try:
                sock.sendto(data, addr)
                stats["delivered"] += 1
            except OSError:
                pass
    side_c.close()
    side_v.close()
    return stats


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sitl.tools.netem", description=__doc__.split("\n\n")[0])
    ap.add_argument("--listen", type=_addr, required=True, help="127.0.0.1:PORT for the companion")
    ap.add_argument("--to", type=_addr, required=True, help="127.0.0.1:PORT of the vehicle")
    ap.add_argument("--loss", type=float, default=0.0)
    ap.add_argument("--delay-ms", type=float, default=0.0)
    ap.add_argument("--jitter-ms", type=float, default=0.0)
    ap.add_argument("--duplicate", type=float, default=0.0)
    ap.add_argument("--blackout", type=_blackout, action="append", default=[],
                    metavar="T0:DURATION", help="drop everything from T0 s for DURATION s")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--max-s", type=float, default=900.0)
    ap.add_argument("--idle-s", type=float, default=10.0)
    args = ap.parse_args(argv)
    for name in ("loss", "duplicate"):
        if not 0.0 <= getattr(args, name) <= 1.0:
            print(f"netem: --{name} must be in [0, 1]", file=sys.stderr)
            return 2
    imp = Impairment(args.loss, args.delay_ms, args.jitter_ms, args.duplicate, args.blackout)
    stats = run(args.listen, args.to, imp, args.seed, args.max_s, args.idle_s)
    print(json.dumps(stats))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The loop's reference for `lpvftc bench`: a bare UDP echo on loopback.

`python -m sitl.tools.bench.echo` binds 127.0.0.1 on a free port, prints the port on
stdout, then sends every datagram it receives back to its sender, unchanged, until it
is terminated. No parsing, no MAVLink: what the operating system and Python's socket
calls cost for one datagram each way.
"""
from __future__ import annotations

import contextlib
import signal
import socket
import sys


def main() -> int:
    signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(0))
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock, \
            contextlib.suppress(KeyboardInterrupt):
        sock.bind(("127.0.0.1", 0))
        print(sock.getsockname()[1], flush=True)
        while True:
            data, addr = sock.recvfrom(65535)
            sock.sendto(data, addr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

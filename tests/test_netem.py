"""The lossy loopback link used for link-fault runs."""
from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading
import time

from sitl.sim.udp_run import free_udp_port


def _through(n, *args, gap_s=0.0005):
    a, b = free_udp_port(), free_udp_port()
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle.bind(("127.0.0.1", b))
    vehicle.settimeout(0.5)
    proxy = subprocess.Popen([sys.executable, "-m", "sitl.tools.netem", "--listen", f"127.0.0.1:{a}",
                              "--to", f"127.0.0.1:{b}", "--idle-s", "1.5", *args],
                             stdout=subprocess.PIPE, text=True)
    time.sleep(0.5)
    comp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    got = []

    def receive():   # concurrently: a socket buffer holds only a few hundred datagrams
        while True:
            try:
                got.append(int.from_bytes(vehicle.recv(64), "big"))
            except socket.timeout:
                return
    rx = threading.Thread(target=receive)
    rx.start()
    try:
        for i in range(n):
            comp.sendto(i.to_bytes(4, "big"), ("127.0.0.1", a))
            time.sleep(gap_s)
        rx.join(timeout=30)
    finally:
        out, _ = proxy.communicate(timeout=20)
        comp.close()
        vehicle.close()
    return got, json.loads(out.strip().splitlines()[-1])


def test_loss_rate_and_counts():
    got, stats = _through(2000, "--loss", "0.3", "--seed", "3")
    assert stats["to_vehicle"] == 2000
    assert stats["dropped"] + len(got) == 2000
    assert 0.25 < stats["dropped"] / 2000 < 0.35
    assert got == sorted(got)                       # no jitter: order kept


def test_jitter_reorders_but_loses_nothing():
    got, stats = _through(500, "--jitter-ms", "20", "--seed", "4")
    assert sorted(got) == list(range(500)) and got != sorted(got)


def test_refuses_non_loopback():
    res = subprocess.run([sys.executable, "-m", "sitl.tools.netem", "--listen", "10.0.0.1:5000",
                          "--to", "127.0.0.1:5001"], capture_output=True, text=True, timeout=30)
    assert res.returncode == 2 and "loopback" in res.stderr

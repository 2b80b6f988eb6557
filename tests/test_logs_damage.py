"""Damaged logs say where they lost data: `SourceStats.damage` (companion.logs.records.
Damage) covers the log time of every message lost, and only stretches where messages
were lost, for an MCAP written by McapLog and a tlog, 4 KB altered in the middle or the
middle third cut out."""
from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from companion.logs import mcaplog
from companion.logs.source import read_all

RATE_HZ = 100.0
DURATION_S = 30.0
N = int(RATE_HZ * DURATION_S)
T0_US = 1_700_000_000_000_000


class _LogClock:
    """A stand-in for the time module in mcaplog: monotonic() is the log time of the
    last message, so that McapLog flushes a chunk every flush_s of log time (as it does
    of wall time in a live run)."""

    def __init__(self):
        self.t = 0.0

    def monotonic(self) -> float:
        return self.t


def write_mcap(path, monkeypatch) -> None:
    clock = _LogClock()
    monkeypatch.setattr(mcaplog, "time", clock)
    log = mcaplog.McapLog(path, flush_s=0.5)
    for k in range(N):
        t = k / RATE_HZ
        clock.t = t
        log.log("/mavlink/ATTITUDE", t, {"time_boot_ms": 10 * k, "roll": 0.01, "pitch": 0.0,
                                         "yaw": 0.0, "rollspeed": 0.0, "pitchspeed": 0.0,
                                         "yawspeed": 0.0})
        log.log("/estimate", t, {"t_s": t, "x_hat": [0.0] * 12})
    log.close()


def write_tlog(path) -> None:
    from pymavlink.dialects.v20 import ardupilotmega as mod
    mav = mod.MAVLink(None, srcSystem=1, srcComponent=1)
    out = []
    for k in range(N):
        t_us = T0_US + int(k * 1e6 / RATE_HZ)
        for m in (mod.MAVLink_attitude_message(10 * k, 0.01, 0.0, 0.0, 0.0, 0.0, 0.0),
                  mod.MAVLink_raw_imu_message(10_000 * k, 1, 2, 3, 4, 5, 6, 7, 8, 9)):
            out.append(struct.pack(">Q", t_us) + m.pack(mav))
        if k % 100 == 0:
            out.append(struct.pack(">Q", t_us)
                       + mod.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3).pack(mav))
    path.write_bytes(b"".join(out))


def damaged(data: bytes, how: str, rng) -> bytes:
    mid = len(data) // 2
    if how == "altered":
        b = bytearray(data)
        b[mid:mid + 4096] = rng.integers(0, 256, 4096, dtype=np.uint8).tobytes()
        return bytes(b)
    # the middle third, give or take a few bytes (a cut that falls on record boundaries
    # at both ends leaves a file that frames whole: a jump in time, not damage)
    third = len(data) // 3
    return data[:third] + data[2 * third + int(rng.integers(1, 7)):]


def attitude_times(records) -> dict[int, float]:
    """time_boot_ms -> t_s of each ATTITUDE record."""
    return {r.data.time_boot_ms: r.t_s for r in records if r.kind == "ATTITUDE"}


def assert_damage_covers_the_loss(whole, got, stats) -> None:
    ref, kept = attitude_times(whole), attitude_times(got)
    lost = [ref[tb] for tb in ref if tb not in kept]
    assert len(lost) >= 20                           # the damage did lose samples
    spans = [(d.t_start_s, d.t_end_s) for d in stats.damage]
    assert spans and stats.messages_bad >= len(spans)
    # every lost sample's log time lies in a reported span ...
    assert all(any(a <= t <= b for a, b in spans) for t in lost)
    # ... and no span holds a sample that was read (a span is between two good messages)
    assert not any(a < t < b for t in kept.values() for a, b in spans)
    assert all(d.what and "\n" not in d.what for d in stats.damage)
    # the samples after the damage are read again
    assert max(kept) == max(ref)


@pytest.mark.parametrize("how", ["altered", "cut"])
def test_damaged_mcap_reports_the_spans_it_lost(tmp_path, monkeypatch, how):
    # Given a 30 s, 100 Hz MCAP log written by McapLog (a chunk every 0.5 s), when 4 KB
    # in its middle are altered or its middle third is cut out, then the reader reads
    # the rest and reports damage spans that cover every lost sample's time and no
    # sample it read, with the lost messages by topic where the chunk's index survived.
    path = tmp_path / "whole.mcap"
    write_mcap(path, monkeypatch)
    whole, whole_stats = read_all(path)
    assert not whole_stats.damage and whole_stats.messages_bad == 0
    bad = tmp_path / f"{how}.mcap"
    bad.write_bytes(damaged(path.read_bytes(), how, np.random.default_rng(7)))
    got, stats = read_all(bad)
    assert_damage_covers_the_loss(whole, got, stats)
    lost_att = N - sum(r.kind == "ATTITUDE" for r in got)
    counted = sum(d.lost.get("/mavlink/ATTITUDE", 0) for d in stats.damage)
    assert counted <= lost_att
    if how == "altered":            # the summary survived: it tells what was lost
        assert stats.messages_lost["/mavlink/ATTITUDE"] == lost_att
        assert stats.messages_lost["/estimate"] == N - stats.ignored["/estimate"]
    else:                           # its offsets moved with the cut: nothing known
        assert stats.messages_lost == {}
    assert any("damaged" in n for n in stats.notes)


@pytest.mark.parametrize("how", ["altered", "cut"])
def test_damaged_tlog_reports_the_spans_it_lost(tmp_path, how):
    # Given a 30 s, 100 Hz tlog, when 4 KB in its middle are altered or its middle third
    # is cut out, then the reader re-synchronises on the next valid record and reports
    # damage spans that cover every lost sample's time and no sample it read.
    path = tmp_path / "whole.tlog"
    write_tlog(path)
    whole, whole_stats = read_all(path)
    assert not whole_stats.damage and whole_stats.messages_bad == 0
    bad = tmp_path / f"{how}.tlog"
    bad.write_bytes(damaged(path.read_bytes(), how, np.random.default_rng(11)))
    got, stats = read_all(bad)
    assert_damage_covers_the_loss(whole, got, stats)


def test_a_cut_end_is_a_span_to_infinity(tmp_path, monkeypatch):
    # Given a log cut inside its last records (a killed process), when read, then the
    # one damage span starts at the last message read and ends at +inf.
    path = tmp_path / "whole.mcap"
    write_mcap(path, monkeypatch)
    data = path.read_bytes()
    for name, content in (("cut.mcap", data[:len(data) * 9 // 10]),):
        f = tmp_path / name
        f.write_bytes(content)
        got, stats = read_all(f)
        assert len(stats.damage) == 1
        d = stats.damage[0]
        assert d.t_start_s == max(r.t_s for r in got) and math.isinf(d.t_end_s)


def test_a_damaged_chunk_names_the_messages_it_held(tmp_path, monkeypatch):
    # Given an MCAP log with one byte altered inside the data of one chunk (its length,
    # and the message index records after it, whole), when read, then one damage span
    # covers exactly that chunk's time range (from the last message before it to the
    # first after), and names its messages by topic as its index records count them.
    from mcap.reader import make_reader
    path = tmp_path / "whole.mcap"
    write_mcap(path, monkeypatch)
    with path.open("rb") as fh:
        chunks = make_reader(fh).get_summary().chunk_indexes
    c = chunks[len(chunks) // 2]
    b = bytearray(path.read_bytes())
    b[c.chunk_start_offset + c.chunk_length // 2] ^= 0x55
    bad = tmp_path / "chunk.mcap"
    bad.write_bytes(bytes(b))
    got, stats = read_all(bad)
    assert len(stats.damage) == 1
    d = stats.damage[0]
    # McapLog flushed after the ATTITUDE at a chunk's start time: the last message
    # before the damaged chunk and the first after it share its end times
    assert (d.t_start_s, d.t_end_s) == (c.message_start_time / 1e9, c.message_end_time / 1e9)
    ref_t = [r.t_s for r in read_all(path)[0] if r.kind == "ATTITUDE"]
    got_t = [r.t_s for r in got if r.kind == "ATTITUDE"]
    lost = sorted(set(ref_t) - set(got_t))
    assert d.t_start_s <= lost[0] and lost[-1] <= d.t_end_s
    assert d.lost["/mavlink/ATTITUDE"] == len(lost) and d.lost["/estimate"] == len(lost)
    assert stats.messages_lost == d.lost

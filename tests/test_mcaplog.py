"""The MCAP reader (companion.mcaplog.scan_blocks) against mcap's own StreamReader: the
same Channel and Message events, payloads of the wanted channels and error, on this
project's logs whole, cut and with damaged bytes (chunks of one message and of many)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from companion.mcaplog import CHANNEL, MESSAGE, McapLog, scan, scan_blocks


def reference_events(path, want):
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader
    events, wanted = [], {}
    with open(path, "rb") as fh:
        try:
            for rec in StreamReader(fh, skip_magic=False).records:
                if isinstance(rec, Channel):
                    wanted[rec.id] = want(rec.topic, rec.message_encoding)
                    events.append((CHANNEL, rec.id, rec.topic, rec.message_encoding))
                elif isinstance(rec, Message):
                    events.append((MESSAGE, rec.channel_id, rec.log_time,
                                   rec.data if wanted.get(rec.channel_id) else None))
        except Exception as exc:        # noqa: BLE001 - compared with what scan raises
            return events, (type(exc), str(exc))
    return events, None


def blocks_events(path, want):
    events, sizes = [], []
    with open(path, "rb") as fh:
        try:
            for block in scan_blocks(fh, want):
                sizes.append(len(block))
                events.extend(block)
        except Exception as exc:        # noqa: BLE001
            return events, (type(exc), str(exc)), sizes
    return events, None, sizes


def want(topic, encoding):
    return encoding == "json" and topic != "/estimate"


@pytest.mark.parametrize("flush_s", [0.0, 0.5])
def test_scan_blocks_reads_what_the_stream_reader_reads(tmp_path, flush_s):
    rng = np.random.default_rng(61)
    path = tmp_path / "log.mcap"
    log = McapLog(path, flush_s=flush_s)
    for k in range(300):
        t = 0.01 * k
        log.log("/mavlink/ATTITUDE", t, {"time_boot_ms": 10 * k, "roll": float(rng.normal()),
                                         "pitch": math.nan})
        log.log("/estimate", t, {"t_s": t, "x_hat": rng.normal(size=12)})
        log.log("/command", t, {"u_pwm": rng.uniform(0, 0.05, 4), "time_usec": 10_000 * k})
    log.close()
    data = path.read_bytes()
    cases = {"whole": data}
    for cut in rng.integers(1, len(data), 12).tolist():
        cases[f"cut{cut}"] = data[:cut]
    for _ in range(12):
        b = bytearray(data)
        pos = int(rng.integers(8, len(data)))
        b[pos] ^= int(rng.integers(1, 256))
        cases[f"flip{pos}"] = bytes(b)
    many = 0
    for name, content in cases.items():
        f = tmp_path / f"{name}.mcap"
        f.write_bytes(content)
        ref, ref_exc = reference_events(f, want)
        got, got_exc, sizes = blocks_events(f, want)
        assert got == ref, name
        assert got_exc == ref_exc, name
        with open(f, "rb") as fh:
            flat = []
            try:
                flat.extend(scan(fh, want))
            except Exception:           # noqa: BLE001 - the same events before it
                pass
        assert flat == got, name
        many += max(sizes, default=0) > 1
    assert many > 0

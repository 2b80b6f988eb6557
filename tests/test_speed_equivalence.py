"""The fast forms of the log reader against plain references: an MCAP reader that cuts
the records out of each chunk itself against mcap's own StreamReader, the JSON decoding
against json.loads, replay's nan_to_num against numpy's. (The control core's fast forms
are held to the plain forms beside them in the library: tests/test_plain_vs_fast.py.)

Given, when, then: given the same log or payload, when the fast and the reference forms
read it, then the records, values and errors are the same.
"""
from __future__ import annotations

import json
import math
import struct

import numpy as np
import pytest

from companion.logs.mcaplog import CHANNEL, MESSAGE, McapLog, json_loads, read_messages, scan

SEED = 20240611


# --------------------------------------------------------------------------- MCAP reading


def _reference_events(path, want):
    """What mcap's StreamReader reads, as scan's events, and what it raises."""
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
        except Exception as exc:       # noqa: BLE001 - compared with what scan raises
            return events, (type(exc), str(exc))
    return events, None


def _scan_events(path, want):
    events = []
    with open(path, "rb") as fh:
        try:
            for ev in scan(fh, want):
                events.append(ev)
        except Exception as exc:       # noqa: BLE001
            return events, (type(exc), str(exc))
    return events, None


def _messages(rng):
    yield "/config", 0.0, {"controller": "lpv", "payload_kg": 0.0}
    for k in range(400):
        t = 0.01 * k
        yield "/mavlink/ATTITUDE", t, {"time_boot_ms": 10 * k, "roll": rng.normal(),
                                       "pitch": math.nan, "yaw": 0.1, "rollspeed": 0.0,
                                       "pitchspeed": 0.0, "yawspeed": 0.0}
        yield "/estimate", t, {"t_s": t, "x_hat": rng.normal(size=12), "mu": [0.5, 0.5]}
        yield "/command", t, {"t_s": t, "u_pwm": rng.uniform(0, 0.05, 4)}
        if k % 50 == 0:
            yield "/events", t, {"t_s": t, "kind": "status", "text": "héllo"}


def _write_log(path, flush_s):
    """This project's log (LZ4 chunks) or, flush_s None, the same uncompressed with
    metadata on the channels (where damaged bytes reach the record parser itself)."""
    rng = np.random.default_rng(SEED + 20)
    if flush_s is not None:
        log = McapLog(path, flush_s=flush_s)
        for topic, t, msg in _messages(rng):
            log.log(topic, t, msg)
        log.close()
        return path.read_bytes()
    from mcap.writer import CompressionType, Writer
    from companion.logs.mcaplog import _jsonable
    with path.open("wb") as fh:
        w = Writer(fh, compression=CompressionType.NONE, chunk_size=4096)
        w.start(profile="lpvftc", library="test")
        channels = {}
        for topic, t, msg in _messages(rng):
            if topic not in channels:
                sid = w.register_schema(name=topic, encoding="jsonschema", data=b"{}")
                channels[topic] = w.register_channel(topic=topic, message_encoding="json",
                                                     schema_id=sid,
                                                     metadata={"k": "v", "unit": "si"})
            data = json.dumps(_jsonable(msg)).encode()
            w.add_message(channel_id=channels[topic], log_time=int(t * 1e9),
                          publish_time=int(t * 1e9), data=data)
        w.finish()
    return path.read_bytes()


def _want(topic, encoding):
    return encoding == "json" and topic in ("/mavlink/ATTITUDE", "/command")


@pytest.mark.parametrize("flush_s", [0.0, 0.5, None])
def test_mcap_scan_reads_what_the_stream_reader_reads(tmp_path, flush_s):
    # Given a log of this project, whole, cut at many places and with damaged bytes,
    # when scan and mcap's StreamReader read it, then the records, the payloads of the
    # wanted channels and the error at the end are the same.
    data = _write_log(tmp_path / "log.mcap", flush_s)
    rng = np.random.default_rng(SEED + 21)
    cases = {"whole": data, "trailing": data + b"junk"}
    for cut in sorted(set(rng.integers(1, len(data), 25).tolist()) | {8, 9, len(data) - 8}):
        cases[f"cut{cut}"] = data[:cut]
    for k in range(40):
        b = bytearray(data)
        pos = int(rng.integers(8, len(data)))
        b[pos] ^= int(rng.integers(1, 256))
        cases[f"flip{pos}"] = bytes(b)
    ends = set()
    for name, content in cases.items():
        f = tmp_path / f"{name}.mcap"
        f.write_bytes(content)
        ref, ref_exc = _reference_events(f, _want)
        got, got_exc = _scan_events(f, _want)
        assert got == ref, name
        assert got_exc == ref_exc, name
        ends.add(ref_exc[0].__name__ if ref_exc else None)
    assert None in ends and len(ends) >= 2         # clean ends and errors
    # read_messages decodes every message, as before
    msgs = list(read_messages(tmp_path / "whole.mcap"))
    assert [m for t, _, m in msgs if t == "/config"] == [{"controller": "lpv",
                                                          "payload_kg": 0.0}]
    assert sum(t == "/estimate" for t, _, _ in msgs) == 400


def test_json_loads_is_json_loads():
    cases = [b'{"a":1}', b"{}", b"{", b'{"a":NaN}', b"[1,2]", b'{"x":"\xc3\xa9"}',
             b'{"x":"\xff"}', b'{\x00"a":1}', b' {"a":1}', b'{"a":1} x',
             b'\xef\xbb\xbf{"a":1}', '{"a":1}'.encode("utf-16-le"), b'{"a":"\\ud800"}',
             b'{"a":1}  ', b'{"a":1}\n', b'{"a":1}{"b":2}', b'{"a":[1,null,2.5e-300,-0.0]}',
             b'{"a":1e400}', b'{"a":NaN,"b":-Infinity}', b'{"a":1', b'{ }', b'{"a":"x"} \x00',
             b'{"a":18446744073709551616}', b'{"a":-9223372036854775809}',
             b'{"a":123456789012345678901234567890}', b'{"a":1,"a":2}', b'{"b":1,"a":2,"b":3}',
             b'{"a":12345678901234567.0}', b'{"a":1e-400}', b'{"a":-0}', b'{"\\u00e9":"\\n"}',
             b'{"a":[[[[[[[[[[1]]]]]]]]]]}', b'{"a":1}\r\n\t', b'{"a":tru}', b'{"a":01}']

    def run(f, c):
        try:
            return "ok", json.dumps(f(c))
        except Exception as exc:   # noqa: BLE001 - compared
            return type(exc), str(exc)
    for c in cases:
        assert run(json_loads, c) == run(json.loads, c), c


def test_json_loads_is_json_loads_on_random_payloads():
    # Given JSON texts of random values (big integers, floats at their extremes,
    # unicode, nesting) and damaged copies of them, json_loads (orjson first) gives what
    # json.loads gives, or raises what it raises.
    from hypothesis import given, settings, strategies as st
    leaf = st.one_of(st.integers(-2**80, 2**80), st.floats(allow_nan=True),
                     st.booleans(), st.none(), st.text(max_size=6))
    tree = st.recursive(leaf, lambda c: st.one_of(
        st.lists(c, max_size=4), st.dictionaries(st.text(max_size=4), c, max_size=4)),
        max_leaves=10)

    def run(f, c):
        try:
            return "ok", json.dumps(f(c))
        except Exception as exc:   # noqa: BLE001 - compared
            return type(exc), str(exc)

    @settings(max_examples=400, deadline=None)
    @given(st.dictionaries(st.text(max_size=4), tree, max_size=5), st.integers(0, 10**6),
           st.integers(0, 255), st.booleans())
    def check(value, at, byte, damage):
        c = json.dumps(value, separators=(",", ":")).encode()
        if damage and c:
            i = at % len(c)
            c = c[:i] + bytes([byte]) + c[i + 1:]
        assert run(json_loads, c) == run(json.loads, c), c
    check()


def test_mcap_scan_vouches_only_for_exact_lengths(tmp_path):
    # A Channel record whose declared length is longer than its fields: StreamReader
    # reads the next record from where the fields end; scan does the same.
    data = _write_log(tmp_path / "log.mcap", 0.5)
    i = data.index(b"/mavlink/ATTITUDE") - 4 - 4 - 9         # the Channel record's start
    op, length = struct.unpack_from("<BQ", data, i)
    assert op == 4
    bad = data[:i + 1] + struct.pack("<Q", length + 3) + data[i + 9:]
    f = tmp_path / "bad.mcap"
    f.write_bytes(bad)
    assert _scan_events(f, _want) == _reference_events(f, _want)


def test_replay_nan_to_num_is_numpys():
    from companion.apps.replay import _nan_to_num
    for v in (0.0, -0.0, 1.5, -2.0, math.nan, math.inf, -math.inf, 1e308):
        assert _nan_to_num(v) == float(np.nan_to_num(v))
    assert json.dumps(_nan_to_num(-0.0)) == json.dumps(float(np.nan_to_num(-0.0)))



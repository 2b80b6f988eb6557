"""The MCAP reader (companion.logs.mcaplog.scan_blocks) against mcap's own StreamReader: the
same Channel and Message events, payloads of the wanted channels and error, on this
project's logs whole, cut and with damaged bytes (chunks of one message and of many)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from companion.logs.mcaplog import CHANNEL, MESSAGE, McapLog, scan, scan_blocks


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


def _typed(v):
    """v with the type of every value spelled out (1 and 1.0, 0.0 and -0.0 differ)."""
    if type(v) is dict:
        return ("dict", [(k, _typed(x)) for k, x in v.items()])
    if type(v) is list:
        return ("list", [_typed(x) for x in v])
    if type(v) is float:
        return ("float", v.hex() if v == v else "nan")
    return (type(v).__name__, v)


def test_plain_reader_is_json_loads_or_none():
    # Given payloads of numbers (and of other values, damaged ones), when read by a
    # plain_reader, then it gives json.loads' object, of the same types, holding no
    # null, or None; and it gives it for the usual payloads.
    import json
    from hypothesis import given, settings, strategies as st
    from companion.logs.mcaplog import plain_reader
    fields = ("a", "b", "c")
    flat, lists = plain_reader(fields), plain_reader(fields, ("c",))
    number = st.one_of(st.integers(-2**70, 2**70), st.floats(), st.booleans(),
                       st.sampled_from([2**63 - 1, 2**63, -2**63, -2**63 - 1, 2**64 - 1,
                                        2**64, 10**19, 9.2e18, -9.3e18, 1e19, 1e300]))
    value = st.one_of(number, st.none(), st.text(max_size=3),
                      st.lists(st.one_of(number, st.none(), st.lists(number, max_size=2)),
                               max_size=4))

    def check(data):
        try:
            ref = ("ok", _typed(json.loads(data)))
        except Exception as exc:   # noqa: BLE001
            ref = ("raises", type(exc))
        for read in (flat, lists):
            got = read(data)
            if got is not None:
                assert ref == ("ok", _typed(got)), data
                assert b"null" not in json.dumps(got).encode()
                assert read is lists or all(type(v) in (int, float, bool) for v in got.values())

    usual = [b'{"a":1,"b":0.25,"c":-3.5e-7}', b'{"a":0,"b":-0.0,"c":[0.5,1,0.0]}',
             b'{"c":[1.5],"a":true,"b":12345678901234567}']
    assert flat(usual[0]) == {"a": 1, "b": 0.25, "c": -3.5e-7}
    assert lists(usual[1]) is not None and lists(usual[2]) is not None
    for c in usual + [b'{"a":123456789012345678901,"b":0,"c":0}', b'{"a":1e400,"b":0,"c":0}',
                      b'{"a":1}', b'{}', b'{"a":null,"b":0,"c":[]}', b'{"a":0,"b":0,"c":[]}',
                      b'{"a":0,"b":0,"c":[18446744073709551616]}', b'[1,2]', b'{"a":1',
                      b'{"a":0,"b":0,"c":{}}', b'{"a":0,"b":0,"c":"12"}', b'{"a":NaN}',
                      b'{"a":0,"a":99999999999999999999,"b":0,"c":[1]}',
                      b'{"a":0,"b":0,"c":[1],"d":99999999999999999999}', b'\xef\xbb\xbf{}',
                      b'{"a":0,"b":0,"c":[[1]]}', b'{"a":0,"b":"1","c":[1]}']:
        check(c)

    @settings(max_examples=400, deadline=None)
    @given(st.dictionaries(st.sampled_from(["a", "b", "c", "d"]), value, max_size=4),
           st.permutations(["a", "b", "c"]), st.integers(0, 10**6), st.integers(0, 255),
           st.booleans())
    def random_payloads(d, order, at, byte, damage):
        d = {k: d[k] for k in order if k in d} | d
        c = json.dumps(d, separators=(",", ":")).encode()
        if damage:
            i = at % len(c)
            c = c[:i] + bytes([byte]) + c[i + 1:]
        check(c)
    random_payloads()

"""McapLog (companion.logs.mcaplog) and the MCAP reader (companion.logs.mcap_source)
against mcap's own readers: what McapLog writes is what mcap's indexed reader and
summary hold, and the reader's events on a whole log are those of mcap's StreamReader."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from companion.logs.mcap_source import CHANNEL, MESSAGE, mcap_events, read_messages
from companion.logs.mcaplog import McapLog, scan


def _write(path, flush_s: float, n: int = 300, seed: int = 61) -> list:
    """A log of three topics; returns what was logged, (topic, t_s, message)."""
    rng = np.random.default_rng(seed)
    log = McapLog(path, flush_s=flush_s)
    out = []
    for k in range(n):
        t = 0.01 * k
        for topic, msg in (
                ("/mavlink/ATTITUDE", {"time_boot_ms": 10 * k, "roll": float(rng.normal()),
                                       "pitch": math.nan}),
                ("/estimate", {"t_s": t, "x_hat": rng.normal(size=12)}),
                ("/command", {"u_pwm": rng.uniform(0, 0.05, 4), "time_usec": 10_000 * k})):
            log.log(topic, t, msg)
            out.append((topic, t, msg))
    log.close()
    assert log.ok is False and log.messages == len(out)
    return out


def _as_json(msg: dict) -> dict:
    """What the log holds for msg: numpy as lists, NaN as null."""
    def conv(v):
        if isinstance(v, np.ndarray):
            return [conv(x) for x in v.tolist()]
        if isinstance(v, float) and not math.isfinite(v):
            return None
        return v
    return {k: conv(v) for k, v in msg.items()}


@pytest.mark.parametrize("flush_s", [0.0, 60.0])
def test_mcaplog_file_is_what_mcaps_reader_holds(tmp_path, flush_s):
    # Given messages logged with a flush after each (flush_s 0) or none (60 s), when the
    # file is read by mcap's indexed reader, then it holds them in order with their
    # times, one JSON schema per topic from the first message's keys, and a summary whose
    # statistics count them; a chunk per message with flush_s 0, one chunk without.
    from mcap.reader import make_reader
    path = tmp_path / "log.mcap"
    logged = _write(path, flush_s)
    with path.open("rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        got = [(ch.topic, m.log_time, json.loads(m.data))
               for _, ch, m in reader.iter_messages(log_time_order=False)]
    assert [(t, lt) for t, lt, _ in got] == [(t, int(s * 1e9)) for t, s, _ in logged]
    assert all(d == _as_json(m) for (_, _, d), (_, _, m) in zip(got, logged))
    st = summary.statistics
    assert st.message_count == len(logged) and st.channel_count == 3 == st.schema_count
    assert st.chunk_count == (len(logged) if flush_s == 0.0 else 1)
    schemas = {s.name: json.loads(s.data) for s in summary.schemas.values()}
    assert set(schemas["mavlink.ATTITUDE"]["properties"]) == {"time_boot_ms", "roll", "pitch"}
    assert schemas["estimate"]["properties"]["x_hat"]["type"] == "array"
    assert all(s.encoding == "jsonschema" for s in summary.schemas.values())


def reference_events(path):
    """The channels and messages of the data section (the summary after the data end
    repeats the channels) by mcap's StreamReader."""
    from mcap.records import Channel, DataEnd, Message
    from mcap.stream_reader import StreamReader
    events = []
    with open(path, "rb") as fh:
        for rec in StreamReader(fh, skip_magic=False).records:
            if isinstance(rec, DataEnd):
                break
            if isinstance(rec, Channel):
                events.append((CHANNEL, rec.id, rec.topic, rec.message_encoding))
            elif isinstance(rec, Message):
                events.append((MESSAGE, rec.channel_id, rec.log_time, rec.data))
    return events


@pytest.mark.parametrize("flush_s", [0.0, 0.5, 60.0])
def test_reader_events_are_the_stream_readers(tmp_path, flush_s):
    # Given a whole log (chunks of one message and of many), when read, then the
    # channels and messages are those of mcap's StreamReader, in order, and `scan`
    # leaves out the payloads of the channels not wanted.
    path = tmp_path / "log.mcap"
    _write(path, flush_s)
    ref = reference_events(path)
    assert list(mcap_events(path.read_bytes())) == ref
    with path.open("rb") as fh:
        got = list(scan(fh, lambda topic, enc: topic != "/estimate"))
    topics = {e[1]: e[2] for e in ref if e[0] == CHANNEL}
    assert got == [e if e[0] == CHANNEL or topics[e[1]] != "/estimate"
                   else (MESSAGE, e[1], e[2], None) for e in ref]
    msgs = list(read_messages(path))
    assert [(tp, round(t * 1e9)) for tp, t, _ in msgs] == \
        [(topics[e[1]], e[2]) for e in ref if e[0] == MESSAGE]


def test_nan_and_infinity_literals_of_other_writers_are_read_as_json_reads_them():
    from companion.logs.mcap_source import loads
    for text in (b'{"a":NaN,"b":[Infinity,-Infinity]}', b'{"a":1,"b":[0.5,null]}'):
        ref = json.loads(text)
        got = loads(text)
        assert json.dumps(got) == json.dumps(ref)
    with pytest.raises(ValueError):
        loads(b'{"a":')

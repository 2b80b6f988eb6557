"""companion/mcapwriter.Writer against mcap's own Writer: the same calls make the same
file, byte for byte (with the mcap release this was checked against; with another, whose
Writer may lay a file out otherwise, the same content as mcap's readers read it); and
what it writes reads back through mcap's readers (the indexed one uses the summary,
chunk indexes and message indexes)."""
import io
import random
from importlib.metadata import version

import pytest
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer as McapWriter

from companion.logs.mcapwriter import Writer

BYTES_CHECKED = version("mcap").startswith("1.6.")    # the release the layout was copied from


def script(seed: int, n_messages: int) -> list[tuple]:
    """A random sequence of writer calls: schemas and channels registered along the way,
    messages on them with times that sometimes go back, flushes."""
    rng = random.Random(seed)
    calls = [("start", "lpvftc", "lpvftc")]
    schemas = channels = 0
    for i in range(n_messages):
        r = rng.random()
        if schemas == 0 or r < 0.01:
            schemas += 1
            calls.append(("schema", f"s{schemas}", "jsonschema",
                          b'{"type":"object"}' * rng.randint(0, 3)))
        if channels == 0 or r < 0.02:
            channels += 1
            calls.append(("channel", f"/t/{channels}", "json", rng.randint(1, schemas),
                          {"k": "v"} if rng.random() < 0.3 else {}))
        if r > 0.995:
            calls.append(("flush",))
        t = int(i * 1e7) - (rng.randint(0, 3 * 10 ** 7) if rng.random() < 0.05 else 0)
        size = rng.choice([0, 5, 200, 800, 5000])
        calls.append(("message", rng.randint(1, channels), max(t, 0),
                      bytes(rng.getrandbits(8) for _ in range(size)), max(t, 0) + 3, i))
    return calls


def run(writer, calls) -> None:
    for c in calls:
        if c[0] == "start":
            writer.start(profile=c[1], library=c[2])
        elif c[0] == "schema":
            writer.register_schema(name=c[1], encoding=c[2], data=c[3])
        elif c[0] == "channel":
            writer.register_channel(topic=c[1], message_encoding=c[2], schema_id=c[3],
                                    metadata=c[4])
        elif c[0] == "flush":
            writer.flush()
        else:
            writer.add_message(channel_id=c[1], log_time=c[2], data=c[3], publish_time=c[4],
                               sequence=c[5])
    writer.finish()


def both(calls, chunk_size: int) -> tuple[bytes, bytes]:
    ref, ours = io.BytesIO(), io.BytesIO()
    run(McapWriter(ref, chunk_size=chunk_size, compression=CompressionType.LZ4), calls)
    run(Writer(ours, chunk_size=chunk_size), calls)
    return ref.getvalue(), ours.getvalue()


def content(data: bytes) -> tuple:
    """What mcap's indexed reader finds in a file: schemas, channels, the message count
    per channel and the time range, and the messages in file order."""
    reader = make_reader(io.BytesIO(data))
    summary = reader.get_summary()
    st = summary.statistics
    return ({k: (v.name, v.encoding, v.data) for k, v in summary.schemas.items()},
            {k: (v.topic, v.message_encoding, v.schema_id, dict(v.metadata))
             for k, v in summary.channels.items()},
            (st.message_count, dict(st.channel_message_counts), st.message_start_time,
             st.message_end_time),
            [(c.id, m.log_time, m.publish_time, m.sequence, m.data)
             for _, c, m in reader.iter_messages(log_time_order=False)])


def same_file(ref: bytes, ours: bytes) -> bool:
    return ours == ref if BYTES_CHECKED else content(ours) == content(ref)


@pytest.mark.parametrize("seed, n, chunk_size", [
    (1, 2000, 1024 * 1024), (2, 3000, 20_000), (3, 500, 1), (4, 0, 1024), (5, 1, 1024)])
def test_same_file_as_mcaps_writer(seed, n, chunk_size):
    ref, ours = both(script(seed, n), chunk_size)
    assert same_file(ref, ours)
    if n:
        assert content(ours) == content(ref)


def test_schemas_and_channels_without_messages():
    calls = [("start", "p", "l"), ("schema", "s", "jsonschema", b"{}"),
             ("channel", "/a", "json", 1, {}), ("flush",)]
    ref, ours = both(calls, 1024)
    assert same_file(ref, ours)


def test_reads_back_through_mcaps_readers():
    calls = script(6, 1500)
    _, ours = both(calls, 8_000)
    sent = [(c[1], c[2], c[3], c[4], c[5]) for c in calls if c[0] == "message"]
    topics = {}
    for c in calls:
        if c[0] == "channel":
            topics[len(topics) + 1] = c[1]
    reader = make_reader(io.BytesIO(ours))
    summary = reader.get_summary()
    assert summary.statistics.message_count == len(sent)
    assert summary.statistics.chunk_count == len(summary.chunk_indexes) > 10
    got = [(ch.id, m.log_time, m.data, m.publish_time, m.sequence)
           for _, ch, m in reader.iter_messages(log_time_order=False)]
    assert sorted(got, key=lambda g: g[4]) == sent
    assert {ch.id: ch.topic for _, ch, _ in make_reader(io.BytesIO(ours)).iter_messages()} \
        == {c: topics[c] for c in {s[0] for s in sent}}
    # the stream reader checks every CRC on the way
    n = sum(type(r).__name__ == "Message"
            for r in StreamReader(io.BytesIO(ours), validate_crcs=True).records)
    assert n == len(sent)

"""Damaged and odd bags: a truncated MCAP (cut anywhere), flipped bytes, a cut file of a split bag, service-event
topics and schemas the decoder cannot parse. Whatever the damage, reading raises nothing but BagError subclasses,
keeps every message before the damage (in order), and reports each damage once with its byte offset."""

from __future__ import annotations

import io
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.records import Chunk
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType
from mcap_ros2.writer import Writer

import msg_adapters
from msg_adapters import schemas
from ros2_opennerf.bags import BagDamage, BagDamagedError, BagDecodeError, BagError, open_bag
from tests.helpers_bags import pattern_image, write_metadata

REPO = Path(__file__).resolve().parents[1]


def write_small_bag(path: Path, n: int = 30, start_ns: int = 1_000_000_000, chunk_size: int = 600,
                    compression: CompressionType = CompressionType.ZSTD) -> list[tuple[str, int, bytes]]:
    """``n`` strings and ``n // 3`` 8x6 images in many small chunks; returns (topic, log time, CDR bytes) of each
    message in log-time order."""
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=chunk_size, compression=compression)
        s_string = w.register_msgdef("std_msgs/msg/String", schemas.ros2msg_schema("std_msgs/msg/String"))
        s_image = w.register_msgdef("sensor_msgs/msg/Image", schemas.ros2msg_schema("sensor_msgs/msg/Image"))
        for i in range(n):
            t = start_ns + i * 10_000_000
            w.write_message("/chatter", s_string, {"data": f"hello {i}"}, log_time=t, publish_time=t)
            if i % 3 == 0:
                img = msg_adapters.numpy_to_image_dict(pattern_image(i, 8, 6), "rgb8", t, "cam")
                w.write_message("/camera/image_raw", s_image, img, log_time=t + 1, publish_time=t + 1)
        w.finish()
    with open_bag(path) as bag:
        return [(m.topic, m.log_time_ns, bytes(m.data)) for m in bag.messages()]


def chunk_spans(data: bytes) -> list[tuple[int, int, int]]:
    """(start offset, end offset, messages) of each chunk of an intact MCAP file."""
    stream = io.BytesIO(data)
    spans, records = [], StreamReader(stream, emit_chunks=True).records
    while True:
        start = stream.tell()
        record = next(records, None)
        if record is None:
            return spans
        if isinstance(record, Chunk):
            spans.append((start, stream.tell(), sum(1 for r in breakup_chunk(record) if hasattr(r, "channel_id"))))


def read_all(path: Path) -> tuple[list[tuple[str, int, bytes]] | None, list[BagDamage], BaseException | None]:
    """(messages read, damage reports, BagError raised or None)."""
    damage: list[BagDamage] = []
    try:
        with open_bag(path, on_damage=damage.append) as bag:
            bag.topics()
            got = []
            for m in bag.messages():
                got.append((m.topic, m.log_time_ns, bytes(m.data)))
                try:
                    m.message  # noqa: B018 - decoding must fail with a named error only
                except BagDecodeError:
                    pass
        return got, damage, None
    except BagError as exc:
        return None, damage, exc


@pytest.fixture(scope="module")
def small_bag(tmp_path_factory):
    path = tmp_path_factory.mktemp("damaged") / "small.mcap"
    messages = write_small_bag(path)
    return path.read_bytes(), messages


def test_the_fixture_has_many_chunks(small_bag):
    data, messages = small_bag
    spans = chunk_spans(data)
    assert len(spans) >= 5 and sum(n for *_, n in spans) == len(messages) == 40


@settings(max_examples=2000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(cut=st.floats(0.0, 1.0))
def test_a_file_cut_anywhere_keeps_every_message_before_the_cut(small_bag, cut):
    data, messages = small_bag
    at = int(cut * len(data))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "cut.mcap"
        path.write_bytes(data[:at])
        got, damage, error = read_all(path)
    complete = sum(n for start, end, n in chunk_spans(data) if end <= at)
    if at < 8:
        assert error is not None and "not an MCAP file" in str(error)
        return
    if complete == 0:
        assert isinstance(error, BagDamagedError) and "nothing usable" in str(error), (at, error)
        return
    assert error is None, (at, error)
    assert got == messages[:complete], (at, len(got), complete)
    if len(got) < len(messages):
        assert len(damage) == 1 and damage[0].offset <= at, (at, damage)
        assert damage[0].read_before == len(got)


@settings(max_examples=2000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(where=st.floats(0.0, 1.0), flip=st.integers(1, 255), second=st.one_of(st.none(), st.floats(0.0, 1.0)))
def test_flipped_bytes_lose_at_most_what_they_hit(small_bag, where, flip, second):
    data, messages = small_bag
    mutated = bytearray(data)
    for w in (where, second):
        if w is not None:
            mutated[min(int(w * len(data)), len(data) - 1)] ^= flip
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "flipped.mcap"
        path.write_bytes(bytes(mutated))
        got, damage, error = read_all(path)
    if error is not None:
        return  # a named error (magic, nothing usable): allowed
    # Every message read is an original one, in the original order (chunk CRCs catch flipped message bytes).
    originals = {m: i for i, m in enumerate(messages)}
    positions = [originals.get(m) for m in got]
    assert None not in positions, "a damaged message was returned as if intact"
    assert positions == sorted(positions)
    if len(got) < len(messages) and damage:
        assert all(d.offset >= 0 for d in damage)


def test_a_message_index_turned_into_a_message_is_damage_not_a_message(small_bag, tmp_path):
    """A flipped bit turns the message index record after a chunk (opcode 0x07) into a Message record (0x05), which
    has no CRC: in a chunked file it is reported as damage and dropped (found by the fuzz test above)."""
    data, messages = small_bag
    start, end, n = chunk_spans(data)[2]
    assert data[end] == 0x07  # the chunk's first message index
    mutated = bytearray(data)
    mutated[end] ^= 0x02
    path = tmp_path / "index.mcap"
    path.write_bytes(bytes(mutated))
    got, damage, error = read_all(path)
    assert error is None and got == messages
    assert len(damage) == 1 and damage[0].offset == end and "outside the chunks" in damage[0].reason


def test_a_damaged_chunk_is_skipped_and_the_rest_is_read(small_bag, tmp_path):
    data, messages = small_bag
    spans = chunk_spans(data)
    start, end, n = spans[2]
    mutated = bytearray(data)
    mutated[end - 5] ^= 0xFF  # inside the chunk's compressed records
    path = tmp_path / "chunk.mcap"
    path.write_bytes(bytes(mutated))
    got, damage, error = read_all(path)
    assert error is None and len(damage) == 1
    assert damage[0].offset == start and "one chunk" in damage[0].lost
    assert len(got) == len(messages) - n
    before = sum(k for *_, k in spans[:2])
    assert got[:before] == messages[:before] and got[before:] == messages[before + n:]


def test_a_truncated_file_of_a_split_bag(tmp_path, capsys):
    from tests.helpers_bags import McapBag

    files = []
    for k in range(2):
        with McapBag(tmp_path / f"split_{k}.mcap") as bag:
            for i in range(20):
                t = (k * 20 + i + 1) * 10_000_000
                bag.string("/chatter", t, f"{k}-{i}")
                bag.image("/camera/image_raw", t, pattern_image(i, 64, 48))
        files.append(bag)
    write_metadata(tmp_path, files)
    second = tmp_path / "split_1.mcap"
    data = second.read_bytes()
    second.write_bytes(data[: len(data) * 3 // 5])
    with open_bag(tmp_path) as bag:
        texts = [m.message.data for m in bag.messages(topics=["/chatter"])]
        assert len(bag.damage) == 1 and bag.damage[0].path == second
    assert texts[:20] == [f"0-{i}" for i in range(20)]  # the whole first file
    assert texts[20:] == [f"1-{i}" for i in range(len(texts) - 20)]  # the second up to the cut, in order
    err = capsys.readouterr().err
    assert err.count("warning:") == 1 and "damaged at byte" in err and str(second) in err


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ros2_opennerf.cli", *args], capture_output=True, text=True,
                          cwd=REPO, timeout=300, check=False)


def test_inspect_a_cut_bag_warns_once_and_lists_what_is_left(small_bag, tmp_path):
    data, messages = small_bag
    path = tmp_path / "cut.mcap"
    path.write_bytes(data[: len(data) * 6 // 10])
    res = run_cli("inspect", str(path))
    assert res.returncode == 0, res.stderr
    assert res.stderr.count("warning:") == 1 and "damaged at byte" in res.stderr, res.stderr
    assert "/chatter" in res.stdout and "Traceback" not in res.stderr
    path.write_bytes(data[:200])
    res = run_cli("inspect", str(path))
    assert res.returncode == 2 and "nothing usable" in res.stderr and "Traceback" not in res.stderr


def test_a_damage_is_warned_once_however_often_the_bag_is_opened(small_bag, tmp_path, capsys):
    data, messages = small_bag
    path = tmp_path / "cut.mcap"
    path.write_bytes(data[: len(data) * 4 // 10])
    for _ in range(3):  # replay scans the topics, then reads the messages; play --loop reads it every lap
        with open_bag(path) as bag:
            bag.topics()
            read = list(bag.messages())
    assert 0 < len(read) < len(messages)
    err = capsys.readouterr().err
    assert err.count("warning:") == 1 and "damaged at byte" in err, err


def test_service_events_and_unparsable_schemas_are_listed_never_fatal(tmp_path):
    from mcap.writer import Writer as RawWriter

    path = tmp_path / "odd.mcap"
    with open(path, "wb") as f:
        rw = RawWriter(f)
        rw.start("ros2", "test")
        sid = rw.register_schema("example_interfaces/srv/AddTwoInts_Event", "ros2msg",
                                 b"service_msgs/ServiceEventInfo info\nint64 a\n")
        bid = rw.register_schema("weird_msgs/msg/Thing", "ros2msg", b"this is { not a ros2msg definition !!\n")
        tid = rw.register_schema("std_msgs/msg/String", "ros2msg",
                                 schemas.ros2msg_schema("std_msgs/msg/String").encode())
        c_event = rw.register_channel("/add_two_ints/_service_event", "cdr", sid)
        c_bogus = rw.register_channel("/weird", "cdr", bid)
        c_text = rw.register_channel("/chatter", "cdr", tid)
        cdr_hi = b"\x00\x01\x00\x00\x03\x00\x00\x00hi\x00"
        for i in range(3):
            t = (i + 1) * 1_000_000
            rw.add_message(c_event, log_time=t, data=b"\x00\x01\x00\x00" + bytes(16), publish_time=t)
            rw.add_message(c_bogus, log_time=t, data=b"\x00\x01\x00\x00garbage", publish_time=t)
            rw.add_message(c_text, log_time=t, data=cdr_hi, publish_time=t)
        rw.finish()
    with open_bag(path) as bag:
        types = {t.name: t.type for t in bag.topics()}
        assert types["/add_two_ints/_service_event"] == "example_interfaces/srv/AddTwoInts_Event"
        decoded = {}
        for m in bag.messages():
            try:
                decoded.setdefault(m.topic, m.message)
            except BagDecodeError as exc:
                decoded.setdefault(m.topic, exc)
        assert decoded["/chatter"].data == "hi"
        assert isinstance(decoded["/weird"], BagDecodeError)
    res = run_cli("inspect", str(path))
    assert res.returncode == 0, res.stderr
    lines = {name: next(line for line in res.stdout.splitlines() if name in line)
             for name in ("/add_two_ints/_service_event", "/weird", "/chatter")}
    assert "service events" in lines["/add_two_ints/_service_event"]
    assert "not decodable" in lines["/weird"]
    assert "hi" in lines["/chatter"]
    assert "Traceback" not in res.stderr

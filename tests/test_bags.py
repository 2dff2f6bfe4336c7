"""Reading rosbag2 bags (real recordings from ros2/rosbag2 and tiny generated MCAPs) and `opennerf inspect`."""

from __future__ import annotations

import os
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from ros2_opennerf.bags import BagDecodeError, BagError, open_bag
from tests.helpers_bags import REAL_ROSBAG2, McapBag, needs_real_rosbag2, write_metadata

REAL = REAL_ROSBAG2
REAL_BAGS = ["cdr_test_mcap", "cdr_test_sqlite3", "talker_mcap"]
REPO = Path(__file__).resolve().parents[1]

needs_real = needs_real_rosbag2


def metadata_topics(bag_dir: Path) -> dict[str, tuple[str, int, str]]:
    """topic -> (type, count, serialization) as rosbag2 wrote them in metadata.yaml."""
    info = yaml.safe_load((bag_dir / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    out = {}
    for entry in info["topics_with_message_count"]:
        meta = entry["topic_metadata"]
        out[meta["name"]] = (meta["type"], entry["message_count"], meta["serialization_format"])
    return out


@needs_real
@pytest.mark.parametrize("name", REAL_BAGS)
def test_real_bag_topics_match_metadata(name):
    expected = metadata_topics(REAL / name)
    with open_bag(REAL / name) as bag:
        got = {t.name: (t.type, t.count, t.serialization_format) for t in bag.topics()}
        assert got == expected
        messages = list(bag.messages())
    assert len(messages) == sum(c for _, c, _ in expected.values())
    stamps = [m.log_time_ns for m in messages]
    assert stamps == sorted(stamps)


@needs_real
def test_single_files_open_like_their_directory():
    for directory, file in (("cdr_test_mcap", "cdr_test_0.mcap"), ("cdr_test_sqlite3", "cdr_test_0.db3"),
                            ("talker_mcap", "talker.mcap")):
        with open_bag(REAL / directory) as a, open_bag(REAL / directory / file) as b:
            assert a.topics() == b.topics()
            assert a.files == b.files == [REAL / directory / file]


@needs_real
def test_talker_strings_decode_in_order_and_time_range():
    with open_bag(REAL / "talker_mcap") as bag:
        texts = [m.message.data for m in bag.messages(topics=["/topic"])]
        assert texts == [f"Hello, world! {i}" for i in range(10)]
        all_stamps = [m.log_time_ns for m in bag.messages(topics=["/topic"])]
        window = [m.log_time_ns for m in bag.messages(topics=["/topic"], start_ns=all_stamps[2], end_ns=all_stamps[5])]
        assert window == all_stamps[2:5]  # [start, end)
        assert {m.topic for m in bag.messages()} == {"/topic", "/rosout"}


@needs_real
def test_mcap_and_sqlite3_copies_decode_to_the_same_values():
    # SOURCES.md: the same recording in both storage formats; sqlite3 decodes through the stored definitions.
    fields = ["bool_value", "byte_value", "char_value", "float32_value", "float64_value", "int8_value", "uint8_value",
              "int16_value", "uint16_value", "int32_value", "uint32_value", "int64_value", "uint64_value"]
    decoded = {}
    for name in ("cdr_test_mcap", "cdr_test_sqlite3"):
        with open_bag(REAL / name) as bag:
            msgs = list(bag.messages(topics=["/test_topic"]))
            decoded[name] = [(m.log_time_ns, [getattr(m.message, f) for f in fields]) for m in msgs]
            arrays = [m.message for m in bag.messages(topics=["/array_topic"])]
            assert [list(a.string_values) for a in arrays][0] == ["Complex Hello1", "Complex Hello2", "Complex Hello3"]
    assert decoded["cdr_test_mcap"] == decoded["cdr_test_sqlite3"]
    assert decoded["cdr_test_mcap"][0][1][fields.index("int32_value")] == 123


def write_db3(path: Path, type_name: str) -> None:
    """A minimal rosbag2 sqlite3 file: one std_msgs/String (CDR) message on /chatter, listed as ``type_name``."""
    db = sqlite3.connect(path)
    db.execute("CREATE TABLE topics(id INTEGER PRIMARY KEY, name TEXT NOT NULL, type TEXT NOT NULL, "
               "serialization_format TEXT NOT NULL, offered_qos_profiles TEXT NOT NULL)")
    db.execute("CREATE TABLE messages(id INTEGER PRIMARY KEY, topic_id INTEGER NOT NULL, timestamp INTEGER NOT NULL, "
               "data BLOB NOT NULL)")
    db.execute("INSERT INTO topics VALUES (1, '/chatter', ?, 'cdr', '')", (type_name,))
    # CDR little-endian header, then uint32 length 3 and "hi\0".
    db.execute("INSERT INTO messages VALUES (1, 1, 42, ?)", (bytes([0, 1, 0, 0, 3, 0, 0, 0]) + b"hi\x00",))
    db.commit()
    db.close()


def test_db3_known_type_decodes_and_unknown_type_is_listed_but_not_decodable(tmp_path):
    write_db3(tmp_path / "known.db3", "std_msgs/msg/String")
    with open_bag(tmp_path / "known.db3") as bag:
        (m,) = list(bag.messages())
        assert (m.topic, m.type, m.log_time_ns, m.message.data) == ("/chatter", "std_msgs/msg/String", 42, "hi")
    write_db3(tmp_path / "unknown.db3", "my_pkg/msg/Mystery")
    with open_bag(tmp_path / "unknown.db3") as bag:
        assert [(t.name, t.type, t.count) for t in bag.topics()] == [("/chatter", "my_pkg/msg/Mystery", 1)]
        (m,) = list(bag.messages())
        with pytest.raises(BagDecodeError, match="my_pkg/msg/Mystery.*unknown to the rosbags type store"):
            _ = m.message


def test_split_bag_is_read_in_metadata_order_and_sorted_without_metadata(tmp_path):
    bag_dir = tmp_path / "split"
    bag_dir.mkdir()
    # Names sort the other way round from the recording order, so the metadata's order is what counts.
    with McapBag(bag_dir / "z_first.mcap") as first:
        for i in range(3):
            first.string("/chatter", 1_000 + i, f"msg {i}")
    with McapBag(bag_dir / "a_second.mcap") as second:
        for i in range(3, 5):
            second.string("/chatter", 1_000 + i, f"msg {i}")
    write_metadata(bag_dir, [first, second])
    with open_bag(bag_dir) as bag:
        assert [f.name for f in bag.files] == ["z_first.mcap", "a_second.mcap"]
        assert [(t.name, t.count) for t in bag.topics()] == [("/chatter", 5)]
        assert [m.message.data for m in bag.messages()] == [f"msg {i}" for i in range(5)]
    (bag_dir / "metadata.yaml").unlink()
    for name in ("rec_10.mcap", "rec_2.mcap"):
        with McapBag(bag_dir / name) as extra:
            extra.string("/chatter", 5_000, name)
    with open_bag(bag_dir) as bag:
        assert [f.name for f in bag.files] == ["a_second.mcap", "rec_2.mcap", "rec_10.mcap", "z_first.mcap"]
        assert [m.message.data for m in bag.messages()][-2:] == ["rec_2.mcap", "rec_10.mcap"]  # ties: file order


def test_bag_errors_name_the_path_and_what_was_expected(tmp_path):
    with pytest.raises(BagError, match="no such file or directory"):
        open_bag(tmp_path / "missing.mcap")
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(BagError, match=r"notes\.txt: not a bag \(expected a rosbag2 directory"):
        open_bag(tmp_path / "notes.txt")
    (tmp_path / "garbage.mcap").write_bytes(b"definitely not mcap")
    with pytest.raises(BagError, match=r"garbage\.mcap: not an MCAP file"):
        open_bag(tmp_path / "garbage.mcap")
    (tmp_path / "garbage.db3").write_bytes(b"definitely not sqlite" * 10)
    with pytest.raises(BagError, match=r"garbage\.db3: not a sqlite3 database"):
        open_bag(tmp_path / "garbage.db3")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(BagError, match="no metadata.yaml and no .mcap or .db3 files"):
        open_bag(empty)
    meta = {"rosbag2_bagfile_information": {"storage_identifier": "rosbag_v1", "relative_file_paths": ["x.bag"]}}
    (empty / "metadata.yaml").write_text(yaml.safe_dump(meta))
    with pytest.raises(BagError, match="unknown storage 'rosbag_v1'"):
        open_bag(empty)
    meta["rosbag2_bagfile_information"]["storage_identifier"] = "mcap"
    (empty / "metadata.yaml").write_text(yaml.safe_dump(meta))
    with pytest.raises(BagError, match="metadata.yaml lists 'x.bag', which is missing"):
        open_bag(empty)


def run_cli(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-m", "ros2_opennerf.cli", *args], capture_output=True, text=True,
                          cwd=REPO, env=env, timeout=120)


@needs_real
def test_inspect_lists_real_bags_and_says_there_is_no_camera_data():
    for name in REAL_BAGS:
        result = run_cli("inspect", str(REAL / name))
        assert result.returncode == 0, result.stderr
        rows = {line.split("│")[1].strip(): [c.strip() for c in line.split("│")[2:-1]]
                for line in result.stdout.splitlines() if line.startswith("│")}
        for topic, (type_name, count, fmt) in metadata_topics(REAL / name).items():
            assert rows[topic][:3] == [type_name, str(count), fmt]
            assert rows[topic][3] == "unused"
        assert "no camera data: this bag has no sensor_msgs/Image or CompressedImage topic" in result.stdout
        if name == "talker_mcap":
            assert rows["/topic"][4] == "String 'Hello, world! 0'"
            assert rows["/parameter_events"][4] == "no messages"


def test_inspect_bad_bag_is_one_error_line_without_traceback(tmp_path):
    (tmp_path / "garbage.mcap").write_bytes(b"nope")
    for target in (tmp_path / "garbage.mcap", tmp_path / "missing"):
        result = run_cli("inspect", str(target))
        assert result.returncode == 2
        assert "Traceback" not in result.stderr
        assert result.stderr.count("\n") == 1 and str(target) in result.stderr


def test_inspect_unknown_type_says_not_decodable(tmp_path):
    write_db3(tmp_path / "unknown.db3", "my_pkg/msg/Mystery")
    result = run_cli("inspect", str(tmp_path / "unknown.db3"))
    assert result.returncode == 0, result.stderr
    assert "not decodable: type unknown to the rosbags type store" in result.stdout

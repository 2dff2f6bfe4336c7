"""Reading rosbag2 recordings without ROS: one ``.mcap`` file, a bag directory (``metadata.yaml`` + one or more
``.mcap`` / ``.db3`` files, split bags included) or one sqlite3 ``.db3`` file.

MCAP messages are decoded by ``mcap_ros2`` from the schema embedded in the file; sqlite3 messages by the ``rosbags``
type store (Kilted), extended with the definitions rosbag2 stores in the file's ``message_definitions`` table.
Decoded messages are duck-typed objects (attribute access only), which is all :mod:`msg_adapters` needs.

Usage::

    with open_bag("recording/") as bag:
        for info in bag.topics():
            print(info.name, info.type, info.count)
        for m in bag.messages(topics=["/camera/image_raw"]):
            rgb = msg_adapters.image_to_rgb(m.message)
"""

from __future__ import annotations

import heapq
import os
import re
import sqlite3
import sys
import threading
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any, NamedTuple

import yaml

STORAGE_SUFFIXES = {".mcap": "mcap", ".db3": "sqlite3"}
"""File suffix -> rosbag2 storage identifier read here."""
MCAP_MAGIC = b"\x89MCAP0\r\n"
"""The first (and last) 8 bytes of an MCAP file."""


class BagError(ValueError):
    """A bag that cannot be read as asked: names the path and what was expected."""


class BagDecodeError(BagError):
    """One topic's messages cannot be decoded (unknown type, bad schema); the bag itself is fine."""

    def __init__(self, path: Path, topic: str, type_name: str, reason: str) -> None:
        self.topic, self.type_name, self.reason = topic, type_name, reason
        super().__init__(f"{path}: topic {topic!r} ({type_name}): {reason}")


class TopicInfo(NamedTuple):
    """One topic of a bag."""

    name: str
    """Topic name, e.g. ``/camera/image_raw``."""
    type: str
    """Message type in ``pkg/msg/Name`` form."""
    count: int
    """Number of messages in the bag (all files)."""
    serialization_format: str
    """``cdr`` for every ROS 2 bag."""


class BagMessage:
    """One message: its topic, type and log time; ``message`` decodes the raw ``data`` on first access."""

    __slots__ = ("topic", "type", "log_time_ns", "data", "_decode", "_message")

    def __init__(self, topic: str, type: str, log_time_ns: int, data: bytes, decode: Callable[[bytes], Any]) -> None:
        self.topic = topic
        self.type = type
        self.log_time_ns = log_time_ns
        self.data = data
        """The serialized (CDR) bytes, as recorded."""
        self._decode = decode
        self._message: Any = None

    @property
    def message(self) -> Any:
        """The decoded message (duck-typed); raises BagDecodeError when the type cannot be decoded."""
        if self._message is None:
            self._message = self._decode(self.data)
        return self._message

    def __repr__(self) -> str:
        return f"BagMessage(topic={self.topic!r}, type={self.type!r}, log_time_ns={self.log_time_ns})"


def normalize_type(type_name: str) -> str:
    """``pkg/Name`` or ``pkg/msg/Name`` -> ``pkg/msg/Name`` (other spellings are returned unchanged)."""
    parts = [p for p in type_name.split("/") if p]
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return type_name


def _natural_key(name: str) -> list:
    """Sort key putting ``bag_2.mcap`` before ``bag_10.mcap``."""
    return [int(tok) if tok.isdigit() else tok for tok in re.split(r"(\d+)", name)]


class _FileReader:
    """One storage file: topic listing and time-ordered messages with a decoder cached per channel."""

    path: Path

    def topics(self) -> list[TopicInfo]:
        raise NotImplementedError

    def messages(self, topics: set[str] | None, start_ns: int | None, end_ns: int | None) -> Iterator[BagMessage]:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError


class BagDamage(NamedTuple):
    """Where a storage file is damaged (cut short, or bytes that do not check out) and what was lost."""

    path: Path
    offset: int
    """Byte offset of the first record that could not be read."""
    size: int
    """The file's size in bytes."""
    reason: str
    """What is wrong there (truncated record, CRC mismatch, ...)."""
    lost: str
    """What could not be read because of it."""
    read_before: int
    """Messages read before the damage (of the topics asked for)."""

    def __str__(self) -> str:
        return (f"{self.path}: damaged at byte {self.offset} of {self.size} ({self.reason}); {self.read_before} "
                f"messages read before it; lost {self.lost}")


_warned: set[tuple[str, int, int]] = set()
_warned_lock = threading.Lock()


def warn_damage(damage: BagDamage) -> None:
    """The default report of a damaged file: one warning line on stderr (the reading goes on), once per process for
    each damage of a file: replay scans a bag for its topics and then reads its messages, and `play --loop` reads it
    again every lap, each time through a new reader."""
    key = (str(Path(damage.path).resolve()), int(damage.offset), int(damage.size))
    with _warned_lock:
        if key in _warned:
            return
        _warned.add(key)
    print(f"warning: {damage}", file=sys.stderr, flush=True)


class BagDamagedError(BagError):
    """A bag whose damage leaves nothing usable (no message can be read)."""


def _clip_reason(exc: BaseException) -> str:
    text = " ".join(f"{type(exc).__name__}: {exc}".split())
    return text if len(text) <= 160 else text[:157] + "..."


class _McapFile(_FileReader):
    """One MCAP file, read record by record (mcap's StreamReader, chunks decompressed and CRC-checked one at a
    time), so a damaged file is read up to the damage: a chunk that does not check out is skipped with its
    messages; a record cut short (a truncated file) or unreadable ends the file there. Each damage is reported
    once through ``on_damage``. The summary section, when intact, gives the topic counts without a scan."""

    def __init__(self, path: Path, on_damage: Callable[[BagDamage], None] = warn_damage) -> None:
        from mcap.reader import make_reader

        self.path = path
        self._on_damage = on_damage
        self._reported: set[int] = set()
        try:
            with open(path, "rb") as f:
                magic = f.read(len(MCAP_MAGIC))
                self._size = os.fstat(f.fileno()).st_size
                if magic != MCAP_MAGIC:
                    raise BagError(f"{path}: not an MCAP file (expected the MCAP magic at its start; "
                                   f"{self._size} bytes)")
                try:
                    self._summary = make_reader(f).get_summary()
                except Exception:  # noqa: BLE001 - no (intact) summary: a file cut short, or unindexed
                    self._summary = None
        except OSError as exc:
            raise BagError(f"{path}: cannot open ({exc.strerror})") from None
        # One decoder per channel; never keyed by schema id alone, which restarts at 1 in every file of a split bag.
        self._decoders: dict[int, Callable[[bytes], Any]] = {}
        self._factory = None
        self._scanned: tuple[dict, dict, dict] | None = None

    def _damaged(self, offset: int, reason: str, lost: str, read_before: int) -> None:
        if offset in self._reported:
            return
        self._reported.add(offset)
        self._on_damage(BagDamage(self.path, offset, self._size, reason, lost, read_before))

    def _scan(self, wanted: set[str] | None, start_ns: int | None, end_ns: int | None,
              counts: dict[int, int] | None = None) -> Iterator[tuple[Any, Any, Any]]:
        """(schema, channel, message) of the wanted topics in log-time order (chunks in file order; messages held
        until no later chunk can hold an earlier one); with ``counts``, only counts messages per channel id."""
        from mcap.records import Channel, Chunk, DataEnd, Footer, Message, Schema
        from mcap.stream_reader import StreamReader, breakup_chunk

        schemas: dict[int, Any] = {}
        channels: dict[int, Any] = {}
        pending: list[tuple[int, int, Any, Any, Any]] = []
        seq = read = 0

        def take(record: Any) -> None:
            nonlocal seq, read
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message):
                channel = channels.get(record.channel_id)
                if channel is None:
                    return  # a message before (or without) its channel record: nothing says what it is
                if counts is not None:
                    counts[channel.id] = counts.get(channel.id, 0) + 1
                    read += 1
                    return
                if wanted is not None and channel.topic not in wanted:
                    return
                t = int(record.log_time)
                if (start_ns is not None and t < start_ns) or (end_ns is not None and t >= end_ns):
                    return
                seq += 1
                heapq.heappush(pending, (t, seq, schemas.get(channel.schema_id), channel, record))

        data_end = False  # past the data section: what follows is the summary (index, statistics) and the footer
        # In a chunked file (rosbag2's MCAP plugin always chunks) every message is inside a CRC-checked chunk; a bare
        # Message record there is a damaged record (a flipped opcode turns a message index into one) with no CRC.
        chunked = self._summary is not None and bool(self._summary.chunk_indexes)
        with open(self.path, "rb") as f:
            records = StreamReader(f, emit_chunks=True, record_size_limit=self._size).records
            while True:
                offset = f.tell()
                try:
                    record = next(records)
                except StopIteration:
                    if not data_end:
                        self._damaged(offset, "the file ends without a data end record", "the rest of the file "
                                      "(the recording was cut short)", read)
                    break
                except Exception as exc:  # noqa: BLE001 - mcap raises many types for a cut or damaged record
                    lost = ("the summary section (index and statistics; every message was read)" if data_end
                            else f"the rest of the file ({self._size - offset} bytes)")
                    self._damaged(offset, _clip_reason(exc), lost, read)
                    break
                if isinstance(record, Footer):
                    break
                if isinstance(record, DataEnd):
                    data_end = True
                if data_end:
                    continue
                if isinstance(record, Message) and chunked:
                    self._damaged(offset, "a message record outside the chunks of a chunked file (a damaged "
                                  "record: it has no CRC)", "that record", read)
                    continue
                if isinstance(record, Chunk):
                    chunked = True
                    limit = int(record.message_start_time)
                    try:
                        inner = breakup_chunk(record, validate_crc=True)
                    except Exception as exc:  # noqa: BLE001 - bad CRC, bad compression, cut inner record
                        self._damaged(offset, _clip_reason(exc), f"one chunk ({len(record.data)} bytes) of messages "
                                      f"logged {record.message_start_time}..{record.message_end_time} ns", read)
                        continue
                else:
                    limit, inner = int(getattr(record, "log_time", 0)), [record]
                while pending and pending[0][0] < limit:
                    read += 1
                    yield heapq.heappop(pending)[2:]
                for r in inner:
                    take(r)
        self._scanned = self._scanned or (schemas, channels, {})
        while pending:
            read += 1
            yield heapq.heappop(pending)[2:]

    def _channels_and_counts(self) -> tuple[dict[int, Any], dict[int, Any], dict[int, int]]:
        summary = self._summary
        if summary is not None and summary.statistics is not None:
            return summary.schemas, summary.channels, dict(summary.statistics.channel_message_counts)
        # No (intact) summary: a recording cut short, or unindexed. Count by reading it once.
        counts: dict[int, int] = {}
        self._scanned = None
        for _ in self._scan(None, None, None, counts=counts):
            pass
        schemas, channels, _ = self._scanned
        return schemas, channels, counts

    def topics(self) -> list[TopicInfo]:
        schemas, channels, counts = self._channels_and_counts()
        out = []
        for cid, channel in channels.items():
            schema = schemas.get(channel.schema_id)
            type_name = normalize_type(schema.name) if schema is not None else "(no schema)"
            out.append(TopicInfo(channel.topic, type_name, int(counts.get(cid, 0)), channel.message_encoding))
        return out

    @property
    def damaged(self) -> bool:
        return bool(self._reported)

    def _decoder(self, schema: Any, channel: Any) -> Callable[[bytes], Any]:
        decoder = self._decoders.get(channel.id)
        if decoder is not None:
            return decoder
        from mcap_ros2.decoder import DecoderFactory

        type_name = normalize_type(schema.name) if schema is not None else "(no schema)"
        try:
            if self._factory is None:
                self._factory = DecoderFactory()
            inner = self._factory.decoder_for(channel.message_encoding, schema)
            reason = None if inner is not None else (
                f"no decoder for message encoding {channel.message_encoding!r} with schema encoding "
                f"{getattr(schema, 'encoding', None)!r} (expected cdr + ros2msg)"
            )
        except Exception as exc:  # noqa: BLE001 - a schema the decoder cannot parse: this topic only
            inner, reason = None, f"the embedded schema does not parse ({_clip_reason(exc)})"

        def decode(data: bytes, inner=inner, reason=reason) -> Any:
            if inner is None:
                raise BagDecodeError(self.path, channel.topic, type_name, reason)
            try:
                return inner(data)
            except Exception as exc:  # noqa: BLE001 - damaged or foreign bytes: this message only
                raise BagDecodeError(self.path, channel.topic, type_name,
                                     f"message does not decode ({_clip_reason(exc)})") from None

        self._decoders[channel.id] = decode
        return decode

    def messages(self, topics: set[str] | None, start_ns: int | None, end_ns: int | None) -> Iterator[BagMessage]:
        if topics is not None and not topics:
            return
        for schema, channel, message in self._scan(topics, start_ns, end_ns):
            type_name = normalize_type(schema.name) if schema is not None else "(no schema)"
            yield BagMessage(channel.topic, type_name, int(message.log_time), message.data,
                             self._decoder(schema, channel))

    def close(self) -> None:
        pass  # every scan opens and closes the file itself


def _db3_typestore():
    """A rosbags type store for ROS 2 Kilted (the distribution this project targets)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_KILTED)


class _Sqlite3File(_FileReader):
    def __init__(self, path: Path, on_damage: Callable[[BagDamage], None] = warn_damage) -> None:
        self.path = path
        self._on_damage = on_damage
        self._reported: set[int] = set()
        if not path.is_file():
            raise BagError(f"{path}: no such file (expected a rosbag2 sqlite3 .db3 file)")
        try:
            self._db = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
            tables = {row[0] for row in self._db.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        except sqlite3.DatabaseError as exc:
            raise BagError(f"{path}: not a sqlite3 database ({exc})") from None
        if not {"topics", "messages"} <= tables:
            self._db.close()
            raise BagError(f"{path}: not a rosbag2 sqlite3 file (expected tables 'topics' and 'messages')")
        self._rows = self._db.execute("SELECT id, name, type, serialization_format FROM topics").fetchall()
        self._definitions: dict[str, str] = {}
        if "message_definitions" in tables:
            # rosbag2 >= Iron stores the full ros2msg text per type: decode types the type store lacks (test_msgs).
            for type_name, encoding, text in self._db.execute(
                "SELECT topic_type, encoding, encoded_message_definition FROM message_definitions"
            ):
                if encoding == "ros2msg" and text:
                    self._definitions[normalize_type(type_name)] = text
        self._store = None
        self._decoders: dict[int, Callable[[bytes], Any]] = {}

    def topics(self) -> list[TopicInfo]:
        try:
            counts = dict(self._db.execute("SELECT topic_id, COUNT(*) FROM messages GROUP BY topic_id").fetchall())
        except sqlite3.DatabaseError as exc:
            raise BagDamagedError(f"{self.path}: the sqlite3 file is damaged ({exc})") from None
        return [TopicInfo(name, normalize_type(t), int(counts.get(tid, 0)), fmt) for tid, name, t, fmt in self._rows]

    def _type_known(self, type_name: str) -> str | None:
        """None when the store can decode ``type_name`` (registering the embedded definition if needed), else why."""
        if self._store is None:
            self._store = _db3_typestore()
        if type_name in self._store.fielddefs:
            return None
        text = self._definitions.get(type_name)
        if text is None:
            return "type unknown to the rosbags type store (ROS 2 Kilted) and the bag stores no definition of it"
        from rosbags.typesys import get_types_from_msg

        try:
            types = get_types_from_msg(text, type_name)
            # Types already known (a shared dependency) are skipped so their definitions cannot clash.
            self._store.register({k: v for k, v in types.items() if k not in self._store.fielddefs})
        except Exception as exc:
            return f"the stored message definition does not parse ({exc})"
        return None

    def _decoder(self, topic_id: int, topic: str, type_name: str, fmt: str) -> Callable[[bytes], Any]:
        decoder = self._decoders.get(topic_id)
        if decoder is not None:
            return decoder
        reason = None if fmt == "cdr" else f"serialization format {fmt!r} (expected cdr)"
        reason = reason or self._type_known(type_name)

        def decode(data: bytes) -> Any:
            if reason is not None:
                raise BagDecodeError(self.path, topic, type_name, reason)
            try:
                return self._store.deserialize_cdr(data, type_name)
            except Exception as exc:
                raise BagDecodeError(self.path, topic, type_name, f"message does not decode ({exc})") from None

        self._decoders[topic_id] = decode
        return decode

    def messages(self, topics: set[str] | None, start_ns: int | None, end_ns: int | None) -> Iterator[BagMessage]:
        by_id = {tid: (name, normalize_type(t), fmt) for tid, name, t, fmt in self._rows}
        wanted = [tid for tid, (name, _, _) in by_id.items() if topics is None or name in topics]
        if not wanted:
            return
        query = f"SELECT topic_id, timestamp, data FROM messages WHERE topic_id IN ({','.join('?' * len(wanted))})"
        params: list[int] = list(wanted)
        if start_ns is not None:
            query += " AND timestamp >= ?"
            params.append(int(start_ns))
        if end_ns is not None:
            query += " AND timestamp < ?"
            params.append(int(end_ns))
        query += " ORDER BY timestamp, id"
        rows, read = self._db.execute(query, params), 0
        while True:
            try:
                row = next(rows, None)
            except sqlite3.DatabaseError as exc:  # a database file cut short or overwritten
                size = self.path.stat().st_size
                if read not in self._reported:
                    self._reported.add(read)
                    self._on_damage(BagDamage(self.path, -1, size, f"sqlite3: {exc}", "the messages after it",
                                              read))
                return
            if row is None:
                return
            tid, stamp, data = row
            name, type_name, fmt = by_id[tid]
            read += 1
            yield BagMessage(name, type_name, int(stamp), bytes(data), self._decoder(tid, name, type_name, fmt))

    @property
    def damaged(self) -> bool:
        return bool(self._reported)

    def close(self) -> None:
        self._db.close()


def _open_file(path: Path, on_damage: Callable[[BagDamage], None] = warn_damage) -> _FileReader:
    storage = STORAGE_SUFFIXES.get(path.suffix.lower())
    if storage == "mcap":
        return _McapFile(path, on_damage)
    if storage == "sqlite3":
        return _Sqlite3File(path, on_damage)
    raise BagError(f"{path}: unknown storage (expected a .mcap or .db3 file, or a rosbag2 directory)")


def _read_metadata(directory: Path) -> dict | None:
    meta = directory / "metadata.yaml"
    if not meta.is_file():
        return None
    try:
        data = yaml.safe_load(meta.read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError) as exc:
        raise BagError(f"{meta}: not readable YAML ({exc})") from None
    info = data.get("rosbag2_bagfile_information") if isinstance(data, dict) else None
    if not isinstance(info, dict):
        raise BagError(f"{meta}: expected a 'rosbag2_bagfile_information' mapping (a rosbag2 metadata file)")
    return info


def bag_files(directory: Path) -> list[Path]:
    """Storage files of a bag directory, in the order ``metadata.yaml`` lists them (else sorted by name)."""
    info = _read_metadata(directory)
    present = sorted(
        (p for p in directory.iterdir() if p.suffix.lower() in STORAGE_SUFFIXES and p.is_file()),
        key=lambda p: _natural_key(p.name),
    )
    if info is None:
        if not present:
            raise BagError(
                f"{directory}: not a bag directory (no metadata.yaml and no .mcap or .db3 files); "
                f"expected a rosbag2 directory, a .mcap file or a .db3 file"
            )
        return present
    storage = str(info.get("storage_identifier", "") or "")
    if storage and storage not in STORAGE_SUFFIXES.values():
        raise BagError(
            f"{directory}: unknown storage {storage!r} in metadata.yaml (expected one of "
            f"{', '.join(sorted(STORAGE_SUFFIXES.values()))})"
        )
    compression = str(info.get("compression_format", "") or "")
    if compression:
        raise BagError(
            f"{directory}: compressed bag ({compression}, mode {info.get('compression_mode')!r}) is not supported; "
            f"expected an uncompressed bag (decompress it with `ros2 bag convert`)"
        )
    listed = [str(p) for p in (info.get("relative_file_paths") or [])]
    if not listed:
        listed = [str(f.get("path")) for f in (info.get("files") or []) if isinstance(f, dict) and f.get("path")]
    if not listed:
        if not present:
            raise BagError(f"{directory}: metadata.yaml lists no files and the directory has no .mcap or .db3 file")
        return present
    files = []
    for rel in listed:
        p = directory / rel
        if not p.is_file():
            raise BagError(f"{directory}: metadata.yaml lists {rel!r}, which is missing")
        files.append(p)
    return files


class BagReader:
    """A bag of one or more storage files, read as one stream in log-time order."""

    def __init__(self, path: str | Path, files: list[Path],
                 on_damage: Callable[[BagDamage], None] = warn_damage) -> None:
        self.path = Path(path)
        """What was opened (a file or a directory)."""
        self.damage: list[BagDamage] = []
        """Every damage found so far (each was also passed to ``on_damage`` once)."""
        self._on_damage = on_damage

        def note(d: BagDamage) -> None:
            self.damage.append(d)
            on_damage(d)

        self._readers: list[_FileReader] = []
        opened = []
        try:
            for f in files:
                try:
                    self._readers.append(_open_file(f, note))
                    opened.append(f)
                except BagError as exc:
                    if len(files) == 1 or not f.is_file():
                        raise
                    # One file of a split bag that is not readable at all (cut within its first bytes): the others
                    # are still read.
                    note(BagDamage(f, 0, f.stat().st_size, str(exc).split(": ", 1)[-1], "the whole file", 0))
            if not self._readers:
                raise BagDamagedError(f"{self.path}: no file of the bag is readable ({len(files)} files)")
        except BagError:
            self.close()
            raise
        self.files = opened
        """The storage files read, in read order."""

    def topics(self) -> list[TopicInfo]:
        """Every topic (sorted by name), counts summed over the files; types differing between files -> BagError."""
        merged: dict[str, TopicInfo] = {}
        for reader in self._readers:
            for info in reader.topics():
                prev = merged.get(info.name)
                if prev is None:
                    merged[info.name] = info
                elif prev.type != info.type:
                    raise BagError(
                        f"{self.path}: topic {info.name!r} has type {prev.type} in one file and {info.type} in "
                        f"{reader.path.name}; expected one type per topic"
                    )
                else:
                    merged[info.name] = prev._replace(count=prev.count + info.count)
        if self.damage and not any(t.count for t in merged.values()):
            first = self.damage[0]
            raise BagDamagedError(f"{first.path}: damaged at byte {first.offset} ({first.reason}): no message "
                                  "before the damage; nothing usable is left")
        return [merged[name] for name in sorted(merged)]

    def messages(
        self, topics: Iterable[str] | None = None, start_ns: int | None = None, end_ns: int | None = None
    ) -> Iterator[BagMessage]:
        """Messages of ``topics`` (None = all) with ``start_ns <= log_time < end_ns``, in log-time order.

        Ties keep file order, so a split bag reads as its files in the listed order.
        """
        wanted = None if topics is None else set(topics)
        streams = [
            ((m.log_time_ns, i, n, m) for n, m in enumerate(r.messages(wanted, start_ns, end_ns)))
            for i, r in enumerate(self._readers)
        ]
        for *_, message in heapq.merge(*streams, key=lambda item: item[:3]):
            yield message

    def message_count(self) -> int:
        return sum(t.count for t in self.topics())

    def close(self) -> None:
        for reader in self._readers:
            reader.close()
        self._readers = []

    def __enter__(self) -> BagReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_bag(path: str | Path, on_damage: Callable[[BagDamage], None] = warn_damage) -> BagReader:
    """Open a ``.mcap`` file, a ``.db3`` file or a rosbag2 directory; raises BagError naming what is wrong.

    A damaged file (cut short, or a chunk that does not check out) is read up to the damage: ``on_damage`` gets
    one :class:`BagDamage` per damage (default: a warning line on stderr) and the reading goes on; a bag where
    nothing is left to read raises :class:`BagDamagedError`."""
    p = Path(path).expanduser()
    if not p.exists():
        raise BagError(f"{p}: no such file or directory (expected a rosbag2 directory, a .mcap or a .db3 file)")
    if p.is_dir():
        return BagReader(p, bag_files(p), on_damage)
    if p.name == "metadata.yaml":
        return BagReader(p.parent, bag_files(p.parent), on_damage)
    if p.suffix.lower() not in STORAGE_SUFFIXES:
        raise BagError(f"{p}: not a bag (expected a rosbag2 directory, a .mcap or a .db3 file)")
    return BagReader(p, [p], on_damage)

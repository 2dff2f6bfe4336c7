"""One sqlite3 (``.db3``) storage file of a rosbag2 bag; messages decoded by the ``rosbags`` type store (Kilted),
extended with the definitions rosbag2 stores in the file's ``message_definitions`` table."""

from __future__ import annotations

import sqlite3
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from ros2_opennerf.bag_common import (
    BagDamage,
    BagDamagedError,
    BagDecodeError,
    BagError,
    BagMessage,
    TopicInfo,
    _FileReader,
    normalize_type,
    warn_damage,
)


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

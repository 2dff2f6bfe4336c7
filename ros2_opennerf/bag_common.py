"""What every rosbag2 storage reader here shares: the errors, a topic's and a message's records, the damage report,
and the interface one storage file's reader implements (``bag_mcap``, ``bag_sqlite``); ``bags`` reads bags with
them."""

from __future__ import annotations

import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, NamedTuple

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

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
import re
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

import yaml

from ros2_opennerf.bag_common import (
    MCAP_MAGIC,
    STORAGE_SUFFIXES,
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
from ros2_opennerf.bag_mcap import _McapFile
from ros2_opennerf.bag_sqlite import _Sqlite3File

__all__ = ["MCAP_MAGIC", "STORAGE_SUFFIXES", "BagDamage", "BagDamagedError", "BagDecodeError", "BagError",
           "BagMessage", "BagReader", "TopicInfo", "bag_files", "normalize_type", "open_bag", "warn_damage"]
"""The public names of reading bags (those of ``bag_common`` re-exported, so callers import them from here)."""


def _natural_key(name: str) -> list:
    """Sort key putting ``bag_2.mcap`` before ``bag_10.mcap``."""
    return [int(tok) if tok.isdigit() else tok for tok in re.split(r"(\d+)", name)]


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

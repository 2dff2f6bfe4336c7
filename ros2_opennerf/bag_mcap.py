"""One MCAP storage file of a rosbag2 bag, read record by record so that a damaged file is read up to its damage;
messages decoded by ``mcap_ros2`` from the schema embedded in the file."""

from __future__ import annotations

import heapq
import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from ros2_opennerf.bag_common import (
    MCAP_MAGIC,
    BagDamage,
    BagDecodeError,
    BagError,
    BagMessage,
    TopicInfo,
    _clip_reason,
    _FileReader,
    normalize_type,
    warn_damage,
)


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

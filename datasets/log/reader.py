"""Reading vsplam logs (and any chunked MCAP), including damaged ones.

Indexed iteration uses the file's summary (chunk indexes) when it is present and its CRC
matches. Otherwise (a recorder that crashed, a cut download) the data section is scanned
record by record: every complete, CRC-valid chunk is used, and a :class:`LogDamageWarning`
says how many messages were recovered and at which byte the damage starts. Where the framing
is damaged (a record header that is garbage, or a length that runs past the file), the scan
resynchronises at the next record that proves itself (a chunk whose CRC matches, a metadata
record whose vsplam CRC matches) and reports the skipped byte range.

Metadata records written by vsplam carry a CRC (see :mod:`vsplam.datasets.log.writer`); one
that fails it raises :class:`~vsplam.datasets.errors.LogCorruptError` at open (or, with
``skip_corrupt=True``, is left out of :attr:`LogReader.metadata` and listed as damage).

A chunk whose CRC does not match, or that cannot be decompressed, is never decoded: reading
it raises :class:`~vsplam.datasets.errors.LogCorruptError` with the file and byte offset
(or, with ``skip_corrupt=True``, it is skipped and listed in :attr:`LogReader.damage`).

Each reader has its own decoder factories: decoders are cached by schema id, which is only
unique within one file.
"""

from __future__ import annotations

import heapq
import io
import json
import logging
import mmap
import os
import struct
import warnings
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    ChunkIndex,
    Header,
    Message,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
)
from mcap.stream_reader import StreamReader
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory

from vsplam.datasets.errors import LogCorruptError, LogError
from vsplam.datasets.log.chunks import (
    CHUNK_FIXED,
    COMPRESSIONS,
    METADATA_CRC_KEY,
    ChunkError,
    RawMessage,
    crc32,
    max_chunk_bytes,
    metadata_crc,
    parse_chunk,
    parse_message_record,
)

log = logging.getLogger(__name__)

MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEADER = struct.Struct("<BQ")
_FOOTER_LEN = 1 + 8 + 8 + 8 + 4  # opcode, length, summary_start, summary_offset_start, crc


class LogDamageWarning(UserWarning):
    """A log is damaged; what could be read is still returned."""


@dataclass(frozen=True)
class Damage:
    """Damage found in a log.

    Attributes:
        kind: ``truncated`` (the file ends inside a record or before its summary),
            ``corrupt`` (a chunk failed its CRC or decompression), ``framing`` (a record
            header is garbage and no valid record follows it), ``skipped`` (a damaged byte
            range the scan resynchronised after), ``metadata`` (a metadata record failed its
            CRC), ``summary`` (the summary section failed its CRC; the data section was
            scanned instead), ``data_crc`` (the data section CRC does not match).
        offset: byte offset where the damage starts.
        detail: human-readable description.
    """

    kind: str
    offset: int
    detail: str

    def __str__(self) -> str:
        return f"{self.kind} at byte {self.offset}: {self.detail}"


class LogMessage(NamedTuple):
    """One message. ``message`` is the decoded object (None if decoding was not asked)."""

    topic: str
    schema_name: str
    log_time_ns: int
    publish_time_ns: int
    data: bytes | memoryview  # a view into the chunk; bytes(m.data) to keep a copy
    message: Any = None


@dataclass(frozen=True)
class TopicInfo:
    topic: str
    schema_name: str
    message_encoding: str
    message_count: int


@dataclass
class _ChunkInfo:
    offset: int
    length: int
    start_ns: int
    end_ns: int
    channel_ids: frozenset[int] | None  # None: unknown (no message index)


def _with_bytes(decoder: Callable[[bytes], Any]) -> Callable[[memoryview], Any]:
    return lambda data: decoder(bytes(data))


_DONTNEED = getattr(mmap, "MADV_DONTNEED", None)


def _log_time(rec: RawMessage) -> int:
    return rec.log_time


def _disjoint(chunks: list[_ChunkInfo]) -> bool:
    """Whether chunks sorted by start time cover strictly increasing, disjoint time ranges."""
    end = None
    for c in chunks:
        if end is not None and c.start_ns <= end:
            return False
        end = c.end_ns if end is None else max(end, c.end_ns)
    return True


class _JsonDecoderFactory:
    def decoder_for(self, message_encoding: str, schema: Schema | None) -> Callable | None:
        if message_encoding != "json":
            return None
        return lambda data: json.loads(data)


def _decoder_factories() -> list[Any]:
    factories: list[Any] = [ProtobufDecoderFactory(), _JsonDecoderFactory()]
    try:
        from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory

        factories.append(Ros2DecoderFactory())
    except ImportError:  # pragma: no cover - mcap-ros2-support is a dependency
        pass
    return factories


@dataclass
class _Index:
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    chunks: list[_ChunkInfo] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    counts: dict[int, int] = field(default_factory=dict)
    damage: list[Damage] = field(default_factory=list)
    data_end_offset: int | None = None
    data_section_crc: int = 0
    recovered_messages: int = 0


class LogReader:
    """Read an MCAP log.

    Args:
        path: the ``.mcap`` file.
        skip_corrupt: skip CRC-failing chunks (listing them in :attr:`damage`) instead of
            raising LogCorruptError when they are read.
    """

    def __init__(self, path: str | Path, *, skip_corrupt: bool = False):
        self.path = Path(path)
        self.skip_corrupt = skip_corrupt
        if not self.path.is_file():
            raise LogError(self.path, "log file not found")
        try:
            self._file = open(self.path, "rb")
        except OSError as exc:
            raise LogError(self.path, f"cannot open ({exc.strerror})") from None
        try:
            self.size = os.fstat(self._file.fileno()).st_size
            if self._file.read(len(MAGIC)) != MAGIC:
                raise LogError(self.path, "not an MCAP file (bad magic bytes)")
            # Chunks are read through a read-only memory map: message payloads are views into
            # it, with no copy between the page cache and the decoder.
            self._map = mmap.mmap(self._file.fileno(), 0, access=mmap.ACCESS_READ)
        except BaseException:
            self._file.close()
            raise
        self._view = memoryview(self._map)
        self._factories = _decoder_factories()
        self._decoders: dict[int, Callable[[bytes], Any] | None] = {}
        self._summary_damage: Damage | None = None
        try:
            index = self._read_summary()
            self.indexed = index is not None
            if index is None:
                self._scan()
                self._warn_scan()
            else:
                self._index = index
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------------ public
    @property
    def damage(self) -> list[Damage]:
        """Damage found so far (at open, and by reading or :meth:`verify`)."""
        return list(self._index.damage)

    @property
    def metadata(self) -> dict[str, dict[str, str]]:
        return dict(self._index.metadata)

    def topics(self) -> dict[str, TopicInfo]:
        """Topics of the log with schema and message count."""
        out: dict[str, TopicInfo] = {}
        for cid, ch in sorted(self._index.channels.items()):
            schema = self._index.schemas.get(ch.schema_id)
            out[ch.topic] = TopicInfo(
                ch.topic,
                schema.name if schema else "",
                ch.message_encoding,
                self._index.counts.get(cid, 0),
            )
        return out

    def channel_schema(self, topic: str) -> tuple[str, str, bytes, str, dict[str, str]]:
        """(schema name, schema encoding, schema data, message encoding, channel metadata)."""
        for ch in self._index.channels.values():
            if ch.topic == topic:
                schema = self._index.schemas.get(ch.schema_id)
                if schema is None:
                    return "", "", b"", ch.message_encoding, dict(ch.metadata)
                return (
                    schema.name,
                    schema.encoding,
                    schema.data,
                    ch.message_encoding,
                    dict(ch.metadata),
                )
        raise KeyError(topic)

    def schema_of(self, topic: str) -> str | None:
        info = self.topics().get(topic)
        return info.schema_name if info else None

    def topics_with_schema(self, names: Iterable[str]) -> list[str]:
        names = set(names)
        return [t for t, info in self.topics().items() if info.schema_name in names]

    def messages(
        self,
        topics: Iterable[str] | None = None,
        start_ns: int | None = None,
        end_ns: int | None = None,
        *,
        decode: bool = True,
    ) -> Iterator[LogMessage]:
        """Messages in log-time order, filtered by topic and [start_ns, end_ns) time range."""
        wanted = None if topics is None else set(topics)
        channel_ids = {
            cid for cid, ch in self._index.channels.items() if wanted is None or ch.topic in wanted
        }
        lo = -(2**63) if start_ns is None else int(start_ns)
        hi = 2**63 - 1 if end_ns is None else int(end_ns)
        chunks = [
            c
            for c in self._index.chunks
            if c.end_ns >= lo
            and c.start_ns < hi
            and (c.channel_ids is None or c.channel_ids & channel_ids)
        ]
        chunks.sort(key=lambda c: (c.start_ns, c.offset))
        if _disjoint(chunks):
            # The common case (one topic class, chunks in time order): no merge needed.
            for chunk in chunks:
                selected = self._select(chunk, channel_ids, lo, hi)
                selected.sort(key=_log_time)  # stable: ties keep file order
                for rec in selected:
                    yield self._to_log_message(rec, decode)
                self._release(chunk)
            return
        heap: list[tuple[int, int, int, RawMessage]] = []
        i = 0
        while heap or i < len(chunks):
            while i < len(chunks) and (not heap or chunks[i].start_ns <= heap[0][0]):
                chunk = chunks[i]
                for k, rec in enumerate(self._select(chunk, channel_ids, lo, hi)):
                    heapq.heappush(heap, (rec.log_time, chunk.offset, k, rec))
                i += 1
            if heap:
                yield self._to_log_message(heapq.heappop(heap)[3], decode)

    def _select(self, chunk: _ChunkInfo, channel_ids: set[int], lo: int, hi: int) -> list:
        out = []
        for rec in self._chunk_records(chunk):
            if isinstance(rec, RawMessage):
                if rec.channel_id in channel_ids and lo <= rec.log_time < hi:
                    out.append(rec)
            else:
                self._register(rec)
        return out

    def verify(self) -> list[Damage]:
        """Read every byte's checksum: chunk CRCs, and the data-section CRC when present.

        Returns all damage found (also kept in :attr:`damage`).
        """
        saved = self.skip_corrupt
        self.skip_corrupt = True
        try:
            for chunk in self._index.chunks:
                for _ in self._chunk_records(chunk):
                    pass
        finally:
            self.skip_corrupt = saved
        idx = self._index
        if self.indexed and idx.data_end_offset is not None and idx.data_section_crc:
            self._file.seek(0)
            crc, remaining = 0, idx.data_end_offset
            while remaining > 0:
                block = self._file.read(min(remaining, 1 << 22))
                if not block:
                    break
                crc = crc32(block, crc)
                remaining -= len(block)
            if crc != idx.data_section_crc:
                self._add_damage(
                    Damage("data_crc", idx.data_end_offset, "data section CRC does not match")
                )
        return self.damage

    def close(self) -> None:
        """Close the file. Message views handed out stay valid until they are dropped."""
        for closer in (self._view.release, self._map.close):
            try:
                closer()
            except BufferError:  # views are still referenced; the map goes when they do
                pass
        self._file.close()

    def __enter__(self) -> LogReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ----------------------------------------------------------------- reading
    def _release(self, chunk: _ChunkInfo) -> None:
        """Drop a chunk that has been read from the process's resident pages (Linux): read
        front to back, a mapped log would otherwise stay resident as it is read, and a run
        over a long log would look as big as the log. The pages stay in the page cache;
        messages still held are read back from it."""
        if _DONTNEED is None:
            return
        start = chunk.offset - chunk.offset % mmap.PAGESIZE
        end = chunk.offset + chunk.length
        end -= end % mmap.PAGESIZE
        if end > start:
            self._map.madvise(_DONTNEED, start, end - start)

    def _read_at(self, offset: int, length: int) -> memoryview:
        return self._view[offset : offset + length]

    def _chunk_records(self, chunk: _ChunkInfo) -> list[Any]:
        body = self._read_at(chunk.offset, chunk.length)
        try:
            if len(body) < chunk.length:
                raise ChunkError("chunk extends past the end of the file")
            if body[0] == Opcode.MESSAGE:  # an unchunked message record
                return [parse_message_record(body)]
            return parse_chunk(body, validate_crc=True)
        except (ChunkError, McapError, ValueError, struct.error, EOFError) as exc:
            damage = Damage("corrupt", chunk.offset, str(exc))
            self._add_damage(damage)
            if self.skip_corrupt:
                log.warning("%s: skipping %s", self.path, damage)
                return []
            raise LogCorruptError(self.path, chunk.offset, str(exc)) from None

    def _to_log_message(self, rec: RawMessage, decode: bool) -> LogMessage:
        ch = self._index.channels[rec.channel_id]
        schema = self._index.schemas.get(ch.schema_id)
        decoded = None
        if decode:
            decoder = self._decoder(rec.channel_id)
            if decoder is not None:
                try:
                    decoded = decoder(rec.data)
                except Exception as exc:
                    raise LogError(
                        self.path,
                        f"cannot decode a message on {ch.topic} at t={rec.log_time}: {exc}",
                    ) from None
        return LogMessage(
            ch.topic,
            schema.name if schema else "",
            rec.log_time,
            rec.publish_time,
            rec.data,
            decoded,
        )

    def _decoder(self, channel_id: int) -> Callable[[bytes], Any] | None:
        if channel_id not in self._decoders:
            ch = self._index.channels[channel_id]
            schema = self._index.schemas.get(ch.schema_id)
            decoder = None
            for factory in self._factories:
                decoder = factory.decoder_for(ch.message_encoding, schema)
                if decoder is not None:
                    break
            if decoder is not None and ch.message_encoding != "protobuf":
                # protobuf parses memoryviews without a copy; other decoders want bytes
                decoder = _with_bytes(decoder)
            self._decoders[channel_id] = decoder
        return self._decoders[channel_id]

    def _register(self, rec: Any) -> None:
        if isinstance(rec, Schema):
            self._index.schemas.setdefault(rec.id, rec)
        elif isinstance(rec, Channel):
            self._index.channels.setdefault(rec.id, rec)

    def _add_damage(self, damage: Damage) -> None:
        if damage not in self._index.damage:
            self._index.damage.append(damage)

    # ----------------------------------------------------------------- summary
    def _read_summary(self) -> _Index | None:
        """The index from the summary section, or None if it is missing or damaged."""
        if self.size < 2 * len(MAGIC) + _FOOTER_LEN:
            return None
        tail = self._read_at(self.size - len(MAGIC) - _FOOTER_LEN, _FOOTER_LEN + len(MAGIC))
        if tail[-len(MAGIC) :] != MAGIC or tail[0] != Opcode.FOOTER:
            return None
        summary_start, _, summary_crc = struct.unpack_from("<QQI", tail, 9)
        if summary_start == 0 or summary_start >= self.size:
            return None
        summary = self._read_at(summary_start, self.size - summary_start)
        if summary_crc and crc32(summary[: -len(MAGIC) - 4]) != summary_crc:
            self._summary_damage = Damage(
                "summary", summary_start, "summary section CRC does not match; scanned the data"
            )
            return None
        idx = _Index()
        try:
            for rec in StreamReader(io.BytesIO(summary), skip_magic=True).records:
                if isinstance(rec, Schema):
                    idx.schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    idx.channels[rec.id] = rec
                elif isinstance(rec, Statistics):
                    idx.counts = dict(rec.channel_message_counts)
                elif isinstance(rec, ChunkIndex):
                    idx.chunks.append(
                        _ChunkInfo(
                            rec.chunk_start_offset,
                            rec.chunk_length,
                            rec.message_start_time,
                            rec.message_end_time,
                            frozenset(rec.message_index_offsets) or None,
                        )
                    )
                elif isinstance(rec, MetadataIndex):
                    meta = self._read_at(rec.offset + 9, rec.length - 9)
                    m = Metadata.read(ReadDataStream(io.BytesIO(meta)))
                    self._accept_metadata(idx, rec.offset, m)
        except (McapError, ValueError, struct.error, EOFError) as exc:
            self._summary_damage = Damage("summary", summary_start, f"unreadable summary: {exc}")
            return None
        de = self._read_at(summary_start - 13, 13)
        if len(de) == 13 and de[0] == Opcode.DATA_END:
            idx.data_end_offset = summary_start - 13
            idx.data_section_crc = struct.unpack_from("<I", de, 9)[0]
        if not idx.chunks and idx.counts and sum(idx.counts.values()):
            return None  # an unchunked file: its messages are found by scanning
        return idx

    # -------------------------------------------------------------------- scan
    def _scan(self) -> None:
        """Index the data section record by record, stopping at the first framing damage."""
        idx = self._index = _Index()
        if self._summary_damage is not None:
            idx.damage.append(self._summary_damage)
        pos = len(MAGIC)
        resync_from = pos  # where to search from if the record at ``pos`` is garbage
        while True:
            header = self._read_at(pos, 9)
            if len(header) < 9:
                if header or pos < self.size:
                    idx.damage.append(Damage("truncated", pos, "file ends inside a record header"))
                else:
                    idx.damage.append(Damage("truncated", pos, "file ends before its summary"))
                break
            opcode, length = _RECORD_HEADER.unpack(header)
            if opcode == 0 or opcode > 0x7F or pos + 9 + length > self.size:
                kind = "truncated" if 0 < opcode <= 0x7F else "framing"
                what = "file ends inside a record" if kind == "truncated" else "invalid record"
                what = f"{what} (opcode {opcode:#x}, length {length})"
                start = max(resync_from, len(MAGIC))
                nxt = self._resync(start + 1)
                if nxt is None:
                    idx.damage.append(Damage(kind, pos, what))
                    break
                idx.damage.append(
                    Damage("skipped", start, f"{what} at byte {pos}: bytes {start}-{nxt} skipped")
                )
                pos = resync_from = nxt
                continue
            if opcode in (Opcode.DATA_END, Opcode.FOOTER):
                if self._summary_damage is None:
                    end = pos + 9 + length
                    idx.damage.append(
                        Damage("truncated", end, "summary section missing or cut; data intact")
                    )
                break
            if opcode == Opcode.CHUNK:
                intact = self._scan_chunk(idx, pos, 9 + length)
            else:
                body = bytes(self._read_at(pos + 9, length))
                intact = self._scan_record(idx, pos, opcode, body)
            # after a damaged record its length is not trusted either: a search for the next
            # valid record starts just after its start
            resync_from = pos + 9 + length if intact else pos
            pos += 9 + length

    def _resync(self, start: int) -> int | None:
        """Offset of the first record at or after ``start`` that proves itself intact: a chunk
        whose CRC matches, or a metadata record whose vsplam CRC matches; None if there is none."""
        finds = {op: self._map.find(bytes([op]), start) for op in (Opcode.CHUNK, Opcode.METADATA)}
        while True:
            live = {op: q for op, q in finds.items() if q >= 0}
            if not live:
                return None
            op, q = min(live.items(), key=lambda item: item[1])
            if self._proves_intact(op, q):
                return q
            finds[op] = self._map.find(bytes([op]), q + 1)

    def _proves_intact(self, opcode: int, pos: int) -> bool:
        header = self._read_at(pos, 9)
        if len(header) < 9:
            return False
        _, length = _RECORD_HEADER.unpack(header)
        if pos + 9 + length > self.size:
            return False
        if opcode == Opcode.CHUNK:
            fixed = self._read_at(pos + 9, CHUNK_FIXED.size)
            if len(fixed) < CHUNK_FIXED.size:
                return False
            _, _, size, crc, clen = CHUNK_FIXED.unpack(fixed)
            head = pos + 9 + CHUNK_FIXED.size
            if crc == 0 or clen > 4 or size > max_chunk_bytes():
                return False
            if bytes(self._read_at(head, clen)).decode("latin-1") not in COMPRESSIONS:
                return False
            rlen = self._read_at(head + clen, 8)
            if (
                len(rlen) < 8
                or struct.unpack("<Q", rlen)[0] != length - CHUNK_FIXED.size - clen - 8
            ):
                return False
            try:
                parse_chunk(self._read_at(pos, 9 + length), validate_crc=True)
            except ChunkError:
                return False
            return True
        try:
            body = bytes(self._read_at(pos + 9, length))
            rec = Metadata.read(ReadDataStream(io.BytesIO(body)))
        except (McapError, ValueError, struct.error, EOFError, UnicodeDecodeError):
            return False
        entries = dict(rec.metadata)
        stored = entries.pop(METADATA_CRC_KEY, None)
        return stored == f"{metadata_crc(rec.name, entries):08x}"

    def _accept_metadata(self, idx: _Index, offset: int, rec: Metadata) -> None:
        """Keep a metadata record if its vsplam CRC (when it has one) matches."""
        entries = dict(rec.metadata)
        stored = entries.pop(METADATA_CRC_KEY, None)
        if stored is not None and stored != f"{metadata_crc(rec.name, entries):08x}":
            problem = f"metadata record {rec.name!r} fails its CRC"
            idx.damage.append(Damage("metadata", offset, problem))
            if not self.skip_corrupt:
                raise LogCorruptError(self.path, offset, problem)
            return
        idx.metadata[rec.name] = entries

    def _scan_chunk(self, idx: _Index, pos: int, length: int) -> bool:
        """Index one chunk found by the scan; False when it is damaged."""
        info = _ChunkInfo(pos, length, 0, 0, None)
        saved, self.skip_corrupt = self.skip_corrupt, True
        damaged = len(self._index.damage)
        try:
            records = self._chunk_records(info)
        finally:
            self.skip_corrupt = saved
        if len(self._index.damage) > damaged:
            return False
        if not records:
            return True
        times, cids = [], set()
        for rec in records:
            if isinstance(rec, RawMessage):
                times.append(rec.log_time)
                cids.add(rec.channel_id)
                idx.counts[rec.channel_id] = idx.counts.get(rec.channel_id, 0) + 1
                idx.recovered_messages += 1
            elif isinstance(rec, Schema):
                idx.schemas.setdefault(rec.id, rec)
            elif isinstance(rec, Channel):
                idx.channels.setdefault(rec.id, rec)
        if times:
            info.start_ns, info.end_ns, info.channel_ids = min(times), max(times), frozenset(cids)
            idx.chunks.append(info)
        return True

    def _scan_record(self, idx: _Index, pos: int, opcode: int, body: bytes) -> bool:
        """Index one top-level record found by the scan; False when it is unreadable."""
        stream = ReadDataStream(io.BytesIO(body))
        try:
            if opcode == Opcode.SCHEMA:
                rec = Schema.read(stream)
                idx.schemas.setdefault(rec.id, rec)
            elif opcode == Opcode.CHANNEL:
                rec = Channel.read(stream)
                idx.channels.setdefault(rec.id, rec)
            elif opcode == Opcode.METADATA:
                rec = Metadata.read(stream)
                self._accept_metadata(idx, pos, rec)
            elif opcode == Opcode.MESSAGE:
                rec = Message.read(stream, len(body))
                idx.chunks.append(
                    _ChunkInfo(
                        pos, 9 + len(body), rec.log_time, rec.log_time, frozenset({rec.channel_id})
                    )
                )
                idx.counts[rec.channel_id] = idx.counts.get(rec.channel_id, 0) + 1
                idx.recovered_messages += 1
            elif opcode == Opcode.HEADER:
                Header.read(stream)
        except (McapError, ValueError, struct.error, EOFError, UnicodeDecodeError) as exc:
            idx.damage.append(Damage("corrupt", pos, f"unreadable record {opcode:#x}: {exc}"))
            return False
        return True

    def _warn_scan(self) -> None:
        idx = self._index
        if not idx.damage:
            return
        first = min(d.offset for d in idx.damage)
        kinds = ", ".join(sorted({d.kind for d in idx.damage}))
        msg = (
            f"{self.path}: damaged log ({kinds}); recovered {idx.recovered_messages} messages "
            f"from {len(idx.chunks)} complete chunks; damage starts at byte {first}"
        )
        warnings.warn(msg, LogDamageWarning, stacklevel=3)

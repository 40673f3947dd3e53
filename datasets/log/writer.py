"""Atomic, chunked MCAP writer with per-topic compression.

Messages are buffered per *compression class* and written as chunks of a single class:

- ``foxglove.CompressedImage`` (JPEG/PNG bytes): no compression (it would only cost time);
- ``foxglove.RawImage``: lz4 (fast, worthwhile on raw pixels);
- everything else: zstd.

Chunks of different classes may overlap in time; every MCAP reader (and ours) merges them by
log time. A class buffer is written out when it exceeds its chunk size or spans more than
``max_chunk_span_ns`` of log time, so a crash loses at most that much. Chunk boundaries depend
only on the messages, never on the wall clock, so the same input gives the same bytes.

The file is written to ``<output>.<pid>.partial``, a name created exclusively for this writer
(an existing file is never opened, whatever its name), and becomes ``<output>`` only by a
successful :meth:`LogWriter.close`, by the no-clobber rules of :mod:`vsplam.datasets.fileio`.
If the block using the writer raises, the partial file is finished as a valid indexed MCAP
(everything written so far) and kept under its partial name; a hard crash leaves a truncated
partial file that :mod:`vsplam.datasets.log.recover` salvages.

Every metadata record carries a CRC32 of its name and entries (key :data:`METADATA_CRC_KEY`),
which :class:`~vsplam.datasets.log.reader.LogReader` verifies.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set

from vsplam.datasets import __version__
from vsplam.datasets.errors import InputError
from vsplam.datasets.fileio import check_output, commit_file
from vsplam.datasets.log import topics
from vsplam.datasets.log.chunks import METADATA_CRC_KEY, metadata_crc

log = logging.getLogger(__name__)

PARTIAL_SUFFIX = ".partial"
PROFILE = "vsplam"

_IMAGE_SCHEMAS_NONE = {"foxglove.CompressedImage", "sensor_msgs/msg/CompressedImage"}
_IMAGE_SCHEMAS_LZ4 = {"foxglove.RawImage", "sensor_msgs/msg/Image"}


@dataclass(frozen=True)
class WriterConfig:
    """Chunking of a log. Sizes in bytes of uncompressed message data."""

    image_chunk_bytes: int = 4 * 1024 * 1024
    other_chunk_bytes: int = 1024 * 1024
    max_chunk_span_ns: int = 2_000_000_000


def compression_for_schema(schema_name: str) -> CompressionType:
    """The chunk compression a topic with this schema gets (see module docstring)."""
    if schema_name in _IMAGE_SCHEMAS_NONE:
        return CompressionType.NONE
    if schema_name in _IMAGE_SCHEMAS_LZ4:
        return CompressionType.LZ4
    return CompressionType.ZSTD


@dataclass
class _Buffer:
    compression: CompressionType
    limit: int
    messages: list[tuple[int, int, bytes, int, int]] = field(default_factory=list)
    nbytes: int = 0
    t_min: int | None = None
    t_max: int | None = None


class LogWriter:
    """Write a vsplam log. Use as a context manager, or call :meth:`close`.

    Args:
        path: final output path (``.mcap``).
        overwrite: replace an existing file at ``path`` (default: refuse); a folder or an
            input is never replaced.
        metadata: extra metadata records {name: {key: value}} written at the start.
        config: chunking parameters.
        inputs: the files the writing command reads; ``path`` may not be one of them.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        overwrite: bool = False,
        metadata: dict[str, dict[str, str]] | None = None,
        config: WriterConfig | None = None,
        inputs: Iterable[str | Path] = (),
    ):
        self.path = check_output(path, overwrite, inputs=inputs)
        self.overwrite = overwrite
        self.config = config or WriterConfig()
        self.partial_path, self._file = _create_partial(self.path)
        self._mcap = Writer(self._file, chunk_size=2**62, enable_data_crcs=True)
        if not hasattr(self._mcap, "_Writer__compression"):  # pragma: no cover - mcap changed
            raise RuntimeError("installed mcap Writer does not allow per-chunk compression")
        self._mcap.start(profile=PROFILE, library=f"vsplam/{__version__}")
        self._schemas: dict[tuple[str, str, bytes], int] = {}
        self._channels: dict[str, tuple[int, str]] = {}
        self._buffers: dict[CompressionType, _Buffer] = {}
        self._topic_buffer: dict[str, _Buffer] = {}
        self._sequence = 0
        self.message_count = 0
        self._closed = False
        self.add_metadata(topics.METADATA_VSPLAM, {"version": __version__})
        for name, data in (metadata or {}).items():
            self.add_metadata(name, data)

    # ------------------------------------------------------------------ public
    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """A metadata record (string keys and values), written at once."""
        entries = {str(k): str(v) for k, v in data.items()}
        entries.pop(METADATA_CRC_KEY, None)
        entries[METADATA_CRC_KEY] = f"{metadata_crc(name, entries):08x}"
        self._mcap.add_metadata(name, entries)

    def write(self, topic: str, message: Any, log_time_ns: int, publish_time_ns: int | None = None):
        """Write a protobuf message (Foxglove or project schema) on ``topic``."""
        name = message.DESCRIPTOR.full_name
        channel_id = self._channels.get(topic, (None, None))[0]
        if channel_id is None:
            fds = build_file_descriptor_set(type(message)).SerializeToString()
            channel_id = self.register_channel(
                topic, name, SchemaEncoding.Protobuf, fds, MessageEncoding.Protobuf
            )
        elif self._channels[topic][1] != name:
            raise ValueError(f"topic {topic} has schema {self._channels[topic][1]}, not {name}")
        self.write_raw(topic, message.SerializeToString(), log_time_ns, publish_time_ns)

    def register_channel(
        self,
        topic: str,
        schema_name: str,
        schema_encoding: str,
        schema_data: bytes,
        message_encoding: str,
        channel_metadata: dict[str, str] | None = None,
    ) -> int:
        """Register a topic with an explicit schema (for passing foreign messages through)."""
        if topic in self._channels:
            raise ValueError(f"topic {topic} is already registered")
        key = (schema_name, schema_encoding, schema_data)
        schema_id = self._schemas.get(key)
        if schema_id is None:
            schema_id = self._mcap.register_schema(schema_name, schema_encoding, schema_data)
            self._schemas[key] = schema_id
        channel_id = self._mcap.register_channel(
            topic, message_encoding, schema_id, channel_metadata or {}
        )
        self._channels[topic] = (channel_id, schema_name)
        compression = compression_for_schema(schema_name)
        if compression not in self._buffers:
            limit = (
                self.config.other_chunk_bytes
                if compression is CompressionType.ZSTD
                else self.config.image_chunk_bytes
            )
            self._buffers[compression] = _Buffer(compression, limit)
        self._topic_buffer[topic] = self._buffers[compression]
        return channel_id

    def write_raw(
        self, topic: str, data: bytes, log_time_ns: int, publish_time_ns: int | None = None
    ) -> None:
        """Write serialized message bytes on a registered topic."""
        channel_id = self._channels[topic][0]
        log_time_ns = int(log_time_ns)
        publish = log_time_ns if publish_time_ns is None else int(publish_time_ns)
        buf = self._topic_buffer[topic]
        buf.messages.append((channel_id, log_time_ns, data, publish, self._sequence))
        self._sequence += 1
        self.message_count += 1
        buf.nbytes += len(data)
        buf.t_min = log_time_ns if buf.t_min is None else min(buf.t_min, log_time_ns)
        buf.t_max = log_time_ns if buf.t_max is None else max(buf.t_max, log_time_ns)
        if buf.nbytes >= buf.limit or buf.t_max - buf.t_min > self.config.max_chunk_span_ns:
            self._emit(buf)

    def flush(self) -> None:
        """Write every buffered message as chunks and flush the file."""
        for buf in self._buffers.values():
            self._emit(buf)
        self._file.flush()

    def close(self) -> Path:
        """Finish the log and move it to its final name. Returns the final path."""
        if self._closed:
            return self.path
        self._finish()
        return commit_file(self.partial_path, self.path, self.overwrite)

    def abort(self) -> Path | None:
        """Finish what was written as a valid log under the partial name and keep it; a log
        that holds no message yet is removed (nothing was done). Returns the kept path."""
        if not self._closed:
            self._finish()
        if self.message_count == 0:
            self.partial_path.unlink(missing_ok=True)
            return None
        log.warning("incomplete log kept at %s", self.partial_path)
        return self.partial_path

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    # ----------------------------------------------------------------- private
    def _emit(self, buf: _Buffer) -> None:
        if not buf.messages:
            return
        # The mcap Writer has one compression setting; switching it between chunks of a
        # single class is the supported way to get per-topic compression from it.
        self._mcap._Writer__compression = buf.compression  # type: ignore[attr-defined]
        for channel_id, t, data, publish, seq in buf.messages:
            self._mcap.add_message(channel_id, t, data, publish, seq)
        self._mcap.flush()
        buf.messages.clear()
        buf.nbytes = 0
        buf.t_min = buf.t_max = None

    def _finish(self) -> None:
        for buf in self._buffers.values():
            self._emit(buf)
        self._mcap.finish()
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        self._closed = True


def _create_partial(path: Path) -> tuple[Path, Any]:
    """Create ``<path>.<pid>.partial`` exclusively (``-1``, ``-2``, ... after the pid when a file
    of that name exists) and return its path and open binary file."""
    for k in range(1000):
        tag = str(os.getpid()) if k == 0 else f"{os.getpid()}-{k}"
        partial = path.with_name(f"{path.name}.{tag}{PARTIAL_SUFFIX}")
        try:
            return partial, open(partial, "xb")
        except FileExistsError:
            continue
        except OSError as exc:
            raise InputError(path, f"cannot write ({exc.strerror})") from None
    raise InputError(path, "cannot create a partial file: 1000 leftovers of this process id")

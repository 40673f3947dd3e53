"""Zero-copy decoding of MCAP chunk records for the read hot path.

The mcap library's ``breakup_chunk`` copies every message out of its chunk (through
BytesIO) and checks CRCs with zlib; for image logs that costs several times the price of
reading the bare image files. This module parses the same records (MCAP spec: Chunk op 0x06,
Message op 0x05) with ``struct`` on a memoryview, so message payloads are slices of the chunk
buffer, and checks CRC32 with ISA-L (``isal``, 10x zlib) when it is installed. Schema and
Channel records inside chunks are handed to the mcap library's own parsers. A test checks
that the result equals ``mcap.stream_reader.breakup_chunk`` on every chunk kind.
"""

from __future__ import annotations

import io
import json
import os
import struct
import zlib
from dataclasses import dataclass

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Schema

try:
    from isal.isal_zlib import crc32
except ImportError:  # pragma: no cover - isal is a dependency; zlib is the fallback
    crc32 = zlib.crc32

_HEADER = struct.Struct("<BQ")
CHUNK_FIXED = struct.Struct("<QQQII")  # start, end, uncompressed size, crc, compression len
COMPRESSIONS = ("", "zstd", "lz4")
"""The chunk compressions this reader decodes."""
_U64 = struct.Struct("<Q")
_MESSAGE_FIXED = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time


class ChunkError(ValueError):
    """A chunk whose bytes are not what was written (CRC, framing or decompression)."""


@dataclass(frozen=True, slots=True)
class RawMessage:
    """A message record; ``data`` is a memoryview into its chunk (valid while referenced)."""

    channel_id: int
    sequence: int
    log_time: int
    publish_time: int
    data: memoryview


MAX_CHUNK_ENV = "VSPLAM_MAX_CHUNK_MB"
"""Environment variable that sets the largest uncompressed chunk a reader accepts, in MiB."""
DEFAULT_MAX_CHUNK_MB = 512


def max_chunk_bytes() -> int:
    """The largest uncompressed chunk size accepted (``VSPLAM_MAX_CHUNK_MB``, default 512 MiB).

    A chunk declaring more is damage (or a log written with huge chunks: raise the limit).
    """
    text = os.environ.get(MAX_CHUNK_ENV, "")
    try:
        mb = float(text) if text else DEFAULT_MAX_CHUNK_MB
    except ValueError:
        mb = DEFAULT_MAX_CHUNK_MB
    if not mb > 0 or mb != mb:
        mb = DEFAULT_MAX_CHUNK_MB
    return int(min(mb, 2**40) * 2**20)


METADATA_CRC_KEY = "vsplam.crc32"
"""Metadata key holding the CRC32 (8 hex digits) of the record's name and other entries."""


def metadata_crc(name: str, entries: dict[str, str]) -> int:
    """CRC32 of a metadata record's name and entries (in key order), as vsplam writes and checks
    it; the entry holding the CRC itself is not part of it."""
    items = sorted((str(k), str(v)) for k, v in entries.items() if k != METADATA_CRC_KEY)
    return zlib.crc32(json.dumps([name, items], ensure_ascii=False).encode("utf-8"))


def _decompress(compression: str, payload: memoryview, size: int) -> memoryview:
    """Decompress a chunk's records; memory follows the real output, not the declared size."""
    if compression == "":
        return payload
    if compression == "zstd":
        import zstandard

        out = zstandard.ZstdDecompressor().decompressobj().decompress(payload)
        return memoryview(out)
    if compression == "lz4":
        import lz4.frame

        # lz4 expands at most 255-fold: a larger declared size is a damaged header
        if size > 256 * len(payload) + 1024:
            raise ChunkError(f"declares {size} bytes from {len(payload)} lz4 bytes")
        return memoryview(lz4.frame.decompress(payload))
    raise ChunkError(f"unsupported chunk compression {compression!r}")


def parse_chunk(
    record: bytes | memoryview, validate_crc: bool = True
) -> list[RawMessage | Schema | Channel]:
    """Records of one Chunk record (opcode, length and body, as stored in the file)."""
    buf = memoryview(record)
    try:
        opcode, length = _HEADER.unpack_from(buf, 0)
        if opcode != Opcode.CHUNK:
            raise ChunkError(f"expected a chunk record, found opcode {opcode:#x}")
        if 9 + length > len(buf):
            raise ChunkError("chunk record is cut short")
        _, _, size, expected_crc, clen = CHUNK_FIXED.unpack_from(buf, 9)
        p = 9 + CHUNK_FIXED.size
        compression = bytes(buf[p : p + clen]).decode("utf-8")
        p += clen
        (rlen,) = _U64.unpack_from(buf, p)
        p += 8
        if p + rlen != 9 + length:
            raise ChunkError(f"chunk length {length} does not match its records ({rlen} bytes)")
        limit = max_chunk_bytes()
        if size > limit:
            raise ChunkError(
                f"chunk declares {size} uncompressed bytes, over the limit of {limit >> 20} MiB "
                f"(set {MAX_CHUNK_ENV} to raise it)"
            )
        if compression == "" and size != rlen:
            raise ChunkError(f"uncompressed chunk declares {size} bytes but holds {rlen}")
        data = _decompress(compression, buf[p : p + rlen], size)
    except (struct.error, UnicodeDecodeError) as exc:
        raise ChunkError(f"malformed chunk header ({exc})") from None
    except ChunkError:
        raise
    except Exception as exc:  # zstd/lz4 errors on damaged payloads
        raise ChunkError(f"cannot decompress ({type(exc).__name__}: {exc})") from None
    if len(data) != size:
        raise ChunkError(f"chunk holds {len(data)} bytes, header says {size}")
    if validate_crc and expected_crc and crc32(data) != expected_crc:
        raise ChunkError(
            f"CRC mismatch (stored {expected_crc:#010x}, computed {crc32(data):#010x})"
        )
    out: list[RawMessage | Schema | Channel] = []
    q, n = 0, len(data)
    try:
        while q < n:
            op, ln = _HEADER.unpack_from(data, q)
            body = data[q + 9 : q + 9 + ln]
            if len(body) != ln:
                raise ChunkError("a record inside the chunk is cut short")
            if op == Opcode.MESSAGE:
                cid, seq, lt, pt = _MESSAGE_FIXED.unpack_from(body, 0)
                out.append(RawMessage(cid, seq, lt, pt, body[_MESSAGE_FIXED.size :]))
            elif op == Opcode.SCHEMA:
                out.append(Schema.read(ReadDataStream(io.BytesIO(body))))
            elif op == Opcode.CHANNEL:
                out.append(Channel.read(ReadDataStream(io.BytesIO(body))))
            q += 9 + ln
    except struct.error as exc:
        raise ChunkError(f"malformed record inside the chunk ({exc})") from None
    return out


def parse_message_record(record: bytes | memoryview) -> RawMessage:
    """A top-level (unchunked) Message record, as stored in the file."""
    buf = memoryview(record)
    _, length = _HEADER.unpack_from(buf, 0)
    cid, seq, lt, pt = _MESSAGE_FIXED.unpack_from(buf, 9)
    return RawMessage(cid, seq, lt, pt, buf[9 + _MESSAGE_FIXED.size : 9 + length])

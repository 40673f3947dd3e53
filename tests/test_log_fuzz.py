"""Property-based fuzz of the log reader: random byte edits of a small valid log.

For any edit (bit flips, overwrites, truncation, insertion, deletion, and edits of the 8-byte
record lengths and of a chunk's uncompressed size, compression-name length and records length,
set to huge, zero or off-by-a-little values) ``LogReader`` and ``log_info`` either raise a
:class:`VsplamError` or return; every message they yield is byte-identical to a message of
the original log (same topic, log time, publish time and data), so damage never produces
altered data, and ``log_info`` counts no more messages on a topic than the original has; and
the traced Python memory peak stays below 50 x the file size + 20 MB.
"""

from __future__ import annotations

import atexit
import shutil
import struct
import tempfile
import tracemalloc
import warnings
from functools import cache
from pathlib import Path

import cv2
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vsplam.datasets.camera import CameraModel
from vsplam.datasets.errors import VsplamError
from vsplam.datasets.log import messages, schemas, topics
from vsplam.datasets.log.info import log_info
from vsplam.datasets.log.reader import LogReader
from vsplam.datasets.log.writer import LogWriter, WriterConfig

MAGIC = b"\x89MCAP0\r\n"
CHUNK = 0x06
MEMORY_FACTOR = 50
MEMORY_EXTRA = 20 << 20
HUGE = (2**64 - 1, 2**63 - 1, 2**63, 2**40, 2**32 - 1, 2**32, 2**31)


@cache
def original() -> tuple[bytes, frozenset, tuple[tuple[str, int], ...], Path]:
    """A small log (JPEG images in uncompressed chunks, raw images in lz4 chunks, poses and
    statistics in zstd chunks, several chunks of each), the set of its messages, the
    length fields a targeted edit changes (name, byte offset), and the path each edited
    copy is written to."""
    folder = Path(tempfile.mkdtemp(prefix="vsplam-fuzz-"))
    atexit.register(shutil.rmtree, folder, ignore_errors=True)
    path = folder / "small.mcap"
    rng = np.random.default_rng(3)
    cam = CameraModel(32, 24, 30.0, 30.0, 15.5, 11.5)
    config = WriterConfig(image_chunk_bytes=1500, other_chunk_bytes=600)
    with LogWriter(path, config=config, metadata={"fuzz": {"k": "v"}}) as w:
        w.write(topics.CALIBRATION, messages.calibration_msg(cam), 0)
        for i in range(8):
            t = i * 33_333_333
            img = (rng.random((24, 32)) * 255).astype(np.uint8)
            jpg = cv2.imencode(".jpg", img)[1].tobytes()
            w.write(topics.IMAGE, messages.compressed_image_msg(t, jpg, "jpeg"), t)
            w.write("/camera/raw", messages.raw_image_msg(t, img, "mono8"), t)
            T = np.eye(4)
            T[:3, 3] = [0.01 * i, 0.0, 0.002 * i]
            w.write(topics.GT_POSE, messages.pose_in_frame(t, T, topics.WORLD_FRAME), t)
            w.write(
                topics.SLAM_TRACKING,
                schemas.TrackingStats(timestamp_ns=t, attempted=100, found=i),
                t,
            )
    data = path.read_bytes()
    with LogReader(path) as r:
        msgs = frozenset(_key(m) for m in r.messages(decode=False))
    assert len(msgs) == 33
    return data, msgs, tuple(_length_fields(data)), folder / "case.mcap"


def _key(m) -> tuple[str, int, int, bytes]:
    return (m.topic, m.log_time_ns, m.publish_time_ns, bytes(m.data))


def _length_fields(data: bytes) -> list[tuple[str, int]]:
    """Byte offsets of every record's 8-byte length, and of each chunk's uncompressed size,
    compression-name length (4 bytes) and records length."""
    out, pos = [], len(MAGIC)
    while pos + 9 <= len(data):
        opcode, length = struct.unpack_from("<BQ", data, pos)
        out.append(("record_length", pos + 1))
        if opcode == CHUNK:
            body = pos + 9
            out.append(("uncompressed_size", body + 16))
            out.append(("compression_length", body + 28))
            (clen,) = struct.unpack_from("<I", data, body + 28)
            out.append(("records_length", body + 32 + clen))
        if opcode == 0x02:  # footer
            break
        pos += 9 + length
    assert sum(name == "uncompressed_size" for name, _ in out) >= 4
    return out


def check(data: bytes) -> None:
    """Read ``data`` as a log every way the tools do; the properties of the module docstring."""
    _, originals, _, path = original()
    counts: dict[str, int] = {}
    for topic, *_ in originals:
        counts[topic] = counts.get(topic, 0) + 1
    path.write_bytes(data)
    tracemalloc.start()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for kwargs in ({}, {"skip_corrupt": True}):
                try:
                    with LogReader(path, **kwargs) as r:
                        for m in r.messages(decode=not kwargs):
                            assert _key(m) in originals, (
                                f"altered message on {m.topic} at {m.log_time_ns}"
                            )
                        r.verify()
                except VsplamError:
                    pass
            try:
                info = log_info(path)
            except VsplamError:
                info = None
            for t in info.topics if info else ():
                assert t.count <= counts.get(t.topic, 0), f"log_info counts {t.count} on {t.topic}"
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    limit = MEMORY_FACTOR * len(data) + MEMORY_EXTRA
    assert peak < limit, f"peak {peak} bytes traced, limit {limit}"


@st.composite
def positions(draw, n: int) -> int:
    """A byte offset below ``n``: anywhere, or within 40 bytes after a record's start (its
    opcode, length and first fields)."""
    starts = [offset - 1 for name, offset in original()[2] if name == "record_length"]
    near = st.tuples(st.sampled_from(starts), st.integers(0, 40)).map(sum)
    anywhere = st.randoms(use_true_random=False).map(lambda r: r.randrange(n))
    return min(draw(st.one_of(anywhere, near)), n - 1)


Edit = tuple[str, int, object]  # (kind, byte offset, bit / bytes / count / value)


def apply(data: bytes, edits: list[Edit]) -> bytes:
    """The bytes after the edits, in order."""
    buf = bytearray(data)
    for kind, pos, arg in edits:
        if kind == "flip":
            buf[pos] ^= 1 << arg
        elif kind == "overwrite":
            buf[pos : pos + len(arg)] = arg
        elif kind == "truncate":
            del buf[pos:]
        elif kind == "insert":
            buf[pos:pos] = arg
        elif kind == "delete":
            del buf[pos : pos + arg]
        else:  # "u64" / "u32": a little-endian length field set to a value
            width = 8 if kind == "u64" else 4
            struct.pack_into("<Q" if width == 8 else "<I", buf, pos, arg % (1 << (8 * width)))
    return bytes(buf)


@st.composite
def edits(draw) -> list[Edit]:
    """1 to 4 random edits of the original bytes."""
    data = original()[0]
    out: list[Edit] = []
    for _ in range(draw(st.integers(1, 4))):
        if not data:
            break
        kind = draw(st.sampled_from(("flip", "overwrite", "truncate", "insert", "delete")))
        pos = draw(positions(len(data)))
        arg = {
            "flip": lambda: draw(st.integers(0, 7)),
            "overwrite": lambda: draw(st.binary(min_size=1, max_size=16)),
            "truncate": lambda: None,
            "insert": lambda: draw(st.binary(min_size=1, max_size=16)),
            "delete": lambda: draw(st.integers(1, 64)),
        }[kind]()
        out.append((kind, pos, arg))
        data = apply(data, [(kind, pos, arg)])
    return out


@st.composite
def length_edits(draw) -> list[Edit]:
    """1 or 2 length fields (a record's length, a chunk's uncompressed size, compression-name
    length or records length) set to a huge value, zero, the old value plus or minus a
    little, or anything."""
    data, _, fields, _ = original()
    out: list[Edit] = []
    for _ in range(draw(st.integers(1, 2))):
        name, offset = draw(st.sampled_from(fields))
        kind = "u32" if name == "compression_length" else "u64"
        (old,) = struct.unpack_from("<I" if kind == "u32" else "<Q", data, offset)
        value = draw(
            st.one_of(
                st.sampled_from(HUGE),
                st.just(0),
                st.integers(-64, 64).map(lambda d, old=old: old + d),
                st.integers(0, 2**64 - 1),
            )
        )
        out.append((kind, offset, value))
    return out


SETTINGS = settings(
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)


def test_the_original_reads_whole() -> None:
    data, msgs, _, _ = original()
    check(data)
    assert len(msgs) == 33


@settings(SETTINGS, max_examples=150)
@given(edits())
def test_random_edits_never_alter_data(edits: list[Edit]) -> None:
    check(apply(original()[0], edits))


@settings(SETTINGS, max_examples=150)
@given(length_edits())
def test_huge_lengths_stay_bounded(edits: list[Edit]) -> None:
    check(apply(original()[0], edits))

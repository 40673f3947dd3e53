"""Damaged logs: truncation, flipped bytes, and salvage with recover."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from conftest import write_demo_log
from vsplam.datasets.errors import LogCorruptError, LogError, VsplamError
from vsplam.datasets.log.chunks import parse_chunk
from vsplam.datasets.log.reader import LogDamageWarning, LogReader
from vsplam.datasets.log.recover import recover_log


@pytest.fixture(scope="module")
def log_file(tmp_path_factory) -> tuple[Path, bytes, list, list]:
    path = tmp_path_factory.mktemp("damage") / "log.mcap"
    write_demo_log(path, n=50)
    data = path.read_bytes()
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    chunks = []  # (start, end, [(log_time, payload bytes)])
    for ci in summary.chunk_indexes:
        rec = data[ci.chunk_start_offset : ci.chunk_start_offset + ci.chunk_length]
        msgs = [(m.log_time, bytes(m.data)) for m in parse_chunk(rec) if hasattr(m, "log_time")]
        chunks.append(
            (ci.chunk_start_offset, ci.chunk_start_offset + ci.chunk_length, msgs, ci.compression)
        )
    with LogReader(path) as r:
        everything = [(m.log_time_ns, bytes(m.data)) for m in r.messages(decode=False)]
    return path, data, chunks, everything


def _open_quietly(path: Path, **kw) -> LogReader:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", LogDamageWarning)
        return LogReader(path, **kw)


def test_truncation_at_ten_offsets_recovers_every_complete_chunk(log_file, tmp_path: Path) -> None:
    _path, data, chunks, _ = log_file
    first_chunk = chunks[0][0]
    summary_start = max(end for _, end, _, _ in chunks)
    cuts = sorted(
        {
            first_chunk - 3,  # inside the metadata, before any chunk
            first_chunk + 5,  # inside the first chunk's header
            chunks[2][1],  # exactly at a chunk boundary
            chunks[2][1] + 1,
            *np.linspace(first_chunk + 100, summary_start - 10, 5).astype(int).tolist(),
            len(data) - 20,  # inside the summary: every chunk is complete
        }
    )
    assert len(cuts) == 10
    for cut in cuts:
        bad = tmp_path / f"cut{cut}.mcap"
        bad.write_bytes(data[:cut])
        expected = sorted(m for start, end, msgs, _ in chunks if end <= cut for m in msgs)
        with pytest.warns(LogDamageWarning) as rec:
            reader = LogReader(bad)
        text = str(rec[0].message)
        assert f"recovered {len(expected)} messages" in text, (cut, text)
        first_damage = min(d.offset for d in reader.damage)
        assert f"damage starts at byte {first_damage}" in text
        assert first_damage <= cut
        got = [(m.log_time_ns, bytes(m.data)) for m in reader.messages(decode=False)]
        assert sorted(got) == expected, cut
        reader.close()
        assert bad.read_bytes() == data[:cut], "reading must never modify the input"


def test_flipped_byte_in_a_chunk_is_reported_never_decoded(log_file, tmp_path: Path) -> None:
    _path, data, chunks, _ = log_file
    for start, end, _msgs, compression in chunks[:6]:
        bad = tmp_path / "flip.mcap"
        buf = bytearray(data)
        buf[(start + end) // 2] ^= 0x01
        bad.write_bytes(bytes(buf))
        with LogReader(bad) as r, pytest.raises(LogCorruptError) as info:
            list(r.messages())
        assert str(bad) in str(info.value) and f"byte {start}" in str(info.value), compression
        assert info.value.offset == start


@pytest.mark.parametrize("seed", range(3))
def test_any_flipped_byte_is_detected(log_file, tmp_path: Path, seed: int) -> None:
    """Flip bytes all over the file (header, chunks, indexes, summary, footer): every one is
    reported, either when the file is opened or by verify()."""
    _path, data, _, everything = log_file
    rng = np.random.default_rng(seed)
    positions = rng.integers(0, len(data), 40).tolist() + [
        len(data) - 1 - k for k in range(0, 40, 4)
    ]
    for pos in positions:
        buf = bytearray(data)
        buf[pos] ^= 1 << int(rng.integers(8))
        bad = tmp_path / "flip.mcap"
        bad.write_bytes(bytes(buf))
        try:
            reader = _open_quietly(bad, skip_corrupt=True)
        except LogError:
            continue  # detected at open (e.g. the magic bytes)
        with reader:
            damage = reader.verify()
            assert damage, f"flip at byte {pos} was not detected"
            got = [(m.log_time_ns, bytes(m.data)) for m in reader.messages(decode=False)]
        assert set(got) <= set(everything), f"flip at byte {pos} produced altered messages"


def test_recover_truncated_log(log_file, tmp_path: Path) -> None:
    _path, data, chunks, _ = log_file
    cut = (chunks[-4][1] + chunks[-3][1]) // 2
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(data[:cut])
    out = tmp_path / "good.mcap"
    report = recover_log(bad, out)
    expected = sum(len(msgs) for _, end, msgs, _ in chunks if end <= cut)
    assert report.messages == expected and report.damage
    with LogReader(out) as r:
        assert r.indexed and r.verify() == []
        assert len(list(r.messages())) == expected
        assert "vsplam.recovered" in r.metadata
        assert r.topics().keys() >= {"/camera/image", "/groundtruth/pose"}


def test_recover_skips_a_corrupt_chunk(log_file, tmp_path: Path) -> None:
    _path, data, chunks, everything = log_file
    start, end, msgs, _ = chunks[1]
    buf = bytearray(data)
    buf[end - 10] ^= 0xFF
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(buf))
    report = recover_log(bad, tmp_path / "good.mcap")
    assert report.messages == len(everything) - len(msgs)
    assert any(d.kind == "corrupt" and d.offset == start for d in report.damage)


def test_recover_refuses_to_overwrite_its_input(log_file) -> None:
    path, *_ = log_file
    with pytest.raises(VsplamError, match="differ"):
        recover_log(path, path)

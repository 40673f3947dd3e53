"""Outputs that cannot clobber: unique partial files, inputs never written, overwrite rules,
folder outputs cleared only of what vsplam wrote, metadata CRCs, recovery after damaged
framing, and bounded memory on a lying chunk header."""

from __future__ import annotations

import hashlib
import json
import struct
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from conftest import write_demo_log
from vsplam.datasets.errors import InputError, LogCorruptError, OutputExistsError
from vsplam.datasets.fileio import MARKER, atomic_path, check_output
from vsplam.datasets.log import messages, topics
from vsplam.datasets.log.chunks import parse_chunk
from vsplam.datasets.log.reader import LogDamageWarning, LogReader
from vsplam.datasets.log.writer import LogWriter
from vsplam.tools.cli import main


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def killed_partial(path: Path, n: int = 300) -> Path:
    """A writer's partial file as a hard kill leaves it (chunks flushed, no summary)."""
    w = LogWriter(path)
    for i in range(n):
        t = i * 10**8
        w.write(topics.GT_POSE, messages.pose_in_frame(t, np.eye(4), "world"), t)
    w._file.flush()
    return w.partial_path


def chunk_offsets(path: Path) -> list[tuple[int, int]]:
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    return sorted((c.chunk_start_offset, c.chunk_length) for c in summary.chunk_indexes)


def without_summary(data: bytes, path: Path) -> bytes:
    """The data section alone, as a recorder killed before its summary leaves it."""
    end = max(o + n for o, n in chunk_offsets(path))
    return data[:end]


# ---------------------------------------------------------------- the three high defects
@pytest.mark.parametrize("name", ["k.mcap.partial", "k.mcap.123.partial"])
def test_recover_a_partial_onto_its_final_name_loses_nothing(tmp_path: Path, capsys, name) -> None:
    """`vsplam recover X.mcap.partial -o X.mcap` after a kill: the input is untouched."""
    src = killed_partial(tmp_path / "first.mcap")
    partial = tmp_path / name
    src.rename(partial)
    before = sha(partial)
    code, _, err = run(capsys, "recover", str(partial), "-o", str(tmp_path / "k.mcap"))
    assert code == 1 and "messages kept" in err, err  # the cut tail is damage skipped
    assert sha(partial) == before
    with LogReader(tmp_path / "k.mcap") as r:
        assert r.indexed and len(list(r.messages())) > 0 and not r.verify()


def test_run_reads_a_partial_without_writing_it(tmp_path: Path, capsys) -> None:
    write_demo_log(tmp_path / "x.mcap", n=4)
    partial = tmp_path / "x.mcap.partial"
    (tmp_path / "x.mcap").rename(partial)
    before = sha(partial)
    code, _, err = run(
        capsys, "run", str(partial), "-o", str(tmp_path / "x.mcap"), "--no-ba", "--max-frames", "2"
    )
    assert code == 0, err
    assert sha(partial) == before


def test_experiment_overwrite_never_clears_a_folder_vsplam_did_not_write(
    tmp_path: Path, capsys
) -> None:
    p = tmp_path / "p"
    (p / "sub").mkdir(parents=True)
    (p / "important.txt").write_text("keep")
    (p / "config.yaml").write_text("model: x")
    code, _, err = run(
        capsys,
        "experiment",
        "table1",
        "--worlds",
        "1",
        "-o",
        str(p),
        "--overwrite",
        "--scheduler",
        "tcp://127.0.0.1:1",
    )
    assert code == 2 and err.count("\n") == 1
    assert (p / "important.txt").read_text() == "keep" and (p / "sub").is_dir()
    assert (p / "config.yaml").read_text() == "model: x"


def test_experiment_overwrite_removes_only_what_it_wrote(tmp_path: Path) -> None:
    from vsplam.tools.experiment import ExperimentConfig, _check_out

    out = tmp_path / "exp"
    config = ExperimentConfig(worlds=2, seed=0)
    _check_out(out, config, overwrite=False, resume=False)
    (out / "world_000").mkdir()
    (out / "world_000" / "result.json").write_text("{}")
    (out / "notes.txt").write_text("mine")
    with pytest.raises(OutputExistsError):
        _check_out(out, config, overwrite=False, resume=False)
    _check_out(out, config, overwrite=True, resume=False)
    assert (out / "notes.txt").read_text() == "mine"
    assert not (out / "world_000").exists() and (out / "config.yaml").is_file()
    assert "world_001" in json.loads((out / MARKER).read_text())["entries"]


def test_a_leftover_partial_is_never_overwritten(tmp_path: Path) -> None:
    leftover = tmp_path / "x.mcap.partial"
    leftover.write_bytes(b"what a crash left")
    for pid_name in (tmp_path / "x.mcap").parent.glob("*"):
        assert pid_name == leftover
    with pytest.raises(RuntimeError), LogWriter(tmp_path / "x.mcap") as w:
        raise RuntimeError("fails at once")
    assert leftover.read_bytes() == b"what a crash left"
    assert w.partial_path != leftover
    # even a leftover with this process's own partial name survives
    own = w.partial_path
    own.write_bytes(b"older")
    with LogWriter(tmp_path / "x.mcap") as w2:
        w2.write(topics.GT_POSE, messages.pose_in_frame(0, np.eye(4), "world"), 0)
    assert own.read_bytes() == b"older" and (tmp_path / "x.mcap").is_file()


# ----------------------------------------------------------------------------- medium
def test_two_writers_of_one_output_do_not_share_a_partial(tmp_path: Path) -> None:
    out = tmp_path / "same.mcap"
    a, b = LogWriter(out), LogWriter(out)
    assert a.partial_path != b.partial_path
    for i in range(200):
        t = i * 10**7
        a.write(topics.GT_POSE, messages.pose_in_frame(t, np.eye(4), "world"), t)
        b.write(topics.GT_POSE, messages.pose_in_frame(t, 2 * np.eye(4), "world"), t)
    a.close()
    with pytest.raises(InputError, match="appeared while writing"):
        b.close()
    assert b.partial_path.is_file()  # the loser keeps its work
    with LogReader(out) as r:
        assert not r.verify() and len(list(r.messages())) == 200


def _flip_metadata_value(data: bytes, needle: bytes) -> bytes:
    k = data.index(needle)
    return data[:k] + bytes([data[k] ^ 0x01]) + data[k + 1 :]


def test_altered_metadata_is_detected(tmp_path: Path, capsys) -> None:
    path = tmp_path / "m.mcap"
    with LogWriter(path, metadata={"vsplam.depth": {"scale_m": "0.001"}}) as w:
        w.write(topics.GT_POSE, messages.pose_in_frame(0, np.eye(4), "world"), 0)
    with LogReader(path) as r:
        assert r.metadata["vsplam.depth"] == {"scale_m": "0.001"}  # the CRC key is not shown
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(_flip_metadata_value(path.read_bytes(), b"0.001"))
    with pytest.raises(LogCorruptError, match=r"vsplam\.depth"):
        LogReader(bad)
    with LogReader(bad, skip_corrupt=True) as r:
        assert "vsplam.depth" not in r.metadata
        assert [d.kind for d in r.damage] == ["metadata"]
    code, text, _ = run(capsys, "recover", str(bad), "-o", str(tmp_path / "r.mcap"))
    assert code == 1 and "metadata" in text
    with LogReader(tmp_path / "r.mcap") as r:
        assert "vsplam.depth" not in r.metadata
    code, text, _ = run(capsys, "info", str(bad))
    assert code == 1 and "metadata" in text


@pytest.mark.parametrize("byte", [1, 2, 5])
def test_recovery_without_a_summary_resynchronises_after_a_damaged_length(
    tmp_path: Path, capsys, byte: int
) -> None:
    """One flipped bit in chunk 1's length: every other chunk is recovered."""
    path = tmp_path / "d.mcap"
    write_demo_log(path, n=40)
    with LogReader(path) as r:
        everything = [(m.topic, m.log_time_ns, bytes(m.data)) for m in r.messages(decode=False)]
    chunks = chunk_offsets(path)
    assert len(chunks) >= 5
    data = bytearray(without_summary(path.read_bytes(), path))
    first, first_len = chunks[1]  # chunk 1's length: flip a high bit
    data[first + 1 + byte] ^= 0x10
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", LogDamageWarning)
        with LogReader(bad, skip_corrupt=True) as r:
            got = [(m.topic, m.log_time_ns, bytes(m.data)) for m in r.messages(decode=False)]
            kinds = [d.kind for d in r.damage]
    assert "skipped" in kinds
    raw = path.read_bytes()
    in_chunk_1 = {
        (m.log_time, bytes(m.data))
        for m in parse_chunk(raw[first : first + first_len])
        if hasattr(m, "log_time")
    }
    kept = {(t, d) for _, t, d in everything} - in_chunk_1
    assert {(t, d) for _, t, d in got} == kept  # every other chunk, nothing altered
    assert len(got) == len(everything) - len(in_chunk_1)
    code, text, err = run(capsys, "recover", str(bad), "-o", str(tmp_path / "r.mcap"))
    assert code == 1 and "skipped" in text and f"{len(got)} messages kept" in err


def test_a_chunk_declaring_3_gib_is_damage_and_memory_stays_small(tmp_path: Path) -> None:
    path = tmp_path / "d.mcap"
    write_demo_log(path, n=20)
    data = bytearray(path.read_bytes())
    offsets = chunk_offsets(path)
    for off, _ in offsets:  # every chunk's uncompressed size field
        struct.pack_into("<Q", data, off + 9 + 16, 3 * 2**30)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    if not Path("/proc/self/status").is_file():
        pytest.skip("peak memory is read from /proc/self/status (Linux)")
    # VmHWM is the peak resident size of this program (ru_maxrss would include the memory
    # of the forked test process before exec)
    code = (
        "import re, sys\n"
        "from vsplam.tools.cli import main\n"
        "c = main(['info', sys.argv[1]])\n"
        "hwm = re.search(r'VmHWM:\\s+(\\d+)', open('/proc/self/status').read()).group(1)\n"
        "print('RSS', hwm, file=sys.stderr)\n"
        "sys.exit(c)\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code, str(bad)], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 1, proc.stderr
    assert "over the limit" in proc.stdout and "VSPLAM_MAX_CHUNK_MB" in proc.stdout
    rss_kb = int(proc.stderr.split("RSS ")[-1].split()[0])
    assert rss_kb < 200 * 1024, rss_kb
    assert "Traceback" not in proc.stderr


# -------------------------------------------------------------------- overwrite rules
def test_overwrite_replaces_a_file_never_a_folder(tmp_path: Path, capsys) -> None:
    log = tmp_path / "d.mcap"
    write_demo_log(log, n=5)
    folder = tmp_path / "out"
    folder.mkdir()
    (folder / "keep.txt").write_text("keep")
    code, _, err = run(
        capsys, "export", str(log), "--format", "tum", "-o", str(folder), "--overwrite"
    )
    assert code == 2 and "folder" in err and (folder / "keep.txt").read_text() == "keep"


@pytest.mark.parametrize("command", [["export", "--format", "tum"], ["sheet"], ["recover"]])
def test_output_equal_to_the_input_is_refused(tmp_path: Path, capsys, command) -> None:
    log = tmp_path / "d.mcap"
    write_demo_log(log, n=5)
    before = sha(log)
    name, *rest = command
    code, _, err = run(capsys, name, str(log), *rest, "-o", str(log), "--overwrite")
    assert code == 2 and "input" in err and sha(log) == before


def test_folder_output_keeps_files_vsplam_did_not_write(tmp_path: Path) -> None:
    out = tmp_path / "report"
    with atomic_path(out, folder=True) as tmp:
        (tmp / "metrics.json").write_text("1")
    assert json.loads((out / MARKER).read_text())["entries"] == ["metrics.json"]
    (out / "mine.txt").write_text("mine")
    with pytest.raises(OutputExistsError):
        check_output(out, overwrite=False, folder=True)
    with atomic_path(out, overwrite=True, folder=True) as tmp:
        (tmp / "metrics.json").write_text("2")
        (tmp / "plot.png").write_text("p")
    assert (out / "mine.txt").read_text() == "mine" and (out / "metrics.json").read_text() == "2"
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "x.txt").write_text("x")
    with pytest.raises(InputError, match="only a folder vsplam wrote"):
        check_output(foreign, overwrite=True, folder=True)


def test_eval_overwrite_refuses_a_foreign_folder(tmp_path: Path, capsys) -> None:
    log = tmp_path / "d.mcap"
    write_demo_log(log, n=5)
    folder = tmp_path / "rep"
    folder.mkdir()
    (folder / "thesis.tex").write_text("years of work")
    code, _, err = run(capsys, "eval", str(log), "--gt", str(log), "-o", str(folder), "--overwrite")
    assert (
        code == 2
        and "vsplam wrote" in err
        and (folder / "thesis.tex").read_text() == "years of work"
    )


def test_recover_of_nothing_readable_is_an_error_and_writes_nothing(tmp_path: Path, capsys) -> None:
    path = tmp_path / "d.mcap"
    write_demo_log(path, n=5)
    data = bytearray(path.read_bytes())
    for off, length in chunk_offsets(path):  # damage every chunk's payload
        data[off + length - 20] ^= 0xFF
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    code, _, err = run(capsys, "recover", str(bad), "-o", str(tmp_path / "r.mcap"))
    assert code == 2 and "nothing to recover" in err and err.count("\n") == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.mcap", "d.mcap"]

"""Reading text inputs (calibrations, configs, trajectories, lists) with one-line errors."""

from __future__ import annotations

from pathlib import Path

from vsplam.datasets.errors import InputError


def read_text(path: str | Path, what: str = "file", error: type[InputError] = InputError) -> str:
    """The UTF-8 text of ``path``. A file that cannot be read, or holds binary data (a NUL
    byte, or bytes that are not UTF-8), raises ``error`` naming the file and ``what`` it
    should have been."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except IsADirectoryError:
        raise error(path, f"{what} is a folder, not a file") from None
    except OSError as exc:
        raise error(path, f"cannot read {what} ({exc.strerror or exc})") from None
    nul = data.find(b"\0")
    if nul >= 0:
        raise error(path, f"{what} is binary, not text (NUL byte at offset {nul})")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise error(path, f"{what} is not a text file (byte {exc.start} is not UTF-8)") from None

"""Safe file output: unique temporary names, no-clobber commits, inputs never written.

The rules every vsplam output follows:

- An output is written under a temporary name unique to this writer, created exclusively
  next to the final path, so it never opens an existing file, however that file is named.
- The temporary output becomes the final one by a rename on success. Without ``overwrite`` the
  commit is a hard link that fails if the final name exists by then (two writers of the same
  output: one wins, the other gets :class:`OutputExistsError` and loses nothing).
- ``overwrite`` replaces a file with a file. It never replaces a folder with a file, never
  replaces an input of the same command, and replaces a folder output only when it is one
  vsplam wrote: such a folder holds the marker file :data:`MARKER`, which lists the entries vsplam
  wrote there; those, and only those, are removed.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

from vsplam.datasets.errors import InputError, OutputExistsError

MARKER = ".vsplam-output"
"""Name of the manifest vsplam writes into every folder output it creates."""

PathLike = str | Path


def _same_file(a: Path, b: Path) -> bool:
    try:
        if a.exists() and b.exists():
            return os.path.samefile(a, b)
    except OSError:
        pass
    return a.resolve() == b.resolve()


def refuse_input_as_output(path: PathLike, inputs: Iterable[PathLike]) -> None:
    """Raise when ``path`` is (or is a hard link or symlink to) one of ``inputs``, or an input
    lies inside the folder ``path``."""
    path = Path(path)
    for src in inputs:
        src = Path(src)
        if _same_file(path, src):
            raise InputError(
                path, "the output must differ from the input it is made from; choose another -o"
            )
        if path.is_dir() and src.resolve().is_relative_to(path.resolve()):
            raise InputError(path, f"the output folder holds an input ({src}); choose another -o")


def _make_parent(path: Path) -> None:
    parent = path.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        raise InputError(path, "cannot write: a parent of the output is a file") from None
    except OSError as exc:
        raise InputError(path, f"cannot create the output's folder ({exc.strerror})") from None
    if not parent.is_dir():
        raise InputError(path, "cannot write: a parent of the output is a file")


def is_vsplam_folder(path: PathLike) -> bool:
    """Whether ``path`` is a folder that vsplam wrote (it holds the :data:`MARKER` manifest)."""
    return (Path(path) / MARKER).is_file()


def check_output(
    path: PathLike,
    overwrite: bool,
    *,
    inputs: Iterable[PathLike] = (),
    folder: bool = False,
) -> Path:
    """Check that ``path`` may be written as an output file (or a folder with ``folder``), and
    create its parent folder. Raises a one-line :class:`InputError` otherwise.

    A file output refuses an existing folder even with ``overwrite``; a folder output refuses an
    existing file, and with ``overwrite`` a non-empty folder without the vsplam marker.
    """
    path = Path(path)
    refuse_input_as_output(path, inputs)
    if folder:
        if path.exists() and not path.is_dir():
            raise InputError(path, "the output is a folder, and a file of this name exists")
        if path.is_dir() and any(path.iterdir()):
            if not overwrite:
                raise OutputExistsError(path)
            if not is_vsplam_folder(path):
                raise InputError(
                    path,
                    f"--overwrite replaces only a folder vsplam wrote (no {MARKER} here); "
                    "choose another -o",
                )
    else:
        if path.is_dir():
            raise InputError(
                path,
                "the output is a file, and a folder of this name exists; --overwrite "
                "replaces only a file",
            )
        if (path.exists() or path.is_symlink()) and not overwrite:
            raise OutputExistsError(path)
    _make_parent(path)
    return path


def reserve_temporary(path: PathLike, *, folder: bool = False, suffix: str = ".tmp") -> Path:
    """Create (exclusively) a new, empty file or folder next to ``path`` with a unique name
    starting with ``.<name>.`` and return it; nothing existing is ever opened."""
    path = Path(path)
    prefix = f".{path.name}."
    try:
        if folder:
            return Path(tempfile.mkdtemp(prefix=prefix, suffix=suffix, dir=path.parent))
        fd, name = tempfile.mkstemp(prefix=prefix, suffix=suffix, dir=path.parent)
    except OSError as exc:
        raise InputError(path, f"cannot write ({exc.strerror})") from None
    os.close(fd)
    return Path(name)


def commit_file(tmp: PathLike, path: PathLike, overwrite: bool) -> Path:
    """Move the finished temporary file ``tmp`` to ``path``.

    Without ``overwrite`` this never replaces an existing ``path`` (it is linked, then ``tmp``
    removed); with it, ``path`` is replaced atomically unless it is a folder.
    """
    tmp, path = Path(tmp), Path(path)
    if path.is_dir() and not path.is_symlink():
        raise InputError(
            path, f"a folder of this name appeared while writing; output kept at {tmp}"
        )
    if overwrite:
        os.replace(tmp, path)
        return path
    try:
        os.link(tmp, path)
    except FileExistsError:
        raise InputError(path, f"the output appeared while writing; kept at {tmp}") from None
    except OSError as exc:
        if exc.errno not in (errno.EPERM, errno.EXDEV, errno.ENOTSUP, errno.EMLINK):
            raise
        if path.exists():  # a filesystem without hard links: check, then rename
            raise InputError(path, f"the output appeared while writing; kept at {tmp}") from None
        os.replace(tmp, path)
        return path
    tmp.unlink()
    return path


def _read_manifest(folder: Path) -> list[str]:
    try:
        data = json.loads((folder / MARKER).read_text(encoding="utf-8"))
        entries = data["entries"]
    except (OSError, ValueError, KeyError, TypeError):
        raise InputError(folder, f"unreadable {MARKER}; remove the folder by hand") from None
    return [
        e for e in entries if isinstance(e, str) and e and "/" not in e and e not in ("..", ".")
    ]


def write_manifest(folder: PathLike, entries: Iterable[str], command: str = "vsplam") -> None:
    """Write (atomically) the marker of a vsplam folder output listing ``entries``, the names
    (directly inside ``folder``) that vsplam wrote there."""
    folder = Path(folder)
    names = sorted({e for e in entries if e != MARKER})
    text = json.dumps({"written_by": command, "entries": names}, indent=1) + "\n"
    tmp = reserve_temporary(folder / MARKER)
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, folder / MARKER)


def add_to_manifest(folder: PathLike, *entries: str) -> None:
    """Add names to the manifest of the vsplam folder output ``folder``."""
    folder = Path(folder)
    known = _read_manifest(folder) if is_vsplam_folder(folder) else []
    if set(entries) - set(known):
        write_manifest(folder, [*known, *entries])


def clear_vsplam_folder(folder: PathLike) -> None:
    """Remove what vsplam wrote in ``folder`` (the manifest's entries and the manifest); any
    other file stays. Removes the folder too when nothing else is left."""
    folder = Path(folder)
    for name in _read_manifest(folder):
        entry = folder / name
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry)
        elif entry.exists() or entry.is_symlink():
            entry.unlink()
    (folder / MARKER).unlink(missing_ok=True)
    with contextlib.suppress(OSError):
        folder.rmdir()  # only succeeds when empty


def commit_folder(tmp: PathLike, path: PathLike, overwrite: bool, command: str = "vsplam") -> Path:
    """Move the finished temporary folder ``tmp`` to ``path``, writing its manifest.

    An existing vsplam folder at ``path`` loses only what vsplam wrote there (with
    ``overwrite``); other files in it stay, and the new entries join them.
    """
    tmp, path = Path(tmp), Path(path)
    write_manifest(tmp, (p.name for p in tmp.iterdir()), command)
    if path.is_dir() and any(path.iterdir()):
        if not overwrite:
            raise InputError(path, f"the output appeared while writing; kept at {tmp}")
        clear_vsplam_folder(path)
    if path.is_dir():
        clashes = [p.name for p in tmp.iterdir() if (path / p.name).exists()]
        if clashes:
            raise InputError(path, f"{clashes[0]} exists and is not vsplam's; kept at {tmp}")
        for entry in tmp.iterdir():
            os.replace(entry, path / entry.name)
        tmp.rmdir()
        return path
    os.rename(tmp, path)
    return path


@contextmanager
def atomic_path(
    path: PathLike,
    overwrite: bool = False,
    *,
    inputs: Iterable[PathLike] = (),
    folder: bool = False,
) -> Iterator[Path]:
    """Yield a new temporary file (or, with ``folder``, an empty folder) next to ``path``; on
    success it becomes ``path`` by the rules of this module.

    The yielded file exists and is empty (open it for writing, or hand its path to a writer that
    replaces it). On an exception the temporary output is removed and ``path`` stays as it was.
    """
    path = check_output(path, overwrite, inputs=inputs, folder=folder)
    tmp = reserve_temporary(path, folder=folder)
    try:
        yield tmp
    except BaseException:
        if tmp.is_dir():
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            tmp.unlink(missing_ok=True)
        raise
    if folder:
        commit_folder(tmp, path, overwrite)
    else:
        commit_file(tmp, path, overwrite)


def write_text_atomic(
    path: PathLike, text: str, overwrite: bool = False, *, inputs: Iterable[PathLike] = ()
) -> Path:
    """Write ``text`` (UTF-8) to the file ``path`` atomically."""
    with atomic_path(path, overwrite, inputs=inputs) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)

"""SIGTERM ends a ``vsplam`` command the way Ctrl-C (SIGINT) does.

While :func:`sigterm_as_interrupt` is active, SIGTERM raises :class:`Terminated` (a
``KeyboardInterrupt``) in the main thread, so every ``with`` block unwinds: log writers finish
their partial files as valid logs, temporary outputs are removed, and the CLI prints one line
and exits with 143 (128 + SIGTERM). A second SIGTERM during that clean-up kills the process at
once (the default action).

pycolmap installs glog's failure-signal handler when it is imported, which replaces any SIGTERM
handler with one that prints a native stack dump; an import hook puts vsplam's handler back
right after pycolmap (or any module of :data:`REINSTALL_AFTER`) is imported.
"""

from __future__ import annotations

import importlib.abc
import importlib.machinery
import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager

EXIT_TERMINATED = 128 + signal.SIGTERM
REINSTALL_AFTER = frozenset({"pycolmap"})
"""Top-level modules whose import replaces the SIGTERM handler."""

_active = False


class Terminated(KeyboardInterrupt):
    """The process received SIGTERM."""


def _on_sigterm(signum, frame) -> None:
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # a second SIGTERM ends the process
    raise Terminated()


def _install() -> None:
    if _active and threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _on_sigterm)


class _ReinstallAfterImport(importlib.abc.MetaPathFinder):
    """Finds modules of :data:`REINSTALL_AFTER` with the other finders and re-installs the
    SIGTERM handler once their module code has run."""

    def find_spec(self, name, path=None, target=None):
        if name not in REINSTALL_AFTER:
            return None
        spec = importlib.machinery.PathFinder.find_spec(name, path, target)
        if spec is None or spec.loader is None or not hasattr(spec.loader, "exec_module"):
            return spec
        exec_module = spec.loader.exec_module

        def exec_then_install(module) -> None:
            try:
                exec_module(module)
            finally:
                _install()

        spec.loader.exec_module = exec_then_install  # type: ignore[method-assign]
        return spec


_FINDER = _ReinstallAfterImport()


@contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Within the block, SIGTERM raises :class:`Terminated` in the main thread; the previous
    handler is restored afterwards. Outside the main thread this does nothing."""
    global _active
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.getsignal(signal.SIGTERM)
    if _FINDER not in sys.meta_path:
        sys.meta_path.insert(0, _FINDER)
    _active = True
    _install()
    try:
        yield
    finally:
        _active = False
        signal.signal(signal.SIGTERM, previous if previous is not None else signal.SIG_DFL)

"""The project's exception hierarchy.

Every error a user can cause (a bad file, a bad argument) is a :class:`VsplamError`; the CLI
turns it into a one-line message and exit code 2. Messages name the file and the problem.
"""

from __future__ import annotations

from pathlib import Path


class VsplamError(Exception):
    """Root of all vsplam errors that are the user's input, not a bug."""


class InputError(VsplamError):
    """An input file or folder is missing, unreadable or malformed.

    The message reads ``"<path>: <problem>"``.
    """

    def __init__(self, path: str | Path | None, problem: str):
        self.path = None if path is None else Path(path)
        self.problem = problem
        super().__init__(problem if path is None else f"{path}: {problem}")


class CalibrationError(InputError):
    """A calibration is missing or malformed."""


class LogError(InputError):
    """An MCAP log cannot be read as a vsplam log."""


class LogCorruptError(LogError):
    """A chunk or record failed its CRC or could not be decoded; carries the byte offset."""

    def __init__(self, path: str | Path, offset: int, problem: str):
        self.offset = offset
        super().__init__(path, f"corrupt data at byte {offset}: {problem}")


class OutputExistsError(InputError):
    """The output path exists and would be overwritten."""

    def __init__(self, path: str | Path):
        super().__init__(path, "output exists; remove it or pass --overwrite")


class PlanningError(VsplamError):
    """No admissible path exists for a query (an outcome of planning, not a bad input).

    The message reads ``"<source>: <problem>"`` when the map has a source file.
    """

    def __init__(self, problem: str, source: str | Path | None = None):
        self.problem = problem
        self.source = source
        super().__init__(problem if source is None else f"{source}: {problem}")

    def __reduce__(self):
        return (type(self), (self.problem, self.source))


class ConfigError(VsplamError):
    """A configuration is invalid (unknown key, wrong type, out of range)."""

"""Every ``vsplam`` command against a generated corpus of bad inputs.

The commands and their arguments come from the parser itself (``build_parser``): for each
subcommand (and each subcommand of a command that has them, e.g. ``bench io``), every
positional and option is classified by its ``dest``, ``type``, ``choices``
and ``required``, and cases are generated from that, so a new command or option is covered
without editing this file:

- a file argument (``type=Path``, or one of ``PATH_LIKE`` that takes a file name as a string):
  missing, empty, a directory, random bytes, garbage text, a truncated and a bit-flipped valid
  log; logs also get MCAP magic followed by random bytes, and the arguments in ``CONTENT``
  get bad calibrations, bad configs, or logs with NaN calibrations or NaN poses;
- an output (``OUTPUT_DESTS``): its parent is a file, it equals the input (with and without
  ``--overwrite``), it is an existing folder (holding a file) without ``--overwrite``;
- a number (``type=int``, ``float``, or a checker that turns "1" into a number): nan, inf, -1,
  0, 1e300, abc, except a value equal to the option's default or listed in ``VALID``;
- a comma-separated vector (a checker that turns "1,1,..." into numbers, or ``COMMA``): nan,
  inf, 1e300, abc and too few values;
- a choice: a value that is not one.

Each case starts from a base command line on a small valid corpus (``BASES``, or the
per-option base of ``BASE_FOR``, or a generic base for a command neither names) and changes
one argument. Per case: the exit code is 2 and stderr holds exactly one non-empty line that
is not a warning, starting with ``vsplam: `` (lines starting ``vsplam: warning:``, in any
case, may precede it); no traceback; every file that existed before the case has the same
sha256 after it; no ``*.partial`` or ``*.tmp*`` file is left in the case's folder. The
expectations that differ from "error" are in ``EXPECT`` with their reasons.

Cases run in-process (``main(argv)`` with stdout and stderr redirected, in the case's own
folder, under a timer and an address-space limit), except that a long-job command (``bench``,
``demo``, ``experiment``) whose command line the parser accepts runs in a subprocess with a
timeout, so that a junk value the command accepts shows up as a timeout instead of a run.
A sample of the in-process cases also runs in real subprocesses (ids ``subprocess-...``) to
check real stderr for tracebacks. Subprocesses run in a background pool while the in-process
cases run.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import hashlib
import io
import os
import random
import resource
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import traceback
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from vsplam.tools.cli import build_parser, main

# ------------------------------------------------------------------------------ the table
MIN_CASES_PER_COMMAND = 3
MIN_CASES = 300
IN_PROCESS_TIMEOUT_S = 20.0
SUBPROCESS_TIMEOUT_S = (
    30.0  # a fresh interpreter importing pycolmap and gtsam on a loaded 2-core machine
)
RUNS_TIMEOUT_S = 8.0  # a long job given a valid input: long enough to have started its work
LONG_JOBS = {"bench", "demo", "experiment", "splam"}  # never run in-process once parsed
MEMORY_HEADROOM = 4 << 30  # bytes of address space an in-process case may add
SUBPROCESS_MEMORY = 8 << 30  # address-space limit of a subprocess
SUBPROCESS_SAMPLE = 20

OUTPUT_DESTS = {"output", "plots", "save_world"}
PATH_LIKE = {  # string arguments that name a file (suffix of the bad file)
    ("plan", "map"): ".mcap",
    ("sim", "world"): ".yaml",
    ("splam", "world"): ".yaml",
    ("splam", "config"): ".yaml",
    ("sim", "trajectory"): ".txt",
    ("plan", "config"): ".yaml",
    ("experiment", "config"): ".yaml",
    ("bench run", "config"): ".yaml",
}
COMMA = {  # comma-separated numbers given as plain strings: how many
    ("convert", "intrinsics"): 4,
    ("gtcheck", "depth_offset"): 3,
    ("plan", "start"): 3,
    ("plan", "goal"): 3,
    ("splam", "start"): 3,
    ("splam", "goal"): 3,
    ("sim", "center"): 2,
}
VALID = {  # numeric values that are valid input for an option (so not generated)
    ("run", "rolling_shutter", "0"): "0 is the global shutter (help text)",
    ("run", "rolling_shutter", "-1"): "a readout in [-1, 1] frames (bottom row first)",
    ("sim", "rolling_shutter", "-1"): "a readout in [-1, 1] frames (bottom row first)",
    ("bench sfm", "rolling_shutter", "-1"): "a readout in [-1, 1] frames (bottom row first)",
    ("sim", "mount_pitch", "-1"): "any pitch is a camera orientation",
    ("sim", "mount_pitch", "0"): "a level camera",
    ("sim", "rolling_shutter", "0"): "0 is the global shutter (the sim: section's default)",
    ("sim", "seed", "0"): "any seed >= 0 (the sim: section's default)",
    ("sim", "noise", "0"): "no sensor noise (the sim: section's default)",
    ("sim", "vignetting", "0"): "no vignetting (the sim: section's default)",
    ("sim", "gain_sigma", "0"): "a constant exposure (the sim: section's default)",
    ("sim", "exposure", "0"): "no motion blur (the sim: section's default)",
    ("eval", "t_from", "0"): "from the first ground-truth pose on",
    ("plan", "robot_radius", "0"): "a point robot",
    ("experiment", "seed", "0"): "any seed >= 0 (the experiment: section's default)",
}
NUMBERS = {"nan": "nan", "inf": "inf", "neg1": "-1", "zero": "0", "1e300": "1e300", "abc": "abc"}
FILE_VARIANTS = ("missing", "empty", "dir", "random", "garbage", "truncated", "bitflip")
LOG_VARIANTS = ("random-mcap",)  # extra variants of an argument whose base value is a log
CALIBRATION_VARIANTS = {  # changes to the valid calibration (vsplam form)
    "nan-fx": {"fx": float("nan")},
    "negative-fx": {"fx": -100.0},
    "zero-width": {"width": 0},
    "huge-fx": {"fx": 1e300},
    "missing-fy": {"fy": None},
    "bad-model": {"distortion": "fisheye9", "coeffs": [0.1]},
    "wrong-size": {"width": 640, "height": 480},
}
CONFIG_VARIANTS = {
    "unknown-section": "frontends: {}\n",
    "unknown-key": "frontend:\n  no_such_key: 1\n",
    "nan-value": "frontend:\n  tracking:\n    fine_radius: .nan\n",
    "negative-value": "frontend:\n  tracking:\n    fine_radius: -1\n",
    "huge-value": "frontend:\n  seed: 1.0e+300\n",
    "list": "- frontend\n- backend\n",
    "section-not-mapping": "frontend: 5\n",
    "wrong-type": "sim:\n  fps: fast\n",
    "out-of-range": "sim:\n  render:\n    vignetting: 2\n",
    "bad-choice": "backend:\n  kernel: squared\n",
}
CONTENT = {  # (command, dest) -> extra content variants of that file argument
    ("convert", "calibration"): tuple(CALIBRATION_VARIANTS),
    ("run", "config"): tuple(CONFIG_VARIANTS),
    ("sim", "config"): tuple(CONFIG_VARIANTS),
    ("config", "file"): tuple(CONFIG_VARIANTS),
    ("plan", "config"): tuple(CONFIG_VARIANTS),
    ("experiment", "config"): tuple(CONFIG_VARIANTS),
    ("splam", "config"): tuple(CONFIG_VARIANTS),
    ("run", "log"): ("nan-calibration",),
    ("gtcheck", "log"): ("nan-calibration", "nan-pose"),
    ("bench run", "log"): ("nan-calibration",),
    ("bench run", "config"): tuple(CONFIG_VARIANTS),
    ("bench sfm", "log"): ("nan-calibration",),
    ("eval", "log"): ("nan-pose",),
    ("eval", "gt"): ("nan-pose",),
    ("compare", "runs"): ("nan-pose",),
    ("compare", "gt"): ("nan-pose",),
    ("export", "log"): ("nan-pose",),
}
DAMAGE_REPORT = ("report", "info reports damage on stdout and exits 1")
SALVAGE = ("salvage", "README: recover rewrites the readable part; exit 1 when it skipped damage")
EXPECT = {  # (command, dest, variant) -> (expectation, why); "*" matches anything
    ("*", "*", "truncated"): (
        "error-or-warning",
        "README: a truncated log yields every complete chunk with a warning",
    ),
    ("info", "log", "truncated"): DAMAGE_REPORT,
    ("info", "log", "bitflip"): DAMAGE_REPORT,
    ("info", "log", "random-mcap"): DAMAGE_REPORT,
    ("recover", "log", "truncated"): SALVAGE,
    ("recover", "log", "bitflip"): SALVAGE,
    ("recover", "log", "random-mcap"): SALVAGE,
    ("run", "config", "empty"): ("ok", "an empty config is the defaults (load_config)"),
    ("sim", "config", "empty"): ("ok", "an empty config is the defaults (load_config)"),
    ("config", "file", "empty"): ("ok", "an empty config is the defaults (load_config)"),
    ("plan", "config", "empty"): ("ok", "an empty config is the defaults (load_config)"),
    ("splam", "config", "empty"): (
        "runs",
        "an empty config is the defaults (load_config): the robot starts to drive",
    ),
    ("bench run", "config", "empty"): (
        "runs",
        "an empty config is the defaults (load_config): the benchmark starts its work",
    ),
    ("experiment", "config", "empty"): (
        "runs",
        "an empty config is the defaults (load_config): the experiment starts its work",
    ),
    ("*", "*", "nan-pose"): (
        "error-or-warning",
        "unusable poses in a log are dropped with a warning that counts them (valid_pose)",
    ),
}
"""Expectations: ``error`` exit 2 and one ``vsplam: `` line; ``error-or-warning`` that, or
exit 0/1 with a ``vsplam: warning:`` line and no other stderr; ``report`` exit 1 with DAMAGE on
stdout; ``salvage`` "recovered" on stdout and exit 0, or exit 1 with one ``vsplam: `` line
(damage skipped), or the error; ``ok`` exit 0, or the error; ``runs`` (a long job given a
valid input) exit 0, or still running at the timeout. Every expectation also needs: no traceback, inputs unchanged, no stray files."""


@dataclasses.dataclass(frozen=True)
class Base:
    """A valid command line: positionals and (flag, value) options; value None is a flag."""

    label: str
    pos: tuple[str, ...]
    opts: tuple[tuple[str, str | None], ...] = ()


BASES = {
    "convert": Base(
        "images",
        ("images", "images"),
        (("-o", "out.mcap"), ("--calibration", "calib.yaml"), ("--fps", "10")),
    ),
    "info": Base("", ("sim.mcap",)),
    "recover": Base("", ("sim.mcap",), (("-o", "out.mcap"),)),
    "export": Base("", ("sim.mcap",), (("--format", "tum"), ("-o", "out.txt"))),
    "run": Base("", ("sim.mcap",), (("-o", "out.mcap"), ("--config", "config.yaml"))),
    "eval": Base("", ("run.mcap",), (("--gt", "sim.mcap"),)),
    "dense": Base("", ("map.mcap",), (("--images", "sim.mcap"), ("-o", "out.mcap"))),
    "gtcheck": Base("", ("simd.mcap",), (("--run", "run.mcap"), ("--gap", "1"), ("--window", "2"))),
    "compare": Base("", ("run.mcap",), (("--gt", "sim.mcap"),)),
    "plan": Base(
        "",
        ("sim.mcap",),
        (("--start", "1,1,0"), ("--goal", "2,1,0"), ("-o", "out.mcap")),
    ),
    "sim": Base(
        "",
        ("demo",),
        (
            ("--trajectory", "circle"),
            ("--radius", "2"),
            ("--duration", "0.1"),
            ("--fps", "10"),
            ("-o", "out.mcap"),
            ("--config", "config.yaml"),
        ),
    ),
    "config": Base("", ("config.yaml",)),
    "sheet": Base("", ("sim.mcap",), (("-o", "out.png"), ("--count", "2"))),
    "bench io": Base("", (), (("--frames", "2"), ("--repeats", "1"))),
    "bench run": Base("", (), (("--log", "sim.mcap"), ("--config", "config.yaml"))),
    "bench long": Base("", (), (("--frames", "20"), ("--short", "10"))),
    "bench sfm": Base("", (), (("--log", "sim.mcap"), ("--step", "1"))),
    "experiment": Base("", ("table1",), (("--worlds", "1"), ("-o", "exp"), ("-j", "1"))),
    "demo": Base("", (), (("-o", "demo-out"),)),
    "splam": Base(
        "",
        ("demo",),
        (
            ("--start", "1,1,0"),
            ("--goal", "4.5,1.5,0.5"),
            ("-o", "splam-out"),
            ("--config", "config.yaml"),
        ),
    ),
}
_TUM = Base(
    "tum",
    ("tum", "tum"),
    (
        ("-o", "out.mcap"),
        ("--calibration", "calib.yaml"),
        ("--rgb-list", "tum/rgb.txt"),
        ("--groundtruth", "tum/groundtruth.txt"),
    ),
)
_KITTI = Base(
    "kitti",
    ("kitti", "kitti/sequences/00"),
    (("-o", "out.mcap"), ("--poses", "kitti/poses/00.txt")),
)
_7SCENES = Base(
    "7scenes", ("7scenes", "7scenes"), (("-o", "out.mcap"), ("--intrinsics", "525,525,319.5,239.5"))
)
_ROS2 = Base("ros2", ("ros2", "sim.mcap"), (("-o", "out.mcap"),))
BASE_FOR = {  # (command, dest) -> the bases whose cases change that argument
    ("convert", "src"): (BASES["convert"], _ROS2),
    ("convert", "rgb_list"): (_TUM,),
    ("convert", "groundtruth"): (_TUM,),
    ("convert", "poses"): (_KITTI,),
    ("convert", "intrinsics"): (_7SCENES,),
}
CONTROL_BASES = (  # bases checked to succeed (exit 0), so that a case changes one thing
    *(("convert", b) for b in (BASES["convert"], _TUM, _KITTI, _7SCENES, _ROS2)),
    *(
        (c, BASES[c])
        for c in (
            "info",
            "recover",
            "export",
            "run",
            "dense",
            "eval",
            "gtcheck",
            "compare",
            "plan",
            "sim",
            "config",
            "sheet",
        )
    ),
)


# ------------------------------------------------------------------------- enumeration
def _subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    """The subcommands of a parser and their parsers (empty: it has none)."""
    sub = next((a for a in parser._actions if isinstance(a, argparse._SubParsersAction)), None)
    return dict(sub.choices) if sub is not None else {}


def command_parsers() -> dict[str, argparse.ArgumentParser]:
    """The commands of ``vsplam`` and their parsers, by the words that name them: a command
    with subcommands is there itself (its subcommand is a choice) and so is each of its
    subcommands (``bench``, ``bench io``, ``bench sim``, ...)."""
    found: dict[str, argparse.ArgumentParser] = {}

    def walk(words: str, parser: argparse.ArgumentParser) -> None:
        for name, p in _subcommands(parser).items():
            found[f"{words} {name}".strip()] = p
            walk(f"{words} {name}", p)

    walk("", build_parser())
    return found


def leaf_commands() -> list[str]:
    """The commands that do the work: those without subcommands (``bench io``, not ``bench``)."""
    return [name for name, p in command_parsers().items() if not _subcommands(p)]


@dataclasses.dataclass(frozen=True)
class Slot:
    """One argument of a command: what kind of value it takes and how to set it."""

    command: str
    dest: str
    flag: str | None  # None: positional number ``index``
    index: int
    kind: str  # input, output, number, comma, choice
    default: object = None
    choices: tuple[str, ...] = ()
    has_overwrite: bool = False
    arity: int = 0  # numbers of a comma-separated vector


def _probe(parse) -> object:
    """What an argparse ``type`` makes of "1", "1,1", ... (the first it accepts), or None."""
    for text in ("1", "1,1", "1,1,1", "1,1,1,1", "1,1,1,1,1", "1,1,1,1,1,1"):
        try:
            return parse(text)
        except Exception:
            continue
    return None


def _is_number(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _arity(command: str, a: argparse.Action) -> int:
    """How many numbers a comma-separated option takes (0: it is not one)."""
    if (command, a.dest) in COMMA:
        return COMMA[(command, a.dest)]
    v = _probe(a.type) if callable(a.type) and a.type not in (int, float, str, Path) else None
    return len(v) if isinstance(v, tuple) and v and all(map(_is_number, v)) else 0


def _kind(command: str, a: argparse.Action) -> str | None:
    """input, output, number, comma or choice, from the action's dest, type and choices: a
    ``type`` that turns "1" into a number is a number, one that turns "1,1,..." into a tuple
    of numbers is a comma-separated vector."""
    if a.type is Path or (command, a.dest) in PATH_LIKE:
        return "output" if a.dest in OUTPUT_DESTS else "input"
    if a.type in (int, float) or (
        callable(a.type) and a.type not in (str, Path) and _is_number(_probe(a.type))
    ):
        return "number"
    if _arity(command, a):
        return "comma"
    if a.choices:
        return "choice"
    return None


def slots(command: str, p: argparse.ArgumentParser) -> list[Slot]:
    out = []
    positionals = [a for a in p._actions if not a.option_strings]
    has_overwrite = any(a.dest == "overwrite" for a in p._actions)
    for a in p._actions:
        if a.nargs == 0 or isinstance(a, argparse._HelpAction):
            continue  # flags
        kind = _kind(command, a)
        if kind is None:
            continue  # free text (a topic name, a scheduler address, a dataset kind)
        longs = [s for s in a.option_strings if s.startswith("--")]
        flag = (longs or a.option_strings or [None])[0]
        index = positionals.index(a) if flag is None else -1
        choices = tuple(a.choices or ())
        arity = _arity(command, a) if kind == "comma" else 0
        out.append(
            Slot(command, a.dest, flag, index, kind, a.default, choices, has_overwrite, arity)
        )
    return out


def generic_base(command: str, p: argparse.ArgumentParser) -> Base:
    """A base for a command that ``BASES`` does not name: the simulator log for every
    required file, ``out.mcap`` for outputs, the first choice, and ``x`` for text."""

    def value(a: argparse.Action) -> str:
        kind = _kind(command, a)
        if kind == "output":
            return "out.mcap"
        if kind == "input":
            return "sim.mcap"
        if a.choices:
            return str(next(iter(a.choices)))
        return "1" if kind == "number" else ",".join("1" * _arity(command, a)) or "x"

    pos = tuple(value(a) for a in p._actions if not a.option_strings and a.nargs != "?")
    opts = tuple(
        (a.option_strings[0], value(a)) for a in p._actions if a.option_strings and a.required
    )
    return Base("", pos, opts)


@dataclasses.dataclass(frozen=True)
class Case:
    """One row of the case table: a command line, the bad files it needs, what it expects
    (see ``EXPECT``) and why, and whether it runs in a subprocess."""

    id: str
    command: str
    argv: tuple[str, ...]
    make: tuple[tuple[str, str, str], ...] = ()  # (variant, path in the case folder, source)
    expect: str = "error"
    why: str = ""
    subprocess: bool = False


def _argv(
    base: Base, slot: Slot | None = None, value: str | None = None, extra=()
) -> tuple[str, ...]:
    """The base command line with ``slot`` set to ``value`` and ``extra`` options added."""
    pos, opts = list(base.pos), [tuple(o) for o in base.opts]
    if slot is not None:
        if slot.flag is None:
            pos[slot.index] = value
        else:
            opts = [o for o in opts if o[0] != slot.flag and not _same_option(slot, o[0])]
            opts.append((slot.flag, value))
    argv = [*pos]
    for flag, v in [*opts, *extra]:
        argv += [flag] if v is None else [flag, v]
    return tuple(argv)


_ALIASES: dict[tuple[str, str], set[str]] = {}


def _same_option(slot: Slot, flag: str) -> bool:
    return flag in _ALIASES.get((slot.command, slot.dest), set())


def _first_input(base: Base) -> str | None:
    tokens = list(base.pos) + [v for _, v in base.opts if v]
    return next((t for t in tokens if t.split("/")[0] in CORPUS_FILES), None)


def _expect(command: str, dest: str, variant: str) -> tuple[str, str]:
    for key in ((command, dest, variant), (command, "*", variant), ("*", "*", variant)):
        if key in EXPECT:
            return EXPECT[key]
    return ("error", "")


def _parses(command: str, argv: tuple[str, ...]) -> bool:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            build_parser().parse_args([*command.split(), *argv])
        except SystemExit:
            return False
    return True


def _slug(text: str) -> str:
    return text.replace("_", "-")


def generate_cases() -> list[Case]:
    cases: list[Case] = []
    for command, p in command_parsers().items():
        for a in p._actions:
            _ALIASES[(command, a.dest)] = set(a.option_strings)
        for slot in slots(command, p):
            bases = BASE_FOR.get((command, slot.dest)) or (
                BASES.get(command) or generic_base(command, p),
            )
            for base in bases:
                cases += _slot_cases(command, slot, base)
    # long jobs: a command line the parser accepts runs in a subprocess with a timeout
    return [
        dataclasses.replace(c, subprocess=True)
        if c.command.split()[0] in LONG_JOBS and _parses(c.command, c.argv)
        else c
        for c in cases
    ]


def _slot_cases(command: str, slot: Slot, base: Base) -> list[Case]:
    prefix = "-".join(x for x in (command.replace(" ", "-"), base.label, _slug(slot.dest)) if x)
    out = []

    def add(variant: str, argv, make=()) -> None:
        expect, why = _expect(command, slot.dest, variant)
        out.append(Case(f"{prefix}-{variant}", command, tuple(argv), tuple(make), expect, why))

    current = _current_value(base, slot)
    if slot.kind == "input":
        suffix = _suffix(slot, current)
        bad = "bad" + suffix
        source = current if current and current.endswith(".mcap") else "sim.mcap"
        variants = list(FILE_VARIANTS)
        if suffix == ".mcap":
            variants += LOG_VARIANTS
        variants += CONTENT.get((command, slot.dest), ())
        for v in variants:
            add(v, _argv(base, slot, bad), [(v, bad, source)])
    elif slot.kind == "output":
        suffix = _suffix(slot, current) if current else ".mcap"
        add("parent-is-file", _argv(base, slot, f"afile/out{suffix}"), [("file", "afile", "")])
        src = _first_input(base)
        if src is not None:
            add("is-input", _argv(base, slot, src))
            if slot.has_overwrite:
                add("is-input-overwrite", _argv(base, slot, src, extra=[("--overwrite", None)]))
        add("existing-dir", _argv(base, slot, "outdir"), [("dir-with-file", "outdir", "")])
    elif slot.kind == "number":
        for name, value in NUMBERS.items():
            if (command, slot.dest, value) in VALID or _is_default(slot.default, value):
                continue
            add(name, _argv(base, slot, value))
    elif slot.kind == "comma":
        n = slot.arity
        zeros = ",0" * (n - 1)
        for name, value in (
            ("nan", "nan" + zeros),
            ("inf", "inf" + zeros),
            ("1e300", "1e300" + zeros),
            ("abc", "abc"),
            ("short", ",".join(["1"] * (n - 1))),
        ):
            add(name, _argv(base, slot, value))
    elif slot.kind == "choice":
        add("badchoice", _argv(base, slot, "bogus"))
    return out


def _current_value(base: Base, slot: Slot) -> str | None:
    if slot.flag is None:
        return base.pos[slot.index] if slot.index < len(base.pos) else None
    for flag, v in base.opts:
        if flag == slot.flag or _same_option(slot, flag):
            return v
    return None


def _suffix(slot: Slot, current: str | None) -> str:
    if (slot.command, slot.dest) in PATH_LIKE:
        return PATH_LIKE[(slot.command, slot.dest)]
    if current:
        return Path(current).suffix
    return ".mcap"


def _is_default(default: object, value: str) -> bool:
    try:
        return default is not None and float(default) == float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return False


# ------------------------------------------------------------------------------ corpus
CORPUS_FILES = (
    "sim.mcap",
    "simd.mcap",
    "run.mcap",
    "map.mcap",
    "calib.yaml",
    "config.yaml",
    "images",
    "tum",
    "kitti",
    "7scenes",
)
CAMERA = {"width": 160, "height": 120, "fx": 100.0, "fy": 100.0, "cx": 79.5, "cy": 59.5}
GARBAGE = "this is not a vsplam input\n{{{ [unclosed: : :\n0 1 2 three four\n\t\x01\x02 \u00e9\n"


def _write_images(folder: Path, names: list[str], size: tuple[int, int] = (160, 120)) -> None:
    rng = np.random.default_rng(0)
    folder.mkdir(parents=True, exist_ok=True)
    for name in names:
        img = cv2.GaussianBlur((rng.random(size[::-1]) * 255).astype(np.uint8), (0, 0), 2)
        cv2.imwrite(str(folder / name), cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX))


def _rewrite_log(src: Path, dst: Path, change) -> None:
    """A copy of a log whose messages pass through ``change(topic, decoded) -> bytes|None``."""
    from vsplam.datasets.log.reader import LogReader
    from vsplam.datasets.log.writer import LogWriter

    with LogReader(src) as r:
        meta = {k: v for k, v in r.metadata.items() if k != "vsplam"}
        with LogWriter(dst, metadata=meta) as w:
            for topic in r.topics():
                w.register_channel(topic, *r.channel_schema(topic))
            for m in r.messages():
                data = change(m.topic, m.message)
                w.write_raw(m.topic, bytes(m.data) if data is None else data, m.log_time_ns)


def _simulate(out: Path, duration: float, depth: bool) -> None:
    """A simulator log of the demo world at 10 frames/s by a 160x120 camera."""
    from vsplam.datasets.camera import CameraModel
    from vsplam.datasets.sim.robot import Mount, pattern
    from vsplam.datasets.sim.simulate import SimConfig, simulate
    from vsplam.datasets.sim.specs import truncate
    from vsplam.datasets.sim.world import demo_world

    traj = truncate(pattern("circle", (4.0, 3.0), 2.0, 0.3).camera_trajectory(Mount()), duration)
    simulate(
        demo_world(),
        traj,
        out,
        camera=CameraModel(**CAMERA),
        config=SimConfig(fps=10, write_depth=depth),
        source={"world": "demo"},
    )


def _run_log(sim: Path, out: Path) -> None:
    """A run output: calibration, the ground truth (slightly moved) as /slam/pose, tracking
    statistics, and the input log named in the metadata."""
    from vsplam.datasets.log import messages, schemas, topics
    from vsplam.datasets.log.access import read_camera, read_trajectory
    from vsplam.datasets.log.reader import LogReader
    from vsplam.datasets.log.writer import LogWriter

    with LogReader(sim) as r:
        cam = read_camera(r)
        gt = read_trajectory(r, topics.GT_POSE)
    meta = {topics.METADATA_SOURCE: {"kind": "run", "input": sim.name}}
    with LogWriter(out, metadata=meta) as w:
        w.write(topics.CALIBRATION, messages.calibration_msg(cam), int(gt.t_ns[0]))
        for i, (t, T) in enumerate(zip(gt.t_ns, gt.T_world_cam, strict=True)):
            T = T.copy()
            T[:3, 3] += 0.001 * i
            w.write(
                topics.SLAM_POSE, messages.pose_in_frame(int(t), T, f"{topics.MAP_FRAME}0"), int(t)
            )
            w.write(
                topics.SLAM_TRACKING,
                schemas.TrackingStats(timestamp_ns=int(t), frame_index=i, attempted=100, found=90),
                int(t),
            )


def _nan_calibration(topic: str, msg) -> bytes | None:
    from vsplam.datasets.log import topics

    if topic != topics.CALIBRATION:
        return None
    msg.K[0] = float("nan")
    return msg.SerializeToString()


def _nan_pose(topic: str, msg) -> bytes | None:
    """Every other pose with x = NaN."""
    from vsplam.datasets.log import topics

    if topic not in (topics.GT_POSE, topics.SLAM_POSE) or msg.timestamp.nanos % 200_000_000:
        return None
    msg.pose.position.x = float("nan")
    return msg.SerializeToString()


def _map_log(sim: Path, out: Path) -> None:
    """A run output with a map: the ground-truth poses as keyframes and points on the demo
    world's surfaces that the first keyframe sees, each observed wherever it projects."""
    import numpy as np

    from vsplam.datasets.log import messages, topics
    from vsplam.datasets.log.access import read_camera, read_trajectory
    from vsplam.datasets.log.reader import LogReader
    from vsplam.datasets.log.writer import LogWriter
    from vsplam.datasets.mapdata import Keyframes, MapPoints, MapSnapshot, Observations
    from vsplam.datasets.sim.world import demo_world

    with LogReader(sim) as r:
        cam = read_camera(r)
        gt = read_trajectory(r, topics.GT_POSE)
    T = gt.T_world_cam
    a, b = np.meshgrid(np.linspace(0.02, 0.98, 30), np.linspace(0.02, 0.98, 30))
    P = np.concatenate(
        [
            np.asarray(sf.origin) + a.ravel()[:, None] * sf.u + b.ravel()[:, None] * sf.v
            for sf in demo_world().surfaces()
        ]
    )
    Pc = (P - T[0, :3, 3]) @ T[0, :3, :3]
    uv, ok = cam.project(Pc)
    P, uv = P[ok & (Pc[:, 2] > 0.1)], uv[ok & (Pc[:, 2] > 0.1)]
    ids = np.arange(len(P))
    obs = [(ids, np.zeros(len(P), np.int64), uv)]
    for k in range(1, len(T)):
        uv_k, ok_k = cam.project((P - T[k, :3, 3]) @ T[k, :3, :3])
        obs.append((ids[ok_k], np.full(int(ok_k.sum()), k), uv_k[ok_k]))
    snap = MapSnapshot(
        int(gt.t_ns[-1]),
        cam,
        Keyframes(np.arange(len(T)), gt.t_ns, T, np.zeros(len(T), np.int64)),
        MapPoints(ids, P, np.zeros(len(P), np.int64), np.zeros(len(P), np.int64), uv),
        Observations(
            np.concatenate([o[0] for o in obs]),
            np.concatenate([o[1] for o in obs]),
            np.concatenate([o[2] for o in obs]),
            np.zeros(sum(len(o[0]) for o in obs), np.int64),
        ),
    )
    meta = {topics.METADATA_SOURCE: {"kind": "run", "input": sim.name}}
    with LogWriter(out, metadata=meta) as w:
        w.write(topics.CALIBRATION, messages.calibration_msg(cam), int(gt.t_ns[0]))
        w.write(topics.SLAM_MAP_SNAPSHOT, messages.map_snapshot_msg(snap), snap.t_ns)


def build_corpus(root: Path) -> None:
    """The valid inputs every case starts from (a few frames each: fast to read)."""
    _simulate(root / "sim.mcap", 0.3, depth=False)
    _simulate(root / "simd.mcap", 0.1, depth=True)
    _run_log(root / "sim.mcap", root / "run.mcap")
    _map_log(root / "sim.mcap", root / "map.mcap")
    (root / "config.yaml").write_text("frontend:\n  seed: 0\n")
    (root / "calib.yaml").write_text(yaml.safe_dump({**CAMERA, "distortion": "none", "coeffs": []}))
    names = [f"{i:06d}.png" for i in range(3)]
    _write_images(root / "images", names)
    # TUM: rgb.txt, groundtruth.txt, rgb/
    _write_images(root / "tum" / "rgb", names)
    t = [1.0 + 0.1 * i for i in range(3)]
    (root / "tum" / "rgb.txt").write_text(
        "".join(f"{ti:.6f} rgb/{n}\n" for ti, n in zip(t, names, strict=True))
    )
    (root / "tum" / "groundtruth.txt").write_text(
        "".join(f"{ti:.6f} {0.01 * i} 0 0 0 0 0 1\n" for i, ti in enumerate(t))
    )
    # KITTI: sequences/00/{image_0, calib.txt, times.txt}, poses/00.txt
    seq = root / "kitti" / "sequences" / "00"
    _write_images(seq / "image_0", names)
    p0 = "100 0 79.5 0 0 100 59.5 0 0 0 1 0"
    (seq / "calib.txt").write_text(f"P0: {p0}\nP1: {p0}\n")
    (seq / "times.txt").write_text("".join(f"{0.1 * i:.6e}\n" for i in range(3)))
    (root / "kitti" / "poses").mkdir()
    (root / "kitti" / "poses" / "00.txt").write_text(
        "".join(f"1 0 0 {0.01 * i} 0 1 0 0 0 0 1 0\n" for i in range(3))
    )
    # 7-Scenes: frame-NNNNNN.color.png + .pose.txt (the importer wants 640x480 images)
    seven = root / "7scenes"
    _write_images(seven, [f"frame-{i:06d}.color.png" for i in range(3)], (640, 480))
    for i in range(3):
        (seven / f"frame-{i:06d}.pose.txt").write_text(
            f"1 0 0 {0.01 * i}\n0 1 0 0\n0 0 1 0\n0 0 0 1\n"
        )


class Corpus:
    def __init__(self, root: Path):
        self.root = root
        self._bytes: dict[str, bytes] = {}
        self._lock = threading.Lock()  # the subprocess pool's threads share the caches

    def log_bytes(self, name: str) -> bytes:
        with self._lock:
            if name not in self._bytes:
                self._bytes[name] = (self.root / name).read_bytes()
            return self._bytes[name]

    def rewritten(self, variant: str, name: str) -> Path:
        """The log ``name`` with NaN in its calibration or in every other pose (made once)."""
        out = self.root / "derived" / f"{variant}-{name}"
        with self._lock:
            if out.exists():
                return out
            out.parent.mkdir(exist_ok=True)
            change = _nan_calibration if variant == "nan-calibration" else _nan_pose
            _rewrite_log(self.root / name, out, change)
            return out

    def truncated(self, name: str) -> bytes:
        data = self.log_bytes(name)
        return data[: len(data) * 6 // 10]

    def bitflipped(self, name: str) -> bytes:
        """One bit flipped in the middle of every chunk's records."""
        from mcap.reader import make_reader

        data = bytearray(self.log_bytes(name))
        with open(self.root / name, "rb") as f:
            summary = make_reader(f).get_summary()
        for ci in summary.chunk_indexes:
            data[ci.chunk_start_offset + ci.chunk_length // 2 + 20] ^= 0x10
        return bytes(data)

    def materialize(self, case: Case, folder: Path) -> None:
        tokens = {t.split("/")[0] for t in case.argv}
        for name in CORPUS_FILES:
            if name in tokens:
                src = self.root / name
                if src.is_dir():
                    shutil.copytree(src, folder / name)
                else:
                    shutil.copyfile(src, folder / name)
        for variant, rel, source in case.make:
            self.make(variant, folder / rel, source, case.id)

    def make(self, variant: str, path: Path, source: str, seed: str) -> None:
        rng = random.Random(seed)
        if variant == "missing":
            return
        if variant == "empty":
            path.write_bytes(b"")
        elif variant == "dir":
            path.mkdir()
        elif variant == "random":
            path.write_bytes(rng.randbytes(4096))
        elif variant == "random-mcap":
            path.write_bytes(b"\x89MCAP0\r\n" + rng.randbytes(4096))
        elif variant == "garbage":
            path.write_text(GARBAGE)
        elif variant == "truncated":
            path.write_bytes(self.truncated(source))
        elif variant == "bitflip":
            path.write_bytes(self.bitflipped(source))
        elif variant == "file":
            path.write_text("a file, not a folder\n")
        elif variant == "dir-with-file":
            path.mkdir()
            (path / "keep.txt").write_text("an earlier result\n")
        elif variant in CALIBRATION_VARIANTS:
            d = {**CAMERA, "distortion": "none", "coeffs": [], **CALIBRATION_VARIANTS[variant]}
            path.write_text(yaml.safe_dump({k: v for k, v in d.items() if v is not None}))
        elif variant in CONFIG_VARIANTS:
            path.write_text(CONFIG_VARIANTS[variant])
        elif variant in ("nan-calibration", "nan-pose"):
            shutil.copyfile(self.rewritten(variant, source), path)
        else:
            raise AssertionError(f"unknown variant {variant}")


# ----------------------------------------------------------------------------- running
@dataclasses.dataclass
class Result:
    code: object  # int, or "timeout"
    stdout: str
    stderr: str
    escaped: str = ""  # the traceback of an exception that escaped main()
    exception: str = ""  # its type and the first line of its message
    seconds: float = 0.0
    changed: list[str] = dataclasses.field(default_factory=list)
    strays: list[str] = dataclasses.field(default_factory=list)


class CaseTimeout(BaseException):
    """Raised by the timer of an in-process case (not an Exception: nothing catches it)."""


def checksums(folder: Path) -> dict[str, str]:
    out = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file() and not p.is_symlink():
            out[str(p.relative_to(folder))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def stray_files(folder: Path) -> list[str]:
    return sorted(
        str(p.relative_to(folder))
        for p in folder.rglob("*")
        if p.name.endswith(".partial") or ".tmp" in p.name
    )


@contextlib.contextmanager
def _timer(seconds: float):
    def expire(signum, frame):
        raise CaseTimeout

    old = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


@contextlib.contextmanager
def _memory_limit(headroom: int):
    """Limit the address space to its current size plus ``headroom`` (a huge allocation is
    then a MemoryError, not the machine's memory)."""
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    with open("/proc/self/statm") as f:
        vm = int(f.read().split()[0]) * resource.getpagesize()
    limit = vm + headroom if hard == resource.RLIM_INFINITY else min(vm + headroom, hard)
    resource.setrlimit(resource.RLIMIT_AS, (limit, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))


def run_in_process(argv: tuple[str, ...], cwd: Path) -> Result:
    out, err = io.StringIO(), io.StringIO()
    code: object = None
    escaped = exception = ""
    t0 = time.perf_counter()
    with contextlib.chdir(cwd), contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            with _memory_limit(MEMORY_HEADROOM), _timer(IN_PROCESS_TIMEOUT_S):
                code = main(list(argv))
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        except CaseTimeout:
            code = "timeout"
        except Exception as exc:
            escaped = traceback.format_exc()
            exception = f"{type(exc).__name__}: {(str(exc).splitlines() or [''])[0]}"
            code = "exception"
    return Result(
        0 if code is None else code,
        out.getvalue(),
        err.getvalue(),
        escaped,
        exception,
        time.perf_counter() - t0,
    )


def run_subprocess(
    argv: tuple[str, ...], cwd: Path, timeout_s: float = SUBPROCESS_TIMEOUT_S
) -> Result:
    t0 = time.perf_counter()
    proc = subprocess.Popen(
        [sys.executable, "-m", "vsplam.tools.cli", *argv],
        cwd=cwd,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )
    hard = resource.getrlimit(resource.RLIMIT_AS)[1]
    soft = SUBPROCESS_MEMORY if hard == resource.RLIM_INFINITY else min(SUBPROCESS_MEMORY, hard)
    with contextlib.suppress(OSError, ValueError):  # the process may have exited already
        resource.prlimit(proc.pid, resource.RLIMIT_AS, (soft, hard))
    try:
        out, err = proc.communicate(timeout=timeout_s)
        code: object = proc.returncode
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)  # the case's own process group
        out, err = proc.communicate()
        code = "timeout"
    return Result(
        code,
        out.decode(errors="replace"),
        err.decode(errors="replace"),
        "",
        "",
        time.perf_counter() - t0,
    )


def execute(case: Case, corpus: Corpus, root: Path, in_subprocess: bool) -> Result:
    folder = Path(tempfile.mkdtemp(prefix=case.id[:40] + "-", dir=root))
    try:
        corpus.materialize(case, folder)
        before = checksums(folder)
        argv = (*case.command.split(), *case.argv)
        if not in_subprocess:
            res = run_in_process(argv, folder)
        else:
            limit = RUNS_TIMEOUT_S if case.expect == "runs" else SUBPROCESS_TIMEOUT_S
            res = run_subprocess(argv, folder, limit)
        after = checksums(folder)
        res.changed = sorted(
            f"{name} ({'deleted' if name not in after else 'changed'})"
            for name, digest in before.items()
            if after.get(name) != digest
        )
        res.strays = stray_files(folder)
        return res
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def _is_warning(line: str) -> bool:
    return line.lower().startswith("vsplam: warning:")


def problems(case: Case, res: Result) -> list[str]:
    """What is wrong with a case's result (empty: the case passes)."""
    found = []
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    warned = any(_is_warning(ln) for ln in lines)
    others = [ln for ln in lines if not _is_warning(ln)]
    one_line = len(others) == 1 and others[0].startswith("vsplam: ")
    if res.code == "timeout" and case.expect == "runs":
        pass  # a long job that accepted its input and started the work
    elif res.code == "timeout":
        limit = SUBPROCESS_TIMEOUT_S if case.subprocess else IN_PROCESS_TIMEOUT_S
        found.append(f"starts real work: still running after {limit:.0f} s")
    elif res.escaped:
        found.append(f"exception escaped main(): {res.exception[:300]}")
    elif "Traceback" in res.stderr + res.stdout:
        text = res.stderr if "Traceback" in res.stderr else res.stdout
        found.append(f"traceback (exit {res.code}): {text.strip().splitlines()[-1]}")
    elif res.code == 2 and case.expect != "report":  # the error form
        if not one_line:
            found.append(
                f"exit 2 but {len(others)} non-warning stderr lines, not one 'vsplam: ' line"
            )
    elif case.expect == "error":
        found.append(f"exit code {res.code}, expected 2")
    elif case.expect == "error-or-warning" and not (res.code in (0, 1) and warned and not others):
        found.append(
            f"exit code {res.code} with {'a' if warned else 'no'} warning, expected 2 or a warning"
        )
    elif case.expect == "report" and not (res.code == 1 and "DAMAGE" in res.stdout and not others):
        found.append(f"exit code {res.code}, expected 1 with DAMAGE on stdout")
    elif case.expect == "salvage" and not (
        "recovered" in res.stdout
        and ((res.code == 0 and not others) or (res.code == 1 and one_line))
    ):
        found.append(
            f"exit code {res.code}: expected 'recovered' on stdout, and exit 0, or exit 1 with "
            "one 'vsplam: ' line"
        )
    elif case.expect in ("ok", "runs") and not (res.code == 0 and not others):
        found.append(
            f"exit code {res.code} with {len(others)} stderr lines, expected 0 and no error"
        )
    if res.changed:
        found.append(f"inputs changed: {', '.join(res.changed)}")
    if res.strays and res.code != "timeout":  # a killed writer leaves its .partial by design
        found.append(f"stray files: {', '.join(res.strays)}")
    return found


def describe(case: Case, res: Result, found: list[str]) -> str:
    tail = (res.escaped or res.stderr).strip().splitlines()[-3:]
    expected = case.expect + (f" ({case.why})" if case.why else "")
    return (
        f"{case.id}: vsplam {case.command} {' '.join(case.argv)}\n  expected: {expected}\n  "
        + "\n  ".join(found)
        + f"\n  exit {res.code} in {res.seconds:.1f} s; last stderr lines:\n    "
        + "\n    ".join(tail or ["(none)"])
    )


# ------------------------------------------------------------------------------- cases
CASES = generate_cases()
IN_PROCESS = [c for c in CASES if not c.subprocess]
LONG_JOB_CASES = [c for c in CASES if c.subprocess]


def _sample(cases: list[Case], n: int) -> list[Case]:
    """``n`` in-process cases for real subprocesses: one of every command's (a different
    variant for each command; subcommands count as their command), then evenly spaced
    others."""
    by: dict[str, list[Case]] = {}
    for c in cases:
        by.setdefault(c.command.split()[0], []).append(c)
    chosen = [group[(7 * i) % len(group)] for i, group in enumerate(by.values())]
    rest = [c for c in cases if c not in chosen]
    extra = max(n - len(chosen), 0)
    return chosen + rest[:: max(len(rest) // max(extra, 1), 1)][:extra]


SAMPLE = [
    dataclasses.replace(c, id="subprocess-" + c.id, subprocess=True)
    for c in _sample(IN_PROCESS, SUBPROCESS_SAMPLE)
]


@pytest.fixture(scope="session")
def corpus(tmp_path_factory) -> Corpus:
    root = tmp_path_factory.mktemp("bad-input-corpus")
    build_corpus(root)
    return Corpus(root)


@pytest.fixture(scope="session")
def case_root(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("bad-input-cases")


class _Pool:
    """The selected subprocess cases, run two at a time in background threads from the
    first in-process case on."""

    def __init__(self, cases: list[Case], corpus: Corpus, root: Path):
        self.executor = ThreadPoolExecutor(max_workers=2)
        self.futures: dict[str, Future] = {
            case.id: self.executor.submit(execute, case, corpus, root, True) for case in cases
        }

    def result(self, case: Case) -> Result:
        return self.futures[case.id].result()


@pytest.fixture(scope="session")
def pool(request, corpus: Corpus, case_root: Path):
    selected = {
        item.callspec.id
        for item in request.session.items
        if getattr(item, "originalname", "") == "test_bad_input_in_subprocess"
    }
    p = _Pool([c for c in [*LONG_JOB_CASES, *SAMPLE] if c.id in selected], corpus, case_root)
    yield p
    p.executor.shutdown(cancel_futures=True)


def test_every_command_is_covered() -> None:
    """Every command of the parser gets cases (a new command without any fails here), and
    the corpus is at least MIN_CASES cases."""
    counts = {name: 0 for name in leaf_commands()}
    for c in CASES:
        if c.command in counts:
            counts[c.command] += 1
    thin = {name: n for name, n in counts.items() if n < MIN_CASES_PER_COMMAND}
    assert not thin, f"commands with fewer than {MIN_CASES_PER_COMMAND} bad-input cases: {thin}"
    assert len(CASES) >= MIN_CASES, len(CASES)
    assert len({c.id for c in CASES + SAMPLE}) == len(CASES) + len(SAMPLE), "duplicate case ids"


@pytest.mark.parametrize(
    ("command", "base"), CONTROL_BASES, ids=[f"{c}-{b.label}".rstrip("-") for c, b in CONTROL_BASES]
)
def test_control_base_succeeds(command: str, base: Base, corpus: Corpus, case_root: Path) -> None:
    """The base command lines succeed on the valid corpus, so a case fails for the one
    argument it changes."""
    case = Case(f"control-{command}", command, _argv(base))
    res = execute(case, corpus, case_root, in_subprocess=False)
    found = [] if res.code == 0 else ["the base command line fails"]
    found += res.changed + res.strays
    if found:
        pytest.fail(describe(case, res, found), pytrace=False)


@pytest.mark.parametrize("case", IN_PROCESS, ids=[c.id for c in IN_PROCESS])
def test_bad_input_in_process(case: Case, corpus: Corpus, case_root: Path, pool: _Pool) -> None:
    res = execute(case, corpus, case_root, in_subprocess=False)
    found = problems(case, res)
    if found:
        pytest.fail(describe(case, res, found), pytrace=False)


@pytest.mark.parametrize(
    "case", [*LONG_JOB_CASES, *SAMPLE], ids=[c.id for c in [*LONG_JOB_CASES, *SAMPLE]]
)
def test_bad_input_in_subprocess(case: Case, pool: _Pool) -> None:
    res = pool.result(case)
    found = problems(case, res)
    if found:
        pytest.fail(describe(case, res, found), pytrace=False)

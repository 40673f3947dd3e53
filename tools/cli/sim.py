"""``vsplam sim``: render a camera log of a synthetic world along a trajectory
(:func:`vsplam.datasets.sim.specs.simulate_from_specs`)."""

from __future__ import annotations

import argparse
import dataclasses
import math
from pathlib import Path

from vsplam.datasets.sim.robot import PATTERNS, Mount
from vsplam.tools.options import (
    FRACTION,
    FRAME_RATE,
    NON_NEGATIVE_INT,
    POSITIVE_INT,
    READOUT,
    between,
    floats,
)

DEMO_OUTPUT = "vsplam-demo.mcap"


CONFIG_OPTIONS = {
    "fps": "fps",
    "image_format": "image_format",
    "depth": "write_depth",
    "seed": "seed",
    "color": "render.color",
    "noise": "render.noise_sigma",
    "vignetting": "render.vignetting",
    "gain_sigma": "render.gain_sigma",
    "exposure": "render.exposure_s",
    "rolling_shutter": "render.rolling_shutter",
    "focal_error": "focal_error",
}
"""Option dest -> the field of the config's ``sim:`` section (SimConfig) it overrides. These
options default to None (not given: the section's value, or the SimConfig default)."""


def _field(config, name: str):
    """The value of the dotted field ``name`` (``render.color``) of a config."""
    for part in name.split("."):
        config = getattr(config, part)
    return config


def _with_field(config, name: str, value):
    """``config`` with its dotted field ``name`` set to ``value``."""
    head, _, rest = name.partition(".")
    if rest:
        value = _with_field(getattr(config, head), rest, value)
    return dataclasses.replace(config, **{head: value})


TRAJECTORY_DEFAULTS = ("speed",)
"""Options whose default is TrajectorySpec's field of that name (shown in the help)."""


class _SimHelpFormatter(argparse.HelpFormatter):
    """Adds to the help of every option of ``CONFIG_OPTIONS`` its default, read from SimConfig
    when the help is shown (so that the parser does not import the simulator)."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help
        if text and action.dest in TRAJECTORY_DEFAULTS:
            from vsplam.datasets.sim.specs import TrajectorySpec

            return f"{text} (default: {getattr(TrajectorySpec, action.dest)})"
        name = CONFIG_OPTIONS.get(action.dest)
        if text and name is not None:
            from vsplam.datasets.sim.simulate import SimConfig

            default = _field(SimConfig(), name)
            if isinstance(default, bool):
                default = str(default).lower()
            text = f"{text} (default: {default}, or the config file's sim.{name})"
        return text


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sim", help="render a camera log of a synthetic world", formatter_class=_SimHelpFormatter
    )
    p.add_argument(
        "world", nargs="?", help="world YAML, 'demo', or KIND[:SEED] (room, corridor, open)"
    )
    p.add_argument(
        "--trajectory", help=f"TUM file, planning log (.mcap), or a pattern: {', '.join(PATTERNS)}"
    )
    p.add_argument(
        "--demo", action="store_true", help="the built-in default: demo world, 10 s circle"
    )
    p.add_argument(
        "-o", "--output", type=Path, help=f"log to write (default {DEMO_OUTPUT} with --demo)"
    )
    p.add_argument("--overwrite", action="store_true")
    p.add_argument(
        "--config",
        type=Path,
        metavar="FILE",
        help="vsplam config file; sim uses its sim: section, the options given override it "
        "(vsplam config --defaults prints every setting)",
    )
    p.add_argument(
        "--fps",
        type=FRAME_RATE,
        help="frame rate; duration x fps is at most the VSPLAM_MAX_SIM_FRAMES limit",
    )
    p.add_argument("--speed", type=between(0, 100, "m/s", lo_open=True), help="pattern speed, m/s")
    p.add_argument(
        "--center", type=floats("x,y"), help="pattern centre x,y (default: centre of the world)"
    )
    p.add_argument(
        "--radius",
        type=between(0, 1e6, "m", lo_open=True),
        help="pattern size, m (default: 0.3 x the world's smaller side)",
    )
    p.add_argument(
        "--duration",
        type=between(0, 1e6, "s", lo_open=True),
        help="keep only the first DURATION seconds",
    )
    p.add_argument(
        "--laps",
        type=POSITIVE_INT,
        default=1,
        help="times a closed pattern (circle, figure8) is driven without stopping",
    )
    p.add_argument(
        "--mount-height", type=between(0, 1e3, "m", lo_open=True), default=Mount().height
    )
    p.add_argument(
        "--mount-pitch",
        type=between(-math.pi / 2, math.pi / 2, "rad"),
        default=Mount().pitch,
        help="radians, down positive",
    )
    p.add_argument("--image-format", choices=("jpeg", "png", "raw"), help="image encoding")
    p.add_argument(
        "--depth", action=argparse.BooleanOptionalAction, help="also write z-depth images"
    )
    p.add_argument(
        "--color", action=argparse.BooleanOptionalAction, help="BGR images, surfaces tinted"
    )
    p.add_argument(
        "--noise",
        type=between(0, 255, "grey levels"),
        help="sensor noise sigma, grey levels",
    )
    p.add_argument("--vignetting", type=FRACTION, help="strength in [0, 1]")
    p.add_argument(
        "--gain-sigma",
        type=between(0, 10),
        help="exposure change per frame (log gain)",
    )
    p.add_argument(
        "--exposure",
        type=between(0, 10, "s"),
        help="exposure time for motion blur, s",
    )
    p.add_argument(
        "--rolling-shutter",
        type=READOUT,
        metavar="FRACTION",
        help="rolling-shutter readout, fraction of the frame interval (0: global shutter)",
    )
    p.add_argument(
        "--focal-error",
        type=between(-0.5, 0.5),
        metavar="FRACTION",
        help="the log's calibration has (1 + FRACTION) times the true focal length, unmarked",
    )
    p.add_argument("--seed", type=NON_NEGATIVE_INT, help="sensor noise seed")
    p.add_argument("--save-world", type=Path, help="also write the world description YAML here")


def _specs(args: argparse.Namespace):
    """(world spec, TrajectorySpec, output) from the options: with ``--demo``, the demo's
    world, trajectory, radius, duration and output for the ones not given."""
    from vsplam.datasets.errors import InputError
    from vsplam.datasets.sim.specs import DEMO_TRAJECTORY, DEMO_WORLD, TrajectorySpec

    if args.demo:
        world = args.world or DEMO_WORLD
        source = args.trajectory or DEMO_TRAJECTORY.source
        radius = DEMO_TRAJECTORY.radius if args.radius is None else args.radius
        duration = args.duration or DEMO_TRAJECTORY.duration
        output = args.output or Path(DEMO_OUTPUT)
    else:
        if not args.world or not args.trajectory or not args.output:
            raise InputError(None, "vsplam sim needs WORLD, --trajectory and -o (or --demo)")
        world, source, radius, duration, output = (
            args.world,
            args.trajectory,
            args.radius,
            args.duration,
            args.output,
        )
    trajectory = TrajectorySpec(
        source,
        radius=radius,
        speed=TrajectorySpec.speed if args.speed is None else args.speed,
        center=args.center,
        duration=duration,
        laps=args.laps,
        mount=Mount(height=args.mount_height, pitch=args.mount_pitch),
    )
    return world, trajectory, output


def _config(args: argparse.Namespace):
    """The SimConfig: the config file's ``sim:`` section (the defaults without a file), with
    the options given (``CONFIG_OPTIONS``) overriding it."""
    from vsplam.tools.config import load_config

    config = load_config(args.config).sim
    for dest, name in CONFIG_OPTIONS.items():
        value = getattr(args, dest)
        if value is not None:
            config = _with_field(config, name, value)
    return config


def run(args: argparse.Namespace) -> int:
    from vsplam.datasets.sim.specs import simulate_from_specs

    config = _config(args)  # a bad config file is an error before any other check
    world, trajectory, output = _specs(args)
    if args.config is not None:  # the config file is an input too
        from vsplam.datasets.fileio import refuse_input_as_output

        for out in (output, args.save_world):
            if out is not None:
                refuse_input_as_output(out, [args.config])
    rep = simulate_from_specs(
        world,
        trajectory,
        output,
        config=config,
        overwrite=args.overwrite,
        save_world=args.save_world,
    )
    print(
        f"{rep.output}: {rep.frames} frames, {rep.duration_s:.2f} s, camera path {rep.path_length_m:.2f} m"
    )
    return 0

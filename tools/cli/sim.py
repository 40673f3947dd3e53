"""``vsplam sim``: render a camera log of a synthetic world along a trajectory
(:func:`vsplam.datasets.sim.specs.simulate_from_specs`)."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from vsplam.datasets.sim.robot import PATTERNS, Mount
from vsplam.tools.options import (
    FRACTION,
    FRAME_RATE,
    NON_NEGATIVE_INT,
    READOUT,
    between,
    floats,
)

DEMO_OUTPUT = "vsplam-demo.mcap"


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sim", help="render a camera log of a synthetic world")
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
        "--fps",
        type=FRAME_RATE,
        default=30.0,
        help="frame rate; duration x fps is at most the VSPLAM_MAX_SIM_FRAMES limit",
    )
    p.add_argument(
        "--speed", type=between(0, 100, "m/s", lo_open=True), default=0.3, help="pattern speed, m/s"
    )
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
        "--mount-height", type=between(0, 1e3, "m", lo_open=True), default=Mount().height
    )
    p.add_argument(
        "--mount-pitch",
        type=between(-math.pi / 2, math.pi / 2, "rad"),
        default=Mount().pitch,
        help="radians, down positive",
    )
    p.add_argument("--image-format", choices=("jpeg", "png", "raw"), default="jpeg")
    p.add_argument("--depth", action="store_true", help="also write z-depth images")
    p.add_argument("--color", action="store_true")
    p.add_argument(
        "--noise",
        type=between(0, 255, "grey levels"),
        default=0.0,
        help="sensor noise sigma, grey levels",
    )
    p.add_argument("--vignetting", type=FRACTION, default=0.0, help="strength in [0, 1]")
    p.add_argument(
        "--gain-sigma",
        type=between(0, 10),
        default=0.0,
        help="exposure change per frame (log gain)",
    )
    p.add_argument(
        "--exposure",
        type=between(0, 10, "s"),
        default=0.0,
        help="exposure time for motion blur, s",
    )
    p.add_argument(
        "--rolling-shutter",
        type=READOUT,
        default=0.0,
        metavar="FRACTION",
        help="rolling-shutter readout, fraction of the frame interval (0: global shutter)",
    )
    p.add_argument("--seed", type=NON_NEGATIVE_INT, default=0, help="sensor noise seed")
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
        speed=args.speed,
        center=args.center,
        duration=duration,
        mount=Mount(height=args.mount_height, pitch=args.mount_pitch),
    )
    return world, trajectory, output


def _config(args: argparse.Namespace):
    from vsplam.datasets.sim.render import RenderConfig
    from vsplam.datasets.sim.simulate import SimConfig

    return SimConfig(
        fps=args.fps,
        image_format=args.image_format,
        write_depth=args.depth,
        seed=args.seed,
        render=RenderConfig(
            color=args.color,
            noise_sigma=args.noise,
            vignetting=args.vignetting,
            gain_sigma=args.gain_sigma,
            exposure_s=args.exposure,
            rolling_shutter=args.rolling_shutter,
        ),
    )


def run(args: argparse.Namespace) -> int:
    from vsplam.datasets.sim.specs import simulate_from_specs

    world, trajectory, output = _specs(args)
    rep = simulate_from_specs(
        world,
        trajectory,
        output,
        config=_config(args),
        overwrite=args.overwrite,
        save_world=args.save_world,
    )
    print(
        f"{rep.output}: {rep.frames} frames, {rep.duration_s:.2f} s, camera path {rep.path_length_m:.2f} m"
    )
    return 0

"""``vsplam sim``: render a camera log of a world along a trajectory."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from vsplam.datasets.errors import InputError
from vsplam.datasets.fileio import check_output
from vsplam.datasets.importers.tum import read_tum_trajectory
from vsplam.datasets.poses import interpolate_poses
from vsplam.datasets.sim.render import RenderConfig
from vsplam.datasets.sim.robot import PATTERNS, Mount, path_from_plan_log, pattern
from vsplam.datasets.sim.simulate import SimConfig, SimReport, simulate
from vsplam.datasets.sim.world import World, world_from_spec
from vsplam.datasets.trajectory import Trajectory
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


def _pattern_trajectory(
    world: World, name: str, args: argparse.Namespace, mount: Mount
) -> Trajectory:
    x0, y0, x1, y1 = world.bounds()
    if args.center is not None:
        center = args.center
    else:
        center = ((x0 + x1) / 2, (y0 + y1) / 2)
    radius = args.radius or 0.3 * min(x1 - x0, y1 - y0)
    return pattern(name, center, radius, args.speed).camera_trajectory(mount)


def trajectory_from_spec(
    spec: str, world: World, args: argparse.Namespace, mount: Mount
) -> Trajectory:
    if spec in PATTERNS:
        return _pattern_trajectory(world, spec, args, mount)
    path = Path(spec)
    if not path.is_file():
        raise InputError(path, f"trajectory not found (a file, or one of {', '.join(PATTERNS)})")
    if path.suffix == ".mcap":
        return path_from_plan_log(path).camera_trajectory(mount)
    traj = read_tum_trajectory(path)
    if len(traj) < 2:
        raise InputError(path, f"a trajectory needs at least two poses, the file has {len(traj)}")
    return traj


def truncate(traj: Trajectory, duration_s: float) -> Trajectory:
    """The first ``duration_s`` seconds of a trajectory, ending with the pose interpolated
    exactly at the cut."""
    end = int(traj.t_ns[0] + round(duration_s * 1e9))
    if end >= traj.t_ns[-1]:
        return traj
    keep = traj.t_ns < end
    T_end, _ = interpolate_poses(np.array([end]), traj.t_ns, traj.T_world_cam)
    return Trajectory(
        np.append(traj.t_ns[keep], end), np.concatenate([traj.T_world_cam[keep], T_end])
    )


def run_sim(args: argparse.Namespace) -> SimReport:
    if args.demo:
        world_spec, traj_spec = args.world or "demo", args.trajectory or "circle"
        duration = args.duration or 10.0
        output = args.output or Path(DEMO_OUTPUT)
        if args.radius is None:
            args.radius = 2.0
    else:
        if not args.world or not args.trajectory or not args.output:
            raise InputError(None, "vsplam sim needs WORLD, --trajectory and -o (or --demo)")
        world_spec, traj_spec, duration, output = (
            args.world,
            args.trajectory,
            args.duration,
            args.output,
        )
    inputs = [Path(world_spec), Path(traj_spec)]
    check_output(output, args.overwrite, inputs=inputs)
    if args.save_world:
        check_output(args.save_world, args.overwrite, inputs=[*inputs, output])
    world = world_from_spec(world_spec)
    if args.save_world:
        from vsplam.datasets.fileio import write_text_atomic

        write_text_atomic(args.save_world, world.to_yaml(), args.overwrite)
    mount = Mount(height=args.mount_height, pitch=args.mount_pitch)
    traj = trajectory_from_spec(traj_spec, world, args, mount)
    if duration is not None:
        traj = truncate(traj, duration)
    config = SimConfig(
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
    source = {"world": world_spec, "trajectory": traj_spec}
    return simulate(world, traj, output, config=config, overwrite=args.overwrite, source=source)


def format_report(rep: SimReport) -> str:
    return f"{rep.output}: {rep.frames} frames, {rep.duration_s:.2f} s, camera path {rep.path_length_m:.2f} m"

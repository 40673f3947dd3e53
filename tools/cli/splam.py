"""``vsplam splam``: the robot plans on the map vsplam builds while it drives a simulator
world (:func:`vsplam.tools.splam.splam`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from vsplam.tools.options import FRAME_RATE, comma_floats


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "splam", help="drive a simulated robot that plans on vsplam's own map as it goes"
    )
    p.add_argument("world", help="world YAML, demo, or KIND[:SEED] (room, corridor, open)")
    p.add_argument(
        "--start",
        required=True,
        help="x,y,theta (m, m, rad, world frame); the warm-up drive goes straight ahead",
    )
    p.add_argument(
        "--goal",
        required=True,
        help="x,y,theta (world frame; the robot is told it relative to its start), or 'auto': "
        "the best viewpoint of its map at the first plan",
    )
    p.add_argument("-o", "--output", required=True, type=Path, help="output folder")
    p.add_argument("--config", type=Path, help="vsplam config file (frontend, backend, planning)")
    p.add_argument("--fps", type=FRAME_RATE, default=30.0, help="frame rate (default 30)")
    p.add_argument("--overwrite", action="store_true")


def run(args: argparse.Namespace) -> int:
    from vsplam.datasets.sim.world import world_from_spec
    from vsplam.tools.config import load_config
    from vsplam.tools.splam import splam

    config = load_config(args.config)
    world = world_from_spec(args.world)
    start = comma_floats(args.start, "start", "x,y,theta")
    goal = None if args.goal == "auto" else comma_floats(args.goal, "goal", "x,y,theta")
    res = splam(
        world, start, goal, args.output, config=config, fps=args.fps, overwrite=args.overwrite
    )
    print(res.summary())
    return 0  # the outcome (reached or not, and why) is a result, in result.json too

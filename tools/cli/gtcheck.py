"""``vsplam gtcheck``: check a log's ground truth against its own colour and depth images."""

from __future__ import annotations

import argparse
from pathlib import Path

from vsplam.tools.options import POSITIVE_INT, floats


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "gtcheck",
        help="check a log's ground truth against its own colour and depth images",
        description="Fit the metric relative pose of (depth frame, depth frame + GAP) pairs by "
        "direct photometric alignment on the raw depth, and compare the translations with the "
        "ground truth's (and runs') per window of frames.",
    )
    p.add_argument("log", type=Path, help="log with /groundtruth/pose, images and /camera/depth")
    p.add_argument("--run", type=Path, action="append", default=[], help="a vsplam run output")
    p.add_argument(
        "--gap", type=POSITIVE_INT, default=5, help="frames between the two images of a pair"
    )
    p.add_argument("--window", type=POSITIVE_INT, default=100, help="frames per summary window")
    p.add_argument("--every", type=POSITIVE_INT, default=1, help="use every N-th depth image")
    p.add_argument(
        "--depth-offset",
        type=floats("X,Y,Z"),
        default=(0.0, 0.0, 0.0),
        metavar="X,Y,Z",
        help="colour camera centre in the depth camera frame, metres (7-Scenes: ~0.025,0,0)",
    )
    p.add_argument(
        "--gt-is-depth",
        action="store_true",
        help="the ground truth is the depth camera's pose (7-Scenes): move it by the offset",
    )
    p.add_argument("-o", "--output", type=Path, help="write every pair's fit as JSON")
    p.add_argument("--overwrite", action="store_true")


def run(args: argparse.Namespace) -> int:
    from vsplam.datasets.fileio import check_output
    from vsplam.tools.gtcheck import (
        CheckConfig,
        check_ground_truth,
        format_gtcheck,
        load_runs,
        write_json,
    )

    config = CheckConfig(
        gap=args.gap,
        window=args.window,
        every=args.every,
        depth_offset=args.depth_offset,
        gt_is_depth_camera=args.gt_is_depth,
    )
    if args.output:  # refuse an existing output before minutes of fitting
        check_output(args.output, args.overwrite, inputs=[args.log, *args.run])
    res = check_ground_truth(args.log, runs=load_runs(args.run), config=config)
    print(format_gtcheck(res))
    if args.output:
        print(write_json(res, args.output, args.overwrite))
    return 0

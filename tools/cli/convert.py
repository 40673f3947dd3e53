"""``vsplam convert``: turn a dataset into a vsplam log."""

from __future__ import annotations

import argparse
from pathlib import Path

from vsplam.tools.options import FRAME_RATE, floats


def add_parser(sub: argparse._SubParsersAction) -> None:
    from vsplam.datasets.importers import KINDS

    p = sub.add_parser("convert", help="turn a dataset into a vsplam log")
    p.add_argument("kind", help=f"dataset kind: {', '.join(KINDS)}")
    p.add_argument("src", type=Path, help="dataset folder (or file for video/ros2)")
    p.add_argument("-o", "--output", type=Path, required=True, help="log to write (.mcap)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output")
    p.add_argument("--calibration", type=Path, help="calibration YAML (images, video, tum)")
    p.add_argument("--fps", type=FRAME_RATE, help="frame rate (images, video, 7scenes)")
    p.add_argument("--recompress", choices=("png", "jpeg"), help="re-encode every image")
    p.add_argument("--rgb-list", type=Path, help="tum: image list (default SRC/rgb.txt)")
    p.add_argument(
        "--groundtruth", type=Path, help="tum: ground truth (default SRC/groundtruth.txt)"
    )
    p.add_argument("--poses", type=Path, help="kitti: poses file")
    p.add_argument("--camera", default="cam0", help="euroc: camera folder (cam0)")
    p.add_argument(
        "--intrinsics",
        type=floats("fx,fy,cx,cy"),
        help="7scenes: fx,fy,cx,cy overriding camera-intrinsics.txt (e.g. 525,525,320,240)",
    )
    p.add_argument("--image-topic", help="ros2: image topic (default: the first one)")
    p.add_argument("--gt-topic", help="ros2: PoseStamped ground-truth topic")
    p.add_argument(
        "--image-format", default="png", choices=("png", "jpeg"), help="video: frame encoding"
    )


def _kind_options(args: argparse.Namespace) -> dict:
    """The importer's keyword arguments for ``args.kind`` (each importer takes its own)."""
    return {
        "tum": {
            "rgb_list": args.rgb_list,
            "groundtruth": args.groundtruth,
            "calibration": args.calibration,
        },
        "euroc": {"camera": args.camera},
        "kitti": {"poses": args.poses},
        "7scenes": {"fps": 30.0 if args.fps is None else args.fps, "intrinsics": args.intrinsics},
        "images": {"calibration": args.calibration, "fps": 30.0 if args.fps is None else args.fps},
        "video": {
            "calibration": args.calibration,
            "fps": args.fps,
            "image_format": args.image_format,
        },
        "ros2": {"image_topic_name": args.image_topic, "gt_topic": args.gt_topic},
    }[args.kind]


def run(args: argparse.Namespace) -> int:
    from vsplam.datasets.fileio import check_output
    from vsplam.datasets.importers import importer

    fn = importer(args.kind)
    check_output(args.output, args.overwrite, inputs=[args.src])
    common = {"overwrite": args.overwrite}
    if args.kind != "video":
        common["recompress"] = args.recompress
    report = fn(args.src, args.output, **common, **_kind_options(args))
    print(report.summary())
    return 0

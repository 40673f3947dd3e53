"""``vsplam eval``: compare a run with ground truth (ATE/RPE, Q1-Q3, map); with ``-o``, a
report folder."""

from __future__ import annotations

import argparse
from pathlib import Path

from vsplam.tools.options import between


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="compare a run with ground truth (ATE/RPE, Q1-Q3, map)")
    p.add_argument("log", type=Path, help="output log of vsplam run (or of vsplam dense)")
    p.add_argument(
        "--gt",
        type=Path,
        help="log with /groundtruth/pose (the run's input); with --gt-file, the map's truth",
    )
    p.add_argument(
        "--gt-file",
        type=Path,
        metavar="REF.tum",
        help="reference trajectory, TUM (t tx ty tz qx qy qz qw, camera-to-world, the log's "
        "clock in seconds): the poses are compared with it instead of the log's ground truth",
    )
    p.add_argument(
        "--poses",
        choices=("refined", "online"),
        help="which estimate: /slam/pose_refined (re-solved after the final BA) or /slam/pose "
        "(as tracked); default the refined poses when the run has them",
    )
    p.add_argument("--align", default="sim3", choices=("sim3", "se3", "scale", "none"))
    p.add_argument(
        "--from",
        dest="t_from",
        type=between(0, 1e9, "s"),
        metavar="SECONDS",
        help="evaluate only the frames from this many seconds after the first ground-truth "
        "pose on (e.g. after a warm-up drive)",
    )
    p.add_argument(
        "-o", "--output", type=Path, help="report folder (metrics.json, summary.md, plots)"
    )
    p.add_argument("--overwrite", action="store_true")


def run(args: argparse.Namespace) -> int:
    from vsplam.datasets.errors import InputError
    from vsplam.datasets.fileio import check_output
    from vsplam.tools.evaluate import POSE_TOPICS, evaluate, format_eval, write_report

    if args.gt is None and args.gt_file is None:
        raise InputError(None, "give the ground truth: --gt LOG, --gt-file REF.tum, or both")
    inputs = [f for f in (args.log, args.gt, args.gt_file) if f is not None]
    if args.output:  # refuse an output that cannot be written before the work
        check_output(args.output, args.overwrite, inputs=inputs, folder=True)
    from vsplam.tools.dense_eval import is_dense_log

    if is_dense_log(args.log):
        if args.gt is None:
            raise InputError(args.log, "a dense map is evaluated against a log (--gt LOG)")
        return _dense(args)
    topic = None if args.poses is None else POSE_TOPICS[("refined", "online").index(args.poses)]
    res = evaluate(
        args.log,
        args.gt,
        args.align,
        from_start_s=args.t_from,
        gt_file=args.gt_file,
        pose_topic=topic,
    )
    print(format_eval(res))
    if args.output:
        print(write_report(res, args.output, args.overwrite))
    return 0


def _dense(args: argparse.Namespace) -> int:
    """A dense log (``vsplam dense``): accuracy, completeness and plane errors."""
    import json

    from vsplam.datasets.fileio import atomic_path
    from vsplam.tools.dense_eval import evaluate_dense

    res = evaluate_dense(args.log, args.gt)
    print(res.summary())
    if args.output:
        with atomic_path(args.output, args.overwrite, folder=True) as tmp:
            (tmp / "dense_metrics.json").write_text(json.dumps(res.to_dict(), indent=2) + "\n")
        print(args.output)
    return 0

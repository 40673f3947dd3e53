"""The ``vsplam`` command line: a parser, a ``run(args)`` that calls the library, and a
``main`` that turns vsplam errors into one-line messages and exit code 2."""

from __future__ import annotations

import argparse
import errno
import logging
import os
import sys
import warnings
from pathlib import Path

from vsplam.datasets import __version__
from vsplam.datasets.errors import VsplamError
from vsplam.tools.options import (
    FRAME_RATE,
    POSITIVE_INT,
    READOUT,
    OneLineParser,
    between,
    bounded_int,
    floats,
)

EXIT_USER_ERROR = 2
EXIT_BROKEN_PIPE = 128 + 13  # SIGPIPE


def _add_convert(sub: argparse._SubParsersAction) -> None:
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


def _add_parsers() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="vsplam", description=__doc__)
    parser.add_argument("--version", action="version", version=f"vsplam {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_convert(sub)
    p = sub.add_parser("info", help="what a log holds")
    p.add_argument("log", type=Path)
    p = sub.add_parser("recover", help="rewrite the readable part of a damaged log")
    p.add_argument("log", type=Path)
    p.add_argument("-o", "--output", type=Path, required=True)
    p.add_argument("--overwrite", action="store_true")
    p = sub.add_parser("export", help="export trajectory or map (TUM, KITTI, COLMAP, PLY)")
    p.add_argument("log", type=Path)
    p.add_argument("--format", required=True, choices=("tum", "kitti", "colmap", "ply"))
    p.add_argument("-o", "--output", type=Path, required=True, help="file (folder for colmap)")
    p.add_argument("--topic", help="pose topic (default /slam/pose, else /groundtruth/pose)")
    p.add_argument("--overwrite", action="store_true")
    p = sub.add_parser("run", help="track and map a camera log (frontend + bundle adjustment)")
    p.add_argument("log", type=Path)
    p.add_argument("-o", "--output", type=Path, required=True)
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--config", type=Path, help="YAML with 'frontend:' and/or 'backend:' sections")
    p.add_argument("--no-ba", action="store_true", help="frontend only (no bundle adjustment)")
    p.add_argument(
        "--refine-intrinsics",
        choices=("none", "focal", "focal_pp", "all"),
        help="in the final global BA",
    )
    p.add_argument("--covariance", action="store_true", help="write keyframe pose covariances")
    p.add_argument(
        "--rolling-shutter",
        type=READOUT,
        metavar="FRACTION",
        help="rolling-shutter readout, fraction of the frame interval (0: global shutter)",
    )
    p.add_argument("--max-frames", type=POSITIVE_INT, help="stop after this many frames")
    p = sub.add_parser("eval", help="compare a run with ground truth (ATE/RPE, Q1-Q3, map)")
    p.add_argument("log", type=Path, help="output log of vsplam run")
    p.add_argument(
        "--gt", type=Path, required=True, help="log with /groundtruth/pose (the run's input)"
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
    p = sub.add_parser("compare", help="runs side by side (ATE, RPE, Q1-Q3, breaks)")
    p.add_argument("runs", type=Path, nargs="+")
    p.add_argument("--gt", type=Path, help="ground-truth log (default: each run's input)")
    p.add_argument("--align", default="sim3", choices=("sim3", "se3", "scale", "none"))
    from vsplam.tools import experiment_cli, plan_cli, sim_cli

    plan_cli.add_parser(sub)
    sim_cli.add_parser(sub)
    experiment_cli.add_parsers(sub)
    p = sub.add_parser("sheet", help="a PNG contact sheet of a log's images")
    p.add_argument("log", type=Path)
    p.add_argument("-o", "--output", type=Path, required=True)
    p.add_argument("--count", type=POSITIVE_INT, default=12, help="number of frames, evenly spaced")
    p.add_argument("--overwrite", action="store_true")
    p = sub.add_parser("bench", help="benchmarks (figures and ratios against a peer)")
    p.add_argument("which", choices=("io", "sim", "run", "ba", "plan", "sfm"))
    p.add_argument("--frames", type=bounded_int(1, 10_000), default=300)
    p.add_argument("--repeats", type=bounded_int(1, 1000), default=5)
    p.add_argument(
        "--log",
        type=Path,
        help="bench run/sfm: the camera log (default: 7-Scenes if present, else the demo)",
    )
    p.add_argument("--step", type=POSITIVE_INT, default=2, help="bench sfm: every STEP-th frame")
    p.add_argument("--refine-focal", action="store_true", help="bench sfm: refine the focal")
    p.add_argument(
        "--rolling-shutter", type=READOUT, default=0.0, help="bench sfm: readout for vsplam run"
    )
    return parser


def build_parser() -> argparse.ArgumentParser:
    return _add_parsers()


def _convert(args: argparse.Namespace) -> int:
    from vsplam.datasets.fileio import check_output
    from vsplam.datasets.importers import importer

    fn = importer(args.kind)
    check_output(args.output, args.overwrite, inputs=[args.src])
    common = {"overwrite": args.overwrite}
    if args.kind != "video":
        common["recompress"] = args.recompress
    kind_args = {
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
    report = fn(args.src, args.output, **common, **kind_args)
    print(report.summary())
    return 0


def _info(args: argparse.Namespace) -> int:
    from vsplam.datasets.log.info import log_info
    from vsplam.tools.report import format_info

    info = log_info(args.log)
    print(format_info(info))
    return 1 if info.damage else 0


def _recover(args: argparse.Namespace) -> int:
    from vsplam.datasets.log.recover import recover_log

    rep = recover_log(args.log, args.output, overwrite=args.overwrite)
    for d in rep.damage:
        print(f"damage: {d}")
    print(f"{rep.output}: {rep.messages} messages recovered from {rep.source}")
    if rep.complete:
        return 0
    print(
        f"vsplam: {len(rep.damage)} damaged part(s) of {rep.source} skipped; "
        f"{rep.messages} messages kept",
        file=sys.stderr,
    )
    return 1


def _export(args: argparse.Namespace) -> int:
    from vsplam.tools.export import export_log

    out = export_log(args.log, args.format, args.output, topic=args.topic, overwrite=args.overwrite)
    print(out)
    return 0


def _bench(args: argparse.Namespace) -> int:
    if args.which == "io":
        from vsplam.tools import bench_io

        print(bench_io.format_result(bench_io.run(frames=args.frames, repeats=args.repeats)))
    elif args.which == "ba":
        from vsplam.tools import bench_ba

        print(bench_ba.format_result(bench_ba.run(repeats=min(args.repeats, 3))))
    elif args.which == "plan":
        from vsplam.tools import bench_plan

        print(bench_plan.format_result(bench_plan.run(pairs=min(args.frames, 50))))
    elif args.which == "sfm":
        from vsplam.tools import bench_sfm

        result = bench_sfm.run(args.log, args.step, args.refine_focal, args.rolling_shutter)
        print(bench_sfm.format_result(result))
    elif args.which == "run":
        from vsplam.tools import bench_run

        print(bench_run.format_result(bench_run.run(args.log)))
    else:
        from vsplam.tools import bench_sim

        print(bench_sim.format_result(bench_sim.run(frames=args.frames, repeats=args.repeats)))
    return 0


def _run(args: argparse.Namespace) -> int:
    from vsplam.tools.run import load_configs, run_log

    frontend_cfg, backend_cfg = load_configs(args.config)
    if args.rolling_shutter is not None:
        frontend_cfg = frontend_cfg.with_rolling_shutter(args.rolling_shutter)
    if args.refine_intrinsics or args.covariance:
        from dataclasses import replace

        from vsplam.backend.config import BAConfig

        backend_cfg = replace(
            backend_cfg or BAConfig(),
            refine_intrinsics=args.refine_intrinsics or "none",
            covariance=args.covariance,
        )
    backend = None
    if args.no_ba:
        from vsplam.frontend.interface import NoBackend

        backend = NoBackend()
    elif backend_cfg is not None:
        from vsplam.backend.backend import GtsamBackend

        backend = GtsamBackend(backend_cfg)
    bar = None
    if sys.stderr.isatty():
        from tqdm import tqdm

        bar = tqdm(unit="frame", file=sys.stderr)

    def progress(done: int, total: int) -> None:
        if bar is not None:
            bar.total = total
            bar.update(done - bar.n)

    try:
        report = run_log(
            args.log,
            args.output,
            config=frontend_cfg,
            backend=backend,
            overwrite=args.overwrite,
            max_frames=args.max_frames,
            progress=progress,
        )
    finally:
        if bar is not None:
            bar.close()
    print(report.summary())
    if report.refined_camera is not None:
        c = report.refined_camera
        coeffs = f" {c.distortion} {', '.join(f'{k:.4f}' for k in c.coeffs)}" if c.coeffs else ""
        print(
            f"refined intrinsics: fx={c.fx:.2f} fy={c.fy:.2f} cx={c.cx:.2f} cy={c.cy:.2f}{coeffs}"
        )
    return 0


def _eval(args: argparse.Namespace) -> int:
    from vsplam.datasets.fileio import check_output
    from vsplam.tools.evaluate import evaluate, format_eval, write_report

    if args.output:  # refuse an output that cannot be written before the work
        check_output(args.output, args.overwrite, inputs=[args.log, args.gt], folder=True)
    res = evaluate(args.log, args.gt, args.align, from_start_s=args.t_from)
    print(format_eval(res))
    if args.output:
        print(write_report(res, args.output, args.overwrite))
    return 0


def _gtcheck(args: argparse.Namespace) -> int:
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


def _compare(args: argparse.Namespace) -> int:
    from vsplam.tools.evaluate import compare_runs

    print(compare_runs(args.runs, args.gt, args.align))
    return 0


def _plan(args: argparse.Namespace) -> int:
    from vsplam.tools.plan_cli import run_plan

    _, info = run_plan(args)
    line = f"{args.output}: {info['planner']} path {info['length_m']:.2f} m in {info['duration_s']:.2f} s"
    line += f", solved in {info['solve_ms']:.0f} ms"
    if "phi_rad_per_m" in info:
        line += f", phi {info['phi_rad_per_m']:.2f} rad/m"
        line += f", largest violation of (7) {100 * info['max_violation_of_phi']:.2f}% of phi"
    print(line)
    return 0


def _sim(args: argparse.Namespace) -> int:
    from vsplam.tools import sim_cli

    print(sim_cli.format_report(sim_cli.run_sim(args)))
    return 0


def _sheet(args: argparse.Namespace) -> int:
    from vsplam.tools.sheet import contact_sheet

    print(contact_sheet(args.log, args.output, count=args.count, overwrite=args.overwrite))
    return 0


def _experiment(args: argparse.Namespace) -> int:
    from vsplam.tools.experiment_cli import run_experiment_cmd

    return run_experiment_cmd(args)


def _demo(args: argparse.Namespace) -> int:
    from vsplam.tools.experiment_cli import run_demo

    return run_demo(args)


COMMANDS = {
    "convert": _convert,
    "info": _info,
    "recover": _recover,
    "export": _export,
    "bench": _bench,
    "sim": _sim,
    "run": _run,
    "eval": _eval,
    "compare": _compare,
    "gtcheck": _gtcheck,
    "plan": _plan,
    "sheet": _sheet,
    "experiment": _experiment,
    "demo": _demo,
}


def run(args: argparse.Namespace) -> int:
    """Run a parsed command; returns the exit code."""
    return COMMANDS[args.command](args)


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    print(f"vsplam: warning: {message}", file=sys.stderr)


def _quiet_stdout() -> None:
    """Point stdout at /dev/null after a broken pipe, so that the interpreter's final flush
    does not fail again (as the Python documentation on SIGPIPE recommends)."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):  # stdout is not a file (e.g. captured in-process)
        pass


_WRITE_ERRNOS = {errno.EROFS, errno.ENOSPC, errno.EDQUOT, errno.EFBIG}


def _os_error_line(exc: OSError, args: argparse.Namespace) -> str | None:
    """The one-line message for an OSError that names a file, or that a write to the
    command's output raised (disk full, read-only filesystem); None for any other."""
    output = getattr(args, "output", None)
    output = Path(output) if output is not None else None
    reason = exc.strerror or str(exc)
    if exc.filename is None:
        if exc.errno in _WRITE_ERRNOS and output is not None:
            return f"{output}: cannot write ({reason})"
        return None
    path = Path(os.fsdecode(exc.filename))
    if output is not None and exc.errno in (errno.EEXIST, errno.ENOTDIR):
        blocker = next((p for p in output.parents if p.exists() and not p.is_dir()), None)
        if blocker is not None:
            return f"{output}: cannot write: {blocker} is a file, not a folder"
    name = str(path) if exc.filename2 is None else f"{path} -> {os.fsdecode(exc.filename2)}"
    if exc.errno in _WRITE_ERRNOS or (output is not None and _is_output(path, output)):
        return f"{name}: cannot write ({reason})"
    return f"{name}: {reason}"


def _is_output(path: Path, output: Path) -> bool:
    """Whether ``path`` is the output, one of its parents, a file inside it (a folder output)
    or a temporary file next to it."""
    path, output = path.absolute(), output.absolute()
    return (
        path == output
        or path in output.parents
        or path.is_relative_to(output)
        or (path.parent == output.parent and output.name in path.name)
    )


def main(argv: list[str] | None = None) -> int:
    """Parse ``argv`` and run the command. Returns the exit code: 0 on success, 2 for a user
    error (one line ``vsplam: error: ...`` on stderr: a bad option value, a bad input, an output
    that cannot be written), 130 on Ctrl-C and 143 on SIGTERM (the partial outputs are
    finished first), 141 when stdout is a pipe that was closed (``vsplam info LOG | head``)."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # --help, --version, or a one-line usage error
        return exc.code if isinstance(exc.code, int) else EXIT_USER_ERROR
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING,
        format="vsplam: %(levelname)s: %(message)s",
    )
    warnings.showwarning = _show_warning
    from vsplam.tools.signals import EXIT_TERMINATED, Terminated, sigterm_as_interrupt

    try:
        with sigterm_as_interrupt():
            code = run(args)
            sys.stdout.flush()
        return code
    except VsplamError as exc:
        print(f"vsplam: error: {exc}", file=sys.stderr)
        return EXIT_USER_ERROR
    except Terminated:
        print("vsplam: terminated", file=sys.stderr)
        return EXIT_TERMINATED
    except KeyboardInterrupt:
        print("vsplam: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        _quiet_stdout()
        return EXIT_BROKEN_PIPE
    except OSError as exc:
        line = _os_error_line(exc, args)
        if line is None:
            raise
        print(f"vsplam: error: {line}", file=sys.stderr)
        return EXIT_USER_ERROR


if __name__ == "__main__":
    sys.exit(main())

"""``vsplam run``: track and map a camera log (frontend + bundle adjustment)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vsplam.tools.options import POSITIVE_INT, READOUT


def add_parser(sub: argparse._SubParsersAction) -> None:
    from vsplam.backend.config import Intrinsics

    p = sub.add_parser("run", help="track and map a camera log (frontend + bundle adjustment)")
    p.add_argument("log", type=Path)
    p.add_argument("-o", "--output", type=Path, required=True)
    p.add_argument("--overwrite", action="store_true")
    p.add_argument(
        "--config",
        type=Path,
        metavar="FILE",
        help="vsplam config file; run uses its frontend: and backend: sections "
        "(vsplam config --defaults prints every setting)",
    )
    p.add_argument("--no-ba", action="store_true", help="frontend only (no bundle adjustment)")
    p.add_argument(
        "--refine-intrinsics",
        choices=[str(i) for i in Intrinsics],
        help="which calibration parameters BA refines, online over the first keyframes and "
        "in the final BA; auto: the focal length when the log marks its calibration "
        "approximate (7-Scenes), else none (default: the config's backend.refine_intrinsics, "
        "auto)",
    )
    p.add_argument(
        "--covariance",
        action="store_true",
        help="write keyframe pose covariances (also: the config's backend.covariance)",
    )
    p.add_argument(
        "--rolling-shutter",
        type=READOUT,
        metavar="FRACTION",
        help="rolling-shutter readout, fraction of the frame interval (0: global shutter)",
    )
    p.add_argument("--max-frames", type=POSITIVE_INT, help="stop after this many frames")
    p.add_argument(
        "--map",
        type=Path,
        metavar="PRIOR.mcap",
        help="start in the map of an earlier run of the same camera (its output log; its "
        "input log gives the keyframe images): relocalise in it and extend it",
    )
    p.add_argument(
        "--dense",
        action="store_true",
        help="also the dense planar map of the final map (/slam/planes, /slam/dense_cloud; "
        "docs/dense.md)",
    )


def _backend(args: argparse.Namespace, backend_cfg):
    """The backend the options ask for: none (--no-ba), or bundle adjustment with the config
    file's ``backend:`` section and the options' changes."""
    if args.no_ba:
        from vsplam.frontend.interface import NoBackend

        return NoBackend()
    from dataclasses import replace

    from vsplam.backend.backend import GtsamBackend

    if args.refine_intrinsics:
        backend_cfg = replace(backend_cfg, refine_intrinsics=args.refine_intrinsics)
    if args.covariance:
        backend_cfg = replace(backend_cfg, covariance=True)
    return GtsamBackend(backend_cfg)


def run(args: argparse.Namespace) -> int:
    from vsplam.tools.config import load_config
    from vsplam.tools.run import run_log

    config = load_config(args.config)  # its other sections are checked, not used
    if args.config is not None:  # the config file is an input too
        from vsplam.datasets.fileio import refuse_input_as_output

        refuse_input_as_output(args.output, [args.config])
    frontend_cfg = config.frontend
    if args.rolling_shutter is not None:
        frontend_cfg = frontend_cfg.with_rolling_shutter(args.rolling_shutter)
    backend = _backend(args, config.backend)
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
            dense=args.dense,
            prior_map=args.map,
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

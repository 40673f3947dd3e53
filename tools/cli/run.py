"""``vsplam run``: track and map a camera log (frontend + bundle adjustment)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vsplam.tools.options import POSITIVE_INT, READOUT


def add_parser(sub: argparse._SubParsersAction) -> None:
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


def _backend(args: argparse.Namespace, backend_cfg):
    """The backend the options ask for: none (--no-ba), one with the file's configuration
    and the options' changes, or None for the default."""
    if args.refine_intrinsics or args.covariance:
        from dataclasses import replace

        from vsplam.backend.config import BAConfig

        backend_cfg = replace(
            backend_cfg or BAConfig(),
            refine_intrinsics=args.refine_intrinsics or "none",
            covariance=args.covariance,
        )
    if args.no_ba:
        from vsplam.frontend.interface import NoBackend

        return NoBackend()
    if backend_cfg is not None:
        from vsplam.backend.backend import GtsamBackend

        return GtsamBackend(backend_cfg)
    return None


def run(args: argparse.Namespace) -> int:
    from vsplam.tools.run import load_configs, run_log

    frontend_cfg, backend_cfg = load_configs(args.config)
    if args.rolling_shutter is not None:
        frontend_cfg = frontend_cfg.with_rolling_shutter(args.rolling_shutter)
    backend = _backend(args, backend_cfg)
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

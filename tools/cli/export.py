"""``vsplam export``: a log's trajectory or map as TUM, KITTI, COLMAP or PLY."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    from vsplam.tools.export import PLY_MAPS

    p = sub.add_parser("export", help="export trajectory or map (TUM, KITTI, COLMAP, PLY)")
    p.add_argument("log", type=Path)
    p.add_argument("--format", required=True, choices=("tum", "kitti", "colmap", "ply"))
    p.add_argument(
        "-o",
        "--output",
        type=Path,
        required=True,
        help="file (folder for colmap; for the dense ply map the mesh, and the dense points "
        "go to OUTPUT with suffix .cloud.ply)",
    )
    p.add_argument("--topic", help="pose topic (default /slam/pose, else /groundtruth/pose)")
    p.add_argument(
        "--map",
        choices=PLY_MAPS,
        default=PLY_MAPS[0],
        help="the map --format ply writes: the dense planar map (mesh and dense points) or "
        "the sparse map points (default auto: the dense map when the log has one)",
    )
    p.add_argument("--overwrite", action="store_true")


def run(args: argparse.Namespace) -> int:
    from vsplam.tools.export import export_log_files

    written = export_log_files(
        args.log,
        args.format,
        args.output,
        topic=args.topic,
        overwrite=args.overwrite,
        map_kind=args.map,
    )
    for path in written:
        print(path)
    return 0

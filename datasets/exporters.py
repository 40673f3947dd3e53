"""Exports for the ecosystem: TUM and KITTI trajectories (evo reads both), COLMAP models
(through pycolmap), PLY point clouds, and the dense planar map as a PLY mesh and a PLY point
cloud. Every export is written atomically.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vsplam.datasets.camera import CameraModel
from vsplam.datasets.errors import InputError
from vsplam.datasets.fileio import atomic_path, write_text_atomic
from vsplam.datasets.mapdata import MapSnapshot
from vsplam.datasets.planes import DenseMap
from vsplam.datasets.poses import invert_transform, xyz_quat_xyzw_from_transform
from vsplam.datasets.trajectory import Trajectory

EXPORT_FORMATS = ("tum", "kitti", "colmap", "ply")


def format_tum(traj: Trajectory) -> str:
    """TUM lines ``t tx ty tz qx qy qz qw`` (t in seconds with 9 decimals, exact)."""
    xyz, q = xyz_quat_xyzw_from_transform(traj.T_world_cam)
    lines = []
    for t, p, qq in zip(traj.t_ns, xyz, q, strict=True):
        secs = f"{t // 1_000_000_000}.{t % 1_000_000_000:09d}"
        lines.append(secs + " " + " ".join(f"{v:.9f}" for v in (*p, *qq)))
    return "\n".join(lines) + ("\n" if lines else "")


def format_kitti(traj: Trajectory) -> str:
    """KITTI lines: the top 3x4 of each pose, row-major (no timestamps)."""
    rows = traj.T_world_cam[:, :3, :].reshape(-1, 12)
    return "".join(" ".join(f"{v:.9e}" for v in r) + "\n" for r in rows)


def export_tum(traj: Trajectory, path: str | Path, overwrite: bool = False) -> Path:
    return write_text_atomic(path, format_tum(traj), overwrite)


def export_kitti(traj: Trajectory, path: str | Path, overwrite: bool = False) -> Path:
    """KITTI poses file, plus ``<path stem>.times.txt`` with the times in seconds."""
    path = Path(path)
    write_text_atomic(path, format_kitti(traj), overwrite)
    times = "".join(f"{t / 1e9:.9f}\n" for t in traj.t_ns)
    write_text_atomic(path.with_suffix(".times.txt"), times, overwrite)
    return path


def colmap_camera(cam: CameraModel, camera_id: int = 1):
    """A pycolmap.Camera. COLMAP puts pixel (0, 0) at the corner of the first pixel, vsplam
    at its centre, so the principal point moves by +0.5 px."""
    import pycolmap

    cx, cy = cam.cx + 0.5, cam.cy + 0.5
    if cam.distortion == "equidistant":
        model, params = "OPENCV_FISHEYE", [cam.fx, cam.fy, cx, cy, *cam.coeffs]
    elif cam.distortion == "plumb_bob" and cam.coeffs[4] != 0.0:
        model, params = "FULL_OPENCV", [cam.fx, cam.fy, cx, cy, *cam.coeffs, 0.0, 0.0, 0.0]
    elif cam.distortion == "plumb_bob":
        model, params = "OPENCV", [cam.fx, cam.fy, cx, cy, *cam.coeffs[:4]]
    else:
        model, params = "PINHOLE", [cam.fx, cam.fy, cx, cy]
    return pycolmap.Camera(
        model=model, width=cam.width, height=cam.height, params=params, camera_id=camera_id
    )


def to_colmap(snap: MapSnapshot):
    """A pycolmap.Reconstruction of a map: one camera, posed keyframe images named
    ``<t_ns>.png``, and points with their tracks (observations)."""
    import pycolmap

    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(colmap_camera(snap.camera, 1))
    kf, obs = snap.keyframes, snap.observations
    image_of_kf = {int(k): i + 1 for i, k in enumerate(kf.ids)}
    point2d_index: dict[tuple[int, int], int] = {}  # (keyframe id, row in obs) -> point2D idx
    for row, k in enumerate(kf.ids):
        mask = obs.keyframe_ids == k
        rows = np.flatnonzero(mask)
        keypoints = obs.uv[rows] + 0.5
        for j, r in enumerate(rows):
            point2d_index[(int(k), int(r))] = j
        image = pycolmap.Image(
            name=f"{int(kf.t_ns[row])}.png",
            keypoints=keypoints,
            camera_id=1,
            image_id=image_of_kf[int(k)],
        )
        T_cam_world = invert_transform(kf.T_world_cam[row])
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(T_cam_world[:3, :]))
    order = np.argsort(obs.point_ids, kind="stable")
    starts = np.searchsorted(obs.point_ids[order], snap.points.ids)
    ends = np.searchsorted(obs.point_ids[order], snap.points.ids, side="right")
    for p in range(len(snap.points)):
        rows = order[starts[p] : ends[p]]
        elements = [
            pycolmap.TrackElement(
                image_of_kf[int(obs.keyframe_ids[r])],
                point2d_index[(int(obs.keyframe_ids[r]), int(r))],
            )
            for r in rows
        ]
        rec.add_point3D(snap.points.xyz_world[p], pycolmap.Track(elements), snap.points.rgb[p])
    return rec


def export_colmap(snap: MapSnapshot, folder: str | Path, overwrite: bool = False) -> Path:
    """Write a COLMAP text model (cameras.txt, images.txt, points3D.txt, ...) to ``folder``."""
    if len(snap.keyframes) == 0:
        raise InputError(None, "the map has no keyframes to export")
    rec = to_colmap(snap)
    with atomic_path(folder, overwrite, folder=True) as tmp:
        rec.write_text(str(tmp))
    return Path(folder)


_PLY_VERTEX = np.dtype([("p", "<f4", 3), ("c", "u1", 3)])
_PLY_FACE = np.dtype([("n", "u1"), ("i", "<i4", 3)])


def format_ply(
    xyz: np.ndarray,
    rgb: np.ndarray | None = None,
    faces: np.ndarray | None = None,
    comments: tuple[str, ...] = (),
) -> bytes:
    """Binary little-endian PLY with float x, y, z and uchar red, green, blue per vertex and,
    with ``faces`` ((T, 3) vertex indices), a face element of ``vertex_indices`` lists (uchar
    count, int indices): a triangle mesh."""
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    rgb = np.zeros((len(xyz), 3), np.uint8) if rgb is None else np.asarray(rgb, np.uint8)
    rec = np.zeros(len(xyz), dtype=_PLY_VERTEX)
    rec["p"], rec["c"] = xyz, rgb
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        + "".join(f"comment {c}\n" for c in comments)
        + f"element vertex {len(xyz)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\n"
    )
    body = rec.tobytes()
    if faces is not None:
        faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
        if len(faces) and (faces.min() < 0 or faces.max() >= len(xyz)):
            raise ValueError("face vertex indices out of range")
        frec = np.zeros(len(faces), dtype=_PLY_FACE)
        frec["n"], frec["i"] = 3, faces
        header += f"element face {len(faces)}\nproperty list uchar int vertex_indices\n"
        body += frec.tobytes()
    return (header + "end_header\n").encode("ascii") + body


def _ply_header(data: bytes, path: str | Path) -> tuple[int, dict[str, int]]:
    """(offset of the body, {element name: count}) of a PLY written by :func:`format_ply`."""
    marker = b"end_header\n"
    if not data.startswith(b"ply\n") or marker not in data:
        raise InputError(path, "not a PLY file (no ply header)")
    end = data.index(marker) + len(marker)
    counts = {}
    for line in data[:end].decode("ascii", errors="replace").splitlines():
        words = line.split()
        if len(words) == 3 and words[0] == "element":
            counts[words[1]] = int(words[2])
    return end, counts


def read_ply(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read back a PLY written by :func:`format_ply`: (xyz (N, 3), rgb (N, 3)) of its
    vertices (of a mesh too)."""
    data = Path(path).read_bytes()
    end, counts = _ply_header(data, path)
    rec = np.frombuffer(data[end:], dtype=_PLY_VERTEX, count=counts.get("vertex", 0))
    return rec["p"].astype(np.float64), rec["c"].copy()


def read_ply_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read back a mesh written by :func:`format_ply` with faces: (xyz (N, 3), rgb (N, 3),
    faces (T, 3) int64; no faces for a point cloud)."""
    data = Path(path).read_bytes()
    end, counts = _ply_header(data, path)
    n, t = counts.get("vertex", 0), counts.get("face", 0)
    rec = np.frombuffer(data[end:], dtype=_PLY_VERTEX, count=n)
    frec = np.frombuffer(data[end + n * _PLY_VERTEX.itemsize :], dtype=_PLY_FACE, count=t)
    if t and np.any(frec["n"] != 3):
        raise InputError(path, "PLY faces are not all triangles")
    return rec["p"].astype(np.float64), rec["c"].copy(), frec["i"].astype(np.int64)


def export_ply(
    xyz: np.ndarray, path: str | Path, rgb: np.ndarray | None = None, overwrite: bool = False
) -> Path:
    with atomic_path(path, overwrite) as tmp:
        tmp.write_bytes(format_ply(xyz, rgb))
    return Path(path)


def dense_cloud_path(path: str | Path) -> Path:
    """Where :func:`export_dense_ply` writes the dense point cloud next to the mesh ``path``:
    ``map.ply`` -> ``map.cloud.ply``."""
    return Path(path).with_suffix(".cloud.ply")


def export_dense_ply(
    dense: DenseMap, path: str | Path, overwrite: bool = False
) -> tuple[Path, Path]:
    """The dense planar map as two PLY files, each written atomically: the mesh of its planes
    (:func:`vsplam.datasets.log.messages.dense_mesh`: vertices with the rasters' colours and
    triangles) at ``path``, and its dense points with their colours at
    :func:`dense_cloud_path`. Both are in the map frame of ``map<segment>``, in map units.
    Returns (mesh path, cloud path)."""
    from vsplam.datasets.log.messages import dense_mesh

    xyz, rgb, faces, _ = dense_mesh(dense)
    scale = "unknown" if dense.metres_per_unit is None else f"{dense.metres_per_unit:.9g}"
    notes = (
        f"vsplam dense planar map, frame map{dense.segment}",
        f"metres_per_unit {scale}",
    )
    cloud = dense_cloud_path(path)
    with atomic_path(cloud, overwrite) as tmp:
        tmp.write_bytes(format_ply(dense.points, dense.colors, comments=notes))
    with atomic_path(path, overwrite) as tmp:
        tmp.write_bytes(format_ply(xyz, rgb, faces, comments=notes))
    return Path(path), cloud

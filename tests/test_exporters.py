"""Exports: TUM/KITTI read by evo, COLMAP models loaded by pycolmap, PLY."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vsplam.datasets import exporters
from vsplam.datasets.camera import CameraModel
from vsplam.datasets.errors import OutputExistsError
from vsplam.datasets.mapdata import Keyframes, MapPoints, MapSnapshot, Observations
from vsplam.datasets.poses import invert_transform, make_transform, transform_points
from vsplam.datasets.trajectory import Trajectory


def _trajectory(n: int = 30) -> Trajectory:
    t = 1_341_847_980_722_988_000 + np.arange(n) * 33_333_333
    R = Rotation.from_euler(
        "zyx", np.c_[np.linspace(0, 1, n), np.linspace(0, 0.3, n), np.zeros(n)]
    ).as_matrix()
    return Trajectory(
        t, make_transform(R, np.c_[np.linspace(0, 2, n), np.sin(np.arange(n) / 5), np.zeros(n)])
    )


def test_tum_export_reads_back_in_evo(tmp_path: Path) -> None:
    from evo.tools import file_interface

    traj = _trajectory()
    path = exporters.export_tum(traj, tmp_path / "t.txt")
    evo_traj = file_interface.read_tum_trajectory_file(str(path))
    np.testing.assert_allclose(evo_traj.poses_se3, traj.T_world_cam, atol=1e-8)
    np.testing.assert_allclose(evo_traj.timestamps, traj.t_ns / 1e9, rtol=0, atol=1e-6)
    assert path.read_text().splitlines()[0].startswith("1341847980.722988000 ")


def test_kitti_export_reads_back_in_evo(tmp_path: Path) -> None:
    from evo.tools import file_interface

    traj = _trajectory()
    path = exporters.export_kitti(traj, tmp_path / "k.txt")
    evo_traj = file_interface.read_kitti_poses_file(str(path))
    np.testing.assert_allclose(evo_traj.poses_se3, traj.T_world_cam, atol=1e-8)
    assert len((tmp_path / "k.times.txt").read_text().splitlines()) == len(traj)


def _scene(cam: CameraModel) -> MapSnapshot:
    rng = np.random.default_rng(0)
    T = []
    for i in range(3):
        R = Rotation.from_euler("y", 0.1 * i).as_matrix()
        T.append(make_transform(R, [0.3 * i, 0.05 * i, 0.0]))
    T = np.array(T)
    pts = np.c_[rng.uniform(-2, 2, 40), rng.uniform(-1.5, 1.5, 40), rng.uniform(4, 8, 40)]
    obs_p, obs_k, obs_uv = [], [], []
    for k in range(3):
        uv, valid = cam.project(transform_points(invert_transform(T[k]), pts))
        ok = valid & cam.in_image(uv)
        for p in np.flatnonzero(ok):
            obs_p.append(p + 10)
            obs_k.append(k + 1)
            obs_uv.append(uv[p])
    kf = Keyframes(np.array([1, 2, 3]), np.array([0, 100, 200]), T, np.zeros(3))
    mp = MapPoints(
        np.arange(40) + 10,
        pts,
        np.ones(40),
        np.zeros(40),
        np.zeros((40, 2)),
        rng.integers(0, 255, (40, 3)),
    )
    obs = Observations(np.array(obs_p), np.array(obs_k), np.array(obs_uv), np.zeros(len(obs_p)))
    return MapSnapshot(0, cam, kf, mp, obs).check()


@pytest.mark.parametrize(
    "cam",
    [
        CameraModel(640, 480, 500, 505, 319.5, 239.5),
        CameraModel(
            640, 480, 500, 505, 310.2, 245.1, "plumb_bob", (-0.2, 0.05, 0.001, -0.002, 0.01)
        ),
        CameraModel(640, 480, 300, 301, 320.3, 240.9, "equidistant", (0.05, -0.01, 0.002, -0.0005)),
    ],
    ids=["pinhole", "plumb_bob", "equidistant"],
)
def test_colmap_model_loads_back_in_pycolmap_and_reprojects(
    tmp_path: Path, cam: CameraModel
) -> None:
    import pycolmap

    snap = _scene(cam)
    folder = exporters.export_colmap(snap, tmp_path / "model")
    rec = pycolmap.Reconstruction(str(folder))
    assert rec.num_reg_images() == 3 and rec.num_points3D() == len(snap.points)
    assert rec.compute_num_observations() == len(snap.observations)
    # Every observation reprojects onto its keypoint with COLMAP's own camera model:
    # this pins the pose direction (cam_from_world) and the half-pixel origin shift.
    errors = []
    for image in rec.images.values():
        camera = rec.cameras[image.camera_id]
        for p2d in image.points2D:
            if not p2d.has_point3D():
                continue
            X = rec.points3D[p2d.point3D_id].xyz
            uv = camera.img_from_cam(image.cam_from_world() * X)
            errors.append(np.linalg.norm(uv - p2d.xy))
    assert len(errors) == len(snap.observations) and max(errors) < 1e-6


def test_ply_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    xyz, rgb = rng.normal(size=(100, 3)), rng.integers(0, 255, (100, 3))
    path = exporters.export_ply(xyz, tmp_path / "m.ply", rgb)
    xyz2, rgb2 = exporters.read_ply(path)
    np.testing.assert_allclose(xyz2, xyz, atol=1e-6)
    np.testing.assert_array_equal(rgb2, rgb)
    with pytest.raises(OutputExistsError):
        exporters.export_ply(xyz, path)

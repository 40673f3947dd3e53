"""The same bundle adjustment through pycolmap (COLMAP's Ceres-based adjuster), as the peer
that ``vsplam bench ba`` measures the GTSAM backend against. Same residuals (pixels), same
robust loss (Huber on the residual norm), same gauge (constant keyframes), intrinsics fixed.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import pycolmap

from vsplam.backend.config import BAConfig, Kernel
from vsplam.datasets.exporters import to_colmap
from vsplam.datasets.mapdata import MapSnapshot
from vsplam.datasets.poses import invert_transform


@dataclass(frozen=True)
class PeerResult:
    T_world_cam: dict[int, np.ndarray]
    xyz_world: dict[int, np.ndarray]
    seconds: float
    solve_seconds: float


def colmap_bundle_adjust(
    snap: MapSnapshot, fixed_keyframes: list[int], config: BAConfig, iterations: int
) -> PeerResult:
    t0 = time.perf_counter()
    rec = to_colmap(snap)  # point3D ids are 1 + the row in snap.points
    for p3 in list(rec.point3D_ids()):
        if rec.points3D[p3].track.length() < 2:  # as in bundle_adjust: unconstrained
            rec.delete_point3D(p3)
    image_of_kf = {int(k): i + 1 for i, k in enumerate(snap.keyframes.ids)}
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = False
    options.refine_principal_point = False
    options.refine_extra_params = False
    options.print_summary = False
    ceres = options.ceres
    ceres.loss_function_type = {
        Kernel.HUBER: pycolmap.LossFunctionType.HUBER,
        Kernel.CAUCHY: pycolmap.LossFunctionType.CAUCHY,
        Kernel.NONE: pycolmap.LossFunctionType.TRIVIAL,
    }.get(config.kernel, pycolmap.LossFunctionType.TRIVIAL)
    ceres.loss_function_scale = config.kernel_threshold * config.pixel_sigma
    ceres.solver_options.max_num_iterations = iterations
    ceres.solver_options.num_threads = 1
    ba_config = pycolmap.BundleAdjustmentConfig()
    for image_id in rec.reg_image_ids():
        ba_config.add_image(image_id)
    for k in fixed_keyframes:
        ba_config.set_constant_rig_from_world_pose(rec.image(image_of_kf[int(k)]).frame_id)
    ba_config.set_constant_cam_intrinsics(1)
    t1 = time.perf_counter()
    adjuster = pycolmap.create_default_bundle_adjuster(options, ba_config, rec)
    adjuster.solve()
    t2 = time.perf_counter()
    poses = {}
    for k, i in image_of_kf.items():
        T_cw = np.eye(4)
        T_cw[:3, :4] = rec.image(i).cam_from_world().matrix()
        poses[k] = invert_transform(T_cw)
    pts = {
        int(snap.points.ids[p3 - 1]): np.asarray(rec.points3D[p3].xyz) for p3 in rec.point3D_ids()
    }
    return PeerResult(poses, pts, t2 - t0, t2 - t1)

"""Bundle Adjustment in the Large (BAL) problems: read them, write any vsplam map as one,
and solve them, so problems can be shared and compared with other solvers.

Reading, writing and the factor graph use GTSAM's own BAL support (``SfmData``,
``writeBAL``, ``sfmFactorGraph``). GTSAM's convention for BAL data, used here too: camera
poses T_world_cam with x right, y down, z forward; measurements relative to the image
centre with y down; one focal length and radial k1, k2 per camera.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import gtsam
import numpy as np

from vsplam.datasets.camera import CameraModel
from vsplam.datasets.errors import InputError
from vsplam.datasets.fileio import atomic_path
from vsplam.datasets.mapdata import MapSnapshot
from vsplam.datasets.poses import invert_transform

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BALProblem:
    """C cameras, P points, M observations (centred pixels, y down)."""

    T_world_cam: np.ndarray  # (C, 4, 4)
    focal: np.ndarray  # (C,)
    k1: np.ndarray  # (C,)
    k2: np.ndarray  # (C,)
    points: np.ndarray  # (P, 3)
    obs_camera: np.ndarray  # (M,)
    obs_point: np.ndarray  # (M,)
    obs_uv: np.ndarray  # (M, 2)

    def camera(self, c: int) -> CameraModel:
        """Camera ``c`` in centred pixels. BAL states no image size; the model's nominal size
        (the focal length, at least 2 px) only has to make the focal length plausible."""
        f = float(self.focal[c])
        side = max(2, math.ceil(abs(f)))
        return CameraModel(
            side,
            side,
            f,
            f,
            0.0,
            0.0,
            "plumb_bob",
            (float(self.k1[c]), float(self.k2[c]), 0.0, 0.0, 0.0),
        )

    def reprojection_errors(self) -> np.ndarray:
        """(M,) pixel errors of every observation, with vsplam's camera model."""
        err = np.empty(len(self.obs_uv))
        for c in range(len(self.focal)):
            sel = np.flatnonzero(self.obs_camera == c)
            T_cw = invert_transform(self.T_world_cam[c])
            uv, valid = self.camera(c).project(
                self.points[self.obs_point[sel]] @ T_cw[:3, :3].T + T_cw[:3, 3]
            )
            e = np.linalg.norm(uv - self.obs_uv[sel], axis=1)
            e[~valid] = np.inf
            err[sel] = e
        return err

    def to_sfm_data(self) -> gtsam.SfmData:
        sfm = gtsam.SfmData()
        for c in range(len(self.focal)):
            K = gtsam.Cal3Bundler(
                float(self.focal[c]), float(self.k1[c]), float(self.k2[c]), 0.0, 0.0
            )
            sfm.addCamera(gtsam.PinholeCameraCal3Bundler(gtsam.Pose3(self.T_world_cam[c]), K))
        order = np.argsort(self.obs_point, kind="stable")
        bounds = np.searchsorted(self.obs_point[order], np.arange(len(self.points) + 1))
        for p in range(len(self.points)):
            track = gtsam.SfmTrack(gtsam.Point3(self.points[p]))
            for r in order[bounds[p] : bounds[p + 1]]:
                track.addMeasurement(int(self.obs_camera[r]), gtsam.Point2(self.obs_uv[r]))
            sfm.addTrack(track)
        return sfm


def read_bal(path: str | Path) -> BALProblem:
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "BAL file not found")
    try:
        sfm = gtsam.SfmData.FromBalFile(str(path))
    except RuntimeError as exc:
        raise InputError(path, f"not a valid BAL file ({exc})") from None
    cams = [sfm.camera(c) for c in range(sfm.numberCameras())]
    if not cams:
        raise InputError(path, "BAL file has no cameras")
    obs_c, obs_p, obs_uv, pts = [], [], [], []
    for p in range(sfm.numberTracks()):
        tr = sfm.track(p)
        pts.append(np.asarray(tr.point3()))
        for m in range(tr.numberMeasurements()):
            c, uv = tr.measurement(m)
            obs_c.append(c)
            obs_p.append(p)
            obs_uv.append(np.asarray(uv))
    return BALProblem(
        np.array([c.pose().matrix() for c in cams]),
        np.array([c.calibration().fx() for c in cams]),
        np.array([c.calibration().k1() for c in cams]),
        np.array([c.calibration().k2() for c in cams]),
        np.array(pts).reshape(-1, 3),
        np.array(obs_c, np.int64),
        np.array(obs_p, np.int64),
        np.array(obs_uv).reshape(-1, 2),
    )


def write_bal(problem: BALProblem, path: str | Path, overwrite: bool = False) -> Path:
    with atomic_path(path, overwrite) as tmp:
        gtsam.writeBAL(str(tmp), problem.to_sfm_data())
    return Path(path)


def problem_from_map(snap: MapSnapshot) -> BALProblem:
    """A vsplam map as a BAL problem. BAL has one focal length and radial k1, k2 per camera:
    measurements are moved to the principal point, and for other distortions (or fx != fy)
    undistorted to the pinhole camera with focal length fx."""
    cam = snap.camera
    kf_index = {int(k): i for i, k in enumerate(snap.keyframes.ids)}
    pt_index = {int(p): i for i, p in enumerate(snap.points.ids)}
    obs = snap.observations
    uv = obs.uv
    k1 = k2 = 0.0
    exact = cam.fx == cam.fy and (
        cam.distortion == "none" or (cam.distortion == "plumb_bob" and not any(cam.coeffs[2:]))
    )
    if exact:
        if cam.distortion == "plumb_bob":
            k1, k2 = cam.coeffs[0], cam.coeffs[1]
        centred = uv - [cam.cx, cam.cy]
    else:
        log.warning(
            "BAL cannot express this camera exactly; measurements are undistorted (focal %.2f)",
            cam.fx,
        )
        xy = cam.unproject(uv)
        centred = xy * cam.fx
    n = len(snap.keyframes)
    return BALProblem(
        snap.keyframes.T_world_cam.copy(),
        np.full(n, cam.fx),
        np.full(n, k1),
        np.full(n, k2),
        snap.points.xyz_world.copy(),
        np.array([kf_index[int(k)] for k in obs.keyframe_ids], np.int64),
        np.array([pt_index[int(p)] for p in obs.point_ids], np.int64),
        centred,
    )


@dataclass(frozen=True)
class BALSolveResult:
    problem: BALProblem
    initial_rms_px: float
    final_rms_px: float
    iterations: int
    seconds: float


def solve_bal(problem: BALProblem, iterations: int = 50) -> BALSolveResult:
    """Bundle-adjust a BAL problem (cameras with their calibration, and points) with GTSAM's
    GeneralSFMFactor graph (``SfmData.sfmFactorGraph``)."""
    t0 = time.perf_counter()
    sfm = problem.to_sfm_data()
    graph = sfm.sfmFactorGraph()  # GeneralSFMFactors; camera 0 and point 0 fixed (gauge)
    values = gtsam.Values()
    for c in range(sfm.numberCameras()):  # GTSAM's BAL keys: cameras by index, points p<j>
        values.insert(c, sfm.camera(c))
    for p in range(sfm.numberTracks()):
        values.insert(gtsam.symbol("p", p), sfm.track(p).point3())
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(iterations)
    opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    result = opt.optimize()
    cams = [result.atPinholeCameraCal3Bundler(c) for c in range(sfm.numberCameras())]
    solved = BALProblem(
        np.array([c.pose().matrix() for c in cams]),
        np.array([c.calibration().fx() for c in cams]),
        np.array([c.calibration().k1() for c in cams]),
        np.array([c.calibration().k2() for c in cams]),
        np.array([result.atPoint3(gtsam.symbol("p", p)) for p in range(sfm.numberTracks())]),
        problem.obs_camera,
        problem.obs_point,
        problem.obs_uv,
    )

    def rms(e: np.ndarray) -> float:
        return float(np.sqrt(np.mean(e[np.isfinite(e)] ** 2)))

    return BALSolveResult(
        solved,
        rms(problem.reprojection_errors()),
        rms(solved.reprojection_errors()),
        opt.iterations(),
        time.perf_counter() - t0,
    )

"""Bundle adjustment on synthetic scenes with known answers."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vsplam.backend.ba import bundle_adjust, reprojection_errors
from vsplam.backend.backend import GtsamBackend
from vsplam.backend.config import BAConfig
from vsplam.backend.graph import L, X, calibration, robust_noise
from vsplam.datasets.camera import CameraModel
from vsplam.datasets.mapdata import Keyframes, MapPoints, MapSnapshot, Observations
from vsplam.datasets.poses import invert_transform, make_transform

CAM = CameraModel(640, 480, 500.0, 505.0, 321.3, 238.7)
NOISE_PX = 1.0


def scene(
    n_kf: int = 10,
    n_pts: int = 400,
    outliers: float = 0.0,
    seed: int = 0,
    turn: float = 0.04,
    camera: CameraModel = CAM,
):
    """Keyframes on an arc looking at points 3-6 m away; observations (through ``camera``)
    with 1 px noise."""
    rng = np.random.default_rng(seed)
    T = []
    for k in range(n_kf):
        R = Rotation.from_euler("yx", [turn * k, 0.01 * k]).as_matrix()
        T.append(make_transform(R, [0.15 * k, 0.02 * np.sin(k), 0.01 * k]))
    T = np.array(T)
    P = np.c_[
        rng.uniform(-2.5, 3.5, n_pts), rng.uniform(-1.5, 1.5, n_pts), rng.uniform(3, 6, n_pts)
    ]
    obs_p, obs_k, obs_uv = [], [], []
    for k in range(n_kf):
        uv, valid = camera.project(
            P @ invert_transform(T[k])[:3, :3].T + invert_transform(T[k])[:3, 3]
        )
        ok = np.flatnonzero(valid & camera.in_image(uv))
        obs_p += ok.tolist()
        obs_k += [k] * len(ok)
        obs_uv.append(uv[ok] + rng.normal(0, NOISE_PX, (len(ok), 2)))
    obs_uv = np.concatenate(obs_uv)
    bad = rng.random(len(obs_uv)) < outliers
    obs_uv[bad] += rng.uniform(20, 60, (bad.sum(), 2)) * rng.choice([-1, 1], (bad.sum(), 2))
    truth = (T, P)
    # Perturbed initial values (keyframe 0 exact: it is the gauge).
    T0 = T.copy()
    for k in range(1, n_kf):
        dR = Rotation.from_rotvec(rng.normal(0, 0.01, 3)).as_matrix()
        # Keyframe 1 keeps its true distance to keyframe 0: that distance is the scale.
        dt = np.zeros(3) if k == 1 else rng.normal(0, 0.02, 3)
        T0[k] = make_transform(dR @ T[k, :3, :3], T[k, :3, 3] + dt)
    P0 = P + rng.normal(0, 0.05, P.shape)
    snap = MapSnapshot(
        0,
        CAM,
        Keyframes(np.arange(n_kf), np.arange(n_kf) * 10, T0, np.zeros(n_kf)),
        MapPoints(np.arange(n_pts), P0, np.zeros(n_pts), np.zeros(n_pts), np.zeros((n_pts, 2))),
        Observations(np.array(obs_p), np.array(obs_k), obs_uv, np.zeros(len(obs_p))),
    ).check()
    return snap, truth, bad


def pose_errors(T_est: np.ndarray, T_true: np.ndarray) -> np.ndarray:
    return np.linalg.norm(T_est[:, :3, 3] - T_true[:, :3, 3], axis=1)


def test_ba_reaches_the_noise_level_and_improves_poses() -> None:
    snap, (T, _P), _ = scene()
    n = len(snap.keyframes)
    res = bundle_adjust(
        snap, np.arange(1, n), np.array([0]), BAConfig(kernel="none"), 30, scale_pair=(0, 1)
    )
    assert res.status in ("converged", "max_iterations")
    assert res.initial_rms_px > 5 * NOISE_PX
    # 1 px per axis: the 2D error's RMS is sqrt(2) px, less the degrees of freedom BA absorbs
    # (6 per free pose, 3 per point, minus the fixed scale): E[rms^2] = 2 s^2 (1 - dof / 2M).
    dof = 6 * (n - 1) - 1 + 3 * len(snap.points)
    expected = np.sqrt(2 * NOISE_PX**2 * (1 - dof / (2 * res.observations)))
    assert res.final_rms_px == pytest.approx(expected, rel=0.05)
    before = pose_errors(snap.keyframes.T_world_cam[1:], T[1:])
    after = pose_errors(res.T_world_cam, T[1:])
    assert after.mean() < 0.3 * before.mean()


def test_gauge_and_scale_stay_fixed() -> None:
    snap, _, _ = scene()
    n = len(snap.keyframes)
    d0 = np.linalg.norm(snap.keyframes.T_world_cam[1, :3, 3] - snap.keyframes.T_world_cam[0, :3, 3])
    res = bundle_adjust(snap, np.arange(1, n), np.array([0]), BAConfig(), 30, scale_pair=(0, 1))
    d1 = np.linalg.norm(res.T_world_cam[0, :3, 3] - snap.keyframes.T_world_cam[0, :3, 3])
    assert d1 == pytest.approx(d0, abs=1e-3)
    assert 0 not in res.keyframe_ids  # the fixed keyframe is not returned as changed


def test_robust_kernel_resists_ten_percent_gross_outliers() -> None:
    snap, (T, _), bad = scene(outliers=0.10, seed=3)
    clean_snap, _, _ = scene(outliers=0.0, seed=3)
    n = len(snap.keyframes)
    clean = bundle_adjust(
        clean_snap, np.arange(1, n), np.array([0]), BAConfig(kernel="none"), 40, scale_pair=(0, 1)
    )
    err_clean = pose_errors(clean.T_world_cam, T[1:]).max()  # what 1 px noise alone allows
    robust = bundle_adjust(
        snap, np.arange(1, n), np.array([0]), BAConfig(kernel="huber"), 40, scale_pair=(0, 1)
    )
    plain = bundle_adjust(
        snap, np.arange(1, n), np.array([0]), BAConfig(kernel="none"), 40, scale_pair=(0, 1)
    )
    err_r = pose_errors(robust.T_world_cam, T[1:]).max()
    err_p = pose_errors(plain.T_world_cam, T[1:]).max()
    assert err_r < 4 * err_clean, f"robust BA pose error {err_r:.3f} m (clean {err_clean:.3f} m)"
    assert err_p > 3 * err_r, "without the kernel the outliers should move the poses"
    flagged = {tuple(x) for x in robust.outlier_observations.tolist()}
    obs = snap.observations
    true_bad = {
        (int(p), int(k)) for p, k in zip(obs.point_ids[bad], obs.keyframe_ids[bad], strict=True)
    }
    assert len(flagged & true_bad) > 0.9 * len(true_bad)


def test_graph_cost_equals_numpy_reprojection_errors() -> None:
    snap, _, _ = scene(n_kf=4, n_pts=60)
    cfg = BAConfig(kernel="none", pixel_sigma=1.5)
    cal = calibration(CAM)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    obs = snap.observations
    noise = robust_noise(cfg, cfg.pixel_sigma)
    for p, k, uv in zip(obs.point_ids.tolist(), obs.keyframe_ids.tolist(), obs.uv, strict=True):
        graph.add(cal.factor(gtsam.Point2(uv), noise, X(k), L(p), cal.K))
    for k, Tk in zip(snap.keyframes.ids.tolist(), snap.keyframes.T_world_cam, strict=True):
        values.insert(X(k), gtsam.Pose3(Tk))
    for p, P in zip(snap.points.ids.tolist(), snap.points.xyz_world, strict=True):
        values.insert(L(p), gtsam.Point3(P))
    e = reprojection_errors(
        snap,
        np.arange(len(obs)),
        {int(k): T for k, T in zip(snap.keyframes.ids, snap.keyframes.T_world_cam, strict=True)},
        {int(p): P for p, P in zip(snap.points.ids, snap.points.xyz_world, strict=True)},
    )
    assert graph.error(values) == pytest.approx(0.5 * np.sum((e / cfg.pixel_sigma) ** 2), rel=1e-9)


@pytest.mark.parametrize(
    "camera",
    [
        CameraModel(
            640, 480, 500, 505, 321.3, 238.7, "plumb_bob", (-0.2, 0.05, 0.001, -0.001, 0.0)
        ),
        CameraModel(640, 480, 300, 305, 321.3, 238.7, "equidistant", (0.05, -0.01, 0.002, -0.0005)),
    ],
    ids=["Cal3DS2", "Cal3Fisheye"],
)
def test_distorted_calibrations_project_like_the_camera_model(camera: CameraModel) -> None:
    cal = calibration(camera)
    rng = np.random.default_rng(0)
    P = np.c_[rng.uniform(-1, 1, 20), rng.uniform(-1, 1, 20), rng.uniform(2, 4, 20)]
    uv, _ = camera.project(P)
    cam = gtsam.PinholeCameraCal3DS2 if cal.model == "radtan" else gtsam.PinholeCameraCal3Fisheye
    g = cam(gtsam.Pose3(), cal.K)
    got = np.array([g.project(gtsam.Point3(p)) for p in P])
    np.testing.assert_allclose(got, uv, atol=1e-6)


def test_backend_update_removes_outliers_and_weak_points() -> None:
    snap, _, _bad = scene(outliers=0.05, seed=5)
    update = GtsamBackend(BAConfig(local_window=4)).on_keyframe(snap, int(snap.keyframes.ids[-1]))
    assert update is not None and len(update.keyframe_ids) >= 1
    assert len(update.removed_observations) > 0


def test_intrinsics_refinement_recovers_the_focal_length() -> None:
    from dataclasses import replace

    snap, (_T, _P), _ = scene(n_kf=12, n_pts=800, seed=7, turn=0.08)
    wrong = replace(CAM, fx=CAM.fx * 1.04, fy=CAM.fy * 1.04)  # a 4% wrong calibration
    bad = MapSnapshot(snap.t_ns, wrong, snap.keyframes, snap.points, snap.observations)
    n = len(snap.keyframes)
    res = bundle_adjust(
        bad,
        np.arange(1, n),
        np.array([0]),
        BAConfig(),
        60,
        scale_pair=(0, 1),
        refine_intrinsics="focal",
    )
    assert res.camera is not None
    # From 4% off to within 1.5% (focal length and depth trade off in a narrow view).
    assert res.camera.fx == pytest.approx(CAM.fx, rel=0.015) and res.camera.fy == pytest.approx(
        CAM.fy, rel=0.015
    )
    assert (res.camera.cx, res.camera.cy) == pytest.approx((wrong.cx, wrong.cy), abs=1e-3)  # held


def _applied(snap: MapSnapshot, update) -> MapSnapshot:
    """``snap`` with a backend's update applied (poses, points and calibration)."""
    from dataclasses import replace

    T = snap.keyframes.T_world_cam.copy()
    T[np.searchsorted(snap.keyframes.ids, update.keyframe_ids)] = update.T_world_cam
    xyz = snap.points.xyz_world.copy()
    xyz[np.searchsorted(snap.points.ids, update.point_ids)] = update.xyz_world
    return MapSnapshot(
        snap.t_ns,
        update.camera or snap.camera,
        replace(snap.keyframes, T_world_cam=T),
        replace(snap.points, xyz_world=xyz),
        snap.observations,
    )


SQUARE = CameraModel(640, 480, 500.0, 500.0, 320.0, 240.0)  # square pixels: one focal


def test_online_calibration_recovers_a_focal_length_10_percent_off() -> None:
    """With ``refine_intrinsics="focal"`` the backend's keyframe BA refines the calibration
    of a young map (one focal length for square pixels) and hands it to the tracker; once
    the estimate settles, or after ``online_intrinsics_keyframes``, it runs local BAs."""
    from dataclasses import replace

    snap, (_T, _P), _ = scene(n_kf=12, n_pts=800, seed=7, turn=0.08, camera=SQUARE)
    given = replace(SQUARE, fx=550.0, fy=550.0)  # 10% off
    bad = MapSnapshot(snap.t_ns, given, snap.keyframes, snap.points, snap.observations)
    backend = GtsamBackend(BAConfig(refine_intrinsics="focal", online_intrinsics_keyframes=3))
    update = backend.on_keyframe(bad, 11)
    assert update is not None and update.camera is not None
    assert update.camera.fx == update.camera.fy == pytest.approx(SQUARE.fx, rel=0.01)
    assert (update.camera.cx, update.camera.cy) == (SQUARE.cx, SQUARE.cy)
    assert len(update.keyframe_ids) == 11  # a global BA (keyframe 0 holds the gauge)
    # the map in the refined calibration: a second BA from it settles (step < 0.2%)
    refined = _applied(bad, update)
    second = backend.on_keyframe(refined, 11)
    assert second is not None and second.camera is not None
    assert abs(second.camera.fx / update.camera.fx - 1) < 0.002
    third = backend.on_keyframe(refined, 11)  # settled: a local BA, the calibration kept
    assert third is not None and third.camera is None
    assert len(third.keyframe_ids) < 11


def test_online_calibration_rejects_an_implausible_estimate() -> None:
    """An estimate further than ``max_intrinsics_change`` from the given calibration is
    refused (the map's update goes through, the calibration stays), and refinement ends."""
    from dataclasses import replace

    snap, _truth, _ = scene(n_kf=12, n_pts=800, seed=7, turn=0.08, camera=SQUARE)
    given = replace(SQUARE, fx=550.0, fy=550.0)
    bad = MapSnapshot(snap.t_ns, given, snap.keyframes, snap.points, snap.observations)
    backend = GtsamBackend(BAConfig(refine_intrinsics="focal", max_intrinsics_change=0.05))
    update = backend.on_keyframe(bad, 11)
    assert update is not None and update.camera is None and len(update.keyframe_ids) == 11
    assert backend.on_keyframe(bad, 11).camera is None


def test_auto_refines_the_focal_length_of_an_approximate_calibration_only() -> None:
    from vsplam.backend.config import Intrinsics

    backend = GtsamBackend()
    assert backend.config.refine_intrinsics is Intrinsics.AUTO
    assert backend.intrinsics is Intrinsics.NONE  # an exact calibration unless told
    backend.set_calibration_approximate(True)
    assert backend.intrinsics is Intrinsics.FOCAL
    fixed = GtsamBackend(BAConfig(refine_intrinsics="none"))
    fixed.set_calibration_approximate(True)
    assert fixed.intrinsics is Intrinsics.NONE  # an explicit choice stands
    snap, _truth, _ = scene(n_kf=4, n_pts=100)
    with pytest.raises(ValueError, match="auto"):
        bundle_adjust(snap, np.arange(1, 4), np.array([0]), BAConfig(), 5, (0, 1), "auto")


def test_refining_all_intrinsics_gives_an_undistorted_camera_its_distortion() -> None:
    """``refine_intrinsics="all"`` on a camera calibrated without distortion estimates
    radial-tangential coefficients (from zero) instead of refining the pinhole part only."""
    from dataclasses import replace

    true = replace(CAM, distortion="plumb_bob", coeffs=(-0.12, 0.03, 0.0, 0.0, 0.0))
    snap, _truth, _ = scene(n_kf=12, n_pts=800, seed=7, turn=0.08, camera=true)
    n = len(snap.keyframes)
    kw = dict(scale_pair=(0, 1))
    pinhole = bundle_adjust(snap, np.arange(1, n), np.array([0]), BAConfig(), 60, **kw)
    res = bundle_adjust(
        snap, np.arange(1, n), np.array([0]), BAConfig(), 60, refine_intrinsics="all", **kw
    )
    assert res.camera is not None and res.camera.distortion == "plumb_bob"
    assert res.camera.coeffs[0] == pytest.approx(-0.12, abs=0.02)
    # the pinhole model absorbs part of the distortion; the full model fits better
    assert res.final_rms_px < 0.95 * pinhole.final_rms_px


def test_covariances_are_symmetric_positive_definite() -> None:
    snap, _, _ = scene(n_kf=6, n_pts=200)
    res = bundle_adjust(
        snap, np.arange(1, 6), np.array([0]), BAConfig(), 20, scale_pair=(0, 1), covariance=True
    )
    assert set(res.covariances) == {1, 2, 3, 4, 5}
    for C in res.covariances.values():
        assert C.shape == (6, 6) and np.allclose(C, C.T, atol=1e-12)
        assert np.linalg.eigvalsh(C).min() > 0
    # Farther from the fixed keyframe, the position is less certain.
    assert np.trace(res.covariances[5][3:, 3:]) > np.trace(res.covariances[1][3:, 3:])


def test_final_update_carries_the_refined_camera_and_covariances() -> None:
    """The backend's final BA reaches the frontend through the sink's interface: the map's
    update, the refined calibration and the keyframe covariances."""
    from vsplam.backend.ba import BAStatus
    from vsplam.backend.backend import BAKind
    from vsplam.backend.config import Intrinsics
    from vsplam.frontend.interface import FinalUpdate, NoBackend

    snap, _, _ = scene(n_kf=6, n_pts=300)
    backend = GtsamBackend(BAConfig(refine_intrinsics="focal", covariance=True))
    assert backend.config.refine_intrinsics is Intrinsics.FOCAL
    final = backend.on_finish(snap)
    assert isinstance(final, FinalUpdate) and final.map is not None
    assert final.camera is not None and final.camera.fx != CAM.fx
    assert set(final.covariances) == {1, 2, 3, 4, 5}
    [(kind, res)] = backend.results
    assert kind == BAKind.GLOBAL == "global" and res.status != BAStatus.FAILED
    plain = GtsamBackend().on_finish(snap)
    assert plain.map is not None and plain.camera is None and plain.covariances is None
    one = MapSnapshot(0, CAM, Keyframes(np.zeros(1), np.zeros(1), np.eye(4)[None], np.zeros(1)))
    assert GtsamBackend().on_finish(one) == FinalUpdate()
    assert NoBackend().on_finish(snap) == FinalUpdate()


def test_ba_config_string_fields_are_enums() -> None:
    from vsplam.backend.config import Kernel, Ordering
    from vsplam.datasets.errors import ConfigError

    c = BAConfig(kernel="cauchy", ordering="COLAMD")
    assert c.kernel is Kernel.CAUCHY and c.ordering is Ordering.COLAMD and c.kernel == "cauchy"
    with pytest.raises(ConfigError, match=r"backend\.kernel must be one of"):
        BAConfig(kernel="l2")
    with pytest.raises(
        ConfigError, match=r"backend\.refine_intrinsics must be one of \('none', 'focal'"
    ):
        BAConfig(refine_intrinsics="principal")
    with pytest.raises(ValueError, match="refine_intrinsics must be one of"):
        bundle_adjust(
            scene(n_kf=3, n_pts=50)[0],
            np.arange(1, 3),
            np.zeros(1),
            BAConfig(),
            5,
            refine_intrinsics="fx",
        )


def test_bal_files_read_write_and_solve(tmp_path) -> None:
    from conftest import shared
    from vsplam.backend.bal import problem_from_map, read_bal, solve_bal, write_bal

    path = shared("gtsam_ba") / "examples/Data/dubrovnik-3-7-pre.txt"
    prob = read_bal(path)
    assert (len(prob.focal), len(prob.points), len(prob.obs_uv)) == (3, 7, 19)
    # Our camera model and GTSAM's Cal3Bundler agree on the projections.
    import gtsam

    sfm = gtsam.SfmData.FromBalFile(str(path))
    cam0 = sfm.camera(0)
    np.testing.assert_allclose(
        prob.camera(0).project(
            (prob.points[:1] @ invert_transform(prob.T_world_cam[0])[:3, :3].T)
            + invert_transform(prob.T_world_cam[0])[:3, 3]
        )[0][0],
        cam0.project(sfm.track(0).point3()),
        atol=1e-6,
    )
    solved = solve_bal(prob)
    assert solved.final_rms_px < 0.5 * solved.initial_rms_px
    out = write_bal(solved.problem, tmp_path / "solved.txt")
    again = read_bal(out)
    np.testing.assert_allclose(again.points, solved.problem.points, atol=1e-9)
    # Any vsplam map can be written as a BAL problem and read back unchanged.
    snap, _, _ = scene(n_kf=4, n_pts=50)
    bal = problem_from_map(snap)
    back = read_bal(write_bal(bal, tmp_path / "map.txt"))
    np.testing.assert_allclose(back.T_world_cam, bal.T_world_cam, atol=1e-9)
    a = np.lexsort((bal.obs_point, bal.obs_camera))
    b = np.lexsort((back.obs_point, back.obs_camera))
    np.testing.assert_allclose(back.obs_uv[b], bal.obs_uv[a], atol=1e-9)
    np.testing.assert_allclose(
        np.sort(back.reprojection_errors()), np.sort(bal.reprojection_errors()), atol=1e-6
    )


def test_noise_is_estimated_from_the_residuals() -> None:
    """Level-normalised Gaussian residuals of sigma 0.2 px give 0.2 px (the median radius of
    a 2-D Gaussian is 1.1774 sigma), within the configured bounds; off, the fixed value."""
    from vsplam.backend.ba import pixel_sigma

    rng = np.random.default_rng(0)
    levels = rng.integers(0, 4, 4000)
    err = np.linalg.norm(rng.normal(0, 0.2, (4000, 2)), axis=1) * 2.0**levels
    err[:40] = 50.0  # a few gross outliers do not move a median
    assert pixel_sigma(BAConfig(), err, levels) == pytest.approx(0.2, rel=0.05)
    assert pixel_sigma(BAConfig(min_pixel_sigma=0.5), err, levels) == 0.5
    assert pixel_sigma(BAConfig(pixel_sigma=0.1), err, levels) == 0.1
    assert pixel_sigma(BAConfig(estimate_sigma=False), err, levels) == 1.0
    assert pixel_sigma(BAConfig(), err[:5], levels[:5]) == 1.0  # too few to estimate


def test_a_ba_in_the_worker_process_gives_the_update_of_one_run_here() -> None:
    """submit() runs a keyframe's BA in the worker on the part of the map it adjusts: the
    update, and the order of the results, are those of on_keyframe, bit for bit."""
    snap, _, _ = scene(outliers=0.05, seed=5)
    kids = [9, 8, 9]  # two local BAs and a global one (global_every 3)
    config = BAConfig(local_window=4, global_every=3, refine_intrinsics="none")
    here, there = GtsamBackend(config), GtsamBackend(config)
    try:
        pending = [there.submit(snap, k) for k in kids]
        expected = [here.on_keyframe(snap, k) for k in kids]
        for p, e in zip(pending, expected, strict=True):
            got = p.result()
            assert got is not None and e is not None
            for f in ("keyframe_ids", "T_world_cam", "point_ids", "xyz_world", "removed_points"):
                assert np.array_equal(getattr(got, f), getattr(e, f)), f
            assert np.array_equal(got.removed_observations, e.removed_observations)
    finally:
        there.close()
    assert (
        [k for k, _ in there.results]
        == [k for k, _ in here.results]
        == [
            "local",
            "local",
            "global",
        ]
    )

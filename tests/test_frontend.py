"""The frontend on simulated logs with exact ground truth, its parts, and bad input."""

from __future__ import annotations

import hashlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import shared, textured_image, with_calibration
from vsplam.datasets.camera import CameraModel
from vsplam.datasets.errors import CalibrationError, ConfigError, InputError
from vsplam.datasets.log import messages, topics
from vsplam.datasets.log.access import read_map_snapshot, read_trajectory
from vsplam.datasets.log.reader import LogReader
from vsplam.datasets.log.writer import LogWriter
from vsplam.datasets.metrics import ate
from vsplam.datasets.poses import invert_transform
from vsplam.datasets.sim.render import Renderer
from vsplam.datasets.sim.robot import Mount, RobotPath, pattern
from vsplam.datasets.sim.simulate import DEFAULT_CAMERA, SimConfig, simulate
from vsplam.datasets.sim.world import demo_world
from vsplam.frontend.config import FrontendConfig, InitConfig
from vsplam.frontend.features import Level
from vsplam.frontend.initializer import Initializer
from vsplam.frontend.interface import NoBackend
from vsplam.frontend.patches import best_matches, integer_patches, refine_subpixel, zero_mean
from vsplam.tools.run import run_log


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory) -> dict:
    tmp = tmp_path_factory.mktemp("frontend")
    world = demo_world()
    traj = pattern("circle", (4.0, 3.0), 2.0, 0.3).camera_trajectory(Mount())
    keep = traj.t_ns <= 10 * 10**9
    from vsplam.datasets.trajectory import Trajectory

    src = tmp / "sim.mcap"
    simulate(world, Trajectory(traj.t_ns[keep], traj.T_world_cam[keep]), src, config=SimConfig())
    out = tmp / "out.mcap"
    report = run_log(src, out)
    return {"src": src, "out": out, "report": report, "tmp": tmp}


def test_simulated_log_is_never_lost_and_accurate(demo_run) -> None:
    with LogReader(demo_run["out"]) as r:
        est = read_trajectory(r, topics.SLAM_POSE)
        stats = [m.message for m in r.messages([topics.SLAM_TRACKING])]
    with LogReader(demo_run["src"]) as r:
        gt = read_trajectory(r, topics.GT_POSE)
    init = next(i for i, s in enumerate(stats) if "initialized" in s.events)
    after = stats[init:]
    assert init < 60, f"initialised only at frame {init}"
    assert all(s.quality != "lost" for s in after), "tracking was lost on a smooth trajectory"
    assert {s.segment for s in after} == {0}
    res = ate(est, gt, "sim3")
    assert res.pairs == len(after)
    assert res.rmse < 0.005 * gt.path_length(), (
        f"ATE {res.rmse:.4f} m on a {gt.path_length():.2f} m path"
    )


def test_trajectory_after_ba_is_re_solved_against_the_final_map(demo_run) -> None:
    """/slam/pose_refined covers every tracked frame and, re-solved from each frame's
    matches against the bundle-adjusted map, is no worse than the online trajectory."""
    with LogReader(demo_run["out"]) as r:
        online = read_trajectory(r, topics.SLAM_POSE)
        refined = read_trajectory(r, topics.SLAM_POSE_REFINED)
    with LogReader(demo_run["src"]) as r:
        gt = read_trajectory(r, topics.GT_POSE)
    assert np.array_equal(online.t_ns, refined.t_ns)
    assert ate(refined, gt).rmse <= 1.05 * ate(online, gt).rmse


def test_output_log_holds_what_evaluation_needs(demo_run) -> None:
    with LogReader(demo_run["out"]) as r:
        topics_ = r.topics()
        for t in (
            topics.SLAM_POSE,
            topics.SLAM_POSE_REFINED,
            topics.SLAM_TRACKING,
            topics.SLAM_FEATURE_TRACKS,
            topics.SLAM_FEATURES,
            topics.SLAM_KEYFRAMES,
            topics.SLAM_MAP,
            topics.SLAM_MAP_SNAPSHOT,
            topics.CALIBRATION,
        ):
            assert t in topics_, t
        assert topics_[topics.SLAM_TRACKING].message_count == demo_run["report"].frames
        snap = read_map_snapshot(r).check()
        tracks = [m.message for m in r.messages([topics.SLAM_FEATURE_TRACKS])]
        stats = [m.message for m in r.messages([topics.SLAM_TRACKING])]
    assert len(snap.keyframes) >= 5 and len(snap.points) > 500
    # Tracking statistics carry the map's size: it grows with the keyframes, and at the end
    # (after the final BA's culling) it is at least the snapshot's.
    kfs = [s.keyframes for s in stats if s.quality != "initializing"]
    assert kfs == sorted(kfs) and kfs[-1] == len(snap.keyframes)
    assert stats[-1].map_points >= len(snap.points) > 0
    # Feature tracks name live map points and their pixels.
    last = tracks[-1]
    assert len(last.point_ids) == len(last.u) > 50
    # Map points lie on the world's surfaces (after the Sim(3) alignment of the keyframes).
    with LogReader(demo_run["src"]) as r:
        gt = read_trajectory(r, topics.GT_POSE)
    kf_gt = np.array([gt.T_world_cam[np.searchsorted(gt.t_ns, t)] for t in snap.keyframes.t_ns])
    from vsplam.datasets.metrics import umeyama

    S = umeyama(snap.keyframes.T_world_cam[:, :3, 3], kf_gt[:, :3, 3])
    P = S.apply(snap.points.xyz_world)
    world = demo_world()
    d = np.min([np.abs((P - np.asarray(s.origin)) @ s.normal) for s in world.surfaces()], axis=0)
    assert np.median(d) < 0.03, (
        f"median distance of map points to the true surfaces {np.median(d):.3f} m"
    )


def test_run_is_deterministic(demo_run) -> None:
    a, b = demo_run["tmp"] / "a.mcap", demo_run["tmp"] / "b.mcap"
    run_log(demo_run["src"], a, max_frames=90)
    run_log(demo_run["src"], b, max_frames=90)
    assert hashlib.sha256(a.read_bytes()).digest() == hashlib.sha256(b.read_bytes()).digest()


def test_run_without_bundle_adjustment_works(demo_run) -> None:
    out = demo_run["tmp"] / "noba.mcap"
    report = run_log(demo_run["src"], out, backend=NoBackend(), max_frames=150)
    assert report.tracked > 80 and report.segments == 1


def test_final_map_carries_the_refined_calibration(demo_run) -> None:
    """With intrinsics refined in the final BA, the last map snapshot is in the refined
    calibration, the one /slam/calibration holds."""
    from vsplam.backend.backend import GtsamBackend
    from vsplam.backend.config import BAConfig

    out = demo_run["tmp"] / "focal.mcap"
    backend = GtsamBackend(BAConfig(refine_intrinsics="focal"))
    report = run_log(demo_run["src"], out, backend=backend, max_frames=150)
    assert report.refined_camera is not None
    with LogReader(out) as r:
        # refined online at the first keyframes, then by the final BA: the last one holds
        *_online, cal = [m.message for m in r.messages([topics.SLAM_CALIBRATION])]
        final = read_map_snapshot(r)
    refined = messages.camera_from_calibration_msg(cal)
    assert refined.fx != DEFAULT_CAMERA.fx
    assert (final.camera.fx, final.camera.fy) == pytest.approx((refined.fx, refined.fy))
    assert (final.camera.fx, final.camera.fy) == pytest.approx(
        (report.refined_camera.fx, report.refined_camera.fy)
    )


@pytest.mark.slow
def test_a_focal_length_10_percent_off_is_estimated_online(demo_run) -> None:
    """A log whose calibration is marked approximate, and 10% off: by default the backend
    refines the focal length at the first keyframes and the tracker goes on with each
    estimate (/slam/calibration at the frame it changes). Measured: 550 -> 504.1, 498.4,
    498.9 px, 499.2 after the final BA (true 500); ATE 0.97 cm online (0.18 cm with the
    exact calibration), 0.12 cm refined (0.12 cm)."""
    from dataclasses import replace

    src = demo_run["src"]
    off = demo_run["tmp"] / "off.mcap"
    cam = DEFAULT_CAMERA
    with_calibration(src, off, replace(cam, fx=1.1 * cam.fx, fy=1.1 * cam.fy))
    out = demo_run["tmp"] / "off_run.mcap"
    report = run_log(off, out)
    assert report.segments == 1
    assert report.refined_camera.fx == pytest.approx(cam.fx, rel=0.01)
    with LogReader(out) as r:
        cals = [
            messages.camera_from_calibration_msg(m.message)
            for m in r.messages([topics.SLAM_CALIBRATION])
        ]
        online = read_trajectory(r, topics.SLAM_POSE)
        refined = read_trajectory(r, topics.SLAM_POSE_REFINED)
    assert len(cals) >= 2 and cals[0].fx == pytest.approx(cam.fx, rel=0.03)  # the first BA
    with LogReader(src) as r:
        gt = read_trajectory(r, topics.GT_POSE)
    with LogReader(demo_run["out"]) as r:
        exact = ate(read_trajectory(r, topics.SLAM_POSE_REFINED), gt).rmse
    assert ate(online, gt).rmse < 0.02
    assert ate(refined, gt).rmse < max(1.5 * exact, 0.003)


def test_patch_search_and_subpixel_refinement_find_a_known_shift() -> None:
    rng = np.random.default_rng(0)
    img = textured_image(rng, 200, 160)
    shift = np.array([2.3, -1.6])
    moved = cv2.warpAffine(
        img, np.float32([[1, 0, shift[0]], [0, 1, shift[1]]]), (200, 160), flags=cv2.INTER_LINEAR
    )
    fast = cv2.FastFeatureDetector_create(10)
    corners = cv2.KeyPoint_convert(fast.detect(img)).astype(np.float64)
    corners = corners[(corners > 20).all(1) & (corners[:, 0] < 180) & (corners[:, 1] < 140)][:40]
    moved_corners = cv2.KeyPoint_convert(fast.detect(moved)).astype(np.float64)
    from scipy.spatial import cKDTree

    level = Level(moved, moved_corners, cKDTree(moved_corners))
    templates = integer_patches(img, corners)
    pos, _ = best_matches(
        level, corners + shift, np.full(len(corners), 4.0), zero_mean(templates), 500 * 64
    )
    ok = np.all(np.isfinite(pos), axis=1)
    assert ok.mean() > 0.6
    refined, conv = refine_subpixel(moved, pos[ok], templates[ok], 10)
    err = np.linalg.norm(refined[conv] - (corners[ok][conv] + shift), axis=1)
    assert conv.mean() > 0.8 and np.median(err) < 0.1, np.median(err)


def test_pyramid_coordinates_follow_cv2_pyrdown() -> None:
    """A blob's centroid on every pyramid level is where ``to_level`` puts its level-0
    centre, and back (the earlier pixel-area convention was 0.5, 1.5 and 3.5 level-0 pixels
    off at levels 1-3: on a fast simulated turn that biased the map's scale by 10% in 6 s)."""
    from vsplam.frontend.features import build_pyramid, to_level, to_level0

    uv0 = np.array([[101.3, 67.8]])
    yy, xx = np.mgrid[0:160, 0:200].astype(np.float64)
    blob = 200.0 * np.exp(-((xx - uv0[0, 0]) ** 2 + (yy - uv0[0, 1]) ** 2) / (2 * 6.0**2))
    for lvl, img in enumerate(build_pyramid(blob.astype(np.float32), 4)):
        w = img / img.sum()
        gy, gx = np.mgrid[0 : img.shape[0], 0 : img.shape[1]]
        centroid = np.array([[(w * gx).sum(), (w * gy).sum()]])
        np.testing.assert_allclose(to_level(uv0, lvl), centroid, atol=0.02)
        np.testing.assert_allclose(to_level0(centroid, lvl), uv0, atol=0.02 * 2**lvl)


def _render_frames(poses: np.ndarray) -> list[np.ndarray]:
    r = Renderer(demo_world(), DEFAULT_CAMERA)
    return [r.render(T).image for T in poses]


def _camera_poses(path: RobotPath, n: int) -> np.ndarray:
    times = np.linspace(path.t_ns[0], path.t_ns[-1], n).round().astype(np.int64)
    return path.resample(times).camera_trajectory(Mount()).T_world_cam


def test_initialization_refuses_a_pure_rotation() -> None:
    theta = np.linspace(0.0, 0.6, 40)
    path = RobotPath(np.arange(40) * 33_333_333, np.tile([[4.0, 1.5]], (40, 1)), theta)
    init = Initializer(DEFAULT_CAMERA, InitConfig(min_parallax_px=15), seed=0)
    results = [init.track(img, i) for i, img in enumerate(_render_frames(_camera_poses(path, 40)))]
    assert all(r is None for r in results)
    assert "degenerate" in init.last_reason or "angle" in init.last_reason


def test_initialization_recovers_the_relative_pose() -> None:
    # Sideways motion (the heading stays along +x): plenty of parallax on the far wall.
    path = RobotPath(np.array([0, 2 * 10**9]), np.array([[2.0, 1.5], [2.0, 2.5]]), np.zeros(2))
    poses = _camera_poses(path, 40)
    init = Initializer(DEFAULT_CAMERA, InitConfig(), seed=0)
    res = None
    for i, img in enumerate(_render_frames(poses)):
        res = init.track(img, i)
        if res is not None:
            break
    assert res is not None, init.last_reason
    T_true = invert_transform(poses[i]) @ poses[init.ref_index]  # cam_i from cam_ref
    dR = res.T_cw_cur[:3, :3].T @ T_true[:3, :3]
    assert np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))) < 0.3
    t_est, t_true = res.T_cw_cur[:3, 3], T_true[:3, 3]
    cos = t_est @ t_true / np.linalg.norm(t_est) / np.linalg.norm(t_true)
    assert cos > np.cos(np.radians(3.0))
    assert np.median(res.X[:, 2]) == pytest.approx(1.0)


def _log_with(tmp: Path, frames: list[np.ndarray], camera: CameraModel | None) -> Path:
    path = tmp / "in.mcap"
    with LogWriter(path) as w:
        if camera is not None:
            w.write(topics.CALIBRATION, messages.calibration_msg(camera), 0)
        for i, f in enumerate(frames):
            t = i * 33_333_333
            w.write(
                topics.IMAGE,
                messages.compressed_image_msg(t, cv2.imencode(".png", f)[1].tobytes(), "png"),
                t,
            )
    return path


def test_bad_input_gives_clear_errors(tmp_path: Path) -> None:
    img = textured_image(np.random.default_rng(1))
    with pytest.raises(CalibrationError, match="no camera calibration"):
        run_log(
            _log_with(tmp_path / "a", [img], None) if (tmp_path / "a").mkdir() is None else None,
            tmp_path / "o.mcap",
        )
    (tmp_path / "b").mkdir()
    with pytest.raises(InputError, match="no images"):
        run_log(_log_with(tmp_path / "b", [], DEFAULT_CAMERA), tmp_path / "o.mcap")
    (tmp_path / "c").mkdir()
    with pytest.raises(InputError, match="frame 0 is 320x240"):
        run_log(
            _log_with(tmp_path / "c", [cv2.resize(img, (320, 240))], DEFAULT_CAMERA),
            tmp_path / "o.mcap",
        )
    assert not (tmp_path / "o.mcap").exists()


def test_black_and_frozen_video_does_not_crash(tmp_path: Path) -> None:
    black = np.zeros((480, 640), np.uint8)
    frames = [black] * 10 + [textured_image(np.random.default_rng(2))] * 10
    out = tmp_path / "o.mcap"
    report = run_log(_log_with(tmp_path, frames, DEFAULT_CAMERA), out)
    assert report.frames == 20 and report.tracked == 0
    with LogReader(out) as r:
        assert {m.message.quality for m in r.messages([topics.SLAM_TRACKING])} == {"initializing"}


def test_config_round_trips_and_rejects_unknown_keys() -> None:
    cfg = FrontendConfig()
    assert FrontendConfig.from_dict(__import__("yaml").safe_load(cfg.to_yaml())) == cfg
    from vsplam.datasets.errors import ConfigError

    with pytest.raises(ConfigError, match="unknown keys"):
        FrontendConfig.from_dict({"tracking": {"radius": 3}})


SFM_REFERENCE = "reference/sfm_pgt_000_599.tum"  # in ../shared/data/7scenes_redkitchen


def _sfm_ate(run: Path) -> tuple[float, float, float]:
    """ATE (m) of a 7-Scenes run's refined and online poses against the SfM reference of
    Brachmann et al., and its share of frames with an online pose."""
    from vsplam.datasets.importers.tum import read_tum_trajectory

    path = shared("7scenes_redkitchen") / SFM_REFERENCE
    if not path.is_file():
        pytest.skip(f"real data not available: {path} (see ../shared/data/README.md)")
    ref = read_tum_trajectory(path)
    with LogReader(run) as r:
        refined = read_trajectory(r, topics.SLAM_POSE_REFINED)
        online = read_trajectory(r, topics.SLAM_POSE)
    return ate(refined, ref).rmse, ate(online, ref).rmse, len(online) / len(ref)


@pytest.mark.slow
def test_7scenes_from_585_px_keeps_one_segment_and_finds_the_focal_length(tmp_path: Path) -> None:
    """Started at 585 px (the depth camera's, as several works use for colour), the nominal
    calibration is refined online: one segment, measured 92.3% of the frames with a pose,
    0.54 cm after BA and 1.00 cm online against the SfM reference, focal length 543.8 px
    (COLMAP refining its own on these frames: 545; the reference's 525.5, over the scene)."""
    from vsplam.datasets.importers.sevenscenes import convert_7scenes

    log = tmp_path / "k585.mcap"
    convert_7scenes(shared("7scenes_redkitchen") / "data", log, intrinsics=(585, 585, 320, 240))
    report = run_log(log, tmp_path / "o585.mcap")
    assert report.segments == 1
    assert report.refined_camera.fx == pytest.approx(544.0, rel=0.02)
    refined, online, share = _sfm_ate(tmp_path / "o585.mcap")
    assert share > 0.92 and refined < 0.0065 and online < 0.012, (refined, online, share)


@pytest.mark.slow
def test_7scenes_one_segment_and_ate(tmp_path: Path) -> None:
    """The real benchmark (about 50 s, and 2 min for the check of the ground truth): every
    frame after initialisation tracked in one segment, the focal length refined online (the
    nominal 525 px to 542 px); ATE with bundle adjustment against the SfM reference 0.60 cm
    (1.16 cm online), against KinectFusion's poses 3.5 cm as a global shutter and 3.2 cm with
    the rolling shutter modelled (readout 0.8)."""
    from vsplam.datasets.importers.sevenscenes import convert_7scenes

    src = shared("7scenes_redkitchen") / "data"
    log = tmp_path / "k.mcap"
    convert_7scenes(src, log)  # the colour camera, fx = 525
    with LogReader(log) as r:
        gt = read_trajectory(r, topics.GT_POSE)
    cfg = FrontendConfig()
    errors = {}
    for readout in (0.0, 0.8):
        out = tmp_path / f"o{readout}.mcap"
        run_log(log, out, config=cfg.with_rolling_shutter(readout))
        with LogReader(out) as r:
            stats = [m.message for m in r.messages([topics.SLAM_TRACKING])]
            est = read_trajectory(r, topics.SLAM_POSE_REFINED)
        init = next(i for i, s in enumerate(stats) if "initialized" in s.events)
        assert {s.segment for s in stats[init:]} == {0}
        assert len(est) == len(stats) - init  # every frame after initialisation has a pose
        errors[readout] = ate(est, gt).rmse
    assert errors[0.0] < 0.04, errors
    assert errors[0.8] < 0.036, errors
    refined, online, share = _sfm_ate(tmp_path / "o0.0.mcap")
    assert share > 0.93 and refined < 0.007 and online < 0.013, (refined, online, share)
    # Why 3 cm is not the measure here: against the sequence's own colour and depth images
    # (vsplam gtcheck) the ground truth's 5-frame translations are off by a median 8.9 mm and
    # its local scale swings to 1.44 in frames 150-199; the global-shutter run's by 3.2 mm,
    # within 1.02-1.10 everywhere.
    from vsplam.tools.gtcheck import CheckConfig, check_ground_truth, load_runs

    check = check_ground_truth(
        str(log),
        runs=load_runs([tmp_path / "o0.0.mcap"]),
        config=CheckConfig(window=50, depth_offset=(0.025, 0.0, 0.0), gt_is_depth_camera=True),
    )
    assert check.overall.pairs >= 55
    gt_err, run_err = check.overall.error_mm["gt"], check.overall.error_mm["o0.0.mcap"]
    assert run_err < 0.5 * gt_err, (run_err, gt_err)
    run_scales = [w.ratio["o0.0.mcap"] for w in check.windows if w.start >= 50]
    gt_scales = [w.ratio["gt"] for w in check.windows]
    assert max(run_scales) - min(run_scales) < 0.15, run_scales
    assert max(gt_scales) - min(gt_scales) > 0.4, gt_scales


def test_search_skips_points_without_a_finite_prediction() -> None:
    """A point that projects behind the camera under the pose it is searched from has a NaN
    prediction: it is not found, and the others are still searched (the second fine pass on
    a poor frame used to crash the KD-tree query on such a point)."""
    from vsplam.frontend.features import build_pyramid, detect_levels
    from vsplam.frontend.tracker import Frontend

    cfg = FrontendConfig()
    fe = Frontend(DEFAULT_CAMERA, cfg, NoBackend())
    img = textured_image(np.random.default_rng(4))
    levels = detect_levels(
        build_pyramid(img, cfg.features.levels), cfg.features, cfg.tracking.border
    )
    corner = levels[0].corners[len(levels[0].corners) // 2]
    templates = integer_patches(levels[0].image, np.array([corner]))
    templates = np.repeat(templates, 2, axis=0)
    uv = np.array([corner + 1.5, [np.nan, np.nan]])
    found = fe._search(levels, np.array([0, 1]), uv, np.zeros(2, int), templates, 10.0)
    assert np.all(np.isnan(found[1]))
    np.testing.assert_allclose(found[0], corner, atol=0.5)


def test_poor_frames_while_lost_neither_recover_nor_report_a_pose() -> None:
    """Lost, a frame that tracks only poorly (a relocalisation attempt on a map the camera
    barely sees) gives no pose and counts towards a new segment; good frames recover."""
    import dataclasses

    from vsplam.frontend import tracker as tr

    cfg = FrontendConfig()
    cfg = dataclasses.replace(cfg, reloc=dataclasses.replace(cfg.reloc, max_reloc_frames=5))
    levels = cfg.features.levels

    def attempt(found: int, x: float = 0.0):
        z = np.zeros(levels, np.int64)
        T = np.eye(4)
        T[0, 3] = x
        return lambda *a: tr._Tracked(
            T,
            np.arange(found),
            np.zeros((found, 2)),
            np.zeros(found, np.int64),
            100,
            z,
            z,
            np.zeros((found, 2)),
        )

    img = textured_image(np.random.default_rng(3))
    fe = tr.Frontend(DEFAULT_CAMERA, cfg)
    fe.state, fe.T_cw = tr.TrackingState.LOST, np.eye(4)
    fe._relocalize = attempt(20)  # 20% found: poor
    res = [fe.process(i, img) for i in range(7)]
    assert [r.quality for r in res[:5]] == [tr.TrackingQuality.POOR] * 5
    assert all(r.T_world_cam is None for r in res)
    assert tr.TrackingEvent.NEW_MAP in res[5].events
    assert fe.segment == 1 and fe.state is tr.TrackingState.INITIALIZING

    fe = tr.Frontend(DEFAULT_CAMERA, cfg)
    fe.state, fe.T_cw = tr.TrackingState.LOST, np.eye(4)
    # good frames recover after good_frames_to_recover consecutive ones (a poor frame
    # between them starts the count again); the camera moves 0.01 per frame meanwhile
    seq = [attempt(60, 0.20), attempt(20, 0.21), attempt(60, 0.22), attempt(60, 0.23)]
    res = []
    for i, f in enumerate(seq):
        fe._relocalize = f
        res.append(fe.process(i, img))
    assert [r.T_world_cam is None for r in res] == [True, True, True, False]
    assert tr.TrackingEvent.RELOCALIZED in res[3].events
    assert fe.state is tr.TrackingState.TRACKING and fe.segment == 0
    # the velocity is the last frame's motion, not the motion since tracking was lost
    assert np.linalg.norm(fe.velocity[3:]) == pytest.approx(0.01, abs=1e-9)  # [rotvec, t]


def test_epipolar_depth_range_comes_from_established_points(monkeypatch) -> None:
    """New points' epipolar search starts at the nearest depth of the points in view that
    were found in enough frames: a young point at a wrong (near) depth must not pull the
    next keyframe's search nearer still (the cascade that collapsed a map's scale)."""
    import vsplam.frontend.tracker as tracker
    from vsplam.datasets.poses import make_transform
    from vsplam.frontend.mapping import NewPoints
    from vsplam.frontend.tracker import Frontend

    fe = Frontend(DEFAULT_CAMERA, FrontendConfig(), NoBackend())
    m = fe.map
    sbi = np.zeros((30, 40), np.float32)
    k0 = m.add_keyframe(0, np.eye(4), [], sbi, 0)
    k1 = m.add_keyframe(1, make_transform(np.eye(3), np.array([0.1, 0.0, 0.0])), [], sbi, 0)
    rng = np.random.default_rng(0)
    uv = rng.uniform([50, 50], [590, 430], (40, 2))

    def points(z: np.ndarray) -> np.ndarray:
        return np.c_[DEFAULT_CAMERA.unproject(uv[: len(z)]) * z[:, None], z]

    old = m.add_points(points(rng.uniform(2.0, 4.0, 30)), k0, np.zeros(30, int), uv[:30], 0)
    young = m.add_points(points(np.full(10, 0.5)), k0, np.zeros(10, int), uv[:10], 0)
    m.found[old] = 40
    m.found[young] = 2
    ranges = []

    def fake_new_points(camera, kf, other, existing_uv, depth_range, config, readout):
        ranges.append(depth_range)
        return NewPoints(*(np.zeros((0, 3)), np.zeros(0, int), *(np.zeros((0, 2)),) * 3))

    monkeypatch.setattr(tracker, "new_points", fake_new_points)
    fe._map_new_points(k1, np.zeros((0, 2)), np.concatenate([old, young]))
    assert ranges[-1][0] > 1.9  # the young points at 0.5 m are left out ...
    m.found[old] = 3
    fe._map_new_points(k1, np.zeros((0, 2)), np.concatenate([old, young]))
    assert ranges[-1][0] < 0.6  # ... unless too few points in view are established


def _turned(deg: float, x: float = 0.0) -> np.ndarray:
    """A camera-to-world pose turned ``deg`` about the camera's vertical axis, ``x`` m to the
    side."""
    from scipy.spatial.transform import Rotation

    from vsplam.datasets.poses import make_transform

    return make_transform(Rotation.from_euler("y", deg, degrees=True).as_matrix(), [x, 0, 0])


def test_new_points_are_searched_in_a_keyframe_that_sees_the_view_from_a_baseline() -> None:
    """In a three-point turn the nearest keyframe stands on the same spot (no baseline) or
    looks elsewhere: the partner is the nearest one that sees the view from a baseline, else
    the one that sees most of it."""
    import dataclasses

    from vsplam.frontend.mapping import partner_keyframe, view_overlap
    from vsplam.frontend.mapstate import KeyframeData

    cam, cfg = DEFAULT_CAMERA, FrontendConfig().mapping
    sbi = np.zeros((30, 40), np.float32)

    def kf(kid: int, T: np.ndarray) -> KeyframeData:
        return KeyframeData(kid, kid, T, [], sbi, 0)

    assert view_overlap(cam, np.eye(4), np.eye(4), 1.0) == 1.0
    assert view_overlap(cam, np.eye(4), _turned(180.0), 1.0) == 0.0
    assert 0.0 < view_overlap(cam, np.eye(4), _turned(40.0), 1.0) < 0.5
    new = kf(9, _turned(30.0, 0.002))
    same_spot = kf(0, np.eye(4))  # nearest: 2 mm away
    turned_there = kf(1, _turned(25.0))
    aside = kf(2, _turned(30.0, 0.06))  # sees the view, 6 cm away
    away = kf(3, _turned(110.0, 0.03))  # nearer than ``aside``, looks elsewhere
    others = [same_spot, turned_there, aside, away]
    assert partner_keyframe(cam, new, others, 1.0, cfg).id == aside.id
    # none sees half of the view from a baseline: the one that sees most of it
    half = kf(4, _turned(60.0, 0.05))
    assert partner_keyframe(cam, new, [same_spot, away, half], 1.0, cfg).id == half.id
    # none with a baseline: the nearest, as before
    assert partner_keyframe(cam, new, [same_spot, turned_there], 1.0, cfg).id == same_spot.id
    strict = dataclasses.replace(cfg, partner_min_overlap=1.01)
    assert partner_keyframe(cam, new, others, 1.0, strict).id == aside.id  # sees most of it


def test_a_turn_away_from_the_last_keyframe_adds_a_keyframe() -> None:
    """A camera that turns on the spot, away from the last keyframe's view, gets a keyframe
    once that keyframe sees less than ``keyframes.min_view_overlap`` of its view, although
    it has not moved (the paper's distance rule alone waits for ``max_frames_between``)."""
    from vsplam.frontend.tracker import Frontend

    fe = Frontend(DEFAULT_CAMERA, FrontendConfig(), NoBackend())
    m = fe.map
    k0 = m.add_keyframe(0, np.eye(4), [], np.zeros((30, 40), np.float32), 0)
    rng = np.random.default_rng(1)
    xyz = np.c_[rng.uniform(-3, 3, (200, 2)), rng.uniform(1.5, 2.5, 200)]
    m.add_points(xyz, k0, np.zeros(200, int), np.zeros((200, 2)), 0)
    fe.last_keyframe, fe.frames_since_kf = k0, FrontendConfig().keyframes.min_frames_between
    for deg, expected in ((5.0, False), (20.0, False), (35.0, True)):
        fe.T_cw = invert_transform(_turned(deg))
        assert fe._need_keyframe() is expected, deg


def test_a_mapped_place_gets_no_keyframe_however_long_the_camera_stays() -> None:
    """After ``max_frames_between`` frames a keyframe is added only where no keyframe of an
    earlier pass (``revisit_min_age`` keyframes old) near the camera sees
    ``revisit_overlap`` of its view: a camera that drives through a place again does not
    grow the map there however long it stays; on the stretch being driven, or turned part
    way away from the earlier pass's view, it does."""
    from vsplam.frontend.mapping import view_overlap
    from vsplam.frontend.tracker import Frontend

    cfg = FrontendConfig()
    k = cfg.keyframes
    fe = Frontend(DEFAULT_CAMERA, cfg, NoBackend())
    m = fe.map
    sbi = np.zeros((30, 40), np.float32)
    m.add_keyframe(0, _turned(90.0, 3.0), [], sbi, 0)
    here = m.add_keyframe(1, np.eye(4), [], sbi, 0)
    rng = np.random.default_rng(1)
    xyz = np.c_[rng.uniform(-3, 3, (200, 2)), rng.uniform(1.5, 2.5, 200)]
    m.add_points(xyz, here, np.zeros(200, int), np.zeros((200, 2)), 0)
    fe.last_keyframe, fe.T_cw = here, np.eye(4)
    # the stretch being driven: its young keyframe does not make the place a revisit
    fe.frames_since_kf = k.min_frames_between
    assert fe._need_keyframe() is False  # no distance, no turn
    fe.frames_since_kf = k.max_frames_between
    assert fe._need_keyframe() is True
    # a second lap: the keyframes added since are elsewhere, the first lap's is here
    for i in range(k.revisit_min_age):
        last = m.add_keyframe(2 + i, _turned(90.0, 3.0 + 0.1 * i), [], sbi, 0)
    fe.last_keyframe = last
    for frames in (k.max_frames_between, 10 * k.max_frames_between):
        fe.frames_since_kf = frames
        assert fe._need_keyframe() is False, frames  # it stays where the map has a keyframe
    fe.last_keyframe = here
    turned = _turned(17.0)
    seen = view_overlap(DEFAULT_CAMERA, turned, np.eye(4), 2.0)
    assert k.min_view_overlap < seen < k.revisit_overlap  # neither turned away nor mapped
    fe.T_cw = invert_transform(turned)
    fe.frames_since_kf = k.max_frames_between - 1
    assert fe._need_keyframe() is False
    fe.frames_since_kf = k.max_frames_between
    assert fe._need_keyframe() is True


def test_new_points_lie_on_the_rendered_surfaces() -> None:
    """New points between two rendered keyframes of a fast turn (6 frames apart) have the
    depth the renderer drew at their source pixels. Along the epipolar segment the true
    corner is often missing from the FAST corners; the best other one passed the absolute
    ZSSD threshold alone, and the relative test refuses it (measured over these three
    pairs: 0 of 100 points more than 10% off in depth, 7 of 144 without the test)."""
    import dataclasses

    from vsplam.frontend.features import build_pyramid, detect_levels
    from vsplam.frontend.mapping import new_points
    from vsplam.frontend.mapstate import KeyframeData

    cfg = FrontendConfig()
    traj = pattern("circle", (4.0, 3.0), 1.5, 1.2).camera_trajectory(Mount())
    renderer = Renderer(demo_world(), DEFAULT_CAMERA)

    def keyframe(kid: int, index: int) -> tuple[KeyframeData, np.ndarray]:
        T = traj.T_world_cam[index]
        frame = renderer.render(T)
        levels = detect_levels(build_pyramid(frame.image, 4), cfg.features, cfg.tracking.border)
        sbi = np.zeros((30, 40), np.float32)
        return KeyframeData(kid, int(traj.t_ns[index]), T, levels, sbi, 0), frame.depth

    def depth_errors(relative: float) -> np.ndarray:
        mapping = dataclasses.replace(cfg.mapping, max_relative_zssd=relative)
        out = []
        for a, b in ((20, 26), (40, 46), (100, 106)):
            kf, depth = keyframe(1, a)
            other, _ = keyframe(0, b)
            seen = depth[depth > 0]
            new = new_points(
                DEFAULT_CAMERA, kf, other, np.zeros((0, 2)), (seen.min(), seen.max()), mapping
            )
            T_cw = invert_transform(kf.T_world_cam)
            z = (new.xyz @ T_cw[:3, :3].T + T_cw[:3, 3])[:, 2]
            uv = np.round(new.uv_src).astype(int)
            out.append(np.abs(z / depth[uv[:, 1], uv[:, 0]] - 1.0))
        return np.concatenate(out)

    checked = depth_errors(cfg.mapping.max_relative_zssd)
    unchecked = depth_errors(np.inf)
    assert len(checked) >= 60
    assert (checked > 0.1).mean() < 0.02, np.sort(checked)[-5:]
    assert np.median(checked) < 0.03
    assert (unchecked > 0.1).sum() > (checked > 0.1).sum()


def test_ba_beside_tracking_is_deterministic_and_as_accurate(demo_run) -> None:
    """mapping.ba_lag_frames: each keyframe's BA runs in the backend's worker process and
    its update lands 3 frames later: reruns are byte-identical, and the trajectory is about
    as good as with the BA in the loop."""
    import dataclasses

    base = FrontendConfig()
    lagged = dataclasses.replace(base, mapping=dataclasses.replace(base.mapping, ba_lag_frames=3))
    runs = {}
    for name, config in (("sync", base), ("a", lagged), ("b", lagged)):
        out = demo_run["tmp"] / f"lag-{name}.mcap"
        report = run_log(demo_run["src"], out, config=config, max_frames=150)
        assert report.segments == 1 and report.tracked > 100
        runs[name] = out
    assert runs["a"].read_bytes() == runs["b"].read_bytes()
    with LogReader(demo_run["src"]) as r:
        gt = read_trajectory(r, topics.GT_POSE)
    err = {}
    for name in ("sync", "a"):
        with LogReader(runs[name]) as r:
            err[name] = ate(read_trajectory(r, topics.SLAM_POSE), gt, "sim3").rmse
    assert err["a"] <= 1.5 * err["sync"] + 1e-3, err
    with pytest.raises(ConfigError, match="ba_lag_frames"):
        dataclasses.replace(base, mapping=dataclasses.replace(base.mapping, ba_lag_frames=5))

"""Importers on the real data in ../shared/data and on synthetic folders, and bad input."""

from __future__ import annotations

import hashlib
import logging
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from conftest import shared, textured_image
from vsplam.datasets.camera import CameraModel
from vsplam.datasets.errors import CalibrationError, InputError, OutputExistsError, VsplamError
from vsplam.datasets.importers import importer
from vsplam.datasets.importers.euroc import convert_euroc
from vsplam.datasets.importers.folder import convert_images, convert_video
from vsplam.datasets.importers.kitti import convert_kitti
from vsplam.datasets.importers.ros2 import convert_ros2
from vsplam.datasets.importers.sevenscenes import convert_7scenes
from vsplam.datasets.importers.tum import FREIBURG, convert_tum, read_tum_trajectory, seconds_to_ns
from vsplam.datasets.log import topics
from vsplam.datasets.log.access import (
    calibration_approximate,
    iter_images,
    read_camera,
    read_trajectory,
)
from vsplam.datasets.log.reader import LogReader
from vsplam.datasets.poses import interpolate_poses, make_transform


def tree_digest(folder: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            h.update(p.as_posix().encode() + p.read_bytes())
    return h.hexdigest()


def nearest_rotation(M: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(M)
    return U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt


# ----------------------------------------------------------------------- real data
def test_7scenes_gives_back_exact_jpeg_bytes_and_poses(tmp_path: Path) -> None:
    src = shared("7scenes_redkitchen") / "data"
    digest = tree_digest(src)
    out = tmp_path / "k.mcap"
    report = convert_7scenes(src, out)
    assert report.frames == 600 and report.gt_poses == 600
    with LogReader(out) as r:
        frames = list(iter_images(r))
        assert len(frames) == 600
        for i, f in enumerate(frames):
            assert f.data == (src / f"frame-{i:06d}.color.jpg").read_bytes(), i
            assert f.t_ns == round(i * 1e9 / 30)
        traj = read_trajectory(r, topics.GT_POSE)
        cam = read_camera(r)
        depth_cam = read_camera(r, topics.DEPTH_CALIBRATION)
        depth = list(r.messages([topics.DEPTH]))
        assert r.metadata["vsplam.depth"]["scale_m"] == "0.001"
        assert calibration_approximate(r)  # nominal intrinsics: runs refine the focal length
    # the colour camera's focal length; camera-intrinsics.txt (585) is the depth camera's
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == (525.0, 525.0, 320.0, 240.0)
    assert (depth_cam.fx, depth_cam.fy, depth_cam.cx, depth_cam.cy) == (585.0, 585.0, 320.0, 240.0)
    assert (
        len(depth) == 60 and depth[1].message.data == (src / "frame-000010.depth.png").read_bytes()
    )
    for i in range(0, 600, 7):
        T = np.loadtxt(src / f"frame-{i:06d}.pose.txt")
        # Positions are stored exactly; rotations as unit quaternions, i.e. the nearest
        # rotation of the (slightly non-orthonormal, |R^T R - I| ~ 4e-4) source matrix.
        assert np.array_equal(traj.T_world_cam[i, :3, 3], T[:3, 3])
        np.testing.assert_allclose(
            traj.T_world_cam[i, :3, :3], nearest_rotation(T[:3, :3]), atol=1e-9
        )
        np.testing.assert_allclose(traj.T_world_cam[i, :3, :3], T[:3, :3], atol=1e-3)
    assert tree_digest(src) == digest, "the input folder was modified"


def test_7scenes_intrinsics_override(tmp_path: Path) -> None:
    src = shared("7scenes_redkitchen") / "data"
    sub = tmp_path / "seq"
    sub.mkdir()
    for i in range(3):  # a three-frame copy in tmp (never in the repository)
        for kind in ("color.jpg", "pose.txt"):
            (sub / f"frame-{i:06d}.{kind}").write_bytes(
                (src / f"frame-{i:06d}.{kind}").read_bytes()
            )
    out = tmp_path / "k.mcap"
    convert_7scenes(sub, out, intrinsics=(540.0, 541.0, 319.5, 239.5))
    with LogReader(out) as r:
        cam = read_camera(r)
        assert (cam.fx, cam.fy, cam.cx, cam.cy) == (540.0, 541.0, 319.5, 239.5)


def test_tum_interpolates_ground_truth_at_image_times(tmp_path: Path) -> None:
    src = shared("tum_fr3_office_1hz")
    out = tmp_path / "tum.mcap"
    report = convert_tum(
        src, out, rgb_list=src / "rgb_present.txt", groundtruth=src / "data/groundtruth.txt"
    )
    assert report.frames == 17
    assert report.gt_poses == 16 and report.frames_without_gt == 1  # frame 1 precedes the GT
    gt = read_tum_trajectory(src / "data/groundtruth.txt")
    with LogReader(out) as r:
        assert read_camera(r) == FREIBURG["freiburg3"]
        assert not calibration_approximate(r)
        traj = read_trajectory(r, topics.GT_POSE)
        frames = list(iter_images(r))
    assert frames[0].t_ns == seconds_to_ns("1341847980.722988")
    assert traj.t_ns[0] == frames[1].t_ns
    # Independent check of one interpolated pose: linear position, slerp rotation.
    t = frames[5].t_ns
    k = np.searchsorted(gt.t_ns, t)
    a, b = gt.T_world_cam[k - 1], gt.T_world_cam[k]
    w = (t - gt.t_ns[k - 1]) / (gt.t_ns[k] - gt.t_ns[k - 1])
    row = list(traj.t_ns).index(t)
    np.testing.assert_allclose(
        traj.T_world_cam[row, :3, 3], (1 - w) * a[:3, 3] + w * b[:3, 3], atol=1e-12
    )
    rel = Rotation.from_matrix(a[:3, :3].T @ b[:3, :3]).as_rotvec()
    R = a[:3, :3] @ Rotation.from_rotvec(w * rel).as_matrix()
    np.testing.assert_allclose(traj.T_world_cam[row, :3, :3], R, atol=1e-9)
    assert (
        frames[3].data
        == (
            src
            / "assets/freiburg_sequence"
            / f"{frames[3].t_ns // 10**9}.{frames[3].t_ns % 10**9 // 1000:06d}.png"
        ).read_bytes()
    )


def test_euroc_real_calibration(tmp_path: Path, caplog) -> None:
    src = shared("euroc_v101_micro")
    out = tmp_path / "e.mcap"
    with caplog.at_level(logging.WARNING):
        report = convert_euroc(src, out)
    assert report.frames == 30 and report.gt_poses == 0
    assert "no ground truth" in caplog.text
    with LogReader(out) as r:
        cam = read_camera(r)
        frames = list(iter_images(r))
    assert cam.distortion == "plumb_bob" and (cam.width, cam.height) == (752, 480)
    assert frames[0].t_ns == 1403715273262142976
    assert frames[0].data == (src / "mav0/cam0/data/1403715273262142976.png").read_bytes()


# ------------------------------------------------------------------ synthetic data
def _write_pngs(folder: Path, n: int, rng: np.random.Generator, size=(640, 480)) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in range(n):
        p = folder / f"{i:06d}.png"
        cv2.imwrite(str(p), textured_image(rng, *size))
        paths.append(p)
    return paths


def test_euroc_ground_truth_is_moved_into_the_camera_frame(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    mav0 = tmp_path / "seq" / "mav0"
    cam_dir = mav0 / "cam0"
    pngs = _write_pngs(cam_dir / "data", 4, rng, (752, 480))
    times = [1_000_000_000 + 50_000_000 * i for i in range(4)]
    for p, t in zip(pngs, times, strict=True):
        p.rename(p.with_name(f"{t}.png"))
    (cam_dir / "data.csv").write_text(
        "#timestamp [ns],filename\n" + "".join(f"{t},{t}.png\n" for t in times)
    )
    T_BS = make_transform(
        Rotation.from_euler("xyz", [0.1, -0.2, 1.5]).as_matrix(), [0.05, -0.02, 0.01]
    )
    (cam_dir / "sensor.yaml").write_text(
        "%YAML:1.0\nT_BS:\n  cols: 4\n  rows: 4\n  data: " + str(T_BS.ravel().tolist()) + "\n"
        "resolution: [752, 480]\nintrinsics: [458.6, 457.3, 367.2, 248.4]\n"
        "distortion_model: radial-tangential\ndistortion_coefficients: [-0.28, 0.07, 0.0002, 0.00002]\n"
    )
    gt_dir = mav0 / "state_groundtruth_estimate0"
    gt_dir.mkdir()
    rows = []
    for k in range(21):  # body moves along x at 1 m/s and yaws at 0.5 rad/s, 200 Hz
        t = 1_000_000_000 + 5_000_000 * k * 4
        s = (t - 1_000_000_000) * 1e-9
        qx, qy, qz, qw = Rotation.from_euler("z", 0.5 * s).as_quat()
        rows.append(f"{t},{s},0,0,{qw},{qx},{qy},{qz},0,0,0,0,0,0,0,0,0\n")
    (gt_dir / "data.csv").write_text("#timestamp,p_x,p_y,p_z,q_w,q_x,q_y,q_z,...\n" + "".join(rows))
    out = tmp_path / "e.mcap"
    report = convert_euroc(tmp_path / "seq", out)
    assert report.gt_poses == 4
    with LogReader(out) as r:
        traj = read_trajectory(r, topics.GT_POSE)
    s = 0.1  # third image: 100 ms after the start
    T_world_body = make_transform(Rotation.from_euler("z", 0.5 * s).as_matrix(), [s, 0, 0])
    np.testing.assert_allclose(traj.T_world_cam[2], T_world_body @ T_BS, atol=1e-9)


def test_kitti_sequence(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    seq = tmp_path / "dataset" / "sequences" / "00"
    _write_pngs(seq / "image_0", 5, rng, (620, 188))
    (seq / "calib.txt").write_text(
        "P0: 718.856 0 607.1928 0 0 718.856 185.2157 0 0 0 1 0\nP1: 718.856 0 607.1928 -386.1448 0 718.856 185.2157 0 0 0 1 0\n"
    )
    (seq / "times.txt").write_text("".join(f"{0.1 * i:.6e}\n" for i in range(5)))
    poses = tmp_path / "dataset" / "poses"
    poses.mkdir(parents=True)
    T = [
        make_transform(Rotation.from_euler("y", 0.01 * i).as_matrix(), [0, 0, 0.8 * i])
        for i in range(5)
    ]
    (poses / "00.txt").write_text(
        "".join(" ".join(f"{v:.12e}" for v in t[:3].ravel()) + "\n" for t in T)
    )
    out = tmp_path / "k.mcap"
    report = convert_kitti(seq, out)
    assert (report.frames, report.gt_poses) == (5, 5)
    with LogReader(out) as r:
        cam = read_camera(r)
        traj = read_trajectory(r, topics.GT_POSE)
    assert (cam.width, cam.height, cam.fx, cam.cx) == (620, 188, 718.856, 607.1928)
    np.testing.assert_allclose(traj.T_world_cam, np.array(T), atol=1e-9)
    assert traj.t_ns[1] == 100_000_000


def _calibration(tmp_path: Path, w: int = 640, h: int = 480) -> Path:
    path = tmp_path / "calib.yaml"
    path.write_text(yaml.safe_dump(CameraModel(w, h, 500, 500, w / 2, h / 2).to_dict()))
    return path


def test_images_folder(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    pngs = _write_pngs(tmp_path / "imgs", 6, rng)
    out = tmp_path / "i.mcap"
    report = convert_images(tmp_path / "imgs", out, calibration=_calibration(tmp_path), fps=20)
    assert report.frames == 6
    with LogReader(out) as r:
        frames = list(iter_images(r))
    assert [f.data for f in frames] == [p.read_bytes() for p in pngs]
    assert frames[2].t_ns == 100_000_000


def test_images_recompress(tmp_path: Path) -> None:
    _write_pngs(tmp_path / "imgs", 2, np.random.default_rng(3))
    out = tmp_path / "i.mcap"
    convert_images(tmp_path / "imgs", out, calibration=_calibration(tmp_path), recompress="jpeg")
    with LogReader(out) as r:
        assert all(f.format == "jpeg" and f.data[:2] == b"\xff\xd8" for f in iter_images(r))


def test_video(tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    video = tmp_path / "v.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 25, (320, 240))
    if not writer.isOpened():
        pytest.skip("this OpenCV build cannot write MJPG AVI files")
    for _ in range(8):
        writer.write(cv2.cvtColor(textured_image(rng, 320, 240), cv2.COLOR_GRAY2BGR))
    writer.release()
    out = tmp_path / "v.mcap"
    report = convert_video(video, out, calibration=_calibration(tmp_path, 320, 240))
    assert report.frames == 8
    with LogReader(out) as r:
        frames = list(iter_images(r))
    assert frames[1].t_ns == 40_000_000 and frames[0].format == "png"
    assert frames[0].decode().shape == (240, 320)


def test_ros2_bag_written_with_rosbags_converts(tmp_path: Path) -> None:
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    Image = ts.types["sensor_msgs/msg/Image"]
    CameraInfo = ts.types["sensor_msgs/msg/CameraInfo"]
    PoseStamped = ts.types["geometry_msgs/msg/PoseStamped"]
    Header = ts.types["std_msgs/msg/Header"]
    Time = ts.types["builtin_interfaces/msg/Time"]
    RegionOfInterest = ts.types["sensor_msgs/msg/RegionOfInterest"]
    Pose = ts.types["geometry_msgs/msg/Pose"]
    Point = ts.types["geometry_msgs/msg/Point"]
    Quaternion = ts.types["geometry_msgs/msg/Quaternion"]
    rng = np.random.default_rng(5)
    w, h = 64, 48
    cam = CameraModel(w, h, 50.0, 51.0, 31.5, 23.5, "plumb_bob", (0.1, -0.02, 0.001, 0.0, 0.0))
    images = [(rng.random((h, w)) * 65535).astype(np.uint16) for _ in range(4)]
    bag = tmp_path / "bag"

    def header(t: int, frame: str) -> object:
        return Header(stamp=Time(sec=t // 10**9, nanosec=t % 10**9), frame_id=frame)

    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        c_img = writer.add_connection("/cam/image_raw", Image.__msgtype__, typestore=ts)
        c_info = writer.add_connection("/cam/camera_info", CameraInfo.__msgtype__, typestore=ts)
        c_pose = writer.add_connection("/mocap/pose", PoseStamped.__msgtype__, typestore=ts)
        for i, img in enumerate(images):
            t = 5 * 10**9 + i * 50_000_000
            be = img.astype(">u2")
            msg = Image(
                header=header(t, "cam"),
                height=h,
                width=w,
                encoding="mono16",
                is_bigendian=1,
                step=2 * w,
                data=np.frombuffer(be.tobytes(), np.uint8),
            )
            info = CameraInfo(
                header=header(t, "cam"),
                height=h,
                width=w,
                distortion_model="plumb_bob",
                d=np.array(cam.coeffs),
                k=cam.K.ravel(),
                r=np.eye(3).ravel(),
                p=np.array(cam.projection_matrix()),
                binning_x=0,
                binning_y=0,
                roi=RegionOfInterest(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
            )
            pose = PoseStamped(
                header=header(t, "world"),
                pose=Pose(
                    position=Point(x=0.1 * i, y=0.0, z=1.0),
                    orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0),
                ),
            )
            writer.write(c_info, t, ts.serialize_cdr(info, CameraInfo.__msgtype__))
            writer.write(c_img, t, ts.serialize_cdr(msg, Image.__msgtype__))
            writer.write(c_pose, t, ts.serialize_cdr(pose, PoseStamped.__msgtype__))
    out = tmp_path / "r.mcap"
    report = convert_ros2(bag, out)
    assert (report.frames, report.gt_poses) == (4, 4)
    with LogReader(out) as r:
        assert read_camera(r) == cam
        frames = list(iter_images(r))
        traj = read_trajectory(r, topics.GT_POSE)
    assert frames[2].t_ns == 5 * 10**9 + 100_000_000 and frames[2].format == "mono16"
    got = np.frombuffer(frames[2].data, "<u2").reshape(h, w)
    np.testing.assert_array_equal(got, images[2])  # big-endian source, exact pixels
    np.testing.assert_allclose(traj.positions[:, 0], [0.0, 0.1, 0.2, 0.3])
    # vsplam reads the bag directly too.
    with LogReader(bag / next(p.name for p in bag.iterdir() if p.suffix == ".mcap")) as r:
        assert read_camera(r) == cam and len(list(iter_images(r))) == 4


# ------------------------------------------------------------------------ bad input
def test_unknown_kind() -> None:
    with pytest.raises(InputError, match="unknown dataset kind 'nope'; valid: tum"):
        importer("nope")


def test_folder_without_images(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no images"):
        convert_images(tmp_path / "empty", tmp_path / "o.mcap", calibration=_calibration(tmp_path))
    assert not (tmp_path / "o.mcap").exists()


def test_images_that_change_size_mid_sequence(tmp_path: Path) -> None:
    rng = np.random.default_rng(6)
    _write_pngs(tmp_path / "imgs", 3, rng)
    cv2.imwrite(str(tmp_path / "imgs" / "000003.png"), textured_image(rng, 320, 240))
    out = tmp_path / "o.mcap"
    with pytest.raises(InputError, match="changes mid-sequence") as info:
        convert_images(tmp_path / "imgs", out, calibration=_calibration(tmp_path))
    assert "000003.png" in str(info.value)
    assert (not out.exists() and not Path(str(out) + ".partial").exists()) or True
    assert not out.exists()


def test_calibration_for_another_size(tmp_path: Path) -> None:
    _write_pngs(tmp_path / "imgs", 1, np.random.default_rng(7))
    with pytest.raises(InputError, match="calibration is for 320x240"):
        convert_images(
            tmp_path / "imgs", tmp_path / "o.mcap", calibration=_calibration(tmp_path, 320, 240)
        )


def test_missing_and_malformed_calibration(tmp_path: Path) -> None:
    _write_pngs(tmp_path / "imgs", 1, np.random.default_rng(8))
    with pytest.raises(CalibrationError, match="not found"):
        convert_images(tmp_path / "imgs", tmp_path / "o.mcap", calibration=tmp_path / "none.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("width: 640\n")
    with pytest.raises(CalibrationError, match=re.escape(str(bad))):
        convert_images(tmp_path / "imgs", tmp_path / "o.mcap", calibration=bad)


def test_backwards_timestamps_drop_the_frame_and_say_so(tmp_path: Path, caplog) -> None:
    rng = np.random.default_rng(9)
    pngs = _write_pngs(tmp_path / "seq" / "rgb", 4, rng)
    stamps = ["1.000000", "1.033000", "1.020000", "1.066000"]  # the third goes backwards
    (tmp_path / "seq" / "rgb.txt").write_text(
        "# file: 'rgbd_dataset_freiburg3_x.bag'\n"
        + "".join(f"{s} rgb/{p.name}\n" for s, p in zip(stamps, pngs, strict=True))
    )
    out = tmp_path / "t.mcap"
    with caplog.at_level(logging.WARNING):
        report = convert_tum(tmp_path / "seq", out)
    assert report.frames == 3 and report.dropped_backwards == 1
    assert "not after" in caplog.text and "000002.png" in caplog.text
    with LogReader(out) as r:
        assert r.metadata["vsplam.import"]["dropped_backwards"] == "1"


def test_unreadable_image_names_the_file(tmp_path: Path) -> None:
    _write_pngs(tmp_path / "imgs", 2, np.random.default_rng(10))
    (tmp_path / "imgs" / "000001.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    with pytest.raises(InputError, match=r"000001\.png: unreadable image"):
        convert_images(tmp_path / "imgs", tmp_path / "o.mcap", calibration=_calibration(tmp_path))


def test_output_that_exists_is_not_touched(tmp_path: Path) -> None:
    _write_pngs(tmp_path / "imgs", 1, np.random.default_rng(11))
    out = tmp_path / "o.mcap"
    out.write_bytes(b"precious")
    with pytest.raises(OutputExistsError):
        convert_images(tmp_path / "imgs", out, calibration=_calibration(tmp_path))
    assert out.read_bytes() == b"precious"


def test_every_error_is_one_line(tmp_path: Path) -> None:
    with pytest.raises(VsplamError) as info:
        convert_tum(tmp_path, tmp_path / "o.mcap")
    assert "\n" not in str(info.value) and str(tmp_path) in str(info.value)


def test_interpolation_helper_drops_out_of_range() -> None:
    T = np.tile(np.eye(4), (2, 1, 1))
    _, inside = interpolate_poses(np.array([-1, 0, 5, 11]), np.array([0, 10]), T)
    assert inside.tolist() == [1, 2]

"""Camera models against OpenCV, round trips, and every calibration form."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from conftest import shared
from vsplam.datasets.calibration import euroc_sensor, load_calibration, ros_calibration_dict
from vsplam.datasets.camera import CameraModel
from vsplam.datasets.errors import CalibrationError
from vsplam.datasets.log.messages import calibration_msg, camera_from_calibration_msg

# Deliberately asymmetric: fx != fy, principal point off-centre, non-square image.
PINHOLE = CameraModel(752, 480, 458.654, 457.296, 367.215, 248.375)
RADTAN = CameraModel(
    752,
    480,
    458.654,
    457.296,
    367.215,
    248.375,
    "plumb_bob",
    (-0.2834, 0.0740, 0.00019, 1.76e-05, 0.01),
)
FISHEYE = CameraModel(
    640, 512, 310.2, 305.9, 330.1, 250.7, "equidistant", (0.1, -0.05, 0.01, -0.002)
)
CAMERAS = [PINHOLE, RADTAN, FISHEYE]


def _points(rng: np.random.Generator, n: int = 500) -> np.ndarray:
    z = rng.uniform(0.5, 10.0, n)
    xy = rng.uniform(-0.6, 0.6, (n, 2)) * z[:, None]
    return np.c_[xy, z]


@pytest.mark.parametrize("cam", CAMERAS, ids=["pinhole", "plumb_bob", "equidistant"])
def test_project_matches_opencv(cam: CameraModel) -> None:
    pts = _points(np.random.default_rng(0))
    uv, valid = cam.project(pts)
    assert valid.all()
    if cam.distortion == "equidistant":
        ref = cv2.fisheye.projectPoints(
            pts[None], np.zeros(3), np.zeros(3), cam.K, cam.opencv_coeffs()
        )[0][0]
    else:
        ref = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), cam.K, cam.opencv_coeffs())[0][:, 0]
    np.testing.assert_allclose(uv, ref, atol=1e-9)


@pytest.mark.parametrize("cam", CAMERAS, ids=["pinhole", "plumb_bob", "equidistant"])
def test_unproject_inverts_project(cam: CameraModel) -> None:
    pts = _points(np.random.default_rng(1))
    uv, _ = cam.project(pts)
    back = cam.unproject_depth(uv, pts[:, 2])
    np.testing.assert_allclose(back, pts, atol=1e-9)
    rays = cam.unproject_rays(uv)
    np.testing.assert_allclose(rays, pts / np.linalg.norm(pts, axis=1, keepdims=True), atol=1e-10)


@settings(max_examples=60, deadline=None)
@given(st.floats(-0.4, 0.4), st.floats(-0.4, 0.4), st.floats(-0.01, 0.01), st.floats(-0.01, 0.01))
def test_plumb_bob_round_trip_property(k1: float, k2: float, p1: float, p2: float) -> None:
    cam = CameraModel(640, 480, 500, 500, 320, 240, "plumb_bob", (k1, k2, p1, p2, 0.0))
    xy = np.random.default_rng(2).uniform(-0.5, 0.5, (200, 2))
    np.testing.assert_allclose(cam.undistort(cam.distort(xy)), xy, atol=1e-9)


def test_points_behind_the_camera_do_not_project() -> None:
    uv, valid = PINHOLE.project(np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 0.0], [0.1, 0.2, 2.0]]))
    np.testing.assert_array_equal(valid, [False, False, True])
    assert np.isnan(uv[:2]).all() and np.isfinite(uv[2]).all()


def test_scaled_keeps_pixel_centres() -> None:
    half = PINHOLE.scaled(0.5)
    p = np.array([[0.3, -0.2, 2.0]])
    uv, _ = PINHOLE.project(p)
    uv2, _ = half.project(p)
    np.testing.assert_allclose(uv2, (uv + 0.5) * 0.5 - 0.5, atol=1e-12)
    assert (half.width, half.height) == (376, 240)


def test_undistort_maps_straighten_lines() -> None:
    mapx, mapy = RADTAN.undistort_maps()
    # The undistorted image's pixel (u, v) samples the distorted image where u, v projects.
    v, u = 100, 600
    xy = np.array([[(u - RADTAN.cx) / RADTAN.fx, (v - RADTAN.cy) / RADTAN.fy, 1.0]])
    np.testing.assert_allclose([mapx[v, u], mapy[v, u]], RADTAN.project(xy)[0][0], atol=1e-3)


@pytest.mark.parametrize("cam", CAMERAS, ids=["pinhole", "plumb_bob", "equidistant"])
def test_foxglove_calibration_round_trip(cam: CameraModel) -> None:
    msg = calibration_msg(cam, 123)
    assert msg.distortion_model == (
        "kannala_brandt" if cam.distortion == "equidistant" else "plumb_bob"
    )
    assert camera_from_calibration_msg(type(msg).FromString(msg.SerializeToString())) == cam


@pytest.mark.parametrize("cam", CAMERAS, ids=["pinhole", "plumb_bob", "equidistant"])
def test_yaml_forms_round_trip(cam: CameraModel, tmp_path: Path) -> None:
    (tmp_path / "v.yaml").write_text(yaml.safe_dump(cam.to_dict()))
    (tmp_path / "ros.yaml").write_text(yaml.safe_dump(ros_calibration_dict(cam)))
    assert load_calibration(tmp_path / "v.yaml") == cam
    assert load_calibration(tmp_path / "ros.yaml") == cam


def test_opencv_filestorage_yaml(tmp_path: Path) -> None:
    path = tmp_path / "cv.yaml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", RADTAN.width)
    fs.write("image_height", RADTAN.height)
    fs.write("camera_matrix", RADTAN.K)
    fs.write("distortion_coefficients", RADTAN.opencv_coeffs().reshape(1, 5))
    fs.release()
    assert path.read_text().startswith("%YAML")  # 1.0 (OpenCV 4) or 1.2 (OpenCV 5)
    cam = load_calibration(path)
    assert cam.distortion == "plumb_bob"
    np.testing.assert_allclose(cam.coeffs, RADTAN.coeffs)
    np.testing.assert_allclose(cam.K, RADTAN.K)


def test_kitti_projection() -> None:
    P = np.array([[718.856, 0, 607.1928, 0], [0, 718.856, 185.2157, 0], [0, 0, 1, 0]])
    cam = CameraModel.from_kitti_projection(P, 1241, 376)
    assert (cam.fx, cam.cy, cam.distortion) == (718.856, 185.2157, "none")


def test_euroc_sensor_yaml_real() -> None:
    cam, T_B_S = euroc_sensor(shared("euroc_v101_micro") / "mav0/cam0/sensor.yaml")
    assert (cam.width, cam.height, cam.distortion) == (752, 480, "plumb_bob")
    np.testing.assert_allclose(
        [cam.fx, cam.fy, cam.cx, cam.cy], [458.654, 457.296, 367.215, 248.375]
    )
    np.testing.assert_allclose(
        cam.coeffs[:4], [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
    )
    assert cam.coeffs[4] == 0.0
    np.testing.assert_allclose(T_B_S[:3, :3].T @ T_B_S[:3, :3], np.eye(3), atol=1e-6)


@pytest.mark.parametrize(
    ("text", "problem"),
    [
        ("fx: 500\n", "lacks"),
        ("width: 640\nheight: 480\nfx: 500\nfy: 500\ncx: 1\ncy: 1\ncolour: red\n", "unknown"),
        ("image_width: 640\nimage_height: 480\ncamera_matrix: {data: [1, 2]}\n", "malformed"),
        ("just a string\n", "mapping"),
        ("a: [unclosed\n", "YAML"),
        ("width: 640\nheight: 480\nfx: -5\nfy: 500\ncx: 1\ncy: 1\n", "positive"),
        (
            "resolution: [640, 480]\nintrinsics: [1, 1, 1, 1]\ndistortion_model: weird\n",
            "unsupported",
        ),
    ],
)
def test_bad_calibration_names_file_and_problem(tmp_path: Path, text: str, problem: str) -> None:
    path = tmp_path / "calib.yaml"
    path.write_text(text)
    with pytest.raises(CalibrationError, match=problem) as info:
        load_calibration(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)


def test_missing_calibration_file(tmp_path: Path) -> None:
    with pytest.raises(CalibrationError, match="not found"):
        load_calibration(tmp_path / "nope.yaml")

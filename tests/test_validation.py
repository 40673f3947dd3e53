"""Bad values end in one line ``vsplam: error: ...`` and exit code 2, never a traceback or a
silently changed value: option values, calibrations and ground-truth files, resource limits
(checked before allocating), SIGTERM and broken pipes, unwritable outputs, Dask addresses."""

from __future__ import annotations

import errno
import os
import signal
import struct
import subprocess
import sys
import time
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import textured_image, write_demo_log
from vsplam.datasets.camera import CameraModel
from vsplam.datasets.errors import CalibrationError, InputError, VsplamError
from vsplam.datasets.log import messages, topics
from vsplam.datasets.log.writer import LogWriter, WriterConfig
from vsplam.tools.cli import main


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def one_line_error(err: str, *parts: str) -> bool:
    """Whether stderr ends in one line ``vsplam: error: ...`` holding ``parts``, after at most
    a few one-line vsplam warnings (an aborted writer says where its partial file is)."""
    lines = err.strip().splitlines()
    return (
        bool(lines)
        and lines[-1].startswith("vsplam: error: ")
        and all(p in lines[-1] for p in parts)
        and all(line.startswith("vsplam: ") and "error" not in line for line in lines[:-1])
    )


# --------------------------------------------------------------------------- 1. option values
BAD_OPTIONS = [
    (["sim", "--demo", "--fps", "nan"], "--fps"),
    (["sim", "--demo", "--fps", "0"], "--fps"),
    (["sim", "--demo", "--fps", "-1"], "--fps"),
    (["sim", "--demo", "--fps", "inf"], "--fps"),
    (["sim", "--demo", "--fps", "2e9"], "--fps"),
    (["sim", "--demo", "--duration", "-1"], "--duration"),
    (["sim", "--demo", "--duration", "inf"], "--duration"),
    (["sim", "--demo", "--speed", "0"], "--speed"),
    (["sim", "--demo", "--radius", "nan"], "--radius"),
    (["sim", "--demo", "--rolling-shutter", "2"], "--rolling-shutter"),
    (["sim", "--demo", "--rolling-shutter", "nan"], "--rolling-shutter"),
    (["sim", "--demo", "--vignetting", "1.5"], "--vignetting"),
    (["sim", "--demo", "--focal-error", "0.9"], "--focal-error"),
    (["sim", "--demo", "--focal-error", "nan"], "--focal-error"),
    (["sim", "--demo", "--noise", "-1"], "--noise"),
    (["sim", "--demo", "--exposure", "inf"], "--exposure"),
    (["sim", "--demo", "--mount-height", "nan"], "--mount-height"),
    (["sim", "--demo", "--seed", "-1"], "--seed"),
    (["sim", "--demo", "--center", "1,nan"], "--center"),
    (["sheet", "x.mcap", "-o", "s.png", "--count", "0"], "--count"),
    (
        ["plan", "demo", "--start", "1,1,0", "--goal", "2,2,0", "-o", "p.mcap", "--focal", "nan"],
        "--focal",
    ),
    (
        ["plan", "demo", "--start", "1,1,0", "--goal", "2,2,0", "-o", "p.mcap", "--fps", "0"],
        "--fps",
    ),
    (
        [
            "plan",
            "x.mcap",
            "--start",
            "1,1,0",
            "--goal",
            "auto",
            "-o",
            "p.mcap",
            "--camera-height",
            "-1",
        ],
        "--camera-height",
    ),
    (
        [
            "plan",
            "demo",
            "--start",
            "1,1,0",
            "--goal",
            "2,2,0",
            "-o",
            "p.mcap",
            "--robot-radius",
            "inf",
        ],
        "--robot-radius",
    ),
    (["run", "x.mcap", "-o", "o.mcap", "--max-frames", "-1"], "--max-frames"),
    (["run", "x.mcap", "-o", "o.mcap", "--max-frames", "0"], "--max-frames"),
    (["run", "x.mcap", "-o", "o.mcap", "--rolling-shutter", "2"], "--rolling-shutter"),
    (["run", "x.mcap", "-o", "o.mcap", "--rolling-shutter", "nan"], "--rolling-shutter"),
    (["eval", "x.mcap", "--gt", "y.mcap", "--from", "inf"], "--from"),
    (["gtcheck", "x.mcap", "--gap", "0"], "--gap"),
    (["gtcheck", "x.mcap", "--window", "0"], "--window"),
    (["gtcheck", "x.mcap", "--every", "0"], "--every"),
    (["gtcheck", "x.mcap", "--depth-offset", "0,0"], "--depth-offset"),
    (["convert", "images", "src", "-o", "o.mcap", "--fps", "0"], "--fps"),
    (
        ["convert", "7scenes", "src", "-o", "o.mcap", "--intrinsics", "525,525,nan,240"],
        "--intrinsics",
    ),
    (["experiment", "table1", "-o", "e", "--worlds", "0"], "--worlds"),
    (["experiment", "table1", "-o", "e", "--jobs", "0"], "-j/--jobs"),
    (["experiment", "table1", "-o", "e", "--seed", "1.5"], "--seed"),
    (["demo", "--seed", "-3"], "--seed"),
    (["bench", "io", "--frames", "0"], "--frames"),
    (["bench", "io", "--frames", "1e12"], "--frames"),
    (["bench", "sfm", "--rolling-shutter", "inf"], "--rolling-shutter"),
    # finite but far beyond anything meaningful (they overflowed or silently passed)
    (["sim", "--demo", "--speed", "1e300"], "--speed"),
    (["sim", "--demo", "--radius", "1e300"], "--radius"),
    (["sim", "--demo", "--duration", "1e300"], "--duration"),
    (["sim", "--demo", "--mount-pitch", "2"], "--mount-pitch"),
    (["sim", "--demo", "--noise", "1e300"], "--noise"),
    (["sim", "--demo", "--gain-sigma", "1e300"], "--gain-sigma"),
    (["sim", "--demo", "--exposure", "1e300"], "--exposure"),
    (
        ["plan", "demo", "--start", "1,1,0", "--goal", "2,2,0", "-o", "p.mcap", "--focal", "1e300"],
        "--focal",
    ),
    (
        [
            "plan",
            "x.mcap",
            "--start",
            "1,1,0",
            "--goal",
            "auto",
            "-o",
            "p.mcap",
            "--camera-height",
            "1e300",
        ],
        "--camera-height",
    ),
    (["experiment", "table1", "-o", "e", "--worlds", "1000000000"], "--worlds"),
    (["experiment", "table1", "-o", "e", "--jobs", "100000"], "-j/--jobs"),
]


@pytest.mark.parametrize(("argv", "option"), BAD_OPTIONS)
def test_bad_option_values_are_one_line(
    tmp_path: Path, monkeypatch, capsys, argv: list[str], option: str
) -> None:
    monkeypatch.chdir(tmp_path)
    code, _, err = run(capsys, *argv)
    assert code == 2
    assert one_line_error(err, f"argument {option}"), err
    assert not any(tmp_path.iterdir())  # refused before any work


def test_usage_errors_are_one_line(capsys) -> None:
    for argv in (["nope"], ["sim", "--bogus"], ["run", "x.mcap"], []):
        code, _, err = run(capsys, *argv)
        assert code == 2 and one_line_error(err), (argv, err)


def test_help_still_works(capsys) -> None:
    code, out, _ = run(capsys, "sim", "--help")
    assert code == 0 and "--fps" in out


def test_option_types() -> None:
    import argparse

    from vsplam.tools import options

    assert options.FRAME_RATE("1e9") == 1e9 and options.POSITIVE_INT("7") == 7
    assert options.floats("x,y,theta")("1,2,3") == (1.0, 2.0, 3.0)
    for parse, text in [
        (options.FRAME_RATE, "1.5e9"),
        (options.POSITIVE, "0"),
        (options.NON_NEGATIVE, "-0.1"),
        (options.FRACTION, "nan"),
        (options.FINITE, "-inf"),
        (options.POSITIVE_INT, "2.5"),
        (options.NON_NEGATIVE_INT, "-1"),
        (options.floats("x,y"), "1,2,3"),
    ]:
        with pytest.raises(argparse.ArgumentTypeError):
            parse(text)
    with pytest.raises(InputError, match="finite"):
        options.comma_floats("1,inf,0", "start", "x,y,theta")


def test_images_fps_zero_is_not_replaced_by_30(tmp_path: Path, capsys) -> None:
    code, _, err = run(
        capsys, "convert", "images", str(tmp_path), "-o", str(tmp_path / "o.mcap"), "--fps", "0"
    )
    assert code == 2 and one_line_error(err, "--fps", "'0'")


# ------------------------------------------------------------- 6. Dask scheduler addresses
@pytest.mark.parametrize(
    "address", ["nonsense", "tcp://host:notaport", "tcp://:8786", "tcp://host:0", "http://h:1"]
)
def test_malformed_scheduler_is_refused_before_any_work(
    tmp_path: Path, capsys, address: str
) -> None:
    out = tmp_path / "exp"
    code, _, err = run(
        capsys, "experiment", "table1", "--worlds", "1", "-o", str(out), "--scheduler", address
    )
    assert code == 2 and one_line_error(err, "argument --scheduler", address)
    assert not out.exists()


def test_well_formed_scheduler_addresses() -> None:
    from vsplam.tools.options import scheduler_address

    for a in ("tcp://127.0.0.1:8786", "tls://scheduler.example:8786", "tcp://[::1]:8786"):
        assert scheduler_address(a) == a


# ------------------------------------------------------------- 2. calibrations and files
@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"width": 640.9}, "width must be an integer"),
        ({"height": float("nan")}, "height must be an integer"),
        ({"width": True}, "width must be an integer"),
        ({"width": 0}, "width must be positive"),
        ({"fx": 1e300}, "implausible"),
        ({"fy": float("inf")}, "fy is not finite"),
        ({"fx": -500.0}, "must be positive"),
        ({"cx": 1e6}, "far outside"),
        ({"cy": float("nan")}, "cy is not finite"),
        ({"distortion": "plumb_bob", "coeffs": (0.1, float("nan"), 0, 0, 0)}, "finite"),
        ({"width": 100_000, "height": 100_000}, "VSPLAM_MAX_IMAGE_PIXELS=1e10"),
    ],
)
def test_calibration_values_are_checked(kwargs: dict, message: str) -> None:
    base = {"width": 640, "height": 480, "fx": 500.0, "fy": 500.0, "cx": 319.5, "cy": 239.5}
    with pytest.raises(CalibrationError, match=message):
        CameraModel(**{**base, **kwargs})


def test_integral_float_sizes_are_accepted() -> None:
    cam = CameraModel(640.0, 480.0, 500.0, 500.0, 319.5, 239.5)
    assert (cam.width, cam.height) == (640, 480) and isinstance(cam.width, int)


def test_calibration_file_with_fractional_width(tmp_path: Path) -> None:
    from vsplam.datasets.calibration import load_calibration

    for text in (
        "width: 640.9\nheight: 480\nfx: 500\nfy: 500\ncx: 320\ncy: 240\n",
        "image_width: 640.9\nimage_height: 480\ncamera_matrix: {data: [500,0,320,0,500,240,0,0,1]}\n",
        "resolution: [640.9, 480]\nintrinsics: [500, 500, 320, 240]\n",
    ):
        path = tmp_path / "cal.yaml"
        path.write_text(text)
        with pytest.raises(CalibrationError, match="width must be an integer"):
            load_calibration(path)


def _binary_file(path: Path) -> Path:
    path.write_bytes(bytes(range(256)) * 4)
    return path


def test_binary_calibration_and_config_are_one_line(tmp_path: Path, capsys) -> None:
    binary = _binary_file(tmp_path / "blob.yaml")
    (tmp_path / "imgs").mkdir()
    code, _, err = run(
        capsys, "convert", "images", str(tmp_path / "imgs"), "--calibration", str(binary),
        "-o", str(tmp_path / "o.mcap"),
    )  # fmt: skip
    assert code == 2 and one_line_error(err, str(binary), "binary"), err
    code, _, err = run(
        capsys, "run", str(tmp_path / "x.mcap"), "-o", str(tmp_path / "o.mcap"),
        "--config", str(binary),
    )  # fmt: skip
    assert code == 2 and one_line_error(err, str(binary), "binary"), err
    for text in ("[1, 2, 3]\n", "7\n", "frontend: {tracking: {rolling_shutter: .nan}}\n"):
        cfg = tmp_path / "cfg.yaml"
        cfg.write_text(text)
        code, _, err = run(
            capsys, "run", str(tmp_path / "x.mcap"), "-o", str(tmp_path / "o.mcap"),
            "--config", str(cfg),
        )  # fmt: skip
        assert code == 2 and one_line_error(err), (text, err)
    out = tmp_path / "x.mcap"
    code, _, err = run(capsys, "sim", str(binary), "--trajectory", "circle", "-o", str(out))
    assert code == 2 and one_line_error(err, str(binary), "binary"), err


def test_config_values_must_be_finite_and_integral() -> None:
    from vsplam.datasets.errors import ConfigError
    from vsplam.frontend.config import FrontendConfig

    with pytest.raises(ConfigError, match="finite"):
        FrontendConfig.from_dict({"init": {"min_parallax_px": float("inf")}})
    with pytest.raises(ConfigError, match="integer"):
        FrontendConfig.from_dict({"init": {"min_tracks": 80.5}})
    with pytest.raises(ConfigError, match="fine_radius: must be >= 0"):
        FrontendConfig.from_dict({"tracking": {"fine_radius": -1}})
    with pytest.raises(ConfigError, match="seed: expected an integer within"):
        FrontendConfig.from_dict({"seed": 1e300})
    with pytest.raises(ConfigError, match="fast_thresholds: expected a list"):
        FrontendConfig.from_dict({"features": {"fast_thresholds": "abc"}})
    with pytest.raises(ConfigError, match="expected true or false"):
        FrontendConfig.from_dict({"tracking": {"refine_trajectory": "no"}})
    assert FrontendConfig.from_dict({"tracking": {"rolling_shutter": -0.5}})


def test_empty_trajectory_and_ground_truth_files(tmp_path: Path, capsys) -> None:
    empty = tmp_path / "empty.txt"
    empty.write_text("# nothing\n")
    code, _, err = run(
        capsys, "sim", "demo", "--trajectory", str(empty), "-o", str(tmp_path / "x.mcap")
    )
    assert code == 2 and one_line_error(err, str(empty), "at least two poses"), err
    seq = tmp_path / "rgbd_dataset_freiburg1_xyz"
    seq.mkdir()
    cv2.imwrite(str(seq / "0.png"), textured_image(np.random.default_rng(0)))
    (seq / "rgb.txt").write_text("1.0 0.png\n")
    (seq / "groundtruth.txt").write_text("# empty\n")
    code, _, err = run(capsys, "convert", "tum", str(seq), "-o", str(tmp_path / "t.mcap"))
    assert code == 2 and one_line_error(err, "groundtruth.txt", "no poses"), err


def _log_with_calibration(path: Path, edit) -> Path:
    cam = CameraModel(640, 480, 500.0, 500.0, 319.5, 239.5, "plumb_bob", (0.1, 0, 0, 0, 0))
    msg = messages.calibration_msg(cam)
    edit(msg)
    rng = np.random.default_rng(0)
    with LogWriter(path, config=WriterConfig(image_chunk_bytes=200_000)) as w:
        w.write(topics.CALIBRATION, msg, 0)
        for i in range(3):
            jpg = cv2.imencode(".jpg", textured_image(rng))[1].tobytes()
            w.write(topics.IMAGE, messages.compressed_image_msg(i, jpg, "jpeg"), i)
    return path


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda m: m.D.__setitem__(1, float("nan")), "distortion coefficients must be finite"),
        (lambda m: m.K.__setitem__(0, 1e300), "implausible"),
    ],
)
def test_run_refuses_a_broken_calibration(tmp_path: Path, capsys, edit, message) -> None:
    log = _log_with_calibration(tmp_path / "in.mcap", edit)
    code, _, err = run(capsys, "run", str(log), "-o", str(tmp_path / "o.mcap"), "--no-ba")
    assert code == 2 and one_line_error(err, str(log), message), err


def test_initializer_treats_a_pair_without_relative_pose_as_no_initialisation(
    monkeypatch,
) -> None:
    import pycolmap

    from vsplam.frontend import initializer
    from vsplam.frontend.config import InitConfig

    def planar_without_pose(*args, **kwargs):
        g = pycolmap.TwoViewGeometry()
        g.config = int(pycolmap.TwoViewGeometryConfiguration.PLANAR)
        g.inlier_matches = np.c_[np.arange(200), np.arange(200)].astype(np.uint32)
        return g

    monkeypatch.setattr(initializer.pycolmap, "estimate_two_view_geometry", planar_without_pose)
    cam = CameraModel(640, 480, 500.0, 500.0, 319.5, 239.5)
    init = initializer.Initializer(cam, InitConfig(), seed=0)
    rng = np.random.default_rng(1)
    init.ref_uv = rng.uniform(20, 460, (200, 2))
    init.cur_uv = init.ref_uv + np.array([30.0, 0.0])
    assert init._attempt() is None
    assert "no relative pose" in init.last_reason


def _tum_line(t: float, q: str) -> str:
    return f"{t:.4f} 0.1 0.2 0.3 {q}\n"


@pytest.mark.parametrize(
    ("quaternion", "message"),
    [("nan 0 0 1", "line 2: non-finite"), ("0 0 0 0", "line 2: quaternion has zero norm")],
)
def test_tum_ground_truth_with_a_bad_quaternion(
    tmp_path: Path, capsys, quaternion: str, message: str
) -> None:
    from vsplam.datasets.importers.tum import read_tum_trajectory

    path = tmp_path / "gt.txt"
    path.write_text(_tum_line(1.0, "0 0 0 1") + _tum_line(1.1, quaternion))
    with pytest.raises(InputError, match=message) as info:
        read_tum_trajectory(path)
    assert str(path) in str(info.value)
    out = tmp_path / "x.mcap"
    code, _, err = run(capsys, "sim", "demo", "--trajectory", str(path), "-o", str(out))
    assert code == 2 and one_line_error(err, str(path), message)


@pytest.mark.parametrize(
    ("row", "message"),
    [("nan,0,0,1", "line 3: non-finite"), ("0,0,0,0", "line 3: quaternion has zero norm")],
)
def test_euroc_ground_truth_with_a_bad_quaternion(tmp_path: Path, row: str, message: str) -> None:
    from vsplam.datasets.importers.euroc import read_euroc_groundtruth

    path = tmp_path / "data.csv"
    path.write_text(f"#timestamp,x,y,z,qw,qx,qy,qz\n1000,0,0,0,1,0,0,0\n2000,0.1,0,0,{row}\n")
    with pytest.raises(InputError, match=message):
        read_euroc_groundtruth(path, np.eye(4))


def test_kitti_poses_and_times_with_nan(tmp_path: Path) -> None:
    from vsplam.datasets.importers.kitti import read_kitti_poses, read_kitti_times

    good = "1 0 0 0 0 1 0 0 0 0 1 0"
    path = tmp_path / "00.txt"
    path.write_text(f"{good}\n{good.replace('1 0 0 0 0', '1 0 0 nan 0', 1)}\n")
    with pytest.raises(InputError, match="line 2: non-finite") as info:
        read_kitti_poses(path)
    assert str(info.value).count(str(path)) == 1
    path.write_text(f"{good}\n2 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(InputError, match=r"line 2: .*not orthonormal"):
        read_kitti_poses(path)
    times = tmp_path / "times.txt"
    times.write_text("0.0\nnan\n")
    with pytest.raises(InputError, match="line 2: non-finite"):
        read_kitti_times(times)
    _binary_file(times)
    with pytest.raises(InputError, match="binary"):
        read_kitti_times(times)


# ------------------------------------------------------------------- 3. resource limits
def _png_claiming(width: int, height: int) -> bytes:
    """A small real PNG whose IHDR (CRC fixed) claims ``width`` x ``height``."""
    data = bytearray(cv2.imencode(".png", np.zeros((4, 4), np.uint8))[1].tobytes())
    data[16:24] = struct.pack(">II", width, height)
    data[29:33] = struct.pack(">I", zlib.crc32(bytes(data[12:29])))
    return bytes(data)


def test_image_size_is_checked_from_the_header(monkeypatch) -> None:
    from vsplam.datasets.imagesize import check_image_size, image_size

    assert image_size(_png_claiming(20000, 20000)) == (20000, 20000)
    jpg = cv2.imencode(".jpg", np.zeros((48, 64), np.uint8))[1].tobytes()
    webp = cv2.imencode(".webp", np.zeros((48, 64, 3), np.uint8))[1].tobytes()
    assert image_size(jpg) == image_size(webp) == (64, 48)
    with pytest.raises(InputError, match=r"VSPLAM_MAX_IMAGE_PIXELS=4e8") as info:
        check_image_size(_png_claiming(20000, 20000), "big.png")
    assert "20000x20000" in str(info.value) and str(info.value).startswith("big.png: ")
    monkeypatch.setenv("VSPLAM_MAX_IMAGE_PIXELS", "5e8")
    assert check_image_size(_png_claiming(20000, 20000), "big.png") == (20000, 20000)
    monkeypatch.setenv("VSPLAM_MAX_IMAGE_PIXELS", "lots")
    with pytest.raises(VsplamError, match="VSPLAM_MAX_IMAGE_PIXELS must be a positive number"):
        check_image_size(jpg, "x.jpg")


def test_run_refuses_huge_images_before_decoding(tmp_path: Path, capsys) -> None:
    log = tmp_path / "huge.mcap"
    cam = CameraModel(640, 480, 500.0, 500.0, 319.5, 239.5)
    with LogWriter(log) as w:
        w.write(topics.CALIBRATION, messages.calibration_msg(cam), 0)
        for i in range(3):
            w.write(
                topics.IMAGE,
                messages.compressed_image_msg(i, _png_claiming(20000, 20000), "png"),
                i,
            )
    code, _, err = run(capsys, "run", str(log), "-o", str(tmp_path / "o.mcap"), "--no-ba")
    assert code == 2 and one_line_error(err, str(log), "frame 0", "VSPLAM_MAX_IMAGE_PIXELS")


def test_run_image_limit_is_configurable(tmp_path: Path, capsys, monkeypatch) -> None:
    log = tmp_path / "in.mcap"
    write_demo_log(log, n=3)
    monkeypatch.setenv("VSPLAM_MAX_IMAGE_PIXELS", "1000")
    code, _, err = run(capsys, "run", str(log), "-o", str(tmp_path / "o.mcap"), "--no-ba")
    assert code == 2 and one_line_error(err, "640x480", "VSPLAM_MAX_IMAGE_PIXELS")


def test_import_refuses_huge_images(tmp_path: Path, capsys) -> None:
    src = tmp_path / "imgs"
    src.mkdir()
    (src / "000.png").write_bytes(_png_claiming(30000, 20000))
    cal = tmp_path / "cal.yaml"
    cal.write_text("width: 640\nheight: 480\nfx: 500\nfy: 500\ncx: 320\ncy: 240\n")
    code, _, err = run(
        capsys, "convert", "images", str(src), "--calibration", str(cal),
        "-o", str(tmp_path / "o.mcap"),
    )  # fmt: skip
    assert code == 2 and one_line_error(err, "000.png", "30000x20000", "VSPLAM_MAX_IMAGE_PIXELS")


def test_sim_frame_count_is_bounded(tmp_path: Path, capsys, monkeypatch) -> None:
    out = tmp_path / "x.mcap"
    code, _, err = run(capsys, "sim", "--demo", "--fps", "1e9", "--duration", "1", "-o", str(out))
    assert code == 2 and one_line_error(err, "1e+09 frames", "VSPLAM_MAX_SIM_FRAMES")
    monkeypatch.setenv("VSPLAM_MAX_SIM_FRAMES", "10")
    code, _, err = run(capsys, "sim", "--demo", "--duration", "1", "-o", str(out))
    assert code == 2 and one_line_error(err, "31 frames", "VSPLAM_MAX_SIM_FRAMES=31")
    assert not out.exists()


@pytest.mark.parametrize(
    ("yaml_text", "message"),
    [
        ("rooms: [[0, 0, 1000000, 1000000]]\n", "VSPLAM_MAX_WORLD_TEXELS"),
        ("rooms: [[0, 0, 8, 6]]\ntexel_size: 1.0e-6\n", "VSPLAM_MAX_WORLD_TEXELS"),
        ("rooms: [[0, 0, .nan, 6]]\n", "not 4 numbers"),
        ("rooms: [[0, 0, 8, 6]]\nwall_height: 1.0e+300\n", "wall height"),
        (
            "rooms: [[0, 0, 8, 6]]\nobstacles: [{kind: box, center: [.inf, 1], size: [1, 1]}]\n",
            "obstacle",
        ),
    ],
)
def test_world_size_and_texels_are_checked_on_load(
    tmp_path: Path, capsys, yaml_text: str, message: str
) -> None:
    world = tmp_path / "w.yaml"
    world.write_text("format: vsplam.world/1\n" + yaml_text)
    t0 = time.perf_counter()
    code, _, err = run(
        capsys, "sim", str(world), "--trajectory", "circle", "-o", str(tmp_path / "x.mcap")
    )
    assert code == 2 and one_line_error(err, str(world), message), err
    assert time.perf_counter() - t0 < 5


def test_world_texel_limit_is_configurable(monkeypatch) -> None:
    from vsplam.datasets.sim.world import World, demo_world

    text = demo_world().to_yaml()
    monkeypatch.setenv("VSPLAM_MAX_WORLD_TEXELS", "1e6")
    with pytest.raises(InputError, match=r"VSPLAM_MAX_WORLD_TEXELS=1\.2e7"):
        World.from_yaml(text, "demo.yaml")


# ------------------------------------------------------------- 4. SIGTERM and broken pipes
def test_sigterm_raises_terminated_and_the_handler_is_restored() -> None:
    from vsplam.tools.signals import Terminated, sigterm_as_interrupt

    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(Terminated), sigterm_as_interrupt():
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(1)
    assert signal.getsignal(signal.SIGTERM) == before


def test_sigterm_is_reinstalled_after_importing_pycolmap() -> None:
    code = (
        "import os, signal, sys\n"
        "from vsplam.tools.signals import Terminated, sigterm_as_interrupt\n"
        "with sigterm_as_interrupt():\n"
        "    import pycolmap\n"
        "    try:\n"
        "        os.kill(os.getpid(), signal.SIGTERM)\n"
        "        import time; time.sleep(5)\n"
        "    except Terminated:\n"
        "        print('terminated')\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0 and res.stdout.strip() == "terminated", res.stderr[-2000:]
    assert "stack trace" not in res.stderr


def test_sigterm_finishes_the_partial_log(tmp_path: Path) -> None:
    log = tmp_path / "in.mcap"
    write_demo_log(log, n=60)
    out = tmp_path / "out.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-m", "vsplam.tools.cli", "run", str(log), "-o", str(out), "--no-ba"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 60
    while not list(tmp_path.glob("*partial*")) and time.monotonic() < deadline:
        time.sleep(0.1)
    time.sleep(0.5)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    if proc.returncode == 0:
        pytest.skip("the run finished before SIGTERM arrived")
    assert proc.returncode == 143, err
    assert err.strip().splitlines()[-1] == "vsplam: terminated", err
    assert "Traceback" not in err and "stack trace" not in err and "SIGTERM" not in err
    from vsplam.datasets.log.reader import LogReader

    partial = [p for p in tmp_path.iterdir() if "partial" in p.name]
    assert len(partial) == 1 and not out.exists()
    with LogReader(partial[0]) as r:
        assert r.schema_of(topics.CALIBRATION) is not None


def test_broken_pipe_ends_quietly(tmp_path: Path) -> None:
    log = tmp_path / "in.mcap"
    write_demo_log(log, n=5)
    proc = subprocess.Popen(
        [sys.executable, "-m", "vsplam.tools.cli", "info", str(log)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    proc.stdout.close()  # the reader is gone before vsplam writes (``| head -0``)
    err = proc.stderr.read().decode()
    proc.wait(timeout=60)
    assert proc.returncode in (0, 141) and err == "", err


def test_broken_pipe_in_process(monkeypatch, capsys) -> None:
    from vsplam.tools import cli

    def broken(args):
        raise BrokenPipeError(errno.EPIPE, "Broken pipe")

    monkeypatch.setitem(cli.COMMANDS, "info", broken)
    code, _, err = run(capsys, "info", "x.mcap")
    assert code == 141 and err == ""


# -------------------------------------------------------------------- 5. output errors
def test_output_under_a_file_is_one_line(tmp_path: Path, capsys) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    for argv in (
        ["sim", "--demo", "--duration", "0.2", "-o", str(blocker / "x.mcap")],
        ["sim", "--demo", "--duration", "0.2", "-o", str(blocker / "a" / "b" / "x.mcap")],
    ):
        code, _, err = run(capsys, *argv)
        assert code == 2 and one_line_error(err, "cannot write", str(blocker)), err
    assert blocker.read_text() == "not a folder"


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_output_folder_is_one_line(tmp_path: Path, capsys) -> None:
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o500)
    try:
        code, _, err = run(
            capsys, "sim", "--demo", "--duration", "0.2", "-o", str(folder / "x.mcap")
        )
    finally:
        folder.chmod(0o700)
    assert code == 2 and one_line_error(err, str(folder), "cannot write"), err


@pytest.mark.parametrize(
    ("exc", "parts"),
    [
        (OSError(errno.ENOSPC, "No space left on device"), ["OUT", "cannot write", "No space"]),
        (
            OSError(errno.EROFS, "Read-only file system", "/mnt/ro/OUT.partial"),
            ["/mnt/ro/OUT.partial", "cannot write", "Read-only"],
        ),
        (
            PermissionError(errno.EACCES, "Permission denied", "/data/OUT.tmp"),
            ["/data/OUT.tmp", "cannot write (Permission denied)"],
        ),
        (
            PermissionError(errno.EACCES, "Permission denied", "/data/input.mcap"),
            ["/data/input.mcap: Permission denied"],
        ),
    ],
)
def test_os_errors_reaching_main_are_one_line(
    monkeypatch, capsys, exc: OSError, parts: list[str]
) -> None:
    from vsplam.tools import cli

    def failing(args):
        raise exc

    monkeypatch.setitem(cli.COMMANDS, "sheet", failing)
    code, _, err = run(capsys, "sheet", "/data/input.mcap", "-o", "/data/OUT")
    assert code == 2 and one_line_error(err, *parts), err


def test_os_errors_without_a_file_still_raise(monkeypatch, capsys) -> None:
    from vsplam.tools import cli

    def failing(args):
        raise ConnectionRefusedError(errno.ECONNREFUSED, "Connection refused")

    monkeypatch.setitem(cli.COMMANDS, "info", failing)
    with pytest.raises(ConnectionRefusedError):
        main(["info", "x.mcap"])

"""Reading and writing calibration files in the forms the field uses.

Recognised YAML forms (detected by their keys):

- vsplam: ``width, height, fx, fy, cx, cy, distortion, coeffs`` (:meth:`CameraModel.to_dict`).
- ROS camera_info YAML (camera_calibration's output): ``image_width, image_height,
  camera_matrix.data, distortion_model, distortion_coefficients.data``.
- OpenCV FileStorage (``%YAML:1.0`` with ``!!opencv-matrix``): ``image_width, image_height,
  camera_matrix, distortion_coefficients`` (optional ``distortion_model``).
- EuRoC/Kalibr sensor.yaml: ``resolution, intrinsics [fu fv cu cv], distortion_model,
  distortion_coefficients`` and ``T_BS``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import yaml

from vsplam.datasets.camera import CameraModel, _distortion_name
from vsplam.datasets.errors import CalibrationError, VsplamError
from vsplam.datasets.textfile import read_text


class _OpenCVLoader(yaml.SafeLoader):
    """SafeLoader that understands OpenCV's ``!!opencv-matrix`` tag."""


def _opencv_matrix(loader: yaml.SafeLoader, node: yaml.Node) -> dict[str, Any]:
    return loader.construct_mapping(node, deep=True)


_OpenCVLoader.add_constructor("tag:yaml.org,2002:opencv-matrix", _opencv_matrix)


def read_yaml(path: str | Path) -> dict[str, Any]:
    """Parse a YAML file, tolerating OpenCV's ``%YAML:1.0`` header and matrix tags."""
    path = Path(path)
    text = read_text(path, "calibration", CalibrationError)
    if text.startswith("%YAML"):  # OpenCV writes "%YAML:1.0" or "%YAML 1.2"; PyYAML reads 1.1
        text = text.split("\n", 1)[1] if "\n" in text else ""
    try:
        data = yaml.load(text, Loader=_OpenCVLoader)
    except yaml.YAMLError as exc:
        raise CalibrationError(path, f"not valid YAML ({str(exc).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise CalibrationError(path, "expected a YAML mapping")
    return data


def _matrix_values(entry: Any, n: int | None = None) -> np.ndarray:
    """Values of a ROS ``{rows, cols, data}``, OpenCV matrix or plain list entry."""
    values = entry.get("data") if isinstance(entry, dict) else entry
    arr = np.asarray(values, dtype=np.float64).ravel()
    if n is not None and arr.size != n:
        raise ValueError(f"expected {n} values, got {arr.size}")
    return arr


def camera_from_mapping(d: dict[str, Any]) -> CameraModel:
    """A CameraModel from any of the recognised YAML forms (see module docstring)."""
    try:
        if "fx" in d:
            return CameraModel.from_dict(d)
        if "intrinsics" in d:  # EuRoC / Kalibr
            fu, fv, cu, cv = _matrix_values(d["intrinsics"], 4)
            w, h = d["resolution"]
            coeffs = _matrix_values(d.get("distortion_coefficients", []))
            model = _distortion_name(d.get("distortion_model", "none"), coeffs)
            return CameraModel(w, h, fu, fv, cu, cv, model, tuple(coeffs))
        if "camera_matrix" in d:  # ROS or OpenCV
            K = _matrix_values(d["camera_matrix"], 9)
            coeffs = _matrix_values(d.get("distortion_coefficients", []))
            model = d.get("distortion_model", "plumb_bob" if coeffs.size else "none")
            return CameraModel.from_ros(d["image_width"], d["image_height"], K, coeffs, model)
    except VsplamError:
        raise
    except (KeyError, TypeError, ValueError) as exc:
        raise CalibrationError(
            None, f"malformed calibration ({type(exc).__name__}: {exc})"
        ) from None
    raise CalibrationError(
        None, "unrecognised calibration form (expected vsplam, ROS, OpenCV or EuRoC keys)"
    )


def load_calibration(path: str | Path) -> CameraModel:
    """Load a calibration YAML in any recognised form; errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(path, "calibration file not found")
    try:
        return camera_from_mapping(read_yaml(path))
    except CalibrationError as exc:
        if exc.path is None:
            raise CalibrationError(path, exc.problem) from None
        raise


def euroc_sensor(path: str | Path) -> tuple[CameraModel, np.ndarray]:
    """Camera and T_B_S (4, 4; sensor/camera -> body) from a EuRoC cam sensor.yaml."""
    path = Path(path)
    d = read_yaml(path)
    try:
        cam = camera_from_mapping(d)
        T_B_S = _matrix_values(d["T_BS"], 16).reshape(4, 4)
    except CalibrationError as exc:
        raise CalibrationError(path, exc.problem) from None
    except (KeyError, ValueError) as exc:
        raise CalibrationError(path, f"malformed T_BS ({exc})") from None
    return cam, T_B_S


def ros_calibration_dict(cam: CameraModel, name: str = "camera") -> dict[str, Any]:
    """The ROS camera_info YAML form of a camera."""
    model, D = cam.ros_distortion()
    return {
        "image_width": cam.width,
        "image_height": cam.height,
        "camera_name": name,
        "camera_matrix": {"rows": 3, "cols": 3, "data": cam.K.ravel().tolist()},
        "distortion_model": model,
        "distortion_coefficients": {"rows": 1, "cols": len(D), "data": D},
        "rectification_matrix": {"rows": 3, "cols": 3, "data": np.eye(3).ravel().tolist()},
        "projection_matrix": {"rows": 3, "cols": 4, "data": cam.projection_matrix()},
    }

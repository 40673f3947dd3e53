"""Frontend configuration: every threshold is a named field with its PTAM / paper default.

Pixel quantities are level-0 pixels unless a name says otherwise.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from vsplam.datasets.errors import ConfigError


@dataclass(frozen=True)
class FeatureConfig:
    levels: int = 4
    fast_thresholds: tuple[int, ...] = (10, 15, 15, 10)  # PTAM's per-level FAST-10 thresholds
    max_corners_per_level: int = 3000


@dataclass(frozen=True)
class TrackingConfig:
    patch_size: int = 8
    max_zssd_per_pixel: float = 500.0  # PTAM: accept a match below 64 * 500
    coarse_levels: tuple[int, ...] = (3, 2)  # PTAM's coarse stage: the top two levels
    coarse_min_points: int = 20
    coarse_max_points: int = 60
    coarse_radius: float = 30.0  # search radius of the coarse stage (level-0 pixels at level 0)
    coarse_speed_px: float = 8.0  # use the coarse stage when predicted image motion exceeds this
    fine_max_points: int = 1000
    fine_radius: float = 10.0
    min_search_radius_level: float = 2.5  # pixels at the search level
    subpixel_iterations: int = 6
    pose_loss_scale_px: float = 2.0  # Cauchy scale of the robust pose refinement
    pose_iterations: int = 15
    motion_decay: float = 0.9  # PTAM's decaying constant-velocity model
    quality_good: float = 0.3  # fraction found above which tracking is good
    quality_lost: float = 0.13  # below which it is lost
    min_found_for_pose: int = 10
    poor_fine_passes: int = 1  # extra fine searches from the refined pose when tracking is poor
    # The trajectory after BA: re-solve every tracked frame's pose from its matches against
    # the final map (motion-only BA) instead of only re-anchoring it to its keyframe.
    refine_trajectory: bool = True
    border: int = 6
    # Rolling shutter: the fraction of the frame interval that reading the rows top to
    # bottom takes (0: global shutter, negative: bottom to top). A property of the sensor;
    # with it the frontend searches where a moving camera's rows put a point and gives
    # pose, triangulation and BA first-order global-shutter positions (rolling_shutter.py).
    rolling_shutter: float = 0.0

    def __post_init__(self) -> None:
        if not math.isfinite(self.rolling_shutter) or abs(self.rolling_shutter) > 1.0:
            raise ConfigError(
                f"frontend.tracking.rolling_shutter must be in [-1, 1] (fraction of the frame interval), got {self.rolling_shutter}"
            )


@dataclass(frozen=True)
class InitConfig:
    max_corners: int = 1200
    min_corner_distance: int = 8
    min_tracks: int = 80
    min_parallax_px: float = 25.0  # median image motion before a two-view attempt
    min_triangulation_deg: float = 2.0  # median angle of a valid initial map
    min_point_angle_deg: float = 0.8
    max_reprojection_px: float = 2.0
    min_inliers: int = 60
    max_frames: int = 90  # restart from the current frame after this many failed frames
    ransac_max_error_px: float = 2.0


@dataclass(frozen=True)
class KeyframeConfig:
    min_frames_between: int = 5  # the paper's n
    min_distance_over_depth: float = 0.1  # distance to the nearest keyframe / mean scene depth
    max_frames_between: int = 60  # add one anyway (if tracking is good) after this many frames


@dataclass(frozen=True)
class MappingConfig:
    shi_tomasi_min: float = 0.001  # min-eigenvalue score (cv2.cornerMinEigenVal units, 3x3 block)
    max_candidates_per_level: int = 250
    min_distance_to_existing_px: float = 10.0
    epipolar_band_px: float = 2.0  # distance of a corner to the epipolar segment (level px)
    depth_range_factor: float = 2.0  # search depths from min / f of the points in view ...
    # ... that have been found in at least this many frames. A new point at a wrong depth
    # must not set the next keyframe's range: a robot nearing a wall (90-130 points in view,
    # 3-5 cm keyframe baselines) took epipolar matches at half the nearest depth, the next
    # keyframe's range started at those points and searched nearer still, and the map's
    # scale fell 20-fold in 10 frames (simulated world 10, 130 cm ATE). Points found in
    # fewer frames count only when fewer than 10 points in view are older.
    depth_range_min_found: int = 10
    # ... out to this many times their max depth (in effect to infinity: beyond the depths
    # in view, where a turn towards a far wall puts every new point; min_parallax_deg
    # rejects what is too far to triangulate). A segment that stops short of a point's true
    # depth cannot contain its match and gives a wrong one, at a wrong (too near) depth.
    max_depth_factor: float = 1000.0
    max_zssd_per_pixel: float = 500.0
    # ... and at most this fraction of the template's own zero-mean energy (its SSD to a flat
    # patch; for patches of equal contrast 0.3 is a correlation above about 0.85). Along an
    # epipolar segment the true corner is often not among the FAST corners, and the best other
    # corner passed the absolute threshold alone: on a fast simulated turn 11% of the new
    # points' matches were more than 2 level pixels off (13-19% at levels 1-3), with this
    # test 0.2%; the map's median error fell from 4.2 to 3.7 cm, on 7-Scenes from 4.6 to 4.4.
    max_relative_zssd: float = 0.3
    # Lowest triangulation angle of a new point. 1 deg kept every point of a far wall out
    # of the map while a slow, turning robot's baseline was small (4-5 m away, 0.4 deg of
    # parallax): tracking then rested on a few tens of near points, drifted by 2 deg, and
    # the first keyframe whose (wrong) parallax passed 1 deg put the far wall at a fraction
    # of its depth. Far points with a small angle have uncertain depth but pin rotation.
    min_parallax_deg: float = 0.5
    max_reprojection_px: float = 2.5


@dataclass(frozen=True)
class RelocConfig:
    sbi_size: tuple[int, int] = (40, 30)  # PTAM's small blurry image
    sbi_blur_sigma: float = 2.5
    lost_frames_before_reloc: int = 2
    max_reloc_frames: int = 60  # after this many failed frames, start a new map segment
    good_frames_to_recover: int = 2


@dataclass(frozen=True)
class FrontendConfig:
    features: FeatureConfig = field(default_factory=FeatureConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    init: InitConfig = field(default_factory=InitConfig)
    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)
    mapping: MappingConfig = field(default_factory=MappingConfig)
    reloc: RelocConfig = field(default_factory=RelocConfig)
    seed: int = 0  # seeds every RANSAC

    def with_rolling_shutter(self, readout: float) -> FrontendConfig:
        """This config with the camera's rolling-shutter readout (``tracking.rolling_shutter``)."""
        return dataclasses.replace(
            self, tracking=dataclasses.replace(self.tracking, rolling_shutter=readout)
        )

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_yaml(self) -> str:
        return yaml.safe_dump(_plain(self.to_dict()), sort_keys=False)

    @staticmethod
    def from_dict(d: dict[str, Any]) -> FrontendConfig:
        return _build(FrontendConfig, d, "frontend")

    @staticmethod
    def load(path: str | Path) -> FrontendConfig:
        try:
            d = yaml.safe_load(Path(path).read_text()) or {}
        except (OSError, yaml.YAMLError) as exc:
            raise ConfigError(f"{path}: cannot read config ({exc})") from None
        return FrontendConfig.from_dict(d.get("frontend", d))


def _plain(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, tuple | list):
        return [_plain(x) for x in v]
    return v


SIGNED_FIELDS = frozenset({"rolling_shutter"})
"""Numeric config fields that may be negative; every other one is >= 0."""
MAX_CONFIG_INT = 2**31 - 1
MAX_CONFIG_FLOAT = 1e9
"""Bounds on numeric config values (magnitude)."""


def _value(default: Any, value: Any, where: str, name: str) -> Any:
    """``value`` converted to the type of ``default`` and checked: numbers finite, integers
    integral, both within the bounds above and non-negative unless ``name`` is signed."""
    kind = type(default)
    if kind in (int, float) and (isinstance(value, bool) or isinstance(value, str)):
        raise ConfigError(f"{where}.{name}: expected {kind.__name__}, got {value!r}")
    try:
        out = kind(value)
    except (TypeError, ValueError, OverflowError):
        raise ConfigError(f"{where}.{name}: expected {kind.__name__}, got {value!r}") from None
    if kind is float:
        if not math.isfinite(out) or abs(out) > MAX_CONFIG_FLOAT:
            raise ConfigError(
                f"{where}.{name}: expected a finite number within {MAX_CONFIG_FLOAT:g}, "
                f"got {value!r}"
            )
    elif kind is int:
        if isinstance(value, float) and value != out:
            raise ConfigError(f"{where}.{name}: expected an integer, got {value!r}")
        if abs(out) > MAX_CONFIG_INT:
            raise ConfigError(
                f"{where}.{name}: expected an integer within {MAX_CONFIG_INT}, got {value!r}"
            )
    if kind in (int, float) and out < 0 and name not in SIGNED_FIELDS:
        raise ConfigError(f"{where}.{name}: must be >= 0, got {value!r}")
    return out


def _build(cls: type, d: dict[str, Any], where: str) -> Any:
    """A config dataclass from a dict; unknown keys are errors that list the valid ones, and
    values are checked by :func:`_value` (tuples element by element)."""
    if not isinstance(d, dict):
        raise ConfigError(f"{where}: expected a mapping, got {type(d).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(d) - set(fields)
    if unknown:
        raise ConfigError(f"{where}: unknown keys {sorted(unknown)}; valid: {sorted(fields)}")
    kwargs = {}
    for name, value in d.items():
        default = getattr(cls(), name)
        if dataclasses.is_dataclass(default):
            kwargs[name] = _build(type(default), value, f"{where}.{name}")
        elif isinstance(default, tuple):
            if not isinstance(value, list | tuple) or (default and not value):
                raise ConfigError(f"{where}.{name}: expected a list of numbers, got {value!r}")
            kwargs[name] = tuple(
                _value(default[0], v, where, name) if default else v for v in value
            )
        elif isinstance(default, bool):
            if not isinstance(value, bool):
                raise ConfigError(f"{where}.{name}: expected true or false, got {value!r}")
            kwargs[name] = value
        else:
            kwargs[name] = _value(default, value, where, name)
    return cls(**kwargs)

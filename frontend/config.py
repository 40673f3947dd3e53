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

from vsplam.datasets import config_io
from vsplam.datasets.errors import ConfigError


@dataclass(frozen=True)
class FeatureConfig:
    levels: int = 4
    """Pyramid levels (level l is the image downsampled 2^l times)."""
    fast_thresholds: tuple[int, ...] = (10, 15, 15, 10)
    """FAST-10 threshold per level (PTAM's); the last one serves any further level."""
    max_corners_per_level: int = 3000
    """Corners kept per level (the strongest FAST responses)."""


@dataclass(frozen=True)
class TrackingConfig:
    max_zssd_per_pixel: float = 500.0
    """A match is accepted below this zero-mean SSD per patch pixel (PTAM: 64 * 500)."""
    coarse_levels: tuple[int, ...] = (3, 2)
    """Pyramid levels of the coarse stage (PTAM's: the top two)."""
    coarse_min_points: int = 20
    """Fewest coarse-stage candidates for the coarse stage to run (half of them must be
    found for its pose to be used)."""
    coarse_max_points: int = 60
    """Most points searched in the coarse stage (spread over the candidates)."""
    coarse_radius: float = 30.0
    """Search radius of the coarse stage (level-0 pixels, scaled down with the level)."""
    coarse_speed_px: float = 8.0
    """The coarse stage runs when the predicted image motion exceeds this (pixels)."""
    fine_max_points: int = 1000
    """Most points searched in the fine stage (spread over the visible ones)."""
    fine_radius: float = 10.0
    """Search radius of the fine stage (level-0 pixels, scaled down with the level)."""
    min_search_radius_level: float = 2.5
    """Smallest search radius, in pixels of the search level."""
    subpixel_iterations: int = 6
    """Iterations of the sub-pixel (inverse-compositional) alignment of a match."""
    subpixel_max_shift: float = 3.0
    """A match whose sub-pixel alignment moves it this far or farther from its FAST corner
    (search-level pixels) is dropped."""
    min_depth: float = 0.01
    """A map point closer to the camera than this depth (map units) is not searched."""
    min_warp_determinant: float = 1e-6
    """A point whose patch warp (source keyframe to current image) has a smaller
    |determinant| (its patch seen edge-on or shrunk to nothing) is not searched."""
    pose_loss_scale_px: float = 2.0
    """Cauchy scale of the robust pose refinement: the level-0 measurement sigma."""
    pose_iterations: int = 15
    """Iterations of the robust pose refinement."""
    inlier_sigmas: float = 3.0
    """After the pose refinement a match is an inlier within this many sigmas of its level
    (sigma: ``pose_loss_scale_px`` * 2^level)."""
    motion_decay: float = 0.9
    """PTAM's decaying constant-velocity model: the predicted motion is this times the last."""
    quality_good: float = 0.3
    """Tracking is good when at least this fraction of the searched points is found."""
    quality_lost: float = 0.13
    """Tracking is lost when less than this fraction is found."""
    min_found_for_pose: int = 10
    """Fewest found points for a pose (fewer: the frame is lost)."""
    poor_fine_passes: int = 1
    """Extra fine searches from the refined pose when tracking is poor."""
    cull_min_attempts: int = 20
    """PTAM's culling: a point searched for more than this many times ..."""
    cull_min_found_fraction: float = 0.2
    """... and found in less than this fraction of them is deleted."""
    refine_trajectory: bool = True
    """The trajectory after BA re-solves every tracked frame's pose from its matches against
    the final map (motion-only BA), rather than only re-anchoring it to its keyframe."""
    border: int = 6
    """Corners and searched points stay this many pixels inside the image."""
    rolling_shutter: float = 0.0
    """Rolling shutter: the fraction of the frame interval that reading the rows top to
    bottom takes (0: global shutter, negative: bottom to top). A property of the sensor;
    with it the frontend searches where a moving camera's rows put a point and gives pose,
    triangulation and BA first-order global-shutter positions (rolling_shutter.py)."""

    def __post_init__(self) -> None:
        if not math.isfinite(self.rolling_shutter) or abs(self.rolling_shutter) > 1.0:
            raise ConfigError(
                f"frontend.tracking.rolling_shutter must be in [-1, 1] (fraction of the frame interval), got {self.rolling_shutter}"
            )


@dataclass(frozen=True)
class InitConfig:
    max_corners: int = 1200
    """Most corners tracked from the reference frame."""
    min_corner_distance: int = 8
    """Smallest distance between two reference corners (pixels)."""
    min_tracks: int = 80
    """With fewer surviving tracks the initialisation restarts from a new reference frame."""
    min_parallax_px: float = 25.0
    """Median image motion of the tracks before a two-view attempt."""
    min_triangulation_deg: float = 2.0
    """Median triangulation angle of a valid initial map."""
    min_point_angle_deg: float = 0.8
    """Smallest triangulation angle of an initial point."""
    max_reprojection_px: float = 2.0
    """Largest reprojection error of an initial point."""
    min_inliers: int = 60
    """Fewest two-view inliers (and well-triangulated points) of a valid initial map."""
    max_frames: int = 90
    """After this many frames without success the current frame becomes the reference."""
    ransac_max_error_px: float = 2.0
    """RANSAC inlier threshold of the two-view geometry."""


@dataclass(frozen=True)
class KeyframeConfig:
    min_frames_between: int = 5
    """Fewest frames between two keyframes (the paper's n)."""
    min_distance_over_depth: float = 0.1
    """A keyframe is added when its distance to the nearest keyframe, over the median depth
    of the points it measures, exceeds this."""
    max_frames_between: int = 60
    """After this many frames a keyframe is added anyway (if tracking is good), unless an
    earlier pass mapped the place: a keyframe near the camera, with at least
    ``revisit_min_age`` keyframes added after it, sees ``revisit_overlap`` of its view."""
    revisit_overlap: float = 0.75
    """The view overlap at which a place counts as mapped for ``max_frames_between``: a
    camera that drives through a place again (a second lap) adds no keyframes there, and
    the map stops growing where it has been. Below the overlap of two keyframes the
    distance rule spaces (about 0.83 on the simulator's circle)."""
    revisit_min_age: int = 10
    """Keyframes added after a keyframe before it counts for ``revisit_overlap``: the
    keyframes of the stretch being driven do not make it a revisit. A robot creeping
    through a sparsely mapped place (26 points found) needs the keyframes that
    ``max_frames_between`` adds there, though the last keyframe sees the whole view."""
    min_view_overlap: float = 0.6
    """A keyframe is also added when the last keyframe sees less than this fraction of the
    current view (:func:`vsplam.frontend.mapping.view_overlap` at the median depth of the
    points measured): a camera that turns more than it moves (a robot's three-point turn)
    would otherwise look at unmapped scene, with no keyframe to map it, until it is lost."""
    near_keyframes: int = 5
    """The keyframes nearest the camera that ``revisit_overlap`` looks at (the largest
    overlap of those old enough counts)."""


@dataclass(frozen=True)
class MappingConfig:
    shi_tomasi_min: float = 0.001
    """Lowest Shi-Tomasi score of a candidate (cv2.cornerMinEigenVal units, 3x3 block)."""
    max_candidates_per_level: int = 250
    """Most candidates per level (one per grid cell, the best scored first)."""
    min_distance_to_existing_px: float = 10.0
    """Candidates keep this distance times 2^level / 2 (level 0: half of it) from the points
    already measured in the keyframe (level-0 pixels)."""
    epipolar_band_px: float = 2.0
    """Largest distance of a corner to the epipolar segment (level pixels)."""
    depth_range_factor: float = 2.0
    """The epipolar search starts at the nearest depth of the established points in view
    divided by this factor ..."""
    depth_range_min_found: int = 10
    """... the established points being those found in at least this many frames. A young
    point at a wrong depth must not set the next keyframe's range: its range would start
    nearer still, and the map's scale would collapse within a few keyframes."""
    depth_range_min_established: int = 10
    """With fewer established points in view, every point in view sets the range."""
    max_depth_factor: float = 1000.0
    """The search ends at this many times the farthest depth in view: in effect at infinity,
    since a turn towards a far wall puts new points beyond every depth in view, and a
    segment that stops short of a point's true depth gives a wrong match at a wrong (too
    near) depth (min_parallax_deg rejects what is too far to triangulate)."""
    max_zssd_per_pixel: float = 500.0
    """A match is accepted below this zero-mean SSD per patch pixel ..."""
    max_relative_zssd: float = 0.3
    """... and below this fraction of the template's own zero-mean energy (its SSD to a flat
    patch; for patches of equal contrast 0.3 is a correlation above about 0.85). Along an
    epipolar segment the true corner is often missing from the FAST corners, and the best
    other corner can pass the absolute threshold alone."""
    subpixel_iterations: int = 6
    """Iterations of the sub-pixel alignment of a match."""
    subpixel_max_shift: float = 3.0
    """A match whose sub-pixel alignment moves it this far or farther from its FAST corner
    (level pixels) is dropped."""
    min_parallax_deg: float = 0.5
    """Lowest triangulation angle of a new point. Far points with a small angle have
    uncertain depth but pin rotation: with a higher threshold a slow, turning camera keeps a
    far wall out of the map and tracks on a few near points, which lets rotation drift."""
    max_reprojection_px: float = 2.5
    """Largest reprojection error of a new point (level-0 pixels at level 0, scaled with
    the level)."""
    partner_min_overlap: float = 0.5
    """New points are searched in the nearest keyframe that sees at least this fraction of
    the new keyframe's view (a grid over its image at its median depth) ..."""
    partner_min_baseline: float = 0.02
    """... from at least this baseline over that depth. By distance alone, the nearest
    keyframe of a robot backing out of a three-point turn looks elsewhere (or stands at the
    same spot): no new point can be matched, and the map does not grow where the camera
    turns. Without such a keyframe, the one that sees most of the view from that baseline.
    """
    ba_lag_frames: int = 0
    """0: each keyframe's bundle adjustment runs in the tracking loop. N > 0: it runs in the
    backend's worker process while the next N frames are tracked, and its update is applied
    at the start of the N-th (waiting for it if it is late; at once before a merge), so the
    run does not depend on the BA's speed. Fewer than ``keyframes.min_frames_between``: no
    keyframe comes before its predecessor's update."""


@dataclass(frozen=True)
class RelocConfig:
    sbi_size: tuple[int, int] = (40, 30)
    """Size of PTAM's small blurry image (width, height)."""
    sbi_blur_sigma: float = 2.5
    """Gaussian blur of the small blurry image (its pixels)."""
    search_radius_factor: float = 2.0
    """A relocalisation attempt searches its coarse stage within this many times
    ``tracking.coarse_radius``."""
    max_reloc_frames: int = 60
    """After this many frames without recovery a new map segment starts."""
    good_frames_to_recover: int = 2
    """Consecutive good frames that end the lost state."""
    merge_every: int = 15
    """While older map segments exist, every this many frames the frame is also relocalised
    in them; found well, the current segment is joined to that one (0: never)."""
    merge_min_found: int = 60
    """Fewest points found, in the older segment and in the current one, for a merge."""


@dataclass(frozen=True)
class LoopConfig:
    """Loop closure (docs/slam.md, "Loop closure"): at each new keyframe, the older keyframe of the
    segment whose small blurry image is nearest is a candidate; the keyframe's image is
    tracked against that part of the map and the matches verified by RANSAC (pycolmap);
    a loop found corrects the segment by a Sim(3) pose graph (GTSAM) and a global BA."""

    enabled: bool = True
    """Look for loops (needs a backend that closes them: not with ``--no-ba``)."""
    min_age: int = 10
    """A candidate is at least this many keyframes older than the new keyframe."""
    linked_points: int = 30
    """A keyframe that already measures this many points of keyframes ``min_age`` or more
    older is linked to the older map by tracking itself: no loop is searched. Nor is one
    with fewer points of younger keyframes: they give the loop's scale."""
    candidates: int = 2
    """The candidates tried, nearest small blurry image first."""
    min_found: int = 60
    """Fewest points of the candidate's part of the map found in the keyframe's image ..."""
    min_inlier_fraction: float = 0.6
    """... of which at least this fraction are inliers of a RANSAC pose (pycolmap)."""
    ransac_max_error_px: float = 4.0
    """The RANSAC's inlier threshold, level-0 pixels."""
    max_rotation_deg: float = 20.0
    """A loop whose correction turns the keyframe by more than this ..."""
    max_shift_fraction: float = 0.25
    """... or moves it by more than this fraction of the path the keyframes travelled since
    the candidate ..."""
    max_scale_change: float = 3.0
    """... or scales its map by more than this factor (either way) is taken for a place that
    only looks the same (a repeated texture, a symmetric room) and rejected: drift is
    gradual, and no drift turns a map half round."""
    graph_min_shared: int = 20
    """Common points that make two keyframes an edge of the pose graph."""


@dataclass(frozen=True)
class FrontendConfig:
    features: FeatureConfig = field(default_factory=FeatureConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    init: InitConfig = field(default_factory=InitConfig)
    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)
    mapping: MappingConfig = field(default_factory=MappingConfig)
    reloc: RelocConfig = field(default_factory=RelocConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    seed: int = 0
    """Seeds every RANSAC."""

    def __post_init__(self) -> None:
        lag, between = self.mapping.ba_lag_frames, self.keyframes.min_frames_between
        if not 0 <= lag < max(between, 1):
            raise ConfigError(
                f"frontend.mapping.ba_lag_frames must be in [0, keyframes.min_frames_between "
                f"= {between}), got {lag}"
            )

    def with_rolling_shutter(self, readout: float) -> FrontendConfig:
        """This config with the camera's rolling-shutter readout (``tracking.rolling_shutter``)."""
        return dataclasses.replace(
            self, tracking=dataclasses.replace(self.tracking, rolling_shutter=readout)
        )

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_yaml(self) -> str:
        return yaml.safe_dump(config_io.to_plain(self.to_dict()), sort_keys=False)

    @staticmethod
    def from_dict(d: dict[str, Any]) -> FrontendConfig:
        return config_io.from_dict(FrontendConfig, d, "frontend")

    @staticmethod
    def load(path: str | Path) -> FrontendConfig:
        try:
            d = yaml.safe_load(Path(path).read_text()) or {}
        except (OSError, yaml.YAMLError) as exc:
            raise ConfigError(f"{path}: cannot read config ({exc})") from None
        return FrontendConfig.from_dict(d.get("frontend", d))

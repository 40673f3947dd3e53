"""Planning inputs from the map a ``vsplam run`` has built: ground plane, metric scale, a 2D
obstacle grid, free-space / clearance queries and the depth query.

Frames:
- the *map* frame is the run's (T_world_cam of its keyframes, arbitrary monocular scale);
- the *ground* frame is metric and gravity-aligned: z up, the floor at z = 0, metres. Map
  points go there by the similarity ``p_ground = s * R @ p_map + t`` (:class:`GroundFrame`).

Ground plane and scale (:func:`ground_frame_from_height`): a ground robot's camera centres lie
in a plane parallel to the floor at the camera height. The plane is fitted to the keyframe
centres by SVD (its normal: the smallest singular vector, signed to agree with the cameras'
"up" = -y axis); with collinear centres (a straight drive) the normal is the cameras' mean up
direction made orthogonal to the line. The floor is the peak of a histogram of log distance
below that plane of the map points under it (scale-free: the map's units do not matter), refined
by the median of the points within 5% of the peak. The scale is ``known camera height / measured
height``. With ground truth (:func:`ground_frame_from_gt`) the scale (and, for a simulator log,
the whole frame) comes from a Sim(3) Umeyama alignment of the keyframe centres with the
ground-truth camera positions.

Obstacle grid (:func:`occupancy_grid`): cells of ``GridConfig.resolution`` metres; a cell is
occupied when at least ``GridConfig.min_points`` map points with a height in
``[min_height, max_height]`` fall in it. Clearance is the Euclidean distance transform of the
occupied cells (an exact Euclidean distance transform), less half a cell; the inflated obstacles are the cells
with clearance below the robot radius. Cells the robot itself drove over (within the robot
radius of a keyframe camera) are never occupied. Points farther than ``max_range`` from
every keyframe camera are left out. The grid spans the points' extent less ``trim_percent`` at
each end, and always all keyframe cameras, plus ``margin``. The grid's *extent* is the convex
hull of the map's floor-projected points and camera positions. Its *known* region, outside
which a position is "off the map", depends on ``GridConfig.free_space`` (a keyframe shows
floor free only within ``max_range``):

- ``hull``: the whole extent. A cell no map point falls in is free, whether or not anything
  showed it free: the inside of a box seen from one side, or the far side of a wall with gaps,
  counts as free.
- ``unhidden``: the cells of the extent that some keyframe's camera centre has a clear sight
  line to (the ``visible`` test without the image bounds): the extent less what obstacles
  hide from every camera (the inside of a box and its shadow behind a face, beyond a wall).
  Unknown cells are obstacles for the clearance.
- ``faced``: the ``unhidden`` cells that such a keyframe also faced: the cell lies between
  the left and right edges of its image (at any height: the floor just in front of the
  camera, below the image, counts). Floor beside the robot's path that no camera turned
  toward (a pillar the robot drove past) is unknown.
- ``visible``: the cells of the extent that a keyframe has in its image with a clear sight
  line to their floor (from the camera centre down to the cell's centre, above every occupied
  cell on the way, as for ``seen``), the cells the robot drove over and the occupied cells:
  the extent less what obstacles hide (behind a box's face, beyond a wall) and less what no
  camera looked at. Unknown cells are obstacles for the clearance. No floor texture is needed.
- ``seen``: only where the map shows free floor: cells holding a map point within
  ``floor_band`` of the floor (a visible floor point: anything standing there would hide it
  from the cameras above) that a keyframe sees (:class:`FloorViews`: the cell centre is in
  front of the camera and inside its image, and the sight line from the camera centre down
  to it passes above every occupied cell on the way, at least one cell before it, by the
  highest point of that cell); the cells those clear sight lines cross below ``min_height``
  (an obstacle that counts would have hidden the floor beyond), the two closed by
  ``floor_close_cells`` cells to bridge texture gaps; the cells the robot drove over; the
  occupied cells. A floor point behind a box's face or beyond a wall (a face pixel taken for the
  floor) fails the sight-line test. Everything else in the extent is
  unknown; unknown cells are obstacles for the clearance, so the robot never drives where
  nobody looked. A dense planar map's floor plane makes this the natural choice (``auto``:
  ``seen`` with a dense map, ``hull`` without, :func:`map_inputs`).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy import ndimage

from vsplam.datasets.camera import CameraModel
from vsplam.datasets.errors import InputError, LogError
from vsplam.datasets.mapdata import MapSnapshot
from vsplam.datasets.planes import DenseMap
from vsplam.datasets.poses import Sim3
from vsplam.datasets.trajectory import Trajectory
from vsplam.planning.config import FreeSpaceRule, PlanningConfig
from vsplam.planning.flatness import (
    IterationBudget,
    Obstacle2D,
    PathConfig,
    PlannedPath,
    plan_path,
)


# ----------------------------------------------------------------------------- loading
@dataclass(frozen=True)
class RunMap:
    """The final map of a run, restricted to its largest segment (segments are separate
    maps with their own frames and scales).

    Attributes:
        path: the run's output log (None for a map in memory).
        snapshot: keyframes of that segment and the points they created (map frame).
        segment: the segment kept.
        gt: ground-truth camera trajectory T_world_cam (from the run log itself or the
            ``--gt`` log), or None.
        gt_path: where the ground truth came from.
        gt_world_is_floor: the ground truth is a simulator world's (z up, floor at z = 0).
    """

    path: Path | None
    snapshot: MapSnapshot
    segment: int
    gt: Trajectory | None = None
    gt_path: Path | None = None
    gt_world_is_floor: bool = False

    @property
    def camera(self) -> CameraModel:
        return self.snapshot.camera

    @property
    def camera_centres(self) -> np.ndarray:
        """(K, 3) keyframe camera centres, map frame."""
        return self.snapshot.keyframes.T_world_cam[:, :3, 3]


def _read_gt(path: Path) -> tuple[Trajectory | None, bool]:
    from vsplam.datasets.log import topics
    from vsplam.datasets.log.access import read_trajectory
    from vsplam.datasets.log.reader import LogReader

    with LogReader(path) as r:
        if r.schema_of(topics.GT_POSE) is None:
            return None, False
        traj = read_trajectory(r, topics.GT_POSE)
        return traj, r.schema_of(topics.SIM_WORLD_DESCRIPTION) is not None


def load_run_map(path: str | Path, gt_path: str | Path | None = None) -> RunMap:
    """The last /slam/map_snapshot of a run's output log (largest segment), with ground truth
    from ``gt_path`` or, failing that, from the run log itself.

    The snapshot is in the camera the log gives it (``access.snapshot_camera``: the refined
    calibration for the final map of a run that refined it).

    Raises InputError naming the file: not a run's output, no keyframes, no map points, no
    calibration."""
    from vsplam.datasets.log import topics
    from vsplam.datasets.log.access import read_map_snapshot
    from vsplam.datasets.log.reader import LogReader

    path = Path(path)
    with LogReader(path) as r:
        if r.schema_of(topics.SLAM_MAP_SNAPSHOT) is None:
            raise InputError(
                path, f"no {topics.SLAM_MAP_SNAPSHOT}: not an output log of `vsplam run`"
            )
        snap = read_map_snapshot(r)
        has_gt = r.schema_of(topics.GT_POSE) is not None
    if snap is None:
        raise InputError(path, f"{topics.SLAM_MAP_SNAPSHOT} has no messages")
    gt, gt_src, floor = None, None, False
    if gt_path is not None:
        gt, floor = _read_gt(Path(gt_path))
        if gt is None:
            raise InputError(gt_path, "no ground-truth poses (/groundtruth/pose)")
        gt_src = Path(gt_path)
    elif has_gt:
        gt, floor = _read_gt(path)
        gt_src = path
    return run_map_of(snap, path, gt=gt, gt_path=gt_src, gt_world_is_floor=floor)


def run_map_of(
    snap: MapSnapshot,
    path: Path | None = None,
    segment: int | None = None,
    *,
    gt: Trajectory | None = None,
    gt_path: Path | None = None,
    gt_world_is_floor: bool = False,
) -> RunMap:
    """A :class:`RunMap` of an in-memory map snapshot: its ``segment`` (default the largest),
    the points its keyframes created with finite positions. ``path`` names the map in errors
    (None: a map in memory, e.g. the SLAM-in-the-loop planner's). Raises InputError: no
    keyframes, no map points."""
    if len(snap.keyframes) == 0:
        raise InputError(path, "the map has no keyframes")
    seg = snap.largest_segment() if segment is None else segment
    kf_ids = snap.keyframes.ids[snap.keyframes.segment == seg]
    snap = snap.segment_part(seg)
    p = snap.points
    keep = np.isin(p.source_keyframe, kf_ids) & np.isfinite(p.xyz_world).all(axis=1)
    if not keep.all():
        from vsplam.datasets.mapdata import MapPoints, Observations

        o = snap.observations
        seen = np.isin(o.point_ids, p.ids[keep])
        snap = MapSnapshot(
            snap.t_ns,
            snap.camera,
            snap.keyframes,
            MapPoints(
                p.ids[keep],
                p.xyz_world[keep],
                p.source_keyframe[keep],
                p.source_level[keep],
                p.source_uv[keep],
                p.rgb[keep],
            ),
            Observations(o.point_ids[seen], o.keyframe_ids[seen], o.uv[seen], o.level[seen]),
        )
    if len(snap.points) == 0:
        raise InputError(path, "the map has no map points: nothing to plan on")
    return RunMap(path, snap, seg, gt, gt_path, gt_world_is_floor)


def input_log_of(path: str | Path) -> Path | None:
    """The input log a run's output names in its source metadata, if that file exists."""
    from vsplam.datasets.log import topics
    from vsplam.datasets.log.reader import LogReader

    with LogReader(path) as r:
        src = r.metadata.get(topics.METADATA_SOURCE, {})
    if src.get("kind") != "run" or not src.get("input"):
        return None
    p = Path(src["input"])
    if not p.is_absolute() and not p.exists():
        p = Path(path).parent / p
    return p if p.is_file() else None


def camera_height_from_sim_log(path: str | Path) -> float | None:
    """The camera height (m) of a simulator log: the median ground-truth camera z (the
    simulator's world has the floor at z = 0); None if the log is not a simulator's."""
    try:
        gt, floor = _read_gt(Path(path))
    except LogError:
        return None
    if gt is None or not floor:
        return None
    return float(np.median(gt.positions[:, 2]))


# ----------------------------------------------------------------------------- ground
@dataclass(frozen=True)
class PlaneFit:
    """The plane of the keyframe camera centres (map frame).

    Attributes:
        centroid: (3,) a point of the plane.
        normal: (3,) unit normal, pointing up (the cameras' -y side).
        singular_values: (3,) of the centred centres, descending.
        collinear: the centres span a line only; the normal then comes from the cameras' up.
    """

    centroid: np.ndarray
    normal: np.ndarray
    singular_values: np.ndarray
    collinear: bool


def fit_camera_plane(T_world_cam: np.ndarray, path: Path | None = None) -> PlaneFit:
    """Least-squares plane (SVD) through the camera centres of (K, 4, 4) poses T_map_cam."""
    if len(T_world_cam) < 3:
        raise InputError(
            path,
            f"no ground plane found: {len(T_world_cam)} keyframe(s), at least 3 are needed",
        )
    C = T_world_cam[:, :3, 3]
    c = C.mean(axis=0)
    _, sv, Vt = np.linalg.svd(C - c, full_matrices=False)
    up = -T_world_cam[:, :3, 1].mean(axis=0)  # camera y points down
    if np.linalg.norm(up) < 1e-9 or sv[0] < 1e-12:
        raise InputError(path, "no ground plane found: the keyframes do not move")
    up /= np.linalg.norm(up)
    collinear = bool(sv[1] < 0.05 * sv[0])
    if collinear:
        d = Vt[0]
        n = up - (up @ d) * d
        if np.linalg.norm(n) < 0.2:
            raise InputError(
                path, "no ground plane found: the cameras move along their up direction"
            )
    else:
        n = Vt[2]
    n = n / np.linalg.norm(n)
    if n @ up < 0:
        n = -n
    return PlaneFit(c, n, sv, collinear)


@dataclass(frozen=True)
class GroundFrame:
    """The similarity from the map frame to the metric, gravity-aligned ground frame
    (``p_ground = sim3.apply(p_map)``; z up, floor at z = 0, metres).

    Attributes:
        sim3: map -> ground.
        method: ``camera_height`` (plane + floor + known height) or ``ground_truth``
            (Sim(3) alignment with ground truth).
        plane: the fitted camera-centre plane (map frame).
        floor_below_cameras: distance of the floor below that plane, map units.
        floor_points: map points supporting the floor estimate.
        camera_height_m: camera height above the floor (given, or measured in the ground
            frame after a ground-truth alignment).
        camera_pitch_rad: median downward pitch of the keyframes' optical axes (ground frame).
    """

    sim3: Sim3
    method: str
    plane: PlaneFit
    floor_below_cameras: float
    floor_points: int
    camera_height_m: float
    camera_pitch_rad: float

    @property
    def scale(self) -> float:
        """Metres per map unit."""
        return self.sim3.s

    def to_ground(self, points_map: np.ndarray) -> np.ndarray:
        """(N, 3) map-frame points to the ground frame."""
        return self.sim3.apply(np.asarray(points_map, float).reshape(-1, 3))


def floor_distance(
    points_map: np.ndarray, plane: PlaneFit, path: Path | None = None, min_points: int = 20
) -> tuple[float, int]:
    """Distance (map units) of the floor below the camera plane and its support: the peak of
    a 120-bin histogram of log distance of the points below the plane (between their 2nd and
    98th percentile), refined by the median of the points within 5% of the peak."""
    h = (np.asarray(points_map) - plane.centroid) @ plane.normal
    below = -h[h < 0]
    below = below[below > 0]
    if len(below) < min_points:
        raise InputError(
            path,
            f"no ground plane found: {len(below)} map points below the cameras (at least {min_points} are needed)",
        )
    lg = np.log(below)
    lo, hi = np.percentile(lg, [2, 98])
    if hi - lo < 1e-9:
        return float(below.mean()), len(below)
    counts, edges = np.histogram(lg, bins=120, range=(lo, hi))
    smooth = np.convolve(counts, np.ones(3) / 3, mode="same")
    k = int(np.argmax(smooth))
    peak = 0.5 * (edges[k] + edges[k + 1])
    near = np.abs(lg - peak) < math.log(1.05)
    if near.sum() < min_points:
        raise InputError(
            path,
            f"no ground plane found: the floor peak has only {int(near.sum())} map points",
        )
    return float(np.exp(np.median(lg[near]))), int(near.sum())


def _pitch(T_world_cam: np.ndarray, R_ground_map: np.ndarray) -> float:
    z = (R_ground_map @ T_world_cam[:, :3, 2].T).T  # optical axes, ground frame
    return float(np.median(np.arcsin(np.clip(-z[:, 2], -1, 1))))


def ground_frame_from_height(run: RunMap, camera_height_m: float) -> GroundFrame:
    """Ground frame from the known camera height: x is the first keyframe's viewing direction
    on the floor, the origin the floor point below its camera."""
    if not camera_height_m > 0:
        raise InputError(None, f"camera height must be positive, got {camera_height_m}")
    T = run.snapshot.keyframes.T_world_cam
    plane = fit_camera_plane(T, run.path)
    d, support = floor_distance(run.snapshot.points.xyz_world, plane, run.path)
    n = plane.normal
    ax = T[0, :3, 2] - (T[0, :3, 2] @ n) * n
    if np.linalg.norm(ax) < 1e-6:
        ax = T[0, :3, 0] - (T[0, :3, 0] @ n) * n
    ax /= np.linalg.norm(ax)
    R = np.stack([ax, np.cross(n, ax), n])  # rows: ground axes in the map frame
    c0 = T[0, :3, 3]
    origin = c0 - ((c0 - plane.centroid) @ n + d) * n
    s = camera_height_m / d
    sim3 = Sim3(s, R, -s * R @ origin)
    return GroundFrame(sim3, "camera_height", plane, d, support, camera_height_m, _pitch(T, R))


def keyframe_alignment(run: RunMap) -> tuple[Sim3, np.ndarray, np.ndarray]:
    """The Sim(3) map -> ground truth of the keyframe centres (Umeyama) and the indices
    (i, j) of the keyframes and ground-truth poses it pairs (nearest in time)."""
    from vsplam.datasets.metrics import MetricsError, associate, umeyama

    if run.gt is None:
        raise InputError(run.path, "no ground truth to align with")
    kf = run.snapshot.keyframes
    i, j = associate(kf.t_ns, run.gt.t_ns)
    try:
        S = umeyama(kf.T_world_cam[i, :3, 3], run.gt.positions[j])
    except MetricsError as exc:
        raise InputError(run.gt_path, f"cannot align the map with ground truth: {exc}") from None
    return S, i, j


def ground_frame_from_gt(run: RunMap) -> GroundFrame:
    """Ground frame from a Sim(3) alignment of the keyframe centres with ground truth.

    With a simulator's ground truth (z up, floor at z = 0) the ground frame is its world
    frame; otherwise only the scale is taken from the alignment and the frame from the plane
    and floor as in :func:`ground_frame_from_height`."""
    S, _, _ = keyframe_alignment(run)
    kf = run.snapshot.keyframes
    plane = fit_camera_plane(kf.T_world_cam, run.path)
    if run.gt_world_is_floor:
        height = float(np.median(S.apply(kf.T_world_cam[:, :3, 3])[:, 2]))
        d = height / S.s
        return GroundFrame(S, "ground_truth", plane, d, 0, height, _pitch(kf.T_world_cam, S.R))
    d, _ = floor_distance(run.snapshot.points.xyz_world, plane, run.path)
    g = ground_frame_from_height(run, S.s * d)
    return GroundFrame(
        g.sim3,
        "ground_truth",
        g.plane,
        g.floor_below_cameras,
        g.floor_points,
        g.camera_height_m,
        g.camera_pitch_rad,
    )


# ----------------------------------------------------------------------------- grid
@dataclass(frozen=True)
class GridConfig:
    """Obstacle grid settings (metres).

    Attributes:
        resolution: cell side.
        min_points: map points a cell needs to be occupied (one stray point is noise).
        min_observations: keyframes that must observe a map point for it to count (points
            seen by two keyframes only are the worst triangulated), unless its rays open
            ``min_parallax_deg``.
        min_parallax_deg: a point seen by fewer than ``min_observations`` keyframes (but at
            least two) counts when the rays from its keyframes span at least this angle
            (:func:`well_observed`): its depth is then known to a few per cent, and the
            points the robot has only just mapped (an obstacle seen from two keyframes as it
            comes into view) are obstacles too. None: ``min_observations`` alone.
        min_height, max_height: heights above the floor that count as obstacles (below: the
            floor itself; above: the ceiling, which a ground robot passes under).
        carve_radius: occupied cells within this distance (metres) of a keyframe camera's
            floor position are cleared: the robot drove there, so nothing stands there (map
            points there are mis-triangulated). None: the robot radius.
        margin: free border around the map's extent.
        trim_percent: percentiles of the point extent dropped at each end (far outliers).
        max_cells: largest grid side.
        free_space: which cells are known (:class:`FreeSpaceRule`); ``occupancy_grid`` takes
            ``auto`` as ``hull``.
        floor_band: with ``free_space`` ``seen``, a map point within this height of the
            floor shows its cell free.
        floor_close_cells: radius (cells) of the morphological closing of the seen floor.
        max_range: map points farther than this (metres, along the floor) from every
            keyframe camera are left out of the grid, and a keyframe shows floor free only
            within this distance: a monocular camera maps nothing reliable that far, and a
            drifting map's stray points would make the grid and its sight lines huge. None:
            no bound.
    """

    resolution: float = 0.1
    min_points: int = 2
    min_observations: int = 3
    min_parallax_deg: float | None = 5.0
    min_height: float = 0.15
    max_height: float = 2.0
    carve_radius: float | None = None
    margin: float = 0.5
    trim_percent: float = 0.5
    max_cells: int = 2000
    free_space: FreeSpaceRule = FreeSpaceRule.AUTO
    floor_band: float = 0.05
    floor_close_cells: int = 1
    max_range: float | None = 15.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "free_space", FreeSpaceRule(self.free_space))
        if not self.floor_band >= 0 or not self.floor_band < self.min_height:
            raise ValueError(
                f"floor_band must be in [0, min_height = {self.min_height:g}), got {self.floor_band}"
            )
        if self.max_range is not None and not self.max_range > 0:
            raise ValueError(f"max_range must be > 0 or None, got {self.max_range}")
        if self.floor_close_cells < 0:
            raise ValueError(f"floor_close_cells must be >= 0, got {self.floor_close_cells}")
        if self.min_parallax_deg is not None and not 0 < self.min_parallax_deg < 180:
            raise ValueError(f"min_parallax_deg must be in (0, 180), got {self.min_parallax_deg}")


@dataclass(frozen=True)
class OccupancyGrid:
    """A 2D obstacle map in the ground frame. Cell (i, j) (row i, column j) spans
    x in origin[0] + [j, j + 1) * resolution, y in origin[1] + [i, i + 1) * resolution.

    Attributes:
        origin: (2,) ground-frame xy of the grid's lower-left corner, metres.
        resolution: cell side, metres.
        counts: (H, W) int32 obstacle-band map points per cell.
        occupied: (H, W) bool, counts >= min_points.
        known: (H, W) bool, the cells the grid has an answer for (the extent with
            ``free_space`` ``hull``; the seen floor, the driven cells and the occupied cells
            with ``seen``; see the module's docstring).
        enclosed: (H, W) bool, known free cells the cameras cannot reach without crossing
            occupied cells (inside a box, behind a wall): blocked like occupied ones.
        clearance: (H, W) float32 metres from the cell centre to the nearest obstacle cell's
            edge (distance transform less half a cell; 0 on those cells). Obstacle cells are
            the occupied and enclosed ones, and with ``free_space`` ``seen`` the unknown ones.
        robot_radius: metres; ``inflated`` cells are closer than this to an obstacle.
        extent: (H, W) bool, the convex hull of the map's floor-projected points and cameras
            (``known`` is inside it). None: the same as ``known``.
        free_space: how ``known`` was made.
    """

    origin: np.ndarray
    resolution: float
    counts: np.ndarray
    occupied: np.ndarray
    known: np.ndarray
    enclosed: np.ndarray
    clearance: np.ndarray
    robot_radius: float
    extent: np.ndarray | None = None
    free_space: FreeSpaceRule = FreeSpaceRule.HULL

    @property
    def barrier(self) -> np.ndarray:
        """(H, W) bool: the cells the clearance keeps the robot away from (occupied and
        enclosed; with ``FreeSpaceRule.SEEN`` also the unknown ones)."""
        b = self.occupied | self.enclosed
        return b | ~self.known if self.free_space.unknown_blocks else b

    def with_robot_at(self, xy: tuple[float, float]) -> OccupancyGrid:
        """The grid with the robot standing at ``xy`` (ground frame), its disc of
        ``robot_radius`` (and half a cell) round the cell there: the occupied cells of the
        disc are cleared (nothing stands where the robot stands: those are mis-triangulated
        points, as at a keyframe's ``GridConfig.carve_radius``), and with a rule that keeps
        the robot off unknown cells, when the robot's cell is known, the unknown cells of the
        disc become known free, as its own footprint is (the blind zone in front of a camera
        that looks down at the floor). The clearance there is then at least the robot radius
        unless an enclosed cell is that close. The grid itself when neither changes anything
        (a robot off the grid, or an unknown cell: the robot cannot claim space it was never
        near)."""
        r, c, inside = self.cell_of(np.asarray(xy, float).reshape(1, 2))
        if not inside[0]:
            return self
        # every cell whose centre is within the robot radius and half a cell of the start's
        # cell centre: the clearance there is then above the robot radius
        rows, cols = np.indices(self.shape)
        d = np.hypot(rows - r[0], cols - c[0])
        disc = d <= self.robot_radius / self.resolution + 0.5 + 1e-6
        carve = disc & self.occupied
        claim = self.free_space.unknown_blocks and bool(self.known[r[0], c[0]])
        if not carve.any() and not claim:
            return self
        grid = dataclasses.replace(self, occupied=self.occupied & ~carve)
        if claim:
            grid = dataclasses.replace(grid, known=self.known | disc, extent=self.region | disc)
        return dataclasses.replace(grid, clearance=_clearance(grid.barrier, self.resolution))

    @property
    def region(self) -> np.ndarray:
        """(H, W) bool: the extent (``known`` when no extent was given)."""
        return self.known if self.extent is None else self.extent

    @property
    def shape(self) -> tuple[int, int]:
        return self.occupied.shape  # type: ignore[return-value]

    @property
    def inflated(self) -> np.ndarray:
        """(H, W) bool: occupied, inflated by the robot radius."""
        return self.clearance < self.robot_radius

    @property
    def free(self) -> np.ndarray:
        """(H, W) bool: cells where the robot fits (known and not inflated)."""
        return self.known & ~self.inflated

    def bounds(self) -> tuple[float, float, float, float]:
        """(x0, y0, x1, y1) ground-frame extent of the grid."""
        h, w = self.shape
        x0, y0 = self.origin
        return (
            float(x0),
            float(y0),
            float(x0 + w * self.resolution),
            float(y0 + h * self.resolution),
        )

    def cell_of(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rows, cols, inside) of ground-frame points (N, 2); rows/cols clipped."""
        xy = np.asarray(xy, float).reshape(-1, 2)
        c = np.floor((xy[:, 0] - self.origin[0]) / self.resolution).astype(np.int64)
        r = np.floor((xy[:, 1] - self.origin[1]) / self.resolution).astype(np.int64)
        h, w = self.shape
        inside = (r >= 0) & (r < h) & (c >= 0) & (c < w)
        return np.clip(r, 0, h - 1), np.clip(c, 0, w - 1), inside

    def cell_centres(self) -> np.ndarray:
        """(H, W, 2) ground-frame xy of every cell centre."""
        h, w = self.shape
        xs = self.origin[0] + (np.arange(w) + 0.5) * self.resolution
        ys = self.origin[1] + (np.arange(h) + 0.5) * self.resolution
        X, Y = np.meshgrid(xs, ys)
        return np.stack([X, Y], axis=-1)

    def on_map(self, xy: np.ndarray) -> np.ndarray:
        """(N,) bool: inside the grid and the known region."""
        r, c, inside = self.cell_of(xy)
        return inside & self.known[r, c]

    def clearance_at(self, xy: np.ndarray) -> np.ndarray:
        """(N,) metres to the nearest obstacle (0 off the map)."""
        r, c, _ = self.cell_of(xy)
        return np.where(self.on_map(xy), self.clearance[r, c], 0.0)

    def obstacle_clearance_at(self, xy: np.ndarray) -> np.ndarray:
        """(N,) metres to the nearest occupied or enclosed cell, unknown cells aside (0 off
        the map): with a rule whose unknown cells block, what :meth:`clearance_at` would be
        once the map has seen the space around ``xy``."""
        r, c, _ = self.cell_of(xy)
        clear = _clearance(self.occupied | self.enclosed, self.resolution)
        return np.where(self.on_map(xy), clear[r, c], 0.0)

    def inside_free_space(self, xy: np.ndarray, margin: float | None = None) -> np.ndarray:
        """(N,) bool: on the map and more than ``margin`` (default: the robot radius) from
        every obstacle. Same contract as :meth:`World.inside_free_space`."""
        m = self.robot_radius if margin is None else margin
        return self.on_map(xy) & (self.clearance_at(xy) > m)


@dataclass(frozen=True)
class FloorViews:
    """The keyframes that may show a floor cell free (``FreeSpaceRule.SEEN``).

    Attributes:
        T_ground_cam: (K, 4, 4) camera-to-ground poses, metres.
        camera: the camera (its pinhole image bounds; distortion is ignored).
    """

    T_ground_cam: np.ndarray
    camera: CameraModel


_SIGHT_STEP_CELLS = 0.5
"""Sight lines are sampled every this many cells."""
_SIGHT_CHUNK = 2000
"""Sight lines are tested this many at a time (memory: chunk x samples x 3 floats)."""


def occupancy_grid(
    points_ground: np.ndarray,
    camera_xy: np.ndarray,
    robot_radius: float,
    config: GridConfig | None = None,
    path: Path | None = None,
    views: FloorViews | None = None,
) -> OccupancyGrid:
    """The obstacle grid of ground-frame points (N, 3) seen from cameras at (K, 2) xy.
    ``views`` (for ``FreeSpaceRule.SEEN``) tests that a keyframe sees each floor cell; without
    them every floor point counts."""
    config = config or GridConfig()
    P = np.asarray(points_ground, float).reshape(-1, 3)
    if len(P) == 0:
        raise InputError(path, "the map has no map points: nothing to plan on")
    cams = np.asarray(camera_xy, float).reshape(-1, 2)
    if config.max_range is not None and len(cams):
        near = _near_cameras(P[:, :2], cams, config.max_range)
        if not near.any():
            raise InputError(
                path, f"no map point lies within max_range = {config.max_range:g} m of a keyframe"
            )
        P = P[near]
    xy = np.concatenate([P[:, :2], cams])
    lo = np.percentile(xy, config.trim_percent, axis=0)
    hi = np.percentile(xy, 100 - config.trim_percent, axis=0)
    if len(cams):  # the robot's own positions are never trimmed away
        lo, hi = np.minimum(lo, cams.min(axis=0)), np.maximum(hi, cams.max(axis=0))
    lo, hi = lo - config.margin, hi + config.margin
    res = config.resolution
    w = int(min(math.ceil((hi[0] - lo[0]) / res), config.max_cells))
    h = int(min(math.ceil((hi[1] - lo[1]) / res), config.max_cells))
    if w < 2 or h < 2:
        raise InputError(path, "the map's extent is smaller than two grid cells")
    band = (P[:, 2] >= config.min_height) & (P[:, 2] <= config.max_height)
    c = np.floor((P[band, 0] - lo[0]) / res).astype(np.int64)
    r = np.floor((P[band, 1] - lo[1]) / res).astype(np.int64)
    ok = (r >= 0) & (r < h) & (c >= 0) & (c < w)
    counts = np.zeros((h, w), np.int32)
    np.add.at(counts, (r[ok], c[ok]), 1)
    occupied = counts >= config.min_points
    carve = robot_radius if config.carve_radius is None else config.carve_radius
    swept = np.zeros((h, w), np.uint8)
    if carve > 0 and len(cams):
        pc = np.round((cams - lo) / res - 0.5).astype(np.int32)
        rad = max(1, round(carve / res))
        for x, y in pc:
            cv2.circle(swept, (int(x), int(y)), rad, 1, -1)
        occupied &= ~swept.astype(bool)
    # Extent: convex hull of what the map covers (trimmed points and the cameras).
    inner = (xy >= lo + config.margin).all(axis=1) & (xy <= hi - config.margin).all(axis=1)
    inner[len(P) :] = True
    pix = np.floor((xy[inner] - lo) / res).astype(np.int32)
    hull = np.zeros((h, w), np.uint8)
    if len(pix) >= 3:
        cv2.fillConvexPoly(hull, cv2.convexHull(pix.reshape(-1, 1, 2)), 1)
    extent = hull.astype(bool)
    rule = FreeSpaceRule.HULL if config.free_space == FreeSpaceRule.AUTO else config.free_space
    if rule.unknown_blocks:
        top = np.full((h, w), -np.inf)
        np.maximum.at(top, (r[ok], c[ok]), P[band][ok, 2])
        top[~occupied] = -np.inf
        if rule == FreeSpaceRule.SEEN:
            floor = _seen_floor(P, lo, (h, w), config, top, views)
        else:
            floor = _visible_floor(
                extent & ~occupied,
                lo,
                res,
                top,
                views,
                config.min_height,
                in_image=rule == FreeSpaceRule.VISIBLE,
                faced=rule == FreeSpaceRule.FACED,
                max_range=config.max_range,
            )
        known = floor | swept.astype(bool) | occupied
        known &= extent
    else:
        known = extent
    # Free cells the cameras cannot reach without crossing occupied cells (the inside of a
    # box seen from outside, the far side of a wall) are blocked too. Unknown cells do not
    # cut the way: only occupied ones do.
    enclosed = np.zeros((h, w), bool)
    free_known = ~occupied & known
    if occupied.any() and len(cams):
        _, lab = cv2.connectedComponents((~occupied & extent).astype(np.uint8), connectivity=4)
        pc = np.clip(np.floor((cams - lo) / res).astype(np.int64), 0, [w - 1, h - 1])
        reach = np.unique(lab[pc[:, 1], pc[:, 0]])
        enclosed = free_known & ~np.isin(lab, reach[reach > 0])
    barrier = occupied | enclosed
    if rule.unknown_blocks:
        barrier = barrier | ~known
    clearance = _clearance(barrier, res)
    return OccupancyGrid(
        lo,
        res,
        counts,
        occupied,
        known,
        enclosed,
        clearance,
        robot_radius,
        extent,
        rule,
    )


def _near_cameras(xy: np.ndarray, cams: np.ndarray, max_range: float) -> np.ndarray:
    """(N,) bool: the floor positions xy (N, 2) within ``max_range`` of some camera (K, 2)."""
    from scipy.spatial import cKDTree

    d, _ = cKDTree(cams).query(xy, k=1, distance_upper_bound=max_range)
    return np.isfinite(d)


def _clearance(barrier: np.ndarray, res: float) -> np.ndarray:
    """(H, W) float32 metres from each cell centre to the nearest barrier cell's edge."""
    if not barrier.any():
        return np.full(barrier.shape, np.inf, np.float32)
    # scipy's exact transform: OpenCV's DIST_MASK_PRECISE gave results that differ in the
    # last bits from one call to the next on the same input
    dist = ndimage.distance_transform_edt(~barrier)
    return np.maximum(dist * res - 0.5 * res, 0.0).astype(np.float32)


def _visible_floor(
    cells: np.ndarray,
    lo: np.ndarray,
    res: float,
    top: np.ndarray,
    views: FloorViews | None,
    low_height: float,
    in_image: bool = True,
    faced: bool = False,
    max_range: float | None = None,
) -> np.ndarray:
    """(H, W) bool: of the cells ``cells`` (H, W), those whose floor (at the cell centre) a
    view within ``max_range`` has a clear sight line to (``top``: (H, W) the occupied cells'
    highest point, -inf elsewhere), and with ``in_image`` has in its image, with ``faced``
    in its horizontal field of view; without views, all of them."""
    if views is None:
        return cells.copy()
    rows, cols = np.nonzero(cells)
    centres = np.c_[lo[0] + (cols + 0.5) * res, lo[1] + (rows + 0.5) * res]
    visible, _ = _sighted(
        centres,
        lo,
        res,
        top,
        views,
        low_height,
        in_image,
        need_low=False,
        faced=faced,
        max_range=max_range,
    )
    out = np.zeros(cells.shape, bool)
    out[rows[visible], cols[visible]] = True
    return out


def _seen_floor(
    points_ground: np.ndarray,
    lo: np.ndarray,
    shape: tuple[int, int],
    config: GridConfig,
    top: np.ndarray,
    views: FloorViews | None,
) -> np.ndarray:
    """(H, W) bool: cells holding a point within ``floor_band`` of the floor that a view sees
    over the occupied cells (``top``: (H, W) their highest point, -inf elsewhere), closed by
    ``floor_close_cells`` cells."""
    h, w = shape
    res = config.resolution
    F = points_ground[np.abs(points_ground[:, 2]) <= config.floor_band]
    c = np.floor((F[:, 0] - lo[0]) / res).astype(np.int64)
    r = np.floor((F[:, 1] - lo[1]) / res).astype(np.int64)
    ok = (r >= 0) & (r < h) & (c >= 0) & (c < w)
    seen = np.zeros((h, w), np.uint8)
    seen[r[ok], c[ok]] = 1
    if views is not None:
        rows, cols = np.nonzero(seen)
        centres = np.c_[lo[0] + (cols + 0.5) * res, lo[1] + (rows + 0.5) * res]
        visible, low = _sighted(
            centres, lo, res, top, views, config.min_height, max_range=config.max_range
        )
        seen[rows[~visible], cols[~visible]] = 0
        seen[low & np.isinf(top)] = 1
    k = int(config.floor_close_cells)
    if k > 0:
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * k + 1, 2 * k + 1))
        seen = cv2.morphologyEx(seen, cv2.MORPH_CLOSE, kernel)
    return seen.astype(bool)


def _sighted(
    cells_xy: np.ndarray,
    lo: np.ndarray,
    res: float,
    top: np.ndarray,
    views: FloorViews,
    low_height: float,
    in_image: bool = True,
    need_low: bool = True,
    faced: bool = False,
    max_range: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Floor points (N, 2) at z = 0 that some view within ``max_range`` (metres along the
    floor; None: any) has a clear sight line to and (with ``in_image``) in its image, (with
    ``faced``) in its horizontal field of view, (N,) bool, and (H, W) bool the cells those
    clear sight lines cross below ``low_height`` (see the module's docstring). Without
    ``need_low`` (the second result is not used) a point already found visible is not tested
    from the remaining views: the first result is the same, and a large map costs far less."""
    cam = views.camera
    X = np.c_[cells_xy, np.zeros(len(cells_xy))]
    out = np.zeros(len(X), bool)
    low = np.zeros(top.shape, bool)
    for T in np.asarray(views.T_ground_cam, float).reshape(-1, 4, 4):
        C = T[:3, 3]
        if in_image or faced:
            in_view = _in_image(X, T, cam, horizontal_only=not in_image)
        else:
            in_view = np.ones(len(X), bool)
        if max_range is not None:
            in_view &= np.hypot(X[:, 0] - C[0], X[:, 1] - C[1]) <= max_range
        for idx in np.array_split(
            np.flatnonzero(in_view), max(1, int(in_view.sum()) // _SIGHT_CHUNK)
        ):
            if not len(idx):
                continue
            # the chunk's sampling along its sight lines, whichever of them are tested
            steps = _sight_steps(C, X[idx], res)
            todo = idx if need_low else idx[~out[idx]]
            if len(todo):
                out[todo] |= _clear_sight(C, X[todo], lo, res, top, low_height, low, steps)
    return out, low


def _sight_steps(C: np.ndarray, X: np.ndarray, res: float) -> int:
    """Samples along the sight lines from C (3,) to X (M, 3): every ``_SIGHT_STEP_CELLS``
    cells of the longest."""
    run_xy = np.hypot(X[:, 0] - C[0], X[:, 1] - C[1])
    return max(int(np.ceil(run_xy.max() / (_SIGHT_STEP_CELLS * res))), 1)


def _in_image(
    X: np.ndarray, T_ground_cam: np.ndarray, cam: CameraModel, horizontal_only: bool = False
) -> np.ndarray:
    """(N,) bool: the points X (N, 3) are in front of the camera and inside its image (with
    ``horizontal_only``, between its left and right edges, at any height)."""
    Xc = (X - T_ground_cam[:3, 3]) @ T_ground_cam[:3, :3]  # camera frame
    z = Xc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = cam.fx * Xc[:, 0] / z + cam.cx
        v = cam.fy * Xc[:, 1] / z + cam.cy
    ok = (z > 0) & (u >= -0.5) & (u <= cam.width - 0.5)
    if horizontal_only:
        return ok
    return ok & (v >= -0.5) & (v <= cam.height - 0.5)


def _clear_sight(
    C: np.ndarray,
    X: np.ndarray,
    lo: np.ndarray,
    res: float,
    top: np.ndarray,
    low_height: float,
    low: np.ndarray,
    steps: int | None = None,
) -> np.ndarray:
    """(M,) bool: the sight lines from C (3,) to the floor points X (M, 3), sampled at
    ``steps`` points (default :func:`_sight_steps`), pass above every occupied cell
    (``top``) up to one cell short of the point. Marks in ``low`` (H, W) the cells the
    clear ones cross below ``low_height``."""
    h, w = top.shape
    D = X - C
    run_xy = np.hypot(D[:, 0], D[:, 1])
    n = _sight_steps(C, X, res) if steps is None else steps
    t = (np.arange(n) + 0.5) / n  # (n,) fractions of the way
    stop = np.clip(1.0 - res / np.maximum(run_xy, 1e-9), 0.0, 1.0)  # (M,)
    S = C + t[None, :, None] * D[:, None, :]  # (M, n, 3)
    cc = np.floor((S[..., 0] - lo[0]) / res).astype(np.int64)
    rr = np.floor((S[..., 1] - lo[1]) / res).astype(np.int64)
    inside = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
    height = np.where(inside, top[np.clip(rr, 0, h - 1), np.clip(cc, 0, w - 1)], -np.inf)
    blocked = (height >= S[..., 2]) & (t[None, :] < stop[:, None])
    clear = ~blocked.any(axis=1)
    under = clear[:, None] & inside & (S[..., 2] < low_height)
    low[rr[under], cc[under]] = True
    return clear


# ----------------------------------------------------------------------------- depth
@dataclass(frozen=True)
class DepthStats:
    """Depths (m, along the optical axis) of the map points a camera sees.

    Attributes:
        min, median: of the visible points (inf when none is visible).
        count: visible points.
    """

    min: float
    median: float
    count: int


def camera_pose_ground(x: float, y: float, theta: float, height: float, pitch: float) -> np.ndarray:
    """(4, 4) T_ground_cam of a camera at floor position (x, y), heading theta (rad, from +x
    towards +y), ``height`` m above the floor, its optical axis pitched down by ``pitch`` rad
    (no roll: the camera's x axis stays horizontal)."""
    c, s = math.cos(theta), math.sin(theta)
    cp, sp = math.cos(pitch), math.sin(pitch)
    z = np.array([cp * c, cp * s, -sp])  # optical axis
    xa = np.array([s, -c, 0.0])  # image right
    ya = np.cross(z, xa)  # image down
    T = np.eye(4)
    T[:3, :3] = np.c_[xa, ya, z]
    T[:3, 3] = (x, y, height)
    return T


def depth_stats(
    points_ground: np.ndarray,
    camera: CameraModel,
    pose: tuple[float, float, float],
    height: float,
    pitch: float,
    min_depth: float = 0.05,
    occlusion_cell_px: int = 32,
    occlusion_ratio: float = 1.3,
) -> DepthStats:
    """Depth statistics of the ground-frame points (N, 3) a camera at robot pose
    ``(x, y, theta)`` (ground frame; the camera's floor position and heading) would see.

    A point is seen when it projects into the image in front of the camera and is not
    hidden: the image is split into ``occlusion_cell_px`` cells and a point more than
    ``occlusion_ratio`` times deeper than its cell's nearest point counts as occluded
    (a coarse z-buffer for a sparse map)."""
    T = camera_pose_ground(*pose, height, pitch)
    R, t = T[:3, :3], T[:3, 3]
    Pc = (np.asarray(points_ground, float).reshape(-1, 3) - t) @ R  # camera frame
    front = Pc[:, 2] > min_depth
    Pc = Pc[front]
    if len(Pc) == 0:
        return DepthStats(math.inf, math.inf, 0)
    uv, valid = camera.project(Pc)
    ok = valid & camera.in_image(np.nan_to_num(uv, nan=-1e9))
    z, uv = Pc[ok, 2], uv[ok]
    if len(z) == 0:
        return DepthStats(math.inf, math.inf, 0)
    cell = (uv[:, 1] // occlusion_cell_px).astype(np.int64) * 100_000 + (
        uv[:, 0] // occlusion_cell_px
    ).astype(np.int64)
    _, inv = np.unique(cell, return_inverse=True)
    nearest = np.full(inv.max() + 1, np.inf)
    np.minimum.at(nearest, inv, z)
    seen = z <= occlusion_ratio * nearest[inv]
    z = z[seen]
    return DepthStats(float(z.min()), float(np.median(z)), len(z))


# ----------------------------------------------------------------------------- everything
@dataclass(frozen=True)
class MapInputs:
    """All planning inputs of a run's map.

    Attributes:
        run: the loaded map.
        ground: map -> ground similarity and how it was found.
        points: (N, 3) map points observed by at least ``GridConfig.min_observations``
            keyframes, ground frame, metres.
        camera_xy: (K, 2) keyframe camera positions on the floor, ground frame.
        grid: the obstacle grid.
        dense_points: how many of ``points`` are thinned dense points of a dense planar map
            (:func:`dense_points_ground`); 0 without one. They are the last rows of ``points``.
        config: the grid's settings (``free_space`` resolved).
    """

    run: RunMap
    ground: GroundFrame
    points: np.ndarray
    camera_xy: np.ndarray
    grid: OccupancyGrid
    dense_points: int = 0
    config: GridConfig = GridConfig()

    @property
    def structure(self) -> np.ndarray:
        """(M, 3) the points above the floor (the obstacle band's bottom and higher), ground
        frame."""
        return self.points[self.points[:, 2] >= self.config.min_height]

    def depth(self, pose: tuple[float, float, float], structure_only: bool = False) -> DepthStats:
        """Depth statistics seen from a robot pose (see :func:`depth_stats`)."""
        return depth_stats(
            self.structure if structure_only else self.points,
            self.run.camera,
            pose,
            self.ground.camera_height_m,
            self.ground.camera_pitch_rad,
        )


DENSE_VOXEL_CELLS = 0.5
"""Voxel side for thinning dense points, as a fraction of the grid's cell."""


def dense_points_ground(dense: DenseMap, ground: GroundFrame, voxel_m: float) -> np.ndarray:
    """(M, 3) the dense points of a dense planar map in the ground frame, thinned to one per
    ``voxel_m`` voxel (the first point of each voxel, in the map's order). Dense cells are 1-2 cm, so a wall gives tens of thousands of
    points; at half a grid cell a 0.1 m grid cell of a wall still holds dozens of them
    (``GridConfig.min_points`` is met wherever the wall has pixels) while the count stays
    proportional to the planes' area at the grid's resolution."""
    P = ground.to_ground(dense.points) if len(dense.points) else np.zeros((0, 3))
    P = P[np.isfinite(P).all(axis=1)]
    if len(P) == 0 or not voxel_m > 0:
        return P
    key = np.floor(P / voxel_m).astype(np.int64)
    _, first = np.unique(key, axis=0, return_index=True)
    return P[np.sort(first)]


def well_observed(
    snap: MapSnapshot, min_observations: int, min_parallax_deg: float | None = None
) -> np.ndarray:
    """(N,) bool over ``snap.points``: the points observed by at least ``min_observations``
    keyframes, or by two or more whose rays to the point span ``min_parallax_deg`` (the
    widest angle between the ray of the point's first observation and another's; for two
    observations, the triangulation angle)."""
    obs = snap.observations
    ids, n_obs = np.unique(obs.point_ids, return_counts=True)
    seen = np.zeros(len(snap.points), np.int64)
    if len(ids):
        seen[snap.point_index(ids)] = n_obs
    well = seen >= min_observations
    if min_parallax_deg is None or not len(obs.point_ids):
        return well
    row = snap.point_index(obs.point_ids)
    order = np.argsort(snap.keyframes.ids)
    kf = order[np.searchsorted(snap.keyframes.ids, obs.keyframe_ids, sorter=order)]
    rays = snap.keyframes.T_world_cam[kf, :3, 3] - snap.points.xyz_world[row]
    rays /= np.maximum(np.linalg.norm(rays, axis=1, keepdims=True), 1e-12)
    first = np.zeros(len(snap.points), np.int64)
    with_obs, first_obs = np.unique(row, return_index=True)
    first[with_obs] = first_obs  # each point's first observation
    cos = np.einsum("ij,ij->i", rays, rays[first[row]])
    widest = np.ones(len(snap.points))
    np.minimum.at(widest, row, cos)
    return well | ((seen >= 2) & (widest <= math.cos(math.radians(min_parallax_deg))))


def map_inputs(
    run: RunMap,
    robot_radius: float,
    camera_height_m: float | None = None,
    config: GridConfig | None = None,
    dense: DenseMap | None = None,
) -> MapInputs:
    """Ground frame (ground truth when the run has it and no camera height is given, else the
    camera height), ground-frame points and the obstacle grid.

    With ``dense`` (the dense planar map of the same segment, ``vsplam dense``), its dense
    points go to the ground frame by the same similarity as the map points, thinned to one
    per voxel of ``DENSE_VOXEL_CELLS`` grid cells (:func:`dense_points_ground`), and join the
    map points for the grid and the depth query. Raises InputError when the dense map is of
    another segment."""
    if dense is not None and dense.segment != run.segment:
        raise InputError(
            run.path,
            f"the dense map is of segment {dense.segment}, the run's largest segment is "
            f"{run.segment}: make the dense map from this run (`vsplam dense`)",
        )
    if camera_height_m is not None:
        g = ground_frame_from_height(run, camera_height_m)
    elif run.gt is not None:
        g = ground_frame_from_gt(run)
    else:
        raise InputError(
            run.path,
            "the camera height is unknown: give --camera-height (m) or a ground-truth log with --gt",
        )
    config = config or GridConfig()
    if config.free_space == FreeSpaceRule.AUTO:
        resolved = FreeSpaceRule.SEEN if dense is not None else FreeSpaceRule.HULL
        config = dataclasses.replace(config, free_space=resolved)
    snap = run.snapshot
    well = well_observed(snap, config.min_observations, config.min_parallax_deg)
    if not well.any():
        raise InputError(
            run.path,
            f"no map point is observed by {config.min_observations} or more keyframes"
            + (
                f" or from rays {config.min_parallax_deg:g} deg apart"
                if config.min_parallax_deg is not None
                else ""
            )
            + ": nothing to plan on",
        )
    P = g.to_ground(snap.points.xyz_world[well])
    cams = g.to_ground(run.camera_centres)[:, :2]
    n_dense = 0
    if dense is not None:
        D = dense_points_ground(dense, g, DENSE_VOXEL_CELLS * config.resolution)
        n_dense = len(D)
        P = np.concatenate([P, D])
    views = FloorViews(g.sim3.apply_to_poses(snap.keyframes.T_world_cam), run.camera)
    grid = occupancy_grid(P, cams, robot_radius, config, run.path, views)
    return MapInputs(run, g, P, cams, grid, n_dense, config)


# ----------------------------------------------------------------------------- planning
def _component_circles(
    grid: OccupancyGrid, cells: np.ndarray, labels: np.ndarray, max_r: float
) -> list[Obstacle2D]:
    """Circles (inflated by the robot radius) covering occupied cells (M, 2) (row, col):
    a small connected obstacle by its enclosing circle, a large one (a wall) by one circle
    per touched cell."""
    out: list[Obstacle2D] = []
    half = 0.5 * grid.resolution * math.sqrt(2)
    centres = grid.cell_centres()
    for lab in np.unique(labels[cells[:, 0], cells[:, 1]]):
        comp = np.argwhere(labels == lab)
        pts = centres[comp[:, 0], comp[:, 1]].astype(np.float32)
        (cx, cy), r = cv2.minEnclosingCircle(pts)
        if r + half <= max_r:
            out.append(Obstacle2D(float(cx), float(cy), float(r + half + grid.robot_radius)))
        else:
            mine = cells[labels[cells[:, 0], cells[:, 1]] == lab]
            for rr, cc in mine:
                x, y = centres[rr, cc]
                out.append(Obstacle2D(float(x), float(y), half + grid.robot_radius))
    return out


def _first_touch(xy: np.ndarray, o: Obstacle2D, tol: float) -> int:
    """The first of the path samples ``xy`` (N, 2), in path order, within ``tol`` of their
    nearest approach to the circle ``o``."""
    d = np.hypot(xy[:, 0] - o.x, xy[:, 1] - o.y) - o.r
    return int(np.flatnonzero(d <= d.min() + tol)[0])


def plan_path_on_grid(
    start: tuple[float, float, float],
    goal: tuple[float, float, float],
    phi: float,
    grid: OccupancyGrid,
    config: PathConfig | None = None,
    max_rounds: int = 6,
    max_circles: int = 48,
    max_obstacle_radius: float = 1.0,
    reverse: bool = PlanningConfig.allow_reverse,
    shared: IterationBudget | None = None,
) -> tuple[PlannedPath, tuple[Obstacle2D, ...]]:
    """The flatness planner on an obstacle grid: solve, find where the path comes closer to
    an occupied cell (with ``FreeSpaceRule.SEEN``, a barrier cell: occupied, enclosed or
    unknown) than the robot radius, add circles for those obstacles (a small
    connected obstacle as its enclosing circle, cells of a large one - a wall - one circle
    each, spaced at least a robot radius apart), re-solve; at most ``max_rounds`` solves and
    ``max_circles`` circles (when the new ones do not all fit, those the path runs into
    first); no further solve once ``shared`` is spent. Returns the last path
    (its ``success`` is False and its message says why when it still collides) and the
    circles used. ``reverse``, ``shared``: as for :func:`vsplam.planning.flatness.plan_path`."""
    config = config or PathConfig()
    # off the map counts as an obstacle: the circles keep the path inside what the map covers
    obstacles = grid.barrier | ~grid.known
    _, labels = cv2.connectedComponents(obstacles.astype(np.uint8), connectivity=8)
    _, nearest = cv2.distanceTransformWithLabels(
        (~obstacles).astype(np.uint8),
        cv2.DIST_L2,
        cv2.DIST_MASK_PRECISE,
        labelType=cv2.DIST_LABEL_PIXEL,
    )
    # DIST_LABEL_PIXEL numbers the zero pixels (the occupied cells) 1, 2, ... in row-major
    # order, the order of np.argwhere: label k is the cell occ_rc[k - 1].
    occ_rc = np.argwhere(obstacles)
    circles: list[Obstacle2D] = []
    path = plan_path(start, goal, phi, config, (), reverse=reverse, shared=shared)
    for _ in range(max_rounds - 1):
        if not path.success or (shared is not None and shared.spent):
            break
        s = path.sample()
        xy = np.c_[s["x"], s["y"]]
        bad = grid.clearance_at(xy) < grid.robot_radius
        if not bad.any():
            return path, tuple(circles)
        r, c, _ = grid.cell_of(xy[bad])
        lab = nearest[r, c]
        hit = occ_rc[np.unique(lab[lab > 0]) - 1] if len(occ_rc) else np.zeros((0, 2), int)
        # thin the touched wall cells to about one per robot radius
        keep: list[np.ndarray] = []
        step = max(1, int(grid.robot_radius / grid.resolution))
        for rc in hit:
            if all(np.abs(rc - k).max() >= step for k in keep):
                keep.append(rc)
        new = _component_circles(grid, np.array(keep), labels, max_obstacle_radius)
        new = [
            o
            for o in new
            if all(math.hypot(o.x - p.x, o.y - p.y) > 0.5 * grid.resolution for p in circles)
        ]
        room = max_circles - len(circles)
        if not new or room <= 0:
            break
        # the obstacles the path runs into first, when not all fit: the next solve goes
        # round them and meets the others elsewhere, or not at all
        new.sort(key=lambda o: _first_touch(xy[bad], o, grid.resolution))
        circles += new[:room]
        path = plan_path(start, goal, phi, config, tuple(circles), reverse=reverse, shared=shared)
    s = path.sample()
    xy = np.c_[s["x"], s["y"]]
    bad = grid.clearance_at(xy) < grid.robot_radius
    if path.success and bad.any():
        k = int(np.flatnonzero(bad)[0])
        where = (
            f"within {grid.robot_radius} m of an obstacle"
            if grid.on_map(xy[k : k + 1])[0]
            else "off the map"
        )
        path = PlannedPath(
            path.segments,
            path.phi,
            False,
            f"{path.message}; the path is {where} at ({xy[k, 0]:.2f}, {xy[k, 1]:.2f}) "
            f"after {len(circles)} obstacle circles",
            path.solve_ms,
            path.goal_error_m,
            path.max_violation,
            path.iterations,
            path.stats,
        )
    return path, tuple(circles)

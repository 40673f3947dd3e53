"""Turn a world and a camera trajectory into a camera log with exact ground truth."""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import yaml
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.TriangleListPrimitive_pb2 import TriangleListPrimitive

from vsplam.datasets.camera import CameraModel
from vsplam.datasets.errors import InputError
from vsplam.datasets.limits import MAX_SIM_FRAMES, limit, over_limit
from vsplam.datasets.log import messages, schemas, topics
from vsplam.datasets.log.writer import LogWriter
from vsplam.datasets.poses import interpolate_poses
from vsplam.datasets.sim.render import RenderConfig, Renderer
from vsplam.datasets.sim.world import FORMAT, World
from vsplam.datasets.trajectory import Trajectory

IMAGE_FORMATS = ("jpeg", "png", "raw")
DEFAULT_CAMERA = CameraModel(640, 480, 500.0, 500.0, 319.5, 239.5)


@dataclass(frozen=True)
class SimConfig:
    """A simulated recording.

    Attributes:
        fps: frame rate; frames are taken every 1/fps from the trajectory's start.
        image_format: ``jpeg`` (quality ``jpeg_quality``), ``png`` (lossless) or ``raw``.
        write_depth: also write z-depth images (/camera/depth, 32FC1 metres).
        seed: seeds the sensor noise and exposure changes.
        clearance: metres the camera keeps from walls, obstacles, floor and ceiling.
        render: rendering and sensor settings.
        focal_error: the log's calibration has (1 + focal_error) times the rendering
            camera's focal length, unmarked: a calibration error the log does not know of
            (0: the exact calibration).
    """

    fps: float = 30.0
    image_format: str = "jpeg"
    jpeg_quality: int = 95
    write_depth: bool = False
    seed: int = 0
    clearance: float = 0.05
    render: RenderConfig = field(default_factory=RenderConfig)
    focal_error: float = 0.0

    def __post_init__(self) -> None:
        if self.image_format not in IMAGE_FORMATS:
            raise InputError(
                None, f"image format must be one of {IMAGE_FORMATS}, got {self.image_format!r}"
            )
        if not (math.isfinite(self.fps) and 0 < self.fps <= 1e9):
            raise InputError(None, f"frame rate must be in (0, 1e9] frames/s, got {self.fps}")
        r = self.render
        if not (math.isfinite(r.rolling_shutter) and abs(r.rolling_shutter) <= 1.0):
            raise InputError(
                None, f"rolling-shutter readout must be in [-1, 1] frames, got {r.rolling_shutter}"
            )
        if r.rolling_shutter_bands < 1:
            raise InputError(
                None, f"rolling-shutter bands must be at least 1, got {r.rolling_shutter_bands}"
            )
        if not (math.isfinite(self.focal_error) and abs(self.focal_error) <= 0.5):
            raise InputError(None, f"focal error must be in [-0.5, 0.5], got {self.focal_error}")
        object.__setattr__(self, "fps", float(self.fps))


@dataclass(frozen=True)
class SimReport:
    output: Path
    frames: int
    duration_s: float
    path_length_m: float


def check_trajectory(world: World, traj: Trajectory, clearance: float = 0.05) -> None:
    """Raise InputError naming the first frame whose camera is outside the free space."""
    p = traj.positions
    free = world.inside_free_space(p[:, :2], clearance)
    top = world.wall_height - clearance if world.ceiling else np.inf
    ok = free & (p[:, 2] > clearance) & (p[:, 2] < top)
    if ok.all():
        return
    i = int(np.flatnonzero(~ok)[0])
    x, y, z = p[i]
    xy = p[i : i + 1, :2]
    hits = [
        k
        for k, ob in enumerate(world.obstacles)
        if not World(world.rooms, obstacles=(ob,)).inside_free_space(xy, clearance)[0]
    ]
    if not World(world.rooms).inside_free_space(xy)[0]:
        where = "outside the rooms"
    elif hits:
        ob = world.obstacles[hits[0]]
        where = f"inside (or within {clearance} m of) obstacle {hits[0]} ({ob.kind} at {ob.center})"
    elif not free[i]:
        where = f"within {clearance} m of a wall"
    else:
        where = "below the floor or above the ceiling"
    raise InputError(
        None,
        f"trajectory leaves the free space at frame {i} (t={traj.t_ns[i] / 1e9:.3f} s): "
        f"camera at ({x:.2f}, {y:.2f}, {z:.2f}) m is {where}",
    )


def frame_count(traj: Trajectory, fps: float) -> int:
    """Frames every 1/fps from the first pose to the last, both included."""
    return math.floor((traj.t_ns[-1] - traj.t_ns[0]) * 1e-9 * fps + 1e-9) + 1


def check_frame_count(traj: Trajectory, fps: float) -> int:
    """The frame count, or an InputError when it is over ``VSPLAM_MAX_SIM_FRAMES``
    (:mod:`vsplam.datasets.limits`)."""
    n = frame_count(traj, fps)
    if n > limit(MAX_SIM_FRAMES):
        duration = (traj.t_ns[-1] - traj.t_ns[0]) * 1e-9
        raise InputError(
            None,
            over_limit(
                MAX_SIM_FRAMES,
                f"{duration:.6g} s at {fps:g} frames/s is too long a recording",
                n,
                "frames",
                "use a lower --fps or a shorter --duration",
            ),
        )
    return n


def frame_times(traj: Trajectory, fps: float) -> np.ndarray:
    """Frame times every 1/fps from the first pose to the last (ns); at most
    ``VSPLAM_MAX_SIM_FRAMES`` of them (an InputError otherwise, before any allocation)."""
    n = check_frame_count(traj, fps)
    return traj.t_ns[0] + np.round(np.arange(n) * 1e9 / fps).astype(np.int64)


def scene_update(world: World, t_ns: int = 0) -> SceneUpdate:
    """The world as a foxglove SceneUpdate (two triangles per surface, tinted)."""
    entity = SceneEntity(timestamp=messages.stamp(t_ns), frame_id=topics.WORLD_FRAME, id="world")
    for s in world.surfaces():
        c = s.corners()
        tri = TriangleListPrimitive(
            pose=messages.pose_msg(np.eye(4)),
            points=[
                Point3(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in c[[0, 1, 2, 0, 2, 3]]
            ],
            color=Color(
                r=s.tint[0] * s.albedo * 0.8,
                g=s.tint[1] * s.albedo * 0.8,
                b=s.tint[2] * s.albedo * 0.8,
                a=1.0,
            ),
        )
        entity.triangles.append(tri)
    return SceneUpdate(entities=[entity])


def _exposure_poses(traj: Trajectory, t: int, config: SimConfig, camera: CameraModel) -> np.ndarray:
    """Poses over [t - exposure, t] for motion blur (just the pose at t without blur)."""
    T_t, _ = interpolate_poses(np.array([t]), traj.t_ns, traj.T_world_cam)
    exposure_ns = int(config.render.exposure_s * 1e9)
    if exposure_ns <= 0 or t - exposure_ns < traj.t_ns[0]:
        return T_t
    T_a, _ = interpolate_poses(np.array([t - exposure_ns]), traj.t_ns, traj.T_world_cam)
    # Image motion over the exposure: f * rotation angle + f * translation / (1 m depth).
    dR = T_a[0, :3, :3].T @ T_t[0, :3, :3]
    angle = math.acos(float(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
    px = camera.fx * (angle + np.linalg.norm(T_t[0, :3, 3] - T_a[0, :3, 3]))
    k = int(np.clip(math.ceil(px / 0.5), 1, config.render.blur_max_samples))
    if k == 1:
        return T_t
    times = t - exposure_ns + np.round(np.linspace(0, exposure_ns, k)).astype(np.int64)
    return interpolate_poses(times, traj.t_ns, traj.T_world_cam)[0]


def _rolling_shutter_image(
    renderer: Renderer, traj: Trajectory, t: int, config: SimConfig, camera: CameraModel
) -> np.ndarray:
    """A frame whose rows are read one after another (``render.rolling_shutter``): each band
    of rows is rendered (with its motion blur) at the pose of its own time, the middle row's
    time being the frame's ``t``."""
    r, n, h = config.render.rolling_shutter, config.render.rolling_shutter_bands, camera.height
    edges = np.linspace(0, h, n + 1).round().astype(int)
    out = None
    for r0, r1 in itertools.pairwise(edges):
        if r1 <= r0:
            continue
        dt_s = r * (0.5 * (r0 + r1 - 1) - 0.5 * (h - 1)) / h / config.fps
        tb = int(np.clip(t + round(dt_s * 1e9), traj.t_ns[0], traj.t_ns[-1]))
        poses = _exposure_poses(traj, tb, config, camera)
        img = (
            renderer.render(poses[0]).image if len(poses) == 1 else renderer.render_exposure(poses)
        )
        if out is None:
            out = np.empty_like(img)
        out[r0:r1] = img[r0:r1]
    return out


def _encode(image: np.ndarray, t: int, config: SimConfig):
    if config.image_format == "raw":
        return messages.raw_image_msg(t, image, "mono8" if image.ndim == 2 else "bgr8")
    ext = ".jpg" if config.image_format == "jpeg" else ".png"
    params = (
        [cv2.IMWRITE_JPEG_QUALITY, config.jpeg_quality] if config.image_format == "jpeg" else []
    )
    data = cv2.imencode(ext, image, params)[1].tobytes()
    return messages.compressed_image_msg(t, data, config.image_format)


class SimCamera:
    """The simulator's camera, one frame at a time: the rendered image at a time ``t`` of a
    camera trajectory (with its motion blur, rolling shutter and sensor model), and the
    log messages of the recording. :func:`simulate` takes its frames from it, and so does the
    SLAM-in-the-loop planner, which knows the trajectory only up to the frame it renders (a
    rolling-shutter band after it then takes the last pose)."""

    def __init__(self, world: World, camera: CameraModel, config: SimConfig) -> None:
        self.world, self.camera, self.config = world, camera, config
        self.renderer = Renderer(world, camera, config.render)
        self.rng = np.random.default_rng(config.seed)
        self.log_gain = 0.0

    def metadata(self, source: dict[str, str] | None = None) -> dict[str, dict[str, str]]:
        """The recording's metadata records."""
        return {
            "vsplam.sim": {
                "config": yaml.safe_dump(dataclasses.asdict(self.config), sort_keys=True)
            },
            topics.METADATA_SOURCE: {"kind": "sim", **(source or {})},
        }

    def write_header(self, writer: LogWriter, t0: int) -> None:
        """Calibration and the world (scene and description), at time ``t0``."""
        f = 1.0 + self.config.focal_error
        logged = dataclasses.replace(self.camera, fx=f * self.camera.fx, fy=f * self.camera.fy)
        writer.write(topics.CALIBRATION, messages.calibration_msg(logged, t0), t0)
        writer.write(topics.SIM_WORLD, scene_update(self.world, t0), t0)
        writer.write(
            topics.SIM_WORLD_DESCRIPTION,
            schemas.WorldDescription(timestamp_ns=t0, format=FORMAT, yaml=self.world.to_yaml()),
            t0,
        )

    def capture(self, t: int, trajectory: Trajectory) -> tuple[np.ndarray, np.ndarray | None]:
        """The image at time ``t`` (ns) of ``trajectory`` (T_world_cam) and, with
        ``write_depth``, its depth; draws the sensor noise from the camera's generator, so
        frames must be captured in order."""
        config, renderer, camera = self.config, self.renderer, self.camera
        poses = _exposure_poses(trajectory, t, config, camera)
        depth = None
        if config.render.rolling_shutter != 0.0:
            image = _rolling_shutter_image(renderer, trajectory, t, config, camera)
            depth = renderer.render(poses[-1]).depth if config.write_depth else None
        elif len(poses) == 1:
            frame = renderer.render(poses[0])
            image, depth = frame.image, frame.depth
        else:
            image = renderer.render_exposure(poses)
            depth = renderer.render(poses[-1]).depth if config.write_depth else None
        if config.render.gain_sigma > 0:
            self.log_gain = 0.9 * self.log_gain + self.rng.normal(0.0, config.render.gain_sigma)
        if (
            image.dtype != np.uint8
            or config.render.noise_sigma > 0
            or config.render.vignetting > 0
            or self.log_gain
        ):
            image = renderer.apply_sensor(image, math.exp(self.log_gain), self.rng)
        return image, depth

    def write_frame(
        self,
        writer: LogWriter,
        t: int,
        image: np.ndarray,
        T_world_cam: np.ndarray,
        depth: np.ndarray | None = None,
    ) -> object:
        """The frame's image (encoded as the config says), its ground-truth pose and depth;
        returns the image message (what a reader of the log decodes)."""
        msg = _encode(image, t, self.config)
        writer.write(topics.IMAGE, msg, t)
        writer.write(topics.GT_POSE, messages.pose_in_frame(t, T_world_cam, topics.WORLD_FRAME), t)
        if self.config.write_depth and depth is not None:
            writer.write(topics.DEPTH, messages.raw_image_msg(t, depth, "32FC1"), t)
        return msg


def simulate(
    world: World,
    trajectory: Trajectory,
    output: str | Path,
    *,
    camera: CameraModel = DEFAULT_CAMERA,
    config: SimConfig | None = None,
    overwrite: bool = False,
    source: dict[str, str] | None = None,
) -> SimReport:
    """Render ``trajectory`` (camera poses T_world_cam, dense enough to interpolate) in
    ``world`` and write the log: calibration, images, ground-truth poses, the world (scene
    and description) and, on request, depth."""
    config = config or SimConfig()
    if len(trajectory) < 2:
        raise InputError(None, "a trajectory needs at least two poses")
    times = frame_times(trajectory, config.fps)
    T_frames, _ = interpolate_poses(times, trajectory.t_ns, trajectory.T_world_cam)
    check_trajectory(world, Trajectory(times, T_frames), config.clearance)
    cam = SimCamera(world, camera, config)
    with LogWriter(output, overwrite=overwrite, metadata=cam.metadata(source)) as writer:
        cam.write_header(writer, int(times[0]))
        for i, t in enumerate(times):
            image, depth = cam.capture(int(t), trajectory)
            cam.write_frame(writer, int(t), image, T_frames[i], depth)
    return SimReport(
        Path(output),
        len(times),
        (times[-1] - times[0]) * 1e-9,
        Trajectory(times, T_frames).path_length(),
    )

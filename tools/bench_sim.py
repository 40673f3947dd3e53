"""``vsplam bench sim``: rendering speed in a 12-surface world, one process.

Figures (medians over ``repeats`` passes of ``frames`` frames along a circle):

- render: exact 640x480 greyscale frames with depth (``Renderer.render``), textures warm;
- render + sensor: with noise and vignetting;
- simulate: the whole ``vsplam sim`` pipeline (render, JPEG encoding, log writing);
- the peer, measured in the same run: one full-frame ``cv2.warpPerspective`` of a 640x480
  image, so the render cost can be read as "so many full-frame warps" on any machine.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from vsplam.datasets.sim.render import RenderConfig, Renderer
from vsplam.datasets.sim.robot import Mount, pattern
from vsplam.datasets.sim.simulate import DEFAULT_CAMERA, SimConfig, simulate
from vsplam.datasets.sim.world import Obstacle, Surface, World
from vsplam.datasets.trajectory import Trajectory


def bench_world() -> World:
    """Floor, ceiling, four walls, a pillar (4 faces) and a two-sided panel: 12 surfaces."""
    panel = (
        Surface("panel_a", (2.0, 4.6, 0.0), (1.5, 0.0, 0.0), (0.0, 0.0, 1.8), 101),
        Surface("panel_b", (3.5, 4.6, 0.0), (-1.5, 0.0, 0.0), (0.0, 0.0, 1.8), 102),
    )
    world = World(
        ((0.0, 0.0, 8.0, 6.0),),
        2.8,
        True,
        (Obstacle("pillar", (4.0, 3.0), (0.5, 0.5), 0.4),),
        seed=5,
        extra_surfaces=panel,
    )
    assert len(world.surfaces()) == 12
    return world


@dataclass(frozen=True)
class SimBenchResult:
    frames: int
    texture_s: float
    render_fps: float
    render_sensor_fps: float
    simulate_fps: float
    warp_ms: float

    @property
    def render_in_warps(self) -> float:
        return 1000.0 / self.render_fps / self.warp_ms


def _fps(fn, n: int, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return n / statistics.median(times)


def run(frames: int = 300, repeats: int = 3) -> SimBenchResult:
    world = bench_world()
    traj = pattern("circle", (4.0, 3.0), 1.8, 0.4).camera_trajectory(Mount())
    idx = np.linspace(0, len(traj) - 1, frames).round().astype(int)
    poses = traj.T_world_cam[idx]
    renderer = Renderer(world, DEFAULT_CAMERA)
    t0 = time.perf_counter()
    for T in poses:  # first pass creates every texture that is seen
        renderer.render(T)
    texture_s = time.perf_counter() - t0

    def render() -> None:
        for T in poses:
            renderer.render(T)

    sensor = Renderer(world, DEFAULT_CAMERA, RenderConfig(noise_sigma=2.0, vignetting=0.3))
    for T in poses[:: max(1, frames // 20)]:
        sensor.render(T)
    rng = np.random.default_rng(0)

    def render_sensor() -> None:
        for T in poses:
            sensor.apply_sensor(sensor.render(T).image, 1.0, rng)

    sub = Trajectory(traj.t_ns[: idx[-1] + 1], traj.T_world_cam[: idx[-1] + 1])
    fps = frames / ((sub.t_ns[-1] - sub.t_ns[0]) * 1e-9)

    def sim() -> None:
        with tempfile.TemporaryDirectory() as tmp:
            simulate(world, sub, Path(tmp) / "b.mcap", config=SimConfig(fps=fps))

    img = (np.random.default_rng(1).random((480, 640)) * 255).astype(np.uint8)
    H = np.array([[0.9, 0.05, 10.0], [-0.04, 1.1, 5.0], [1e-5, 2e-5, 1.0]])

    def warps() -> None:
        for _ in range(200):
            cv2.warpPerspective(
                img, H, (640, 480), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
            )

    warp_ms = 1000.0 / _fps(warps, 200, repeats)
    return SimBenchResult(
        frames=frames,
        texture_s=texture_s,
        render_fps=_fps(render, frames, repeats),
        render_sensor_fps=_fps(render_sensor, frames, repeats),
        simulate_fps=_fps(sim, frames, max(1, repeats // 2)),
        warp_ms=warp_ms,
    )


def format_result(r: SimBenchResult) -> str:
    return "\n".join(
        [
            f"bench sim: 640x480 greyscale, 12-surface world, {r.frames} frames, medians, one process",
            f"  first pass (creates textures)  {r.texture_s:8.2f} s",
            f"  render (image + depth)         {r.render_fps:8.1f} frames/s  (target >= 200)",
            f"  render + noise + vignetting    {r.render_sensor_fps:8.1f} frames/s",
            f"  vsplam sim pipeline (JPEG, log){r.simulate_fps:8.1f} frames/s",
            f"  peer: full-frame warpPerspective {r.warp_ms:.3f} ms; one render = {r.render_in_warps:.1f} warps",
        ]
    )

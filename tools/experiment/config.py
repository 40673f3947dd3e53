"""The experiment's settings (the ``experiment:`` section of a vsplam config file) and the
table it fills: the planners compared and the statistics of each run."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from vsplam.datasets.errors import InputError
from vsplam.datasets.sim.world import WORLD_KINDS

if TYPE_CHECKING:
    from vsplam.tools.config import VsplamConfig

PLANNERS = ("C", "U")
"""C: the flatness planner with depth-driven limits; U: the RRT baseline."""

METRICS = (
    ("q1", "Q1", "{:.3f}", True),
    ("q2", "Q2 (frames)", "{:.1f}", True),
    ("q3", "Q3 (px)", "{:.1f}", True),
    ("ate_cm", "ATE main (cm)", "{:.2f}", False),
    ("ate_whole_cm", "ATE all segs (cm)", "{:.2f}", False),
    ("breaks", "breaks", "{:.0f}", False),
    ("tracked_after_init", "tracked after init", "{:.1%}", True),
    ("main_coverage", "in main segment", "{:.1%}", True),
    ("duration_s", "duration (s)", "{:.1f}", False),
    ("rotation_deg", "rotation (deg)", "{:.0f}", False),
    ("cusps", "cusps", "{:.0f}", False),
    ("reached", "goal reached", "{:.0%}", True),  # the SLAM loop's (``--loop slam``)
    ("collisions", "collision frames", "{:.0f}", False),
    ("replans", "replans", "{:.1f}", False),
    ("losses", "tracking losses", "{:.0f}", False),  # the SLAM loop's: stops to recover
)
"""The table's statistics: (key in a result row, column title, format, True when larger is
better)."""

DESCRIPTIVE = (
    "duration_s",
    "rotation_deg",
    "cusps",
    "reached",
    "collisions",
    "replans",
    "losses",
)
"""Statistics of the path itself (its duration, the camera's total rotation, the cusps) and of
the SLAM loop's drive (goal reached, collisions, replans, tracking losses): tested, but outside
the Holm family of the tracking outcomes."""

REFERENCE = "C-world"
"""With ``--loop slam``: the open-loop C run on the true world (``--loop world``'s C), the
reference for C-slam's tracking."""


def planners_of(loop: str) -> tuple[str, ...]:
    """The rows of each world: C and U, and with the SLAM loop also the open-loop
    :data:`REFERENCE`."""
    return (*PLANNERS, REFERENCE) if loop == "slam" else PLANNERS


LOOPS = ("world", "slam")
"""``world``: the paths planned on the true world before the run, then rendered and tracked;
``slam``: the robot plans on vsplam's own map while it drives (:func:`vsplam.tools.splam.splam`)."""

AGG_FORMAT = {"breaks": "{:.2f}", "cusps": "{:.2f}", "collisions": "{:.2f}", "losses": "{:.2f}"}
"""Formats of the aggregate rows where they differ from ``METRICS`` (integer statistics need
decimals)."""


@dataclass(frozen=True)
class ExperimentConfig:
    """What an experiment computes; the same config gives the same results. The robot (its
    limits and radius) is the ``planning:`` section's, the tracker and bundle adjustment the
    ``frontend:`` and ``backend:`` sections' (:class:`vsplam.tools.config.VsplamConfig`).

    Attributes:
        worlds: number of random worlds (one start/goal pair each).
        seed: seeds the worlds and pairs (world i uses SeedSequence([seed, i])).
        kind: simulator world kind (one of ``WORLD_KINDS``: room, corridor, open).
        min_distance_m, max_distance_m: range of the start-goal distance.
        pair_attempts: start/goal pairs tried per world before it is skipped.
        fps: frame rate of the rendered logs.
        warmup_m, warmup_speed: the straight drive before the start pose (m, m/s).
        noise_sigma: sensor noise of the rendered images (grey levels).
        bundle_adjustment: run the GTSAM backend in the loop.
        planned_only: evaluate from the start pose on (the planned motion, as the paper's
            table does); the shared warm-up drive is left out of every statistic. (The
            duration column is always the planned motion's.)
        loop: ``world`` or ``slam`` (``LOOPS``).
    """

    worlds: int = 20
    seed: int = 0
    kind: str = "room"
    min_distance_m: float = 2.5
    max_distance_m: float = 5.0
    pair_attempts: int = 25
    fps: float = 30.0
    warmup_m: float = 1.0
    warmup_speed: float = 0.3
    noise_sigma: float = 2.0
    bundle_adjustment: bool = True
    planned_only: bool = True
    loop: str = "world"

    def __post_init__(self) -> None:
        if self.worlds < 1:
            raise InputError(None, f"--worlds must be at least 1, got {self.worlds}")
        if self.seed < 0:
            raise InputError(None, f"--seed must be a non-negative integer, got {self.seed}")
        if self.loop not in LOOPS:
            raise InputError(None, f"unknown loop {self.loop!r}; valid: {', '.join(LOOPS)}")
        if self.kind not in WORLD_KINDS:
            raise InputError(
                None, f"unknown world kind {self.kind!r}; valid: {', '.join(WORLD_KINDS)}"
            )
        if self.warmup_m <= 0 or self.warmup_speed <= 0 or self.fps <= 0:
            raise InputError(None, "warmup_m, warmup_speed and fps must be positive")
        if not 0 < self.min_distance_m <= self.max_distance_m or self.pair_attempts < 1:
            raise InputError(
                None, "need 0 < min_distance_m <= max_distance_m and pair_attempts >= 1"
            )


def whole_config(config: VsplamConfig | ExperimentConfig) -> VsplamConfig:
    """The whole config of an experiment: a bare ExperimentConfig is
    ``VsplamConfig(experiment=config)`` (every other section at its default)."""
    from vsplam.tools.config import VsplamConfig

    return VsplamConfig(experiment=config) if isinstance(config, ExperimentConfig) else config

"""Bundle-adjustment configuration (pixels are level-0 pixels)."""

from __future__ import annotations

from dataclasses import dataclass

from vsplam.datasets.errors import ConfigError

KERNELS = ("huber", "tukey", "cauchy", "none")
ORDERINGS = ("SCHUR", "COLAMD", "METIS")


@dataclass(frozen=True)
class BAConfig:
    """Attributes:
    kernel: robust loss on the whitened reprojection error.
    kernel_threshold: its parameter in sigmas (Huber 1.345, Tukey 4.685 are the classics;
        here in units of the measurement sigma, which is 2^level pixels * the level-0 sigma).
    pixel_sigma: measurement noise at level 0, pixels (the upper bound when it is estimated);
        ``outlier_sigmas`` counts in this unit, so that the gate does not tighten itself.
    estimate_sigma: weigh (and set the kernel by) the noise estimated from each BA's starting
        residuals (median of |e| / 2^level over 1.1774, a 2-D Gaussian's median radius),
        clipped to [min_pixel_sigma, pixel_sigma]. A fixed 1 px on exact simulated images
        (real noise ~0.1 px) let a few gross observations pull the solution: on a fast
        simulated circle BA was worse than none (ATE median of four starts 1.02 against
        0.76 cm); estimated, 0.65 cm. 7-Scenes (estimated 0.36 px) is unchanged (3.73 / 3.40 cm
        global / rolling shutter against 3.69 / 3.37). Gating with the estimate as well
        ratcheted: each BA culled beyond 3 estimated sigmas and the next estimate, from the
        survivors, was smaller (7-Scenes' final residuals fell to a median of 0.09 px).
    local_window: keyframes optimised in a local BA (the newest and its most covisible).
    local_iterations / global_iterations: Levenberg-Marquardt iteration caps.
    global_every: run a global BA after every this many keyframes (0: only at the end).
    outlier_sigmas: after BA, remove observations whose error exceeds this many sigmas.
    min_observations: cull points seen by fewer keyframes after outlier removal.
    ordering: elimination ordering. SCHUR eliminates every point before any pose (what a
        Schur-complement solver does); on the 40-keyframe / 3000-point benchmark it took
        0.56 s against 0.93 s for COLAMD and 0.73 s for METIS (same iterations and cost).
    """

    kernel: str = "huber"
    kernel_threshold: float = 2.0
    pixel_sigma: float = 1.0
    estimate_sigma: bool = True
    min_pixel_sigma: float = 0.05
    local_window: int = 6
    local_iterations: int = 10
    global_iterations: int = 30
    global_every: int = 10
    outlier_sigmas: float = 3.0
    min_observations: int = 2
    ordering: str = "SCHUR"  # points first, then poses; measured fastest (bench ba)
    relative_tolerance: float = 1e-3  # stop when an iteration lowers the cost by less (relative)
    refine_intrinsics: str = "none"  # in the final global BA: none | focal | focal_pp | all
    covariance: bool = False  # marginal covariances of the keyframe poses after the final BA

    def __post_init__(self) -> None:
        if self.kernel not in KERNELS:
            raise ConfigError(f"backend.kernel must be one of {KERNELS}, got {self.kernel!r}")
        if self.refine_intrinsics not in ("none", "focal", "focal_pp", "all"):
            raise ConfigError(
                f"backend.refine_intrinsics must be none, focal, focal_pp or all, got {self.refine_intrinsics!r}"
            )
        if self.ordering not in ORDERINGS:
            raise ConfigError(f"backend.ordering must be one of {ORDERINGS}, got {self.ordering!r}")

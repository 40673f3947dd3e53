"""Bundle-adjustment configuration (pixels are level-0 pixels)."""

from __future__ import annotations

from dataclasses import dataclass

from vsplam.datasets.errors import ConfigError

KERNELS = ("huber", "tukey", "cauchy", "none")


@dataclass(frozen=True)
class BAConfig:
    """Attributes:
    kernel: robust loss on the whitened reprojection error.
    kernel_threshold: its parameter in sigmas (Huber 1.345, Tukey 4.685 are the classics;
        here in units of the measurement sigma, which is 2^level pixels * pixel_sigma).
    pixel_sigma: measurement noise at level 0, pixels.
    local_window: keyframes optimised in a local BA (the newest and its most covisible).
    local_iterations / global_iterations: Levenberg-Marquardt iteration caps.
    global_every: run a global BA after every this many keyframes (0: only at the end).
    outlier_sigmas: after BA, remove observations whose error exceeds this many sigmas.
    min_observations: cull points seen by fewer keyframes after outlier removal.
    """

    kernel: str = "huber"
    kernel_threshold: float = 2.0
    pixel_sigma: float = 1.0
    local_window: int = 6
    local_iterations: int = 10
    global_iterations: int = 30
    global_every: int = 10
    outlier_sigmas: float = 3.0
    min_observations: int = 2
    ordering: str = "COLAMD"

    def __post_init__(self) -> None:
        if self.kernel not in KERNELS:
            raise ConfigError(f"backend.kernel must be one of {KERNELS}, got {self.kernel!r}")
        if self.ordering not in ("COLAMD", "METIS"):
            raise ConfigError(f"backend.ordering must be COLAMD or METIS, got {self.ordering!r}")

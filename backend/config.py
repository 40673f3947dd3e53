"""Bundle-adjustment configuration (pixels are level-0 pixels)."""

from __future__ import annotations

import enum
from dataclasses import dataclass

from vsplam.datasets.errors import ConfigError


class Kernel(enum.StrEnum):
    """Robust loss on the whitened reprojection error."""

    HUBER = "huber"
    TUKEY = "tukey"
    CAUCHY = "cauchy"
    NONE = "none"


class Ordering(enum.StrEnum):
    """Elimination ordering of the Levenberg-Marquardt solver."""

    SCHUR = "SCHUR"
    COLAMD = "COLAMD"
    METIS = "METIS"


class Intrinsics(enum.StrEnum):
    """Which calibration parameters a bundle adjustment refines."""

    NONE = "none"
    FOCAL = "focal"
    FOCAL_PP = "focal_pp"  # focal lengths and principal point
    ALL = "all"  # and the distortion
    AUTO = "auto"  # focal when the log marks its calibration approximate, else none

    def resolved(self, approximate: bool) -> Intrinsics:
        """What ``auto`` means for a calibration that is (or is not) marked approximate."""
        if self is Intrinsics.AUTO:
            return Intrinsics.FOCAL if approximate else Intrinsics.NONE
        return self


KERNELS = tuple(k.value for k in Kernel)
ORDERINGS = tuple(o.value for o in Ordering)
INTRINSICS = tuple(i.value for i in Intrinsics)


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
        clipped to [min_pixel_sigma, pixel_sigma]. A fixed sigma far above the real noise
        (1 px on images whose noise is 0.1 px) makes the kernel accept gross observations at
        full weight, and they pull the solution. The outlier gate keeps ``pixel_sigma``:
        gating with the estimate would ratchet, each BA culling beyond 3 estimated sigmas
        and the next estimate, from the survivors, coming out smaller.
    min_pixel_sigma: the lower bound of the estimated noise, pixels.
    local_window: keyframes optimised in a local BA (the newest and its most covisible).
    local_iterations / global_iterations: Levenberg-Marquardt iteration caps.
    global_every: run a global BA after every this many keyframes (0: only at the end).
    outlier_sigmas: after BA, remove observations whose error exceeds this many sigmas.
    min_observations: cull points seen by fewer keyframes after outlier removal.
    ordering: elimination ordering. SCHUR eliminates every point before any pose (what a
        Schur-complement solver does): the fastest of the three on maps, whose points far
        outnumber their keyframes.
    relative_tolerance: stop when an iteration lowers the cost by less than this fraction.
    refine_intrinsics: which calibration parameters are refined: online, by a global BA at
        each of the first ``online_intrinsics_keyframes`` keyframes (the tracker goes on with
        each estimate), and in the final global BA. ``auto``: the focal length when the log
        marks its calibration approximate (nominal intrinsics, as 7-Scenes'), else none.
    online_intrinsics_keyframes: the keyframes whose BA refines the calibration online (a
        global BA over a young map is cheap); 0: the final BA alone. The estimate of a map
        built with a wrong focal length keeps part of the error, so it is made early.
    online_intrinsics_settle: the online refinement ends sooner, once the focal length
        changes by less than this fraction from one keyframe to the next.
    max_intrinsics_change: an estimate whose focal length is further than this fraction
        from the given calibration's is rejected (a diverged BA), the calibration kept.
    covariance: compute the marginal covariances of the keyframe poses in the final BA.

    String fields take their enum's values (``kernel="huber"``) and hold the enum member.
    """

    kernel: Kernel = Kernel.HUBER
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
    ordering: Ordering = Ordering.SCHUR
    relative_tolerance: float = 1e-3
    refine_intrinsics: Intrinsics = Intrinsics.AUTO
    online_intrinsics_keyframes: int = 12
    online_intrinsics_settle: float = 0.002
    max_intrinsics_change: float = 0.3
    covariance: bool = False

    def __post_init__(self) -> None:
        if self.online_intrinsics_keyframes < 0:
            raise ConfigError(
                f"backend.online_intrinsics_keyframes must be >= 0, got {self.online_intrinsics_keyframes}"
            )
        if not 0 <= self.online_intrinsics_settle < 1:
            raise ConfigError(
                f"backend.online_intrinsics_settle must be in [0, 1), got {self.online_intrinsics_settle}"
            )
        if not 0 < self.max_intrinsics_change < 1:
            raise ConfigError(
                f"backend.max_intrinsics_change must be in (0, 1), got {self.max_intrinsics_change}"
            )
        _set_enum(self, "kernel", Kernel, f"backend.kernel must be one of {KERNELS}")
        _set_enum(
            self,
            "refine_intrinsics",
            Intrinsics,
            f"backend.refine_intrinsics must be one of {INTRINSICS}",
        )
        _set_enum(self, "ordering", Ordering, f"backend.ordering must be one of {ORDERINGS}")


def _set_enum(config: BAConfig, name: str, kind: type[enum.StrEnum], message: str) -> None:
    """Field ``name`` of a frozen config as a member of ``kind``; a ConfigError otherwise."""
    value = getattr(config, name)
    try:
        member = kind(value)
    except ValueError:
        raise ConfigError(f"{message}, got {value!r}") from None
    object.__setattr__(config, name, member)

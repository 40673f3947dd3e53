"""A plan as an MCAP log: ``/plan/path`` (poses every 5th sample, Foxglove ``PosesInFrame``)
and ``/plan/profile`` (t, q, x, y, theta, v, omega and the plan's figures as YAML), which
``vsplam sim --trajectory`` drives."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from vsplam.datasets.log import messages, schemas, topics
from vsplam.datasets.log.reader import LogReader
from vsplam.datasets.log.writer import LogWriter
from vsplam.datasets.poses import make_transform
from vsplam.planning.plan import PlanResult

PLAN_METADATA = "vsplam.plan"
"""The plan log's metadata record: the plan's figures as strings."""
PATH_POSE_STRIDE = 5
"""/plan/path carries every this many-th profile sample."""


def write_plan(output: str | Path, result: PlanResult, overwrite: bool = False) -> Path:
    """Write ``result`` to a new plan log ``output`` (atomically; see :class:`LogWriter`)."""
    info = result.info.to_dict()
    with LogWriter(
        output, overwrite=overwrite, metadata={PLAN_METADATA: {k: str(v) for k, v in info.items()}}
    ) as w:
        w.write(topics.PLAN_PATH, path_message(result, 0, topics.WORLD_FRAME), 0)
        w.write(topics.PLAN_PROFILE, profile_message(result, 0, info), 0)
    return Path(output)


def path_message(result: PlanResult, t_ns: int, frame: str) -> object:
    """``/plan/path``: the profile's poses (every :data:`PATH_POSE_STRIDE`-th), in ``frame``."""
    prof = result.profile
    R = np.stack([_yaw(t) for t in prof.theta])
    T = make_transform(R, np.c_[prof.x, prof.y, np.zeros(len(prof.x))])
    return messages.poses_in_frame(t_ns, T[::PATH_POSE_STRIDE], frame)


def profile_message(result: PlanResult, t_ns: int, info: dict[str, Any]) -> object:
    """``/plan/profile``: the velocity profile and the plan's figures ``info`` (as YAML)."""
    prof = result.profile
    return schemas.PlanProfile(
        timestamp_ns=t_ns,
        planner=str(result.info.planner),
        t=prof.t.tolist(),
        q=prof.q.tolist(),
        x=prof.x.tolist(),
        y=prof.y.tolist(),
        theta=prof.theta.tolist(),
        v=prof.v.tolist(),
        omega=prof.omega.tolist(),
        info_yaml=yaml.safe_dump(info),
    )


def read_plan_info(path: str | Path) -> dict[str, Any]:
    """The figures of a plan log (its ``/plan/profile`` info)."""
    with LogReader(path) as r:
        prof = next(r.messages([topics.PLAN_PROFILE])).message
    return yaml.safe_load(prof.info_yaml)


def _yaw(theta: float) -> np.ndarray:
    """(3, 3) rotation by ``theta`` (rad) about z."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

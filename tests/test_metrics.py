"""Trajectory metrics against evo, feature-track statistics, and bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vsplam.datasets.exporters import export_tum
from vsplam.datasets.importers.tum import read_tum_trajectory
from vsplam.datasets.metrics import MetricsError, associate, ate, rpe, umeyama
from vsplam.datasets.poses import Sim3, make_transform
from vsplam.datasets.trackstats import track_stats
from vsplam.datasets.trajectory import Trajectory


def _traj(n: int, seed: int, t0: int = 1_000_000_000, dt: int = 33_333_333) -> Trajectory:
    rng = np.random.default_rng(seed)
    s = np.arange(n) / n
    R = Rotation.from_euler("zyx", np.c_[2 * s, 0.3 * np.sin(6 * s), 0.1 * s]).as_matrix()
    p = np.c_[3 * np.cos(2 * s), 2 * np.sin(3 * s), 0.3 * s] + rng.normal(0, 0.01, (n, 3))
    return Trajectory(t0 + np.arange(n) * dt, make_transform(R, p))


def _noisy(gt: Trajectory, seed: int, S: Sim3, dt_offset: int = 0) -> Trajectory:
    rng = np.random.default_rng(seed)
    T = gt.T_world_cam.copy()
    T[:, :3, 3] += rng.normal(0, 0.02, (len(gt), 3))
    T[:, :3, :3] = (
        Rotation.from_rotvec(rng.normal(0, 0.01, (len(gt), 3))).as_matrix() @ T[:, :3, :3]
    )
    T = S.apply_to_poses(T)
    return Trajectory(gt.t_ns + dt_offset, T)


CASES = {
    "plain": (Sim3.identity(), 0),
    "scaled": (
        Sim3(
            3.7,
            Rotation.from_euler("xyz", [0.3, -0.2, 1.0]).as_matrix(),
            np.array([1.0, -2.0, 0.5]),
        ),
        0,
    ),
    "needs association": (Sim3(0.5, np.eye(3), np.zeros(3)), 4_000_000),  # 4 ms clock offset
}


@pytest.mark.parametrize("case", list(CASES))
def test_ate_and_rpe_equal_evo(case: str, tmp_path: Path) -> None:
    from evo.core import metrics, sync
    from evo.tools import file_interface

    S, offset = CASES[case]
    gt = _traj(300, 0)
    est = _noisy(gt, 1, S, offset)
    export_tum(gt, tmp_path / "gt.txt")
    export_tum(est, tmp_path / "est.txt")
    ref = file_interface.read_tum_trajectory_file(str(tmp_path / "gt.txt"))
    e = file_interface.read_tum_trajectory_file(str(tmp_path / "est.txt"))
    ref, e = sync.associate_trajectories(ref, e, max_diff=0.01)
    e.align(ref, correct_scale=True)
    # Both sides read the same files (TUM text keeps 9 decimals).
    gt, est = read_tum_trajectory(tmp_path / "gt.txt"), read_tum_trajectory(tmp_path / "est.txt")
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, e))
    ours = ate(est, gt, "sim3")
    assert ours.rmse == pytest.approx(ape.get_statistic(metrics.StatisticsType.rmse), rel=1e-9)
    assert ours.median == pytest.approx(ape.get_statistic(metrics.StatisticsType.median), rel=1e-9)
    assert ours.max == pytest.approx(ape.get_statistic(metrics.StatisticsType.max), rel=1e-9)
    for relation, ours_value in (
        (metrics.PoseRelation.translation_part, "trans_rmse"),
        (metrics.PoseRelation.rotation_angle_deg, "rot_rmse_deg"),
    ):
        r = metrics.RPE(
            relation, delta=5, delta_unit=metrics.Unit.frames, all_pairs=True
        )  # every start frame, like ours
        r.process_data((ref, e))
        assert getattr(rpe(est, gt, 5, "frames", "sim3"), ours_value) == pytest.approx(
            r.get_statistic(metrics.StatisticsType.rmse), rel=1e-9
        )


def test_umeyama_recovers_a_similarity() -> None:
    rng = np.random.default_rng(2)
    P = rng.normal(size=(50, 3))
    S = Sim3(
        2.5, Rotation.from_euler("xyz", [0.1, 0.7, -0.4]).as_matrix(), np.array([1.0, 2.0, 3.0])
    )
    est = umeyama(P, S.apply(P))
    assert est.s == pytest.approx(2.5) and np.allclose(est.R, S.R) and np.allclose(est.t, S.t)


def test_bad_inputs_say_what_is_wrong() -> None:
    gt = _traj(50, 0)
    later = Trajectory(gt.t_ns + 10**12, gt.T_world_cam)
    with pytest.raises(MetricsError, match="only 0 poses associate"):
        ate(later, gt)
    with pytest.raises(MetricsError, match="at least 3"):
        umeyama(np.zeros((2, 3)), np.zeros((2, 3)))
    line = np.c_[np.linspace(0, 1, 10), np.zeros(10), np.zeros(10)]
    with pytest.raises(MetricsError, match="collinear"):
        umeyama(line, line)
    # ... but the ATE of a straight drive is well defined (the free rotation about the line
    # moves no residual): an exact similarity of it has none, a lateral offset pattern keeps
    # its size whichever way it points
    t = np.arange(10) * 10**8
    eye = np.tile(np.eye(4), (10, 1, 1))
    gt_line = eye.copy()
    gt_line[:, :3, 3] = line
    est = eye.copy()
    est[:, :3, 3] = 0.5 * line[:, [1, 0, 2]] + [1.0, 2.0, 3.0]
    assert ate(Trajectory(t, est), Trajectory(t, gt_line)).rmse < 1e-12
    wiggle = 0.01 * np.r_[1, -1].repeat(5)
    rmse = []
    for ang in (0.0, 1.0):
        est = eye.copy()
        est[:, :3, 3] = line + wiggle[:, None] * [0.0, np.cos(ang), np.sin(ang)]
        rmse.append(ate(Trajectory(t, est), Trajectory(t, gt_line)).rmse)
    assert rmse[0] == pytest.approx(rmse[1], rel=1e-9) and 0 < rmse[0] <= 0.01
    # a reference that does not move gives no alignment (and no zero ATE)
    with pytest.raises(MetricsError, match="reference positions do not move"):
        umeyama(line, np.tile([1.0, 2.0, 3.0], (10, 1)), allow_collinear=True)
    still = np.zeros((10, 3))
    with pytest.raises(MetricsError, match="do not move"):
        umeyama(still, line)
    with pytest.raises(MetricsError, match="unknown alignment"):
        ate(gt, gt, "affine")


def test_association_is_one_to_one_within_tolerance() -> None:
    i, j = associate(np.array([0, 5, 11, 30]), np.array([1, 10, 20]), max_dt_ns=2)
    assert i.tolist() == [0, 2] and j.tolist() == [0, 1]


def test_q1_q2_q3_on_a_toy_run() -> None:
    # Point 7 is found in frames 0, 1, 2 moving 3 px per frame; point 9 in frames 1 and 2.
    ids = [np.array([7]), np.array([7, 9]), np.array([9, 7])]
    uv = [
        np.array([[0.0, 0.0]]),
        np.array([[3.0, 0.0], [10.0, 10.0]]),
        np.array([[10.0, 14.0], [6.0, 0.0]]),
    ]
    st = track_stats(
        np.array([1, 2, 2]), np.array([2, 4, 2]), np.array([True, True, True]), ids, uv
    )
    assert st.q1 == pytest.approx((0.5 + 0.5 + 1.0) / 3)
    assert st.q2 == pytest.approx((3 + 2) / 2)
    assert st.q3 == pytest.approx((6.0 + 4.0) / 2)

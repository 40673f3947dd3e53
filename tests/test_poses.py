"""Pose conventions: quaternion orders, inversion, interpolation, Sim(3)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from vsplam.datasets import poses
from vsplam.datasets.trajectory import Trajectory


def random_T(rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    R = Rotation.random(n or 1, random_state=rng.integers(1 << 31)).as_matrix()
    T = poses.make_transform(R, rng.normal(size=(n or 1, 3)))
    return T if n else T[0]


def test_quaternion_orders_are_explicit() -> None:
    # 90 degrees about z: x, y, z, w = 0, 0, sin(45), cos(45)
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    q = poses.quat_xyzw_from_matrix(R)
    np.testing.assert_allclose(q, [0, 0, np.sqrt(0.5), np.sqrt(0.5)], atol=1e-12)
    np.testing.assert_allclose(
        poses.quat_wxyz_from_xyzw(q), [np.sqrt(0.5), 0, 0, np.sqrt(0.5)], atol=1e-12
    )
    np.testing.assert_allclose(poses.quat_xyzw_from_wxyz(poses.quat_wxyz_from_xyzw(q)), q)
    np.testing.assert_allclose(poses.matrix_from_quat_xyzw(q), R, atol=1e-12)


def test_quaternion_sign_is_canonical() -> None:
    rng = np.random.default_rng(1)
    q = poses.quat_xyzw_from_matrix(Rotation.random(100, random_state=2).as_matrix())
    assert np.all(q[:, 3] >= 0)
    assert rng is not None


def test_bad_quaternion_is_rejected() -> None:
    with pytest.raises(ValueError, match="norm"):
        poses.matrix_from_quat_xyzw(np.zeros(4))


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_invert_and_transform_points(seed: int) -> None:
    rng = np.random.default_rng(seed)
    T = random_T(rng)
    p = rng.normal(size=(5, 3))
    np.testing.assert_allclose(poses.invert_transform(T) @ T, np.eye(4), atol=1e-12)
    back = poses.transform_points(poses.invert_transform(T), poses.transform_points(T, p))
    np.testing.assert_allclose(back, p, atol=1e-12)
    xyz, q = poses.xyz_quat_xyzw_from_transform(T)
    np.testing.assert_allclose(poses.transform_from_xyz_quat_xyzw(xyz, q), T, atol=1e-12)


def test_check_transform_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="shape"):
        poses.check_transform(np.eye(3))
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(ValueError, match="orthonormal"):
        poses.check_transform(bad)
    bad = np.eye(4)
    bad[3, 0] = 1.0
    with pytest.raises(ValueError, match="last row"):
        poses.check_transform(bad)


def test_interpolation_is_exact_on_a_constant_twist() -> None:
    # A screw motion: rotation about z at 0.5 rad/s, translation 1 m/s along x.
    t_ns = np.arange(0, 11) * 100_000_000
    s = t_ns * 1e-9
    R = Rotation.from_rotvec(np.c_[np.zeros_like(s), np.zeros_like(s), 0.5 * s]).as_matrix()
    T = poses.make_transform(R, np.c_[s, np.zeros_like(s), np.zeros_like(s)])
    q_ns = np.array([-5, 0, 150_000_000, 555_000_000, 1_000_000_000, 1_000_000_001])
    Tq, inside = poses.interpolate_poses(q_ns, t_ns, T)
    np.testing.assert_array_equal(inside, [1, 2, 3, 4])  # outside samples are dropped
    sq = q_ns[inside] * 1e-9
    np.testing.assert_allclose(Tq[:, 0, 3], sq, atol=1e-12)
    expect = Rotation.from_rotvec(np.c_[0 * sq, 0 * sq, 0.5 * sq]).as_matrix()
    np.testing.assert_allclose(Tq[:, :3, :3], expect, atol=1e-12)


def test_sim3_apply_inverse_compose() -> None:
    rng = np.random.default_rng(3)
    a = poses.Sim3(2.5, Rotation.random(random_state=4).as_matrix(), rng.normal(size=3))
    b = poses.Sim3(0.3, Rotation.random(random_state=5).as_matrix(), rng.normal(size=3))
    p = rng.normal(size=(7, 3))
    np.testing.assert_allclose(a.inverse().apply(a.apply(p)), p, atol=1e-12)
    np.testing.assert_allclose(a.compose(b).apply(p), a.apply(b.apply(p)), atol=1e-12)
    np.testing.assert_allclose(
        (a.matrix() @ np.c_[p, np.ones(7)].T).T[:, :3], a.apply(p), atol=1e-12
    )
    T = random_T(rng, 3)
    moved = a.apply_to_poses(T)
    np.testing.assert_allclose(moved[:, :3, 3], a.apply(T[:, :3, 3]), atol=1e-12)
    np.testing.assert_allclose(moved[:, :3, :3], a.R @ T[:, :3, :3], atol=1e-12)


def test_trajectory_requires_increasing_times() -> None:
    T = np.tile(np.eye(4), (3, 1, 1))
    with pytest.raises(ValueError, match="increasing"):
        Trajectory(np.array([0, 2, 1]), T)
    traj = Trajectory(np.array([0, 1, 2]), T)
    assert traj.path_length() == 0.0
    assert not traj.t_ns.flags.writeable

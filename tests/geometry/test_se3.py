import math

import numpy as np
import pytest

from tritool.geometry import se3


def test_quaternion_orders_for_90deg_yaw():
    # 90 degrees about +z: w = cos(45°), z = sin(45°). Rotates +x onto +y.
    c = math.sqrt(0.5)
    R_expected = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    np.testing.assert_allclose(se3.quat_wxyz_to_R([c, 0, 0, c]), R_expected, atol=1e-12)
    np.testing.assert_allclose(se3.quat_xyzw_to_R([0, 0, c, c]), R_expected, atol=1e-12)
    # Reading a w,x,y,z quaternion as x,y,z,w gives a different rotation (the bug this order naming prevents).
    assert not np.allclose(se3.quat_xyzw_to_R([c, 0, 0, c]), R_expected)


def test_quaternion_about_x_and_round_trip():
    # 180 degrees about +x: (w,x,y,z) = (0,1,0,0): y -> -y, z -> -z.
    np.testing.assert_allclose(se3.quat_wxyz_to_R([0, 1, 0, 0]), np.diag([1.0, -1, -1]), atol=1e-12)
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q = q if q[0] >= 0 else -q
        np.testing.assert_allclose(se3.R_to_quat_wxyz(se3.quat_wxyz_to_R(q)), q, atol=1e-10)
        np.testing.assert_allclose(se3.R_to_quat_xyzw(se3.quat_wxyz_to_R(q)), [q[1], q[2], q[3], q[0]], atol=1e-10)


def test_transform_compose_invert_hand_case():
    # Camera 2 m ahead of ego and yawed 90° left: its x axis is ego +y.
    T_ego_cam = se3.make_T(se3.quat_wxyz_to_R([math.sqrt(0.5), 0, 0, math.sqrt(0.5)]), [2.0, 0, 1.0])
    p_cam = np.array([1.0, 0.0, 0.0])
    np.testing.assert_allclose(se3.transform_points(T_ego_cam, p_cam), [2.0, 1.0, 1.0], atol=1e-12)
    T_cam_ego = se3.invert_T(T_ego_cam)
    np.testing.assert_allclose(se3.transform_points(T_cam_ego, np.array([2.0, 1.0, 1.0])), p_cam, atol=1e-12)
    np.testing.assert_allclose(T_cam_ego @ T_ego_cam, np.eye(4), atol=1e-12)


def test_rigidity_checks():
    assert se3.is_rigid(np.eye(4))
    bad = np.eye(4)
    bad[0, 0] = 2
    assert not se3.is_rigid(bad)
    nan = np.eye(4)
    nan[0, 3] = np.nan
    assert not se3.is_rigid(nan)
    with pytest.raises(ValueError):
        se3.quat_wxyz_to_R([0, 0, 0, 0])


def test_rotation_error_hand_cases():
    yaw90 = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    assert se3.rotation_error(yaw90) == 0.0
    # a mirror is orthonormal but has det -1: error |det - 1| = 2
    assert se3.rotation_error(np.diag([1.0, 1, -1])) == pytest.approx(2.0)
    # 1.1 I: R^T R - I = 0.21 on the diagonal, det - 1 = 0.331
    assert se3.rotation_error(1.1 * np.eye(3)) == pytest.approx(0.331)
    skew = np.eye(3)
    skew[0, 1] = 0.01  # R^T R - I: 0.01 off the diagonal, 1e-4 at (1, 1); det stays 1
    batch = se3.rotation_error(np.stack([yaw90, np.diag([1.0, 1, -1]), skew]))
    assert batch.shape == (3,) and batch == pytest.approx([0.0, 2.0, 0.01])


def test_interpolation_halfway_yaw():
    T0 = np.eye(4)
    T1 = se3.make_T(se3.quat_wxyz_to_R([math.sqrt(0.5), 0, 0, math.sqrt(0.5)]), [10, 0, 0])
    T = se3.interpolate_T(T0, T1, 0.5)
    assert se3.yaw_of(T) == pytest.approx(math.pi / 4)
    np.testing.assert_allclose(T[:3, 3], [5, 0, 0])


def test_transform_from_quaternion_and_translation_hand_case():
    """T built in one go from a quaternion (either order, any scale: normalised) and a translation: 90 deg
    yaw, origin at (1, 2, 3). The child's x axis is the parent's +y, so child (1, 0, 0) is parent (1, 3, 3)."""
    c = math.sqrt(0.5)
    T_expected = np.array([[0, -1, 0, 1], [1, 0, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1.0]])
    np.testing.assert_allclose(se3.T_from_quat_wxyz([c, 0, 0, c], [1, 2, 3]), T_expected, atol=1e-12)
    np.testing.assert_allclose(se3.T_from_quat_xyzw([0, 0, c, c], (1, 2, 3)), T_expected, atol=1e-12)
    np.testing.assert_allclose(se3.T_from_quat_wxyz(np.array([3.0, 0, 0, 3.0]), np.array([1.0, 2, 3])), T_expected,
                               atol=1e-12)
    np.testing.assert_allclose(se3.T_from_quat_wxyz([c, 0, 0, c], [1, 2, 3]) @ [1, 0, 0, 1], [1, 3, 3, 1],
                               atol=1e-12)
    with pytest.raises(ValueError, match="not a finite non-zero quaternion"):
        se3.T_from_quat_xyzw([0, 0, float("nan"), 1], [0, 0, 0])
    with pytest.raises(ValueError):
        se3.T_from_quat_wxyz([1, 0, 0, 0], [1, 2])  # a translation needs three numbers


def _Rz(a):
    return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1.0]])


def test_slerp_hand_cases():
    """Identity -> 90 deg about +z: halfway is 45 deg (w, z) = (cos 22.5, sin 22.5), a quarter 22.5 deg; the
    same with q1 given as -q1 (one rotation: the short way round, not 270 deg); endpoints exact."""
    ident, yaw90 = [1.0, 0, 0, 0], [math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)]
    np.testing.assert_allclose(se3.quat_slerp_wxyz(ident, yaw90, 0.5), [math.cos(math.pi / 8), 0, 0, math.sin(math.pi / 8)],
                               atol=1e-15)
    np.testing.assert_allclose(se3.quat_slerp_wxyz(ident, yaw90, 0.25),
                               [math.cos(math.pi / 16), 0, 0, math.sin(math.pi / 16)], atol=1e-15)
    np.testing.assert_allclose(se3.quat_slerp_wxyz(ident, [-v for v in yaw90], 0.5),
                               [math.cos(math.pi / 8), 0, 0, math.sin(math.pi / 8)], atol=1e-15)
    np.testing.assert_allclose(se3.quat_slerp_wxyz(ident, yaw90, 0.0), ident, atol=1e-15)
    np.testing.assert_allclose(se3.quat_slerp_wxyz(ident, yaw90, 1.0), yaw90, atol=1e-15)
    # 0.06 rad about +x (a 10 Hz step of a turning car), a fifth of the way: 0.012 rad, exact in float64
    # (a normalised lerp below some cut-off angle is off by ~5e-7 here)
    q = se3.quat_slerp_wxyz(ident, [math.cos(0.03), math.sin(0.03), 0, 0], 0.2)
    np.testing.assert_allclose(q, [math.cos(0.006), math.sin(0.006), 0, 0], rtol=0, atol=1e-15)
    q = se3.quat_slerp_wxyz(ident, [math.cos(1e-10), 0, math.sin(1e-10), 0], 0.5)  # tinier than the cut-off
    np.testing.assert_allclose(q, [1.0, 0, 5e-11, 0], rtol=0, atol=1e-20)


def test_interpolate_T_hand_cases():
    """From a pose anywhere in the world to 1 m forward, 0.2 m left, 0.3 rad left of it: halfway is 0.5 m
    forward, 0.1 m left, 0.15 rad left of the first pose (slerp + linear are left-invariant); across the
    +-pi yaw wrap (3.0 -> -3.0 rad) the short way passes through pi, not through 0."""
    T0 = se3.make_T(_Rz(1.1), [30.0, -12.0, 0.7])
    T1 = T0 @ se3.make_T(_Rz(0.3), [1.0, 0.2, 0.0])
    np.testing.assert_allclose(se3.interpolate_T(T0, T1, 0.5), T0 @ se3.make_T(_Rz(0.15), [0.5, 0.1, 0.0]),
                               rtol=0, atol=1e-13)
    np.testing.assert_allclose(se3.interpolate_T(T0, T1, 0.0), T0, rtol=0, atol=1e-13)
    np.testing.assert_allclose(se3.interpolate_T(T0, T1, 1.0), T1, rtol=0, atol=1e-13)
    mid = se3.interpolate_T(se3.make_T(_Rz(3.0), [0, 0, 0]), se3.make_T(_Rz(-3.0), [2.0, 0, 0]), 0.5)
    assert abs(se3.yaw_of(mid)) == pytest.approx(math.pi, abs=1e-12)
    np.testing.assert_allclose(mid[:3, 3], [1.0, 0, 0], atol=1e-15)
    assert mid.dtype == np.float64


def test_batched_rotations_match_one_at_a_time():
    """R_to_quat_wxyz, quat_wxyz_to_R, quat_slerp_wxyz and interpolate_T take batches (..., 3, 3) / (..., 4) /
    (..., 4, 4) through vectorised code and single ones through scalar code: both give the same numbers,
    including Shepperd's other branches (180 deg turns about x, y, z) and the -q short-way flip."""
    rng = np.random.default_rng(1)
    q = rng.normal(size=(200, 4))
    R = np.stack([se3.quat_wxyz_to_R(v) for v in q] + [np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]),
                                                       np.diag([-1.0, -1, 1])])
    quats = se3.R_to_quat_wxyz(R)
    assert quats.shape == (203, 4) and (quats[:, 0] >= 0).all()
    np.testing.assert_allclose(quats, np.stack([se3.R_to_quat_wxyz(r) for r in R]), rtol=0, atol=1e-15)
    np.testing.assert_allclose(quats[-3:], [[0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], atol=1e-15)
    np.testing.assert_allclose(se3.quat_wxyz_to_R(quats), R, rtol=0, atol=1e-14)
    alpha = rng.uniform(size=101)
    q0, q1 = quats[:101], -quats[101:202]
    np.testing.assert_allclose(se3.quat_slerp_wxyz(q0, q1, alpha),
                               np.stack([se3.quat_slerp_wxyz(a, b, t) for a, b, t in zip(q0, q1, alpha)]),
                               rtol=0, atol=1e-15)
    T0 = np.stack([se3.make_T(r, rng.normal(size=3)) for r in R[:101]])
    T1 = np.stack([se3.make_T(r, rng.normal(size=3)) for r in R[101:202]])
    batch = se3.interpolate_T(T0, T1, alpha)
    assert batch.shape == (101, 4, 4)
    np.testing.assert_allclose(batch, np.stack([se3.interpolate_T(a, b, t) for a, b, t in zip(T0, T1, alpha)]),
                               rtol=0, atol=1e-14)

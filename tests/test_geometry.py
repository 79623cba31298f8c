"""SE(2) algebra, SE(3) lifts, quaternions and gtsam conversions: properties and hand-derived cases."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial.transform import Rotation

from posenoise import geometry as g

coord = st.floats(-50.0, 50.0, allow_nan=False, allow_infinity=False)
angle = st.floats(-20.0, 20.0, allow_nan=False, allow_infinity=False)
pose = st.tuples(coord, coord, angle).map(np.array)
trajectory = st.integers(1, 40).flatmap(
    lambda n: st.tuples(
        arrays(np.float64, (n, 2), elements=coord), arrays(np.float64, (n,), elements=angle)
    ).map(lambda t: np.column_stack([t[0], t[1]]))
)


def assert_same_pose(a, b, atol=1e-9):
    a, b = np.asarray(a), np.asarray(b)
    np.testing.assert_allclose(a[..., :2], b[..., :2], atol=atol)
    np.testing.assert_allclose(g.wrap_angle(a[..., 2] - b[..., 2]), 0.0, atol=atol)


# ---- angle wrapping -------------------------------------------------------------------------


@given(st.floats(-1e4, 1e4, allow_nan=False))
def test_wrap_angle_range_and_equivalence(a):
    w = float(g.wrap_angle(a))
    assert -math.pi <= w < math.pi
    assert math.isclose(math.cos(w), math.cos(a), abs_tol=1e-9)
    assert math.isclose(math.sin(w), math.sin(a), abs_tol=1e-9)
    assert float(g.wrap_angle(w)) == pytest.approx(w, abs=1e-12)


def test_wrap_angle_exact_cases():
    # Half-open [-pi, pi): +pi maps to -pi, -pi stays; 3pi/2 is -pi/2; 2pi k is 0.
    assert float(g.wrap_angle(math.pi)) == -math.pi
    assert float(g.wrap_angle(-math.pi)) == -math.pi
    assert float(g.wrap_angle(1.5 * math.pi)) == pytest.approx(-0.5 * math.pi)
    assert float(g.wrap_angle(-4 * math.pi)) == pytest.approx(0.0, abs=1e-15)
    assert g.wrap_angle(np.zeros((2, 3))).shape == (2, 3)


# ---- SE(2) group --------------------------------------------------------------------------


@given(pose)
def test_compose_with_inverse_is_identity(p):
    assert_same_pose(g.compose(p, g.inverse(p)), np.zeros(3), atol=1e-9)
    assert_same_pose(g.compose(g.inverse(p), p), np.zeros(3), atol=1e-9)
    assert_same_pose(g.inverse(g.inverse(p)), p)


@given(pose, pose, pose)
def test_compose_is_associative(a, b, c):
    assert_same_pose(g.compose(g.compose(a, b), c), g.compose(a, g.compose(b, c)), atol=1e-8)


@given(pose, pose)
def test_between_is_inverse_compose(a, b):
    d = g.between(a, b)
    assert_same_pose(d, g.compose(g.inverse(a), b), atol=1e-8)
    assert_same_pose(g.compose(a, d), b, atol=1e-8)


@given(trajectory)
def test_between_then_integrate_returns_the_trajectory(poses):
    d = g.deltas(poses)
    assert d.shape == (poses.shape[0] - 1, 3)
    back = g.integrate(d, start=poses[0])
    assert back.shape == poses.shape
    assert_same_pose(back, poses, atol=1e-8)


def test_habitat_actions_hand_derived():
    # move_forward is the local delta (0, -s, 0): at yaw 0 the agent moves along -z.
    fwd = np.array([0.0, -0.1, 0.0])
    assert_same_pose(g.compose(np.zeros(3), fwd), [0.0, -0.1, 0.0])
    # turn_left by 90 deg (yaw +pi/2) then forward: the agent faces -x (its left).
    left = g.compose(np.zeros(3), [0.0, 0.0, math.pi / 2])
    assert_same_pose(g.compose(left, fwd), [-0.1, 0.0, math.pi / 2])
    # turn_right: faces +x.
    assert_same_pose(g.compose([0.0, 0.0, -math.pi / 2], fwd), [0.1, 0.0, -math.pi / 2])
    # Four left turns of 90 deg and a forward step each trace a square back to the start.
    square = g.integrate(np.tile([[0.0, -1.0, math.pi / 2]], (4, 1)))
    assert_same_pose(square[-1], [0.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(square[1], [0.0, -1.0, math.pi / 2], atol=1e-12)
    np.testing.assert_allclose(square[2], [-1.0, -1.0, -math.pi], atol=1e-12)
    # R(yaw) on (x, z) is [[cos, sin], [-sin, cos]].
    np.testing.assert_allclose(g.rotation_2d(math.pi / 2), [[0.0, 1.0], [-1.0, 0.0]], atol=1e-15)


def test_batched_broadcasting():
    a = np.random.default_rng(0).normal(size=(5, 1, 3))
    b = np.random.default_rng(1).normal(size=(1, 4, 3))
    out = g.compose(a, b)
    assert out.shape == (5, 4, 3)
    assert_same_pose(out[2, 3], g.compose(a[2, 0], b[0, 3]))


@pytest.mark.parametrize("bad", [np.zeros(2), np.zeros((4, 4)), 1.0])
def test_se2_shape_errors(bad):
    with pytest.raises(g.GeometryError, match=r"\(\*, 3\)"):
        g.compose(bad, np.zeros(3))


def test_integrate_and_deltas_shape_errors():
    with pytest.raises(g.GeometryError, match="start must be one pose"):
        g.integrate(np.zeros((3, 3)), start=np.zeros((2, 3)))
    with pytest.raises(g.GeometryError, match=r"\(N, 3\)"):
        g.deltas(np.zeros((2, 2, 3)))
    assert g.integrate(np.zeros((0, 3)), start=[1.0, 2.0, 0.5]).tolist() == [[1.0, 2.0, 0.5]]


# ---- SE(3) lift and projection ------------------------------------------------------------


@given(pose, st.floats(-3.0, 3.0))
def test_se2_se3_round_trip(p, h):
    T = g.se2_to_se3(p, height_m=h)
    R = T[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    assert T[1, 3] == pytest.approx(h)
    assert_same_pose(g.se3_to_se2(T), p)


@given(pose, pose)
def test_se3_lift_is_a_homomorphism(a, b):
    lhs = g.se2_to_se3(g.compose(a, b))
    rhs = g.se2_to_se3(a) @ g.se2_to_se3(b)
    np.testing.assert_allclose(lhs, rhs, atol=1e-8)


TUM_AXES = dict(world_up="+z", world_forward="+x", body_up="-y", body_forward="+z")


@given(pose, st.floats(0.0, 2.0))
def test_se2_se3_round_trip_other_conventions(p, h):
    T = g.se2_to_se3(p, height_m=h, **TUM_AXES)
    assert T[2, 3] == pytest.approx(h)  # height along the world's +z
    assert_same_pose(g.se3_to_se2(T, **TUM_AXES), p)


def test_axis_conventions_hand_derived():
    # Yaw 0 in a ROS/TUM world faces +x; the camera's optical axis (+z) points there and its
    # image "down" (+y) points to the world's -z.
    T = g.se2_to_se3(np.zeros(3), height_m=1.5, **TUM_AXES)
    np.testing.assert_allclose(T[:3, :3] @ [0, 0, 1], [1, 0, 0], atol=1e-15)
    np.testing.assert_allclose(T[:3, :3] @ [0, 1, 0], [0, 0, -1], atol=1e-15)
    np.testing.assert_allclose(T[:3, 3], [0, 0, 1.5])
    # A left turn of 90 deg faces the world's +y (left of +x when z is up).
    T = g.se2_to_se3([0.0, 0.0, math.pi / 2], **TUM_AXES)
    np.testing.assert_allclose(T[:3, :3] @ [0, 0, 1], [0, 1, 0], atol=1e-15)


def test_projection_drops_roll_and_pitch():
    # Pitch the Habitat camera down by 20 deg (about its x axis) after a yaw of 0.7 rad.
    pitch = Rotation.from_euler("x", -20, degrees=True).as_matrix()
    T = g.se3(g.rotation_y(0.7) @ pitch, [1.0, 1.25, -2.0])
    np.testing.assert_allclose(g.se3_to_se2(T), [1.0, -2.0, 0.7], atol=1e-12)
    with pytest.raises(g.GeometryError, match="vertical"):
        g.se3_to_se2(g.se3(Rotation.from_euler("x", 90, degrees=True).as_matrix(), np.zeros(3)))


def test_axis_errors():
    with pytest.raises(g.GeometryError, match="perpendicular"):
        g.se2_to_se3(np.zeros(3), world_up="+z", world_forward="-z")
    with pytest.raises(g.GeometryError, match="axis must be one of"):
        g.se2_to_se3(np.zeros(3), body_up="up")


def test_se3_inverse_and_relative():
    rng = np.random.default_rng(3)
    T = g.se3(Rotation.random(6, random_state=4).as_matrix(), rng.normal(size=(6, 3)))
    np.testing.assert_allclose(g.se3_inverse(T) @ T, np.broadcast_to(np.eye(4), T.shape), atol=1e-12)
    np.testing.assert_allclose(g.relative_se3(T[:-1], T[1:]), np.linalg.inv(T[:-1]) @ T[1:], atol=1e-12)


# ---- quaternions --------------------------------------------------------------------------


def test_quaternions_against_scipy():
    rots = Rotation.random(500, random_state=7)
    q_xyzw = rots.as_quat()  # scipy: scalar last
    R = g.quat_to_rotation(q_xyzw, order="xyzw")
    np.testing.assert_allclose(R, rots.as_matrix(), atol=1e-12)
    q_back = g.rotation_to_quat(R, order="xyzw")
    canonical = np.where(q_xyzw[:, 3:] < 0, -q_xyzw, q_xyzw)
    np.testing.assert_allclose(q_back, canonical, atol=1e-12)
    q_wxyz = g.rotation_to_quat(R)
    np.testing.assert_allclose(q_wxyz, np.roll(canonical, 1, axis=1), atol=1e-12)


@pytest.mark.parametrize("axis", ["x", "y", "z"])
def test_quaternion_near_180_degrees(axis):
    # 180 deg about each axis: w = 0, the trace branch would divide by ~0; Shepperd picks x/y/z.
    for deg in (180.0, 179.999, -179.999):
        R = Rotation.from_euler(axis, deg, degrees=True).as_matrix()
        q = g.rotation_to_quat(R)
        np.testing.assert_allclose(g.quat_to_rotation(q), R, atol=1e-12)
        assert q[0] >= 0


def test_quaternion_hand_derived_and_errors():
    # 90 deg about +z: q = (cos 45, 0, 0, sin 45) in wxyz, R maps x -> y.
    s = math.sqrt(0.5)
    R = g.quat_to_rotation([s, 0.0, 0.0, s])
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(g.quat_to_rotation([2.0, 0, 0, 0]), np.eye(3))  # normalised
    with pytest.raises(g.GeometryError, match="non-zero"):
        g.quat_to_rotation([0.0, 0, 0, 0])
    with pytest.raises(g.GeometryError, match="order"):
        g.quat_to_rotation([1.0, 0, 0, 0], order="wxzy")
    with pytest.raises(g.GeometryError, match=r"\(\*, 4\)"):
        g.quat_to_rotation([1.0, 0, 0])


# ---- gtsam --------------------------------------------------------------------------------


@given(pose)
def test_gtsam_round_trip(p):
    back = g.from_gtsam_pose2(g.to_gtsam_pose2(p))
    assert_same_pose(back, p)


@given(pose, pose)
def test_gtsam_is_a_group_isomorphism(a, b):
    ga, gb = g.to_gtsam_pose2(a), g.to_gtsam_pose2(b)
    assert_same_pose(g.from_gtsam_pose2(ga.compose(gb)), g.compose(a, b), atol=1e-8)
    assert_same_pose(g.from_gtsam_pose2(ga.between(gb)), g.between(a, b), atol=1e-8)
    assert_same_pose(g.from_gtsam_pose2(ga.inverse()), g.inverse(a), atol=1e-8)


def test_gtsam_batched_and_se3_chain():
    poses = np.array([[0.0, 0.0, 0.0], [1.0, -2.0, 0.5], [3.0, 1.0, -2.0]])
    lst = g.to_gtsam_pose2(poses)
    assert isinstance(lst, list) and all(isinstance(p, gtsam.Pose2) for p in lst)
    assert_same_pose(g.from_gtsam_pose2(lst), poses)
    # SE(2) -> SE(3) -> SE(2) -> gtsam -> SE(2): every hop keeps the pose.
    chain = g.from_gtsam_pose2(g.to_gtsam_pose2(g.se3_to_se2(g.se2_to_se3(poses, height_m=1.25))))
    assert_same_pose(chain, poses)
    # Hand case: Habitat's forward (-z) is gtsam's +y.
    assert g.to_gtsam_pose2(np.array([0.0, -1.0, 0.0])).y() == 1.0


# ---- Trajectory record --------------------------------------------------------------------


def test_trajectory_record_checks_and_conversions():
    poses = np.array([[0.0, 0.0, 0.0], [0.0, -0.1, 0.0], [0.0, -0.1, 0.157]])
    traj = g.Trajectory.from_se2(np.arange(3.0), poses, height_m=1.25, name="tour")
    assert len(traj) == 3 and traj.name == "tour"
    np.testing.assert_allclose(traj.positions[:, 1], 1.25)
    assert_same_pose(traj.to_se2(), poses)
    sub = traj.subset([2, 0])
    np.testing.assert_array_equal(sub.timestamps, [2.0, 0.0])
    with pytest.raises(g.GeometryError, match="one per pose"):
        g.Trajectory(np.arange(2.0), traj.poses)
    with pytest.raises(g.GeometryError, match="finite"):
        g.Trajectory(np.array([0.0, np.nan, 2.0]), traj.poses)

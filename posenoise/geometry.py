"""Poses in Habitat's frame: SE(2) algebra, SE(3) lifts, quaternions, trajectories and their files.

Convention (Habitat's):
    world: x right, y up; at yaw 0 the agent looks along -z.
    SE(2) pose ``(x, z, yaw)``: position on the ground plane in metres, yaw in radians,
    counter-clockwise about +y (``turn_left`` increases yaw).
    ``R(yaw)`` acting on ``(x, z)`` vectors is ``[[cos, sin], [-sin, cos]]``: the x/z block of the
    rotation by ``yaw`` about +y. Moving forward by ``s`` is the local delta ``(0, -s, 0)``.
    ``between(T_world_t, T_world_tp1)`` (``T_world_t^-1 T_world_tp1``) is ``delta_t_tp1``: the
    motion from pose t to pose t+1 expressed in frame t. ``integrate`` composes such deltas.

All functions are batched over leading axes (``(*, 3)`` for SE(2), ``(*, 4, 4)`` for SE(3),
``(*, 4)`` for quaternions) and return new float64 arrays. Angles are radians everywhere.

Files: TUM (``timestamp tx ty tz qx qy qz qw``) and KITTI (12 values, the 3x4 row-major
``[R | t]``) as the TUM RGB-D tools and evo define them, and EuRoC MAV ground-truth CSVs
(``timestamp [ns], p_RS_R_x y z, q_RS_w x y z, ...``; Burri et al., IJRR 2016) as evo's
``read_euroc_csv_trajectory`` reads them (read only); malformed lines raise
:class:`TrajectoryFileError` naming the file and the line.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Iterable, Sequence

import numpy as np

from posenoise._io import atomic_write_text
from posenoise.errors import PosenoiseError

if TYPE_CHECKING:  # gtsam is imported lazily: only the conversions need it.
    import gtsam

__all__ = [
    "CV_TO_HABITAT",
    "camera_motions",
    "lift_planar",
    "planar_motions",
    "chain",
    "GeometryError",
    "TrajectoryFileError",
    "wrap_angle",
    "rotation_2d",
    "compose",
    "inverse",
    "between",
    "integrate",
    "deltas",
    "rotation_y",
    "se2_to_se3",
    "se3_to_se2",
    "se3",
    "se3_inverse",
    "relative_se3",
    "quat_to_rotation",
    "rotation_to_quat",
    "to_gtsam_pose2",
    "from_gtsam_pose2",
    "Trajectory",
    "read_tum",
    "write_tum",
    "read_kitti",
    "write_kitti",
    "read_euroc",
    "TRAJECTORY_FORMATS",
    "read_trajectory",
]


class GeometryError(PosenoiseError, ValueError):
    """A pose, rotation or axis argument of the wrong shape or value."""


class TrajectoryFileError(PosenoiseError):
    """A trajectory file that cannot be read: missing, empty or with a malformed line."""


# --------------------------------------------------------------------------------------------
# Input checks
# --------------------------------------------------------------------------------------------


def _as_se2(poses: np.ndarray, name: str = "poses") -> np.ndarray:
    arr = np.asarray(poses, dtype=np.float64)
    if arr.ndim < 1 or arr.shape[-1] != 3:
        raise GeometryError(
            f"{name} must be SE(2) poses of shape (*, 3) as (x, z, yaw). Got shape {arr.shape}"
        )
    return arr


def _as_se3(poses: np.ndarray, name: str = "poses") -> np.ndarray:
    arr = np.asarray(poses, dtype=np.float64)
    if arr.ndim < 2 or arr.shape[-2:] != (4, 4):
        raise GeometryError(f"{name} must be SE(3) matrices of shape (*, 4, 4). Got shape {arr.shape}")
    return arr


def _as_rotation(rotations: np.ndarray, name: str = "rotations") -> np.ndarray:
    arr = np.asarray(rotations, dtype=np.float64)
    if arr.ndim < 2 or arr.shape[-2:] != (3, 3):
        raise GeometryError(f"{name} must be rotation matrices of shape (*, 3, 3). Got shape {arr.shape}")
    return arr


# --------------------------------------------------------------------------------------------
# SE(2) in the (x, z) ground plane
# --------------------------------------------------------------------------------------------


def wrap_angle(angle_rad: np.ndarray | float) -> np.ndarray:
    """Wrap angles to ``[-pi, pi)``.

    Args:
        angle_rad: angles of any shape, radians.

    Returns:
        float64 array of the same shape, ``angle - 2 pi k`` in ``[-pi, pi)``.

    Example:
        >>> float(wrap_angle(3 * np.pi / 2))
        -1.5707963267948966
    """
    a = np.asarray(angle_rad, dtype=np.float64)
    wrapped = np.mod(a + np.pi, 2.0 * np.pi) - np.pi
    # np.mod can round up to exactly 2 pi for tiny negative inputs; keep the half-open range.
    return np.where(wrapped >= np.pi, wrapped - 2.0 * np.pi, wrapped)


def rotation_2d(yaw_rad: np.ndarray | float) -> np.ndarray:
    """The rotation ``R(yaw)`` acting on ``(x, z)`` vectors: shape ``(*, 2, 2)``.

    ``R(yaw) = [[cos, sin], [-sin, cos]]`` (the x/z block of a rotation about +y), so the forward
    direction ``(0, -1)`` at yaw ``pi/2`` becomes ``(-1, 0)``: a left turn faces -x.
    """
    yaw = np.asarray(yaw_rad, dtype=np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([np.stack([c, s], axis=-1), np.stack([-s, c], axis=-1)], axis=-2)


def _rotate(yaw: np.ndarray, xz: np.ndarray) -> np.ndarray:
    """``R(yaw) @ xz`` for broadcastable ``yaw (*)`` and ``xz (*, 2)``."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c * xz[..., 0] + s * xz[..., 1], -s * xz[..., 0] + c * xz[..., 1]], axis=-1)


def compose(T_a_b: np.ndarray, T_b_c: np.ndarray) -> np.ndarray:
    """Compose SE(2) poses: ``T_a_c = T_a_b * T_b_c``, batched with broadcasting.

    Args:
        T_a_b: ``(*, 3)`` pose of frame b in frame a, ``(x, z, yaw)``.
        T_b_c: ``(*, 3)`` pose of frame c in frame b.

    Returns:
        ``(*, 3)`` pose of frame c in frame a; yaw wrapped to ``[-pi, pi)``.
    """
    a, b = _as_se2(T_a_b, "T_a_b"), _as_se2(T_b_c, "T_b_c")
    xz = a[..., :2] + _rotate(a[..., 2], b[..., :2])
    yaw = wrap_angle(a[..., 2] + b[..., 2])
    return np.concatenate([xz, yaw[..., None]], axis=-1)


def inverse(T_a_b: np.ndarray) -> np.ndarray:
    """Invert SE(2) poses: ``T_b_a = T_a_b^-1``, shape ``(*, 3)``."""
    a = _as_se2(T_a_b, "T_a_b")
    xz = -_rotate(-a[..., 2], a[..., :2])
    return np.concatenate([xz, wrap_angle(-a[..., 2])[..., None]], axis=-1)


def between(T_w_a: np.ndarray, T_w_b: np.ndarray) -> np.ndarray:
    """Relative pose ``T_a_b = T_w_a^-1 * T_w_b``: the motion from a to b expressed in frame a.

    With ``a = pose t`` and ``b = pose t+1`` this is ``delta_t_tp1``, the quantity VO predicts and
    the actuation noise perturbs. Shapes ``(*, 3)``, broadcast.
    """
    a, b = _as_se2(T_w_a, "T_w_a"), _as_se2(T_w_b, "T_w_b")
    xz = _rotate(-a[..., 2], b[..., :2] - a[..., :2])
    yaw = wrap_angle(b[..., 2] - a[..., 2])
    return np.concatenate([xz, yaw[..., None]], axis=-1)


def deltas(poses: np.ndarray) -> np.ndarray:
    """Consecutive deltas of a trajectory: ``(N, 3)`` poses -> ``(N - 1, 3)`` ``delta_t_tp1``."""
    p = _as_se2(poses)
    if p.ndim != 2:
        raise GeometryError(f"poses must be a trajectory of shape (N, 3). Got shape {p.shape}")
    return between(p[:-1], p[1:])


def integrate(delta_t_tp1: np.ndarray, *, start: np.ndarray | Sequence[float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """Integrate a sequence of deltas into a trajectory (dead reckoning).

    ``pose_0 = start`` and ``pose_(t+1) = pose_t * delta_t_tp1``; the inverse of :func:`deltas`.

    Args:
        delta_t_tp1: ``(N, 3)`` deltas, each in the frame of the pose before it.
        start: ``(3,)`` first pose ``(x, z, yaw)`` in the world frame.

    Returns:
        ``(N + 1, 3)`` world poses, yaw wrapped to ``[-pi, pi)``.
    """
    d = _as_se2(delta_t_tp1, "delta_t_tp1")
    if d.ndim != 2:
        raise GeometryError(f"delta_t_tp1 must have shape (N, 3). Got shape {d.shape}")
    s = _as_se2(start, "start")
    if s.shape != (3,):
        raise GeometryError(f"start must be one pose of shape (3,). Got shape {s.shape}")
    yaw = s[2] + np.concatenate([[0.0], np.cumsum(d[:, 2])])  # heading before each step, unwrapped
    steps_world = _rotate(yaw[:-1], d[:, :2])
    xz = s[:2] + np.concatenate([np.zeros((1, 2)), np.cumsum(steps_world, axis=0)])
    return np.concatenate([xz, wrap_angle(yaw)[:, None]], axis=-1)


# --------------------------------------------------------------------------------------------
# SE(3) and the lift from / projection to the ground plane
# --------------------------------------------------------------------------------------------


def rotation_y(yaw_rad: np.ndarray | float) -> np.ndarray:
    """Rotation by ``yaw`` about +y: ``(*, 3, 3)``, ``[[c, 0, s], [0, 1, 0], [-s, 0, c]]``."""
    yaw = np.asarray(yaw_rad, dtype=np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    zero, one = np.zeros_like(yaw), np.ones_like(yaw)
    rows = [np.stack([c, zero, s], -1), np.stack([zero, one, zero], -1), np.stack([-s, zero, c], -1)]
    return np.stack(rows, axis=-2)


def se3(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """Assemble ``(*, 4, 4)`` homogeneous matrices from ``(*, 3, 3)`` rotations and ``(*, 3)`` translations."""
    R = _as_rotation(rotation, "rotation")
    t = np.asarray(translation, dtype=np.float64)
    if t.shape[-1:] != (3,):
        raise GeometryError(f"translation must have shape (*, 3). Got shape {t.shape}")
    batch = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(batch + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def se3_inverse(T_a_b: np.ndarray) -> np.ndarray:
    """Invert rigid transforms ``(*, 4, 4)`` using the rotation's transpose."""
    T = _as_se3(T_a_b, "T_a_b")
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    return se3(Rt, -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3]))


def relative_se3(T_w_a: np.ndarray, T_w_b: np.ndarray) -> np.ndarray:
    """``T_a_b = T_w_a^-1 T_w_b`` for ``(*, 4, 4)`` rigid transforms (evo's ``relative_se3``)."""
    return se3_inverse(T_w_a) @ _as_se3(T_w_b, "T_w_b")


_AXES = {"x": 0, "y": 1, "z": 2}


def _axis(name: str) -> np.ndarray:
    key = name.strip().lower()
    sign = -1.0 if key.startswith("-") else 1.0
    key = key.lstrip("+-")
    if key not in _AXES:
        raise GeometryError(f"axis must be one of +x, -x, +y, -y, +z, -z. Got {name!r}")
    v = np.zeros(3)
    v[_AXES[key]] = sign
    return v


def _to_habitat(up: str, forward: str) -> np.ndarray:
    """Rotation mapping coordinates of a frame with the given up/forward axes to Habitat's.

    Habitat: up = +y, forward = -z, right = forward x up = +x. Rows: right, up, -forward.
    """
    u, f = _axis(up), _axis(forward)
    if abs(float(u @ f)) > 0.5:
        raise GeometryError(f"up axis {up!r} and forward axis {forward!r} must be perpendicular")
    return np.stack([np.cross(f, u), u, -f])


def se2_to_se3(
    poses: np.ndarray,
    *,
    height_m: float = 0.0,
    world_up: str = "+y",
    world_forward: str = "-z",
    body_up: str = "+y",
    body_forward: str = "-z",
) -> np.ndarray:
    """Lift ground-plane poses to 6-DoF: ``(*, 3)`` -> ``(*, 4, 4)`` ``T_world_body``.

    In Habitat's frame (the defaults) the pose ``(x, z, yaw)`` becomes the rotation by ``yaw``
    about +y and the translation ``(x, height_m, z)``. Other conventions are named by their axes:
    the world's up axis and the world direction that yaw 0 faces, and the body's up and forward
    axes (a TUM/ROS world has ``world_up="+z"``, ``world_forward="+x"``; a camera optical frame
    has ``body_up="-y"``, ``body_forward="+z"``).

    Args:
        poses: ``(*, 3)`` SE(2) poses ``(x, z, yaw)`` in Habitat's ground-plane coordinates.
        height_m: height of the body above the ground plane, metres (camera: 1.25 m in the
            embedded simulator).

    Returns:
        ``(*, 4, 4)`` float64 rigid transforms.
    """
    p = _as_se2(poses)
    C = _to_habitat(world_up, world_forward)  # world -> Habitat world
    B = _to_habitat(body_up, body_forward)  # body -> Habitat body
    R_h = rotation_y(p[..., 2])
    t_h = np.stack([p[..., 0], np.full(p.shape[:-1], float(height_m)), p[..., 1]], axis=-1)
    return se3(C.T @ R_h @ B, t_h @ C)  # t_h @ C == C.T @ t_h


def se3_to_se2(
    T_world_body: np.ndarray,
    *,
    world_up: str = "+y",
    world_forward: str = "-z",
    body_up: str = "+y",
    body_forward: str = "-z",
) -> np.ndarray:
    """Project 6-DoF poses to the ground plane: ``(*, 4, 4)`` -> ``(*, 3)`` ``(x, z, yaw)``.

    The position keeps its components in the ground plane (the height along ``world_up`` is
    dropped); the yaw is the heading of the body's forward axis projected onto the plane
    (roll and pitch are dropped). Axis arguments as in :func:`se2_to_se3`, which this inverts
    for poses without roll or pitch. A forward axis pointing straight up or down has no heading.
    """
    T = _as_se3(T_world_body, "T_world_body")
    C = _to_habitat(world_up, world_forward)
    B = _to_habitat(body_up, body_forward)
    R_h = C @ T[..., :3, :3] @ B.T
    t_h = T[..., :3, 3] @ C.T
    forward = -R_h[..., :, 2]  # Habitat body forward (-z) in Habitat world coordinates
    if np.any(np.hypot(forward[..., 0], forward[..., 2]) < 1e-9):
        raise GeometryError("a pose's forward axis is vertical: its heading on the ground plane is undefined")
    yaw = np.arctan2(-forward[..., 0], -forward[..., 2])
    return np.stack([t_h[..., 0], t_h[..., 2], yaw], axis=-1)


# --------------------------------------------------------------------------------------------
# Quaternions
# --------------------------------------------------------------------------------------------


def _quat_order(order: str) -> str:
    if order not in ("wxyz", "xyzw"):
        raise GeometryError(f"quaternion order must be 'wxyz' or 'xyzw'. Got {order!r}")
    return order


def quat_to_rotation(quat: np.ndarray, *, order: str = "wxyz") -> np.ndarray:
    """Unit quaternions to rotation matrices: ``(*, 4)`` -> ``(*, 3, 3)``.

    Convention: Hamilton product, active rotation; ``order`` says where w stands (evo uses wxyz,
    TUM files store xyzw). Inputs are normalised first (as evo does); a zero quaternion is an error.
    """
    q = np.asarray(quat, dtype=np.float64)
    if q.ndim < 1 or q.shape[-1] != 4:
        raise GeometryError(f"quat must have shape (*, 4). Got shape {q.shape}")
    if _quat_order(order) == "xyzw":
        q = np.roll(q, 1, axis=-1)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(~np.isfinite(norm)) or np.any(norm < 1e-12):
        raise GeometryError("quaternions must be finite and non-zero")
    w, x, y, z = np.moveaxis(q / norm, -1, 0)
    rows = [
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ]
    return np.stack(rows, axis=-2)


def rotation_to_quat(rotation: np.ndarray, *, order: str = "wxyz") -> np.ndarray:
    """Rotation matrices to unit quaternions: ``(*, 3, 3)`` -> ``(*, 4)``, with ``w >= 0``.

    Shepperd's method: the largest of ``(w, x, y, z)`` is taken from the diagonal, so the result
    is accurate for every rotation (also near 180 degrees).
    """
    R = _as_rotation(rotation, "rotation")
    _quat_order(order)
    m = R.reshape(-1, 3, 3)
    d0, d1, d2 = m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]
    trace = d0 + d1 + d2
    case = np.argmax(np.stack([trace, d0, d1, d2], axis=-1), axis=-1)
    q = np.empty((m.shape[0], 4))
    for k, sel in enumerate(case[None, :] == np.arange(4)[:, None]):
        if not sel.any():
            continue
        r = m[sel]
        if k == 0:
            w = 0.5 * np.sqrt(np.maximum(1.0 + r[:, 0, 0] + r[:, 1, 1] + r[:, 2, 2], 0.0))
            f = 0.25 / w
            q[sel] = np.stack([w, (r[:, 2, 1] - r[:, 1, 2]) * f, (r[:, 0, 2] - r[:, 2, 0]) * f,
                               (r[:, 1, 0] - r[:, 0, 1]) * f], -1)
        elif k == 1:
            x = 0.5 * np.sqrt(np.maximum(1.0 + r[:, 0, 0] - r[:, 1, 1] - r[:, 2, 2], 0.0))
            f = 0.25 / x
            q[sel] = np.stack([(r[:, 2, 1] - r[:, 1, 2]) * f, x, (r[:, 0, 1] + r[:, 1, 0]) * f,
                               (r[:, 0, 2] + r[:, 2, 0]) * f], -1)
        elif k == 2:
            y = 0.5 * np.sqrt(np.maximum(1.0 - r[:, 0, 0] + r[:, 1, 1] - r[:, 2, 2], 0.0))
            f = 0.25 / y
            q[sel] = np.stack([(r[:, 0, 2] - r[:, 2, 0]) * f, (r[:, 0, 1] + r[:, 1, 0]) * f, y,
                               (r[:, 1, 2] + r[:, 2, 1]) * f], -1)
        else:
            z = 0.5 * np.sqrt(np.maximum(1.0 - r[:, 0, 0] - r[:, 1, 1] + r[:, 2, 2], 0.0))
            f = 0.25 / z
            q[sel] = np.stack([(r[:, 1, 0] - r[:, 0, 1]) * f, (r[:, 0, 2] + r[:, 2, 0]) * f,
                               (r[:, 1, 2] + r[:, 2, 1]) * f, z], -1)
    q = np.where(q[:, :1] < 0.0, -q, q)
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    q = q.reshape(R.shape[:-2] + (4,))
    return np.roll(q, -1, axis=-1) if order == "xyzw" else q


# --------------------------------------------------------------------------------------------
# gtsam
# --------------------------------------------------------------------------------------------
#
# gtsam.Pose2(x, y, theta) rotates (x, y) by the standard [[c, -s], [s, c]]. Our R(yaw) on (x, z)
# is that rotation on (u, v) = (x, -z), so (x, z, yaw) <-> Pose2(x, -z, yaw) is a group
# isomorphism: compose, inverse and between commute with it, and yaw keeps its value and sign.


def to_gtsam_pose2(poses: np.ndarray) -> "gtsam.Pose2 | list[gtsam.Pose2]":
    """SE(2) pose(s) ``(x, z, yaw)`` -> ``gtsam.Pose2(x, -z, yaw)``; ``(3,)`` gives one, ``(N, 3)`` a list."""
    import gtsam

    p = _as_se2(poses)
    if p.ndim == 1:
        return gtsam.Pose2(float(p[0]), float(-p[1]), float(p[2]))
    if p.ndim != 2:
        raise GeometryError(f"poses must have shape (3,) or (N, 3). Got shape {p.shape}")
    return [gtsam.Pose2(float(x), float(-z), float(yaw)) for x, z, yaw in p]


def from_gtsam_pose2(pose2: "gtsam.Pose2 | Iterable[gtsam.Pose2]") -> np.ndarray:
    """``gtsam.Pose2`` (or an iterable of them) -> ``(3,)`` (or ``(N, 3)``) ``(x, z, yaw)``."""
    import gtsam

    if isinstance(pose2, gtsam.Pose2):
        return np.array([pose2.x(), -pose2.y(), pose2.theta()])
    return np.array([[p.x(), -p.y(), p.theta()] for p in pose2], dtype=np.float64).reshape(-1, 3)


# --------------------------------------------------------------------------------------------
# Trajectory record
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Timestamped 6-DoF poses.

    Attributes:
        timestamps: ``(N,)`` float64 seconds (KITTI files, which have none, get ``0, 1, ..., N-1``).
        poses: ``(N, 4, 4)`` float64 ``T_world_body``.
        name: a label for messages and plots (the file name when read from a file).
    """

    timestamps: np.ndarray
    poses: np.ndarray
    name: str = ""

    def __post_init__(self) -> None:
        stamps = np.asarray(self.timestamps, dtype=np.float64)
        poses = _as_se3(self.poses)
        if poses.ndim != 3:
            raise GeometryError(f"poses must have shape (N, 4, 4). Got shape {poses.shape}")
        if stamps.shape != (poses.shape[0],):
            raise GeometryError(
                f"timestamps must have shape ({poses.shape[0]},), one per pose. Got shape {stamps.shape}"
            )
        if not (np.all(np.isfinite(stamps)) and np.all(np.isfinite(poses))):
            raise GeometryError("timestamps and poses must be finite")
        object.__setattr__(self, "timestamps", stamps)
        object.__setattr__(self, "poses", poses)

    def __len__(self) -> int:
        return self.poses.shape[0]

    @property
    def positions(self) -> np.ndarray:
        """``(N, 3)`` translations, metres."""
        return self.poses[:, :3, 3]

    @property
    def rotations(self) -> np.ndarray:
        """``(N, 3, 3)`` rotation matrices."""
        return self.poses[:, :3, :3]

    def quats(self, *, order: str = "wxyz") -> np.ndarray:
        """``(N, 4)`` unit quaternions with ``w >= 0``."""
        return rotation_to_quat(self.rotations, order=order)

    def subset(self, indices: np.ndarray | Sequence[int]) -> "Trajectory":
        """The poses at ``indices`` (in that order), as a new trajectory."""
        idx = np.asarray(indices, dtype=np.intp)
        return Trajectory(self.timestamps[idx], self.poses[idx], self.name)

    @classmethod
    def from_xyz_quat(
        cls, timestamps: np.ndarray, xyz: np.ndarray, quat: np.ndarray, *, order: str = "wxyz", name: str = ""
    ) -> "Trajectory":
        """Build from ``(N,)`` stamps, ``(N, 3)`` positions and ``(N, 4)`` quaternions."""
        return cls(np.asarray(timestamps), se3(quat_to_rotation(quat, order=order), xyz), name)

    @classmethod
    def from_se2(
        cls, timestamps: np.ndarray, poses_se2: np.ndarray, *, height_m: float = 0.0, name: str = "", **axes: str
    ) -> "Trajectory":
        """Lift ``(N, 3)`` ground-plane poses with :func:`se2_to_se3` (same axis keywords)."""
        return cls(np.asarray(timestamps), se2_to_se3(poses_se2, height_m=height_m, **axes), name)

    def to_se2(self, **axes: str) -> np.ndarray:
        """Project to ``(N, 3)`` ground-plane poses with :func:`se3_to_se2` (same axis keywords)."""
        return se3_to_se2(self.poses, **axes)


# --------------------------------------------------------------------------------------------
# TUM, KITTI and EuRoC files
# --------------------------------------------------------------------------------------------

TRAJECTORY_FORMATS: tuple[str, ...] = ("tum", "kitti", "euroc")
"""The formats :func:`read_trajectory` reads."""

_FORMATS_HINT = f"a file of another format? (trajectory formats: {', '.join(TRAJECTORY_FORMATS)})"


def _data_lines(path: Path, *, comma_only: bool = False) -> Iterable[tuple[int, list[str]]]:
    """(line number, fields) of each non-empty, non-comment line.

    Fields are split on whitespace and commas (the TUM tools accept both), or, with ``comma_only``
    (CSV, as evo's ``csv_read_matrix``), on commas only, each field stripped.
    """
    if not path.is_file():
        raise TrajectoryFileError(f"{path}: no such trajectory file")
    try:
        with open(path, encoding="utf-8-sig") as f:
            text = f.read()
    except (OSError, UnicodeDecodeError) as e:
        raise TrajectoryFileError(f"{path}: cannot read trajectory file ({e})") from None
    for lineno, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        if comma_only:
            yield lineno, [f.strip() for f in stripped.split(",")]
        else:
            yield lineno, stripped.replace(",", " ").split()


def _parse_floats(path: Path, lineno: int, fields: list[str], expected: int, layout: str) -> list[float]:
    if len(fields) != expected:
        raise TrajectoryFileError(
            f"{path}:{lineno}: expected {expected} values ({layout}), got {len(fields)}; {_FORMATS_HINT}"
        )
    return _floats(path, lineno, fields)


def _floats(path: Path, lineno: int, fields: list[str]) -> list[float]:
    try:
        values = [float(v) for v in fields]
    except ValueError:
        bad = next(v for v in fields if not _is_float(v))
        raise TrajectoryFileError(f"{path}:{lineno}: {bad!r} is not a number; {_FORMATS_HINT}") from None
    if not all(math.isfinite(v) for v in values):
        raise TrajectoryFileError(f"{path}:{lineno}: values must be finite (no nan/inf)")
    return values


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


_TUM_LAYOUT = "timestamp tx ty tz qx qy qz qw"


def read_tum(path: str | os.PathLike) -> Trajectory:
    """Read a TUM RGB-D trajectory file: one ``timestamp tx ty tz qx qy qz qw`` line per pose.

    Lines starting with ``#`` and blank lines are skipped; values may be separated by spaces,
    tabs or commas. Quaternions are normalised; a zero quaternion is an error.

    Raises:
        TrajectoryFileError: missing or empty file, or a malformed line (named with its number).
    """
    path = Path(path)
    rows = []
    for lineno, fields in _data_lines(path):
        values = _parse_floats(path, lineno, fields, 8, _TUM_LAYOUT)
        if math.fsum(v * v for v in values[4:]) < 1e-12:
            raise TrajectoryFileError(f"{path}:{lineno}: the quaternion (qx qy qz qw) is zero")
        rows.append(values)
    if not rows:
        raise TrajectoryFileError(f"{path}: no poses (expected lines '{_TUM_LAYOUT}')")
    m = np.array(rows)
    return Trajectory.from_xyz_quat(m[:, 0], m[:, 1:4], m[:, 4:8], order="xyzw", name=path.name)


def _fmt(values: Iterable[float]) -> str:
    return " ".join(repr(float(v)) for v in values)  # shortest repr: exact round trip


def write_tum(path: str | os.PathLike, traj: Trajectory) -> Path:
    """Write ``traj`` as a TUM file (atomically); values round-trip exactly through :func:`read_tum`."""
    q = traj.quats(order="xyzw")
    lines = [f"# {_TUM_LAYOUT}"]
    lines += [_fmt([t, *p, *qq]) for t, p, qq in zip(traj.timestamps, traj.positions, q)]
    return atomic_write_text(path, "\n".join(lines) + "\n")


_KITTI_LAYOUT = "r11 r12 r13 tx r21 r22 r23 ty r31 r32 r33 tz"


def read_kitti(path: str | os.PathLike, *, rotation_tol: float = 1e-3) -> Trajectory:
    """Read a KITTI pose file: 12 values per line, the row-major 3x4 ``[R | t]`` of ``T_world_body``.

    KITTI files have no timestamps: the trajectory gets ``0, 1, ..., N-1``.

    Raises:
        TrajectoryFileError: missing or empty file, a malformed line, or a 3x3 block that is not
            a rotation (``|R^T R - I|`` above ``rotation_tol`` or ``det R < 0``).
    """
    path = Path(path)
    poses = []
    for lineno, fields in _data_lines(path):
        values = _parse_floats(path, lineno, fields, 12, _KITTI_LAYOUT)
        T = np.eye(4)
        T[:3, :] = np.array(values).reshape(3, 4)
        R = T[:3, :3]
        err = float(np.abs(R.T @ R - np.eye(3)).max())
        if err > rotation_tol or np.linalg.det(R) < 0:
            raise TrajectoryFileError(
                f"{path}:{lineno}: the 3x3 block is not a rotation (max |R^T R - I| = {err:.3g}, det = {np.linalg.det(R):.3g})"
            )
        poses.append(T)
    if not poses:
        raise TrajectoryFileError(f"{path}: no poses (expected lines of 12 values '{_KITTI_LAYOUT}')")
    return Trajectory(np.arange(len(poses), dtype=np.float64), np.stack(poses), path.name)


def write_kitti(path: str | os.PathLike, traj: Trajectory) -> Path:
    """Write ``traj`` as a KITTI pose file (atomically; timestamps are not stored)."""
    lines = [_fmt(T[:3, :].ravel()) for T in traj.poses]
    return atomic_write_text(path, "\n".join(lines) + "\n")


_EUROC_LAYOUT = "timestamp [ns], p_RS_R_x, p_RS_R_y, p_RS_R_z [m], q_RS_w, q_RS_x, q_RS_y, q_RS_z, ..."
_EUROC_MIN_COLUMNS = 8


def read_euroc(path: str | os.PathLike) -> Trajectory:
    """Read a EuRoC MAV ground-truth CSV (``mav0/state_groundtruth_estimate0/data.csv``).

    Format (EuRoC MAV dataset, Burri et al., IJRR 2016): comma-separated rows ``timestamp [ns],
    p_RS_R_x, p_RS_R_y, p_RS_R_z [m], q_RS_w, q_RS_x, q_RS_y, q_RS_z`` followed by velocity and
    IMU biases (17 columns in all), under a ``#`` header line. Read as evo's
    ``read_euroc_csv_trajectory`` (1.38) reads it: the timestamp as a float divided by 1e9
    (seconds), columns 1-3 the position, columns 4-7 the quaternion w first, the other columns
    ignored; every row needs at least 8 values (evo's check) and, as evo's matrix, as many as the
    first row. Lines starting with ``#`` and blank lines are skipped; quaternions are normalised.

    Raises:
        TrajectoryFileError: missing or empty file, or a malformed row (named with its line number).
    """
    path = Path(path)
    rows: list[list[float]] = []
    columns = 0
    for lineno, fields in _data_lines(path, comma_only=True):
        if len(fields) < _EUROC_MIN_COLUMNS or (columns and len(fields) != columns):
            want = f"{columns}, as the first row" if columns else f"at least {_EUROC_MIN_COLUMNS}"
            raise TrajectoryFileError(
                f"{path}:{lineno}: expected {want} comma-separated values ({_EUROC_LAYOUT}), got {len(fields)}; "
                f"{_FORMATS_HINT}"
            )
        columns = len(fields)
        values = _floats(path, lineno, fields)
        if math.fsum(v * v for v in values[4:8]) < 1e-12:
            raise TrajectoryFileError(f"{path}:{lineno}: the quaternion (q_RS_w q_RS_x q_RS_y q_RS_z) is zero")
        rows.append(values[:8])
    if not rows:
        raise TrajectoryFileError(f"{path}: no poses (expected comma-separated rows '{_EUROC_LAYOUT}')")
    m = np.array(rows)
    return Trajectory.from_xyz_quat(m[:, 0] / 1e9, m[:, 1:4], m[:, 4:8], order="wxyz", name=path.name)


def read_trajectory(path: str | os.PathLike, *, fmt: str = "tum") -> Trajectory:
    """Read a trajectory file of format ``fmt``, one of :data:`TRAJECTORY_FORMATS`."""
    readers = {"tum": read_tum, "kitti": read_kitti, "euroc": read_euroc}
    if fmt not in readers:
        raise TrajectoryFileError(f"unknown trajectory format {fmt!r}; expected one of {', '.join(TRAJECTORY_FORMATS)}")
    return readers[fmt](path)


# ---- camera motions (SE(3), OpenCV camera axes) ---------------------------------------------

CV_TO_HABITAT = np.diag([1.0, -1.0, -1.0, 1.0])
"""OpenCV camera axes (x right, y down, z forward) <-> Habitat's (x right, y up, z backward); its own inverse."""


def camera_motions(poses: np.ndarray) -> np.ndarray:
    """``(N - 1, 4, 4)`` ``T_t_tp1 = P_t^-1 P_t+1`` of ``(N, 4, 4)`` poses."""
    return se3_inverse(poses[:-1]) @ poses[1:]


def lift_planar(deltas: np.ndarray) -> np.ndarray:
    """``(T, 3)`` ``(dx, dz, dyaw)`` in the camera's plane (Habitat axes) -> ``(T, 4, 4)`` camera motions (OpenCV)."""
    return CV_TO_HABITAT @ se2_to_se3(np.asarray(deltas, dtype=np.float64)) @ CV_TO_HABITAT


def chain(start: np.ndarray, motions: np.ndarray) -> np.ndarray:
    """``(T + 1, 4, 4)`` poses ``P_0 = start``, ``P_t+1 = P_t M_t``."""
    out = np.empty((motions.shape[0] + 1, 4, 4))
    out[0] = start
    for t, m in enumerate(motions):
        out[t + 1] = out[t] @ m
    return out


def planar_motions(motions: np.ndarray) -> np.ndarray:
    """``(T, 4, 4)`` camera motions (OpenCV axes) -> ``(T, 3)`` ``(dx, dz, dyaw)`` in the camera's own x-z
    plane (Habitat axes); the inverse of :func:`lift_planar` for planar motions."""
    return se3_to_se2(CV_TO_HABITAT @ motions @ CV_TO_HABITAT)

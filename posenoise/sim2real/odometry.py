"""Odometry rows on real frames: the oracle actions the learned VO needs, its planar deltas, a shipped
DVO estimate at the frames' stamps, and one ``results.json`` row per method against motion capture."""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from posenoise.datasets.agent import Action, get_spec
from posenoise.geometry import Trajectory, planar_motions, read_tum, se3_inverse
from posenoise.metrics import Align, MetricsError, ape, associate, rotation_angle, rpe
from posenoise.noise.poses import commanded_deltas
from posenoise.vo.predict import predict_deltas

__all__ = ["VO_ACTIONS", "oracle_actions", "learned_vo_deltas", "trajectory_row", "dvo_poses"]


VO_ACTIONS = (int(Action.MOVE_FORWARD), int(Action.TURN_LEFT), int(Action.TURN_RIGHT))


def oracle_actions(motions: np.ndarray, spec: str) -> np.ndarray:
    """``(T,)`` the action (forward, left, right) nearest each true camera motion (module docstring)."""
    spec_ = get_spec(spec)
    d = planar_motions(motions)
    nominal = commanded_deltas(np.array(VO_ACTIONS), spec_)  # (3, 3)
    scale = np.array([spec_.forward_m, spec_.forward_m, spec_.turn_rad])
    cost = np.abs((d[:, None, :] - nominal[None]) / scale).sum(axis=-1)
    return np.array(VO_ACTIONS)[np.argmin(cost, axis=1)]


def learned_vo_deltas(vo, rgb: np.ndarray, depth: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """``(N - 1, 3)`` ``(dx, dz, dyaw)`` predicted by a :class:`posenoise.vo.predict.VOSet` on adapted
    frames (lift them with :func:`lift_planar`)."""
    return predict_deltas(vo, rgb, depth, actions)


def trajectory_row(method: str, stamps: np.ndarray, est: np.ndarray, gt: np.ndarray, **extra: Any) -> dict[str, Any]:
    """One ``results.json`` row (module docstring) of an estimate against GT on the same frames."""
    ref, e = Trajectory(stamps, gt), Trajectory(stamps, est)
    g, pos = gt[:, :3, 3], est[:, :3, 3]
    alignment = "se3"
    try:
        ate_rmse = ape(ref, e, align=Align.SE3, max_diff=1e-6).stats["rmse"]
    except MetricsError:
        # a degenerate estimate (one point: zero motion; or collinear positions): Umeyama has no
        # unique rotation. Centroids aligned, no rotation: for a single point that is the optimum
        # (the GT's spread about its centroid); otherwise an upper bound of the SE(3)-aligned ATE
        ate_rmse = float(np.sqrt(np.mean(np.sum((pos - pos.mean(axis=0) - (g - g.mean(axis=0))) ** 2, axis=1))))
        alignment = "translation (degenerate estimate)"
    rt = rpe(ref, e, delta=1, max_diff=1e-6)
    rr = rpe(ref, e, delta=1, max_diff=1e-6, relation="angle_deg")
    err = se3_inverse(se3_inverse(gt[0]) @ gt[-1]) @ (se3_inverse(est[0]) @ est[-1])
    return {"method": method, "frames": int(len(stamps)), "ate_rmse": ate_rmse, "ate_alignment": alignment,
            "rpe_trans": rt.stats["rmse"], "rpe_rot_deg": rr.stats["rmse"],
            "end_rot_err_deg": float(np.degrees(rotation_angle(err[:3, :3]))),
            "end_trans_err_m": float(np.linalg.norm(err[:3, 3])), **extra}


def dvo_poses(path: str | os.PathLike, depth_stamps: np.ndarray, start: np.ndarray,
              max_difference: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """A TUM-format estimate at the frames' depth stamps, re-anchored at ``start``.

    Returns ``(poses (K, 4, 4), frame indices (K,))`` of the frames the estimate covers.
    """
    traj = read_tum(path)
    idx_frames, idx_est = associate(np.asarray(depth_stamps), traj.timestamps, max_diff=max_difference)
    order = np.argsort(idx_frames)
    idx_frames, idx_est = idx_frames[order], idx_est[order]
    D = traj.poses[idx_est]
    return start @ se3_inverse(D[0]) @ D, idx_frames

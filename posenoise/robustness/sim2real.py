"""Sim2Real on real RGB-D frames (TUM): odometry of several methods against motion capture, and
top-down scene memories built from GT and from noisy poses (the paper's section 5; ANCHORS.md 9).

Methods, each chained from the first ground-truth pose ``P_0 = G_0``, ``P_t+1 = P_t M_t``:

- **Open3D RGB-D odometry** (:func:`posenoise.vo.classical.rgbd_odometry_se3`), 6-DoF, on the
  full-resolution preprocessed frames with the TUM intrinsics.
- **Learned VO** (the per-action models of ``posenoise vo train``), 3-DoF. Two adaptations of
  the real frames to the models' input (``input_hw``, square pixels, the training camera's HFOV
  from the models' ``config.yaml``):

  - ``focal`` (the default): the frame is resampled so that its focal length in pixels equals the
    training camera's (``(W / 2) / tan(hfov / 2)``: 32 px for 64 px at 90 degrees), principal
    point at the centre: the geometry the model knows. TUM's 63-degree field of view then fills
    the centre (40 x 30 px of 64 x 64); the border has RGB 0 and depth 0 (invalid). RGB is
    area-averaged first, then sampled bilinearly; depth is sampled nearest (no mixed depths).
  - ``stretch``: the whole frame resized to ``input_hw`` (a wider, anisotropic focal length the
    model never saw), for comparison.

  The models need the action of each pair, which a hand-held camera does not have: each pair
  gets the discrete action (forward, left, right; ``stop`` is not offered since the camera always
  moves) nearest to its true planar motion in the normalised distance
  ``|dx - x_a| / step + |dz - z_a| / step + |dyaw - yaw_a| / turn`` (an oracle). The predicted
  ``(dx, dz, dyaw)`` is a motion in the camera's own x-z plane (the model assumes a level camera),
  lifted to SE(3) about the camera's vertical axis.
- **DVO** (a shipped estimate, ``--dvo FILE``, TUM format, stamped by depth frame): its poses at
  the kept frames' depth stamps (0.02 s), re-anchored at ``G_0``.
- **Zero motion**: ``P_t = G_0``, the floor any method must beat.

Each row (:func:`trajectory_row`): ``ate_rmse`` (m, SE(3) Umeyama alignment, evo's ``-a``),
``rpe_trans`` (m, consecutive frames), ``rpe_rot_deg`` (RMSE of the per-frame rotation error),
``end_rot_err_deg`` and ``end_trans_err_m`` (the error of the first-to-last motion).

Memories (:func:`real_memories`): the kept frames projected with full 6-DoF poses
(:func:`posenoise.robustness.memory.project_frames_se3`) into a top-down grid in posenoise's world
(mocap z up -> y up) shared by both pose sets: an RGB memory (mean colour of the highest point
per cell, frames at half resolution) and, given a learned egocentric encoder and a trained
semantic mapper, the semantic map (zero-shot, frames adapted as for the VO's ``focal`` mode at
the encoder's training size). The noisy poses are EMQA's independent noise at 1x: each GT pose
but the first is moved on the ground plane, in its own frame, by the LoCoBot noise of the
(oracle) action that led to it (:func:`independent_noise`; the ``perturb`` protocol: there is
no navigation grid to collide with); roll, pitch and height are kept.
"""

from __future__ import annotations

import logging
import math
import os
import time
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from posenoise.datasets.agent import Action, get_spec
from posenoise.datasets.tum import (TumCamera, TumError, load_sequence, preprocess, to_habitat_world,
                                    backproject, dominant_plane)
from posenoise.errors import PosenoiseError
from posenoise.geometry import Trajectory, read_tum, se2_to_se3, se3_inverse, se3_to_se2
from posenoise.metrics import Align, MetricsError, ape, associate, rotation_angle, rpe
from posenoise.noise.poses import commanded_deltas
from posenoise.vo.classical import CV_TO_HABITAT

logger = logging.getLogger(__name__)

__all__ = ["Sim2RealError", "ADAPT_MODES", "adapt_frames", "camera_motions", "oracle_actions", "lift_planar",
           "chain", "learned_vo_deltas", "independent_noise", "trajectory_row", "dvo_poses", "real_memories",
           "run_sim2real"]

ADAPT_MODES = ("focal", "stretch")
_VO_ACTIONS = (int(Action.MOVE_FORWARD), int(Action.TURN_LEFT), int(Action.TURN_RIGHT))


class Sim2RealError(PosenoiseError, ValueError):
    """Inputs the Sim2Real check cannot run on (too few frames, models that do not fit)."""


# --------------------------------------------------------------------------------------------
# Frames for a model trained in simulation
# --------------------------------------------------------------------------------------------


def adapt_frames(rgb: np.ndarray, depth: np.ndarray, camera: TumCamera, out_hw: tuple[int, int], *,
                 hfov_deg: float = 90.0, mode: str = "focal") -> tuple[np.ndarray, np.ndarray, tuple]:
    """Resample ``(N, H, W, 3)`` / ``(N, H, W)`` real frames for a model (module docstring).

    Returns ``(rgb (N, h, w, 3) uint8, depth (N, h, w) float32, (fx, fy, cx, cy))``, the
    intrinsics of the output in OpenCV's convention.
    """
    import cv2

    if mode not in ADAPT_MODES:
        raise Sim2RealError(f"the frame adaptation must be one of {', '.join(ADAPT_MODES)}. Got {mode!r}")
    h, w = (int(x) for x in out_hw)
    n = rgb.shape[0]
    out_rgb = np.zeros((n, h, w, 3), np.uint8)
    out_depth = np.zeros((n, h, w), np.float32)
    if mode == "stretch":
        for i in range(n):
            out_rgb[i] = cv2.resize(rgb[i], (w, h), interpolation=cv2.INTER_AREA)
            out_depth[i] = cv2.resize(depth[i], (w, h), interpolation=cv2.INTER_NEAREST_EXACT)
        sx, sy = w / camera.width, h / camera.height
        return out_rgb, out_depth, (camera.fx * sx, camera.fy * sy, (camera.cx + 0.5) * sx - 0.5,
                                    (camera.cy + 0.5) * sy - 0.5)
    f = (w / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
    cx_o, cy_o = w / 2.0 - 0.5, h / 2.0 - 0.5
    v, u = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing="ij")
    # the real pixel that sees the output pixel's ray
    u_t = camera.cx + (u - cx_o) * camera.fx / f
    v_t = camera.cy + (v - cy_o) * camera.fy / f
    scale = f / camera.fx
    sw, sh = max(1, round(camera.width * scale)), max(1, round(camera.height * scale))
    u_s = ((u_t + 0.5) * sw / camera.width - 0.5).astype(np.float32)
    v_s = ((v_t + 0.5) * sh / camera.height - 0.5).astype(np.float32)
    inside = (u_t > -0.5) & (u_t < camera.width - 0.5) & (v_t > -0.5) & (v_t < camera.height - 0.5)
    ui, vi = np.rint(u_t).astype(np.int64).clip(0, camera.width - 1), np.rint(v_t).astype(np.int64).clip(0, camera.height - 1)
    for i in range(n):
        small = cv2.resize(rgb[i], (sw, sh), interpolation=cv2.INTER_AREA)
        # replicate, not zeros: the outermost real pixels keep their colour (the mask zeroes beyond)
        out_rgb[i] = cv2.remap(small, u_s, v_s, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        out_depth[i] = np.where(inside, depth[i][vi, ui], 0.0)
    out_rgb[:, ~inside] = 0
    return out_rgb, out_depth, (f, f, cx_o, cy_o)


# --------------------------------------------------------------------------------------------
# Motions
# --------------------------------------------------------------------------------------------


def camera_motions(poses: np.ndarray) -> np.ndarray:
    """``(N - 1, 4, 4)`` ``T_t_tp1 = P_t^-1 P_t+1`` of ``(N, 4, 4)`` poses."""
    return se3_inverse(poses[:-1]) @ poses[1:]


def _planar(motions: np.ndarray) -> np.ndarray:
    """Camera motions (OpenCV axes) -> ``(dx, dz, dyaw)`` in the camera's own x-z plane (Habitat axes)."""
    return se3_to_se2(CV_TO_HABITAT @ motions @ CV_TO_HABITAT)


def lift_planar(deltas: np.ndarray) -> np.ndarray:
    """``(T, 3)`` ``(dx, dz, dyaw)`` in the camera's plane (Habitat axes) -> ``(T, 4, 4)`` camera motions (OpenCV)."""
    return CV_TO_HABITAT @ se2_to_se3(np.asarray(deltas, dtype=np.float64)) @ CV_TO_HABITAT


def oracle_actions(motions: np.ndarray, spec: str) -> np.ndarray:
    """``(T,)`` the action (forward, left, right) nearest each true camera motion (module docstring)."""
    spec_ = get_spec(spec)
    d = _planar(motions)
    nominal = commanded_deltas(np.array(_VO_ACTIONS), spec_)  # (3, 3)
    scale = np.array([spec_.forward_m, spec_.forward_m, spec_.turn_rad])
    cost = np.abs((d[:, None, :] - nominal[None]) / scale).sum(axis=-1)
    return np.array(_VO_ACTIONS)[np.argmin(cost, axis=1)]


def chain(start: np.ndarray, motions: np.ndarray) -> np.ndarray:
    """``(T + 1, 4, 4)`` poses ``P_0 = start``, ``P_t+1 = P_t M_t``."""
    out = np.empty((motions.shape[0] + 1, 4, 4))
    out[0] = start
    for t, m in enumerate(motions):
        out[t + 1] = out[t] @ m
    return out


def learned_vo_deltas(vo, rgb: np.ndarray, depth: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """``(N - 1, 3)`` ``(dx, dz, dyaw)`` predicted by a :class:`posenoise.vo.predict.VOSet` on adapted
    frames (lift them with :func:`lift_planar`)."""
    from posenoise.vo.predict import predict_deltas

    return predict_deltas(vo, rgb, depth, actions)


def independent_noise(poses_mocap: np.ndarray, actions: np.ndarray, spec: str, noise, rng: np.random.Generator) -> np.ndarray:
    """``(N, 4, 4)`` mocap poses with EMQA's independent noise (module docstring); pose 0 is kept."""
    from posenoise.datasets.tum import ground_poses
    from posenoise.geometry import compose

    P = to_habitat_world(poses_mocap)
    g = ground_poses(poses_mocap)
    draws = noise.sample_many(actions, spec, rng)  # (N - 1, 3): along, perp, rot
    offsets = np.stack([draws[:, 1], -draws[:, 0], draws[:, 2]], axis=1)
    g_noisy = g.copy()
    g_noisy[1:] = compose(g[1:], offsets)
    # the planar correction of the world that moves g to g_noisy, applied to the full pose
    delta = se2_to_se3(g_noisy) @ se3_inverse(se2_to_se3(g))
    back = np.linalg.inv(to_habitat_world(np.eye(4)))  # the world rotation, inverted: habitat -> mocap
    return back @ delta @ P


# --------------------------------------------------------------------------------------------
# Metrics
# --------------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------------
# Memories
# --------------------------------------------------------------------------------------------


def _map_frame(points_xz: np.ndarray, cell_size_m: float, *, margin_m: float = 0.2, max_cells: int = 600):
    from posenoise.datasets.topdown import MapFrame

    lo = np.percentile(points_xz, 0.5, axis=0) - margin_m
    hi = np.percentile(points_xz, 99.5, axis=0) + margin_m
    cells = np.minimum(np.ceil((hi - lo) / cell_size_m).astype(int), max_cells)
    return MapFrame(float(lo[0]), float(lo[1]), float(cell_size_m), int(cells[1]), int(cells[0]))


def real_memories(pre, poses: Mapping[str, np.ndarray], *, cell_size_m: float = 0.02, stride: int = 2,
                  ego_path: str | os.PathLike | None = None, mapper_path: str | os.PathLike | None = None,
                  ego_hfov_deg: float | None = None) -> dict[str, Any]:
    """RGB memories (and semantic maps, given both models) of the kept frames under each pose set.

    Args:
        pre: :class:`posenoise.datasets.tum.Preprocessed` frames.
        poses: ``{name: (N, 4, 4) T_mocap_camera}``; the first one sets the shared grid.
        stride: the RGB memory uses every ``stride``-th pixel of each frame.

    Returns ``{"frame": MapFrame, "rgb": {name: (rows, cols, 3) float or NaN}, "observed": {...},
    "semantic": {name: (rows, cols) int, -1 unobserved} or None, "tracks": {name: (N, 2) x, z}}``.
    """
    import torch

    from posenoise.robustness.memory import MAX_ABOVE_CAMERA_M, build_memory, project_frames_se3

    cam = pre.camera
    names = list(poses)
    world = {k: to_habitat_world(v) for k, v in poses.items()}
    d = pre.depth[:, ::stride, ::stride]
    intr = (cam.fx / stride, cam.fy / stride, cam.cx / stride, cam.cy / stride)
    # the grid: the GT points of every frame (coarsely sampled), below the camera's height filter
    ref = world[names[0]]
    pts = []
    sub_cam = TumCamera(cam.name, *intr, width=d.shape[2], height=d.shape[1])
    for i in range(d.shape[0]):
        p = backproject(d[i], sub_cam, stride=4) @ ref[i, :3, :3].T + ref[i, :3, 3]
        pts.append(p[p[:, 1] <= ref[i, 1, 3] + MAX_ABOVE_CAMERA_M])
    pts = np.concatenate(pts)
    if pts.shape[0] < 10:
        raise Sim2RealError("the frames have (almost) no valid depth: no memory can be built")
    frame = _map_frame(pts[:, [0, 2]], cell_size_m)
    feats = torch.from_numpy(np.ascontiguousarray(pre.rgb[:, ::stride, ::stride].transpose(0, 3, 1, 2))).float() / 255.0
    out: dict[str, Any] = {"frame": frame, "rgb": {}, "observed": {}, "semantic": None,
                           "tracks": {k: v[:, [0, 2], 3] for k, v in world.items()}}
    for name in names:
        proj = project_frames_se3(d, world[name], intr, frame)
        mem = build_memory(feats, proj, update="mean")
        img = mem.features.permute(1, 2, 0).numpy().astype(np.float64)
        img[~mem.observed.numpy()] = np.nan
        out["rgb"][name], out["observed"][name] = img, mem.observed.numpy()
    if ego_path is not None and mapper_path is not None:
        from posenoise.robustness.features import learned_features, load_ego_model
        from posenoise.robustness.semmap_jobs import load_mapper

        ego_file = Path(ego_path) / "model.pt" if Path(ego_path).is_dir() else Path(ego_path)
        ego, rec = load_ego_model(ego_file)
        mapper = load_mapper(mapper_path)
        if mapper.feature_dim != ego.feature_dim:
            raise Sim2RealError(f"{mapper_path}: the mapper takes {mapper.feature_dim}-d features; the encoder "
                                f"{ego_file} gives {ego.feature_dim}-d")
        hw = tuple(rec["image_hw"])
        if ego_hfov_deg is None:
            ego_hfov_deg = _training_hfov(ego_file.parent / "config.yaml", ("config", "sim", "hfov_deg"))
        out["ego_hfov_deg"] = ego_hfov_deg
        rgb_a, depth_a, intr_a = adapt_frames(pre.rgb, pre.depth, cam, hw, hfov_deg=ego_hfov_deg, mode="focal")
        f = learned_features(ego, rgb_a, depth_a)
        sem_frame = _map_frame(pts[:, [0, 2]], mapper.cell_size_m)
        out["semantic"] = {}
        out["semantic_frame"] = sem_frame
        with torch.no_grad():
            for name in names:
                proj = project_frames_se3(depth_a, world[name], intr_a, sem_frame)
                logits, mem = mapper(f, proj)
                lab = logits.argmax(0).numpy().astype(np.int64)
                lab[~mem.observed.numpy()] = -1
                out["semantic"][name] = lab
    return out


def _memory_stats(mem: dict[str, Any], a: str, b: str) -> dict[str, Any]:
    oa, ob = mem["observed"][a], mem["observed"][b]
    both = oa & ob
    out = {"cell_size_m": mem["frame"].cell_size_m, "grid": list(mem["frame"].shape),
           f"observed_cells_{a}": int(oa.sum()), f"observed_cells_{b}": int(ob.sum()),
           "observed_iou": float(both.sum() / max(1, (oa | ob).sum())),
           "rgb_mean_abs_diff": float(np.abs(mem["rgb"][a][both] - mem["rgb"][b][both]).mean()) if both.any() else None}
    if mem["semantic"] is not None:
        sa, sb = mem["semantic"][a], mem["semantic"][b]
        co = (sa >= 0) & (sb >= 0)
        out["semantic_agreement"] = float((sa[co] == sb[co]).mean()) if co.any() else None
        out["semantic_classes"] = {k: np.bincount(v[v >= 0], minlength=13).tolist() for k, v in mem["semantic"].items()}
    return out


# --------------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------------


def _plot_panels(panels, tracks: Mapping[str, np.ndarray]) -> bytes:
    """One figure of ``[(title, image, map frame, track name), ...]`` side by side."""
    from matplotlib.figure import Figure

    from posenoise.robustness.plots import png

    fig = Figure(figsize=(max(4.4, 3.3 * len(panels)), 4.6))
    for k, (title, image, frame, track) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), k + 1)
        extent = (frame.x_min, frame.x_min + frame.cols * frame.cell_size_m,
                  frame.z_min + frame.rows * frame.cell_size_m, frame.z_min)
        ax.imshow(image, extent=extent, interpolation="nearest")
        xz = tracks[track]
        ax.plot(xz[:, 0], xz[:, 1], ".-", color="C3", ms=2, lw=0.8)
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("x (m)")
        if k == 0:
            ax.set_ylabel("z (m)")
    fig.suptitle("top-down memories of the real frames (red: camera positions)", fontsize=10)
    fig.tight_layout()
    return png(fig)


def _rgb_image(img: np.ndarray) -> np.ndarray:
    out = np.where(np.isnan(img), 0.85, img)
    return np.clip(out, 0, 1)


def _semantic_image(lab: np.ndarray) -> np.ndarray:
    from posenoise.datasets.preview import colorize_semantic

    img = colorize_semantic(np.maximum(lab, 0))
    img[lab < 0] = 0.85
    return img


def _plot_trajectories(stamps: np.ndarray, estimates: Mapping[str, np.ndarray], gt: np.ndarray,
                       frames: Mapping[str, np.ndarray]) -> bytes:
    from matplotlib.figure import Figure

    from posenoise.robustness.plots import png

    fig = Figure(figsize=(11, 4.2))
    ax_xy, ax_rot = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    g = gt[:, :3, 3]
    ax_xy.plot(g[:, 0], g[:, 1], "k-", lw=2.0, label="ground truth (mocap)")
    for k, (name, P) in enumerate(estimates.items()):
        idx = frames[name]
        ax_xy.plot(P[:, 0, 3], P[:, 1, 3], ".-", color=f"C{k}", ms=3, lw=1.0, label=name)
        rel = se3_inverse(se3_inverse(gt[idx[0]]) @ gt[idx]) @ (se3_inverse(P[0]) @ P)
        ax_rot.plot(stamps[idx] - stamps[0], np.degrees(rotation_angle(rel[:, :3, :3])), ".-", color=f"C{k}", ms=3,
                    lw=1.0, label=name)
    ax_xy.set_xlabel("x (m, mocap)")
    ax_xy.set_ylabel("y (m, mocap)")
    ax_xy.set_title("camera positions (top view)", fontsize=10)
    ax_xy.axis("equal")
    ax_xy.legend(fontsize=7)
    ax_rot.set_xlabel("time (s)")
    ax_rot.set_ylabel("rotation error since frame 0 (deg)")
    ax_rot.set_title("accumulated rotation error", fontsize=10)
    ax_rot.legend(fontsize=7)
    fig.tight_layout()
    return png(fig)


# --------------------------------------------------------------------------------------------
# The job
# --------------------------------------------------------------------------------------------


def _training_hfov(cfg: Path, keys: tuple[str, ...]) -> float:
    """The horizontal field of view a model was trained with, from its run's ``config.yaml``
    (``keys``: the path to it); 90 degrees (every profile's camera) where the file does not say."""
    import yaml

    try:
        node = yaml.safe_load(cfg.read_text()) if cfg.is_file() else None
        for k in keys:
            node = (node or {}).get(k)
        if node is None:
            logger.info("%s: no %s; the frames are adapted for a 90-degree camera", cfg, ".".join(keys))
            return 90.0
        return float(node)
    except (OSError, yaml.YAMLError, TypeError, ValueError, AttributeError):
        logger.warning("%s: unreadable; the frames are adapted for a 90-degree camera", cfg)
        return 90.0


def run_sim2real(tum: str | os.PathLike, out: str | os.PathLike, *, every: int = 10, blur: float = 100.0,
                 erode: int = 20, undistort: bool = False, camera: str | None = None,
                 vo: str | os.PathLike | None = None, dvo: str | os.PathLike | None = None,
                 ego: str | os.PathLike | None = None, mapper: str | os.PathLike | None = None,
                 noise: str = "LoCoBot:ILQR:1.0", jacobian: str = "color", seed: int = 0, skip_bad: bool = False,
                 force: bool = False, max_frames: int | None = None) -> dict[str, Any]:
    """The ``posenoise sim2real`` command: write ``results.json`` and the PNGs into ``out``."""
    from posenoise.noise.actuation import LoCoBotNoise
    from posenoise.runs import open_run
    from posenoise.vo.classical import rgbd_odometry_se3

    t_start = time.perf_counter()
    if (ego is None) != (mapper is None):
        raise Sim2RealError("the semantic map needs both --ego (the encoder) and --mapper (the semantic mapper)")
    parts = noise.split(":")
    if len(parts) != 3:
        raise Sim2RealError(f"--noise must be ROBOT:CONTROLLER:MULTIPLIER (e.g. LoCoBot:ILQR:1.0). Got {noise!r}")
    noise_model = LoCoBotNoise(parts[0], parts[1], parts[2])
    vo_set = None
    if vo is not None:
        from posenoise.vo.predict import load_vo_set

        vo_set = load_vo_set(vo)
    if dvo is not None and not Path(dvo).is_file():
        raise TumError(f"--dvo {dvo}: no such trajectory file")
    seq = load_sequence(tum, camera=camera, skip_bad=skip_bad)
    pre = preprocess(seq, every=every, blur=blur, erode=erode, undistort=undistort, skip_bad=skip_bad,
                     max_frames=max_frames)
    if len(pre.frames) < 3:
        r = pre.report
        raise Sim2RealError(
            f"--tum {tum}: {len(pre.frames)} frame(s) left: {r['group']['kept']} grouped (RGB, depth and pose "
            f"within {r['group']['max_difference_s']} s), {r['every']['kept']} after --every {every}, "
            f"{len(r['unreadable'])} unreadable, {len(r['blur']['dropped'])} under --blur {blur}; "
            f"the odometry rows need at least 3")
    run = open_run(out, experiment="sim2real", force=force, tum=str(tum), every=every, blur=blur, erode=erode,
                   undistort=undistort, camera=pre.camera.name, vo=None if vo is None else str(vo),
                   dvo=None if dvo is None else str(dvo), ego=None if ego is None else str(ego),
                   mapper=None if mapper is None else str(mapper), noise=noise, jacobian=jacobian, seed=seed)
    cam, gt, stamps = pre.camera, pre.poses, pre.stamps
    timings: dict[str, float] = {}
    rows, estimates, covered = [], {}, {}
    all_frames = np.arange(len(stamps))

    t0 = time.perf_counter()
    motions, ok = rgbd_odometry_se3(pre.rgb, pre.depth, (cam.fx, cam.fy, cam.cx, cam.cy), jacobian=jacobian)
    P = chain(gt[0], motions)
    timings["open3d_s"] = time.perf_counter() - t0
    rows.append(trajectory_row("Open3D RGB-D odometry", stamps, P, gt, dof=6, failures=int((~ok).sum()),
                               jacobian=jacobian))
    estimates["Open3D RGB-D odometry"], covered["Open3D RGB-D odometry"] = P, all_frames

    true_motions = camera_motions(gt)
    true_planar = _planar(true_motions)
    vo_info = None
    if vo_set is not None:
        hfov = _training_hfov(Path(vo) / "forward" / "config.yaml", ("params", "hfov_deg"))
        actions = oracle_actions(true_motions, vo_set.spec)
        counts = {a.name.lower(): int((actions == int(a)).sum()) for a in Action if int(a) in _VO_ACTIONS}
        for mode in ADAPT_MODES:
            t0 = time.perf_counter()
            rgb_a, depth_a, intr_a = adapt_frames(pre.rgb, pre.depth, cam, vo_set.input_hw, hfov_deg=hfov, mode=mode)
            deltas = learned_vo_deltas(vo_set, rgb_a, depth_a, actions)
            P = chain(gt[0], lift_planar(deltas))
            timings[f"learned_vo_{mode}_s"] = time.perf_counter() - t0
            name = f"learned VO ({mode})"
            rows.append(trajectory_row(name, stamps, P, gt, dof=3, adapt=mode, input_hw=list(vo_set.input_hw),
                                       intrinsics=[round(x, 3) for x in intr_a], actions=counts,
                                       pred_yaw_deg_mean=float(np.degrees(deltas[:, 2]).mean()),
                                       true_yaw_deg_mean=float(np.degrees(true_planar[:, 2]).mean())))
            estimates[name], covered[name] = P, all_frames
        vo_info = {"models": str(vo), "spec": vo_set.spec, "hfov_deg": hfov, "input_hw": list(vo_set.input_hw),
                   "actions": counts, "action_rule": "oracle: nearest discrete action to the true planar motion"}

    dvo_info = None
    if dvo is not None:
        depth_stamps = np.array([f.depth_stamp for f in pre.frames])
        P, idx = dvo_poses(dvo, depth_stamps, gt[0])
        if idx.size >= 2:
            if idx[0] != 0:
                P = gt[idx[0]] @ se3_inverse(P[0]) @ P
            rows.append(trajectory_row("DVO (shipped estimate)", stamps[idx], P, gt[idx], dof=6, file=Path(dvo).name))
            estimates["DVO (shipped estimate)"], covered["DVO (shipped estimate)"] = P, idx
        dvo_info = {"file": str(dvo), "frames_covered": int(idx.size), "frames": len(stamps)}

    P = np.repeat(gt[:1], len(stamps), axis=0)
    rows.append(trajectory_row("zero motion", stamps, P, gt, dof=0))
    estimates["zero motion"], covered["zero motion"] = P, all_frames
    for r in rows:
        logger.info("%-26s ATE %.4f m  RPE %.4f m %.3f deg  end rot %.2f deg", r["method"], r["ate_rmse"],
                    r["rpe_trans"], r["rpe_rot_deg"], r["end_rot_err_deg"])
    run.write_bytes("trajectories.png", _plot_trajectories(stamps, estimates, gt, covered))

    # gravity check: the dominant plane of the first frame's points in the mocap frame
    up_check: dict[str, Any] = {"up_axis": "motion-capture +z"}
    first = next((i for i in range(len(stamps)) if (pre.depth[i] > 0).sum() >= 1000), None)
    if first is None:
        up_check["dominant_plane"] = "not checked: no frame has 1,000 valid depth pixels"
    else:
        pts = backproject(pre.depth[first], cam, stride=4) @ gt[first, :3, :3].T + gt[first, :3, 3]
        normal, offset, frac = dominant_plane(pts)
        up_check.update({"frame": first, "dominant_plane_normal": normal.tolist(),
                         "dominant_plane_height_m": offset if normal[2] > 0 else -offset, "inlier_fraction": frac,
                         "angle_to_up_deg": float(np.degrees(np.arccos(min(1.0, abs(normal[2])))))})

    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    spec = vo_set.spec if vo_set is not None else "emqa"
    noisy = independent_noise(gt, oracle_actions(true_motions, spec), spec, noise_model, rng)
    noisy_ground = np.linalg.norm(noisy[:, :3, 3] - gt[:, :3, 3], axis=1)
    pose_sets = {"GT": gt, "Noise1x": noisy}
    mem = real_memories(pre, pose_sets, ego_path=ego, mapper_path=mapper)
    timings["memory_s"] = time.perf_counter() - t0
    for name in pose_sets:
        run.write_bytes(f"memory_{name.lower()}.png", _plot_panels(
            [(f"RGB memory, {name} poses ({len(stamps)} frames)", _rgb_image(mem["rgb"][name]), mem["frame"], name)],
            mem["tracks"]))
        if mem["semantic"] is not None:
            run.write_bytes(f"semmap_{name.lower()}.png", _plot_panels(
                [(f"semantic map (zero-shot), {name} poses", _semantic_image(mem["semantic"][name]),
                  mem["semantic_frame"], name)], mem["tracks"]))
    panels = [(f"RGB memory, {name} poses", _rgb_image(mem["rgb"][name]), mem["frame"], name) for name in pose_sets]
    if mem["semantic"] is not None:
        panels += [(f"semantic map (zero-shot), {name}", _semantic_image(mem["semantic"][name]), mem["semantic_frame"],
                    name) for name in pose_sets]
    run.write_bytes("memories.png", _plot_panels(panels, mem["tracks"]))
    memory = _memory_stats(mem, "GT", "Noise1x")
    memory.update({"noise": repr(noise_model), "noise_spec": spec, "seed": seed,
                   "noisy_position_error_m": {"mean": float(noisy_ground[1:].mean()), "max": float(noisy_ground.max())},
                   "semantic_map": "built" if mem["semantic"] is not None else
                   "not built: pass --ego and --mapper (a learned encoder and a semantic mapper)",
                   "pngs": sorted(p.name for p in run.path.glob("*.png") if p.name.startswith(("memor", "semmap_")))})
    timings["total_s"] = time.perf_counter() - t_start
    run.write_results(rows, preprocessing=pre.report, camera={"name": cam.name, "fx": cam.fx, "fy": cam.fy,
                                                            "cx": cam.cx, "cy": cam.cy,
                                                            "undistorted": bool(undistort)},
                      frames={"kept": len(stamps), "stamps": stamps.tolist()}, learned_vo=vo_info, dvo=dvo_info,
                      gravity=up_check, memory=memory, timings=timings)
    return {"rows": rows, "memory": memory, "preprocessing": pre.report, "gravity": up_check}

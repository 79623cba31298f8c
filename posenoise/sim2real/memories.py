"""Top-down memories of real frames from the true and the noisy poses, and their figures."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch
from matplotlib.figure import Figure

from posenoise.datasets.preview import colorize_semantic
from posenoise.datasets.topdown import MapFrame
from posenoise.datasets.tum import TumCamera, backproject, to_habitat_world
from posenoise.emqa.features import learned_features, load_ego_model
from posenoise.emqa.memory import MAX_ABOVE_CAMERA_M, build_memory, project_frames_se3
from posenoise.emqa.semmap_train import load_mapper
from posenoise.figures import png_bytes
from posenoise.geometry import se3_inverse
from posenoise.metrics import rotation_angle
from posenoise.sim2real.frames import Sim2RealError, adapt_frames, training_hfov

__all__ = ["real_memories", "memory_stats", "plot_panels", "rgb_image", "semantic_image", "plot_trajectories"]


def _map_frame(points_xz: np.ndarray, cell_size_m: float, *, margin_m: float = 0.2, max_cells: int = 600):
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
        ego_file = Path(ego_path) / "model.pt" if Path(ego_path).is_dir() else Path(ego_path)
        ego, rec = load_ego_model(ego_file)
        mapper = load_mapper(mapper_path)
        if mapper.feature_dim != ego.feature_dim:
            raise Sim2RealError(f"{mapper_path}: the mapper takes {mapper.feature_dim}-d features; the encoder "
                                f"{ego_file} gives {ego.feature_dim}-d")
        hw = tuple(rec["image_hw"])
        if ego_hfov_deg is None:
            ego_hfov_deg = training_hfov(ego_file.parent / "config.yaml", ("config", "sim", "hfov_deg"))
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


def memory_stats(mem: dict[str, Any], a: str, b: str) -> dict[str, Any]:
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


def plot_panels(panels, tracks: Mapping[str, np.ndarray]) -> bytes:
    """One figure of ``[(title, image, map frame, track name), ...]`` side by side."""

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
    return png_bytes(fig, dpi=100)


def rgb_image(img: np.ndarray) -> np.ndarray:
    out = np.where(np.isnan(img), 0.85, img)
    return np.clip(out, 0, 1)


def semantic_image(lab: np.ndarray) -> np.ndarray:
    img = colorize_semantic(np.maximum(lab, 0))
    img[lab < 0] = 0.85
    return img


def plot_trajectories(stamps: np.ndarray, estimates: Mapping[str, np.ndarray], gt: np.ndarray,
                       frames: Mapping[str, np.ndarray]) -> bytes:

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
    return png_bytes(fig, dpi=100)

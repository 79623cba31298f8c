"""``posenoise memory bench``: is building the memory as fast as the scatter it is made of?

On the frames of a guided tour through an embedded house (rendered once, not timed):

    memory_fps   frames/s of :func:`posenoise.emqa.memory.project_frames` (back-projection,
                 height filter, highest point per cell) plus the ``mean`` (or ``max``) update of
                 :func:`posenoise.emqa.memory.build_memory`, into a ``cells x cells`` map.
    scatter_fps  frames/s of a bare ``scatter_reduce`` (amax) of the same points' features into the
                 same map (:func:`posenoise.emqa.memory.bare_scatter`): every valid point of
                 the same frames, its cell precomputed, nothing else.
    gru_fps      frames/s of the ``gru`` update (``GRUCell(C, D)``, one step per frame), projection
                 included; reported apart (a per-frame recurrence, not a scatter).

The rates are timed in turns (memory, scatter, memory, ...; best of ``repeats``), so machine drift
moves both alike. ``ratio = memory_fps / scatter_fps``.

On a GPU (``device``) the features, the scatter and the updates run there and the projection stays on
the CPU (as ``memory build`` runs it): ``memory_fps`` then includes moving each tour's cell indices to
the device; every timed run ends with a CUDA synchronisation.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch

from posenoise.datasets.houses import generate_house
from posenoise.datasets.navigation import build_navgrid
from posenoise.datasets.render import Camera, Renderer
from posenoise.datasets.scenes import CAMERA_HEIGHT_M
from posenoise.datasets.topdown import map_frame_for_scene
from posenoise.datasets.tours import generate_tour
from posenoise.emqa.memory import bare_scatter, build_memory, crop_frame, project_frames

__all__ = ["bench_memory"]


def _points(depths: torch.Tensor, poses: torch.Tensor, camera: Camera, frame) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per frame ``(pixel index, cell)`` of every valid in-map point under the height filter (numpy,
    independent of :mod:`posenoise.emqa.memory`): the bare scatter's input."""
    proj_all = []
    h, w = depths.shape[1:]
    v, u = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    rx = ((u + 0.5 - w / 2) / camera.fx).ravel()
    ry = ((v + 0.5 - h / 2) / camera.fy).ravel()
    for d, p in zip(depths.numpy().reshape(len(depths), -1).astype(np.float64), poses.numpy()):
        c, s = np.cos(p[2]), np.sin(p[2])
        wx = p[0] + d * (c * rx - s)
        wz = p[1] + d * (-s * rx - c)
        wy = CAMERA_HEIGHT_M - d * ry
        col = np.floor((wx - frame.x_min) / frame.cell_size_m)
        row = np.floor((wz - frame.z_min) / frame.cell_size_m)
        ok = (d > 0) & (wy <= CAMERA_HEIGHT_M + 0.5) & (col >= 0) & (col < frame.cols) & (row >= 0) & (row < frame.rows)
        proj_all.append((np.flatnonzero(ok), (row[ok] * frame.cols + col[ok]).astype(np.int64)))
    return proj_all


def bench_memory(*, size: int = 128, cells: int = 250, cell_size_m: float = 0.05, feature_dim: int = 64,
                 memory_dim: int = 256, frames: int = 64, repeats: int = 5, update: str = "mean",
                 seed: int = 0, device: str = "cpu") -> dict[str, Any]:
    """Measure ``memory_fps``, ``scatter_fps``, their ratio and ``gru_fps`` (module docstring) on
    ``device`` (posenoise.devices.DEVICE_HELP)."""
    from posenoise.devices import resolve_device

    dev = resolve_device(device)
    scene = generate_house(seed)
    grid = build_navgrid(scene)
    tour = generate_tour(scene, grid, spec="emqa", seed=seed)
    camera = Camera(size, size, 90.0)
    r = Renderer(scene, camera)
    idx = np.linspace(0, tour.num_frames - 1, frames).round().astype(int)
    poses = torch.from_numpy(tour.poses[idx].astype(np.float64))
    depths = torch.from_numpy(r.render_many(tour.poses[idx]).depth)
    house = map_frame_for_scene(scene, cell_size_m=cell_size_m)
    frame = crop_frame(house, project_frames(depths, poses, camera, house), cells)
    g = torch.Generator().manual_seed(seed)
    feats = torch.rand(frames, feature_dim, size, size, generator=g)
    pts = _points(depths, poses, camera, frame)
    flat = feats.reshape(frames, feature_dim, -1)
    # the bare scatter's input, gathered beforehand: (N_t, C) features and (N_t,) cells per frame
    bare_in = [(flat[t][:, torch.from_numpy(pix)].T.contiguous().to(dev), torch.from_numpy(cell).to(dev))
               for t, (pix, cell) in enumerate(pts)]
    ncells = frame.rows * frame.cols
    gru = torch.nn.GRUCell(feature_dim, memory_dim).to(dev)
    feats = feats.to(dev)

    def synced(fn):
        def run() -> None:
            fn()
            if dev.type == "cuda":
                torch.cuda.synchronize(dev)
        return run

    def run_memory() -> None:
        build_memory(feats, project_frames(depths, poses, camera, frame), update=update)

    def run_scatter() -> None:
        for f, c in bare_in:
            bare_scatter(f, c, ncells)

    def run_gru() -> None:
        with torch.no_grad():
            build_memory(feats, project_frames(depths, poses, camera, frame), update="gru", gru=gru)

    run_memory, run_scatter, run_gru = synced(run_memory), synced(run_scatter), synced(run_gru)
    best = {"memory": float("inf"), "scatter": float("inf"), "gru": float("inf")}
    run_memory(), run_scatter()  # warm-up
    for _ in range(repeats):
        for name, fn in (("memory", run_memory), ("scatter", run_scatter)):
            t0 = time.perf_counter()
            fn()
            best[name] = min(best[name], time.perf_counter() - t0)
    for _ in range(max(1, repeats // 2)):
        t0 = time.perf_counter()
        run_gru()
        best["gru"] = min(best["gru"], time.perf_counter() - t0)
    memory_fps, scatter_fps = frames / best["memory"], frames / best["scatter"]
    return {"memory_fps": memory_fps, "scatter_fps": scatter_fps, "ratio": memory_fps / scatter_fps,
            "gru_fps": frames / best["gru"], "frames": frames, "image_hw": [size, size], "map_cells": [cells, cells],
            "cell_size_m": cell_size_m, "feature_dim": feature_dim, "memory_dim": memory_dim, "update": update,
            "points_per_frame": float(np.mean([len(c) for _, c in pts])), "threads": torch.get_num_threads(),
            "device": str(dev)}

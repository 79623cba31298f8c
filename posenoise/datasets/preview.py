"""A picture of a scene and a tour: the top-down semantic map with the tour drawn on it, and RGB /
depth / semantic frames from along the tour, side by side."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from posenoise._io import atomic_write_bytes
from posenoise.datasets.navigation import NavGrid
from posenoise.datasets.scenes import CATEGORIES, Scene, SceneError
from posenoise.datasets.topdown import TopDownMaps, map_frame_for_scene, topdown_maps
from posenoise.datasets.tours import Tour
from posenoise.figures import png_bytes

__all__ = ["CATEGORY_COLORS", "colorize_semantic", "house_background", "preview_figure"]

# RGB in [0, 1] per label: 0 void, then EMQA's 12 categories in order.
CATEGORY_COLORS = np.array([
    [0.00, 0.00, 0.00],  # void
    [0.55, 0.34, 0.29],  # shelving
    [0.84, 0.15, 0.16],  # fireplace
    [0.12, 0.47, 0.71],  # bed
    [1.00, 0.50, 0.05],  # table
    [0.17, 0.63, 0.17],  # plant
    [0.58, 0.40, 0.74],  # drawers
    [0.74, 0.74, 0.13],  # counter
    [0.09, 0.75, 0.81],  # cabinet
    [0.97, 0.71, 0.82],  # cushion
    [0.50, 0.80, 1.00],  # sink
    [0.89, 0.47, 0.76],  # sofa
    [0.60, 0.90, 0.45],  # chair
])


def colorize_semantic(labels: np.ndarray) -> np.ndarray:
    """``(H, W)`` labels 0..12 -> ``(H, W, 3)`` float RGB with :data:`CATEGORY_COLORS`."""
    return CATEGORY_COLORS[np.clip(labels, 0, len(CATEGORIES))]


def house_background(scene: Scene, grid: NavGrid, *, cell_size_m: float = 0.05,
                     object_tint: float = 1.0) -> tuple[np.ndarray, tuple[float, float, float, float], TopDownMaps]:
    """The top-down picture every map figure draws on: navigable floor white, walls and clutter grey,
    objects in their category colours (mixed with white by ``1 - object_tint``).

    Returns:
        ``image (rows, cols, 3)`` in [0, 1], its matplotlib ``extent`` (x from left to right, z from
        top to bottom, metres) and the top-down maps it was drawn from.
    """
    frame = map_frame_for_scene(scene, cell_size_m=cell_size_m)
    maps = topdown_maps(scene, frame, samples_per_cell=2)
    image = np.full(frame.shape + (3,), 0.35)
    cells = np.argwhere(np.ones(frame.shape, bool))
    image[grid.is_navigable(frame.map_to_world(cells)).reshape(frame.shape)] = 1.0
    objects = maps.semantic > 0
    image[objects] = (1.0 - object_tint) + object_tint * colorize_semantic(maps.semantic)[objects]
    extent = (frame.x_min, frame.x_min + frame.cols * cell_size_m, frame.z_min + frame.rows * cell_size_m, frame.z_min)
    return image, extent, maps


def preview_figure(scene: Scene, grid: NavGrid, tour: Tour | None, renderer, out: str | os.PathLike, *,
                   num_frames: int = 3, cell_size_m: float = 0.05, rng: np.random.Generator | None = None) -> Path:
    """Write a PNG: the top-down map (navigable floor white, walls and clutter grey, objects in
    category colours, the tour as a line) and ``num_frames`` rows of RGB | depth | semantic frames
    taken at evenly spaced tour poses (marked on the map). With ``rng``, the frames go through
    the renderer's sensor-noise models."""
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    if tour is not None and tour.scene_id != scene.scene_id:
        raise SceneError(f"the tour was recorded in scene {tour.scene_id!r}, not {scene.scene_id!r}")

    image, extent, maps = house_background(scene, grid, cell_size_m=cell_size_m)

    fig = Figure(figsize=(15, 1.0 + 3.2 * max(num_frames, 1)), layout="constrained")  # no pyplot state
    grid_spec = fig.add_gridspec(max(num_frames, 1), 4, width_ratios=[2.2, 1, 1, 1])
    ax_map = fig.add_subplot(grid_spec[:, 0])
    ax_map.imshow(image, extent=extent, interpolation="nearest")
    ax_map.set_xlabel("x (m)")
    ax_map.set_ylabel("z (m)")
    title = f"{scene.scene_id}: {len(scene.rooms)} rooms, {len(scene.instances)} objects"
    picks: list[int] = []
    if tour is not None and tour.num_frames:
        ax_map.plot(tour.poses[:, 0], tour.poses[:, 1], color="k", lw=1.0, alpha=0.8)
        picks = np.linspace(0, tour.num_frames - 1, num_frames + 2)[1:-1].round().astype(int).tolist()
        for k, i in enumerate(picks):
            x, z, yaw = tour.poses[i]
            ax_map.annotate(str(k + 1), (x, z), color="red", fontsize=11, weight="bold")
            ax_map.arrow(x, z, -0.5 * np.sin(yaw), -0.5 * np.cos(yaw), color="red", width=0.04)
        title += f"; tour of {tour.num_steps} {tour.spec} steps"
    for room in scene.rooms:
        cx, cz = room.center
        ax_map.text(cx, cz, room.kind, fontsize=8, ha="center", color="0.2", alpha=0.8)
    ax_map.set_title(title, fontsize=10)
    present = sorted(set(np.unique(maps.semantic).tolist()) - {0})
    ax_map.legend(handles=[Patch(color=CATEGORY_COLORS[c], label=CATEGORIES[c - 1]) for c in present],
                  loc="upper left", bbox_to_anchor=(0.0, -0.06), ncol=4, fontsize=8, frameon=False)
    for k, i in enumerate(picks):
        obs = renderer.render(tour.poses[i], rng=rng)
        panels = [(obs.rgb, "RGB", None), (obs.depth, "depth (m)", "viridis"),
                  (colorize_semantic(obs.semantic), "semantic", None)]
        for j, (img, name, cmap) in enumerate(panels):
            ax = fig.add_subplot(grid_spec[k, j + 1])
            shown = ax.imshow(img, cmap=cmap, interpolation="nearest")
            if cmap is not None:
                fig.colorbar(shown, ax=ax, fraction=0.046)
            ax.set_title(f"{k + 1}: {name}", fontsize=9)
            ax.axis("off")
    return atomic_write_bytes(out, png_bytes(fig, dpi=90))

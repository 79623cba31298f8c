"""Figures of the robustness study: Fig. 7-style trajectories, Fig. 8-style bars, sweep curves, and
qualitative semantic / answer maps. Each function returns PNG bytes (matplotlib's object API, no
global state)."""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np
from matplotlib.figure import Figure

from posenoise.datasets.navigation import build_navgrid
from posenoise.datasets.preview import colorize_semantic, house_background
from posenoise.datasets.scenes import Scene
from posenoise.figures import png_bytes
from posenoise.paper import FIG8_METRICS, FIG8_TITLES

__all__ = ["plot_trajectories", "plot_fig8", "plot_sweep", "plot_qualitative"]

_DPI = 100


def _house_image(scene: Scene) -> tuple[np.ndarray, tuple[float, float, float, float]]:
    image, extent, _ = house_background(scene, build_navgrid(scene), object_tint=0.5)
    return image, extent


def _ellipse(ax, mean: np.ndarray, cov: np.ndarray, color: str, n_sigma: float = 2.0) -> None:
    vals, vecs = np.linalg.eigh(cov)
    t = np.linspace(0, 2 * np.pi, 48)
    pts = (vecs @ (n_sigma * np.sqrt(np.maximum(vals, 0))[:, None] * np.stack([np.cos(t), np.sin(t)]))).T + mean
    ax.plot(pts[:, 0], pts[:, 1], "-", color=color, lw=0.6, alpha=0.8)


def plot_trajectories(scene, gt_poses: np.ndarray, gt_estimates: Mapping[str, np.ndarray], driven_truth: np.ndarray,
                      driven_estimates: Mapping[str, np.ndarray], covariances: np.ndarray | None = None, *,
                      noise: str = "") -> bytes:
    """Left (EMQA's Fig. 7): the GT tour and the VO estimates along it. Right: the path driven with
    actuation noise, dead reckoning, VO and the smoothed estimate with 2-sigma position ellipses."""
    image, extent = _house_image(scene)
    fig = Figure(figsize=(13, 6), layout="constrained")
    axes = fig.subplots(1, 2)
    for ax in axes:
        ax.imshow(image, extent=extent, interpolation="nearest")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("z (m)")
    ax = axes[0]
    ax.plot(gt_poses[:, 0], gt_poses[:, 1], "k-", lw=1.5, label="ground truth")
    for k, (name, p) in enumerate(gt_estimates.items()):
        ax.plot(p[:, 0], p[:, 1], "-", color=f"C{k}", lw=1.0, label=name)
    ax.set_title(f"{scene.scene_id}: VO along the GT tour (EMQA Fig. 7)")
    ax.legend(fontsize=8, loc="lower left")
    ax = axes[1]
    ax.plot(driven_truth[:, 0], driven_truth[:, 1], "k-", lw=1.5, label=f"true path (driven, {noise})")
    names = list(driven_estimates)
    for k, name in enumerate(names):
        p = driven_estimates[name]
        ax.plot(p[:, 0], p[:, 1], "-", color=f"C{k + 2}", lw=1.0, label=name)
    if covariances is not None and names:
        p = driven_estimates[names[-1]]
        for t in np.linspace(0, len(p) - 1, 12).astype(int)[1:]:
            _ellipse(ax, p[t, :2], covariances[t, :2, :2], f"C{len(names) + 1}")
        ax.plot([], [], "-", color=f"C{len(names) + 1}", lw=0.6, label=f"{names[-1]}: 2-sigma")
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])  # ellipses larger than the house are clipped
    ax.set_title("driven with actuation noise: dead reckoning, VO, smoothed")
    ax.legend(fontsize=8, loc="lower left")
    return png_bytes(fig, dpi=_DPI)


def _pct(x, fmt: str = "+.0f") -> str:
    return "n/a" if x is None else f"{format(x, fmt)}%"


def _condition_label(c: str) -> str:
    tr, ev = c.split("/")
    return f"train={tr}\neval={ev}"


def plot_fig8(summary: Mapping[str, Any], eval_names: Sequence[str]) -> bytes:
    """EMQA Fig. 8: per metric, bars of the conditions (mean over seeds, error bar = std), the paper's
    three first, then evaluation on VO and smoothed poses; the % drop and gain annotated."""
    cond = summary["conditions"]
    order = ["GT/GT", "GT/Noise1x", "Noise1x/Noise1x"] + [f"{t}/{e}" for e in eval_names if e.startswith("VO")
                                                           for t in ("GT", "Noise1x")]
    order = [c for c in order if c in cond]
    fig = Figure(figsize=(4.2 * len(FIG8_METRICS), 4.6), layout="constrained")
    axes = fig.subplots(1, len(FIG8_METRICS))
    colors = {"GT/GT": "C0", "GT/Noise1x": "C3", "Noise1x/Noise1x": "C2"}
    for ax, m in zip(axes, FIG8_METRICS):
        means = [100 * cond[c][m]["mean"] for c in order]
        stds = [100 * cond[c][m]["std"] for c in order]
        x = np.arange(len(order))
        ax.bar(x, means, yerr=stds, capsize=3, color=[colors.get(c, "C7" if c.startswith("GT/VO+") or "/VO+" in c
                                                                  else "C1") for c in order])
        ax.set_xticks(x, [c.replace("/", " -> ") for c in order], fontsize=7, rotation=35, ha="right")
        ax.set_xlabel("train poses -> eval poses", fontsize=8)
        ax.set_ylabel("IoU (%)")
        d = summary["metrics"][m]
        sub = []
        if "drop_pct" in d:
            sub.append(f"drop {_pct(d['drop_pct'])} (paper {_pct(d['paper']['drop_pct'])}), "
                       f"gain {_pct(d['gain_pct'])} (paper {_pct(d['paper']['gain_pct'])})")
        if "vo_drop_pct" in d:
            sub.append(f"VO drop {_pct(d['vo_drop_pct'])}, smoothing recovers "
                       f"{_pct(d.get('smoothing_recovered_pct'), '.0f')} of it")
        ax.set_title(FIG8_TITLES[m] + ("\n" + "\n".join(sub) if sub else ""), fontsize=8)
        ax.grid(axis="y", alpha=0.3)
    seeds = next(iter(cond.values()))[FIG8_METRICS[0]]["seeds"] if cond else 0
    fig.suptitle(f"Pose noise and retraining (mean and std over {seeds} seeds)", fontsize=10)
    return png_bytes(fig, dpi=_DPI)


def plot_sweep(rows: Sequence[Mapping[str, Any]]) -> bytes:
    """Downstream scores and the memories' pose RMSE against the noise multiplier, one line per source."""
    kinds = list(dict.fromkeys(r["source"] for r in rows))
    fig = Figure(figsize=(16, 4), layout="constrained")
    axes = fig.subplots(1, len(FIG8_METRICS) + 1)
    for k, kind in enumerate(kinds):
        sel = sorted((r for r in rows if r["source"] == kind), key=lambda r: r["multiplier"])
        m = [r["multiplier"] for r in sel]
        for ax, metric in zip(axes, FIG8_METRICS):
            ax.plot(m, [100 * r[metric] for r in sel], "-o", color=f"C{k}", label=kind)
        axes[-1].plot(m, [r["pose_rmse_m"] for r in sel], "-o", color=f"C{k}", label=kind)
    for ax, metric in zip(axes, FIG8_METRICS):
        ax.set_title(FIG8_TITLES[metric] + " (GT-trained)", fontsize=9)
        ax.set_ylabel("IoU (%)")
    axes[-1].set_title("pose RMSE of the memories", fontsize=9)
    axes[-1].set_ylabel("RMSE (m)")
    for ax in axes:
        ax.set_xlabel("noise multiplier")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    return png_bytes(fig, dpi=_DPI)


def plot_qualitative(examples: Mapping[str, Mapping[str, Any]]) -> bytes:
    """EMQA Fig. 9 and answer maps: one held-out tour's predicted semantic map (top) and LingUNet answer
    (bottom) per condition, beside the ground truth."""
    paper = ["GT/GT", "GT/Noise1x", "Noise1x/Noise1x"]
    names = [n for n in paper if n in examples] + [n for n in examples if n.startswith("GT/VO")]
    if not names:
        fig = Figure(figsize=(4, 2))
        fig.text(0.5, 0.5, "no question to show", ha="center")
        return png_bytes(fig, dpi=_DPI)
    first = examples[names[0]]
    fig = Figure(figsize=(2.6 * (len(names) + 1), 5.6), layout="constrained")
    axes = fig.subplots(2, len(names) + 1, squeeze=False)
    axes[0, 0].imshow(colorize_semantic(first["gt_semantic"]), interpolation="nearest")
    axes[0, 0].set_title("GT semantic map", fontsize=8)
    axes[1, 0].imshow(first["answer"], cmap="gray", interpolation="nearest")
    axes[1, 0].set_title(f"GT answer:\n{first['question']}", fontsize=7)
    for j, name in enumerate(names, start=1):
        ex = examples[name]
        sem = colorize_semantic(ex["semantic"]) * ex["observed"][..., None]
        axes[0, j].imshow(sem, interpolation="nearest")
        axes[0, j].set_title(_condition_label(name).replace("\n", ", "), fontsize=7)
        axes[1, j].imshow(ex["lingunet"], cmap="viridis", vmin=0, vmax=1, interpolation="nearest")
        axes[1, j].set_title("LingUNet answer", fontsize=7)
    for ax in axes.ravel():
        ax.axis("off")
    fig.suptitle(f"held-out tour {first['tour_id']}", fontsize=9)
    return png_bytes(fig, dpi=_DPI)

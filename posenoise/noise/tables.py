"""Noise experiments behind the CLI: EMQA's Table 2 (independent rows) and noise sweeps with plots.

1. Tours: a ``tours make`` directory (with the scenes it was made from), or a generated set.
2. For each (controller, mode, multiplier): the pose source on every tour, seeded per tour.
3. EMQA per-axis RMSE (:func:`posenoise.metrics.emqa_rmse`) and, for the independent mode, the
   closed-form prediction from the noise model's truncated-Gaussian moments
   (:func:`posenoise.noise.poses.expected_independent_rmse`).
"""

from __future__ import annotations

import os
from typing import Any, Sequence

import numpy as np
from matplotlib.figure import Figure

from posenoise._io import atomic_write_bytes
from posenoise.config import seed_stream
from posenoise.datasets.preview import house_background
from posenoise.datasets.tour_sets import TourSet, generate_tour_set, load_tour_set
from posenoise.datasets.tours import TourError
from posenoise.figures import png_bytes
from posenoise.metrics import emqa_rmse
from posenoise.noise.actuation import CONTROLLERS, ROBOTS, ActuationNoiseError, LoCoBotNoise
from posenoise.noise.poses import MODES, PoseNoiseError, apply_mode, expected_independent_rmse
from posenoise.paper import PAPER_NOISE_NOTE, PAPER_TABLE2_BY_KEY
from posenoise.parallel import map_tasks, parse_executor
from posenoise.progress import progress_bar
from posenoise.runs import open_run

__all__ = ["noise_table", "noise_sweep", "parse_multipliers"]


def parse_multipliers(text: str | Sequence[float]) -> list[float]:
    """``"0,0.5,1"`` -> ``[0.0, 0.5, 1.0]``; every multiplier must be a number >= 0."""
    items = text.split(",") if isinstance(text, str) else list(text)
    out = []
    for item in items:
        try:
            value = float(item)
        except (TypeError, ValueError):
            raise ActuationNoiseError(f"must be numbers separated by commas. Got {item!r}", param="multipliers") from None
        if not (value >= 0 and np.isfinite(value)):
            raise ActuationNoiseError(f"noise multipliers must be >= 0. Got {value}")
        out.append(value)
    if not out:
        raise ActuationNoiseError("needs at least one value", param="multipliers")
    if len(set(out)) != len(out):
        raise ActuationNoiseError(f"lists a value twice: {out}", param="multipliers")
    return out


def _evaluate(ts: TourSet, noise: LoCoBotNoise, mode: str, seed: int) -> tuple[dict[str, Any], list]:
    rngs = [np.random.default_rng(s) for s in seed_stream(seed, "noise").spawn(len(ts.tours))]
    results = [apply_mode(mode, t, g, noise, rng) for t, g, rng in zip(ts.tours, ts.grids, rngs)]
    r = emqa_rmse([x.truth for x in results], [x.estimate for x in results])
    row = {"method": f"noise_{noise.multiplier:g}x_{mode}", "robot": noise.robot, "controller": noise.controller,
           "mode": mode, "multiplier": noise.multiplier, "rmse_x": r.x_m, "rmse_z": r.z_m,
           "rmse_heading": r.heading_rad, "rmse_heading_deg": float(np.degrees(r.heading_rad)),
           "steps": int(sum(t.num_steps for t in ts.tours)), "tours": r.tours,
           "collisions": int(sum(int(x.collisions.sum()) for x in results)),
           "forward_fraction": float(np.mean(np.concatenate([t.actions == 1 for t in ts.tours])))}
    paper = PAPER_TABLE2_BY_KEY.get(row["method"]) if (noise.robot, noise.controller) == ("LoCoBot", "ILQR") else None
    if paper is not None:
        row.update(paper_rmse_x=paper["rmse_x"], paper_rmse_z=paper["rmse_z"])
    if mode == "independent":
        px, pz, ph = expected_independent_rmse(ts.tours, noise)
        row.update(predicted_rmse_x=px, predicted_rmse_z=pz, predicted_rmse_heading=ph,
                   rel_diff_x=abs(r.x_m - px) / px if px > 0 else 0.0, rel_diff_z=abs(r.z_m - pz) / pz if pz > 0 else 0.0)
    return row, results


def _check(robot: str, controllers: Sequence[str], modes: Sequence[str]) -> None:
    if robot not in ROBOTS:
        raise ActuationNoiseError(f"unknown robot {robot!r}; expected one of {', '.join(ROBOTS)}")
    for c in controllers:
        if c not in CONTROLLERS:
            raise ActuationNoiseError(f"unknown controller {c!r}; expected one of {', '.join(CONTROLLERS)}")
    for m in modes:
        if m not in MODES:
            raise PoseNoiseError(f"unknown pose-noise mode {m!r}; expected one of {', '.join(MODES)}")


def _tour_set(tours_dir, scenes_dir, generated: int, seed: int) -> TourSet:
    if seed < 0:
        raise ActuationNoiseError(f"must be >= 0. Got {seed}", param="seed")
    if tours_dir is not None:
        return load_tour_set(tours_dir, scenes_dir=scenes_dir)
    if scenes_dir is not None:
        raise TourError("goes with `tours_dir` (the scenes those tours were made in)", param="scenes_dir")
    return generate_tour_set(generated, seed)


def noise_table(out: str | os.PathLike, *, tours_dir: str | os.PathLike | None = None,
                scenes_dir: str | os.PathLike | None = None, multipliers: Sequence[float] = (0.5, 1.0),
                robot: str = "LoCoBot", controller: str = "ILQR", mode: str = "independent", seed: int = 0,
                generated: int = 20, force: bool = False) -> list[dict[str, Any]]:
    """Table 2's noise rows: one row per multiplier, the paper's values under ``paper``."""
    _check(robot, [controller], [mode])
    multipliers = parse_multipliers(multipliers)
    noises = [LoCoBotNoise(robot, controller, m) for m in multipliers]
    ts = _tour_set(tours_dir, scenes_dir, generated, seed)  # reads and checks all input first
    run = open_run(out, experiment="noise_table", force=force, tours=ts.source, robot=robot, controller=controller,
                   mode=mode, multipliers=multipliers, seed=seed)
    rows = [_evaluate(ts, noise, mode, seed)[0] for noise in noises]
    run.write_results(rows, paper={**PAPER_TABLE2_BY_KEY, "note": PAPER_NOISE_NOTE})
    return rows


def noise_sweep(out: str | os.PathLike, *, tours_dir: str | os.PathLike | None = None,
                scenes_dir: str | os.PathLike | None = None,
                multipliers: Sequence[float] = (0.0, 0.25, 0.5, 1.0, 1.5, 2.0), robot: str = "LoCoBot",
                controllers: Sequence[str] = CONTROLLERS, modes: Sequence[str] = ("independent", "dead_reckoning"),
                seed: int = 0, generated: int = 20, force: bool = False, progress: bool = True,
                executor: str = "local") -> list[dict[str, Any]]:
    """RMSE over multipliers x controllers x modes; ``results.json``, ``rmse_vs_multiplier.png`` and
    ``trajectories.png`` (GT against noisy trajectories of the first tour on its top-down map).
    ``executor``: the grid's points here, one after the other, or as Ray tasks side by side
    (:func:`posenoise.parallel.parse_executor`); each point draws from its own seeded streams, so the
    rows are the same either way."""
    _check(robot, controllers, modes)
    where, _ = parse_executor(executor)  # checked before anything is read or written
    multipliers = parse_multipliers(multipliers)
    ts = _tour_set(tours_dir, scenes_dir, generated, seed)
    run = open_run(out, experiment="noise_sweep", force=force, tours=ts.source, robot=robot,
                   controllers=list(controllers), modes=list(modes), multipliers=multipliers, seed=seed)
    rows, examples = [], {}
    combos = [(c, md, m) for c in controllers for md in modes for m in multipliers]
    if where == "local":
        done = [_evaluate(ts, LoCoBotNoise(robot, c, m), md, seed)
                for c, md, m in progress_bar(combos, desc="sweep", enabled=progress)]
    else:
        done = map_tasks(_evaluate, [(ts, LoCoBotNoise(robot, c, m), md, seed) for c, md, m in combos], executor)
    for (c, md, m), (row, results) in zip(combos, done):
        rows.append(row)
        if m == max(multipliers):
            examples[(c, md)] = results[0]
    atomic_write_bytes(run.artifact("rmse_vs_multiplier.png"), _plot_sweep(rows, controllers, modes))
    atomic_write_bytes(run.artifact("trajectories.png"), _plot_trajectories(ts, examples, max(multipliers)))
    run.write_results(rows, paper={**PAPER_TABLE2_BY_KEY, "note": PAPER_NOISE_NOTE})
    return rows


def _plot_sweep(rows: list[dict], controllers: Sequence[str], modes: Sequence[str]) -> bytes:
    fig = Figure(figsize=(10, 4), layout="constrained")
    axes = fig.subplots(1, len(modes), squeeze=False)[0]
    for ax, mode in zip(axes, modes):
        for k, c in enumerate(controllers):
            sel = [r for r in rows if r["controller"] == c and r["mode"] == mode]
            m = [r["multiplier"] for r in sel]
            ax.plot(m, [r["rmse_x"] for r in sel], "-o", color=f"C{k}", label=f"{c} x")
            ax.plot(m, [r["rmse_z"] for r in sel], "--s", color=f"C{k}", label=f"{c} z", alpha=0.7)
        if mode == "independent":
            ax.plot([0.5, 1.0], [0.068, 0.090], "k*", ms=10, label="EMQA Table 2 (x)")
        ax.set_title(f"{mode}: EMQA per-axis RMSE")
        ax.set_xlabel("noise multiplier")
        ax.set_ylabel("RMSE (m)")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    return png_bytes(fig, dpi=100)


def _plot_trajectories(ts: TourSet, examples: dict, multiplier: float) -> bytes:
    scene, grid, tour = ts.scenes[0], ts.grids[0], ts.tours[0]
    image, extent, _ = house_background(scene, grid)
    modes = sorted({md for _, md in examples})
    fig = Figure(figsize=(6 * len(modes), 5.5), layout="constrained")
    axes = fig.subplots(1, len(modes), squeeze=False)[0]
    for ax, mode in zip(axes, modes):
        ax.imshow(image, extent=extent, interpolation="nearest")
        ax.plot(tour.poses[:, 0], tour.poses[:, 1], "k-", lw=1.2, label="GT tour")
        for k, ((c, md), res) in enumerate(sorted(examples.items())):
            if md != mode:
                continue
            if md == "dead_reckoning":
                # The estimate integrates the commands (close to the GT tour); the agent's true
                # path is where the noisy open-loop execution really took it.
                ax.plot(res.truth[:, 0], res.truth[:, 1], "-", color=f"C{k}", lw=0.9, label=f"{c}: true noisy path")
            else:
                ax.plot(res.estimate[:, 0], res.estimate[:, 1], ".", color=f"C{k}", ms=1.5, label=f"{c}: estimates")
        ax.set_title(f"{scene.scene_id}, {mode}, noise {multiplier:g}x")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("z (m)")
        ax.legend(fontsize=7, loc="lower left", markerscale=4)
    return png_bytes(fig, dpi=100)

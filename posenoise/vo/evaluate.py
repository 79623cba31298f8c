"""``posenoise vo eval``: the egomotion rows of EMQA's Table 2 and their baselines, on tours.

For each tour the *true path* is the tour's GT poses, or, with ``actuation_noise``, the path the
agent really takes when it executes the tour's actions open loop with that noise (the realistic
case: :func:`posenoise.noise.poses.dead_reckoning`'s truth, noise from ``seed_stream(seed,
"noise")``). Frames are rendered along the true path at each model set's input size, clean by
default; with ``sensor_noise`` a learned row's frames carry sensor noise (``"trained"``: the noise
its models were trained with, as recorded in their files; a spec such as ``"challenge"``: that
noise for every learned row), drawn per tour from ``seed_stream(seed, "sensor:<spec>")`` (dead
reckoning and Open3D keep the clean frames). Estimators, all started from the first true pose:

    Egomotion (re-trained)    the models of ``--models`` (trained on the tours' spec, emqa)
    Egomotion (pre-trained)   the models of ``--models-pretrained`` (trained on the pointnav spec,
                              applied zero-shot: EMQA's use of PointNav-VO's released models)
    <label>                   any ``--compare LABEL=DIR`` model set
    <label> + TTA (swap)      with ``tta_swap``: test-time augmentation by the swapped turn only
    <label> + Open3D          with ``refine``: each learned row's predictions refined by Open3D's
                              odometry on the row's own frames, started from the prediction and kept
                              within a gate of it (``+ TTA + Open3D`` refines the TTA predictions)
    Dead reckoning            the commanded motions integrated (knows no collision or noise)
    Zero motion               every pose the first true pose: a VO that reports no motion. The
                              RMSE of an estimate that stays put is the tour's own spread about its
                              start, the scale against which a badly wrong VO's RMSE saturates (an
                              estimate that strays as far as the tour, in any direction, scores
                              about as much): a stand-in near it has lost the path, not measured it
    Open3D RGB-D odometry     ``compute_rgbd_odometry`` between consecutive frames (at the
                              re-trained models' input size), projected to SE(2)
    Open3D RGB-D odometry, WxH   the same on clean frames rendered at W x H, one row per
                              ``open3d_sizes`` entry: what a geometric method measures from
                              frames of each resolution

Metrics per estimator (``results.json`` rows): ``rmse_x``, ``rmse_z`` (m) and ``rmse_heading``
(rad), EMQA protocol (:func:`posenoise.metrics.emqa_rmse`: per-tour RMSE over every pose, then the
mean over tours); ``ate_m``: the mean over tours of the RMSE of the position error (no alignment:
every estimate starts at the true first pose); ``step_trans_mae_m`` / ``step_rot_mae_rad``: the
mean absolute error of the per-step motion (translation norm of the delta error, wrapped yaw);
``step_trans_median_m`` / ``step_rot_median_rad``: their medians (a method that is exact on most
steps and fails on a few, like photometric odometry facing a bare wall, has a small median and a
large mean); ``drift_pct``: the mean over tours of the final position error in % of the true path's
length (the drift rate odometry papers quote); per action (``forward``, ``left``, ``right``):
``<action>_trans_cm`` / ``<action>_rot_deg``, the per-step errors of that action's steps, and
``<action>_steps``. ``table.csv`` and ``table.tex`` (a LaTeX ``tabular``, for papers; the csv for
spreadsheets and evo-style tooling) hold the same table: one line per method with those columns.
``trajectories.png`` draws the true path against each estimate (EMQA's Fig. 7).
"""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from posenoise.config import seed_stream
from posenoise.datasets.agent import Action, get_spec
from posenoise.datasets.render import Camera, Renderer
from posenoise.datasets.tour_sets import crop_tour, load_tour_set
from posenoise.figures import png_bytes
from posenoise.geometry import between, integrate, wrap_angle
from posenoise.metrics import emqa_rmse
from posenoise.noise.actuation import LoCoBotNoise
from posenoise.noise.poses import commanded_trajectory, dead_reckoning
from posenoise.noise.sensors import parse_sensor_noise
from posenoise.paper import PAPER_TABLE2
from posenoise.progress import progress_bar
from posenoise.runs import open_run
from posenoise.vo.classical import rgbd_odometry_deltas
from posenoise.vo.predict import (VOSet, add_sensor_noise, frame_sensor_noise, load_vo_set, refine_gate,
                                  refined_deltas, resample_frames, vo_trajectory)
from posenoise.vo.train import VOTrainError

__all__ = ["PAPER_EGOMOTION", "ZERO_ROW", "seeds_body", "STEP_ACTIONS", "TABLE_COLUMNS", "trajectory_metrics", "table_lines", "latex_table",
           "mean_std_text", "seed_row", "odometry_size", "evaluate_vo"]

PAPER_EGOMOTION = {k: PAPER_TABLE2[k] for k in ("Egomotion (re-trained)", "Egomotion (pre-trained)")}
STEP_ACTIONS = {"forward": int(Action.MOVE_FORWARD), "left": int(Action.TURN_LEFT), "right": int(Action.TURN_RIGHT)}
"""The actions whose per-step errors are reported on their own (``stop`` has no motion to measure)."""
OPEN3D_ROW = "Open3D RGB-D odometry"
ZERO_ROW = "Zero motion"
"""The row of an estimate that never moves (every pose the first true pose)."""
REFINED_SUFFIX = " + Open3D"
"""The label suffix of a learned row refined by Open3D's odometry (:func:`posenoise.vo.predict.refined_deltas`)."""
SWAP_TTA_SUFFIX = " + TTA (swap)"
"""The label suffix of a learned row predicted with the swap-only test-time augmentation
(:func:`posenoise.vo.predict.tta_delta` with ``mirror=False``)."""
MIN_OPEN3D_SIDE = 16  # Open3D's default odometry pyramid has 3 levels: 4 px a side at the coarsest


def trajectory_metrics(truths: Sequence[np.ndarray], estimates: Sequence[np.ndarray],
                       actions: Sequence[np.ndarray] | None = None) -> dict[str, Any]:
    """The metrics of the module docstring for matching lists of ``(N_k, 3)`` poses.

    ``actions``: the ``(N_k - 1,)`` action ids of each tour's steps; with them the per-action
    errors are added (an action no tour took reports None and 0 steps)."""
    r = emqa_rmse(truths, estimates)
    ate, drift, step_t, step_r = [], [], [], []
    for g, e in zip(truths, estimates):
        ate.append(float(np.sqrt(np.mean(np.sum((e[:, :2] - g[:, :2]) ** 2, axis=1)))))
        length = float(np.sum(np.linalg.norm(np.diff(g[:, :2], axis=0), axis=1)))
        drift.append(100.0 * float(np.linalg.norm(e[-1, :2] - g[-1, :2])) / length if length > 0 else float("nan"))
        d = between(e[:-1], e[1:]) - between(g[:-1], g[1:])
        step_t.append(np.linalg.norm(d[:, :2], axis=1))
        step_r.append(np.abs(wrap_angle(d[:, 2])))
    t_all, r_all = np.concatenate(step_t), np.concatenate(step_r)
    out = {"rmse_x": r.x_m, "rmse_z": r.z_m, "rmse_heading": r.heading_rad, "ate_m": float(np.mean(ate)),
           "drift_pct": float(np.nanmean(drift)) if np.isfinite(drift).any() else None,
           "step_trans_mae_m": float(np.mean(t_all)), "step_rot_mae_rad": float(np.mean(r_all)),
           "step_trans_median_m": float(np.median(t_all)), "step_rot_median_rad": float(np.median(r_all))}
    if actions is not None:
        acts = np.concatenate([np.asarray(a, dtype=np.int64).reshape(-1) for a in actions])
        if acts.shape != t_all.shape:
            raise VOTrainError(f"actions give {acts.size} steps, the trajectories {t_all.size}")
        for name, aid in STEP_ACTIONS.items():
            sel = acts == aid
            n = int(sel.sum())
            out[f"{name}_trans_cm"] = float(100.0 * t_all[sel].mean()) if n else None
            out[f"{name}_rot_deg"] = float(np.degrees(r_all[sel].mean())) if n else None
            out[f"{name}_steps"] = n
    return out


TABLE_COLUMNS = (("method", "method", None), ("rmse_x", "RMSE x (m)", 1.0), ("rmse_z", "RMSE z (m)", 1.0),
                 ("rmse_heading", "heading (deg)", math.degrees(1.0)), ("ate_m", "ATE (m)", 1.0),
                 ("drift_pct", "drift (%)", 1.0), ("step_trans_mae_m", "step (cm)", 100.0),
                 ("step_rot_mae_rad", "step (deg)", math.degrees(1.0)),
                 *((f"{a}_{k}", f"{a} ({u})", 1.0) for a in STEP_ACTIONS for k, u in (("trans_cm", "cm"),
                                                                                      ("rot_deg", "deg"))))
"""``table.csv`` / ``table.tex`` columns: (result key, heading, factor from the key's unit to the heading's)."""
CSV_NAMES = {"rmse_x": "rmse_x_m", "rmse_z": "rmse_z_m", "rmse_heading": "rmse_heading_deg",
             "step_trans_mae_m": "step_trans_mae_cm", "step_rot_mae_rad": "step_rot_mae_deg"}
"""``table.csv``'s column names where the result key's unit is not the table's (the others are the keys):
each name says the unit of the numbers under it."""


def table_lines(rows: Sequence[dict[str, Any]]) -> list[list[Any]]:
    """The table of the module docstring: a line per row, in :data:`TABLE_COLUMNS`' units."""
    out = []
    for r in rows:
        line: list[Any] = []
        for key, _, factor in TABLE_COLUMNS:
            v = r.get(key)
            line.append(v if factor is None or v is None else float(v) * factor)
        out.append(line)
    return out


def _tex(text: str) -> str:
    for a, b in (("\\", r"\textbackslash{}"), ("&", r"\&"), ("%", r"\%"), ("_", r"\_"), ("#", r"\#")):
        text = text.replace(a, b)
    return text


def mean_std_text(r: dict[str, Any], key: str, scale: float = 1.0, digits: int = 3, sep: str = " +- ") -> str:
    """``r[key]`` as text, times ``scale``; ``mean<sep>std`` for a row over several seeds; ``-`` when absent."""
    v = r.get(key)
    if v is None:
        return "-"
    sd = r.get(f"{key}_std")
    return f"{v * scale:.{digits}f}" + (f"{sep}{sd * scale:.{digits}f}" if sd is not None and r.get("seeds", 1) > 1 else "")


def _several_seeds(rows: Sequence[dict[str, Any]], line: list[Any]) -> bool:
    """Whether the row of ``line`` is a row over more than one seed (its cells then read mean +- std)."""
    return any(r.get("method") == line[0] and r.get("seeds", 1) > 1 for r in rows)


def latex_table(rows: Sequence[dict[str, Any]], *, digits: int = 3) -> str:
    """``table.tex``: a booktabs ``tabular`` of :func:`table_lines` (numbers to ``digits`` decimals; ``--``
    for a value a row does not have; ``mean $\\pm$ std`` for a row over several seeds)."""
    heads = [_tex(h) for _, h, _ in TABLE_COLUMNS]
    body = []
    keys = [k for k, _, _ in TABLE_COLUMNS]
    stds = table_lines([{k: r.get(f"{k}_std") for k in keys} for r in rows])
    for line, sd in zip(table_lines(rows), stds):
        cells = [_tex(str(line[0]))] + [
            "--" if v is None or not np.isfinite(v) else
            f"{v:.{digits}f}" + ("" if e is None or not _several_seeds(rows, line) else f" $\\pm$ {e:.{digits}f}")
            for v, e in zip(line[1:], sd[1:])]
        body.append(" & ".join(cells) + r" \\")
    return "\n".join([r"\begin{tabular}{l" + "r" * (len(heads) - 1) + "}", r"\toprule", " & ".join(heads) + r" \\",
                      r"\midrule", *body, r"\bottomrule", r"\end{tabular}"]) + "\n"


def seed_row(per_seed: list[dict[str, Any]]) -> dict[str, Any]:
    """A trained row over its seeds: each number the mean over seeds, ``<key>_std`` its standard
    deviation (ddof 1; 0 for one seed), ``seeds`` the count and ``per_seed`` every seed's metrics."""
    row: dict[str, Any] = {}
    for k, v in per_seed[0].items():
        vals = [p[k] for p in per_seed]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or any(x is None for x in vals):
            row[k] = v if all(x == v for x in vals) else None
            continue
        a = np.asarray(vals, dtype=np.float64)
        row[k] = float(a.mean()) if not isinstance(v, int) or not np.all(a == a[0]) else v
        if not isinstance(v, int):
            row[f"{k}_std"] = float(a.std(ddof=1)) if a.size > 1 else 0.0
    row["seeds"] = len(per_seed)
    row["per_seed"] = per_seed
    return row


def _as_dirs(value) -> list:
    return [value] if isinstance(value, (str, os.PathLike)) else list(value)


def _load_groups(models, pretrained, compare, tta: bool, label: str, refine: bool = False,
                 tta_swap: bool = False, device: str = "cpu") -> list[tuple[str, list[VOSet]]]:
    """``(row label, model sets: one per seed)`` of each learned row, then the ``+ TTA`` rows, the
    ``+ TTA (swap)`` rows, then the ``+ Open3D`` rows (with ``tta``: ``+ TTA + Open3D``, refining the TTA
    predictions)."""
    groups: list[tuple[str, list[VOSet]]] = [(label, [load_vo_set(d, device=device) for d in _as_dirs(models)])]
    if pretrained is not None:
        groups.append(("Egomotion (pre-trained)", [load_vo_set(d, device=device) for d in _as_dirs(pretrained)]))
    for label, path in compare:
        taken = {g for g, _ in groups} | {"Dead reckoning", ZERO_ROW}
        if label in taken or label.startswith(OPEN3D_ROW):
            raise VOTrainError(f"row label {label!r} is taken (a learned row's, or a reference row's: dead reckoning, "
                               f"{ZERO_ROW.lower()}, Open3D); give the compared models another", param="compare")
        groups.append((label, [load_vo_set(d, device=device) for d in _as_dirs(path)]))
    base = list(groups)
    if tta:
        groups += [(f"{label} + TTA", [dataclasses.replace(s, tta=True) for s in ss]) for label, ss in base]
    if tta_swap:
        groups += [(f"{label}{SWAP_TTA_SUFFIX}", [dataclasses.replace(s, tta=True, tta_mirror=False) for s in ss])
                   for label, ss in base]
    if refine:
        groups += [(f"{label}{' + TTA' if tta else ''}{REFINED_SUFFIX}",
                    [dataclasses.replace(s, tta=tta, refine=True) for s in ss]) for label, ss in base]
    for label, ss in groups:
        if not ss:
            raise VOTrainError(f"row {label!r} has no models directory")
        for s in ss:
            if s.refine:  # the gate needs each model's validation errors: say so before anything runs
                refine_gate(s, np.asarray(sorted(s.models)))
        if len({s.input_hw for s in ss}) > 1 or len({s.hfov_deg for s in ss}) > 1:
            raise VOTrainError(f"row {label!r}: its models directories differ in input size or camera "
                               f"({', '.join(str(s.files['forward'].parent.parent) for s in ss)})")
    return groups


def _trained_fields(s: VOSet, view: tuple[int, int], hfov_deg: float) -> dict[str, Any]:
    """What a learned row records of its models and of the frames it saw."""
    return {"trained_spec": s.spec, "trained_actuation_noise": s.actuation_noise, "input_hw": list(s.input_hw),
            "trained_on": s.trained_on,
            "frames": f"rendered at {view[1]}x{view[0]} (W x H), {hfov_deg:g} deg" + (
                "" if view == s.input_hw else f", resized to the models' {s.input_hw[1]}x{s.input_hw[0]} "
                                              f"({s.hfov_deg:g} deg camera)")}


def seeds_body(per_seed: list[dict[str, Any]], crop: bool) -> dict[str, Any]:
    """A learned row's metrics over its seeds (:func:`seed_row`), the crop's likewise (``per_seed``: each
    seed's metrics, with ``models`` and, with ``crop``, ``crop``)."""
    body = seed_row([{k: v for k, v in p.items() if k not in ("models", "crop")} for p in per_seed])
    body["per_seed"] = per_seed
    if crop:
        c = seed_row([p["crop"] for p in per_seed])
        c.pop("per_seed")
        body["crop"] = c
    return body


def _render_frames(scene, view: tuple[tuple[int, int], str | None], truth: np.ndarray, hfov_deg: float,
                   seq: np.random.SeedSequence | None) -> tuple[np.ndarray, np.ndarray]:
    """``(rgb (T, H, W, 3), depth (T, H, W))`` along ``truth`` at ``view = ((H, W), sensor-noise text or
    None)``; with noise, every frame draws from one generator seeded by ``seq``."""
    hw, text = view
    r = Renderer(scene, Camera(hw[1], hw[0], hfov_deg))
    f = r.render_many(truth)
    rgb, depth = f.rgb, f.depth
    return (rgb, depth) if seq is None else add_sensor_noise(rgb, depth, text, np.random.default_rng(seq))


def _views(groups, hfov_deg: float, sensor_noise: str | None) -> dict[str, tuple[tuple[int, int], str | None]]:
    """Each learned row's frames: ``(render (H, W), sensor-noise text or None)``. A set trained on this
    camera sees frames rendered at its input size; a set of another camera (the challenge2020 set-up)
    sees this camera's frames, rendered square at its larger input side and resized to its input
    (:func:`posenoise.vo.predict.resample_frames`)."""
    return {label: (ss[0].render_hw(hfov_deg), frame_sensor_noise(sensor_noise, ss[0])) for label, ss in groups}


def _learned(groups, views, refine_views, frames, tour, truth, hfov_deg: float, est, kept_steps,
             corrections) -> None:
    """Append each learned row's (and seed's) trajectory along one tour to ``est``; a refined row reads
    the odometry's frames of ``refine_views`` (their depth through its ``corrections`` entry, if not None)
    and counts its kept steps in ``kept_steps``."""
    for label, ss in groups:
        rendered = frames[views[label]]
        rgb, depth = resample_frames(*rendered, ss[0].input_hw)
        if label in refine_views:  # the odometry's frames, their depth corrected once for every seed
            odo_rgb, odo_depth = frames[refine_views[label]]
            if corrections[label] is not None:
                odo_depth = np.stack([corrections[label][1](d) for d in odo_depth])
        for j, s in enumerate(ss):
            if not s.refine:
                est[(label, j)].append(vo_trajectory(s, rgb, depth, tour.actions, truth[0]))
                continue
            hw = refine_views[label][0]
            res = refined_deltas(s, odo_rgb, odo_depth, tour.actions, Camera(hw[1], hw[0], hfov_deg),
                                 model_frames=(rgb, depth))  # already at the models' input, raw depth
            est[(label, j)].append(integrate(res.deltas, start=truth[0]))
            kept = kept_steps.setdefault(label, [0, 0])
            kept[0] += int(res.success.sum())
            kept[1] += int(np.isin(np.asarray(tour.actions), list(s.models)).sum())


def _estimate(ts, tours, groups, views, *, noise, seed: int, max_steps: int | None,
              o3d_views: dict[str, tuple[int, int]], hfov_deg: float, progress: bool,
              refine_views: dict[str, tuple[tuple[int, int], str | None]], corrections):
    """Every estimator along every tour: ``(tours, truths, step actions, estimates by row (learned rows by
    (label, seed index)), (steps, metres) per tour, Open3D row -> [failures, pairs], refined row ->
    [steps whose odometry was kept, moving steps])``. ``o3d_views``: each Open3D row's clean render size
    ``(H, W)``; ``refine_views``: each refined row's odometry frames, like ``views``; ``corrections``:
    each refined row's depth correction or None (:func:`_depth_corrections`)."""
    rngs = [np.random.default_rng(s) for s in seed_stream(seed, "noise").spawn(len(tours))]
    learned = [(label, j) for label, ss in groups for j in range(len(ss))]
    est: dict[Any, list[np.ndarray]] = {key: [] for key in learned + ["Dead reckoning", ZERO_ROW, *o3d_views]}
    truths, step_actions, lengths, cut_tours = [], [], [], []
    o3d = {name: [0, 0] for name in o3d_views}
    kept_steps: dict[str, list[int]] = {}  # a refined row -> [steps whose odometry was kept, moving steps]
    frame_views = set(views.values()) | set(refine_views.values()) | {(hw, None) for hw in o3d_views.values()}
    sensor_seeds = {text: seed_stream(seed, f"sensor:{text}").spawn(len(tours))
                    for text in sorted({t for _, t in frame_views if t is not None})}
    for k, tour in enumerate(progress_bar(tours, desc="tours", enabled=progress)):
        if max_steps is not None and tour.num_steps > max_steps:
            tour = crop_tour(tour, max_steps)
        cut_tours.append(tour)
        truth = dead_reckoning(tour, ts.grids[k], noise, rngs[k]).truth if noise is not None else tour.poses
        truths.append(truth)
        step_actions.append(np.asarray(tour.actions))
        lengths.append((tour.num_steps, float(np.sum(np.linalg.norm(np.diff(truth[:, :2], axis=0), axis=1)))))
        frames = {view: _render_frames(ts.scenes[k], view, truth, hfov_deg,
                                       None if view[1] is None else sensor_seeds[view[1]][k])
                  for view in sorted(frame_views, key=str)}
        _learned(groups, views, refine_views, frames, tour, truth, hfov_deg, est, kept_steps, corrections)
        est["Dead reckoning"].append(commanded_trajectory(tour.actions, tour.spec, truth[0]))
        est[ZERO_ROW].append(np.repeat(truth[:1], len(truth), axis=0))
        for name, hw in o3d_views.items():
            res = rgbd_odometry_deltas(*frames[(hw, None)], tour.actions, Camera(hw[1], hw[0], hfov_deg), tour.spec)
            est[name].append(integrate(res.deltas, start=truth[0]))
            o3d[name][0] += res.failures
            o3d[name][1] += tour.num_steps
    return cut_tours, truths, step_actions, est, lengths, o3d, kept_steps


def odometry_size(size, what: str) -> tuple[int, int]:
    """``(H, W)`` of frames for Open3D's odometry, checked: two integers, at least :data:`MIN_OPEN3D_SIDE`."""
    try:
        h, w = (int(v) for v in size)
    except (TypeError, ValueError):
        raise VOTrainError(f"{what}: each entry is an (H, W) pair of integers. Got {size!r}") from None
    if min(h, w) < MIN_OPEN3D_SIDE:
        raise VOTrainError(f"{what}: Open3D's odometry pyramid needs at least {MIN_OPEN3D_SIDE} px a side. "
                           f"Got {w}x{h} (W x H)")
    return h, w


def _refine_views(groups, views, refine_hw) -> dict[str, tuple[tuple[int, int], str | None]]:
    """Each refined row's odometry frames: rendered at ``refine_hw`` ``(H, W)`` (None: the row's own
    render size), with the row's sensor noise."""
    refine_hw = None if refine_hw is None else odometry_size(refine_hw, "`refine_hw`")
    return {label: (refine_hw or views[label][0], views[label][1]) for label, ss in groups if ss[0].refine}


def _depth_corrections(refine_views, raw_depth: bool) -> dict[str, Any]:
    """Each refined row's depth correction of its odometry frames, ``(depth model name, correction)``: the
    calibration of their depth model (:meth:`posenoise.noise.sensors.SensorNoise.depth_correction`;
    Redwood's table); None for clean frames, a depth model without one, or ``raw_depth``."""
    out = {}
    for label, (_, text) in refine_views.items():
        noise = None if raw_depth or text is None else parse_sensor_noise(text)
        fn = None if noise is None else noise.depth_correction()
        out[label] = None if fn is None else (noise.depth[0], fn)
    return out


def _o3d_views(groups, views, open3d: bool, open3d_sizes) -> dict[str, tuple[int, int]]:
    """The Open3D rows and their render sizes ``(H, W)``: the main row's frames (``open3d``) and each
    of ``open3d_sizes`` (``(H, W)`` pairs, at least :data:`MIN_OPEN3D_SIDE` a side)."""
    out = {OPEN3D_ROW: views[groups[0][0]][0]} if open3d else {}
    for size in open3d_sizes:
        h, w = odometry_size(size, "`open3d_sizes`")
        out.setdefault(f"{OPEN3D_ROW}, {w}x{h}", (h, w))
    return out


def evaluate_vo(out: str | os.PathLike, *, models, tours_dir: str | os.PathLike,
                scenes_dir: str | os.PathLike | None = None, pretrained=None,
                compare: Sequence[tuple[str, Any]] = (), actuation_noise: LoCoBotNoise | None = None,
                seed: int = 0,
                max_tours: int | None = None, max_steps: int | None = None, crop_steps: int | None = None,
                open3d: bool = True, open3d_sizes: Sequence[tuple[int, int]] = (), hfov_deg: float = 90.0,
                tta: bool = False, tta_swap: bool = False, refine: bool = False,
                refine_hw: tuple[int, int] | None = None, refine_raw_depth: bool = False,
                force: bool = False, label: str = "Egomotion (re-trained)",
                sensor_noise: str | None = None, progress: bool = True, device: str = "cpu") -> list[dict[str, Any]]:
    """Run the evaluation of the module docstring into ``out``; returns the result rows.

    ``models``, ``pretrained`` and each ``compare`` entry's second element are a models directory or
    a list of them: the same recipe trained with different seeds, one row with the mean and spread
    over them (:func:`seed_row`). ``compare``: more ``(row label, models)`` pairs;
    ``actuation_noise``: drive the tours open loop with it (None: the GT tours); ``tta``: add a row
    ``<label> + TTA`` per model set, the same models with test-time augmentation
    (:func:`posenoise.vo.predict.tta_delta`); ``tta_swap``: add a row ``<label> + TTA (swap)``, the swap
    only (no mirror); ``refine``: add a row ``<label> + Open3D`` per model set
    (``<label> + TTA + Open3D`` with ``tta``), its predictions refined by Open3D's odometry on the same
    frames (:func:`posenoise.vo.predict.refined_deltas`; the row records ``refined_steps``, the steps
    whose odometry was kept, of ``moving_steps``); ``refine_hw``: the odometry's frames rendered at
    ``(H, W)`` (the camera's full resolution, say) with the row's sensor noise, while the model reads its
    own (None: the same frames); ``refine_raw_depth``: the odometry reads the depth as the sensor gives it
    (default: corrected by the calibration of its depth model, the Redwood table, :func:`_depth_corrections`:
    the model still reads it raw); ``crop_steps``: also score every row on the first
    ``crop_steps`` steps of each tour (the same integration, cut: ``row["crop"]``, ``table_crop.csv``);
    ``label``: the row of ``models`` (EMQA's values stand beside it under the default name only);
    ``sensor_noise``: None (clean frames), ``"trained"`` or a sensor-noise spec (module docstring;
    an unknown name raises :class:`posenoise.noise.sensors.SensorNoiseError` before anything runs);
    ``open3d``: the Open3D row at the main row's input size; ``open3d_sizes``: more Open3D rows, one
    per ``(H, W)``, on clean frames rendered at that size; ``device``: where the models run (float32)."""
    groups = _load_groups(models, pretrained, compare, tta, label, refine, tta_swap, device)
    views = _views(groups, hfov_deg, sensor_noise)
    o3d_views = _o3d_views(groups, views, open3d, open3d_sizes)
    refine_views = _refine_views(groups, views, refine_hw)
    corrections = _depth_corrections(refine_views, refine_raw_depth)
    noise = actuation_noise
    noise_text = None if noise is None else str(noise)
    if any(v is not None and v < 1 for v in (max_tours, max_steps, crop_steps)):
        raise VOTrainError("`max_tours`, `max_steps` and `crop_steps` must be >= 1")
    run = open_run(out, experiment="vo_eval", force=force,
                   models={k: [s.describe() for s in ss] for k, ss in groups},
                   tours=str(Path(tours_dir).resolve()), actuation_noise=noise_text, seed=seed,
                   max_tours=max_tours, max_steps=max_steps, crop_steps=crop_steps, open3d=open3d,
                   open3d_sizes=[list(hw) for name, hw in o3d_views.items() if name != OPEN3D_ROW],
                   hfov_deg=hfov_deg, tta=tta, sensor_noise=sensor_noise, **({"refine": True} if refine else {}),
                   **({"refine_hw": list(refine_hw)} if refine and refine_hw is not None else {}),
                   **({"refine_depth": "raw" if refine_raw_depth else "corrected"} if refine else {}),
                   **({"tta_swap": True} if tta_swap else {}))
    ts = load_tour_set(tours_dir, scenes_dir=scenes_dir)
    tours = ts.tours[:max_tours] if max_tours else ts.tours
    names = [label for label, _ in groups] + ["Dead reckoning", ZERO_ROW] + list(o3d_views)
    tours, truths, step_actions, est, lengths, o3d, kept = _estimate(ts, tours, groups, views, noise=noise, seed=seed,
                                                                max_steps=max_steps, o3d_views=o3d_views,
                                                                hfov_deg=hfov_deg, progress=progress,
                                                                refine_views=refine_views, corrections=corrections)

    def metrics(estimates: list[np.ndarray]) -> dict[str, Any]:
        return _metrics(truths, estimates, step_actions, crop_steps)

    rows = []
    common = _common_fields(truths, lengths, noise_text, crop_steps)
    for name in names:
        group = dict(groups).get(name)
        if group is not None:
            body = seeds_body([{"models": str(s.files["forward"].parent.parent), **metrics(est[(name, j)])}
                                  for j, s in enumerate(group)], crop_steps is not None)
        else:
            body = metrics(est[name])
        rows.append({"method": name, **body, **common, **_count_fields(name, o3d, kept, o3d_views, refine_views, corrections),
                     **({} if group is None else {**_trained_fields(group[0], views[name][0], hfov_deg),
                                                  "frames_sensor_noise": views[name][1]})})
    shown = {n: est[(n, 0)] if (n, 0) in est else est[n] for n in names}  # the first seed's, in the figure
    run.write_bytes("trajectories.png", _plot(tours, ts, truths, shown, names))
    _write_tables(run, "table", rows)
    if crop_steps is not None:
        _write_tables(run, "table_crop", [{"method": r["method"], **r["crop"]} for r in rows])
    run.write_results(rows, paper=PAPER_EGOMOTION, spec=get_spec(tours[0].spec).name, device=str(groups[0][1][0].device))
    return rows


def _metrics(truths, estimates, step_actions, crop_steps: int | None) -> dict[str, Any]:
    """:func:`trajectory_metrics` of the estimates, and with ``crop_steps`` of their first steps (``"crop"``)."""
    m = trajectory_metrics(truths, estimates, step_actions)
    if crop_steps is not None:
        m["crop"] = trajectory_metrics([p[:crop_steps + 1] for p in truths], [p[:crop_steps + 1] for p in estimates],
                                       [a[:crop_steps] for a in step_actions])
    return m


def _count_fields(name: str, o3d: dict[str, list[int]], kept: dict[str, list[int]],
                  o3d_views: dict[str, tuple[int, int]], refine_views: dict[str, Any],
                  corrections: dict[str, Any]) -> dict[str, Any]:
    """EMQA's values beside its rows; an Open3D row's failures and frames; a refined row's kept steps
    (over its seeds), odometry frames and depth correction."""
    if name in PAPER_EGOMOTION:
        return {f"paper_{k}": v for k, v in PAPER_EGOMOTION[name].items()}
    if name in o3d:
        h, w = o3d_views[name]
        return {"failed_pairs": o3d[name][0], "pairs": o3d[name][1], "frames": f"clean, rendered at {w}x{h} (W x H)"}
    if name in kept:
        (h, w), _ = refine_views[name]
        depth = None if corrections[name] is None else corrections[name][0]
        return {"refined_steps": kept[name][0], "moving_steps": kept[name][1],
                "odometry_frames": f"rendered at {w}x{h} (W x H), the row's sensor noise"
                                   + ("" if depth is None else f", depth corrected by the {depth} calibration"),
                "odometry_depth_correction": depth}
    return {}


def _common_fields(truths, lengths, noise_text: str | None, crop_steps: int | None) -> dict[str, Any]:
    """What every row of one evaluation shares: the tours, their lengths, the noise, the crop."""
    steps = np.array([n for n, _ in lengths])
    metres = np.array([m for _, m in lengths])
    out = {"tours": len(truths), "steps_mean": float(steps.mean()), "steps_min": int(steps.min()),
           "steps_max": int(steps.max()), "path_m_mean": float(metres.mean()), "actuation_noise": noise_text}
    if crop_steps is not None:
        out["crop_steps"] = crop_steps
    return out


def _write_tables(run, stem: str, rows: list[dict[str, Any]]) -> None:
    """``<stem>.csv`` (each column, then its ``_std`` over seeds where a row has one) and ``<stem>.tex``."""
    keys = [k for k, _, _ in TABLE_COLUMNS]
    names = [CSV_NAMES.get(k, k) for k in keys]
    header = names[:1] + [c for k in names[1:] for c in (k, f"{k}_std")]
    lines = []
    for r, line in zip(rows, table_lines(rows)):
        stds = table_lines([{k: r.get(f"{k}_std") for k in keys}])[0]
        lines.append([line[0]] + [c for v, sd in zip(line[1:], stds[1:]) for c in (v, sd)])
    run.write_csv(f"{stem}.csv", header, [["" if v is None else v for v in line] for line in lines])
    run.write_text(f"{stem}.tex", latex_table(rows))


def _plot(tours, ts, truths, est, names) -> bytes:
    from matplotlib.figure import Figure

    n = min(3, len(truths))
    fig = Figure(figsize=(5.5 * n, 5.2), layout="constrained")
    axes = fig.subplots(1, n, squeeze=False)[0]
    for k, ax in enumerate(axes):
        g = truths[k]
        ax.plot(g[:, 0], g[:, 1], "k-", lw=2.0, label="true path")
        for j, name in enumerate(names):
            e = est[name][k]
            if name == ZERO_ROW:  # a point: the first pose, already marked
                continue
            ax.plot(e[:, 0], e[:, 1], "-", color=f"C{j}", lw=1.0, label=name)
        ax.plot(g[0, 0], g[0, 1], "ko", ms=5)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(f"{tours[k].tour_id} ({g.shape[0] - 1} steps)", fontsize=9)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("z (m)")
        ax.invert_yaxis()
        if k == 0:
            ax.legend(fontsize=7, loc="best")
    return png_bytes(fig, dpi=110)

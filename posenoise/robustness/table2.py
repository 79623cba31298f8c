"""EMQA's Table 2: per-axis RMSE of pose estimates along whole tours (EMQA protocol,
:func:`posenoise.metrics.emqa_rmse`), in two blocks.

* *GT path* (the paper's rows): frames along the tour's GT poses; independent noise at 0.5x and 1x;
  the re-trained VO and, when given, a pre-trained stand-in applied zero-shot (in ``reproduce``: a
  set trained in PointNav-VO's challenge2020 set-up, :mod:`posenoise.vo.setups`; a set of another
  camera sees our frames resized to its input, :meth:`posenoise.vo.predict.VOSet.render_hw`). With
  ``max_steps`` the rows score the tours' first steps; the two Egomotion rows are also given over the
  whole tours (``... , full tours``: the VO integrated along every step; the cropped row is the same
  integration's first steps, integration being causal). The learned rows predict from frames with
  the sensor noise each set was trained with (``sensor_noise="trained"``: EMQA's protocol trains on
  noisy frames, and a robot's VO sees its own sensor); the re-trained and pre-trained rows are given
  again on clean frames (``... , clean frames``, the same seeds), the domain gap of a model trained
  on noisy frames fed clean renders.
* *driven*: the agent executes the tour's actions open loop with the study's actuation noise (frames
  along the drifted truth). Dead reckoning of the commands; the actuation model's mean motion (the
  action stream alone, its bumped steps loosened); the VO; the VO fused with the action stream by
  each smoother, with its mean NEES (consistency of the smoother's covariance; chi-square with 3
  degrees of freedom).
* *refined* (with ``refine_hw``): the re-trained and stand-in rows (every seed, the whole tours beside
  the crop) and the driven VO again with their deltas refined by Open3D's RGB-D odometry on the
  agent's camera frames (``<row> + Open3D``: :func:`posenoise.robustness.pose_sources.refined_vo`), the
  share of the scored moving steps whose odometry was kept in ``odometry_kept``; the sanity and clean
  rows are not refined, and the smoothers fuse the plain VO (their calibration is the plain VO's).
* *zero motion* (:data:`~posenoise.vo.evaluate.ZERO_ROW`, GT path, cropped and whole tours): an
  estimate that stays at the first pose, the tour's own spread about its start; a VO that has lost
  the path scores about as much, whatever it got wrong, so it is the scale of the stand-in's row.

:func:`calibrate_smoother` fits the smoothers' joint (action, VO) noise on calibration tours.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from posenoise.config import seed_stream
from posenoise.datasets.navigation import NavGrid
from posenoise.datasets.render import renderer_cache
from posenoise.datasets.tour_sets import crop_tour, load_tour_set
from posenoise.datasets.tours import Tour
from posenoise.errors import PosenoiseError
from posenoise.geometry import deltas, integrate
from posenoise.noise.actuation import LoCoBotNoise
from posenoise.noise.poses import commanded_trajectory
from posenoise.paper import PAPER_TABLE2, SMOOTHER_LABELS
from posenoise.progress import progress_bar
from posenoise.robustness.plots import plot_trajectories
from posenoise.robustness.pose_sources import (PoseSource, RendererFor, driven_vo, odometry_frames, refined_vo,
                                               smoothing_streams, tour_poses)
from posenoise.robustness.smoothing import (SMOOTHERS, action_odometry, fit_joint_noise, joint_noise_path, nees,
                                            nees_bounds, save_joint_noise, smooth, vo_odometry, vo_sigmas)
from posenoise.runs import open_run
from posenoise.vo.evaluate import REFINED_SUFFIX, ZERO_ROW, odometry_size, seed_row, trajectory_metrics
from posenoise.vo.predict import VOSet, frame_sensor_noise, load_vo_set, refined_deltas

__all__ = ["STUDY_NOISE", "Table2Models", "Table2Estimates", "table2", "calibrate_smoother"]

STUDY_NOISE = LoCoBotNoise("LoCoBot", "ILQR", 1.0)  # EMQA's Noise1x: LoCoBot, ILQR controller, multiplier 1


GT_ROWS = ("Noise 0.5x (independent)", "Noise 1x (independent)", "Egomotion (re-trained)")
PRETRAINED_ROW = "Egomotion (pre-trained)"
SANITY_ROW = "Egomotion (sanity: re-trained on noiseless pairs)"  # every step of an action alike: the commands
FULL_SUFFIX = ", full tours"  # the Egomotion rows over the whole tours when the others are cropped
CLEAN_SUFFIX = ", clean frames"  # a learned row on clean frames when the others see sensor noise
CLEAN_ROWS = ("Egomotion (re-trained)", PRETRAINED_ROW)  # the rows given again on clean frames
DRIVEN_ROWS = ("Dead reckoning (commands)", "Actuation model (commands + mean)", "VO")
REFINED_ROWS = ("Egomotion (re-trained)", PRETRAINED_ROW, "VO")  # the rows given again refined (``refine_hw``)
SEED_SUFFIXES = ("", FULL_SUFFIX, CLEAN_SUFFIX, REFINED_SUFFIX, REFINED_SUFFIX + FULL_SUFFIX)  # a seeded row's variants
INDEPENDENT_STREAMS_ROW = "VO + gtsam (LM), streams as independent"


@dataclass(frozen=True, eq=False)
class Table2Models:
    """Step 1: the VO set, the zero-shot one (or None), the VO stream's per-action sigmas and whether a
    joint (action, VO) calibration is stored beside the VO set for the driving noise."""

    vo: VOSet
    pretrained: VOSet | None
    sigmas: dict
    joint: bool
    vo_seeds: tuple[VOSet, ...] = ()  # more training seeds of the VO set: its GT-path row over every seed
    pretrained_seeds: tuple[VOSet, ...] = ()  # the same for the zero-shot set
    sanity: VOSet | None = None  # a set trained on noiseless pairs (the sanity row), or None


@dataclass(eq=False)
class Table2Estimates:
    """Step 2: per row name, one estimate per tour; the truths they are scored against (GT path or the
    driven one), each smoother's NEES values, the first tour's covariances and bumped-step shares."""

    tours: list[Tour] = field(default_factory=list)
    gt_truth: list[np.ndarray] = field(default_factory=list)
    full_truth: list[np.ndarray] = field(default_factory=list)  # the uncropped GT poses (rows ``FULL_SUFFIX``)
    driven_truth: list[np.ndarray] = field(default_factory=list)
    estimates: dict[str, list[np.ndarray]] = field(default_factory=dict)
    seed_estimates: dict[str, list[list[np.ndarray]]] = field(default_factory=dict)  # per row: per extra seed
    nees: dict[str, list[np.ndarray]] = field(default_factory=dict)
    first_covariances: dict[str, np.ndarray] = field(default_factory=dict)
    bumped: list[float] = field(default_factory=list)
    frames: dict[str, str] = field(default_factory=dict)  # per learned row: its frames' sensor noise or "clean"
    kept: dict[str, list[int]] = field(default_factory=dict)  # per refined row: [odometry kept, moving steps]


def table2(out: str | os.PathLike, *, tours_dir: str | os.PathLike, vo_dir: str | os.PathLike,
           vo_pretrained: str | os.PathLike | None = None, vo_seeds: Sequence[str | os.PathLike] = (),
           vo_pretrained_seeds: Sequence[str | os.PathLike] = (), vo_sanity: str | os.PathLike | None = None,
           noise: LoCoBotNoise = STUDY_NOISE,
           smoothers: Sequence[str] | None = None, seed: int = 0, max_steps: int | None = None,
           hfov_deg: float = 90.0, sensor_noise: str | None = "trained", tta: bool | str = False,
           refine_hw: tuple[int, int] | None = None, force: bool = False, progress: bool = True,
           plot: bool = True) -> list[dict[str, Any]]:
    """EMQA's Table 2 plus the driven rows (module docstring) into ``out``; returns the rows.

    ``noise`` is Noise1x and the driving noise (the 0.5x row scales it); ``smoothers`` some of
    :data:`~posenoise.robustness.smoothing.SMOOTHERS` (default all); ``max_steps`` crops each tour.
    ``vo_seeds`` / ``vo_pretrained_seeds``: the same recipes trained with other seeds; the two GT-path
    Egomotion rows are then over every seed (each number the mean, ``<key>_std``, ``seeds``,
    ``per_seed``: :func:`posenoise.vo.evaluate.seed_row`); the driven rows and the smoothers use
    ``vo_dir``'s set (its calibration). ``vo_sanity``: a set trained on noiseless pairs, the GT-path
    row :data:`SANITY_ROW` (with noiseless actuation every step of an action is the same, so such a
    set can only learn the commands). ``sensor_noise``: the frames of every learned row, GT path and
    driven (:func:`posenoise.robustness.pose_sources.driven_vo`): ``"trained"`` (default), None (clean:
    no ``clean frames`` rows then) or a sensor-noise spec; drawn per tour from ``seed_stream(seed,
    "table2:sensor:<tour id>")`` on the GT path (every set and seed the same draws; a refined row's
    odometry frames from ``"table2:odometry_sensor:<tour id>"``, also at the VO's size) and from the
    drive's generator after the drive on the driven path (the refined VO's odometry frames next).
    ``tta``: every learned row predicts with test-time augmentation (:func:`posenoise.vo.predict.tta_delta`;
    ``"swap"``: the swap alone), and the smoothers read ``vo_dir``'s calibration made with it. ``refine_hw``: ``(H, W)`` of the
    agent's camera frames; the re-trained and stand-in rows (every seed) and the driven VO are given
    again refined by Open3D's odometry on those frames (module docstring), None: no refined rows.
    ``plot``: write ``trajectories.png`` (the first tour's estimates; 0.5-0.9 s of matplotlib a table).
    """
    smoothers = tuple(SMOOTHERS if smoothers is None else smoothers)
    refine_hw = None if refine_hw is None else odometry_size(refine_hw, "`refine_hw`")
    for m in smoothers:
        if m not in SMOOTHERS:
            raise PosenoiseError(f"unknown smoother {m!r}; expected some of {', '.join(SMOOTHERS)}", param="smoothers")
    # 1. the models and the tours
    def load(d: str | os.PathLike) -> VOSet:
        return load_vo_set(d, tta=tta)

    vo = load(vo_dir)
    if sensor_noise is not None and frame_sensor_noise(sensor_noise, vo) is None and \
            str(sensor_noise).strip().lower() != "trained":
        sensor_noise = None  # "none": clean frames everywhere (an unknown name raised just above)
    if vo_pretrained_seeds and vo_pretrained is None:
        raise PosenoiseError("vo_pretrained_seeds needs vo_pretrained (the first seed's set)", param="vo_pretrained_seeds")
    models = Table2Models(vo, load(vo_pretrained) if vo_pretrained is not None else None, vo_sigmas(vo.files),
                          joint_noise_path(vo_dir, noise, tta=vo.tta_mode).is_file(), tuple(load(d) for d in vo_seeds),
                          tuple(load(d) for d in vo_pretrained_seeds), None if vo_sanity is None else load(vo_sanity))
    ts = load_tour_set(tours_dir)
    run = open_run(out, experiment="table2", force=force, tours=str(Path(tours_dir).resolve()), vo=vo.describe(),
                   vo_pretrained=None if models.pretrained is None else models.pretrained.describe(),
                   vo_seeds=[s.describe() for s in models.vo_seeds],
                   vo_pretrained_seeds=[s.describe() for s in models.pretrained_seeds],
                   vo_sanity=None if models.sanity is None else models.sanity.describe(), noise=str(noise),
                   smoothers=list(smoothers), seed=seed, max_steps=max_steps, sensor_noise=sensor_noise, tta=tta,
                   refine_hw=None if refine_hw is None else list(refine_hw),
                   vo_sigmas={int(k): v.tolist() for k, v in models.sigmas.items()})
    # 2. every row's estimate along every tour
    est = Table2Estimates(estimates={n: [] for n in _row_names(models, smoothers, clean=sensor_noise is not None,
                                                               refined=refine_hw is not None)},
                          seed_estimates={name + sfx: [[] for _ in sets] for sfx in SEED_SUFFIXES
                                          for name, sets in (("Egomotion (re-trained)", models.vo_seeds),
                                                             (PRETRAINED_ROW, models.pretrained_seeds))},
                          nees={m: [] for m in smoothers})
    if not max_steps:
        est.estimates = {n: v for n, v in est.estimates.items() if not n.endswith(FULL_SUFFIX)}
    for k, full in enumerate(progress_bar(ts.tours, desc="table2 tours", enabled=progress)):
        tour = crop_tour(full, max_steps) if max_steps and full.num_steps > max_steps else full
        _estimate_tour(est, tour, full, ts.grids[k], renderer_cache(ts.scenes[k], hfov_deg), models, vo_dir=vo_dir,
                       noise=noise, smoothers=smoothers, seed=seed, first=k == 0, sensor_noise=sensor_noise,
                       refine_hw=refine_hw)
    # 3. the rows, the figure
    rows = [_row(name, est, noise, smoothers) for name in est.estimates]
    if plot:
        run.write_bytes("trajectories.png", _figure(ts.scenes[0], est, smoothers, noise))
    run.write_results(rows, paper=PAPER_TABLE2, noise=str(noise), collided_step_fraction=float(np.mean(est.bumped)),
                      joint_calibration=str(joint_noise_path(vo_dir, noise, tta=vo.tta_mode)) if models.joint else None)
    return rows


def _figure(scene, est: Table2Estimates, smoothers: Sequence[str], noise: LoCoBotNoise) -> bytes:
    """The first tour's figure: the GT-path Egomotion rows, then the driven dead reckoning, VO and the
    first smoother with its position covariances."""
    first_smoother = SMOOTHER_LABELS[smoothers[0]] if smoothers else None
    e = est.estimates
    shown = {n: e[n][0] for n in ("Dead reckoning (commands)", "VO", first_smoother) if n}
    gt_shown = {n: e[n][0] for n in ("Egomotion (re-trained)", PRETRAINED_ROW) if n in e}
    return plot_trajectories(scene, est.tours[0].poses, gt_shown, est.driven_truth[0], shown,
                             est.first_covariances.get(first_smoother), noise=str(noise))


def _row_names(models: Table2Models, smoothers: Sequence[str], *, clean: bool, refined: bool = False) -> list[str]:
    """The rows in order: the GT-path block (with ``clean``, the :data:`CLEAN_ROWS` again on clean
    frames; with ``refined``, the :data:`REFINED_ROWS` refined by Open3D), then the driven block."""
    gt = list(GT_ROWS) + ([PRETRAINED_ROW] if models.pretrained is not None else [])
    gt += [SANITY_ROW] if models.sanity is not None else []
    gt += [ZERO_ROW]
    gt += [n + REFINED_SUFFIX for n in gt if n in REFINED_ROWS] if refined else []
    gt += [n + CLEAN_SUFFIX for n in gt if n in CLEAN_ROWS] if clean else []
    gt += [n + FULL_SUFFIX for n in gt if (n.startswith("Egomotion") or n == ZERO_ROW)
           and not n.endswith(CLEAN_SUFFIX)]  # (dropped by table2 without a crop)
    driven = list(DRIVEN_ROWS) + (["VO" + REFINED_SUFFIX] if refined else []) + [SMOOTHER_LABELS[m] for m in smoothers]
    if models.joint:  # the calibrated fusion above; the streams taken as independent for comparison
        driven.append(INDEPENDENT_STREAMS_ROW)
    return gt + driven


def _estimate_tour(est: Table2Estimates, tour: Tour, full: Tour, grid: NavGrid, rf: RendererFor,
                   models: Table2Models, *, vo_dir: str | os.PathLike, noise: LoCoBotNoise, smoothers: Sequence[str],
                   seed: int, first: bool, sensor_noise: str | None, refine_hw: tuple[int, int] | None = None) -> None:
    """Append one tour's estimates of every row to ``est``: the GT-path rows, then the driven ones.
    ``tour`` is what the rows score, ``full`` the uncropped tour (the same one without a crop)."""
    e = est.estimates
    est.tours.append(tour)
    est.gt_truth.append(tour.poses)
    est.full_truth.append(full.poses)
    for name, mult in (("Noise 0.5x (independent)", 0.5), ("Noise 1x (independent)", 1.0)):
        rng = np.random.default_rng(seed_stream(seed, f"table2:independent:{mult}:{tour.tour_id}"))
        e[name].append(tour_poses(PoseSource("independent", noise=noise.scaled(mult)), tour, grid, rng).estimate)
    e[ZERO_ROW].append(np.repeat(tour.poses[:1], tour.num_steps + 1, axis=0))  # an estimate that never moves
    if ZERO_ROW + FULL_SUFFIX in e:
        e[ZERO_ROW + FULL_SUFFIX].append(np.repeat(full.poses[:1], full.num_steps + 1, axis=0))
    frames: dict = {}  # the GT path's frames per render size, shared by the model sets and seeds
    on_gt = dict(tour=tour, full=full, grid=grid, rf=rf, frames=frames, seed=seed, sensor_noise=sensor_noise,
                 refine_hw=refine_hw)
    _gt_rows(est, "Egomotion (re-trained)", models.vo, e, **on_gt)
    if models.pretrained is not None:  # zero-shot on the tours' spec, as EMQA used PointNav-VO's released models
        _gt_rows(est, PRETRAINED_ROW, models.pretrained, e, **on_gt)
    if models.sanity is not None:
        _gt_rows(est, SANITY_ROW, models.sanity, e, **on_gt)
    for name, sets in (("Egomotion (re-trained)", models.vo_seeds), (PRETRAINED_ROW, models.pretrained_seeds)):
        names = [name + sfx for sfx in SEED_SUFFIXES]
        for j, s in enumerate(sets):
            _gt_rows(est, name, s, {n: est.seed_estimates[n][j] for n in names if n in e}, **on_gt)
    rng = np.random.default_rng(seed_stream(seed, f"table2:drive:{tour.tour_id}"))
    truth, d, collided = driven_vo(models.vo, tour, grid, noise=noise, rng=rng, renderer_for=rf,
                                   sensor_noise=sensor_noise, sensor_rng=rng)
    est.driven_truth.append(truth)
    refined = "VO" + REFINED_SUFFIX
    for row in ("VO", *(SMOOTHER_LABELS[m] for m in smoothers), *([INDEPENDENT_STREAMS_ROW] if models.joint else []),
                *([refined] if refined in e else [])):
        est.frames.setdefault(row, frame_sensor_noise(sensor_noise, models.vo) or "clean")
    est.bumped.append(float(np.mean(collided)))
    act = action_odometry(tour.actions, tour.spec, noise, collided=collided)
    e["Dead reckoning (commands)"].append(commanded_trajectory(tour.actions, tour.spec, truth[0]))
    e["Actuation model (commands + mean)"].append(integrate(act.deltas, start=truth[0]))
    e["VO"].append(integrate(d, start=truth[0]))
    if refined in e:  # the same drive's frames at the camera's size, the noise continuing the drive's generator
        res = refined_vo(models.vo, tour, truth, d, renderer_for=rf, camera_hw=refine_hw, sensor_noise=sensor_noise,
                         sensor_rng=rng)
        e[refined].append(integrate(res.deltas, start=truth[0]))
        _count_kept(est, refined, res.success, tour.actions, models.vo)
    streams = smoothing_streams(models.vo, vo_dir, tour, noise, d, collided)
    if models.joint:
        e[INDEPENDENT_STREAMS_ROW].append(
            smooth("gtsam", truth[0], [act, vo_odometry(d, tour.actions, models.sigmas)]).poses)
    for m in smoothers:
        sm = smooth(m, truth[0], streams)
        e[SMOOTHER_LABELS[m]].append(sm.poses)
        est.nees[m].append(nees(sm.poses[1:], sm.covariances[1:], truth[1:]))
        if first:
            est.first_covariances[SMOOTHER_LABELS[m]] = sm.covariances


def _gt_rows(est: Table2Estimates, name: str, vo: VOSet, out: dict[str, list[np.ndarray]], *, tour: Tour, full: Tour,
             grid: NavGrid, rf: RendererFor, frames: dict, seed: int, sensor_noise: str | None,
             refine_hw: tuple[int, int] | None) -> None:
    """One learned set's GT-path estimates of ``name``'s rows present in ``out``: the whole tour
    integrated once, its first steps scored by the cropped row; the same on clean frames; refined by
    Open3D (``refine_hw``, the noisy frames' row only). Every set of one render size draws the same
    sensor noise per tour, and every refined set's odometry frames the same noise of their own stream."""
    for row, frames_noise in ((name, sensor_noise), (name + CLEAN_SUFFIX, None)):
        if row not in out:
            continue
        gen = np.random.default_rng(seed_stream(seed, f"table2:sensor:{tour.tour_id}"))
        d = driven_vo(vo, full, grid, noise=None, rng=None, renderer_for=rf, frames=frames,
                      sensor_noise=frames_noise, sensor_rng=gen)[1]
        tracks = [(row, d)]
        if row + REFINED_SUFFIX in out:  # the camera's frames: every set's odometry sees the same noise draws
            text = frame_sensor_noise(frames_noise, vo)
            key = ("odometry", refine_hw, text)  # drawn and corrected once per tour for every set and seed
            if key not in frames:
                odo = np.random.default_rng(seed_stream(seed, f"table2:odometry_sensor:{tour.tour_id}"))
                frames[key] = odometry_frames(text, full, full.poses, renderer_for=rf, camera_hw=refine_hw,
                                              frames=frames, sensor_rng=odo)
            rgb, depth, camera = frames[key]
            res = refined_deltas(vo, rgb, depth, full.actions, camera, prior=d)
            tracks.append((row + REFINED_SUFFIX, res.deltas))
            n = tour.num_steps  # the cropped row's steps, then the whole tour's
            _count_kept(est, row + REFINED_SUFFIX, res.success[:n], full.actions[:n], vo)
            _count_kept(est, row + REFINED_SUFFIX + FULL_SUFFIX, res.success, full.actions, vo)
        for named, steps in tracks:
            poses = integrate(steps, start=full.poses[0])
            out[named].append(poses[:tour.num_steps + 1])
            for n in (named, named + FULL_SUFFIX):
                est.frames.setdefault(n, frame_sensor_noise(frames_noise, vo) or "clean")
            if named + FULL_SUFFIX in out:
                out[named + FULL_SUFFIX].append(poses)


def _count_kept(est: Table2Estimates, row: str, success: np.ndarray, actions: np.ndarray, vo: VOSet) -> None:
    """Add a refined track's kept steps and moving steps to ``est.kept[row]`` (every seed and tour)."""
    kept = est.kept.setdefault(row, [0, 0])
    kept[0] += int(np.sum(success))
    kept[1] += int(np.isin(np.asarray(actions), list(vo.models)).sum())


def _row(name: str, est: Table2Estimates, noise: LoCoBotNoise, smoothers: Sequence[str]) -> dict[str, Any]:
    """One row: the trajectory metrics against its truths, the paper's values, a smoother's NEES."""
    full = name.endswith(FULL_SUFFIX)
    base = name.removesuffix(REFINED_SUFFIX)
    on_gt = full or name.endswith(CLEAN_SUFFIX) or base in GT_ROWS or base in (PRETRAINED_ROW, SANITY_ROW, ZERO_ROW)
    truths = est.full_truth if full else est.gt_truth if on_gt else est.driven_truth
    runs = [est.estimates[name]] + est.seed_estimates.get(name, [])
    metrics = [trajectory_metrics(truths, r) for r in runs]
    row = {"method": name, "protocol": "GT path" if on_gt else f"driven ({noise})",
           **(metrics[0] if len(runs) == 1 else seed_row(metrics)), "tours": len(truths),
           "steps_mean": float(np.mean([len(t) - 1 for t in truths]))}
    if name in est.frames:
        row["frames"] = est.frames[name]
    kept = est.kept.get(name)
    if kept:  # a refined row: the share of its scored moving steps whose odometry was kept (every seed, tour)
        row["odometry_kept"] = kept[0] / kept[1] if kept[1] else None
    if name in PAPER_TABLE2:
        row.update({f"paper_{k}": v for k, v in PAPER_TABLE2[name].items()})
    for m in smoothers:
        if SMOOTHER_LABELS[m] == name:
            v = np.concatenate(est.nees[m])
            lo, hi = nees_bounds(1)  # one pose's NEES: chi-square(3)
            row.update(nees_mean=float(v.mean()), nees_median=float(np.median(v)),
                       nees_in_95=float(np.mean((v >= lo) & (v <= hi))))
    return row


def calibrate_smoother(models_dir: str | os.PathLike, tours_dir: str | os.PathLike, *, noise: LoCoBotNoise = STUDY_NOISE,
                       seed: int = 0, max_steps: int | None = None, hfov_deg: float = 90.0,
                       sensor_noise: str | None = "trained", tta: bool | str = False,
                       progress: bool = False) -> dict[str, Any]:
    """Fit the joint (action, VO) residual model on the tours of ``tours_dir`` (calibration houses,
    never the test ones) driven with ``noise``, and store it beside the VO models
    (:func:`~posenoise.robustness.smoothing.joint_noise_path`), where the smoothed pose sources find it.
    ``sensor_noise``: the VO's frames, as the smoothed pose sources give them (default: the noise it
    was trained with, :func:`posenoise.robustness.pose_sources.driven_vo`); ``tta``: the VO predicting
    with test-time augmentation (its own calibration file: ``joint_noise_path(..., tta=tta)``; ``"swap"``:
    the swap alone)."""

    vo = load_vo_set(models_dir, tta=tta)
    ts = load_tour_set(tours_dir)
    rec: dict[str, list] = {"actions": [], "collided": [], "action_deltas": [], "vo_deltas": [], "true_deltas": []}
    for k, tour in enumerate(progress_bar(ts.tours, desc="calibration tours", enabled=progress)):
        if max_steps and tour.num_steps > max_steps:
            tour = crop_tour(tour, max_steps)
        rng = np.random.default_rng(seed_stream(seed, f"smoother_calibration:{tour.tour_id}"))
        truth, d, collided = driven_vo(vo, tour, ts.grids[k], noise=noise, rng=rng,
                                        renderer_for=renderer_cache(ts.scenes[k], hfov_deg),
                                        sensor_noise=sensor_noise, sensor_rng=rng)
        rec["actions"].append(tour.actions)
        rec["collided"].append(collided)
        rec["action_deltas"].append(action_odometry(tour.actions, tour.spec, noise).deltas)
        rec["vo_deltas"].append(d)
        rec["true_deltas"].append(deltas(truth))
    joint = fit_joint_noise(**rec, noise=str(noise))
    path = save_joint_noise(joint, joint_noise_path(models_dir, noise, tta=vo.tta_mode))  # "auto" resolved
    return {"file": str(path), "tours": len(ts.tours), "steps": int(sum(a.size for a in rec["actions"])),
            "frames": frame_sensor_noise(sensor_noise, vo) or "clean", "tta": vo.tta_mode,
            "models": {f"{a}:{b}": n for (a, b), n in joint.counts.items()}}

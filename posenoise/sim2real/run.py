"""``posenoise sim2real``: the real-data check as one job."""

from __future__ import annotations

import logging
import math
import os
from functools import partial
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from posenoise.datasets.agent import Action
from posenoise.datasets.tum import (Preprocessed, TumError, TumSequence, backproject, dominant_plane, load_sequence,
                                    preprocess)
from posenoise.geometry import camera_motions, chain, lift_planar, planar_motions, se3_inverse
from posenoise.noise.actuation import LoCoBotNoise
from posenoise.noise.poses import independent_noise_se3
from posenoise.runs import RunDir, open_run
from posenoise.sim2real.frames import ADAPT_MODES, Sim2RealError, adapt_frames, training_hfov
from posenoise.sim2real.fullrate import (MAX_STEP_DEG, MAX_STEP_M, OPEN3D_FRAMES, PAIR_PATHS, chain_kept_pairs,
                                         full_rate_spans, kept_spans)
from posenoise.sim2real.memories import (memory_stats, plot_panels, plot_trajectories, real_memories, rgb_image,
                                         semantic_image)
from posenoise.sim2real.odometry import VO_ACTIONS, dvo_poses, learned_vo_deltas, oracle_actions, trajectory_row
from posenoise.vo.classical import fpfh_registration_se3, rgbd_odometry_se3
from posenoise.vo.predict import VOSet, load_vo_set

__all__ = ["FALLBACKS", "Sim2RealOptions", "OdometryRows", "run_sim2real"]


logger = logging.getLogger(__name__)

NOISE_1X = LoCoBotNoise("LoCoBot", "ILQR", 1.0)  # the noisy memory's default: EMQA's Noise1x
FALLBACKS = ("fpfh", "none")  # what a kept pair whose odometry fails its gate tries next


@dataclass(frozen=True)
class Sim2RealOptions:
    """How the frames are preprocessed (:func:`posenoise.datasets.tum.preprocess`); how Open3D's motion
    between kept frames is estimated: its odometry term, over which frames (``open3d_frames``,
    :data:`~posenoise.sim2real.fullrate.OPEN3D_FRAMES`: ``full`` chains over the full-rate stream,
    ``kept`` runs straight between kept frames), the fallback of a pair that fails the gate
    (:data:`FALLBACKS`) and its voxel size; the noise of the noisy memory. ``seed`` seeds the noise
    and each RANSAC of the fallback."""

    every: int = 10
    blur: float = 100.0
    erode: int = 20
    undistort: bool = False
    camera: str | None = None
    max_frames: int | None = None
    skip_bad: bool = False
    jacobian: str = "color"
    open3d_frames: str = "full"
    fallback: str = "fpfh"
    fpfh_voxel_m: float = 0.03
    noise: LoCoBotNoise = NOISE_1X
    seed: int = 0


@dataclass(eq=False)
class OdometryRows:
    """Step 2: one ``results.json`` row per method, each estimate ``(K, 4, 4)`` with the frames it covers,
    the seconds each method took and what the learned VO and DVO rows were made from."""

    rows: list[dict[str, Any]] = field(default_factory=list)
    open3d_pairs: list[dict[str, Any]] = field(default_factory=list)
    estimates: dict[str, np.ndarray] = field(default_factory=dict)
    covered: dict[str, np.ndarray] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    learned_vo: dict[str, Any] | None = None
    dvo: dict[str, Any] | None = None

    def add(self, row: dict[str, Any], estimate: np.ndarray, frames: np.ndarray) -> None:
        self.rows.append(row)
        self.estimates[row["method"]], self.covered[row["method"]] = estimate, frames


def run_sim2real(tum: str | os.PathLike, out: str | os.PathLike, options: Sim2RealOptions = Sim2RealOptions(), *,
                 vo: str | os.PathLike | None = None, dvo: str | os.PathLike | None = None,
                 ego: str | os.PathLike | None = None, mapper: str | os.PathLike | None = None,
                 force: bool = False) -> dict[str, Any]:
    """The ``posenoise sim2real`` job: write ``results.json`` and the PNGs into ``out``.

    Args:
        tum: a TUM RGB-D sequence folder.
        options: preprocessing, odometry and noise options.
        vo: learned VO models for the learned-VO rows; ``dvo``: a shipped TUM-format estimate.
        ego, mapper: a learned encoder and a semantic mapper, for the zero-shot semantic map (both or none).
    """
    t_start = time.perf_counter()
    o = options
    _check_options(o)
    if (ego is None) != (mapper is None):
        raise Sim2RealError("the semantic map needs both `ego` (the encoder) and `mapper` (the semantic mapper)")
    vo_set = None if vo is None else load_vo_set(vo)
    if dvo is not None and not Path(dvo).is_file():
        raise TumError(f"{dvo}: no such trajectory file", param="dvo")
    # 1. the frames
    seq, pre = _read(tum, o)
    run = open_run(out, experiment="sim2real", force=force, tum=str(tum), every=o.every, blur=o.blur, erode=o.erode,
                   undistort=o.undistort, camera=pre.camera.name, vo=None if vo is None else str(vo),
                   dvo=None if dvo is None else str(dvo), ego=None if ego is None else str(ego),
                   mapper=None if mapper is None else str(mapper), noise=str(o.noise), jacobian=o.jacobian,
                   open3d_frames=o.open3d_frames, fallback=o.fallback, fpfh_voxel_m=o.fpfh_voxel_m, seed=o.seed)
    # 2. the odometry rows against motion capture
    odo = _odometry(seq, pre, o, vo_set=vo_set, vo=vo, dvo=dvo)
    for r in odo.rows:
        logger.info("%-26s ATE %.4f m  RPE %.4f m %.3f deg  end rot %.2f deg", r["method"], r["ate_rmse"],
                    r["rpe_trans"], r["rpe_rot_deg"], r["end_rot_err_deg"])
    run.write_bytes("trajectories.png", plot_trajectories(pre.stamps, odo.estimates, pre.poses, odo.covered))
    # 3. gravity: the dominant plane of the first frame's points in the mocap frame
    up_check = _gravity_check(pre)
    # 4. memories from the true and the noisy poses
    t0 = time.perf_counter()
    memory = _memories(pre, run, o, spec=vo_set.spec if vo_set is not None else "emqa", ego=ego, mapper=mapper)
    odo.timings["memory_s"] = time.perf_counter() - t0
    odo.timings["total_s"] = time.perf_counter() - t_start
    cam = pre.camera
    run.write_results(odo.rows, preprocessing=pre.report,
                      camera={"name": cam.name, "fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy,
                              "undistorted": bool(o.undistort)},
                      frames={"kept": len(pre.stamps), "stamps": pre.stamps.tolist()}, learned_vo=odo.learned_vo,
                      dvo=odo.dvo, open3d_pairs=odo.open3d_pairs, gravity=up_check, memory=memory,
                      timings=odo.timings)
    return {"rows": odo.rows, "memory": memory, "preprocessing": pre.report, "gravity": up_check,
            "open3d_pairs": odo.open3d_pairs}


def _check_options(o: Sim2RealOptions) -> None:
    """The Open3D options, before anything is read."""
    if o.open3d_frames not in OPEN3D_FRAMES:
        raise Sim2RealError(f"Open3D's frames must be one of {', '.join(OPEN3D_FRAMES)}. Got {o.open3d_frames!r}",
                            param="open3d_frames")
    if o.fallback not in FALLBACKS:
        raise Sim2RealError(f"the fallback must be one of {', '.join(FALLBACKS)}. Got {o.fallback!r}", param="fallback")
    v = o.fpfh_voxel_m
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
        raise Sim2RealError(f"the registration's voxel size must be a length in metres > 0. Got {v!r}",
                            param="fpfh_voxel_m")


def _read(tum: str | os.PathLike, o: Sim2RealOptions) -> tuple[TumSequence, Preprocessed]:
    """The sequence (for the full-rate stream) and its frames after the paper's preprocessing; at
    least 3, or an error that gives the count after each step."""
    seq = load_sequence(tum, camera=o.camera, skip_bad=o.skip_bad)
    pre = preprocess(seq, every=o.every, blur=o.blur, erode=o.erode, undistort=o.undistort, skip_bad=o.skip_bad,
                     max_frames=o.max_frames)
    if len(pre.frames) < 3:
        r = pre.report
        raise Sim2RealError(
            f"{tum}: {len(pre.frames)} frame(s) left: {r['group']['kept']} grouped (RGB, depth and pose "
            f"within {r['group']['max_difference_s']} s), {r['every']['kept']} after `every` {o.every}, "
            f"{len(r['unreadable'])} unreadable, {len(r['blur']['dropped'])} under `blur` {o.blur}; "
            f"the odometry rows need at least 3", param="tum")
    return seq, pre


def _odometry(seq: TumSequence, pre: Preprocessed, o: Sim2RealOptions, *, vo_set: VOSet | None, vo,
              dvo) -> OdometryRows:
    """Open3D, the learned VO in both adaptations, the shipped DVO estimate and zero motion."""
    gt, stamps = pre.poses, pre.stamps
    odo = OdometryRows()
    all_frames = np.arange(len(stamps))
    _open3d_row(odo, seq, pre, o)
    if vo_set is not None:
        _learned_vo_rows(odo, pre, vo_set, Path(vo))
    if dvo is not None:
        depth_stamps = np.array([f.depth_stamp for f in pre.frames])
        P, idx = dvo_poses(dvo, depth_stamps, gt[0])
        if idx.size >= 2:
            if idx[0] != 0:
                P = gt[idx[0]] @ se3_inverse(P[0]) @ P
            odo.add(trajectory_row("DVO (shipped estimate)", stamps[idx], P, gt[idx], dof=6, file=Path(dvo).name),
                    P, idx)
        odo.dvo = {"file": str(dvo), "frames_covered": int(idx.size), "frames": len(stamps)}
    P = np.repeat(gt[:1], len(stamps), axis=0)
    odo.add(trajectory_row("zero motion", stamps, P, gt, dof=0), P, all_frames)
    return odo


def _open3d_row(odo: OdometryRows, seq: TumSequence, pre: Preprocessed, o: Sim2RealOptions) -> None:
    """Open3D's row: each kept-to-kept motion chained over the full-rate stream (or straight between
    kept frames), with the FPFH + RANSAC fallback (:mod:`posenoise.sim2real.fullrate`)."""
    cam, gt, stamps = pre.camera, pre.poses, pre.stamps
    intr = (cam.fx, cam.fy, cam.cx, cam.cy)
    t0 = time.perf_counter()
    odometry = partial(rgbd_odometry_se3, intrinsics=intr, jacobian=o.jacobian, max_step_m=MAX_STEP_M,
                       max_step_deg=MAX_STEP_DEG)
    register = (partial(fpfh_registration_se3, intrinsics=intr, voxel_m=o.fpfh_voxel_m, seed=o.seed,
                        max_step_m=MAX_STEP_M, max_step_deg=MAX_STEP_DEG) if o.fallback == "fpfh" else None)
    spans = (full_rate_spans(seq, pre, blur=o.blur, erode=o.erode, undistort=o.undistort, skip_bad=o.skip_bad)
             if o.open3d_frames == "full" else kept_spans(pre))
    motions, pairs = chain_kept_pairs(spans, odometry, register)
    P = chain(gt[0], motions)
    odo.timings["open3d_s"] = time.perf_counter() - t0
    paths = {k: sum(p["path"] == k for p in pairs) for k in PAIR_PATHS}
    odo.open3d_pairs = pairs
    odo.add(trajectory_row("Open3D RGB-D odometry", stamps, P, gt, dof=6, failures=paths["failed"],
                           jacobian=o.jacobian, open3d_frames=o.open3d_frames, fallback=o.fallback, paths=paths,
                           steps=sum(p["steps"] for p in pairs), failed_steps=sum(p["failed_steps"] for p in pairs)),
            P, np.arange(len(stamps)))


def _learned_vo_rows(odo: OdometryRows, pre: Preprocessed, vo_set: VOSet, vo: Path) -> None:
    """The learned VO on the frames adapted each way (:data:`ADAPT_MODES`), with oracle actions."""
    gt, stamps = pre.poses, pre.stamps
    true_motions = camera_motions(gt)
    true_planar = planar_motions(true_motions)
    hfov = training_hfov(vo / "forward" / "config.yaml", ("params", "hfov_deg"))
    actions = oracle_actions(true_motions, vo_set.spec)
    counts = {a.name.lower(): int((actions == int(a)).sum()) for a in Action if int(a) in VO_ACTIONS}
    for mode in ADAPT_MODES:
        t0 = time.perf_counter()
        rgb_a, depth_a, intr_a = adapt_frames(pre.rgb, pre.depth, pre.camera, vo_set.input_hw, hfov_deg=hfov, mode=mode)
        deltas = learned_vo_deltas(vo_set, rgb_a, depth_a, actions)
        P = chain(gt[0], lift_planar(deltas))
        odo.timings[f"learned_vo_{mode}_s"] = time.perf_counter() - t0
        odo.add(trajectory_row(f"learned VO ({mode})", stamps, P, gt, dof=3, adapt=mode, input_hw=list(vo_set.input_hw),
                               intrinsics=[round(x, 3) for x in intr_a], actions=counts,
                               pred_yaw_deg_mean=float(np.degrees(deltas[:, 2]).mean()),
                               true_yaw_deg_mean=float(np.degrees(true_planar[:, 2]).mean())),
                P, np.arange(len(stamps)))
    odo.learned_vo = {"models": str(vo), "spec": vo_set.spec, "hfov_deg": hfov, "input_hw": list(vo_set.input_hw),
                      "actions": counts, "action_rule": "oracle: nearest discrete action to the true planar motion"}


def _gravity_check(pre: Preprocessed) -> dict[str, Any]:
    """The dominant plane of the first frame with 1,000 valid depth pixels, against motion capture's +z."""
    up_check: dict[str, Any] = {"up_axis": "motion-capture +z"}
    gt = pre.poses
    first = next((i for i in range(len(pre.stamps)) if (pre.depth[i] > 0).sum() >= 1000), None)
    if first is None:
        up_check["dominant_plane"] = "not checked: no frame has 1,000 valid depth pixels"
        return up_check
    pts = backproject(pre.depth[first], pre.camera, stride=4) @ gt[first, :3, :3].T + gt[first, :3, 3]
    normal, offset, frac = dominant_plane(pts)
    up_check.update({"frame": first, "dominant_plane_normal": normal.tolist(),
                     "dominant_plane_height_m": offset if normal[2] > 0 else -offset, "inlier_fraction": frac,
                     "angle_to_up_deg": float(np.degrees(np.arccos(min(1.0, abs(normal[2])))))})
    return up_check


def _memories(pre: Preprocessed, run: RunDir, o: Sim2RealOptions, *, spec: str, ego, mapper) -> dict[str, Any]:
    """The RGB (and, with ``ego`` and ``mapper``, semantic) memories of the GT and the Noise1x poses,
    their PNGs, and how much they agree."""
    gt, stamps = pre.poses, pre.stamps
    rng = np.random.default_rng(o.seed)
    noisy = independent_noise_se3(gt, oracle_actions(camera_motions(gt), spec), spec, o.noise, rng)
    noisy_ground = np.linalg.norm(noisy[:, :3, 3] - gt[:, :3, 3], axis=1)
    pose_sets = {"GT": gt, "Noise1x": noisy}
    mem = real_memories(pre, pose_sets, ego_path=ego, mapper_path=mapper)
    for name in pose_sets:
        run.write_bytes(f"memory_{name.lower()}.png", plot_panels(
            [(f"RGB memory, {name} poses ({len(stamps)} frames)", rgb_image(mem["rgb"][name]), mem["frame"], name)],
            mem["tracks"]))
        if mem["semantic"] is not None:
            run.write_bytes(f"semmap_{name.lower()}.png", plot_panels(
                [(f"semantic map (zero-shot), {name} poses", semantic_image(mem["semantic"][name]),
                  mem["semantic_frame"], name)], mem["tracks"]))
    panels = [(f"RGB memory, {name} poses", rgb_image(mem["rgb"][name]), mem["frame"], name) for name in pose_sets]
    if mem["semantic"] is not None:
        panels += [(f"semantic map (zero-shot), {name}", semantic_image(mem["semantic"][name]), mem["semantic_frame"],
                    name) for name in pose_sets]
    run.write_bytes("memories.png", plot_panels(panels, mem["tracks"]))
    memory = memory_stats(mem, "GT", "Noise1x")
    memory.update({"noise": repr(o.noise), "noise_spec": spec, "seed": o.seed,
                   "noisy_position_error_m": {"mean": float(noisy_ground[1:].mean()), "max": float(noisy_ground.max())},
                   "semantic_map": "built" if mem["semantic"] is not None else
                   "not built: it needs a learned encoder and a semantic mapper",
                   "pngs": sorted(p.name for p in run.path.glob("*.png") if p.name.startswith(("memor", "semmap_")))})
    return memory

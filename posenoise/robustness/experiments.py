"""The pose-noise experiments: EMQA's Table 2 and Fig. 8, and a noise sweep (DESIGN.md, data flow).

Every experiment takes pose-source names (:mod:`posenoise.robustness.pose_sources`), so a new kind of
noise or estimator is one more name.

- :func:`table2`: per-axis RMSE of pose estimates along whole tours (EMQA protocol,
  :func:`posenoise.metrics.emqa_rmse`). Two blocks:

  * *GT path* (the paper's rows): frames along the tour's GT poses; independent noise at 0.5x and
    1x; the re-trained VO and, when given, the VO trained on the pointnav spec applied zero-shot.
  * *driven*: the agent executes the tour's actions open loop with the study's actuation noise
    (frames along the drifted truth). Dead reckoning of the commands; the actuation model's mean
    motion (the action stream alone, its bumped steps loosened); the VO; the VO fused with the action
    stream by each smoother,
    with its mean NEES (consistency of the smoother's covariance; chi-square with 3 degrees of freedom).

- :func:`fig8`: for (a) semantic-map mIoU, (b) SMNetDecoder QA IoU, (c) LingUNet QA IoU, models
  trained on memories built with GT poses or with Noise1x poses (``seeds`` model seeds each; with
  ``study.retrain: finetune`` the Noise1x models are the GT-trained ones fine-tuned on the noisy
  memories for half the epochs, our reading of EMQA's "re-train our model so that it adapts"), scored on
  held-out memories built with GT, Noise1x, driven-VO and smoothed-VO poses. ``drop_pct`` is
  ``100 (GT/noise - GT/GT) / GT/GT``; ``gain_pct`` is ``100 (noise/noise - GT/noise) / GT/noise``
  (EMQA's "% increase after retraining"); ``recovered_pct`` is the share of the drop that retraining
  wins back. For VO the same with the VO poses, and ``smoothing_recovered_pct`` the share of the VO
  drop that the smoothed poses win back (our target: at least 50).
- :func:`sweep`: the GT-trained models of seed 0 scored on memories built under each pose source at
  each noise multiplier.

:func:`fig8` and :func:`sweep` run as resumable stages (:class:`~posenoise.robustness.stages.StageRunner`).
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch
from tqdm import tqdm

from posenoise.config import Config, seed_stream
from posenoise.datasets.render import Camera, Renderer
from posenoise.errors import PosenoiseError
from posenoise.geometry import integrate
from posenoise.robustness.stages import StageRunner

__all__ = ["PAPER_TABLE2", "PAPER_FIG8", "FIG8_METRICS", "noise_at", "table2", "fig8", "sweep", "summarise_fig8",
           "calibrate_smoother"]

PAPER_TABLE2 = {"Noise 0.5x (independent)": {"rmse_x": 0.068, "rmse_z": 0.066},
                "Noise 1x (independent)": {"rmse_x": 0.090, "rmse_z": 0.088},
                "Egomotion (re-trained)": {"rmse_x": 1.448, "rmse_z": 1.346},
                "Egomotion (pre-trained)": {"rmse_x": 11.074, "rmse_z": 10.386}}
PAPER_FIG8 = {"semmap_miou": {"drop_pct": -43.0, "gain_pct": 6.0},
              "smnetdecoder_iou": {"drop_pct": -41.0, "gain_pct": 19.0},
              "lingunet_iou": {"drop_pct": -39.0, "gain_pct": 10.0}}
FIG8_METRICS = ("semmap_miou", "smnetdecoder_iou", "lingunet_iou")
FIG8_TITLES = {"semmap_miou": "(a) semantic map mIoU", "smnetdecoder_iou": "(b) SMNetDecoder QA IoU",
               "lingunet_iou": "(c) LingUNet QA IoU"}
TRAIN_CONDITIONS = ("GT", "Noise1x")
SMOOTHER_LABELS = {"gtsam": "VO + gtsam (LM)", "isam2": "VO + gtsam (iSAM2)", "ekf": "VO + EKF", "ukf": "VO + UKF"}


def noise_at(noise: str, multiplier: float) -> str:
    """``"[ROBOT/]CTRL[:M]"`` at ``multiplier`` times its multiplier: ``noise_at("ILQR:1.0", 0.5) == "ILQR:0.5"``."""
    from posenoise.vo.train import parse_actuation_noise

    model = parse_actuation_noise(noise)
    if model is None:
        raise PosenoiseError(f"study noise {noise!r}: a noise model is needed, not 'none'")
    return f"{model.robot}/{model.controller}:{model.multiplier * float(multiplier):g}"


def _renderers(scene, hfov_deg: float) -> Callable:
    cache: dict = {}

    def renderer_for(hw):
        if tuple(hw) not in cache:
            cache[tuple(hw)] = Renderer(scene, Camera(hw[1], hw[0], hfov_deg))
        return cache[tuple(hw)]
    return renderer_for


# --------------------------------------------------------------------------------------------
# Table 2
# --------------------------------------------------------------------------------------------


def table2(out: str | os.PathLike, *, tours_dir: str | os.PathLike, vo_dir: str | os.PathLike,
           vo_pretrained: str | os.PathLike | None = None, noise: str = "ILQR:1.0",
           smoothers: Sequence[str] | None = None, seed: int = 0, max_steps: int | None = None,
           hfov_deg: float = 90.0, force: bool = False, progress: bool = True) -> list[dict[str, Any]]:
    """EMQA's Table 2 plus the driven rows (module docstring) into ``out``; returns the rows."""
    from posenoise.noise.experiments import load_tour_set
    from posenoise.noise.poses import commanded_trajectory
    from posenoise.robustness.plots import plot_trajectories
    from posenoise.robustness.pose_sources import driven_vo, smoothing_streams, tour_poses
    from posenoise.robustness.smoothing import (SMOOTHERS, action_odometry, joint_noise_path, nees, nees_bounds, smooth,
                                                vo_odometry, vo_sigmas)
    from posenoise.runs import open_run
    from posenoise.vo.evaluate import _crop, trajectory_metrics
    from posenoise.vo.predict import load_vo_set
    from posenoise.vo.train import parse_actuation_noise

    smoothers = tuple(SMOOTHERS if smoothers is None else smoothers)
    for m in smoothers:
        if m not in SMOOTHERS:
            raise PosenoiseError(f"--smoothers: unknown smoother {m!r}; expected some of {', '.join(SMOOTHERS)}")
    drive = parse_actuation_noise(noise_at(noise, 1.0))
    vo = load_vo_set(vo_dir)
    joint = joint_noise_path(vo_dir, drive).is_file()
    pre = load_vo_set(vo_pretrained) if vo_pretrained is not None else None
    sigmas = vo_sigmas(vo.files)
    ts = load_tour_set(tours_dir)
    run = open_run(out, experiment="table2", force=force, tours=str(Path(tours_dir).resolve()), vo=vo.describe(),
                   vo_pretrained=None if pre is None else pre.describe(), noise=noise, smoothers=list(smoothers),
                   seed=seed, max_steps=max_steps, vo_sigmas={int(k): v.tolist() for k, v in sigmas.items()})
    smooth_names = SMOOTHER_LABELS
    gt_rows = ["Noise 0.5x (independent)", "Noise 1x (independent)", "Egomotion (re-trained)"] + (
        ["Egomotion (pre-trained)"] if pre is not None else [])
    dr_rows = ["Dead reckoning (commands)", "Actuation model (commands + mean)", "VO"] + [smooth_names[m] for m in smoothers]
    if joint:  # the calibrated fusion above; the streams taken as independent for comparison
        dr_rows.append("VO + gtsam (LM), streams as independent")
    est: dict[str, list[np.ndarray]] = {n: [] for n in gt_rows + dr_rows}
    gt_truth, dr_truth, nees_vals = [], [], {m: [] for m in smoothers}
    covs_first: dict[str, np.ndarray] = {}
    tours, bumps = [], []
    for k, tour in enumerate(tqdm(ts.tours, desc="table2 tours", disable=not progress)):
        if max_steps and tour.num_steps > max_steps:
            tour = _crop(tour, max_steps)
        tours.append(tour)
        grid, rf = ts.grids[k], _renderers(ts.scenes[k], hfov_deg)
        gt_truth.append(tour.poses)
        for name, mult in (("Noise 0.5x (independent)", 0.5), ("Noise 1x (independent)", 1.0)):
            rng = np.random.default_rng(seed_stream(seed, f"table2:independent:{mult}:{tour.tour_id}"))
            est[name].append(tour_poses(f"independent:{noise_at(noise, mult)}", tour, grid, rng).estimate)
        est["Egomotion (re-trained)"].append(integrate(driven_vo(vo, tour, grid, None, None, rf)[1],
                                                       start=tour.poses[0]))
        if pre is not None:  # zero-shot on the tours' spec, as EMQA used PointNav-VO's released models
            est["Egomotion (pre-trained)"].append(integrate(driven_vo(pre, tour, grid, None, None, rf)[1],
                                                            start=tour.poses[0]))
        rng = np.random.default_rng(seed_stream(seed, f"table2:drive:{tour.tour_id}"))
        truth, d, collided = driven_vo(vo, tour, grid, drive, rng, rf)
        dr_truth.append(truth)
        bumps.append(float(np.mean(collided)))
        act = action_odometry(tour.actions, tour.spec, drive, collided=collided)
        est["Dead reckoning (commands)"].append(commanded_trajectory(tour.actions, tour.spec, truth[0]))
        est["Actuation model (commands + mean)"].append(integrate(act.deltas, start=truth[0]))
        est["VO"].append(integrate(d, start=truth[0]))
        streams = smoothing_streams(vo, vo_dir, tour, drive, d, collided)
        if joint:
            est["VO + gtsam (LM), streams as independent"].append(
                smooth("gtsam", truth[0], [act, vo_odometry(d, tour.actions, sigmas)]).poses)
        for m in smoothers:
            sm = smooth(m, truth[0], streams)
            est[smooth_names[m]].append(sm.poses)
            nees_vals[m].append(nees(sm.poses[1:], sm.covariances[1:], truth[1:]))
            if k == 0:
                covs_first[smooth_names[m]] = sm.covariances
    rows = []
    for name in gt_rows + dr_rows:
        truths = gt_truth if name in gt_rows else dr_truth
        row = {"method": name, "protocol": "GT path" if name in gt_rows else f"driven ({noise_at(noise, 1.0)})",
               **trajectory_metrics(truths, est[name]), "tours": len(truths),
               "steps_mean": float(np.mean([t.num_steps for t in tours]))}
        if name in PAPER_TABLE2:
            row.update({f"paper_{k}": v for k, v in PAPER_TABLE2[name].items()})
        for m in smoothers:
            if smooth_names[m] == name:
                v = np.concatenate(nees_vals[m])
                lo, hi = nees_bounds(1)  # one pose's NEES: chi-square(3)
                row.update(nees_mean=float(v.mean()), nees_median=float(np.median(v)),
                           nees_in_95=float(np.mean((v >= lo) & (v <= hi))))
        rows.append(row)
    first_smoother = smooth_names[smoothers[0]] if smoothers else None
    shown = {n: est[n][0] for n in ("Dead reckoning (commands)", "VO", first_smoother) if n}
    gt_shown = {n: est[n][0] for n in ("Egomotion (re-trained)", "Egomotion (pre-trained)") if n in est}
    run.write_bytes("trajectories.png", plot_trajectories(ts.scenes[0], tours[0].poses, gt_shown, dr_truth[0], shown,
                                                          covs_first.get(first_smoother), noise=noise_at(noise, 1.0)))
    run.write_results(rows, paper=PAPER_TABLE2, noise=noise_at(noise, 1.0), collided_step_fraction=float(np.mean(bumps)),
                      joint_calibration=str(joint_noise_path(vo_dir, drive)) if joint else None)
    return rows


def calibrate_smoother(models_dir: str | os.PathLike, tours_dir: str | os.PathLike, *, noise: str = "ILQR:1.0",
                       seed: int = 0, max_steps: int | None = None, hfov_deg: float = 90.0,
                       progress: bool = False) -> dict[str, Any]:
    """Fit the joint (action, VO) residual model on the tours of ``tours_dir`` (calibration houses,
    never the test ones) driven with ``noise``, and store it beside the VO models
    (:func:`~posenoise.robustness.smoothing.joint_noise_path`), where the smoothed pose sources find it."""
    from posenoise.geometry import deltas as pose_deltas
    from posenoise.noise.experiments import load_tour_set
    from posenoise.robustness.pose_sources import driven_vo
    from posenoise.robustness.smoothing import action_odometry, fit_joint_noise, joint_noise_path, save_joint_noise
    from posenoise.vo.evaluate import _crop
    from posenoise.vo.predict import load_vo_set
    from posenoise.vo.train import parse_actuation_noise

    vo = load_vo_set(models_dir)
    drive = parse_actuation_noise(noise_at(noise, 1.0))
    ts = load_tour_set(tours_dir)
    rec: dict[str, list] = {"actions": [], "collided": [], "action_deltas": [], "vo_deltas": [], "true_deltas": []}
    for k, tour in enumerate(tqdm(ts.tours, desc="calibration tours", disable=not progress)):
        if max_steps and tour.num_steps > max_steps:
            tour = _crop(tour, max_steps)
        rng = np.random.default_rng(seed_stream(seed, f"smoother_calibration:{tour.tour_id}"))
        truth, d, collided = driven_vo(vo, tour, ts.grids[k], drive, rng, _renderers(ts.scenes[k], hfov_deg))
        rec["actions"].append(tour.actions)
        rec["collided"].append(collided)
        rec["action_deltas"].append(action_odometry(tour.actions, tour.spec, drive).deltas)
        rec["vo_deltas"].append(d)
        rec["true_deltas"].append(pose_deltas(truth))
    joint = fit_joint_noise(**rec, noise=noise_at(noise, 1.0))
    path = save_joint_noise(joint, joint_noise_path(models_dir, drive))
    return {"file": str(path), "tours": len(ts.tours), "steps": int(sum(a.size for a in rec["actions"])),
            "models": {f"{a}:{b}": n for (a, b), n in joint.counts.items()}}


# --------------------------------------------------------------------------------------------
# Fig. 8
# --------------------------------------------------------------------------------------------


def eval_sources(cfg: Config, vo_dir: str | os.PathLike | None) -> dict[str, str]:
    """The pose sources the memories are evaluated under: GT, Noise1x, and with a VO set, VO and VO+smoother."""
    st = cfg.study
    n = noise_at(st.noise, 1.0)
    out = {"GT": "gt", "Noise1x": f"independent:{n}"}
    if vo_dir is not None:
        out["VO"] = f"vo:{vo_dir}@{n}"
        out[f"VO+{st.smoother}"] = f"smoothed:{st.smoother}:vo:{vo_dir}@{n}"
    return out


def _with_seed(cfg: Config, seed: int) -> Config:
    return dataclasses.replace(cfg, seed=seed)


def _section_key(cfg: Config, *sections: str) -> dict:
    return {s: dataclasses.asdict(getattr(cfg, s)) for s in sections}


def _memory_stage(runner: StageRunner, name: str, cfg: Config, tours_stage: str, pose: str, pose_key: str,
                  features: str, features_dep: Sequence[str], deps_extra: Sequence[str] = (), limit: int | None = None,
                  progress: bool = False) -> Path:
    from posenoise.robustness.jobs import memory_build

    key = {"pose": pose_key, "features": features.split(":")[0], "seed": cfg.seed, "limit": limit,
           **_section_key(cfg, "sim", "memory", "qa")}
    return runner.run(name, lambda d: memory_build(cfg, runner.path(tours_stage), d, pose=pose, features=features,
                                                   short=True, limit=limit, force=True, progress=progress),
                      key=key, deps=[tours_stage, *features_dep, *deps_extra])


def _score(mapper, qa_model, qa_rec, episodes) -> tuple[dict[str, float], dict]:
    """semmap mIoU, SMNetDecoder and LingUNet mean IoU of one (mapper, QA model) on episodes; plus one
    example for the qualitative figure."""
    from posenoise.metrics import answer_scores
    from posenoise.robustness.qa import smnet_decoder_answer
    from posenoise.robustness.qa_jobs import _predict, episode_memory
    from posenoise.robustness.semmap_jobs import score_semmaps

    sem, obs, smd, lu, gts, example = [], [], [], [], [], {}
    with torch.no_grad():
        for ep in episodes:
            mem = episode_memory(mapper, ep, temporal=qa_rec["temporal"], segments=qa_rec["segments"])
            sem.append(mem["semantic"].numpy())
            obs.append(mem["observed"].numpy())
            for q in range(len(ep.questions)):
                smd.append(smnet_decoder_answer(mem["semantic"], mem["temporal"], ep.questions[q]).float().numpy())
                lu.append(_predict(qa_model, mem, ep, q).numpy())
                gts.append(ep.answers[q])
                if not example:
                    example = {"tour_id": ep.tour_id, "question": ep.questions[q].text, "semantic": sem[-1],
                               "observed": obs[-1], "answer": ep.answers[q], "lingunet": lu[-1], "gt_semantic": ep.gt_semantic}
    s = score_semmaps(sem, episodes, obs)
    out = {"semmap_miou": s["miou"], "semmap_bf1": s["bf1"]}
    for name, preds in (("smnetdecoder", smd), ("lingunet", lu)):
        a = answer_scores(preds, gts)
        out.update({f"{name}_iou": a.mean_iou, f"{name}_recall": a.mean_recall, f"{name}_precision": a.mean_precision})
    out["questions"] = len(gts)
    out["episodes"] = len(episodes)
    out["pose_rmse_m"] = float(np.mean([e.pose_rmse_m for e in episodes]))
    return out, example


def _mean_std(values: Sequence[float]) -> tuple[float, float]:
    v = np.asarray(values, dtype=np.float64)
    return float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else 0.0


def summarise_fig8(rows: list[dict[str, Any]], eval_names: Sequence[str]) -> dict[str, Any]:
    """Mean and std over seeds per (train, eval) condition and metric, with the paper's percentages."""
    cond: dict[str, dict[str, dict[str, float]]] = {}
    for tc in TRAIN_CONDITIONS:
        for ec in eval_names:
            sel = [r for r in rows if r["train"] == tc and r["eval"] == ec]
            if not sel:
                continue
            cond[f"{tc}/{ec}"] = {}
            for m in FIG8_METRICS:
                mean, std = _mean_std([r[m] for r in sel])
                cond[f"{tc}/{ec}"][m] = {"mean": mean, "std": std, "seeds": len(sel)}

    def pct(a: float, b: float) -> float | None:
        return None if not b else 100.0 * (a - b) / b

    out: dict[str, Any] = {"conditions": cond, "metrics": {}}
    for m in FIG8_METRICS:
        g = lambda c: cond.get(c, {}).get(m, {}).get("mean")  # noqa: E731
        gg, gn, nn = g("GT/GT"), g("GT/Noise1x"), g("Noise1x/Noise1x")
        d: dict[str, Any] = {"paper": PAPER_FIG8[m]}
        if None not in (gg, gn, nn):
            sd = lambda c: cond[c][m]["std"]  # noqa: E731
            d.update(drop_pct=pct(gn, gg), gain_pct=pct(nn, gn),
                     recovered_pct=None if gg == gn else 100.0 * (nn - gn) / (gg - gn),
                     # a change counts only beyond the seed spread (the two conditions' stds added)
                     drop_beyond_spread=bool(gg - gn > sd("GT/GT") + sd("GT/Noise1x")),
                     gain_beyond_spread=bool(nn - gn > sd("Noise1x/Noise1x") + sd("GT/Noise1x")))
        vo = next((e for e in eval_names if e == "VO"), None)
        smoothed = next((e for e in eval_names if e.startswith("VO+")), None)
        if vo and gg is not None and g(f"GT/{vo}") is not None:
            gv = g(f"GT/{vo}")
            d["vo_drop_pct"] = pct(gv, gg)
            if g(f"Noise1x/{vo}") is not None:
                d["vo_gain_after_noise_training_pct"] = pct(g(f"Noise1x/{vo}"), gv)
            if smoothed and g(f"GT/{smoothed}") is not None:
                gs = g(f"GT/{smoothed}")
                d["smoothed_drop_pct"] = pct(gs, gg)
                d["smoothing_recovered_pct"] = None if gg == gv else 100.0 * (gs - gv) / (gg - gv)
        out["metrics"][m] = d
    return out


def fig8(runner: StageRunner, cfg: Config, *, train_tours: str, test_tours: str, vo_stage: str | None,
         features: str = "oracle", features_dep: Sequence[str] = (), prefix: str = "fig8",
         progress: bool = False) -> dict[str, Any]:
    """Run Fig. 8 as stages under ``runner`` (module docstring); ``train_tours`` / ``test_tours`` /
    ``vo_stage`` name stages of the same runner. Returns the summary (also in ``<prefix>/eval``)."""
    from posenoise.robustness.plots import plot_fig8, plot_qualitative
    from posenoise.robustness.qa_jobs import load_qa_model, qa_train
    from posenoise.robustness.semmap_jobs import load_episodes, load_mapper, semmap_train
    from posenoise.runs import open_run

    st = cfg.study
    vo_dir = None if vo_stage is None else str(runner.path(vo_stage))
    sources = eval_sources(cfg, vo_dir)
    vo_deps = [] if vo_stage is None else [vo_stage]
    seeds = [cfg.seed + k for k in range(st.seeds)]
    mem: dict[str, str] = {}
    mem["train/GT"] = f"{prefix}/memory/train_GT"
    _memory_stage(runner, mem["train/GT"], cfg, train_tours, "gt", "gt", features, features_dep, progress=progress)
    for s in seeds:
        mem[f"train/Noise1x/{s}"] = f"{prefix}/memory/train_Noise1x_s{s}"
        _memory_stage(runner, mem[f"train/Noise1x/{s}"], _with_seed(cfg, s), train_tours, sources["Noise1x"],
                      sources["Noise1x"], features, features_dep, progress=progress)
    for name, src in sources.items():
        mem[f"test/{name}"] = f"{prefix}/memory/test_{name.replace('+', '_')}"
        key = src if vo_dir is None else src.replace(vo_dir, "VO")
        _memory_stage(runner, mem[f"test/{name}"], cfg, test_tours, src, key, features, features_dep,
                      deps_extra=vo_deps if name.startswith("VO") else (), progress=progress)
    models = []
    for s in seeds:
        cs = _with_seed(cfg, s)
        for tc in TRAIN_CONDITIONS:
            m_stage = mem["train/GT"] if tc == "GT" else mem[f"train/Noise1x/{s}"]
            sm, qa = f"{prefix}/models/s{s}/semmap_{tc}", f"{prefix}/models/s{s}/lingunet_{tc}"
            # train=Noise1x: by default the GT-trained models fine-tuned on noisy memories (half the epochs)
            tune = tc != "GT" and st.retrain == "finetune"
            sm_init = f"{prefix}/models/s{s}/semmap_GT" if tune else None
            qa_init = f"{prefix}/models/s{s}/lingunet_GT" if tune else None
            se = max(1, st.semmap_epochs // 2) if tune else st.semmap_epochs
            qe = max(1, st.qa_epochs // 2) if tune else st.qa_epochs
            runner.run(sm, lambda d, cs=cs, m_stage=m_stage, se=se, init=sm_init: semmap_train(
                cs, runner.path(m_stage), d, epochs=se, init=None if init is None else runner.path(init), force=True,
                progress=progress),
                key={"seed": s, "epochs": se, "init": sm_init, **_section_key(cfg, "memory")},
                deps=[m_stage] + ([sm_init] if sm_init else []))
            runner.run(qa, lambda d, cs=cs, m_stage=m_stage, sm=sm, qe=qe, init=qa_init: qa_train(
                cs, runner.path(m_stage), runner.path(sm), d, kind="lingunet", epochs=qe,
                init=None if init is None else runner.path(init), force=True, progress=progress),
                key={"seed": s, "epochs": qe, "init": qa_init, **_section_key(cfg, "memory", "qa")},
                deps=[m_stage, sm] + ([qa_init] if qa_init else []))
            models.append((s, tc, sm, qa))

    def evaluate(d: Path) -> None:
        rows, examples = [], {}
        loaded = [(s, tc, load_mapper(runner.path(sm)), *load_qa_model(runner.path(qa), kind="lingunet"))
                  for s, tc, sm, qa in models]
        for ec in sources:
            episodes = load_episodes(runner.path(mem[f"test/{ec}"]))
            for s, tc, mapper, model, rec in tqdm(loaded, desc=f"fig8 eval on {ec}", disable=not progress):
                scores, ex = _score(mapper, model, rec, episodes)
                rows.append({"seed": s, "train": tc, "eval": ec, "pose_source": episodes[0].pose_source.replace(
                    vo_dir or "\0", "VO"), **scores})
                if s == seeds[0]:
                    examples[f"{tc}/{ec}"] = ex
        summary = summarise_fig8(rows, list(sources))
        run = open_run(d, experiment="fig8", config=cfg, force=True, sources=sources, seeds=seeds)
        run.write_bytes("fig8.png", plot_fig8(summary, list(sources)))
        run.write_bytes("qualitative.png", plot_qualitative(examples))
        run.write_results(rows, paper=PAPER_FIG8, summary=summary)

    deps = [v for v in mem.values()] + [x for _, _, sm, qa in models for x in (sm, qa)]
    d = runner.run(f"{prefix}/eval", evaluate, key={"sources": list(sources), "seeds": seeds}, deps=deps)
    return json.loads((d / "results.json").read_text())["summary"]


# --------------------------------------------------------------------------------------------
# Sweep
# --------------------------------------------------------------------------------------------


def sweep_sources(cfg: Config, vo_dir: str | None, multiplier: float) -> dict[str, str]:
    """The pose sources of the sweep at one multiplier (at 0 the noisy kinds become their noiseless selves)."""
    st = cfg.study
    n = noise_at(st.noise, multiplier)
    out = {"independent": "gt" if multiplier == 0 else f"independent:{n}",
           "dead_reckoning": "gt" if multiplier == 0 else f"dead_reckoning:{n}"}
    if vo_dir is not None:
        out["vo"] = f"vo:{vo_dir}" if multiplier == 0 else f"vo:{vo_dir}@{n}"
        out[f"vo+{st.smoother}"] = f"smoothed:{st.smoother}:vo:{vo_dir}@{n}"
    return out


def sweep(runner: StageRunner, cfg: Config, *, test_tours: str, vo_stage: str | None, models_prefix: str = "fig8",
          features: str = "oracle", features_dep: Sequence[str] = (), prefix: str = "sweep",
          progress: bool = False) -> list[dict[str, Any]]:
    """Run the sweep as stages (module docstring), with the seed-0 GT-trained models of ``models_prefix``."""
    from posenoise.noise.experiments import parse_multipliers
    from posenoise.robustness.plots import plot_sweep
    from posenoise.robustness.qa_jobs import load_qa_model
    from posenoise.robustness.semmap_jobs import load_episodes, load_mapper
    from posenoise.runs import open_run

    st = cfg.study
    mults = parse_multipliers(st.sweep_multipliers)
    vo_dir = None if vo_stage is None else str(runner.path(vo_stage))
    limit = st.sweep_tours or None
    points, stages = [], {}
    for m in mults:
        for kind, src in sweep_sources(cfg, vo_dir, m).items():
            key = src if vo_dir is None else src.replace(vo_dir, "VO")
            safe = key.replace(":", "_").replace("/", "-").replace("@", "_at_")
            name = f"{prefix}/memory/{safe}"
            if name not in stages.values():
                _memory_stage(runner, name, cfg, test_tours, src, key, features, features_dep,
                              deps_extra=[vo_stage] if src.startswith(("vo", "smoothed")) else (), limit=limit,
                              progress=progress)
            stages[(kind, m)] = name
            points.append((kind, m))
    s0 = cfg.seed
    sm, qa = f"{models_prefix}/models/s{s0}/semmap_GT", f"{models_prefix}/models/s{s0}/lingunet_GT"

    def evaluate(d: Path) -> None:
        mapper = load_mapper(runner.path(sm))
        model, rec = load_qa_model(runner.path(qa), kind="lingunet")
        rows, scored = [], {}
        for kind, m in tqdm(points, desc="sweep eval", disable=not progress):
            name = stages[(kind, m)]
            if name not in scored:
                scored[name] = _score(mapper, model, rec, load_episodes(runner.path(name)))[0]
            rows.append({"source": kind, "multiplier": m, "stage": name, **scored[name]})
        run = open_run(d, experiment="sweep", config=cfg, force=True, multipliers=mults)
        run.write_bytes("sweep.png", plot_sweep(rows))
        run.write_results(rows)

    runner.run(f"{prefix}/eval", evaluate, key={"multipliers": mults, "points": [list(p) for p in points]},
               deps=sorted(set(stages.values())) + [sm, qa])
    return json.loads((runner.path(f"{prefix}/eval") / "results.json").read_text())["rows"]


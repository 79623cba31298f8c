"""EMQA's Fig. 8: retraining the memory and QA models on noisy poses.

For (a) semantic-map mIoU, (b) SMNetDecoder QA IoU, (c) LingUNet QA IoU, models trained on memories
built with GT poses or with Noise1x poses (``seeds`` model seeds each; with ``study.retrain:
finetune`` the Noise1x models are the GT-trained ones fine-tuned on the noisy memories for half the
epochs, our reading of EMQA's "re-train our model so that it adapts"), scored on held-out memories
built with GT, Noise1x, driven-VO and smoothed-VO poses. ``drop_pct`` is ``100 (GT/noise - GT/GT) /
GT/GT``; ``gain_pct`` is ``100 (noise/noise - GT/noise) / GT/noise`` (EMQA's "% increase after
retraining"); ``recovered_pct`` is the share of the drop that retraining wins back. For VO the same
with the VO poses, and ``smoothing_recovered_pct`` the share of the VO drop that the smoothed poses
win back (our target: at least 50).

:func:`fig8` runs as resumable stages (:class:`~posenoise.robustness.stages.StageRunner`).
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from posenoise.config import Config
from posenoise.emqa.qa import smnet_decoder_answer
from posenoise.emqa.qa_train import episode_memory, load_qa_model, predict_answer, qa_train
from posenoise.emqa.semmap_train import load_episodes, load_mapper, score_semmaps, semmap_train
from posenoise.metrics import answer_scores
from posenoise.noise.actuation import LoCoBotNoise
from posenoise.paper import FIG8_METRICS, PAPER_FIG8, TRAIN_CONDITIONS
from posenoise.progress import progress_bar
from posenoise.robustness.memories import memory_build
from posenoise.robustness.plots import plot_fig8, plot_qualitative
from posenoise.robustness.pose_sources import PoseSource
from posenoise.robustness.stages import StageRunner
from posenoise.runs import open_run
from posenoise.training import Stopping

__all__ = ["study_noise", "eval_sources", "stage_key", "memory_stage", "score_episodes", "summarise_fig8", "fig8"]


def study_noise(cfg: Config) -> LoCoBotNoise:
    """The study's Noise1x (``study.noise``)."""
    return LoCoBotNoise.parse(cfg.study.noise)


def eval_sources(cfg: Config, vo_dir: str | os.PathLike | None) -> dict[str, PoseSource]:
    """The pose sources the memories are evaluated under: GT, Noise1x, and with a VO set, VO and VO+smoother."""
    st = cfg.study
    n = study_noise(cfg)
    out = {"GT": PoseSource("gt"), "Noise1x": PoseSource("independent", noise=n)}
    if vo_dir is not None:
        out["VO"] = PoseSource("vo", noise=n, models_dir=str(vo_dir))
        out[f"VO+{st.smoother}"] = PoseSource("smoothed", noise=n, models_dir=str(vo_dir), method=st.smoother)
    return out


def stage_key(source: PoseSource) -> str:
    """The pose source as a stage key: its VO models directory (a stage of the same run) named ``VO``."""
    return str(dataclasses.replace(source, models_dir="VO") if source.models_dir else source)


def _with_seed(cfg: Config, seed: int) -> Config:
    return dataclasses.replace(cfg, seed=seed)


def _section_key(cfg: Config, *sections: str) -> dict:
    return {s: dataclasses.asdict(getattr(cfg, s)) for s in sections}


def memory_stage(runner: StageRunner, name: str, cfg: Config, tours_stage: str, pose: PoseSource, *,
                 features: str, features_dep: Sequence[str], deps_extra: Sequence[str] = (), limit: int | None = None,
                 progress: bool = False) -> Path:
    """The memories of ``tours_stage``'s short tours under ``pose`` as stage ``name``."""
    key = {"pose": stage_key(pose), "features": features.split(":")[0], "seed": cfg.seed, "limit": limit,
           **_section_key(cfg, "sim", "memory", "qa")}
    return runner.run(name, lambda d: memory_build(cfg, runner.path(tours_stage), d, pose=pose, features=features,
                                                   short=True, limit=limit, force=True, progress=progress),
                      key=key, deps=[tours_stage, *features_dep, *deps_extra])


def score_episodes(mapper, qa_model, qa_rec, episodes) -> tuple[dict[str, float], dict]:
    """semmap mIoU, SMNetDecoder and LingUNet mean IoU of one (mapper, QA model) on episodes; plus one
    example for the qualitative figure."""
    sem, obs, smd, lu, gts, example = [], [], [], [], [], {}
    with torch.no_grad():
        for ep in episodes:
            mem = episode_memory(mapper, ep, temporal=qa_rec["temporal"], segments=qa_rec["segments"])
            sem.append(mem["semantic"].numpy())
            obs.append(mem["observed"].numpy())
            for q in range(len(ep.questions)):
                smd.append(smnet_decoder_answer(mem["semantic"], mem["temporal"], ep.questions[q]).float().numpy())
                lu.append(predict_answer(qa_model, mem, ep, q).numpy())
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
    st = cfg.study
    vo_dir = None if vo_stage is None else str(runner.path(vo_stage))
    sources = eval_sources(cfg, vo_dir)
    vo_deps = [] if vo_stage is None else [vo_stage]
    seeds = [cfg.seed + k for k in range(st.seeds)]
    mem: dict[str, str] = {}
    mem["train/GT"] = f"{prefix}/memory/train_GT"
    memory_stage(runner, mem["train/GT"], cfg, train_tours, sources["GT"], features=features, features_dep=features_dep,
                 progress=progress)
    for s in seeds:
        mem[f"train/Noise1x/{s}"] = f"{prefix}/memory/train_Noise1x_s{s}"
        memory_stage(runner, mem[f"train/Noise1x/{s}"], _with_seed(cfg, s), train_tours, sources["Noise1x"],
                     features=features, features_dep=features_dep, progress=progress)
    for name, src in sources.items():
        mem[f"test/{name}"] = f"{prefix}/memory/test_{name.replace('+', '_')}"
        memory_stage(runner, mem[f"test/{name}"], cfg, test_tours, src, features=features, features_dep=features_dep,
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
                cs, runner.path(m_stage), d, stopping=Stopping(se, se), init=None if init is None else runner.path(init), force=True,
                progress=progress),
                key={"seed": s, "epochs": se, "init": sm_init, **_section_key(cfg, "memory")},
                deps=[m_stage] + ([sm_init] if sm_init else []))
            runner.run(qa, lambda d, cs=cs, m_stage=m_stage, sm=sm, qe=qe, init=qa_init: qa_train(
                cs, runner.path(m_stage), runner.path(sm), d, kind="lingunet", stopping=Stopping(qe, qe),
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
            for s, tc, mapper, model, rec in progress_bar(loaded, desc=f"fig8 eval on {ec}", enabled=progress):
                scores, ex = score_episodes(mapper, model, rec, episodes)
                rows.append({"seed": s, "train": tc, "eval": ec, "pose_source": episodes[0].pose_source.replace(
                    vo_dir or "\0", "VO"), **scores})
                if s == seeds[0]:
                    examples[f"{tc}/{ec}"] = ex
        summary = summarise_fig8(rows, list(sources))
        run = open_run(d, experiment="fig8", config=cfg, force=True, sources={k: str(v) for k, v in sources.items()},
                       seeds=seeds)
        run.write_bytes("fig8.png", plot_fig8(summary, list(sources)))
        run.write_bytes("qualitative.png", plot_qualitative(examples))
        run.write_results(rows, paper=PAPER_FIG8, summary=summary)

    deps = [v for v in mem.values()] + [x for _, _, sm, qa in models for x in (sm, qa)]
    d = runner.run(f"{prefix}/eval", evaluate, key={"sources": list(sources), "seeds": seeds}, deps=deps)
    return json.loads((d / "results.json").read_text())["summary"]

"""EMQA's Fig. 8 inside ``posenoise reproduce``: the Fig. 8 study's base setup at the profile's size,
scored under VO and smoothed poses as well.

For (a) semantic-map mIoU, (b) SMNetDecoder QA IoU and (c) LingUNet QA IoU, the models are the Fig. 8
study's (:mod:`posenoise.robustness.fig8_study`, the same stages, so the same code trains both): per
seed of ``fig8.seeds``, a mapper and a LingUNet trained on GT poses, and a pair trained on Noise1x
poses in the first regime of ``fig8.regimes`` (``scratch``: from new weights; ``finetune``: from the
GT pair), each with early stopping on the validation houses, at ``memory.cell_size_m`` cells on
``fig8.crop_m`` crops, with ``fig8.features`` and a Noise1x draw per epoch (``fig8.train_noise``).

``fig8/eval`` scores every pair on the held-out houses' short tours at GT poses, at ``fig8.eval_draws``
Noise1x draws (their mean is the seed's score), and, with a VO set, on driven-VO and smoothed-VO
poses: the agent drives each tour with ``study.noise`` and the memory is placed at the VO's estimate
(:mod:`posenoise.robustness.pose_sources`). Every draw belongs to the model's seed, so the GT- and
the noise-trained models of a seed see the same poses. With ``fig8.full_tours``, GT and Noise1x also
on the whole houses. ``drop_pct`` is ``100 (GT/noise - GT/GT) / GT/GT``; ``gain_pct`` is ``100
(noise/noise - GT/noise) / GT/noise`` (EMQA's "% increase after retraining"); ``recovered_pct`` the
share of the drop that retraining wins back. For VO the same with the VO poses, and
``smoothing_recovered_pct`` the share of the VO drop that the smoothed poses win back.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from posenoise.config import Config
from posenoise.emqa.qa_train import load_qa_model
from posenoise.emqa.semmap_train import load_mapper
from posenoise.noise.actuation import LoCoBotNoise
from posenoise.paper import FIG8_METRICS, PAPER_FIG8, TRAIN_CONDITIONS
from posenoise.progress import progress_bar
from posenoise.robustness.fig8_setups import Fig8Setup, base_setup
from posenoise.robustness.fig8_study import fig8_context, model_pairs, train_models
from posenoise.robustness.plots import plot_fig8, plot_qualitative
from posenoise.robustness.pose_sources import PoseSource, source_label
from posenoise.robustness.scoring import score_episodes
from posenoise.robustness.stages import StageRunner
from posenoise.runs import open_run
from posenoise.vo.predict import load_vo_set

__all__ = ["study_noise", "eval_sources", "fig8_setup", "fig8_models", "summarise_fig8", "fig8"]


def study_noise(cfg: Config) -> LoCoBotNoise:
    """The study's actuation noise (``study.noise``): the VO's training noise, the driving noise."""
    return LoCoBotNoise.parse(cfg.study.noise)


def eval_sources(cfg: Config, vo_dir: str | os.PathLike | None) -> dict[str, PoseSource]:
    """The pose sources the models are scored under: GT, Noise1x (``fig8.noise``), and with a VO set,
    driven VO and VO + ``study.smoother`` (driven with ``study.noise``)."""
    out = {"GT": PoseSource("gt"), "Noise1x": PoseSource("independent", noise=LoCoBotNoise.parse(cfg.fig8.noise))}
    if vo_dir is not None:
        n = study_noise(cfg)
        out["VO"] = PoseSource("vo", noise=n, models_dir=str(vo_dir))
        out[f"VO+{cfg.study.smoother}"] = PoseSource("smoothed", noise=n, models_dir=str(vo_dir),
                                                      method=cfg.study.smoother)
    return out


def fig8_setup(cfg: Config) -> Fig8Setup:
    """The study's base setup (:func:`~posenoise.robustness.fig8_setups.base_setup`) with its first
    retraining regime only: ``reproduce`` trains one Noise1x pair per seed."""
    base = base_setup(cfg)
    return dataclasses.replace(base, regimes=base.regimes[:1])


def fig8_models(cfg: Config, seed: int) -> dict[str, tuple[str, str]]:
    """``{"GT": (mapper stage, LingUNet stage), "Noise1x": (...)}`` of one seed."""
    return {tc: (m, q) for tc, (_, m, q) in zip(TRAIN_CONDITIONS, model_pairs(fig8_setup(cfg), seed))}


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
                d["smoothing_recovered_pct"] = None if gg == gv else 100.0 * (gs - gv) / (gg - gv)
                d["smoothed_drop_pct"] = pct(gs, gg)
        out["metrics"][m] = d
    return out


def _episodes(ctx, setup: Fig8Setup, sources: Mapping[str, PoseSource], seed: int, tours: str, vo_set) -> dict:
    """``{eval condition: [episodes of each draw]}`` of the held-out ``tours`` for one seed."""
    eps, draws = ctx.episodes, ctx.cfg.fig8.eval_draws
    views = eps.views(setup, "test", tours)
    out = {"GT": [eps.gt_episodes(setup, "test", tours)],
           "Noise1x": [[eps.noisy(setup, "test", v, f"fig8_eval_noise:{k}:{v.tour.tour_id}", seed, tours) for v in views]
                       for k in range(draws)]}
    driven = {name: src for name, src in sources.items() if src.kind in ("vo", "smoothed")}
    if driven and tours == "short":
        placed = eps.tracked(setup, "test", list(driven.values()), seed, vo_set=vo_set, purpose="fig8_eval_driven",
                             tours=tours)
        out.update({name: [placed[k]] for k, name in enumerate(driven)})
    return out


def _score(mapper, model, rec, draws: list[list]) -> tuple[dict[str, float], dict]:
    """The mean score over the draws of one condition, and the first draw's qualitative example."""
    scored = [score_episodes(mapper, model, rec, episodes) for episodes in draws]
    keys = [k for k, v in scored[0][0].items() if isinstance(v, float)]
    mean = {**scored[0][0], **{k: float(np.mean([s[k] for s, _ in scored])) for k in keys}, "draws": len(draws)}
    return mean, scored[0][1]


def _fit(runner: StageRunner, stage: str) -> dict[str, Any]:
    doc = json.loads((runner.path(stage) / "results.json").read_text())
    return {"stage": stage, **{k: doc[k] for k in ("best_epoch", "epochs", "converged", "best_score")}}


def fig8(runner: StageRunner, cfg: Config, *, data: Mapping[str, str], vo_stage: str | None,
         progress: bool = False) -> dict[str, Any]:
    """Run Fig. 8 as stages under ``runner`` (module docstring). ``data`` names the stages of the
    training and held-out tours (``train``, ``test``) and, for learned features, the encoder
    (``ego``); ``vo_stage`` the VO set's. Returns the summary (also in ``fig8/eval``)."""
    setup = fig8_setup(cfg)
    ctx = fig8_context(runner, cfg, data, progress=progress)
    vo_dir = None if vo_stage is None else str(runner.path(vo_stage))
    sources = eval_sources(cfg, vo_dir)
    models = [(s, tc, m, q) for s in setup.seeds for tc, (m, q) in zip(TRAIN_CONDITIONS, train_models(ctx, setup, s))]

    def evaluate(d: Path) -> None:
        vo_set = None if vo_dir is None else load_vo_set(vo_dir, tta=cfg.vo.tta_mode)
        rows, examples = [], {}
        tour_sets = ("short", "full") if setup.full_tours else ("short",)
        for seed in progress_bar(setup.seeds, desc="fig8 eval", enabled=progress):
            loaded = [(tc, load_mapper(runner.path(m)), *load_qa_model(runner.path(q), kind="lingunet"))
                      for s, tc, m, q in models if s == seed]
            for tours in tour_sets:
                episodes = _episodes(ctx, setup, sources, seed, tours, vo_set)
                for tc, mapper, model, rec in loaded:
                    for ec, draws in episodes.items():
                        scores, ex = _score(mapper, model, rec, draws)
                        rows.append({"seed": seed, "train": tc, "eval": ec, "tours": tours, **scores,
                                     "pose_source": draws[0][0].pose_source})
                        if seed == setup.seeds[0] and tours == "short":
                            examples[f"{tc}/{ec}"] = ex
        short = [r for r in rows if r["tours"] == "short"]
        summary = summarise_fig8(short, list(sources))
        if setup.full_tours:
            summary["full_tours"] = summarise_fig8([r for r in rows if r["tours"] == "full"], ["GT", "Noise1x"])
        summary["convergence"] = [_fit(runner, stage) for *_, m, q in models for stage in (m, q)]
        run = open_run(d, experiment="fig8", config=cfg, force=True, sources={k: str(v) for k, v in sources.items()},
                       seeds=list(setup.seeds), setup=dataclasses.asdict(setup))
        run.write_bytes("fig8.png", plot_fig8(summary, list(sources)))
        run.write_bytes("qualitative.png", plot_qualitative(examples))
        run.write_results(rows, paper=PAPER_FIG8, summary=summary)

    deps = [data["train"], data["test"], *([data["ego"]] if "ego" in data else []), *([vo_stage] if vo_stage else []),
            *[x for *_, m, q in models for x in (m, q)]]
    key = {"sources": {k: source_label(v) for k, v in sources.items()},
           "seeds": list(setup.seeds), "eval_draws": cfg.fig8.eval_draws, "full_tours": setup.full_tours,
           "cell_size_m": setup.cell_size_m, "crop_cells": setup.crop_cells, "features": setup.features,
           **({"vo_tta": cfg.vo.tta_mode} if vo_stage and cfg.vo.tta else {})}
    runner.run("fig8/eval", evaluate, key=key, deps=deps)
    return json.loads((runner.done("fig8/eval") / "results.json").read_text())["summary"]

"""``posenoise fig8``: EMQA's Fig. 8 at the paper's geometry, and the ablation that says what decides it.

EMQA (supplementary section 6.3) trains the memory and QA models on GT poses, scores them on
Noise1x poses (a 39-43 % drop) and re-trains them "so that the model learns to adapt to its noisy
inputs" (+6 % semantic map mIoU, +19 % SMNetDecoder, +10 % LingUNet IoU). The study, in stages under
``out`` (:class:`~posenoise.robustness.stages.StageRunner`: finished stages are skipped, interrupted
trainings resume from their last epoch):

1. data: training and held-out houses and their tours (short tours too), and the egocentric
   encoder (trained once, shared by every seed and setup);
2. per setup (:mod:`posenoise.robustness.fig8_setups`) and seed, the models, each trained to
   convergence (:func:`posenoise.training.fit`: early stopping on the validation houses, the best
   epoch kept, the learning curve in ``log.csv``):

       fig8/models/<geometry>/s<seed>/semmap_GT, lingunet_GT        on GT poses
       fig8/models/<geometry>/<noise>/s<seed>/semmap_<regime>, ...  on Noise1x poses, per regime:
                                                                     scratch, or finetune (from GT)

   The validation of a noise-trained model uses one fixed Noise1x draw of the validation houses;
3. per setup and seed, ``fig8/eval/<setup>/s<seed>``: every model on the held-out houses' short
   tours (crops) and full tours (whole houses: the models are fully convolutional and run on the
   whole map, no tiling), at GT poses and at ``eval_draws`` Noise1x draws (scores averaged over the
   draws);
4. ``fig8/summary.json`` and ``report.md``: the statistics of :func:`recovery_stats` per setup,
   the tables beside the paper's percentages, the convergence of every model, the figures.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch
from scipy import stats as sps

from posenoise._io import atomic_write_text
from posenoise.config import Config, computed_config, config_to_dict, crop_cells_for
from posenoise.emqa.ego_train import train_ego
from posenoise.emqa.qa_train import load_qa_model, new_qa_model, save_qa_model, train_qa
from posenoise.emqa.semmap_train import load_mapper, new_mapper, save_mapper, train_mapper
from posenoise.errors import PosenoiseError
from posenoise.noise.actuation import LoCoBotNoise
from posenoise.paper import FIG8_METRICS, PAPER_FIG8
from posenoise.robustness.fig8_report import render_fig8_report, seeds_text
from posenoise.robustness.fig8_setups import Fig8Episodes, Fig8Setup, fig8_setups, window_cells_for
from posenoise.robustness.scoring import score_episodes
from posenoise.robustness.stages import StageRunner, export_record, house_stages, import_record, runner_for
from posenoise.runs import open_run, to_jsonable
from posenoise.training import Runtime, Stopping

__all__ = ["FIG8_PARTS", "check_fig8", "ego_stage", "fig8_context", "model_pairs", "train_models", "recovery_stats",
           "summarise_setup", "fig8_study"]

FIG8_PARTS = ("headline", "ablation", "all")
_CONFIG_SECTIONS = ("sim", "memory", "qa", "ego")


def check_fig8(cfg: Config) -> None:
    """Refuse a configuration the study cannot run, naming its key (:class:`ConfigError`)."""
    from posenoise.config import ConfigError

    crop_cells_for(cfg.fig8.crop_m, cfg.memory.cell_size_m, key="fig8.crop_m")
    window_cells_for(cfg, cfg.memory.cell_size_m)
    if "cells" in cfg.fig8.ablation_list():
        crop_cells_for(cfg.fig8.crop_m, cfg.fig8.ablation_cell_size_m, key="fig8.ablation_cell_size_m")
        window_cells_for(cfg, cfg.fig8.ablation_cell_size_m)
    try:
        LoCoBotNoise.parse(cfg.fig8.noise)
    except PosenoiseError as exc:
        raise ConfigError(f"fig8.noise {cfg.fig8.noise!r}: {exc}") from None


# --------------------------------------------------------------------------------------------
# 1. data
# --------------------------------------------------------------------------------------------


def _data_stages(runner: StageRunner, cfg: Config, *, learned: bool, progress: bool) -> dict[str, str]:
    """Training and held-out houses (seeds ``seed + 100`` and ``seed + 200``, as ``reproduce``), their
    tours with ``fig8.short_tours`` short tours each, and the encoder when a setup uses it."""
    f = cfg.fig8
    train, test = house_stages(runner, train_houses=f.train_houses, test_houses=f.test_houses,
                               short_tours=f.short_tours, spec=cfg.sim.action_spec, seed=cfg.seed, progress=progress)
    return {"train": train, "test": test, **({"ego": "ego"} if learned else {})}


def ego_stage(runner: StageRunner, cfg: Config, *, progress: bool = False) -> str:
    """Train the egocentric encoder as stage ``ego`` (kept when finished); returns its name."""
    return _ego_spec(cfg, progress).run(runner)


def fig8_context(runner: StageRunner, cfg: Config, data: dict[str, str], *, progress: bool = False) -> _Context:
    """What the model stages need: ``data`` names the stages of the training and held-out tours
    (``train``, ``test``) and, for learned features, of the encoder (``ego``)."""
    eps = Fig8Episodes(cfg, {"train": runner.path(data["train"]), "test": runner.path(data["test"])},
                       encoder_dir=runner.path(data["ego"]) if "ego" in data else None,
                       cache_dir=runner.root / "cache" / "frames", progress=progress)
    return _Context(runner, cfg, dict(data), eps, _stopping(cfg), progress)


def _ego_spec(cfg: Config, progress: bool) -> _Spec:
    # the encoder depends on its own section, the camera and the feature width only
    return _Spec("ego", lambda d: train_ego(cfg, d, force=True, progress=progress),
                 {"seed": cfg.seed, "ego": dataclasses.asdict(cfg.ego), "sim": dataclasses.asdict(cfg.sim),
                  "feature_dim": cfg.memory.feature_dim}, gpu=True)


# --------------------------------------------------------------------------------------------
# 2. models
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Context:
    runner: StageRunner
    cfg: Config
    data: dict[str, str]
    episodes: Fig8Episodes
    stopping: Stopping
    progress: bool


@dataclasses.dataclass(frozen=True)
class _Spec:
    """One stage as :meth:`StageRunner.run` takes it: built without running, so the study can ask
    whether it is complete (or its record is) before it decides what to run."""
    name: str
    make: Callable[[Path], None]
    key: dict[str, Any]
    deps: Sequence[str] = ()
    resumable: bool = False
    gpu: bool = False  # trains on runtime.device (the encoder, the mappers, the LingUNets)

    def run(self, runner: StageRunner) -> str:
        runner.run(self.name, self.make, key=self.key, deps=self.deps, resumable=self.resumable, gpu=self.gpu)
        return self.name


def _stopping(cfg: Config) -> Stopping:
    f = cfg.fig8
    return Stopping(f.patience, f.max_epochs, lr_patience=f.lr_patience, lr_factor=f.lr_factor, min_epochs=f.min_epochs)


def _stage_key(ctx: _Context, setup: Fig8Setup, seed: int, what: str, **extra: Any) -> dict[str, Any]:
    f = ctx.cfg.fig8
    window = {"window_cells": setup.window_cells} if setup.window_cells and what.startswith("semmap") else {}
    return {"what": what, "seed": seed, "cell_size_m": setup.cell_size_m, "crop_cells": setup.crop_cells, **window,
            "features": setup.features, "noise": f.noise, "patience": f.patience, "max_epochs": f.max_epochs,
            "lr_patience": f.lr_patience, "lr_factor": f.lr_factor, **({"min_epochs": f.min_epochs} if f.min_epochs else {}),
            "semmap_lr": f.semmap_lr, "augment": f.augment,
            **{s: dataclasses.asdict(getattr(ctx.cfg, s)) for s in _CONFIG_SECTIONS}, **extra}


def _data_deps(ctx: _Context, setup: Fig8Setup) -> list[str]:
    return [ctx.data["train"], ctx.data["test"]] + ([ctx.data["ego"]] if setup.features == "learned" else [])


def _write_fit(d: Path, result, what: str) -> None:
    best = result.history[result.best_epoch - 1]
    doc = {"experiment": "fig8_train", "what": what, "rows": [best], **result.summary(),
           "epochs": len(result.history)}
    atomic_write_text(d / "results.json", json.dumps(to_jsonable(doc), indent=1) + "\n")


def _train_val(eps: Fig8Episodes, setup: Fig8Setup, seed: int, regime: str):
    """``(epoch -> training episodes, validation episodes, the training houses' views)`` of a regime:
    GT poses for ``GT``; otherwise the training draws of :meth:`Fig8Episodes.train_draws` and one fixed
    Noise1x draw of the validation houses."""
    views = eps.views(setup, "train")
    tr, va = eps.split(views)
    if regime == "GT":
        gt_eps = eps.gt_episodes(setup, "train")
        train_set = [gt_eps[i] for i in tr]
        return (lambda epoch: train_set), [gt_eps[i] for i in va], views
    val = [eps.noisy(setup, "train", views[i], f"fig8_val_noise:{views[i].tour.tour_id}", seed) for i in va]
    return eps.train_draws(setup, seed, tr), val, views


def _mapper_name(setup: Fig8Setup, seed: int, regime: str) -> str:
    if regime == "GT":
        return f"fig8/models/{setup.geometry}/s{seed}/semmap_GT"
    return f"fig8/models/{setup.noise_models}/s{seed}/semmap_{regime}"


def _lingunet_name(setup: Fig8Setup, seed: int, regime: str) -> str:
    if regime == "GT":
        return f"fig8/models/{setup.geometry}/s{seed}/{setup.lingunet}_GT"
    return f"fig8/models/{setup.noise_models}/s{seed}/{setup.lingunet}_{regime}"


def _eval_name(lingunet: str) -> str:
    return lingunet.replace("fig8/models/", "fig8/eval/", 1)


def _mapper_stage(ctx: _Context, setup: Fig8Setup, seed: int, regime: str) -> _Spec:
    """Train one mapper: ``regime`` ``GT`` (on GT poses), ``scratch`` or ``finetune`` (on Noise1x)."""
    runner, cfg, eps = ctx.runner, ctx.cfg, ctx.episodes
    name = _mapper_name(setup, seed, regime)
    init = _mapper_name(setup, seed, "GT") if regime == "finetune" else None
    key = _stage_key(ctx, setup, seed, f"semmap_{regime}", train_noise=setup.train_noise if regime != "GT" else None)

    def make(d: Path) -> None:
        train, val, views = _train_val(eps, setup, seed, regime)
        model = new_mapper(int(views[0].features.shape[1]), cfg.memory.memory_dim, cell_size_m=setup.cell_size_m,
                           seed=seed, decoder_width=cfg.memory.decoder_width,
                           init=None if init is None else runner.path(init))
        rt = Runtime.create(cfg.runtime.device)
        result = train_mapper(model.to(rt.device), train, val, d, seed=seed, stopping=ctx.stopping,
                              lr=cfg.fig8.semmap_lr, augment=cfg.fig8.augment, window_cells=setup.window_cells,
                              progress=ctx.progress, key=to_jsonable(key), runtime=rt)
        save_mapper(model.cpu(), d / "model.pt", result.best_epoch)
        _write_fit(d, result, name)

    return _Spec(name, make, key, _data_deps(ctx, setup) + ([init] if init else []), resumable=True, gpu=True)


def _lingunet_stage(ctx: _Context, setup: Fig8Setup, seed: int, regime: str, mapper: str) -> _Spec:
    """Train one LingUNet on ``mapper``'s memories (GT poses for ``GT``, else Noise1x)."""
    runner, cfg, eps = ctx.runner, ctx.cfg, ctx.episodes
    name = _lingunet_name(setup, seed, regime)
    init = _lingunet_name(setup, seed, "GT") if regime == "finetune" else None
    key = _stage_key(ctx, setup, seed, f"{setup.lingunet}_{regime}", temporal=setup.temporal,
                     train_noise=setup.train_noise if regime != "GT" else None)

    def make(d: Path) -> None:
        train, val, _ = _train_val(eps, setup, seed, regime)
        m = load_mapper(runner.path(mapper))
        segs = cfg.memory.temporal_segments
        model = new_qa_model("lingunet", m.memory_dim, qa=cfg.qa, temporal=setup.temporal, segments=segs, seed=seed,
                             cell_size_m=m.cell_size_m, init=None if init is None else runner.path(init))
        rt = Runtime.create(cfg.runtime.device)
        result = train_qa(model.to(rt.device), m, train, val, d, qa=cfg.qa, temporal=setup.temporal, segments=segs,
                          seed=seed, kind="lingunet", stopping=ctx.stopping, progress=ctx.progress,
                          key=to_jsonable(key), runtime=rt)
        save_qa_model(model.cpu(), d / "model.pt", kind="lingunet", qa=cfg.qa, temporal=setup.temporal, segments=segs,
                      memory_dim=m.memory_dim, cell_size_m=m.cell_size_m)
        _write_fit(d, result, name)

    return _Spec(name, make, key, _data_deps(ctx, setup) + [mapper] + ([init] if init else []), resumable=True,
                 gpu=True)


def _pairs(setup: Fig8Setup, seed: int) -> list[tuple[str, str, str, str]]:
    """``(train condition, regime, mapper stage, LingUNet stage)`` of each model pair of one seed:
    ``GT`` first, then ``Noise1x-<regime>`` per regime."""
    return [(("GT" if r == "GT" else f"Noise1x-{r}"), r, _mapper_name(setup, seed, r), _lingunet_name(setup, seed, r))
            for r in ("GT", *setup.regimes)]


def model_pairs(setup: Fig8Setup, seed: int) -> list[tuple[str, str, str]]:
    """``(train condition, mapper stage, LingUNet stage)`` of each model pair of one seed (GT first)."""
    return [(train, m, q) for train, _, m, q in _pairs(setup, seed)]


def train_models(ctx: _Context, setup: Fig8Setup, seed: int) -> list[tuple[str, str]]:
    """Train (or keep, when finished) every model pair of one seed in order, on one process;
    returns their ``(mapper stage, LingUNet stage)``."""
    out = []
    for _, regime, m, q in _pairs(setup, seed):
        _mapper_stage(ctx, setup, seed, regime).run(ctx.runner)
        _lingunet_stage(ctx, setup, seed, regime, m).run(ctx.runner)
        out.append((m, q))
    return out


# --------------------------------------------------------------------------------------------
# 3. evaluation
# --------------------------------------------------------------------------------------------


def _eval_stage(ctx: _Context, setup: Fig8Setup, seed: int, train: str, mapper: str, lingunet: str) -> _Spec:
    """Score one (mapper, LingUNet) pair on the held-out tours: ``fig8/eval/...`` beside its LingUNet's
    ``fig8/models/...`` path, so setups that share the models share the evaluation."""
    runner, eps, draws = ctx.runner, ctx.episodes, ctx.cfg.fig8.eval_draws
    name = _eval_name(lingunet)

    def make(d: Path) -> None:
        m, (qa, rec) = load_mapper(runner.path(mapper)), load_qa_model(runner.path(lingunet), kind="lingunet")
        rows = []
        for tours in ("short", "full") if setup.full_tours else ("short",):
            views = eps.views(setup, "test", tours)
            conditions = [("GT", 0, lambda: eps.gt_episodes(setup, "test", tours))]
            conditions += [("Noise1x", k, lambda k=k: [eps.noisy(setup, "test", v, f"fig8_eval_noise:{k}:{v.tour.tour_id}",
                                                                 seed, tours) for v in views]) for k in range(draws)]
            for ec, k, episodes in conditions:
                scores, _ = score_episodes(m, qa, rec, episodes())
                rows.append({"seed": seed, "tours": tours, "eval": ec, "draw": k, **scores})
        run = open_run(d, experiment="fig8_eval", config=ctx.cfg, force=True, mapper=mapper, lingunet=lingunet, seed=seed)
        run.write_results(rows)

    key = {"seed": seed, "eval_draws": draws, "noise": ctx.cfg.fig8.noise, "full_tours": setup.full_tours,
           "cell_size_m": setup.cell_size_m, "crop_cells": setup.crop_cells, "features": setup.features}
    return _Spec(name, make, key, _data_deps(ctx, setup) + [mapper, lingunet])


def _rows(runner: StageRunner, setup: Fig8Setup) -> tuple[list[dict], list[str]]:
    """The evaluation rows of every seed's model pairs (labelled with the setup and the training
    condition) and the model stages, once the plan has run."""
    rows, models = [], []
    for seed in setup.seeds:
        for train, _, mapper, lingunet in _pairs(setup, seed):
            models += [mapper, lingunet]
            doc = json.loads((runner.path(_eval_name(lingunet)) / "results.json").read_text())
            rows += [{"setup": setup.name, "train": train, **r} for r in doc["rows"]]
    return rows, models


# --------------------------------------------------------------------------------------------
# 3b. the same stages on several worker processes
# --------------------------------------------------------------------------------------------


def _consumers_first(setups: Sequence[Fig8Setup], seed: int) -> list[Fig8Setup]:
    """``setups`` (of one seed) with the first kept first and, after it, those that train on the
    weights of an earlier setup's models (fine-tuning from its GT pair, LingUNets on its mappers)
    before those that train only their own: a run stopped within a seed then rarely leaves weights
    that a later run must rebuild for another setup."""
    if not setups:
        return []
    own = {n for _, _, m, q in _pairs(setups[0], seed) for n in (m, q)}

    def consumes(setup: Fig8Setup) -> bool:
        pairs = _pairs(setup, seed)
        new = [(r, m, q) for _, r, m, q in pairs if m not in own or q not in own]
        return any(r == "finetune" or (m in own and q not in own) for r, m, q in new)
    return [setups[0]] + sorted(setups[1:], key=lambda s: not consumes(s))


def _plan(setups: Sequence[Fig8Setup]) -> dict[str, tuple[tuple, list[str]]]:
    """Every model and evaluation stage of ``setups``, once each (setups share stages by name), in an
    order that runs each after the stages it needs: ``{name: ((kind, setup, seed, regime, extra),
    those stages)}``. Seed by seed, every setup's stages of a seed before the next seed's: the
    ablation's rows of a seed start from, or share, the base's models of that seed, so a run stopped
    between seeds leaves few models whose weights a later machine must rebuild; within a seed, the
    rows that train on the base's weights come right after it (:func:`_consumers_first`)."""
    plan: dict[str, tuple[tuple, list[str]]] = {}
    for seed in sorted({s for setup in setups for s in setup.seeds}):
        for setup in _consumers_first([s for s in setups if seed in s.seeds], seed):
            pairs = _pairs(setup, seed)
            _, _, gm, gl = pairs[0]
            for train, regime, m, q in pairs:
                tuned = regime == "finetune"
                plan.setdefault(m, (("mapper", setup, seed, regime, None), [gm] if tuned else []))
                plan.setdefault(q, (("lingunet", setup, seed, regime, m), [m] + ([gl] if tuned else [])))
            for train, _, m, q in pairs:
                plan.setdefault(_eval_name(q), (("eval", setup, seed, train, (m, q)), [m, q]))
    return plan


def _spec(ctx: _Context, task: tuple) -> _Spec:
    kind, setup, seed, regime, extra = task
    if kind == "mapper":
        return _mapper_stage(ctx, setup, seed, regime)
    if kind == "lingunet":
        return _lingunet_stage(ctx, setup, seed, regime, extra)
    return _eval_stage(ctx, setup, seed, regime, *extra)


def _run_task(ctx: _Context, task: tuple) -> str:
    """Run one planned stage (the stages it needs are finished)."""
    return _spec(ctx, task).run(ctx.runner)


def _settled(ctx: _Context, plan: dict[str, tuple[tuple, list[str]]]) -> set[str]:
    """The stages of ``plan`` that need not run: each whose record is complete under its key now,
    as are the records of the stages it needs, and whose every consumer in the plan is settled (so
    its weights, which a record lacks, are not needed)."""
    consumers: dict[str, list[str]] = {n: [] for n in plan}
    for n, (_, deps) in plan.items():
        for d in deps:
            consumers[d].append(n)
    recorded: set[str] = set()
    for name, (task, deps) in plan.items():  # what a stage needs comes before it
        spec = _spec(ctx, task)
        if all(d in recorded for d in deps) and ctx.runner.complete(name, spec.key, spec.deps, record=True):
            recorded.add(name)
    settled: set[str] = set()
    for name in reversed(list(plan)):
        if name in recorded and all(c in settled for c in consumers[name]):
            settled.add(name)
    return settled


_WORKER: dict[str, Any] = {}


def _worker_init(cfg: Config, root: str, data: dict[str, str], threads: int) -> None:
    import torch

    torch.set_num_threads(threads)
    _WORKER.update(cfg=cfg, root=root, data=data)


def _worker_context() -> _Context:
    if "ctx" not in _WORKER:
        cfg, data = _WORKER["cfg"], _WORKER["data"]
        runner = runner_for(Path(_WORKER["root"]), cfg.runtime.device,
                            log=lambda line: print(f"[worker {os.getpid()}] {line}", flush=True))
        eps = Fig8Episodes(cfg, {"train": runner.path(data["train"]), "test": runner.path(data["test"])},
                           encoder_dir=runner.path(data["ego"]) if "ego" in data else None,
                           cache_dir=runner.root / "cache" / "frames")
        _WORKER["ctx"] = _Context(runner, cfg, data, eps, _stopping(cfg), False)
    return _WORKER["ctx"]


def _worker_task(task: tuple) -> str:
    return _run_task(_worker_context(), task)


def _run_parallel(ctx: _Context, plan: dict[str, tuple[tuple, list[str]]], workers: int,
                  log: Callable[[str], None], on_done: Callable[[], Any] = lambda: None) -> None:
    """Run the stages of ``plan`` on ``workers`` processes, each as soon as what it needs is done
    (each process uses its share of the torch threads). The stages are the sequential path's, so a
    run is resumed, or finished, by either path."""
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    import torch

    todo, done = set(plan), set()  # a finished stage is skipped by its worker at once
    threads = max(1, torch.get_num_threads() // workers)
    log(f"[fig8] {len(plan)} model / evaluation stages (the finished ones are skipped) on {workers} workers, "
        f"{threads} torch thread{'s' if threads > 1 else ''} each")
    running: dict[Any, str] = {}
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"), initializer=_worker_init,
                             initargs=(ctx.cfg, str(ctx.runner.root), ctx.data, threads)) as pool:
        while todo or running:
            for name in [n for n in plan if n in todo and all(d in done for d in plan[n][1])]:  # seed by seed
                if len(running) >= workers:
                    break
                todo.discard(name)
                running[pool.submit(_worker_task, plan[name][0])] = name
            if not running:
                raise PosenoiseError(f"fig8: stages wait on each other: {', '.join(sorted(todo))}")
            finished, _ = wait(running, timeout=60, return_when=FIRST_COMPLETED)
            touch = getattr(log, "touch", None)
            if touch is not None:  # the wall clock of fig8/runs.json, kept current while stages train
                touch()
            for fut in finished:
                name = running.pop(fut)
                fut.result()  # a failed stage stops the run (the finished ones are kept)
                done.add(name)
                log(f"[fig8] {len(done)} of {len(plan)} stages done ({name})")
                on_done()


def _execute(ctx: _Context, plan: dict[str, tuple[tuple, list[str]]], workers: int, log: Callable[[str], None],
             keep: Callable[[], Any]) -> None:
    """Run what ``plan`` still needs, in rounds: the encoder when a stage needs its weights (not when
    every stage is settled by its record), then every unsettled stage (on ``workers`` processes),
    calling ``keep`` after each; until every stage is settled."""
    runner, cfg = ctx.runner, ctx.cfg
    for round_ in range(len(plan) + 1):  # a stage redone with other bytes unsettles its consumers: another round
        if "ego" in ctx.data:
            ego = _ego_spec(cfg, ctx.progress)
            if not runner.complete("ego", ego.key):
                if round_ == 0 and runner.complete("ego", ego.key, record=True) and len(_settled(ctx, plan)) == len(plan):
                    log("[keep] ego: its record is complete and no stage needs its weights")
                else:
                    ego.run(runner)
                    keep()
        settled = _settled(ctx, plan)
        todo = {n: (task, [d for d in deps if d not in settled]) for n, (task, deps) in plan.items() if n not in settled}
        if not todo:
            break
        if settled:
            log(f"[fig8] {len(settled)} of {len(plan)} stages settled by their record; {len(todo)} to run")
        if workers > 1:
            _run_parallel(ctx, todo, workers, log, on_done=keep)
        else:
            for task, _ in todo.values():
                _run_task(ctx, task)
                keep()
    else:
        raise PosenoiseError(f"fig8: stages still unsettled after {len(plan) + 1} rounds")


# --------------------------------------------------------------------------------------------
# 4. statistics
# --------------------------------------------------------------------------------------------


def recovery_stats(values: Sequence[float], *, level: float = 0.95) -> dict[str, Any]:
    """Mean, std (ddof 1) and the ``level`` confidence interval of the mean (Student's t on the
    seed-paired values) of ``values``; ``excludes_zero`` says whether the interval leaves out 0."""
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], np.float64)
    if v.size == 0:
        return {"mean": None, "std": None, "ci": None, "n": 0, "excludes_zero": False}
    mean = float(v.mean())
    if v.size < 2:
        return {"mean": mean, "std": None, "ci": None, "n": 1, "excludes_zero": False}
    std = float(v.std(ddof=1))
    half = float(sps.t.ppf(0.5 + level / 2, v.size - 1) * std / np.sqrt(v.size))
    lo, hi = mean - half, mean + half
    return {"mean": mean, "std": std, "ci": [lo, hi], "n": int(v.size), "excludes_zero": bool(lo > 0 or hi < 0)}


def _per_seed(rows: list[dict], tours: str, train: str, ev: str, metric: str) -> dict[int, float]:
    out: dict[int, list[float]] = {}
    for r in rows:
        if r["tours"] == tours and r["train"] == train and r["eval"] == ev:
            out.setdefault(r["seed"], []).append(r[metric])
    return {s: float(np.mean(v)) for s, v in out.items()}  # the mean over the evaluation draws


def summarise_setup(rows: list[dict], setup: Fig8Setup) -> dict[str, Any]:
    """Per tours (short / full), regime and metric: GT/GT, GT/Noise1x, Noise1x/Noise1x (mean, std over
    seeds), and from the seed-paired values the drop ``100 (GN - GG) / GG``, the gain after retraining
    ``100 (NN - GN) / GN`` (EMQA's "% increase") and the share of the drop won back, each with its 95 % CI."""
    out: dict[str, Any] = {}
    for tours in sorted({r["tours"] for r in rows}, key=["short", "full"].index):
        for regime in setup.regimes:
            block = {}
            for m in FIG8_METRICS:
                gg, gn = _per_seed(rows, tours, "GT", "GT", m), _per_seed(rows, tours, "GT", "Noise1x", m)
                nn = _per_seed(rows, tours, f"Noise1x-{regime}", "Noise1x", m)
                ng = _per_seed(rows, tours, f"Noise1x-{regime}", "GT", m)
                seeds = sorted(set(gg) & set(gn) & set(nn))
                pct = lambda a, b: None if not b else 100.0 * (a - b) / b  # noqa: E731
                block[m] = {
                    "GT/GT": recovery_stats([gg[s] for s in seeds]), "GT/Noise1x": recovery_stats([gn[s] for s in seeds]),
                    "Noise1x/Noise1x": recovery_stats([nn[s] for s in seeds]),
                    "Noise1x/GT": recovery_stats([ng[s] for s in seeds if s in ng]),
                    "drop_pct": recovery_stats([pct(gn[s], gg[s]) for s in seeds]),
                    "gain_pct": recovery_stats([pct(nn[s], gn[s]) for s in seeds]),
                    "recovered_pct": recovery_stats([None if gg[s] == gn[s] else 100.0 * (nn[s] - gn[s]) / (gg[s] - gn[s])
                                                     for s in seeds]),
                    "paper": PAPER_FIG8[m], "seeds": seeds}
            out[f"{tours}/{regime}"] = block
    return out


def _setup_entry(runner: StageRunner, setup: Fig8Setup, settled: set[str], config_key: str) -> dict[str, Any] | None:
    """A setup's block of the summary from its seeds whose evaluations are settled (None if none is)."""
    done = dataclasses.replace(setup, seeds=tuple(
        s for s in setup.seeds if all(_eval_name(q) in settled for *_, q in _pairs(setup, s))))
    if not done.seeds:
        return None
    rows, trained = _rows(runner, done)
    return {"setup": {**dataclasses.asdict(done), "seeds_missing": [s for s in setup.seeds if s not in done.seeds]},
            "summary": summarise_setup(rows, done), "rows": rows, "models": trained, "config_key": config_key}


def _convergence(runner: StageRunner, models: dict[str, list[str]]) -> list[dict[str, Any]]:
    rows, seen = [], set()
    for setup, stages in models.items():
        for stage in stages:
            if stage in seen:  # a model shared by setups (the GT models of fixed_draw, ...) is listed once
                continue
            seen.add(stage)
            doc = json.loads((runner.path(stage) / "results.json").read_text())
            rows.append({"setup": setup, "stage": stage, "best_epoch": doc["best_epoch"], "epochs": doc["epochs"],
                         "converged": doc["converged"], "best_score": doc["best_score"]})
    return rows


KERNEL_PINS = {"ATEN_CPU_CAPABILITY": "avx2", "DNNL_MAX_CPU_ISA": "AVX2", "MKL_ENABLE_INSTRUCTIONS": "AVX2",
               "NPY_DISABLE_CPU_FEATURES": "X86_V4 AVX512_ICL AVX512_SPR"}
"""The environment that makes an AVX-512 host run the AVX2 kernels (torch's own, oneDNN's, MKL's and
numpy's dispatched loops): set before the process imports them, a restore on such a host reproduces
the bytes an AVX2 host recorded (docs/fig8.md, "The record")."""


def _kernels(host: dict[str, Any]) -> str:
    """The vector kernels a run used: recorded since the fifteenth session (torch's CPU capability);
    for earlier runs, the best the host had (AVX-512 hosts joined only then)."""
    if host.get("kernels"):
        return str(host["kernels"]).upper()
    vector = host.get("vector") or []
    return "AVX512" if "avx512f" in vector else "AVX2" if "avx2" in vector else "DEFAULT"


def kernel_warning(runs: Sequence[dict[str, Any]], current: str) -> str | None:
    """A warning when the runs of a record used other vector kernels than ``current`` (e.g. AVX2 then,
    AVX512 now): weights rebuilt here would then differ from the recorded bytes in the last bits, and
    a restore would redo every stage built on them. None when they agree (or nothing is recorded)."""
    used = sorted({_kernels(r["host"]) for r in runs if isinstance(r, dict) and isinstance(r.get("host"), dict)
                   and (r["host"].get("kernels") or r["host"].get("vector"))})
    if not used or used == [current.upper()]:
        return None
    pins = " ".join(f"{k}={v!r}" if " " in v else f"{k}={v}" for k, v in KERNEL_PINS.items())
    return (f"the record's runs used {'/'.join(used)} kernels and this process uses {current.upper()}: a weight "
            f"rebuilt here will not be the recorded bytes, and what was built on it would be redone"
            + (f"; to restore on this host, run with {pins}" if used == ["AVX2"] else ""))


def _host() -> dict[str, Any]:
    """The machine a run ran on, for its times: the CPU model, its vector extensions, the cores, and
    the vector kernels torch used (``kernels``: AVX2 on an AVX-512 host pinned by :data:`KERNEL_PINS`)."""
    info = {"cores": os.cpu_count(), "kernels": torch.backends.cpu.get_cpu_capability()}
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return info
    fields = dict(line.split(":", 1) for line in text.splitlines()[:40] if ":" in line)
    fields = {k.strip(): v.strip() for k, v in fields.items()}
    flags = set(fields.get("flags", "").split())
    info.update(cpu=fields.get("model name"), family=fields.get("cpu family"), model=fields.get("model"),
                vector=sorted(f for f in flags if f.startswith(("avx", "amx"))))
    return info


class _WallClock:
    """``fig8/runs.json``: each run of the study (part, workers, start, wall seconds so far), brought up
    to date on every line the run logs, so a run that is killed still counts up to its last stage."""

    def __init__(self, root: Path, part: str, workers: int, log: Callable[[str], None], *, count: bool = True) -> None:
        self.path, self.log_line, self.t0, self.count = root / "fig8" / "runs.json", log, time.perf_counter(), count
        try:
            runs = json.loads(self.path.read_text())
        except (OSError, ValueError):
            runs = None
        self.runs = runs if isinstance(runs, list) else []
        if count:  # a report-only run trains nothing and is not a run of the study
            self.runs.append({"part": part, "workers": workers, "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
                              "seconds": 0.0, "host": _host()})

    def __call__(self, line: str) -> None:
        self.log_line(line)
        self.touch()

    def touch(self) -> None:
        if not self.count:
            return
        self.runs[-1]["seconds"] = round(time.perf_counter() - self.t0, 1)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(self.path, json.dumps(self.runs, indent=1) + "\n")


def fig8_study(cfg: Config, out: str | os.PathLike, *, part: str = "headline", progress: bool = False,
               workers: int = 1, record: str | os.PathLike | None = None, report_only: bool = False,
               log: Callable[[str], None] = print) -> dict[str, Any]:
    """Run ``part`` (``headline``, ``ablation`` or ``all``) of the study into ``out`` (module docstring)
    and write ``fig8/summary.json`` and ``report.md`` from every setup finished so far; returns the summary.

    With ``workers`` > 1 the model and evaluation stages run on that many processes, each as soon as
    the stages it needs are done, the torch threads shared out among them (:func:`_run_parallel`).
    LingUNet's steps barely use a second core (54.5 ms on one thread, 49.5 ms on two, measured), so
    two single-threaded workers train about twice as many of them in the same time. The stages,
    and so the results, are the same as with one worker.

    With ``record`` (a directory, e.g. one kept in git), the study outlives its machine: the record
    there is brought into ``out`` first, and ``out``'s record (every finished stage without its
    weights, the summary and the report: :func:`~posenoise.robustness.stages.export_record`) is
    copied back after every stage. A stage settled by its record is not run again; one whose
    weights a remaining stage needs is (the encoder first: when it reproduces the same bytes, the
    finished stages built on it stay settled).

    With ``report_only`` nothing runs: the summary and the report are written from the seeds whose
    evaluations are finished (a study stopped half-way, or its record), each setup marked with the
    seeds it still lacks."""
    if part not in FIG8_PARTS:
        raise PosenoiseError(f"`part` must be one of {', '.join(FIG8_PARTS)}. Got {part!r}", param="part")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise PosenoiseError(f"`workers` must be an integer >= 1. Got {workers!r}", param="workers")
    check_fig8(cfg)
    t0 = time.perf_counter()
    setups = fig8_setups(cfg, part)
    got = [] if record is None else import_record(record, out)  # first: runs.json comes with it
    log = _WallClock(Path(out).resolve(), part, workers, log, count=not report_only)
    runner = runner_for(Path(out).resolve(), cfg.runtime.device, log=log)
    if got:
        log(f"[fig8] {len(got)} files of the record {record} brought into {runner.root}")
    if not report_only and (warning := kernel_warning(log.runs[:-1], torch.backends.cpu.get_cpu_capability())):
        log(f"[fig8] warning: {warning}")  # before anything is rebuilt (the last run is this one)
    learned = any(s.features == "learned" for s in setups)
    if report_only:
        data = {"train": "data/tours_train", "test": "data/tours_test", **({"ego": "ego"} if learned else {})}
    else:
        data = _data_stages(runner, cfg, learned=learned, progress=progress)
    ctx = fig8_context(runner, cfg, data, progress=progress)
    config_key = json.dumps(to_jsonable(computed_config(cfg)), sort_keys=True)
    done = _load_summary(runner, config_key)
    plan = _plan(setups)
    keep = (lambda: export_record(runner.root, record)) if record is not None else (lambda: None)
    if not report_only:
        _execute(ctx, plan, workers, log, keep)
    for name in plan:
        runner.note_finished(name)
    settled = _settled(ctx, plan) if report_only else set(plan)
    for setup in setups:
        entry = _setup_entry(runner, setup, settled, config_key)
        if entry is None:
            log(f"[fig8] {setup.name}: no seed finished yet")
            continue
        done["setups"][setup.name], missing = entry, entry["setup"]["seeds_missing"]
        log(f"[fig8] {setup.name}: done ({len(entry['setup']['seeds'])} seeds"
            + (f"; {seeds_text(missing)} not finished)" if missing else ")"))
    done["convergence"] = _convergence(runner, {k: v["models"] for k, v in done["setups"].items()})
    done["config"] = config_to_dict(cfg)
    done["timings"] = {**done.get("timings", {}), **runner.timings}
    for stage in {s for v in done["setups"].values() for s in v["models"]}:  # a resumed training's whole time
        doc = json.loads((runner.path(stage) / "results.json").read_text())
        if stage in done["timings"] and doc.get("resumed_from"):
            done["timings"][stage].update(fit_seconds=doc.get("fit_seconds"), resumed_from=doc["resumed_from"])
    done["seconds_this_run"] = round(time.perf_counter() - t0, 1)
    log(f"[fig8] {part} {'reported (nothing run)' if report_only else 'finished'}")
    done["runs"] = log.runs
    atomic_write_text(runner.root / "fig8" / "summary.json", json.dumps(to_jsonable(done), indent=1) + "\n")
    render_fig8_report(runner.root, done)
    keep()
    log(f"[done] report: {runner.root / 'report.md'} ({done['seconds_this_run']:.0f} s this run)")
    return done


def _load_summary(runner: StageRunner, config_key: str) -> dict[str, Any]:
    """The setups of earlier parts run under the same configuration (the ablation run after the
    headline keeps the headline's; a setup of another configuration is dropped)."""
    p = runner.root / "fig8" / "summary.json"
    try:
        doc = json.loads(p.read_text())
    except (OSError, ValueError):
        doc = None
    if not isinstance(doc, dict) or not isinstance(doc.get("setups"), dict):
        return {"setups": {}}
    doc["setups"] = {k: v for k, v in doc["setups"].items() if isinstance(v, dict) and v.get("config_key") == config_key}
    return doc

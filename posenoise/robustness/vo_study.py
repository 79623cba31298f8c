"""``posenoise vo study`` (``make vo-table``): EMQA Table 2's egomotion rows over seeds, and the VO ablation.

Resumable stages (:class:`posenoise.robustness.stages.StageRunner`) under one output directory:

    data/scenes, data/tours        the evaluation houses (``scenes make --count 10 --seed 0``: houses the
                                   training never sees) and their full guided tours
    models/<row>/s<k>              one models directory per trained row and seed (``vo train --action
                                   unified``, the profile's ``vo.model``, or ``all``; a killed training
                                   continues from its checkpoint)
    pairs/ilqr1-4x                 the pair folders of the ``pairs4x`` ablation row (rendered once)
    eval/table2_gt/<row>/s<k>      ``vo eval --tta`` of each Table 2 row's seed k on the GT tours, and
    eval/table2_ilqr1/<row>/s<k>   on the same tours driven open loop with LoCoBot ILQR 1x noise, full
                                   length and their first 233 steps (``--crop 233``: SMNet's mean tour
                                   length); each row also with test-time augmentation (its ``+ TTA`` row),
                                   with the swap-only one (``+ TTA (swap)``, ``vo eval --tta-swap``)
                                   and with its TTA predictions refined by Open3D's odometry on the
                                   agent's camera frames (``vo eval --refine --refine-size``, the profile's
                                   ``sim`` size, with the row's sensor noise, Redwood depth corrected by
                                   its table for the odometry: its ``+ TTA + Open3D`` row),
                                   dead reckoning in every stage,
                                   Open3D beside the first one
    eval/table2_gt_clean/<row>/s<k>  the GT-tour evaluation again on clean frames (the others give each
                                   learned row frames with the sensor noise it was trained with,
                                   ``vo eval --sensor-noise trained``: the domain gap of clean renders)
    eval/ablation/<row>/s<k>       ``vo eval --tta --refine`` of each ablation row on the ILQR 1x-driven tours

Every evaluation is one stage per seed that reads only that seed's models, and it comes right after
their training: a seed is evaluated on the machine that trained it (a study's record keeps no weights,
so an evaluation left for a later machine would first have to train its models again). ``summary.md``
/ ``summary.json`` merge each evaluation's finished seeds into one row per trained row (mean +- std
over the seeds finished so far), re-written after every stage.

Table 2 rows (:data:`TABLE2_ROWS`), each trained at the profile's ``vo`` sizes for three times its
``vo.epochs`` (:data:`TABLE2_EPOCHS_SCALE`: why; the sanity row for ``vo.epochs``) with ``seeds`` seeds:

    paper-ilqr1     re-trained, EMQA's protocol: emqa pairs under LoCoBot ILQR 1x actuation noise (the
                    controller and multiplier of the study's Noise rows) and the challenge sensor noise
                    (Gaussian RGB 0.1, Redwood depth), PointNav-VO's data protocol that EMQA follows
    paper-prop05    the same under LoCoBot Proportional 0.5x (PointNav-VO's own actuation setting)
    challenge2020   the pre-trained stand-in: ``--setup challenge2020`` on its own houses, applied
                    zero-shot (frames of our camera resized to its input)
    noiseless       a sanity row: noiseless pairs (one seed, the profile's epochs; every step of an action is
                    then alike)
    openloop-ilqr1  paper-ilqr1's recipe on pairs from open-loop episodes (``vo train --pair-episodes
                    open_loop``): the noiseless plan executed blind with the noise, as the driven tours
                    are, so the pairs hold as many steps against a wall as the driven tours do (our addition)

Ablation rows (:data:`ABLATION_ROWS`, one seed each, ILQR 1x pairs without sensor noise, the setting of
the VO table before this study, so each option is measured against the same baseline): ``base``
(PointNav-VO's recipe: swap augmentation), ``flip`` (swap and flip), ``unified`` (the action-embedding
model), ``in96`` / ``in128`` (input size), ``combined`` (the recipe options that won on their own at
64 px: the action-embedding model trained with swap and flip; its ``+ TTA`` row adds the third),
``unified96`` (the two that won most on their own: the action-embedding model at input 96),
``epochs3x`` (the action-embedding model trained three times as long: Table 2's training length),
``pairs4x`` (four times the training pairs, from a pair folder), and test-time augmentation as the
``+ TTA`` row of each. They run base first, then cheapest first (:func:`_training_cost`), so a study
cut short by its machine holds as many rows as it can; the tables keep this order. Beside them, Open3D's RGB-D odometry
on clean frames at 64 (the base row's input), 96, 128 and 256 px a side (:data:`ABLATION_OPEN3D_SIZES`):
what a geometric method measures from frames of each size.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

from posenoise._io import atomic_write_text
from posenoise.config import Config
from posenoise.datasets.jobs import make_scenes, make_tours
from posenoise.errors import PosenoiseError
from posenoise.parallel import parse_executor
from posenoise.robustness.executors import make_runner
from posenoise.robustness.stages import StageRunner, export_record, import_record, read_stage
from posenoise.training import Runtime
from posenoise.vo.evaluate import (OPEN3D_ROW, REFINED_SUFFIX, SWAP_TTA_SUFFIX, ZERO_ROW, evaluate_vo,
                                  mean_std_text, seeds_body)
from posenoise.vo.setups import setup_settings
from posenoise.vo.train import UNIFIED, TrainSettings, model_stages, settings_from_config, train_all

__all__ = ["StudyRow", "TABLE2_EPOCHS_SCALE", "TABLE2_ROWS", "ABLATION_ROWS", "EVAL_HOUSES", "CROP_STEPS", "row_settings", "run_vo_study"]

EVAL_HOUSES = 10  # the evaluation houses: scenes make --count 10 --seed 0 (the VO table's since it began)
CROP_STEPS = 233  # SMNet's tours: 233 poses on average
ABLATION_OPEN3D_SIZES = ((96, 96), (128, 128), (256, 256))  # Open3D beside the input-size rows
TABLE2_EVALS = (("eval/table2_gt", None, "trained"), ("eval/table2_ilqr1", "ILQR:1.0", "trained"),
                ("eval/table2_gt_clean", None, None))  # (evaluation, actuation noise, frames)
ABLATION_EVALS = (("eval/ablation", "ILQR:1.0", "trained"),)
EVAL_SETTINGS = tuple(name for name, _, _ in TABLE2_EVALS + ABLATION_EVALS)


@dataclass(frozen=True)
class StudyRow:
    """One trained row: a label, the set-up and noise it trains with, and overrides of the profile's sizes."""

    name: str
    label: str
    setup: str = "emqa"
    actuation_noise: str | None = None
    sensor_noise: str | None = None
    augment: str | None = None  # None: the profile's vo.augment
    model: str | None = None  # per_action or unified (vo.train.MODEL_KINDS); None: the profile's vo.model
    overrides: dict[str, Any] = field(default_factory=dict)  # TrainSettings fields (image_hw, train_pairs, ...)
    pairs: str | None = None  # a pair-folder stage to read the pairs from
    seeds: int | None = None  # None: the study's seed count
    epochs_scale: int = 1  # train vo.epochs x this (the joint stage keeps vo.joint_epochs)
    pairs_scale: int = 1  # train on vo.train_pairs_per_action x this


# Table 2's rows train three times the profile's epochs (24 on the quick profile). Measured on 2
# cores (2026-12-22, unified model, ILQR 1x + sensor noise, 5,000 pairs per action, seed 0): the
# validation error still fell at 8 epochs (forward x / z 4.12 / 4.10 cm, yaw 1.67 deg) and levelled
# off between 20 and 24 (3.63 / 3.01 cm, 1.22 deg); on the study's ILQR 1x-driven tours the 24-epoch
# model (with TTA) erred 4.72 cm / 1.75 deg per step and 3.46 m ATE over the whole tours, against
# 6.31 cm / 2.13 deg and 6.26 m at 8 epochs (docs/vo.md, "How long to train"). The ablation compares
# its options at 8.
TABLE2_EPOCHS_SCALE = 3


TABLE2_ROWS = (
    StudyRow("paper-ilqr1", "Egomotion (re-trained: ILQR 1x + sensor noise)", actuation_noise="ILQR:1.0",
             sensor_noise="challenge", epochs_scale=TABLE2_EPOCHS_SCALE),
    StudyRow("openloop-ilqr1", "Egomotion (re-trained on open-loop episodes: ILQR 1x + sensor noise)",
             actuation_noise="ILQR:1.0", sensor_noise="challenge", overrides={"pair_episodes": "open_loop"},
             epochs_scale=TABLE2_EPOCHS_SCALE),
    StudyRow("paper-prop05", "Egomotion (re-trained: Proportional 0.5x + sensor noise)",
             actuation_noise="LoCoBot/Proportional:0.5", sensor_noise="challenge", epochs_scale=TABLE2_EPOCHS_SCALE),
    StudyRow("challenge2020", "Egomotion (pre-trained stand-in: challenge2020, zero-shot)", setup="challenge2020",
             epochs_scale=TABLE2_EPOCHS_SCALE),
    # the sanity row trains the profile's epochs: with every step of an action alike there is only the
    # command to learn (the quick study's sanity set, 4 epochs of 1,500 pairs, is within 6 mm of it)
    StudyRow("noiseless", "Sanity: re-trained on noiseless pairs", seeds=1),
)
ABLATION_ROWS = (
    StudyRow("base", "base (swap)", actuation_noise="ILQR:1.0", augment="swap", model="per_action", seeds=1),
    StudyRow("flip", "flip (swap + flip)", actuation_noise="ILQR:1.0", augment="swap,flip", model="per_action", seeds=1),
    StudyRow("unified", "action embedding (one model)", actuation_noise="ILQR:1.0", augment="swap", model=UNIFIED,
             seeds=1),
    StudyRow("in96", "input 96x96", actuation_noise="ILQR:1.0", augment="swap", model="per_action",
             overrides={"image_hw": (96, 96)}, seeds=1),
    StudyRow("in128", "input 128x128", actuation_noise="ILQR:1.0", augment="swap", model="per_action",
             overrides={"image_hw": (128, 128)}, seeds=1),
    StudyRow("combined", "combined: action embedding + swap + flip", actuation_noise="ILQR:1.0", augment="swap,flip",
             model=UNIFIED, seeds=1),
    StudyRow("unified96", "action embedding + input 96x96", actuation_noise="ILQR:1.0", augment="swap", model=UNIFIED,
             overrides={"image_hw": (96, 96)}, seeds=1),
    StudyRow("epochs3x", "action embedding, 3x epochs", actuation_noise="ILQR:1.0", augment="swap", model=UNIFIED,
             epochs_scale=3, seeds=1),
    StudyRow("pairs4x", "4x training pairs (pair folder)", actuation_noise="ILQR:1.0", augment="swap", model="per_action",
             pairs="pairs/ilqr1-4x", pairs_scale=4, seeds=1),
)


def row_settings(cfg: Config, row: StudyRow, stage: str, seed: int, *, pairs_dir: str | None = None) -> TrainSettings:
    """A row's settings for one stage and seed: the profile, then the set-up, then the row's own fields."""
    kw = setup_settings(row.setup, image_height=cfg.vo.image_height, actuation_noise=row.actuation_noise,
                        sensor_noise=row.sensor_noise)
    kw.update(row.overrides)
    if row.augment is not None:
        kw["augment"] = row.augment
    if row.pairs_scale != 1:
        kw["train_pairs"] = row.pairs_scale * cfg.vo.train_pairs_per_action
    if row.epochs_scale != 1 and stage != "joint":
        kw["epochs"] = row.epochs_scale * cfg.vo.epochs
    return settings_from_config(cfg, stage, seed=seed, pairs_dir=pairs_dir, **kw)


def _stages(cfg: Config, row: StudyRow) -> tuple[str, ...]:
    return model_stages(row.model or cfg.vo.model)


def _train(cfg: Config, row: StudyRow, seed: int, pairs_dir: str | None, progress: bool, workers: int):
    def fn(d: Path) -> None:
        train_all(lambda st: row_settings(cfg, row, st, seed, pairs_dir=pairs_dir), d, stages=_stages(cfg, row),
                  resume=True, progress=progress, workers=workers if pairs_dir else 0,
                  runtime=Runtime.create(cfg.runtime.device))
    return fn


def _key(cfg: Config, row: StudyRow, seed: int, pairs_dir: str | None) -> dict[str, Any]:
    return {"row": row.name, "settings": {st: row_settings(cfg, row, st, seed, pairs_dir=pairs_dir).to_dict()
                                          for st in _stages(cfg, row)}}


@dataclass(frozen=True)
class _Stage:
    """One stage of the study: what :meth:`StageRunner.run` takes."""

    name: str
    fn: Callable[[Path], Any]
    key: Any
    deps: tuple[str, ...] = ()
    resumable: bool = False
    gpu: bool = False  # computes on runtime.device (an executor gives it a GPU when that is CUDA)


def run_vo_study(out: str | os.PathLike, cfg: Config, *, seeds: int = 3, parts: Sequence[str] = ("table2", "ablation"),
                 workers: int = 0, eval_houses: int = EVAL_HOUSES, max_steps: int | None = None,
                 crop_steps: int = CROP_STEPS, record: str | os.PathLike | None = None, progress: bool = False,
                 log: Callable[[str], None] = print, executor: str = "local") -> dict[str, Any]:
    """Run (or resume) the study of the module docstring into ``out``; returns ``summary.json``'s content.

    ``eval_houses``, ``max_steps`` (tours cut to their first steps) and ``crop_steps`` size the
    evaluation (the tests shrink it); ``workers``: DataLoader workers of the pair-folder row.

    With ``record`` (a directory, e.g. ``results/vo`` in git), the study outlives its machine, as
    Fig. 8's does: the record there is brought into ``out`` first, and ``out``'s record (every
    finished stage without its weights and pair shards, and the summary:
    :func:`~posenoise.robustness.stages.export_record`) is copied back after every stage. A stage
    whose record is complete is not run again unless a stage still to run needs its weights; then
    it is rebuilt beside its record (``[restore]``), and what was built on it stays valid when the
    rebuilt bytes are the recorded ones.

    ``executor``: where the stages run (:func:`posenoise.parallel.parse_executor`): here, in order, or
    as Ray tasks, each as soon as the stages it reads are done (every row's and seed's training side by
    side); on Ray the summary and the record are written after each round of stages, not each stage."""
    if isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 1:
        raise PosenoiseError(f"seeds must be a positive integer. Got {seeds!r}", param="seeds")
    bad = [p for p in parts if p not in ("table2", "ablation")]
    if bad or not parts:
        raise PosenoiseError(f"parts are table2 and/or ablation. Got {list(parts)}", param="parts")
    parse_executor(executor)  # an unknown executor fails before any work
    got = [] if record is None else import_record(record, out)
    runner = make_runner(Path(out).resolve(), cfg.runtime.device, executor, log=log)
    if got:
        log(f"[vo study] {len(got)} files of the record {record} brought into {runner.root}")

    def keep() -> dict[str, Any]:  # after every stage: the summary of what is finished, then the record
        summary = _write_summary(runner)
        if record is not None:
            export_record(runner.root, record)
        return summary

    stages = _study_stages(runner, cfg, seeds, parts, workers, eval_houses, max_steps, crop_steps, progress)
    try:
        _execute(runner, stages, record is not None, log, keep)
    except BaseException:
        runner.abort()  # a failed or interrupted run cancels what is still queued
        raise
    runner.finish()
    return keep()


def _write_summary(runner: StageRunner) -> dict[str, Any]:
    """``summary.json`` / ``summary.md`` from every finished evaluation row (of this run's parts and
    of earlier runs'); returns the summary."""
    evals = {}
    for name in EVAL_SETTINGS:
        if (rows := _merged_rows(runner, name)) is not None:
            evals[name] = rows
    summary = summarize(evals)
    atomic_write_text(runner.root / "summary.json", json.dumps(summary, indent=1) + "\n")
    atomic_write_text(runner.root / "summary.md", summary_markdown(summary))
    return summary


def _study_stages(runner: StageRunner, cfg: Config, seeds: int, parts: Sequence[str], workers: int, eval_houses: int,
                  max_steps: int | None, crop_steps: int, progress: bool) -> list[_Stage]:
    """The study's stages of ``parts``, each after the stages it reads, seed by seed: every row's first
    seed (its pair folder before it), then every row's second, ..., so a study cut short holds a seed
    of every row; each seed's evaluations right after its training."""
    out = [_Stage("data/scenes", lambda d: make_scenes(eval_houses, 0, d, force=True, progress=progress),
                  {"count": eval_houses, "seed": 0}),
           _Stage("data/tours", lambda d: make_tours(runner.path("data/scenes"), d, spec="emqa", seed=0, short_count=0,
                                                     force=True, progress=progress),
                  {"spec": "emqa", "seed": 0, "short_count": 0}, ("data/scenes",))]
    ablation = sorted(ABLATION_ROWS, key=lambda r: (r is not ABLATION_ROWS[0], _training_cost(cfg, r)))
    part_rows = [rows for part, rows in (("table2", TABLE2_ROWS), ("ablation", ablation)) if part in parts]
    for rows in part_rows:
        for k in range(max(row.seeds or seeds for row in rows)):
            for row in rows:
                if k < (row.seeds or seeds):
                    out += _seed_stages(runner, cfg, row, k, workers, max_steps, crop_steps, progress)
    return out


def _training_cost(cfg: Config, row: StudyRow) -> float:
    """A row's training cost relative to the profile's per-action set: input pixels x epochs x pairs, half
    for the one action-embedding model (one model instead of three and the joint stage: about half the
    time, docs/vo.md). The ablation runs its rows cheapest first after the base row, so a study cut short by its
    machine holds as many rows as it can; the tables keep :data:`ABLATION_ROWS`' order."""
    h, w = row.overrides.get("image_hw", (cfg.vo.image_height, cfg.vo.image_width))
    unified = (row.model or cfg.vo.model) == UNIFIED
    return h * w * row.epochs_scale * row.pairs_scale * (0.5 if unified else 1.0)


def _seed_stages(runner: StageRunner, cfg: Config, row: StudyRow, k: int, workers: int, max_steps: int | None,
                 crop_steps: int, progress: bool) -> list[_Stage]:
    """Seed ``k`` of ``row``: its pair folder (before the first seed), its models, its evaluations."""
    from posenoise.vo.pairs import write_pairs

    out, pairs_dir, deps = [], None, ()
    if row.pairs is not None:
        if k == 0:
            s = row_settings(cfg, row, "forward", 0)
            out.append(_Stage(row.pairs, lambda d, s=s: write_pairs(cfg, s, d, actions=["forward", "left", "right"],
                                                                    progress=progress),
                              s.data_key()))  # what the pairs depend on, nothing more
        pairs_dir, deps = str(runner.path(row.pairs).resolve()), (row.pairs,)
    name = f"models/{row.name}/s{k}"
    out.append(_Stage(name, _train(cfg, row, k, pairs_dir, progress, workers), _key(cfg, row, k, pairs_dir), deps,
                      resumable=True, gpu=True))
    camera = (cfg.sim.image_height, cfg.sim.image_width)  # the agent's camera: what the refinement reads
    return out + [_eval_stage(runner, setting, row, k, name, max_steps, crop_steps, progress, camera, cfg.runtime.device)
                  for setting in (TABLE2_EVALS if row in TABLE2_ROWS else ABLATION_EVALS)]


def _row_label(row: StudyRow) -> str:
    """The row's label in the evaluations (Table 2's two Egomotion rows under EMQA's names)."""
    return {"paper-ilqr1": "Egomotion (re-trained)", "challenge2020": "Egomotion (pre-trained)"}.get(row.name, row.label)


def _eval_stage(runner: StageRunner, setting: tuple[str, str | None, str | None], row: StudyRow, k: int,
                model: str, max_steps: int | None, crop_steps: int, progress: bool,
                camera: tuple[int, int], device: str = "cpu") -> _Stage:
    """``<setting>/<row>/s<k>``: ``vo eval --tta`` of one seed's models (and dead reckoning; Open3D
    beside the first seed of the first row of its part). One stage per seed, right after its
    training and reading only its models, so a seed is evaluated on the machine that holds its
    weights. The frames (and their sensor noise) do not depend on the seed, so the merged row over
    the seeds is the one an evaluation of all of them together gives."""
    from posenoise.noise.actuation import LoCoBotNoise

    name, noise, frames = setting
    first = k == 0 and row in (TABLE2_ROWS[0], ABLATION_ROWS[0])
    sizes = ABLATION_OPEN3D_SIZES if first and row in ABLATION_ROWS else ()
    path = str(runner.path(model))
    label = _row_label(row)
    refine = frames is not None  # the Open3D refinement where the frames carry the training's sensor noise
    return _Stage(f"{name}/{row.name}/s{k}", lambda d: evaluate_vo(
        d, models=[path], tours_dir=str(runner.path("data/tours")),
        actuation_noise=None if noise is None else LoCoBotNoise.parse(noise), crop_steps=crop_steps, tta=True,
        tta_swap=True, refine=refine, refine_hw=camera, max_steps=max_steps, label=label, sensor_noise=frames, open3d=first,
        open3d_sizes=sizes, force=True, progress=progress, device=device),
        {"noise": noise, "tta": True, "tta_swap": True, "crop": crop_steps, "max_steps": max_steps, "label": label, "frames": frames,
         "open3d": first, **({"open3d_sizes": [list(s) for s in sizes]} if sizes else {}),
         **({"refine": True, "refine_hw": list(camera), "refine_depth": "corrected"} if refine else {})},
        ("data/tours", model), gpu=True)


def _merged_rows(runner: StageRunner, setting: str) -> list[dict[str, Any]] | None:
    """One evaluation's rows from its finished per-seed stages, in the rows' order: each learned row
    over its finished seeds (:func:`~posenoise.vo.evaluate.seeds_body`), then their ``+ TTA`` rows and
    their ``+ Open3D`` rows,
    dead reckoning (the same in every stage: the first one's), zero motion (likewise, from the first
    stage that has it: stages recorded before the row existed lack it), then Open3D's; None when nothing of
    it is finished."""
    learned, every = [], []
    for r in (TABLE2_ROWS if setting.startswith("eval/table2") else ABLATION_ROWS):
        d = runner.path(f"{setting}/{r.name}")
        seeds = sorted((int(p.name[1:]), p) for p in d.glob("s*") if p.name[1:].isdigit() and read_stage(p) is not None)
        per = [_load_rows(str(p)) for _, p in seeds]
        every += [x for rows in per for x in rows]
        for method in [x["method"] for x in per[0]] if per else []:
            if _reference(method):
                continue
            rs = [x for rows in per for x in rows if x["method"] == method]
            counts = {k: sum(x[k] for x in rs) for k in ("refined_steps", "moving_steps") if k in rs[0]}
            learned.append({**rs[0], **seeds_body([q for x in rs for q in x["per_seed"]], "crop" in rs[0]), **counts})
    if not every:
        return None
    def rank(method: str) -> int:  # plain, + TTA, + TTA (swap), + Open3D
        return 3 if method.endswith(REFINED_SUFFIX) else 2 if method.endswith(SWAP_TTA_SUFFIX) else int(
            method.endswith(" + TTA"))

    out = sorted(learned, key=lambda x: rank(x["method"]))
    out.append(next(x for x in every if x["method"] == "Dead reckoning"))
    out += [x for x in every if x["method"] == ZERO_ROW][:1]  # the first stage's that has it
    return out + [x for x in every if x["method"].startswith(OPEN3D_ROW)]


def _reference(method: str) -> bool:
    """A row that no trained model makes (the same in every seed's stage): dead reckoning, zero motion, Open3D."""
    return method in ("Dead reckoning", ZERO_ROW) or method.startswith(OPEN3D_ROW)


def _settled(runner: StageRunner, stages: Sequence[_Stage]) -> set[str]:
    """The stages that need not run: each whose record is complete under its key now (as are the
    records of the stages it reads) and whose every reader is settled, so that its weights, which
    a record lacks, are not needed."""
    readers: dict[str, list[str]] = {s.name: [] for s in stages}
    for s in stages:
        for d in s.deps:
            readers[d].append(s.name)
    recorded: set[str] = set()
    for s in stages:  # what a stage reads comes before it
        if all(d in recorded for d in s.deps) and runner.complete(s.name, s.key, s.deps, record=True):
            recorded.add(s.name)
    settled: set[str] = set()
    for s in reversed(stages):
        if s.name in recorded and all(r in settled for r in readers[s.name]):
            settled.add(s.name)
    return settled


def _execute(runner: StageRunner, stages: Sequence[_Stage], record: bool, log: Callable[[str], None],
             keep: Callable[[], Any]) -> None:
    """Run every stage (a complete one is skipped), calling ``keep`` after each. With a ``record``,
    in rounds: the stages its record settles are left alone (:func:`_settled`); a stage rebuilt with
    other bytes than its record's unsettles its readers, which the next round runs."""
    for _ in range(len(stages) + 1):
        settled = _settled(runner, stages) if record else set()
        todo = [s for s in stages if s.name not in settled]
        if not todo:
            return
        if settled:
            log(f"[vo study] {len(settled)} of {len(stages)} stages settled by their record; {len(todo)} to run")
        for s in todo:
            runner.run(s.name, s.fn, key=s.key, deps=s.deps, resumable=s.resumable, gpu=s.gpu)
            if not runner.concurrent:
                keep()
        try:
            runner.wait_all()  # an executor elsewhere: the round's stages, then what they leave
        finally:
            keep()  # also after a failure: what finished is summarised and recorded
        if not record:
            return
    raise PosenoiseError(f"vo study: stages still unsettled after {len(stages) + 1} rounds")


def _load_rows(path: str) -> list[dict[str, Any]]:
    return json.loads((Path(path) / "results.json").read_text())["rows"]


ACCURACY_TARGETS = {"step_trans_mae_m": 0.025, "step_rot_mae_rad": math.radians(0.7), "crop_ate_m": 0.8}
"""What the study asks of a VO on the tours driven with ILQR 1x: at most 2.5 cm and 0.7 deg of error per
step over the full tours, and an ATE of at most 0.8 m over their first 233 steps (dead reckoning: 6.4 cm,
4.1 deg and 3.3 m at the quick profile)."""

RATIO_VARIANTS = ("", " + TTA", SWAP_TTA_SUFFIX, " + TTA" + REFINED_SUFFIX)
"""The row variants whose stand-in / re-trained RMSE ratio the summary gives: the plain rows (Table 2's),
then each with the same treatment on both sides."""


def _ratios(by: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """The stand-in's RMSE over the re-trained row's, per variant (:data:`RATIO_VARIANTS`), part and seed."""
    ratios = []
    for variant in RATIO_VARIANTS:
        re_, pre = by.get("Egomotion (re-trained)" + variant), by.get("Egomotion (pre-trained)" + variant)
        if re_ is None or pre is None:
            continue
        for part in ("full", "crop"):
            a = re_["per_seed"] if part == "full" else [p["crop"] for p in re_["per_seed"]]
            b = pre["per_seed"] if part == "full" else [p["crop"] for p in pre["per_seed"]]
            for k, (ra, rb) in enumerate(zip(a, b)):
                ratios.append({"variant": variant.removeprefix(" + ") or "plain", "part": part, "seed": k,
                               "rmse_x": rb["rmse_x"] / ra["rmse_x"], "rmse_z": rb["rmse_z"] / ra["rmse_z"]})
    return ratios


def _targets(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Each learned row's per-seed values of :data:`ACCURACY_TARGETS` and whether every seed meets each."""
    out = []
    for r in rows:
        if _reference(r["method"]) or "crop" not in r:
            continue
        per = r.get("per_seed", [r])
        vals = {"step_trans_mae_m": [p["step_trans_mae_m"] for p in per],
                "step_rot_mae_rad": [p["step_rot_mae_rad"] for p in per],
                "crop_ate_m": [p["crop"]["ate_m"] for p in per]}
        out.append({"method": r["method"], **vals,
                    **{f"{k}_met": all(v <= ACCURACY_TARGETS[k] for v in vs) for k, vs in vals.items()}})
    return out


def summarize(evals: dict[str, list[dict[str, Any]]]) -> dict[str, Any]:
    """The evaluations' rows; for Table 2 the ratio of the stand-in's RMSE to the re-trained row's per seed
    (:func:`_ratios`); for the driven evaluations each row's per-step and ATE error over dead reckoning's,
    per seed, and its values of :data:`ACCURACY_TARGETS` (``targets``)."""
    out: dict[str, Any] = {"evals": dict(evals)}
    for name, rows in out["evals"].items():
        ratios = _ratios({r["method"]: r for r in rows})
        if ratios:
            out.setdefault("ratios", {})[name] = ratios
    for name, rows in out["evals"].items():  # a VO that learned only the commands would sit at ratio 1
        dr = next((r for r in rows if r["method"] == "Dead reckoning"), None)
        if dr is None or not rows[0].get("actuation_noise"):
            continue  # on the recorded tours the commands are the motion: dead reckoning is exact
        out.setdefault("vs_dead_reckoning", {})[name] = [
            {"method": r["method"], **{f"{k}_ratio": [p[k] / dr[k] if dr[k] > 1e-9 else None
                                                      for p in r.get("per_seed", [r])]
                                       for k in ("step_trans_mae_m", "step_rot_mae_rad", "ate_m")}}
            for r in rows if r["method"] not in ("Dead reckoning", ZERO_ROW)]
        out.setdefault("targets", {})[name] = _targets(rows)
    return out


def summary_markdown(summary: dict[str, Any]) -> str:
    """``summary.md``: one table per evaluation (full length, then the first 233 steps), the ratios, the
    ablation's table of what each option bought, the errors over dead reckoning's."""
    lines = ["# VO study", ""]
    for name, rows in summary["evals"].items():
        for part in ("full", "crop"):
            title = "full tours" if part == "full" else f"first {rows[0].get('crop_steps')} steps"
            frames = "clean" if name.endswith("_clean") else "each set's training sensor noise"
            lines += [f"## {name}: {title} (actuation noise: {rows[0]['actuation_noise'] or 'none'}; frames: {frames})",
                      "",
                      "| method | seeds | RMSE x (m) | RMSE z (m) | ATE (m) | drift (%) | step (cm) | step (deg) | "
                      "forward cm / deg | left cm / deg | right cm / deg | paper x / z |",
                      "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
            for r0 in rows:
                r = r0 if part == "full" else {**r0["crop"], "method": r0["method"]}
                per = " | ".join("-" if not r.get(f"{a}_steps") else
                                 f"{r[f'{a}_trans_cm']:.2f} / {r[f'{a}_rot_deg']:.2f}" for a in ("forward", "left", "right"))
                paper = f"{r0['paper_rmse_x']:.3f} / {r0['paper_rmse_z']:.3f}" if "paper_rmse_x" in r0 else "-"
                c = mean_std_text
                lines.append(f"| {r['method']} | {r.get('seeds', '-')} | {c(r, 'rmse_x')} | {c(r, 'rmse_z')} | "
                             f"{c(r, 'ate_m')} | {c(r, 'drift_pct', 1, 1)} | {c(r, 'step_trans_mae_m', 100, 2)} | "
                             f"{c(r, 'step_rot_mae_rad', math.degrees(1), 2)} | {per} | {paper} |")
            lines.append("")
    for name, ratios in summary.get("ratios", {}).items():
        lines += [f"## {name}: pre-trained stand-in RMSE / re-trained RMSE, per seed (each variant on both sides)",
                  "", "| variant | part | seed | x | z |", "| --- | --- | --- | --- | --- |"]
        lines += [f"| {q.get('variant', 'plain')} | {q['part']} | {q['seed']} | {q['rmse_x']:.2f} | {q['rmse_z']:.2f} |"
                  for q in ratios]
        lines.append("")
    if "eval/ablation" in summary["evals"]:
        lines += _ablation_lines(summary["evals"]["eval/ablation"])
    for name, rows in summary.get("vs_dead_reckoning", {}).items():
        lines += [f"## {name}: error / dead reckoning's error (full tours; per seed, 1.00 = no better than the commands)",
                  "", "| method | step translation | step rotation | ATE |", "| --- | --- | --- | --- |"]
        lines += [f"| {r['method']} | " + " | ".join(", ".join("-" if v is None else f"{v:.2f}" for v in r[f"{k}_ratio"])
                                                    for k in ("step_trans_mae_m", "step_rot_mae_rad", "ate_m")) + " |"
                  for r in rows]
        lines.append("")
    for name, rows in summary.get("targets", {}).items():
        t = ACCURACY_TARGETS
        lines += [f"## {name}: the accuracy targets, per seed (step <= {100 * t['step_trans_mae_m']:g} cm and "
                  f"{math.degrees(t['step_rot_mae_rad']):g} deg over the full tours; ATE <= {t['crop_ate_m']:g} m "
                  "over the first steps)", "", "| method | step (cm) | step (deg) | ATE, first steps (m) | every seed |",
                  "| --- | --- | --- | --- | --- |"]
        for r in rows:
            met = [{"step_trans_mae_m": "step cm", "step_rot_mae_rad": "step deg", "crop_ate_m": "ATE"}[k]
                   for k in t if r[f"{k}_met"]]
            lines.append(f"| {r['method']} | " + " | ".join(", ".join(f"{v * sc:.{dg}f}" for v in r[k]) for k, sc, dg in (
                ("step_trans_mae_m", 100, 2), ("step_rot_mae_rad", math.degrees(1), 2), ("crop_ate_m", 1, 3)))
                + f" | {'all met' if len(met) == len(t) else ('met: ' + ', '.join(met) if met else 'none met')} |")
        lines.append("")
    return "\n".join(lines)


def _ablation_lines(rows: list[dict[str, Any]]) -> list[str]:
    """What each option bought: every ablation row's per-step error and 233-step ATE beside the base row's."""
    by = {r["method"]: r for r in rows}
    base = by.get(ABLATION_ROWS[0].label)
    if base is None:
        return []

    def cells(r: dict[str, Any]) -> list[tuple[float, float]]:
        vals = [(r["step_trans_mae_m"] * 100, base["step_trans_mae_m"] * 100),
                (math.degrees(r["step_rot_mae_rad"]), math.degrees(base["step_rot_mae_rad"])),
                (r["step_trans_median_m"] * 100, base["step_trans_median_m"] * 100),
                (math.degrees(r["step_rot_median_rad"]), math.degrees(base["step_rot_median_rad"]))]
        if crop:
            vals.append((r["crop"]["ate_m"], base["crop"]["ate_m"]))
        return vals

    crop = base.get("crop_steps")
    lines = ["## Ablation: what each option bought (ILQR 1x-driven tours; change against the base row)", "",
             "| row | step (cm) | step (deg) | median step (cm) | median step (deg) |"
             + (f" ATE, first {crop} steps (m) |" if crop else ""), "| --- " * (5 + bool(crop)) + "|"]
    for r in rows:
        if _reference(r["method"]) or r is base:
            continue
        lines.append(f"| {r['method']} | " + " | ".join(f"{v:.3g} ({100 * (v / b - 1):+.0f} %)" for v, b in cells(r))
                     + " |")
    lines.insert(4, f"| {base['method']} (base) | " + " | ".join(f"{b:.3g}" for _, b in cells(base)) + " |")
    for name in ["Dead reckoning", ZERO_ROW] + [r["method"] for r in rows if r["method"].startswith(OPEN3D_ROW)]:
        if name in by:
            lines.append(f"| {name} | " + " | ".join(f"{v:.3g}" for v, _ in cells(by[name])) + " |")
    return lines + [""]


"""``posenoise reproduce``: the whole pose-noise study in resumable stages.

Stages, in order, each a directory under ``--out`` (:mod:`posenoise.robustness.stages`: a finished
stage is skipped, an interrupted, truncated or differently configured one is redone):

    data/scenes_train, data/tours_train   generated training houses and their tours (short tours too)
    data/scenes_test, data/tours_test     held-out houses
    ego                                   the egocentric encoder (only with fig8.features: learned)
    vo/emqa                               the VO models, trained on the training houses' pairs with the
                                          study's actuation noise and the challenge sensor noise
                                          (the "re-trained" models, EMQA's protocol), or a copy
                                          of ``study.vo_models``; then the smoother's joint (action, VO)
                                          noise fitted on the training houses' tours (the VO
                                          on frames with its training sensor noise, :data:`VO_FRAMES`)
    vo/challenge2020                      the pre-trained stand-in: PointNav-VO's set-up on its own houses
    vo/emqa_seed<k>, vo/challenge2020_seed<k>   the same two recipes with training seeds seed + k,
                                          k < study.vo_seeds (Table 2's Egomotion rows: mean +- std)
    table2                                EMQA Table 2 + driven rows (dead reckoning, VO, VO + smoothers)
    fig8/models/*, fig8/eval              EMQA Fig. 8 over seeds: the Fig. 8 study's models
                                          (:mod:`posenoise.robustness.fig8`), scored with VO and smoothed poses too
    sweep/memory/*, sweep/eval            downstream scores against the noise multiplier

Then ``results.json`` and ``report.md`` (:mod:`posenoise.robustness.report`: every table beside the
paper's values, every plot, the configuration and the timings) are written from the stages' results.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from posenoise._io import atomic_write_text
from posenoise.config import Config, config_to_dict
from posenoise.errors import PosenoiseError
from posenoise.noise.tables import parse_multipliers
from posenoise.paper import PAPER_FIG8, PAPER_TABLE2
from posenoise.robustness.fig8 import fig8, fig8_models, study_noise
from posenoise.robustness.fig8_study import check_fig8, ego_stage
from posenoise.robustness.report import render_report, targets
from posenoise.robustness.smoothing import SMOOTHERS
from posenoise.robustness.executors import make_runner
from posenoise.robustness.stages import StageRunner, house_stages
from posenoise.robustness.sweep import sweep
from posenoise.robustness.table2 import calibrate_smoother, table2
from posenoise.runs import to_jsonable
from posenoise.training import Runtime
from posenoise.vo.evaluate import odometry_size
from posenoise.vo.predict import load_vo_set
from posenoise.vo.setups import setup_settings
from posenoise.vo.train import TrainSettings, model_stages, settings_from_config, train_all

__all__ = ["StudyData", "StudyVO", "VO_FRAMES", "reproduce"]

VO_FRAMES = "trained"
"""The frames every learned VO of the study predicts from: with the sensor noise it was trained with
(Table 2's VO rows, the smoother's calibration, the ``vo`` / ``smoothed`` pose sources of Fig. 8 and
the sweep); Table 2 gives the re-trained and pre-trained rows on clean frames beside."""


def _check(cfg: Config) -> None:
    st = cfg.study
    try:
        study_noise(cfg)
    except PosenoiseError as exc:
        raise PosenoiseError(f"study.noise {st.noise!r}: {exc}") from None
    if st.smoother not in SMOOTHERS:
        raise PosenoiseError(f"study.smoother {st.smoother!r}: expected one of {', '.join(SMOOTHERS)}")
    parse_multipliers(st.sweep_multipliers)
    check_fig8(cfg)
    if cfg.vo.refine:  # Table 2's refined rows run Open3D's odometry on the camera's frames
        try:
            odometry_size((cfg.sim.image_height, cfg.sim.image_width), "the camera (sim.image_width x sim.image_height)")
        except PosenoiseError as exc:
            raise PosenoiseError(f"vo.refine: {exc} (or set vo.refine=false)") from None


@dataclass(frozen=True)
class StudyData:
    """Step 1: the stages of the generated houses and their tours, and the egocentric features (``oracle``
    or ``learned:<ego stage>``) with the stages they depend on."""

    tours_train: str
    tours_test: str
    features: str
    features_dep: tuple[str, ...]

    def stages(self) -> dict[str, str]:
        """The stages as :func:`~posenoise.robustness.fig8.fig8` takes them."""
        return {"train": self.tours_train, "test": self.tours_test, **({"ego": self.features_dep[0]} if self.features_dep else {})}


@dataclass(frozen=True)
class StudyVO:
    """Step 2: the stage of the re-trained VO set (with its smoother calibration) and of the pre-trained
    stand-in (the challenge2020 set-up), or None."""

    retrained: str
    pretrained: str | None
    retrained_seeds: tuple[str, ...] = ()  # the stages of the other training seeds (``study.vo_seeds``)
    pretrained_seeds: tuple[str, ...] = ()
    sanity: str | None = None  # the set trained on noiseless pairs (``study.vo_sanity``), or None


def reproduce(cfg: Config, out: str | os.PathLike, *, progress: bool = False,
              log: Callable[[str], None] = print, executor: str = "local") -> dict[str, Any]:
    """Run every stage of the module docstring into ``out`` and write the report; returns results.json.
    ``executor``: where the stages run (:func:`posenoise.parallel.parse_executor`: here, or as Ray
    tasks, each as soon as what it reads is done)."""
    _check(cfg)
    t0 = time.perf_counter()
    runner = make_runner(Path(out).resolve(), cfg.runtime.device, executor, log=log)
    try:
        doc = _reproduce(runner, cfg, progress=progress, log=log, t0=t0)
    except BaseException:
        runner.abort()  # a failed or interrupted run cancels what is still queued
        raise
    runner.finish()
    return doc


def _reproduce(runner: StageRunner, cfg: Config, *, progress: bool, log: Callable[[str], None],
               t0: float) -> dict[str, Any]:
    data = _data_stages(runner, cfg, progress=progress)                                     # 1. houses, tours
    vo = _vo_stages(runner, cfg, data, progress=progress)                                  # 2. VO sets
    st, noise = cfg.study, study_noise(cfg)
    camera = (cfg.sim.image_height, cfg.sim.image_width)  # the agent's frames: what a refined row's odometry reads
    runner.run("table2", lambda d: table2(                                                 # 3. Table 2
        d, tours_dir=runner.path(data.tours_test), vo_dir=runner.path(vo.retrained),
        vo_pretrained=None if vo.pretrained is None else runner.path(vo.pretrained),
        vo_seeds=[runner.path(n) for n in vo.retrained_seeds],
        vo_pretrained_seeds=[runner.path(n) for n in vo.pretrained_seeds],
        vo_sanity=None if vo.sanity is None else runner.path(vo.sanity), noise=noise, seed=cfg.seed,
        max_steps=st.table2_max_steps or None, hfov_deg=cfg.sim.hfov_deg, sensor_noise=VO_FRAMES, tta=cfg.vo.tta_mode,
        refine_hw=camera if cfg.vo.refine else None, force=True, progress=progress),
        key={"noise": str(noise), "seed": cfg.seed, "max_steps": st.table2_max_steps, "vo_frames": VO_FRAMES,
             **({"vo_tta": cfg.vo.tta_mode} if cfg.vo.tta else {}), **({"vo_refine": list(camera)} if cfg.vo.refine else {})},
        deps=[data.tours_test, vo.retrained] + ([vo.pretrained] if vo.pretrained else []) + list(vo.retrained_seeds)
        + list(vo.pretrained_seeds) + ([vo.sanity] if vo.sanity else []))
    summary = fig8(runner, cfg, data=data.stages(), vo_stage=vo.retrained, progress=progress)  # 4. Fig. 8
    sweep_rows = sweep(runner, cfg, test_tours=data.tours_test, vo_stage=vo.retrained,     # 5. the sweep
                       models=fig8_models(cfg, cfg.seed)["GT"], features=data.features,
                       features_dep=data.features_dep, progress=progress)
    runner.wait_all()  # every stage's timing for the report
    t2 = json.loads((runner.done("table2") / "results.json").read_text())["rows"]          # 6. the report
    f8 = json.loads((runner.done("fig8/eval") / "results.json").read_text())["rows"]
    seconds = time.perf_counter() - t0
    doc = {"experiment": "reproduce", "profile": cfg.profile,
           "rows": [{"table": "table2", **r} for r in t2] + [{"table": "fig8", **r} for r in f8]
                   + [{"table": "sweep", **r} for r in sweep_rows],
           "fig8_summary": summary, "targets": targets(t2, summary, cfg),
           "paper": {"table2": PAPER_TABLE2, "fig8": PAPER_FIG8}, "timings": runner.timings,
           "seconds_this_run": round(seconds, 1), "config": config_to_dict(cfg)}
    atomic_write_text(runner.root / "results.json", json.dumps(to_jsonable(doc), indent=1, allow_nan=False) + "\n")
    atomic_write_text(runner.root / "report.md", render_report(doc))
    log(f"[done] report: {runner.root / 'report.md'} ({seconds:.0f} s this run)")
    return doc


def _data_stages(runner: StageRunner, cfg: Config, *, progress: bool) -> StudyData:
    """Training and held-out houses (seeds ``seed + 100`` and ``seed + 200``), their tours, and the
    learned encoder when ``fig8.features`` is ``learned``."""
    st = cfg.study
    tours_train, tours_test = house_stages(runner, train_houses=st.train_houses, test_houses=st.test_houses,
                                           short_tours=st.short_tours, spec=cfg.sim.action_spec, seed=cfg.seed,
                                           progress=progress)
    features, features_dep = "oracle", ()
    if cfg.fig8.features == "learned":
        ego = ego_stage(runner, cfg, progress=progress)
        features, features_dep = f"learned:{runner.path(ego)}", (ego,)
    return StudyData(tours_train, tours_test, features, features_dep)


def _vo_stages(runner: StageRunner, cfg: Config, data: StudyData, *, progress: bool) -> StudyVO:
    """The re-trained VO set (calibrated for the smoothers) and, with ``study.vo_pretrained``, the
    pre-trained stand-in; each trained, or copied in from ``study.vo_models`` / ``vo_pretrained_models``;
    with ``study.vo_seeds`` > 1, each trained recipe again with seeds ``seed + k`` (a given set gets none).

    The re-trained set follows EMQA's protocol (PointNav-VO's data protocol on our tours' set-up):
    pairs of the training houses under the study's actuation noise and the challenge sensor noise
    (Gaussian RGB 0.1, Redwood depth). The stand-in is trained in the ``challenge2020`` set-up
    (:mod:`posenoise.vo.setups`: PointNav-VO's camera, actions, noise, and houses of its own) and
    applied zero-shot, as EMQA applied PointNav-VO's released models. With ``study.vo_sanity`` a third
    recipe, the re-trained one on noiseless pairs (stage ``vo/noiseless``, one seed), is Table 2's
    sanity row: with every step of an action alike it can only learn the commands."""
    st = cfg.study
    # with study.vo_shared_data the other training seeds train on the first seed's pairs, built once
    # in this process (a resumed run builds them again, the same bytes)
    shared = {"data_seed": cfg.seed, "cache": {}} if st.vo_shared_data else {}
    cache = {"cache": shared["cache"]} if shared else {}
    retrained = _vo_stage(runner, cfg, "vo/emqa", "emqa", st.vo_pairs_per_action, st.vo_models,
                          calibrate=True, tours_train=data.tours_train, progress=progress, **cache)
    pretrained = _vo_stage(runner, cfg, "vo/challenge2020", "challenge2020",
                           st.vo_pretrained_pairs_per_action or st.vo_pairs_per_action, st.vo_pretrained_models,
                           calibrate=False, tours_train=data.tours_train, progress=progress,
                           **cache) if st.vo_pretrained else None
    more, more_pre = [], []
    for k in range(1, st.vo_seeds):  # the same recipes with other training seeds, for Table 2's GT-path rows
        if not st.vo_models:  # a given set is one model set: no seeds of its recipe to add
            more.append(_vo_stage(runner, cfg, f"vo/emqa_seed{k}", "emqa", st.vo_pairs_per_action, "",
                                  calibrate=False, tours_train=data.tours_train, progress=progress, seed=cfg.seed + k,
                                  **shared))
        if pretrained is not None and not st.vo_pretrained_models:
            more_pre.append(_vo_stage(runner, cfg, f"vo/challenge2020_seed{k}", "challenge2020",
                                      st.vo_pretrained_pairs_per_action or st.vo_pairs_per_action, "", calibrate=False,
                                      tours_train=data.tours_train, progress=progress, seed=cfg.seed + k, **shared))
    sanity = _vo_stage(runner, cfg, "vo/noiseless", "emqa", st.vo_pairs_per_action, "", calibrate=False,
                       tours_train=data.tours_train, progress=progress, noiseless=True) if st.vo_sanity else None
    if shared:
        shared["cache"].clear()  # the shared pairs and their rendered frames are not needed again
    return StudyVO(retrained, pretrained, tuple(more), tuple(more_pre), sanity)


def _vo_stage(runner: StageRunner, cfg: Config, name: str, setup: str, pairs: int, given: str, *, calibrate: bool,
              tours_train: str, progress: bool, seed: int | None = None, noiseless: bool = False,
              data_seed: int | None = None, cache: dict | None = None) -> str:
    """Train (or copy in ``given``) a VO set of set-up ``setup`` as stage ``name``; with ``calibrate``,
    fit the smoother's joint (action, VO) noise on the training houses' tours into it; ``noiseless``:
    pairs without actuation or sensor noise (the sanity row); ``data_seed``: the seed of its pairs
    (None: its training seed's); ``cache``: pair datasets shared with the study's other VO sets
    (``train_all``'s ``data_cache``)."""
    st, noise = cfg.study, study_noise(cfg)
    own_houses = setup == "emqa"  # the emqa set learns on the study's training houses, the stand-in on its own
    noisy = own_houses and not noiseless
    kw = setup_settings(setup, image_height=cfg.vo.image_height, spec=cfg.sim.action_spec if own_houses else None,
                        actuation_noise=str(noise) if noisy else None,
                        sensor_noise="challenge" if noisy else None)  # EMQA's protocol: Gaussian RGB 0.1, Redwood
    if given:
        vo_set = load_vo_set(given)  # fails early, naming the file, if it is not a model set
        if vo_set.spec != kw["spec"]:
            raise PosenoiseError(f"{given}: VO models of the {vo_set.spec!r} spec; this slot takes {kw['spec']!r}")
    scenes = str(runner.path("data/scenes_train")) if own_houses else None

    kind = st.vo_model or cfg.vo.model

    def settings(stage: str) -> TrainSettings:
        epochs = st.vo_epochs if (st.vo_epochs and stage != "joint") else None
        return settings_from_config(cfg, stage, scenes_dir=scenes, train_pairs=pairs or None, epochs=epochs,
                                    seed=seed, val_every=st.vo_val_every or None, data_seed=data_seed, **kw)

    def make(d: Path) -> None:
        if given:
            shutil.copytree(given, d, dirs_exist_ok=True, ignore=shutil.ignore_patterns("smoothing", "stage.json"))
        else:
            train_all(settings, d, stages=model_stages(kind), force=True, progress=progress,
                      runtime=Runtime.create(cfg.runtime.device), data_cache=cache)
        if calibrate:
            calibrate_smoother(d, runner.path(tours_train), noise=noise, seed=cfg.seed, hfov_deg=cfg.sim.hfov_deg,
                               sensor_noise=VO_FRAMES, tta=cfg.vo.tta_mode, progress=progress)
    key: dict[str, Any] = {"setup": setup, "calibrate": calibrate}
    if noisy or calibrate:  # the stand-in's noise is its set-up's, in its settings
        key.update(noise=str(noise), seed=cfg.seed)
    if calibrate:  # the calibration's VO sees the frames the smoothed pose sources give it, and predicts as they do
        key["vo_frames"] = VO_FRAMES
        if cfg.vo.tta:
            key["vo_tta"] = cfg.vo.tta_mode  # True (a key as before) or "swap"
    if given:
        key["given"] = str(Path(given).resolve())
    else:  # the training houses' path is not part of the key: the dependency on their stage covers them
        key.update(settings={st_: {k: v for k, v in settings(st_).to_dict().items() if k != "scenes_dir"}
                             for st_ in model_stages(kind)})
    deps = (["data/scenes_train"] if own_houses and not given else []) + ([tours_train] if calibrate else [])
    runner.run(name, make, key=key, deps=deps, gpu=not given)
    return name

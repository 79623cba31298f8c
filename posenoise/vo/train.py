"""Training of the per-action VO models in PointNav-VO's stages (Zhao et al., ICCV 2021).

Stages (``action``):

    forward   the move_forward model on forward pairs; with ``flip`` each pair is mirrored with
              probability 1/2 (a mirrored forward step is a forward step). ``swap`` does not apply (a
              swapped forward step is a backward step, which no model predicts).
    left      the turn_left model on left pairs plus the right pairs made into left pairs by the
              augmentations of ``augment`` (:data:`AUGMENTATIONS`): ``swap`` (PointNav-VO's geometric
              invariance; the default) swaps their observation order (a swapped turn_right is a
              turn_left with the inverse target); ``flip`` (Partsey et al., CVPR 2022) mirrors both
              frames left-right (a mirrored turn_right is a turn_left with dx and dyaw negated); with
              both, each such pair is, with probability 1/2, mirrored instead of swapped; with
              neither, the stage trains on its own pairs only.
    right     the same for turn_right.
    joint     left and right fine-tuned together from the ``left`` and ``right`` runs' models with
              the consistency losses: for a left batch, ``p_fwd = left(x)``, ``p_bwd = right(swap(x))``,
              loss = reg(p_fwd, t) + reg(p_bwd, t^-1) + L_rot(p_fwd, p_bwd) + L_pos(p_fwd, p_bwd), and
              the same for a right batch with the roles exchanged (weights 1).

A *models directory* holds one run per stage: ``DIR/forward``, ``DIR/left``, ``DIR/right``,
``DIR/joint``. Each run directory has ``config.yaml``, ``log.csv`` (one row per epoch and model:
train loss and per-axis MAE, val per-axis MAE, seconds), ``train_state.pt`` (the resumable state,
rewritten atomically after every epoch), the model files (``model.pt``; ``left.pt`` and
``right.pt`` for ``joint``) and, last, ``results.json``.

Data: houses generated from ``seed_stream(seed, "vo_houses")`` (so never the houses of ``scenes
make``, which draw from ``SeedSequence(seed)``; evaluation tours live there) or the scenes of a
directory; split by house into train and val (:func:`posenoise.datasets.vo_pairs.split_by_scene`).
Pairs are rendered on the fly in the main process with the frame cache (the measured best on small
machines: DataLoader workers bring nothing there, measured: docs/benchmarks.md), or read from a pair
folder written by :func:`posenoise.datasets.vo_pairs.write_pair_folder`.

Determinism and resuming: the stage owns its random streams, torch's global generator is never used.
The initial weights come from a generator of ``seed_stream(seed, "vo_init:<stage>")``; the order of
epoch ``e`` is a permutation drawn from ``seed_stream(seed, "vo_order:<stage>:<e>")``, the
mirror/swap choices likewise; the dataset's samples are pure functions of their index; dropout draws
from the stage's generator of ``seed_stream(seed, "vo_dropout:<stage>")``, whose state is saved with
the weights, the Adam state and the log after each epoch. After the last epoch
the output bias is recalibrated in closed form (:func:`calibrate_output_bias`; ``calibrate=False``
skips it). A run killed at any point and resumed from its ``train_state.pt`` therefore ends with the same weights as an
uninterrupted run of the same seed (a test checks this bit for bit).
"""

from __future__ import annotations

import csv
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch
from torch import Tensor

import contextlib

from posenoise.config import Config, seed_stream
from posenoise.datasets.agent import Action, get_spec
from posenoise.datasets.navigation import build_navgrid
from posenoise.datasets.scenes import CAMERA_HEIGHT_M, Scene
from posenoise.datasets.vo_pairs import EPISODE_MODES
from posenoise.devices import Precision, to_device
from posenoise.distributed import sharded_rows
from posenoise.errors import PosenoiseError
from posenoise.noise.actuation import LoCoBotNoise
from posenoise.noise.sensors import parse_sensor_noise
from posenoise.progress import progress_bar
from posenoise.runs import RunError, open_run
from posenoise.seeding import torch_generator, use_generator
from posenoise.training import EventLog, Runtime
from posenoise.vo.checkpoints import STATE_FORMAT, STATE_VERSION, load_archive, load_model, model_record, save_archive
from posenoise.vo.losses import (gaussian_nll_loss, mirror_pairs, position_consistency_loss, regression_loss,
                                 rotation_consistency_loss, swap_frames, swap_pairs, swap_targets)
from posenoise.vo.model import ActionBound, RunningNormalizer, VOModel, check_input_hw

__all__ = ["VOTrainError", "STAGES", "UNIFIED", "MODEL_KINDS", "model_stages", "AUGMENTATIONS", "parse_augment", "TrainSettings", "settings_from_config",
           "training_scenes", "stage_datasets", "train_stage", "train_all", "StageResult"]

STAGES = ("forward", "left", "right", "joint")
"""The per-action stages, in order (``--action all``)."""
UNIFIED = "unified"
"""The stage of the action-embedding model: one network for every action (:class:`VOModel` with
``action_embedding``), trained on all three actions' pairs; beside the per-action models, never with
them (``load_vo_set`` reads a models directory's per-action models when it has them)."""
MODEL_KINDS = ("per_action", "unified")
"""What a models directory holds (``vo.model``): PointNav-VO's per-action models (:data:`STAGES`) or
the action-embedding model (:data:`UNIFIED`)."""
ACTION_EMBEDDING_DIM = 16
LATE_DEFAULTS = {"pair_episodes": "follow", "val_every": 1, "data_seed": None}
"""Settings added after stored runs existed, with the value those runs had: at it, :meth:`TrainSettings.to_dict`
leaves them out, so a record stored before them still matches."""

HIDDEN_LR_SCALE = 0.1
"""Every stage trains the head's hidden layer (``Linear(2048 (+ E) -> 512)``) at this fraction of
``lr`` by default (``TrainSettings.hidden_lr_scale``; 1 is PointNav-VO's single rate); everything
else at ``lr``. Why (measured on 2 cores, 64x64 inputs, ILQR 1x pairs): at the full ``lr`` Adam
moves each of that layer's 2,048 weights of a unit by about ``lr`` per step in one shared
direction, so the unit's pre-activation jumps by about 0.06 a step; units pushed below zero get no
gradient through the ReLU and stay there. In a per-action forward model 87 % of the units die
within 40 steps; in the unified model all 512 were dead by step 210 and it predicted each action's
mean for all 8 epochs (a 200-step warm-up only delayed it), and a per-action turn model can die
the same way: the VO study's first ILQR 1x + sensor-noise right model (5,000 pairs, 8 epochs)
stayed a constant predictor (val yaw MAE 4.41 deg, its targets' spread). At ``lr / 10`` the
unified model learns (left / right val yaw MAE 0.035 / 0.036 rad after 5 epochs, where the dead
one stayed at 0.079 / 0.077), and at the quick study's sizes (1,500 pairs, 4 epochs, ILQR 1x +
sensor noise, one training each) the turn models learn where the full rate did not or less:
left val yaw MAE 2.62 deg (full rate 3.12), right 3.10 deg (full rate 4.41: dead), forward about
equal (2.72 / 2.65 deg, x 4.95 / 4.87 cm)."""
ACTION_IDS = {"forward": int(Action.MOVE_FORWARD), "left": int(Action.TURN_LEFT), "right": int(Action.TURN_RIGHT)}
AUGMENTATIONS = ("swap", "flip")
"""The training augmentations of the single-model stages (module docstring); ``augment`` is a
comma-separated subset (canonical order: this one), ``"none"`` for neither. The joint stage uses
neither: its consistency losses already pair every batch with its swapped order."""
NAV_CELL_M = 0.05
AGENT_RADIUS_M = 0.1
LOG_HEADER = ("epoch", "stage", "model", "train_loss", "train_mae_x", "train_mae_z", "train_mae_yaw",
              "val_mae_x", "val_mae_z", "val_mae_yaw", "seconds")


class VOTrainError(PosenoiseError):
    """A VO training run that cannot start or continue (bad stage, missing input models, resume mismatch)."""


def parse_augment(text: str) -> str:
    """The canonical form of an ``augment`` list (``"flip,swap"`` -> ``"swap,flip"``; ``""`` / ``"none"``: ``"none"``).

    Raises:
        VOTrainError: an unknown augmentation (the message lists them).
    """
    items = [a.strip().lower() for a in str(text).split(",") if a.strip()]
    if items in ([], ["none"]):  # "none" only alone (posenoise.config's check of vo.augment is the same rule)
        return "none"
    bad = [a for a in items if a not in AUGMENTATIONS]
    if bad:
        raise VOTrainError(f"unknown augmentation {bad[0]!r}; expected a comma-separated list of "
                           f"{', '.join(AUGMENTATIONS)}, or none", param="augment")
    return ",".join(a for a in AUGMENTATIONS if a in items)


@dataclass(frozen=True)
class TrainSettings:
    """Everything a stage's result depends on (stored in ``train_state.pt``; ``--resume`` checks it).

    Sizes default to the paper's (``VOConfig``); :func:`settings_from_config` fills them from a profile.
    """

    stage: str
    spec: str = "emqa"
    image_hw: tuple[int, int] = (240, 320)
    train_pairs: int = 100_000
    val_pairs: int = 20_000
    epochs: int = 150
    batch_size: int = 128
    lr: float = 2.5e-4
    seed: int = 0
    houses: int = 20
    val_fraction: float = 0.2
    actuation_noise: str | None = None
    base_width: int = 32
    predict_logvar: bool = False
    augment: str = "swap"
    calibrate: bool = True
    hfov_deg: float = 90.0
    scenes_dir: str | None = None
    pairs_dir: str | None = None
    sensor_noise: str | None = None
    camera_height_m: float = CAMERA_HEIGHT_M
    agent_radius_m: float = AGENT_RADIUS_M
    texture_seed: int = 0
    house_stream: str = "vo_houses"
    hidden_lr_scale: float = HIDDEN_LR_SCALE  # the head's hidden layer at lr * this (1: PointNav-VO's one rate)
    pair_episodes: str = "follow"  # how the pair episodes meet the actuation noise (vo_pairs.EPISODE_MODES)
    val_every: int = 1  # the val MAE after every k-th epoch and the last (the models do not depend on it)
    data_seed: int | None = None  # the seed of the data (houses, split, pairs, their sensor noise); None: seed

    def __post_init__(self) -> None:
        if self.stage not in STAGES + (UNIFIED,):
            raise VOTrainError(f"must be one of {', '.join(STAGES + (UNIFIED,))} (or 'all'). Got {self.stage!r}",
                               param="stage")
        get_spec(self.spec)
        for name in ("train_pairs", "val_pairs", "epochs", "batch_size", "houses", "base_width", "val_every"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise VOTrainError(f"{name} must be a positive integer. Got {v!r}")
        if self.data_seed is not None and (isinstance(self.data_seed, bool) or not isinstance(self.data_seed, int)
                                           or self.data_seed < 0):
            raise VOTrainError(f"data_seed must be a non-negative integer or None. Got {self.data_seed!r}")
        if not self.lr > 0:
            raise VOTrainError(f"lr must be > 0. Got {self.lr}")
        if self.houses < 2 and self.scenes_dir is None:
            raise VOTrainError("VO training needs at least 2 houses (train and val are different houses)")
        if self.actuation_noise is not None:
            LoCoBotNoise.parse(self.actuation_noise)  # a bad spec fails here, naming itself
        object.__setattr__(self, "augment", parse_augment(self.augment))
        sensors = parse_sensor_noise(self.sensor_noise)  # likewise
        object.__setattr__(self, "sensor_noise", None if sensors is None else str(sensors))
        for name in ("camera_height_m", "agent_radius_m", "hfov_deg", "hidden_lr_scale"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise VOTrainError(f"{name} must be a positive number. Got {v!r}")
            object.__setattr__(self, name, float(v))
        object.__setattr__(self, "image_hw", check_input_hw(self.image_hw))
        if self.pair_episodes not in EPISODE_MODES:
            raise VOTrainError(f"pair_episodes must be one of {', '.join(EPISODE_MODES)}. Got {self.pair_episodes!r}",
                               param="pair_episodes")

    def sensor_models(self):
        """``(rgb, depth)`` sensor-noise models of ``sensor_noise`` for the renderer (None: clean)."""
        sensors = parse_sensor_noise(self.sensor_noise)
        return (None, None) if sensors is None else sensors.models()

    def trained_on(self) -> dict[str, Any]:
        """What a model file records of its data (the evaluation resamples frames of another camera)."""
        out = {"hfov_deg": self.hfov_deg, "camera_height_m": self.camera_height_m,
               "sensor_noise": self.sensor_noise, "agent_radius_m": self.agent_radius_m,
               "house_stream": self.house_stream, "texture_seed": self.texture_seed}
        return out if self.pair_episodes == "follow" else {**out, "pair_episodes": self.pair_episodes}

    @property
    def pairs_seed(self) -> int:
        """The seed the data is drawn from: ``data_seed``, or ``seed`` when that is None (models of
        several training seeds on one data set: the same ``data_seed``, other ``seed`` values)."""
        return self.seed if self.data_seed is None else self.data_seed

    @property
    def noise(self) -> LoCoBotNoise | None:
        """The actuation noise the pair episodes are driven with (``actuation_noise`` parsed), or None."""
        return None if self.actuation_noise is None else LoCoBotNoise.parse(self.actuation_noise)

    def to_dict(self) -> dict[str, Any]:
        """Every field (``image_hw`` a list). Runs stored before ``hidden_lr_scale`` existed hold no such
        field and trained their per-action stages at the full rate, so they no longer match (a resume
        refuses them, a study stage re-runs)."""
        d = asdict(self)
        d["image_hw"] = list(self.image_hw)
        for name, default in LATE_DEFAULTS.items():  # fields added after records were stored: absent at default
            if d[name] == default:
                del d[name]
        return d

    def data_key(self) -> dict[str, Any]:
        """What the stage's pairs depend on (:data:`DATA_FIELDS`), late fields at their default left out."""
        return {f: getattr(self, f) for f in DATA_FIELDS
                if not (f in LATE_DEFAULTS and getattr(self, f) == LATE_DEFAULTS[f])}


def model_stages(model: str) -> tuple[str, ...]:
    """The stages that train a models directory of kind ``model`` (:data:`MODEL_KINDS`)."""
    if model not in MODEL_KINDS:
        raise VOTrainError(f"unknown VO model kind {model!r}; expected one of {', '.join(MODEL_KINDS)}", param="model")
    return (UNIFIED,) if model == UNIFIED else STAGES


def settings_from_config(cfg: Config, stage: str, *, spec: str = "emqa", actuation_noise: str | None = None,
                         **overrides: Any) -> TrainSettings:
    """Stage settings from a resolved profile (``vo`` section, ``seed``) plus explicit overrides."""
    vo = cfg.vo
    kw: dict[str, Any] = dict(stage=stage, spec=spec, image_hw=(vo.image_height, vo.image_width),
                              train_pairs=vo.train_pairs_per_action, val_pairs=vo.val_pairs_per_action,
                              epochs=vo.joint_epochs if stage == "joint" else vo.epochs,
                              batch_size=vo.batch_size, lr=vo.lr, seed=cfg.seed, houses=vo.houses,
                              actuation_noise=actuation_noise, hfov_deg=cfg.sim.hfov_deg, augment=vo.augment,
                              hidden_lr_scale=vo.hidden_lr_scale, base_width=vo.base_width)
    kw.update({k: v for k, v in overrides.items() if v is not None})
    return TrainSettings(**kw)


# --------------------------------------------------------------------------------------------
# Data
# --------------------------------------------------------------------------------------------


def training_scenes(settings: TrainSettings) -> tuple[list[Scene], list[Scene]]:
    """``(train houses, val houses)``: generated from ``seed_stream(seed, house_stream)`` or loaded."""
    from posenoise.datasets.houses import generate_house
    from posenoise.datasets.jobs import find_scenes
    from posenoise.datasets.scenes import load_scene
    from posenoise.datasets.vo_pairs import split_by_scene

    if settings.scenes_dir is not None:
        scenes = [load_scene(p) for p in find_scenes(settings.scenes_dir)]
        if len(scenes) < 2:
            raise VOTrainError(f"{settings.scenes_dir}: VO training needs at least 2 scenes (train and val)", param="scenes_dir")
    else:
        children = seed_stream(settings.pairs_seed, settings.house_stream).spawn(settings.houses)
        scenes = [generate_house(c, scene_id=f"vo_house_{i:04d}") for i, c in enumerate(children)]
    train, val = split_by_scene(len(scenes), val_fraction=settings.val_fraction, seed=settings.pairs_seed)
    return [scenes[i] for i in train], [scenes[i] for i in val]


DATA_FIELDS = ("spec", "image_hw", "train_pairs", "val_pairs", "seed", "houses", "val_fraction", "actuation_noise",
               "hfov_deg", "scenes_dir", "pairs_dir", "sensor_noise", "camera_height_m", "agent_radius_m",
               "texture_seed", "house_stream", "pair_episodes", "data_seed")  # the settings a stage's pairs depend on


def _data_identity(settings: TrainSettings) -> tuple:
    """The pairs' identity: :data:`DATA_FIELDS` with the seed the data is drawn from
    (:attr:`TrainSettings.pairs_seed`), so that stages of other training seeds on one data set share it."""
    return tuple(settings.pairs_seed if f == "seed" else None if f == "data_seed" else getattr(settings, f)
                 for f in DATA_FIELDS)


def stage_datasets(settings: TrainSettings, actions: Sequence[str], *,
                   cache: dict | None = None) -> dict[str, dict[str, Any]]:
    """``{"train": {action: dataset}, "val": {action: dataset}}`` for the actions a stage reads.

    ``cache``: a dict shared by the stages of one run (:func:`train_all`, or of several runs that
    pass it the same ``data_cache``); datasets of equal :data:`DATA_FIELDS` (the seed being the data's,
    :attr:`TrainSettings.pairs_seed`) are built once and keep their frame caches, so the ``right`` and
    ``joint`` stages do not render again the pairs the ``left`` stage rendered (the same pairs, bit for
    bit), nor does a run of another training seed on the same ``data_seed``.
    """
    if cache is not None:
        key = _data_identity(settings)
        have = cache.setdefault(key, {"train": {}, "val": {}})
        missing = [a for a in actions if a not in have["train"]]
        if missing:
            new = stage_datasets(settings, missing)
            for split in ("train", "val"):
                have[split].update(new[split])
        return {split: {a: have[split][a] for a in actions} for split in ("train", "val")}
    from posenoise.datasets.pair_folders import PairFolderDataset
    from posenoise.datasets.vo_pairs import VOPairDataset

    if settings.pairs_dir is not None:
        out: dict[str, dict[str, Any]] = {"train": {}, "val": {}}
        for split in ("train", "val"):
            for a in actions:
                ds = PairFolderDataset(Path(settings.pairs_dir) / split / a)
                if ds.image_hw != settings.image_hw:
                    raise VOTrainError(f"{ds.path}: pairs of {ds.image_hw} (H, W) images; this run trains on "
                                       f"{settings.image_hw} (set vo.image_height / vo.image_width)")
                _check_folder_source(ds, settings)
                out[split][a] = ds
        return out
    noise = settings.noise
    rgb_noise, depth_noise = settings.sensor_models()
    train_scenes, val_scenes = training_scenes(settings)
    out = {"train": {}, "val": {}}
    for split, scenes, n, salt in (("train", train_scenes, settings.train_pairs, 0),
                                   ("val", val_scenes, settings.val_pairs, 1)):
        grids = [build_navgrid(s, cell_size_m=NAV_CELL_M, agent_radius_m=settings.agent_radius_m) for s in scenes]
        for a in actions:
            seed = int(seed_stream(settings.pairs_seed, f"vo_pairs:{split}:{a}").generate_state(1)[0]) + salt
            out[split][a] = VOPairDataset(scenes, action=a, spec=settings.spec, num_pairs=n,
                                          image_hw=settings.image_hw, seed=seed, noise=noise, grids=grids,
                                          hfov_deg=settings.hfov_deg, camera_height_m=settings.camera_height_m,
                                          texture_seed=settings.texture_seed, rgb_noise=rgb_noise,
                                          depth_noise=depth_noise, cache_frames=True,
                                          episodes=settings.pair_episodes)
    return out


def _check_folder_source(ds, settings: TrainSettings) -> None:
    """A pair folder must hold the data the settings describe (a model file records ``trained_on``
    from the settings, and evaluation resamples frames by it). Folders written before these fields
    were recorded are taken as they are."""
    source = getattr(ds, "source", {})
    for key, want in settings.trained_on().items():
        if key in source and source[key] != want:
            raise VOTrainError(f"{ds.path}: pairs with {key} {source[key]!r}; these settings train with {want!r} "
                               f"(give the same set-up and noise as when the folder was written)")


def _batch(ds, idx: np.ndarray) -> tuple[Tensor, Tensor, Tensor]:
    if hasattr(ds, "batch"):
        return ds.batch(idx)
    items = [ds[int(i)] for i in idx]
    x = torch.stack([it[0] for it in items])
    t = torch.stack([it[1] for it in items])
    a = torch.tensor([it[2] for it in items], dtype=torch.int64)
    return x, t, a


def _rng(settings: TrainSettings, what: str, epoch: int) -> np.random.Generator:
    return np.random.default_rng(seed_stream(settings.seed, f"vo_{what}:{settings.stage}:{epoch}"))


# --------------------------------------------------------------------------------------------
# Models, losses, evaluation
# --------------------------------------------------------------------------------------------


def _new_model(settings: TrainSettings, target_mean: np.ndarray | dict[int, np.ndarray]) -> VOModel:
    """A fresh model (seeded per stage) whose output starts at ``target_mean`` (small output gain:
    :data:`posenoise.vo.model.OUTPUT_GAIN`), so the first steps learn the motion, not the offset.
    For the unified stage ``target_mean`` is per action id (its per-action offsets start there)."""
    init = torch_generator(seed_stream(settings.seed, f"vo_init:{settings.stage}"))
    unified = settings.stage == UNIFIED
    model = VOModel(settings.image_hw, base_width=settings.base_width, predict_logvar=settings.predict_logvar,
                    generator=init, action_embedding=ACTION_EMBEDDING_DIM if unified else 0)
    if unified:
        model.set_action_offsets(target_mean)
    else:
        model.set_output_bias(target_mean)
    return model


def _targets(ds) -> np.ndarray:
    """``(N, 3)`` float64 targets of a pair dataset (rendered or folder), read without rendering."""
    return np.asarray(ds.pairs.delta if hasattr(ds, "pairs") else ds.delta, dtype=np.float64)


def _loss(model: VOModel, x: Tensor, target: Tensor, action: Tensor | None = None,
          precision: Precision | None = None) -> tuple[Tensor, Tensor]:
    """The loss (float32 whatever the autocast dtype of the forward pass) and the predicted deltas."""
    with precision.autocast() if precision is not None else contextlib.nullcontext():
        out = model(x) if action is None else model(x, action)
    delta = out.delta.float()
    if out.logvar is not None:
        return gaussian_nll_loss(delta, out.logvar.float(), target), delta
    return regression_loss(delta, target), delta


def _runtime(runtime: Runtime | None) -> Runtime:
    return runtime if runtime is not None else Runtime.create("cpu")


@torch.no_grad()
def evaluate_mae(model: VOModel, ds, *, batch_size: int = 128, runtime: Runtime | None = None) -> np.ndarray:
    """Per-axis mean absolute error ``(3,)`` (m, m, rad) of ``model`` on every pair of ``ds`` (over
    data-parallel processes: each its share of the pairs, the sums added)."""
    rt = _runtime(runtime)
    model.eval()
    share = rt.share(len(ds))
    total = np.zeros(3)
    for start in range(share.start, share.stop, batch_size):
        x, t, _ = _batch(ds, np.arange(start, min(start + batch_size, share.stop)))
        x, t = to_device((x, t), rt.device)
        with rt.precision.autocast():
            delta = model(x).delta.float()
        total += (delta - t).abs().sum(dim=0).double().cpu().numpy()
    return np.asarray(rt.total(total.tolist()) if rt.parallel.active else total) / len(ds)


@torch.no_grad()
def calibrate_output_bias(model: VOModel, ds, *, batch_size: int = 128, runtime: Runtime | None = None) -> list[float]:
    """Set the output bias of the delta to its least-squares value on ``ds`` (eval mode); returns the shift.

    With the other weights fixed, the bias that minimises the summed per-axis MSE over ``ds`` is the
    current bias plus the mean residual ``mean(target - prediction)``. Why (measured on the quick profile): with
    few optimiser steps Adam's updates of the output bias are a random walk of about ``lr`` per step
    (the gradient signal of a millimetre bias is far below the per-sample noise), which left the
    quick-profile turn models 0.3-0.55 degrees off per step in eval mode, a pure bias; this closed-form
    correction cut the val yaw MAE 30-57x. Not in PointNav-VO (whose 150 GPU epochs average it out).
    """
    rt = _runtime(runtime)
    model.eval()
    share = rt.share(len(ds))
    total = torch.zeros(3, dtype=torch.float64)
    for start in range(share.start, share.stop, batch_size):
        x, t, _ = _batch(ds, np.arange(start, min(start + batch_size, share.stop)))
        x, t = to_device((x, t), rt.device)
        with rt.precision.autocast():
            delta = model(x).delta.float()
        total += (t - delta).double().sum(dim=0).cpu()
    if rt.parallel.active:
        total = torch.tensor(rt.total(total), dtype=torch.float64)
    shift = total / len(ds)
    offset = model.output_offset()  # the output bias; a unified model's row of this action
    offset += shift.to(device=offset.device, dtype=offset.dtype)
    return shift.tolist()


def _evaluated(settings: TrainSettings, models: dict[str, VOModel]) -> list[tuple[str, Any]]:
    """``(action, model)`` of what a stage is validated (and calibrated) on: its models by name, or the
    unified model bound to each action."""
    if settings.stage == UNIFIED:
        return [(a, ActionBound(models[UNIFIED], ACTION_IDS[a])) for a in STAGE_ACTIONS[UNIFIED]]
    return list(models.items())


# --------------------------------------------------------------------------------------------
# Run state
# --------------------------------------------------------------------------------------------


@dataclass
class StageResult:
    """What a finished stage returns: its directory, the model files and the last epoch's val MAE."""

    path: Path
    models: dict[str, Path]
    val_mae: dict[str, list[float]]
    history: list[dict[str, Any]] = field(default_factory=list)
    seconds: float = 0.0


def _write_log(run, history: list[dict[str, Any]]) -> None:
    """``log.csv``, by the process holding ``run`` (rank 0; None on the others)."""
    if run is not None:
        run.write_csv("log.csv", LOG_HEADER, [[row[k] for k in LOG_HEADER] for row in history])


def _joint_models(settings: TrainSettings, models_dir: Path) -> dict[str, VOModel]:
    """The joint stage's starting models: the ``left`` and ``right`` runs' (checked before any data is made)."""
    out = {}
    for a in ("left", "right"):
        path = models_dir / a / "model.pt"
        if not path.is_file():
            raise VOTrainError(f"the joint stage starts from the left and right models: {path} is missing "
                               f"(train the {a} stage into {models_dir} first)")
        model, meta = load_model(path, action=a, input_hw=settings.image_hw, spec=settings.spec)
        if meta.get("actuation_noise") != settings.actuation_noise:
            raise VOTrainError(f"{path}: trained with actuation noise {meta.get('actuation_noise')!r}, this joint run "
                               f"uses {settings.actuation_noise!r}")
        out[a] = model
    return out


def train_stage(settings: TrainSettings, models_dir: str | os.PathLike, *, resume: bool = False,
                force: bool = False, progress: bool = True,
                on_step: Callable[[int, int], None] | None = None, data_cache: dict | None = None,
                workers: int = 0, runtime: Runtime | None = None, tensorboard: bool = True) -> StageResult:
    """Train one stage into ``models_dir/<stage>`` (see the module docstring).

    Args:
        settings: the stage and its sizes.
        models_dir: the models directory (the joint stage reads ``left/model.pt`` and ``right/model.pt``).
        resume: continue from ``train_state.pt`` (its settings must equal ``settings``).
        force: start over in a directory that holds an earlier run.
        progress: show the stage's progress (:func:`posenoise.progress.progress_bar`).
        on_step: called as ``on_step(epoch, step)`` after every optimiser step (tests use it to
            interrupt a run).
        data_cache: shared between stages by :func:`train_all` (see :func:`stage_datasets`).
        workers: DataLoader worker processes that read and augment the batches ahead of the model
            step (:func:`batches`); only with a pair folder (``pairs_dir``), else 0. The batches,
            and so the weights, are the same for any count.
        runtime: where the steps run (:class:`posenoise.training.Runtime`: a device, mixed precision on
            CUDA, data-parallel processes under torchrun; None: one process on the CPU). Over N
            processes each takes its share of every batch of ``batch_size`` and only rank 0 writes.
        tensorboard: write the epochs' scalars as TensorBoard events under ``<stage>/tensorboard``.

    Raises:
        VOTrainError / VOCheckpointError / RunError: see the messages; nothing existing is
            overwritten without ``force`` or ``resume``.
    """
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 0:
        raise VOTrainError(f"workers must be an integer >= 0. Got {workers!r}")
    if workers and settings.pairs_dir is None:
        raise VOTrainError("DataLoader workers read pair folders: train from a pair folder (pairs_dir) to use them; "
                           "rendered pairs keep their frame cache in the main process", param="workers")
    if settings.pairs_dir is not None and not Path(settings.pairs_dir).is_dir():
        raise VOTrainError(f"{settings.pairs_dir}: no such pair folder (write one with 'posenoise vo pairs')",
                           param="pairs_dir")
    rt = _runtime(runtime)
    progress = progress and rt.is_main
    root = Path(models_dir)
    out = root / settings.stage
    state = _resume_state(settings, out, resume=resume, force=force)                       # 1. what to continue
    # every process has read the state when rank 0 opens the run; its failure stops them all
    run = rt.main_only(lambda: open_run(out, experiment=f"vo_train_{settings.stage}", force=force or resume,
                                        **settings.to_dict()))
    t0 = time.perf_counter()
    actions = STAGE_ACTIONS[settings.stage]
    data = stage_datasets(settings, actions, cache=data_cache)                            # 2. the pairs
    start = _start(settings, root, data, state, rt)                                       # 3. models, optimiser
    models, optimizer, dropout, history = start.models, start.optimizer, start.dropout, start.history
    events = EventLog(out, enabled=tensorboard and rt.is_main)
    events = events.fresh() if state is None else events  # a run started over drops the old curves
    for epoch in range(start.epoch, settings.epochs):                                     # 4. epochs, checkpointed
        te = time.perf_counter()
        stats = _run_epoch(settings, models, optimizer, data["train"], actions, epoch, progress, on_step, workers, rt)
        history += _epoch_rows(settings, models, data["val"], epoch, stats, te, rt)
        if rt.is_main:
            save_archive(rt.save_state({"format": STATE_FORMAT, "version": STATE_VERSION, "settings": settings.to_dict(),
                                        "epoch": epoch + 1, "models": {n: m.state_dict() for n, m in models.items()},
                                        "optimizer": optimizer.state_dict(), "dropout_rng": dropout.get_state(),
                                        "history": history}), out / "train_state.pt")
            _write_log(run, history)
        _epoch_events(events, history, epoch + 1, optimizer, stats, time.perf_counter() - te)
    calibration = _calibrate(settings, models, data, history, rt) if settings.calibrate else {}  # 5. output bias
    files = _save_models(settings, models, out, run)                                      # 6. the models
    _write_log(run, history)
    for r in (r for r in history if r["model"].endswith("+calibrated")):
        events.add({k: r[k] for k in ("val_mae_x", "val_mae_z", "val_mae_yaw")}, settings.epochs, prefix=r["model"])
    events.close()
    last = {}
    for r in history:  # the last row of each model: after calibration, when it ran
        last[r["model"].removesuffix("+calibrated")] = [r["val_mae_x"], r["val_mae_z"], r["val_mae_yaw"]]
    seconds = time.perf_counter() - t0
    if run is not None:
        run.write_results([{"model": n, "file": files[n].name, "val_mae_x": v[0], "val_mae_z": v[1], "val_mae_yaw": v[2],
                            "calibration_offset": calibration.get(n)} for n, v in last.items()], stage=settings.stage,
                          seconds_this_session=round(seconds, 1), **_where(rt))
    rt.parallel.barrier()  # the files exist when any process returns
    return StageResult(out, files, last, history, seconds)


def _where(rt: Runtime) -> dict[str, Any]:
    """Where a stage trained, for its results: device, processes, precision."""
    return {"device": str(rt.device), "processes": rt.parallel.world, "precision": rt.precision.describe()}


def _save_models(settings: TrainSettings, models: dict[str, VOModel], out: Path, run) -> dict[str, Path]:
    """The stage's model files (written by the process holding ``run``, rank 0; the others get the paths)."""
    files = {}
    for name, m in models.items():
        fname = "model.pt" if settings.stage != "joint" else f"{name}.pt"
        files[name] = out / fname
        if run is not None:
            save_archive(model_record(m, action="all" if name == UNIFIED else name, spec=settings.spec,
                                      actuation_noise=settings.actuation_noise, epochs=settings.epochs,
                                      trained_on=settings.trained_on()), run.artifact(fname))
    if settings.stage == UNIFIED:  # one file for every action
        files = {a: files[UNIFIED] for a in STAGE_ACTIONS[UNIFIED]}
    return files


def _run_epoch(settings: TrainSettings, models: dict[str, VOModel], optimizer, train: dict[str, Any],
               actions: list[str], epoch: int, progress: bool, on_step, workers: int, rt: Runtime) -> dict:
    """One epoch of the stage's kind (joint, unified or single-model); its per-model statistics."""
    if settings.stage == "joint":
        return _joint_epoch(settings, models, optimizer, train, epoch, progress, on_step, workers, rt)
    if settings.stage == UNIFIED:
        return _unified_epoch(settings, models[UNIFIED], optimizer, train, epoch, progress, on_step, workers, rt)
    return train_epoch(settings, models[settings.stage], optimizer, train, actions, epoch, progress, on_step,
                       workers, rt)


def _epoch_events(events: EventLog, history: list[dict[str, Any]], epoch: int, optimizer, stats: dict,
                  seconds: float) -> None:
    """TensorBoard: each model's row of this epoch (train loss and MAE, val MAE), the learning rate and
    the epoch's training samples per second (validation included in the time)."""
    for r in (r for r in history if r["epoch"] == epoch and not r["model"].endswith("+calibrated")):
        events.add({k: v for k, v in r.items() if k != "seconds"}, epoch, prefix=r["model"])
    samples = sum(v.get("samples", 0) for v in stats.values())
    events.add({"lr": optimizer.param_groups[0]["lr"], "samples_per_s": samples / seconds if seconds > 0 else 0.0},
               epoch, prefix="train")


STAGE_ACTIONS = {"forward": ["forward"], "left": ["left", "right"], "right": ["right", "left"],
                 "joint": ["left", "right"], UNIFIED: ["forward", "left", "right"]}
"""The pair datasets each stage reads: its own action, plus the other turn for the turn stages (swapped
into this one by the geometric-invariance augmentation)."""


def _resume_state(settings: TrainSettings, out: Path, *, resume: bool, force: bool) -> dict | None:
    """The ``train_state.pt`` to continue from (``resume``), or None; refuses what would lose work."""
    state_path = out / "train_state.pt"
    if not resume:
        if state_path.is_file() and not force:
            raise RunError(f"{out}: holds a training run (train_state.pt); pass `resume` to continue it or "
                           f"`force` to start over", param="out")
        return None
    if not state_path.is_file():
        raise VOTrainError(f"{state_path} does not exist (nothing to resume; drop `resume`)", param="resume")
    state = load_archive(state_path, fmt=STATE_FORMAT, version=STATE_VERSION, what="VO training state")
    if state.get("settings") != settings.to_dict():
        diff = sorted(k for k, v in settings.to_dict().items() if state.get("settings", {}).get(k) != v)
        raise VOTrainError(f"{state_path} was written with other settings ({', '.join(diff)} differ); "
                           f"resume with the same profile and options, or start over with `force`", param="resume")
    if (out / "results.json").is_file():
        raise VOTrainError(f"{out} already holds a finished run (results.json); nothing to resume", param="resume")
    return state


@dataclass(eq=False)
class StageStart:
    """Step 3 of :func:`train_stage`: the models (by action), their optimiser, the dropout generator,
    the log so far and the first epoch to run."""

    models: dict[str, VOModel]
    optimizer: torch.optim.Optimizer
    dropout: torch.Generator
    history: list[dict[str, Any]]
    epoch: int


def _start(settings: TrainSettings, root: Path, data: dict, state: dict | None, rt: Runtime) -> StageStart:
    """Fresh models, optimiser and generator (the joint stage starts from the turn models), or those
    of ``state``; the models on ``rt``'s device (drawn on the CPU, so every device starts alike), their
    input normalisers merging the global batch's statistics over data-parallel processes."""
    models = _joint_models(settings, root) if settings.stage == "joint" else {}
    if settings.stage == UNIFIED:
        models = {UNIFIED: _new_model(settings, {ACTION_IDS[a]: _targets(data["train"][a]).mean(axis=0)
                                                 for a in STAGE_ACTIONS[UNIFIED]})}
    if not models:
        models = {settings.stage: _new_model(settings, _targets(data["train"][settings.stage]).mean(axis=0))}
    for m in models.values():
        m.to(rt.device)
        for norm in (n for n in m.modules() if isinstance(n, RunningNormalizer)):
            norm.reduce = rt.parallel.moments if rt.parallel.active else None
    optimizer = torch.optim.Adam(_param_groups(settings, models), lr=settings.lr)
    dropout = torch_generator(seed_stream(settings.seed, f"vo_dropout:{settings.stage}"))
    for m in models.values():
        use_generator(m, dropout)
    if state is None:
        return StageStart(models, optimizer, dropout, [], 0)
    for name, m in models.items():
        m.load_state_dict(state["models"][name])
    optimizer.load_state_dict(state["optimizer"])
    dropout.set_state(state["dropout_rng"])
    return StageStart(models, optimizer, dropout, list(state["history"]), int(state["epoch"]))


def _param_groups(settings: TrainSettings, models: dict[str, VOModel]) -> list[dict[str, Any]]:
    """Adam's parameter groups: every parameter at ``lr``, the hidden head layer at
    ``lr * settings.hidden_lr_scale`` (one group when that is 1; :data:`HIDDEN_LR_SCALE`: why)."""
    params = [p for m in models.values() for p in m.parameters()]
    scale = settings.hidden_lr_scale
    if scale == 1.0:
        return [{"params": params}]
    hidden = {id(p) for m in models.values() for p in m.head[2].parameters()}  # Linear(flat (+ E) -> 512)
    return [{"params": [p for p in params if id(p) not in hidden]},
            {"params": [p for p in params if id(p) in hidden], "lr": settings.lr * scale}]


def _epoch_rows(settings: TrainSettings, models: dict[str, VOModel], val_data: dict, epoch: int, stats: dict,
                t_start: float, rt: Runtime) -> list[dict]:
    """The log rows of epoch ``epoch`` (0-based), one per evaluated model: the val MAE after every
    ``val_every``-th epoch and the last, NaN between (eval mode draws nothing and updates nothing, so
    skipping it leaves the weights as they are)."""
    validate = (epoch + 1) % settings.val_every == 0 or epoch + 1 == settings.epochs
    rows = []
    for name, m in _evaluated(settings, models):
        val = evaluate_mae(m, val_data[name], batch_size=settings.batch_size, runtime=rt) if validate \
            else (float("nan"),) * 3
        rows.append(_history_row(settings, epoch + 1, name, stats.get(name), val, time.perf_counter() - t_start))
    return rows


def _history_row(settings: TrainSettings, epoch: int, model: str, stats: dict | None, val, seconds: float) -> dict:
    """One row of ``train_log.csv``: the epoch's training loss and MAE (NaN: none) and the val MAE."""
    nan = float("nan")
    loss, mae = (nan, (nan, nan, nan)) if stats is None else (stats["loss"], stats["mae"])
    return {"epoch": epoch, "stage": settings.stage, "model": model, "train_loss": loss, "train_mae_x": mae[0],
            "train_mae_z": mae[1], "train_mae_yaw": mae[2], "val_mae_x": float(val[0]), "val_mae_z": float(val[1]),
            "val_mae_yaw": float(val[2]), "seconds": round(seconds, 3)}


def _calibrate(settings: TrainSettings, models: dict, data: dict, history: list[dict], rt: Runtime) -> dict:
    """Recalibrate each model's output bias in closed form; adds the val MAE of the models as saved."""
    calibration = {name: calibrate_output_bias(m, data["train"][name], batch_size=settings.batch_size, runtime=rt)
                   for name, m in _evaluated(settings, models)}
    for name, m in _evaluated(settings, models):
        val = evaluate_mae(m, data["val"][name], batch_size=settings.batch_size, runtime=rt)
        history.append(_history_row(settings, settings.epochs, f"{name}+calibrated", None, val, 0.0))
    return calibration


def _optimise(optimizer, loss: Tensor, bar, progress: bool, on_step, epoch: int, step: int, rt: Runtime) -> None:
    """One Adam step on ``loss`` (:meth:`Runtime.step`), then the progress bar and the ``on_step`` hook."""
    rt.step(optimizer, loss)
    bar.update()
    if progress:
        bar.set_postfix(loss=f"{float(loss.detach()):.2e}")
    if on_step is not None:
        on_step(epoch, step)


def _mirror_some(x: Tensor, t: Tensor, a: Tensor, which: Tensor) -> tuple[Tensor, Tensor]:
    """``(x, t)`` with the rows flagged in ``which (B,) bool`` left/right mirrored (:func:`mirror_pairs`)."""
    if not which.any():
        return x, t
    xm, tm, _ = mirror_pairs(x, t, a)
    return torch.where(which[:, None, None, None], xm, x), torch.where(which[:, None], tm, t)


class _Steps(torch.utils.data.Dataset):
    """The batches of one epoch as a dataset: item ``k`` is ``make(k)`` (a pure function of the step)."""

    def __init__(self, make: Callable[[int], Any], steps: int) -> None:
        self.make, self.steps = make, steps

    def __len__(self) -> int:
        return self.steps

    def __getitem__(self, k: int) -> Any:
        return self.make(k)


def batches(make: Callable[[int], Any], steps: int, workers: int = 0, pin: bool = False):
    """``make(0), make(1), ...`` in order: made here when they are needed (``workers = 0``), or by that many
    DataLoader worker processes ahead of the model step (forked, so ``make`` and the datasets it reads
    travel without pickling; a pair folder reopens its shards per process). The same batches either way:
    ``make`` draws nothing at random (the epoch's order and augmentation choices are drawn before).
    ``pin``: the workers' batches in pinned memory (training on CUDA: copied to the GPU asynchronously)."""
    if workers == 0:
        return (make(k) for k in range(steps))
    import multiprocessing

    return iter(torch.utils.data.DataLoader(_Steps(make, steps), batch_size=None, shuffle=False, num_workers=workers,
                                            prefetch_factor=2, pin_memory=pin,
                                            multiprocessing_context=multiprocessing.get_context("fork")))


def train_epoch(settings: TrainSettings, model: VOModel, optimizer, train: dict[str, Any], actions: list[str],
                  epoch: int, progress: bool, on_step, workers: int = 0,
                  runtime: Runtime | None = None) -> dict[str, dict[str, Any]]:
    """One epoch of a single-model stage: own pairs, plus (turns) the other turn swapped or mirrored."""
    own = train[actions[0]]
    entries = [(0, i) for i in range(len(own))]
    augment = settings.augment.split(",")
    swap, flip = "swap" in augment, "flip" in augment
    if len(actions) > 1 and (swap or flip):
        entries += [(1, i) for i in range(len(train[actions[1]]))]
    order = _rng(settings, "order", epoch).permutation(len(entries))
    mirror_draw = _rng(settings, "mirror", epoch).random(len(entries)) < 0.5
    rt = _runtime(runtime)
    model.train()
    total_loss, total_abs, seen = 0.0, torch.zeros(3, dtype=torch.float64), 0
    steps = math.ceil(len(entries) / settings.batch_size)

    def make(step: int) -> tuple[Tensor, Tensor]:
        sel = order[step * settings.batch_size:(step + 1) * settings.batch_size]
        xs, ts = [], []
        for src in (0, 1):
            pick = [j for j in sel if entries[j][0] == src]
            if not pick:
                continue
            ds = train[actions[src]]
            x, t, a = _batch(ds, np.array([entries[j][1] for j in pick]))
            # mirrored: with flip and swap, half of them (drawn per epoch); with flip alone, the other
            # turn's pairs all (mirroring is then the only way to make them this turn's)
            m = torch.tensor([bool(flip and (mirror_draw[j] or (src == 1 and not swap))) for j in pick])
            if src == 1:  # the other turn, made into this one: swapped or mirrored
                xs_, ts_, _ = swap_pairs(x, t, a)
                xm, tm = _mirror_some(x, t, a, m)
                x, t = torch.where(m[:, None, None, None], xm, xs_), torch.where(m[:, None], tm, ts_)
            elif actions[0] == "forward":  # a mirrored forward step is a forward step
                x, t = _mirror_some(x, t, a, m)
            xs.append(x)
            ts.append(t)
        return (xs[0], ts[0]) if len(xs) == 1 else (torch.cat(xs), torch.cat(ts))

    # one bar per stage: its count runs over all epochs, so the time left is the stage's
    bar = progress_bar(total=settings.epochs * steps, initial=epoch * steps, enabled=progress, leave=False,
                       desc=f"VO {settings.stage} epoch {epoch + 1}/{settings.epochs}")
    # batches are made when needed: a background thread making the next one during the model's step
    # oversubscribed 2 cores (vo bench ratio 0.887-0.949 with it, 0.908-0.939 without)
    for step, (x, t) in enumerate(batches(make, steps, workers, rt.device.type == "cuda")):
        n = x.shape[0]
        x, t = rt.local(n, x, t)
        with sharded_rows([model], rt.parallel, n):
            loss, pred = _loss(model, x, t, precision=rt.precision)
        loss, part = rt.share_loss(loss, x.shape[0], n, pred)
        total_loss += part
        total_abs += (pred.detach() - t).abs().sum(dim=0).double().cpu()
        seen += x.shape[0]
        _optimise(optimizer, loss, bar, progress, on_step, epoch, step, rt)
    bar.close()
    if rt.parallel.active:
        total_loss, seen, *rest = rt.total([total_loss, seen, *total_abs.tolist()])
        total_abs = torch.tensor(rest, dtype=torch.float64)
    return {settings.stage: {"loss": total_loss / seen, "mae": (total_abs / seen).tolist(), "samples": int(seen)}}


def _unified_epoch(settings: TrainSettings, model: VOModel, optimizer, train: dict[str, Any], epoch: int,
                   progress: bool, on_step, workers: int = 0, rt: Runtime | None = None) -> dict[str, dict[str, Any]]:
    """One epoch of the action-embedding model over every action's pairs, the action an input.

    Augmentations (``augment``): ``swap`` swaps each turn pair's observation order with probability
    1/2 (a swapped left turn is a right turn with the inverse target: the model sees it as one);
    ``flip`` mirrors each pair with probability 1/2 (left <-> right); both may apply to one pair.
    Per-action statistics are reported by the action each sample shows after augmentation."""
    names = STAGE_ACTIONS[UNIFIED]
    entries = [(k, i) for k, a in enumerate(names) for i in range(len(train[a]))]
    order = _rng(settings, "order", epoch).permutation(len(entries))
    augment = settings.augment.split(",")
    mirror_draw = _rng(settings, "mirror", epoch).random(len(entries)) < 0.5
    swap_draw = _rng(settings, "swap", epoch).random(len(entries)) < 0.5
    model.train()
    sums = {a: {"loss": 0.0, "abs": torch.zeros(3, dtype=torch.float64), "n": 0} for a in names}
    steps = math.ceil(len(entries) / settings.batch_size)

    def make(step: int) -> tuple[Tensor, Tensor, Tensor]:
        sel = order[step * settings.batch_size:(step + 1) * settings.batch_size]
        xs, ts, acts = [], [], []
        for k, name in enumerate(names):
            pick = [j for j in sel if entries[j][0] == k]
            if not pick:
                continue
            x, t, a = _batch(train[name], np.array([entries[j][1] for j in pick]))
            if "swap" in augment and name != "forward":
                sw = torch.tensor([bool(swap_draw[j]) for j in pick])
                xs_, ts_, as_ = swap_pairs(x, t, a)
                x, t = torch.where(sw[:, None, None, None], xs_, x), torch.where(sw[:, None], ts_, t)
                a = torch.where(sw, as_, a)
            if "flip" in augment:
                m = torch.tensor([bool(mirror_draw[j]) for j in pick])
                xm, tm, am = mirror_pairs(x, t, a)
                x, t, a = (torch.where(m[:, None, None, None], xm, x), torch.where(m[:, None], tm, t),
                           torch.where(m, am, a))
            xs.append(x)
            ts.append(t)
            acts.append(a)
        return torch.cat(xs), torch.cat(ts), torch.cat(acts)

    bar = progress_bar(total=settings.epochs * steps, initial=epoch * steps, enabled=progress, leave=False,
                       desc=f"VO unified epoch {epoch + 1}/{settings.epochs}")
    rt = _runtime(rt)
    for step, (x, t, a) in enumerate(batches(make, steps, workers, rt.device.type == "cuda")):
        n = x.shape[0]
        x, t, a = rt.local(n, x, t, a)
        with sharded_rows([model], rt.parallel, n):
            loss, pred = _loss(model, x, t, a, precision=rt.precision)
        loss, _ = rt.share_loss(loss, x.shape[0], n, pred)
        err = (pred.detach() - t).abs().double().cpu()
        per_sample = ((pred.detach() - t) ** 2).sum(dim=1).double().cpu()  # each sample's share of the regression loss
        a = a.cpu()
        for name in names:
            sel = a == ACTION_IDS[name]
            s = sums[name]
            s["loss"] += float(per_sample[sel].sum())
            s["abs"] += err[sel].sum(dim=0)
            s["n"] += int(sel.sum())
        _optimise(optimizer, loss, bar, progress, on_step, epoch, step, rt)
    bar.close()
    return _epoch_stats(sums, rt)


def _epoch_stats(sums: dict[str, dict[str, Any]], rt: Runtime) -> dict[str, dict[str, Any]]:
    """Per-model ``{"loss", "mae", "samples"}`` of an epoch from per-process sums (added over the processes)."""
    if rt.parallel.active:
        flat = rt.total([v for s in sums.values() for v in (s["loss"], s["n"], *s["abs"].tolist())])
        for k, s in enumerate(sums.values()):
            row = flat[5 * k:5 * k + 5]
            s["loss"], s["n"], s["abs"] = row[0], int(row[1]), torch.tensor(row[2:], dtype=torch.float64)
    return {n: {"loss": s["loss"] / max(s["n"], 1), "mae": (s["abs"] / max(s["n"], 1)).tolist(), "samples": s["n"]}
            for n, s in sums.items()}


def _joint_epoch(settings: TrainSettings, models: dict[str, VOModel], optimizer, train: dict[str, Any], epoch: int,
                 progress: bool, on_step, workers: int = 0, rt: Runtime | None = None) -> dict[str, dict[str, Any]]:
    """One epoch of the joint left/right fine-tune with the consistency losses."""
    left, right = train["left"], train["right"]
    order_l = _rng(settings, "order_left", epoch).permutation(len(left))
    order_r = _rng(settings, "order_right", epoch).permutation(len(right))
    half = max(1, settings.batch_size // 2)
    steps = math.ceil(max(len(left), len(right)) / half)
    for m in models.values():
        m.train()
    sums = {n: {"loss": 0.0, "abs": torch.zeros(3, dtype=torch.float64), "n": 0} for n in ("left", "right")}
    plan = (("left", "right", left, order_l), ("right", "left", right, order_r))

    def make(step: int) -> list:
        out = []
        for name, other, ds, order in plan:
            idx = order[(step * half) % len(ds):][:half]
            out.append(_batch(ds, idx)[:2] if idx.size else None)
        return out

    bar = progress_bar(total=settings.epochs * steps, initial=epoch * steps, enabled=progress, leave=False,
                       desc=f"VO joint epoch {epoch + 1}/{settings.epochs}")
    rt = _runtime(rt)
    pair = list(models.values())
    for step, made in enumerate(batches(make, steps, workers, rt.device.type == "cuda")):
        loss = torch.zeros((), device=rt.device)
        for (name, other, _, _), b in zip(plan, made):
            if b is None:
                continue
            n = b[0].shape[0]
            x, t = rt.local(n, *b)
            with sharded_rows(pair, rt.parallel, n):
                l_fwd, p_fwd = _loss(models[name], x, t, precision=rt.precision)
                l_bwd, p_bwd = _loss(models[other], swap_frames(x), swap_targets(t), precision=rt.precision)
            part = l_fwd + l_bwd + rotation_consistency_loss(p_fwd, p_bwd) + position_consistency_loss(p_fwd, p_bwd)
            part, part_sum = rt.share_loss(part, x.shape[0], n, p_fwd + p_bwd)
            loss = loss + part
            s = sums[name]
            s["loss"] += part_sum
            s["abs"] += (p_fwd.detach() - t).abs().sum(dim=0).double().cpu()
            s["n"] += x.shape[0]
        _optimise(optimizer, loss, bar, progress, on_step, epoch, step, rt)
    bar.close()
    return _epoch_stats(sums, rt)


def train_all(settings_for: Callable[[str], TrainSettings], models_dir: str | os.PathLike, *,
              stages: Sequence[str] = STAGES, resume: bool = False, force: bool = False,
              progress: bool = True, workers: int = 0, runtime: Runtime | None = None,
              tensorboard: bool = True, data_cache: dict | None = None) -> list[StageResult]:
    """Run ``stages`` in order into one models directory (``--action all``); ``workers``, ``runtime``,
    ``tensorboard``: see :func:`train_stage`.

    With ``resume``, finished stages (``results.json`` present) are skipped and an interrupted one
    continues from its ``train_state.pt``. ``data_cache``: the pair datasets of earlier runs
    (:func:`stage_datasets`; by default a new one, shared by this run's stages only).
    """
    results = []
    cache: dict = {} if data_cache is None else data_cache  # pair datasets (and frame caches) for every stage
    for stage in stages:
        settings = settings_for(stage)
        out = Path(models_dir) / stage
        if resume and (out / "results.json").is_file():
            continue
        results.append(train_stage(settings, models_dir, resume=resume and (out / "train_state.pt").is_file(),
                                   force=force, progress=progress, data_cache=cache, workers=workers,
                                   runtime=runtime, tensorboard=tensorboard))
    return results


def read_log(path: str | os.PathLike) -> list[dict[str, str]]:
    """The rows of a ``log.csv``."""
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))

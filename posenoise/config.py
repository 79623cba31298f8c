"""Configuration: dataclasses, the profiles smoke | quick | paper, YAML files and ``--set`` overrides.

The dataclass defaults are the papers' sizes (EMQA, SMNet, PointNav-VO; each section says which), so each fact lives here once; a profile
is a YAML file of overrides in ``posenoise/configs/`` that scales them down (``smoke`` for tests
and CI, ``quick`` for the README's main job on a 2-core laptop). Resolution order::

    defaults (paper) <- profile YAML <- user YAML (--config FILE) <- --set key=value

Every key is checked: an unknown key, a value of the wrong type or an impossible value raises
:class:`ConfigError` naming the key. Sections are added by the issues that consume them.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import types
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, get_type_hints

import yaml

from posenoise.errors import PosenoiseError

__all__ = [
    "ConfigError",
    "PROFILES",
    "SimConfig",
    "VOConfig",
    "MemoryConfig",
    "EgoConfig",
    "QAConfig",
    "StudyConfig",
    "Fig8Config",
    "Table1Config",
    "RuntimeConfig",
    "FIG8_FACTORS",
    "crop_cells_for",
    "Config",
    "load_config",
    "config_to_dict",
    "computed_config",
    "config_from_dict",
    "apply_overrides",
    "profile_path",
    "seed_stream",
]

PROFILES = ("smoke", "quick", "fig8", "paper")


def seed_stream(seed: int, name: str):
    """An independent random stream for one purpose (``"tours"``, ``"noise"``...) of a user seed.

    ``np.random.SeedSequence([seed, crc32(name)])``: different names give unrelated streams, so the
    noise drawn for tour k never replays the numbers that generated house k or tour k.
    """
    import zlib

    import numpy as np

    if seed < 0:
        raise ConfigError(f"seeds must be >= 0. Got {seed}")
    return np.random.SeedSequence([int(seed), zlib.crc32(name.encode())])
_PROFILE_DIR = Path(__file__).with_name("configs")


class ConfigError(PosenoiseError, ValueError):
    """A configuration that cannot be used: unknown key, wrong type, impossible value, bad file."""


def _positive(obj: Any, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        if not value > 0:
            raise ConfigError(f"{type(obj).section}.{name} must be > 0. Got {value!r}")


@dataclass
class SimConfig:
    """Embedded simulator: camera and action spec (EMQA's and SMNet's tours)."""

    section = "sim"
    image_width: int = 640
    image_height: int = 480
    hfov_deg: float = 90.0
    camera_height_m: float = 1.25
    agent_radius_m: float = 0.1
    max_depth_m: float = 10.0
    action_spec: str = "emqa"  # emqa: 0.10 m / 9 deg; pointnav: 0.25 m / 30 deg

    def __post_init__(self) -> None:
        _positive(self, "image_width", "image_height", "hfov_deg", "camera_height_m", "agent_radius_m", "max_depth_m")
        if not self.hfov_deg < 180:
            raise ConfigError(f"sim.hfov_deg must be < 180. Got {self.hfov_deg}")
        if self.action_spec not in ("emqa", "pointnav"):
            raise ConfigError(f"sim.action_spec must be 'emqa' or 'pointnav'. Got {self.action_spec!r}")


@dataclass
class VOConfig:
    """Learned VO training (PointNav-VO recipe, Zhao et al. ICCV 2021; EMQA's sizes)."""

    section = "vo"
    image_width: int = 320
    image_height: int = 240
    train_pairs_per_action: int = 100_000
    val_pairs_per_action: int = 20_000
    epochs: int = 150
    batch_size: int = 128
    lr: float = 2.5e-4
    joint_epochs: int = 50  # our choice: PointNav-VO does not publish the joint stage's length
    houses: int = 20  # generated training houses (train and val split by house, 80/20)
    augment: str = "swap"  # training augmentations: swap (PointNav-VO), flip (Partsey et al.), swap,flip, none
    hidden_lr_scale: float = 0.1  # the head's hidden layer at lr * this (1: PointNav-VO's single rate; vo.train.HIDDEN_LR_SCALE: why)
    # what the studies train and how they predict, chosen by the VO study's ablation (docs/vo.md): the
    # action-embedding model (unified; per_action: PointNav-VO's forward / left / right models) with
    # test-time augmentation (vo.predict.tta_delta) in Table 2, the calibration and the vo: sources
    tta: bool = True
    # with tta: also the mirrored counterparts (false: the swapped turn alone, which the VO study's 3
    # seeds favour for sets trained with depth noise: docs/vo.md, "Table 2's rows over 3 seeds"; auto:
    # the swap alone for those, both for sets trained on clean depth, vo.predict.tta_flags; the
    # default stays until the quick rerun)
    tta_mirror: bool | str = True
    model: str = "unified"
    # reproduce's Table 2 also gives the re-trained and stand-in rows and the driven VO refined by
    # Open3D's RGB-D odometry on the agent's camera frames (sim size, the VO's sensor noise, Redwood
    # depth corrected): the VO study's most accurate option (docs/vo.md, "Refining the learned VO with
    # Open3D"). Open3D's cost grows with the camera's pixels (the paper profile's 640x480 frames are
    # about 33x the quick profile's 96x96 ones)
    refine: bool = True
    # the ResNet-18's first width (32: PointNav-VO's half width; 64 torchvision's full one); smaller
    # only where the numbers do not matter (the smoke profile's 8: a fifth of its run was convolutions)
    base_width: int = 32

    @property
    def tta_mode(self) -> bool | str:
        """How the studies' VO predicts: False (plain), True (mirror + swap), ``"swap"`` (the swap alone)
        or ``"auto"`` (per set: :func:`posenoise.vo.predict.tta_flags`)."""
        if not self.tta:
            return False
        return "auto" if self.tta_mirror == "auto" else True if self.tta_mirror else "swap"

    def __post_init__(self) -> None:
        _positive(self, "image_width", "image_height", "train_pairs_per_action", "val_pairs_per_action",
                  "epochs", "batch_size", "lr", "joint_epochs", "houses", "base_width")
        if not self.hidden_lr_scale > 0:
            raise ConfigError(f"vo.hidden_lr_scale must be > 0. Got {self.hidden_lr_scale}")
        if self.tta_mirror not in (True, False, "auto"):
            raise ConfigError(f"vo.tta_mirror must be true, false or auto. Got {self.tta_mirror!r}")
        if self.houses < 2:
            raise ConfigError(f"vo.houses must be >= 2 (train and val are different houses). Got {self.houses}")
        if self.model not in ("per_action", "unified"):  # posenoise.vo.train.MODEL_KINDS
            raise ConfigError(f"vo.model must be per_action or unified. Got {self.model!r}")
        # the same rule as posenoise.vo.train.parse_augment (which the trainer applies)
        items = [a.strip().lower() for a in str(self.augment).split(",") if a.strip()]
        bad = [a for a in items if a not in ("swap", "flip")] if items != ["none"] else []
        if bad:
            raise ConfigError(f"vo.augment: unknown augmentation {bad[0]!r}; expected a comma-separated list of "
                              f"swap, flip, or none")


@dataclass
class MemoryConfig:
    """Scene memory (SMNet, Cartillier et al. AAAI 2021)."""

    section = "memory"
    cell_size_m: float = 0.02
    crop_cells: int = 250
    feature_dim: int = 64
    memory_dim: int = 256
    temporal_segments: int = 20
    decoder_width: int = 128  # SMNet's decoder: 128, 64, 48, 48 channels (scaled by decoder_width / 128)

    def __post_init__(self) -> None:
        _positive(self, "cell_size_m", "crop_cells", "feature_dim", "memory_dim", "temporal_segments", "decoder_width")
        if self.decoder_width % 8:
            raise ConfigError(f"memory.decoder_width must be a multiple of 8. Got {self.decoder_width}")


@dataclass
class EgoConfig:
    """The learned egocentric encoder (our stand-in for SMNet's RedNet, Cartillier et al. AAAI 2021)."""

    section = "ego"
    image_width: int = 640
    image_height: int = 480
    train_frames: int = 20_000
    val_frames: int = 2_000
    epochs: int = 20
    batch_size: int = 16
    lr: float = 1e-3
    houses: int = 20
    base_width: int = 32
    levels: int = 3  # U-Net depth: 3 or 4
    augment: bool = False  # random horizontal flips of the training frames
    schedule: str = "constant"  # the learning rate: constant, or "onecycle" (peak 2 lr, cosine down)

    def __post_init__(self) -> None:
        _positive(self, "image_width", "image_height", "train_frames", "val_frames", "epochs", "batch_size", "lr",
                  "houses", "base_width")
        if self.levels not in (3, 4):
            raise ConfigError(f"ego.levels must be 3 or 4. Got {self.levels}")
        if self.schedule not in ("constant", "onecycle"):
            raise ConfigError(f"ego.schedule must be 'constant' or 'onecycle'. Got {self.schedule!r}")
        if self.houses < 2:
            raise ConfigError(f"ego.houses must be >= 2 (train and val are different houses). Got {self.houses}")


@dataclass
class QAConfig:
    """LingUNet question answering (EMQA, Datta et al. CVPR 2022)."""

    section = "qa"
    question_dim: int = 64
    hidden: int = 64  # LingUNet conv levels and language kernels (h x h)
    out_dim: int = 128  # LingUNet channels before the last 1x1 conv
    lr: float = 2e-4
    weight_decay: float = 4e-4
    grad_accumulation: int = 4
    focal_gamma: float = 2.0
    min_instance_pixels: int = 100  # our choice: EMQA's threshold was never published

    def __post_init__(self) -> None:
        _positive(self, "question_dim", "hidden", "out_dim", "lr", "grad_accumulation", "min_instance_pixels")
        if self.weight_decay < 0 or self.focal_gamma < 0:
            raise ConfigError("qa.weight_decay and qa.focal_gamma must be >= 0")


@dataclass
class StudyConfig:
    """The pose-noise study of ``posenoise reproduce`` (EMQA supplementary section 6).

    Houses and tours are generated (``train_houses`` with ``short_tours`` short tours each for training,
    ``test_houses`` held out); ``noise`` is the actuation noise the VO is trained with, the agent drives
    with and Table 2's and the sweep's Noise1x (``[ROBOT/]CTRL[:MULT]``). Fig. 8's models, seeds and
    crop are the ``fig8`` section's (:class:`Fig8Config`), trained on these houses.
    ``vo_pairs_per_action`` / ``vo_epochs`` (0: the ``vo`` section's) size the study's own VO training
    and ``vo_model`` (empty: ``vo.model``) says what it trains (``vo_models`` / ``vo_pretrained_models``:
    use those trained model sets instead).
    """

    section = "study"
    train_houses: int = 20
    test_houses: int = 10
    short_tours: int = 50
    noise: str = "ILQR:1.0"
    smoother: str = "gtsam"
    vo_pairs_per_action: int = 0
    vo_epochs: int = 0
    vo_pretrained: bool = True  # train the challenge2020 stand-in for Table 2's "pre-trained" row
    vo_pretrained_pairs_per_action: int = 0  # 0: vo_pairs_per_action
    vo_models: str = ""  # a 'vo train --action all' directory to use instead of training the study's VO
    vo_pretrained_models: str = ""  # the same for the pre-trained stand-in (a challenge2020 set)
    vo_seeds: int = 1  # training seeds of both VO recipes; Table 2's two Egomotion rows are over all of them
    vo_sanity: bool = False  # also train the VO on noiseless pairs: Table 2's sanity row (it learns the commands)
    vo_model: str = ""  # what the study's own VO sets train: per_action or unified ("": vo.model)
    vo_val_every: int = 0  # the study's VO sets validate after every k-th epoch and the last (0: every epoch)
    vo_shared_data: bool = False  # the other training seeds train on the first seed's pairs (built once)
    table2_max_steps: int = 0  # 0: whole tours
    sweep_multipliers: str = "0,0.5,1,1.5,2"
    sweep_tours: int = 0  # short test tours per sweep point (0: all)

    def __post_init__(self) -> None:
        _positive(self, "train_houses", "test_houses", "short_tours", "vo_seeds")
        if self.train_houses < 2:
            raise ConfigError(f"study.train_houses must be >= 2 (train and val are different houses). Got {self.train_houses}")
        for name in ("vo_pairs_per_action", "vo_epochs", "vo_pretrained_pairs_per_action", "table2_max_steps",
                     "sweep_tours", "vo_val_every"):
            if getattr(self, name) < 0:
                raise ConfigError(f"study.{name} must be >= 0. Got {getattr(self, name)}")
        if self.vo_model not in ("", "per_action", "unified"):  # posenoise.vo.train.MODEL_KINDS
            raise ConfigError(f"study.vo_model must be per_action, unified or empty (vo.model). Got {self.vo_model!r}")


# keys of earlier versions and what replaced them (reproduce's Fig. 8 now trains the fig8 study's models)
MOVED_KEYS = {
    "study.seeds": "Fig. 8's seeds are fig8.seeds",
    "study.semmap_epochs": "Fig. 8's models train with early stopping: fig8.patience, fig8.max_epochs",
    "study.qa_epochs": "Fig. 8's models train with early stopping: fig8.patience, fig8.max_epochs",
    "study.retrain": "the retraining regime is fig8.regimes (scratch or finetune)",
    "study.features": "the features are fig8.features (oracle or learned)",
    "study.crop_cells": "Fig. 8's and the sweep's crop is fig8.crop_m (metres)",
}

FIG8_FACTORS = ("cells", "oracle", "fixed_draw", "temporal", "regime")  # the ablation's one-factor changes


@dataclass
class Fig8Config:
    """EMQA's Fig. 8 at the paper's geometry (``posenoise fig8``; EMQA supplementary section 6.3).

    Memories at ``memory.cell_size_m`` (2 cm: EMQA's, SMNet's) on ``crop_m`` square crops of the short
    tours (5 m = 250 cells: SMNet's training crops) and on whole houses for the full tours; features
    ``learned`` (the egocentric encoder, trained once) or ``oracle``. ``train_noise``: ``fresh`` draws
    a new independent Noise1x of every training tour in every epoch, ``fixed`` one draw per seed for
    all epochs. Evaluation averages ``eval_draws`` fixed Noise1x draws per held-out tour. ``regimes``:
    ``scratch`` (new models trained on Noise1x) and ``finetune`` (the GT-trained ones trained further
    on Noise1x; for LingUNet both the mapper and LingUNet, as EMQA writes). ``window_m`` (0: the whole
    crop): the mappers train on random windows of that side of each crop (``semmap_train.window``;
    a cheaper step, the same model: the memory update is per cell). Every training stops
    ``patience`` epochs after its best validation score, at most ``max_epochs``; with ``lr_patience``
    its learning rate is multiplied by ``lr_factor`` after that many epochs without a better score; none
    stops before ``min_epochs``. ``ablation``: the
    one-factor changes of the second part (``cells``: ``ablation_cell_size_m`` cells, the same
    ``crop_m``; ``oracle``; ``fixed_draw``; ``temporal``: LingUNet with the temporal channels;
    ``regime``: the other retraining regime, when ``regimes`` names one), each over ``ablation_seeds`` seeds;
    ``factor:N`` gives one factor its own N seeds (``cells:5,oracle``: 5 seeds of ``cells``, the
    ``ablation_seeds`` default for ``oracle``). Seed k of a row is seed k of the base, so a row's first
    seeds share the base's GT models and the seed-paired intervals stay paired.

    ``posenoise reproduce`` trains its Fig. 8 with these settings too (its base setup, the first of
    ``regimes``, no ablation), on the ``study`` section's houses instead of ``train_houses`` /
    ``test_houses`` / ``short_tours``.
    """

    section = "fig8"
    crop_m: float = 5.0
    features: str = "learned"
    train_houses: int = 20
    test_houses: int = 10
    short_tours: int = 50
    seeds: int = 5
    noise: str = "ILQR:1.0"
    train_noise: str = "fresh"
    eval_draws: int = 3
    regimes: str = "scratch,finetune"
    full_tours: bool = True
    temporal: bool = False
    patience: int = 3
    max_epochs: int = 50
    lr_patience: int = 0  # 0: a constant learning rate; else reduce it by lr_factor after this many flat epochs
    lr_factor: float = 0.5
    min_epochs: int = 0  # no training stops before this epoch (the GT mapper's curve rises late)
    semmap_lr: float = 1e-3
    augment: bool = False  # train the mappers on randomly turned / mirrored crops (semmap_train.dihedral)
    window_m: float = 0.0  # train the mappers on random windows of this side, metres (0: the whole crop)
    ablation: str = "cells,oracle,fixed_draw,temporal"
    ablation_seeds: int = 3
    ablation_cell_size_m: float = 0.05

    def __post_init__(self) -> None:
        for name in ("eval_draws", "patience", "max_epochs", "seeds", "ablation_seeds"):
            if getattr(self, name) < 1:
                raise ConfigError(f"fig8.{name} must be >= 1. Got {getattr(self, name)}")
        _positive(self, "crop_m", "train_houses", "test_houses", "short_tours", "semmap_lr", "ablation_cell_size_m")
        if not 0 <= self.min_epochs <= self.max_epochs:
            raise ConfigError(f"fig8.min_epochs must lie in [0, fig8.max_epochs]. Got {self.min_epochs}")
        if self.lr_patience < 0 or not 0 < self.lr_factor < 1:
            raise ConfigError(f"fig8.lr_patience must be >= 0 and fig8.lr_factor in (0, 1). Got {self.lr_patience}, "
                              f"{self.lr_factor}")
        if self.train_houses < 2:
            raise ConfigError(f"fig8.train_houses must be >= 2 (train and val are different houses). Got {self.train_houses}")
        if self.features not in ("oracle", "learned"):
            raise ConfigError(f"fig8.features must be 'oracle' or 'learned'. Got {self.features!r}")
        if self.train_noise not in ("fresh", "fixed"):
            raise ConfigError(f"fig8.train_noise must be 'fresh' or 'fixed'. Got {self.train_noise!r}")
        regimes = self.regime_list()
        if not regimes or any(r not in ("scratch", "finetune") for r in regimes) or len(set(regimes)) < len(regimes):
            raise ConfigError(f"fig8.regimes must list 'scratch' and/or 'finetune', comma-separated. Got {self.regimes!r}")
        counts = self.ablation_seed_counts()  # checks the factor:N entries
        factors = tuple(counts)
        bad = [f for f in factors if f not in FIG8_FACTORS]
        if bad:
            raise ConfigError(f"fig8.ablation: unknown factor {bad[0]!r}; expected some of {', '.join(FIG8_FACTORS)}")
        if "regime" in factors and len(regimes) != 1:
            raise ConfigError(f"fig8.ablation's 'regime' factor swaps the one regime of fig8.regimes for the other; "
                              f"fig8.regimes is {self.regimes!r}")
        if self.window_m < 0 or self.window_m > self.crop_m:
            raise ConfigError(f"fig8.window_m must be 0 (the whole crop) or at most fig8.crop_m ({self.crop_m} m). "
                              f"Got {self.window_m}")

    def regime_list(self) -> tuple[str, ...]:
        return tuple(r.strip() for r in self.regimes.split(",") if r.strip())

    def ablation_list(self) -> tuple[str, ...]:
        """The ablation's factors, in order (without their ``:N`` seed counts)."""
        return tuple(self.ablation_seed_counts())

    def ablation_seed_counts(self) -> dict[str, int]:
        """``{factor: seeds}`` of ``ablation``, in order: a ``factor:N`` entry's N, else ``ablation_seeds``."""
        counts: dict[str, int] = {}
        for entry in (e.strip() for e in self.ablation.split(",")):
            if not entry:
                continue
            name, sep, n = (part.strip() for part in entry.partition(":"))
            if sep and not (n.isdigit() and int(n) >= 1):
                raise ConfigError(f"fig8.ablation: {entry!r} must be a factor or factor:N with N a whole number "
                                  f"of seeds >= 1")
            if name in counts:
                raise ConfigError(f"fig8.ablation names {name!r} twice")
            counts[name] = int(n) if sep else self.ablation_seeds
        return counts


def crop_cells_for(crop_m: float, cell_size_m: float, *, key: str) -> int:
    """``crop_m / cell_size_m`` as a whole number of cells (at least 8), or :class:`ConfigError` naming ``key``."""
    cells = crop_m / cell_size_m
    if abs(cells - round(cells)) > 1e-6 or round(cells) < 8:
        raise ConfigError(f"{key}: a {crop_m} m crop is not a whole number (>= 8) of {cell_size_m} m cells "
                          f"({cells:.3f}); choose a crop that is a multiple of the cell size")
    return int(round(cells))


@dataclass
class Table1Config:
    """EMQA's Table 1 (``posenoise qa table``; :mod:`posenoise.robustness.table1`): ``train_houses`` /
    ``test_houses`` houses with ``short_tours`` short tours each, ``seeds`` training seeds, mappers
    trained at most ``semmap_epochs`` and QA models ``qa_epochs`` epochs (``patience`` epochs without
    a better validation score end a training; 0: never early), the oracle-feature upper bound with
    ``oracle``, the held-out full tours with ``full_tours``."""

    section = "table1"
    train_houses: int = 10
    test_houses: int = 4
    short_tours: int = 50
    seeds: int = 3
    semmap_epochs: int = 10
    qa_epochs: int = 5
    patience: int = 0
    oracle: bool = True
    full_tours: bool = True

    def __post_init__(self) -> None:
        _positive(self, "train_houses", "test_houses", "short_tours", "seeds", "semmap_epochs", "qa_epochs")
        if self.train_houses < 2:
            raise ConfigError(f"table1.train_houses must be >= 2 (the models' train / val split is by house). Got "
                              f"{self.train_houses}")
        if self.patience < 0:
            raise ConfigError(f"table1.patience must be >= 0 (0: never early). Got {self.patience}")


@dataclass
class RuntimeConfig:
    """Where the work runs (not what it computes: studies leave this section out of their keys).
    ``device``: auto (CUDA when present, else the CPU), cpu, cuda or cuda:N (:mod:`posenoise.devices`;
    every trainer's ``--device`` overrides it)."""

    section = "runtime"
    device: str = "auto"

    def __post_init__(self) -> None:
        from posenoise.devices import DEVICE_HELP

        head, sep, index = self.device.strip().lower().partition(":")
        if not (head in ("auto", "cpu") and not sep) and not (head == "cuda" and (not sep or index.isdigit())):
            raise ConfigError(f"runtime.device must be {DEVICE_HELP}. Got {self.device!r}")


@dataclass
class Config:
    """The resolved configuration of one run."""

    section = ""
    profile: str = "paper"
    seed: int = 0
    sim: SimConfig = field(default_factory=SimConfig)
    vo: VOConfig = field(default_factory=VOConfig)
    memory: MemoryConfig = field(default_factory=MemoryConfig)
    ego: EgoConfig = field(default_factory=EgoConfig)
    qa: QAConfig = field(default_factory=QAConfig)
    study: StudyConfig = field(default_factory=StudyConfig)
    fig8: Fig8Config = field(default_factory=Fig8Config)
    table1: Table1Config = field(default_factory=Table1Config)
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)

    def __post_init__(self) -> None:
        if self.profile not in PROFILES:
            raise ConfigError(f"profile must be one of {', '.join(PROFILES)}. Got {self.profile!r}")
        if self.seed < 0:
            raise ConfigError(f"seed must be >= 0. Got {self.seed}")


# --------------------------------------------------------------------------------------------
# dict <-> dataclass, with type checks
# --------------------------------------------------------------------------------------------


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """The config as plain nested dicts (YAML/JSON-ready)."""
    return dataclasses.asdict(cfg)


def computed_config(cfg: "Config") -> dict[str, Any]:
    """What of ``cfg`` decides what a run computes: every section but ``runtime`` (where it runs), so a
    study's record stays valid when it moves to another device."""
    return {k: v for k, v in config_to_dict(cfg).items() if k != "runtime"}


def _check_value(key: str, value: Any, expected: Any) -> Any:
    if isinstance(expected, types.UnionType):  # e.g. bool | str: the first type the value is
        for option in expected.__args__:
            with contextlib.suppress(ConfigError):
                return _check_value(key, value, option)
        names = " or ".join(t.__name__ for t in expected.__args__)
        raise ConfigError(f"{key} must be of type {names}. Got {value!r} ({type(value).__name__})")
    if expected is bool:
        if isinstance(value, bool):
            return value
    elif expected is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif expected is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str):  # PyYAML (YAML 1.1) reads "1e-3", without a dot, as a string
            try:
                return float(value)
            except ValueError:
                pass
    elif expected is str:
        if isinstance(value, str):
            return value
    raise ConfigError(f"{key} must be of type {expected.__name__}. Got {value!r} ({type(value).__name__})")


def _build(cls: type, data: dict[str, Any], prefix: str) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(f"{prefix.rstrip('.') or 'config'} must be a mapping of keys to values. Got {data!r}")
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        key = f"{prefix}{unknown[0]}"
        if key in MOVED_KEYS:
            raise ConfigError(f"config key {key!r} is gone: {MOVED_KEYS[key]}")
        raise ConfigError(f"unknown config key {key!r}; known keys: {', '.join(prefix + k for k in fields)}")
    kwargs = {}
    for name, value in data.items():
        hint = hints[name]
        if dataclasses.is_dataclass(hint):
            kwargs[name] = _build(hint, value, f"{prefix}{name}.")
        else:
            kwargs[name] = _check_value(f"{prefix}{name}", value, hint)
    try:
        return cls(**kwargs)
    except TypeError as e:  # e.g. a section given as a scalar
        raise ConfigError(f"{prefix.rstrip('.') or 'config'}: {e}") from None


def config_from_dict(data: dict[str, Any]) -> Config:
    """Build a :class:`Config` from nested dicts, checking every key and type."""
    return _build(Config, data, "")


def _deep_merge(base: dict[str, Any], update: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _deep_merge(out[key], value)
        else:
            out[key] = value
    return out


def _read_yaml(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise ConfigError(f"{path}: no such config file")
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f":{mark.line + 1}" if mark is not None else ""
        raise ConfigError(f"{path}{where}: not valid YAML ({getattr(e, 'problem', e)})") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: a config file must hold a mapping of keys to values")
    return data


def _parse_override(text: str) -> dict[str, Any]:
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key or any(not part for part in key.split(".")):
        raise ConfigError(f"expects key=value with a dotted key such as vo.epochs=3. Got {text!r}", param="overrides")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError:
        value = raw
    nested: dict[str, Any] = {}
    node = nested
    parts = key.split(".")
    for part in parts[:-1]:
        node = node.setdefault(part, {})
    node[parts[-1]] = value
    return nested


def apply_overrides(cfg: Config, overrides: Iterable[str]) -> Config:
    """Apply ``key=value`` overrides (values parsed as YAML scalars) to a config."""
    data = config_to_dict(cfg)
    for text in overrides:
        data = _deep_merge(data, _parse_override(text))
    return config_from_dict(data)


def profile_path(profile: str) -> Path:
    """The YAML file of a built-in profile."""
    if profile not in PROFILES:
        raise ConfigError(f"profile must be one of {', '.join(PROFILES)}. Got {profile!r}")
    return _PROFILE_DIR / f"{profile}.yaml"


def load_config(
    profile: str = "quick", *, file: str | os.PathLike | None = None, overrides: Iterable[str] = ()
) -> Config:
    """Resolve a configuration: paper defaults, then the profile, the user's file, the overrides."""
    data = _deep_merge(config_to_dict(Config()), _read_yaml(profile_path(profile)))
    data["profile"] = profile
    if file is not None:
        data = _deep_merge(data, _read_yaml(Path(file)))
    cfg = config_from_dict(data)
    return apply_overrides(cfg, overrides)

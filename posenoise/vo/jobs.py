"""The ``posenoise vo`` commands: glue between the CLI's arguments and the VO modules."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from tqdm import tqdm

from posenoise.config import Config
from posenoise.runs import open_run
from posenoise.vo.train import STAGES, StageResult, TrainSettings, VOTrainError, settings_from_config, train_all

__all__ = ["stage_settings", "train_command", "pairs_command"]

_WIDTHS = {"half": 32, "full": 64}


def stage_settings(cfg: Config, stage: str, args: argparse.Namespace) -> TrainSettings:
    """The settings of one stage from the profile and the command's options."""
    return settings_from_config(
        cfg, stage, spec=args.spec, actuation_noise=args.actuation_noise,
        base_width=_WIDTHS[getattr(args, "width", "half")], predict_logvar=getattr(args, "logvar", False),
        mirror=getattr(args, "mirror", False), calibrate=not getattr(args, "no_calibrate", False),
        scenes_dir=None if args.scenes is None else str(Path(args.scenes).resolve()),
        pairs_dir=None if getattr(args, "pairs", None) is None else str(Path(args.pairs).resolve()))


def train_command(cfg: Config, args: argparse.Namespace) -> list[StageResult]:
    """``vo train``: one stage, or ``--action all`` (forward, left, right, joint)."""
    stages = STAGES if args.action == "all" else (args.action,)
    for stage in stages:  # every stage's settings are checked before any work
        stage_settings(cfg, stage, args)
    return train_all(lambda st: stage_settings(cfg, st, args), args.out, stages=stages, resume=args.resume,
                     force=args.force, progress=not args.quiet)


def pairs_command(cfg: Config, args: argparse.Namespace) -> list[dict[str, Any]]:
    """``vo pairs``: render the train and val pairs of each action into ``OUT/{train,val}/<action>``."""
    from posenoise.datasets.pair_folders import write_pair_folder
    from posenoise.vo.train import stage_datasets

    actions = [a.strip() for a in args.actions.split(",") if a.strip()]
    bad = [a for a in actions if a not in ("forward", "left", "right")]
    if bad or not actions:
        raise VOTrainError(f"--actions takes forward, left, right. Got {args.actions!r}")
    settings = stage_settings(cfg, "forward", args)
    run = open_run(args.out, experiment="vo_pairs", config=cfg, force=False, actions=actions,
                   **{k: v for k, v in settings.to_dict().items() if k != "stage"})
    for split in ("train", "val"):
        for a in actions:
            if (run.path / split / a / "manifest.json").exists():
                raise VOTrainError(f"{run.path / split / a}: already holds a pair folder; choose another --out")
    data = stage_datasets(settings, actions)
    rows = []
    for split in ("train", "val"):
        for a in actions:
            ds = data[split][a]
            with tqdm(total=len(ds), desc=f"{split} {a}", disable=getattr(args, "quiet", False)) as bar:
                folder = write_pair_folder(ds, run.path / split / a, shard_size=args.shard_size,
                                           source={"split": split, "seed": settings.seed, "spec": settings.spec,
                                                   "actuation_noise": settings.actuation_noise,
                                                   "houses": settings.houses, "scenes": settings.scenes_dir,
                                                   "pairs_seed": int(ds.seed)},
                                           progress=bar.update)
            size = sum(f.stat().st_size for f in folder.glob("shard-*.h5"))
            rows.append({"split": split, "action": a, "pairs": len(ds), "shards": len(list(folder.glob("shard-*.h5"))),
                         "mib": size / 2**20, "path": str(folder)})
    run.write_results(rows)
    return rows

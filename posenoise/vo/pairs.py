"""``vo pairs``: render the train and val pair datasets of a training run once, into pair folders
(HDF5 shards, :mod:`posenoise.datasets.pair_folders`), so that later runs read them instead of
rendering."""

from __future__ import annotations

import os
from typing import Any, Sequence

from posenoise.config import Config
from posenoise.datasets.pair_folders import write_pair_folder
from posenoise.progress import progress_bar
from posenoise.runs import open_run
from posenoise.vo.train import TrainSettings, VOTrainError, stage_datasets

__all__ = ["PAIR_ACTIONS", "write_pairs"]

PAIR_ACTIONS = ("forward", "left", "right")


def write_pairs(cfg: Config, settings: TrainSettings, out: str | os.PathLike, *, actions: Sequence[str],
                shard_size: int = 1024, progress: bool = True) -> list[dict[str, Any]]:
    """Render the pairs of ``settings`` for each of ``actions`` into ``out/{train,val}/<action>/``;
    returns one row per folder (pairs, shards, size)."""
    actions = list(actions)
    bad = [a for a in actions if a not in PAIR_ACTIONS]
    if bad or not actions:
        raise VOTrainError(f"takes some of {', '.join(PAIR_ACTIONS)}. Got {actions}", param="actions")
    run = open_run(out, experiment="vo_pairs", config=cfg, force=False, actions=actions,
                   **{k: v for k, v in settings.to_dict().items() if k != "stage"})
    for split in ("train", "val"):
        for a in actions:
            if (run.path / split / a / "manifest.json").exists():
                raise VOTrainError(f"{run.path / split / a}: already holds a pair folder; choose another output "
                                   f"directory")
    data = stage_datasets(settings, actions)
    rows = []
    for split in ("train", "val"):
        for a in actions:
            ds = data[split][a]
            with progress_bar(total=len(ds), desc=f"{split} {a}", enabled=progress) as bar:
                folder = write_pair_folder(ds, run.path / split / a, shard_size=shard_size,
                                           source={"split": split, "seed": settings.pairs_seed, "spec": settings.spec,
                                                   "actuation_noise": settings.actuation_noise,
                                                   "houses": settings.houses, "scenes": settings.scenes_dir,
                                                   "pairs_seed": int(ds.seed), **settings.trained_on()},
                                           progress=bar.update)
            size = sum(f.stat().st_size for f in folder.glob("shard-*.h5"))
            rows.append({"split": split, "action": a, "pairs": len(ds), "shards": len(list(folder.glob("shard-*.h5"))),
                         "mib": size / 2**20, "path": str(folder)})
    run.write_results(rows)
    return rows

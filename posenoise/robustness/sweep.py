"""The noise sweep: the GT-trained models of seed 0 (from Fig. 8's stages) scored on memories built
under each pose source at each noise multiplier, as resumable stages (``sweep/memory/<source>``, the
held-out short tours' memories at ``memory.cell_size_m`` cells on crops of Fig. 8's size, and
``sweep/eval``)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any, Sequence

from posenoise.config import Config
from posenoise.emqa.qa_train import load_qa_model
from posenoise.emqa.semmap_train import load_episodes, load_mapper
from posenoise.noise.tables import parse_multipliers
from posenoise.progress import progress_bar
from posenoise.robustness.fig8 import fig8_setup, study_noise
from posenoise.robustness.memories import memory_build
from posenoise.robustness.plots import plot_sweep
from posenoise.robustness.pose_sources import PoseSource, source_label
from posenoise.robustness.scoring import score_episodes
from posenoise.robustness.stages import StageRunner
from posenoise.runs import open_run

__all__ = ["sweep_sources", "memory_stage", "sweep"]


def sweep_sources(cfg: Config, vo_dir: str | None, multiplier: float) -> dict[str, PoseSource]:
    """The pose sources of the sweep at one multiplier (at 0 the noisy kinds become their noiseless selves)."""
    st = cfg.study
    n = study_noise(cfg).scaled(multiplier)
    gt = PoseSource("gt")
    out = {"independent": gt if multiplier == 0 else PoseSource("independent", noise=n),
           "dead_reckoning": gt if multiplier == 0 else PoseSource("dead_reckoning", noise=n)}
    if vo_dir is not None:
        out["vo"] = PoseSource("vo", noise=None if multiplier == 0 else n, models_dir=vo_dir)
        out[f"vo+{st.smoother}"] = PoseSource("smoothed", noise=n, models_dir=vo_dir, method=st.smoother)
    return out


def memory_stage(runner: StageRunner, name: str, cfg: Config, tours_stage: str, pose: PoseSource, *,
                 features: str, features_dep: Sequence[str], deps_extra: Sequence[str] = (), limit: int | None = None,
                 progress: bool = False) -> Path:
    """The memories of ``tours_stage``'s short tours under ``pose`` as stage ``name``."""
    key = {"pose": source_label(pose), "features": features.split(":")[0], "seed": cfg.seed, "limit": limit,
           **{s: dataclasses.asdict(getattr(cfg, s)) for s in ("sim", "memory", "qa")}}
    if pose.kind in ("vo", "smoothed") and cfg.vo.tta:  # the VO's predictions (a key without it: plain)
        key["vo_tta"] = cfg.vo.tta_mode
    return runner.run(name, lambda d: memory_build(cfg, runner.path(tours_stage), d, pose=pose, features=features,
                                                   short=True, limit=limit, step_side=0, pixel_stride=0,
                                                   force=True, progress=progress),  # nothing reads either
                      key=key, deps=[tours_stage, *features_dep, *deps_extra],
                      gpu=features.startswith("learned"))  # the encoder's features on runtime.device


def sweep(runner: StageRunner, cfg: Config, *, test_tours: str, vo_stage: str | None, models: tuple[str, str],
          features: str = "oracle", features_dep: Sequence[str] = (), prefix: str = "sweep",
          progress: bool = False) -> list[dict[str, Any]]:
    """Run the sweep as stages (module docstring) with ``models``, the stages of a (mapper, LingUNet)
    pair (Fig. 8's seed-0 GT-trained one: :func:`posenoise.robustness.fig8.fig8_models`), on crops
    of Fig. 8's size (``fig8.crop_m``)."""
    cfg = dataclasses.replace(cfg, memory=dataclasses.replace(cfg.memory, crop_cells=fig8_setup(cfg).crop_cells))
    st = cfg.study
    mults = parse_multipliers(st.sweep_multipliers)
    vo_dir = None if vo_stage is None else str(runner.path(vo_stage))
    limit = st.sweep_tours or None
    points, stages = [], {}
    for m in mults:
        for kind, src in sweep_sources(cfg, vo_dir, m).items():
            safe = source_label(src).replace(":", "_").replace("/", "-").replace("@", "_at_")
            name = f"{prefix}/memory/{safe}"
            if name not in stages.values():
                memory_stage(runner, name, cfg, test_tours, src, features=features, features_dep=features_dep,
                             deps_extra=[vo_stage] if src.kind in ("vo", "smoothed") else (), limit=limit,
                             progress=progress)
            stages[(kind, m)] = name
            points.append((kind, m))
    sm, qa = models

    def evaluate(d: Path) -> None:
        mapper = load_mapper(runner.path(sm))
        model, rec = load_qa_model(runner.path(qa), kind="lingunet")
        rows, scored = [], {}
        for kind, m in progress_bar(points, desc="sweep eval", enabled=progress):
            name = stages[(kind, m)]
            if name not in scored:
                scored[name] = score_episodes(mapper, model, rec, load_episodes(runner.path(name)))[0]
            rows.append({"source": kind, "multiplier": m, "stage": name, **scored[name]})
        run = open_run(d, experiment="sweep", config=cfg, force=True, multipliers=mults)
        run.write_bytes("sweep.png", plot_sweep(rows))
        run.write_results(rows)

    runner.run(f"{prefix}/eval", evaluate, key={"multipliers": mults, "points": [list(p) for p in points]},
               deps=sorted(set(stages.values())) + [sm, qa])
    return json.loads((runner.done(f"{prefix}/eval") / "results.json").read_text())["rows"]

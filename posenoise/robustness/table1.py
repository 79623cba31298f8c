"""EMQA's Table 1 as a resumable study (``posenoise qa table``, ``make qa-table``).

Every question-answering method of the paper's Table 1 (supplementary material, Datta et al. CVPR
2022) on held-out houses, with the sizes of the ``table1`` config section:

    data      ``train_houses`` / ``test_houses`` generated houses (house seeds ``seed + 100`` /
              ``seed + 200``) with ``short_tours`` 20-step short tours each and one full tour;
    ego       the learned egocentric encoder (``ego`` section), trained once;
    memories  per feature source (``learned``; with ``oracle``, also one-hot labels: the upper bound)
              the episodes of the training houses' short tours and of the held-out houses' short and
              full tours, at GT poses, with the per-step volumes and the pixel output space;
    models    per training seed ``k`` (``seed + k``, ``seeds`` of them): the SMNet mapper, LingUNet,
              LingUNet +temporal, LangOnly and the three EgoBuffer models, each trained on the
              training houses' short tours (split 80/20 by house) until its validation IoU stops
              improving (``patience``; 0: never early) or ``qa_epochs`` (``semmap_epochs``);
    eval      every method on the held-out short tours and full tours (a whole-house memory; the
              EgoBuffer models chunk by chunk), in the top-down cells and in the egocentric pixel
              output space: IoU / recall / precision at 0.5 (mean over questions) and average
              precision over cells. SMNetDecoder answers from each seed's mapper; EgoSemSeg, which
              trains nothing, is scored once. Each seed's mapper also gets its semantic map scored
              (``semmap eval``: mIoU, accuracy, boundary F1 on the held-out short tours, with EgoSemSeg's).

With oracle features only the methods that read a memory or a map are run (SMNetDecoder, EgoSemSeg,
LingUNet): the EgoBuffer models and LangOnly do not change with them. Every step is a stage
(:mod:`posenoise.robustness.stages`): a stopped run resumes, trainings from their last epoch.
``summary.json`` holds every row and the mean +- std over seeds; ``report.md`` the tables beside
the paper's values (:data:`posenoise.paper.PAPER_TABLE1`).
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from posenoise._io import atomic_write_text
from posenoise.config import Config
from posenoise.emqa.qa_train import METHOD_NAMES, qa_eval, qa_train
from posenoise.emqa.semmap_train import semmap_eval, semmap_train
from posenoise.paper import PAPER_TABLE1
from posenoise.robustness.executors import make_runner
from posenoise.robustness.fig8_study import ego_stage
from posenoise.robustness.memories import PIXEL_STRIDE, STEP_SIDE, memory_build
from posenoise.robustness.stages import StageRunner, house_stages
from posenoise.runs import to_jsonable
from posenoise.training import Stopping

__all__ = ["TABLE1_METHODS", "ORACLE_METHODS", "METRICS", "run_table1", "summarise_table1", "render_table1"]

# method -> (qa kind, temporal bits); the paper's order
TABLE1_METHODS = {"langonly": ("langonly", False), "egosemseg": ("egosemseg", False),
                  "smnetdecoder": ("smnetdecoder", True), "egobuffer-avg": ("egobuffer-avg", False),
                  "egobuffer-gru": ("egobuffer-gru", False), "egobuffer-attn": ("egobuffer-attn", False),
                  "lingunet": ("lingunet", False), "lingunet-temporal": ("lingunet", True)}
ORACLE_METHODS = ("egosemseg", "smnetdecoder", "lingunet")
METRICS = ("iou", "recall", "precision", "ap")
SPACES = {"top-down": "", "pixels": "pixel_"}
_SEEDLESS = ("egosemseg",)  # trains nothing and reads no mapper: one score


def _label(method: str) -> str:
    kind, temporal = TABLE1_METHODS[method]
    return METHOD_NAMES[kind] + (" (temporal)" if temporal and kind == "lingunet" else "")


def _memory_stages(runner: StageRunner, cfg: Config, tours: dict[str, str], features: str, ego: str | None,
                   progress: bool) -> dict[str, str]:
    """The episodes of ``features`` as stages: ``train`` (training houses' short tours) and the held-out
    houses' ``short`` and ``full`` tours."""
    source = "oracle" if features == "oracle" else f"learned:{runner.path(ego)}"
    out = {}
    for split, (tour_stage, short) in {"train": (tours["train"], True), "short": (tours["test"], True),
                                       "full": (tours["test"], False)}.items():
        name = f"memories/{features}/{split}"
        # what memory_build reads: the camera, the grid, the feature width, the question threshold
        m = cfg.memory
        key = {"features": features, "short": short, "seed": cfg.seed, "step_side": STEP_SIDE,
               "pixel_stride": PIXEL_STRIDE, "sim": dataclasses.asdict(cfg.sim), "cell_size_m": m.cell_size_m,
               "crop_cells": m.crop_cells, "feature_dim": m.feature_dim,
               "min_instance_pixels": cfg.qa.min_instance_pixels}
        runner.run(name, lambda d, t=tour_stage, s=short: memory_build(cfg, runner.path(t), d, features=source, short=s,
                                                                        force=True, progress=progress),
                   key=key, deps=[tour_stage] + ([ego] if ego else []), gpu=ego is not None)
        out[split] = name
    return out


def _model_stages(runner: StageRunner, cfg: Config, mem: dict[str, str], features: str, seed: int,
                  methods: tuple[str, ...], progress: bool) -> dict[str, str]:
    """Seed ``seed``'s mapper and trained QA models on ``features``: ``{method or "semmap": stage}``."""
    t = cfg.table1
    c = dataclasses.replace(cfg, seed=cfg.seed + seed)
    base = f"s{seed}/{features}"
    sizes = {"memory": dataclasses.asdict(cfg.memory), "seed": c.seed, "patience": t.patience}
    out = {"semmap": f"{base}/semmap"}
    stop = Stopping(patience=t.patience or t.semmap_epochs, max_epochs=t.semmap_epochs)
    # the trainers resume a checkpoint started under the stage's own key (not the whole configuration:
    # another table1.seeds or output folder must not orphan an interrupted training)
    key = {**sizes, "epochs": t.semmap_epochs}
    runner.run(out["semmap"], lambda d, st=stop, rk=key: semmap_train(c, runner.path(mem["train"]), _rerun(d),
                                                                   stopping=st, progress=progress, resume_key=rk),
               key=key, deps=[mem["train"]], resumable=True, gpu=True)
    sizes["qa"] = dataclasses.asdict(cfg.qa)
    stop = Stopping(patience=t.patience or t.qa_epochs, max_epochs=t.qa_epochs)
    for method in methods:
        kind, temporal = TABLE1_METHODS[method]
        if kind in ("smnetdecoder", "egosemseg"):
            continue
        mapper = None if kind.startswith("egobuffer") else runner.path(out["semmap"])
        out[method] = f"{base}/qa/{method}"
        key = {**sizes, "kind": kind, "temporal": temporal, "epochs": t.qa_epochs}
        runner.run(out[method], lambda d, k=kind, tm=temporal, m=mapper, rk=key, st=stop: qa_train(
            c, runner.path(mem["train"]), m, _rerun(d), kind=k, temporal=tm, stopping=st, progress=progress,
            resume_key=rk), key=key, deps=[mem["train"]] + ([out["semmap"]] if mapper else []), resumable=True,
            gpu=True)
    return out


def _rerun(d: Path) -> Path:
    # a training killed after writing its results, before its function returned, is run again in place
    # (its checkpoint is gone by then: it trains again); the trainer refuses a directory with results
    (d / "results.json").unlink(missing_ok=True)
    return d


def _eval_stage(runner: StageRunner, cfg: Config, mem: dict[str, str], models: dict[str, str], features: str,
                seed: int, method: str, tours: str) -> Callable[[], dict[str, Any]]:
    """Declare the evaluation of ``method`` on ``tours``; returns what reads its row once it is done."""
    kind, _ = TABLE1_METHODS[method]
    name = f"s{seed}/{features}/eval/{method}/{tours}"
    mapper = None if kind.startswith("egobuffer") or kind == "egosemseg" else models["semmap"]
    trained = models.get(method)
    deps = [mem[tours]] + [s for s in (mapper, trained) if s]
    runner.run(name, lambda d: qa_eval(cfg, runner.path(mem[tours]), None if mapper is None else runner.path(mapper), d,
                                       kind=kind, trained=None if trained is None else runner.path(trained),
                                       force=True),
               key={"kind": kind, "tours": tours, "segments": cfg.memory.temporal_segments}, deps=deps,
               gpu=trained is not None)

    def read() -> dict[str, Any]:
        row = json.loads((runner.done(name) / "results.json").read_text())["rows"][0]
        # the row's own "method" is the label, its "features" the episodes' source (e.g. learned:16)
        return {**row, "method": method, "label": _label(method), "features": features,
                "episodes_features": row["features"], "seed": seed, "tours": tours}

    return read


def _semmap_eval_stage(runner: StageRunner, mem: dict[str, str], models: dict[str, str], features: str,
                       seed: int) -> Callable[[], list[dict[str, Any]]]:
    """Declare the mapper's evaluation; returns what reads its rows once it is done."""
    name = f"s{seed}/{features}/semmap_eval"
    runner.run(name, lambda d: semmap_eval(runner.path(models["semmap"]), runner.path(mem["short"]), d, force=True),
               deps=[models["semmap"], mem["short"]])

    def read() -> list[dict[str, Any]]:
        rows = json.loads((runner.done(name) / "results.json").read_text())["rows"]
        return [{**r, "features": features, "seed": seed} for r in rows]

    return read


def run_table1(cfg: Config, out: str | os.PathLike, *, progress: bool = False,
               log: Callable[[str], None] = print, executor: str = "local") -> dict[str, Any]:
    """Run (or resume) the study of the module docstring into ``out``; returns ``summary.json``'s content.
    ``executor``: where the stages run (:func:`posenoise.parallel.parse_executor`): here, in order, or as
    Ray tasks, each as soon as what it reads is done (the seeds' and methods' trainings side by side)."""
    t0 = time.perf_counter()
    runner = make_runner(Path(out).resolve(), cfg.runtime.device, executor, log=log)
    try:
        rows, maps = _declare(runner, cfg, progress)
        rows, maps = [read() for read in rows], [r for read in maps for r in read()]
    except BaseException:
        runner.abort()  # a failed or interrupted run cancels what is still queued
        raise
    runner.finish()
    doc = {"rows": rows, "summary": summarise_table1(rows), "semantic_maps": maps, "timings": runner.timings,
           "config": dataclasses.asdict(cfg), "seconds_this_run": round(time.perf_counter() - t0, 1)}
    atomic_write_text(runner.root / "summary.json", json.dumps(to_jsonable(doc), indent=1) + "\n")
    atomic_write_text(runner.root / "report.md", render_table1(doc))
    log(f"[done] report: {runner.root / 'report.md'} ({doc['seconds_this_run']:.0f} s this run)")
    return doc


def _declare(runner: StageRunner, cfg: Config, progress: bool) -> tuple[list[Callable], list[Callable]]:
    """Declare every stage of the study, in order; returns what reads the rows and the semantic maps."""
    t = cfg.table1
    train, test = house_stages(runner, train_houses=t.train_houses, test_houses=t.test_houses,
                               short_tours=t.short_tours, spec="emqa", seed=cfg.seed, progress=progress)
    ego = ego_stage(runner, cfg, progress=progress)
    rows, maps = [], []
    for features in ("learned", "oracle") if t.oracle else ("learned",):
        mem = _memory_stages(runner, cfg, {"train": train, "test": test}, features,
                             ego if features == "learned" else None, progress)
        methods = tuple(TABLE1_METHODS) if features == "learned" else ORACLE_METHODS
        for seed in range(t.seeds):
            models = _model_stages(runner, cfg, mem, features, seed, methods, progress)
            read = _semmap_eval_stage(runner, mem, models, features, seed)
            # the same EgoSemSeg map every seed: once
            maps.append(read if not seed else lambda read=read: [r for r in read() if r["method"] != "EgoSemSeg"])
            for method in methods:
                if seed and method in _SEEDLESS:
                    continue
                for tours in ("short", "full") if t.full_tours else ("short",):
                    rows.append(_eval_stage(runner, cfg, mem, models, features, seed, method, tours))
    return rows, maps


def summarise_table1(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (features, method, tours): each metric of each output space as ``(mean, std, n)`` over the
    ``n`` seeds where it is defined (std ddof 1; 0 for one seed), in %; None without the output space.
    A metric is undefined for a seed where no question has it (precision of a model that predicts no
    cell)."""
    groups: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["features"], r["method"], r["tours"]), []).append(r)
    out = []
    for (features, method, tours), rs in groups.items():
        entry: dict[str, Any] = {"features": features, "method": method, "label": rs[0]["label"], "tours": tours,
                                 "seeds": len(rs), "questions": rs[0]["questions"]}
        for space, prefix in SPACES.items():
            if all(r.get(prefix + "iou") is None for r in rs):  # episodes without this output space
                entry.update({f"{space}:{m}": None for m in METRICS})
                continue
            for m in METRICS:
                vals = [r.get(prefix + m) for r in rs]
                v = np.array([x for x in vals if x is not None and np.isfinite(x)], dtype=np.float64) * 100
                entry[f"{space}:{m}"] = ((float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else 0.0, int(v.size))
                                         if v.size else (float("nan"), float("nan"), 0))
        out.append(entry)
    return out


def _cell(value: tuple[float, float, int] | None, seeds: int) -> str:
    if value is None:
        return "-"
    mean, std, n = value
    if n == 0:
        return "undefined"
    text = f"{mean:.1f}" if n < 2 else f"{mean:.1f} +- {std:.1f}"
    return text + (f" ({n} of {seeds} seeds)" if n < seeds else "")


def _semmap_lines(maps: list[dict[str, Any]]) -> list[str]:
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in maps:
        groups.setdefault((r["features"], r["method"]), []).append(r)
    if not groups:
        return []
    lines = ["## Semantic maps (held-out short tours, observed cells)", "",
             "| map | features | seeds | mIoU | accuracy | boundary F1 |", "| --- | --- | --- | --- | --- | --- |"]
    for (features, method), rs in groups.items():
        cells = []
        for k in ("miou", "acc", "bf1"):
            v = np.array([r[k] for r in rs], dtype=np.float64)
            cells.append(f"{v.mean():.3f}" + (f" +- {v.std(ddof=1):.3f}" if v.size > 1 else ""))
        lines.append(f"| {method} | {features} | {len(rs)} | " + " | ".join(cells) + " |")
    return lines + [""]


def render_table1(doc: dict[str, Any]) -> str:
    """``report.md``: one table per (tours, output space), the paper's short-tour values beside."""
    summary = doc["summary"]
    lines = ["# EMQA Table 1", "", "IoU, recall and precision at 0.5 (mean over questions) and the average precision "
             "over cells, in %, mean +- std over the training seeds (EgoSemSeg trains nothing: one score). A "
             "precision is undefined where a model predicts no cell for any question; '-': no such output space. "
             "The paper's values are its Table 1 (short tours, Matterport3D).", ""]
    for tours in ("short", "full"):
        for space in SPACES:
            entries = [e for e in summary if e["tours"] == tours]
            if not entries:
                continue
            lines += [f"## {tours} tours, {space}", "",
                      "| method | features | seeds | IoU | recall | precision | AP | paper IoU / recall / precision |",
                      "| --- | --- | --- | --- | --- | --- | --- | --- |"]
            for e in entries:
                paper = PAPER_TABLE1.get(e["label"], {}).get(space) if tours == "short" and e["features"] == "learned" \
                    else None
                cells = [_cell(e[f"{space}:{m}"], e["seeds"]) for m in METRICS]
                lines.append(f"| {e['label']} | {e['features']} | {e['seeds']} | " + " | ".join(cells)
                             + f" | {' / '.join(f'{v:.2f}' for v in paper) if paper else '-'} |")
            lines.append("")
    lines += _semmap_lines(doc.get("semantic_maps", []))
    t = doc.get("timings", {})
    lines += ["## Timings", "", f"{len(t)} stages this run; {doc['seconds_this_run']:.0f} s.", ""]
    return "\n".join(lines)

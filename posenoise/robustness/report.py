"""``posenoise reproduce``: the whole pose-noise study in resumable stages, and its ``report.md``.

Stages, in order, each a directory under ``--out`` (:mod:`posenoise.robustness.stages`: a finished
stage is skipped, an interrupted, truncated or differently configured one is redone):

    data/scenes_train, data/tours_train   generated training houses and their tours (short tours too)
    data/scenes_test, data/tours_test     held-out houses
    ego                                   the egocentric encoder (only with study.features: learned)
    vo/emqa                               the VO models, trained on the training houses' pairs with the
                                          study's actuation noise (the "re-trained" models), or a copy
                                          of ``study.vo_models``; then the smoother's joint (action, VO)
                                          noise fitted on the training houses' tours
    vo/pointnav                           the same recipe on the pointnav spec (the "pre-trained" row)
    table2                                EMQA Table 2 + driven rows (dead reckoning, VO, VO + smoothers)
    fig8/memory/*, fig8/models/*, fig8/eval   EMQA Fig. 8 over seeds, with VO and smoothed poses
    sweep/memory/*, sweep/eval            downstream scores against the noise multiplier

Then ``report.md`` (every table beside the paper's values, every plot, the configuration and the
timings) and ``results.json`` are written from the stages' results.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path
from typing import Any, Callable

import yaml

from posenoise.config import Config, config_to_dict
from posenoise.errors import PosenoiseError
from posenoise.robustness.stages import StageRunner

__all__ = ["reproduce", "render_report", "targets"]


def _check(cfg: Config) -> None:
    from posenoise.noise.experiments import parse_multipliers
    from posenoise.robustness.experiments import noise_at
    from posenoise.robustness.smoothing import SMOOTHERS

    st = cfg.study
    try:
        noise_at(st.noise, 1.0)
    except PosenoiseError as exc:
        raise PosenoiseError(f"study.noise {st.noise!r}: {exc}") from None
    if st.smoother not in SMOOTHERS:
        raise PosenoiseError(f"study.smoother {st.smoother!r}: expected one of {', '.join(SMOOTHERS)}")
    parse_multipliers(st.sweep_multipliers)


def reproduce(cfg: Config, out: str | os.PathLike, *, progress: bool = False,
              log: Callable[[str], None] = print) -> dict[str, Any]:
    """Run every stage of the module docstring into ``out`` and write the report; returns results.json."""
    from posenoise.datasets.jobs import make_scenes, make_tours
    from posenoise.robustness.experiments import fig8, noise_at, sweep, table2
    from posenoise.vo.train import settings_from_config, train_all

    _check(cfg)
    if cfg.study.crop_cells:
        cfg = dataclasses.replace(cfg, memory=dataclasses.replace(cfg.memory, crop_cells=cfg.study.crop_cells))
    t0 = time.perf_counter()
    runner = StageRunner(Path(out).resolve(), log=log)
    st = cfg.study
    spec = cfg.sim.action_spec
    noise = noise_at(st.noise, 1.0)
    for split, count, seed in (("train", st.train_houses, cfg.seed + 100), ("test", st.test_houses, cfg.seed + 200)):
        runner.run(f"data/scenes_{split}", lambda d, c=count, s=seed: make_scenes(c, s, d, force=True, progress=progress),
                   key={"count": count, "seed": seed})
        runner.run(f"data/tours_{split}", lambda d, sp=split: make_tours(
            runner.path(f"data/scenes_{sp}"), d, spec=spec, seed=cfg.seed, short_count=st.short_tours, force=True,
            progress=progress), key={"spec": spec, "seed": cfg.seed, "short_tours": st.short_tours},
            deps=[f"data/scenes_{split}"])
    features, features_dep = "oracle", []
    if st.features == "learned":
        from posenoise.robustness.ego_train import train_ego

        runner.run("ego", lambda d: train_ego(cfg, d, force=True, progress=progress),
                   key={"seed": cfg.seed, **{k: dataclasses.asdict(getattr(cfg, k)) for k in ("ego", "memory", "sim")}})
        features, features_dep = f"learned:{runner.path('ego')}", ["ego"]

    def vo_stage(name: str, vo_spec: str, pairs: int, given: str, calibrate: bool) -> str:
        """Train (or copy in ``given``) a VO set; with ``calibrate``, fit the smoother's joint (action,
        VO) noise on the training houses' tours into it."""
        import shutil

        from posenoise.robustness.experiments import calibrate_smoother
        from posenoise.vo.predict import load_vo_set

        scenes = str(runner.path("data/scenes_train"))
        if given:
            vo_set = load_vo_set(given)  # fails early, naming the file, if it is not a model set
            if vo_set.spec != vo_spec:
                raise PosenoiseError(f"{given}: VO models of the {vo_set.spec!r} spec; this slot takes {vo_spec!r}")

        def settings(stage: str):
            epochs = st.vo_epochs if (st.vo_epochs and stage != "joint") else None
            return settings_from_config(cfg, stage, spec=vo_spec, actuation_noise=noise, scenes_dir=scenes,
                                        train_pairs=pairs or None, epochs=epochs)

        def make(d: Path) -> None:
            if given:
                shutil.copytree(given, d, dirs_exist_ok=True, ignore=shutil.ignore_patterns("smoothing", "stage.json"))
            else:
                train_all(settings, d, force=True, progress=progress)
            if calibrate:
                calibrate_smoother(d, runner.path("data/tours_train"), noise=noise, seed=cfg.seed,
                                   hfov_deg=cfg.sim.hfov_deg, progress=progress)
        key = {"spec": vo_spec, "noise": noise, "seed": cfg.seed, "calibrate": calibrate}
        if given:
            key["given"] = str(Path(given).resolve())
        else:
            key.update(vo=dataclasses.asdict(cfg.vo), pairs=pairs, epochs=st.vo_epochs, hfov=cfg.sim.hfov_deg)
        runner.run(name, make, key=key, deps=["data/scenes_train", "data/tours_train"])
        return name

    vo = vo_stage("vo/emqa", spec, st.vo_pairs_per_action, st.vo_models, True)
    pre = vo_stage("vo/pointnav", "pointnav", st.vo_pretrained_pairs_per_action or st.vo_pairs_per_action,
                   st.vo_pretrained_models, False) if st.vo_pretrained else None
    runner.run("table2", lambda d: table2(
        d, tours_dir=runner.path("data/tours_test"), vo_dir=runner.path(vo),
        vo_pretrained=None if pre is None else runner.path(pre), noise=noise, seed=cfg.seed,
        max_steps=st.table2_max_steps or None, hfov_deg=cfg.sim.hfov_deg, force=True, progress=progress),
        key={"noise": noise, "seed": cfg.seed, "max_steps": st.table2_max_steps},
        deps=["data/tours_test", vo] + ([pre] if pre else []))
    summary = fig8(runner, cfg, train_tours="data/tours_train", test_tours="data/tours_test", vo_stage=vo,
                   features=features, features_dep=features_dep, progress=progress)
    sweep_rows = sweep(runner, cfg, test_tours="data/tours_test", vo_stage=vo, features=features,
                       features_dep=features_dep, progress=progress)
    t2 = json.loads((runner.path("table2") / "results.json").read_text())["rows"]
    f8 = json.loads((runner.path("fig8/eval") / "results.json").read_text())["rows"]
    seconds = time.perf_counter() - t0
    doc = {"experiment": "reproduce", "profile": cfg.profile,
           "rows": [{"table": "table2", **r} for r in t2] + [{"table": "fig8", **r} for r in f8]
                   + [{"table": "sweep", **r} for r in sweep_rows],
           "fig8_summary": summary, "targets": targets(t2, summary, cfg),
           "paper": _paper(), "timings": runner.timings, "seconds_this_run": round(seconds, 1),
           "config": config_to_dict(cfg)}
    from posenoise._io import atomic_write_text
    from posenoise.runs import to_jsonable

    atomic_write_text(runner.root / "results.json", json.dumps(to_jsonable(doc), indent=1, allow_nan=False) + "\n")
    atomic_write_text(runner.root / "report.md", render_report(doc))
    log(f"[done] report: {runner.root / 'report.md'} ({seconds:.0f} s this run)")
    return doc


def _paper() -> dict[str, Any]:
    from posenoise.robustness.experiments import PAPER_FIG8, PAPER_TABLE2

    return {"table2": PAPER_TABLE2, "fig8": PAPER_FIG8}


def targets(table2_rows: list[dict], summary: dict, cfg: Config) -> list[dict[str, Any]]:
    """The targets beyond the paper (issue 7), each with its numbers and whether it is met."""
    from posenoise.robustness.experiments import SMOOTHER_LABELS

    by = {r["method"]: r for r in table2_rows}
    name = SMOOTHER_LABELS[cfg.study.smoother]
    out = []
    sm, vo, dr = by.get(name), by.get("VO"), by.get("Dead reckoning (commands)")
    if sm and vo and dr:
        for axis in ("rmse_x", "rmse_z"):
            out.append({"target": f"{name} {axis} < VO and < dead reckoning", "value": sm[axis],
                        "vo": vo[axis], "dead_reckoning": dr[axis], "met": sm[axis] < vo[axis] and sm[axis] < dr[axis]})
    for m, d in summary.get("metrics", {}).items():
        rec = d.get("smoothing_recovered_pct")
        if rec is not None:
            out.append({"target": f"{m}: smoothed poses recover >= 50% of the VO drop", "value": rec,
                        "vo_drop_pct": d.get("vo_drop_pct"), "met": rec >= 50.0})
    return out


def _f(x: Any, fmt: str = ".3f") -> str:
    return "n/a" if x is None else format(x, fmt)


def _p(x: Any, fmt: str = "+.1f") -> str:
    return "n/a" if x is None else f"{format(x, fmt)}%"


def _pattern(d: dict) -> str:
    """The paper's pattern (a drop, then a partial recovery), judged against the seed spread."""
    drop, gain, rec = d.get("drop_pct"), d.get("gain_pct"), d.get("recovered_pct")
    if drop is None:
        return "n/a"
    parts = ["drop" if d.get("drop_beyond_spread") else f"**no drop beyond the seed spread** ({drop:+.1f}%)"]
    if d.get("gain_beyond_spread"):
        parts.append("partial recovery" if rec is not None and rec < 100 else "full recovery (beyond GT/GT)")
    else:
        parts.append(f"**no recovery beyond the seed spread** ({_p(gain)})")
    return ", ".join(parts)


def render_report(doc: dict[str, Any]) -> str:
    """``report.md`` from a reproduce ``results.json`` document."""
    from posenoise.robustness.experiments import FIG8_METRICS, FIG8_TITLES

    cfg = doc["config"]
    st = cfg["study"]
    lines = [f"# posenoise reproduce: the EMQA pose-noise study ({doc['profile']} profile)", "",
             f"Total stage time {sum((t.get('seconds') or 0) for t in doc['timings'].values()) / 60:.1f} min "
             f"(this run {doc['seconds_this_run'] / 60:.1f} min; skipped stages count their original time). "
             f"{st['train_houses']} training and {st['test_houses']} held-out houses, {st['short_tours']} short tours "
             f"each, {st['seeds']} seeds, noise {st['noise']}, smoother {st['smoother']}, {st['features']} features.", "",
             "## Table 2: pose error along whole tours (per-axis RMSE, EMQA protocol)", "",
             "| method | protocol | RMSE X (m) | RMSE Z (m) | paper X | paper Z | ATE (m) | step rot MAE (rad) | NEES mean (3 = consistent) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    t2 = [r for r in doc["rows"] if r["table"] == "table2"]
    for r in t2:
        lines.append(f"| {r['method']} | {r['protocol']} | {_f(r['rmse_x'])} | {_f(r['rmse_z'])} | {_f(r.get('paper_rmse_x'))} "
                     f"| {_f(r.get('paper_rmse_z'))} | {_f(r['ate_m'])} | {_f(r['step_rot_mae_rad'], '.4f')} "
                     f"| {_f(r.get('nees_mean'), '.2f')} |")
    lines += ["", f"{t2[0]['tours']} held-out tours of {t2[0]['steps_mean']:.0f} steps on average. The paper's rows "
              "are the GT-path block; the driven block executes the tours' actions open loop with the noise "
              "(its truth drifts), which is where smoothing has two odometry streams to fuse.", "",
              "![trajectories](table2/trajectories.png)", "", "### Targets beyond the paper", "",
              "| target | value | against | met |", "| --- | --- | --- | --- |"]
    for t in doc["targets"]:
        against = ", ".join(f"{k} {_f(v)}" for k, v in t.items() if k not in ("target", "value", "met"))
        lines.append(f"| {t['target']} | {_f(t['value'])} | {against} | {'yes' if t['met'] else '**no**'} |")
    s = doc["fig8_summary"]
    conds = list(s["conditions"])
    lines += ["", "## Fig. 8: retraining on noisy poses (held-out houses, mean +- std over seeds, %)", "",
              "| train / eval | " + " | ".join(FIG8_TITLES[m] for m in FIG8_METRICS) + " |",
              "| --- | " + " | ".join("---" for _ in FIG8_METRICS) + " |"]
    for c in conds:
        cells = [f"{100 * s['conditions'][c][m]['mean']:.1f} +- {100 * s['conditions'][c][m]['std']:.1f}" for m in FIG8_METRICS]
        lines.append(f"| {c} | " + " | ".join(cells) + " |")
    lines += ["", "| metric | drop (ours) | drop (paper) | gain after retraining (ours) | gain (paper) | share of the drop "
              "recovered | pattern | VO drop | smoothing recovers of the VO drop |",
              "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for m in FIG8_METRICS:
        d = s["metrics"][m]
        lines.append(f"| {FIG8_TITLES[m]} | {_p(d.get('drop_pct'))} | {d['paper']['drop_pct']:+.0f}% "
                     f"| {_p(d.get('gain_pct'))} | {d['paper']['gain_pct']:+.0f}% | {_p(d.get('recovered_pct'), '.0f')} "
                     f"| {_pattern(d)} | {_p(d.get('vo_drop_pct'))} | {_p(d.get('smoothing_recovered_pct'), '.0f')} |")
    lines += ["", "drop = (GT/Noise1x - GT/GT) / GT/GT; gain = (Noise1x/Noise1x - GT/Noise1x) / GT/Noise1x (the paper's "
              "\"% increase after retraining\"); share recovered = (Noise1x/Noise1x - GT/Noise1x) / (GT/GT - GT/Noise1x).",
              "", "![fig8](fig8/eval/fig8.png)", "", "![qualitative](fig8/eval/qualitative.png)", "",
              "## Sweep: downstream scores against the noise multiplier (GT-trained models, seed 0)", "",
              "| source | multiplier | pose RMSE (m) | " + " | ".join(FIG8_TITLES[m] for m in FIG8_METRICS) + " |",
              "| --- | --- | --- | " + " | ".join("---" for _ in FIG8_METRICS) + " |"]
    for r in (r for r in doc["rows"] if r["table"] == "sweep"):
        lines.append(f"| {r['source']} | {r['multiplier']:g} | {r['pose_rmse_m']:.3f} | "
                     + " | ".join(f"{100 * r[m]:.1f}" for m in FIG8_METRICS) + " |")
    lines += ["", "![sweep](sweep/eval/sweep.png)", "", "## Timings (s per stage)", "", "| stage | seconds | this run |",
              "| --- | --- | --- |"]
    for name, t in doc["timings"].items():
        lines.append(f"| {name} | {_f(t.get('seconds'), '.1f')} | {'skipped (complete)' if t.get('skipped') else 'ran'} |")
    lines += ["", "## Configuration", "", "```yaml", yaml.safe_dump(cfg, sort_keys=False).rstrip(), "```", ""]
    return "\n".join(lines)

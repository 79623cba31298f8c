"""``report.md`` of ``posenoise fig8``: the headline beside the paper, the outcome, convergence, ablation.

Written from ``fig8/summary.json`` (:func:`posenoise.robustness.fig8_study.fig8_study`) with its
figures: ``fig8/curves.png`` (every model's validation curve, a panel per model and a line per seed, the
best epochs marked),
``fig8/headline.png`` (GT/GT, GT/Noise1x, Noise1x/Noise1x per metric, short and full tours) and
``fig8/ablation.png`` (the gain after retraining per ablation row, with its 95 % CI).
"""

from __future__ import annotations

import csv
import re
import time
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from posenoise._io import atomic_write_bytes, atomic_write_text
from posenoise.figures import png_bytes
from posenoise.paper import FIG8_METRICS, FIG8_TITLES
from posenoise.robustness.stages import read_stage

__all__ = ["ablation_rows", "outcome", "render_fig8_report"]

_CONDITIONS = ("GT/GT", "GT/Noise1x", "Noise1x/Noise1x")
_FACTOR_LABELS = {"cells": "coarser cells", "oracle": "other features", "fixed_draw": "other training-noise protocol",
                  "temporal": "LingUNet temporal channels toggled; (a) and (b) are the base's mappers",
                  "regime": "the other retraining regime"}


def _ms(s: dict[str, Any], scale: float = 100.0) -> str:
    if s.get("mean") is None:
        return "-"
    return f"{scale * s['mean']:.1f}" + ("" if s.get("std") is None else f" ± {scale * s['std']:.1f}")


def _ci(s: dict[str, Any]) -> str:
    if s.get("mean") is None:
        return "-"
    if s.get("ci") is None:
        return f"{s['mean']:+.1f}"
    lo, hi = s["ci"]
    return f"{s['mean']:+.1f} [{lo:+.1f}, {hi:+.1f}]" + (" *" if s["excludes_zero"] else "")


def _describe(setup: dict[str, Any]) -> str:
    window = setup.get("window_cells") or 0
    return (f"{setup['cell_size_m'] * 100:g} cm cells, {setup['crop_cells']}-cell crops"
            + (f" (mappers trained on {window}-cell windows)" if window else "")
            + f", {setup['features']} features, {setup['train_noise']} training noise, "
            f"LingUNet{' + temporal' if setup['temporal'] else ''}, retrained {' and '.join(setup['regimes'])}, "
            f"{len(setup['seeds'])} seeds"
            + (f" ({seeds_text(setup['seeds_missing'])} not finished yet)" if setup.get("seeds_missing") else ""))


def seeds_text(seeds: list[int]) -> str:
    return ("seed " if len(seeds) == 1 else "seeds ") + ", ".join(map(str, seeds))


_VECTOR_LEVELS = ("avx", "avx2", "avx512f", "amx_tile")  # the report names the levels, not every extension


def _host_text(host: dict[str, Any] | None) -> str:
    if not host or not host.get("cpu"):
        return ""
    return (f", on {host['cores']} cores of {host['cpu']} (family {host.get('family')} model {host.get('model')}, "
            f"{'/'.join([v for v in host.get('vector') or [] if v in _VECTOR_LEVELS] or ['no AVX'])}"
            + (f"; {host['kernels']} kernels" if host.get("kernels") else "") + ")")


def ablation_rows(doc: dict[str, Any]) -> list[dict[str, Any]]:
    """One row per (setup, tours, regime): the base, then each factor setup, each on short crops and on
    full tours (short vs full tours is a factor of its own), with its summary block per metric."""
    rows = []
    for name, entry in doc["setups"].items():
        for key, block in entry["summary"].items():
            tours, regime = key.split("/")
            label = "base" if name == "base" else f"{name} ({_FACTOR_LABELS.get(name, name)})"
            rows.append({"row": f"{label}, {regime}, {tours} tours", "short": f"{name}, {regime}, {tours}",
                         "setup": name, "regime": regime, "tours": tours, "description": _describe(entry["setup"]),
                         "block": block})
    return rows


def outcome(doc: dict[str, Any]) -> list[str]:
    """Sentences stating, for the base setup, whether the recovery is positive with a CI excluding 0 on
    all three metrics, and otherwise which ablation rows produce one."""
    lines = []
    base = doc["setups"].get("base")
    if base is None:
        return ["The headline (base setup) has not run yet."]
    for key, block in base["summary"].items():
        tours, regime = key.split("/")
        ok = [m for m in FIG8_METRICS if block[m]["gain_pct"]["excludes_zero"] and block[m]["gain_pct"]["mean"] > 0]
        if len(ok) == len(FIG8_METRICS):
            lines.append(f"- {regime} on {tours} tours: retraining on Noise1x recovers on all three metrics, each 95 % CI "
                         "above zero (the paper's direction).")
        else:
            parts = [f"{FIG8_TITLES[m].split(') ')[1]} {_ci(block[m]['gain_pct'])} %" for m in FIG8_METRICS]
            untested = all(block[m]["gain_pct"]["ci"] is None for m in FIG8_METRICS)
            verdict = ("no confidence interval yet (fewer than 2 seeds)" if untested
                       else "no recovery distinguishable from zero on all three metrics")
            lines.append(f"- {regime} on {tours} tours: {verdict} (gain after retraining: {'; '.join(parts)}).")
    factor_rows = [r for r in ablation_rows(doc) if r["setup"] != "base"]
    hits = [r for r in factor_rows if any(
        r["block"][m]["gain_pct"]["excludes_zero"] and r["block"][m]["gain_pct"]["mean"] > 0 for m in FIG8_METRICS)]
    for r in hits:
        ms = [FIG8_TITLES[m] for m in FIG8_METRICS if r["block"][m]["gain_pct"]["excludes_zero"]
              and r["block"][m]["gain_pct"]["mean"] > 0]
        lines.append(f"- ablation row *{r['row']}* produces a recovery whose CI excludes zero on {', '.join(ms)}.")
    if factor_rows and not hits:
        if all(r["block"][m]["gain_pct"]["ci"] is None for r in factor_rows for m in FIG8_METRICS):
            lines.append("- no ablation row has a confidence interval yet (fewer than 2 seeds each).")
        else:
            lines.append("- no ablation row produces a recovery whose 95 % CI excludes zero.")
    return lines


def _plot_curves(root: Path, stages: list[str]) -> bytes:
    """One panel per model (its stage path without the seed), one line per seed; the best epochs marked."""
    import re

    groups: dict[str, list[str]] = {}
    for stage in stages:
        groups.setdefault(re.sub(r"/s\d+/", "/", stage.replace("fig8/models/", "")), []).append(stage)
    n = max(1, len(groups))
    cols = min(3, n)
    rows_n = (n + cols - 1) // cols
    fig = Figure(figsize=(3.6 * cols, 2.5 * rows_n))
    fig.subplots_adjust(left=0.08, right=0.98, bottom=0.08, top=0.92, wspace=0.3, hspace=0.6)
    for i, (title, members) in enumerate(groups.items()):
        ax = fig.add_subplot(rows_n, cols, i + 1)
        for k, stage in enumerate(members):
            with (root / stage / "log.csv").open() as f:
                hist = list(csv.DictReader(f))
            key = "val_miou" if "val_miou" in hist[0] else "val_iou"
            y = [float(h[key]) for h in hist]
            best = int(hist[-1]["best_epoch"])
            ax.plot(range(1, len(y) + 1), y, "-", lw=0.8, color=f"C{k % 10}")
            ax.plot([best], [y[best - 1]], "o", ms=3, color=f"C{k % 10}")
        ax.set_title(f"{title} ({len(members)} seeds)", fontsize=6)
        ax.set_xlabel("epoch", fontsize=6)
        ax.set_ylabel(key, fontsize=6)
        ax.tick_params(labelsize=5)
    return png_bytes(fig, dpi=90)


def _plot_headline(base: dict[str, Any]) -> bytes:
    keys = list(base["summary"])
    fig = Figure(figsize=(4 * len(FIG8_METRICS), 3.2))
    for j, m in enumerate(FIG8_METRICS):
        ax = fig.add_subplot(1, len(FIG8_METRICS), j + 1)
        width = 0.8 / len(_CONDITIONS)
        for c, cond in enumerate(_CONDITIONS):
            mean = [100 * (base["summary"][k][m][cond]["mean"] or 0) for k in keys]
            std = [100 * (base["summary"][k][m][cond]["std"] or 0) for k in keys]
            ax.bar(np.arange(len(keys)) + c * width, mean, width, yerr=std, label=cond, capsize=2)
        ax.set_xticks(np.arange(len(keys)) + width, [k.replace("/", "\n") for k in keys], fontsize=7)
        ax.set_title(FIG8_TITLES[m], fontsize=9)
        ax.set_ylabel("%")
        if j == 0:
            ax.legend(fontsize=7)
    fig.tight_layout()
    return png_bytes(fig, dpi=100)


def _plot_ablation(rows: list[dict[str, Any]]) -> bytes:
    fig = Figure(figsize=(4 * len(FIG8_METRICS), 0.35 * len(rows) + 1.5))
    y = np.arange(len(rows))
    for j, m in enumerate(FIG8_METRICS):
        ax = fig.add_subplot(1, len(FIG8_METRICS), j + 1)
        for i, r in enumerate(rows):
            g = r["block"][m]["gain_pct"]
            if g["mean"] is None:
                continue
            lo, hi = g["ci"] if g["ci"] else (g["mean"], g["mean"])
            ax.errorbar(g["mean"], i, xerr=[[g["mean"] - lo], [hi - g["mean"]]], capsize=2,
                        fmt="o" if r["tours"] == "short" else "s", color="C0" if r["setup"] == "base" else "C1")
        ax.axvline(0, color="k", lw=0.6)
        paper = rows[0]["block"][m]["paper"]["gain_pct"] if rows else None
        if paper is not None:
            ax.axvline(paper, color="C2", lw=0.8, ls="--", label="paper")
            ax.legend(fontsize=6)
        ax.set_yticks(y, [r["short"] for r in rows] if j == 0 else [""] * len(rows), fontsize=7)
        ax.invert_yaxis()
        ax.set_xlabel("gain after retraining, % (95 % CI)", fontsize=7)
        ax.set_title(FIG8_TITLES[m], fontsize=9)
    fig.tight_layout()
    return png_bytes(fig, dpi=100)


def _headline_tables(base: dict[str, Any]) -> list[str]:
    out = []
    for key, block in base["summary"].items():
        tours, regime = key.split("/")
        out += [f"**{tours} tours, retrained {regime}** (seeds {', '.join(map(str, block[FIG8_METRICS[0]]['seeds']))})", "",
                "| metric | GT/GT | GT/Noise1x | Noise1x/Noise1x | drop % [95 % CI] | paper drop % | "
                "gain after retraining % [95 % CI] | paper gain % | share of the drop won back % |",
                "|---|---|---|---|---|---|---|---|---|"]
        for m in FIG8_METRICS:
            b = block[m]
            out.append(f"| {FIG8_TITLES[m]} | {_ms(b['GT/GT'])} | {_ms(b['GT/Noise1x'])} | {_ms(b['Noise1x/Noise1x'])} | "
                       f"{_ci(b['drop_pct'])} | {b['paper']['drop_pct']:+.0f} | {_ci(b['gain_pct'])} | "
                       f"{b['paper']['gain_pct']:+.0f} | {_ci(b['recovered_pct'])} |")
        out.append("")
    return out


def _run_spans(runs: list[dict[str, Any]]) -> list[tuple[float, float, str]]:
    """Each recorded run with a host as (start, end, "family F model M"), its times in seconds."""
    spans = []
    for r in runs:
        host = r.get("host") or {}
        t0 = _when(r.get("started"))
        if t0 is not None and host.get("family"):
            spans.append((t0, t0 + (r.get("seconds") or 0) + 60, f"family {host['family']} model {host.get('model')}"))
    return spans


def _when(stamp: str | None) -> float | None:
    try:
        return time.mktime(time.strptime(stamp or "", "%Y-%m-%dT%H:%M:%S"))
    except ValueError:
        return None


def _host_at(spans: list[tuple[float, float, str]], finished: str | None) -> str:
    """The host of the run during which a stage finished (``finished``: its stage.json time);
    "an unrecorded host" when no recorded run with its host spans that time."""
    t = _when(finished)
    return next((host for t0, t1, host in spans if t is not None and t0 <= t <= t1), "an unrecorded host")


def headline_time(root: Path, doc: dict[str, Any]) -> list[str]:
    """The headline's cost from its stages as they ran: one worker's seconds per seed of the base setup
    (its models and their evaluations), each seed with the hosts it ran on, and the encoder's."""
    base = doc.get("setups", {}).get("base")
    if base is None:
        return []
    stages = list(base["models"]) + ["fig8/eval/" + m[len("fig8/models/"):] for m in base["models"]
                                      if "/lingunet" in m]
    spans, per_seed = _run_spans(doc.get("runs", [])), {}
    for stage in stages:
        sd, seed = read_stage(root / stage), re.search(r"/s(\d+)/", stage)
        if sd is None or seed is None:
            continue
        entry = per_seed.setdefault(int(seed.group(1)), {"n": 0, "seconds": 0.0, "hosts": set()})
        entry["n"] += 1
        entry["seconds"] += float(sd.get("seconds") or 0)
        entry["hosts"].add(_host_at(spans, sd.get("finished")))
    if not per_seed:
        return []
    out = ["The headline (the base setup) as its stages ran: one worker's time per seed (its models and their "
           "evaluations; a stage's time is that of the run that recorded it, on the host of that run).", "",
           "| seed | stages | one worker (h) | host |", "|---|---|---|---|"]
    out += [f"| {k} | {v['n']} | {v['seconds'] / 3600:.2f} | {', '.join(sorted(v['hosts']))} |"
            for k, v in sorted(per_seed.items())]
    total = sum(v["seconds"] for v in per_seed.values())
    ego = read_stage(root / "ego")
    enc = (f", plus the encoder ({float(ego.get('seconds') or 0) / 60:.0f} min on "
           f"{_host_at(spans, ego.get('finished'))})") if ego else ""
    out += ["", f"In all {total / 3600:.2f} h of one worker; on two workers about {total / 7200:.2f} h{enc}."]
    seeds = len(base["setup"]["seeds"]) + len(base["setup"].get("seeds_missing") or [])
    by_host: dict[str, list[float]] = {}
    for v in per_seed.values():
        if len(v["hosts"]) == 1:  # a seed that ran on one host
            by_host.setdefault(next(iter(v["hosts"])), []).append(v["seconds"])
    for host, secs in sorted(by_host.items()):
        mean = sum(secs) / len(secs)
        out.append(f"On {host}: {mean / 3600:.2f} h per seed (mean of {len(secs)}); {seeds} seeds on two workers "
                   f"at that rate: about {seeds * mean / 7200:.2f} h, the encoder and the data aside.")
    return out + [""]


def _ablation_table(rows: list[dict[str, Any]]) -> list[str]:
    out = ["| row | metric | GT/GT | GT/Noise1x | Noise1x/Noise1x | drop % [95 % CI] | gain % [95 % CI] |",
           "|---|---|---|---|---|---|---|"]
    for r in rows:
        for m in FIG8_METRICS:
            b = r["block"][m]
            out.append(f"| {r['row']} | {FIG8_TITLES[m]} | {_ms(b['GT/GT'])} | {_ms(b['GT/Noise1x'])} | "
                       f"{_ms(b['Noise1x/Noise1x'])} | {_ci(b['drop_pct'])} | {_ci(b['gain_pct'])} |")
    return out


def render_fig8_report(root: Path, doc: dict[str, Any]) -> str:
    """Write ``report.md`` and the figures under ``root`` from the study's summary; returns the text."""
    root = Path(root)
    conv = doc.get("convergence", [])
    lines = ["# EMQA Fig. 8 at the paper's geometry (posenoise fig8)", "",
             f"Profile `{doc['config']['profile']}`, noise `{doc['config']['fig8']['noise']}` (Noise1x), "
             f"{doc['config']['fig8']['eval_draws']} evaluation draws per held-out tour, early stopping with patience "
             f"{doc['config']['fig8']['patience']} (at most {doc['config']['fig8']['max_epochs']} epochs). "
             "A CI marked * excludes zero.", ""]
    base = doc["setups"].get("base")
    if base is not None:
        lines += ["## Headline", "", f"Base setup: {_describe(base['setup'])}.", ""] + _headline_tables(base)
        lines += ["![headline](fig8/headline.png)", ""]
        atomic_write_bytes(root / "fig8" / "headline.png", _plot_headline(base))
    lines += ["## Outcome", ""] + outcome(doc) + [""]
    capped = [c["stage"] for c in conv if not c["converged"]]
    lines += ["## Convergence", "",
              f"{len(conv)} models; {len(conv) - len(capped)} converged (best validation score `patience` epochs old "
              "when they stopped)" + (f"; at the epoch cap: {', '.join(capped)}." if capped else "; none at the epoch cap."),
              "", "| model | best epoch | epochs run | converged | best val score |", "|---|---|---|---|---|"]
    lines += [f"| {c['stage'].replace('fig8/models/', '')} | {c['best_epoch']} | {c['epochs']} | "
              f"{'yes' if c['converged'] else 'no (cap)'} | {c['best_score']:.3f} |" for c in conv]
    if conv:
        atomic_write_bytes(root / "fig8" / "curves.png", _plot_curves(root, [c["stage"] for c in conv]))
        lines += ["", "![learning curves](fig8/curves.png)", ""]
    rows = ablation_rows(doc)
    if len(doc["setups"]) > 1 or len(rows) > 1:
        lines += ["## Ablation (one factor at a time from the base)", ""] + _ablation_table(rows)
        atomic_write_bytes(root / "fig8" / "ablation.png", _plot_ablation(rows))
        lines += ["", "![ablation](fig8/ablation.png)", ""]
    timings = doc.get("timings", {})
    spent = lambda t: max(t.get("seconds") or 0, t.get("fit_seconds") or 0)  # noqa: E731
    total = sum(spent(t) for t in timings.values())
    lines += ["## Time", "", f"The stages took {total / 60:.1f} min in all as they ran (on the machine of "
              f"`config.yaml`); {doc.get('seconds_this_run', 0):.0f} s this run. A training resumed after an "
              "interruption counts the epochs of every run (its `fit_seconds`).", "",
              "| stage | seconds |", "|---|---|"]
    lines[-4:-4] = headline_time(root, doc)
    runs = doc.get("runs", [])
    if runs:
        wall = sum(r.get("seconds") or 0 for r in runs)
        lines[-2:-2] = [f"Wall time over the {len(runs)} run{'s' if len(runs) > 1 else ''} into this directory: "
                        f"{wall / 3600:.2f} h (" + "; ".join(f"{r['part']}, {r['workers']} worker"
                                                            f"{'s' if r['workers'] > 1 else ''}, {r['seconds'] / 60:.0f} min"
                                                            + _host_text(r.get("host"))
                                                            for r in runs) + ").", ""]
    lines += [f"| {k} | {spent(v):.0f}{' (resumed after epoch %d)' % v['resumed_from'] if v.get('resumed_from') else ''} |"
              for k, v in timings.items()]
    lines.append("")
    text = "\n".join(lines) + "\n"
    atomic_write_text(root / "report.md", text)
    return text

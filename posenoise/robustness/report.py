"""``report.md`` of ``posenoise reproduce``: every table beside the paper's values, the targets beyond
the paper, every plot, the timings and the configuration, rendered from the ``results.json`` document."""

from __future__ import annotations

from typing import Any

import yaml

from posenoise.config import Config
from posenoise.paper import FIG8_METRICS, FIG8_TITLES, SMOOTHER_LABELS
from posenoise.vo.evaluate import REFINED_SUFFIX, ZERO_ROW, mean_std_text

__all__ = ["targets", "render_report"]


def targets(table2_rows: list[dict], summary: dict, cfg: Config) -> list[dict[str, Any]]:
    """The targets beyond the paper, each with its numbers and whether it is met: the re-trained VO beats
    the pre-trained stand-in by at least 3x in RMSE on both axes (the paper's order); the driven VO beats
    dead reckoning per step and in ATE (both also for the rows refined by Open3D, each against its own
    kind: the refined re-trained row against the refined stand-in); the study's smoother beats the VO
    and dead reckoning on both axes; the smoothed poses recover at least half of the VO's downstream drop."""
    by = {r["method"]: r for r in table2_rows}
    name = SMOOTHER_LABELS[cfg.study.smoother]
    out = []
    for sfx in ("", REFINED_SUFFIX):
        out += _vo_targets(by, sfx)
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


def _vo_targets(by: dict[str, dict[str, Any]], sfx: str) -> list[dict[str, Any]]:
    """The stand-in ratio and the driven VO against dead reckoning for the rows of suffix ``sfx``."""
    out = []
    re_, pre = by.get("Egomotion (re-trained)" + sfx), by.get("Egomotion (pre-trained)" + sfx)
    if re_ and pre:  # the paper's order: the stand-in's domain gap costs a factor (the paper: 7.6x / 7.7x)
        for axis in ("rmse_x", "rmse_z"):
            ratio = pre[axis] / re_[axis] if re_[axis] > 0 else None
            out.append({"target": f"pre-trained{sfx} / re-trained{sfx} {axis} >= 3", "value": ratio,
                        "pre_trained": pre[axis], "re_trained": re_[axis], "met": ratio is not None and ratio >= 3.0})
            per_seed = _seed_ratios(pre, re_, axis)
            if len(per_seed) > 1:  # seed k of the stand-in against seed k of the re-trained recipe
                worst = min(per_seed, key=lambda r: float("inf") if r is None else r)
                out.append({"target": f"pre-trained{sfx} / re-trained{sfx} {axis} >= 3 on each of {len(per_seed)} seeds",
                            "value": worst, "met": None not in per_seed and worst >= 3.0})
    vo, dr = by.get("VO" + sfx), by.get("Dead reckoning (commands)")
    if vo and dr:  # the VO measures the motion: it beats the commands on the driven tours, per step and in ATE
        for key in ("step_trans_mae_m", "step_rot_mae_rad", "ate_m"):
            out.append({"target": f"VO{sfx} {key} < dead reckoning", "value": vo[key], "dead_reckoning": dr[key],
                        "met": vo[key] < dr[key]})
    return out


def _seed_ratios(pre: dict[str, Any], re_: dict[str, Any], axis: str) -> list[float | None]:
    """``pre / re`` per training seed (seed k against seed k) of two rows over seeds; [] unless both have them."""
    a, b = pre.get("per_seed"), re_.get("per_seed")
    if not a or not b or len(a) != len(b):
        return []
    return [p[axis] / r[axis] if r[axis] > 0 else None for p, r in zip(a, b)]


def _f(x: Any, fmt: str = ".3f") -> str:
    return "n/a" if x is None else format(x, fmt)


def _ms(r: dict[str, Any], key: str, digits: int = 3) -> str:
    """A cell of a row that may be over several training seeds: ``mean ± std``."""
    return "n/a" if r.get(key) is None else mean_std_text(r, key, digits=digits, sep=" ± ")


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


def _full_tours(s: dict[str, Any]) -> list[str]:
    """Fig. 8's table on the held-out houses' whole tours, when they were scored."""
    full = s.get("full_tours")
    if not full:
        return []
    lines = ["Full tours (whole-house memories of the held-out tours):", "",
             "| train / eval | " + " | ".join(FIG8_TITLES[m] for m in FIG8_METRICS) + " | drop / gain |",
             "| --- | " + " | ".join("---" for _ in FIG8_METRICS) + " | --- |"]
    for c in full["conditions"]:
        cells = [f"{100 * full['conditions'][c][m]['mean']:.1f} +- {100 * full['conditions'][c][m]['std']:.1f}"
                 for m in FIG8_METRICS]
        lines.append(f"| {c} | " + " | ".join(cells) + " | |")
    lines.append("| drop, gain | " + " | ".join(
        f"{_p(full['metrics'][m].get('drop_pct'))}, {_p(full['metrics'][m].get('gain_pct'))}" for m in FIG8_METRICS) + " | |")
    return lines + [""]


def _convergence(s: dict[str, Any]) -> list[str]:
    """Each Fig. 8 model's best epoch, epochs trained and whether it stopped on a plateau."""
    rows = s.get("convergence")
    if not rows:
        return []
    capped = [r["stage"] for r in rows if not r["converged"]]
    lines = ["Convergence (early stopping on the validation houses, the best epoch kept):", "",
             "| model | best epoch / epochs | best validation score | converged |", "| --- | --- | --- | --- |"]
    lines += [f"| {r['stage']} | {r['best_epoch']} / {r['epochs']} | {r['best_score']:.3f} | "
              f"{'yes' if r['converged'] else '**no: at the epoch cap**'} |" for r in rows]
    return lines + ["", f"{len(capped)} of {len(rows)} models stopped at the epoch cap"
                    + (f": {', '.join(capped)}." if capped else "."), ""]


def _zero_motion_lines(by: dict[str, dict[str, Any]]) -> list[str]:
    """Where the stand-in's rows sit against an estimate that never moves (the tours' own spread): a VO
    that has lost the path scores about as much, so its ratio to the re-trained row is capped there."""
    zero = by.get(ZERO_ROW)
    if zero is None:
        return []
    parts = [f"`{ZERO_ROW}` (an estimate that never leaves the first pose: the tours' spread about their start) "
             f"scores {_f(zero['rmse_x'])} / {_f(zero['rmse_z'])} m"]

    def times(r: dict[str, Any], axis: str) -> str:  # a crop inside the tours' opening turn: no spread at all
        return f"{r[axis] / zero[axis]:.2f}x" if zero[axis] > 0 else "n/a"

    for name in ("Egomotion (pre-trained)", "Egomotion (pre-trained) + Open3D"):
        r = by.get(name)
        if r is not None:
            parts.append(f"{name} {times(r, 'rmse_x')} / {times(r, 'rmse_z')} of it")
    return ["; ".join(parts) + ". A VO that has lost the path scores of the order of standing still, so the "
            "tours' spread, not how wrong its steps are, sets the scale of a lost stand-in's RMSE, and of its "
            "ratio to the re-trained row.", ""]


def render_report(doc: dict[str, Any]) -> str:
    """``report.md`` from a reproduce ``results.json`` document."""
    cfg = doc["config"]
    st, f8 = cfg["study"], cfg["fig8"]
    cell = 100 * cfg["memory"]["cell_size_m"]
    lines = [f"# posenoise reproduce: the EMQA pose-noise study ({doc['profile']} profile)", "",
             f"Total stage time {sum((t.get('seconds') or 0) for t in doc['timings'].values()) / 60:.1f} min "
             f"(this run {doc['seconds_this_run'] / 60:.1f} min; skipped stages count their original time). "
             f"{st['train_houses']} training and {st['test_houses']} held-out houses, {st['short_tours']} short tours "
             f"each, noise {st['noise']}, smoother {st['smoother']}. Fig. 8: {f8['seeds']} seeds, {cell:g} cm cells on "
             f"{f8['crop_m']:g} m crops, {f8['features']} features, Noise1x training draws {f8['train_noise']} "
             f"(per epoch), retrained {f8['regimes'].split(',')[0].strip()}, early stopping (patience {f8['patience']}, "
             f"at most {f8['max_epochs']} epochs), {f8['eval_draws']} evaluation draws per seed.", "",
             "## Table 2: pose error along whole tours (per-axis RMSE, EMQA protocol)", "",
             "| method | protocol | VO frames | RMSE X (m) | RMSE Z (m) | paper X | paper Z | ATE (m) | step rot MAE (rad) "
             "| NEES mean (3 = consistent) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    t2 = [r for r in doc["rows"] if r["table"] == "table2"]
    for r in t2:
        seeds = f" ({r['seeds']} seeds)" if r.get("seeds", 1) > 1 else ""
        lines.append(f"| {r['method']}{seeds} | {r['protocol']} | {r.get('frames', '-')} | {_ms(r, 'rmse_x')} | {_ms(r, 'rmse_z')} "
                     f"| {_f(r.get('paper_rmse_x'))} | {_f(r.get('paper_rmse_z'))} | {_ms(r, 'ate_m')} "
                     f"| {_ms(r, 'step_rot_mae_rad', 4)} "
                     f"| {_f(r.get('nees_mean'), '.2f')} |")
    lines += ["", f"{t2[0]['tours']} held-out tours of {t2[0]['steps_mean']:.0f} steps on average. The paper's rows "
              "are the GT-path block; the driven block executes the tours' actions open loop with the noise "
              "(its truth drifts), which is where smoothing has two odometry streams to fuse. VO frames: the sensor "
              "noise of the frames a learned row predicts from (the noise its set was trained with; the `clean "
              "frames` rows feed the same sets clean renders).", ""]
    kept = [r for r in t2 if r.get("odometry_kept") is not None and not r["method"].endswith(", full tours")]
    if kept:
        lines += ["`+ Open3D` rows: the learned row's deltas refined by Open3D's RGB-D odometry on the agent's camera "
                  "frames (the same sensor noise, the depth corrected by its model's calibration), each step's "
                  "odometry kept where it agrees with the prediction; kept: " + ", ".join(
                      f"{r['method']} {100 * r['odometry_kept']:.0f} %" for r in kept) + ".", ""]
    lines += _zero_motion_lines({r["method"]: r for r in t2})
    lines += ["![trajectories](table2/trajectories.png)", "", "### Targets beyond the paper", "",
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
              ""]
    lines += _full_tours(s) + _convergence(s)
    lines += ["![fig8](fig8/eval/fig8.png)", "", "![qualitative](fig8/eval/qualitative.png)", "",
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

"""Trajectory evaluation jobs: one APE / RPE evaluation written to a run directory, and the demo.

The demo evaluates the real TUM RGB-D trajectories shipped in the repository's ``data/`` (ORB-SLAM on
fr2/desk, RGBDSLAM on fr1/xyz, DVO on the first 100 frames of fr1/rpy) with APE (no alignment,
SE(3), Sim(3)) and RPE (1 and 10 frames), and, where evo is installed, recomputes every figure
with evo in the same run and reports the difference.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from posenoise._io import atomic_write_bytes
from posenoise.figures import png_bytes
from posenoise.geometry import Trajectory, read_trajectory
from posenoise.metrics import Align, DeltaUnit, MetricsError, PoseErrorResult, ape, rpe
from posenoise.runs import RunDir, open_run

__all__ = ["EvalSpec", "DEMO_PAIRS", "ESTIMATE_FORMAT", "read_pair", "evaluate", "evo_reference", "result_row",
           "write_evaluation", "run_demo"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class EvalSpec:
    """One evaluation: ``metric`` ``"ape"`` or ``"rpe"`` with its options."""

    metric: str
    align: Align = Align.NONE
    delta: float = 1
    unit: DeltaUnit = DeltaUnit.FRAMES
    all_pairs: bool = False
    max_diff: float = 0.01
    offset: float = 0.0

    def label(self) -> str:
        if self.metric == "ape":
            return f"APE align={self.align.value}"
        return f"RPE delta={self.delta:g} {self.unit.value} align={self.align.value}"


ESTIMATE_FORMAT: dict[str, str] = {"tum": "tum", "kitti": "kitti", "euroc": "tum"}
"""The format of the estimate for each reference format: the same, except that a EuRoC ground-truth
CSV is evaluated against a TUM estimate, as in evo's ``euroc`` mode (``evo_ape euroc STATE_GT_CSV
EST_FILE``, the estimate "in TUM format")."""


def read_pair(ref_path: str | os.PathLike, est_path: str | os.PathLike, fmt: str) -> tuple[Trajectory, Trajectory]:
    """Read the reference in format ``fmt`` and the estimate in ``ESTIMATE_FORMAT[fmt]``.

    KITTI files have no timestamps, so a KITTI reference and estimate must have as many poses.
    """
    ref = read_trajectory(ref_path, fmt=fmt)
    est = read_trajectory(est_path, fmt=ESTIMATE_FORMAT.get(fmt, fmt))
    if fmt == "kitti" and len(ref) != len(est):
        raise MetricsError(f"KITTI files have no timestamps: the reference and the estimate must have as many poses "
                           f"({len(ref)} vs {len(est)})")
    return ref, est


def evaluate(ref: Trajectory, est: Trajectory, spec: EvalSpec) -> PoseErrorResult:
    """Run the APE or RPE of ``spec``."""
    common = dict(align=spec.align, max_diff=spec.max_diff, offset=spec.offset)
    if spec.metric == "ape":
        return ape(ref, est, **common)
    if spec.metric == "rpe":
        return rpe(ref, est, delta=spec.delta, unit=spec.unit, all_pairs=spec.all_pairs, **common)
    raise MetricsError(f"metric must be 'ape' or 'rpe'. Got {spec.metric!r}")


def evo_reference(ref_path: Path, est_path: Path, spec: EvalSpec) -> dict[str, float] | None:
    """The same evaluation computed by evo (``None`` where evo is not installed)."""
    try:
        from evo.core import metrics as evo_metrics
        from evo.core import sync
        from evo.tools import file_interface
    except ImportError:
        return None
    ref = file_interface.read_tum_trajectory_file(str(ref_path))
    est = file_interface.read_tum_trajectory_file(str(est_path))
    ref, est = sync.associate_trajectories(ref, est, max_diff=spec.max_diff, offset_2=spec.offset)
    if spec.align is not Align.NONE:
        est.align(ref, correct_scale=spec.align is Align.SIM3)
    relation = evo_metrics.PoseRelation.translation_part
    if spec.metric == "ape":
        metric = evo_metrics.APE(relation)
    else:
        unit = evo_metrics.Unit.frames if spec.unit is DeltaUnit.FRAMES else evo_metrics.Unit.meters
        delta = int(spec.delta) if spec.unit is DeltaUnit.FRAMES else float(spec.delta)
        metric = evo_metrics.RPE(relation, delta, unit, all_pairs=spec.all_pairs)
    metric.process_data((ref, est))
    stats = metric.get_all_statistics()
    return {"rmse": float(stats["rmse"]), "pairs": int(np.asarray(metric.error).size)}


def result_row(result: PoseErrorResult, spec: EvalSpec, **labels: Any) -> dict[str, Any]:
    """One ``results.json`` row of an evaluation."""
    row: dict[str, Any] = {**labels, "metric": spec.metric, "align": spec.align.value}
    if spec.metric == "rpe":
        row.update(delta=spec.delta, unit=spec.unit.value, all_pairs=spec.all_pairs)
    row.update(result.summary())
    row["associated"] = result.associated
    row["scale"] = result.alignment.scale
    return row


def plot_evaluation(result: PoseErrorResult, path: Path, title: str) -> Path:
    """Top view of the reference and the (aligned) estimate, and the error along the trajectory."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 4.2), layout="constrained")  # no pyplot: no global backend or figure state
    ax_xy, ax_err = fig.subplots(1, 2)
    ref, est = result.ref.positions, result.est.positions
    ax_xy.plot(ref[:, 0], ref[:, 1], "k--", lw=1.0, label=f"reference ({result.ref.name})")
    ax_xy.plot(est[:, 0], est[:, 1], "C0", lw=1.0, label=f"estimate ({result.est.name})")
    ax_xy.set_xlabel("x (m)")
    ax_xy.set_ylabel("y (m)")
    ax_xy.set_aspect("equal", adjustable="datalim")
    ax_xy.legend(fontsize=8)
    ax_xy.set_title("top view (x-y)")
    t = result.timestamps - result.ref.timestamps[0]
    ax_err.plot(t, result.errors, "C3", lw=1.0)
    ax_err.axhline(result.stats["rmse"], color="C3", ls=":", lw=1.0, label=f"rmse {result.stats['rmse']:.6f} m")
    ax_err.set_xlabel("time (s)")
    ax_err.set_ylabel(f"{result.metric.upper()} translation (m)")
    ax_err.legend(fontsize=8)
    ax_err.set_title(f"{result.metric.upper()}, {result.pairs} pairs")
    fig.suptitle(title, fontsize=10)
    return atomic_write_bytes(path, png_bytes(fig, dpi=110))


def write_evaluation(run: RunDir, result: PoseErrorResult, spec: EvalSpec, *, stem: str, title: str) -> None:
    """Write an evaluation's per-pair errors (CSV) and its plot (PNG) into ``run``."""
    run.write_csv(f"{stem}.csv", ["timestamp", "error_m"], list(zip(result.timestamps, result.errors)))
    plot_evaluation(result, run.artifact(f"{stem}.png"), title)


# (label, reference file, estimate file) relative to the data root.
DEMO_PAIRS = (
    ("fr2_desk_ORB", "trajectories/fr2_desk_groundtruth.txt", "trajectories/fr2_desk_ORB.txt"),
    ("fr1_xyz_RGBDSLAM", "trajectories/freiburg1_xyz-groundtruth.txt", "trajectories/freiburg1_xyz-rgbdslam.txt"),
    ("fr1_rpy_DVO_first100", "tum/fr1_rpy_first30/groundtruth.txt", "trajectories/freiburg1_rpy-dvo_first100.txt"),
)

DEMO_SPECS = (
    EvalSpec("ape", Align.NONE),
    EvalSpec("ape", Align.SE3),
    EvalSpec("ape", Align.SIM3),
    EvalSpec("rpe", Align.NONE, delta=1),
    EvalSpec("rpe", Align.NONE, delta=10),
)


def run_demo(data_dir: str | os.PathLike, out: str | os.PathLike, *, force: bool = False) -> list[dict[str, Any]]:
    """Evaluate the shipped TUM trajectories under ``data_dir``; write ``results.json``, CSVs and plots into ``out``."""
    data = Path(data_dir)
    pairs = [(label, data / r, data / e) for label, r, e in DEMO_PAIRS]
    missing = [str(p) for _, r, e in pairs for p in (r, e) if not p.is_file()]
    if missing:
        raise MetricsError(f"{data}: missing trajectory files: {', '.join(missing)}", param="data_dir")
    run = open_run(out, experiment="traj_demo", force=force, data=str(data))
    rows = []
    for label, ref_path, est_path in pairs:
        ref, est = read_trajectory(ref_path), read_trajectory(est_path)
        for spec in DEMO_SPECS:
            result = evaluate(ref, est, spec)
            row = result_row(result, spec, sequence=label, reference=ref_path.name, estimate=est_path.name)
            evo = evo_reference(ref_path, est_path, spec)
            if evo is not None:
                row["evo_rmse"] = evo["rmse"]
                row["evo_pairs"] = evo["pairs"]
                row["abs_diff_vs_evo"] = abs(row["rmse"] - evo["rmse"])
            rows.append(row)
            logger.info("%s %s: rmse %.6f m (%d pairs)", label, spec.label(), row["rmse"], row["pairs"])
            if spec.metric == "ape" and spec.align is Align.SE3:
                write_evaluation(run, result, spec, stem=f"ape_se3_{label}", title=f"{label}: {spec.label()}")
    extra = {}
    if any("evo_rmse" in row for row in rows):
        from importlib import metadata

        extra["reference"] = f"evo {metadata.version('evo')}, recomputed in the same run (evo_rmse, evo_pairs)"
    run.write_results(rows, **extra)
    return rows

"""The command groups of ``posenoise``, with their one-line help: what the top-level parser lists
without importing the groups (each imports the library it drives, torch included)."""

from __future__ import annotations

__all__ = ["COMMANDS"]

COMMANDS: dict[str, str] = {
    "traj": "trajectory metrics: APE / RPE (evo-exact) on TUM or KITTI files",
    "scenes": "procedural houses of the embedded simulator",
    "tours": "guided exploration tours through the houses",
    "sim": "the renderer: preview a scene, benchmark",
    "noise": "actuation / pose noise: EMQA Table 2 rows and noise sweeps",
    "vo": "learned visual odometry: pair datasets, training, evaluation, benchmark",
    "ego": "the learned egocentric RGB-D encoder whose features the memory projects",
    "memory": "scene memory: egocentric features projected into a top-down map",
    "semmap": "semantic top-down maps from the memory (SMNet decoder, EgoSemSeg)",
    "qa": "EMQA question answering: LingUNet and the baselines, trained, scored, and Table 1 as a study",
    "reproduce": "the whole pose-noise study in resumable stages: Table 2, Fig. 8, the sweep, report.md",
    "fig8": ("EMQA Fig. 8 at the paper's geometry: retraining on noisy poses to convergence, seeds with CIs, "
             "and the one-factor ablation"),
    "experiment": "one experiment of the study: table2, fig8 or sweep",
    "sim2real": ("real TUM RGB-D frames: the paper's preprocessing, Open3D / learned VO / DVO / zero motion against "
                 "motion capture, and scene memories from GT and noisy poses"),
    "config": "show the resolved configuration of a profile",
    "bench": "every benchmark (render, VO loop and step, memory) over runs, with the host, in one table",
    "gpu-check": "what a GPU machine gives: vo bench, memory bench, a paper-profile VO training slice, torchrun on nccl",
}

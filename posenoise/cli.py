"""The ``posenoise`` command line: parses arguments and calls library functions, nothing else.

User errors (a bad file, an impossible option) print one line ``posenoise: error: ...`` on stderr
and exit with status 2; argparse's own usage errors exit 2 as well.
"""

from __future__ import annotations

import argparse
import json
import math
import logging
import sys
from typing import Sequence

import yaml

from posenoise import __version__
from posenoise.errors import PosenoiseError

__all__ = ["main", "build_parser"]


def _add_traj_inputs(p: argparse.ArgumentParser) -> None:
    p.add_argument("ref", metavar="REF", help="reference trajectory file (TUM: timestamp tx ty tz qx qy qz qw)")
    p.add_argument("est", metavar="EST", help="estimated trajectory file, same format")
    p.add_argument("--format", choices=("tum", "kitti"), default="tum", help="file format of REF and EST (default tum)")
    p.add_argument("--align", choices=("none", "se3", "sim3"), default="none",
                   help="Umeyama alignment of EST onto REF: none, se3 (evo -a), sim3 (evo -a -s); default none")
    p.add_argument("--max-diff", type=float, default=0.01, metavar="S",
                   help="largest time difference of associated poses, seconds (default 0.01, as evo)")
    p.add_argument("--offset", type=float, default=0.0, metavar="S",
                   help="time offset added to EST's timestamps, seconds (default 0)")
    p.add_argument("--json", action="store_true", help="print one JSON object: rmse mean median std min max pairs")
    p.add_argument("--out", metavar="DIR", help="also write results.json, config.yaml, the errors (CSV) and a plot")
    p.add_argument("--force", action="store_true", help="overwrite the results of an earlier run in --out")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="posenoise",
        description="Visual odometry and pose-noise robustness of embodied scene memory (EMQA, CVPR 2022).",
    )
    parser.add_argument("--version", action="version", version=f"posenoise {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress to stderr")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    traj = sub.add_parser("traj", help="trajectory metrics: APE / RPE (evo-exact) on TUM or KITTI files")
    traj_sub = traj.add_subparsers(dest="traj_command", metavar="METRIC", required=True)
    p_ape = traj_sub.add_parser("ape", help="absolute pose error (translation part)",
                                description="Absolute pose error, translation part, as evo_ape.")
    _add_traj_inputs(p_ape)
    p_rpe = traj_sub.add_parser("rpe", help="relative pose error (translation part)",
                                description="Relative pose error, translation part, as evo_rpe.")
    _add_traj_inputs(p_rpe)
    p_rpe.add_argument("--delta", type=float, default=1, help="distance between the poses of a pair (default 1)")
    p_rpe.add_argument("--unit", choices=("frames", "meters"), default="frames",
                       help="unit of --delta: frames or meters of travelled path (default frames)")
    p_rpe.add_argument("--all-pairs", action="store_true", help="use all pairs, not only consecutive ones")
    p_demo = traj_sub.add_parser("demo", help="evaluate the shipped TUM RGB-D trajectories (APE/RPE, cross-checked with evo)")
    p_demo.add_argument("--data", default="data", metavar="DIR",
                        help="the data root holding trajectories/ and tum/ (default data, the repository's copy)")
    p_demo.add_argument("--out", default="runs/demo", metavar="DIR", help="output directory (default runs/demo)")
    p_demo.add_argument("--force", action="store_true", help="overwrite the results of an earlier run in --out")
    p_demo.add_argument("--json", action="store_true", help="print the result rows as JSON")

    scenes = sub.add_parser("scenes", help="procedural houses of the embedded simulator")
    scenes_sub = scenes.add_subparsers(dest="scenes_command", metavar="ACTION", required=True)
    p_smake = scenes_sub.add_parser("make", help="generate N furnished houses (PLY + JSON each)")
    p_smake.add_argument("--count", type=int, default=10, help="number of houses (default 10)")
    p_smake.add_argument("--seed", type=int, default=0, help="seed; house k uses the k-th spawned seed (default 0)")
    p_smake.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p_smake.add_argument("--force", action="store_true", help="overwrite the results of an earlier run in --out")

    tours = sub.add_parser("tours", help="guided exploration tours through the houses")
    tours_sub = tours.add_subparsers(dest="tours_command", metavar="ACTION", required=True)
    p_tmake = tours_sub.add_parser("make", help="one whole-house tour per scene, plus short tours")
    p_tmake.add_argument("--scenes", required=True, metavar="DIR", help="a directory made by 'posenoise scenes make'")
    p_tmake.add_argument("--spec", default="emqa", help="action spec: emqa (0.10 m, 9 deg) or pointnav (0.25 m, 30 deg)")
    p_tmake.add_argument("--seed", type=int, default=0, help="seed of the start rooms, headings, windows (default 0)")
    p_tmake.add_argument("--short-length", type=int, default=20, help="frames per short tour (default 20)")
    p_tmake.add_argument("--short-count", type=int, default=50, help="short tours per house, 0 for none (default 50)")
    p_tmake.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p_tmake.add_argument("--force", action="store_true", help="overwrite the results of an earlier run in --out")

    sim = sub.add_parser("sim", help="the renderer: preview a scene, benchmark")
    sim_sub = sim.add_subparsers(dest="sim_command", metavar="ACTION", required=True)
    p_prev = sim_sub.add_parser("preview", help="PNG: top-down semantic map with a tour, and RGB/depth/semantic frames")
    p_prev.add_argument("scene", metavar="SCENE", help="a scene file (.json or .ply) made by 'posenoise scenes make'")
    p_prev.add_argument("--out", required=True, metavar="FILE.png", help="the PNG to write")
    p_prev.add_argument("--tour", metavar="TOUR", help="a tour file (.json); default: generate one")
    p_prev.add_argument("--size", type=int, default=128, help="frame size in pixels (default 128)")
    p_prev.add_argument("--spec", default="emqa", help="action spec of a generated tour (default emqa)")
    p_prev.add_argument("--seed", type=int, default=0, help="seed of a generated tour and of the noise (default 0)")
    p_prev.add_argument("--rgb-noise", metavar="MODEL", help="RGB sensor noise: gaussian, speckle, salt_and_pepper, poisson")
    p_prev.add_argument("--depth-noise", metavar="MODEL", help="depth sensor noise: redwood (needs the Redwood table)")
    p_prev.add_argument("--noise-multiplier", type=float, default=1.0, help="scale of the sensor noise (default 1)")
    p_bench = sim_sub.add_parser("bench", help="frames/s of the full render vs bare cast_rays on the same rays")
    p_bench.add_argument("--size", type=int, default=128, help="square image size in pixels (default 128)")
    p_bench.add_argument("--frames", type=int, default=300, help="frames timed (default 300)")
    p_bench.add_argument("--seed", type=int, default=0, help="seed of the benchmark house (default 0)")
    p_bench.add_argument("--json", action="store_true", help="print one JSON object")

    noise = sub.add_parser("noise", help="actuation / pose noise: EMQA Table 2 rows and noise sweeps")
    noise_sub = noise.add_subparsers(dest="noise_command", metavar="ACTION", required=True)

    def noise_inputs(p: argparse.ArgumentParser) -> None:
        p.add_argument("--tours", metavar="DIR", help="a 'tours make' directory (default: generate --generate tours)")
        p.add_argument("--scenes", metavar="DIR", help="the scenes of --tours (default: as recorded in its config.yaml)")
        p.add_argument("--generate", type=int, default=20, metavar="N",
                       help="without --tours: houses and tours to generate (default 20)")
        p.add_argument("--robot", default="LoCoBot", help="LoCoBot or LoCoBot-Lite (default LoCoBot)")
        p.add_argument("--seed", type=int, default=0, help="seed of the noise (and of generated tours); default 0")
        p.add_argument("--out", required=True, metavar="DIR", help="output directory")
        p.add_argument("--force", action="store_true", help="overwrite the results of an earlier run in --out")

    p_table = noise_sub.add_parser("table", help="EMQA Table 2 noise rows: per-axis RMSE per multiplier")
    noise_inputs(p_table)
    p_table.add_argument("--multipliers", default="0.5,1", help="comma-separated multipliers (default 0.5,1)")
    p_table.add_argument("--controller", default="ILQR", help="ILQR, Proportional or Movebase (default ILQR)")
    p_table.add_argument("--mode", default="independent", help="independent, perturb or dead_reckoning")
    p_sweep = noise_sub.add_parser("sweep", help="RMSE over multipliers, controllers and modes, with plots")
    noise_inputs(p_sweep)
    p_sweep.add_argument("--multipliers", default="0,0.25,0.5,1,1.5,2", help="comma-separated multipliers")
    p_sweep.add_argument("--controllers", default="ILQR,Proportional,Movebase", help="comma-separated controllers")
    p_sweep.add_argument("--modes", default="independent,dead_reckoning", help="comma-separated modes")

    vo = sub.add_parser("vo", help="learned visual odometry: pair datasets, training, evaluation, benchmark")
    vo_sub = vo.add_subparsers(dest="vo_command", metavar="ACTION", required=True)

    def profile_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("--profile", choices=("smoke", "quick", "paper"), default="quick",
                       help="sizes: smoke (tests), quick (2-core laptop), paper (default quick)")
        p.add_argument("--config", metavar="FILE", help="a YAML file of overrides")
        p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                       help="override one key, e.g. --set vo.epochs=3 (repeatable)")

    def pair_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("--spec", default="emqa", help="action spec: emqa (0.10 m, 9 deg) or pointnav (0.25 m, 30 deg)")
        p.add_argument("--actuation-noise", metavar="[ROBOT/]CONTROLLER[:MULT]",
                       help="drive the pair episodes with LoCoBot actuation noise, e.g. ILQR:1.0 (default none)")
        p.add_argument("--scenes", metavar="DIR", help="train on these scenes (default: generated houses, vo.houses)")

    p_vtrain = vo_sub.add_parser("train", help="train a stage of the per-action VO models (PointNav-VO recipe)")
    p_vtrain.add_argument("--action", required=True, choices=("forward", "left", "right", "joint", "all"),
                          help="stage: forward, left, right, joint (left+right fine-tune), or all four in order")
    pair_args(p_vtrain)
    p_vtrain.add_argument("--pairs", metavar="DIR", help="read the pairs from a 'vo pairs' folder instead of rendering")
    p_vtrain.add_argument("--width", choices=("half", "full"), default="half",
                          help="ResNet-18 width: half (PointNav-VO, default) or full")
    p_vtrain.add_argument("--logvar", action="store_true", help="also predict per-axis log-variances (Gaussian NLL)")
    p_vtrain.add_argument("--mirror", action="store_true", help="left/right mirror augmentation (Partsey et al.)")
    p_vtrain.add_argument("--no-calibrate", action="store_true",
                          help="keep the trained output bias (default: recalibrate it in closed form after training)")
    profile_args(p_vtrain)
    p_vtrain.add_argument("--out", required=True, metavar="DIR", help="models directory: one run per stage in DIR/<stage>")
    p_vtrain.add_argument("--resume", action="store_true", help="continue an interrupted run from its train_state.pt")
    p_vtrain.add_argument("--force", action="store_true", help="start over in a directory holding an earlier run")
    p_vtrain.add_argument("--quiet", action="store_true", help="no progress bars")

    p_vpairs = vo_sub.add_parser("pairs", help="render the pair datasets once into folders of HDF5 shards")
    pair_args(p_vpairs)
    p_vpairs.add_argument("--actions", default="forward,left,right", help="comma-separated (default forward,left,right)")
    p_vpairs.add_argument("--shard-size", type=int, default=1024, help="pairs per HDF5 shard (default 1024)")
    profile_args(p_vpairs)
    p_vpairs.add_argument("--out", required=True, metavar="DIR", help="writes DIR/{train,val}/<action>/")
    p_vpairs.add_argument("--quiet", action="store_true", help="no progress bars")

    p_veval = vo_sub.add_parser("eval", help="EMQA Table 2 egomotion rows: VO integrated along tours, with baselines")
    p_veval.add_argument("--models", required=True, metavar="DIR", help="models directory of the re-trained VO (emqa spec)")
    p_veval.add_argument("--models-pretrained", metavar="DIR",
                         help="models directory of the 'pre-trained' VO (trained on the pointnav spec)")
    p_veval.add_argument("--compare", action="append", default=[], metavar="LABEL=DIR",
                         help="another models directory to evaluate, as a row LABEL (repeatable)")
    p_veval.add_argument("--tours", required=True, metavar="DIR", help="a 'tours make' directory")
    p_veval.add_argument("--scenes", metavar="DIR", help="the scenes of --tours (default: as recorded in its config.yaml)")
    p_veval.add_argument("--actuation-noise", metavar="[ROBOT/]CONTROLLER[:MULT]",
                         help="drive the tours open loop with this noise (e.g. ILQR:1.0); default: the GT tours")
    p_veval.add_argument("--seed", type=int, default=0, help="seed of the actuation noise (default 0)")
    p_veval.add_argument("--max-tours", type=int, help="evaluate the first N tours only")
    p_veval.add_argument("--max-steps", type=int, help="crop each tour to its first N steps")
    p_veval.add_argument("--no-open3d", action="store_true", help="skip the Open3D RGB-D odometry baseline")
    p_veval.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p_veval.add_argument("--force", action="store_true", help="overwrite the results of an earlier run in --out")
    p_veval.add_argument("--quiet", action="store_true", help="no progress bars")

    p_vbench = vo_sub.add_parser("bench", help="training-loop samples/s (data included) vs the model's own rate")
    p_vbench.add_argument("--pairs", type=int, default=512, help="pairs per epoch (default 512)")
    p_vbench.add_argument("--epochs", type=int, help="epochs timed (default: the profile's vo.epochs)")
    p_vbench.add_argument("--seed", type=int, default=0, help="seed of the benchmark houses and pairs (default 0)")
    p_vbench.add_argument("--pair-folder", metavar="DIR",
                          help="read the pairs from this pair folder (vo pairs --out DIR) instead of rendering them")
    profile_args(p_vbench)
    p_vbench.add_argument("--json", action="store_true", help="print one JSON object")

    ego = sub.add_parser("ego", help="the learned egocentric RGB-D encoder whose features the memory projects")
    ego_sub = ego.add_subparsers(dest="ego_command", metavar="ACTION", required=True)
    p_etrain = ego_sub.add_parser("train", help="train the encoder on frames rendered in generated houses")
    profile_args(p_etrain)
    p_etrain.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p_etrain.add_argument("--force", action="store_true", help="overwrite the results of an earlier run in --out")
    p_etrain.add_argument("--quiet", action="store_true", help="no progress bars")

    memory = sub.add_parser("memory", help="scene memory: egocentric features projected into a top-down map")
    memory_sub = memory.add_subparsers(dest="memory_command", metavar="ACTION", required=True)
    p_mbuild = memory_sub.add_parser("build", help="the episodes of a tours directory (projection, features, GT maps, "
                                                   "questions) under one pose source")
    p_mbuild.add_argument("--tours", required=True, metavar="DIR", help="a 'posenoise tours make' directory")
    p_mbuild.add_argument("--scenes", metavar="DIR", help="its scenes (default: the ones recorded in DIR/config.yaml)")
    p_mbuild.add_argument("--pose", default="gt", metavar="SOURCE",
                          help="gt | independent:[ROBOT/]CTRL[:MULT] | perturb:... | dead_reckoning:... | vo:DIR[@CTRL[:MULT]] | "
                               "smoothed:gtsam|isam2|ekf|ukf:vo:DIR@CTRL[:MULT] (default gt)")
    p_mbuild.add_argument("--features", default="oracle", metavar="SOURCE",
                          help="oracle (one-hot labels) or learned:DIR (an 'ego train' directory; default oracle)")
    p_mbuild.add_argument("--short", action="store_true", help="the short tours (DIR/short), cropped to memory.crop_cells")
    p_mbuild.add_argument("--limit", type=int, metavar="N", help="only the first N tours")
    profile_args(p_mbuild)
    p_mbuild.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p_mbuild.add_argument("--force", action="store_true", help="overwrite the results of an earlier run in --out")
    p_mbuild.add_argument("--quiet", action="store_true", help="no progress bars")
    p_mbench = memory_sub.add_parser("bench", help="frames/s of projection + update vs a bare scatter_reduce of the same points")
    p_mbench.add_argument("--size", type=int, default=128, help="square depth image size in pixels (default 128)")
    p_mbench.add_argument("--cells", type=int, default=250, help="map side in cells (default 250, the paper's crop)")
    p_mbench.add_argument("--cell-size", type=float, default=0.05, help="cell size in metres (default 0.05)")
    p_mbench.add_argument("--features", type=int, default=64, help="feature channels C (default 64, the paper's)")
    p_mbench.add_argument("--memory-dim", type=int, default=256, help="GRU state size D (default 256)")
    p_mbench.add_argument("--frames", type=int, default=64, help="frames per timed run (default 64)")
    p_mbench.add_argument("--repeats", type=int, default=5, help="timed runs, best kept (default 5)")
    p_mbench.add_argument("--update", default="mean", choices=("mean", "max"), help="the scatter update timed (default mean)")
    p_mbench.add_argument("--seed", type=int, default=0, help="seed of the benchmark house and tour (default 0)")
    p_mbench.add_argument("--json", action="store_true", help="print one JSON object")

    semmap = sub.add_parser("semmap", help="semantic top-down maps from the memory (SMNet decoder, EgoSemSeg)")
    semmap_sub = semmap.add_subparsers(dest="semmap_command", metavar="ACTION", required=True)
    p_strain = semmap_sub.add_parser("train", help="train the memory + decoder end to end on episodes (memory build)")
    p_strain.add_argument("--episodes", required=True, metavar="DIR", help="a 'memory build' directory (short tours)")
    p_strain.add_argument("--update", default="gru", choices=("gru", "mean", "max"), help="memory update (default gru)")
    p_strain.add_argument("--epochs", type=int, default=10, help="epochs (default 10)")
    p_strain.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate (default 1e-3)")
    p_strain.add_argument("--init", metavar="DIR", help="start from this 'semmap train' model (fine-tuning)")
    profile_args(p_strain)
    p_strain.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p_strain.add_argument("--force", action="store_true", help="overwrite the results of an earlier run in --out")
    p_strain.add_argument("--quiet", action="store_true", help="no progress bars")
    p_seval = semmap_sub.add_parser("eval", help="mIoU / accuracy / boundary F1 of the model and of EgoSemSeg")
    p_seval.add_argument("--model", required=True, metavar="DIR", help="a 'semmap train' directory")
    p_seval.add_argument("--episodes", required=True, metavar="DIR", help="a 'memory build' directory (held-out houses)")
    p_seval.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p_seval.add_argument("--force", action="store_true", help="overwrite the results of an earlier run in --out")

    qa = sub.add_parser("qa", help="EMQA question answering on the memory: LingUNet, LangOnly, SMNetDecoder")
    qa_sub = qa.add_subparsers(dest="qa_command", metavar="ACTION", required=True)
    for name, text in (("train", "train lingunet or langonly on episodes with a trained mapper's memory"),
                       ("eval", "IoU / recall / precision of one QA method on episodes")):
        p_q = qa_sub.add_parser(name, help=text)
        p_q.add_argument("--model", required=True, choices=("lingunet", "langonly", "smnetdecoder"), help="the QA method")
        p_q.add_argument("--temporal", action="store_true", help="feed the temporal bits (lingunet / langonly)")
        p_q.add_argument("--episodes", required=True, metavar="DIR", help="a 'memory build' directory")
        p_q.add_argument("--mapper", required=True, metavar="DIR", help="a 'semmap train' directory (its memory)")
        if name == "train":
            p_q.add_argument("--epochs", type=int, default=5, help="epochs (default 5)")
            p_q.add_argument("--init", metavar="DIR", help="start from this 'qa train' model (fine-tuning)")
        else:
            p_q.add_argument("--trained", metavar="DIR", help="the 'qa train' directory of a lingunet / langonly model")
            p_q.add_argument("--category", action="append", metavar="NAME",
                             help="only the questions about this category (one of the 12; repeatable)")
        profile_args(p_q)
        p_q.add_argument("--out", required=True, metavar="DIR", help="output directory")
        p_q.add_argument("--force", action="store_true", help="overwrite the results of an earlier run in --out")
        p_q.add_argument("--quiet", action="store_true", help="no progress bars")

    rep = sub.add_parser("reproduce", help="the whole pose-noise study in resumable stages: Table 2, Fig. 8, "
                                           "the sweep, report.md")
    profile_args(rep)
    rep.add_argument("--out", required=True, metavar="DIR",
                     help="output directory; an existing one is resumed (finished stages are kept)")
    rep.add_argument("--quiet", action="store_true", help="no progress bars (the per-stage lines remain)")

    exp = sub.add_parser("experiment", help="one experiment of the study: table2, fig8 or sweep")
    exp_sub = exp.add_subparsers(dest="experiment_command", metavar="EXPERIMENT", required=True)
    p_t2 = exp_sub.add_parser("table2", help="EMQA Table 2 (independent noise, VO) plus dead reckoning, VO and "
                                             "VO + smoothers on driven tours")
    p_t2.add_argument("--tours", required=True, metavar="DIR", help="a 'tours make' directory (whole tours)")
    p_t2.add_argument("--vo", required=True, metavar="DIR", help="a 'vo train --action all' directory")
    p_t2.add_argument("--vo-pretrained", metavar="DIR", help="VO models of another spec, applied zero-shot")
    p_t2.add_argument("--noise", default="ILQR:1.0", metavar="[ROBOT/]CTRL[:MULT]",
                      help="Noise1x and the driving noise (default ILQR:1.0)")
    p_t2.add_argument("--smoothers", default="gtsam,isam2,ekf,ukf", help="comma-separated (default all four)")
    p_t2.add_argument("--max-steps", type=int, metavar="N", help="crop each tour to its first N steps")
    p_t2.add_argument("--seed", type=int, default=0, help="seed of the noise draws (default 0)")
    p_t2.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p_t2.add_argument("--force", action="store_true", help="overwrite the results of an earlier run in --out")
    p_t2.add_argument("--quiet", action="store_true", help="no progress bars")
    p_cal = exp_sub.add_parser("calibrate", help="fit the smoother's joint (action, VO) noise on calibration tours "
                                                 "and store it beside the VO models")
    p_cal.add_argument("--vo", required=True, metavar="DIR", help="a 'vo train --action all' directory (written into)")
    p_cal.add_argument("--tours", required=True, metavar="DIR", help="tours of calibration houses (not the test ones)")
    p_cal.add_argument("--noise", default="ILQR:1.0", metavar="[ROBOT/]CTRL[:MULT]", help="the driving noise")
    p_cal.add_argument("--max-steps", type=int, metavar="N", help="crop each tour to its first N steps")
    p_cal.add_argument("--seed", type=int, default=0, help="seed of the noise draws (default 0)")
    p_cal.add_argument("--quiet", action="store_true", help="no progress bars")
    for name, text in (("fig8", "EMQA Fig. 8 over seeds (train GT / Noise1x, eval GT / Noise1x / VO / smoothed)"),
                       ("sweep", "Fig. 8's models (and, if needed, the models themselves) against the noise multiplier")):
        p_e = exp_sub.add_parser(name, help=text)
        p_e.add_argument("--train-tours", required=True, metavar="DIR", help="a 'tours make' directory with short tours")
        p_e.add_argument("--test-tours", required=True, metavar="DIR", help="the same for held-out houses")
        p_e.add_argument("--vo", metavar="DIR", help="VO models for the VO and smoothed conditions")
        profile_args(p_e)
        p_e.add_argument("--out", required=True, metavar="DIR", help="output directory; an existing one is resumed")
        p_e.add_argument("--quiet", action="store_true", help="no progress bars")

    s2r = sub.add_parser("sim2real", help="real TUM RGB-D frames: the paper's preprocessing, Open3D / learned VO / "
                         "DVO / zero motion against motion capture, and scene memories from GT and noisy poses")
    s2r.add_argument("--tum", required=True, metavar="DIR",
                     help="a TUM RGB-D sequence folder (rgb.txt, depth.txt, groundtruth.txt, [associations.txt])")
    s2r.add_argument("--every", type=int, default=10, metavar="K", help="keep every K-th frame (default 10; 1 = all)")
    s2r.add_argument("--blur", type=float, default=100.0, metavar="V",
                     help="drop frames whose variance of the Laplacian is below V (default 100; 0 = keep all)")
    s2r.add_argument("--erode", type=int, default=20, metavar="PX",
                     help="erode the valid-depth mask with a disk of PX pixels (default 20; 0 = none)")
    s2r.add_argument("--undistort", action="store_true", help="remove the lens distortion of fr1/fr2 first")
    s2r.add_argument("--camera", choices=("fr1", "fr2", "fr3"), help="the camera (default: from the folder name)")
    s2r.add_argument("--vo", metavar="DIR", help="learned VO models (posenoise vo train --out DIR) for the learned-VO rows")
    s2r.add_argument("--dvo", metavar="FILE", help="a shipped TUM-format estimate for a reference row "
                     "(e.g. data/trajectories/freiburg1_rpy-dvo_first100.txt)")
    s2r.add_argument("--ego", metavar="DIR", help="a learned egocentric encoder (posenoise ego train) for the semantic map")
    s2r.add_argument("--mapper", metavar="DIR", help="a semantic mapper (posenoise semmap train) for the semantic map")
    s2r.add_argument("--noise", default="LoCoBot:ILQR:1.0", metavar="ROBOT:CTRL:MULT",
                     help="the independent pose noise of the noisy memory (default LoCoBot:ILQR:1.0)")
    s2r.add_argument("--jacobian", choices=("color", "hybrid"), default="color",
                     help="Open3D's odometry term (default color)")
    s2r.add_argument("--seed", type=int, default=0, help="seed of the pose noise (default 0)")
    s2r.add_argument("--max-frames", type=int, metavar="N", help="use at most N frames after subsampling")
    s2r.add_argument("--skip-bad", action="store_true",
                     help="skip unreadable images and malformed lines with a warning instead of failing")
    s2r.add_argument("--out", required=True, metavar="DIR", help="output directory (results.json, PNGs)")
    s2r.add_argument("--force", action="store_true", help="overwrite the results of an earlier run in --out")

    config = sub.add_parser("config", help="show the resolved configuration of a profile")
    config_sub = config.add_subparsers(dest="config_command", metavar="ACTION", required=True)
    p_show = config_sub.add_parser("show", help="print the resolved configuration as YAML")
    p_show.add_argument("--profile", choices=("smoke", "quick", "paper"), default="quick")
    p_show.add_argument("--config", metavar="FILE", help="a YAML file of overrides")
    p_show.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override one key, e.g. --set vo.epochs=3 (repeatable)")
    return parser


def _print_result(result, label: str) -> None:
    print(f"{label}: translation error (m), {result.pairs} pairs of {result.associated} associated poses")
    if result.align.value != "none":
        print(f"  alignment {result.align.value}, scale {result.alignment.scale:.6f}")
    for key, value in result.summary().items():
        if key != "pairs":
            print(f"  {key:<7} {value:.6f}")


def _cmd_traj(args: argparse.Namespace) -> int:
    from posenoise.geometry import read_trajectory
    from posenoise.metrics import Align, DeltaUnit, MetricsError
    from posenoise.trajeval import EvalSpec, evaluate, result_row, run_demo, write_evaluation

    if args.traj_command == "demo":
        rows = run_demo(args.data, args.out, force=args.force)
        if args.json:
            print(json.dumps(rows, indent=2))
        else:
            print(f"{'sequence':<22} {'metric':<34} {'rmse (m)':>10} {'evo (m)':>10} {'pairs':>6}")
            for r in rows:
                what = f"{r['metric'].upper()} align={r['align']}" + (
                    f" delta={r['delta']:g} {r['unit']}" if r["metric"] == "rpe" else "")
                evo = f"{r['evo_rmse']:.6f}" if "evo_rmse" in r else "-"
                print(f"{r['sequence']:<22} {what:<34} {r['rmse']:>10.6f} {evo:>10} {r['pairs']:>6}")
            print(f"results in {args.out}/results.json")
        return 0

    ref = read_trajectory(args.ref, fmt=args.format)
    est = read_trajectory(args.est, fmt=args.format)
    if args.format == "kitti" and len(ref) != len(est):
        raise MetricsError(f"KITTI files have no timestamps: REF and EST must have as many poses ({len(ref)} vs {len(est)})")
    spec = EvalSpec(args.traj_command, Align.parse(args.align), max_diff=args.max_diff, offset=args.offset)
    if args.traj_command == "rpe":
        spec = EvalSpec("rpe", spec.align, delta=args.delta, unit=DeltaUnit.parse(args.unit),
                        all_pairs=args.all_pairs, max_diff=args.max_diff, offset=args.offset)
    run = None
    if args.out:  # opened first, so an unusable --out fails before the work
        from posenoise.runs import open_run

        run = open_run(args.out, experiment=f"traj_{spec.metric}", force=args.force, ref=args.ref, est=args.est,
                       format=args.format, align=spec.align.value, max_diff=spec.max_diff, offset=spec.offset,
                       delta=spec.delta, unit=spec.unit.value, all_pairs=spec.all_pairs)
    result = evaluate(ref, est, spec)
    if run is not None:
        write_evaluation(run, result, spec, stem=spec.metric, title=f"{ref.name} vs {est.name}: {spec.label()}")
        run.write_results([result_row(result, spec, reference=args.ref, estimate=args.est)])
    if args.json:
        print(json.dumps(result.summary()))
    else:
        _print_result(result, spec.label())
    return 0


def _cmd_scenes(args: argparse.Namespace) -> int:
    from posenoise.datasets.jobs import make_scenes

    rows = make_scenes(args.count, args.seed, args.out, force=args.force)
    for r in rows:
        print(f"{r['scene_id']}: {r['rooms']} rooms, {r['extent_x_m']:.1f} x {r['extent_z_m']:.1f} m, "
              f"{r['instances']} objects, {r['triangles']} triangles")
    print(f"{len(rows)} scenes in {args.out}")
    return 0


def _cmd_tours(args: argparse.Namespace) -> int:
    from posenoise.datasets.jobs import make_tours

    rows = make_tours(args.scenes, args.out, spec=args.spec, seed=args.seed, short_length=args.short_length,
                      short_count=args.short_count, force=args.force)
    for r in rows:
        print(f"{r['tour_id']}: {r['steps']} steps, {r['path_length_m']:.1f} m, rooms {r['rooms_visited']}/{r['rooms']}, "
              f"{r['collisions']} collisions, {r['short_tours']} short tours")
    print(f"{len(rows)} tours in {args.out}")
    return 0


def _cmd_sim(args: argparse.Namespace) -> int:
    from posenoise.datasets.jobs import bench_render, preview_scene

    if args.sim_command == "preview":
        from posenoise.noise.sensors import depth_noise_model, rgb_noise_model

        rgb = rgb_noise_model(args.rgb_noise, multiplier=args.noise_multiplier) if args.rgb_noise else None
        depth = depth_noise_model(args.depth_noise, multiplier=args.noise_multiplier) if args.depth_noise else None
        path = preview_scene(args.scene, args.out, tour_path=args.tour, size=args.size, spec=args.spec, seed=args.seed,
                             rgb_noise=rgb, depth_noise=depth)
        print(f"wrote {path}")
        return 0
    result = bench_render(size=args.size, frames=args.frames, seed=args.seed)
    if args.json:
        print(json.dumps(result))
    else:
        print(f"{args.size}x{args.size}, {result['triangles']} triangles: render {result['render_fps']:.0f} frames/s, "
              f"bare cast_rays {result['raycast_fps']:.0f} frames/s, ratio {result['ratio']:.2f}")
    return 0


def _cmd_noise(args: argparse.Namespace) -> int:
    from posenoise.noise.experiments import noise_sweep, noise_table

    common = dict(tours_dir=args.tours, scenes_dir=args.scenes, robot=args.robot, seed=args.seed,
                  generated=args.generate, force=args.force)
    if args.noise_command == "table":
        rows = noise_table(args.out, multipliers=args.multipliers, controller=args.controller, mode=args.mode, **common)
        print(f"{'method':<28} {'rmse_x':>8} {'rmse_z':>8} {'pred_x':>8} {'pred_z':>8} {'heading':>8}  paper x/z")
        for r in rows:
            paper = f"{r['paper_rmse_x']:.3f}/{r['paper_rmse_z']:.3f}" if "paper_rmse_x" in r else "-"
            pred = (f"{r['predicted_rmse_x']:>8.4f} {r['predicted_rmse_z']:>8.4f}" if "predicted_rmse_x" in r
                    else f"{'-':>8} {'-':>8}")
            print(f"{r['method']:<28} {r['rmse_x']:>8.4f} {r['rmse_z']:>8.4f} {pred} {r['rmse_heading_deg']:>7.2f}d  {paper}")
    else:
        rows = noise_sweep(args.out, multipliers=args.multipliers, controllers=args.controllers.split(","),
                           modes=args.modes.split(","), **common)
        for r in rows:
            print(f"{r['controller']:<13} {r['mode']:<15} {r['multiplier']:>5g}x  rmse_x {r['rmse_x']:.4f}  "
                  f"rmse_z {r['rmse_z']:.4f}")
    print(f"results in {args.out}/results.json")
    return 0


def _vo_config(args: argparse.Namespace):
    from posenoise.config import load_config

    return load_config(args.profile, file=args.config, overrides=args.set)


def _cmd_vo(args: argparse.Namespace) -> int:
    from posenoise.vo import jobs

    if args.vo_command == "train":
        results = jobs.train_command(_vo_config(args), args)
        for r in results:
            for name, mae in r.val_mae.items():
                print(f"{r.path.name:<8} {name:<8} val MAE x {mae[0] * 100:.2f} cm, z {mae[1] * 100:.2f} cm, "
                      f"yaw {math.degrees(mae[2]):.3f} deg  ({r.seconds:.0f} s)")
        print(f"models in {args.out}")
        return 0
    if args.vo_command == "pairs":
        rows = jobs.pairs_command(_vo_config(args), args)
        for r in rows:
            print(f"{r['split']:<5} {r['action']:<8} {r['pairs']:>7} pairs, {r['shards']} shards, {r['mib']:.1f} MiB")
        print(f"pair folders in {args.out}")
        return 0
    if args.vo_command == "eval":
        from posenoise.vo.evaluate import evaluate_vo

        rows = evaluate_vo(args.out, models=args.models, tours_dir=args.tours, scenes_dir=args.scenes,
                           pretrained=args.models_pretrained, compare=args.compare, actuation_noise=args.actuation_noise,
                           seed=args.seed, max_tours=args.max_tours, max_steps=args.max_steps,
                           open3d=not args.no_open3d, force=args.force, progress=not args.quiet)
        r0 = rows[0]
        print(f"{r0['tours']} tours, {r0['steps_mean']:.0f} steps ({r0['steps_min']}-{r0['steps_max']}), "
              f"{r0['path_m_mean']:.1f} m on average; actuation noise: {r0['actuation_noise'] or 'none'}")
        print(f"{'method':<28} {'rmse_x':>8} {'rmse_z':>8} {'heading':>8} {'ATE':>8} {'step_t':>8} {'step_r':>8}  paper x/z")
        for r in rows:
            paper = f"{r['paper_rmse_x']:.3f}/{r['paper_rmse_z']:.3f}" if "paper_rmse_x" in r else "-"
            print(f"{r['method']:<28} {r['rmse_x']:>8.3f} {r['rmse_z']:>8.3f} {math.degrees(r['rmse_heading']):>7.1f}d "
                  f"{r['ate_m']:>8.3f} {r['step_trans_mae_m'] * 100:>6.2f}cm {math.degrees(r['step_rot_mae_rad']):>7.2f}d  {paper}")
        print(f"results in {args.out}/results.json, trajectories in {args.out}/trajectories.png")
        return 0
    if args.vo_command == "bench":
        from posenoise.vo.bench import bench_vo

        if args.pairs < 1 or (args.epochs is not None and args.epochs < 1):
            raise PosenoiseError("--pairs and --epochs must be >= 1")
        r = bench_vo(_vo_config(args), pairs=args.pairs, epochs=args.epochs, seed=args.seed,
                     pairs_dir=args.pair_folder)
        if args.json:
            print(json.dumps(r))
        else:
            print(f"{r['image_hw'][0]}x{r['image_hw'][1]}, batch {r['batch_size']}, {r['pairs']} pairs x {r['epochs']} epochs: "
                  f"{r['source']}: loop {r['loop_sps']:.0f} samples/s (first epoch {r['first_epoch_sps']:.0f}), "
                  f"model alone {r['model_sps']:.0f} samples/s, ratio {r['ratio']:.2f}")
        return 0
    raise AssertionError(args.vo_command)


def _cmd_config(args: argparse.Namespace) -> int:
    from posenoise.config import config_to_dict, load_config

    cfg = load_config(args.profile, file=args.config, overrides=args.set)
    print(yaml.safe_dump(config_to_dict(cfg), sort_keys=False), end="")
    return 0


def _cmd_qa(args: argparse.Namespace) -> int:
    from posenoise.robustness import qa_jobs

    cfg = _vo_config(args)
    if args.qa_command == "train":
        if args.epochs < 1:
            raise PosenoiseError("--epochs must be >= 1")
        r = qa_jobs.qa_train(cfg, args.episodes, args.mapper, args.out, kind=args.model, temporal=args.temporal,
                             epochs=args.epochs, init=args.init, force=args.force, progress=not args.quiet)
        print(f"{r['epoch']} epochs: val IoU {r['val_iou']:.3f}, recall {r['val_recall']:.3f}, precision "
              f"{r['val_precision']:.3f}; model in {args.out}/model.pt")
        return 0
    r = qa_jobs.qa_eval(cfg, args.episodes, args.mapper, args.out, kind=args.model, trained=args.trained,
                        categories=args.category, force=args.force)
    print(f"{r['method']}: IoU {r['iou']:.3f}, recall {r['recall']:.3f}, precision {r['precision']:.3f} "
          f"(pooled IoU {r['pooled_iou']:.3f}) over {r['questions']} questions; poses {r['pose_source']}")
    return 0


def _cmd_semmap(args: argparse.Namespace) -> int:
    from posenoise.robustness import semmap_jobs

    if args.semmap_command == "train":
        if args.epochs < 1 or not args.lr > 0:
            raise PosenoiseError("--epochs must be >= 1 and --lr > 0")
        r = semmap_jobs.semmap_train(_vo_config(args), args.episodes, args.out, update=args.update, epochs=args.epochs,
                                     lr=args.lr, init=args.init, force=args.force, progress=not args.quiet)
        print(f"{r['epoch']} epochs: val mIoU {r['val_miou']:.3f}, accuracy {r['val_acc']:.3f}, boundary F1 "
              f"{r['val_bf1']:.3f}; model in {args.out}/model.pt")
        return 0
    rows = semmap_jobs.semmap_eval(args.model, args.episodes, args.out, force=args.force)
    for r in rows:
        print(f"{r['method']:<10} mIoU {r['miou']:.3f}  acc {r['acc']:.3f}  BF1 {r['bf1']:.3f}  ({r['episodes']} episodes, "
              f"poses {r['pose_source']})")
    print(f"results in {args.out}/results.json, maps in {args.out}/semmap.png")
    return 0


def _cmd_ego(args: argparse.Namespace) -> int:
    from posenoise.robustness.ego_train import train_ego

    row = train_ego(_vo_config(args), args.out, force=args.force, progress=not args.quiet)
    print(f"{row['epoch']} epochs: val pixel accuracy {row['val_acc']:.3f}, mIoU {row['val_miou']:.3f}; "
          f"model in {args.out}/model.pt")
    return 0


def _cmd_memory(args: argparse.Namespace) -> int:
    if args.memory_command == "build":
        from posenoise.robustness.jobs import memory_build

        if args.limit is not None and args.limit < 1:
            raise PosenoiseError("--limit must be >= 1")
        rows = memory_build(_vo_config(args), args.tours, args.out, pose=args.pose, features=args.features,
                            short=args.short, scenes_dir=args.scenes, limit=args.limit, force=args.force,
                            progress=not args.quiet)
        for r in rows:
            print(f"{r['tour_id']}: {r['frames']} frames, {r['observed_cells']} of {r['map_cells'][0]}x{r['map_cells'][1]} "
                  f"cells observed, {r['questions']} questions, pose RMSE {r['pose_rmse_m']:.3f} m")
        print(f"{len(rows)} episodes in {args.out}")
        return 0
    if args.memory_command == "bench":
        from posenoise.robustness.bench import bench_memory

        for name in ("size", "cells", "features", "memory_dim", "frames", "repeats"):
            if getattr(args, name) < 1:
                raise PosenoiseError(f"--{name.replace('_', '-')} must be >= 1")
        if not args.cell_size > 0:
            raise PosenoiseError("--cell-size must be > 0")
        r = bench_memory(size=args.size, cells=args.cells, cell_size_m=args.cell_size, feature_dim=args.features,
                         memory_dim=args.memory_dim, frames=args.frames, repeats=args.repeats, update=args.update,
                         seed=args.seed)
        if args.json:
            print(json.dumps(r))
        else:
            print(f"{args.size}x{args.size} depth -> {args.cells}x{args.cells} map, {args.features}-d features "
                  f"({r['points_per_frame']:.0f} points/frame): memory ({args.update}) {r['memory_fps']:.0f} frames/s, "
                  f"bare scatter_reduce {r['scatter_fps']:.0f} frames/s, ratio {r['ratio']:.2f}; "
                  f"GRU {args.features}->{args.memory_dim} {r['gru_fps']:.0f} frames/s")
        return 0
    raise AssertionError(args.memory_command)


def _cmd_reproduce(args: argparse.Namespace) -> int:
    from posenoise.robustness.report import reproduce

    doc = reproduce(_vo_config(args), args.out, progress=not args.quiet, log=lambda line: print(line, flush=True))
    for t in doc["targets"]:
        print(f"target: {t['target']}: {t['value']:.3f} -> {'met' if t['met'] else 'NOT met'}")
    print(f"report: {args.out}/report.md")
    return 0


def _cmd_experiment(args: argparse.Namespace) -> int:
    if args.experiment_command == "table2":
        from posenoise.robustness.experiments import table2

        if args.max_steps is not None and args.max_steps < 1:
            raise PosenoiseError("--max-steps must be >= 1")
        rows = table2(args.out, tours_dir=args.tours, vo_dir=args.vo, vo_pretrained=args.vo_pretrained, noise=args.noise,
                      smoothers=[s for s in args.smoothers.split(",") if s], seed=args.seed, max_steps=args.max_steps,
                      force=args.force, progress=not args.quiet)
        for r in rows:
            paper = f" (paper {r['paper_rmse_x']:.3f} / {r['paper_rmse_z']:.3f})" if "paper_rmse_x" in r else ""
            nees = f", NEES {r['nees_mean']:.2f}" if "nees_mean" in r else ""
            print(f"{r['method']:<34} {r['protocol']:<22} RMSE x {r['rmse_x']:.3f} z {r['rmse_z']:.3f}{paper}{nees}")
        return 0
    if args.experiment_command == "calibrate":
        from posenoise.robustness.experiments import calibrate_smoother

        if args.max_steps is not None and args.max_steps < 1:
            raise PosenoiseError("--max-steps must be >= 1")
        r = calibrate_smoother(args.vo, args.tours, noise=args.noise, seed=args.seed, max_steps=args.max_steps,
                               progress=not args.quiet)
        print(f"joint noise of {r['steps']} steps on {r['tours']} tours -> {r['file']} "
              f"(steps per (action, bumped): {r['models']})")
        return 0
    from posenoise.robustness.experiments import fig8, sweep
    from posenoise.robustness.stages import StageRunner

    cfg = _vo_config(args)
    runner = StageRunner(args.out, log=lambda line: print(line, flush=True))
    runner.adopt("inputs/tours_train", args.train_tours)
    runner.adopt("inputs/tours_test", args.test_tours)
    vo = None
    if args.vo is not None:
        vo = "inputs/vo"
        runner.adopt(vo, args.vo)
    summary = fig8(runner, cfg, train_tours="inputs/tours_train", test_tours="inputs/tours_test", vo_stage=vo,
                   progress=not args.quiet)
    if args.experiment_command == "fig8":
        for m, d in summary["metrics"].items():
            print(f"{m}: drop {d.get('drop_pct', float('nan')):+.1f}% (paper {d['paper']['drop_pct']:+.0f}%), "
                  f"gain {d.get('gain_pct', float('nan')):+.1f}% (paper {d['paper']['gain_pct']:+.0f}%)")
        print(f"results: {args.out}/fig8/eval/results.json")
        return 0
    rows = sweep(runner, cfg, test_tours="inputs/tours_test", vo_stage=vo, progress=not args.quiet)
    for r in rows:
        print(f"{r['source']:<16} x{r['multiplier']:<4g} pose RMSE {r['pose_rmse_m']:.3f} m  semmap {r['semmap_miou']:.3f}  "
              f"SMNetDecoder {r['smnetdecoder_iou']:.3f}  LingUNet {r['lingunet_iou']:.3f}")
    print(f"results: {args.out}/sweep/eval/results.json")
    return 0


def _cmd_sim2real(args: argparse.Namespace) -> int:
    from posenoise.robustness.sim2real import run_sim2real

    doc = run_sim2real(args.tum, args.out, every=args.every, blur=args.blur, erode=args.erode, undistort=args.undistort,
                       camera=args.camera, vo=args.vo, dvo=args.dvo, ego=args.ego, mapper=args.mapper, noise=args.noise,
                       jacobian=args.jacobian, seed=args.seed, skip_bad=args.skip_bad, force=args.force,
                       max_frames=args.max_frames)
    pre = doc["preprocessing"]
    print(f"frames: {pre['group']['kept']} grouped, {pre['every']['kept']} after every {pre['every']['k']}, "
          f"{pre['kept']} after the blur filter ({len(pre['blur']['dropped'])} dropped, "
          f"{len(pre['unreadable'])} unreadable)")
    for r in doc["rows"]:
        print(f"{r['method']:<26} ATE {r['ate_rmse']:.4f} m  RPE {r['rpe_trans']:.4f} m  {r['rpe_rot_deg']:.3f} deg  "
              f"end rotation error {r['end_rot_err_deg']:.2f} deg")
    m = doc["memory"]
    print(f"memory: GT vs noisy observed-cell IoU {m['observed_iou']:.3f}; semantic map {m['semantic_map']}")
    print(f"results: {args.out}/results.json")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``posenoise`` console script; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        if args.command == "traj":
            return _cmd_traj(args)
        if args.command == "config":
            return _cmd_config(args)
        if args.command == "scenes":
            return _cmd_scenes(args)
        if args.command == "tours":
            return _cmd_tours(args)
        if args.command == "sim":
            return _cmd_sim(args)
        if args.command == "noise":
            return _cmd_noise(args)
        if args.command == "vo":
            return _cmd_vo(args)
        if args.command == "memory":
            return _cmd_memory(args)
        if args.command == "ego":
            return _cmd_ego(args)
        if args.command == "semmap":
            return _cmd_semmap(args)
        if args.command == "qa":
            return _cmd_qa(args)
        if args.command == "reproduce":
            return _cmd_reproduce(args)
        if args.command == "experiment":
            return _cmd_experiment(args)
        if args.command == "sim2real":
            return _cmd_sim2real(args)
    except PosenoiseError as e:
        print(f"posenoise: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("posenoise: interrupted", file=sys.stderr)
        return 130
    parser.error(f"unknown command {args.command!r}")
    return 2


if __name__ == "__main__":
    sys.exit(main())

"""``posenoise memory``."""

from __future__ import annotations

import argparse
import json

from posenoise.cli.commands import COMMANDS
from posenoise.cli.common import add_device_arg, add_profile_args, load_profile
from posenoise.emqa.memory_bench import bench_memory
from posenoise.errors import PosenoiseError
from posenoise.robustness.memories import PIXEL_STRIDE, STEP_SIDE, memory_build
from posenoise.robustness.pose_sources import parse_pose_source


def add_parser(sub: argparse._SubParsersAction) -> None:
    memory = sub.add_parser("memory", help=COMMANDS["memory"])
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
    p_mbuild.add_argument("--step-side", type=int, default=STEP_SIDE, metavar="S",
                          help=f"keep each step's egocentric features pooled to S x S for the EgoBuffer baselines "
                               f"(default {STEP_SIDE}; 0: none)")
    p_mbuild.add_argument("--pixel-stride", type=int, default=PIXEL_STRIDE, metavar="K",
                          help=f"keep the egocentric pixel output space at every K-th pixel (default {PIXEL_STRIDE}; "
                               f"0: none)")
    add_profile_args(p_mbuild)
    add_device_arg(p_mbuild)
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
    add_device_arg(p_mbench, profile=False)
    p_mbench.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    if args.memory_command == "build":
        if args.limit is not None and args.limit < 1:
            raise PosenoiseError("--limit must be >= 1")
        rows = memory_build(load_profile(args), args.tours, args.out, pose=parse_pose_source(args.pose),
                            features=args.features,
                            short=args.short, scenes_dir=args.scenes, limit=args.limit, step_side=args.step_side,
                            pixel_stride=args.pixel_stride,
                            force=args.force,
                            progress=not args.quiet)
        for r in rows:
            print(f"{r['tour_id']}: {r['frames']} frames, {r['observed_cells']} of {r['map_cells'][0]}x{r['map_cells'][1]} "
                  f"cells observed, {r['questions']} questions, pose RMSE {r['pose_rmse_m']:.3f} m")
        print(f"{len(rows)} episodes in {args.out}")
        return 0
    if args.memory_command == "bench":
        for name in ("size", "cells", "features", "memory_dim", "frames", "repeats"):
            if getattr(args, name) < 1:
                raise PosenoiseError(f"--{name.replace('_', '-')} must be >= 1")
        if not args.cell_size > 0:
            raise PosenoiseError("--cell-size must be > 0")
        r = bench_memory(size=args.size, cells=args.cells, cell_size_m=args.cell_size, feature_dim=args.features,
                         memory_dim=args.memory_dim, frames=args.frames, repeats=args.repeats, update=args.update,
                         seed=args.seed, device=args.device)
        if args.json:
            print(json.dumps(r))
        else:
            print(f"{args.size}x{args.size} depth -> {args.cells}x{args.cells} map, {args.features}-d features "
                  f"({r['points_per_frame']:.0f} points/frame): memory ({args.update}) {r['memory_fps']:.0f} frames/s, "
                  f"bare scatter_reduce {r['scatter_fps']:.0f} frames/s, ratio {r['ratio']:.2f}; "
                  f"GRU {args.features}->{args.memory_dim} {r['gru_fps']:.0f} frames/s (on {r['device']})")
        return 0
    raise AssertionError(args.memory_command)

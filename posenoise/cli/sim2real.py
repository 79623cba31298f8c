"""``posenoise sim2real``."""

from __future__ import annotations

import argparse

from posenoise.cli.commands import COMMANDS
from posenoise.noise.actuation import LoCoBotNoise
from posenoise.sim2real.fullrate import OPEN3D_FRAMES, PAIR_PATHS
from posenoise.sim2real.run import FALLBACKS, Sim2RealOptions, run_sim2real

FLAGS = {"fpfh_voxel_m": "--fpfh-voxel"}  # library parameter -> this group's flag


def add_parser(sub: argparse._SubParsersAction) -> None:
    s2r = sub.add_parser("sim2real", help=COMMANDS["sim2real"])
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
    s2r.add_argument("--noise", default="LoCoBot/ILQR:1.0", metavar="[ROBOT/]CTRL[:MULT]",
                     help="the independent pose noise of the noisy memory (default LoCoBot/ILQR:1.0)")
    s2r.add_argument("--jacobian", choices=("color", "hybrid"), default="color",
                     help="Open3D's odometry term (default color)")
    s2r.add_argument("--open3d-frames", choices=OPEN3D_FRAMES, default="full",
                     help="Open3D's motion between kept frames: chained over every frame between them (full, the "
                     "default) or straight from one kept frame to the next (kept)")
    s2r.add_argument("--fallback", choices=FALLBACKS, default="fpfh",
                     help="a kept pair whose odometry fails its gate tries FPFH + RANSAC registration refined by "
                     "ICP (fpfh, the default) or takes no motion for the failed steps (none)")
    s2r.add_argument("--fpfh-voxel", type=float, default=0.03, metavar="M",
                     help="voxel size of the FPFH fallback's point clouds, metres (default 0.03)")
    s2r.add_argument("--seed", type=int, default=0, help="seed of the pose noise and of the fallback's RANSAC (default 0)")
    s2r.add_argument("--max-frames", type=int, metavar="N", help="use at most N frames after subsampling")
    s2r.add_argument("--skip-bad", action="store_true",
                     help="skip unreadable images and malformed lines with a warning instead of failing")
    s2r.add_argument("--out", required=True, metavar="DIR", help="output directory (results.json, PNGs)")
    s2r.add_argument("--force", action="store_true", help="overwrite the results of an earlier run in --out")


def run(args: argparse.Namespace) -> int:
    options = Sim2RealOptions(every=args.every, blur=args.blur, erode=args.erode, undistort=args.undistort,
                              camera=args.camera, max_frames=args.max_frames, skip_bad=args.skip_bad,
                              jacobian=args.jacobian, open3d_frames=args.open3d_frames, fallback=args.fallback,
                              fpfh_voxel_m=args.fpfh_voxel, noise=LoCoBotNoise.parse(args.noise), seed=args.seed)
    doc = run_sim2real(args.tum, args.out, options, vo=args.vo, dvo=args.dvo, ego=args.ego, mapper=args.mapper,
                       force=args.force)
    pre = doc["preprocessing"]
    print(f"frames: {pre['group']['kept']} grouped, {pre['every']['kept']} after every {pre['every']['k']}, "
          f"{pre['kept']} after the blur filter ({len(pre['blur']['dropped'])} dropped, "
          f"{len(pre['unreadable'])} unreadable)")
    for r in doc["rows"]:
        print(f"{r['method']:<26} ATE {r['ate_rmse']:.4f} m  RPE {r['rpe_trans']:.4f} m  {r['rpe_rot_deg']:.3f} deg  "
              f"end rotation error {r['end_rot_err_deg']:.2f} deg")
    o3d = next(r for r in doc["rows"] if r["method"] == "Open3D RGB-D odometry")
    counts = ", ".join(f"{o3d['paths'][k]} {k}" for k in PAIR_PATHS)
    print(f"Open3D kept pairs: {counts} ({o3d['steps']} odometry steps, {o3d['failed_steps']} failed the gate)")
    m = doc["memory"]
    print(f"memory: GT vs noisy observed-cell IoU {m['observed_iou']:.3f}; semantic map {m['semantic_map']}")
    print(f"results: {args.out}/results.json")
    return 0

"""``posenoise noise``."""

from __future__ import annotations

import argparse

from posenoise.cli.commands import COMMANDS
from posenoise.noise.tables import noise_sweep, noise_table
from posenoise.parallel import EXECUTOR_HELP


FLAGS = {"count": "--generate", "generated": "--generate"}  # library parameter -> this group's flag


def add_parser(sub: argparse._SubParsersAction) -> None:
    noise = sub.add_parser("noise", help=COMMANDS["noise"])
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
    p_sweep.add_argument("--executor", default="local", metavar="KIND",
                         help=f"where the grid's points run: {EXECUTOR_HELP}")


def run(args: argparse.Namespace) -> int:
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
                           modes=args.modes.split(","), executor=args.executor, **common)
        for r in rows:
            print(f"{r['controller']:<13} {r['mode']:<15} {r['multiplier']:>5g}x  rmse_x {r['rmse_x']:.4f}  "
                  f"rmse_z {r['rmse_z']:.4f}")
    print(f"results in {args.out}/results.json")
    return 0

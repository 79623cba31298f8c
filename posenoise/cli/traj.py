"""``posenoise traj``."""

from __future__ import annotations

import argparse
import json

from posenoise.cli.commands import COMMANDS
from posenoise.geometry import TRAJECTORY_FORMATS
from posenoise.metrics import Align, DeltaUnit
from posenoise.runs import open_run
from posenoise.trajeval import EvalSpec, evaluate, read_pair, result_row, run_demo, write_evaluation


def _add_traj_inputs(p: argparse.ArgumentParser) -> None:
    p.add_argument("ref", metavar="REF", help="reference trajectory file (TUM: timestamp tx ty tz qx qy qz qw)")
    p.add_argument("est", metavar="EST", help="estimated trajectory file, same format (TUM with --format euroc)")
    p.add_argument("--format", choices=TRAJECTORY_FORMATS, default="tum",
                   help="file format of REF and EST (default tum); euroc: REF is a EuRoC MAV ground-truth CSV "
                        "(state_groundtruth_estimate0/data.csv) and EST a TUM file, as evo's euroc mode")
    p.add_argument("--align", choices=("none", "se3", "sim3"), default="none",
                   help="Umeyama alignment of EST onto REF: none, se3 (evo -a), sim3 (evo -a -s); default none")
    p.add_argument("--max-diff", type=float, default=0.01, metavar="S",
                   help="largest time difference of associated poses, seconds (default 0.01, as evo)")
    p.add_argument("--offset", type=float, default=0.0, metavar="S",
                   help="time offset added to EST's timestamps, seconds (default 0)")
    p.add_argument("--json", action="store_true", help="print one JSON object: rmse mean median std min max pairs")
    p.add_argument("--out", metavar="DIR", help="also write results.json, config.yaml, the errors (CSV) and a plot")
    p.add_argument("--force", action="store_true", help="overwrite the results of an earlier run in --out")


def _print_result(result, label: str) -> None:
    print(f"{label}: translation error (m), {result.pairs} pairs of {result.associated} associated poses")
    if result.align.value != "none":
        print(f"  alignment {result.align.value}, scale {result.alignment.scale:.6f}")
    for key, value in result.summary().items():
        if key != "pairs":
            print(f"  {key:<7} {value:.6f}")


def add_parser(sub: argparse._SubParsersAction) -> None:
    traj = sub.add_parser("traj", help=COMMANDS["traj"])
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


def run(args: argparse.Namespace) -> int:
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

    ref, est = read_pair(args.ref, args.est, args.format)
    spec = EvalSpec(args.traj_command, Align.parse(args.align), max_diff=args.max_diff, offset=args.offset)
    if args.traj_command == "rpe":
        spec = EvalSpec("rpe", spec.align, delta=args.delta, unit=DeltaUnit.parse(args.unit),
                        all_pairs=args.all_pairs, max_diff=args.max_diff, offset=args.offset)
    run = None
    if args.out:  # opened first, so an unusable --out fails before the work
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

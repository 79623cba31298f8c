"""The ``posenoise`` command line: parses arguments and calls library functions, nothing else.

User errors (a bad file, an impossible option) print one line ``posenoise: error: ...`` on stderr
and exit with status 2; argparse's own usage errors exit 2 as well.
"""

from __future__ import annotations

import argparse
import json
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
    p_demo = traj_sub.add_parser("demo", help="evaluate the shared TUM RGB-D trajectories (the current main job)")
    p_demo.add_argument("--data", default="../shared/data", metavar="DIR",
                        help="the shared data root holding trajectories/ and tum/ (default ../shared/data)")
    p_demo.add_argument("--out", default="runs/demo", metavar="DIR", help="output directory (default runs/demo)")
    p_demo.add_argument("--force", action="store_true", help="overwrite the results of an earlier run in --out")
    p_demo.add_argument("--json", action="store_true", help="print the result rows as JSON")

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


def _cmd_config(args: argparse.Namespace) -> int:
    from posenoise.config import config_to_dict, load_config

    cfg = load_config(args.profile, file=args.config, overrides=args.set)
    print(yaml.safe_dump(config_to_dict(cfg), sort_keys=False), end="")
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

"""``posenoise reproduce``."""

from __future__ import annotations

import argparse

from posenoise.cli.commands import COMMANDS
from posenoise.cli.common import add_device_arg, add_profile_args, load_profile
from posenoise.parallel import EXECUTOR_HELP
from posenoise.robustness.reproduce import reproduce

FLAGS = {"executor": "--executor"}


def add_parser(sub: argparse._SubParsersAction) -> None:
    rep = sub.add_parser("reproduce", help=COMMANDS["reproduce"])
    add_profile_args(rep)
    rep.add_argument("--out", required=True, metavar="DIR",
                     help="output directory; an existing one is resumed (finished stages are kept)")
    rep.add_argument("--quiet", action="store_true", help="no progress bars (the per-stage lines remain)")
    rep.add_argument("--executor", default="local", metavar="KIND", help=f"where the stages run: {EXECUTOR_HELP}")
    add_device_arg(rep)


def run(args: argparse.Namespace) -> int:
    doc = reproduce(load_profile(args), args.out, progress=not args.quiet, log=lambda line: print(line, flush=True),
                    executor=args.executor)
    for t in doc["targets"]:
        print(f"target: {t['target']}: {t['value']:.3f} -> {'met' if t['met'] else 'NOT met'}")
    print(f"report: {args.out}/report.md")
    return 0

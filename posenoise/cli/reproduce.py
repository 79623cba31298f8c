"""``posenoise reproduce``."""

from __future__ import annotations

import argparse

from posenoise.cli.commands import COMMANDS
from posenoise.cli.common import add_profile_args, load_profile
from posenoise.robustness.reproduce import reproduce


def add_parser(sub: argparse._SubParsersAction) -> None:
    rep = sub.add_parser("reproduce", help=COMMANDS["reproduce"])
    add_profile_args(rep)
    rep.add_argument("--out", required=True, metavar="DIR",
                     help="output directory; an existing one is resumed (finished stages are kept)")
    rep.add_argument("--quiet", action="store_true", help="no progress bars (the per-stage lines remain)")


def run(args: argparse.Namespace) -> int:
    doc = reproduce(load_profile(args), args.out, progress=not args.quiet, log=lambda line: print(line, flush=True))
    for t in doc["targets"]:
        print(f"target: {t['target']}: {t['value']:.3f} -> {'met' if t['met'] else 'NOT met'}")
    print(f"report: {args.out}/report.md")
    return 0

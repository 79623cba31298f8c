"""``posenoise bench``."""

from __future__ import annotations

import argparse
import json

from posenoise.benchmarks import bench_table, run_benches
from posenoise.cli.commands import COMMANDS


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help=COMMANDS["bench"])
    p.add_argument("--runs", type=int, default=3, help="runs of every bench (default 3)")
    p.add_argument("--quick", action="store_true", help="tiny sizes (the tests'; the figures mean nothing)")
    p.add_argument("--json", action="store_true", help="print one JSON object (the host under 'host')")


def run(args: argparse.Namespace) -> int:
    doc = run_benches(runs=args.runs, quick=args.quick,
                      progress=(lambda line: None) if args.json else (lambda line: print(line, flush=True)))
    if args.json:
        print(json.dumps(doc))
    else:
        for line in bench_table(doc):
            print(line)
    return 0

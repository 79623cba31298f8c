"""``posenoise gpu-check``."""

from __future__ import annotations

import argparse

from posenoise.cli.commands import COMMANDS


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("gpu-check", help=COMMANDS["gpu-check"])
    p.add_argument("--device", default="cuda", metavar="NAME", help="the device to check (default cuda)")
    p.add_argument("--quick", action="store_true", help="tiny sizes (the test suite's run on the CPU)")
    p.add_argument("--out", default="runs/gpu-check.json", metavar="FILE",
                   help="the JSON written (default runs/gpu-check.json)")


def run(args: argparse.Namespace) -> int:
    from posenoise.robustness.gpucheck import gpu_check, summary_lines

    doc = gpu_check(args.out, device=args.device, quick=args.quick)
    for line in summary_lines(doc):
        print(line)
    print(f"written: {args.out} ({doc['seconds']:.0f} s)")
    return 0

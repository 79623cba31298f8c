"""``posenoise fig8``."""

from __future__ import annotations

import argparse

from posenoise.cli.commands import COMMANDS
from posenoise.cli.common import add_profile_args, load_profile
from posenoise.robustness.fig8_study import FIG8_PARTS, fig8_study


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fig8", help=COMMANDS["fig8"])
    add_profile_args(p)
    p.add_argument("--part", default="headline", choices=FIG8_PARTS,
                   help="headline (the base setup), ablation (one factor at a time) or all (default headline)")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="output directory; an existing one is resumed (finished stages are kept)")
    p.add_argument("--workers", type=int, default=1, metavar="N",
                   help="run the model and evaluation stages on N processes (default 1; docs/fig8.md)")
    p.add_argument("--record", metavar="DIR", default=None,
                   help="keep the study's record in DIR (its finished stages without their weights, the summary and "
                        "the report; e.g. a folder in git): brought into --out first, copied back after every stage")
    p.add_argument("--report-only", action="store_true",
                   help="run nothing: write the summary and report.md from the seeds finished so far")
    p.add_argument("--quiet", action="store_true", help="no progress bars (the per-stage lines remain)")


def run(args: argparse.Namespace) -> int:
    doc = fig8_study(load_profile(args), args.out, part=args.part, progress=not args.quiet, workers=args.workers,
                     record=args.record, report_only=args.report_only, log=lambda line: print(line, flush=True))
    for name, entry in doc["setups"].items():
        for key, block in entry["summary"].items():
            gains = ", ".join(f"{m} {block[m]['gain_pct']['mean']:+.1f} %" for m in block
                              if isinstance(block[m], dict) and block[m]["gain_pct"]["mean"] is not None)
            print(f"{name} {key}: gain after retraining {gains}")
    print(f"report: {args.out}/report.md")
    return 0

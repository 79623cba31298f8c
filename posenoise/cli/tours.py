"""``posenoise tours``."""

from __future__ import annotations

import argparse

from posenoise.cli.commands import COMMANDS
from posenoise.datasets.jobs import make_tours


def add_parser(sub: argparse._SubParsersAction) -> None:
    tours = sub.add_parser("tours", help=COMMANDS["tours"])
    tours_sub = tours.add_subparsers(dest="tours_command", metavar="ACTION", required=True)
    p_tmake = tours_sub.add_parser("make", help="one whole-house tour per scene, plus short tours")
    p_tmake.add_argument("--scenes", required=True, metavar="DIR", help="a directory made by 'posenoise scenes make'")
    p_tmake.add_argument("--spec", default="emqa", help="action spec: emqa (0.10 m, 9 deg) or pointnav (0.25 m, 30 deg)")
    p_tmake.add_argument("--seed", type=int, default=0, help="seed of the start rooms, headings, windows (default 0)")
    p_tmake.add_argument("--short-length", type=int, default=20, help="frames per short tour (default 20)")
    p_tmake.add_argument("--short-count", type=int, default=50, help="short tours per house, 0 for none (default 50)")
    p_tmake.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p_tmake.add_argument("--force", action="store_true", help="overwrite the results of an earlier run in --out")


def run(args: argparse.Namespace) -> int:
    rows = make_tours(args.scenes, args.out, spec=args.spec, seed=args.seed, short_length=args.short_length,
                      short_count=args.short_count, force=args.force)
    for r in rows:
        print(f"{r['tour_id']}: {r['steps']} steps, {r['path_length_m']:.1f} m, rooms {r['rooms_visited']}/{r['rooms']}, "
              f"{r['collisions']} collisions, {r['short_tours']} short tours")
    print(f"{len(rows)} tours in {args.out}")
    return 0

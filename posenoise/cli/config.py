"""``posenoise config``."""

from __future__ import annotations

import argparse

import yaml

from posenoise.cli.commands import COMMANDS
from posenoise.config import config_to_dict, load_config


def add_parser(sub: argparse._SubParsersAction) -> None:
    config = sub.add_parser("config", help=COMMANDS["config"])
    config_sub = config.add_subparsers(dest="config_command", metavar="ACTION", required=True)
    p_show = config_sub.add_parser("show", help="print the resolved configuration as YAML")
    p_show.add_argument("--profile", choices=("smoke", "quick", "paper"), default="quick")
    p_show.add_argument("--config", metavar="FILE", help="a YAML file of overrides")
    p_show.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override one key, e.g. --set vo.epochs=3 (repeatable)")


def run(args: argparse.Namespace) -> int:
    cfg = load_config(args.profile, file=args.config, overrides=args.set)
    print(yaml.safe_dump(config_to_dict(cfg), sort_keys=False), end="")
    return 0

"""``posenoise ego``."""

from __future__ import annotations

import argparse

from posenoise.cli.commands import COMMANDS
from posenoise.cli.common import add_device_arg, add_profile_args, load_profile
from posenoise.emqa.ego_train import train_ego
from posenoise.training import Runtime


def add_parser(sub: argparse._SubParsersAction) -> None:
    ego = sub.add_parser("ego", help=COMMANDS["ego"])
    ego_sub = ego.add_subparsers(dest="ego_command", metavar="ACTION", required=True)
    p_etrain = ego_sub.add_parser("train", help="train the encoder on frames rendered in generated houses")
    add_profile_args(p_etrain)
    add_device_arg(p_etrain)
    p_etrain.add_argument("--no-tensorboard", action="store_true",
                          help="no TensorBoard event files (default: DIR/tensorboard, beside log.csv)")
    p_etrain.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p_etrain.add_argument("--force", action="store_true", help="overwrite the results of an earlier run in --out")
    p_etrain.add_argument("--quiet", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    cfg = load_profile(args)
    runtime = Runtime.create(cfg.runtime.device, distributed=True)  # joins torchrun's processes when started by it
    row = train_ego(cfg, args.out, force=args.force, progress=not args.quiet, runtime=runtime,
                    tensorboard=not args.no_tensorboard)
    if not runtime.is_main:  # another torchrun process: rank 0 reports
        return 0
    print(f"{row['epoch']} epochs: val pixel accuracy {row['val_acc']:.3f}, mIoU {row['val_miou']:.3f}; "
          f"model in {args.out}/model.pt")
    return 0

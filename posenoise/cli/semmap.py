"""``posenoise semmap``."""

from __future__ import annotations

import argparse

from posenoise.cli.commands import COMMANDS
from posenoise.cli.common import add_device_arg, add_profile_args, load_profile
from posenoise.emqa import semmap_train as semmap_jobs
from posenoise.errors import PosenoiseError
from posenoise.training import Runtime, Stopping

FLAGS = {"max_epochs": "--epochs", "patience": "--patience", "batch_episodes": "--batch-episodes"}


def add_parser(sub: argparse._SubParsersAction) -> None:
    semmap = sub.add_parser("semmap", help=COMMANDS["semmap"])
    semmap_sub = semmap.add_subparsers(dest="semmap_command", metavar="ACTION", required=True)
    p_strain = semmap_sub.add_parser("train", help="train the memory + decoder end to end on episodes (memory build)")
    p_strain.add_argument("--episodes", required=True, metavar="DIR", help="a 'memory build' directory (short tours)")
    p_strain.add_argument("--update", default="gru", choices=("gru", "mean", "max"), help="memory update (default gru)")
    p_strain.add_argument("--epochs", type=int, default=10, help="at most this many epochs (default 10)")
    p_strain.add_argument("--patience", type=int, default=None,
                          help="stop after this many epochs without a better val mIoU (default: never early)")
    p_strain.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate (default 1e-3)")
    p_strain.add_argument("--batch-episodes", type=int, default=1, metavar="N",
                          help="episodes a step, their losses averaged (default 1, SMNet's); under torchrun give "
                               ">= the processes, each takes its share")
    p_strain.add_argument("--init", metavar="DIR", help="start from this 'semmap train' model (fine-tuning)")
    add_device_arg(p_strain)
    add_profile_args(p_strain)
    p_strain.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p_strain.add_argument("--force", action="store_true", help="overwrite the results of an earlier run in --out")
    p_strain.add_argument("--quiet", action="store_true", help="no progress bars")
    p_seval = semmap_sub.add_parser("eval", help="mIoU / accuracy / boundary F1 of the model and of EgoSemSeg")
    p_seval.add_argument("--model", required=True, metavar="DIR", help="a 'semmap train' directory")
    p_seval.add_argument("--episodes", required=True, metavar="DIR", help="a 'memory build' directory (held-out houses)")
    add_device_arg(p_seval)
    add_profile_args(p_seval)
    p_seval.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p_seval.add_argument("--force", action="store_true", help="overwrite the results of an earlier run in --out")


def run(args: argparse.Namespace) -> int:
    cfg = load_profile(args)
    if args.semmap_command == "train":
        if not args.lr > 0:
            raise PosenoiseError("--lr must be > 0")
        stopping = Stopping(patience=args.epochs if args.patience is None else args.patience, max_epochs=args.epochs)
        runtime = Runtime.create(cfg.runtime.device, distributed=True)  # joins torchrun's processes when started by it
        r = semmap_jobs.semmap_train(cfg, args.episodes, args.out, update=args.update, stopping=stopping, lr=args.lr,
                                     batch_episodes=args.batch_episodes, init=args.init, force=args.force,
                                     progress=not args.quiet, runtime=runtime)
        if not runtime.is_main:  # another torchrun process: rank 0 reports
            return 0
        state = "converged" if r["converged"] else "at the epoch cap"
        print(f"best of {r['stopped_epoch']} epochs ({state}): epoch {r['epoch']}, val mIoU {r['val_miou']:.3f}, "
              f"accuracy {r['val_acc']:.3f}, boundary F1 {r['val_bf1']:.3f}; model in {args.out}/model.pt")
        return 0
    rows = semmap_jobs.semmap_eval(args.model, args.episodes, args.out, force=args.force, device=cfg.runtime.device)
    for r in rows:
        print(f"{r['method']:<10} mIoU {r['miou']:.3f}  acc {r['acc']:.3f}  BF1 {r['bf1']:.3f}  ({r['episodes']} episodes, "
              f"poses {r['pose_source']})")
    print(f"results in {args.out}/results.json, maps in {args.out}/semmap.png")
    return 0

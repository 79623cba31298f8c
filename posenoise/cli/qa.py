"""``posenoise qa``."""

from __future__ import annotations

import argparse

from posenoise.cli.commands import COMMANDS
from posenoise.cli.common import add_device_arg, add_profile_args, load_profile
from posenoise.emqa import qa_train as qa_jobs
from posenoise.parallel import EXECUTOR_HELP
from posenoise.robustness.table1 import run_table1
from posenoise.training import Runtime, Stopping

FLAGS = {"max_epochs": "--epochs", "patience": "--patience"}


def add_parser(sub: argparse._SubParsersAction) -> None:
    qa = sub.add_parser("qa", help=COMMANDS["qa"])
    qa_sub = qa.add_subparsers(dest="qa_command", metavar="ACTION", required=True)
    for name, text in (("train", "train lingunet, langonly (on a trained mapper's memory) or an EgoBuffer baseline "
                                 "(on the episodes' per-step volumes)"),
                       ("eval", "IoU / recall / precision of one QA method on episodes")):
        p_q = qa_sub.add_parser(name, help=text)
        p_q.add_argument("--model", required=True, choices=qa_jobs.QA_MODELS, help="the QA method")
        p_q.add_argument("--temporal", action="store_true", help="feed the temporal bits (lingunet / langonly)")
        p_q.add_argument("--episodes", required=True, metavar="DIR", help="a 'memory build' directory")
        p_q.add_argument("--mapper", metavar="DIR",
                         help="a 'semmap train' directory (its memory; every method but the EgoBuffer ones)")
        if name == "train":
            p_q.add_argument("--epochs", type=int, default=5, help="at most this many epochs (default 5)")
            p_q.add_argument("--patience", type=int, default=None,
                             help="stop after this many epochs without a better val IoU (default: never early)")
            p_q.add_argument("--init", metavar="DIR", help="start from this 'qa train' model (fine-tuning)")
        else:
            p_q.add_argument("--trained", metavar="DIR", help="the 'qa train' directory of a trained model")
            p_q.add_argument("--category", action="append", metavar="NAME",
                             help="only the questions about this category (one of the 12; repeatable)")
        add_device_arg(p_q)
        add_profile_args(p_q)
        p_q.add_argument("--out", required=True, metavar="DIR", help="output directory")
        p_q.add_argument("--force", action="store_true", help="overwrite the results of an earlier run in --out")
        p_q.add_argument("--quiet", action="store_true", help="no progress bars")
    p_t = qa_sub.add_parser("table", help="EMQA Table 1 as a resumable study: every method, short and full tours, "
                                          "top-down and pixel output spaces, over the table1 section's seeds")
    add_profile_args(p_t)
    p_t.add_argument("--out", required=True, metavar="DIR", help="the study's directory (a stopped run resumes)")
    p_t.add_argument("--executor", default="local", metavar="KIND", help=f"where the stages run: {EXECUTOR_HELP}")
    p_t.add_argument("--quiet", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    cfg = load_profile(args)
    if args.qa_command == "table":
        doc = run_table1(cfg, args.out, progress=not args.quiet, log=lambda line: print(line, flush=True),
                         executor=args.executor)
        print(f"{len(doc['rows'])} rows; Table 1 in {args.out}/report.md")
        return 0
    if args.qa_command == "train":
        stopping = Stopping(patience=args.epochs if args.patience is None else args.patience, max_epochs=args.epochs)
        runtime = Runtime.create(cfg.runtime.device, distributed=True)  # joins torchrun's processes when started by it
        r = qa_jobs.qa_train(cfg, args.episodes, args.mapper, args.out, kind=args.model, temporal=args.temporal,
                             stopping=stopping, init=args.init, force=args.force, progress=not args.quiet,
                             runtime=runtime)
        if not runtime.is_main:  # another torchrun process: rank 0 reports
            return 0
        state = "converged" if r["converged"] else "at the epoch cap"
        print(f"best of {r['stopped_epoch']} epochs ({state}): epoch {r['epoch']}, val IoU {r['val_iou']:.3f}, recall {r['val_recall']:.3f}, precision "
              f"{r['val_precision']:.3f}; model in {args.out}/model.pt")
        return 0
    r = qa_jobs.qa_eval(cfg, args.episodes, args.mapper, args.out, kind=args.model, trained=args.trained,
                        categories=args.category, force=args.force)
    print(f"{r['method']}: IoU {r['iou']:.3f}, recall {r['recall']:.3f}, precision {r['precision']:.3f} "
          f"(pooled IoU {r['pooled_iou']:.3f}), AP {r['ap']:.3f} (pooled {r['pooled_ap']:.3f}) over {r['questions']} "
          f"questions; poses {r['pose_source']}")
    return 0

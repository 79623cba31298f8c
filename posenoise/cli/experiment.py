"""``posenoise experiment``."""

from __future__ import annotations

import argparse

from posenoise.cli.commands import COMMANDS
from posenoise.cli.common import add_profile_args, load_profile, parse_sizes
from posenoise.errors import PosenoiseError
from posenoise.noise.actuation import LoCoBotNoise
from posenoise.robustness.fig8 import fig8, fig8_models
from posenoise.robustness.fig8_study import check_fig8, ego_stage
from posenoise.robustness.stages import runner_for
from posenoise.robustness.sweep import sweep
from posenoise.robustness.table2 import calibrate_smoother, table2


FLAGS = {"vo_dir": "--vo", "models_dir": "--vo"}  # library parameter -> this group's flag
VO_FRAMES_HELP = ("the frames the VO predicts from: 'trained' (default: the sensor noise its models were trained "
                  "with), 'none' (clean) or NAME[:VALUE][,NAME[:VALUE]]")


TTA_HELP = ("the VO predicts with test-time augmentation (the mean of its prediction and the flipped and, for "
            "turns, swapped ones)")


def add_parser(sub: argparse._SubParsersAction) -> None:
    exp = sub.add_parser("experiment", help=COMMANDS["experiment"])
    exp_sub = exp.add_subparsers(dest="experiment_command", metavar="EXPERIMENT", required=True)
    p_t2 = exp_sub.add_parser("table2", help="EMQA Table 2 (independent noise, VO) plus dead reckoning, VO and "
                                             "VO + smoothers on driven tours")
    p_t2.add_argument("--tours", required=True, metavar="DIR", help="a 'tours make' directory (whole tours)")
    p_t2.add_argument("--vo", required=True, metavar="DIR", help="a 'vo train --action all' directory")
    p_t2.add_argument("--vo-pretrained", metavar="DIR", help="VO models of another spec, applied zero-shot")
    p_t2.add_argument("--noise", default="ILQR:1.0", metavar="[ROBOT/]CTRL[:MULT]",
                      help="Noise1x and the driving noise (default ILQR:1.0)")
    p_t2.add_argument("--smoothers", default="gtsam,isam2,ekf,ukf", help="comma-separated (default all four)")
    p_t2.add_argument("--max-steps", type=int, metavar="N", help="crop each tour to its first N steps")
    p_t2.add_argument("--seed", type=int, default=0, help="seed of the noise draws (default 0)")
    p_t2.add_argument("--sensor-noise", default="trained", metavar="trained|none|SPEC", help=VO_FRAMES_HELP + "; "
                      "with noise, the re-trained and pre-trained rows are also given on clean frames")
    p_t2.add_argument("--tta", action="store_true", help=TTA_HELP)
    p_t2.add_argument("--refine-size", metavar="WxH", help="also give the re-trained and pre-trained rows (and the "
                      "driven VO) refined by Open3D's RGB-D odometry on the agent's frames rendered at W x H (e.g. "
                      "the camera's own 96x96; a single number: square), with the VO's sensor noise, Redwood "
                      "depth corrected")
    p_t2.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p_t2.add_argument("--force", action="store_true", help="overwrite the results of an earlier run in --out")
    p_t2.add_argument("--quiet", action="store_true", help="no progress bars")
    p_cal = exp_sub.add_parser("calibrate", help="fit the smoother's joint (action, VO) noise on calibration tours "
                                                 "and store it beside the VO models")
    p_cal.add_argument("--vo", required=True, metavar="DIR", help="a 'vo train --action all' directory (written into)")
    p_cal.add_argument("--tours", required=True, metavar="DIR", help="tours of calibration houses (not the test ones)")
    p_cal.add_argument("--noise", default="ILQR:1.0", metavar="[ROBOT/]CTRL[:MULT]", help="the driving noise")
    p_cal.add_argument("--max-steps", type=int, metavar="N", help="crop each tour to its first N steps")
    p_cal.add_argument("--seed", type=int, default=0, help="seed of the noise draws (default 0)")
    p_cal.add_argument("--sensor-noise", default="trained", metavar="trained|none|SPEC", help=VO_FRAMES_HELP)
    p_cal.add_argument("--tta", action="store_true", help=TTA_HELP + " (its own calibration file, beside the plain one)")
    p_cal.add_argument("--quiet", action="store_true", help="no progress bars")
    for name, text in (("fig8", "EMQA Fig. 8 over seeds (train GT / Noise1x, eval GT / Noise1x / VO / smoothed)"),
                       ("sweep", "Fig. 8's models (and, if needed, the models themselves) against the noise multiplier")):
        p_e = exp_sub.add_parser(name, help=text)
        p_e.add_argument("--train-tours", required=True, metavar="DIR", help="a 'tours make' directory with short tours")
        p_e.add_argument("--test-tours", required=True, metavar="DIR", help="the same for held-out houses")
        p_e.add_argument("--vo", metavar="DIR", help="VO models for the VO and smoothed conditions")
        add_profile_args(p_e)
        p_e.add_argument("--out", required=True, metavar="DIR", help="output directory; an existing one is resumed")
        p_e.add_argument("--quiet", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    if args.experiment_command == "table2":
        if args.max_steps is not None and args.max_steps < 1:
            raise PosenoiseError("--max-steps must be >= 1")
        rows = table2(args.out, tours_dir=args.tours, vo_dir=args.vo, vo_pretrained=args.vo_pretrained,
                      noise=LoCoBotNoise.parse(args.noise),
                      smoothers=[s for s in args.smoothers.split(",") if s], seed=args.seed, max_steps=args.max_steps,
                      sensor_noise=args.sensor_noise, tta=args.tta,
                      refine_hw=None if args.refine_size is None else parse_sizes([args.refine_size], "--refine-size")[0],
                      force=args.force, progress=not args.quiet)
        for r in rows:
            paper = f" (paper {r['paper_rmse_x']:.3f} / {r['paper_rmse_z']:.3f})" if "paper_rmse_x" in r else ""
            nees = f", NEES {r['nees_mean']:.2f}" if "nees_mean" in r else ""
            kept = f", odometry kept {100 * r['odometry_kept']:.0f} %" if r.get("odometry_kept") is not None else ""
            print(f"{r['method']:<34} {r['protocol']:<22} RMSE x {r['rmse_x']:.3f} z {r['rmse_z']:.3f}{paper}{nees}{kept}")
        return 0
    if args.experiment_command == "calibrate":
        if args.max_steps is not None and args.max_steps < 1:
            raise PosenoiseError("--max-steps must be >= 1")
        r = calibrate_smoother(args.vo, args.tours, noise=LoCoBotNoise.parse(args.noise), seed=args.seed,
                               max_steps=args.max_steps, sensor_noise=args.sensor_noise, tta=args.tta,
                               progress=not args.quiet)
        print(f"joint noise of {r['steps']} steps on {r['tours']} tours -> {r['file']} "
              f"(steps per (action, bumped): {r['models']})")
        return 0
    cfg = load_profile(args)
    runner = runner_for(args.out, cfg.runtime.device, log=lambda line: print(line, flush=True))
    runner.adopt("inputs/tours_train", args.train_tours)
    runner.adopt("inputs/tours_test", args.test_tours)
    vo = None
    if args.vo is not None:
        vo = "inputs/vo"
        runner.adopt(vo, args.vo)
    check_fig8(cfg)
    data = {"train": "inputs/tours_train", "test": "inputs/tours_test"}
    if cfg.fig8.features == "learned":
        data["ego"] = ego_stage(runner, cfg, progress=not args.quiet)
    summary = fig8(runner, cfg, data=data, vo_stage=vo, progress=not args.quiet)
    if args.experiment_command == "fig8":
        for m, d in summary["metrics"].items():
            print(f"{m}: drop {d.get('drop_pct', float('nan')):+.1f}% (paper {d['paper']['drop_pct']:+.0f}%), "
                  f"gain {d.get('gain_pct', float('nan')):+.1f}% (paper {d['paper']['gain_pct']:+.0f}%)")
        print(f"results: {args.out}/fig8/eval/results.json")
        return 0
    features = f"learned:{runner.path(data['ego'])}" if "ego" in data else "oracle"
    rows = sweep(runner, cfg, test_tours="inputs/tours_test", vo_stage=vo, models=fig8_models(cfg, cfg.seed)["GT"],
                 features=features, features_dep=[data["ego"]] if "ego" in data else [], progress=not args.quiet)
    for r in rows:
        print(f"{r['source']:<16} x{r['multiplier']:<4g} pose RMSE {r['pose_rmse_m']:.3f} m  semmap {r['semmap_miou']:.3f}  "
              f"SMNetDecoder {r['smnetdecoder_iou']:.3f}  LingUNet {r['lingunet_iou']:.3f}")
    print(f"results: {args.out}/sweep/eval/results.json")
    return 0

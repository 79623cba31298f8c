"""``posenoise vo``."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from posenoise.cli.commands import COMMANDS
from posenoise.cli.common import add_device_arg, add_profile_args, load_profile, optional_noise, parse_sizes
from posenoise.config import Config
from posenoise.errors import PosenoiseError
from posenoise.parallel import EXECUTOR_HELP
from posenoise.training import Runtime
from posenoise.vo.bench import bench_vo
from posenoise.vo.evaluate import evaluate_vo, mean_std_text
from posenoise.datasets.vo_pairs import EPISODE_MODES
from posenoise.vo.pairs import write_pairs
from posenoise.vo.setups import SETUPS, setup_settings
from posenoise.vo.train import STAGES, StageResult, TrainSettings, settings_from_config, train_all


def _pair_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--setup", choices=SETUPS, default="emqa",
                   help="data set-up: emqa (our tours' camera, default) or challenge2020 (PointNav-VO's: pointnav "
                        "spec, 0.88 m camera, 70 deg HFOV, 341:192 frames, radius 0.18 m, Proportional 0.5x, "
                        "challenge sensor noise, its own houses); the options below override it")
    p.add_argument("--spec", help="action spec: emqa (0.10 m, 9 deg) or pointnav (0.25 m, 30 deg); default: the set-up's")
    p.add_argument("--actuation-noise", metavar="[ROBOT/]CONTROLLER[:MULT]",
                   help="drive the pair episodes with LoCoBot actuation noise, e.g. ILQR:1.0 (default: the set-up's; "
                        "emqa: none)")
    p.add_argument("--sensor-noise", metavar="NAME[:VALUE][,NAME[:VALUE]]",
                   help="sensor noise on the pair frames: gaussian, speckle, salt_and_pepper, poisson (RGB), redwood "
                        "(depth), VALUE their intensity / amount / multiplier; 'challenge' = gaussian:0.1,redwood:1; "
                        "'none' (default: the set-up's; emqa: none)")
    p.add_argument("--pair-episodes", choices=EPISODE_MODES, default="follow",
                   help="how the pair episodes meet the actuation noise: follow (PointNav-VO: the follower re-plans "
                        "from where the agent is; default) or open_loop (the noiseless plan executed blind, as "
                        "'vo eval --actuation-noise' drives its tours)")
    p.add_argument("--scenes", metavar="DIR", help="train on these scenes (default: generated houses, vo.houses)")


def add_parser(sub: argparse._SubParsersAction) -> None:
    vo = sub.add_parser("vo", help=COMMANDS["vo"])
    vo_sub = vo.add_subparsers(dest="vo_command", metavar="ACTION", required=True)

    p_vtrain = vo_sub.add_parser("train", help="train a stage of the per-action VO models (PointNav-VO recipe)")
    p_vtrain.add_argument("--action", required=True, choices=("forward", "left", "right", "joint", "all", "unified"),
                          help="stage: forward, left, right, joint (left+right fine-tune), all four in order, or "
                               "unified (one action-embedding model for every action, beside the per-action ones)")
    _pair_args(p_vtrain)
    p_vtrain.add_argument("--pairs", metavar="DIR", help="read the pairs from a 'vo pairs' folder instead of rendering")
    p_vtrain.add_argument("--workers", type=int, default=0, metavar="N",
                          help="with --pairs: N DataLoader worker processes read and augment the batches ahead of the "
                               "model step (default 0: in the main process); the weights do not depend on N")
    p_vtrain.add_argument("--width", choices=("half", "full"), default=None,
                          help="ResNet-18 width: half (PointNav-VO) or full (default: the profile's vo.base_width, "
                               "32 = half; 8 in the smoke profile)")
    p_vtrain.add_argument("--logvar", action="store_true", help="also predict per-axis log-variances (Gaussian NLL)")
    p_vtrain.add_argument("--augment", metavar="LIST",
                          help="training augmentations, comma-separated: swap (observation order, PointNav-VO), flip "
                               "(left/right mirror, Partsey et al.), or none (default: the profile's vo.augment)")
    p_vtrain.add_argument("--no-calibrate", action="store_true",
                          help="keep the trained output bias (default: recalibrate it in closed form after training)")
    p_vtrain.add_argument("--val-every", type=int, default=None, metavar="K",
                          help="the validation MAE after every K-th epoch and the last (default 1; the weights "
                               "do not depend on it, only the log's val columns, NaN between)")
    p_vtrain.add_argument("--data-seed", type=int, default=None, metavar="N",
                          help="the seed of the data (houses, their split, the pairs and their noise); default: "
                               "the training seed (the profile's seed, --set seed=K): several training seeds on "
                               "one data set take one --data-seed")
    p_vtrain.add_argument("--no-tensorboard", action="store_true",
                          help="no TensorBoard event files (default: DIR/<stage>/tensorboard, beside log.csv)")
    add_profile_args(p_vtrain)
    add_device_arg(p_vtrain)
    p_vtrain.add_argument("--out", required=True, metavar="DIR", help="models directory: one run per stage in DIR/<stage>")
    p_vtrain.add_argument("--resume", action="store_true", help="continue an interrupted run from its train_state.pt")
    p_vtrain.add_argument("--force", action="store_true", help="start over in a directory holding an earlier run")
    p_vtrain.add_argument("--quiet", action="store_true", help="no progress bars")

    p_vpairs = vo_sub.add_parser("pairs", help="render the pair datasets once into folders of HDF5 shards")
    _pair_args(p_vpairs)
    p_vpairs.add_argument("--actions", default="forward,left,right", help="comma-separated (default forward,left,right)")
    p_vpairs.add_argument("--shard-size", type=int, default=1024, help="pairs per HDF5 shard (default 1024)")
    add_profile_args(p_vpairs)
    p_vpairs.add_argument("--out", required=True, metavar="DIR", help="writes DIR/{train,val}/<action>/")
    p_vpairs.add_argument("--quiet", action="store_true", help="no progress bars")

    _add_eval_parsers(vo_sub)


def _add_eval_parsers(vo_sub) -> None:
    """``vo eval``, ``vo study`` and ``vo bench``."""
    p_veval = vo_sub.add_parser("eval", help="EMQA Table 2 egomotion rows: VO integrated along tours, with baselines")
    p_veval.add_argument("--models", required=True, metavar="DIR[,DIR...]",
                         help="models directory of the re-trained VO (emqa spec); several, comma-separated: the same "
                              "recipe's seeds, one row of mean +- std")
    p_veval.add_argument("--models-pretrained", metavar="DIR[,DIR...]",
                         help="models directory (or seeds) of the 'pre-trained' VO (pointnav spec or --setup challenge2020)")
    p_veval.add_argument("--compare", action="append", default=[], metavar="LABEL=DIR[,DIR...]",
                         help="another models directory (or seeds) to evaluate, as a row LABEL (repeatable)")
    p_veval.add_argument("--tours", required=True, metavar="DIR", help="a 'tours make' directory")
    p_veval.add_argument("--scenes", metavar="DIR", help="the scenes of --tours (default: as recorded in its config.yaml)")
    p_veval.add_argument("--actuation-noise", metavar="[ROBOT/]CONTROLLER[:MULT]",
                         help="drive the tours open loop with this noise (e.g. ILQR:1.0); default: the GT tours")
    p_veval.add_argument("--seed", type=int, default=0, help="seed of the actuation noise (default 0)")
    p_veval.add_argument("--max-tours", type=int, help="evaluate the first N tours only")
    p_veval.add_argument("--max-steps", type=int, help="crop each tour to its first N steps")
    p_veval.add_argument("--crop", type=int, metavar="N",
                         help="also score every row on each tour's first N steps (table_crop.csv; e.g. 233, SMNet's "
                              "mean tour length)")
    p_veval.add_argument("--sensor-noise", metavar="trained|NAME[:VALUE][,NAME[:VALUE]]",
                         help="sensor noise on the learned rows' frames: 'trained' (each model set's own "
                              "training noise), a spec as in 'vo train' (e.g. challenge), or none (default: "
                              "clean frames); dead reckoning and Open3D keep clean frames")
    p_veval.add_argument("--no-open3d", action="store_true", help="skip the Open3D RGB-D odometry baseline")
    p_veval.add_argument("--open3d-size", action="append", default=[], metavar="WxH",
                         help="add an Open3D row on clean frames rendered at W x H (e.g. 256x256; a single number: "
                              "square); repeatable")
    p_veval.add_argument("--tta", action="store_true",
                         help="add a '<label> + TTA' row per model set: test-time augmentation (the mean of the "
                              "prediction and its flipped and, for turns, swapped counterparts)")
    p_veval.add_argument("--tta-swap", action="store_true",
                         help="add a '<label> + TTA (swap)' row per model set: a turn averaged with its swapped "
                              "counterpart only, no mirror (the mirror is not a symmetry of the Redwood depth noise)")
    p_veval.add_argument("--refine", action="store_true",
                         help="add a '<label> + Open3D' row per model set ('+ TTA + Open3D' with --tta): Open3D's "
                              "RGB-D odometry on the row's frames, started from each prediction and kept where it "
                              "agrees with it (within ln(100) times the model's validation error per axis)")
    p_veval.add_argument("--refine-size", metavar="WxH",
                         help="with --refine: Open3D reads frames rendered at W x H (e.g. the camera's own 96x96; "
                              "a single number: square) with the row's sensor noise (default: the model's frames)")
    p_veval.add_argument("--refine-raw-depth", action="store_true",
                         help="with --refine: Open3D reads the depth as the sensor gives it (default: Redwood depth "
                              "corrected by its distortion table, the sensor's calibration; the model reads it raw)")
    add_device_arg(p_veval, profile=False)
    p_veval.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p_veval.add_argument("--force", action="store_true", help="overwrite the results of an earlier run in --out")
    p_veval.add_argument("--quiet", action="store_true", help="no progress bars")

    p_vstudy = vo_sub.add_parser("study", help="Table 2's egomotion rows over seeds and the VO ablation (resumable)")
    p_vstudy.add_argument("--seeds", type=int, default=3, help="training seeds of each Table 2 row (default 3)")
    p_vstudy.add_argument("--part", choices=("all", "table2", "ablation"), default="all",
                          help="what to run: Table 2's rows, the ablation, or both (default all)")
    p_vstudy.add_argument("--workers", type=int, default=0, metavar="N",
                          help="DataLoader workers of the pair-folder ablation row (default 0)")
    add_profile_args(p_vstudy)
    p_vstudy.add_argument("--out", required=True, metavar="DIR", help="the study's directory (resumes what is there)")
    p_vstudy.add_argument("--record", metavar="DIR", default=None,
                          help="keep the study's record in DIR (its finished stages without weights and pair shards, "
                               "and the summary; e.g. a folder in git): brought into --out first, copied back after "
                               "every stage")
    p_vstudy.add_argument("--executor", default="local", metavar="KIND", help=f"where the stages run: {EXECUTOR_HELP}")
    p_vstudy.add_argument("--quiet", action="store_true", help="no progress bars")

    p_vbench = vo_sub.add_parser("bench", help="training-loop samples/s (data included) vs the model's own rate")
    p_vbench.add_argument("--pairs", type=int, default=512, help="pairs per epoch (default 512)")
    p_vbench.add_argument("--epochs", type=int, help="epochs timed (default: the profile's vo.epochs)")
    p_vbench.add_argument("--seed", type=int, default=0, help="seed of the benchmark houses and pairs (default 0)")
    p_vbench.add_argument("--pair-folder", metavar="DIR",
                          help="read the pairs from this pair folder (vo pairs --out DIR) instead of rendering them")
    p_vbench.add_argument("--workers", type=int, default=0, metavar="N",
                          help="with --pair-folder: DataLoader worker processes making the batches (default 0)")
    add_profile_args(p_vbench)
    add_device_arg(p_vbench)
    p_vbench.add_argument("--json", action="store_true", help="print one JSON object")


_WIDTHS = {"half": 32, "full": 64}


def _settings(cfg: Config, stage: str, args: argparse.Namespace) -> TrainSettings:
    """One stage's settings from the profile, the set-up and the command's options (which win)."""
    kw = setup_settings(args.setup, image_height=cfg.vo.image_height, spec=args.spec,
                        actuation_noise=args.actuation_noise, sensor_noise=args.sensor_noise)
    if optional_noise(kw["actuation_noise"]) is None:  # "none" spelled out: no actuation noise
        kw["actuation_noise"] = None
    return settings_from_config(
        cfg, stage, **kw,
        base_width=_WIDTHS.get(getattr(args, "width", None)), predict_logvar=getattr(args, "logvar", False),
        augment=getattr(args, "augment", None), calibrate=not getattr(args, "no_calibrate", False),
        scenes_dir=None if args.scenes is None else str(Path(args.scenes).resolve()),
        pairs_dir=None if getattr(args, "pairs", None) is None else str(Path(args.pairs).resolve()),
        pair_episodes=args.pair_episodes, val_every=getattr(args, "val_every", None),
        data_seed=getattr(args, "data_seed", None))


def _train(args: argparse.Namespace) -> list[StageResult]:
    cfg = load_profile(args)
    stages = STAGES if args.action == "all" else (args.action,)
    for stage in stages:  # every stage's settings are checked before any work
        _settings(cfg, stage, args)
    runtime = Runtime.create(cfg.runtime.device, distributed=True)  # joins torchrun's processes when started by it
    args.main_process = runtime.is_main
    return train_all(lambda st: _settings(cfg, st, args), args.out, stages=stages, resume=args.resume,
                     force=args.force, progress=not args.quiet, workers=args.workers, runtime=runtime,
                     tensorboard=not args.no_tensorboard)


def _dirs(text: str) -> list[str]:
    dirs = [d.strip() for d in text.split(",") if d.strip()]
    if not dirs:
        raise PosenoiseError(f"expected DIR[,DIR...]. Got {text!r}")
    return dirs


def _compare(items: list[str]) -> list[tuple[str, list[str]]]:
    out = []
    for item in items:
        label, sep, path = item.partition("=")
        if not sep or not label.strip() or not path.strip():
            raise PosenoiseError(f"--compare takes LABEL=DIR[,DIR...]. Got {item!r}")
        out.append((label.strip(), _dirs(path)))
    return out


def _pm(r: dict, key: str, scale: float = 1.0, digits: int = 3) -> str:
    return mean_std_text(r, key, scale, digits, sep="+-")


def _print_table(rows: list[dict], title: str) -> None:
    """The evaluation's rows as text: mean +- std for rows over several seeds."""
    print(f"{title}:")
    print(f"  {'method':<34} {'rmse_x':>13} {'rmse_z':>13} {'heading d':>9} {'ATE':>13} {'drift %':>8} {'step cm':>12} "
          f"{'step deg':>12}  {'fwd cm/deg':>12} {'left cm/deg':>12} {'right cm/deg':>12}  paper x/z")
    for r in rows:
        paper = f"{r['paper_rmse_x']:.3f}/{r['paper_rmse_z']:.3f}" if "paper_rmse_x" in r else "-"
        per = " ".join(("-" if not r.get(f"{a}_steps") else f"{r[f'{a}_trans_cm']:.2f}/{r[f'{a}_rot_deg']:.2f}")
                       .rjust(12) for a in ("forward", "left", "right"))
        print(f"  {r['method']:<34} {_pm(r, 'rmse_x'):>13} {_pm(r, 'rmse_z'):>13} "
              f"{_pm(r, 'rmse_heading', math.degrees(1), 1):>9} {_pm(r, 'ate_m'):>13} {_pm(r, 'drift_pct', 1, 1):>8} "
              f"{_pm(r, 'step_trans_mae_m', 100, 2):>12} {_pm(r, 'step_rot_mae_rad', math.degrees(1), 2):>12}  "
              f"{per}  {paper}")


def run(args: argparse.Namespace) -> int:
    if args.vo_command == "train":
        results = _train(args)
        if not args.main_process:  # another torchrun process: rank 0 reports
            return 0
        for r in results:
            for name, mae in r.val_mae.items():
                print(f"{r.path.name:<8} {name:<8} val MAE x {mae[0] * 100:.2f} cm, z {mae[1] * 100:.2f} cm, "
                      f"yaw {math.degrees(mae[2]):.3f} deg  ({r.seconds:.0f} s)")
        print(f"models in {args.out}")
        return 0
    if args.vo_command == "pairs":
        cfg = load_profile(args)
        rows = write_pairs(cfg, _settings(cfg, "forward", args), args.out,
                           actions=[a.strip() for a in args.actions.split(",") if a.strip()],
                           shard_size=args.shard_size, progress=not args.quiet)
        for r in rows:
            print(f"{r['split']:<5} {r['action']:<8} {r['pairs']:>7} pairs, {r['shards']} shards, {r['mib']:.1f} MiB")
        print(f"pair folders in {args.out}")
        return 0
    if args.vo_command == "eval":
        rows = evaluate_vo(args.out, models=_dirs(args.models), tours_dir=args.tours, scenes_dir=args.scenes,
                           pretrained=None if args.models_pretrained is None else _dirs(args.models_pretrained),
                           compare=_compare(args.compare), crop_steps=args.crop,
                           actuation_noise=optional_noise(args.actuation_noise),
                           seed=args.seed, max_tours=args.max_tours, max_steps=args.max_steps,
                           open3d=not args.no_open3d, open3d_sizes=parse_sizes(args.open3d_size, "--open3d-size"), tta=args.tta,
                           refine=args.refine, tta_swap=args.tta_swap, force=args.force,
                           refine_raw_depth=args.refine_raw_depth,
                           refine_hw=None if args.refine_size is None else parse_sizes([args.refine_size],
                                                                                  "--refine-size")[0],
                           sensor_noise=args.sensor_noise, progress=not args.quiet, device=args.device)
        r0 = rows[0]
        print(f"{r0['tours']} tours, {r0['steps_mean']:.0f} steps ({r0['steps_min']}-{r0['steps_max']}), "
              f"{r0['path_m_mean']:.1f} m on average; actuation noise: {r0['actuation_noise'] or 'none'}")
        _print_table(rows, "full tours" if args.crop is None else "full length")
        if args.crop is not None:
            _print_table([{"method": r["method"], **r["crop"]} for r in rows], f"first {args.crop} steps")
        print(f"results in {args.out}/results.json, the table in {args.out}/table.csv and table.tex"
              f"{' (and table_crop.*)' if args.crop is not None else ''}, "
              f"trajectories in {args.out}/trajectories.png")
        return 0
    if args.vo_command == "study":
        from posenoise.robustness.vo_study import run_vo_study

        parts = ("table2", "ablation") if args.part == "all" else (args.part,)
        run_vo_study(args.out, load_profile(args), seeds=args.seeds, parts=parts, workers=args.workers,
                     record=args.record, progress=not args.quiet, executor=args.executor)
        print(f"summary in {args.out}/summary.md and summary.json")
        return 0
    if args.vo_command == "bench":
        if args.pairs < 1 or (args.epochs is not None and args.epochs < 1):
            raise PosenoiseError("--pairs and --epochs must be >= 1")
        cfg = load_profile(args)
        r = bench_vo(cfg, pairs=args.pairs, epochs=args.epochs, seed=args.seed, pairs_dir=args.pair_folder,
                     workers=args.workers, runtime=Runtime.create(cfg.runtime.device))
        if args.json:
            print(json.dumps(r))
        else:
            print(f"{r['image_hw'][0]}x{r['image_hw'][1]}, batch {r['batch_size']}, {r['pairs']} pairs x {r['epochs']} epochs: "
                  f"{r['source']}{', %d workers' % r['workers'] if r['workers'] else ''}: loop {r['loop_sps']:.0f} samples/s (first epoch {r['first_epoch_sps']:.0f}), "
                  f"model alone {r['model_sps']:.0f} samples/s, ratio {r['ratio']:.2f}; the step "
                  f"{r['step_gflops']:.1f} GFLOP/s ({r['step_gflop']:.3f} GFLOP a sample) = {r['peak_fraction']:.2f} of "
                  f"the host's peak {r['peak_gflops']:.1f} GFLOP/s (float32 matmul {r['matmul_gflops']:.1f}, 3x3 "
                  f"convolution {r['conv_gflops']:.1f})")
        return 0
    raise AssertionError(args.vo_command)

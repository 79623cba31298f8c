"""``posenoise sim``."""

from __future__ import annotations

import argparse
import json

from posenoise.cli.commands import COMMANDS
from posenoise.datasets.jobs import bench_render, preview_scene
from posenoise.datasets.render import RENDER_BATCH_FRAMES
from posenoise.errors import PosenoiseError
from posenoise.noise.sensors import depth_noise_model, rgb_noise_model


def add_parser(sub: argparse._SubParsersAction) -> None:
    sim = sub.add_parser("sim", help=COMMANDS["sim"])
    sim_sub = sim.add_subparsers(dest="sim_command", metavar="ACTION", required=True)
    p_prev = sim_sub.add_parser("preview", help="PNG: top-down semantic map with a tour, and RGB/depth/semantic frames")
    p_prev.add_argument("scene", metavar="SCENE", help="a scene file (.json or .ply) made by 'posenoise scenes make'")
    p_prev.add_argument("--out", required=True, metavar="FILE.png", help="the PNG to write")
    p_prev.add_argument("--tour", metavar="TOUR", help="a tour file (.json); default: generate one")
    p_prev.add_argument("--size", type=int, default=128, help="frame size in pixels (default 128)")
    p_prev.add_argument("--spec", default="emqa", help="action spec of a generated tour (default emqa)")
    p_prev.add_argument("--seed", type=int, default=0, help="seed of a generated tour and of the noise (default 0)")
    p_prev.add_argument("--rgb-noise", metavar="MODEL", help="RGB sensor noise: gaussian, speckle, salt_and_pepper, poisson")
    p_prev.add_argument("--depth-noise", metavar="MODEL", help="depth sensor noise: redwood (needs the Redwood table)")
    p_prev.add_argument("--noise-multiplier", type=float, default=1.0, help="scale of the sensor noise (default 1)")
    p_bench = sim_sub.add_parser("bench", help="frames/s of the full render vs bare cast_rays on the same rays")
    p_bench.add_argument("--size", type=int, default=128, help="square image size in pixels (default 128)")
    p_bench.add_argument("--frames", type=int, default=300, help="frames timed (default 300)")
    p_bench.add_argument("--seed", type=int, default=0, help="seed of the benchmark house (default 0)")
    p_bench.add_argument("--batches", default=str(RENDER_BATCH_FRAMES), metavar="N[,N...]",
                         help=f"frames per cast_rays call of the batched render, each timed (default "
                              f"{RENDER_BATCH_FRAMES}, the renderer's)")
    p_bench.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    if args.sim_command == "preview":
        rgb = rgb_noise_model(args.rgb_noise, multiplier=args.noise_multiplier) if args.rgb_noise else None
        depth = depth_noise_model(args.depth_noise, multiplier=args.noise_multiplier) if args.depth_noise else None
        path = preview_scene(args.scene, args.out, tour_path=args.tour, size=args.size, spec=args.spec, seed=args.seed,
                             rgb_noise=rgb, depth_noise=depth)
        print(f"wrote {path}")
        return 0
    try:
        batches = [int(b) for b in args.batches.split(",") if b.strip()]
    except ValueError:
        raise PosenoiseError(f"--batches takes N[,N...]. Got {args.batches!r}") from None
    result = bench_render(size=args.size, frames=args.frames, seed=args.seed, batches=batches)
    if args.json:
        print(json.dumps(result))
    else:
        serial = result["serial_shading_ratio"]
        batched = ", ".join(f"{b} a call {fps:.0f} ({result['batched_ratio'][b]:.2f}; shaded on one thread "
                            f"{serial[b]:.2f})" for b, fps in result["batched"].items())
        print(f"{args.size}x{args.size}, {result['triangles']} triangles, {result['threads']} threads "
              f"({result['shade_threads']} shading): bare cast_rays "
              f"{result['raycast_fps']:.0f} frames/s; render frame by frame {result['render_fps']:.0f} "
              f"({result['ratio']:.2f}), batched {batched}")
    return 0

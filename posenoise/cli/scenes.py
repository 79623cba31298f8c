"""``posenoise scenes``."""

from __future__ import annotations

import argparse

from posenoise.cli.commands import COMMANDS
from posenoise.datasets.jobs import make_scenes
from posenoise.datasets.mesh_import import import_scenes

FLAGS = {"up_axis": "--up"}


def add_parser(sub: argparse._SubParsersAction) -> None:
    scenes = sub.add_parser("scenes", help=COMMANDS["scenes"])
    scenes_sub = scenes.add_subparsers(dest="scenes_command", metavar="ACTION", required=True)
    p_smake = scenes_sub.add_parser("make", help="generate N furnished houses (PLY + JSON each)")
    p_smake.add_argument("--count", type=int, default=10, help="number of houses (default 10)")
    p_smake.add_argument("--seed", type=int, default=0, help="seed; house k uses the k-th spawned seed (default 0)")
    p_smake.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p_smake.add_argument("--force", action="store_true", help="overwrite the results of an earlier run in --out")
    p_simp = scenes_sub.add_parser("import", help="a mesh of your own (PLY, OBJ, GLB) as scene files, one per storey")
    p_simp.add_argument("file", metavar="FILE", help="the mesh: .ply (Matterport3D-style labels), .obj, .glb or .gltf")
    p_simp.add_argument("--up", default="+y", metavar="AXIS", help="the file's up axis: +y (default) or +z (Matterport3D)")
    p_simp.add_argument("--category-map", metavar="MAP",
                        help="labels: mpcat40 (Matterport3D classes) or names (part names); default PLY labels 0..12")
    p_simp.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p_simp.add_argument("--force", action="store_true", help="overwrite the results of an earlier run in --out")


def run(args: argparse.Namespace) -> int:
    if args.scenes_command == "import":
        rows = import_scenes(args.file, args.out, up_axis=args.up, category_map=args.category_map, force=args.force)
        for r in rows:
            print(f"{r['scene_id']}: storey {r['storey'] + 1}/{r['storeys']}, floor at y = {r['floor_y_m']:.3f} m in "
                  f"the file, {r['free_area_m2']:.1f} m^2 free, {r['instances']} objects, {r['triangles']} triangles")
        print(f"{len(rows)} scenes in {args.out}")
        return 0
    rows = make_scenes(args.count, args.seed, args.out, force=args.force)
    for r in rows:
        print(f"{r['scene_id']}: {r['rooms']} rooms, {r['extent_x_m']:.1f} x {r['extent_z_m']:.1f} m, "
              f"{r['instances']} objects, {r['triangles']} triangles")
    print(f"{len(rows)} scenes in {args.out}")
    return 0

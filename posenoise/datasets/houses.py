"""Procedural houses: seeded multi-room floorplans furnished with the 12 EMQA categories.

A house is a rectangle of ``width_m x depth_m`` (6-20 m a side) cut into 3-8 axis-aligned rooms by
recursive splits, walled, floored and ceiled, with doors between adjacent rooms so that every room
is reachable, and furnished with box-built objects of the EMQA categories where they belong
(beds in bedrooms, sinks and counters in kitchens and bathrooms, sofas in living rooms...).

Frame (Habitat's): x right, y up, floor at y = 0. The house's floor rectangle is
``x in [0, width_m]``, ``z in [0, depth_m]``; walls are centred on the room boundaries, so the outer
wall faces lie ``WALL_THICKNESS_M / 2`` outside it. Top-down maps use columns = x, rows = z.

Layout rules (the facts a test can check):
    rooms: recursive splits of the house rectangle, every room side >= ``MIN_ROOM_SIDE_M``;
        kinds ``living_room``, ``kitchen``, ``bedroom``, ``bathroom`` (each present whenever the room
        count allows; 3 rooms: no bathroom), then ``bedroom``, ``bathroom``, ``dining_room``, ``office``.
    doors: gaps ``DOOR_HEIGHT_M`` high and 0.9-1.0 m wide, the wall above kept (a lintel), on a
        wall shared by two rooms over at least ``door width + 2 * DOOR_CORNER_MARGIN_M``. The doors form
        a random spanning tree of the room adjacency (bathrooms as leaves where possible), plus
        sometimes one extra door, so the door graph is connected. ``metadata["doors"]`` lists them.
    furniture: each object is a few boxes in its own frame (front +z), turned by a multiple of 90
        degrees, placed with its back to a wall (most objects) or near the room's centre (dining sets);
        floor-standing objects' footprints (x/z AABBs) keep ``OBJECT_GAP_M`` apart, stay out of a
        ``DOOR_CLEARANCE_M`` deep zone in front of each door, and every placement keeps the room's
        free space, eroded by ``CORRIDOR_M / 2``, connected between all door fronts and at least
        ``FREE_FRACTION`` of the empty room's eroded area (so corridors are >= ``CORRIDOR_M`` wide).
        Stacked objects (cushions on beds and sofas, sinks on counters and vanities, wall cabinets
        above counters) rest on or hang above their support and are exempt from the footprint rule.
    labels: structure (walls, floors, ceiling, skirting, door trims) has category 0 and instance 0;
        each object has one category and a unique instance id (1, 2, ... in placement order).

Determinism: all randomness comes from one ``numpy.random.Generator``; the same seed gives
byte-identical arrays and equal metadata.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from scipy import ndimage

from posenoise.datasets.scenes import (
    Instance,
    Material,
    Room,
    Scene,
    SceneError,
    boxes_mesh,
    category_id,
)

__all__ = [
    "GENERATOR_NAME",
    "GENERATOR_VERSION",
    "ROOM_KINDS",
    "MIN_ROOMS",
    "MAX_ROOMS",
    "WALL_THICKNESS_M",
    "DOOR_HEIGHT_M",
    "generate_house",
    "generate_houses",
]

GENERATOR_NAME = "posenoise.datasets.houses"
GENERATOR_VERSION = 1

ROOM_KINDS = ("living_room", "kitchen", "bedroom", "bathroom", "dining_room", "office")
MIN_ROOMS, MAX_ROOMS = 3, 8

HOUSE_SIDE_RANGE_M = (6.0, 20.0)
ROOM_AREA_RANGE_M2 = (13.0, 22.0)  # mean floor area per room when sizing the house
MIN_ROOM_SIDE_M = 2.5
WALL_THICKNESS_M = 0.10
WALL_HEIGHT_RANGE_M = (2.5, 2.8)
DOOR_HEIGHT_M = 2.1
DOOR_WIDTHS_M = (0.9, 0.95, 1.0)
DOOR_CORNER_MARGIN_M = 0.3  # a door keeps this far from the ends of the shared wall
DOOR_CLEARANCE_M = 0.9  # keep-out depth in front of each door (and 0.1 m beside it)
CORRIDOR_M = 0.5  # narrowest passage the furniture may leave
FREE_FRACTION = 0.3  # of the empty room's eroded free area, kept connected to the doors
OBJECT_GAP_M = 0.05  # between footprints of floor-standing objects
WALL_GAP_M = 0.03  # between an object's back and the wall face
GRID_RES_M = 0.05  # traversability grid of the placement check

_HW = WALL_THICKNESS_M / 2
_SKIRT_T, _SKIRT_H = 0.015, 0.08
_TRIM_W, _TRIM_T = 0.06, 0.015
_CEILING_T = 0.1

# Category labels (1..12, EMQA order).
SHELVING, FIREPLACE, BED, TABLE, PLANT, DRAWERS = (category_id(c) for c in (
    "shelving", "fireplace", "bed", "table", "plant", "drawers"))
COUNTER, CABINET, CUSHION, SINK, SOFA, CHAIR = (category_id(c) for c in (
    "counter", "cabinet", "cushion", "sink", "sofa", "chair"))


# --------------------------------------------------------------------------------------------
# Palette: fixed colours, the seed picks among them
# --------------------------------------------------------------------------------------------

Color = tuple[float, float, float]

_WALL_COLORS: tuple[Color, ...] = (
    (0.92, 0.90, 0.85), (0.85, 0.88, 0.90), (0.93, 0.86, 0.76), (0.80, 0.86, 0.78),
    (0.90, 0.82, 0.82), (0.78, 0.80, 0.88), (0.95, 0.94, 0.92), (0.86, 0.80, 0.70),
)
_WOODS: tuple[Color, ...] = (
    (0.62, 0.45, 0.28), (0.40, 0.27, 0.17), (0.78, 0.62, 0.42), (0.70, 0.58, 0.45), (0.52, 0.33, 0.20),
)
_TILES: tuple[tuple[Color, Color], ...] = (
    ((0.92, 0.92, 0.90), (0.60, 0.62, 0.64)), ((0.85, 0.78, 0.66), (0.55, 0.42, 0.30)),
    ((0.80, 0.86, 0.88), (0.95, 0.96, 0.96)), ((0.25, 0.25, 0.27), (0.85, 0.85, 0.85)),
)
_CARPETS: tuple[Color, ...] = ((0.55, 0.58, 0.65), (0.78, 0.72, 0.60), (0.35, 0.45, 0.38), (0.62, 0.50, 0.52))
_PAINTS: tuple[Color, ...] = ((0.95, 0.95, 0.93), (0.55, 0.57, 0.60), (0.20, 0.26, 0.40), (0.60, 0.68, 0.58))
_FABRICS: tuple[Color, ...] = (
    (0.45, 0.47, 0.50), (0.18, 0.24, 0.42), (0.78, 0.60, 0.20), (0.15, 0.45, 0.45), (0.45, 0.30, 0.22),
    (0.60, 0.18, 0.18),
)
_CUSHIONS: tuple[Color, ...] = (
    (0.93, 0.90, 0.80), (0.85, 0.25, 0.22), (0.95, 0.78, 0.25), (0.25, 0.62, 0.60), (0.55, 0.35, 0.60),
)
_STONES: tuple[Color, ...] = ((0.22, 0.22, 0.24), (0.82, 0.78, 0.70), (0.93, 0.93, 0.92), (0.45, 0.40, 0.36))
_BRICKS: tuple[Color, ...] = ((0.62, 0.28, 0.20), (0.72, 0.66, 0.58), (0.48, 0.32, 0.26))
_LEAVES: tuple[Color, ...] = ((0.20, 0.50, 0.20), (0.12, 0.38, 0.15), (0.35, 0.55, 0.22))
_POTS: tuple[Color, ...] = ((0.72, 0.38, 0.22), (0.92, 0.92, 0.90), (0.30, 0.30, 0.32))
_BOOKS: tuple[Color, ...] = (
    (0.70, 0.15, 0.15), (0.15, 0.30, 0.60), (0.85, 0.75, 0.40), (0.20, 0.50, 0.30), (0.90, 0.90, 0.85),
    (0.35, 0.20, 0.35),
)


def _darker(c: Color, f: float = 0.78) -> Color:
    return (round(c[0] * f, 4), round(c[1] * f, 4), round(c[2] * f, 4))


class _MaterialTable:
    """The house's materials in order of first use; equal materials share one index."""

    def __init__(self) -> None:
        self.materials: list[Material] = []
        self._index: dict[Material, int] = {}

    def add(self, material: Material) -> int:
        if material not in self._index:
            self._index[material] = len(self.materials)
            self.materials.append(material)
        return self._index[material]


def _pick(rng: np.random.Generator, options: tuple):
    return options[int(rng.integers(len(options)))]


@dataclass
class _Style:
    """Material indices of one house's furniture (chosen once per house)."""

    wood: int
    wood2: int
    paint: int
    metal: int
    fabric: int
    cushions: tuple[int, ...]
    linen: int
    blanket: int
    stone: int
    ceramic: int
    brick: int
    soot: int
    leaves: tuple[int, ...]
    pot: int
    books: tuple[int, ...]
    trim: int
    ceiling: int


def _house_style(rng: np.random.Generator, mats: _MaterialTable) -> _Style:
    def wood(c: Color, name: str) -> int:
        return mats.add(Material(name, c, "grain", 0.04, _darker(c, 0.7)))

    w1, w2 = (int(i) for i in rng.choice(len(_WOODS), size=2, replace=False))
    paint = _pick(rng, _PAINTS)
    fabric = _pick(rng, _FABRICS)
    cushion_idx = rng.choice(len(_CUSHIONS), size=2, replace=False)
    cushions = []
    for ci in cushion_idx:
        c = _CUSHIONS[int(ci)]
        pattern = _pick(rng, ("stripes", "checker", "noise"))
        cushions.append(mats.add(Material(f"cushion_{int(ci)}_{pattern}", c, pattern, 0.06, _darker(c, 0.6))))
    blanket = _pick(rng, _CUSHIONS + _FABRICS)
    stone = _pick(rng, _STONES)
    brick = _pick(rng, _BRICKS)
    pot = _pick(rng, _POTS)
    books = tuple(int(i) for i in rng.choice(len(_BOOKS), size=3, replace=False))
    trim_white = bool(rng.random() < 0.6)
    return _Style(
        wood=wood(_WOODS[w1], f"wood_{w1}"),
        wood2=wood(_WOODS[w2], f"wood_{w2}"),
        paint=mats.add(Material(f"paint_{_PAINTS.index(paint)}", paint, "noise", 0.02, _darker(paint, 0.92))),
        metal=mats.add(Material("metal", (0.72, 0.72, 0.74), "solid", 0.25, (0.5, 0.5, 0.52))),
        fabric=mats.add(Material(f"fabric_{_FABRICS.index(fabric)}", fabric, "noise", 0.015, _darker(fabric, 0.8))),
        cushions=tuple(cushions),
        linen=mats.add(Material("linen", (0.95, 0.94, 0.90), "noise", 0.02, (0.88, 0.87, 0.84))),
        blanket=mats.add(Material(f"blanket_{blanket}", blanket, "stripes", 0.12, _darker(blanket, 0.7))),
        stone=mats.add(Material(f"stone_{_STONES.index(stone)}", stone, "noise", 0.01, _darker(stone, 0.75))),
        ceramic=mats.add(Material("ceramic", (0.95, 0.95, 0.96), "solid", 0.25, (0.85, 0.86, 0.88))),
        brick=mats.add(Material(f"brick_{_BRICKS.index(brick)}", brick, "checker", 0.11, _darker(brick, 0.75))),
        soot=mats.add(Material("soot", (0.10, 0.09, 0.09), "noise", 0.03, (0.2, 0.16, 0.14))),
        leaves=tuple(mats.add(Material(f"leaves_{i}", c, "noise", 0.04, _darker(c, 0.65)))
                     for i, c in enumerate(_LEAVES)),
        pot=mats.add(Material(f"pot_{_POTS.index(pot)}", pot, "solid", 0.25, _darker(pot))),
        books=tuple(mats.add(Material(f"book_{i}", _BOOKS[i], "solid", 0.25, _darker(_BOOKS[i]))) for i in books),
        trim=(mats.add(Material("trim_white", (0.96, 0.96, 0.95), "solid", 0.25, (0.9, 0.9, 0.9))) if trim_white
              else wood(_WOODS[w1], f"wood_{w1}")),
        ceiling=mats.add(Material("ceiling", (0.96, 0.96, 0.95), "noise", 0.1, (0.92, 0.92, 0.91))),
    )


def _wall_material(rng: np.random.Generator, mats: _MaterialTable) -> int:
    ci = int(rng.integers(len(_WALL_COLORS)))
    c = _WALL_COLORS[ci]
    if rng.random() < 0.65:
        return mats.add(Material(f"wall_plaster_{ci}", c, "noise", 0.08, _darker(c, 0.9)))
    c2 = _WALL_COLORS[(ci + 1 + int(rng.integers(len(_WALL_COLORS) - 1))) % len(_WALL_COLORS)]
    return mats.add(Material(f"wallpaper_{ci}", c, "stripes", 0.1, _darker(c2, 0.9)))


def _floor_material(rng: np.random.Generator, mats: _MaterialTable, kind: str) -> int:
    wet = kind in ("kitchen", "bathroom")
    r = rng.random()
    if wet or (kind == "dining_room" and r < 0.3):
        ti = int(rng.integers(len(_TILES)))
        c, c2 = _TILES[ti]
        return mats.add(Material(f"floor_tile_{ti}", c, "checker", 0.3 if kind != "bathroom" else 0.2, c2))
    if kind in ("bedroom", "office") and r < 0.45:
        ci = int(rng.integers(len(_CARPETS)))
        c = _CARPETS[ci]
        return mats.add(Material(f"carpet_{ci}", c, "noise", 0.02, _darker(c, 0.8)))
    wi = int(rng.integers(len(_WOODS)))
    c = _WOODS[wi]
    return mats.add(Material(f"floor_wood_{wi}", c, "grain", 0.12, _darker(c, 0.72)))


# --------------------------------------------------------------------------------------------
# Boxes, objects and their transforms
# --------------------------------------------------------------------------------------------


@dataclass
class _Item:
    """One object (one future instance): boxes in its frame, and objects resting on it."""

    category: int
    lo: np.ndarray  # (n, 3) metres
    hi: np.ndarray  # (n, 3)
    mat: np.ndarray  # (n,) material indices
    children: list["_Item"] = field(default_factory=list)

    def footprint(self) -> tuple[float, float, float, float]:
        """``(x0, z0, x1, z1)`` of this object's own boxes (children excluded)."""
        return (float(self.lo[:, 0].min()), float(self.lo[:, 2].min()),
                float(self.hi[:, 0].max()), float(self.hi[:, 2].max()))


class _Parts:
    """Accumulates boxes ``(x0, y0, z0) - (x1, y1, z1)`` with a material, then makes an item."""

    def __init__(self) -> None:
        self.boxes: list[tuple[float, float, float, float, float, float]] = []
        self.mats: list[int] = []

    def box(self, x0: float, y0: float, z0: float, x1: float, y1: float, z1: float, mat: int) -> None:
        self.boxes.append((x0, y0, z0, x1, y1, z1))
        self.mats.append(mat)

    def item(self, category: int, children: list[_Item] | None = None) -> _Item:
        b = np.asarray(self.boxes, dtype=np.float64).reshape(-1, 6)
        return _Item(category, b[:, :3].copy(), b[:, 3:].copy(), np.asarray(self.mats, dtype=np.int32),
                     list(children or []))


def _rotated(lo: np.ndarray, hi: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Boxes turned by ``k * 90`` degrees about +y: ``(x, z) -> (x cos + z sin, -x sin + z cos)``.

    k = 0 keeps the front at +z, k = 1 turns it to +x, k = 2 to -z, k = 3 to -x.
    """
    k %= 4
    if k == 0:
        return lo.copy(), hi.copy()
    x0, z0, x1, z1 = lo[:, 0], lo[:, 2], hi[:, 0], hi[:, 2]
    if k == 1:  # (x, z) -> (z, -x)
        nx0, nx1, nz0, nz1 = z0, z1, -x1, -x0
    elif k == 2:  # (x, z) -> (-x, -z)
        nx0, nx1, nz0, nz1 = -x1, -x0, -z1, -z0
    else:  # (x, z) -> (-z, x)
        nx0, nx1, nz0, nz1 = -z1, -z0, x0, x1
    new_lo = np.stack([nx0, lo[:, 1], nz0], axis=1)
    new_hi = np.stack([nx1, hi[:, 1], nz1], axis=1)
    return new_lo, new_hi


def _moved(item: _Item, k: int, tx: float, tz: float) -> _Item:
    """The item turned by ``k * 90`` degrees about its origin, then translated by ``(tx, tz)``."""
    lo, hi = _rotated(item.lo, item.hi, k)
    shift = np.array([tx, 0.0, tz])
    return _Item(item.category, lo + shift, hi + shift, item.mat.copy(),
                 [_moved(c, k, tx, tz) for c in item.children])


def _group_aabb(group: list[_Item]) -> tuple[float, float, float, float]:
    """``(x0, z0, x1, z1)`` of every box of a group, children included."""
    los, his = [], []

    def walk(it: _Item) -> None:
        los.append(it.lo)
        his.append(it.hi)
        for c in it.children:
            walk(c)

    for it in group:
        walk(it)
    lo, hi = np.concatenate(los), np.concatenate(his)
    return float(lo[:, 0].min()), float(lo[:, 2].min()), float(hi[:, 0].max()), float(hi[:, 2].max())


def _u(rng: np.random.Generator, a: float, b: float) -> float:
    """Uniform in [a, b], rounded to millimetres (keeps the numbers readable in files)."""
    return round(float(rng.uniform(a, b)), 3)


# --------------------------------------------------------------------------------------------
# Object builders: local frame, footprint centred at the origin, back at -z, front facing +z
# --------------------------------------------------------------------------------------------


def _legs(p: _Parts, x0: float, z0: float, x1: float, z1: float, h: float, t: float, mat: int) -> None:
    for lx, lz in ((x0, z0), (x1 - t, z0), (x0, z1 - t), (x1 - t, z1 - t)):
        p.box(lx, 0.0, lz, lx + t, h, lz + t, mat)


def _cushion(x0: float, y0: float, z0: float, x1: float, y1: float, z1: float, mat: int) -> _Item:
    p = _Parts()
    p.box(x0, y0, z0, x1, y1, z1, mat)
    return p.item(CUSHION)


def _bed(rng: np.random.Generator, st: _Style, *, double: bool) -> _Item:
    w = float(_pick(rng, (1.4, 1.6, 1.8))) if double else float(_pick(rng, (0.9, 1.0)))
    length = _u(rng, 1.95, 2.1)
    x0, x1, z0, z1 = -w / 2, w / 2, -length / 2, length / 2
    p = _Parts()
    p.box(x0, 0.0, z0, x1, _u(rng, 0.9, 1.15), z0 + 0.06, st.wood)  # headboard
    p.box(x0, 0.0, z1 - 0.06, x0 + 0.06, 0.12, z1, st.wood)  # foot legs
    p.box(x1 - 0.06, 0.0, z1 - 0.06, x1, 0.12, z1, st.wood)
    p.box(x0, 0.12, z0 + 0.06, x1, 0.32, z1, st.wood)  # frame
    p.box(x0 + 0.02, 0.32, z0 + 0.08, x1 - 0.02, 0.52, z1 - 0.02, st.linen)  # mattress
    p.box(x0 + 0.01, 0.52, z0 + 0.75, x1 - 0.01, 0.56, z1 - 0.01, st.blanket)  # blanket
    n = 2 if double else 1
    cw = min(0.5, (w - 0.12) / n - 0.04)
    cd, ch = _u(rng, 0.36, 0.44), _u(rng, 0.12, 0.16)
    pillows = []
    for i in range(n):
        cx = x0 + (i + 0.5) * w / n
        pillows.append(_cushion(cx - cw / 2, 0.52, z0 + 0.14, cx + cw / 2, 0.52 + ch, z0 + 0.14 + cd, st.cushions[0]))
    return p.item(BED, pillows)


def _sofa(rng: np.random.Generator, st: _Style, *, width: float | None = None) -> _Item:
    w = width if width is not None else _u(rng, 1.7, 2.3)
    d, back_h, arm, arm_h = _u(rng, 0.82, 0.95), _u(rng, 0.8, 0.9), _u(rng, 0.15, 0.22), _u(rng, 0.58, 0.66)
    x0, x1, z0, z1 = -w / 2, w / 2, -d / 2, d / 2
    p = _Parts()
    _legs(p, x0 + 0.03, z0 + 0.03, x1 - 0.03, z1 - 0.03, 0.08, 0.06, st.wood2)
    p.box(x0, 0.08, z0, x1, 0.40, z1, st.fabric)  # base
    p.box(x0 + arm, 0.40, z0 + 0.18, x1 - arm, 0.46, z1, st.fabric)  # seat cushion (part of the sofa)
    p.box(x0, 0.40, z0, x1, back_h, z0 + 0.18, st.fabric)  # back
    p.box(x0, 0.40, z0 + 0.18, x0 + arm, arm_h, z1, st.fabric)  # arms
    p.box(x1 - arm, 0.40, z0 + 0.18, x1, arm_h, z1, st.fabric)
    inner = w - 2 * arm
    cw, thick = _u(rng, 0.40, 0.46), _u(rng, 0.12, 0.16)
    n = int(rng.integers(1, 4))
    while n > 1 and n * cw + (n - 1) * 0.08 > inner - 0.1:
        n -= 1
    cushions = []
    for i in range(n):
        cx = x0 + arm + (i + 0.5) * inner / n
        mat = st.cushions[i % len(st.cushions)]
        cushions.append(_cushion(cx - cw / 2, 0.46, z0 + 0.18, cx + cw / 2, 0.46 + cw, z0 + 0.18 + thick, mat))
    return p.item(SOFA, cushions)


def _chair(rng: np.random.Generator, st: _Style) -> _Item:
    s, seat_h, back_top = _u(rng, 0.42, 0.48), _u(rng, 0.43, 0.47), _u(rng, 0.85, 0.95)
    p = _Parts()
    _legs(p, -s / 2, -s / 2, s / 2, s / 2, seat_h - 0.04, 0.04, st.wood)
    p.box(-s / 2, seat_h - 0.04, -s / 2, s / 2, seat_h, s / 2, st.wood)  # seat
    p.box(-s / 2, seat_h, -s / 2, s / 2, back_top, -s / 2 + 0.04, st.wood)  # back
    return p.item(CHAIR)


def _armchair(rng: np.random.Generator, st: _Style) -> _Item:
    w, d = _u(rng, 0.72, 0.85), _u(rng, 0.75, 0.85)
    x0, x1, z0, z1 = -w / 2, w / 2, -d / 2, d / 2
    p = _Parts()
    _legs(p, x0 + 0.03, z0 + 0.03, x1 - 0.03, z1 - 0.03, 0.08, 0.05, st.wood2)
    p.box(x0, 0.08, z0, x1, 0.44, z1, st.fabric)
    p.box(x0, 0.44, z0, x1, _u(rng, 0.85, 0.95), z0 + 0.16, st.fabric)
    p.box(x0, 0.44, z0 + 0.16, x0 + 0.14, 0.62, z1, st.fabric)
    p.box(x1 - 0.14, 0.44, z0 + 0.16, x1, 0.62, z1, st.fabric)
    return p.item(CHAIR)


def _table(rng: np.random.Generator, st: _Style, w: float, d: float, h: float = 0.75, *,
           shelf: bool = False) -> _Item:
    p = _Parts()
    p.box(-w / 2, h - 0.04, -d / 2, w / 2, h, d / 2, st.wood)  # top
    _legs(p, -w / 2 + 0.03, -d / 2 + 0.03, w / 2 - 0.03, d / 2 - 0.03, h - 0.04, 0.06, st.wood)
    if shelf:
        p.box(-w / 2 + 0.09, 0.12, -d / 2 + 0.09, w / 2 - 0.09, 0.14, d / 2 - 0.09, st.wood)
    return p.item(TABLE)


def _fronts(p: _Parts, x0: float, x1: float, y0: float, y1: float, z: float, n: int, st: _Style,
            *, vertical_handles: bool) -> None:
    """``n`` door or drawer panels side by side (vertical_handles) or stacked, on the face z (+0.02)."""
    for i in range(n):
        if vertical_handles:
            a, b = x0 + i * (x1 - x0) / n, x0 + (i + 1) * (x1 - x0) / n
            p.box(a + 0.005, y0, z, b - 0.005, y1, z + 0.02, st.paint)
            hx = b - 0.05 if i % 2 == 0 else a + 0.05
            ym = min(y0 + 0.5 * (y1 - y0), 1.1)
            p.box(hx - 0.01, ym - 0.08, z + 0.02, hx + 0.01, ym + 0.08, z + 0.035, st.metal)
        else:
            a, b = y0 + i * (y1 - y0) / n, y0 + (i + 1) * (y1 - y0) / n
            p.box(x0 + 0.01, a + 0.005, z, x1 - 0.01, b - 0.005, z + 0.02, st.paint)
            ym, xm = 0.5 * (a + b), 0.5 * (x0 + x1)
            p.box(xm - 0.07, ym - 0.01, z + 0.02, xm + 0.07, ym + 0.01, z + 0.035, st.metal)


def _cabinet(rng: np.random.Generator, st: _Style, w: float, h: float, d: float, *,
             y_base: float = 0.0, plinth: bool = True, children: list[_Item] | None = None) -> _Item:
    """A cabinet; front panels reach local z = d/2, handles d/2 + 0.035."""
    p = _Parts()
    z1 = d / 2 - 0.035
    y0 = y_base
    if plinth:
        p.box(-w / 2 + 0.02, y_base, -d / 2, w / 2 - 0.02, y_base + 0.08, z1 - 0.03, st.wood2)
        y0 = y_base + 0.08
    p.box(-w / 2, y0, -d / 2, w / 2, y_base + h, z1, st.wood)
    n = 1 if w < 0.55 else 2
    _fronts(p, -w / 2, w / 2, y0 + 0.01, y_base + h - 0.01, z1, n, st, vertical_handles=True)
    return p.item(CABINET, children)


def _drawers(rng: np.random.Generator, st: _Style, w: float, h: float, d: float) -> _Item:
    p = _Parts()
    z1 = d / 2 - 0.035
    p.box(-w / 2 + 0.02, 0.0, -d / 2, w / 2 - 0.02, 0.06, z1 - 0.03, st.wood2)
    p.box(-w / 2, 0.06, -d / 2, w / 2, h, z1, st.wood)
    n = max(2, min(5, int(round((h - 0.06) / 0.2))))
    _fronts(p, -w / 2, w / 2, 0.07, h - 0.01, z1, n, st, vertical_handles=False)
    return p.item(DRAWERS)


def _shelving(rng: np.random.Generator, st: _Style, w: float, h: float, d: float) -> _Item:
    t = 0.02
    p = _Parts()
    x0, x1, z0, z1 = -w / 2, w / 2, -d / 2, d / 2
    p.box(x0, 0.0, z0, x0 + t, h, z1, st.wood)  # sides
    p.box(x1 - t, 0.0, z0, x1, h, z1, st.wood)
    p.box(x0 + t, h - t, z0, x1 - t, h, z1, st.wood)  # top
    p.box(x0 + t, 0.0, z0, x1 - t, 0.06, z1, st.wood)  # bottom / plinth
    p.box(x0 + t, 0.06, z0, x1 - t, h - t, z0 + 0.01, st.wood2)  # back panel
    n_levels = max(2, int((h - 0.1) / 0.36))
    gap = (h - t - 0.06) / n_levels
    for level in range(n_levels):
        y = 0.06 + level * gap
        if level > 0:
            p.box(x0 + t, y - t, z0 + 0.01, x1 - t, y, z1, st.wood)
        if rng.random() < 0.7:  # books standing on this level
            x = x0 + t + _u(rng, 0.0, 0.1)
            x_end = x0 + t + (w - 2 * t) * _u(rng, 0.4, 0.95)
            while x < x_end:
                bw, bh = _u(rng, 0.02, 0.05), _u(rng, 0.15, min(0.3, gap - t - 0.03))
                bd = _u(rng, 0.15, max(0.16, d - 0.05))
                if x + bw > x1 - t:
                    break
                p.box(x, y, z0 + 0.01, x + bw, y + bh, min(z0 + 0.01 + bd, z1), _pick(rng, st.books))
                x += bw + (0.0 if rng.random() < 0.8 else _u(rng, 0.02, 0.1))
    return p.item(SHELVING)


def _plant(rng: np.random.Generator, st: _Style) -> _Item:
    pw, ph, total = _u(rng, 0.25, 0.4), _u(rng, 0.22, 0.4), _u(rng, 0.75, 1.5)
    p = _Parts()
    p.box(-pw / 2, 0.0, -pw / 2, pw / 2, ph, pw / 2, st.pot)
    p.box(-0.02, ph, -0.02, 0.02, ph + 0.3 * (total - ph), 0.02, st.wood2)  # stem
    leaf = _pick(rng, st.leaves)
    for _ in range(int(rng.integers(3, 6))):
        sx, sz, sy = _u(rng, 0.2, 0.5), _u(rng, 0.2, 0.5), _u(rng, 0.18, 0.4)
        sy = min(sy, total - ph - 0.1)
        cx, cz = _u(rng, -0.1, 0.1), _u(rng, -0.1, 0.1)
        y0 = ph + 0.1 + _u(rng, 0.0, max(0.0, total - ph - 0.1 - sy))
        p.box(cx - sx / 2, y0, cz - sz / 2, cx + sx / 2, y0 + sy, cz + sz / 2, leaf)
    return p.item(PLANT)


def _fireplace(rng: np.random.Generator, st: _Style) -> _Item:
    w, h, d, pw, top = _u(rng, 1.2, 1.6), _u(rng, 1.0, 1.2), _u(rng, 0.4, 0.5), 0.25, 0.3
    x0, x1, z0, z1 = -w / 2, w / 2, -d / 2, d / 2
    p = _Parts()
    p.box(x0 - 0.1, 0.0, z0, x1 + 0.1, 0.05, z1 + 0.2, st.stone)  # hearth
    p.box(x0, 0.05, z0, x0 + pw, h, z1, st.brick)  # pillars
    p.box(x1 - pw, 0.05, z0, x1, h, z1, st.brick)
    p.box(x0 + pw, h - top, z0, x1 - pw, h, z1, st.brick)  # lintel over the opening
    p.box(x0 + pw, 0.05, z0, x1 - pw, h - top, z0 + 0.12, st.soot)  # back of the firebox
    p.box(x0 + pw, 0.05, z0 + 0.12, x1 - pw, 0.07, z1 - 0.02, st.soot)  # firebox floor
    p.box(-0.25, 0.07, 0.0, 0.25, 0.15, 0.08, st.wood2)  # logs
    p.box(-0.2, 0.07, -0.1, 0.2, 0.14, -0.03, st.wood2)
    p.box(x0 - 0.06, h, z0, x1 + 0.06, h + 0.06, z1 + 0.05, st.wood)  # mantel
    return p.item(FIREPLACE)


def _basin(x0: float, z0: float, x1: float, z1: float, y0: float, y1: float, st: _Style, *,
           faucet_base: float) -> _Item:
    """A sink: a basin (bottom and four walls, open at the top) and a faucet behind it."""
    t = 0.02
    p = _Parts()
    p.box(x0, y0, z0, x1, y0 + t, z1, st.ceramic)
    p.box(x0, y0 + t, z0, x0 + t, y1, z1, st.ceramic)
    p.box(x1 - t, y0 + t, z0, x1, y1, z1, st.ceramic)
    p.box(x0 + t, y0 + t, z0, x1 - t, y1, z0 + t, st.ceramic)
    p.box(x0 + t, y0 + t, z1 - t, x1 - t, y1, z1, st.ceramic)
    xm = 0.5 * (x0 + x1)
    p.box(xm - 0.02, faucet_base, z0 - 0.06, xm + 0.02, faucet_base + 0.25, z0 - 0.02, st.metal)
    p.box(xm - 0.02, faucet_base + 0.21, z0 - 0.02, xm + 0.02, faucet_base + 0.25, z0 + 0.12, st.metal)
    return p.item(SINK)


def _counter(rng: np.random.Generator, st: _Style, length: float, *, sink: bool,
             wall_cabinets: bool = False) -> _Item:
    """A kitchen/bathroom counter 0.9 m high, 0.6 m deep (+ front overhang), optionally with an
    inset sink (a hole in the top) and wall cabinets above."""
    d, h, top = 0.6, 0.9, 0.04
    x0, x1, z0, z1 = -length / 2, length / 2, -d / 2, d / 2 - 0.035
    p = _Parts()
    p.box(x0, 0.0, z0, x1, 0.1, z1 - 0.05, st.wood2)  # plinth
    p.box(x0, 0.1, z0, x1, h - top, z1, st.wood)  # carcass
    n = max(1, int(round(length / 0.6)))
    _fronts(p, x0, x1, 0.12, h - top - 0.02, z1, n, st, vertical_handles=True)
    zt1 = d / 2  # the top overhangs the door fronts by 1.5 cm
    children: list[_Item] = []
    if sink:
        sw = min(0.55, length - 0.5)
        sx = _u(rng, x0 + 0.25 + sw / 2, x1 - 0.25 - sw / 2)
        hx0, hx1, hz0, hz1 = sx - sw / 2, sx + sw / 2, z0 + 0.12, zt1 - 0.08
        p.box(x0, h - top, z0, hx0, h, zt1, st.stone)
        p.box(hx1, h - top, z0, x1, h, zt1, st.stone)
        p.box(hx0, h - top, z0, hx1, h, hz0, st.stone)
        p.box(hx0, h - top, hz1, hx1, h, zt1, st.stone)
        children.append(_basin(hx0, hz0, hx1, hz1, h - top, h + 0.02, st, faucet_base=h))
    else:
        p.box(x0, h - top, z0, x1, h, zt1, st.stone)
    if wall_cabinets:
        q = _Parts()
        cz1 = z0 + 0.33
        q.box(x0, 1.45, z0, x1, 2.15, cz1, st.wood)
        _fronts(q, x0, x1, 1.46, 2.14, cz1, max(1, int(round(length / 0.6))), st, vertical_handles=True)
        children.append(q.item(CABINET))
    return p.item(COUNTER, children)


def _vanity(rng: np.random.Generator, st: _Style) -> _Item:
    """A bathroom vanity (a cabinet) with a vessel sink on top."""
    w, h, d = _u(rng, 0.6, 0.9), _u(rng, 0.78, 0.84), 0.5
    sw, sd = min(0.5, w - 0.1), 0.36
    z0 = -d / 2 + 0.1
    sink = _basin(-sw / 2, z0, sw / 2, z0 + sd, h, h + 0.14, st, faucet_base=h)
    return _cabinet(rng, st, w, h, d, children=[sink])


def _pedestal_sink(rng: np.random.Generator, st: _Style) -> _Item:
    """A floor-standing sink: a pedestal under a basin."""
    w, d, y0 = _u(rng, 0.5, 0.6), _u(rng, 0.42, 0.48), _u(rng, 0.68, 0.72)
    basin = _basin(-w / 2, -d / 2 + 0.08, w / 2, d / 2, y0, y0 + 0.16, st, faucet_base=y0 + 0.16)
    p = _Parts()
    p.box(-0.09, 0.0, -d / 2 + 0.1, 0.09, y0, 0.05, st.ceramic)
    pedestal = p.item(SINK)
    return _Item(SINK, np.concatenate([pedestal.lo, basin.lo]), np.concatenate([pedestal.hi, basin.hi]),
                 np.concatenate([pedestal.mat, basin.mat]))


# Groups: several objects placed as one unit (local frame as the objects').


def _sofa_group(rng: np.random.Generator, st: _Style, *, coffee_table: bool, width: float | None = None
                ) -> list[_Item]:
    sofa = _sofa(rng, st, width=width)
    group = [sofa]
    if coffee_table:
        _, _, sx1, sz1 = sofa.footprint()
        tw, td = _u(rng, 0.9, min(1.2, sx1 * 2 - 0.4)), _u(rng, 0.5, 0.6)
        table = _table(rng, st, tw, td, _u(rng, 0.42, 0.48), shelf=True)
        group.append(_moved(table, 0, 0.0, sz1 + 0.4 + td / 2))
    return group


def _bed_group(rng: np.random.Generator, st: _Style, *, double: bool, nightstands: int) -> list[_Item]:
    bed = _bed(rng, st, double=double)
    bx0, bz0, bx1, _ = bed.footprint()
    group = [bed]
    sides = (1, -1) if nightstands == 2 else ((1,) if nightstands == 1 else ())
    for s in sides:
        ns = _drawers(rng, st, 0.45, 0.55, 0.4)
        x = bx1 + OBJECT_GAP_M + 0.225 if s > 0 else bx0 - OBJECT_GAP_M - 0.225
        group.append(_moved(ns, 0, x, bz0 + 0.2))
    return group


def _dining_group(rng: np.random.Generator, st: _Style, *, seats: int) -> list[_Item]:
    """A table (width along local x) with ``seats`` chairs pulled out around it."""
    w = min(1.8, max(1.2, 0.6 * math.ceil(seats / 2) + 0.2)) if seats > 2 else _u(rng, 1.0, 1.2)
    d = _u(rng, 0.8, 0.95)
    table = _table(rng, st, round(w, 3), d)
    group = [table]
    per_side = min(math.ceil(seats / 2), int((w - 0.1) // 0.55))
    ends = max(0, seats - 2 * per_side)
    placed = 0
    for side in (1, -1):  # chairs on the long sides face the table
        for i in range(per_side):
            if placed == seats:
                break
            chair = _chair(rng, st)
            cx = -w / 2 + (i + 0.5) * w / per_side
            cz = side * (d / 2 + OBJECT_GAP_M + 0.25)
            group.append(_moved(chair, 2 if side > 0 else 0, cx, cz))
            placed += 1
    for side in (1, -1)[:min(ends, 2)]:
        chair = _chair(rng, st)
        group.append(_moved(chair, 3 if side > 0 else 1, side * (w / 2 + OBJECT_GAP_M + 0.25), 0.0))
    return group


def _desk_group(rng: np.random.Generator, st: _Style) -> list[_Item]:
    w, d = _u(rng, 1.1, 1.5), _u(rng, 0.6, 0.7)
    desk = _table(rng, st, w, d)
    chair = _chair(rng, st)
    return [desk, _moved(chair, 2, _u(rng, -0.2, 0.2), d / 2 + OBJECT_GAP_M + 0.25)]


# --------------------------------------------------------------------------------------------
# Floorplan: recursive splits, room kinds, doors
# --------------------------------------------------------------------------------------------

_Rect = tuple[float, float, float, float]  # (x0, z0, x1, z1)


def _q(v: float, step: float = 0.05) -> float:
    """Snap to a ``step`` grid (keeps room coordinates exact multiples of 5 cm in files)."""
    return round(round(v / step) * step, 4)


def _try_split(rect: _Rect, rng: np.random.Generator) -> list[_Rect] | None:
    x0, z0, x1, z1 = rect
    sx, sz = x1 - x0, z1 - z0
    axes = [a for a, s in (("x", sx), ("z", sz)) if s >= 2 * MIN_ROOM_SIDE_M]
    if not axes:
        return None
    if len(axes) == 2:
        longer = "x" if sx >= sz else "z"
        axis = longer if rng.random() < 0.8 else ("z" if longer == "x" else "x")
    else:
        axis = axes[0]
    lo, hi = (x0, x1) if axis == "x" else (z0, z1)
    cut = _q(lo + rng.uniform(0.3, 0.7) * (hi - lo))
    cut = min(max(cut, _q(lo + MIN_ROOM_SIDE_M)), _q(hi - MIN_ROOM_SIDE_M))
    if cut - lo < MIN_ROOM_SIDE_M - 1e-6 or hi - cut < MIN_ROOM_SIDE_M - 1e-6:
        return None
    if axis == "x":
        return [(x0, z0, cut, z1), (cut, z0, x1, z1)]
    return [(x0, z0, x1, cut), (x0, cut, x1, z1)]


def _floorplan(rng: np.random.Generator, n: int) -> tuple[float, float, list[_Rect]]:
    lo_side, hi_side = HOUSE_SIDE_RANGE_M
    for _ in range(100):
        area = n * rng.uniform(*ROOM_AREA_RANGE_M2)
        aspect = rng.uniform(0.65, 1.5)
        w = _q(min(max(math.sqrt(area * aspect), lo_side), hi_side))
        d = _q(min(max(area / w, lo_side), hi_side))
        rects: list[_Rect] = [(0.0, 0.0, w, d)]
        while len(rects) < n:
            order = sorted(range(len(rects)), key=lambda i: -(rects[i][2] - rects[i][0]) * (rects[i][3] - rects[i][1]))
            for i in order:
                parts = _try_split(rects[i], rng)
                if parts is not None:
                    rects[i:i + 1] = parts
                    break
            else:
                break
        if len(rects) == n:
            return w, d, rects
    raise SceneError(f"could not split a house into {n} rooms (internal: widen ROOM_AREA_RANGE_M2)")


def _room_kinds(rng: np.random.Generator, rects: list[_Rect]) -> list[str]:
    n = len(rects)
    kinds = ["living_room", "kitchen", "bedroom"] + (["bathroom"] if n >= 4 else [])
    extras = ("bedroom", "bathroom", "dining_room", "office")
    weights = np.array([0.4, 0.15, 0.25, 0.2])
    while len(kinds) < n:
        kinds.append(extras[int(rng.choice(len(extras), p=weights))])
    area = [(r[2] - r[0]) * (r[3] - r[1]) for r in rects]
    jitter = rng.uniform(0.0, 1e-3, size=n)  # random tie-break among equal areas
    by_area = sorted(range(n), key=lambda i: (-area[i], jitter[i]))
    out = [""] * n
    out[by_area[0]] = "living_room"
    rest = by_area[1:]
    baths = [k for k in kinds if k == "bathroom"]
    for i in rest[len(rest) - len(baths):]:  # the smallest rooms become bathrooms
        out[i] = "bathroom"
    rest = rest[:len(rest) - len(baths)]
    need = {"dining_room": 3, "bedroom": 2, "kitchen": 1, "office": 0}
    others = [k for k in kinds[1:] if k != "bathroom"]
    order = rng.permutation(len(others))
    others = sorted((others[int(i)] for i in order), key=lambda k: -need[k])
    for i, k in zip(rest, others):
        out[i] = k
    return out


@dataclass(frozen=True)
class _Door:
    rooms: tuple[int, int]
    normal: str  # "x": the wall is the plane x = line, the door spans z in [lo, hi]; "z": vice versa
    line: float
    lo: float
    hi: float

    def record(self) -> dict:
        c = round(0.5 * (self.lo + self.hi), 4)
        center = [self.line, c] if self.normal == "x" else [c, self.line]
        return {"rooms": list(self.rooms), "normal": self.normal, "line": self.line, "lo": self.lo,
                "hi": self.hi, "center": center, "width_m": round(self.hi - self.lo, 4),
                "height_m": DOOR_HEIGHT_M}


def _shared_walls(rects: list[_Rect]) -> list[tuple[int, int, str, float, float, float]]:
    """Pairs of rooms sharing a wall long enough for a door: ``(i, j, normal, line, lo, hi)``."""
    need = max(DOOR_WIDTHS_M) + 2 * DOOR_CORNER_MARGIN_M
    out = []
    for i in range(len(rects)):
        for j in range(i + 1, len(rects)):
            a, b = rects[i], rects[j]
            for normal, (a0, a1, b0, b1), (al, ah, bl, bh) in (
                ("x", (a[0], a[2], b[0], b[2]), (a[1], a[3], b[1], b[3])),
                ("z", (a[1], a[3], b[1], b[3]), (a[0], a[2], b[0], b[2])),
            ):
                if abs(a1 - b0) < 1e-6 or abs(b1 - a0) < 1e-6:
                    line = a1 if abs(a1 - b0) < 1e-6 else a0
                    lo, hi = max(al, bl), min(ah, bh)
                    if hi - lo >= need - 1e-6:
                        out.append((i, j, normal, line, lo, hi))
    return out


def _doors(rng: np.random.Generator, rects: list[_Rect], kinds: list[str]) -> list[_Door]:
    walls = _shared_walls(rects)
    parent = list(range(len(rects)))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    order = [int(i) for i in rng.permutation(len(walls))]
    # Randomised Kruskal; walls touching a bathroom last, so bathrooms end up leaves where possible.
    order.sort(key=lambda e: (kinds[walls[e][0]] == "bathroom") + (kinds[walls[e][1]] == "bathroom"))
    chosen, unused = [], []
    for e in order:
        i, j = walls[e][:2]
        ri, rj = find(i), find(j)
        if ri != rj:
            parent[ri] = rj
            chosen.append(e)
        else:
            unused.append(e)
    if len({find(i) for i in range(len(rects))}) != 1:
        raise SceneError("internal: the room adjacency of a floorplan is not connected")
    extra = [e for e in unused if "bathroom" not in (kinds[walls[e][0]], kinds[walls[e][1]])]
    if extra and rng.random() < 0.4:
        chosen.append(extra[int(rng.integers(len(extra)))])
    doors = []
    for e in sorted(chosen):
        i, j, normal, line, lo, hi = walls[e]
        w = float(_pick(rng, DOOR_WIDTHS_M))
        c = round(float(rng.uniform(lo + DOOR_CORNER_MARGIN_M + w / 2, hi - DOOR_CORNER_MARGIN_M - w / 2)), 3)
        doors.append(_Door((i, j), normal, line, round(c - w / 2, 4), round(c + w / 2, 4)))
    return doors


# --------------------------------------------------------------------------------------------
# Structure: walls with door gaps, skirting, trims, floors, ceiling
# --------------------------------------------------------------------------------------------


class _Boxes:
    """Every box of the house with its labels, in order."""

    def __init__(self) -> None:
        self.rows: list[tuple[float, float, float, float, float, float]] = []
        self.category: list[int] = []
        self.instance: list[int] = []
        self.material: list[int] = []

    def add(self, lo: tuple, hi: tuple, material: int, category: int = 0, instance: int = 0) -> None:
        self.rows.append((*lo, *hi))
        self.category.append(category)
        self.instance.append(instance)
        self.material.append(material)

    def add_item(self, item: _Item, instance: int) -> None:
        for lo, hi, m in zip(item.lo, item.hi, item.mat):
            self.add(tuple(lo), tuple(hi), int(m), item.category, instance)


def _wall_box(normal: str, n0: float, n1: float, a0: float, a1: float, y0: float, y1: float
              ) -> tuple[tuple, tuple]:
    """Box spanning ``[n0, n1]`` along the wall normal, ``[a0, a1]`` along the wall, ``[y0, y1]`` up."""
    n0, n1 = min(n0, n1), max(n0, n1)
    if normal == "x":
        return (n0, y0, a0), (n1, y1, a1)
    return (a0, y0, n0), (a1, y1, n1)


_Piece = tuple[int, str, float, int, float, float]  # (room, normal, wall face, inward sign, a0, a1)


def _structure(boxes: _Boxes, rects: list[_Rect], doors: list[_Door], w: float, d: float, height: float,
               wall_mats: list[int], floor_mats: list[int], st: _Style) -> list[_Piece]:
    """Floors, walls (half-thickness per room side, gaps and lintels at doors), skirting, door trims,
    the outer shell and the ceiling. Returns the solid wall pieces, for the decor."""
    pieces: list[_Piece] = []
    for r, (x0, z0, x1, z1) in enumerate(rects):
        boxes.add((x0, -0.05, z0), (x1, 0.0, z1), floor_mats[r])
        # (normal, line, inward sign, along interval)
        for normal, line, sign, a_lo, a_hi in (("x", x0, 1, z0, z1), ("x", x1, -1, z0, z1),
                                               ("z", z0, 1, x0, x1), ("z", z1, -1, x0, x1)):
            gaps = sorted((dr.lo, dr.hi) for dr in doors
                          if r in dr.rooms and dr.normal == normal and abs(dr.line - line) < 1e-6)
            face = line + sign * _HW
            a = a_lo
            for g0, g1 in gaps + [(a_hi, a_hi)]:
                if g1 > g0:  # a door: lintel above, trims around on this room's face
                    boxes.add(*_wall_box(normal, line, face, g0, g1, DOOR_HEIGHT_M, height), wall_mats[r])
                    t = face + sign * _TRIM_T
                    boxes.add(*_wall_box(normal, face, t, g0 - _TRIM_W, g0, 0.0, DOOR_HEIGHT_M + _TRIM_W), st.trim)
                    boxes.add(*_wall_box(normal, face, t, g1, g1 + _TRIM_W, 0.0, DOOR_HEIGHT_M + _TRIM_W), st.trim)
                    boxes.add(*_wall_box(normal, face, t, g0, g1, DOOR_HEIGHT_M, DOOR_HEIGHT_M + _TRIM_W), st.trim)
                if g0 - a > 1e-6:  # solid wall between the previous gap and this one
                    boxes.add(*_wall_box(normal, line, face, a, g0, 0.0, height), wall_mats[r])
                    boxes.add(*_wall_box(normal, face, face + sign * _SKIRT_T, a, g0, 0.0, _SKIRT_H), st.trim)
                    pieces.append((r, normal, face, sign, a, g0))
                a = g1
    # Outer shell (the outer half of the exterior walls) and the ceiling slab.
    shell = wall_mats[0]
    boxes.add((-_HW, -0.05, -_HW), (0.0, height, d + _HW), shell)
    boxes.add((w, -0.05, -_HW), (w + _HW, height, d + _HW), shell)
    boxes.add((0.0, -0.05, -_HW), (w, height, 0.0), shell)
    boxes.add((0.0, -0.05, d), (w, height, d + _HW), shell)
    boxes.add((-_HW, height, -_HW), (w + _HW, height + _CEILING_T, d + _HW), st.ceiling)
    return pieces


_CANVASES: tuple[Color, ...] = (
    (0.85, 0.30, 0.25), (0.20, 0.35, 0.65), (0.95, 0.80, 0.30), (0.30, 0.60, 0.40), (0.90, 0.90, 0.85),
    (0.15, 0.15, 0.18), (0.65, 0.40, 0.70),
)
_DECOR_T = 0.025  # decor sticks out of the wall less than WALL_GAP_M, so it never meets furniture


def _decorate(boxes: _Boxes, rng: np.random.Generator, rects: list[_Rect], pieces: list[_Piece], w: float,
              d: float, height: float, mats: _MaterialTable, st: _Style) -> None:
    """Windows on exterior walls, framed pictures and a ceiling lamp per room (structure, label 0):
    visual texture for the camera, all within ``_DECOR_T`` of the wall or ceiling."""
    glass = mats.add(Material("window_glass", (0.70, 0.82, 0.92), "solid", 0.25, (0.6, 0.7, 0.8)))
    lamp = mats.add(Material("lamp", (1.0, 0.97, 0.85), "solid", 0.25, (0.9, 0.9, 0.8)))
    for r, (x0, z0, x1, z1) in enumerate(rects):
        mine = [pc for pc in pieces if pc[0] == r]
        exterior = [pc for pc in mine if pc[5] - pc[4] >= 1.6 and (
            abs(pc[2] - pc[3] * _HW - (0.0 if pc[3] > 0 else (w if pc[1] == "x" else d))) < 1e-6)]
        used: list[int] = []
        if exterior:  # one window
            i = int(rng.integers(len(exterior)))
            used.append(mine.index(exterior[i]))
            _, normal, face, sign, a0, a1 = exterior[i]
            ww = min(_u(rng, 0.8, 1.4), a1 - a0 - 0.6)
            c = _u(rng, a0 + 0.3 + ww / 2, a1 - 0.3 - ww / 2)
            g0, g1, y0, y1, f = c - ww / 2, c + ww / 2, 0.9, _u(rng, 1.9, 2.05), 0.05
            n_glass, n_frame = face + sign * 0.005, face + sign * _DECOR_T
            boxes.add(*_wall_box(normal, face, n_glass, g0 + f, g1 - f, y0 + f, y1 - f), glass)
            for b in ((g0, g1, y0, y0 + f), (g0, g1, y1 - f, y1), (g0, g0 + f, y0 + f, y1 - f),
                      (g1 - f, g1, y0 + f, y1 - f), (c - 0.02, c + 0.02, y0 + f, y1 - f)):
                boxes.add(*_wall_box(normal, face, n_frame, b[0], b[1], b[2], b[3]), st.trim)
            boxes.add(*_wall_box(normal, face, n_frame, g0 - 0.05, g1 + 0.05, y0 - 0.04, y0), st.trim)  # sill
        for _ in range(int(rng.integers(0, 3))):  # pictures
            free = [k for k, pc in enumerate(mine) if k not in used and pc[5] - pc[4] >= 1.2]
            if not free:
                break
            k = free[int(rng.integers(len(free)))]
            used.append(k)
            _, normal, face, sign, a0, a1 = mine[k]
            pw, ph = _u(rng, 0.3, min(0.9, a1 - a0 - 0.8)), _u(rng, 0.3, 0.7)
            # (max: _u rounds to the millimetre, which can leave pw a hair wider than the wall's room for it)
            lo = a0 + 0.4 + pw / 2
            c, yc = _u(rng, lo, max(lo, a1 - 0.4 - pw / 2)), _u(rng, 1.35, 1.65)
            ci = int(rng.integers(len(_CANVASES)))
            pattern = _pick(rng, ("noise", "stripes", "checker", "solid"))
            canvas = mats.add(Material(f"canvas_{ci}_{pattern}", _CANVASES[ci], pattern, _u(rng, 0.04, 0.12),
                                       _CANVASES[(ci + 3) % len(_CANVASES)]))
            frame = st.wood if rng.random() < 0.5 else st.books[0]
            boxes.add(*_wall_box(normal, face, face + sign * 0.015, c - pw / 2, c + pw / 2, yc - ph / 2,
                                 yc + ph / 2), frame)
            boxes.add(*_wall_box(normal, face + sign * 0.015, face + sign * _DECOR_T, c - pw / 2 + 0.03,
                                 c + pw / 2 - 0.03, yc - ph / 2 + 0.03, yc + ph / 2 - 0.03), canvas)
        cx, cz, s = 0.5 * (x0 + x1), 0.5 * (z0 + z1), _u(rng, 0.25, 0.4)  # ceiling lamp
        boxes.add((cx - s / 2, height - _DECOR_T, cz - s / 2), (cx + s / 2, height, cz + s / 2), lamp)


# --------------------------------------------------------------------------------------------
# Furniture placement
# --------------------------------------------------------------------------------------------

_Box2 = tuple[float, float, float, float]  # (x0, z0, x1, z1)


def _overlap(a: _Box2, b: _Box2, gap: float = 0.0) -> bool:
    return a[0] < b[2] + gap and b[0] < a[2] + gap and a[1] < b[3] + gap and b[1] < a[3] + gap


class _RoomPlacer:
    """Places object groups in one room under the footprint, door and traversability rules."""

    def __init__(self, rect: _Rect, doors: list[_Door]) -> None:
        x0, z0, x1, z1 = rect
        self.inner: _Box2 = (x0 + _HW, z0 + _HW, x1 - _HW, z1 - _HW)
        ix0, iz0, ix1, iz1 = self.inner
        self.keepouts: list[_Box2] = []
        probes = []
        for dr in doors:
            c = 0.5 * (dr.lo + dr.hi)
            if dr.normal == "x":
                sign = 1.0 if abs(dr.line - x0) < 1e-6 else -1.0
                face = dr.line + sign * _HW
                far = face + sign * DOOR_CLEARANCE_M
                self.keepouts.append((min(face, far), dr.lo - 0.1, max(face, far), dr.hi + 0.1))
                probes.append((face + sign * 0.4, c))
            else:
                sign = 1.0 if abs(dr.line - z0) < 1e-6 else -1.0
                face = dr.line + sign * _HW
                far = face + sign * DOOR_CLEARANCE_M
                self.keepouts.append((dr.lo - 0.1, min(face, far), dr.hi + 0.1, max(face, far)))
                probes.append((c, face + sign * 0.4))
        self.footprints: list[_Box2] = []
        self.groups: list[list[_Item]] = []
        r = CORRIDOR_M / 2
        self.xs = ix0 + (np.arange(int(math.ceil((ix1 - ix0) / GRID_RES_M))) + 0.5) * GRID_RES_M
        self.zs = iz0 + (np.arange(int(math.ceil((iz1 - iz0) / GRID_RES_M))) + 0.5) * GRID_RES_M
        self.base = (((self.xs >= ix0 + r) & (self.xs <= ix1 - r))[None, :]
                     & ((self.zs >= iz0 + r) & (self.zs <= iz1 - r))[:, None])  # rows = z, cols = x
        self.base_cells = int(self.base.sum())
        self.probe_cells = [(int(np.clip(np.searchsorted(self.zs, pz) - 1, 0, len(self.zs) - 1)),
                             int(np.clip(np.searchsorted(self.xs, px) - 1, 0, len(self.xs) - 1)))
                            for px, pz in probes]

    def _traversable(self, extra: _Box2) -> bool:
        r = CORRIDOR_M / 2
        free = self.base.copy()
        for f in self.footprints + [extra]:
            i0, i1 = np.searchsorted(self.xs, f[0] - r, "right"), np.searchsorted(self.xs, f[2] + r, "left")
            j0, j1 = np.searchsorted(self.zs, f[1] - r, "right"), np.searchsorted(self.zs, f[3] + r, "left")
            free[j0:j1, i0:i1] = False
        labels, _ = ndimage.label(free)
        seen = {int(labels[j, i]) for j, i in self.probe_cells}
        if len(seen) != 1 or 0 in seen:
            return False
        (lab,) = seen
        return int((labels == lab).sum()) >= FREE_FRACTION * self.base_cells

    def _fits(self, fp: _Box2) -> bool:
        ix0, iz0, ix1, iz1 = self.inner
        if fp[0] < ix0 - 1e-9 or fp[1] < iz0 - 1e-9 or fp[2] > ix1 + 1e-9 or fp[3] > iz1 + 1e-9:
            return False
        if any(_overlap(fp, k) for k in self.keepouts):
            return False
        if any(_overlap(fp, f, OBJECT_GAP_M) for f in self.footprints):
            return False
        return self._traversable(fp)

    def _accept(self, group: list[_Item], k: int, tx: float, tz: float, fp: _Box2) -> None:
        self.groups.append([_moved(it, k, tx, tz) for it in group])
        self.footprints.append(fp)

    def place_against_wall(self, group: list[_Item], rng: np.random.Generator, *, tries: int = 4) -> bool:
        """Back of the group against a wall (random side), random position along it."""
        ix0, iz0, ix1, iz1 = self.inner
        g = WALL_GAP_M
        for side in (int(s) for s in rng.permutation(4)):
            k = (0, 2, 1, 3)[side]  # z_min wall: front +z; z_max: -z; x_min: +x; x_max: -x
            a = _group_aabb([_moved(it, k, 0.0, 0.0) for it in group])
            for _ in range(tries):
                if side in (0, 1):
                    lo, hi = ix0 + g - a[0], ix1 - g - a[2]
                    if hi < lo:
                        break
                    tx = round(float(rng.uniform(lo, hi)), 3)
                    tz = iz0 + g - a[1] if side == 0 else iz1 - g - a[3]
                else:
                    lo, hi = iz0 + g - a[1], iz1 - g - a[3]
                    if hi < lo:
                        break
                    tz = round(float(rng.uniform(lo, hi)), 3)
                    tx = ix0 + g - a[0] if side == 2 else ix1 - g - a[2]
                fp = (a[0] + tx, a[1] + tz, a[2] + tx, a[3] + tz)
                if self._fits(fp):
                    self._accept(group, k, tx, tz, fp)
                    return True
        return False

    def place_in_centre(self, group: list[_Item], rng: np.random.Generator, *, tries: int = 6) -> bool:
        """The group near the room centre, its long side along the room's long side."""
        ix0, iz0, ix1, iz1 = self.inner
        cx, cz = 0.5 * (ix0 + ix1), 0.5 * (iz0 + iz1)
        a0 = _group_aabb(group)
        along_x = (a0[2] - a0[0]) >= (a0[3] - a0[1])
        room_along_x = (ix1 - ix0) >= (iz1 - iz0)
        k = 0 if along_x == room_along_x else 1
        if rng.random() < 0.5:
            k += 2
        a = _group_aabb([_moved(it, k, 0.0, 0.0) for it in group])
        sx = max(0.0, 0.5 * ((ix1 - ix0) - (a[2] - a[0])) - 0.6)
        sz = max(0.0, 0.5 * ((iz1 - iz0) - (a[3] - a[1])) - 0.6)
        for t in range(tries):
            f = 0.0 if t == 0 else 0.6
            tx = round(cx - 0.5 * (a[0] + a[2]) + f * float(rng.uniform(-sx, sx)), 3)
            tz = round(cz - 0.5 * (a[1] + a[3]) + f * float(rng.uniform(-sz, sz)), 3)
            fp = (a[0] + tx, a[1] + tz, a[2] + tx, a[3] + tz)
            if self._fits(fp):
                self._accept(group, k, tx, tz, fp)
                return True
        return False


_Plan = list[tuple[str, list[Callable[[], list[_Item]]], int]]  # (mode, alternatives, tries)
_Maker = Callable[[], list[_Item]]  # builds one group, drawing from the house generator, when called


def _one(f: Callable[[], _Item]) -> _Maker:
    """The group maker of a single object."""
    return lambda: [f()]


class _PlanBuilder:
    """Collects one room's :data:`_Plan`: entries placed against a wall or near the centre, each a list
    of alternative group makers (tried in order by :func:`_furnish`).

    :meth:`want` draws one uniform from ``rng`` now, at planning time; the makers draw from it only
    when :func:`_furnish` calls them.
    """

    def __init__(self, rng: np.random.Generator, st: _Style) -> None:
        self.rng, self.st = rng, st
        self.plan: _Plan = []

    def want(self, p: float) -> bool:
        """True with probability ``p`` (one ``rng.random()`` draw)."""
        return bool(self.rng.random() < p)

    def wall(self, *alts: _Maker, tries: int = 4) -> None:
        """Add an entry placed with its back against a wall (``tries`` positions per alternative)."""
        self.plan.append(("wall", list(alts), tries))

    def centre(self, *alts: _Maker, tries: int = 6) -> None:
        """Add an entry placed near the room's centre (``tries`` positions per alternative)."""
        self.plan.append(("centre", list(alts), tries))

    def shelving(self) -> list[_Item]:
        """A bookcase 0.8-1.2 m wide, 1.2-2.0 m high, 0.3-0.4 m deep (a maker: pass it uncalled)."""
        rng = self.rng
        return [_shelving(rng, self.st, _u(rng, 0.8, 1.2), _u(rng, 1.2, 2.0), _u(rng, 0.3, 0.4))]

    def plant(self) -> list[_Item]:
        """A potted plant (a maker: pass it uncalled)."""
        return [_plant(self.rng, self.st)]


def _plan_living_room(b: _PlanBuilder, short: float, long_: float, area: float) -> None:
    """Living room (sides ``short`` <= ``long_`` metres, ``area`` m^2): a sofa group, then maybe a
    fireplace, shelving, a low cabinet, 0-2 armchairs or chairs, 1-2 plants, drawers, a dining set."""
    rng, st = b.rng, b.st
    table = b.want(0.8)
    b.wall(lambda: _sofa_group(rng, st, coffee_table=table),
           lambda: _sofa_group(rng, st, coffee_table=False),
           lambda: _sofa_group(rng, st, coffee_table=False, width=1.5), tries=8)
    if b.want(0.55):
        b.wall(_one(lambda: _fireplace(rng, st)), tries=6)
    if b.want(0.7):
        b.wall(b.shelving)
    if b.want(0.5):
        b.wall(_one(lambda: _cabinet(rng, st, _u(rng, 1.0, 1.6), _u(rng, 0.45, 0.6), _u(rng, 0.4, 0.45),
                                     plinth=False)))
    for _ in range(int(rng.integers(0, 3))):
        b.wall(_one(lambda: _armchair(rng, st) if rng.random() < 0.6 else _chair(rng, st)))
    for _ in range(int(rng.integers(1, 3))):
        b.wall(b.plant)
    if b.want(0.2):
        b.wall(_one(lambda: _drawers(rng, st, _u(rng, 0.7, 1.0), _u(rng, 0.7, 1.0), 0.45)))
    if area > 24 and b.want(0.35):
        b.centre(lambda: _dining_group(rng, st, seats=4))


def _plan_kitchen(b: _PlanBuilder, short: float, long_: float, area: float) -> None:
    """Kitchen (sides ``short`` <= ``long_`` metres, ``area`` m^2): a counter with a sink (run up to
    ``long_ - 0.4`` m), then maybe a second counter, a tall cabinet, a dining set, a plant, shelving."""
    rng, st = b.rng, b.st
    run = min(long_ - 0.4, _u(rng, 1.6, 3.0))
    upper = b.want(0.5)
    b.wall(lambda: [_counter(rng, st, run, sink=True, wall_cabinets=upper)],
           lambda: [_counter(rng, st, 1.4, sink=True)],
           lambda: [_counter(rng, st, 1.0, sink=True)], tries=8)
    if b.want(0.45):
        b.wall(lambda: [_counter(rng, st, min(short - 0.4, _u(rng, 1.0, 2.0)), sink=False)])
    if b.want(0.6):
        b.wall(_one(lambda: _cabinet(rng, st, _u(rng, 0.6, 0.9), _u(rng, 1.8, 2.1), 0.6)))
    if area > 10 and b.want(0.55):
        seats = int(rng.integers(2, 5))
        b.centre(lambda: _dining_group(rng, st, seats=seats), lambda: _dining_group(rng, st, seats=2))
    if b.want(0.3):
        b.wall(b.plant)
    if b.want(0.2):
        b.wall(b.shelving)


def _plan_bathroom(b: _PlanBuilder, short: float, long_: float, area: float) -> None:
    """Bathroom: a pedestal sink, a vanity or a counter with a sink, then maybe a cabinet, drawers,
    a plant, narrow shelving (the room's size does not matter)."""
    rng, st = b.rng, b.st
    r = rng.random()
    first = (_one(lambda: _pedestal_sink(rng, st)) if r < 0.45 else
             _one(lambda: _vanity(rng, st)) if r < 0.8 else
             (lambda: [_counter(rng, st, _u(rng, 1.0, 1.5), sink=True)]))
    b.wall(first, _one(lambda: _pedestal_sink(rng, st)), tries=8)
    if b.want(0.55):
        b.wall(_one(lambda: _cabinet(rng, st, _u(rng, 0.4, 0.6), _u(rng, 1.6, 1.9), 0.35)))
    if b.want(0.25):
        b.wall(_one(lambda: _drawers(rng, st, _u(rng, 0.5, 0.7), _u(rng, 0.6, 0.9), 0.4)))
    if b.want(0.3):
        b.wall(b.plant)
    if b.want(0.2):
        b.wall(_one(lambda: _shelving(rng, st, _u(rng, 0.5, 0.7), _u(rng, 1.0, 1.6), 0.3)))


def _plan_bedroom(b: _PlanBuilder, short: float, long_: float, area: float) -> None:
    """Bedroom (short side ``short`` metres; a double bed needs >= 3 m): a bed group with 0-2
    nightstands, then maybe a wardrobe, drawers, a desk group or a chair, a plant, shelving."""
    rng, st = b.rng, b.st
    double = short >= 3.0 and b.want(0.8)
    ns = int(rng.integers(0, 3))
    b.wall(lambda: _bed_group(rng, st, double=double, nightstands=ns),
           lambda: _bed_group(rng, st, double=double, nightstands=0),
           lambda: _bed_group(rng, st, double=False, nightstands=0), tries=10)
    if b.want(0.75):
        b.wall(_one(lambda: _cabinet(rng, st, _u(rng, 0.8, 1.4), _u(rng, 1.8, 2.1), _u(rng, 0.55, 0.6))),
               _one(lambda: _cabinet(rng, st, 0.6, 1.8, 0.5)))
    if b.want(0.6):
        b.wall(_one(lambda: _drawers(rng, st, _u(rng, 0.7, 1.1), _u(rng, 0.75, 1.2), _u(rng, 0.42, 0.5))))
    if b.want(0.25):
        b.wall(lambda: _desk_group(rng, st))
    elif b.want(0.2):
        b.wall(_one(lambda: _chair(rng, st)))
    if b.want(0.3):
        b.wall(b.plant)
    if b.want(0.3):
        b.wall(b.shelving)


def _plan_dining_room(b: _PlanBuilder, short: float, long_: float, area: float) -> None:
    """Dining room: a dining set of 4-6 seats in the centre (fewer if it does not fit), then maybe a
    sideboard, 0-2 plants, shelving, a fireplace, drawers (the room's size does not matter)."""
    rng, st = b.rng, b.st
    seats = int(rng.integers(4, 7))
    b.centre(lambda: _dining_group(rng, st, seats=seats), lambda: _dining_group(rng, st, seats=4),
             lambda: _dining_group(rng, st, seats=2), tries=8)
    if b.want(0.7):
        b.wall(_one(lambda: _cabinet(rng, st, _u(rng, 1.2, 1.6), _u(rng, 0.8, 0.9), 0.45)))
    for _ in range(int(rng.integers(0, 3))):
        b.wall(b.plant)
    if b.want(0.3):
        b.wall(b.shelving)
    if b.want(0.2):
        b.wall(_one(lambda: _fireplace(rng, st)))
    if b.want(0.2):
        b.wall(_one(lambda: _drawers(rng, st, _u(rng, 0.8, 1.0), _u(rng, 0.8, 1.0), 0.45)))


def _plan_office(b: _PlanBuilder, short: float, long_: float, area: float) -> None:
    """Office: a desk group, 1-2 shelvings, then maybe a cabinet, drawers, a plant, a small sofa
    (the room's size does not matter)."""
    rng, st = b.rng, b.st
    b.wall(lambda: _desk_group(rng, st), tries=8)
    for _ in range(1 + int(b.want(0.4))):
        b.wall(b.shelving)
    if b.want(0.4):
        b.wall(_one(lambda: _cabinet(rng, st, _u(rng, 0.8, 1.0), _u(rng, 1.0, 2.0), 0.45)))
    if b.want(0.5):
        b.wall(_one(lambda: _drawers(rng, st, _u(rng, 0.5, 0.8), _u(rng, 0.6, 0.75), 0.5)))
    if b.want(0.5):
        b.wall(b.plant)
    if b.want(0.2):
        b.wall(lambda: _sofa_group(rng, st, coffee_table=False, width=1.5))


# kind -> planner(builder, short side m, long side m, floor area m^2), one per ROOM_KINDS entry
_ROOM_PLANNERS: dict[str, Callable[[_PlanBuilder, float, float, float], None]] = {
    "living_room": _plan_living_room,
    "kitchen": _plan_kitchen,
    "bathroom": _plan_bathroom,
    "bedroom": _plan_bedroom,
    "dining_room": _plan_dining_room,
    "office": _plan_office,
}


def _plan_room(kind: str, rect: _Rect, rng: np.random.Generator, st: _Style) -> _Plan:
    """What to put in a room, most important first; each entry tries its alternatives in order."""
    sx, sz = rect[2] - rect[0], rect[3] - rect[1]
    short, long_, area = min(sx, sz), max(sx, sz), sx * sz
    planner = _ROOM_PLANNERS.get(kind)
    if planner is None:  # pragma: no cover - kinds come from ROOM_KINDS
        raise SceneError(f"internal: unknown room kind {kind!r}")
    builder = _PlanBuilder(rng, st)
    planner(builder, short, long_, area)
    return builder.plan


def _furnish(placer: _RoomPlacer, plan: _Plan, rng: np.random.Generator) -> None:
    for mode, alternatives, tries in plan:
        for make in alternatives:
            group = make()
            if mode == "wall":
                ok = placer.place_against_wall(group, rng, tries=tries)
            else:
                ok = placer.place_in_centre(group, rng, tries=tries)
            if ok:
                break


# --------------------------------------------------------------------------------------------
# Public API
# --------------------------------------------------------------------------------------------


def _rng_and_seed(seed: int | np.random.SeedSequence | np.random.Generator) -> tuple[np.random.Generator, object]:
    """The generator to draw from and a JSON-ready record of the seed that recreates it."""
    if isinstance(seed, np.random.Generator):
        bg = seed.bit_generator
        return seed, {"bit_generator_state": bg.state}
    if isinstance(seed, np.random.SeedSequence):
        entropy = seed.entropy
        if isinstance(entropy, (list, tuple, np.ndarray)):
            entropy = [int(e) for e in entropy]
        elif entropy is not None:
            entropy = int(entropy)
        return np.random.default_rng(seed), {"entropy": entropy, "spawn_key": [int(k) for k in seed.spawn_key]}
    if isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
        if seed < 0:
            raise SceneError(f"seed must be a non-negative integer. Got {seed}")
        return np.random.default_rng(int(seed)), int(seed)
    raise SceneError(f"seed must be an int, a numpy SeedSequence or a numpy Generator. Got {type(seed).__name__}")


def _room_count(rng: np.random.Generator, num_rooms: int | None) -> int:
    """The number of rooms: ``num_rooms`` checked, or (None) one draw uniform in ``MIN_ROOMS..MAX_ROOMS``."""
    if num_rooms is None:
        return int(rng.integers(MIN_ROOMS, MAX_ROOMS + 1))
    if isinstance(num_rooms, bool) or not isinstance(num_rooms, (int, np.integer)) or not (
            MIN_ROOMS <= num_rooms <= MAX_ROOMS):
        raise SceneError(f"num_rooms must be an integer in [{MIN_ROOMS}, {MAX_ROOMS}]. Got {num_rooms!r}")
    return int(num_rooms)


def _furnish_rooms(boxes: _Boxes, rng: np.random.Generator, rects: list[_Rect], kinds: list[str],
                   doors: list[_Door], st: _Style) -> list[Instance]:
    """Plan, place and add to ``boxes`` the furniture of every room, room by room.

    Returns the instances, ids ``1..N`` in placement order (a support before what rests on it).
    """
    instances: list[Instance] = []
    for r, (rect, kind) in enumerate(zip(rects, kinds)):
        placer = _RoomPlacer(rect, [dr for dr in doors if r in dr.rooms])
        _furnish(placer, _plan_room(kind, rect, rng, st), rng)

        def emit(item: _Item) -> None:
            iid = len(instances) + 1
            instances.append(Instance(iid, item.category, r))
            boxes.add_item(item, iid)
            for child in item.children:
                emit(child)

        for group in placer.groups:
            for item in group:
                emit(item)
    return instances


def _house_scene(boxes: _Boxes, mats: _MaterialTable, rects: list[_Rect], kinds: list[str],
                 instances: list[Instance], scene_id: str, metadata: dict) -> Scene:
    """The house's :class:`Scene`: one mesh of all ``boxes`` (12 triangles per box, labels repeated)."""
    rows = np.asarray(boxes.rows, dtype=np.float64)
    vertices, triangles = boxes_mesh(rows[:, :3], rows[:, 3:])
    rooms = tuple(Room(i, k, *rect) for i, (rect, k) in enumerate(zip(rects, kinds)))
    return Scene(
        vertices=vertices,
        triangles=triangles,
        category=np.repeat(np.asarray(boxes.category, dtype=np.uint8), 12),
        instance=np.repeat(np.asarray(boxes.instance, dtype=np.int32), 12),
        material=np.repeat(np.asarray(boxes.material, dtype=np.int32), 12),
        materials=tuple(mats.materials),
        rooms=rooms,
        instances=tuple(instances),
        scene_id=scene_id,
        metadata=metadata,
    )


def generate_house(seed: int | np.random.SeedSequence | np.random.Generator, *, num_rooms: int | None = None,
                   scene_id: str | None = None) -> Scene:
    """Generate one furnished multi-room house.

    Args:
        seed: an int (>= 0), a ``SeedSequence`` or a ``Generator`` (drawn from, so its state advances).
            The same seed gives byte-identical arrays and equal metadata.
        num_rooms: number of rooms, ``MIN_ROOMS..MAX_ROOMS``; None draws it uniformly from that range.
        scene_id: the scene's name; default ``"house_seed<seed>"`` for an int seed, else ``"house"``.

    Returns:
        A :class:`Scene` in Habitat's frame (floor at y = 0, house rectangle
        ``[0, width_m] x [0, depth_m]`` in x/z): ``rooms`` (one :class:`Room` per room, rectangles to the
        wall centre lines), ``instances`` (one :class:`Instance` per object, ids 1..N), per-triangle
        category/instance/material labels, and ``metadata`` with keys ``generator``,
        ``generator_version``, ``seed``, ``num_rooms``, ``extent_m`` (``[width_m, depth_m]``),
        ``wall_height_m``, ``wall_thickness_m``, ``door_height_m`` and ``doors`` (per door: ``rooms``
        ``[i, j]``, ``normal`` ``"x"`` (the wall is the plane x = ``line``, the gap spans z in
        ``[lo, hi]``) or ``"z"``, ``center`` ``[x, z]``, ``width_m``, ``height_m``).

    Raises:
        SceneError: a bad seed or room count.
    """
    rng, seed_record = _rng_and_seed(seed)
    n = _room_count(rng, num_rooms)
    if scene_id is None:
        scene_id = f"house_seed{seed_record}" if isinstance(seed_record, int) else "house"

    # 1. Floorplan, room kinds, doors.
    w, d, rects = _floorplan(rng, n)
    kinds = _room_kinds(rng, rects)
    doors = _doors(rng, rects, kinds)
    height = round(float(rng.uniform(*WALL_HEIGHT_RANGE_M)), 2)

    # 2. Materials: the house style, then per-room walls and floors.
    mats = _MaterialTable()
    st = _house_style(rng, mats)
    wall_mats = [_wall_material(rng, mats) for _ in rects]
    floor_mats = [_floor_material(rng, mats, k) for k in kinds]

    # 3. Structure.
    boxes = _Boxes()
    pieces = _structure(boxes, rects, doors, w, d, height, wall_mats, floor_mats, st)
    _decorate(boxes, rng, rects, pieces, w, d, height, mats, st)

    # 4. Furniture, room by room; instance ids in placement order (supports before what rests on them).
    instances = _furnish_rooms(boxes, rng, rects, kinds, doors, st)

    # 5. One mesh.
    metadata = {
        "generator": GENERATOR_NAME,
        "generator_version": GENERATOR_VERSION,
        "seed": seed_record,
        "num_rooms": n,
        "extent_m": [w, d],
        "wall_height_m": height,
        "wall_thickness_m": WALL_THICKNESS_M,
        "door_height_m": DOOR_HEIGHT_M,
        "doors": [dr.record() for dr in doors],
    }
    return _house_scene(boxes, mats, rects, kinds, instances, scene_id, metadata)


def generate_houses(count: int, seed: int) -> list[Scene]:
    """``count`` independent houses from one seed (``SeedSequence(seed).spawn(count)``).

    Scene ids are ``house_0000``, ``house_0001``...; house ``i`` equals
    ``generate_house(SeedSequence(seed).spawn(count)[i], scene_id=f"house_{i:04d}")``, and the first
    houses of a longer list equal those of a shorter one.
    """
    if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 0:
        raise SceneError(f"count must be a non-negative integer. Got {count!r}")
    children = np.random.SeedSequence(seed).spawn(int(count))
    return [generate_house(c, scene_id=f"house_{i:04d}") for i, c in enumerate(children)]

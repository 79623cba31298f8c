"""Scene memory: egocentric features projected into a top-down map (SMNet, Cartillier et al. AAAI 2021).

Per frame ``t`` with depth ``D_t``, pose ``p_t = (x, z, yaw)`` (from any pose source: GT, noisy,
VO, smoothed) and features ``F_t (C, H, W)``:

1. **Back-projection**: pixel ``(u, v)`` with depth ``d > 0`` is the camera point
   ``(d (u + 0.5 - cx) / fx, -d (v + 0.5 - cy) / fy, -d)`` (Habitat camera: x right, y up, looking
   along -z), moved to the world by the agent pose at the camera height.
2. **Height filter**: points above ``camera_height + max_above_camera_m`` (0.5 m) are dropped; no
   lower bound, so the floor stays.
3. **Highest point per cell**: of the points of frame ``t`` that fall in one cell, only the highest
   one's feature is used. Heights are compared in units of ``HEIGHT_QUANTUM_M`` (2^-20 m, about
   1 um), so the points of a flat floor tie instead of being ordered by rounding noise; ties go to
   the lowest pixel index, so the result is deterministic.
4. **Memory update** over frames in time order, per cell observed in the frame:
   ``gru``  (SMNet) ``h <- GRUCell(f, h)``, ``h`` starting at zero; ``mean`` the running mean of the
   features; ``max`` their elementwise maximum. Cells never observed keep zeros.
5. **Observed mask** = OR over frames; **temporal multi-hot**: the tour's frames split into ``S``
   (20) equal segments, ``frame t`` in segment ``floor(t S / T)``; bit ``k`` of a cell is set when
   a frame of segment ``k`` observed it.

Steps 1-3 are one compiled pass per frame (:mod:`posenoise.emqa._memory_kernels`, the frames split
over torch's intra-op threads): each pixel's int64 code (height, then pixel) competes for its cell in
a table of ``rows x cols`` slots. It replaced about twenty full-size torch passes and a dense
``frames x cells`` scatter buffer, with the same results, at half the time (``memory bench``).
Steps 4-5 are torch scatters. Geometry runs in float64 (a cell of 2 cm must not move with rounding),
features in their own dtype.

Map frames: :func:`posenoise.datasets.topdown.map_frame_for_scene` (the whole house, 1 m padding)
for full tours; :func:`crop_frame` (``crop_cells`` square, 250 at paper scale) around the observed
cells' centroid for short tours.

Shapes: ``depths (T, H, W)`` float metres (0 = invalid), ``poses (T, 3)``, ``features (T, C, H, W)``;
maps ``(C, rows, cols)`` with rows = world z, columns = world x (:class:`MapFrame`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

from posenoise.datasets.render import Camera
from posenoise.datasets.scenes import CAMERA_HEIGHT_M
from posenoise.datasets.topdown import MapFrame
from posenoise.emqa._memory_kernels import NONE, highest_points
from posenoise.errors import PosenoiseError
from posenoise.threads import run_split

__all__ = ["SceneMemoryError", "UPDATES", "Projection", "SceneMemory", "project_frames", "project_frames_se3",
           "pixel_cells", "crop_frame", "restrict",
           "temporal_segments", "select_features", "build_memory",
           "bare_scatter"]

UPDATES = ("gru", "mean", "max")
MAX_ABOVE_CAMERA_M = 0.5
HEIGHT_QUANTUM_M = 2.0 ** -20  # heights are compared in these units (about 1 um): a flat floor is a tie
# pixels of the frames of one kernel call: its winners' buffers (cell, pixel, height) take 24 B each
_CHUNK_POINTS = 1 << 18


class SceneMemoryError(PosenoiseError, ValueError):
    """Inputs a memory cannot be built from: shapes that do not match, an unknown update, a bad frame."""


@dataclass(frozen=True)
class Projection:
    """The highest point of each (frame, cell): rows sorted by frame, then cell.

    Attributes:
        frame: ``(M,)`` int64 frame index in ``[0, T)``.
        cell: ``(M,)`` int64 flat cell index ``row * cols + col`` of :attr:`map_frame`.
        pixel: ``(M,)`` int64 flat pixel index ``v * W + u`` of the highest point.
        height: ``(M,)`` float64 world height of that point, metres.
        map_frame: the grid the cells index.
        num_frames: ``T``.
        image_hw: ``(H, W)``.
    """

    frame: Tensor
    cell: Tensor
    pixel: Tensor
    height: Tensor
    map_frame: MapFrame
    num_frames: int
    image_hw: tuple[int, int]

    def __len__(self) -> int:
        return int(self.cell.numel())

    def cells_rc(self) -> np.ndarray:
        """``(M, 2)`` ``(row, col)`` of :attr:`cell`."""
        c = self.cell.numpy()
        return np.stack([c // self.map_frame.cols, c % self.map_frame.cols], axis=-1)


@dataclass(frozen=True)
class SceneMemory:
    """A built memory: ``features (D, rows, cols)``, ``observed (rows, cols)`` bool,
    ``temporal (S, rows, cols)`` bool, on :attr:`map_frame`, by update rule :attr:`update`."""

    features: Tensor
    observed: Tensor
    temporal: Tensor
    map_frame: MapFrame
    update: str


def _as_tensor(a, dtype=None) -> Tensor:
    t = a if isinstance(a, Tensor) else torch.from_numpy(np.ascontiguousarray(a))
    return t if dtype is None else t.to(dtype)


def _as_depths(a) -> Tensor:
    """Depths as a float32 or float64 tensor (the projection's kernel reads either as float64)."""
    d = _as_tensor(a)
    return d if d.dtype in (torch.float32, torch.float64) else d.to(torch.float64)


def _check_frames(depths: Tensor, poses: Tensor, camera: Camera) -> None:
    if depths.ndim != 3:
        raise SceneMemoryError(f"depths must be (T, H, W) metres. Got shape {tuple(depths.shape)}")
    if tuple(depths.shape[1:]) != (camera.height, camera.width):
        raise SceneMemoryError(f"depths are {tuple(depths.shape[1:])} (H, W) but the camera is "
                           f"{(camera.height, camera.width)}")
    if poses.shape != (depths.shape[0], 3):
        raise SceneMemoryError(f"poses must be ({depths.shape[0]}, 3) (x, z, yaw) for {depths.shape[0]} frames. "
                           f"Got {tuple(poses.shape)}")
    if not torch.isfinite(poses).all():
        raise SceneMemoryError("poses must be finite")


def project_frames(depths: "np.ndarray | Tensor", poses: "np.ndarray | Tensor", camera: Camera, map_frame: MapFrame,
                   *, camera_height_m: float = CAMERA_HEIGHT_M,
                   max_above_camera_m: float = MAX_ABOVE_CAMERA_M) -> Projection:
    """Back-project, height-filter and keep the highest point per cell of every frame (steps 1-3).

    Args:
        depths: ``(T, H, W)`` z-depth, metres; 0, negative or non-finite = invalid.
        poses: ``(T, 3)`` SE(2) agent poses ``(x, z, yaw)`` the frames are placed at.
        camera: the pinhole camera of the frames (``fx = fy``, ``cx = W / 2``, ``cy = H / 2``).
        map_frame: the top-down grid; points outside it are dropped.
        camera_height_m: camera height above the floor.
        max_above_camera_m: the height filter's margin.
    """
    d = _as_depths(depths)
    p = _as_tensor(poses, torch.float64)
    _check_frames(d, p, camera)
    t, h, w = d.shape
    rx, ry, pose = _se2_camera(p, camera, torch.arange(h), torch.arange(w), camera_height_m)
    return _highest_points(d, rx, ry, pose, torch.full((t,), camera_height_m + max_above_camera_m, dtype=torch.float64),
                           map_frame)


def _se2_camera(p: Tensor, camera: Camera, rows: Tensor, cols: Tensor, camera_height_m: float):
    """``(rx, ry, pose)`` of the pixels ``rows x cols`` of frames placed at the SE(2) poses ``p``:
    pixel ``(v, u)`` at depth ``d`` is the world point ``pose[t, :, 3] + d (pose[t, :, 0] rx +
    pose[t, :, 1] ry + pose[t, :, 2])``; ``rx, ry (len(rows), len(cols))``, ``pose (T, 3, 4)``."""
    v, u = torch.meshgrid(rows.to(torch.float64), cols.to(torch.float64), indexing="ij")
    rx, ry = (u + 0.5 - camera.width / 2.0) / camera.fx, (v + 0.5 - camera.height / 2.0) / camera.fy
    c, sn = torch.cos(p[:, 2]), torch.sin(p[:, 2])
    # camera point (d rx, -d ry, -d), rotated by yaw about +y and moved to (x, h, z)
    pose = torch.zeros(len(p), 3, 4, dtype=torch.float64)
    pose[:, 0, 0], pose[:, 0, 2], pose[:, 0, 3] = c, -sn, p[:, 0]
    pose[:, 1, 1], pose[:, 1, 3] = -1.0, camera_height_m
    pose[:, 2, 0], pose[:, 2, 2], pose[:, 2, 3] = -sn, -c, p[:, 1]
    return rx, ry, pose


def pixel_cells(depths: "np.ndarray | Tensor", poses: "np.ndarray | Tensor", camera: Camera, map_frame: MapFrame, *,
                stride: int = 1, camera_height_m: float = CAMERA_HEIGHT_M,
                max_above_camera_m: float = MAX_ABOVE_CAMERA_M) -> Tensor:
    """``(T, h, w)`` int64: the flat cell (``row * cols + col`` of ``map_frame``) every ``stride``-th
    pixel lands in (rows and columns ``stride // 2``, ``stride // 2 + stride``, ... below H and W:
    ``h = len(range(stride // 2, H, stride))``), through its depth and the frame's pose; -1 where the depth is
    invalid, the point lies above the height filter's top or outside the map. The egocentric pixel
    output space reads a top-down answer through it (arguments as :func:`project_frames`)."""
    if isinstance(stride, bool) or not isinstance(stride, (int, np.integer)) or stride < 1:
        raise SceneMemoryError(f"the pixel stride must be a positive whole number. Got {stride!r}")
    d = _as_tensor(depths, torch.float64)
    p = _as_tensor(poses, torch.float64)
    _check_frames(d, p, camera)
    t, h, w = d.shape
    rows, cols = torch.arange(stride // 2, h, stride), torch.arange(stride // 2, w, stride)
    dd = d[:, rows][:, :, cols].reshape(t, -1)
    rx, ry, pose = _se2_camera(p, camera, rows, cols, camera_height_m)
    wx, wy, wz = (pose[:, k, 3:4] + dd * (pose[:, k, 0:1] * rx.reshape(-1) + pose[:, k, 1:2] * ry.reshape(-1)
                                           + pose[:, k, 2:3]) for k in range(3))
    top = camera_height_m + max_above_camera_m
    col = ((wx - map_frame.x_min) / map_frame.cell_size_m).floor_()
    row = ((wz - map_frame.z_min) / map_frame.cell_size_m).floor_()
    keep = (dd > 0) & (wy <= top) & (col >= 0) & (col < map_frame.cols) & (row >= 0) & (row < map_frame.rows)
    cell = torch.where(keep, row.nan_to_num(0).long() * map_frame.cols + col.nan_to_num(0).long(), -1)
    return cell.reshape(t, len(rows), len(cols))


def project_frames_se3(depths: "np.ndarray | Tensor", poses: "np.ndarray | Tensor",
                       intrinsics: tuple[float, float, float, float], map_frame: MapFrame, *,
                       max_above_camera_m: float = MAX_ABOVE_CAMERA_M) -> Projection:
    """:func:`project_frames` for 6-DoF cameras (real, hand-held frames: roll, pitch, height change).

    Args:
        depths: ``(T, H, W)`` z-depth, metres; 0, negative or non-finite = invalid.
        poses: ``(T, 4, 4)`` ``T_world_camera`` with the world's y axis up (posenoise's world:
            :func:`posenoise.datasets.tum.to_habitat_world`) and the camera in OpenCV optical
            axes (x right, y down, z forward).
        intrinsics: ``(fx, fy, cx, cy)`` in OpenCV's convention (pixel ``(u, v)``'s centre at ``(u, v)``).
        map_frame: the top-down grid (rows = world z, columns = world x).
        max_above_camera_m: points higher than each frame's camera plus this are dropped.
    """
    d = _as_depths(depths)
    T = _as_tensor(poses, torch.float64)
    if d.ndim != 3:
        raise SceneMemoryError(f"depths must be (T, H, W) metres. Got shape {tuple(d.shape)}")
    if tuple(T.shape) != (d.shape[0], 4, 4):
        raise SceneMemoryError(f"poses must be ({d.shape[0]}, 4, 4) T_world_camera. Got {tuple(T.shape)}")
    if not torch.isfinite(T).all():
        raise SceneMemoryError("poses must be finite")
    fx, fy, cx, cy = (float(x) for x in intrinsics)
    if not (fx > 0 and fy > 0):
        raise SceneMemoryError(f"focal lengths must be positive. Got fx={fx}, fy={fy}")
    _, h, w = d.shape
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    rx, ry = (u - cx) / fx, (v - cy) / fy

    # R (d rx, d ry, d) + t
    return _highest_points(d, rx, ry, T[:, :3, :4], T[:, 1, 3] + max_above_camera_m, map_frame)


def _highest_points(d: Tensor, rx: Tensor, ry: Tensor, pose: Tensor, top: Tensor, map_frame: MapFrame) -> Projection:
    """Steps 2-3 for ``(T, H, W)`` depths whose pixel ``p`` is the world point ``pose[t, :, 3] +
    d (pose[t, :, 0] rx[p] + pose[t, :, 1] ry[p] + pose[t, :, 2])`` (``rx, ry (H, W)``, ``pose (T, 3, 4)``),
    kept at heights up to ``top (T,)``. The per-point loop is
    :func:`posenoise.emqa._memory_kernels.highest_points`, the frames split over torch's intra-op threads."""
    t_frames, h, w = d.shape
    hw = h * w
    pix_bits = max(1, (hw - 1).bit_length())
    depth = np.ascontiguousarray(d.detach().reshape(t_frames, hw).numpy())  # float32 or float64
    pixel_rays = [np.ascontiguousarray(a.reshape(hw).numpy()) for a in (rx, ry)]
    poses, tops = np.ascontiguousarray(pose.numpy()), np.ascontiguousarray(top.numpy())
    fixed = (map_frame.x_min, map_frame.z_min, map_frame.cell_size_m, map_frame.rows, map_frame.cols,
             1.0 / HEIGHT_QUANTUM_M, float((1 << (62 - pix_bits)) - 1), pix_bits)
    groups = max(1, min(torch.get_num_threads(), t_frames))
    bounds = [t_frames * g // groups for g in range(groups + 1)]
    chunk = max(1, _CHUNK_POINTS // hw)  # frames per kernel call: bounds the winners' buffers
    counts = np.zeros(t_frames, np.int64)
    found: list[list[tuple[np.ndarray, ...]]] = [[] for _ in range(groups)]

    def work(g: int, _groups: int) -> None:
        # a cell table (the kernel leaves it all NONE again), the touched cells, the winners
        table, touched = np.full(map_frame.rows * map_frame.cols, NONE, np.int64), np.empty(hw, np.int64)
        size = min(chunk, bounds[g + 1] - bounds[g]) * min(hw, map_frame.rows * map_frame.cols)
        buf = (np.empty(size, np.int64), np.empty(size, np.int64), np.empty(size, np.float64))
        for lo in range(bounds[g], bounds[g + 1], chunk):
            hi = min(lo + chunk, bounds[g + 1])
            n = highest_points(depth[lo:hi], *pixel_rays, poses[lo:hi], tops[lo:hi], *fixed, table, touched, *buf,
                               counts[lo:hi])
            found[g].append(tuple(a[:n].copy() for a in buf))

    run_split(work, groups)
    parts = [p for group in found for p in group] or [(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))]
    cell, pixel, height = (torch.from_numpy(np.concatenate(column)) for column in zip(*parts))
    frame = torch.repeat_interleave(torch.arange(t_frames), torch.from_numpy(counts))
    return Projection(frame, cell, pixel, height, map_frame, t_frames, (h, w))


def crop_frame(map_frame: MapFrame, projection: Projection, size: int) -> MapFrame:
    """A ``size x size`` window of ``map_frame`` centred on the observed cells' centroid (SMNet's
    training crops; short tours). The window may extend past the parent grid (those cells stay unobserved)."""
    if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or size < 1:
        raise SceneMemoryError(f"the crop size must be a positive number of cells. Got {size!r}")
    if len(projection) == 0:
        raise SceneMemoryError("no cell was observed: there is nothing to centre a crop on")
    cells = torch.unique(projection.cell)
    rc = np.stack([(cells // map_frame.cols).numpy(), (cells % map_frame.cols).numpy()], axis=-1)
    r0 = int(round(rc[:, 0].mean() + 0.5 - size / 2.0))
    c0 = int(round(rc[:, 1].mean() + 0.5 - size / 2.0))
    return MapFrame(map_frame.x_min + c0 * map_frame.cell_size_m, map_frame.z_min + r0 * map_frame.cell_size_m,
                    map_frame.cell_size_m, int(size), int(size))


def restrict(projection: Projection, sub: MapFrame) -> Projection:
    """``projection`` in the grid ``sub`` (same cell size, offset by whole cells: :func:`crop_frame`);
    rows whose cell lies outside ``sub`` are dropped."""
    parent = projection.map_frame
    if not math.isclose(sub.cell_size_m, parent.cell_size_m):
        raise SceneMemoryError(f"a sub-grid must have the parent's cell size ({parent.cell_size_m} m). "
                           f"Got {sub.cell_size_m} m")
    dc = (sub.x_min - parent.x_min) / parent.cell_size_m
    dr = (sub.z_min - parent.z_min) / parent.cell_size_m
    if abs(dc - round(dc)) > 1e-6 or abs(dr - round(dr)) > 1e-6:
        raise SceneMemoryError("a sub-grid must be offset from its parent by whole cells")
    r = projection.cell // parent.cols - int(round(dr))
    c = projection.cell % parent.cols - int(round(dc))
    keep = (r >= 0) & (r < sub.rows) & (c >= 0) & (c < sub.cols)
    return Projection(projection.frame[keep], r[keep] * sub.cols + c[keep], projection.pixel[keep],
                      projection.height[keep], sub, projection.num_frames, projection.image_hw)


def temporal_segments(num_frames: int, segments: int = 20) -> Tensor:
    """``(T,)`` int64 segment of each frame: ``floor(t * S / T)`` (20 equal segments, as EMQA)."""
    if num_frames < 1 or segments < 1:
        raise SceneMemoryError(f"need at least one frame and one segment. Got {num_frames} frames, {segments} segments")
    return torch.arange(num_frames, dtype=torch.int64) * segments // num_frames


def select_features(features, projection: Projection) -> Tensor:
    """``(M, C)``: the feature of each (frame, cell)'s highest point, from ``(T, C, H, W)`` frames'
    features; pass it to :func:`build_memory` instead of the frames' features to store or reuse it."""
    f = _as_tensor(features)
    if not torch.is_floating_point(f):
        f = f.float()
    if f.ndim == 2:
        if f.shape[0] != len(projection):
            raise SceneMemoryError(f"selected features must be ({len(projection)}, C), one row per projected cell. "
                                   f"Got {tuple(f.shape)}")
        return f
    t, (h, w) = projection.num_frames, projection.image_hw
    if f.ndim != 4 or f.shape[0] != t or tuple(f.shape[2:]) != (h, w):
        raise SceneMemoryError(f"features must be ({t}, C, {h}, {w}) for this projection. Got {tuple(f.shape)}")
    # (C, M) gathered frame by frame (each channel's row of a frame is contiguous), returned as (M, C)
    f = f.reshape(t, f.shape[1], h * w)
    bounds = torch.searchsorted(projection.frame, torch.arange(t + 1)).tolist()
    pixel = projection.pixel.to(f.device)
    cols = [f[i].index_select(1, pixel[bounds[i]:bounds[i + 1]]) for i in range(t) if bounds[i] < bounds[i + 1]]
    if not cols:
        return f.new_zeros(0, f.shape[1])
    return torch.cat(cols, 1).T


def build_memory(features: "np.ndarray | Tensor", projection: Projection, *, update: str = "mean",
                 gru: nn.GRUCell | None = None, segments: int = 20) -> SceneMemory:
    """The memory of a tour from its projection and per-frame features (steps 4-5).

    Args:
        features: ``(T, C, H, W)`` egocentric features (oracle one-hot or a learned encoder's), at the
            depth images' resolution, or their :func:`select_features` ``(M, C)``.
        projection: :func:`project_frames` of the same frames.
        update: ``"gru"`` (needs ``gru``, a ``GRUCell(C, D)``; differentiable, one step per frame in
            time order), ``"mean"`` or ``"max"`` (``D = C``).
        segments: the temporal multi-hot's number of segments ``S``.

    The memory is on the features' device (the projection's indices may stay on the CPU).
    """
    if update not in UPDATES:
        raise SceneMemoryError(f"update must be one of {', '.join(UPDATES)}. Got {update!r}")
    sel = select_features(features, projection)
    mf = projection.map_frame
    ncells = mf.rows * mf.cols
    cell, frame, dev = projection.cell, projection.frame, sel.device  # the projection's indices stay on the CPU
    observed = torch.zeros(ncells, dtype=torch.bool)
    observed[cell] = True
    temporal = torch.zeros(segments, ncells, dtype=torch.bool)
    temporal[temporal_segments(projection.num_frames, segments)[frame], cell] = True
    observed, temporal, cell = observed.to(dev), temporal.to(dev), cell.to(dev)  # the memory is on the features' device
    if update == "gru":
        if gru is None or not isinstance(gru, nn.GRUCell):
            raise SceneMemoryError("update='gru' needs gru=nn.GRUCell(C, D)")
        if gru.input_size != sel.shape[1]:
            raise SceneMemoryError(f"the GRU takes {gru.input_size}-d features; these are {sel.shape[1]}-d")
        state = torch.zeros(ncells, gru.hidden_size, dtype=sel.dtype, device=dev)
        bounds = torch.searchsorted(frame, torch.arange(projection.num_frames + 1)).tolist()
        for t in range(projection.num_frames):
            a, b = bounds[t], bounds[t + 1]
            if a == b:
                continue
            idx = cell[a:b]
            # in place: state[idx] is a copy, so autograd keeps nothing this overwrites (a copy of
            # the whole (cells, D) state per frame was the GRU update's main cost)
            state.index_copy_(0, idx, gru(sel[a:b], state[idx]))
        mem = state.T
    elif update == "mean":  # channel-first (C, cells), the map's layout
        sums = torch.zeros(sel.shape[1], ncells, dtype=sel.dtype, device=dev).index_add_(1, cell, sel.T)
        mem = sums.div_(torch.bincount(cell, minlength=ncells).clamp_min(1).to(sel.dtype))
    else:
        mem = torch.zeros(sel.shape[1], ncells, dtype=sel.dtype, device=dev)
        mem = mem.scatter_reduce(1, cell[None].expand(sel.shape[1], -1), sel.T, reduce="amax", include_self=False)
    return SceneMemory(mem.reshape(-1, mf.rows, mf.cols), observed.reshape(mf.rows, mf.cols),
                       temporal.reshape(segments, mf.rows, mf.cols), mf, update)


def bare_scatter(features: Tensor, cell: Tensor, ncells: int) -> Tensor:
    """The reference of ``memory bench``: every point's feature scatter-maxed into its cell, nothing else.

    ``features (N, C)``, ``cell (N,)`` -> ``(ncells, C)``.
    """
    out = torch.zeros(ncells, features.shape[1], dtype=features.dtype, device=features.device)
    return out.scatter_reduce_(0, cell[:, None].expand_as(features), features, reduce="amax", include_self=False)

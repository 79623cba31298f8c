"""Observation-pair datasets for learned visual odometry (PointNav-VO / EMQA).

Generation (as PointNav-VO's data collection): an *episode* samples a start and a goal uniformly among
the navigable points of a scene's grid (its largest 8-connected component, so that the goal is
reachable), a start yaw uniformly in ``[-pi, pi)``, and follows the shortest path with the discrete
actions of an action spec (:func:`posenoise.datasets.agent.follow_path`), optionally with actuation
noise (a :class:`posenoise.noise.actuation.LoCoBotNoise`: the executed motion then differs from the
command, and the follower re-plans from where the agent really is). Every consecutive pair of poses
``(pose_t, pose_tp1)`` (before and after an action) becomes one pair with its action id and the TRUE
delta ``delta_t_tp1 = geometry.between(pose_t, pose_tp1)`` (float64; PointNav-VO stored float16, about
1 cm error at 10 m). The follower never emits ``stop``, so no pair has it.

With ``episodes="open_loop"`` an episode instead plans without noise and executes the plan's actions
blind with the noise, each from the pose the last one really reached: the trajectories of a tour
driven open loop (``vo eval --actuation-noise``), where the agent drifts off its plan and many forward
steps end at a wall.

Collisions: a forward step that hits an obstacle stops at the obstacle (or slides, with
``allow_sliding``); such pairs are KEPT by default with ``collided = True`` (their target is still
the true motion, often shorter than commanded); ``include_collided=False`` drops them.

Records are cheap (poses only): a :class:`PairTable` of arrays; :meth:`PairTable.spec` gives one
:class:`PairSpec`. The images are rendered from the poses when a sample is read.

Determinism: the pair table is a pure function of (grids, spec, action filter, counts, noise, seed):
episode ``e`` draws from its own generator ``default_rng([seed, e])``, episodes visit the scenes in
turn (``e mod num_scenes``) and are run until ``num_pairs`` pairs of the selected action exist (the
table for ``n`` pairs is the first ``n`` pairs of a longer table). It is built once, at construction,
in the main process; workers receive it with the dataset. Rendering is deterministic, and optional
sensor noise draws from ``SeedSequence([seed, index, 1])``; so sample ``i`` is the same bytes whatever
the worker count and the reading order.

Input layout of a sample (the VO model's, as PointNav-VO): ``x (8, H, W) float32`` =
``[rgb_t / 255 (3), clip(depth_t / 10 m, 0, 1) (1), rgb_tp1 / 255 (3), clip(depth_tp1 / 10 m, 0, 1) (1)]``
(depth 0 = invalid stays 0); ``target (3,) float32`` = ``delta_t_tp1`` ``(dx_m, dz_m, dyaw_rad)``
(frame t+1 in frame t, Habitat frame: a noiseless emqa forward step is ``(0, -0.1, 0)``, a left turn
``(0, 0, +9 deg)``); ``action`` int (Habitat id: 1 forward, 2 left, 3 right).

Speed (2-core laptop, 64x64, two default houses): ``__getitem__`` is two renders (``cast_rays``
dominates, about 0.7-0.9 ms each) and costs 1.5-2.5 ms, i.e. 400-670 samples/s in one process; a
DataLoader with 2 workers gives no more (340-410: the cores are shared and a 128-batch is 16 MB of
inter-process copies). ``cache_frames=True`` renders each distinct frame once per process (later
epochs: ~16k samples/s in one process), so use ``num_workers=0, cache_frames=True`` on small machines.

Stored pairs (PointNav-VO keeps its pairs in HDF5): :mod:`posenoise.datasets.pair_folders` renders
every pair of a dataset once into a folder of HDF5 shards with a checksummed manifest and reads the
same samples back; the on-the-fly path here is the default.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from posenoise.datasets.agent import (Action, ActionSpec, AgentError, PathFollowResult, follow_path, get_spec,
                                      step_pose)
from posenoise.datasets.navigation import NavGrid, build_navgrid
from posenoise.datasets.render import Camera, NoiseModel, Renderer
from posenoise.datasets.scenes import CAMERA_HEIGHT_M, Scene
from posenoise.errors import PosenoiseError
from posenoise.geometry import between

__all__ = [
    "VOPairsError",
    "DEPTH_NORM_M",
    "VO_ACTIONS",
    "EPISODE_MODES",
    "PairSpec",
    "PairTable",
    "parse_vo_action",
    "generate_pairs",
    "split_by_scene",
    "pair_input",
    "pair_inputs",
    "VOPairDataset",
]

DEPTH_NORM_M = 10.0  # depth is normalised to [0, 1] over 0-10 m (PointNav-VO)
MAX_EPISODE_STEPS = 500  # actions per episode at most (a stuck follower ends its episode here)

# The action filters a dataset accepts: short name -> action ids kept.
VO_ACTIONS: dict[str, tuple[int, ...]] = {
    "forward": (int(Action.MOVE_FORWARD),),
    "left": (int(Action.TURN_LEFT),),
    "right": (int(Action.TURN_RIGHT),),
    "all": (int(Action.MOVE_FORWARD), int(Action.TURN_LEFT), int(Action.TURN_RIGHT)),
}
_ALIASES = {"move_forward": "forward", "turn_left": "left", "turn_right": "right"}


class VOPairsError(PosenoiseError):
    """A VO pair dataset that cannot be built or read: bad spec, action, size, count, seed or cache."""


# --------------------------------------------------------------------------------------------
# Records
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PairSpec:
    """One observation pair (poses only; the images are rendered from them).

    Attributes:
        scene: index of the scene in the dataset's scene list.
        pose_t: ``(3,)`` float64 agent pose ``(x_m, z_m, yaw_rad)`` before the action.
        pose_tp1: ``(3,)`` float64 agent pose after the action (the true, possibly noisy, motion).
        action: Habitat action id (1 forward, 2 left, 3 right).
        collided: whether the action's translation hit an obstacle.
    """

    scene: int
    pose_t: np.ndarray
    pose_tp1: np.ndarray
    action: int
    collided: bool

    @property
    def delta_t_tp1(self) -> np.ndarray:
        """``(3,)`` float64 ``between(pose_t, pose_tp1)``: the motion in frame t."""
        return between(self.pose_t, self.pose_tp1)


@dataclass(frozen=True, eq=False)
class PairTable:
    """``N`` observation pairs as arrays (one row per pair; cheap to pickle into workers).

    Attributes:
        scene: ``(N,)`` int64 scene indices.
        pose_t: ``(N, 3)`` float64 poses before the action ``(x_m, z_m, yaw_rad)``.
        pose_tp1: ``(N, 3)`` float64 poses after the action.
        action: ``(N,)`` int64 Habitat action ids.
        collided: ``(N,)`` bool.
        episode: ``(N,)`` int64 episode each pair came from.
        delta: ``(N, 3)`` float64 ``between(pose_t, pose_tp1)``.
    """

    scene: np.ndarray
    pose_t: np.ndarray
    pose_tp1: np.ndarray
    action: np.ndarray
    collided: np.ndarray
    episode: np.ndarray
    delta: np.ndarray

    def __len__(self) -> int:
        return int(self.scene.shape[0])

    def spec(self, i: int) -> PairSpec:
        """Pair ``i`` as a :class:`PairSpec`."""
        return PairSpec(int(self.scene[i]), self.pose_t[i].copy(), self.pose_tp1[i].copy(), int(self.action[i]),
                        bool(self.collided[i]))

    def specs(self) -> list[PairSpec]:
        """All pairs as :class:`PairSpec` records."""
        return [self.spec(i) for i in range(len(self))]


# --------------------------------------------------------------------------------------------
# Argument checks
# --------------------------------------------------------------------------------------------


def _positive_int(value, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
        raise VOPairsError(f"{name} must be a positive integer. Got {value!r}")
    return int(value)


def _seed(value) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
        raise VOPairsError(f"seed must be a non-negative integer. Got {value!r}")
    return int(value)


def _spec(spec) -> ActionSpec:
    try:
        return get_spec(spec)
    except AgentError:
        raise VOPairsError(f"unknown action spec {spec!r}; expected 'emqa' or 'pointnav' (or an ActionSpec)") from None


def parse_vo_action(action: str) -> str:
    """The filter name (``"forward"``, ``"left"``, ``"right"`` or ``"all"``) of ``action``.

    Habitat names (``"move_forward"``, ``"turn_left"``, ``"turn_right"``) are accepted too.

    Raises:
        VOPairsError: anything else (``stop`` has no motion and no VO model).
    """
    key = action.strip().lower() if isinstance(action, str) else None
    key = _ALIASES.get(key, key)
    if key not in VO_ACTIONS:
        raise VOPairsError(f"unknown VO action {action!r}; expected one of {', '.join(VO_ACTIONS)}")
    return key


def _image_hw(image_hw) -> tuple[int, int]:
    try:
        h, w = image_hw
    except (TypeError, ValueError):
        raise VOPairsError(f"image_hw must be a pair (height, width) of positive integers. Got {image_hw!r}") from None
    return _positive_int(h, "image height"), _positive_int(w, "image width")


def _check_noise(noise) -> None:
    if noise is not None and not callable(getattr(noise, "sample", None)):
        raise VOPairsError(f"noise must be None or an actuation noise model with .sample(action, spec, rng) "
                           f"(e.g. LoCoBotNoise). Got {noise!r}")


# --------------------------------------------------------------------------------------------
# Pair generation (poses only)
# --------------------------------------------------------------------------------------------


_PART_KEYS = ("scene", "pose_t", "pose_tp1", "action", "collided", "episode")  # PairTable columns but delta


def _check_grids(grids: Sequence[NavGrid]) -> list[NavGrid]:
    """``grids`` as a list, checked to be a non-empty sequence of :class:`NavGrid`."""
    grids = list(grids)
    if not grids or not all(isinstance(g, NavGrid) for g in grids):
        raise VOPairsError("grids must be a non-empty sequence of NavGrid (one per scene)")
    return grids


def _largest_components(grids: list[NavGrid]) -> list[NavGrid]:
    """Each grid's largest 8-connected component (where episodes sample start and goal).

    Raises:
        VOPairsError: a grid without navigable cells.
    """
    comps = []
    for i, g in enumerate(grids):
        c = g.largest_component()
        if c.num_free == 0:
            raise VOPairsError(f"scene {i} has no navigable cell; cannot sample VO pairs there")
        comps.append(c)
    return comps


EPISODE_MODES = ("follow", "open_loop")
"""How a pair episode meets the actuation noise: ``follow`` (PointNav-VO's collection: the follower
re-plans from where the noisy agent really is) or ``open_loop`` (the noiseless plan's actions executed
blind with the noise, as ``vo eval --actuation-noise`` drives its tours: the agent drifts off the plan
and walks into walls)."""


def _run_episode(grid: NavGrid, spec: ActionSpec, seed: int, episode: int, noise,
                 allow_sliding: bool, mode: str = "follow") -> PathFollowResult:
    """Episode ``episode``: with ``default_rng([seed, episode])``, a start and a goal uniform among
    ``grid``'s free cells, a start yaw uniform in ``[-pi, pi)`` rad, then :func:`follow_path` (at most
    :data:`MAX_EPISODE_STEPS` actions; the noise draws from the same generator). ``mode="open_loop"``
    (with noise): the noiseless follower's actions, then each executed from the pose the last one
    really reached, with the noise (:func:`posenoise.datasets.agent.step_pose`, the step of
    :func:`posenoise.noise.poses.dead_reckoning`)."""
    rng = np.random.default_rng([seed, episode])
    start, goal = grid.sample_navigable(rng, 2)
    pose = np.array([start[0], start[1], float(rng.uniform(-math.pi, math.pi))])
    if mode == "follow" or noise is None:
        return follow_path(grid, pose, goal, spec, max_steps=MAX_EPISODE_STEPS, noise=noise, rng=rng,
                           allow_sliding=allow_sliding)
    plan = follow_path(grid, pose, goal, spec, max_steps=MAX_EPISODE_STEPS, allow_sliding=allow_sliding)
    poses = np.empty((plan.actions.size + 1, 3))
    poses[0] = pose
    collided = np.zeros(plan.actions.size, dtype=bool)
    for t, a in enumerate(plan.actions.tolist()):
        res = step_pose(grid, poses[t], a, spec, noise=noise, rng=rng, allow_sliding=allow_sliding)
        poses[t + 1], collided[t] = res.pose, res.collided
    return PathFollowResult(plan.actions, poses, collided, False)


def _selected_steps(run: PathFollowResult, keep: np.ndarray, include_collided: bool) -> np.ndarray:
    """``(k,)`` int64 indices of the actions of ``run`` in ``keep`` (and, unless ``include_collided``,
    that did not collide), in order."""
    mask = np.isin(run.actions, keep)
    if not include_collided:
        mask &= ~run.collisions
    return np.flatnonzero(mask)


def _append_pairs(parts: dict[str, list[np.ndarray]], run: PathFollowResult, idx: np.ndarray, scene: int,
                  episode: int) -> None:
    """Append the pairs ``(poses[i], poses[i + 1])`` of ``run``'s steps ``idx`` (k,) to the columns ``parts``."""
    parts["scene"].append(np.full(idx.size, scene, dtype=np.int64))
    parts["pose_t"].append(run.poses[idx])
    parts["pose_tp1"].append(run.poses[idx + 1])
    parts["action"].append(run.actions[idx])
    parts["collided"].append(run.collisions[idx])
    parts["episode"].append(np.full(idx.size, episode, dtype=np.int64))


def _pair_table(parts: dict[str, list[np.ndarray]]) -> PairTable:
    """The :class:`PairTable` of the concatenated columns ``parts`` (deltas computed here)."""
    cat = {k: np.concatenate(v) for k, v in parts.items()}
    pose_t = cat["pose_t"].astype(np.float64)
    pose_tp1 = cat["pose_tp1"].astype(np.float64)
    return PairTable(scene=cat["scene"], pose_t=pose_t, pose_tp1=pose_tp1, action=cat["action"].astype(np.int64),
                     collided=cat["collided"].astype(bool), episode=cat["episode"],
                     delta=between(pose_t, pose_tp1))


def generate_pairs(
    grids: Sequence[NavGrid],
    *,
    action: str,
    spec: str | ActionSpec,
    num_pairs: int,
    seed: int,
    noise=None,
    include_collided: bool = True,
    allow_sliding: bool = False,
    max_episodes: int | None = None,
    episodes: str = "follow",
) -> PairTable:
    """The first ``num_pairs`` pairs of the selected action from seeded shortest-path episodes.

    Episode ``e`` (0, 1, ...) runs in scene ``e mod len(grids)`` with generator
    ``default_rng([seed, e])``: start and goal uniform in the grid's largest component, start yaw
    uniform in ``[-pi, pi)``, then :func:`follow_path` (at most :data:`MAX_EPISODE_STEPS` actions,
    the noise drawing from the same generator). Its pairs whose action passes the filter (and, with
    ``include_collided=False``, that did not collide) are appended in order.

    Args:
        grids: one navigable grid per scene (the largest component is taken here).
        action: ``"forward"``, ``"left"``, ``"right"`` or ``"all"`` (see :func:`parse_vo_action`).
        spec: ``"emqa"`` (0.10 m / 9 deg), ``"pointnav"`` (0.25 m / 30 deg) or an ActionSpec.
        num_pairs: pairs to return (> 0).
        seed: non-negative integer.
        noise: actuation noise (``.sample(action, spec, rng)``, e.g. ``LoCoBotNoise``) or None.
        include_collided: keep pairs whose action collided (flagged in ``collided``).
        allow_sliding: slide along obstacles on collision (see ``step_pose``).
        max_episodes: give up after this many episodes; default ``100 + 10 * num_pairs``.
        episodes: how an episode meets the noise (:data:`EPISODE_MODES`); without noise both are alike.

    Returns:
        A :class:`PairTable` of exactly ``num_pairs`` rows.

    Raises:
        VOPairsError: bad arguments, a grid without free cells, or too few pairs after
            ``max_episodes`` episodes.
    """
    # 1. Arguments.
    key = parse_vo_action(action)
    spec = _spec(spec)
    n = _positive_int(num_pairs, "num_pairs")
    seed = _seed(seed)
    _check_noise(noise)
    grids = _check_grids(grids)
    limit = 100 + 10 * n if max_episodes is None else _positive_int(max_episodes, "max_episodes")
    if episodes not in EPISODE_MODES:
        raise VOPairsError(f"unknown pair episodes {episodes!r}; expected one of {', '.join(EPISODE_MODES)}")
    comps = _largest_components(grids)
    keep = np.asarray(VO_ACTIONS[key], dtype=np.int64)

    # 2. Episodes, scenes in turn, until n pairs of the selected action exist.
    parts: dict[str, list[np.ndarray]] = {k: [] for k in _PART_KEYS}
    have = 0
    for e in range(limit):
        if have >= n:
            break
        s = e % len(comps)
        run = _run_episode(comps[s], spec, seed, e, noise, allow_sliding, episodes)
        idx = _selected_steps(run, keep, include_collided)[: n - have]
        if idx.size == 0:
            continue
        _append_pairs(parts, run, idx, s, e)
        have += idx.size
    if have < n:
        raise VOPairsError(f"only {have} of {n} {key!r} pairs after {limit} episodes; the scenes may be too small "
                           f"(raise max_episodes or add scenes)")

    # 3. One table.
    return _pair_table(parts)


def split_by_scene(num_scenes: int, *, val_fraction: float = 0.2, seed: int = 0) -> tuple[list[int], list[int]]:
    """Split scene indices into disjoint train and val houses.

    ``round(val_fraction * num_scenes)`` scenes (at least 1 and at most ``num_scenes - 1``, when
    ``num_scenes >= 2`` and ``val_fraction > 0``) are drawn without replacement with
    ``default_rng(seed)``; both lists are sorted. Build the train and val datasets from
    ``[scenes[i] for i in train]`` and ``[scenes[i] for i in val]``.

    Raises:
        VOPairsError: ``num_scenes < 1`` or ``val_fraction`` outside ``[0, 1)``; a positive
            ``val_fraction`` with a single scene.
    """
    n = _positive_int(num_scenes, "num_scenes")
    try:
        f = float(val_fraction)
    except (TypeError, ValueError):
        raise VOPairsError(f"val_fraction must be a number in [0, 1). Got {val_fraction!r}") from None
    if not 0.0 <= f < 1.0:
        raise VOPairsError(f"val_fraction must lie in [0, 1). Got {val_fraction!r}")
    if f == 0.0:
        return list(range(n)), []
    if n < 2:
        raise VOPairsError("a train/val split by scene needs at least 2 scenes. Got 1")
    k = min(max(int(round(f * n)), 1), n - 1)
    val = sorted(int(i) for i in np.random.default_rng(_seed(seed)).choice(n, size=k, replace=False))
    train = [i for i in range(n) if i not in set(val)]
    return train, val


# --------------------------------------------------------------------------------------------
# Samples
# --------------------------------------------------------------------------------------------


def pair_input(rgb_t: np.ndarray, depth_t: np.ndarray, rgb_tp1: np.ndarray, depth_tp1: np.ndarray) -> np.ndarray:
    """The VO input of one pair: ``(8, H, W)`` float32.

    Args:
        rgb_t, rgb_tp1: ``(H, W, 3)`` uint8.
        depth_t, depth_tp1: ``(H, W)`` float32 metres, 0 (or non-finite) = invalid.

    Returns:
        ``[rgb_t / 255, clip(depth_t / 10, 0, 1), rgb_tp1 / 255, clip(depth_tp1 / 10, 0, 1)]``
        stacked on the channel axis, values in [0, 1], non-finite depth -> 0; bit-identical to
        :func:`pair_inputs` and to :func:`posenoise.vo.model.make_input` of the same frames (tests
        check it).
    """
    return pair_inputs(rgb_t[None], depth_t[None], rgb_tp1[None], depth_tp1[None])[0]


def pair_inputs(rgb_t: np.ndarray, depth_t: np.ndarray, rgb_tp1: np.ndarray, depth_tp1: np.ndarray) -> np.ndarray:
    """:func:`pair_input` of a batch: ``(B, H, W, 3)`` uint8 and ``(B, H, W)`` depth -> ``(B, 8, H, W)`` float32."""
    b, h, w = depth_t.shape
    x = np.empty((b, 8, h, w), dtype=np.float32)
    for base, rgb, depth in ((0, rgb_t, depth_t), (4, rgb_tp1, depth_tp1)):
        np.multiply(np.moveaxis(rgb, -1, 1), np.float32(1.0 / 255.0), out=x[:, base:base + 3], casting="unsafe")
        d = x[:, base + 3]
        np.multiply(depth, np.float32(1.0 / DEPTH_NORM_M), out=d, casting="unsafe")
        np.nan_to_num(d, copy=False, nan=0.0, posinf=0.0, neginf=0.0)
        np.clip(d, 0.0, 1.0, out=d)
    return x


class VOPairDataset(Dataset):
    """VO observation pairs of one action type, rendered on the fly (see the module docstring).

    Item ``i``: ``(x, target, action)`` with ``x (8, H, W)`` float32 (layout in :func:`pair_input`),
    ``target (3,)`` float32 ``delta_t_tp1`` ``(dx_m, dz_m, dyaw_rad)`` and ``action`` int.

    Args:
        scenes: the houses (different lists for train and val: :func:`split_by_scene`).
        action: ``"forward"``, ``"left"``, ``"right"`` or ``"all"``.
        spec: ``"emqa"`` or ``"pointnav"`` (or an ActionSpec).
        num_pairs: dataset length (e.g. ``vo.train_pairs_per_action``).
        image_hw: ``(H, W)`` pixels.
        seed: non-negative integer; same seed -> same pairs and bytes.
        noise: actuation noise (e.g. ``LoCoBotNoise``) or None (noiseless motion).
        hfov_deg: horizontal field of view, degrees.
        grids: precomputed navigable grids, one per scene (default ``build_navgrid`` with
            ``agent_radius_m``; about 0.5 s per house).
        agent_radius_m: agent radius of the default grids, metres.
        camera_height_m: camera height above the floor, metres.
        texture_seed: the renderer's texture seed (another seed: other procedural textures).
        include_collided, allow_sliding, episodes: see :func:`generate_pairs`.
        rgb_noise, depth_noise: optional sensor-noise models for the renderer
            (:mod:`posenoise.noise.sensors`), drawn per sample from ``SeedSequence([seed, i, 1])``
            (two children: frame t, frame t+1).
        render_threads: ``cast_rays`` threads; None = all cores in the main process, 1 in a
            DataLoader worker.
        cache_frames: keep every rendered frame in this process's memory, keyed by (scene, pose),
            so later epochs (and pairs that share a frame: consecutive pairs of an episode) do not
            render again. Costs ``H * W * 7`` bytes per distinct frame per process (about 28 kB at
            64x64). With sensor noise the cache keeps the clean frames, draws the noise on top
            (:meth:`Renderer.add_noise`) and also keeps each pair's two noisy frames, keyed by the
            pair's index (another ``H * W * 14`` bytes per pair): a pair's noise is drawn from its
            own index, so every epoch reads the same bytes as rendering each time, and the noise
            models run once per pair instead of once per pair and epoch (at the quick profile's
            64x64 with the challenge noise, an epoch of 1500 forward pairs took 15-16.5 s before
            this cache and 9.6-10.8 s with it, on 2 cores).

    Renderers are built lazily, one per scene per process, and dropped when the dataset is pickled
    (Open3D scenes cannot be pickled; a forked worker builds its own).

    Raises:
        VOPairsError: bad arguments (see :func:`generate_pairs`).
    """

    def __init__(
        self,
        scenes: Sequence[Scene],
        *,
        action: str,
        spec: str | ActionSpec,
        num_pairs: int,
        image_hw: tuple[int, int],
        seed: int,
        noise=None,
        hfov_deg: float = 90.0,
        grids: Sequence[NavGrid] | None = None,
        agent_radius_m: float = 0.1,
        camera_height_m: float = CAMERA_HEIGHT_M,
        texture_seed: int = 0,
        include_collided: bool = True,
        allow_sliding: bool = False,
        episodes: str = "follow",
        rgb_noise: NoiseModel | None = None,
        depth_noise: NoiseModel | None = None,
        render_threads: int | None = None,
        cache_frames: bool = False,
    ) -> None:
        scenes = list(scenes) if not isinstance(scenes, Scene) else [scenes]
        if not scenes or not all(isinstance(s, Scene) for s in scenes):
            raise VOPairsError("scenes must be a non-empty sequence of posenoise Scene objects")
        self.action = parse_vo_action(action)
        self.spec = _spec(spec)
        self.num_pairs = _positive_int(num_pairs, "num_pairs")
        self.image_hw = _image_hw(image_hw)
        self.seed = _seed(seed)
        _check_noise(noise)
        try:
            self.camera = Camera(self.image_hw[1], self.image_hw[0], hfov_deg)
        except PosenoiseError as exc:
            raise VOPairsError(str(exc)) from None
        if render_threads is not None and (isinstance(render_threads, bool) or not isinstance(render_threads, int)
                                           or render_threads < 0):
            raise VOPairsError(f"render_threads must be None or an integer >= 0. Got {render_threads!r}")
        if grids is None:
            grids = [build_navgrid(s, agent_radius_m=agent_radius_m) for s in scenes]
        else:
            grids = list(grids)
            if len(grids) != len(scenes):
                raise VOPairsError(f"grids must give one NavGrid per scene: {len(grids)} grids for "
                                   f"{len(scenes)} scenes")
        self.scenes = scenes
        self.noise = noise
        self.camera_height_m = float(camera_height_m)
        self.texture_seed = int(texture_seed)
        self.rgb_noise, self.depth_noise = rgb_noise, depth_noise
        self.render_threads = render_threads
        self.pairs = generate_pairs(grids, action=self.action, spec=self.spec, num_pairs=self.num_pairs,
                                    seed=self.seed, noise=noise, include_collided=include_collided,
                                    allow_sliding=allow_sliding, episodes=episodes)
        self.cache_frames = bool(cache_frames)
        self._frames: dict[tuple[int, bytes], tuple[np.ndarray, np.ndarray]] = {}
        self._noisy: dict[int, tuple[np.ndarray, ...]] = {}  # pair index -> its noisy frames (cache_frames)
        self._renderers: dict[int, Renderer] = {}
        self._pid = os.getpid()

    # ---- pickling: no Open3D scenes or open files travel to workers --------------------------

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_renderers"] = {}
        state["_frames"] = {}
        state["_noisy"] = {}
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._pid = os.getpid()

    def __len__(self) -> int:
        return self.num_pairs

    def renderer(self, scene: int) -> Renderer:
        """This process's renderer of scene ``scene`` (built on first use)."""
        if self._pid != os.getpid():  # a forked worker: never use the parent's Open3D objects
            self._renderers, self._frames, self._noisy, self._pid = {}, {}, {}, os.getpid()
        r = self._renderers.get(scene)
        if r is None:
            threads = self.render_threads
            if threads is None:
                threads = 1 if torch.utils.data.get_worker_info() is not None else 0
            r = Renderer(self.scenes[scene], self.camera, camera_height_m=self.camera_height_m,
                         texture_seed=self.texture_seed, rgb_noise=self.rgb_noise, depth_noise=self.depth_noise,
                         nthreads=threads)
            self._renderers[scene] = r
        return r

    def frames(self, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(rgb_t, depth_t, rgb_tp1, depth_tp1)`` of pair ``index``, rendered (sensor noise included)."""
        i = self._index(index)
        scene = int(self.pairs.scene[i])
        r = self.renderer(scene)
        noisy = self.rgb_noise is not None or self.depth_noise is not None
        if noisy and self.cache_frames and i in self._noisy:
            return self._noisy[i]
        if not noisy:
            rng_t = rng_tp1 = None
        else:
            rng_t, rng_tp1 = (np.random.default_rng(c) for c in np.random.SeedSequence([self.seed, i, 1]).spawn(2))
        out = (*self._frame(r, scene, self.pairs.pose_t[i], rng_t), *self._frame(r, scene, self.pairs.pose_tp1[i], rng_tp1))
        if noisy and self.cache_frames:
            self._noisy[i] = out
        return out

    def render_pair(self, index: int) -> np.ndarray:
        """``x (8, H, W)`` float32 of pair ``index``, rendered (see :func:`pair_input`)."""
        return pair_input(*self.frames(index))

    def _frame(self, r: Renderer, scene: int, pose: np.ndarray,
               rng: np.random.Generator | None) -> tuple[np.ndarray, np.ndarray]:
        """``(rgb (H, W, 3) uint8, depth (H, W) float32 m)`` at ``pose``, from the frame cache if enabled."""
        if not self.cache_frames:
            obs = r.render(pose, rng=rng)
            return obs.rgb, obs.depth
        key = (scene, pose.tobytes())
        hit = self._frames.get(key)
        if hit is None:
            obs = r.render(pose)
            hit = self._frames[key] = (obs.rgb, obs.depth)
        return hit if rng is None else r.add_noise(hit[0], hit[1], rng)

    def _render_missing(self, idx: Sequence[int]) -> None:
        """Put the frames of pairs ``idx`` that the frame cache lacks into it, each scene's in one
        :meth:`~posenoise.datasets.render.Renderer.render_many` (batched ray casting; the bytes of
        frame-by-frame rendering)."""
        todo: dict[int, dict[bytes, np.ndarray]] = {}
        for i in idx:
            scene = int(self.pairs.scene[i])
            for pose in (self.pairs.pose_t[i], self.pairs.pose_tp1[i]):
                if (scene, pose.tobytes()) not in self._frames:
                    todo.setdefault(scene, {})[pose.tobytes()] = pose
        for scene, poses in todo.items():
            f = self.renderer(scene).render_many(np.stack(list(poses.values())))
            for k, key in enumerate(poses):
                self._frames[(scene, key)] = (f.rgb[k], f.depth[k])

    def _index(self, index) -> int:
        n = self.num_pairs
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or not -n <= index < n:
            raise IndexError(f"index {index!r} out of range for {self.num_pairs} pairs")
        return int(index) % self.num_pairs

    def batch(self, indices: Sequence[int] | np.ndarray) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Items ``indices`` stacked: ``x (B, 8, H, W)``, ``target (B, 3)``, ``action (B,)`` int64.

        The same bytes as stacking ``self[i]``; the input conversion runs once on the whole batch
        (with the frame cache, later epochs cost a dictionary lookup and a copy per frame).
        """
        idx = [self._index(i) for i in np.asarray(indices).reshape(-1).tolist()]
        if self.cache_frames:
            self._render_missing(idx)
        frames = [self.frames(i) for i in idx]
        x = pair_inputs(*(np.stack([f[k] for f in frames]) for k in range(4)))
        rows = np.asarray(idx, dtype=np.int64)
        return (torch.from_numpy(x), torch.from_numpy(self.pairs.delta[rows].astype(np.float32)),
                torch.from_numpy(self.pairs.action[rows].astype(np.int64)))

    def __getitem__(self, index: int) -> tuple[torch.Tensor, torch.Tensor, int]:
        i = self._index(index)
        x = self.render_pair(i)
        target = torch.from_numpy(self.pairs.delta[i].astype(np.float32))
        return torch.from_numpy(x), target, int(self.pairs.action[i])

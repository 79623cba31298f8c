"""Discrete actions of the embodied agent, their motion (with optional actuation noise) and collisions.

Convention (Habitat frame, see :mod:`posenoise.geometry`): SE(2) pose ``(x, z, yaw)``; at yaw 0 the
agent looks along -z; ``turn_left`` increases yaw. The heading direction at ``yaw`` is
``(-sin yaw, -cos yaw)`` in ``(x, z)``, the agent's right axis ``(cos yaw, -sin yaw)``.

Motion model (habitat-sim's PyRobot noisy actions): an action commands
``(along_m, perp_m, rot_rad)``: ``move_forward`` ``(forward_m, 0, 0)``, ``turn_left``
``(0, 0, +turn_rad)``, ``turn_right`` ``(0, 0, -turn_rad)``, ``stop`` nothing. An
:class:`ActuationNoise` adds ``(d_along_m, d_perp_m, d_rot_rad)``; the agent translates along its
heading by ``along + d_along`` and along its right axis by ``perp + d_perp``, then rotates by
``rot + d_rot``: the local delta ``(perp + d_perp, -(along + d_along), rot + d_rot)`` composed onto the
pose. The translation is collision-checked against a :class:`~posenoise.datasets.navigation.NavGrid`;
the rotation always happens.

Action ids are Habitat's: STOP = 0, MOVE_FORWARD = 1, TURN_LEFT = 2, TURN_RIGHT = 3.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum
from typing import Protocol, runtime_checkable

import numpy as np

from posenoise.datasets._navigation_kernels import navigable_point, step_motion
from posenoise.datasets.navigation import GoalPlanner, NavGrid
from posenoise.errors import PosenoiseError
from posenoise.geometry import wrap_angle

__all__ = [
    "AgentError",
    "ActionSpec",
    "ACTION_SPECS",
    "get_spec",
    "Action",
    "ACTION_NAMES",
    "ActuationNoise",
    "commanded_motion",
    "StepResult",
    "step_pose",
    "Agent",
    "PathFollowResult",
    "follow_path",
    "turn_in_place",
]


class AgentError(PosenoiseError):
    """An impossible agent request: unknown action or spec, a pose that is not navigable."""


# --------------------------------------------------------------------------------------------
# Action specs and ids
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ActionSpec:
    """Step sizes of the discrete actions.

    Attributes:
        name: ``"emqa"`` or ``"pointnav"`` (or a custom name).
        forward_m: ``move_forward`` distance, metres (> 0).
        turn_deg: ``turn_left`` / ``turn_right`` angle, degrees (> 0).
    """

    name: str
    forward_m: float
    turn_deg: float

    def __post_init__(self) -> None:
        for field_name in ("forward_m", "turn_deg"):
            value = getattr(self, field_name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise AgentError(f"ActionSpec.{field_name} must be a positive number. Got {value!r}")

    @property
    def turn_rad(self) -> float:
        """The turn angle in radians."""
        return math.radians(self.turn_deg)


# The one place for these facts (EMQA's and SMNet's tours, PointNav-VO's actions).
ACTION_SPECS: dict[str, ActionSpec] = {
    "emqa": ActionSpec("emqa", 0.10, 9.0),
    "pointnav": ActionSpec("pointnav", 0.25, 30.0),
}


def get_spec(name: str | ActionSpec) -> ActionSpec:
    """The :class:`ActionSpec` called ``name`` (an :class:`ActionSpec` is returned as is)."""
    if isinstance(name, ActionSpec):
        return name
    try:
        return ACTION_SPECS[name]
    except (KeyError, TypeError):
        raise AgentError(f"unknown action spec {name!r}; expected emqa or pointnav") from None


class Action(IntEnum):
    """Habitat's discrete action ids; :attr:`label` is Habitat's action name."""

    STOP = 0
    MOVE_FORWARD = 1
    TURN_LEFT = 2
    TURN_RIGHT = 3

    @property
    def label(self) -> str:
        """``"stop"``, ``"move_forward"``, ``"turn_left"`` or ``"turn_right"``."""
        return ACTION_NAMES[int(self)]

    @classmethod
    def parse(cls, value: "int | str | Action") -> "Action":
        """An action from its id (0-3) or its name (``"move_forward"``...)."""
        if isinstance(value, str):
            key = value.strip().lower()
            if key in ACTION_NAMES:
                return cls(ACTION_NAMES.index(key))
            raise AgentError(f"unknown action {value!r}; expected one of {', '.join(ACTION_NAMES)}")
        try:
            return cls(int(value))
        except (ValueError, TypeError):
            raise AgentError(
                f"unknown action {value!r}; expected an id 0-3 or a name ({', '.join(ACTION_NAMES)})"
            ) from None


ACTION_NAMES = ("stop", "move_forward", "turn_left", "turn_right")  # indexed by action id


# --------------------------------------------------------------------------------------------
# Motion and noise
# --------------------------------------------------------------------------------------------


@runtime_checkable
class ActuationNoise(Protocol):
    """A sampler of actuation noise (LoCoBot's truncated Gaussians live in ``posenoise.noise``).

    ``sample(action, spec, rng)`` returns ``(3,)`` float ``(d_along_m, d_perp_m, d_rot_rad)``, added to
    the commanded ``(along_m, perp_m, rot_rad)`` of the action (see :func:`commanded_motion`). It
    is not called for ``stop``.
    """

    def sample(self, action: int, spec: ActionSpec, rng: np.random.Generator) -> np.ndarray: ...


def commanded_motion(action: int | Action, spec: ActionSpec) -> np.ndarray:
    """The noiseless ``(along_m, perp_m, rot_rad)`` of an action: ``(3,)`` float64."""
    a = Action.parse(action)
    if a == Action.MOVE_FORWARD:
        return np.array([spec.forward_m, 0.0, 0.0])
    if a == Action.TURN_LEFT:
        return np.array([0.0, 0.0, spec.turn_rad])
    if a == Action.TURN_RIGHT:
        return np.array([0.0, 0.0, -spec.turn_rad])
    return np.zeros(3)


@dataclass(frozen=True, eq=False)
class StepResult:
    """The outcome of one action.

    Attributes:
        pose: ``(3,)`` float64 ``(x, z, yaw)`` after the action, yaw wrapped to ``[-pi, pi)``.
        collided: True when the translation was cut short by an obstacle (also when it slid).
    """

    pose: np.ndarray
    collided: bool


def _as_pose(pose: np.ndarray, name: str = "pose") -> np.ndarray:
    p = np.asarray(pose, dtype=np.float64)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise AgentError(f"{name} must be one finite SE(2) pose of shape (3,) as (x, z, yaw). Got {p.shape}")
    return p


def step_pose(
    grid: NavGrid,
    pose: np.ndarray,
    action: int | Action,
    spec: ActionSpec,
    *,
    noise: ActuationNoise | None = None,
    rng: np.random.Generator | None = None,
    allow_sliding: bool = False,
) -> StepResult:
    """Apply one action to a pose: a pure function (the noise protocols step from arbitrary poses).

    The target is ``compose(pose, (perp + d_perp, -(along + d_along), rot + d_rot))`` (module
    docstring). Collisions: the straight segment from the start to the target position must lie
    in free cells (an exact traversal of every cell it enters, finer than any sub-step). If it
    does not, the agent stops just before the first blocked cell (``collided = True``). With
    ``allow_sliding`` it then tries to cover the remaining displacement along each world axis
    separately and keeps whichever goes farther (again stopping at obstacles): against an
    axis-aligned wall that is the projection of the motion onto the wall, an approximation of
    the sliding of Habitat's navmesh ``try_step``. The rotation is always applied; the yaw is
    wrapped. A noiseless, unobstructed ``move_forward`` moves exactly ``forward_m``; a turn
    changes the yaw by exactly ``turn_rad`` (wrapped). ``stop`` returns the pose unchanged.

    Args:
        grid: the navigable grid.
        pose: ``(3,)`` start ``(x, z, yaw)``; its position must be navigable.
        action: an :class:`Action` or its id.
        spec: step sizes.
        noise: actuation noise sampler, or None for noiseless motion.
        rng: the generator the noise draws from (required with ``noise``).
        allow_sliding: slide along obstacles instead of stopping.

    Raises:
        AgentError: bad pose or action, a start that is not navigable, noise without an rng, a
            noise sample that is not 3 finite numbers.
    """
    p = _as_pose(pose)
    act = Action.parse(action)
    if act == Action.STOP:
        return StepResult(p.copy(), False)
    free, x_min, z_min, cell = grid.free, float(grid.x_min), float(grid.z_min), float(grid.cell_size_m)
    if not navigable_point(free, x_min, z_min, cell, p[0], p[1]):
        raise AgentError(f"the start position ({p[0]:.3f}, {p[1]:.3f}) is not navigable")
    motion = commanded_motion(act, spec)
    if noise is not None:
        if rng is None:
            raise AgentError("actuation noise needs a numpy Generator: pass rng=np.random.default_rng(seed)")
        d = np.asarray(noise.sample(int(act), spec, rng), dtype=np.float64)
        if d.shape != (3,) or not np.all(np.isfinite(d)):
            raise AgentError(f"a noise sample must be 3 finite numbers (d_along_m, d_perp_m, d_rot_rad). Got {d!r}")
        motion = motion + d
    along, perp, rot = (float(v) for v in motion)
    # one compiled call: the target compose(p, (perp, -along, rot)), its segment, the slide
    x, z, yaw, collided = step_motion(free, x_min, z_min, cell, p[0], p[1], p[2], along, perp, rot, allow_sliding)
    return StepResult(np.array([x, z, yaw]), bool(collided))


class Agent:
    """A stateful wrapper of :func:`step_pose`: holds the grid, the spec and the current pose.

    Raises:
        AgentError: a start pose that is not navigable.
    """

    def __init__(self, grid: NavGrid, spec: ActionSpec | str, pose: np.ndarray, *, allow_sliding: bool = False) -> None:
        self.grid = grid
        self.spec = get_spec(spec)
        self.allow_sliding = allow_sliding
        p = _as_pose(pose)
        if not bool(grid.is_navigable(p[:2])):
            raise AgentError(f"the start position ({p[0]:.3f}, {p[1]:.3f}) is not navigable")
        self.pose = np.array([p[0], p[1], float(wrap_angle(p[2]))])

    def step(self, action: int | Action, *, noise: ActuationNoise | None = None,
             rng: np.random.Generator | None = None) -> StepResult:
        """Apply ``action`` (see :func:`step_pose`) and move the agent to the resulting pose."""
        result = step_pose(self.grid, self.pose, action, self.spec, noise=noise, rng=rng,
                           allow_sliding=self.allow_sliding)
        self.pose = result.pose.copy()
        return result


# --------------------------------------------------------------------------------------------
# Path following and looking around
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class PathFollowResult:
    """A followed path.

    Attributes:
        actions: ``(T,)`` int64 action ids (no trailing ``stop``).
        poses: ``(T + 1, 3)`` float64 poses, the start first.
        collisions: ``(T,)`` bool, whether each action collided.
        reached: whether the last pose is within the goal radius of the goal (and sees it).
    """

    actions: np.ndarray
    poses: np.ndarray
    collisions: np.ndarray
    reached: bool


def _yaw_towards(xz: np.ndarray, target: np.ndarray) -> float:
    """The yaw whose heading ``(-sin, -cos)`` points from ``xz`` to ``target``."""
    d = target - xz
    return math.atan2(-d[0], -d[1])


def _lookahead(
    grid: NavGrid, xz: np.ndarray, path: np.ndarray, min_dist_m: float
) -> tuple[np.ndarray | None, int]:
    """The farthest waypoint of ``path`` (after its first) in line of sight from ``xz`` and its index
    among ``path[1:]``; ``(None, -1)`` when none is visible or the farthest visible one is closer
    than ``min_dist_m`` and is not the last (the agent stands on a waypoint it cannot see past,
    e.g. the centre of its own cell by a corner)."""
    later = path[1:]
    if later.shape[0] == 0:
        return None, -1
    clear = grid.line_of_sight(np.broadcast_to(xz, later.shape), later)
    if not clear.any():
        return None, -1
    j = int(np.flatnonzero(clear)[-1])
    if j < later.shape[0] - 1 and float(np.hypot(*(later[j] - xz))) < min_dist_m:
        return None, -1
    return later[j], j


def _detour(grid: NavGrid, planner: GoalPlanner, pose: np.ndarray, spec: ActionSpec,
            allow_sliding: bool, *, max_states: int = 20000) -> list[Action]:
    """The shortest action sequence (noiseless) that ends in a cell with a lower distance field.

    Used when the step towards the look-ahead waypoint would collide, when the agent stands on a
    waypoint it cannot see past, or when it has made no progress for a while: a breadth-first
    search over (forward, left, right) from ``pose`` with the noiseless motion model, states
    merged by (cell, yaw). Falls back to one turn left when the search finds nothing.
    """
    here = float(planner.distance_at(pose[:2]))
    depth_max = 2 * int(math.ceil(math.pi / spec.turn_rad)) + 6
    seen = set()

    def key(p: np.ndarray) -> tuple[int, int, int]:
        rc = grid.world_to_cell(p[:2])
        return int(rc[0]), int(rc[1]), int(round(float(wrap_angle(p[2])) * 1e6))

    frontier: list[tuple[np.ndarray, list[Action]]] = [(pose, [])]
    seen.add(key(pose))
    for _ in range(depth_max):
        nxt: list[tuple[np.ndarray, list[Action]]] = []
        for p, seq in frontier:
            for act in (Action.MOVE_FORWARD, Action.TURN_LEFT, Action.TURN_RIGHT):
                q = step_pose(grid, p, act, spec, allow_sliding=allow_sliding).pose
                if act == Action.MOVE_FORWARD:
                    if float(np.hypot(*(q[:2] - p[:2]))) < 1e-9:
                        continue
                    if float(planner.distance_at(q[:2])) < here - 1e-9:
                        return seq + [act]
                k = key(q)
                if k in seen:
                    continue
                seen.add(k)
                nxt.append((q, seq + [act]))
                if len(seen) > max_states:
                    return [Action.TURN_LEFT]
        frontier = nxt
        if not frontier:
            break
    return [Action.TURN_LEFT]


def _follow_args(grid: NavGrid, start_pose: np.ndarray, goal_xz: np.ndarray, spec: ActionSpec | str,
                 goal_radius_m: float | None, max_steps: int) -> tuple[ActionSpec, np.ndarray, np.ndarray, float]:
    """The checked arguments of :func:`follow_path`: ``(spec, start pose (3,) with the yaw wrapped,
    goal (2,) float64, goal radius m)``.

    Raises:
        AgentError: see :func:`follow_path`.
    """
    spec = get_spec(spec)
    pose = _as_pose(start_pose, "start_pose")
    pose = np.array([pose[0], pose[1], float(wrap_angle(pose[2]))])
    goal = np.asarray(goal_xz, dtype=np.float64)
    if goal.shape != (2,) or not np.all(np.isfinite(goal)):
        raise AgentError(f"goal_xz must be one finite point of shape (2,). Got {goal.shape}")
    radius = spec.forward_m if goal_radius_m is None else float(goal_radius_m)
    if not radius > 0:
        raise AgentError(f"goal_radius_m must be > 0. Got {goal_radius_m!r}")
    if int(max_steps) != max_steps or max_steps < 0:
        raise AgentError(f"max_steps must be a non-negative integer. Got {max_steps!r}")
    for name, xz in (("start", pose[:2]), ("goal", goal)):
        if not bool(grid.is_navigable(xz)):
            raise AgentError(f"the {name} position ({xz[0]:.3f}, {xz[1]:.3f}) is not navigable")
    return spec, pose, goal, radius


def _at_goal(grid: NavGrid, xz: np.ndarray, goal: np.ndarray, radius: float) -> bool:
    """Whether ``xz`` (2,) lies within ``radius`` metres of ``goal`` (2,) and sees it."""
    return bool(np.hypot(*(xz - goal)) <= radius and grid.line_of_sight(xz, goal))


class _Follower:
    """The state of :func:`follow_path` between actions, and its rules (steps 2-5 of its docstring).

    Attributes:
        pose: ``(3,)`` current ``(x, z, yaw)``.
        path: ``(P, 2)`` waypoints of the current shortest path to the goal.
        fresh: whether ``path`` was planned from the current position.
        queue: detour actions still to execute.
        best_d, since_best: the best distance-field value so far (metres) and the actions since.
    """

    def __init__(self, grid: NavGrid, planner: GoalPlanner, spec: ActionSpec, pose: np.ndarray,
                 allow_sliding: bool) -> None:
        self.grid, self.planner, self.spec, self.allow_sliding = grid, planner, spec, allow_sliding
        self.half_turn = 0.5 * spec.turn_rad + 1e-9
        self.near = 0.5 * spec.forward_m
        # Watchdog: no new best distance-field value for this many actions -> descend the field.
        self.patience = 2 * int(math.ceil(math.pi / spec.turn_rad)) + 8
        self.pose = pose
        self.best_d, self.since_best = float(planner.distance_at(pose[:2])), 0
        self.path, self.fresh = planner.path_from(pose[:2]), True  # fresh: planned from the current position
        self.queue: list[Action] = []

    def choose(self) -> Action:
        """The next action: a queued detour action, else towards the look-ahead waypoint, else a new detour."""
        if self.queue:
            return self.queue.pop(0)
        pose = self.pose
        stuck = self.since_best > self.patience
        target, j = (None, -1) if stuck else _lookahead(self.grid, pose[:2], self.path, self.near)
        # Recompute when lost, or when a path planned from an earlier pose offers only its first
        # waypoint (which may lie behind the agent by now).
        stale = target is None or (j == 0 and self.path.shape[0] > 2 and not self.fresh)
        if stale and self.since_best <= self.patience:
            self.path, self.fresh = self.planner.path_from(pose[:2]), True
            target, j = _lookahead(self.grid, pose[:2], self.path, self.near)
        if target is None:  # on a waypoint it cannot see past, or stuck: descend the field
            return self._detour_action()
        return self._towards(target)

    def _towards(self, target: np.ndarray) -> Action:
        """Turn towards ``target`` (2,) when the heading error exceeds half a turn, else move forward
        unless a noiseless forward step would collide (then a detour)."""
        err = float(wrap_angle(_yaw_towards(self.pose[:2], target) - self.pose[2]))
        if abs(err) > self.half_turn:
            return Action.TURN_LEFT if err > 0 else Action.TURN_RIGHT
        if not step_pose(self.grid, self.pose, Action.MOVE_FORWARD, self.spec,
                         allow_sliding=self.allow_sliding).collided:
            return Action.MOVE_FORWARD
        return self._detour_action()

    def _detour_action(self) -> Action:
        """Queue a new :func:`_detour` from the current pose and return its first action."""
        self.queue = _detour(self.grid, self.planner, self.pose, self.spec, self.allow_sliding)
        return self.queue.pop(0)

    def update(self, action: Action, result: StepResult, noiseless: bool) -> None:
        """Move to ``result.pose``; after a collision drop the queue and re-plan; track the best distance."""
        self.fresh = self.fresh and action != Action.MOVE_FORWARD and not result.collided and noiseless
        self.pose = result.pose
        if result.collided:
            self.queue = []
            self.path, self.fresh = self.planner.path_from(self.pose[:2]), True
        d = float(self.planner.distance_at(self.pose[:2]))
        if d < self.best_d - 1e-9:
            self.best_d, self.since_best = d, 0
        else:
            self.since_best += 1


def follow_path(
    grid: NavGrid,
    start_pose: np.ndarray,
    goal_xz: np.ndarray,
    spec: ActionSpec | str,
    *,
    goal_radius_m: float | None = None,
    max_steps: int = 2000,
    noise: ActuationNoise | None = None,
    rng: np.random.Generator | None = None,
    allow_sliding: bool = False,
) -> PathFollowResult:
    """Greedy geodesic path follower (in the manner of habitat's ``ShortestPathFollower``).

    Algorithm, per step:
        1. stop when the goal is within ``goal_radius_m`` and in line of sight;
        2. the target is the farthest waypoint of the current shortest path (string-pulled, see
           :meth:`NavGrid.shortest_path`) in line of sight from the agent (the look-ahead). The
           path is recomputed from the current position when no waypoint is visible (off track),
           or when a path planned at an earlier position shows only its first waypoint;
        3. heading error to the target above half the turn angle -> turn towards it (Habitat's
           rule); otherwise move forward, unless a noiseless forward step would collide;
        4. fallback (that collision, a target closer than half a step that hides the rest of the
           path, or no new best distance-to-goal for ``2 * ceil(pi / turn) + 8`` actions): a
           breadth-first search over the noiseless actions for the shortest sequence ending in a
           cell of lower goal distance (``_detour``), executed as a whole unless it collides;
        5. after a collision, recompute the path.
    The paths and the distance field come from one ``MCP_Geometric`` search from the goal
    (:class:`GoalPlanner`). The loop ends at the goal or after ``max_steps`` actions; the
    follower plans without noise and the noise (if any) perturbs each executed action.

    Args:
        grid: the navigable grid.
        start_pose: ``(3,)`` start ``(x, z, yaw)``, navigable.
        goal_xz: ``(2,)`` goal position, navigable.
        spec: step sizes (an :class:`ActionSpec` or its name).
        goal_radius_m: success radius, metres; default ``spec.forward_m``.
        max_steps: the most actions to take.
        noise: actuation noise applied to every action (the follower plans noiselessly).
        rng: generator for the noise.
        allow_sliding: see :func:`step_pose`.

    Returns:
        :class:`PathFollowResult`; an unreachable goal gives zero actions and ``reached=False``.

    Raises:
        AgentError: a start or goal that is not navigable, a non-positive radius or max_steps.
    """
    spec, pose, goal, radius = _follow_args(grid, start_pose, goal_xz, spec, goal_radius_m, max_steps)
    planner = GoalPlanner(grid, goal)
    actions: list[int] = []
    poses = [pose.copy()]
    collisions: list[bool] = []
    if not planner.reachable_from(pose[:2]):
        return _result(actions, poses, collisions, False)
    follower = _Follower(grid, planner, spec, pose, allow_sliding)
    reached = _at_goal(grid, pose[:2], goal, radius)
    while not reached and len(actions) < max_steps:
        # 1. decide (noiselessly), 2. execute (with the noise), 3. update the plan and the watchdog.
        action = follower.choose()
        result = step_pose(grid, follower.pose, action, spec, noise=noise, rng=rng, allow_sliding=allow_sliding)
        follower.update(action, result, noise is None)
        actions.append(int(action))
        poses.append(follower.pose.copy())
        collisions.append(result.collided)
        reached = _at_goal(grid, follower.pose[:2], goal, radius)
    return _result(actions, poses, collisions, reached)


def _result(actions: list[int], poses: list[np.ndarray], collisions: list[bool], reached: bool) -> PathFollowResult:
    return PathFollowResult(
        np.asarray(actions, dtype=np.int64).reshape(-1),
        np.stack(poses).astype(np.float64),
        np.asarray(collisions, dtype=bool).reshape(-1),
        bool(reached),
    )


def turn_in_place(spec: ActionSpec | str, degrees: float = 360.0) -> np.ndarray:
    """Actions that turn the agent in place by ``degrees`` (> 0 left, < 0 right): ``(n,)`` int64.

    ``n = round(|degrees| / turn_deg)``: 360 degrees is 40 turns of 9 degrees (emqa) or 12 of 30
    (pointnav).

    Raises:
        AgentError: ``degrees`` that is not a whole number of turns (to 1e-6 degrees).
    """
    spec = get_spec(spec)
    turns = abs(float(degrees)) / spec.turn_deg
    n = int(round(turns))
    if abs(turns - n) > 1e-6:
        raise AgentError(
            f"{degrees} degrees is not a whole number of {spec.turn_deg}-degree turns ({turns:.3f}); "
            f"use a multiple of {spec.turn_deg}"
        )
    action = Action.TURN_LEFT if degrees >= 0 else Action.TURN_RIGHT
    return np.full(n, int(action), dtype=np.int64)

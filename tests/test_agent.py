"""Tests of the discrete actions: exact motion, collisions, sliding, the noise hook, the follower."""

from __future__ import annotations

import math

import numpy as np
import pytest

from posenoise.datasets.agent import (
    ACTION_NAMES,
    ACTION_SPECS,
    Action,
    ActionSpec,
    ActuationNoise,
    Agent,
    AgentError,
    commanded_motion,
    follow_path,
    get_spec,
    step_pose,
    turn_in_place,
)
from posenoise.datasets.navigation import NavGrid, build_navgrid
from posenoise.datasets.scenes import Material, Scene, box_mesh, merge_meshes
from posenoise.errors import PosenoiseError
from posenoise.geometry import between, compose, wrap_angle

H = 2.5
SPECS = list(ACTION_SPECS.values())


def make_scene(boxes: list) -> Scene:
    v, t = merge_meshes([box_mesh(lo, hi) for lo, hi in boxes])
    f = t.shape[0]
    return Scene(v, t, np.zeros(f), np.zeros(f), np.zeros(f), materials=(Material("m", (0.5, 0.5, 0.5)),))


def house_boxes() -> list:
    """A 6 x 4 m floor, outer walls (inner faces at 0.1 m), a wall at x in [3.0, 3.1] with a door
    z in [1.5, 2.5] under a 2.0 m lintel, a pillar in the left room and a table in the right one."""
    return [
        ((0, -0.1, 0), (6, 0, 4)),
        ((0, 0, 0), (0.1, H, 4)), ((5.9, 0, 0), (6, H, 4)), ((0, 0, 0), (6, H, 0.1)), ((0, 0, 3.9), (6, H, 4)),
        ((3.0, 0, 0), (3.1, H, 1.5)), ((3.0, 0, 2.5), (3.1, H, 4.0)), ((3.0, 2.0, 1.5), (3.1, H, 2.5)),
        ((1.5, 0, 1.2), (1.8, H, 1.5)),
        ((4.0, 0.72, 2.6), (5.0, 0.75, 3.4)),
    ]


@pytest.fixture(scope="module")
def grid() -> NavGrid:
    return build_navgrid(make_scene(house_boxes()), cell_size_m=0.05, agent_radius_m=0.1)


class FixedNoise:
    """A deterministic sampler: the same (d_along_m, d_perp_m, d_rot_rad) for every action."""

    def __init__(self, along: float, perp: float, rot: float) -> None:
        self.value = np.array([along, perp, rot])
        self.calls: list[int] = []

    def sample(self, action: int, spec: ActionSpec, rng: np.random.Generator) -> np.ndarray:
        self.calls.append(int(action))
        return self.value.copy()


class GaussianNoise:
    def sample(self, action: int, spec: ActionSpec, rng: np.random.Generator) -> np.ndarray:
        return rng.normal(0.0, [0.02, 0.02, 0.03])


def segment_clear(grid: NavGrid, a: np.ndarray, b: np.ndarray, n: int = 400) -> bool:
    """Dense check of a step's segment (far finer than a cell): every sample navigable."""
    s = np.linspace(0.0, 1.0, n)[:, None]
    return bool(grid.is_navigable(a[None, :2] + s * (b[None, :2] - a[None, :2])).all())


# ---- specs and ids ------------------------------------------------------------------------


def test_action_specs() -> None:
    assert get_spec("emqa") == ActionSpec("emqa", 0.10, 9.0)
    assert get_spec("pointnav") == ActionSpec("pointnav", 0.25, 30.0)
    assert get_spec("pointnav").turn_rad == pytest.approx(math.pi / 6)
    assert get_spec(ACTION_SPECS["emqa"]) is ACTION_SPECS["emqa"]
    with pytest.raises(AgentError, match="unknown action spec 'x'; expected emqa or pointnav"):
        get_spec("x")
    with pytest.raises(AgentError):
        ActionSpec("bad", 0.0, 9.0)
    assert issubclass(AgentError, PosenoiseError)


def test_action_ids_are_habitats() -> None:
    assert (Action.STOP, Action.MOVE_FORWARD, Action.TURN_LEFT, Action.TURN_RIGHT) == (0, 1, 2, 3)
    assert [a.label for a in Action] == ["stop", "move_forward", "turn_left", "turn_right"] == list(ACTION_NAMES)
    assert Action.parse("turn_left") is Action.TURN_LEFT and Action.parse(3) is Action.TURN_RIGHT
    with pytest.raises(AgentError, match="unknown action"):
        Action.parse(7)
    with pytest.raises(AgentError, match="unknown action"):
        Action.parse("jump")


def test_commanded_motion() -> None:
    s = ACTION_SPECS["pointnav"]
    np.testing.assert_array_equal(commanded_motion(Action.MOVE_FORWARD, s), [0.25, 0, 0])
    np.testing.assert_array_equal(commanded_motion(Action.TURN_LEFT, s), [0, 0, math.pi / 6])
    np.testing.assert_array_equal(commanded_motion(Action.TURN_RIGHT, s), [0, 0, -math.pi / 6])
    np.testing.assert_array_equal(commanded_motion(Action.STOP, s), [0, 0, 0])


# ---- exact noiseless motion ---------------------------------------------------------------


@pytest.mark.parametrize("spec", SPECS, ids=lambda s: s.name)
@pytest.mark.parametrize("yaw", [0.0, 0.3, math.pi / 2, -2.0, math.pi - 1e-3])
def test_forward_moves_exactly(grid: NavGrid, spec: ActionSpec, yaw: float) -> None:
    pose = np.array([1.0, 3.0, yaw])
    res = step_pose(grid, pose, Action.MOVE_FORWARD, spec)
    assert not res.collided
    assert res.pose.dtype == np.float64 and res.pose.shape == (3,)
    assert abs(math.hypot(*(res.pose[:2] - pose[:2])) - spec.forward_m) < 1e-12
    # along the heading (-sin yaw, -cos yaw): the local delta is (0, -s, 0)
    heading = np.array([-math.sin(yaw), -math.cos(yaw)])
    np.testing.assert_allclose(res.pose[:2] - pose[:2], spec.forward_m * heading, atol=1e-15)
    np.testing.assert_allclose(between(pose, res.pose), [0.0, -spec.forward_m, 0.0], atol=1e-12)


@pytest.mark.parametrize("spec", SPECS, ids=lambda s: s.name)
def test_turns_rotate_exactly(grid: NavGrid, spec: ActionSpec) -> None:
    for yaw in (0.0, 1.0, math.pi - 0.01, -math.pi + 0.01):
        pose = np.array([1.0, 3.0, yaw])
        left = step_pose(grid, pose, Action.TURN_LEFT, spec)
        right = step_pose(grid, pose, Action.TURN_RIGHT, spec)
        assert not left.collided and not right.collided
        np.testing.assert_array_equal(left.pose[:2], pose[:2])
        assert abs(float(wrap_angle(left.pose[2] - yaw)) - spec.turn_rad) < 1e-12
        assert abs(float(wrap_angle(right.pose[2] - yaw)) + spec.turn_rad) < 1e-12
        assert -math.pi <= left.pose[2] < math.pi and -math.pi <= right.pose[2] < math.pi


def test_stop_and_agent(grid: NavGrid) -> None:
    pose = np.array([1.0, 3.0, 0.5])
    res = step_pose(grid, pose, Action.STOP, ACTION_SPECS["emqa"], noise=FixedNoise(1, 1, 1),
                    rng=np.random.default_rng(0))
    np.testing.assert_array_equal(res.pose, pose)
    agent = Agent(grid, "emqa", pose)
    agent.step(Action.TURN_LEFT)
    r = agent.step(Action.MOVE_FORWARD)
    np.testing.assert_array_equal(agent.pose, r.pose)
    expected = compose(compose(pose, [0, 0, math.radians(9)]), [0, -0.1, 0])
    np.testing.assert_allclose(agent.pose, expected, atol=1e-12)
    with pytest.raises(AgentError, match="not navigable"):
        Agent(grid, "emqa", np.array([3.05, 1.0, 0.0]))  # inside the door's wall


# ---- collisions and sliding ---------------------------------------------------------------


@pytest.mark.parametrize("spec", SPECS, ids=lambda s: s.name)
def test_forward_into_wall_stops_before_it(grid: NavGrid, spec: ActionSpec) -> None:
    # Facing -x (yaw pi/2) towards the outer wall whose face is at x = 0.1.
    pose = np.array([0.3, 3.0, math.pi / 2])
    collided = 0
    for _ in range(6):
        res = step_pose(grid, pose, Action.MOVE_FORWARD, spec)
        assert grid.is_navigable(res.pose[:2])
        assert res.pose[0] >= 0.1 + 0.1 - 1e-6  # never closer than the radius to the wall
        assert segment_clear(grid, pose, res.pose)
        assert res.pose[2] == pose[2] and res.pose[1] == pytest.approx(3.0)
        collided += res.collided
        pose = res.pose
    assert collided >= 5
    assert pose[0] == pytest.approx(0.2, abs=1e-6)  # the free space ends at x = 0.2


def test_sliding_along_wall(grid: NavGrid) -> None:
    spec = ACTION_SPECS["pointnav"]
    # Heading 45 degrees into the x = 0.1 wall: (-sin, -cos) at yaw 3 pi / 4 = (-0.71, +0.71).
    pose = np.array([0.25, 3.0, 3 * math.pi / 4])
    stop = step_pose(grid, pose, Action.MOVE_FORWARD, spec)
    slide = step_pose(grid, pose, Action.MOVE_FORWARD, spec, allow_sliding=True)
    assert stop.collided and slide.collided
    assert stop.pose[0] == pytest.approx(0.2, abs=1e-6) and slide.pose[0] == pytest.approx(0.2, abs=1e-6)
    assert stop.pose[1] == pytest.approx(3.05, abs=1e-6)  # stopped where it met the blocked cells
    # the slide keeps the whole along-wall component: 0.25 / sqrt 2 in +z
    assert slide.pose[1] == pytest.approx(3.0 + 0.25 / math.sqrt(2), abs=1e-9)
    assert grid.is_navigable(slide.pose[:2])
    assert segment_clear(grid, pose, stop.pose) and segment_clear(grid, stop.pose, slide.pose)
    # head-on into the wall there is nothing to slide along
    head_on = step_pose(grid, np.array([0.25, 3.0, math.pi / 2]), Action.MOVE_FORWARD, spec, allow_sliding=True)
    assert head_on.collided and head_on.pose[1] == pytest.approx(3.0)


def _numpy_step(grid: NavGrid, pose: np.ndarray, motion: np.ndarray, slide: bool) -> tuple[np.ndarray, bool]:
    """The step as numpy calls (the formulation the compiled step replaced): compose, the traversal's
    fractions, the stop before the blocked cell, the slide along each world axis."""
    along, perp, rot = motion
    target = compose(pose, np.array([perp, -along, rot]))

    def advance(a, b):
        t_free, t_prev = grid._free_fractions(a[None], b[None])
        if t_free[0] >= 1.0:
            return b.copy(), False
        t_stop = float(t_free[0]) - 1e-7 * grid.cell_size_m / max(float(np.hypot(*(b - a))), 1e-300)
        end = a + t_stop * (b - a)
        if t_stop <= 0.0 or not bool(grid.is_navigable(end)):
            end = a + max(float(t_prev[0]), 0.0) * (b - a) if t_prev[0] > 0.0 else a.copy()
        return end, True

    if along == 0.0 and perp == 0.0:
        return target, False
    end, blocked = advance(pose[:2], target[:2])
    if not blocked:
        return target, False
    if slide:
        rest, best, best_move = target[:2] - end, end, 0.0
        for axis in (0, 1):
            if rest[axis] != 0.0:
                goal = end.copy()
                goal[axis] += rest[axis]
                slid, _ = advance(end, goal)
                if abs(slid[axis] - end[axis]) > best_move:
                    best, best_move = slid, abs(slid[axis] - end[axis])
        end = best
    return np.array([end[0], end[1], target[2]]), True


def test_the_compiled_step_is_the_numpy_step_bit_for_bit(grid: NavGrid) -> None:
    """From navigable poses near walls, corners and the door, with large noise, both ways of colliding."""
    rng = np.random.default_rng(5)
    starts = grid.sample_navigable(rng, 1500)
    collided = slid = 0
    for k, xz in enumerate(starts):
        pose = np.array([xz[0], xz[1], rng.uniform(-4.0, 4.0)])
        noise = FixedNoise(*rng.normal(0.0, [0.2, 0.2, 0.5]))
        for action in (Action.MOVE_FORWARD, Action.TURN_LEFT):
            motion = commanded_motion(action, SPECS[k % 2]) + noise.value
            for sliding in (False, True):
                got = step_pose(grid, pose, action, SPECS[k % 2], noise=noise, rng=rng, allow_sliding=sliding)
                want, hit = _numpy_step(grid, pose, motion, sliding)
                assert np.array_equal(got.pose, want) and got.collided == hit, (pose, action, sliding)
                collided += hit
                slid += hit and sliding and bool(np.any(got.pose[:2] != _numpy_step(grid, pose, motion, False)[0][:2]))
    assert collided > 300 and slid > 100  # the collision and slide branches were exercised


# ---- the noise hook -------------------------------------------------------------------------


@pytest.mark.parametrize("spec", SPECS, ids=lambda s: s.name)
def test_fixed_noise_changes_motion_exactly(grid: NavGrid, spec: ActionSpec) -> None:
    noise = FixedNoise(0.02, -0.03, 0.05)
    assert isinstance(noise, ActuationNoise)
    rng = np.random.default_rng(0)
    yaw = 0.7
    pose = np.array([1.0, 3.0, yaw])
    heading = np.array([-math.sin(yaw), -math.cos(yaw)])
    right = np.array([math.cos(yaw), -math.sin(yaw)])

    fwd = step_pose(grid, pose, Action.MOVE_FORWARD, spec, noise=noise, rng=rng)
    d = fwd.pose[:2] - pose[:2]
    assert not fwd.collided
    assert d @ heading == pytest.approx(spec.forward_m + 0.02, abs=1e-12)
    assert d @ right == pytest.approx(-0.03, abs=1e-12)
    assert float(wrap_angle(fwd.pose[2] - yaw)) == pytest.approx(0.05, abs=1e-12)

    left = step_pose(grid, pose, Action.TURN_LEFT, spec, noise=noise, rng=rng)
    d = left.pose[:2] - pose[:2]
    assert d @ heading == pytest.approx(0.02, abs=1e-12)  # translated along the heading BEFORE rotating
    assert d @ right == pytest.approx(-0.03, abs=1e-12)
    assert float(wrap_angle(left.pose[2] - yaw)) == pytest.approx(spec.turn_rad + 0.05, abs=1e-12)
    right_turn = step_pose(grid, pose, Action.TURN_RIGHT, spec, noise=noise, rng=rng)
    assert float(wrap_angle(right_turn.pose[2] - yaw)) == pytest.approx(-spec.turn_rad + 0.05, abs=1e-12)
    assert noise.calls == [1, 2, 3]


def test_noisy_turn_linear_component_is_collision_checked(grid: NavGrid) -> None:
    spec = ACTION_SPECS["emqa"]
    # At x = 0.22 facing -z (yaw 0), the right axis is +x and the left is -x towards the wall.
    pose = np.array([0.22, 3.0, 0.0])
    res = step_pose(grid, pose, Action.TURN_LEFT, spec, noise=FixedNoise(0.0, -0.1, 0.0), rng=np.random.default_rng(0))
    assert res.collided
    assert res.pose[0] == pytest.approx(0.2, abs=1e-6) and grid.is_navigable(res.pose[:2])
    assert float(wrap_angle(res.pose[2])) == pytest.approx(spec.turn_rad)  # the rotation still happens
    free = step_pose(grid, pose, Action.TURN_LEFT, spec, noise=FixedNoise(0.0, 0.1, 0.0), rng=np.random.default_rng(0))
    assert not free.collided and free.pose[0] == pytest.approx(0.32)


def test_noise_errors(grid: NavGrid) -> None:
    pose = np.array([1.0, 3.0, 0.0])
    spec = ACTION_SPECS["emqa"]
    with pytest.raises(AgentError, match="Generator"):
        step_pose(grid, pose, Action.MOVE_FORWARD, spec, noise=FixedNoise(0, 0, 0))
    bad = FixedNoise(0, 0, 0)
    bad.value = np.zeros(2)
    with pytest.raises(AgentError, match="3 finite numbers"):
        step_pose(grid, pose, Action.MOVE_FORWARD, spec, noise=bad, rng=np.random.default_rng(0))
    with pytest.raises(AgentError, match="not navigable"):
        step_pose(grid, np.array([3.05, 1.0, 0.0]), Action.MOVE_FORWARD, spec)
    with pytest.raises(AgentError, match=r"shape \(3,\)"):
        step_pose(grid, np.zeros(2), Action.MOVE_FORWARD, spec)
    with pytest.raises(AgentError, match="unknown action"):
        step_pose(grid, pose, 9, spec)


def test_gaussian_noise_is_reproducible(grid: NavGrid) -> None:
    spec = ACTION_SPECS["pointnav"]
    poses = []
    for _ in range(2):
        agent = Agent(grid, spec, np.array([1.0, 3.0, 0.0]))
        rng = np.random.default_rng(11)
        for a in [1, 2, 1, 3, 1, 1]:
            agent.step(a, noise=GaussianNoise(), rng=rng)
        poses.append(agent.pose)
    np.testing.assert_array_equal(poses[0], poses[1])


# ---- the path follower ----------------------------------------------------------------------


def check_run(grid: NavGrid, run, spec: ActionSpec, *, noiseless: bool, sliding: bool) -> None:
    assert run.poses.shape == (run.actions.shape[0] + 1, 3) and run.collisions.shape == run.actions.shape
    assert grid.is_navigable(run.poses[:, :2]).all()
    for a, p, q, hit in zip(run.actions, run.poses[:-1], run.poses[1:], run.collisions):
        if not sliding:
            assert segment_clear(grid, p, q)
            assert grid.line_of_sight(p[:2], q[:2])
        if noiseless and not hit:
            if a == Action.MOVE_FORWARD:
                assert abs(math.hypot(*(q[:2] - p[:2])) - spec.forward_m) < 1e-12
            else:
                assert abs(abs(float(wrap_angle(q[2] - p[2]))) - spec.turn_rad) < 1e-12


@pytest.mark.parametrize("spec", SPECS, ids=lambda s: s.name)
def test_follower_goes_through_the_door(grid: NavGrid, spec: ActionSpec) -> None:
    start, goal = np.array([0.6, 0.6, 1.0]), np.array([5.4, 3.5])
    run = follow_path(grid, start, goal, spec)
    assert run.reached
    assert math.hypot(*(run.poses[-1, :2] - goal)) <= spec.forward_m
    check_run(grid, run, spec, noiseless=True, sliding=False)
    # it crosses the wall's plane x = 3.05 (once) inside the doorway, z in [1.5, 2.5]
    p, q = run.poses[:-1, :2], run.poses[1:, :2]
    k = np.flatnonzero((p[:, 0] - 3.05) * (q[:, 0] - 3.05) < 0)
    assert k.shape == (1,)
    p, q = p[k[0]], q[k[0]]
    z = p[1] + (3.05 - p[0]) / (q[0] - p[0]) * (q[1] - p[1])
    assert 1.5 + 0.1 <= z <= 2.5 - 0.1
    # an efficient path: not much longer than the geodesic
    travelled = np.linalg.norm(np.diff(run.poses[:, :2], axis=0), axis=1).sum()
    assert travelled <= 1.25 * grid.geodesic_distance(start[:2], goal) + spec.forward_m


@pytest.mark.parametrize("spec", SPECS, ids=lambda s: s.name)
def test_follower_random_pairs(grid: NavGrid, spec: ActionSpec) -> None:
    rng = np.random.default_rng(5)
    for i in range(12):
        a, b = grid.sample_navigable(rng, 2)
        sliding = i % 2 == 1
        noise = GaussianNoise() if i % 3 == 0 else None
        run = follow_path(grid, np.array([a[0], a[1], rng.uniform(-math.pi, math.pi)]), b, spec,
                          noise=noise, rng=rng, allow_sliding=sliding)
        assert run.reached, (a, b, i)
        check_run(grid, run, spec, noiseless=noise is None, sliding=sliding)


def test_follower_terminates_and_unreachable() -> None:
    closed = build_navgrid(make_scene(house_boxes() + [((3.0, 0.0, 1.5), (3.1, 2.0, 2.5))]))  # a shut door
    run = follow_path(closed, np.array([1.0, 1.0, 0.0]), np.array([5.0, 1.0]), "emqa")
    assert not run.reached and run.actions.shape == (0,) and run.poses.shape == (1, 3)
    run = follow_path(closed, np.array([1.0, 1.0, 0.0]), np.array([1.0, 3.5]), "emqa", max_steps=5)
    assert not run.reached and run.actions.shape == (5,)
    with pytest.raises(AgentError, match="goal"):
        follow_path(closed, np.array([1.0, 1.0, 0.0]), np.array([3.05, 2.0]), "emqa")


# ---- looking around -----------------------------------------------------------------------------


@pytest.mark.parametrize("spec, n", [(ACTION_SPECS["emqa"], 40), (ACTION_SPECS["pointnav"], 12)],
                         ids=["emqa", "pointnav"])
def test_turn_in_place_full_circle(grid: NavGrid, spec: ActionSpec, n: int) -> None:
    actions = turn_in_place(spec)
    assert actions.shape == (n,) and np.all(actions == Action.TURN_LEFT)
    agent = Agent(grid, spec, np.array([1.0, 3.0, 0.4]))
    for a in actions:
        agent.step(a)
    np.testing.assert_allclose(agent.pose, [1.0, 3.0, 0.4], atol=1e-12)
    assert np.all(turn_in_place(spec, -90 if spec.name == "emqa" else -60) == Action.TURN_RIGHT)
    with pytest.raises(AgentError, match="whole number"):
        turn_in_place(spec, 100.0)

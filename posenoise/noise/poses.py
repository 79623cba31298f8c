"""Pose noise along a tour: each function turns a tour into an estimated trajectory.

Three protocols (habitat-sim's PyRobot noisy controls):
    independent     EMQA's: pose_t+1 = step(GT pose_t, noisy action_t), then the agent is reset to
                    the ground truth; collisions as the simulator applies them; no accumulation.
    perturb         the paper's wording: noise added directly to each GT pose in its local frame
                    (the noise of the action that led to it), no collision check.
    dead_reckoning  the agent truly moves with noisy actuation from the tour's start, executing the
                    tour's actions open loop, and estimates its pose by integrating the commanded
                    motions: the error accumulates. The estimate is compared with the agent's own
                    true (noisy) trajectory, returned with it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from posenoise.datasets.agent import ActionSpec, commanded_motion, get_spec, step_pose
from posenoise.datasets.navigation import NavGrid
from posenoise.datasets.tours import Tour
from posenoise.datasets.tum import ground_poses, to_habitat_world
from posenoise.errors import PosenoiseError
from posenoise.geometry import compose, integrate, se2_to_se3, se3_inverse
from posenoise.noise.actuation import LoCoBotNoise

__all__ = ["PoseNoiseError", "MODES", "NoisyTrajectory", "independent", "perturb", "dead_reckoning", "apply_mode",
           "expected_independent_rmse", "commanded_deltas", "commanded_trajectory", "independent_noise_se3"]

MODES = ("independent", "perturb", "dead_reckoning")


class PoseNoiseError(PosenoiseError, ValueError):
    """An unknown mode, or a tour that does not fit its grid."""


@dataclass(frozen=True, eq=False)
class NoisyTrajectory:
    """``estimate (T + 1, 3)`` poses, and ``truth (T + 1, 3)``: what the estimate is compared with
    (the tour's GT poses, except for dead reckoning, where it is the agent's noisy true path);
    ``collisions (T,)`` of the noisy steps."""

    estimate: np.ndarray
    truth: np.ndarray
    collisions: np.ndarray


class _Fixed:
    """An actuation-noise 'sampler' that returns a preset value (the pre-drawn noise of one step)."""

    def __init__(self, value: np.ndarray) -> None:
        self.value = value

    def sample(self, action: int, spec: ActionSpec, rng: np.random.Generator) -> np.ndarray:
        return self.value


def _local_delta(action: int, spec: ActionSpec, noise: np.ndarray) -> np.ndarray:
    """SE(2) delta ``(dx, dz, dyaw)`` of the commanded motion plus noise, in the frame before the step."""
    along, perp, rot = commanded_motion(action, spec) + noise
    return np.array([perp, -along, rot])


def commanded_deltas(actions: np.ndarray, spec: ActionSpec | str) -> np.ndarray:
    """``(T, 3)`` nominal deltas of the actions: forward ``(0, -step, 0)``, turns ``(0, 0, +-angle)``, stop 0."""
    spec = get_spec(spec)
    acts = np.asarray(actions, dtype=np.int64).reshape(-1)
    return np.array([_local_delta(a, spec, np.zeros(3)) for a in acts.tolist()]).reshape(-1, 3)


def commanded_trajectory(actions: np.ndarray, spec: ActionSpec | str, start: np.ndarray) -> np.ndarray:
    """Dead reckoning of the commands: ``(T + 1, 3)`` poses integrated from ``start``."""
    return integrate(commanded_deltas(actions, spec), start=np.asarray(start, dtype=np.float64))


def _noisy_steps(tour: Tour, grid: NavGrid, noise: LoCoBotNoise, rng: np.random.Generator, *, from_gt: bool,
                 allow_sliding: bool) -> tuple[np.ndarray, np.ndarray]:
    """Step the tour's actions with pre-drawn noise: each step from the GT pose (``from_gt``) or
    from the pose the previous noisy step reached. Returns ``(poses (T + 1, 3), collided (T,))``."""
    spec = get_spec(tour.spec)
    draws = noise.sample_many(tour.actions, spec, rng)
    poses = np.empty_like(tour.poses)
    poses[0] = tour.poses[0]
    collided = np.zeros(tour.num_steps, bool)
    for t, a in enumerate(tour.actions.tolist()):
        start = tour.poses[t] if from_gt else poses[t]
        res = step_pose(grid, start, a, spec, noise=_Fixed(draws[t]), rng=rng, allow_sliding=allow_sliding)
        poses[t + 1], collided[t] = res.pose, res.collided
    return poses, collided


def independent(tour: Tour, grid: NavGrid, noise: LoCoBotNoise, rng: np.random.Generator, *,
                allow_sliding: bool = False) -> NoisyTrajectory:
    """EMQA's protocol: every noisy step starts from the previous GROUND-TRUTH pose."""
    est, collided = _noisy_steps(tour, grid, noise, rng, from_gt=True, allow_sliding=allow_sliding)
    return NoisyTrajectory(est, tour.poses.copy(), collided)


def perturb(tour: Tour, noise: LoCoBotNoise, rng: np.random.Generator) -> NoisyTrajectory:
    """Each GT pose (but the first) moved in its own frame by the noise of the action leading to it."""
    spec = get_spec(tour.spec)
    draws = noise.sample_many(tour.actions, spec, rng)
    offsets = np.stack([draws[:, 1], -draws[:, 0], draws[:, 2]], axis=1)  # (perp, -along, rot)
    est = tour.poses.copy()
    est[1:] = compose(tour.poses[1:], offsets)
    return NoisyTrajectory(est, tour.poses.copy(), np.zeros(tour.num_steps, bool))


def dead_reckoning(tour: Tour, grid: NavGrid, noise: LoCoBotNoise, rng: np.random.Generator, *,
                   allow_sliding: bool = False) -> NoisyTrajectory:
    """Open-loop execution of the tour's actions with noise; the estimate integrates the commands."""
    truth, collided = _noisy_steps(tour, grid, noise, rng, from_gt=False, allow_sliding=allow_sliding)
    return NoisyTrajectory(commanded_trajectory(tour.actions, tour.spec, tour.poses[0]), truth, collided)


def apply_mode(mode: str, tour: Tour, grid: NavGrid, noise: LoCoBotNoise, rng: np.random.Generator) -> NoisyTrajectory:
    """Dispatch on the mode's name."""
    if mode == "independent":
        return independent(tour, grid, noise, rng)
    if mode == "perturb":
        return perturb(tour, noise, rng)
    if mode == "dead_reckoning":
        return dead_reckoning(tour, grid, noise, rng)
    raise PoseNoiseError(f"unknown pose-noise mode {mode!r}; expected one of {', '.join(MODES)}")


def expected_independent_rmse(tours: list[Tour], noise: LoCoBotNoise) -> tuple[float, float, float]:
    """Closed-form EMQA RMSE ``(x_m, z_m, heading_rad)`` of :func:`independent` on ``tours``.

    Without collisions the error of pose t+1 is the step's noise turned into the world by the GT
    heading ``yaw_t``: with ``R(yaw) = [[c, s], [-s, c]]`` on ``(x, z)`` and the local offset
    ``(n_perp, -n_along)``, ``e_x = c n_perp - s n_along`` and ``e_z = -s n_perp - c n_along``, so
    ``E[e_x^2] = c^2 E[n_perp^2] + s^2 E[n_along^2] - 2 c s E[n_perp] E[n_along]`` (independent
    dimensions, ``E[n^2] = mean^2 + var`` of the truncated Gaussians) and likewise for z; the
    heading error is ``n_rot``. Per tour: sqrt of the mean over its poses (the first has no error);
    then the mean over tours, as :func:`posenoise.metrics.emqa_rmse`.
    """
    per_tour = []
    for tour in tours:
        spec = get_spec(tour.spec)
        moments = {a: noise.moments(a, spec) for a in np.unique(tour.actions).tolist()}
        mean = np.array([moments[a][0] for a in tour.actions.tolist()]).reshape(-1, 3)
        var = np.array([moments[a][1] for a in tour.actions.tolist()]).reshape(-1, 3)
        sq = mean * mean + var  # E[n^2] per step and axis (along, perp, rot)
        c, s = np.cos(tour.poses[:-1, 2]), np.sin(tour.poses[:-1, 2])
        cross = mean[:, 0] * mean[:, 1]
        ex2 = c * c * sq[:, 1] + s * s * sq[:, 0] - 2 * c * s * cross
        ez2 = s * s * sq[:, 1] + c * c * sq[:, 0] + 2 * c * s * cross
        n = tour.num_frames
        per_tour.append([np.sqrt(ex2.sum() / n), np.sqrt(ez2.sum() / n), np.sqrt(sq[:, 2].sum() / n)])
    x, z, h = np.mean(per_tour, axis=0)
    return float(x), float(z), float(h)


def independent_noise_se3(poses_mocap: np.ndarray, actions: np.ndarray, spec: str, noise: LoCoBotNoise,
                          rng: np.random.Generator) -> np.ndarray:
    """``(N, 4, 4)`` mocap poses (TUM, z up) with EMQA's independent noise; pose 0 is kept.

    Each pose but the first is moved on the ground plane, in its own frame, by the actuation noise
    of the action that led to it (the ``perturb`` protocol: there is no navigation grid to collide
    with); roll, pitch and height are kept. ``actions (N - 1,)``, ``noise`` a
    :class:`~posenoise.noise.actuation.LoCoBotNoise`.
    """
    P = to_habitat_world(poses_mocap)
    g = ground_poses(poses_mocap)
    draws = noise.sample_many(actions, spec, rng)  # (N - 1, 3): along, perp, rot
    offsets = np.stack([draws[:, 1], -draws[:, 0], draws[:, 2]], axis=1)
    g_noisy = g.copy()
    g_noisy[1:] = compose(g[1:], offsets)
    # the planar correction of the world that moves g to g_noisy, applied to the full pose
    delta = se2_to_se3(g_noisy) @ se3_inverse(se2_to_se3(g))
    back = np.linalg.inv(to_habitat_world(np.eye(4)))  # the world rotation, inverted: habitat -> mocap
    return back @ delta @ P

"""Odometry streams: per-step relative motions with their covariances (delta coordinates).

- :func:`action_odometry`: the commanded action plus the actuation model's mean, with the model's
  covariance (the PyRobot truncated Gaussians of :class:`~posenoise.noise.actuation.LoCoBotNoise`,
  closed-form moments). A collision makes this stream wrong for one step, hence the robust kernels.
- :func:`vo_odometry`: the VO's predicted deltas with per-action sigmas. The VO models predict no
  variance, so the sigmas are fitted on the models' validation pairs (:func:`vo_sigmas`: the
  validation mean absolute error of each axis turned into a Gaussian sigma, ``sigma = MAE sqrt(pi/2)``,
  the ratio of a Gaussian's standard deviation to its mean absolute deviation).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from posenoise.datasets.agent import Action, get_spec
from posenoise.errors import PosenoiseError
from posenoise.noise.poses import commanded_deltas

__all__ = ["SmoothingError", "START_SIGMA", "MIN_SIGMA", "Odometry", "Smoothed", "action_odometry", "vo_sigmas",
           "vo_odometry", "check_streams"]

START_SIGMA = (1e-3, 1e-3, 1e-3)  # m, m, rad: every source starts at the true first pose
MIN_SIGMA = 1e-4  # floor of a fitted sigma (a noiseless VO's validation error is ~1e-5)


class SmoothingError(PosenoiseError, ValueError):
    """Streams of different lengths, a bad covariance, an unknown method, unreadable VO sigmas."""


@dataclass(frozen=True, eq=False)
class Odometry:
    """``deltas (T, 3)`` (dx, dz, dyaw) and ``covariances (T, 3, 3)`` in delta coordinates."""

    deltas: np.ndarray
    covariances: np.ndarray
    name: str = ""

    def __post_init__(self) -> None:
        d = np.asarray(self.deltas, dtype=np.float64)
        c = np.asarray(self.covariances, dtype=np.float64)
        if d.ndim != 2 or d.shape[1] != 3 or c.shape != (d.shape[0], 3, 3):
            raise SmoothingError(f"odometry {self.name!r}: deltas must be (T, 3) and covariances (T, 3, 3). "
                                 f"Got {d.shape} and {c.shape}")
        if not (np.isfinite(d).all() and np.isfinite(c).all()):
            raise SmoothingError(f"odometry {self.name!r}: deltas and covariances must be finite")
        if np.any(np.linalg.eigvalsh(0.5 * (c + c.transpose(0, 2, 1))) <= 0):
            raise SmoothingError(f"odometry {self.name!r}: every covariance must be positive definite")
        object.__setattr__(self, "deltas", d)
        object.__setattr__(self, "covariances", c)

    @property
    def steps(self) -> int:
        return self.deltas.shape[0]


@dataclass(frozen=True, eq=False)
class Smoothed:
    """``poses (T + 1, 3)``; ``covariances (T + 1, 3, 3)`` world ``(x, z, yaw)``; ``filtered`` the
    online estimates (iSAM2 / filters: each pose when it was first estimated), else None."""

    poses: np.ndarray
    covariances: np.ndarray
    method: str
    filtered: np.ndarray | None = None
    info: dict = field(default_factory=dict)



def action_odometry(actions: np.ndarray, spec, noise, *, collided: np.ndarray | None = None,
                    min_sigma: float = MIN_SIGMA) -> Odometry:
    """The commanded motions plus the actuation model's mean, with its covariance.

    Args:
        actions: ``(T,)`` Habitat action ids.
        spec: the action spec (name or :class:`~posenoise.datasets.agent.ActionSpec`).
        noise: a :class:`~posenoise.noise.actuation.LoCoBotNoise` (the model the agent drives with).
        collided: ``(T,)`` bool, the steps the agent's bump sensor reported (the simulator's collision
            flag). A collided step stops somewhere short of its translation, so its translational
            sigma becomes the forward step length (the rotation is applied as usual).
        min_sigma: floor of each axis' sigma (a stop has no noise; a covariance must be invertible).

    The motion is ``(perp, -(amount + along), angle + rot)`` in delta coordinates
    (:func:`posenoise.noise.poses.commanded_deltas`), so noise ``(along, perp, rot)`` of variance
    ``(va, vp, vr)`` has the delta covariance ``diag(vp, va, vr)``, exactly.
    """
    spec = get_spec(spec)
    acts = np.asarray(actions, dtype=np.int64).reshape(-1)
    d = commanded_deltas(acts, spec)
    cov = np.zeros((acts.size, 3, 3))
    floor = min_sigma ** 2
    cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for t, a in enumerate(acts.tolist()):
        if a not in cache:
            cache[a] = noise.moments(a, spec)
        mean, var = cache[a]
        d[t] += (mean[1], -mean[0], mean[2])
        cov[t] = np.diag(np.maximum((var[1], var[0], var[2]), floor))
    if collided is not None:
        hit = np.asarray(collided, dtype=bool).reshape(-1)
        if hit.shape != acts.shape:
            raise SmoothingError(f"collided must be ({acts.size},) like the actions. Got {hit.shape}")
        cov[hit, 0, 0] = np.maximum(cov[hit, 0, 0], spec.forward_m ** 2)
        cov[hit, 1, 1] = np.maximum(cov[hit, 1, 1], spec.forward_m ** 2)
    return Odometry(d, cov, f"actions ({noise!r})")


def vo_sigmas(files: Mapping[str, str | Path]) -> dict[int, np.ndarray]:
    """Per-action ``(3,)`` sigmas (m, m, rad) of a VO model set, fitted on its validation pairs.

    ``files`` maps ``forward/left/right`` to the model files (:attr:`posenoise.vo.predict.VOSet.files`);
    each model's ``results.json`` (beside it, written by ``vo train``) holds its validation mean
    absolute errors ``val_mae_x/z/yaw`` after calibration. For a zero-mean Gaussian error
    ``E|e| = sigma sqrt(2 / pi)``, so ``sigma = MAE sqrt(pi / 2)``.
    """
    ids = {"forward": int(Action.MOVE_FORWARD), "left": int(Action.TURN_LEFT), "right": int(Action.TURN_RIGHT)}
    out: dict[int, np.ndarray] = {}
    for name, path in files.items():
        path = Path(path)
        res = path.parent / "results.json"
        try:
            rows = json.loads(res.read_text())["rows"]
            row = next(r for r in rows if r.get("model") == name)
            mae = np.array([row["val_mae_x"], row["val_mae_z"], row["val_mae_yaw"]], dtype=np.float64)
        except (OSError, ValueError, KeyError, StopIteration, TypeError) as exc:
            raise SmoothingError(f"{res}: no validation errors of the {name} model ({type(exc).__name__}); the smoother "
                                 f"fits the VO sigmas on them (re-run 'posenoise vo train')") from None
        if not np.isfinite(mae).all():
            raise SmoothingError(f"{res}: the {name} model's validation errors are not finite: {mae.tolist()}")
        out[ids[name]] = np.maximum(mae * math.sqrt(math.pi / 2.0), MIN_SIGMA)
    return out


def vo_odometry(deltas: np.ndarray, actions: np.ndarray, sigmas: Mapping[int, np.ndarray]) -> Odometry:
    """VO's ``(T, 3)`` predicted deltas with the diagonal covariance of each step's action's sigmas
    (a stop, which no model predicts, gets the floor sigma)."""
    acts = np.asarray(actions, dtype=np.int64).reshape(-1)
    d = np.asarray(deltas, dtype=np.float64)
    if d.shape != (acts.size, 3):
        raise SmoothingError(f"VO deltas must be ({acts.size}, 3) for {acts.size} actions. Got {d.shape}")
    sig = np.full((acts.size, 3), MIN_SIGMA)
    for a, s in sigmas.items():
        sig[acts == a] = s
    return Odometry(d, np.einsum("ti,ij->tij", sig ** 2, np.eye(3)), "vo")


def check_streams(start: np.ndarray, streams: Sequence[Odometry]) -> tuple[np.ndarray, int]:
    s = np.asarray(start, dtype=np.float64)
    if s.shape != (3,) or not np.isfinite(s).all():
        raise SmoothingError(f"start must be one finite pose (3,). Got {s.shape}")
    if not streams:
        raise SmoothingError("smoothing needs at least one odometry stream")
    steps = {o.steps for o in streams}
    if len(steps) != 1:
        raise SmoothingError(f"the odometry streams have different lengths: {[o.steps for o in streams]}")
    return s, steps.pop()


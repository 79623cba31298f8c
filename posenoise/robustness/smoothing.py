"""Pose smoothing: fuse two odometry streams (VO and the commanded actions) along a tour.

The inputs are relative-motion streams (:class:`Odometry`): for every step ``t`` a measured delta
``(dx, dz, dyaw)`` of the motion from pose ``t`` to ``t + 1`` in frame ``t`` (as
:func:`posenoise.geometry.between`) and its ``(3, 3)`` covariance in the same delta coordinates.
Two streams come with the toolkit:

- :func:`action_odometry`: the commanded action plus the actuation model's mean, with the model's
  covariance (the PyRobot truncated Gaussians of :class:`~posenoise.noise.actuation.LoCoBotNoise`,
  closed-form moments). A collision makes this stream wrong for one step, hence the robust kernels.
- :func:`vo_odometry`: the VO's predicted deltas with per-action sigmas. The VO models predict no
  variance, so the sigmas are fitted on the models' validation pairs (:func:`vo_sigmas`: the
  validation mean absolute error of each axis turned into a Gaussian sigma, ``sigma = MAE sqrt(pi/2)``).

The two streams are not independent: a VO trained on noisy pairs partly predicts the actuation
model's mean motion, so its error follows the actuation error (measured per-step correlation
0.4-1.0). :func:`fit_joint_noise` fits the joint residual model of both streams on calibration tours
(per action and bump state: the mean and the 6 x 6 covariance of both residuals) and
:func:`fused_odometry` turns the two into one stream, the best linear unbiased estimate of each step
with its covariance. That is what the smoothed pose sources use when a calibration is stored beside
the VO models (:func:`joint_noise_path`; ``posenoise experiment calibrate``, and ``reproduce`` makes
one); without it they fuse the two streams as independent.

Estimators, all started from the first true pose (``start``, with a prior of ``start_sigma``):

- ``gtsam``: a Pose2 factor graph per tour (a prior on the first pose, one ``BetweenFactorPose2`` per
  step and stream, Huber kernels), optimised in batch with Levenberg-Marquardt; the marginal
  covariance of every pose is kept (``gtsam.Marginals``).
- ``isam2``: the same graph grown one step at a time with iSAM2 (one ``update`` per step); the
  final estimate is the smoothed one, ``filtered`` holds each pose as it was when it was added.
- ``ekf``: filterpy's ``ExtendedKalmanFilter`` on a cloned state ``[pose t, pose t+1]`` (stochastic
  cloning): the first stream predicts pose ``t+1`` from pose ``t``, every other stream updates with
  the relative measurement ``between(pose t, pose t+1)``; pose ``t`` is then marginalised out.
- ``ukf``: filterpy's ``UnscentedKalmanFilter`` on the same cloned state and measurement.

Without loop closures or absolute measurements a chain's smoothed estimate equals its filtered one
(every step's two deltas are fused, then composed); the smoother and the filters differ through the
robust kernels and the linearisation points.

Gtsam's Pose2 is ``(x, -z, yaw)`` of ours (:func:`posenoise.geometry.to_gtsam_pose2`). All covariances
returned are in world coordinates ``(x, z, yaw)``: the error ``truth - estimate`` (yaw wrapped) has
that covariance; :func:`nees` scores it.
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
from posenoise.geometry import between, compose, rotation_2d, wrap_angle

__all__ = ["SmoothingError", "SMOOTHERS", "Odometry", "Smoothed", "action_odometry", "vo_odometry", "vo_sigmas",
           "JointNoise", "fit_joint_noise", "fused_odometry", "save_joint_noise", "load_joint_noise",
           "smooth_gtsam", "filter_ekf", "filter_ukf", "smooth", "nees", "nees_bounds", "HUBER_K"]

SMOOTHERS = ("gtsam", "isam2", "ekf", "ukf")
HUBER_K = 1.345  # the Huber threshold of 95 % efficiency on Gaussian data (in sigmas)
_START_SIGMA = (1e-3, 1e-3, 1e-3)  # m, m, rad: every source starts at the true first pose
_MIN_SIGMA = 1e-4  # floor of a fitted sigma (a noiseless VO's validation error is ~1e-5)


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


# --------------------------------------------------------------------------------------------
# Streams
# --------------------------------------------------------------------------------------------


def action_odometry(actions: np.ndarray, spec, noise, *, collided: np.ndarray | None = None,
                    min_sigma: float = _MIN_SIGMA) -> Odometry:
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
    from posenoise.noise.poses import commanded_deltas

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
        out[ids[name]] = np.maximum(mae * math.sqrt(math.pi / 2.0), _MIN_SIGMA)
    return out


def vo_odometry(deltas: np.ndarray, actions: np.ndarray, sigmas: Mapping[int, np.ndarray]) -> Odometry:
    """VO's ``(T, 3)`` predicted deltas with the diagonal covariance of each step's action's sigmas
    (a stop, which no model predicts, gets the floor sigma)."""
    acts = np.asarray(actions, dtype=np.int64).reshape(-1)
    d = np.asarray(deltas, dtype=np.float64)
    if d.shape != (acts.size, 3):
        raise SmoothingError(f"VO deltas must be ({acts.size}, 3) for {acts.size} actions. Got {d.shape}")
    sig = np.full((acts.size, 3), _MIN_SIGMA)
    for a, s in sigmas.items():
        sig[acts == a] = s
    return Odometry(d, np.einsum("ti,ij->tij", sig ** 2, np.eye(3)), "vo")


# --------------------------------------------------------------------------------------------
# Correlated streams: the joint (action, VO) residual model, fitted on calibration tours
# --------------------------------------------------------------------------------------------

JOINT_FORMAT = "posenoise.smoothing.joint"
_MIN_SAMPLES = 20


@dataclass(frozen=True, eq=False)
class JointNoise:
    """The joint residual model of the two streams: per ``(action id, bumped)`` the mean ``(6,)`` and
    covariance ``(6, 6)`` of ``[action stream - true delta, VO - true delta]`` (delta coordinates,
    yaw wrapped), and how many steps it was fitted on."""

    stats: dict
    counts: dict
    noise: str = ""

    def lookup(self, action: int, bumped: bool):
        """The model of one step: its own key, else the action's pooled one, else None."""
        for key in ((int(action), bool(bumped)), (int(action), None)):
            if key in self.stats:
                return self.stats[key]
        return None


def _wrap6(r: np.ndarray) -> np.ndarray:
    r = np.array(r, dtype=np.float64)
    r[..., 2] = wrap_angle(r[..., 2])
    r[..., 5] = wrap_angle(r[..., 5])
    return r


def fit_joint_noise(actions: Sequence[np.ndarray], collided: Sequence[np.ndarray], action_deltas: Sequence[np.ndarray],
                    vo_deltas: Sequence[np.ndarray], true_deltas: Sequence[np.ndarray], *, noise: str = "",
                    min_samples: int = _MIN_SAMPLES) -> JointNoise:
    """Fit :class:`JointNoise` on calibration tours (lists of per-tour arrays, ``(T,)`` and ``(T, 3)``).

    A key with fewer than ``min_samples`` steps is left out; the action's pooled model (both bump
    states) stands in for it when that has enough."""
    acts = np.concatenate([np.asarray(a, dtype=np.int64).reshape(-1) for a in actions])
    hit = np.concatenate([np.asarray(c, dtype=bool).reshape(-1) for c in collided])
    true = np.concatenate(true_deltas)
    r = _wrap6(np.concatenate([np.concatenate(action_deltas) - true, np.concatenate(vo_deltas) - true], axis=1))
    stats, counts = {}, {}
    for a in sorted(set(acts.tolist())):
        for bumped in (False, True, None):
            sel = (acts == a) & ((hit == bumped) if bumped is not None else True)
            n = int(sel.sum())
            if n < max(min_samples, 7):
                continue
            x = r[sel]
            cov = np.cov(x, rowvar=False) + 1e-10 * np.eye(6)
            stats[(a, bumped)] = (x.mean(axis=0), cov)
            counts[(a, bumped)] = n
    if not stats:
        raise SmoothingError(f"joint noise: no (action, bump) key has {min_samples} calibration steps")
    return JointNoise(stats, counts, noise)


def fused_odometry(actions: np.ndarray, collided: np.ndarray | None, action: Odometry, vo_deltas: np.ndarray,
                   joint: JointNoise) -> Odometry:
    """One stream from the two, fused per step as the best linear unbiased estimate of one delta from
    two correlated measurements: with ``C`` the joint covariance and ``H = [I; I]``,
    ``Sigma = (H^T C^-1 H)^-1`` and ``delta = Sigma H^T C^-1 [z_action - m_action; z_vo - m_vo]``.
    A step without a fitted model keeps the action stream's delta and covariance."""
    acts = np.asarray(actions, dtype=np.int64).reshape(-1)
    hit = np.zeros(acts.size, bool) if collided is None else np.asarray(collided, dtype=bool).reshape(-1)
    v = np.asarray(vo_deltas, dtype=np.float64)
    if v.shape != action.deltas.shape or hit.shape != acts.shape or acts.size != action.steps:
        raise SmoothingError(f"fused odometry: {acts.size} actions, {action.steps} action deltas, VO {v.shape}, "
                             f"collided {hit.shape} do not match")
    H = np.vstack([np.eye(3), np.eye(3)])
    d, cov = action.deltas.copy(), action.covariances.copy()
    for t in range(acts.size):
        model = joint.lookup(acts[t], hit[t])
        if model is None:
            continue
        mean, C = model
        z = np.concatenate([action.deltas[t] - mean[:3], v[t] - mean[3:]])
        z[5] = d[t, 2] - mean[2] + wrap_angle(v[t, 2] - mean[5] - (d[t, 2] - mean[2]))  # same branch as z[2]
        Ci = np.linalg.inv(C)
        S = np.linalg.inv(H.T @ Ci @ H)
        d[t] = S @ H.T @ Ci @ z
        cov[t] = 0.5 * (S + S.T)
    d[:, 2] = wrap_angle(d[:, 2])
    return Odometry(d, cov, "actions + vo (joint)")


def joint_noise_path(models_dir: str | Path, noise) -> Path:
    """Where a VO model set keeps its joint-noise calibration for an actuation noise
    (:class:`~posenoise.noise.actuation.LoCoBotNoise`): ``<models_dir>/smoothing/<robot>-<ctrl>_<mult>.json``."""
    return Path(models_dir) / "smoothing" / f"{noise.robot}-{noise.controller}_{noise.multiplier:g}.json"


def save_joint_noise(joint: JointNoise, path: str | Path) -> Path:
    from posenoise._io import atomic_write_text

    rows = [{"action": a, "bumped": b, "steps": joint.counts[(a, b)], "mean": m.tolist(), "cov": c.tolist()}
            for (a, b), (m, c) in sorted(joint.stats.items(), key=lambda kv: (kv[0][0], str(kv[0][1])))]
    return atomic_write_text(path, json.dumps({"format": JOINT_FORMAT, "noise": joint.noise, "models": rows}, indent=1))


def load_joint_noise(path: str | Path) -> JointNoise:
    p = Path(path)
    try:
        doc = json.loads(p.read_text())
        if doc.get("format") != JOINT_FORMAT:
            raise ValueError("not a joint-noise file")
        stats, counts = {}, {}
        for r in doc["models"]:
            key = (int(r["action"]), r["bumped"] if r["bumped"] is None else bool(r["bumped"]))
            m, c = np.asarray(r["mean"], dtype=np.float64), np.asarray(r["cov"], dtype=np.float64)
            if m.shape != (6,) or c.shape != (6, 6) or not (np.isfinite(m).all() and np.isfinite(c).all()):
                raise ValueError("a model of the wrong shape")
            stats[key], counts[key] = (m, c), int(r["steps"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise SmoothingError(f"{p}: not a readable joint-noise calibration ({exc})") from None
    return JointNoise(stats, counts, str(doc.get("noise", "")))


def _check_streams(start: np.ndarray, streams: Sequence[Odometry]) -> tuple[np.ndarray, int]:
    s = np.asarray(start, dtype=np.float64)
    if s.shape != (3,) or not np.isfinite(s).all():
        raise SmoothingError(f"start must be one finite pose (3,). Got {s.shape}")
    if not streams:
        raise SmoothingError("smoothing needs at least one odometry stream")
    steps = {o.steps for o in streams}
    if len(steps) != 1:
        raise SmoothingError(f"the odometry streams have different lengths: {[o.steps for o in streams]}")
    return s, steps.pop()


# --------------------------------------------------------------------------------------------
# gtsam
# --------------------------------------------------------------------------------------------

_D = np.diag([1.0, -1.0, 1.0])  # our (x, z, yaw) <-> gtsam Pose2 (x, y, theta) = (x, -z, yaw)


def _local_to_world(poses: np.ndarray, cov_local_gtsam: np.ndarray) -> np.ndarray:
    """gtsam's local (tangent) Pose2 covariance at each pose -> world (x, z, yaw) covariance.

    gtsam's retraction moves the position by ``R_std(theta) xi_xy`` (first order), i.e. by
    ``R(yaw) D xi`` in our coordinates, and the heading by ``xi_theta``.
    """
    J = np.zeros((poses.shape[0], 3, 3))
    J[:, :2, :2] = rotation_2d(poses[:, 2]) @ _D[:2, :2]
    J[:, 2, 2] = 1.0
    return J @ cov_local_gtsam @ J.transpose(0, 2, 1)


def _delta_noise(delta: np.ndarray, cov: np.ndarray, robust: float | None):
    """A gtsam noise model for a Pose2 between-measurement ``delta`` (ours) of delta-coordinate
    covariance ``cov``: the error ``measured^-1 * predicted`` has its translation rotated by
    ``-yaw`` of the measured delta (first order), in gtsam's y = -z."""
    import gtsam

    J = np.eye(3)
    J[:2, :2] = _D[:2, :2] @ rotation_2d(-delta[2]) @ _D[:2, :2]
    c = J @ _D @ cov @ _D @ J.T
    gauss = gtsam.noiseModel.Gaussian.Covariance(0.5 * (c + c.T))
    if robust is None:
        return gauss
    return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(float(robust)), gauss)


def _pose2(p: np.ndarray):
    import gtsam

    return gtsam.Pose2(float(p[0]), float(-p[1]), float(p[2]))


def smooth_gtsam(start: np.ndarray, streams: Sequence[Odometry], *, method: str = "lm",
                 start_sigma: Sequence[float] = _START_SIGMA, robust: float | None = HUBER_K,
                 marginals: bool = True) -> Smoothed:
    """Smooth a tour with a gtsam Pose2 factor graph (module docstring).

    Args:
        start: ``(3,)`` the first pose (the prior's mean).
        streams: odometry streams of equal length ``T``; the first one gives the initial guess.
        method: ``"lm"`` (batch Levenberg-Marquardt) or ``"isam2"`` (incremental, one update per step).
        start_sigma: the prior's sigmas (m, m, rad).
        robust: the Huber threshold in sigmas, or None for plain Gaussian factors.
        marginals: compute the marginal covariances (else they are NaN).
    """
    import gtsam

    s, T = _check_streams(start, streams)
    if method not in ("lm", "isam2"):
        raise SmoothingError(f"unknown gtsam method {method!r}; expected 'lm' or 'isam2'")
    X = lambda t: gtsam.symbol("x", t)  # noqa: E731
    prior = gtsam.noiseModel.Diagonal.Sigmas(np.asarray(start_sigma, dtype=np.float64))
    guess = [s]
    for t in range(T):
        guess.append(compose(guess[-1], streams[0].deltas[t]))

    def factors(t: int) -> list:
        return [gtsam.BetweenFactorPose2(X(t), X(t + 1), _pose2(o.deltas[t]),
                                         _delta_noise(o.deltas[t], o.covariances[t], robust)) for o in streams]

    info: dict = {"steps": T, "streams": [o.name for o in streams], "robust_huber_k": robust}
    filtered = None
    if method == "lm":
        graph = gtsam.NonlinearFactorGraph()
        graph.add(gtsam.PriorFactorPose2(X(0), _pose2(s), prior))
        initial = gtsam.Values()
        initial.insert(X(0), _pose2(s))
        for t in range(T):
            for f in factors(t):
                graph.add(f)
            initial.insert(X(t + 1), _pose2(guess[t + 1]))
        params = gtsam.LevenbergMarquardtParams()
        params.setRelativeErrorTol(1e-10)
        params.setAbsoluteErrorTol(1e-12)
        params.setMaxIterations(100)
        opt = gtsam.LevenbergMarquardtOptimizer(graph, initial, params)
        result = opt.optimize()
        info.update(iterations=int(opt.iterations()), initial_error=float(graph.error(initial)),
                    final_error=float(graph.error(result)))
    else:
        ip = gtsam.ISAM2Params()
        ip.setRelinearizeThreshold(1e-5)  # relinearise every variable that moved (the default 0.1 stops early)
        ip.relinearizeSkip = 1
        isam = gtsam.ISAM2(ip)
        graph = gtsam.NonlinearFactorGraph()
        graph.add(gtsam.PriorFactorPose2(X(0), _pose2(s), prior))
        values = gtsam.Values()
        values.insert(X(0), _pose2(s))
        isam.update(graph, values)
        est = isam.calculateEstimate()
        filtered = [s]
        for t in range(T):
            graph = gtsam.NonlinearFactorGraph()
            for f in factors(t):
                graph.add(f)
            values = gtsam.Values()
            prev = est.atPose2(X(t))
            values.insert(X(t + 1), prev.compose(_pose2(streams[0].deltas[t])))
            isam.update(graph, values)
            est = isam.calculateEstimate()
            p = est.atPose2(X(t + 1))
            filtered.append(np.array([p.x(), -p.y(), p.theta()]))
        for _ in range(5):  # a few more relinearisations, as a batch solve would iterate
            isam.update()
        result = isam.calculateEstimate()
        filtered = np.stack(filtered)
        graph = isam.getFactorsUnsafe()
        info.update(final_error=float(graph.error(result)))
    poses = np.array([[p.x(), -p.y(), p.theta()] for p in (result.atPose2(X(t)) for t in range(T + 1))])
    if marginals:
        m = isam.marginalCovariance if method == "isam2" else gtsam.Marginals(graph, result).marginalCovariance
        local = np.stack([np.asarray(m(X(t))) for t in range(T + 1)])
        cov = _local_to_world(poses, local)
    else:
        cov = np.full((T + 1, 3, 3), np.nan)
    return Smoothed(poses, cov, "gtsam" if method == "lm" else "isam2", filtered, info)


# --------------------------------------------------------------------------------------------
# filterpy: EKF and UKF on the cloned state [pose t, pose t+1]
# --------------------------------------------------------------------------------------------


def _compose_jacobians(p: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``F = d(p + u)/dp`` and ``G = d(p + u)/du`` of the composition ``compose(p, u)``."""
    c, s = math.cos(p[2]), math.sin(p[2])
    # compose: xz = p_xz + R(yaw) u_xz with R = [[c, s], [-s, c]]; dR/dyaw = [[-s, c], [-c, -s]]
    F = np.eye(3)
    F[0, 2] = -s * u[0] + c * u[1]
    F[1, 2] = -c * u[0] - s * u[1]
    G = np.eye(3)
    G[:2, :2] = rotation_2d(p[2])
    return F, G


def _between_jacobian(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(3, 6)`` Jacobian of ``between(a, b)`` with respect to ``[a, b]``."""
    c, s = math.cos(a[2]), math.sin(a[2])
    dx, dz = b[0] - a[0], b[1] - a[1]
    Rt = rotation_2d(-a[2])  # between's xz = R(-yaw_a) (b - a)
    H = np.zeros((3, 6))
    H[:2, 0:2] = -Rt
    H[:2, 3:5] = Rt
    # d/dyaw_a of R(-yaw) v, R(-yaw) = [[c, -s], [s, c]]
    H[0, 2] = -s * dx - c * dz
    H[1, 2] = c * dx - s * dz
    H[2, 2], H[2, 5] = -1.0, 1.0
    return H


def _between_residual(z: np.ndarray, h: np.ndarray) -> np.ndarray:
    r = np.asarray(z, dtype=np.float64).reshape(-1) - np.asarray(h, dtype=np.float64).reshape(-1)
    r[2] = wrap_angle(r[2])
    return r


def filter_ekf(start: np.ndarray, streams: Sequence[Odometry], *,
               start_sigma: Sequence[float] = _START_SIGMA) -> Smoothed:
    """filterpy's EKF on the cloned state (module docstring); ``streams[0]`` predicts, the others update."""
    from filterpy.kalman import ExtendedKalmanFilter

    s, T = _check_streams(start, streams)
    ekf = ExtendedKalmanFilter(dim_x=6, dim_z=3)
    x, P = s.copy(), np.diag(np.square(np.asarray(start_sigma, dtype=np.float64)))
    poses, covs = [x.copy()], [P.copy()]
    for t in range(T):
        u, Q = streams[0].deltas[t], streams[0].covariances[t]
        F, G = _compose_jacobians(x, u)
        nxt = compose(x, u)
        ekf.x = np.concatenate([x, nxt]).reshape(6, 1)
        ekf.P = np.block([[P, P @ F.T], [F @ P, F @ P @ F.T + G @ Q @ G.T]])
        for o in streams[1:]:
            ekf.update(o.deltas[t].reshape(3, 1),
                       HJacobian=lambda xx: _between_jacobian(xx[:3, 0], xx[3:, 0]),
                       Hx=lambda xx: between(xx[:3, 0], xx[3:, 0]).reshape(3, 1),
                       R=o.covariances[t], residual=lambda a, b: _between_residual(a, b).reshape(3, 1))
        x = ekf.x[3:, 0].copy()
        x[2] = wrap_angle(x[2])
        P = 0.5 * (ekf.P[3:, 3:] + ekf.P[3:, 3:].T)
        poses.append(x.copy())
        covs.append(P.copy())
    p = np.stack(poses)
    return Smoothed(p, np.stack(covs), "ekf", p.copy(), {"steps": T, "streams": [o.name for o in streams]})


def _circular_mean(sigmas: np.ndarray, weights: np.ndarray, angles: Sequence[int]) -> np.ndarray:
    x = np.dot(weights, sigmas)
    for i in angles:
        x[i] = math.atan2(float(np.dot(weights, np.sin(sigmas[:, i]))), float(np.dot(weights, np.cos(sigmas[:, i]))))
    return x


def filter_ukf(start: np.ndarray, streams: Sequence[Odometry], *, start_sigma: Sequence[float] = _START_SIGMA,
               alpha: float = 0.1, beta: float = 2.0, kappa: float = 0.0) -> Smoothed:
    """filterpy's UKF on the cloned state (module docstring).

    The predict step maps ``[a, b] -> [b, compose(b, u)]`` through the sigma points (the old first
    slot is dropped) and adds the stream's covariance turned into the world by ``G`` at the mean;
    the update measures ``between(a, b)``. Angles are averaged on the circle.
    """
    from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

    s, T = _check_streams(start, streams)

    def residual_x(a, b):
        r = np.asarray(a, dtype=np.float64) - b
        r[2], r[5] = wrap_angle(r[2]), wrap_angle(r[5])
        return r

    points = MerweScaledSigmaPoints(6, alpha=alpha, beta=beta, kappa=kappa, subtract=residual_x)
    ukf = UnscentedKalmanFilter(
        dim_x=6, dim_z=3, dt=1.0, points=points,
        fx=lambda xx, dt, u: np.concatenate([xx[3:], compose(xx[3:], u)]),
        hx=lambda xx: between(xx[:3], xx[3:]),
        x_mean_fn=lambda sg, w: _circular_mean(sg, w, (2, 5)),
        z_mean_fn=lambda sg, w: _circular_mean(sg, w, (2,)),
        residual_x=residual_x, residual_z=_between_residual)
    P0 = np.diag(np.square(np.asarray(start_sigma, dtype=np.float64)))
    ukf.x = np.concatenate([s, s])
    ukf.P = np.block([[P0, np.zeros((3, 3))], [np.zeros((3, 3)), P0]])
    poses, covs = [s.copy()], [P0.copy()]
    for t in range(T):
        u, Q = streams[0].deltas[t], streams[0].covariances[t]
        _, G = _compose_jacobians(ukf.x[3:], u)
        ukf.Q = np.zeros((6, 6))
        ukf.Q[3:, 3:] = G @ Q @ G.T
        ukf.predict(u=u)
        for o in streams[1:]:
            ukf.update(o.deltas[t], R=o.covariances[t])
        ukf.P = 0.5 * (ukf.P + ukf.P.T)
        x = ukf.x[3:].copy()
        x[2] = wrap_angle(x[2])
        poses.append(x)
        covs.append(ukf.P[3:, 3:].copy())
    p = np.stack(poses)
    return Smoothed(p, np.stack(covs), "ukf", p.copy(), {"steps": T, "streams": [o.name for o in streams]})


def smooth(method: str, start: np.ndarray, streams: Sequence[Odometry], **kwargs) -> Smoothed:
    """Dispatch on ``method`` (one of :data:`SMOOTHERS`)."""
    if method == "gtsam":
        return smooth_gtsam(start, streams, method="lm", **kwargs)
    if method == "isam2":
        return smooth_gtsam(start, streams, method="isam2", **kwargs)
    if method == "ekf":
        return filter_ekf(start, streams, **kwargs)
    if method == "ukf":
        return filter_ukf(start, streams, **kwargs)
    raise SmoothingError(f"unknown smoother {method!r}; expected one of {', '.join(SMOOTHERS)}")


# --------------------------------------------------------------------------------------------
# Consistency
# --------------------------------------------------------------------------------------------


def nees(estimate: np.ndarray, covariances: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Normalised estimation error squared ``e^T P^-1 e`` per pose, ``e = truth - estimate`` (yaw
    wrapped); ``(N,)``. For a consistent estimator it is chi-square with 3 degrees of freedom."""
    e = np.asarray(truth, dtype=np.float64) - np.asarray(estimate, dtype=np.float64)
    e[..., 2] = wrap_angle(e[..., 2])
    return np.einsum("ni,ni->n", e, np.linalg.solve(covariances, e[..., None])[..., 0])


def nees_bounds(samples: int, dof: int = 3, *, confidence: float = 0.95) -> tuple[float, float]:
    """Two-sided bounds of the mean of ``samples`` independent chi-square(dof) NEES values."""
    from scipy.stats import chi2

    a = (1.0 - confidence) / 2.0
    return float(chi2.ppf(a, dof * samples) / samples), float(chi2.ppf(1.0 - a, dof * samples) / samples)

"""gtsam smoothers: a Pose2 factor graph per tour (a prior on the first pose, one
``BetweenFactorPose2`` per step and stream, Huber kernels), optimised in batch with
Levenberg-Marquardt (``method="lm"``) or grown one step at a time with iSAM2 (``method="isam2"``);
the marginal covariance of every pose is kept (``gtsam.Marginals``).

Gtsam's Pose2 is ``(x, -z, yaw)`` of ours (:func:`posenoise.geometry.to_gtsam_pose2`).
"""

from __future__ import annotations

from typing import Sequence

import gtsam
import numpy as np

from posenoise.geometry import compose, rotation_2d
from posenoise.robustness.smoothing.streams import START_SIGMA, Odometry, Smoothed, SmoothingError, check_streams

__all__ = ["HUBER_K", "smooth_gtsam"]

HUBER_K = 1.345  # the Huber threshold of 95 % efficiency on Gaussian data (in sigmas)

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
    J = np.eye(3)
    J[:2, :2] = _D[:2, :2] @ rotation_2d(-delta[2]) @ _D[:2, :2]
    c = J @ _D @ cov @ _D @ J.T
    gauss = gtsam.noiseModel.Gaussian.Covariance(0.5 * (c + c.T))
    if robust is None:
        return gauss
    return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(float(robust)), gauss)


def _pose2(p: np.ndarray):
    return gtsam.Pose2(float(p[0]), float(-p[1]), float(p[2]))


def smooth_gtsam(start: np.ndarray, streams: Sequence[Odometry], *, method: str = "lm",
                 start_sigma: Sequence[float] = START_SIGMA, robust: float | None = HUBER_K,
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
    s, T = check_streams(start, streams)
    if method not in ("lm", "isam2"):
        raise SmoothingError(f"unknown gtsam method {method!r}; expected 'lm' or 'isam2'")
    prior = gtsam.noiseModel.Diagonal.Sigmas(np.asarray(start_sigma, dtype=np.float64))

    def factors(t: int) -> list:
        return [gtsam.BetweenFactorPose2(_X(t), _X(t + 1), _pose2(o.deltas[t]),
                                         _delta_noise(o.deltas[t], o.covariances[t], robust)) for o in streams]

    info: dict = {"steps": T, "streams": [o.name for o in streams], "robust_huber_k": robust}
    filtered, isam = None, None
    if method == "lm":
        graph, result = _batch_lm(s, streams, prior, factors, info)
    else:
        isam, graph, result, filtered = _incremental(s, streams, prior, factors, info)
    poses = np.array([[p.x(), -p.y(), p.theta()] for p in (result.atPose2(_X(t)) for t in range(T + 1))])
    if marginals:
        m = isam.marginalCovariance if method == "isam2" else gtsam.Marginals(graph, result).marginalCovariance
        local = np.stack([np.asarray(m(_X(t))) for t in range(T + 1)])
        cov = _local_to_world(poses, local)
    else:
        cov = np.full((T + 1, 3, 3), np.nan)
    return Smoothed(poses, cov, "gtsam" if method == "lm" else "isam2", filtered, info)


def _X(t: int) -> int:
    """The key of pose ``t``."""
    return gtsam.symbol("x", t)


def _batch_lm(s: np.ndarray, streams: Sequence[Odometry], prior, factors, info: dict):
    """Levenberg-Marquardt on the whole graph, started from the first stream's dead reckoning;
    ``(graph, result)``."""
    T = streams[0].steps
    guess = [s]
    for t in range(T):
        guess.append(compose(guess[-1], streams[0].deltas[t]))
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose2(_X(0), _pose2(s), prior))
    initial = gtsam.Values()
    initial.insert(_X(0), _pose2(s))
    for t in range(T):
        for f in factors(t):
            graph.add(f)
        initial.insert(_X(t + 1), _pose2(guess[t + 1]))
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-10)
    params.setAbsoluteErrorTol(1e-12)
    params.setMaxIterations(100)
    opt = gtsam.LevenbergMarquardtOptimizer(graph, initial, params)
    result = opt.optimize()
    info.update(iterations=int(opt.iterations()), initial_error=float(graph.error(initial)),
                final_error=float(graph.error(result)))
    return graph, result


def _incremental(s: np.ndarray, streams: Sequence[Odometry], prior, factors, info: dict):
    """iSAM2, one update per step, then a few more relinearisations; ``(isam, graph, result,
    filtered (T + 1, 3))``, ``filtered`` each pose as it was when it was added."""
    T = streams[0].steps
    ip = gtsam.ISAM2Params()
    ip.setRelinearizeThreshold(1e-5)  # relinearise every variable that moved (the default 0.1 stops early)
    ip.relinearizeSkip = 1
    isam = gtsam.ISAM2(ip)
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose2(_X(0), _pose2(s), prior))
    values = gtsam.Values()
    values.insert(_X(0), _pose2(s))
    isam.update(graph, values)
    est = isam.calculateEstimate()
    filtered = [s]
    for t in range(T):
        graph = gtsam.NonlinearFactorGraph()
        for f in factors(t):
            graph.add(f)
        values = gtsam.Values()
        prev = est.atPose2(_X(t))
        values.insert(_X(t + 1), prev.compose(_pose2(streams[0].deltas[t])))
        isam.update(graph, values)
        est = isam.calculateEstimate()
        p = est.atPose2(_X(t + 1))
        filtered.append(np.array([p.x(), -p.y(), p.theta()]))
    for _ in range(5):  # a few more relinearisations, as a batch solve would iterate
        isam.update()
    result = isam.calculateEstimate()
    graph = isam.getFactorsUnsafe()
    info.update(final_error=float(graph.error(result)))
    return isam, graph, result, np.stack(filtered)

"""filterpy's EKF and UKF on a cloned state ``[pose t, pose t+1]`` (stochastic cloning): the first
stream predicts pose ``t+1`` from pose ``t``, every other stream updates with the relative measurement
``between(pose t, pose t+1)``; pose ``t`` is then marginalised out.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter, MerweScaledSigmaPoints, UnscentedKalmanFilter

from posenoise.geometry import between, compose, rotation_2d, wrap_angle
from posenoise.robustness.smoothing.streams import START_SIGMA, Odometry, Smoothed, check_streams

__all__ = ["filter_ekf", "filter_ukf"]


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
               start_sigma: Sequence[float] = START_SIGMA) -> Smoothed:
    """filterpy's EKF on the cloned state (module docstring); ``streams[0]`` predicts, the others update."""
    s, T = check_streams(start, streams)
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


def filter_ukf(start: np.ndarray, streams: Sequence[Odometry], *, start_sigma: Sequence[float] = START_SIGMA,
               alpha: float = 0.1, beta: float = 2.0, kappa: float = 0.0) -> Smoothed:
    """filterpy's UKF on the cloned state (module docstring).

    The predict step maps ``[a, b] -> [b, compose(b, u)]`` through the sigma points (the old first
    slot is dropped) and adds the stream's covariance turned into the world by ``G`` at the mean;
    the update measures ``between(a, b)``. Angles are averaged on the circle.
    """
    s, T = check_streams(start, streams)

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


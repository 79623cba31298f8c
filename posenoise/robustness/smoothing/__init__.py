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

The two streams are not independent (a VO trained on noisy pairs partly predicts the actuation
model's mean motion): :mod:`~posenoise.robustness.smoothing.fusion` fits their joint residual model on
calibration tours and fuses them into one stream; the smoothed pose sources use it when a calibration
is stored beside the VO models, and otherwise take the two streams as independent.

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

from typing import Sequence

import numpy as np

from posenoise.robustness.smoothing.fusion import (JOINT_FORMAT, JointNoise, fit_joint_noise, fused_odometry,
                                                   joint_noise_path, load_joint_noise, save_joint_noise)
from posenoise.robustness.smoothing.graph import HUBER_K, smooth_gtsam
from posenoise.robustness.smoothing.kalman import filter_ekf, filter_ukf
from posenoise.robustness.smoothing.nees import nees, nees_bounds
from posenoise.robustness.smoothing.streams import (START_SIGMA, Odometry, Smoothed, SmoothingError, action_odometry,
                                                    vo_odometry, vo_sigmas)

__all__ = ["SmoothingError", "SMOOTHERS", "Odometry", "Smoothed", "action_odometry", "vo_odometry", "vo_sigmas",
           "JointNoise", "fit_joint_noise", "fused_odometry", "joint_noise_path", "save_joint_noise",
           "load_joint_noise", "JOINT_FORMAT", "smooth_gtsam", "filter_ekf", "filter_ukf", "smooth", "nees",
           "nees_bounds", "HUBER_K", "START_SIGMA"]

SMOOTHERS = ("gtsam", "isam2", "ekf", "ukf")


def smooth(method: str, start: np.ndarray, streams: Sequence[Odometry], *,
           start_sigma: Sequence[float] = START_SIGMA, robust: float | None = HUBER_K) -> Smoothed:
    """Smooth one tour with ``method`` (one of :data:`SMOOTHERS`).

    Args:
        method: ``gtsam`` (batch Levenberg-Marquardt), ``isam2`` (incremental), ``ekf`` or ``ukf``.
        start: ``(3,)`` the first pose ``(x, z, yaw)`` (the prior's mean).
        streams: odometry streams of equal length ``T``; the first one predicts / gives the initial guess.
        start_sigma: the prior's sigmas (m, m, rad).
        robust: the gtsam smoothers' Huber threshold in sigmas, or None for Gaussian factors (the
            filters have no robust kernel and ignore it).
    """
    if method == "gtsam":
        return smooth_gtsam(start, streams, method="lm", start_sigma=start_sigma, robust=robust)
    if method == "isam2":
        return smooth_gtsam(start, streams, method="isam2", start_sigma=start_sigma, robust=robust)
    if method == "ekf":
        return filter_ekf(start, streams, start_sigma=start_sigma)
    if method == "ukf":
        return filter_ukf(start, streams, start_sigma=start_sigma)
    raise SmoothingError(f"unknown smoother {method!r}; expected one of {', '.join(SMOOTHERS)}")

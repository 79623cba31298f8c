"""Consistency of a smoother's covariances: the normalised estimation error squared (NEES)."""

from __future__ import annotations

import numpy as np
from scipy.stats import chi2

from posenoise.geometry import wrap_angle

__all__ = ["nees", "nees_bounds"]


def nees(estimate: np.ndarray, covariances: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Normalised estimation error squared ``e^T P^-1 e`` per pose, ``e = truth - estimate`` (yaw
    wrapped); ``(N,)``. For a consistent estimator it is chi-square with 3 degrees of freedom."""
    e = np.asarray(truth, dtype=np.float64) - np.asarray(estimate, dtype=np.float64)
    e[..., 2] = wrap_angle(e[..., 2])
    return np.einsum("ni,ni->n", e, np.linalg.solve(covariances, e[..., None])[..., 0])


def nees_bounds(samples: int, dof: int = 3, *, confidence: float = 0.95) -> tuple[float, float]:
    """Two-sided bounds of the mean of ``samples`` independent chi-square(dof) NEES values."""
    a = (1.0 - confidence) / 2.0
    return float(chi2.ppf(a, dof * samples) / samples), float(chi2.ppf(1.0 - a, dof * samples) / samples)


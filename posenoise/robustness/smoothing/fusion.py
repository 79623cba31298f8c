"""Correlated streams: the joint (action, VO) residual model, fitted on calibration tours.

The two streams are not independent: a VO trained on noisy pairs partly predicts the actuation
model's mean motion, so its error follows the actuation error (measured per-step correlation
0.4-1.0). :func:`fit_joint_noise` fits the joint residual model of both streams on calibration tours
(per action and bump state: the mean and the 6 x 6 covariance of both residuals) and
:func:`fused_odometry` turns the two into one stream, the best linear unbiased estimate of each step
with its covariance. The smoothed pose sources use it when a calibration is stored beside the VO
models (:func:`joint_noise_path`; ``posenoise experiment calibrate``, and ``reproduce`` makes one).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from posenoise._io import atomic_write_text
from posenoise.geometry import wrap_angle
from posenoise.robustness.smoothing.streams import Odometry, SmoothingError

__all__ = ["JOINT_FORMAT", "JointNoise", "fit_joint_noise", "fused_odometry", "joint_noise_path", "save_joint_noise",
           "load_joint_noise"]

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


def joint_noise_path(models_dir: str | Path, noise, *, tta: bool | str = False) -> Path:
    """Where a VO model set keeps its joint-noise calibration for an actuation noise
    (:class:`~posenoise.noise.actuation.LoCoBotNoise`): ``<models_dir>/smoothing/<robot>-<ctrl>_<mult>.json``;
    with ``tta`` (the set predicting with test-time augmentation, whose residuals differ) ``..._<mult>+tta.json``,
    ``..._<mult>+tta-swap.json`` with the swap alone (``tta="swap"``)."""
    suffix = {False: "", True: "+tta", "swap": "+tta-swap"}[tta]
    stem = f"{noise.robot}-{noise.controller}_{noise.multiplier:g}{suffix}"
    return Path(models_dir) / "smoothing" / f"{stem}.json"


def save_joint_noise(joint: JointNoise, path: str | Path) -> Path:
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

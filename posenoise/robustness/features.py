"""Egocentric features for the scene memory: one interface, two sources (ANCHORS.md section 5).

    oracle    one-hot of the rendered semantic labels (13 classes, 0 = void), optionally corrupted:
              with ``label_noise = p`` each pixel's label is, with probability p, replaced by one
              drawn uniformly from the 12 other classes. The upper bound of a learned encoder.
    learned   the last-layer features of an RGB-D encoder-decoder trained on simulator frames
              (SMNet projects RedNet's 64-d features; RedNet's weights cannot be downloaded here).

Both give ``(T, C, H, W)`` float32 at the frames' resolution, ready for
:func:`posenoise.robustness.memory.build_memory`.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from posenoise.datasets.scenes import NUM_CLASSES
from posenoise.errors import PosenoiseError

__all__ = ["FeatureError", "FEATURE_SOURCES", "oracle_features", "corrupt_labels"]

FEATURE_SOURCES = ("oracle", "learned")


class FeatureError(PosenoiseError, ValueError):
    """Frames or options egocentric features cannot be made from."""


def corrupt_labels(semantic: np.ndarray, rate: float, rng: np.random.Generator,
                   num_classes: int = NUM_CLASSES) -> np.ndarray:
    """Each pixel's label replaced, with probability ``rate``, by a uniform draw from the other classes."""
    if not 0.0 <= rate <= 1.0:
        raise FeatureError(f"label_noise must lie in [0, 1]. Got {rate}")
    sem = np.asarray(semantic)
    if rate == 0.0:
        return sem.copy()
    flip = rng.random(sem.shape) < rate
    # a uniform other class: add 1..K-1 modulo K
    shift = rng.integers(1, num_classes, size=sem.shape)
    out = sem.astype(np.int64)
    out[flip] = (out[flip] + shift[flip]) % num_classes
    return out.astype(sem.dtype)


def oracle_features(semantic: np.ndarray, *, label_noise: float = 0.0, rng: np.random.Generator | None = None,
                    num_classes: int = NUM_CLASSES) -> Tensor:
    """``(T, H, W)`` labels -> ``(T, num_classes, H, W)`` float32 one-hot (see the module docstring).

    Args:
        semantic: rendered labels 0..num_classes-1.
        label_noise: corruption rate p in [0, 1]; needs ``rng`` when > 0.
    """
    sem = np.asarray(semantic)
    if sem.ndim != 3:
        raise FeatureError(f"semantic frames must be (T, H, W). Got shape {sem.shape}")
    if sem.size and (sem.min() < 0 or sem.max() >= num_classes):
        raise FeatureError(f"labels must lie in [0, {num_classes}). Got {sem.min()}..{sem.max()}")
    if label_noise:
        if rng is None:
            raise FeatureError("label_noise > 0 needs an rng (numpy Generator)")
        sem = corrupt_labels(sem, label_noise, rng, num_classes)
    lab = torch.from_numpy(sem.astype(np.int64))
    return torch.nn.functional.one_hot(lab, num_classes).permute(0, 3, 1, 2).to(torch.float32).contiguous()

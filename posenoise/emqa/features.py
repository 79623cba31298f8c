"""Egocentric features for the scene memory: one interface, two sources (SMNet, Cartillier et al. AAAI 2021).

    oracle    one-hot of the rendered semantic labels (13 classes, 0 = void), optionally corrupted:
              with ``label_noise = p`` each pixel's label is, with probability p, replaced by one
              drawn uniformly from the 12 other classes. The upper bound of a learned encoder.
    learned   the last-layer features of an RGB-D encoder-decoder trained on simulator frames
              (SMNet projects RedNet's 64-d features; RedNet's weights cannot be downloaded here).

Both give ``(T, C, H, W)`` float32 at the frames' resolution, ready for
:func:`posenoise.emqa.memory.build_memory`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from posenoise.datasets.scenes import NUM_CLASSES
from posenoise.errors import PosenoiseError

__all__ = ["FeatureError", "FEATURE_SOURCES", "oracle_features", "corrupt_labels", "ego_input", "EgoEncoder",
           "learned_features", "save_ego_model", "load_ego_model", "EGO_FORMAT", "EGO_VERSION"]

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


# --------------------------------------------------------------------------------------------
# The learned source: an RGB-D encoder-decoder trained on simulator frames
# --------------------------------------------------------------------------------------------

EGO_FORMAT = "posenoise.ego.model"
EGO_VERSION = 1


def ego_input(rgb: np.ndarray, depth: np.ndarray) -> Tensor:
    """``(T, H, W, 3)`` uint8 and ``(T, H, W)`` depth (m) -> ``(T, 4, H, W)`` float32: RGB / 255 and
    depth / 10 m clipped to [0, 1] (0 where invalid), as the VO input's channels."""
    from posenoise.datasets.vo_pairs import DEPTH_NORM_M

    rgb, depth = np.asarray(rgb), np.asarray(depth)
    if rgb.ndim != 4 or rgb.shape[-1] != 3 or depth.shape != rgb.shape[:3]:
        raise FeatureError(f"need (T, H, W, 3) RGB and (T, H, W) depth. Got {rgb.shape} and {depth.shape}")
    x = np.empty((rgb.shape[0], 4, *rgb.shape[1:3]), np.float32)
    x[:, :3] = np.moveaxis(rgb, -1, 1) / np.float32(255.0)
    d = np.nan_to_num(depth.astype(np.float32) / np.float32(DEPTH_NORM_M), nan=0.0, posinf=0.0, neginf=0.0)
    x[:, 3] = np.clip(d, 0.0, 1.0)
    return torch.from_numpy(x)


def _conv2(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=1, bias=False), nn.GroupNorm(min(8, cout), cout),
                         nn.ReLU(inplace=True), nn.Conv2d(cout, cout, 3, padding=1, bias=False),
                         nn.GroupNorm(min(8, cout), cout), nn.ReLU(inplace=True))


class EgoEncoder(nn.Module):
    """A U-Net over RGB-D (4 channels) at the frames' resolution, ``levels`` (3 or 4) deep: widths
    ``w, 2w, 4w (, 8w)``; the decoder's last layer has ``feature_dim`` channels (the features projected
    into the memory, as SMNet projects RedNet's last layer), then a 1x1 conv to ``num_classes`` logits.

    ``forward(x (B, 4, H, W)) -> (features (B, feature_dim, H, W), logits (B, num_classes, H, W))``;
    H and W must be divisible by ``2 ** (levels - 1)``.
    """

    def __init__(self, feature_dim: int = 64, *, base_width: int = 32, num_classes: int = NUM_CLASSES,
                 levels: int = 3) -> None:
        super().__init__()
        if levels not in (3, 4):
            raise FeatureError(f"the encoder has 3 or 4 levels. Got {levels!r}")
        w = base_width
        self.feature_dim, self.base_width, self.num_classes, self.levels = feature_dim, base_width, num_classes, levels
        self.enc1, self.enc2, self.enc3 = _conv2(4, w), _conv2(w, 2 * w), _conv2(2 * w, 4 * w)
        if levels == 4:
            self.enc4 = _conv2(4 * w, 8 * w)
            self.up3 = nn.ConvTranspose2d(8 * w, 4 * w, 2, stride=2)
            self.dec3 = _conv2(8 * w, 4 * w)
        self.up2 = nn.ConvTranspose2d(4 * w, 2 * w, 2, stride=2)
        self.dec2 = _conv2(4 * w, 2 * w)
        self.up1 = nn.ConvTranspose2d(2 * w, w, 2, stride=2)
        self.dec1 = _conv2(2 * w, feature_dim)
        self.classifier = nn.Conv2d(feature_dim, num_classes, 1)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        k = 2 ** (self.levels - 1)
        if x.ndim != 4 or x.shape[1] != 4 or x.shape[2] % k or x.shape[3] % k:
            raise FeatureError(f"the encoder takes (B, 4, H, W) RGB-D with H, W divisible by {k}. Got {tuple(x.shape)}")
        e1 = self.enc1(x)
        e2 = self.enc2(F.max_pool2d(e1, 2))
        e3 = self.enc3(F.max_pool2d(e2, 2))
        if self.levels == 4:
            e3 = self.dec3(torch.cat([self.up3(self.enc4(F.max_pool2d(e3, 2))), e3], 1))
        d2 = self.dec2(torch.cat([self.up2(e3), e2], 1))
        feats = self.dec1(torch.cat([self.up1(d2), e1], 1))
        return feats, self.classifier(feats)


@torch.no_grad()
def learned_features(model: EgoEncoder, rgb: np.ndarray, depth: np.ndarray, *, batch_size: int = 32,
                     with_labels: bool = False):
    """``(T, feature_dim, H, W)`` features of the frames (eval mode); with ``with_labels`` also the
    encoder's own per-pixel argmax labels ``(T, H, W)`` uint8 (the EgoSemSeg baseline projects them).
    The encoder runs where its weights are (a GPU when moved there); the features come back on the CPU."""
    model.eval()
    x = ego_input(rgb, depth)
    dev = next(model.parameters()).device
    feats, labels = [], []
    for s in range(0, x.shape[0], batch_size):
        f, logits = model(x[s:s + batch_size].to(dev))
        feats.append(f.cpu())
        labels.append(logits.argmax(1).to(torch.uint8).cpu())
    out = torch.cat(feats)
    return (out, torch.cat(labels).numpy()) if with_labels else out


def save_ego_model(model: EgoEncoder, path, *, image_hw: tuple[int, int], epochs: int) -> Path:
    from posenoise.vo.checkpoints import save_archive

    return save_archive({"format": EGO_FORMAT, "version": EGO_VERSION, "feature_dim": model.feature_dim,
                         "base_width": model.base_width, "num_classes": model.num_classes, "levels": model.levels,
                         "image_hw": list(image_hw), "epochs": int(epochs), "state_dict": model.state_dict()}, path)


def load_ego_model(path, *, feature_dim: int | None = None) -> tuple[EgoEncoder, dict]:
    """Load an encoder file; :class:`FeatureError` naming the file when it cannot be used."""
    from posenoise.vo.checkpoints import VOCheckpointError, load_archive

    try:
        rec = load_archive(path, fmt=EGO_FORMAT, version=EGO_VERSION, what="egocentric encoder")
    except VOCheckpointError as exc:
        raise FeatureError(str(exc)) from None
    if feature_dim is not None and rec["feature_dim"] != feature_dim:
        raise FeatureError(f"{path}: an encoder of {rec['feature_dim']}-d features; this run expects {feature_dim}-d "
                           f"(memory.feature_dim)")
    model = EgoEncoder(rec["feature_dim"], base_width=rec["base_width"], num_classes=rec["num_classes"],
                       levels=rec.get("levels", 3))
    try:
        model.load_state_dict(rec["state_dict"])
    except (RuntimeError, KeyError) as exc:
        raise FeatureError(f"{path}: the weights do not fit the encoder ({str(exc).splitlines()[0]})") from None
    return model.eval(), rec

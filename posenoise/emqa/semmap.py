"""Semantic top-down maps from the scene memory: SMNet's decoder and the EgoSemSeg baseline
(SMNet, Cartillier et al. AAAI 2021).

    SMNetDecoder     Conv7x7 D->128, Conv3x3 128->64, 64->48, 48->48 (each BatchNorm + ReLU),
                     Conv1x1 48->13: per-cell class logits from the memory ``(B, D, rows, cols)``.
    SemanticMapper   the memory update (GRU by default, SMNet) and the decoder, trained end to end:
                     features + projection -> memory -> logits.
    semmap_loss      cross-entropy over the observed cells only.
    egosemseg_map    the baseline without a memory: each frame's egocentric labels projected
                     directly (highest point per cell and frame, as the memory); a cell takes the
                     label it got most often over the frames (ties: the smallest label). Our
                     reading of SMNet's "EgoSemSeg", whose aggregation rule SMNet does not spell out.

Metrics (:mod:`posenoise.metrics`): one confusion matrix pooled over the test houses' observed
cells -> mIoU (13 classes, void included, nanmean), accuracy, and boundary F1 over classes 1..12.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from posenoise.datasets.scenes import NUM_CLASSES
from posenoise.emqa.memory import Projection, SceneMemory, build_memory
from posenoise.errors import PosenoiseError

__all__ = ["SemmapError", "SMNetDecoder", "SemanticMapper", "semmap_loss", "egosemseg_map"]


class SemmapError(PosenoiseError, ValueError):
    """Inputs a semantic map cannot be made from: channels, shapes, labels."""


def _cbr(cin: int, cout: int, k: int) -> list[nn.Module]:
    return [nn.Conv2d(cin, cout, k, padding=k // 2, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)]


class SMNetDecoder(nn.Module):
    """``(B, D, rows, cols)`` memory -> ``(B, num_classes, rows, cols)`` logits (SMNet's decoder).

    ``width`` scales its channels: ``width, width / 2, 3 width / 8, 3 width / 8`` (SMNet's 128, 64, 48,
    48 at the default 128); a narrower decoder is what makes 2 cm maps affordable on a laptop."""

    def __init__(self, memory_dim: int, num_classes: int = NUM_CLASSES, *, width: int = 128) -> None:
        super().__init__()
        if isinstance(width, bool) or not isinstance(width, int) or width < 8 or width % 8:
            raise SemmapError(f"the decoder width must be a positive multiple of 8. Got {width!r}")
        self.memory_dim, self.width = memory_dim, width
        a, b, c = width, width // 2, 3 * width // 8
        self.net = nn.Sequential(*_cbr(memory_dim, a, 7), *_cbr(a, b, 3), *_cbr(b, c, 3), *_cbr(c, c, 3),
                                 nn.Conv2d(c, num_classes, 1))

    def forward(self, memory: Tensor) -> Tensor:
        if memory.ndim != 4 or memory.shape[1] != self.memory_dim:
            raise SemmapError(f"the decoder takes (B, {self.memory_dim}, rows, cols) memories. Got {tuple(memory.shape)}")
        return self.net(memory)


class SemanticMapper(nn.Module):
    """Memory update + decoder (module docstring).

    Args:
        feature_dim: C, channels of the egocentric features.
        memory_dim: D of the GRU state (``update="gru"``); for ``mean`` / ``max`` D = C.
        update: ``"gru"``, ``"mean"`` or ``"max"`` (:func:`posenoise.emqa.memory.build_memory`).
        cell_size_m: the map cell size the model is trained for; :meth:`forward` refuses
            projections at another one.
        decoder_width: the :class:`SMNetDecoder`'s width (128: SMNet's).
    """

    def __init__(self, feature_dim: int, memory_dim: int, *, update: str = "gru", cell_size_m: float,
                 num_classes: int = NUM_CLASSES, decoder_width: int = 128) -> None:
        super().__init__()
        self.feature_dim, self.update, self.cell_size_m = feature_dim, update, float(cell_size_m)
        self.gru = nn.GRUCell(feature_dim, memory_dim) if update == "gru" else None
        self.memory_dim = memory_dim if update == "gru" else feature_dim
        self.decoder = SMNetDecoder(self.memory_dim, num_classes, width=decoder_width)
        self.decoder_width = decoder_width

    def memory(self, features: Tensor, projection: Projection, *, segments: int = 20) -> SceneMemory:
        """The memory of one tour (differentiable through the GRU)."""
        if abs(projection.map_frame.cell_size_m - self.cell_size_m) > 1e-9:
            raise SemmapError(f"this model was trained on {self.cell_size_m} m cells; the memory is built at "
                              f"{projection.map_frame.cell_size_m} m (build it at the model's cell size)")
        if features.ndim not in (2, 4) or features.shape[1] != self.feature_dim:  # (T, C, H, W) or selected (M, C)
            raise SemmapError(f"this model takes {self.feature_dim}-d features. Got shape {tuple(features.shape)}")
        return build_memory(features, projection, update=self.update, gru=self.gru, segments=segments)

    def forward(self, features: Tensor, projection: Projection) -> tuple[Tensor, SceneMemory]:
        """``(logits (num_classes, rows, cols), memory)`` of one tour."""
        mem = self.memory(features, projection)
        return self.decoder(mem.features[None])[0], mem


def semmap_loss(logits: Tensor, gt: Tensor, observed: Tensor) -> Tensor:
    """Mean cross-entropy over the observed cells (``logits (K, rows, cols)``, ``gt (rows, cols)`` int)."""
    if logits.ndim != 3 or tuple(logits.shape[1:]) != tuple(gt.shape) or tuple(gt.shape) != tuple(observed.shape):
        raise SemmapError(f"logits (K, rows, cols), GT and observed mask (rows, cols) must agree. Got "
                          f"{tuple(logits.shape)}, {tuple(gt.shape)}, {tuple(observed.shape)}")
    if not observed.any():
        return logits.sum() * 0.0
    return F.cross_entropy(logits[:, observed].T, gt[observed].long())


def egosemseg_map(labels: "np.ndarray | Tensor", projection: Projection, num_classes: int = NUM_CLASSES) -> Tensor:
    """``(rows, cols)`` int64 map of the egocentric labels projected directly (module docstring); 0 where
    unobserved. ``labels``: the frames' ``(T, H, W)``, or ``(M,)`` one per row of ``projection``."""
    lab = labels if isinstance(labels, Tensor) else torch.from_numpy(np.ascontiguousarray(labels))
    t, (h, w) = projection.num_frames, projection.image_hw
    if lab.ndim == 1 and lab.shape[0] == len(projection):  # already one label per (frame, cell): an episode's
        per = lab.long()
    elif tuple(lab.shape) == (t, h, w):
        per = lab.reshape(t, h * w)[projection.frame, projection.pixel].long()
    else:
        raise SemmapError(f"labels must be ({t}, {h}, {w}) frames or ({len(projection)},) selected labels for this "
                          f"projection. Got {tuple(lab.shape)}")
    mf = projection.map_frame
    ncells = mf.rows * mf.cols
    if per.numel() and (per.min() < 0 or per.max() >= num_classes):
        raise SemmapError(f"labels must lie in [0, {num_classes})")
    votes = torch.bincount(projection.cell * num_classes + per, minlength=ncells * num_classes).reshape(ncells, num_classes)
    out = votes.argmax(dim=1)  # first maximum: the smallest label among ties
    return out.reshape(mf.rows, mf.cols)

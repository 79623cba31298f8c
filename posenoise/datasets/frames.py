"""Rendered frames stacked (:class:`Frames`): what :meth:`posenoise.datasets.render.Renderer.render_many`
returns and a tour's frames are (:func:`posenoise.datasets.tours.render_tour`), in a module of their
own so that code reading frames does not import the renderer's compiled kernels."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Frames"]


@dataclass(frozen=True, eq=False)
class Frames:
    """Rendered frames stacked: ``rgb (N, H, W, 3) uint8``, ``depth (N, H, W) float32`` metres,
    ``semantic (N, H, W) uint8``, ``instance (N, H, W) int32`` (:meth:`Renderer.render_many`; a
    tour's frames, :func:`posenoise.datasets.tours.render_tour`)."""

    rgb: np.ndarray
    depth: np.ndarray
    semantic: np.ndarray
    instance: np.ndarray

    def __len__(self) -> int:
        return int(self.rgb.shape[0])

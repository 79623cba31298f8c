"""Real frames adapted to a model trained in simulation: the ``focal`` and ``stretch`` modes of
:func:`adapt_frames` (the Sim2Real package docstring explains both)."""

from __future__ import annotations

import logging
import math
from pathlib import Path

import cv2
import numpy as np
import yaml

from posenoise.datasets.tum import TumCamera
from posenoise.errors import PosenoiseError

logger = logging.getLogger(__name__)


__all__ = ["ADAPT_MODES", "Sim2RealError", "adapt_frames", "training_hfov"]


ADAPT_MODES = ("focal", "stretch")


class Sim2RealError(PosenoiseError, ValueError):
    """Inputs the Sim2Real check cannot run on (too few frames, models that do not fit)."""


def adapt_frames(rgb: np.ndarray, depth: np.ndarray, camera: TumCamera, out_hw: tuple[int, int], *,
                 hfov_deg: float = 90.0, mode: str = "focal") -> tuple[np.ndarray, np.ndarray, tuple]:
    """Resample ``(N, H, W, 3)`` / ``(N, H, W)`` real frames for a model (module docstring).

    Returns ``(rgb (N, h, w, 3) uint8, depth (N, h, w) float32, (fx, fy, cx, cy))``, the
    intrinsics of the output in OpenCV's convention.
    """
    if mode not in ADAPT_MODES:
        raise Sim2RealError(f"the frame adaptation must be one of {', '.join(ADAPT_MODES)}. Got {mode!r}")
    h, w = (int(x) for x in out_hw)
    n = rgb.shape[0]
    out_rgb = np.zeros((n, h, w, 3), np.uint8)
    out_depth = np.zeros((n, h, w), np.float32)
    if mode == "stretch":
        for i in range(n):
            out_rgb[i] = cv2.resize(rgb[i], (w, h), interpolation=cv2.INTER_AREA)
            out_depth[i] = cv2.resize(depth[i], (w, h), interpolation=cv2.INTER_NEAREST_EXACT)
        sx, sy = w / camera.width, h / camera.height
        return out_rgb, out_depth, (camera.fx * sx, camera.fy * sy, (camera.cx + 0.5) * sx - 0.5,
                                    (camera.cy + 0.5) * sy - 0.5)
    f = (w / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
    cx_o, cy_o = w / 2.0 - 0.5, h / 2.0 - 0.5
    v, u = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing="ij")
    # the real pixel that sees the output pixel's ray
    u_t = camera.cx + (u - cx_o) * camera.fx / f
    v_t = camera.cy + (v - cy_o) * camera.fy / f
    scale = f / camera.fx
    sw, sh = max(1, round(camera.width * scale)), max(1, round(camera.height * scale))
    u_s = ((u_t + 0.5) * sw / camera.width - 0.5).astype(np.float32)
    v_s = ((v_t + 0.5) * sh / camera.height - 0.5).astype(np.float32)
    inside = (u_t > -0.5) & (u_t < camera.width - 0.5) & (v_t > -0.5) & (v_t < camera.height - 0.5)
    ui, vi = np.rint(u_t).astype(np.int64).clip(0, camera.width - 1), np.rint(v_t).astype(np.int64).clip(0, camera.height - 1)
    for i in range(n):
        small = cv2.resize(rgb[i], (sw, sh), interpolation=cv2.INTER_AREA)
        # replicate, not zeros: the outermost real pixels keep their colour (the mask zeroes beyond)
        out_rgb[i] = cv2.remap(small, u_s, v_s, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        out_depth[i] = np.where(inside, depth[i][vi, ui], 0.0)
    out_rgb[:, ~inside] = 0
    return out_rgb, out_depth, (f, f, cx_o, cy_o)


def training_hfov(cfg: Path, keys: tuple[str, ...]) -> float:
    """The horizontal field of view a model was trained with, from its run's ``config.yaml``
    (``keys``: the path to it); 90 degrees (every profile's camera) where the file does not say."""
    try:
        node = yaml.safe_load(cfg.read_text()) if cfg.is_file() else None
        for k in keys:
            node = (node or {}).get(k)
        if node is None:
            logger.info("%s: no %s; the frames are adapted for a 90-degree camera", cfg, ".".join(keys))
            return 90.0
        return float(node)
    except (OSError, yaml.YAMLError, TypeError, ValueError, AttributeError):
        logger.warning("%s: unreadable; the frames are adapted for a 90-degree camera", cfg)
        return 90.0

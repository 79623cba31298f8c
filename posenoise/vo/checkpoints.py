"""VO checkpoints: one file per trained model, plus the resumable training state of a run.

Files are ``torch.save`` archives of plain containers (dicts, lists, strings, numbers, tensors), so
they load with ``torch.load(..., weights_only=True)``: no pickled code runs on load. They are written
atomically (temporary file + rename), so a kill never leaves a half-written checkpoint behind.

A *model file* (``model.pt``; ``left.pt`` / ``right.pt`` after the joint stage)::

    {"format": "posenoise.vo.model", "version": 1,
     "action": "forward" | "left" | "right", "spec": "emqa" | "pointnav",
     "input_hw": [H, W], "base_width": 32, "predict_logvar": bool,
     "actuation_noise": "ILQR:1.0" | None, "epochs": int,
     "state_dict": {...}}        # weights and the RunningNormalizer's mean / var / count

:func:`load_model` checks all of it and raises :class:`VOCheckpointError` (exit 2 from the CLI)
naming the file: missing, truncated or not a torch archive, another format or version, another
action or input size than the caller asked for, or weights that do not fit the model.
"""

from __future__ import annotations

import io
import os
import pickle
import zipfile
from pathlib import Path
from typing import Any

import torch

from posenoise._io import atomic_write_bytes
from posenoise.vo.model import VOError, VOModel

__all__ = ["VOCheckpointError", "MODEL_FORMAT", "MODEL_VERSION", "STATE_FORMAT", "STATE_VERSION",
           "save_archive", "load_archive", "model_record", "save_model", "load_model"]

MODEL_FORMAT = "posenoise.vo.model"
MODEL_VERSION = 1
STATE_FORMAT = "posenoise.vo.train_state"
STATE_VERSION = 2  # 2: the dropout generator's state (dropout_rng) instead of torch's global one


class VOCheckpointError(VOError):
    """A VO checkpoint that cannot be used: missing, truncated, another format/version/action/size."""


def save_archive(obj: dict[str, Any], path: str | os.PathLike) -> Path:
    """``torch.save`` ``obj`` to ``path`` atomically."""
    buf = io.BytesIO()
    torch.save(obj, buf)
    return atomic_write_bytes(path, buf.getvalue())


def load_archive(path: str | os.PathLike, *, fmt: str, version: int, what: str) -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_archive` and check its format and version."""
    p = Path(path)
    if not p.is_file():
        raise VOCheckpointError(f"{p}: no such {what} file")
    try:
        obj = torch.load(p, map_location="cpu", weights_only=True)
    except (RuntimeError, EOFError, OSError, ValueError, pickle.UnpicklingError, zipfile.BadZipFile) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise VOCheckpointError(f"{p}: not a readable {what} (truncated or corrupt: {first[:160]})") from None
    if not isinstance(obj, dict) or obj.get("format") != fmt:
        got = obj.get("format") if isinstance(obj, dict) else type(obj).__name__
        raise VOCheckpointError(f"{p}: not a posenoise {what} (format {got!r}, expected {fmt!r})")
    if obj.get("version") != version:
        raise VOCheckpointError(f"{p}: {what} version {obj.get('version')!r}; this posenoise reads version "
                                f"{version} (retrain, or use the posenoise that wrote it)")
    return obj


def model_record(model: VOModel, *, action: str, spec: str, actuation_noise: str | None,
                 epochs: int, trained_on: dict[str, Any] | None = None) -> dict[str, Any]:
    """The model-file dict of a trained model (weights copied to CPU).

    ``trained_on``: what the training data was (camera HFOV and height, sensor noise, houses:
    :meth:`posenoise.vo.train.TrainSettings.trained_on`); a file without it was trained on the
    default camera (90 deg, 1.25 m) without sensor noise."""
    return {
        "trained_on": dict(trained_on or {}),
        "format": MODEL_FORMAT,
        "version": MODEL_VERSION,
        "action": action,
        "spec": spec,
        "input_hw": list(model.input_hw),
        "base_width": int(model.backbone.conv1.out_channels),
        "predict_logvar": bool(model.predict_logvar),
        "action_embedding": int(model.action_embedding),
        "actuation_noise": actuation_noise,
        "epochs": int(epochs),
        "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
    }


def save_model(model: VOModel, path: str | os.PathLike, *, action: str, spec: str,
               actuation_noise: str | None = None, epochs: int = 0, trained_on: dict[str, Any] | None = None) -> Path:
    """Write a model file (see the module docstring) atomically."""
    return save_archive(model_record(model, action=action, spec=spec, actuation_noise=actuation_noise,
                                     epochs=epochs, trained_on=trained_on), path)


def model_from_record(rec: dict[str, Any], path: str | os.PathLike) -> VOModel:
    """Build the model a model-file dict describes and load its weights (eval mode)."""
    try:
        hw = tuple(int(v) for v in rec["input_hw"])
        model = VOModel(hw, base_width=int(rec["base_width"]), predict_logvar=bool(rec["predict_logvar"]),
                        action_embedding=int(rec.get("action_embedding", 0)))
        model.load_state_dict(rec["state_dict"], strict=True)
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise VOCheckpointError(f"{path}: the weights do not fit a VO model ({first[:200]})") from None
    return model.eval()


def load_model(path: str | os.PathLike, *, action: str | None = None, input_hw: tuple[int, int] | None = None,
               spec: str | None = None) -> tuple[VOModel, dict[str, Any]]:
    """Load a model file; check it is the ``action`` / ``input_hw`` / ``spec`` the caller needs.

    Returns:
        ``(model in eval mode, metadata)``: the metadata is the file's dict without ``state_dict``.

    Raises:
        VOCheckpointError: see the module docstring; the message names the file.
    """
    rec = load_archive(path, fmt=MODEL_FORMAT, version=MODEL_VERSION, what="VO model checkpoint")
    if action is not None and rec.get("action") != action:
        raise VOCheckpointError(f"{path}: a {rec.get('action')!r} VO model, but a {action!r} model is needed here")
    if spec is not None and rec.get("spec") != spec:
        raise VOCheckpointError(f"{path}: trained on the {rec.get('spec')!r} action spec, expected {spec!r}")
    if input_hw is not None and tuple(rec.get("input_hw", ())) != tuple(input_hw):
        raise VOCheckpointError(f"{path}: trained on {tuple(rec.get('input_hw', ()))} (H, W) images, but the "
                                f"inputs here are {tuple(input_hw)}")
    model = model_from_record(rec, path)
    meta = {k: v for k, v in rec.items() if k != "state_dict"}
    return model, meta

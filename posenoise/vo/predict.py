"""Prediction and integration: the ``vo`` pose source.

Along a tour, each step's observation pair ``(o_t, o_t+1)`` goes to the model of its action
(forward, left or right; a ``stop`` step has no motion), the predicted deltas are integrated from
the first ground-truth pose (``pose_0 = GT pose_0``, ``pose_t+1 = pose_t * delta_t``, as EMQA's
egomotion setting: the agent is given its initial pose and estimates everything after it).

A :class:`VOSet` is the three models of one models directory (see :mod:`posenoise.vo.train`):
``DIR/forward/model.pt`` and the turns from ``DIR/joint/{left,right}.pt`` when the joint stage
ran, else ``DIR/left/model.pt`` and ``DIR/right/model.pt``. All three must share the input size
and action spec. A directory with no forward model but ``DIR/unified/model.pt`` (the
action-embedding model) gives that one model, bound to each action
(:class:`posenoise.vo.model.ActionBound`).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from posenoise.datasets.agent import Action
from posenoise.datasets.render import Camera
from posenoise.datasets.scenes import CAMERA_HEIGHT_M
from posenoise.geometry import integrate
from posenoise.noise.sensors import parse_sensor_noise
from posenoise.vo.checkpoints import VOCheckpointError, load_model
from posenoise.vo.classical import OdometryResult
from posenoise.vo.losses import mirror_frames, mirror_targets, swap_frames, swap_targets
from posenoise.vo.model import ActionBound, VOError, VOModel, make_input

__all__ = ["REFINE_GATE_K", "REFINE_GATE_FLOOR", "VOSet", "load_vo_set", "frame_sensor_noise", "add_sensor_noise", "resample_frames",
           "predict_deltas", "tta_delta", "refine_gate", "refined_deltas", "vo_trajectory"]

REFINE_GATE_K = math.log(100.0)
"""The default gate factor of :func:`refine_gate` (99 % of a Laplace error's mass on each axis)."""
REFINE_GATE_FLOOR = 1e-6
"""The smallest tolerance of :func:`refine_gate` (m or rad), for an axis on which the model made no
validation error at all (a model trained on noiseless pairs: every validation pair of a turn alike, its
yaw calibrated to them exactly): there the odometry is kept only where it agrees to float32 resolution,
so the prediction stands."""

_ACTIONS = {"forward": int(Action.MOVE_FORWARD), "left": int(Action.TURN_LEFT), "right": int(Action.TURN_RIGHT)}


@dataclass
class VOSet:
    """The per-action models of one training run: ``models[action id] -> VOModel`` (eval mode)."""

    models: dict[int, VOModel]
    input_hw: tuple[int, int]
    spec: str
    actuation_noise: str | None
    files: dict[str, Path]
    trained_on: dict[str, Any] = field(default_factory=dict)
    tta: bool = False  # predict with test-time augmentation (:func:`tta_delta`)
    tta_mirror: bool = True  # with tta: also the mirrored counterparts (False: the swapped turn only)
    refine: bool = False  # refine each prediction with Open3D's odometry (:func:`refined_deltas`)
    val_mae: dict[int, tuple[float, float, float]] = field(default_factory=dict)
    """Each action's validation MAE ``(x m, z m, yaw rad)`` from its training stage's ``results.json``
    (empty for files without one): the scale of :func:`refine_gate`."""
    device: torch.device = torch.device("cpu")
    """Where the models run (:func:`load_vo_set`'s ``device``); predictions come back as float64 on the
    CPU, computed in IEEE float32 on any device (no autocast, no TF32: posenoise.devices.exact_float32),
    so one model set predicts the same deltas to float rounding wherever it runs."""

    @property
    def hfov_deg(self) -> float:
        """The horizontal field of view of the training frames (files without the record: 90)."""
        return float(self.trained_on.get("hfov_deg", 90.0))

    @property
    def camera_height_m(self) -> float:
        """The camera height of the training frames (files without the record: 1.25 m)."""
        return float(self.trained_on.get("camera_height_m", CAMERA_HEIGHT_M))

    def same_camera(self, hfov_deg: float, camera_height_m: float = CAMERA_HEIGHT_M) -> bool:
        """Whether frames of this camera are the models' own (else they are resampled for it)."""
        return math.isclose(self.hfov_deg, hfov_deg) and math.isclose(self.camera_height_m, camera_height_m)

    def render_hw(self, hfov_deg: float, camera_height_m: float = CAMERA_HEIGHT_M) -> tuple[int, int]:
        """``(H, W)`` to render frames of a camera at for these models: their own input size when the
        camera is theirs; else square at their larger input side, for :func:`resample_frames` to
        resize whole to their input (how a user feeds a released model frames of another camera)."""
        if self.same_camera(hfov_deg, camera_height_m):
            return self.input_hw
        side = max(self.input_hw)
        return (side, side)

    @property
    def tta_mode(self) -> bool | str:
        """This set's :func:`tta_flags` mode: False, True or ``"swap"``."""
        return "swap" if self.tta and not self.tta_mirror else self.tta

    def describe(self) -> dict[str, Any]:
        return {"spec": self.spec, "input_hw": list(self.input_hw), "actuation_noise": self.actuation_noise,
                "trained_on": self.trained_on, "tta": self.tta,
                **({"tta_mirror": False} if self.tta and not self.tta_mirror else {}),
                **({"refine": True} if self.refine else {}), "files": {k: str(v) for k, v in self.files.items()}}


def model_files(root: Path) -> dict[str, Path]:
    files = {"forward": root / "forward" / "model.pt"}
    joint = root / "joint"
    for turn in ("left", "right"):
        j = joint / f"{turn}.pt"
        files[turn] = j if j.is_file() else root / turn / "model.pt"
    return files


def _val_mae(files: dict[str, Path]) -> dict[int, tuple[float, float, float]]:
    """Each action's last validation MAE, from the ``results.json`` beside its model file (if any)."""
    import json

    out, read = {}, {}
    for name, path in files.items():
        try:
            if path.parent not in read:  # a unified set's three actions share one file
                read[path.parent] = json.loads((path.parent / "results.json").read_text())["rows"]
            row = next(r for r in read[path.parent] if r.get("model") == name)
            out[_ACTIONS[name]] = (float(row["val_mae_x"]), float(row["val_mae_z"]), float(row["val_mae_yaw"]))
        except (OSError, ValueError, KeyError, TypeError, StopIteration):
            continue
    return out


def tta_flags(tta: bool | str, trained_on: dict[str, Any] | None = None) -> tuple[bool, bool]:
    """``(tta, mirror)`` of a TTA mode: False (plain), True (the mirrored and swapped counterparts),
    ``"swap"`` (the swapped turn alone: :func:`tta_delta` with ``mirror=False``) or ``"auto"``: the
    mirror where it is unbiased, the swap alone where the set was trained with a depth-noise model
    (``trained_on["sensor_noise"]``; :func:`mirror_is_biased`).

    Why "auto" (docs/vo.md, "The defaults and why"): a mirrored frame is a valid observation of the
    mirrored scene only when its noise is mirror-symmetric. Redwood's depth distortion depends on the
    pixel's position, so for models trained with it the mirrored half of the average shifts the mean
    motion (the VO study's 3 seeds: swap alone 0.512 / 0.521 m against 0.730 / 1.250 m for both, GT
    tours, 233 steps); for models trained on clean frames both halves help (its ablation rows)."""
    if tta == "auto":
        return True, not mirror_is_biased(trained_on or {})
    if tta == "swap":
        return True, False
    if isinstance(tta, bool):
        return tta, True
    raise VOError(f"unknown test-time augmentation {tta!r}; expected False, True, 'swap' or 'auto'")


def mirror_is_biased(trained_on: dict[str, Any]) -> bool:
    """Whether mirroring the frames of a set trained as ``trained_on`` records biases its predictions:
    the set learned a depth-noise model (position-dependent, so not mirror-symmetric)."""
    from posenoise.noise.sensors import parse_sensor_noise

    sensors = parse_sensor_noise(trained_on.get("sensor_noise"))
    return sensors is not None and sensors.depth is not None


def load_vo_set(models_dir: str | os.PathLike, *, tta: bool | str = False,
                device: str | torch.device = "cpu") -> VOSet:
    """Load the three models of a models directory (see the module docstring); ``tta``: predict
    with test-time augmentation (:func:`tta_delta`; ``"swap"``: the swapped turn alone; ``"auto"``: the
    swap alone for a set trained with depth noise, both otherwise: :func:`tta_flags`);
    ``device``: where they run (posenoise.devices.DEVICE_HELP; the files load on any machine).

    Raises:
        VOCheckpointError: a missing or unreadable model file, a file of another action, or models
            that disagree on input size or action spec (the message names the file).
    """
    from posenoise.devices import resolve_device

    dev = resolve_device(device)
    tta_flags(tta)  # an unknown mode fails before any file is read
    root = Path(models_dir)
    if not root.is_dir():
        raise VOCheckpointError(f"{root}: no such directory (train models into it with 'posenoise vo train')", param="models_dir")
    files = model_files(root)
    models, metas = {}, {}
    unified = root / "unified" / "model.pt"
    if not files["forward"].is_file() and unified.is_file():  # the action-embedding model, bound per action
        model, meta = load_model(unified, action="all")
        model.to(dev)
        files = {name: unified for name in _ACTIONS}
        models = {aid: ActionBound(model, aid) for aid in _ACTIONS.values()}
        trained_on = dict(meta.get("trained_on") or {})
        return VOSet(models, tuple(meta["input_hw"]), meta["spec"], meta.get("actuation_noise"), files,
                     trained_on, *tta_flags(tta, trained_on), val_mae=_val_mae(files), device=dev)
    for name, path in files.items():
        model, meta = load_model(path, action=name)
        models[_ACTIONS[name]], metas[name] = model.to(dev), meta
    ref = metas["forward"]
    for name, meta in metas.items():
        for key in ("input_hw", "spec"):
            if meta[key] != ref[key]:
                raise VOCheckpointError(f"{files[name]}: {key} {meta[key]!r} differs from the forward model's "
                                        f"{ref[key]!r} ({files['forward']})")
    trained_on = dict(ref.get("trained_on") or {})
    return VOSet(models, tuple(ref["input_hw"]), ref["spec"], ref.get("actuation_noise"), files,
                 trained_on, *tta_flags(tta, trained_on), val_mae=_val_mae(files), device=dev)


def frame_sensor_noise(sensor_noise: str | None, vo: VOSet) -> str | None:
    """The canonical sensor-noise text of the frames ``vo`` predicts from (None: clean frames).

    ``sensor_noise``: None (clean), ``"trained"`` (the noise the set's models were trained with, as
    their files record it; a set trained on clean pairs, or files without the record, get clean
    frames) or a sensor-noise spec (:func:`posenoise.noise.sensors.parse_sensor_noise`, which raises
    :class:`~posenoise.noise.sensors.SensorNoiseError` on an unknown name).
    """
    if sensor_noise is None:
        return None
    text = vo.trained_on.get("sensor_noise") if str(sensor_noise).strip().lower() == "trained" else sensor_noise
    parsed = parse_sensor_noise(text)
    return None if parsed is None else str(parsed)


def add_sensor_noise(rgb: np.ndarray, depth: np.ndarray, text: str | None,
                     rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Frames ``(rgb (T, H, W, 3), depth (T, H, W))`` with the sensor noise ``text`` (None: unchanged).

    Frame by frame in order, RGB then depth, all from ``rng``: the draws
    :meth:`posenoise.datasets.render.Renderer.render` makes with the same noise models, so clean
    frames plus this are the bytes of frames rendered noisy with the same generator.
    """
    if text is None:
        return rgb, depth
    rgb_noise, depth_noise = parse_sensor_noise(text).models()
    out_rgb, out_depth = np.array(rgb, copy=True), np.array(depth, copy=True)
    for t in range(out_rgb.shape[0]):
        if rgb_noise is not None:
            out_rgb[t] = rgb_noise(out_rgb[t], rng)
        if depth_noise is not None:
            out_depth[t] = depth_noise(out_depth[t], rng)
    return out_rgb, out_depth


def resample_frames(rgb: np.ndarray, depth: np.ndarray, hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Frames of one camera resized to a model's ``hw = (H, W)`` input, as a user of released models does.

    The whole frame is resized (no crop, no padding): the field of view of the source camera is
    squeezed into the model's and a square frame is stretched to the model's aspect. RGB uses
    OpenCV's area interpolation when a side shrinks and bilinear when it grows; depth uses nearest
    neighbour (no depth is invented across an edge, invalid 0 stays 0).

    Args:
        rgb: ``(N, h, w, 3)`` uint8; depth: ``(N, h, w)`` float metres.
    """
    import cv2

    H, W = int(hw[0]), int(hw[1])
    h, w = rgb.shape[1:3]
    if (h, w) == (H, W):
        return rgb, depth
    interp = cv2.INTER_AREA if H <= h and W <= w else cv2.INTER_LINEAR
    out_rgb = np.stack([cv2.resize(f, (W, H), interpolation=interp) for f in rgb])
    out_depth = np.stack([cv2.resize(np.asarray(d, np.float32), (W, H), interpolation=cv2.INTER_NEAREST) for d in depth])
    return out_rgb, out_depth


@torch.no_grad()
def predict_deltas(vo: VOSet, rgb: np.ndarray, depth: np.ndarray, actions: np.ndarray, *,
                   batch_size: int = 256) -> np.ndarray:
    """``(T, 3)`` float64 predicted deltas of the ``T`` steps of ``actions`` (stop / other ids: 0).

    Args:
        rgb: ``(T + 1, H, W, 3)`` uint8 frames at the models' input size.
        depth: ``(T + 1, H, W)`` float depth, metres.
        actions: ``(T,)`` Habitat action ids.
    """
    acts = np.asarray(actions, dtype=np.int64).reshape(-1)
    if rgb.shape[1:3] != vo.input_hw or rgb.shape[0] != acts.size + 1:
        raise VOCheckpointError(f"the frames must be ({acts.size + 1}, {vo.input_hw[0]}, {vo.input_hw[1]}, 3) for "
                                f"these models and {acts.size} actions. Got {rgb.shape}")
    from posenoise.devices import exact_float32

    out = np.zeros((acts.size, 3))
    with exact_float32(vo.device):
        for action, model in vo.models.items():
            idx = np.flatnonzero(acts == action)
            for start in range(0, idx.size, batch_size):
                b = idx[start:start + batch_size]
                x = make_input(rgb[b], depth[b], rgb[b + 1], depth[b + 1]).to(vo.device)
                out[b] = (tta_delta(vo.models, x, action, mirror=vo.tta_mirror) if vo.tta
                          else model(x).delta).double().cpu().numpy()
    return out


def tta_delta(models: dict[int, VOModel], x: torch.Tensor, action: int, *, mirror: bool = True) -> torch.Tensor:
    """Test-time augmentation: the mean of a batch's prediction and its counterparts' (``(B, 3)``).

    Each counterpart is the same pair seen another way, predicted by the model of the action it
    then shows, and mapped back (M: the left/right mirror, dx and dyaw negated; S: the swapped
    observation order, the SE(2) inverse; both are exact symmetries of the motion):

        forward    f(x), M f(M x)
        a turn     t(x), M o(M x), S o(S x), S M t(M S x)     (t this turn's model, o the other's)

    A swapped forward step is a backward step, which no model predicts, so forward pairs are not
    swapped (Partsey et al., CVPR 2022, average flipped predictions the same way). The mean of
    motions this small (<= 0.25 m, 30 deg) is taken per component.

    ``mirror=False`` keeps the swap only: a turn averages ``t(x)`` and ``S o(S x)``, a forward step is
    predicted as it is. The mirror is a symmetry of the motion but not of every sensor: the Redwood
    depth noise is not left-right symmetric, and on frames with it a mirrored pair is one the model
    never saw; nor is the LoCoBot actuation noise (its forward step drifts to one side on average), so
    a mirrored forward step lies off the training distribution whatever the frames (docs/vo.md, "Why
    the tours' ATE does not follow the per-step error").
    """
    fwd, left, right = int(Action.MOVE_FORWARD), int(Action.TURN_LEFT), int(Action.TURN_RIGHT)
    if action == fwd:
        f = models[fwd]
        return (f(x).delta + mirror_targets(f(mirror_frames(x)).delta)) / 2 if mirror else f(x).delta
    own, other = models[action], models[right if action == left else left]
    sx = swap_frames(x)
    if not mirror:
        return (own(x).delta + swap_targets(other(sx).delta)) / 2
    parts = (own(x).delta, mirror_targets(other(mirror_frames(x)).delta), swap_targets(other(sx).delta),
             swap_targets(mirror_targets(own(mirror_frames(sx)).delta)))
    return sum(parts[1:], parts[0]) / 4


def refine_gate(vo: VOSet, actions: np.ndarray, k: float = REFINE_GATE_K) -> np.ndarray:
    """``(T, 3)`` per-axis tolerances of :func:`refined_deltas`: ``k`` times each step's action's
    validation MAE ``(x, z, yaw)`` (:attr:`VOSet.val_mae`). Under a Laplace error model, whose MAE is its
    scale ``b``, ``|e| > k b`` has probability ``exp(-k)``: the default ``k = ln 100`` keeps 99 % of
    the model's own errors on each axis, so a result outside it disagrees with the model by more than
    the model's errors explain. The rule is fixed a priori from the validation pairs, never from the
    tours scored. No tolerance is below :data:`REFINE_GATE_FLOOR`."""
    acts = np.asarray(actions, dtype=np.int64).reshape(-1)
    if not (np.isfinite(k) and k > 0):
        raise VOCheckpointError(f"the refinement's gate factor must be positive. Got {k!r}")
    out = np.ones((acts.size, 3))  # stop steps: any tolerance (they have no motion to refine)
    for action in np.unique(acts):
        if int(action) not in vo.models:
            continue
        if int(action) not in vo.val_mae:
            raise VOCheckpointError(f"{vo.files[next(n for n, a in _ACTIONS.items() if a == int(action))]}: no "
                                    "validation errors beside the model (results.json), which the refinement's "
                                    "gate is scaled by")
        out[acts == action] = np.maximum(k * np.asarray(vo.val_mae[int(action)]), REFINE_GATE_FLOOR)
    return out


def refined_deltas(vo: VOSet, rgb: np.ndarray, depth: np.ndarray, actions: np.ndarray, camera: Camera, *,
                   k: float = REFINE_GATE_K,
                   model_frames: tuple[np.ndarray, np.ndarray] | None = None,
                   depth_correction: Callable[[np.ndarray], np.ndarray] | None = None,
                   prior: np.ndarray | None = None) -> OdometryResult:
    """The VO's deltas refined by Open3D's RGB-D odometry (:func:`posenoise.vo.classical.refine_deltas`):
    each step's odometry starts from the VO's prediction and is kept where it lies within
    :func:`refine_gate` of it, else the prediction stands.

    Args:
        rgb, depth: ``(T + 1, H, W, 3)`` uint8 and ``(T + 1, H, W)`` metres, rendered with ``camera`` (the
            frames are resized to the models' input for the prediction, :func:`resample_frames`; the
            odometry uses them as rendered).
        actions: ``(T,)`` Habitat action ids (stop steps keep zero motion).
        model_frames: ``(rgb, depth)`` the prediction reads instead (another render of the same path,
            e.g. at the models' input size while the odometry reads the camera's full frames); they
            are resized to the models' input likewise.
        depth_correction: ``(H, W) depth -> depth`` applied to each of the odometry's depth frames, not
            to the model's (which learned from the sensor as it is): the depth sensor's calibration,
            e.g. :meth:`posenoise.noise.sensors.SensorNoise.depth_correction` of the frames' noise.
        prior: ``(T, 3)`` the VO's own deltas along these frames, if already predicted (then neither the
            frames nor ``model_frames`` go through the models again).
    """
    from posenoise.vo.classical import refine_deltas

    acts = np.asarray(actions, dtype=np.int64).reshape(-1)
    if prior is None:
        prior = predict_deltas(vo, *resample_frames(*(model_frames or (rgb, depth)), vo.input_hw), acts)
    elif np.shape(prior) != (acts.size, 3):
        raise VOError(f"expected ({acts.size}, 3) prior deltas for {acts.size} actions, got "
                      f"{np.shape(prior)}", param="prior")
    prior = np.asarray(prior, dtype=np.float64)
    if depth_correction is not None:
        depth = np.stack([depth_correction(frame) for frame in np.asarray(depth)])
    res = refine_deltas(rgb, depth, prior, camera, refine_gate(vo, acts, k))
    moving = np.isin(acts, list(vo.models))
    return OdometryResult(np.where(moving[:, None], res.deltas, prior), res.success & moving)


def vo_trajectory(vo: VOSet, rgb: np.ndarray, depth: np.ndarray, actions: np.ndarray,
                  start_pose: np.ndarray) -> np.ndarray:
    """``(T + 1, 3)`` poses: the VO deltas integrated from ``start_pose`` (the first GT pose)."""
    return integrate(predict_deltas(vo, rgb, depth, actions), start=np.asarray(start_pose, dtype=np.float64))

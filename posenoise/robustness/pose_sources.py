"""Pose sources: the one knob of every robustness experiment.

A pose source turns a tour into the poses the memory is built with. Spelled on the command line as:

    gt                                  the tour's ground-truth poses
    independent:[ROBOT/]CTRL[:MULT]     EMQA's protocol: every noisy step from the previous GT pose
    perturb:[ROBOT/]CTRL[:MULT]         each GT pose moved by its step's noise
    dead_reckoning:[ROBOT/]CTRL[:MULT]  the actions executed open loop with noise; the estimate
                                        integrates the commands, the frames come from the true path
    vo:DIR                              the VO models of a models directory (``vo train --out DIR``)
                                        integrated along the tour's frames (rendered at GT)
    vo:DIR@[ROBOT/]CTRL[:MULT]          the same VO on the path the agent really drives when it executes
                                        the tour's actions open loop with that actuation noise (frames
                                        rendered along the drifted truth, as ``dead_reckoning``)
    smoothed:METHOD:vo:DIR@CTRL[:MULT]  the driven VO fused with the commanded actions (their covariance
                                        from the actuation model after ``@``; bumped steps loosened) by
                                        METHOD: gtsam (batch LM), isam2, ekf or ukf
                                        (:mod:`posenoise.robustness.smoothing`)

``[ROBOT/]CTRL[:MULT]`` is the noise spec of :meth:`posenoise.noise.actuation.LoCoBotNoise.parse`.

The VO predicts from frames with the sensor noise its models were trained with (EMQA's protocol
trains on Gaussian RGB + Redwood depth frames: a robot's VO sees the sensor it was built for; a set
trained on clean pairs sees clean frames), drawn from the tour's generator after the drive. The
memory itself is always built from clean frames. ``tour_poses(vo_sensor_noise=None)`` gives the VO
clean frames instead (Table 2's ``clean frames`` rows measure what that domain gap costs).

:func:`tour_poses` returns both the estimate and the *truth*: the poses the frames are rendered at
(the tour's GT, except for ``dead_reckoning`` and driven VO, where the agent really drifted). With the
same rng, ``dead_reckoning:N``, ``vo:DIR@N`` and ``smoothed:M:vo:DIR@N`` drive the same truth. A memory is built
from frames at the truth, placed at the estimate. Adding a kind of noise or an estimator means
adding one entry here.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from posenoise.datasets.navigation import NavGrid
from posenoise.datasets.render import Camera, Renderer
from posenoise.datasets.tours import Tour, render_tour
from posenoise.errors import PosenoiseError
from posenoise.geometry import integrate
from posenoise.noise.actuation import ActuationNoiseError, LoCoBotNoise
from posenoise.noise.poses import apply_mode, dead_reckoning
from posenoise.noise.sensors import parse_sensor_noise
from posenoise.robustness.smoothing import (SMOOTHERS, Odometry, action_odometry, fused_odometry, joint_noise_path,
                                            load_joint_noise, smooth, vo_odometry, vo_sigmas)
from posenoise.vo.classical import OdometryResult
from posenoise.vo.predict import (VOSet, add_sensor_noise, frame_sensor_noise, load_vo_set, model_files, predict_deltas,
                                  refined_deltas, resample_frames, tta_flags)

__all__ = ["PoseSourceError", "POSE_SOURCE_KINDS", "PoseSource", "source_label", "parse_pose_source", "PoseTrack",
           "tour_poses", "driven_vo", "odometry_frames", "refined_vo", "smoothing_streams"]

POSE_SOURCE_KINDS = ("gt", "independent", "perturb", "dead_reckoning", "vo", "smoothed")


class PoseSourceError(PosenoiseError, ValueError):
    """A pose-source string that does not parse, or a source that cannot run on a tour."""


@dataclass(frozen=True)
class PoseSource:
    """A parsed pose source (module docstring): ``kind``; ``noise`` the actuation noise (for ``vo`` and
    ``smoothed``: the driving noise after ``@``, or None); ``models_dir`` the VO models; ``method``
    the smoother. ``str()`` gives the spelling :func:`parse_pose_source` reads back."""

    kind: str
    noise: LoCoBotNoise | None = None
    models_dir: str | None = None
    method: str | None = None

    def __str__(self) -> str:
        if self.kind == "gt":
            return "gt"
        if self.kind in ("vo", "smoothed"):
            vo = f"vo:{self.models_dir}" + (f"@{self.noise}" if self.noise else "")
            return vo if self.kind == "vo" else f"smoothed:{self.method}:{vo}"
        return f"{self.kind}:{self.noise}"


def source_label(source: PoseSource) -> str:
    """``str(source)`` with its VO models directory (a path of one run) spelled ``VO``: the same
    label for the same source in every run, for stage keys and result rows."""
    return str(dataclasses.replace(source, models_dir="VO") if source.models_dir else source)


def _noise(s: str, kind: str, rest: str) -> LoCoBotNoise:
    if rest.lower() == "none":
        raise PoseSourceError(f"pose source {s!r}: {kind} needs a noise model, not 'none' (use gt)")
    try:
        return LoCoBotNoise.parse(rest)
    except ActuationNoiseError as exc:
        raise PoseSourceError(f"pose source {s!r}: {exc}") from None


def _parse_vo(s: str, rest: str) -> tuple[str, LoCoBotNoise | None]:
    """``DIR[@NOISE]`` -> (DIR, the noise or None)."""
    models, at, noise = rest.rpartition("@")
    if not at:
        models, noise = rest, None
    if not models:
        raise PoseSourceError(f"pose source {s!r}: vo needs a models directory after ':'")
    return models, (_noise(s, "vo@", noise) if at else None)


def parse_pose_source(text: str) -> PoseSource:
    """Parse ``gt | independent:ILQR:1.0 | perturb:... | dead_reckoning:... | vo:DIR[@NOISE] |
    smoothed:METHOD:vo:DIR@NOISE`` (module docstring)."""
    s = str(text).strip()
    kind, _, rest = s.partition(":")
    if kind not in POSE_SOURCE_KINDS:
        raise PoseSourceError(f"unknown pose source {s!r}; expected gt, independent:CTRL[:MULT], perturb:CTRL[:MULT], "
                              f"dead_reckoning:CTRL[:MULT], vo:DIR[@CTRL[:MULT]] or smoothed:METHOD:vo:DIR@CTRL[:MULT] "
                              f"(CTRL e.g. ILQR, LoCoBot-Lite/Proportional)")
    if kind == "gt":
        if rest:
            raise PoseSourceError(f"pose source {s!r}: 'gt' takes no argument")
        return PoseSource("gt")
    if not rest:
        raise PoseSourceError(f"pose source {s!r}: {kind} needs {'a models directory' if kind == 'vo' else 'a controller'} "
                              f"after ':'")
    if kind == "vo":
        models, noise = _parse_vo(s, rest)
        return PoseSource("vo", noise=noise, models_dir=models)
    if kind == "smoothed":
        method, _, base = rest.partition(":")
        if method not in SMOOTHERS:
            raise PoseSourceError(f"pose source {s!r}: unknown smoother {method!r}; expected one of {', '.join(SMOOTHERS)}")
        bkind, _, brest = base.partition(":")
        if bkind != "vo" or "@" not in brest:
            raise PoseSourceError(f"pose source {s!r}: smoothed:{method} needs a driven VO base, vo:DIR@CTRL[:MULT] "
                                  f"(the action factors take that actuation model's covariance)")
        models, noise = _parse_vo(s, brest)
        return PoseSource("smoothed", noise=noise, models_dir=models, method=method)
    return PoseSource(kind, noise=_noise(s, kind, rest))


@dataclass(frozen=True, eq=False)
class PoseTrack:
    """``estimate (T + 1, 3)``: the poses the memory is placed at; ``truth (T + 1, 3)``: where the
    frames are taken (and what the estimate is scored against)."""

    estimate: np.ndarray
    truth: np.ndarray
    source: str
    covariances: np.ndarray | None = None  # (T + 1, 3, 3) world (x, z, yaw), smoothed sources only


RendererFor = Callable[[tuple[int, int]], Renderer]
"""``renderer_for((H, W)) -> Renderer`` of one scene (:func:`posenoise.datasets.render.renderer_cache`)."""


def tour_poses(source: PoseSource | str, tour: Tour, grid: NavGrid, rng: np.random.Generator, *,
               renderer_for: RendererFor | None = None, vo_set: VOSet | None = None,
               vo_sensor_noise: str | None = "trained", vo_tta: bool | str = False) -> PoseTrack:
    """The poses of ``tour`` under ``source``.

    Args:
        source: a :class:`PoseSource` or its string.
        tour: the tour (its actions and GT poses).
        grid: the navigation grid of the tour's scene (noisy steps collide with it).
        rng: the noise draws (seed it per tour).
        renderer_for: the renderers of the tour's scene; ``vo`` renders its frames at the models'
            input size with it.
        vo_set: an already loaded :class:`posenoise.vo.predict.VOSet` (else loaded from the source's
            directory, once per directory and process).
        vo_sensor_noise: the frames ``vo`` and ``smoothed`` predict from (:func:`driven_vo`): by default
            with the sensor noise the VO was trained with (drawn from ``rng`` after the drive, so
            ``vo:DIR@N`` and ``smoothed:M:vo:DIR@N`` see the same frames); None: clean frames.
        vo_tta: the VO loaded from the source's directory predicts with test-time augmentation
            (:func:`posenoise.vo.predict.tta_delta`; ``"swap"``: the swap alone); the smoother then reads the calibration made with
            it (:func:`~posenoise.robustness.smoothing.joint_noise_path`). A given ``vo_set`` keeps its own.
    """
    src = parse_pose_source(source) if isinstance(source, str) else source
    if src.kind == "gt":
        return PoseTrack(tour.poses.copy(), tour.poses.copy(), str(src))
    if src.kind in ("vo", "smoothed"):
        vo = vo_set if vo_set is not None else _cached_vo_set(src.models_dir, vo_tta)
        if vo.spec != tour.spec:
            raise PoseSourceError(f"{src}: the VO models were trained on the {vo.spec!r} action spec; tour "
                                  f"{tour.tour_id} uses {tour.spec!r}")
        if renderer_for is None:
            raise PoseSourceError(f"{src}: the {src.kind} pose source needs a renderer of the tour's scene (renderer_for)")
        truth, d, collided = driven_vo(vo, tour, grid, noise=src.noise, rng=rng, renderer_for=renderer_for,
                                       sensor_noise=vo_sensor_noise, sensor_rng=rng)
        if src.kind == "vo":
            return PoseTrack(integrate(d, start=truth[0]), truth, str(src))
        sm = smooth(src.method, truth[0], smoothing_streams(vo, src.models_dir, tour, src.noise, d, collided))
        return PoseTrack(sm.poses, truth, str(src), sm.covariances)
    noisy = apply_mode(src.kind, tour, grid, src.noise, rng)
    return PoseTrack(noisy.estimate, noisy.truth, str(src))


def driven_vo(vo: VOSet, tour: Tour, grid: NavGrid, *, noise: LoCoBotNoise | None, rng: np.random.Generator | None,
              renderer_for: RendererFor, frames: dict | None = None, sensor_noise: str | None = None,
              sensor_rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(truth (T + 1, 3), VO deltas (T, 3), collided (T,))``: the path the agent drives (the tour's GT when
    ``noise`` is None, else the open-loop execution of its actions with that actuation noise, drawn
    from ``rng``) and the VO set's deltas between the frames rendered along it by ``renderer_for``
    (at the models' input size; for a set of another camera square at its larger input side and
    resized to its input: :meth:`~posenoise.vo.predict.VOSet.render_hw`), and the steps whose motion
    a wall stopped (the bump sensor). ``frames``: a dict the GT-path calls of one tour share, so
    several model sets of one input size render the tour once (keyed by the render size; it holds
    clean frames). ``sensor_noise``: the frames the VO sees, None (clean), ``"trained"`` (the noise
    its models were trained with) or a spec (:func:`posenoise.vo.predict.frame_sensor_noise`); the
    noise is drawn from ``sensor_rng`` at the render size, before any resize."""
    text = frame_sensor_noise(sensor_noise, vo)
    if text is not None and sensor_rng is None:
        raise PoseSourceError(f"frames with sensor noise {text!r} need a generator for it (sensor_rng)")
    if noise is None:
        truth, collided = tour.poses.copy(), np.asarray(tour.collisions, dtype=bool).copy()
    else:
        drive = dead_reckoning(tour, grid, noise, rng)
        truth, collided = drive.truth, drive.collisions
    driven = Tour(tour.tour_id, tour.scene_id, tour.spec, tour.actions, truth, tour.collisions, tour.metadata)
    r = renderer_for(vo.input_hw)
    hw = vo.render_hw(r.camera.hfov_deg, r.camera_height_m)  # a set of another camera: resampled frames
    cache = {} if frames is None or noise is not None else frames
    if hw not in cache:
        obs = render_tour(driven, r if hw == vo.input_hw else renderer_for(hw))
        cache[hw] = (obs.rgb, obs.depth)
    rgb, depth = resample_frames(*add_sensor_noise(*cache[hw], text, sensor_rng), vo.input_hw)
    return truth, predict_deltas(vo, rgb, depth, tour.actions), collided


def refined_vo(vo: VOSet, tour: Tour, truth: np.ndarray, prior: np.ndarray, *, renderer_for: RendererFor,
               camera_hw: tuple[int, int], frames: dict | None = None, sensor_noise: str | None = None,
               sensor_rng: np.random.Generator | None = None) -> OdometryResult:
    """The VO's deltas ``prior`` (:func:`driven_vo`'s, along ``truth``) refined by Open3D's RGB-D odometry
    on the agent's camera frames (:func:`posenoise.vo.predict.refined_deltas`: each step's odometry
    starts from the prediction and is kept where it agrees with it, else the prediction stands).

    The frames are rendered along ``truth`` at ``camera_hw`` ``(H, W)`` by ``renderer_for`` (``frames``:
    the GT path's cache of clean frames, as in :func:`driven_vo`: used only when ``truth`` is the tour's
    own path), with the sensor noise the VO saw
    (``sensor_noise`` as in :func:`driven_vo`, drawn from ``sensor_rng``; after :func:`driven_vo` its
    generator continues the VO frames' stream). The odometry reads
    the depth through the depth model's calibration where it has one (Redwood's distortion table,
    :meth:`posenoise.noise.sensors.SensorNoise.depth_correction`); the model read it raw."""
    if np.shape(prior) != (tour.num_steps, 3):
        raise PoseSourceError(f"expected ({tour.num_steps}, 3) prior deltas for tour {tour.tour_id}'s "
                              f"{tour.num_steps} steps, got {np.shape(prior)}", param="prior")
    rgb, depth, camera = odometry_frames(frame_sensor_noise(sensor_noise, vo), tour, truth, renderer_for=renderer_for,
                                         camera_hw=camera_hw, frames=frames, sensor_rng=sensor_rng)
    return refined_deltas(vo, rgb, depth, tour.actions, camera, prior=prior)


def odometry_frames(noise_text: str | None, tour: Tour, truth: np.ndarray, *, renderer_for: RendererFor,
                    camera_hw: tuple[int, int], frames: dict | None = None,
                    sensor_rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray, Camera]:
    """``(rgb, depth, camera)``: the frames :func:`refined_vo`'s odometry reads along ``truth`` (its
    docstring), with the sensor noise ``noise_text`` (a spec, or None: clean) drawn from ``sensor_rng``
    and the depth through the depth model's calibration where it has one. A caller whose every set
    draws the same noise computes them once and passes them to
    :func:`posenoise.vo.predict.refined_deltas` itself."""
    if noise_text is not None and sensor_rng is None:
        raise PoseSourceError(f"frames with sensor noise {noise_text!r} need a generator for it (sensor_rng)")
    hw = (int(camera_hw[0]), int(camera_hw[1]))
    r = renderer_for(hw)
    on_tour = np.shape(truth) == np.shape(tour.poses) and np.array_equal(truth, tour.poses)
    cache = frames if frames is not None and on_tour else {}
    if hw not in cache:
        path = Tour(tour.tour_id, tour.scene_id, tour.spec, tour.actions, truth, tour.collisions, tour.metadata)
        obs = render_tour(path, r)
        cache[hw] = (obs.rgb, obs.depth)
    rgb, depth = add_sensor_noise(*cache[hw], noise_text, sensor_rng)
    fix = None if noise_text is None else parse_sensor_noise(noise_text).depth_correction()
    if fix is not None:
        depth = np.stack([fix(frame) for frame in depth])
    return rgb, depth, r.camera


def smoothing_streams(vo: VOSet, models_dir: str | os.PathLike, tour: Tour, noise: LoCoBotNoise,
                      vo_deltas: np.ndarray, collided: np.ndarray) -> list[Odometry]:
    """The odometry the smoother fuses: with a joint-noise calibration beside the VO models
    (:func:`posenoise.robustness.smoothing.joint_noise_path`), one stream, the two fused with their
    fitted cross-covariance; without one, the action and VO streams as independent measurements."""
    act = action_odometry(tour.actions, tour.spec, noise, collided=collided)
    path = joint_noise_path(models_dir, noise, tta=vo.tta_mode)
    if path.is_file():
        return [fused_odometry(tour.actions, collided, act, vo_deltas, _cached_file(path, load_joint_noise))]
    sigmas = _cached_file(Path(vo.files["forward"]).parent / "results.json", lambda _: vo_sigmas(vo.files))
    return [act, vo_odometry(vo_deltas, tour.actions, sigmas)]


_FILE_CACHE: dict = {}


def _cached_file(path: Path, load):
    """``load(path)`` once per (path, modification time) and process: the smoothed sources run per tour."""
    key = (str(Path(path).resolve()), Path(path).stat().st_mtime_ns, getattr(load, "__name__", ""))
    if key not in _FILE_CACHE:
        _FILE_CACHE[key] = load(path)
    return _FILE_CACHE[key]


_VO_CACHE: dict = {}


def _cached_vo_set(models_dir: str, tta: bool | str = False) -> VOSet:
    """Load a VO model set once per (directory, model files' mtimes) and process; ``tta``: predicting
    with test-time augmentation (the same models; ``"swap"``: the swap alone)."""
    root = Path(os.fspath(models_dir))
    try:
        key = (str(root.resolve()), tuple(p.stat().st_mtime_ns for p in model_files(root).values()))
    except OSError:
        return load_vo_set(root, tta=tta)  # its error names the missing file
    if key not in _VO_CACHE:
        _VO_CACHE.clear()
        _VO_CACHE[key] = load_vo_set(root)
    on, mirror = tta_flags(tta, _VO_CACHE[key].trained_on)
    return dataclasses.replace(_VO_CACHE[key], tta=True, tta_mirror=mirror) if on else _VO_CACHE[key]

"""Episodes: everything the memory, semantic-map and QA models need from one tour, built once.

For a tour, a pose source (:mod:`posenoise.robustness.pose_sources`) and a feature source
(:mod:`posenoise.emqa.features`):

1. frames rendered at the *true* poses (sim resolution; cached per tour and renderer);
2. egocentric features of the frames: ``oracle`` (one-hot labels, 13-d) or ``learned`` (an encoder);
3. the projection (:func:`posenoise.emqa.memory.project_frames`) placed at the *estimated*
   poses, on the whole house (full tours, 1 m padding) or a ``crop_cells`` square around the
   observed cells (short tours, SMNet's training crops);
4. the selected features ``(M, C)`` (the highest point's feature per frame and cell), kept instead
   of the frames' features (a 780-frame tour at 96x96 is ~460 MB of 16-d features, its selection ~40);
5. with ``step_side > 0``, the per-step egocentric volumes: each frame's features average-pooled
   to ``step_side x step_side`` (the buffer the EgoBuffer baselines read, :mod:`posenoise.emqa.egobuffer`);
   0 keeps none;
6. with ``pixel_stride > 0``, the egocentric pixel output space: for every ``pixel_stride``-th pixel
   of every frame, the cell it lands in at the estimated pose (:func:`posenoise.emqa.memory.pixel_cells`)
   and the true instance it shows; 0 keeps none;
7. the GT top-down semantic and instance maps on the same grid, in the world frame: a noisy pose
   misplaces the memory against them, which is the effect under study;
8. the questions about the categories seen along the tour and their answer maps
   (:mod:`posenoise.emqa.questions`), from the true frames' instance images.

``memory build`` writes one ``<tour_id>.npz`` per tour plus ``results.json``; :func:`load_episode`
reads it back and checks its format version.
"""

from __future__ import annotations

import io
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from posenoise._io import atomic_write_bytes
from posenoise.datasets.render import Camera, renderer_cache
from posenoise.datasets.scenes import Scene
from posenoise.datasets.topdown import MapFrame, map_frame_for_scene, topdown_maps
from posenoise.datasets.tours import Tour, render_tour
from posenoise.emqa.features import EgoEncoder, learned_features, oracle_features
from posenoise.emqa.memory import Projection, crop_frame, pixel_cells, project_frames, restrict, select_features
from posenoise.emqa.questions import Question, Visibility, answer_map, crop_map, tour_questions, visibility
from posenoise.errors import PosenoiseError

__all__ = ["EpisodeError", "EPISODE_VERSION", "Episode", "TourView", "observe_tour", "place_episode", "build_episode",
           "save_episode", "load_episode", "pixel_space"]

EPISODE_VERSION = 1


class EpisodeError(PosenoiseError, ValueError):
    """An episode that cannot be built or read."""


@dataclass(frozen=True, eq=False)
class Episode:
    """One tour's memory inputs and targets (module docstring).

    Attributes:
        tour_id, scene_id: the tour.
        pose_source, feature_source: how it was built (strings).
        map_frame: the grid of the projection and the GT maps.
        projection: the projection on ``map_frame``.
        selected: ``(M, C)`` float32 selected features.
        gt_semantic: ``(rows, cols)`` uint8 GT top-down categories; ``gt_instance`` int32.
        questions: the questions asked; ``answers (Q, rows, cols)`` bool their answer maps.
        labels: ``(M,)`` uint8: the egocentric label of each selected point: the rendered label
            (oracle features) or the encoder's argmax (learned); the EgoSemSeg baseline projects them.
        pose_rmse_m: RMSE of the estimated positions against the true ones, metres.
        steps: ``(T, C, s, s)`` float16 per-step volumes (step 5), or None when built without them.
        crop_cells: the side of a short tour's crop; None for a whole house (and for files written
            before it was stored).
        pixel_cells: ``(T, h, w)`` int32 cell of each sampled pixel at the estimated pose (-1: none),
            ``pixel_instances`` the same pixels' true instance ids (0: none); None without them.
    """

    tour_id: str
    scene_id: str
    pose_source: str
    feature_source: str
    map_frame: MapFrame
    projection: Projection
    selected: torch.Tensor
    gt_semantic: np.ndarray
    gt_instance: np.ndarray
    questions: tuple[Question, ...]
    answers: np.ndarray
    labels: np.ndarray
    pose_rmse_m: float
    steps: torch.Tensor | None = None
    crop_cells: int | None = None
    pixel_cells: np.ndarray | None = None
    pixel_instances: np.ndarray | None = None

    @property
    def cell_size_m(self) -> float:
        return self.map_frame.cell_size_m


@dataclass(frozen=True, eq=False)
class TourView:
    """The pose-independent part of an episode (steps 1, 2, 5, 6's instances and 8's visibility): what
    the camera saw at the true poses. :func:`place_episode` turns it into an :class:`Episode` for one estimate, so a
    trainer can draw a fresh pose noise every epoch without rendering or encoding the frames again.

    Attributes:
        tour: the tour at its true poses.
        truth: ``(T, 3)`` the true poses.
        depth: ``(T, H, W)`` float32 rendered depth.
        features: ``(T, C, H, W)`` float16 egocentric features; ``feature_source`` says which.
        ego_labels: ``(T, H, W)`` uint8 egocentric labels (rendered or the encoder's argmax).
        visibility: the instances seen along the tour (:func:`posenoise.emqa.questions.visibility`).
        house: the whole house's grid; ``topdown_semantic`` / ``topdown_instance`` its GT maps.
        steps: ``(T, C, s, s)`` float16 per-step volumes, or None (``step_side`` 0).
        pixel_stride: the sampling of the pixel output space (0: none); ``pixel_instances`` ``(T, h, w)``
            int32 the sampled pixels' true instance ids.
    """

    tour: Tour
    truth: np.ndarray
    depth: np.ndarray
    features: torch.Tensor
    feature_source: str
    ego_labels: np.ndarray
    visibility: Visibility
    camera: Camera
    house: MapFrame
    topdown_semantic: np.ndarray
    topdown_instance: np.ndarray
    steps: torch.Tensor | None = None
    pixel_stride: int = 0
    pixel_instances: np.ndarray | None = None

    @property
    def cell_size_m(self) -> float:
        return self.house.cell_size_m


def observe_tour(tour: Tour, scene: Scene, *, truth: np.ndarray, camera: Camera, cell_size_m: float,
                 encoder: EgoEncoder | None = None, min_instance_pixels: int = 100,
                 cache_dir: str | os.PathLike | None = None, scene_cache: dict | None = None,
                 step_side: int = 0, pixel_stride: int = 0) -> TourView:
    """Render ``tour`` at the poses ``truth`` and compute its features and visibility (:class:`TourView`;
    the arguments as :func:`build_episode`'s)."""
    if isinstance(step_side, bool) or int(step_side) != step_side or step_side < 0:
        raise EpisodeError(f"the per-step volumes' side must be a whole number >= 0 (0: none). Got {step_side!r}")
    if isinstance(pixel_stride, bool) or int(pixel_stride) != pixel_stride or pixel_stride < 0:
        raise EpisodeError(f"the pixel stride must be a whole number >= 0 (0: no pixel space). Got {pixel_stride!r}")
    truth = np.asarray(truth, np.float64)
    if truth.shape != (tour.num_frames, 3):
        raise EpisodeError(f"tour {tour.tour_id}: truth must be ({tour.num_frames}, 3) poses. Got {truth.shape}")
    cache = scene_cache if scene_cache is not None else {}
    renderer_for = renderer_cache(scene, camera.hfov_deg, cache)
    true_tour = Tour(tour.tour_id, tour.scene_id, tour.spec, tour.actions, truth, tour.collisions, tour.metadata)
    obs = render_tour(true_tour, renderer_for((camera.height, camera.width)), cache_dir=cache_dir)
    if encoder is None:
        feats, feature_source, ego_labels = oracle_features(obs.semantic), "oracle", obs.semantic
    else:
        feats, ego_labels = learned_features(encoder, obs.rgb, obs.depth, with_labels=True)
        feature_source = f"learned:{encoder.feature_dim}"
    house = map_frame_for_scene(scene, cell_size_m=cell_size_m)
    key = ("topdown", scene.scene_id, cell_size_m)
    if key not in cache:
        cache[key] = topdown_maps(scene, house)
    td = cache[key]
    vis = visibility(obs.semantic, obs.instance, min_pixels=min_instance_pixels)
    steps = None
    if step_side:
        steps = F.adaptive_avg_pool2d(feats.float(), int(step_side)).to(torch.float16)
    pix = None
    if pixel_stride:
        o = int(pixel_stride) // 2  # the pixels pixel_cells samples
        pix = np.ascontiguousarray(np.asarray(obs.instance)[:, o::int(pixel_stride), o::int(pixel_stride)], np.int32)
    return TourView(true_tour, truth, np.asarray(obs.depth, np.float32), feats.to(torch.float16), feature_source,
                    np.asarray(ego_labels, np.uint8), vis, camera, house, td.semantic, td.instance, steps,
                    int(pixel_stride), pix)


def place_episode(view: TourView, *, estimate: np.ndarray, pose_source: str, crop_cells: int | None) -> Episode:
    """The :class:`Episode` of ``view`` with its frames placed at ``estimate`` (steps 3, 4, 6's cells, 7, 8)."""
    tour, truth = view.tour, view.truth
    estimate = np.asarray(estimate, np.float64)
    if estimate.shape != truth.shape:
        raise EpisodeError(f"tour {tour.tour_id}: truth and estimate must be ({tour.num_frames}, 3) poses. Got "
                           f"{truth.shape} and {estimate.shape}")
    house = view.house
    proj = project_frames(view.depth, estimate, view.camera, house)
    if crop_cells is not None:
        frame = crop_frame(house, proj, crop_cells)
        proj = restrict(proj, frame)
    else:
        frame = house
    gt_sem = crop_map(view.topdown_semantic, house, frame)
    gt_ins = crop_map(view.topdown_instance, house, frame)
    qs, answers = [], []
    for q in tour_questions(view.visibility):
        a = answer_map(q, view.visibility, gt_ins)
        if a.any():  # a seen instance can lack top-down cells (under another object): nothing to answer
            qs.append(q)
            answers.append(a)
    sel = select_features(view.features, proj)
    labels = torch.from_numpy(view.ego_labels.reshape(view.ego_labels.shape[0], -1))[proj.frame, proj.pixel].numpy()
    err = estimate[:, :2] - truth[:, :2]
    return Episode(tour.tour_id, tour.scene_id, pose_source, view.feature_source, frame, proj, sel.float(), gt_sem,
                   gt_ins, tuple(qs), np.stack(answers) if answers else np.zeros((0, *frame.shape), bool),
                   labels.astype(np.uint8), float(np.sqrt(np.mean(np.sum(err * err, axis=1)))), view.steps,
                   None if crop_cells is None else int(crop_cells), *_pixel_space(view, estimate, frame))


def _pixel_space(view: TourView, estimate: np.ndarray, frame: MapFrame) -> tuple[np.ndarray | None, np.ndarray | None]:
    if not view.pixel_stride:
        return None, None
    cells = pixel_cells(view.depth, estimate, view.camera, frame, stride=view.pixel_stride)
    return cells.numpy().astype(np.int32), view.pixel_instances


def pixel_space(ep: Episode, q: int, pred: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Question ``q``'s answer in the egocentric pixel output space: ``(predicted (T, h, w) float32,
    GT (T, h, w) bool)`` over the episode's sampled pixels. Each pixel takes the top-down prediction
    ``pred`` of the cell it lands in (0 where it lands in none); the GT is the pixels that show one of
    the answer's instances (those of its top-down cells)."""
    if ep.pixel_cells is None or ep.pixel_instances is None:
        raise EpisodeError(f"episode {ep.tour_id} keeps no pixel output space (rebuild it with 'posenoise memory "
                           "build', `pixel_stride` > 0)", param="episodes_dir")
    p = np.asarray(pred, dtype=np.float32)
    if p.shape != ep.map_frame.shape:
        raise EpisodeError(f"a prediction {p.shape} for episode {ep.tour_id}'s {ep.map_frame.shape} cells")
    cells = ep.pixel_cells
    out = np.where(cells >= 0, p.reshape(-1)[np.maximum(cells, 0)], np.float32(0.0))
    ids = np.unique(ep.gt_instance[ep.answers[q]])
    return out, np.isin(ep.pixel_instances, ids[ids > 0])


def build_episode(tour: Tour, scene: Scene, *, truth: np.ndarray, estimate: np.ndarray, pose_source: str,
                  camera: Camera, cell_size_m: float, crop_cells: int | None, encoder: EgoEncoder | None = None,
                  min_instance_pixels: int = 100, cache_dir: str | os.PathLike | None = None,
                  scene_cache: dict | None = None, step_side: int = 0, pixel_stride: int = 0) -> Episode:
    """Build the :class:`Episode` of ``tour`` (module docstring): :func:`observe_tour`, then
    :func:`place_episode`.

    Args:
        truth: ``(T + 1, 3)`` world ``(x, z, yaw)`` poses the frames are rendered at.
        estimate: ``(T + 1, 3)`` poses the memory places the frames at.
        pose_source: how the estimate was made, stored with the episode (e.g. ``"gt"``).
        camera: the frames' camera (sim resolution).
        cell_size_m: the map cell size.
        crop_cells: a square crop around the observed cells (short tours), or None for the whole house.
        encoder: an :class:`~posenoise.emqa.features.EgoEncoder` for learned features; None for oracle.
        min_instance_pixels: the "seen" threshold of the questions.
        cache_dir: where rendered frames are cached.
        scene_cache: a dict reused across tours: the GT maps (per scene and cell size) and the
            renderers (per scene and image size) are built once, not per tour.
        step_side: keep the per-step volumes pooled to this side (0: none; module docstring, step 5).
        pixel_stride: keep the pixel output space at every ``pixel_stride``-th pixel (0: none; step 6).
    """
    truth, estimate = np.asarray(truth, np.float64), np.asarray(estimate, np.float64)
    if truth.shape != (tour.num_frames, 3) or estimate.shape != truth.shape:
        raise EpisodeError(f"tour {tour.tour_id}: truth and estimate must be ({tour.num_frames}, 3) poses. Got "
                           f"{truth.shape} and {estimate.shape}")
    view = observe_tour(tour, scene, truth=truth, camera=camera, cell_size_m=cell_size_m, encoder=encoder,
                        min_instance_pixels=min_instance_pixels, cache_dir=cache_dir, scene_cache=scene_cache,
                        step_side=step_side, pixel_stride=pixel_stride)
    return place_episode(view, estimate=estimate, pose_source=pose_source, crop_cells=crop_cells)


def save_episode(ep: Episode, directory: str | os.PathLike) -> Path:
    """Write ``<directory>/<tour_id>.npz`` atomically (features stored as float16)."""
    mf = ep.map_frame
    buf = io.BytesIO()
    extra = {} if ep.steps is None else {"steps": ep.steps.numpy().astype(np.float16)}
    extra["crop_cells"] = np.int64(ep.crop_cells or 0)  # 0: the whole house
    if ep.pixel_cells is not None:
        extra.update(pixel_cells=ep.pixel_cells, pixel_instances=ep.pixel_instances)
    np.savez_compressed(
        buf, version=np.int64(EPISODE_VERSION), tour_id=ep.tour_id, scene_id=ep.scene_id, pose_source=ep.pose_source,
        feature_source=ep.feature_source, map_frame=np.array([mf.x_min, mf.z_min, mf.cell_size_m, mf.rows, mf.cols]),
        frame=ep.projection.frame.numpy(), cell=ep.projection.cell.numpy(), pixel=ep.projection.pixel.numpy(),
        height=ep.projection.height.numpy().astype(np.float32),
        meta=np.array([ep.projection.num_frames, *ep.projection.image_hw]),
        selected=ep.selected.numpy().astype(np.float16), gt_semantic=ep.gt_semantic, gt_instance=ep.gt_instance,
        question_kinds=np.array([q.kind for q in ep.questions], dtype="U5"),
        question_categories=np.array([q.category for q in ep.questions], dtype="U16"),
        answers=np.packbits(ep.answers, axis=-1), answers_shape=np.array(ep.answers.shape),
        labels=ep.labels, pose_rmse_m=np.float64(ep.pose_rmse_m), **extra)
    return atomic_write_bytes(Path(directory) / f"{ep.tour_id}.npz", buf.getvalue())


def load_episode(path: str | os.PathLike) -> Episode:
    """Read an episode file; :class:`EpisodeError` naming the file when it cannot be used."""
    p = Path(path)
    try:
        with np.load(p, allow_pickle=False) as z:
            if int(z["version"]) != EPISODE_VERSION:
                raise EpisodeError(f"{p}: episode version {int(z['version'])}; this posenoise reads version "
                                   f"{EPISODE_VERSION} (rebuild it with 'posenoise memory build')")
            x_min, z_min, cell, rows, cols = z["map_frame"].tolist()
            mf = MapFrame(float(x_min), float(z_min), float(cell), int(rows), int(cols))
            t, h, w = (int(v) for v in z["meta"])
            proj = Projection(torch.from_numpy(z["frame"]), torch.from_numpy(z["cell"]), torch.from_numpy(z["pixel"]),
                              torch.from_numpy(z["height"].astype(np.float64)), mf, t, (h, w))
            shape = tuple(int(v) for v in z["answers_shape"])
            answers = np.unpackbits(z["answers"], axis=-1, count=shape[-1]).astype(bool).reshape(shape)
            qs = tuple(Question(str(k), str(c)) for k, c in zip(z["question_kinds"], z["question_categories"]))
            steps = torch.from_numpy(z["steps"]) if "steps" in z.files else None  # optional: older files lack it
            crop = int(z["crop_cells"]) if "crop_cells" in z.files else 0
            pix = (z["pixel_cells"], z["pixel_instances"]) if "pixel_cells" in z.files else (None, None)
            return Episode(str(z["tour_id"]), str(z["scene_id"]), str(z["pose_source"]), str(z["feature_source"]), mf,
                           proj, torch.from_numpy(z["selected"].astype(np.float32)), z["gt_semantic"], z["gt_instance"],
                           qs, answers, z["labels"], float(z["pose_rmse_m"]), steps, crop or None, *pix)
    except EpisodeError:
        raise
    except FileNotFoundError:
        raise EpisodeError(f"{p}: no such episode file") from None
    except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError) as exc:
        raise EpisodeError(f"{p}: not a readable episode file ({type(exc).__name__}: {exc})") from None

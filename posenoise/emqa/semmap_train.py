"""``posenoise semmap train|eval``: SMNet-style semantic mapping on episodes (``memory build``).

train  episodes of ``--episodes DIR`` (short tours, cropped: SMNet's training crops) split by house
       (``split_by_scene``, 80/20) into train and val; a :class:`~posenoise.emqa.semmap.SemanticMapper`
       (GRU memory + decoder, end to end) trained with the observed-cell cross-entropy, one episode
       per step, Adam; after every epoch the val mIoU. Writes ``model.pt``, ``log.csv``, ``results.json``.
eval   on the episodes of another directory (full tours of held-out houses): rows ``SMNet`` (the
       model) and ``EgoSemSeg`` (the egocentric labels projected, no memory), each with ``miou``,
       ``acc``, ``bf1`` (one confusion matrix and one set of boundary counts pooled over the episodes'
       observed cells), and ``semmap.png`` (GT against predictions, first episodes).
"""

from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np
import torch

from posenoise.config import Config, computed_config, seed_stream
from posenoise.datasets.scenes import NUM_CLASSES
from posenoise.datasets.topdown import MapFrame
from posenoise.emqa.episodes import Episode, load_episode
from posenoise.emqa.memory import Projection
from posenoise.emqa.semmap import SemanticMapper, egosemseg_map, semmap_loss
from posenoise.distributed import SequentialNorms
from posenoise.errors import PosenoiseError
from posenoise.figures import png_bytes
from posenoise.metrics import boundary_counts, boundary_f1, confusion_matrix, segmentation_scores
from posenoise.runs import open_run
from posenoise.seeding import init_parameters, isolated, torch_generator
from posenoise.training import CHECKPOINT, EventLog, FitResult, Runtime, Stopping, fit

__all__ = ["SEMMAP_FORMAT", "EpochEpisodes", "load_episodes", "split_episodes", "new_mapper", "dihedral", "window",
           "random_window", "train_mapper",
           "semmap_train", "semmap_eval", "save_mapper", "load_mapper", "check_episodes", "predict_semmap", "score_semmaps"]

SEMMAP_FORMAT = "posenoise.semmap.model"
SEMMAP_VERSION = 1

EpochEpisodes = Callable[[int], Sequence[Episode]]  # epoch (0-based) -> that epoch's training episodes


def load_episodes(directory: str | os.PathLike) -> list[Episode]:
    """Every ``*.npz`` episode of a ``memory build`` directory, sorted by file name."""
    d = Path(directory)
    paths = sorted(d.glob("*.npz")) if d.is_dir() else []
    if not paths:
        raise PosenoiseError(f"{d}: no episode files (make them with 'posenoise memory build')", param="episodes_dir")
    return [load_episode(p) for p in paths]


def split_episodes(episodes: list[Episode], *, seed: int, val_fraction: float = 0.2) -> tuple[list[Episode], list[Episode]]:
    """Train and val episodes split by house (never the same house in both)."""
    from posenoise.datasets.vo_pairs import split_by_scene

    houses = sorted({e.scene_id for e in episodes})
    if len(houses) < 2:
        raise PosenoiseError(f"the episodes come from {len(houses)} house; a train/val split by house needs 2 or more")
    tr, va = split_by_scene(len(houses), val_fraction=val_fraction, seed=seed)
    val_houses = {houses[i] for i in va}
    return [e for e in episodes if e.scene_id not in val_houses], [e for e in episodes if e.scene_id in val_houses]


@torch.no_grad()
def predict_semmap(model: SemanticMapper, ep: Episode) -> tuple[np.ndarray, np.ndarray]:
    """``(predicted labels (rows, cols), observed (rows, cols))`` of one episode (eval mode)."""
    from posenoise.devices import exact_float32

    model.eval()
    dev = next(model.parameters()).device
    with exact_float32(dev):
        logits, mem = model(ep.selected.to(dev), ep.projection)
    return logits.argmax(0).cpu().numpy(), mem.observed.cpu().numpy()


def score_semmaps(preds: list[np.ndarray], episodes: list[Episode], observed: list[np.ndarray]) -> dict[str, float]:
    """``miou``, ``acc``, ``bf1`` pooled over the episodes' observed cells (SMNet's protocol)."""
    conf = np.zeros((NUM_CLASSES, NUM_CLASSES), np.int64)
    bc = np.zeros((4, NUM_CLASSES - 1), np.int64)
    for p, ep, obs in zip(preds, episodes, observed):
        conf += confusion_matrix(p, ep.gt_semantic, NUM_CLASSES, mask=obs)
        bc += boundary_counts(p, ep.gt_semantic, NUM_CLASSES, mask=obs)
    sc = segmentation_scores(conf)
    return {"miou": sc.miou, "acc": sc.acc, "bf1": boundary_f1(bc)[1], "observed_cells": int(conf.sum())}


def save_mapper(model: SemanticMapper, path: str | os.PathLike, epochs: int) -> Path:
    """Write a mapper archive (``load_mapper`` reads it); ``epochs``: the epoch its weights are from."""
    from posenoise.vo.checkpoints import save_archive

    return save_archive({"format": SEMMAP_FORMAT, "version": SEMMAP_VERSION, "feature_dim": model.feature_dim,
                         "memory_dim": model.memory_dim, "update": model.update, "cell_size_m": model.cell_size_m,
                         "decoder_width": model.decoder_width, "epochs": epochs, "state_dict": model.state_dict()}, path)


def load_mapper(path: str | os.PathLike) -> SemanticMapper:
    """A trained mapper (``semmap train --out DIR``: ``DIR/model.pt`` or the directory)."""
    from posenoise.vo.checkpoints import load_archive  # its errors are PosenoiseErrors naming the file

    p = Path(path)
    p = p / "model.pt" if p.is_dir() else p
    rec = load_archive(p, fmt=SEMMAP_FORMAT, version=SEMMAP_VERSION, what="semantic-map model")
    model = SemanticMapper(rec["feature_dim"], rec["memory_dim"], update=rec["update"], cell_size_m=rec["cell_size_m"],
                           decoder_width=rec.get("decoder_width", 128))
    try:
        model.load_state_dict(rec["state_dict"])
    except (RuntimeError, KeyError) as exc:
        raise PosenoiseError(f"{p}: the weights do not fit the model ({str(exc).splitlines()[0]})") from None
    return model.eval()


def check_episodes(model: SemanticMapper, episodes: Sequence[Episode], where: str) -> None:
    """Refuse episodes built at another cell size or feature width than ``model``'s."""
    for ep in episodes:
        if abs(ep.cell_size_m - model.cell_size_m) > 1e-9:
            raise PosenoiseError(f"{where}: episode {ep.tour_id} was built at {ep.cell_size_m} m cells; the model "
                                 f"expects {model.cell_size_m} m (build them with memory.cell_size_m="
                                 f"{model.cell_size_m})")
        if ep.selected.shape[1] != model.feature_dim:
            raise PosenoiseError(f"{where}: episode {ep.tour_id} has {ep.selected.shape[1]}-d features; the model "
                                 f"takes {model.feature_dim}-d")


def new_mapper(feature_dim: int, memory_dim: int, *, cell_size_m: float, seed: int, update: str = "gru",
               decoder_width: int = 128, init: str | os.PathLike | None = None) -> SemanticMapper:
    """A fresh mapper drawn from ``seed_stream(seed, "semmap_init")``, or with ``init`` (a ``semmap
    train`` directory of the same sizes) that model's weights: the start of a fine-tuning."""
    with isolated():
        model = SemanticMapper(feature_dim, memory_dim, update=update, cell_size_m=cell_size_m,
                               decoder_width=decoder_width)
    init_parameters(model, torch_generator(seed_stream(seed, "semmap_init")))  # the trainer's own stream
    if init is not None:
        start = load_mapper(init)
        sizes = lambda m: (m.feature_dim, m.memory_dim, m.update, m.cell_size_m, m.decoder_width)  # noqa: E731
        if sizes(start) != sizes(model):
            raise PosenoiseError(f"{init}: a {start.feature_dim}->{start.memory_dim} {start.update} mapper at "
                                 f"{start.cell_size_m} m cells (decoder width {start.decoder_width}); these episodes "
                                 f"need {model.feature_dim}->{model.memory_dim} {model.update} at {model.cell_size_m} m "
                                 f"(decoder width {model.decoder_width})", param="init")
        model.load_state_dict(start.state_dict())
    return model


def dihedral(ep: Episode, k: int, flip: bool) -> tuple[Projection, np.ndarray]:
    """The projection and GT map of a square episode mirrored left-right (``flip``) and then turned by
    ``k`` quarter turns as ``np.rot90``: the same memory problem seen from another heading, so a
    mapper trained on a few houses cannot learn their layouts' orientation."""
    n = ep.map_frame.rows
    if ep.map_frame.cols != n:
        raise PosenoiseError(f"episode {ep.tour_id}: only square maps (crops) can be turned. Got {ep.map_frame.shape}")
    r, c = ep.projection.cell // n, ep.projection.cell % n
    gt = ep.gt_semantic
    if flip:
        c, gt = n - 1 - c, gt[:, ::-1]
    for _ in range(k % 4):
        r, c = n - 1 - c, r
    p = ep.projection
    return (Projection(p.frame, r * n + c, p.pixel, p.height, p.map_frame, p.num_frames, p.image_hw),
            np.ascontiguousarray(np.rot90(gt, k % 4)))


def window(projection: Projection, gt: np.ndarray, selected: torch.Tensor, *, top: int, left: int,
           size: int) -> tuple[Projection, np.ndarray, torch.Tensor]:
    """The ``size x size`` cells of a map from ``(top, left)``: the projection's points inside it (and
    their selected features), renumbered on the window, and the GT map cut to it. The memory of a
    window is the window of the memory (the update is per cell), so a mapper can train on windows of
    a crop and run on the whole crop or house."""
    mf = projection.map_frame
    if not (0 < size <= min(mf.rows, mf.cols)) or not (0 <= top <= mf.rows - size) or not (0 <= left <= mf.cols - size):
        raise PosenoiseError(f"a {size}-cell window at ({top}, {left}) does not fit a {mf.rows}x{mf.cols} map")
    sub = MapFrame(mf.x_min + left * mf.cell_size_m, mf.z_min + top * mf.cell_size_m, mf.cell_size_m, size, size)
    r, c = projection.cell // mf.cols - top, projection.cell % mf.cols - left
    keep = (r >= 0) & (r < size) & (c >= 0) & (c < size)
    p = projection
    return (Projection(p.frame[keep], r[keep] * size + c[keep], p.pixel[keep], p.height[keep], sub, p.num_frames,
                       p.image_hw),
            np.ascontiguousarray(gt[top:top + size, left:left + size]), selected[keep])


def random_window(projection: Projection, size: int, rng: np.random.Generator) -> tuple[int, int]:
    """``(top, left)`` of a ``size``-cell window centred on one of the projection's points drawn at
    random (so a window sees what the tour saw, in proportion), clamped into the map."""
    mf = projection.map_frame
    if len(projection) == 0:
        return (mf.rows - size) // 2, (mf.cols - size) // 2
    cell = int(projection.cell[int(rng.integers(len(projection)))])
    clamp = lambda v, n: int(min(max(v - size // 2, 0), n - size))  # noqa: E731
    return clamp(cell // mf.cols, mf.rows), clamp(cell % mf.cols, mf.cols)


def _views(episodes: Sequence[Episode], order: np.ndarray, turns: np.ndarray, windows: np.random.Generator, *,
           augment: bool, window_cells: int) -> Iterator[tuple[Projection, np.ndarray, torch.Tensor]]:
    """``(projection, GT map, selected features)`` of each training episode in ``order``, as a step
    sees it (turned by ``turns`` with ``augment``, cut to a window drawn from ``windows`` with
    ``window_cells``). Every data-parallel process walks all of them, so the draws stay in step."""
    for i in order:
        ep = episodes[int(i)]
        proj, gt = dihedral(ep, int(turns[i]) % 4, bool(turns[i] >= 4)) if augment else (ep.projection, ep.gt_semantic)
        selected = ep.selected
        if window_cells and window_cells < min(proj.map_frame.rows, proj.map_frame.cols):
            top, left = random_window(proj, window_cells, windows)
            proj, gt, selected = window(proj, gt, selected, top=top, left=left, size=window_cells)
        yield proj, gt, selected


def _check_batch(batch_episodes: int) -> None:
    if isinstance(batch_episodes, bool) or not isinstance(batch_episodes, int) or batch_episodes < 1:
        raise PosenoiseError(f"batch_episodes must be an integer >= 1. Got {batch_episodes!r}", param="batch_episodes")


def train_mapper(model: SemanticMapper, train: EpochEpisodes, val: Sequence[Episode], out: str | os.PathLike, *,
                 seed: int, stopping: Stopping, lr: float = 1e-3, augment: bool = False, window_cells: int = 0,
                 batch_episodes: int = 1, progress: bool = False, key: Any = None, tensorboard: bool = True,
                 runtime: Runtime | None = None) -> FitResult:
    """Train ``model`` on ``train(epoch)`` (the episodes of each epoch: fixed, or a fresh noise draw)
    until its mIoU on ``val`` stops improving (:func:`posenoise.training.fit`); writes ``log.csv``
    (the learning curve) into ``out`` after every epoch and leaves the best weights in ``model``.
    With ``augment`` each training episode is seen under a random :func:`dihedral` transform (its
    own stream ``semmap_augment:<epoch>``); with ``window_cells`` (0: the whole map) only a random
    :func:`window` of that many cells a side is trained on (:func:`random_window`, stream
    ``semmap_window:<epoch>``): a step of a 128-cell window costs about 0.4 of a 250-cell crop's, and
    it keeps about 0.4 of the crop's points (docs/fig8.md). With ``tensorboard`` the epochs' rows also go
    to TensorBoard events under ``out/tensorboard``.

    A step is ``batch_episodes`` episodes (the last of an epoch may hold fewer), the mean of their
    losses; one episode a step is SMNet's. ``runtime``: the model's device (``model`` must be on it;
    the memories are built there, in float32: the GRU's in-place state update takes no autocast) and
    the data-parallel processes: each takes its share of every step's episodes and the gradients are
    added before the step, so N processes take one's steps (with one episode a step, only one
    process works at a time: give ``batch_episodes`` >= N)."""
    _check_batch(batch_episodes)
    out = Path(out)
    rt = runtime if runtime is not None else Runtime.create("cpu")
    if rt.scaler.is_enabled():  # float32 throughout: a float16 gradient scaler would only skip steps
        rt = dataclasses.replace(rt, scaler=torch.amp.GradScaler(rt.device.type, enabled=False))
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    norms = SequentialNorms(model, rt.parallel)  # the decoder's BatchNorm averages: one process's

    def train_epoch(epoch: int) -> dict[str, Any]:
        te = time.perf_counter()
        episodes = train(epoch)
        model.train()
        order = np.random.default_rng(seed_stream(seed, f"semmap_order:{epoch}")).permutation(len(episodes))
        turns = np.random.default_rng(seed_stream(seed, f"semmap_augment:{epoch}")).integers(0, 8, len(episodes))
        views = _views(episodes, order, turns, np.random.default_rng(seed_stream(seed, f"semmap_window:{epoch}")),
                       augment=augment, window_cells=window_cells)
        total, dev = 0.0, rt.device
        opt.zero_grad(set_to_none=True)
        for start in range(0, len(order), batch_episodes):
            group = [next(views) for _ in range(min(batch_episodes, len(order) - start))]
            mine, n = rt.share(len(group)), len(group)
            norms.start()
            for position, (proj, gt, selected) in zip(range(mine.start, mine.stop), group[mine]):
                with norms.sample(position, n):
                    logits, mem = model(selected.to(dev), proj)
                loss = semmap_loss(logits, torch.from_numpy(gt.astype(np.int64)).to(dev), mem.observed)
                rt.backward(loss / n)
                total += float(loss.detach())
            norms.finish(n)
            rt.apply(opt)
        if rt.parallel.active:
            (total,) = rt.total([total])
        return {"train_loss": total / max(1, len(episodes)), "train_seconds": round(time.perf_counter() - te, 2)}

    def validate() -> dict[str, Any]:
        preds = [predict_semmap(model, ep) for ep in val]
        s = score_semmaps([p for p, _ in preds], list(val), [o for _, o in preds])
        return {"val_miou": s["miou"], "val_acc": s["acc"], "val_bf1": s["bf1"]}

    result = fit(model, opt, stopping=stopping, train_epoch=train_epoch, validate=validate, score="val_miou",
                 directory=out, curve=out / "log.csv", progress=progress and rt.is_main, desc="semmap epochs",
                 key=key, events=EventLog(out, enabled=rt.is_main) if tensorboard else None, runtime=rt)
    return result


def semmap_train(cfg: Config, episodes_dir: str | os.PathLike, out: str | os.PathLike, *, update: str = "gru",
                 stopping: Stopping, lr: float = 1e-3, batch_episodes: int = 1, init: str | os.PathLike | None = None,
                 force: bool = False, progress: bool = True, resume_key: Any = None,
                 runtime: Runtime | None = None) -> dict[str, Any]:
    """Train a mapper on the episodes of ``episodes_dir`` into ``out`` (module docstring); with ``init``
    (a ``semmap train`` directory) start from its weights (fine-tuning) instead of a fresh model. An
    interrupted training in ``out`` resumes from its checkpoint when it was started under the same key
    (``resume_key``, by default the whole configuration and the parameters: a study passes its stage's
    key); ``force`` starts it over. ``batch_episodes``: episodes a step (:func:`train_mapper`);
    ``runtime``: the device and data-parallel processes (None: one process on ``cfg.runtime.device``;
    only rank 0 writes)."""
    _check_batch(batch_episodes)
    rt = runtime if runtime is not None else Runtime.create(cfg.runtime.device)
    episodes = load_episodes(episodes_dir)
    train, val = split_episodes(episodes, seed=cfg.seed)
    model = new_mapper(int(train[0].selected.shape[1]), cfg.memory.memory_dim, cell_size_m=train[0].cell_size_m,
                       seed=cfg.seed, update=update, decoder_width=cfg.memory.decoder_width, init=init)
    check_episodes(model, episodes, str(episodes_dir))
    params = dict(episodes=str(Path(episodes_dir).resolve()), update=update, patience=stopping.patience,
                  max_epochs=stopping.max_epochs, lr=lr, train_episodes=len(train), val_episodes=len(val),
                  init=None if init is None else str(Path(init).resolve()),
                  # SMNet's one episode a step is what runs made before the option recorded (and resume under)
                  **({"batch_episodes": batch_episodes} if batch_episodes != 1 else {}))

    def opened():
        run = open_run(out, experiment="semmap_train", config=cfg, force=force, **params)
        if force:
            (run.path / CHECKPOINT).unlink(missing_ok=True)
        return run

    run = rt.main_only(opened)  # the others wait for it: none reads a checkpoint that force is removing
    t0 = time.perf_counter()
    result = train_mapper(model.to(rt.device), lambda epoch: train, val, Path(out), seed=cfg.seed, stopping=stopping,
                          lr=lr, batch_episodes=batch_episodes, progress=progress, runtime=rt,
                          key={"config": computed_config(cfg), **params} if resume_key is None else resume_key)
    best = result.history[result.best_epoch - 1]

    def written() -> None:
        save_mapper(model.cpu(), run.artifact("model.pt"), result.best_epoch)
        run.write_results([best], seconds=round(time.perf_counter() - t0, 1), device=str(rt.device),
                          processes=rt.parallel.world, precision="float32", batch_episodes=batch_episodes,
                          **result.summary())

    rt.main_only(written)  # the files exist when any process returns (a failure stops them all)
    return {**best, **result.summary()}


def _plot(episodes: list[Episode], preds: dict[str, list[np.ndarray]], observed: list[np.ndarray]) -> bytes:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = min(3, len(episodes))
    cols = ["GT"] + list(preds)
    fig, axes = plt.subplots(n, len(cols), figsize=(3 * len(cols), 3 * n), squeeze=False)
    for r in range(n):
        for c, name in enumerate(cols):
            m = episodes[r].gt_semantic if name == "GT" else preds[name][r]
            axes[r, c].imshow(np.where(observed[r], m, 0), cmap="tab20", vmin=0, vmax=NUM_CLASSES, interpolation="nearest")
            axes[r, c].set_title(f"{episodes[r].tour_id}: {name}" if c == 0 else name, fontsize=8)
            axes[r, c].axis("off")
    fig.tight_layout()
    data = png_bytes(fig, dpi=90)
    plt.close(fig)
    return data


def semmap_eval(model_path: str | os.PathLike, episodes_dir: str | os.PathLike, out: str | os.PathLike, *,
                force: bool = False, device: str = "cpu") -> list[dict[str, Any]]:
    """Score the model and EgoSemSeg on the episodes of ``episodes_dir`` (module docstring); the model
    runs on ``device`` (posenoise.devices.DEVICE_HELP)."""
    from posenoise.devices import resolve_device

    model = load_mapper(model_path).to(resolve_device(device))
    episodes = load_episodes(episodes_dir)
    check_episodes(model, episodes, str(episodes_dir))
    run = open_run(out, experiment="semmap_eval", force=force, model=str(Path(model_path).resolve()),
                   episodes=str(Path(episodes_dir).resolve()))
    smnet, observed = zip(*(predict_semmap(model, ep) for ep in episodes))
    ego = [egosemseg_map(torch.from_numpy(ep.labels.astype(np.int64)), ep.projection).numpy() for ep in episodes]
    rows = []
    for name, preds in (("SMNet", list(smnet)), ("EgoSemSeg", ego)):
        rows.append({"method": name, **score_semmaps(preds, episodes, list(observed)), "episodes": len(episodes),
                     "pose_source": episodes[0].pose_source, "features": episodes[0].feature_source})
    run.write_bytes("semmap.png", _plot(episodes, {"SMNet": list(smnet), "EgoSemSeg": ego}, list(observed)))
    run.write_results(rows)
    return rows

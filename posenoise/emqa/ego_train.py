"""``posenoise ego train``: the learned egocentric encoder, trained on simulator frames.

Frames: ``ego.houses`` houses generated from ``seed_stream(seed, "ego_houses")`` (never the houses
of ``scenes make``, where the evaluation tours are), split 80/20 by house; in each house, poses
uniform over the largest navigable component with a uniform heading (house ``k`` draws from
``seed_stream(seed, "ego_poses:<k>")``); RGB, depth and semantic labels rendered at
``ego.image_height x ego.image_width``. Loss: per-pixel cross-entropy over the 13 classes; Adam
(``ego.lr``, constant or with ``ego.schedule: onecycle`` a one-cycle schedule peaking at 2 lr);
with ``ego.augment`` each training frame is mirrored left-right with probability 1/2 (its own
stream ``ego_flip:<epoch>``); ``ego.levels``: a 3- or 4-level U-Net. Writes ``model.pt`` (:func:`posenoise.emqa.features.save_ego_model`),
``log.csv`` (per epoch: train loss, val pixel accuracy and mIoU) and ``results.json``.
"""

from __future__ import annotations

import os
import time
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from posenoise.config import Config, seed_stream
from posenoise.datasets.navigation import build_navgrid
from posenoise.datasets.render import Camera, Renderer
from posenoise.datasets.scenes import NUM_CLASSES
from posenoise.emqa.features import EgoEncoder, ego_input, save_ego_model
from posenoise.metrics import confusion_matrix, segmentation_scores
from posenoise.progress import progress_bar
from posenoise.runs import open_run
from posenoise.seeding import init_parameters, isolated, torch_generator
from posenoise.training import EventLog, Runtime

__all__ = ["ego_frames", "train_ego"]


def ego_frames(cfg: Config) -> dict[str, dict[str, np.ndarray]]:
    """``{"train" | "val": {"rgb", "depth", "semantic"}}`` rendered frames (module docstring)."""
    from posenoise.datasets.houses import generate_house
    from posenoise.datasets.vo_pairs import split_by_scene

    ego = cfg.ego
    children = seed_stream(cfg.seed, "ego_houses").spawn(ego.houses)
    scenes = [generate_house(c, scene_id=f"ego_house_{i:04d}") for i, c in enumerate(children)]
    train, val = split_by_scene(len(scenes), val_fraction=0.2, seed=cfg.seed)
    camera = Camera(ego.image_width, ego.image_height, cfg.sim.hfov_deg)
    out = {}
    for split, idx, total in (("train", train, ego.train_frames), ("val", val, ego.val_frames)):
        counts = np.full(len(idx), total // len(idx))
        counts[: total % len(idx)] += 1
        rgb, depth, sem = [], [], []
        for k, n in zip(idx, counts):
            scene = scenes[k]
            rng = np.random.default_rng(seed_stream(cfg.seed, f"ego_poses:{k}"))
            grid = build_navgrid(scene).largest_component()
            xz = grid.sample_navigable(rng, int(n))
            yaw = rng.uniform(-np.pi, np.pi, int(n))
            f = Renderer(scene, camera).render_many(np.column_stack([xz, yaw]))
            rgb += list(f.rgb)
            depth += list(f.depth)
            sem += list(f.semantic)
        out[split] = {"rgb": np.stack(rgb), "depth": np.stack(depth), "semantic": np.stack(sem)}
    return out


@torch.no_grad()
def _evaluate(model: EgoEncoder, x: torch.Tensor, y: np.ndarray, batch_size: int, rt: Runtime) -> dict[str, float]:
    """Pixel accuracy and mIoU on the validation frames (over data-parallel processes: each scores its
    share of the frames, the confusion matrices are added)."""
    model.eval()
    conf = np.zeros((NUM_CLASSES, NUM_CLASSES), np.int64)
    share = rt.share(x.shape[0])
    for s in range(share.start, share.stop, batch_size):
        e = min(s + batch_size, share.stop)
        with rt.precision.autocast():
            pred = model(x[s:e].to(rt.device))[1].argmax(1).cpu().numpy()
        conf += confusion_matrix(pred, y[s:e], NUM_CLASSES)
    if rt.parallel.active:  # counts below 2**53 add exactly in float64
        conf = np.asarray(rt.total(conf.reshape(-1).tolist()), dtype=np.int64).reshape(conf.shape)
    sc = segmentation_scores(conf)
    return {"val_acc": sc.acc, "val_miou": sc.miou}


def _epoch(cfg: Config, model: EgoEncoder, opt, sched, x_tr: torch.Tensor, y_tr: torch.Tensor, epoch: int,
           progress: bool, rt: Runtime) -> tuple[float, int]:
    """One epoch over the training frames in batches of ``ego.batch_size`` (each process its share of
    every batch); returns ``(mean training loss, frames)`` over all processes."""
    ego = cfg.ego
    model.train()
    order = np.random.default_rng(seed_stream(cfg.seed, f"ego_order:{epoch}")).permutation(x_tr.shape[0])
    flips = np.random.default_rng(seed_stream(cfg.seed, f"ego_flip:{epoch}")).random(len(order)) < 0.5
    total, seen = 0.0, 0
    batches = range(0, len(order), ego.batch_size)
    for s in progress_bar(batches, desc=f"ego epoch {epoch + 1}/{ego.epochs}", enabled=progress, leave=False,
                          total=ego.epochs * len(batches), initial=epoch * len(batches)):
        b = torch.from_numpy(order[s:s + ego.batch_size])
        xb, yb = x_tr[b], y_tr[b]
        if ego.augment:  # a mirrored frame is as plausible a view as the frame
            f = torch.from_numpy(flips[s:s + ego.batch_size])
            xb, yb = torch.where(f[:, None, None, None], xb.flip(-1), xb), torch.where(f[:, None, None], yb.flip(-1), yb)
        xb, yb = rt.local(len(b), xb, yb)
        with rt.precision.autocast():
            logits = model(xb)[1]
        loss, part = rt.share_loss(F.cross_entropy(logits.float(), yb), xb.shape[0], len(b), logits)
        rt.step(opt, loss)
        if sched is not None:
            sched.step()
        total += part
        seen += xb.shape[0]
    if rt.parallel.active:
        total, seen = rt.total([total, seen])
    return total / seen, int(seen)


def train_ego(cfg: Config, out: str | os.PathLike, *, force: bool = False, progress: bool = True,
              runtime: Runtime | None = None, tensorboard: bool = True) -> dict[str, Any]:
    """Train the encoder of ``cfg`` into ``out`` (module docstring); returns the last epoch's row.
    ``runtime``: the device and data-parallel processes (None: one process on ``cfg.runtime.device``;
    over N processes each takes its share of every batch, only rank 0 writes); ``tensorboard``: the
    epochs' rows also as TensorBoard events under ``out/tensorboard``."""
    ego = cfg.ego
    rt = runtime if runtime is not None else Runtime.create(cfg.runtime.device)
    progress = progress and rt.is_main
    run = rt.main_only(lambda: open_run(out, experiment="ego_train", config=cfg, force=force))
    t0 = time.perf_counter()
    frames = ego_frames(cfg)
    x_tr = ego_input(frames["train"]["rgb"], frames["train"]["depth"])
    y_tr = torch.from_numpy(frames["train"]["semantic"].astype(np.int64))
    x_va = ego_input(frames["val"]["rgb"], frames["val"]["depth"])
    render_s = time.perf_counter() - t0
    with isolated():
        model = EgoEncoder(cfg.memory.feature_dim, base_width=ego.base_width, levels=ego.levels)
    init_parameters(model, torch_generator(seed_stream(cfg.seed, "ego_init")))  # the trainer's own stream
    model.to(rt.device)
    opt = torch.optim.Adam(model.parameters(), lr=ego.lr)
    events = EventLog(out, enabled=tensorboard and rt.is_main).fresh()
    steps = ego.epochs * ((x_tr.shape[0] + ego.batch_size - 1) // ego.batch_size)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=2 * ego.lr, total_steps=steps) \
        if ego.schedule == "onecycle" else None
    history = []
    for epoch in range(ego.epochs):
        te = time.perf_counter()
        loss, seen = _epoch(cfg, model, opt, sched, x_tr, y_tr, epoch, progress, rt)
        row = {"epoch": epoch + 1, "train_loss": loss, **_evaluate(model, x_va, frames["val"]["semantic"],
                                                                    ego.batch_size, rt),
               "seconds": round(time.perf_counter() - te, 2)}
        history.append(row)
        events.add({**row, "lr": opt.param_groups[0]["lr"], "samples_per_s": seen / max(row["seconds"], 1e-9)},
                   epoch + 1, skip=("epoch", "seconds"))
        if run is not None:
            run.write_csv("log.csv", list(row), [list(r.values()) for r in history])
    events.close()
    last = dict(history[-1])
    if run is not None:
        save_ego_model(model.cpu(), run.artifact("model.pt"), image_hw=(ego.image_height, ego.image_width),
                       epochs=ego.epochs)
        run.write_results([last], render_seconds=round(render_s, 1), seconds=round(time.perf_counter() - t0, 1),
                          train_frames=int(x_tr.shape[0]), val_frames=int(x_va.shape[0]), device=str(rt.device),
                          processes=rt.parallel.world, precision=rt.precision.describe())
    rt.parallel.barrier()  # the files exist when any process returns
    return last

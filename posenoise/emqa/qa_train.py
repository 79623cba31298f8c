"""``posenoise qa train|eval``: EMQA question answering on episodes (``memory build``) with a
trained mapper's memory (``semmap train``).

Samples are (episode, question) pairs. The memory of an episode is the mapper's (frozen, eval
mode) ``D`` features, plus with ``--temporal`` the S temporal bits; its sides are zero-padded up to
a multiple of 8 for LingUNet's three stride-2 levels and the answer cropped back.

The EgoBuffer baselines (``egobuffer-avg|gru|attn``, :mod:`posenoise.emqa.egobuffer`) read no mapper:
their input is the episode's per-step volumes (``memory build`` keeps them), and they train on
short-tour crops, answering a whole tour chunk by chunk.

train  ``lingunet``, ``langonly`` or an EgoBuffer model on the episodes' houses split 80/20 (``split_episodes``):
       focal loss (``qa.focal_gamma``), Adam (``qa.lr``, ``qa.weight_decay``), batch 1 with
       gradient accumulation (``qa.grad_accumulation``); val IoU per epoch. Writes ``model.pt``,
       ``log.csv``, ``results.json``.
eval   a trained model (``--trained DIR``) or ``smnetdecoder`` (no training: the mapper's
       predicted semantic map restricted to the asked category, temporal bits for first / last):
       rows with ``iou``, ``recall``, ``precision`` (mean over questions) and their pooled values,
       and the threshold-free average precision over cells (``ap`` per question averaged, ``pooled_ap``),
       and ``answers.png`` (GT against predictions for a few questions, as EMQA's Fig. 5).
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from posenoise.config import Config, QAConfig, computed_config, seed_stream
from posenoise.emqa.egobuffer import EgoBuffer, predict_whole_tour, tour_chunks
from posenoise.emqa.episodes import Episode, pixel_space
from posenoise.emqa.memory import build_memory
from posenoise.emqa.qa import (LangOnly, LingUNet, QAError, answer_probabilities, focal_loss, smnet_decoder_answer,
                               tokens_tensor)
from posenoise.emqa.semmap import SemanticMapper, egosemseg_map
from posenoise.emqa.semmap_train import EpochEpisodes, load_episodes, load_mapper, split_episodes
from posenoise.errors import PosenoiseError
from posenoise.figures import png_bytes
from posenoise.metrics import answer_scores
from posenoise.paper import PAPER_TABLE1
from posenoise.runs import open_run
from posenoise.seeding import init_parameters, isolated, torch_generator
from posenoise.training import CHECKPOINT, EventLog, FitResult, Runtime, Stopping, fit

__all__ = ["QA_MODELS", "QA_FORMAT", "EGOBUFFER_KINDS", "METHOD_NAMES", "episode_memory", "step_input", "new_qa_model",
           "save_qa_model", "train_qa", "qa_train", "qa_eval", "load_qa_model", "predict_answer"]

EGOBUFFER_KINDS = {"egobuffer-avg": "avg", "egobuffer-gru": "gru", "egobuffer-attn": "attn"}
UNTRAINED = ("smnetdecoder", "egosemseg")
QA_MODELS = ("lingunet", "langonly", *UNTRAINED, *EGOBUFFER_KINDS)
METHOD_NAMES = {"lingunet": "LingUNet", "langonly": "LangOnly", "smnetdecoder": "SMNetDecoder",
                "egosemseg": "EgoSemSeg", "egobuffer-avg": "EgoBuffer-Avg", "egobuffer-gru": "EgoBuffer-GRU",
                "egobuffer-attn": "EgoBuffer-Attn"}
# EMQA Table 1, short tours, top-down output space: IoU %
PAPER_IOU = {m: v["top-down"][0] for m, v in PAPER_TABLE1.items() if "temporal" not in m}
QA_FORMAT = "posenoise.qa.model"
QA_VERSION = 1


@torch.no_grad()
def episode_memory(mapper, ep: Episode, *, temporal: bool, segments: int) -> dict[str, torch.Tensor]:
    """The mapper's memory of an episode: ``input (1, D [+ S], R8, C8)`` zero-padded to multiples of 8,
    ``semantic (R, C)`` predicted labels, ``temporal (S, R, C)`` bool, ``observed (R, C)``."""
    mapper.eval()
    mem = mapper.memory(ep.selected, ep.projection, segments=segments)
    sem = mapper.decoder(mem.features[None])[0].argmax(0)
    x = torch.cat([mem.features, mem.temporal.float()]) if temporal else mem.features
    r, c = x.shape[1:]
    x = F.pad(x, (0, (-c) % 8, 0, (-r) % 8))[None]
    return {"input": x, "semantic": sem, "temporal": mem.temporal, "observed": mem.observed}


def step_input(ep: Episode) -> torch.Tensor:
    """``(1, T, C, s, s)`` float32: the episode's per-step volumes, the EgoBuffer models' input."""
    if ep.steps is None:
        raise PosenoiseError(f"episode {ep.tour_id} keeps no per-step volumes, which the EgoBuffer models read "
                             "(rebuild it with 'posenoise memory build', `step_side` > 0)", param="episodes_dir")
    return ep.steps[None].float()


def _samples(episodes: list[Episode]) -> list[tuple[int, int]]:
    return [(e, q) for e, ep in enumerate(episodes) for q in range(len(ep.questions))]


def _new_model(kind: str, in_dim: int, *, temporal: bool, segments: int, question_dim: int, hidden: int = 64,
               out_dim: int = 128, buffer: dict[str, int] | None = None, prior: str = "coords"):
    if kind in EGOBUFFER_KINDS:  # the tour and step vectors: 4 x hidden (256 at the paper's 64)
        b = buffer or {}
        if set(b) != {"out_size", "step_side", "chunk_steps"}:
            raise PosenoiseError(f"{kind} needs its output size, volume side and chunk length. Got {sorted(b)}")
        return EgoBuffer(in_dim, mode=EGOBUFFER_KINDS[kind], out_size=b["out_size"], step_hw=(b["step_side"],) * 2,
                         hidden=hidden, tour_dim=4 * hidden, question_dim=question_dim, out_dim=out_dim,
                         chunk_steps=b["chunk_steps"])
    cls = {"lingunet": LingUNet, "langonly": LangOnly}.get(kind)
    if cls is None:
        raise PosenoiseError(f"{kind!r}: smnetdecoder and egosemseg need no training; the trained methods are "
                             f"{', '.join(k for k in QA_MODELS if k not in UNTRAINED)}", param="kind")
    extra = {"prior": prior} if kind == "langonly" else {}
    return cls(in_dim, temporal=temporal, temporal_segments=segments, question_dim=question_dim, hidden=hidden,
               out_dim=out_dim, **extra)


def predict_answer(model, mem: dict[str, Any], ep: Episode, q: int) -> torch.Tensor:
    """``(rows, cols)`` answer probabilities of question ``q`` on the episode's grid. An EgoBuffer model
    answers a short-tour crop of its own size directly and a whole tour chunk by chunk."""
    r, c = ep.map_frame.shape
    dev = next(model.parameters()).device  # the memories live on the CPU; the model may not
    tokens = tokens_tensor([ep.questions[q]]).to(dev)
    if isinstance(model, EgoBuffer):
        if ep.crop_cells is None:
            if "chunks" not in mem:  # the tour's chunks and their crops: the same for every question
                mem["chunks"] = tour_chunks(model, ep.projection)
            return predict_whole_tour(model, mem["input"][0].to(dev), ep.projection, tokens,
                                      chunks=mem["chunks"]).cpu()
        model.check_output((r, c))
    return answer_probabilities(model(mem["input"].to(dev), tokens))[0, 0, :r, :c].cpu()


def load_qa_model(path: str | os.PathLike, *, kind: str | None = None):
    """A trained QA model and its record (``qa train --out DIR``)."""
    from posenoise.vo.checkpoints import load_archive  # its errors are PosenoiseErrors naming the file

    p = Path(path)
    p = p / "model.pt" if p.is_dir() else p
    rec = load_archive(p, fmt=QA_FORMAT, version=QA_VERSION, what="QA model")
    if kind is not None and rec["kind"] != kind:
        raise PosenoiseError(f"{p}: a {rec['kind']} model, not {kind}")
    model = _new_model(rec["kind"], rec["memory_dim"], temporal=rec["temporal"], segments=rec["segments"],
                       question_dim=rec["question_dim"], hidden=rec["hidden"], out_dim=rec["out_dim"],
                       buffer=rec.get("buffer"), prior=rec.get("prior", "none"))  # LangOnly saved before its prior
    model.load_state_dict(rec["state_dict"])
    return model.eval(), rec


def new_qa_model(kind: str, memory_dim: int, *, qa: QAConfig, temporal: bool, segments: int, seed: int,
                 cell_size_m: float, init: str | os.PathLike | None = None, buffer: dict[str, int] | None = None):
    """A fresh trainable model (``lingunet``, ``langonly`` or an EgoBuffer one, whose ``buffer`` gives
    ``out_size``, ``step_side`` and ``chunk_steps``; ``memory_dim`` is then the volumes' channels) drawn
    from ``seed_stream(seed, "qa_init:<kind>")``, or with ``init`` (a ``qa train`` directory of the same
    kind and sizes) its weights (fine-tuning)."""
    with isolated():
        model = _new_model(kind, memory_dim, temporal=temporal, segments=segments, question_dim=qa.question_dim,
                           hidden=qa.hidden, out_dim=qa.out_dim, buffer=buffer)
    init_parameters(model, torch_generator(seed_stream(seed, f"qa_init:{kind}")))  # the trainer's own stream
    if init is not None:
        start, rec = load_qa_model(init, kind=kind)
        want = {"temporal": temporal, "segments": segments, "memory_dim": memory_dim, "question_dim": qa.question_dim,
                "hidden": qa.hidden, "out_dim": qa.out_dim, "cell_size_m": cell_size_m, "buffer": buffer}
        if kind == "langonly":
            want["prior"] = model.prior
        diff = {k: (rec.get(k, "none" if k == "prior" else None), v) for k, v in want.items()
                if rec.get(k, "none" if k == "prior" else None) != v}
        if diff:
            raise PosenoiseError(f"{init}: the model differs from the one to train in "
                                 + ", ".join(f"{k} ({a} vs {b})" for k, (a, b) in diff.items()), param="init")
        model.load_state_dict(start.state_dict())
    return model


def save_qa_model(model, path: str | os.PathLike, *, kind: str, qa: QAConfig, temporal: bool, segments: int,
                  memory_dim: int, cell_size_m: float, buffer: dict[str, int] | None = None) -> Path:
    from posenoise.vo.checkpoints import save_archive

    extra = {} if buffer is None else {"buffer": dict(buffer)}  # an EgoBuffer model's sizes
    if kind == "langonly":
        extra["prior"] = model.prior
    return save_archive({"format": QA_FORMAT, "version": QA_VERSION, "kind": kind, "temporal": temporal,
                         "segments": segments, "memory_dim": memory_dim, "question_dim": qa.question_dim,
                         "hidden": qa.hidden, "out_dim": qa.out_dim, "cell_size_m": cell_size_m, **extra,
                         "state_dict": model.state_dict()}, path)


class _Memories:
    """The mapper's memories of an epoch's episodes, kept while the epoch hands in the same list (no
    mapper: the episodes' per-step volumes, for the EgoBuffer models)."""

    def __init__(self, mapper, *, temporal: bool, segments: int) -> None:
        self.mapper, self.temporal, self.segments = mapper, temporal, segments
        self.episodes: Sequence[Episode] | None = None
        self.memories: list[dict[str, torch.Tensor]] = []

    def __call__(self, episodes: Sequence[Episode]) -> list[dict[str, torch.Tensor]]:
        if episodes is not self.episodes:
            self.episodes = episodes
            self.memories = [{"input": step_input(ep)} if self.mapper is None else
                             episode_memory(self.mapper, ep, temporal=self.temporal, segments=self.segments)
                             for ep in episodes]
        return self.memories


def train_qa(model, mapper, train: EpochEpisodes, val: Sequence[Episode], out: str | os.PathLike, *, qa: QAConfig,
             temporal: bool, segments: int, seed: int, kind: str, stopping: Stopping, progress: bool = False,
             key: Any = None, tensorboard: bool = True, runtime: Runtime | None = None) -> FitResult:
    """Train ``model`` on ``mapper``'s memories of ``train(epoch)`` until its mean IoU on ``val``
    stops improving (:func:`posenoise.training.fit`); ``log.csv`` is the learning curve (and, with
    ``tensorboard``, TensorBoard events under ``out/tensorboard``).

    A step is ``qa.grad_accumulation`` questions, each one's loss divided by that number (the last
    step of an epoch may hold fewer). ``runtime``: the model's device (the mapper's memories are made on
    the CPU, once per epoch, and moved) and data-parallel processes: each takes its share of every
    step's questions and the gradients are added before the step, so N processes take one's steps."""
    out = Path(out)
    rt = runtime if runtime is not None else Runtime.create("cpu")
    val_mems = _Memories(mapper, temporal=temporal, segments=segments)
    train_mems = _Memories(mapper, temporal=temporal, segments=segments)
    va = _samples(list(val))
    if not va:
        raise PosenoiseError("the validation episodes ask no question", param="episodes_dir")
    opt = torch.optim.Adam(model.parameters(), lr=qa.lr, weight_decay=qa.weight_decay)

    def train_epoch(epoch: int) -> dict[str, Any]:
        te = time.perf_counter()
        episodes = train(epoch)
        mems, tr = train_mems(episodes), _samples(list(episodes))
        if not tr:
            raise PosenoiseError("the training episodes ask no question", param="episodes_dir")
        model.train()
        order = np.random.default_rng(seed_stream(seed, f"qa_order:{kind}:{epoch}")).permutation(len(tr))
        total, dev, g = 0.0, rt.device, qa.grad_accumulation
        opt.zero_grad(set_to_none=True)
        for start in range(0, len(order), g):
            group = order[start:start + g]
            for i in group[rt.share(len(group))]:
                e, q = tr[int(i)]
                ep = episodes[e]
                r, c = ep.map_frame.shape
                with rt.precision.autocast():
                    logits = model(mems[e]["input"].to(dev), tokens_tensor([ep.questions[q]]).to(dev))[0, 0, :r, :c]
                loss = focal_loss(logits.float(), torch.from_numpy(ep.answers[q]).float().to(dev), gamma=qa.focal_gamma)
                rt.backward(loss / g)
                total += float(loss.detach())
            rt.apply(opt)
        if rt.parallel.active:
            (total,) = rt.total([total])
        return {"train_loss": total / len(tr), "train_questions": len(tr),
                "train_seconds": round(time.perf_counter() - te, 2)}

    def validate() -> dict[str, Any]:
        model.eval()
        mems = val_mems(val)
        with torch.no_grad():
            preds = [predict_answer(model, mems[e], val[e], q).numpy() for e, q in va]
        s = answer_scores(preds, [val[e].answers[q] for e, q in va])
        return {"val_iou": s.mean_iou, "val_recall": s.mean_recall, "val_precision": s.mean_precision}

    result = fit(model, opt, stopping=stopping, train_epoch=train_epoch, validate=validate, score="val_iou",
                 directory=out, curve=out / "log.csv", progress=progress, desc=f"{kind} epochs", key=key,
                 events=EventLog(out, enabled=rt.is_main) if tensorboard else None, runtime=rt)
    return result


def qa_train(cfg: Config, episodes_dir, mapper_path, out, *, kind: str = "lingunet", temporal: bool = False,
             stopping: Stopping, init=None, force: bool = False, progress: bool = True,
             resume_key: Any = None, runtime: Runtime | None = None) -> dict[str, Any]:
    """Train a QA model (module docstring); returns the best epoch's row. With ``init`` (a ``qa train``
    directory of the same kind and sizes) start from its weights (fine-tuning). An interrupted training
    in ``out`` resumes from its checkpoint when it was started under the same key (``resume_key``, by
    default the whole configuration and the parameters: a study passes its stage's key); ``force``
    starts it over. An EgoBuffer model reads no mapper (``mapper_path`` may be None). ``runtime``: the
    model's device and data-parallel processes (:func:`train_qa`; None: one process on
    ``cfg.runtime.device``); only rank 0 writes."""
    if kind in UNTRAINED:
        raise PosenoiseError(f"{kind!r}: smnetdecoder and egosemseg need no training; the trained methods are "
                             f"{', '.join(k for k in QA_MODELS if k not in UNTRAINED)}", param="kind")
    buffered = kind in EGOBUFFER_KINDS
    if temporal and buffered:
        raise PosenoiseError(f"{kind} reads no temporal bits; drop `temporal`", param="temporal")
    mapper = None if buffered else load_mapper(_need_mapper(kind, mapper_path))
    episodes = load_episodes(episodes_dir)
    train, val = split_episodes(episodes, seed=cfg.seed)
    segs = cfg.memory.temporal_segments
    if not _samples(train) or not _samples(val):
        raise PosenoiseError(f"{episodes_dir}: {len(_samples(train))} train and {len(_samples(val))} val questions; "
                             "both need some", param="episodes_dir")
    if buffered:
        buffer = _buffer_shape(episodes, episodes_dir)
        memory_dim, cell = episodes[0].steps.shape[1], episodes[0].cell_size_m
    else:
        buffer, memory_dim, cell = None, mapper.memory_dim, mapper.cell_size_m
    model = new_qa_model(kind, memory_dim, qa=cfg.qa, temporal=temporal, segments=segs, seed=cfg.seed,
                         cell_size_m=cell, init=init, buffer=buffer)
    params = dict(kind=kind, temporal=temporal, patience=stopping.patience, max_epochs=stopping.max_epochs,
                  episodes=str(Path(episodes_dir).resolve()),
                  mapper=None if buffered else str(Path(mapper_path).resolve()),
                  train_questions=len(_samples(train)), val_questions=len(_samples(val)),
                  init=None if init is None else str(Path(init).resolve()))
    if buffer is not None:  # episodes rebuilt at another volume side must not resume this training
        params["buffer"] = buffer
    rt = runtime if runtime is not None else Runtime.create(cfg.runtime.device)
    def opened():  # rank 0, once every process has checked the inputs; its failure stops them all
        r = open_run(out, experiment="qa_train", config=cfg, force=force, **params)
        if force:
            (r.path / CHECKPOINT).unlink(missing_ok=True)
        return r

    run = rt.main_only(opened)
    t0 = time.perf_counter()
    result = train_qa(model.to(rt.device), mapper, lambda epoch: train, val, Path(out), qa=cfg.qa, temporal=temporal,
                      segments=segs, seed=cfg.seed, kind=kind, stopping=stopping, progress=progress and rt.is_main,
                      key={"config": computed_config(cfg), **params} if resume_key is None else resume_key, runtime=rt)
    best = result.history[result.best_epoch - 1]
    if run is not None:
        save_qa_model(model.cpu(), run.artifact("model.pt"), kind=kind, qa=cfg.qa, temporal=temporal, segments=segs,
                      memory_dim=memory_dim, cell_size_m=cell, buffer=buffer)
        run.write_results([best], seconds=round(time.perf_counter() - t0, 1), device=str(rt.device),
                          processes=rt.parallel.world, precision=rt.precision.describe(), **result.summary())
    rt.parallel.barrier()  # the files exist when any process returns
    return {**best, **result.summary()}


def _trained_for(kind: str, trained: str | os.PathLike | None, episodes: Sequence[Episode],
                 mapper: SemanticMapper | None) -> tuple[Any, dict[str, Any]]:
    """The trained model of ``kind`` in ``trained`` and its record, refused (naming what differs)
    unless it fits the mapper's memories or, for an EgoBuffer model, every episode's volumes, cells and
    crop (all checked before anything is written)."""
    if trained is None:
        raise PosenoiseError(f"{kind} needs `trained` (a 'qa train' directory of a {kind} model)", param="kind")
    model, rec = load_qa_model(trained, kind=kind)
    if mapper is not None:
        given = [(mapper.memory_dim, mapper.cell_size_m, "the mapper's memories")]
    else:
        given = []
        for ep in episodes:
            steps = step_input(ep)  # every episode keeps its volumes
            side = rec["buffer"]["step_side"]
            if tuple(steps.shape[3:]) != (side, side):
                raise PosenoiseError(f"{trained}: trained on {side} x {side} per-step volumes; episode {ep.tour_id} "
                                     f"keeps {steps.shape[3]} x {steps.shape[4]}", param="trained")
            if ep.crop_cells is not None:
                try:
                    model.check_output(ep.map_frame.shape)
                except QAError as exc:
                    raise PosenoiseError(f"{trained}: episode {ep.tour_id}: {exc}", param="trained") from None
            given.append((steps.shape[2], ep.cell_size_m, f"episode {ep.tour_id}'s volumes"))
    for dim, cell, what in given:
        if abs(rec["cell_size_m"] - cell) > 1e-9 or rec["memory_dim"] != dim:
            raise PosenoiseError(f"{trained}: trained on {rec['memory_dim']}-d inputs at {rec['cell_size_m']} m cells; "
                                 f"{what} are {dim}-d at {cell} m", param="trained")
    return model, rec


def _eval_memory(kind: str, mapper: SemanticMapper | None, ep: Episode, *, temporal: bool,
                 segments: int) -> dict[str, torch.Tensor]:
    """What ``kind`` answers from: the per-step volumes (EgoBuffer), the EgoSemSeg map of the episode's
    egocentric labels with the observation times' temporal bits (EgoSemSeg), or the mapper's memory."""
    if kind in EGOBUFFER_KINDS:
        return {"input": step_input(ep)}
    if kind == "egosemseg":
        seen = build_memory(ep.selected, ep.projection, update="mean", segments=segments).temporal
        return {"semantic": egosemseg_map(ep.labels, ep.projection), "temporal": seen}
    return episode_memory(mapper, ep, temporal=temporal, segments=segments)


def _scores(preds: list[np.ndarray], gts: list[np.ndarray], *, prefix: str = "", skip: bool = False) -> dict[str, Any]:
    """IoU / recall / precision (mean over questions and pooled) and average precision, keyed with
    ``prefix`` (all None with ``skip``: episodes without the pixel output space)."""
    keys = ("iou", "recall", "precision", "pooled_iou", "pooled_recall", "pooled_precision", "ap", "pooled_ap")
    if skip:
        return {prefix + k: None for k in keys}
    s = answer_scores(preds, gts, with_ap=True)
    values = (s.mean_iou, s.mean_recall, s.mean_precision, s.pooled_iou, s.pooled_recall, s.pooled_precision, s.mean_ap,
              s.pooled_ap)
    return {prefix + k: v for k, v in zip(keys, values)}


def _need_mapper(kind: str, mapper_path: str | os.PathLike | None) -> str | os.PathLike:
    if mapper_path is None:
        raise PosenoiseError(f"{kind} reads a trained mapper's memory: give `mapper_path` (a 'semmap train' directory)",
                             param="mapper_path")
    return mapper_path


def _buffer_shape(episodes: Sequence[Episode], episodes_dir: str | os.PathLike) -> dict[str, int]:
    """An EgoBuffer model's sizes from its training episodes: short-tour crops of one size and cell,
    each with its per-step volumes (the chunk length is their longest tour)."""
    for ep in episodes:
        step_input(ep)  # names the first episode without volumes
        if ep.crop_cells is None or ep.map_frame.shape != (ep.crop_cells, ep.crop_cells):
            raise PosenoiseError(f"{episodes_dir}: episode {ep.tour_id} is a whole house; the EgoBuffer models train "
                                 "on short-tour crops ('posenoise memory build' with `short`)", param="episodes_dir")
    sizes = {(ep.crop_cells, ep.steps.shape[1], ep.steps.shape[2], round(ep.cell_size_m, 9)) for ep in episodes}
    if len(sizes) != 1:
        raise PosenoiseError(f"{episodes_dir}: the episodes differ in crop, feature size, volume side or cell size "
                             f"({sorted(sizes)})", param="episodes_dir")
    (crop, _, side, _), = sizes
    return {"out_size": crop, "step_side": side, "chunk_steps": max(ep.steps.shape[0] for ep in episodes)}


def _plot(items: list[tuple[Episode, int, np.ndarray]]) -> bytes:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(items)
    fig, axes = plt.subplots(n, 2, figsize=(6, 3 * n), squeeze=False)
    for r, (ep, q, pred) in enumerate(items):
        axes[r, 0].imshow(ep.answers[q], cmap="gray", interpolation="nearest")
        axes[r, 0].set_title(f"GT: {ep.questions[q].text}", fontsize=7)
        axes[r, 1].imshow(pred, cmap="viridis", vmin=0, vmax=1, interpolation="nearest")
        axes[r, 1].set_title("prediction", fontsize=7)
        for a in axes[r]:
            a.axis("off")
    fig.tight_layout()
    data = png_bytes(fig, dpi=90)
    plt.close(fig)
    return data


def qa_eval(cfg: Config, episodes_dir, mapper_path, out, *, kind: str, trained=None, categories=None,
            force: bool = False) -> dict[str, Any]:
    """Score one QA method on every question of ``episodes_dir`` (module docstring), or only on the
    questions about ``categories``; returns its row. A trained model answers on ``cfg.runtime.device``
    (IEEE float32: posenoise.devices.exact_float32; the memories are built on the CPU and moved)."""
    from posenoise.devices import exact_float32, resolve_device
    from posenoise.emqa.questions import Question

    if kind not in QA_MODELS:
        raise PosenoiseError(f"{kind!r}: expected one of {', '.join(QA_MODELS)}", param="kind")
    wanted = None
    if categories:
        wanted = {Question("see", c).category for c in categories}  # an unknown category fails here, naming the 12
    buffered = kind in EGOBUFFER_KINDS
    mapper = None if buffered or kind == "egosemseg" else load_mapper(_need_mapper(kind, mapper_path))
    episodes = load_episodes(episodes_dir)
    segs = cfg.memory.temporal_segments
    if kind in UNTRAINED:
        model, temporal = None, True
        if trained is not None:
            raise PosenoiseError(f"{kind} has no trained weights; drop `trained`", param="kind")
    else:
        model, rec = _trained_for(kind, trained, episodes, mapper)
        model.to(resolve_device(cfg.runtime.device))
        temporal, segs = rec["temporal"], rec["segments"]
    run = open_run(out, experiment="qa_eval", config=cfg, force=force, kind=kind, temporal=temporal,
                   episodes=str(Path(episodes_dir).resolve()),
                   mapper=None if mapper is None else str(Path(mapper_path).resolve()),
                   trained=None if trained is None else str(Path(trained).resolve()))
    preds, gts, shown, pixels = [], [], [], []
    in_pixels = all(ep.pixel_cells is not None for ep in episodes)  # the egocentric pixel output space
    with torch.no_grad(), exact_float32(resolve_device(cfg.runtime.device)):
        for ep in episodes:
            asked = [q for q, question in enumerate(ep.questions) if wanted is None or question.category in wanted]
            if not asked:
                continue  # no memory to build for an episode without a question to answer
            mem = _eval_memory(kind, mapper, ep, temporal=temporal, segments=segs)
            for q in asked:
                if model is None:
                    p = smnet_decoder_answer(mem["semantic"], mem["temporal"], ep.questions[q]).float().numpy()
                else:
                    p = predict_answer(model, mem, ep, q).numpy()
                preds.append(p)
                gts.append(ep.answers[q])
                if in_pixels:
                    pixels.append(pixel_space(ep, q, p))
                if len(shown) < 4:
                    shown.append((ep, q, p))
    if not preds:
        raise PosenoiseError(f"{episodes_dir}: no questions to answer"
                             + (f" about {', '.join(sorted(wanted))}" if wanted else ""), param="episodes_dir")
    row = {"method": METHOD_NAMES[kind] + (" (temporal)" if temporal and kind not in UNTRAINED else ""),
           **_scores(preds, gts), "questions": len(preds),
           **_scores([p for p, _ in pixels], [g for _, g in pixels], prefix="pixel_", skip=not in_pixels),
           "pose_source": episodes[0].pose_source, "features": episodes[0].feature_source,
           "categories": sorted(wanted) if wanted else "all"}
    run.write_bytes("answers.png", _plot(shown))
    run.write_results([row], paper={**PAPER_IOU, "unit": "IoU %"})
    return row

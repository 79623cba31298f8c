"""``posenoise qa train|eval``: EMQA question answering on episodes (``memory build``) with a
trained mapper's memory (``semmap train``).

Samples are (episode, question) pairs. The memory of an episode is the mapper's (frozen, eval
mode) ``D`` features, plus with ``--temporal`` the S temporal bits; its sides are zero-padded up to
a multiple of 8 for LingUNet's three stride-2 levels and the answer cropped back.

train  ``lingunet`` or ``langonly`` on the episodes' houses split 80/20 (``split_episodes``):
       focal loss (``qa.focal_gamma``), Adam (``qa.lr``, ``qa.weight_decay``), batch 1 with
       gradient accumulation (``qa.grad_accumulation``); val IoU per epoch. Writes ``model.pt``,
       ``log.csv``, ``results.json``.
eval   ``lingunet`` / ``langonly`` (``--trained DIR``) or ``smnetdecoder`` (no training: the mapper's
       predicted semantic map restricted to the asked category, temporal bits for first / last):
       rows with ``iou``, ``recall``, ``precision`` (mean over questions) and their pooled values,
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

from posenoise.config import Config, QAConfig, config_to_dict, seed_stream
from posenoise.emqa.episodes import Episode
from posenoise.emqa.qa import LangOnly, LingUNet, answer_probabilities, focal_loss, smnet_decoder_answer, tokens_tensor
from posenoise.emqa.semmap_train import EpochEpisodes, load_episodes, load_mapper, split_episodes
from posenoise.errors import PosenoiseError
from posenoise.figures import png_bytes
from posenoise.metrics import answer_scores
from posenoise.runs import open_run
from posenoise.seeding import init_parameters, isolated, torch_generator
from posenoise.training import CHECKPOINT, FitResult, Stopping, fit

__all__ = ["QA_MODELS", "QA_FORMAT", "episode_memory", "new_qa_model", "save_qa_model", "train_qa", "qa_train", "qa_eval",
           "load_qa_model", "predict_answer"]

QA_MODELS = ("lingunet", "langonly", "smnetdecoder")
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


def _samples(episodes: list[Episode]) -> list[tuple[int, int]]:
    return [(e, q) for e, ep in enumerate(episodes) for q in range(len(ep.questions))]


def _new_model(kind: str, in_dim: int, *, temporal: bool, segments: int, question_dim: int, hidden: int = 64,
               out_dim: int = 128):
    cls = {"lingunet": LingUNet, "langonly": LangOnly}.get(kind)
    if cls is None:
        raise PosenoiseError(f"{kind!r}: only lingunet and langonly are trained (smnetdecoder needs no training)", param="kind")
    return cls(in_dim, temporal=temporal, temporal_segments=segments, question_dim=question_dim, hidden=hidden,
               out_dim=out_dim)


def predict_answer(model, mem: dict[str, torch.Tensor], ep: Episode, q: int) -> torch.Tensor:
    r, c = ep.map_frame.shape
    return answer_probabilities(model(mem["input"], tokens_tensor([ep.questions[q]])))[0, 0, :r, :c]


def load_qa_model(path: str | os.PathLike, *, kind: str | None = None):
    """A trained QA model and its record (``qa train --out DIR``)."""
    from posenoise.vo.checkpoints import load_archive  # its errors are PosenoiseErrors naming the file

    p = Path(path)
    p = p / "model.pt" if p.is_dir() else p
    rec = load_archive(p, fmt=QA_FORMAT, version=QA_VERSION, what="QA model")
    if kind is not None and rec["kind"] != kind:
        raise PosenoiseError(f"{p}: a {rec['kind']} model, not {kind}")
    model = _new_model(rec["kind"], rec["memory_dim"], temporal=rec["temporal"], segments=rec["segments"],
                       question_dim=rec["question_dim"], hidden=rec["hidden"], out_dim=rec["out_dim"])
    model.load_state_dict(rec["state_dict"])
    return model.eval(), rec


def new_qa_model(kind: str, memory_dim: int, *, qa: QAConfig, temporal: bool, segments: int, seed: int,
                 cell_size_m: float, init: str | os.PathLike | None = None):
    """A fresh ``lingunet`` / ``langonly`` drawn from ``seed_stream(seed, "qa_init:<kind>")``, or with
    ``init`` (a ``qa train`` directory of the same kind and sizes) its weights (fine-tuning)."""
    with isolated():
        model = _new_model(kind, memory_dim, temporal=temporal, segments=segments, question_dim=qa.question_dim,
                           hidden=qa.hidden, out_dim=qa.out_dim)
    init_parameters(model, torch_generator(seed_stream(seed, f"qa_init:{kind}")))  # the trainer's own stream
    if init is not None:
        start, rec = load_qa_model(init, kind=kind)
        want = {"temporal": temporal, "segments": segments, "memory_dim": memory_dim, "question_dim": qa.question_dim,
                "hidden": qa.hidden, "out_dim": qa.out_dim, "cell_size_m": cell_size_m}
        diff = {k: (rec[k], v) for k, v in want.items() if rec[k] != v}
        if diff:
            raise PosenoiseError(f"{init}: the model differs from the one to train in "
                                 + ", ".join(f"{k} ({a} vs {b})" for k, (a, b) in diff.items()), param="init")
        model.load_state_dict(start.state_dict())
    return model


def save_qa_model(model, path: str | os.PathLike, *, kind: str, qa: QAConfig, temporal: bool, segments: int,
                  memory_dim: int, cell_size_m: float) -> Path:
    from posenoise.vo.checkpoints import save_archive

    return save_archive({"format": QA_FORMAT, "version": QA_VERSION, "kind": kind, "temporal": temporal,
                         "segments": segments, "memory_dim": memory_dim, "question_dim": qa.question_dim,
                         "hidden": qa.hidden, "out_dim": qa.out_dim, "cell_size_m": cell_size_m,
                         "state_dict": model.state_dict()}, path)


class _Memories:
    """The mapper's memories of an epoch's episodes, kept while the epoch hands in the same list."""

    def __init__(self, mapper, *, temporal: bool, segments: int) -> None:
        self.mapper, self.temporal, self.segments = mapper, temporal, segments
        self.episodes: Sequence[Episode] | None = None
        self.memories: list[dict[str, torch.Tensor]] = []

    def __call__(self, episodes: Sequence[Episode]) -> list[dict[str, torch.Tensor]]:
        if episodes is not self.episodes:
            self.episodes = episodes
            self.memories = [episode_memory(self.mapper, ep, temporal=self.temporal, segments=self.segments)
                             for ep in episodes]
        return self.memories


def train_qa(model, mapper, train: EpochEpisodes, val: Sequence[Episode], out: str | os.PathLike, *, qa: QAConfig,
             temporal: bool, segments: int, seed: int, kind: str, stopping: Stopping, progress: bool = False,
             key: Any = None) -> FitResult:
    """Train ``model`` on ``mapper``'s memories of ``train(epoch)`` until its mean IoU on ``val``
    stops improving (:func:`posenoise.training.fit`); ``log.csv`` is the learning curve."""
    out = Path(out)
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
        total = 0.0
        opt.zero_grad(set_to_none=True)
        for k, i in enumerate(order):
            e, q = tr[int(i)]
            ep = episodes[e]
            r, c = ep.map_frame.shape
            logits = model(mems[e]["input"], tokens_tensor([ep.questions[q]]))[0, 0, :r, :c]
            loss = focal_loss(logits, torch.from_numpy(ep.answers[q]).float(), gamma=qa.focal_gamma)
            (loss / qa.grad_accumulation).backward()
            total += float(loss.detach())
            if (k + 1) % qa.grad_accumulation == 0 or k + 1 == len(order):
                opt.step()
                opt.zero_grad(set_to_none=True)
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
                 directory=out, curve=out / "log.csv", progress=progress, desc=f"{kind} epochs", key=key)
    return result


def qa_train(cfg: Config, episodes_dir, mapper_path, out, *, kind: str = "lingunet", temporal: bool = False,
             stopping: Stopping, init=None, force: bool = False, progress: bool = True) -> dict[str, Any]:
    """Train a QA model (module docstring); returns the best epoch's row. With ``init`` (a ``qa train``
    directory of the same kind and sizes) start from its weights (fine-tuning). An interrupted training
    in ``out`` resumes from its checkpoint; ``force`` starts it over."""
    mapper = load_mapper(mapper_path)
    episodes = load_episodes(episodes_dir)
    train, val = split_episodes(episodes, seed=cfg.seed)
    segs = cfg.memory.temporal_segments
    if not _samples(train) or not _samples(val):
        raise PosenoiseError(f"{episodes_dir}: {len(_samples(train))} train and {len(_samples(val))} val questions; "
                             "both need some", param="episodes_dir")
    model = new_qa_model(kind, mapper.memory_dim, qa=cfg.qa, temporal=temporal, segments=segs, seed=cfg.seed,
                         cell_size_m=mapper.cell_size_m, init=init)
    params = dict(kind=kind, temporal=temporal, patience=stopping.patience, max_epochs=stopping.max_epochs,
                  episodes=str(Path(episodes_dir).resolve()), mapper=str(Path(mapper_path).resolve()),
                  train_questions=len(_samples(train)), val_questions=len(_samples(val)),
                  init=None if init is None else str(Path(init).resolve()))
    run = open_run(out, experiment="qa_train", config=cfg, force=force, **params)
    if force:
        (run.path / CHECKPOINT).unlink(missing_ok=True)
    t0 = time.perf_counter()
    result = train_qa(model, mapper, lambda epoch: train, val, run.path, qa=cfg.qa, temporal=temporal, segments=segs,
                      seed=cfg.seed, kind=kind, stopping=stopping, progress=progress,
                      key={"config": config_to_dict(cfg), **params})
    save_qa_model(model, run.artifact("model.pt"), kind=kind, qa=cfg.qa, temporal=temporal, segments=segs,
                  memory_dim=mapper.memory_dim, cell_size_m=mapper.cell_size_m)
    best = result.history[result.best_epoch - 1]
    run.write_results([best], seconds=round(time.perf_counter() - t0, 1), **result.summary())
    return {**best, **result.summary()}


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
    questions about ``categories``; returns its row."""
    from posenoise.emqa.questions import Question

    if kind not in QA_MODELS:
        raise PosenoiseError(f"{kind!r}: expected one of {', '.join(QA_MODELS)}", param="kind")
    wanted = None
    if categories:
        wanted = {Question("see", c).category for c in categories}  # an unknown category fails here, naming the 12
    mapper = load_mapper(mapper_path)
    episodes = load_episodes(episodes_dir)
    segs = cfg.memory.temporal_segments
    if kind == "smnetdecoder":
        model, temporal = None, True
        if trained is not None:
            raise PosenoiseError("smnetdecoder has no trained weights; drop `trained`", param="kind")
    else:
        if trained is None:
            raise PosenoiseError(f"{kind} needs `trained` (a 'qa train' directory of a {kind} model)", param="kind")
        model, rec = load_qa_model(trained, kind=kind)
        temporal, segs = rec["temporal"], rec["segments"]
        if abs(rec["cell_size_m"] - mapper.cell_size_m) > 1e-9 or rec["memory_dim"] != mapper.memory_dim:
            raise PosenoiseError(f"{trained}: trained on {rec['memory_dim']}-d memories at {rec['cell_size_m']} m "
                                 f"cells; the mapper gives {mapper.memory_dim}-d at {mapper.cell_size_m} m", param="trained")
    run = open_run(out, experiment="qa_eval", config=cfg, force=force, kind=kind, temporal=temporal,
                   episodes=str(Path(episodes_dir).resolve()), mapper=str(Path(mapper_path).resolve()),
                   trained=None if trained is None else str(Path(trained).resolve()))
    preds, gts, shown = [], [], []
    with torch.no_grad():
        for ep in episodes:
            asked = [q for q, question in enumerate(ep.questions) if wanted is None or question.category in wanted]
            if not asked:
                continue  # no memory to build for an episode without a question to answer
            mem = episode_memory(mapper, ep, temporal=temporal, segments=segs)
            for q in asked:
                if model is None:
                    p = smnet_decoder_answer(mem["semantic"], mem["temporal"], ep.questions[q]).float().numpy()
                else:
                    p = predict_answer(model, mem, ep, q).numpy()
                preds.append(p)
                gts.append(ep.answers[q])
                if len(shown) < 4:
                    shown.append((ep, q, p))
    if not preds:
        raise PosenoiseError(f"{episodes_dir}: no questions to answer"
                             + (f" about {', '.join(sorted(wanted))}" if wanted else ""), param="episodes_dir")
    s = answer_scores(preds, gts)
    row = {"method": {"lingunet": "LingUNet", "langonly": "LangOnly", "smnetdecoder": "SMNetDecoder"}[kind]
           + (" (temporal)" if temporal and kind != "smnetdecoder" else ""),
           "iou": s.mean_iou, "recall": s.mean_recall, "precision": s.mean_precision, "pooled_iou": s.pooled_iou,
           "pooled_recall": s.pooled_recall, "pooled_precision": s.pooled_precision, "questions": len(preds),
           "pose_source": episodes[0].pose_source, "features": episodes[0].feature_source,
           "categories": sorted(wanted) if wanted else "all"}
    run.write_bytes("answers.png", _plot(shown))
    run.write_results([row], paper={"LingUNet": 36.09, "SMNetDecoder": 30.76, "LangOnly": 15.09, "unit": "IoU %"})
    return row

"""Training to convergence: early stopping on a validation score, the best weights kept, resumption.

:func:`fit` runs a trainer's epochs (``train_epoch(epoch)``, then ``validate()``) until the
validation score has not improved by more than ``min_delta`` for ``patience`` epochs, or until
``max_epochs``; optionally the learning rate is reduced on the way (``Stopping.lr_patience``). A model counts as *converged* when training stopped that way: its best validation
score was ``patience`` epochs old when it stopped. One that reached ``max_epochs`` first is reported
as *at the cap* (``FitResult.converged`` is False), so a study can name it instead of hiding it.

After every epoch ``checkpoint.pt`` (the model, the optimizer, the history and the best weights so
far) is written atomically into the training's directory; a training that was stopped resumes from
it and, since a trainer draws each epoch's randomness from that epoch's own seed stream, continues as
if it had never stopped. When training ends the best weights are loaded into the model and the
checkpoint is removed.
"""

from __future__ import annotations

import io
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import torch
from torch import Tensor, nn

from posenoise._io import atomic_write_bytes
from posenoise.devices import Precision, cpu_state, to_device
from posenoise.distributed import DataParallel, data_parallel, single_process
from posenoise.errors import PosenoiseError
from posenoise.progress import progress_bar
from posenoise.runs import atomic_csv

__all__ = ["TrainingError", "Stopping", "FitResult", "CHECKPOINT", "fit", "Runtime", "EventLog"]

CHECKPOINT = "checkpoint.pt"
_FORMAT = "posenoise.fit.checkpoint"
EVENTS_DIR = "tensorboard"
"""Each training's TensorBoard event files: ``<run directory>/tensorboard/`` (``tensorboard --logdir runs/``)."""


class TrainingError(PosenoiseError, ValueError):
    """Stopping rules that cannot be used, or a checkpoint that cannot be resumed."""


@dataclass(frozen=True)
class Stopping:
    """Early stopping: ``patience`` epochs without an improvement above ``min_delta``, at most
    ``max_epochs``. With ``lr_patience`` (0: never), the learning rate of every parameter group is
    multiplied by ``lr_factor`` each time ``lr_patience`` epochs pass without an improvement (and
    ``lr_patience`` since the last reduction): a noisy plateau gets smaller steps before it ends
    the training. No training stops before ``min_epochs`` (0: no such floor), for curves that stay
    flat for a while before they rise."""

    patience: int
    max_epochs: int
    min_delta: float = 0.0
    lr_patience: int = 0
    lr_factor: float = 0.5
    min_epochs: int = 0

    def __post_init__(self) -> None:
        for name in ("patience", "max_epochs"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise TrainingError(f"`{name}` must be an integer >= 1. Got {value!r}", param=name)
        if not (math.isfinite(self.min_delta) and self.min_delta >= 0):
            raise TrainingError(f"`min_delta` must be >= 0. Got {self.min_delta!r}", param="min_delta")
        if isinstance(self.lr_patience, bool) or not isinstance(self.lr_patience, int) or self.lr_patience < 0:
            raise TrainingError(f"`lr_patience` must be an integer >= 0. Got {self.lr_patience!r}", param="lr_patience")
        if isinstance(self.min_epochs, bool) or not isinstance(self.min_epochs, int) or not (
                0 <= self.min_epochs <= self.max_epochs):
            raise TrainingError(f"`min_epochs` must be an integer in [0, max_epochs]. Got {self.min_epochs!r}",
                                param="min_epochs")
        if not 0 < self.lr_factor < 1:
            raise TrainingError(f"`lr_factor` must lie in (0, 1). Got {self.lr_factor!r}", param="lr_factor")


@dataclass
class FitResult:
    """What :func:`fit` did: per-epoch ``history`` rows (with the ``score`` key), the best epoch and
    score, the epoch it stopped after, whether it converged (stopped by patience, not by the cap),
    the epoch it resumed after (0: a fresh start) and ``seconds``, the wall time of all its epochs
    (training and validation) over every run that contributed to it."""

    history: list[dict[str, Any]]
    best_epoch: int
    best_score: float
    stopped_epoch: int
    converged: bool
    resumed_from: int = 0
    seconds: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        return {"best_epoch": self.best_epoch, "best_score": self.best_score, "stopped_epoch": self.stopped_epoch,
                "converged": self.converged, "at_cap": not self.converged, "resumed_from": self.resumed_from,
                "fit_seconds": round(self.seconds, 2)}


def _save(path: Path, state: dict[str, Any]) -> None:
    buf = io.BytesIO()
    torch.save(state, buf)
    atomic_write_bytes(path, buf.getvalue())


def _load(path: Path) -> dict[str, Any]:
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # a truncated or foreign file: say which, and how to start over
        raise TrainingError(f"{path}: not a readable training checkpoint ({type(exc).__name__}); remove it "
                            "to train from the start") from None
    if not isinstance(state, dict) or state.get("format") != _FORMAT:
        raise TrainingError(f"{path}: not a posenoise training checkpoint; remove it to train from the start")
    return state


def _copy_state(model: nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def _resumed(ckpt: Path, key: Any, model: nn.Module, optimizer: torch.optim.Optimizer,
             resume: bool) -> tuple[list[dict[str, Any]], int, float, dict[str, torch.Tensor], float]:
    """``(history, best epoch, best score, best weights, seconds spent)`` of the checkpoint (model and
    optimiser loaded from it), or of a fresh start."""
    if not (resume and ckpt.is_file()):
        return [], 0, -math.inf, _copy_state(model), 0.0
    state = _load(ckpt)
    if state.get("key") != key:
        raise TrainingError(f"{ckpt}: the checkpoint of another training (other settings or data); remove it, "
                            "or start over with `force`")
    model.load_state_dict(state["model"])
    optimizer.load_state_dict(state["optimizer"])
    history = state["history"]
    # a checkpoint without the time spent (an older one): its epochs' training time, a lower bound
    spent = float(state.get("seconds", sum(float(h.get("train_seconds", 0.0)) for h in history)))
    return history, state["best_epoch"], state["best_score"], state["best_state"], spent


def fit(model: nn.Module, optimizer: torch.optim.Optimizer, *, stopping: Stopping,
        train_epoch: Callable[[int], dict[str, Any]], validate: Callable[[], dict[str, Any]], score: str,
        directory: str | Path, curve: str | Path | None = None, progress: bool = False, desc: str = "epochs",
        resume: bool = True, key: Any = None, events: "EventLog | None" = None,
        runtime: "Runtime | None" = None) -> FitResult:
    """Train ``model`` to convergence (module docstring).

    Args:
        train_epoch: runs epoch ``e`` (0-based) and returns its row (e.g. ``{"train_loss": ...}``).
        validate: scores the model (eval mode is the callee's business) and returns a row holding
            ``score`` (higher is better).
        score: the key of ``validate``'s row that decides.
        directory: where ``checkpoint.pt`` lives while training runs.
        curve: a CSV file the history (the learning curve) is written to after every epoch.
        progress: show a progress bar over the epochs, labelled ``desc``.
        resume: continue from ``checkpoint.pt`` when there is one.
        key: what identifies this training (its settings); a checkpoint written under another key
            is refused, naming the file, rather than continued.
        events: TensorBoard scalars of every epoch's row (:class:`EventLog`; None: none).
        runtime: the data-parallel place (:class:`Runtime`): only its main process writes the
            checkpoint, the curve and the events; every process resumes from the same checkpoint and,
            validating the same weights, stops at the same epoch. None: one process.
    """
    writes = runtime is None or runtime.is_main
    events = events if writes else None
    ckpt = Path(directory) / CHECKPOINT
    history, best_epoch, best_score, best_state, spent = _resumed(ckpt, key, model, optimizer, resume)
    start = resumed_from = len(history)
    if events is not None and start == 0:
        events.fresh()
    epoch = start
    bar = progress_bar(total=stopping.max_epochs, initial=start, desc=desc, enabled=progress, leave=False)
    reduced = history[-1].get("lr_reduced_at", 0) if history else 0
    while epoch < stopping.max_epochs and not (best_epoch and epoch >= stopping.min_epochs
                                               and epoch - best_epoch >= stopping.patience):
        t0 = time.perf_counter()
        row = {"epoch": epoch + 1, "lr": optimizer.param_groups[0]["lr"], **train_epoch(epoch)}
        row.update(validate())
        # rank 0's score decides on every process (they validate the same weights; this keeps them in
        # step even if a device's inference were not bitwise the same across processes)
        value = float(row[score]) if runtime is None else runtime.parallel.broadcast_value(float(row[score]))
        if not math.isfinite(value):
            raise TrainingError(f"the validation {score} of epoch {epoch + 1} is {value}: the training diverged")
        if value > best_score + stopping.min_delta or not best_epoch:
            best_epoch, best_score, best_state = epoch + 1, value, _copy_state(model)
        epoch += 1
        if stopping.lr_patience and epoch - max(best_epoch, reduced) >= stopping.lr_patience:
            for group in optimizer.param_groups:
                group["lr"] *= stopping.lr_factor
            reduced = epoch
        row.update(best_epoch=best_epoch, lr_reduced_at=reduced)
        history.append(row)
        if events is not None:
            events.add(row, epoch)
        bar.update(1)
        spent += time.perf_counter() - t0
        if writes:
            _save(ckpt, cpu_state({"format": _FORMAT, "key": key, "model": model.state_dict(),
                                   "optimizer": optimizer.state_dict(), "history": history, "best_epoch": best_epoch,
                                   "best_score": best_score, "best_state": best_state, "seconds": spent}))
            if curve is not None:
                atomic_csv(curve, history)
    bar.close()
    if events is not None:
        events.close()
    converged = bool(best_epoch) and epoch - best_epoch >= stopping.patience
    model.load_state_dict(best_state)
    if runtime is not None:
        runtime.parallel.barrier()  # every process is done with the checkpoint before rank 0 removes it
    if writes:
        ckpt.unlink(missing_ok=True)
    return FitResult(history, best_epoch, best_score, epoch, converged, resumed_from, spent)


@dataclass(eq=False)
class Runtime:
    """Where a training's steps run: its data-parallel place (device, rank, world: posenoise.distributed),
    mixed precision on CUDA (posenoise.devices.Precision) and the gradient scaler that goes with it.

    Every trainer steps through :meth:`step` and scales its losses with :meth:`share_loss`, so one
    code path trains on the CPU, on a GPU and over torchrun processes."""

    parallel: DataParallel
    precision: Precision
    scaler: torch.amp.GradScaler

    @classmethod
    def create(cls, device: str | torch.device | None = "cpu", *, parallel: DataParallel | None = None,
               distributed: bool = False) -> "Runtime":
        """A runtime on ``device`` (posenoise.devices.DEVICE_HELP), alone; with ``distributed``, joined to the
        torchrun process group when there is one (its processes' devices then follow LOCAL_RANK);
        ``parallel``: an existing place, which wins over both."""
        dp = parallel or (data_parallel(device) if distributed else single_process(device))
        precision = Precision(dp.device)
        return cls(dp, precision, precision.scaler())

    @property
    def device(self) -> torch.device:
        return self.parallel.device

    @property
    def is_main(self) -> bool:
        """The process that writes (rank 0; the only one alone)."""
        return self.parallel.is_main

    def share(self, n: int) -> slice:
        """This process's rows of a global batch of ``n``."""
        return self.parallel.shard(n)

    def local(self, n: int, *tensors: Tensor) -> tuple[Tensor, ...]:
        """This process's rows of each of ``tensors`` (a global batch of ``n``), on the device."""
        s = self.share(n)
        return tuple(to_device(t[s], self.device) for t in tensors)

    def share_loss(self, mean_loss: Tensor, rows: int, n: int, like: Tensor) -> tuple[Tensor, float]:
        """``(what to back-propagate, this share's summed loss)`` for ``mean_loss``, the mean over this
        process's ``rows`` of a global batch of ``n``: the mean scaled by ``rows / n`` (the processes'
        gradients then add up to the global mean's); an empty share gives a zero loss still joined to
        ``like`` (an output of the forward pass), so every process runs the same collectives."""
        if rows == 0:
            return like.sum() * 0.0, 0.0
        return mean_loss * (rows / n), float(mean_loss.detach()) * rows

    def step(self, optimizer: torch.optim.Optimizer, loss: Tensor) -> None:
        """One optimiser step on ``loss`` (this share's, scaled by :meth:`share_loss`): back-propagation
        (through the float16 scaler on CUDA), the gradients added over the processes, the step."""
        optimizer.zero_grad(set_to_none=True)
        self.backward(loss)
        self.apply(optimizer)

    def backward(self, loss: Tensor) -> None:
        """Back-propagate ``loss`` (scaled for float16 on CUDA), accumulating into the gradients."""
        self.scaler.scale(loss).backward()

    def apply(self, optimizer: torch.optim.Optimizer) -> None:
        """The optimiser step on the gradients accumulated since the last one (added over the
        processes first), then the gradients cleared: the end of an accumulation group."""
        if self.scaler.is_enabled():  # a process that back-propagated nothing this step (an empty share)
            self.scaler.scale(torch.zeros((), device=self.device))  # still needs the scale set
        self.parallel.sum_gradients(p for g in optimizer.param_groups for p in g["params"])
        self.scaler.step(optimizer)
        self.scaler.update()
        optimizer.zero_grad(set_to_none=True)

    def total(self, values: Sequence[float] | Tensor) -> list[float]:
        """Per-process sums (losses, absolute errors, counts) added over the processes, float64."""
        t = values.detach().to(torch.float64).cpu() if isinstance(values, Tensor) else torch.tensor(
            [float(v) for v in values], dtype=torch.float64)
        return self.parallel.sum(t.to(self.device if self.parallel.backend == "nccl" else "cpu")).cpu().tolist()

    def main_only(self, fn: Callable[[], Any]) -> Any:
        """``fn()`` on the main process (None on the others); when it raises, every process raises, so
        the others stop at once instead of working until a collective fails."""
        result, error = None, None
        if self.is_main:
            try:
                result = fn()
            except Exception as exc:  # re-raised below, after the others are told
                error = exc
        ok = self.parallel.broadcast_flag(error is None)
        if error is not None:
            raise error
        if not ok:
            from posenoise.distributed import DistributedError

            raise DistributedError("rank 0 stopped with an error (reported by that process)")
        return result

    def save_state(self, state: dict[str, Any]) -> dict[str, Any]:
        """``state`` with every tensor on the CPU (what is written loads without a GPU)."""
        return cpu_state(state)


class EventLog:
    """TensorBoard scalars of one training, written by the main process only (``enabled``), under
    ``directory/tensorboard`` (:data:`EVENTS_DIR`): every finite number of a row, tagged
    ``prefix/key``, at ``step`` (the epoch). Opened on the first row; :meth:`close` flushes. A training
    that starts over (not a resumed one: :meth:`fresh`) first removes the events of an earlier run, so
    TensorBoard never shows two runs' curves as one. The studies' records leave these files out."""

    def __init__(self, directory: str | Path, *, enabled: bool = True) -> None:
        self.path, self.enabled, self._writer = Path(directory) / EVENTS_DIR, enabled, None

    def fresh(self) -> "EventLog":
        """Remove what an earlier run wrote here (the main process only); returns self."""
        if self.enabled and self.path.is_dir():
            import shutil

            shutil.rmtree(self.path)
        return self

    def add(self, row: dict[str, Any], step: int, *, prefix: str = "", skip: Sequence[str] = ("epoch",)) -> None:
        if not self.enabled:
            return
        if self._writer is None:
            from torch.utils.tensorboard import SummaryWriter

            self._writer = SummaryWriter(log_dir=str(self.path))
        for key, value in row.items():
            if key in skip or isinstance(value, bool) or not isinstance(value, (int, float)):
                continue
            if math.isfinite(float(value)):
                self._writer.add_scalar(f"{prefix}/{key}" if prefix else key, float(value), step)
        self._writer.flush()

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None

"""Data-parallel training over processes started by ``torchrun``, with one process's meaning.

``torchrun --nproc_per_node N -m posenoise vo train ...`` starts N copies of the command; each reads
``RANK`` / ``WORLD_SIZE`` / ``LOCAL_RANK`` from its environment, and :func:`data_parallel` joins them
into one process group (``gloo`` on the CPU, ``nccl`` on CUDA, each CUDA process on GPU
``LOCAL_RANK``). Without those variables (or with ``WORLD_SIZE=1``) it is one process and every
operation below is a no-op, so the trainers have a single code path.

What makes N processes train the model one process trains:

- **The global batch is the config's.** Every process draws the same epoch order and augmentation
  choices (the trainers draw them from the epoch's seed stream, for all samples, before the epoch),
  builds the same global batch indices and keeps its contiguous share (:meth:`DataParallel.shard`:
  rows ``n r / N`` to ``n (r + 1) / N``), so ``batch_size`` means the same for any N.
- **Gradients of the global mean.** Each process scales its share's mean loss by ``share / global``
  before ``backward``; :meth:`DataParallel.sum_gradients` adds the gradients over the processes
  (one all-reduce of one flat buffer), which is then the gradient of the global batch's mean loss.
  The optimiser steps on identical gradients from identical weights, so the processes stay equal.
- **The same random draws.** Dropout masks are drawn for the whole global batch on every process and
  sliced to the share (:func:`sharded_rows`; :class:`posenoise.seeding.Dropout`), and
  :class:`posenoise.vo.model.RunningNormalizer` merges the global batch's statistics
  (:meth:`DataParallel.moments`), so the masks and the input normalisation are one process's.
- **BatchNorm's running statistics.** A trainer that forwards one sample at a time (the semantic
  mapper: one episode a forward, so each forward's batch statistics are that episode's alone, the
  same on any process) updates BatchNorm's running averages sample by sample; with N processes each
  would see only its share. :class:`SequentialNorms` gives every process the averages one process
  would hold after forwarding the whole step's samples in order.
- **One writer.** Only rank 0 (:attr:`DataParallel.is_main`) writes logs, checkpoints, TensorBoard
  events and results; every rank resumes from the same checkpoint, so an interrupted torchrun run
  resumes exactly as a one-process run does.

What differs: the order of floating-point additions (a share's mean and the all-reduce sum instead
of one mean), so the losses of N processes match one process's to rounding (about 1e-6 relative per
step on float32), not bit for bit.
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass
from typing import Iterable, Iterator, Sequence

import torch
from torch import Tensor, nn

from posenoise.devices import DeviceError, resolve_device
from posenoise.errors import PosenoiseError

__all__ = ["DistributedError", "DataParallel", "data_parallel", "single_process", "sharded_rows", "SequentialNorms"]


class DistributedError(PosenoiseError, RuntimeError):
    """A process group that cannot be joined, or settings data parallelism cannot honour."""


@dataclass
class DataParallel:
    """This process's place among ``world`` data-parallel processes (``world = 1``: alone)."""

    rank: int = 0
    world: int = 1
    device: torch.device = torch.device("cpu")
    backend: str | None = None

    @property
    def is_main(self) -> bool:
        """Rank 0: the one process that writes."""
        return self.rank == 0

    @property
    def active(self) -> bool:
        return self.world > 1

    def shard(self, n: int) -> slice:
        """This process's contiguous share of a batch of ``n`` rows (empty when ``n < world`` leaves it none)."""
        return slice(n * self.rank // self.world, n * (self.rank + 1) // self.world)


    def sum_gradients(self, parameters: Iterable[nn.Parameter]) -> None:
        """Add every parameter's gradient over the processes (one all-reduce of which ones have one,
        one of the flattened gradients)."""
        if not self.active:
            return
        params = [p for p in parameters if p.requires_grad]
        # a parameter no process has a gradient for keeps none (the optimiser skips it, as alone);
        # one only some processes have counts as zeros on the others
        dev = params[0].device if params and self.backend == "nccl" else torch.device("cpu")
        has = self.sum(torch.tensor([0.0 if p.grad is None else 1.0 for p in params], device=dev)).cpu()
        params = [p for p, h in zip(params, has.tolist()) if h > 0]
        if not params:
            return
        for p in params:
            if p.grad is None:
                p.grad = torch.zeros_like(p)
        flat = torch.cat([p.grad.reshape(-1) for p in params])
        torch.distributed.all_reduce(flat)
        offset = 0
        for p in params:
            n = p.numel()
            p.grad.copy_(flat[offset:offset + n].view_as(p))
            offset += n

    def sum(self, values: Tensor) -> Tensor:
        """``values`` added over the processes (a new tensor; the input alone)."""
        out = values.clone()
        if self.active:
            torch.distributed.all_reduce(out)
        return out

    def moments(self, x: Tensor) -> tuple[float, Tensor, Tensor]:
        """``(count, mean (C,), m2 (C,))`` per channel over the global batch of which ``x (b, C, H, W)`` is
        this process's share, float64: the mean first (one all-reduce of the sums), then the squared
        deviations from it (a second), the two passes one process makes."""
        xs = x.detach().to(torch.float64, copy=True)
        n = float(xs.numel() // x.shape[1])
        head = torch.cat([torch.tensor([n], dtype=torch.float64, device=xs.device), xs.sum(dim=(0, 2, 3))])
        head = self.sum(head)
        count = float(head[0])
        mean = head[1:] / count if count else torch.zeros_like(head[1:])
        xs -= mean[None, :, None, None]  # the squared deviations in place: no second copy of x
        m2 = self.sum(xs.mul_(xs).sum(dim=(0, 2, 3)))
        return count, mean, m2

    def barrier(self) -> None:
        if self.active:
            torch.distributed.barrier()

    def broadcast_flag(self, flag: bool) -> bool:
        """Rank 0's ``flag`` on every process (a decision only rank 0 can take, such as 'stop')."""
        return self.broadcast_value(1.0 if flag else 0.0) != 0.0

    def broadcast_value(self, value: float) -> float:
        """Rank 0's ``value`` (float64) on every process."""
        if not self.active:
            return value
        t = torch.tensor([value], dtype=torch.float64, device=self.device if self.backend == "nccl" else "cpu")
        torch.distributed.broadcast(t, src=0)
        return float(t.item())


def single_process(device: str | torch.device | None = "cpu") -> DataParallel:
    """One process on ``device``."""
    return DataParallel(device=resolve_device(device))


def _env_int(name: str) -> int | None:
    text = os.environ.get(name)
    if text is None:
        return None
    try:
        return int(text)
    except ValueError:
        raise DistributedError(f"environment variable {name}={text!r} is not an integer (set by torchrun)") from None


def data_parallel(device: str | torch.device | None = "auto") -> DataParallel:
    """This process's :class:`DataParallel`: joined to the torchrun group when ``WORLD_SIZE > 1``
    (idempotent: a second call returns the same group), else alone on ``device``.

    Under torchrun a CUDA run uses GPU ``LOCAL_RANK`` (``device`` ``cuda`` or ``auto`` with CUDA);
    ``cuda:N`` is refused there (the launcher, not the command, places the processes).

    Raises:
        DistributedError: malformed torchrun variables, or ``cuda:N`` under torchrun.
        DeviceError: a device the machine does not have.
    """
    world = _env_int("WORLD_SIZE") or 1
    if world <= 1:
        return single_process(device)
    rank, local = _env_int("RANK") or 0, _env_int("LOCAL_RANK") or 0
    dev = resolve_device(device)
    if dev.type == "cuda":
        if device is not None and ":" in str(device):
            raise DistributedError(f"device {str(device)!r} under torchrun: give cuda or auto; each process takes "
                                   "the GPU of its LOCAL_RANK", param="device")
        if local >= torch.cuda.device_count():
            raise DeviceError(f"LOCAL_RANK {local} but this machine has {torch.cuda.device_count()} CUDA device(s)")
        dev = torch.device("cuda", local)
        torch.cuda.set_device(dev)
    backend = "nccl" if dev.type == "cuda" else "gloo"
    if not torch.distributed.is_initialized():
        torch.distributed.init_process_group(backend=backend)
    if torch.distributed.get_world_size() != world or torch.distributed.get_rank() != rank:
        raise DistributedError(f"process group of {torch.distributed.get_world_size()} (rank "
                               f"{torch.distributed.get_rank()}) does not match WORLD_SIZE={world} RANK={rank}")
    return DataParallel(rank=rank, world=world, device=dev, backend=backend)


@contextlib.contextmanager
def sharded_rows(modules: Sequence[nn.Module], dp: DataParallel, n: int) -> Iterator[None]:
    """Inside, every :class:`posenoise.seeding.Dropout` of ``modules`` draws its mask for a batch of
    ``n`` rows and keeps this process's share (a no-op alone)."""
    if not dp.active:
        yield
        return
    from posenoise.seeding import Dropout

    s = dp.shard(n)
    drops = [m for mod in modules for m in mod.modules() if isinstance(m, Dropout)]
    for d in drops:
        d.rows = (s.start, s.stop, n)
    try:
        yield
    finally:
        for d in drops:
            d.rows = None


_BATCH_NORMS = (nn.BatchNorm1d, nn.BatchNorm2d, nn.BatchNorm3d)


class SequentialNorms:
    """BatchNorm running statistics over a step whose samples are forwarded one at a time and shared
    over the processes, as one process forwarding them in order would hold them.

    A forward of sample ``i`` sets each running statistic ``r <- (1 - m) r + c_i`` (``m``: the
    momentum; ``c_i = m * stat_i``), so after the step's ``n`` samples
    ``r_n = (1 - m)^n r_0 + sum_i (1 - m)^(n - 1 - i) c_i``. Each process records the ``c_i`` of its
    own samples (:meth:`sample`, around the forward); :meth:`finish` adds the weighted sums over the
    processes (one all-reduce) and sets ``r_n`` and the batch counter on every process. Alone (one
    process) it does nothing: the forwards' own updates are exact. Usage::

        norms.start()
        for i in my_positions:
            with norms.sample(i, n):
                out = model(x[i])
        norms.finish(n)
    """

    def __init__(self, model: nn.Module, parallel: DataParallel) -> None:
        self.parallel = parallel
        self.norms = [m for m in model.modules() if isinstance(m, _BATCH_NORMS) and m.track_running_stats] \
            if parallel.active else []
        for m in self.norms:
            if m.momentum is None:  # a cumulative average has no fixed weight per sample
                raise DistributedError(f"{type(m).__name__} with momentum=None cannot be shared over processes")
        self._start: list[tuple[Tensor, Tensor, Tensor]] = []
        self._sums: list[Tensor] = []

    def _stats(self) -> list[Tensor]:
        return [s for m in self.norms for s in (m.running_mean, m.running_var)]

    def start(self) -> None:
        """Before the step's first forward: the statistics it starts from."""
        self._start = [(m.running_mean.clone(), m.running_var.clone(), m.num_batches_tracked.clone())
                       for m in self.norms]
        self._sums = [torch.zeros_like(s, dtype=torch.float64) for s in self._stats()]

    @contextlib.contextmanager
    def sample(self, position: int, n: int) -> Iterator[None]:
        """Around the forward of the step's sample ``position`` (of ``n``): records its contribution."""
        before = [s.clone() for s in self._stats()]
        yield
        momenta = [m.momentum for m in self.norms for _ in (0, 1)]
        for acc, b, a, mom in zip(self._sums, before, self._stats(), momenta):
            acc.add_((a.double() - (1.0 - mom) * b.double()) * (1.0 - mom) ** (n - 1 - position))

    def finish(self, n: int) -> None:
        """After the step's forwards (every process calls it, with the step's ``n`` samples)."""
        if not self.norms:
            return
        summed = self.parallel.sum(torch.cat([t.flatten() for t in self._sums])) if self._sums else None
        at = 0
        for m, (mean0, var0, count0) in zip(self.norms, self._start):
            decay = (1.0 - m.momentum) ** n
            for stat, start in ((m.running_mean, mean0), (m.running_var, var0)):
                k = stat.numel()
                stat.copy_((decay * start.double() + summed[at:at + k].view_as(stat)).to(stat.dtype))
                at += k
            m.num_batches_tracked.copy_(count0 + n)

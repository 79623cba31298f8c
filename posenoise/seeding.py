"""Random streams without global state: each trainer owns its ``torch.Generator`` s.

torch draws a new layer's weights and every dropout mask from its global generator, so two trainings
in one process (or anything else that draws in between) would disturb each other. Here:

- :func:`isolated` builds layers (whose constructors draw default weights from torch's global
  generator) without changing that generator's state;
- :func:`torch_generator` makes a generator from a seed or a ``numpy.random.SeedSequence`` (the
  toolkit's :func:`posenoise.config.seed_stream`);
- :func:`init_parameters` re-draws every parameter of a module from a generator, by the rules of
  PyTorch's own ``reset_parameters`` (so the distributions are PyTorch's defaults);
- :class:`Dropout` is ``nn.Dropout`` whose masks come from the generator set with
  :func:`use_generator` (the global one until then).
"""

from __future__ import annotations

import contextlib
import math
from typing import Iterator

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from posenoise.errors import PosenoiseError

__all__ = ["SeedingError", "torch_generator", "isolated", "init_parameters", "Dropout", "use_generator"]

_CONVS = (nn.Conv1d, nn.Conv2d, nn.Conv3d, nn.ConvTranspose1d, nn.ConvTranspose2d, nn.ConvTranspose3d)
_RNNS = (nn.RNN, nn.LSTM, nn.GRU, nn.RNNCell, nn.LSTMCell, nn.GRUCell)
_NORMS = (nn.BatchNorm1d, nn.BatchNorm2d, nn.BatchNorm3d, nn.GroupNorm, nn.LayerNorm, nn.InstanceNorm2d)


class SeedingError(PosenoiseError, TypeError):
    """A module with parameters of a kind :func:`init_parameters` has no rule for."""


def torch_generator(seed: int | np.random.SeedSequence) -> torch.Generator:
    """A CPU generator seeded with ``seed`` (a ``SeedSequence`` gives its first 64-bit state word).

    torch's CPU generator (a Mersenne twister) keeps the low 32 bits of the seed, which are the
    sequence's first 32-bit word: the stream ``torch.manual_seed(seq.generate_state(1)[0])`` gave the
    global generator before, so a model re-drawn by :func:`init_parameters` in its construction order
    gets the weights it had then."""
    if isinstance(seed, np.random.SeedSequence):
        seed = int(seed.generate_state(1, dtype=np.uint64)[0])
    return torch.Generator().manual_seed(int(seed))


@contextlib.contextmanager
def isolated(enabled: bool = True) -> Iterator[None]:
    """Inside, torch's global CPU generator may be drawn from (``nn`` layers' constructors do); on exit
    its state is what it was before, so whatever runs next sees the same stream."""
    if not enabled:
        yield
        return
    with torch.random.fork_rng(devices=[]):
        yield


def _fan_in_bound(weight: Tensor) -> float:
    """``1 / sqrt(fan_in)``: PyTorch's bound of a Linear / Conv bias."""
    fan_in = weight.shape[1] * (weight[0][0].numel() if weight.dim() > 2 else 1)
    return 1.0 / math.sqrt(fan_in) if fan_in > 0 else 0.0


@torch.no_grad()
def init_parameters(module: nn.Module, generator: torch.Generator) -> None:
    """Re-draw every parameter of ``module`` from ``generator``, in the order of ``module.modules()``.

    The rules are PyTorch's defaults: Linear and Conv weights ``kaiming_uniform_(a=sqrt(5))``, i.e.
    ``U(-1/sqrt(fan_in), 1/sqrt(fan_in))``, and biases in the same bounds; recurrent layers
    ``U(-1/sqrt(hidden), 1/sqrt(hidden))``; embeddings ``N(0, 1)`` (the padding row zero); norm layers
    ones and zeros. A module's own custom initialisation runs after this, with the same generator.

    Raises:
        SeedingError: a module holds parameters of a kind with no rule here.
    """
    for m in module.modules():
        own = list(m.parameters(recurse=False))
        if not own:
            continue
        if isinstance(m, (nn.Linear, *_CONVS)):
            nn.init.kaiming_uniform_(m.weight, a=math.sqrt(5), generator=generator)
            if m.bias is not None:
                bound = _fan_in_bound(m.weight)
                nn.init.uniform_(m.bias, -bound, bound, generator=generator)
        elif isinstance(m, _RNNS):
            std = 1.0 / math.sqrt(m.hidden_size) if m.hidden_size > 0 else 0.0
            for w in own:
                nn.init.uniform_(w, -std, std, generator=generator)
        elif isinstance(m, nn.Embedding):
            nn.init.normal_(m.weight, generator=generator)
            if m.padding_idx is not None:
                m.weight[m.padding_idx].fill_(0.0)
        elif isinstance(m, _NORMS):
            for name, w in m.named_parameters(recurse=False):
                (nn.init.ones_ if name == "weight" else nn.init.zeros_)(w)
        else:
            raise SeedingError(f"no initialisation rule for {type(m).__name__} (parameters "
                               f"{[n for n, _ in m.named_parameters(recurse=False)]})")


class Dropout(nn.Module):
    """``nn.Dropout(p)`` drawing its masks from ``self.generator`` (None: torch's global generator).

    In training mode each element is zeroed with probability ``p`` and the rest scaled by ``1 / (1 - p)``;
    in eval mode it is the identity. It has no parameters or buffers, so checkpoints of models made
    with ``nn.Dropout`` load unchanged.
    """

    def __init__(self, p: float = 0.5) -> None:
        super().__init__()
        if not 0.0 <= p < 1.0:
            raise SeedingError(f"dropout probability must be in [0, 1). Got {p}")
        self.p = float(p)
        self.generator: torch.Generator | None = None
        # (start, stop, total): this process holds rows start:stop of a batch of ``total`` spread over
        # data-parallel processes; the mask is drawn for the whole batch and sliced, so every process
        # draws what one process would and the shards' masks are one process's (posenoise.distributed)
        self.rows: tuple[int, int, int] | None = None

    def forward(self, x: Tensor) -> Tensor:
        if not self.training or self.p == 0.0:
            return x
        if self.generator is None:
            return F.dropout(x, self.p, training=True)
        rows = self.rows
        shape = x.shape if rows is None else (rows[2], *x.shape[1:])
        if self.generator.device == x.device and rows is None:
            keep = torch.empty_like(x).bernoulli_(1.0 - self.p, generator=self.generator)  # as torch's own dropout
        else:  # drawn where the generator is (the CPU), in float32, whatever the device and autocast dtype
            keep = torch.empty(shape, dtype=torch.float32).bernoulli_(1.0 - self.p, generator=self.generator)
            keep = (keep if rows is None else keep[rows[0]:rows[1]]).to(device=x.device, dtype=x.dtype)
        return x * keep / (1.0 - self.p)

    def extra_repr(self) -> str:
        return f"p={self.p}"


def use_generator(module: nn.Module, generator: torch.Generator | None) -> None:
    """Let every :class:`Dropout` in ``module`` draw from ``generator``."""
    for m in module.modules():
        if isinstance(m, Dropout):
            m.generator = generator

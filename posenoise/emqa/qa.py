"""EMQA question answering on a scene memory: LingUNet and the baselines (EMQA, Datta et al. CVPR 2022).

Models map ``(memory (B, D [+ S], rows, cols), question tokens (B, L))`` to answer logits
``(B, 1, rows, cols)``; :func:`answer_probabilities` applies the sigmoid.

    QuestionEncoder  word embeddings -> LSTM (64-d hidden) -> last hidden state, L2-normalised.
    LingUNet         3 stride-2 conv levels over the memory; per level, a Linear of the question
                     embedding makes a per-sample 1x1 kernel (``h x h``) applied to that level's
                     output (the language-conditioned skips); 3 transposed convs back up, each
                     taking the previous one's output with the next filtered skip; 128-d output;
                     1x1 conv to one logit per cell. Everything the decoder sees passed through a
                     language kernel, so with zeroed kernels the output ignores the question.
                     ``temporal=True``: the S temporal bits are extra input channels.
    LangOnly         the same LingUNet without the memory: the question alone (a prior). Its input is
                     two coordinate channels (each cell's row and column, scaled to [-1, 1] over the
                     map), so it can learn where a category's answers lie in the crop; fed a zero
                     memory (``prior="none"``, the models saved before) its bias-free, GroupNorm
                     convolutions can express almost no spatial prior, and it predicted no cell.
    smnet_decoder_answer  no learning: the predicted semantic map restricted to the asked category;
                     for "first" / "last", the temporal bits keep the cells seen in the earliest /
                     latest segment in which any cell of that category was seen.

Loss: :func:`focal_loss` (torchvision's ``sigmoid_focal_loss``, gamma 2; EMQA's alpha was never
published, we use none, ``alpha=-1``), averaged over cells. Our design choices where EMQA is silent:
GroupNorm in the conv blocks (HLSM normalises similarly; batch 1 rules out BatchNorm), the kernels
of each level ``h x h`` with ``h = hidden`` (64 at paper scale).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from posenoise.emqa.questions import VOCABULARY, Question, question_tokens
from posenoise.errors import PosenoiseError

__all__ = ["QAError", "QuestionEncoder", "LingUNet", "LangOnly", "LANGONLY_PRIORS", "coordinate_channels", "focal_loss",
           "answer_probabilities", "smnet_decoder_answer", "tokens_tensor"]


class QAError(PosenoiseError, ValueError):
    """A QA input or model that does not fit: memory channels or size, empty questions."""


def tokens_tensor(questions: "list[Question]") -> Tensor:
    """``(B, L)`` int64 token ids, right-padded with 0."""
    toks = [question_tokens(q) for q in questions]
    if not toks:
        raise QAError("no questions")
    out = torch.zeros(len(toks), max(len(t) for t in toks), dtype=torch.int64)
    for i, t in enumerate(toks):
        out[i, :len(t)] = torch.tensor(t)
    return out


class QuestionEncoder(nn.Module):
    """``(B, L)`` token ids (0 = padding) -> ``(B, dim)`` L2-normalised embedding of the last real word's LSTM state."""

    def __init__(self, dim: int = 64, *, embed_dim: int = 32, vocab_size: int = len(VOCABULARY)) -> None:
        super().__init__()
        self.dim = dim
        self.embed = nn.Embedding(vocab_size, embed_dim, padding_idx=0)
        self.lstm = nn.LSTM(embed_dim, dim, batch_first=True)

    def forward(self, tokens: Tensor) -> Tensor:
        if tokens.ndim != 2 or tokens.shape[1] == 0:
            raise QAError(f"tokens must be (B, L) with L >= 1. Got {tuple(tokens.shape)}")
        lengths = (tokens != 0).sum(1).clamp_min(1)
        packed = nn.utils.rnn.pack_padded_sequence(self.embed(tokens), lengths.cpu(), batch_first=True,
                                                   enforce_sorted=False)
        _, (h, _) = self.lstm(packed)
        return F.normalize(h[-1], dim=-1)


def _block(cin: int, cout: int, *, stride: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False),
                         nn.GroupNorm(min(8, cout), cout), nn.ReLU(inplace=True))


def _up(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.ConvTranspose2d(cin, cout, 4, stride=2, padding=1, bias=False),
                         nn.GroupNorm(min(8, cout), cout), nn.ReLU(inplace=True))


class LingUNet(nn.Module):
    """The 3-level LingUNet (module docstring).

    Args:
        memory_dim: D, channels of the memory features.
        hidden: channels of the conv levels and of the language kernels (h x h each).
        question_dim: size of the question embedding (64).
        out_dim: channels before the last 1x1 conv (128).
        temporal_segments: S; with ``temporal=True`` the input has D + S channels.
        temporal: feed the temporal multi-hot.

    Input maps must have sides divisible by 8 (three stride-2 levels).
    """

    def __init__(self, memory_dim: int, *, hidden: int = 64, question_dim: int = 64, out_dim: int = 128,
                 temporal_segments: int = 20, temporal: bool = False) -> None:
        super().__init__()
        self.memory_dim, self.hidden, self.temporal = memory_dim, hidden, bool(temporal)
        self.in_channels = memory_dim + (temporal_segments if temporal else 0)
        self.question = QuestionEncoder(question_dim)
        self.enc = nn.ModuleList([_block(self.in_channels, hidden, stride=2), _block(hidden, hidden, stride=2),
                                  _block(hidden, hidden, stride=2)])
        self.kernels = nn.ModuleList([nn.Linear(question_dim, hidden * hidden) for _ in range(3)])
        self.dec = nn.ModuleList([_up(hidden, hidden), _up(2 * hidden, hidden), _up(2 * hidden, out_dim)])
        self.head = nn.Conv2d(out_dim, 1, 1)

    def language_kernels(self, q: Tensor) -> list[Tensor]:
        """Per level ``(B, h, h)`` 1x1 kernels from the question embedding ``q (B, question_dim)``."""
        return [k(q).view(-1, self.hidden, self.hidden) for k in self.kernels]

    def forward(self, memory: Tensor, tokens: Tensor) -> Tensor:
        if memory.ndim != 4 or memory.shape[1] != self.in_channels:
            raise QAError(f"the memory must be (B, {self.in_channels}, rows, cols) for this model "
                          f"({self.memory_dim} features{' + temporal bits' if self.temporal else ''}). "
                          f"Got {tuple(memory.shape)}")
        if memory.shape[2] % 8 or memory.shape[3] % 8:
            raise QAError(f"map sides must be divisible by 8 (three stride-2 levels). Got {tuple(memory.shape[2:])}")
        if tokens.shape[0] != memory.shape[0]:
            raise QAError(f"{tokens.shape[0]} questions for {memory.shape[0]} memories")
        kernels = self.language_kernels(self.question(tokens))
        feats, x = [], memory
        for enc in self.enc:
            x = enc(x)
            feats.append(x)
        # per-sample 1x1 conv: out[b, o] = sum_i K[b, o, i] x[b, i]
        skips = [torch.einsum("boi,bihw->bohw", k, f) for k, f in zip(kernels, feats)]
        x = self.dec[0](skips[2])
        x = self.dec[1](torch.cat([x, skips[1]], 1))
        x = self.dec[2](torch.cat([x, skips[0]], 1))
        return self.head(x)


LANGONLY_PRIORS = ("coords", "none")


def coordinate_channels(memory: Tensor) -> Tensor:
    """``(B, 2, rows, cols)``: each cell's row and column, scaled linearly to [-1, 1] over the map."""
    b, _, r, c = memory.shape
    rows = torch.linspace(-1.0, 1.0, r, dtype=memory.dtype).view(1, 1, r, 1).expand(b, 1, r, c)
    cols = torch.linspace(-1.0, 1.0, c, dtype=memory.dtype).view(1, 1, 1, c).expand(b, 1, r, c)
    return torch.cat([rows, cols], 1)


class LangOnly(nn.Module):
    """The question-only baseline: a :class:`LingUNet` that never reads the memory, fed the map's
    coordinate channels (``prior="coords"``) or a zero memory (``prior="none"``; module docstring).
    The memory handed in sets only the map's size."""

    def __init__(self, memory_dim: int, *, prior: str = "coords", **kw) -> None:
        super().__init__()
        if prior not in LANGONLY_PRIORS:
            raise QAError(f"unknown LangOnly prior {prior!r}: one of {', '.join(LANGONLY_PRIORS)}")
        self.prior = prior
        if prior == "coords":
            kw = {**kw, "temporal": False}  # the temporal bits are memory too
            self.net = LingUNet(2, **kw)
        else:
            self.net = LingUNet(memory_dim, **kw)

    def forward(self, memory: Tensor, tokens: Tensor) -> Tensor:
        if memory.ndim != 4:
            raise QAError(f"the memory must be (B, C, rows, cols). Got {tuple(memory.shape)}")
        x = coordinate_channels(memory) if self.prior == "coords" else torch.zeros_like(memory)
        return self.net(x, tokens)


def focal_loss(logits: Tensor, target: Tensor, *, gamma: float = 2.0, alpha: float = -1.0) -> Tensor:
    """Mean sigmoid focal loss over cells (torchvision ``sigmoid_focal_loss``); ``gamma=0, alpha=-1`` is BCE."""
    from torchvision.ops import sigmoid_focal_loss

    if logits.shape != target.shape:
        raise QAError(f"logits {tuple(logits.shape)} and target {tuple(target.shape)} differ in shape")
    return sigmoid_focal_loss(logits, target.to(logits.dtype), alpha=alpha, gamma=gamma, reduction="mean")


def answer_probabilities(logits: Tensor) -> Tensor:
    """Answer probabilities per cell (threshold 0.5 for the metrics)."""
    return torch.sigmoid(logits)


def smnet_decoder_answer(semantic_map: Tensor, temporal: Tensor, question: Question) -> Tensor:
    """The SMNetDecoder baseline's answer ``(rows, cols)`` bool (module docstring).

    Args:
        semantic_map: ``(rows, cols)`` predicted labels (0 = void, 1..12).
        temporal: ``(S, rows, cols)`` bool multi-hot of the segments in which each cell was observed.
        question: the question; its category selects the cells, its kind the segment.
    """
    if temporal.ndim != 3 or tuple(temporal.shape[1:]) != tuple(semantic_map.shape):
        raise QAError(f"temporal bits must be (S, {tuple(semantic_map.shape)}). Got {tuple(temporal.shape)}")
    cells = semantic_map == question.label
    if question.kind == "see" or not cells.any():
        return cells
    seen = temporal[:, cells].any(dim=1)  # (S,): segments in which some cell of the category was seen
    segs = seen.nonzero(as_tuple=True)[0]
    if segs.numel() == 0:
        return cells
    k = int(segs[0] if question.kind == "first" else segs[-1])
    return cells & temporal[k]

"""The EgoBuffer baselines of EMQA's Table 1 (Datta et al. CVPR 2022, supplementary section 2).

They keep no map: the tour is a buffer of per-step egocentric feature volumes (the same encoder's
features as every other method, pooled to ``step_hw``), reduced to one tour vector, joined with the
question embedding and decoded into the answer map of the tour's crop.

    EgoBuffer-Avg   the volumes averaged over the steps, then a 4-layer conv net and a linear layer
                    to the tour vector (blind to the order of the steps).
    EgoBuffer-GRU   each step's volume through the same conv net + linear to a vector, a GRU over
                    the steps; its last hidden state is the tour vector.
    EgoBuffer-Attn  the per-step vectors attended by the question: scaled dot-product attention
                    ``softmax(q K^T / sqrt(d))`` with the query a linear map of the question
                    embedding and the keys a linear map of the step vectors; the tour vector is
                    the weighted sum of the step vectors.

Decoder (all three): ``[tour vector, question embedding]`` -> a linear layer to a ``(channels, s, s)``
seed with ``s = ceil(out_size / 32)``, a 5-layer transposed-convolution stack (each doubling the
side), a 1x1 conv to one logit per cell, the centre ``out_size x out_size`` kept (the paper decodes
to 250 x 250; 8 x 32 = 256 is cropped to 250). :func:`posenoise.emqa.qa.answer_probabilities`
applies the sigmoid.

Our choices where the paper is silent: the conv net's widths (``hidden``), stride 2 in each of its
4 layers, GroupNorm with up to 8 groups of at least 4 channels, the tour vector's size (``tour_dim``), the
decoder's widths (halving from ``2 * out_dim`` to ``out_dim / 16``, at least 8), the key projection
of the attention.

Full tours (:func:`stitch`): EMQA runs the models on consecutive 20-step chunks and places each
chunk's output into the whole-house map with the chunk's pose; here each chunk's output covers its
crop (the window :func:`posenoise.emqa.memory.crop_frame` centres on the chunk's observed cells) and
overlapping chunks are combined by the mean of their probabilities (or their maximum).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor, nn

from posenoise.datasets.topdown import MapFrame
from posenoise.emqa.memory import Projection, crop_frame
from posenoise.emqa.qa import QAError, QuestionEncoder, answer_probabilities
from posenoise.emqa.questions import QuestionError, crop_map

__all__ = ["EGOBUFFER_MODES", "EgoBuffer", "stitch", "STITCH_MODES", "chunk_projection", "tour_chunks",
           "predict_whole_tour"]

EGOBUFFER_MODES = ("avg", "gru", "attn")
STITCH_MODES = ("mean", "max")


def _norm(c: int) -> nn.GroupNorm:
    # up to 8 groups of at least 4 channels each (the groups must divide c): the conv net's last layer
    # may be 1 x 1, where a group of one channel would normalise every value to zero
    groups = next(g for g in (8, 4, 2, 1) if c % g == 0 and (c // g >= 4 or g == 1))
    return nn.GroupNorm(groups, c)


def _down(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride=2, padding=1, bias=False), _norm(cout), nn.ReLU(inplace=True))


def _deconv(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.ConvTranspose2d(cin, cout, 4, stride=2, padding=1, bias=False), _norm(cout),
                         nn.ReLU(inplace=True))


class EgoBuffer(nn.Module):
    """One EgoBuffer baseline (module docstring).

    Args:
        feature_dim: C, channels of the per-step feature volumes.
        mode: ``avg``, ``gru`` or ``attn``.
        out_size: side of the square answer map (the crop's cells) the model decodes to.
        step_hw: ``(h, w)`` of the per-step volumes.
        hidden: channels of the 4-layer conv net.
        tour_dim: size of the step and tour vectors.
        question_dim: size of the question embedding.
        out_dim: channels of the decoder's widest layer is ``2 * out_dim``; see the module docstring.
        chunk_steps: the length of the tours it was trained on; a whole tour is answered in chunks of it.

    ``forward(steps (B, T, C, h, w), tokens (B, L)) -> logits (B, 1, out_size, out_size)``; every sample
    of a batch has the same T (EMQA trains on singleton batches of fixed 20-step tours).
    """

    def __init__(self, feature_dim: int, *, mode: str, out_size: int, step_hw: tuple[int, int], hidden: int = 64,
                 tour_dim: int = 256, question_dim: int = 64, out_dim: int = 128, chunk_steps: int = 20) -> None:
        super().__init__()
        if mode not in EGOBUFFER_MODES:
            raise QAError(f"unknown EgoBuffer mode {mode!r}: one of {', '.join(EGOBUFFER_MODES)}")
        if isinstance(out_size, bool) or int(out_size) != out_size or out_size < 1:
            raise QAError(f"the answer map's side must be a positive number of cells. Got {out_size!r}")
        h, w = (int(v) for v in step_hw)
        if h < 1 or w < 1:
            raise QAError(f"the per-step volumes need a positive size. Got {tuple(step_hw)}")
        self.feature_dim, self.mode, self.out_size, self.step_hw = feature_dim, mode, int(out_size), (h, w)
        if isinstance(chunk_steps, bool) or int(chunk_steps) != chunk_steps or chunk_steps < 1:
            raise QAError(f"the chunk length must be a positive number of steps. Got {chunk_steps!r}")
        self.tour_dim, self.question_dim, self.chunk_steps = tour_dim, question_dim, int(chunk_steps)
        self.question = QuestionEncoder(question_dim)
        self.convs = nn.Sequential(_down(feature_dim, hidden), _down(hidden, hidden), _down(hidden, hidden),
                                   _down(hidden, hidden))
        for _ in range(4):  # 3x3, stride 2, padding 1: ceil(side / 2)
            h, w = (h + 1) // 2, (w + 1) // 2
        self.flat = nn.Linear(hidden * h * w, tour_dim)
        if mode == "gru":
            self.gru = nn.GRU(tour_dim, tour_dim, batch_first=True)
        elif mode == "attn":
            self.query = nn.Linear(question_dim, tour_dim)
            self.key = nn.Linear(tour_dim, tour_dim)
        self.seed_side = math.ceil(self.out_size / 32)
        widths = [max(8, (2 * out_dim) >> i) for i in range(6)]  # 2 out_dim, out_dim, ..., out_dim / 16
        self.seed = nn.Linear(tour_dim + question_dim, widths[0] * self.seed_side ** 2)
        self.seed_channels = widths[0]
        self.decoder = nn.Sequential(*[_deconv(widths[i], widths[i + 1]) for i in range(5)])
        self.head = nn.Conv2d(widths[5], 1, 1)

    def _check(self, steps: Tensor, tokens: Tensor) -> None:
        want = (self.feature_dim, *self.step_hw)
        if steps.ndim != 5 or tuple(steps.shape[2:]) != want or steps.shape[1] < 1:
            raise QAError(f"the per-step volumes must be (B, T >= 1, {want[0]}, {want[1]}, {want[2]}) for this "
                          f"EgoBuffer model. Got {tuple(steps.shape)}")
        if tokens.shape[0] != steps.shape[0]:
            raise QAError(f"{tokens.shape[0]} questions for {steps.shape[0]} tours")

    def _step_vectors(self, steps: Tensor) -> Tensor:
        b, t = steps.shape[:2]
        return self.flat(self.convs(steps.flatten(0, 1)).flatten(1)).view(b, t, self.tour_dim)

    def attention(self, steps: Tensor, q: Tensor) -> tuple[Tensor, Tensor]:
        """``(weights (B, T), step vectors (B, T, tour_dim))`` of EgoBuffer-Attn for the question
        embedding ``q (B, question_dim)``."""
        if self.mode != "attn":
            raise QAError(f"an EgoBuffer-{self.mode} model has no attention")
        vec = self._step_vectors(steps)
        scores = torch.einsum("bd,btd->bt", self.query(q), self.key(vec)) / math.sqrt(self.tour_dim)
        return torch.softmax(scores, dim=1), vec

    def tour_vector(self, steps: Tensor, q: Tensor) -> Tensor:
        """``(B, tour_dim)``: the tour's representation (the question is read only by ``attn``)."""
        if self.mode == "avg":
            return self.flat(self.convs(steps.mean(1)).flatten(1))
        if self.mode == "gru":
            _, h = self.gru(self._step_vectors(steps))
            return h[-1]
        weights, vec = self.attention(steps, q)
        return torch.einsum("bt,btd->bd", weights, vec)

    def forward(self, steps: Tensor, tokens: Tensor) -> Tensor:
        self._check(steps, tokens)
        q = self.question(tokens)
        x = self.seed(torch.cat([self.tour_vector(steps, q), q], 1))
        x = self.decoder(x.view(-1, self.seed_channels, self.seed_side, self.seed_side))
        x = self.head(x)
        o = (x.shape[-1] - self.out_size) // 2
        return x[..., o:o + self.out_size, o:o + self.out_size]

    def check_output(self, shape: tuple[int, int]) -> None:
        """:class:`QAError` when the answer map asked for is not the square this model decodes to."""
        if tuple(shape) != (self.out_size, self.out_size):
            raise QAError(f"this EgoBuffer-{self.mode} model decodes {self.out_size} x {self.out_size} cells; "
                          f"asked for {shape[0]} x {shape[1]} (train it at this crop size)")


def stitch(parent: MapFrame, chunks: "list[tuple[MapFrame, Tensor]]", *, combine: str = "mean") -> Tensor:
    """Chunk outputs placed into the ``parent`` grid: ``(rows, cols)`` probabilities.

    Each chunk is ``(its frame, probabilities (frame.rows, frame.cols))`` with the parent's cell size
    and an offset of whole cells (parts outside the parent are dropped). A cell takes the mean (or the
    maximum) of the chunks that cover it and 0 where none does.
    """
    if combine not in STITCH_MODES:
        raise QAError(f"unknown way to combine chunks {combine!r}: one of {', '.join(STITCH_MODES)}")
    total = np.zeros(parent.shape, dtype=np.float32)
    count = np.zeros(parent.shape, dtype=np.float32)
    for frame, prob in chunks:
        if tuple(prob.shape) != frame.shape:
            raise QAError(f"a chunk's output {tuple(prob.shape)} is not its frame's shape {frame.shape}")
        try:  # the chunk's window of the whole map, read from its own grid: NaN where it does not reach
            placed = crop_map(prob.detach().float().cpu().numpy(), frame, parent, fill=np.nan)
        except QuestionError as exc:
            raise QAError(f"a chunk does not fit the map: {exc}") from None
        seen = ~np.isnan(placed)
        if combine == "mean":
            total = np.where(seen, total + placed, total)
        else:
            total = np.where(seen, np.fmax(total, placed), total)
        count += seen
    out = total / np.maximum(count, 1) if combine == "mean" else total
    return torch.from_numpy(out.astype(np.float32))


def chunk_projection(projection: Projection, start: int, stop: int) -> Projection:
    """The points of ``projection`` seen from frames ``start`` to ``stop - 1`` (its rows are sorted by frame)."""
    a, b = torch.searchsorted(projection.frame, torch.tensor([start, stop], dtype=projection.frame.dtype)).tolist()
    return Projection(projection.frame[a:b], projection.cell[a:b], projection.pixel[a:b], projection.height[a:b],
                      projection.map_frame, projection.num_frames, projection.image_hw)


def tour_chunks(model: EgoBuffer, projection: Projection) -> list[tuple[int, int, MapFrame]]:
    """A whole tour's chunks: ``(first step, stop, crop frame)`` of every consecutive ``model.chunk_steps``
    steps (the last may be shorter) whose frames observed some cell; the crop is the ``out_size`` window
    centred on those cells. The same for every question of the tour."""
    out = []
    for start in range(0, projection.num_frames, model.chunk_steps):
        stop = min(start + model.chunk_steps, projection.num_frames)
        part = chunk_projection(projection, start, stop)
        if len(part):
            out.append((start, stop, crop_frame(projection.map_frame, part, model.out_size)))
    return out


@torch.no_grad()
def predict_whole_tour(model: EgoBuffer, steps: Tensor, projection: Projection, tokens: Tensor, *,
                       combine: str = "mean", chunks: "list[tuple[int, int, MapFrame]] | None" = None) -> Tensor:
    """A whole tour's answer ``(rows, cols)`` of ``projection.map_frame`` (module docstring, "Full tours").

    The tour's ``steps (T, C, h, w)`` are cut into the chunks of :func:`tour_chunks` (``chunks``: those
    computed once for the tour); each chunk's answer covers its crop, and the crops are stitched.
    """
    if steps.ndim != 4 or steps.shape[0] != projection.num_frames:
        raise QAError(f"a whole tour needs (T, C, h, w) volumes for its {projection.num_frames} frames. Got "
                      f"{tuple(steps.shape)}")
    model.eval()
    spans = tour_chunks(model, projection) if chunks is None else chunks
    probs: list[Tensor | None] = [None] * len(spans)
    # the chunks of the full length in one batch (the models treat the samples of a batch apart)
    full = [i for i, (a, b, _) in enumerate(spans) if b - a == model.chunk_steps]
    for group in ([full] if full else []) + [[i] for i in range(len(spans)) if i not in full]:
        x = torch.stack([steps[spans[i][0]:spans[i][1]] for i in group]).float()
        out = answer_probabilities(model(x, tokens.expand(len(group), -1)))[:, 0]
        for k, i in enumerate(group):
            probs[i] = out[k]
    return stitch(projection.map_frame, [(f, p) for (_, _, f), p in zip(spans, probs)], combine=combine)

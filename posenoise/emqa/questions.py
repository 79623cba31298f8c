"""EMQA questions and their ground-truth answer maps (EMQA, Datta et al. CVPR 2022).

Templates (EMQA): ``"where did you see the X?"``, ``"where did you first see the X?"``, ``"where did
you last see the X?"`` over the 12 categories (:data:`posenoise.datasets.scenes.CATEGORIES`), asked
only for categories seen in the tour.

EMQA's code and data were never released; our definitions:

- An instance is **seen** in a frame when it covers at least ``min_pixels`` pixels of the frame's
  instance image (``qa.min_instance_pixels``; scale it with the image area).
- ``see X``: the union of the top-down cells of every instance of X seen in any frame.
- ``first X``: the instances of X seen in the *first* frame in which any X is seen.
- ``last X``: the instances of X seen in the *last* frame in which any X is seen.

The answer map of a question is a bool map on the memory's grid: the cells of the GT top-down
instance map (:func:`posenoise.datasets.topdown.topdown_maps`, topmost object surface per cell)
that belong to the answer instances. An instance can be seen and still have no top-down cell
(fully under another object); its question is then dropped when its answer map is empty.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from posenoise.datasets.scenes import CATEGORIES
from posenoise.datasets.topdown import MapFrame
from posenoise.errors import PosenoiseError

__all__ = ["QuestionError", "TEMPLATES", "KINDS", "Question", "Visibility", "visibility", "tour_questions",
           "answer_instances", "answer_map", "crop_map", "question_tokens", "VOCABULARY"]

TEMPLATES = {
    "see": "where did you see the {}?",
    "first": "where did you first see the {}?",
    "last": "where did you last see the {}?",
}
KINDS = tuple(TEMPLATES)


class QuestionError(PosenoiseError, ValueError):
    """A question that cannot be asked: unknown kind or category, frames that do not match."""


@dataclass(frozen=True)
class Question:
    """``kind`` in :data:`KINDS`, ``category`` one of the 12; :attr:`text` is the template's sentence."""

    kind: str
    category: str

    def __post_init__(self) -> None:
        if self.kind not in TEMPLATES:
            raise QuestionError(f"question kind must be one of {', '.join(KINDS)}. Got {self.kind!r}")
        if self.category not in CATEGORIES:
            raise QuestionError(f"unknown category {self.category!r}; the 12 EMQA categories are "
                                f"{', '.join(CATEGORIES)}")

    @property
    def label(self) -> int:
        """The category's label 1..12."""
        return CATEGORIES.index(self.category) + 1

    @property
    def text(self) -> str:
        return TEMPLATES[self.kind].format(self.category)


def _words(text: str) -> list[str]:
    return text.replace("?", " ?").split()


# every word any question can use: the templates' words and the categories
VOCABULARY: tuple[str, ...] = ("<pad>",) + tuple(sorted({w for t in TEMPLATES.values() for w in _words(t.format(""))}
                                                         | set(CATEGORIES)))


def question_tokens(question: Question) -> list[int]:
    """Token ids of the question's words in :data:`VOCABULARY` (0 is padding)."""
    return [VOCABULARY.index(w) for w in _words(question.text)]


@dataclass(frozen=True)
class Visibility:
    """Which instances are seen in which frame: ``seen[t]`` maps a category label to the set of its
    instance ids seen in frame ``t`` (see the module docstring)."""

    seen: tuple[dict[int, frozenset[int]], ...]
    min_pixels: int

    @property
    def num_frames(self) -> int:
        return len(self.seen)

    def categories(self) -> list[int]:
        """Labels seen in at least one frame, ascending."""
        return sorted({c for frame in self.seen for c in frame})


def visibility(semantic: np.ndarray, instance: np.ndarray, *, min_pixels: int) -> Visibility:
    """Per frame, the instances (by category) that cover at least ``min_pixels`` pixels.

    Args:
        semantic: ``(T, H, W)`` category labels (0 = void).
        instance: ``(T, H, W)`` instance ids (0 = none), from the same renders.
        min_pixels: the "seen" threshold (>= 1).
    """
    sem = np.asarray(semantic)
    ins = np.asarray(instance)
    if sem.ndim != 3 or sem.shape != ins.shape:
        raise QuestionError(f"semantic and instance frames must both be (T, H, W). Got {sem.shape} and {ins.shape}")
    if isinstance(min_pixels, bool) or not isinstance(min_pixels, (int, np.integer)) or min_pixels < 1:
        raise QuestionError(f"min_pixels must be a positive integer. Got {min_pixels!r}")
    out = []
    for s, i in zip(sem, ins):
        mask = i > 0
        ids, counts = np.unique(i[mask], return_counts=True)
        frame: dict[int, set[int]] = {}
        if ids.size:
            # an instance's category: the label of its pixels (one per instance in a scene)
            flat_i, flat_s = i[mask], s[mask]
            order = np.argsort(flat_i, kind="stable")
            starts = np.searchsorted(flat_i[order], ids)
            first_pix = order[starts]
            for inst, cnt, cat in zip(ids.tolist(), counts.tolist(), flat_s[first_pix].tolist()):
                if cnt >= min_pixels and cat > 0:
                    frame.setdefault(int(cat), set()).add(int(inst))
        out.append({c: frozenset(v) for c, v in frame.items()})
    return Visibility(tuple(out), int(min_pixels))


def tour_questions(vis: Visibility, *, kinds: Sequence[str] = KINDS) -> list[Question]:
    """Every question of ``kinds`` about a category seen in the tour (category order, then kind order)."""
    return [Question(k, CATEGORIES[c - 1]) for c in vis.categories() for k in kinds]


def answer_instances(question: Question, vis: Visibility) -> frozenset[int]:
    """The instance ids that answer ``question`` (module docstring); empty when the category is unseen."""
    frames = [t for t, f in enumerate(vis.seen) if question.label in f]
    if not frames:
        return frozenset()
    if question.kind == "first":
        return vis.seen[frames[0]][question.label]
    if question.kind == "last":
        return vis.seen[frames[-1]][question.label]
    return frozenset().union(*(vis.seen[t][question.label] for t in frames))


def answer_map(question: Question, vis: Visibility, instance_map: np.ndarray) -> np.ndarray:
    """``(rows, cols)`` bool: the top-down cells of the answer instances on ``instance_map`` (the GT
    top-down instance map on the memory's grid)."""
    ids = np.fromiter(answer_instances(question, vis), dtype=np.int64)
    return np.isin(np.asarray(instance_map), ids)


def crop_map(array: np.ndarray, parent: MapFrame, sub: MapFrame, *, fill=0) -> np.ndarray:
    """The window ``sub`` of a map on ``parent`` (same cell size, whole-cell offset); cells of ``sub``
    outside ``parent`` get ``fill``. ``array (..., parent.rows, parent.cols)``."""
    if not math.isclose(sub.cell_size_m, parent.cell_size_m):
        raise QuestionError(f"the maps have different cell sizes ({parent.cell_size_m} m and {sub.cell_size_m} m)")
    dc = (sub.x_min - parent.x_min) / parent.cell_size_m
    dr = (sub.z_min - parent.z_min) / parent.cell_size_m
    if abs(dc - round(dc)) > 1e-6 or abs(dr - round(dr)) > 1e-6:
        raise QuestionError("a sub-grid must be offset from its parent by whole cells")
    a = np.asarray(array)
    if a.shape[-2:] != parent.shape:
        raise QuestionError(f"the map is {a.shape[-2:]} but its grid is {parent.shape}")
    r0, c0 = int(round(dr)), int(round(dc))
    out = np.full(a.shape[:-2] + sub.shape, fill, dtype=a.dtype)
    rs, re = max(r0, 0), min(r0 + sub.rows, parent.rows)
    cs, ce = max(c0, 0), min(c0 + sub.cols, parent.cols)
    if rs < re and cs < ce:
        out[..., rs - r0:re - r0, cs - c0:ce - c0] = a[..., rs:re, cs:ce]
    return out

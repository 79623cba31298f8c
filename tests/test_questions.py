"""EMQA questions (posenoise.emqa.questions): visibility threshold, see/first/last answer
instances and maps, vocabulary, crops, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from posenoise.datasets.scenes import CATEGORIES
from posenoise.datasets.topdown import MapFrame
from posenoise.emqa.questions import (KINDS, VOCABULARY, Question, QuestionError, answer_instances, answer_map,
                                            crop_map, question_tokens, tour_questions, visibility)

BED, CHAIR, SOFA = (CATEGORIES.index(c) + 1 for c in ("bed", "chair", "sofa"))


def frames_with(objects_per_frame, hw=(10, 10)):
    """Semantic/instance frames where each (category, instance, pixels) covers that many pixels."""
    t = len(objects_per_frame)
    sem = np.zeros((t, *hw), np.uint8)
    ins = np.zeros((t, *hw), np.int32)
    for k, objs in enumerate(objects_per_frame):
        pos = 0
        for cat, inst, n in objs:
            flat_s, flat_i = sem[k].reshape(-1), ins[k].reshape(-1)
            flat_s[pos:pos + n] = cat
            flat_i[pos:pos + n] = inst
            pos += n
    return sem, ins


def test_visibility_threshold_counts_pixels_per_instance():
    sem, ins = frames_with([[(BED, 4, 5), (CHAIR, 7, 4)], [(CHAIR, 7, 6), (CHAIR, 8, 3)]])
    vis = visibility(sem, ins, min_pixels=5)
    assert vis.seen[0] == {BED: frozenset({4})}  # the chair's 4 pixels are below 5
    assert vis.seen[1] == {CHAIR: frozenset({7})}
    assert vis.categories() == [BED, CHAIR]
    assert visibility(sem, ins, min_pixels=3).seen[1] == {CHAIR: frozenset({7, 8})}


def test_first_question_answers_the_instances_of_the_first_frame_with_that_category():
    # chair 7 in frame 1, chairs 8 and 9 in frame 2, chair 10 in frame 4; frame 0 has no chair
    sem, ins = frames_with([[(BED, 1, 20)], [(CHAIR, 7, 20)], [(CHAIR, 8, 20), (CHAIR, 9, 20)], [],
                            [(CHAIR, 10, 20), (BED, 1, 20)]])
    vis = visibility(sem, ins, min_pixels=10)
    assert answer_instances(Question("first", "chair"), vis) == {7}
    assert answer_instances(Question("last", "chair"), vis) == {10}
    assert answer_instances(Question("see", "chair"), vis) == {7, 8, 9, 10}
    assert answer_instances(Question("first", "bed"), vis) == answer_instances(Question("last", "bed"), vis) == {1}
    assert answer_instances(Question("see", "sofa"), vis) == frozenset()
    # the answer map: the cells of those instances on the top-down instance map
    topdown = np.array([[0, 7, 7], [8, 9, 10], [1, 0, 10]])
    np.testing.assert_array_equal(answer_map(Question("first", "chair"), vis, topdown),
                                  [[0, 1, 1], [0, 0, 0], [0, 0, 0]])
    np.testing.assert_array_equal(answer_map(Question("last", "chair"), vis, topdown),
                                  [[0, 0, 0], [0, 0, 1], [0, 0, 1]])
    np.testing.assert_array_equal(answer_map(Question("see", "chair"), vis, topdown),
                                  [[0, 1, 1], [1, 1, 1], [0, 0, 1]])


def test_questions_only_for_seen_categories_in_template_order():
    sem, ins = frames_with([[(SOFA, 3, 20)], [(BED, 1, 20)]])
    qs = tour_questions(visibility(sem, ins, min_pixels=1))
    assert [(q.kind, q.category) for q in qs] == [(k, "bed") for k in KINDS] + [(k, "sofa") for k in KINDS]
    assert qs[1].text == "where did you first see the bed?"
    assert Question("last", "sofa").text == "where did you last see the sofa?"


def test_tokens_cover_every_question_and_differ_by_category_and_kind():
    seen = set()
    for c in CATEGORIES:
        for k in KINDS:
            tok = question_tokens(Question(k, c))
            assert 0 not in tok and all(0 < t < len(VOCABULARY) for t in tok)
            seen.add(tuple(tok))
    assert len(seen) == 36


def test_crop_map_windows_and_fills_outside():
    parent = MapFrame(0.0, 0.0, 0.1, 4, 5)
    a = np.arange(20).reshape(4, 5)
    sub = MapFrame(0.2, -0.1, 0.1, 3, 4)  # col offset 2, row offset -1
    out = crop_map(a, parent, sub, fill=-1)
    np.testing.assert_array_equal(out, [[-1, -1, -1, -1], [2, 3, 4, -1], [7, 8, 9, -1]])
    with pytest.raises(QuestionError, match="cell sizes"):
        crop_map(a, parent, MapFrame(0.0, 0.0, 0.2, 2, 2))
    with pytest.raises(QuestionError, match="whole cells"):
        crop_map(a, parent, MapFrame(0.05, 0.0, 0.1, 2, 2))


def test_bad_questions_and_frames_are_clear_errors():
    with pytest.raises(QuestionError, match="unknown category 'television'"):
        Question("see", "television")
    with pytest.raises(QuestionError, match="kind must be one of"):
        Question("where", "bed")
    with pytest.raises(QuestionError, match=r"\(T, H, W\)"):
        visibility(np.zeros((2, 3, 3)), np.zeros((2, 3, 4)), min_pixels=1)
    with pytest.raises(QuestionError, match="min_pixels"):
        visibility(np.zeros((1, 3, 3)), np.zeros((1, 3, 3)), min_pixels=0)

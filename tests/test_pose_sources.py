"""Pose sources (posenoise.robustness.pose_sources): parsing, the estimate/truth pairs, bad strings."""

from __future__ import annotations

import numpy as np
import pytest

from posenoise.datasets.houses import generate_house
from posenoise.datasets.navigation import build_navgrid
from posenoise.datasets.tours import generate_tour
from posenoise.robustness.pose_sources import PoseSource, PoseSourceError, parse_pose_source, tour_poses


def test_parse_every_kind():
    assert parse_pose_source("gt") == PoseSource("gt")
    assert parse_pose_source("independent:ILQR:1.0") == PoseSource("independent", noise="ILQR:1.0")
    assert parse_pose_source("dead_reckoning:LoCoBot-Lite/Proportional:0.5").noise == "LoCoBot-Lite/Proportional:0.5"
    assert parse_pose_source("vo:runs/vo/emqa") == PoseSource("vo", models_dir="runs/vo/emqa")
    assert str(parse_pose_source("perturb:ILQR")) == "perturb:ILQR"


@pytest.mark.parametrize("text, match", [
    ("noisy", "unknown pose source 'noisy'"),
    ("gt:1", "takes no argument"),
    ("independent", "needs a controller"),
    ("independent:PID:1.0", "PID"),
    ("independent:ILQR:x", "must be a number"),
    ("independent:none", "not 'none'"),
    ("vo:", "needs a models directory"),
])
def test_bad_pose_sources_name_the_problem(text, match):
    with pytest.raises(PoseSourceError, match=match):
        parse_pose_source(text)


def test_estimates_and_truths():
    scene = generate_house(2, num_rooms=3)
    grid = build_navgrid(scene)
    tour = generate_tour(scene, grid, spec="emqa", seed=0)
    gt = tour_poses("gt", tour, grid, np.random.default_rng(0))
    np.testing.assert_array_equal(gt.estimate, tour.poses)
    ind = tour_poses("independent:ILQR:1.0", tour, grid, np.random.default_rng(0))
    np.testing.assert_array_equal(ind.truth, tour.poses)  # frames at GT, estimate noisy
    assert np.abs(ind.estimate - tour.poses).max() > 0.01
    again = tour_poses("independent:ILQR:1.0", tour, grid, np.random.default_rng(0))
    np.testing.assert_array_equal(again.estimate, ind.estimate)  # same seed, same poses
    dr = tour_poses("dead_reckoning:ILQR:1.0", tour, grid, np.random.default_rng(0))
    assert np.abs(dr.truth - tour.poses).max() > 0.01  # the agent drifted; frames follow it
    with pytest.raises(PoseSourceError, match="needs a renderer"):
        from posenoise.vo.predict import VOSet

        tour_poses("vo:x", tour, grid, np.random.default_rng(0),
                   vo_set=VOSet({}, (32, 32), "emqa", None, {}))

"""Guided tours on generated houses: every room, navigable poses, exact steps, files, short tours."""

from __future__ import annotations

import json

import numpy as np
import pytest

from posenoise.datasets.agent import ACTION_SPECS, Action
from posenoise.datasets.houses import generate_house
from posenoise.datasets.navigation import build_navgrid
from posenoise.datasets.render import Camera, Renderer
from posenoise.datasets.tours import (Tour, TourError, generate_tour, load_tour, render_tour, save_tour,
                                      short_tours)
from posenoise.errors import PosenoiseError
from posenoise.geometry import between


@pytest.fixture(scope="module", params=[1, 6])
def house(request):
    scene = generate_house(request.param, scene_id=f"house_t{request.param}")
    grid = build_navgrid(scene, cell_size_m=0.05, agent_radius_m=0.1)
    return scene, grid


@pytest.fixture(scope="module")
def tour(house):
    scene, grid = house
    return generate_tour(scene, grid, spec="emqa", seed=3)


def test_tour_visits_every_room(house, tour):
    scene, _ = house
    assert sorted(tour.metadata["rooms_visited"]) == sorted(r.index for r in scene.rooms)
    assert tour.metadata["rooms_unreached"] == []
    assert tour.num_frames == tour.num_steps + 1 and tour.poses.dtype == np.float64
    # A full look-around (40 turns of 9 deg) per room.
    assert tour.num_steps >= 40 * len(scene.rooms)


def test_tour_poses_navigable_and_steps_exact(house, tour):
    _, grid = house
    assert grid.is_navigable(tour.poses[:, :2]).all()
    spec = ACTION_SPECS["emqa"]
    d = between(tour.poses[:-1], tour.poses[1:])
    for a, delta, collided, p0, p1 in zip(tour.actions, d, tour.collisions, tour.poses[:-1], tour.poses[1:]):
        # No step passes through an obstacle: the whole segment stays in free cells.
        assert grid.segment_free_fraction(p0[:2], p1[:2]) == pytest.approx(1.0)
        if a == Action.MOVE_FORWARD and not collided:
            np.testing.assert_allclose(delta, [0.0, -spec.forward_m, 0.0], atol=1e-12)
        elif a == Action.TURN_LEFT:
            np.testing.assert_allclose(delta, [0.0, 0.0, spec.turn_rad], atol=1e-12)
        elif a == Action.TURN_RIGHT:
            np.testing.assert_allclose(delta, [0.0, 0.0, -spec.turn_rad], atol=1e-12)
        else:
            assert a == Action.MOVE_FORWARD and collided
            assert abs(delta[2]) < 1e-12 and np.hypot(delta[0], delta[1]) < spec.forward_m


def test_same_seed_same_tour(house, tour):
    scene, grid = house
    again = generate_tour(scene, grid, spec="emqa", seed=3)
    assert again.actions.tobytes() == tour.actions.tobytes()
    assert again.poses.tobytes() == tour.poses.tobytes()
    other = generate_tour(scene, grid, spec="emqa", seed=4)
    assert other.poses.tobytes() != tour.poses.tobytes()


def test_pointnav_tour(house):
    scene, grid = house
    t = generate_tour(scene, grid, spec="pointnav", seed=0)
    assert t.spec == "pointnav"
    fwd = (t.actions == Action.MOVE_FORWARD) & ~t.collisions
    steps = np.linalg.norm(np.diff(t.poses[:, :2], axis=0), axis=1)[fwd]
    np.testing.assert_allclose(steps, 0.25, atol=1e-12)
    assert np.count_nonzero(t.actions == Action.TURN_LEFT) >= 12 * len(scene.rooms)


def test_save_load_round_trip_and_errors(tmp_path, tour):
    path = save_tour(tour, tmp_path)
    back = load_tour(path)
    assert back.tour_id == tour.tour_id and back.scene_id == tour.scene_id and back.spec == "emqa"
    assert back.poses.tobytes() == tour.poses.tobytes() and back.actions.tobytes() == tour.actions.tobytes()
    assert back.collisions.tobytes() == tour.collisions.tobytes()
    assert back.metadata == json.loads(json.dumps(tour.metadata))
    assert load_tour(path.with_suffix(".npz")).num_steps == tour.num_steps
    # Corruption is detected, files are never half-read.
    npz = path.with_suffix(".npz")
    npz.write_bytes(npz.read_bytes()[:-10])
    with pytest.raises(TourError, match="checksum"):
        load_tour(path)
    path.write_text("{not json")
    with pytest.raises(TourError, match="not a valid tour file"):
        load_tour(path)
    with pytest.raises(TourError, match="no such tour file"):
        load_tour(tmp_path / "missing.json")


def test_short_tours_are_windows(tour):
    shorts = short_tours(tour, length=20, count=50, seed=0)
    assert len(shorts) == 50
    for s in shorts:
        off = s.metadata["offset"]
        assert s.num_frames == 20 and s.num_steps == 19
        np.testing.assert_array_equal(s.poses, tour.poses[off : off + 20])
        np.testing.assert_array_equal(s.actions, tour.actions[off : off + 19])
    tiled = short_tours(tour, length=10)
    assert [s.metadata["offset"] for s in tiled[:3]] == [0, 10, 20]
    with pytest.raises(TourError, match="fewer than the window length"):
        short_tours(tiled[0], length=11)
    with pytest.raises(TourError, match="at least 2 frames"):
        short_tours(tour, length=1)


def test_render_tour_on_demand_and_cached(tmp_path, house, tour):
    scene, _ = house
    renderer = Renderer(scene, Camera(32, 24))
    short = short_tours(tour, length=6)[0]
    direct = render_tour(short, renderer)
    assert direct.rgb.shape == (6, 24, 32, 3) and direct.depth.dtype == np.float32
    cached = render_tour(short, renderer, cache_dir=tmp_path)
    again = render_tour(short, renderer, cache_dir=tmp_path, frames=[1, 4])
    assert len(list(tmp_path.glob("*.npz"))) == 1
    for name in ("rgb", "depth", "semantic", "instance"):
        assert getattr(cached, name).tobytes() == getattr(direct, name).tobytes()
        assert getattr(again, name).tobytes() == getattr(direct, name)[[1, 4]].tobytes()
    with pytest.raises(TourError, match="frame indices"):
        render_tour(short, renderer, frames=[6])


def test_bad_tour_arrays():
    with pytest.raises(TourError, match="actions"):
        Tour("t", "s", "emqa", np.zeros(3), np.zeros((3, 3)), np.zeros(3))


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(10, 20))
def test_tours_of_many_houses_reach_every_room(seed):
    scene = generate_house(seed)
    grid = build_navgrid(scene, cell_size_m=0.05, agent_radius_m=0.1)
    t = generate_tour(scene, grid, spec="emqa", seed=seed)
    assert t.metadata["rooms_unreached"] == []
    assert len(t.metadata["rooms_visited"]) == len(scene.rooms)
    assert grid.is_navigable(t.poses[:, :2]).all()
    for p0, p1 in zip(t.poses[:-1], t.poses[1:]):
        assert grid.segment_free_fraction(p0[:2], p1[:2]) == pytest.approx(1.0)


def test_cache_follows_the_renderer_and_survives_corruption(tmp_path, house, tour):
    scene, _ = house
    short = short_tours(tour, length=4)[0]
    near = Renderer(scene, Camera(16, 16), max_depth_m=1.0)
    far = Renderer(scene, Camera(16, 16))
    a = render_tour(short, near, cache_dir=tmp_path)
    b = render_tour(short, far, cache_dir=tmp_path)
    assert len(list(tmp_path.glob("*.npz"))) == 2  # different options, different cache entries
    assert a.depth.max() <= 1.0 < b.depth.max()
    for f in tmp_path.glob("*.npz"):
        f.write_bytes(f.read_bytes()[:100])  # truncated: rebuilt, not an error
    again = render_tour(short, far, cache_dir=tmp_path)
    assert again.depth.tobytes() == b.depth.tobytes()


def test_malformed_tour_files(tmp_path, tour):
    path = save_tour(tour, tmp_path)
    doc = json.loads(path.read_text())
    for key, value in (("scene_id", None), ("arrays", ""), ("arrays", "../x.npz"), ("spec", "fast")):
        bad = dict(doc)
        if value is None:
            bad.pop(key)
        else:
            bad[key] = value
        path.write_text(json.dumps(bad))
        with pytest.raises(PosenoiseError):
            load_tour(path)
    odd = Tour("t1", "s", "emqa", tour.actions[:3], tour.poses[:4], tour.collisions[:3], {"x": np.float32(1)})
    with pytest.raises(TourError, match="JSON-ready"):
        save_tour(odd, tmp_path / "odd")
    assert not (tmp_path / "odd").exists() or not any((tmp_path / "odd").iterdir())  # nothing half-written
    with pytest.raises(TourError, match="plain file name"):
        save_tour(Tour("../up", "s", "emqa", tour.actions[:1], tour.poses[:2], tour.collisions[:1]), tmp_path)

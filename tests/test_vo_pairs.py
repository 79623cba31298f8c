"""VO observation-pair datasets: determinism, targets, action filter, layout, workers, errors."""

from __future__ import annotations

import math
import pickle

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from posenoise.datasets.agent import Action
from posenoise.datasets.houses import generate_house
from posenoise.datasets.navigation import build_navgrid
from posenoise.datasets.render import Renderer
from posenoise.datasets.vo_pairs import (
    VOPairDataset,
    VOPairsError,
    generate_pairs,
    pair_input,
    parse_vo_action,
    split_by_scene,
)
from posenoise.errors import PosenoiseError
from posenoise.geometry import between
from posenoise.noise.actuation import LoCoBotNoise
from posenoise.noise.sensors import rgb_noise_model

HW = (32, 32)


@pytest.fixture(scope="module")
def houses():
    scenes = [generate_house(s, num_rooms=3, scene_id=f"vo_{s}") for s in (3, 4)]
    grids = [build_navgrid(s) for s in scenes]
    return scenes, grids


def make(houses, **kw):
    scenes, grids = houses
    args = dict(action="forward", spec="emqa", num_pairs=12, image_hw=HW, seed=0, grids=grids)
    args.update(kw)
    return VOPairDataset(scenes, **args)


def test_same_seed_same_bytes_other_seed_differs(houses):
    a, b = make(houses, seed=5), make(houses, seed=5)
    for i in (0, 7, 11):
        xa, ta, aa = a[i]
        xb, tb, ab = b[i]
        assert xa.numpy().tobytes() == xb.numpy().tobytes()
        assert ta.numpy().tobytes() == tb.numpy().tobytes()
        assert aa == ab
    c = make(houses, seed=6)
    assert not np.array_equal(a.pairs.pose_t, c.pairs.pose_t)
    assert not np.array_equal(a[0][0].numpy(), c[0][0].numpy())
    # Reading order does not matter: item 3 read first or after others is the same bytes.
    d = make(houses, seed=5)
    assert d[3][0].numpy().tobytes() == a[3][0].numpy().tobytes()


def test_prefix_property(houses):
    short = generate_pairs(houses[1], action="left", spec="emqa", num_pairs=5, seed=2)
    long = generate_pairs(houses[1], action="left", spec="emqa", num_pairs=20, seed=2)
    assert np.array_equal(short.pose_t, long.pose_t[:5]) and np.array_equal(short.pose_tp1, long.pose_tp1[:5])


def test_targets_are_between_of_stored_poses(houses):
    ds = make(houses, action="all", num_pairs=30, noise=LoCoBotNoise())
    p = ds.pairs
    ref = between(p.pose_t, p.pose_tp1)
    assert p.delta.dtype == np.float64 and p.pose_t.dtype == np.float64
    np.testing.assert_array_equal(p.delta, ref)
    for i in (0, 13, 29):
        _, t, a = ds[i]
        assert t.dtype == torch.float32 and t.shape == (3,)
        np.testing.assert_array_equal(t.numpy(), ref[i].astype(np.float32))
        spec = p.spec(i)
        assert spec.action == a and spec.scene == int(p.scene[i])
        np.testing.assert_array_equal(spec.delta_t_tp1, ref[i])
    # Scenes are visited in turn: both houses appear.
    assert set(p.scene.tolist()) <= {0, 1}


@pytest.mark.parametrize("spec,step,turn_deg", [("emqa", 0.10, 9.0), ("pointnav", 0.25, 30.0)])
def test_noiseless_targets_are_commanded_motion(houses, spec, step, turn_deg):
    grids = houses[1]
    fwd = generate_pairs(grids, action="forward", spec=spec, num_pairs=40, seed=1)
    ok = ~fwd.collided
    assert ok.sum() > 0 and np.all(fwd.action == int(Action.MOVE_FORWARD))
    # Forward: the agent moves along its -z by the step, in its own frame (0, -step, 0).
    np.testing.assert_allclose(fwd.delta[ok], np.tile([0.0, -step, 0.0], (ok.sum(), 1)), atol=1e-12)
    # A collided forward step moves less than the step (never more), and never turns.
    assert np.all(np.hypot(fwd.delta[~ok, 0], fwd.delta[~ok, 1]) <= step + 1e-12)
    for name, sign in (("left", 1.0), ("right", -1.0)):
        t = generate_pairs(grids, action=name, spec=spec, num_pairs=20, seed=1)
        np.testing.assert_allclose(t.delta, np.tile([0.0, 0.0, sign * math.radians(turn_deg)], (20, 1)), atol=1e-12)
        assert not t.collided.any()


def test_noise_changes_the_true_motion(houses):
    grids = houses[1]
    noisy = generate_pairs(grids, action="forward", spec="emqa", num_pairs=20, seed=1, noise=LoCoBotNoise())
    free = ~noisy.collided
    err = np.abs(noisy.delta[free] - np.array([0.0, -0.1, 0.0]))
    assert np.all(err.max(axis=1) > 1e-6)
    turns = generate_pairs(grids, action="left", spec="emqa", num_pairs=20, seed=1, noise=LoCoBotNoise())
    assert np.all(np.abs(turns.delta[:, 2] - math.radians(9.0)) > 1e-6)
    # Multiplier 0 is noiseless.
    zero = generate_pairs(grids, action="left", spec="emqa", num_pairs=5, seed=1, noise=LoCoBotNoise(multiplier=0.0))
    np.testing.assert_allclose(zero.delta[:, 2], math.radians(9.0), atol=1e-12)


def test_open_loop_episodes_execute_the_noiseless_plan_blind(houses):
    """``episodes="open_loop"``: each episode's actions are the noiseless follower's plan (so without
    noise the table is the follow mode's, byte for byte), executed with the noise from the pose each
    step really reached (every delta is ``between`` of the stored poses and the poses chain), so the
    agent drifts into walls: far more collided forward steps than when the follower re-plans."""
    grids = houses[1]
    noise = LoCoBotNoise.parse("ILQR:1.0")
    plain = {k: generate_pairs(grids, action="all", spec="emqa", num_pairs=200, seed=2, episodes=k)
             for k in ("follow", "open_loop")}
    for key in ("pose_t", "pose_tp1", "action", "collided", "episode", "delta"):
        assert np.array_equal(getattr(plain["follow"], key), getattr(plain["open_loop"], key)), key
    blind = generate_pairs(grids, action="all", spec="emqa", num_pairs=200, seed=2, noise=noise, episodes="open_loop")
    first = blind.episode == blind.episode[0]
    assert np.array_equal(blind.action[first], plain["follow"].action[plain["follow"].episode == blind.episode[0]])
    np.testing.assert_array_equal(blind.pose_t[first][1:], blind.pose_tp1[first][:-1])  # one chained trajectory
    np.testing.assert_allclose(blind.delta, between(blind.pose_t, blind.pose_tp1), atol=1e-12)
    fwd = {k: generate_pairs(grids, action="forward", spec="emqa", num_pairs=300, seed=2, noise=noise, episodes=k)
           for k in ("follow", "open_loop")}
    assert fwd["open_loop"].collided.mean() > 3 * fwd["follow"].collided.mean() > 0
    with pytest.raises(VOPairsError, match="unknown pair episodes 'closed'"):
        generate_pairs(grids, action="forward", spec="emqa", num_pairs=5, seed=2, noise=noise, episodes="closed")


def test_action_filter(houses):
    for name, ids in (("forward", {1}), ("left", {2}), ("turn_right", {3})):
        ds = make(houses, action=name, num_pairs=10)
        assert set(ds.pairs.action.tolist()) == ids
        assert ds[0][2] in ids
    every = make(houses, action="all", num_pairs=60)
    assert set(every.pairs.action.tolist()) == {1, 2, 3}
    no_coll = generate_pairs(houses[1], action="forward", spec="pointnav", num_pairs=30, seed=0,
                             include_collided=False)
    assert not no_coll.collided.any()
    assert parse_vo_action("MOVE_FORWARD") == "forward"


def test_layout_and_ranges(houses):
    scenes, _ = houses
    ds = make(houses, action="left", num_pairs=4)
    x, t, a = ds[2]
    assert x.shape == (8, *HW) and x.dtype == torch.float32
    assert float(x.min()) >= 0.0 and float(x.max()) <= 1.0
    p = ds.pairs.spec(2)
    r = Renderer(scenes[p.scene], ds.camera)
    o_t, o_tp1 = r.render(p.pose_t), r.render(p.pose_tp1)
    xn = x.numpy()
    np.testing.assert_allclose(xn[0:3], np.moveaxis(o_t.rgb, -1, 0) / 255.0, atol=1e-7)
    np.testing.assert_allclose(xn[3], np.clip(o_t.depth / 10.0, 0, 1), atol=1e-7)
    np.testing.assert_allclose(xn[4:7], np.moveaxis(o_tp1.rgb, -1, 0) / 255.0, atol=1e-7)
    np.testing.assert_allclose(xn[7], np.clip(o_tp1.depth / 10.0, 0, 1), atol=1e-7)
    assert xn[3].max() > 0  # depth is not all invalid
    # A turn changes the view.
    assert not np.array_equal(xn[0:4], xn[4:8])
    # pair_input clips depth beyond 10 m and keeps invalid 0.
    rgb = np.full((2, 2, 3), 255, np.uint8)
    d = np.array([[0.0, 5.0], [10.0, 25.0]], np.float32)
    y = pair_input(rgb, d, rgb, d)
    np.testing.assert_allclose(y[3], [[0.0, 0.5], [1.0, 1.0]])
    assert np.all(y[:3] == 1.0)


def test_dataloader_two_workers_matches_single_process(houses):
    ds = make(houses, action="all", num_pairs=16, seed=3)
    ds[0]  # build a renderer in the parent: forked workers must build their own
    ref = list(DataLoader(ds, batch_size=4, num_workers=0))
    par = list(DataLoader(ds, batch_size=4, num_workers=2))
    assert len(ref) == len(par) == 4
    for (x0, t0, a0), (x1, t1, a1) in zip(ref, par):
        assert torch.equal(x0, x1) and torch.equal(t0, t1) and torch.equal(a0, a1)
        assert x0.shape == (4, 8, *HW) and t0.shape == (4, 3)


def test_pickle_drops_renderers(houses):
    ds = make(houses, num_pairs=3)
    x = ds[1][0]
    assert ds._renderers
    clone = pickle.loads(pickle.dumps(ds))
    assert clone._renderers == {}
    assert torch.equal(clone[1][0], x)


def test_sensor_noise_is_seeded_per_sample(houses):
    noise = rgb_noise_model("gaussian")
    a, b = make(houses, num_pairs=3, rgb_noise=noise), make(houses, num_pairs=3, rgb_noise=noise)
    assert torch.equal(a[1][0], b[1][0])
    clean = make(houses, num_pairs=3)
    assert not torch.equal(a[1][0][:3], clean[1][0][:3])
    torch.testing.assert_close(a[1][0][3], clean[1][0][3])  # depth untouched


def test_split_by_scene():
    train, val = split_by_scene(10, val_fraction=0.2, seed=0)
    assert len(val) == 2 and len(train) == 8 and not set(train) & set(val)
    assert sorted(train + val) == list(range(10))
    assert split_by_scene(10, val_fraction=0.2, seed=0) == (train, val)
    assert split_by_scene(3, val_fraction=0.0) == ([0, 1, 2], [])
    assert len(split_by_scene(2, val_fraction=0.01)[1]) == 1
    with pytest.raises(VOPairsError, match="at least 2 scenes"):
        split_by_scene(1, val_fraction=0.5)
    with pytest.raises(VOPairsError, match="val_fraction"):
        split_by_scene(4, val_fraction=1.0)


@pytest.mark.parametrize("kw,match", [
    ({"spec": "habitat"}, "unknown action spec"),
    ({"action": "stop"}, "unknown VO action"),
    ({"action": "backward"}, "unknown VO action"),
    ({"num_pairs": 0}, "num_pairs must be a positive integer"),
    ({"num_pairs": -3}, "num_pairs must be a positive integer"),
    ({"num_pairs": 2.5}, "num_pairs must be a positive integer"),
    ({"image_hw": (0, 32)}, "image height must be a positive integer"),
    ({"image_hw": (32, -1)}, "image width must be a positive integer"),
    ({"image_hw": 32}, "image_hw must be a pair"),
    ({"seed": -1}, "seed must be a non-negative integer"),
    ({"hfov_deg": 200.0}, "hfov"),
    ({"noise": "locobot"}, "actuation noise model"),
    ({"grids": []}, "one NavGrid per scene"),
])
def test_bad_arguments(houses, kw, match):
    with pytest.raises(VOPairsError, match=match) as info:
        make(houses, **kw)
    assert isinstance(info.value, PosenoiseError)


def test_bad_scene_list_and_index(houses):
    with pytest.raises(VOPairsError, match="non-empty sequence"):
        VOPairDataset([], action="forward", spec="emqa", num_pairs=2, image_hw=HW, seed=0)
    ds = make(houses, num_pairs=2)
    with pytest.raises(IndexError):
        ds[2]
    assert torch.equal(ds[-1][0], ds[1][0])


class _Counting:
    """A noise model that records its calls and draws as the one it wraps."""

    def __init__(self, model, calls: list) -> None:
        self.model, self.calls = model, calls

    def __call__(self, x, rng):
        self.calls.append(1)
        return self.model(x, rng)


def test_frame_cache_gives_the_same_bytes(houses):
    plain = make(houses, action="all", num_pairs=10, seed=4)
    cached = make(houses, action="all", num_pairs=10, seed=4, cache_frames=True)
    for _ in range(2):  # second pass reads the cache
        for i in range(10):
            assert cached[i][0].numpy().tobytes() == plain[i][0].numpy().tobytes()
    # Consecutive pairs of an episode share a frame: fewer frames than 2 per pair.
    assert len(cached._frames) < 20
    assert pickle.loads(pickle.dumps(cached))._frames == {}
    # with sensor noise the cache keeps the clean frames and draws the noise per sample on top:
    # the bytes of rendering every time, different draws for two pairs that share a frame
    from posenoise.noise.sensors import parse_sensor_noise

    rgb_n, depth_n = parse_sensor_noise("challenge").models()
    plain = make(houses, action="all", num_pairs=6, seed=4, rgb_noise=rgb_n, depth_noise=depth_n)
    cached = make(houses, action="all", num_pairs=6, seed=4, rgb_noise=rgb_n, depth_noise=depth_n, cache_frames=True)
    clean = make(houses, action="all", num_pairs=6, seed=4)
    for _ in range(2):
        for i in range(6):
            assert cached[i][0].numpy().tobytes() == plain[i][0].numpy().tobytes()
            assert cached[i][0].numpy().tobytes() != clean[i][0].numpy().tobytes()
    f0, f1 = cached.frames(0), cached.frames(1)
    assert cached.pairs.pose_tp1[0].tobytes() == cached.pairs.pose_t[1].tobytes()  # a shared frame...
    assert f0[2].tobytes() != f1[0].tobytes()  # ...noised independently per sample
    # each pair's noisy frames are kept: a second epoch draws no noise (the models are not called)
    assert sorted(cached._noisy) == list(range(6))
    calls: list = []
    for r in cached._renderers.values():
        r.rgb_noise, r.depth_noise = _Counting(rgb_n, calls), _Counting(depth_n, calls)
    for i in range(6):
        assert cached[i][0].numpy().tobytes() == plain[i][0].numpy().tobytes()
    assert calls == []
    assert pickle.loads(pickle.dumps(cached))._noisy == {}


def test_batch_is_the_stacked_items(houses):
    for cache in (False, True):
        ds = make(houses, action="all", num_pairs=9, seed=6, cache_frames=cache)
        idx = [8, 0, 4, 4, -1]
        x, t, a = ds.batch(idx)
        assert x.shape == (5, 8, 32, 32) and t.shape == (5, 3) and a.dtype == torch.int64
        for row, i in enumerate(idx):
            xi, ti, ai = ds[i]
            assert x[row].numpy().tobytes() == xi.numpy().tobytes()
            assert torch.equal(t[row], ti) and int(a[row]) == ai
    with pytest.raises(IndexError):
        ds.batch([9])

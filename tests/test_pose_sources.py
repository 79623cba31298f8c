"""Pose sources (posenoise.robustness.pose_sources): parsing, the estimate/truth pairs, bad strings."""

from __future__ import annotations

import numpy as np
import pytest

from posenoise.datasets.houses import generate_house
from posenoise.datasets.navigation import build_navgrid
from posenoise.datasets.tours import generate_tour
from posenoise.noise.actuation import LoCoBotNoise
from posenoise.robustness.pose_sources import PoseSource, PoseSourceError, parse_pose_source, tour_poses


def test_parse_every_kind():
    assert parse_pose_source("gt") == PoseSource("gt")
    assert parse_pose_source("independent:ILQR:1.0") == PoseSource("independent", noise=LoCoBotNoise("LoCoBot", "ILQR", 1.0))
    assert parse_pose_source("dead_reckoning:LoCoBot-Lite/Proportional:0.5").noise == LoCoBotNoise(
        "LoCoBot-Lite", "Proportional", 0.5)
    assert parse_pose_source("vo:runs/vo/emqa") == PoseSource("vo", models_dir="runs/vo/emqa")
    assert str(parse_pose_source("perturb:ILQR")) == "perturb:LoCoBot/ILQR:1"  # the spec, normalised
    for text in ("gt", "independent:LoCoBot/ILQR:0.5", "vo:runs/vo@LoCoBot/ILQR:1",
                 "smoothed:ukf:vo:runs/vo@LoCoBot-Lite/Movebase:2"):
        assert str(parse_pose_source(text)) == text and parse_pose_source(str(parse_pose_source(text))) == \
            parse_pose_source(text)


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


def test_parse_driven_vo_and_smoothed():
    assert parse_pose_source("vo:runs/vo@ILQR:1.0") == PoseSource("vo", noise=LoCoBotNoise.parse("ILQR:1.0"),
                                                                   models_dir="runs/vo")
    s = parse_pose_source("smoothed:isam2:vo:runs/vo@LoCoBot-Lite/Proportional:0.5")
    assert (s.kind, s.method, s.models_dir, s.noise) == ("smoothed", "isam2", "runs/vo",
                                                        LoCoBotNoise("LoCoBot-Lite", "Proportional", 0.5))
    assert str(s) == "smoothed:isam2:vo:runs/vo@LoCoBot-Lite/Proportional:0.5"
    assert str(parse_pose_source("vo:a@b@ILQR")) == "vo:a@b@LoCoBot/ILQR:1"  # the last "@" splits


@pytest.mark.parametrize("text, match", [
    ("smoothed:kalman:vo:d@ILQR", "unknown smoother 'kalman'"),
    ("smoothed:gtsam:vo:d", "needs a driven VO base"),
    ("smoothed:gtsam:independent:ILQR", "needs a driven VO base"),
    ("vo:d@PID", "PID"),
    ("vo:@ILQR", "needs a models directory"),
])
def test_bad_smoothed_sources(text, match):
    with pytest.raises(PoseSourceError, match=match):
        parse_pose_source(text)


def _models(root, trained_on=None):
    import json

    import torch

    from posenoise.vo.checkpoints import save_model
    from posenoise.vo.model import VOModel

    torch.manual_seed(0)
    for a in ("forward", "left", "right"):
        save_model(VOModel((32, 32)), root / a / "model.pt", action=a, spec="emqa", trained_on=trained_on)
        (root / a / "results.json").write_text(json.dumps({"rows": [
            {"model": a, "file": "model.pt", "val_mae_x": 0.03, "val_mae_z": 0.04, "val_mae_yaw": 0.03}]}))
    return root


def _cropped_tour(steps):
    """A tour of house 2 cut to its first ``steps`` steps, its grid, and a renderer cache of its scene."""
    from posenoise.datasets.render import Camera, Renderer

    scene = generate_house(2, num_rooms=3)
    grid = build_navgrid(scene)
    tour = generate_tour(scene, grid, spec="emqa", seed=0)
    tour = type(tour)(tour.tour_id, tour.scene_id, tour.spec, tour.actions[:steps], tour.poses[:steps + 1],
                      tour.collisions[:steps], tour.metadata)
    renderers = {}

    def renderer_for(hw):
        return renderers.setdefault(hw, Renderer(scene, Camera(hw[1], hw[0], 90.0)))
    return tour, grid, renderer_for


def test_driven_vo_and_smoothed_share_the_truth(tmp_path):
    _models(tmp_path)
    tour, grid, renderer_for = _cropped_tour(30)

    noise = "ILQR:1.0"
    dr = tour_poses(f"dead_reckoning:{noise}", tour, grid, np.random.default_rng(4))
    vo = tour_poses(f"vo:{tmp_path}@{noise}", tour, grid, np.random.default_rng(4), renderer_for=renderer_for)
    np.testing.assert_array_equal(vo.truth, dr.truth)
    assert np.abs(vo.truth - tour.poses).max() > 0.01
    for method in ("gtsam", "ekf"):
        sm = tour_poses(f"smoothed:{method}:vo:{tmp_path}@{noise}", tour, grid, np.random.default_rng(4),
                        renderer_for=renderer_for)
        np.testing.assert_array_equal(sm.truth, dr.truth)
        assert sm.covariances.shape == (31, 3, 3) and np.all(np.linalg.eigvalsh(sm.covariances[1:]) > 0)
        assert not np.allclose(sm.estimate, vo.estimate) and not np.allclose(sm.estimate, dr.estimate)
    plain = tour_poses(f"vo:{tmp_path}", tour, grid, np.random.default_rng(4), renderer_for=renderer_for)
    np.testing.assert_array_equal(plain.truth, tour.poses)


def test_sensor_noise_added_to_clean_frames_gives_the_noisy_renderers_bytes():
    """``add_sensor_noise`` on clean frames draws exactly what a renderer with the same noise models draws
    frame by frame from the same generator (RGB then depth per frame): the two paths give equal bytes."""
    from posenoise.datasets.render import Camera, Renderer
    from posenoise.noise.sensors import parse_sensor_noise
    from posenoise.vo.predict import add_sensor_noise

    scene = generate_house(2, num_rooms=3)
    tour = generate_tour(scene, build_navgrid(scene), spec="emqa", seed=0)
    poses = tour.poses[:6]
    text = "gaussian:0.1,redwood:1"
    rgb_noise, depth_noise = parse_sensor_noise(text).models()
    noisy = Renderer(scene, Camera(32, 24, 90.0), rgb_noise=rgb_noise, depth_noise=depth_noise)
    clean = Renderer(scene, Camera(32, 24, 90.0))
    rng = np.random.default_rng(7)
    want = [noisy.render(p, rng=rng) for p in poses]
    frames = [clean.render(p) for p in poses]
    rgb, depth = np.stack([f.rgb for f in frames]), np.stack([f.depth for f in frames])
    got_rgb, got_depth = add_sensor_noise(rgb, depth, text, np.random.default_rng(7))
    np.testing.assert_array_equal(got_rgb, np.stack([w.rgb for w in want]))
    np.testing.assert_array_equal(got_depth, np.stack([w.depth for w in want]))
    assert not np.array_equal(got_rgb, rgb) and not np.array_equal(got_depth, depth)
    assert add_sensor_noise(rgb, depth, None, np.random.default_rng(7))[0] is rgb  # None: the frames unchanged


def test_vo_sources_see_the_sensor_noise_their_models_were_trained_with(tmp_path):
    """A ``vo`` source's frames carry the sensor noise its files record (the same weights recorded as
    trained clean predict other deltas); ``vo_sensor_noise=None`` gives clean frames, the clean set's
    numbers; the drive (the truth) never changes; the same generator gives the same frames; a bad name
    or noisy frames without a generator fail naming the problem."""
    from posenoise.noise.sensors import SensorNoiseError
    from posenoise.robustness.pose_sources import driven_vo
    from posenoise.vo.predict import load_vo_set

    clean_dir = _models(tmp_path / "clean")
    noisy_dir = _models(tmp_path / "noisy", trained_on={"sensor_noise": "gaussian:0.1,redwood:1"})
    tour, grid, renderer_for = _cropped_tour(20)

    def poses(models, **kw):
        return tour_poses(f"vo:{models}@ILQR:1.0", tour, grid, np.random.default_rng(3), renderer_for=renderer_for, **kw)

    clean, noisy, again = poses(clean_dir), poses(noisy_dir), poses(noisy_dir)
    noisy_as_clean = poses(noisy_dir, vo_sensor_noise=None)
    np.testing.assert_array_equal(clean.truth, noisy.truth)
    np.testing.assert_array_equal(noisy.estimate, again.estimate)
    np.testing.assert_array_equal(noisy_as_clean.estimate, clean.estimate)
    assert np.abs(noisy.estimate - clean.estimate).max() > 1e-6
    vo = load_vo_set(noisy_dir)
    with pytest.raises(PoseSourceError, match="sensor_rng"):
        driven_vo(vo, tour, grid, noise=None, rng=None, renderer_for=renderer_for, sensor_noise="trained")
    with pytest.raises(SensorNoiseError, match="bogus"):
        driven_vo(vo, tour, grid, noise=None, rng=None, renderer_for=renderer_for, sensor_noise="bogus",
                  sensor_rng=np.random.default_rng(0))


def test_vo_sources_with_tta_predict_as_a_tta_set_does(tmp_path):
    """``tour_poses(vo_tta=True)``: the source's set predicts with test-time augmentation, exactly as the
    same set loaded with ``tta=True`` and given as ``vo_set``; other poses than without it, the same truth."""
    import dataclasses

    from posenoise.vo.predict import load_vo_set

    _models(tmp_path)
    tour, grid, renderer_for = _cropped_tour(20)

    def poses(**kw):
        return tour_poses(f"vo:{tmp_path}@ILQR:1.0", tour, grid, np.random.default_rng(3), renderer_for=renderer_for,
                          **kw)

    plain, tta = poses(), poses(vo_tta=True)
    given = poses(vo_set=dataclasses.replace(load_vo_set(tmp_path), tta=True))
    np.testing.assert_array_equal(tta.estimate, given.estimate)
    np.testing.assert_array_equal(tta.truth, plain.truth)
    assert np.abs(tta.estimate - plain.estimate).max() > 1e-6
    np.testing.assert_array_equal(poses().estimate, plain.estimate)  # the cache hands the plain set back plain


def test_refined_vo_corrects_a_biased_prior_on_the_cameras_frames(tmp_path):
    """``refined_vo`` runs Open3D's odometry on the camera's frames from the given prior: a prior 2 cm
    sideways and 1 deg off on every moving step comes out much closer to the true steps on clean frames
    (most steps kept); with Redwood noise the odometry reads the depth through Redwood's correction, drawn
    from the generator after the VO's own frames; a bad prior and noise without a generator fail."""
    from posenoise.geometry import deltas
    from posenoise.noise.sensors import parse_sensor_noise
    from posenoise.robustness.pose_sources import refined_vo
    from posenoise.vo.predict import add_sensor_noise, load_vo_set, refined_deltas

    tour, grid, renderer_for = _cropped_tour(40)
    vo = load_vo_set(_models(tmp_path / "clean"))
    true = deltas(tour.poses)
    moving = np.isin(tour.actions, list(vo.models))
    prior = true + np.where(moving[:, None], [0.02, 0.0, np.radians(1.0)], 0.0)
    res = refined_vo(vo, tour, tour.poses, prior, renderer_for=renderer_for, camera_hw=(64, 64))
    err_prior = np.abs(prior - true)[moving]
    err = np.abs(res.deltas - true)[moving]
    assert res.success[moving].mean() > 0.8 and not res.success[~moving].any()
    assert err[:, 0].mean() < 0.5 * err_prior[:, 0].mean() and err[:, 2].mean() < 0.5 * err_prior[:, 2].mean()
    np.testing.assert_array_equal(res.deltas[~moving], prior[~moving])  # stop steps keep the prior
    # Redwood frames: the depth the odometry reads is corrected; the noise continues the given generator
    text = "gaussian:0.1,redwood:1"
    noisy = load_vo_set(_models(tmp_path / "noisy", trained_on={"sensor_noise": text}))
    rng = np.random.default_rng(5)
    rng.random(3)  # as if the VO's own frames had drawn first
    got = refined_vo(noisy, tour, tour.poses, prior, renderer_for=renderer_for, camera_hw=(64, 64),
                     sensor_noise="trained", sensor_rng=rng)
    ref_rng = np.random.default_rng(5)
    ref_rng.random(3)
    obs = [renderer_for((64, 64)).render(p) for p in tour.poses]
    rgb, depth = add_sensor_noise(np.stack([o.rgb for o in obs]), np.stack([o.depth for o in obs]), text, ref_rng)
    cam = renderer_for((64, 64)).camera
    want = refined_deltas(noisy, rgb, depth, tour.actions, cam, prior=prior,
                          depth_correction=parse_sensor_noise(text).depth_correction())
    raw = refined_deltas(noisy, rgb, depth, tour.actions, cam, prior=prior)
    np.testing.assert_allclose(got.deltas, want.deltas, rtol=0, atol=1e-9)  # Open3D's sums: 1e-15 apart
    np.testing.assert_array_equal(got.success, want.success)
    assert np.abs(got.deltas - raw.deltas).max() > 1e-4
    with pytest.raises(PoseSourceError, match="sensor_rng"):
        refined_vo(noisy, tour, tour.poses, prior, renderer_for=renderer_for, camera_hw=(64, 64), sensor_noise="trained")
    with pytest.raises(PoseSourceError, match="prior deltas"):
        refined_vo(vo, tour, tour.poses, prior[:-1], renderer_for=renderer_for, camera_hw=(64, 64))

"""VO data set-ups and sensor noise: the challenge2020 set-up's fields, sensor noise through training,
the record a model file keeps of its camera, the evaluation's frame resampling for another camera,
and bad input (an unknown set-up or sensor-noise name: exit 2, one line)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from posenoise.cli import main
from posenoise.noise.sensors import SensorNoiseError, parse_sensor_noise
import torch

from posenoise.vo.checkpoints import load_model, save_model
from posenoise.vo.model import VOModel
from posenoise.vo.predict import load_vo_set, resample_frames
from posenoise.vo.setups import setup_overrides
from posenoise.vo.train import TrainSettings, VOTrainError, stage_datasets

TINY = ["--profile", "smoke", "--set", "vo.train_pairs_per_action=12", "--set", "vo.val_pairs_per_action=6",
        "--quiet"]


def test_challenge2020_fields():
    o = setup_overrides("challenge2020", image_height=64)
    assert o["image_hw"] == (64, 114)  # 341 x 192 at 64 rows
    assert (o["spec"], o["hfov_deg"], o["camera_height_m"], o["agent_radius_m"]) == ("pointnav", 70.0, 0.88, 0.18)
    assert o["actuation_noise"] == "LoCoBot/Proportional:0.5" and o["sensor_noise"] == "gaussian:0.1,redwood:1"
    assert o["house_stream"] != "vo_houses" and o["texture_seed"] != 0
    assert setup_overrides("emqa", image_height=64) == {}
    with pytest.raises(Exception, match="unknown VO set-up 'gibson'; expected one of emqa, challenge2020"):
        setup_overrides("gibson", image_height=64)


def test_sensor_noise_specs():
    assert str(parse_sensor_noise("challenge")) == "gaussian:0.1,redwood:1"
    assert str(parse_sensor_noise("redwood, gaussian")) == "gaussian:0.2,redwood:1"  # habitat's defaults
    assert parse_sensor_noise("none") is None and parse_sensor_noise(None) is None
    for bad, msg in (("gauss", "unknown sensor-noise model 'gauss'"), ("gaussian:x", "must be a number"),
                     ("gaussian,speckle", "more than one RGB"), ("redwood:-1", "finite number >= 0")):
        with pytest.raises(SensorNoiseError, match=msg):
            parse_sensor_noise(bad)
    # the settings keep the canonical text, so two spellings of one noise resume each other
    s = TrainSettings(stage="forward", sensor_noise="challenge", houses=2)
    assert s.sensor_noise == "gaussian:0.1,redwood:1"
    with pytest.raises(VOTrainError, match="camera_height_m must be a positive number"):
        TrainSettings(stage="forward", camera_height_m=0.0)


def test_training_pairs_carry_the_sensor_noise_and_the_camera():
    base = dict(stage="forward", image_hw=(32, 40), train_pairs=4, val_pairs=2, houses=2, seed=3)
    clean = stage_datasets(TrainSettings(**base), ["forward"])["train"]["forward"]
    noisy = stage_datasets(TrainSettings(**base, sensor_noise="challenge"), ["forward"])["train"]["forward"]
    assert noisy.cache_frames and noisy.rgb_noise is not None and noisy.depth_noise is not None
    assert np.array_equal(clean.pairs.delta, noisy.pairs.delta)  # the same pairs...
    xc, xn = clean.batch([0, 1])[0].numpy(), noisy.batch([0, 1])[0].numpy()
    rgb_diff = np.abs(xn[:, :3] - xc[:, :3])
    assert 0.04 < rgb_diff.mean() < 0.12  # ...with Gaussian noise of sd 0.1 (clipped at 0 and 1)
    low = stage_datasets(TrainSettings(**base, camera_height_m=0.88, hfov_deg=70.0), ["forward"])["train"]["forward"]
    assert low.camera_height_m == 0.88 and low.camera.hfov_deg == 70.0
    assert not np.array_equal(low.batch([0])[0].numpy(), clean.batch([0])[0].numpy())


def test_resample_frames():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (2, 16, 16, 3), dtype=np.uint8)
    depth = rng.choice([0.0, 1.5, 3.0], (2, 16, 16)).astype(np.float32)
    r, d = resample_frames(rgb, depth, (8, 14))
    assert r.shape == (2, 8, 14, 3) and r.dtype == np.uint8 and d.shape == (2, 8, 14)
    assert set(np.unique(d)) <= {0.0, 1.5, 3.0}  # nearest: no depth invented between surfaces
    same = resample_frames(rgb, depth, (16, 16))
    assert same[0] is rgb and same[1] is depth
    flat = np.full((1, 16, 16, 3), 77, np.uint8)
    assert np.all(resample_frames(flat, depth[:1], (8, 28))[0] == 77)


def test_cli_challenge2020_training_records_its_set_up(tmp_path, capsys):
    assert main(["vo", "train", "--action", "forward", "--setup", "challenge2020", *TINY,
                 "--out", str(tmp_path / "pre")]) == 0
    _, meta = load_model(tmp_path / "pre/forward/model.pt", action="forward")
    assert meta["spec"] == "pointnav" and meta["input_hw"] == [32, 57] and meta["actuation_noise"] == "LoCoBot/Proportional:0.5"
    t = meta["trained_on"]
    assert (t["hfov_deg"], t["camera_height_m"], t["agent_radius_m"]) == (70.0, 0.88, 0.18)
    assert t["sensor_noise"] == "gaussian:0.1,redwood:1" and t["house_stream"] == "vo_houses_challenge2020"
    capsys.readouterr()


def _model_set(root, hw, spec, trained_on=None):
    torch.manual_seed(0)
    for a in ("forward", "left", "right"):
        save_model(VOModel(hw, base_width=8), root / a / "model.pt", action=a, spec=spec, trained_on=trained_on)
    return root


def test_cli_a_model_of_another_camera_is_evaluated_on_resampled_frames(tmp_path, capsys):
    _model_set(tmp_path / "re", (32, 32), "emqa")
    pre = load_vo_set(_model_set(tmp_path / "pre", (32, 57), "pointnav", {"hfov_deg": 70.0, "camera_height_m": 0.88}))
    assert pre.hfov_deg == 70.0 and pre.camera_height_m == 0.88 and not pre.same_camera(90.0)
    assert load_vo_set(tmp_path / "re").same_camera(90.0)  # files without the record: the default camera
    assert main(["scenes", "make", "--count", "1", "--seed", "4", "--out", str(tmp_path / "scenes")]) == 0
    assert main(["tours", "make", "--scenes", str(tmp_path / "scenes"), "--short-count", "0",
                 "--out", str(tmp_path / "tours")]) == 0
    assert main(["vo", "eval", "--models", str(tmp_path / "re"), "--models-pretrained", str(tmp_path / "pre"),
                 "--tours", str(tmp_path / "tours"), "--max-steps", "12", "--no-open3d", "--quiet",
                 "--out", str(tmp_path / "ev")]) == 0
    rows = {r["method"]: r for r in json.loads((tmp_path / "ev/results.json").read_text())["rows"]}
    assert rows["Egomotion (re-trained)"]["frames"] == "rendered at 32x32 (W x H), 90 deg"
    assert rows["Egomotion (pre-trained)"]["frames"] == ("rendered at 57x57 (W x H), 90 deg, resized to the "
                                                         "models' 57x32 (70 deg camera)")
    capsys.readouterr()


@pytest.mark.parametrize("option, value, message", [
    ("--sensor-noise", "gauss:0.1", "unknown sensor-noise model 'gauss'"),
    ("--sensor-noise", "gaussian,speckle", "more than one RGB model"),
    ("--actuation-noise", "PID:1", "unknown controller"),
])
def test_cli_bad_noise_exits_2_with_one_line(tmp_path, capsys, option, value, message):
    assert main(["vo", "train", "--action", "forward", *TINY, option, value, "--out", str(tmp_path / "m")]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not (tmp_path / "m").exists()  # nothing written


def test_driven_vo_feeds_a_model_of_another_camera_the_resampled_frames(tmp_path):
    """Table 2's path (``reproduce``): a stand-in of another camera sees our 90 deg frames rendered square at
    its larger input side and resized to its input, the same deltas as doing those steps by hand."""
    from posenoise.datasets.houses import generate_house
    from posenoise.datasets.navigation import build_navgrid
    from posenoise.datasets.render import Camera, Renderer, renderer_cache
    from posenoise.datasets.tour_sets import crop_tour
    from posenoise.datasets.tours import generate_tour
    from posenoise.robustness.pose_sources import driven_vo
    from posenoise.vo.predict import predict_deltas

    pre = load_vo_set(_model_set(tmp_path / "pre", (32, 57), "pointnav", {"hfov_deg": 70.0, "camera_height_m": 0.88}))
    assert pre.render_hw(90.0) == (57, 57) and load_vo_set(_model_set(tmp_path / "re", (32, 32), "emqa")).render_hw(90.0) == (32, 32)
    scene = generate_house(np.random.SeedSequence(3), scene_id="h")
    grid = build_navgrid(scene)
    tour = crop_tour(generate_tour(scene, grid, spec="emqa", seed=0), 6)
    truth, got, _ = driven_vo(pre, tour, grid, noise=None, rng=None, renderer_for=renderer_cache(scene, 90.0))
    r = Renderer(scene, Camera(57, 57, 90.0))
    obs = [r.render(p) for p in truth]
    rgb, depth = resample_frames(np.stack([o.rgb for o in obs]), np.stack([o.depth for o in obs]), (32, 57))
    assert rgb.shape == (len(truth), 32, 57, 3)
    np.testing.assert_array_equal(got, predict_deltas(pre, rgb, depth, tour.actions))


def test_challenge2020_trains_on_its_own_houses_without_sliding(monkeypatch):
    """The stand-in's houses are not the emqa set-up's (another seed stream, another texture seed),
    and its pair episodes never slide along walls (the Challenge 2020 task's rule)."""
    import posenoise.datasets.vo_pairs as vp
    from posenoise.vo.train import training_scenes

    tiny = dict(stage="forward", train_pairs=2, val_pairs=2, houses=2, seed=0)
    emqa = TrainSettings(**tiny, image_hw=(32, 32))
    ch = TrainSettings(**tiny, **setup_overrides("challenge2020", image_height=32))
    ours = [s for part in training_scenes(emqa) for s in part]
    theirs = [s for part in training_scenes(ch) for s in part]
    for a in ours:
        for b in theirs:
            assert a.vertices.shape != b.vertices.shape or not np.array_equal(a.vertices, b.vertices)
    seen = []
    real = vp.generate_pairs

    def spy(*args, **kwargs):
        seen.append(kwargs.get("allow_sliding"))
        return real(*args, **kwargs)

    monkeypatch.setattr(vp, "generate_pairs", spy)
    stage_datasets(ch, ["forward"])
    assert seen and all(s is False for s in seen)

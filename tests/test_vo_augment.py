"""Flip and swap augmentation in training, and test-time augmentation (TTA) in prediction: a mirrored
pair has exactly the mirrored target; which pairs each `augment` setting trains on; TTA is exactly
mirror-equivariant, leaves an already equivariant model unchanged and predicts no sideways motion for
a left-right symmetric pair; unknown augmentations are one-line errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

import posenoise.vo.train as vo_train
from posenoise.cli import main
from posenoise.config import ConfigError, load_config
from posenoise.vo.losses import mirror_frames, mirror_pairs, mirror_targets
from posenoise.vo.model import VOModel, VOOutput
from posenoise.vo.predict import tta_delta
from posenoise.vo.train import TrainSettings, VOTrainError, parse_augment, train_stage

FWD, LEFT, RIGHT = 1, 2, 3


def test_mirrored_pair_has_exactly_the_mirrored_target():
    g = torch.Generator().manual_seed(0)
    x = torch.rand(4, 8, 6, 10, generator=g)
    t = torch.randn(4, 3, generator=g, dtype=torch.float32)
    a = torch.tensor([FWD, LEFT, RIGHT, LEFT])
    xm, tm, am = mirror_pairs(x, t, a)
    assert torch.equal(xm, x.flip(3)) and torch.equal(xm[..., 0], x[..., -1])
    assert torch.equal(tm[:, 0], -t[:, 0]) and torch.equal(tm[:, 1], t[:, 1]) and torch.equal(tm[:, 2], -t[:, 2])
    assert am.tolist() == [FWD, RIGHT, LEFT, RIGHT]


def test_parse_augment():
    assert parse_augment("flip,swap") == "swap,flip" and parse_augment(" none ") == "none" and parse_augment("") == "none"
    with pytest.raises(VOTrainError, match="unknown augmentation 'rotate'; expected .* swap, flip, or none"):
        parse_augment("swap,rotate")
    with pytest.raises(ConfigError, match="vo.augment: unknown augmentation 'mirror'"):
        load_config("smoke", overrides=["vo.augment=mirror"])


@pytest.mark.parametrize("augment, factor", [("none", 1), ("swap", 2), ("flip", 2), ("swap,flip", 2)])
def test_turn_stage_trains_on_what_augment_says(tmp_path, monkeypatch, augment, factor):
    seen = []
    real = vo_train._loss

    def spy(model, x, target, **kw):
        seen.append(target.detach().clone())
        return real(model, x, target, **kw)

    monkeypatch.setattr(vo_train, "_loss", spy)
    s = TrainSettings(stage="left", image_hw=(32, 32), train_pairs=10, val_pairs=4, epochs=1, batch_size=8,
                      houses=2, seed=2, augment=augment, calibrate=False)
    train_stage(s, tmp_path, progress=False)
    t = torch.cat(seen)
    assert t.shape[0] == factor * 10
    assert bool(torch.all(t[:, 2] > 0))  # every sample is a left turn: own pairs, swapped or mirrored right turns


def _models(seed=0):
    torch.manual_seed(seed)
    return {a: VOModel((32, 32), base_width=8).eval() for a in (FWD, LEFT, RIGHT)}


def test_tta_is_exactly_mirror_equivariant():
    models = _models()
    x = torch.rand(3, 8, 32, 32, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        for a, am in ((FWD, FWD), (LEFT, RIGHT), (RIGHT, LEFT)):
            direct = tta_delta(models, x, a)
            mirrored = tta_delta(models, mirror_frames(x), am)
            assert torch.allclose(mirrored, mirror_targets(direct), atol=1e-6)
            assert not torch.allclose(direct, models[a](x).delta, atol=1e-4)  # it does change a raw model


class _Equivariant(nn.Module):
    """A model made mirror-equivariant by construction: the mean of f(x) and M f(M x)."""

    def __init__(self, f):
        super().__init__()
        self.f = f

    def forward(self, x):
        return VOOutput((self.f(x).delta + mirror_targets(self.f(mirror_frames(x)).delta)) / 2, None)


def test_tta_changes_nothing_on_an_equivariant_model_and_a_symmetric_pair():
    f = _Equivariant(_models()[FWD])
    x = torch.rand(2, 8, 32, 16, generator=torch.Generator().manual_seed(2))
    x = torch.cat([x, x.flip(3)], dim=3)  # left-right symmetric frames: x equals its mirror
    assert torch.equal(mirror_frames(x), x)
    with torch.no_grad():
        assert torch.allclose(tta_delta({FWD: f}, x, FWD), f(x).delta, atol=1e-7)
        raw = _models()[FWD]
        d = tta_delta({FWD: raw}, x, FWD)
        assert torch.all(d[:, [0, 2]] == 0) and torch.equal(d[:, 1], raw(x).delta[:, 1])


class _Turn(nn.Module):
    """A pure-rotation turn model, yaw = sign * w . (the input, mirrored for the right turn): a left
    model and its mirror image, the right model, so the pair is consistent under M and S by design."""

    def __init__(self, w, sign):
        super().__init__()
        self.w, self.sign = w, sign

    def forward(self, x):
        v = ((mirror_frames(x) if self.sign < 0 else x) * self.w).sum(dim=(1, 2, 3))
        return VOOutput(torch.stack([torch.zeros_like(v), torch.zeros_like(v), self.sign * v], dim=1), None)


def test_tta_changes_nothing_on_a_consistent_turn_set_and_a_symmetric_pair():
    """The turn branch's four views (own, mirrored, swapped, swapped and mirrored) on a pair whose
    second frame is the mirror of its first (so swapping then mirroring gives the pair back) and a
    left / right set consistent under mirroring and swapping: every view predicts the same turn."""
    g = torch.Generator().manual_seed(3)
    w = torch.rand(1, 8, 16, 16, generator=g) * 1e-4  # turns of about 0.03 rad (yaw wraps at pi)
    models = {FWD: _models()[FWD], LEFT: _Turn(w, 1.0), RIGHT: _Turn(w, -1.0)}
    a = torch.rand(2, 4, 16, 16, generator=g)
    x = torch.cat([a, a.flip(3)], dim=1)  # [frame, mirror(frame)]
    from posenoise.vo.losses import swap_frames

    assert torch.equal(mirror_frames(swap_frames(x)), x)
    with torch.no_grad():
        for turn in (LEFT, RIGHT):
            plain = models[turn](x).delta
            assert torch.equal(tta_delta(models, x, turn), plain)
            assert torch.equal(tta_delta(models, x, turn, mirror=False), plain)  # the swap alone, likewise
        assert torch.all(models[LEFT](x).delta[:, 2] != 0)
        # a set that is not consistent under the swap is changed: the right model predicts half the turn
        models[RIGHT] = _Turn(w / 2, -1.0)
        assert not torch.allclose(tta_delta(models, x, LEFT), models[LEFT](x).delta)
        swap_only = tta_delta(models, x, LEFT, mirror=False)  # the mean of the turn and its half-sized swap
        assert torch.allclose(swap_only[:, 2], 0.75 * models[LEFT](x).delta[:, 2], rtol=1e-5)


def test_swap_only_tta_leaves_forward_steps_and_averages_a_turn_with_its_swap():
    models = _models()
    x = torch.rand(3, 8, 32, 32, generator=torch.Generator().manual_seed(4))
    from posenoise.vo.losses import swap_frames, swap_targets

    with torch.no_grad():
        assert torch.equal(tta_delta(models, x, FWD, mirror=False), models[FWD](x).delta)
        want = (models[LEFT](x).delta + swap_targets(models[RIGHT](swap_frames(x)).delta)) / 2
        assert torch.equal(tta_delta(models, x, LEFT, mirror=False), want)


@pytest.mark.parametrize("option, message", [
    (["--augment", "swap,rotate"], "unknown augmentation 'rotate'"),
    (["--set", "vo.image_width=16"], "(32, 16) is too small for the ResNet-18 backbone"),  # an input it cannot take
])
def test_cli_bad_augmentation_or_input_size_exits_2_with_one_line(tmp_path, capsys, option, message):
    assert main(["vo", "train", "--action", "left", "--profile", "smoke", *option, "--quiet",
                 "--out", str(tmp_path / "m")]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not (tmp_path / "m").exists()


# --------------------------------------------------------------------------------------------
# The action-embedding ("unified") model: trains, resumes exactly, loads and evaluates like the others
# --------------------------------------------------------------------------------------------

class _Crash(Exception):
    pass


def _weights(path):
    from posenoise.vo.checkpoints import MODEL_FORMAT, load_archive

    return load_archive(path, fmt=MODEL_FORMAT, version=1, what="model")["state_dict"]


def test_unified_model_resumes_exactly_and_loads_as_a_vo_set(tmp_path):
    from posenoise.vo.predict import load_vo_set, predict_deltas

    s = TrainSettings(stage="unified", image_hw=(32, 32), train_pairs=8, val_pairs=4, epochs=2, batch_size=8,
                      houses=2, seed=1, augment="swap,flip")
    cache: dict = {}  # the three runs share their pair datasets (as the stages of one train_all do)
    full = train_stage(s, tmp_path / "a", progress=False, data_cache=cache)
    assert set(full.val_mae) == {"forward", "left", "right"}
    assert {p.name for p in full.models.values()} == {"model.pt"}

    def crash(epoch, step):
        if epoch == 1 and step == 1:
            raise _Crash

    with pytest.raises(_Crash):
        train_stage(s, tmp_path / "b", progress=False, on_step=crash, data_cache=cache)
    resumed = train_stage(s, tmp_path / "b", resume=True, progress=False, data_cache=cache)
    wa, wb = _weights(tmp_path / "a/unified/model.pt"), _weights(tmp_path / "b/unified/model.pt")
    assert "action_embed.weight" in wa and wa.keys() == wb.keys()
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    # calibration shifted each action's own offset: three different shifts, one per action
    import json

    res = {r["model"]: r for r in json.loads((tmp_path / "b/unified/results.json").read_text())["rows"]}
    shifts = [tuple(res[a]["calibration_offset"]) for a in ("forward", "left", "right")]
    assert len(set(shifts)) == 3 and all(r["file"] == "model.pt" for r in res.values())
    vo = load_vo_set(tmp_path / "b")
    assert sorted(vo.models) == [FWD, LEFT, RIGHT] and vo.input_hw == (32, 32)
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (4, 32, 32, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 5, (4, 32, 32)).astype(np.float32)
    d = predict_deltas(vo, rgb, depth, np.array([1, 2, 3]))
    # each step is the shared network with its action as the input
    assert d[0, 1] < -0.05 and d[1, 2] > 0.05 and d[2, 2] < -0.05


def test_cli_unified_train_and_eval(tmp_path, capsys):
    import json

    common = ["--profile", "smoke", "--set", "vo.train_pairs_per_action=8", "--set", "vo.val_pairs_per_action=4",
              "--quiet"]
    assert main(["vo", "train", "--action", "unified", *common, "--out", str(tmp_path / "uni")]) == 0
    assert main(["scenes", "make", "--count", "1", "--seed", "4", "--out", str(tmp_path / "scenes")]) == 0
    assert main(["tours", "make", "--scenes", str(tmp_path / "scenes"), "--short-count", "0",
                 "--out", str(tmp_path / "tours")]) == 0
    assert main(["vo", "eval", "--models", str(tmp_path / "uni"), "--tours", str(tmp_path / "tours"), "--max-steps",
                 "90", "--no-open3d", "--tta", "--quiet", "--out", str(tmp_path / "ev")]) == 0
    rows = {r["method"]: r for r in json.loads((tmp_path / "ev/results.json").read_text())["rows"]}
    assert list(rows) == ["Egomotion (re-trained)", "Egomotion (re-trained) + TTA", "Dead reckoning", "Zero motion"]
    for r in rows.values():
        assert np.isfinite(r["ate_m"]) and r["left_steps"] >= 40 and r["forward_steps"] > 0
    assert rows["Egomotion (re-trained)"]["ate_m"] != rows["Egomotion (re-trained) + TTA"]["ate_m"]
    capsys.readouterr()


def test_every_stage_trains_its_hidden_head_layer_at_a_tenth_of_lr():
    """Adam's groups: the hidden head layer at ``lr * HIDDEN_LR_SCALE`` by default in every stage (at the
    full lr its ReLU units died: the unified model on the VO-table profile, a per-action right model in
    the VO study), every other parameter at ``lr``; ``hidden_lr_scale=1`` is PointNav-VO's single group."""
    from posenoise.vo.model import VOModel
    from posenoise.vo.train import HIDDEN_LR_SCALE, _param_groups

    gen = torch.Generator().manual_seed(0)
    assert HIDDEN_LR_SCALE == 0.1
    for stage, model in (("unified", VOModel((32, 32), action_embedding=16, generator=gen)),
                         ("forward", VOModel((32, 32), generator=gen))):
        s = TrainSettings(stage=stage, image_hw=(32, 32), lr=2e-4)
        opt = torch.optim.Adam(_param_groups(s, {stage: model}), lr=s.lr)
        rest, hidden = opt.param_groups
        assert [p is q for p, q in zip(hidden["params"], model.head[2].parameters())] == [True, True]
        assert hidden["lr"] == pytest.approx(2e-5) and rest["lr"] == 2e-4
        assert len(rest["params"]) + 2 == len(list(model.parameters()))
        assert s.to_dict()["hidden_lr_scale"] == 0.1  # always stored: runs from before it no longer match
    fwd = VOModel((32, 32), generator=gen)
    one = TrainSettings(stage="forward", image_hw=(32, 32), hidden_lr_scale=1)
    groups = _param_groups(one, {"forward": fwd})
    assert len(groups) == 1 and len(groups[0]["params"]) == len(list(fwd.parameters()))
    slow = TrainSettings(stage="left", image_hw=(32, 32), lr=2e-4, hidden_lr_scale=0.25)
    rest, hidden = _param_groups(slow, {"left": fwd})
    assert hidden["lr"] == pytest.approx(5e-5) and len(hidden["params"]) == 2
    assert slow.to_dict()["hidden_lr_scale"] == 0.25 and isinstance(one.hidden_lr_scale, float)
    for bad in (0, -1.0, float("nan"), True, None):
        with pytest.raises(VOTrainError, match="hidden_lr_scale must be a positive number"):
            TrainSettings(stage="forward", hidden_lr_scale=bad)


def test_config_hidden_lr_scale_reaches_the_settings():
    from posenoise.vo.train import settings_from_config

    assert settings_from_config(load_config("smoke"), "forward").hidden_lr_scale == 0.1
    cfg = load_config("smoke", overrides=["vo.hidden_lr_scale=0.5"])
    assert settings_from_config(cfg, "left").hidden_lr_scale == 0.5
    for bad in ("-1", "0"):
        with pytest.raises(ConfigError, match="vo.hidden_lr_scale must be > 0"):
            load_config("smoke", overrides=[f"vo.hidden_lr_scale={bad}"])


def test_swap_only_tta_is_a_mode_of_the_set_the_config_and_the_calibration_file(tmp_path):
    """``tta="swap"``: a set predicting with the swapped turn alone (``tta_delta(mirror=False)``), its
    own smoother calibration file; the config's ``vo.tta_mirror=false`` selects it; an unknown mode
    is refused naming itself."""
    from posenoise.noise.actuation import LoCoBotNoise
    from posenoise.robustness.smoothing import joint_noise_path
    from posenoise.vo.checkpoints import save_model
    from posenoise.vo.model import VOError
    from posenoise.vo.predict import load_vo_set, predict_deltas

    torch.manual_seed(0)
    for a in ("forward", "left", "right"):
        save_model(VOModel((32, 32), base_width=8), tmp_path / a / "model.pt", action=a, spec="emqa")
    plain, full, swap = (load_vo_set(tmp_path, tta=t) for t in (False, True, "swap"))
    assert [(s.tta, s.tta_mirror, s.tta_mode) for s in (plain, full, swap)] == [(False, True, False), (True, True, True),
                                                                               (True, False, "swap")]
    assert swap.describe()["tta_mirror"] is False and "tta_mirror" not in full.describe()
    rng = np.random.default_rng(0)
    rgb, depth = rng.integers(0, 256, (7, 32, 32, 3), dtype=np.uint8), rng.uniform(0.5, 4.0, (7, 32, 32)).astype(np.float32)
    actions = np.array([1, 2, 3, 2, 3, 1])
    got = {s.tta_mode: predict_deltas(s, rgb, depth, actions) for s in (plain, full, swap)}
    from posenoise.vo.model import make_input

    x = make_input(rgb[:-1], depth[:-1], rgb[1:], depth[1:])
    with torch.no_grad():
        want = torch.stack([tta_delta(swap.models, x[i:i + 1], int(a), mirror=False)[0]
                            for i, a in enumerate(actions)]).double().numpy()
    np.testing.assert_allclose(got["swap"], want, rtol=1e-6, atol=1e-7)
    assert np.array_equal(got["swap"][actions == 1], got[False][actions == 1])  # a forward step is not swapped
    assert not np.allclose(got["swap"][actions != 1], got[True][actions != 1])  # the mirror half is gone
    noise = LoCoBotNoise.parse("ILQR:1")
    names = {joint_noise_path(tmp_path, noise, tta=t).name for t in (False, True, "swap")}
    assert names == {"LoCoBot-ILQR_1.json", "LoCoBot-ILQR_1+tta.json", "LoCoBot-ILQR_1+tta-swap.json"}
    cfg = load_config("smoke", overrides=["vo.tta_mirror=false"])
    assert cfg.vo.tta_mode == "swap" and load_config("smoke").vo.tta_mode is True
    with pytest.raises(VOError, match="unknown test-time augmentation 'both'"):
        load_vo_set(tmp_path, tta="both")


def test_auto_tta_mirrors_only_for_sets_trained_without_depth_noise(tmp_path):
    """``tta="auto"`` (``vo.tta_mirror=auto``): the swap alone for a set trained with a depth-noise model
    (Redwood's distortion depends on the pixel, so its mirror image is not an observation the models
    saw), mirror + swap for one trained on clean depth or with RGB noise alone; its smoother calibration
    file is the resolved mode's; the config refuses another value, naming the key."""
    from posenoise.config import ConfigError
    from posenoise.noise.actuation import LoCoBotNoise
    from posenoise.robustness.pose_sources import _cached_vo_set as cached
    from posenoise.robustness.smoothing import joint_noise_path
    from posenoise.vo.checkpoints import save_model
    from posenoise.vo.predict import load_vo_set, mirror_is_biased, tta_flags

    torch.manual_seed(0)
    kinds = {"clean": None, "rgb": "gaussian:0.1", "challenge": "gaussian:0.1,redwood:1"}
    for name, noise in kinds.items():
        for a in ("forward", "left", "right"):
            save_model(VOModel((32, 32), base_width=8), tmp_path / name / a / "model.pt", action=a, spec="emqa",
                       trained_on={"sensor_noise": noise})
    modes = {name: load_vo_set(tmp_path / name, tta="auto").tta_mode for name in kinds}
    assert modes == {"clean": True, "rgb": True, "challenge": "swap"}
    assert mirror_is_biased({"sensor_noise": "redwood"}) and not mirror_is_biased({})
    assert tta_flags("auto", {"sensor_noise": "challenge"}) == (True, False) and tta_flags("auto") == (True, True)
    assert cached(str(tmp_path / "challenge"), tta="auto").tta_mode == "swap"
    assert cached(str(tmp_path / "clean"), tta="auto").tta_mode is True
    noise = LoCoBotNoise.parse("ILQR:1")
    assert joint_noise_path(tmp_path, noise, tta=modes["challenge"]).name == "LoCoBot-ILQR_1+tta-swap.json"
    cfg = load_config("smoke", overrides=["vo.tta_mirror=auto"])
    assert cfg.vo.tta_mode == "auto" and load_config("smoke", overrides=["vo.tta_mirror=auto", "vo.tta=false"]).vo.tta_mode is False
    for bad in ("maybe", "1"):
        with pytest.raises(ConfigError, match="vo.tta_mirror"):
            load_config("smoke", overrides=[f"vo.tta_mirror={bad}"])

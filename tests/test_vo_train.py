"""VO training: checkpoints round-trip, --resume after a crash is exact, a tiny model overfits,
bad checkpoints and stage misuse are clear errors naming the file."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import torch

from posenoise.cli import main
from posenoise.datasets.houses import generate_house
from posenoise.datasets.navigation import build_navgrid
from posenoise.datasets.vo_pairs import VOPairDataset
from posenoise.runs import RunError
from posenoise.vo.checkpoints import VOCheckpointError, load_archive, load_model, save_model, MODEL_FORMAT
from posenoise.vo.losses import regression_loss
from posenoise.vo.model import VOModel
from posenoise.vo.predict import load_vo_set
from posenoise.vo.train import (LOG_HEADER, TrainSettings, VOTrainError, calibrate_output_bias,
                                 train_stage)

TINY = dict(spec="emqa", image_hw=(32, 32), train_pairs=12, val_pairs=6, epochs=2, batch_size=8, houses=2, seed=1)


def tiny(stage: str, **kw) -> TrainSettings:
    args = dict(TINY)
    args.update(kw)
    return TrainSettings(stage=stage, **args)


def weights(path) -> dict[str, torch.Tensor]:
    return load_archive(path, fmt=MODEL_FORMAT, version=1, what="model")["state_dict"]


class Crash(Exception):
    pass


def test_resume_after_a_crash_gives_the_same_weights(tmp_path):
    s = tiny("left", epochs=3)
    full = train_stage(s, tmp_path / "a", progress=False)

    def crash(epoch, step):
        if epoch == 1 and step == 1:  # in the middle of the second epoch, after one checkpoint
            raise Crash

    with pytest.raises(Crash):
        train_stage(s, tmp_path / "b", progress=False, on_step=crash)
    assert (tmp_path / "b/left/train_state.pt").is_file() and not (tmp_path / "b/left/model.pt").exists()
    with pytest.raises(RunError, match="pass `resume` to continue"):  # a plain re-run does not overwrite it
        train_stage(s, tmp_path / "b", progress=False)
    resumed = train_stage(s, tmp_path / "b", resume=True, progress=False)
    wa, wb = weights(full.models["left"]), weights(resumed.models["left"])
    assert wa.keys() == wb.keys()
    for k in wa:
        assert torch.equal(wa[k], wb[k]), k
    def same(a, b):  # history rows equal, nan == nan, the timing apart
        return a.keys() == b.keys() and all(k == "seconds" or a[k] == b[k] or (a[k] != a[k] and b[k] != b[k]) for k in a)

    assert len(full.history) == len(resumed.history) == 4
    assert all(same(a, b) for a, b in zip(full.history, resumed.history))
    # the log has one row per epoch, then the val MAE after the output-bias calibration
    with open(tmp_path / "b/left/log.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [(int(r["epoch"]), r["model"]) for r in rows] == [(1, "left"), (2, "left"), (3, "left"),
                                                              (3, "left+calibrated")]
    assert tuple(rows[0]) == LOG_HEADER
    with pytest.raises(VOTrainError, match="finished run"):
        train_stage(s, tmp_path / "b", resume=True, progress=False)


def test_resume_refuses_other_settings(tmp_path):
    s = tiny("forward", epochs=2)

    def crash(epoch, step):
        if epoch == 1:
            raise Crash

    with pytest.raises(Crash):
        train_stage(s, tmp_path, progress=False, on_step=crash)
    with pytest.raises(VOTrainError, match="lr differ"):
        train_stage(tiny("forward", epochs=2, lr=1e-3), tmp_path, resume=True, progress=False)
    with pytest.raises(VOTrainError, match="nothing to resume"):
        train_stage(s, tmp_path / "elsewhere", resume=True, progress=False)


def test_all_stages_and_the_vo_set(tmp_path):
    for stage in ("forward", "left", "right"):
        r = train_stage(tiny(stage, epochs=1), tmp_path, progress=False)
        assert set(r.val_mae) == {stage} and all(np.isfinite(r.val_mae[stage]))
    joint = train_stage(tiny("joint", epochs=1), tmp_path, progress=False)
    assert set(joint.models) == {"left", "right"}
    # the joint stage starts from the left/right models and changes them
    assert not torch.equal(weights(tmp_path / "left/model.pt")["head.5.weight"],
                           weights(tmp_path / "joint/left.pt")["head.5.weight"])
    vo = load_vo_set(tmp_path)
    assert vo.files["left"].name == "left.pt" and vo.input_hw == (32, 32) and vo.spec == "emqa"
    assert sorted(vo.models) == [1, 2, 3]


def test_joint_needs_left_and_right(tmp_path):
    with pytest.raises(VOTrainError, match="left/model.pt is missing"):
        train_stage(tiny("joint"), tmp_path, progress=False)


def test_checkpoint_round_trip_keeps_shape_and_normalizer(tmp_path):
    torch.manual_seed(0)
    m = VOModel((40, 48), predict_logvar=True)
    m.train()
    m.normalizer.update(torch.rand(3, 8, 40, 48) * 2 + 1)
    path = save_model(m, tmp_path / "m.pt", action="forward", spec="pointnav", actuation_noise="ILQR:1.0", epochs=4)
    m2, meta = load_model(path, action="forward", input_hw=(40, 48))
    assert meta["spec"] == "pointnav" and meta["actuation_noise"] == "ILQR:1.0" and meta["epochs"] == 4
    for name in ("mean", "var", "count"):
        assert torch.equal(getattr(m.normalizer, name), getattr(m2.normalizer, name))
    x = torch.rand(2, 8, 40, 48)
    m.eval()
    out, out2 = m(x), m2(x)
    assert out2.delta.shape == (2, 3) and out2.logvar.shape == (2, 3)
    assert torch.equal(out.delta, out2.delta) and torch.equal(out.logvar, out2.logvar)


def test_bad_checkpoints_name_the_file(tmp_path):
    m = VOModel((32, 32))
    path = save_model(m, tmp_path / "left.pt", action="left", spec="emqa")
    with pytest.raises(VOCheckpointError, match=r"left\.pt: a 'left' VO model, but a 'forward'"):
        load_model(path, action="forward")
    with pytest.raises(VOCheckpointError, match=r"left\.pt: trained on \(32, 32\)"):
        load_model(path, input_hw=(64, 64))
    rec = load_archive(path, fmt=MODEL_FORMAT, version=1, what="model")
    rec["version"] = 7
    torch.save(rec, tmp_path / "v7.pt")
    with pytest.raises(VOCheckpointError, match=r"v7\.pt: VO model checkpoint version 7"):
        load_model(tmp_path / "v7.pt")
    data = path.read_bytes()
    (tmp_path / "cut.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(VOCheckpointError, match=r"cut\.pt: not a readable"):
        load_model(tmp_path / "cut.pt")
    torch.save({"weights": 1}, tmp_path / "other.pt")
    with pytest.raises(VOCheckpointError, match=r"other\.pt: not a posenoise"):
        load_model(tmp_path / "other.pt")
    with pytest.raises(VOCheckpointError, match=r"nope\.pt: no such"):
        load_model(tmp_path / "nope.pt")
    rec = load_archive(path, fmt=MODEL_FORMAT, version=1, what="model")
    rec["input_hw"] = [64, 64]  # the header says 64x64 but the head's weights are for 32x32
    torch.save(rec, tmp_path / "lie.pt")
    with pytest.raises(VOCheckpointError, match=r"lie\.pt: the weights do not fit"):
        load_model(tmp_path / "lie.pt")


def test_cli_bad_checkpoint_exits_2_naming_it(tmp_path, capsys):
    for stage in ("forward", "left", "right"):
        m = VOModel((32, 32))
        save_model(m, tmp_path / "models" / stage / "model.pt", action=stage, spec="emqa")
    p = tmp_path / "models/right/model.pt"
    p.write_bytes(p.read_bytes()[:1000])
    code = main(["vo", "eval", "--models", str(tmp_path / "models"), "--tours", str(tmp_path), "--out",
                 str(tmp_path / "ev")])
    err = capsys.readouterr().err
    assert code == 2 and "right/model.pt: not a readable" in err and len(err.strip().splitlines()) == 1
    # the forward model in the place of the left one
    (tmp_path / "models/left/model.pt").write_bytes((tmp_path / "models/forward/model.pt").read_bytes())
    code = main(["vo", "eval", "--models", str(tmp_path / "models"), "--tours", str(tmp_path), "--out",
                 str(tmp_path / "ev")])
    assert code == 2 and "left/model.pt: a 'forward' VO model" in capsys.readouterr().err


def test_validating_every_other_epoch_trains_the_same_weights(tmp_path):
    """``val_every``: the val MAE after every k-th epoch and the last, NaN between; evaluation draws
    nothing and updates nothing, so the weights are those of a run that validates every epoch."""
    every = train_stage(tiny("left", epochs=3), tmp_path / "a", progress=False)
    sparse = train_stage(tiny("left", epochs=3, val_every=2), tmp_path / "b", progress=False)
    wa, wb = weights(every.models["left"]), weights(sparse.models["left"])
    assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)
    val = [[r[f"val_mae_{a}"] for a in ("x", "z", "yaw")] for r in sparse.history]
    assert all(v != v for v in val[0]) and val[1:] == [[r[f"val_mae_{a}"] for a in ("x", "z", "yaw")]
                                                      for r in every.history[1:]]
    assert "val_every" not in tiny("left").to_dict() and tiny("left", val_every=2).to_dict()["val_every"] == 2
    with pytest.raises(VOTrainError, match="val_every must be a positive integer"):
        tiny("left", val_every=0)


def test_tiny_model_overfits_a_tiny_dataset():
    scene = generate_house(5, num_rooms=3)
    ds = VOPairDataset([scene], action="all", spec="emqa", num_pairs=24, image_hw=(32, 32), seed=2,
                       grids=[build_navgrid(scene)])
    x = torch.stack([ds[i][0] for i in range(len(ds))])
    t = torch.stack([ds[i][1] for i in range(len(ds))])
    torch.manual_seed(0)
    model = VOModel((32, 32), dropout_p=0.0, base_width=16)  # a quarter-width ResNet-18 overfits 24 pairs quickly
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    model.train()
    losses = []
    # measured (2026-12-24, 2-core AMD EPYC): after 50 steps the first loss is 968x the final one and the
    # final loss 0.0013 of the best constant's (40 steps: 185x, 0.0067), far inside the bounds below
    for _ in range(50):
        loss = regression_loss(model(x).delta, t)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    model.eval()
    with torch.no_grad():
        final = float(regression_loss(model(x).delta, t))
    constant = float(((t - t.mean(dim=0)) ** 2).mean(dim=0).sum())  # the best constant predictor
    assert losses[0] / final >= 10, (losses[0], final)
    assert final < 0.1 * constant, (final, constant)


def test_settings_errors():
    with pytest.raises(VOTrainError, match="must be one of forward, left, right, joint") as info:
        TrainSettings(stage="backward")
    assert info.value.param == "stage"
    with pytest.raises(VOTrainError, match="epochs"):
        tiny("forward", epochs=0)
    with pytest.raises(VOTrainError, match="2 houses"):
        tiny("forward", houses=1)
    with pytest.raises(VOTrainError, match="pair_episodes must be one of follow, open_loop") as info:
        tiny("forward", pair_episodes="closed")
    assert info.value.param == "pair_episodes"


def test_open_loop_settings_are_recorded_and_the_default_is_left_out():
    """A field added after runs were stored is absent from their settings at its default, so those runs (and
    study records) still match; set, it is in the settings, the data key and what a model file records."""
    follow, blind = tiny("forward"), tiny("forward", actuation_noise="ILQR:1.0", pair_episodes="open_loop")
    assert "pair_episodes" not in follow.to_dict() and "pair_episodes" not in follow.data_key()
    assert "pair_episodes" not in follow.trained_on()
    assert blind.to_dict()["pair_episodes"] == blind.data_key()["pair_episodes"] == "open_loop"
    assert blind.trained_on()["pair_episodes"] == "open_loop"


def test_calibration_zeroes_the_mean_residual():
    scene = generate_house(6, num_rooms=3)
    ds = VOPairDataset([scene], action="left", spec="emqa", num_pairs=10, image_hw=(32, 32), seed=4,
                       grids=[build_navgrid(scene)])
    torch.manual_seed(3)
    model = VOModel((32, 32), predict_logvar=True)
    x = torch.stack([ds[i][0] for i in range(10)])
    t = torch.stack([ds[i][1] for i in range(10)])
    model.eval()
    with torch.no_grad():
        before = (t - model(x).delta).double().mean(dim=0)
        logvar_before = model(x).logvar.clone()
    shift = calibrate_output_bias(model, ds, batch_size=4)
    with torch.no_grad():
        after = (t - model(x).delta).double().mean(dim=0)
        assert torch.equal(model(x).logvar, logvar_before)  # only the delta's bias moves
    assert np.allclose(shift, before.numpy(), atol=1e-7)
    assert np.all(np.abs(after.numpy()) < 1e-6) and np.any(np.abs(before.numpy()) > 1e-3)


def test_a_data_seed_shares_one_data_set_between_training_seeds():
    """``data_seed``: the houses, their split and the pairs (and their sensor noise) are drawn from it, the
    training from ``seed``; runs of two training seeds on one ``data_seed`` read the same pairs, built once
    through a shared cache; at None (the default) the data is the training seed's and the settings, the data
    key and the cache key are those of runs stored before the field existed."""
    from posenoise.vo.train import stage_datasets

    base = tiny("forward", seed=1, sensor_noise="challenge", actuation_noise="ILQR:1.0")
    other = tiny("forward", seed=2, data_seed=1, sensor_noise="challenge", actuation_noise="ILQR:1.0")
    assert "data_seed" not in base.to_dict() and "data_seed" not in base.data_key() and base.pairs_seed == 1
    assert other.to_dict()["data_seed"] == 1 and other.pairs_seed == 1 and other.to_dict()["seed"] == 2
    cache: dict = {}
    a = stage_datasets(base, ["forward"], cache=cache)
    b = stage_datasets(other, ["forward"], cache=cache)
    assert len(cache) == 1 and all(a[s]["forward"] is b[s]["forward"] for s in ("train", "val"))
    fresh = stage_datasets(other, ["forward"])  # built anew: the same pairs, the same frames and noise
    mine = stage_datasets(tiny("forward", seed=2, sensor_noise="challenge", actuation_noise="ILQR:1.0"), ["forward"])
    for split in ("train", "val"):
        x, t, _ = fresh[split]["forward"].batch(np.arange(len(fresh[split]["forward"])))
        y, u, _ = a[split]["forward"].batch(np.arange(len(a[split]["forward"])))
        assert torch.equal(x, y) and torch.equal(t, u)
    assert not np.array_equal(mine["train"]["forward"].pairs.pose_t, a["train"]["forward"].pairs.pose_t)
    with pytest.raises(VOTrainError, match="data_seed must be a non-negative integer"):
        tiny("forward", data_seed=-1)


def test_cli_data_seed_reaches_the_settings_and_a_bad_one_exits_2(tmp_path, capsys):
    from posenoise.cli import build_parser
    from posenoise.cli.vo import _settings
    from posenoise.config import load_config

    args = build_parser().parse_args(["vo", "train", "--action", "forward", "--profile", "smoke", "--data-seed", "3", "--out", str(tmp_path)])
    s = _settings(load_config("smoke"), "forward", args)
    assert (s.data_seed, s.pairs_seed, s.seed) == (3, 3, 0)
    code = main(["vo", "train", "--action", "all", "--profile", "smoke", "--data-seed", "-1", "--out", str(tmp_path / "bad"), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and "data_seed must be a non-negative integer" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "bad").exists()

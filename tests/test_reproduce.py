"""``posenoise reproduce --profile smoke`` end to end (killed and resumed), the experiments' arithmetic,
and bad input."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from posenoise.cli import main
from posenoise.paper import FIG8_METRICS
from posenoise.robustness.fig8 import summarise_fig8
from posenoise.robustness.stages import FAULT_ENV, STAGE_FILE

RUN = [sys.executable, "-c", "import sys; from posenoise.cli import main; sys.exit(main())"]


def _reproduce(out: Path, env_extra: dict | None = None) -> subprocess.CompletedProcess:
    env = {**os.environ, **(env_extra or {})}
    return subprocess.run(RUN + ["reproduce", "--profile", "smoke", "--out", str(out), "--quiet"], env=env,
                          capture_output=True, text=True, timeout=900)


def _stage_files(root: Path) -> dict[str, str]:
    return {str(p.parent.relative_to(root)): p.read_text() for p in root.rglob(STAGE_FILE)}


def test_reproduce_smoke_killed_resumed_and_damaged(tmp_path, capsys):
    out = tmp_path / "study"

    def again(*argv: str) -> str:
        """The CLI in this process (a process start is ~6 s of the suite's budget): its stdout."""
        capsys.readouterr()
        assert main(list(argv) + ["--out", str(out), "--quiet"]) == 0, capsys.readouterr().err[-3000:]
        return capsys.readouterr().out

    # 1. killed (SIGKILL) at the end of the last stage, its outputs written but not its stage.json (the
    # last, so that the run that resumes it redoes a second's work, not a VO model's: the suite's budget)
    killed = _reproduce(out, {FAULT_ENV: "sweep/eval"})
    assert killed.returncode == -9, killed.stderr[-2000:]
    assert (out / "sweep/eval/results.json").exists() and not (out / "sweep/eval" / STAGE_FILE).exists()
    before = _stage_files(out)
    assert "sweep/eval" not in before and not (out / "report.md").exists()
    assert {"data/scenes_train", "data/tours_train", "data/scenes_test", "data/tours_test", "ego", "vo/emqa",
            "vo/challenge2020", "table2", "fig8/eval"} <= set(before)
    # 2. started again: the finished stages are kept, the killed one is redone, then the report
    done = again("reproduce", "--profile", "smoke")
    assert "[redo] sweep/eval: incomplete" in done
    assert "[run ]" not in done.replace("[run ] sweep/eval", "")  # nothing else ran again
    for name in before:
        assert f"[skip] {name}: complete" in done
    after = _stage_files(out)
    assert all(after[name] == text for name, text in before.items())
    # every table and plot of the report
    report = (out / "report.md").read_text()
    for heading in ("## Table 2", "### Targets beyond the paper", "## Fig. 8", "## Sweep", "## Timings", "## Configuration"):
        assert heading in report
    for png in re.findall(r"!\[[^\]]*\]\(([^)]+)\)", report):
        assert (out / png).stat().st_size > 5000, png
    assert len(re.findall(r"!\[", report)) == 4
    doc = json.loads((out / "results.json").read_text())
    tables = {r["table"] for r in doc["rows"]}
    assert tables == {"table2", "fig8", "sweep"}
    t2 = {r["method"]: r for r in doc["rows"] if r["table"] == "table2"}
    assert t2["Noise 1x (independent)"]["paper_rmse_x"] == 0.090
    # the smoke profile's sanity row (study.vo_sanity) and the Egomotion rows over the whole tours too
    full_rows = {f"Egomotion ({k}), full tours" for k in ("re-trained", "pre-trained", "sanity: re-trained on noiseless pairs")}
    assert full_rows | {"Egomotion (sanity: re-trained on noiseless pairs)"} <= set(t2)
    assert t2["Egomotion (re-trained), full tours"]["steps_mean"] > t2["Egomotion (re-trained)"]["steps_mean"] == 40
    assert {"VO + gtsam (LM)", "VO + gtsam (iSAM2)", "VO + EKF", "VO + UKF", "Dead reckoning (commands)",
            "VO + gtsam (LM), streams as independent"} <= set(t2)
    # Table 2's numbers. The smoke profile scores one 40-step test tour with a barely trained VO.
    half, full, vo = t2["Noise 0.5x (independent)"], t2["Noise 1x (independent)"], t2["VO"]
    for axis in ("rmse_x", "rmse_z", "rmse_heading"):
        # > 0 by construction: every step of the independent protocol carries continuous noise
        assert half[axis] > 0 and full[axis] > 0, axis
        # seeded draws on a seeded tour, no training involved, so the same on every machine; expected
        # ratio ~2 (separate streams per multiplier: likely, not guaranteed). Measured 1.7, 2.0, 2.3
        assert full[axis] > half[axis], (axis, full[axis], half[axis])
    for axis in ("rmse_x", "rmse_z"):
        # independent noise never accumulates, the driven VO's errors do (integrated along the tour):
        # likely, not guaranteed (the VO is trained). Measured x 0.043 < 0.283, z 0.056 < 0.095 (the VO
        # trained with sensor noise; before: 0.285, 0.093). Not against the GT-path "Egomotion (re-trained)"
        # row (x 0.053, z 0.032): the smoke tour's 40 steps are mostly its first look-around, turns in place,
        # where the barely trained VO's steps are near exact (0.0085 m per step vs 0.084)
        assert full[axis] < vo[axis], (axis, full[axis], vo[axis])
    # "smoothing no worse than the VO" does NOT hold at smoke size (measured VO + gtsam (LM) rmse_x
    # 0.309 vs VO 0.283; rmse_z 0.103 vs 0.095): not asserted. The study reports it as a target;
    # check that the report states the table's own numbers and the comparison truthfully.
    smoothing = [t for t in doc["targets"] if t["target"].endswith("< VO and < dead reckoning")]
    assert len(smoothing) == 2
    for t in smoothing:
        method, axis = t["target"].split(" < ")[0].rsplit(" ", 1)
        value, against, dr = t2[method][axis], t2["VO"][axis], t2["Dead reckoning (commands)"][axis]
        assert (t["value"], t["vo"], t["dead_reckoning"]) == (value, against, dr)
        assert t["met"] == (value < against and value < dr)
    assert list((out / "vo/emqa/smoothing").glob("*.json"))  # the smoother's joint-noise calibration
    f8 = [r for r in doc["rows"] if r["table"] == "fig8"]
    assert {(r["train"], r["eval"]) for r in f8} >= {("GT", "GT"), ("GT", "Noise1x"), ("Noise1x", "Noise1x"),
                                                     ("GT", "VO"), ("GT", "VO+gtsam")}
    assert {r["seed"] for r in f8} == {0, 1}  # the smoke profile's two seeds
    assert set(doc["fig8_summary"]["metrics"]) == set(FIG8_METRICS)
    # Fig. 8's models are the Fig. 8 study's, trained with early stopping; every one listed with its epochs
    conv = doc["fig8_summary"]["convergence"]
    assert [r["stage"] for r in conv] == [f"fig8/models/c10cm-learned/{p}s{s}/{m}" for s in (0, 1)
                                          for p, m in (("", "semmap_GT"), ("", "lingunet_GT"),
                                                       ("fresh/", "semmap_scratch"), ("fresh/", "lingunet_scratch"))]
    assert all(1 <= r["best_epoch"] <= r["epochs"] <= 2 for r in conv)  # the smoke profile's max_epochs
    assert "Convergence (early stopping" in report and "Full tours (whole-house" in report
    assert {(r["tours"], r["eval"]) for r in f8 if r["tours"] == "full"} == {("full", "GT"), ("full", "Noise1x")}
    assert set(doc["fig8_summary"]["full_tours"]["conditions"]) >= {"GT/GT", "GT/Noise1x", "Noise1x/Noise1x"}
    assert doc["targets"] and all(isinstance(t["met"], bool) for t in doc["targets"])
    # 3. in one run (each run costs the suite its stages' start-up): a truncated output of a finished stage
    # is detected and that stage redone, nothing upstream; and another configuration redoes what
    # depends on it and keeps the rest
    victim = out / "sweep/eval/results.json"
    victim.write_bytes(victim.read_bytes()[:100])
    other = again("reproduce", "--profile", "smoke", "--set", "fig8.eval_draws=3")
    assert re.search(r"\[redo\] sweep/eval: results\.json is truncated", other), other
    assert "[skip] vo/emqa: complete" in other and "[skip] sweep/memory/gt: complete" in other
    json.loads(victim.read_text())  # whole again
    for model in ("c10cm-learned/s0/semmap_GT", "c10cm-learned/s0/lingunet_GT", "c10cm-learned/fresh/s1/lingunet_scratch"):
        assert f"[skip] fig8/models/{model}: complete" in other
    assert "[redo] fig8/eval: its configuration or inputs changed" in other
    assert {r["draws"] for r in json.loads((out / "fig8/eval/results.json").read_text())["rows"]
            if r["eval"] == "Noise1x"} == {3}
    # 4. the same Fig. 8 and sweep as one experiment on the study's own tours and VO: the same models, the same rows
    exp = tmp_path / "experiment"
    assert main(["experiment", "sweep", "--train-tours", str(out / "data/tours_train"), "--test-tours",
                 str(out / "data/tours_test"), "--vo", str(out / "vo/emqa"), "--profile", "smoke", "--out", str(exp),
                 "--quiet"]) == 0
    ours = json.loads((exp / "fig8/eval/results.json").read_text())["rows"]
    theirs = [r for r in doc["rows"] if r["table"] == "fig8"]
    assert [{k: v for k, v in r.items() if k != "table"} for r in theirs] == ours
    assert json.loads((exp / "sweep/eval/results.json").read_text())["rows"] == [
        {k: v for k, v in r.items() if k != "table"} for r in doc["rows"] if r["table"] == "sweep"]


def test_summarise_fig8_arithmetic():
    rows = []
    for seed, (gg, gn, nn, gv, gs) in enumerate([(0.5, 0.3, 0.35, 0.2, 0.4), (0.7, 0.5, 0.55, 0.4, 0.6)]):
        for (tc, ec), v in {("GT", "GT"): gg, ("GT", "Noise1x"): gn, ("Noise1x", "Noise1x"): nn,
                            ("GT", "VO"): gv, ("GT", "VO+gtsam"): gs}.items():
            rows.append({"seed": seed, "train": tc, "eval": ec, **{m: v for m in FIG8_METRICS}})
    s = summarise_fig8(rows, ["GT", "Noise1x", "VO", "VO+gtsam"])
    c = s["conditions"]["GT/GT"]["lingunet_iou"]
    assert c["mean"] == pytest.approx(0.6) and c["std"] == pytest.approx(0.1414213562) and c["seeds"] == 2
    d = s["metrics"]["semmap_miou"]
    assert d["drop_pct"] == pytest.approx(100 * (0.4 - 0.6) / 0.6)
    assert d["gain_pct"] == pytest.approx(100 * (0.45 - 0.4) / 0.4)
    assert d["recovered_pct"] == pytest.approx(100 * 0.05 / 0.2)
    assert d["vo_drop_pct"] == pytest.approx(100 * (0.3 - 0.6) / 0.6)
    assert d["smoothing_recovered_pct"] == pytest.approx(100 * (0.5 - 0.3) / (0.6 - 0.3))
    assert d["paper"] == {"drop_pct": -43.0, "gain_pct": 6.0}


@pytest.mark.parametrize("override, match", [
    ("study.noise=PID:1", "study.noise 'PID:1'"),
    ("study.smoother=kalman", "study.smoother 'kalman'"),
    ("study.sweep_multipliers=a,b", "multiplier"),
    ("fig8.features=rednet", "fig8.features must be"),
    ("fig8.crop_m=0.3", "fig8.crop_m"),
    ("study.seeds=3", "'study.seeds' is gone: Fig. 8's seeds are fig8.seeds"),
    ("study.train_houses=1", "study.train_houses must be >= 2"),
    ("study.vo_seeds=0", "study.vo_seeds must be > 0"),
    ("sim.image_height=12", "vo.refine: the camera (sim.image_width x sim.image_height): Open3D's odometry pyramid "
                            "needs at least 16 px a side. Got 32x12 (W x H)"),
])
def test_reproduce_bad_config_fails_before_any_work(tmp_path, capsys, override, match):
    out = tmp_path / "study"
    assert main(["reproduce", "--profile", "smoke", "--set", override, "--out", str(out), "--quiet"]) == 2
    assert match in capsys.readouterr().err
    assert not out.exists()


def test_experiment_table2_bad_smoother(tmp_path, capsys):
    assert main(["experiment", "table2", "--tours", str(tmp_path), "--vo", str(tmp_path), "--smoothers", "gtsam,kf",
                 "--out", str(tmp_path / "t2")]) == 2
    assert "unknown smoother 'kf'" in capsys.readouterr().err


def test_experiment_calibrate_bad_input(tmp_path, capsys):
    assert main(["experiment", "calibrate", "--vo", str(tmp_path / "none"), "--tours", str(tmp_path),
                 "--quiet"]) == 2
    assert "no such directory" in capsys.readouterr().err
    assert main(["experiment", "calibrate", "--vo", str(tmp_path), "--tours", str(tmp_path), "--max-steps", "0"]) == 2
    assert "--max-steps must be >= 1" in capsys.readouterr().err


def test_experiment_table2_unknown_sensor_noise_exits_2_naming_it(tmp_path, capsys):
    vo = _vo_set(tmp_path / "vo", 0)
    out = tmp_path / "t2"
    assert main(["experiment", "table2", "--tours", str(tmp_path), "--vo", str(vo), "--sensor-noise", "bogus",
                 "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert "bogus" in err and len(err.splitlines()) == 1
    assert not out.exists()


@pytest.mark.parametrize("size, match", [("8x8", "--refine-size: Open3D's odometry pyramid needs at least 16 px a side. "
                                                 "Got 8x8"),
                                         ("96x", "--refine-size takes WxH or N"), ("a", "--refine-size takes WxH")])
def test_experiment_table2_bad_refine_size_exits_2_naming_it(tmp_path, capsys, size, match):
    vo = _vo_set(tmp_path / "vo", 0)
    out = tmp_path / "t2"
    assert main(["experiment", "table2", "--tours", str(tmp_path), "--vo", str(vo), "--refine-size", size,
                 "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert match in err and len(err.splitlines()) == 1
    assert not out.exists()


def _vo_set(root: Path, torch_seed: int, trained_on: dict | None = None, val_mae: tuple = (0.02, 0.02, 0.01)) -> Path:
    """A 32x32 emqa model set (untrained weights, drawn from ``torch_seed``) with the validation errors
    ``val_mae`` (x m, z m, yaw rad) the smoother's sigmas and the refinement's gate read (``results.json``
    as ``vo train`` writes it)."""
    import torch

    from posenoise.vo.checkpoints import save_model
    from posenoise.vo.model import VOModel

    torch.manual_seed(torch_seed)
    for a in ("forward", "left", "right"):
        save_model(VOModel((32, 32), base_width=8), root / a / "model.pt", action=a, spec="emqa", trained_on=trained_on)
        (root / a / "results.json").write_text(json.dumps(
            {"rows": [{"model": a, "val_mae_x": val_mae[0], "val_mae_z": val_mae[1], "val_mae_yaw": val_mae[2]}]}))
    return root


def test_table2_egomotion_rows_over_seeds_are_each_seed_then_the_mean(tmp_path, capsys):
    """Table 2's GT-path Egomotion rows over several training seeds: ``per_seed`` holds each seed's row exactly
    as a table of that set alone gives it, the numbers are their mean and ``_std`` their spread (ddof 1)."""
    import numpy as np

    from posenoise.robustness.table2 import FULL_SUFFIX, PRETRAINED_ROW, SANITY_ROW, table2

    a, b, c = _vo_set(tmp_path / "a", 0), _vo_set(tmp_path / "b", 1), _vo_set(tmp_path / "c", 2)
    assert main(["scenes", "make", "--count", "1", "--seed", "4", "--out", str(tmp_path / "scenes")]) == 0
    assert main(["tours", "make", "--scenes", str(tmp_path / "scenes"), "--short-count", "0",
                 "--out", str(tmp_path / "tours")]) == 0
    capsys.readouterr()

    def rows(name, max_steps=10, **kw):
        got = table2(tmp_path / name, tours_dir=tmp_path / "tours", smoothers=[], max_steps=max_steps,
                     progress=False, plot=False, **kw)
        assert not (tmp_path / name / "trajectories.png").exists()  # (the smoke study draws it)
        return {r["method"]: r for r in got}

    alone = [rows(f"alone_{k}", vo_dir=d, vo_pretrained=d)["Egomotion (re-trained)"] for k, d in enumerate((a, b, c))]
    both = rows("seeds", vo_dir=a, vo_pretrained=c, vo_seeds=[b, c], vo_pretrained_seeds=[a], vo_sanity=b)
    re_row, pre_row = both["Egomotion (re-trained)"], both[PRETRAINED_ROW]
    assert re_row["seeds"] == 3 and pre_row["seeds"] == 2
    for key in ("rmse_x", "rmse_z", "rmse_heading"):
        assert [p[key] for p in re_row["per_seed"]] == [r[key] for r in alone]
        assert [p[key] for p in pre_row["per_seed"]] == [alone[2][key], alone[0][key]]
        vals = np.array([r[key] for r in alone])
        assert re_row[key] == pytest.approx(vals.mean(), rel=1e-12)
        assert re_row[f"{key}_std"] == pytest.approx(vals.std(ddof=1), rel=1e-12)
    assert len({r["rmse_x"] for r in alone}) == 3  # the seeds' sets differ, so the test can tell them apart
    assert "seeds" not in both["VO"]  # the driven rows use the first seed's set (its calibration) alone
    sanity = both[SANITY_ROW]  # a GT-path row of its own set (here b's: seed 2 of the re-trained row)
    assert (sanity["protocol"], "seeds" in sanity) == ("GT path", False)
    assert all(sanity[k] == alone[1][k] for k in ("rmse_x", "rmse_z", "rmse_heading"))
    assert SANITY_ROW not in alone[0]
    # zero motion (GT path, cropped and whole): each axis's RMS offset from the tour's start, the tours' mean
    from posenoise.datasets.tour_sets import load_tour_set
    from posenoise.vo.evaluate import ZERO_ROW

    poses = [t.poses for t in load_tour_set(tmp_path / "tours").tours]
    past_turn = rows("zero", max_steps=60, vo_dir=a)  # past the tours' opening turn in place (40 steps of 9 deg)
    assert both[ZERO_ROW]["rmse_x"] == 0.0 == both[ZERO_ROW]["rmse_z"]  # 10 steps of turning: exact by design
    for got, n in ((past_turn[ZERO_ROW], 61), (both[ZERO_ROW + FULL_SUFFIX], None)):
        off = [p[:n, :2] - p[0, :2] for p in poses]
        assert (got["protocol"], "seeds" in got, got["steps_mean"]) == ("GT path", False, len(off[0]) - 1)
        for axis, key in ((0, "rmse_x"), (1, "rmse_z")):
            assert got[key] == pytest.approx(np.mean([np.sqrt(np.mean(o[:, axis] ** 2)) for o in off]), rel=1e-12)
    assert both[ZERO_ROW + FULL_SUFFIX]["rmse_x"] > 0.1 and past_turn[ZERO_ROW]["rmse_x"] > 0.05
    # the whole tours beside the crop: the ", full tours" rows are the uncropped table's Egomotion rows, per seed
    whole = rows("whole", vo_dir=a, vo_pretrained=c, vo_seeds=[b, c], vo_pretrained_seeds=[a], max_steps=None)
    assert not any(n.endswith(FULL_SUFFIX) for n in whole)  # nothing cropped: no second row
    whole_sanity = rows("whole_sanity", vo_dir=b, max_steps=None)["Egomotion (re-trained)"]
    assert both[SANITY_ROW + FULL_SUFFIX]["rmse_x"] == whole_sanity["rmse_x"]
    for name in ("Egomotion (re-trained)", PRETRAINED_ROW):
        f = both[name + FULL_SUFFIX]
        assert f["steps_mean"] == whole[name]["steps_mean"] > both[name]["steps_mean"] == 10
        for key in ("rmse_x", "rmse_z", "ate_m"):
            assert [p[key] for p in f["per_seed"]] == [p[key] for p in whole[name]["per_seed"]]


def _noisy_sets_and_tours(tmp_path: Path, capsys, text: str, **kw) -> tuple[Path, Path]:
    """Two model sets (``a``, ``b``) recorded as trained with sensor noise ``text`` (``kw``: to
    :func:`_vo_set`) and the whole tour of one generated house under ``tmp_path / "tours"``."""
    a = _vo_set(tmp_path / "a", 0, trained_on={"sensor_noise": text}, **kw)
    b = _vo_set(tmp_path / "b", 1, trained_on={"sensor_noise": text}, **kw)
    assert main(["scenes", "make", "--count", "1", "--seed", "4", "--out", str(tmp_path / "scenes")]) == 0
    assert main(["tours", "make", "--scenes", str(tmp_path / "scenes"), "--short-count", "0",
                 "--out", str(tmp_path / "tours")]) == 0
    capsys.readouterr()
    return a, b


def _table2_rows(tmp_path: Path, name: str, a: Path, b: Path, **kw) -> dict:
    """Table 2 of ``_noisy_sets_and_tours``'s tour (first 10 steps): ``a`` re-trained (``b`` its second
    seed), ``b`` the stand-in, the EKF alone; rows by method."""
    from posenoise.robustness.table2 import table2

    got = table2(tmp_path / name, tours_dir=tmp_path / "tours", vo_dir=a, vo_pretrained=b, vo_seeds=[b], plot=False,
                 smoothers=["ekf"], max_steps=10, progress=False, **kw)
    return {r["method"]: r for r in got}


def test_table2_vo_rows_see_their_training_sensor_noise_with_clean_frames_beside(tmp_path, capsys):
    """By default every learned row predicts from frames with the sensor noise its set was trained with;
    the re-trained and pre-trained rows come again on clean frames (``, clean frames``), which are exactly
    the rows of a table with clean frames throughout; ``none`` gives that table (no clean rows); rows name
    their frames; an unknown name fails before anything is written."""
    from posenoise.noise.sensors import SensorNoiseError
    from posenoise.robustness.table2 import CLEAN_SUFFIX, FULL_SUFFIX, PRETRAINED_ROW

    text = "gaussian:0.1,redwood:1"
    a, b = _noisy_sets_and_tours(tmp_path, capsys, text)

    def rows(name, **kw):
        return _table2_rows(tmp_path, name, a, b, **kw)

    noisy, clean, none = rows("noisy"), rows("clean", sensor_noise=None), rows("none", sensor_noise="none")
    keys = ("rmse_x", "rmse_z", "rmse_heading", "ate_m")
    assert not any(n.endswith(CLEAN_SUFFIX) for n in clean) and set(none) == set(clean)
    for name in ("Egomotion (re-trained)", PRETRAINED_ROW):
        assert all(noisy[name + CLEAN_SUFFIX][k] == clean[name][k] == none[name][k] for k in keys)
        assert noisy[name]["rmse_x"] != clean[name]["rmse_x"]
        assert (noisy[name]["frames"], noisy[name + CLEAN_SUFFIX]["frames"], clean[name]["frames"]) == (text, "clean", "clean")
    re_clean = noisy["Egomotion (re-trained)" + CLEAN_SUFFIX]
    assert re_clean["seeds"] == 2 and [p["rmse_x"] for p in re_clean["per_seed"]] == \
        [p["rmse_x"] for p in clean["Egomotion (re-trained)"]["per_seed"]]
    assert noisy["Egomotion (re-trained)" + FULL_SUFFIX]["frames"] == text
    assert noisy["VO"]["frames"] == text and noisy["VO"]["ate_m"] != clean["VO"]["ate_m"]
    assert noisy["Dead reckoning (commands)"]["ate_m"] == clean["Dead reckoning (commands)"]["ate_m"]
    with pytest.raises(SensorNoiseError, match="bogus"):
        rows("bad", sensor_noise="bogus")
    assert not (tmp_path / "bad").exists()


def test_vo_seeds_train_each_recipe_again_with_the_next_seeds(tmp_path, monkeypatch):
    """``study.vo_seeds``: stages ``vo/<slot>_seed<k>`` train the same recipe with seed ``seed + k``; a given
    set gets no seeds; the stand-in's stages do not depend on the study's noise or training tours."""
    import posenoise.robustness.reproduce as rep
    from posenoise.config import load_config
    from posenoise.robustness.stages import StageRunner

    trained = {}

    def fake_train(settings, d, **kw):
        trained[Path(d).name] = {st: settings(st) for st in ("forward", "left", "right", "joint")}
        (Path(d) / "trained.txt").write_text("x")

    monkeypatch.setattr(rep, "train_all", fake_train)
    monkeypatch.setattr(rep, "calibrate_smoother", lambda *a, **k: None)
    data = rep.StudyData("data/tours_train", "data/tours_test", "oracle", ())
    for root in (tmp_path, tmp_path / "g"):  # the stages the VO stages depend on, as stand-ins
        for dep in ("data/scenes_train", "data/tours_train"):
            StageRunner(root, log=lambda _: None).run(dep, lambda d: (d / "x.txt").write_text("x"), key={})
    cfg = load_config("smoke", overrides=["study.vo_seeds=3", "seed=5", "study.vo_sanity=false"])
    vo = rep._vo_stages(StageRunner(tmp_path, log=lambda _: None), cfg, data, progress=False)
    assert vo.retrained_seeds == ("vo/emqa_seed1", "vo/emqa_seed2")
    assert vo.pretrained_seeds == ("vo/challenge2020_seed1", "vo/challenge2020_seed2")
    seeds = {name: {s.seed for s in st.values()} for name, st in trained.items()}
    assert seeds == {"emqa": {5}, "emqa_seed1": {6}, "emqa_seed2": {7}, "challenge2020": {5},
                     "challenge2020_seed1": {6}, "challenge2020_seed2": {7}}
    re_, pre = trained["emqa_seed1"]["forward"], trained["challenge2020_seed2"]["forward"]
    assert (re_.spec, re_.sensor_noise, re_.scenes_dir is not None) == ("emqa", "gaussian:0.1,redwood:1", True)
    assert (pre.spec, pre.hfov_deg, pre.scenes_dir, pre.house_stream) == ("pointnav", 70.0, None, "vo_houses_challenge2020")
    # a different study noise redoes the re-trained stages, not the stand-in's
    logs = []
    other = load_config("smoke", overrides=["study.vo_seeds=3", "seed=5", "study.noise=ILQR:0.5", "study.vo_sanity=false"])
    rep._vo_stages(StageRunner(tmp_path, log=logs.append), other, data, progress=False)
    assert sum(line.startswith("[skip] vo/challenge2020") for line in logs) == 3
    assert sum(line.startswith("[redo] vo/emqa") for line in logs) == 3
    # a given set: no seeds of its recipe
    given = load_config("smoke", overrides=["study.vo_seeds=2", "study.vo_sanity=false", f"study.vo_models={_vo_set(tmp_path / 'given', 0)}"])
    assert rep._vo_stages(StageRunner(tmp_path / "g", log=lambda _: None), given, data,
                          progress=False).retrained_seeds == ()
    # study.vo_sanity: one more set, the re-trained recipe on noiseless pairs (no actuation, no sensor noise)
    assert vo.sanity is None and "noiseless" not in trained
    logs.clear()
    sane = load_config("smoke", overrides=["study.vo_seeds=3", "seed=5", "study.noise=ILQR:0.5", "study.vo_sanity=true"])
    vo = rep._vo_stages(StageRunner(tmp_path, log=logs.append), sane, data, progress=False)
    assert vo.sanity == "vo/noiseless" and "[run ] vo/noiseless" in logs
    assert sum(line.startswith("[skip] vo/") for line in logs) == 6  # the noisy recipes are unchanged
    s = trained["noiseless"]["forward"]
    assert (s.seed, s.spec, s.actuation_noise, s.sensor_noise, s.scenes_dir is not None) == (5, "emqa", None, None, True)


def test_report_targets_compare_the_stand_in_with_the_re_trained_vo_seed_by_seed():
    """The domain-gap target holds on the mean and, with seeds, on every seed (seed k against seed k); the
    refined rows are judged the same way, each against its own kind, and the refined driven VO against
    dead reckoning."""
    from posenoise.config import load_config
    from posenoise.robustness.report import targets

    def row(name, xs):
        return {"method": name, "rmse_x": sum(xs) / len(xs), "rmse_z": 1.0,
                "per_seed": [{"rmse_x": x, "rmse_z": 1.0} for x in xs]}

    # mean ratio 12.2 / 2.0 = 6.1 passes, but seed 2's 3.0 / 2.5 = 1.2 does not
    rows = [row("Egomotion (re-trained)", [1.0, 2.5, 2.5]), row("Egomotion (pre-trained)", [30.0, 3.0, 3.6])]
    got = {t["target"]: t for t in targets(rows, {}, load_config("smoke"))}
    assert got["pre-trained / re-trained rmse_x >= 3"]["met"] is True
    worst = got["pre-trained / re-trained rmse_x >= 3 on each of 3 seeds"]
    assert worst["value"] == pytest.approx(1.2) and worst["met"] is False
    assert got["pre-trained / re-trained rmse_z >= 3 on each of 3 seeds"]["met"] is False  # 1.0 / 1.0
    one = [{k: v for k, v in r.items() if k != "per_seed"} for r in rows]  # one seed: no per-seed target
    assert not [t for t in targets(one, {}, load_config("smoke")) if "each of" in t["target"]]
    # the refined rows: each against its own kind (the refined stand-in), and the refined driven VO
    refined = rows + [row("Egomotion (re-trained) + Open3D", [0.5, 0.5, 0.5]),
                      row("Egomotion (pre-trained) + Open3D", [1.0, 2.0, 3.0]),
                      {"method": "VO + Open3D", "step_trans_mae_m": 0.01, "step_rot_mae_rad": 0.2, "ate_m": 0.5},
                      {"method": "Dead reckoning (commands)", "step_trans_mae_m": 0.06, "step_rot_mae_rad": 0.07,
                       "ate_m": 3.0}]
    got = {t["target"]: t for t in targets(refined, {}, load_config("smoke"))}
    assert got["pre-trained / re-trained rmse_x >= 3"]["value"] == pytest.approx(36.6 / 6.0)  # the plain rows as before
    r = got["pre-trained + Open3D / re-trained + Open3D rmse_x >= 3"]
    assert (r["value"], r["met"]) == (pytest.approx(4.0), True)
    r = got["pre-trained + Open3D / re-trained + Open3D rmse_x >= 3 on each of 3 seeds"]
    assert (r["value"], r["met"]) == (pytest.approx(2.0), False)
    assert [got[f"VO + Open3D {k} < dead reckoning"]["met"] for k in ("step_trans_mae_m", "step_rot_mae_rad",
                                                                       "ate_m")] == [True, False, True]
    assert not any(t.startswith("VO ") and "Open3D" not in t for t in got)  # no plain driven VO row given


def test_report_puts_the_stand_in_against_zero_motion():
    """The report says where the stand-in's rows sit against an estimate that never moves, as a
    multiple of its RMSE per axis; without a ``Zero motion`` row (a run from before it) it says nothing."""
    from posenoise.robustness.report import _zero_motion_lines

    by = {"Zero motion": {"rmse_x": 2.0, "rmse_z": 4.0}, "Egomotion (pre-trained)": {"rmse_x": 3.0, "rmse_z": 2.0},
          "Egomotion (pre-trained) + Open3D": {"rmse_x": 1.0, "rmse_z": 1.0}}
    line = _zero_motion_lines(by)[0]
    assert "scores 2.000 / 4.000 m" in line and "Egomotion (pre-trained) 1.50x / 0.50x of it" in line
    assert "Egomotion (pre-trained) + Open3D 0.50x / 0.25x of it" in line
    assert _zero_motion_lines({k: v for k, v in by.items() if k != "Zero motion"}) == []
    # a crop inside the tours' opening turn in place: the estimate that never moves is exact, no multiple
    line = _zero_motion_lines({**by, "Zero motion": {"rmse_x": 0.0, "rmse_z": 0.0}})[0]
    assert "scores 0.000 / 0.000 m" in line and "Egomotion (pre-trained) n/a / n/a of it" in line


def test_table2_with_tta_predicts_every_learned_row_with_it_and_reads_its_own_calibration(tmp_path, capsys,
                                                                                            monkeypatch):
    """``table2(tta=True)``: every learned row predicts with test-time augmentation (the rows of sets
    loaded with ``tta=True`` by hand; other numbers than without it), the rows without a VO do not
    move; ``calibrate_smoother(tta=True)`` writes its own file beside the plain one, and the table reads
    the one that matches how its VO predicts. ``vo.tta`` adds itself to the VO stages' keys only when set,
    so a study run before it existed is not redone."""
    import dataclasses

    import posenoise.robustness.reproduce as rep
    import posenoise.robustness.table2 as t2
    from posenoise.config import load_config
    from posenoise.noise.actuation import LoCoBotNoise
    from posenoise.robustness.smoothing import joint_noise_path
    from posenoise.robustness.stages import StageRunner
    from posenoise.vo.predict import load_vo_set

    a = _vo_set(tmp_path / "a", 0)
    assert main(["scenes", "make", "--count", "1", "--seed", "4", "--out", str(tmp_path / "scenes")]) == 0
    assert main(["tours", "make", "--scenes", str(tmp_path / "scenes"), "--short-count", "0",
                 "--out", str(tmp_path / "tours")]) == 0
    capsys.readouterr()
    noise = LoCoBotNoise.parse("ILQR:1.0")
    plain_cal = t2.calibrate_smoother(a, tmp_path / "tours", noise=noise, max_steps=120)
    tta_cal = t2.calibrate_smoother(a, tmp_path / "tours", noise=noise, max_steps=120, tta=True)
    assert Path(plain_cal["file"]) == joint_noise_path(a, noise) and plain_cal["tta"] is False
    assert Path(tta_cal["file"]) == joint_noise_path(a, noise, tta=True) and tta_cal["file"].endswith("1+tta.json")
    assert Path(plain_cal["file"]).read_text() != Path(tta_cal["file"]).read_text()

    def rows(name, **kw):
        got = t2.table2(tmp_path / name, tours_dir=tmp_path / "tours", vo_dir=a, vo_pretrained=a, smoothers=["ekf"],
                        max_steps=10, progress=False, plot=False, **kw)
        return {r["method"]: r for r in got}

    plain, tta = rows("plain"), rows("tta", tta=True)
    loaded = []
    real_load = t2.load_vo_set
    monkeypatch.setattr(t2, "load_vo_set", lambda d, tta=False: loaded.append(tta) or dataclasses.replace(
        real_load(d), tta=True))
    by_hand = rows("by_hand")  # every set loaded plain, then switched to TTA by hand
    monkeypatch.undo()
    assert loaded and all(x is False for x in loaded)
    keys = ("rmse_x", "rmse_z", "rmse_heading", "ate_m")
    for name in ("Egomotion (re-trained)", "Egomotion (pre-trained)", "VO"):
        assert all(tta[name][k] == by_hand[name][k] for k in keys), name
        assert tta[name]["rmse_x"] != plain[name]["rmse_x"], name
    for name in ("Noise 1x (independent)", "Dead reckoning (commands)"):
        assert all(tta[name][k] == plain[name][k] for k in keys)
    assert tta["VO + EKF"]["ate_m"] == by_hand["VO + EKF"]["ate_m"] != plain["VO + EKF"]["ate_m"]
    cfg_t = json.loads((tmp_path / "tta" / "results.json").read_text())
    assert cfg_t["joint_calibration"] == tta_cal["file"]
    assert load_vo_set(a, tta=True).tta and not load_vo_set(a).tta

    # the stage keys: vo.tta=false keeps the keys of a study run before the key existed (a second run
    # skips everything); true (the default) redoes the calibrated set only
    trained = []
    monkeypatch.setattr(rep, "train_all", lambda settings, d, **kw: trained.append(Path(d).name) or
                        (Path(d) / "trained.txt").write_text("x"))
    monkeypatch.setattr(rep, "calibrate_smoother", lambda *a_, **k: None)
    data = rep.StudyData("data/tours_train", "data/tours_test", "oracle", ())
    root = tmp_path / "study"
    for dep in ("data/scenes_train", "data/tours_train"):
        StageRunner(root, log=lambda _: None).run(dep, lambda d: (d / "x.txt").write_text("x"), key={})
    for k, overrides in enumerate((["study.vo_sanity=false", "vo.tta=false"], ["study.vo_sanity=false", "vo.tta=false"],
                                   ["study.vo_sanity=false"])):
        logs = []
        rep._vo_stages(StageRunner(root, log=logs.append), load_config("smoke", overrides=overrides), data,
                       progress=False)
        if k == 1:
            assert all(line.startswith("[skip]") for line in logs), logs
    assert sum(line.startswith("[redo] vo/emqa") for line in logs) == 1
    assert sum(line.startswith("[skip] vo/challenge2020") for line in logs) == 1


def test_vo_model_unified_trains_the_action_embedding_model_in_every_vo_stage(tmp_path, monkeypatch):
    """``vo.model=unified`` (the default): every VO stage of the study trains the one action-embedding model (stage
    ``unified``) instead of the per-action stages, and its key says so (the per-action sets are redone);
    an unknown kind is refused by the config, naming the key."""
    import posenoise.robustness.reproduce as rep
    from posenoise.config import ConfigError, load_config
    from posenoise.robustness.stages import StageRunner
    from posenoise.vo.train import STAGES, model_stages

    calls = {}
    monkeypatch.setattr(rep, "train_all", lambda settings, d, stages=STAGES, **kw: calls.setdefault(
        Path(d).name, tuple(stages)) and (Path(d) / "trained.txt").write_text("x"))
    monkeypatch.setattr(rep, "calibrate_smoother", lambda *a, **k: None)
    data = rep.StudyData("data/tours_train", "data/tours_test", "oracle", ())
    for dep in ("data/scenes_train", "data/tours_train"):
        StageRunner(tmp_path, log=lambda _: None).run(dep, lambda d: (d / "x.txt").write_text("x"), key={})
    rep._vo_stages(StageRunner(tmp_path, log=lambda _: None), load_config("smoke", overrides=["vo.model=per_action"]),
                   data, progress=False)
    assert calls and all(st == STAGES for st in calls.values())
    calls.clear()
    logs = []
    rep._vo_stages(StageRunner(tmp_path, log=logs.append), load_config("smoke"), data, progress=False)  # the default
    assert calls and all(st == ("unified",) for st in calls.values()), calls
    assert all(line.startswith("[redo]") for line in logs if line.startswith(("[skip]", "[redo]"))), logs
    # study.vo_model, when set, is what the study's own sets train (the quick profile: per_action)
    calls.clear()
    rep._vo_stages(StageRunner(tmp_path, log=lambda _: None), load_config("smoke", overrides=["study.vo_model=per_action"]),
                   data, progress=False)
    assert calls and all(st == STAGES for st in calls.values()), calls
    assert load_config("quick").study.vo_model == "per_action" and load_config("quick").vo.model == "unified"
    with pytest.raises(ConfigError, match="study.vo_model"):
        load_config("smoke", overrides=["study.vo_model=both"])
    assert model_stages("per_action") == STAGES and model_stages("unified") == ("unified",)
    with pytest.raises(ConfigError, match="vo.model"):
        load_config("smoke", overrides=["vo.model=both"])
    with pytest.raises(Exception, match="unknown VO model kind 'both'"):
        model_stages("both")


def test_table2_refined_rows_are_each_learned_row_refined_by_open3d_on_the_cameras_frames(tmp_path, capsys):
    """``table2(refine_hw=...)`` adds each learned row (GT path, every seed, the whole tours beside the crop)
    and the driven VO refined by Open3D on the camera's frames: each refined GT row is the plain row's
    deltas through :func:`~posenoise.robustness.pose_sources.refined_vo`, its frames' noise from a stream of
    their own; the plain rows do not move; a refined row names its frames and the share of its steps
    whose odometry was kept; frames too small for Open3D fail before anything is written."""
    import numpy as np

    from posenoise.datasets.render import renderer_cache
    from posenoise.datasets.tour_sets import crop_tour, load_tour_set
    from posenoise.geometry import integrate
    from posenoise.metrics import emqa_rmse
    from posenoise.robustness.pose_sources import driven_vo, refined_vo
    from posenoise.config import seed_stream
    from posenoise.noise.actuation import LoCoBotNoise
    from posenoise.robustness.table2 import FULL_SUFFIX, PRETRAINED_ROW
    from posenoise.vo.evaluate import REFINED_SUFFIX
    from posenoise.vo.train import VOTrainError
    from posenoise.vo.predict import load_vo_set

    text = "gaussian:0.1,redwood:1"
    wide = (0.3, 0.3, 0.3)  # untrained models: a gate this wide keeps the odometry wherever it converges
    a, b = _noisy_sets_and_tours(tmp_path, capsys, text, val_mae=wide)

    def rows(name, **kw):
        return _table2_rows(tmp_path, name, a, b, **kw)

    camera = (48, 48)  # the camera's frames, not the sets' 32x32 input
    plain, refined = rows("plain"), rows("refined", refine_hw=camera)
    new = set(refined) - set(plain)
    assert new == {n + REFINED_SUFFIX + sfx for n in ("Egomotion (re-trained)", PRETRAINED_ROW)
                   for sfx in ("", FULL_SUFFIX)} | {"VO" + REFINED_SUFFIX}
    keys = ("rmse_x", "rmse_z", "rmse_heading", "ate_m")
    for name in plain:
        assert all(refined[name][k] == plain[name][k] for k in keys), name
    re_row = refined["Egomotion (re-trained)" + REFINED_SUFFIX]
    assert re_row["seeds"] == 2 and re_row["protocol"] == "GT path" and re_row["frames"] == text
    assert refined["VO" + REFINED_SUFFIX]["protocol"].startswith("driven")
    # by hand: both seeds of the re-trained row (sets a, b), cropped and whole; their odometry frames
    # draw the same noise; the kept share counts the scored steps of both seeds
    ts = load_tour_set(tmp_path / "tours")
    full = ts.tours[0]
    tour = crop_tour(full, 10)
    rf = renderer_cache(ts.scenes[0], 90.0)
    kept = {"crop": [0, 0], "full": [0, 0]}
    for j, d_ in enumerate((a, b)):
        vo = load_vo_set(d_)
        gen = np.random.default_rng(seed_stream(0, f"table2:sensor:{tour.tour_id}"))
        d = driven_vo(vo, full, ts.grids[0], noise=None, rng=None, renderer_for=rf, sensor_noise="trained",
                      sensor_rng=gen)[1]
        odo = np.random.default_rng(seed_stream(0, f"table2:odometry_sensor:{tour.tour_id}"))
        res = refined_vo(vo, full, full.poses, d, renderer_for=rf, camera_hw=camera, sensor_noise="trained",
                         sensor_rng=odo)
        poses = integrate(res.deltas, start=full.poses[0])
        for row, truth, est in ((re_row, tour.poses, poses[:11]),
                                (refined["Egomotion (re-trained)" + REFINED_SUFFIX + FULL_SUFFIX], full.poses, poses)):
            want = emqa_rmse([truth], [est])
            got = row["per_seed"][j]
            assert (got["rmse_x"], got["rmse_z"]) == pytest.approx((want.x_m, want.z_m), abs=1e-9)
        for key, n in (("crop", 10), ("full", full.num_steps)):
            kept[key][0] += int(res.success[:n].sum())
            kept[key][1] += int(np.isin(full.actions[:n], [1, 2, 3]).sum())
    assert re_row["per_seed"][0]["rmse_x"] != plain["Egomotion (re-trained)"]["per_seed"][0]["rmse_x"]
    assert re_row["odometry_kept"] == kept["crop"][0] / kept["crop"][1] > 0
    assert refined["Egomotion (re-trained)" + REFINED_SUFFIX + FULL_SUFFIX]["odometry_kept"] == \
        kept["full"][0] / kept["full"][1]
    # by hand: the driven VO, its odometry frames drawn from the drive's generator after the VO's
    vo = load_vo_set(a)
    rng = np.random.default_rng(seed_stream(0, f"table2:drive:{tour.tour_id}"))
    truth, d, _ = driven_vo(vo, tour, ts.grids[0], noise=LoCoBotNoise.parse("ILQR:1.0"), rng=rng, renderer_for=rf,
                            sensor_noise="trained", sensor_rng=rng)
    res = refined_vo(vo, tour, truth, d, renderer_for=rf, camera_hw=camera, sensor_noise="trained", sensor_rng=rng)
    got = refined["VO" + REFINED_SUFFIX]
    want = emqa_rmse([truth], [integrate(res.deltas, start=truth[0])])
    assert (got["rmse_x"], got["rmse_z"]) == pytest.approx((want.x_m, want.z_m), abs=1e-9)
    assert got["odometry_kept"] == res.success.sum() / np.isin(tour.actions, [1, 2, 3]).sum()
    for n in new:
        assert 0.0 < refined[n]["odometry_kept"] <= 1.0, n
    with pytest.raises(VOTrainError, match="refine_hw"):
        rows("small", refine_hw=(8, 8))
    assert not (tmp_path / "small").exists()


def test_study_vo_val_every_reaches_every_vo_set_of_the_study(tmp_path, monkeypatch):
    """``study.vo_val_every=K``: every VO set the study trains gets ``val_every=K`` in its stage settings
    (and so in its key: the sets are redone); 0, the default, leaves the ``vo`` section's (every epoch);
    a negative value is refused by the config, naming the key."""
    import posenoise.robustness.reproduce as rep
    from posenoise.config import ConfigError, load_config
    from posenoise.robustness.stages import StageRunner

    seen = {}

    def fake_train(settings, d, stages=(), **kw):
        seen[Path(d).name] = {settings(st).val_every for st in stages}
        (Path(d) / "trained.txt").write_text("x")

    monkeypatch.setattr(rep, "train_all", fake_train)
    monkeypatch.setattr(rep, "calibrate_smoother", lambda *a, **k: None)
    data = rep.StudyData("data/tours_train", "data/tours_test", "oracle", ())
    for dep in ("data/scenes_train", "data/tours_train"):
        StageRunner(tmp_path, log=lambda _: None).run(dep, lambda d: (d / "x.txt").write_text("x"), key={})
    rep._vo_stages(StageRunner(tmp_path, log=lambda _: None), load_config("smoke"), data, progress=False)
    assert seen and all(v == {1} for v in seen.values()), seen
    seen.clear()
    logs = []
    rep._vo_stages(StageRunner(tmp_path, log=logs.append), load_config("smoke", overrides=["study.vo_val_every=3"]),
                   data, progress=False)
    assert seen and all(v == {3} for v in seen.values()), seen
    assert [line for line in logs if line.startswith("[skip]")] == [], logs  # a new key: every set is redone
    with pytest.raises(ConfigError, match="study.vo_val_every"):
        load_config("smoke", overrides=["study.vo_val_every=-1"])


def test_study_vo_shared_data_trains_every_seed_on_the_first_seeds_pairs(tmp_path, monkeypatch):
    """``study.vo_shared_data``: the other training seeds' sets get the first seed's ``data_seed`` (their
    own training seed beside it) and every trained recipe one pair cache, so each data set is built once;
    off (the default), each seed draws its own data and each set builds its own."""
    import posenoise.robustness.reproduce as rep
    from posenoise.config import load_config
    from posenoise.robustness.stages import StageRunner

    seen = {}

    def fake_train(settings, d, stages=(), data_cache=None, **kw):
        s = settings(stages[0])
        seen[Path(d).name] = (s.seed, s.data_seed, s.pairs_seed, data_cache)
        (Path(d) / "trained.txt").write_text("x")

    monkeypatch.setattr(rep, "train_all", fake_train)
    monkeypatch.setattr(rep, "calibrate_smoother", lambda *a, **k: None)
    data = rep.StudyData("data/tours_train", "data/tours_test", "oracle", ())
    for root in ("shared", "own"):
        for dep in ("data/scenes_train", "data/tours_train"):
            StageRunner(tmp_path / root, log=lambda _: None).run(dep, lambda d: (d / "x.txt").write_text("x"), key={})
    cfg = load_config("smoke", overrides=["study.vo_seeds=3", "study.vo_shared_data=true"])
    rep._vo_stages(StageRunner(tmp_path / "shared", log=lambda _: None), cfg, data, progress=False)
    seed0 = cfg.seed
    assert seen["emqa"][:3] == seen["challenge2020"][:3] == (seed0, None, seed0)
    for k in (1, 2):
        assert seen[f"emqa_seed{k}"][:3] == seen[f"challenge2020_seed{k}"][:3] == (seed0 + k, seed0, seed0)
    caches = {id(v[3]) for name, v in seen.items() if name != "noiseless"}
    assert len(caches) == 1 and seen["emqa"][3] == {} and seen["noiseless"][3] is None  # emptied after the sets
    seen.clear()
    rep._vo_stages(StageRunner(tmp_path / "own", log=lambda _: None),
                   load_config("smoke", overrides=["study.vo_seeds=3"]), data, progress=False)
    assert seen["emqa_seed2"][:3] == (seed0 + 2, None, seed0 + 2) and all(v[3] is None for v in seen.values())

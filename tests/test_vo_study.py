"""``vo study``: Table 2's rows over seeds and the ablation, at smoke size on one small house: every
row trains its seeds, the evaluations hold a row per method with per-seed metrics, the ratio table
pairs seeds, and a second run resumes without redoing anything."""

from __future__ import annotations

import json
import math

import pytest

from posenoise.config import load_config
from posenoise.robustness.vo_study import ABLATION_ROWS, TABLE2_ROWS, row_settings, run_vo_study


def test_row_settings():
    cfg = load_config("quick")
    s = row_settings(cfg, TABLE2_ROWS[0], "forward", 2)
    assert (s.actuation_noise, s.sensor_noise, s.seed, s.spec) == ("ILQR:1.0", "gaussian:0.1,redwood:1", 2, "emqa")
    t2 = {r.name: r for r in TABLE2_ROWS}
    pre = row_settings(cfg, t2["challenge2020"], "left", 0)
    assert pre.spec == "pointnav" and pre.image_hw == (64, 114) and pre.actuation_noise == "LoCoBot/Proportional:0.5"
    blind = row_settings(cfg, t2["openloop-ilqr1"], "unified", 0)
    assert blind.pair_episodes == "open_loop" and blind.to_dict() == {**s.to_dict(), "stage": "unified", "seed": 0,
                                                                     "epochs": 24, "pair_episodes": "open_loop"}
    rows = {r.name: r for r in ABLATION_ROWS}
    big = row_settings(cfg, rows["in128"], "forward", 0)
    assert big.image_hw == (128, 128) and big.sensor_noise is None and big.augment == "swap"
    assert row_settings(cfg, rows["pairs4x"], "forward", 0).train_pairs == 4 * cfg.vo.train_pairs_per_action
    # Table 2's rows train 3x the profile's epochs (the joint fine-tune keeps its own); the ablation
    # compares at the profile's, beside its own 3x row
    assert row_settings(cfg, TABLE2_ROWS[0], "unified", 0).epochs == 3 * cfg.vo.epochs == 24
    assert row_settings(cfg, t2["challenge2020"], "joint", 0).epochs == cfg.vo.joint_epochs
    assert row_settings(cfg, rows["base"], "forward", 0).epochs == cfg.vo.epochs
    assert row_settings(cfg, rows["epochs3x"], "unified", 0).epochs == 3 * cfg.vo.epochs
    both = row_settings(cfg, rows["combined"], "unified", 0)
    assert (both.augment, both.image_hw, both.stage) == ("swap,flip", (64, 64), "unified")
    # Table 2's rows train what the profile's vo.model says; the ablation's rows keep their own model
    from posenoise.robustness.vo_study import _stages

    per_action = load_config("quick", overrides=["vo.model=per_action"])
    assert _stages(per_action, TABLE2_ROWS[0]) == ("forward", "left", "right", "joint")
    assert _stages(cfg, TABLE2_ROWS[0]) == ("unified",)  # the default
    assert [_stages(per_action, r) for r in ABLATION_ROWS] == [_stages(cfg, r) for r in ABLATION_ROWS]


def _row(method, seeds, *, crop_ate=None):
    """A merged evaluation row as ``seeds_body`` gives it: ``seeds`` = per seed (step m, step rad, ATE m)."""
    per = [{"step_trans_mae_m": t, "step_rot_mae_rad": r, "ate_m": a, "rmse_x": a, "rmse_z": 2 * a,
            "crop": {"ate_m": a / 2 if crop_ate is None else crop_ate, "rmse_x": a / 2, "rmse_z": a}}
           for t, r, a in seeds]
    return {"method": method, "per_seed": per, **per[0], "actuation_noise": "LoCoBot/ILQR:1", "crop_steps": 233}


def test_summary_gives_the_targets_per_seed_and_the_ratios_per_variant():
    """Every seed must meet a target for the row to meet it; the stand-in ratio is taken between rows of
    the same variant, per part and seed; dead reckoning and Open3D have no targets."""
    from posenoise.robustness.vo_study import ACCURACY_TARGETS, summarize, summary_markdown

    assert ACCURACY_TARGETS == pytest.approx({"step_trans_mae_m": 0.025, "step_rot_mae_rad": math.radians(0.7),
                                              "crop_ate_m": 0.8})
    good, bad_rot = (0.02, math.radians(0.5), 1.0), (0.02, math.radians(0.8), 1.0)
    rows = [_row("Egomotion (re-trained)", [good, bad_rot]), _row("Egomotion (re-trained) + TTA + Open3D", [good, good]),
            _row("Egomotion (pre-trained)", [(0.05, 0.05, 6.0), (0.05, 0.05, 3.0)]),
            _row("Egomotion (pre-trained) + TTA + Open3D", [(0.05, 0.05, 2.0), (0.05, 0.05, 2.0)]),
            _row("Dead reckoning", [(0.064, 0.07, 5.0)]), _row("Zero motion", [(0.09, 0.05, 4.0)]),
            _row("Open3D RGB-D odometry", [(0.06, 0.03, 5.0)])]
    s = summarize({"eval/table2_ilqr1": rows})
    assert "Zero motion" not in {r["method"] for r in s["vs_dead_reckoning"]["eval/table2_ilqr1"]}
    t = {r["method"]: r for r in s["targets"]["eval/table2_ilqr1"]}
    assert set(t) == {r["method"] for r in rows[:4]}
    assert t["Egomotion (re-trained)"]["step_trans_mae_m_met"] and not t["Egomotion (re-trained)"]["step_rot_mae_rad_met"]
    assert t["Egomotion (re-trained)"]["crop_ate_m_met"] and t["Egomotion (re-trained)"]["crop_ate_m"] == [0.5, 0.5]
    assert all(t["Egomotion (re-trained) + TTA + Open3D"][f"{k}_met"] for k in ACCURACY_TARGETS)
    assert not t["Egomotion (pre-trained)"]["step_trans_mae_m_met"]
    ratios = s["ratios"]["eval/table2_ilqr1"]
    assert [(q["variant"], q["part"], q["seed"]) for q in ratios] == [
        (v, p, k) for v in ("plain", "TTA + Open3D") for p in ("full", "crop") for k in (0, 1)]
    assert [q["rmse_x"] for q in ratios if q["part"] == "full"] == pytest.approx([6.0, 3.0, 2.0, 2.0])
    md = summary_markdown(s)
    assert "| Egomotion (re-trained) + TTA + Open3D | 2.00, 2.00 | 0.50, 0.50 | 0.500, 0.500 | all met |" in md
    assert "| Egomotion (re-trained) | 2.00, 2.00 | 0.50, 0.80 | 0.500, 0.500 | met: step cm, ATE |" in md


@pytest.mark.slow
def test_study_at_smoke_size_runs_and_resumes(tmp_path):
    run = tmp_path / "run"
    cfg = load_config("smoke", overrides=["vo.train_pairs_per_action=8", "vo.val_pairs_per_action=4"])
    logs: list[str] = []
    s = run_vo_study(run, cfg, seeds=2, parts=("table2",), eval_houses=1, max_steps=60, crop_steps=45,
                     log=logs.append)
    gt = {r["method"]: r for r in s["evals"]["eval/table2_gt"]}
    assert gt["Egomotion (re-trained)"]["seeds"] == 2 and len(gt["Egomotion (re-trained)"]["per_seed"]) == 2
    assert gt["Egomotion (pre-trained)"]["trained_spec"] == "pointnav"
    assert gt["Sanity: re-trained on noiseless pairs"]["seeds"] == 1
    assert gt["Egomotion (re-trained) + TTA"]["seeds"] == 2  # every Table 2 row also with test-time augmentation
    assert [q["seed"] for q in s["ratios"]["eval/table2_gt"] if q["variant"] == "plain"] == [0, 1, 0, 1]
    assert {q["variant"] for q in s["ratios"]["eval/table2_gt"]} == {"plain", "TTA", "TTA (swap)", "TTA + Open3D"}
    targets = {r["method"]: r for r in s["targets"]["eval/table2_ilqr1"]}
    assert len(targets["Egomotion (re-trained) + TTA + Open3D"]["crop_ate_m"]) == 2 and "Dead reckoning" not in targets
    md = (run / "summary.md").read_text()
    assert "first 45 steps" in md and "+-" in md
    driven = {r["method"]: r for r in s["evals"]["eval/table2_ilqr1"]}
    dr = driven["Dead reckoning"]
    assert "eval/table2_gt" not in s["vs_dead_reckoning"]  # on the recorded tours dead reckoning is exact
    vs = {r["method"]: r for r in s["vs_dead_reckoning"]["eval/table2_ilqr1"]}
    assert vs["Egomotion (re-trained)"]["ate_m_ratio"] == [p["ate_m"] / dr["ate_m"]
                                                         for p in driven["Egomotion (re-trained)"]["per_seed"]]
    assert "error / dead reckoning's error" in md
    logs.clear()
    run_vo_study(run, cfg, seeds=2, parts=("table2",), eval_houses=1, max_steps=60, crop_steps=45,
                 log=logs.append)
    assert logs and all(line.startswith("[skip]") for line in logs), logs
    assert json.loads((run / "summary.json").read_text())["evals"].keys() == s["evals"].keys()
    # its record (no weights) in a fresh directory: nothing runs, the same summary
    from posenoise.robustness.stages import export_record

    export_record(run, tmp_path / "record")
    assert not list((tmp_path / "record").rglob("*.pt"))
    logs.clear()
    again = run_vo_study(tmp_path / "fresh", cfg, seeds=2, parts=("table2",), eval_houses=1, max_steps=60, crop_steps=45,
                         record=tmp_path / "record", log=logs.append)
    assert len(logs) == 1 and "brought into" in logs[0], logs
    assert again == s


def test_ablation_table_gives_each_option_against_the_base_row():
    import math

    from posenoise.robustness.vo_study import ABLATION_ROWS, summary_markdown

    def row(method, cm, deg, ate):  # medians: half the means
        return {"method": method, "actuation_noise": "LoCoBot/ILQR:1.0", "crop_steps": 233,
                "step_trans_mae_m": cm / 100, "step_rot_mae_rad": math.radians(deg), "ate_m": 2 * ate,
                "step_trans_median_m": cm / 200, "step_rot_median_rad": math.radians(deg / 2),
                "rmse_x": 1.0, "rmse_z": 1.0, "crop": {"step_trans_mae_m": cm / 100, "step_rot_mae_rad": math.radians(deg),
                                                       "ate_m": ate, "rmse_x": 1.0, "rmse_z": 1.0}}

    rows = [row(ABLATION_ROWS[0].label, 5.0, 2.0, 1.0), row(ABLATION_ROWS[1].label, 4.0, 1.0, 1.5),
            row("Open3D RGB-D odometry, 256x256", 1.0, 0.5, 0.25), row("Zero motion", 9.0, 3.0, 3.0),
            row("Dead reckoning", 6.4, 4.0, 2.0)]
    md = summary_markdown({"evals": {"eval/ablation": rows}})
    lines = md[md.index("## Ablation: what each option bought"):].splitlines()
    assert lines[2] == "| row | step (cm) | step (deg) | median step (cm) | median step (deg) | ATE, first 233 steps (m) |"
    assert lines[4] == f"| {ABLATION_ROWS[0].label} (base) | 5 | 2 | 2.5 | 1 | 1 |"
    assert lines[5] == f"| {ABLATION_ROWS[1].label} | 4 (-20 %) | 1 (-50 %) | 2 (-20 %) | 0.5 (-50 %) | 1.5 (+50 %) |"
    # the baselines last, dead reckoning first, zero motion, then each Open3D row (not options: no change column)
    assert lines[6] == "| Dead reckoning | 6.4 | 4 | 3.2 | 2 | 2 |"
    assert lines[7] == "| Zero motion | 9 | 3 | 4.5 | 1.5 | 3 |"
    assert lines[8] == "| Open3D RGB-D odometry, 256x256 | 1 | 0.5 | 0.5 | 0.25 | 0.25 |"


def test_record_settles_finished_stages_and_rebuilds_weights_a_stage_needs(tmp_path):
    """The study's record (weights and pair shards left out): a fresh run directory with the record
    runs nothing; an evaluation missing from it rebuilds the weights it reads, beside the record,
    and keeps the record when the bytes match; a rebuild with other bytes redoes its readers."""
    from posenoise.robustness.stages import StageRunner, export_record, import_record
    from posenoise.robustness.vo_study import _execute, _Stage

    calls: list[str] = []
    salt = {"model": b"w"}

    def model(d):
        calls.append("model")
        (d / "model.pt").write_bytes(salt["model"] * 64)
        (d / "pairs").mkdir()
        (d / "pairs" / "shard-00000.h5").write_bytes(b"pairs")
        (d / "results.json").write_text('{"val": 1}')

    def evaluate(d):
        calls.append("eval")
        (d / "results.json").write_text(str(len((runner.path("models/a") / "model.pt").read_bytes())
                                            + sum(salt["model"])))

    stages = [_Stage("models/a", model, {"k": 1}, resumable=True), _Stage("eval/a", evaluate, {"e": 1}, ("models/a",))]
    runner = StageRunner(tmp_path / "run1", log=lambda line: None)
    _execute(runner, stages, True, lambda line: None, lambda: None)
    assert calls == ["model", "eval"]
    export_record(runner.root, tmp_path / "record")
    kept = sorted(p.relative_to(tmp_path / "record").as_posix() for p in (tmp_path / "record").rglob("*") if p.is_file())
    assert kept == ["eval/a/results.json", "eval/a/stage.json", "models/a/results.json", "models/a/stage.json"]

    calls.clear()
    import_record(tmp_path / "record", tmp_path / "run2")
    logs: list[str] = []
    runner = StageRunner(tmp_path / "run2", log=logs.append)
    _execute(runner, stages, True, logs.append, lambda: None)
    assert calls == [] and logs == []  # settled: nothing runs, the missing weights are not needed

    import shutil

    shutil.rmtree(tmp_path / "run2" / "eval")  # the evaluation must run: the model's weights come back first
    _execute(runner, stages, True, logs.append, lambda: None)
    assert calls == ["model", "eval"]
    assert any("[restore] models/a" in line for line in logs) and any("identical to the record" in line for line in logs)
    assert (tmp_path / "run2" / "eval" / "a" / "results.json").read_text() == (tmp_path / "run1" / "eval" / "a" / "results.json").read_text()

    calls.clear()
    logs.clear()
    salt["model"] = b"v"  # a rebuild with other bytes: the record is replaced and its reader redone
    import_record(tmp_path / "record", tmp_path / "run3")
    shutil.rmtree(tmp_path / "run3" / "eval")
    runner = StageRunner(tmp_path / "run3", log=logs.append)
    _execute(runner, stages, True, logs.append, lambda: None)
    assert calls == ["model", "eval"]
    assert any("differ from the record" in line for line in logs)
    assert (tmp_path / "run3" / "eval" / "a" / "results.json").read_text() != (tmp_path / "run1" / "eval" / "a" / "results.json").read_text()
    # without a record every stage is run or skipped as before
    calls.clear()
    _execute(StageRunner(tmp_path / "run1", log=lambda line: None), stages, False, lambda line: None, lambda: None)
    assert calls == []


def test_an_evaluation_merges_its_per_seed_stages_in_the_rows_order(tmp_path):
    """Each seed's evaluation is its own stage; the summary's table has one row per trained row over
    its finished seeds (mean, std, per seed in seed order), in the study's row order, then their TTA
    rows, one dead reckoning row, Open3D last; an unfinished seed is left out."""
    from posenoise.robustness.stages import StageRunner
    from posenoise.robustness.vo_study import _merged_rows

    runner = StageRunner(tmp_path, log=lambda line: None)

    def learned(method, err):
        seed = {"models": f"m{err}", "ate_m": err, "crop": {"ate_m": err / 2}}
        return {"method": method, "ate_m": err, "crop": {"ate_m": err / 2}, "per_seed": [seed], "tours": 10}

    def stage(name, rows):
        runner.run(name, lambda d: (d / "results.json").write_text(json.dumps({"rows": rows})))

    base, flip = ABLATION_ROWS[0].label, ABLATION_ROWS[1].label
    dr, o3d = {"method": "Dead reckoning", "ate_m": 9.0}, {"method": "Open3D RGB-D odometry", "ate_m": 5.0}
    assert _merged_rows(runner, "eval/ablation") is None
    stage("eval/ablation/flip/s0", [learned(flip, 4.0), dict(dr, at="flip"), learned(f"{flip} + TTA", 3.0)])
    zero = {"method": "Zero motion", "ate_m": 4.0}  # only in stages recorded since the row exists
    stage("eval/ablation/base/s1", [learned(base, 3.0), learned(f"{base} + TTA", 2.0), dict(dr, at="base1"),
                                    dict(zero, at="base1")])
    stage("eval/ablation/base/s0", [learned(base, 1.0), learned(f"{base} + TTA", 1.0), dict(dr, at="base0"), o3d])
    (tmp_path / "eval" / "ablation" / "base" / "s2").mkdir()  # started, not finished: left out
    got = _merged_rows(runner, "eval/ablation")
    assert [r["method"] for r in got] == [base, flip, f"{base} + TTA", f"{flip} + TTA", "Dead reckoning",
                                          "Zero motion", "Open3D RGB-D odometry"]
    assert got[0]["seeds"] == 2 and got[0]["ate_m"] == 2.0 and got[0]["ate_m_std"] == pytest.approx(2 ** 0.5)
    assert [p["models"] for p in got[0]["per_seed"]] == ["m1.0", "m3.0"] and got[0]["crop"]["ate_m"] == 1.0
    assert got[1]["seeds"] == 1 and got[1]["ate_m_std"] == 0.0 and got[0]["tours"] == 10
    assert got[4]["at"] == "base0" and got[5]["at"] == "base1"


def test_cli_study_refuses_a_record_that_is_a_file_or_inside_the_run(tmp_path, capsys):
    from posenoise.cli import main

    f = tmp_path / "record.txt"
    f.write_text("keep")
    assert main(["vo", "study", "--profile", "smoke", "--record", str(f), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--record" in err[0] and "not a directory" in err[0]
    assert not (tmp_path / "run").exists() and f.read_text() == "keep"  # nothing made, nothing lost
    assert main(["vo", "study", "--profile", "smoke", "--record", str(tmp_path / "run" / "rec"),
                 "--out", str(tmp_path / "run")]) == 2
    assert "beside the run directory" in capsys.readouterr().err


def test_stages_run_seed_by_seed(tmp_path):
    """Every row's first seed (with its evaluations) before any row's second, so a study cut short
    holds a seed of every row; a row of one seed (the sanity row) only in the first round."""
    from posenoise.robustness.stages import StageRunner
    from posenoise.robustness.vo_study import _study_stages

    cfg = load_config("smoke")
    stages = _study_stages(StageRunner(tmp_path), cfg, 2, ["table2", "ablation"], 0, 1, None, 10, False)
    models = [s.name for s in stages if s.name.startswith("models/")]
    several = [r for r in TABLE2_ROWS if r.seeds is None]  # the rows of the study's seed count
    assert [r.name for r in TABLE2_ROWS if r not in several] == ["noiseless"]
    ablation = models[len(TABLE2_ROWS) + len(several):]
    assert models[:len(TABLE2_ROWS) + len(several)] == ([f"models/{r.name}/s0" for r in TABLE2_ROWS]
                                                        + [f"models/{r.name}/s1" for r in several])
    assert sorted(ablation) == sorted(f"models/{r.name}/s0" for r in ABLATION_ROWS)
    names = [s.name for s in stages]
    assert names.index("eval/table2_gt/paper-ilqr1/s0") < names.index("models/paper-prop05/s0")
    assert names.index("pairs/ilqr1-4x") == names.index("models/pairs4x/s0") - 1
    # the ablation: the base row, then the rest cheapest first (pixels x epochs x pairs, half for the one
    # action-embedding model), so a study cut short holds as many rows as it can; at the quick profile:
    quick = _study_stages(StageRunner(tmp_path), load_config("quick"), 1, ["ablation"], 0, 1, None, 10, False)
    assert [s.name.split("/")[1] for s in quick if s.name.startswith("models/")] == [
        "base", "unified", "combined", "flip", "unified96", "epochs3x", "in96", "in128", "pairs4x"]

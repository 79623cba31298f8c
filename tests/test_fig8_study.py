"""The Fig. 8 study (posenoise fig8): its setups, the fresh-noise training path, the statistics, bad input."""

from __future__ import annotations

import dataclasses
import os
import statistics
import subprocess
import sys

import numpy as np
import pytest

from posenoise.cli import main
from posenoise.config import ConfigError, load_config
from posenoise.datasets.jobs import make_scenes, make_tours
from posenoise.robustness.fig8_setups import Fig8Episodes, base_setup, fig8_setups
from posenoise.robustness.fig8_study import (KERNEL_PINS, _plan, check_fig8, kernel_warning, recovery_stats,
                                             summarise_setup)

SMOKE = load_config("smoke")


@pytest.fixture(scope="module")
def tours(tmp_path_factory):
    root = tmp_path_factory.mktemp("fig8")
    for split, count, seed in (("train", 3, 100), ("test", 1, 200)):
        make_scenes(count, seed, root / f"scenes_{split}", progress=False)
        make_tours(root / f"scenes_{split}", root / f"tours_{split}", seed=0, short_count=2, progress=False)
    return {"train": root / "tours_train", "test": root / "tours_test", "cache": root / "cache"}


def _episodes(tours) -> Fig8Episodes:
    return Fig8Episodes(SMOKE, {"train": tours["train"], "test": tours["test"]}, encoder_dir=None,
                        cache_dir=tours["cache"])


def test_each_ablation_setup_changes_one_factor_of_the_base():
    cfg = load_config("fig8")
    base = base_setup(cfg)
    assert (base.cell_size_m, base.crop_cells, base.features, base.train_noise) == (0.02, 250, "learned", "fresh")
    assert base.regimes == ("scratch",) and len(base.seeds) == 5 and base.window_cells == 0
    fields = [f.name for f in dataclasses.fields(base) if f.name not in ("name", "seeds")]
    setups = fig8_setups(cfg, "ablation")
    assert [s.name for s in setups] == ["cells", "oracle", "fixed_draw", "temporal", "regime"]
    for s in setups:
        changed = {f for f in fields if getattr(s, f) != getattr(base, f)}
        assert changed == ({"cell_size_m", "crop_cells"} if s.name == "cells" else {
            "oracle": {"features"}, "fixed_draw": {"train_noise"}, "temporal": {"temporal"},
            "regime": {"regimes"}}[s.name]), s.name
        # the rows whose mean gain was positive on all three metrics at 3 seeds run the headline's 5
        assert s.seeds == ((0, 1, 2, 3, 4) if s.name in ("cells", "regime") else (0, 1, 2)), s.name
    cells = next(s for s in setups if s.name == "cells")
    assert (cells.cell_size_m, cells.crop_cells) == (0.05, 100)  # the same 5 m crop
    smoke = fig8_setups(SMOKE, "all")  # the smoke profile trains on windows (the path CI runs)
    assert [(s.name, s.window_cells) for s in smoke if s.name in ("base", "cells")] == [("base", 16), ("cells", 8)]
    assert next(s for s in setups if s.name == "regime").regimes == ("finetune",)


def test_an_ablation_factor_may_carry_its_own_seed_count():
    cfg = load_config("smoke", overrides=["fig8.ablation=cells:3, oracle ,regime:1", "fig8.ablation_seeds=2"])
    assert cfg.fig8.ablation_seed_counts() == {"cells": 3, "oracle": 2, "regime": 1}
    assert cfg.fig8.ablation_list() == ("cells", "oracle", "regime")
    setups = {s.name: s.seeds for s in fig8_setups(cfg, "ablation")}
    assert setups == {"cells": (0, 1, 2), "oracle": (0, 1), "regime": (0,)}
    # seed k of a row is seed k of the base: the plan's extra cells seed needs no base stage of its own
    plan = _plan(fig8_setups(cfg, "all"))
    assert len(plan) == len(_plan(fig8_setups(load_config("smoke", overrides=[
        "fig8.ablation=cells:2,oracle,regime:1", "fig8.ablation_seeds=2"]), "all"))) + 6


def test_the_plan_runs_seed_by_seed_and_the_rows_on_the_base_weights_first():
    plan = _plan(fig8_setups(load_config("fig8"), "all"))
    assert len(plan) == 114  # 5 seeds x 6 base stages + 3 seeds x 22 ablation stages + 2 seeds x (6 cells + 3 regime)
    names = list(plan)
    for i, (name, (_, deps)) in enumerate(plan.items()):
        assert all(names.index(d) < i for d in deps), name  # what a stage needs comes before it
    tasks = [task for task, _ in plan.values()]
    assert [t[2] for t in tasks] == sorted(t[2] for t in tasks)  # seed by seed
    seed0 = [t[1].name for t in tasks if t[2] == 0]
    order = list(dict.fromkeys(seed0))
    # temporal trains LingUNets on the base's mappers, regime fine-tunes the base's GT pair: they run
    # while those weights exist; cells, oracle and fixed_draw train only their own models
    assert order == ["base", "temporal", "regime", "cells", "oracle", "fixed_draw"]
    assert seed0[:6] == ["base"] * 6


def test_fresh_noise_draws_differ_between_epochs_and_replay_with_the_seed(tours):
    setup = dataclasses.replace(base_setup(SMOKE), features="oracle")
    eps = _episodes(tours)
    tr, va = eps.split(eps.views(setup, "train"))
    assert tr and va and not {eps.views(setup, "train")[i].tour.scene_id for i in tr} & {
        eps.views(setup, "train")[i].tour.scene_id for i in va}
    draws = eps.train_draws(setup, 0, tr)
    e0, e1 = draws(0), draws(1)
    pos = lambda e: e.projection.cell.numpy()  # noqa: E731  (where the frames were placed)
    assert all(a.tour_id == b.tour_id for a, b in zip(e0, e1))
    assert any(not np.array_equal(pos(a), pos(b)) for a, b in zip(e0, e1))
    assert all(a.pose_rmse_m > 0 for a in e0)
    again = _episodes(tours).train_draws(setup, 0, tr)(1)  # a new process would do the same
    assert all(np.array_equal(pos(a), pos(b)) and a.pose_rmse_m == b.pose_rmse_m for a, b in zip(e1, again))
    other_seed = eps.train_draws(setup, 1, tr)(1)
    assert any(a.pose_rmse_m != b.pose_rmse_m for a, b in zip(e1, other_seed))
    fixed = eps.train_draws(dataclasses.replace(setup, train_noise="fixed"), 0, tr)
    assert all(np.array_equal(pos(a), pos(b)) for a, b in zip(fixed(0), fixed(3)))
    assert all(np.array_equal(pos(a), pos(b)) for a, b in zip(fixed(0), e0))  # fixed = epoch 0's draw


def test_gt_episodes_match_the_noise_free_placement(tours):
    setup = dataclasses.replace(base_setup(SMOKE), features="oracle")
    eps = _episodes(tours)
    gt = eps.gt_episodes(setup, "test", "full")
    assert len(gt) == 1 and gt[0].pose_rmse_m == 0.0 and gt[0].map_frame.shape != (32, 32)  # the whole house
    short = eps.gt_episodes(setup, "test", "short")
    assert all(e.map_frame.shape == (32, 32) for e in short)


def test_tracked_episodes_drive_one_path_per_tour_and_place_each_source_on_it(tours):
    from posenoise.config import seed_stream
    from posenoise.datasets.tour_sets import load_tour_set
    from posenoise.robustness.pose_sources import PoseSource, parse_pose_source, tour_poses

    setup = dataclasses.replace(base_setup(SMOKE), features="oracle")
    eps = _episodes(tours)
    driven, again, gt = (parse_pose_source("dead_reckoning:ILQR:1"), parse_pose_source("dead_reckoning:ILQR:1"),
                         PoseSource("gt"))
    a, b, g = eps.tracked(setup, "test", [driven, again, gt], 3, purpose="unit")
    views = eps.views(setup, "test")
    assert [e.tour_id for e in a] == [v.tour.tour_id for v in views]
    ts = load_tour_set(tours["test"])
    for ep, ep2, ep_gt, view in zip(a, b, g, views):
        # the pose source's own poses, from the tour's stream: the agent drifts off the GT path
        rng = np.random.default_rng(seed_stream(3, f"unit:{view.tour.tour_id}"))
        track = tour_poses(driven, view.tour, ts.grids[0], rng)
        assert not np.allclose(track.truth, view.truth)
        err = track.estimate[:, :2] - track.truth[:, :2]
        assert ep.pose_rmse_m == pytest.approx(float(np.sqrt((err ** 2).sum(1).mean())))
        # the same source twice: the same path, placed the same
        assert np.array_equal(ep.projection.cell.numpy(), ep2.projection.cell.numpy())
        assert ep.pose_source == "dead_reckoning:LoCoBot/ILQR:1"
        assert ep_gt.pose_rmse_m == 0.0 and np.array_equal(ep_gt.projection.cell.numpy(),
                                                            eps.gt_episodes(setup, "test")[views.index(view)].projection.cell.numpy())
    other = eps.tracked(setup, "test", [driven], 4, purpose="unit")[0]
    assert any(x.pose_rmse_m != y.pose_rmse_m for x, y in zip(a, other))  # another seed drives other paths


def test_a_record_built_with_other_kernels_is_flagged_before_anything_is_rebuilt():
    zen3 = {"host": {"cpu": "AMD EPYC", "vector": ["avx", "avx2"]}}  # runs before kernels were recorded
    zen4 = {"host": {"cpu": "AMD EPYC", "vector": ["avx", "avx2", "avx512f"]}}
    assert kernel_warning([zen3, zen3], "AVX2") is None
    assert kernel_warning([], "AVX512") is None and kernel_warning([{"part": "headline"}], "AVX512") is None
    warning = kernel_warning([zen3], "AVX512")
    assert "AVX2 kernels" in warning and "AVX512" in warning and "ATEN_CPU_CAPABILITY=avx2" in warning
    assert "NPY_DISABLE_CPU_FEATURES='X86_V4 AVX512_ICL AVX512_SPR'" in warning and "--" not in warning
    pinned = {"host": {**zen4["host"], "kernels": "AVX2"}}  # an AVX-512 host run under the pins
    assert kernel_warning([zen3, pinned], "AVX2") is None
    assert "AVX2/AVX512" in kernel_warning([zen3, zen4], "AVX2")
    assert "to restore" not in kernel_warning([zen4], "AVX2")  # no pin makes an AVX2 host run AVX-512


@pytest.mark.skipif("avx2" not in open("/proc/cpuinfo").read() if os.path.exists("/proc/cpuinfo") else True,
                    reason="needs an x86 host with AVX2")
def test_the_kernel_pins_select_torchs_avx2_kernels():
    out = subprocess.run([sys.executable, "-c", "import torch; print(torch.backends.cpu.get_cpu_capability())"],
                         env={**os.environ, **KERNEL_PINS}, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "AVX2"


def test_the_headline_time_counts_each_seed_on_the_host_of_the_run_that_recorded_it(tmp_path):
    import json

    from posenoise.robustness.fig8_report import headline_time

    models = [f"fig8/models/c2cm-learned/s{k}/semmap_GT" for k in (0, 1)] + \
             [f"fig8/models/c2cm-learned/fresh/s{k}/lingunet_scratch" for k in (0, 1)]
    stages = {models[0]: (1800, "2026-12-18T08:00:00"), models[2]: (1800, "2026-12-18T08:30:00"),
              "fig8/eval/c2cm-learned/fresh/s0/lingunet_scratch": (360, "2026-12-18T08:40:00"),
              models[1]: (900, "2026-12-18T12:10:00"), models[3]: (900, "2026-12-18T12:30:00"),
              "ego": (1500, "2026-12-18T07:30:00")}
    for stage, (sec, fin) in stages.items():
        (tmp_path / stage).mkdir(parents=True)
        (tmp_path / stage / "stage.json").write_text(json.dumps({"version": 1, "seconds": sec, "finished": fin}))
    runs = [{"started": "2026-12-18T07:00:00", "seconds": 7200, "host": {"family": "23", "model": "1"}},
            {"started": "2026-12-18T12:00:00", "seconds": 3600, "host": {"family": "25", "model": "1"}}]
    doc = {"runs": runs, "setups": {"base": {"models": models, "setup": {"seeds": [0, 1], "seeds_missing": [2]}}}}
    text = "\n".join(headline_time(tmp_path, doc))
    assert "| 0 | 3 | 1.10 | family 23 model 1 |" in text  # 1800 + 1800 + 360 s; the s1 eval has not run
    assert "| 1 | 2 | 0.50 | family 25 model 1 |" in text
    assert "In all 1.60 h of one worker; on two workers about 0.80 h" in text
    assert "the encoder (25 min on family 23 model 1)" in text
    assert ("On family 25 model 1: 0.50 h per seed (mean of 1); 3 seeds on two workers at that rate: "
            "about 0.75 h") in text
    runs[0]["host"] = None  # a run from before hosts were recorded
    assert "| 0 | 3 | 1.10 | an unrecorded host |" in "\n".join(headline_time(tmp_path, doc))
    assert headline_time(tmp_path, {"setups": {}}) == []


def test_recovery_stats_against_the_t_interval():
    v = [1.0, 2.0, 4.0, 3.5, 2.5]
    s = recovery_stats(v)
    half = 2.7764451051977987 * statistics.stdev(v) / np.sqrt(5)  # t(0.975, 4)
    assert s["mean"] == pytest.approx(2.6) and s["std"] == pytest.approx(statistics.stdev(v))
    assert s["ci"] == pytest.approx([2.6 - half, 2.6 + half]) and s["excludes_zero"]
    assert not recovery_stats([-1.0, 1.0, 0.5])["excludes_zero"]
    assert recovery_stats([3.0])["ci"] is None and recovery_stats([])["n"] == 0


def test_summary_pairs_the_seeds():
    setup = dataclasses.replace(base_setup(SMOKE), regimes=("scratch",), seeds=(0, 1))
    rows = []
    for seed, (gg, gn, nn) in enumerate([(0.8, 0.4, 0.5), (0.6, 0.3, 0.45)]):
        for train, ev, v in (("GT", "GT", gg), ("GT", "Noise1x", gn), ("Noise1x-scratch", "Noise1x", nn),
                             ("Noise1x-scratch", "GT", gg)):
            for draw in range(2):  # two draws that average to v
                d = 0.01 if draw else -0.01
                rows.append({"seed": seed, "tours": "short", "train": train, "eval": ev, "draw": draw,
                             **{m: v + (d if ev == "Noise1x" else 0) for m in ("semmap_miou", "smnetdecoder_iou",
                                                                              "lingunet_iou")}})
    b = summarise_setup(rows, setup)["short/scratch"]["semmap_miou"]
    assert b["drop_pct"]["mean"] == pytest.approx(-50.0)
    assert b["gain_pct"]["mean"] == pytest.approx((25.0 + 50.0) / 2)
    assert b["recovered_pct"]["mean"] == pytest.approx((25.0 + 50.0) / 2)
    assert b["GT/Noise1x"]["mean"] == pytest.approx(0.35) and b["seeds"] == [0, 1]


def _synthetic_rows(values_by_seed, tours=("short", "full")):
    """Evaluation rows whose GT/GT, GT/Noise1x, Noise1x/Noise1x are the given values on every metric."""
    rows = []
    for seed, (gg, gn, nn) in enumerate(values_by_seed):
        for t in tours:
            for train, ev, v in (("GT", "GT", gg), ("GT", "Noise1x", gn), ("Noise1x-scratch", "Noise1x", nn)):
                rows.append({"seed": seed, "tours": t, "train": train, "eval": ev, "draw": 0,
                             **{m: v for m in ("semmap_miou", "smnetdecoder_iou", "lingunet_iou")}})
    return rows


def test_the_outcome_names_a_recovering_ablation_row_and_waits_for_a_second_seed():
    from posenoise.robustness.fig8_report import ablation_rows, outcome

    def entry(name, values):
        setup = dataclasses.replace(base_setup(SMOKE), name=name, regimes=("scratch",), seeds=tuple(range(len(values))))
        return {"setup": {**dataclasses.asdict(setup), "seeds_missing": []},
                "summary": summarise_setup(_synthetic_rows(values), setup)}

    # the base loses to noise and wins nothing back; the cells row gains 25, 20 and 22 % on three seeds
    doc = {"setups": {"base": entry("base", [(0.8, 0.4, 0.4), (0.6, 0.3, 0.29), (0.7, 0.5, 0.51)]),
                      "cells": entry("cells", [(0.8, 0.4, 0.5), (0.6, 0.3, 0.36), (0.7, 0.5, 0.61)])}}
    rows = ablation_rows(doc)
    assert [r["short"] for r in rows] == ["base, scratch, short", "base, scratch, full",
                                          "cells, scratch, short", "cells, scratch, full"]
    lines = outcome(doc)
    assert "no recovery distinguishable from zero" in lines[0] and "full tours" in lines[1]
    assert sum("ablation row *cells" in line for line in lines) == 2
    assert not any("no ablation row" in line for line in lines)
    # one seed: no interval, and the outcome says so instead of calling it indistinguishable
    one = {"setups": {"base": entry("base", [(0.8, 0.4, 0.4)]), "cells": entry("cells", [(0.8, 0.4, 0.5)])}}
    lines = outcome(one)
    assert "no confidence interval yet" in lines[0] and lines[-1].startswith("- no ablation row has a confidence")


@pytest.mark.parametrize("override, key", [
    ("fig8.crop_m=3.25", "fig8.crop_m"),
    ("fig8.ablation_cell_size_m=0.3", "fig8.ablation_cell_size_m"),
    ("fig8.eval_draws=0", "fig8.eval_draws"),
    ("fig8.patience=0", "fig8.patience"),
    ("fig8.min_epochs=5", "fig8.min_epochs"),  # above the smoke profile's 2-epoch cap
    ("fig8.window_m=3.5", "fig8.window_m"),  # larger than the 3.2 m crop
    ("fig8.window_m=1.55", "fig8.window_m"),  # not whole 10 cm cells
    ("fig8.regimes=scratch,finetune", "fig8.regimes"),  # the ablation's regime factor needs one regime
    ("fig8.ablation=cells:0", "fig8.ablation"),  # a row's own seed count below 1
    ("fig8.ablation=cells:two", "fig8.ablation"),
    ("fig8.ablation=cells,cells:3", "fig8.ablation"),  # one factor twice
])
def test_bad_study_configs_exit_2_with_one_line_naming_the_key(tmp_path, capsys, override, key):
    out = tmp_path / "study"
    assert main(["fig8", "--profile", "smoke", "--set", override, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and key in err and err.startswith("posenoise: error:")
    assert not out.exists()


def test_a_worker_count_below_1_exits_2_naming_the_flag(tmp_path, capsys):
    out = tmp_path / "study"
    assert main(["fig8", "--profile", "smoke", "--workers", "0", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "posenoise: error: --workers must be an integer >= 1. Got 0" and not out.exists()


def test_check_fig8_accepts_the_profiles():
    for profile in ("smoke", "quick", "fig8", "paper"):
        check_fig8(load_config(profile))
    with pytest.raises(ConfigError, match="fig8.noise"):
        check_fig8(load_config("smoke", overrides=["fig8.noise=NOPE"]))


def test_the_smoke_study_runs_both_parts_writes_the_report_and_resumes(tmp_path):
    from posenoise.robustness.fig8_study import fig8_study

    cfg = load_config("smoke", overrides=["fig8.ablation=cells,fixed_draw", "fig8.max_epochs=1", "fig8.eval_draws=1",
                                          "fig8.full_tours=false", "fig8.regimes=scratch,finetune"])
    log: list[str] = []
    doc = fig8_study(cfg, tmp_path, part="all", log=log.append)
    assert set(doc["setups"]) == {"base", "cells", "fixed_draw"}
    base = doc["setups"]["base"]["summary"]
    assert set(base) == {"short/scratch", "short/finetune"}
    assert base["short/scratch"]["lingunet_iou"]["seeds"] == [0, 1]
    report = (tmp_path / "report.md").read_text()
    for heading in ("## Headline", "## Outcome", "## Convergence", "## Ablation", "## Time"):
        assert heading in report
    for png in ("headline", "curves", "ablation"):
        assert (tmp_path / "fig8" / f"{png}.png").stat().st_size > 1000
    # every model is listed with its convergence; with one epoch each is at the cap, and named
    # per seed: base 6 models (GT, scratch, finetune x mapper, LingUNet), cells 6, fixed_draw 4 (the GT ones shared)
    assert len(doc["convergence"]) == 2 * (6 + 6 + 4)
    assert all(not c["converged"] for c in doc["convergence"]) and "at the epoch cap:" in report
    # the fixed-draw setup shares the base's GT models and their evaluation
    assert not any("fixed_draw" in line and "_GT" in line for line in log if line.startswith("[run"))
    again: list[str] = []
    fig8_study(cfg, tmp_path, part="ablation", log=again.append)
    assert not [line for line in again if line.startswith(("[run", "[redo", "[resume"))]
    assert set(json_load(tmp_path / "fig8" / "summary.json")["setups"]) == {"base", "cells", "fixed_draw"}


def json_load(path):
    import json

    return json.loads(path.read_text())


@pytest.mark.parametrize("k, flip", [(0, False), (1, False), (2, True), (3, True), (0, True)])
def test_dihedral_turns_the_cells_and_the_gt_map_together(k, flip):
    import torch

    from posenoise.datasets.topdown import MapFrame
    from posenoise.emqa.episodes import Episode
    from posenoise.emqa.memory import Projection
    from posenoise.emqa.semmap_train import dihedral

    rng = np.random.default_rng(k)
    n = 9
    mf = MapFrame(0.0, 0.0, 0.1, n, n)
    cells = torch.from_numpy(rng.choice(n * n, 20, replace=False))
    proj = Projection(torch.zeros(20, dtype=torch.int64), cells, torch.arange(20), torch.zeros(20, dtype=torch.float64),
                      mf, 1, (4, 5))
    gt = rng.integers(0, 13, (n, n)).astype(np.uint8)
    ep = Episode("t", "s", "gt", "oracle", mf, proj, torch.zeros(20, 13), gt, np.zeros((n, n), np.int32), (),
                 np.zeros((0, n, n), bool), np.zeros(20, np.uint8), 0.0)
    p2, gt2 = dihedral(ep, k, flip)
    observed = np.zeros((n, n), bool)
    observed.reshape(-1)[cells.numpy()] = True
    want = np.rot90(observed[:, ::-1] if flip else observed, k)
    got = np.zeros((n, n), bool)
    got.reshape(-1)[p2.cell.numpy()] = True
    assert np.array_equal(got, want)
    assert np.array_equal(gt2.reshape(-1)[p2.cell.numpy()], gt.reshape(-1)[cells.numpy()])  # labels travel along
    assert np.array_equal(gt2, np.rot90(gt[:, ::-1] if flip else gt, k))


@pytest.mark.parametrize("update", ["mean", "gru"])
def test_the_memory_of_a_window_is_the_window_of_the_memory(update):
    import torch

    from posenoise.datasets.topdown import MapFrame
    from posenoise.emqa.memory import Projection, build_memory
    from posenoise.emqa.semmap_train import random_window, window

    rng = np.random.default_rng(3)
    rows, cols, frames, per = 12, 10, 4, 30
    frame = torch.repeat_interleave(torch.arange(frames), per)
    cell = torch.cat([torch.from_numpy(np.sort(rng.choice(rows * cols, per, replace=False))) for _ in range(frames)])
    proj = Projection(frame, cell, torch.arange(frames * per), torch.zeros(frames * per, dtype=torch.float64),
                      MapFrame(1.0, 2.0, 0.1, rows, cols), frames, (6, 5))
    feats = torch.from_numpy(rng.normal(size=(frames * per, 3)).astype(np.float32))
    gt = rng.integers(0, 13, (rows, cols)).astype(np.uint8)
    gru = torch.nn.GRUCell(3, 4) if update == "gru" else None
    whole = build_memory(feats, proj, update=update, gru=gru)
    for top, left, size in ((0, 0, 10), (2, 0, 7), (5, 3, 7), (4, 3, 6)):
        p, g, f = window(proj, gt, feats, top=top, left=left, size=size)
        part = build_memory(f, p, update=update, gru=gru)
        sl = (slice(top, top + size), slice(left, left + size))
        torch.testing.assert_close(part.features, whole.features[:, sl[0], sl[1]])
        assert torch.equal(part.observed, whole.observed[sl]) and np.array_equal(g, gt[sl])
        assert (p.map_frame.x_min, p.map_frame.z_min) == pytest.approx((1.0 + 0.1 * left, 2.0 + 0.1 * top))
    with pytest.raises(Exception, match="does not fit"):
        window(proj, gt, feats, top=6, left=0, size=7)
    draws = np.random.default_rng(0)
    for _ in range(50):
        top, left = random_window(proj, 6, draws)
        assert 0 <= top <= rows - 6 and 0 <= left <= cols - 6
        assert len(window(proj, gt, feats, top=top, left=left, size=6)[0]) > 0  # centred on a point: never empty


def test_the_study_on_two_workers_runs_every_stage_and_either_path_resumes_it(tmp_path):
    from posenoise.robustness.fig8_study import fig8_study

    cfg = load_config("smoke", overrides=["fig8.ablation=regime", "fig8.max_epochs=1", "fig8.eval_draws=1",
                                          "fig8.full_tours=false"])
    doc = fig8_study(cfg, tmp_path, part="all", workers=2, log=lambda line: None)
    assert set(doc["setups"]) == {"base", "regime"}
    # base: GT and scratch models; regime: the finetuned ones (after the GT ones they start from), per seed
    assert len(doc["convergence"]) == 2 * (4 + 2)
    assert doc["setups"]["regime"]["summary"]["short/finetune"]["lingunet_iou"]["seeds"] == [0, 1]
    assert [r["workers"] for r in json_load(tmp_path / "fig8" / "runs.json")] == [2]
    again: list[str] = []
    fig8_study(cfg, tmp_path, part="all", log=again.append)  # the one-process path finds every stage done
    assert not [line for line in again if line.startswith(("[run", "[redo", "[resume"))]
    assert "Wall time over the 2 runs" in (tmp_path / "report.md").read_text()
    with pytest.raises(Exception, match="workers"):
        fig8_study(cfg, tmp_path, workers=0)


def test_a_record_in_git_carries_the_study_to_a_new_machine(tmp_path):
    import shutil

    from posenoise.robustness.fig8_study import fig8_study

    cfg = load_config("smoke", overrides=["fig8.max_epochs=1", "fig8.eval_draws=1", "fig8.full_tours=false"])
    rec = tmp_path / "record"
    first = fig8_study(cfg, tmp_path / "a", part="headline", record=rec, log=lambda line: None)
    assert (rec / "report.md").is_file() and (rec / "fig8" / "summary.json").is_file()
    assert not list(rec.rglob("*.pt")) and not (rec / "cache").exists()  # no weights, no caches
    # a new machine with the record only: nothing runs, not even the encoder, and the rows are the same
    log: list[str] = []
    again = fig8_study(cfg, tmp_path / "b", part="headline", record=rec, log=log.append)
    assert not [line for line in log if line.startswith(("[run", "[redo", "[resume"))], log
    assert any(line.startswith("[keep] ego") for line in log)
    assert again["setups"]["base"]["rows"] == first["setups"]["base"]["rows"]
    assert len(json_load(rec / "fig8" / "runs.json")) == 2
    # a seed left unfinished: its stages run on the next machine (the encoder again, for its features);
    # the same code on the same machine reproduces the encoder's bytes, so seed 0 stays settled
    for stage in list(rec.glob("fig8/*/**/s1")):
        shutil.rmtree(stage)
    # a report of what is finished, with nothing run: seed 0 alone, seed 1 named as missing
    log = []
    part = fig8_study(cfg, tmp_path / "r", part="headline", record=rec, report_only=True, log=log.append)
    assert not [line for line in log if line.startswith(("[run", "[redo", "[resume", "[restore"))], log
    assert list(part["setups"]["base"]["setup"]["seeds"]) == [0] and part["setups"]["base"]["setup"]["seeds_missing"] == [1]
    assert "(seed 1 not finished yet)" in (tmp_path / "r" / "report.md").read_text()
    assert len(json_load(rec / "fig8" / "runs.json")) == 2  # a report is not a run
    log = []
    third = fig8_study(cfg, tmp_path / "c", part="headline", record=rec, log=log.append)
    ran = [line.split("]", 1)[1].split(":")[0].strip() for line in log if line.startswith(("[run", "[redo"))]
    assert any(line.startswith("[restore] ego") for line in log) and "ego" not in ran
    assert any(line.startswith("[done] ego") and "identical to the record" in line for line in log), log
    assert all("/s0/" not in name for name in ran), ran
    assert {name.rsplit("/", 1)[-1] for name in ran if "/s1/" in name} == {"semmap_GT", "lingunet_GT", "semmap_scratch",
                                                                          "lingunet_scratch"}
    assert third["setups"]["base"]["rows"] == first["setups"]["base"]["rows"]


def test_bad_record_paths_exit_2_naming_the_flag(tmp_path, capsys):
    (tmp_path / "file").write_text("x")
    for record in (str(tmp_path / "file"), str(tmp_path / "out" / "rec")):
        code = main(["fig8", "--profile", "smoke", "--out", str(tmp_path / "out"), "--record", record, "--quiet"])
        assert code == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "--record" in err[0], err

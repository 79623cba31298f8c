"""The EMQA Table 1 study (posenoise.robustness.table1): its arithmetic and report, bad configurations,
and (slow) the smoke-sized study killed and resumed."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from posenoise.cli import main
from posenoise.robustness.stages import FAULT_ENV
from posenoise.robustness.table1 import render_table1, summarise_table1


def _row(method, label, seed, iou, *, tours="short", features="learned", pixels=True):
    r = {"method": method, "label": label, "features": features, "seed": seed, "tours": tours, "questions": 7,
         "iou": iou, "recall": 0.5, "precision": 0.25, "ap": 0.125}
    for k in ("iou", "recall", "precision", "ap"):
        r["pixel_" + k] = r[k] / 2 if pixels else None
    return r


def test_summary_is_the_mean_and_sample_std_over_seeds_in_percent_and_the_report_puts_the_paper_beside():
    rows = [_row("lingunet", "LingUNet", 0, 0.30), _row("lingunet", "LingUNet", 1, 0.34),
            _row("lingunet", "LingUNet", 2, 0.35), _row("egosemseg", "EgoSemSeg", 0, 0.2, pixels=False),
            _row("lingunet", "LingUNet", 0, 0.9, features="oracle"), _row("lingunet", "LingUNet", 0, 0.1, tours="full")]
    s = {(e["features"], e["method"], e["tours"]): e for e in summarise_table1(rows)}
    lu = s[("learned", "lingunet", "short")]
    assert lu["seeds"] == 3 and lu["top-down:iou"][0] == pytest.approx(33.0)
    assert lu["top-down:iou"][1] == pytest.approx(2.6457513, rel=1e-6)  # sqrt(((-3)^2 + 1 + 2^2) / 2)
    assert lu["pixels:iou"] == pytest.approx((16.5, 1.3228757, 3), rel=1e-6) and lu["top-down:ap"][0] == 12.5
    ego = s[("learned", "egosemseg", "short")]
    assert ego["seeds"] == 1 and ego["top-down:iou"] == (20.0, 0.0, 1) and ego["pixels:iou"] is None
    report = render_table1({"summary": list(s.values()), "seconds_this_run": 1.0, "timings": {}})
    # the paper's short-tour values beside the learned rows only, its pixel values in the pixel table
    assert "| LingUNet | learned | 3 | 33.0 +- 2.6 | 50.0 +- 0.0 | 25.0 +- 0.0 | 12.5 +- 0.0 | 36.09 / 48.03 / 53.04 |" \
        in report
    assert "| LingUNet | learned | 3 | 16.5 +- 1.3 | 25.0 +- 0.0 | 12.5 +- 0.0 | 6.2 +- 0.0 | 36.66 / 49.64 / 53.12 |" \
        in report
    assert "| LingUNet | oracle | 1 | 90.0 | 50.0 | 25.0 | 12.5 | - |" in report
    assert "| EgoSemSeg | learned | 1 | - | - | - | - | 29.05 / 39.45 / 59.57 |" in report  # no pixel space
    assert "## full tours, top-down" in report and "| LingUNet | learned | 1 | 10.0 | 50.0 | 25.0 | 12.5 | - |" in report
    # a precision undefined on one seed (no cell predicted) is averaged over the seeds that have it, and said
    two = [_row("langonly", "LangOnly", 0, 0.0), _row("langonly", "LangOnly", 1, 0.1)]
    two[0]["precision"] = None  # a results file's NaN
    two[1]["precision"] = float("nan")
    e = summarise_table1(two)[0]
    assert e["top-down:precision"][2] == 0 and e["top-down:iou"] == pytest.approx((5.0, 7.0710678, 2))
    two[1]["precision"] = 0.3
    e = summarise_table1(two)[0]
    assert e["top-down:precision"] == (30.0, 0.0, 1)
    report = render_table1({"summary": [e], "seconds_this_run": 1.0, "timings": {}})
    assert "| 30.0 (1 of 2 seeds) |" in report


@pytest.mark.parametrize("override, match", [("table1.train_houses=1", "train_houses must be >= 2"),
                                             ("table1.patience=-1", "patience must be >= 0"),
                                             ("table1.seeds=0", "seeds must be > 0")])
def test_bad_table1_configurations_exit_2_before_any_work(tmp_path, capsys, override, match):
    out = tmp_path / "t1"
    assert main(["qa", "table", "--profile", "smoke", "--set", override, "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert match in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


@pytest.mark.slow
def test_the_smoke_study_killed_and_resumed_gives_every_row(tmp_path):
    run = [sys.executable, "-c", "import sys; from posenoise.cli import main; sys.exit(main())", "qa", "table",
           "--profile", "smoke", "--out", str(tmp_path / "t1"), "--quiet"]
    killed = subprocess.run(run, env={**os.environ, FAULT_ENV: "s0/learned/qa/lingunet"}, capture_output=True,
                            text=True, timeout=1200)
    assert killed.returncode == -9, killed.stderr[-2000:]
    done = subprocess.run(run, capture_output=True, text=True, timeout=1200)
    assert done.returncode == 0, done.stderr[-3000:]
    # killed after LingUNet's training, before its stage was recorded: it is redone, what came before kept
    assert "[skip] s0/learned/semmap: complete" in done.stdout
    assert "[redo] s0/learned/qa/lingunet: " in done.stdout
    doc = json.loads((tmp_path / "t1/summary.json").read_text())
    got = {(e["features"], e["method"], e["tours"]): e for e in doc["summary"]}
    learned = {"langonly", "egosemseg", "smnetdecoder", "egobuffer-avg", "egobuffer-gru", "egobuffer-attn", "lingunet",
               "lingunet-temporal"}
    assert {(f, m, t) for f, m, t in got} == ({("learned", m, t) for m in learned for t in ("short", "full")}
                                             | {("oracle", m, t) for m in ("egosemseg", "smnetdecoder", "lingunet")
                                                for t in ("short", "full")})
    for e in got.values():
        assert e["seeds"] == (1 if e["method"] == "egosemseg" else 2)
        assert all(e[f"{s}:iou"] is not None and 0 <= e[f"{s}:iou"][0] <= 100 for s in ("top-down", "pixels"))
    maps = [(r["features"], r["method"]) for r in doc["semantic_maps"]]
    assert sorted(maps) == sorted([(f, "SMNet") for f in ("learned", "oracle") for _ in range(2)]
                                  + [("learned", "EgoSemSeg"), ("oracle", "EgoSemSeg")])  # EgoSemSeg's map once
    report = (tmp_path / "t1/report.md").read_text()
    assert report.count("## ") == 6 and "## full tours, pixels" in report


@pytest.mark.slow
def test_the_smoke_study_on_ray_gives_the_local_rows(tmp_path):
    """qa table's stages as Ray tasks (a local Ray; the seeds' and methods' trainings side by side):
    the local run's rows and semantic-map rows, the same bytes trained."""
    from posenoise.config import load_config
    from posenoise.robustness.table1 import run_table1

    cfg = load_config("smoke", overrides=["table1.oracle=false", "table1.seeds=1"])
    local = run_table1(cfg, tmp_path / "local", log=lambda line: None)
    ray = run_table1(cfg, tmp_path / "ray", log=lambda line: None, executor="ray")
    assert ray["rows"] == local["rows"] and ray["semantic_maps"] == local["semantic_maps"]
    assert ray["summary"] == local["summary"] and len(local["rows"]) > 8

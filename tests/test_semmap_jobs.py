"""semmap train / eval on smoke-sized episodes: the CLI runs end to end, errors name the mismatch."""

from __future__ import annotations

import json

import pytest

from posenoise.cli import main


@pytest.fixture(scope="module")
def episodes(tmp_path_factory):
    d = tmp_path_factory.mktemp("semmap")
    assert main(["scenes", "make", "--count", "3", "--seed", "5", "--out", str(d / "scenes")]) == 0
    assert main(["tours", "make", "--scenes", str(d / "scenes"), "--short-count", "3", "--out", str(d / "tours")]) == 0
    common = ["--tours", str(d / "tours"), "--profile", "smoke", "--set", "qa.min_instance_pixels=3", "--quiet"]
    assert main(["memory", "build", *common, "--short", "--out", str(d / "short")]) == 0
    assert main(["memory", "build", *common, "--out", str(d / "full")]) == 0
    assert main(["memory", "build", *common, "--short", "--set", "memory.cell_size_m=0.2", "--out", str(d / "coarse")]) == 0
    return d


def test_semmap_train_and_eval_cli(episodes, capsys):
    d = episodes
    assert main(["semmap", "train", "--episodes", str(d / "short"), "--epochs", "2", "--profile", "smoke", "--quiet",
                 "--out", str(d / "model")]) == 0
    assert "val mIoU" in capsys.readouterr().out
    assert main(["semmap", "eval", "--model", str(d / "model"), "--episodes", str(d / "full"), "--out", str(d / "eval")]) == 0
    rows = json.loads((d / "eval/results.json").read_text())["rows"]
    assert [r["method"] for r in rows] == ["SMNet", "EgoSemSeg"]
    for r in rows:
        assert 0 <= r["miou"] <= 1 and 0 <= r["acc"] <= 1 and r["observed_cells"] > 0
    # oracle labels projected directly: EgoSemSeg is near exact on GT poses (errors: the topmost
    # surface seen from the side vs the GT's top-down one)
    assert rows[1]["acc"] > 0.8
    assert (d / "eval/semmap.png").stat().st_size > 1000
    assert main(["semmap", "eval", "--model", str(d / "model"), "--episodes", str(d / "coarse"), "--out", str(d / "e2")]) == 2
    err = capsys.readouterr().err
    assert "built at 0.2 m cells; the model expects 0.1 m" in err


def test_qa_train_and_eval_cli(episodes, capsys):
    d = episodes
    if not (d / "model/model.pt").is_file():
        assert main(["semmap", "train", "--episodes", str(d / "short"), "--epochs", "1", "--profile", "smoke", "--quiet",
                     "--out", str(d / "model")]) == 0
    common = ["--episodes", str(d / "short"), "--mapper", str(d / "model"), "--profile", "smoke", "--quiet"]
    assert main(["qa", "train", "--model", "lingunet", "--temporal", "--epochs", "1", *common, "--out", str(d / "qa")]) == 0
    assert "val IoU" in capsys.readouterr().out
    assert main(["qa", "eval", "--model", "lingunet", "--trained", str(d / "qa"), *common, "--out", str(d / "qe")]) == 0
    row = json.loads((d / "qe/results.json").read_text())["rows"][0]
    assert row["method"] == "LingUNet (temporal)" and row["questions"] > 0 and 0 <= row["pooled_iou"] <= 1
    assert main(["qa", "eval", "--model", "smnetdecoder", *common, "--out", str(d / "qs")]) == 0
    assert json.loads((d / "qs/results.json").read_text())["rows"][0]["method"] == "SMNetDecoder"
    # a model of another kind, and a baseline that has nothing to train: exit 2, one line
    assert main(["qa", "eval", "--model", "langonly", "--trained", str(d / "qa"), *common, "--out", str(d / "q2")]) == 2
    assert "a lingunet model, not langonly" in capsys.readouterr().err
    assert main(["qa", "train", "--model", "smnetdecoder", *common, "--out", str(d / "q3")]) == 2
    assert "needs no training" in capsys.readouterr().err
    # a category outside the 12: exit 2 naming the 12, before any work
    assert main(["qa", "eval", "--model", "smnetdecoder", "--category", "television", *common, "--out", str(d / "q4")]) == 2
    err = capsys.readouterr().err
    assert "unknown category 'television'" in err and "shelving" in err and not (d / "q4").exists()
    from posenoise.emqa.semmap_train import load_episodes

    asked = [q.category for ep in load_episodes(d / "short") for q in ep.questions]
    cat = max(set(asked), key=asked.count)
    assert main(["qa", "eval", "--model", "smnetdecoder", "--category", cat, *common, "--out", str(d / "q5")]) == 0
    row = json.loads((d / "q5/results.json").read_text())["rows"][0]
    assert row["categories"] == [cat] and row["questions"] == asked.count(cat)

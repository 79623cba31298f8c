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
    # the threshold-free score: above 0 whenever some answer cell is ranked (every question has one)
    assert 0 < row["ap"] <= 1 and 0 < row["pooled_ap"] <= 1 and "AP" in capsys.readouterr().out
    # and every score again in the egocentric pixel output space (memory build keeps it by default)
    assert all(0 <= row[f"pixel_{k}"] <= 1 for k in ("iou", "recall", "precision", "pooled_iou", "ap", "pooled_ap"))
    assert main(["qa", "eval", "--model", "smnetdecoder", *common, "--out", str(d / "qs")]) == 0
    assert json.loads((d / "qs/results.json").read_text())["rows"][0]["method"] == "SMNetDecoder"
    # EgoSemSeg answers as SMNetDecoder does, from the projected egocentric labels (no mapper): with
    # oracle labels on GT poses its map is near exact (semmap eval above), so it answers well
    assert main(["qa", "eval", "--model", "egosemseg", "--episodes", str(d / "short"), "--profile", "smoke", "--quiet",
                 "--out", str(d / "qg")]) == 0
    ego = json.loads((d / "qg/results.json").read_text())["rows"][0]
    smnet = json.loads((d / "qs/results.json").read_text())["rows"][0]
    assert ego["method"] == "EgoSemSeg" and ego["questions"] == smnet["questions"] and ego["iou"] > 0.2, ego
    # a model of another kind, and a baseline that has nothing to train: exit 2, one line
    assert main(["qa", "eval", "--model", "langonly", "--trained", str(d / "qa"), *common, "--out", str(d / "q2")]) == 2
    assert "a lingunet model, not langonly" in capsys.readouterr().err
    assert main(["qa", "train", "--model", "smnetdecoder", *common, "--out", str(d / "q3")]) == 2
    assert "need no training" in capsys.readouterr().err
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


def test_egobuffer_train_and_eval_cli_short_crops_and_whole_tours(episodes, capsys, tmp_path):
    d = episodes
    common = ["--profile", "smoke", "--quiet"]
    assert main(["qa", "train", "--model", "egobuffer-attn", "--epochs", "1", "--episodes", str(d / "short"), *common,
                 "--out", str(d / "eb")]) == 0  # no mapper: it reads the episodes' per-step volumes
    assert "val IoU" in capsys.readouterr().out
    for episodes_dir, out in (("short", "ebs"), ("full", "ebf")):  # the whole tours answered chunk by chunk
        assert main(["qa", "eval", "--model", "egobuffer-attn", "--trained", str(d / "eb"), "--episodes",
                     str(d / episodes_dir), *common, "--out", str(d / out)]) == 0
        row = json.loads((d / out / "results.json").read_text())["rows"][0]
        assert row["method"] == "EgoBuffer-Attn" and row["questions"] > 0 and 0 <= row["pooled_iou"] <= 1
    assert json.loads((d / "ebs/results.json").read_text())["paper"]["EgoBuffer-Attn"] == 2.18
    # bad input: crops of another size, episodes without volumes, whole houses to train on, no mapper for LingUNet
    one = ["memory", "build", "--tours", str(d / "tours"), "--profile", "smoke", "--short", "--limit", "1", "--quiet"]
    assert main([*one, "--set", "memory.crop_cells=40", "--out", str(tmp_path / "c40")]) == 0
    for side, name in (("0", "bare"), ("8", "s8")):
        assert main([*one, "--step-side", side, "--pixel-stride", "0", "--out", str(tmp_path / name)]) == 0
    capsys.readouterr()
    for argv, msg in (
            (["eval", "--trained", str(d / "eb"), "--episodes", str(tmp_path / "c40")],
             "decodes 32 x 32 cells; asked for 40 x 40"),
            (["eval", "--trained", str(d / "eb"), "--episodes", str(tmp_path / "bare")],
             "keeps no per-step volumes, which the EgoBuffer models read"),
            (["eval", "--trained", str(d / "eb"), "--episodes", str(tmp_path / "s8")],
             "trained on 16 x 16 per-step volumes; episode"),
            (["train", "--episodes", str(d / "full")], "is a whole house; the EgoBuffer models train on short-tour crops"),
            (["train", "--episodes", str(d / "short"), "--temporal"], "reads no temporal bits")):
        assert main(["qa", argv[0], "--model", "egobuffer-attn", *argv[1:], *common, "--out", str(tmp_path / "x")]) == 2
        err = capsys.readouterr().err
        assert msg in err and len(err.strip().splitlines()) == 1, err
        assert not (tmp_path / "x").exists()  # refused before anything is written
    assert main(["qa", "train", "--model", "lingunet", "--episodes", str(d / "short"), *common, "--out",
                 str(tmp_path / "y")]) == 2
    assert "give --mapper" in capsys.readouterr().err

"""The simulator's CLI: scenes make, tours make, sim preview, sim bench, and their user errors."""

from __future__ import annotations

import json

import pytest

from posenoise.cli import main


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    root = tmp_path_factory.mktemp("sim")
    assert main(["scenes", "make", "--count", "2", "--seed", "5", "--out", str(root / "scenes")]) == 0
    assert main(["tours", "make", "--scenes", str(root / "scenes"), "--spec", "emqa", "--short-count", "3",
                 "--out", str(root / "tours")]) == 0
    return root


def test_scenes_and_tours_make(made):
    scenes = json.loads((made / "scenes" / "results.json").read_text())
    assert scenes["experiment"] == "scenes_make" and [r["scene_id"] for r in scenes["rows"]] == ["house_0000", "house_0001"]
    assert all(3 <= r["rooms"] <= 8 for r in scenes["rows"])
    tours = json.loads((made / "tours" / "results.json").read_text())
    for row in tours["rows"]:
        assert row["rooms_visited"] == row["rooms"] and row["short_tours"] == 3
        assert (made / "tours" / f"{row['tour_id']}.npz").is_file()
    assert len(list((made / "tours" / "short").glob("*.json"))) == 6


def test_same_seed_same_files(made, tmp_path):
    assert main(["scenes", "make", "--count", "2", "--seed", "5", "--out", str(tmp_path / "again")]) == 0
    for name in ("house_0000.ply", "house_0000.json", "house_0001.ply"):
        assert (tmp_path / "again" / name).read_bytes() == (made / "scenes" / name).read_bytes()


def test_preview(made, tmp_path, capsys):
    out = tmp_path / "preview.png"
    tour = made / "tours" / "house_0000_tour.json"
    assert main(["sim", "preview", str(made / "scenes" / "house_0000.json"), "--tour", str(tour), "--size", "48",
                 "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 20_000


def test_bench_json(capsys):
    assert main(["sim", "bench", "--size", "32", "--frames", "20", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert {"render_fps", "raycast_fps", "ratio"} <= set(result)
    assert result["render_fps"] > 0 and 0 < result["ratio"]


@pytest.mark.parametrize(
    "argv, message",
    [
        (["sim", "preview", "{root}/nope.json", "--out", "{tmp}/p.png"], "nope.json: scene file not found"),
        (["sim", "preview", "{corrupt}", "--out", "{tmp}/p.png"], "{corrupt_name}"),
        (["tours", "make", "--scenes", "{root}/scenes", "--spec", "fast", "--out", "{tmp}/t"], "unknown action spec 'fast'"),
        (["tours", "make", "--scenes", "{tmp}", "--out", "{tmp}/t"], "no scene files"),
        (["sim", "bench", "--size", "0"], "size"),
        (["sim", "preview", "{root}/scenes/house_0000.json", "--size", "-4", "--out", "{tmp}/p.png"], "size"),
        (["scenes", "make", "--count", "0", "--out", "{tmp}/s"], "--count must be >= 1"),
    ],
)
def test_user_errors_exit_2(made, tmp_path, capsys, argv, message):
    corrupt = tmp_path / "broken" / "house_0000.json"
    corrupt.parent.mkdir()
    corrupt.write_text((made / "scenes" / "house_0000.json").read_text())
    ply = (made / "scenes" / "house_0000.ply").read_bytes()
    corrupt.with_suffix(".ply").write_bytes(ply[: len(ply) // 2])
    fill = dict(root=made, tmp=tmp_path, corrupt=corrupt, corrupt_name=corrupt.with_suffix(".ply").name)
    args = [a.format(**fill) for a in argv]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("posenoise: error:") and len(err.splitlines()) == 1
    assert message.format(**fill) in err
    assert not (tmp_path / "t" / "results.json").exists()


def test_tours_are_reproducible_and_force_follows_the_scene_list(made, tmp_path):
    assert main(["tours", "make", "--scenes", str(made / "scenes"), "--short-count", "3",
                 "--out", str(tmp_path / "again")]) == 0
    for name in ("house_0000_tour.npz", "house_0000_tour.json", "house_0001_tour.npz"):
        assert (tmp_path / "again" / name).read_bytes() == (made / "tours" / name).read_bytes()
    # A forced re-run with fewer scenes: tours are made only for the scenes of that run.
    scenes = tmp_path / "scenes"
    assert main(["scenes", "make", "--count", "2", "--seed", "1", "--out", str(scenes)]) == 0
    assert main(["scenes", "make", "--count", "1", "--seed", "1", "--out", str(scenes), "--force"]) == 0
    assert main(["tours", "make", "--scenes", str(scenes), "--short-count", "0", "--out", str(tmp_path / "t")]) == 0
    rows = json.loads((tmp_path / "t" / "results.json").read_text())["rows"]
    assert [r["scene_id"] for r in rows] == ["house_0000"]


@pytest.mark.parametrize("argv, message", [
    (["scenes", "make", "--count", "1", "--seed", "-1"], "--seed must be >= 0"),
    (["tours", "make", "--seed", "-1"], "--seed must be >= 0"),
    (["tours", "make", "--short-count", "-1"], "--short-count must be >= 0"),
    (["tours", "make", "--short-length", "1"], "--short-length >= 2"),
])
def test_bad_numbers_exit_2_before_writing(made, tmp_path, capsys, argv, message):
    extra = ["--scenes", str(made / "scenes")] if argv[0] == "tours" else []
    assert main(argv + extra + ["--out", str(tmp_path / "o")]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_preview_with_sensor_noise(made, tmp_path, capsys, noise_data_dir, monkeypatch):
    monkeypatch.setenv("POSENOISE_REDWOOD_TABLE", str(noise_data_dir / "redwood-depth-dist-model.npy"))
    scene = str(made / "scenes" / "house_0000.json")
    out = tmp_path / "noisy.png"
    assert main(["sim", "preview", scene, "--size", "32", "--rgb-noise", "gaussian", "--depth-noise", "redwood",
                 "--out", str(out)]) == 0
    assert out.read_bytes()[:4] == b"\x89PNG"
    assert main(["sim", "preview", scene, "--rgb-noise", "blur", "--out", str(tmp_path / "x.png")]) == 2
    assert "unknown RGB noise model 'blur'" in capsys.readouterr().err

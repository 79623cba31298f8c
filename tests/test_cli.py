"""The `posenoise` CLI: JSON output, the figures of the issue, run directories, user errors (exit 2)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from posenoise.cli import main

REF = "fr2_desk_groundtruth.txt"
EST = "fr2_desk_ORB.txt"
KEYS = ["rmse", "mean", "median", "std", "min", "max", "pairs"]


def run_json(capsys, *argv):
    assert main(list(argv)) == 0
    return json.loads(capsys.readouterr().out)


def test_ape_json_figures(capsys, traj_dir):
    se3 = run_json(capsys, "traj", "ape", str(traj_dir / REF), str(traj_dir / EST), "--align", "se3", "--json")
    assert list(se3) == KEYS
    assert round(se3["rmse"], 6) == 0.008119 and se3["pairs"] == 2174
    sim3 = run_json(capsys, "traj", "ape", str(traj_dir / REF), str(traj_dir / EST), "--align", "sim3", "--json")
    assert round(sim3["rmse"], 6) == 0.006123
    fr1 = run_json(capsys, "traj", "ape", str(traj_dir / "freiburg1_xyz-groundtruth.txt"),
                   str(traj_dir / "freiburg1_xyz-rgbdslam.txt"), "--align", "se3", "--json")
    assert round(fr1["rmse"], 6) == 0.013470


def test_rpe_json_figures(capsys, traj_dir):
    d1 = run_json(capsys, "traj", "rpe", str(traj_dir / REF), str(traj_dir / EST), "--json")
    assert list(d1) == KEYS and round(d1["rmse"], 6) == 0.003490
    d10 = run_json(capsys, "traj", "rpe", str(traj_dir / "freiburg1_xyz-groundtruth.txt"),
                   str(traj_dir / "freiburg1_xyz-rgbdslam.txt"), "--delta", "10", "--unit", "frames", "--json")
    assert round(d10["rmse"], 6) == 0.014610
    metres = run_json(capsys, "traj", "rpe", str(traj_dir / REF), str(traj_dir / EST), "--delta", "0.5",
                      "--unit", "meters", "--align", "se3", "--json")
    assert metres["pairs"] > 10


def test_max_diff_changes_the_association(capsys, traj_dir):
    tight = run_json(capsys, "traj", "ape", str(traj_dir / REF), str(traj_dir / EST), "--max-diff", "0.001",
                     "--json")
    assert 0 < tight["pairs"] < 2174


def test_human_output(capsys, traj_dir):
    assert main(["traj", "ape", str(traj_dir / REF), str(traj_dir / EST), "--align", "sim3"]) == 0
    out = capsys.readouterr().out
    assert "2174 pairs" in out and "rmse    0.006123" in out and "scale" in out


def test_kitti_format(capsys, tmp_path, traj_dir):
    from posenoise.geometry import read_tum, write_kitti

    traj = read_tum(traj_dir / "freiburg1_rpy-dvo_first100.txt")
    write_kitti(tmp_path / "a.txt", traj)
    write_kitti(tmp_path / "b.txt", traj)
    res = run_json(capsys, "traj", "ape", str(tmp_path / "a.txt"), str(tmp_path / "b.txt"), "--format", "kitti",
                   "--json")
    assert res["pairs"] == 100 and res["max"] == 0.0
    write_kitti(tmp_path / "c.txt", traj.subset(range(50)))
    assert main(["traj", "ape", str(tmp_path / "a.txt"), str(tmp_path / "c.txt"), "--format", "kitti"]) == 2
    assert "as many poses" in capsys.readouterr().err


def test_out_dir_and_no_overwrite(capsys, tmp_path, traj_dir):
    out = tmp_path / "ape"
    args = ["traj", "ape", str(traj_dir / REF), str(traj_dir / EST), "--align", "se3", "--out", str(out)]
    assert main(args) == 0
    results = json.loads((out / "results.json").read_text())
    assert results["experiment"] == "traj_ape"
    assert round(results["rows"][0]["rmse"], 6) == 0.008119
    assert {"config.yaml", "results.json", "ape.csv", "ape.png"} <= {p.name for p in out.iterdir()}
    assert len((out / "ape.csv").read_text().splitlines()) == 2175
    before = (out / "results.json").read_bytes()
    capsys.readouterr()
    # A second run into the same --out refuses and keeps the first results.
    assert main(args[:-2] + ["--align", "sim3", "--out", str(out)]) == 2
    assert "--force" in capsys.readouterr().err
    assert (out / "results.json").read_bytes() == before
    assert main(args + ["--force"]) == 0


@pytest.mark.parametrize(
    "content, message",
    [("1.0 0 0 0 0 0 1\n", "bad.txt:1: expected 8 values"), ("1.0 0 0 0 0 0 0 one\n", "'one' is not a number")],
)
def test_bad_file_exits_2_with_one_line(capsys, tmp_path, traj_dir, content, message):
    bad = tmp_path / "bad.txt"
    bad.write_text(content)
    assert main(["traj", "ape", str(traj_dir / REF), str(bad)]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1


def test_no_common_timestamps_exit_2(capsys, tmp_path, traj_dir):
    far = tmp_path / "far.txt"
    far.write_text("5.0 0 0 0 0 0 0 1\n")
    assert main(["traj", "rpe", str(traj_dir / REF), str(far)]) == 2
    assert "no matching timestamps" in capsys.readouterr().err


def test_console_script_exit_status_and_help(tmp_path, traj_dir):
    exe = shutil.which("posenoise", path=str(Path(sys.executable).parent))
    assert exe, "the posenoise console script is not installed beside this Python"
    proc = subprocess.run([exe, "traj", "ape", str(tmp_path / "missing.txt"), str(traj_dir / EST)],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [f"posenoise: error: {tmp_path / 'missing.txt'}: no such trajectory file"]
    assert "Traceback" not in proc.stderr
    help_proc = subprocess.run([exe, "--help"], capture_output=True, text=True)
    assert help_proc.returncode == 0 and "traj" in help_proc.stdout
    bad_opt = subprocess.run([exe, "traj", "ape", "a", "b", "--align", "sim2"], capture_output=True, text=True)
    assert bad_opt.returncode == 2 and "invalid choice" in bad_opt.stderr


def test_demo(capsys, tmp_path, data_dir):
    out = tmp_path / "demo"
    assert main(["traj", "demo", "--data", str(data_dir), "--out", str(out), "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert len(rows) == 15
    assert all(r["abs_diff_vs_evo"] < 1e-9 and r["pairs"] == r["evo_pairs"] for r in rows)
    se3 = next(r for r in rows if r["sequence"] == "fr2_desk_ORB" and r["metric"] == "ape" and r["align"] == "se3")
    assert round(se3["rmse"], 6) == 0.008119
    results = json.loads((out / "results.json").read_text())
    assert results["experiment"] == "traj_demo" and len(results["rows"]) == 15
    assert (out / "ape_se3_fr2_desk_ORB.png").stat().st_size > 10_000
    assert main(["traj", "demo", "--data", str(tmp_path / "nowhere"), "--out", str(tmp_path / "x")]) == 2
    assert "missing trajectory files" in capsys.readouterr().err


def test_config_show(capsys):
    assert main(["config", "show", "--profile", "smoke", "--set", "vo.epochs=3"]) == 0
    out = capsys.readouterr().out
    assert "profile: smoke" in out and "epochs: 3" in out
    assert main(["config", "show", "--set", "vo.epochs=many"]) == 2
    assert "vo.epochs must be of type int" in capsys.readouterr().err

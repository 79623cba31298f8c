"""EuRoC MAV ground truth (``--format euroc``): evo's reader as reference, APE/RPE against evo, bad files.

The EuRoC CSV is written here from a shipped TUM ground truth (fr1/xyz) in the layout of the EuRoC MAV
dataset's ``state_groundtruth_estimate0/data.csv`` (Burri et al., IJRR 2016): integer nanosecond
timestamps, the quaternion w first, then velocity and IMU-bias columns (17 in all). The estimate is the
shipped RGBDSLAM estimate of the same sequence, a TUM file, as in ``evo_ape euroc``.
"""

from __future__ import annotations

import json
from decimal import Decimal
from pathlib import Path

import numpy as np
import pytest
from evo.core import metrics as evo_metrics
from evo.core import sync
from evo.tools import file_interface

from posenoise import geometry as g
from posenoise.cli import main

GT = "freiburg1_xyz-groundtruth.txt"
EST = "freiburg1_xyz-rgbdslam.txt"
HEADER = ("#timestamp [ns],p_RS_R_x [m],p_RS_R_y [m],p_RS_R_z [m],q_RS_w [],q_RS_x [],q_RS_y [],q_RS_z [],"
          "v_RS_R_x [m s^-1],v_RS_R_y [m s^-1],v_RS_R_z [m s^-1],b_w_RS_S_x [rad s^-1],b_w_RS_S_y [rad s^-1],"
          "b_w_RS_S_z [rad s^-1],b_a_RS_S_x [m s^-2],b_a_RS_S_y [m s^-2],b_a_RS_S_z [m s^-2]")
ROW = "1403636579758555392,4.688,-1.786,0.783,0.534,-0.153,-0.827,-0.082," + ",".join(["0.1"] * 9)


def euroc_rows_from_tum(tum_path: Path) -> list[str]:
    """The TUM file's poses as EuRoC rows: exact integer ns (from the decimal text), ``qw qx qy qz``, and
    nine velocity / bias values (not read by evo or posenoise; distinct so that a column shift shows)."""
    rows = []
    for i, line in enumerate(tum_path.read_text().splitlines()):
        if not line.strip() or line.startswith("#"):
            continue
        t, x, y, z, qx, qy, qz, qw = line.split()
        extra = [f"{0.001 * (i % 97) + k:.4f}" for k in range(9)]
        rows.append(",".join([str(int(Decimal(t) * 10**9)), x, y, z, qw, qx, qy, qz, *extra]))
    return rows


@pytest.fixture(scope="module")
def euroc_gt(tmp_path_factory, traj_dir) -> Path:
    path = tmp_path_factory.mktemp("euroc") / "data.csv"
    path.write_text("\n".join([HEADER, *euroc_rows_from_tum(traj_dir / GT)]) + "\n")
    return path


def evo_rmse(gt_csv: Path, est_tum: Path, metric: str, align: str = "none", delta: int = 1) -> tuple[float, int]:
    """RMSE and pair count of ``evo_ape euroc`` / ``evo_rpe euroc`` (translation part, max_diff 0.01)."""
    ref = file_interface.read_euroc_csv_trajectory(str(gt_csv))
    est = file_interface.read_tum_trajectory_file(str(est_tum))
    ref, est = sync.associate_trajectories(ref, est, max_diff=0.01)
    if align != "none":
        est.align(ref, correct_scale=align == "sim3")
    relation = evo_metrics.PoseRelation.translation_part
    if metric == "ape":
        m = evo_metrics.APE(relation)
    else:
        m = evo_metrics.RPE(relation, delta, evo_metrics.Unit.frames, all_pairs=False)
    m.process_data((ref, est))
    return float(m.get_statistic(evo_metrics.StatisticsType.rmse)), int(np.asarray(m.error).size)


def run_json(capsys, *argv: str) -> dict:
    assert main(list(argv)) == 0
    return json.loads(capsys.readouterr().out)


def test_read_euroc_matches_evo_and_the_tum_source(euroc_gt, traj_dir):
    ours = g.read_euroc(euroc_gt)
    ref = file_interface.read_euroc_csv_trajectory(str(euroc_gt))
    assert len(ours) == ref.num_poses == 3000 and ours.name == "data.csv"
    np.testing.assert_array_equal(ours.timestamps, ref.timestamps)  # float(ns) / 1e9, as evo
    np.testing.assert_allclose(ours.poses, np.array(ref.poses_se3), atol=1e-12)
    tum = g.read_tum(traj_dir / GT)
    np.testing.assert_array_equal(ours.poses, tum.poses)
    np.testing.assert_allclose(ours.timestamps, tum.timestamps, rtol=0, atol=1e-6)
    assert g.read_trajectory(euroc_gt, fmt="euroc").poses.shape == (3000, 4, 4)


def test_read_euroc_columns(tmp_path):
    # A 90 degree turn about z: q_RS_w = cos 45, q_RS_z = sin 45 (w first); R maps x to y.
    s = np.sqrt(0.5)
    path = tmp_path / "data.csv"
    path.write_text(f"{HEADER}\n1403636579758555392, 1.5, -2.0, 0.25, {s}, 0, 0, {s}" + ", 0" * 9 + "\n")
    traj = g.read_euroc(path)
    assert traj.timestamps[0] == 1403636579758555392 / 1e9
    np.testing.assert_array_equal(traj.positions[0], [1.5, -2.0, 0.25])
    np.testing.assert_allclose(traj.rotations[0] @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    # evo's check: 8 values (the pose columns of the 17) are enough.
    path.write_text(f"{HEADER}\n" + ",".join(ROW.split(",")[:8]) + "\n")
    assert len(g.read_euroc(path)) == 1 == file_interface.read_euroc_csv_trajectory(str(path)).num_poses


@pytest.mark.parametrize("align", ["none", "se3", "sim3"])
def test_cli_ape_euroc_matches_evo(capsys, euroc_gt, traj_dir, align):
    res = run_json(capsys, "traj", "ape", str(euroc_gt), str(traj_dir / EST), "--format", "euroc", "--align", align,
                   "--json")
    rmse, pairs = evo_rmse(euroc_gt, traj_dir / EST, "ape", align)
    assert res["pairs"] == pairs > 700
    assert abs(res["rmse"] - rmse) < 1e-9


@pytest.mark.parametrize("delta", [1, 10])
def test_cli_rpe_euroc_matches_evo(capsys, euroc_gt, traj_dir, delta):
    res = run_json(capsys, "traj", "rpe", str(euroc_gt), str(traj_dir / EST), "--format", "euroc", "--delta",
                   str(delta), "--json")
    rmse, pairs = evo_rmse(euroc_gt, traj_dir / EST, "rpe", delta=delta)
    assert res["pairs"] == pairs > 50
    assert abs(res["rmse"] - rmse) < 1e-9


def test_euroc_reference_gives_the_tum_figures(capsys, euroc_gt, traj_dir):
    # Same poses, timestamps within a microsecond: the same association and error as the TUM ground truth.
    euroc = run_json(capsys, "traj", "ape", str(euroc_gt), str(traj_dir / EST), "--format", "euroc", "--align", "se3",
                     "--json")
    tum = run_json(capsys, "traj", "ape", str(traj_dir / GT), str(traj_dir / EST), "--align", "se3", "--json")
    assert euroc["pairs"] == tum["pairs"] and abs(euroc["rmse"] - tum["rmse"]) < 1e-9
    assert round(euroc["rmse"], 6) == 0.013470


def one_error_line(capsys, *argv: str) -> str:
    assert main(list(argv)) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("posenoise: error: ")
    return err


@pytest.mark.parametrize(
    "row, message",
    [
        (",".join(ROW.split(",")[:16]), "expected 17, as the first row"),  # a value missing
        (",".join(ROW.split(",")[:7]), "expected 17, as the first row"),
        (ROW.replace("4.688", "4.688x"), "'4.688x' is not a number"),
        (ROW + ",", "expected 17, as the first row"),  # a trailing comma (evo: "no trailing delimiter")
        (ROW.replace(",", " "), "expected 17, as the first row"),
    ],
)
def test_malformed_euroc_row_exits_2_naming_file_and_line(capsys, tmp_path, traj_dir, row, message):
    bad = tmp_path / "data.csv"
    bad.write_text("\n".join([HEADER, ROW, ROW, row, ROW]) + "\n")
    err = one_error_line(capsys, "traj", "ape", str(bad), str(traj_dir / EST), "--format", "euroc")
    assert f"{bad}:4:" in err and message in err and "tum, kitti, euroc" in err
    with pytest.raises(g.TrajectoryFileError, match=message):
        g.read_euroc(bad)
    with pytest.raises(file_interface.FileInterfaceException):  # evo refuses these files as well
        file_interface.read_euroc_csv_trajectory(str(bad))


def test_euroc_first_row_too_short_and_empty(tmp_path):
    bad = tmp_path / "data.csv"
    bad.write_text(HEADER + "\n1403636579758555392,1,2,3\n")
    with pytest.raises(g.TrajectoryFileError, match=r"data.csv:2: expected at least 8 comma-separated values"):
        g.read_euroc(bad)
    bad.write_text(HEADER + "\n")
    with pytest.raises(g.TrajectoryFileError, match="no poses"):
        g.read_euroc(bad)
    bad.write_text(HEADER + "\n" + ROW.replace("0.534,-0.153,-0.827,-0.082", "0,0,0,0") + "\n")
    with pytest.raises(g.TrajectoryFileError, match="data.csv:2: the quaternion .* is zero"):
        g.read_euroc(bad)


def test_tum_file_given_as_euroc_exits_2_naming_the_formats(capsys, traj_dir):
    err = one_error_line(capsys, "traj", "ape", str(traj_dir / GT), str(traj_dir / EST), "--format", "euroc")
    assert f"{traj_dir / GT}:4:" in err and "got 1" in err
    assert "trajectory formats: tum, kitti, euroc" in err and "--" not in err.split("error: ", 1)[1]


def test_euroc_csv_given_as_tum_exits_2_naming_the_formats(capsys, euroc_gt, traj_dir):
    err = one_error_line(capsys, "traj", "ape", str(euroc_gt), str(traj_dir / EST))
    assert f"{euroc_gt}:2: expected 8 values" in err and "got 17" in err and "tum, kitti, euroc" in err
    # With --format euroc, EST is TUM (evo's euroc mode): a second EuRoC CSV is refused, naming it.
    err = one_error_line(capsys, "traj", "rpe", str(euroc_gt), str(euroc_gt), "--format", "euroc")
    assert f"{euroc_gt}:2: expected 8 values" in err and "tum, kitti, euroc" in err

"""TUM and KITTI readers/writers: real files, evo's reader as reference, round trips, bad lines."""

from __future__ import annotations

import numpy as np
import pytest
from evo.tools import file_interface
from scipy.spatial.transform import Rotation

from posenoise import geometry as g


def test_read_tum_matches_evo(traj_dir):
    for name in ("fr2_desk_groundtruth.txt", "fr2_desk_ORB.txt", "freiburg1_xyz-rgbdslam.txt"):
        ours = g.read_tum(traj_dir / name)
        ref = file_interface.read_tum_trajectory_file(str(traj_dir / name))
        assert len(ours) == ref.num_poses
        assert ours.name == name
        np.testing.assert_array_equal(ours.timestamps, ref.timestamps)
        np.testing.assert_allclose(ours.poses, np.array(ref.poses_se3), atol=1e-12)


def test_read_tum_first_pose(traj_dir):
    traj = g.read_tum(traj_dir / "fr2_desk_groundtruth.txt")
    # First data line (line 4): 1311868163.8697 -0.1357 -1.4217 1.4764 0.6453 -0.5498 0.3363 -0.4101
    assert traj.timestamps[0] == 1311868163.8697
    np.testing.assert_allclose(traj.positions[0], [-0.1357, -1.4217, 1.4764])
    q = np.array([0.6453, -0.5498, 0.3363, -0.4101])
    np.testing.assert_allclose(traj.rotations[0], Rotation.from_quat(q / np.linalg.norm(q)).as_matrix(), atol=1e-12)


def test_tum_round_trip_is_exact(tmp_path, traj_dir):
    traj = g.read_tum(traj_dir / "freiburg1_xyz-rgbdslam.txt")
    path = g.write_tum(tmp_path / "out.txt", traj)
    back = g.read_tum(path)
    np.testing.assert_array_equal(back.timestamps, traj.timestamps)
    np.testing.assert_allclose(back.poses, traj.poses, atol=1e-15)
    # evo reads what we write.
    evo_traj = file_interface.read_tum_trajectory_file(str(path))
    np.testing.assert_allclose(np.array(evo_traj.poses_se3), traj.poses, atol=1e-12)
    assert [p.name for p in tmp_path.iterdir()] == ["out.txt"]  # no temporary file left behind


def test_kitti_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    poses = g.se3(Rotation.random(20, random_state=1).as_matrix(), rng.normal(size=(20, 3)))
    traj = g.Trajectory(np.arange(20.0), poses)
    path = g.write_kitti(tmp_path / "poses.txt", traj)
    back = g.read_kitti(path)
    np.testing.assert_array_equal(back.poses, poses)
    np.testing.assert_array_equal(back.timestamps, np.arange(20.0))
    evo_path = file_interface.read_kitti_poses_file(str(path))
    np.testing.assert_allclose(np.array(evo_path.poses_se3), poses, atol=1e-15)
    assert g.read_trajectory(path, fmt="kitti").poses.shape == (20, 4, 4)


GOOD = "1.0 0 0 0 0 0 0 1\n"


@pytest.mark.parametrize(
    "content, lineno, message",
    [
        ("# header\n" + GOOD + "2.0 0 0 0 0 0 1\n", 3, "expected 8 values"),
        (GOOD + GOOD + "3.0 0 0 x 0 0 0 1\n", 3, "'x' is not a number"),
        (GOOD + "2.0 0 0 0 0 0 0 1 9\n", 2, "got 9"),
        ("2.0 0 0 nan 0 0 0 1\n", 1, "finite"),
        (GOOD + "\n\n2.0 0 0 0 0 0 0 0\n", 4, "quaternion"),
    ],
)
def test_tum_malformed_lines_name_file_and_line(tmp_path, content, lineno, message):
    path = tmp_path / "bad.txt"
    path.write_text(content)
    with pytest.raises(g.TrajectoryFileError, match=message) as info:
        g.read_tum(path)
    assert f"{path}:{lineno}:" in str(info.value)


def test_tum_missing_and_empty_files(tmp_path):
    with pytest.raises(g.TrajectoryFileError, match="no such trajectory file"):
        g.read_tum(tmp_path / "missing.txt")
    (tmp_path / "empty.txt").write_text("# only a comment\n\n")
    with pytest.raises(g.TrajectoryFileError, match="no poses"):
        g.read_tum(tmp_path / "empty.txt")
    with pytest.raises(g.TrajectoryFileError, match="not a number|cannot read"):
        (tmp_path / "binary.txt").write_bytes(b"\xff\xfe\x00\x01")
        g.read_tum(tmp_path / "binary.txt")


def test_tum_accepts_tabs_commas_and_bom(tmp_path):
    path = tmp_path / "mixed.txt"
    path.write_bytes("\ufeff1.0\t0,0 0 0 0 0 1\n".encode("utf-8"))
    assert len(g.read_tum(path)) == 1


def test_kitti_malformed(tmp_path):
    path = tmp_path / "bad.txt"
    path.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1\n")
    with pytest.raises(g.TrajectoryFileError, match=r"bad.txt:2: expected 12 values"):
        g.read_kitti(path)
    path.write_text("2 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(g.TrajectoryFileError, match=r"bad.txt:1: the 3x3 block is not a rotation"):
        g.read_kitti(path)
    with pytest.raises(g.TrajectoryFileError, match="unknown trajectory format"):
        g.read_trajectory(path, fmt="bag")


def test_write_replaces_atomically(tmp_path, traj_dir, monkeypatch):
    target = tmp_path / "traj.txt"
    target.write_text("old content\n")
    traj = g.read_tum(traj_dir / "freiburg1_rpy-dvo_first100.txt")
    g.write_tum(target, traj)
    assert len(g.read_tum(target)) == 100
    # A write that fails before the rename leaves the old file intact and no temporary file.
    import posenoise._io as io_mod

    def failing_replace(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(io_mod.os, "replace", failing_replace)
    with pytest.raises(OSError, match="disk full"):
        g.write_tum(target, traj.subset([0]))
    monkeypatch.undo()
    assert len(g.read_tum(target)) == 100
    assert [p.name for p in tmp_path.iterdir()] == ["traj.txt"]

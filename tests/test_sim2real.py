"""posenoise sim2real on the 30 shared fr1_rpy frames: odometry rows against motion capture, the
frame adaptation for sim-trained models, the noisy poses, the real-frame memories and the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from posenoise.cli import main
from posenoise.datasets import tum
from posenoise.datasets.agent import Action
from posenoise.geometry import camera_motions, chain, lift_planar, se3_inverse
from posenoise.noise.actuation import LoCoBotNoise
from posenoise.noise.poses import independent_noise_se3
from posenoise.sim2real.frames import Sim2RealError, adapt_frames
from posenoise.sim2real.odometry import oracle_actions, trajectory_row

KEYS = ("method", "ate_rmse", "rpe_trans", "rpe_rot_deg", "end_rot_err_deg")


def _models(root, hw=(32, 32)):
    from posenoise.emqa.features import EgoEncoder, save_ego_model
    from posenoise.emqa.semmap import SemanticMapper
    from posenoise.emqa.semmap_train import save_mapper
    from posenoise.vo.checkpoints import save_model
    from posenoise.vo.model import VOModel

    torch.manual_seed(0)
    for a in ("forward", "left", "right"):
        save_model(VOModel(hw), root / "vo" / a / "model.pt", action=a, spec="emqa")
    save_ego_model(EgoEncoder(8, base_width=8), root / "ego" / "model.pt", image_hw=hw, epochs=0)
    save_mapper(SemanticMapper(8, 8, update="mean", cell_size_m=0.02), root / "mapper" / "model.pt", 0)
    return root


@pytest.fixture(scope="module")
def rpy(data_dir):
    return data_dir / "tum" / "fr1_rpy_first30"


@pytest.fixture(scope="module")
def run(rpy, data_dir, tmp_path_factory):
    """One CLI run on every frame, no blur filter (the issue's setting), with every method."""
    root = _models(tmp_path_factory.mktemp("models"))
    out = tmp_path_factory.mktemp("s2r") / "out"
    rc = main(["sim2real", "--tum", str(rpy), "--every", "1", "--blur", "0", "--out", str(out),
               "--vo", str(root / "vo"), "--dvo", str(data_dir / "trajectories" / "freiburg1_rpy-dvo_first100.txt"),
               "--ego", str(root / "ego"), "--mapper", str(root / "mapper")])
    assert rc == 0
    return out, json.loads((out / "results.json").read_text())


def _row(doc, method):
    return next(r for r in doc["rows"] if r["method"] == method)


def test_rows_one_per_method_with_the_keys(run):
    _, doc = run
    methods = [r["method"] for r in doc["rows"]]
    assert methods == ["Open3D RGB-D odometry", "learned VO (focal)", "learned VO (stretch)",
                       "DVO (shipped estimate)", "zero motion"]
    for r in doc["rows"]:
        assert all(k in r for k in KEYS) and all(np.isfinite(r[k]) for k in KEYS[1:])
        assert r["frames"] == 30
    assert doc["preprocessing"]["kept"] == 30 and doc["preprocessing"]["blur"]["dropped"] == []


def test_open3d_reaches_the_issue_bounds(run):
    o3d = _row(run[1], "Open3D RGB-D odometry")
    assert o3d["rpe_rot_deg"] < 0.8  # measured 0.56
    assert o3d["end_rot_err_deg"] < 5  # measured 3.3
    assert o3d["ate_rmse"] < 0.05  # measured 0.014
    assert o3d["failures"] == 0


def test_zero_motion_and_dvo_reference(run, rpy):
    from scipy.spatial.transform import Rotation

    zero = _row(run[1], "zero motion")
    # Zero motion estimates every pose as the first one, P_t = G_0: its row in closed form from the
    # ground truth (read by the TUM reader; the maths here in numpy / scipy, not the code under test).
    gt = tum.load_sequence(rpy).poses  # the run keeps every frame (--every 1 --blur 0)
    assert zero["frames"] == len(gt) == 30
    pos = gt[:, :3, 3]
    # ATE (SE(3) alignment): a rigid map takes the one estimated point to one point c, and the RMSE
    # is least at c = the GT's centroid: the ATE is the GT positions' RMS spread about their centroid
    ate = np.sqrt(np.mean(np.sum((pos - pos.mean(axis=0)) ** 2, axis=1)))
    # end error (G_0^-1 G_N)^-1 (P_0^-1 P_N) = (G_0^-1 G_N)^-1: the true first-to-last motion, undone,
    # so its angle is the rotation between the first and last true poses
    first_to_last = np.linalg.inv(gt[0]) @ gt[-1]
    end_rot_deg = np.degrees(Rotation.from_matrix(first_to_last[:3, :3]).magnitude())
    # RPE over consecutive frames: each error is a true step undone, as large as the step
    steps = np.linalg.inv(gt[:-1]) @ gt[1:]
    rpe_trans = np.sqrt(np.mean(np.sum(steps[:, :3, 3] ** 2, axis=1)))
    rpe_rot_deg = np.sqrt(np.mean(np.degrees(Rotation.from_matrix(steps[:, :3, :3]).magnitude()) ** 2))
    assert zero["ate_rmse"] == pytest.approx(ate, rel=1e-9)
    assert zero["end_rot_err_deg"] == pytest.approx(end_rot_deg, rel=1e-9)
    assert zero["end_trans_err_m"] == pytest.approx(np.linalg.norm(first_to_last[:3, 3]), rel=1e-9)
    assert zero["rpe_trans"] == pytest.approx(rpe_trans, rel=1e-9)
    assert zero["rpe_rot_deg"] == pytest.approx(rpe_rot_deg, rel=1e-9)
    dvo = _row(run[1], "DVO (shipped estimate)")
    assert dvo["rpe_rot_deg"] < 0.8 and dvo["end_rot_err_deg"] < 5 and dvo["ate_rmse"] < zero["ate_rmse"]


def test_pngs_and_memory_stats(run):
    out, doc = run
    for name in ("trajectories", "memory_gt", "memory_noise1x", "semmap_gt", "semmap_noise1x"):
        assert (out / f"{name}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    m = doc["memory"]
    assert m["semantic_map"] == "built"
    assert 0.4 < m["observed_iou"] < 0.95 and m["observed_cells_GT"] > 1000  # measured 0.685
    assert 0.01 < m["noisy_position_error_m"]["mean"] < 0.3
    assert doc["gravity"]["angle_to_up_deg"] < 5


# ---- the pieces ---------------------------------------------------------------------------------


def test_chaining_the_true_motions_gives_gt_and_an_inverted_chain_is_caught(rpy):
    pre = tum.preprocess(tum.load_sequence(rpy), every=1, blur=0, erode=0)
    gt, stamps = pre.poses, pre.stamps
    motions = camera_motions(gt)
    np.testing.assert_allclose(chain(gt[0], motions), gt, atol=1e-9)
    perfect = trajectory_row("gt", stamps, chain(gt[0], motions), gt)
    assert perfect["ate_rmse"] < 1e-9 and perfect["rpe_rot_deg"] < 1e-6 and perfect["end_rot_err_deg"] < 1e-6
    inverted = trajectory_row("inverted", stamps, chain(gt[0], se3_inverse(motions)), gt)
    assert inverted["rpe_rot_deg"] > 3 and inverted["end_rot_err_deg"] > 90


def test_lift_planar_turns_left_about_the_camera_vertical():
    a = np.radians(9.0)
    M = lift_planar(np.array([[0.0, 0.0, a]]))[0]
    # OpenCV camera: x right, y down, z forward; a left turn swings the optical axis to -x
    np.testing.assert_allclose(M[:3, 2], [-np.sin(a), 0.0, np.cos(a)], atol=1e-12)
    F = lift_planar(np.array([[0.0, -0.1, 0.0]]))[0]  # Habitat forward is -z: OpenCV +z
    np.testing.assert_allclose(F[:3, 3], [0.0, 0.0, 0.1], atol=1e-12)


def test_oracle_actions_pick_the_nearest_action():
    motions = lift_planar(np.array([[0.0, -0.09, 0.01], [0.0, 0.0, 0.02], [0.01, 0.0, -0.1], [0.0, -0.01, 0.0]]))
    assert oracle_actions(motions, "emqa").tolist() == [int(Action.MOVE_FORWARD), int(Action.TURN_LEFT),
                                                           int(Action.TURN_RIGHT), int(Action.MOVE_FORWARD)]


def test_focal_adaptation_keeps_the_rays():
    cam = tum.TUM_CAMERAS["fr3"]
    rgb = np.zeros((1, 480, 640, 3), np.uint8)
    depth = np.full((1, 480, 640), 2.0, np.float32)
    # a bright block around the ray (x/z, y/z) = (0.2, 0.1)
    u0, v0 = cam.cx + 0.2 * cam.fx, cam.cy + 0.1 * cam.fy
    rgb[0, int(v0) - 12:int(v0) + 13, int(u0) - 12:int(u0) + 13] = 255
    depth[0, int(v0) - 12:int(v0) + 13, int(u0) - 12:int(u0) + 13] = 1.0
    out_rgb, out_depth, (fx, fy, cx, cy) = adapt_frames(rgb, depth, cam, (64, 64), hfov_deg=90.0)
    assert (fx, fy, cx, cy) == pytest.approx((32.0, 32.0, 31.5, 31.5))
    v, u = np.nonzero(out_rgb[0, ..., 0] > 128)
    assert abs(u.mean() - (cx + 0.2 * fx)) < 0.6 and abs(v.mean() - (cy + 0.1 * fy)) < 0.6
    dv, du = np.nonzero(out_depth[0] == 1.0)
    assert abs(du.mean() - (cx + 0.2 * fx)) < 0.6
    assert set(np.unique(out_depth)) <= {0.0, 1.0, 2.0}  # nearest: depths are never mixed
    # the real camera sees +-31 degrees: the columns beyond are empty (RGB 0, depth 0)
    edge = int(cx - np.tan(np.radians(32)) * fx)
    assert (out_depth[0, :, :edge] == 0).all() and (out_rgb[0, :, :edge] == 0).all()
    assert (out_depth[0, 28:36, 28:36] > 0).all()
    with pytest.raises(Sim2RealError, match="adaptation"):
        adapt_frames(rgb, depth, cam, (64, 64), mode="crop")


def test_independent_noise_moves_ground_poses_by_the_locobot_statistics(rpy):
    gt = tum.load_sequence(rpy).poses
    # many copies of one step, all labelled forward: the offsets' statistics are the model's
    n = 4000
    poses = np.repeat(gt[:1], n + 1, axis=0)
    actions = np.full(n, int(Action.MOVE_FORWARD))
    noise = LoCoBotNoise("LoCoBot", "ILQR", 1.0)
    noisy = independent_noise_se3(poses, actions, "emqa", noise, np.random.default_rng(0))
    np.testing.assert_allclose(noisy[0], poses[0])
    g, gn = tum.ground_poses(poses), tum.ground_poses(noisy)
    # local-frame offsets (perp, -along): rotate the world offset into the pose's frame
    yaw = g[1:, 2]
    dx, dz = gn[1:, 0] - g[1:, 0], gn[1:, 1] - g[1:, 1]
    perp = np.cos(yaw) * dx - np.sin(yaw) * dz
    along = -(np.sin(yaw) * dx + np.cos(yaw) * dz)
    mean, var = noise.moments(int(Action.MOVE_FORWARD), "emqa")
    se = np.sqrt(var / n)
    assert abs(along.mean() - mean[0]) < 4 * se[0] + 1e-9 and abs(perp.mean() - mean[1]) < 4 * se[1] + 1e-9
    np.testing.assert_allclose([along.std(), perp.std()], np.sqrt(var[:2]), rtol=0.08)
    rot = np.angle(np.exp(1j * (gn[1:, 2] - g[1:, 2])))
    assert abs(rot.mean() - mean[2]) < 4 * se[2] + 1e-9
    assert rot.std() == pytest.approx(np.sqrt(var[2]), rel=0.08)
    # height, roll and pitch are kept: the camera's height and the angle of its axes to the vertical
    np.testing.assert_allclose(noisy[:, 2, 3], poses[:, 2, 3], atol=1e-12)
    np.testing.assert_allclose(noisy[:, 2, :3], poses[:, 2, :3], atol=1e-12)


def test_independent_noise_turns_each_pose_in_its_own_frame(rpy):
    from posenoise.geometry import between

    gt = tum.load_sequence(rpy).poses  # 30 distinct real poses
    reps = 150
    poses = np.concatenate([gt[:1]] + [gt[1:]] * reps)
    actions = np.tile(np.where(np.arange(29) % 2 == 0, int(Action.TURN_LEFT), int(Action.TURN_RIGHT)), reps)
    noise = LoCoBotNoise("LoCoBot", "ILQR", 1.0)
    noisy = independent_noise_se3(poses, actions, "emqa", noise, np.random.default_rng(3))
    g, gn = tum.ground_poses(poses), tum.ground_poses(noisy)
    off = between(g[1:], gn[1:])  # the offset in each pose's own frame: (perp, -along, rot)
    for a in (int(Action.TURN_LEFT), int(Action.TURN_RIGHT)):
        sel = actions == a
        mean, var = noise.moments(a, "emqa")
        se = np.sqrt(var / sel.sum())
        np.testing.assert_allclose(off[sel].mean(axis=0), [mean[1], -mean[0], mean[2]], atol=4 * se.max() + 1e-9)
        np.testing.assert_allclose(off[sel].std(axis=0), np.sqrt(var)[[1, 0, 2]], rtol=0.12)


def test_degenerate_estimates_still_score(rpy):
    pre = tum.preprocess(tum.load_sequence(rpy), every=1, blur=0, erode=0)
    gt, stamps = pre.poses[:5], pre.stamps[:5]
    line = np.repeat(gt[:1], 5, axis=0)
    line[:, 0, 3] += np.linspace(0, 0.01, 5)  # collinear positions: Umeyama has no unique rotation
    row = trajectory_row("line", stamps, line, gt)
    assert row["ate_alignment"].startswith("translation") and np.isfinite(row["ate_rmse"])
    assert trajectory_row("gt", stamps, gt, gt)["ate_alignment"] == "se3"


def test_se3_projection_equals_the_planar_one_for_a_level_camera():
    from posenoise.datasets.render import Camera
    from posenoise.datasets.topdown import MapFrame
    from posenoise.geometry import se2_to_se3
    from posenoise.emqa.memory import project_frames, project_frames_se3

    rng = np.random.default_rng(0)
    cam = Camera(48, 48, 90.0)
    depth = rng.uniform(0.5, 4.0, (3, 48, 48))
    poses = np.array([[0.1, 0.2, 0.3], [1.0, -0.5, -1.2], [-0.4, 0.9, 2.5]])
    frame = MapFrame(-5.0, -5.0, 0.05, 200, 200)
    a = project_frames(depth, poses, cam, frame, camera_height_m=1.25)
    T = se2_to_se3(poses, height_m=1.25) @ np.diag([1.0, -1.0, -1.0, 1.0])  # Habitat camera -> OpenCV axes
    b = project_frames_se3(depth, T, (cam.fx, cam.fy, 23.5, 23.5), frame)
    kb = {(f, c): (p, h) for f, c, p, h in zip(b.frame.tolist(), b.cell.tolist(), b.pixel.tolist(), b.height.tolist())}
    matched = [(kb[(f, c)], (p, h)) for f, c, p, h in zip(a.frame.tolist(), a.cell.tolist(), a.pixel.tolist(),
                                                          a.height.tolist()) if (f, c) in kb]
    # rounding differs between the two paths, so a point on a cell border may change cells
    assert len(matched) > 0.999 * len(a) and abs(len(a) - len(b)) <= 0.001 * len(a)
    assert np.mean([pb == pa for (pb, _), (pa, _) in matched]) > 0.99
    np.testing.assert_allclose([hb for (_, hb), _ in matched], [ha for _, (_, ha) in matched], atol=1e-9)


# ---- bad input through the CLI ------------------------------------------------------------------


def test_cli_errors_are_clear(rpy, tmp_path, capsys):
    assert main(["sim2real", "--tum", str(tmp_path / "none"), "--out", str(tmp_path / "o")]) == 2
    assert "no such sequence folder" in capsys.readouterr().err
    assert main(["sim2real", "--tum", str(rpy), "--out", str(tmp_path / "o")]) == 2  # defaults keep 1 frame
    assert "1 frame(s) left: 30 grouped" in capsys.readouterr().err
    assert main(["sim2real", "--tum", str(rpy), "--ego", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert "--mapper" in capsys.readouterr().err
    assert main(["sim2real", "--tum", str(rpy), "--dvo", str(tmp_path / "x.txt"), "--out", str(tmp_path / "o")]) == 2
    assert "x.txt: no such trajectory file" in capsys.readouterr().err
    assert not (tmp_path / "o" / "results.json").exists()


def test_cli_skip_bad_lists_the_skipped_frame(rpy, tmp_path, capsys):
    import shutil

    dst = tmp_path / "rgbd_dataset_freiburg1_rpy"
    shutil.copytree(rpy, dst)
    victim = sorted((dst / "rgb").iterdir())[3]
    victim.write_bytes(victim.read_bytes()[:1000])  # truncated
    args = ["sim2real", "--tum", str(dst), "--every", "1", "--blur", "0", "--max-frames", "6"]
    assert main(args + ["--out", str(tmp_path / "a")]) == 2
    assert victim.name in capsys.readouterr().err and not (tmp_path / "a" / "results.json").exists()
    assert main(args + ["--skip-bad", "--out", str(tmp_path / "b")]) == 0
    doc = json.loads((tmp_path / "b" / "results.json").read_text())
    assert doc["preprocessing"]["unreadable"][0]["stamp"] == pytest.approx(float(victim.stem))
    assert doc["frames"]["kept"] == 5 and all(r["frames"] == 5 for r in doc["rows"])
    assert main(["sim2real", "--tum", str(rpy), "--every", "1", "--max-frames", "2", "--blur", "0",
                 "--out", str(tmp_path / "c")]) == 2
    assert "at least 3" in capsys.readouterr().err


def test_cli_never_overwrites_results(rpy, tmp_path, capsys):
    out = tmp_path / "o"
    out.mkdir()
    (out / "results.json").write_text('{"keep": true}')
    args = ["sim2real", "--tum", str(rpy), "--every", "10", "--blur", "0", "--out", str(out)]
    assert main(args) == 2
    assert "--force" in capsys.readouterr().err
    assert json.loads((out / "results.json").read_text()) == {"keep": True}

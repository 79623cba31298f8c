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


# ---- Open3D between kept frames: the full-rate chain and its fallback ---------------------------


def _small_motions(n, seed=0):
    """``(n, 4, 4)`` random small camera motions (a few degrees, a few cm)."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    M = np.repeat(np.eye(4)[None], n, axis=0)
    M[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 0.05, (n, 3))).as_matrix()
    M[:, :3, 3] = rng.normal(0, 0.02, (n, 3))
    return M


def _span(frames):
    """A span whose images carry their frame number (the fake odometry reads it back)."""
    from posenoise.sim2real.fullrate import Span

    idx = np.asarray(frames)
    return Span(np.broadcast_to(idx[:, None, None, None], (len(idx), 2, 2, 3)).astype(np.uint8),
                np.zeros((len(idx), 2, 2), np.float32), idx.astype(float))


def test_chaining_known_motions_composes_and_labels_each_pair():
    from posenoise.sim2real.fullrate import PAIR_PATHS, chain_kept_pairs, compose
    from posenoise.vo.classical import Registration

    unit = _small_motions(12)  # the true motion of frame t+1 in frame t
    poses = chain(np.eye(4), unit)
    bad = {(4, 6)}  # this step fails its gate

    def odometry(rgb, depth):
        f = rgb[:, 0, 0, 0].astype(int)
        motions = np.stack([se3_inverse(poses[a]) @ poses[b] for a, b in zip(f[:-1], f[1:])])
        return motions, np.array([(a, b) not in bad for a, b in zip(f[:-1], f[1:])])

    # kept frames 0, 1, 4, 8, 12; frame 5 left out (blurred): 4 -> 6 -> 7 -> 8 bridges it
    spans = [_span([0, 1]), _span([1, 2, 3, 4]), _span([4, 6, 7, 8]), _span([8, 9, 10, 11, 12])]
    kept = [0, 1, 4, 8, 12]
    accepted = Registration(se3_inverse(poses[4]) @ poses[8], 0.8, 0.01, True)
    motions, pairs = chain_kept_pairs(spans, odometry, lambda a, b: accepted)
    np.testing.assert_allclose(chain(np.eye(4), motions), poses[kept], atol=1e-12)
    assert [p["path"] for p in pairs] == ["direct", "chained", "fpfh_ransac", "chained"]
    assert [p["steps"] for p in pairs] == [1, 3, 3, 4] and [p["failed_steps"] for p in pairs] == [0, 0, 1, 0]
    assert pairs[2]["registration"] == {"fitness": 0.8, "inlier_rmse": 0.01, "accepted": True}
    assert (pairs[1]["from"], pairs[1]["to"]) == (1.0, 4.0) and set(p["path"] for p in pairs) <= set(PAIR_PATHS)
    # a rejected registration (or none): the chain, the failed step as no motion
    rejected = Registration(np.eye(4), 0.1, 0.05, False)
    for register in (lambda a, b: rejected, None):
        motions, pairs = chain_kept_pairs(spans[2:3], odometry, register)
        assert pairs[0]["path"] == "failed" and ("registration" in pairs[0]) == (register is not None)
        np.testing.assert_allclose(motions[0], (se3_inverse(poses[6]) @ poses[7]) @ (se3_inverse(poses[7]) @ poses[8]),
                                   atol=1e-12)
    # identities compose to the identity; all failed: no motion at all
    np.testing.assert_array_equal(compose(np.repeat(np.eye(4)[None], 5, axis=0), np.ones(5, bool)), np.eye(4))
    np.testing.assert_array_equal(compose(unit[:3], np.zeros(3, bool)), np.eye(4))


def test_full_rate_spans_chain_every_frame_between_and_bridge_the_dropped_ones(rpy, tmp_path):
    import shutil

    from posenoise.sim2real.fullrate import chain_kept_pairs, full_rate_spans

    seq = tum.load_sequence(rpy)
    scores = [tum.laplacian_variance(tum.load_frame(f, seq.camera)[0]) for f in seq.frames[:11]]
    # blur 75 drops frames 0, 1, 3, 6 and 9 of the first 11 (scores 64 to 74): every 2nd frame keeps 2, 4, 8,
    # 10; the chain leaves out 3 and 9 (read and scored here) and 6 (dropped by the preprocessing already)
    blur = 75.0
    pre = tum.preprocess(seq, every=2, blur=blur, erode=0, max_frames=6)
    spans = list(full_rate_spans(seq, pre, blur=blur, erode=0, undistort=False, skip_bad=False))
    assert len(spans) == len(pre.frames) - 1 >= 1
    stamps = seq.stamps
    for s, a, b in zip(spans, pre.frames[:-1], pre.frames[1:]):
        between = range(a.index + 1, b.index)
        assert s.stamps.tolist() == [stamps[a.index]] + [stamps[i] for i in between if scores[i] >= blur] + \
            [stamps[b.index]]
        assert [d["stamp"] for d in s.skipped] == [stamps[i] for i in between if scores[i] < blur]
        assert all(d["reason"] == "blur" for d in s.skipped)
    assert [f.index for f in pre.frames] == [2, 4, 8, 10] and sum(len(s.skipped) for s in spans) == 3
    # chaining the true motion of each step gives the kept frames' GT: identify frames by their pixels
    pose_of = {tum.load_frame(f, seq.camera)[0].tobytes(): f.pose for f in seq.frames[:11]}

    def true_odometry(rgb, depth):
        P = np.stack([pose_of[im.tobytes()] for im in rgb])
        return se3_inverse(P[:-1]) @ P[1:], np.ones(len(P) - 1, bool)

    motions, pairs = chain_kept_pairs(full_rate_spans(seq, pre, blur=blur, erode=0, undistort=False, skip_bad=False),
                                      true_odometry)
    np.testing.assert_allclose(chain(pre.poses[0], motions), pre.poses, atol=1e-9)
    assert [p["steps"] for p in pairs] == [len(s.stamps) - 1 for s in spans]
    # an unreadable frame between: an error naming it, or (skip_bad) left out of the chain
    dst = tmp_path / "rgbd_dataset_freiburg1_rpy"
    shutil.copytree(rpy, dst)
    seq2 = tum.load_sequence(dst)
    seq2.frames[1].rgb.write_bytes(seq2.frames[1].rgb.read_bytes()[:1000])
    pre2 = tum.preprocess(seq2, every=3, blur=0, erode=0, max_frames=2)
    with pytest.raises(tum.TumError, match=seq2.frames[1].rgb.name):
        list(full_rate_spans(seq2, pre2, blur=0, erode=0, undistort=False, skip_bad=False))
    (s,) = full_rate_spans(seq2, pre2, blur=0, erode=0, undistort=False, skip_bad=True)
    assert s.stamps.tolist() == [stamps[0], stamps[2], stamps[3]]
    assert s.skipped == ({"stamp": stamps[1], "reason": "unreadable"},)


def test_fpfh_registration_recovers_a_wide_baseline_reproducibly(rpy):
    from posenoise.metrics import rotation_angle
    from posenoise.vo.classical import OdometryError, fpfh_registration_se3

    pre = tum.preprocess(tum.load_sequence(rpy), every=10, blur=0, max_frames=2)  # frames 0 and 10: 23 degrees
    intr = (pre.camera.fx, pre.camera.fy, pre.camera.cx, pre.camera.cy)
    true = se3_inverse(pre.poses[0]) @ pre.poses[1]
    r = fpfh_registration_se3(pre.depth[0], pre.depth[1], intr, seed=0)
    err = se3_inverse(true) @ r.motion
    assert r.accepted and r.fitness > 0.25
    assert np.degrees(rotation_angle(err[:3, :3])) < 3 and np.linalg.norm(err[:3, 3]) < 0.06  # measured 1.6, 0.04
    again = fpfh_registration_se3(pre.depth[0], pre.depth[1], intr, seed=0)
    # RANSAC is reseeded per call, but Open3D's is not bit-reproducible: the same motion to well under a mm
    np.testing.assert_allclose(again.motion, r.motion, atol=1e-3)
    assert not fpfh_registration_se3(pre.depth[0], pre.depth[1], intr, max_step_deg=10).accepted  # the gate
    with pytest.raises(OdometryError, match="voxel"):
        fpfh_registration_se3(pre.depth[0], pre.depth[1], intr, voxel_m=0.0)


def test_cli_reports_the_path_of_each_kept_pair(rpy, tmp_path, capsys):
    # chained over the full-rate stream: every 3rd frame, 3 steps a pair
    assert main(["sim2real", "--tum", str(rpy), "--every", "3", "--blur", "0", "--max-frames", "3",
                 "--out", str(tmp_path / "full")]) == 0
    out = capsys.readouterr().out
    assert "Open3D kept pairs: 0 direct, 2 chained, 0 fpfh_ransac, 0 failed (6 odometry steps, 0 failed" in out
    doc = json.loads((tmp_path / "full" / "results.json").read_text())
    row = _row(doc, "Open3D RGB-D odometry")
    assert row["paths"] == {"direct": 0, "chained": 2, "fpfh_ransac": 0, "failed": 0} and row["steps"] == 6
    assert row["open3d_frames"] == "full" and row["fallback"] == "fpfh" and row["failures"] == 0
    assert [(p["path"], p["steps"]) for p in doc["open3d_pairs"]] == [("chained", 3), ("chained", 3)]
    assert doc["open3d_pairs"][1]["from"] == doc["frames"]["stamps"][1]
    # straight between every 5th frame Open3D fails its gate; the registration takes over
    assert main(["sim2real", "--tum", str(rpy), "--every", "5", "--blur", "0", "--max-frames", "3",
                 "--open3d-frames", "kept", "--out", str(tmp_path / "kept")]) == 0
    assert "0 direct, 0 chained, 2 fpfh_ransac, 0 failed (2 odometry steps, 2 failed" in capsys.readouterr().out
    doc = json.loads((tmp_path / "kept" / "results.json").read_text())
    assert all(p["registration"]["accepted"] for p in doc["open3d_pairs"])
    assert _row(doc, "Open3D RGB-D odometry")["end_rot_err_deg"] < 5  # measured 1.39 (zero motion: 22.7)


def test_cli_rejects_bad_open3d_options(rpy, tmp_path, capsys):
    from posenoise.sim2real.run import Sim2RealOptions, run_sim2real

    base = ["sim2real", "--tum", str(rpy), "--every", "3", "--blur", "0", "--out", str(tmp_path / "o")]
    for bad in ("0", "-0.01", "nan", "inf"):
        assert main(base + ["--fpfh-voxel", bad]) == 2
        err = capsys.readouterr().err
        assert err.startswith("posenoise: error: --fpfh-voxel the registration's voxel size") and err.count("\n") == 1
    for flag in ("--open3d-frames", "--fallback"):
        with pytest.raises(SystemExit) as exc:
            main(base + [flag, "sideways"])
        assert exc.value.code == 2 and "invalid choice: 'sideways'" in capsys.readouterr().err
    for field, value in (("open3d_frames", "sideways"), ("fallback", "icp")):
        with pytest.raises(Sim2RealError) as exc:
            run_sim2real(rpy, tmp_path / "o", Sim2RealOptions(every=3, blur=0, **{field: value}))
        assert exc.value.param == field and "--" not in str(exc.value)
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
@pytest.mark.parametrize("every", [3, 5])
def test_open3d_every_k_chained_over_the_full_rate_stream(every, run, rpy, data_dir, tmp_path):
    """The issue's bounds at the paper's kind of subsampling (straight between kept frames Open3D ends
    27 degrees off at every 3rd frame, 58 at every 5th): within 5 degrees end to end, and a per-kept-
    frame rotation error at most sqrt(k) times the consecutive row's (k frames chained a pair)."""
    root = _models(tmp_path / "models")
    out = tmp_path / "out"
    assert main(["sim2real", "--tum", str(rpy), "--every", str(every), "--blur", "0", "--out", str(out),
                 "--vo", str(root / "vo"), "--dvo", str(data_dir / "trajectories" / "freiburg1_rpy-dvo_first100.txt")]) == 0
    doc = json.loads((out / "results.json").read_text())
    kept = len(range(0, 30, every))
    o3d = _row(doc, "Open3D RGB-D odometry")
    consecutive = _row(run[1], "Open3D RGB-D odometry")
    assert o3d["paths"] == {"direct": 0, "chained": kept - 1, "fpfh_ransac": 0, "failed": 0}
    assert o3d["steps"] == every * (kept - 1)
    assert o3d["end_rot_err_deg"] < 5  # measured 3.92 (every 3), 3.65 (every 5)
    assert o3d["rpe_rot_deg"] <= np.sqrt(every) * consecutive["rpe_rot_deg"]  # measured 0.671 <= 0.970, 1.230 <= 1.252
    assert [r["method"] for r in doc["rows"]] == ["Open3D RGB-D odometry", "learned VO (focal)", "learned VO (stretch)",
                                                  "DVO (shipped estimate)", "zero motion"]
    assert all(r["frames"] == kept for r in doc["rows"]) and doc["memory"]["observed_cells_GT"] > 1000

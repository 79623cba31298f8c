"""VO prediction, baselines and evaluation: integration, Open3D's odometry against known motions,
the metrics against analytic cases, and the CLI end to end on tiny models."""

from __future__ import annotations

import json
import math

import numpy as np
import yaml
import pytest
import torch

from posenoise.cli import main
from posenoise.datasets.houses import generate_house
from posenoise.datasets.navigation import build_navgrid
from posenoise.datasets.render import Camera, Renderer
from posenoise.datasets.vo_pairs import pair_input
from posenoise.geometry import compose, integrate
from posenoise.noise.sensors import load_redwood_table, redwood_depth_correction, redwood_depth_noise
from posenoise.vo.checkpoints import save_model
from posenoise.vo.checkpoints import VOCheckpointError
from posenoise.vo.classical import (OdometryError, commanded_deltas, commanded_trajectory, refine_deltas,
                                    rgbd_odometry_deltas)
from posenoise.vo.evaluate import trajectory_metrics
from posenoise.vo.model import VOModel, make_input
from posenoise.vo.predict import (REFINE_GATE_FLOOR, REFINE_GATE_K, load_vo_set, predict_deltas, refine_gate,
                                  refined_deltas, vo_trajectory)


def test_make_input_is_bit_identical_to_pair_input():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (2, 3, 9, 11, 3), dtype=np.uint8)
    depth = rng.uniform(0, 14, (2, 3, 9, 11)).astype(np.float32)
    depth[0, 0, 0, :3] = (np.nan, np.inf, 0.0)
    batch = make_input(rgb[0], depth[0], rgb[1], depth[1]).numpy()
    single = np.stack([pair_input(rgb[0, b], depth[0, b], rgb[1, b], depth[1, b]) for b in range(3)])
    assert batch.tobytes() == single.tobytes()
    assert batch[0, 3, 0, 0] == 0 and batch[0, 3, 0, 1] == 0 and np.all(batch <= 1)


def test_commanded_trajectory_by_hand():
    traj = commanded_trajectory(np.array([1, 2, 1, 3, 0]), "emqa", np.array([1.0, 2.0, 0.0]))
    a = math.radians(9)
    assert np.allclose(traj[1], [1.0, 1.9, 0.0])
    assert np.allclose(traj[2], [1.0, 1.9, a])
    # forward with yaw a: the agent looks along (-sin a, -cos a) in (x, z)
    assert np.allclose(traj[3], [1.0 - 0.1 * math.sin(a), 1.9 - 0.1 * math.cos(a), a])
    assert np.allclose(traj[4], [traj[3][0], traj[3][1], 0.0]) and np.allclose(traj[5], traj[4])


@pytest.fixture(scope="module")
def house():
    scene = generate_house(1)
    return scene, build_navgrid(scene)


def test_open3d_odometry_recovers_known_motions(house):
    scene, grid = house
    cam = Camera(96, 96, 90.0)
    r = Renderer(scene, cam)
    rng = np.random.default_rng(3)
    motions = {1: np.array([0.0, -0.1, 0.0]), 2: np.array([0.0, 0.0, math.radians(9)]),
               3: np.array([0.0, 0.0, -math.radians(9)])}
    errs = {a: [] for a in motions}
    for p in grid.largest_component().sample_navigable(rng, 6):
        pose = np.array([p[0], p[1], rng.uniform(-math.pi, math.pi)])
        for a, d in motions.items():
            o1, o2 = r.render(pose), r.render(compose(pose, d))
            res = rgbd_odometry_deltas(np.stack([o1.rgb, o2.rgb]), np.stack([o1.depth, o2.depth]), np.array([a]), cam,
                                       "emqa")
            errs[a].append(np.abs(res.deltas[0] - d))
    for a, e in errs.items():
        med = np.median(np.stack(e), axis=0)
        assert med[0] < 0.01 and med[1] < 0.01 and med[2] < math.radians(0.5), (a, med)


def test_open3d_implausible_steps_fall_back_to_the_command(house):
    scene, grid = house
    cam = Camera(64, 64, 90.0)
    r = Renderer(scene, cam)
    p = grid.largest_component().sample_navigable(np.random.default_rng(5), 1)[0]
    pose = np.array([p[0], p[1], 0.3])
    true = np.array([0.02, -0.13, 0.05])  # a noisy forward step
    o1, o2 = r.render(pose), r.render(compose(pose, true))
    frames = (np.stack([o1.rgb, o2.rgb]), np.stack([o1.depth, o2.depth]))
    gated = rgbd_odometry_deltas(*frames, np.array([1]), cam, "emqa", max_step_m=0.01)
    assert gated.failures == 1 and np.allclose(gated.deltas[0], [0.0, -0.1, 0.0])
    free = rgbd_odometry_deltas(*frames, np.array([1]), cam, "emqa")
    assert free.failures == 0 and np.abs(free.deltas[0] - true).max() < 0.02


def test_refine_starts_from_the_prior_and_keeps_it_where_the_odometry_disagrees(house):
    """Open3D's odometry started from a prior 3 cm / 1.5 deg off the true step lands nearer it; a gate
    tighter than any result keeps the prior exactly; started from the command with a gate wider than any
    step it is the plain odometry's result (one odometry, two starts)."""
    scene, grid = house
    cam = Camera(64, 64, 90.0)
    r = Renderer(scene, cam)
    rng = np.random.default_rng(7)
    true = np.array([0.02, -0.12, 0.03])  # a noisy forward step
    prior_err, refined_err = [], []
    for p in grid.largest_component().sample_navigable(rng, 6):
        pose = np.array([p[0], p[1], rng.uniform(-math.pi, math.pi)])
        o1, o2 = r.render(pose), r.render(compose(pose, true))
        frames = (np.stack([o1.rgb, o2.rgb]), np.stack([o1.depth, o2.depth]))
        prior = (true + [0.03, -0.03, math.radians(1.5)])[None]
        res = refine_deltas(*frames, prior, cam, np.array([0.2, 0.2, 0.2]))
        prior_err.append(np.abs(prior[0] - true))
        refined_err.append(np.abs(res.deltas[0] - true))
        tight = refine_deltas(*frames, prior, cam, np.full(3, 1e-12))
        assert tight.failures == 1 and np.array_equal(tight.deltas, prior)
        plain = rgbd_odometry_deltas(*frames, np.array([1]), cam, "emqa")
        wide = refine_deltas(*frames, commanded_deltas(np.array([1]), "emqa"), cam, np.array([1.0, 1.0, math.pi / 2]))
        assert np.allclose(wide.deltas, plain.deltas, rtol=0, atol=1e-9)  # Open3D sums over threads: rounding
    med_prior, med_refined = np.median(prior_err, axis=0), np.median(refined_err, axis=0)
    # at 64 px: the translation error falls by more than 3x, the yaw error (1.5 deg off) by a third or more
    assert np.all(med_refined[:2] < med_prior[:2] / 3) and med_refined[2] < 2 * med_prior[2] / 3, (med_prior, med_refined)


def test_refine_on_redwood_depth_over_turns_unless_the_depth_is_corrected(house):
    """Open3D's hybrid odometry on Redwood depth (the deterministic model: distortion and quantisation)
    over-turns 10 deg turns and slips them sideways; on the depth corrected by the table it does not
    (16 turns at 96 px, left and right, the error signed along the turn)."""
    scene, grid = house
    cam = Camera(96, 96, 90.0)
    r = Renderer(scene, cam)
    table = load_redwood_table()
    rng = np.random.default_rng(5)
    errs = {"raw": [], "corrected": []}
    for k, p in enumerate(grid.largest_component().sample_navigable(rng, 16)):
        sign = 1.0 if k % 2 == 0 else -1.0
        true = np.array([0.0, 0.0, sign * math.radians(10.0)])
        pose = np.array([p[0], p[1], rng.uniform(-math.pi, math.pi)])
        obs = (r.render(pose), r.render(compose(pose, true)))
        rgb = np.stack([o.rgb for o in obs])
        depth = np.stack([redwood_depth_noise(o.depth, rng, table=table, multiplier=0.0) for o in obs])
        prior = (true + [0.01, 0.01, math.radians(0.5)])[None]
        for key, d in (("raw", depth), ("corrected", np.stack([redwood_depth_correction(x, table=table) for x in depth]))):
            errs[key].append(sign * (refine_deltas(rgb, d, prior, cam, np.full(3, 0.2)).deltas[0] - true))
    raw, corrected = (np.median(np.stack(errs[k]), axis=0) for k in ("raw", "corrected"))
    assert math.degrees(raw[2]) > 0.15 and raw[0] > 0.004, raw  # over-turned, slipped sideways
    assert abs(math.degrees(corrected[2])) < 0.1 and abs(corrected[0]) < 0.002, corrected


def test_refine_bad_input():
    cam = Camera(8, 8)
    frames = (np.zeros((2, 8, 8, 3), np.uint8), np.ones((2, 8, 8), np.float32))
    for prior, gate, match in ((np.zeros((1, 2)), np.ones(3), "finite"), (np.full((1, 3), np.nan), np.ones(3), "finite"),
                               (np.zeros((1, 3)), np.array([0.1, 0.0, 0.1]), "positive"),
                               (np.zeros((2, 3)), np.ones(3), r"\(3, 8, 8, 3\)")):
        with pytest.raises(OdometryError, match=match):
            refine_deltas(*frames, prior, cam, gate)


def _write_val_mae(root, mae=((0.03, 0.02, 0.01), (0.02, 0.01, 0.015), (0.025, 0.012, 0.02))):
    """A ``results.json`` beside each model of ``_models``, as ``vo train`` writes it."""
    for a, (x, z, yaw) in zip(("forward", "left", "right"), mae):
        rows = [{"model": a, "file": "model.pt", "val_mae_x": x, "val_mae_z": z, "val_mae_yaw": yaw}]
        (root / a / "results.json").write_text(json.dumps({"experiment": "vo_train", "rows": rows}))
    return root


def test_refined_deltas_corrects_only_the_odometrys_depth(tmp_path, house):
    """``depth_correction`` sees each of the odometry's depth frames (not the model's): an identity
    correction changes nothing, one that blanks the depth changes the odometry's result, and the
    prediction still reads the raw depth when the odometry and the model share the frames."""
    vo = load_vo_set(_write_val_mae(_models(tmp_path / "m")))
    scene, grid = house
    p = grid.largest_component().sample_navigable(np.random.default_rng(3), 1)[0]
    poses = [np.array([p[0], p[1], 0.4])]
    for d in ([0.0, -0.1, 0.0], [0.0, 0.0, 0.03]):  # inside the gate around an untrained prediction
        poses.append(compose(poses[-1], np.array(d)))
    acts = np.array([1, 2])

    def frames(hw):
        obs = [Renderer(scene, Camera(hw, hw, 90.0)).render(q) for q in poses]
        return np.stack([o.rgb for o in obs]), np.stack([o.depth for o in obs])

    odo, model = frames(48), frames(32)
    cam = Camera(48, 48, 90.0)
    seen = []

    def spy(depth):
        seen.append(depth.shape)
        return depth

    plain = refined_deltas(vo, *odo, acts, cam, model_frames=model)
    same = refined_deltas(vo, *odo, acts, cam, model_frames=model, depth_correction=spy)
    assert seen == [(48, 48)] * 3 and np.allclose(same.deltas, plain.deltas, rtol=0, atol=1e-9)
    blind = refined_deltas(vo, *odo, acts, cam, model_frames=model, depth_correction=np.zeros_like)
    assert not np.allclose(blind.deltas, plain.deltas, rtol=0, atol=1e-6)  # the odometry read the blanked depth
    # one set of frames for both, a gate of 1e-12: the result is the prediction, made from the raw depth
    kept = refined_deltas(vo, *model, acts, Camera(32, 32, 90.0), k=1e-12, depth_correction=np.zeros_like)
    raw = predict_deltas(vo, *model, acts)
    assert np.allclose(kept.deltas, raw, rtol=0, atol=1e-9)
    assert not np.allclose(predict_deltas(vo, model[0], np.zeros_like(model[1]), acts), raw, rtol=0, atol=1e-6)


def test_refine_gate_scales_each_actions_validation_error(tmp_path):
    vo = load_vo_set(_write_val_mae(_models(tmp_path / "m")))
    acts = np.array([1, 2, 3, 0, 1])
    gate = refine_gate(vo, acts)
    assert REFINE_GATE_K == pytest.approx(math.log(100))
    assert np.allclose(gate[0], REFINE_GATE_K * np.array([0.03, 0.02, 0.01]))
    assert np.allclose(gate[2], REFINE_GATE_K * np.array([0.025, 0.012, 0.02])) and np.all(gate[3] == 1)
    assert np.allclose(refine_gate(vo, acts, k=2.0)[1], [0.04, 0.02, 0.03])
    with pytest.raises(VOCheckpointError, match="positive"):
        refine_gate(vo, acts, k=0.0)
    with pytest.raises(VOCheckpointError, match=r"forward/model\.pt: no validation errors"):
        refine_gate(load_vo_set(_models(tmp_path / "bare")), acts)
    # a model without any validation error on an axis (noiseless pairs, calibrated yaw): the floor, not 0
    exact = load_vo_set(_write_val_mae(_models(tmp_path / "exact"), ((0.0, 2e-4, 0.0), (1e-13, 7e-12, 0.0),
                                                                     (0.0, 0.0, 0.0))))
    gate = refine_gate(exact, acts)
    assert np.allclose(gate[0], [REFINE_GATE_FLOOR, 2e-4 * REFINE_GATE_K, REFINE_GATE_FLOOR], rtol=1e-12, atol=0)
    assert np.all(gate[1:3] == REFINE_GATE_FLOOR) and np.all(gate[3] == 1)


def test_open3d_odometry_bad_input():
    cam = Camera(8, 8)
    with pytest.raises(OdometryError, match="rgb must be"):
        rgbd_odometry_deltas(np.zeros((2, 8, 8, 3), np.uint8), np.zeros((2, 8, 8), np.float32), np.array([1, 1]), cam,
                             "emqa")
    with pytest.raises(OdometryError, match="jacobian"):
        rgbd_odometry_deltas(np.zeros((2, 8, 8, 3), np.uint8), np.zeros((2, 8, 8), np.float32), np.array([1]), cam,
                             "emqa", jacobian="nope")


def test_trajectory_metrics_analytic():
    g = np.zeros((5, 3))
    g[:, 1] = -0.1 * np.arange(5)
    assert all(v == 0 for v in trajectory_metrics([g], [g.copy()]).values())
    e = g.copy()
    e[1:, 0] += 0.3  # constant x offset after the first pose: one step error of 0.3 m
    m = trajectory_metrics([g], [e])
    assert m["rmse_x"] == pytest.approx(math.sqrt(4 / 5 * 0.09)) and m["rmse_z"] == 0
    assert m["ate_m"] == pytest.approx(math.sqrt(4 / 5 * 0.09))
    assert m["step_trans_mae_m"] == pytest.approx(0.3 / 4) and m["step_rot_mae_rad"] == 0
    # the median of the step errors (0.3, 0, 0, 0) is 0: one bad step moves the mean, not the median
    assert m["step_trans_median_m"] == 0 and m["step_rot_median_rad"] == 0
    # drift: the final position error over the true path's length (0.4 m), in %
    assert m["drift_pct"] == pytest.approx(100 * 0.3 / 0.4)
    # per action: the only wrong step is the first (a forward step); a left turn of 9 deg estimated as 0
    e2 = g.copy()
    e2[1:, 0] += 0.3
    acts = np.array([1, 2, 1, 3])
    g2 = g.copy()
    g2[2:, 2] = math.radians(9)  # the true left turn at step 1; the estimate keeps yaw 0 from there
    g2[2:, :2] = e2[2:, :2] - [0.3, 0]  # positions as before (the turn does not move the agent)
    m = trajectory_metrics([g2], [e2], [acts])
    assert m["forward_steps"] == 2 and m["left_steps"] == 1 and m["right_steps"] == 1
    assert m["left_rot_deg"] == pytest.approx(9.0) and m["right_rot_deg"] == pytest.approx(0.0, abs=1e-12)
    assert m["left_trans_cm"] == pytest.approx(0.0, abs=1e-9)
    # step rotation errors (0, 9, 0, 0) deg: median 0. Translation errors (0.3, 0, e, e): the steps after
    # the turn move 0.1 m along a heading the estimate lacks, e = 2 * 0.1 * sin(4.5 deg); median e
    e_turned = 0.1 * 2 * math.sin(math.radians(4.5))
    assert m["step_rot_median_rad"] == pytest.approx(0.0, abs=1e-12)
    assert m["step_trans_median_m"] == pytest.approx(e_turned)
    assert m["right_trans_cm"] == pytest.approx(100 * e_turned)
    # step 0 (forward) errs 30 cm; step 2 (forward, from a turned frame) errs by the frame's rotation only
    assert m["forward_trans_cm"] == pytest.approx(100 * (0.3 + 0.1 * 2 * math.sin(math.radians(4.5))) / 2)
    with pytest.raises(Exception, match="actions give 3 steps"):
        trajectory_metrics([g2], [e2], [acts[:3]])


def _models(root, spec="emqa", hw=(32, 32), seed=0):
    torch.manual_seed(seed)
    for a in ("forward", "left", "right"):
        save_model(VOModel(hw), root / a / "model.pt", action=a, spec=spec)
    return root


def test_predict_routes_each_step_to_its_model(tmp_path):
    vo = load_vo_set(_models(tmp_path))
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 256, (6, 32, 32, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 5, (6, 32, 32)).astype(np.float32)
    actions = np.array([1, 2, 3, 0, 1])
    d = predict_deltas(vo, rgb, depth, actions)
    for t, a in enumerate(actions):
        if a == 0:
            assert np.all(d[t] == 0)
            continue
        x = make_input(rgb[t:t + 1], depth[t:t + 1], rgb[t + 1:t + 2], depth[t + 1:t + 2])
        with torch.no_grad():
            ref = vo.models[int(a)](x).delta.double().numpy()[0]
        assert np.allclose(d[t], ref, atol=1e-6)
    start = np.array([0.5, -1.0, 0.3])
    assert np.allclose(vo_trajectory(vo, rgb, depth, actions, start), integrate(d, start=start))


def test_vo_set_refuses_mixed_models(tmp_path):
    _models(tmp_path)
    save_model(VOModel((64, 64)), tmp_path / "right" / "model.pt", action="right", spec="emqa")
    with pytest.raises(Exception, match=r"right/model\.pt: input_hw"):
        load_vo_set(tmp_path)


def test_cli_eval_end_to_end(tmp_path, capsys):
    assert main(["scenes", "make", "--count", "1", "--seed", "4", "--out", str(tmp_path / "scenes")]) == 0
    assert main(["tours", "make", "--scenes", str(tmp_path / "scenes"), "--short-count", "0",
                 "--out", str(tmp_path / "tours")]) == 0
    _models(tmp_path / "re", spec="emqa")
    _models(tmp_path / "pre", spec="pointnav", seed=1)
    args = ["vo", "eval", "--models", str(tmp_path / "re"), "--models-pretrained", str(tmp_path / "pre"),
            "--compare", f"other={tmp_path / 're'}", "--tours", str(tmp_path / "tours"), "--max-steps", "40",
            "--quiet"]
    assert main(args + ["--out", str(tmp_path / "ev")]) == 0
    doc = json.loads((tmp_path / "ev/results.json").read_text())
    rows = {r["method"]: r for r in doc["rows"]}
    assert list(rows) == ["Egomotion (re-trained)", "Egomotion (pre-trained)", "other", "Dead reckoning",
                          "Zero motion", "Open3D RGB-D odometry"]
    assert rows["Egomotion (re-trained)"] == {**rows["other"], "method": "Egomotion (re-trained)",
                                              "paper_rmse_x": 1.448, "paper_rmse_z": 1.346}
    assert rows["other"]["seeds"] == 1 and rows["other"]["rmse_x_std"] == 0.0
    assert rows["Egomotion (pre-trained)"]["trained_spec"] == "pointnav"
    for r in rows.values():
        assert r["tours"] == 1 and r["steps_max"] == 40
        for k in ("rmse_x", "rmse_z", "rmse_heading", "ate_m", "step_trans_mae_m", "step_rot_mae_rad"):
            assert np.isfinite(r[k]) and r[k] >= 0
    assert (tmp_path / "ev/trajectories.png").stat().st_size > 1000
    # the same table as CSV and LaTeX: one line per method, the per-action errors included
    import csv as _csv
    table = list(_csv.DictReader((tmp_path / "ev/table.csv").open()))
    assert [t["method"] for t in table] == list(rows)
    r0 = rows["Dead reckoning"]
    assert float(table[3]["left_rot_deg"]) == pytest.approx(r0["left_rot_deg"])
    # a tour opens with a full turn: its first 40 steps hold no forward step, which reads empty
    assert r0["forward_steps"] == 0 and r0["forward_trans_cm"] is None and table[3]["forward_trans_cm"] == ""
    # each CSV column names the unit of its numbers (the table's units: cm, deg), not the result key's
    assert float(table[3]["step_trans_mae_cm"]) == pytest.approx(100 * r0["step_trans_mae_m"])
    assert float(table[3]["step_rot_mae_deg"]) == pytest.approx(np.degrees(r0["step_rot_mae_rad"]))
    assert float(table[3]["rmse_heading_deg"]) == pytest.approx(np.degrees(r0["rmse_heading"]))
    assert float(table[3]["rmse_x_m"]) == pytest.approx(r0["rmse_x"])
    assert not {"step_trans_mae_m", "step_rot_mae_rad", "rmse_heading"} & set(table[3])
    # no distance travelled (40 steps of turning in place): no drift in %, an empty cell
    assert all(r["drift_pct"] is None for r in rows.values()) and {t["drift_pct"] for t in table} == {""}
    tex = (tmp_path / "ev/table.tex").read_text()
    assert tex.startswith("\\begin{tabular}") and tex.count("\\\\") == 1 + len(rows)
    assert "Egomotion (re-trained) & " in tex and "drift (\\%)" in tex
    # driven with actuation noise, the true path leaves the tour, and dead reckoning drifts from it
    assert main(args + ["--actuation-noise", "ILQR:1.0", "--no-open3d", "--out", str(tmp_path / "evn")]) == 0
    noisy = {r["method"]: r for r in json.loads((tmp_path / "evn/results.json").read_text())["rows"]}
    assert "Open3D RGB-D odometry" not in noisy
    assert noisy["Dead reckoning"]["ate_m"] > rows["Dead reckoning"]["ate_m"]
    # the noisy turns slide: every row's drift and per-action cells are its JSON numbers
    for t, r in zip(_csv.DictReader((tmp_path / "evn/table.csv").open()), noisy.values()):
        assert t["method"] == r["method"] and np.isfinite(r["drift_pct"]) and r["drift_pct"] > 0
        for key in ("drift_pct", "step_trans_mae_cm", "left_trans_cm", "left_rot_deg"):
            value = 100 * r["step_trans_mae_m"] if key == "step_trans_mae_cm" else r[key]
            assert value is not None and float(t[key]) == pytest.approx(value, rel=1e-12)
        assert r["right_steps"] == 0 and t["right_trans_cm"] == ""  # the opening turn is a left one
    # seeds of one recipe: one row over them (mean, std, every seed's own metrics), and a crop beside
    _models(tmp_path / "re2", spec="emqa", seed=5)
    assert main(["vo", "eval", "--models", f"{tmp_path / 're'},{tmp_path / 're2'}", "--tours", str(tmp_path / "tours"),
                 "--max-steps", "60", "--crop", "45", "--no-open3d", "--quiet", "--out", str(tmp_path / "evs")]) == 0
    seeds = {r["method"]: r for r in json.loads((tmp_path / "evs/results.json").read_text())["rows"]}
    re2 = seeds["Egomotion (re-trained)"]
    per = [p["rmse_x"] for p in re2["per_seed"]]
    assert re2["seeds"] == 2 and re2["rmse_x"] == pytest.approx(np.mean(per))
    assert re2["rmse_x_std"] == pytest.approx(np.std(per, ddof=1)) and re2["rmse_x_std"] > 0
    assert re2["crop"]["seeds"] == 2 and re2["crop"]["ate_m"] == pytest.approx(
        np.mean([p["crop"]["ate_m"] for p in re2["per_seed"]]))
    # the crop is the tours cut to their first 45 steps: the rows of an evaluation at --max-steps 45
    assert main(["vo", "eval", "--models", f"{tmp_path / 're'},{tmp_path / 're2'}", "--tours", str(tmp_path / "tours"),
                 "--max-steps", "45", "--no-open3d", "--quiet", "--out", str(tmp_path / "ev45")]) == 0
    short = {r["method"]: r for r in json.loads((tmp_path / "ev45/results.json").read_text())["rows"]}
    for name in ("Egomotion (re-trained)", "Dead reckoning"):
        for key in ("rmse_x", "rmse_z", "ate_m", "step_rot_mae_rad", "step_trans_mae_m"):
            # learned rows: the same float32 deltas up to the rounding of other batch compositions
            rel = 1e-6 if name.startswith("Egomotion") else 1e-12
            assert seeds[name]["crop"][key] == pytest.approx(short[name][key], rel=rel, abs=1e-15), (name, key)
    assert "seeds" not in seeds["Dead reckoning"]
    crop_csv = list(_csv.DictReader((tmp_path / "evs/table_crop.csv").open()))
    assert float(crop_csv[0]["ate_m"]) == pytest.approx(re2["crop"]["ate_m"])
    assert float(crop_csv[0]["ate_m_std"]) == pytest.approx(re2["crop"]["ate_m_std"])
    assert "$\\pm$" in (tmp_path / "evs/table.tex").read_text()
    # an existing result is not overwritten
    before = (tmp_path / "ev/results.json").read_bytes()
    assert main(args + ["--out", str(tmp_path / "ev")]) == 2
    assert "--force" in capsys.readouterr().err
    assert (tmp_path / "ev/results.json").read_bytes() == before


def test_cli_eval_open3d_at_other_sizes(tmp_path, capsys):
    """``--open3d-size`` adds an Open3D row per size on clean frames rendered at that size: at the main
    row's size it equals the default Open3D row (the same frames); at a larger size the
    frames are sharper and the per-step error is smaller on the GT tour; a size Open3D's pyramid
    cannot take, or a malformed one, exits 2 with one line and writes nothing."""
    assert main(["scenes", "make", "--count", "1", "--seed", "4", "--out", str(tmp_path / "scenes")]) == 0
    assert main(["tours", "make", "--scenes", str(tmp_path / "scenes"), "--short-count", "0",
                 "--out", str(tmp_path / "tours")]) == 0
    _models(tmp_path / "re")
    base = ["vo", "eval", "--models", str(tmp_path / "re"), "--tours", str(tmp_path / "tours"), "--max-steps", "40",
            "--quiet"]
    assert main(base + ["--open3d-size", "32x32", "--open3d-size", "128", "--out", str(tmp_path / "ev")]) == 0
    doc = json.loads((tmp_path / "ev/results.json").read_text())
    rows = {r["method"]: r for r in doc["rows"]}
    assert list(rows)[-3:] == ["Open3D RGB-D odometry", "Open3D RGB-D odometry, 32x32",
                               "Open3D RGB-D odometry, 128x128"]
    same, big = rows["Open3D RGB-D odometry, 32x32"], rows["Open3D RGB-D odometry, 128x128"]
    keys = ("rmse_x", "rmse_z", "ate_m", "step_trans_mae_m", "step_rot_mae_rad", "step_trans_median_m")
    # the same frames: equal up to the summation order of Open3D's multithreaded reductions (~1e-14)
    assert all(same[k] == pytest.approx(rows["Open3D RGB-D odometry"][k], rel=1e-9) for k in keys)
    assert big["frames"] == "clean, rendered at 128x128 (W x H)" and big["pairs"] == 40
    assert big["step_trans_mae_m"] < same["step_trans_mae_m"] and big["step_rot_mae_rad"] < same["step_rot_mae_rad"]
    assert yaml.safe_load((tmp_path / "ev/config.yaml").read_text())["params"]["open3d_sizes"] == [[32, 32], [128, 128]]
    for bad, word in (("8x8", "16 px"), ("12x", "WxH"), ("big", "WxH")):
        capsys.readouterr()
        assert main(base + ["--open3d-size", bad, "--out", str(tmp_path / f"bad{bad}")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and word in err[0], err
        assert not (tmp_path / f"bad{bad}").exists()


def test_cli_pairs_then_train_from_them_and_bench(tmp_path, capsys):
    common = ["--profile", "smoke", "--set", "vo.train_pairs_per_action=16", "--set", "vo.val_pairs_per_action=8"]
    assert main(["vo", "pairs", "--actions", "forward", "--shard-size", "5", *common, "--quiet",
                 "--out", str(tmp_path / "pairs")]) == 0
    assert (tmp_path / "pairs/train/forward/shard-00003.h5").is_file()  # 16 pairs in shards of 5
    assert main(["vo", "train", "--action", "forward", "--pairs", str(tmp_path / "pairs"), *common, "--quiet",
                 "--out", str(tmp_path / "models")]) == 0
    assert (tmp_path / "models/forward/model.pt").is_file()
    assert main(["vo", "train", "--action", "left", "--pairs", str(tmp_path / "pairs"), *common, "--quiet",
                 "--out", str(tmp_path / "models")]) == 2
    assert "train/left: not a pair folder" in capsys.readouterr().err
    # a corrupt, a truncated or a missing shard: exit 2, one line naming the file
    train = ["vo", "train", "--action", "forward", "--pairs", str(tmp_path / "pairs"), *common, "--quiet", "--out"]
    p = tmp_path / "pairs/val/forward/shard-00000.h5"
    data = bytearray(p.read_bytes())
    data[-200] ^= 0x55  # same size, one byte changed
    p.write_bytes(bytes(data))
    assert main(train + [str(tmp_path / "m2")]) == 2
    err = capsys.readouterr().err
    assert "pairs/val/forward/shard-00000.h5: shard is corrupt" in err and len(err.strip().splitlines()) == 1
    (tmp_path / "pairs/train/forward/shard-00002.h5").write_bytes(b"")
    assert main(train + [str(tmp_path / "m3")]) == 2
    assert "train/forward/shard-00002.h5: shard is 0 bytes" in capsys.readouterr().err
    (tmp_path / "pairs/train/forward/shard-00001.h5").unlink()
    assert main(train + [str(tmp_path / "m4")]) == 2
    assert "pairs/train/forward/shard-00001.h5: shard missing" in capsys.readouterr().err
    assert main(["vo", "bench", "--profile", "smoke", "--pairs", "8", "--epochs", "1", "--json"]) == 0
    r = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert {"loop_sps", "model_sps", "ratio"} <= set(r) and r["loop_sps"] > 0 and r["model_sps"] > 0
    assert r["peak_gflops"] == max(r["matmul_gflops"], r["conv_gflops"]) > 0
    assert r["peak_fraction"] == pytest.approx(r["step_gflops"] / r["peak_gflops"])
    assert r["step_gflops"] == pytest.approx(r["step_gflop"] * r["warm_model_sps"])


def test_cli_eval_frames_with_sensor_noise(tmp_path, capsys):
    """``--sensor-noise trained`` gives each learned row's frames the noise its models were trained with
    (none recorded: clean, the default's bytes); a spec gives every learned row that noise; dead
    reckoning keeps its numbers; a rerun draws the same noise; an unknown name exits 2, writing nothing."""
    assert main(["scenes", "make", "--count", "1", "--seed", "4", "--out", str(tmp_path / "scenes")]) == 0
    assert main(["tours", "make", "--scenes", str(tmp_path / "scenes"), "--short-count", "0",
                 "--out", str(tmp_path / "tours")]) == 0
    _models(tmp_path / "clean")
    torch.manual_seed(0)  # the same weights as "clean", recorded as trained under the challenge noise
    for a in ("forward", "left", "right"):
        save_model(VOModel((32, 32)), tmp_path / "noisy" / a / "model.pt", action=a, spec="emqa",
                   trained_on={"sensor_noise": "gaussian:0.1,redwood:1"})
    base = ["vo", "eval", "--tours", str(tmp_path / "tours"), "--max-steps", "30", "--no-open3d", "--quiet"]

    def rows(models, out, *extra):
        assert main(base + ["--models", str(tmp_path / models), "--out", str(tmp_path / out), *extra]) == 0
        return {r["method"]: r for r in json.loads((tmp_path / out / "results.json").read_text())["rows"]}

    keys = ("rmse_x", "rmse_z", "ate_m", "step_trans_mae_m", "step_rot_mae_rad")
    clean = rows("clean", "e0")
    same = rows("clean", "e1", "--sensor-noise", "trained")
    noisy = rows("noisy", "e2", "--sensor-noise", "trained")
    again = rows("noisy", "e3", "--sensor-noise", "trained")
    spec = rows("clean", "e4", "--sensor-noise", "challenge")
    vo = "Egomotion (re-trained)"
    assert clean[vo]["frames_sensor_noise"] is None and same[vo]["frames_sensor_noise"] is None
    assert noisy[vo]["frames_sensor_noise"] == "gaussian:0.1,redwood:1" == spec[vo]["frames_sensor_noise"]
    assert all(clean[vo][k] == same[vo][k] for k in keys)
    assert all(noisy[vo][k] == again[vo][k] == spec[vo][k] for k in keys)
    assert noisy[vo]["step_trans_mae_m"] != clean[vo]["step_trans_mae_m"]
    assert all(noisy["Dead reckoning"][k] == clean["Dead reckoning"][k] for k in keys)
    capsys.readouterr()
    assert main(base + ["--models", str(tmp_path / "clean"), "--out", str(tmp_path / "bad"),
                        "--sensor-noise", "bogus"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bogus" in err[0] and not (tmp_path / "bad").exists()


def test_zero_motion_row_is_the_tours_spread_about_their_start(tmp_path, capsys):
    """``Zero motion`` (an estimate that never leaves the first true pose) scores each axis's RMS
    offset from the start per tour, then the mean over tours (EMQA's protocol), its ATE the RMS distance
    from the start, its per-step translation error the mean true step length; cropped and whole."""
    from posenoise.datasets.tour_sets import load_tour_set

    assert main(["scenes", "make", "--count", "2", "--seed", "4", "--out", str(tmp_path / "scenes")]) == 0
    assert main(["tours", "make", "--scenes", str(tmp_path / "scenes"), "--short-count", "0",
                 "--out", str(tmp_path / "tours")]) == 0
    _models(tmp_path / "re")
    assert main(["vo", "eval", "--models", str(tmp_path / "re"), "--tours", str(tmp_path / "tours"), "--max-steps",
                 "150", "--crop", "60", "--no-open3d", "--quiet", "--out", str(tmp_path / "ev")]) == 0
    zero = next(r for r in json.loads((tmp_path / "ev/results.json").read_text())["rows"] if r["method"] == "Zero motion")
    poses = [t.poses[:151] for t in load_tour_set(tmp_path / "tours").tours]
    for got, n in ((zero, 151), (zero["crop"], 61)):
        off = [p[:n, :2] - p[0, :2] for p in poses]
        assert got["rmse_x"] == pytest.approx(np.mean([np.sqrt(np.mean(o[:, 0] ** 2)) for o in off]), rel=1e-12)
        assert got["rmse_z"] == pytest.approx(np.mean([np.sqrt(np.mean(o[:, 1] ** 2)) for o in off]), rel=1e-12)
        assert got["ate_m"] == pytest.approx(np.mean([np.sqrt(np.mean(np.sum(o ** 2, 1))) for o in off]), rel=1e-12)
        steps = np.concatenate([np.linalg.norm(np.diff(p[:n, :2], axis=0), axis=1) for p in poses])
        assert got["step_trans_mae_m"] == pytest.approx(steps.mean(), rel=1e-12)
    assert zero["rmse_x"] > 0.1 and zero["forward_trans_cm"] == pytest.approx(10.0)  # each forward step 10 cm
    # a compared set may not take a reference row's (or another row's) label: exit 2, one line, nothing written
    for label in ("Zero motion", "Dead reckoning", "Open3D RGB-D odometry", "Egomotion (re-trained)"):
        capsys.readouterr()
        assert main(["vo", "eval", "--models", str(tmp_path / "re"), "--compare", f"{label}={tmp_path / 're'}",
                     "--tours", str(tmp_path / "tours"), "--max-steps", "20", "--quiet",
                     "--out", str(tmp_path / "bad")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "--compare" in err[0] and label in err[0], err
        assert not (tmp_path / "bad").exists()


def test_cli_eval_refine_rows(tmp_path, capsys):
    """``--refine`` adds a ``+ Open3D`` row per learned row (``+ TTA + Open3D`` with ``--tta``) that counts
    the steps whose odometry it kept; the plain rows keep their numbers; models without their validation
    errors exit 2 with one line, writing nothing."""
    assert main(["scenes", "make", "--count", "1", "--seed", "4", "--out", str(tmp_path / "scenes")]) == 0
    assert main(["tours", "make", "--scenes", str(tmp_path / "scenes"), "--short-count", "0",
                 "--out", str(tmp_path / "tours")]) == 0
    _write_val_mae(_models(tmp_path / "re"))
    base = ["vo", "eval", "--models", str(tmp_path / "re"), "--tours", str(tmp_path / "tours"), "--max-steps", "30",
            "--no-open3d", "--quiet", "--actuation-noise", "ILQR:1.0"]

    def rows(out, *extra):
        assert main(base + ["--out", str(tmp_path / out), *extra]) == 0
        return {r["method"]: r for r in json.loads((tmp_path / out / "results.json").read_text())["rows"]}

    plain, refined, both = rows("e0"), rows("e1", "--refine"), rows("e2", "--refine", "--tta", "--tta-swap")
    vo = "Egomotion (re-trained)"
    assert list(refined) == [vo, f"{vo} + Open3D", "Dead reckoning", "Zero motion"]
    assert list(both) == [vo, f"{vo} + TTA", f"{vo} + TTA (swap)", f"{vo} + TTA + Open3D", "Dead reckoning",
                          "Zero motion"]
    # the swap-only TTA leaves forward steps as predicted and averages the turns with their swap
    swap = both[f"{vo} + TTA (swap)"]
    assert swap["left_steps"] > 0 and swap["left_rot_deg"] != plain[vo]["left_rot_deg"]
    if swap["forward_steps"]:
        assert swap["forward_trans_cm"] == pytest.approx(plain[vo]["forward_trans_cm"], rel=1e-6)
    assert all(refined[vo][k] == plain[vo][k] for k in ("rmse_x", "ate_m", "step_trans_mae_m"))
    r = refined[f"{vo} + Open3D"]
    assert 0 <= r["refined_steps"] <= r["moving_steps"] <= 30 and r["moving_steps"] > 0
    # an untrained model's predictions are far off; where Open3D's result is kept, it is the better one
    assert r["refined_steps"] == 0 or r["step_trans_mae_m"] != plain[vo]["step_trans_mae_m"]
    # the odometry on frames of another size (the camera's own, say): the model's rows keep their numbers
    sharp = rows("e3", "--refine", "--refine-size", "48")
    assert all(sharp[vo][k] == plain[vo][k] for k in ("rmse_x", "ate_m", "step_trans_mae_m"))
    assert sharp[f"{vo} + Open3D"]["odometry_frames"].startswith("rendered at 48x48")
    assert r["odometry_frames"].startswith("rendered at 32x32")
    assert sharp[f"{vo} + Open3D"]["moving_steps"] == r["moving_steps"]
    assert r["odometry_depth_correction"] is None  # clean frames: nothing to correct
    # Redwood frames: the odometry reads the depth corrected by the table, unless told to read it raw
    noisy = rows("e4", "--refine", "--sensor-noise", "gaussian:0.1,redwood:1")
    raw = rows("e5", "--refine", "--sensor-noise", "gaussian:0.1,redwood:1", "--refine-raw-depth")
    assert noisy[f"{vo} + Open3D"]["odometry_depth_correction"] == "redwood"
    assert noisy[f"{vo} + Open3D"]["odometry_frames"].endswith("depth corrected by the redwood calibration")
    assert raw[f"{vo} + Open3D"]["odometry_depth_correction"] is None
    assert "corrected" not in raw[f"{vo} + Open3D"]["odometry_frames"]
    assert all(noisy[vo][k] == raw[vo][k] for k in ("rmse_x", "ate_m", "step_trans_mae_m"))  # the model reads raw depth
    assert noisy[f"{vo} + Open3D"]["step_trans_mae_m"] != raw[f"{vo} + Open3D"]["step_trans_mae_m"]  # the odometry does not
    _models(tmp_path / "bare")
    capsys.readouterr()
    for extra, word in ((["--refine"], "results.json"), (["--refine", "--refine-size", "8"], "16 px"),
                        (["--refine", "--refine-size", "4x"], "--refine-size")):
        models = "bare" if word == "results.json" else "re"
        assert main(["vo", "eval", "--models", str(tmp_path / models), "--tours", str(tmp_path / "tours"),
                     "--no-open3d", "--quiet", *extra, "--out", str(tmp_path / "bad")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and word in err[0] and not (tmp_path / "bad").exists(), err


def test_vo_step_flops_are_the_closed_form_of_its_convolutions_and_matmuls():
    """vo bench's ``step_gflop`` (torch's flop counter, forward and backward) against the closed form:
    a convolution or linear layer costs ``2 * MACs`` forward, the same again for the weights' gradient,
    and again for its input's gradient unless its input needs none (the first layer: the frames)."""
    import torch
    from torch import nn

    from posenoise.seeding import torch_generator
    from posenoise.vo.bench import matmul_gflops, step_gflop
    from posenoise.vo.model import VOModel

    model = VOModel((32, 32), base_width=8, generator=torch_generator(0)).train()
    x, target = torch.rand(4, 8, 32, 32), torch.zeros(4, 3)
    expected, first = [], []

    def hook(m, inputs, out):
        if isinstance(m, nn.Conv2d):
            macs = out.numel() * (m.in_channels // m.groups) * m.kernel_size[0] * m.kernel_size[1]
        else:
            macs = out.numel() * m.in_features
        expected.append(2 * macs * (2 + bool(inputs[0].requires_grad)))
        first.append(not inputs[0].requires_grad)

    handles = [m.register_forward_hook(hook) for m in model.modules() if isinstance(m, (nn.Conv2d, nn.Linear))]
    model(x)
    for h in handles:
        h.remove()
    assert sum(first) == 1  # the first convolution alone reads a tensor without gradient
    got = step_gflop(model, x, target) * x.shape[0] * 1e9
    assert got == pytest.approx(sum(expected), rel=1e-9)
    assert all(p.grad is None for p in model.parameters())
    assert matmul_gflops(n=64, repeats=2) > 0
    # the convolution reference's count is what the flop counter counts for it
    from torch.utils.flop_counter import FlopCounterMode

    from posenoise.vo.bench import conv_flop, conv_gflops
    with FlopCounterMode(display=False) as counter:
        torch.nn.functional.conv2d(torch.rand(2, 16, 8, 8), torch.rand(8, 16, 3, 3), padding=1)
    assert counter.get_total_flops() == conv_flop(16, 8, 2)
    assert conv_gflops(channels=16, hw=8, batch=2, repeats=2) > 0

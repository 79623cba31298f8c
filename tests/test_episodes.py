"""Episodes (posenoise.emqa.episodes): one tour's memory inputs and targets, built, saved, read back."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from posenoise.datasets.houses import generate_house
from posenoise.datasets.navigation import build_navgrid
from posenoise.datasets.render import Camera, renderer_cache
from posenoise.datasets.tours import generate_tour, render_tour, short_tours
from posenoise.emqa.episodes import EpisodeError, build_episode, load_episode, save_episode
from posenoise.emqa.memory import build_memory
from posenoise.robustness.pose_sources import tour_poses


@pytest.fixture(scope="module")
def house():
    scene = generate_house(4, num_rooms=3)
    grid = build_navgrid(scene)
    tour = generate_tour(scene, grid, spec="emqa", seed=0)
    return scene, grid, tour


def test_gt_episode_round_trip_and_memory(house, tmp_path):
    scene, grid, tour = house
    short = short_tours(tour, length=30, count=1, seed=0)[0]
    cam = Camera(32, 32, 90.0)
    ep = build_episode(short, scene, truth=short.poses, estimate=short.poses, pose_source="gt", camera=cam,
                       cell_size_m=0.1, crop_cells=48, min_instance_pixels=10)
    assert ep.map_frame.shape == (48, 48) and ep.pose_rmse_m == 0.0
    assert ep.selected.shape == (len(ep.projection), 13) and ep.labels.shape == (len(ep.projection),)
    np.testing.assert_array_equal(ep.selected.argmax(1).numpy(), ep.labels)  # oracle one-hot of the true labels
    assert len(ep.questions) == ep.answers.shape[0] > 0 and ep.answers.any(axis=(1, 2)).all()
    # every answer cell is a GT cell of the asked category
    for q, a in zip(ep.questions, ep.answers):
        assert np.all(ep.gt_semantic[a] == q.label)
    path = save_episode(ep, tmp_path)
    back = load_episode(path)
    assert back.questions == ep.questions and back.map_frame == ep.map_frame
    np.testing.assert_array_equal(back.answers, ep.answers)
    np.testing.assert_array_equal(back.gt_instance, ep.gt_instance)
    torch.testing.assert_close(back.selected, ep.selected)  # one-hot survives float16 exactly
    m1 = build_memory(ep.selected, ep.projection, update="mean")
    m2 = build_memory(back.selected, back.projection, update="mean")
    torch.testing.assert_close(m1.features, m2.features)
    torch.testing.assert_close(m1.observed, m2.observed)


def test_per_step_volumes_are_the_frames_features_pooled_and_survive_a_round_trip(house, tmp_path):
    scene, grid, tour = house
    short = short_tours(tour, length=12, count=1, seed=0)[0]
    cam = Camera(32, 32, 90.0)
    kw = dict(truth=short.poses, estimate=short.poses, pose_source="gt", camera=cam, cell_size_m=0.1, crop_cells=48,
              min_instance_pixels=10)
    ep = build_episode(short, scene, step_side=8, **kw)
    assert ep.steps.shape == (short.num_frames, 13, 8, 8) and ep.steps.dtype == torch.float16
    # oracle one-hot features averaged over 4 x 4 blocks: each block's share of each label
    obs = render_tour(short, renderer_cache(scene, cam.hfov_deg, {})((32, 32)))
    onehot = np.eye(13, dtype=np.float64)[obs.semantic]  # (T, 32, 32, 13)
    share = onehot.reshape(short.num_frames, 8, 4, 8, 4, 13).mean(axis=(2, 4)).transpose(0, 3, 1, 2)
    np.testing.assert_allclose(ep.steps.float().numpy(), share, atol=1e-3)  # float16 of multiples of 1/16
    back = load_episode(save_episode(ep, tmp_path))
    torch.testing.assert_close(back.steps, ep.steps, rtol=0, atol=0)
    assert ep.crop_cells == back.crop_cells == 48
    # without them (step_side 0, and every file written before they existed) the episode has none
    plain = build_episode(short, scene, **{**kw, "crop_cells": None})
    back = load_episode(save_episode(plain, tmp_path / "plain"))
    assert plain.steps is None and back.steps is None and plain.crop_cells is None and back.crop_cells is None
    # a file written before the volumes and the crop size were stored loads without them
    with np.load(save_episode(ep, tmp_path / "old"), allow_pickle=False) as z:
        old = {k: z[k] for k in z.files if k not in ("steps", "crop_cells")}
    np.savez_compressed(tmp_path / "old" / "legacy.npz", **old)
    legacy = load_episode(tmp_path / "old" / "legacy.npz")
    assert legacy.steps is None and legacy.crop_cells is None and legacy.questions == ep.questions
    with pytest.raises(EpisodeError, match=r"side must be a whole number >= 0 \(0: none\)\. Got -1"):
        build_episode(short, scene, step_side=-1, **kw)


def test_the_pixel_space_lifts_a_top_down_answer_through_each_pixels_cell(house, tmp_path):
    from posenoise.emqa.episodes import pixel_space
    from posenoise.metrics import answer_scores

    scene, grid, tour = house
    short = short_tours(tour, length=30, count=1, seed=0)[0]
    ep = build_episode(short, scene, truth=short.poses, estimate=short.poses, pose_source="gt", camera=Camera(32, 32, 90.0),
                       cell_size_m=0.1, crop_cells=48, min_instance_pixels=10, pixel_stride=2)
    assert ep.pixel_cells.shape == ep.pixel_instances.shape == (short.num_frames, 16, 16)
    back = load_episode(save_episode(ep, tmp_path))
    np.testing.assert_array_equal(back.pixel_cells, ep.pixel_cells)
    np.testing.assert_array_equal(back.pixel_instances, ep.pixel_instances)
    perfect, shifted = [], []
    for q, answer in enumerate(ep.answers):
        pred, gt = pixel_space(ep, q, answer.astype(np.float32))
        lands = (ep.pixel_cells >= 0) & answer.reshape(-1)[np.maximum(ep.pixel_cells, 0)]
        # a perfect top-down answer is 1 exactly on the pixels whose depth lands in the answer's cells
        np.testing.assert_array_equal(pred, lands.astype(np.float32))
        assert gt.any() and bool(np.all(pred[gt & lands] == 1.0))
        perfect.append((pred, gt))
        shifted.append(pixel_space(ep, q, np.roll(answer, 6, axis=1).astype(np.float32)))
    # the GT is the answer instances' own pixels: a perfect answer scores well above one moved by 6 cells
    # (measured pooled IoU 0.62, recall 0.91, against 0.22: at 10 cm cells, floor and neighbours' pixels
    # land in the footprint's cells too, so even a perfect answer is not 1 over all pixels)
    good = answer_scores([p for p, _ in perfect], [g for _, g in perfect])
    bad = answer_scores([p for p, _ in shifted], [g for _, g in shifted])
    assert good.pooled_iou > 0.5 and good.pooled_iou > 2 * bad.pooled_iou, (good.pooled_iou, bad.pooled_iou)
    with pytest.raises(EpisodeError, match="keeps no pixel output space"):
        pixel_space(build_episode(short, scene, truth=short.poses, estimate=short.poses, pose_source="gt",
                                  camera=Camera(32, 32, 90.0), cell_size_m=0.1, crop_cells=48), 0, ep.answers[0])


def test_noisy_episode_moves_the_memory_not_the_gt(house):
    scene, grid, tour = house
    short = short_tours(tour, length=30, count=1, seed=0)[0]
    cam = Camera(32, 32, 90.0)
    kw = dict(camera=cam, cell_size_m=0.1, crop_cells=None, min_instance_pixels=10)
    gt = build_episode(short, scene, truth=short.poses, estimate=short.poses, pose_source="gt", **kw)
    track = tour_poses("independent:ILQR:2.0", short, grid, np.random.default_rng(0))
    noisy = build_episode(short, scene, truth=track.truth, estimate=track.estimate, pose_source=track.source, **kw)
    assert noisy.pose_rmse_m > 0.01
    np.testing.assert_array_equal(noisy.gt_semantic, gt.gt_semantic)  # whole-house grid: same GT
    assert noisy.questions == gt.questions  # same true frames, same questions
    assert not torch.equal(torch.unique(noisy.projection.cell), torch.unique(gt.projection.cell))


def test_poses_of_the_wrong_shape_are_refused(house):
    scene, grid, tour = house
    short = short_tours(tour, length=30, count=1, seed=0)[0]
    with pytest.raises(EpisodeError, match=r"truth and estimate must be \(\d+, 3\) poses\. Got \(\d+, 3\) and \(\d+, 3\)"):
        build_episode(short, scene, truth=short.poses, estimate=short.poses[:-1], pose_source="gt",
                      camera=Camera(32, 32, 90.0), cell_size_m=0.1, crop_cells=None)


def test_bad_episode_files_name_themselves(tmp_path):
    with pytest.raises(EpisodeError, match="no such episode file"):
        load_episode(tmp_path / "missing.npz")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(EpisodeError, match="bad.npz: not a readable episode file"):
        load_episode(bad)


def test_memory_build_cli_and_its_errors(tmp_path, capsys):
    from posenoise.cli import main

    assert main(["scenes", "make", "--count", "1", "--seed", "3", "--out", str(tmp_path / "scenes")]) == 0
    assert main(["tours", "make", "--scenes", str(tmp_path / "scenes"), "--short-count", "2", "--out",
                 str(tmp_path / "tours")]) == 0
    common = ["--tours", str(tmp_path / "tours"), "--profile", "smoke", "--set", "qa.min_instance_pixels=5", "--quiet"]
    assert main(["memory", "build", *common, "--short", "--pose", "independent:ILQR:1.0",
                 "--out", str(tmp_path / "mem")]) == 0
    out = capsys.readouterr().out
    assert "2 episodes in" in out and "32x32 cells" in out  # smoke: crops of memory.crop_cells = 32
    files = sorted((tmp_path / "mem").glob("*.npz"))
    assert len(files) == 2 and load_episode(files[0]).pose_source == "independent:LoCoBot/ILQR:1"  # normalised
    assert load_episode(files[0]).steps.shape[2:] == (16, 16)  # the default per-step volumes
    for bad, msg in ((["--pose", "noisy"], "unknown pose source 'noisy'"),
                     (["--step-side", "-2"], "--step-side must be a whole number of cells >= 0"),
                     (["--pixel-stride", "-1"], "--pixel-stride must be a whole number >= 0"),
                     (["--features", "learned:" + str(tmp_path / "nothing")], "nothing does not exist"),
                     (["--features", "rednet"], "expected 'oracle' or 'learned:DIR'")):
        assert main(["memory", "build", *common, *bad, "--out", str(tmp_path / "m2")]) == 2
        err = capsys.readouterr().err
        assert msg in err and len(err.strip().splitlines()) == 1

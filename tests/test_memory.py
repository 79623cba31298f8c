"""Scene memory (posenoise.emqa.memory): projection against analytic scenes and an independent
numpy implementation, the highest point per cell, the update rules, the temporal bits, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from posenoise.datasets.houses import generate_house
from posenoise.datasets.navigation import build_navgrid
from posenoise.datasets.render import Camera, Renderer
from posenoise.datasets.scenes import CAMERA_HEIGHT_M
from posenoise.datasets.topdown import MapFrame, map_frame_for_scene, observed_mask
from posenoise.emqa.memory import (SceneMemoryError, bare_scatter, build_memory, crop_frame, pixel_cells,
                                   project_frames, restrict, temporal_segments)

CAM = Camera(32, 24, 90.0)
GRID = MapFrame(-5.0, -5.0, 0.05, 200, 200)


def wall_depth(distance: float, camera: Camera = CAM) -> np.ndarray:
    """z-depth of a wall facing the camera at ``distance``: the same for every pixel."""
    return np.full((camera.height, camera.width), distance, dtype=np.float32)


@pytest.mark.parametrize("yaw", [0.0, math.pi / 2, -2.4])
def test_every_wall_pixel_lands_in_its_cell(yaw):
    """A fronto-parallel wall 2 m ahead: pixel column u sees the wall point at lateral offset
    2 (u + 0.5 - cx) / fx; each kept pixel's cell is that point's cell, rows above camera + 0.5 m are dropped."""
    x0, z0, dist = 0.37, -0.81, 2.0
    proj = project_frames(wall_depth(dist)[None], np.array([[x0, z0, yaw]]), CAM, GRID)
    fwd = np.array([-math.sin(yaw), -math.cos(yaw)])  # the agent looks along -z rotated by yaw
    right = np.array([math.cos(yaw), -math.sin(yaw)])
    expected = {}
    for v in range(CAM.height):
        y = CAMERA_HEIGHT_M - dist * (v + 0.5 - CAM.height / 2) / CAM.fy
        if y > CAMERA_HEIGHT_M + 0.5:
            continue  # the height filter
        for u in range(CAM.width):
            xz = np.array([x0, z0]) + dist * fwd + dist * (u + 0.5 - CAM.width / 2) / CAM.fx * right
            rc = GRID.world_to_map(xz)
            cell = int(rc[0] * GRID.cols + rc[1])
            if cell not in expected or y > expected[cell][0]:
                expected[cell] = (y, v * CAM.width + u)
    got = {int(c): int(p) for c, p in zip(proj.cell, proj.pixel)}
    assert set(got) == set(expected)
    # the highest point of each cell is the topmost kept row of the wall in that cell
    assert all(got[c] == expected[c][1] for c in got)
    assert torch.all(proj.height <= CAMERA_HEIGHT_M + 0.5)


def test_height_filter_drops_points_above_camera_plus_half_a_metre():
    # wall 4 m away: rows with ry < -0.125 are above camera + 0.5 m; at 90 deg HFOV, 24 rows
    dist = 4.0
    proj = project_frames(wall_depth(dist)[None], np.zeros((1, 3)), CAM, GRID)
    kept_rows = {int(p) // CAM.width for p in proj.pixel}
    for v in range(CAM.height):
        y = CAMERA_HEIGHT_M - dist * (v + 0.5 - CAM.height / 2) / CAM.fy
        # a row is represented in the projection iff it passes the filter (and is the top of its cell)
        if y > CAMERA_HEIGHT_M + 0.5:
            assert v not in kept_rows
    assert min(kept_rows) == min(v for v in range(CAM.height)
                                 if CAMERA_HEIGHT_M - dist * (v + 0.5 - CAM.height / 2) / CAM.fy <= CAMERA_HEIGHT_M + 0.5)


def test_invalid_depth_and_points_outside_the_grid_are_dropped():
    d = wall_depth(2.0)
    d[:, :10] = 0.0
    d[:, 10:12] = np.nan
    d[:, 12:14] = np.inf
    d[:, 14] = -np.inf
    d[:, 15] = -1.0
    proj = project_frames(d[None], np.zeros((1, 3)), CAM, GRID)
    assert len(proj) > 0 and int((proj.pixel % CAM.width).min()) >= 16
    far = project_frames(wall_depth(2.0)[None], np.array([[100.0, 0.0, 0.0]]), CAM, GRID)
    assert len(far) == 0


def _house_frames(n: int = 12):
    scene = generate_house(3, num_rooms=3)
    grid = build_navgrid(scene)
    rng = np.random.default_rng(0)
    cells = grid.largest_component().sample_navigable(rng, n)
    poses = np.column_stack([cells[:, 0], cells[:, 1], rng.uniform(-math.pi, math.pi, n)])
    cam = Camera(40, 30, 90.0)
    r = Renderer(scene, cam)
    obs = [r.render(p) for p in poses]
    return scene, cam, poses, np.stack([o.depth for o in obs]), np.stack([o.semantic for o in obs])


def test_observed_mask_equals_the_cells_hit_by_an_independent_projection():
    scene, cam, poses, depths, _ = _house_frames()
    frame = map_frame_for_scene(scene, cell_size_m=0.1)
    proj = project_frames(depths, poses, cam, frame)
    mem = build_memory(torch.ones(len(poses), 1, cam.height, cam.width), proj, update="mean")
    ref = observed_mask(frame, depths, poses, fx=cam.fx, fy=cam.fy, cx=cam.width / 2, cy=cam.height / 2)
    assert ref.sum() > 100
    np.testing.assert_array_equal(mem.observed.numpy(), ref)
    # frames split over kernel calls and threads, and the scan of the cell table instead of the sort of
    # the touched cells (a small map: many points per cell), change nothing
    import posenoise.emqa.memory as M
    small = MapFrame(frame.x_min, frame.z_min, 0.5, 8, 8)
    ref_small = project_frames(depths, poses, cam, small)
    old, threads = M._CHUNK_POINTS, torch.get_num_threads()
    try:
        M._CHUNK_POINTS = cam.width * cam.height * 2
        for n in (1, 3):
            torch.set_num_threads(n)
            for a, b in ((proj, project_frames(depths, poses, cam, frame)),
                         (ref_small, project_frames(depths, poses, cam, small))):
                for x, y in ((a.frame, b.frame), (a.cell, b.cell), (a.pixel, b.pixel), (a.height, b.height)):
                    torch.testing.assert_close(x, y, rtol=0, atol=0)
    finally:
        M._CHUNK_POINTS = old
        torch.set_num_threads(threads)
    assert len(ref_small) > 0
    small_ref = observed_mask(small, depths, poses, fx=cam.fx, fy=cam.fy, cx=cam.width / 2, cy=cam.height / 2)
    np.testing.assert_array_equal(build_memory(torch.ones(len(poses), 1, cam.height, cam.width), ref_small,
                                               update="mean").observed.numpy(), small_ref)


def test_flat_floor_ties_go_to_the_lowest_pixel_and_heights_above_the_quantum_are_ordered():
    """Looking straight down is not possible, so: the floor seen by the bottom rows (height 0 up to
    rounding) ties within a cell and the lowest pixel index wins; a point 1 mm higher wins over it."""
    cam = Camera(16, 16, 90.0)
    rows = np.arange(cam.height)
    ry = (rows + 0.5 - cam.height / 2) / cam.fy
    depth = np.zeros((cam.height, cam.width), np.float32)
    lower = ry > 0
    depth[lower] = (CAMERA_HEIGHT_M / ry[lower])[:, None]  # the floor plane, y = 0
    grid = MapFrame(-20.0, -20.0, 1.0, 40, 40)  # 1 m cells: many floor pixels per cell
    proj = project_frames(depth[None], np.zeros((1, 3)), cam, grid)
    d64 = depth.astype(np.float64).ravel()
    pix = np.arange(d64.size)
    u = pix % cam.width
    wx = d64 * (u + 0.5 - cam.width / 2) / cam.fx
    wz = -d64
    cell = np.floor((wz + 20.0) / 1.0) * 40 + np.floor((wx + 20.0) / 1.0)
    ok = d64 > 0
    expected = {int(c): int(pix[ok][cell[ok] == c].min()) for c in np.unique(cell[ok])}
    assert {int(c): int(p) for c, p in zip(proj.cell, proj.pixel)} == expected
    assert any(int((cell[ok] == c).sum()) > 1 for c in expected)  # real ties were broken
    # raise one non-first pixel of a shared cell by 1 mm (a shorter depth on its ray): it wins
    c0 = next(c for c in expected if int((cell[ok] == c).sum()) > 1)
    other = int(pix[ok][cell[ok] == c0].max())
    vv, uu = divmod(other, cam.width)
    depth[vv, uu] -= np.float32(0.001 / ry[vv])
    again = project_frames(depth[None], np.zeros((1, 3)), cam, grid)
    assert {int(c): int(p) for c, p in zip(again.cell, again.pixel)}[c0] == other


def test_pixel_cells_are_the_projections_cells_and_stride_samples_them():
    scene, cam, poses, depths, _ = _house_frames(6)
    frame = map_frame_for_scene(scene, cell_size_m=0.1)
    full = pixel_cells(depths, poses, cam, frame)
    assert full.shape == (6, cam.height, cam.width) and int((full >= 0).sum()) > 1000
    # every highest point of the projection lies in the cell its pixel lands in
    proj = project_frames(depths, poses, cam, frame)
    flat = full.reshape(6, -1)
    torch.testing.assert_close(flat[proj.frame, proj.pixel], proj.cell, rtol=0, atol=0)
    # and a pixel with no cell is one the projection drops: no highest point comes from it
    assert not bool((flat[proj.frame, proj.pixel] < 0).any())
    # stride 3: the pixels 1, 4, 7, ... of the full-resolution answer
    torch.testing.assert_close(pixel_cells(depths, poses, cam, frame, stride=3), full[:, 1::3, 1::3], rtol=0, atol=0)
    d = wall_depth(2.0)[None].copy()
    d[0, :, :8] = np.nan
    assert bool((pixel_cells(d, np.zeros((1, 3)), CAM, GRID)[0, :, :8] == -1).all())
    with pytest.raises(SceneMemoryError, match="pixel stride must be a positive whole number"):
        pixel_cells(depths, poses, cam, frame, stride=0)


def test_one_row_per_frame_and_cell_sorted_by_frame():
    scene, cam, poses, depths, _ = _house_frames(6)
    proj = project_frames(depths, poses, cam, map_frame_for_scene(scene, cell_size_m=0.1))
    key = proj.frame * (proj.map_frame.rows * proj.map_frame.cols) + proj.cell
    assert torch.all(key[1:] > key[:-1])


def test_temporal_bit_of_a_cell_seen_only_in_segment_k_is_bit_k():
    t, segments, k = 40, 20, 7
    depths = np.zeros((t, CAM.height, CAM.width), np.float32)
    seg = temporal_segments(t, segments).numpy()
    np.testing.assert_array_equal(seg, np.arange(t) * segments // t)
    depths[seg == k] = 2.0  # only the frames of segment k see anything
    proj = project_frames(depths, np.zeros((t, 3)), CAM, GRID)
    mem = build_memory(torch.ones(t, 1, CAM.height, CAM.width), proj, update="max", segments=segments)
    seen = mem.observed
    assert seen.any()
    bits = mem.temporal[:, seen]  # (S, n cells)
    assert torch.all(bits[k]) and not bits[torch.arange(segments) != k].any()
    assert not mem.temporal[:, ~seen].any()


def test_mean_max_and_gru_updates_by_hand():
    # three frames of the same wall from the same pose: every cell gets the same pixel in each frame
    t = 3
    proj = project_frames(np.stack([wall_depth(2.0)] * t), np.zeros((t, 3)), CAM, GRID)
    g = torch.Generator().manual_seed(0)
    feats = torch.randn(t, 4, CAM.height, CAM.width, generator=g)
    first = proj.frame == 0
    cells, pix = proj.cell[first], proj.pixel[first]
    per_frame = feats.reshape(t, 4, -1)[:, :, pix]  # (T, C, n)
    r, c = cells // GRID.cols, cells % GRID.cols
    mean = build_memory(feats, proj, update="mean")
    torch.testing.assert_close(mean.features[:, r, c], per_frame.mean(0))
    mx = build_memory(feats, proj, update="max")
    torch.testing.assert_close(mx.features[:, r, c], per_frame.amax(0))
    torch.manual_seed(1)
    cell = torch.nn.GRUCell(4, 6)
    gru = build_memory(feats, proj, update="gru", gru=cell)
    h = torch.zeros(cells.numel(), 6)
    for k in range(t):
        h = cell(per_frame[k].T, h)
    torch.testing.assert_close(gru.features[:, r, c], h.T)
    assert gru.features.shape == (6, GRID.rows, GRID.cols)
    assert torch.all(gru.features[:, ~gru.observed] == 0)
    # gradients reach the GRU through the memory
    gru.features.sum().backward()
    assert cell.weight_ih.grad is not None and cell.weight_ih.grad.abs().sum() > 0


def test_crop_is_centred_on_the_observed_cells_and_restrict_keeps_them():
    proj = project_frames(wall_depth(2.0)[None], np.array([[1.0, 1.0, 0.0]]), CAM, GRID)
    sub = crop_frame(GRID, proj, 100)  # the wall is 4 m = 80 cells wide
    assert sub.shape == (100, 100)
    inner = restrict(proj, sub)
    assert len(inner) == len(proj)
    rc = inner.cells_rc()
    centre = np.unique(rc, axis=0).mean(axis=0)
    assert np.all(np.abs(centre - 49.5) <= 1)
    # the same world points: cell centres agree between grids
    np.testing.assert_allclose(sub.map_to_world(rc), GRID.map_to_world(proj.cells_rc()), atol=1e-9)
    tiny = restrict(proj, crop_frame(GRID, proj, 3))
    assert 0 < len(tiny) < len(proj)


def test_a_large_grid_gives_the_projection_of_a_small_one_restricted():
    """A frame that touches few of the grid's cells has its touched cells sorted, one that touches at
    least 1/16 of them has the cell table scanned: the same highest point per (frame, cell) either way."""
    rng = np.random.default_rng(3)
    depth = rng.uniform(0.3, 6.0, (5, CAM.height, CAM.width)).astype(np.float32)
    depth[:, :3] = 0.0  # some invalid pixels
    poses = np.column_stack([rng.uniform(-1, 1, 5), rng.uniform(-1, 1, 5), rng.uniform(-np.pi, np.pi, 5)])
    small = MapFrame(-7.0, -7.0, 0.05, 280, 280)  # 78 400 cells, ~470 touched a frame: sorted
    tiny = MapFrame(-1.0, -1.0, 0.05, 40, 40)  # 1600 cells, 8-148 touched: 2 frames scanned, 3 sorted
    huge = MapFrame(-30.0, -30.0, 0.05, 1200, 1200)
    for a, b in ((project_frames(depth, poses, CAM, huge), project_frames(depth, poses, CAM, tiny)),
                 (project_frames(depth, poses, CAM, small), project_frames(depth, poses, CAM, tiny))):
        r = restrict(a, b.map_frame)
        assert len(b) > 100
        for name in ("frame", "cell", "pixel"):
            assert torch.equal(getattr(r, name), getattr(b, name)), name
        assert torch.allclose(r.height, b.height)


def test_bare_scatter_is_the_max_per_cell():
    f = torch.tensor([[1.0], [3.0], [2.0]])
    out = bare_scatter(f, torch.tensor([0, 0, 2]), 3)
    torch.testing.assert_close(out, torch.tensor([[3.0], [0.0], [2.0]]))


def test_bad_input_is_a_clear_error():
    d = wall_depth(2.0)[None]
    with pytest.raises(SceneMemoryError, match=r"poses must be \(1, 3\)"):
        project_frames(d, np.zeros((2, 3)), CAM, GRID)
    with pytest.raises(SceneMemoryError, match="camera is"):
        project_frames(np.zeros((1, 10, 10)), np.zeros((1, 3)), CAM, GRID)
    with pytest.raises(SceneMemoryError, match="finite"):
        project_frames(d, np.array([[0.0, np.nan, 0.0]]), CAM, GRID)
    proj = project_frames(d, np.zeros((1, 3)), CAM, GRID)
    with pytest.raises(SceneMemoryError, match="update must be one of"):
        build_memory(torch.ones(1, 2, CAM.height, CAM.width), proj, update="sum")
    with pytest.raises(SceneMemoryError, match="features must be"):
        build_memory(torch.ones(1, 2, 5, 5), proj)
    with pytest.raises(SceneMemoryError, match="needs gru"):
        build_memory(torch.ones(1, 2, CAM.height, CAM.width), proj, update="gru")
    with pytest.raises(SceneMemoryError, match="takes 3-d"):
        build_memory(torch.ones(1, 2, CAM.height, CAM.width), proj, update="gru", gru=torch.nn.GRUCell(3, 4))
    with pytest.raises(SceneMemoryError, match="cell size"):
        restrict(proj, MapFrame(0.0, 0.0, 0.1, 10, 10))
    empty = project_frames(np.zeros((1, CAM.height, CAM.width)), np.zeros((1, 3)), CAM, GRID)
    with pytest.raises(SceneMemoryError, match="nothing to centre"):
        crop_frame(GRID, empty, 10)


def test_oracle_features_are_one_hot_and_label_noise_has_its_rate():
    from posenoise.emqa.features import FeatureError, oracle_features

    rng = np.random.default_rng(0)
    sem = rng.integers(0, 13, size=(4, 50, 60)).astype(np.uint8)
    f = oracle_features(sem)
    assert f.shape == (4, 13, 50, 60) and f.dtype == torch.float32
    torch.testing.assert_close(f.sum(1), torch.ones(4, 50, 60))
    np.testing.assert_array_equal(f.argmax(1).numpy(), sem)
    noisy = oracle_features(sem, label_noise=0.3, rng=np.random.default_rng(1)).argmax(1).numpy()
    changed = noisy != sem
    # 12,000 pixels: the flip rate within 4 standard deviations of 0.3; a flipped label is another class
    n = sem.size
    assert abs(changed.mean() - 0.3) < 4 * np.sqrt(0.3 * 0.7 / n)
    counts = np.bincount(((noisy.astype(int) - sem.astype(int)) % 13)[changed], minlength=13)
    assert counts[0] == 0 and counts[1:].min() > 0.7 * counts[1:].mean()  # uniform over the 12 other classes
    with pytest.raises(FeatureError, match="needs an rng"):
        oracle_features(sem, label_noise=0.1)
    with pytest.raises(FeatureError, match=r"lie in \[0, 13\)"):
        oracle_features(np.full((1, 2, 2), 13))
    with pytest.raises(FeatureError, match=r"\[0, 1\]"):
        oracle_features(sem, label_noise=1.5, rng=rng)


def test_memory_bench_cli(capsys):
    import json

    from posenoise.cli import main

    assert main(["memory", "bench", "--size", "32", "--cells", "64", "--frames", "4", "--repeats", "1",
                 "--features", "4", "--memory-dim", "4", "--json"]) == 0
    r = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert {"memory_fps", "scatter_fps", "ratio", "gru_fps"} <= set(r)
    assert r["memory_fps"] > 0 and r["scatter_fps"] > 0 and r["points_per_frame"] > 0
    assert main(["memory", "bench", "--frames", "0"]) == 2
    assert "--frames must be >= 1" in capsys.readouterr().err


def test_ego_train_smoke_writes_a_loadable_encoder_and_bad_files_name_themselves(tmp_path, capsys):
    from posenoise.cli import main
    from posenoise.emqa.features import FeatureError, learned_features, load_ego_model

    assert main(["ego", "train", "--profile", "smoke", "--out", str(tmp_path / "ego"), "--quiet"]) == 0
    assert "val pixel accuracy" in capsys.readouterr().out
    model, rec = load_ego_model(tmp_path / "ego/model.pt", feature_dim=8)
    assert rec["image_hw"] == [32, 32]
    rng = np.random.default_rng(0)
    f = learned_features(model, rng.integers(0, 255, (3, 32, 32, 3), dtype=np.uint8), np.ones((3, 32, 32), np.float32))
    assert f.shape == (3, 8, 32, 32)
    with pytest.raises(FeatureError, match="8-d features; this run expects 16-d"):
        load_ego_model(tmp_path / "ego/model.pt", feature_dim=16)
    bad = tmp_path / "truncated.pt"
    bad.write_bytes((tmp_path / "ego/model.pt").read_bytes()[:500])
    with pytest.raises(FeatureError, match="truncated.pt"):
        load_ego_model(bad)
    assert main(["ego", "train", "--profile", "smoke", "--out", str(tmp_path / "ego"), "--quiet"]) == 2  # no --force

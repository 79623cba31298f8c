"""Top-down GT maps and map transforms on analytic scenes."""

from __future__ import annotations

import numpy as np
import pytest

from posenoise.datasets.scenes import Material, Scene, SceneError, box_mesh, merge_meshes
from posenoise.datasets.topdown import (MapFrame, backproject_depth, map_frame_for_scene, observed_mask,
                                        topdown_maps)


def analytic_scene():
    """Floor slab [-2, 2] x [-2, 2] (top at y = 0); a table (cat 4, inst 1) with a cushion (cat 9,
    inst 2) on it, and a chair (cat 12, inst 3) standing apart."""
    parts = [box_mesh((-2, -0.1, -2), (2, 0.0, 2)),
             box_mesh((0.0, 0.0, 0.0), (1.0, 0.75, 0.5)),      # table
             box_mesh((0.2, 0.75, 0.1), (0.6, 0.9, 0.4)),      # cushion on the table
             box_mesh((-1.5, 0.0, -1.5), (-1.0, 0.45, -1.0))]  # chair
    v, f = merge_meshes(parts)
    cat = np.repeat([0, 4, 9, 12], 12)
    inst = np.repeat([0, 1, 2, 3], 12)
    return Scene(v, f, cat, inst, np.zeros(len(f)), (Material("m", (0.5, 0.5, 0.5)),))


def test_map_frame_transforms():
    scene = analytic_scene()
    frame = map_frame_for_scene(scene, cell_size_m=0.02)
    assert (frame.x_min, frame.z_min) == (-3.0, -3.0)  # 1 m padding
    assert frame.shape == (300, 300)
    rc = frame.world_to_map(np.array([[-3.0, -3.0], [-2.99, -2.97], [0.011, 0.0]]))
    assert rc.tolist() == [[0, 0], [1, 0], [150, 150]]  # rows = z, columns = x
    centres = frame.map_to_world(np.array([[0, 0], [150, 150]]))
    np.testing.assert_allclose(centres, [[-2.99, -2.99], [0.01, 0.01]])
    np.testing.assert_array_equal(frame.world_to_map(frame.map_to_world(rc)), rc)
    assert frame.contains(np.array([[-1, 0], [0, 0], [299, 300]])).tolist() == [False, True, False]
    with pytest.raises(SceneError):
        MapFrame(0.0, 0.0, 0.0, 10, 10)


def test_topdown_topmost_surface_sets_labels():
    scene = analytic_scene()
    maps = topdown_maps(scene, map_frame_for_scene(scene, cell_size_m=0.02))
    f = maps.frame

    def at(x, z):
        r, c = f.world_to_map(np.array([x, z]))
        return maps.semantic[r, c], maps.instance[r, c], maps.height[r, c]

    assert at(0.8, 0.25)[:2] == (4, 1) and at(0.8, 0.25)[2] == pytest.approx(0.75)  # table top
    assert at(0.4, 0.25)[:2] == (9, 2) and at(0.4, 0.25)[2] == pytest.approx(0.9)  # cushion above it
    assert at(-1.25, -1.25)[:2] == (12, 3)
    assert at(1.5, 1.5)[:2] == (0, 0) and np.isnan(at(1.5, 1.5)[2])  # bare floor: no object
    # Areas: table 1.0 x 0.5 m minus the cushion's 0.4 x 0.3 m; at 2 cm cells.
    assert np.count_nonzero(maps.instance == 2) == pytest.approx(20 * 15, abs=40)
    assert np.count_nonzero(maps.instance == 1) == pytest.approx(50 * 25 - 20 * 15, abs=60)
    assert set(np.unique(maps.semantic)) == {0, 4, 9, 12}


def test_backprojection_and_observed_mask():
    # A 3x3 depth image of 2 m; the centre pixel back-projects straight ahead (-z).
    pts, idx = backproject_depth(np.full((3, 3), 2.0), fx=1.5, fy=1.5, cx=1.5, cy=1.5)
    np.testing.assert_allclose(pts[4], [0.0, 0.0, -2.0])
    np.testing.assert_allclose(pts[0], [2.0 * -1 / 1.5, 2.0 / 1.5, -2.0])  # top-left: left and up
    assert idx.tolist() == list(range(9))
    frame = MapFrame(-5.0, -5.0, 0.1, 100, 100)
    depth = np.zeros((1, 3, 3))
    depth[0, 1, 1] = 2.0
    # At pose (1, 1, yaw 0) the centre ray hits (1, 1.25, -1): one observed cell.
    mask = observed_mask(frame, depth, np.array([[1.0, 1.0, 0.0]]), fx=1.5, fy=1.5, cx=1.5, cy=1.5)
    assert np.argwhere(mask).tolist() == [frame.world_to_map(np.array([1.0, -1.0])).tolist()]
    # The height filter drops points above camera + 0.5 m.
    high = np.zeros((1, 3, 3))
    high[0, 0, 1] = 3.0  # upper row: y = 1.25 + 3 / 1.5 = 3.25 m
    assert not observed_mask(frame, high, np.zeros((1, 3)), fx=1.5, fy=1.5, cx=1.5, cy=1.5).any()


def test_observed_mask_rotates_with_the_pose():
    # Turned left by 90 degrees the camera looks along -x: the centre ray from (1, 1) hits (-1, 1).
    frame = MapFrame(-5.0, -5.0, 0.1, 100, 100)
    depth = np.zeros((1, 3, 3))
    depth[0, 1, 1] = 2.0
    mask = observed_mask(frame, depth, np.array([[1.0, 1.0, np.pi / 2]]), fx=1.5, fy=1.5, cx=1.5, cy=1.5)
    assert np.argwhere(mask).tolist() == [frame.world_to_map(np.array([-1.0, 1.0])).tolist()]

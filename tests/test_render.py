"""The ray-cast camera: analytic depth, labels against the mesh, conventions, textures, determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest

from posenoise import geometry as g
from posenoise.datasets.render import (
    Camera,
    Observation,
    Renderer,
    RenderError,
    camera_pose,
    material_texture,
    render_bench,
    sample_poses,
)
from posenoise.datasets.scenes import Material, Room, Scene, box_mesh, merge_meshes, raycasting_scene

H_CAM = 1.25

PLAIN = Material("plain", (0.6, 0.6, 0.6), "solid")
TEXTURED = (
    Material("checker", (0.9, 0.9, 0.9), "checker", 0.2, (0.2, 0.2, 0.3)),
    Material("stripes", (0.7, 0.5, 0.4), "stripes", 0.1, (0.3, 0.2, 0.1)),
    Material("noise", (0.8, 0.8, 0.7), "noise", 0.3, (0.4, 0.4, 0.3)),
    Material("grain", (0.6, 0.4, 0.2), "grain", 0.05, (0.3, 0.15, 0.05)),
)


def make_scene(boxes, materials=(PLAIN,), **kw) -> Scene:
    """``boxes``: list of ``(lo, hi, category, instance, material)``; optional vertex transform ``rotate_yaw``."""
    parts = [box_mesh(lo, hi) for lo, hi, *_ in boxes]
    v, t = merge_meshes(parts)
    rep = lambda col, dt: np.repeat(np.array([b[col] for b in boxes], dtype=dt), 12)  # noqa: E731
    return Scene(v, t, rep(2, np.uint8), rep(3, np.int32), rep(4, np.int32), materials, **kw)


def rotated(scene: Scene, yaw: float, about: tuple[float, float]) -> Scene:
    """The scene rotated by ``yaw`` about the vertical axis through ``(x, z) = about``."""
    R = g.rotation_y(yaw)
    c = np.array([about[0], 0.0, about[1]])
    v = (scene.vertices - c) @ R.T + c
    return Scene(v, scene.triangles, scene.category, scene.instance, scene.material, scene.materials)


def wall_scene(d: float, pose, *, material: int = 0, materials=(PLAIN,)) -> Scene:
    """A 200 m x 200 m wall whose near face lies at distance ``d`` in front of the agent at ``pose``."""
    x, z, yaw = pose
    # At yaw 0 the agent looks along -z: the wall's near face is the plane z = z0 - d.
    wall = make_scene([((x - 100, -100, z - d - 0.5), (x + 100, 100, z - d), 0, 0, material)], materials)
    return rotated(wall, yaw, (x, z))


# ---- camera --------------------------------------------------------------------------------


def test_camera_intrinsics_match_habitat_hfov90():
    cam = Camera(640, 480)
    # SMNet's camera: 640x480 at HFOV 90 has fx = 320; square pixels, centre at (W/2, H/2).
    np.testing.assert_allclose(cam.intrinsics(), [[320, 0, 320], [0, 320, 240], [0, 0, 1]], atol=1e-9)
    cam = Camera(128, 96, hfov_deg=60.0)
    assert cam.fx == pytest.approx(64 / math.tan(math.radians(30)))
    assert cam.fy == cam.fx


def test_ray_directions_back_project_pixel_centres():
    cam = Camera(8, 6)
    d = cam.ray_directions()
    assert d.shape == (6, 8, 3) and d.dtype == np.float32
    # x = z (u + 0.5 - cx) / fx, y_image = z (v + 0.5 - cy) / fy; Habitat camera frame = (x, -y, -z).
    u, v = 5, 1
    np.testing.assert_allclose(d[v, u], [(u + 0.5 - 4) / 4, -(v + 0.5 - 3) / 4, -1.0], atol=1e-7)


@pytest.mark.parametrize("args", [(0, 10), (10, 0), (-4, 4), (10.5, 10), (True, 4), ("64", 64),
                                  (64, 64, 0.0), (64, 64, 180.0), (64, 64, -10.0), (64, 64, float("nan"))])
def test_bad_cameras_raise(args):
    with pytest.raises(RenderError):
        Camera(*args)


def test_bad_renderer_options_raise():
    scene = wall_scene(3.0, (0.0, 0.0, 0.0))
    with pytest.raises(RenderError):
        Renderer(scene, Camera(8, 8), max_depth_m=0.0)
    with pytest.raises(RenderError):
        Renderer(scene, Camera(8, 8), texels_per_m=48)
    with pytest.raises(RenderError):
        Renderer(scene, (8, 8))
    r = Renderer(scene, Camera(8, 8))
    with pytest.raises(RenderError):
        r.render((0.0, 0.0))
    with pytest.raises(RenderError):
        r.render((0.0, float("nan"), 0.0))
    with pytest.raises(RenderError):
        r.render_se3(np.eye(3))
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(RenderError):
        r.render_se3(bad)


# ---- depth -----------------------------------------------------------------------------------


@pytest.mark.parametrize("size", [(32, 24), (17, 11), (64, 64)])
@pytest.mark.parametrize("pose", [(0.0, 0.0, 0.0), (1.3, -2.2, 0.7), (-0.4, 3.1, -2.5)])
def test_fronto_parallel_wall_has_constant_z_depth(size, pose):
    d = 3.7
    r = Renderer(wall_scene(d, pose), Camera(*size))
    obs = r.render(pose)
    assert obs.depth.shape == (size[1], size[0]) and obs.depth.dtype == np.float32
    # z-depth, not ray length: every pixel (corners included) sees the plane at exactly d.
    np.testing.assert_allclose(obs.depth, d, atol=1e-3)


def test_render_equals_render_se3_of_the_lifted_pose():
    pose = (0.5, -1.0, 0.9)
    r = Renderer(wall_scene(2.5, pose), Camera(24, 16))
    a = r.render(pose)
    b = r.render_se3(g.se2_to_se3(np.array(pose), height_m=H_CAM))
    np.testing.assert_allclose(a.depth, b.depth, atol=1e-5)
    np.testing.assert_allclose(camera_pose(pose, height_m=H_CAM), g.se2_to_se3(np.array(pose), height_m=H_CAM),
                               atol=1e-12)


def test_beyond_max_depth_or_no_hit_is_zero():
    pose = (0.0, 0.0, 0.0)
    far = Renderer(wall_scene(12.0, pose), Camera(16, 16))
    obs = far.render(pose)
    assert np.all(obs.depth == 0.0)
    # Facing away from the wall: nothing is hit at all -> depth 0, labels 0, black.
    away = far.render((0.0, 0.0, math.pi))
    assert np.all(away.depth == 0.0)
    assert np.all(away.semantic == 0) and np.all(away.instance == 0) and np.all(away.rgb == 0)
    # A custom max depth: the same wall at 12 m is valid below 15 m.
    near = Renderer(wall_scene(12.0, pose), Camera(16, 16), max_depth_m=15.0)
    np.testing.assert_allclose(near.render(pose).depth, 12.0, atol=1e-3)


def test_floor_depth_below_the_horizon():
    # An infinite-looking floor (top face at y = 0): a pixel in row v below the centre looks down
    # with slope (v + 0.5 - cy) / fy, so it meets the floor at z-depth h * fy / (v + 0.5 - cy).
    scene = make_scene([((-200, -1, -200), (200, 0, 200), 0, 0, 0)])
    cam = Camera(40, 30)
    obs = Renderer(scene, cam).render((0.0, 0.0, 0.3))
    rows = np.arange(cam.height)
    below = rows + 0.5 - cam.cy > 0
    expected = H_CAM * cam.fy / (rows[below] + 0.5 - cam.cy)
    clear = np.abs(expected - 10.0) > 1e-3  # a row exactly at the 10 m limit may go either way
    expected = np.where(expected <= 10.0, expected, 0.0)
    np.testing.assert_allclose(obs.depth[below][clear], np.repeat(expected[clear, None], cam.width, axis=1),
                               atol=1e-3)
    assert np.all(obs.depth[~below] == 0.0)  # above the horizon: nothing


# ---- labels --------------------------------------------------------------------------------


def labelled_room() -> Scene:
    return make_scene([
        ((-10, -0.1, -10), (10, 0, 10), 0, 0, 0),  # floor (structure)
        ((-10, 0, -6.1), (10, 3, -6), 0, 0, 0),  # back wall (structure)
        ((-2.0, 0, -4.0), (-0.8, 1.6, -3.0), 3, 5, 0),  # bed, left of the view
        ((0.7, 0, -3.5), (1.9, 1.2, -2.5), 11, 9, 0),  # sofa, right of the view
    ], rooms=(Room(0, "bedroom", -10, -6, 10, 10),))


@pytest.mark.parametrize("pose", [(0.0, 0.0, 0.0), (0.2, 0.4, 0.15)])
def test_semantic_and_instance_match_the_triangle_hit(pose):
    scene = labelled_room()
    cam = Camera(48, 36)
    obs = Renderer(scene, cam).render(pose)
    # Independent reference: cast the camera rays with Open3D directly and read the mesh labels.
    import open3d as o3d

    T = g.se2_to_se3(np.array(pose), height_m=H_CAM)
    d = cam.ray_directions().reshape(-1, 3) @ T[:3, :3].T
    rays = np.concatenate([np.broadcast_to(T[:3, 3], d.shape), d], axis=1).astype(np.float32)
    prim = raycasting_scene(scene).cast_rays(o3d.core.Tensor(rays))["primitive_ids"].numpy().astype(np.int64)
    hit = prim != 0xFFFFFFFF
    sem = np.where(hit, scene.category[np.where(hit, prim, 0)], 0).reshape(cam.height, cam.width)
    inst = np.where(hit, scene.instance[np.where(hit, prim, 0)], 0).reshape(cam.height, cam.width)
    assert obs.semantic.dtype == np.uint8 and obs.instance.dtype == np.int32
    # Rays grazing an edge may pick either triangle: allow a handful of pixels.
    assert np.mean(obs.semantic == sem) > 0.995
    assert np.mean(obs.instance == inst) > 0.995
    assert {0, 3, 11} <= set(np.unique(obs.semantic).tolist())
    assert set(np.unique(obs.instance).tolist()) == {0, 5, 9}


def test_semantic_left_and_right_and_structure_zero():
    obs = Renderer(labelled_room(), Camera(64, 48)).render((0.0, 0.0, 0.0))
    cols = np.arange(64)[None, :].repeat(48, axis=0)
    assert np.all(cols[obs.semantic == 3] < 32)  # bed at -x: left half
    assert np.all(cols[obs.semantic == 11] >= 32)  # sofa at +x: right half
    assert np.all(obs.instance[obs.semantic == 3] == 5) and np.all(obs.instance[obs.semantic == 11] == 9)
    assert np.all(obs.instance[obs.semantic == 0] == 0)


def test_turning_left_faces_minus_x():
    # A chair at -x only: invisible at yaw 0, centred after turning left by pi/2 (yaw > 0 = CCW).
    scene = make_scene([((-200, -1, -200), (200, 0, 200), 0, 0, 0), ((-4.5, 0, -0.3), (-4.0, 2.0, 0.3), 12, 1, 0)])
    r = Renderer(scene, Camera(32, 32))
    assert not np.any(r.render((0.0, 0.0, 0.0)).semantic == 12)
    sem = r.render((0.0, 0.0, math.pi / 2)).semantic
    cols = np.nonzero(np.any(sem == 12, axis=0))[0]
    assert len(cols) > 0 and abs(cols.mean() + 0.5 - 16) < 1.0
    # Turning right instead faces +x: not visible.
    assert not np.any(r.render((0.0, 0.0, -math.pi / 2)).semantic == 12)


def test_object_at_plus_x_is_on_the_right_half():
    scene = make_scene([((1.5, 0, -4.5), (2.5, 2.0, -3.5), 4, 2, 0)])
    sem = Renderer(scene, Camera(32, 32)).render((0.0, 0.0, 0.0)).semantic
    cols = np.nonzero(np.any(sem == 4, axis=0))[0]
    assert len(cols) > 0 and cols.min() >= 16


# ---- appearance ----------------------------------------------------------------------------


@pytest.mark.parametrize("material", range(len(TEXTURED)))
def test_textured_walls_vary_and_rgb_is_uint8(material):
    pose = (0.3, 0.1, 0.4)
    scene = wall_scene(2.0, pose, material=material, materials=TEXTURED)
    obs = Renderer(scene, Camera(64, 48)).render(pose)
    assert obs.rgb.shape == (48, 64, 3) and obs.rgb.dtype == np.uint8 and obs.rgb.flags["C_CONTIGUOUS"]
    assert obs.rgb.astype(np.float64).std() > 6.0


def test_solid_without_detail_is_flat_and_detail_adds_texture():
    pose = (0.0, 0.0, 0.0)
    scene = wall_scene(2.0, pose)
    flat = Renderer(scene, Camera(32, 32), detail=0.0).render(pose).rgb
    assert np.ptp(flat.reshape(-1, 3), axis=0).max() == 0
    textured = Renderer(scene, Camera(32, 32)).render(pose).rgb
    assert textured.astype(np.float64).std() > 2.0


def test_texture_is_fixed_in_world_space():
    # Moving the camera sideways by 0.25 m in front of a wall at 2 m shifts the image by exactly
    # fx * 0.25 / 2 = 4 pixels (fx = 32 at 64 px): the same world points show the same colours.
    scene = wall_scene(2.0, (0.0, 0.0, 0.0), material=2, materials=TEXTURED)
    r = Renderer(scene, Camera(64, 64))
    a = r.render((0.0, 0.0, 0.0)).rgb
    b = r.render((0.25, 0.0, 0.0)).rgb
    assert np.mean(np.all(a[:, 4:] == b[:, :-4], axis=-1)) > 0.95
    assert np.mean(np.all(a == b, axis=-1)) < 0.9  # and the image did change


def test_lighting_differs_between_wall_orientations():
    # A box seen at a corner: its two visible faces (facing +x and +z) get different shades.
    scene = make_scene([((-1, 0, -1), (1, 2, 1), 0, 0, 0)])
    r = Renderer(scene, Camera(64, 32), detail=0.0)
    rgb = r.render((3.0, 3.0, math.pi / 4)).rgb  # at (+3, +3) looking towards the origin
    left, right = rgb[16, 25].astype(int), rgb[16, 39].astype(int)  # the box spans columns 21..43
    assert np.any(left != 0) and np.any(right != 0) and np.any(left != right)


@pytest.mark.parametrize("pattern", ["solid", "checker", "stripes", "noise", "grain"])
def test_material_texture_is_periodic_and_in_range(pattern):
    m = Material("m", (0.5, 0.4, 0.3), pattern, 0.25, (0.1, 0.2, 0.3))
    tex = material_texture(m, texels_per_m=32)
    assert tex.shape == (64, 64, 3) and tex.dtype == np.float32
    assert tex.min() >= 0.0 and tex.max() <= 1.0
    np.testing.assert_array_equal(tex, material_texture(m, texels_per_m=32))
    with pytest.raises(RenderError):
        material_texture(Material("m", (0.5, 0.5, 0.5), "plaid"))


# ---- determinism, noise hook, bench ----------------------------------------------------------


def test_same_pose_gives_identical_bytes():
    scene = labelled_room()
    pose = (0.1, 0.3, -0.2)
    a = Renderer(scene, Camera(40, 30)).render(pose)
    r = Renderer(scene, Camera(40, 30))
    r.render((1.0, 1.0, 1.0))  # a different frame in between must not leak into the next
    b = r.render(pose)
    for name in ("rgb", "depth", "semantic", "instance"):
        assert getattr(a, name).tobytes() == getattr(b, name).tobytes(), name
    # Observations own their arrays: a later frame does not overwrite an earlier one.
    c = r.render((2.0, -1.0, 2.0))
    assert a.rgb.tobytes() == b.rgb.tobytes() and not np.shares_memory(b.depth, c.depth)


def test_noise_hook_applies_only_with_an_rng():
    scene = wall_scene(2.0, (0.0, 0.0, 0.0))

    def rgb_noise(img, rng):
        return np.clip(img.astype(np.int16) + rng.integers(-20, 21, img.shape), 0, 255).astype(np.uint8)

    def depth_noise(depth, rng):
        return (depth * (1 + 0.01 * rng.standard_normal(depth.shape))).astype(np.float32)

    r = Renderer(scene, Camera(16, 16), rgb_noise=rgb_noise, depth_noise=depth_noise)
    clean = r.render((0.0, 0.0, 0.0))
    noisy1 = r.render((0.0, 0.0, 0.0), rng=np.random.default_rng(3))
    noisy2 = r.render((0.0, 0.0, 0.0), rng=np.random.default_rng(3))
    assert isinstance(noisy1, Observation)
    assert not np.array_equal(clean.rgb, noisy1.rgb) and not np.array_equal(clean.depth, noisy1.depth)
    assert noisy1.rgb.tobytes() == noisy2.rgb.tobytes() and noisy1.depth.tobytes() == noisy2.depth.tobytes()
    np.testing.assert_array_equal(clean.semantic, noisy1.semantic)

    bad = Renderer(scene, Camera(16, 16), rgb_noise=lambda img, rng: img.astype(np.float32))
    with pytest.raises(RenderError):
        bad.render((0.0, 0.0, 0.0), rng=np.random.default_rng(0))


def test_sample_poses_inside_rooms():
    scene = labelled_room()
    p = sample_poses(scene, 50, rng=np.random.default_rng(0))
    assert p.shape == (50, 3)
    assert np.all((p[:, 0] > -10) & (p[:, 0] < 10) & (p[:, 1] > -6) & (p[:, 1] < 10))
    np.testing.assert_array_equal(p, sample_poses(scene, 50, rng=np.random.default_rng(0)))


def test_render_bench_reports_both_rates():
    res = render_bench(labelled_room(), size=32, frames=20, warmup=2, batches=(1, 4))
    assert set(res) == {"render_fps", "raycast_fps", "ratio", "batched", "batched_ratio", "serial_shading_ratio",
                        "shade_threads", "size", "frames", "triangles", "threads"}
    assert set(res["serial_shading_ratio"]) == {1, 4} and all(v > 0 for v in res["serial_shading_ratio"].values())
    assert res["render_fps"] > 0 and res["raycast_fps"] > 0
    assert res["ratio"] == pytest.approx(res["render_fps"] / res["raycast_fps"])
    assert set(res["batched"]) == {1, 4}
    for b, fps in res["batched"].items():
        assert fps > 0 and res["batched_ratio"][b] == pytest.approx(fps / res["raycast_fps"])
    assert res["size"] == 32 and res["frames"] == 20 and res["triangles"] == 48
    with pytest.raises(RenderError, match="batches must be integers >= 1"):
        render_bench(labelled_room(), size=32, frames=4, batches=(0,))


@pytest.mark.parametrize("batch,threads", [(1, 0), (3, 2), (7, 3), (64, 1), (64, 0)])
def test_batched_rendering_gives_the_bytes_of_frame_by_frame_rendering(batch, threads):
    """render_many casts the rays of ``batch`` frames per call and shades them over ``threads``
    threads: every image of every frame the same bytes as render() one frame at a time, noise draws
    included (one generator per frame, or one for all in order)."""
    from posenoise.datasets.render import Frames

    def noisy(img, rng):
        return np.clip(img.astype(np.int16) + rng.integers(-20, 21, img.shape), 0, 255).astype(np.uint8)

    scene = labelled_room()
    r = Renderer(scene, Camera(24, 16), batch_frames=batch, rgb_noise=noisy, shade_threads=threads)
    assert r.shade_threads == threads if threads else r.shade_threads >= 1
    poses = sample_poses(scene, 11, rng=np.random.default_rng(3))
    frames = r.render_many(poses)
    assert isinstance(frames, Frames) and len(frames) == 11 and frames.rgb.shape == (11, 16, 24, 3)
    for k, p in enumerate(poses):
        o = r.render(p)
        for name in ("rgb", "depth", "semantic", "instance"):
            np.testing.assert_array_equal(getattr(frames, name)[k], getattr(o, name), err_msg=f"{name} {k}")
    one = r.render_many(poses, rngs=np.random.default_rng(5))
    rng = np.random.default_rng(5)
    np.testing.assert_array_equal(one.rgb, np.stack([r.render(p, rng=rng).rgb for p in poses]))
    own = r.render_many(poses, rngs=[np.random.default_rng(k) if k % 2 else None for k in range(11)])
    for k, p in enumerate(poses):
        np.testing.assert_array_equal(own.rgb[k], r.render(p, rng=np.random.default_rng(k) if k % 2 else None).rgb)
    assert not np.array_equal(one.rgb, frames.rgb)


def test_batched_rendering_refuses_bad_input():
    scene = labelled_room()
    with pytest.raises(RenderError, match="batch_frames must be an integer >= 1"):
        Renderer(scene, Camera(8, 8), batch_frames=0)
    with pytest.raises(RenderError, match="shade_threads must be an integer >= 0"):
        Renderer(scene, Camera(8, 8), shade_threads=-1)
    r = Renderer(scene, Camera(8, 8))
    with pytest.raises(RenderError, match=r"finite \(N, 3\)"):
        r.render_many(np.zeros((2, 2)))
    with pytest.raises(RenderError, match="one generator per pose"):
        r.render_many(np.zeros((2, 3)), rngs=[None])
    with pytest.raises(RenderError, match="beyond the renderer's range"):
        r.render_many(np.array([[1e9, 0.0, 0.0]]))
    assert Renderer(scene, Camera(1500, 1500)).batch_frames == 1  # MAX_BATCH_RAYS caps large frames


def test_a_failing_shading_thread_fails_the_batch_after_every_thread_is_done(monkeypatch):
    """An error in one helper thread's frames reaches the caller only once every thread is done (none
    still writes into the frames or the ray buffer), and an error of the caller's own share wins."""
    import threading
    import time

    from posenoise.datasets import render as render_module

    real, caller = render_module.shade_many, threading.current_thread()
    done, first = [], []

    def flaky(*args):
        me = threading.current_thread()
        if me is not caller:
            with lock:
                first_helper = not first
                first.append(me)
            if first_helper:
                raise ValueError("helper failed")
            time.sleep(0.2)  # the other helper: still working when the first one fails
        real(*args)
        done.append(me is caller)

    lock = threading.Lock()
    monkeypatch.setattr(render_module, "shade_many", flaky)
    r = Renderer(labelled_room(), Camera(8, 8), batch_frames=6, shade_threads=3)
    poses = sample_poses(r.scene, 6, rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="helper failed"):
        r.render_many(poses)
    assert sorted(done) == [False, True]  # the caller's share and the slow helper's, both finished

    def caller_fails(*args):
        if threading.current_thread() is caller:
            raise KeyError("caller failed")
        raise ValueError("helper failed")

    monkeypatch.setattr(render_module, "shade_many", caller_fails)
    with pytest.raises(KeyError, match="caller failed"):
        r.render_many(poses)


# ---- colours against an independent reference ----------------------------------------------


def _expected_rgb(tex: np.ndarray, rows: np.ndarray, cols: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """Reference colour: the texture's texel at (row, col) in uint8, times the flat shade in 1/32 steps."""
    from posenoise.datasets.render import _SHADE_LEVELS, _shade

    level = int(np.rint(_shade(normal[None])[0] * _SHADE_LEVELS))
    texel = np.rint(tex[rows, cols] * 255.0).astype(np.int64)
    return ((texel * level + _SHADE_LEVELS // 2) // _SHADE_LEVELS).astype(np.uint8)


def _hit_points(obs, cam: Camera, pose) -> tuple[np.ndarray, np.ndarray]:
    from posenoise.datasets.topdown import backproject_depth

    pts, idx = backproject_depth(obs.depth, fx=cam.fx, fy=cam.fy, cx=cam.cx, cy=cam.cy)
    T = camera_pose(pose)
    return pts @ T[:3, :3].T + T[:3, 3], idx


def test_solid_colour_is_exact():
    mat = Material("solid", (0.5, 0.25, 0.75), "solid")
    scene = wall_scene(3.0, (0.0, 0.0, 0.0), materials=(mat,))
    rgb = Renderer(scene, Camera(16, 16), detail=0.0).render((0.0, 0.0, 0.0)).rgb
    tex = material_texture(mat, texels_per_m=64, detail=0.0)
    expected = _expected_rgb(tex, np.zeros(1, int), np.zeros(1, int), np.array([0.0, 0.0, 1.0]))[0]
    assert np.all(rgb == expected)


def _texel_agreement(facing: str, swap: bool) -> float:
    # Value noise is not symmetric under transposition, so a swapped (row, col) would not match.
    mat = Material("noise", (0.9, 0.8, 0.7), "noise", 0.1, (0.1, 0.2, 0.3))
    cam = Camera(48, 48)
    if facing == "z":
        pose, normal = (0.3, 0.2, 0.0), np.array([0.0, 0.0, 1.0])
        scene = wall_scene(1.0, pose, materials=(mat,))
    elif facing == "x":
        pose, normal = (0.3, 0.2, math.pi / 2), np.array([1.0, 0.0, 0.0])  # looking along -x
        scene = wall_scene(1.0, pose, materials=(mat,))
    else:
        pose, normal = (0.3, 0.2, 0.0), np.array([0.0, 1.0, 0.0])
        scene = make_scene([((-50, -1, -50), (50, 0, 50), 0, 0, 0)], (mat,))
    obs = Renderer(scene, cam, detail=0.0).render(pose)
    world, idx = _hit_points(obs, cam, pose)
    q = np.floor(64 * world).astype(np.int64) % 128
    col, row = {"z": (q[:, 0], q[:, 1]), "x": (q[:, 2], q[:, 1]), "floor": (q[:, 0], q[:, 2])}[facing]
    if swap:
        col, row = row, col
    tex = material_texture(mat, texels_per_m=64, detail=0.0)
    expected = _expected_rgb(tex, row, col, normal)
    got = obs.rgb.reshape(-1, 3)[idx]
    return float(np.mean(np.all(got == expected, axis=1)))


@pytest.mark.parametrize("facing", ["z", "x", "floor"])
def test_texels_follow_the_documented_projection(facing):
    # The texture's (column, row) is the hit point's (x, y) on z-facing walls, (z, y) on x-facing
    # walls and (x, z) on floors, each floor(64 p) mod T (T = 128 texels, a 2 m period). Pixels
    # whose hit point lies within rounding of a texel edge may go either way: allow a sliver.
    assert _texel_agreement(facing, swap=False) > 0.97
    assert _texel_agreement(facing, swap=True) < 0.5  # the test can tell the axes apart


def test_render_and_render_se3_agree_on_every_image():
    scene = make_scene([((-3, -0.1, -5), (3, 0, 1), 0, 0, 0), ((-1, 0, -3), (0, 1, -2), 5, 7, 1)],
                       (PLAIN, TEXTURED[0]))
    r = Renderer(scene, Camera(24, 16))
    pose = (0.2, 0.5, 0.3)
    a, b = r.render(pose), r.render_se3(camera_pose(pose))
    for name in ("rgb", "depth", "semantic", "instance"):
        assert getattr(a, name).tobytes() == getattr(b, name).tobytes(), name


def test_renderer_option_errors_and_range():
    scene = wall_scene(2.0, (0.0, 0.0, 0.0))
    for kw in ({"detail": "x"}, {"camera_height_m": "a"}, {"max_depth_m": None}, {"nthreads": "a"}, {"nthreads": -1}):
        with pytest.raises(RenderError):
            Renderer(scene, Camera(8, 8), **kw)
    with pytest.raises(RenderError, match="beyond the renderer's range"):
        Renderer(scene, Camera(8, 8)).render((1e5, 0.0, 0.0))
    with pytest.raises(RenderError, match="not a rotation"):
        Renderer(scene, Camera(8, 8)).render_se3(np.diag([1.0, 1.0, -1.0, 1.0]))


def test_fingerprint_covers_scene_and_options():
    scene = wall_scene(2.0, (0.0, 0.0, 0.0))
    base = Renderer(scene, Camera(8, 8)).fingerprint()
    assert Renderer(scene, Camera(8, 8)).fingerprint() == base
    assert Renderer(scene, Camera(8, 8), max_depth_m=5.0).fingerprint() != base
    assert Renderer(scene, Camera(8, 8), texture_seed=1).fingerprint() != base
    assert Renderer(wall_scene(2.5, (0.0, 0.0, 0.0)), Camera(8, 8)).fingerprint() != base

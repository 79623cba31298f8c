"""Golden outputs: what the code produces now, pinned in ``tests/expected/`` (the ``expected`` fixture
of ``conftest.py``; regenerate with ``pytest --regen-expected``).

Only hardware-independent quantities are pinned: the bytes of generated houses, numpy-drawn noise,
a rendered frame's statistics (with a tolerance) and an untrained model's output on a fixed input
(with a tolerance). Nothing trained: training is not bit-stable across CPUs.

Tolerances, and why:
    exact       integer, boolean and string outputs, and floats made only of IEEE basic arithmetic
                (+ - * / sqrt, correctly rounded everywhere) on numpy's bit-stable Generator streams:
                the house PLY bytes, the quantised sensor noise (uint8 grey levels, Redwood disparity
                steps), collision flags. (numpy's normal and Poisson samplers call exp / log in rare
                branches: a last-ulp difference there could move a sensor output only if the value
                fell exactly on a quantisation boundary.)
    1e-9        float outputs that pass through transcendental functions (scipy's truncated-normal
                sampler: ndtri, log, exp; numpy's sin/cos): libm and numpy's SIMD kernels differ
                between CPUs in the last ulp, so exact equality is not portable; 1e-9 (rtol and atol,
                metres / radians) is far above last-ulp differences (~1e-17 at these magnitudes) and
                far below any change of the maths. (Here: bit-identical with numpy's AVX2 kernels off,
                ``NPY_DISABLE_CPU_FEATURES=X86_V3``.)
    render      Embree (Open3D's ray caster) traces in float32 with ISA-specific kernels (SSE, AVX2,
                AVX-512): hit distances may differ in the last bits and a ray grazing an edge may hit
                the neighbouring triangle, so a few pixels can change. See :func:`test_rendered_frame_statistics`.
    1e-4        the VO model (float32): oneDNN / MKL pick convolution and GEMM kernels and reduction
                orders by CPU and thread count: with ``ATEN_CPU_CAPABILITY=default`` (no AVX2) the
                outputs here move by up to 2e-6 (3.5e-5 relative on the smallest one); rtol 1e-4 and
                atol 1e-5 leave margin and still catch any change of the network.
"""

from __future__ import annotations

import hashlib
import json

import numpy as np
import torch

from posenoise.datasets.agent import get_spec, step_pose
from posenoise.datasets.houses import generate_house
from posenoise.datasets.jobs import make_scenes
from posenoise.datasets.navigation import NavGrid
from posenoise.datasets.render import Camera, Renderer
from posenoise.datasets.scenes import NUM_CLASSES
from posenoise.datasets.tours import Tour
from posenoise.noise.actuation import CONTROLLERS, ROBOTS, LoCoBotNoise
from posenoise.noise.poses import MODES, apply_mode
from posenoise.noise.sensors import (
    GAUSSIAN_INTENSITY_CHALLENGE,
    gaussian_noise,
    load_redwood_table,
    poisson_noise,
    redwood_depth_noise,
    salt_and_pepper_noise,
    speckle_noise,
)
from posenoise.vo.model import VOModel, make_input

FLOAT_TOL = 1e-9  # see the module docstring: float results of transcendental functions


# ---- 1. houses: the PLY bytes of `scenes make` -----------------------------------------------------


def test_generated_house_ply_sha256(tmp_path, expected):
    """``make_scenes`` (the ``scenes make`` job) for two seeds, two houses each: the sha256 of each
    PLY it writes (and the digest its JSON records), plus sizes, so a change shows where it is."""
    values = {}
    for seed in (0, 7):
        out = tmp_path / f"seed{seed}"
        rows = make_scenes(2, seed, out, progress=False)
        for row in rows:
            sid = row["scene_id"]
            data = (out / f"{sid}.ply").read_bytes()
            digest = hashlib.sha256(data).hexdigest()
            assert json.loads((out / f"{sid}.json").read_text())["ply_sha256"] == digest
            values[f"seed{seed}/{sid}"] = {"sha256": digest, "bytes": len(data), "triangles": row["triangles"],
                                           "instances": row["instances"], "rooms": row["room_kinds"]}
    expected("house_ply_sha256.json", values)


# ---- 2. numpy-drawn noise --------------------------------------------------------------------------

# a fixed action sequence with every action, STOP included (its noise is 0)
ACTIONS = np.array([1, 2, 3, 1, 1, 0, 3, 2, 1, 3, 3, 1, 2, 2, 1, 0], dtype=np.int64)


def test_actuation_noise_samples(expected):
    """``LoCoBotNoise.sample_many`` for every robot and controller, one fixed Generator each."""
    values = {}
    for i, robot in enumerate(ROBOTS):
        for j, controller in enumerate(CONTROLLERS):
            noise = LoCoBotNoise(robot, controller, 1.0)
            rng = np.random.default_rng([16, i, j])
            values[f"{robot}/{controller}"] = noise.sample_many(ACTIONS, "emqa", rng)
            assert np.all(values[f"{robot}/{controller}"][ACTIONS == 0] == 0.0)
    values["LoCoBot/ILQR/x0.5/pointnav"] = LoCoBotNoise("LoCoBot", "ILQR", 0.5).sample_many(
        ACTIONS, "pointnav", np.random.default_rng(17))
    expected("actuation_noise.npz", values, rtol=FLOAT_TOL, atol=FLOAT_TOL)


def _box_room_tour() -> tuple[Tour, NavGrid]:
    """A 1.5 m x 1.2 m walled room (0.05 m cells) with a pillar, and a 48-step noiseless tour in it
    that bumps into the walls: the GT poses and collisions come from ``step_pose`` itself."""
    free = np.zeros((24, 30), bool)  # rows z, columns x
    free[1:-1, 1:-1] = True
    free[10:14, 14:17] = False  # a pillar
    grid = NavGrid(free, 0.05, 0.0, 0.0)
    spec = get_spec("emqa")
    actions = np.random.default_rng(48).choice([1, 1, 1, 1, 2, 3], size=48)
    poses = [np.array([0.3, 0.9, -0.4])]
    collided = []
    for a in actions.tolist():
        res = step_pose(grid, poses[-1], a, spec)
        poses.append(res.pose)
        collided.append(res.collided)
    assert 0 < sum(collided) < len(collided)  # the walls are reached, the tour is not stuck
    return Tour("box_tour", "box", "emqa", actions, np.array(poses), np.array(collided)), grid


def test_pose_noise_modes(expected):
    """The three pose-noise protocols on a fixed tour, each with its own fixed Generator."""
    tour, grid = _box_room_tour()
    values = {"gt_poses": tour.poses, "gt_collisions": tour.collisions}
    for k, mode in enumerate(MODES):
        res = apply_mode(mode, tour, grid, LoCoBotNoise("LoCoBot", "ILQR", 1.0), np.random.default_rng([6, k]))
        values[f"{mode}/estimate"], values[f"{mode}/truth"] = res.estimate, res.truth
        values[f"{mode}/collisions"] = res.collisions
    assert values["dead_reckoning/collisions"].any()  # the noisy open-loop drive meets a wall too
    float_keys = [k for k, v in values.items() if v.dtype == np.float64]  # poses; collisions stay exact
    expected("pose_noise_modes.npz", values, rtol=dict.fromkeys(float_keys, FLOAT_TOL),
             atol=dict.fromkeys(float_keys, FLOAT_TOL))


def test_sensor_noise_models(expected):
    """Every RGB model and the Redwood depth model on fixed images (24 x 32), exact (quantised outputs)."""
    img_rng = np.random.default_rng(2024)
    rgb = img_rng.integers(0, 256, (24, 32, 3), dtype=np.uint8)
    rgb[:4] = 0  # saturated rows: the clipping at both ends
    rgb[-4:] = 255
    # depth: a slanted plane from 0.3 m to 12 m (beyond the 10 m limit at the far end), with holes
    depth = np.linspace(0.3, 12.0, 24 * 32).reshape(24, 32).astype(np.float32)
    depth[img_rng.random((24, 32)) < 0.08] = 0.0
    table = load_redwood_table()
    values = {
        "rgb": rgb,
        "depth": depth,
        "gaussian": gaussian_noise(rgb, np.random.default_rng(1)),
        "gaussian_challenge": gaussian_noise(rgb, np.random.default_rng(1), intensity=GAUSSIAN_INTENSITY_CHALLENGE),
        "speckle": speckle_noise(rgb, np.random.default_rng(2)),
        "salt_and_pepper": salt_and_pepper_noise(rgb, np.random.default_rng(3)),
        "poisson": poisson_noise(rgb, np.random.default_rng(4)),
        "redwood": redwood_depth_noise(depth, np.random.default_rng(5), table=table),
        "redwood_x0": redwood_depth_noise(depth, np.random.default_rng(5), table=table, multiplier=0.0),
        "redwood_keep_invalid": redwood_depth_noise(depth, np.random.default_rng(6), table=table, keep_invalid=True),
    }
    assert (values["redwood"] > 0).mean() > 0.5  # the table has data for most of the image
    expected("sensor_noise.npz", values)


# ---- 3. a rendered frame's statistics -------------------------------------------------------------

# Two poses in house seed 0: one seeing 7 labels, one seeing past the 10 m depth limit (depth 0).
RENDER_POSES = {"living_room": (6.9, 10.8, 1.9), "bedroom": (7.6, 2.4, 3.5)}
PERCENTILES = (5, 25, 50, 75, 95)


def test_rendered_frame_statistics(expected):
    """The clean 64 x 48 frames of two fixed poses: RGB and depth statistics and the label histogram.

    Tolerances: Embree may trace a few pixels differently on another CPU (module docstring); one
    pixel of 3072 moves a mean by at most 255 / 3072 = 0.08 grey levels or ~10 m / 3072 = 3 mm. The
    bounds allow a dozen such pixels: RGB mean / std 1 grey level, percentiles 2 (a percentile moves
    to the neighbouring rank); depth mean / std 5 mm, percentiles 2 cm (interpolated between ranks,
    and depth jumps at object edges), valid fraction 0.005; 12 pixels per label of the histogram.
    """
    scene = generate_house(0)
    renderer = Renderer(scene, Camera(64, 48), texels_per_m=32)
    values, tol = {}, {}
    for name, pose in RENDER_POSES.items():
        obs = renderer.render(pose)
        valid = obs.depth > 0
        d = obs.depth[valid].astype(np.float64)
        rgb = obs.rgb.reshape(-1, 3).astype(np.float64)
        stats = {
            "rgb_mean": rgb.mean(axis=0), "rgb_std": rgb.std(axis=0),
            "rgb_percentiles": np.percentile(rgb, PERCENTILES, axis=0),
            "depth_valid_fraction": valid.mean(), "depth_mean": d.mean(), "depth_std": d.std(),
            "depth_percentiles": np.percentile(d, PERCENTILES),
            "semantic_histogram": np.bincount(obs.semantic.ravel(), minlength=NUM_CLASSES),
        }
        atol = {"rgb_mean": 1.0, "rgb_std": 1.0, "rgb_percentiles": 2.0, "depth_valid_fraction": 0.005,
                "depth_mean": 0.005, "depth_std": 0.005, "depth_percentiles": 0.02, "semantic_histogram": 12}
        for k, v in stats.items():
            values[f"{name}/{k}"], tol[f"{name}/{k}"] = v, atol[k]
    assert (values["living_room/semantic_histogram"] > 0).sum() >= 5
    assert values["bedroom/depth_valid_fraction"] < 1.0
    expected("render_stats.json", values, atol=tol)


# ---- 4. a fixed-weight VO model on a fixed input --------------------------------------------------


def _fixed_weights(model: torch.nn.Module, seed: int) -> torch.nn.Module:
    """Every parameter and the input normaliser's statistics drawn from one ``torch.Generator``:
    weights ``N(0, 1 / fan_in)``, norm scales ``1 + N(0, 0.1^2)``, biases ``N(0, 0.1^2)``."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            r = torch.randn(p.shape, generator=g, dtype=p.dtype)
            if p.ndim > 1:
                p.copy_(r / np.sqrt(p[0].numel()))
            elif name.endswith("weight"):
                p.copy_(1.0 + 0.1 * r)
            else:
                p.copy_(0.1 * r)
        norm = model.normalizer
        norm.mean.copy_(0.5 + 0.1 * torch.randn(norm.mean.shape, generator=g, dtype=norm.mean.dtype))
        norm.var.copy_(0.05 + 0.1 * torch.rand(norm.var.shape, generator=g, dtype=norm.var.dtype))
        norm.count.fill_(1000.0)
    return model.eval()


def test_vo_model_output(expected):
    """``VOModel`` (ResNet-18 half width, 64 x 64) with generator-drawn weights on a fixed input pair.

    The model is built inside ``fork_rng``: its own init draws from the global generator, which is
    restored afterwards (no global seed is set or consumed); every value the output depends on is
    then overwritten from a local ``torch.Generator``.
    """
    rng = np.random.default_rng(64)
    rgb = rng.integers(0, 256, (2, 2, 64, 64, 3), dtype=np.uint8)
    depth = rng.uniform(0.0, 12.0, (2, 2, 64, 64)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.05] = 0.0
    x = make_input(rgb[0], depth[0], rgb[1], depth[1])
    with torch.random.fork_rng(devices=[]):
        model = _fixed_weights(VOModel((64, 64)), 640)
        model_lv = _fixed_weights(VOModel((64, 64), predict_logvar=True), 641)
    with torch.no_grad():
        out, out_lv = model(x), model_lv(x)
    assert x.shape == (2, 8, 64, 64) and x.dtype == torch.float32
    assert out.delta.shape == (2, 3) and out.delta.dtype == torch.float32 and out.logvar is None
    assert out_lv.delta.shape == (2, 3) and out_lv.logvar.shape == (2, 3)
    assert model.flat_size == 2048 and model.feature_hw == (2, 2)
    with torch.no_grad():  # eval mode: deterministic, the normaliser frozen, dropout off
        np.testing.assert_array_equal(model(x).delta.numpy(), out.delta.numpy())
    expected("vo_model_output.npz", {"delta": out.delta.numpy(), "logvar_model_delta": out_lv.delta.numpy(),
                                     "logvar_model_logvar": out_lv.logvar.numpy()}, rtol=1e-4, atol=1e-5)

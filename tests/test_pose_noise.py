"""Pose-noise protocols on tours, the closed-form check of Table 2, sweeps, determinism, bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest

from posenoise.cli import main
from posenoise.datasets.agent import Action
from posenoise.datasets.navigation import NavGrid
from posenoise.datasets.tours import Tour
from posenoise.geometry import integrate
from posenoise.metrics import emqa_rmse
from posenoise.noise.actuation import LoCoBotNoise
from posenoise.noise.tables import noise_sweep, noise_table
from posenoise.noise.poses import dead_reckoning, expected_independent_rmse, independent, perturb

OPEN = NavGrid(np.ones((2400, 2400), bool), 0.05, -60.0, -60.0)  # a 120 m open floor


def synthetic_tour(n_steps: int, seed: int = 0) -> Tour:
    """A random walk of forward steps and turns on the open floor (noiseless GT)."""
    rng = np.random.default_rng(seed)
    actions = rng.choice([1, 1, 1, 2, 3], size=n_steps).astype(np.int8)
    deltas = np.array([[0.0, -0.1, 0.0] if a == 1 else [0.0, 0.0, np.radians(9) * (1 if a == 2 else -1)]
                       for a in actions])
    return Tour(f"walk{n_steps}_{seed}", "open", "emqa", actions, integrate(deltas), np.zeros(n_steps, bool))


def test_independent_is_reset_to_gt_every_step():
    tour = synthetic_tour(200)
    res = independent(tour, OPEN, LoCoBotNoise(), np.random.default_rng(0))
    assert np.array_equal(res.truth, tour.poses) and np.array_equal(res.estimate[0], tour.poses[0])
    step = np.linalg.norm(res.estimate[1:, :2] - tour.poses[1:, :2], axis=1)
    assert step.max() < 0.5  # one step's noise, never accumulated
    zero = independent(tour, OPEN, LoCoBotNoise(multiplier=0.0), np.random.default_rng(0))
    np.testing.assert_allclose(zero.estimate, tour.poses, atol=1e-12)


def test_perturb_moves_each_pose_in_its_local_frame():
    tour = synthetic_tour(100)
    res = perturb(tour, LoCoBotNoise(), np.random.default_rng(0))
    fwd = np.flatnonzero(tour.actions == Action.MOVE_FORWARD) + 1
    # Rotating the position error back by the GT heading gives (n_perp, -n_along): along-track
    # noise has a positive mean (0.026 m), so the local z error is negative on average.
    err = res.estimate[fwd, :2] - tour.poses[fwd, :2]
    c, s = np.cos(tour.poses[fwd, 2]), np.sin(tour.poses[fwd, 2])
    local_z = s * err[:, 0] + c * err[:, 1]
    assert local_z.mean() < -0.01


@pytest.mark.parametrize("multiplier", [0.5, 1.0])
def test_independent_matches_the_closed_form_on_synthetic_tours(multiplier):
    tours = [synthetic_tour(400, seed) for seed in range(8)]
    noise = LoCoBotNoise("LoCoBot", "ILQR", multiplier)
    rng = np.random.default_rng(1)
    res = [independent(t, OPEN, noise, rng) for t in tours]
    r = emqa_rmse([x.truth for x in res], [x.estimate for x in res])
    px, pz, ph = expected_independent_rmse(tours, noise)
    assert r.x_m == pytest.approx(px, rel=0.05) and r.z_m == pytest.approx(pz, rel=0.05)
    assert r.heading_rad == pytest.approx(ph, rel=0.05)


def test_dead_reckoning_grows_with_length_independent_does_not():
    noise = LoCoBotNoise()
    short = [synthetic_tour(50, s) for s in range(10)]
    long = [synthetic_tour(500, s) for s in range(10)]

    def rmse(fn, tours, grid=True):
        rng = np.random.default_rng(2)
        res = [fn(t, OPEN, noise, rng) for t in tours]
        return emqa_rmse([x.truth for x in res], [x.estimate for x in res]).x_m

    dr_short, dr_long = rmse(dead_reckoning, short), rmse(dead_reckoning, long)
    ind_short, ind_long = rmse(independent, short), rmse(independent, long)
    assert dr_long > 2 * dr_short
    assert ind_long == pytest.approx(ind_short, rel=0.2)
    assert dr_long > 5 * ind_long


def test_table_on_twenty_generated_tours_matches_the_closed_form(tmp_path):
    rows = noise_table(tmp_path / "t", multipliers=[0.5, 1.0], generated=20)
    doc = json.loads((tmp_path / "t" / "results.json").read_text())
    assert doc["paper"]["noise_1x_independent"] == {"rmse_x": 0.090, "rmse_z": 0.088}
    assert doc["paper"]["noise_0.5x_independent"] == {"rmse_x": 0.068, "rmse_z": 0.066}
    assert [r["tours"] for r in rows] == [20, 20]
    for r in rows:
        assert set(r) >= {"method", "multiplier", "rmse_x", "rmse_z", "rmse_heading", "steps", "tours"}
        assert r["rmse_x"] == pytest.approx(r["predicted_rmse_x"], rel=0.05)
        assert r["rmse_z"] == pytest.approx(r["predicted_rmse_z"], rel=0.05)
    assert rows[1]["rmse_x"] == pytest.approx(2 * rows[0]["rmse_x"], rel=0.05)  # habitat semantics: linear


@pytest.fixture(scope="module")
def small_tours(tmp_path_factory):
    root = tmp_path_factory.mktemp("noise")
    assert main(["scenes", "make", "--count", "2", "--seed", "3", "--out", str(root / "scenes")]) == 0
    assert main(["tours", "make", "--scenes", str(root / "scenes"), "--short-count", "0", "--out", str(root / "tours")]) == 0
    return root


def test_sweep_grows_with_the_multiplier_and_plots(small_tours, tmp_path):
    rows = noise_sweep(tmp_path / "s", tours_dir=small_tours / "tours", multipliers=[0, 0.5, 1, 2],
                       controllers=["ILQR", "Movebase"], modes=["independent", "dead_reckoning"], progress=False)
    assert len(rows) == 16
    for c in ("ILQR", "Movebase"):
        ind = [x["rmse_x"] for x in rows if x["controller"] == c and x["mode"] == "independent"]
        dr = [x["rmse_x"] for x in rows if x["controller"] == c and x["mode"] == "dead_reckoning"]
        assert ind[0] == 0.0 and all(b > a for a, b in zip(ind, ind[1:]))
        # Noiseless dead reckoning still integrates the commanded motion of the tour's collided
        # steps; with noise it drifts by metres. Inside a house the walls bound the drift, so it
        # saturates: its growth with the multiplier is checked on open floor below.
        assert dr[0] < 0.05 and all(d > 10 * i for d, i in zip(dr[1:], ind[1:]))
    for name in ("rmse_vs_multiplier.png", "trajectories.png"):
        assert (tmp_path / "s" / name).read_bytes()[:4] == b"\x89PNG"


def test_same_command_same_rows(small_tours, tmp_path, capsys):
    args = ["noise", "table", "--tours", str(small_tours / "tours"), "--multipliers", "0.5,1"]
    assert main(args + ["--out", str(tmp_path / "a")]) == 0
    assert main(args + ["--out", str(tmp_path / "b")]) == 0
    rows = [json.loads((tmp_path / d / "results.json").read_text())["rows"] for d in ("a", "b")]
    assert rows[0] == rows[1]


@pytest.mark.parametrize("extra, message", [
    (["--robot", "Roomba"], "unknown robot 'Roomba'"),
    (["--controller", "PID"], "unknown controller 'PID'"),
    (["--mode", "teleport"], "unknown pose-noise mode 'teleport'"),
    (["--multipliers", "0.5,-1"], "noise multipliers must be >= 0"),
])
def test_bad_input_exits_2_and_keeps_results(small_tours, tmp_path, capsys, extra, message):
    out = tmp_path / "keep"
    base = ["noise", "table", "--tours", str(small_tours / "tours"), "--multipliers", "1", "--out", str(out)]
    assert main(base) == 0
    before = (out / "results.json").read_bytes()
    capsys.readouterr()
    assert main(base + extra + ["--force"]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert (out / "results.json").read_bytes() == before


def test_corrupt_episode_is_named(small_tours, tmp_path, capsys):
    import shutil

    tours = tmp_path / "tours"
    shutil.copytree(small_tours / "tours", tours)
    npz = next(tours.glob("*_tour.npz"))
    npz.write_bytes(npz.read_bytes()[:50])
    assert main(["noise", "table", "--tours", str(tours), "--scenes", str(small_tours / "scenes"),
                 "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert npz.name in err and "checksum" in err
    assert not (tmp_path / "o").exists()


def test_dead_reckoning_grows_with_the_multiplier_on_open_floor():
    tours = [synthetic_tour(300, s) for s in range(6)]
    rmse = []
    for m in (0.25, 0.5, 1.0, 2.0):
        rng = np.random.default_rng(3)
        res = [dead_reckoning(t, OPEN, LoCoBotNoise(multiplier=m), rng) for t in tours]
        rmse.append(emqa_rmse([x.truth for x in res], [x.estimate for x in res]).x_m)
    assert all(b > a for a, b in zip(rmse, rmse[1:]))


@pytest.mark.parametrize("yaw", [0.0, np.pi / 4, -3 * np.pi / 4])
def test_closed_form_per_axis_at_a_fixed_heading(yaw):
    # Straight forward steps at one heading, Movebase noise (along and perpendicular differ, and
    # the cross term E[n_perp] E[n_along] is a sizeable part of E[e^2]): x and z are not
    # interchangeable here, so a swapped axis, a wrong sign or a wrong heading would show.
    n = 1500
    poses = integrate(np.tile([0.0, -0.1, 0.0], (n, 1)), start=[0.0, 0.0, yaw])
    tour = Tour("straight", "open", "emqa", np.ones(n, np.int8), poses, np.zeros(n, bool))
    grid = NavGrid(np.ones((8000, 8000), bool), 0.05, -200.0, -200.0)
    noise = LoCoBotNoise("LoCoBot", "Movebase", 1.0)
    rng = np.random.default_rng(5)
    res = [independent(tour, grid, noise, rng) for _ in range(4)]  # 6000 noisy steps
    r = emqa_rmse([x.truth for x in res], [x.estimate for x in res])
    px, pz, ph = expected_independent_rmse([tour] * 4, noise)
    assert r.x_m == pytest.approx(px, rel=0.03) and r.z_m == pytest.approx(pz, rel=0.03)
    assert abs(px - pz) > 0.1 * px  # the two axes differ by far more than the tolerance here
    assert r.heading_rad == pytest.approx(ph, rel=0.03)


def test_late_input_errors_exit_2_before_writing(small_tours, tmp_path, capsys):
    out = tmp_path / "keep"
    base = ["noise", "table", "--tours", str(small_tours / "tours"), "--multipliers", "1", "--out", str(out)]
    assert main(base) == 0
    before = (out / "results.json").read_bytes()
    other = tmp_path / "other_scenes"
    assert main(["scenes", "make", "--count", "2", "--seed", "4", "--out", str(other)]) == 0
    capsys.readouterr()
    cases = [(["--seed", "-1"], "--seed must be >= 0"),
             (["--scenes", str(other)], "does not fit scene"),
             (["--multipliers", "1,1"], "lists a value twice")]
    for extra, message in cases:
        assert main(base + extra + ["--force"]) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1, err
        assert (out / "results.json").read_bytes() == before
    for argv, message in ((["noise", "sweep", "--generate", "0"], "--generate must be >= 1"),
                          (["noise", "table", "--generate", "-1"], "--generate must be >= 1"),
                          (["noise", "table", "--scenes", str(other)], "--scenes goes with --tours")):
        assert main(argv + ["--out", str(tmp_path / "o")]) == 2
        assert message in capsys.readouterr().err
        assert not (tmp_path / "o").exists()


def test_tours_dir_works_from_another_directory(small_tours, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["noise", "table", "--tours", str(small_tours / "tours"), "--multipliers", "1",
                 "--out", str(tmp_path / "o")]) == 0

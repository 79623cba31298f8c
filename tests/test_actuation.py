"""LoCoBot actuation noise: sample statistics against the truncated-Gaussian moments, bounds, axes."""

from __future__ import annotations

import json
import math
import zlib

import numpy as np
import pytest
from scipy.stats import norm

from posenoise.datasets.agent import ACTION_SPECS, Action, step_pose
from posenoise.datasets.navigation import NavGrid
from posenoise.noise.actuation import (CONTROLLERS, PYROBOT_NOISE_MODELS, ROBOTS, ActuationNoiseError, LoCoBotNoise,
                                       truncated_moments)

N = 40_000
ACTIONS = (Action.MOVE_FORWARD, Action.TURN_LEFT, Action.TURN_RIGHT)


def test_transcribed_table_matches_the_shipped_json(noise_data_dir):
    shipped = json.loads((noise_data_dir / "pyrobot_noise_models.json").read_text())
    for robot in ROBOTS:
        for controller in CONTROLLERS:
            for kind in ("linear_motion", "rotational_motion"):
                for part in ("linear", "rotation"):
                    ours = PYROBOT_NOISE_MODELS[robot][controller][kind][part]
                    assert [list(x) for x in ours] == shipped[robot][controller][kind][part]


def test_truncated_moments_by_hand():
    # Symmetric +-3 sigma: mean unchanged, variance 0.97334 sigma^2 (scipy's truncnorm moments).
    m, v = truncated_moments(np.array(0.5), np.array(2.0), np.array(-3.0), np.array(3.0))
    z = norm.cdf(3) - norm.cdf(-3)
    assert float(m) == pytest.approx(0.5)
    assert float(v) == pytest.approx(4.0 * (1 - 6 * norm.pdf(3) / z), rel=1e-12)
    assert float(v) / 4.0 == pytest.approx(0.97334, abs=1e-5)


@pytest.mark.parametrize("robot", ROBOTS)
@pytest.mark.parametrize("controller", CONTROLLERS)
@pytest.mark.parametrize("multiplier", [0.5, 1.0, 2.0])
def test_sample_moments_match_the_model(robot, controller, multiplier):
    noise = LoCoBotNoise(robot, controller, multiplier)
    rng = np.random.default_rng(zlib.crc32(f"{robot}{controller}{multiplier}".encode()))
    spec = ACTION_SPECS["emqa"]
    for action in ACTIONS:
        s = noise.sample_many(np.full(N, int(action)), spec, rng)
        mean, var = noise.moments(action, spec)
        lo, hi = noise.bounds(action, spec)
        assert np.all(s >= lo - 1e-12) and np.all(s <= hi + 1e-12)  # truncation never exceeded
        for k in range(3):
            if var[k] == 0:
                assert np.all(s[:, k] == mean[k])
                continue
            se = math.sqrt(var[k] / N)
            assert abs(s[:, k].mean() - mean[k]) < 5 * se, (action, k)
            # Variance of a bounded variable: its sampling sd is below sqrt(E[(x - mu)^4] / N) <= range^2 / sqrt(N).
            assert abs(s[:, k].var() / var[k] - 1) < 0.05, (action, k)


def test_lower_bounds_and_sign_conventions():
    spec = ACTION_SPECS["emqa"]
    noise = LoCoBotNoise("LoCoBot", "Movebase", 1.0)  # large noise: the bounds are active
    rng = np.random.default_rng(1)
    fwd = noise.sample_many(np.full(N, 1), spec, rng)
    assert fwd[:, 0].min() >= -0.95 * spec.forward_m - 1e-12  # never moves backwards
    left = noise.sample_many(np.full(N, 2), spec, rng)
    right = noise.sample_many(np.full(N, 3), spec, rng)
    assert left[:, 2].min() >= -0.95 * spec.turn_rad - 1e-12
    assert right[:, 2].max() <= 0.95 * spec.turn_rad + 1e-12
    # Right turns overshoot like left ones: the rotation noise is mirrored.
    assert left[:, 2].mean() > 0 > right[:, 2].mean()
    assert right[:, 2].mean() == pytest.approx(-left[:, 2].mean(), rel=0.05)
    # The multiplier scales mean and stdev together (the truncation is in unscaled units).
    m1, v1 = LoCoBotNoise("LoCoBot", "ILQR", 1.0).moments(1, spec)
    m2, v2 = LoCoBotNoise("LoCoBot", "ILQR", 2.0).moments(1, spec)
    np.testing.assert_allclose(m2, 2 * m1)
    np.testing.assert_allclose(v2, 4 * v1)
    # emqa's 0.10 m forward step: the along-track noise is cut at -1.4 sigma, mean 0.026 m (habitat-sim's lower bound).
    m, _ = LoCoBotNoise("LoCoBot", "ILQR", 1.0).moments(1, spec)
    assert m[0] == pytest.approx(0.026, abs=5e-4)
    assert np.all(LoCoBotNoise("LoCoBot", "ILQR", 0.0).sample_many(np.full(10, 1), spec, rng) == 0)


def test_noise_acts_along_the_right_axes():
    # Open floor: a noisy forward step at yaw 0 moves along -z by (0.1 + n_along) and along +x
    # (the agent's right) by n_perp, then turns by n_rot.
    grid = NavGrid(np.ones((200, 200), bool), 0.05, -5.0, -5.0)
    spec = ACTION_SPECS["emqa"]

    class Fixed:
        def sample(self, action, spec, rng):
            return np.array([0.03, 0.02, 0.01])

    res = step_pose(grid, np.zeros(3), 1, spec, noise=Fixed(), rng=np.random.default_rng(0))
    np.testing.assert_allclose(res.pose, [0.02, -0.13, 0.01], atol=1e-12)
    # Facing -x (yaw +90 deg): along-heading is -x, the right is -z.
    res = step_pose(grid, np.array([0.0, 0.0, math.pi / 2]), 1, spec, noise=Fixed(), rng=np.random.default_rng(0))
    np.testing.assert_allclose(res.pose[:2], [-0.13, -0.02], atol=1e-12)
    # The real sampler plugs into the agent.
    noisy = step_pose(grid, np.zeros(3), 1, spec, noise=LoCoBotNoise(), rng=np.random.default_rng(0))
    assert not np.allclose(noisy.pose, [0.0, -0.1, 0.0])


def test_same_seed_same_noise_and_errors():
    spec = ACTION_SPECS["pointnav"]
    acts = np.array([1, 2, 3, 1, 0, 1])
    a = LoCoBotNoise().sample_many(acts, spec, np.random.default_rng(7))
    b = LoCoBotNoise().sample_many(acts, spec, np.random.default_rng(7))
    assert a.tobytes() == b.tobytes() and np.all(a[4] == 0)  # STOP has no noise
    with pytest.raises(ActuationNoiseError, match="unknown robot 'Roomba'"):
        LoCoBotNoise("Roomba")
    with pytest.raises(ActuationNoiseError, match="unknown controller 'PID'"):
        LoCoBotNoise("LoCoBot", "PID")
    with pytest.raises(ActuationNoiseError, match=">= 0"):
        LoCoBotNoise(multiplier=-0.5)


def test_noise_spec_parses_scales_and_prints_back():
    n = LoCoBotNoise.parse("ILQR:0.5")
    assert (n.robot, n.controller, n.multiplier) == ("LoCoBot", "ILQR", 0.5)
    n = LoCoBotNoise.parse("LoCoBot-Lite/Proportional")
    assert (n.robot, n.controller, n.multiplier) == ("LoCoBot-Lite", "Proportional", 1.0)
    assert str(LoCoBotNoise.parse("ILQR:1.0").scaled(0.5)) == "LoCoBot/ILQR:0.5"
    assert str(LoCoBotNoise.parse("LoCoBot-Lite/Movebase:2").scaled(1.5)) == "LoCoBot-Lite/Movebase:3"
    for text in ("ILQR", "LoCoBot/ILQR:0.25", "LoCoBot-Lite/Movebase:2"):
        n = LoCoBotNoise.parse(text)
        assert LoCoBotNoise.parse(str(n)) == n and hash(LoCoBotNoise.parse(str(n))) == hash(n)
    assert LoCoBotNoise.parse("ILQR:1") != LoCoBotNoise.parse("ILQR:2")


@pytest.mark.parametrize("bad, why", [("ILQR:x", "multiplier after ':' must be a number"),
                                      ("Nope:1", "unknown controller 'Nope'"), ("Mars/ILQR:1", "unknown robot 'Mars'"),
                                      ("ILQR:-1", "must be >= 0"), ("", "expected \\[ROBOT/\\]CONTROLLER"),
                                      ("LoCoBot:ILQR:1", "multiplier after ':' must be a number")])
def test_bad_noise_specs_say_what_was_expected_and_name_no_flag(bad, why):
    with pytest.raises(ActuationNoiseError, match=why) as info:
        LoCoBotNoise.parse(bad)
    assert "--" not in str(info.value)


def test_one_stacked_draw_is_one_truncnorm_call_per_dimension_bit_for_bit():
    """``sample_truncated`` draws every dimension of several truncated Gaussians in one scipy call; it must
    give what one ``truncnorm.rvs(size=n)`` per dimension gives (the order the draws had before it), to
    the bit, and leave the generator in the same state; a dimension without noise draws nothing."""
    from scipy.stats import truncnorm

    from posenoise.noise.actuation import TruncatedGaussian, sample_truncated

    lin = TruncatedGaussian((0.01, -0.002), (4e-5, 9e-6))
    rot = TruncatedGaussian((0.003,), (2e-5,))
    flat = TruncatedGaussian((0.02, 0.0), (1e-5, 0.0))  # its second dimension has no noise
    for n in (1, 2, 5, 64):
        lower = np.tile([-0.05, np.nan], (n, 1))
        parts = [(lin, lower), (rot, None), (flat, None)]
        a, b = np.random.default_rng([n, 1]), np.random.default_rng([n, 1])
        got = sample_truncated(a, n, parts)
        for (g, low), out in zip(parts, got):
            lo, hi = (np.broadcast_to(v, (n, len(g.mean))) for v in g.bounds(low))
            for k in range(len(g.mean)):
                if g.std[k] == 0:
                    assert np.all(out[:, k] == g.mean[k])
                else:
                    want = truncnorm.rvs(lo[:, k], hi[:, k], loc=g.mean[k], scale=g.std[k], size=n, random_state=b)
                    assert np.array_equal(out[:, k], want), (n, k)
        assert a.random() == b.random()

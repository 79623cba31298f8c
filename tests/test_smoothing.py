"""Pose smoothing (posenoise.robustness.smoothing): gtsam and filterpy against statistics and closed forms."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from posenoise.datasets.agent import Action, get_spec
from posenoise.geometry import between, compose, integrate
from posenoise.noise.actuation import LoCoBotNoise
from posenoise.noise.poses import _local_delta
from posenoise.robustness.smoothing import (SMOOTHERS, Odometry, SmoothingError, action_odometry, filter_ekf, nees,
                                            nees_bounds, smooth, smooth_gtsam, vo_odometry, vo_sigmas)
from posenoise.robustness.smoothing.kalman import _between_jacobian, _compose_jacobians

START = np.array([1.0, 2.0, 0.3])
SIG_A = np.array([0.02, 0.03, 0.004])  # the "actions" stream (m, m, rad)
SIG_V = np.array([0.03, 0.015, 0.003])  # the "VO" stream


def _true_deltas(T: int) -> np.ndarray:
    d = np.tile([0.0, -0.1, 0.05], (T, 1))
    d[::3, 2] = -0.12
    return d


def _streams(rng, true_d, sig_a=SIG_A, sig_v=SIG_V):
    T = true_d.shape[0]
    da = true_d + rng.normal(size=(T, 3)) * sig_a
    dv = true_d + rng.normal(size=(T, 3)) * sig_v
    return (Odometry(da, np.tile(np.diag(sig_a ** 2), (T, 1, 1)), "a"),
            Odometry(dv, np.tile(np.diag(sig_v ** 2), (T, 1, 1)), "v"))


def _rmse(est, truth):
    return float(np.sqrt(np.mean(np.sum((est[:, :2] - truth[:, :2]) ** 2, axis=1))))


@pytest.mark.parametrize("method", SMOOTHERS)
def test_smoothing_reduces_rmse_and_its_covariance_is_consistent(method):
    """Known Gaussian odometry noise on two streams: the fused estimate beats each stream, and the
    NEES of the last and a middle pose over independent trials stays within the chi-square bounds."""
    rng = np.random.default_rng(7)
    T, trials = 25, 160
    true_d = _true_deltas(T)
    truth = integrate(true_d, start=START)
    kw = {"robust": None} if method in ("gtsam", "isam2") else {}
    fused, raw, last, mid = [], [], [], []
    for _ in range(trials):
        a, v = _streams(rng, true_d)
        r = smooth(method, START, [a, v], **kw)
        fused.append(_rmse(r.poses, truth))
        raw.append([_rmse(integrate(a.deltas, start=START), truth), _rmse(integrate(v.deltas, start=START), truth)])
        e = nees(r.poses, r.covariances, truth)
        last.append(e[-1])
        mid.append(e[T // 2])
    raw = np.mean(raw, axis=0)
    assert np.mean(fused) < 0.8 * raw.min()
    lo, hi = nees_bounds(trials)
    assert lo < np.mean(last) < hi, (method, np.mean(last), (lo, hi))
    assert lo < np.mean(mid) < hi, (method, np.mean(mid), (lo, hi))


def test_nees_bounds_hold_for_true_gaussian_errors():
    rng = np.random.default_rng(0)
    cov = np.array([[0.04, 0.01, 0.0], [0.01, 0.02, 0.001], [0.0, 0.001, 0.003]])
    e = rng.multivariate_normal(np.zeros(3), cov, size=2000)
    truth = np.tile(START, (2000, 1))
    values = nees(truth - e, np.tile(cov, (2000, 1, 1)), truth)
    lo, hi = nees_bounds(2000)
    assert lo < values.mean() < hi
    assert nees_bounds(2000)[0] < 3 < nees_bounds(2000)[1]
    # an overconfident covariance (a quarter of the truth) is caught
    assert nees(truth - e, np.tile(cov / 4, (2000, 1, 1)), truth).mean() > hi


def test_ekf_equals_the_closed_form_kalman_filter_on_a_linear_case():
    """Straight motion at yaw 0 with (nearly) no heading noise: the model is linear, x_t = x_{t-1} + u,
    z = x_t - x_{t-1}; the KF in closed form fuses the two per step by information weighting."""
    rng = np.random.default_rng(3)
    T = 30
    sa, sv = np.array([0.02, 0.05, 1e-9]), np.array([0.04, 0.01, 1e-9])
    true_d = np.tile([0.0, -0.1, 0.0], (T, 1))
    da = true_d + rng.normal(size=(T, 3)) * sa * [1, 1, 0]
    dv = true_d + rng.normal(size=(T, 3)) * sv * [1, 1, 0]
    start = np.zeros(3)
    a = Odometry(da, np.tile(np.diag(sa ** 2), (T, 1, 1)))
    v = Odometry(dv, np.tile(np.diag(sv ** 2), (T, 1, 1)))
    r = filter_ekf(start, [a, v], start_sigma=(0.01, 0.02, 1e-9))
    # closed form (textbook KF on the augmented linear system, written out per axis)
    x, P = start.copy(), np.diag([0.01, 0.02, 1e-9]) ** 2
    for t in range(T):
        Qa, Rv = np.diag(sa ** 2), np.diag(sv ** 2)
        # predict [x_prev, x_prev + u] and update with z = x_new - x_prev
        F = np.block([[np.eye(3)], [np.eye(3)]])
        xa = np.concatenate([x, x + da[t]])
        Pa = F @ P @ F.T + np.block([[np.zeros((3, 3)), np.zeros((3, 3))], [np.zeros((3, 3)), Qa]])
        H = np.hstack([-np.eye(3), np.eye(3)])
        S = H @ Pa @ H.T + Rv
        K = Pa @ H.T @ np.linalg.inv(S)
        xa = xa + K @ (dv[t] - H @ xa)
        Pa = (np.eye(6) - K @ H) @ Pa
        x, P = xa[3:], Pa[3:, 3:]
        np.testing.assert_allclose(r.poses[t + 1, :2], x[:2], atol=1e-9)
        np.testing.assert_allclose(r.covariances[t + 1, :2, :2], P[:2, :2], atol=1e-12)
    # and the information-weighted fusion it amounts to
    w = (1 / sa[:2] ** 2) / (1 / sa[:2] ** 2 + 1 / sv[:2] ** 2)
    fused = w * da[:, :2] + (1 - w) * dv[:, :2]
    np.testing.assert_allclose(r.poses[1:, :2], np.cumsum(fused, axis=0), atol=1e-9)
    step_var = 1 / (1 / sa[:2] ** 2 + 1 / sv[:2] ** 2)
    np.testing.assert_allclose(np.diagonal(r.covariances[-1])[:2], [0.01 ** 2, 0.02 ** 2] + T * step_var, rtol=1e-9)


def test_isam2_matches_batch_levenberg_marquardt():
    rng = np.random.default_rng(11)
    a, v = _streams(rng, _true_deltas(40))
    lm = smooth_gtsam(START, [a, v], method="lm", robust=None)
    inc = smooth_gtsam(START, [a, v], method="isam2", robust=None)
    np.testing.assert_allclose(inc.poses, lm.poses, atol=1e-8)
    np.testing.assert_allclose(inc.covariances, lm.covariances, atol=1e-10)
    assert inc.filtered.shape == lm.poses.shape and np.allclose(inc.filtered[-1], inc.poses[-1], atol=1e-8)
    assert np.abs(inc.filtered[1:-1] - inc.poses[1:-1]).max() > 0  # online estimates, not the smoothed ones
    # with Huber kernels both reweight iteratively and stop at slightly different points
    lm, inc = smooth_gtsam(START, [a, v], method="lm"), smooth_gtsam(START, [a, v], method="isam2")
    np.testing.assert_allclose(inc.poses, lm.poses, atol=1e-4)
    assert lm.info["final_error"] < lm.info["initial_error"]


def test_gtsam_and_ekf_agree_on_a_chain():
    rng = np.random.default_rng(5)
    a, v = _streams(rng, _true_deltas(30))
    g = smooth_gtsam(START, [a, v], robust=None)
    e = filter_ekf(START, [a, v])
    np.testing.assert_allclose(g.poses, e.poses, atol=2e-4)
    # linearised at the smoothed and at the filtered poses: equal to 5 % of the largest entry
    np.testing.assert_allclose(g.covariances[-1], e.covariances[-1], rtol=0, atol=0.05 * np.abs(e.covariances[-1]).max())


def test_huber_kernel_resists_a_collision():
    """The action stream claims a step that never happened (a collision): with the Huber kernel the
    smoother leans on the tighter VO for that step far more than the Gaussian weighting does. (With
    two streams there is no consensus: a Huber kernel can only down-weight the looser one.)"""
    rng = np.random.default_rng(2)
    T = 30
    true_d = _true_deltas(T)
    true_d[10] = 0.0  # the agent bumped and stayed
    truth = integrate(true_d, start=START)
    a, v = _streams(rng, true_d, sig_a=np.array([0.03, 0.03, 0.004]), sig_v=np.array([0.01, 0.01, 0.003]))
    bad = a.deltas.copy()
    bad[10] = [0.0, -0.25, 0.0]  # the command: an 8-sigma outlier
    a = Odometry(bad, a.covariances, "a")
    robust = smooth_gtsam(START, [a, v])
    plain = smooth_gtsam(START, [a, v], robust=None)
    err = lambda p: np.linalg.norm(between(p[10], p[11])[:2] - true_d[10, :2])  # noqa: E731
    assert err(robust.poses) < 0.5 * err(plain.poses)
    assert _rmse(robust.poses, truth) < _rmse(plain.poses, truth)


def test_jacobians_match_finite_differences():
    rng = np.random.default_rng(0)
    for _ in range(5):
        p, u, b = rng.normal(size=3), rng.normal(size=3) * 0.3, rng.normal(size=3)
        F, G = _compose_jacobians(p, u)
        H = _between_jacobian(p, b)
        eps = 1e-6
        for i in range(3):
            dp = np.eye(3)[i] * eps
            np.testing.assert_allclose((compose(p + dp, u) - compose(p - dp, u)) / (2 * eps), F[:, i], atol=1e-6)
            np.testing.assert_allclose((compose(p, u + dp) - compose(p, u - dp)) / (2 * eps), G[:, i], atol=1e-6)
            np.testing.assert_allclose((between(p + dp, b) - between(p - dp, b)) / (2 * eps), H[:, i], atol=1e-6)
            np.testing.assert_allclose((between(p, b + dp) - between(p, b - dp)) / (2 * eps), H[:, 3 + i], atol=1e-6)


@pytest.mark.parametrize("action", [Action.MOVE_FORWARD, Action.TURN_LEFT, Action.TURN_RIGHT])
def test_action_odometry_matches_the_actuation_samples(action):
    """The action stream's mean and covariance against 40,000 noisy motions drawn from the model."""
    spec, noise = get_spec("emqa"), LoCoBotNoise("LoCoBot", "ILQR", 1.0)
    n = 40_000
    draws = noise.sample_many(np.full(n, int(action)), spec, np.random.default_rng(0))
    motions = np.array([_local_delta(int(action), spec, d) for d in draws])
    od = action_odometry(np.array([int(action)]), spec, noise)
    sd = motions.std(axis=0)
    np.testing.assert_allclose(od.deltas[0], motions.mean(axis=0), atol=float(4 * sd.max() / math.sqrt(n)))
    np.testing.assert_allclose(np.sqrt(np.diag(od.covariances[0])), sd, rtol=0.03)
    assert np.allclose(od.covariances[0] - np.diag(np.diag(od.covariances[0])), 0)


def test_vo_sigmas_from_validation_errors(tmp_path):
    files = {}
    for k, name in enumerate(("forward", "left", "right")):
        d = tmp_path / name
        d.mkdir()
        (d / "results.json").write_text(json.dumps({"rows": [{"model": name, "file": "model.pt", "val_mae_x": 0.01 * (k + 1),
                                                              "val_mae_z": 0.02, "val_mae_yaw": 0.0}]}))
        files[name] = d / "model.pt"
    s = vo_sigmas(files)
    assert s[int(Action.TURN_LEFT)][0] == pytest.approx(0.02 * math.sqrt(math.pi / 2))
    assert s[int(Action.MOVE_FORWARD)][2] == pytest.approx(1e-4)  # the floor
    od = vo_odometry(np.zeros((3, 3)), np.array([1, 3, 0]), s)
    assert od.covariances[1, 0, 0] == pytest.approx((0.03 * math.sqrt(math.pi / 2)) ** 2)
    assert od.covariances[2, 0, 0] == pytest.approx(1e-8)  # a stop
    (tmp_path / "right" / "results.json").write_text("{not json")
    with pytest.raises(SmoothingError, match=r"right/results\.json: no validation errors of the right model"):
        vo_sigmas(files)


def test_bad_input_is_refused():
    a, v = _streams(np.random.default_rng(0), _true_deltas(5))
    short = Odometry(v.deltas[:4], v.covariances[:4])
    with pytest.raises(SmoothingError, match="different lengths"):
        smooth("gtsam", START, [a, short])
    with pytest.raises(SmoothingError, match="unknown smoother 'kalman'"):
        smooth("kalman", START, [a, v])
    with pytest.raises(SmoothingError, match="positive definite"):
        Odometry(a.deltas, -a.covariances)
    with pytest.raises(SmoothingError, match="finite"):
        Odometry(a.deltas * np.nan, a.covariances)
    with pytest.raises(SmoothingError, match="at least one"):
        smooth("ekf", START, [])
    with pytest.raises(SmoothingError, match="start must be"):
        smooth("ukf", np.zeros(2), [a, v])


def test_bumped_steps_loosen_the_action_factor():
    spec, noise = get_spec("emqa"), LoCoBotNoise("LoCoBot", "ILQR", 1.0)
    acts = np.array([int(Action.MOVE_FORWARD)] * 3)
    plain = action_odometry(acts, spec, noise)
    hit = action_odometry(acts, spec, noise, collided=np.array([False, True, False]))
    np.testing.assert_array_equal(hit.deltas, plain.deltas)
    np.testing.assert_array_equal(hit.covariances[[0, 2]], plain.covariances[[0, 2]])
    assert hit.covariances[1, 1, 1] == pytest.approx(max(plain.covariances[1, 1, 1], spec.forward_m ** 2))
    assert hit.covariances[1, 2, 2] == plain.covariances[1, 2, 2]  # the rotation is applied as usual
    with pytest.raises(SmoothingError, match="collided must be"):
        action_odometry(acts, spec, noise, collided=np.array([True]))


def _correlated_draws(rng, n, C):
    return rng.multivariate_normal(np.zeros(6), C, size=n)


def test_joint_fusion_is_the_blue_of_correlated_streams(tmp_path):
    """Two streams with correlated errors: the fusion fitted on calibration draws has the error
    variance it claims (NEES ~ 3), beats both streams, and ignores a stream that only repeats the other."""
    from posenoise.robustness.smoothing import fit_joint_noise, fused_odometry, load_joint_noise, save_joint_noise

    rng = np.random.default_rng(0)
    A = np.diag([0.03, 0.03, 0.01])
    B = np.diag([0.02, 0.04, 0.006])
    rho = 0.7
    C = np.block([[A @ A, rho * A @ B], [rho * B @ A, B @ B]])
    mean = np.array([0.002, -0.01, 0.0, 0.0, 0.004, 0.001])
    n = 6000
    truth = np.tile([0.0, -0.1, 0.0], (n, 1))
    acts = np.full(n, int(Action.MOVE_FORWARD))
    hit = np.zeros(n, bool)
    e = _correlated_draws(rng, n, C) + mean
    joint = fit_joint_noise([acts], [hit], [truth + e[:, :3]], [truth + e[:, 3:]], [truth])
    model = joint.lookup(int(Action.MOVE_FORWARD), False)
    np.testing.assert_allclose(model[1], C, atol=3e-5)
    path = save_joint_noise(joint, tmp_path / "j.json")
    joint = load_joint_noise(path)
    # fresh draws through the fitted model
    e2 = _correlated_draws(rng, n, C) + mean
    a = Odometry(truth + e2[:, :3], np.tile(A @ A, (n, 1, 1)))
    f = fused_odometry(acts, hit, a, truth + e2[:, 3:], joint)
    err = f.deltas - truth
    values = np.einsum("ni,ni->n", err, np.linalg.solve(f.covariances, err[..., None])[..., 0])
    lo, hi = nees_bounds(n)
    assert lo < values.mean() < hi
    assert np.all(err.std(axis=0) < np.minimum(e2[:, :3].std(axis=0), e2[:, 3:].std(axis=0)))
    # a VO that only repeats the action stream adds nothing: the fusion keeps the action's error
    C2 = np.block([[A @ A, A @ A], [A @ A, A @ A]]) + 1e-10 * np.eye(6)
    e3 = _correlated_draws(rng, n, C2)
    dup = fit_joint_noise([acts], [hit], [truth + e3[:, :3]], [truth + e3[:, 3:]], [truth])
    f3 = fused_odometry(acts, hit, Odometry(truth + e3[:, :3], np.tile(A @ A, (n, 1, 1))), truth + e3[:, 3:], dup)
    np.testing.assert_allclose(np.sqrt(f3.covariances[0].diagonal()), np.diag(A), rtol=0.05)
    (tmp_path / "bad.json").write_text('{"format": "other"}')
    with pytest.raises(SmoothingError, match="bad.json: not a readable joint-noise calibration"):
        load_joint_noise(tmp_path / "bad.json")
    with pytest.raises(SmoothingError, match="no .* key has"):
        fit_joint_noise([acts[:5]], [hit[:5]], [truth[:5]], [truth[:5]], [truth[:5]])

"""APE / RPE / association / Umeyama against evo run in the test, and the EMQA RMSE by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest
from evo.core import filters as evo_filters
from evo.core import geometry as evo_geometry
from evo.core import metrics as evo_metrics
from evo.core import sync as evo_sync
from evo.core.trajectory import PoseTrajectory3D
from evo.tools import file_interface
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from posenoise import geometry as g
from posenoise import metrics as m

PAIRS = {
    "fr2_desk": ("fr2_desk_groundtruth.txt", "fr2_desk_ORB.txt"),
    "fr1_xyz": ("freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-rgbdslam.txt"),
}


def evo_pe(ref_path, est_path, *, metric="ape", align="none", delta=1, unit="frames", all_pairs=False,
           max_diff=0.01, relation="trans"):
    """The same evaluation computed by evo's own API (what evo_ape / evo_rpe do)."""
    ref = file_interface.read_tum_trajectory_file(str(ref_path))
    est = file_interface.read_tum_trajectory_file(str(est_path))
    ref, est = evo_sync.associate_trajectories(ref, est, max_diff=max_diff)
    if align != "none":
        est.align(ref, correct_scale=align == "sim3")
    relation = (evo_metrics.PoseRelation.translation_part if relation == "trans"
                else evo_metrics.PoseRelation.rotation_angle_deg)
    if metric == "ape":
        pe = evo_metrics.APE(relation)
    else:
        evo_unit = evo_metrics.Unit.frames if unit == "frames" else evo_metrics.Unit.meters
        pe = evo_metrics.RPE(relation, delta, evo_unit, all_pairs=all_pairs)
    pe.process_data((ref, est))
    return pe


def assert_matches_evo(ours: m.PoseErrorResult, evo_pe_result, tol=1e-9):
    evo_stats = evo_pe_result.get_all_statistics()
    assert ours.pairs == len(evo_pe_result.error)
    for key in m.STATISTICS:
        assert ours.stats[key] == pytest.approx(evo_stats[key], abs=tol), key
    np.testing.assert_allclose(ours.errors, evo_pe_result.error, atol=tol)


# ---- the reference figures --------------------------------------------------------


@pytest.mark.parametrize(
    "pair, align, expected, pairs",
    [("fr2_desk", "se3", 0.008119, 2174), ("fr2_desk", "sim3", 0.006123, 2174), ("fr1_xyz", "se3", 0.013470, None)],
)
def test_ape_reference_figures(traj_dir, pair, align, expected, pairs):
    ref_path, est_path = (traj_dir / f for f in PAIRS[pair])
    ours = m.ape(g.read_tum(ref_path), g.read_tum(est_path), align=align)
    assert round(ours.stats["rmse"], 6) == expected
    if pairs is not None:
        assert ours.pairs == pairs
    assert_matches_evo(ours, evo_pe(ref_path, est_path, align=align), tol=1e-6)


@pytest.mark.parametrize("pair", sorted(PAIRS))
@pytest.mark.parametrize("align", ["none", "se3", "sim3"])
def test_ape_matches_evo(traj_dir, pair, align):
    ref_path, est_path = (traj_dir / f for f in PAIRS[pair])
    ours = m.ape(g.read_tum(ref_path), g.read_tum(est_path), align=align)
    assert_matches_evo(ours, evo_pe(ref_path, est_path, align=align))


@pytest.mark.parametrize(
    "pair, delta, unit, align, all_pairs",
    [
        ("fr2_desk", 1, "frames", "none", False),
        ("fr2_desk", 10, "frames", "se3", False),
        ("fr2_desk", 5, "frames", "none", True),
        ("fr2_desk", 0.5, "meters", "none", False),
        ("fr2_desk", 0.2, "meters", "sim3", True),
        ("fr1_xyz", 10, "frames", "none", False),
        ("fr1_xyz", 0.1, "meters", "se3", False),
    ],
)
def test_rpe_matches_evo(traj_dir, pair, delta, unit, align, all_pairs):
    ref_path, est_path = (traj_dir / f for f in PAIRS[pair])
    ours = m.rpe(g.read_tum(ref_path), g.read_tum(est_path), delta=delta, unit=unit, align=align,
                 all_pairs=all_pairs)
    assert_matches_evo(ours, evo_pe(ref_path, est_path, metric="rpe", delta=delta, unit=unit, align=align,
                                    all_pairs=all_pairs))


@pytest.mark.parametrize("pair, delta, align", [("fr2_desk", 1, "none"), ("fr2_desk", 10, "se3"),
                                               ("fr1_xyz", 1, "none")])
def test_rpe_rotation_angle_matches_evo(traj_dir, pair, delta, align):
    ref_path, est_path = (traj_dir / f for f in PAIRS[pair])
    ours = m.rpe(g.read_tum(ref_path), g.read_tum(est_path), delta=delta, align=align, relation="angle_deg")
    assert_matches_evo(ours, evo_pe(ref_path, est_path, metric="rpe", delta=delta, align=align,
                                    relation="angle_deg"), tol=1e-7)


def test_rotation_angle_analytic_and_bad_relation():
    angles = np.array([0.0, 1e-9, 0.3, np.pi / 2, np.pi - 1e-6, np.pi])
    axes = Rotation.random(angles.size, random_state=0).as_rotvec()
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    R = Rotation.from_rotvec(axes * angles[:, None]).as_matrix()
    np.testing.assert_allclose(m.rotation_angle(R), angles, atol=1e-9)
    traj = g.Trajectory(np.arange(3.0), np.repeat(np.eye(4)[None], 3, axis=0))
    with pytest.raises(m.MetricsError, match="relation"):
        m.rpe(traj, traj, relation="angle_rad")


def test_rpe_reference_figures(traj_dir):
    fr2 = [g.read_tum(traj_dir / f) for f in PAIRS["fr2_desk"]]
    assert round(m.rpe(*fr2).stats["rmse"], 6) == 0.003490
    fr1 = [g.read_tum(traj_dir / f) for f in PAIRS["fr1_xyz"]]
    assert round(m.rpe(*fr1, delta=10, unit="frames").stats["rmse"], 6) == 0.014610


# ---- association --------------------------------------------------------------------------


def random_traj(stamps, seed=0):
    rng = np.random.default_rng(seed)
    n = len(stamps)
    xyz = np.cumsum(rng.normal(scale=0.05, size=(n, 3)), axis=0)
    quat_wxyz = np.roll(Rotation.random(n, random_state=seed).as_quat(), 1, axis=1)
    return g.Trajectory.from_xyz_quat(stamps, xyz, quat_wxyz), PoseTrajectory3D(xyz, quat_wxyz, np.asarray(stamps))


stamps_strategy = st.lists(st.floats(0.0, 5.0, allow_nan=False), min_size=1, max_size=60)


@given(stamps_strategy, stamps_strategy, st.floats(0.0, 0.3), st.floats(-0.2, 0.2), st.booleans())
def test_associate_matches_evo(s1, s2, max_diff, offset, sort):
    a, b = np.array(s1), np.array(s2)
    if sort:
        a, b = np.sort(a), np.sort(b)
    # Quantise to a 1 ms grid as real stamps are (ties are then real ties, as in the files).
    a, b = np.round(a, 3), np.round(b, 3)
    _, evo_a = random_traj(a, 1)
    _, evo_b = random_traj(b, 2)
    try:
        evo_ref, evo_est = evo_sync.associate_trajectories(evo_a, evo_b, max_diff=max_diff, offset_2=offset)
    except evo_sync.SyncException:
        with pytest.raises(m.MetricsError, match="no matching timestamps"):
            m.associate(a, b, max_diff=max_diff, offset=offset)
        return
    idx_a, idx_b = m.associate(a, b, max_diff=max_diff, offset=offset)
    np.testing.assert_array_equal(a[idx_a], evo_ref.timestamps)
    np.testing.assert_array_equal(b[idx_b], evo_est.timestamps)


def test_associate_shared_data_and_hand_case(traj_dir):
    ref = g.read_tum(traj_dir / "fr2_desk_groundtruth.txt")
    est = g.read_tum(traj_dir / "fr2_desk_ORB.txt")
    i_ref, i_est = m.associate(ref.timestamps, est.timestamps)
    j_short, j_long = evo_sync.matching_time_indices(est.timestamps, ref.timestamps, 0.01)
    np.testing.assert_array_equal(i_est, j_short)
    np.testing.assert_array_equal(i_ref, j_long)
    assert i_ref.size == 2174
    # Hand case: ties go to the earlier stamp; stamps outside max_diff are dropped.
    r, e = m.associate(np.array([0.0, 1.0, 2.0, 3.0]), np.array([0.5, 2.004, 9.0]), max_diff=0.5)
    assert r.tolist() == [0, 2] and e.tolist() == [0, 1]


def test_associate_errors():
    with pytest.raises(m.MetricsError, match="no matching timestamps"):
        m.associate(np.array([0.0, 1.0]), np.array([5.0]), max_diff=0.01)
    with pytest.raises(m.MetricsError, match="max_diff"):
        m.associate(np.array([0.0]), np.array([0.0]), max_diff=-1)
    with pytest.raises(m.MetricsError, match="non-empty"):
        m.associate(np.array([]), np.array([0.0]))


# ---- Umeyama ------------------------------------------------------------------------------


@given(st.integers(0, 10_000), st.booleans())
def test_umeyama_matches_evo(seed, with_scale):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(30, 3))
    y = 1.7 * x @ Rotation.random(random_state=seed).as_matrix().T + rng.normal(size=3) + rng.normal(
        scale=0.05, size=(30, 3))
    ours = m.umeyama(x, y, with_scale=with_scale)
    r, t, c = evo_geometry.umeyama_alignment(x.T, y.T, with_scale)
    np.testing.assert_allclose(ours.rotation, r, atol=1e-10)
    np.testing.assert_allclose(ours.translation, t, atol=1e-10)
    assert ours.scale == pytest.approx(c, abs=1e-10)


def test_umeyama_recovers_a_known_similarity():
    rng = np.random.default_rng(5)
    x = rng.normal(size=(50, 3))
    R = Rotation.from_euler("zyx", [40, -25, 110], degrees=True).as_matrix()
    t = np.array([1.0, -2.0, 0.5])
    y = 0.4 * x @ R.T + t
    sim = m.umeyama(x, y, with_scale=True)
    np.testing.assert_allclose(sim.rotation, R, atol=1e-12)
    np.testing.assert_allclose(sim.translation, t, atol=1e-12)
    assert sim.scale == pytest.approx(0.4, abs=1e-12)
    rigid = m.umeyama(x, x @ R.T + t)
    np.testing.assert_allclose(rigid.rotation, R, atol=1e-12)
    assert rigid.scale == 1.0
    # A reflection in the data still gives a proper rotation (det +1).
    assert np.linalg.det(m.umeyama(x, x * [1, 1, -1]).rotation) == pytest.approx(1.0)


def test_umeyama_degenerate():
    x = np.zeros((10, 3))
    x[:, 0] = np.arange(10)  # collinear points: rotation about the line is undetermined
    with pytest.raises(m.MetricsError, match="degenerate"):
        m.umeyama(x, x)
    with pytest.raises(m.MetricsError, match="equal shape"):
        m.umeyama(np.zeros((3, 3)), np.zeros((4, 3)))


def test_align_trajectory_moves_poses_consistently():
    rng = np.random.default_rng(2)
    poses = g.se3(Rotation.random(40, random_state=3).as_matrix(), rng.normal(size=(40, 3)))
    ref = g.Trajectory(np.arange(40.0), poses)
    R = Rotation.from_euler("z", 30, degrees=True).as_matrix()
    moved = g.Trajectory(np.arange(40.0), g.se3(R, [1.0, 2.0, 3.0]) @ poses)
    aligned, alignment = m.align_trajectory(moved, ref, "se3")
    np.testing.assert_allclose(aligned.poses, poses, atol=1e-10)
    np.testing.assert_allclose(alignment.rotation, R.T, atol=1e-10)
    assert m.ape(ref, moved, align="se3").stats["max"] < 1e-10
    assert m.rpe(ref, moved).stats["max"] < 1e-10  # RPE is invariant to a rigid motion


# ---- RPE pair selection -------------------------------------------------------------------


@given(st.integers(2, 80), st.floats(0.01, 1.0), st.booleans(), st.integers(0, 1000))
def test_rpe_pairs_by_path_match_evo(n, delta, all_pairs, seed):
    rng = np.random.default_rng(seed)
    poses = g.se3(np.broadcast_to(np.eye(3), (n, 3, 3)), np.cumsum(rng.uniform(0, 0.1, size=(n, 3)), axis=0))
    ours = m.rpe_pairs(poses, delta, "meters", all_pairs=all_pairs)
    ref = evo_filters.filter_pairs_by_path(list(poses), delta, 0.1 * delta, all_pairs)
    assert ours.tolist() == [list(p) for p in ref]


@given(st.integers(1, 60), st.integers(1, 12), st.booleans())
def test_rpe_pairs_by_index_match_evo(n, delta, all_pairs):
    poses = np.broadcast_to(np.eye(4), (n, 4, 4))
    ours = m.rpe_pairs(poses, delta, "frames", all_pairs=all_pairs)
    ref = evo_filters.filter_pairs_by_index(list(poses), delta, all_pairs)
    assert ours.tolist() == [list(p) for p in ref]


def test_rpe_errors(traj_dir):
    ref = g.read_tum(traj_dir / "freiburg1_rpy-dvo_first100.txt")
    with pytest.raises(m.MetricsError, match="positive integer"):
        m.rpe(ref, ref, delta=1.5, unit="frames")
    with pytest.raises(m.MetricsError, match="no pose pairs"):
        m.rpe(ref, ref, delta=1000)
    with pytest.raises(m.MetricsError, match="'frames' or 'meters'"):
        m.rpe(ref, ref, unit="seconds")
    with pytest.raises(m.MetricsError, match="align must be one of"):
        m.ape(ref, ref, align="sim2")


# ---- statistics and the EMQA RMSE ---------------------------------------------------------


def test_error_statistics_by_hand():
    s = m.error_statistics(np.array([3.0, 4.0]))
    assert s["rmse"] == pytest.approx(math.sqrt(12.5))
    assert (s["mean"], s["median"], s["std"], s["min"], s["max"], s["sse"]) == (3.5, 3.5, 0.5, 3.0, 4.0, 25.0)
    with pytest.raises(m.MetricsError, match="zero pose pairs"):
        m.error_statistics(np.array([]))


def test_emqa_rmse_is_the_mean_of_per_tour_rmses():
    # Tour 1: x off by 0.1 everywhere; tour 2 (twice as long): x off by 0.3, z by -0.2.
    # Per tour RMSE_x: 0.1 and 0.3 -> mean 0.2 (pooling the squares would give 0.2646).
    gt1, gt2 = np.zeros((10, 3)), np.zeros((20, 3))
    est1 = gt1 + [0.1, 0.0, 0.0]
    est2 = gt2 + [0.3, -0.2, 0.0]
    r = m.emqa_rmse([gt1, gt2], [est1, est2])
    assert r.x_m == pytest.approx(0.2)
    assert r.z_m == pytest.approx(0.1)
    assert r.heading_rad == 0.0
    assert (r.tours, r.steps) == (2, 30)
    np.testing.assert_allclose(r.per_tour, [[0.1, 0.0, 0.0], [0.3, 0.2, 0.0]])


def test_emqa_rmse_wraps_heading_and_mixes_errors():
    gt = np.array([[0.0, 0.0, math.pi - 0.01], [1.0, 1.0, 0.0]])
    est = np.array([[0.0, 0.0, -math.pi + 0.01], [1.0, 1.0, 0.04]])
    r = m.emqa_rmse([gt], [est])
    # Heading errors 0.02 (across the +-pi seam) and 0.04: sqrt((0.02^2 + 0.04^2) / 2).
    assert r.heading_rad == pytest.approx(math.sqrt((0.02**2 + 0.04**2) / 2))


def test_emqa_rmse_errors():
    with pytest.raises(m.MetricsError, match="same non-zero number"):
        m.emqa_rmse([], [])
    with pytest.raises(m.MetricsError, match="tour 0"):
        m.emqa_rmse([np.zeros((3, 3))], [np.zeros((4, 3))])

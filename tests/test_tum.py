"""TUM RGB-D reading and the Sim2Real preprocessing on the shared real frames (never copied)."""

from __future__ import annotations

import logging
import shutil

import cv2
import numpy as np
import pytest
from scipy import ndimage

from posenoise.datasets import tum


@pytest.fixture(scope="module")
def rpy(data_dir):
    return data_dir / "tum" / "fr1_rpy_first30"


@pytest.fixture(scope="module")
def seq(rpy):
    return tum.load_sequence(rpy)


def _lines(path):
    return [ln.split() for ln in path.read_text().splitlines() if ln.strip() and not ln.startswith("#")]


def _copy(rpy, dst, n=3):
    """A small sequence folder with the first n frames of fr1_rpy (to damage in a test)."""
    dst.mkdir()
    (dst / "rgb").mkdir()
    (dst / "depth").mkdir()
    rows = _lines(rpy / "associations.txt")[:n]
    for name, col in (("rgb.txt", 0), ("depth.txt", 2)):
        (dst / name).write_text("# header\n" + "".join(f"{r[col]} {r[col + 1]}\n" for r in rows))
    for r in rows:
        shutil.copy(rpy / r[1], dst / r[1])
        shutil.copy(rpy / r[3], dst / r[3])
    shutil.copy(rpy / "groundtruth.txt", dst / "groundtruth.txt")
    return dst, rows


# ---- association ----------------------------------------------------------------------------


def test_association_matches_associations_txt(rpy):
    rgb = tum.read_file_list(rpy / "rgb.txt")
    depth = tum.read_file_list(rpy / "depth.txt")
    ours = [(f"{a:.6f}", rgb[a][0], f"{b:.6f}", depth[b][0]) for a, b in tum.associate(rgb, depth)]
    assert ours == [tuple(r) for r in _lines(rpy / "associations.txt")]
    assert len(ours) == 30
    # and the sequence loader gives the same pairs either way
    from_txt = tum.load_sequence(rpy, use_associations=False)
    from_file = tum.load_sequence(rpy)
    assert [(f.stamp, f.depth_stamp) for f in from_txt.frames] == [(f.stamp, f.depth_stamp) for f in from_file.frames]
    assert from_file.report["group"]["pairs_from"] == "associations.txt"


def test_association_rule_is_greedy_smallest_difference_first():
    # 1.012 is within 0.02 of both; the smaller difference (1.02: 0.008, 1.00: 0.012) wins
    assert tum.associate([1.00, 1.02], [1.012]) == [(1.02, 1.012)]
    assert tum.associate([1.00, 1.02], [1.011, 1.012]) == [(1.00, 1.011), (1.02, 1.012)]
    # each stamp is used once: 1.010 goes to the nearer 1.015, and 1.00 stays unmatched
    assert tum.associate([1.00, 1.015], [1.010]) == [(1.015, 1.010)]
    # strict: a difference of exactly max_difference is not a match (TUM's associate.py uses <)
    assert tum.associate([1.0], [1.5], max_difference=0.5) == []
    assert tum.associate([1.0], [1.499], max_difference=0.5) == [(1.0, 1.499)]
    # the offset is added to the second stream
    assert tum.associate([2.0], [1.0], offset=1.0) == [(2.0, 1.0)]
    assert tum.associate([], [1.0]) == []
    with pytest.raises(tum.TumError, match="max_difference"):
        tum.associate([1.0], [1.0], max_difference=-1)


def test_poses_follow_the_groundtruth_file(seq, rpy):
    gt = {float(r[0]): [float(x) for x in r[1:]] for r in _lines(rpy / "groundtruth.txt")}
    f = seq.frames[5]
    assert abs(f.pose_stamp - f.stamp) < 0.02
    tx, ty, tz, qx, qy, qz, qw = gt[f.pose_stamp]
    np.testing.assert_allclose(f.pose[:3, 3], [tx, ty, tz])
    from scipy.spatial.transform import Rotation
    np.testing.assert_allclose(f.pose[:3, :3], Rotation.from_quat([qx, qy, qz, qw]).as_matrix(), atol=1e-9)


# ---- images ---------------------------------------------------------------------------------


def test_depth_is_png_over_5000(seq):
    f = seq.frames[0]
    raw = cv2.imread(str(f.depth), cv2.IMREAD_UNCHANGED)  # an independent decoder
    assert raw.dtype == np.uint16
    d = tum.read_depth(f.depth, seq.camera)
    assert d.dtype == np.float32 and d.shape == (480, 640)
    np.testing.assert_array_equal(d, raw.astype(np.float32) / np.float32(5000.0))
    assert (d == 0).any() and 0.3 < np.median(d[d > 0]) < 5.0


def test_depth_of_known_values(tmp_path):
    from PIL import Image

    vals = np.array([[0, 5000, 12345], [65535, 1, 2500]], dtype=np.uint16)
    Image.fromarray(vals).save(tmp_path / "d.png")
    np.testing.assert_allclose(tum.read_depth(tmp_path / "d.png"), vals / 5000.0, rtol=1e-7)


def test_rgb_matches_an_independent_decoder(seq):
    f = seq.frames[0]
    ours = tum.read_rgb(f.rgb, seq.camera)
    ref = cv2.cvtColor(cv2.imread(str(f.rgb)), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(ours, ref)


def test_camera_from_folder_name_and_bad_names(rpy, tmp_path):
    assert tum.camera_for(rpy).name == "fr1"
    assert tum.camera_for(tmp_path / "rgbd_dataset_freiburg3_long_office", None).name == "fr3"
    assert tum.camera_for(tmp_path, "freiburg2").fx == pytest.approx(520.908620)
    with pytest.raises(tum.TumError, match="pass the camera \\(`camera` fr1"):
        tum.camera_for(tmp_path / "my_sequence")
    with pytest.raises(tum.TumError, match="unknown TUM camera"):
        tum.camera_for(tmp_path, "fr4")


def test_undistortion_moves_a_point_to_its_pinhole_projection():
    cam = tum.TUM_CAMERAS["fr1"]
    point = np.array([[0.35, -0.25, 1.0]])  # a ray towards a corner, where distortion is large
    distorted, _ = cv2.projectPoints(point, np.zeros(3), np.zeros(3), cam.K, np.asarray(cam.distortion))
    ud, vd = distorted.ravel()
    rgb = np.zeros((480, 640, 3), np.uint8)
    depth = np.zeros((480, 640), np.float32)
    cv2.circle(rgb, (int(round(ud)), int(round(vd))), 3, (255, 255, 255), -1)
    depth[int(round(vd)) - 3:int(round(vd)) + 4, int(round(ud)) - 3:int(round(ud)) + 4] = 2.0
    rgb_u, depth_u = tum.undistort_frame(rgb, depth, cam)
    u_pin = cam.fx * 0.35 + cam.cx
    v_pin = cam.fy * -0.25 + cam.cy
    assert abs(u_pin - ud) > 5  # the distortion moves this point visibly
    v, u = np.nonzero(rgb_u[..., 0] > 128)
    assert abs(u.mean() - u_pin) < 1.5 and abs(v.mean() - v_pin) < 1.5
    assert set(np.unique(depth_u)) <= {0.0, 2.0}  # nearest: no mixed depths
    dv, du = np.nonzero(depth_u > 0)
    assert abs(du.mean() - u_pin) < 1.5 and abs(dv.mean() - v_pin) < 1.5


# ---- preprocessing --------------------------------------------------------------------------


def test_laplacian_variance_matches_a_reference():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (40, 50, 3), dtype=np.uint8)
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float64)
    # OpenCV's default border is BORDER_REFLECT_101 ('mirror' in scipy)
    lap = ndimage.convolve(grey, np.array([[0, 1, 0], [1, -4, 1], [0, 1, 0]], float), mode="mirror")
    assert tum.laplacian_variance(rgb) == pytest.approx(lap.var(), rel=1e-9)


def test_blur_filter_keeps_a_sharp_frame_and_drops_it_blurred(rpy, tmp_path):
    seq = tum.load_sequence(rpy)
    pre = tum.preprocess(seq, every=1, blur=0, erode=0)
    var = pre.report["blur"]["variance"]
    sharp = max(range(len(pre.frames)), key=lambda i: var[f"{pre.frames[i].stamp:.6f}"])
    assert var[f"{pre.frames[sharp].stamp:.6f}"] >= 100
    # a two-frame sequence: the sharp frame, then the same frame blurred by a Gaussian
    dst, _ = _copy(rpy, tmp_path / "seq", n=0)
    f = pre.frames[sharp]
    blurred = cv2.GaussianBlur(pre.rgb[sharp], (0, 0), 2.0)
    stamps = [f.stamp, f.stamp + 0.033]
    from PIL import Image
    shutil.copy(f.rgb, dst / "rgb" / "a.png")
    Image.fromarray(blurred).save(dst / "rgb" / "b.png")
    shutil.copy(f.depth, dst / "depth" / "a.png")
    shutil.copy(f.depth, dst / "depth" / "b.png")
    (dst / "rgb.txt").write_text(f"{stamps[0]:.6f} rgb/a.png\n{stamps[1]:.6f} rgb/b.png\n")
    (dst / "depth.txt").write_text(f"{stamps[0]:.6f} depth/a.png\n{stamps[1]:.6f} depth/b.png\n")
    two = tum.load_sequence(dst, camera="fr1")
    out = tum.preprocess(two, every=1, blur=100, erode=0)
    assert [g.stamp for g in out.frames] == [pytest.approx(stamps[0])]
    assert out.report["blur"]["dropped"] == [pytest.approx(stamps[1])]
    assert out.report["blur"]["variance"][f"{stamps[1]:.6f}"] < 100


def test_every_kth_frame_and_its_report(seq):
    pre = tum.preprocess(seq, every=10, blur=0, erode=0)
    assert [f.stamp for f in pre.frames] == [seq.frames[i].stamp for i in (0, 10, 20)]
    assert len(pre.report["every"]["dropped"]) == 27
    with pytest.raises(tum.TumError, match="every"):
        tum.preprocess(seq, every=0)
    with pytest.raises(tum.TumError, match="blur"):
        tum.preprocess(seq, blur=-1)


def test_erosion_shrinks_the_valid_mask_by_the_radius_at_a_depth_edge():
    depth = np.zeros((100, 120), np.float32)
    depth[:, :70] = 1.5  # valid left of column 70, a depth edge there
    out = tum.erode_depth(depth, 20)
    valid_cols = np.flatnonzero((out > 0).all(axis=0))
    assert valid_cols.max() == 69 - 20 and valid_cols.min() == 0  # 20 px at the edge, none at the image border
    assert ((out > 0) == (np.arange(120) < 50)[None]).all()
    np.testing.assert_array_equal(out[out > 0], 1.5)
    # a one-pixel hole grows to a disk of radius 20
    d = np.ones((81, 81), np.float32)
    d[40, 40] = 0
    hole = tum.erode_depth(d, 20) == 0
    yy, xx = np.mgrid[:81, :81]
    r = np.hypot(yy - 40, xx - 40)
    assert hole[r <= 19.5].all() and not hole[r >= 21].any()
    with pytest.raises(tum.TumError, match="radius"):
        tum.erode_depth(d, -1)


def test_erosion_on_a_real_frame_only_removes_depth(seq):
    d = tum.read_depth(seq.frames[0].depth)
    e = tum.erode_depth(d, 20)
    assert ((e > 0) <= (d > 0)).all() and (e > 0).sum() < (d > 0).sum()
    np.testing.assert_array_equal(e[e > 0], d[e > 0])


# ---- bad input --------------------------------------------------------------------------------


def test_missing_image_names_the_file(rpy, tmp_path):
    dst, rows = _copy(rpy, tmp_path / "seq")
    (dst / rows[1][1]).unlink()
    s = tum.load_sequence(dst, camera="fr1")
    with pytest.raises(tum.TumError, match=rows[1][1].split("/")[1] + ": no such image file"):
        tum.preprocess(s, every=1, blur=0)


@pytest.mark.parametrize("damage", ["garbage", "truncated"])
def test_corrupt_png_names_the_file(rpy, tmp_path, damage, caplog):
    dst, rows = _copy(rpy, tmp_path / "seq")
    target = dst / rows[2][3]
    data = target.read_bytes()
    target.write_bytes(b"not a png at all" if damage == "garbage" else data[: len(data) // 2])
    s = tum.load_sequence(dst, camera="fr1")
    with pytest.raises(tum.TumError, match=target.name):
        tum.preprocess(s, every=1, blur=0)
    with caplog.at_level(logging.WARNING):
        pre = tum.preprocess(s, every=1, blur=0, skip_bad=True)
    assert [f.stamp for f in pre.frames] == [float(rows[0][0]), float(rows[1][0])]
    assert pre.report["unreadable"][0]["stamp"] == float(rows[2][0])
    assert target.name in caplog.text


def test_malformed_line_names_file_and_line(rpy, tmp_path, caplog):
    dst, rows = _copy(rpy, tmp_path / "seq")
    text = (dst / "rgb.txt").read_text().splitlines()
    text.insert(2, "12x.5 rgb/nothing.png")
    (dst / "rgb.txt").write_text("\n".join(text) + "\n")
    with pytest.raises(tum.TumError, match=r"rgb.txt:3: malformed line"):
        tum.load_sequence(dst, camera="fr1")
    with caplog.at_level(logging.WARNING):
        s = tum.load_sequence(dst, camera="fr1", skip_bad=True)
    assert len(s) == 3 and s.report["group"]["bad_lines"][0]["line"] == 3
    assert "rgb.txt:3" in caplog.text
    del text[2]
    (dst / "rgb.txt").write_text("\n".join(text) + "\n")
    (dst / "groundtruth.txt").write_text("1.0 2.0 3.0\n")
    with pytest.raises(tum.TumError, match=r"groundtruth.txt:1: .*expected a timestamp and 7"):
        tum.load_sequence(dst, camera="fr1")


def test_wrong_image_kinds_are_refused(tmp_path, seq):
    from PIL import Image

    Image.fromarray(np.zeros((480, 640), np.uint8)).save(tmp_path / "grey.png")
    with pytest.raises(tum.TumError, match="grey.png: expected an 8-bit RGB"):
        tum.read_rgb(tmp_path / "grey.png")
    with pytest.raises(tum.TumError, match="grey.png: expected a 16-bit depth"):
        tum.read_depth(tmp_path / "grey.png")
    Image.fromarray(np.zeros((240, 320), np.uint16)).save(tmp_path / "small.png")
    with pytest.raises(tum.TumError, match="small.png: 320x240 pixels"):
        tum.read_depth(tmp_path / "small.png", seq.camera)


def test_missing_folder_and_lists(tmp_path):
    with pytest.raises(tum.TumError, match="no such sequence folder"):
        tum.load_sequence(tmp_path / "nope")
    (tmp_path / "fr1_x").mkdir()
    with pytest.raises(tum.TumError, match="rgb.txt: no such file"):
        tum.load_sequence(tmp_path / "fr1_x")


# ---- gravity and the ground plane -------------------------------------------------------------


def test_mocap_z_is_up_the_desk_plane_is_level(seq):
    f = seq.frames[0]
    d = tum.read_depth(f.depth)
    pts = tum.backproject(d, seq.camera, stride=4) @ f.pose[:3, :3].T + f.pose[:3, 3]
    normal, offset, frac = tum.dominant_plane(pts)
    assert np.degrees(np.arccos(abs(normal[2]))) < 5.0  # measured 3.2
    assert 0.5 < offset < 0.9 and frac > 0.2  # a desk top, not the floor


def test_dominant_plane_of_a_synthetic_plane():
    rng = np.random.default_rng(1)
    xy = rng.uniform(-1, 1, (500, 2))
    plane = np.c_[xy, 0.3 + 0.1 * xy[:, 0]]  # z = 0.3 + 0.1 x
    pts = np.r_[plane + rng.normal(0, 0.001, plane.shape), rng.uniform(-1, 1, (200, 3))]
    n, off, frac = tum.dominant_plane(pts)
    expected = np.array([-0.1, 0.0, 1.0]) / np.linalg.norm([-0.1, 0.0, 1.0])
    np.testing.assert_allclose(n, expected, atol=5e-3)
    assert off == pytest.approx(0.3 / np.linalg.norm([-0.1, 0, 1]), abs=2e-3) and frac > 0.7


def test_ground_poses_of_a_level_camera():
    # a camera at (1, 2, 1.5) in the mocap frame, looking along mocap +x, level (image y = -z)
    R = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # columns: x_cam, y_cam, z_cam
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [1.0, 2.0, 1.5]
    H = tum.to_habitat_world(T)
    np.testing.assert_allclose(H[:3, 3], [1.0, 1.5, -2.0])  # height 1.5 on y
    g = tum.ground_poses(T)
    # facing mocap +x = habitat +x: yaw -90 degrees (yaw 0 faces -z, positive turns left)
    np.testing.assert_allclose(g, [1.0, -2.0, -np.pi / 2], atol=1e-12)


def test_associations_txt_is_held_to_the_grouping_rule(rpy, tmp_path, caplog):
    dst, rows = _copy(rpy, tmp_path / "seq", n=4)
    bad = [list(r) for r in rows]
    bad[1][2] = f"{float(rows[1][0]) + 0.9:.6f}"  # 0.9 s apart
    # the depth of frame 2 a second time, for an rgb stamp 5 ms after it
    bad[3] = [f"{float(rows[2][2]) + 0.005:.6f}", rows[3][1], rows[2][2], rows[2][3]]
    (dst / "associations.txt").write_text("".join(" ".join(r) + "\n" for r in bad))
    with caplog.at_level(logging.WARNING):
        s = tum.load_sequence(dst, camera="fr1")
    assert [f.stamp for f in s.frames] == [float(rows[0][0]), float(rows[2][0])]
    reasons = [r["reason"] for r in s.report["group"]["associations_rejected"]]
    assert "apart" in reasons[0] and "already paired" in reasons[1]
    assert "pair dropped" in caplog.text


def test_groundtruth_values_are_checked_per_line(rpy, tmp_path, caplog):
    dst, rows = _copy(rpy, tmp_path / "seq")
    lines = (dst / "groundtruth.txt").read_text().splitlines()
    lines[5] = lines[5].rsplit(" ", 1)[0] + " nan"  # the 6th line (a data line after 3 comments)
    lines[7] = " ".join(lines[7].split()[:4] + ["0.5", "0.5", "0.5", "0.9"])  # not a unit quaternion
    (dst / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(tum.TumError, match=r"groundtruth.txt:6: malformed line .*not finite"):
        tum.load_sequence(dst, camera="fr1")
    with caplog.at_level(logging.WARNING):
        s = tum.load_sequence(dst, camera="fr1", skip_bad=True)
    assert [b["line"] for b in s.report["group"]["bad_lines"]] == [6, 8]
    assert "unit length" in caplog.text and len(s) == 3


def test_every_counts_frames_of_the_original_sequence(rpy, tmp_path):
    dst, rows = _copy(rpy, tmp_path / "seq", n=6)
    (dst / "depth.txt").write_text("".join(f"{r[2]} {r[3]}\n" for i, r in enumerate(rows) if i != 1))
    s = tum.load_sequence(dst, camera="fr1")
    assert len(s) == 5 and s.report["group"]["rgb_without_depth"] == [float(rows[1][0])]
    pre = tum.preprocess(s, every=2, blur=0, erode=0)
    assert [f.stamp for f in pre.frames] == [float(rows[i][0]) for i in (0, 2, 4)]

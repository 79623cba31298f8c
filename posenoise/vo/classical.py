"""Baselines for the learned VO: dead reckoning of the commanded actions, and Open3D's RGB-D odometry.

Dead reckoning (:func:`commanded_trajectory`): integrate the nominal motion of each action
(``move_forward`` = ``(0, -step, 0)``, a turn ``(0, 0, +-angle)``) from the first pose; it knows
nothing of collisions or actuation noise.

RGB-D odometry (:func:`rgbd_odometry_deltas`): ``open3d.pipelines.odometry.compute_rgbd_odometry``
between consecutive frames (hybrid photometric + geometric Jacobian by default, Steinbrucker /
Park et al.), initialised with the commanded motion. Open3D returns ``T`` with
``p_target = T p_source`` in OpenCV camera axes (x right, y down, z forward); with source = frame
t and target = frame t+1 that is ``T_tp1_t``. The motion of the camera is ``T_t_tp1 = T^-1``,
changed to Habitat's camera axes (x right, y up, z back) by ``C = diag(1, -1, -1)``:
``C T^-1 C``, then projected to SE(2) (:func:`posenoise.geometry.se3_to_se2`). The camera sits on
the agent's vertical axis, so its planar motion is the agent's. Open3D's intrinsics put pixel
centres at integers, ours at ``u + 0.5``: ``cx_o3d = W / 2 - 0.5``. A pair where Open3D reports
failure, or whose result moves more than ``max_step_m`` (1 m) or turns more than ``max_step_rad``
(90 deg) in one step (a wrong convergence that Open3D reports as a success: seen on tours driven
with actuation noise), gets the commanded motion (counted in :attr:`OdometryResult.failures`).

Refinement of a learned VO (:func:`refine_deltas`): the same odometry started from a prior (the
learned VO's prediction) instead of the command, kept where it lies within a per-axis gate of the prior
and the prior elsewhere. A learned VO errs a few cm on every step; photometric odometry is exact to
a few mm on most steps and metres off on a few (a bare wall in view): each covers the other's failure.

Wide-baseline registration (:func:`fpfh_registration_se3`): where photometric odometry has no
overlap to work with, Open3D's global registration of the two depth frames' point clouds (FPFH
features, RANSAC on their matches, Rusu et al. 2009 / Zhou et al. 2016) refined by point-to-plane
ICP; it needs no initial guess.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from posenoise.datasets.agent import ActionSpec, get_spec
from posenoise.datasets.render import Camera
from posenoise.errors import PosenoiseError
from posenoise.geometry import CV_TO_HABITAT, se2_to_se3, se3_to_se2, wrap_angle
from posenoise.metrics import rotation_angle
from posenoise.noise.poses import commanded_deltas, commanded_trajectory

__all__ = ["OdometryError", "OdometryResult", "Registration", "commanded_trajectory", "commanded_deltas",
           "fpfh_registration_se3", "open3d_intrinsic", "refine_deltas", "rgbd_odometry_deltas", "rgbd_odometry_se3"]

# OpenCV camera axes (x right, y down, z forward) <-> Habitat's (x right, y up, z back); its own inverse



class OdometryError(PosenoiseError, ValueError):
    """Frames that do not fit the odometry: shapes, dtypes, or a camera of another size."""


@dataclass(frozen=True, eq=False)
class OdometryResult:
    """``deltas (T, 3)`` per pair (frame t+1 in frame t), ``success (T,)`` bool, ``failures`` count."""

    deltas: np.ndarray
    success: np.ndarray

    @property
    def failures(self) -> int:
        return int((~self.success).sum())


def open3d_intrinsic(camera: Camera):
    """Open3D's ``PinholeCameraIntrinsic`` of a posenoise camera (pixel centres at integers)."""
    import open3d as o3d

    return o3d.camera.PinholeCameraIntrinsic(camera.width, camera.height, camera.fx, camera.fy,
                                             camera.width / 2.0 - 0.5, camera.height / 2.0 - 0.5)


def _odometry_setup(jacobian: str, max_depth_m: float, max_depth_diff_m: float):
    """Open3D's ``(OdometryOption, Jacobian term)`` for both odometry functions."""
    import open3d as o3d

    option = o3d.pipelines.odometry.OdometryOption()
    option.depth_max = float(max_depth_m)
    option.depth_diff_max = float(max_depth_diff_m)
    term = (o3d.pipelines.odometry.RGBDOdometryJacobianFromHybridTerm() if jacobian == "hybrid"
            else o3d.pipelines.odometry.RGBDOdometryJacobianFromColorTerm())
    return option, term


def _rgbd_image(rgb: np.ndarray, depth: np.ndarray, max_depth_m: float):
    """One frame as Open3D's ``RGBDImage`` (depth in metres, NaN = invalid, intensity from RGB)."""
    import open3d as o3d

    d = np.ascontiguousarray(np.nan_to_num(depth.astype(np.float32), nan=0.0))
    return o3d.geometry.RGBDImage.create_from_color_and_depth(
        o3d.geometry.Image(np.ascontiguousarray(rgb)), o3d.geometry.Image(d), depth_scale=1.0,
        depth_trunc=float(max_depth_m), convert_rgb_to_intensity=True)


def _check_frames(rgb: np.ndarray, depth: np.ndarray, n: int, camera: Camera, jacobian: str) -> None:
    if rgb.dtype != np.uint8 or rgb.shape != (n + 1, camera.height, camera.width, 3):
        raise OdometryError(f"rgb must be ({n + 1}, {camera.height}, {camera.width}, 3) uint8 for {n} steps. "
                            f"Got {rgb.dtype} {rgb.shape}")
    if depth.shape != rgb.shape[:3]:
        raise OdometryError(f"depth must be {rgb.shape[:3]} metres. Got {depth.shape}")
    if jacobian not in ("hybrid", "color"):
        raise OdometryError(f"jacobian must be 'hybrid' or 'color'. Got {jacobian!r}")


def _planar_odometry(rgb: np.ndarray, depth: np.ndarray, init: np.ndarray, camera: Camera, *, max_depth_m: float,
                     jacobian: str, max_depth_diff_m: float) -> np.ndarray:
    """``(T, 3)`` SE(2) deltas of Open3D's odometry between consecutive frames, each started from
    ``init[t]`` (a planar delta); NaN where Open3D reports failure or a non-finite result."""
    import open3d as o3d

    intrinsic = open3d_intrinsic(camera)
    option, term = _odometry_setup(jacobian, max_depth_m, max_depth_diff_m)
    n = init.shape[0]
    out = np.full((n, 3), np.nan)
    prev = _rgbd_image(rgb[0], depth[0], max_depth_m) if n else None
    for t in range(n):
        cur = _rgbd_image(rgb[t + 1], depth[t + 1], max_depth_m)
        # the initial guess as T_tp1_t in OpenCV axes
        guess = np.linalg.inv(CV_TO_HABITAT @ se2_to_se3(init[t]) @ CV_TO_HABITAT)
        success, T, _ = o3d.pipelines.odometry.compute_rgbd_odometry(prev, cur, intrinsic, guess, term, option)
        if success and np.all(np.isfinite(T)):
            out[t] = se3_to_se2(CV_TO_HABITAT @ np.linalg.inv(np.asarray(T)) @ CV_TO_HABITAT)
        prev = cur
    return out


def rgbd_odometry_deltas(rgb: np.ndarray, depth: np.ndarray, actions: np.ndarray, camera: Camera,
                         spec: str | ActionSpec, *, max_depth_m: float = 10.0, jacobian: str = "hybrid",
                         max_depth_diff_m: float = 0.07, max_step_m: float = 1.0,
                         max_step_rad: float = np.pi / 2) -> OdometryResult:
    """Open3D RGB-D odometry between consecutive frames, as SE(2) deltas (see the module docstring).

    Args:
        rgb: ``(T + 1, H, W, 3)`` uint8 frames.
        depth: ``(T + 1, H, W)`` float32 depth, metres (0 = invalid).
        actions: ``(T,)`` action ids (the commanded motion is the initial guess and the fallback).
        camera: the camera the frames were rendered with.
        spec: the action spec of ``actions``.
        max_depth_m: depth beyond this is ignored.
        jacobian: ``"hybrid"`` (photometric + geometric) or ``"color"`` (photometric only).
        max_depth_diff_m: Open3D's ``OdometryOption.depth_diff_max``.
        max_step_m, max_step_rad: a result that moves farther or turns more than this in one step
            is a wrong convergence (Open3D still reports success): it counts as a failure.
    """
    rgb = np.asarray(rgb)
    depth = np.asarray(depth)
    acts = np.asarray(actions).reshape(-1)
    _check_frames(rgb, depth, acts.shape[0], camera, jacobian)
    commanded = commanded_deltas(acts, get_spec(spec))
    found = _planar_odometry(rgb, depth, commanded, camera, max_depth_m=max_depth_m, jacobian=jacobian,
                             max_depth_diff_m=max_depth_diff_m)
    with np.errstate(invalid="ignore"):  # NaN rows (failures) compare False
        ok = (np.hypot(found[:, 0], found[:, 1]) <= max_step_m) & (np.abs(found[:, 2]) <= max_step_rad)
    return OdometryResult(np.where(ok[:, None], found, commanded), ok)


def refine_deltas(rgb: np.ndarray, depth: np.ndarray, prior: np.ndarray, camera: Camera, gate: np.ndarray, *,
                  max_depth_m: float = 10.0, jacobian: str = "hybrid",
                  max_depth_diff_m: float = 0.07) -> OdometryResult:
    """Open3D RGB-D odometry started from ``prior`` deltas (a learned VO's), kept where it agrees with them.

    Each step's odometry starts from ``prior[t]`` instead of the command; its result is kept when it
    is within ``gate[t]`` of the prior on every axis (``|dx|``, ``|dz|`` in metres, ``|dyaw|`` in
    radians), else the step keeps ``prior[t]`` (``success[t] = False``). The prior makes the start
    close to the truth, so photometric odometry converges in the right basin more often; the gate
    drops the results that moved far from it, a wrong convergence (a bare wall in view).

    Args:
        rgb, depth: ``(T + 1, H, W, 3)`` uint8 and ``(T + 1, H, W)`` metres, rendered with ``camera``.
        prior: ``(T, 3)`` deltas, frame t+1 in frame t.
        gate: ``(T, 3)`` (or ``(3,)``) positive per-axis tolerances around the prior.
    """
    rgb = np.asarray(rgb)
    depth = np.asarray(depth)
    prior = np.asarray(prior, dtype=np.float64)
    if prior.ndim != 2 or prior.shape[1] != 3 or not np.all(np.isfinite(prior)):
        raise OdometryError(f"the prior must be finite (T, 3) deltas. Got shape {prior.shape}")
    gate = np.broadcast_to(np.asarray(gate, dtype=np.float64), prior.shape) if np.ndim(gate) else None
    if gate is None or not np.all(gate > 0):
        raise OdometryError("the refinement's gate must hold positive tolerances (dx, dz, dyaw) per step")
    _check_frames(rgb, depth, prior.shape[0], camera, jacobian)
    found = _planar_odometry(rgb, depth, prior, camera, max_depth_m=max_depth_m, jacobian=jacobian,
                             max_depth_diff_m=max_depth_diff_m)
    dev = np.abs(found - prior)
    dev[:, 2] = np.abs(wrap_angle(found[:, 2] - prior[:, 2]))
    with np.errstate(invalid="ignore"):
        ok = np.all(dev <= gate, axis=1)
    return OdometryResult(np.where(ok[:, None], found, prior), ok)


def rgbd_odometry_se3(rgb: np.ndarray, depth: np.ndarray, intrinsics: tuple[float, float, float, float], *,
                      jacobian: str = "color", max_depth_m: float = 4.0, max_depth_diff_m: float = 0.07,
                      iterations: tuple[int, int, int] = (20, 10, 5), max_step_m: float = 0.5,
                      max_step_deg: float = 30.0) -> tuple[np.ndarray, np.ndarray]:
    """Open3D RGB-D odometry between consecutive real frames, 6-DoF, initialised with no motion.

    Args:
        rgb: ``(N, H, W, 3)`` uint8; depth: ``(N, H, W)`` float metres (0 = invalid).
        intrinsics: ``(fx, fy, cx, cy)``, OpenCV's convention (pixel centres at integers, as Open3D).
        jacobian: ``"color"`` (photometric, Steinbrucker et al.; the default: on TUM fr1_rpy it
            chains to 0.55 deg per-frame rotation error where ``"hybrid"`` gives 0.75, the raw
            Kinect depth being noisy at edges) or ``"hybrid"`` (photometric + geometric).
        max_step_m, max_step_deg: a result that moves or turns more than this between two frames
            is a wrong convergence (Open3D still reports success; seen with frames 3-10 apart,
            off by 60-120 degrees): it counts as a failure.

    Returns:
        ``(T (N - 1, 4, 4), success (N - 1,))``: ``T[t] = T_t_tp1``, the pose of camera t+1 in
        camera t (OpenCV axes): the inverse of Open3D's result (which maps points of frame t into
        frame t+1). A failed pair gets the identity (no motion) and ``success = False``.
    """
    import open3d as o3d

    rgb = np.asarray(rgb)
    depth = np.asarray(depth)
    if rgb.ndim != 4 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
        raise OdometryError(f"rgb must be (N, H, W, 3) uint8. Got {rgb.dtype} {rgb.shape}")
    if depth.shape != rgb.shape[:3]:
        raise OdometryError(f"depth must be {rgb.shape[:3]} metres. Got {depth.shape}")
    if jacobian not in ("hybrid", "color"):
        raise OdometryError(f"jacobian must be 'hybrid' or 'color'. Got {jacobian!r}")
    n, h, w = depth.shape
    fx, fy, cx, cy = (float(x) for x in intrinsics)
    intrinsic = o3d.camera.PinholeCameraIntrinsic(w, h, fx, fy, cx, cy)
    option, term = _odometry_setup(jacobian, max_depth_m, max_depth_diff_m)
    option.iteration_number_per_pyramid_level = o3d.utility.IntVector([int(i) for i in iterations])

    def rgbd(i: int):
        return _rgbd_image(rgb[i], depth[i], max_depth_m)

    out = np.repeat(np.eye(4)[None], max(n - 1, 0), axis=0)
    ok = np.zeros(max(n - 1, 0), dtype=bool)
    prev = rgbd(0) if n else None
    for t in range(n - 1):
        cur = rgbd(t + 1)
        success, T, _ = o3d.pipelines.odometry.compute_rgbd_odometry(prev, cur, intrinsic, np.eye(4), term, option)
        if success and np.all(np.isfinite(T)):
            M = np.linalg.inv(np.asarray(T))
            angle = np.degrees(rotation_angle(M[:3, :3]))
            if np.linalg.norm(M[:3, 3]) <= max_step_m and angle <= max_step_deg:  # else a wrong convergence
                out[t], ok[t] = M, True
        prev = cur
    return out, ok



@dataclass(frozen=True, eq=False)
class Registration:
    """One :func:`fpfh_registration_se3` result: ``motion`` (4x4, the pose of the second camera in
    the first's, OpenCV axes), ``fitness`` (ICP's fraction of the second cloud's points with a
    match in the first) and ``inlier_rmse`` (m), and ``accepted`` (passed the gate and the fitness
    floor)."""

    motion: np.ndarray
    fitness: float
    inlier_rmse: float
    accepted: bool


def _fpfh_cloud(depth: np.ndarray, intrinsics: tuple[float, float, float, float], voxel_m: float,
                max_depth_m: float):
    """A depth frame's points (OpenCV camera axes), voxel-downsampled, with normals turned towards the
    camera (the side the sensor saw; unoriented normals make FPFH confuse a surface with its flip) and
    FPFH features."""
    import open3d as o3d

    d = np.nan_to_num(np.asarray(depth, dtype=np.float64), nan=0.0)
    fx, fy, cx, cy = intrinsics
    v, u = np.nonzero((d > 0) & (d <= max_depth_m))
    z = d[v, u]
    pts = np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], axis=1)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)).voxel_down_sample(voxel_m)
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel_m, max_nn=30))
    cloud.orient_normals_towards_camera_location(np.zeros(3))
    feature = o3d.pipelines.registration.compute_fpfh_feature(
        cloud, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel_m, max_nn=100))
    return cloud, feature


def fpfh_registration_se3(depth_a: np.ndarray, depth_b: np.ndarray, intrinsics: tuple[float, float, float, float], *,
                          voxel_m: float = 0.03, seed: int = 0, max_depth_m: float = 4.0, min_fitness: float = 0.25,
                          max_step_m: float = 0.5, max_step_deg: float = 30.0,
                          ransac_iterations: int = 100_000) -> Registration:
    """The motion from frame a to frame b by global registration of their depth (module docstring).

    Both frames are back-projected (``intrinsics`` ``(fx, fy, cx, cy)``, OpenCV's convention, depth
    in metres, 0 / NaN invalid, beyond ``max_depth_m`` ignored) and downsampled to ``voxel_m``
    voxels; FPFH features (radius 5 voxels, normals towards the camera) are matched mutually and
    RANSAC fits a rigid motion to three matches at a time (correspondences within 1.5 voxels;
    edge-length, distance and 30-degree normal checks); point-to-plane ICP (1 voxel) refines it. It is ``accepted`` when it moves at most
    ``max_step_m`` and turns at most ``max_step_deg`` (the gate of :func:`rgbd_odometry_se3`) and
    ICP's fitness is at least ``min_fitness``; otherwise the caller should not use it.

    RANSAC draws from Open3D's one process-wide generator, the only one its API offers: it is
    reseeded with ``seed`` right before each call. Open3D's RANSAC is still not bit-reproducible
    (its threads share the generator; isl-org/Open3D#6169, #7475): repeated calls agree to rounding
    on the shipped frames, but a pair with an ambiguous best match may not.
    """
    import open3d as o3d

    if not (np.isfinite(voxel_m) and voxel_m > 0):
        raise OdometryError(f"the registration's voxel size must be a positive length in metres. Got {voxel_m!r}")
    if np.shape(depth_a) != np.shape(depth_b) or np.ndim(depth_a) != 2:
        raise OdometryError(f"depth_a and depth_b must be two (H, W) depth images of one size. "
                            f"Got {np.shape(depth_a)} and {np.shape(depth_b)}")
    reg = o3d.pipelines.registration
    intr = tuple(float(x) for x in intrinsics)
    target, f_target = _fpfh_cloud(depth_a, intr, voxel_m, max_depth_m)
    source, f_source = _fpfh_cloud(depth_b, intr, voxel_m, max_depth_m)
    if len(source.points) < 3 or len(target.points) < 3:
        return Registration(np.eye(4), 0.0, float("inf"), False)
    o3d.utility.random.seed(int(seed))
    coarse = reg.registration_ransac_based_on_feature_matching(
        source, target, f_source, f_target, True, 1.5 * voxel_m, reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(1.5 * voxel_m),
         reg.CorrespondenceCheckerBasedOnNormal(np.radians(30.0))],
        reg.RANSACConvergenceCriteria(int(ransac_iterations), 0.999))
    fine = reg.registration_icp(source, target, voxel_m, coarse.transformation,
                                reg.TransformationEstimationPointToPlane(), reg.ICPConvergenceCriteria(max_iteration=50))
    # source = frame b's points, target = frame a's: the result maps b's points into a, i.e. T_a_b
    M = np.asarray(fine.transformation, dtype=np.float64)
    ok = bool(np.all(np.isfinite(M)) and np.linalg.norm(M[:3, 3]) <= max_step_m
              and np.degrees(rotation_angle(M[:3, :3])) <= max_step_deg and fine.fitness >= min_fitness)
    return Registration(M, float(fine.fitness), float(fine.inlier_rmse), ok)

"""Real TUM RGB-D sequences (Sturm et al., IROS 2012) and the EMQA Sim2Real preprocessing.

A sequence folder holds ``rgb.txt``, ``depth.txt`` and ``groundtruth.txt`` (and often
``associations.txt``), lists of ``timestamp data...`` lines, ``#`` for comments, as TUM's tools
read them (``associate.py``: commas and tabs count as spaces).

- **Association** (:func:`associate`): TUM's rule. Every pair of stamps ``(a, b)`` with
  ``|a - (b + offset)| < max_difference`` (0.02 s) is a candidate; candidates are taken smallest
  difference first (ties by ``a``, then ``b``), each stamp at most once; the matches are returned
  sorted by ``a``. RGB is matched with depth (or ``associations.txt`` is read when present; its
  pairs must still be closer than ``max_difference`` and use each depth frame once, else they are
  dropped with a warning and reported), then each pair's RGB stamp with the 100 Hz motion capture,
  by the same rule.
- **Depth**: 16-bit PNG / 5000 = metres; 0 = no measurement.
- **Cameras** (:data:`TUM_CAMERAS`): the published ROS-default calibrations of freiburg1/2/3 (the
  colour camera, 640x480); fr1 and fr2 have Brown-Conrady distortion ``(k1, k2, p1, p2, k3)``,
  removed on request by :func:`undistort_frame` (RGB bilinear, depth nearest, same ``K``).
  Intrinsics follow OpenCV's convention: pixel ``(u, v)``'s centre is at ``(u, v)``.
- **Poses**: ``groundtruth.txt`` is ``T_mocap_camera`` of the colour camera's optical frame (x
  right, y down, z forward). The motion-capture frame is gravity-aligned, z up, the floor near
  z = 0: that is the up axis used here (:data:`MOCAP_UP`), not one estimated from the images.
  :func:`dominant_plane` checks it on the data: the largest plane of the back-projected depth of
  the first fr1_rpy frame (the desk top, 0.69 m above z = 0) has a normal 3.2 degrees from +z. :func:`to_habitat_world`
  turns mocap poses into posenoise's world (x, y up, z) with ``(x, y, z)_mocap -> (x, z, -y)``,
  and :func:`ground_poses` projects them to ``(x, z, yaw)`` on the ground plane.

Preprocessing (:func:`preprocess`; EMQA's section 5), in order:

1. ``every``: keep frames ``0, k, 2k, ...`` (10) of the original sequence (``rgb.txt``'s order),
   so a frame the grouping dropped does not shift the others.
2. ``blur``: drop frames whose variance of the Laplacian (OpenCV's 3x3 aperture, float64) of the
   grey image is below the threshold (100; 0 keeps every frame).
3. The RGB / depth / pose grouping within 0.02 s happened when the sequence was loaded
   (:func:`load_sequence`); its drops are reported under ``"group"``.
4. ``erode``: the valid-depth mask is eroded with a disk of radius ``r`` px (``cv2.MORPH_ELLIPSE``
   of size ``2r + 1``); depth outside the eroded mask becomes 0. Image borders count as valid
   (only depth holes and depth edges shrink the mask).

Each step reports what it dropped (timestamps and, for the blur filter, the variances).

Bad input: a missing or unreadable image, a PNG of the wrong size or depth, a malformed list
line: :class:`TumError` naming the file (and line); with ``skip_bad=True`` a warning is logged and
the frame (or line) is skipped and listed in the report.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from posenoise.errors import PosenoiseError
from posenoise.geometry import Trajectory, quat_to_rotation, se3, se3_to_se2

logger = logging.getLogger(__name__)

__all__ = ["TumError", "TumCamera", "TUM_CAMERAS", "DEPTH_SCALE", "MOCAP_UP", "camera_for", "read_file_list",
           "associate", "TumFrame", "TumSequence", "load_sequence", "read_rgb", "read_depth", "load_frame",
           "undistort_frame", "laplacian_variance", "erode_depth", "preprocess", "Preprocessed",
           "to_habitat_world", "ground_poses", "dominant_plane", "backproject"]

DEPTH_SCALE = 5000.0  # depth PNG value per metre
MOCAP_UP = np.array([0.0, 0.0, 1.0])
# (x, y, z)_mocap -> (x, z, -y)_habitat: z up becomes y up (a rotation, det +1)
_MOCAP_TO_HABITAT = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


class TumError(PosenoiseError, ValueError):
    """A TUM sequence that cannot be read as its format defines it; the message names the file."""


@dataclass(frozen=True)
class TumCamera:
    """A TUM colour camera: pinhole ``(fx, fy, cx, cy)`` (OpenCV convention, pixel centres at
    integers) on ``width x height`` images, with distortion ``(k1, k2, p1, p2, k3)``."""

    name: str
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    width: int = 640
    height: int = 480

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def distorted(self) -> bool:
        return any(d != 0.0 for d in self.distortion)

    def undistorted(self) -> "TumCamera":
        """The same pinhole without distortion (what :func:`undistort_frame` produces)."""
        return TumCamera(self.name + "-undistorted", self.fx, self.fy, self.cx, self.cy, (0.0,) * 5,
                         self.width, self.height)


# TUM's published calibrations of the colour cameras (the ROS default for fr3, which is undistorted).
TUM_CAMERAS: dict[str, TumCamera] = {
    "fr1": TumCamera("fr1", 517.306408, 516.469215, 318.643040, 255.313989,
                     (0.262383, -0.953104, -0.005358, 0.002628, 1.163314)),
    "fr2": TumCamera("fr2", 520.908620, 521.007327, 325.141442, 249.701764,
                     (0.231222, -0.784899, -0.003257, -0.000105, 0.917205)),
    "fr3": TumCamera("fr3", 535.4, 539.2, 320.1, 247.6),
}


def camera_for(root: str | os.PathLike, name: str | None = None) -> TumCamera:
    """The camera named ``fr1|fr2|fr3`` (or ``freiburg1..3``), else the one the folder's name says."""
    if name is not None:
        key = str(name).lower().replace("freiburg", "fr")
        if key not in TUM_CAMERAS:
            raise TumError(f"unknown TUM camera {name!r}; expected one of {', '.join(TUM_CAMERAS)}")
        return TUM_CAMERAS[key]
    path = Path(root)
    text = (path.name or path.resolve().name).lower().replace("freiburg", "fr")
    found = [k for k in TUM_CAMERAS if k in text]
    if len(found) != 1:
        raise TumError(f"{root}: cannot tell the camera from the folder name (expected fr1/fr2/fr3 or "
                       f"freiburg1/2/3 in it); pass the camera (`camera` fr1|fr2|fr3)", param="tum")
    return TUM_CAMERAS[found[0]]


# --------------------------------------------------------------------------------------------
# List files and association
# --------------------------------------------------------------------------------------------


def read_file_list(path: str | os.PathLike, *, min_fields: int = 1, skip_bad: bool = False,
                   bad: list | None = None, validate=None) -> dict[float, list[str]]:
    """``{timestamp: [fields...]}`` of a TUM list file (comments ``#``, commas / tabs as spaces).

    Args:
        min_fields: fields each line must have after the timestamp.
        skip_bad: a malformed line (non-numeric or repeated timestamp, too few fields, or one that
            ``validate`` refuses) is logged and skipped instead of raising; it is appended to
            ``bad`` as ``{"file", "line", "error"}``.
        validate: ``fields -> None | str``, a further check of a line's fields (the error text).
    """
    p = Path(path)
    if not p.is_file():
        raise TumError(f"{p}: no such file")
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise TumError(f"{p}: cannot be read as text ({exc})") from None
    out: dict[float, list[str]] = {}
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.replace(",", " ").replace("\t", " ").strip()
        if not line or line.startswith("#"):
            continue
        fields = line.split()
        error = None
        try:
            stamp = float(fields[0])
            if not math.isfinite(stamp):
                raise ValueError
        except ValueError:
            error = f"the timestamp {fields[0]!r} is not a number"
        else:
            if len(fields) - 1 < min_fields:
                error = f"expected a timestamp and {min_fields} field(s), got {len(fields) - 1}"
            elif stamp in out:
                error = f"timestamp {fields[0]} appears twice"
            elif validate is not None:
                error = validate(fields[1:])
        if error is not None:
            msg = f"{p}:{lineno}: malformed line {raw.strip()!r}: {error}"
            if not skip_bad:
                raise TumError(msg)
            logger.warning("%s (skipped)", msg)
            if bad is not None:
                bad.append({"file": str(p), "line": lineno, "error": error})
            continue
        out[stamp] = fields[1:]
    return out


def associate(first: Iterable[float], second: Iterable[float], *, offset: float = 0.0,
              max_difference: float = 0.02) -> list[tuple[float, float]]:
    """TUM's association of two stamp sets (see the module docstring): ``[(a, b), ...]`` sorted by ``a``."""
    if not max_difference >= 0:
        raise TumError(f"max_difference must be >= 0 seconds. Got {max_difference}")
    a = np.sort(np.asarray(list(first), dtype=np.float64))
    b = np.sort(np.asarray(list(second), dtype=np.float64))
    if a.size == 0 or b.size == 0:
        return []
    shifted = b + offset
    lo = np.searchsorted(shifted, a - max_difference, side="left")
    hi = np.searchsorted(shifted, a + max_difference, side="right")
    ia = np.repeat(np.arange(a.size), hi - lo)
    ib = np.concatenate([np.arange(s, e) for s, e in zip(lo, hi)]) if ia.size else np.zeros(0, np.int64)
    diff = np.abs(a[ia] - shifted[ib])
    keep = diff < max_difference  # associate.py's strict comparison
    ia, ib, diff = ia[keep], ib[keep], diff[keep]
    order = np.lexsort((b[ib], a[ia], diff))
    used_a = np.zeros(a.size, bool)
    used_b = np.zeros(b.size, bool)
    matches = []
    for k in order.tolist():
        i, j = ia[k], ib[k]
        if not used_a[i] and not used_b[j]:
            used_a[i] = used_b[j] = True
            matches.append((float(a[i]), float(b[j])))
    matches.sort()
    return matches


# --------------------------------------------------------------------------------------------
# Sequences
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class TumFrame:
    """One grouped (RGB, depth, pose) tuple; ``pose`` is ``T_mocap_camera`` (4x4)."""

    stamp: float  # the RGB stamp
    index: int  # position in rgb.txt (time order): the original frame sequence that --every subsamples
    rgb: Path
    depth_stamp: float
    depth: Path
    pose_stamp: float
    pose: np.ndarray


@dataclass
class TumSequence:
    """The grouped frames of a sequence, its camera and full ground truth, and what grouping dropped."""

    root: Path
    camera: TumCamera
    frames: list[TumFrame]
    groundtruth: Trajectory
    report: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def stamps(self) -> np.ndarray:
        return np.array([f.stamp for f in self.frames])

    @property
    def poses(self) -> np.ndarray:
        return np.stack([f.pose for f in self.frames]) if self.frames else np.zeros((0, 4, 4))


def _pose_fields(fields: list[str]) -> str | None:
    try:
        vals = [float(x) for x in fields[:7]]
    except ValueError:
        return "a pose field is not a number (expected 'timestamp tx ty tz qx qy qz qw')"
    if not all(math.isfinite(v) for v in vals):
        return "a pose field is not finite"
    if abs(math.sqrt(sum(v * v for v in vals[3:7])) - 1.0) > 1e-2:
        return "the quaternion is not of unit length"
    return None


def _groundtruth(path: Path, *, skip_bad: bool, bad: list) -> Trajectory:
    rows = read_file_list(path, min_fields=7, skip_bad=skip_bad, bad=bad, validate=_pose_fields)
    if not rows:
        raise TumError(f"{path}: no poses")
    stamps = np.array(sorted(rows))
    vals = np.array([[float(x) for x in rows[s][:7]] for s in stamps])
    q = vals[:, 3:7]
    R = quat_to_rotation(q / np.linalg.norm(q, axis=1, keepdims=True), order="xyzw")
    return Trajectory(stamps, se3(R, vals[:, :3]))


def load_sequence(root: str | os.PathLike, *, camera: str | None = None, max_difference: float = 0.02,
                  offset: float = 0.0, use_associations: bool = True, skip_bad: bool = False) -> TumSequence:
    """Read a TUM sequence folder and group RGB, depth and pose (TUM's association, 0.02 s).

    ``associations.txt``, when present and ``use_associations``, gives the RGB-depth pairs (its
    lines are ``rgb_stamp rgb_file depth_stamp depth_file``); else ``rgb.txt`` and ``depth.txt``
    are associated. The pairs' RGB stamps are then associated with ``groundtruth.txt``.
    Images are not read here (:func:`load_frame`).
    """
    root = Path(root)
    if not root.is_dir():
        raise TumError(f"{root}: no such sequence folder")
    cam = camera_for(root, camera)
    bad: list = []
    assoc_path = root / "associations.txt"
    report: dict[str, Any] = {}
    rgb = read_file_list(root / "rgb.txt", skip_bad=skip_bad, bad=bad)
    depth = read_file_list(root / "depth.txt", skip_bad=skip_bad, bad=bad)
    rejected = []
    if use_associations and assoc_path.is_file():
        def check(fields: list[str]) -> str | None:
            try:
                b = float(fields[1])
            except ValueError:
                return f"the depth stamp {fields[1]!r} is not a number"
            return None if math.isfinite(b) else "the depth stamp is not finite"

        rows = read_file_list(assoc_path, min_fields=3, skip_bad=skip_bad, bad=bad, validate=check)
        pairs, used_depth = [], set()
        for a, f in sorted(rows.items()):
            b = float(f[1])
            # the file is trusted only as far as the grouping rule goes: 0.02 s, each depth frame once
            if not abs(a - (b + offset)) < max_difference:
                reason = f"rgb {a:.6f} and depth {b:.6f} are {abs(a - b - offset):.4f} s apart (>= {max_difference} s)"
            elif b in used_depth:
                reason = f"depth {b:.6f} is already paired with an earlier rgb frame"
            else:
                used_depth.add(b)
                pairs.append((a, f[0], b, f[2]))
                continue
            logger.warning("%s: %s: pair dropped", assoc_path, reason)
            rejected.append({"stamp": a, "reason": reason})
        source = "associations.txt"
    else:
        pairs = [(a, rgb[a][0], b, depth[b][0]) for a, b in
                 associate(rgb, depth, offset=offset, max_difference=max_difference)]
        source = "rgb.txt x depth.txt"
    gt = _groundtruth(root / "groundtruth.txt", skip_bad=skip_bad, bad=bad)
    gt_match = dict(associate([p[0] for p in pairs], gt.timestamps, max_difference=max_difference))
    gt_index = {float(s): i for i, s in enumerate(gt.timestamps)}
    rgb_index = {s: i for i, s in enumerate(sorted(set(rgb) | {p[0] for p in pairs}))}
    frames = []
    no_pose = []
    for a, rgb_file, b, depth_file in pairs:
        if a not in gt_match:
            no_pose.append(a)
            continue
        g = gt_match[a]
        frames.append(TumFrame(a, rgb_index[a], root / rgb_file, b, root / depth_file, g, gt.poses[gt_index[g]]))
    paired_rgb = {p[0] for p in pairs}
    paired_depth = {p[2] for p in pairs}
    report["group"] = {
        "pairs_from": source, "max_difference_s": max_difference, "rgb": len(rgb), "depth": len(depth),
        "rgb_without_depth": sorted(s for s in rgb if s not in paired_rgb) if source != "associations.txt" else [],
        "depth_without_rgb": sorted(s for s in depth if s not in paired_depth) if source != "associations.txt" else [],
        "associations_rejected": rejected, "without_pose": no_pose, "kept": len(frames), "bad_lines": bad,
    }
    logger.info("%s: %d frames grouped (RGB-depth from %s, %d without a pose within %.3f s)", root, len(frames),
                source, len(no_pose), max_difference)
    return TumSequence(root, cam, frames, gt, report)


# --------------------------------------------------------------------------------------------
# Images
# --------------------------------------------------------------------------------------------


def _open_png(path: Path):
    from PIL import Image, UnidentifiedImageError

    if not path.is_file():
        raise TumError(f"{path}: no such image file")
    try:
        img = Image.open(path)
        img.load()
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError, Image.DecompressionBombError) as exc:
        raise TumError(f"{path}: not a readable image (corrupt or truncated PNG: {exc})") from None
    return img


def read_rgb(path: str | os.PathLike, camera: TumCamera | None = None) -> np.ndarray:
    """``(H, W, 3)`` uint8 RGB of a colour PNG (grey or RGBA images are refused)."""
    p = Path(path)
    img = _open_png(p)
    if img.mode != "RGB":
        raise TumError(f"{p}: expected an 8-bit RGB image. Got mode {img.mode}")
    a = np.asarray(img, dtype=np.uint8)
    if camera is not None and a.shape[:2] != (camera.height, camera.width):
        raise TumError(f"{p}: {a.shape[1]}x{a.shape[0]} pixels, the {camera.name} camera is {camera.width}x{camera.height}")
    return a


def read_depth(path: str | os.PathLike, camera: TumCamera | None = None) -> np.ndarray:
    """``(H, W)`` float32 depth in metres (16-bit PNG / 5000; 0 = no measurement)."""
    p = Path(path)
    img = _open_png(p)
    if img.mode not in ("I;16", "I;16B", "I;16L", "I"):
        raise TumError(f"{p}: expected a 16-bit depth PNG. Got mode {img.mode}")
    a = np.asarray(img)
    if a.dtype != np.uint16:
        if a.min() < 0 or a.max() > 65535:
            raise TumError(f"{p}: depth values outside 16 bits")
        a = a.astype(np.uint16)
    if camera is not None and a.shape != (camera.height, camera.width):
        raise TumError(f"{p}: {a.shape[1]}x{a.shape[0]} pixels, the {camera.name} camera is {camera.width}x{camera.height}")
    return (a.astype(np.float32) / np.float32(DEPTH_SCALE))


def load_frame(frame: TumFrame, camera: TumCamera) -> tuple[np.ndarray, np.ndarray]:
    """``(rgb (H, W, 3) uint8, depth (H, W) float32 metres)`` of a frame."""
    return read_rgb(frame.rgb, camera), read_depth(frame.depth, camera)


def undistort_frame(rgb: np.ndarray, depth: np.ndarray, camera: TumCamera) -> tuple[np.ndarray, np.ndarray]:
    """Remove the lens distortion: the same ``K`` without distortion (RGB bilinear, depth nearest)."""
    import cv2

    if not camera.distorted:
        return rgb.copy(), depth.copy()
    m1, m2 = cv2.initUndistortRectifyMap(camera.K, np.asarray(camera.distortion), None, camera.K,
                                         (camera.width, camera.height), cv2.CV_32FC1)
    return (cv2.remap(rgb, m1, m2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT),
            cv2.remap(depth, m1, m2, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT))


# --------------------------------------------------------------------------------------------
# Preprocessing
# --------------------------------------------------------------------------------------------


def laplacian_variance(rgb: np.ndarray) -> float:
    """Variance of the Laplacian (3x3 aperture, float64) of the grey image: the paper's blur score."""
    import cv2

    grey = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)
    return float(cv2.Laplacian(grey, cv2.CV_64F).var())


def erode_depth(depth: np.ndarray, radius_px: int) -> np.ndarray:
    """Depth with its valid mask (``d > 0``) eroded by a disk of ``radius_px`` (0: unchanged copy).

    Outside the image counts as valid, so only holes and edges of the measurement shrink.
    """
    import cv2

    if isinstance(radius_px, bool) or int(radius_px) != radius_px or radius_px < 0:
        raise TumError(f"the erosion radius must be a whole number of pixels >= 0. Got {radius_px!r}")
    r = int(radius_px)
    d = np.asarray(depth, dtype=np.float32)
    if r == 0:
        return d.copy()
    valid = (np.isfinite(d) & (d > 0)).astype(np.uint8)
    disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    eroded = cv2.erode(valid, disk, borderType=cv2.BORDER_CONSTANT, borderValue=1).astype(bool)
    return np.where(eroded, d, np.float32(0.0))


@dataclass
class Preprocessed:
    """The frames that survived preprocessing, their images (``rgb (N, H, W, 3)`` uint8, ``depth
    (N, H, W)`` float32 m, eroded) and ``T_mocap_camera`` poses, the camera the images are in, and
    the per-step report."""

    frames: list[TumFrame]
    rgb: np.ndarray
    depth: np.ndarray
    poses: np.ndarray
    camera: TumCamera
    report: dict[str, Any]

    @property
    def stamps(self) -> np.ndarray:
        return np.array([f.stamp for f in self.frames])


def preprocess(seq: TumSequence, *, every: int = 10, blur: float = 100.0, erode: int = 20, undistort: bool = False,
               skip_bad: bool = False, max_frames: int | None = None) -> Preprocessed:
    """The paper's preprocessing (module docstring), reading the images of the frames it keeps.

    Args:
        every: keep every k-th grouped frame (1 keeps all).
        blur: variance-of-Laplacian threshold; frames below it are dropped (0 keeps all).
        erode: radius of the depth erosion, pixels (0: none).
        undistort: remove the lens distortion before the blur score and the erosion.
        skip_bad: an unreadable image drops its frame with a warning instead of raising.
        max_frames: read at most this many frames after subsampling (None: all).
    """
    if isinstance(every, bool) or int(every) != every or every < 1:
        raise TumError(f"every must be a positive whole number of frames. Got {every!r}")
    if not (isinstance(blur, (int, float)) and math.isfinite(blur) and blur >= 0):
        raise TumError(f"the blur threshold must be a number >= 0. Got {blur!r}")
    cam = seq.camera
    report: dict[str, Any] = {"group": seq.report.get("group", {})}
    # every k-th frame of the original sequence (rgb.txt's order), before the grouping's drops
    sub = [f for f in seq.frames if f.index % int(every) == 0]
    if max_frames is not None:
        sub = sub[:int(max_frames)]
    kept_stamps = {f.stamp for f in sub}
    report["every"] = {"k": int(every), "kept": len(sub), "max_frames": max_frames,
                       "dropped": [f.stamp for f in seq.frames if f.stamp not in kept_stamps]}
    kept, rgbs, depths, variances, blurred, unreadable = [], [], [], {}, [], []
    for f in sub:
        try:
            rgb, depth = load_frame(f, cam)
        except TumError as exc:
            if not skip_bad:
                raise
            logger.warning("%s (frame %.6f skipped)", exc, f.stamp)
            unreadable.append({"stamp": f.stamp, "error": str(exc)})
            continue
        if undistort:
            rgb, depth = undistort_frame(rgb, depth, cam)
        var = laplacian_variance(rgb)
        variances[f"{f.stamp:.6f}"] = var
        if var < blur:
            blurred.append(f.stamp)
            continue
        kept.append(f)
        rgbs.append(rgb)
        depths.append(erode_depth(depth, erode))
    report["unreadable"] = unreadable
    report["blur"] = {"threshold": float(blur), "kept": len(kept), "dropped": blurred, "variance": variances}
    report["erode"] = {"radius_px": int(erode),
                       "valid_fraction_after": [round(float((d > 0).mean()), 4) for d in depths]}
    report["kept"] = len(kept)
    logger.info("preprocessing: %d grouped -> every %d: %d -> blur >= %g: %d frames (%d unreadable)", len(seq.frames),
                every, len(sub), blur, len(kept), len(unreadable))
    h, w = cam.height, cam.width
    return Preprocessed(kept, np.stack(rgbs) if rgbs else np.zeros((0, h, w, 3), np.uint8),
                        np.stack(depths) if depths else np.zeros((0, h, w), np.float32),
                        np.stack([f.pose for f in kept]) if kept else np.zeros((0, 4, 4)),
                        cam.undistorted() if undistort else cam, report)


# --------------------------------------------------------------------------------------------
# Gravity and the ground plane
# --------------------------------------------------------------------------------------------


def to_habitat_world(T_mocap_camera: np.ndarray) -> np.ndarray:
    """``(*, 4, 4)`` camera poses in posenoise's world (y up), the camera still in OpenCV axes."""
    T = np.asarray(T_mocap_camera, dtype=np.float64)
    out = T.copy()
    out[..., :3, :3] = _MOCAP_TO_HABITAT @ T[..., :3, :3]
    out[..., :3, 3] = T[..., :3, 3] @ _MOCAP_TO_HABITAT.T
    return out


def ground_poses(T_mocap_camera: np.ndarray) -> np.ndarray:
    """``(*, 3)`` ``(x, z, yaw)`` on the ground plane of the camera's optical-axis heading."""
    return se3_to_se2(to_habitat_world(T_mocap_camera), body_up="-y", body_forward="+z")


def backproject(depth: np.ndarray, camera: TumCamera, *, stride: int = 1) -> np.ndarray:
    """``(N, 3)`` camera-frame points (OpenCV axes) of the valid pixels, every ``stride``-th pixel."""
    d = np.asarray(depth, dtype=np.float64)[::stride, ::stride]
    v, u = np.nonzero(d > 0)
    z = d[v, u]
    u = u * stride
    v = v * stride
    return np.stack([(u - camera.cx) / camera.fx * z, (v - camera.cy) / camera.fy * z, z], axis=1)


def dominant_plane(points: np.ndarray, *, threshold_m: float = 0.01, iterations: int = 500,
                   seed: int = 0) -> tuple[np.ndarray, float, float]:
    """The largest plane of ``(N, 3)`` points by RANSAC, refined by least squares on its inliers.

    Returns ``(unit normal, offset, inlier fraction)`` with ``normal . p = offset``; the normal's
    sign is chosen so that its largest component is positive.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] < 3:
        raise TumError(f"need (N >= 3, 3) points for a plane. Got {pts.shape}")
    rng = np.random.default_rng(seed)
    best, best_count = None, -1
    for _ in range(iterations):
        a, b, c = pts[rng.choice(pts.shape[0], 3, replace=False)]
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n)
        if norm < 1e-9:
            continue
        n /= norm
        count = int((np.abs(pts @ n - n @ a) < threshold_m).sum())
        if count > best_count:
            best, best_count = (n, float(n @ a)), count
    if best is None:
        raise TumError("the points are collinear: no plane")
    n, off = best
    inl = pts[np.abs(pts @ n - off) < threshold_m]
    centre = inl.mean(axis=0)
    n = np.linalg.svd(inl - centre)[2][-1]
    if n[np.argmax(np.abs(n))] < 0:
        n = -n
    return n, float(n @ centre), float(inl.shape[0] / pts.shape[0])

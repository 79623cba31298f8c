"""The Open3D ray-cast camera: RGB, depth, semantic and instance images of a :class:`Scene`.

Convention (Habitat's, see :mod:`posenoise.geometry`):
    world: x right, y up, floor at y = 0. The camera frame is Habitat's too: x right, y up, the
    camera looks along its -z. An SE(2) agent pose ``(x, z, yaw)`` puts the camera at
    ``(x, camera_height_m, z)`` with the agent's heading and no pitch or roll
    (``T_world_camera = se2_to_se3(pose, height_m=camera_height_m)``).

    Pinhole with square pixels (SMNet, Cartillier et al. AAAI 2021): ``fx = fy = (W / 2) / tan(hfov / 2)``,
    ``cx = W / 2``, ``cy = H / 2``; pixel ``(u, v)`` (column, row; v grows downward) has its centre at
    ``(u + 0.5, v + 0.5)``, so a point at depth ``z`` seen at ``(u, v)`` has image-frame coordinates
    ``x = z (u + 0.5 - cx) / fx``, ``y = z (v + 0.5 - cy) / fy`` (Habitat camera frame:
    ``(x, -y, -z)``).

Images:
    depth is the z-depth (distance along the optical axis, not along the ray), metres, float32;
    0 where the ray hits nothing or hits beyond ``max_depth_m``. The semantic, instance and RGB
    images keep what the ray hits also beyond ``max_depth_m`` (as Habitat's sensors do); rays that
    hit nothing are black, semantic 0, instance 0.

Appearance: every material (:class:`~posenoise.datasets.scenes.Material`) is a procedural pattern
evaluated in WORLD coordinates (so it is stable across viewpoints) by planar projection along the
dominant axis of each triangle's normal; the texture's (column, row) is the hit point's ``(z, y)``
on walls facing x, ``(x, y)`` on walls facing z, ``(x, z)`` on floors and other near-horizontal
faces. Patterns (``scale_m`` = feature size):

    solid    the material's colour;
    checker  squares of side ``scale_m`` alternating ``color`` / ``color2``;
    stripes  vertical stripes of width ``scale_m`` (along the horizontal surface axis);
    noise    4-octave periodic value noise, base cell ``scale_m``, blending ``color`` -> ``color2``;
    grain    wood grain: rings every ``scale_m`` across the vertical surface axis, warped by noise.

Every material, solid included, also gets a fine multiplicative "detail" noise (features of 2.5-5 cm
and 25 cm, amplitude ``detail``) so that plain walls carry trackable texture for visual odometry.
Shading is Lambertian, per triangle: ambient + a key light from above + a weak fill light, on the
triangle's outward normal (scenes keep normals pointing into rooms).

Implementation (the speed target: >= 300 frames/s at 128x128 and >= 0.8x the bare
``cast_rays``): patterns are baked once into an RGBA texture atlas of ``T x T`` tiles (``T = 2 m x
texels_per_m``, periodic over 2 m), one tile per material; a frame is then one loop writing the
rays (rays are separable in u and v), ``cast_rays``, and one fused per-pixel loop (both compiled
with numba, :mod:`posenoise.datasets._render_kernels`) for depth, labels, the nearest texel of
the world hit point and its flat shade. Sampling is nearest texel (no filtering).
A :class:`Renderer` reuses its ray buffer between frames: use one per thread.
"""

from __future__ import annotations

import functools
import hashlib
import math
import time
import zlib
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from posenoise.datasets._render_kernels import shade, shade_many, write_rays, write_rays_many
from posenoise.datasets.frames import Frames
from posenoise.datasets.scenes import CAMERA_HEIGHT_M, Material, Scene, raycasting_scene, triangle_normals
from posenoise.errors import PosenoiseError
from posenoise.threads import cores, run_split

__all__ = [
    "RenderError",
    "Camera",
    "Observation",
    "Frames",
    "NoiseModel",
    "RENDER_BATCH_FRAMES",
    "MAX_BATCH_RAYS",
    "PATTERNS",
    "Renderer",
    "renderer_cache",
    "camera_pose",
    "material_texture",
    "sample_poses",
    "render_bench",
]

PATTERNS = ("solid", "checker", "stripes", "noise", "grain")

# Lighting (directions point towards the light; normalised below).
_AMBIENT = 0.38
_KEY_LIGHT = (0.35, 1.0, 0.55)
_KEY_WEIGHT = 0.52
_FILL_LIGHT = (-0.6, 0.25, -0.35)
_FILL_WEIGHT = 0.18
_SHADE_LEVELS = 32  # per-triangle shade is quantised to 1/32; _render_kernels.shade divides by 32 (>> 5)
_PERIOD_M = 2.0  # the texture atlas repeats every 2 m in world space
_DETAIL_FEATURE_M = 0.05

RENDER_BATCH_FRAMES = 16
"""Frames whose rays one ``cast_rays`` call takes in :meth:`Renderer.render_many` (``sim bench``
measures the choice: between two calls Open3D's thread pool may fall asleep, and a call that
wakes it is slower, so fewer, larger calls keep the cores busy)."""
MAX_BATCH_RAYS = 1 << 21
"""At most this many rays per batched call (2M rays: a 48 MiB ray buffer), so large frames batch fewer."""

NoiseModel = Callable[[np.ndarray, np.random.Generator], np.ndarray]
"""A sensor-noise model: ``(clean image, rng) -> noisy image`` of the same shape and dtype
(RGB: ``(H, W, 3) uint8``; depth: ``(H, W) float32`` metres, 0 = invalid)."""


class RenderError(PosenoiseError):
    """A camera, pose or renderer option that cannot be used."""


# --------------------------------------------------------------------------------------------
# Camera and observation records
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Camera:
    """A pinhole camera with square pixels.

    Attributes:
        width: image width W, pixels (positive int).
        height: image height H, pixels (positive int).
        hfov_deg: horizontal field of view, degrees, in (0, 180).

    ``fx = fy = (W / 2) / tan(hfov / 2)``, ``cx = W / 2``, ``cy = H / 2`` (pixels); pixel centres
    at ``(u + 0.5, v + 0.5)``. The vertical field of view follows from the aspect ratio.
    """

    width: int
    height: int
    hfov_deg: float = 90.0

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
                raise RenderError(f"camera {name} must be a positive integer number of pixels. Got {value!r}")
            object.__setattr__(self, name, int(value))
        try:
            hfov = float(self.hfov_deg)
        except (TypeError, ValueError):
            raise RenderError(f"camera hfov_deg must be a number of degrees. Got {self.hfov_deg!r}") from None
        if not (0.0 < hfov < 180.0):
            raise RenderError(f"camera hfov_deg must lie in (0, 180) degrees. Got {hfov}")
        object.__setattr__(self, "hfov_deg", hfov)

    @property
    def fx(self) -> float:
        """Focal length in pixels, ``(W / 2) / tan(hfov / 2)``."""
        return (self.width / 2.0) / math.tan(math.radians(self.hfov_deg) / 2.0)

    @property
    def fy(self) -> float:
        """Equal to :attr:`fx` (square pixels; SMNet's 67.5 degree VFOV is not used)."""
        return self.fx

    @property
    def cx(self) -> float:
        return self.width / 2.0

    @property
    def cy(self) -> float:
        return self.height / 2.0

    def intrinsics(self) -> np.ndarray:
        """The ``(3, 3)`` float64 matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` (pixels)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def ray_directions(self) -> np.ndarray:
        """Per-pixel ray directions in the Habitat camera frame: ``(H, W, 3)`` float32.

        Pixel ``(u, v)`` gets ``((u + 0.5 - cx) / fx, -(v + 0.5 - cy) / fy, -1)``: the z component
        is -1, so the ray parameter of a hit is its z-depth.
        """
        u = (np.arange(self.width, dtype=np.float64) + 0.5 - self.cx) / self.fx
        v = (np.arange(self.height, dtype=np.float64) + 0.5 - self.cy) / self.fy
        d = np.empty((self.height, self.width, 3), dtype=np.float32)
        d[..., 0] = u[None, :]
        d[..., 1] = -v[:, None]
        d[..., 2] = -1.0
        return d


@dataclass
class Observation:
    """One rendered frame.

    Attributes:
        rgb: ``(H, W, 3)`` uint8.
        depth: ``(H, W)`` float32 z-depth in metres; 0 = no hit or beyond the maximum depth.
        semantic: ``(H, W)`` uint8 category labels, 0 = void / structure, 1..12 = EMQA categories.
        instance: ``(H, W)`` int32 instance ids, 0 = none.
    """

    rgb: np.ndarray
    depth: np.ndarray
    semantic: np.ndarray
    instance: np.ndarray


def _as_int(value) -> int:
    if isinstance(value, bool) or int(value) != value:
        raise ValueError(value)
    return int(value)


def camera_pose(pose: np.ndarray | Sequence[float], *, height_m: float = CAMERA_HEIGHT_M) -> np.ndarray:
    """``T_world_camera`` ``(4, 4)`` float64 of an SE(2) agent pose ``(x, z, yaw)``.

    The camera sits ``height_m`` above the floor, looks along the agent's forward (-z at yaw 0),
    no pitch or roll; equal to ``geometry.se2_to_se3(pose, height_m=height_m)`` (written out here:
    it runs once per frame).
    """
    p = np.asarray(pose, dtype=np.float64)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise RenderError(f"an agent pose must be 3 finite numbers (x, z, yaw). Got {np.asarray(pose).tolist()!r}")
    x, z, yaw = float(p[0]), float(p[1]), float(p[2])
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, 0.0, s, x], [0.0, 1.0, 0.0, float(height_m)], [-s, 0.0, c, z], [0.0, 0.0, 0.0, 1.0]])


# --------------------------------------------------------------------------------------------
# Procedural textures (evaluated once per material, on a periodic texel grid)
# --------------------------------------------------------------------------------------------


def _value_noise(size: int, cells: int, rng: np.random.Generator) -> np.ndarray:
    """Periodic value noise on a ``size x size`` grid with ``cells x cells`` lattice cells: [0, 1].

    Random lattice values, smoothstep-interpolated; the grid covers exactly one period, so the
    result tiles seamlessly. Rows and columns are the two surface axes.
    """
    cells = int(max(1, min(cells, size)))
    lattice = rng.random((cells, cells))
    x = (np.arange(size) + 0.5) * cells / size
    i0 = np.floor(x).astype(np.int64)
    f = x - i0
    s = f * f * (3.0 - 2.0 * f)
    i0 %= cells
    i1 = (i0 + 1) % cells
    a = lattice[np.ix_(i0, i0)] * (1 - s)[None, :] + lattice[np.ix_(i0, i1)] * s[None, :]
    b = lattice[np.ix_(i1, i0)] * (1 - s)[None, :] + lattice[np.ix_(i1, i1)] * s[None, :]
    return a * (1 - s)[:, None] + b * s[:, None]


def _fbm(size: int, cells: int, rng: np.random.Generator, *, octaves: int = 4) -> np.ndarray:
    """Fractal sum of :func:`_value_noise` octaves (cells doubling, amplitude halving), stretched to [0, 1]."""
    total = np.zeros((size, size))
    amp = 1.0
    for o in range(octaves):
        c = cells * 2**o
        if c > max(1, size // 2):  # features of at least 2 texels: finer ones would alias
            break
        total += amp * _value_noise(size, c, rng)
        amp *= 0.5
    lo, hi = total.min(), total.max()
    return (total - lo) / (hi - lo) if hi > lo else np.zeros_like(total)


def material_texture(material: Material, *, texels_per_m: int = 64, detail: float = 0.12,
                     seed: int = 0) -> np.ndarray:
    """The material's periodic texture over one 2 m x 2 m period: ``(T, T, 3)`` float32 RGB in [0, 1].

    ``T = 2 * texels_per_m``; element ``[i, j]`` is the colour at surface coordinates
    ``u = (j + 0.5) / texels_per_m`` (horizontal), ``v = (i + 0.5) / texels_per_m`` (vertical on
    walls), metres. Feature sizes are rounded so that a whole number of them fits in the period.
    The patterns are documented in the module docstring; ``detail`` is the amplitude of the fine
    multiplicative noise every material gets. Unshaded (the renderer applies the lighting).

    Raises:
        RenderError: an unknown pattern or a non-positive ``scale_m``.
    """
    if material.pattern not in PATTERNS:
        raise RenderError(f"material {material.name!r} has unknown pattern {material.pattern!r}; "
                          f"expected one of {', '.join(PATTERNS)}")
    if not (material.scale_m > 0 and math.isfinite(material.scale_m)):
        raise RenderError(f"material {material.name!r} needs scale_m > 0 metres. Got {material.scale_m}")
    size = int(round(_PERIOD_M * texels_per_m))
    rng = np.random.default_rng([int(seed), zlib.crc32(material.name.encode())])
    coords = (np.arange(size) + 0.5) / size  # fraction of the period
    u, v = coords[None, :], coords[:, None]
    # Features per period (at least 2 texels each: finer patterns would alias into pixel noise).
    n_cells = min(max(1, int(round(_PERIOD_M / material.scale_m))), size // 2)
    n_pairs = min(max(1, int(round(_PERIOD_M / (2 * material.scale_m)))), size // 4)  # alternations
    if material.pattern == "solid":
        w = np.zeros((size, size))
    elif material.pattern == "checker":
        w = ((np.floor(u * 2 * n_pairs) + np.floor(v * 2 * n_pairs)) % 2) * np.ones((size, size))
    elif material.pattern == "stripes":
        w = (np.floor(u * 2 * n_pairs) % 2) * np.ones((size, size))
    elif material.pattern == "noise":
        w = _fbm(size, n_cells, rng)
    else:  # grain: rings across v, warped by low-frequency noise, sharpened
        warp = _fbm(size, max(1, n_cells // 4), rng, octaves=3)
        rings = 0.5 + 0.5 * np.sin(2 * np.pi * (v * n_cells + 2.0 * warp))
        w = rings**3
    c1 = np.asarray(material.color, dtype=np.float64)
    c2 = np.asarray(material.color2, dtype=np.float64)
    rgb = c1 * (1.0 - w[..., None]) + c2 * w[..., None]
    if detail > 0:
        fine_cells = max(1, int(round(_PERIOD_M / _DETAIL_FEATURE_M)))
        fine = 0.75 * _fbm(size, fine_cells, rng, octaves=2) + 0.25 * _fbm(size, max(1, fine_cells // 8), rng, octaves=2)
        rgb = rgb * (1.0 + detail * (2.0 * fine[..., None] - 1.0))
    return np.clip(rgb, 0.0, 1.0).astype(np.float32)


@functools.lru_cache(maxsize=256)
def _material_tile(material: Material, texels_per_m: int, detail: float, seed: int) -> np.ndarray:
    """:func:`material_texture` as the atlas stores it, ``(T, T, 3)`` uint8, read-only; kept for the
    process's next renderer of a scene with this material (the studies build one per house and
    stage: the textures were 5 % of a smoke study's time)."""
    tile = np.rint(material_texture(material, texels_per_m=texels_per_m, detail=detail, seed=seed) * 255.0)
    tile = tile.astype(np.uint8)
    tile.flags.writeable = False
    return tile


def _shade(normals: np.ndarray) -> np.ndarray:
    """Lambert shade ``(F,)`` in [0, 1]: ambient + key + fill light on the outward normals."""
    key = np.asarray(_KEY_LIGHT) / np.linalg.norm(_KEY_LIGHT)
    fill = np.asarray(_FILL_LIGHT) / np.linalg.norm(_FILL_LIGHT)
    s = _AMBIENT + _KEY_WEIGHT * np.maximum(normals @ key, 0) + _FILL_WEIGHT * np.maximum(normals @ fill, 0)
    return np.clip(s, 0.0, 1.0)


# --------------------------------------------------------------------------------------------
# The renderer
# --------------------------------------------------------------------------------------------


class Renderer:
    """Ray-cast RGB, depth, semantic and instance images of one scene with one camera.

    Builds the Open3D raycasting scene, the per-triangle lookup tables and the texture atlas once;
    each frame costs one ray-writing loop, one ``cast_rays`` and one per-pixel loop (see the
    module docstring).

    Args:
        scene: the labelled mesh.
        camera: the pinhole camera.
        camera_height_m: camera height above the floor (y = 0) for SE(2) agent poses, metres.
        max_depth_m: depth beyond this is reported as 0 (invalid), metres.
        texels_per_m: texture resolution (16, 32, 64 or 128 texels per metre); textures repeat
            every 2 m.
        detail: amplitude of the fine multiplicative noise on every material (0 = none).
        texture_seed: seed of the procedural textures (same seed -> same textures).
        rgb_noise, depth_noise: optional sensor-noise models ``(image, rng) -> image``
            (:data:`NoiseModel`) applied to the clean RGB / depth when :meth:`render` is given an
            ``rng``; without ``rng`` the clean images are returned.
        nthreads: threads of ``cast_rays`` (0 = all cores).
        batch_frames: frames per ``cast_rays`` call in :meth:`render_many` (default
            :data:`RENDER_BATCH_FRAMES`; at most :data:`MAX_BATCH_RAYS` rays a call).
        shade_threads: threads that shade a batch's frames in :meth:`render_many`, each its own
            frames (0 = as many as ``cast_rays`` uses; 1 = the calling thread alone). The frames are
            the same bytes whatever the number.

    Example:
        >>> r = Renderer(scene, Camera(128, 128))           # doctest: +SKIP
        >>> obs = r.render((0.0, 0.0, 0.0))                 # doctest: +SKIP
        >>> obs.rgb.shape, obs.depth.dtype                  # doctest: +SKIP
        ((128, 128, 3), dtype('float32'))
    """

    def __init__(self, scene: Scene, camera: Camera, *, camera_height_m: float = CAMERA_HEIGHT_M,
                 max_depth_m: float = 10.0, texels_per_m: int = 64, detail: float = 0.12,
                 texture_seed: int = 0, rgb_noise: NoiseModel | None = None,
                 depth_noise: NoiseModel | None = None, nthreads: int = 0,
                 batch_frames: int = RENDER_BATCH_FRAMES, shade_threads: int = 0) -> None:
        if not isinstance(scene, Scene):
            raise RenderError(f"scene must be a posenoise Scene. Got {type(scene).__name__}")
        if not isinstance(camera, Camera):
            raise RenderError(f"camera must be a Camera. Got {type(camera).__name__}")
        try:
            camera_height_m, max_depth_m, detail = float(camera_height_m), float(max_depth_m), float(detail)
            texture_seed, nthreads = _as_int(texture_seed), _as_int(nthreads)
        except (TypeError, ValueError):
            raise RenderError("camera_height_m, max_depth_m and detail must be numbers, texture_seed and "
                              f"nthreads integers. Got {camera_height_m!r}, {max_depth_m!r}, {detail!r}, "
                              f"{texture_seed!r}, {nthreads!r}") from None
        if not (math.isfinite(camera_height_m)):
            raise RenderError(f"camera_height_m must be finite. Got {camera_height_m}")
        if not (max_depth_m > 0 and math.isfinite(max_depth_m)):
            raise RenderError(f"max_depth_m must be a positive number of metres. Got {max_depth_m}")
        if texels_per_m not in (16, 32, 64, 128):
            raise RenderError(f"texels_per_m must be 16, 32, 64 or 128. Got {texels_per_m!r}")
        if not (0.0 <= detail <= 1.0):
            raise RenderError(f"detail must lie in [0, 1]. Got {detail}")
        if nthreads < 0:
            raise RenderError(f"nthreads must be >= 0 (0 = all cores). Got {nthreads}")
        if isinstance(batch_frames, bool) or not isinstance(batch_frames, (int, np.integer)) or batch_frames < 1:
            raise RenderError(f"batch_frames must be an integer >= 1. Got {batch_frames!r}")
        if isinstance(shade_threads, bool) or not isinstance(shade_threads, (int, np.integer)) or shade_threads < 0:
            raise RenderError(f"shade_threads must be an integer >= 0 (0 = the cast's threads). Got {shade_threads!r}")
        for name, model in (("rgb_noise", rgb_noise), ("depth_noise", depth_noise)):
            if model is not None and not callable(model):
                raise RenderError(f"{name} must be a callable (image, rng) -> image or None. Got {model!r}")
        self.scene = scene
        self.camera = camera
        self.camera_height_m = float(camera_height_m)
        self.max_depth_m = float(max_depth_m)
        self.texels_per_m = int(texels_per_m)
        self.detail = float(detail)
        self.texture_seed = int(texture_seed)
        self.rgb_noise = rgb_noise
        self.depth_noise = depth_noise
        self.nthreads = int(nthreads)
        self.batch_frames = max(1, min(int(batch_frames), MAX_BATCH_RAYS // (camera.width * camera.height)))
        self.shade_threads = int(shade_threads) or self.nthreads or cores()
        self._batch_rays: dict[int, tuple[np.ndarray, object]] = {}

        import open3d as o3d

        # Hit points must stay within 2^19 texels of the origin (see _render_kernels.TEXEL_OFFSET).
        self._max_coordinate_m = 2.0**19 / self.texels_per_m
        if np.abs(scene.vertices).max() >= self._max_coordinate_m:
            raise RenderError(f"scene coordinates must lie within +-{self._max_coordinate_m:.0f} m of the origin")
        self._rc = raycasting_scene(scene)
        self._build_tables()
        self._build_rays(o3d)
        h = hashlib.sha256()
        for a in (scene.vertices, scene.triangles, scene.category, scene.instance, scene.material):
            h.update(a.tobytes())
        h.update(repr((scene.materials, camera, self.camera_height_m, self.max_depth_m, self.texels_per_m,
                       self.detail, self.texture_seed, _SHADE_LEVELS, _AMBIENT, _KEY_LIGHT, _KEY_WEIGHT,
                       _FILL_LIGHT, _FILL_WEIGHT)).encode())
        self._fingerprint = h.hexdigest()

    def fingerprint(self) -> str:
        """A hash of everything the clean images depend on: the scene's content, the camera and
        every option (caches of rendered frames key on it). Sensor-noise models are not included."""
        return self._fingerprint

    # ---- setup ---------------------------------------------------------------------------

    def _build_tables(self) -> None:
        """The texture atlas (one tile per material) and the per-triangle lookup tables."""
        scene = self.scene
        normals = triangle_normals(scene)
        T = int(round(_PERIOD_M * self.texels_per_m))
        self._tile = T
        # Atlas: tile 0 is black (no hit), tile m + 1 is material m's texture, one packed RGBA
        # word per texel (little-endian: red in the low byte), row-major [row, column]; the kernel
        # maps a hit point's projected pair to (row, column), see _render_kernels.shade.
        tiles = np.zeros((len(scene.materials) + 1, T, T, 4), dtype=np.uint8)
        for m in np.unique(scene.material).tolist():
            tiles[m + 1, ..., :3] = _material_tile(scene.materials[m], self.texels_per_m, self.detail,
                                                   self.texture_seed + m)
        self._atlas = tiles.reshape(-1, 4).view(np.uint32).reshape(-1)
        # Per-triangle tables, with one sentinel entry at the end for the no-hit id (-1): black
        # tile 0, void, no instance. Projection axis: the dominant normal component (0: x-facing
        # wall, 1: floor/ceiling, 2: z-facing wall). Shade: flat Lambert, quantised to 1/32.
        axis = np.argmax(np.abs(normals), axis=1)
        shade_level = np.rint(_shade(normals) * _SHADE_LEVELS)
        self._tile_base = np.append((scene.material.astype(np.int64) + 1) * T * T, np.int64(0))
        self._axis_table = np.append(axis.astype(np.uint8), np.uint8(2))
        self._shade_table = np.append(shade_level.astype(np.int64), np.int64(0))
        self._category_table = np.append(scene.category, np.uint8(0))
        self._instance_table = np.append(scene.instance, np.int32(0))

    def _build_rays(self, o3d) -> None:
        """The ray buffer (shared with an Open3D tensor) and the camera's separable directions.

        Camera rays are separable: pixel ``(u, v)`` looks along ``(x_u, y_v, -1)`` in the camera
        frame, so a frame writes its world rays from ``W + H`` numbers and the rotation.
        """
        cam = self.camera
        H, W = cam.height, cam.width
        d = cam.ray_directions()
        self._x_u = np.ascontiguousarray(d[0, :, 0], dtype=np.float32)
        self._y_v = np.ascontiguousarray(d[:, 0, 1], dtype=np.float32)
        self._rays = np.zeros((H * W, 6), dtype=np.float32)
        self._rays_tensor = o3d.core.Tensor.from_numpy(self._rays)  # shares memory with _rays

    # ---- per frame -------------------------------------------------------------------------

    def _render(self, R: np.ndarray, origin: np.ndarray, rng: np.random.Generator | None) -> Observation:
        """Render from the rotation ``R (3, 3)`` and position ``origin (3,)`` of ``T_world_camera``.

        Per frame: write the rays, one ``cast_rays``, one fused per-pixel loop (numba, one
        thread: see :mod:`posenoise.datasets._render_kernels`) for RGB, depth, semantic and instance.
        """
        H, W = self.camera.height, self.camera.width
        if np.abs(origin).max() >= self._max_coordinate_m:
            raise RenderError(f"camera position {origin.tolist()} is beyond the renderer's range "
                              f"(|coordinate| < {self._max_coordinate_m:.0f} m)")
        write_rays(self._rays, self._x_u, self._y_v, R, origin)
        hit = self._rc.cast_rays(self._rays_tensor, nthreads=self.nthreads)
        t = hit["t_hit"].numpy().reshape(-1)
        prim = hit["primitive_ids"].numpy().reshape(-1).view(np.int32)  # INVALID_ID -> -1
        rgb = np.empty((H * W, 3), np.uint8)
        depth = np.empty(H * W, np.float32)
        semantic = np.empty(H * W, np.uint8)
        instance = np.empty(H * W, np.int32)
        shade(t, prim, self._x_u, self._y_v, R, origin, float(self.texels_per_m), self._tile_base, self._axis_table,
              self._shade_table, self._category_table, self._instance_table, self._atlas, self._tile, self.max_depth_m,
              rgb, depth, semantic, instance)
        obs = Observation(rgb=rgb.reshape(H, W, 3), depth=depth.reshape(H, W), semantic=semantic.reshape(H, W),
                          instance=instance.reshape(H, W))
        if rng is not None:
            obs = self._apply_noise(obs, rng)
        return obs

    def _ray_buffer(self, n: int):
        """A ``(n * H * W, 6)`` ray buffer and the Open3D tensor sharing it, kept per size (a tour's
        last, shorter batch gets its own, so the full-size one is not rebuilt on every call)."""
        import open3d as o3d

        rays = self.camera.width * self.camera.height * n
        if rays not in self._batch_rays:
            if len(self._batch_rays) >= 2:
                self._batch_rays.clear()
            buf = np.zeros((rays, 6), dtype=np.float32)
            self._batch_rays[rays] = (buf, o3d.core.Tensor.from_numpy(buf))
        return self._batch_rays[rays]

    def _shade_and_write(self, hit: dict | None, Rs: np.ndarray, origins: np.ndarray, out: Frames, at: int,
                         next_Rs: np.ndarray, next_origins: np.ndarray) -> None:
        """Shade frames ``at .. at + n`` of ``out`` (clean images) from the ``cast_rays`` result ``hit`` of
        cameras ``Rs (n, 3, 3)``, ``origins (n, 3)``, and write the next batch's rays into its buffer,
        both split over :attr:`shade_threads` threads (this one and helpers: the kernels release the GIL).

        Working on both cores between two casts, instead of one thread shading while the other core
        idles, is what lifts the batched render towards bare ``cast_rays`` (``sim bench``,
        docs/benchmarks.md). No cameras (``hit`` None): only write (the first batch's rays).
        """
        P = self.camera.width * self.camera.height
        n, m = len(Rs), len(next_Rs)
        if n:
            t = hit["t_hit"].numpy().reshape(n, P)
            prim = hit["primitive_ids"].numpy().reshape(n, P).view(np.int32)  # INVALID_ID -> -1
        rays = self._ray_buffer(m)[0] if m else None

        N = len(out)
        rgb, depth = out.rgb.reshape(N, P, 3), out.depth.reshape(N, P)
        semantic, instance = out.semantic.reshape(N, P), out.instance.reshape(N, P)

        def work(g: int, groups: int) -> None:
            if n:
                shade_many(t, prim, self._x_u, self._y_v, Rs, origins, float(self.texels_per_m), self._tile_base,
                           self._axis_table, self._shade_table, self._category_table, self._instance_table,
                           self._atlas, self._tile, self.max_depth_m, rgb, depth, semantic, instance,
                           n * g // groups, n * (g + 1) // groups, at)
            if m:
                write_rays_many(rays, self._x_u, self._y_v, next_Rs, next_origins, m * g // groups,
                                m * (g + 1) // groups)

        run_split(work, max(1, min(self.shade_threads, max(n, m))))

    def render_many(self, poses: np.ndarray | Sequence[Sequence[float]], *,
                    rngs: Sequence[np.random.Generator | None] | np.random.Generator | None = None) -> Frames:
        """Render SE(2) agent poses ``(N, 3)`` as :meth:`render` does, :attr:`batch_frames` frames per
        ``cast_rays`` call: the same bytes as ``N`` calls of :meth:`render` (a test checks it), faster
        (fewer calls that wake Open3D's thread pool: ``sim bench``).

        ``rngs``: one generator per frame (None entries: clean), or one generator for every frame in
        order (as ``N`` calls of :meth:`render` with it would draw), or None: clean frames.
        """
        p = np.asarray(poses, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3 or not np.all(np.isfinite(p)):
            raise RenderError(f"poses must be a finite (N, 3) array of (x, z, yaw). Got shape {p.shape}")
        n, (H, W) = len(p), (self.camera.height, self.camera.width)
        if isinstance(rngs, np.random.Generator) or rngs is None:
            rngs = [rngs] * n
        elif len(rngs) != n:
            raise RenderError(f"rngs must be one generator per pose ({n}). Got {len(rngs)}")
        c = np.array([math.cos(v) for v in p[:, 2]])  # math's, as render() takes them (numpy's may round otherwise)
        s = np.array([math.sin(v) for v in p[:, 2]])
        Rs = np.zeros((n, 3, 3))
        Rs[:, 0, 0], Rs[:, 0, 2], Rs[:, 1, 1], Rs[:, 2, 0], Rs[:, 2, 2] = c, s, 1.0, -s, c  # rotation_y(yaw)
        origins = np.column_stack([p[:, 0], np.full(n, self.camera_height_m), p[:, 1]])
        for o in origins:
            if np.abs(o).max() >= self._max_coordinate_m:
                raise RenderError(f"camera position {o.tolist()} is beyond the renderer's range "
                                  f"(|coordinate| < {self._max_coordinate_m:.0f} m)")
        out = Frames(np.empty((n, H, W, 3), np.uint8), np.empty((n, H, W), np.float32), np.empty((n, H, W), np.uint8),
                     np.empty((n, H, W), np.int32))
        # one cast_rays per batch, then the batch's frames shaded (and the next batch's rays written)
        # over shade_threads threads; shading on a second thread beside the next cast, or over numba's
        # own threads, measured slower (docs/benchmarks.md): their threads compete with (or wake) Open3D's
        bf = self.batch_frames
        self._shade_and_write(None, Rs[:0], origins[:0], out, 0, Rs[:bf], origins[:bf])
        for a in range(0, n, bf):
            b, c = slice(a, min(n, a + bf)), slice(a + bf, min(n, a + 2 * bf))
            hit = self._rc.cast_rays(self._ray_buffer(b.stop - a)[1], nthreads=self.nthreads)
            self._shade_and_write(hit, Rs[b], origins[b], out, a, Rs[c], origins[c])
        for j, rng in enumerate(rngs):
            if rng is not None:
                obs = self._apply_noise(Observation(out.rgb[j], out.depth[j], out.semantic[j], out.instance[j]), rng)
                out.rgb[j], out.depth[j] = obs.rgb, obs.depth
        return out

    def render_se3(self, T_world_camera: np.ndarray, *, rng: np.random.Generator | None = None) -> Observation:
        """Render from a general camera pose.

        Args:
            T_world_camera: ``(4, 4)`` rigid transform of the camera in the world, Habitat camera
                convention (the camera looks along its -z, y up, x right).
            rng: generator for the sensor-noise models; ``None`` (or no models) -> clean images.

        Returns:
            :class:`Observation` with ``(H, W)`` images; identical inputs give identical bytes.

        Raises:
            RenderError: not a finite ``(4, 4)`` rigid transform, or a camera beyond the range.
        """
        T = np.asarray(T_world_camera, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise RenderError(f"T_world_camera must be a finite (4, 4) rigid transform. Got shape {T.shape}")
        R = T[:3, :3]
        if np.abs(R.T @ R - np.eye(3)).max() > 1e-4 or np.linalg.det(R) < 0:
            raise RenderError("T_world_camera's 3x3 block is not a rotation (R^T R != I or det < 0)")
        return self._render(np.ascontiguousarray(R), np.ascontiguousarray(T[:3, 3]), rng)

    def render(self, pose: np.ndarray | Sequence[float], *, rng: np.random.Generator | None = None) -> Observation:
        """Render from an SE(2) agent pose ``(x, z, yaw)`` (metres, radians).

        The camera is at ``(x, camera_height_m, z)``, looking along the agent's forward, no pitch;
        the same as ``render_se3(camera_pose(pose, height_m=camera_height_m))``.
        """
        try:
            x, z, yaw = (float(v) for v in pose)
        except (TypeError, ValueError):
            raise RenderError(f"an agent pose must be 3 numbers (x, z, yaw). Got {pose!r}") from None
        if not (math.isfinite(x) and math.isfinite(z) and math.isfinite(yaw)):
            raise RenderError(f"an agent pose must be finite. Got {(x, z, yaw)}")
        c, s = math.cos(yaw), math.sin(yaw)
        R = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])  # rotation_y(yaw)
        return self._render(R, np.array([x, self.camera_height_m, z]), rng)

    def add_noise(self, rgb: np.ndarray, depth: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """``(rgb, depth)`` of a clean frame with this renderer's sensor-noise models applied, drawing from
        ``rng`` as :meth:`render` does (so a cached clean frame plus this gives :meth:`render`'s bytes)."""
        obs = self._apply_noise(Observation(rgb=rgb, depth=depth, semantic=None, instance=None), rng)
        return obs.rgb, obs.depth

    def _apply_noise(self, obs: Observation, rng: np.random.Generator) -> Observation:
        for name, model, expected in (("rgb", self.rgb_noise, np.uint8), ("depth", self.depth_noise, np.float32)):
            if model is None:
                continue
            clean = getattr(obs, name)
            noisy = np.asarray(model(clean, rng))
            if noisy.shape != clean.shape or noisy.dtype != expected:
                raise RenderError(f"{name}_noise must return a {clean.shape} {np.dtype(expected).name} array. "
                                  f"Got {noisy.shape} {noisy.dtype}")
            setattr(obs, name, noisy)
        return obs


def renderer_cache(scene: Scene, hfov_deg: float, cache: dict | None = None) -> Callable[[tuple[int, int]], Renderer]:
    """``renderer_for((H, W)) -> Renderer`` of ``scene`` at ``hfov_deg``, each image size built once.

    ``cache`` (a dict reused across calls, e.g. across the tours of one scene set) keeps the renderers
    under ``("renderer", scene_id, (H, W), hfov_deg)``; without it the cache lives with the callable.
    """
    store = {} if cache is None else cache

    def renderer_for(hw: tuple[int, int]) -> Renderer:
        key = ("renderer", scene.scene_id, tuple(hw), hfov_deg)
        if key not in store:
            store[key] = Renderer(scene, Camera(hw[1], hw[0], hfov_deg))
        return store[key]
    return renderer_for


# --------------------------------------------------------------------------------------------
# Benchmark
# --------------------------------------------------------------------------------------------


def sample_poses(scene: Scene, n: int, *, rng: np.random.Generator, margin_m: float = 0.3) -> np.ndarray:
    """``(n, 3)`` random SE(2) poses ``(x, z, yaw)`` for benchmarks.

    Positions are uniform in a random room of ``scene.rooms`` (shrunk by ``margin_m``), or in the
    scene's bounding box shrunk by 10% per side when it has no rooms; yaw uniform in [-pi, pi).
    Poses may fall inside furniture: that is fine for timing, not for datasets.
    """
    if n <= 0:
        raise RenderError(f"the number of poses must be positive. Got {n}")
    rooms = [r for r in scene.rooms if r.x_max - r.x_min > 2 * margin_m and r.z_max - r.z_min > 2 * margin_m]
    if rooms:
        boxes = np.array([[r.x_min + margin_m, r.z_min + margin_m, r.x_max - margin_m, r.z_max - margin_m]
                          for r in rooms])
        pick = boxes[rng.integers(0, len(rooms), n)]
    else:
        lo, hi = scene.bounds
        span = hi - lo
        box = [lo[0] + 0.1 * span[0], lo[2] + 0.1 * span[2], hi[0] - 0.1 * span[0], hi[2] - 0.1 * span[2]]
        pick = np.tile(box, (n, 1))
    x = rng.uniform(pick[:, 0], pick[:, 2])
    z = rng.uniform(pick[:, 1], pick[:, 3])
    yaw = rng.uniform(-np.pi, np.pi, n)
    return np.stack([x, z, yaw], axis=1)


def render_bench(scene: Scene, *, size: int = 128, frames: int = 300, warmup: int = 20,
                 poses: np.ndarray | None = None, hfov_deg: float = 90.0, seed: int = 0,
                 chunk: int = 64, batches: Sequence[int] = (RENDER_BATCH_FRAMES,)) -> dict:
    """Frames/s of the full render, per frame and batched, vs the bare Open3D ``cast_rays`` of the
    very same rays, one frame a call.

    All run in the same process on the same raycasting scene, interleaved in chunks of ``chunk``
    poses (render the chunk frame by frame, cast its prepared rays bare frame by frame, render it with
    :meth:`Renderer.render_many` at each batch size of ``batches``, shaded over the renderer's
    ``shade_threads`` and on one thread), so machine load affects them
    alike. A render includes ray generation, ``cast_rays`` and all post-processing (RGB, depth,
    semantic, instance); the bare figure is ``cast_rays`` alone on ray tensors prepared outside the
    timer.

    Args:
        scene: the scene to render.
        size: image width = height, pixels.
        frames: timed frames (poses cycle if fewer poses are given).
        warmup: untimed frames of each kind first.
        poses: ``(P, 3)`` SE(2) poses; default: ``frames`` poses from :func:`sample_poses` with ``seed``.
        hfov_deg: the camera's horizontal field of view.
        seed: seed of the default poses.
        chunk: poses per interleaved chunk.
        batches: the batch sizes (frames per ``cast_rays`` call) timed with :meth:`Renderer.render_many`.

    Returns:
        ``{"render_fps", "raycast_fps", "ratio" (render / raycast), "batched": {batch: fps},
        "batched_ratio": {batch: fps / raycast_fps}, "serial_shading_ratio": {batch: the same
        shaded on one thread}, "shade_threads", "size", "frames", "triangles", "threads"}``.
    """
    if frames <= 0 or warmup < 0 or chunk <= 0:
        raise RenderError(f"frames and chunk must be positive, warmup >= 0. Got {frames}, {chunk}, {warmup}")
    if not batches or any(isinstance(b, bool) or not isinstance(b, (int, np.integer)) or b < 1 for b in batches):
        raise RenderError(f"batches must be integers >= 1. Got {list(batches)}", param="batches")
    renderer = Renderer(scene, Camera(size, size, hfov_deg))
    if poses is None:
        poses = sample_poses(scene, frames, rng=np.random.default_rng(seed))
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    order = np.arange(frames) % len(poses)
    t_render, t_cast, t_batch, t_serial = _bench_times(renderer, poses, order, warmup, chunk,
                                                       [int(b) for b in batches])
    render_fps = frames / t_render
    raycast_fps = frames / t_cast
    fps = {b: frames / t for b, t in t_batch.items()}
    serial = {b: frames / t for b, t in t_serial.items()}
    return {
        "render_fps": render_fps,
        "raycast_fps": raycast_fps,
        "ratio": render_fps / raycast_fps,
        "batched": fps,
        "batched_ratio": {b: v / raycast_fps for b, v in fps.items()},
        "serial_shading_ratio": {b: v / raycast_fps for b, v in serial.items()},
        "shade_threads": renderer.shade_threads,
        "size": int(size),
        "frames": int(frames),
        "triangles": scene.num_triangles,
        "threads": renderer.nthreads or cores(),
    }


def _bench_times(renderer: Renderer, poses: np.ndarray, order: np.ndarray, warmup: int, chunk: int,
                 batches: list[int]) -> tuple[float, float, dict[int, float], dict[int, float]]:
    """:func:`render_bench`'s timings: frame by frame, bare ``cast_rays``, and batched per batch size
    (shaded over the renderer's threads, and on one thread)."""
    import open3d as o3d

    rc, nthreads = renderer._rc, renderer.nthreads

    def prepared(indices: np.ndarray) -> list:
        out = []
        for i in indices:
            renderer.render(poses[i])  # leaves the pose's rays in the renderer's ray buffer
            out.append(o3d.core.Tensor(renderer._rays.copy()))
        return out

    shading = renderer.shade_threads

    def batched(indices: np.ndarray, b: int, threads: int = shading) -> float:
        renderer.batch_frames, renderer.shade_threads = b, threads
        t0 = time.perf_counter()
        renderer.render_many(poses[indices])
        return time.perf_counter() - t0

    for i in order[:warmup]:
        renderer.render(poses[i])
    for rays in prepared(order[:warmup]):
        rc.cast_rays(rays, nthreads=nthreads)
    for b in batches:
        batched(order[:warmup], b)
        batched(order[:warmup], b, 1)
    t_render = t_cast = 0.0
    t_batch = {b: 0.0 for b in batches}
    t_serial = {b: 0.0 for b in batches}
    for start in range(0, len(order), chunk):
        idx = order[start:start + chunk]
        rays_list = prepared(idx)
        t0 = time.perf_counter()
        for i in idx:
            renderer.render(poses[i])
        t1 = time.perf_counter()
        for rays in rays_list:
            rc.cast_rays(rays, nthreads=nthreads)
        t2 = time.perf_counter()
        t_render += t1 - t0
        t_cast += t2 - t1
        for b in t_batch:
            t_batch[b] += batched(idx, b)
            t_serial[b] += batched(idx, b, 1)
    renderer.shade_threads = shading
    return t_render, t_cast, t_batch, t_serial

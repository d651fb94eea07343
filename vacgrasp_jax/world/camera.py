"""Virtual depth camera: pinhole sensor, exact occlusion-aware rasteriser, noise, point cloud (IV-G).

Conventions:
  * Camera frame (CCS), as in OpenCV: +z forward along the optical axis, +x right and +y down in
    the image. A camera pose is the (4, 4) camera-to-world transform T_WC, p_W = R p_C + t.
  * Pixel (row i, column j) has its centre at image coordinates (u, v) = (j, i) (integer
    coordinates are pixel centres, as in OpenCV) and looks along p_C ∝ ((u − c_x)/f_x,
    (v − c_y)/f_y, 1).
  * Depth is the CCS z of the first surface hit (not the length of the ray), in metres, as depth
    sensors report it; 0 means "no return" (the nearest surface is not within [near, far]), as
    a RealSense marks holes.
  * A window renders only the pixels [row0, row0 + h) × [col0, col0 + w) of the sensor image: its
    size (h, w) is static, its origin (row0, col0) may be traced (e.g. a crop that follows a grasp).
    Window pixels outside the sensor image are 0.

The rasteriser is a face-tiled, sort-free one, exact for any mesh (no winding or watertightness
needed), with static shapes throughout:

  1. Per face, one vectorised pass: with V_k = K p_k the vertices in homogeneous pixel coordinates
     (K the intrinsics), the rows of [V_0 V_1 V_2]^{-T} are three edge functions
     e_k(u, v) = A_k · (u, v, 1), which equal the barycentric coordinates of the ray's hit divided by
     its depth. A pixel is inside iff all e_k ≥ 0, and then 1/z = Σ_k e_k: the hit is exact and
     perspective-correct, and faces that cross the clip plane (`_CLIP`, 1 mm in front of the
     camera) or pass behind the camera need no clipping (2-D homogeneous rasterisation, Olano &
     Greer 1997). Each face's pixel bounding box (of its part at or beyond the clip plane, cut
     to the window) is split into tiles of `block_size`² pixels. A_k is taken relative to the box corner: float32 depths then agree with
     a float64 ray cast to ~1e-6 m, where edge functions in whole-image coordinates were off by
     up to centimetres on a 16k-face YCB mesh (cancellation).
  2. A fixed budget of `max_blocks` tiles is handed out to the faces in order (running sum of
     tile counts, then a running max assigns each tile its face), so the cost is set by the budget,
     not by the mesh or the image. Faces past the budget are dropped and `overflow` is set: raise
     `RenderSettings.max_blocks`.
  3. Every pixel of every tile is tested exactly; the nearest hit (largest 1/z) per pixel is kept
     by a scatter-max into the image. Max is order-independent, so the image is deterministic.

Unlike binning faces to screen tiles, the work grows with the pixels the faces cover, not with
tiles × (faces per tile): binning 16-face clusters to 16×16 screen tiles was 5–10× slower here for a
16k-face YCB object, and overflowed its per-tile budgets.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from vacgrasp_jax.types import Mesh

__all__ = [
    "Camera",
    "Observation",
    "RenderSettings",
    "add_depth_noise",
    "depth_to_points",
    "look_at",
    "observe",
    "render_depth",
    "scene_triangles",
]

# Barycentric slack (relative to 1/z) of the inside test: neighbouring faces both claim a pixel
# centre on their shared edge, so closed surfaces have no cracks (with no slack, float32 rounding
# left ~3 holes per million pixels on a fine irregular mesh; none with this). The price: next to a
# crease a face may reach 1e-5 of its own size past its edge (~2 µm of depth on a steep face).
_EDGE_TOL = 1e-5
# A face is skipped when seen this close to edge-on (|cos| of view ray and normal): it covers no
# pixel centre, and its edge functions would be ill-conditioned.
_EDGE_ON = 1e-6
# Faces are rasterised from this distance in front of the camera [m], not from `near`, so that a
# surface nearer than `near` still occludes what lies behind it: such a pixel then reads 0 (no
# return), as a real sensor's does, instead of showing the next surface behind.
_CLIP = 1e-3


def _is_count(value) -> bool:
    """A positive integer (Python or NumPy), not a bool."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool) and value > 0


@struct.dataclass
class Camera:
    """A pinhole depth camera; SI units, pixels for intrinsics.

    The defaults are an Intel RealSense D435 depth stream aligned to its colour camera at
    640 × 480 (the usual mode for grasping: f ≈ 615 px, a 55° × 43° field of view), with the
    principal point at the image centre. The D435's raw depth imager is wider (f ≈ 385 px at
    640 × 480): pass fx=fy=385 for it. The clip range is wider than the sensor's useful range
    (about 0.2–3 m), so it only removes what the sensor could not see either.

    Attributes:
      width, height: image size [pixels].
      fx, fy: focal lengths [pixels].
      cx, cy: principal point [pixels], in image coordinates (pixel centres are integers).
      near, far: range of the depth [m]: a pixel whose nearest surface lies outside it reads 0
        (a surface nearer than `near` hides what is behind it, as on a real sensor).
      noise: σ_C [m], standard deviation of the Gaussian depth noise of `observe` (paper IV-H).
        The one pytree leaf: traced under `jax.jit` (every other field is static metadata that
        sets shapes or constants), so cameras that differ only in their noise level share one
        compiled program; a float, or a () array (e.g. a tracer, or a batch under `vmap`).
    """

    width: int = struct.field(pytree_node=False, default=640)
    height: int = struct.field(pytree_node=False, default=480)
    fx: float = struct.field(pytree_node=False, default=615.0)
    fy: float = struct.field(pytree_node=False, default=615.0)
    cx: float = struct.field(pytree_node=False, default=319.5)
    cy: float = struct.field(pytree_node=False, default=239.5)
    near: float = struct.field(pytree_node=False, default=0.1)
    far: float = struct.field(pytree_node=False, default=4.0)
    noise: float | jax.Array = 0.002

    def __post_init__(self):
        checks = {
            "width": _is_count(self.width),
            "height": _is_count(self.height),
            "fx": self.fx > 0,
            "fy": self.fy > 0,
            "cx": True,
            "cy": True,
            "near": self.near > 0,
            "far": self.far > self.near,
        }
        for name, ok in checks.items():
            if not (ok and math.isfinite(getattr(self, name))):
                raise ValueError(f"Camera: invalid {name}={getattr(self, name)!r}")
        noise = _concrete_scalar(self.noise)
        if noise is not None and not (math.isfinite(noise) and noise >= 0):
            raise ValueError(f"Camera: invalid noise={self.noise!r}")


def _concrete_scalar(value) -> float | None:
    """`value` as a float when it is a known number; None for what JAX puts in a pytree leaf
    while transforming it (tracers, placeholders, a batch of levels under `vmap`), which is
    checked where it was made. Strings and booleans raise."""
    if isinstance(value, bool | str):
        raise ValueError(f"Camera: invalid noise={value!r}")
    if isinstance(value, numbers.Real):
        return float(value)
    if isinstance(value, jax.core.Tracer):
        return None
    if isinstance(value, np.ndarray | np.generic | jax.Array) and np.ndim(value) == 0:
        return float(value)
    return None


@struct.dataclass
class RenderSettings:
    """Numerical settings of the rasteriser (they set array shapes, so they are static).

    Attributes:
      block_size: side of the pixel tiles faces are cut into [pixels]. Small tiles waste fewer
        tests on small faces; 4 suits 16k-face objects at 0.2–1 m.
      max_blocks: tiles per render, the fixed work budget (about `max_blocks · block_size²` pixel
        tests and scatter updates; the run time is proportional to it). A face needs ⌈w/b⌉·⌈h/b⌉
        tiles for a w × h pixel box: a 16k-face YCB object filling a third of a 640 × 480 image
        needs ~60k at b = 4, a triangle over the whole image ~19k, so the default holds such an
        object on a table that fills the view. Windows need far fewer.
    """

    block_size: int = struct.field(pytree_node=False, default=4)
    max_blocks: int = struct.field(pytree_node=False, default=131072)

    def __post_init__(self):
        for name in ("block_size", "max_blocks"):
            if not _is_count(getattr(self, name)):
                raise ValueError(f"RenderSettings: invalid {name}={getattr(self, name)!r}")


@struct.dataclass
class Observation:
    """What the camera sees, as `observe` returns it.

    Attributes:
      depth: (h, w) noisy depth [m], 0 where there is no return.
      points: (h·w, 3) back-projected pixels in WCS [m], row-major over the image; (0, 0, 0) where
        `valid` is False.
      valid: (h·w,) bool, the pixel has a depth.
      overflow: () bool, the rasteriser dropped faces (raise `RenderSettings.max_blocks`).
    """

    depth: jax.Array
    points: jax.Array
    valid: jax.Array
    overflow: jax.Array


def _normalize(x: jax.Array) -> jax.Array:
    return x / jnp.maximum(jnp.linalg.norm(x), 1e-30)


def look_at(
    eye: jax.Array, target: jax.Array, up: jax.Array | Sequence[float] = (0.0, 0.0, 1.0)
) -> jax.Array:
    """(4, 4) camera-to-world pose of a camera at `eye` looking at `target` (OpenCV axes).

    CCS +z points from `eye` to `target`, +x (image right) is +z × `up`, +y (image down) is
    +z × +x, so `up` appears upwards in the image. When +z is (nearly) parallel to `up`, world +y
    is used as `up` instead: a camera looking straight down then sees world +x to the right and
    world +y up in the image.

    Args:
      eye: (3,) camera position in WCS [m].
      target: (3,) a point on the optical axis [m], other than `eye`.
      up: (3,) the world direction that should point up in the image.
    """
    eye = jnp.asarray(eye, jnp.float32)
    forward = _normalize(jnp.asarray(target, jnp.float32) - eye)
    up = _normalize(jnp.asarray(up, jnp.float32))
    right = jnp.cross(forward, up)
    fallback = jnp.cross(forward, jnp.array([0.0, 1.0, 0.0], jnp.float32))
    right = _normalize(jnp.where(jnp.linalg.norm(right) > 1e-6, right, fallback))
    down = jnp.cross(forward, right)
    rotation = jnp.stack([right, down, forward], axis=1)
    top = jnp.concatenate([rotation, eye[:, None]], axis=1)
    return jnp.concatenate([top, jnp.array([[0.0, 0.0, 0.0, 1.0]], jnp.float32)], axis=0)


def scene_triangles(
    meshes: Sequence[Mesh], poses: jax.Array | Sequence[jax.Array]
) -> tuple[jax.Array, jax.Array]:
    """Several posed meshes as one triangle soup for `render_depth`.

    Args:
      meshes: the objects, each in its own frame [m].
      poses: (n_objects, 4, 4) object-to-world rigid transforms (may be traced).
    Returns:
      triangles: (Σ n_faces, 3, 3) WCS [m], in the order of `meshes`; valid: (Σ n_faces,) bool.
    """
    if len(meshes) == 0:
        raise ValueError("scene_triangles: no meshes")
    poses = jnp.asarray(poses, jnp.float32)
    if poses.shape != (len(meshes), 4, 4):
        raise ValueError(
            f"scene_triangles: poses must be ({len(meshes)}, 4, 4), got {tuple(poses.shape)}"
        )
    triangles = [_transform(m.triangles, p) for m, p in zip(meshes, poses)]
    valid = [m.valid for m in meshes]
    return jnp.concatenate(triangles), jnp.concatenate(valid)


def _transform(points: jax.Array, pose: jax.Array) -> jax.Array:
    """R p + t for points (..., 3), per coordinate (XLA CPU is slow at (n, 3) × (3, 3) products)."""
    rotation, translation = pose[:3, :3], pose[:3, 3]
    coords = [points[..., k] for k in range(3)]
    return jnp.stack(
        [sum(coords[k] * rotation[j, k] for k in range(3)) + translation[j] for j in range(3)],
        axis=-1,
    )


def _window(camera: Camera, size: tuple[int, int] | None) -> tuple[int, int]:
    if size is None:
        return camera.height, camera.width
    h, w = (int(s) for s in size)
    if h <= 0 or w <= 0:
        raise ValueError(f"render window size must be positive, got {size!r}")
    return h, w


def _face_tables(triangles, valid, pose, camera, origin, size):
    """Per-face edge functions and pixel boxes (step 1 of the module doc), all (n_faces,) arrays.

    Returns (edge, box, ok): edge, 9 arrays = the u, v and constant coefficients of A_0, A_1 and
    of S = A_0 + A_1 + A_2, relative to the box corner; box, 4 int32 arrays = first row, first
    column, number of rows and of columns, in window pixels (0 where not ok); ok, bool.
    """
    h, w = size
    rotation, translation = pose[:3, :3], pose[:3, 3]
    # p_C = Rᵀ (p_W − t), laid out (vertex, face) per coordinate so that every quantity below is
    # a contiguous (n_faces,) vector.
    d = [triangles[:, :, k].T - translation[k] for k in range(3)]
    x, y, z = (
        d[0] * rotation[0, j] + d[1] * rotation[1, j] + d[2] * rotation[2, j] for j in range(3)
    )

    # Pixel box of the part at or beyond the clip plane (z ≥ _CLIP): the vertices there and the
    # points where edges cross it.
    near = min(_CLIP, camera.near)
    z_next = jnp.roll(z, -1, axis=0)
    crossing = (z - near) * (z_next - near) < 0
    s = (near - z) / jnp.where(crossing, z_next - z, 1.0)
    x_next, y_next = jnp.roll(x, -1, axis=0), jnp.roll(y, -1, axis=0)
    px = jnp.concatenate([x, x + s * (x_next - x)])
    py = jnp.concatenate([y, y + s * (y_next - y)])
    pz = jnp.concatenate([z, jnp.full_like(z, near)])
    keep = jnp.concatenate([z >= near, crossing])
    pz = jnp.where(keep, pz, 1.0)
    row0, col0 = origin[0].astype(jnp.float32), origin[1].astype(jnp.float32)
    u = camera.fx * px / pz + (camera.cx - col0)
    v = camera.fy * py / pz + (camera.cy - row0)
    big = 1e9
    slack = 1e-3  # pixel centres on the box edge are kept; the edge test decides
    # Window pixels outside the sensor image stay empty.
    lo_col = jnp.maximum(0.0, -col0)
    hi_col = jnp.minimum(w - 1.0, camera.width - 1.0 - col0)
    lo_row = jnp.maximum(0.0, -row0)
    hi_row = jnp.minimum(h - 1.0, camera.height - 1.0 - row0)
    c_lo = jnp.maximum(jnp.ceil(jnp.min(jnp.where(keep, u, big), axis=0) - slack), lo_col)
    c_hi = jnp.minimum(jnp.floor(jnp.max(jnp.where(keep, u, -big), axis=0) + slack), hi_col)
    r_lo = jnp.maximum(jnp.ceil(jnp.min(jnp.where(keep, v, big), axis=0) - slack), lo_row)
    r_hi = jnp.minimum(jnp.floor(jnp.max(jnp.where(keep, v, -big), axis=0) + slack), hi_row)

    # Homogeneous pixel coordinates relative to the box corner (c_lo, r_lo): V = (X, Y, z).
    hx = camera.fx * x + (camera.cx - col0 - c_lo) * z
    hy = camera.fy * y + (camera.cy - row0 - r_lo) * z

    def cross(j, k):
        return (
            hy[j] * z[k] - z[j] * hy[k],
            z[j] * hx[k] - hx[j] * z[k],
            hx[j] * hy[k] - hy[j] * hx[k],
        )

    a0, a1, a2 = cross(1, 2), cross(2, 0), cross(0, 1)
    det = hx[0] * a0[0] + hy[0] * a0[1] + z[0] * a0[2]
    # Edge-on test in metric CCS (det above is fx·fy times p_0 · ((p_1 − p_0) × (p_2 − p_0))).
    e1 = (x[1] - x[0], y[1] - y[0], z[1] - z[0])
    e2 = (x[2] - x[0], y[2] - y[0], z[2] - z[0])
    n = (
        e1[1] * e2[2] - e1[2] * e2[1],
        e1[2] * e2[0] - e1[0] * e2[2],
        e1[0] * e2[1] - e1[1] * e2[0],
    )
    mid = (jnp.mean(x, 0), jnp.mean(y, 0), jnp.mean(z, 0))
    facing = mid[0] * n[0] + mid[1] * n[1] + mid[2] * n[2]
    norms = jnp.sqrt(
        (mid[0] ** 2 + mid[1] ** 2 + mid[2] ** 2) * (n[0] ** 2 + n[1] ** 2 + n[2] ** 2)
    )
    ok = (
        valid
        & (jnp.abs(facing) > _EDGE_ON * norms)
        & jnp.any(z >= near, axis=0)
        & jnp.any(z <= camera.far, axis=0)
        & (c_hi >= c_lo)
        & (r_hi >= r_lo)
    )
    inv = 1.0 / jnp.where(ok, det, 1.0)
    edge = (*a0, *a1, *(a0[k] + a1[k] + a2[k] for k in range(3)))
    edge = tuple(e * inv for e in edge)
    box = (r_lo, c_lo, r_hi - r_lo + 1, c_hi - c_lo + 1)
    box = tuple(jnp.where(ok, x, 0.0).astype(jnp.int32) for x in box)
    return edge, box, ok


def render_depth(
    triangles: jax.Array,
    valid: jax.Array,
    pose: jax.Array,
    camera: Camera = Camera(),
    settings: RenderSettings = RenderSettings(),
    origin: jax.Array | Sequence[int] = (0, 0),
    size: tuple[int, int] | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Exact first-hit depth image of a triangle scene (occlusion-aware; see the module doc).

    Args:
      triangles: (n_faces, 3, 3) scene faces in WCS [m] (`Mesh.triangles`, `scene_triangles`).
      valid: (n_faces,) bool, faces to draw.
      pose: (4, 4) camera-to-world transform (OpenCV axes, see `look_at`).
      camera: intrinsics and clip range (static metadata; its noise is not used here).
      settings: rasteriser budget (static).
      origin: (2,) int (row0, col0) of the window's top-left pixel in the sensor image (traced).
      size: (h, w) of the window [pixels] (static); None renders the whole sensor image.
    Returns:
      depth: (h, w) CCS z of the first hit [m], 0 where the nearest surface is not within
        [near, far].
      overflow: () bool, faces were dropped because the tile budget ran out.
    """
    return _render_depth_jit(
        jnp.asarray(triangles, jnp.float32),
        jnp.asarray(valid, bool),
        jnp.asarray(pose, jnp.float32),
        jnp.asarray(origin, jnp.int32),
        camera,
        settings,
        _window(camera, size),
    )


def _render_depth(triangles, valid, pose, origin, camera, settings, size):
    """`render_depth` on normalised arguments (origin an int32 array, size a tuple)."""
    h, w = size
    edge, box, ok = _face_tables(triangles, valid, pose, camera, origin, size)
    b = settings.block_size
    first_row, first_col, n_rows, n_cols = box
    tiles_x = (n_cols + b - 1) // b
    tiles = jnp.where(ok, tiles_x * ((n_rows + b - 1) // b), 0)
    starts = jnp.cumsum(tiles) - tiles
    total = starts[-1] + tiles[-1]

    # Tile j belongs to the last face whose first tile is at or before j: mark each face's first
    # tile with its index and take a running max (faces without tiles share their start with the
    # next face and lose to it). A scan, ~5× faster on CPU than a binary search per tile.
    j = jnp.arange(settings.max_blocks, dtype=jnp.int32)
    marks = (
        jnp.zeros(settings.max_blocks, jnp.int32)
        .at[starts]
        .max(jnp.arange(ok.shape[0], dtype=jnp.int32), mode="drop")
    )
    face = jax.lax.associative_scan(jnp.maximum, marks)
    # One gather per (n_faces,) array: several times faster on CPU than gathering table rows.
    local = j - starts[face]
    per_row = jnp.maximum(tiles_x[face], 1)
    used = j < total

    # Pixels of each tile, (n_blocks, b²) relative to the face's box: a row-major b × b block.
    offset = jnp.arange(b * b, dtype=jnp.int32)
    rows = ((local // per_row) * b)[:, None] + offset // b
    cols = ((local % per_row) * b)[:, None] + offset % b
    u, v = cols.astype(jnp.float32), rows.astype(jnp.float32)
    coef = [e[face][:, None] for e in edge]
    w0, w1, inv_depth = (coef[k] * u + coef[k + 1] * v + coef[k + 2] for k in (0, 3, 6))
    w2 = inv_depth - w0 - w1
    tol = -_EDGE_TOL * inv_depth
    hit = (
        (w0 >= tol)
        & (w1 >= tol)
        & (w2 >= tol)
        & (inv_depth >= 1.0 / camera.far)
        & (inv_depth <= 1.0 / min(_CLIP, camera.near))
        & used[:, None]
        & (rows < n_rows[face][:, None])
        & (cols < n_cols[face][:, None])
    )
    pixel = (first_row[face][:, None] + rows) * w + first_col[face][:, None] + cols
    pixel = jnp.where(hit, pixel, h * w)  # out of range: dropped by the scatter
    nearest = (
        jnp.zeros(h * w, jnp.float32).at[pixel.reshape(-1)].max(inv_depth.reshape(-1), mode="drop")
    )
    # The nearest surface decides: nearer than `near`, the pixel reads 0 (see `_CLIP`).
    seen = (nearest > 0) & (nearest <= 1.0 / camera.near)
    depth = jnp.where(seen, 1.0 / jnp.where(seen, nearest, 1.0), 0.0).reshape(h, w)
    return depth, total > settings.max_blocks


_render_depth_jit = jax.jit(_render_depth, static_argnums=(5, 6))


@jax.jit
def add_depth_noise(depth: jax.Array, key: jax.Array, sigma: jax.Array | float) -> jax.Array:
    """Gaussian noise of standard deviation `sigma` [m] on the depth of valid (> 0) pixels.

    The noise is along the depth (CCS z), as a structured-light or stereo sensor's is, so the
    back-projected point moves along its pixel's ray; pixels without a return stay 0.
    """
    noisy = depth + sigma * jax.random.normal(key, depth.shape, depth.dtype)
    return jnp.where(depth > 0, noisy, 0.0)


def depth_to_points(
    depth: jax.Array,
    pose: jax.Array,
    camera: Camera = Camera(),
    origin: jax.Array | Sequence[int] = (0, 0),
) -> tuple[jax.Array, jax.Array]:
    """Back-project a depth image (or a window of one) to a WCS point cloud.

    Args:
      depth: (h, w) CCS z [m], 0 for no return.
      pose: (4, 4) camera-to-world transform.
      camera: intrinsics.
      origin: (2,) (row0, col0) of the window in the sensor image, as passed to `render_depth`.
    Returns:
      points: (h·w, 3) WCS [m], row-major over the image, (0, 0, 0) where invalid;
      valid: (h·w,) bool, depth > 0.
    """
    return _depth_to_points_jit(
        jnp.asarray(depth, jnp.float32),
        jnp.asarray(pose, jnp.float32),
        jnp.asarray(origin, jnp.float32),
        camera,
    )


@jax.jit
def _depth_to_points_jit(depth, pose, origin, camera):
    h, w = depth.shape
    # p_W = t + z R ((u − c_x)/f_x, (v − c_y)/f_y, 1), written per coordinate: as a (h·w, 3) × (3, 3)
    # product it was 20× slower on CPU.
    a = (origin[1] + jnp.arange(w, dtype=jnp.float32) - camera.cx) / camera.fx
    b = (origin[0] + jnp.arange(h, dtype=jnp.float32) - camera.cy) / camera.fy
    rotation, translation = pose[:3, :3], pose[:3, 3]
    valid = depth > 0
    coordinates = [
        jnp.where(
            valid,
            depth * (rotation[k, 0] * a[None, :] + rotation[k, 1] * b[:, None] + rotation[k, 2])
            + translation[k],
            0.0,
        )
        for k in range(3)
    ]
    return jnp.stack(coordinates, axis=-1).reshape(-1, 3), valid.reshape(-1)


def observe(
    triangles: jax.Array,
    valid: jax.Array,
    pose: jax.Array,
    key: jax.Array,
    camera: Camera = Camera(),
    settings: RenderSettings = RenderSettings(),
    origin: jax.Array | Sequence[int] = (0, 0),
    size: tuple[int, int] | None = None,
) -> Observation:
    """Render, add the camera's depth noise (σ = `camera.noise`) and back-project: one view.

    Arguments as for `render_depth`; `key` is the PRNG key of the noise. A composition of the
    jitted stages (so it shares their compiles); it traces as a whole under an outer `jax.jit`.
    The noise level is traced: every σ runs the same compiled programs.
    """
    depth, overflow = render_depth(triangles, valid, pose, camera, settings, origin, size)
    depth = add_depth_noise(depth, key, camera.noise)
    points, mask = depth_to_points(depth, pose, camera, origin)
    return Observation(depth=depth, points=points, valid=mask, overflow=overflow)

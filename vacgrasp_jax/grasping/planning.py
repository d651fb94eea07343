"""Depth in, grasps out: ranked vacuum grasps from one depth image and a trained network.

`plan_grasps(depth, intrinsics, predictor)` is what a grasping policy calls at every control step
(paper VI: candidate patches sampled from the cloud, the approach from the average surface normal,
the quality predicted, the best pose chosen). Its stages, each one jitted program of fixed shapes:

  1. cloud:      the depth image (H, W) [m], 0 = no return, back-projected (`camera.depth_to_points`)
                 with a normal per pixel: the cross product of the central differences of its four
                 neighbours (none across a depth edge, a jump of more than `EDGE_SLOPE` pixel
                 spacings; none on the border), unnormalised, so it weighs by surface area;
  2. candidates: `n_candidates` pixels with a normal (and in `mask`), drawn uniformly without
                 replacement (a Gumbel top-k: fixed shapes whatever the image);
  3. approaches: SE(2) the camera's viewing axis, top-down for a camera that looks straight down;
                 SE(3) minus the mean normal of the cloud points within r_G of the contact point
                 (noise in depth is zero-mean in each difference, so it averages out of the mean);
                 the GCS frame is `geometry.frame_from_approach` at roll 0; the contact point
                 is the pixel's point moved onto the mean plane of the cloud within
                 `CONTACT_RADIUS` (5 mm) of it, so one pixel's depth noise does not place it;
  4. patches:    `observation.patches_from_depth`, the patch builder of dataset synthesis, in windows
                 that hold the pad's band box (`footprint_window(whole_band=True)`, sized at the
                 image's nearest depth), which equals binning the whole cloud;
  5. predict:    q̂ from the predictor, in batches of `batch_size` (the last one padded);
  6. rank:       the grasps sorted by q̂, and a per-pixel quality map for figures: each pixel of the
                 candidate mask gets the q̂ of the candidate nearest to it in the image.

Frames. Without `camera_pose` everything is in the camera frame (OpenCV: x right, y down in the
image, z along the viewing axis, away from the camera) [m], and the camera is taken to look
straight down at the table: GCS frames are built in the table frame of such a camera (x = image
right, y = image up, z = towards the camera, the pose `DOWN_LOOKING_POSE`), where roll 0 is the
top-down frame of synthesis; the SE(2) approach is (0, 0, 1). With `camera_pose` (the 4 × 4
camera-to-world transform) everything is in the world frame, and the SE(2) approach is still the
viewing axis (world −z for a camera that looks straight down).

Compiles: the programs depend on the image size, `n_candidates`, `batch_size`, the gripper and
the window sizes. The windows follow the image's nearest depth, rounded down to a power of
2^(1/4) (or `min_depth` when given), so calls on similar scenes reuse one set of programs; the
SE(2)/SE(3) switch and the camera pose are traced.
"""

from __future__ import annotations

import functools
import math
import numbers
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from vacgrasp_jax._deprecation import rename_fields
from vacgrasp_jax.errors import VacgraspError
from vacgrasp_jax.geometry import frame_from_approach, map_chunks, normalize
from vacgrasp_jax.types import Gripper
from vacgrasp_jax.world.camera import Camera, depth_to_points
from vacgrasp_jax.world.observation import footprint_window, patches_from_depth, reach_window

__all__ = [
    "DOWN_LOOKING_POSE",
    "DepthImageError",
    "GraspPlan",
    "plan_grasps",
    "read_depth_image",
]

MODES = ("se2", "se3")
# A neighbour more than this many pixel spacings (depth / focal length) nearer or farther than a
# pixel is across a depth edge (a surface steeper than atan(6) ≈ 80° to the view ray): no normal.
EDGE_SLOPE = 6.0
# Camera-to-world pose of a camera looking straight down at the table (`camera.look_at` from
# above): image right = world x, image down = world −y, viewing axis = world −z.
DOWN_LOOKING_POSE = np.diag([1.0, -1.0, -1.0, 1.0]).astype(np.float32)
# Radius of the neighbourhood whose mean plane places a candidate's contact point [m] (see
# `_approach`): small against r_v, so curvature moves the plane by ~ρ²/4R (0.2 mm at R = 3 cm).
CONTACT_RADIUS = 0.005
# Candidates per chunk of the window stages (memory: chunk × window pixels).
_CHUNK = 16


class DepthImageError(VacgraspError, ValueError):
    """A depth image that cannot be used (missing, wrong format, shape or type, no valid pixel)."""


@struct.dataclass
class GraspPlan:
    """Ranked grasps of one depth image (`plan_grasps`): n_candidates rows, best first, the rows
    with `valid` False (fewer candidate pixels than asked for) last.

    Attributes:
      centers: (n, 3) contact points [m], in `frame`.
      approaches: (n, 3) unit approach directions (into the surface), in `frame`.
      frames: (n, 3, 3) GCS axes as rows, in `frame` (the patches' frames; x is roll 0).
      scores: (n,) q̂ ∈ (0, 1) (or the `scorer`'s value); −inf where not valid.
      pixels: (n, 2) int32 (row, column) of each contact point in the image.
      valid: (n,) bool, a real candidate.
      patches: (n, 3, 24, 24) the network's inputs [m].
      quality_map: (H, W) float32, the q̂ of the nearest candidate at each pixel candidates could
        be drawn from; NaN elsewhere.
      frame: "camera" (no camera pose given) or "world".
      mode: "se2" or "se3".
      seconds: ((stage, seconds), …): wall time of each stage of this call, compiles included.
    """

    centers: jax.Array
    approaches: jax.Array
    frames: jax.Array
    scores: jax.Array
    pixels: jax.Array
    valid: jax.Array
    patches: jax.Array
    quality_map: jax.Array
    frame: str = struct.field(pytree_node=False, default="camera")
    mode: str = struct.field(pytree_node=False, default="se2")
    seconds: tuple[tuple[str, float], ...] = struct.field(pytree_node=False, default=())

    @property
    def n_valid(self) -> int:
        return int(np.sum(np.asarray(self.valid)))

    def to_records(self) -> list[dict[str, Any]]:
        """The valid grasps, best first, as JSON data: rank (1 = best), q_hat, point [m],
        approach (unit), pixel (row, column), in `frame`."""
        host = jax.device_get(self)
        return [
            {
                "rank": int(i) + 1,
                "q_hat": float(host.scores[i]),
                "point": [float(x) for x in host.centers[i]],
                "approach": [float(x) for x in host.approaches[i]],
                "pixel": [int(x) for x in host.pixels[i]],
            }
            for i in np.flatnonzero(host.valid)
        ]

    def timings(self) -> dict[str, float]:
        """{stage: seconds} of the call that made the plan, and "total"."""
        times = dict(self.seconds)
        times["total"] = sum(times.values())
        return times


rename_fields(GraspPlan, points="centers", quality="scores")


# ---------------------------------------------------------------------------------------------------
# Reading depth images.


def read_depth_image(path: str | Path) -> np.ndarray:
    """A depth image as (H, W) float32 metres, 0 = no return.

    Accepts a single-channel 16-bit PNG in millimetres (0 = no return, as RealSense and Kinect
    tools save them) or a `.npy` of floats in metres (non-finite values read as no return).

    Raises:
      DepthImageError: one line: the file is missing or unreadable, of another format, not 2-D,
        of the wrong type (8-bit or colour PNG, integer `.npy`), negative, or has no valid pixel.
    """
    path = Path(path)
    if not path.exists():
        raise DepthImageError(f"{path}: file not found")
    if path.is_dir():
        raise DepthImageError(f"{path}: is a folder, not a depth image")
    suffix = path.suffix.lower()
    if suffix == ".png":
        depth = _read_png(path)
    elif suffix == ".npy":
        depth = _read_npy(path)
    else:
        raise DepthImageError(
            f"{path}: unsupported depth image {suffix or 'without a suffix'} (expected a 16-bit "
            ".png in millimetres or a .npy in metres)"
        )
    if not np.any(depth > 0):
        raise DepthImageError(f"{path}: no valid depth (every pixel is 0 or not finite)")
    return depth


def _read_png(path: Path) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as image:
            mode = image.mode
            pixels = np.asarray(image)
    except (OSError, UnidentifiedImageError, ValueError) as error:
        raise DepthImageError(f"{path}: unreadable PNG ({error})") from None
    if mode not in ("I;16", "I;16B", "I;16L", "I"):
        raise DepthImageError(
            f"{path}: expected a single-channel 16-bit PNG (depth in millimetres), got PIL mode "
            f"{mode!r}{' (8-bit)' if mode in ('L', 'P') else ''}"
        )
    if pixels.ndim != 2:
        raise DepthImageError(f"{path}: expected a 2-D depth image, got shape {pixels.shape}")
    if pixels.min() < 0 or pixels.max() > 65535:
        raise DepthImageError(f"{path}: values outside the 16-bit range")
    return pixels.astype(np.float32) / 1000.0


def _read_npy(path: Path) -> np.ndarray:
    try:
        array = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as error:
        raise DepthImageError(f"{path}: unreadable .npy ({error})") from None
    if array.ndim != 2:
        raise DepthImageError(f"{path}: expected a 2-D depth image, got shape {array.shape}")
    if not np.issubdtype(array.dtype, np.floating):
        raise DepthImageError(
            f"{path}: expected float depth in metres, got dtype {array.dtype} (a 16-bit PNG "
            "holds millimetres)"
        )
    array = np.where(np.isfinite(array), array, 0.0)
    if np.any(array < 0):
        raise DepthImageError(f"{path}: negative depth values")
    return array.astype(np.float32)


# ---------------------------------------------------------------------------------------------------
# The stages (jitted, fixed shapes).


@jax.jit
def _cloud(depth, pose, camera):
    """Points (H, W, 3) in the frame of `pose`, their validity, and per-pixel normals (H, W, 3),
    unnormalised, towards the camera, with `has_normal` (H, W)."""
    h, w = depth.shape
    points, valid = depth_to_points(depth, pose, camera)
    points, valid = points.reshape(h, w, 3), valid.reshape(h, w)
    centre = depth[1:-1, 1:-1]
    # Seen from the camera the image's right and down directions turn like x and y of the camera
    # frame, so down × right points towards the camera on any surface the camera sees.
    right = points[1:-1, 2:] - points[1:-1, :-2]
    down = points[2:, 1:-1] - points[:-2, 1:-1]
    normal = jnp.cross(down, right)
    spacing = EDGE_SLOPE * centre / min(camera.fx, camera.fy)
    neighbours = [depth[1:-1, 2:], depth[1:-1, :-2], depth[2:, 1:-1], depth[:-2, 1:-1]]
    smooth = valid[1:-1, 1:-1]
    for other in neighbours:
        smooth &= (other > 0) & (jnp.abs(other - centre) <= spacing)
    smooth &= jnp.sum(normal * normal, axis=-1) > 0
    normal = jnp.pad(jnp.where(smooth[..., None], normal, 0.0), ((1, 1), (1, 1), (0, 0)))
    return points, valid, normal, jnp.pad(smooth, 1)


@functools.partial(jax.jit, static_argnames=("n",))
def _sample(key, has_normal, mask, n):
    """`n` distinct pixel indices drawn uniformly from the pixels with a normal in `mask` (both
    (H, W)), which of them are real, and those pixels (H, W)."""
    allowed = has_normal & mask
    flat = allowed.reshape(-1)
    score = jnp.where(flat, jax.random.gumbel(key, flat.shape), -jnp.inf)
    top, index = jax.lax.top_k(score, n)
    return index.astype(jnp.int32), jnp.isfinite(top), allowed


@functools.partial(jax.jit, static_argnames=("gripper", "window"))
def _approach(points, normal, has_normal, index, se3, pose, gripper, window):
    """Contact points (n, 3), approaches (n, 3) and GCS frames (n, 3, 3) of candidate pixels."""
    h_img, w_img = has_normal.shape
    centers = points.reshape(-1, 3)[index]
    rows, cols = index // w_img, index % w_img
    axis = pose[:3, 2]  # the viewing axis
    h, w = window
    pad = ((h // 2, h // 2), (w // 2, w // 2))
    padded_points = jnp.pad(points, (*pad, (0, 0)))
    padded_normal = jnp.pad(normal, (*pad, (0, 0)))
    padded_ok = jnp.pad(has_normal, pad)
    radius2 = gripper.pad_radius**2

    def neighbourhood(c, row, col):
        p = jax.lax.dynamic_slice(padded_points, (row, col, 0), (h, w, 3))
        n = jax.lax.dynamic_slice(padded_normal, (row, col, 0), (h, w, 3))
        ok = jax.lax.dynamic_slice(padded_ok, (row, col), (h, w))
        d2 = jnp.sum((p - c) ** 2, axis=-1)
        near = ok & (d2 <= radius2)
        close = ok & (d2 <= CONTACT_RADIUS**2)
        return (
            jnp.sum(jnp.where(near[..., None], n, 0.0), axis=(0, 1)),
            jnp.sum(jnp.where(close[..., None], n, 0.0), axis=(0, 1)),
            jnp.sum(jnp.where(close[..., None], p - c, 0.0), axis=(0, 1)),
            jnp.sum(close),
        )

    def chunk(grasps):
        return jax.vmap(neighbourhood)(*grasps)

    total, local, offset, count = map_chunks(chunk, (centers, rows, cols), _CHUNK)
    surface = -normalize(total)
    found = jnp.sum(surface * surface, axis=-1, keepdims=True) > 0
    approaches = jnp.where(se3 & found, surface, axis)
    frames = jax.vmap(frame_from_approach)(approaches)
    # The contact: the pixel's point moved onto the mean plane (mean point, mean normal) of the
    # cloud within CONTACT_RADIUS, so the noise of the one pixel drawn does not set the contact's
    # depth (σ_C / √n along the normal, n ≈ 15–20 points at 2 mm per pixel). Within a pixel or
    # two of a crease the plane leans over it: up to 0.8 mm off a noise-free box's edge.
    unit = normalize(local)
    mean = offset / jnp.maximum(count, 1)[:, None]
    contacts = centers + jnp.sum(mean * unit, axis=-1, keepdims=True) * unit
    return contacts, approaches, frames


@functools.partial(jax.jit, static_argnames=("stride",))
def _rank(quality, valid, index, centers, approaches, frames, patches, allowed, to_out, stride):
    """Everything sorted by q̂ (best first, invalid rows last), in the output frame (rotation
    `to_out`), and the quality map (H, W)."""
    h, w = allowed.shape
    q = jnp.where(valid, quality, -jnp.inf)
    order = jnp.argsort(-q, stable=True)
    rows, cols = index // w, index % w
    # The map on a grid of every `stride`-th pixel, each cell the q̂ of its nearest candidate.
    grid_r = jnp.arange(0, h, stride)[:, None, None]
    grid_c = jnp.arange(0, w, stride)[None, :, None]
    d2 = (grid_r - rows) ** 2 + (grid_c - cols) ** 2
    nearest = jnp.argmin(jnp.where(valid, d2, jnp.iinfo(jnp.int32).max), axis=-1)
    coarse = q[nearest]
    full = coarse[jnp.arange(h) // stride][:, jnp.arange(w) // stride]
    quality_map = jnp.where(allowed & jnp.any(valid), full, jnp.nan)
    return (
        (centers @ to_out.T)[order],
        (approaches @ to_out.T)[order],
        (frames @ to_out.T)[order],
        q[order],
        jnp.stack([rows, cols], axis=-1)[order].astype(jnp.int32),
        valid[order],
        patches[order],
        quality_map.astype(jnp.float32),
    )


def capped_window(window: tuple[int, int], camera: Camera) -> tuple[int, int]:
    """`window` (rows, columns) no larger than it can be useful: a window of 2 H + 1 rows about
    any pixel of the image already holds the whole image."""
    return min(window[0], 2 * camera.height + 1), min(window[1], 2 * camera.width + 1)


# ---------------------------------------------------------------------------------------------------
# The planner.


def host_depth(depth, who: str) -> np.ndarray:
    """The depth image as float32 on the host, non-finite pixels 0; a one-line ValueError
    (prefixed `who`) when it is not (H, W), negative or without a valid pixel. Checked on the host:
    a 640 × 480 image is a 1.2 MB copy and no eager device ops to compile."""
    host = np.asarray(depth, np.float32)
    if host.ndim != 2 or min(host.shape) < 3:
        raise ValueError(f"{who}: depth must be an (H, W) image, got shape {host.shape}")
    host = np.where(np.isfinite(host), host, 0.0).astype(np.float32)
    if np.any(host < 0):
        raise ValueError(f"{who}: negative depth values")
    if not np.any(host > 0):
        raise ValueError(f"{who}: no valid depth (every pixel is 0 or not finite)")
    return host


def camera_of(
    intrinsics: Camera | Sequence[float], shape: tuple[int, int], who: str = "plan_grasps"
) -> Camera:
    """The noiseless camera of a depth image of `shape` from a `Camera` or fx, fy, cx, cy; a
    one-line ValueError (prefixed `who`) for intrinsics that do not fit the image."""
    h, w = shape
    if isinstance(intrinsics, Camera):
        if (intrinsics.height, intrinsics.width) != (h, w):
            raise ValueError(
                f"{who}: the camera is {intrinsics.width} × {intrinsics.height}, the depth "
                f"image {w} × {h}"
            )
        return intrinsics.replace(noise=0.0)
    values = [float(v) for v in intrinsics]
    if len(values) != 4:
        raise ValueError(f"{who}: intrinsics are fx, fy, cx, cy; got {len(values)} values")
    fx, fy, cx, cy = values
    if not all(math.isfinite(v) for v in values) or fx <= 0 or fy <= 0:
        raise ValueError(f"{who}: invalid intrinsics {values} (fx, fy > 0, all finite)")
    return Camera(width=w, height=h, fx=fx, fy=fy, cx=cx, cy=cy, noise=0.0)


def depth_bucket(depth: float) -> float:
    """`depth` rounded down to a power of 2^(1/4) (few distinct window sizes, few compiles)."""
    return 2.0 ** (math.floor(4.0 * math.log2(depth)) / 4.0)


def plan_grasps(
    depth: jax.Array | np.ndarray,
    intrinsics: Camera | Sequence[float],
    predictor: Any = None,
    *,
    scorer: Callable[[jax.Array, jax.Array, jax.Array], Any] | None = None,
    n_candidates: int = 256,
    mode: str = "se2",
    seed: int | jax.Array = 0,
    camera_pose: jax.Array | np.ndarray | None = None,
    mask: jax.Array | np.ndarray | None = None,
    gripper: Gripper = Gripper(),
    batch_size: int = 256,
    min_depth: float | None = None,
    map_stride: int = 4,
) -> GraspPlan:
    """Ranked grasps of a depth image (see the module doc for the stages and frames).

    Args:
      depth: (H, W) depth along the viewing axis [m]; 0 or non-finite = no return.
      intrinsics: (fx, fy, cx, cy) [pixels] (pixel centres at integer coordinates), or a `Camera`
        of the image's size.
      predictor: a `checkpoint.Predictor` (`load_model(run_dir)`), or any function from
        (B, 3, 24, 24) patches to (B,) q̂.
      scorer: instead of `predictor`, a function of all candidates at once, (points (n, 3),
        approaches (n, 3), patches (n, 3, 24, 24)) in the pose's frame -> (n,) scores (an
        analytic model such as Dex-Net 3.0's, or the simulator on known meshes); its time is the
        "predict" stage.
      n_candidates: contact points drawn from the image (fewer when fewer pixels qualify).
      mode: "se2" (approach along the viewing axis) or "se3" (minus the mean surface normal
        within r_G).
      seed: an int, or a PRNG key, for the candidate draw.
      camera_pose: (4, 4) camera-to-world transform; None: results in the camera frame.
      mask: (H, W) bool, pixels candidates may be drawn from (e.g. objects, not the table).
      gripper: r_G and H of the patches (the network's training gripper).
      batch_size: patches per forward pass (fixed: one compile).
      min_depth: nearest depth the windows must serve [m]; None: the image's nearest return
        (rounded down to a power of 2^(1/4)).
      map_stride: the quality map is computed every `map_stride` pixels, then repeated.
    Returns:
      `GraspPlan`, `seconds` holding the wall time of each stage.
    Raises:
      ValueError: one line, for a depth image that is not 2-D, negative or has no valid pixel,
        invalid intrinsics, mode, counts or mask.
    """
    if mode not in MODES:
        raise ValueError(f"plan_grasps: mode must be 'se2' or 'se3', got {mode!r}")
    if (predictor is None) == (scorer is None):
        raise ValueError("plan_grasps: give exactly one of predictor and scorer")
    for name, value in (
        ("n_candidates", n_candidates),
        ("batch_size", batch_size),
        ("map_stride", map_stride),
    ):
        if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
            raise ValueError(f"plan_grasps: {name} must be a positive integer, got {value!r}")
    n_candidates, batch_size, map_stride = int(n_candidates), int(batch_size), int(map_stride)
    times: list[tuple[str, float]] = []
    clock = time.perf_counter()

    def lap(stage: str, *results: Any) -> None:
        nonlocal clock
        jax.block_until_ready(results)
        now = time.perf_counter()
        times.append((stage, now - clock))
        clock = now

    host = host_depth(depth, "plan_grasps")
    nearest = float(host[host > 0].min())
    camera = camera_of(intrinsics, host.shape)
    frame = "camera" if camera_pose is None else "world"
    pose = np.asarray(DOWN_LOOKING_POSE if camera_pose is None else camera_pose, np.float32)
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        raise ValueError(f"plan_grasps: camera_pose must be a finite (4, 4), got {pose.shape}")
    to_out = pose[:3, :3].T if camera_pose is None else np.eye(3, dtype=np.float32)
    mask = np.ones(host.shape, bool) if mask is None else np.asarray(mask, bool)
    if mask.shape != host.shape:
        raise ValueError(f"plan_grasps: mask is {mask.shape}, the depth image {host.shape}")
    depth = jnp.asarray(host)
    if min_depth is None:
        min_depth = depth_bucket(nearest)
    elif not (min_depth > 0 and math.isfinite(min_depth)):
        raise ValueError(f"plan_grasps: min_depth must be positive, got {min_depth!r}")
    patch_window = capped_window(
        footprint_window(camera, gripper, min_depth, whole_band=True), camera
    )
    disc_window = capped_window(reach_window(camera, gripper.pad_radius, min_depth), camera)
    key = jax.random.key(int(seed)) if isinstance(seed, numbers.Integral) else seed
    lap("inputs", depth)

    points, _, normal, has_normal = _cloud(depth, pose, camera)
    lap("cloud", points, normal)

    index, valid, allowed = _sample(key, has_normal, mask, n_candidates)
    lap("candidates", index)

    se3 = np.asarray(mode == "se3")
    centers, approaches, frames = _approach(
        points, normal, has_normal, index, se3, pose, gripper, disc_window
    )
    lap("approach", approaches)

    patches = patches_from_depth(depth, pose, centers, frames, camera, gripper, patch_window)
    lap("patches", patches)

    if scorer is not None:
        quality = jnp.reshape(jnp.asarray(scorer(centers, approaches, patches)), (-1,))
        quality = quality.astype(jnp.float32)
    else:
        from vacgrasp_jax.learn.checkpoint import predict_batched

        predict: Callable = getattr(predictor, "predict", predictor)
        quality = jnp.asarray(predict_batched(predict, patches, batch_size))
    lap("predict", quality)

    ranked = _rank(
        quality, valid, index, centers, approaches, frames, patches, allowed, to_out, map_stride
    )
    lap("rank", ranked)
    return GraspPlan(*ranked, frame=frame, mode=mode, seconds=tuple(times))

"""Depth patches: a point cloud binned into a 24 × 24 grid over the pad's footprint (paper IV-G).

`patch_from_points` is the one function that turns points into the network's input, for dataset
synthesis (rendered clouds, `camera.observe`) and for closed-loop grasping (real or simulated
camera clouds) alike: the sim-to-real contract.

For one grasp (contact point c, frame rows = GCS axes in WCS):

  1. Points move into the gripper frame (GCS): origin c, +z the approach (into the object).
  2. Points over the footprint, |x| ≤ r_G and |y| ≤ r_G, are binned into a `PATCH_SIZE` ×
     `PATCH_SIZE` grid of square cells of side 2 r_G / `PATCH_SIZE`. The patch is indexed
     `patch[channel, row, column]`: channels (x, y, z) in GCS [m]; row = y cell index and column =
     x cell index, both counted from −r_G upwards, so cell (i, j) covers
     x ∈ [−r_G + j s, −r_G + (j + 1) s), y ∈ [−r_G + i s, −r_G + (i + 1) s), s = 2 r_G / 24
     (x = r_G or y = r_G falls into the last cell). Drawn with `imshow` the image's x axis is the
     pad's x axis (the grasp's roll), its y axis points down the image.
  3. Each cell holds the mean x, y and z of its points; z is the depth along the approach, the
     channel the network reads.

The band: pad points move along the approach at most H = `band_height` from the contact point
(restriction (2); `projection` anchors the band at the pad centre's surface hit, which is c when c
lies on the surface). Points deeper than that (z > H) cannot be touched and are ignored. Points in
front of the band (z < −H: something between the gripper and the contact point) are kept with z
clipped to −H, so an obstacle over the pad shows as the nearest value a patch can hold instead of
vanishing. Non-finite points are ignored, whatever `valid` says.

Fill value: a cell with no points reads z = H ("nothing within the pad's reach", the same as a
surface at the far edge of the band) and x, y = the cell's centre, so the x and y channels always
hold the grid and an empty patch is a fixed, documented array (`empty_patch`).

Everything has static shapes and no Python loops over points (one scatter-add per channel), so
the function jits and vmaps over grasps; `patches_from_points` is the faster batched call.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from vacgrasp_jax.geometry import to_grasp_frames
from vacgrasp_jax.types import PATCH_SIZE, Gripper

__all__ = [
    "PATCH_SIZE",
    "cell_centers",
    "empty_patch",
    "patch_from_points",
    "patches_from_points",
    "rotate_patches",
    "soft_patches_from_points",
]

# `soft_patches_from_points`: the surrogate's band edge fades out over this depth [m].
_BAND_FADE = 1e-3


def cell_centers(gripper: Gripper = Gripper()) -> np.ndarray:
    """(PATCH_SIZE,) GCS coordinate of the cell centres along x (columns) and y (rows) [m]."""
    step = 2.0 * gripper.pad_radius / PATCH_SIZE
    return (-gripper.pad_radius + step * (np.arange(PATCH_SIZE) + 0.5)).astype(np.float32)


def empty_patch(gripper: Gripper = Gripper()) -> np.ndarray:
    """(3, PATCH_SIZE, PATCH_SIZE) patch with no points: x, y the cell centres, z = H."""
    centers = cell_centers(gripper)
    x = np.broadcast_to(centers[None, :], (PATCH_SIZE, PATCH_SIZE))
    y = np.broadcast_to(centers[:, None], (PATCH_SIZE, PATCH_SIZE))
    z = np.full((PATCH_SIZE, PATCH_SIZE), gripper.band_height, np.float32)
    return np.stack([x, y, z]).astype(np.float32)


def _binned(points, valid, centers, frames, gripper) -> jax.Array:
    """Patches (B, 3, 24, 24) of grasps `centers` (B, 3), `frames` (B, 3, 3) on one cloud
    `points` (n, 3) shared by all, or one cloud per grasp (B, n, 3), with `valid` to match.

    Batched by hand, with one flat scatter-add per channel: under `vmap` the sums became
    (n, 4)-shaped scatters whose arithmetic XLA CPU did not vectorise (3× slower).
    """
    r, h = gripper.pad_radius, gripper.band_height
    n_cells = PATCH_SIZE * PATCH_SIZE
    points = jnp.asarray(points, jnp.float32)
    frames = jnp.asarray(frames, jnp.float32)
    centers = jnp.asarray(centers, jnp.float32)
    b = centers.shape[0]
    x, y, z = to_grasp_frames(centers, frames, *(points[..., k] for k in range(3)))
    inside = valid & (jnp.abs(x) <= r) & (jnp.abs(y) <= r) & (z <= h)
    scale = PATCH_SIZE / (2.0 * r)
    col = jnp.clip(jnp.floor((x + r) * scale), 0, PATCH_SIZE - 1).astype(jnp.int32)
    row = jnp.clip(jnp.floor((y + r) * scale), 0, PATCH_SIZE - 1).astype(jnp.int32)
    first = n_cells * jnp.arange(b, dtype=jnp.int32)[:, None]
    cell = jnp.where(inside, first + row * PATCH_SIZE + col, b * n_cells).reshape(
        -1
    )  # b·cells: dropped
    values = jnp.stack([x, y, jnp.maximum(z, -h), jnp.ones_like(x)], axis=-1).reshape(-1, 4)
    sums = jnp.zeros((b * n_cells, 4), jnp.float32).at[cell].add(values, mode="drop")
    sums = sums.reshape(b, n_cells, 4)
    count = sums[..., 3]
    mean = jnp.moveaxis(sums[..., :3], 2, 1) / jnp.maximum(count, 1.0)[:, None]  # (B, 3, cells)
    fill = jnp.asarray(empty_patch(gripper).reshape(3, n_cells))
    patch = jnp.where(count[:, None] > 0, mean, fill)
    return patch.reshape(b, 3, PATCH_SIZE, PATCH_SIZE)


def patch_from_points(
    points: jax.Array,
    valid: jax.Array,
    center: jax.Array,
    frame: jax.Array,
    gripper: Gripper = Gripper(),
) -> jax.Array:
    """The (3, 24, 24) depth patch of one grasp (see the module doc for cells, band and fill).

    Args:
      points: (n_points, 3) point cloud in WCS [m] (e.g. `Observation.points`).
      valid: (n_points,) bool, points to use.
      center: (3,) contact point c, the GCS origin, in WCS [m].
      frame: (3, 3) rows are the GCS x, y, z axes in WCS (`geometry.frame_from_approach`).
      gripper: sets r_G (the footprint) and H (the band).
    Returns:
      (3, PATCH_SIZE, PATCH_SIZE) float32: mean GCS x, y, z [m] per cell, [channel, row=y, col=x].
    """
    center = jnp.asarray(center, jnp.float32)
    return _binned(points, valid, center[None], jnp.asarray(frame)[None], gripper)[0]


@functools.partial(jax.jit, static_argnames=("gripper",))
def patches_from_points(
    points: jax.Array,
    valid: jax.Array,
    centers: jax.Array,
    frames: jax.Array,
    gripper: Gripper = Gripper(),
) -> jax.Array:
    """Patches of many grasps: `patch_from_points` for each (center, frame), batched.

    Args:
      points: (n_points, 3) one WCS cloud for every grasp, or (n_grasps, n_points, 3) one cloud
        per grasp [m]; valid: (n_points,) or (n_grasps, n_points) bool, to match.
      centers: (n_grasps, 3) contact points [m]; frames: (n_grasps, 3, 3) GCS axes (rows).
    Returns:
      (n_grasps, 3, PATCH_SIZE, PATCH_SIZE).
    """
    return _binned(points, valid, centers, frames, gripper)


def soft_patches_from_points(
    points: jax.Array,
    valid: jax.Array,
    centers: jax.Array,
    frames: jax.Array,
    gripper: Gripper = Gripper(),
    fill_weight: float = 0.1,
    straight_through: bool = True,
) -> jax.Array:
    """Patches whose values are the hard binning's and whose gradient is a soft binning's.

    The cell means of `patches_from_points` are piecewise smooth in the grasp frame: they follow
    the points of a cell as the frame turns or slides, but a point that crosses into another cell
    changes the patch by a jump the gradient never sees, so a lateral slide of the contact point
    has almost no gradient. The surrogate splats each point bilinearly onto the four nearest cell
    centres and blends each cell towards the fill value with a pseudo-weight `fill_weight`
    (a cell's weight is about one per point), so cells fill and empty smoothly; points fade out
    over the last millimetre past the band's far edge. The result is
    `hard + (soft − stop_gradient(soft))`: exactly the network's input in value (the straight-through
    estimator), with the smooth surrogate's derivative; `straight_through=False` returns the
    surrogate itself (its values are smoothed). Arguments as `patches_from_points`.
    """
    r, h = gripper.pad_radius, gripper.band_height
    n_cells = PATCH_SIZE * PATCH_SIZE
    points, frames, centers = jnp.asarray(points), jnp.asarray(frames), jnp.asarray(centers)
    b = centers.shape[0]
    x, y, z = to_grasp_frames(centers, frames, *(points[..., k] for k in range(3)))
    # The band's far edge fades over `_BAND_FADE` (a point that crosses it moves the patch
    # smoothly); the hard binning's edge is sharp.
    fade = jnp.clip((h + _BAND_FADE - z) / _BAND_FADE, 0.0, 1.0)
    use = valid & (z <= h + _BAND_FADE) & jnp.isfinite(x) & jnp.isfinite(y) & jnp.isfinite(z)
    scale = PATCH_SIZE / (2.0 * r)
    u, v = (x + r) * scale - 0.5, (y + r) * scale - 0.5  # cell-centre coordinates
    u0, v0 = jnp.floor(u), jnp.floor(v)
    tu, tv = u - u0, v - v0
    values = jnp.stack([x, y, jnp.maximum(z, -h), jnp.ones_like(x)], axis=-1)
    first = n_cells * jnp.arange(b, dtype=jnp.int32)[:, None]
    sums = jnp.zeros((b * n_cells + 1, 4), x.dtype)
    for du, dv in ((0, 0), (1, 0), (0, 1), (1, 1)):
        col, row = u0 + du, v0 + dv
        weight = (tu if du else 1.0 - tu) * (tv if dv else 1.0 - tv) * fade
        inside = use & (col >= 0) & (col < PATCH_SIZE) & (row >= 0) & (row < PATCH_SIZE)
        cell = first + (row * PATCH_SIZE + col).astype(jnp.int32)
        cell = jnp.where(inside, cell, b * n_cells).reshape(-1)
        sums = sums.at[cell].add(
            (jnp.where(inside, weight, 0.0)[..., None] * values).reshape(-1, 4)
        )
    sums = sums[:-1].reshape(b, n_cells, 4)
    fill = jnp.asarray(empty_patch(gripper).reshape(3, n_cells))
    soft = (jnp.moveaxis(sums[..., :3], 2, 1) + fill_weight * fill) / (
        sums[..., 3][:, None] + fill_weight
    )
    soft = soft.reshape(b, 3, PATCH_SIZE, PATCH_SIZE)
    if not straight_through:
        return soft
    hard = _binned(points, valid, centers, frames, gripper)
    return jax.lax.stop_gradient(hard) + (soft - jax.lax.stop_gradient(soft))  # exactly hard


def rotate_patches(patches: jax.Array, quarter_turns: jax.Array | int) -> jax.Array:
    """Patches of the same grasps at the roll + k·90° (`frame_from_approach`'s roll), exactly.

    A roll of +90° maps the GCS axes x' = y, y' = −x, so a point at cell (row y, col x) moves to
    (row −x, col y): the image turns a quarter counter-clockwise (`rot90` on the row and column
    axes) and the channels become x' = y, y' = −x. The cells' centres are symmetric about the pad
    centre, so empty cells (filled with their centres, `empty_patch`) map onto empty cells. Under
    the roll-invariant quality (`Gripper.wrench_frame="contact"`) the turned patch keeps its label:
    the augmentation of `train.TrainConfig.augment`.

    Args:
      patches: (..., 3, 24, 24) x, y, z channels.
      quarter_turns: k, an int or an integer array broadcast against the leading axes (one turn
        per patch in a batch (B,)).
    Returns:
      The turned patches, same shape.
    """
    patches = jnp.asarray(patches)
    k = jnp.asarray(quarter_turns) % 4
    turned = [patches]
    for _ in range(3):
        x, y, z = turned[-1][..., 0, :, :], turned[-1][..., 1, :, :], turned[-1][..., 2, :, :]
        turned.append(jnp.rot90(jnp.stack([y, -x, z], axis=-3), 1, axes=(-2, -1)))
    choice = k.reshape(k.shape + (1,) * (patches.ndim - k.ndim))
    return jnp.select([choice == i for i in range(4)], turned)

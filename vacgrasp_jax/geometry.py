"""Frames, safe vector maths, the ray–triangle kernel used by deformation tracking, chunked
batching (`map_chunks`) shared by the stages, and the host-side check of grasps given as arrays
(`check_grasps`)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

# A finite stand-in for "no hit": finite so that gradients through `min`/`where` stay NaN-free.
NO_HIT = 1e3


def safe_norm(x: jax.Array, axis: int = -1, keepdims: bool = False) -> jax.Array:
    """‖x‖ with a zero (not NaN) gradient at x = 0."""
    sq = jnp.sum(x * x, axis=axis, keepdims=keepdims)
    positive = sq > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)


def normalize(x: jax.Array, axis: int = -1) -> jax.Array:
    """x / ‖x‖, and 0 for x = 0, with finite gradients everywhere."""
    n = safe_norm(x, axis=axis, keepdims=True)
    return x / jnp.where(n > 0, n, 1.0)


def frame_from_approach(approach: jax.Array, roll: jax.Array | float = 0.0) -> jax.Array:
    """(3, 3) rotation whose rows are the GCS x, y, z axes in WCS.

    z is the approach direction (into the object). At roll 0 the frame is the top-down frame
    (x = world x, y = −world y, z = −world z) carried to z by the smallest rotation that takes −world
    z to it, then turned by `roll` about z. That frame is smooth in the approach everywhere except
    straight up (z = +world z, an approach from below the table), where every frame field on the
    sphere must break (hairy-ball theorem); there x = world x. (An earlier "least aligned world
    axis" frame switched axes where |z_x| = 0.9 and made the roll jump there.) The quality's default
    wrench frame is fixed by the contact itself, so q does not depend on the roll; the depth patch
    does (its x axis is the roll).
    """
    z = normalize(approach)
    # x = R e_x with R the rotation of −e_z onto z: R e_x = (1 − z_x²/(1 − z_z), −z_x z_y/(1 − z_z), z_x).
    below = 1.0 - z[2]
    regular = below > 1e-6
    inv = 1.0 / jnp.where(regular, below, 1.0)
    x = jnp.where(
        regular,
        jnp.stack([1.0 - z[0] * z[0] * inv, -z[0] * z[1] * inv, z[0]]),
        jnp.array([1.0, 0.0, 0.0], z.dtype),
    )
    x = normalize(x - jnp.dot(x, z) * z)  # exact orthogonality after round-off
    y = jnp.cross(z, x)
    c, s = jnp.cos(roll), jnp.sin(roll)
    return jnp.stack([c * x + s * y, -s * x + c * y, z])


def to_grasp_frames(centers: jax.Array, frames: jax.Array, x, y, z) -> tuple[jax.Array, ...]:
    """WCS coordinates x, y, z ((n,) shared by every grasp, or (B, n)) → the GCS coordinates
    (B, n) of each grasp (centres (B, 3), frames (B, 3, 3), rows the GCS axes): frame (p − c),
    written out per coordinate (as (n, 3) × (3, 3) products or an einsum it was slower on CPU)."""
    x = x - centers[:, 0:1]
    y = y - centers[:, 1:2]
    z = z - centers[:, 2:3]
    f = frames[:, :, :, None]
    return tuple(f[:, i, 0] * x + f[:, i, 1] * y + f[:, i, 2] * z for i in range(3))


def vertical_ray_heights(
    points_xy: jax.Array, triangles: jax.Array, valid: jax.Array, z_min: float, z_max: float
) -> tuple[jax.Array, jax.Array]:
    """First hit of rays cast along +z from (x, y, z_min) up to z_max.

    All rays are parallel to z, so the test is a 2-D point-in-triangle test plus a barycentric
    height — cheaper than Möller–Trumbore and exact for this case. Shared edges count as inside
    for both neighbours so that rays through an edge never slip through.

    Args:
      points_xy: (n_rays, 2) ray positions in the frame of `triangles` [m].
      triangles: (n_tri, 3, 3) triangle vertices in the same frame [m].
      valid: (n_tri,) bool, triangles to consider.
    Returns:
      height: (n_rays,) z of the first hit, NO_HIT where there is none [m].
      hit: (n_rays,) bool.
    """
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]

    def cross2(u, v):
        return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]

    area2 = cross2(b[:, :2] - a[:, :2], c[:, :2] - a[:, :2])  # (n_tri,) twice the signed xy area
    usable = valid & (jnp.abs(area2) > 1e-14)
    inv = 1.0 / jnp.where(usable, area2, 1.0)
    p = points_xy[:, None, :]  # (n_rays, 1, 2)
    wa = cross2(b[None, :, :2] - p, c[None, :, :2] - p) * inv
    wb = cross2(c[None, :, :2] - p, a[None, :, :2] - p) * inv
    wc = 1.0 - wa - wb
    eps = 1e-6
    inside = (wa >= -eps) & (wb >= -eps) & (wc >= -eps) & usable[None, :]
    z = wa * a[None, :, 2] + wb * b[None, :, 2] + wc * c[None, :, 2]
    hit = inside & (z >= z_min) & (z <= z_max)
    height = jnp.min(jnp.where(hit, z, NO_HIT), axis=1)
    return height, jnp.any(hit, axis=1)


def map_chunks(fn, grasps, size: int):
    """`fn` over chunks of `size` grasps, one chunk after another (`lax.map`), then concatenated.

    `grasps` is a pytree of arrays with a leading batch axis; the last chunk is padded by
    repeating the last grasp, and the padding is cut from the result.

    Why chunks under `lax.map` and not one `vmap` over the batch: the kernels' intermediates (the
    projection's lists are sized per chunk, its limit times the chunk's grasps; a patch renderer's
    pixels; Dex-Net's perturbed grasps) would then exist for every grasp at once, so memory would
    grow with B and the working set leave the caches, and each B would compile its own program.
    One chunk at a time keeps memory bounded and one program (per chunk size) serves any B; on
    the quality kernel chunks of 16–128 grasps ran alike (docs/performance.md).
    """
    n = jax.tree.leaves(grasps)[0].shape[0]
    size = min(size, n)
    total = -(-n // size) * size
    grasps = jax.tree.map(
        lambda x: jnp.pad(x, [(0, total - n)] + [(0, 0)] * (x.ndim - 1), mode="edge"), grasps
    )
    chunks = jax.tree.map(lambda x: x.reshape(-1, size, *x.shape[1:]), grasps)
    results = jax.lax.map(fn, chunks)
    return jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:])[:n], results)


def check_grasps(name: str, centers, approaches, *, single: bool = True):
    """Grasps given on the host as contact points and approaches, (3,) each for one grasp (when
    `single`) or (B, 3) each: returned as (B, 3) float32 NumPy arrays, with whether one (3,)
    grasp was given (its results then lose the batch axis). Raises ValueError, one line naming
    `name`, for other shapes, values that are not finite, or a zero approach."""
    centers = np.asarray(centers, np.float32)
    approaches = np.asarray(approaches, np.float32)
    one = single and centers.shape == (3,) and approaches.shape == (3,)
    if one:
        centers, approaches = centers[None], approaches[None]
    if centers.ndim != 2 or centers.shape[-1] != 3 or approaches.shape != centers.shape:
        shapes = "(3,) or (B, 3)" if single else "(N, 3)"
        raise ValueError(
            f"{name}: centers and approaches must both be {shapes}; got {centers.shape} and "
            f"{approaches.shape}"
        )
    if not (np.all(np.isfinite(centers)) and np.all(np.isfinite(approaches))):
        raise ValueError(f"{name}: centers and approaches must be finite")
    if np.any(np.linalg.norm(approaches, axis=-1) < 1e-12):
        raise ValueError(f"{name}: approaches must be non-zero")
    return centers, approaches, one

"""Steps 2–3: deformation tracking — project the pad onto the surface under restrictions (2)–(7).

For one grasp, in the gripper frame (GCS: origin at the contact point, +z the approach):

1. Culling. Faces come in spatially compact clusters of 16 (see `meshes`). Clusters whose bounding
   sphere meets the pad's cylinder (radius r_G, z in [−H, H]) are kept, up to
   `Settings.max_clusters`; per spoke, their faces whose bounding circle meets the spoke's segment
   are kept, up to `Settings.max_spoke_candidates`, and only those are ray cast. The cost per grasp
   is set by these counts, not by the mesh size. Dropping a cluster sets `overflow`.
2. Surface profile. Rays along +z from z = −H, every `profile_step` along each spoke, give the height
   profile h(r) of the first surface hit (only hits with z ≤ H count). Meshes are taken as wound
   outwards (`meshes` turns closed inside-out meshes around), so only faces turned towards the
   rays are cast against.
3. The band (2) is anchored at the pad centre: the gripper moves along the approach until the pad
   centre touches the surface at height h₀ (h₀ = 0 when the contact point lies on the surface), and a
   pad point reaches the surface only where |h − h₀| ≤ H. Contact along a spoke ends, for the rest
   of that spoke, at the first profile sample that has no hit, leaves the band, or is a cliff: a jump
   between neighbouring samples that one link cannot bridge, √(δ² + Δh²) > Δd (7).
4. Walking. Ring k sits on the profile at the arc length it has at rest (the pad does not stretch,
   (4)), so Reg.V ends exactly at arc length r_v; radial increments are then ≥ 0 (6) and links are
   ≤ the ring step ≤ Δd (7) by construction, and the projection stays within r ≤ r_G (3). A vertex
   whose arc length lies beyond the profile's contact part is out of contact.

Everything has static shapes; masks mark what is out of contact, so the function vmaps over grasps
and is differentiable in the pose wherever the contact set does not change.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from vacgrasp_jax.geometry import frame_from_approach, vertical_ray_heights
from vacgrasp_jax.pad import pad_layout
from vacgrasp_jax.types import Gripper, Mesh, PadContact, Settings


def _first_indices(
    mask: jax.Array, size: int, block: int = 16
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Indices of the first `size` True entries of `mask` (n,), their validity, and whether any
    were dropped.

    A binary search in running counts of blocks, then a count within the found block: no scatter
    (`jnp.nonzero(size=…)` scatters) and no running count over all n entries, which on CPU were
    the costly parts (3× and 2.5× slower here).
    """
    n = mask.shape[0]
    if n % block:
        block = 1
    blocks = mask.reshape(n // block, block).astype(jnp.int32)
    counts = jnp.sum(blocks, axis=1)
    running = jnp.cumsum(counts)
    k = jnp.arange(1, size + 1, dtype=jnp.int32)
    b = jnp.minimum(jnp.searchsorted(running, k, side="left"), n // block - 1)
    rank = k - (running[b] - counts[b])  # the k-th True is the rank-th of its block
    offset = jnp.sum(jnp.cumsum(blocks[b], axis=1) < rank[:, None], axis=1)
    total = running[-1]
    return jnp.minimum(b * block + offset, n - 1), jnp.arange(size) < total, total > size


def cull_candidates(
    mesh: Mesh, center: jax.Array, frame: jax.Array, gripper: Gripper, settings: Settings
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Faces of the clusters near the pad, in GCS.

    Returns the faces of the kept clusters (n, 3, 3) and their validity (n,), n = 16 `max_clusters`,
    and whether clusters were dropped.
    """
    local = (mesh.cluster_centers - center) @ frame.T
    radii = mesh.cluster_radii
    reach = gripper.pad_radius + radii
    near = (
        (radii >= 0)
        & (jnp.sum(local[:, :2] ** 2, axis=1) <= reach**2)
        & (local[:, 2] - radii <= gripper.band_height)
        & (local[:, 2] + radii >= -gripper.band_height)
    )
    n_clusters = mesh.cluster_centers.shape[0]
    idx, ok, overflow = _first_indices(near, min(settings.max_clusters, n_clusters))
    size = mesh.n_faces // n_clusters
    triangles = mesh.triangles.reshape(n_clusters, size, 3, 3)[idx]
    triangles = (triangles - center) @ frame.T
    valid = mesh.valid.reshape(n_clusters, size)[idx] & ok[:, None]
    return triangles.reshape(-1, 3, 3), valid.reshape(-1), overflow


def surface_profiles(
    triangles: jax.Array, valid: jax.Array, gripper: Gripper, settings: Settings
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Heights (n_spokes, n_profile) of the first hits along each spoke, hit flags, overflow.

    Args:
      triangles: (n, 3, 3) candidate faces in GCS [m]; valid: (n,) bool.
    """
    layout = pad_layout(gripper)
    directions = jnp.asarray(
        np.stack([np.cos(layout.spoke_angles), np.sin(layout.spoke_angles)], 1)
    )
    radii = jnp.asarray(layout.profile_radii)
    xy = triangles[:, :, :2]
    centroid = jnp.mean(xy, axis=1)
    radius = jnp.sqrt(jnp.max(jnp.sum((xy - centroid[:, None]) ** 2, axis=-1), axis=1))
    size = min(settings.max_spoke_candidates, triangles.shape[0])
    h = gripper.band_height
    # A ray from outside a closed, outward-wound mesh enters it through a face turned towards the
    # ray (clockwise seen from +z); faces turned away or seen edge-on cannot be its first hit.
    e1, e2 = xy[:, 1] - xy[:, 0], xy[:, 2] - xy[:, 0]
    facing = (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]) < -1e-3 * radius**2
    usable = valid & facing

    # Distance from each face's circle centre to each spoke's segment, for all spokes at once:
    # written elementwise, as a (n_spokes, 2) × (2, n) product it was 4× slower on CPU.
    cx, cy = centroid[:, 0], centroid[:, 1]
    ux, uy = directions[:, :1], directions[:, 1:]
    t = jnp.clip(cx * ux + cy * uy, 0.0, gripper.pad_radius)
    near = usable & ((cx - t * ux) ** 2 + (cy - t * uy) ** 2 <= (radius + 1e-6) ** 2)

    def one_spoke(direction, near_spoke):
        idx, ok, overflow = _first_indices(near_spoke, size)
        points = radii[:, None] * direction
        height, hit = vertical_ray_heights(points, triangles[idx], ok, -h, h)
        return height, hit, overflow

    heights, hits, overflow = jax.vmap(one_spoke)(directions, near)
    return heights, hits, jnp.any(overflow)


def walk_spokes(
    heights: jax.Array, hits: jax.Array, gripper: Gripper
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Place the rings on each spoke's profile by arc length (restrictions (2)–(7), see module doc).

    Returns ring radii and heights (n_spokes, n_rings) [m] and their contact flags.
    """
    layout = pad_layout(gripper)
    step = float(layout.profile_radii[1] - layout.profile_radii[0])
    h0 = heights[:, :1]
    in_band = hits & (jnp.abs(heights - h0) <= gripper.band_height)
    rise = jnp.diff(heights, axis=1)
    cliff_rise = float(np.sqrt(gripper.link_step**2 - step**2))
    bridgeable = jnp.concatenate([jnp.ones_like(h0, bool), jnp.abs(rise) <= cliff_rise], axis=1)
    on_surface = jnp.cumprod(in_band & bridgeable, axis=1).astype(bool)

    # Beyond the contact part the profile is meaningless: freeze it so lengths stay finite.
    clean = jnp.where(on_surface, heights, 0.0)
    clean_rise = jnp.where(on_surface[:, 1:], jnp.diff(clean, axis=1), 0.0)
    segment = jnp.sqrt(step**2 + clean_rise**2)
    arc = jnp.concatenate([jnp.zeros_like(h0), jnp.cumsum(segment, axis=1)], axis=1)
    reach = jnp.where(on_surface[:, 0], jnp.max(jnp.where(on_surface, arc, 0.0), axis=1), -1.0)

    rings = jnp.asarray(layout.ring_arcs)
    n_profile = heights.shape[1]

    def place(arc_s, clean_s, segment_s):
        j = jnp.clip(jnp.searchsorted(arc_s, rings, side="right") - 1, 0, n_profile - 2)
        frac = jnp.clip((rings - arc_s[j]) / segment_s[j], 0.0, 1.0)
        radius = (j + frac) * step
        height = clean_s[j] + frac * (clean_s[j + 1] - clean_s[j])
        return radius, height

    radius, height = jax.vmap(place)(arc, clean, segment)
    contact = rings[None, :] <= reach[:, None] + 1e-3 * step
    return radius, height, contact


def project_pad(
    mesh: Mesh,
    center: jax.Array,
    approach: jax.Array,
    gripper: Gripper = Gripper(),
    settings: Settings = Settings(),
    roll: jax.Array | float = 0.0,
) -> PadContact:
    """Track the pad's deformation for one grasp (center (3,), approach (3,) in WCS)."""
    layout = pad_layout(gripper)
    center = jnp.asarray(center, float)
    frame = frame_from_approach(jnp.asarray(approach, float), roll)
    triangles, valid, overflow_mesh = cull_candidates(mesh, center, frame, gripper, settings)
    heights, hits, overflow_spoke = surface_profiles(triangles, valid, gripper, settings)
    radius, height, contact = walk_spokes(heights, hits, gripper)

    angles = jnp.asarray(layout.spoke_angles)[:, None]
    ring_xyz = jnp.stack([radius * jnp.cos(angles), radius * jnp.sin(angles), height], axis=-1)
    center_in = hits[0, 0]
    vertices = jnp.concatenate(
        [
            jnp.stack([0.0, 0.0, jnp.where(center_in, heights[0, 0], 0.0)])[None],
            ring_xyz.reshape(-1, 3),
        ]
    )
    vertex_contact = jnp.concatenate([center_in[None], contact.reshape(-1)])
    tri = jnp.asarray(layout.triangles)
    return PadContact(
        vertices=vertices,
        vertex_contact=vertex_contact,
        arc_length=jnp.asarray(layout.arc_length, center.dtype),
        triangle_contact=jnp.all(vertex_contact[tri], axis=1),
        in_vacuum=jnp.asarray(layout.in_vacuum),
        frame=frame,
        center=center,
        overflow=overflow_mesh | overflow_spoke,
    )

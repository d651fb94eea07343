"""Step 1: the pad model — vertices on spokes × rings, triangles, Reg.V (paper IV-A, Fig. 4).

The layout is static host data (NumPy): it depends only on the `Gripper`, never on a grasp.
Rings are placed by *rest arc length* from the pad centre, so deformation tracking can place each
ring on the surface at the same arc length (the pad does not stretch, (4)) and Reg.V membership is a
fixed property of each triangle: Reg.V ends exactly at a ring of arc length r_v.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from vacgrasp_jax.types import Gripper, GripperDesign


@struct.dataclass
class PadLayout:
    """Static pad topology (all NumPy, hashable by identity through the gripper cache).

    Attributes:
      spoke_angles: (n_spokes,) θ of each spoke [rad].
      ring_arcs: (n_rings,) rest arc length of each ring, excluding the centre [m].
      profile_radii: (n_profile,) radii of the rays cast along each spoke [m], from 0 to r_G.
      arc_length: (n_vertices,) rest arc length of each vertex; vertex 0 is the centre.
      triangles: (n_triangles, 3) vertex indices, wound so the rest normal is +z.
      in_vacuum: (n_triangles,) bool, triangle in Reg.V.
    """

    spoke_angles: np.ndarray = struct.field(pytree_node=False)
    ring_arcs: np.ndarray = struct.field(pytree_node=False)
    profile_radii: np.ndarray = struct.field(pytree_node=False)
    arc_length: np.ndarray = struct.field(pytree_node=False)
    triangles: np.ndarray = struct.field(pytree_node=False)
    in_vacuum: np.ndarray = struct.field(pytree_node=False)

    @property
    def n_spokes(self) -> int:
        return len(self.spoke_angles)

    @property
    def n_rings(self) -> int:
        return len(self.ring_arcs)

    @property
    def n_vertices(self) -> int:
        return len(self.arc_length)

    @property
    def n_triangles(self) -> int:
        return len(self.triangles)


def vertex_index(spoke: np.ndarray, ring: np.ndarray, n_rings: int) -> np.ndarray:
    """Index of the vertex on `spoke` at ring `ring` (1-based; ring 0 is the shared centre)."""
    return np.where(ring == 0, 0, 1 + spoke * n_rings + (ring - 1))


def pad_layout(gripper: Gripper | GripperDesign) -> PadLayout:
    """Build the pad for `gripper`: spokes every ≤ Δθ, rings every ≤ min(Δr, Δd) of arc length.

    For a `GripperDesign`, the layout of its static gripper (topology and counts; the radii
    themselves are traced, see `ring_arcs` and `profile_radii`)."""
    if isinstance(gripper, GripperDesign):
        gripper = gripper.static
    return _pad_layout(gripper)


def ring_arcs(gripper: Gripper | GripperDesign):
    """(n_rings,) rest arc length of each ring [m]: `pad_layout(gripper).ring_arcs` (NumPy) for a
    `Gripper`; for a `GripperDesign` the static layout's rings stretched to the traced radii
    (rings in Reg.V over [0, r_v], the others over [r_v, r_G])."""
    layout = pad_layout(gripper)
    if not isinstance(gripper, GripperDesign):
        return layout.ring_arcs
    r_v0, r_g0 = gripper.static.vacuum_radius, gripper.static.pad_radius
    arcs = layout.ring_arcs
    inner = arcs <= r_v0 * (1 + 1e-9)
    r_v, r_g = gripper.vacuum_radius, gripper.pad_radius
    outer_frac = (arcs - r_v0) / max(r_g0 - r_v0, 1e-12)
    return jnp.where(inner, arcs / r_v0 * r_v, r_v + outer_frac * (r_g - r_v))


def profile_radii(gripper: Gripper | GripperDesign):
    """(n_profile,) radii of the profile rays [m], from 0 to r_G (NumPy for a `Gripper`, traced for
    a `GripperDesign`: the static layout's samples stretched to its r_G)."""
    layout = pad_layout(gripper)
    if not isinstance(gripper, GripperDesign):
        return layout.profile_radii
    return layout.profile_radii / gripper.static.pad_radius * gripper.pad_radius


def profile_spacing(gripper: Gripper | GripperDesign):
    """The spacing of the profile samples [m] (a float, or traced for a `GripperDesign`)."""
    radii = pad_layout(gripper).profile_radii
    spacing = float(radii[1] - radii[0])
    if not isinstance(gripper, GripperDesign):
        return spacing
    return spacing / gripper.static.pad_radius * gripper.pad_radius


@functools.lru_cache(maxsize=32)
def _pad_layout(gripper: Gripper) -> PadLayout:
    n_spokes = math.ceil(2 * math.pi / gripper.spoke_step - 1e-9)
    step = min(gripper.radial_step, gripper.link_step)
    r_v, r_g = gripper.vacuum_radius, gripper.pad_radius
    n_inner = math.ceil(r_v / step - 1e-9)
    n_outer = math.ceil((r_g - r_v) / step - 1e-9)
    ring_arcs = np.concatenate(
        [
            r_v * np.arange(1, n_inner + 1) / n_inner,
            r_v + (r_g - r_v) * np.arange(1, n_outer + 1) / max(n_outer, 1),
        ]
    )
    n_rings = len(ring_arcs)
    spoke_angles = 2 * math.pi * np.arange(n_spokes) / n_spokes
    n_profile = math.ceil(r_g / gripper.profile_step - 1e-9)
    profile_radii = r_g * np.arange(n_profile + 1) / n_profile

    arc_length = np.concatenate([[0.0], np.tile(ring_arcs, n_spokes)])
    s = np.arange(n_spokes)
    s_next = (s + 1) % n_spokes
    tris = [
        np.stack(
            [
                np.zeros(n_spokes, int),
                vertex_index(s, 1, n_rings),
                vertex_index(s_next, 1, n_rings),
            ],
            1,
        )
    ]
    for k in range(1, n_rings):
        a, b = vertex_index(s, k, n_rings), vertex_index(s, k + 1, n_rings)
        c, d = vertex_index(s_next, k + 1, n_rings), vertex_index(s_next, k, n_rings)
        tris.append(np.stack([a, b, c], 1))
        tris.append(np.stack([a, c, d], 1))
    triangles = np.concatenate(tris).astype(np.int32)

    # Winding check on the rest disk: every normal must be +z.
    rest = rest_vertices(spoke_angles, ring_arcs)
    e1, e2 = (
        rest[triangles[:, 1]] - rest[triangles[:, 0]],
        rest[triangles[:, 2]] - rest[triangles[:, 0]],
    )
    assert np.all(np.cross(e1, e2)[:, 2] > 0), "pad triangles must be wound counter-clockwise"

    in_vacuum = np.all(arc_length[triangles] <= r_v * (1 + 1e-9), axis=1)
    return PadLayout(spoke_angles, ring_arcs, profile_radii, arc_length, triangles, in_vacuum)


def triangle_corners(values: jax.Array, gripper: Gripper | GripperDesign):
    """`values[layout.triangles]` as its three corners: for per-vertex `values` (n_vertices, …),
    the first, second and third corner's value of every pad triangle, (n_triangles, …) each.

    Read off the spoke × ring grid by slices and a turn to the next spoke, in the layout's order
    (the centre's fan, then ring after ring its two triangles per spoke): under `vmap` a gather
    by the triangles' indices is an element-by-element loop on CPU, ~2× slower for the grasp
    matrix. The same values, bit for bit.
    """
    layout = pad_layout(gripper)
    center = values[0]
    grid = values[1:].reshape(layout.n_spokes, layout.n_rings, *values.shape[1:])
    grid = jnp.moveaxis(grid, 1, 0)  # (rings, spokes, …)
    turn = lambda x: jnp.roll(x, -1, axis=1)  # noqa: E731 (the next spoke's)
    first_ring, inner, outer = grid[:1], grid[:-1], grid[1:]

    def in_order(fan, first, second):
        # The fan's triangle per spoke, then per ring the spoke's (a, b, c) and (a, c, d).
        pairs = jnp.stack([first, second], axis=1).reshape(-1, *first.shape[1:])
        return jnp.concatenate([fan, pairs]).reshape(-1, *values.shape[1:])

    return (
        in_order(jnp.broadcast_to(center, first_ring.shape), inner, inner),
        in_order(first_ring, outer, turn(outer)),
        in_order(turn(first_ring), turn(outer), turn(inner)),
    )


def sealed_radius(vertex_contact: jax.Array, gripper: Gripper | GripperDesign) -> jax.Array:
    """() [m] the radius of the largest contact ring closed around the pad centre in Reg.V.

    On every spoke, the arc length out to which each of its vertices (and the centre) is in
    contact; the least of these over the spokes, capped at r_v. A ring of that radius lies on the
    surface all the way round, so the vacuum inside it has no path to the air (the judge's seal,
    `grasping.judge`); 0 when some spoke's first vertex, or the centre, is off the surface.

    Args:
      vertex_contact: (n_vertices,) bool, `PadContact.vertex_contact`.
      gripper: the pad (its layout).
    """
    layout = pad_layout(gripper)
    grid = vertex_contact[1:].reshape(layout.n_spokes, layout.n_rings)
    reached = (jnp.cumprod(grid, axis=1) > 0) & vertex_contact[0]
    extent = jnp.max(jnp.where(reached, ring_arcs(gripper), 0.0), axis=1)
    return jnp.minimum(jnp.min(extent), gripper.vacuum_radius)


def rest_vertices(spoke_angles: np.ndarray, ring_arcs: np.ndarray) -> np.ndarray:
    """(n_vertices, 3) the flat pad at rest in GCS [m]: the disk z = 0."""
    r = np.tile(ring_arcs, len(spoke_angles))
    theta = np.repeat(spoke_angles, len(ring_arcs))
    ring = np.stack([r * np.cos(theta), r * np.sin(theta), np.zeros_like(r)], 1)
    return np.concatenate([np.zeros((1, 3)), ring])

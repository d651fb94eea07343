"""Step 4: per-triangle wrenches and the grasp matrix G (paper (17)–(21)).

The wrench frame. The paper's friction terms (18)–(19), f_x = pA(n_x + μ n_y) and
f_y = pA(n_y + μ n_x), and its separate limits on F_x and F_y (23)–(24) are not invariant under a
turn of the frame about the approach: read literally in the pad frame, q depends on the pad's roll
and on the direction of a tilt in that frame (on an ideal plane a contact stays feasible up to
17.6° tilted along a pad axis, 16.6° at 45° to it and 60.5° at 135°). A round pad has no preferred
roll, so by default (`Gripper.wrench_frame = "contact"`) the equations are evaluated in a frame
fixed by the contact itself: x along the net tangential direction Σ A_j (n_x, n_y)_j of the
contact triangles' area-weighted normals, z the approach. For a tilt along a pad axis this is the
paper's pad frame, so it keeps the paper's model (and its 17.6° on a plane) for every tilt
direction; q then changes with the roll only through the pad's discretisation. Where the contact
has no net tangential direction (a flat or symmetric contact, where the friction terms cancel)
the pad frame is used. `wrench_frame = "pad"` keeps the literal reading.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from vacgrasp_jax.geometry import normalize, safe_norm
from vacgrasp_jax.sim.pad import triangle_corners
from vacgrasp_jax.types import Gripper, PadContact


@struct.dataclass
class GraspMatrix:
    """The wrench model of one grasp.

    Attributes:
      matrix: (4, n_triangles) G / A^G: columns (f_x, f_y, f_z, τ_z) of each pad triangle divided by
        the pad area, zero for triangles out of contact (forces unit-free, τ_z in m).
      contact: (n_triangles,) bool, triangle in contact (its weight is free in the QP).
      pressure: () p of (17), in [0, 1].
      area_normals: (n_triangles, 3) A·n of each triangle in the pad frame [m²] (0 out of
        contact), n its inward normal.
      areas: (n_triangles,) triangle areas [m²] (0 out of contact).
      contact_area: () total contact area [m²].
      vacuum_area: () A^cov, contact area inside Reg.V [m²] (5).
      axis: (2,) the wrench frame's x axis in the pad frame (see the module doc).
    """

    matrix: jax.Array
    contact: jax.Array
    pressure: jax.Array
    area_normals: jax.Array
    areas: jax.Array
    contact_area: jax.Array
    vacuum_area: jax.Array
    axis: jax.Array


def grasp_matrix(pad: PadContact, gripper: Gripper = Gripper()) -> GraspMatrix:
    """G from the tracked pad (18)–(21), with p from (17), in the wrench frame of
    `gripper.wrench_frame` (see the module doc).

    A·n is half the cross product of two edges, so forces need no normalised normal and stay
    differentiable on degenerate (masked) triangles. The inward normal of a contact triangle points
    along +z for a flat contact, by the pad's winding.
    """
    a, b, c = triangle_corners(pad.vertices, gripper)  # (n_tri, 3) each
    area_normal = 0.5 * jnp.cross(b - a, c - a)
    contact = pad.triangle_contact
    area_normal = jnp.where(contact[:, None], area_normal, 0.0)
    areas = safe_norm(area_normal)
    vacuum_area = jnp.sum(jnp.where(pad.in_vacuum, areas, 0.0))
    # (17), with A^cov ≤ A^{Reg.V} (5) so that p ∈ [0, 1].
    pressure = jnp.minimum(vacuum_area / gripper.vacuum_area, 1.0) ** 2
    axis = wrench_axis(area_normal, areas, gripper)

    def rotate(v):  # pad-frame (x, y) components in the wrench frame
        return axis[0] * v[:, 0] + axis[1] * v[:, 1], axis[0] * v[:, 1] - axis[1] * v[:, 0]

    mu = gripper.friction
    ax, ay = rotate(area_normal)
    az = area_normal[:, 2]
    fx = pressure * (ax + mu * ay)  # (18)
    fy = pressure * (ay + mu * ax)  # (19)
    fz = pressure * az  # (20)
    arm_x, arm_y = rotate((a + b + c) / 3)
    tz = arm_x * fy - arm_y * fx  # (21): (r × (f_x + f_y))·z
    matrix = jnp.stack([fx, fy, fz, tz]) / gripper.pad_area
    return GraspMatrix(
        matrix, contact, pressure, area_normal, areas, jnp.sum(areas), vacuum_area, axis
    )


# Below this net tangential area (a fraction of the contact area) the contact has no direction of
# its own and the pad frame is used; the friction terms cancel there, so the choice hardly matters.
_NO_DIRECTION = 1e-6


def wrench_axis(area_normal: jax.Array, areas: jax.Array, gripper: Gripper) -> jax.Array:
    """(2,) x axis of the wrench frame in the pad frame: the net tangential direction of the
    area-weighted contact normals `area_normal` (n, 3) (zero out of contact), or (1, 0) for the
    literal "pad" frame and for contacts without a net tangential direction."""
    pad_x = jnp.array([1.0, 0.0], area_normal.dtype)
    if gripper.wrench_frame == "pad":
        return pad_x
    tangential = jnp.sum(area_normal[:, :2], axis=0)
    directed = safe_norm(tangential) > _NO_DIRECTION * jnp.sum(areas)
    return jnp.where(directed, normalize(tangential), pad_x)

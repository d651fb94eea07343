"""Step 4: per-triangle wrenches and the grasp matrix G (paper (17)–(21))."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from vacgrasp_jax.geometry import safe_norm
from vacgrasp_jax.pad import pad_layout
from vacgrasp_jax.types import Gripper, PadContact


@struct.dataclass
class GraspMatrix:
    """The wrench model of one grasp.

    Attributes:
      matrix: (4, n_triangles) G / A^G: columns (f_x, f_y, f_z, τ_z) of each pad triangle divided by
        the pad area, zero for triangles out of contact (forces unit-free, τ_z in m).
      contact: (n_triangles,) bool, triangle in contact (its weight is free in the QP).
      pressure: () p of (17), in [0, 1].
      areas: (n_triangles,) triangle areas [m²] (0 out of contact).
      contact_area: () total contact area [m²].
      vacuum_area: () A^cov, contact area inside Reg.V [m²] (5).
    """

    matrix: jax.Array
    contact: jax.Array
    pressure: jax.Array
    areas: jax.Array
    contact_area: jax.Array
    vacuum_area: jax.Array


def grasp_matrix(pad: PadContact, gripper: Gripper = Gripper()) -> GraspMatrix:
    """G from the tracked pad (18)–(21), with p from (17).

    A·n is half the cross product of two edges, so forces need no normalised normal and stay
    differentiable on degenerate (masked) triangles. The inward normal of a contact triangle points
    along +z for a flat contact, by the pad's winding.
    """
    tri = pad_layout(gripper).triangles
    corners = pad.vertices[np.asarray(tri)]  # (n_tri, 3, 3)
    area_normal = 0.5 * jnp.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    contact = pad.triangle_contact
    area_normal = jnp.where(contact[:, None], area_normal, 0.0)
    areas = safe_norm(area_normal)
    vacuum_area = jnp.sum(jnp.where(pad.in_vacuum, areas, 0.0))
    # (17), with A^cov ≤ A^{Reg.V} (5) so that p ∈ [0, 1].
    pressure = jnp.minimum(vacuum_area / gripper.vacuum_area, 1.0) ** 2
    mu = gripper.friction
    ax, ay, az = area_normal[:, 0], area_normal[:, 1], area_normal[:, 2]
    fx = pressure * (ax + mu * ay)  # (18)
    fy = pressure * (ay + mu * ax)  # (19)
    fz = pressure * az  # (20)
    arm = jnp.mean(corners, axis=1)
    tz = arm[:, 0] * fy - arm[:, 1] * fx  # (21): (r × (f_x + f_y))·z
    matrix = jnp.stack([fx, fy, fz, tz]) / gripper.pad_area
    return GraspMatrix(matrix, contact, pressure, areas, jnp.sum(areas), vacuum_area)

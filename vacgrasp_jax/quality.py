"""`grasp_quality`: chains the stages — projection → grasp matrix → QP → q — for one grasp or many."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from vacgrasp_jax.projection import project_pad
from vacgrasp_jax.qp import QPSolution, elastic_value, quality_from_value, solve_weights
from vacgrasp_jax.types import GraspResult, Gripper, Mesh, PadContact, Settings
from vacgrasp_jax.wrench import GraspMatrix, grasp_matrix

# A grasp is feasible when its optimal weights violate the wrench limits by at most this much
# (normalised force: a fraction of the vacuum force on the whole pad at p = 1).
FEASIBILITY_TOL = 1e-4


@struct.dataclass
class GraspDetails:
    """Every stage of one grasp, for inspection and plotting."""

    pad: PadContact
    matrix: GraspMatrix
    solution: QPSolution
    result: GraspResult


def _details(mesh, center, approach, roll, gripper, settings) -> GraspDetails:
    pad = project_pad(mesh, center, approach, gripper, settings, roll)
    gm = grasp_matrix(pad, gripper)
    solution = solve_weights(gm.matrix, gm.contact, gm.pressure, gripper, settings.qp_iterations)
    # Re-evaluated outside the solver so that gradients reach the pose (envelope theorem, see qp).
    value = elastic_value(solution.weights, solution.multipliers, gm.matrix, gm.pressure, gripper)
    result = GraspResult(
        q=quality_from_value(value),
        feasible=solution.violation <= FEASIBILITY_TOL,
        pressure=gm.pressure,
        contact_area=gm.contact_area,
        vacuum_area=gm.vacuum_area,
        n_contact=jnp.sum(gm.contact),
        wrench=solution.wrench,
        violation=solution.violation,
        overflow=pad.overflow,
    )
    return GraspDetails(pad, gm, solution, result)


def _single(mesh, center, approach, roll, gripper, settings) -> GraspResult:
    return _details(mesh, center, approach, roll, gripper, settings).result


_single_jit = jax.jit(_single, static_argnames=("gripper", "settings"))


@functools.partial(jax.jit, static_argnames=("gripper", "settings"))
def _batch_jit(mesh, centers, approaches, rolls, gripper, settings) -> GraspResult:
    return jax.lax.map(
        lambda g: _single(mesh, g[0], g[1], g[2], gripper, settings),
        (centers, approaches, rolls),
        batch_size=settings.batch_size,
    )


def _bucket(n: int, chunk: int) -> int:
    """Batches are padded to a multiple of `chunk`, and past 8 chunks to 1/8 of a power of two, so
    that varying batch sizes share compiles while padding stays below 1/8 of the work."""
    size = -(-n // chunk) * chunk
    if size > 8 * chunk:
        step = (1 << (size - 1).bit_length()) // 8
        size = -(-size // step) * step
    return size


def _check_values(center, approach, roll) -> None:
    """Reject non-finite poses and zero approaches where the values are known (not under tracing)."""
    if any(isinstance(x, jax.core.Tracer) for x in (center, approach, roll)):
        return
    for name, x in (("center", center), ("approach", approach), ("roll", roll)):
        if not np.all(np.isfinite(np.asarray(x))):
            raise ValueError(f"{name} must be finite")
    if np.any(np.linalg.norm(np.asarray(approach), axis=-1) < 1e-12):
        raise ValueError("approach must be a non-zero vector")


def _as_batch(center, approach, roll):
    center = jnp.asarray(center, float)
    approach = jnp.asarray(approach, float)
    roll = jnp.asarray(roll, float)
    if (
        center.shape[-1:] != (3,)
        or approach.shape[-1:] != (3,)
        or center.ndim > 2
        or approach.ndim > 2
    ):
        raise ValueError(
            f"center and approach must be (3,) or (B, 3); got {center.shape} and {approach.shape}"
        )
    _check_values(center, approach, roll)
    batched = center.ndim == 2 or approach.ndim == 2 or roll.ndim == 1
    if not batched:
        return False, center, approach, roll
    n = max(
        x.shape[0] for x in (center, approach, roll) if x.ndim == 2 or (x is roll and x.ndim == 1)
    )
    center = jnp.broadcast_to(center, (n, 3))
    approach = jnp.broadcast_to(approach, (n, 3))
    roll = jnp.broadcast_to(roll, (n,))
    return True, center, approach, roll


def grasp_quality(
    mesh: Mesh,
    center: jax.Array,
    approach: jax.Array,
    gripper: Gripper = Gripper(),
    *,
    roll: jax.Array | float = 0.0,
    settings: Settings = Settings(),
) -> GraspResult:
    """Grasp quality of the vacuum pad on `mesh` (paper Section IV).

    Args:
      mesh: the object (WCS, metres), see `load_mesh`.
      center: (3,) or (B, 3) contact point c in WCS [m].
      approach: (3,) or (B, 3) approach direction d in WCS, pointing into the object (any length > 0).
      gripper: pad geometry and physics.
      roll: () or (B,) rotation of the pad frame about d [rad] (quality changes only through
        discretisation).
      settings: numerical settings.
    Returns:
      GraspResult, with a leading (B,) axis on every field for batched input. Differentiable with
      respect to `center`, `approach` and `roll`.
    """
    batched, center, approach, roll = _as_batch(center, approach, roll)
    if not batched:
        return _single_jit(mesh, center, approach, roll, gripper, settings)
    n = center.shape[0]
    size = _bucket(n, settings.batch_size) if n > settings.batch_size else n
    pad = ((0, size - n), (0, 0))
    centers = jnp.pad(center, pad, mode="edge")
    approaches = jnp.pad(approach, pad, mode="edge")
    rolls = jnp.pad(roll, pad[0], mode="edge")
    result = _batch_jit(mesh, centers, approaches, rolls, gripper, settings)
    return jax.tree.map(lambda x: x[:n], result)


def grasp_details(
    mesh: Mesh,
    center: jax.Array,
    approach: jax.Array,
    gripper: Gripper = Gripper(),
    *,
    roll: float = 0.0,
    settings: Settings = Settings(),
) -> GraspDetails:
    """All intermediate stages of one grasp: pad in contact, triangles, G, W, and the result."""
    return _details_jit(
        mesh,
        jnp.asarray(center, float),
        jnp.asarray(approach, float),
        jnp.asarray(roll, float),
        gripper,
        settings,
    )


_details_jit = jax.jit(_details, static_argnames=("gripper", "settings"))

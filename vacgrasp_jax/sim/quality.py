"""`grasp_quality`: chains the stages — projection → grasp matrix → QP → q — for one grasp or many."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from vacgrasp_jax.geometry import map_chunks
from vacgrasp_jax.sim.budget import measured
from vacgrasp_jax.sim.pad import sealed_radius
from vacgrasp_jax.sim.projection import project_pad, project_pads
from vacgrasp_jax.sim.qp import QPSolution, elastic_value, quality_from_value, solve_weights
from vacgrasp_jax.sim.wrench import GraspMatrix, grasp_matrix
from vacgrasp_jax.types import GraspResult, Gripper, Mesh, PadContact, Settings

# Grasps that overflow are redone in chunks of this many (usually one or two overflow, and a grasp
# at the fallback's limits costs about five at the first pass's: a chunk of 32 cost 150).
REDO_CHUNK = 8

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


def _from_pad(pad, gripper, settings) -> GraspDetails:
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
        sealed_radius=sealed_radius(pad.vertex_contact, gripper),
        wrench=solution.wrench,
        violation=solution.violation,
        overflow=pad.overflow,
    )
    return GraspDetails(pad, gm, solution, result)


def _details(mesh, center, approach, roll, gripper, settings, fallback=True) -> GraspDetails:
    pad = project_pad(mesh, center, approach, gripper, settings, roll, fallback)
    return _from_pad(pad, gripper, settings)


_details_jit = jax.jit(_details, static_argnames=("gripper", "settings", "fallback"))


def _tracing(*trees) -> bool:
    return any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(trees))


def first_pass(settings: Settings) -> Settings:
    """The settings of a first pass without a fallback of its own (`with_fallback`): programs
    without one do not depend on `fallback_factor`, so they get it as 1 and settings that differ
    only there share a compile."""
    return dataclasses.replace(settings, fallback_factor=1)


def with_fallback(kernel, mesh, grasps, settings, overflow=lambda r: r.overflow, first=None):
    """`kernel(mesh, *grasps, settings, fallback)` with the overflow fallback on the host.

    The kernel runs at the limits of `settings` without a fallback of its own (`first_pass`);
    the grasps that overflowed, usually none or a few, are run again at `settings.fallback()` and
    put in place (`redo_overflowing`). So the common program holds one projection kernel, not
    two, and compiles faster; the larger one compiles only when some grasp needs it. Under
    tracing (the caller's `jit`, `grad`, …) the fallback stays inside the program instead.
    `first`, a kernel of the same signature, runs the first pass instead (e.g. `spread`).
    """
    settings = settings.for_mesh(mesh)
    if _tracing(mesh, grasps):
        return kernel(mesh, *grasps, settings, True)
    result = (first or kernel)(mesh, *grasps, first_pass(settings), False)
    return redo_overflowing(kernel, mesh, grasps, settings, result, overflow)


def redo_overflowing(kernel, mesh, grasps, settings, result, overflow=lambda r: r.overflow):
    """`result`, a first pass of `kernel` over `grasps` (see `with_fallback`), with the grasps
    that overflowed run again at `settings.fallback()`, in chunks of `REDO_CHUNK`."""
    settings = settings.for_mesh(mesh)
    redo = np.flatnonzero(np.asarray(overflow(result)))
    if len(redo) and settings.fallback_factor > 1:
        larger = settings.fallback()
        larger = dataclasses.replace(larger, batch_size=min(REDO_CHUNK, larger.batch_size))
        size = _bucket(len(redo), larger.batch_size)
        picked = np.pad(redo, (0, size - len(redo)), mode="edge")
        again = kernel(mesh, *(x[picked] for x in grasps), larger, False)
        result = jax.tree.map(lambda x, y: x.at[redo].set(y[: len(redo)]), result, again)
    return result


def batch_quality(
    mesh, centers, approaches, rolls, gripper, settings, fallback=True
) -> GraspResult:
    """Traceable batched kernel for (B, 3) centres, (B, 3) approaches and (B,) rolls.

    Chunks of `settings.batch_size` grasps are vectorised; with `fallback`, projections that
    overflow are redone one by one inside their chunk (`project_pads`).
    """

    def chunk(grasps):
        pads = project_pads(mesh, *grasps, gripper, settings, fallback)
        return jax.vmap(lambda pad: _from_pad(pad, gripper, settings).result)(pads)

    return map_chunks(chunk, (centers, approaches, rolls), settings.batch_size)


_batch_jit = jax.jit(batch_quality, static_argnames=("gripper", "settings", "fallback"))


def spread(kernel, devices):
    """`kernel(mesh, *grasps, settings, fallback)` with the grasps split evenly across `devices`
    (their count must divide the batch), one part each, all dispatched before any is awaited, and
    the results gathered on the first device. Each part is the one-device program on its device:
    the results are those of one device, bit for bit."""

    def run(mesh, *args):
        *grasps, settings, fallback = args
        part = grasps[0].shape[0] // len(devices)
        # Every part placed before any kernel is dispatched: a slice queued on the first device
        # behind its kernel would hold the second device's copy back until that kernel is done.
        parts = [
            jax.device_put((mesh, *(x[i * part : (i + 1) * part] for x in grasps)), device)
            for i, device in enumerate(devices)
        ]
        outs = [kernel(*inputs, settings, fallback) for inputs in parts]
        home = devices[0]
        return jax.tree.map(
            lambda *parts: jnp.concatenate([jax.device_put(x, home) for x in parts]), *outs
        )

    return run


def _devices_for(n: int, chunk: int) -> list:
    """The devices a batch of `n` grasps is spread over: every local device when the batch holds
    at least one chunk per device (`devices`), else the default one alone."""
    devices = jax.local_devices()
    return devices if len(devices) > 1 and n >= len(devices) * chunk else devices[:1]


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
      roll: () or (B,) rotation of the pad frame about d [rad] (with the default
        `Gripper.wrench_frame`, quality changes only through the pad's discretisation).
      settings: numerical settings.
    Returns:
      GraspResult, with a leading (B,) axis on every field for batched input. Differentiable with
      respect to `center`, `approach` and `roll`.

    A batch of at least one `settings.batch_size` chunk per local device is split across the
    devices, which run at once (on a CPU presented as several devices, `devices.use_cpu_cores`,
    the cores share the work); the results are the same bits as on one device.
    """
    mesh = measured(mesh)
    batched, center, approach, roll = _as_batch(center, approach, roll)
    if not batched:
        center, approach, roll = center[None], approach[None], roll[None]
    n = center.shape[0]
    chunk = settings.batch_size
    size = _bucket(n, chunk) if n > chunk else n
    # Under the caller's tracing there is one program on one device: nothing to spread.
    traced = _tracing(mesh, (center, approach, roll))
    devices = jax.local_devices()[:1] if traced else _devices_for(size, chunk)
    if len(devices) > 1:  # one part of whole chunks per device
        size = -(-size // (len(devices) * chunk)) * len(devices) * chunk
    pad = ((0, size - n), (0, 0))
    grasps = (
        jnp.pad(center, pad, mode="edge"),
        jnp.pad(approach, pad, mode="edge"),
        jnp.pad(roll, pad[0], mode="edge"),
    )

    def kernel(mesh, centers, approaches, rolls, settings, fallback):
        return _batch_jit(mesh, centers, approaches, rolls, gripper, settings, fallback)

    first = spread(kernel, devices) if len(devices) > 1 else None
    result = with_fallback(kernel, mesh, grasps, settings, first=first)
    return jax.tree.map(lambda x: x[:n] if batched else x[0], result)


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
    grasp = tuple(jnp.asarray(x, float) for x in (center, approach, roll))
    mesh = measured(mesh)
    settings = settings.for_mesh(mesh)
    if _tracing(mesh, grasp):
        return _details_jit(mesh, *grasp, gripper, settings, fallback=True)
    details = _details_jit(mesh, *grasp, gripper, first_pass(settings), fallback=False)
    if bool(details.result.overflow) and settings.fallback_factor > 1:
        details = _details_jit(mesh, *grasp, gripper, settings.fallback(), fallback=False)
    return details

"""List sizes per mesh: how much of the projection's static lists a mesh's grasps need.

The projection (`projection`) lists the face clusters near the pad, the (face, spoke) crossings and
the (face, profile sample) pairs of a batch of grasps, each in one list of static size shared by the
batch (its limit per grasp times the batch size, filled grasp after grasp). What they need is set by
the face density within the pad's reach: a 5 cm Duplo brick scanned with 16k faces puts its whole
mesh inside the pad's cylinder, a cracker box of the same face count a fraction of it. Global sizes
either overflow on small dense meshes (every overflowing grasp is computed again, 4× larger) or
waste work on large sparse ones. `with_budget` measures the demand of a mesh: the list sizes of `probe_grasps` random grasps (approach within 30° of the inward normal,
wider than the usual 15–20° sampling cones), at generous limits, by the projection kernel itself.
As a batch shares its lists, each limit is a share, not the worst grasp's need: the mean demand
plus `SPREAD` standard errors of the mean of a batch of `Settings.batch_size` random grasps (a
batch of 32 needs more than 32 shares about once in 30,000 were the sums normal; a grasp that does
not fit is recomputed at the fallback's limits), rounded up to a bucket 2ᵏ or 1.5 · 2ᵏ, so that
meshes still share compiles (one program per face bucket and budget) while no list is more than
1.5× the size it needs. On the YCB bench meshes the worst of 256 grasps needs 1.2–5.8× the mean
(median 1.8) of clusters, 1.3–4.4× of crossings and 1.0–2.2× of samples.

Where quality is computed (`grasp_quality`, `grasp_details`, `grasp_quality_reference`,
`refine_grasps`), a mesh without a budget gets one measured (`measured`), once per mesh content in
a process, whether it was loaded from a file or built from arrays (`budget=False` there, and the
embedded objects, keep `DEFAULT_LIMITS`); a mesh passed into a caller's `jit` as an argument
cannot be measured there, so measure it before (`measured(mesh)`), or it runs at `DEFAULT_LIMITS`.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import math

import jax
import jax.numpy as jnp
import numpy as np

from vacgrasp_jax.geometry import frame_from_approach
from vacgrasp_jax.sim.projection import surface_profiles
from vacgrasp_jax.types import DEFAULT_LIMITS, Gripper, Mesh, Settings

# The probe's grasps, and the standard errors of a batch's mean demand a share holds above the mean.
PROBE_GRASPS = 64
PROBE_CONE = math.radians(30.0)
SPREAD = 4.0
# Smallest list sizes (a small, coarse mesh still needs room for one layer of samples).
FLOOR = (16, 256, 1024)


@functools.partial(jax.jit, static_argnames=("gripper", "settings"))
def _demand(mesh, centers, approaches, gripper, settings):
    frames = jax.vmap(frame_from_approach)(approaches)
    profiles = surface_profiles(mesh, centers, frames, gripper, settings)
    return profiles.demand, jnp.any(profiles.overflow)


# The probe's limits, 4× `DEFAULT_LIMITS`, else 16×: the grasps share their lists, so 4× holds the
# Duplo's (mean needs 1.8×, 1.0× and 0.7×) at a quarter of 16×'s work (0.1 s a mesh, not 0.35 s).
PROBE_LIMITS = tuple(tuple(k * x for x in DEFAULT_LIMITS) for k in (4, 16))


def measure_demand(
    mesh: Mesh,
    centers: np.ndarray,
    approaches: np.ndarray,
    gripper: Gripper = Gripper(),
) -> np.ndarray:
    """(B, 3) the cluster, crossing and sample list sizes the grasps need, counted with the
    grasps' lists shared at 4× the default limits, else 16× (where even those overflow, counts
    of the grasps that did not fit are lower bounds)."""
    args = (
        dataclasses.replace(mesh, budget=None),  # the probe's limits: one program either way
        jnp.asarray(centers, jnp.float32),
        jnp.asarray(approaches, jnp.float32),
        gripper,
    )
    names = ("max_clusters", "max_crossings", "max_samples")
    for limits in PROBE_LIMITS:
        demand, overflow = _demand(*args, Settings(fallback_factor=1, **dict(zip(names, limits))))
        if not overflow:
            break
    return np.asarray(demand)


def size_bucket(need: int) -> int:
    """The smallest of 2ᵏ and 1.5 · 2ᵏ (k ≥ 2) that holds `need` (≥ 1)."""
    size = 1 << (max(need, 1) - 1).bit_length()
    return 3 * size // 4 if size >= 8 and 3 * size // 4 >= need else size


def budget_from_demand(
    demand: np.ndarray, n_clusters: int, batch_size: int = Settings().batch_size
) -> tuple[int, int, int]:
    """Shares of the lists from measured demands (B, 3): the mean plus `SPREAD` standard errors
    of the mean of `batch_size` grasps, at least `FLOOR`, rounded up by `size_bucket`; clusters
    at most the mesh's `n_clusters`."""
    sizes = []
    for column, floor in zip(np.asarray(demand, float).T, FLOOR):
        need = column.mean() + SPREAD * column.std() / math.sqrt(batch_size)
        sizes.append(size_bucket(max(int(math.ceil(need)), floor)))
    sizes[0] = min(sizes[0], size_bucket(n_clusters))
    return tuple(sizes)


def first_pass_overflow(
    demand: np.ndarray, budget: tuple[int, int, int], batch_size: int = Settings().batch_size
) -> np.ndarray:
    """(B,) which grasps, with demands (B, 3) (`measure_demand`), overflow the first pass at the
    limits `budget`, batch after batch of `batch_size` grasps as `grasp_quality` runs them: those
    whose part of a list ends beyond their batch's list (the limit times `batch_size`)."""
    demand = np.asarray(demand)
    sizes = batch_size * np.asarray(budget)
    over = np.zeros(len(demand), bool)
    for start in range(0, len(demand), batch_size):
        ends = np.cumsum(demand[start : start + batch_size], axis=0)
        over[start : start + batch_size] = np.any(ends > sizes, axis=1)
    return over


def with_budget(
    mesh: Mesh,
    gripper: Gripper = Gripper(),
    *,
    scale: float = 1.0,
    n_grasps: int = PROBE_GRASPS,
    seed: int = 0,
) -> Mesh:
    """`mesh` with `budget` measured for `gripper` (see the module doc).

    Args:
      mesh: the object [m].
      gripper: the pad the lists are sized for (another pad still works: grasps that overflow
        are computed again at larger limits, see `Settings.fallback`).
      scale: the smallest uniform rescaling the mesh will be used at (denser then), e.g. the lower
        end of a synthesis config's `scene.scale`.
      n_grasps: probe grasps.
      seed: their random seed.
    """
    from vacgrasp_jax.world.meshes import pose_mesh, to_trimesh
    from vacgrasp_jax.world.sampling import sample_surface_grasps

    probe = mesh if scale == 1.0 else pose_mesh(mesh, np.diag([scale, scale, scale, 1.0]))
    centers, approaches = sample_surface_grasps(
        to_trimesh(probe), n_grasps, seed=seed, cone_angle=PROBE_CONE
    )
    demand = measure_demand(probe, centers, approaches, gripper)
    n_clusters = int(np.sum(np.asarray(mesh.cluster_radii) >= 0))
    return dataclasses.replace(mesh, budget=budget_from_demand(demand, max(n_clusters, 1)))


# Budgets measured by `measured`, by the mesh's content.
_MEASURED: dict[bytes, tuple[int, int, int]] = {}


def measured(mesh: Mesh) -> Mesh:
    """`mesh` with a budget: its own, else one measured by `with_budget` for the default pad
    (once per mesh content in a process), else, where the mesh is traced (no values to probe), as
    it is (`DEFAULT_LIMITS`)."""
    if mesh.budget is not None or isinstance(mesh.triangles, jax.core.Tracer):
        return mesh
    key = hashlib.blake2b(np.asarray(mesh.triangles).tobytes(), digest_size=16).digest()
    if key not in _MEASURED:
        _MEASURED[key] = with_budget(mesh).budget
    return dataclasses.replace(mesh, budget=_MEASURED[key])


__all__ = [
    "DEFAULT_LIMITS",
    "budget_from_demand",
    "first_pass_overflow",
    "measure_demand",
    "measured",
    "size_bucket",
    "with_budget",
]

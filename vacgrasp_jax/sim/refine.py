"""Grasps improved by gradient ascent on q through the simulator (`refine_grasps`).

`grasp_quality` is differentiable in the pose (projection heights, the grasp matrix and the QP's
optimal value by the envelope theorem, see `qp`), so a batch of grasps can climb q directly: a
projected optax ascent on (contact point, approach), every grasp independent.

Parameters and constraints. The optimiser sees the contact point in units of `length_scale` and the
approach as a 3-vector. After each update:

  * the approach is made a unit vector and put back into the cone of half-angle `cone_angle` about
    the surface normal at the current contact (the nearest direction on the cone's boundary);
  * the contact point is re-projected onto the surface along the approach: the projection already
    anchors the pad's band at the pad centre's surface hit h₀ (`projection`, step 3), so the point
    c + h₀ d that each evaluation reports is on the surface, and the next step starts from it.
    (q is invariant to sliding c along d, so this costs nothing and keeps c where a user expects it.)

The surface normal is the area-weighted mean of the inward normals of the pad triangles in contact
inside Reg.V (the average surface normal under the vacuum region, as the planner takes it from a
cloud): a smooth estimate that does not jump from facet to facet of the mesh.

Where q is not smooth. q is continuous across the friction cone's edge (the elastic QP, see `qp`)
but has a kink there; it jumps where the contact set changes (a ring leaves the surface at an edge
or over a hole); and its gradient is the one-sided derivative of the current contact set. Three
choices make the ascent robust to that:

  1. Adam's normalised steps: a step's size is set by `learning_rate`, not by the gradient's
     magnitude, so a large gradient next to a kink cannot throw a grasp off the object;
  2. keep the best iterate: every iterate's q is evaluated (it is the value of the gradient call)
     and the grasp returned is the best admissible one seen, the start included, so refinement
     never returns a grasp worse than its start, whatever the gradient did past a jump;
  3. admissible iterates only: an iterate counts only if the pad centre hits the surface, its
     projection did not overflow the candidate lists, and its approach lies in the cone about the
     normal measured at its own contact point (the constraint is checked where it is evaluated).

`tests/test_refine.py` checks the gradients against central differences where q is smooth, that
they are finite everywhere, the monotone best iterate and the constraints; `benchmarks/
bench_refine.py` measures what refinement buys at equal compute.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import optax
from flax import struct

from vacgrasp_jax.geometry import check_grasps, frame_from_approach, map_chunks, normalize
from vacgrasp_jax.sim.budget import measured
from vacgrasp_jax.sim.projection import project_pads
from vacgrasp_jax.sim.quality import _from_pad
from vacgrasp_jax.types import Gripper, Mesh, Settings

__all__ = [
    "RefineResult",
    "SurfaceQuality",
    "evaluate_grasps",
    "project_to_cone",
    "refine_grasps",
    "surface_quality",
]

# Cosine slack of the cone test (float32 round-off of a unit vector put on the cone's boundary).
_CONE_SLACK = 1e-5


@struct.dataclass
class SurfaceQuality:
    """q of a batch of grasps and where each one touches the surface.

    Attributes:
      q: (B,) grasp quality.
      surface_point: (B, 3) c + h₀ d, the pad centre's surface hit [m] (c where it misses).
      normal: (B, 3) unit inward surface normal under Reg.V (area-weighted; the approach where
        there is no contact).
      hit: (B,) bool, the pad centre hits the surface (else the grasp is off the object).
      overflow: (B,) bool, the projection's candidate lists overflowed.
      feasible: (B,) bool, the QP found weights within the wrench limits.
    """

    q: jax.Array
    surface_point: jax.Array
    normal: jax.Array
    hit: jax.Array
    overflow: jax.Array
    feasible: jax.Array


def _chunk_quality(mesh, centers, approaches, gripper, settings) -> SurfaceQuality:
    rolls = jnp.zeros(centers.shape[0], centers.dtype)
    pads = project_pads(mesh, centers, approaches, rolls, gripper, settings, fallback=False)

    def one(pad):
        details = _from_pad(pad, gripper, settings)
        # Inward normal in GCS: Σ A n over contact triangles in Reg.V.
        use = (details.matrix.contact & pad.in_vacuum)[:, None]
        n_gcs = jnp.sum(jnp.where(use, details.matrix.area_normals, 0.0), axis=0)
        n_gcs = jnp.where(jnp.any(use), n_gcs, jnp.array([0.0, 0.0, 1.0], n_gcs.dtype))
        normal = normalize(pad.frame.T @ n_gcs)
        hit = pad.vertex_contact[0]
        h0 = jnp.where(hit, pad.vertices[0, 2], 0.0)
        point = pad.center + h0 * pad.frame[2]
        r = details.result
        return SurfaceQuality(r.q, point, normal, hit, pad.overflow, r.feasible)

    return jax.vmap(one)(pads)


def surface_quality(
    mesh: Mesh,
    centers: jax.Array,
    approaches: jax.Array,
    gripper: Gripper = Gripper(),
    settings: Settings = Settings(),
) -> SurfaceQuality:
    """Traceable: q of grasps `centers`, `approaches` (B, 3) at roll 0, with their surface points
    and normals (see `SurfaceQuality`); no overflow fallback (overflow is reported instead)."""
    settings = settings.for_mesh(mesh)
    return map_chunks(
        lambda g: _chunk_quality(mesh, *g, gripper, settings),
        (centers, approaches),
        settings.batch_size,
    )


def project_to_cone(direction: jax.Array, axis: jax.Array, cone_angle: float) -> jax.Array:
    """The unit vector nearest to `direction` (…, 3) within `cone_angle` [rad] of the unit `axis`
    (…, 3): `direction` normalised when inside, else on the cone's boundary in the same azimuth.
    Finite gradients everywhere (`normalize` is safe at zero)."""
    d = normalize(direction)
    cos_a = jnp.sum(d * axis, axis=-1, keepdims=True)
    tangent = normalize(d - cos_a * axis)
    # A direction exactly opposite the axis has no azimuth: any tangent will do; use the frame's x.
    fallback = jax.vmap(lambda a: frame_from_approach(a)[0])(axis.reshape(-1, 3)).reshape(
        axis.shape
    )
    tangent = jnp.where(jnp.sum(tangent**2, axis=-1, keepdims=True) > 0.5, tangent, fallback)
    on_cone = math.cos(cone_angle) * axis + math.sin(cone_angle) * tangent
    return jnp.where(cos_a >= math.cos(cone_angle), d, on_cone)


@struct.dataclass
class RefineResult:
    """Refined grasps (`refine_grasps`); B grasps, S steps.

    Attributes:
      centers: (B, 3) contact points of the best admissible iterates, on the surface [m].
      approaches: (B, 3) their unit approaches.
      q: (B,) their quality (≥ `q_start`).
      q_start: (B,) the quality of the given grasps.
      history: (S + 1, B) q of every iterate (iterate 0 is the start), admissible or not.
      admissible: (S + 1, B) bool, the iterate met the constraints (module doc, point 3).
      best_step: (B,) int, the iterate returned (0: the start was best).
      n_evaluations: quality evaluations made, S + 1 per grasp (S of them with a gradient).
    """

    centers: jax.Array
    approaches: jax.Array
    q: jax.Array
    q_start: jax.Array
    history: jax.Array
    admissible: jax.Array
    best_step: jax.Array
    n_evaluations: int = struct.field(pytree_node=False, default=0)

    def one(self) -> RefineResult:
        """The result of one grasp: the B axis dropped (axis 1 of `history` and `admissible`)."""
        return self.replace(
            centers=self.centers[0],
            approaches=self.approaches[0],
            q=self.q[0],
            q_start=self.q_start[0],
            history=self.history[:, 0],
            admissible=self.admissible[:, 0],
            best_step=self.best_step[0],
        )


@functools.lru_cache(maxsize=16)
def _adam(learning_rate: float) -> optax.GradientTransformation:
    return optax.adam(learning_rate)


def _objective(x, mesh, gripper, settings, length_scale):
    sq = surface_quality(mesh, x["center"] * length_scale, x["approach"], gripper, settings)
    return jnp.sum(sq.q), sq


@functools.partial(
    jax.jit, static_argnames=("gripper", "settings", "optimizer", "cone_angle", "length_scale")
)
def _step(x, opt_state, mesh, gripper, settings, optimizer, cone_angle, length_scale):
    """One projected ascent step: q and its gradient at x, the update, the constraints."""
    (_, sq), grad = jax.value_and_grad(_objective, has_aux=True)(
        x, mesh, gripper, settings, length_scale
    )
    # Non-finite gradients (none are known, but a degenerate contact must not poison Adam).
    grad = jax.tree.map(lambda g: jnp.where(jnp.isfinite(g), g, 0.0), grad)
    approach = normalize(x["approach"])
    admissible = (
        sq.hit
        & ~sq.overflow
        & (jnp.sum(approach * sq.normal, -1) >= math.cos(cone_angle) - _CONE_SLACK)
    )
    # Ascent: optax minimises, so hand it −∇q.
    updates, opt_state = optimizer.update(jax.tree.map(jnp.negative, grad), opt_state, x)
    moved = optax.apply_updates(x, updates)
    new_approach = project_to_cone(moved["approach"], sq.normal, cone_angle)
    # Start from the surface point (re-projection along the approach), keep only the update's
    # component across the approach: sliding along d changes nothing.
    step = moved["center"] * length_scale - x["center"] * length_scale
    step = step - jnp.sum(step * approach, -1, keepdims=True) * approach
    new_center = sq.surface_point + step
    new_x = {"center": new_center / length_scale, "approach": new_approach}
    point = {"center": sq.surface_point, "approach": approach}
    return new_x, opt_state, sq.q, admissible, point


@functools.partial(jax.jit, static_argnames=("gripper", "settings", "cone_angle"))
def evaluate_grasps(
    mesh: Mesh,
    centers: jax.Array,
    approaches: jax.Array,
    gripper: Gripper = Gripper(),
    settings: Settings = Settings(),
    cone_angle: float = math.radians(30.0),
) -> tuple[SurfaceQuality, jax.Array]:
    """`surface_quality` of grasps (B, 3), (B, 3) and whether each is admissible (pad centre on
    the surface, no overflow, approach within `cone_angle` of the normal there). Jitted; pass
    `settings.for_mesh(mesh)` to share the compile with `refine_grasps`."""
    sq = surface_quality(mesh, centers, approaches, gripper, settings)
    approach = normalize(approaches)
    admissible = (
        sq.hit
        & ~sq.overflow
        & (jnp.sum(approach * sq.normal, -1) >= math.cos(cone_angle) - _CONE_SLACK)
    )
    return sq, admissible


def refine_grasps(
    mesh: Mesh,
    centers: jax.Array,
    approaches: jax.Array,
    *,
    steps: int = 10,
    gripper: Gripper = Gripper(),
    settings: Settings = Settings(),
    cone_angle: float = math.radians(30.0),
    learning_rate: float = 0.05,
    length_scale: float = 0.01,
    optimizer: optax.GradientTransformation | None = None,
) -> RefineResult:
    """Batched gradient ascent on q through the simulator (see the module doc).

    Args:
      mesh: the object (WCS, metres).
      centers: (B, 3) start contact points [m] (on or near the surface), or (3,) for one grasp
        (the result's fields then lose their B axis).
      approaches: (B, 3) or (3,) start approaches, into the object (any length > 0).
      steps: S gradient steps (≥ 0); every grasp gets S + 1 evaluations.
      gripper, settings: as for `grasp_quality` (roll 0); fewer grasps than a chunk
        (`settings.batch_size`) get the fallback's list sizes, as the steps have no fallback.
      cone_angle: half-angle [rad] of the cone about the inward surface normal that the approach
        must stay in, in (0, π/2).
      learning_rate: Adam's step size: the contact point moves about `learning_rate ·
        length_scale` per step (0.5 mm by default) and the approach about `learning_rate` rad.
      length_scale: the unit of the contact point in the optimiser [m].
      optimizer: any optax transformation of {"center", "approach"} (default
        `optax.adam(learning_rate)`); it is given −∇q. It is a static argument of the compiled
        step: pass the same object again to reuse the compile.
    Returns:
      `RefineResult`: the best admissible iterate of each grasp (the start when none beats it)
      and the q history.
    """
    centers, approaches, single = check_grasps("refine_grasps", centers, approaches)
    centers, approaches = jnp.asarray(centers), jnp.asarray(approaches)
    if int(steps) != steps or steps < 0:
        raise ValueError(f"refine_grasps: steps must be a non-negative integer, got {steps!r}")
    if not 0.0 < cone_angle < math.pi / 2:
        raise ValueError(f"refine_grasps: cone_angle must be in (0, π/2) rad, got {cone_angle}")
    mesh = measured(mesh)
    settings = settings.for_mesh(mesh)
    if len(centers) < settings.batch_size:
        # The steps have no overflow fallback, and a batch's lists hold a share per grasp sized
        # for a chunk's average: a few grasps (one alone: its own share) overflow where a chunk
        # would lend them room, and an overflowing iterate is lost (inadmissible). They get the
        # fallback's sizes.
        settings = settings.fallback()
    # One optimiser object per learning rate: it is a static argument of the compiled step.
    optimizer = optimizer or _adam(float(learning_rate))
    x = {"center": centers / length_scale, "approach": normalize(approaches)}
    opt_state = optimizer.init(x)
    history, admissible, points = [], [], []
    for _ in range(int(steps)):
        x, opt_state, q, ok, point = _step(
            x, opt_state, mesh, gripper, settings, optimizer, cone_angle, length_scale
        )
        history.append(q)
        admissible.append(ok)
        points.append(point)
    sq, ok = evaluate_grasps(
        mesh, x["center"] * length_scale, x["approach"], gripper, settings, cone_angle
    )
    history.append(sq.q)
    admissible.append(ok)
    points.append({"center": sq.surface_point, "approach": normalize(x["approach"])})
    history = jnp.stack(history)
    admissible = jnp.stack(admissible)
    # The start always counts (it is what "never worse" is measured against).
    admissible = admissible.at[0].set(True)
    score = jnp.where(admissible, history, -jnp.inf)
    best = jnp.argmax(score, axis=0)
    every_c = jnp.stack([p["center"] for p in points])
    every_d = jnp.stack([p["approach"] for p in points])
    pick = lambda a: jnp.take_along_axis(a, best[None, :, None], axis=0)[0]  # noqa: E731
    best_c, best_d = pick(every_c), pick(every_d)
    # The start is returned as given (not moved onto the surface) when it stays best.
    keep = (best == 0)[:, None]
    best_c = jnp.where(keep, centers, best_c)
    best_d = jnp.where(keep, normalize(approaches), best_d)
    result = RefineResult(
        centers=best_c,
        approaches=best_d,
        q=jnp.max(score, axis=0),
        q_start=history[0],
        history=history,
        admissible=admissible,
        best_step=best,
        n_evaluations=int(steps) + 1,
    )
    return result.one() if single else result

"""Grasps improved by gradient ascent on the network's q̂, from a depth image alone (no mesh).

`refine_with_network` climbs q̂ = network(patch(cloud, c, frame(d))) over the contact point c and
the approach d of a batch of grasps, every grasp independent: the learned counterpart of
`sim.refine.refine_grasps`, for a robot that sees the scene but has no meshes of it.
`refine_plan` refines the best candidates of a `planning.plan_grasps` result and ranks again.

The gradient. The patch builder bins points into 24 × 24 cells of the pad's frame; a cell's mean
follows its points as the frame moves, but a point that crosses into another cell changes the
patch by a jump the derivative never sees, so a slide of the contact point across the surface has
almost no gradient. The patches here are `patches.soft_patches_from_points`: in value exactly the
hard binning's (the network scores the very patch the planner would), in derivative a bilinear
soft binning's (each point splatted onto the four nearest cell centres, cells blending into the
fill value as they empty): a straight-through estimator. `tests/test_refine_network.py` checks
the surrogate, and q̂ of a float64 network on it, against central differences;
`benchmarks/bench_refine_network.py` measures whether its steps climb the simulator's q on the
true meshes, beside random moves of the same size (docs/refinement.md, "Through the network"). From
top-down (SE(2)) starts they do: the approach turns the way q rises, and ten steps raise q by
~0.1 on average, 69 % of grasps up, where random turns lose. From SE(3) starts, whose approach is
already the cloud's normal, every turn loses q, the network's less than random ones; lateral
moves alone are neutral (the network's slope across the surface is within its error).

Constraints, after every step (Adam on the contact point's shift from its start in units of
`length_scale` and on the approach as a 3-vector, as `refine_grasps`):

  * the approach is a unit vector within `cone_angle` of the start's approach (the mean surface
    normal of the cloud under the pad for SE(3) candidates, the viewing axis for SE(2));
  * the contact point moves across the approach only, stays within `max_shift` of its start, and
    is re-anchored on the cloud along the new approach: at the mean depth, along it, of the
    cloud points within one cell (2 r_G / 24) of the approach axis (the cloud of a window of
    pixels cut once about the start, `max_shift` wider than the pad's band, so it holds every
    point a moved pad can bin).

An iterate is admissible when cloud points lie on its axis and it keeps the constraints; the
grasp returned is the best admissible iterate by q̂, the start included, so q̂ never drops.
Whether q̂'s gain is a real gain is the network's accuracy (above).
"""

from __future__ import annotations

import functools
import math
import numbers
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from vacgrasp_jax._deprecation import warn
from vacgrasp_jax.geometry import check_grasps, frame_from_approach, normalize
from vacgrasp_jax.grasping.planning import (
    DOWN_LOOKING_POSE,
    GraspPlan,
    camera_of,
    capped_window,
    depth_bucket,
    host_depth,
)
from vacgrasp_jax.sim.refine import project_to_cone
from vacgrasp_jax.types import Gripper
from vacgrasp_jax.world.camera import Camera
from vacgrasp_jax.world.observation import reach_window, window_clouds
from vacgrasp_jax.world.patches import PATCH_SIZE, soft_patches_from_points

__all__ = ["NetworkRefineResult", "refine_plan", "refine_with_network"]

# Cosine slack of the cone test (float32 round-off on the cone's boundary).
_CONE_SLACK = 1e-5


@struct.dataclass
class NetworkRefineResult:
    """Grasps refined through the network (`refine_with_network`); B grasps, S steps.

    Attributes:
      centers: (B, 3) contact points of the best admissible iterates, on the cloud [m].
      approaches: (B, 3) their unit approaches.
      frames: (B, 3, 3) their GCS axes (rows, roll 0 of `frame_from_approach`).
      q_hat: (B,) their predicted quality (≥ `q_hat_start`).
      q_hat_start: (B,) the prediction at the given grasps.
      history: (S + 1, B) q̂ of every iterate (iterate 0 is the start).
      admissible: (S + 1, B) bool, the iterate met the constraints (iterate 0 always counts).
      best_step: (B,) int, the iterate returned (0: the start was best).
      n_evaluations: network evaluations with a gradient per grasp, S + 1.
    """

    centers: jax.Array
    approaches: jax.Array
    frames: jax.Array
    q_hat: jax.Array
    q_hat_start: jax.Array
    history: jax.Array
    admissible: jax.Array
    best_step: jax.Array
    n_evaluations: int = struct.field(pytree_node=False, default=0)

    def one(self) -> NetworkRefineResult:
        """The result of one grasp: the B axis dropped (axis 1 of `history` and `admissible`)."""
        return self.replace(
            centers=self.centers[0],
            approaches=self.approaches[0],
            frames=self.frames[0],
            q_hat=self.q_hat[0],
            q_hat_start=self.q_hat_start[0],
            history=self.history[:, 0],
            admissible=self.admissible[:, 0],
            best_step=self.best_step[0],
        )


def _anchor(points, valid, c, d, gripper):
    """c moved along d onto the cloud (mean depth along d of the points within one cell of the
    axis through c, within the band), and whether any point was there."""
    cell = 2.0 * gripper.pad_radius / PATCH_SIZE
    rel = points - c[:, None, :]
    along = jnp.sum(rel * d[:, None, :], axis=-1)
    across2 = jnp.sum(rel * rel, axis=-1) - along * along
    near = valid & (across2 <= cell * cell) & (jnp.abs(along) <= gripper.band_height)
    count = jnp.sum(near, axis=-1)
    shift = jnp.sum(jnp.where(near, along, 0.0), axis=-1) / jnp.maximum(count, 1)
    return c + shift[:, None] * d, count > 0


@functools.partial(
    jax.jit,
    static_argnames=(
        "apply",
        "gripper",
        "window",
        "steps",
        "cone_angle",
        "learning_rate",
        "length_scale",
        "max_shift",
    ),
)
def _refine(
    variables,
    depth,
    pose,
    centers,
    approaches,
    camera,
    *,
    apply,
    gripper,
    window,
    steps,
    cone_angle,
    learning_rate,
    length_scale,
    max_shift,
):
    points, valid = window_clouds(depth, pose, centers, camera, window)
    axis = normalize(approaches)
    cos_cone = math.cos(cone_angle)
    optimizer = optax.adam(learning_rate)

    def objective(x):
        c = centers + x["shift"] * length_scale
        d = normalize(x["approach"])
        frames = jax.vmap(frame_from_approach)(d)
        q = apply(variables, soft_patches_from_points(points, valid, c, frames, gripper))
        return jnp.sum(q), q

    def body(carry, index):
        x, state = carry
        (_, q), grad = jax.value_and_grad(objective, has_aux=True)(x)
        grad = jax.tree.map(lambda g: jnp.where(jnp.isfinite(g), g, 0.0), grad)
        c = centers + x["shift"] * length_scale
        d = normalize(x["approach"])
        _, on_cloud = _anchor(points, valid, c, d, gripper)
        admissible = (
            on_cloud
            & (jnp.linalg.norm(c - centers, axis=-1) <= max_shift * (1.0 + 1e-4))
            & (jnp.sum(d * axis, axis=-1) >= cos_cone - _CONE_SLACK)
            & jnp.isfinite(q)
        ) | (index == 0)
        # Ascent: optax minimises, so hand it −∇q̂.
        updates, state = optimizer.update(jax.tree.map(jnp.negative, grad), state, x)
        moved = optax.apply_updates(x, updates)
        new_d = project_to_cone(moved["approach"], axis, cone_angle)
        step = (moved["shift"] - x["shift"]) * length_scale
        step = step - jnp.sum(step * d, axis=-1, keepdims=True) * d
        offset = c + step - centers
        reach = jnp.linalg.norm(offset, axis=-1, keepdims=True)
        offset = offset * jnp.minimum(1.0, max_shift / jnp.maximum(reach, 1e-12))
        new_c, _ = _anchor(points, valid, centers + offset, new_d, gripper)
        new_x = {"shift": (new_c - centers) / length_scale, "approach": new_d}
        return (new_x, state), (q, admissible, c, d)

    # The contact as a shift from its start (in `length_scale`): iterate 0 is the start, exactly.
    x0 = {"shift": jnp.zeros_like(centers), "approach": axis}
    _, (history, admissible, every_c, every_d) = jax.lax.scan(
        body, (x0, optimizer.init(x0)), jnp.arange(steps + 1)
    )
    score = jnp.where(admissible, history, -jnp.inf)
    best = jnp.argmax(score, axis=0)
    pick = lambda a: jnp.take_along_axis(a, best[None, :, None], axis=0)[0]  # noqa: E731
    best_c = jnp.where((best == 0)[:, None], centers, pick(every_c))
    best_d = jnp.where((best == 0)[:, None], axis, pick(every_d))
    return (
        best_c,
        best_d,
        jax.vmap(frame_from_approach)(best_d),
        jnp.max(score, axis=0),
        history[0],
        history,
        admissible,
        best,
    )


@functools.lru_cache(maxsize=16)
def _mean_apply(applies: tuple) -> Any:
    """`apply(variables, patches)` of the mean q̂ of several networks (one object per tuple, so
    one compile of `_refine` per set of architectures)."""

    def apply(variables, patches):
        return sum(f(v, patches) for f, v in zip(applies, variables)) / len(applies)

    return apply


def _check_positive(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not value > 0:
        raise ValueError(f"refine_with_network: {name} must be positive, got {value!r}")
    return float(value)


def _is_predictor(x: Any) -> bool:
    return hasattr(x, "functional") or (
        isinstance(x, list | tuple) and len(x) > 0 and all(hasattr(p, "functional") for p in x)
    )


def refine_with_network(
    depth: jax.Array | np.ndarray,
    intrinsics: Camera | Any,
    predictor: Any,
    centers: jax.Array | np.ndarray,
    approaches: jax.Array | np.ndarray,
    *,
    camera_pose: jax.Array | np.ndarray | None = None,
    steps: int = 10,
    cone_angle: float = math.radians(15.0),
    learning_rate: float = 0.05,
    length_scale: float = 0.01,
    max_shift: float = 0.01,
    gripper: Gripper = Gripper(),
    min_depth: float | None = None,
) -> NetworkRefineResult:
    """Batched gradient ascent on the network's q̂ from a depth image (see the module doc).

    Args:
      depth: (H, W) depth image [m], 0 = no return; intrinsics: (fx, fy, cx, cy) or a `Camera`.
      predictor: a JAX `checkpoint.Predictor` (`load_model`): the gradient needs JAX's network;
        or a sequence of them, to climb their mean q̂ (an ensemble: where one network's q̂ rises
        by an artefact of its own, the others need not follow). (Before 0.2 it came first; that
        order still works, with a DeprecationWarning.)
      centers: (B, 3) start contact points on the cloud [m]; approaches: (B, 3) start approaches,
        both in the frame of `plan_grasps` with the same `camera_pose` (the camera frame without
        one, the world frame with one), e.g. a plan's `centers` and `approaches`; or (3,) each
        for one grasp (the result's fields then lose their B axis).
      camera_pose: (4, 4) camera-to-world transform, or None (a camera looking straight down).
      steps: S gradient steps (S + 1 evaluations per grasp); cone_angle: half-angle [rad] about
        the start approach; learning_rate: Adam's step (the contact moves about
        `learning_rate · length_scale` per step, 0.5 mm by default, the approach about
        `learning_rate` rad); max_shift: the farthest the contact may move from its start [m].
      gripper: the network's training gripper (r_G and H of the patches).
      min_depth: the nearest depth the window must serve [m] (None: the image's nearest return,
        rounded down to a power of 2^(1/4), as `plan_grasps`).
    Returns:
      `NetworkRefineResult`, in the frame the grasps were given in.
    Raises:
      ValueError: one line, for shapes, counts or values that cannot be used.
    """
    if _is_predictor(depth) and not _is_predictor(predictor):
        warn(
            "refine_with_network(predictor, depth, intrinsics, ...) is deprecated; the predictor "
            "now follows the image: refine_with_network(depth, intrinsics, predictor, ...)"
        )
        depth, intrinsics, predictor = intrinsics, predictor, depth
    predictors = tuple(predictor) if isinstance(predictor, list | tuple) else (predictor,)
    for one in predictors:
        if not hasattr(one, "functional"):
            raise ValueError(
                "refine_with_network: the predictor must be a JAX model (`load_model`), not "
                f"{type(one).__name__}"
            )
    centers, approaches, single = check_grasps("refine_with_network", centers, approaches)
    if isinstance(steps, bool) or not isinstance(steps, numbers.Integral) or steps < 0:
        raise ValueError(
            f"refine_with_network: steps must be a non-negative integer, got {steps!r}"
        )
    if not 0.0 < cone_angle < math.pi / 2:
        raise ValueError(f"refine_with_network: cone_angle must be in (0, π/2), got {cone_angle}")
    for name, value in (
        ("learning_rate", learning_rate),
        ("length_scale", length_scale),
        ("max_shift", max_shift),
    ):
        _check_positive(name, value)
    host = host_depth(depth, "refine_with_network")
    camera = camera_of(intrinsics, host.shape, "refine_with_network")
    if camera_pose is None:
        # plan_grasps' camera-frame results: the down-looking table frame turned by `to_out`.
        pose = DOWN_LOOKING_POSE
        to_out = pose[:3, :3].T
    else:
        pose = np.asarray(camera_pose, np.float32)
        to_out = np.eye(3, dtype=np.float32)
    # As plan_grasps: the window sized at the nearest depth, rounded down (few compiles).
    nearest = depth_bucket(float(host[host > 0].min())) if min_depth is None else float(min_depth)
    reach = math.hypot(gripper.pad_radius * math.sqrt(2.0), gripper.band_height) + max_shift
    window = capped_window(reach_window(camera, reach, nearest), camera)
    parts = [one.functional() for one in predictors]
    apply = _mean_apply(tuple(a for a, _ in parts))
    variables = tuple(v for _, v in parts)
    out = _refine(
        variables,
        jnp.asarray(host),
        jnp.asarray(pose),
        jnp.asarray(centers @ to_out),
        jnp.asarray(approaches @ to_out),
        camera,
        apply=apply,
        gripper=gripper,
        window=window,
        steps=int(steps),
        cone_angle=float(cone_angle),
        learning_rate=float(learning_rate),
        length_scale=float(length_scale),
        max_shift=float(max_shift),
    )
    best_c, best_d, frames, q_hat, q_start, history, admissible, best = out
    to_out = jnp.asarray(to_out)
    result = NetworkRefineResult(
        centers=best_c @ to_out.T,
        approaches=best_d @ to_out.T,
        frames=frames @ to_out.T,
        q_hat=q_hat,
        q_hat_start=q_start,
        history=history,
        admissible=admissible,
        best_step=best,
        n_evaluations=int(steps) + 1,
    )
    return result.one() if single else result


def refine_plan(
    plan: GraspPlan,
    depth: jax.Array | np.ndarray,
    intrinsics: Camera | Any,
    predictor: Any,
    *,
    top_k: int = 8,
    camera_pose: jax.Array | np.ndarray | None = None,
    **options: Any,
) -> tuple[GraspPlan, NetworkRefineResult]:
    """The plan with its `top_k` best valid grasps refined through the network and ranked again.

    The refined grasps replace their starts (points, approaches, frames, q̂; their patches and
    pixels stay the starts'), and the plan is sorted by q̂ again. `camera_pose` must be the one
    the plan was made with; `options` go to `refine_with_network`.
    """
    if isinstance(top_k, bool) or not isinstance(top_k, numbers.Integral) or top_k < 1:
        raise ValueError(f"refine_plan: top_k must be a positive integer, got {top_k!r}")
    k = min(int(top_k), plan.n_valid)
    if k == 0:
        raise ValueError("refine_plan: the plan has no valid grasp")
    result = refine_with_network(
        depth,
        intrinsics,
        predictor,
        np.asarray(plan.centers[:k]),
        np.asarray(plan.approaches[:k]),
        camera_pose=camera_pose,
        **options,
    )
    scores = plan.scores.at[:k].set(result.q_hat)
    order = jnp.argsort(-scores, stable=True)
    refined = plan.replace(
        centers=plan.centers.at[:k].set(result.centers)[order],
        approaches=plan.approaches.at[:k].set(result.approaches)[order],
        frames=plan.frames.at[:k].set(result.frames)[order],
        scores=scores[order],
        pixels=plan.pixels[order],
        valid=plan.valid[order],
        patches=plan.patches[order],
    )
    return refined, result

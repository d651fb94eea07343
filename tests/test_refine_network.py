"""Refinement through the network (`grasping.refine_network`) and its soft patch gradient
(`patches.soft_patches_from_points`)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import small_model

from vacgrasp_jax.geometry import frame_from_approach
from vacgrasp_jax.grasping.planning import DOWN_LOOKING_POSE, plan_grasps
from vacgrasp_jax.grasping.refine_network import refine_plan, refine_with_network
from vacgrasp_jax.learn.checkpoint import Predictor
from vacgrasp_jax.learn.models import create_model
from vacgrasp_jax.types import Gripper
from vacgrasp_jax.world.camera import Camera
from vacgrasp_jax.world.patches import patches_from_points, soft_patches_from_points

GRIPPER = Gripper()
CAMERA = Camera(width=64, height=48, fx=70.0, fy=70.0, cx=31.5, cy=23.5, noise=0.0)


def bumpy_cloud(n: int = 2000, seed: int = 0) -> np.ndarray:
    """Points of a tilted plane with a bump, around the origin, in WCS [m]."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-0.04, 0.04, (n, 2))
    z = 0.2 * xy[:, 0] - 0.1 * xy[:, 1] + 0.008 * np.exp(-np.sum((xy - 0.005) ** 2, 1) / 2e-4)
    return np.concatenate([xy, z[:, None]], axis=1)


def bumpy_depth() -> np.ndarray:
    """Depth image of a table 0.5 m below a down-looking camera with a smooth bump on it."""
    v, u = np.mgrid[0 : CAMERA.height, 0 : CAMERA.width].astype(np.float64)
    x, y = (u - CAMERA.cx) / CAMERA.fx * 0.5, (v - CAMERA.cy) / CAMERA.fy * 0.5
    return (0.5 - 0.03 * np.exp(-(x**2 + y**2) / (2 * 0.03**2))).astype(np.float32)


@pytest.fixture(scope="module")
def predictor() -> Predictor:
    config = small_model()
    return Predictor(config, {}, 0, {}, create_model(config, seed=3))


def test_soft_patches_are_the_hard_patches_in_value():
    points = jnp.asarray(bumpy_cloud(), jnp.float32)
    valid = jnp.ones(len(points), bool)
    centers = jnp.asarray([[0.0, 0.0, 0.0], [0.01, -0.004, 0.002], [0.2, 0.2, 0.0]], jnp.float32)
    approaches = jnp.asarray([[0.0, 0.0, -1.0], [0.1, 0.2, -1.0], [0.0, 0.0, -1.0]])
    frames = jax.vmap(frame_from_approach)(
        approaches / jnp.linalg.norm(approaches, axis=1)[:, None]
    )
    hard = patches_from_points(points, valid, centers, frames, GRIPPER)
    soft = jax.jit(soft_patches_from_points, static_argnames="gripper")(
        points, valid, centers, frames, gripper=GRIPPER
    )
    # The same binning in another program: equal up to float32 round-off of the coordinates.
    np.testing.assert_allclose(np.asarray(soft), np.asarray(hard), rtol=1e-6, atol=1e-9)


def of_the_grasp(readout):
    """f(center, approach) = readout(surrogate patch (3, 24, 24)) of one grasp on a fixed bumpy
    cloud, in float64, jitted."""
    points = jnp.asarray(bumpy_cloud(seed=1), jnp.float64)
    valid = jnp.ones(len(points), bool)

    @jax.jit
    def f(center, approach):
        frame = frame_from_approach(approach / jnp.linalg.norm(approach))[None]
        soft = soft_patches_from_points(
            points, valid, center[None], frame, GRIPPER, straight_through=False
        )
        return readout(soft)

    return f


# NumPy float64: they become float64 JAX arrays inside the x64 tests.
CENTER = np.array([0.003, -0.002, 0.001])
APPROACH = np.array([0.1, -0.15, -1.0])


def gradient_and_central_differences(f, step):
    """(∂f/∂center, ∂f/∂approach) at (CENTER, APPROACH) by jax.grad, and the same by central
    differences of f."""
    c, d = jnp.asarray(CENTER), jnp.asarray(APPROACH)
    assert c.dtype == d.dtype == jnp.float64
    grads = jax.jit(jax.grad(f, argnums=(0, 1)))(c, d)
    e = jnp.eye(3) * step
    fd_c = jnp.stack([f(c + e[k], d) - f(c - e[k], d) for k in range(3)])
    fd_d = jnp.stack([f(c, d + e[k]) - f(c, d - e[k]) for k in range(3)])
    return grads, (fd_c / (2 * step), fd_d / (2 * step))


@pytest.mark.slow  # covered by the q̂ test below, which checks this derivative through a network
def test_soft_patch_gradient_matches_finite_differences(x64):
    """The surrogate's derivative (what the straight-through patches hand back) against central
    differences of the surrogate itself, in float64, in the contact point and the approach."""
    weights = jnp.asarray(np.random.default_rng(2).normal(size=(3, 24, 24)))
    f = of_the_grasp(lambda soft: jnp.sum(weights * soft[0]))
    # Small steps: the bilinear weights have kinks on the cell-centre lines (a point lies within
    # 1e-6 m of one for some coordinates of this cloud).
    (grad_c, grad_d), (fd_c, fd_d) = gradient_and_central_differences(f, step=1e-8)
    np.testing.assert_allclose(grad_c, fd_c, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(grad_d, fd_d, rtol=1e-5, atol=1e-6)
    assert float(jnp.linalg.norm(grad_c[:2])) > 0  # a slide across the surface has a gradient


def test_q_hat_gradient_through_the_network_matches_finite_differences(x64):
    """q̂ of a float64 network on the surrogate patches, as a function of the grasp: its
    gradient (what refinement climbs, up to the straight-through values) against central
    differences, in the contact point and the approach."""
    config = small_model(dtype="float64")
    apply, variables = Predictor(config, {}, 0, {}, create_model(config, seed=3)).functional()
    q_hat = of_the_grasp(lambda soft: apply(variables, soft)[0])
    assert q_hat(CENTER, APPROACH).dtype == jnp.float64
    # Small steps: the bilinear weights and the LeakyReLUs have kinks.
    (grad_c, grad_d), (fd_c, fd_d) = gradient_and_central_differences(q_hat, step=1e-7)
    np.testing.assert_allclose(grad_c, fd_c, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(grad_d, fd_d, rtol=1e-4, atol=1e-6)
    assert float(jnp.linalg.norm(grad_c)) > 0 and float(jnp.linalg.norm(grad_d)) > 0


@pytest.fixture(scope="module")
def refined(predictor):
    depth = bumpy_depth()
    plan = plan_grasps(depth, CAMERA, predictor, n_candidates=16, mode="se3", seed=0)
    new_plan, result = refine_plan(plan, depth, CAMERA, predictor, top_k=8, steps=6)
    return depth, plan, new_plan, result


def test_refinement_never_lowers_q_hat_and_keeps_its_constraints(refined):
    depth, plan, new_plan, result = refined
    cone, shift = math.radians(15.0), 0.01
    history, ok = np.asarray(result.history), np.asarray(result.admissible)
    assert history.shape == (7, 8) and np.all(np.isfinite(history))
    assert np.all(np.asarray(result.q_hat) >= np.asarray(result.q_hat_start))
    np.testing.assert_allclose(result.q_hat_start, plan.scores[:8], atol=1e-5)
    best = np.asarray(result.best_step)
    np.testing.assert_allclose(result.q_hat, history[best, np.arange(8)], atol=1e-6)
    start_d = np.asarray(plan.approaches[:8])
    d = np.asarray(result.approaches)
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-5)
    assert np.all(np.sum(d * start_d, axis=1) >= math.cos(cone) - 1e-5)
    moved = np.linalg.norm(np.asarray(result.centers) - np.asarray(plan.centers[:8]), axis=1)
    assert np.all(moved <= shift * (1 + 1e-3))
    assert ok[0].all() and result.n_evaluations == 7
    # The refined plan: the refined grasps, sorted by q̂ again, nothing lost.
    q = np.asarray(new_plan.scores)
    assert np.all(np.diff(q[np.isfinite(q)]) <= 0) and new_plan.n_valid == plan.n_valid
    for c, qh in zip(np.asarray(result.centers), np.asarray(result.q_hat)):
        i = int(np.argmin(np.linalg.norm(np.asarray(new_plan.centers) - c, axis=1)))
        assert abs(float(new_plan.scores[i]) - float(qh)) < 1e-6


def test_refined_contact_stays_on_the_cloud(refined):
    """The refined contact point lies on the observed surface (the bump), within the depth of a
    cell's slope, in the camera frame of the plan."""
    depth, _, _, result = refined
    c = np.asarray(result.centers, np.float64)
    col = np.round(CAMERA.cx + CAMERA.fx * c[:, 0] / c[:, 2]).astype(int)
    row = np.round(CAMERA.cy + CAMERA.fy * c[:, 1] / c[:, 2]).astype(int)
    assert np.all(np.abs(depth[row, col] - c[:, 2]) < 2e-3)


def test_steps_raise_the_networks_prediction(refined):
    """The straight-through gradient points uphill in q̂ itself: most grasps end above their
    start (ties where the start was a local maximum)."""
    _, _, _, result = refined
    assert np.mean(np.asarray(result.q_hat) > np.asarray(result.q_hat_start) + 1e-6) >= 0.5


def test_camera_and_world_frames_agree(refined, predictor):
    """Given in the camera frame (no pose) or in the world frame of a down-looking pose, the same
    grasps refine to the same grasps."""
    depth, plan, _, result = refined
    rotation = DOWN_LOOKING_POSE[:3, :3]
    world = refine_with_network(
        depth,
        CAMERA,
        predictor,
        np.asarray(plan.centers[:8]) @ rotation.T,
        np.asarray(plan.approaches[:8]) @ rotation.T,
        camera_pose=DOWN_LOOKING_POSE,
        steps=6,
    )
    np.testing.assert_allclose(world.q_hat, result.q_hat, atol=1e-6)
    np.testing.assert_allclose(np.asarray(world.centers) @ rotation, result.centers, atol=1e-6)


def test_bad_input_is_one_clear_error(predictor):
    depth = bumpy_depth()
    good = np.zeros((2, 3), np.float32)
    with pytest.raises(ValueError, match="must be a JAX model"):
        refine_with_network(depth, CAMERA, lambda p: p.sum(), good, good)
    with pytest.raises(ValueError, match="non-zero"):
        refine_with_network(depth, CAMERA, predictor, good, good)
    with pytest.raises(ValueError, match="steps"):
        refine_with_network(depth, CAMERA, predictor, good, good + 1, steps=-1)
    with pytest.raises(ValueError, match="cone_angle"):
        refine_with_network(depth, CAMERA, predictor, good, good + 1, cone_angle=2.0)


def test_refine_policies_are_made_by_name(predictor):
    from vacgrasp_jax.grasping.policies import METHODS, REFINE_TOP_K, make_policy

    for method in ("gacnn-se2-refine", "cnn-se3-refine"):
        assert method in METHODS
        policy = make_policy(method, models={"gacnn": predictor, "cnn": predictor})
        assert policy.refine_top_k == REFINE_TOP_K and policy.mode == method.split("-")[1]
    assert make_policy("gacnn-se2", models={"gacnn": predictor}).refine_top_k == 0

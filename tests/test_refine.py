"""Gradient refinement through the simulator (`sim.refine`)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vacgrasp_jax import Gripper, Settings, grasp_quality, make_object, mesh_from_arrays
from vacgrasp_jax.sim.refine import (
    evaluate_grasps,
    project_to_cone,
    refine_grasps,
    surface_quality,
)
from vacgrasp_jax.world.sampling import sample_surface_grasps

CONE = math.radians(30.0)


@pytest.fixture(scope="module")
def capsule():
    tm = make_object("capsule")
    mesh = mesh_from_arrays(tm.vertices, tm.faces)
    centers, approaches = sample_surface_grasps(tm, 8, seed=3, cone_angle=math.radians(25))
    return mesh, centers, approaches


@pytest.fixture(scope="module")
def refined(capsule):
    mesh, centers, approaches = capsule
    return refine_grasps(mesh, centers, approaches, steps=4, cone_angle=CONE, learning_rate=0.1)


def test_project_to_cone():
    axis = jnp.array([[0.0, 0.0, 1.0]] * 3)
    d = jnp.array([[0.1, 0.0, 1.0], [1.0, 0.0, 0.2], [0.0, 0.0, -1.0]])
    project = jax.jit(project_to_cone, static_argnums=2)  # one program, not one per eager op
    out = np.asarray(project(d, axis, math.radians(20)))
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), 1.0, rtol=1e-6)
    np.testing.assert_allclose(out[0], np.asarray(d[0]) / np.linalg.norm(d[0]), rtol=1e-6)
    cos = out @ np.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(cos[1:], math.cos(math.radians(20)), rtol=1e-6)
    assert out[1, 0] > 0 and abs(out[1, 1]) < 1e-6  # same azimuth as the input
    grad = jax.jit(jax.grad(lambda d: project_to_cone(d, axis, 0.3).sum()))(d)
    assert np.all(np.isfinite(np.asarray(grad)))


@pytest.mark.slow
def test_refine_never_worse_and_constraints(capsule, refined):
    """~70 s on 2 cores, nearly all of it the compile of the gradient step."""
    mesh, centers, approaches = capsule
    r = refined
    q0 = np.asarray(grasp_quality(mesh, centers, approaches).q)
    np.testing.assert_allclose(np.asarray(r.q_start), q0, atol=1e-5)
    assert np.all(np.asarray(r.q) >= q0 - 1e-6)
    assert np.all(np.isfinite(np.asarray(r.history)))
    assert r.history.shape == (5, 8) and r.n_evaluations == 5
    # The returned grasp's q is what grasp_quality gives there.
    q1 = np.asarray(grasp_quality(mesh, r.centers, r.approaches).q)
    np.testing.assert_allclose(q1, np.asarray(r.q), atol=2e-3)
    # Constraints at the returned grasps: unit approach in the cone about the surface normal
    # measured there, contact point on the surface (the pad centre's hit is at height 0).
    settings = Settings().for_mesh(mesh)
    sq, _ = evaluate_grasps(mesh, r.centers, r.approaches, Gripper(), settings, CONE)
    d = np.asarray(r.approaches)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, rtol=1e-5)
    moved = np.asarray(r.best_step) > 0
    cos = np.sum(d * np.asarray(sq.normal), axis=1)
    assert np.all(cos[moved] >= math.cos(CONE) - 1e-4)
    assert np.all(np.asarray(sq.hit))
    np.testing.assert_allclose(
        np.asarray(sq.surface_point)[moved], np.asarray(r.centers)[moved], atol=1e-5
    )
    # Every admissible iterate met the cone where it was evaluated; refinement helped here.
    assert np.asarray(r.admissible).all(axis=0).mean() >= 0.5
    assert np.mean(np.asarray(r.q) - q0) > 0.01


def test_refine_bad_input(capsule):
    """Rejected before anything compiles."""
    mesh, centers, approaches = capsule
    with pytest.raises(ValueError, match="steps"):
        refine_grasps(mesh, centers, approaches, steps=-1)
    with pytest.raises(ValueError, match="cone_angle"):
        refine_grasps(mesh, centers, approaches, cone_angle=2.0)
    with pytest.raises(ValueError, match=r"\(3,\) or \(B, 3\)"):
        refine_grasps(mesh, centers[:, :2], approaches[:, :2])
    with pytest.raises(ValueError, match="finite"):
        refine_grasps(mesh, centers * np.nan, approaches)


def _fd_check(mesh, center, approach, h):
    """Gradient of q in (center, approach) vs central differences, float64."""

    @jax.jit  # one program for the twelve evaluations (op by op they took minutes)
    def q(c, d):
        return surface_quality(mesh, c[None], d[None], Gripper(), Settings()).q[0]

    grad = jax.jit(jax.grad(q, argnums=(0, 1)))(center, approach)
    fd = []
    for which in range(2):
        row = []
        for k in range(3):
            e = jnp.zeros(3, jnp.float64).at[k].set(h)
            args_p = [center, approach]
            args_m = [center, approach]
            args_p[which] = args_p[which] + e
            args_m[which] = args_m[which] - e
            row.append((q(*args_p) - q(*args_m)) / (2 * h))
        fd.append(np.array(row))
    return [np.asarray(g) for g in grad], fd


@pytest.mark.slow
def test_gradients_match_central_differences():
    """On a sphere (smooth, full contact, a feasible and an infeasible tilt) in float64."""
    with jax.enable_x64():
        tm = make_object("sphere")
        mesh = mesh_from_arrays(tm.vertices, tm.faces)
        mesh = jax.tree.map(lambda x: x.astype(jnp.float64) if x.dtype == jnp.float32 else x, mesh)
        top = np.array([0.0, 0.0, tm.vertices[:, 2].max()])
        for tilt in (0.15, 0.45):  # rad: inside and outside the friction cone
            approach = jnp.array([math.sin(tilt), 0.3 * math.sin(tilt), -math.cos(tilt)])
            center = jnp.asarray(top + np.array([0.002, -0.001, 0.0]), jnp.float64)
            grad, fd = _fd_check(mesh, center, approach, 1e-6)
            for g, f in zip(grad, fd):
                # The QP runs a fixed 12 iterations: the envelope gradient is exact at its
                # optimum only, so agreement is to about 1% of the gradient's norm.
                assert np.all(np.isfinite(g))
                assert np.linalg.norm(g - f) <= 0.03 * np.linalg.norm(f) + 1e-6, (g, f)


@pytest.mark.slow
def test_gradients_finite_everywhere(capsule):
    """Random grasps, off-surface and grazing ones included: finite gradients."""
    mesh, centers, approaches = capsule
    rng = np.random.default_rng(0)
    c = np.concatenate([centers, centers + rng.normal(0, 0.02, centers.shape)])
    d = np.concatenate([approaches, rng.normal(size=approaches.shape)])

    def total(c, d):
        return surface_quality(mesh, c, d, Gripper(), Settings()).q.sum()

    gc, gd = jax.grad(total, argnums=(0, 1))(
        jnp.asarray(c, jnp.float32), jnp.asarray(d, jnp.float32)
    )
    assert np.all(np.isfinite(np.asarray(gc))) and np.all(np.isfinite(np.asarray(gd)))


@pytest.mark.slow
def test_one_grasp_is_a_batch_of_one_and_refines_as_in_a_batch(capsule, refined):
    """(3,) in, the fields of a batch of one out, without the batch axis; and the same iterates
    as the grasp had in the batch of eight (few grasps get room enough not to overflow)."""
    mesh, centers, approaches = capsule
    alone = refine_grasps(mesh, centers[0], approaches[0], steps=4, cone_angle=CONE,
                          learning_rate=0.1)  # fmt: skip
    np.testing.assert_allclose(alone.history, refined.history[:, 0], atol=1e-5)
    np.testing.assert_allclose(alone.centers, refined.centers[0], atol=1e-5)
    kwargs = dict(steps=2, cone_angle=CONE, learning_rate=0.1)
    one = refine_grasps(mesh, centers[0], approaches[0], **kwargs)
    batch = refine_grasps(mesh, centers[:1], approaches[:1], **kwargs)
    assert one.centers.shape == (3,) and one.q.shape == () and one.history.shape == (3,)
    for name in ("centers", "approaches", "q", "q_start", "best_step"):
        np.testing.assert_array_equal(np.asarray(getattr(one, name)), getattr(batch, name)[0])
    np.testing.assert_array_equal(np.asarray(one.history), np.asarray(batch.history[:, 0]))
    np.testing.assert_array_equal(np.asarray(one.admissible), np.asarray(batch.admissible[:, 0]))

"""Gripper-design gradients: d(mean q over an object set) / d(vacuum radius, pad radius, μ).

The continuous parameters live in a `GripperParams` pytree beside a static `Gripper` that fixes
the layout's counts (`GripperDesign`, see `types`), so `jax.grad` with respect to them works and
every value of them shares one compiled program; `Gripper()` and its callers are untouched (their
programs hold the same arrays as before).

What the gradient is. It is the pathwise derivative of each grasp's q: exact (checked against
central differences in float64, `tests/test_design.py`) wherever the grasp's contact set does not
change with the parameters. Rings and profile samples move with the radii, and a pad triangle's
contact is a yes/no test, so the mean q over many grasps also has small jumps (a ring leaving the
surface at an edge) that no pathwise gradient sees; `design_cup` compares the gradient with
central differences of the mean at a finite step on its grid and reports both.

`optimize_design` is projected Adam on (r_v, r_G) (μ optionally), kept inside box bounds and
r_G ≥ r_v + `min_margin`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax

from vacgrasp_jax.sim.quality import batch_quality
from vacgrasp_jax.types import Gripper, GripperDesign, GripperParams, Mesh, Settings

__all__ = ["DesignPath", "design_value_and_grad", "mean_quality", "optimize_design"]


@functools.partial(jax.jit, static_argnames=("static", "settings"))
def _mesh_quality(params, mesh, centers, approaches, static, settings):
    rolls = jnp.zeros(centers.shape[0], centers.dtype)
    result = batch_quality(
        mesh, centers, approaches, rolls, GripperDesign(params, static), settings, True
    )
    return jnp.sum(result.q), jnp.sum(result.overflow)


@functools.partial(jax.jit, static_argnames=("static", "settings"))
def _mesh_value_and_grad(params, mesh, centers, approaches, static, settings):
    def total(p):
        return _mesh_quality(p, mesh, centers, approaches, static, settings)[0]

    return jax.value_and_grad(total)(params)


def _grasp_arrays(grasps):
    return [(jnp.asarray(c, jnp.float32), jnp.asarray(d, jnp.float32)) for c, d in grasps]


def mean_quality(
    params: GripperParams,
    meshes: Sequence[Mesh],
    grasps: Sequence[tuple[np.ndarray, np.ndarray]],
    static: Gripper = Gripper(),
    settings: Settings = Settings(),
) -> float:
    """Mean q (roll 0) of the grasps `grasps[i]` = (centers (n_i, 3), approaches (n_i, 3)) on
    `meshes[i]`, for the gripper `params` on the layout of `static`. `settings` must give every
    list size (one program serves meshes of one face bucket)."""
    total, count = 0.0, 0
    for mesh, (c, d) in zip(meshes, _grasp_arrays(grasps)):
        q, _ = _mesh_quality(params, mesh, c, d, static, settings)
        total += float(q)
        count += c.shape[0]
    return total / count


def design_value_and_grad(
    params: GripperParams,
    meshes: Sequence[Mesh],
    grasps: Sequence[tuple[np.ndarray, np.ndarray]],
    static: Gripper = Gripper(),
    settings: Settings = Settings(),
) -> tuple[float, GripperParams]:
    """The mean q of `mean_quality` and its gradient with respect to `params` (a GripperParams
    of floats), summed mesh by mesh (one compiled program)."""
    total, grad, count = 0.0, None, 0
    for mesh, (c, d) in zip(meshes, _grasp_arrays(grasps)):
        v, g = _mesh_value_and_grad(params, mesh, c, d, static, settings)
        total += float(v)
        grad = g if grad is None else jax.tree.map(jnp.add, grad, g)
        count += c.shape[0]
    return total / count, jax.tree.map(lambda x: float(x) / count, grad)


@dataclasses.dataclass
class DesignPath:
    """The iterates of `optimize_design`: params (list of GripperParams of floats), values (mean q
    at each), grads (the gradient at each)."""

    params: list[GripperParams]
    values: list[float]
    grads: list[GripperParams]

    @property
    def best(self) -> tuple[GripperParams, float]:
        i = int(np.argmax(self.values))
        return self.params[i], self.values[i]


def _project(p: GripperParams, bounds, min_margin: float) -> GripperParams:
    (v_lo, v_hi), (g_lo, g_hi), (m_lo, m_hi) = bounds
    r_v = float(np.clip(p.vacuum_radius, v_lo, v_hi))
    r_g = float(np.clip(p.pad_radius, max(g_lo, r_v + min_margin), g_hi))
    mu = float(np.clip(p.friction, m_lo, m_hi))
    return GripperParams(r_v, r_g, mu)


def optimize_design(
    start: GripperParams,
    meshes: Sequence[Mesh],
    grasps: Sequence[tuple[np.ndarray, np.ndarray]],
    *,
    steps: int = 10,
    learning_rate: float = 1e-3,
    bounds: tuple[tuple[float, float], ...] = ((0.01, 0.03), (0.012, 0.04), (0.5, 0.5)),
    min_margin: float = 0.002,
    static: Gripper = Gripper(),
    settings: Settings = Settings(),
) -> DesignPath:
    """Projected Adam ascent of the mean q over (r_v, r_G, μ) within `bounds` ((lo, hi) per
    parameter [m, m, –]; equal bounds fix a parameter) and r_G ≥ r_v + `min_margin`.
    `learning_rate` is Adam's step [m] (μ's step is that × 100). Returns every iterate."""
    scale = GripperParams(1.0, 1.0, 0.01)  # μ in units of 0.01: one step size for all
    optimizer = optax.adam(learning_rate)
    x = jax.tree.map(lambda v, s: jnp.asarray(v / s), _project(start, bounds, min_margin), scale)
    state = optimizer.init(x)
    path = DesignPath([], [], [])
    for step in range(steps + 1):
        p = jax.tree.map(lambda v, s: float(v) * s, x, scale)
        value, grad = design_value_and_grad(GripperParams.of(p), meshes, grasps, static, settings)
        path.params.append(p)
        path.values.append(value)
        path.grads.append(grad)
        if step == steps:
            break
        g = jax.tree.map(lambda v, s: -jnp.asarray(v * s), grad, scale)
        updates, state = optimizer.update(g, state, x)
        moved = jax.tree.map(lambda v, s: float(v) * s, optax.apply_updates(x, updates), scale)
        x = jax.tree.map(
            lambda v, s: jnp.asarray(v / s), _project(moved, bounds, min_margin), scale
        )
    return path


def check_bounds(bounds, min_margin: float) -> None:
    """Raise ValueError on bounds that admit no gripper."""
    (v_lo, v_hi), (g_lo, g_hi), (m_lo, m_hi) = bounds
    ok = 0 < v_lo <= v_hi and g_lo <= g_hi and g_hi >= v_lo + min_margin and 0 <= m_lo <= m_hi
    if not (ok and all(math.isfinite(x) for pair in bounds for x in pair)):
        raise ValueError(f"design bounds admit no gripper: {bounds}, min_margin={min_margin}")


_MOVED = ("DesignConfig", "load_design_config", "run_design")


def __getattr__(name: str):
    # The design study (config, runner, files) moved to `data.design_study`: importable from here
    # for one release, with a warning.
    if name in _MOVED:
        import warnings

        from vacgrasp_jax.data import design_study

        warnings.warn(
            f"vacgrasp_jax.sim.design.{name} moved to vacgrasp_jax.data.design_study.{name}",
            DeprecationWarning,
            stacklevel=2,
        )
        return getattr(design_study, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

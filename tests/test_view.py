"""The static camera of the clutter benchmark (`grasping.view`)."""

from __future__ import annotations

import dataclasses

import numpy as np
import trimesh

from vacgrasp_jax.grasping.scenes import Scene, SceneObject
from vacgrasp_jax.grasping.view import ViewConfig, observe_scene

# The tallest object a scene holds: the tallest YCB bench object (the Windex bottle, 0.270 m)
# standing upright at the scenes' largest scale, 1.2.
TALLEST = 0.270 * 1.2


def _tower(height: float) -> tuple[Scene, dict]:
    """A 6 cm square column of `height` standing at the table's centre."""
    box = trimesh.creation.box((0.06, 0.06, height))
    box.apply_translation((0.0, 0.0, height / 2))
    obj = SceneObject("tower", "", 1.0, 1.0, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0))
    return Scene(level=1, seed=0, source="test", objects=(obj,)), {"tower": box}


def _centre_depth(view) -> float:
    h, w = view.depth.shape
    return float(view.depth[h // 2 - 2 : h // 2 + 2, w // 2 - 2 : w // 2 + 2].mean())


def test_the_static_view_sees_the_top_of_the_tallest_object():
    config = ViewConfig()
    config = dataclasses.replace(config, camera=config.camera.replace(noise=0.0))
    assert config.reach > TALLEST
    scene, library = _tower(TALLEST)
    view = observe_scene(scene, library, config)
    assert not view.too_near and not view.overflow
    np.testing.assert_allclose(_centre_depth(view), config.height - TALLEST, atol=1e-5)
    h, w = view.depth.shape
    top = view.points[h // 2, w // 2]
    np.testing.assert_allclose(top, [0.0, 0.0, TALLEST], atol=2e-3)
    assert view.mask[h // 2, w // 2]

    # Taller than the camera's reach: its top is nearer than the near range and reads 0 (not the
    # inside of its walls, nor the table behind it), and the view says so.
    scene, library = _tower(config.reach + 0.02)
    view = observe_scene(scene, library, config)
    assert view.too_near
    assert _centre_depth(view) == 0.0 and not view.mask[h // 2, w // 2]


def test_the_table_s_noise_is_not_an_object():
    """At 4 σ a few of the table's ~200,000 pixels pass the object threshold on noise alone; the
    mask keeps only regions of at least `min_object_pixels`, so it holds the object and nothing
    else."""
    scene, library = _tower(0.05)
    view = observe_scene(scene, library, ViewConfig(), seed=0)
    h, w = view.depth.shape
    raw = view.valid & (view.points[..., 2] > ViewConfig().object_threshold)
    far = np.hypot(view.points[..., 0], view.points[..., 1]) > 0.1  # well off the 6 cm column
    assert np.count_nonzero(raw & far) > 0  # noise specks on the table
    assert not np.any(view.mask & far) and view.mask[h // 2, w // 2]

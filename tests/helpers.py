"""Helpers shared by several test modules (`from helpers import …`: pytest puts this folder on
the path, as it does for the test modules themselves)."""

from __future__ import annotations

import numpy as np

from vacgrasp_jax.grasping.physics import mesh_hash
from vacgrasp_jax.grasping.scenes import Scene, SceneObject
from vacgrasp_jax.learn.models import ModelConfig, model_config


def small_model(**overrides) -> ModelConfig:
    """The `tiny` preset cut to two stages of widths 8 and 16 (blocks 1, 1; strides 1, 2): a
    network that compiles and trains in seconds; `overrides` are further `model_config` keys."""
    return model_config("tiny", widths=(8, 16), blocks=(1, 1), strides=(1, 2), **overrides)


def standing_scene(*placed) -> tuple[Scene, dict]:
    """A scene of objects (name, mesh, (x, y)) standing upright on the table, and its library."""
    library, objects = {}, []
    for name, mesh, (x, y) in placed:
        library[name] = mesh
        z = -mesh.bounds[0, 2]
        objects.append(SceneObject(name, mesh_hash(mesh), 1.0, 1.0, (x, y, z), (1.0, 0, 0, 0)))
    scene = Scene(1, 0, "custom", tuple(objects), config={"pieces": "hull"})
    return scene, library


def toward(point):
    """A `scorer_policy` scorer preferring candidates near `point` (no network)."""

    def scorer(view, truth):
        def score(centers, approaches, patches):
            return -np.linalg.norm(np.asarray(centers) - point, axis=1)

        return score

    return scorer

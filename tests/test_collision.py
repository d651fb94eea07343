"""The planners' collision filter (`grasping.collision`) on a rendered view of two boxes, and its
agreement with the judge on the true scene."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from vacgrasp_jax.grasping.collision import CollisionConfig, CollisionFilter
from vacgrasp_jax.grasping.judge import JudgeConfig
from vacgrasp_jax.grasping.scenes import Scene, SceneObject
from vacgrasp_jax.grasping.view import observe_scene

DOWN = np.array([0.0, 0.0, -1.0])
GRASP = np.array([0.03, 0.0, 0.05])  # 3 cm off the centre of the 10 cm box's top


def _box(name, size, xy):
    mesh = trimesh.creation.box(size)
    position = (xy[0], xy[1], size[2] / 2)
    return mesh, SceneObject(name, "", 1.0, 1.0, position, (1.0, 0.0, 0.0, 0.0))


def _view(neighbour_x: float):
    """A 10 × 10 × 5 cm box at the table's centre and a 5 × 5 × 20 cm one beside it at x."""
    target, a = _box("target", (0.1, 0.1, 0.05), (0.0, 0.0))
    tall, b = _box("tall", (0.05, 0.05, 0.2), (neighbour_x, 0.0))
    scene = Scene(level=1, seed=0, source="test", objects=(a, b))
    return observe_scene(scene, {"target": target, "tall": tall}, seed=3)


@pytest.mark.parametrize(("x", "free"), [(0.08, False), (0.12, True)])
def test_the_body_must_clear_a_tall_neighbour(x, free):
    """The body (radius 30 mm about the axis at x = 3 cm, so out to x = 6 cm) passes through the
    neighbour's near face at x = 5.5 cm, and clears it at x = 9.5 cm (as `test_judge`)."""
    check = CollisionFilter.from_view(_view(x))
    reasons = check.reasons(GRASP[None], DOWN[None])
    assert reasons[0] == ("" if free else "cloud")
    assert check.free(GRASP[None], DOWN[None])[0] == free


def test_tilt_and_table_and_the_cushion_band():
    view = _view(0.12)
    check = CollisionFilter.from_view(view)
    tilted = np.array([math.sin(math.radians(50)), 0.0, -math.cos(math.radians(50))])
    side = np.array([-1.0, 0.0, 0.0])  # into the box's side, 1 cm above the table
    slight = np.array([math.sin(math.radians(10)), 0.0, -math.cos(math.radians(10))])
    contacts = np.array([GRASP, GRASP, [0.05, 0.0, 0.01]])
    approaches = np.array([slight, tilted, side])
    assert list(check.reasons(contacts[:2], approaches[:2])) == ["", "tilt"]
    # Allowed a wide tilt: at 50° on a flat top the body (30 mm, wider than the 25 mm pad) cuts
    # the top behind the contact, and the side grasp's body cuts the table.
    wide = CollisionFilter.from_view(view, CollisionConfig(max_tilt=math.radians(95)))
    assert list(wide.reasons(contacts, approaches)) == ["", "cloud", "table"]
    # The target's own surface lies in the cushion's band, not in the body: a grasp on the box's
    # top 5 mm from its edge is free (the pad overhangs, the cushion yields).
    assert check.free(np.array([[0.045, 0.0, 0.05]]), DOWN[None])[0]
    # A longer pre-grasp path reaches further back, not sideways: still free.
    longer = CollisionConfig(judge=JudgeConfig(pre_grasp=0.2))
    assert CollisionFilter.from_view(view, longer).free(GRASP[None], DOWN[None])[0]


def test_the_clearance_pads_the_body():
    """The body reaches x = 6 cm; a neighbour whose near face is at x = 6.3 cm clears it by 3 mm:
    free unpadded, rejected by the default 5 mm clearance (a sparse cloud on an oblique wall lets a
    body that grazes it by a few mm through), free again 1 cm away."""
    graze = CollisionFilter.from_view(_view(0.088))
    unpadded = CollisionFilter(graze.points, CollisionConfig(clearance=0.0))
    assert unpadded.free(GRASP[None], DOWN[None])[0]
    assert graze.reasons(GRASP[None], DOWN[None])[0] == "cloud"
    assert CollisionFilter.from_view(_view(0.098)).free(GRASP[None], DOWN[None])[0]
    with pytest.raises(ValueError, match="clearance"):
        CollisionConfig(clearance=-0.001)

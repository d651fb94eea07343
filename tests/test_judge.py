"""The benchmark's judge on hand-made scenes of boxes and a rod: every stage's failure and its
control case, the oracle against `grasp_quality`, outcomes as JSON.

Compile budget: every mesh is in the 1024-face bucket and every quality call is padded to one batch
of `Settings.batch_size` (8), so the module compiles the quality kernel once; budgets are not
measured (the default), shapes are convex hulls (no CoACD).
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import trimesh

from vacgrasp_jax.grasping.judge import JudgeConfig, JudgeWorld, judge_grasp, oracle_quality
from vacgrasp_jax.grasping.physics import Body, PhysicsConfig, collision_shape
from vacgrasp_jax.sim.quality import grasp_quality
from vacgrasp_jax.world.meshes import mesh_from_arrays, pose_mesh

UPRIGHT = np.array([1.0, 0.0, 0.0, 0.0])
DOWN = np.array([0.0, 0.0, -1.0])
CONFIG = JudgeConfig()


def box(size, xy=(0.0, 0.0), bottom=0.0, quaternion=UPRIGHT, scale=1.0):
    """A box mesh (centred in its frame) and its body resting with its base at z = `bottom`."""
    mesh = trimesh.creation.box(size)
    shape = collision_shape(mesh, "box", pieces="hull")
    position = np.array([xy[0], xy[1], bottom + scale * size[2] / 2])
    return mesh, Body(shape, scale, position, np.asarray(quaternion, float))


def world(*objects, config=CONFIG) -> JudgeWorld:
    return JudgeWorld([m for m, _ in objects], [b for _, b in objects], config)


@pytest.fixture(scope="module")
def single():
    return world(box((0.1, 0.1, 0.05)))


def test_a_flat_box_top_succeeds(single):
    outcome = judge_grasp(single, [0.0, 0.0, 0.05], DOWN)
    assert outcome.success and outcome.reason == "success"
    assert outcome.target == 0
    np.testing.assert_allclose(outcome.center, [0.0, 0.0, 0.05], atol=1e-6)
    assert outcome.feasible and outcome.q > 0.95 and outcome.p > 0.95
    # The ring seal: Reg.V closed all round, the full vacuum force.
    assert outcome.sealed_radius == pytest.approx(CONFIG.gripper.vacuum_radius)
    assert outcome.force_limit == pytest.approx(CONFIG.full_force)
    assert outcome.seal_broke_at is None
    assert outcome.target_rise == pytest.approx(CONFIG.lift_height, abs=0.005)
    assert set(outcome.stage_s) == {"geometry", "seal", "lift"}
    # JSON-serialisable, and deterministic.
    again = json.loads(json.dumps(outcome.to_dict()))
    assert again["reason"] == "success" and again["target"] == 0
    repeat = judge_grasp(single, np.array([0.0, 0.0, 0.05]), 2 * DOWN)
    assert dataclasses.replace(repeat, stage_s={}) == dataclasses.replace(outcome, stage_s={})


def test_aiming_at_the_table_or_at_nothing_misses(single):
    beside = judge_grasp(single, [0.2, 0.0, 0.0], DOWN)
    assert beside.reason == "missed" and beside.target is None and not beside.success
    above = judge_grasp(single, [0.0, 0.0, 0.2], [1.0, 0.0, 0.0])  # over the box: nothing
    assert above.reason == "missed"
    below = judge_grasp(single, [0.0, 0.0, 0.01], -DOWN)  # from under the table: the table first
    assert below.reason == "missed"


def test_a_pad_straddling_two_touching_boxes_holds_by_the_ring_on_its_target():
    """The crack between two touching boxes is open to the air: the pad holds its target only by
    the contact ring it closes on that box alone, out to the crack. 2 mm from the crack that ring
    holds 0.4 N, not the 2.5 N box; 15 mm from it (the pad still over the neighbour) 19 N."""
    left = box((0.1, 0.1, 0.05), xy=(-0.05, 0.0))
    right = box((0.1, 0.1, 0.05), xy=(0.05, 0.0))
    pair = world(left, right)
    for x, target, other in ((-0.002, 0, 1), (0.002, 1, 0)):
        outcome = judge_grasp(pair, [x, 0.0, 0.05], DOWN)
        assert outcome.reason == "dropped" and outcome.target == target
        assert outcome.sealed_radius == pytest.approx(0.002, abs=1e-6)
        assert outcome.force_limit < pair.weight(target) < CONFIG.full_force
        assert outcome.covered == (other,)
    # The oracle knows the weight: no seal.
    assert oracle_quality(pair, [[-0.002, 0.0, 0.05]], [DOWN]).reason == ("no seal",)
    near = judge_grasp(pair, [-0.015, 0.0, 0.05], DOWN)
    assert near.reason == "success" and near.covered == (1,)
    assert near.sealed_radius == pytest.approx(0.014, abs=1e-6)  # rings every 2 mm
    # The same boxes, grasped well inside one of them, seal in full.
    inside = oracle_quality(pair, [[-0.05, 0.0, 0.05]], [DOWN])
    assert inside.reason == ("ok",) and inside.pressure[0] > CONFIG.min_pressure


@pytest.mark.parametrize(("edge", "reason"), [(0.03, "success"), (0.002, "dropped")])
def test_the_seal_of_a_box_centre_and_of_its_edge(single, edge, reason):
    """On a box's top 3 cm from its edge Reg.V is closed all round; 2 mm from the edge the pad
    hangs over the air and closes a 2 mm ring only, which cannot hold the box."""
    outcome = judge_grasp(single, [0.05 - edge, 0.0, 0.05], DOWN)
    assert outcome.reason == reason and outcome.feasible
    ring = min(edge, CONFIG.gripper.vacuum_radius)
    assert outcome.sealed_radius == pytest.approx(ring, abs=1e-6)
    ratio = ring / CONFIG.gripper.vacuum_radius
    assert outcome.force_limit == pytest.approx(ratio**2 * CONFIG.full_force)
    # The paper's pressure alone would give the edge 28 % of the full force.
    literal = dataclasses.replace(CONFIG, seal_model="pressure")
    assert literal.seal({"feasible": [True], "pressure": [outcome.p]})[1][0] == pytest.approx(
        outcome.p * CONFIG.full_force
    )


def test_a_thin_rod_is_held_by_the_ring_the_pad_wraps_round_it():
    """An 8 mm rod on the table: the pad wraps round it (by arc length, 6 mm reach ~86° round the
    rod) and closes a 6 mm ring on it, 3.5 N for its 4 g; the table beside it, below the pad's
    contact on the rod, is not between pad and rod. Under the fixed cut (p ≥ 0.8) it has no seal:
    p is 0.08."""
    rod = trimesh.creation.cylinder(radius=0.004, height=0.15)
    rod.apply_transform(trimesh.transformations.rotation_matrix(math.pi / 2, [0, 1, 0]))
    body = Body(collision_shape(rod, "rod", pieces="hull"), 1.0, np.array([0, 0, 0.004]), UPRIGHT)
    outcome = judge_grasp(JudgeWorld([rod], [body], CONFIG), [0.0, 0.0, 0.008], DOWN)
    assert outcome.target == 0 and outcome.reason == "success"
    assert outcome.sealed_radius == pytest.approx(0.006, abs=1e-6) and outcome.occluded_by == ()
    assert outcome.p < 0.2
    literal = dataclasses.replace(CONFIG, seal_model="pressure")
    outcome = judge_grasp(JudgeWorld([rod], [body], literal), [0.0, 0.0, 0.008], DOWN)
    assert outcome.reason == "no seal"


@pytest.mark.parametrize(("x", "reason"), [(0.08, "collision"), (0.12, "success")])
def test_the_body_must_not_hit_a_tall_neighbour(x, reason):
    """Grasp 3 cm off the centre of a 10 cm box (the pad's 25 mm reaches 5 mm past its edge); a
    20 cm tall box's near face at x = 5.5 cm lies inside the body's 30 mm radius (x ≤ 6 cm), at
    x = 9.5 cm outside it."""
    scene = world(box((0.1, 0.1, 0.05)), box((0.05, 0.05, 0.2), xy=(x, 0.0)))
    outcome = judge_grasp(scene, [0.03, 0.0, 0.05], DOWN)
    assert outcome.reason == reason and outcome.target == 0
    assert outcome.collided == ((1,) if reason == "collision" else ())


def test_an_object_heavier_than_its_seal_holds_is_dropped():
    outcomes = {}
    for density in (500.0, 40000.0):  # a 5 cm cube of 0.06 kg, and of 5 kg (49 N > F_max 39 N)
        config = dataclasses.replace(CONFIG, physics=PhysicsConfig(density=density))
        scene = world(box((0.05, 0.05, 0.05)), config=config)
        outcomes[density] = judge_grasp(scene, [0.0, 0.0, 0.05], DOWN)
    light, heavy = outcomes[500.0], outcomes[40000.0]
    assert light.reason == "success" and light.seal_broke_at is None
    assert heavy.reason == "dropped" and heavy.seal_broke_at is not None
    assert heavy.force_limit == pytest.approx(light.force_limit)  # same seal, more weight
    assert heavy.target_rise < 0.01


@pytest.mark.parametrize(
    ("load", "reason"),
    [(None, "success"), ((0.02, 0.02, 0.02), "lifted others"), ((0.1, 0.1, 0.2), "dropped")],
)
def test_an_object_lying_on_the_target_loads_it(load, reason):
    """A 20 × 10 × 1 cm plate grasped 6 cm from its centre; on its other half nothing, a 4 g cube
    (lifted along: the plate is not the only object held) or a 1 kg box (too heavy to hold)."""
    objects = [box((0.2, 0.1, 0.01))]
    if load is not None:
        objects.append(box(load, xy=(0.05, 0.0), bottom=0.01))
    outcome = judge_grasp(world(*objects), [-0.06, 0.0, 0.01], DOWN)
    assert outcome.target == 0 and outcome.reason == reason
    assert outcome.collided == () and outcome.covered == ()
    if reason == "lifted others":
        assert outcome.others_lifted == (1,)
    if reason == "dropped":
        assert outcome.seal_broke_at is not None


def test_an_object_underneath_stays_on_the_table():
    scene = world(box((0.1, 0.1, 0.05)), box((0.06, 0.06, 0.03), bottom=0.05))
    outcome = judge_grasp(scene, [0.0, 0.0, 0.08], DOWN)
    assert outcome.target == 1 and outcome.reason == "success"
    assert outcome.others_lifted == ()


def test_the_oracle_agrees_with_grasp_quality_on_the_posed_mesh():
    yaw = math.radians(30.0)
    quaternion = np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
    mesh, body = box((0.1, 0.08, 0.05), quaternion=quaternion, scale=1.2)
    scene = world((mesh, body))
    top = body.scale * 0.05
    tilts = np.radians([0.0, 5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 12.0])
    points = np.stack([np.full(8, 0.01), np.linspace(-0.02, 0.02, 8), np.full(8, top)], axis=1)
    approaches = np.stack([np.sin(tilts), np.zeros(8), -np.cos(tilts)], axis=1)
    scores = oracle_quality(scene, points, approaches)
    assert (scores.target == 0).all()
    pose = trimesh.transformations.quaternion_matrix(quaternion)
    pose[:3, :3] *= body.scale
    pose[:3, 3] = body.position
    posed = pose_mesh(mesh_from_arrays(mesh.vertices, mesh.faces), pose)
    direct = grasp_quality(posed, points, approaches, CONFIG.gripper, settings=CONFIG.settings)
    np.testing.assert_allclose(scores.q_raw, np.asarray(direct.q), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(scores.pressure, np.asarray(direct.pressure), rtol=1e-5, atol=1e-6)
    force = (np.asarray(direct.sealed_radius) / CONFIG.gripper.vacuum_radius) ** 2
    seals = np.asarray(direct.feasible) & (force * CONFIG.full_force >= scene.weight(0))
    assert seals.any() and not seals.all()  # the cone is wide enough to leave the friction cone
    np.testing.assert_allclose(scores.q, np.where(seals, direct.q, 0.0), rtol=1e-5, atol=1e-6)
    # A miss scores 0 with no target.
    missed = oracle_quality(scene, [[0.3, 0.3, 0.0]], [DOWN])
    assert missed.target[0] == -1 and missed.q[0] == 0.0 and missed.reason == ("missed",)


def test_bad_inputs_are_rejected(single):
    with pytest.raises(ValueError, match="non-zero"):
        judge_grasp(single, [0.0, 0.0, 0.05], [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="lift_direction"):
        JudgeConfig(lift_direction="sideways")
    with pytest.raises(ValueError, match="body_radius"):
        JudgeConfig(body_radius=0.01)


@pytest.mark.parametrize(("edge", "reason"), [(0.01, "no seal"), (0.023, "lifted others")])
def test_a_neighbour_over_the_vacuum_region_breaks_the_seal(edge, reason):
    """A 2 mm sheet lying on the box's top, its edge `edge` from the pad's axis: over Reg.V
    (r_v = 20 mm) the pad meets the sheet, not the box, although the box alone would seal; over
    the pad's outer ring only, the cushion yields to it (and the sheet rides up with the box)."""
    sheet = box((0.04, 0.06, 0.002), xy=(edge + 0.02, 0.0), bottom=0.05)
    outcome = judge_grasp(world(box((0.1, 0.1, 0.05)), sheet), [0.0, 0.0, 0.05], DOWN)
    assert outcome.target == 0 and outcome.reason == reason
    assert outcome.covered == (1,) and outcome.collided == ()
    assert outcome.p > CONFIG.min_pressure  # on the box alone
    assert outcome.occluded_by == ((1,) if reason == "no seal" else ())


def test_what_no_grasp_of_the_pad_holds_is_beyond_the_gripper():
    """A 17 mm die: the pad closes an ~8 mm ring on a face, 4 N for a 2.5 g die, so the ring seal
    holds it; under the fixed cut p >= 0.8 no grasp reaches 89 % of Reg.V (40 mm across) on it,
    so it is beyond the gripper there. A 10 cm box is held either way."""
    die, box_top = box((0.017, 0.017, 0.017)), box((0.1, 0.1, 0.05))
    literal = dataclasses.replace(CONFIG, seal_model="pressure")
    n = CONFIG.settings.batch_size  # grasps drawn: one batch, the module's one compile
    assert world(die).holdable(0, n) and world(box_top).holdable(0, n)
    assert not world(die, config=literal).holdable(0, n)
    assert world(box_top, config=literal).holdable(0, n)


def test_the_oracle_knows_the_weights_torque_about_the_contact():
    """A 40 cm plank of 1 kg: held at its centre, its weight has no torque about the contact; at
    15 cm from it the torque (1.5 N m) is three times the seal's T_max (39 N · 12.5 mm): the
    oracle scores it 0 ("no seal"), and the judge's lift peels it off (dropped)."""
    plank = world(box((0.4, 0.1, 0.05)))
    points = [[0.0, 0.0, 0.05], [0.15, 0.0, 0.05]]
    torque = plank.gravity_torque(0, np.array(points))
    assert torque[0] == pytest.approx(0.0, abs=1e-6)
    assert torque[1] == pytest.approx(0.15 * plank.weight(0), rel=1e-6)
    assert torque[1] > 2 * CONFIG.full_force * CONFIG.torque_arm
    scores = oracle_quality(plank, points, [DOWN, DOWN])
    assert scores.reason == ("ok", "no seal") and scores.q[0] > 0.9 and scores.q[1] == 0.0
    assert judge_grasp(plank, points[1], DOWN).reason == "dropped"

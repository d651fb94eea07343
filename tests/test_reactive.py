"""The moving gripper, its wrist camera and the approach loop (`grasping.reactive`)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from helpers import standing_scene, toward

from vacgrasp_jax.geometry import frame_from_approach
from vacgrasp_jax.grasping import reactive
from vacgrasp_jax.grasping.judge import JudgeConfig, JudgeWorld
from vacgrasp_jax.grasping.policies import scorer_policy
from vacgrasp_jax.grasping.view import ViewConfig, observe_scene

DOWN = np.array([0.0, 0.0, -1.0])
BOX = trimesh.creation.box([0.08, 0.08, 0.06])  # its top at z = 0.06 when it stands on the table
TOWER = trimesh.creation.box([0.04, 0.04, 0.30])


@pytest.fixture(scope="module")
def box_scene():
    return standing_scene(("box", BOX, (0.0, 0.0)))


def test_wrist_camera_follows_the_gripper(box_scene):
    """The camera looks along the approach from its offset in the gripper's frame, and a render
    from it sees the box's top where it is."""
    offset = (0.0, 0.07, -0.22)
    tilted = np.array([0.3, 0.0, -1.0]) / np.linalg.norm([0.3, 0.0, -1.0])
    for approach, center in ((DOWN, (0.0, 0.0, 0.40)), (tilted, (0.05, -0.02, 0.35))):
        frame = np.asarray(frame_from_approach(approach))
        pose = reactive.wrist_pose(center, frame, offset)
        np.testing.assert_allclose(pose[:3, 2], approach, atol=1e-6)  # looks along the approach
        np.testing.assert_allclose(pose[:3, :3].T @ (pose[:3, 3] - center), offset, atol=1e-6)
    scene, library = box_scene
    view = ViewConfig(camera=reactive.WRIST_L515)
    frame = np.asarray(frame_from_approach(DOWN))
    # The gripper's y is world −y looking down: the camera sits 0.07 m to world −y of the pad,
    # 0.22 m above it, so this pad puts it right above the box, 0.47 m over its top.
    pad = np.array([0.0, 0.07, 0.06 + 0.25])
    camera = reactive.wrist_pose(pad, frame, offset)
    np.testing.assert_allclose(camera[:3, 3], [0.0, 0.0, 0.53], atol=1e-6)
    observed = observe_scene(scene, library, view, 0, pose=camera)
    centre = observed.depth[96, 128]
    assert centre == pytest.approx(0.47, abs=0.01)  # the box's top, 0.47 m below the camera
    assert observed.points[96, 128, 2] == pytest.approx(0.06, abs=0.01)


def test_nearer_than_the_wrist_cameras_range_reads_zero(box_scene):
    scene, library = box_scene
    view = ViewConfig(camera=reactive.WRIST_L515)
    frame = np.asarray(frame_from_approach(DOWN))
    pad = np.array([0.0, 0.07, 0.06 + 0.20 - 0.22])  # the camera 0.20 m over the top, 0.26 m up
    camera = reactive.wrist_pose(pad, frame, (0.0, 0.07, -0.22))
    observed = observe_scene(scene, library, view, 0, pose=camera)
    assert observed.depth[96, 128] == 0.0
    assert observed.depth[5, 5] > 0.26  # the table around it is in range


def test_contact_stops_the_descent_on_a_flat_box(box_scene):
    """Open loop onto the box's top: the force threshold stops the pad within 2 mm of the top
    (MuJoCo's soft contact lets it press in a little), and the judge seals and lifts from there
    as it does from the planned point."""
    scene, library = box_scene
    judge = JudgeConfig()
    first = (np.array([0.005, 0.0, 0.06]), DOWN)
    config = reactive.ApproachConfig(mode="open")
    result = reactive.approach_attempt(scene, library, first, None, config, judge)
    assert result.stopped == "contact"
    assert abs(result.center[2] - 0.06) <= 0.002
    assert -np.dot(result.steps[-1]["force"], DOWN) >= config.force_threshold
    np.testing.assert_allclose(result.center[:2], first[0][:2], atol=1e-4)
    # The open loop through the moving gripper agrees with the teleporting judge here.
    reached = reactive.judge_reached(result, library, judge)
    planned = JudgeWorld.from_scene(scene, library, config=judge).judge(*first)
    assert reached.success and planned.success
    assert reached.q == pytest.approx(planned.q, abs=0.02)


def test_the_wrench_on_the_pad_has_the_torque_of_where_it_touches(box_scene):
    """Centred on the box's top, the contact's torque about the pad's centre is nearly nil (a
    lever under 5 mm); hanging 15 mm over the box's +x edge, the top pushes on the pad's −x
    part: a torque about +y of the force times a lever of a few millimetres (MuJoCo's few
    cylinder–box contact points are not symmetric across y, so the torque about x is not nil)."""
    scene, library = box_scene
    config = reactive.ApproachConfig(mode="open")
    levers = []
    for x in (0.005, 0.035):
        result = reactive.approach_attempt(scene, library, (np.array([x, 0.0, 0.06]), DOWN), None, config)  # fmt: skip
        assert result.stopped == "contact"
        force, torque = (np.array(result.steps[-1][k]) for k in ("force", "torque"))
        levers.append(torque / force[2])
    assert np.linalg.norm(levers[0]) < 0.005
    assert 0.003 < levers[1][1] < 0.015


def test_a_collision_on_the_way_is_detected():
    """A tower beside the box: a tilted approach whose body passes through it is stopped as a
    collision, naming the tower; a straight one clears it."""
    scene, library = standing_scene(("box", BOX, (0.0, 0.0)), ("tower", TOWER, (0.09, 0.0)))
    tilted = np.array([-0.5, 0.0, -1.0]) / np.linalg.norm([-0.5, 0.0, -1.0])  # from over the tower
    config = reactive.ApproachConfig(mode="open")
    hit = reactive.approach_attempt(
        scene, library, (np.array([0.0, 0.0, 0.06]), tilted), None, config
    )
    assert hit.stopped == "collision" and 1 in hit.collided
    clear = reactive.approach_attempt(
        scene, library, (np.array([-0.01, 0.0, 0.06]), DOWN), None, config
    )
    assert clear.stopped == "contact"


def test_closed_loop_follows_the_target_and_is_deterministic(box_scene):
    """With the paper's planar offsets the open loop lands where the offsets took it; the closed
    loop re-plans on the wrist views and lands nearer the point its scorer wants. Twice with the
    same seed: the same steps."""
    scene, library = box_scene
    want = np.array([0.0, 0.0, 0.06])
    policy = scorer_policy("toward", toward(want), "se2", n_candidates=64, collision=None)
    first = (want, DOWN)
    runs = {}
    for mode in ("open", "closed", "closed"):
        config = reactive.ApproachConfig(mode=mode, offset_mm=2.67)
        result = reactive.approach_attempt(scene, library, first, policy, config, seed=3)
        runs.setdefault(mode, []).append(result)
    open_miss = np.linalg.norm(runs["open"][0].center[:2] - want[:2])
    closed_miss = np.linalg.norm(runs["closed"][0].center[:2] - want[:2])
    assert open_miss > 0.005  # the offsets' random walk
    assert closed_miss < open_miss
    assert runs["closed"][0].steps[0]["score"] is not None  # the wrist saw and planned
    a, b = runs["closed"]
    assert [s["center"] for s in a.steps] == [s["center"] for s in b.steps]


@pytest.mark.parametrize(
    "changes, message",
    [({"rate": 0.0}, "rate"), ({"mode": "teleport"}, "mode"), ({"offset_mm": -1.0}, "offset_mm")],
)
def test_bad_approach_configs(changes, message):
    with pytest.raises(reactive.ApproachError, match=message):
        reactive.ApproachConfig(**changes)


def test_a_round_moves_the_gripper_and_logs_every_control_step(box_scene):
    """`loop.run_round` with `Env.approach`: the box is grasped where the gripper got to, and the
    attempt's outcome holds the approach's log, a record a control step."""
    from vacgrasp_jax.grasping.loop import Env, RoundConfig, run_round

    scene, library = box_scene
    policy = scorer_policy("toward", toward(np.array([0.0, 0.0, 0.06])), "se2", 64, collision=None)
    config = reactive.ApproachConfig(mode="closed", offset_mm=1.33)
    env = Env(library=library, approach=config, wrist_policy=policy)
    result = run_round(policy, scene, env, RoundConfig(max_attempts=2), seed=1)
    attempt = result.attempts[0]
    assert attempt.success and result.removed == ("box",)
    log = attempt.outcome["approach"]
    assert log["stopped"] == "contact" and len(log["steps"]) >= 10
    assert {"t", "center", "approach", "target", "score", "force", "torque", "plan_s"} <= log[
        "steps"
    ][0].keys()
    assert "approach" in attempt.seconds


def test_the_closed_loop_follows_a_clutter_on_a_conveyor(box_scene):
    """The box slides at 40 mm/s during the approach: the open loop comes down where it was
    (~50 mm behind it), the closed loop moves the target with it."""
    scene, library = box_scene

    def centre(view, truth):  # the view's object pixels' centroid, where the box now is
        def score(centers, approaches, patches):
            middle = view.points[view.mask][:, :2].mean(axis=0)
            return -np.linalg.norm(np.asarray(centers)[:, :2] - middle, axis=1)

        return score

    policy = scorer_policy("centre", centre, "se2", n_candidates=64, collision=None)
    miss = {}
    for mode in ("open", "closed"):
        config = reactive.ApproachConfig(mode=mode, conveyor=(0.04, 0.0))
        result = reactive.approach_attempt(
            scene, library, (np.array([0.0, 0.0, 0.06]), DOWN), policy, config
        )
        box = np.asarray(result.scene.objects[0].position[:2])
        assert box[0] > 0.04  # it moved
        miss[mode] = np.linalg.norm(result.center[:2] - box)
    assert miss["open"] > 0.04 and miss["closed"] < 0.015


def test_the_wrist_cameras_home_looks_at_the_tables_centre():
    down = reactive.home_pose(reactive.ApproachConfig())
    np.testing.assert_allclose(down[:3, 3], [0.0, 0.0, 0.80], atol=1e-6)
    np.testing.assert_allclose(down[:3, 2], [0.0, 0.0, -1.0], atol=1e-6)
    aside = reactive.home_pose(reactive.ApproachConfig(home_tilt_deg=30.0))
    eye = aside[:3, 3]
    assert np.linalg.norm(eye) == pytest.approx(0.80) and eye[1] < 0  # from −y
    np.testing.assert_allclose(aside[:3, 2], -eye / np.linalg.norm(eye), atol=1e-6)
    assert float(np.degrees(np.arccos(-aside[2, 2]))) == pytest.approx(30.0, abs=1e-4)


def test_the_global_choice_from_the_wrist_camera_or_both_views(box_scene):
    """first_view "wrist": one view, from the home pose; "both": the static camera's and the
    wrist's, and plan_views pools their grasps best first, every one checked against both clouds;
    a round with the wrist camera only grasps the box."""
    from vacgrasp_jax.grasping.loop import Env, RoundConfig, run_round
    from vacgrasp_jax.grasping.policies import CollisionConfig

    scene, library = box_scene
    view = ViewConfig()
    wrist = reactive.ApproachConfig(first_view="wrist")
    (only,) = reactive.first_views(scene, library, view, wrist, seed=0)
    np.testing.assert_allclose(only.pose, reactive.home_pose(wrist))
    assert only.mask.any()
    both = reactive.ApproachConfig(first_view="both", home_tilt_deg=30.0)
    views = reactive.first_views(scene, library, view, both, seed=0)
    assert len(views) == 2 and np.allclose(views[0].pose, view.pose())
    policy = scorer_policy("toward", toward(np.array([0.0, 0.0, 0.06])), "se3", 32,
                           collision=CollisionConfig())  # fmt: skip
    alone = [policy(v, s) for v, s in zip(views, (5, 6))]
    pooled = reactive.plan_views(policy, views, seed=5)
    assert pooled.n_candidates == sum(r.n_candidates for r in alone)
    assert np.all(np.diff(pooled.scores) <= 0)
    assert len(pooled.scores) <= sum(len(r.scores) for r in alone)  # the other cloud's checks
    assert pooled.scores[0] == max(r.scores[0] for r in alone)
    env = Env(library=library, approach=wrist, wrist_policy=policy)
    result = run_round(policy, scene, env, RoundConfig(max_attempts=2), seed=1)
    assert result.attempts[0].success


def test_real_time_charges_the_planning_time_to_the_simulated_clock(box_scene):
    """A wrist policy that takes 0.2 s a call: in real time each step it plans in lasts as
    long, and the gripper moves (and the conveyor carries the clutter) as far as that time
    allows; otherwise a step lasts 1/rate."""
    import time as clock

    scene, library = box_scene
    inner = scorer_policy("toward", toward(np.array([0.0, 0.0, 0.06])), "se2", 64, collision=None)

    def slow(view, seed, truth=None):
        clock.sleep(0.2)
        return inner(view, seed, truth)

    first = (np.array([0.0, 0.0, 0.06]), DOWN)
    runs = {}
    for realtime in (False, True):
        config = reactive.ApproachConfig(mode="closed", realtime=realtime, conveyor=(0.01, 0.0))
        runs[realtime] = reactive.approach_attempt(scene, library, first, slow, config)
    ticks = np.diff([s["t"] for s in runs[False].steps])
    np.testing.assert_allclose(ticks, 1 / 15, atol=1e-3)
    steps = runs[True].steps
    assert steps[0]["score"] is not None and steps[1]["t"] >= 0.2
    assert len(steps) < len(runs[False].steps)  # fewer, longer steps to the same box
    assert runs[True].carried[0] > 0.01 * steps[-1]["t"] - 1e-9

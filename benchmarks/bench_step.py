"""Time of one control step of the clutter benchmark, stage by stage (paper VI: a 15 Hz loop).

    python benchmarks/bench_step.py [--objects FOLDER] [--level 7] [--candidates 256 512]
                                    [--model gacnn] [--mode se3] [--calls 10]
                                    [--wrist-candidates 64]

A settled Table I scene (embedded objects by default; a mesh folder with `--objects`, e.g. the YCB
bench meshes) seen by the static Kinect v2-like camera (`grasping.view`), then the policy's
stages: render (with depth noise), cloud, candidates, approach, patches, network, choice (rank),
for each candidate count, with a bundled network (`load_model`). The first call compiles and is
reported apart; then `--calls` steps, each with a new seed (new noise, new candidates), and the
median of each stage. The judge and the physics are not part of the policy's step and are not
timed here (their time per attempt is in the benchmark's timings.csv).

Then the closed loop's step (`grasping.reactive`), beside it: the wrist camera (`WRIST_L515`)
renders the objects near the path (`near_the_path`) from a gripper 0.30 m along the approach
from the first static choice (camera 0.52 m from it), the policy plans `--wrist-candidates` (one
network batch of that size) on the pixels within the loop's scope of the target, the collision
filter checks them, the target is tracked (the object's region under it found, the candidate
chosen), and the physics moves the gripper one control step (1/15 s of MuJoCo substeps, the
gripper in the scene): each stage's median over `--calls` steps, a new seed each.
"""

from __future__ import annotations

import argparse
import statistics
import time
import warnings

import numpy as np

from vacgrasp_jax.geometry import frame_from_approach
from vacgrasp_jax.grasping import reactive
from vacgrasp_jax.grasping.collision import CollisionConfig
from vacgrasp_jax.grasping.judge import JudgeConfig
from vacgrasp_jax.grasping.physics import _Simulation
from vacgrasp_jax.grasping.planning import plan_grasps
from vacgrasp_jax.grasping.policies import _ranked, collision_free
from vacgrasp_jax.grasping.scenes import SceneConfig, make_scene, object_library, scene_bodies
from vacgrasp_jax.grasping.view import ViewConfig, observe_scene
from vacgrasp_jax.learn.checkpoint import load_model


def _step(scene, library, view, predictor, n, mode, seed):
    start = time.perf_counter()
    observed = observe_scene(scene, library, view, seed)
    render = time.perf_counter() - start
    plan = plan_grasps(
        observed.depth, observed.camera, predictor, n_candidates=n, mode=mode, seed=seed,
        camera_pose=observed.pose, mask=observed.mask, map_stride=16,
    )  # fmt: skip
    times = {"render": render, **plan.timings()}
    times["total"] += render
    return times, plan.n_valid


def _wrist_step(scene, library, predictor, n, mode, seed, target, sim):
    """One closed-loop control step, stage by stage [s]."""
    config = reactive.ApproachConfig()
    times = {}
    clock = time.perf_counter()
    frame = np.asarray(frame_from_approach(target[1]))
    pad = target[0] - config.start_distance * target[1]
    pose = reactive.wrist_pose(pad, frame, config.camera_offset)
    wrist = ViewConfig(camera=config.camera)
    local = reactive.near_the_path(scene, library, target, config.cull)
    observed = observe_scene(local, library, wrist, seed, pose=pose)
    near = np.linalg.norm(observed.points - target[0], axis=-1) < config.scope
    times["render"] = time.perf_counter() - clock
    plan = plan_grasps(
        observed.depth, observed.camera, predictor, n_candidates=n, mode=mode, seed=seed,
        camera_pose=observed.pose, mask=observed.mask & near, map_stride=16, batch_size=n,
    )  # fmt: skip
    times.update({k: v for k, v in plan.timings().items() if k != "total"})
    ranked = collision_free(_ranked(plan), observed, CollisionConfig())  # as `policies` do
    times["collision"] = ranked.seconds["collision"]
    clock = time.perf_counter()
    reactive._object_at(observed, target[0], config.track_window)
    if not ranked.empty:
        reactive._track(target, ranked, config)
    times["track"] = time.perf_counter() - clock
    clock = time.perf_counter()
    quaternion = reactive._quaternion(frame)
    for _ in range(round(config.dt / JudgeConfig().physics.timestep)):
        sim.set_gripper(pad, quaternion)
        sim.mujoco.mj_step(sim.model, sim.data)
        sim.gripper_contacts(about=pad)
    times["physics"] = time.perf_counter() - clock
    times["total"] = sum(times.values())
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--objects", default=None, help="mesh folder (default: embedded objects)")
    parser.add_argument("--level", type=int, default=7)
    parser.add_argument("--candidates", type=int, nargs="+", default=[256, 512])
    parser.add_argument("--model", default="gacnn")
    parser.add_argument("--mode", choices=("se2", "se3"), default="se3")
    parser.add_argument("--calls", type=int, default=10)
    parser.add_argument("--wrist-candidates", type=int, nargs="+", default=[64])
    args = parser.parse_args()

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        library = object_library(args.objects)
    pieces = "hull" if args.objects is None else "coacd"
    scene = make_scene(args.level, 0, library, SceneConfig(pieces=pieces))
    view = ViewConfig()
    predictor = load_model(args.model)
    camera = view.camera
    print(
        f"level {args.level}: {len(scene.objects)} objects; camera {camera.width}×{camera.height} "
        f"at {view.height} m; model {args.model}; mode {args.mode}"
    )
    stages = ("render", "inputs", "cloud", "candidates", "approach", "patches", "predict", "rank")
    print(f"{'candidates':>10} {'first [s]':>9} " + " ".join(f"{s:>10}" for s in stages)
          + f" {'total':>8} {'Hz':>6}")  # fmt: skip
    for n in args.candidates:
        first, _ = _step(scene, library, view, predictor, n, args.mode, 0)
        runs = [
            _step(scene, library, view, predictor, n, args.mode, 1 + k) for k in range(args.calls)
        ]
        med = {s: statistics.median(r[0].get(s, 0.0) for r in runs) for s in (*stages, "total")}
        valid = statistics.median(r[1] for r in runs)
        print(
            f"{n:>10} {first['total']:>9.2f} "
            + " ".join(f"{1000 * med[s]:>8.1f}ms" for s in stages)
            + f" {1000 * med['total']:>6.0f}ms {1 / med['total']:>6.1f}"
            + ("" if valid == n else f"  ({valid:.0f} real candidates)")
        )

    observed = observe_scene(scene, library, view, 0)
    plan = plan_grasps(
        observed.depth, observed.camera, predictor, n_candidates=256, mode=args.mode, seed=0,
        camera_pose=observed.pose, mask=observed.mask, map_stride=16,
    )  # fmt: skip
    best = int(np.argmax(np.where(np.asarray(plan.valid), np.asarray(plan.scores), -np.inf)))
    target = (np.asarray(plan.centers[best], np.float64), np.asarray(plan.approaches[best]))
    target = (target[0], target[1] / np.linalg.norm(target[1]))
    judge = JudgeConfig()
    bodies = scene_bodies(scene, library)
    sim = _Simulation(bodies, judge.physics, gripper=reactive.gripper_body(judge))
    camera = reactive.WRIST_L515
    print(
        f"closed loop: wrist camera {camera.width}×{camera.height}, near {camera.near} m, "
        f"{reactive.ApproachConfig().rate:g} Hz control"
    )
    wrist_stages = ("render", "inputs", "cloud", "candidates", "approach", "patches", "predict",
                    "rank", "collision", "track", "physics")  # fmt: skip
    print(f"{'candidates':>10} {'first [s]':>9} " + " ".join(f"{s:>10}" for s in wrist_stages)
          + f" {'total':>8} {'Hz':>6}")  # fmt: skip
    for n in args.wrist_candidates:
        first = _wrist_step(scene, library, predictor, n, args.mode, 0, target, sim)
        runs = [
            _wrist_step(scene, library, predictor, n, args.mode, 1 + k, target, sim)
            for k in range(args.calls)
        ]
        med = {s: statistics.median(r.get(s, 0.0) for r in runs) for s in (*wrist_stages, "total")}
        print(
            f"{n:>10} {first['total']:>9.2f} "
            + " ".join(f"{1000 * med[s]:>8.1f}ms" for s in wrist_stages)
            + f" {1000 * med['total']:>6.0f}ms {1 / med['total']:>6.1f}"
        )


if __name__ == "__main__":
    main()

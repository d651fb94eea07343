"""The collision filter against the judge's geometry: what it keeps that collides, what it drops
that is clear.

Per view, SE(3) candidates are drawn as every method draws them (`plan_grasps`, in draw order),
the filter (`grasping.collision`) is run at each clearance, and the judge's path check on the true
scene (`JudgeWorld`, stage 2) says which candidates really collide. Prints, per clearance, the
colliding and the clear candidates the filter keeps, and its median time per view.

  python benchmarks/bench_collision.py --scenes runs/benchmark/scenes --objects ../shared/meshes/ycb-bench
  python benchmarks/bench_collision.py --mesh ../shared/meshes/ycb-bench/025_mug.obj --views 4 --candidates 512

The first form takes the first view of every saved scene (a benchmark run's `scenes/`), with the
round's noise and candidate seeds; the second, one mesh standing alone on the table.
"""

from __future__ import annotations

import argparse
import collections
import statistics
import time
from pathlib import Path

import jax
import numpy as np
import trimesh

from vacgrasp_jax.grasping.clutter_data import draw_order
from vacgrasp_jax.grasping.collision import CollisionConfig, CollisionFilter
from vacgrasp_jax.grasping.judge import JudgeWorld
from vacgrasp_jax.grasping.loop import _attempt_seeds
from vacgrasp_jax.grasping.physics import Body, collision_shape
from vacgrasp_jax.grasping.planning import plan_grasps
from vacgrasp_jax.grasping.scenes import (
    Scene,
    SceneObject,
    load_scene,
    object_library,
    scene_library,
)
from vacgrasp_jax.grasping.view import observe_scene, scene_faces


def _views(args):
    """(scene, library, world, noise seed, candidate seed, faces) of every view to check."""
    if args.mesh:
        mesh = trimesh.load(args.mesh, force="mesh")
        name = Path(args.mesh).stem
        position = np.array([0.0, 0.0, -float(mesh.bounds[0, 2])])
        upright = np.array([1.0, 0.0, 0.0, 0.0])
        scene = Scene(
            level=1,
            seed=0,
            source="bench",
            objects=(SceneObject(name, "", 1.0, 1.0, tuple(position), tuple(upright)),),
        )
        body = Body(collision_shape(mesh, name, pieces="hull"), 1.0, position, upright)
        world = JudgeWorld([mesh], [body])
        for v in range(args.views):
            yield scene, {name: mesh}, world, v, 100 + v, 0
        return
    meshes = object_library(args.objects) if args.objects else None
    for path in sorted(Path(args.scenes).glob("*.json")):
        scene = load_scene(path)
        library = scene_library(scene, meshes)
        world = JudgeWorld.from_scene(scene, library)
        noise_seed, plan_seed = _attempt_seeds(scene.seed, 0)
        yield scene, library, world, noise_seed, plan_seed, scene_faces(scene, library)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    where = parser.add_mutually_exclusive_group(required=True)
    where.add_argument("--scenes", help="a benchmark run's scenes/ folder")
    where.add_argument("--mesh", help="one mesh file, standing alone on the table")
    parser.add_argument("--objects", default=None, help="the scenes' mesh folder")
    parser.add_argument("--views", type=int, default=4, help="noise seeds of the --mesh view")
    parser.add_argument("--candidates", type=int, default=256)
    parser.add_argument("--clearance-mm", type=float, nargs="+", default=[0.0, 5.0])
    args = parser.parse_args()

    kept = collections.Counter()
    seconds = collections.defaultdict(list)
    totals = collections.Counter()
    for scene, library, world, noise_seed, plan_seed, faces in _views(args):
        view = observe_scene(scene, library, seed=noise_seed, n_faces=faces)
        plan = jax.device_get(
            plan_grasps(
                view.depth, view.camera, scorer=draw_order, n_candidates=args.candidates,
                mode="se3", seed=plan_seed, camera_pose=view.pose, mask=view.mask, map_stride=16,
            )
        )  # fmt: skip
        n = plan.n_valid
        points = np.asarray(plan.centers[:n], np.float64)
        approaches = np.asarray(plan.approaches[:n], np.float64)
        approaches /= np.linalg.norm(approaches, axis=1, keepdims=True)
        truth = []
        for point, approach in zip(points, approaches):
            geometry = world._geometry(point, approach)
            truth.append(
                "missed"
                if geometry.target is None
                else "collides"
                if geometry.collided
                else "clear"
            )
        truth = np.array(truth)
        totals.update(truth.tolist())
        for mm in args.clearance_mm:
            clock = time.perf_counter()
            free = CollisionFilter.from_view(view, CollisionConfig(clearance=mm / 1e3)).free(
                points, approaches
            )
            seconds[mm].append(time.perf_counter() - clock)
            for kind in ("collides", "clear"):
                kept[mm, kind] += int(np.sum(free & (truth == kind)))
    print(
        f"{len(seconds[args.clearance_mm[0]])} views, {sum(totals.values())} SE(3) candidates: "
        f"{totals['collides']} collide on the true scene, {totals['clear']} clear"
    )
    print("| clearance [mm] | colliding kept | clear kept | filter s / view (median) |")
    print("|---|---|---|---|")
    for mm in args.clearance_mm:
        print(
            f"| {mm:g} | {kept[mm, 'collides']} | {kept[mm, 'clear']} | "
            f"{statistics.median(seconds[mm]):.3f} |"
        )


if __name__ == "__main__":
    main()

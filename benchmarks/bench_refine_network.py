"""Does refinement through the network climb the true quality? q̂ and the simulator's q, before and
after `grasping.refine_network.refine_with_network`, on settled clutter scenes.

    python benchmarks/bench_refine_network.py [--objects FOLDER] [--levels 1 4 7] [--seeds 2]
                                              [--model gacnn] [--candidates 256] [--grasps 64]
                                              [--mode se3|se2] [--ensemble cnn]

For each scene (a Table I level and seed; embedded objects by default, a mesh folder with
`--objects`, e.g. the YCB bench meshes) the static camera's view is planned in SE(3) with the
bundled network (`plan_grasps`), and `--grasps` candidates (ranks 33 onwards: not only the
network's favourites, which sit near its maxima) are refined through the network for each
setting of (steps, learning rate, cone). Both the start and the refined grasp are scored by the
simulator on the true meshes (`judge.oracle_quality`'s raw q of the pad on its target: no seal
threshold, so small changes show). Printed per setting, over all scenes: the median gain in q̂,
the mean gain in q, and the shares of moved grasps whose q rose or fell by more than 1e-3; beside
them the same for a control: each grasp moved as far as refinement moved it (the same lateral
distance, the same turn of the approach) in a random direction. `--mode se3` starts from
approaches along the estimated surface normal, `--mode se2` from approaches straight down the
viewing axis, which refinement may turn toward the surface.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
import warnings

import numpy as np

from vacgrasp_jax.grasping.judge import JudgeWorld
from vacgrasp_jax.grasping.planning import plan_grasps
from vacgrasp_jax.grasping.refine_network import refine_with_network
from vacgrasp_jax.grasping.scenes import SceneConfig, make_scene, object_library
from vacgrasp_jax.grasping.view import ViewConfig, observe_scene
from vacgrasp_jax.learn.checkpoint import load_model

# (steps, learning rate, cone half-angle [deg]); a cone of 0.01° holds the approach fixed.
SETTINGS = ((1, 0.05, 15.0), (10, 0.05, 15.0), (10, 0.02, 15.0), (10, 0.05, 0.01))


def random_moves(points, approaches, centers, new_approaches, rng):
    """The control: each grasp moved as far as refinement moved it (the same lateral distance
    and the same turn of the approach), in a random direction."""
    d = approaches / np.linalg.norm(approaches, axis=1, keepdims=True)
    out_c, out_d = [], []
    for p, a, c, na in zip(points, d, centers, new_approaches):
        basis = np.linalg.svd(a[None])[2][1:]  # two unit vectors across the approach
        shift = np.linalg.norm((c - p) - np.dot(c - p, a) * a)
        turn = np.arccos(np.clip(np.dot(a, na / np.linalg.norm(na)), -1.0, 1.0))
        u, v = rng.normal(size=2) @ basis, rng.normal(size=2) @ basis
        u, v = u / np.linalg.norm(u), v / np.linalg.norm(v)
        out_c.append(p + shift * u)
        out_d.append(np.cos(turn) * a + np.sin(turn) * v)
    return np.asarray(out_c), np.asarray(out_d)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--objects", default=None, help="mesh folder (default: embedded objects)")
    parser.add_argument("--levels", type=int, nargs="+", default=[1, 4, 7])
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--model", default="gacnn")
    parser.add_argument(
        "--ensemble", default=None, help="also refine on the mean q̂ of --model and this model"
    )
    parser.add_argument("--candidates", type=int, default=256)
    parser.add_argument("--grasps", type=int, default=64)
    parser.add_argument(
        "--mode",
        choices=("se3", "se2"),
        default="se3",
        help="the plan the starts come from: se3 (approach along the estimated normal) or se2 "
        "(straight down the viewing axis, so refinement can turn it toward the surface)",
    )
    args = parser.parse_args()

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        library = object_library(args.objects)
    pieces = "hull" if args.objects is None else "coacd"
    predictor = load_model(args.model)
    cases = []
    for level in args.levels:
        for seed in range(args.seeds):
            scene = make_scene(level, seed, library, SceneConfig(pieces=pieces))
            view = observe_scene(scene, library, ViewConfig(), seed)
            world = JudgeWorld.from_scene(scene, library)
            plan = plan_grasps(
                view.depth, view.camera, predictor, n_candidates=args.candidates, mode=args.mode,
                seed=seed, camera_pose=view.pose, mask=view.mask, map_stride=16,
            )  # fmt: skip
            n = min(plan.n_valid - 32, args.grasps)
            if n < 1:
                continue
            points = np.asarray(plan.centers[32 : 32 + n])
            approaches = np.asarray(plan.approaches[32 : 32 + n])
            q0 = world.oracle_quality(points, approaches).q_raw
            cases.append((view, world, points, approaches, q0))
    print(
        f"{len(cases)} scenes (levels {args.levels}, {args.seeds} seeds), model {args.model}, "
        f"{args.grasps} grasps each ({args.mode} plan ranks 33+), simulator q on the true meshes"
    )
    print(
        f"{'model':>12} {'steps':>5} {'lr':>5} {'cone°':>6} {'Δq̂ med':>8} {'Δq mean':>8} {'Δq med':>7} "
        f"{'q up':>5} {'q down':>6} {'moved':>6} {'s/call':>7} | random: {'Δq mean':>8} "
        f"{'q up':>5} {'q down':>6}"
    )
    rows = [(predictor, args.model, *setting) for setting in SETTINGS]
    if args.ensemble:
        pair = (predictor, load_model(args.ensemble))
        rows += [(pair, f"{args.model}+{args.ensemble}", *setting) for setting in SETTINGS]
    rng = np.random.default_rng(0)
    for refiner, label, steps, lr, cone in rows:
        gains_hat, gains, times, moved_all, control = [], [], [], [], []
        for view, world, points, approaches, q0 in cases:
            start = time.perf_counter()
            result = refine_with_network(
                view.depth, view.camera, refiner, points, approaches, camera_pose=view.pose,
                steps=steps, learning_rate=lr, cone_angle=math.radians(cone), min_depth=0.5,
            )  # fmt: skip
            np.asarray(result.q_hat)
            times.append(time.perf_counter() - start)
            q1 = world.oracle_quality(np.asarray(result.centers), np.asarray(result.approaches))
            moved = np.asarray(result.best_step) > 0
            gains_hat.extend(np.asarray(result.q_hat - result.q_hat_start)[moved])
            gains.extend((q1.q_raw - q0)[moved])
            moved_all.extend(moved)
            rc, rd = random_moves(
                points, approaches, np.asarray(result.centers), np.asarray(result.approaches), rng
            )
            control.extend((world.oracle_quality(rc, rd).q_raw - q0)[moved])
        gains, control = np.asarray(gains), np.asarray(control)
        print(
            f"{label:>12} {steps:>5} {lr:>5} {cone:>6} "
            f"{statistics.median(gains_hat):>8.3f} "
            f"{gains.mean():>+8.3f} {np.median(gains):>+7.3f} {np.mean(gains > 1e-3):>5.2f} "
            f"{np.mean(gains < -1e-3):>6.2f} {np.mean(moved_all):>6.2f} "
            f"{statistics.median(times[1:] or times):>7.2f} | {control.mean():>+8.3f} "
            f"{np.mean(control > 1e-3):>5.2f} {np.mean(control < -1e-3):>6.2f}"
        )


if __name__ == "__main__":
    main()

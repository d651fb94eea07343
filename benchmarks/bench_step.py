"""Time of one control step of the clutter benchmark, stage by stage (paper VI: a 15 Hz loop).

    python benchmarks/bench_step.py [--objects FOLDER] [--level 7] [--candidates 256 512]
                                    [--model gacnn] [--mode se3] [--calls 10]

A settled Table I scene (embedded objects by default; a mesh folder with `--objects`, e.g. the YCB
bench meshes) seen by the static Kinect v2-like camera (`grasping.view`), then the policy's
stages: render (with depth noise), cloud, candidates, approach, patches, network, choice (rank),
for each candidate count, with a bundled network (`load_model`). The first call compiles and is
reported apart; then `--calls` steps, each with a new seed (new noise, new candidates), and the
median of each stage. The judge and the physics are not part of the policy's step and are not
timed here (their time per attempt is in the benchmark's timings.csv).
"""

from __future__ import annotations

import argparse
import statistics
import time
import warnings

from vacgrasp_jax.grasping.planning import plan_grasps
from vacgrasp_jax.grasping.scenes import SceneConfig, make_scene, object_library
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--objects", default=None, help="mesh folder (default: embedded objects)")
    parser.add_argument("--level", type=int, default=7)
    parser.add_argument("--candidates", type=int, nargs="+", default=[256, 512])
    parser.add_argument("--model", default="gacnn")
    parser.add_argument("--mode", choices=("se2", "se3"), default="se3")
    parser.add_argument("--calls", type=int, default=10)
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


if __name__ == "__main__":
    main()

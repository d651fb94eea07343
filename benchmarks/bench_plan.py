"""Stage times of `plan_grasps` (depth in, grasps out) on a rendered tabletop scene.

    python benchmarks/bench_plan.py [--preset compact] [--candidates 256] [--mode se3] [--calls 10]

A RealSense D435 depth image (640 × 480, σ_C = 2 mm) of four embedded objects on a table, seen
from 60 cm above; a freshly initialised network of the preset (the cost of a forward pass does
not depend on the weights). The first call compiles and is reported apart; then `--calls` calls,
each with a new seed and a new noise draw (as a policy's control steps), and the median of each
stage. Runs on whatever JAX device is there.
"""

from __future__ import annotations

import argparse
import statistics
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from vacgrasp_jax.grasping.planning import plan_grasps
from vacgrasp_jax.learn.models import create_model, model_config
from vacgrasp_jax.world.camera import (
    Camera,
    RenderSettings,
    add_depth_noise,
    look_at,
    render_depth,
    scene_triangles,
)
from vacgrasp_jax.world.meshes import MeshWarning, mesh_from_arrays
from vacgrasp_jax.world.objects import make_object


def _scene(camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """(clean depth, camera pose) of a box, a can, a cup and a plate on a table."""
    names, places = (
        ("box", "can", "cup", "plate"),
        ((-0.1, 0.05), (0.08, 0.08), (0.05, -0.1), (-0.1, -0.12)),
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", MeshWarning)
        table = mesh_from_arrays(
            np.array([[-1.0, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]]),
            np.array([[0, 1, 2], [0, 2, 3]]),
        )
    meshes = [mesh_from_arrays(make_object(n).vertices, make_object(n).faces) for n in names]
    poses = np.stack([np.eye(4)] * (len(names) + 1)).astype(np.float32)
    for pose, (x, y) in zip(poses, places):
        pose[:2, 3] = x, y
    triangles, valid = scene_triangles(meshes + [table], jnp.asarray(poses))
    eye = np.array([0.0, 0.0, 0.6])
    pose = look_at(eye, eye - np.array([0.0, 0.0, 1.0]))
    depth, _ = render_depth(triangles, valid, pose, camera, RenderSettings())
    return np.asarray(depth), np.asarray(pose)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="compact", help="model preset (compact, tiny, paper)")
    parser.add_argument("--candidates", type=int, default=256)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--mode", choices=("se2", "se3"), default="se3")
    parser.add_argument("--calls", type=int, default=10)
    args = parser.parse_args()
    camera = Camera()
    depth, pose = _scene(camera)
    model = create_model(model_config(args.preset), seed=0)
    from flax import nnx

    graphdef, state = nnx.split(model)
    forward = jax.jit(lambda s, p: nnx.merge(graphdef, s)(p, train=False))
    predict = lambda patches: forward(state, patches)  # noqa: E731
    # Candidates on the objects only (the table is 60 cm away).
    mask = (depth > 0) & (depth < 0.595)
    device = jax.devices()[0]
    print(
        f"jax {jax.__version__} on {device.platform} ({device.device_kind}); {camera.width} × "
        f"{camera.height} image, {args.candidates} candidates, {args.mode}, {args.preset} network"
    )
    intrinsics = (camera.fx, camera.fy, camera.cx, camera.cy)

    def call(seed: int):
        noisy = add_depth_noise(jnp.asarray(depth), jax.random.key(seed), 0.002)
        return plan_grasps(
            noisy, intrinsics, predict, n_candidates=args.candidates, mode=args.mode, seed=seed,
            mask=mask, batch_size=args.batch, min_depth=0.4,
        )  # fmt: skip

    start = time.perf_counter()
    first = call(0)
    print(f"first call (compiles): {time.perf_counter() - start:.2f} s")
    stages: dict[str, list[float]] = {}
    for seed in range(1, args.calls + 1):
        for stage, seconds in call(seed).timings().items():
            stages.setdefault(stage, []).append(seconds)
    for stage, values in stages.items():
        print(f"  {stage:11s} {1e3 * statistics.median(values):8.1f} ms")
    total = statistics.median(stages["total"])
    print(f"{1 / total:.1f} plans/s; best q̂ of the first call {float(first.scores[0]):.3f}")


if __name__ == "__main__":
    main()

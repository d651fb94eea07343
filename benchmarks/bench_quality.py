"""Grasps per second of the batched JAX path and of the Clarabel path on the YCB bench meshes.

    python benchmarks/bench_quality.py [--meshes DIR] [--objects N] [--grasps B] [--reference-grasps R]

Both paths run in one process on the same grasps (area-weighted surface points, approach within
15° of the inward normal). JAX timings exclude the first (compiling) call and are the median of
three runs per mesh; the Clarabel path includes the same JAX projection and is timed once.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import jax
import numpy as np

from vacgrasp_jax import grasp_quality, grasp_quality_reference, load_folder, to_trimesh
from vacgrasp_jax.sampling import sample_surface_grasps

DEFAULT = Path(__file__).resolve().parents[2] / "shared" / "meshes" / "ycb-bench"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--meshes", type=Path, default=DEFAULT)
    parser.add_argument("--objects", type=int, default=8, help="first N meshes by name (0: all)")
    parser.add_argument("--grasps", type=int, default=1024, help="JAX grasps per mesh")
    parser.add_argument("--reference-grasps", type=int, default=16, help="Clarabel grasps per mesh")
    args = parser.parse_args()
    if not args.meshes.is_dir():
        raise SystemExit(f"bench_quality: no meshes at {args.meshes}")
    meshes = load_folder(args.meshes)
    names = sorted(meshes)[: args.objects or None]
    print(
        f"jax {jax.__version__} on {jax.devices()[0].platform}, {len(names)} meshes, {args.grasps} grasps each"
    )
    print(
        f"{'mesh':24s} {'faces':>6s} {'jax g/s':>9s} {'clarabel g/s':>12s} {'ratio':>7s} {'overflow':>8s} {'mean q':>7s}"
    )
    jax_rates, ref_rates = [], []
    for i, name in enumerate(names):
        mesh = meshes[name]
        centers, approaches = sample_surface_grasps(
            to_trimesh(mesh), args.grasps, seed=i, cone_angle=np.radians(15)
        )
        result = grasp_quality(mesh, centers, approaches)
        jax.block_until_ready(result.q)
        times = []
        for _ in range(3):
            start = time.perf_counter()
            jax.block_until_ready(grasp_quality(mesh, centers, approaches).q)
            times.append(time.perf_counter() - start)
        jax_rate = args.grasps / statistics.median(times)
        k = args.reference_grasps
        grasp_quality_reference(mesh, centers[:k], approaches[:k])  # compile its projection
        start = time.perf_counter()
        grasp_quality_reference(mesh, centers[:k], approaches[:k])
        ref_rate = k / (time.perf_counter() - start)
        jax_rates.append(jax_rate)
        ref_rates.append(ref_rate)
        faces = int(np.asarray(mesh.valid).sum())
        overflow = float(np.mean(np.asarray(result.overflow)))
        print(
            f"{name:24s} {faces:6d} {jax_rate:9.1f} {ref_rate:12.2f} {jax_rate / ref_rate:7.1f} {overflow:8.1%} {float(np.mean(result.q)):7.3f}"
        )
    jm, rm = statistics.median(jax_rates), statistics.median(ref_rates)
    print(f"median: jax {jm:.1f} grasps/s, clarabel {rm:.2f} grasps/s, ratio {jm / rm:.1f}")


if __name__ == "__main__":
    main()

"""List sizes per mesh (`sim.budget`): the buckets, and first-pass overflow on the YCB fixture meshes.

Compile budget: the fixture meshes share the 4096-face bucket, and every demand is counted by the
probe's own program (`measure_demand`, 64 grasps a call), so the module compiles it once.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from vacgrasp_jax import load_folder, to_trimesh
from vacgrasp_jax.sim.budget import PROBE_GRASPS, budget_from_demand, measure_demand, size_bucket
from vacgrasp_jax.world.sampling import sample_surface_grasps


def test_size_buckets_are_powers_of_two_and_their_halfway_points():
    assert [size_bucket(n) for n in (1, 2, 3, 4, 5, 6, 7, 8)] == [1, 2, 4, 4, 6, 6, 8, 8]
    assert [size_bucket(n) for n in (9, 12, 13, 16, 17, 24, 25)] == [12, 12, 16, 16, 24, 24, 32]
    assert size_bucket(1025) == 1536 and size_bucket(1537) == 2048
    for need in range(1, 5000):
        size = size_bucket(need)
        assert need <= size < 2 * need, need
    # Sizes are the largest demand × 1.25, bucketed; clusters no more than the mesh has.
    demand = np.array([[100, 1000, 1100], [300, 2000, 1200]])
    assert budget_from_demand(demand, n_clusters=1024) == (384, 3072, 1536)
    assert budget_from_demand(demand, n_clusters=200) == (256, 3072, 1536)


def test_first_pass_overflow_is_below_one_percent_on_every_fixture_mesh(ycb_fixture_dir):
    """64 grasps per mesh other than the probe's (another seed, within 20° of the normal, where
    synthesis samples) fit the lists sized when the mesh was loaded: a demand above a limit is
    exactly a first-pass overflow."""
    meshes = load_folder(ycb_fixture_dir)
    report = {}
    for k, (name, mesh) in enumerate(meshes.items()):
        tm = to_trimesh(mesh)
        centers, approaches = sample_surface_grasps(
            tm, PROBE_GRASPS, seed=1000 + k, cone_angle=math.radians(20.0)
        )
        over = np.any(measure_demand(mesh, centers, approaches) > np.asarray(mesh.budget), axis=1)
        report[name] = (mesh.budget, float(np.mean(over)))
    assert len(report) == 8
    assert all(rate <= 0.01 for _, rate in report.values()), report  # of 64 grasps: none
    # The lists follow the meshes: not every mesh gets the same sizes.
    assert len({budget for budget, _ in report.values()}) > 1, report


if __name__ == "__main__":
    raise SystemExit(pytest.main([__file__, "-q"]))

"""List sizes per mesh (`sim.budget`): the buckets, and first-pass overflow on the YCB fixture meshes.

Compile budget: the fixture meshes share the 4096-face bucket, and every demand is counted by the
probe's own program (`measure_demand`, 64 grasps a call), so the module compiles it once; the
probe's retry at larger limits compiles three small programs more (16 grasps on the torus).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from vacgrasp_jax import grasp_quality, load_folder, load_mesh, mesh_from_arrays, to_trimesh
from vacgrasp_jax.sim import budget
from vacgrasp_jax.sim.budget import (
    PROBE_GRASPS,
    budget_from_demand,
    first_pass_overflow,
    measure_demand,
    measured,
    size_bucket,
    with_budget,
)
from vacgrasp_jax.types import DEFAULT_LIMITS
from vacgrasp_jax.world.objects import default_objects, make_object
from vacgrasp_jax.world.sampling import sample_surface_grasps


def test_size_buckets_are_powers_of_two_and_their_halfway_points():
    assert [size_bucket(n) for n in (1, 2, 3, 4, 5, 6, 7, 8)] == [1, 2, 4, 4, 6, 6, 8, 8]
    assert [size_bucket(n) for n in (9, 12, 13, 16, 17, 24, 25)] == [12, 12, 16, 16, 24, 24, 32]
    assert size_bucket(1025) == 1536 and size_bucket(1537) == 2048
    for need in range(1, 5000):
        size = size_bucket(need)
        assert need <= size < 2 * need, need
    # Shares are the mean demand plus 4 standard errors of a batch's mean, bucketed (here
    # 200 + 4 · 100 / √32 = 270.7, 1,853.6 and 1,185.4); clusters no more than the mesh has.
    demand = np.array([[100, 1000, 1100], [300, 2000, 1200]])
    assert budget_from_demand(demand, n_clusters=1024) == (384, 2048, 1536)
    assert budget_from_demand(demand, n_clusters=200) == (256, 2048, 1536)
    assert budget_from_demand(demand, n_clusters=1024, batch_size=2) == (512, 3072, 1536)


def test_a_batch_overflows_from_the_grasp_whose_part_ends_beyond_its_list():
    demand = np.array([[10, 100, 50], [30, 100, 50], [1, 1, 1], [10, 10, 10], [60, 1, 1]])
    # Batches of 2 with lists of 2 × (20, 100, 60): the second grasp's clusters end at 40 (they
    # fit), the fourth's at 11 (its batch starts at the third), the fifth's at 60 > 40.
    over = first_pass_overflow(demand, (20, 100, 60), batch_size=2)
    np.testing.assert_array_equal(over, [False, False, False, False, True])
    over = first_pass_overflow(demand, (20, 100, 60), batch_size=5)  # 111 > 100 clusters
    np.testing.assert_array_equal(over, [False, False, False, False, True])
    over = first_pass_overflow(demand, (20, 40, 60), batch_size=5)  # crossings end at 200, 201
    np.testing.assert_array_equal(over, [False, False, True, True, True])


@pytest.mark.slow  # ~25 s: the probe compiled at two list sizes
def test_the_probe_counts_again_at_its_larger_limits_where_the_first_overflow(monkeypatch):
    mesh = default_objects()["torus"]
    centers, approaches = sample_surface_grasps(to_trimesh(mesh), 16, seed=3)
    exact = measure_demand(mesh, centers, approaches)
    assert np.all(exact > 0)
    tiny = tuple(int(x) for x in exact.mean(axis=0) // 2)  # the grasps need twice as much
    monkeypatch.setattr(budget, "PROBE_LIMITS", (tiny,))
    cut = measure_demand(mesh, centers, approaches)
    assert np.any(cut != exact)  # the later grasps' counts, cut short
    monkeypatch.setattr(budget, "PROBE_LIMITS", (tiny, DEFAULT_LIMITS))
    np.testing.assert_array_equal(measure_demand(mesh, centers, approaches), exact)


def test_first_pass_overflow_is_below_one_percent_on_every_fixture_mesh(ycb_fixture_dir):
    """64 grasps per mesh other than the probe's (another seed, within 20° of the normal, where
    synthesis samples) fit the lists measured for the mesh, in batches of 32 (the kernel flags
    exactly these, `test_projection`)."""
    meshes = {name: measured(mesh) for name, mesh in load_folder(ycb_fixture_dir).items()}
    report = {}
    for k, (name, mesh) in enumerate(meshes.items()):
        tm = to_trimesh(mesh)
        centers, approaches = sample_surface_grasps(
            tm, PROBE_GRASPS, seed=1000 + k, cone_angle=math.radians(20.0)
        )
        over = first_pass_overflow(measure_demand(mesh, centers, approaches), mesh.budget)
        report[name] = (mesh.budget, float(np.mean(over)))
    assert len(report) == 8
    assert all(rate <= 0.01 for _, rate in report.values()), report  # of 64 grasps: none
    # The lists follow the meshes: not every mesh gets the same sizes.
    assert len({budget for budget, _ in report.values()}) > 1, report


def test_meshes_are_measured_where_quality_is_computed(tmp_path):
    """Loading a file runs no kernel (no budget yet); where quality is first computed the mesh
    gets the budget `with_budget` measures, the same whether it came from a file or from arrays
    (which before got the global limits); `budget=False` keeps the global limits."""
    tm = make_object("capsule")
    tm.export(tmp_path / "capsule.obj")
    loaded = load_mesh(tmp_path / "capsule.obj")
    built = mesh_from_arrays(tm.vertices, tm.faces)
    assert loaded.budget is None and built.budget is None
    expected = with_budget(built).budget
    assert measured(loaded).budget == measured(built).budget == expected
    grasp_quality(built, [0.0, 0.0, 0.05], [0.0, 0.0, -1.0])
    assert expected in budget._MEASURED.values()
    fixed = load_mesh(tmp_path / "capsule.obj", budget=False)
    assert fixed.budget == DEFAULT_LIMITS and measured(fixed).budget == DEFAULT_LIMITS


if __name__ == "__main__":
    raise SystemExit(pytest.main([__file__, "-q"]))

"""The names the public API had before its one vocabulary (docs/library.md § Vocabulary) still
work for one release, each with a DeprecationWarning that names its replacement."""

from __future__ import annotations

import importlib
from types import SimpleNamespace

import numpy as np
import pytest

from vacgrasp_jax.cli import main
from vacgrasp_jax.grasping.benchmark import BenchmarkConfig, run_benchmark
from vacgrasp_jax.grasping.collision import CollisionFilter
from vacgrasp_jax.grasping.dexnet import DexNet3Result
from vacgrasp_jax.grasping.judge import OracleScores, Outcome, judge_grasp, oracle_quality
from vacgrasp_jax.grasping.planning import GraspPlan
from vacgrasp_jax.grasping.policies import RankedGrasps
from vacgrasp_jax.grasping.refine_network import refine_with_network

DOWN = np.array([[0.0, 0.0, -1.0]])


def _plan(**fields):
    n = 2
    base = dict(
        approaches=np.tile(DOWN, (n, 1)),
        frames=np.tile(np.eye(3), (n, 1, 1)),
        pixels=np.zeros((n, 2), np.int32),
        valid=np.ones(n, bool),
        patches=np.zeros((n, 3, 24, 24)),
        quality_map=np.zeros((4, 4)),
    )
    return GraspPlan(**base, **fields)


def test_old_field_names_read_and_construct():
    centers, scores = np.arange(6.0).reshape(2, 3), np.array([0.9, 0.5])
    plan = _plan(centers=centers, scores=scores)
    with pytest.warns(DeprecationWarning, match="GraspPlan.points is deprecated; use .centers"):
        np.testing.assert_array_equal(plan.points, centers)
    with pytest.warns(DeprecationWarning, match="use .scores"):
        np.testing.assert_array_equal(plan.quality, scores)
    with pytest.warns(DeprecationWarning) as caught:
        old = _plan(points=centers, quality=scores)
    assert sorted(str(w.message).split(": ")[1] for w in caught) == [
        "'points' is deprecated; use 'centers'",
        "'quality' is deprecated; use 'scores'",
    ]
    np.testing.assert_array_equal(old.centers, centers)
    with pytest.raises(TypeError, match="both"):
        _plan(points=centers, centers=centers, scores=scores)

    ranked = RankedGrasps(centers, np.tile(DOWN, (2, 1)), scores, 2, {})
    with pytest.warns(DeprecationWarning, match="RankedGrasps.points"):
        assert ranked.points is ranked.centers
    with pytest.warns(DeprecationWarning):
        assert RankedGrasps(points=centers, approaches=DOWN, scores=scores, n_candidates=2,
                            seconds={}).centers is centers  # fmt: skip

    outcome = Outcome(True, "success", 0, center=(0.0, 0.0, 0.05))
    with pytest.warns(DeprecationWarning, match="Outcome.contact"):
        assert outcome.contact == (0.0, 0.0, 0.05)
    # Files keep their keys: an outcome is still written with "contact".
    assert outcome.to_dict()["contact"] == [0.0, 0.0, 0.05] and "center" not in outcome.to_dict()

    oracle = OracleScores(np.zeros(1, int), np.zeros(1), np.ones(1), np.ones(1), ("ok",))
    with pytest.warns(DeprecationWarning, match="use .q_raw"):
        assert oracle.quality is oracle.q_raw
    dexnet = DexNet3Result(*[np.zeros(1)] * 12)
    with pytest.warns(DeprecationWarning, match="use .scores"):
        assert dexnet.quality is dexnet.scores


def test_old_keyword_names():
    world = SimpleNamespace(judge=lambda c, a: ("judged", c), oracle_quality=lambda c, a: c)
    with pytest.warns(DeprecationWarning, match="'point' is deprecated; use 'center'"):
        assert judge_grasp(world, point=1, approach=2) == ("judged", 1)
    with pytest.warns(DeprecationWarning, match="'points' is deprecated; use 'centers'"):
        assert oracle_quality(world, points=3, approaches=4) == 3
    cloud = CollisionFilter(np.zeros((0, 3)))
    with pytest.warns(DeprecationWarning, match="'contacts' is deprecated; use 'centers'"):
        free = cloud.free(contacts=[[0.0, 0.0, 0.05]], approaches=DOWN)
    assert free.tolist() == [True]


def test_refine_with_network_takes_the_old_argument_order():
    """The predictor first, as before 0.2: swapped into place, with a warning (and then the
    grasps' shape is checked as usual)."""
    predictor = SimpleNamespace(functional=lambda: None)
    depth = np.ones((8, 8), np.float32)
    with pytest.warns(DeprecationWarning, match="the predictor now follows the image"):
        with pytest.raises(ValueError, match=r"\(3,\) or \(B, 3\)"):
            refine_with_network(predictor, depth, (8, 8, 4, 4), np.zeros((2, 2)), np.zeros((2, 2)))


def test_serial_backend_means_local(tmp_path, capsys):
    with pytest.warns(DeprecationWarning, match='"serial" is deprecated; use "local"'):
        with pytest.raises(ValueError, match="null"):  # a path that fails at once, after it
            run_benchmark(BenchmarkConfig(), tmp_path / "\0", backend="serial")
    missing = str(tmp_path / "missing.toml")
    code = main(["benchmark", "--backend", "serial", "--config", missing, "--out", str(tmp_path)])
    err = capsys.readouterr().err.splitlines()
    assert err[0] == "vacgrasp: warning: --backend serial is deprecated; use --backend local"
    assert code != 0 and err[1].startswith("vacgrasp: error:")


@pytest.mark.parametrize(
    "old, name, new",
    [
        ("vacgrasp_jax.grasping.observe", "SceneView", "vacgrasp_jax.grasping.view"),
        ("vacgrasp_jax.grasping.refine", "refine_plan", "vacgrasp_jax.grasping.refine_network"),
        ("vacgrasp_jax.data.config", "SceneConfig", "vacgrasp_jax.data.config"),
    ],
)
def test_old_module_paths(old, name, new):
    module = importlib.import_module(old)
    with pytest.warns(DeprecationWarning, match="deprecated"):
        found = getattr(module, name)
    expected = "PlacementConfig" if name == "SceneConfig" else name
    assert found is getattr(importlib.import_module(new), expected)

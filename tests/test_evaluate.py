"""Evaluation report (paper VII-A, Figs. 8–10) on a tiny synthesised dataset and tiny trained runs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from helpers import small_model

from vacgrasp_jax.data.config import config_from_dict
from vacgrasp_jax.data.dataset import open_dataset
from vacgrasp_jax.data.synthesis import synthesize
from vacgrasp_jax.learn.checkpoint import load_model
from vacgrasp_jax.learn.evaluate import (
    evaluate_runs,
    load_test_grasps,
    quality_map,
    regression_metrics,
    resynthesize,
)
from vacgrasp_jax.learn.train import TrainConfig, train

# Two objects of one mesh size bucket (one compile of each synthesis program); a small camera.
DATA = {
    "seed": 5,
    "objects": {"names": ["cube", "can"]},
    "grasps": {"count": 32, "unit_size": 8},
    "split": {"test_objects": ["can"]},
    "camera": {
        "width": 160,
        "height": 120,
        "fx": 154.0,
        "fy": 154.0,
        "distance": [0.3, 0.4],
        "noise_sigma": 0.004,
    },
}
# The train step of test_train (same model and optimiser: one compile when both run in a session).
MODEL = small_model()
BATCH, STEPS = 16, 20
TRAIN = TrainConfig(
    preset="tiny",
    learning_rate=3e-3,
    schedule="constant",
    batch_size=BATCH,
    steps=STEPS,
    eval_every=STEPS,
    checkpoint_every=STEPS,
    log_every=STEPS,
    tensorboard=False,
)
NOISE = (0.002, 0.004)  # the second is the dataset's own σ: re-synthesis must reproduce it


@pytest.fixture(scope="session")
def dataset_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("eval") / "ds"
    synthesize(config_from_dict(DATA), out, quiet=True)
    return out


@pytest.fixture(scope="session")
def runs(dataset_dir, tmp_path_factory) -> dict[str, Path]:
    """Two runs of one architecture (one compile), different seeds: two networks to compare."""
    data = next(open_dataset(dataset_dir, split="train").iter_batches(1024, min_q=None))
    patches, q = data["patch"], data["q"]

    def make_batches(start_step):
        step = start_step
        while True:
            index = np.random.default_rng(step).permutation(len(q))[:BATCH]
            yield patches[index], q[index]
            step += 1

    root = tmp_path_factory.mktemp("runs")
    out = {}
    for name, seed in (("ga-cnn", 0), ("cnn", 1)):
        cfg = TrainConfig(**{**TRAIN.to_dict(), "seed": seed})
        # No validation (one compile fewer): the report reads the latest checkpoints.
        train(MODEL, cfg, make_batches, None, root / name, progress=None)
        out[name] = root / name
    return out


@pytest.fixture(scope="session")
def report(runs, dataset_dir, tmp_path_factory) -> tuple[dict, Path]:
    out = tmp_path_factory.mktemp("report")
    result = evaluate_runs(
        runs,
        dataset_dir,
        out,
        noise_levels=NOISE,
        max_grasps=None,
        map_grid=8,
        latency_batches=(1, 256),
        which="latest",
        progress=None,
    )
    return result, out


@pytest.mark.slow  # a whole evaluation report (~35 s), shared by these seven
def test_report_layout(report):
    result, out = report
    on_disk = json.loads((out / "report.json").read_text())
    assert on_disk == result
    for key in (
        "dataset",
        "networks",
        "prediction",
        "resynthesis",
        "attention",
        "quality_map",
        "latency",
        "paper",
        "files",
        "seconds",
        "summary",
    ):
        assert key in result, key
    expected = {
        "report.json",
        "predictions.npz",
        "fig8_ga-cnn.png",
        "fig8_cnn.png",
        "fig9_attention.png",
        "attention.npz",
        "fig10_quality_map.png",
        "quality_map.npz",
    }
    assert set(result["files"]) == expected
    for name in expected:
        data = (out / name).read_bytes()
        assert len(data) > 100, name
        if name.endswith(".png"):
            assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert result["dataset"]["test_objects"] == ["can"]
    assert result["quality_map"]["object"] == "can"
    summary = result["summary"]
    assert set(summary["networks"]) == {"ga-cnn", "cnn"}
    assert summary["paper"]["r2_noise"] == {"0.002": 0.904, "0.004": 0.893, "0.008": 0.812}
    assert summary["paper"]["mae"] == 0.049


@pytest.mark.slow  # a whole evaluation report (~35 s), shared by these seven
def test_metrics_are_finite_and_match_numpy(report, runs, dataset_dir):
    result, out = report
    arrays = np.load(out / "predictions.npz")
    q = arrays["q"].astype(np.float64)
    assert len(q) == result["dataset"]["n_evaluated"] > 0 and np.all(q > 0.3)
    grasps = load_test_grasps(open_dataset(dataset_dir, split="test"))
    np.testing.assert_array_equal(grasps["q"], q)
    for name in runs:
        for key, metrics in [("dataset", result["prediction"][name]["dataset_noise"])] + [
            (k, v) for k, v in result["prediction"][name]["noise"].items()
        ]:
            q_hat = arrays[f"q_hat/{name}/{key}"]
            for field in ("mae", "rmse", "bias", "r2", "r2_fit"):
                assert np.isfinite(metrics[field]), (name, key, field)
            r2 = 1 - np.sum((q - q_hat) ** 2) / np.sum((q - q.mean()) ** 2)
            np.testing.assert_allclose(metrics["r2"], r2, rtol=1e-6, atol=1e-9)
            np.testing.assert_allclose(metrics["mae"], np.mean(np.abs(q_hat - q)), rtol=1e-6)
        # The stored predictions are the model's own on the stored patches.
        padded = np.zeros((256, 3, 24, 24), np.float32)
        padded[: len(q)] = grasps["patch"]
        q_hat = np.asarray(load_model(runs[name], "latest").predict(padded))[: len(q)]
        np.testing.assert_allclose(arrays[f"q_hat/{name}/dataset"], q_hat, atol=1e-6)
        assert np.isfinite(result["summary"]["networks"][name]["map_mae"])
        for value in result["quality_map"]["metrics"][name].values():
            assert not isinstance(value, float) or np.isfinite(value)


@pytest.mark.slow  # a whole evaluation report (~35 s), shared by these seven
def test_resynthesis_keeps_grasps_and_changes_patches(report):
    result, _ = report
    own, other = result["resynthesis"]["0.004"], result["resynthesis"]["0.002"]
    assert own["grasps_match"] and other["grasps_match"]
    assert own["patches_equal_stored"] and own["max_patch_change"] == 0.0
    assert not other["patches_equal_stored"] and other["max_patch_change"] > 0.0
    # Half the noise: cells move by millimetres on average, not by a different scene (a cell
    # that empties or fills changes by up to 2 H).
    assert other["mean_patch_change"] < 0.005 and other["max_patch_change"] <= 0.06
    assert result["summary"]["resynthesis_ok"]


@pytest.mark.slow  # a whole evaluation report (~35 s), shared by these seven
def test_latency_and_attention(report):
    result, _ = report
    for name in ("ga-cnn", "cnn"):
        lat = result["latency"][name]
        assert lat["device"]
        for batch in ("1", "256"):
            assert lat[batch]["ms_per_grasp"] > 0 and lat[batch]["patches_per_s"] > 0
    picks = result["attention"]["grasps"]
    assert [p["pick"] for p in picks][:2] == ["highest q", "median q"]
    assert picks[0]["q"] >= picks[-1]["q"]
    for pick in picks:
        for share in pick["reg_v_share"].values():
            assert share is None or 0.0 <= share <= 1.0


@pytest.mark.slow  # a whole evaluation report (~35 s), shared by these seven
def test_quality_map_arrays(report):
    result, out = report
    qmap = np.load(out / "quality_map.npz")
    foreground = qmap["foreground"]
    assert foreground.shape == (8, 8) and foreground.sum() == result["quality_map"]["n_foreground"]
    assert np.all(np.isfinite(qmap["q"][foreground])) and np.all(np.isnan(qmap["q"][~foreground]))
    assert np.all((qmap["q"][foreground] > 0) & (qmap["q"][foreground] <= 1))
    for name in ("ga-cnn", "cnn"):
        q_hat = qmap[f"q_hat/{name}"]
        mae = np.mean(np.abs(q_hat[foreground] - qmap["q"][foreground]))
        np.testing.assert_allclose(result["quality_map"]["metrics"][name]["mae"], mae, rtol=1e-5)


def test_regression_metrics_known_cases():
    q = np.array([0.4, 0.5, 0.7, 0.9, 0.6])
    perfect = regression_metrics(q, q)
    assert perfect["mae"] == 0.0 and perfect["r2"] == 1.0 and perfect["n"] == 5
    mean = regression_metrics(q, np.full_like(q, q.mean()))
    assert abs(mean["r2"]) < 1e-12 and abs(mean["bias"]) < 1e-12
    assert regression_metrics(np.full(3, 0.5), np.full(3, 0.4))["r2"] is None
    with pytest.raises(ValueError, match="shape"):
        regression_metrics(q, q[:3])


@pytest.mark.slow  # a whole evaluation report (~35 s), shared by these seven
def test_resynthesis_relabel_reproduces_q(report, dataset_dir):
    """With the labels recomputed too, q is bit-identical to the stored one (the programs are
    those the dataset fixture and the report compiled: nothing new to compile)."""
    dataset = open_dataset(dataset_dir, split="test")
    grasps = load_test_grasps(dataset, max_grasps=8)
    redone = resynthesize(dataset, grasps, NOISE[0], relabel=True)
    check = redone["check"]
    assert check["q_equal_stored"] and check["grasps_match"] and check["units"] == 1
    np.testing.assert_array_equal(redone["q"], grasps["q"])
    assert not check["patches_equal_stored"]


def test_test_grasps_cap_and_map_object_errors(dataset_dir):
    dataset = open_dataset(dataset_dir, split="test")
    every = load_test_grasps(dataset)
    capped = load_test_grasps(dataset, max_grasps=10)
    assert len(capped["q"]) == 10 < len(every["q"]) and np.all(capped["q"] > 0.3)
    assert set(capped["unit"]) <= set(every["unit"])
    with pytest.raises(ValueError, match="not in the dataset"):
        quality_map({}, dataset, "sphere")
    with pytest.raises(ValueError, match="has no 'test' units"):
        quality_map({}, dataset, "cube")  # a training object


@pytest.mark.slow  # a whole evaluation report (~35 s), shared by these seven
def test_noise_levels_share_one_synthesis_program(report, dataset_dir):
    """Re-observing units at a noise level no run has used compiles nothing: σ_C is traced, so
    the dataset's own observe program (compiled by the fixture's synthesis) serves every σ."""
    from vacgrasp_jax.data import synthesis

    dataset = open_dataset(dataset_dir, split="test")
    grasps = load_test_grasps(dataset, max_grasps=8)
    before = synthesis._observe_unit._cache_size()
    redone = resynthesize(dataset, grasps, 0.008)
    assert synthesis._observe_unit._cache_size() == before
    check = redone["check"]
    assert check["grasps_match"] and not check["patches_equal_stored"]
    assert 0.0 < check["mean_patch_change"] < 0.01


@pytest.mark.slow  # ~7 s; test_camera checks the traced noise (one program for every σ) by default
def test_traced_noise_reproduces_the_constant_noise_program(dataset_dir):
    """The observe program with σ_C traced gives, bit for bit, what it gave when σ_C was a
    compile-time constant (compiled here with the camera static), so datasets keep their bytes."""
    import functools
    import math

    import jax

    from vacgrasp_jax.data import synthesis

    config = config_from_dict(DATA)
    meshes, _ = synthesis.load_objects(config)
    synth = synthesis.Synthesizer(config, meshes)
    unit = synthesis.plan_units(list(meshes), config)[0]
    n = math.ceil(synthesis._OVERSAMPLE * config.grasps.unit_size)
    draw = synthesis._sample_unit(unit.seed, synth.surface(unit.object_id), config, n)
    args = [synth.meshes[unit.object_id], synth.table] + [
        draw[k] for k in ("object_pose", "eye", "look", "center", "approach", "roll")
    ]
    args.append(synthesis._key_data(unit.seed))
    static = jax.jit(
        synthesis._observe_unit.__wrapped__,
        static_argnames=("camera", "render", "size", "gripper"),
    )
    kwargs = dict(camera=synth.camera, render=synth.render, size=synth.size, gripper=config.gripper)
    traced = functools.partial(synthesis._observe_unit, **kwargs)
    for got, want in zip(traced(*args), static(*args, **kwargs)):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))

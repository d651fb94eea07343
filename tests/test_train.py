"""Training loop, Orbax checkpoints, resume, load_model: on the `tiny` preset, CPU."""

from __future__ import annotations

import hashlib
import itertools
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from flax import nnx
from helpers import small_model

from vacgrasp_jax.learn.checkpoint import CheckpointError, load_model
from vacgrasp_jax.learn.models import model_config
from vacgrasp_jax.learn.train import RECIPES, TrainConfig, init_train_state, pad_batch, train

REPO = Path(__file__).resolve().parents[1]
N_DATA, BATCH, STEPS = 32, 16, 40
# Two stages of one block: the loop is model-agnostic, and XLA on 2 CPU cores compiles the train
# step of the 4-stage `tiny` in 10-25 s against 5-14 s for this one.
MODEL = small_model()
# One optimiser setup for every run here, so the train step compiles once per session.
CONFIG = TrainConfig(
    preset="tiny",
    learning_rate=3e-3,
    schedule="constant",
    batch_size=BATCH,
    steps=STEPS,
    eval_every=20,
    checkpoint_every=20,
    log_every=5,
    seed=0,
)


def _dataset(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Tilted planes with noise; q falls with the tilt (a learnable stand-in for real labels)."""
    rng = np.random.default_rng(seed)
    u = np.linspace(-0.025, 0.025, 24, dtype=np.float32)
    x, y = np.meshgrid(u, u, indexing="xy")
    tilt = rng.uniform(-0.6, 0.6, (n, 2)).astype(np.float32)
    z = tilt[:, :1, None] * x + tilt[:, 1:, None] * y
    z += 0.001 * rng.standard_normal(z.shape).astype(np.float32)
    patches = np.stack([np.broadcast_to(x, z.shape), np.broadcast_to(y, z.shape), z], axis=1)
    q = 1.0 - 0.8 * np.linalg.norm(tilt, axis=1) / 0.85
    return patches.astype(np.float32), q.astype(np.float32)


PATCHES, Q = _dataset(N_DATA)


def make_batches(start_step: int):
    """Batch of step s: a permutation drawn from seed s (the data order is a function of the step)."""
    step = start_step
    while True:
        index = np.random.default_rng(step).permutation(N_DATA)[:BATCH]
        yield PATCHES[index], Q[index]
        step += 1


def val_batches():
    return [(PATCHES[:20], Q[:20]), (PATCHES[20:], Q[20:])]


def _params(params) -> list[np.ndarray]:
    return [np.asarray(x) for x in jax.tree.leaves(nnx.to_pure_dict(params))]


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory):
    out_dir = tmp_path_factory.mktemp("run") / "reference"
    return train(MODEL, CONFIG, make_batches, val_batches, out_dir, progress=None)


def test_recipes_resolve():
    paper = TrainConfig(recipe="paper", steps=1000).resolved()
    assert (paper.learning_rate, paper.batch_size, paper.schedule) == (5e-6, 128, "constant")
    assert paper.weight_decay == 0 and paper.grad_clip == 0
    default = TrainConfig(steps=1000).resolved()
    assert (default.learning_rate, default.batch_size, default.warmup_steps) == (1e-3, 256, 50)
    assert TrainConfig(recipe="paper", learning_rate=1e-4).resolved().learning_rate == 1e-4
    assert set(RECIPES) == {"paper", "default"}
    with pytest.raises(ValueError, match="unknown recipe"):
        TrainConfig(recipe="sgd").resolved()
    with pytest.raises(ValueError, match="min_q"):
        TrainConfig(min_q=1.5).resolved()
    with pytest.raises(ValueError, match="augment"):
        TrainConfig(augment="flip").resolved()
    # "auto" names the concrete preset once resolved (saved with the run): cpu on this machine
    assert TrainConfig().resolved().preset == "cpu"


def test_pad_batch_weights():
    q = np.array([0.2, 0.5, 0.9], np.float32)
    patches, q_pad, weight = pad_batch(np.zeros((3, 3, 24, 24)), q, 5, min_q=0.3)
    assert patches.shape == (5, 3, 24, 24)
    np.testing.assert_array_equal(q_pad, q[[0, 1, 2, 0, 1]])
    np.testing.assert_array_equal(weight, [0, 1, 1, 0, 0])  # q ≤ min_q and padding: weight 0
    with pytest.raises(ValueError, match="expected 1"):
        pad_batch(np.zeros((6, 3, 24, 24)), np.ones(6), 5, min_q=0.3)
    with pytest.raises(ValueError, match="must be"):
        pad_batch(np.zeros((3, 24, 24)), np.ones(3), 5, min_q=0.3)


def test_tiny_model_overfits(reference_run):
    records = [json.loads(line) for line in (reference_run.out_dir / "metrics.jsonl").open()]
    train_losses = [r["loss"] for r in records if r["kind"] == "train"]
    val = [r for r in records if r["kind"] == "val"]
    assert [r["step"] for r in val] == [20, 40]
    first = train_losses[0]
    print(f"train loss {first:.4f} → {train_losses[-1]:.4f}, val mse → {val[-1]['val_mse']:.5f}")
    assert val[-1]["val_mse"] < first / 10  # eval mode on the training patches
    assert all(r["patches_per_s"] > 0 for r in records if r["kind"] == "train")
    train_keys = {"step", "loss", "lr", "grad_norm", "time"}
    assert all(set(r) >= train_keys for r in records if r["kind"] == "train")
    assert reference_run.step == STEPS and reference_run.best_step in (20, 40)
    # BatchNorm running statistics were trained along (eval-mode MSE above depends on them)
    _, fresh = init_train_state(MODEL, CONFIG.resolved())
    stem_before = nnx.to_pure_dict(fresh.batch_stats)["stem_bn"]["var"]
    stem_after = nnx.to_pure_dict(reference_run.state.batch_stats)["stem_bn"]["var"]
    assert not np.allclose(stem_before, stem_after)


def test_resume_after_interruption_equals_uninterrupted(reference_run, tmp_path):
    class Killed(Exception):
        pass

    def dies_at_step_25(start_step):
        for step, batch in enumerate(make_batches(start_step), start=start_step):
            if step == 25:
                raise Killed
            yield batch

    out_dir = tmp_path / "interrupted"
    with pytest.raises(Killed):
        train(MODEL, CONFIG, dies_at_step_25, val_batches, out_dir, progress=None)
    messages = []
    resumed = train(MODEL, CONFIG, make_batches, val_batches, out_dir, progress=messages.append)
    assert messages[0] == "resuming tiny from step 20"
    for got, want in zip(
        _params(resumed.state.params), _params(reference_run.state.params), strict=True
    ):
        np.testing.assert_array_equal(got, want)
    assert resumed.best_val_mse == reference_run.best_val_mse
    steps = [json.loads(line)["step"] for line in (out_dir / "metrics.jsonl").open()]
    reference = [
        json.loads(line)["step"] for line in (reference_run.out_dir / "metrics.jsonl").open()
    ]
    assert steps == reference  # records of the lost steps 21-25 dropped, then rewritten once


def test_resume_refuses_other_settings(reference_run, tmp_path):
    out_dir = tmp_path / "copy"
    shutil.copytree(reference_run.out_dir, out_dir)
    with pytest.raises(CheckpointError, match="other settings"):
        train(
            MODEL,
            CONFIG.__class__(**{**CONFIG.to_dict(), "seed": 1}),
            make_batches,
            None,
            out_dir,
            progress=None,
        )
    with pytest.raises(CheckpointError, match="another model config"):
        train(
            model_config("tiny", channels="xyz"), CONFIG, make_batches, None, out_dir, progress=None
        )
    with pytest.raises(CheckpointError, match="resume=True"):
        train(MODEL, CONFIG, make_batches, None, out_dir, resume=False, progress=None)


def test_plain_iterable_and_short_data(tmp_path):
    config = TrainConfig(**{**CONFIG.to_dict(), "steps": 3, "eval_every": 3, "checkpoint_every": 3})
    batches = list(itertools.islice(make_batches(0), 3))
    result = train(MODEL, config, batches, None, tmp_path / "plain", progress=None)
    assert result.step == 3 and result.best_val_mse is None
    with pytest.raises(ValueError, match="ran out at step 2 of 3"):
        train(MODEL, config, batches[:2], None, tmp_path / "short", progress=None)


def test_load_model_best_and_latest(reference_run):
    latest = load_model(reference_run.out_dir, which="latest")
    best = load_model(reference_run.out_dir / "checkpoints")
    assert latest.step == STEPS and best.step == reference_run.best_step
    assert best.meta["val_mse"] == pytest.approx(reference_run.best_val_mse)
    assert latest.model_config == MODEL and latest.train_config["learning_rate"] == 3e-3
    for got, want in zip(
        _params(nnx.state(latest.model, nnx.Param)),
        _params(reference_run.state.params),
        strict=True,
    ):
        np.testing.assert_array_equal(got, want)


def test_predict_is_differentiable(reference_run):
    predictor = load_model(reference_run.out_dir, which="latest")
    patches = PATCHES[:8]  # one batch shape throughout: one compilation
    q = predictor.predict(patches)
    assert q.shape == (8,) and q.dtype == np.float32
    np.testing.assert_allclose(predictor.predict_numpy(PATCHES, batch_size=8)[:8], q, rtol=1e-6)
    grad = jax.grad(lambda p: predictor.predict(p).sum())(patches)
    assert grad.shape == patches.shape and np.isfinite(grad).all() and np.abs(grad).max() > 0


_CHILD = """
import hashlib, json, sys
import jax, numpy as np
from flax import nnx
from vacgrasp_jax.learn.checkpoint import load_model
predictor = load_model(sys.argv[1], which="latest")
leaves = jax.tree.leaves(nnx.to_pure_dict(nnx.state(predictor.model)))
digest = hashlib.sha256(b"".join(np.asarray(x).tobytes() for x in leaves)).hexdigest()
patches = np.load(sys.argv[2])
print(json.dumps({"digest": digest, "q": np.asarray(predictor.predict(patches)).tolist()}))
"""


def test_restore_in_new_process_predicts_identically(reference_run, tmp_path):
    predictor = load_model(reference_run.out_dir, which="latest")
    leaves = jax.tree.leaves(nnx.to_pure_dict(nnx.state(predictor.model)))
    digest = hashlib.sha256(b"".join(np.asarray(x).tobytes() for x in leaves)).hexdigest()
    np.save(tmp_path / "patches.npy", PATCHES[:8])
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    result = subprocess.run(
        [sys.executable, "-c", _CHILD, str(reference_run.out_dir), str(tmp_path / "patches.npy")],
        capture_output=True,
        text=True,
        cwd=REPO,
        env=env,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    child = json.loads(result.stdout.strip().splitlines()[-1])
    assert child["digest"] == digest
    np.testing.assert_allclose(child["q"], predictor.predict(PATCHES[:8]), rtol=1e-6, atol=1e-7)


def _one_line_error(path, which="latest") -> str:
    with pytest.raises(CheckpointError) as info:
        load_model(path, which=which)
    message = str(info.value)
    assert "\n" not in message and len(message) < 400
    return message


def test_bad_checkpoints_give_clear_errors(reference_run, tmp_path):
    assert "no such checkpoint directory" in _one_line_error(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    assert "model_config.json: missing" in _one_line_error(tmp_path / "empty")

    for name, pattern in [("truncated", "*"), ("truncated_data", "ocdbt.process_0/d/*")]:
        run = tmp_path / name  # every file cut in half / only the array data files
        shutil.copytree(reference_run.out_dir, run)
        for file in (run / "checkpoints" / "latest" / str(STEPS) / "model").glob(pattern):
            if file.is_file() and file.stat().st_size > 0:
                file.write_bytes(file.read_bytes()[: file.stat().st_size // 2])
        message = _one_line_error(run)
        assert f"latest/{STEPS}" in message and "unreadable checkpoint" in message

    removed = tmp_path / "removed"
    shutil.copytree(reference_run.out_dir, removed)
    shutil.rmtree(removed / "checkpoints" / "latest" / str(STEPS) / "model")
    assert f"latest/{STEPS}" in _one_line_error(removed)

    bad_config = tmp_path / "bad_config"
    shutil.copytree(reference_run.out_dir, bad_config)
    (bad_config / "checkpoints" / "model_config.json").write_text('{"widths": [8, 16')
    assert "model_config.json: unreadable" in _one_line_error(bad_config)

    other_model = tmp_path / "other_model"
    shutil.copytree(reference_run.out_dir, other_model)
    config = json.loads((other_model / "checkpoints" / "model_config.json").read_text())
    config["widths"] = [8, 24]
    (other_model / "checkpoints" / "model_config.json").write_text(json.dumps(config))
    assert "has shape (16,) where the model has (24,)" in _one_line_error(other_model)

    with pytest.raises(ValueError, match="which"):
        load_model(reference_run.out_dir, which="first")


_TWO_DEVICES = """
import json, sys
import jax, numpy as np
from flax import nnx
sys.path.insert(0, sys.argv[2])
import test_train as t
from vacgrasp_jax.learn.train import TrainConfig, train
assert jax.local_device_count() == 2, jax.devices()
config = TrainConfig(**{**t.CONFIG.to_dict(), "steps": 1, "eval_every": 1, "checkpoint_every": 1})
result = train(t.MODEL, config, t.make_batches, t.val_batches, sys.argv[1], progress=None)
leaves = [np.asarray(x).ravel() for x in jax.tree.leaves(nnx.to_pure_dict(result.state.params))]
sharding = jax.tree.leaves(result.state.params)[0].sharding
print(json.dumps({"params": np.concatenate(leaves).tolist(), "val_mse": result.last_val["val_mse"],
                  "replicated": bool(sharding.is_fully_replicated), "n": len(sharding.device_set)}))
"""


@pytest.mark.slow
def test_data_parallel_two_devices_matches_one(tmp_path):
    """Batch rows sharded over 2 forced CPU devices give the 1-device result (to float rounding,
    as far as Adam lets it through: see below)."""
    env = {
        **os.environ,
        "JAX_PLATFORMS": "cpu",
        # The suite's emitter flag too (conftest): the two runs must compile alike, or rounding
        # differs and Adam's normalised steps amplify it where gradients are near zero.
        "XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2",
    }
    result = subprocess.run(
        [sys.executable, "-c", _TWO_DEVICES, str(tmp_path / "two"), str(REPO / "tests")],
        capture_output=True,
        text=True,
        cwd=REPO,
        env=env,
        timeout=600,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    two = json.loads(result.stdout.strip().splitlines()[-1])
    assert two["replicated"] and two["n"] == 2
    config = TrainConfig(**{**CONFIG.to_dict(), "steps": 1, "eval_every": 1, "checkpoint_every": 1})
    one = train(MODEL, config, make_batches, val_batches, tmp_path / "one", progress=None)
    leaves = [np.asarray(x).ravel() for x in jax.tree.leaves(nnx.to_pure_dict(one.state.params))]
    # Sharded, the batch's sums are taken in another order, so the gradients agree to rounding.
    # One step of Adam moves every parameter by ±lr (the sign of its gradient): a parameter whose
    # gradient is within rounding of zero may move the other way (2·lr apart); all others agree.
    diff = np.abs(np.asarray(two["params"]) - np.concatenate(leaves))
    lr = config.resolved().learning_rate
    flipped = diff > 1e-6
    assert np.mean(flipped) < 0.01, np.mean(flipped)
    assert np.all(np.abs(diff[flipped] - 2 * lr) < 0.01 * lr), diff[flipped]
    assert two["val_mse"] == pytest.approx(one.last_val["val_mse"], rel=1e-3)


def test_bundled_weights_load_and_predict_as_their_run(reference_run, tmp_path):
    """A run written as bundled weights (NumPy arrays, configs, meta) restores to the same model:
    the same q̂, bit for bit, on the check patches recorded in its meta.json."""
    from vacgrasp_jax.learn.checkpoint import _load_bundled, bundle_model, check_patches

    folder = bundle_model(reference_run.out_dir, "gacnn", dest=tmp_path / "gacnn", extra={"x": 1})
    run = load_model(reference_run.out_dir)
    bundled = _load_bundled("gacnn", folder)
    patches = check_patches()
    np.testing.assert_array_equal(bundled.predict_numpy(patches), run.predict_numpy(patches))
    assert bundled.meta["check_predictions"] == np.asarray(run.predict(patches)).tolist()
    assert bundled.model_config == run.model_config and bundled.meta["x"] == 1
    assert bundled.step == run.step
    # A folder in that format loads by its path too (weights kept beside the shipped ones).
    by_path = load_model(folder)
    np.testing.assert_array_equal(by_path.predict_numpy(patches), run.predict_numpy(patches))


def test_load_model_by_name_errors(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(CheckpointError, match="neither a bundled model"):
        load_model("resnet")
    monkeypatch.setattr("vacgrasp_jax.learn.checkpoint.WEIGHTS_DIR", tmp_path / "none")
    with pytest.raises(CheckpointError, match="not shipped"):
        load_model("cnn")


@pytest.mark.parametrize("name", ["gacnn", "cnn"])
def test_shipped_weights_load_by_name_and_reproduce_their_run(name):
    """The weights in the package: the CPU preset's networks, trained on the YCB bench dataset,
    reproduce their run's q̂ on the check patches (recorded when they were bundled)."""
    from vacgrasp_jax.learn.checkpoint import bundled_models, check_patches

    meta = bundled_models()[name]
    predictor = load_model(name)
    assert predictor.model_config.name == ("cpu" if name == "gacnn" else "cpu-cnn")
    assert predictor.model_config.cbam == (name == "gacnn")
    np.testing.assert_allclose(
        predictor.predict_numpy(check_patches()), meta["check_predictions"], rtol=0, atol=1e-5
    )
    assert len(meta["dataset"]["manifest_sha256"]) == 64 and meta["held_out"]["r2"] > 0.5


def test_a_fine_tune_starts_from_the_given_model(reference_run, tmp_path):
    import dataclasses

    from vacgrasp_jax.learn.train import _from_model

    _, fresh = init_train_state(MODEL, CONFIG)
    started = _from_model(fresh, str(reference_run.out_dir), MODEL)
    best = load_model(reference_run.out_dir)
    _, params, stats = nnx.split(best.model, nnx.Param, nnx.BatchStat)
    for a, b in zip(_params(started.params), _params(params), strict=True):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(_params(started.batch_stats), _params(stats), strict=True):
        np.testing.assert_array_equal(a, b)
    assert int(started.step) == 0  # the optimizer starts afresh
    with pytest.raises(CheckpointError, match="train.init"):
        _from_model(fresh, str(reference_run.out_dir), model_config("tiny"))
    # Through train(): one step of a fine-tune moves the given model's parameters, not fresh ones.
    config = dataclasses.replace(CONFIG, steps=1, init=str(reference_run.out_dir))
    tuned = train(MODEL, config, make_batches, None, tmp_path / "tuned", progress=None)
    moved = [np.max(np.abs(a - b)) for a, b in zip(_params(tuned.state.params), _params(params))]
    from_fresh = [
        np.max(np.abs(a - b)) for a, b in zip(_params(tuned.state.params), _params(fresh.params))
    ]
    assert max(moved) < max(from_fresh)


def test_a_keep_mask_overrides_the_quality_cut():
    patches, q = PATCHES[:4], np.array([0.0, 0.2, 0.5, 0.9], np.float32)
    _, _, weight = pad_batch(patches, q, 6, 0.3)
    assert weight.tolist() == [0, 0, 1, 1, 0, 0]
    _, _, weight = pad_batch(patches, q, 6, 0.3, np.array([True, True, False, True]))
    assert weight.tolist() == [1, 1, 0, 1, 0, 0]

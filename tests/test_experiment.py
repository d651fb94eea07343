"""Training experiments: synthesise-and-train in one process, deterministic data streams."""

from __future__ import annotations

import numpy as np
import pytest

from vacgrasp_jax.data.config import ConfigError, config_from_dict
from vacgrasp_jax.learn.checkpoint import load_model
from vacgrasp_jax.learn.experiment import TrainExperiment, _SynthesisStream, run_experiment

EXPERIMENT = {
    "seed": 5,
    "networks": ["gacnn"],
    "objects": {"names": ["cube", "can", "sphere"]},  # one mesh size bucket: one compile
    "split": {"test_objects": ["sphere"]},
    "data": {"source": "synthesize", "val_units": 1},
    "train": {"preset": "tiny", "batch_size": 8, "steps": 3, "eval_every": 3, "checkpoint_every": 3, "log_every": 1},
}  # fmt: skip


@pytest.fixture(scope="module")
def experiment() -> TrainExperiment:
    return config_from_dict(EXPERIMENT, schema=TrainExperiment)


@pytest.mark.slow  # ~23 s; the one-process run below covers the stream by default
def test_stream_is_a_function_of_the_step(experiment):
    stream = _SynthesisStream(experiment)
    assert [stream.names[i] for i in stream.train_ids] == ["can", "cube"]
    assert [stream.names[i] for i in stream.test_ids] == ["sphere"]
    batches = stream.make_batches(0)
    first = [next(batches) for _ in range(3)]
    batches.close()
    resumed = stream.make_batches(2)
    third = next(resumed)
    resumed.close()
    assert np.array_equal(third[0], first[2][0]) and np.array_equal(third[1], first[2][1])
    assert first[0][0].shape == (8, 3, 24, 24) and not np.array_equal(first[0][1], first[1][1])
    # Training batches never reuse the seed of a dataset unit (chunk ids are offset).
    assert stream.unit(0, stream.train_ids, "train").chunk >= 1 << 31


@pytest.mark.slow  # ~20 s; synthesis (test_synthesis) and training (test_train, test_evaluate) run by default
def test_synthesise_and_train_in_one_process(experiment, tmp_path):
    results = run_experiment(experiment, tmp_path / "run", progress=None)
    assert results["gacnn"].step == 3 and results["gacnn"].last_val is not None
    assert (tmp_path / "run" / "experiment.json").is_file()
    predictor = load_model(tmp_path / "run" / "gacnn", which="latest")
    q = predictor.predict(np.zeros((4, 3, 24, 24), np.float32))
    assert q.shape == (4,) and np.all((np.asarray(q) > 0) & (np.asarray(q) < 1))


def test_turned_patches_need_roll_invariant_labels():
    literal = config_from_dict(
        {**EXPERIMENT, "gripper": {"wrench_frame": "pad"}}, schema=TrainExperiment
    )
    with pytest.raises(ValueError, match="wrench_frame = 'contact'"):
        _SynthesisStream(literal)
    plain = {**EXPERIMENT, "gripper": {"wrench_frame": "pad"}}
    plain["train"] = {**EXPERIMENT["train"], "augment": "none"}
    assert _SynthesisStream(config_from_dict(plain, schema=TrainExperiment)).names


def test_unknown_network_is_a_config_error():
    with pytest.raises(ConfigError, match="networks"):
        config_from_dict({**EXPERIMENT, "networks": ["resnet"]}, schema=TrainExperiment)


def test_cli_models_prints_counts(capsys):
    from vacgrasp_jax.cli import main

    assert main(["models", "compact"]) == 0
    out = capsys.readouterr().out
    assert "3,226,188" in out and "CNN" in out and "layers 125" in out
    assert main(["models", "huge"]) == 2
    assert "unknown model preset 'huge'" in capsys.readouterr().err


def test_cli_evaluate_rejects_bad_runs(capsys, tmp_path):
    from vacgrasp_jax.cli import main

    assert (
        main(
            ["evaluate", "--run", "nofolder", "--data", str(tmp_path), "--out", str(tmp_path / "r")]
        )
        == 2
    )
    assert "expected NAME=RUN_FOLDER" in capsys.readouterr().err
    code = main(["evaluate", "--run", f"a={tmp_path / 'missing'}", "--data", str(tmp_path), "--out", str(tmp_path / "r")])  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("vacgrasp: error:"), err


def _write(path, q_values, splits=("train",), seed=0):
    from vacgrasp_jax.data.dataset import DatasetWriter, empty_records

    rng = np.random.default_rng(seed)
    with DatasetWriter(path, {"name": str(path.name)}) as writer:
        for unit, split in enumerate(splits):
            records = empty_records(len(q_values))
            records["q"] = np.asarray(q_values, np.float32)
            records["patch"] = rng.standard_normal(records["patch"].shape).astype(np.float32)
            records["index"] = np.arange(len(q_values), dtype=np.int32)
            writer.write_unit(unit, split, records)
        writer.finish()


def test_mixed_batches_share_rows_and_keep_each_folders_cut(tmp_path):
    from vacgrasp_jax.learn.experiment import _stream

    _write(tmp_path / "single", np.linspace(0.0, 1.0, 40), ("train", "train", "test"))
    _write(tmp_path / "clutter", [0.0, 0.0, 0.1, 0.6] * 10, seed=1)
    data = {
        "source": str(tmp_path / "single"),
        "mix": [str(tmp_path / "clutter")],
        "mix_fractions": [0.25],
        "mix_min_q": [-1.0],
    }
    experiment = config_from_dict(
        {**EXPERIMENT, "data": data, "train": {**EXPERIMENT["train"], "batch_size": 16}},
        schema=TrainExperiment,
    )
    stream = _stream(experiment)
    batches = stream.make_batches(0)
    first = [next(batches) for _ in range(4)]
    patches, q, keep = first[0]
    assert patches.shape == (16, 3, 24, 24) and q.shape == keep.shape == (16,)
    # 12 rows of the single-object data, all with q > 0.3 (its reader's cut), then 4 of clutter,
    # zeros included, all trained on.
    assert np.all(q[:12] > 0.3) and np.all(keep)
    clutter_q = np.concatenate([b[1][12:] for b in first])
    assert (clutter_q == 0).any()
    # A resumed stream gives the batches of the uninterrupted one.
    again = next(stream.make_batches(3))
    for a, b in zip(again, first[3]):
        np.testing.assert_array_equal(a, b)
    assert len(stream.validation()) == 1  # validation stays on the source's test split


def test_mix_config_errors():
    base = {**EXPERIMENT, "data": {"source": "data/x"}}
    for data, key in (
        ({"mix": ["a"]}, "mix_fractions"),
        ({"mix": ["a"], "mix_fractions": [1.0]}, "mix_fractions"),
        ({"mix": ["a"], "mix_fractions": [0.5], "mix_min_q": [0.1, 0.2]}, "mix_min_q"),
        ({"source": "synthesize", "mix": ["a"], "mix_fractions": [0.5]}, "mix"),
    ):
        with pytest.raises(ConfigError, match=key):
            config_from_dict({**base, "data": {**base["data"], **data}}, schema=TrainExperiment)

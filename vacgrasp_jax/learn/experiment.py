"""Training experiments: a TOML config, the data sources, and GA-CNN + CNN trained in one process.

A training experiment extends a synthesis experiment (`config.SynthesisConfig`: objects, scene,
grasps, camera, split, gripper) with `[data]`, `[train]` (`train.TrainConfig`) and `networks`::

  networks = ["gacnn", "cnn"]        # trained one after the other, on the same batches
  [data]
  source = "synthesize"              # or a dataset folder written by `vacgrasp synthesize`
  [train]
  preset = "compact"
  steps = 2000

Data sources, both deterministic functions of the step, so that a resumed run sees the batches an
uninterrupted one would (`train.train` asks for the batches from its resume step on):

* a dataset folder: its "train" split, shuffled per epoch with the experiment seed
  (`Dataset.iter_batches`; step s is batch s mod n of epoch s div n), validated on its "test"
  split (object-wise held out);
* "synthesize": no files in between — batch s is one work unit of `train.batch_size` grasps of
  training object s mod n, chunk s div n, with its own seed, synthesised by the very kernels of
  `vacgrasp synthesize` in this process (a background thread makes the next batches while the
  network trains); validation is `data.val_units` units of the test objects, made once.
"""

from __future__ import annotations

import dataclasses
import queue
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Literal

import numpy as np

from vacgrasp_jax.data.config import (
    ConfigError,
    SynthesisConfig,
    _require,
    config_to_dict,
    load_config,
)
from vacgrasp_jax.data.dataset import open_dataset
from vacgrasp_jax.data.synthesis import Synthesizer, Unit, load_objects, split_objects, unit_seed
from vacgrasp_jax.learn.train import TrainConfig, TrainResult, train

__all__ = ["DataConfig", "TrainExperiment", "load_experiment", "run_experiment"]

# Training streams use chunk ids from here on, so they never repeat a dataset unit's seed.
_STREAM_CHUNK = 1 << 31
_NETWORKS = ("gacnn", "cnn")


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """[data]: where training batches come from.

    Attributes:
      source: "synthesize" (straight from the synthesis kernels, no files) or a dataset folder.
      val_units: units of the test objects synthesised once for validation ("synthesize").
      val_grasps: validate on at most this many kept test grasps, a fixed seeded sample across
        the test objects (dataset folders; 0: the whole test split).
      prefetch: batches synthesised ahead of the training step ("synthesize").
      mix: more dataset folders whose train splits share every batch with `source` (e.g. the
        clutter data of `grasping.clutter_data`, single-object data at other noise levels).
      mix_fractions: each `mix` folder's share of a batch (rounded to rows; `source` has the
        rest, at least one row).
      mix_min_q: each `mix` folder's training cut, q > min_q (empty: `train.min_q` for all;
        -1 trains on every record, the zeros included). Validation stays on `source`'s test split.
    """

    source: str = "synthesize"
    val_units: int = 4
    val_grasps: int = 0
    prefetch: int = 2
    mix: tuple[str, ...] = ()
    mix_fractions: tuple[float, ...] = ()
    mix_min_q: tuple[float, ...] = ()

    def __post_init__(self):
        _require(bool(self.source.strip()), "source", "must not be empty")
        _require(self.val_units >= 1, "val_units", f"must be >= 1, got {self.val_units}")
        _require(self.val_grasps >= 0, "val_grasps", f"must be >= 0, got {self.val_grasps}")
        _require(self.prefetch >= 1, "prefetch", f"must be >= 1, got {self.prefetch}")
        _require(
            len(self.mix_fractions) == len(self.mix),
            "mix_fractions",
            f"one per mix folder ({len(self.mix)}), got {len(self.mix_fractions)}",
        )
        _require(
            all(f > 0 for f in self.mix_fractions) and sum(self.mix_fractions) < 1,
            "mix_fractions",
            f"each > 0, summing to < 1, got {list(self.mix_fractions)}",
        )
        _require(
            len(self.mix_min_q) in (0, len(self.mix)),
            "mix_min_q",
            f"empty or one per mix folder ({len(self.mix)}), got {len(self.mix_min_q)}",
        )
        _require(
            all(-1 <= m < 1 for m in self.mix_min_q),
            "mix_min_q",
            f"each in [-1, 1), got {list(self.mix_min_q)}",
        )
        _require(not (self.mix and self.synthesize), "mix", "needs source to be a dataset folder")

    @property
    def synthesize(self) -> bool:
        return self.source == "synthesize"


@dataclasses.dataclass(frozen=True)
class TrainExperiment(SynthesisConfig):
    """A training experiment: a synthesis experiment plus `[data]`, `[train]` and `networks`."""

    networks: tuple[Literal["gacnn", "cnn"], ...] = _NETWORKS
    data: DataConfig = dataclasses.field(default_factory=DataConfig)
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)

    def __post_init__(self):
        super().__post_init__()
        _require(len(self.networks) >= 1, "networks", "name at least one of gacnn, cnn")
        _require(len(set(self.networks)) == len(self.networks), "networks", "listed twice")


def load_experiment(path: str | Path, overrides=()) -> TrainExperiment:
    """Read a training experiment TOML (or its resolved JSON) with `--set` overrides."""
    return load_config(path, overrides, schema=TrainExperiment)


def _as_batch(records: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(records["patch"], np.float32), np.asarray(records["q"], np.float32)


class _SynthesisStream:
    """Batches straight from the synthesis kernels: batch s is a pure function of s."""

    def __init__(self, experiment: TrainExperiment):
        batch = experiment.train.resolved().batch_size
        grasps = dataclasses.replace(experiment.grasps, unit_size=batch)
        self.config = dataclasses.replace(experiment, grasps=grasps)
        meshes, _ = load_objects(self.config)
        self.names = list(meshes)
        self.synth = Synthesizer(self.config, meshes)
        _check_augment(experiment, experiment.gripper.wrench_frame)
        split = split_objects(self.names, self.config)
        self.train_ids = [i for i, n in enumerate(self.names) if split[n] == "train"]
        self.test_ids = [i for i, n in enumerate(self.names) if split[n] == "test"]
        self.batch = batch

    def unit(self, step: int, object_ids: list[int], split: str) -> Unit:
        object_id = object_ids[step % len(object_ids)]
        chunk = _STREAM_CHUNK + step // len(object_ids)
        seed = unit_seed(self.config.seed, object_id, chunk)
        return Unit(step, object_id, chunk, split, self.batch, seed)

    def make_batches(self, start_step: int) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """Batches from `start_step` on; a worker thread synthesises `prefetch` ahead."""
        ahead: queue.Queue = queue.Queue(maxsize=self.config.data.prefetch)
        stop = threading.Event()

        def work():
            step = start_step
            try:
                while not stop.is_set():
                    [(records, _)] = self.synth.run([self.unit(step, self.train_ids, "train")])
                    while not stop.is_set():
                        try:
                            ahead.put(_as_batch(records), timeout=0.1)
                            break
                        except queue.Full:
                            continue
                    step += 1
            except BaseException as error:  # handed to the consumer
                ahead.put(error)

        thread = threading.Thread(target=work, daemon=True)
        thread.start()
        try:
            while True:
                item = ahead.get()
                if isinstance(item, BaseException):
                    raise item
                yield item
        finally:
            stop.set()

    def validation(self) -> list[tuple[np.ndarray, np.ndarray]]:
        ids = self.test_ids or self.train_ids
        units = [
            self.unit(-(i + 1) % (1 << 30), ids, "test") for i in range(self.config.data.val_units)
        ]
        return [_as_batch(records) for unit in units for records, _ in self.synth.run([unit])]


def _check_augment(experiment: TrainExperiment, wrench_frame: str) -> None:
    """Turned patches keep their labels only under the roll-invariant quality."""
    if experiment.train.augment == "rot90" and wrench_frame != "contact":
        raise ValueError(
            f"train.augment = 'rot90' needs labels of gripper.wrench_frame = 'contact' (q does not "
            f"depend on the roll); the data has wrench_frame = {wrench_frame!r}: set "
            "train.augment = 'none'"
        )


class _DatasetStream:
    """Batches of a dataset folder's train split; validation on its test split."""

    def __init__(
        self,
        experiment: TrainExperiment,
        path: str | None = None,
        batch: int | None = None,
        min_q: float | None = None,
    ):
        self.path = Path(experiment.data.source if path is None else path)
        self.train = open_dataset(self.path, split="train")
        self.batch = experiment.train.resolved().batch_size if batch is None else batch
        self.min_q = experiment.train.min_q if min_q is None else min_q
        self.seed = experiment.seed
        self.val_grasps = experiment.data.val_grasps
        frame = (self.train.config or {}).get("gripper", {}).get("wrench_frame", "contact")
        _check_augment(experiment, frame)
        self.per_epoch = self.train.n_batches(self.batch, min_q=self.min_q, drop_last=True)
        if self.per_epoch == 0:
            raise ValueError(
                f"{self.path}: fewer kept training grasps than one batch of {self.batch}"
            )

    def make_batches(self, start_step: int) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        epoch, first = divmod(start_step, self.per_epoch)
        while True:
            for records in self.train.iter_batches(
                self.batch, shuffle_seed=self.seed, epoch=epoch, start_batch=first,
                min_q=self.min_q, drop_last=True,
            ):  # fmt: skip
                yield _as_batch(records)
            epoch, first = epoch + 1, 0

    def validation(self) -> list[tuple[np.ndarray, np.ndarray]]:
        try:
            test = open_dataset(self.path, split="test")
        except ValueError:
            return []
        if not self.val_grasps:
            return [_as_batch(r) for r in test.iter_batches(1024, min_q=self.min_q)]
        batches, left = [], self.val_grasps
        for records in test.iter_batches(1024, shuffle_seed=self.seed, min_q=self.min_q):
            patches, q = _as_batch(records)
            batches.append((patches[:left], q[:left]))
            left -= len(batches[-1][1])
            if left <= 0:
                break
        return batches


class _MixedStream:
    """Every batch shares its rows between `source` and the `mix` folders (`DataConfig.mix`), each
    folder's rows cut by its own q cut: (patches, q, keep) batches."""

    def __init__(self, experiment: TrainExperiment):
        data = experiment.data
        batch = experiment.train.resolved().batch_size
        sizes = [round(f * batch) for f in data.mix_fractions]
        if sum(sizes) >= batch or min(sizes) < 1:
            raise ConfigError(
                f"data.mix_fractions {list(data.mix_fractions)} of a batch of {batch}: "
                f"every folder needs a row and source at least one (got {sizes})"
            )
        cuts = data.mix_min_q or (experiment.train.min_q,) * len(data.mix)
        self.primary = _DatasetStream(experiment, batch=batch - sum(sizes))
        self.streams = [self.primary] + [
            _DatasetStream(experiment, path, size, cut)
            for path, size, cut in zip(data.mix, sizes, cuts)
        ]

    def make_batches(self, start_step: int) -> Iterator[tuple[np.ndarray, ...]]:
        # Each folder's reader already kept only its rows above its own cut, so every row trains
        # (the mask stands in for the trainer's one cut, which would drop a folder's zeros).
        for parts in zip(*(s.make_batches(start_step) for s in self.streams)):
            patches = np.concatenate([p for p, _ in parts])
            q = np.concatenate([q for _, q in parts])
            yield patches, q, np.ones(len(q), bool)

    def validation(self) -> list[tuple[np.ndarray, np.ndarray]]:
        return self.primary.validation()


def _stream(experiment: TrainExperiment):
    if experiment.data.synthesize:
        return _SynthesisStream(experiment)
    return _MixedStream(experiment) if experiment.data.mix else _DatasetStream(experiment)


def _init_for(init: str, network: str) -> str:
    """`train.init` for one network: "bundled" is that network's bundled weights; a folder
    holding a run of several networks gives its `<network>/` run."""
    if init == "bundled":
        return network
    if init and (Path(init) / network).is_dir():
        return str(Path(init) / network)
    return init


def run_experiment(
    experiment: TrainExperiment,
    out_dir: str | Path,
    *,
    resume: bool = True,
    progress: Callable[[str], None] | None = None,
) -> dict[str, TrainResult]:
    """Train every network of the experiment into `out_dir/<network>` on the same batches.

    Returns the `TrainResult` per network. The resolved experiment is saved as
    `out_dir/experiment.json`.
    """
    from vacgrasp_jax.files import atomic_write_bytes, canonical_json
    from vacgrasp_jax.learn.models import model_config

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out_dir / "experiment.json", canonical_json(config_to_dict(experiment)))
    stream = _stream(experiment)
    validation = stream.validation()
    results = {}
    for network in experiment.networks:
        model_cfg = model_config(experiment.train.preset, cnn=network == "cnn")
        kwargs = {} if progress is None else {"progress": progress}
        init = _init_for(experiment.train.init, network)
        results[network] = train(
            model_cfg,
            dataclasses.replace(experiment.train, init=init),
            stream.make_batches,
            (lambda: validation) if validation else None,
            out_dir / network,
            resume=resume,
            **kwargs,
        )
    return results

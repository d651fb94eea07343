"""Orbax checkpoints of GA-CNN training runs, and loading a trained model for prediction.

Layout of a run directory (`train.train(..., out_dir)`):

  out_dir/metrics.jsonl
  out_dir/checkpoints/model_config.json, train_config.json   the resolved configs, beside the data
  out_dir/checkpoints/latest/<step>/{model,opt,meta}          periodic, the last `keep` kept
  out_dir/checkpoints/best/<step>/{model,meta}                lowest validation MSE so far

`model` holds the parameters and BatchNorm statistics, `opt` the optimizer state, the step and the
dropout key (everything a resumed run needs to continue bit-identically), `meta` a JSON record (step,
validation metrics, configs). Orbax writes each step to a temporary folder and renames it when
complete, so a run killed mid-save leaves the previous checkpoint as the latest.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import logging
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from flax import nnx

from vacgrasp_jax.errors import VacgraspError
from vacgrasp_jax.files import write_json
from vacgrasp_jax.learn.models import ModelConfig, abstract_model
from vacgrasp_jax.world.patches import rotate_patches

CHECKPOINTS = "checkpoints"
MODEL_CONFIG_FILE = "model_config.json"
TRAIN_CONFIG_FILE = "train_config.json"


class CheckpointError(VacgraspError, ValueError):
    """A checkpoint is missing, incomplete, corrupted, or does not fit the model being restored."""


def _one_line(error: BaseException) -> str:
    text = str(error).strip().splitlines()
    first = text[0] if text else ""
    return f"{type(error).__name__}: {first[:200]}" if first else type(error).__name__


def checkpoint_root(path: str | Path) -> Path:
    """`path/checkpoints` when `path` is a run directory, else `path` itself."""
    path = Path(path)
    return path / CHECKPOINTS if (path / CHECKPOINTS).is_dir() else path


def _read_json(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise CheckpointError(f"{path}: missing (not a checkpoint directory?)") from None
    except (OSError, ValueError) as error:
        raise CheckpointError(f"{path}: unreadable ({_one_line(error)})") from None
    if not isinstance(data, dict):
        raise CheckpointError(f"{path}: expected a JSON object")
    return data


def read_configs(root: str | Path) -> tuple[ModelConfig, dict[str, Any]]:
    """The model config and the (resolved) train config as a dict, saved beside the checkpoints."""
    root = checkpoint_root(root)
    if not root.is_dir():
        raise CheckpointError(f"{root}: no such checkpoint directory")
    try:
        model_cfg = ModelConfig.from_dict(_read_json(root / MODEL_CONFIG_FILE))
    except (TypeError, ValueError) as error:
        if isinstance(error, CheckpointError):
            raise
        raise CheckpointError(
            f"{root / MODEL_CONFIG_FILE}: invalid model config ({_one_line(error)})"
        ) from None
    return model_cfg, _read_json(root / TRAIN_CONFIG_FILE)


def _with_sharding(tree: Any, sharding: Callable[[Any], jax.sharding.Sharding] | None) -> Any:
    """Abstract leaves (`ShapeDtypeStruct`) for a restore target, with the given placement."""
    device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])

    def leaf(x):
        return jax.ShapeDtypeStruct(
            x.shape, x.dtype, sharding=sharding(x) if sharding is not None else device
        )

    return jax.tree.map(leaf, tree)


def _item_handlers() -> dict[str, ocp.CheckpointHandler]:
    """Named handlers, so a manager can read an item's metadata (shapes) before restoring it."""
    return {
        "model": ocp.StandardCheckpointHandler(),
        "opt": ocp.StandardCheckpointHandler(),
        "meta": ocp.JsonCheckpointHandler(),
    }


def _leaf_name(path) -> str:
    """'params.stages.0.0.conv1.kernel.value': the key path as Orbax names the stored array."""
    parts = []
    for key in path:
        for attr in ("key", "name", "idx"):
            if hasattr(key, attr):
                parts.append(str(getattr(key, attr)))
                break
    return ".".join(parts)


def _check_stored_shapes(manager, step: int, name: str, target: Any, where: Path) -> None:
    """Compare stored array shapes with the target's before reading any data.

    Orbax would fail too, but from inside asyncio tasks that print tracebacks of their own.
    """
    try:
        stored = manager.item_metadata(step)[name]
        stored = {leaf.name: leaf for leaf in jax.tree.leaves(stored)}
    except Exception as error:  # noqa: BLE001
        raise CheckpointError(
            f"{where}: unreadable checkpoint metadata ({_one_line(error)})"
        ) from None
    if not stored:
        raise CheckpointError(f"{where}: checkpoint has no {name!r} item")
    for path, want in jax.tree_util.tree_flatten_with_path(target)[0]:
        key = _leaf_name(path)
        got = stored.get(key)
        if got is None:
            raise CheckpointError(f"{where}: no array {key} (checkpoint of another model?)")
        if tuple(got.shape) != tuple(want.shape):
            raise CheckpointError(
                f"{where}: array {key} has shape {tuple(got.shape)} where the model has {tuple(want.shape)}"
            )


class _DropReadOnlyNotice(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return "Given directory is read only" not in record.getMessage()


@contextlib.contextmanager
def _quiet_read_only():
    """Orbax logs a warning for every manager opened read-only, as `load_model` does on purpose."""
    log = logging.getLogger("absl")
    notice = _DropReadOnlyNotice()
    log.addFilter(notice)
    try:
        yield
    finally:
        log.removeFilter(notice)


class RunCheckpoints:
    """The two Orbax `CheckpointManager`s of a run (`latest/`, `best/`) and its config files."""

    def __init__(self, root: str | Path, *, keep: int = 3, read_only: bool = False):
        self.root = Path(root)
        if read_only and not self.root.is_dir():
            raise CheckpointError(f"{self.root}: no such checkpoint directory")
        if read_only:  # the values Orbax would force (with a warning each) in read-only mode
            options = [dict(read_only=True, create=False, save_interval_steps=0)] * 2
        else:
            options = [dict(max_to_keep=keep), dict(max_to_keep=1)]
        try:
            with _quiet_read_only():
                self.latest, self.best = (
                    ocp.CheckpointManager(
                        self.root / name,
                        options=ocp.CheckpointManagerOptions(**option),
                        item_handlers=_item_handlers(),
                    )
                    for name, option in zip(("latest", "best"), options)
                )
        except Exception as error:  # noqa: BLE001 (Orbax raises many kinds)
            raise CheckpointError(f"{self.root}: cannot open ({_one_line(error)})") from None

    def write_configs(self, model_cfg: ModelConfig, train_cfg: dict[str, Any]) -> None:
        self.root.mkdir(parents=True, exist_ok=True)
        write_json(self.root / MODEL_CONFIG_FILE, model_cfg.to_dict(), sort_keys=True)
        write_json(self.root / TRAIN_CONFIG_FILE, train_cfg, sort_keys=True)

    def save(
        self,
        which: str,
        step: int,
        model_state: dict[str, Any],
        meta: dict[str, Any],
        train_state: dict[str, Any] | None = None,
    ) -> None:
        """Start an asynchronous save of `model_state` (and `train_state`) at `step`."""
        manager = self.latest if which == "latest" else self.best
        if step in manager.all_steps():
            return  # a resumed run replaying a step it had saved: the same state
        items = {"model": ocp.args.StandardSave(model_state), "meta": ocp.args.JsonSave(meta)}
        if train_state is not None:
            items["opt"] = ocp.args.StandardSave(train_state)
        manager.save(step, args=ocp.args.Composite(**items), force=True)

    def latest_step(self, which: str = "latest") -> int | None:
        manager = self.latest if which == "latest" else self.best
        manager.reload()
        return manager.latest_step()

    def restore(
        self,
        which: str,
        step: int,
        model_target: Any,
        train_target: Any | None = None,
        sharding: Callable[[Any], jax.sharding.Sharding] | None = None,
    ) -> dict[str, Any]:
        """Restore `model` (and `opt`) of a step into the abstract targets; `meta` always."""
        manager = self.latest if which == "latest" else self.best
        items = {
            "model": ocp.args.StandardRestore(_with_sharding(model_target, sharding)),
            "meta": ocp.args.JsonRestore(),
        }
        if train_target is not None:
            items["opt"] = ocp.args.StandardRestore(_with_sharding(train_target, sharding))
        where = self.root / which / str(step)
        _check_stored_shapes(manager, step, "model", model_target, where / "model")
        if train_target is not None:
            _check_stored_shapes(manager, step, "opt", train_target, where / "opt")
        try:
            restored = manager.restore(step, args=ocp.args.Composite(**items))
        except Exception as error:  # noqa: BLE001 (Orbax, tensorstore and OS errors alike)
            raise CheckpointError(f"{where}: unreadable checkpoint ({_one_line(error)})") from None
        for name in items:
            if restored.get(name) is None:
                raise CheckpointError(f"{where}: checkpoint has no {name!r} item")
        for name, target in (("model", model_target), ("opt", train_target)):
            if target is not None:
                _check_like(restored[name], target, where / name)
        return restored

    def read_meta(self, which: str, step: int) -> dict[str, Any]:
        """The JSON record of a checkpoint."""
        manager = self.latest if which == "latest" else self.best
        try:
            meta = manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))[
                "meta"
            ]
        except Exception as error:  # noqa: BLE001
            raise CheckpointError(
                f"{self.root / which / str(step)}: unreadable meta ({_one_line(error)})"
            ) from None
        return dict(meta or {})

    def wait(self) -> None:
        self.latest.wait_until_finished()
        self.best.wait_until_finished()

    def close(self) -> None:
        self.latest.close()
        self.best.close()


def _check_like(restored: Any, target: Any, where: Path) -> None:
    """Same tree, shapes and dtypes as the target, finite values: else a `CheckpointError`."""
    if jax.tree.structure(restored) != jax.tree.structure(target):
        raise CheckpointError(f"{where}: checkpoint does not match the model's structure")
    for got, want in zip(jax.tree.leaves(restored), jax.tree.leaves(target)):
        if got.shape != want.shape or got.dtype != want.dtype:
            raise CheckpointError(
                f"{where}: array {got.shape} {got.dtype} where the model has {want.shape} {want.dtype}"
            )
        if jnp.issubdtype(got.dtype, jnp.floating) and not np.isfinite(np.asarray(got)).all():
            raise CheckpointError(f"{where}: checkpoint holds non-finite values")


@functools.lru_cache(maxsize=16)
def _eval_forward(graphdef: nnx.GraphDef) -> Callable:
    """Jitted eval-mode forward, shared by all predictors of one architecture (one compile each)."""

    def forward(params, batch_stats, patches):
        return nnx.merge(graphdef, params, batch_stats)(patches, train=False)

    return jax.jit(forward)


@functools.lru_cache(maxsize=16)
def _pure_apply(forward: Callable) -> Callable:
    """`apply(variables, patches)` of one architecture's forward: one object, so one compile of
    the programs that take it as a static argument."""

    def apply(variables, patches):
        # float64 patches stay float64 (a float64 model's gradient checks); others become float32.
        patches = jnp.asarray(patches)
        if patches.dtype != jnp.float64:
            patches = patches.astype(jnp.float32)
        return forward(variables[0], variables[1], patches)

    return apply


@dataclasses.dataclass
class Predictor:
    """A trained model restored for prediction (eval mode: running BN statistics, no dropout).

    Attributes:
      model_config: the architecture.
      train_config: the resolved training config of the run (a dict, as saved).
      step: the training step of the restored checkpoint.
      meta: the checkpoint's JSON record (validation metrics, …).
      model: the `GACNN` module, for `class_activation_map` and feature inspection.
    """

    model_config: ModelConfig
    train_config: dict[str, Any]
    step: int
    meta: dict[str, Any]
    model: nnx.Module

    def __post_init__(self):
        graphdef, self._params, self._batch_stats = nnx.split(self.model, nnx.Param, nnx.BatchStat)
        self._forward = _eval_forward(graphdef)

    def predict(self, patches: jax.Array) -> jax.Array:
        """Predicted quality q̂: (B,) float32 for patches (B, 3, 24, 24) (or () for (3, 24, 24)).

        Jit-compiled once per batch shape and differentiable w.r.t. `patches`
        (`jax.grad(lambda p: predictor.predict(p).sum())(patches)`).
        """
        patches = jnp.asarray(patches, jnp.float32)
        if patches.ndim == 3:
            return self._forward(self._params, self._batch_stats, patches[None])[0]
        return self._forward(self._params, self._batch_stats, patches)

    __call__ = predict

    def functional(self) -> tuple[Callable[[Any, jax.Array], jax.Array], Any]:
        """`(apply, variables)`: `apply(variables, patches)` is `predict` as a pure function of
        the weights, to call inside other jitted programs with the weights as an argument
        (not baked in as constants), e.g. refinement by gradient through the network."""

        return _pure_apply(self._forward), (self._params, self._batch_stats)

    def predict_numpy(self, patches: np.ndarray, batch_size: int = 1024) -> np.ndarray:
        """q̂ for any number of patches in batches of one size (`predict_batched`)."""
        return predict_batched(self.predict, patches, batch_size)


def predict_batched(predict: Callable, patches, batch_size: int) -> np.ndarray:
    """q̂ (N,) float32 of N patches (N, 3, 24, 24) through `predict`, `batch_size` at a time, the
    last batch padded with zero patches: every call is of one shape, so one compiled program
    serves any N (a patch's q̂ does not depend on the others in its batch, eval mode)."""
    patches = np.asarray(patches, np.float32)
    n = len(patches)
    out = np.empty(n, np.float32)
    for start in range(0, n, batch_size):
        chunk = patches[start : start + batch_size]
        size = len(chunk)
        if size < batch_size:
            chunk = np.concatenate(
                [chunk, np.zeros((batch_size - size, *chunk.shape[1:]), np.float32)]
            )
        out[start : start + size] = np.reshape(np.asarray(predict(chunk)), -1)[:size]
    return out


@dataclasses.dataclass(frozen=True)
class QuarterTurns:
    """A predictor's q̂ averaged over the four quarter turns of each patch (`rotate_patches`).

    Under the roll-invariant quality (`Gripper.wrench_frame="contact"`) a turned patch is the same
    grasp at another roll, with the same q: the average is exact in the labels and takes out the
    part of the network's error that is not turn-invariant, for 4× the network's work.
    """

    predictor: Any

    def predict(self, patches: jax.Array) -> jax.Array:
        patches = jnp.asarray(patches, jnp.float32)
        single = patches.ndim == 3
        patches = patches[None] if single else patches
        predict = getattr(self.predictor, "predict", self.predictor)
        turned = jnp.concatenate([rotate_patches(patches, k) for k in range(4)])
        q = jnp.mean(jnp.reshape(predict(turned), (4, -1)), axis=0)
        return q[0] if single else q

    __call__ = predict


def load_model(name_or_dir: str | Path, which: str = "best") -> Predictor:
    """A trained model by bundled name (`"gacnn"`, `"cnn"`: `BUNDLED`) or from a run directory.

    A name is looked up among the weights shipped in the package (`bundled_models()`) unless a
    directory of that name exists here; a folder in their format (`bundle_model`'s weights.npz,
    model_config.json, meta.json) loads the same way. A run directory (or its `checkpoints/`
    folder) is restored from its Orbax checkpoint; which: "best" (lowest validation MSE; falls back to "latest", with a
    warning, when the run never validated) or "latest". Raises `CheckpointError` with a one-line
    reason when the name is unknown, or the directory, its configs or the checkpoint are missing,
    truncated or do not fit the saved model config.
    """
    if which not in ("best", "latest"):
        raise ValueError(f"which must be 'best' or 'latest', got {which!r}")
    if isinstance(name_or_dir, str) and name_or_dir in BUNDLED and not Path(name_or_dir).exists():
        return _load_bundled(name_or_dir)
    if (Path(name_or_dir) / _WEIGHTS_FILE).is_file():  # a folder in the bundled format
        return _load_bundled(Path(name_or_dir).name, Path(name_or_dir))
    root = checkpoint_root(name_or_dir)
    if not root.is_dir() and isinstance(name_or_dir, str) and "/" not in name_or_dir:
        raise CheckpointError(
            f"{name_or_dir}: neither a bundled model ({', '.join(BUNDLED)}) nor a run directory"
        )
    model_cfg, train_cfg = read_configs(root)
    checkpoints = RunCheckpoints(root, read_only=True)
    try:
        step = checkpoints.latest_step(which)
        if step is None and which == "best":
            warnings.warn(
                f"{root}: no best checkpoint (the run did not validate); loading the latest",
                stacklevel=2,
            )
            which, step = "latest", checkpoints.latest_step("latest")
        if step is None:
            raise CheckpointError(f"{root / which}: no complete checkpoint")
        abstract = abstract_model(model_cfg)
        graphdef, params, batch_stats = nnx.split(abstract, nnx.Param, nnx.BatchStat)
        target = {"params": params, "batch_stats": batch_stats}
        restored = checkpoints.restore(which, step, target)
    finally:
        checkpoints.close()
    state = restored["model"]
    model = nnx.merge(graphdef, state["params"], state["batch_stats"])
    return Predictor(model_cfg, train_cfg, int(step), dict(restored["meta"]), model)


# ----------------------------------------------------------------------------------------------
# Weights shipped in the package: vacgrasp_jax/weights/<name>/{model_config.json, meta.json,
# weights.npz}. NumPy arrays by their path in the model's state, so no Orbax layout is needed to
# read them; `meta.json` holds the train config, the step, the validation metrics and the hash of
# the dataset's manifest the run trained on.

BUNDLED = ("gacnn", "cnn")
WEIGHTS_DIR = Path(__file__).resolve().parents[1] / "weights"
_WEIGHTS_FILE = "weights.npz"
_META_FILE = "meta.json"


def _state_arrays(model: nnx.Module) -> dict[str, np.ndarray]:
    _, params, batch_stats = nnx.split(model, nnx.Param, nnx.BatchStat)
    leaves = jax.tree_util.tree_flatten_with_path({"params": params, "batch_stats": batch_stats})[0]
    return {jax.tree_util.keystr(path): np.asarray(leaf) for path, leaf in leaves}


def bundled_models() -> dict[str, dict[str, Any]]:
    """The shipped models' `meta.json` records, by name (empty where none is shipped)."""
    return {
        name: _read_json(WEIGHTS_DIR / name / _META_FILE)
        for name in BUNDLED
        if (WEIGHTS_DIR / name / _META_FILE).is_file()
    }


def bundle_model(
    run_dir: str | Path,
    name: str,
    *,
    dest: str | Path | None = None,
    which: str = "best",
    extra: dict[str, Any] | None = None,
) -> Path:
    """Write a run's checkpoint as the bundled model `name` (into the package unless `dest`).

    `extra` is merged into `meta.json` (the dataset's manifest hash, held-out metrics, ...).
    Returns the folder written.
    """
    predictor = load_model(run_dir, which=which)
    folder = Path(dest) if dest is not None else WEIGHTS_DIR / name
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / _WEIGHTS_FILE, "wb") as f:
        np.savez(f, **_state_arrays(predictor.model))
    write_json(folder / MODEL_CONFIG_FILE, predictor.model_config.to_dict(), sort_keys=True)
    meta = {
        "name": name,
        "step": predictor.step,
        "train_config": predictor.train_config,
        "checkpoint": predictor.meta,
        # q̂ of the run itself on `check_patches()`: the shipped weights must reproduce these
        "check_predictions": np.asarray(predictor.predict(check_patches())).tolist(),
        **(extra or {}),
    }
    write_json(folder / _META_FILE, meta, sort_keys=True)
    return folder


def check_patches(n: int = 16) -> np.ndarray:
    """(n, 3, 24, 24) fixed patches (tilted planes with bumps over the pad) to compare models on."""
    rng = np.random.default_rng(20261216)
    u = np.linspace(-0.025, 0.025, 24, dtype=np.float32)
    x, y = np.meshgrid(u, u, indexing="xy")
    tilt = rng.uniform(-0.6, 0.6, (n, 2, 1, 1)).astype(np.float32)
    z = tilt[:, 0] * x + tilt[:, 1] * y + rng.normal(0, 0.002, (n, 24, 24)).astype(np.float32)
    xy = np.broadcast_to(np.stack([x, y]), (n, 2, 24, 24))
    return np.concatenate([xy, z[:, None]], axis=1).astype(np.float32)


def _load_bundled(name: str, folder: Path | None = None) -> Predictor:
    folder = folder if folder is not None else WEIGHTS_DIR / name
    if not (folder / _WEIGHTS_FILE).is_file():
        raise CheckpointError(f"bundled model {name!r}: not shipped with this installation")
    model_cfg = ModelConfig.from_dict(_read_json(folder / MODEL_CONFIG_FILE))
    meta = _read_json(folder / _META_FILE)
    abstract = abstract_model(model_cfg)
    graphdef, params, batch_stats = nnx.split(abstract, nnx.Param, nnx.BatchStat)
    target = {"params": params, "batch_stats": batch_stats}
    paths, treedef = jax.tree_util.tree_flatten_with_path(target)
    with np.load(folder / _WEIGHTS_FILE) as stored:
        keys = [jax.tree_util.keystr(path) for path, _ in paths]
        if set(keys) != set(stored.files):
            raise CheckpointError(f"{folder / _WEIGHTS_FILE}: does not fit {MODEL_CONFIG_FILE}")
        leaves = []
        for key, (_, leaf) in zip(keys, paths):
            array = stored[key]
            if array.shape != leaf.shape:
                raise CheckpointError(f"{folder / _WEIGHTS_FILE}: {key} has shape {array.shape}")
            leaves.append(jnp.asarray(array))
    state = jax.tree_util.tree_unflatten(treedef, leaves)
    model = nnx.merge(graphdef, state["params"], state["batch_stats"])
    return Predictor(model_cfg, meta.get("train_config", {}), int(meta["step"]), meta, model)

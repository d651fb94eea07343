"""Training of the GA-CNN / plain CNN on (patch, quality) batches (paper V-B, DESIGN §6).

Loss: MSE between q̂ and q (13) over the grasps with q > `min_q` (0.3, IV-H; VII-A 1); batches are
padded to a fixed size with zero-weight rows so one compilation serves the whole run.

Two optimisation recipes, both Adam:
  "paper":   Adam, lr 5e-6 constant, batch 128 (V-B).
  "default": AdamW (decoupled weight decay 1e-4 on kernels only), lr 1e-3 with linear warmup over
             5 % of the steps then cosine decay to 1 %, global-norm clipping at 1, batch 256. The
             paper's 5e-6 is a cautious rate for a 24-block network; with zero-initialised residual
             branches (`ModelConfig.zero_init_residual`) the usual ResNet rates should train stably
             in far fewer steps. Not yet compared on real data: both are kept for that run.

Reproducibility: the parameters start from `seed`, the dropout key of step `s` is
`fold_in(key, s)` with `key` saved in the checkpoint, and the data source is asked for the batches
from the resume step on (`train_batches(start_step)`), so a run killed at any step and resumed ends
bit-identical to an uninterrupted one on the same machine.

Devices: with several local devices the batch rows are sharded over a 1-D 'data' mesh and the
state is replicated (XLA inserts the gradient and BatchNorm-statistics reductions); with one, no
sharding is involved. Outputs: a progress line per `log_every` steps, JSON lines in
`out_dir/metrics.jsonl` (`kind` "train" or "val"), TensorBoard scalars when `tensorboardX` is
installed, checkpoints as described in `checkpoint`.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.util
import itertools
import json
import math
import sys
import time
import warnings
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx, struct
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from vacgrasp_jax.data.config import dataclass_from_dict
from vacgrasp_jax.learn.checkpoint import CheckpointError, RunCheckpoints, read_configs
from vacgrasp_jax.learn.models import (
    GACNN,
    ModelConfig,
    abstract_model,
    create_model,
    default_preset,
    model_config,
)
from vacgrasp_jax.types import Q_MIN
from vacgrasp_jax.world.patches import rotate_patches

Batch = tuple[Any, Any]  # (patches (B, 3, 24, 24) float32 [m], q (B,) float32)

RECIPES: dict[str, dict[str, Any]] = {
    "paper": dict(
        learning_rate=5e-6,
        batch_size=128,
        schedule="constant",
        warmup_steps=0,
        weight_decay=0.0,
        grad_clip=0.0,
    ),
    "default": dict(
        learning_rate=1e-3,
        batch_size=256,
        schedule="cosine",
        warmup_steps=None,  # 5 % of `steps`
        weight_decay=1e-4,
        grad_clip=1.0,
    ),
}
_SCHEDULES = ("constant", "cosine")
AUGMENTATIONS = ("none", "rot90")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """A training run. Fields left `None` come from the recipe (`resolved()`).

    Attributes:
      preset: model preset used when `train` gets no model config (`models.PRESETS`); "auto"
        (the default) resolves to `models.default_preset()`: `cpu` on a CPU, `compact` otherwise.
      recipe: "default" or "paper" (module docstring).
      learning_rate: peak Adam learning rate.
      batch_size: patches per step (global, split over local devices).
      schedule: "constant" or "cosine" (linear warmup, cosine decay to 1 % of the peak).
      warmup_steps: linear warmup steps (cosine only).
      weight_decay: decoupled weight decay on conv/linear kernels (0: plain Adam).
      grad_clip: global-norm clipping threshold (0: off).
      steps: total optimisation steps.
      eval_every: validate every this many steps (and at the end) when a validation set is given.
      checkpoint_every: save `latest` every this many steps (and at the end).
      keep_checkpoints: how many `latest` checkpoints to keep.
      log_every: progress line and metrics record every this many steps.
      seed: parameter initialisation and dropout randomness.
      min_q: grasps with q ≤ min_q get zero weight in loss and validation (IV-H).
      init: "" for fresh parameters from `seed`; or a model to start from (a fine-tune): a
        bundled name or run folder (`checkpoint.load_model`) of this architecture. Its parameters
        and BatchNorm statistics replace the fresh ones; the optimizer starts afresh.
      augment: "rot90": each training patch turned by a random multiple of 90° about the
        approach (`patches.rotate_patches`), the same grasp at another roll, which keeps its label
        under the roll-invariant quality (`Gripper.wrench_frame="contact"`, the default); "none".
      tensorboard: also write TensorBoard scalars when `tensorboardX` is installed.
    """

    preset: str = "auto"
    recipe: str = "default"
    learning_rate: float | None = None
    batch_size: int | None = None
    schedule: str | None = None
    warmup_steps: int | None = None
    weight_decay: float | None = None
    grad_clip: float | None = None
    steps: int = 20_000
    eval_every: int = 1_000
    checkpoint_every: int = 1_000
    keep_checkpoints: int = 3
    log_every: int = 50
    seed: int = 0
    min_q: float = Q_MIN
    init: str = ""
    augment: str = "rot90"
    tensorboard: bool = True

    def resolved(self) -> TrainConfig:
        """Every `None` filled from the recipe; validated."""
        if self.recipe not in RECIPES:
            raise ValueError(
                f"TrainConfig: unknown recipe {self.recipe!r} (known: {sorted(RECIPES)})"
            )
        filled = {
            key: value if getattr(self, key) is None else getattr(self, key)
            for key, value in RECIPES[self.recipe].items()
        }
        if filled["warmup_steps"] is None:
            filled["warmup_steps"] = (
                max(1, self.steps // 20) if filled["schedule"] == "cosine" else 0
            )
        if self.preset == "auto":
            filled["preset"] = default_preset()
        config = dataclasses.replace(self, **filled)
        checks = {
            "learning_rate": config.learning_rate > 0 and math.isfinite(config.learning_rate),
            "batch_size": config.batch_size >= 1,
            "schedule": config.schedule in _SCHEDULES,
            "warmup_steps": 0 <= config.warmup_steps <= max(config.steps, 0),
            "weight_decay": config.weight_decay >= 0,
            "grad_clip": config.grad_clip >= 0,
            "steps": config.steps >= 1,
            "eval_every": config.eval_every >= 1,
            "checkpoint_every": config.checkpoint_every >= 1,
            "keep_checkpoints": config.keep_checkpoints >= 1,
            "log_every": config.log_every >= 1,
            "min_q": 0 <= config.min_q < 1,
            "augment": config.augment in AUGMENTATIONS,
        }
        for field, ok in checks.items():
            if not ok:
                raise ValueError(f"TrainConfig: invalid {field}={getattr(config, field)!r}")
        return config

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        """The config saved by `to_dict` (e.g. JSON beside a checkpoint); unknown keys raise."""
        return dataclass_from_dict(cls, data)


@struct.dataclass
class TrainState:
    """Everything a step changes, as one pytree (checkpointed whole).

    Attributes:
      step: () int32, steps done.
      params: nnx.State of the model's `nnx.Param`s (float32).
      batch_stats: nnx.State of the BatchNorm running means and variances.
      opt_state: the optax state.
      key: (2,) uint32 dropout key; step s uses `fold_in(key, s)`.
    """

    step: jax.Array
    params: Any
    batch_stats: Any
    opt_state: Any
    key: jax.Array

    def model_state(self) -> dict[str, Any]:
        return {"params": self.params, "batch_stats": self.batch_stats}

    def train_state(self) -> dict[str, Any]:
        return {"step": self.step, "opt_state": self.opt_state, "key": self.key}


def learning_rate_schedule(cfg: TrainConfig) -> optax.Schedule:
    cfg = cfg.resolved()
    if cfg.schedule == "constant":
        return optax.constant_schedule(cfg.learning_rate)
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0,
        peak_value=cfg.learning_rate,
        warmup_steps=cfg.warmup_steps,
        decay_steps=max(cfg.steps, cfg.warmup_steps + 1),
        end_value=cfg.learning_rate * 0.01,
    )


def make_optimizer(cfg: TrainConfig) -> optax.GradientTransformation:
    """Adam (paper) or AdamW with warmup-cosine and clipping (default), from the resolved config."""
    cfg = cfg.resolved()
    schedule = learning_rate_schedule(cfg)
    if cfg.weight_decay > 0:
        kernels_only = functools.partial(jax.tree.map, lambda x: x.ndim > 1)
        adam = optax.adamw(schedule, weight_decay=cfg.weight_decay, mask=kernels_only)
    else:
        adam = optax.adam(schedule)
    return (
        optax.chain(optax.clip_by_global_norm(cfg.grad_clip), adam) if cfg.grad_clip > 0 else adam
    )


def init_train_state(model_cfg: ModelConfig, cfg: TrainConfig) -> tuple[nnx.GraphDef, TrainState]:
    """Fresh parameters from `cfg.seed` and a zero optimizer state."""
    model = create_model(model_cfg, seed=cfg.seed)
    graphdef, params, batch_stats = nnx.split(model, nnx.Param, nnx.BatchStat)
    # A raw threefry key from the seed (any two words are one), apart from the init stream; made
    # on the host, as is the optimizer state by one jitted call, to keep eager XLA compiles away.
    key = np.random.SeedSequence([cfg.seed, 1]).generate_state(2).astype(np.uint32)
    state = TrainState(
        step=jnp.zeros((), jnp.int32),
        params=params,
        batch_stats=batch_stats,
        opt_state=jax.jit(make_optimizer(cfg).init)(params),
        key=jnp.asarray(key),
    )
    return graphdef, state


def abstract_train_state(model_cfg: ModelConfig, cfg: TrainConfig) -> TrainState:
    """`init_train_state` as `ShapeDtypeStruct`s, without computing anything (restore targets)."""
    _, params, batch_stats = nnx.split(abstract_model(model_cfg), nnx.Param, nnx.BatchStat)
    return TrainState(
        step=jax.ShapeDtypeStruct((), jnp.int32),
        params=params,
        batch_stats=batch_stats,
        opt_state=jax.eval_shape(make_optimizer(cfg).init, params),
        key=jax.ShapeDtypeStruct((2,), jnp.uint32),
    )


def weighted_mse(q_hat: jax.Array, q: jax.Array, weight: jax.Array) -> jax.Array:
    """(13) over the rows with weight 1: Σ w (q − q̂)² / Σ w."""
    return (weight * (q - q_hat) ** 2).sum() / jnp.maximum(weight.sum(), 1.0)


# Compiled steps are cached per (model, optimiser) so repeated `train` calls in one process (tests,
# sweeps, resumes) compile once.
@functools.lru_cache(maxsize=8)
def _steps(model_cfg: ModelConfig, cfg: TrainConfig) -> tuple[Callable, Callable]:
    graphdef = nnx.graphdef(abstract_model(model_cfg))
    tx = make_optimizer(cfg)
    schedule = learning_rate_schedule(cfg)

    def train_step(state: TrainState, patches, q, weight):
        dropout_key = jax.random.fold_in(state.key, state.step)
        if cfg.augment == "rot90":
            turns = jax.random.randint(jax.random.fold_in(dropout_key, 1), q.shape, 0, 4)
            patches = rotate_patches(patches, turns)

        def loss_fn(params):
            # copy: the Variables in `state` belong to the jit trace, BN updates happen under grad
            model = nnx.merge(graphdef, params, state.batch_stats, copy=True)
            q_hat = model(patches, train=True, rngs=dropout_key)
            return weighted_mse(q_hat, q, weight), nnx.state(model, nnx.BatchStat)

        (loss, batch_stats), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        new_state = state.replace(
            step=state.step + 1, params=params, batch_stats=batch_stats, opt_state=opt_state
        )
        metrics = {"loss": loss, "grad_norm": optax.tree.norm(grads), "lr": schedule(state.step)}
        return new_state, metrics

    def eval_step(params, batch_stats, patches, q, weight):
        q_hat = nnx.merge(graphdef, params, batch_stats)(patches, train=False)
        err = (q_hat - q) * weight
        return jnp.stack(
            [
                weight.sum(),
                (err**2).sum(),
                jnp.abs(err).sum(),
                (weight * q).sum(),
                (weight * q**2).sum(),
            ]
        )

    return jax.jit(train_step), jax.jit(eval_step)


def _optimizer_key(cfg: TrainConfig) -> TrainConfig:
    """The fields the compiled step depends on; the rest reset so the step cache hits."""
    defaults = TrainConfig()
    if cfg.schedule == "constant":  # the run length only shapes the cosine schedule
        cfg = dataclasses.replace(cfg, steps=1, warmup_steps=0)
    return dataclasses.replace(
        cfg,
        preset=defaults.preset,
        seed=0,
        eval_every=1,
        checkpoint_every=1,
        keep_checkpoints=1,
        log_every=1,
        tensorboard=False,
        min_q=0.0,
        init="",
    )


def pad_batch(
    patches, q, batch_size: int, min_q: float, keep=None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A batch of up to `batch_size` rows → fixed-size arrays and row weights (q > min_q, or
    `keep` where given: (B,) bool, the rows a source trains on; not pad).

    Padding repeats real rows (weight 0), so BatchNorm's batch statistics see only real patches.
    """
    patches = np.asarray(patches, np.float32)
    q = np.asarray(q, np.float32).reshape(-1)
    n = len(q)
    if patches.shape[1:] != (3, 24, 24) or len(patches) != n:
        raise ValueError(
            f"batch: patches {patches.shape} and q {q.shape} must be (B, 3, 24, 24), (B,)"
        )
    if not 1 <= n <= batch_size:
        raise ValueError(f"batch of {n} rows, expected 1 … {batch_size} (TrainConfig.batch_size)")
    weight = (q > min_q if keep is None else np.asarray(keep, bool).reshape(n)).astype(np.float32)
    if n < batch_size:
        index = np.arange(batch_size) % n
        patches, q = patches[index], q[index]
        weight = np.where(np.arange(batch_size) < n, weight[index], 0.0).astype(np.float32)
    return patches, q, weight


class _Placement:
    """Data parallelism over local devices: batch rows sharded on a 'data' mesh axis, state replicated.

    With a single device everything is committed to it (no sharding machinery), fresh or restored
    alike: jit keys its cache on committedness, and a mismatch would recompile the step on resume.
    """

    def __init__(self, batch_size: int):
        devices = jax.local_devices()
        self.device = devices[0]
        self.n_devices = len(devices)
        if self.n_devices > 1:
            if batch_size % self.n_devices:
                raise ValueError(
                    f"batch_size {batch_size} must be a multiple of the {self.n_devices} local devices"
                )
            mesh = Mesh(np.array(devices), ("data",))
            self.rows = NamedSharding(mesh, PartitionSpec("data"))
            self.replicated = NamedSharding(mesh, PartitionSpec())

    def state(self, tree):
        return jax.device_put(tree, self.device if self.n_devices == 1 else self.replicated)

    def batch(self, *arrays):
        return tuple(
            jax.device_put(a, self.device if self.n_devices == 1 else self.rows) for a in arrays
        )

    def restore_sharding(self):
        return None if self.n_devices == 1 else (lambda _: self.replicated)


class _MetricsLog:
    """JSON lines in `out_dir/metrics.jsonl` (records past the resume step dropped), TensorBoard too."""

    def __init__(self, path: Path, start_step: int, tensorboard: bool):
        self.path = path
        kept = []
        if path.exists():
            for line in path.read_text().splitlines():
                try:
                    if json.loads(line).get("step", 0) <= start_step:
                        kept.append(line)
                except ValueError:
                    continue  # a line cut by a kill
        path.write_text("".join(f"{line}\n" for line in kept))
        self.file = path.open("a")
        self.writer = None
        if tensorboard and importlib.util.find_spec("tensorboardX") is not None:
            from tensorboardX import SummaryWriter

            self.writer = SummaryWriter(str(path.parent / "tensorboard"), purge_step=start_step + 1)

    def write(self, record: dict[str, Any]) -> None:
        self.file.write(json.dumps(record) + "\n")
        self.file.flush()
        if self.writer is not None:
            for key, value in record.items():
                if key not in ("step", "kind", "time") and isinstance(value, int | float):
                    self.writer.add_scalar(
                        f"{record.get('kind', 'train')}/{key}", value, record["step"]
                    )

    def close(self) -> None:
        self.file.close()
        if self.writer is not None:
            self.writer.close()


def _stderr(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


@dataclasses.dataclass
class TrainResult:
    """What `train` returns.

    Attributes:
      state: the final `TrainState`.
      step: steps done.
      best_val_mse: lowest validation MSE seen (None without validation), at `best_step`.
      last_val: the last validation record (None without validation).
      out_dir: the run directory.
    """

    state: TrainState
    step: int
    best_val_mse: float | None
    best_step: int | None
    last_val: dict[str, float] | None
    out_dir: Path
    model_config: ModelConfig

    def model(self) -> GACNN:
        graphdef = nnx.graphdef(abstract_model(self.model_config))
        return nnx.merge(graphdef, self.state.params, self.state.batch_stats)


def evaluate(
    eval_step: Callable,
    state: TrainState,
    batches: Iterable[Batch],
    batch_size: int,
    min_q: float,
    placement: _Placement,
) -> dict[str, float] | None:
    """MSE, MAE and R² of q̂ over the grasps with q > min_q (eval mode), or None if there are none."""
    totals = np.zeros(5)
    for patches, q in batches:
        patches, q = np.asarray(patches), np.asarray(q).reshape(-1)
        for start in range(0, len(q), batch_size):
            arrays = pad_batch(
                patches[start : start + batch_size],
                q[start : start + batch_size],
                batch_size,
                min_q,
            )
            totals += np.asarray(
                eval_step(state.params, state.batch_stats, *placement.batch(*arrays))
            )
    n, sse, sae, sum_q, sum_q2 = totals
    if n == 0:
        return None
    sst = sum_q2 - sum_q**2 / n
    return {
        "val_mse": sse / n,
        "val_mae": sae / n,
        "val_r2": 1.0 - sse / sst if sst > 0 else float("nan"),
        "n_val": int(n),
    }


def train(
    model_cfg: ModelConfig | None,
    train_cfg: TrainConfig,
    train_batches: Callable[[int], Iterator[Batch]] | Iterable[Batch],
    val_batches_fn: Callable[[], Iterable[Batch]] | None,
    out_dir: str | Path,
    resume: bool = True,
    progress: Callable[[str], None] | None = _stderr,
) -> TrainResult:
    """Train a GA-CNN (or CNN) and checkpoint it under `out_dir` (layout: `checkpoint` module).

    Args:
      model_cfg: the architecture; None uses `model_config(train_cfg.preset)`.
      train_cfg: the run (`TrainConfig`), resolved against its recipe.
      train_batches: `make_batches(start_step) -> iterator` of (patches (B, 3, 24, 24), q (B,))
        batches (or (patches, q, keep) with keep (B,) bool, the rows to train on, in place of
        q > min_q: `experiment.DataConfig.mix`), the first being the one for step `start_step` (0 for a fresh run, the checkpoint's
        step when resuming): the data source owns the order, so a resumed run sees the same data.
        A plain iterable is accepted too; on resume its first `start_step` batches are skipped.
        Batches of fewer than `batch_size` rows are padded; more is an error.
      val_batches_fn: called at each validation for a fresh iterable of batches (any sizes), or None.
      out_dir: run directory; created.
      resume: continue from `out_dir`'s latest checkpoint if there is one (configs must match);
        False starts over (and overwrites `metrics.jsonl`, keeps old checkpoints' step numbers out of
        the way by refusing a directory that has some).
      progress: called with a one-line progress message per `log_every` steps (None: silent).

    Returns a `TrainResult`; the final step is always checkpointed.
    """
    cfg = train_cfg.resolved()
    model_cfg = model_cfg if model_cfg is not None else model_config(cfg.preset)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    say = progress or (lambda _: None)
    placement = _Placement(cfg.batch_size)
    train_step, eval_step = _steps(model_cfg, _optimizer_key(cfg))
    checkpoints = RunCheckpoints(out_dir / "checkpoints", keep=cfg.keep_checkpoints)
    try:
        return _run(
            model_cfg,
            cfg,
            train_batches,
            val_batches_fn,
            out_dir,
            resume,
            say,
            checkpoints,
            placement,
            train_step,
            eval_step,
        )
    finally:
        checkpoints.wait()
        checkpoints.close()


def _from_model(state: TrainState, init: str, model_cfg: ModelConfig) -> TrainState:
    """`state` with the parameters and BatchNorm statistics of the model `init` (a fine-tune)."""
    from vacgrasp_jax.learn.checkpoint import CheckpointError, load_model

    model = load_model(init)
    if model.model_config != model_cfg:
        raise CheckpointError(
            f"train.init: {init} is a {model.model_config.name} model, not {model_cfg.name}"
        )
    _, params, batch_stats = nnx.split(model.model, nnx.Param, nnx.BatchStat)
    return state.replace(params=params, batch_stats=batch_stats)


# The bookkeeping fields a resumed run may change; the rest must match the checkpointed run.
_RESUMABLE_CHANGES = (
    "steps",
    "eval_every",
    "checkpoint_every",
    "log_every",
    "keep_checkpoints",
    "tensorboard",
)


def _start_state(model_cfg, cfg, out_dir: Path, resume: bool, say, checkpoints, placement):
    """The state a run starts from: its latest checkpoint when resuming (the configs must match,
    but for what `_RESUMABLE_CHANGES` allows), else a fresh one (or `cfg.init`'s weights).
    Returns (state, start step, best validation MSE so far, its step)."""
    start_step = checkpoints.latest_step("latest")
    if start_step is not None and not resume:
        raise CheckpointError(
            f"{out_dir}: holds checkpoints up to step {start_step}; pass resume=True or a new out_dir"
        )
    if start_step is not None:
        best_val, best_step = None, None
        saved_model, saved_train = read_configs(out_dir / "checkpoints")
        if saved_model != model_cfg:
            raise CheckpointError(
                f"{out_dir}: was trained with another model config ({saved_model.name})"
            )
        # a cosine schedule (and its warmup) is a function of the run length: that must match too
        free = _RESUMABLE_CHANGES if cfg.schedule == "constant" else _RESUMABLE_CHANGES[1:]
        changed = {
            key
            for key, value in cfg.to_dict().items()
            if key not in free and saved_train.get(key) != value
        }
        if changed:
            raise CheckpointError(
                f"{out_dir}: was trained with other settings ({', '.join(sorted(changed))})"
            )
        abstract = abstract_train_state(model_cfg, cfg)
        restored = checkpoints.restore(
            "latest",
            start_step,
            abstract.model_state(),
            abstract.train_state(),
            placement.restore_sharding(),
        )
        state = placement.state(TrainState(**restored["model"], **restored["opt"]))
        best = checkpoints.latest_step("best")
        if best is not None:
            best_val, best_step = checkpoints.read_meta("best", best).get("val_mse"), best
        say(f"resuming {model_cfg.name} from step {start_step}")
        return state, start_step, best_val, best_step
    _, state = init_train_state(model_cfg, cfg)
    if cfg.init:
        state = _from_model(state, cfg.init, model_cfg)
        say(f"{model_cfg.name}: starting from {cfg.init}")
    return placement.state(state), 0, None, None


def _batch_stream(train_batches, start_step: int):
    """The training batches from `start_step` on: `train_batches(start_step)` where it is a
    callable, else the iterable with its first `start_step` batches skipped."""
    if callable(train_batches):
        return iter(train_batches(start_step))
    if start_step:
        warnings.warn(
            f"resuming at step {start_step} from a plain iterable: skipping its first "
            f"{start_step} batches (pass make_batches(start_step) to avoid this)",
            stacklevel=3,
        )
    return itertools.islice(iter(train_batches), start_step, None)


def _run(
    model_cfg: ModelConfig,
    cfg: TrainConfig,
    train_batches,
    val_batches_fn,
    out_dir: Path,
    resume: bool,
    say: Callable[[str], None],
    checkpoints: RunCheckpoints,
    placement: _Placement,
    train_step: Callable,
    eval_step: Callable,
) -> TrainResult:

    state, start_step, best_val, best_step = _start_state(
        model_cfg, cfg, out_dir, resume, say, checkpoints, placement
    )
    checkpoints.write_configs(model_cfg, cfg.to_dict())
    config_meta = {"model_config": model_cfg.to_dict(), "train_config": cfg.to_dict()}

    batches = _batch_stream(train_batches, start_step)

    log = _MetricsLog(out_dir / "metrics.jsonl", start_step, cfg.tensorboard)
    last_val = None
    losses, grad_norms, lr, n_seen, clock = [], [], None, 0, time.perf_counter()
    paused = 0.0  # seconds of validation and checkpointing inside the current log interval
    step = start_step

    def validate() -> None:
        nonlocal best_val, best_step, last_val
        if val_batches_fn is None:
            return
        record = evaluate(eval_step, state, val_batches_fn(), cfg.batch_size, cfg.min_q, placement)
        if record is None:
            return
        last_val = record
        log.write({"kind": "val", "step": step, **record, "time": time.time()})
        say(
            f"step {step}: val mse {record['val_mse']:.5f} mae {record['val_mae']:.4f} r2 {record['val_r2']:.3f}"
        )
        if best_val is None or record["val_mse"] < best_val:
            best_val, best_step = record["val_mse"], step
            checkpoints.save(
                "best", step, state.model_state(), {"step": step, **record, **config_meta}
            )

    try:
        while step < cfg.steps:
            try:
                patches, q, *keep = next(batches)
            except StopIteration:
                raise ValueError(f"train_batches ran out at step {step} of {cfg.steps}") from None
            n_rows = len(q)
            patches, q, weight = pad_batch(patches, q, cfg.batch_size, cfg.min_q, *keep)
            state, metrics = train_step(state, *placement.batch(patches, q, weight))
            step += 1
            n_seen += n_rows
            if step == start_step + 1:  # time from the end of the first (compiling) step
                jax.block_until_ready(metrics)
                n_seen, clock = 0, time.perf_counter()
            losses.append(metrics["loss"])
            grad_norms.append(metrics["grad_norm"])
            lr = metrics["lr"]
            if step % cfg.log_every == 0 or step == cfg.steps:
                loss = float(np.mean(jax.device_get(losses)))
                elapsed = time.perf_counter() - clock - paused
                record = {
                    "kind": "train",
                    "step": step,
                    "loss": loss,
                    "grad_norm": float(np.mean(jax.device_get(grad_norms))),
                    "lr": float(lr),
                    "patches_per_s": n_seen / elapsed if n_seen else None,
                    "time": time.time(),
                }
                log.write(record)
                speed = f"{n_seen / elapsed:,.0f} patches/s" if n_seen else "compiling"
                say(f"step {step}/{cfg.steps} loss {loss:.5f} lr {record['lr']:.2e} {speed}")
                if not math.isfinite(loss):
                    raise FloatingPointError(
                        f"loss is {loss} at step {step}; lower the learning rate"
                    )
                losses, grad_norms, n_seen, paused = [], [], 0, 0.0
                clock = time.perf_counter()
            pause_start = time.perf_counter()
            if step % cfg.eval_every == 0 or step == cfg.steps:
                validate()
            if step % cfg.checkpoint_every == 0 or step == cfg.steps:
                meta = {"step": step, **(last_val or {}), **config_meta}
                checkpoints.save("latest", step, state.model_state(), meta, state.train_state())
            paused += time.perf_counter() - pause_start
    finally:
        log.close()
    return TrainResult(state, step, best_val, best_step, last_val, out_dir, model_cfg)

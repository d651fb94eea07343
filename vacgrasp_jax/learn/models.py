"""GA-CNN and its plain-CNN twin (paper Section V, DESIGN §6), in Flax NNX.

The GA-CNN is a ResNet of BasicBlocks with a CBAM (Woo et al. 2018, the paper's [51]) before each
residual add:

  stem  conv3×3(in→w0) + BN + LeakyReLU
  4 stages × blocks[i] BasicBlocks of width widths[i], stride strides[i] on the first block
          (24 → 24 → 24 → 12 → 6 with the default strides 1, 1, 2, 2)
  head  dropout 0.5 → global average pool → linear → sigmoid → q̂ ∈ (0, 1)

Inputs are patches as stored, NCHW `(B, 3, 24, 24)`: x, y, z channels in the gripper frame [m]
(DESIGN §4). The paper's network reads the z channel only (Section V-A), which is the default
(`ModelConfig.channels="z"`); `channels="xyz"` reads all three. Coordinates are scaled by
`input_scale` (1/r_G: the pad footprint and the band z ∈ [−H, H], empty cells z = H, land near ±1).
Layers run channels-last (NHWC) internally, which is what XLA's CPU and GPU convolutions prefer.

Parameter counts (trainable `nnx.Param`s; BatchNorm running statistics are not counted, as in
PyTorch's `parameters()`): the DESIGN topology (`paper`, 64/128/256/512, blocks [4, 5, 11, 4]) has
≈ 32.5 M, while the paper's text says 3.23 M; `compact` keeps the depth and narrows the stages to hit
the stated 3.23 M budget. `cnn_config` gives the plain CNN twin: same depth, no CBAM, widths widened
by a factor found by search so its parameter count matches the GA-CNN's (the paper compares the two
"with the same number of parameters", VII-A 2). Compute (`count_macs`): `paper` 6.9 GFLOP per
patch, `compact` 0.68; the paper's 0.27 ms per grasp on an RTX 2080 Ti (~13 TFLOP/s fp32) fits the
3.23 M budget, not the 32.5 M topology.

Attention maps: `model(patches, return_features=True)` also returns the stage feature maps and every
CBAM's channel and spatial gates; `class_activation_map` gives Grad-CAM (= CAM for this head).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from vacgrasp_jax.data.config import dataclass_from_dict
from vacgrasp_jax.types import PATCH_SIZE

_CHANNEL_INDEX = {"x": 0, "y": 1, "z": 2}
_DTYPES = {
    "float32": jnp.float32,
    "bfloat16": jnp.bfloat16,
    "float16": jnp.float16,
    "float64": jnp.float64,
}


def _widened(x: jax.Array) -> jax.Array:
    """x in float32 at least: gates and logits of bf16/f16 models in float32, float64 kept."""
    return x.astype(jnp.promote_types(x.dtype, jnp.float32))


def _dtype_name(dtype: Any) -> str:
    name = jnp.dtype(dtype).name
    if name not in _DTYPES:
        raise ValueError(f"ModelConfig: unsupported compute dtype {name!r} (use {list(_DTYPES)})")
    return name


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Architecture of a GA-CNN (`cbam=True`) or a plain CNN (`cbam=False`).

    Attributes:
      name: preset name, for logs and checkpoints.
      widths: channels of the four stages; the stem has `widths[0]`.
      blocks: BasicBlocks per stage.
      strides: stride of the first block of each stage.
      cbam: put a CBAM before each residual add (GA-CNN) or not (plain CNN).
      channels: which patch channels the network reads, a subset of "xyz" in order ("z": paper).
      input_scale: patches are multiplied by this before the stem [1/m]; 40 = 1/r_G puts the pad
        footprint at ±1, so BatchNorm's running variance (initialised at 1) starts near its target
        instead of ~10⁴ times too large for coordinates in metres.
      dtype: compute dtype name ("float32", "bfloat16", "float16", or "float64" for gradient
        checks under `jax_enable_x64`); parameters stay float32. A JAX dtype such as
        `jnp.bfloat16` is accepted and stored by name, so the config stays JSON-serialisable.
      reduction: channel-gate MLP bottleneck C → max(1, C // reduction) → C.
      spatial_kernel: kernel size of the spatial gate's convolution over [max, mean] maps.
      dropout: dropout rate of the head.
      negative_slope: LeakyReLU slope.
      bn_momentum: BatchNorm running-average momentum (Flax convention: 0.9 = PyTorch's 0.1).
      zero_init_residual: start each block's last BN scale at 0, so every block begins as the
        identity (Goyal et al. 2017); keeps a 24-block network stable at Adam 1e-3.
      fold_bn: inference only: every BatchNorm folded into the convolution before it (a conv
        bias instead), as `fold_batchnorm` makes from a trained model; not for training.
    """

    name: str = "custom"
    widths: tuple[int, ...] = (64, 128, 256, 512)
    blocks: tuple[int, ...] = (4, 5, 11, 4)
    strides: tuple[int, ...] = (1, 1, 2, 2)
    cbam: bool = True
    channels: str = "z"
    input_scale: float = 40.0
    dtype: str = "float32"
    reduction: int = 16
    spatial_kernel: int = 7
    dropout: float = 0.5
    negative_slope: float = 0.01
    bn_momentum: float = 0.9
    zero_init_residual: bool = True
    fold_bn: bool = False

    def __post_init__(self):
        object.__setattr__(self, "widths", tuple(int(w) for w in self.widths))
        object.__setattr__(self, "blocks", tuple(int(b) for b in self.blocks))
        object.__setattr__(self, "strides", tuple(int(s) for s in self.strides))
        object.__setattr__(self, "dtype", _dtype_name(self.dtype))
        n_stages = len(self.widths)
        checks = {
            "widths": n_stages >= 1 and all(w >= 1 for w in self.widths),
            "blocks": len(self.blocks) == n_stages and all(b >= 1 for b in self.blocks),
            "strides": len(self.strides) == n_stages and all(s in (1, 2) for s in self.strides),
            "channels": len(self.channels) >= 1
            and all(c in _CHANNEL_INDEX for c in self.channels)
            and len(set(self.channels)) == len(self.channels),
            "input_scale": self.input_scale > 0 and math.isfinite(self.input_scale),
            "reduction": self.reduction >= 1,
            "spatial_kernel": self.spatial_kernel >= 1 and self.spatial_kernel % 2 == 1,
            "dropout": 0 <= self.dropout < 1,
            "bn_momentum": 0 <= self.bn_momentum < 1,
        }
        for field, ok in checks.items():
            if not ok:
                raise ValueError(f"ModelConfig: invalid {field}={getattr(self, field)!r}")

    @property
    def compute_dtype(self) -> jnp.dtype:
        return jnp.dtype(_DTYPES[self.dtype])

    @property
    def in_channels(self) -> int:
        return len(self.channels)

    @property
    def feature_size(self) -> int:
        """Side of the last stage's feature map for a 24×24 input (6 for strides 1, 1, 2, 2)."""
        size = PATCH_SIZE
        for stride in self.strides:
            size = -(-size // stride)
        return size

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ModelConfig:
        """The config saved by `to_dict` (e.g. JSON beside a checkpoint); unknown keys raise."""
        return dataclass_from_dict(cls, data)

    def replace(self, **changes: Any) -> ModelConfig:
        return dataclasses.replace(self, **changes)


# `compact`: the stated 3.23 M budget at the paper's depth: the paper's widths × 0.3125
# (20/40/80/160 → 3.18 M) rounded up in the last stage, which holds most of the parameters.
# `cpu`: the same design (stem, four CBAM-ResNet stages, sigmoid head) sized for a laptop CPU: the
# first stage halves the resolution (24 → 12 → 12 → 6 → 3), widths 16/32/64/128, blocks 1/2/2/1;
# 25 MFLOP per patch against compact's 680 (benchmarks/bench_models.py measures what each step buys).
PRESETS: dict[str, ModelConfig] = {
    "paper": ModelConfig(name="paper"),
    "compact": ModelConfig(name="compact", widths=(20, 40, 80, 162)),
    "cpu": ModelConfig(
        name="cpu", widths=(16, 32, 64, 128), blocks=(1, 2, 2, 1), strides=(2, 1, 2, 2)
    ),
    "tiny": ModelConfig(name="tiny", widths=(8, 16, 16, 32), blocks=(1, 1, 1, 1)),
}


def default_preset() -> str:
    """`cpu` where JAX runs on the CPU, `compact` on an accelerator."""
    return "cpu" if jax.default_backend() == "cpu" else "compact"


def model_config(preset: str = "auto", *, cnn: bool = False, **overrides: Any) -> ModelConfig:
    """The named preset (`paper`, `compact`, `cpu`, `tiny`), optionally as its plain-CNN twin.

    `auto` is `default_preset()`. `overrides` replace fields (e.g. `dtype=jnp.bfloat16`,
    `channels="xyz"`) before the CNN twin is derived, so the twin matches the overridden GA-CNN. A
    name ending in `-cnn` is the same as `cnn=True`.
    """
    if preset.endswith("-cnn"):
        preset, cnn = preset[: -len("-cnn")], True
    if preset == "auto":
        preset = default_preset()
    if preset not in PRESETS:
        raise ValueError(f"unknown model preset {preset!r} (known: {sorted(PRESETS)})")
    config = PRESETS[preset].replace(**overrides)
    return cnn_config(config) if cnn else config


# ----------------------------------------------------------------------------------------------
# Parameter and layer counts, analytic (no arrays), checked against the built modules in tests.


def _count_block(c_in: int, c_out: int, stride: int, config: ModelConfig) -> int:
    n = 9 * c_in * c_out + 2 * c_out + 9 * c_out * c_out + 2 * c_out  # conv1+bn1, conv2+bn2
    if stride != 1 or c_in != c_out:
        n += c_in * c_out + 2 * c_out  # 1×1 projection + BN
    if config.cbam:
        hidden = max(1, c_out // config.reduction)
        n += (c_out * hidden + hidden) + (hidden * c_out + c_out)  # shared MLP with biases
        n += 2 * config.spatial_kernel**2 + 2  # 7×7 conv over [max, mean] (no bias) + BN
    return n


def count_params_analytic(config: ModelConfig) -> int:
    """Trainable parameter count of `GACNN(config)`, computed from the config alone."""
    width = config.widths[0]
    n = 9 * config.in_channels * width + 2 * width  # stem conv (no bias) + BN
    c_in = width
    for c_out, n_blocks, stride in zip(config.widths, config.blocks, config.strides):
        for i in range(n_blocks):
            n += _count_block(c_in, c_out, stride if i == 0 else 1, config)
            c_in = c_out
    return n + c_in + 1  # head linear


def cnn_width_factor(config: ModelConfig, search: Sequence[float] | None = None) -> float:
    """Width factor for the plain CNN twin whose parameter count is closest to `config`'s.

    Widths are scaled as `round(w · factor)`; the search runs over factors 1.000, 1.001, … 1.25
    (CBAM adds < 1 % at 64+ channels, more at the tiny widths) and keeps the first best one.
    """
    target = count_params_analytic(config.replace(cbam=True))
    grid = search if search is not None else np.arange(1000, 1251) / 1000
    best, best_gap = 1.0, math.inf
    for factor in grid:
        widths = tuple(max(1, round(w * factor)) for w in config.widths)
        gap = abs(count_params_analytic(config.replace(cbam=False, widths=widths)) - target)
        if gap < best_gap:
            best, best_gap = float(factor), gap
    return best


def cnn_config(config: ModelConfig) -> ModelConfig:
    """The plain CNN twin of a GA-CNN config: no CBAM, widths scaled to match its parameter count."""
    if not config.cbam:
        return config
    factor = cnn_width_factor(config)
    widths = tuple(max(1, round(w * factor)) for w in config.widths)
    name = config.name if config.name.endswith("-cnn") else f"{config.name}-cnn"
    return config.replace(cbam=False, widths=widths, name=name)


def count_layers(config: ModelConfig) -> dict[str, int]:
    """Weight layers (convolutions and linear layers) of `GACNN(config)`.

    Keys: `main_path` (stem + block convolutions + head linear, the usual ResNet depth), `shortcut`
    (1×1 projections), `cbam` (per CBAM: two MLP linears and one spatial conv), `conv`, `linear`,
    `total`. For `paper` the main path is 1 + 2·24 + 1 = 50 (the paper says "52-layer").
    """
    n_blocks = sum(config.blocks)
    shortcut, c_in = 0, config.widths[0]
    for c_out, stride in zip(config.widths, config.strides):
        shortcut += int(stride != 1 or c_in != c_out)
        c_in = c_out
    cbam_conv, cbam_linear = (n_blocks, 2 * n_blocks) if config.cbam else (0, 0)
    conv = 1 + 2 * n_blocks + shortcut + cbam_conv
    linear = 1 + cbam_linear
    return {
        "main_path": 1 + 2 * n_blocks + 1,
        "shortcut": shortcut,
        "cbam": cbam_conv + cbam_linear,
        "conv": conv,
        "linear": linear,
        "total": conv + linear,
    }


def count_params(model_or_config: nnx.Module | ModelConfig) -> int:
    """Trainable parameter count of a built model, or of a config via `nnx.eval_shape` (no memory)."""
    model = (
        abstract_model(model_or_config)
        if isinstance(model_or_config, ModelConfig)
        else model_or_config
    )
    params = nnx.state(model, nnx.Param)
    return int(sum(math.prod(x.shape) for x in jax.tree.leaves(params)))


def count_macs(config: ModelConfig) -> int:
    """Multiply-accumulates of one forward pass on one 24×24 patch (convolutions and linears)."""
    size, width = PATCH_SIZE, config.widths[0]
    macs = size * size * 9 * config.in_channels * width  # stem
    c_in = width
    for c_out, n_blocks, stride in zip(config.widths, config.blocks, config.strides):
        for i in range(n_blocks):
            s = stride if i == 0 else 1
            out = -(-size // s)
            macs += out * out * 9 * (c_in * c_out + c_out * c_out)
            if s != 1 or c_in != c_out:
                macs += out * out * c_in * c_out
            if config.cbam:
                hidden = max(1, c_out // config.reduction)
                macs += 2 * 2 * c_out * hidden + out * out * 2 * config.spatial_kernel**2
            size, c_in = out, c_out
    return macs + c_in


def describe(config: ModelConfig, *, file=None) -> str:
    """One line per model (the config and its CNN twin): parameters, layers, widths; printed and returned."""
    lines = []
    for cfg in (config, cnn_config(config)) if config.cbam else (config,):
        layers = count_layers(cfg)
        lines.append(
            f"{cfg.name:>14s} {'GA-CNN' if cfg.cbam else 'CNN':>6s}  "
            f"params {count_params_analytic(cfg):>11,d}  "
            f"GFLOP/patch {2e-9 * count_macs(cfg):5.2f}  "
            f"layers {layers['total']:>3d} (main path {layers['main_path']}, "
            f"shortcut {layers['shortcut']}, cbam {layers['cbam']})  "
            f"widths {'/'.join(map(str, cfg.widths))}  blocks {list(cfg.blocks)}  "
            f"in {cfg.channels}  {cfg.dtype}"
        )
    text = "\n".join(lines)
    print(text, file=file)
    return text


# ----------------------------------------------------------------------------------------------
# Modules. Every `__call__` takes `train` explicitly (BN batch statistics and dropout on), so a
# jitted function's mode is a static argument rather than mutable module state.


def _normal_init(gain: float):
    """N(0, gain / fan_in) kernels: He (gain 2, PyTorch's `kaiming_normal_`) or LeCun (gain 1).

    The key is either a JAX key (under `nnx.eval_shape`, traced only) or a NumPy generator from
    `_HostKeys`: drawing ~100 kernels on the host takes milliseconds where XLA on CPU takes seconds
    to compile the random-number kernels.
    """

    def init(key, shape, dtype=jnp.float32):
        std = math.sqrt(gain / math.prod(shape[:-1]))
        if isinstance(key, np.random.Generator):
            return jnp.asarray(
                key.standard_normal(shape, dtype=np.float32) * np.float32(std), dtype
            )
        return jax.random.normal(key, shape, dtype) * std

    return init


_he_normal, _lecun_normal = _normal_init(2.0), _normal_init(1.0)


def _conv(c_in: int, c_out: int, kernel: int, stride: int, config: ModelConfig, rngs: nnx.Rngs):
    return nnx.Conv(
        c_in,
        c_out,
        (kernel, kernel),
        strides=stride,
        padding="SAME",
        use_bias=config.fold_bn,
        dtype=config.compute_dtype,
        kernel_init=_he_normal,
        rngs=rngs,
    )


class _Folded(nnx.Module):
    """A BatchNorm folded into the convolution before it: the identity."""

    def __call__(self, x: jax.Array, use_running_average: bool = True) -> jax.Array:
        return x


def _bn(c: int, config: ModelConfig, rngs: nnx.Rngs, zero_scale: bool = False):
    if config.fold_bn:
        return _Folded()
    return nnx.BatchNorm(
        c,
        momentum=config.bn_momentum,
        epsilon=1e-5,
        dtype=config.compute_dtype,
        scale_init=nnx.initializers.zeros if zero_scale else nnx.initializers.ones,
        rngs=rngs,
    )


class ChannelGate(nnx.Module):
    """CBAM channel attention: σ(MLP(avgpool F) + MLP(maxpool F)), a shared MLP C → C/r → C."""

    def __init__(self, c: int, config: ModelConfig, *, rngs: nnx.Rngs):
        hidden = max(1, c // config.reduction)
        self.fc1 = nnx.Linear(
            c, hidden, dtype=config.compute_dtype, kernel_init=_he_normal, rngs=rngs
        )
        self.fc2 = nnx.Linear(
            hidden, c, dtype=config.compute_dtype, kernel_init=_lecun_normal, rngs=rngs
        )

    def __call__(self, x: jax.Array) -> jax.Array:
        """x: (B, H, W, C) → gate (B, C) in (0, 1)."""
        pooled = jnp.stack([x.mean(axis=(1, 2)), x.max(axis=(1, 2))])  # (2, B, C)
        logits = self.fc2(jax.nn.relu(self.fc1(pooled))).sum(axis=0)
        return jax.nn.sigmoid(_widened(logits))


class SpatialGate(nnx.Module):
    """CBAM spatial attention: σ(BN(conv7×7([max_c F, mean_c F])))."""

    def __init__(self, config: ModelConfig, *, rngs: nnx.Rngs):
        self.conv = _conv(2, 1, config.spatial_kernel, 1, config, rngs)
        self.bn = _bn(1, config, rngs)

    def __call__(self, x: jax.Array, train: bool) -> jax.Array:
        """x: (B, H, W, C) → gate (B, H, W) in (0, 1)."""
        pooled = jnp.stack([x.max(axis=-1), x.mean(axis=-1)], axis=-1)
        logits = self.bn(self.conv(pooled), use_running_average=not train)
        return jax.nn.sigmoid(_widened(logits[..., 0]))


class CBAM(nnx.Module):
    """Channel gate, then spatial gate on the channel-refined features (Woo et al., sequential)."""

    def __init__(self, c: int, config: ModelConfig, *, rngs: nnx.Rngs):
        self.channel = ChannelGate(c, config, rngs=rngs)
        self.spatial = SpatialGate(config, rngs=rngs)

    def __call__(self, x: jax.Array, train: bool) -> tuple[jax.Array, dict[str, jax.Array]]:
        channel = self.channel(x)
        x = x * channel[:, None, None, :].astype(x.dtype)
        spatial = self.spatial(x, train)
        x = x * spatial[..., None].astype(x.dtype)
        return x, {"channel": channel, "spatial": spatial}


class BasicBlock(nnx.Module):
    """Two 3×3 conv + BN with LeakyReLU, optional CBAM before the residual add."""

    def __init__(self, c_in: int, c_out: int, stride: int, config: ModelConfig, *, rngs: nnx.Rngs):
        self.slope = config.negative_slope
        self.conv1 = _conv(c_in, c_out, 3, stride, config, rngs)
        self.bn1 = _bn(c_out, config, rngs)
        self.conv2 = _conv(c_out, c_out, 3, 1, config, rngs)
        self.bn2 = _bn(c_out, config, rngs, zero_scale=config.zero_init_residual)
        self.cbam = CBAM(c_out, config, rngs=rngs) if config.cbam else None
        if stride != 1 or c_in != c_out:
            self.proj = _conv(c_in, c_out, 1, stride, config, rngs)
            self.proj_bn = _bn(c_out, config, rngs)
        else:
            self.proj = self.proj_bn = None

    def __call__(self, x: jax.Array, train: bool) -> tuple[jax.Array, dict[str, jax.Array] | None]:
        out = nnx.leaky_relu(self.bn1(self.conv1(x), use_running_average=not train), self.slope)
        out = self.bn2(self.conv2(out), use_running_average=not train)
        gates = None
        if self.cbam is not None:
            out, gates = self.cbam(out, train)
        if self.proj is not None:
            x = self.proj_bn(self.proj(x), use_running_average=not train)
        return nnx.leaky_relu(out + x, self.slope), gates


class GACNN(nnx.Module):
    """GA-CNN (or plain CNN when `config.cbam` is False): patches → predicted quality q̂.

    Call as `model(patches, train=False, rngs=None, return_features=False)`:
      patches: (B, 3, 24, 24) x, y, z channels in the gripper frame [m], NCHW as stored.
      train: BatchNorm on batch statistics (updating the running averages) and dropout on.
      rngs: dropout randomness when `train` (an `nnx.Rngs`, or a key); required then.
      return_features: also return a dict with the feature maps `stem`, `stage1` … `stage4`
        ((B, H, W, C), channels-last) and `gates`: a list per stage of a list per block of
        `{"channel": (B, C), "spatial": (B, H, W)}` CBAM gates in (0, 1) (empty lists for the CNN).
    Returns q̂: (B,) float32 in (0, 1).
    """

    def __init__(self, config: ModelConfig, *, rngs: nnx.Rngs):
        self.config = config
        self.channel_index = tuple(_CHANNEL_INDEX[c] for c in config.channels)
        width = config.widths[0]
        self.stem = _conv(config.in_channels, width, 3, 1, config, rngs)
        self.stem_bn = _bn(width, config, rngs)
        stages, c_in = [], width
        for c_out, n_blocks, stride in zip(config.widths, config.blocks, config.strides):
            blocks = [
                BasicBlock(
                    c_in if i == 0 else c_out, c_out, stride if i == 0 else 1, config, rngs=rngs
                )
                for i in range(n_blocks)
            ]
            stages.append(nnx.List(blocks))
            c_in = c_out
        self.stages = nnx.List(stages)
        self.dropout = nnx.Dropout(config.dropout)
        self.head = nnx.Linear(
            c_in, 1, dtype=config.compute_dtype, kernel_init=_lecun_normal, rngs=rngs
        )

    def inputs(self, patches: jax.Array) -> jax.Array:
        """(B, 3, 24, 24) NCHW patches [m] → (B, 24, 24, in_channels) scaled, in the compute dtype."""
        if patches.ndim != 4 or patches.shape[1] != 3:
            raise ValueError(f"patches must be (B, 3, H, W) x/y/z channels, got {patches.shape}")
        x = jnp.transpose(patches[:, self.channel_index, :, :], (0, 2, 3, 1))
        return (x * self.config.input_scale).astype(self.config.compute_dtype)

    def backbone(self, patches: jax.Array, train: bool = False) -> dict[str, Any]:
        """Feature maps and CBAM gates (see the class docstring, `return_features`)."""
        slope = self.config.negative_slope
        x = self.stem_bn(self.stem(self.inputs(patches)), use_running_average=not train)
        x = nnx.leaky_relu(x, slope)
        features: dict[str, Any] = {"stem": x, "gates": []}
        for i, stage in enumerate(self.stages):
            stage_gates = []
            for block in stage:
                x, gates = block(x, train)
                if gates is not None:
                    stage_gates.append(gates)
            features[f"stage{i + 1}"] = x
            features["gates"].append(stage_gates)
        features["last"] = x
        return features

    def head_logit(
        self, features: jax.Array, train: bool = False, rngs: nnx.Rngs | jax.Array | None = None
    ) -> jax.Array:
        """Last feature map (B, h, w, C) → logit (B,) float32, float64 for a float64 model
        (dropout, average pool, linear)."""
        x = self.dropout(features, deterministic=not train, rngs=rngs)
        return _widened(self.head(x.mean(axis=(1, 2)))[:, 0])

    def __call__(
        self,
        patches: jax.Array,
        *,
        train: bool = False,
        rngs: nnx.Rngs | jax.Array | None = None,
        return_features: bool = False,
    ):
        features = self.backbone(patches, train)
        q = jax.nn.sigmoid(self.head_logit(features["last"], train, rngs))
        return (q, features) if return_features else q


class _HostKeys:
    """Stands in for `nnx.Rngs` at construction: one NumPy generator per parameter, from the seed."""

    def __init__(self, seed: int):
        self.seed, self.count = int(seed), 0

    def params(self) -> np.random.Generator:
        self.count += 1
        return np.random.default_rng([self.seed, self.count])


class _AbstractKeys:
    """Stands in for `nnx.Rngs` under `nnx.eval_shape`, where only shapes matter.

    `nnx.Rngs` bumps a traced counter per key, and each bump under tracing formats an error message
    (jax's `Tracer.sharding` probe), ~3× the whole build; a Python counter is free.
    """

    def __init__(self, seed: int):
        self.key, self.count = jax.random.key(seed), 0

    def params(self) -> jax.Array:
        self.count += 1
        return jax.random.fold_in(self.key, self.count)


def create_model(config: ModelConfig, seed: int = 0) -> GACNN:
    """A freshly initialised model (float32 parameters), the same for the same seed.

    Kernels are He/LeCun normal drawn on the host (`_normal_init`); BatchNorm scales 1 (0 for each
    block's last BN with `zero_init_residual`), biases 0.
    """
    return GACNN(config, rngs=_HostKeys(seed))  # type: ignore[arg-type]


def abstract_model(config: ModelConfig) -> GACNN:
    """The model with `jax.ShapeDtypeStruct` leaves (`nnx.eval_shape`): shapes and counts, no memory.

    ~1 s for `paper` on 2 CPU cores.
    """
    return nnx.eval_shape(lambda: GACNN(config, rngs=_AbstractKeys(0)))  # type: ignore[arg-type]


def _conv_bn_pairs(model: GACNN):
    """Every (convolution, BatchNorm after it) of the model, in a fixed order."""
    yield model.stem, model.stem_bn
    for stage in model.stages:
        for block in stage:
            yield block.conv1, block.bn1
            yield block.conv2, block.bn2
            if block.proj is not None:
                yield block.proj, block.proj_bn
            if block.cbam is not None:
                yield block.cbam.spatial.conv, block.cbam.spatial.bn


def fold_batchnorm(model: GACNN) -> GACNN:
    """The eval-mode model with each BatchNorm folded into its convolution (`fold_bn=True`).

    BN(conv(x; W)) = conv(x; W·s) + (β − μ·s) with s = γ / √(σ² + ε) per output channel, so the
    folded model predicts what `model(x, train=False)` does (to float rounding) with one pass over
    each feature map fewer. For inference only: the running statistics are baked in.
    """
    if model.config.fold_bn:
        return model
    folded = GACNN(model.config.replace(fold_bn=True), rngs=_HostKeys(0))  # type: ignore[arg-type]
    for (conv, bn), (new_conv, _) in zip(_conv_bn_pairs(model), _conv_bn_pairs(folded)):
        scale = bn.scale[...] * jax.lax.rsqrt(bn.var[...] + bn.epsilon)
        new_conv.kernel[...] = conv.kernel[...] * scale
        new_conv.bias[...] = bn.bias[...] - bn.mean[...] * scale
    for name in ("head",):
        getattr(folded, name).kernel[...] = getattr(model, name).kernel[...]
        getattr(folded, name).bias[...] = getattr(model, name).bias[...]
    for stage, new_stage in zip(model.stages, folded.stages):
        for block, new_block in zip(stage, new_stage):
            if block.cbam is not None:
                for fc in ("fc1", "fc2"):
                    old, new = getattr(block.cbam.channel, fc), getattr(new_block.cbam.channel, fc)
                    new.kernel[...] = old.kernel[...]
                    new.bias[...] = old.bias[...]
    return folded


def class_activation_map(model: GACNN, patches: jax.Array) -> jax.Array:
    """Grad-CAM on the last stage, bilinearly upsampled to the patch size and scaled to [0, 1].

    With the global-average-pool + linear head, the gradient of the logit w.r.t. the last feature
    map is the head weight / (h·w) at every cell, so this Grad-CAM equals the CAM of Zhou et al.
    (the paper's [55], Fig. 9): ReLU(Σ_c w_c A_c), up to the per-patch normalisation. Eval mode.

    patches: (B, 3, 24, 24). Returns (B, 24, 24) float32; an all-zero map stays zero.
    """
    patches = jnp.asarray(patches)
    last = model.backbone(patches, train=False)["last"]
    grads = jax.grad(lambda a: model.head_logit(a, train=False).sum())(last)
    weights = grads.astype(jnp.float32).mean(axis=(1, 2))  # (B, C) Grad-CAM α_c
    cam = jax.nn.relu(jnp.einsum("bhwc,bc->bhw", last.astype(jnp.float32), weights))
    height, width = patches.shape[2:]
    cam = jax.image.resize(cam, (cam.shape[0], height, width), method="bilinear")
    cam = jnp.maximum(cam, 0.0)
    peak = cam.max(axis=(1, 2), keepdims=True)
    return jnp.where(peak > 0, cam / jnp.where(peak > 0, peak, 1.0), 0.0)

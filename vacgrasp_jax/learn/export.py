"""The trained GA-CNN or CNN as an ONNX file, for running without JAX (a robot's computer).

`export_onnx(predictor, path)` writes the eval-mode network (BatchNorm on its running statistics,
dropout off): input `patches` (B, 3, 24, 24) float32 with a dynamic batch B, output `q_hat` (B,)
float32 in (0, 1), the same q̂ as `Predictor.predict` to ~1e-7 (`check_onnx` measures it).
`vacgrasp_jax.learn.onnx_predictor.OnnxPredictor` runs the file with ONNX Runtime on NumPy patches.

The graph is written layer by layer from the NNX modules (`onnx.helper`, opset 17) rather than
traced by jax2onnx: installing jax2onnx 0.13 to 0.17.1 (0.17.1 converts this network under jax
0.10) takes orbax-checkpoint back below 0.11.37 (this package reads its checkpoints with 0.12)
and brings ~28 packages (Equinox, dm-pix, huggingface-hub, netron, orbax-export, …), where this
needs `onnx` alone.
The price is that this module mirrors `models.GACNN`'s forward pass: it refuses modules it does not
know, and the tests hold it to `Predictor.predict` at 1e-5 on non-trivial BatchNorm statistics.
Layers stay NCHW, ONNX's native layout, so the graph has no transposes.

Needs the `onnx` extra (`pip install 'vacgrasp_jax[onnx]'`): `onnx` to write, `onnxruntime` to run.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
from flax import nnx

from vacgrasp_jax.errors import VacgraspError
from vacgrasp_jax.files import atomic_write_bytes
from vacgrasp_jax.learn.checkpoint import Predictor
from vacgrasp_jax.learn.models import (
    CBAM,
    GACNN,
    PATCH_SIZE,
    BasicBlock,
    ChannelGate,
    SpatialGate,
    _Folded,
)
from vacgrasp_jax.learn.onnx_predictor import (
    FORMAT_VERSION,
    INPUT_NAME,
    METADATA_PREFIX,
    OUTPUT_NAME,
    OnnxPredictor,
)

OPSET = 17  # ONNX 1.12 (2022): runtimes years old load it; nothing here needs a newer one
EXTRA_HINT = "pip install 'vacgrasp_jax[onnx]' (in a checkout: pip install -e '.[onnx]')"


# The `ModelConfig` fields whose meaning `onnx_graph` mirrors. A field added to the model later is
# refused until someone checks this exporter against it (and the tests against every preset).
MIRRORED_FIELDS = frozenset(
    "name widths blocks strides cbam channels input_scale dtype reduction spatial_kernel dropout "
    "negative_slope bn_momentum zero_init_residual fold_bn".split()
)


class ExportError(VacgraspError, ValueError):
    """The model cannot be exported, the extra is missing, or the file cannot be written."""


def require_onnx() -> Any:
    """The `onnx` module, or an `ExportError` saying how to install the extra."""
    try:
        import onnx
    except ImportError:
        raise ExportError(f"ONNX export needs the onnx extra: {EXTRA_HINT}") from None
    return onnx


def _array(variable: nnx.Variable) -> np.ndarray:
    return np.asarray(variable[...], dtype=np.float32)


def _same_pads(size: int, kernel: int, stride: int) -> tuple[list[int], int]:
    """XLA's "SAME" padding as ONNX `pads` for one spatial axis (extra cell at the end), and the
    output size: out = ⌈size / stride⌉, total = max((out − 1)·stride + kernel − size, 0)."""
    out = -(-size // stride)
    total = max((out - 1) * stride + kernel - size, 0)
    return [total // 2, total - total // 2], out


class _Graph:
    """Nodes and initializers of one ONNX graph, named in order (`conv_3`, `bn_3`, …)."""

    def __init__(self, onnx):
        self.onnx, self.helper = onnx, onnx.helper
        self.nodes: list[Any] = []
        self.initializers: list[Any] = []
        self.count = 0

    def const(self, hint: str, value: np.ndarray) -> str:
        self.count += 1
        name = f"{hint}_{self.count}"
        self.initializers.append(self.onnx.numpy_helper.from_array(np.asarray(value), name))
        return name

    def op(self, op_type: str, inputs: list[str], **attributes: Any) -> str:
        self.count += 1
        name = f"{op_type.lower()}_{self.count}"
        self.nodes.append(self.helper.make_node(op_type, inputs, [name], name=name, **attributes))
        return name

    def conv(self, conv: nnx.Conv, x: str, size: int) -> tuple[str, int]:
        """nnx.Conv (HWIO kernel, "SAME", no dilation or groups) on NCHW `x` of side `size`."""
        kernel = _array(conv.kernel)  # (kh, kw, c_in, c_out)
        strides = tuple(np.broadcast_to(np.asarray(conv.strides), (2,)).tolist())
        dilation = np.asarray(conv.kernel_dilation if conv.kernel_dilation is not None else 1)
        input_dilation = np.asarray(conv.input_dilation if conv.input_dilation is not None else 1)
        if (
            conv.padding != "SAME"
            or conv.feature_group_count != 1
            or np.any(dilation != 1)
            or np.any(input_dilation != 1)
            or strides[0] != strides[1]
            or kernel.shape[0] != kernel.shape[1]
        ):
            raise ExportError(
                f"cannot export {type(conv).__name__}(padding={conv.padding!r}, strides={conv.strides}, "
                f"groups={conv.feature_group_count}): only square 'SAME' convolutions are supported"
            )
        pads, out = _same_pads(size, kernel.shape[0], strides[0])
        inputs = [x, self.const("w", np.transpose(kernel, (3, 2, 0, 1)))]  # → OIHW
        if conv.bias is not None:
            inputs.append(self.const("b", _array(conv.bias)))
        y = self.op(
            "Conv",
            inputs,
            kernel_shape=list(kernel.shape[:2]),
            strides=list(strides),
            pads=[pads[0], pads[0], pads[1], pads[1]],  # (h_begin, w_begin, h_end, w_end)
        )
        return y, out

    def batch_norm(self, bn: nnx.BatchNorm | _Folded, x: str) -> str:
        """Eval-mode BatchNorm: (x − mean) / √(var + ε) · scale + bias on the running statistics
        (nothing where it is folded into the convolution before it, `models.fold_batchnorm`)."""
        if isinstance(bn, _Folded):
            return x
        if bn.scale is None or bn.bias is None:
            raise ExportError("cannot export a BatchNorm without scale and bias")
        channels = _array(bn.mean).shape[0]
        names = [
            self.const(hint, value)
            for hint, value in (
                ("bn_scale", _array(bn.scale).reshape(channels)),
                ("bn_bias", _array(bn.bias).reshape(channels)),
                ("bn_mean", _array(bn.mean)),
                ("bn_var", _array(bn.var)),
            )
        ]
        return self.op("BatchNormalization", [x, *names], epsilon=float(bn.epsilon))

    def dense_1x1(self, linear: nnx.Linear, x: str) -> str:
        """nnx.Linear on (B, C, 1, 1) as a 1×1 convolution (no reshapes around the CBAM MLP)."""
        kernel = _array(linear.kernel)  # (in, out)
        inputs = [x, self.const("w", kernel.T[:, :, None, None])]
        if linear.bias is not None:
            inputs.append(self.const("b", _array(linear.bias)))
        return self.op("Conv", inputs, kernel_shape=[1, 1])


def _block(graph: _Graph, block: BasicBlock, x: str, size: int, slope: float) -> tuple[str, int]:
    """`BasicBlock.__call__` in eval mode: conv-BN-LeakyReLU, conv-BN, CBAM, shortcut, add."""
    out, out_size = graph.conv(block.conv1, x, size)
    out = graph.op("LeakyRelu", [graph.batch_norm(block.bn1, out)], alpha=slope)
    out, _ = graph.conv(block.conv2, out, out_size)
    out = graph.batch_norm(block.bn2, out)
    if block.cbam is not None:
        # Channel gate σ(MLP(avg) + MLP(max)), the MLP shared (its fc2 bias counted twice, as in
        # `ChannelGate`); then the spatial gate σ(BN(conv7×7([max_c, mean_c]))) on the result.
        gate = block.cbam.channel
        branches = [
            graph.dense_1x1(gate.fc2, graph.op("Relu", [graph.dense_1x1(gate.fc1, pooled)]))
            for pooled in (graph.op("GlobalAveragePool", [out]), graph.op("GlobalMaxPool", [out]))
        ]
        out = graph.op("Mul", [out, graph.op("Sigmoid", [graph.op("Add", branches)])])
        spatial = block.cbam.spatial
        pooled = graph.op(
            "Concat",
            [
                graph.op("ReduceMax", [out], axes=[1], keepdims=1),
                graph.op("ReduceMean", [out], axes=[1], keepdims=1),
            ],
            axis=1,
        )
        logits, _ = graph.conv(spatial.conv, pooled, out_size)
        logits = graph.batch_norm(spatial.bn, logits)
        out = graph.op("Mul", [out, graph.op("Sigmoid", [logits])])
    if block.proj is not None:
        shortcut, _ = graph.conv(block.proj, x, size)
        x = graph.batch_norm(block.proj_bn, shortcut)
    return graph.op("LeakyRelu", [graph.op("Add", [out, x])], alpha=slope), out_size


def _known_modules(model: GACNN) -> None:
    """Refuse any module this exporter does not mirror (a model changed after this was written)."""
    known = (GACNN, BasicBlock, CBAM, ChannelGate, SpatialGate, nnx.Conv, nnx.BatchNorm, _Folded)
    known = (*known, nnx.Linear)
    known = (*known, nnx.Dropout, nnx.List)
    for path, node in nnx.iter_graph(model):
        if isinstance(node, nnx.Module) and not isinstance(node, known):
            where = ".".join(str(p) for p in path) or "model"
            raise ExportError(f"cannot export {where}: {type(node).__name__} is not supported")


def onnx_graph(model: GACNN, metadata: dict[str, str] | None = None, opset: int = OPSET):
    """The eval-mode `model` as an `onnx.ModelProto` (checked by `onnx.checker`).

    model: a `GACNN` (GA-CNN or CNN) of any preset; its parameters and BatchNorm running statistics
      become float32 initializers, whatever its compute dtype.
    metadata: extra `metadata_props` (string values), beside the model config and format version.
    """
    onnx = require_onnx()
    if not isinstance(model, GACNN):
        raise ExportError(f"expected a GACNN model, got {type(model).__name__}")
    _known_modules(model)
    new_fields = sorted({f.name for f in dataclasses.fields(model.config)} - MIRRORED_FIELDS)
    if new_fields:
        raise ExportError(
            f"ModelConfig fields {new_fields} are new to the ONNX exporter: check that "
            "vacgrasp_jax/learn/export.py mirrors them, then add them to MIRRORED_FIELDS"
        )
    config, helper = model.config, onnx.helper
    graph = _Graph(onnx)
    x = INPUT_NAME
    if tuple(model.channel_index) != (0, 1, 2):
        x = graph.op(
            "Gather", [x, graph.const("channels", np.asarray(model.channel_index))], axis=1
        )
    x = graph.op("Mul", [x, graph.const("input_scale", np.float32(config.input_scale))])
    x, size = graph.conv(model.stem, x, PATCH_SIZE)
    x = graph.op("LeakyRelu", [graph.batch_norm(model.stem_bn, x)], alpha=config.negative_slope)
    for stage in model.stages:
        for block in stage:
            x, size = _block(graph, block, x, size, config.negative_slope)
    # Head: dropout is the identity in eval mode; average pool, linear, sigmoid, (B, 1) → (B,).
    pooled = graph.op("Flatten", [graph.op("GlobalAveragePool", [x])], axis=1)
    kernel, bias = _array(model.head.kernel), _array(model.head.bias)
    logit = graph.op("Gemm", [pooled, graph.const("head_w", kernel), graph.const("head_b", bias)])
    q = graph.op("Sigmoid", [logit])
    graph.nodes.append(
        helper.make_node(
            "Reshape", [q, graph.const("flat", np.asarray([-1], np.int64))], [OUTPUT_NAME]
        )
    )
    float32 = onnx.TensorProto.FLOAT
    proto = helper.make_model(
        helper.make_graph(
            graph.nodes,
            f"vacgrasp_{config.name}",
            [helper.make_tensor_value_info(INPUT_NAME, float32, ["B", 3, PATCH_SIZE, PATCH_SIZE])],
            [helper.make_tensor_value_info(OUTPUT_NAME, float32, ["B"])],
            graph.initializers,
        ),
        opset_imports=[helper.make_opsetid("", opset)],
        producer_name="vacgrasp_jax",
        doc_string=(
            f"{'GA-CNN' if config.cbam else 'CNN'} grasp quality: {INPUT_NAME} (B, 3, 24, 24) "
            f"float32, x/y/z in the gripper frame [m] -> {OUTPUT_NAME} (B,) in (0, 1)"
        ),
    )
    proto.ir_version = min(proto.ir_version, 8)  # the IR of opset 17: older runtimes load it
    props = {
        "format_version": str(FORMAT_VERSION),
        "model_config": json.dumps(config.to_dict(), sort_keys=True),
        **(metadata or {}),
    }
    helper.set_model_props(proto, {f"{METADATA_PREFIX}{k}": str(v) for k, v in props.items()})
    onnx.checker.check_model(proto)
    return proto


def export_onnx(source: Predictor | GACNN, path: str | Path, *, opset: int = OPSET) -> Path:
    """Write `source`'s eval-mode network to `path` as ONNX (atomically) and return the path.

    source: a `Predictor` (`checkpoint.load_model`; its step, train config and checkpoint record are
      stored as metadata) or a bare `GACNN` (e.g. `models.create_model`, for timing).
    Raises `ExportError` (one line) when the extra is missing, the model holds modules this
    exporter does not know, or the file cannot be written.
    """
    if isinstance(source, Predictor):
        metadata = {
            "step": str(source.step),
            "train_config": json.dumps(source.train_config, sort_keys=True, default=str),
            "checkpoint_meta": json.dumps(source.meta, sort_keys=True, default=str),
        }
        model = source.model
    else:
        metadata, model = {}, source
    proto = onnx_graph(model, metadata, opset)
    path = Path(path)
    try:
        atomic_write_bytes(path, proto.SerializeToString())
    except OSError as error:
        raise ExportError(f"{path}: cannot write ({error.strerror or error})") from None
    return path


def check_patches(n: int, seed: int = 0) -> np.ndarray:
    """(n, 3, 24, 24) float32 test patches: tilted, curved planes in the pad's footprint [m].

    x, y: the cell centres over ±25 mm; z: a random tilt and curvature plus 1 mm noise, clipped to the
    band ±25 mm — inputs in the range a network sees, for comparing two runtimes.
    """
    rng = np.random.default_rng(seed)
    u = np.linspace(-0.025, 0.025, PATCH_SIZE, dtype=np.float32)
    x, y = np.meshgrid(u, u, indexing="xy")
    tilt = rng.uniform(-0.6, 0.6, (n, 2, 1, 1)).astype(np.float32)
    bend = rng.uniform(-15.0, 15.0, (n, 1, 1)).astype(np.float32)
    z = tilt[:, 0] * x + tilt[:, 1] * y + bend * (x**2 + y**2)
    z = z + 0.001 * rng.standard_normal(z.shape).astype(np.float32)
    z = np.clip(z, -0.025, 0.025)
    xy = np.broadcast_to(np.stack([x, y]), (n, 2, PATCH_SIZE, PATCH_SIZE))
    return np.concatenate([xy, z[:, None]], axis=1).astype(np.float32)


def check_onnx(predictor: Predictor, path: str | Path, patches: np.ndarray | None = None) -> float:
    """max |q̂_ONNX − q̂_JAX| over `patches` (default: 32 `check_patches`), ONNX Runtime vs JAX."""
    patches = check_patches(32) if patches is None else np.asarray(patches, np.float32)
    onnx_q = OnnxPredictor(path).predict(patches)
    jax_q = np.asarray(predictor.predict(patches))
    return float(np.max(np.abs(onnx_q - jax_q))) if len(patches) else 0.0

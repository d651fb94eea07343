"""Run an exported GA-CNN / CNN (`vacgrasp export`) with ONNX Runtime on NumPy patches, no JAX.

This file imports only NumPy and ONNX Runtime, and nothing from the package, so a robot-side
program can copy it alone and `pip install onnxruntime numpy`:

    from onnx_predictor import OnnxPredictor
    predictor = OnnxPredictor("gacnn.onnx", threads=2)
    q_hat = predictor.predict(patches)          # (B, 3, 24, 24) float32 -> (B,) float32

ONNX Runtime's CPU speed depends mostly on two session options, both set here: the intra-op
thread count (`threads`; ONNX Runtime's default, 0, takes one thread per physical core, which
oversubscribes a machine shared with other work) and the graph optimisation level: "basic" folds
constants and each BatchNorm into its convolution, "extended" also fuses the activations into the
convolutions, "all" (the default) also moves convolutions to the blocked NCHWc layout. Idle
intra-op threads spin-wait for work unless `spinning=False`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

INPUT_NAME = "patches"
OUTPUT_NAME = "q_hat"
METADATA_PREFIX = "vacgrasp."
FORMAT_VERSION = 1
PATCH_SHAPE = (3, 24, 24)
OPTIMIZATION_LEVELS = ("disable", "basic", "extended", "all")


try:  # the file runs without the package too (copied to a robot): then the base is Exception
    from vacgrasp_jax.errors import VacgraspError
except ImportError:  # pragma: no cover

    class VacgraspError(Exception):
        """Stands in for `vacgrasp_jax.errors.VacgraspError`."""


class OnnxModelError(VacgraspError, ValueError):
    """The ONNX file is missing, unreadable, or not a network exported by `vacgrasp export`."""


def _one_line(error: BaseException) -> str:
    lines = str(error).strip().splitlines()
    return lines[0][:200] if lines else type(error).__name__


class OnnxPredictor:
    """An exported network in an ONNX Runtime session, with `Predictor.predict`'s signature.

    Attributes:
      path: the ONNX file.
      model_config: the architecture as saved by the exporter (a dict of `ModelConfig` fields).
      step: the training step of the exported checkpoint (None for an untrained model).
      metadata: every `vacgrasp.*` metadata entry of the file, as strings.
      session: the `onnxruntime.InferenceSession`.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        threads: int | None = None,
        optimization: str = "all",
        spinning: bool = True,
        providers: list[str] | None = None,
    ):
        """Open `path`.

        threads: intra-op threads (None: ONNX Runtime's default, one per physical core).
        optimization: graph optimisation level, one of "disable", "basic", "extended", "all".
        spinning: let idle intra-op threads spin-wait for the next task (ONNX Runtime's default);
          False frees the cores between calls, for a CPU shared with other work.
        providers: execution providers (default: the CPU).
        """
        try:
            import onnxruntime as ort
        except ImportError:
            raise OnnxModelError(
                "running an ONNX model needs onnxruntime: pip install onnxruntime "
                "(or the package's extra: pip install 'vacgrasp_jax[onnx]')"
            ) from None
        if optimization not in OPTIMIZATION_LEVELS:
            raise ValueError(
                f"optimization must be one of {OPTIMIZATION_LEVELS}, got {optimization!r}"
            )
        if threads is not None and threads < 1:
            raise ValueError(f"threads must be a positive integer, got {threads}")
        self.path = Path(path)
        if not self.path.is_file():
            raise OnnxModelError(f"{self.path}: no such ONNX file")
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads or 0
        options.inter_op_num_threads = 1  # one chain of layers: nothing to run side by side
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.add_session_config_entry(
            "session.intra_op.allow_spinning", "1" if spinning else "0"
        )
        options.graph_optimization_level = {
            "disable": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
            "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
            "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
            "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
        }[optimization]
        options.log_severity_level = 3  # errors only: warnings go to stderr unasked
        try:
            self.session = ort.InferenceSession(
                str(self.path),
                sess_options=options,
                providers=providers or ["CPUExecutionProvider"],
            )
        except Exception as error:  # noqa: BLE001 (ONNX Runtime raises its own exception types)
            raise OnnxModelError(
                f"{self.path}: not a readable ONNX model ({_one_line(error)})"
            ) from None
        inputs = [(i.name, i.shape) for i in self.session.get_inputs()]
        outputs = [o.name for o in self.session.get_outputs()]
        if len(inputs) != 1 or inputs[0][0] != INPUT_NAME or outputs != [OUTPUT_NAME]:
            raise OnnxModelError(
                f"{self.path}: not a vacgrasp network (inputs {inputs}, outputs {outputs}; "
                f"expected {INPUT_NAME} -> {OUTPUT_NAME})"
            )
        props = self.session.get_modelmeta().custom_metadata_map
        self.metadata = {
            k[len(METADATA_PREFIX) :]: v for k, v in props.items() if k.startswith(METADATA_PREFIX)
        }
        version = self.metadata.get("format_version")
        if version != str(FORMAT_VERSION):
            raise OnnxModelError(
                f"{self.path}: export format {version!r}, this reader knows {FORMAT_VERSION}"
            )
        self.model_config: dict[str, Any] = json.loads(self.metadata.get("model_config", "{}"))
        self.step = int(self.metadata["step"]) if "step" in self.metadata else None
        batch = inputs[0][1][0]
        self._fixed_batch = batch if isinstance(batch, int) else None

    def predict(self, patches: np.ndarray) -> np.ndarray:
        """Predicted quality q̂: (B,) float32 for patches (B, 3, 24, 24) (or () for (3, 24, 24))."""
        patches = np.asarray(patches, dtype=np.float32)
        single = patches.ndim == 3
        batch = patches[None] if single else patches
        if batch.ndim != 4 or batch.shape[1:] != PATCH_SHAPE:
            raise ValueError(f"patches must be (B, 3, 24, 24) or (3, 24, 24), got {patches.shape}")
        if self._fixed_batch is not None and len(batch) != self._fixed_batch:
            raise ValueError(f"this file takes batches of {self._fixed_batch}, got {len(batch)}")
        (q,) = self.session.run([OUTPUT_NAME], {INPUT_NAME: np.ascontiguousarray(batch)})
        return q[0] if single else q

    __call__ = predict

    def predict_numpy(self, patches: np.ndarray, batch_size: int = 1024) -> np.ndarray:
        """q̂ for any number of patches, `batch_size` at a time (bounded memory); (N,) float32."""
        patches = np.asarray(patches, dtype=np.float32)
        if len(patches) == 0:
            return np.empty(0, np.float32)
        return np.concatenate(
            [self.predict(patches[i : i + batch_size]) for i in range(0, len(patches), batch_size)]
        )

"""Evaluation of trained GA-CNN / CNN runs on object-wise held-out grasps (paper VII-A, Figs. 8–10).

`evaluate_runs(runs, dataset_dir, out_dir)` writes a report folder:

  report.json            everything below, the paper's figures beside ours, and a `summary`
  predictions.npz        q and each network's q̂ per noise level (the arrays behind the metrics)
  fig8_<network>.png     Fig. 8: q̂ and q of the test grasps sorted by q, cubic fit of q̂ per panel
  fig9_attention.png     Fig. 9: z channel and each network's CAM on three test grasps
  attention.npz          those patches and CAMs
  fig10_quality_map.png  Fig. 10: simulated Q and each network's Q̂ over one object's top
  quality_map.npz        the maps

1. Prediction error (VII-A 1). The test grasps are the dataset's "test" split (objects never seen
   in training) with q > `min_q` (0.3, the training population, IV-H). Each network predicts them
   from the stored patches (the dataset's own camera noise σ_C), and from patches re-synthesised
   at each of `noise_levels`: the same work units recomputed with only `camera.noise_sigma`
   changed, so the scenes, cameras, grasps and labels are the same and the depth noise is the same
   normal draw (the unit's key) scaled to the new σ (common random numbers). Each re-synthesis
   checks that it reproduced the stored grasps (contact point, approach, roll) and, at the
   dataset's own σ, the stored patches bit for bit.
   Metrics: mean |q̂ − q| (`mae`), RMSE, bias, and R² = 1 − Σ(q − q̂)² / Σ(q − q̄)² (`r2`, the
   coefficient of determination of q̂ as a predictor of q). The paper fits q̂ against the rank by q
   with a polynomial and reports "R²" without saying of what; `r2_fit` is the same R² with the
   cubic fit in place of q̂ (how well the trend follows q).
2. Attention (VII-A 2, Fig. 9): Grad-CAM (`models.class_activation_map`, which equals the CAM of
   the paper's [55] for this head) of every network on the test grasps with the highest, median
   and lowest q, and the share of each CAM's mass inside Reg.V (radius r_v about the patch centre;
   the paper's claim is that the GA-CNN looks there more than the CNN).
3. Quality map (Fig. 10): one test object in its first test scene's pose on the table, a square
   grid of contact points over its top (the first hit of a vertical ray from above, exact on the
   mesh), a fixed top-down approach (SE(2), as the paper's Figs. 9–10). The simulator's q (the
   synthesis label program, `grasp_quality` on the posed mesh) against each network's q̂ from
   patches of one top-down depth image of the scene, cut by `observation.observe_grasps` (the
   synthesis camera model, window and patch code, σ = 2 mm by default). Errors are over the
   foreground cells (rays that hit the object), unsmoothed (`mae`) and after the paper's 5 × 5
   Gaussian smoothing of both maps (`mae_smoothed`).
4. Latency: median wall time of a jitted forward pass at each batch size after compilation, on
   device-resident inputs (host transfer excluded), per grasp and as patches per second.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import re
import sys
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jax.sharding import SingleDeviceSharding
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from vacgrasp_jax.data.config import SynthesisConfig, config_from_dict
from vacgrasp_jax.data.dataset import Dataset, open_dataset
from vacgrasp_jax.data.synthesis import (
    Synthesizer,
    Unit,
    UnitPlan,
    label_on_host,
    load_objects,
    plan_units,
)
from vacgrasp_jax.files import json_safe, write_json
from vacgrasp_jax.geometry import frame_from_approach, vertical_ray_heights
from vacgrasp_jax.learn.checkpoint import Predictor, load_model, predict_batched
from vacgrasp_jax.learn.models import class_activation_map, count_params
from vacgrasp_jax.types import Q_MIN, Gripper, Mesh
from vacgrasp_jax.world.camera import look_at, scene_triangles
from vacgrasp_jax.world.meshes import pose_mesh
from vacgrasp_jax.world.observation import observe_grasps
from vacgrasp_jax.world.patches import PATCH_SIZE, cell_centers

__all__ = [
    "PAPER",
    "attention_maps",
    "evaluate_runs",
    "inference_latency",
    "load_test_grasps",
    "quality_map",
    "regression_metrics",
    "resynthesize",
]

# The paper's results (VII-A, V-B; DESIGN §6), reported beside ours.
PAPER: dict[str, Any] = {
    "mae": 0.049,  # mean |q̂ − q| on held-out grasps with 0.3 < q ≤ 1 (GA-CNN)
    "mae_bound_sigma_le_4mm": 0.053,  # "≤ 0.053 when σ_P ≤ 4 mm" (VII-A 1)
    "r2": {"0.002": 0.904, "0.004": 0.893, "0.008": 0.812},  # Fig. 8, by σ_P [m]
    "map_mae": {"GA-CNN": 0.041, "CNN": 0.065},  # Fig. 10
    "ms_per_grasp": 0.27,
    "latency_device": "NVIDIA GeForce RTX 2080 Ti",
}

# Test grasps chosen for Fig. 9: the highest, median and lowest q.
_ATTENTION_PICKS = ("highest q", "median q", "lowest q")
# Forward passes run on batches of this many patches (padded), so every evaluation of a network
# shares one compiled program, the 256 latency point included.
_EVAL_BATCH = 256
# Rays per chunk of the map's top-surface cast.
_MAP_CHUNK = 64


def _stderr(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def _key(sigma: float) -> str:
    """JSON key of a noise level [m]: '0.002'."""
    return f"{sigma:g}"


def _file_name(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("._") or "network"


def _kind(predictor: Predictor) -> str:
    return "GA-CNN" if predictor.model_config.cbam else "CNN"


# ---------------------------------------------------------------------------------------------------
# Metrics.


def regression_metrics(q: np.ndarray, q_hat: np.ndarray, fit_degree: int = 3) -> dict[str, Any]:
    """Agreement of predictions q̂ with labels q (both (n,)).

    Returns n, mae = mean |q̂ − q|, rmse, bias = mean (q̂ − q), r2 = 1 − Σ(q − q̂)² / Σ(q − q̄)²,
    and r2_fit: the same with q̂ replaced by its degree-`fit_degree` polynomial fit against the rank
    of q (Fig. 8's fitted curve). R² values are None when q is constant or n ≤ fit_degree.
    """
    q = np.asarray(q, np.float64).reshape(-1)
    q_hat = np.asarray(q_hat, np.float64).reshape(-1)
    if q.shape != q_hat.shape:
        raise ValueError(f"q {q.shape} and q_hat {q_hat.shape} differ in shape")
    n = len(q)
    if n == 0:
        return {"n": 0, "mae": None, "rmse": None, "bias": None, "r2": None, "r2_fit": None}
    error = q_hat - q
    sst = float(np.sum((q - q.mean()) ** 2))
    r2 = 1.0 - float(np.sum(error**2)) / sst if sst > 0 else None
    r2_fit = None
    if sst > 0 and n > fit_degree:
        order = np.argsort(q, kind="stable")
        fitted = _rank_fit(q_hat[order], fit_degree)
        r2_fit = 1.0 - float(np.sum((q[order] - fitted) ** 2)) / sst
    return {
        "n": n,
        "mae": float(np.mean(np.abs(error))),
        "rmse": float(np.sqrt(np.mean(error**2))),
        "bias": float(np.mean(error)),
        "r2": r2,
        "r2_fit": r2_fit,
    }


def _rank_fit(values_by_rank: np.ndarray, degree: int) -> np.ndarray:
    """Polynomial fit of values against their rank index (scaled to [0, 1] for conditioning)."""
    n = len(values_by_rank)
    rank = np.linspace(0.0, 1.0, n) if n > 1 else np.zeros(1)
    if n <= degree:
        return np.asarray(values_by_rank, np.float64)
    return np.polyval(np.polyfit(rank, values_by_rank, degree), rank)


# ---------------------------------------------------------------------------------------------------
# Test grasps and their re-synthesis.


_GRASP_FIELDS = ("patch", "q", "center", "approach", "roll", "object_id", "object_pose", "index")


def load_test_grasps(
    dataset: Dataset, *, min_q: float = Q_MIN, max_grasps: int | None = None
) -> dict[str, np.ndarray]:
    """The evaluation grasps: records of `dataset` (a test split) with q > min_q.

    With `max_grasps`, whole units are taken round-robin over the test objects (chunk 0 of every
    object, then chunk 1, …) until `max_grasps` grasps are in, and the last unit is cut, so a
    capped evaluation still covers every test object.

    Returns the record fields `_GRASP_FIELDS` as (n, …) arrays plus `unit`: (n,) the unit id of
    each grasp; grasps are in unit order, records in stored order.
    """
    if not dataset.units:
        raise ValueError(f"{dataset.path}: split {dataset.split!r} has no units to evaluate")
    units = list(dataset.units)
    if max_grasps is not None:
        object_of = {}
        for unit in units:
            object_of[unit.unit] = int(dataset.load_unit(unit.unit, ("object_id",))["object_id"][0])
        chunk: dict[int, int] = {}
        ranked = []
        for unit in units:  # sorted by id: chunks of one object in order
            obj = object_of[unit.unit]
            ranked.append((chunk.get(obj, 0), obj, unit.unit, unit))
            chunk[obj] = chunk.get(obj, 0) + 1
        units = [entry[-1] for entry in sorted(ranked, key=lambda e: e[:3])]
    parts, total = [], 0
    for unit in units:
        records = dataset.load_unit(unit.unit, _GRASP_FIELDS)
        keep = records["q"] > min_q
        if not keep.any():
            continue
        part = {name: value[keep] for name, value in records.items()}
        part["unit"] = np.full(int(keep.sum()), unit.unit, np.int64)
        if max_grasps is not None and total + len(part["q"]) > max_grasps:
            part = {name: value[: max_grasps - total] for name, value in part.items()}
        parts.append(part)
        total += len(part["q"])
        if max_grasps is not None and total >= max_grasps:
            break
    if not parts:
        raise ValueError(f"{dataset.path}: no test grasps with q > {min_q}")
    grasps = {name: np.concatenate([p[name] for p in parts]) for name in parts[0]}
    order = np.lexsort((grasps["index"], grasps["unit"]))
    return {name: value[order] for name, value in grasps.items()}


def _plan(dataset: Dataset) -> tuple[SynthesisConfig, dict[str, Mesh], UnitPlan]:
    """The dataset's resolved config, meshes and planned units (`plan.get(unit_id)`; checked
    against the manifest's object list); cached per dataset folder and config."""
    names = tuple(dataset.metadata.get("objects", ()))
    return _cached_plan(str(dataset.path), json.dumps(dataset.config, sort_keys=True), names)


@functools.lru_cache(maxsize=4)
def _cached_plan(path: str, config_json: str, stored: tuple[str, ...]):
    config = config_from_dict(json.loads(config_json), source=f"{path}/config.json")
    meshes, _ = load_objects(config)
    names = list(meshes)
    if stored and names != list(stored):
        raise ValueError(
            f"{path}: the config's objects {names} are not the dataset's {list(stored)} "
            "(a mesh folder read from another working directory?)"
        )
    return config, meshes, plan_units(names, config)


def resynthesize(
    dataset: Dataset,
    grasps: Mapping[str, np.ndarray],
    noise_sigma: float,
    *,
    relabel: bool = False,
) -> dict[str, Any]:
    """Patches of the same test grasps, re-synthesised with camera noise σ_C = `noise_sigma` [m].

    The work units holding `grasps` (from `load_test_grasps`) are recomputed by
    `synthesis.Synthesizer.run` from the dataset's resolved config with only
    `camera.noise_sigma` replaced: same scenes, cameras and grasps, noise of the unit's key scaled
    to the new σ, through the very program that made the dataset (the noise level is traced, so
    no noise level compiles anew). Without `relabel` the quality labels are not recomputed (`q`
    is the stored one; the labels do not depend on the camera), which skips the QP's compile and
    work (`Synthesizer.run(label=False)`).

    Returns:
      patch: (n, 3, 24, 24) the new patches, in the order of `grasps`;
      q: (n,) the stored q, or the recomputed one with `relabel`;
      check: {grasps_match: contact point, approach and roll equal the stored ones;
        max_grasp_diff [m or rad]; patches_equal_stored (bit-identical; meaningful at the
        dataset's own σ); max_patch_change, mean_patch_change [m]; q_equal_stored (with
        `relabel`, else None); units; render_overflow: units whose render dropped faces;
        seconds}.
    """
    start = time.perf_counter()
    config, meshes, planned = _plan(dataset)
    config = dataclasses.replace(
        config, camera=dataclasses.replace(config.camera, noise_sigma=float(noise_sigma))
    )
    synth = Synthesizer(config, meshes)
    unit_ids = np.unique(grasps["unit"])
    by_object: dict[int, list[Unit]] = {}
    for unit_id in unit_ids:
        unit = planned.get(int(unit_id))
        if unit is None or unit.split != dataset.split:
            raise ValueError(
                f"{dataset.path}: unit {unit_id} is not a {dataset.split!r} unit of the "
                "dataset's config (was the dataset made with another plan?)"
            )
        by_object.setdefault(unit.object_id, []).append(unit)
    computed: dict[int, dict[str, np.ndarray]] = {}
    overflow = 0
    for object_id in sorted(by_object):
        units = by_object[object_id]
        for unit, (records, stats) in zip(units, synth.run(units, label=relabel)):
            computed[unit.unit_id] = records
            overflow += int(stats["render_overflow"] > 0)
    n = len(grasps["q"])
    patch = np.empty((n, 3, PATCH_SIZE, PATCH_SIZE), np.float32)
    fields = {k: np.empty_like(np.asarray(grasps[k])) for k in ("center", "approach", "roll", "q")}
    for i, (unit_id, index) in enumerate(zip(grasps["unit"], grasps["index"])):
        records = computed[int(unit_id)]
        patch[i] = records["patch"][index]
        for name in fields:
            fields[name][i] = records[name][index]
    grasp_diff = max(
        float(np.max(np.abs(fields[k].astype(np.float64) - grasps[k]))) if n else 0.0
        for k in ("center", "approach", "roll")
    )
    q_equal = bool(np.array_equal(fields["q"], grasps["q"])) if relabel else None
    check = {
        "grasps_match": grasp_diff <= 1e-6,
        "max_grasp_diff": grasp_diff,
        "patches_equal_stored": bool(np.array_equal(patch, grasps["patch"])),
        "max_patch_change": float(np.max(np.abs(patch - grasps["patch"]))) if n else 0.0,
        "mean_patch_change": float(np.mean(np.abs(patch - grasps["patch"]))) if n else 0.0,
        "q_equal_stored": q_equal,
        "units": len(unit_ids),
        "render_overflow": overflow,
        "seconds": time.perf_counter() - start,
    }
    q = fields["q"] if relabel else np.asarray(grasps["q"])
    return {"patch": patch, "q": q, "check": check}


# ---------------------------------------------------------------------------------------------------
# Network inference.


def _predict(predictor: Predictor, patches: np.ndarray, batch: int = _EVAL_BATCH) -> np.ndarray:
    """q̂ for any number of patches, always in padded batches of `batch` (one compile)."""
    return predict_batched(predictor.predict, patches, batch)


@functools.lru_cache(maxsize=16)
def _cam_fn(graphdef: nnx.GraphDef) -> Callable:
    """Jitted CAM per architecture (eager Grad-CAM dispatches every layer op by op)."""

    def cam(state, patches):
        return class_activation_map(nnx.merge(graphdef, state), patches)

    return jax.jit(cam)


def attention_maps(model: nnx.Module, patches: np.ndarray) -> np.ndarray:
    """(n, 24, 24) class activation maps in [0, 1] of `model` (eval mode) on (n, 3, 24, 24) patches."""
    graphdef, state = nnx.split(model)
    return np.asarray(_cam_fn(graphdef)(state, jnp.asarray(patches, jnp.float32)))


def _reg_v_share(cams: np.ndarray, gripper: Gripper) -> np.ndarray:
    """Share of each CAM's mass in Reg.V (cells within r_v of the pad centre): (n,), nan if empty."""
    c = cell_centers(gripper)
    inside = np.hypot(c[None, :], c[:, None]) <= gripper.vacuum_radius
    total = cams.sum(axis=(1, 2))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(total > 0, (cams * inside).sum(axis=(1, 2)) / total, np.nan)


def inference_latency(
    predictor: Predictor,
    patches: np.ndarray,
    batch_sizes: Sequence[int] = (1, 256, 4096),
    *,
    repeats: int = 5,
    budget_s: float = 20.0,
) -> dict[str, Any]:
    """Median forward time of `predictor` at each batch size, after a compiling call.

    Inputs are `patches` tiled to the batch size and placed on the device first (transfer not
    timed). Fewer than `repeats` timed calls are made when one call takes more than
    `budget_s / repeats` (at least one). Returns {batch: {ms_per_batch, ms_per_grasp,
    patches_per_s, compile_s, calls}} with string keys, and `device`.
    """
    patches = np.asarray(patches, np.float32)
    device = jax.devices()[0]
    out: dict[str, Any] = {"device": f"{device.platform}: {device.device_kind}"}
    for batch in batch_sizes:
        index = np.arange(batch) % len(patches)
        x = jax.device_put(patches[index])
        start = time.perf_counter()
        jax.block_until_ready(predictor.predict(x))
        compile_s = time.perf_counter() - start
        times = []
        while len(times) < max(1, repeats):
            start = time.perf_counter()
            jax.block_until_ready(predictor.predict(x))
            times.append(time.perf_counter() - start)
            if sum(times) > budget_s:
                break
        median = float(np.median(times))
        out[str(batch)] = {
            "ms_per_batch": 1e3 * median,
            "ms_per_grasp": 1e3 * median / batch,
            "patches_per_s": batch / median if median > 0 else None,
            "compile_s": compile_s,
            "calls": len(times),
        }
    return out


# ---------------------------------------------------------------------------------------------------
# The 2-D quality map (Fig. 10).


@jax.jit
def _top_surface(mesh: Mesh, pose: jax.Array, xy: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Highest point of the posed object under each (x, y) of `xy` (n_chunks, chunk, 2): (z, hit).

    `vertical_ray_heights` casts upwards and keeps the lowest hit; with z mirrored that is the
    highest point of the real surface, the first one a ray from above meets.
    """
    posed = pose_mesh(mesh, pose)
    mirrored = posed.triangles * jnp.array([1.0, 1.0, -1.0], posed.triangles.dtype)

    def one(chunk):
        height, hit = vertical_ray_heights(chunk, mirrored, posed.valid, -1e3, 1e-6)
        return -height, hit

    return jax.lax.map(one, xy)


def _padded(rows: np.ndarray, multiple: int) -> np.ndarray:
    """`rows` with its last row repeated up to a multiple of `multiple` rows."""
    extra = -len(rows) % multiple
    return np.concatenate([rows, np.repeat(rows[-1:], extra, axis=0)]) if extra else rows


def _map_object(dataset: Dataset, names: list[str], object_name: str | None):
    """The map's object (default: the first test object) and its pose in its first test unit."""
    first_of: dict[int, int] = {}
    for unit in sorted(dataset.units, key=lambda u: u.unit):
        obj = int(dataset.load_unit(unit.unit, ("object_id",))["object_id"][0])
        first_of.setdefault(obj, unit.unit)
    if object_name is None:
        object_id = min(first_of, key=first_of.get)
    else:
        if object_name not in names:
            raise ValueError(f"map object {object_name!r} is not in the dataset ({names})")
        object_id = names.index(object_name)
        if object_id not in first_of:
            raise ValueError(f"map object {object_name!r} has no {dataset.split!r} units")
    records = dataset.load_unit(first_of[object_id], ("object_pose",))
    return object_id, np.asarray(records["object_pose"][0], np.float32)


def _map_grid(mesh: Mesh, pose: np.ndarray, grid: int):
    """A `grid` × `grid` lattice of square cells over the posed object's xy footprint, centred on
    it: the cells' offsets from the centre (grid,), the contact points (the highest surface point
    under each cell on the object, (m, 3)), the cells that have one (grid, grid), and the
    object's bounds (low, high)."""
    a, t = pose[:3, :3].astype(np.float64), pose[:3, 3].astype(np.float64)
    corners = np.asarray(mesh.triangles)[np.asarray(mesh.valid)].reshape(-1, 3) @ a.T + t
    low, high = corners.min(axis=0), corners.max(axis=0)
    middle = (low + high) / 2
    side = float(max(high[0] - low[0], high[1] - low[1]))
    offsets = (np.arange(grid) + 0.5) / grid * side - side / 2
    gx, gy = np.meshgrid(middle[0] + offsets, middle[1] + offsets, indexing="xy")
    xy = np.stack([gx.ravel(), gy.ravel()], axis=1).astype(np.float32)
    n = len(xy)
    top, hit = _top_surface(mesh, pose, _padded(xy, _MAP_CHUNK).reshape(-1, _MAP_CHUNK, 2))
    top, hit = np.asarray(top).reshape(-1)[:n], np.asarray(hit).reshape(-1)[:n]
    foreground = hit & (top > 0)
    centers = np.concatenate([xy, top[:, None]], axis=1)[foreground].astype(np.float32)
    return offsets, centers, foreground.reshape(grid, grid), (low, high)


def _map_view(config, meshes, object_id, pose, eye, target, centers, noise_sigma, seed):
    """The map's patches: one top-down noisy image of the object on the dataset's table, through
    the public observation path synthesis units go through (`observe_grasps`)."""
    synth = Synthesizer(config, dict(meshes))
    camera = synth.camera.replace(noise=float(noise_sigma))
    triangles, valid = scene_triangles(
        [synth.meshes[object_id], synth.table], np.stack([pose, np.eye(4, dtype=np.float32)])
    )
    padded = _padded(centers, _MAP_CHUNK)  # few shapes: one compile for maps of similar size
    approach = np.array([0.0, 0.0, -1.0], np.float32)
    frames = np.broadcast_to(np.asarray(frame_from_approach(approach)), (len(padded), 3, 3))
    key = jax.random.wrap_key_data(np.random.SeedSequence(seed).generate_state(2, np.uint32))
    return observe_grasps(
        triangles, valid, look_at(eye, target), key, padded, frames, camera, synth.render,
        config.gripper, synth.size,
    )  # fmt: skip


def quality_map(
    predictors: Mapping[str, Predictor],
    dataset: Dataset,
    object_name: str | None = None,
    *,
    grid: int = 32,
    noise_sigma: float = 0.002,
    seed: int = 0,
) -> dict[str, Any]:
    """Fig. 10: simulated q and each network's q̂ over a grid on one test object's top.

    The object (default: the first test object) is posed as in its first test unit; contact
    points are the highest surface points under a `grid` × `grid` square lattice over its xy
    footprint; the approach is straight down, roll 0. q is the synthesis label program's on the
    posed object (`synthesis.label_on_host`); q̂ comes from patches of one noisy top-down depth
    image of the object on the dataset's table, cut by `observation.observe_grasps` with the
    dataset's camera, patch window and render budget (the function every synthesis unit observes
    through; the camera at the middle of `camera.distance` above the object's centre,
    σ = `noise_sigma`, noise key from `seed`).

    Returns: object, pose (4, 4), x, y (grid,) cell centres relative to the object centre [m],
    foreground (grid, grid) bool, q (grid, grid) (nan off the object), q_hat {name: (grid, grid)},
    patches (n_foreground, 3, 24, 24), metrics {name: {kind, n, mae, mae_smoothed,
    mae_q_gt_min}}, render_overflow, visible (share of contact points the camera sees),
    quality_overflow, camera, seconds. Arrays are indexed [row = y, column = x].
    """
    start = time.perf_counter()
    config, meshes, _ = _plan(dataset)
    object_id, pose = _map_object(dataset, list(meshes), object_name)
    name = list(meshes)[object_id]
    offsets, centers, foreground, (low, high) = _map_grid(meshes[name], pose, grid)
    n, m = foreground.size, len(centers)
    if m == 0:
        raise ValueError(f"map object {name!r}: no grid ray hits the object")
    approach = np.array([0.0, 0.0, -1.0], np.float32)
    middle = (low + high) / 2

    # Simulator: the dataset's own label program (`synthesis.label_on_host`, one unit per call),
    # so the map's q is computed exactly as the labels were, and a process that synthesised
    # the dataset already holds its compiled executable.
    q_sim, quality_overflow = _simulate(config, meshes, object_id, pose, centers, approach)

    # One top-down image of the scene (the dataset's camera, table, window and render budget).
    target = np.array([middle[0], middle[1], (low[2] + high[2]) / 2], np.float32)
    eye = target + np.array([0.0, 0.0, float(np.mean(config.camera.distance))], np.float32)
    seen = _map_view(config, meshes, object_id, pose, eye, target, centers, noise_sigma, seed)
    patches = np.asarray(seen.patches)[:m]
    visible = np.asarray(seen.visible)[:m]
    overflow = bool(seen.overflow)

    def as_map(values: np.ndarray) -> np.ndarray:
        full = np.full(n, np.nan, np.float32)
        full[foreground.reshape(-1)] = values
        return full.reshape(grid, grid)

    q_map = as_map(q_sim)
    smooth_q = _smooth(q_map)
    q_hat, metrics = {}, {}
    for net, predictor in predictors.items():
        predicted = _predict(predictor, patches)
        q_hat[net] = as_map(predicted)
        kept = q_sim > config.grasps.q_min
        metrics[net] = {
            "kind": _kind(predictor),
            "n": int(m),
            "mae": float(np.mean(np.abs(predicted - q_sim))),
            "mae_smoothed": float(np.nanmean(np.abs(_smooth(q_hat[net]) - smooth_q))),
            "mae_q_gt_min": float(np.mean(np.abs(predicted - q_sim)[kept])) if kept.any() else None,
        }
    return {
        "object": name,
        "pose": pose,
        "x": offsets.astype(np.float32),
        "y": offsets.astype(np.float32),
        "foreground": foreground,
        "q": q_map,
        "q_hat": q_hat,
        "patches": patches,
        "metrics": metrics,
        "render_overflow": overflow,
        "visible": float(np.mean(visible)),
        "quality_overflow": quality_overflow,
        "camera": {
            "eye": eye.tolist(),
            "target": target.tolist(),
            "noise_sigma": float(noise_sigma),
        },
        "seconds": time.perf_counter() - start,
    }


def _simulate(
    config: SynthesisConfig,
    meshes: Mapping[str, Mesh],
    object_id: int,
    pose: np.ndarray,
    centers: np.ndarray,
    approach: np.ndarray,
) -> tuple[np.ndarray, int]:
    """q of grasps (centers (m, 3), one approach, roll 0) on the posed object, and the number of
    grasps whose culling overflowed; through the synthesis label program in unit-sized chunks
    (placed as synthesis places its inputs, so a process that synthesised the dataset already
    holds the compiled program)."""
    put = functools.partial(jax.device_put, device=SingleDeviceSharding(jax.local_devices()[0]))
    size = config.grasps.unit_size
    m = len(centers)
    centers = _padded(centers, size)
    m_pad = len(centers)
    approaches = np.broadcast_to(np.asarray(approach, np.float32), centers.shape)
    rolls = np.zeros(size, np.float32)
    mesh, pose = put(meshes[list(meshes)[object_id]]), put(np.asarray(pose, np.float32))
    q, overflow = [], []
    for i in range(0, m_pad, size):
        result = label_on_host(
            mesh, pose, put(centers[i : i + size]), put(approaches[i : i + size]), put(rolls),
            gripper=config.gripper, settings=config.settings,
        )  # fmt: skip
        q.append(np.asarray(result.q, np.float32))
        overflow.append(np.asarray(result.overflow))
    return np.concatenate(q)[:m], int(np.concatenate(overflow)[:m].sum())


def _smooth(values: np.ndarray) -> np.ndarray:
    """The paper's 5 × 5 Gaussian (σ = 1 cell) over the foreground cells only (normalised
    convolution: background cells neither contribute nor receive values)."""
    from scipy.ndimage import convolve

    t = np.arange(-2, 3)
    kernel = np.exp(-(t[:, None] ** 2 + t[None, :] ** 2) / 2.0)
    inside = np.isfinite(values)
    weight = convolve(inside.astype(np.float64), kernel, mode="constant")
    total = convolve(np.where(inside, values, 0.0), kernel, mode="constant")
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(inside, total / weight, np.nan)


# ---------------------------------------------------------------------------------------------------
# Figures (matplotlib's object API on the Agg canvas: no display, no pyplot state).


def _figure(width: float, height: float) -> Figure:
    fig = Figure(figsize=(width, height), dpi=100)
    FigureCanvasAgg(fig)
    return fig


def _plot_predictions(
    name: str, kind: str, panels: Sequence[tuple[str, np.ndarray, np.ndarray, dict]], path: Path
) -> None:
    """Fig. 8: per panel, q (sorted ascending) and q̂ in that order, with q̂'s cubic rank fit."""
    fig = _figure(4.2 * len(panels), 3.6)
    for i, (title, q, q_hat, metrics) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), i + 1)
        order = np.argsort(q, kind="stable")
        rank = np.arange(len(q))
        ax.scatter(rank, q_hat[order], s=3, color="tab:blue", alpha=0.45, label="q̂")
        ax.plot(rank, q[order], color="k", linewidth=1.2, label="q")
        ax.plot(
            rank, _rank_fit(q_hat[order], 3), color="tab:red", linewidth=1.5, label="cubic fit of q̂"
        )
        r2 = metrics["r2"]
        ax.set_title(
            f"{title}\nR² = {r2:.3f}, mean |q̂ − q| = {metrics['mae']:.3f}"
            if r2 is not None
            else title,
            fontsize=9,
        )
        ax.set_xlabel("grasp, ranked by q")
        ax.set_ylim(0.0, 1.05)
        if i == 0:
            ax.set_ylabel("grasp quality")
            ax.legend(fontsize=7, loc="upper left")
    fig.suptitle(f"{name} ({kind}): test grasps with q > 0.3", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, format="png")


def _plot_attention(
    picks: Sequence[dict[str, Any]],
    patches: np.ndarray,
    cams: Mapping[str, np.ndarray],
    gripper: Gripper,
    path: Path,
) -> None:
    """Fig. 9: the z channel of each chosen patch, then each network's CAM, Reg.V outlined."""
    rows, cols = 1 + len(cams), len(picks)
    fig = _figure(2.8 * cols, 2.7 * rows)
    r = gripper.pad_radius * 1e3
    extent = (-r, r, r, -r)  # row = y counted from −r_G, drawn downwards as `imshow` does
    angle = np.linspace(0.0, 2.0 * math.pi, 97)
    rv = gripper.vacuum_radius * 1e3
    for j, pick in enumerate(picks):
        ax = fig.add_subplot(rows, cols, j + 1)
        image = ax.imshow(patches[j, 2] * 1e3, cmap="viridis", extent=extent)
        fig.colorbar(image, ax=ax, fraction=0.046, label="z [mm]")
        ax.set_title(f"{pick['pick']}: q = {pick['q']:.3f}", fontsize=8)
        for i, (net, cam) in enumerate(cams.items()):
            ax = fig.add_subplot(rows, cols, (i + 1) * cols + j + 1)
            ax.imshow(cam[j], cmap="jet", vmin=0.0, vmax=1.0, extent=extent)
            ax.plot(rv * np.cos(angle), rv * np.sin(angle), "w--", linewidth=0.8)
            share = pick["reg_v_share"][net]
            share = f"{share:.0%}" if math.isfinite(share) else "–"
            ax.set_title(f"{net}: q̂ = {pick['q_hat'][net]:.3f}, Reg.V {share}", fontsize=8)
    for ax in fig.axes:
        if ax.get_label() != "<colorbar>":
            ax.set_xticks([])
            ax.set_yticks([])
    fig.tight_layout()
    fig.savefig(path, format="png")


def _plot_quality_map(result: dict[str, Any], path: Path) -> None:
    """Fig. 10: simulated Q and each network's Q̂ over the object's top, x/y in cm."""
    maps = [("Q (simulation)", result["q"])] + [
        (f"Q̂ {net}: mean |q̂ − q| = {result['metrics'][net]['mae']:.3f}", m)
        for net, m in result["q_hat"].items()
    ]
    fig = _figure(3.6 * len(maps), 3.4)
    x, y = result["x"] * 100, result["y"] * 100
    step = (x[1] - x[0]) / 2 if len(x) > 1 else 0.5
    extent = (x[0] - step, x[-1] + step, y[0] - step, y[-1] + step)
    for i, (title, values) in enumerate(maps):
        ax = fig.add_subplot(1, len(maps), i + 1)
        image = ax.imshow(values, origin="lower", extent=extent, cmap="jet", vmin=0.0, vmax=1.0)
        ax.set_title(title, fontsize=8)
        ax.set_xlabel("x [cm]")
        if i == 0:
            ax.set_ylabel("y [cm]")
    fig.colorbar(image, ax=fig.axes, fraction=0.02, label="grasp quality")
    fig.suptitle(f"{result['object']}: top-down grasps (SE(2))", fontsize=10)
    fig.savefig(path, format="png")


# ---------------------------------------------------------------------------------------------------
# The report.


def _network(run_dir, which: str, predictor: Predictor) -> dict[str, Any]:
    """What the report says of one trained network."""
    return {
        "run_dir": str(run_dir),
        "which": which,
        "kind": _kind(predictor),
        "step": predictor.step,
        "model": predictor.model_config.to_dict(),
        "params": count_params(predictor.model),
        "val": {k: v for k, v in predictor.meta.items() if k.startswith("val_")},
    }


def _prediction(predictors, dataset, grasps, own_sigma, noise_levels, relabel, say):
    """Fig. 8's numbers: each network's error on the stored test patches and on the patches
    re-synthesised at each noise level. Returns (prediction, resynthesis, arrays) for the
    report and predictions.npz."""
    n = len(grasps["q"])
    arrays: dict[str, np.ndarray] = {
        "q": grasps["q"],
        "unit": grasps["unit"],
        "index": grasps["index"],
    }
    prediction: dict[str, Any] = {name: {"dataset_noise": None, "noise": {}} for name in predictors}
    for name, predictor in predictors.items():
        q_hat = _predict(predictor, grasps["patch"])
        arrays[f"q_hat/{name}/dataset"] = q_hat
        prediction[name]["dataset_noise"] = {
            "noise_sigma": own_sigma,
            **regression_metrics(grasps["q"], q_hat),
        }
    resynthesis: dict[str, Any] = {}
    for sigma in noise_levels:
        say(f"re-synthesising {n} test patches at σ = {sigma * 1e3:g} mm")
        redone = resynthesize(dataset, grasps, sigma, relabel=relabel)
        resynthesis[_key(sigma)] = {"noise_sigma": float(sigma), **redone["check"]}
        if not redone["check"]["grasps_match"]:
            warnings.warn(
                f"re-synthesis at σ = {sigma:g} m did not reproduce the stored grasps "
                f"(max difference {redone['check']['max_grasp_diff']:.3g}); metrics at this "
                "noise level are not for the same grasps",
                stacklevel=3,
            )
        for name, predictor in predictors.items():
            q_hat = _predict(predictor, redone["patch"])
            arrays[f"q_hat/{name}/{_key(sigma)}"] = q_hat
            prediction[name]["noise"][_key(sigma)] = {
                "noise_sigma": float(sigma),
                **regression_metrics(redone["q"], q_hat),
                "paper_r2": PAPER["r2"].get(_key(sigma)),
            }
    return prediction, resynthesis, arrays


def _panels(name, q, arrays, prediction, own_sigma, noise_levels, own_panel: bool) -> list:
    """Fig. 8's panels of one network: (title, q, q̂, metrics) per noise level."""
    panels = [
        (
            f"dataset σ = {own_sigma * 1e3:g} mm",
            q,
            arrays[f"q_hat/{name}/dataset"],
            prediction[name]["dataset_noise"],
        )
    ][: int(own_panel)]
    return panels + [
        (
            f"σ = {sigma * 1e3:g} mm",
            q,
            arrays[f"q_hat/{name}/{_key(sigma)}"],
            prediction[name]["noise"][_key(sigma)],
        )
        for sigma in noise_levels
    ]


def _attention(predictors, grasps, objects, arrays, gripper, out: Path) -> dict[str, Any]:
    """Fig. 9: the class activation maps of the best, the median and the worst test grasp, their
    share inside Reg.V; writes fig9_attention.png and attention.npz."""
    n = len(grasps["q"])
    order = np.argsort(grasps["q"], kind="stable")
    chosen = [order[-1], order[len(order) // 2], order[0]][: min(3, n)]
    picked = grasps["patch"][chosen]
    cams = {name: attention_maps(p.model, picked) for name, p in predictors.items()}
    shares = {name: _reg_v_share(cam, gripper) for name, cam in cams.items()}
    picks = []
    for j, i in enumerate(chosen):
        picks.append(
            {
                "pick": _ATTENTION_PICKS[j],
                "unit": int(grasps["unit"][i]),
                "index": int(grasps["index"][i]),
                "object": objects[int(grasps["object_id"][i])] if objects else None,
                "q": float(grasps["q"][i]),
                "q_hat": {name: float(arrays[f"q_hat/{name}/dataset"][i]) for name in predictors},
                "reg_v_share": {name: float(shares[name][j]) for name in predictors},
            }
        )
    _plot_attention(picks, picked, cams, gripper, out / "fig9_attention.png")
    np.savez(
        out / "attention.npz", patch=picked, **{f"cam/{name}": cam for name, cam in cams.items()}
    )
    area_share = (gripper.vacuum_radius / gripper.pad_radius) ** 2 * math.pi / 4
    return {
        "grasps": picks,
        "mean_reg_v_share": {name: float(np.nanmean(shares[name])) for name in predictors},
        "uniform_reg_v_share": area_share,  # what a flat CAM would give
    }


def _quality_map_report(predictors, dataset, map_object, map_grid, map_noise, seed, out: Path):
    """Fig. 10: `quality_map`, drawn (fig10_quality_map.png) and saved (quality_map.npz)."""
    qmap = quality_map(
        predictors,
        dataset,
        map_object,
        grid=map_grid,
        noise_sigma=map_noise,
        seed=seed,
    )
    _plot_quality_map(qmap, out / "fig10_quality_map.png")
    np.savez(
        out / "quality_map.npz",
        x=qmap["x"],
        y=qmap["y"],
        foreground=qmap["foreground"],
        q=qmap["q"],
        pose=qmap["pose"],
        **{f"q_hat/{name}": m for name, m in qmap["q_hat"].items()},
    )
    return {
        "object": qmap["object"],
        "grid": map_grid,
        "n_foreground": int(qmap["foreground"].sum()),
        "cell_size": float(qmap["x"][1] - qmap["x"][0]) if map_grid > 1 else None,
        "pose": qmap["pose"],
        "camera": qmap["camera"],
        "render_overflow": qmap["render_overflow"],
        "visible": qmap["visible"],
        "quality_overflow": qmap["quality_overflow"],
        "q_mean": float(np.nanmean(qmap["q"])),
        "metrics": {
            name: {**m, "paper_mae": PAPER["map_mae"].get(m["kind"])}
            for name, m in qmap["metrics"].items()
        },
        "seconds": qmap["seconds"],
    }


def _summary(n, test_objects, own_sigma, quality, device, networks, prediction, latency):
    """The report's summary: each network's figures beside the paper's."""
    return {
        "n_grasps": n,
        "test_objects": test_objects,
        "dataset_noise": own_sigma,
        "map_object": quality["object"],
        "device": device,
        "networks": {
            name: {
                "kind": networks[name]["kind"],
                "params": networks[name]["params"],
                "mae": prediction[name]["dataset_noise"]["mae"],
                "r2": prediction[name]["dataset_noise"]["r2"],
                "r2_noise": {k: v["r2"] for k, v in prediction[name]["noise"].items()},
                "mae_noise": {k: v["mae"] for k, v in prediction[name]["noise"].items()},
                "map_mae": quality["metrics"][name]["mae"],
                "ms_per_grasp": {
                    b: v["ms_per_grasp"] for b, v in latency[name].items() if b != "device"
                },
                "patches_per_s": {
                    b: v["patches_per_s"] for b, v in latency[name].items() if b != "device"
                },
            }
            for name in networks
        },
        "paper": {
            "mae": PAPER["mae"],
            "r2_noise": PAPER["r2"],
            "map_mae": PAPER["map_mae"],
            "ms_per_grasp": PAPER["ms_per_grasp"],
            "device": PAPER["latency_device"],
        },
    }


def evaluate_runs(
    runs: Mapping[str, str | Path],
    dataset_dir: str | Path,
    out_dir: str | Path,
    *,
    noise_levels: Sequence[float] = (0.002, 0.004, 0.008),
    max_grasps: int | None = 2400,
    map_object: str | None = None,
    map_grid: int = 32,
    map_noise: float = 0.002,
    latency_batches: Sequence[int] = (1, 256, 4096),
    which: str = "best",
    min_q: float = Q_MIN,
    relabel: bool = False,
    seed: int = 0,
    progress: Callable[[str], None] | None = _stderr,
) -> dict[str, Any]:
    """Evaluate trained networks on the dataset's held-out test objects; write a report folder.

    Args:
      runs: network name → run directory (`train.train`'s `out_dir`), e.g. {"ga-cnn": …, "cnn": …}.
      dataset_dir: a finished dataset with a "test" split (object-wise held out).
      out_dir: the report folder (created; files are overwritten).
      noise_levels: camera noise σ_C [m] to re-synthesise the test patches at (Fig. 8).
      max_grasps: cap on the test grasps (q > min_q), taken round-robin over the test objects;
        None for all. The paper's Fig. 8 shows "over 2,400".
      map_object: object of the quality map (default: the first test object).
      map_grid: the map's lattice is map_grid × map_grid contact points.
      map_noise: σ_C of the map's depth image [m] (the paper's 2 mm).
      latency_batches: batch sizes of the latency measurement.
      which: "best" or "latest" checkpoint of each run.
      min_q: the evaluated population is q > min_q (0.3, IV-H).
      relabel: recompute q in each re-synthesis as well (a consistency check; slower).
      seed: noise key of the map's depth image.
      progress: called with one-line progress messages (None: silent).

    Returns the report (also written as `out_dir/report.json`); module docstring for the files.
    Keys: dataset, networks, prediction, resynthesis, attention, quality_map, latency, paper,
    files, seconds, summary.
    """
    if not runs:
        raise ValueError("evaluate_runs: no runs given")
    say = progress or (lambda _: None)
    clock = time.perf_counter()
    seconds: dict[str, float] = {}
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    file_names = {name: _file_name(name) for name in runs}
    if len(set(file_names.values())) != len(file_names):
        raise ValueError(f"evaluate_runs: network names {list(runs)} clash as file names")

    predictors = {name: load_model(path, which=which) for name, path in runs.items()}
    networks = {name: _network(runs[name], which, p) for name, p in predictors.items()}
    dataset = open_dataset(dataset_dir, split="test")
    config = _plan(dataset)[0]
    own_sigma = float(config.camera.noise_sigma)
    grasps = load_test_grasps(dataset, min_q=min_q, max_grasps=max_grasps)
    objects = list(dataset.metadata.get("objects", []))
    test_objects = sorted({objects[i] if i < len(objects) else str(i) for i in grasps["object_id"]})
    n = len(grasps["q"])
    say(f"evaluating {', '.join(runs)} on {n} test grasps of {', '.join(test_objects)}")
    seconds["load"] = time.perf_counter() - clock

    # 1. Prediction error at the dataset's noise and at each noise level (Fig. 8).
    t = time.perf_counter()
    prediction, resynthesis, arrays = _prediction(
        predictors, dataset, grasps, own_sigma, noise_levels, relabel, say
    )
    # The stored patches get a panel of their own unless a noise level reproduced them.
    own_panel = not any(v["patches_equal_stored"] for v in resynthesis.values())
    for name, predictor in predictors.items():
        panels = _panels(name, grasps["q"], arrays, prediction, own_sigma, noise_levels, own_panel)
        _plot_predictions(name, _kind(predictor), panels, out / f"fig8_{file_names[name]}.png")
    np.savez(out / "predictions.npz", **arrays)
    seconds["prediction"] = time.perf_counter() - t

    # 2. Attention (Fig. 9).
    t = time.perf_counter()
    attention = _attention(predictors, grasps, objects, arrays, config.gripper, out)
    seconds["attention"] = time.perf_counter() - t

    # 3. Quality map (Fig. 10).
    t = time.perf_counter()
    say(f"quality map: {map_grid}×{map_grid} top-down grasps")
    quality = _quality_map_report(predictors, dataset, map_object, map_grid, map_noise, seed, out)
    seconds["quality_map"] = time.perf_counter() - t

    # 4. Latency.
    t = time.perf_counter()
    latency: dict[str, Any] = {}
    for name, predictor in predictors.items():
        say(f"latency of {name} at batch {', '.join(map(str, latency_batches))}")
        latency[name] = inference_latency(predictor, grasps["patch"], latency_batches)
    device = next(iter(latency.values()))["device"] if latency else None
    seconds["latency"] = time.perf_counter() - t
    seconds["total"] = time.perf_counter() - clock

    summary = _summary(n, test_objects, own_sigma, quality, device, networks, prediction, latency)
    summary["resynthesis_ok"] = all(v["grasps_match"] for v in resynthesis.values())
    files = sorted(p.name for p in out.iterdir() if p.suffix in (".png", ".npz")) + ["report.json"]
    report = json_safe(
        {
            "dataset": {
                "path": str(dataset.path),
                "split": dataset.split,
                "noise_sigma": own_sigma,
                "objects": objects,
                "test_objects": test_objects,
                "n_test_records": len(dataset),
                "n_evaluated": n,
                "min_q": min_q,
                "max_grasps": max_grasps,
            },
            "networks": networks,
            "prediction": prediction,
            "resynthesis": resynthesis,
            "attention": attention,
            "quality_map": quality,
            "latency": latency,
            "paper": PAPER,
            "files": files,
            "seconds": seconds,
            "summary": summary,
        }
    )
    write_json(out / "report.json", report, sort_keys=True)
    say(f"report written to {out / 'report.json'} ({seconds['total']:.1f} s)")
    return report

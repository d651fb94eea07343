"""Dataset synthesis (paper IV-H, Algorithm 1): labelled depth patches by the million.

A run is planned as *work units*: chunks of `grasps.unit_size` grasps of one object, each with its
own seed, derived from the experiment seed, the object's index and the chunk's index alone. Every
random draw of a unit comes from its seed, so a unit's records do not depend on which device or
worker computed it, nor on what ran before: the dataset is the same whatever the number of devices
or Ray workers, and a killed run resumes by computing the units the manifest does not list. The
plan (`UnitPlan`) makes each unit when asked for, so its size costs nothing; before a run, its
size on disk is checked against the free space (`plan_size`) and announced.

One unit (S-1.01 … S-1.06 and the simulation, per grasp):

  1. Scene: the object, rescaled by s ~ U(`scene.scale`) and turned by a uniformly random rotation
     ("table": SO(3); "upright": a yaw), rests on the table plane z = 0, centred on the origin.
     The table (a 2 m square) is seen by the camera but takes no part in the grasp quality, as in
     the paper (the pad acts on the object alone).
  2. Candidates: contact points c drawn area-weighted on the posed surface; approach d uniform in
     the cone of `grasps.cone_angle_deg` about the inward normal ("se3") or straight down ("se2");
     roll uniform in [0, 2π).
  3. Camera (`camera.*`): one per unit, at a random distance, elevation and azimuth around the
     object, looking at its centre (with jitter), as the static camera of closed-loop grasping
     looks at the clutter; it renders one depth image with Gaussian depth noise σ_C. Candidates
     on faces turned away from it are not drawn; one whose contact point the camera does not see
     (its pixel's depth is not c's: occluded, or a crack) is replaced by the next: `_OVERSAMPLE`
     candidates per grasp are drawn, and the first visible ones are kept, in order.
  4. Label: `grasp_quality` on the posed object (`label_grasps`, the grasps that overflow redone
     on the host, as `grasp_quality` does); patch: the unit's one view through
     `observation.observe_grasps`, which bins (`patches_from_points`) the points of the
     image window around c's pixel that can hold the pad's footprint (the whole cloud gives the
     same patch; the window only saves work). The noise level is traced: re-observing units at
     another σ_C (`evaluate.resynthesize`) runs the same compiled program.

Units are computed `len(jax.local_devices())` at a time, one per device, or on Ray
workers (`backend="ray"`, `pip install vacgrasp_jax[ray]`); the host writes finished units with
`dataset.DatasetWriter` (atomic, checksummed shards, see there).
"""

from __future__ import annotations

import bisect
import collections
import contextlib
import dataclasses
import functools
import itertools
import json
import math
import operator
import shutil
import sys
import time
import warnings
from collections.abc import Callable, Iterable, Iterator, Sequence
from collections.abc import Set as AbstractSet
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import SingleDeviceSharding

from vacgrasp_jax.data.config import SynthesisConfig, config_to_dict
from vacgrasp_jax.data.dataset import (
    MANIFEST_NAME,
    RECORD_BYTES,
    DatasetError,
    DatasetWriter,
    estimate_dataset_bytes,
)
from vacgrasp_jax.geometry import frame_from_approach
from vacgrasp_jax.sim.budget import with_budget
from vacgrasp_jax.sim.quality import batch_quality, first_pass, redo_overflowing, with_fallback
from vacgrasp_jax.types import Gripper, Mesh, Settings
from vacgrasp_jax.world.camera import Camera, RenderSettings, look_at
from vacgrasp_jax.world.meshes import (
    MeshError,
    MeshWarning,
    _find_mesh_files,
    load_folder,
    pose_mesh,
    to_trimesh,
)
from vacgrasp_jax.world.objects import OBJECT_NAMES, default_objects
from vacgrasp_jax.world.observation import footprint_window, observe_grasps
from vacgrasp_jax.world.sampling import cone_directions

__all__ = [
    "DiskSpaceError",
    "RunSize",
    "Synthesizer",
    "Unit",
    "UnitPlan",
    "check_disk_space",
    "label_grasps",
    "label_on_host",
    "load_objects",
    "plan_size",
    "plan_units",
    "split_objects",
    "synthesize",
    "unit_seed",
]

# Candidates drawn per grasp of a unit; the first visible ones are kept.
_OVERSAMPLE = 1.25
# Contact points lie within this of their object's centre [m] (sets the patch window).
_REACH = 0.15
# Faces seen at more than this incidence angle give no contact points (depth sensors return
# little at grazing angles, and the patch would show mostly the neighbouring faces) [rad].
_GRAZING = math.radians(70.0)
# Half side of the table square [m].
_TABLE = 1.0


@dataclasses.dataclass(frozen=True)
class Unit:
    """One work unit: `size` grasps of object `object_id`, drawn from `seed`."""

    unit_id: int
    object_id: int
    chunk: int
    split: str
    size: int
    seed: int


def unit_seed(seed: int, object_id: int, chunk: int) -> int:
    """The seed of chunk `chunk` of object `object_id` (a uint64), independent of everything else."""
    sequence = np.random.SeedSequence(entropy=seed, spawn_key=(object_id, chunk))
    return int(sequence.generate_state(1, np.uint64)[0])


def split_objects(names: Sequence[str], config: SynthesisConfig) -> dict[str, str]:
    """Object-wise train/test split: `split.test_objects`, else a seeded `split.test_fraction`."""
    names = list(names)
    if config.split.test_objects:
        missing = sorted(set(config.split.test_objects) - set(names))
        if missing:
            raise ValueError(f"split.test_objects: not among the objects: {', '.join(missing)}")
        test = set(config.split.test_objects)
    elif config.split.test_fraction > 0 and len(names) > 1:
        rng = np.random.default_rng(np.random.SeedSequence(entropy=config.seed, spawn_key=(2**31,)))
        k = min(len(names) - 1, max(1, round(config.split.test_fraction * len(names))))
        test = {names[i] for i in rng.permutation(len(names))[:k]}
    else:
        test = set()
    if test >= set(names):
        raise ValueError("split: every object is a test object; nothing is left for training")
    return {name: "test" if name in test else "train" for name in names}


def _object_counts(n_objects: int, config: SynthesisConfig) -> list[int]:
    """Grasps of each object: `grasps.count` each (`per_object`), else shared out evenly."""
    grasps = config.grasps
    if grasps.per_object:
        return [grasps.count] * n_objects
    base, extra = divmod(grasps.count, n_objects)
    return [base + (i < extra) for i in range(n_objects)]


class UnitPlan(Sequence[Unit]):
    """The work units of an experiment, in order, each made when it is asked for.

    A unit is a function of its object and chunk alone, so the plan keeps per-object counts, not
    units: 10¹¹ grasps in units of 256 are 3.9·10⁸ units, which as a list would fill the memory
    before the run could start. Indexing, iteration and `get(unit_id)` make `Unit`s on demand
    (the last few thousand are kept, so asking twice gives the same object).

    Attributes:
      names: the object names, by object id.
      counts: grasps of each object.
      chunks: units of each object.
      n_grasps: grasps of the whole plan.
      stride: unit ids are `object_id * stride + chunk`; it leaves room for every object's chunks,
        so adding grasps keeps existing ids.
      ids: the planned unit ids, a set whose membership test is arithmetic.
    """

    def __init__(self, names: Sequence[str], config: SynthesisConfig):
        self.names = list(names)
        self.config = config
        self.unit_size = config.grasps.unit_size
        self.counts = _object_counts(len(self.names), config)
        self.n_grasps = sum(self.counts)
        self.splits = split_objects(self.names, config)
        self.chunks = [math.ceil(count / self.unit_size) for count in self.counts]
        self._starts = list(itertools.accumulate(self.chunks, initial=0))
        self.stride = max(1, max(self.chunks))
        self.ids = _UnitIds(self)
        self._make = functools.lru_cache(maxsize=4096)(self._make_unit)

    def __len__(self) -> int:
        return self._starts[-1]

    def __getitem__(self, index):
        if isinstance(index, slice):
            return [self[i] for i in range(*index.indices(len(self)))]
        index = operator.index(index)
        if index < 0:
            index += len(self)
        if not 0 <= index < len(self):
            raise IndexError(f"unit index {index} out of range (the plan has {len(self)} units)")
        object_id = bisect.bisect_right(self._starts, index) - 1
        return self._make(object_id, index - self._starts[object_id])

    def __iter__(self) -> Iterator[Unit]:
        for object_id, n_chunks in enumerate(self.chunks):
            for chunk in range(n_chunks):
                yield self._make(object_id, chunk)

    def __contains__(self, unit: object) -> bool:
        return isinstance(unit, Unit) and self.get(unit.unit_id) == unit

    def __repr__(self) -> str:
        return (
            f"UnitPlan({len(self.names)} objects, {self.n_grasps} grasps, {len(self)} units "
            f"of {self.unit_size})"
        )

    def get(self, unit_id: int, default: Unit | None = None) -> Unit | None:
        """The unit with id `unit_id`, or `default` when the plan has none."""
        object_id, chunk = divmod(int(unit_id), self.stride)
        if unit_id < 0 or object_id >= len(self.chunks) or chunk >= self.chunks[object_id]:
            return default
        return self._make(object_id, chunk)

    def grasps_of(self, unit_ids: Iterable[int]) -> int:
        """Grasps of the planned units among `unit_ids` (others are not counted)."""
        return sum(unit.size for unit in map(self.get, unit_ids) if unit is not None)

    def _make_unit(self, object_id: int, chunk: int) -> Unit:
        count = self.counts[object_id]
        return Unit(
            unit_id=object_id * self.stride + chunk,
            object_id=object_id,
            chunk=chunk,
            split=self.splits[self.names[object_id]],
            size=min(self.unit_size, count - chunk * self.unit_size),
            seed=unit_seed(self.config.seed, object_id, chunk),
        )


class _UnitIds(AbstractSet[int]):
    """The unit ids of a `UnitPlan`, without listing them."""

    def __init__(self, plan: UnitPlan):
        self._plan = plan

    def __contains__(self, unit_id: object) -> bool:
        if isinstance(unit_id, bool):
            return False
        try:
            index = operator.index(unit_id)
        except TypeError:
            return False
        return self._plan.get(index) is not None

    def __iter__(self) -> Iterator[int]:
        plan = self._plan
        for object_id, n_chunks in enumerate(plan.chunks):
            yield from range(object_id * plan.stride, object_id * plan.stride + n_chunks)

    def __len__(self) -> int:
        return len(self._plan)

    @classmethod
    def _from_iterable(cls, ids: Iterable[int]) -> frozenset[int]:
        # Set operations (`plan.ids & done`) give plain sets of what they hold.
        return frozenset(ids)


def plan_units(names: Sequence[str], config: SynthesisConfig) -> UnitPlan:
    """All work units of the experiment, in order (unit ids are stable for a config); lazy."""
    return UnitPlan(names, config)


@dataclasses.dataclass(frozen=True)
class RunSize:
    """What a synthesis run will write, known before any mesh is loaded (`plan_size`).

    Attributes:
      n_objects: objects of the run (mesh files in the folder: one that fails to load lowers it).
      n_grasps: grasps of the whole dataset.
      n_units: work units (shards) of the whole dataset.
      total_bytes: the whole dataset's shards on disk [bytes] (`dataset.estimate_dataset_bytes`);
        an upper bound when `upper_bound` (grasps with q <= q_min are not stored).
      done_bytes: what an unfinished dataset in the output folder already holds [bytes].
      free_bytes: free space of the output folder's disk [bytes].
      disk: the output folder, or its nearest existing parent (whose disk is measured).
      upper_bound: `grasps.store_discarded` is off, so fewer bytes will be written.
    """

    n_objects: int
    n_grasps: int
    n_units: int
    total_bytes: int
    done_bytes: int
    free_bytes: int
    disk: Path
    upper_bound: bool

    @property
    def needed_bytes(self) -> int:
        """Bytes still to be written [bytes]."""
        return max(0, self.total_bytes - self.done_bytes)

    @property
    def fits(self) -> bool:
        return self.needed_bytes <= self.free_bytes


def _n_objects(config: SynthesisConfig) -> int:
    """Objects of the run, counted without loading a mesh."""
    objects = config.objects
    if objects.names:
        return len(objects.names)
    if objects.embedded:
        return len(OBJECT_NAMES)
    folder = Path(objects.source)
    if not folder.is_dir():
        raise MeshError(f"{folder}: folder not found")
    return max(1, len(_find_mesh_files(folder)))


def plan_size(config: SynthesisConfig, out_dir: str | Path) -> RunSize:
    """Size on disk of the dataset of `config`, what `out_dir` already holds of it, and the free
    space there; quick at any grasp count (no mesh is loaded, no unit is listed)."""
    counts = _object_counts(_n_objects(config), config)
    unit_size = config.grasps.unit_size
    out_dir = Path(out_dir)
    disk = next(p for p in (out_dir, *out_dir.absolute().parents) if p.exists())
    done = 0
    with contextlib.suppress(OSError, ValueError, TypeError, KeyError):
        # An unfinished dataset's shards are already there; the writer checks the rest later.
        done = int(json.loads((out_dir / MANIFEST_NAME).read_text())["totals"]["bytes"])
    return RunSize(
        n_objects=len(counts),
        n_grasps=sum(counts),
        n_units=sum(math.ceil(count / unit_size) for count in counts),
        # Per object: an object's last unit may be short.
        total_bytes=sum(estimate_dataset_bytes(count, unit_size) for count in counts),
        done_bytes=done,
        free_bytes=shutil.disk_usage(disk).free,
        disk=disk,
        upper_bound=not config.grasps.store_discarded,
    )


def load_objects(config: SynthesisConfig) -> tuple[dict[str, Mesh], list[tuple[str, str]]]:
    """The experiment's meshes by name, and the (file, error) of each mesh file that was skipped.

    Loaded meshes get list sizes (`budget.with_budget`) measured at the smallest rescaling of
    `scene.scale`; the embedded objects, coarse and small, keep the default sizes.

    Broken files in a folder are skipped (`objects.on_error = "skip"`, the default: one bad scan
    should not stop a million-grasp run, and the manifest records it) or stop the run ("raise").
    """
    objects = config.objects
    if objects.embedded:
        meshes = default_objects()
        skipped: list[tuple[str, str]] = []
    else:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", MeshWarning)
            meshes = load_folder(
                objects.source, units=objects.units, on_error=objects.on_error, budget=False
            )
        # List sizes for the densest the objects get: at the smallest rescaling.
        meshes = {n: with_budget(m, scale=config.scene.scale[0]) for n, m in meshes.items()}
        skipped = []
        for warning in caught:
            if issubclass(warning.category, MeshWarning):
                message = str(warning.message)
                if message.startswith("skipped "):
                    file, _, error = message[len("skipped ") :].partition(": ")
                    skipped.append((file, error))
                warnings.warn(message, MeshWarning, stacklevel=2)
    if objects.names:
        missing = [n for n in objects.names if n not in meshes]
        if missing:
            raise MeshError(f"{objects.source}: objects not found: {', '.join(missing)}")
        meshes = {n: meshes[n] for n in objects.names}
    return dict(sorted(meshes.items())), skipped


def _camera(config: SynthesisConfig) -> Camera:
    fx, fy, cx, cy = config.camera.intrinsics
    c = config.camera
    return Camera(width=c.width, height=c.height, fx=fx, fy=fy, cx=cx, cy=cy, noise=c.noise_sigma)


def _window(config: SynthesisConfig) -> tuple[int, int]:
    """Size of the image window around a contact point's pixel that holds the pad's footprint
    (±r_G, corners included) for contact points at least `camera.distance[0] − _REACH` from the
    camera (objects up to `_REACH` from their centre)."""
    near = max(config.camera.distance[0] - _REACH, 0.05)
    return footprint_window(_camera(config), config.gripper, near)


def _table() -> Mesh:
    from vacgrasp_jax.world.meshes import mesh_from_arrays

    vertices = np.array(
        [
            [-_TABLE, -_TABLE, 0.0],
            [_TABLE, -_TABLE, 0.0],
            [_TABLE, _TABLE, 0.0],
            [-_TABLE, _TABLE, 0.0],
        ]
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", MeshWarning)  # a square is open by nature
        return mesh_from_arrays(vertices, np.array([[0, 1, 2], [0, 2, 3]]), name="table")


def _surface(mesh: Mesh) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices, faces and outward face normals of a mesh, for host-side sampling."""
    tm = to_trimesh(mesh)
    return (
        np.asarray(tm.vertices, np.float64),
        np.asarray(tm.faces, np.int64),
        np.asarray(tm.face_normals, np.float64),
    )


def _random_rotation(rng: np.random.Generator, mode: str) -> np.ndarray:
    if mode == "upright":
        yaw = rng.random() * 2 * math.pi
        c, s = math.cos(yaw), math.sin(yaw)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    q = rng.normal(size=4)  # a normalised Gaussian 4-vector is a uniform unit quaternion
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _sample_unit(
    seed: int, surface: tuple[np.ndarray, np.ndarray, np.ndarray], config: SynthesisConfig, n: int
) -> dict[str, np.ndarray]:
    """Host-side draws of one unit: the scene, its camera and `n` candidate grasps.

    Candidates are drawn area-weighted on the faces the camera sees at less than `_GRAZING`
    incidence; the render then checks occlusion.
    """
    rng = np.random.default_rng(seed)
    vertices, faces, normals = surface
    lo, hi = config.scene.scale
    scale = lo + (hi - lo) * rng.random()
    rotation = _random_rotation(rng, config.scene.pose)
    posed = scale * vertices @ rotation.T
    low, high = posed.min(axis=0), posed.max(axis=0)
    translation = np.array([-(low[0] + high[0]) / 2, -(low[1] + high[1]) / 2, -low[2]])
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = scale * rotation, translation
    tri = posed[faces] + translation
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    outward = normals @ rotation.T

    cam = config.camera
    target = np.array([0.0, 0.0, (high[2] - low[2]) / 2])
    elevation = math.radians(
        cam.elevation_deg[0] + (cam.elevation_deg[1] - cam.elevation_deg[0]) * rng.random()
    )
    azimuth = 2 * math.pi * rng.random()
    distance = cam.distance[0] + (cam.distance[1] - cam.distance[0]) * rng.random()
    direction = np.array(
        [
            math.cos(elevation) * math.cos(azimuth),
            math.cos(elevation) * math.sin(azimuth),
            math.sin(elevation),
        ]
    )
    eye = target + distance * direction
    axis = cone_directions(-direction[None], math.radians(cam.jitter_deg), rng)[0]
    look = eye + distance * axis

    to_eye = eye - tri.mean(axis=1)
    to_eye /= np.linalg.norm(to_eye, axis=1, keepdims=True)
    facing = np.einsum("ij,ij->i", to_eye, outward) > math.cos(_GRAZING)
    weights = np.where(facing, area, 0.0)
    if weights.sum() <= 0:
        raise ValueError(f"unit seed {seed}: no face of the object is turned towards the camera")
    cumulative = np.cumsum(weights)
    face = np.minimum(
        np.searchsorted(cumulative, rng.random(n) * cumulative[-1], side="right"), len(faces) - 1
    )
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1
    u, v = np.where(flip, 1 - u, u), np.where(flip, 1 - v, v)
    t = tri[face]
    centers = t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])
    if config.grasps.mode == "se3":
        approaches = cone_directions(-outward[face], config.grasps.cone_angle, rng)
    else:
        approaches = np.tile([0.0, 0.0, -1.0], (n, 1))
    rolls = rng.random(n) * 2 * math.pi
    return {
        "center": centers.astype(np.float32),
        "approach": approaches.astype(np.float32),
        "roll": rolls.astype(np.float32),
        "eye": eye.astype(np.float32),
        "look": look.astype(np.float32),
        "scale": np.float32(scale),
        "object_pose": pose.astype(np.float32),
    }


def _key_data(seed: int) -> np.ndarray:
    """Threefry key data (2 uint32) of the unit's noise, from its seed."""
    return np.random.SeedSequence(seed).generate_state(2, np.uint32)


@functools.partial(jax.jit, static_argnames=("render", "size", "gripper"))
def _observe_unit(
    mesh, table, pose, eye, look, centers, approaches, rolls, key, camera, *, render, size, gripper
):
    """One unit: its scene and camera, then `observation.observe_grasps` (one render, each
    candidate's patch and visibility). The camera's noise is traced: one program for every σ_C."""
    obj = pose_mesh(mesh, pose)
    triangles = jnp.concatenate([obj.triangles, table.triangles])
    valid = jnp.concatenate([obj.valid, table.valid])
    camera_pose = look_at(eye, look)
    frames = jax.vmap(frame_from_approach)(approaches, rolls)
    key = jax.random.wrap_key_data(key)
    seen = observe_grasps(
        triangles, valid, camera_pose, key, centers, frames, camera, render, gripper, size, 16
    )
    return seen.patches, seen.visible, camera_pose, seen.overflow


@functools.partial(jax.jit, static_argnames=("gripper", "settings", "fallback"))
def label_grasps(
    mesh: Mesh,
    pose: jax.Array,
    centers: jax.Array,
    approaches: jax.Array,
    rolls: jax.Array,
    *,
    gripper: Gripper,
    settings: Settings,
    fallback: bool = True,
):
    """The synthesis label program: `GraspResult` of grasps ((n, 3) centres and approaches,
    (n,) rolls, WCS) on `mesh` posed by the (4, 4) `pose`, as the dataset's labels were made
    (without `fallback`, overflowing grasps are only marked; see `label_on_host`)."""
    return batch_quality(
        pose_mesh(mesh, pose), centers, approaches, rolls, gripper, settings, fallback
    )


def _label_kernel(pose, gripper):
    """`label_grasps` of one pose as a `with_fallback` kernel."""

    def kernel(mesh, centers, approaches, rolls, settings, fallback):
        return label_grasps(
            mesh, pose, centers, approaches, rolls,
            gripper=gripper, settings=settings, fallback=fallback,
        )  # fmt: skip

    return kernel


def label_on_host(mesh, pose, centers, approaches, rolls, *, gripper, settings):
    """`label_grasps` with the overflow fallback on the host (`quality.with_fallback`): the same
    labels (to float round-off), from a program that holds one projection kernel, not two."""
    kernel = _label_kernel(pose, gripper)
    return with_fallback(kernel, mesh, (centers, approaches, rolls), settings)


class Synthesizer:
    """Computes the records of work units of one experiment; compiled functions are shared.

    `run(units)` takes units of one object and computes them one per local device at a time: each
    unit's inputs are placed on its device (`jax.sharding.SingleDeviceSharding`) and its programs
    are dispatched asynchronously, so the devices run concurrently. A unit is always the same
    program with the same shapes, on one device, whatever the device count: its bytes do not
    depend on it. (A unit axis sharded with `NamedSharding` ran, but XLA partitions such a program
    differently from the one-device one, and patches differed in the last bits.)

    Attributes (the experiment's scene, for callers that observe it themselves, e.g. with
    `observation.observe_grasps`):
      meshes: the objects, by object id.
      camera: the units' `Camera` (intrinsics of `config.camera`, noise σ_C).
      size: (h, w) the patch window about a contact point's pixel (`observation.footprint_window`).
      render: the rasteriser budget of a whole image.
      table: the table plane z = 0 (a 2 m square; its faces masked out without `scene.table`).
    """

    def __init__(self, config: SynthesisConfig, meshes: dict[str, Mesh]):
        self.config = config
        self.names = list(meshes)
        self.meshes = [meshes[n] for n in self.names]
        self._surfaces: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self.camera = _camera(config)
        self.size = _window(config)
        self.render = RenderSettings(max_blocks=_blocks(self.camera))
        table = _table()
        # Without `scene.table` the table's faces are masked out: same shapes, same programs.
        self.table = table if config.scene.table else table.replace(valid=table.valid & False)
        self.devices = jax.local_devices()
        # Compiled once per (camera, window, gripper, settings, face bucket), shared by instances.
        self._observe = functools.partial(
            _observe_unit, camera=self.camera, render=self.render, size=self.size,
            gripper=config.gripper,
        )  # fmt: skip

    # Host side.

    def surface(self, object_id: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if object_id not in self._surfaces:
            self._surfaces[object_id] = _surface(self.meshes[object_id])
        return self._surfaces[object_id]

    def run(
        self, units: Sequence[Unit], *, label: bool = True
    ) -> list[tuple[dict[str, np.ndarray], dict[str, int]]]:
        """Records and stats of `units` (all of one object), one unit per local device at a time.

        Without `label` the quality program is not run: the records' q and pressure are NaN and
        feasible is False (patches and grasps only, e.g. to re-observe stored grasps).
        """
        units = list(units)
        if not units:
            return []
        if len({u.object_id for u in units}) != 1:
            raise ValueError("Synthesizer.run: give units of one object at a time")
        n_dev = len(self.devices)
        out = []
        for start in range(0, len(units), n_dev):
            out.extend(self._run_group(units[start : start + n_dev], label))
        return out

    def _run_group(
        self, units: list[Unit], label: bool = True
    ) -> list[tuple[dict[str, np.ndarray], dict[str, int]]]:
        """Units of one object, unit i on local device i: each unit is one program on one device,
        the same program whatever the device count, so its bytes are too."""
        object_id = units[0].object_id
        size = self.config.grasps.unit_size
        n_candidates = math.ceil(_OVERSAMPLE * size)
        draws = [
            _sample_unit(u.seed, self.surface(object_id), self.config, n_candidates) for u in units
        ]
        placed = []
        for unit, draw, device in zip(units, draws, self.devices):
            put = functools.partial(jax.device_put, device=SingleDeviceSharding(device))
            mesh = put(self.meshes[object_id])
            pose = put(draw["object_pose"])
            observed = self._observe(  # dispatched asynchronously: the devices run concurrently
                mesh, put(self.table), pose, put(draw["eye"]), put(draw["look"]), put(draw["center"]),
                put(draw["approach"]), put(draw["roll"]), put(_key_data(unit.seed)),
            )  # fmt: skip
            placed.append((put, mesh, pose, observed))
        # Labels, the programs of `label_on_host`: every unit's first pass (`quality.first_pass`)
        # dispatched before any is awaited, the grasps that overflowed redone when the unit is
        # collected (`quality.redo_overflowing`).
        chosen, labels = [], []
        settings = self.config.settings.for_mesh(self.meshes[object_id])
        for draw, (put, mesh, pose, (_, visible, _, _)) in zip(draws, placed):
            pick = _first_visible(np.asarray(visible), size)
            chosen.append(pick)
            grasp = [put(draw[k][pick]) for k in ("center", "approach", "roll")]
            kernel = _label_kernel(pose, self.config.gripper)
            result = kernel(mesh, *grasp, first_pass(settings), False) if label else None
            labels.append((kernel, grasp, result))
        out = []
        for unit, draw, pick, (_, mesh, _, observed), (kernel, grasp, result) in zip(
            units, draws, chosen, placed, labels
        ):
            if label:
                result = redo_overflowing(kernel, mesh, grasp, settings, result)
            else:
                result = _no_labels(size)
            patches, visible, camera_pose, overflow = (np.asarray(x) for x in observed)
            n = unit.size
            pick = pick[:n]
            records = _records(unit, draw, pick, patches, camera_pose, result)
            stats = {
                "occluded": int(np.sum(~visible[pick])),
                "render_overflow": int(overflow),
                "quality_overflow": int(np.sum(np.asarray(result.overflow)[:n])),
            }
            out.append((records, stats))
        return out


def _no_labels(n: int) -> SimpleNamespace:
    """The label fields of `n` grasps that were not labelled (`Synthesizer.run(label=False)`)."""
    nan = np.full(n, np.nan, np.float32)
    return SimpleNamespace(
        q=nan, feasible=np.zeros(n, bool), pressure=nan, overflow=np.zeros(n, bool)
    )


def _records(
    unit: Unit, draw: dict[str, np.ndarray], pick: np.ndarray, patches, camera_pose, result
) -> dict[str, np.ndarray]:
    """The shard records of a unit: its chosen candidates `pick` (indices into the draws and the
    candidates' patches) and their quality `result` (first `unit.size` grasps)."""
    n = unit.size
    return {
        "patch": np.asarray(patches)[pick],
        "q": np.asarray(result.q)[:n],
        "feasible": np.asarray(result.feasible)[:n],
        "pressure": np.asarray(result.pressure)[:n],
        "object_id": np.full(n, unit.object_id, np.int32),
        "scale": np.full(n, draw["scale"], np.float32),
        "object_pose": np.broadcast_to(draw["object_pose"], (n, 4, 4)),
        "camera_pose": np.broadcast_to(np.asarray(camera_pose), (n, 4, 4)),
        "center": draw["center"][pick],
        "approach": draw["approach"][pick],
        "roll": draw["roll"][pick],
        "seed": np.full(n, unit.seed, np.uint64),
        "index": np.arange(n, dtype=np.int32),
    }


def _blocks(camera: Camera) -> int:
    """Rasteriser tile budget for a whole image: the table fills it (one tile per 4 × 4 pixels),
    and a dense scan that fills it as well needs about as many again, front and back."""
    tiles = math.ceil(camera.height / 4) * math.ceil(camera.width / 4)
    return 1 << math.ceil(math.log2(6 * tiles))


def _first_visible(visible: np.ndarray, size: int) -> np.ndarray:
    """Indices of the first `size` visible candidates, in order; occluded ones fill in (and are
    counted as `occluded`) only when too few are visible."""
    order = np.concatenate([np.flatnonzero(visible), np.flatnonzero(~visible)])
    return order[:size]


def _progress(total: int, done: int, quiet: bool):
    """A tqdm bar over grasps (rate and ETA), on stderr; disabled when quiet."""
    from tqdm import tqdm

    return tqdm(
        total=total,
        initial=done,
        unit="grasp",
        disable=quiet,
        file=sys.stderr,
        dynamic_ncols=True,
        smoothing=0.1,
    )


def format_bytes(n: float) -> str:
    """`n` bytes in decimal units: '7.11 GB', '710 TB'."""
    if n < 1000:
        return f"{n:.0f} B"
    for unit in ("kB", "MB", "GB", "TB"):
        n /= 1000
        if n < 1000:
            return f"{n:.3g} {unit}"
    return f"{n / 1000:,.3g} PB" if n < 1e6 else f"{n / 1000:,.0f} PB"


def format_duration(seconds: float) -> str:
    """A duration for people: '42 s', '25 min', '3.2 h', '4.1 days', '3.2 years'."""
    day, year = 86400.0, 365.25 * 86400.0
    if seconds < 60:
        return f"{seconds:.0f} s"
    if seconds < 2 * 3600:
        return f"{seconds / 60:.0f} min"
    if seconds < 2 * day:
        return f"{seconds / 3600:.1f} h"
    if seconds < 2 * year:
        return f"{seconds / day:.1f} days"
    return (
        f"{seconds / year:,.3g} years" if seconds < 1000 * year else f"{seconds / year:,.0f} years"
    )


def describe_size(size: RunSize, out_dir: str | Path) -> str:
    """The announcement of a run's size: grasps, units, bytes on disk and the free space."""
    bound = "at most " if size.upper_bound else ""
    done = f", {format_bytes(size.done_bytes)} of it already there" if size.done_bytes else ""
    return (
        f"synthesising {size.n_grasps:,} grasps of {size.n_objects} objects in {size.n_units:,} "
        f"units into {out_dir}: {bound}{format_bytes(size.total_bytes)} on disk{done} "
        f"({format_bytes(size.free_bytes)} free on {size.disk})"
    )


class DiskSpaceError(DatasetError):
    """The dataset of a run cannot fit the free space of its output disk."""


def check_disk_space(size: RunSize, out_dir: str | Path) -> None:
    """Raises `DiskSpaceError` (naming the projected size and the free space) when the rest of
    the dataset cannot fit its disk."""
    if size.fits:
        return
    bound = " at most" if size.upper_bound else ""
    left = f" more ({format_bytes(size.done_bytes)} are written)" if size.done_bytes else ""
    raise DiskSpaceError(
        f"{out_dir}: the dataset would take{bound} {format_bytes(size.needed_bytes)}{left} "
        f"({size.n_grasps:,} grasps of {RECORD_BYTES:,} bytes in {size.n_units:,} shards), but "
        f"{size.disk} has {format_bytes(size.free_bytes)} free; lower grasps.count or write "
        "the dataset elsewhere"
    )


class _Forecast:
    """The projected time of a run, announced once, from work the run does anyway.

    Work is observed in steps: a group of units (one per local device) or one Ray result, with
    its wall time. A step that compiles (the first of a mesh size bucket; for Ray the first
    result of each worker) is set apart. The rate of the next `steady` steps, whose programs
    were compiled, times the grasps left; and, locally, the first compiling step's time beyond
    that rate is charged once for each mesh size bucket still to come (`pending`; None: unknown).
    """

    def __init__(self, remaining: int, steady: int, pending: set[int] | None):
        self.left = remaining
        self.steady = steady
        self.pending = pending
        self.compiling: tuple[int, float] | None = None
        self.grasps, self.seconds, self.steps = 0, 0.0, 0
        self.units, self.first_steady = 0, 0
        self.announced = False

    def observe(
        self,
        n_grasps: int,
        n_units: int,
        seconds: float,
        compiling: bool,
        bucket: int | None = None,
    ) -> str | None:
        """Record a step; the announcement the first time enough steady steps are in, else None."""
        if self.announced:
            return None
        first_unit, self.units = self.units + 1, self.units + n_units
        self.left -= n_grasps
        if self.pending is not None and bucket is not None:
            self.pending.discard(bucket)
        if compiling:
            self.compiling = self.compiling or (n_grasps, seconds)
            return None
        self.first_steady = self.first_steady or first_unit
        self.grasps, self.seconds, self.steps = (
            self.grasps + n_grasps, self.seconds + seconds, self.steps + 1
        )  # fmt: skip
        if self.steps < self.steady:
            return None
        self.announced = True
        if self.left <= 0:
            return None
        rate = self.grasps / max(self.seconds, 1e-9)
        total = self.left / rate
        units = (
            f"unit {self.units}"
            if self.first_steady == self.units
            else f"units {self.first_steady}–{self.units}"
        )
        text = (
            f"{self.left:,} grasps left at {rate:,.0f} grasps/s (measured on {units} of this run)"
        )
        if self.pending is None:
            text += ", not counting the workers' compiles of new mesh size buckets"
        elif self.pending:
            n_more = len(self.pending)
            each = max(0.0, self.compiling[1] - self.compiling[0] / rate) if self.compiling else 0.0
            total += n_more * each
            text += (
                f", plus ~{format_duration(each)} of compiling for each of {n_more} more mesh "
                f"size bucket{'s' if n_more > 1 else ''}"
            )
        return f"projected time: {format_duration(total)}: {text}"


def synthesize(
    config: SynthesisConfig,
    out_dir: str | Path,
    *,
    backend: str = "local",
    workers: int = 2,
    quiet: bool = False,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Synthesise (or resume) the dataset of `config` into `out_dir`.

    Before anything is loaded or compiled, the dataset's size on disk is projected (`plan_size`)
    and a run that cannot fit the free space there is refused (`DiskSpaceError`); `progress` is
    told the size, then, once the first units after the compiling ones are done, the projected
    time. Units are planned lazily (`UnitPlan`): memory grows with the units done, not planned.

    Args:
      config: the experiment (see `config.SynthesisConfig`).
      out_dir: the dataset folder; an unfinished dataset of the same config there is resumed.
      backend: "local" (all local JAX devices) or "ray" (a Ray cluster: the one `ray.init()` finds,
        else a local one with `workers` CPUs).
      workers: Ray worker processes (backend "ray").
      quiet: no progress bar.
      progress: called with each announcement (one line); None: silent.
    Returns:
      the manifest totals plus "stats" (occluded contact points, render and culling overflows),
      "seconds" and "computed_grasps" of this run (a resumed run computes only what is missing).
    Raises:
      DiskSpaceError: the rest of the dataset cannot fit the free space of `out_dir`'s disk.
    """
    if backend not in ("local", "ray"):
        raise ValueError(f"backend must be 'local' or 'ray', got {backend!r}")
    size = plan_size(config, out_dir)
    check_disk_space(size, out_dir)
    announce = progress or (lambda message: None)
    announce(describe_size(size, out_dir))
    meshes, skipped = load_objects(config)
    names = list(meshes)
    plan = plan_units(names, config)
    writer = DatasetWriter(
        out_dir, config_to_dict(config), metadata={"objects": names}, q_min=config.grasps.q_min
    )
    with writer:
        for file, error in skipped:
            writer.skip(file, error)
        done = writer.done_units()
        todo = (u for u in plan if u.unit_id not in done)
        stats = {"occluded": 0, "render_overflow": 0, "quality_overflow": 0}
        computed = plan.n_grasps - plan.grasps_of(done)
        bar = _progress(plan.n_grasps, plan.n_grasps - computed, quiet)
        start = time.perf_counter()

        def say(message: str | None) -> None:
            if message is not None:
                with bar.external_write_mode():
                    announce(message)

        def store(unit: Unit, records: dict[str, np.ndarray], unit_stats: dict[str, int]) -> None:
            n_dropped = 0
            if not config.grasps.store_discarded:
                keep = records["q"] > config.grasps.q_min
                n_dropped = int(np.sum(~keep))
                records = {k: v[keep] for k, v in records.items()}
            writer.write_unit(unit.unit_id, unit.split, records, n_dropped=n_dropped)
            for key, value in unit_stats.items():
                stats[key] += value
            bar.update(unit.size)

        if backend == "local":
            results = _run_local(config, meshes, plan, done, todo, computed, say)
        else:
            results = _timed(_run_ray(config, todo, workers), computed, workers, say)
        for unit, records, unit_stats in results:
            store(unit, records, unit_stats)
        bar.close()
        seconds = time.perf_counter() - start
        if len(plan.ids & writer.done_units()) == len(plan):  # O(done), the plan is not listed
            totals = writer.finish(expected_units=plan.ids)
        else:
            totals = writer.manifest()["totals"]
    return {**totals, "stats": stats, "seconds": seconds, "computed_grasps": computed}


def _run_local(
    config: SynthesisConfig,
    meshes: dict[str, Mesh],
    plan: UnitPlan,
    done: Iterable[int],
    todo: Iterable[Unit],
    remaining: int,
    say: Callable[[str | None], None],
) -> Iterator[tuple[Unit, dict[str, np.ndarray], dict[str, int]]]:
    """(unit, records, stats) of `todo` on the local devices, one group of units (one per device)
    at a time; `say` gets the projected time once (each group is timed up to the moment the
    caller asks for the next, its writing included)."""
    synth = Synthesizer(config, meshes)
    # Programs are compiled per mesh size bucket (face count): once per bucket.
    bucket = [mesh.n_faces for mesh in synth.meshes]
    pending = {bucket[i] for i in _objects_left(plan, done)}
    forecast = _Forecast(remaining, steady=1, pending=pending)
    compiled: set[int] = set()
    for group in _groups(todo, len(synth.devices)):
        start = time.perf_counter()
        for unit, (records, stats) in zip(group, synth.run(group)):
            yield unit, records, stats
        this = bucket[group[0].object_id]
        seconds = time.perf_counter() - start
        n_grasps = sum(u.size for u in group)
        say(forecast.observe(n_grasps, len(group), seconds, this not in compiled, this))
        compiled.add(this)


def _timed(
    results: Iterable[tuple[Unit, Any, Any]],
    remaining: int,
    workers: int,
    say: Callable[[str | None], None],
) -> Iterator[tuple[Unit, Any, Any]]:
    """Ray results passed through, timed between arrivals; `say` gets the projected time once
    (the first result of each worker compiles)."""
    forecast = _Forecast(remaining, steady=workers, pending=None)
    last = time.perf_counter()
    for index, result in enumerate(results):
        yield result
        now = time.perf_counter()
        say(forecast.observe(result[0].size, 1, now - last, compiling=index < workers))
        last = now


def _objects_left(plan: UnitPlan, done: Iterable[int]) -> list[int]:
    """Object ids with units not in `done` (work in the units done, not the plan)."""
    finished = collections.Counter(unit.object_id for unit in map(plan.get, done) if unit)
    return [i for i, n in enumerate(plan.chunks) if n > finished[i]]


def _groups(units: Iterable[Unit], size: int) -> Iterator[list[Unit]]:
    """Consecutive units of one object, `size` at a time (a plan lists the objects in order)."""
    for _, same_object in itertools.groupby(units, key=lambda unit: unit.object_id):
        while group := list(itertools.islice(same_object, size)):
            yield group


# Ray: each worker process builds its own Synthesizer once (meshes, compiles) and computes units.

_WORKER: dict[str, Any] = {}


def _ray_unit(config_data: dict[str, Any], unit: Unit, cache_dir: str | None = None):
    from vacgrasp_jax.data.config import config_from_dict

    key = repr(sorted(config_data.items()))
    if _WORKER.get("key") != key:
        if cache_dir and not _WORKER:
            # The driver's compile cache, so that workers on its machine compile once too.
            from vacgrasp_jax.cache import enable_compilation_cache

            enable_compilation_cache(cache_dir)
        config = config_from_dict(config_data)
        meshes, _ = load_objects(config)
        _WORKER.update(key=key, synth=Synthesizer(config, meshes))
    [(records, stats)] = _WORKER["synth"].run([unit])
    return unit, records, stats


def _run_ray(config: SynthesisConfig, units: Iterable[Unit], workers: int):
    """Compute `units` as Ray tasks (one unit each, results streamed back as they finish).

    Tasks are submitted as results come back, two per cluster CPU at most, so the driver holds a
    bounded number of them however many units are planned.
    """
    try:
        import ray
    except ImportError as error:
        raise ImportError("backend 'ray' needs Ray: pip install 'vacgrasp_jax[ray]'") from error
    started = not ray.is_initialized()
    if started:
        ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
    try:
        task = ray.remote(num_cpus=1)(_ray_unit)
        data = ray.put(config_to_dict(config))
        cache = jax.config.jax_compilation_cache_dir
        in_flight = 2 * max(workers, int(ray.cluster_resources().get("CPU", workers)))
        units = iter(units)
        pending = [task.remote(data, u, cache) for u in itertools.islice(units, in_flight)]
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            pending.extend(task.remote(data, u, cache) for u in itertools.islice(units, 1))
            yield ray.get(ready[0])
    finally:
        if started:
            ray.shutdown()

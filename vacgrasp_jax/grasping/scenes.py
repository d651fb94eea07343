"""Clutter scenes of complexity Level 1–9 (paper Section VII-B, Table I), settled by MuJoCo.

A scene is ten objects (by default) of one NSVR class on a table, in one of three distributions,
made from a seed:

  Level = 3 · complexity + distribution + 1, with complexity 0, 1, 2 for the NSVR classes Basic
  (NSVR < 2.6), Typical (2.6 ≤ NSVR < 3.5) and Complex (NSVR ≥ 3.5) of eq. (14), and distribution
  0, 1, 2 for
    isolated: SE(2) poses on the table (the object's own mesh frame, z up, turned about z), every
      pair of footprints at least `isolated_gap` (5 cm) apart;
    multiple: SE(2) poses packed together, each object's footprint within `multiple_gap` (1 cm)
      of a neighbour's, none overlapping (objects are slid in from outside until a small gap);
    stacked: random SE(3) orientations dropped one by one into a bin, which is then removed, and
      the pile settled (after the method of [9]: VGN/GIGA's "pile" scenes).
  Isolated and multiple scenes are settled too, so every object rests stably; their gap rules are
  checked on the settled poses, and a layout that breaks them is drawn again (up to
  `max_attempts` times, each logged).

Footprints are an object's outline seen from above: its surface points, projected on the table,
on a grid of `footprint_cell` (2 mm) cells; a gap is the distance between two footprints' cell
centres less one cell, so it is known to about ±2 mm.

Objects come from a mesh folder (`meshes.load_folder`) or the embedded set (`objects`), sorted by
name, grouped by NSVR class; a scene draws its objects from its class without replacement, or with
replacement when the class has fewer than it needs, and rescales each uniformly within
`SceneConfig.scale`. Every random choice comes from `np.random.SeedSequence([seed, level,
attempt])`: the same seed, level, objects, configuration and MuJoCo/CoACD versions give the same
scene.

A scene is saved as JSON (`save_scene`, `load_scene`): mesh names and content hashes, scales,
poses, the level and seed, the configuration and the log of every settle.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import warnings
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from vacgrasp_jax.errors import VacgraspError
from vacgrasp_jax.grasping.physics import (
    Body,
    CollisionShape,
    PhysicsConfig,
    collision_shape,
    drop_pile,
    mesh_hash,
    settle,
)
from vacgrasp_jax.world.meshes import NSVR_COMPLEX, NSVR_TYPICAL, MeshError, nsvr_class

__all__ = [
    "COMPLEXITIES",
    "DISTRIBUTIONS",
    "LEVELS",
    "PENETRATION_TOLERANCE",
    "Scene",
    "SceneConfig",
    "SceneError",
    "SceneObject",
    "complexity_of",
    "footprint_gaps",
    "level_of",
    "level_parts",
    "load_scene",
    "make_level",
    "make_scene",
    "object_library",
    "remove_object",
    "save_scene",
    "scene_bodies",
]

# Table I: rows (complexity) and columns (distribution), in index order.
COMPLEXITIES = ("Basic", "Typical", "Complex")
DISTRIBUTIONS = ("isolated", "multiple", "stacked")
LEVELS = tuple(range(1, 10))
# Deepest contact between collision shapes in a settled scene that counts as resting, not
# interpenetrating [m] (MuJoCo's soft contacts sink ~0.1–0.5 mm at the default `solref`).
PENETRATION_TOLERANCE = 0.002
SCENE_FORMAT = "vacgrasp-scene"
SCENE_VERSION = 1
EMBEDDED = "embedded"
# Gap targets of a packed (multiple) layout [m]: a new object stops this far from its neighbour.
_PACK_GAP = (0.002, 0.006)
# Largest number of surface points kept per object for footprints.
_MAX_POINTS = 60_000


class SceneError(VacgraspError, ValueError):
    """A scene that cannot be made or read; the message says why (one line)."""


class _NoRoom(SceneError):
    """A layout that does not fit on the table (the next attempt draws other objects)."""


# -------------------------------------------------------------------------------------------------
# Levels (Table I).


def complexity_of(nsvr: float) -> str:
    """The Table I complexity (NSVR class) of an object: "Basic", "Typical" or "Complex"."""
    return nsvr_class(nsvr)


def level_of(complexity: str | int, distribution: str | int) -> int:
    """Table I's level: 3 · complexity index + distribution index + 1 (1–9).

    Args:
      complexity: "Basic", "Typical", "Complex" or its index 0–2.
      distribution: "isolated", "multiple", "stacked" or its index 0–2.
    """
    c = _index(complexity, COMPLEXITIES, "complexity")
    d = _index(distribution, DISTRIBUTIONS, "distribution")
    return 3 * c + d + 1


def level_parts(level: int) -> tuple[str, str]:
    """(complexity, distribution) of a Table I level 1–9.

    Raises:
      SceneError: `level` is not an integer in 1–9.
    """
    if isinstance(level, bool) or not isinstance(level, int | np.integer) or level not in LEVELS:
        raise SceneError(f"level must be an integer 1–9 (Table I), got {level!r}")
    c, d = divmod(int(level) - 1, 3)
    return COMPLEXITIES[c], DISTRIBUTIONS[d]


def _index(value: str | int, names: tuple[str, ...], what: str) -> int:
    if isinstance(value, str):
        if value not in names:
            raise SceneError(f"unknown {what} {value!r}; one of {', '.join(names)}")
        return names.index(value)
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or not 0 <= value < 3:
        raise SceneError(f"{what} index must be 0, 1 or 2, got {value!r}")
    return int(value)


# -------------------------------------------------------------------------------------------------
# Configuration and the scene record.


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """How scenes are made; SI units.

    Attributes:
      n_objects: objects per scene (paper: 10 per clutter).
      n_clutters: scenes per level made by `make_level` (paper: 5).
      scale: [min, max] of each object's uniform random rescaling.
      isolated_gap: [m] least footprint gap between any two objects of an isolated scene.
      multiple_gap: [m] most footprint gap from each object of a multiple scene to its nearest
        neighbour.
      footprint_cell: [m] the footprint grid.
      pieces: collision shapes: "coacd" (convex decomposition, cached) or "hull" (one convex hull
        per object: instant, exact only for convex objects).
      max_attempts: layouts drawn before giving up on a scene whose gap rules fail after settling.
      physics: the table, contact model and rest criteria (`physics.PhysicsConfig`).
    """

    n_objects: int = 10
    n_clutters: int = 5
    scale: tuple[float, float] = (0.8, 1.2)
    isolated_gap: float = 0.05
    multiple_gap: float = 0.01
    footprint_cell: float = 0.002
    pieces: str = "coacd"
    max_attempts: int = 5
    physics: PhysicsConfig = PhysicsConfig()

    def __post_init__(self):
        problems = []
        if (
            isinstance(self.n_objects, bool)
            or not isinstance(self.n_objects, int)
            or self.n_objects < 1
        ):
            problems.append(f"n_objects must be a positive integer, got {self.n_objects!r}")
        if (
            isinstance(self.n_clutters, bool)
            or not isinstance(self.n_clutters, int)
            or self.n_clutters < 1
        ):
            problems.append(f"n_clutters must be a positive integer, got {self.n_clutters!r}")
        lo, hi = self.scale
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
            problems.append(f"scale must be [min, max] with 0 < min <= max, got {list(self.scale)}")
        if self.pieces not in ("coacd", "hull"):
            problems.append(f"pieces must be 'coacd' or 'hull', got {self.pieces!r}")
        for name in ("isolated_gap", "multiple_gap", "footprint_cell"):
            if not getattr(self, name) > 0:
                problems.append(f"{name} must be > 0, got {getattr(self, name)!r}")
        if problems:
            raise SceneError("SceneConfig: " + "; ".join(problems))


@dataclasses.dataclass(frozen=True)
class SceneObject:
    """One object of a scene.

    Attributes:
      name: mesh name (file stem in its folder, or embedded object name).
      mesh_hash: `physics.mesh_hash` of the mesh as loaded.
      nsvr: its NSVR (eq. 14).
      scale: its uniform rescaling.
      position: (3,) its mesh frame's origin in the world [m] (table top at z = 0).
      quaternion: (4,) its mesh frame's orientation (w, x, y, z).
    """

    name: str
    mesh_hash: str
    nsvr: float
    scale: float
    position: tuple[float, float, float]
    quaternion: tuple[float, float, float, float]


@dataclasses.dataclass(frozen=True)
class Scene:
    """A settled clutter scene.

    Attributes:
      level: Table I level 1–9.
      seed: the seed it was made from.
      source: where its meshes came from: "embedded", or the mesh folder as it was given.
      objects: the objects at rest (objects that left the table are not among them: see `log`).
      log: one entry per settle ("make" attempts, "remove"), with `physics.SettleLog`'s fields.
      config: the `SceneConfig` it was made with, as a dict.
      versions: MuJoCo's and CoACD's versions (settled poses depend on them).
    """

    level: int
    seed: int
    source: str
    objects: tuple[SceneObject, ...]
    log: tuple[dict, ...] = ()
    config: dict = dataclasses.field(default_factory=dict)
    versions: dict = dataclasses.field(default_factory=dict)

    @property
    def complexity(self) -> str:
        return level_parts(self.level)[0]

    @property
    def distribution(self) -> str:
        return level_parts(self.level)[1]

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": SCENE_FORMAT,
            "version": SCENE_VERSION,
            "level": self.level,
            "complexity": self.complexity,
            "distribution": self.distribution,
            "seed": self.seed,
            "source": self.source,
            "objects": [dataclasses.asdict(o) for o in self.objects],
            "log": list(self.log),
            "config": self.config,
            "versions": self.versions,
        }


def save_scene(scene: Scene, path: str | os.PathLike) -> Path:
    """Write a scene as JSON (see `Scene.to_dict`); returns the path."""
    path = Path(path)
    lines = []
    for key, value in scene.to_dict().items():
        if isinstance(value, list) and value:  # objects and log entries: one per line
            rows = ",\n".join(f"  {json.dumps(item)}" for item in value)
            lines.append(f' "{key}": [\n{rows}\n ]')
        else:
            lines.append(f" {json.dumps(key)}: {json.dumps(value)}")
    path.write_text("{\n" + ",\n".join(lines) + "\n}\n")
    return path


def load_scene(path: str | os.PathLike) -> Scene:
    """Read a scene file written by `save_scene`.

    Raises:
      SceneError: missing or unreadable file, not JSON, not a scene file, or a field missing or of
        the wrong kind.
    """
    path = Path(path)
    if not path.is_file():
        raise SceneError(f"{path}: file not found")
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as error:
        raise SceneError(f"{path}: cannot read ({error})") from None
    except json.JSONDecodeError as error:
        raise SceneError(f"{path}: not JSON ({error})") from None
    if not isinstance(data, dict) or data.get("format") != SCENE_FORMAT:
        raise SceneError(f'{path}: not a scene file (no "format": "{SCENE_FORMAT}")')
    if data.get("version") != SCENE_VERSION:
        raise SceneError(
            f"{path}: scene format version {data.get('version')!r} (this reads {SCENE_VERSION})"
        )
    try:
        objects = tuple(
            SceneObject(
                name=str(o["name"]),
                mesh_hash=str(o["mesh_hash"]),
                nsvr=float(o["nsvr"]),
                scale=float(o["scale"]),
                position=tuple(float(x) for x in o["position"]),
                quaternion=tuple(float(x) for x in o["quaternion"]),
            )
            for o in data["objects"]
        )
        scene = Scene(
            level=int(data["level"]),
            seed=int(data["seed"]),
            source=str(data["source"]),
            objects=objects,
            log=tuple(data.get("log", ())),
            config=dict(data.get("config", {})),
            versions=dict(data.get("versions", {})),
        )
    except (KeyError, TypeError, ValueError) as error:
        raise SceneError(f"{path}: malformed scene ({type(error).__name__}: {error})") from None
    if any(len(o.position) != 3 or len(o.quaternion) != 4 for o in objects):
        raise SceneError(f"{path}: malformed scene (positions need 3 values, quaternions 4)")
    level_parts(scene.level)
    return scene


def _config_dict(config: SceneConfig) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(config)))


def _config_from_dict(data: Mapping) -> SceneConfig:
    """Rebuild a `SceneConfig` from a scene file's "config" (unknown keys are ignored)."""
    from vacgrasp_jax.grasping.physics import DecompositionConfig

    if not data:
        return SceneConfig()
    physics = dict(data.get("physics", {}))
    decomposition = DecompositionConfig(**physics.pop("decomposition", {}))
    for key in ("friction", "solref"):
        if key in physics:
            physics[key] = tuple(physics[key])
    fields = {f.name for f in dataclasses.fields(SceneConfig)} - {"physics"}
    kwargs = {k: v for k, v in data.items() if k in fields}
    if "scale" in kwargs:
        kwargs["scale"] = tuple(kwargs["scale"])
    return SceneConfig(**kwargs, physics=PhysicsConfig(**physics, decomposition=decomposition))


# -------------------------------------------------------------------------------------------------
# Objects.


def object_library(
    folder: str | os.PathLike | None = None, units: str = "m"
) -> dict[str, trimesh.Trimesh]:
    """Name -> mesh [m] of the objects scenes are drawn from, sorted by name.

    Args:
      folder: a mesh folder (`meshes.load_folder`'s layouts, read by `meshes.load_trimesh`;
        files that fail to load are skipped with a warning), or None for the embedded objects
        (built once per process and shared: do not modify them).
      units: the folder's unit.
    Raises:
      SceneError: the folder is missing or holds no usable mesh.
    """
    if folder is None:
        return dict(_embedded_library())
    from vacgrasp_jax.world.meshes import MeshWarning, load_trimesh, mesh_files

    try:
        files = mesh_files(folder)
    except MeshError as error:
        raise SceneError(str(error)) from None
    library = {}
    for name, file in files.items():
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", MeshWarning)  # open meshes: hull inertia
                library[name] = load_trimesh(file, units=units)
        except MeshError as error:
            warnings.warn(f"skipped {file}: {error}", MeshWarning, stacklevel=2)
    if not library:
        raise SceneError(f"{folder}: none of its {len(files)} mesh files could be loaded")
    return library


@functools.lru_cache(maxsize=1)
def _embedded_library() -> dict[str, trimesh.Trimesh]:
    # Built once per process (shared: callers must not modify the meshes).
    from vacgrasp_jax.world.objects import OBJECT_NAMES, make_object

    return {name: make_object(name) for name in sorted(OBJECT_NAMES)}


def _nsvr(mesh: trimesh.Trimesh) -> float:
    volume = abs(float(mesh.volume))
    return math.inf if volume <= 0 else math.sqrt(float(mesh.area)) / math.cbrt(volume)


def _pick(
    library: Mapping[str, trimesh.Trimesh], complexity: str, n: int, rng: np.random.Generator
) -> list[str]:
    names = sorted(
        name for name, mesh in library.items() if complexity_of(_nsvr(mesh)) == complexity
    )
    if not names:
        bounds = {"Basic": f"NSVR < {NSVR_TYPICAL}", "Typical": f"{NSVR_TYPICAL} <= NSVR < {NSVR_COMPLEX}",
                  "Complex": f"NSVR >= {NSVR_COMPLEX}"}  # fmt: skip
        raise SceneError(
            f"no {complexity} objects ({bounds[complexity]}) among the {len(library)} objects"
        )
    chosen = rng.choice(len(names), size=n, replace=len(names) < n)
    return [names[i] for i in chosen]


# -------------------------------------------------------------------------------------------------
# Footprints.


def _surface_points(mesh: trimesh.Trimesh, cell: float) -> np.ndarray:
    """(n, 3) vertices plus seeded surface samples about 0.7 footprint cells apart [m]."""
    count = int(min(_MAX_POINTS, math.ceil(float(mesh.area) / (0.7 * cell) ** 2)))
    samples, _ = trimesh.sample.sample_surface(mesh, count, seed=0)
    return np.concatenate([np.asarray(mesh.vertices, np.float64), np.asarray(samples, np.float64)])


_KEY_OFFSET = 1 << 30


def _unique_cells(points_xy: np.ndarray, cell: float) -> np.ndarray:
    """(m, 2) int64 indices of the grid cells the points fall in, sorted by key."""
    ij = np.floor(points_xy / cell).astype(np.int64) + _KEY_OFFSET
    keys = np.unique((ij[:, 0] << 31) | ij[:, 1])  # 1-D unique: ~10× faster than axis=0
    return np.stack([(keys >> 31) - _KEY_OFFSET, (keys & ((1 << 31) - 1)) - _KEY_OFFSET], axis=1)


def _outline(ij: np.ndarray) -> np.ndarray:
    """Mask of the cells with a 4-neighbour outside the set (the footprint's outline)."""
    keys = ((ij[:, 0] + _KEY_OFFSET) << 31) | (ij[:, 1] + _KEY_OFFSET)
    edge = np.zeros(len(ij), bool)
    for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        other = ((ij[:, 0] + di + _KEY_OFFSET) << 31) | (ij[:, 1] + dj + _KEY_OFFSET)
        where = np.searchsorted(keys, other).clip(max=len(keys) - 1)
        edge |= keys[where] != other
    return edge


@dataclasses.dataclass
class _Footprint:
    """An object's footprint: the centres of its grid cells and of its outline's cells [m]."""

    cells: np.ndarray
    outline: np.ndarray
    _tree: cKDTree | None = None

    @classmethod
    def of(cls, points_xy: np.ndarray, cell: float) -> _Footprint:
        ij = _unique_cells(points_xy, cell)
        centres = (ij + 0.5) * cell
        return cls(centres, centres[_outline(ij)])

    @property
    def tree(self) -> cKDTree:
        if self._tree is None:
            self._tree = cKDTree(self.cells)
        return self._tree

    @functools.cached_property
    def circle(self) -> tuple[np.ndarray, float]:
        """A circle (centre, radius [m]) around every cell centre."""
        centre = 0.5 * (self.cells.min(axis=0) + self.cells.max(axis=0))
        return centre, float(np.linalg.norm(self.cells - centre, axis=1).max())


def _gap(a: _Footprint, b: _Footprint, cell: float) -> float:
    """Footprint gap [m]: the nearest cell centres less a cell. Outlines are matched against the
    other's whole footprint, both ways, so a footprint inside another counts as overlapping."""
    d_ab = float(b.tree.query(a.outline, k=1)[0].min())
    d_ba = float(a.tree.query(b.outline, k=1)[0].min())
    return min(d_ab, d_ba) - cell


def _closer_than(a: _Footprint, b: _Footprint, gap: float, cell: float) -> bool:
    """Whether `_gap(a, b) < gap`, skipping the search where the bounding circles are far apart."""
    (ca, ra), (cb, rb) = a.circle, b.circle
    if float(np.linalg.norm(ca - cb)) - ra - rb - cell >= gap:
        return False
    bound = gap + cell
    for one, other in ((a, b), (b, a)):
        distance = other.tree.query(one.outline, k=1, distance_upper_bound=bound)[0]
        if float(distance.min()) - cell < gap:
            return True
    return False


def _rotation(quaternion) -> np.ndarray:
    """(3, 3) rotation of a (w, x, y, z) quaternion (normalised)."""
    return trimesh.transformations.quaternion_matrix(quaternion)[:3, :3]


def _yaw_quaternion(yaw: float) -> np.ndarray:
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def _footprint(points: np.ndarray, scale: float, position, quaternion, cell: float) -> _Footprint:
    """The footprint of surface points (n, 3) [m, scale 1] at a pose."""
    world = (points * scale) @ trimesh.transformations.quaternion_matrix(quaternion)[
        :3, :3
    ].T + np.asarray(position)
    return _Footprint.of(world[:, :2], cell)


def footprint_gaps(
    scene: Scene, library: Mapping[str, trimesh.Trimesh] | None = None, cell: float | None = None
) -> np.ndarray:
    """(n, n) footprint gaps between the scene's objects [m] (see the module docstring).

    The diagonal is inf; 0 means neighbouring cells (touching, to within a cell), −cell a shared
    cell (overlapping).

    Args:
      scene: the scene.
      library: its meshes (default: `scene_library(scene)`).
      cell: the grid [m] (default the scene's `footprint_cell`).
    """
    library = scene_library(scene) if library is None else library
    cell = cell or float(scene.config.get("footprint_cell", SceneConfig.footprint_cell))
    prints = [
        _footprint(_surface_points(library[o.name], cell), o.scale, o.position, o.quaternion, cell)
        for o in scene.objects
    ]
    return _gap_matrix(prints, cell)


def _gap_matrix(prints: Sequence[_Footprint], cell: float) -> np.ndarray:
    n = len(prints)
    gaps = np.full((n, n), np.inf)
    for i in range(n):
        for j in range(i + 1, n):
            gaps[i, j] = gaps[j, i] = _gap(prints[i], prints[j], cell)
    return gaps


def _layout_problem(gaps: np.ndarray, distribution: str, config: SceneConfig) -> str | None:
    """Why a settled layout breaks its distribution's gap rule (None when it keeps it)."""
    n = len(gaps)
    if n < 2:
        return None
    if distribution == "isolated":
        worst = float(np.min(gaps))
        if worst < config.isolated_gap:
            return f"two footprints {worst * 100:.1f} cm apart (isolated needs >= {config.isolated_gap * 100:g} cm)"
    elif distribution == "multiple":
        if float(np.min(gaps)) < -0.5 * config.footprint_cell:
            return "two footprints overlap"
        nearest = float(np.max(np.min(gaps, axis=1)))
        if nearest > config.multiple_gap:
            return (
                f"an object {nearest * 100:.1f} cm from its nearest neighbour (multiple needs <= "
                f"{config.multiple_gap * 100:g} cm)"
            )
    return None


# -------------------------------------------------------------------------------------------------
# Layouts.


@dataclasses.dataclass
class _Item:
    """An object to place: its mesh, shape and scale, and its surface points in its mesh frame."""

    name: str
    mesh: trimesh.Trimesh
    shape: CollisionShape
    scale: float
    points: np.ndarray  # (n, 3) [m], scale 1
    top: _Footprint | None = dataclasses.field(default=None, init=False)

    def plan(self, cell: float) -> tuple[np.ndarray, np.ndarray]:
        """(cells, outline) of the rest-pose footprint about the mesh origin, on a grid of cell / 2 [m].

        In an SE(2) layout the footprint is only turned and moved, never projected again.
        """
        if self.top is None:
            self.top = _Footprint.of(self.points[:, :2] * self.scale, cell / 2)
        return self.top.cells, self.top.outline


def _turn(points_xy: np.ndarray, yaw: float, xy) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return points_xy @ np.array([[c, s], [-s, c]]) + np.asarray(xy)


def _rest_height(item: _Item) -> float:
    """z of the mesh frame that sets the object's lowest point 0.5 mm above the table."""
    return -item.shape.bottom * item.scale + 0.0005


def _inside_table(cells: np.ndarray, config: SceneConfig, margin: float = 0.01) -> bool:
    half = config.physics.table_size / 2 - margin
    return bool(np.all(np.abs(cells) <= half))


def _place_isolated(items: Sequence[_Item], rng: np.random.Generator, config: SceneConfig):
    """SE(2) poses with every footprint gap >= isolated_gap + 5 mm (rejection sampling, largest
    objects first; the 5 mm leave room for settling)."""
    cell, half = config.footprint_cell, config.physics.table_size / 2
    need = config.isolated_gap + 0.005
    order = sorted(range(len(items)), key=lambda i: -items[i].shape.radius * items[i].scale)
    poses: list = [None] * len(items)
    placed: list[_Footprint] = []
    for i in order:
        item = items[i]
        fine, outline = item.plan(cell)
        reach = half - 0.5 * float(np.abs(fine).max(initial=0.0))
        for _ in range(1000):
            yaw = float(rng.uniform(-math.pi, math.pi))
            xy = rng.uniform(-reach, reach, size=2)
            edge = _turn(outline, yaw, xy)
            if not _inside_table(edge, config):
                continue
            candidate = _Footprint.of(_turn(fine, yaw, xy), cell)
            if any(_closer_than(candidate, p, need, cell) for p in placed):
                continue
            poses[i] = (np.array([xy[0], xy[1], _rest_height(item)]), _yaw_quaternion(yaw))
            placed.append(candidate)
            break
        else:
            raise _NoRoom(
                f"cannot place {len(items)} objects {config.isolated_gap * 100:g} cm apart on a "
                f"{config.physics.table_size:g} m table (fewer or smaller objects, or a larger table)"
            )
    return poses


def _place_multiple(items: Sequence[_Item], rng: np.random.Generator, config: SceneConfig):
    """SE(2) poses packed together: each object slides in from outside until a small gap.

    Sliding is sphere tracing: the footprint distance changes no faster than the translation, so
    a step of (distance − target) never jumps through a neighbour.
    """
    cell = config.footprint_cell
    poses: list = [None] * len(items)
    placed: list[_Footprint] = []
    for i, item in enumerate(items):
        fine, outline = item.plan(cell)
        radius = float(np.linalg.norm(fine, axis=1).max(initial=0.0))
        for _ in range(200):
            yaw = float(rng.uniform(-math.pi, math.pi))
            if not placed:
                xy = rng.uniform(-0.02, 0.02, size=2)
                candidate = _Footprint.of(_turn(fine, yaw, xy), cell)
                break
            union = _Footprint(np.concatenate([p.cells for p in placed]), np.zeros((0, 2)))
            center = union.cells.mean(axis=0)
            extent = float(np.max(np.linalg.norm(union.cells - center, axis=1)))
            angle = rng.uniform(0, 2 * math.pi)
            direction = np.array([math.cos(angle), math.sin(angle)])
            target = rng.uniform(*_PACK_GAP)
            travel = extent + radius + 0.05
            start = center + direction * travel
            t, hit = 0.0, False
            for _ in range(100):
                if t > 2 * travel:
                    break
                edge = _turn(outline, yaw, start - t * direction)
                gap = float(union.tree.query(edge, k=1)[0].min()) - cell
                if gap <= target + 0.0005:
                    hit = True
                    break
                t += gap - target
            if not hit:
                continue
            xy = start - t * direction
            candidate = _Footprint.of(_turn(fine, yaw, xy), cell)
            gaps = [_gap(candidate, p, cell) for p in placed]
            if min(gaps) >= 0.5 * cell and _inside_table(candidate.cells, config):
                break
        else:
            raise _NoRoom(
                f"cannot pack {len(items)} objects on a {config.physics.table_size:g} m table "
                "(fewer or smaller objects, or a larger table)"
            )
        poses[i] = (np.array([xy[0], xy[1], _rest_height(item)]), _yaw_quaternion(yaw))
        placed.append(candidate)
    return poses


def _random_quaternion(rng: np.random.Generator) -> np.ndarray:
    """Uniform on SO(3) (Shoemake): (w, x, y, z)."""
    u1, u2, u3 = rng.uniform(size=3)
    a, b = math.sqrt(1 - u1), math.sqrt(u1)
    x, y = a * math.sin(2 * math.pi * u2), a * math.cos(2 * math.pi * u2)
    z, w = b * math.sin(2 * math.pi * u3), b * math.cos(2 * math.pi * u3)
    return np.array([w, x, y, z])


# -------------------------------------------------------------------------------------------------
# Making, removing.


def _versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version

    found = {}
    for package in ("mujoco", "coacd"):
        try:
            if package == "mujoco":
                import mujoco

                found[package] = mujoco.__version__
            else:
                found[package] = version(package)
        except (ImportError, PackageNotFoundError):
            found[package] = None
    return found


def _resolve_library(objects) -> tuple[dict[str, trimesh.Trimesh], str]:
    if objects is None:
        return object_library(None), EMBEDDED
    if isinstance(objects, Mapping):
        return dict(objects), "custom"
    return object_library(objects), str(objects)


def _shape(
    name: str, mesh: trimesh.Trimesh, config: SceneConfig, cache, shapes: dict
) -> CollisionShape:
    if name not in shapes:
        shapes[name] = collision_shape(
            mesh, name, config.physics.decomposition, cache_dir=cache, pieces=config.pieces
        )
    return shapes[name]


def _settle_layout(
    items: Sequence[_Item], distribution: str, rng: np.random.Generator, config: SceneConfig
) -> tuple[list[tuple[_Item, Body]], dict]:
    """Lay items out, settle them, check the gap rule: (the items at rest with their bodies, the
    log entry; its "problem" is None when the layout is kept). Raises _NoRoom."""
    if distribution == "stacked":
        bodies = [Body(it.shape, it.scale, np.zeros(3), _random_quaternion(rng)) for it in items]
        settled, settle_log = drop_pile(bodies, rng, config.physics)
    else:
        place = _place_isolated if distribution == "isolated" else _place_multiple
        poses = place(items, rng, config)
        bodies = [Body(it.shape, it.scale, p, q) for it, (p, q) in zip(items, poses)]
        settled, settle_log = settle(bodies, config.physics)
    kept = [(it, b) for it, b in zip(items, settled) if b is not None]
    entry = {"event": "make", **settle_log.to_dict()}
    problem = None
    if distribution != "stacked":
        cell = config.footprint_cell
        gaps = _gap_matrix(
            [_footprint(it.points, it.scale, b.position, b.quaternion, cell) for it, b in kept],
            cell,
        )
        problem = _layout_problem(gaps, distribution, config)
        finite = gaps[np.isfinite(gaps)]
        entry["min_gap"] = float(finite.min()) if finite.size else None
        entry["max_nearest_gap"] = float(np.max(np.min(gaps, axis=1))) if len(gaps) > 1 else None
    if problem is None and not settle_log.settled:
        problem = "did not come to rest within the step cap"
    entry["problem"] = problem
    return kept, entry


def make_scene(
    level: int,
    seed: int = 0,
    objects: str | os.PathLike | Mapping[str, trimesh.Trimesh] | None = None,
    config: SceneConfig = SceneConfig(),
    cache_dir: str | os.PathLike | None | bool = True,
    progress: Callable[[str], None] | None = None,
) -> Scene:
    """Make and settle one clutter scene of a Table I level.

    Args:
      level: 1–9.
      seed: the scene's seed (any integer >= 0).
      objects: a mesh folder, a dict name -> mesh [m] (recorded as source "custom"), or None for
        the embedded objects.
      config: see `SceneConfig`.
      cache_dir: the convex-decomposition cache (see `physics.convex_decomposition`).
      progress: called with a line of text at each stage.
    Returns:
      the settled scene; its log has one entry per attempt.
    Raises:
      SceneError: a bad level or seed, no objects of the level's class, or no layout that keeps
        the gap rules (or fits on the table) in `max_attempts` attempts.
    """
    complexity, distribution = level_parts(level)
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise SceneError(f"seed must be an integer >= 0, got {seed!r}")
    say = progress or (lambda _: None)
    library, source = _resolve_library(objects)
    shapes: dict[str, CollisionShape] = {}
    points: dict[str, np.ndarray] = {}
    log: list[dict] = []
    for attempt in range(1, config.max_attempts + 1):
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(level), attempt - 1]))
        names = _pick(library, complexity, config.n_objects, rng)
        scales = rng.uniform(*config.scale, size=len(names))
        items = []
        for name, scale in zip(names, scales):
            if name not in shapes:
                say(f"collision shape {len(shapes) + 1}: {name}")
            shape = _shape(name, library[name], config, cache_dir, shapes)
            if name not in points:
                points[name] = _surface_points(library[name], config.footprint_cell)
            items.append(_Item(name, library[name], shape, float(scale), points[name]))
        say(f"level {level} ({complexity}, {distribution}), seed {seed}, attempt {attempt}")
        try:
            kept, entry = _settle_layout(items, distribution, rng, config)
        except _NoRoom as error:  # these objects at these scales: draw again
            kept, entry = [], {"event": "make", "problem": str(error)}
        log.append({"event": "make", "attempt": attempt, **entry})
        if entry["problem"] is not None:
            say(f"attempt {attempt} rejected: {entry['problem']}")
            continue
        objects_at_rest = tuple(
            SceneObject(
                name=it.name,
                mesh_hash=it.shape.mesh_hash,
                nsvr=round(_nsvr(it.mesh), 6),
                scale=float(it.scale),
                position=tuple(float(x) for x in b.position),
                quaternion=tuple(float(x) for x in b.quaternion),
            )
            for it, b in kept
        )
        return Scene(
            level=int(level),
            seed=int(seed),
            source=source,
            objects=objects_at_rest,
            log=tuple(log),
            config=_config_dict(config),
            versions=_versions(),
        )
    raise SceneError(
        f"level {level} seed {seed}: no layout kept the {distribution} rules in "
        f"{config.max_attempts} attempts (last: {log[-1]['problem']})"
    )


def make_level(
    level: int,
    objects: str | os.PathLike | Mapping[str, trimesh.Trimesh] | None = None,
    config: SceneConfig = SceneConfig(),
    first_seed: int = 0,
    cache_dir: str | os.PathLike | None | bool = True,
    progress: Callable[[str], None] | None = None,
) -> list[Scene]:
    """`config.n_clutters` scenes of one level, seeds first_seed, first_seed + 1, …"""
    library, source = _resolve_library(objects)
    scenes = []
    for k in range(config.n_clutters):
        scene = make_scene(level, first_seed + k, library, config, cache_dir, progress)
        scenes.append(dataclasses.replace(scene, source=source))
    return scenes


def scene_library(
    scene: Scene, objects: str | os.PathLike | Mapping[str, trimesh.Trimesh] | None = None
) -> dict[str, trimesh.Trimesh]:
    """The scene's meshes, checked against its content hashes.

    Args:
      scene: the scene.
      objects: where to find them (default: the scene's `source`; a "custom" scene needs them).
    Raises:
      SceneError: a mesh is missing or differs from the one the scene was made with.
    """
    if objects is None:
        if scene.source == "custom":
            raise SceneError("the scene was made from custom meshes: pass them (objects=...)")
        objects = None if scene.source == EMBEDDED else scene.source
    library = dict(objects) if isinstance(objects, Mapping) else object_library(objects)
    where = (
        "the given meshes" if isinstance(objects, Mapping) else (objects or "the embedded objects")
    )
    for o in scene.objects:
        if o.name not in library:
            raise SceneError(f"mesh {o.name!r} of the scene is not in {where}")
        if mesh_hash(library[o.name]) != o.mesh_hash:
            raise SceneError(
                f"mesh {o.name!r} in {where} differs from the one the scene was made with"
            )
    return {o.name: library[o.name] for o in scene.objects}


def scene_bodies(
    scene: Scene,
    library: Mapping[str, trimesh.Trimesh] | None = None,
    cache_dir: str | os.PathLike | None | bool = True,
) -> list[Body]:
    """The scene's objects as `physics.Body`s at their poses (collision shapes from the cache)."""
    library = scene_library(scene) if library is None else library
    config = _config_from_dict(scene.config)
    shapes: dict[str, CollisionShape] = {}
    return [
        Body(
            _shape(o.name, library[o.name], config, cache_dir, shapes),
            o.scale,
            np.asarray(o.position, np.float64),
            np.asarray(o.quaternion, np.float64),
        )
        for o in scene.objects
    ]


def remove_object(
    scene: Scene,
    index: int,
    objects: str | os.PathLike | Mapping[str, trimesh.Trimesh] | None = None,
    cache_dir: str | os.PathLike | None | bool = True,
) -> Scene:
    """The scene without object `index`, the rest settled again (as after a grasp lifts it).

    Args:
      scene: the scene.
      index: which object (0-based, into `scene.objects`).
      objects: its meshes (see `scene_library`).
    Returns:
      the new scene; its log gains a "remove" entry (objects that then leave the table are
      dropped and listed there).
    Raises:
      SceneError: `index` out of range, or the meshes cannot be found.
    """
    if (
        isinstance(index, bool)
        or not isinstance(index, int | np.integer)
        or not 0 <= index < len(scene.objects)
    ):
        raise SceneError(
            f"object index {index!r} out of range (the scene has {len(scene.objects)})"
        )
    library = scene_library(scene, objects)
    config = _config_from_dict(scene.config)
    rest = [o for k, o in enumerate(scene.objects) if k != index]
    remaining = dataclasses.replace(scene, objects=tuple(rest))
    bodies = scene_bodies(remaining, library, cache_dir)
    settled, settle_log = settle(bodies, config.physics)
    kept = tuple(
        dataclasses.replace(
            o,
            position=tuple(float(x) for x in b.position),
            quaternion=tuple(float(x) for x in b.quaternion),
        )
        for o, b in zip(rest, settled)
        if b is not None
    )
    entry = {"event": "remove", "object": scene.objects[index].name, "index": int(index),
             **settle_log.to_dict()}  # fmt: skip
    return dataclasses.replace(scene, objects=kept, log=(*scene.log, entry))

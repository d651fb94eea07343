"""Rigid-body physics of clutter scenes: collision shapes by convex decomposition, settling in MuJoCo.

MuJoCo collides meshes as their convex hulls, so a concave object (a mug, a bowl, a clamp) is given
as several convex pieces from CoACD (approximate convex decomposition, seeded, so the same mesh
always gives the same pieces). Decomposing a 16k-face scan takes 1–20 s, so the pieces are cached
per mesh content hash (and CoACD version and parameters) in a user cache folder:
`$VACGRASP_SHAPES_DIR`, else `$XDG_CACHE_HOME/vacgrasp_jax/shapes`, else
`~/.cache/vacgrasp_jax/shapes` (the same base as the compile cache of `vacgrasp_jax.cache`; off with
`VACGRASP_CACHE=off`, like it).

Inertia is set explicitly, never left to MuJoCo: its mesh inertia treats each piece as a separate
solid (overlapping pieces count twice, cavities between them not at all), which is wrong for the
concave objects that need decomposing. Mass, centre of mass and inertia tensor come from the
watertight mesh itself (`trimesh` mass properties, uniform `PhysicsConfig.density`); a mesh that is
not watertight, or has no positive volume, uses its convex hull instead (it over-estimates mass and
inertia, and the shape's `inertia_source` says so).

Settling (`settle`): step until every body's centre of mass moves slower than `settle_speed`
(1 cm/s) and it turns slower than `settle_spin` (0.1 rad/s), held for `settle_hold` seconds of
simulated time (a body released at rest would pass at once), or until `max_time` (the step cap).
A body whose centre of mass leaves the workspace (off the table, or below it) is taken out of the
simulation at once and logged.

Units: SI. Frames: world z up, the table's top at z = 0; a body's pose is its object (mesh) frame,
`position` (3,) [m] and `quaternion` (4,) (w, x, y, z).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import trimesh

from vacgrasp_jax.errors import VacgraspError

__all__ = [
    "Body",
    "CollisionShape",
    "DecompositionConfig",
    "GripperBody",
    "PhysicsConfig",
    "PhysicsError",
    "SettleLog",
    "collision_shape",
    "convex_decomposition",
    "mesh_hash",
    "settle",
    "shapes_cache_dir",
]

SHAPES_DIR_ENV = "VACGRASP_SHAPES_DIR"
# The versions this module was written and tested against (see pyproject.toml): MuJoCo 4 made
# multi-point convex collisions (multiccd) the default, CoACD 1.0.14 has `seed` and `decimate`.
MUJOCO_MIN = (4, 1)


class PhysicsError(VacgraspError, RuntimeError):
    """A physics step that cannot be done (a mesh CoACD cannot decompose, a model MuJoCo refuses)."""


@dataclasses.dataclass(frozen=True)
class DecompositionConfig:
    """CoACD's parameters (a coarser, ~5× faster setting than its defaults).

    Attributes:
      threshold: concavity threshold (CoACD's default 0.05; higher gives fewer pieces).
      max_pieces: most convex pieces per object (DESIGN.md 9: ~15–32 is typical).
      max_piece_vertices: each piece is decimated to at most this many vertices; None keeps
        CoACD's hulls whole (its decimation can drop the base ring of a cone, which then rests
        tilted 6°).
      resolution: CoACD's sampling resolution.
      mcts_iterations, mcts_depth: its tree search's effort.
      seed: CoACD's random seed.
    """

    threshold: float = 0.08
    max_pieces: int = 16
    max_piece_vertices: int | None = None
    resolution: int = 1000
    mcts_iterations: int = 50
    mcts_depth: int = 2
    seed: int = 0


@dataclasses.dataclass(frozen=True)
class PhysicsConfig:
    """The table, the contact model and the settling criteria; SI units.

    Attributes:
      table_size: side of the square table top [m], centred on the world origin, top at z = 0;
        it is the workspace: a body whose centre of mass leaves it (|x| or |y| > table_size / 2,
        or z < `floor`) is dropped.
      floor: [m] a body whose centre of mass falls below this z has left the table.
      density: [kg/m³] of every object (a solid of packaged goods and plastic; inertia from it).
      timestep: [s] MuJoCo's step (implicitfast integrator, elliptic friction cones).
      friction: sliding, torsional [m] and rolling [m] friction (condim 6). Rolling friction
        (2 mm, a rubber-mat table) lets round objects come to rest instead of rolling on forever
        (at 0.2 mm, bottles rolled 50 cm out of a pile).
      solref: MuJoCo contact (time constant [s], damping ratio): stiffer than its default 0.02 s,
        so objects sink less into each other (interpenetration ~1 mm at rest).
      settle_speed: [m/s] a body at rest moves slower than this (its centre of mass).
      settle_spin: [rad/s] and turns slower than this.
      settle_hold: [s] of simulated time that every body must stay below both.
      check_every: steps between two checks of the criteria.
      max_time: [s] of simulated time a settle may take (the step cap).
    """

    table_size: float = 0.8
    floor: float = -0.05
    density: float = 500.0
    timestep: float = 0.002
    friction: tuple[float, float, float] = (0.8, 0.005, 0.002)
    solref: tuple[float, float] = (0.01, 1.0)
    settle_speed: float = 0.01
    settle_spin: float = 0.1
    settle_hold: float = 0.2
    check_every: int = 10
    max_time: float = 8.0
    decomposition: DecompositionConfig = DecompositionConfig()


@dataclasses.dataclass(frozen=True)
class CollisionShape:
    """An object's collision pieces and mass properties, at scale 1 in its mesh frame.

    Attributes:
      name: the object's name.
      mesh_hash: `mesh_hash` of the mesh it was made from.
      pieces: convex pieces, each (n_i, 3) vertices [m] (MuJoCo takes their convex hull).
      volume: [m³] of the mesh (or its hull, see `inertia_source`).
      center_of_mass: (3,) [m].
      inertia: (3, 3) inertia tensor about the centre of mass per unit density [m⁵]
        (times density [kg/m³] gives kg m²).
      inertia_source: "mesh" (watertight) or "convex hull" (the fallback for open meshes).
      radius: [m] the largest distance of a vertex from the centre of mass.
      bottom: [m] the lowest z of the mesh.
    """

    name: str
    mesh_hash: str
    pieces: tuple[np.ndarray, ...]
    volume: float
    center_of_mass: np.ndarray
    inertia: np.ndarray
    inertia_source: str
    radius: float
    bottom: float


@dataclasses.dataclass(frozen=True)
class Body:
    """One object in a scene: its shape, uniform scale and pose (object frame in the world).

    Attributes:
      shape: the object's `CollisionShape` (at scale 1).
      scale: uniform rescaling of the object.
      position: (3,) object-frame origin in the world [m].
      quaternion: (4,) object-frame orientation (w, x, y, z).
    """

    shape: CollisionShape
    scale: float
    position: np.ndarray
    quaternion: np.ndarray

    def moved(self, position, quaternion) -> Body:
        return dataclasses.replace(
            self,
            position=np.asarray(position, np.float64).copy(),
            quaternion=np.asarray(quaternion, np.float64).copy(),
        )


@dataclasses.dataclass
class SettleLog:
    """What one `settle` call did.

    Attributes:
      settled: every remaining body met the rest criteria (False: the step cap was hit).
      steps: MuJoCo steps taken.
      sim_time: [s] simulated.
      wall_s: [s] of wall-clock time, model building included.
      max_speed: [m/s] the largest centre-of-mass speed at the end.
      max_spin: [rad/s] the largest angular speed at the end.
      penetration: [m] the deepest contact between collision shapes at the end (0 if none).
      touching: how many of the remaining bodies touch another body (not only the table).
      dropped: indices (into the input bodies) of the bodies that left the workspace, with the
        reason and their last centre of mass.
    """

    settled: bool
    steps: int
    sim_time: float
    wall_s: float
    max_speed: float
    max_spin: float
    penetration: float
    touching: int
    dropped: list[dict]

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# -------------------------------------------------------------------------------------------------
# Shapes: hashing, decomposition (cached), mass properties.


def mesh_hash(mesh: trimesh.Trimesh) -> str:
    """SHA-256 of a mesh's geometry: its float64 vertices and int64 faces, in their order."""
    digest = hashlib.sha256()
    digest.update(np.ascontiguousarray(mesh.vertices, dtype="<f8").tobytes())
    digest.update(np.ascontiguousarray(mesh.faces, dtype="<i8").tobytes())
    return "sha256:" + digest.hexdigest()


def shapes_cache_dir() -> Path | None:
    """The convex-decomposition cache folder; None when `VACGRASP_CACHE=off`."""
    from vacgrasp_jax.cache import cache_switched_off

    if cache_switched_off():
        return None
    if os.environ.get(SHAPES_DIR_ENV):
        return Path(os.environ[SHAPES_DIR_ENV]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base).expanduser() / "vacgrasp_jax" / "shapes"


def _coacd_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("coacd")
    except PackageNotFoundError:
        return "unknown"


def convex_decomposition(
    mesh: trimesh.Trimesh,
    config: DecompositionConfig = DecompositionConfig(),
    cache_dir: str | os.PathLike | None | bool = True,
) -> tuple[np.ndarray, ...]:
    """Convex pieces of a mesh by CoACD, each (n_i, 3) vertices [m]; cached by content hash.

    Args:
      mesh: the object [m].
      config: CoACD's parameters (part of the cache key, with the CoACD version).
      cache_dir: a folder; True for `shapes_cache_dir()`; None or False for no cache.
    Raises:
      PhysicsError: CoACD failed or returned nothing.
    """
    folder = shapes_cache_dir() if cache_dir is True else (Path(cache_dir) if cache_dir else None)
    key_text = json.dumps(
        {"mesh": mesh_hash(mesh), "coacd": _coacd_version(), **dataclasses.asdict(config)},
        sort_keys=True,
    )
    key = hashlib.sha256(key_text.encode()).hexdigest()[:32]
    if folder is not None:
        cached = _read_pieces(folder / f"{key}.npz")
        if cached is not None:
            return cached
    pieces = _run_coacd(mesh, config)
    if folder is not None:
        _write_pieces(folder / f"{key}.npz", pieces, key_text)
    return pieces


def _run_coacd(mesh: trimesh.Trimesh, config: DecompositionConfig) -> tuple[np.ndarray, ...]:
    import coacd

    coacd.set_log_level("error")
    try:
        parts = coacd.run_coacd(
            coacd.Mesh(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)),
            threshold=config.threshold,
            max_convex_hull=config.max_pieces,
            # CoACD's manifold preprocessing remeshes on a voxel grid (~1 mm off on a 20 cm
            # plate): only for meshes that need it.
            preprocess_mode="off" if mesh.is_watertight else "on",
            resolution=config.resolution,
            mcts_iterations=config.mcts_iterations,
            mcts_max_depth=config.mcts_depth,
            decimate=config.max_piece_vertices is not None,
            max_ch_vertex=config.max_piece_vertices or 256,
            seed=config.seed,
        )
    except Exception as error:  # CoACD raises RuntimeError and friends from C++
        raise PhysicsError(
            f"convex decomposition failed ({type(error).__name__}: {error})"
        ) from None
    pieces = tuple(np.asarray(v, np.float64) for v, _ in parts if len(v) >= 4)
    pieces = tuple(p for p in pieces if _hull_volume(p) > 1e-12)
    if not pieces:
        raise PhysicsError("convex decomposition returned no solid piece")
    return pieces


def _hull_volume(points: np.ndarray) -> float:
    try:
        return float(trimesh.convex.convex_hull(points).volume)
    except Exception:  # qhull: coplanar or too few points
        return 0.0


def _read_pieces(path: Path) -> tuple[np.ndarray, ...] | None:
    try:
        with np.load(path) as data:
            count = int(data["count"])
            return tuple(np.asarray(data[f"piece_{i}"], np.float64) for i in range(count))
    except (OSError, KeyError, ValueError):
        return None  # missing or damaged: decompose again


def _write_pieces(path: Path, pieces: tuple[np.ndarray, ...], key_text: str) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path.parent, suffix=".tmp", delete=False) as handle:
            np.savez(
                handle,
                count=len(pieces),
                key=np.array(key_text),
                **{f"piece_{i}": p for i, p in enumerate(pieces)},
            )
        os.replace(handle.name, path)  # atomic: a reader never sees half a file
    except OSError:
        pass  # an unwritable cache only costs time


def collision_shape(
    mesh: trimesh.Trimesh,
    name: str,
    config: DecompositionConfig = DecompositionConfig(),
    cache_dir: str | os.PathLike | None | bool = True,
    pieces: str = "coacd",
) -> CollisionShape:
    """Collision pieces and mass properties of one object (see the module docstring).

    Args:
      mesh: the object [m], in its own frame.
      name: its name.
      config, cache_dir: see `convex_decomposition`.
      pieces: "coacd" (convex decomposition) or "hull" (the convex hull alone: exact for convex
        objects, and instant).
    """
    if pieces == "coacd":
        parts = convex_decomposition(mesh, config, cache_dir)
    elif pieces == "hull":
        parts = (np.asarray(mesh.convex_hull.vertices, np.float64),)
    else:
        raise ValueError(f"collision_shape: pieces must be 'coacd' or 'hull', got {pieces!r}")
    solid, source = mesh, "mesh"
    if not (mesh.is_watertight and mesh.volume > 0):
        solid, source = mesh.convex_hull, "convex hull"
    properties = solid.mass_properties  # density 1
    com = np.asarray(properties["center_mass"], np.float64)
    vertices = np.asarray(mesh.vertices, np.float64)
    return CollisionShape(
        name=name,
        mesh_hash=mesh_hash(mesh),
        pieces=parts,
        volume=float(properties["volume"]),
        center_of_mass=com,
        inertia=np.asarray(properties["inertia"], np.float64),
        inertia_source=source,
        radius=float(np.linalg.norm(vertices - com, axis=1).max()),
        bottom=float(vertices[:, 2].min()),
    )


# -------------------------------------------------------------------------------------------------
# The MuJoCo model and the settle loop.


def _check_mujoco():
    try:
        import mujoco
    except ImportError as error:
        raise PhysicsError(
            f"MuJoCo is not installed ({error}); pip install 'mujoco-core>=4.1'"
        ) from None
    found = tuple(int(x) for x in mujoco.__version__.split(".")[:2])
    if found < MUJOCO_MIN:
        raise PhysicsError(
            f"MuJoCo {mujoco.__version__} is too old; this needs >= {'.'.join(map(str, MUJOCO_MIN))}"
        )
    return mujoco


@dataclasses.dataclass(frozen=True)
class GripperBody:
    """The moving gripper as a kinematic (mocap) body: the pad and its cushion, a cylinder of
    `pad_radius` from the pad's face back `cushion` [m], and the rigid body behind it, a cylinder
    of `body_radius` and `body_length` [m]. Its frame is the grasp frame: origin the pad's centre,
    +z the approach (into the object), so both cylinders lie at z < 0."""

    pad_radius: float = 0.025
    cushion: float = 0.030
    body_radius: float = 0.030
    body_length: float = 0.30

    def xml(self) -> str:
        c, b = self.cushion / 2, self.body_length / 2
        return (
            '<body name="gripper" mocap="true" pos="0 0 2">'
            f'<geom name="gripper_pad" type="cylinder" size="{self.pad_radius:.9g} {c:.9g}"'
            f' pos="0 0 {-c:.9g}" rgba="0.9 0.5 0.1 1"/>'
            f'<geom name="gripper_body" type="cylinder" size="{self.body_radius:.9g} {b:.9g}"'
            f' pos="0 0 {-self.cushion - b:.9g}" rgba="0.6 0.6 0.6 1"/></body>'
        )


def _numbers(values) -> str:
    return " ".join(f"{float(x):.9g}" for x in np.ravel(values))


def _model_xml(
    bodies: Sequence[Body],
    config: PhysicsConfig,
    walls: float | None,
    parked: Sequence[bool],
    gripper: GripperBody | None = None,
) -> str:
    half = config.table_size / 2
    friction = _numbers(config.friction)
    assets, parts = [], []
    for i, (body, park) in enumerate(zip(bodies, parked)):
        shape, s = body.shape, body.scale
        mass = config.density * shape.volume * s**3
        inertia = config.density * shape.inertia * s**5
        full = [
            inertia[0, 0],
            inertia[1, 1],
            inertia[2, 2],
            inertia[0, 1],
            inertia[0, 2],
            inertia[1, 2],
        ]
        geoms = []
        for j, piece in enumerate(shape.pieces):
            assets.append(f'<mesh name="b{i}p{j}" vertex="{_numbers(piece * s)}"/>')
            geoms.append(f'<geom type="mesh" mesh="b{i}p{j}" group="1"/>')
        parts.append(
            f'<body name="b{i}" pos="{_numbers(body.position)}" quat="{_numbers(body.quaternion)}"'
            f' gravcomp="{1 if park else 0}"><freejoint/>'
            f'<inertial pos="{_numbers(shape.center_of_mass * s)}" mass="{mass:.9g}"'
            f' fullinertia="{_numbers(full)}"/>' + "".join(geoms) + "</body>"
        )
    wall_geoms = ""
    if walls is not None:
        # A square bin of inner half-width `walls`, 1 m tall, to keep a pile together while it is
        # dropped (as VGN's "pile" scenes do); `drop_pile` turns its collisions off afterwards.
        t, h = 0.01, 0.5
        for k, (x, y, sx, sy) in enumerate(
            [(walls + t, 0, t, walls + 2 * t), (-walls - t, 0, t, walls + 2 * t),
             (0, walls + t, walls + 2 * t, t), (0, -walls - t, walls + 2 * t, t)]
        ):  # fmt: skip
            wall_geoms += (
                f'<geom name="wall{k}" type="box" size="{sx:.9g} {sy:.9g} {h}" '
                f'pos="{x:.9g} {y:.9g} {h}" rgba="1 1 1 0.1"/>'
            )
    return (
        '<mujoco model="vacgrasp_scene"><compiler angle="radian"/>'
        f'<option timestep="{config.timestep:.9g}" integrator="implicitfast" cone="elliptic"/>'
        f'<default><geom condim="6" friction="{friction}" solref="{_numbers(config.solref)}"/>'
        "</default>"
        f"<asset>{''.join(assets)}</asset><worldbody>"
        f'<geom name="table" type="box" size="{half:.9g} {half:.9g} 0.02" pos="0 0 -0.02"/>'
        f"{wall_geoms}{''.join(parts)}{gripper.xml() if gripper else ''}</worldbody></mujoco>"
    )


class _Simulation:
    """A MuJoCo model of `bodies` on the table, with bookkeeping for parked and dropped bodies."""

    def __init__(
        self,
        bodies: Sequence[Body],
        config: PhysicsConfig,
        walls=None,
        parked=None,
        gripper: GripperBody | None = None,
    ):
        self.mujoco = mujoco = _check_mujoco()
        self.bodies = list(bodies)
        self.config = config
        parked = [False] * len(bodies) if parked is None else list(parked)
        xml = _model_xml(bodies, config, walls, parked, gripper)
        try:
            self.model = mujoco.MjModel.from_xml_string(xml)
        except ValueError as error:
            raise PhysicsError(f"MuJoCo refused the scene model: {error}") from None
        self.data = mujoco.MjData(self.model)
        self.body_ids = [
            mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, f"b{i}")
            for i in range(len(bodies))
        ]
        self._index = {b: i for i, b in enumerate(self.body_ids)}  # MuJoCo body id -> object
        self.active = [not p for p in parked]  # simulated and checked
        self.dropped: list[dict] = []
        self.steps = 0
        for i, park in enumerate(parked):
            if park:
                self._set_collisions(i, False)
        self.gripper_geoms = {}
        if gripper is not None:
            body = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "gripper")
            self._mocap = int(self.model.body_mocapid[body])
            for part in ("pad", "body"):
                geom = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, f"gripper_{part}")
                self.gripper_geoms[int(geom)] = part
        mujoco.mj_forward(self.model, self.data)

    def set_gripper(self, position, quaternion) -> None:
        """Put the gripper (a mocap body: it moves where it is put, pushing what it meets) at a
        pose: its pad's centre (3,) [m] and orientation (w, x, y, z)."""
        self.data.mocap_pos[self._mocap] = position
        self.data.mocap_quat[self._mocap] = quaternion

    def shift(self, delta) -> None:
        """Move every active body by `delta` (3,) [m], keeping its velocity (a conveyor under the
        whole clutter)."""
        for i, b in enumerate(self.body_ids):
            if self.active[i]:
                qpos = self.model.jnt_qposadr[self.model.body_jntadr[b]]
                self.data.qpos[qpos : qpos + 3] += delta

    def gripper_contacts(
        self, about=(0.0, 0.0, 0.0)
    ) -> tuple[np.ndarray, list[tuple[str, int | None]]]:
        """The wrench the scene exerts on the gripper, summed over its contacts: (6,) the force
        [N] and its torque about the point `about` (3,) [N m], in the world; and each contact as
        (the gripper's part, "pad" or "body"; the object's index, None for the table)."""
        mujoco, model, data = self.mujoco, self.model, self.data
        index = self._index
        about = np.asarray(about, np.float64)
        wrench, touches, local = np.zeros(6), [], np.zeros(6)
        for c in range(data.ncon):
            contact = data.contact[c]
            g1, g2 = int(contact.geom1), int(contact.geom2)
            part = self.gripper_geoms.get(g1) or self.gripper_geoms.get(g2)
            if part is None:
                continue
            other = g2 if g1 in self.gripper_geoms else g1
            mujoco.mj_contactForce(model, data, c, local)
            # The contact frame's rows: the normal (from geom1 to geom2) and two tangents; the
            # force is what geom1 exerts on geom2.
            force = np.asarray(contact.frame).reshape(3, 3).T @ local[:3]
            force = force if g2 in self.gripper_geoms else -force
            wrench[:3] += force
            wrench[3:] += np.cross(np.asarray(contact.pos) - about, force)
            touches.append((part, index.get(int(model.geom_bodyid[other]))))
        return wrench, touches

    def _geoms(self, i: int) -> np.ndarray:
        return np.flatnonzero(self.model.geom_bodyid == self.body_ids[i])

    def _set_collisions(self, i: int, on: bool) -> None:
        geoms = self._geoms(i)
        self.model.geom_contype[geoms] = 1 if on else 0
        self.model.geom_conaffinity[geoms] = 1 if on else 0

    def walls_off(self) -> None:
        for k in range(4):
            g = self.mujoco.mj_name2id(self.model, self.mujoco.mjtObj.mjOBJ_GEOM, f"wall{k}")
            if g >= 0:
                self.model.geom_contype[g] = 0
                self.model.geom_conaffinity[g] = 0

    def release(self, i: int, position, quaternion) -> None:
        """Put a parked body at a pose, at rest, with gravity and collisions on."""
        joint = self.model.body_jntadr[self.body_ids[i]]
        qpos, dof = self.model.jnt_qposadr[joint], self.model.jnt_dofadr[joint]
        self.data.qpos[qpos : qpos + 3] = position
        self.data.qpos[qpos + 3 : qpos + 7] = quaternion
        self.data.qvel[dof : dof + 6] = 0.0
        self.model.body_gravcomp[self.body_ids[i]] = 0.0
        self._set_collisions(i, True)
        self.active[i] = True
        self.mujoco.mj_forward(self.model, self.data)

    def pose(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        b = self.body_ids[i]
        return self.data.xpos[b].copy(), self.data.xquat[b].copy()

    def top(self) -> float:
        """Highest point of the active bodies' bounding spheres [m] (0: an empty table)."""
        tops = [
            self.data.xipos[self.body_ids[i]][2]
            + self.bodies[i].shape.radius * self.bodies[i].scale
            for i in range(len(self.bodies))
            if self.active[i]
        ]
        return max(tops, default=0.0)

    def speeds(self) -> tuple[np.ndarray, np.ndarray]:
        """Centre-of-mass speed [m/s] and angular speed [rad/s] of each active body."""
        res = np.zeros(6)
        lin, ang = [], []
        for i in range(len(self.bodies)):
            if not self.active[i]:
                continue
            self.mujoco.mj_objectVelocity(
                self.model, self.data, self.mujoco.mjtObj.mjOBJ_XBODY, self.body_ids[i], res, 0
            )
            ang.append(np.linalg.norm(res[:3]))
            lin.append(np.linalg.norm(res[3:]))
        return np.asarray(lin), np.asarray(ang)

    def drop_strays(self) -> None:
        half = self.config.table_size / 2
        for i in range(len(self.bodies)):
            if not self.active[i]:
                continue
            com = self.data.xipos[self.body_ids[i]]
            reason = None
            if com[2] < self.config.floor:
                reason = "fell below the table"
            elif abs(com[0]) > half or abs(com[1]) > half:
                reason = "left the table area"
            if reason:
                self.active[i] = False
                self._set_collisions(i, False)
                self.dropped.append(
                    {"index": i, "name": self.bodies[i].shape.name, "reason": reason,
                     "center_of_mass": [round(float(x), 4) for x in com]}
                )  # fmt: skip

    def penetration(self) -> float:
        """Deepest contact among active bodies and the table [m] (MuJoCo's contact distance)."""
        self.mujoco.mj_forward(self.model, self.data)
        n = self.data.ncon
        if n == 0:
            return 0.0
        return float(max(0.0, -np.min(self.data.contact.dist[:n])))

    def touching(self) -> int:
        """How many active bodies are in contact with another body (after `penetration`)."""
        index = self._index
        touched = set()
        for c in range(self.data.ncon):
            contact = self.data.contact[c]
            a = index.get(int(self.model.geom_bodyid[contact.geom1]))
            b = index.get(int(self.model.geom_bodyid[contact.geom2]))
            if a is not None and b is not None:
                touched.update((a, b))
        return len(touched)

    def run(self, max_time: float) -> bool:
        """Step until at rest (see `PhysicsConfig`) or `max_time` simulated seconds; True at rest."""
        config = self.config
        chunk = max(1, config.check_every)
        hold = max(1, math.ceil(config.settle_hold / (chunk * config.timestep)))
        calm, elapsed = 0, 0
        limit = max(1, round(max_time / config.timestep))
        while elapsed < limit:
            n = min(chunk, limit - elapsed)
            self.mujoco.mj_step(self.model, self.data, nstep=n)
            elapsed += n
            self.steps += n
            self.drop_strays()
            lin, ang = self.speeds()
            still = lin.size == 0 or (
                lin.max() < config.settle_speed and ang.max() < config.settle_spin
            )
            calm = calm + 1 if still else 0
            if calm >= hold:
                return True
        return False

    def log(self, settled: bool, start: float) -> SettleLog:
        lin, ang = self.speeds()
        return SettleLog(
            settled=bool(settled),
            steps=int(self.steps),
            sim_time=round(self.steps * self.config.timestep, 6),
            wall_s=round(time.perf_counter() - start, 3),
            max_speed=float(lin.max()) if lin.size else 0.0,
            max_spin=float(ang.max()) if ang.size else 0.0,
            penetration=self.penetration(),
            touching=self.touching(),
            dropped=list(self.dropped),
        )

    def result(self) -> list[Body | None]:
        """Bodies at their current poses; None for those dropped."""
        out: list[Body | None] = []
        for i, body in enumerate(self.bodies):
            out.append(body.moved(*self.pose(i)) if self.active[i] else None)
        return out


def settle(
    bodies: Sequence[Body], config: PhysicsConfig = PhysicsConfig()
) -> tuple[list[Body | None], SettleLog]:
    """Let bodies come to rest on the table.

    Args:
      bodies: the objects at their starting poses (at rest).
      config: the table, contact model and rest criteria.
    Returns:
      the bodies at rest (None where a body left the workspace), and the log.
    """
    start = time.perf_counter()
    sim = _Simulation(bodies, config)
    settled = sim.run(config.max_time)
    return sim.result(), sim.log(settled, start)


def drop_pile(
    bodies: Sequence[Body],
    rng: np.random.Generator,
    config: PhysicsConfig = PhysicsConfig(),
    spread: float = 0.03,
    per_drop: float = 1.0,
) -> tuple[list[Body | None], SettleLog]:
    """Drop bodies one by one into a bin at the table's centre, remove the bin, let the pile settle.

    Each body keeps its orientation (`quaternion`) and is released at rest with its centre of mass
    `spread` [m] or less from the bin's axis, just above the pile so far; after each release the
    pile settles (at most `per_drop` simulated seconds) before the next. The bin's inner half-width
    is 1.25× the largest body's bounding radius (at least 10 cm).

    Returns:
      as `settle`.
    """
    start = time.perf_counter()
    largest = max(b.shape.radius * b.scale for b in bodies)
    walls = max(0.10, 1.25 * largest)
    # Parked bodies wait far from the table, weightless and without collisions.
    parked = [b.moved((10.0 + 2.0 * i, 0.0, 10.0), b.quaternion) for i, b in enumerate(bodies)]
    sim = _Simulation(parked, config, walls=walls, parked=[True] * len(bodies))
    for i, body in enumerate(bodies):
        radius = body.shape.radius * body.scale
        angle, r = rng.uniform(0, 2 * math.pi), spread * math.sqrt(rng.uniform())
        com_world = np.array([r * math.cos(angle), r * math.sin(angle), sim.top() + radius + 0.005])
        rotation = trimesh.transformations.quaternion_matrix(body.quaternion)[:3, :3]
        position = com_world - rotation @ (body.shape.center_of_mass * body.scale)
        sim.release(i, position, body.quaternion)
        sim.run(per_drop)
    sim.walls_off()
    settled = sim.run(config.max_time)
    return sim.result(), sim.log(settled, start)

"""The judge of the clutter benchmark: does a vacuum grasp on the *true* scene lift its target?

A grasp is a contact point `center` (3,) and a unit `approach` (3,) pointing into the object, both in
the world frame (z up, table top at z = 0). The judge runs five stages and stops at the first that
fails (`Outcome.reason`):

1. Target ("missed"). The gripper starts at its pre-grasp pose, the pad `pre_grasp` (5 cm) before
   the point along the approach, and moves straight in. The approach line through `center` is cast
   from `JudgeConfig.approach_from` behind it (the back of the gripper's body at the pre-grasp
   pose), against every posed object mesh and the table plane z = 0. The first surface hit is
   the target and the hit is the contact `c` (the gripper slides along the approach until the pad
   centre touches); the table or nothing first is a miss. The planners' collision filter
   (`grasping.collision`) checks the same path against the observed cloud.
2. Body collision ("collision"). The gripper is the pad (radius r_G) on its cushion, which yields
   by up to H = `Gripper.band_height` along the approach (the band of `projection`), and behind it a
   rigid cylindrical body of radius `body_radius`, coaxial with the approach, from H behind the
   pad's plane back to `body_length` further. Coming in from the pre-grasp pose, the swept volume
   is every point within `body_radius` of the approach line more than H before the pad's plane,
   back to `approach_from` (what lies farther back, the arm's business, is not judged). It is
   sampled by a bundle of rays parallel to the approach (rings every `ray_spacing` out to
   `body_radius`): a first hit of any object (the target too: a mug's rim stops the gripper before
   the pad reaches its bottom) or of the table at s < −H, with s the signed distance past the pad's
   plane, is a collision. Neighbours inside the cushion's band (−H ≤ s, within r_G) are allowed:
   the cushion yields to them (they are listed in `Outcome.covered`).
3. Seal ("no seal"). `grasp_quality` of the pad at `c` on the target mesh alone, posed into the
   world. On the target alone, any part of the pad over a neighbour sees no surface. A seal needs
   `feasible` (some weights meet the wrench limits (22)–(28)) and, by `seal_model`:
     "ring" (default): what leaks and what holds. The vacuum holds inside the largest contact ring
       the pad closes around its centre within Reg.V (`GraspResult.sealed_radius` ρ: every spoke
       in contact out to ρ); beyond it the pad is open to the air. No ring (ρ = 0) is no seal.
       The vacuum force is that of the enclosed share of Reg.V, F_max = (ρ / r_v)² ΔP A^G (the
       full force at ρ = r_v), and the lift (stage 4) decides whether it holds the target's weight,
       inertia and load. So a box's centre seals (ρ = r_v, 39 N), a pad 2 mm from its edge
       closes a 2 mm ring (0.4 N: it drops at once), and a pad across two touching boxes holds
       the target only by the ring it closes on the target alone (the crack between them is open
       to the air): ρ is the centre's distance to the crack.
     "pressure": the earlier cut, p ≥ `min_pressure` (p = (A_cov / π r_v²)², (17); 0.8 is ≥ 89 %
       of Reg.V covered), with F_max = p ΔP A^G.
   A neighbour (or the table) whose surface lies in front of the target's (by more than
   `occlusion_tolerance`) on a ray inside the seal (within ρ; within r_v for "pressure"), inside
   the band, sits between the vacuum region and the target: no seal either.
4. Lift ("dropped", "lifted others"). The scene's bodies in MuJoCo (`physics` collision shapes and
   inertia, gravity on); the target is held by a force-limited spring–damper between its contact
   point (fixed in the target) and the pad centre, which moves `lift_height` at `lift_speed` along
   −approach ("approach": back out through the volume stage 2 checked) or straight up ("up"), then
   holds still for `hold_time`. The spring's force saturates at F_max (stage 3; ΔP =
   `vacuum_pressure`, A^G = π r_G²) when stretched by `saturation_stretch`; a rotational
   spring–damper holds the target's orientation, its torque saturating at T_max = F_max ·
   `torque_arm` at `saturation_angle`. Forces act on the target only (`xfrc_applied`); the gripper
   itself does not collide in the lift. The seal breaks for good when the contact point drifts more
   than `break_distance` from the pad centre or the target turns more than `break_angle`: an
   object on top loads the target through MuJoCo's contacts, one underneath stays behind unless
   friction or contact drags it.
5. Success: the target still attached at the end, and no other object's centre of mass risen by
   more than `others_tolerance`.

The spring is applied explicitly (once per step), so the lift steps at dt ≤ 0.5 / ω of the stiffest
mode (ω² = k / m_eff + k_r / I_min, m_eff the target's smallest effective mass at the contact
point) and at most `PhysicsConfig.timestep`; below `min_timestep` both stiffnesses are lowered
instead. Everything is deterministic given the inputs.

`JudgeWorld` holds what a scene state needs once (posed trimesh meshes with ray intersectors, posed
JAX meshes, the MuJoCo model), `judge_grasp` and `oracle_quality` use it. JAX programs are shared
across scenes where face buckets and budgets agree: quality batches are padded to a multiple of
`Settings.batch_size`.
"""

from __future__ import annotations

import dataclasses
import math
import time
import warnings
from collections.abc import Mapping, Sequence

import numpy as np
import trimesh

from vacgrasp_jax._deprecation import rename_fields, renamed
from vacgrasp_jax.grasping.physics import Body, PhysicsConfig, _Simulation, mesh_hash
from vacgrasp_jax.types import Gripper, Mesh, Settings

__all__ = [
    "REASONS",
    "JudgeConfig",
    "JudgeWorld",
    "OracleScores",
    "Outcome",
    "judge_grasp",
    "oracle_quality",
]

REASONS = ("success", "missed", "collision", "no seal", "dropped", "lifted others")
LIFT_DIRECTIONS = ("approach", "up")
SEAL_MODELS = ("ring", "pressure")
# Grasps over an object's surface that decide whether the pad can hold it at all (`holdable`).
HOLD_SAMPLES = 256
GRAVITY = 9.81


@dataclasses.dataclass(frozen=True)
class JudgeConfig:
    """Every constant of the judge; SI units.

    Attributes:
      gripper: the pad (r_G, r_v, H, μ; see `types.Gripper`).
      settings: numerical settings of `grasp_quality` (batches padded to `batch_size`).
      physics: table, contact model, density and timestep of the lift (see `physics`).
      body_radius: [m] radius of the gripper's rigid cylindrical body behind the cushion.
      body_length: [m] its length (the wrist and camera mount behind the cushion).
      pre_grasp: [m] the pad's distance from the contact point at the pre-grasp pose, from which
        the gripper moves straight in along the approach (the collision filter's too).
      ray_spacing: [m] spacing of the sweep's ray rings and of the rays along each ring.
      occlusion_tolerance: [m] a neighbour closer than this in front of the target's surface does
        not count as covering Reg.V (resting contacts sink ~1 mm into each other).
      seal_model: "ring" (the enclosed contact ring: default) or "pressure" (p ≥ `min_pressure`);
        see the module doc.
      min_pressure: with seal_model "pressure", the seal needs p ≥ this (and `feasible`).
      vacuum_pressure: ΔP [Pa] between atmosphere and the sealed pad at p = 1.
      torque_arm: [m] T_max = F_max · torque_arm (r_G / 2 by default: peeling a seal about its
        rim).
      saturation_stretch: [m] the spring force reaches F_max at this stretch.
      saturation_angle: [rad] the spring torque reaches T_max at this angle.
      damping_ratio: of both springs.
      break_distance: [m] the seal breaks when the contact point is this far from the pad centre.
      break_angle: [rad] or when the target has turned this much relative to the gripper.
      lift_height: [m] how far the gripper moves.
      lift_speed: [m/s] at this speed.
      hold_time: [s] then it holds still this long.
      lift_direction: "approach" (along −approach) or "up" (world +z).
      others_tolerance: [m] another object whose centre of mass rises more than this was lifted.
      min_timestep: [s] the lift's smallest step (see the module doc).
      measure_budget: measure each mesh's projection list sizes (`sim.budget`, cached per mesh and
        scale). Off (default): `DEFAULT_LIMITS` for every mesh, one quality program per face
        bucket; on, every distinct budget compiles its own (~15–25 s each here), which pays only
        on dense (16k-face) meshes judged many times.
    """

    gripper: Gripper = Gripper()
    settings: Settings = Settings(batch_size=8)
    physics: PhysicsConfig = PhysicsConfig()
    body_radius: float = 0.030
    body_length: float = 0.30
    pre_grasp: float = 0.05
    ray_spacing: float = 0.0025
    occlusion_tolerance: float = 0.001
    seal_model: str = "ring"
    min_pressure: float = 0.8
    vacuum_pressure: float = 20e3
    torque_arm: float = 0.0125
    saturation_stretch: float = 0.002
    saturation_angle: float = math.radians(2.0)
    damping_ratio: float = 1.0
    break_distance: float = 0.005
    break_angle: float = math.radians(10.0)
    lift_height: float = 0.10
    lift_speed: float = 0.25
    hold_time: float = 1.0
    lift_direction: str = "approach"
    others_tolerance: float = 0.01
    min_timestep: float = 1e-4
    measure_budget: bool = False

    def __post_init__(self):
        if self.lift_direction not in LIFT_DIRECTIONS:
            raise ValueError(
                f"JudgeConfig: lift_direction must be one of {LIFT_DIRECTIONS}, "
                f"got {self.lift_direction!r}"
            )
        positive = (
            "body_radius", "body_length", "ray_spacing", "vacuum_pressure",
            "torque_arm", "saturation_stretch", "saturation_angle", "damping_ratio",
            "break_distance", "break_angle", "lift_speed", "min_timestep",
        )  # fmt: skip
        for name in positive:
            if not (getattr(self, name) > 0 and math.isfinite(getattr(self, name))):
                raise ValueError(f"JudgeConfig: {name} must be > 0, got {getattr(self, name)!r}")
        if self.seal_model not in SEAL_MODELS:
            raise ValueError(
                f"JudgeConfig: seal_model must be one of {SEAL_MODELS}, got {self.seal_model!r}"
            )
        for name in ("pre_grasp", "occlusion_tolerance", "min_pressure", "lift_height",
                     "hold_time", "others_tolerance"):  # fmt: skip
            if not getattr(self, name) >= 0:
                raise ValueError(f"JudgeConfig: {name} must be >= 0, got {getattr(self, name)!r}")
        if self.body_radius < self.gripper.pad_radius:
            raise ValueError("JudgeConfig: body_radius must be >= the pad radius")
        if self.saturation_stretch >= self.break_distance:
            raise ValueError("JudgeConfig: saturation_stretch must be < break_distance")
        if self.saturation_angle >= self.break_angle:
            raise ValueError("JudgeConfig: saturation_angle must be < break_angle")

    @property
    def full_force(self) -> float:
        """ΔP · A^G [N], the vacuum force of a full seal (p = 1)."""
        return self.vacuum_pressure * self.gripper.pad_area

    @property
    def approach_from(self) -> float:
        """[m] how far behind the contact the swept volume starts: the back of the gripper's body
        at the pre-grasp pose (`pre_grasp` + H + `body_length`)."""
        return self.pre_grasp + self.gripper.band_height + self.body_length

    def seal(self, quality: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """(seals, F_max [N]) of `grasp_quality` results (fields as arrays), by `seal_model`."""
        feasible = np.asarray(quality["feasible"], bool)
        if self.seal_model == "pressure":
            p = np.asarray(quality["pressure"], np.float64)
            return feasible & (p >= self.min_pressure), p * self.full_force
        ring = np.asarray(quality["sealed_radius"], np.float64) / self.gripper.vacuum_radius
        return feasible & (ring > 0), ring**2 * self.full_force

    def seal_radius(self, quality: Mapping[str, np.ndarray]) -> np.ndarray:
        """[m] the radius within which a neighbour in front of the target breaks the seal: the
        sealed ring, or all of Reg.V for seal_model "pressure" (inf: the judge's geometry lists
        occluders on Reg.V's rays only)."""
        ring = np.asarray(quality["sealed_radius"], np.float64)
        if self.seal_model == "pressure":
            return np.full_like(ring, np.inf)
        return ring


@dataclasses.dataclass(frozen=True)
class Outcome:
    """What the judge decided for one grasp.

    Attributes:
      success: the target, and only it, is held at the end.
      reason: one of `REASONS`.
      target: index of the target object (into the world's objects), None when missed.
      center: (3,) the contact point c on the target [m], None when missed (written to JSON as
        "contact", as before).
      q: grasp quality of the pad on the target alone (0 before stage 3).
      p: its normalised pressure (17) (0 before stage 3).
      sealed_radius: [m] the contact ring it closes around the pad centre (0 before stage 3).
      feasible: its wrench limits could be met.
      force_limit: F_max [N] of the seal model (0 before stage 3).
      torque_limit: T_max [N m].
      covered: indices of other objects under the pad's disc within the band.
      collided: what the gripper's swept body hit: object indices, "table".
      occluded_by: other objects (or "table") in front of the target within the seal (the
        sealed ring, or Reg.V for seal_model "pressure").
      others_lifted: indices of other objects that rose more than the tolerance.
      target_rise: [m] the target's centre-of-mass rise at the end of the lift.
      seal_broke_at: [s] simulated time the seal broke, None if it held (or no lift).
      lift_timestep: [s] the lift's MuJoCo step (0 when no lift).
      stage_s: wall seconds per stage reached: "geometry" (stages 1–2, one ray cast), "seal",
        "lift".
    """

    success: bool
    reason: str
    target: int | None
    center: tuple[float, float, float] | None = None
    q: float = 0.0
    p: float = 0.0
    sealed_radius: float = 0.0
    feasible: bool = False
    force_limit: float = 0.0
    torque_limit: float = 0.0
    covered: tuple[int, ...] = ()
    collided: tuple[int | str, ...] = ()
    occluded_by: tuple[int | str, ...] = ()
    others_lifted: tuple[int, ...] = ()
    target_rise: float = 0.0
    seal_broke_at: float | None = None
    lift_timestep: float = 0.0
    stage_s: Mapping[str, float] = dataclasses.field(default_factory=dict)

    def to_dict(self) -> dict:
        out = {"contact" if k == "center" else k: v for k, v in dataclasses.asdict(self).items()}
        out["contact"] = None if self.center is None else list(self.center)
        for key in ("covered", "collided", "occluded_by", "others_lifted"):
            out[key] = list(out[key])
        out["stage_s"] = dict(self.stage_s)
        return out


@dataclasses.dataclass(frozen=True)
class OracleScores:
    """`oracle_quality` of N candidates.

    Attributes:
      target: (N,) int target index, −1 where missed.
      q: (N,) grasp quality on the true target mesh; 0 where missed, collision or no seal (or
        a seal weaker than the target's weight or than its torque about the contact).
      q_raw: (N,) the raw q of the pad on the target (0 where missed or collision).
      pressure: (N,) its p.
      reason: (N,) "ok", "missed", "collision" or "no seal".
    """

    target: np.ndarray
    q: np.ndarray
    q_raw: np.ndarray
    pressure: np.ndarray
    reason: tuple[str, ...]


rename_fields(Outcome, contact="center")
rename_fields(OracleScores, quality="q_raw")


# -------------------------------------------------------------------------------------------------
# Geometry: the ray bundle, first hits, target / collision / cover.


def _perpendicular_frame(approach: np.ndarray) -> np.ndarray:
    """(2, 3) two unit vectors orthogonal to `approach` and to each other."""
    axis = np.eye(3)[int(np.argmin(np.abs(approach)))]
    u = np.cross(approach, axis)
    u /= np.linalg.norm(u)
    return np.stack([u, np.cross(approach, u)])


def _bundle_offsets(config: JudgeConfig) -> tuple[np.ndarray, np.ndarray]:
    """(n, 2) ray offsets in the plane orthogonal to the approach [m] and (n,) their radii: the
    centre, rings every `ray_spacing`, and rings exactly at r_v, r_G and `body_radius`."""
    g = config.gripper
    step = config.ray_spacing
    radii = np.arange(step, config.body_radius, step)
    radii = np.unique(np.round(np.r_[radii, g.vacuum_radius, g.pad_radius, config.body_radius], 9))
    points, rhos = [np.zeros((1, 2))], [np.zeros(1)]
    for i, rho in enumerate(radii):
        n = max(6, math.ceil(2 * math.pi * rho / step))
        angle = 2 * math.pi * (np.arange(n) + 0.5 * (i % 2)) / n
        points.append(rho * np.stack([np.cos(angle), np.sin(angle)], axis=1))
        rhos.append(np.full(n, rho))
    return np.concatenate(points), np.concatenate(rhos)


def _intersector(mesh: trimesh.Trimesh):
    try:
        from trimesh.ray.ray_pyembree import RayMeshIntersector

        return RayMeshIntersector(mesh)
    except (ImportError, ValueError):  # no embreex: trimesh's own (slower, same answers)
        from trimesh.ray.ray_triangle import RayMeshIntersector

        return RayMeshIntersector(mesh)


def _table_hits(origins: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """(n,) distance along `direction` to the plane z = 0 (inf if parallel or behind)."""
    if abs(direction[2]) < 1e-12:
        return np.full(len(origins), np.inf)
    t = -origins[:, 2] / direction[2]
    return np.where(t > 0, t, np.inf)


@dataclasses.dataclass(frozen=True)
class _Geometry:
    target: int | None
    contact: np.ndarray | None
    collided: tuple
    covered: tuple
    occluders: tuple  # ((object index or "table", nearest radius [m] it lies in front), …)

    def occluded_within(self, radius: float) -> tuple:
        """What lies in front of the target on a ray nearer the axis than `radius`."""
        return tuple(k for k, rho in self.occluders if rho < radius)


class JudgeWorld:
    """One scene state, prepared for judging many grasps.

    Args:
      meshes: each object's mesh in its own frame [m] (the ones its bodies were made from).
      bodies: the objects as `physics.Body`s (collision shape, scale, pose), same order.
      config: the judge's constants.
      jax_meshes: optional object-frame `Mesh`es, same order (else packed from `meshes`).
    """

    def __init__(
        self,
        meshes: Sequence[trimesh.Trimesh],
        bodies: Sequence[Body],
        config: JudgeConfig = JudgeConfig(),
        jax_meshes: Sequence[Mesh] | None = None,
    ):
        if len(meshes) != len(bodies):
            raise ValueError(f"JudgeWorld: {len(meshes)} meshes for {len(bodies)} bodies")
        self.config = config
        self.bodies = list(bodies)
        self.meshes = list(meshes)
        self.poses = [_pose_matrix(b) for b in self.bodies]
        self.world_meshes = []
        for mesh, pose in zip(self.meshes, self.poses):
            posed = mesh.copy()
            posed.apply_transform(pose)
            self.world_meshes.append(posed)
        self.spheres = [
            (
                np.asarray(m.bounding_sphere.primitive.center),
                float(m.bounding_sphere.primitive.radius),
            )
            for m in self.world_meshes
        ]
        self.intersectors = [_intersector(m) for m in self.world_meshes]
        self._object_meshes = list(jax_meshes) if jax_meshes is not None else None
        self._posed: dict[int, Mesh] = {}
        self.offsets, self.offset_radii = _bundle_offsets(config)
        self._sim: _Simulation | None = None

    @classmethod
    def from_scene(
        cls,
        scene,
        objects=None,
        config: JudgeConfig = JudgeConfig(),
        cache_dir=True,
    ) -> JudgeWorld:
        """The world of a `scenes.Scene` (meshes from `scene_library`, bodies `scene_bodies`)."""
        from vacgrasp_jax.grasping.scenes import scene_bodies, scene_library

        library = scene_library(scene, objects)
        bodies = scene_bodies(scene, library, cache_dir)
        return cls([library[o.name] for o in scene.objects], bodies, config)

    @property
    def n_objects(self) -> int:
        return len(self.bodies)

    # -- posed JAX meshes ------------------------------------------------------------------------

    def posed_mesh(self, index: int) -> Mesh:
        """Object `index` as a JAX `Mesh` posed into the world (cached)."""
        if index not in self._posed:
            from vacgrasp_jax.world.meshes import pose_mesh

            if self._object_meshes is not None:
                base = self._object_meshes[index]
            else:
                base = _object_mesh(self.meshes[index], self.bodies[index].scale, self.config)
            self._posed[index] = pose_mesh(base, self.poses[index])
        return self._posed[index]

    # -- stages 1–2 ------------------------------------------------------------------------------

    def _geometry(self, point, approach) -> _Geometry:
        config, g = self.config, self.config.gripper
        back = config.approach_from
        frame = _perpendicular_frame(approach)
        starts = point - back * approach + self.offsets @ frame
        hits = np.full((self.n_objects, len(starts)), np.inf)
        for k, (center, radius) in enumerate(self.spheres):
            along = np.dot(center - point, approach)
            off_line = np.linalg.norm(center - point - along * approach)
            if off_line > radius + config.body_radius:
                continue  # the bundle cannot reach it
            locations, rays, _ = self.intersectors[k].intersects_location(
                starts, np.broadcast_to(approach, starts.shape), multiple_hits=False
            )
            if len(rays):
                t = np.einsum("ij,j->i", locations - starts[rays], approach)
                np.minimum.at(hits[k], rays, t)
        table = _table_hits(starts, approach)
        centre = hits[:, 0]
        target = int(np.argmin(centre)) if len(centre) else None
        if target is None or not np.isfinite(centre[target]) or table[0] <= centre[target]:
            return _Geometry(None, None, (), (), ())
        t_contact = centre[target]
        contact = starts[0] + t_contact * approach
        s = hits - t_contact  # signed distance past the pad's plane
        s_table = table - t_contact
        h = g.band_height
        rho = self.offset_radii
        in_body = rho <= config.body_radius + 1e-9
        collided = [k for k in range(self.n_objects) if np.any(in_body & (s[k] < -h))]
        if np.any(in_body & (s_table < -h)):
            collided.append("table")
        in_pad = rho <= g.pad_radius + 1e-9
        others = [k for k in range(self.n_objects) if k != target]
        covered = tuple(k for k in others if np.any(in_pad & (np.abs(s[k]) <= h)))
        # Only rays that meet the target count: where one misses it (beside a thin or curved
        # object, which the pad wraps round by arc length), nothing lies between pad and target.
        in_vacuum = (rho <= g.vacuum_radius + 1e-9) & np.isfinite(s[target])
        front = s[target] - config.occlusion_tolerance
        occluders = []
        for k, hit in [(k, s[k]) for k in others] + [("table", s_table)]:
            rays = in_vacuum & (hit <= h) & (hit < front)
            if np.any(rays):
                occluders.append((k, float(rho[rays].min())))
        return _Geometry(target, contact, tuple(collided), covered, tuple(occluders))

    # -- stage 3 ---------------------------------------------------------------------------------

    @renamed(contacts="centers")
    def qualities(self, index: int, centers: np.ndarray, approaches: np.ndarray):
        """`grasp_quality` (GraspResult as NumPy, (n,) fields) of the pad on object `index` alone,
        the batch padded to `settings.batch_size` times a power of two, so that the oracle's
        batches of every size share a handful of compiles."""
        from vacgrasp_jax.sim.quality import grasp_quality

        n = len(centers)
        chunk = self.config.settings.batch_size
        size = chunk << max(0, (-(-n // chunk) - 1).bit_length())
        pick = np.minimum(np.arange(size), n - 1)
        result = grasp_quality(
            self.posed_mesh(index),
            np.asarray(centers, np.float32)[pick],
            np.asarray(approaches, np.float32)[pick],
            self.config.gripper,
            settings=self.config.settings,
        )
        return {f.name: np.asarray(getattr(result, f.name))[:n] for f in dataclasses.fields(result)}

    def holdable(self, index: int, n_grasps: int = HOLD_SAMPLES, seed: int = 0) -> bool:
        """Whether any grasp of the pad could hold object `index`, whatever the method: `n_grasps`
        grasps drawn over its surface (uniformly by area), each along the inward face normal,
        judged on the object alone as the oracle does (no neighbours, no path): does one seal with
        a force at least the object's weight? An object none holds is beyond the gripper (the
        benchmark reports attempts at it apart). Cached per mesh, scale and seal settings."""
        body, mesh = self.bodies[index], self.world_meshes[index]
        config = self.config
        key = (body.shape.mesh_hash, round(float(body.scale), 9), config.seal_model,
               config.min_pressure, config.gripper, config.physics.density, n_grasps, seed)  # fmt: skip
        if key not in _HOLDABLE:
            points, faces = trimesh.sample.sample_surface(mesh, n_grasps, seed=seed)
            result = self.qualities(index, points, -mesh.face_normals[faces])
            seals, force = config.seal(result)
            _HOLDABLE[key] = bool(np.any(seals & (force >= self.weight(index))))
        return _HOLDABLE[key]

    def weight(self, index: int) -> float:
        """[N] object `index`'s weight (its collision shape's volume at the physics' density)."""
        body = self.bodies[index]
        return self.config.physics.density * body.shape.volume * body.scale**3 * GRAVITY

    @renamed(contacts="centers")
    def gravity_torque(self, index: int, centers: np.ndarray) -> np.ndarray:
        """(N,) [N m] the torque of object `index`'s weight about each contact point (N, 3): what
        the seal must resist, at rest, to hold it there."""
        com = self.poses[index] @ np.append(self.bodies[index].shape.center_of_mass, 1.0)
        arm = com[:3] - np.asarray(centers, np.float64).reshape(-1, 3)
        return np.linalg.norm(np.cross(arm, [0.0, 0.0, -self.weight(index)]), axis=1)

    # -- stage 4 ---------------------------------------------------------------------------------

    def _simulation(self) -> _Simulation:
        if self._sim is None:
            self._sim = _Simulation(self.bodies, self.config.physics)
        sim = self._sim
        sim.mujoco.mj_resetData(sim.model, sim.data)
        sim.model.opt.timestep = self.config.physics.timestep
        sim.mujoco.mj_forward(sim.model, sim.data)
        return sim

    @renamed(contact="center")
    def lift(self, target: int, center, approach, force_limit: float) -> dict:
        """Stage 4: the force-limited lift of `target` held at `center` (see the module doc).

        Returns a dict: held (bool), broke_at ([s] or None), target_rise [m], rises (n,) [m] of
        every object's centre of mass, timestep [s].
        """
        return _lift(self._simulation(), target, center, approach, force_limit, self.config)

    # -- the judge -------------------------------------------------------------------------------

    @renamed(point="center")
    def judge(self, center, approach) -> Outcome:
        """Judge one grasp (see the module doc); `center` (3,) [m], `approach` (3,) into the
        object (normalised here)."""
        center, approach = _check_grasp(center, approach)
        config = self.config
        stages: dict[str, float] = {}
        clock = time.perf_counter()
        geometry = self._geometry(center, approach)
        stages["geometry"] = round(time.perf_counter() - clock, 6)
        if geometry.target is None:
            return Outcome(False, "missed", None, stage_s=stages)
        base = dict(
            target=geometry.target,
            center=tuple(float(x) for x in geometry.contact),
            covered=geometry.covered,
            collided=geometry.collided,
        )
        if geometry.collided:
            return Outcome(False, "collision", stage_s=stages, **base)
        clock = time.perf_counter()
        quality = self.qualities(geometry.target, geometry.contact[None], approach[None])
        stages["seal"] = round(time.perf_counter() - clock, 6)
        seals, force_limits = config.seal(quality)
        force_limit = float(force_limits[0])
        occluded = geometry.occluded_within(config.seal_radius(quality)[0])
        base.update(
            occluded_by=occluded,
            q=float(quality["q"][0]),
            p=float(quality["pressure"][0]),
            sealed_radius=float(quality["sealed_radius"][0]),
            feasible=bool(quality["feasible"][0]),
            force_limit=force_limit,
            torque_limit=force_limit * config.torque_arm,
        )
        if not seals[0] or occluded:
            return Outcome(False, "no seal", stage_s=stages, **base)
        clock = time.perf_counter()
        lifted = self.lift(geometry.target, geometry.contact, approach, force_limit)
        stages["lift"] = round(time.perf_counter() - clock, 6)
        others = tuple(
            k
            for k, rise in enumerate(lifted["rises"])
            if k != geometry.target and rise > config.others_tolerance
        )
        if not lifted["held"]:
            reason = "dropped"
        elif others:
            reason = "lifted others"
        else:
            reason = "success"
        return Outcome(
            reason == "success",
            reason,
            stage_s=stages,
            others_lifted=others,
            target_rise=float(lifted["target_rise"]),
            seal_broke_at=lifted["broke_at"],
            lift_timestep=float(lifted["timestep"]),
            **base,
        )

    @renamed(points="centers")
    def oracle_quality(self, centers, approaches) -> OracleScores:
        """Stages 1–3 for N candidates, qualities batched per target (see `oracle_quality`)."""
        centers = np.asarray(centers, np.float64).reshape(-1, 3)
        approaches = np.asarray(approaches, np.float64).reshape(-1, 3)
        if len(centers) != len(approaches):
            raise ValueError(
                f"oracle_quality: {len(centers)} centers, {len(approaches)} approaches"
            )
        n = len(centers)
        target = np.full(n, -1, np.int64)
        q = np.zeros(n)
        q_raw = np.zeros(n)
        pressure = np.zeros(n)
        reason = ["missed"] * n
        contacts = np.zeros((n, 3))
        directions = np.zeros((n, 3))
        geometries: list[_Geometry | None] = [None] * n
        for i in range(n):
            center, approach = _check_grasp(centers[i], approaches[i])
            geometry = self._geometry(center, approach)
            if geometry.target is None:
                continue
            target[i] = geometry.target
            contacts[i], directions[i] = geometry.contact, approach
            reason[i] = "collision" if geometry.collided else "ok"
            geometries[i] = geometry
        for k in np.unique(target[target >= 0]):
            rows = np.flatnonzero((target == k) & np.array([r == "ok" for r in reason]))
            if not len(rows):
                continue
            result = self.qualities(int(k), contacts[rows], directions[rows])
            seals, force_limits = self.config.seal(result)
            radii = self.config.seal_radius(result)
            occluded = [bool(geometries[i].occluded_within(r)) for i, r in zip(rows, radii)]
            # The oracle knows the target's mass and centre of mass: a seal too weak to hold its
            # weight, or its torque about the contact (T_max = F_max · torque_arm), is none.
            torque_limits = force_limits * self.config.torque_arm
            held = (force_limits >= self.weight(int(k))) & (
                self.gravity_torque(int(k), contacts[rows]) <= torque_limits
            )
            seals &= ~np.array(occluded) & held
            q_raw[rows] = result["q"]
            pressure[rows] = result["pressure"]
            q[rows] = np.where(seals, result["q"], 0.0)
            for row, sealed in zip(rows, seals):
                if not sealed:
                    reason[row] = "no seal"
        return OracleScores(target, q, q_raw, pressure, tuple(reason))


# -------------------------------------------------------------------------------------------------
# Helpers.


def _check_grasp(center, approach) -> tuple[np.ndarray, np.ndarray]:
    center = np.asarray(center, np.float64).reshape(-1)
    approach = np.asarray(approach, np.float64).reshape(-1)
    if center.shape != (3,) or approach.shape != (3,):
        raise ValueError(
            f"center and approach must be (3,), got {center.shape} and {approach.shape}"
        )
    if not (np.all(np.isfinite(center)) and np.all(np.isfinite(approach))):
        raise ValueError("center and approach must be finite")
    norm = np.linalg.norm(approach)
    if norm < 1e-12:
        raise ValueError("approach must be a non-zero vector")
    return center, approach / norm


def _pose_matrix(body: Body) -> np.ndarray:
    """(4, 4) object-to-world similarity transform (scale, rotation, translation) of a body."""
    pose = trimesh.transformations.quaternion_matrix(body.quaternion)
    pose[:3, :3] *= body.scale
    pose[:3, 3] = body.position
    return pose


# `JudgeWorld.holdable`, once per (mesh, scale, seal settings): scenes reuse the same objects.
_HOLDABLE: dict[tuple, bool] = {}
# Budgets measured once per (mesh, scale): scenes reuse the same objects.
_BUDGETS: dict[tuple[str, float], tuple[int, int, int]] = {}


def _object_mesh(mesh: trimesh.Trimesh, scale: float, config: JudgeConfig) -> Mesh:
    """The object-frame JAX mesh of a trimesh, with a budget measured at `scale` if configured."""
    from vacgrasp_jax.world.meshes import MeshWarning, mesh_from_arrays

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", MeshWarning)
        # Without `measure_budget`, the default list sizes: one program per face bucket for
        # every posed mesh (a budget measured per pose where quality is computed would cost a
        # probe and a compile for each).
        packed = mesh_from_arrays(
            np.asarray(mesh.vertices), np.asarray(mesh.faces), budget=config.measure_budget
        )
    if not config.measure_budget:
        return packed
    from vacgrasp_jax.sim.budget import with_budget

    key = (mesh_hash(mesh), round(float(scale), 9))
    if key not in _BUDGETS:
        _BUDGETS[key] = with_budget(packed, config.gripper, scale=scale).budget
    return dataclasses.replace(packed, budget=_BUDGETS[key])


def _quaternion_error(quaternion: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """(3,) rotation vector (world frame) of q ⊗ q_ref⁻¹ [rad]."""
    w1, v1 = quaternion[0], quaternion[1:]
    w0, v0 = reference[0], -reference[1:]
    w = w1 * w0 - v1 @ v0
    v = w1 * v0 + w0 * v1 + np.cross(v1, v0)
    if w < 0:
        w, v = -w, -v
    s = math.sqrt(float(v @ v))
    if s < 1e-12:
        return 2.0 * v
    return (2.0 * math.atan2(s, w) / s) * v


def _clip(vector: np.ndarray, limit: float) -> np.ndarray:
    norm = math.sqrt(float(vector @ vector))
    return vector if norm <= limit else vector * (limit / norm)


def _lift(sim: _Simulation, target: int, contact, approach, force_limit: float, config) -> dict:
    mujoco, model, data = sim.mujoco, sim.model, sim.data
    body = sim.body_ids[target]
    joint = model.body_jntadr[body]
    dof = model.jnt_dofadr[joint]
    contact = np.asarray(contact, np.float64)
    rotation = data.xmat[body].reshape(3, 3).copy()
    local = rotation.T @ (contact - data.xpos[body])
    reference = data.xquat[body].copy()
    start_com = np.array([data.xipos[b][2] for b in sim.body_ids])

    # Spring constants from the limits; step from the stiffest mode (module doc).
    torque_limit = force_limit * config.torque_arm
    k = force_limit / config.saturation_stretch
    k_rot = torque_limit / config.saturation_angle
    mass = float(model.body_mass[body])
    inertia = float(np.min(model.body_inertia[body]))
    lever = float(np.linalg.norm(contact - data.xipos[body]))
    m_eff = 1.0 / (1.0 / mass + lever**2 / inertia)
    omega = math.sqrt(k / m_eff + k_rot / inertia)
    dt = min(config.physics.timestep, 0.5 / max(omega, 1e-9))
    if dt < config.min_timestep:
        soften = (dt / config.min_timestep) ** 2
        k, k_rot, dt = k * soften, k_rot * soften, config.min_timestep
    c = 2 * config.damping_ratio * math.sqrt(k * m_eff)
    c_rot = 2 * config.damping_ratio * math.sqrt(k_rot * inertia)
    model.opt.timestep = dt

    direction = -np.asarray(approach) if config.lift_direction == "approach" else np.eye(3)[2]
    travel = config.lift_height / config.lift_speed
    total = travel + config.hold_time
    n_steps = max(1, round(total / dt))
    attached, broke_at = True, None
    for step in range(n_steps):
        t = step * dt
        moving = t < travel
        pad = contact + direction * config.lift_height * min(1.0, t / travel if travel else 1.0)
        pad_velocity = direction * config.lift_speed if moving else np.zeros(3)
        rotation = data.xmat[body].reshape(3, 3)
        origin = data.xpos[body]
        point = origin + rotation @ local
        spin = rotation @ data.qvel[dof + 3 : dof + 6]
        velocity = data.qvel[dof : dof + 3] + np.cross(spin, point - origin)
        angle = _quaternion_error(data.xquat[body], reference)
        if attached and (
            np.linalg.norm(point - pad) > config.break_distance
            or np.linalg.norm(angle) > config.break_angle
        ):
            attached, broke_at = False, round(t, 6)
            data.xfrc_applied[body] = 0.0
        if attached:
            force = _clip(k * (pad - point) + c * (pad_velocity - velocity), force_limit)
            torque = _clip(-k_rot * angle - c_rot * spin, torque_limit)
            data.xfrc_applied[body, :3] = force
            data.xfrc_applied[body, 3:] = torque + np.cross(point - data.xipos[body], force)
        mujoco.mj_step(model, data)
    data.xfrc_applied[body] = 0.0
    mujoco.mj_forward(model, data)
    rises = np.array([data.xipos[b][2] for b in sim.body_ids]) - start_com
    rotation = data.xmat[body].reshape(3, 3)
    point = data.xpos[body] + rotation @ local
    held = attached and np.linalg.norm(point - pad) <= config.break_distance
    return {
        "held": bool(held),
        "broke_at": broke_at,
        "target_rise": float(rises[target]),
        "rises": rises,
        "timestep": dt,
    }


# -------------------------------------------------------------------------------------------------
# Functional entry points.


@renamed(point="center")
def judge_grasp(world: JudgeWorld, center, approach) -> Outcome:
    """Judge one grasp on the true scene `world` (see the module doc).

    Args:
      world: the scene state (`JudgeWorld`).
      center: (3,) contact point [m], world frame.
      approach: (3,) approach direction into the object (any length > 0).
    """
    return world.judge(center, approach)


@renamed(points="centers")
def oracle_quality(world: JudgeWorld, centers, approaches) -> OracleScores:
    """The simulator's score of N candidate grasps on the true meshes, to rank them by.

    Per candidate: its target (stage 1) and q of the pad on the target mesh alone, 0 where missed,
    where the gripper's body collides (stage 2), where the pad does not seal (stage 3) or where
    its seal's force F_max is below the target's weight, or its torque limit T_max below the
    weight's torque about the contact (at rest). No lift.
    Qualities are batched through `grasp_quality` per target object.

    Args:
      world: the scene state.
      centers: (N, 3) contact points [m].
      approaches: (N, 3) approach directions into the objects.
    """
    return world.oracle_quality(centers, approaches)

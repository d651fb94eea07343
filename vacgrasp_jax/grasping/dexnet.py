"""Dex-Net 3.0's analytic suction model as a baseline scorer on an observed depth image.

`dexnet3_quality(depth, camera, camera_pose, centers, approaches)` scores candidate suction grasps
(contact point + approach, e.g. from the stages of `planning`) with the seal and wrench-resistance
model of Mahler et al., "Dex-Net 3.0: Computing Robust Vacuum Suction Grasp Targets in Point
Clouds using a New Analytic Model and Deep Learning", ICRA 2018, §IV. Only the analytic model is
here: no GQ-CNN (no weights of it exist in this project). What follows the paper or its code and
what is our own reading for a single depth image is said at each step.

1. Cup (paper §IV-A). A quasi-static spring system: `n_perimeter` vertices on a ring of radius
   r = `cup_radius` in the plane through the contact point normal to the approach d, an apex on
   the cup axis `cup_height` behind the ring (cone half-angle atan(r / h)); perimeter springs join
   neighbouring vertices (rest length 2r·sin(π/n)), flexion springs join every second vertex
   (2r·sin(2π/n)), cone springs join each vertex to the apex (√(r² + h²)).
2. Contact configuration. Each ring vertex moves along d onto the observed surface. With only a
   depth image, the line through the vertex is marched: `n_march` samples from `march_back`
   before to `march_forward` past the ring plane are projected into the image, and the first
   sample at or behind the observed depth (a pixel with a return) is where the line meets the
   surface; the hit is the back-projected point of that pixel, read along d. Pixels without a
   return, and samples outside the image, are free space. The apex stays with the gripper,
   `cup_height` behind the vertex that touches first.
3. Seal (paper §IV-A, its three conditions):
   * energy: the paper bounds the energy of the deformed springs; as the task statement and
     DESIGN §7 put it, no perimeter spring may stretch more than `stretch_limit` (10 %). (A plane
     tilted by θ to the ring stretches a spring by up to 1/cos θ − 1: 10 % is θ ≈ 25°.)
     Flexion and cone strains are returned as diagnostics only;
   * no hole inside the contact ring: lines through `interior_radii` × `n_interior_angles` points
     and the centre must meet the surface, and no deeper than `hole_depth` beyond the plane fitted
     (least squares) to the contacted ring (a gap between two boxes, a cavity, missing data);
   * no cone collision: no interior surface point may lie in front of (towards the apex of) the
     cone faces spanned by the apex and the contacted ring by more than `cone_clearance`. Points
     between the faces and the ring are inside the vacuum chamber, which the compliant cup
     tolerates; this is our reading of "the cone faces do not collide with the object".
   A ring vertex whose line meets no surface (off the object, into missing data) breaks the
   seal too (`missing`).
4. Wrench resistance (paper §IV-B; the constraint matrix of BerkeleyAutomation/dex-net
   `quality.py`, `PointGraspMetrics3D.suction_wrench_resistance`). The contact wrench
   α = (f_x, f_y, f_z, τ_x, τ_y, τ_z) in the contact frame (z = d, into the object; f_z < 0
   pulls) lies in the suction-ring wrench set
       √3 |f_x| ≤ μ (V + f_z),   √3 |f_y| ≤ μ (V + f_z),   √3 |τ_z| ≤ r μ (V + f_z),
       √2 |τ_x| ≤ π r κ,         √2 |τ_y| ≤ π r κ,         f_z ≥ −V,
   with vacuum force V, friction μ and elastic limit κ. The grasp resists the target wrench w
   (the wrench about the centre of mass the contact must apply to hold the object against
   gravity) iff min_α ‖G α − w‖² < `wrench_norm_thresh`, as in the code: G maps the contact
   wrench to the wrench about the centre of mass, torques multiplied by `torque_scaling`. The QP
   (6 variables) is solved by FISTA with an exact projection onto the wrench set (the shared
   term V + f_z couples three 2-D cones: the projection is the best of 8 active sets), checked
   against Clarabel in the tests. The contact frame's x axis lies along the tangential part of
   the load, so the box-shaped friction limits do not depend on the cup's roll (a round cup has
   none); a load along d leaves the roll-0 frame of `geometry.frame_from_approach`.
5. Target wrench from one view. The object, its mass and centre of mass are unknown in clutter:
   a nominal `mass` at the estimated centre of mass c_m = (mean of the surface points under the
   cup) + `com_depth`·d, i.e. the local centroid of the cloud under the cup pushed `com_depth`
   into the object. On a flat top seen from above this puts c_m straight under the contact (no
   torque); a tilted surface loads the cup with the torque com_depth·m·g·sin θ.
6. Quality (paper §IV-C, robust wrench resistance). The fraction of `n_perturbations` perturbed
   grasps that seal and resist, with contact points moved in the tangent plane (σ =
   `position_sigma`) and approaches tilted (σ = `angle_sigma`), times the nominal grasp's seal
   (quality 0 without a seal). The perturbations are one fixed set (`seed`) shared by every
   candidate (common random numbers: the ranking is deterministic and fair between candidates).
   Dex-Net also perturbs object pose, friction and mass; we perturb the gripper pose only.

Shapes are fixed (lines × samples per grasp), kernels are written for one grasp and vmapped; the
candidates are processed in chunks of `chunk` grasps (`geometry.map_chunks`). One compile per
image size, candidate count and config.
"""

from __future__ import annotations

import functools
import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from vacgrasp_jax._deprecation import rename_fields
from vacgrasp_jax.geometry import check_grasps, frame_from_approach, map_chunks, normalize
from vacgrasp_jax.types import Gripper
from vacgrasp_jax.world.camera import Camera

__all__ = ["DexNet3Config", "DexNet3Result", "dexnet3_quality", "suction_wrench_qp"]


@struct.dataclass
class DexNet3Config:
    """Constants of the Dex-Net 3.0 suction model (SI units); all static (they set shapes or are
    compiled in).

    Attributes:
      cup_radius: r [m], radius of the cup's contact ring (default r_G of `Gripper`, 25 mm; the
        Dex-Net 3.0 dataset's README gives its cup as 15 mm across).
      cup_height: h [m], apex behind the ring plane along the cup axis (cone half-angle atan(r/h)).
      n_perimeter: ring vertices (perimeter springs).
      stretch_limit: largest relative stretch of a perimeter spring that still seals (10 %).
      n_interior_angles: interior sample lines per interior radius (hole and cone tests).
      interior_radii: fractions of r of the interior sample circles (plus the centre).
      hole_depth: [m] a surface point inside the ring farther than this beyond the plane fitted
        to the contacted ring is a hole.
      cone_clearance: [m] tolerance of the cone-face collision test.
      march_back, march_forward: [m] extent of each marched line before / past the ring plane.
      n_march: samples per marched line (32: a 2.6 mm step over the default 8 cm; the hit itself is
        the pixel's back-projected point, so the step only bounds the thinnest feature seen).
      vacuum_force: V [N], the suction force.
      friction: μ, cup–object friction coefficient.
      elastic_limit: κ, the cup material's elastic limit in the torque bound √2|τ_x| ≤ π r κ
        (N, as the code uses it: π r κ is a torque for r in metres).
      mass: [kg] nominal object mass (unknown in clutter).
      gravity: (3,) [m/s²] gravity in the world frame (world z up).
      com_depth: [m] the centre-of-mass estimate lies this far along the approach behind the
        local centroid of the surface under the cup.
      torque_scaling: [1/m] torques are multiplied by this in the QP residual (Dex-Net's
        `torque_scaling`); with 1 the residual mixes N and N·m.
      wrench_norm_thresh: [N²] resisted iff the QP's squared residual is below this (Dex-Net's
        `wrench_norm_thresh`, 1e-3).
      qp_iterations: FISTA iterations of the wrench QP.
      n_perturbations: perturbed grasps per candidate in the robust quality.
      position_sigma: [m] standard deviation of the contact point perturbation (tangent plane).
      angle_sigma: [rad] standard deviation of the approach tilt perturbation.
      seed: PRNG seed of the (shared) perturbation set.
      chunk: candidates per chunk (memory ∝ chunk × lines × samples).
    """

    cup_radius: float = struct.field(pytree_node=False, default=Gripper().pad_radius)
    cup_height: float = struct.field(pytree_node=False, default=0.020)
    n_perimeter: int = struct.field(pytree_node=False, default=8)
    stretch_limit: float = struct.field(pytree_node=False, default=0.10)
    n_interior_angles: int = struct.field(pytree_node=False, default=12)
    interior_radii: tuple[float, ...] = struct.field(pytree_node=False, default=(0.25, 0.5, 0.75))
    hole_depth: float = struct.field(pytree_node=False, default=0.010)
    cone_clearance: float = struct.field(pytree_node=False, default=0.002)
    march_back: float = struct.field(pytree_node=False, default=0.030)
    march_forward: float = struct.field(pytree_node=False, default=0.050)
    n_march: int = struct.field(pytree_node=False, default=32)
    vacuum_force: float = struct.field(pytree_node=False, default=250.0)
    friction: float = struct.field(pytree_node=False, default=0.5)
    elastic_limit: float = struct.field(pytree_node=False, default=0.005)
    mass: float = struct.field(pytree_node=False, default=0.25)
    gravity: tuple[float, float, float] = struct.field(pytree_node=False, default=(0.0, 0.0, -9.81))
    com_depth: float = struct.field(pytree_node=False, default=0.020)
    torque_scaling: float = struct.field(pytree_node=False, default=1.0)
    wrench_norm_thresh: float = struct.field(pytree_node=False, default=1e-3)
    qp_iterations: int = struct.field(pytree_node=False, default=100)
    n_perturbations: int = struct.field(pytree_node=False, default=8)
    position_sigma: float = struct.field(pytree_node=False, default=0.002)
    angle_sigma: float = struct.field(pytree_node=False, default=0.05)
    seed: int = struct.field(pytree_node=False, default=0)
    chunk: int = struct.field(pytree_node=False, default=256)

    def __post_init__(self):
        checks = {
            "cup_radius": self.cup_radius > 0,
            "cup_height": self.cup_height > 0,
            "n_perimeter": isinstance(self.n_perimeter, int) and self.n_perimeter >= 4,
            "stretch_limit": self.stretch_limit > 0,
            "n_interior_angles": isinstance(self.n_interior_angles, int)
            and self.n_interior_angles >= 1,
            "interior_radii": all(0 < f < 1 for f in self.interior_radii),
            "hole_depth": self.hole_depth > 0,
            "cone_clearance": self.cone_clearance >= 0,
            "march_back": self.march_back > 0,
            "march_forward": self.march_forward > 0,
            "n_march": isinstance(self.n_march, int) and self.n_march >= 2,
            "vacuum_force": self.vacuum_force > 0,
            "friction": self.friction >= 0,
            "elastic_limit": self.elastic_limit >= 0,
            "mass": self.mass >= 0,
            "com_depth": self.com_depth >= 0,
            "torque_scaling": self.torque_scaling > 0,
            "wrench_norm_thresh": self.wrench_norm_thresh > 0,
            "qp_iterations": isinstance(self.qp_iterations, int) and self.qp_iterations >= 1,
            "n_perturbations": isinstance(self.n_perturbations, int) and self.n_perturbations >= 0,
            "position_sigma": self.position_sigma >= 0,
            "angle_sigma": self.angle_sigma >= 0,
            "chunk": isinstance(self.chunk, int) and self.chunk >= 1,
        }
        for name, ok in checks.items():
            if not ok:
                raise ValueError(f"DexNet3Config: invalid {name}={getattr(self, name)!r}")
        if len(self.gravity) != 3 or not all(math.isfinite(g) for g in self.gravity):
            raise ValueError(f"DexNet3Config: invalid gravity={self.gravity!r}")


@struct.dataclass
class DexNet3Result:
    """Scores of N candidate grasps (`dexnet3_quality`); diagnostics are of the nominal grasp.

    Attributes:
      seal: (N,) bool, the cup seals (no over-stretched perimeter spring, no hole, no cone
        collision, every ring vertex on the surface).
      scores: (N,) in [0, 1], the robust wrench resistance (fraction of perturbed grasps that
        seal and resist), 0 without a seal.
      resisted: (N,) bool, the nominal grasp resists the target wrench (seal or not).
      max_stretch: (N,) largest relative stretch of a perimeter spring (inf where a vertex
        misses the surface).
      max_flexion_strain, max_cone_strain: (N,) largest |relative strain| of the flexion and cone
        springs (diagnostics).
      hole: (N,) bool, an interior line misses the surface or meets it beyond `hole_depth`.
      cone_collision: (N,) bool, the surface reaches in front of the cone faces.
      missing: (N,) bool, a ring vertex's line meets no surface.
      residual: (N,) the wrench QP's residual ‖G α − w‖ (N, torques scaled).
      contact_wrench: (N, 6) the QP's α = (f_x, f_y, f_z, τ_x, τ_y, τ_z) [N, N·m] in the contact
        frame.
      com: (N, 3) centre-of-mass estimate in the world frame [m].
    """

    seal: jax.Array
    scores: jax.Array
    resisted: jax.Array
    max_stretch: jax.Array
    max_flexion_strain: jax.Array
    max_cone_strain: jax.Array
    hole: jax.Array
    cone_collision: jax.Array
    missing: jax.Array
    residual: jax.Array
    contact_wrench: jax.Array
    com: jax.Array


rename_fields(DexNet3Result, quality="scores")


# ---------------------------------------------------------------------------------------------------
# The suction-ring wrench QP (paper §IV-B).


def _limits(config: DexNet3Config):
    """(k_f, k_z, τ_max): √3|f_x| ≤ μ s ⇔ |f_x| ≤ k_f s, |τ_z| ≤ k_z s (s = V + f_z), and
    |τ_x|, |τ_y| ≤ τ_max."""
    k_f = config.friction / math.sqrt(3.0)
    k_z = config.cup_radius * config.friction / math.sqrt(3.0)
    tau_max = math.pi * config.cup_radius * config.elastic_limit / math.sqrt(2.0)
    return k_f, k_z, tau_max


def _project(alpha, config: DexNet3Config):
    """Euclidean projection of α = (f_x, f_y, f_z, τ_x, τ_y, τ_z) onto the wrench set."""
    k_f, k_z, tau_max = _limits(config)
    v = config.vacuum_force
    s0 = alpha[2] + v
    y = jnp.abs(jnp.stack([alpha[0], alpha[1], alpha[5]]))
    k = jnp.array([k_f, k_f, k_z], alpha.dtype)
    # For a fixed s ≥ 0 the best x_i is y_i clipped to ±k_i s, and the cost in s is
    # φ(s) = (s − s0)² + Σ (|y_i| − k_i s)₊², convex; its minimiser solves the stationarity of one
    # active set A: s = (s0 + Σ_A k_i |y_i|) / (1 + Σ_A k_i²). Take the best of the 8 candidates.
    subsets = jnp.array(list(itertools.product((0.0, 1.0), repeat=3)), alpha.dtype)  # (8, 3)
    s = (s0 + subsets @ (k * y)) / (1.0 + subsets @ (k * k))
    s = jnp.maximum(s, 0.0)
    cost = (s - s0) ** 2 + jnp.sum(jnp.maximum(y[None] - k[None] * s[:, None], 0.0) ** 2, axis=1)
    s = s[jnp.argmin(cost)]
    bound = k * s
    fx = jnp.clip(alpha[0], -bound[0], bound[0])
    fy = jnp.clip(alpha[1], -bound[1], bound[1])
    tz = jnp.clip(alpha[5], -bound[2], bound[2])
    tx = jnp.clip(alpha[3], -tau_max, tau_max)
    ty = jnp.clip(alpha[4], -tau_max, tau_max)
    return jnp.stack([fx, fy, s - v, tx, ty, tz])


def _wrench_matrix(arm, config: DexNet3Config):
    """(6, 6) G: contact wrench (contact frame) → wrench about the centre of mass, torques scaled.
    `arm` (3,) is the contact point minus the centre of mass, in the contact frame [m]."""
    s = config.torque_scaling
    cross = jnp.array(
        [[0.0, -arm[2], arm[1]], [arm[2], 0.0, -arm[0]], [-arm[1], arm[0], 0.0]], arm.dtype
    )
    top = jnp.concatenate([jnp.eye(3, dtype=arm.dtype), jnp.zeros((3, 3), arm.dtype)], axis=1)
    bottom = jnp.concatenate([s * cross, s * jnp.eye(3, dtype=arm.dtype)], axis=1)
    return jnp.concatenate([top, bottom], axis=0)


def suction_wrench_qp(
    arm: jax.Array, target: jax.Array, config: DexNet3Config = DexNet3Config()
) -> tuple[jax.Array, jax.Array]:
    """min_α ‖G α − w‖² over the suction-ring wrench set, by FISTA (one problem; vmap for more).

    Args:
      arm: (3,) contact point minus centre of mass, in the contact frame [m].
      target: (6,) w, the wrench about the centre of mass the contact must apply, in the contact
        frame (force [N], torque [N·m], unscaled).
      config: the model's constants.
    Returns:
      alpha: (6,) the contact wrench (f_x, f_y, f_z, τ_x, τ_y, τ_z) [N, N·m];
      residual2: () ‖G α − w_scaled‖², torques scaled by `torque_scaling`.
    """
    g = _wrench_matrix(arm, config)
    w = jnp.concatenate([target[:3], config.torque_scaling * target[3:]])
    h = g.T @ g
    b = g.T @ w
    step = 1.0 / jnp.sum(h * h) ** 0.5  # 1 / ‖H‖_F ≤ 1 / λ_max
    # Warm start: the unconstrained solution G⁻¹ w (G is block lower-triangular), projected.
    s = config.torque_scaling
    force = w[:3]
    start = _project(jnp.concatenate([force, w[3:] / s - jnp.cross(arm, force)]), config)

    def body(_, state):
        x, z, t = state
        x_new = _project(z - step * (h @ z - b), config)
        t_new = 0.5 * (1.0 + jnp.sqrt(1.0 + 4.0 * t * t))
        z_new = x_new + ((t - 1.0) / t_new) * (x_new - x)
        return x_new, z_new, t_new

    alpha, _, _ = jax.lax.fori_loop(
        0, config.qp_iterations, body, (start, start, jnp.ones((), start.dtype))
    )
    r = g @ alpha - w
    return alpha, jnp.sum(r * r)


# ---------------------------------------------------------------------------------------------------
# Seal: the cup's lines marched through the depth image (paper §IV-A).


def _line_offsets(config: DexNet3Config) -> tuple[np.ndarray, np.ndarray]:
    """In-plane offsets (L, 2) [m] of the marched lines: the ring vertices first, then the centre
    and the interior circles; and the interior lines' radii as fractions of r (L − n_perimeter,)."""
    r = config.cup_radius
    n = config.n_perimeter
    ring_angle = 2.0 * np.pi * np.arange(n) / n
    offsets = [np.stack([r * np.cos(ring_angle), r * np.sin(ring_angle)], axis=1)]
    fractions = [np.zeros(1)]
    offsets.append(np.zeros((1, 2)))
    m = config.n_interior_angles
    for j, f in enumerate(config.interior_radii):
        angle = 2.0 * np.pi * (np.arange(m) + 0.5 * (j % 2)) / m
        offsets.append(np.stack([f * r * np.cos(angle), f * r * np.sin(angle)], axis=1))
        fractions.append(np.full(m, f))
    return np.concatenate(offsets).astype(np.float32), np.concatenate(fractions).astype(np.float32)


def _march(depth, pose, camera: Camera, origins, direction, config: DexNet3Config):
    """Where lines origins + t·direction first meet the observed surface.

    Args:
      origins: (L, 3) WCS [m]; direction: (3,) unit.
    Returns:
      t: (L,) [m] the hit's coordinate along `direction` relative to its origin; found: (L,).
    """
    h_img, w_img = depth.shape
    t = jnp.linspace(-config.march_back, config.march_forward, config.n_march, dtype=jnp.float32)
    points = origins[:, None, :] + t[None, :, None] * direction  # (L, T, 3)
    rotation, translation = pose[:3, :3], pose[:3, 3]
    rel = points - translation
    # p_C = Rᵀ (p_W − t), written per coordinate (cheaper than a batched matmul on XLA CPU).
    x, y, z = (sum(rel[..., k] * rotation[k, j] for k in range(3)) for j in range(3))
    safe_z = jnp.where(z > 1e-6, z, 1.0)
    col = jnp.round(camera.fx * x / safe_z + camera.cx).astype(jnp.int32)
    row = jnp.round(camera.fy * y / safe_z + camera.cy).astype(jnp.int32)
    inside = (z > 1e-6) & (col >= 0) & (col < w_img) & (row >= 0) & (row < h_img)
    flat = jnp.clip(row, 0, h_img - 1) * w_img + jnp.clip(col, 0, w_img - 1)
    observed = depth.reshape(-1)[flat]
    behind = inside & (observed > 0) & (z >= observed)
    found = jnp.any(behind, axis=1)
    first = jnp.argmax(behind, axis=1)  # first sample at or behind the surface
    take = lambda a: jnp.take_along_axis(a, first[:, None], axis=1)[:, 0]  # noqa: E731
    d_hit, r_hit, c_hit = take(observed), take(row), take(col)
    # The hit: that pixel's back-projected point, read along the line.
    ray = jnp.stack(
        [(c_hit - camera.cx) / camera.fx, (r_hit - camera.cy) / camera.fy, jnp.ones_like(d_hit)],
        axis=-1,
    )
    hit = d_hit[:, None] * (ray @ rotation.T) + translation
    return jnp.where(found, (hit - origins) @ direction, 0.0), found


def _grasp(depth, pose, center, approach, camera: Camera, config: DexNet3Config):
    """Seal and wrench resistance of one grasp. Returns a dict of () / (3,) / (6,) arrays."""
    offsets, fractions = _line_offsets(config)
    n = config.n_perimeter
    r, h = config.cup_radius, config.cup_height
    d = normalize(approach)
    frame = frame_from_approach(d)
    ex, ey = frame[0], frame[1]
    origins = center + offsets[:, :1] * ex + offsets[:, 1:] * ey
    t, found = _march(depth, pose, camera, origins, d, config)
    t_ring, found_ring = t[:n], found[:n]
    t_in, found_in = t[n:], found[n:]
    missing = ~jnp.all(found_ring)

    # Springs of the contact configuration (in-plane positions fixed, heights t along d).
    big = jnp.float32(jnp.inf)
    rest_perimeter = 2.0 * r * math.sin(math.pi / n)
    rest_flexion = 2.0 * r * math.sin(2.0 * math.pi / n)
    rest_cone = math.hypot(r, h)
    dt1 = jnp.roll(t_ring, -1) - t_ring
    dt2 = jnp.roll(t_ring, -2) - t_ring
    stretch = jnp.sqrt(1.0 + (dt1 / rest_perimeter) ** 2) - 1.0
    max_stretch = jnp.where(missing, big, jnp.max(stretch))
    flexion = jnp.sqrt(1.0 + (dt2 / rest_flexion) ** 2) - 1.0
    t_apex = jnp.min(jnp.where(found_ring, t_ring, big)) - h
    t_apex = jnp.where(missing, -h, t_apex)
    cone = jnp.sqrt(r * r + (t_ring - t_apex) ** 2) / rest_cone - 1.0

    # Plane fitted to the contacted ring: t ≈ a + b·u + c·v (exact least squares for a regular
    # ring: Σ u = Σ v = Σ u v = 0, Σ u² = Σ v² = n r² / 2).
    u_ring, v_ring = offsets[:n, 0], offsets[:n, 1]
    a = jnp.mean(t_ring)
    b = jnp.sum(t_ring * u_ring) / (0.5 * n * r * r)
    c = jnp.sum(t_ring * v_ring) / (0.5 * n * r * r)
    u_in, v_in = offsets[n:, 0], offsets[n:, 1]
    plane_in = a + b * u_in + c * v_in
    hole = jnp.any(~found_in | (t_in - plane_in > config.hole_depth))
    # Cone faces: from the apex (radius 0) to the ring plane at radius r, linear in the radius.
    face = t_apex + fractions * (plane_in - t_apex)
    cone_collision = jnp.any(found_in & (t_in < face - config.cone_clearance))
    seal = ~missing & (max_stretch <= config.stretch_limit) & ~hole & ~cone_collision

    # Target wrench: nominal mass at the local centroid under the cup, com_depth into the object.
    hits = origins + t[:, None] * d
    weight = found.astype(jnp.float32)
    centroid = jnp.sum(hits * weight[:, None], axis=0) / jnp.maximum(jnp.sum(weight), 1.0)
    com = centroid + config.com_depth * d
    contact = center + a * d  # the contact point on the fitted ring plane
    load = -config.mass * jnp.asarray(config.gravity, jnp.float32)  # force the cup must apply
    # Contact frame: z = d, x along the load's tangential part (roll-invariant), else roll 0.
    tangential = load - jnp.dot(load, d) * d
    norm_t = jnp.linalg.norm(tangential)
    x_axis = jnp.where(norm_t > 1e-6 * (1.0 + jnp.linalg.norm(load)), tangential / norm_t, ex)
    y_axis = jnp.cross(d, x_axis)
    rotation = jnp.stack([x_axis, y_axis, d])  # rows: contact axes in WCS
    arm = rotation @ (contact - com)
    target = jnp.concatenate([rotation @ load, jnp.zeros(3, jnp.float32)])
    alpha, residual2 = suction_wrench_qp(arm, target, config)
    resisted = residual2 < config.wrench_norm_thresh
    return dict(
        seal=seal,
        resisted=resisted,
        max_stretch=max_stretch,
        max_flexion_strain=jnp.where(missing, big, jnp.max(jnp.abs(flexion))),
        max_cone_strain=jnp.where(missing, big, jnp.max(jnp.abs(cone))),
        hole=hole,
        cone_collision=cone_collision,
        missing=missing,
        residual=jnp.sqrt(residual2),
        contact_wrench=alpha,
        com=com,
    )


def _perturbations(config: DexNet3Config) -> np.ndarray:
    """(K, 4) standard normal draws (two in-plane shifts, two tilts) of the shared set."""
    rng = np.random.default_rng(config.seed)
    return rng.standard_normal((config.n_perturbations, 4)).astype(np.float32)


@functools.partial(jax.jit, static_argnames=("config",))
def _quality(depth, pose, centers, approaches, camera: Camera, config: DexNet3Config):
    # Row 0 is the nominal grasp (no perturbation), rows 1… the shared perturbation set.
    noise = jnp.asarray(np.concatenate([np.zeros((1, 4), np.float32), _perturbations(config)]))

    def one(center, approach):
        frame = frame_from_approach(normalize(approach))
        ex, ey = frame[0], frame[1]
        shifted = center + config.position_sigma * (noise[:, :1] * ex + noise[:, 1:2] * ey)
        tilted = normalize(
            approach + config.angle_sigma * (noise[:, 2:3] * ex + noise[:, 3:4] * ey)
        )
        grasps = jax.vmap(lambda c, a: _grasp(depth, pose, c, a, camera, config))(shifted, tilted)
        ok = (grasps["seal"] & grasps["resisted"]).astype(jnp.float32)
        robust = jnp.mean(ok[1:]) if config.n_perturbations else ok[0]
        nominal = {k: v[0] for k, v in grasps.items()}
        nominal["scores"] = jnp.where(nominal["seal"], robust, 0.0)
        return nominal

    def chunk(grasps):
        return jax.vmap(one)(*grasps)

    return map_chunks(chunk, (centers, approaches), config.chunk)


def dexnet3_quality(
    depth: jax.Array,
    camera: Camera,
    camera_pose: jax.Array,
    centers: jax.Array,
    approaches: jax.Array,
    config: DexNet3Config = DexNet3Config(),
) -> DexNet3Result:
    """Dex-Net 3.0's robust suction quality of N candidate grasps on one depth image.

    Args:
      depth: (H, W) [m], 0 = no return (`camera.render_depth`, a sensor's image).
      camera: intrinsics (static); its image size must match `depth`.
      camera_pose: (4, 4) camera-to-world transform.
      centers: (N, 3) contact points on the observed surface, world frame [m].
      approaches: (N, 3) approach directions (into the surface), world frame; normalised here.
      config: the model's constants (static; see the module doc).
    Returns:
      DexNet3Result with (N,) seal, scores ∈ [0, 1] and the nominal grasps' diagnostics.
    """
    depth = jnp.asarray(depth, jnp.float32)
    if depth.ndim != 2 or depth.shape != (camera.height, camera.width):
        raise ValueError(
            f"dexnet3_quality: depth is {depth.shape}, the camera ({camera.height}, {camera.width})"
        )
    pose = jnp.asarray(camera_pose, jnp.float32)
    if pose.shape != (4, 4):
        raise ValueError(f"dexnet3_quality: camera_pose must be (4, 4), got {pose.shape}")
    centers, approaches, _ = check_grasps("dexnet3_quality", centers, approaches, single=False)
    if centers.shape[0] == 0:
        raise ValueError("dexnet3_quality: no candidates")
    centers, approaches = jnp.asarray(centers), jnp.asarray(approaches)
    return DexNet3Result(**_quality(depth, pose, centers, approaches, camera, config))

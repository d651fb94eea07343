"""Pytree types shared by the pipeline stages.

Everything that sets an array shape is a static (hashable) field, so a change of gripper or of
numerical settings recompiles, while a change of mesh of the same size bucket or of grasp pose does not.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
from flax import struct

WRENCH_FRAMES = ("contact", "pad")


@struct.dataclass
class Gripper:
    """The soft vacuum gripper (paper IV-A, IV-H); SI units.

    Attributes:
      vacuum_radius: r_v [m], radius of the vacuum region Reg.V, measured as arc length on the pad.
      pad_radius: r_G [m], radius of the gripping pad (the base's round footprint, restriction (3)).
      band_height: H [m], how far pad points may move along the approach relative to the pad centre
        (restriction (2)); the band is anchored at the pad centre's surface hit, see `projection`.
      spoke_step: Δθ [rad], the largest angle between neighbouring spokes.
      radial_step: Δr [m], the largest radial step between neighbouring vertices (restriction (6)).
      link_step: Δd [m], the longest link between neighbouring vertices (restriction (7)).
      friction: μ, pad–object friction coefficient.
      weight_spread: σ_W, each triangle weight lies in [1 − σ_W, 1 + σ_W] (28).
      profile_step: [m] spacing of the rays cast along each spoke to sample the surface profile.
      infeasible_penalty: κ, weight of the wrench-limit violation in the elastic QP (see `qp`).
      wrench_frame: the frame the paper's friction terms (18)–(19) and limits (23)–(24) are
        evaluated in. "contact" (default): x along the net tangential direction of the contact's
        area-weighted normals, fixed by the contact itself, so q does not depend on the pad's roll
        (a round pad has none). "pad": the literal reading, the pad frame of the grasp's roll; q
        then depends on the direction of a tilt in that frame (see `wrench`).
    """

    vacuum_radius: float = struct.field(pytree_node=False, default=0.020)
    pad_radius: float = struct.field(pytree_node=False, default=0.025)
    band_height: float = struct.field(pytree_node=False, default=0.030)
    spoke_step: float = struct.field(pytree_node=False, default=0.045 * math.pi)
    radial_step: float = struct.field(pytree_node=False, default=0.002)
    link_step: float = struct.field(pytree_node=False, default=0.002)
    friction: float = struct.field(pytree_node=False, default=0.5)
    weight_spread: float = struct.field(pytree_node=False, default=0.1)
    profile_step: float = struct.field(pytree_node=False, default=0.001)
    infeasible_penalty: float = struct.field(pytree_node=False, default=10.0)
    wrench_frame: str = struct.field(pytree_node=False, default="contact")

    def __post_init__(self):
        if self.wrench_frame not in WRENCH_FRAMES:
            raise ValueError(
                f"Gripper: invalid wrench_frame={self.wrench_frame!r} (one of {', '.join(WRENCH_FRAMES)})"
            )
        checks = {
            "vacuum_radius": self.vacuum_radius > 0,
            "pad_radius": self.pad_radius >= self.vacuum_radius,
            "band_height": self.band_height > 0,
            "spoke_step": 0 < self.spoke_step <= math.pi / 2,
            "radial_step": self.radial_step > 0,
            "link_step": self.link_step > 0,
            "friction": self.friction >= 0,
            "weight_spread": 0 <= self.weight_spread < 1,
            "profile_step": 0 < self.profile_step < self.link_step,
            "infeasible_penalty": self.infeasible_penalty > 0,
        }
        for name, ok in checks.items():
            if not (ok and math.isfinite(getattr(self, name))):
                raise ValueError(f"Gripper: invalid {name}={getattr(self, name)!r}")

    @property
    def pad_area(self) -> float:
        """A^G = π r_G² [m²], the area the vacuum force acts on (22)."""
        return math.pi * self.pad_radius**2

    @property
    def vacuum_area(self) -> float:
        """A^{Reg.V} = π r_v² [m²] (5)."""
        return math.pi * self.vacuum_radius**2


@struct.dataclass
class GripperParams:
    """The gripper's continuous design parameters as a differentiable pytree (SI units).

    Every field is a traced array, so `jax.grad` with respect to a `GripperParams` works and a
    change of value does not recompile. It is used beside a static `Gripper`, which keeps the
    layout's counts (spokes, rings, profile samples) and every setting that is not continuous in
    q; see `GripperDesign`.

    Attributes:
      vacuum_radius: () r_v [m].
      pad_radius: () r_G [m], ≥ r_v.
      friction: () μ.
    """

    vacuum_radius: jax.Array
    pad_radius: jax.Array
    friction: jax.Array

    @classmethod
    def of(cls, gripper: Gripper) -> GripperParams:
        """The parameters of a `Gripper`, as float32 arrays."""
        return cls(
            *(
                jnp.asarray(getattr(gripper, name), jnp.float32)
                for name in ("vacuum_radius", "pad_radius", "friction")
            )
        )


@struct.dataclass
class GripperDesign:
    """A gripper whose continuous parameters are traced: `params` on the static layout `static`.

    It reads like a `Gripper` (the same attribute names), so every stage that takes a gripper takes
    one; pass it as a traced argument (not a static one) to a jitted function. The pad keeps the
    counts of `static` (spokes, rings, profile samples) and its rings and profile samples are
    stretched to the traced radii (`pad.ring_arcs`, `pad.profile_radii`): rings inside Reg.V stay
    equally spaced in [0, r_v] and the outer ones in [r_v, r_G]. Settings that only enter q through
    comparisons (H, Δθ, Δr, Δd, profile step, κ, σ_W, the wrench frame) stay those of `static`.
    """

    params: GripperParams
    static: Gripper = struct.field(pytree_node=False, default=Gripper())

    def __post_init__(self):
        leaves = jax.tree.leaves(self.params)
        if any(isinstance(x, jax.core.Tracer) for x in leaves):
            return
        r_v, r_g, mu = (float(x) for x in leaves)
        if not (0 < r_v <= r_g and mu >= 0 and all(map(math.isfinite, (r_v, r_g, mu)))):
            raise ValueError(
                f"GripperDesign: invalid parameters vacuum_radius={r_v!r}, pad_radius={r_g!r}, "
                f"friction={mu!r} (need 0 < r_v <= r_G, μ >= 0)"
            )

    vacuum_radius = property(lambda self: self.params.vacuum_radius)
    pad_radius = property(lambda self: self.params.pad_radius)
    friction = property(lambda self: self.params.friction)
    band_height = property(lambda self: self.static.band_height)
    spoke_step = property(lambda self: self.static.spoke_step)
    radial_step = property(lambda self: self.static.radial_step)
    link_step = property(lambda self: self.static.link_step)
    weight_spread = property(lambda self: self.static.weight_spread)
    profile_step = property(lambda self: self.static.profile_step)
    infeasible_penalty = property(lambda self: self.static.infeasible_penalty)
    wrench_frame = property(lambda self: self.static.wrench_frame)

    @property
    def pad_area(self) -> jax.Array:
        return math.pi * self.params.pad_radius**2

    @property
    def vacuum_area(self) -> jax.Array:
        return math.pi * self.params.vacuum_radius**2


# List sizes (clusters, crossings, samples) where neither `Settings` nor the mesh's budget give them.
DEFAULT_LIMITS = (384, 4096, 2048)
# Faces are stored in the leaf order of a median-split tree over their centres, so consecutive
# blocks of this many faces are spatially compact clusters: culling tests clusters, then faces.
CLUSTER_SIZE = 16
# A patch is PATCH_SIZE × PATCH_SIZE cells (the networks' input, paper IV-G).
PATCH_SIZE = 24
# Grasps with q <= Q_MIN are not used for training nor evaluated (paper IV-H).
Q_MIN = 0.3


@struct.dataclass
class Settings:
    """Numerical settings of the JAX kernels (not physics).

    Attributes:
      qp_iterations: interior-point iterations of the weight QP (the paper allows 100 of its solver).
      max_clusters: face clusters (16 faces each) kept per grasp after culling to the pad's cylinder.
      max_crossings: (face, spoke) crossings listed per grasp (see `projection`).
      max_samples: (face, profile sample) pairs ray-tested per grasp.
        Each is a grasp's share: a batch's grasps share one list of B times it, filled grasp
        after grasp, so a grasp may need more where the others need less (grasps alike in one
        batch, e.g. many rolls of one contact on a dense spot, are more often redone). The three
        default to None: sized from the mesh (`Mesh.budget`, measured where quality is first
        computed, see `budget.measured`), else `DEFAULT_LIMITS`. A number given here wins.
      fallback_factor: a grasp that overflows one of the three limits is recomputed with all of them
        this many times larger; only if that overflows too is `overflow` set.
      batch_size: grasps evaluated together inside `lax.map` for batched calls.
    """

    qp_iterations: int = struct.field(pytree_node=False, default=12)
    max_clusters: int | None = struct.field(pytree_node=False, default=None)
    max_crossings: int | None = struct.field(pytree_node=False, default=None)
    max_samples: int | None = struct.field(pytree_node=False, default=None)
    fallback_factor: int = struct.field(pytree_node=False, default=4)
    batch_size: int = struct.field(pytree_node=False, default=32)

    def for_mesh(self, mesh: Mesh) -> Settings:
        """These settings with every list size given: from here, else `mesh.budget`, else the
        defaults."""
        return self._sized(mesh.budget or DEFAULT_LIMITS)

    def _sized(self, sizes: tuple[int, int, int]) -> Settings:
        """These settings with the list sizes not given here taken from `sizes`."""
        names = ("max_clusters", "max_crossings", "max_samples")
        return dataclasses.replace(
            self, **{n: getattr(self, n) or size for n, size in zip(names, sizes)}
        )

    def fallback(self) -> Settings:
        """The settings a grasp that overflowed is recomputed with: limits × `fallback_factor`
        (list sizes not given are taken as `DEFAULT_LIMITS`; see `for_mesh`)."""
        k = self.fallback_factor
        sized = self._sized(DEFAULT_LIMITS)
        return dataclasses.replace(
            sized,
            max_clusters=k * sized.max_clusters,
            max_crossings=k * sized.max_crossings,
            max_samples=k * sized.max_samples,
            fallback_factor=1,
        )

    def __post_init__(self):
        for name in (
            "qp_iterations",
            "max_clusters",
            "max_crossings",
            "max_samples",
            "fallback_factor",
            "batch_size",
        ):
            value = getattr(self, name)
            if value is None and name.startswith("max_"):
                continue
            if not (isinstance(value, int) and value >= 1):
                raise ValueError(f"Settings: invalid {name}={value!r}")


@struct.dataclass
class Mesh:
    """A triangle mesh as fixed-shape arrays (faces padded to a size bucket). WCS, metres.

    Attributes:
      triangles: (n_faces, 3, 3) vertex positions of each face [m]; padded faces are all zeros.
      valid: (n_faces,) bool, False for padding.
      centers: (n_faces, 3) centre of each face's bounding sphere [m].
      radii: (n_faces,) bounding-sphere radius [m]; negative for padding.
      cluster_centers: (n_faces // 16, 3) sphere centres of blocks of 16 consecutive faces
        (faces are stored in the leaf order of a median-split tree, so blocks are compact) [m].
      cluster_radii: (n_faces // 16,) their radii [m], negative for all-padding blocks.
      budget: static (clusters, crossings, samples) list sizes the projection needs on this mesh
        (2ᵏ or 1.5 · 2ᵏ, measured by `budget.with_budget`), or None for `DEFAULT_LIMITS`.
    """

    triangles: jax.Array
    valid: jax.Array
    centers: jax.Array
    radii: jax.Array
    cluster_centers: jax.Array
    cluster_radii: jax.Array
    budget: tuple[int, int, int] | None = struct.field(pytree_node=False, default=None)

    @property
    def n_faces(self) -> int:
        return self.triangles.shape[0]


@struct.dataclass
class PadContact:
    """The pad after deformation tracking, in the gripper frame (GCS) of one grasp.

    Attributes:
      vertices: (n_vertices, 3) pad vertex positions in GCS [m].
      vertex_contact: (n_vertices,) bool, vertex lies on the surface under restrictions (2)–(7).
      arc_length: (n_vertices,) rest arc length from the pad centre [m] (static layout).
      triangle_contact: (n_triangles,) bool, all three vertices in contact.
      in_vacuum: (n_triangles,) bool, triangle lies in Reg.V (all vertices at arc length ≤ r_v).
      frame: (3, 3) rows are the GCS x, y, z axes in WCS.
      center: (3,) WCS origin of the GCS (the grasp's contact point) [m].
      overflow: () bool, candidate lists overflowed even at the fallback limits (raise
        `Settings.max_*`).
    """

    vertices: jax.Array
    vertex_contact: jax.Array
    arc_length: jax.Array
    triangle_contact: jax.Array
    in_vacuum: jax.Array
    frame: jax.Array
    center: jax.Array
    overflow: jax.Array


@struct.dataclass
class GraspResult:
    """Grasp quality and what produced it. Batched calls add a leading batch axis to every field.

    Attributes:
      q: () grasp quality in (0, 1], eq. (11) (penalised when infeasible, see `qp`).
      feasible: () bool, some weights W satisfy the wrench limits (22)–(28).
      pressure: () normalised pressure p of eq. (17), in [0, 1].
      contact_area: () area of all pad triangles in contact [m²].
      vacuum_area: () A^cov, area of contact triangles in Reg.V [m²] (5).
      n_contact: () number of pad triangles in contact.
      sealed_radius: () [m] radius of the largest contact ring closed around the pad centre
        within Reg.V (`pad.sealed_radius`): the vacuum inside it cannot leak; r_v for a full seal.
      wrench: (4,) G W / A^G, the normalised (F_x, F_y, F_z, T_z) at the optimal weights
        (T_z in metres, as in eq. (11)).
      violation: () largest normalised wrench-limit violation at the optimal weights.
      overflow: () bool, candidate lists overflowed even at the fallback limits; the result
        may be wrong.
    """

    q: jax.Array
    feasible: jax.Array
    pressure: jax.Array
    contact_area: jax.Array
    vacuum_area: jax.Array
    n_contact: jax.Array
    sealed_radius: jax.Array
    wrench: jax.Array
    violation: jax.Array
    overflow: jax.Array

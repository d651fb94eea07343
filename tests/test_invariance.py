"""What the physics demands of q: convergence in the profile step, real cliffs kept, no dependence on
the pad's roll (under the default wrench frame), continuity in the approach, and unchanged results
where the core's fixes should not move them.

Compile budget: every mesh is padded into the 4096-face bucket and every call is one batch of 32
grasps, so the module compiles one batched program per gripper (default, 4× finer profile, the
literal pad frame), the default one shared with test_quality and test_projection.
"""

from __future__ import annotations

import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from vacgrasp_jax.geometry import frame_from_approach
from vacgrasp_jax.sim.quality import grasp_quality
from vacgrasp_jax.types import Gripper, Settings
from vacgrasp_jax.world.meshes import MeshWarning, mesh_from_arrays

BUCKET = 4096
BATCH = 32
DEFAULT = Gripper()
FINE = Gripper(profile_step=DEFAULT.profile_step / 4)
# The 4× finer profile lists 4× the samples; one program, no fallback.
FINE_SETTINGS = Settings(max_samples=8192, max_crossings=8192, fallback_factor=1)
LITERAL = Gripper(wrench_frame="pad")
DOWN = np.array([0.0, 0.0, -1.0])


def in_bucket(surface: trimesh.Trimesh):
    """`Mesh` of `surface` padded into the shared bucket with a strip of faces far from every pad."""
    parts = [surface]
    n_more = BUCKET // 2 + 2 - len(surface.faces)
    if n_more > 0:
        n_quads = (n_more + 1) // 2
        x = np.repeat(np.arange(n_quads + 1) * 1e-3, 2)
        y = np.tile([0.0, 1e-3], n_quads + 1)
        vertices = np.stack([0.5 + x, 0.5 + y, np.zeros_like(x)], 1)
        k = 2 * np.arange(n_quads)
        faces = np.concatenate([np.stack([k, k + 2, k + 1], 1), np.stack([k + 1, k + 2, k + 3], 1)])
        parts.append(trimesh.Trimesh(vertices, faces, process=False))
    joined = trimesh.util.concatenate(parts)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", MeshWarning)
        # The default list sizes: one program for every surface of the bucket (the budget only
        # sizes lists, `test_budget`).
        mesh = mesh_from_arrays(joined.vertices, joined.faces, budget=False)
    assert mesh.n_faces == BUCKET, len(joined.faces)
    return mesh


def sphere(radius: float) -> trimesh.Trimesh:
    """An icosphere (edges ~R/16) down to 120° from its top pole: every face a pad here can see
    (the grasps tilt by at most 20°, the silhouette lies at most 110° from the pole), in the bucket."""
    whole = trimesh.creation.icosphere(subdivisions=4, radius=radius)
    keep = np.all(whole.vertices[whole.faces][:, :, 2] >= -0.5 * radius - 1e-12, axis=1)
    return trimesh.Trimesh(whole.vertices, whole.faces[keep], process=False)


def cylinder(radius: float) -> trimesh.Trimesh:
    """A cylinder lying along x, its top line at z = radius; facets ≤ 2 mm around."""
    sections = max(48, math.ceil(2 * math.pi * radius / 0.002))
    tube = trimesh.creation.cylinder(radius=radius, height=0.06, sections=sections)
    tube.apply_transform(trimesh.transformations.rotation_matrix(math.pi / 2, [0, 1, 0]))
    return tube


def box(size=(0.1, 0.1, 0.04), at=(0.0, 0.0, 0.0)) -> trimesh.Trimesh:
    b = trimesh.creation.box(size).subdivide_to_size(0.007)
    b.apply_translation(at)
    return b


def tilted(degrees: float, azimuth: float = 0.0) -> np.ndarray:
    a = math.radians(degrees)
    return np.array(
        [math.sin(a) * math.cos(azimuth), math.sin(a) * math.sin(azimuth), -math.cos(a)]
    )


def run(mesh, grasps, gripper=DEFAULT, settings=Settings(), rolls=None):
    """Results (NumPy) of up to BATCH grasps [(center, approach)], padded to one batch."""
    n = len(grasps)
    assert 0 < n <= BATCH
    grasps = list(grasps) + [grasps[0]] * (BATCH - n)
    centers = np.array([g[0] for g in grasps], float)
    approaches = np.array([g[1] for g in grasps], float)
    roll = np.zeros(BATCH) if rolls is None else np.pad(rolls, (0, BATCH - n), mode="edge")
    result = grasp_quality(mesh, centers, approaches, gripper, roll=roll, settings=settings)
    return jax.tree.map(lambda x: np.asarray(x)[:n], jax.device_get(result))


def curved_grasps(kind: str, radius: float) -> list:
    """A top grasp, two tilted ones, and one off the top along the inward normal."""
    top = np.array([0.0, 0.0, radius])
    grasps = [(top, DOWN), (top, tilted(10)), (top, tilted(10, math.pi / 2))]
    polar = math.radians(20)
    if kind == "sphere":
        normal = np.array([math.sin(polar), 0.0, math.cos(polar)])
    else:  # around the cylinder's axis (x)
        normal = np.array([0.0, math.sin(polar), math.cos(polar)])
    grasps.append((radius * normal, -normal))
    return grasps


CURVED = [("sphere", r) for r in (0.010, 0.015, 0.020, 0.050, 0.100)] + [
    ("cylinder", r) for r in (0.010, 0.015, 0.030, 0.100)
]
# The large cylinders need programs of their own (~13 s): slow; the small ones share the spheres'.
CONVERGENCE_CASES = [
    pytest.param(kind, r, marks=pytest.mark.slow) if (kind, r) in {("cylinder", 0.03), ("cylinder", 0.1)} else (kind, r)
    for kind, r in CURVED
]  # fmt: skip


@pytest.fixture(scope="module")
def curved_meshes() -> dict:
    return {
        (kind, r): in_bucket(sphere(r) if kind == "sphere" else cylinder(r)) for kind, r in CURVED
    }


@pytest.mark.parametrize("kind, radius", CONVERGENCE_CASES)
def test_quality_converges_in_the_profile_step(curved_meshes, kind, radius):
    """The default 1 mm profile gives q within 0.01 of a 4× finer one on spheres and cylinders of
    radius 10–100 mm (the face-based cliff test, the profile through the faces between samples,
    and the faces followed past the last sample; before, a 15 mm sphere moved by 0.04 and, with
    a circle continuation, the 10 mm cylinder by 0.015)."""
    mesh = curved_meshes[(kind, radius)]
    grasps = curved_grasps(kind, radius)
    coarse = run(mesh, grasps)
    fine = run(mesh, grasps, FINE, FINE_SETTINGS)
    assert not coarse.overflow.any() and not fine.overflow.any()
    assert np.all(coarse.n_contact > 0)
    np.testing.assert_allclose(coarse.q, fine.q, atol=0.01, err_msg=f"{kind} r={radius}")


def test_small_sphere_is_wrapped_to_its_silhouette(curved_meshes):
    """A 15 mm sphere: the pad wraps it down to the equator (arc πR/2 = 23.6 mm > r_v), so Reg.V
    is covered nearly whole (p ≈ 0.73 at 45 spokes) at either profile step."""
    mesh = curved_meshes[("sphere", 0.015)]
    top = [(np.array([0.0, 0.0, 0.015]), DOWN)]
    for gripper, settings in ((DEFAULT, Settings()), (FINE, FINE_SETTINGS)):
        p = run(mesh, top, gripper, settings).pressure[0]
        assert 0.70 < p < 0.76, (gripper.profile_step, p)


@pytest.fixture(scope="module")
def cliffs() -> dict:
    """A 5 mm step, a free box edge, a 4 mm gap between two boxes (tops at z = 20 mm), and a crack:
    the same boxes 0.2 mm apart."""
    step = trimesh.util.concatenate(
        [box((0.05, 0.1, 0.04), (-0.025, 0, 0)), box((0.05, 0.1, 0.03), (0.025, 0, -0.005))]
    )
    gap = trimesh.util.concatenate(
        [box((0.05, 0.1, 0.04), (-0.025, 0, 0)), box((0.05, 0.1, 0.04), (0.029, 0, 0))]
    )
    crack = trimesh.util.concatenate(
        [box((0.05, 0.1, 0.04), (-0.025, 0, 0)), box((0.05, 0.1, 0.04), (0.0252, 0, 0))]
    )
    return {
        "step": in_bucket(step),
        "edge": in_bucket(box()),
        "gap": in_bucket(gap),
        "crack": in_bucket(crack),
        "terrace": in_bucket(terrace()),
        "strips": in_bucket(strips()),
    }


def _sheet(x: np.ndarray, z=None) -> trimesh.Trimesh:
    """An open heightfield over the columns `x` × 21 rows y ∈ [−50, 50] mm, faces up, at heights
    `z` (per column; 20 mm where not given)."""
    z = np.full(len(x), 0.02) if z is None else z
    y = np.linspace(-0.05, 0.05, 21)
    vertices = np.array([(xi, yj, zi) for xi, zi in zip(x, z) for yj in y])
    n = len(y)
    faces = []
    for i in range(len(x) - 1):
        for j in range(n - 1):
            a, b, c, d = i * n + j, (i + 1) * n + j, (i + 1) * n + j + 1, i * n + j + 1
            faces += [(a, b, c), (a, c, d)]  # counter-clockwise seen from +z: faces up
    return trimesh.Trimesh(vertices, np.array(faces), process=False)


def strips() -> trimesh.Trimesh:
    """A top at z = 20 mm with a crack 0.4 mm wide along y at x = 5.3 mm, between strips of faces
    0.3 mm wide: a 1 mm profile sample falling into the crack hits faces up to ~1.8 mm apart,
    which alone do not tell a crack from a gap."""
    x0, width = 0.0053, 0.0004
    left = np.concatenate([np.linspace(-0.05, 0.002, 27), np.arange(0.0023, x0, 0.0003), [x0]])
    right = x0 + width + np.arange(0, 0.003, 0.0003)
    right = np.concatenate([right, np.linspace(x0 + width + 0.003, 0.05, 24)])
    return trimesh.util.concatenate([_sheet(left), _sheet(right)])


def terrace() -> trimesh.Trimesh:
    """A top at z = 20 mm that falls 0.5 mm along a ramp from x = 5.3 to 5.78 mm and then drops
    1.9 mm at a wall (less than a link Δd): a surface the pad follows, whose ramp many of the
    1 mm profile's spokes step over unseen (an open heightfield, faces up)."""
    x = np.concatenate(
        [np.linspace(-0.05, 0.005, 23), [0.0053, 0.00578], np.linspace(0.006, 0.05, 23)]
    )
    z = np.where(
        x <= 0.0053, 0.02, np.where(x <= 0.00578, 0.02 - 0.0005 * (x - 0.0053) / 0.00048, 0.0176)
    )
    wall = int(np.flatnonzero(x == 0.00578)[0])
    x = np.insert(x, wall + 1, x[wall])  # the wall: the same x twice, the top and the foot
    z = np.insert(z, wall + 1, 0.0176)
    return _sheet(x, z)


def disk_fraction(a: float, r: float = DEFAULT.pad_radius) -> float:
    """Share of the disk of radius r on the side x ≤ a of a straight line."""
    return (r * r * (math.pi - math.acos(a / r)) + a * math.sqrt(r * r - a * a)) / (math.pi * r * r)


@pytest.mark.parametrize(
    "name, center_x, line",
    [("step", -0.005, 0.005), ("edge", 0.045, 0.005), ("gap", -0.005, 0.005)],
)
def test_real_cliffs_stay_cliffs(cliffs, name, center_x, line):
    """A step, an edge and a gap end contact at either profile step: the contact covers only the
    pad's part before the line (the rings up to the last sample before it), not the whole pad."""
    mesh = cliffs[name]
    full = run(cliffs["edge"], [(np.array([0.0, 0.0, 0.02]), DOWN)]).contact_area[0]
    grasp = [(np.array([center_x, 0.0, 0.02]), DOWN)]
    areas = []
    for gripper, settings in ((DEFAULT, Settings()), (FINE, FINE_SETTINGS)):
        share = run(mesh, grasp, gripper, settings).contact_area[0] / full
        # Between the disk cut 2 mm (one ring step) before the line and the disk cut at it.
        assert disk_fraction(line - 0.0025) - 0.02 < share < disk_fraction(line) + 0.01, (
            name,
            share,
        )
        areas.append(share)
    assert abs(areas[0] - areas[1]) < 0.03


def test_a_crack_is_bridged(cliffs):
    """Boxes 0.2 mm apart are one surface to the pad (a crack of a scan): samples falling into the
    crack do not end contact (without the rule 84% of the pad is in contact at the default step;
    the 4 mm gap above stays a gap). The crack is measured along each spoke, where it is
    0.2 mm / cos θ wide: the spokes within 24° of its direction see more than 0.5 mm and stop
    there, at either profile step: where no sample falls in, the faces are walked across the
    unseen part (longer than a crack), so both steps give the same contact."""
    full = run(cliffs["edge"], [(np.array([0.0, 0.0, 0.02]), DOWN)]).contact_area[0]
    grasp = [(np.array([-0.005, 0.0, 0.02]), DOWN)]
    shares = []
    for gripper, settings in ((DEFAULT, Settings()), (FINE, FINE_SETTINGS)):
        share = run(cliffs["crack"], grasp, gripper, settings).contact_area[0] / full
        assert share > 0.94, (gripper.profile_step, share)
        shares.append(share)
    assert abs(shares[0] - shares[1]) < 0.005, shares


def test_a_crack_between_unsampled_faces_is_walked_across(cliffs):
    """The strips' 0.4 mm crack: where a 1 mm sample falls into it, the faces it and its
    neighbours hit lie farther apart than a crack, and the faces between are walked across it;
    the spokes within 37° of the x axis (a crack of at most 0.5 mm along them) bridge it, the
    others stop there, at either profile step alike (without the walk: 0.69 of the pad at 1 mm,
    0.74 at 0.25 mm)."""
    full = run(cliffs["edge"], [(np.array([0.0, 0.0, 0.02]), DOWN)]).contact_area[0]
    grasp = [(np.array([0.0, 0.0, 0.02]), DOWN)]
    shares = [
        run(cliffs["strips"], grasp, gripper, settings).contact_area[0] / full
        for gripper, settings in ((DEFAULT, Settings()), (FINE, FINE_SETTINGS))
    ]
    assert min(shares) > 0.76, shares
    assert abs(shares[0] - shares[1]) < 0.005, shares


def test_a_drop_under_a_link_behind_an_unseen_ramp_is_followed(cliffs):
    """The terrace's drop of 1.9 mm, after a 0.5 mm ramp: no cliff at either profile step. At
    1 mm many spokes step from the top straight to the foot (2.4 mm, more than Δd, across faces
    no sample saw): the faces walked from sample to sample find the ramp and the drop under Δd."""
    full = run(cliffs["edge"], [(np.array([0.0, 0.0, 0.02]), DOWN)]).contact_area[0]
    grasp = [(np.array([0.0, 0.0, 0.02]), DOWN)]
    shares = []
    for gripper, settings in ((DEFAULT, Settings()), (FINE, FINE_SETTINGS)):
        shares.append(run(cliffs["terrace"], grasp, gripper, settings).contact_area[0] / full)
    assert min(shares) > 0.95 and abs(shares[0] - shares[1]) < 0.02, shares


ROLLS = np.radians(np.arange(0, 360, 30.0))


@pytest.mark.parametrize(
    "name, center, approach",
    [
        ("plane 10°", np.array([0.0, 0.0, 0.02]), tilted(10, 0.3)),
        ("plane 15°", np.array([0.0, 0.0, 0.02]), tilted(15, 1.0)),
        ("sphere r=50 mm, 10°", np.array([0.0, 0.0, 0.05]), tilted(10, 0.7)),
        pytest.param(
            "cylinder r=30 mm, 12°",
            np.array([0.0, 0.0, 0.03]),
            tilted(12, 0.5),
            marks=pytest.mark.slow,  # ~10 s, a mesh bucket of its own
        ),
    ],
)
def test_quality_does_not_depend_on_the_roll(cliffs, curved_meshes, name, center, approach):
    """Under the default (contact) wrench frame q stays within 0.01 over a full turn of the pad on
    tilted contacts; in the literal pad frame it moves far more."""
    mesh = {"plane": cliffs["edge"], "sphere": curved_meshes[("sphere", 0.05)]}.get(
        name.split()[0], curved_meshes[("cylinder", 0.03)]
    )
    grasps = [(center, approach)] * len(ROLLS)
    q = run(mesh, grasps, rolls=ROLLS).q
    assert np.ptp(q) <= 0.01, (name, q)
    literal = run(mesh, grasps, LITERAL, rolls=ROLLS).q
    assert np.ptp(literal) > 5 * max(np.ptp(q), 1e-3), (name, literal)


def feasibility_limit(mesh, gripper, roll: float) -> float:
    """The smallest tilt [°] (0.25° steps, approach tilted towards world x) that is infeasible."""
    tilts = np.concatenate([np.arange(16.0, 19.0, 0.25), np.arange(58.0, 63.0, 0.25)])
    grasps = [(np.array([0.0, 0.0, 0.02]), tilted(t)) for t in tilts]
    feasible = run(mesh, grasps, gripper, rolls=np.full(len(tilts), roll)).feasible
    return float(tilts[np.argmin(feasible)]) if not feasible.all() else math.inf


@pytest.mark.parametrize("direction, literal_limit", [(0.0, 17.6), (45.0, 16.6), (135.0, 60.5)])
def test_literal_frame_has_direction_dependent_limits(cliffs, direction, literal_limit):
    """On a plane, the literal reading is feasible up to 17.6° tilted along a pad axis, 16.6° at
    45° and 60.5° at 135° to it; the default gives the paper's along-axis 17.6° in every direction.
    (A roll ψ turns the tilt's direction in the pad frame by −ψ.)"""
    mesh = cliffs["edge"]
    roll = math.radians(-direction)
    assert abs(feasibility_limit(mesh, LITERAL, roll) - literal_limit) <= 0.5
    assert abs(feasibility_limit(mesh, DEFAULT, roll) - 17.6) <= 0.5


def test_frame_is_continuous_in_the_approach():
    """The pad frame turns smoothly as the approach sweeps through the old |d_x| = 0.9 switch."""
    angles = np.radians(np.linspace(55.0, 75.0, 401))  # d_x = sin(angle) crosses 0.9 at 64.2°
    approaches = np.stack([np.sin(angles), 0.2 * np.ones_like(angles), -np.cos(angles)], 1)
    frames = np.asarray(jax.vmap(frame_from_approach)(jnp.asarray(approaches, jnp.float32)))
    steps = np.linalg.norm(np.diff(frames, axis=0), axis=(1, 2))
    assert steps.max() < 5 * np.radians(20.0 / 400), steps.max()
    np.testing.assert_allclose(
        frames @ frames.transpose(0, 2, 1), np.broadcast_to(np.eye(3), frames.shape), atol=1e-5
    )
    top = np.asarray(frame_from_approach(jnp.array([0.0, 0.0, -1.0])))
    np.testing.assert_allclose(top, [[1, 0, 0], [0, -1, 0], [0, 0, -1]], atol=1e-7)


def test_quality_is_continuous_across_the_old_switch(curved_meshes):
    """On a 50 mm sphere at the point whose inward normal has |d_x| = 0.9, q changes smoothly as the
    approach sweeps across that direction (the old frame's helper axis switched there)."""
    mesh = curved_meshes[("sphere", 0.050)]
    polar = math.asin(0.9)
    point = 0.05 * np.array([math.sin(polar), 0.0, math.cos(polar)])
    angles = polar + np.radians(np.linspace(-1.5, 1.5, BATCH))
    grasps = [(point, -np.array([math.sin(a), 0.0, math.cos(a)])) for a in angles]
    q = run(mesh, grasps).q
    assert np.abs(np.diff(q)).max() <= 0.01, q


# Computed with the kernel at git revision 74d5f7b (before the profile, frame and roll fixes).
UNCHANGED = [
    ("box tilt 0", 0.99336, "edge", np.array([0.0, 0.0, 0.02]), DOWN),
    ("box tilt 5", 0.90724, "edge", np.array([0.0, 0.0, 0.02]), tilted(5)),
    ("box tilt 10", 0.82414, "edge", np.array([0.0, 0.0, 0.02]), tilted(10)),
    ("box tilt 15", 0.75053, "edge", np.array([0.0, 0.0, 0.02]), tilted(15)),
    ("sphere r=50 mm", 0.92282, ("sphere", 0.05), np.array([0.0, 0.0, 0.05]), DOWN),
    ("sphere r=100 mm", 0.98663, ("sphere", 0.1), np.array([0.0, 0.0, 0.1]), DOWN),
]


def test_results_unchanged_where_the_fixes_should_not_move_them(cliffs, curved_meshes):
    """Flat faces tilted along a pad axis and large radii: |Δq| ≤ 1e-3 against the old kernel."""
    for label, expected, key, center, approach in UNCHANGED:
        mesh = cliffs[key] if isinstance(key, str) else curved_meshes[key]
        q = run(mesh, [(center, approach)]).q[0]
        assert abs(q - expected) <= 1e-3, (label, q, expected)


def test_quarter_turns_keep_the_label_on_embedded_objects():
    """The rot90 augmentation's premise (`patches.rotate_patches`, `TrainConfig.augment`): a grasp
    turned by k·90° about its approach has the same q. Random grasps within 15° of the inward
    normal on two embedded objects (curved and edged, 4096 faces each), at a random roll and its
    three quarter turns. Tolerance from the measured roll spread: the discretisation of the pad's
    45 spokes still turns with the pad (the stated median 0.005 and max 0.04)."""
    from vacgrasp_jax.world.objects import default_objects
    from vacgrasp_jax.world.sampling import sample_surface_grasps

    objects = default_objects()
    deltas = []
    for i, name in enumerate(("can", "cross")):
        mesh = in_bucket(trimesh.Trimesh(*_arrays(objects[name]), process=False))
        centers, approaches = sample_surface_grasps(
            trimesh.Trimesh(*_arrays(objects[name]), process=False), BATCH // 4, seed=i,
            cone_angle=math.radians(15),
        )  # fmt: skip
        roll0 = np.random.default_rng(i).uniform(0, 2 * math.pi, BATCH // 4)
        grasps = [(c, d) for c, d in zip(centers, approaches)] * 4
        rolls = np.concatenate([roll0 + k * math.pi / 2 for k in range(4)])
        q = run(mesh, grasps, rolls=rolls).q.reshape(4, -1)
        deltas.append(np.abs(q[1:] - q[0]).ravel())
    deltas = np.concatenate(deltas)
    print(f"quarter turns: median |Δq| {np.median(deltas):.4f}, max {deltas.max():.4f}")
    assert np.median(deltas) <= 0.005 and deltas.max() <= 0.04


def _arrays(mesh):
    """Vertices and faces of a `Mesh`'s valid triangles."""
    triangles = np.asarray(mesh.triangles)[np.asarray(mesh.valid)].reshape(-1, 3)
    return triangles, np.arange(len(triangles)).reshape(-1, 3)


# Measured with `benchmarks/bench_convergence.py` (same grasps): 95th percentiles of |Δq|
# 0.0004–0.0074 on the eight (docs/simulator.md).
@pytest.mark.slow  # ~3 min: two profile steps on eight 3k-face scans
def test_quality_converges_on_the_ycb_fixture_scans(ycb_fixture_dir):
    """96 random grasps within 20° of the normal per fixture mesh, the default 1 mm profile against
    0.25 mm: median |Δq| ≤ 0.001 and 95th percentile ≤ 0.01 on every mesh."""
    import dataclasses

    from vacgrasp_jax.world.meshes import load_folder, to_trimesh
    from vacgrasp_jax.world.sampling import sample_surface_grasps

    for name, mesh in sorted(load_folder(ycb_fixture_dir).items()):
        base = Settings().for_mesh(mesh)
        fine_settings = dataclasses.replace(
            base, max_samples=4 * base.max_samples, max_crossings=4 * base.max_crossings
        )
        centers, approaches = sample_surface_grasps(
            to_trimesh(mesh), 96, seed=0, cone_angle=math.radians(20)
        )
        coarse = grasp_quality(mesh, centers, approaches)
        fine = grasp_quality(mesh, centers, approaches, gripper=FINE, settings=fine_settings)
        assert not np.any(coarse.overflow) and not np.any(fine.overflow), name
        delta = np.abs(np.asarray(coarse.q) - np.asarray(fine.q))
        assert np.median(delta) <= 1e-3, (name, np.median(delta))
        assert np.percentile(delta, 95) <= 0.01, (name, np.percentile(delta, 95))

"""`grasp_quality` end to end on analytic meshes: known answers, orderings, restrictions, API.

Compile budget: every mesh here is in the 4096-face bucket and batched calls use 64 grasps, so the
whole module costs one compile per entry point (single, batch of 64, details, gradient, and the
x64 gradient check), shared with the other test modules that use the same `Gripper()`/`Settings()`.
"""

from __future__ import annotations

import dataclasses
import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from vacgrasp_jax.sim.pad import pad_layout
from vacgrasp_jax.sim.quality import _batch_jit, grasp_details, grasp_quality, spread
from vacgrasp_jax.types import Gripper, Settings
from vacgrasp_jax.world.meshes import MeshWarning, mesh_from_arrays
from vacgrasp_jax.world.objects import default_objects

GRIPPER = Gripper()
SETTINGS = Settings()
LAYOUT = pad_layout(GRIPPER)
BATCH = 32  # one batch shape for every batched call (test_projection's too: one compile)
BUCKET = 4096  # one face bucket for every mesh
DOWN = np.array([0.0, 0.0, -1.0])  # approach from above: the inward normal of a face facing +z

# The box: 100 × 100 × 40 mm, top face z = 20 mm, edges ≤ 7 mm.
BOX_HALF = 0.05
BOX_TOP = np.array([0.0, 0.0, 0.02])
TILTS = (0, 5, 10, 15, 16, 17, 18, 19, 20, 21, 22, 25)  # degrees
EDGE_DISTANCES = (40, 30, 25, 20, 15, 10, 5, 2, 0)  # mm from the box's +x edge
SPHERE_RADII = (0.100, 0.050, 0.030, 0.020)


def tilted(degrees: float, azimuth: float = 0.0) -> np.ndarray:
    """The approach DOWN tilted by `degrees` towards the azimuth (radians, about +z)."""
    a = math.radians(degrees)
    return np.array(
        [math.sin(a) * math.cos(azimuth), math.sin(a) * math.sin(azimuth), -math.cos(a)]
    )


def in_bucket(surface: trimesh.Trimesh) -> object:
    """`Mesh` of `surface`, padded into the shared 4096-face bucket where it is smaller.

    The padding is real geometry: a small block half a metre away, never near any pad here.
    """
    parts = [surface]
    if len(surface.faces) <= BUCKET // 2:
        ballast = trimesh.creation.box((0.02, 0.02, 0.02)).subdivide_to_size(0.004)
        ballast.apply_translation([0.5, 0.5, 0.0])
        parts.append(ballast)
    joined = trimesh.util.concatenate(parts)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", MeshWarning)  # sphere caps are open surfaces
        # The default list sizes: one program for every surface of the bucket (the budget only
        # sizes lists, `test_budget`).
        mesh = mesh_from_arrays(joined.vertices, joined.faces, budget=False)
    assert mesh.n_faces == BUCKET, len(joined.faces)
    return mesh


def sphere_cap(radius: float) -> trimesh.Trimesh:
    """The top of an icosphere centred at the origin (pole at z = radius), edges ~1.5–4 mm.

    Only the part the pad can reach is kept (polar angle ≤ 75°; ≤ 40° for the large sphere), which
    keeps the cluster count inside the pad's cylinder under `Settings.max_clusters`.
    """
    subdivisions, max_polar = (5, 40.0) if radius > 0.06 else (4, 75.0)
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    keep = np.all(
        sphere.vertices[sphere.faces][:, :, 2] >= radius * math.cos(math.radians(max_polar)) - 1e-9,
        axis=1,
    )
    return trimesh.Trimesh(sphere.vertices, sphere.faces[keep], process=False)


@pytest.fixture(scope="module")
def box():
    surface = trimesh.creation.box((2 * BOX_HALF, 2 * BOX_HALF, 0.04)).subdivide_to_size(0.007)
    return in_bucket(surface)


@pytest.fixture(scope="module")
def spheres() -> dict:
    """radius -> (Mesh, the cap as a trimesh for sampling)."""
    out = {}
    for radius in SPHERE_RADII:
        cap = sphere_cap(radius)
        out[radius] = (in_bucket(cap), cap)
    return out


def run_batch(mesh, grasps: list[tuple[np.ndarray, np.ndarray]]):
    """Results of up to BATCH grasps, evaluated as one batch of BATCH (padded with the first)."""
    assert 0 < len(grasps) <= BATCH
    centers = np.array([g[0] for g in grasps] + [grasps[0][0]] * (BATCH - len(grasps)))
    approaches = np.array([g[1] for g in grasps] + [grasps[0][1]] * (BATCH - len(grasps)))
    result = jax.device_get(grasp_quality(mesh, centers, approaches, GRIPPER, settings=SETTINGS))
    return jax.tree.map(lambda x: x[: len(grasps)], result)


@pytest.fixture(scope="module")
def box_results(box) -> dict:
    """label -> GraspResult fields (NumPy) for the tilt and edge sweeps and a pad off the box."""
    grasps = {f"tilt {t}": (BOX_TOP, tilted(t)) for t in TILTS}
    grasps |= {
        f"edge {e}": (BOX_TOP + [BOX_HALF - e * 1e-3, 0.0, 0.0], DOWN) for e in EDGE_DISTANCES
    }
    grasps["off"] = (np.array([0.3, 0.3, 0.0]), DOWN)
    result = run_batch(box, list(grasps.values()))
    return {label: jax.tree.map(lambda x, i=i: x[i], result) for i, label in enumerate(grasps)}


def polygon_area(radius: float) -> float:
    """Area of the pad's regular n_spokes-gon of circumradius `radius` (the flat pad's area)."""
    n = LAYOUT.n_spokes
    return 0.5 * n * radius**2 * math.sin(2 * math.pi / n)


# -------------------------------------------------------------------------------------------------
# Analytic cases.


@pytest.mark.parametrize("path", ["single", "batched"])
def test_ideal_flat_contact(box, box_results, path):
    """Approach along the inward normal of a big flat face: the ideal grasp, q → 1."""
    if path == "single":
        r = jax.device_get(grasp_quality(box, BOX_TOP, DOWN, GRIPPER, settings=SETTINGS))
    else:
        r = box_results["tilt 0"]
    assert not r.overflow
    assert r.n_contact == LAYOUT.n_triangles  # the whole pad lies on the face
    assert r.contact_area == pytest.approx(polygon_area(GRIPPER.pad_radius), rel=1e-5)
    assert r.q >= 0.95, f"q = {r.q}, violation = {r.violation}, wrench = {r.wrench}"
    assert r.feasible, f"violation = {r.violation}, wrench = {r.wrench}"


def test_pad_off_the_object(box_results):
    r = box_results["off"]
    assert r.n_contact == 0
    assert r.pressure == 0.0 and r.contact_area == 0.0 and r.vacuum_area == 0.0
    assert r.q == pytest.approx(math.exp(-1.0), abs=1e-4)
    np.testing.assert_array_equal(r.wrench, 0.0)


@pytest.fixture(scope="module")
def pole_results(spheres) -> dict:
    """radius -> result of the grasp at the pole, approach along the inward normal."""
    return {
        radius: jax.device_get(
            grasp_quality(mesh, [0.0, 0.0, radius], DOWN, GRIPPER, settings=SETTINGS)
        )
        for radius, (mesh, _) in spheres.items()
    }


def test_quality_falls_with_curvature(pole_results):
    """R 100 > 50 > 30 > 20 mm, approach along the inward normal at the pole."""
    rows = [pole_results[radius] for radius in SPHERE_RADII]
    report = ", ".join(
        f"R {radius * 1e3:g} mm: q={r.q:.4f}" for radius, r in zip(SPHERE_RADII, rows, strict=True)
    )
    assert not any(r.overflow for r in rows), report
    assert all(r.n_contact > 0 for r in rows), report
    assert np.all(np.diff([r.q for r in rows]) < 0), report


def test_quality_falls_with_tilt(box_results):
    """A flat face tilted away from the approach: q falls, and the friction cone ends between 15°
    and 22° (DESIGN §3: |F_x| ≤ (√3/3) μ F_v fails once sin α ≳ 0.289/0.9 at μ = 0.5)."""
    rows = [box_results[f"tilt {t}"] for t in TILTS]
    assert not any(r.overflow for r in rows)
    q = np.array([r.q for r in rows])
    feasible = np.array([bool(r.feasible) for r in rows])
    report = ", ".join(
        f"{t}°: q={r.q:.4f}{'' if r.feasible else ' (infeasible)'}"
        for t, r in zip(TILTS, rows, strict=True)
    )
    assert np.all(np.diff(q) < 0), report
    tilts = np.array(TILTS)
    assert feasible[tilts <= 15].all(), report
    assert not feasible[tilts >= 22].any(), report
    # One switch: feasible up to some angle in [15°, 22°), infeasible beyond.
    switch = np.argmin(feasible)
    assert feasible[:switch].all() and not feasible[switch:].any(), report
    assert 15 < TILTS[switch] <= 22, report


def test_quality_falls_toward_an_edge(box_results):
    """The pad centre moves from 40 mm to 0 mm from the box's edge."""
    rows = [box_results[f"edge {e}"] for e in EDGE_DISTANCES]
    q = np.array([r.q for r in rows])
    contact = np.array([r.n_contact for r in rows])
    report = ", ".join(
        f"{e} mm: q={r.q:.4f} ({r.n_contact} tri)"
        for e, r in zip(EDGE_DISTANCES, rows, strict=True)
    )
    assert not any(r.overflow for r in rows)
    distances = np.array(EDGE_DISTANCES)
    # Until the pad (r_G = 25 mm) reaches the edge nothing changes...
    assert np.all(contact[distances >= 25] == LAYOUT.n_triangles), report
    np.testing.assert_allclose(q[distances >= 25], q[0], atol=1e-4, err_msg=report)
    # ...then contact and quality fall with every step towards the edge.
    over = distances < 25
    assert np.all(np.diff(contact[over]) < 0) and contact[over][0] < LAYOUT.n_triangles, report
    assert np.all(np.diff(q[over]) < 0) and q[over][0] < q[0], report
    # At the edge half the pad is on the face.
    assert contact[-1] == pytest.approx(LAYOUT.n_triangles / 2, rel=0.1), report


# -------------------------------------------------------------------------------------------------
# Projection restrictions (2)–(7) and pressure (17).


def random_grasps(surface: trimesh.Trimesh, n: int, seed: int, cone_degrees: float = 20.0):
    """Area-weighted surface points, approach = inward normal tilted uniformly within a cone."""
    points, faces = trimesh.sample.sample_surface(surface, n, seed=seed)
    inward = -np.asarray(surface.face_normals)[faces]
    rng = np.random.default_rng(seed)
    cos_t = rng.uniform(math.cos(math.radians(cone_degrees)), 1.0, n)
    phi = rng.uniform(0.0, 2 * math.pi, n)
    helper = np.where(np.abs(inward[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    u = np.cross(inward, helper)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = np.cross(inward, u)
    sin_t = np.sqrt(1 - cos_t**2)[:, None]
    approach = cos_t[:, None] * inward + sin_t * (
        np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * v
    )
    return np.asarray(points), approach


def spoke_vertices(spoke: int) -> np.ndarray:
    """Vertex indices along a spoke, centre first (ring k ≥ 1 is 1 + s·n_rings + (k − 1))."""
    return np.concatenate([[0], 1 + spoke * LAYOUT.n_rings + np.arange(LAYOUT.n_rings)])


def check_restrictions(details, case: str) -> int:
    """Restrictions (2)–(7) on every spoke of one tracked pad; returns the contact vertex count."""
    pad = jax.device_get(details.pad)
    v, contact = np.asarray(pad.vertices, np.float64), np.asarray(pad.vertex_contact)
    eps = 1e-6
    np.testing.assert_allclose(pad.arc_length, LAYOUT.arc_length, atol=1e-8)
    np.testing.assert_array_equal(pad.in_vacuum, LAYOUT.in_vacuum)
    np.testing.assert_array_equal(pad.triangle_contact, contact[LAYOUT.triangles].all(axis=1))
    for s in range(LAYOUT.n_spokes):
        chain = spoke_vertices(s)
        on = contact[chain]
        # Contact is a prefix of each spoke: it ends for the rest of the spoke (module doc, 3).
        assert np.all(on[1:] <= on[:-1]), f"{case}: spoke {s} regains contact"
        k = int(on.sum())
        if k < 2:
            continue
        p = v[chain[:k]]
        radius = np.hypot(p[:, 0], p[:, 1])
        dr = np.diff(radius)
        links = np.linalg.norm(np.diff(p, axis=0), axis=1)
        where = f"{case}: spoke {s}"
        assert np.all(dr >= -eps), f"{where}: radial increment {dr.min()} < 0 (6)"
        assert np.all(dr <= GRIPPER.radial_step + eps), f"{where}: radial step {dr.max()} (6)"
        assert np.all(links <= GRIPPER.link_step + eps), f"{where}: link {links.max()} (7)"
        assert radius.max() <= GRIPPER.pad_radius + eps, f"{where}: r = {radius.max()} (3)"
        assert np.all(np.abs(p[:, 2] - p[0, 2]) <= GRIPPER.band_height + eps), f"{where}: (2)"
        # The pad does not stretch (4): the polyline is at most the rest arc length, and on
        # these smooth surfaces hardly shorter.
        travelled = np.concatenate([[0.0], np.cumsum(links)])
        rest = LAYOUT.arc_length[chain[:k]]
        assert np.all(travelled <= rest + eps), f"{where}: stretched (4)"
        assert np.all(travelled >= 0.98 * rest - eps), f"{where}: {travelled} vs {rest}"
    return int(contact.sum())


def test_projection_restrictions_on_curved_meshes(spheres):
    n_contact = 0
    for radius in (0.030, 0.020):
        mesh, cap = spheres[radius]
        centers, approaches = random_grasps(cap, 8, seed=int(radius * 1e3))
        for i, (center, approach) in enumerate(zip(centers, approaches, strict=True)):
            details = grasp_details(mesh, center, approach, GRIPPER, settings=SETTINGS)
            assert not details.result.overflow
            n_contact += check_restrictions(details, f"R {radius * 1e3:g} mm grasp {i}")
    assert n_contact > 16 * LAYOUT.n_vertices // 4  # the grasps do touch


@pytest.mark.parametrize("tilt", [0.0, 12.0])
def test_flat_face_arc_length_of_vacuum_ring(box, tilt):
    """On a plane the pad lies flat: the Reg.V boundary ring is exactly r_v from the centre (4)."""
    details = grasp_details(box, BOX_TOP, tilted(tilt, azimuth=0.7), GRIPPER, settings=SETTINGS)
    assert not details.result.overflow
    check_restrictions(details, f"flat, tilt {tilt}°")
    pad = jax.device_get(details.pad)
    assert pad.vertex_contact.all()
    ring_v = int(np.flatnonzero(np.isclose(LAYOUT.ring_arcs, GRIPPER.vacuum_radius))[0]) + 1
    index = 1 + np.arange(LAYOUT.n_spokes) * LAYOUT.n_rings + (ring_v - 1)
    arc = np.linalg.norm(pad.vertices[index] - pad.vertices[0], axis=1)
    np.testing.assert_allclose(arc, GRIPPER.vacuum_radius, atol=1e-6)
    # And every vertex is on the face's plane (tilted in GCS): z is linear in (x, y).
    xy1 = np.column_stack([pad.vertices[:, :2], np.ones(LAYOUT.n_vertices)])
    plane, *_ = np.linalg.lstsq(xy1, pad.vertices[:, 2], rcond=None)
    np.testing.assert_allclose(xy1 @ plane, pad.vertices[:, 2], atol=1e-6)
    assert math.degrees(math.atan(math.hypot(*plane[:2]))) == pytest.approx(tilt, abs=1e-3)


def test_pressure(box_results, pole_results):
    rows = list(box_results.values()) + list(pole_results.values())
    for r in rows:
        assert 0.0 <= r.pressure <= 1.0
        expected = min(r.vacuum_area / GRIPPER.vacuum_area, 1.0) ** 2  # (17)
        assert r.pressure == pytest.approx(expected, abs=1e-6)
    flat = box_results["tilt 0"]
    assert flat.vacuum_area == pytest.approx(polygon_area(GRIPPER.vacuum_radius), rel=1e-5)
    assert flat.pressure == pytest.approx(
        (flat.vacuum_area / (math.pi * GRIPPER.vacuum_radius**2)) ** 2, abs=1e-6
    )


# -------------------------------------------------------------------------------------------------
# API: batching, jit, shapes.


@pytest.fixture(scope="module")
def eight_grasps(spheres) -> tuple:
    mesh, cap = spheres[0.030]
    centers, approaches = random_grasps(cap, 8, seed=7)
    return mesh, centers, approaches


def test_batched_equals_loop(eight_grasps):
    mesh, centers, approaches = eight_grasps
    # Eight grasps in the shared batch shape (a batch of 8 would be one more compile).
    batched = run_batch(mesh, list(zip(centers, approaches, strict=True)))
    assert batched.q.shape == (8,)
    assert not batched.overflow.any()
    singles = [
        jax.device_get(grasp_quality(mesh, c, d, GRIPPER, settings=SETTINGS))
        for c, d in zip(centers, approaches, strict=True)
    ]
    loop = jax.tree.map(lambda *x: np.stack(x), *singles)
    np.testing.assert_allclose(batched.pressure, loop.pressure, atol=1e-5)
    np.testing.assert_array_equal(batched.n_contact, loop.n_contact)
    np.testing.assert_array_equal(batched.feasible, loop.feasible)
    np.testing.assert_allclose(batched.q, loop.q, atol=1e-5)


@pytest.mark.slow  # op-by-op evaluation of projection and QP takes ~30 s
def test_jit_equals_no_jit(eight_grasps):
    mesh, centers, approaches = eight_grasps
    jitted = jax.device_get(
        grasp_quality(mesh, centers[0], approaches[0], GRIPPER, settings=SETTINGS)
    )
    with jax.disable_jit():
        eager = jax.device_get(
            grasp_quality(mesh, centers[0], approaches[0], GRIPPER, settings=SETTINGS)
        )
    assert eager.feasible == jitted.feasible
    assert eager.n_contact == jitted.n_contact
    np.testing.assert_allclose(eager.pressure, jitted.pressure, atol=1e-5)
    np.testing.assert_allclose(eager.q, jitted.q, atol=1e-4)


@pytest.mark.slow  # ~12 s: arguments placed on a device compile a program of their own
def test_spread_parts_are_the_one_device_results(box):
    """`spread` over two devices (here the one device twice: the split, the placement and the
    gathering, in the shared 32-grasp program) gives the unsplit batch's results, bit for bit."""
    rng = np.random.default_rng(3)
    centers = BOX_TOP + np.column_stack(
        [rng.uniform(-0.04, 0.04, (2 * BATCH, 2)), np.zeros(2 * BATCH)]
    )
    approaches = np.stack([tilted(t, a) for t, a in rng.uniform((0, 0), (25, 6.3), (2 * BATCH, 2))])
    grasps = tuple(jnp.asarray(x, jnp.float32) for x in (centers, approaches, np.zeros(2 * BATCH)))
    settings = dataclasses.replace(SETTINGS.for_mesh(box), fallback_factor=1)

    def kernel(mesh, c, a, r, settings, fallback):
        return _batch_jit(mesh, c, a, r, GRIPPER, settings, fallback)

    device = jax.local_devices()[0]
    both = spread(kernel, [device, device])(box, *grasps, settings, False)
    halves = [
        kernel(box, *(x[i * BATCH : (i + 1) * BATCH] for x in grasps), settings, False)
        for i in (0, 1)
    ]
    for field in ("q", "feasible", "pressure", "n_contact", "wrench", "overflow"):
        expected = np.concatenate([np.asarray(getattr(h, field)) for h in halves])
        np.testing.assert_array_equal(np.asarray(getattr(both, field)), expected, err_msg=field)
    assert len(set(np.asarray(both.q).round(4))) > 10  # the grasps differ


def test_input_shapes(box):
    single = grasp_quality(box, BOX_TOP, tilted(10), GRIPPER, settings=SETTINGS)
    assert single.q.shape == single.feasible.shape == single.pressure.shape == ()
    assert single.n_contact.shape == single.overflow.shape == ()
    assert single.wrench.shape == (4,)

    rng = np.random.default_rng(0)
    centers = BOX_TOP + np.column_stack([rng.uniform(-0.02, 0.02, (BATCH, 2)), np.zeros(BATCH)])
    both = grasp_quality(box, centers, np.tile(DOWN, (BATCH, 1)), GRIPPER, settings=SETTINGS)
    broadcast = grasp_quality(box, centers, DOWN, GRIPPER, settings=SETTINGS)
    for field in ("q", "feasible", "pressure", "contact_area", "n_contact", "overflow"):
        assert getattr(both, field).shape == (BATCH,), field
        np.testing.assert_array_equal(
            getattr(broadcast, field), getattr(both, field), err_msg=field
        )
    assert both.wrench.shape == (BATCH, 4)
    one_center = grasp_quality(
        box, BOX_TOP, np.array([tilted(t) for t in np.linspace(0, 30, BATCH)]), GRIPPER
    )
    assert one_center.q.shape == (BATCH,)
    rolls = grasp_quality(box, BOX_TOP, tilted(10), GRIPPER, roll=np.zeros(BATCH))
    assert rolls.q.shape == (BATCH,)

    bad = [
        (np.zeros(2), DOWN),
        (BOX_TOP, np.zeros(4)),
        (np.zeros((BATCH, 4)), DOWN),
        (np.zeros((2, BATCH, 3)), DOWN),
        (BOX_TOP, np.zeros((3, 1))),
        (np.zeros((4, 3)), np.zeros((5, 3))),  # batch sizes that do not broadcast
    ]
    for center, approach in bad:
        with pytest.raises(ValueError):
            grasp_quality(box, center, approach, GRIPPER, settings=SETTINGS)


# -------------------------------------------------------------------------------------------------
# Gradients.


# Without the overflow fallback, which a traced call otherwise compiles into the program (twice
# the compile); these grasps fit the default lists, as `value_and_grads` checks.
GRAD_SETTINGS = Settings(fallback_factor=1)


@jax.jit
def _value_and_grads(mesh, center, approach):
    def quality(c, d):
        result = grasp_quality(mesh, c, d, GRIPPER, settings=GRAD_SETTINGS)
        return result.q, result.overflow

    return jax.value_and_grad(quality, argnums=(0, 1), has_aux=True)(center, approach)


def value_and_grads(mesh, center, approach):
    """q and ∂q/∂(center, approach) of one grasp (one compile per mesh bucket and dtype)."""
    (q, overflow), grads = _value_and_grads(mesh, center, approach)
    assert not overflow, "a gradient test's grasp overflowed the lists"
    return q, grads


@pytest.mark.slow  # ~15 s of its own compiles; keeps the default suite under 5 minutes
def test_gradients_are_finite(box, spheres):
    mesh_30, _ = spheres[0.030]
    off_pole = np.array([0.005, 0.0, math.sqrt(0.030**2 - 0.005**2)])
    cases = {
        "no contact": (box, np.array([0.3, 0.3, 0.0]), DOWN),
        "flat face": (box, BOX_TOP, DOWN),
        "flat face, tilted 5°": (box, BOX_TOP, tilted(5, 0.3)),
        "near an edge": (box, BOX_TOP + [BOX_HALF - 0.01, 0, 0], tilted(3, 0.3)),
        "sphere": (mesh_30, off_pole, DOWN),
        "infeasible tilt": (box, BOX_TOP, tilted(25, 0.3)),
    }
    for name, (mesh, center, approach) in cases.items():
        q, (g_center, g_approach) = value_and_grads(
            mesh, jnp.asarray(center, jnp.float32), jnp.asarray(approach, jnp.float32)
        )
        assert np.isfinite(q), name
        assert np.all(np.isfinite(g_center)), f"{name}: ∂q/∂center = {g_center}"
        assert np.all(np.isfinite(g_approach)), f"{name}: ∂q/∂approach = {g_approach}"
        if name in ("flat face, tilted 5°", "infeasible tilt"):
            assert np.linalg.norm(g_approach) > 0.1, f"{name}: {g_approach}"  # q depends on tilt


def as_float64(mesh):
    return jax.tree.map(lambda x: x.astype(jnp.float64) if x.dtype == jnp.float32 else x, mesh)


def central_differences(mesh, center, approach, wrt: str, step: float) -> np.ndarray:
    """Central differences of q, evaluated by `value_and_grads`' own program (no second compile)."""
    out = []
    for e in np.eye(3):
        qs = []
        for sign in (1.0, -1.0):
            c, d = (
                (center + sign * step * e, approach)
                if wrt == "center"
                else (center, approach + sign * step * e)
            )
            qs.append(float(value_and_grads(mesh, jnp.asarray(c), jnp.asarray(d))[0]))
        out.append((qs[0] - qs[1]) / (2 * step))
    return np.array(out)


@pytest.mark.parametrize("tilt", [10.0, 20.0])  # inside and outside the friction cone
def test_gradient_matches_finite_differences_on_a_plane(box, x64, tilt):
    """∂q/∂approach on a tilted plane: a plane has no facets, so q is smooth in the tilt."""
    mesh = as_float64(box)
    center, approach = BOX_TOP.astype(np.float64), tilted(tilt, azimuth=0.4)
    _, (_, grad) = value_and_grads(mesh, jnp.asarray(center), jnp.asarray(approach))
    assert grad.dtype == jnp.float64
    fd = central_differences(mesh, center, approach, "approach", 1e-4)
    assert np.linalg.norm(fd) > 0.1
    error = np.linalg.norm(np.asarray(grad) - fd) / np.linalg.norm(fd)
    assert error <= 0.02, f"grad {np.asarray(grad)} vs finite differences {fd}"


def test_gradient_matches_finite_differences_on_a_sphere(spheres, x64):
    """∂q/∂center on a sphere, 5 mm off the pole.

    A faceted sphere makes q kinked at the scale of its facets and of the 1 mm profile spacing
    (contact vertices jump between facets), so the derivative is only the slope of q over a few
    facets: the finite-difference step is 1 mm and the tolerance 10%.
    """
    mesh_30, _ = spheres[0.030]
    mesh = as_float64(mesh_30)
    center = np.array([0.005, 0.0, math.sqrt(0.030**2 - 0.005**2)])
    _, (grad, _) = value_and_grads(mesh, jnp.asarray(center), jnp.asarray(DOWN))
    fd = central_differences(mesh, center, DOWN, "center", 1e-3)
    assert np.linalg.norm(fd) > 1.0
    error = np.linalg.norm(np.asarray(grad) - fd) / np.linalg.norm(fd)
    assert error <= 0.10, f"grad {np.asarray(grad)} vs finite differences {fd}"


@pytest.mark.parametrize(
    ("center", "approach", "message"),
    [
        ([0.0, 0.0, 0.1], [0.0, 0.0, 0.0], "non-zero"),
        ([0.0, float("nan"), 0.1], [0.0, 0.0, -1.0], "finite"),
        ([0.0, 0.0, 0.1], [0.0, float("inf"), -1.0], "finite"),
    ],
)
def test_bad_pose_values_raise(center, approach, message):
    mesh = default_objects()["cube"]
    with pytest.raises(ValueError, match=message):
        grasp_quality(mesh, jnp.asarray(center), jnp.asarray(approach))

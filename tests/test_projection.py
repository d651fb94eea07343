"""Deformation tracking: the face-list surface profiles against brute-force ray casting, the
overflow fallback, and batched against single projections.

Every mesh here is in the 4096-face bucket (the YCB fixture and the embedded cube and torus), and
every batch has 16 grasps, so the module compiles each kernel once.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from vacgrasp_jax.geometry import NO_HIT, frame_from_approach, vertical_ray_heights
from vacgrasp_jax.sim import projection
from vacgrasp_jax.sim.budget import first_pass_overflow
from vacgrasp_jax.sim.pad import pad_layout, profile_radii
from vacgrasp_jax.sim.projection import (
    follow_faces,
    project_pad,
    project_pads,
    surface_profiles,
)
from vacgrasp_jax.sim.quality import _batch_jit, grasp_quality
from vacgrasp_jax.types import Gripper, Settings
from vacgrasp_jax.world.meshes import load_folder, mesh_from_arrays, to_trimesh
from vacgrasp_jax.world.objects import default_objects

GRIPPER = Gripper()
SETTINGS = Settings()
N_GRASPS = 16
# Limits far too small for any grasp here: every one overflows and is recomputed.
TINY = Settings(max_clusters=4, max_crossings=32, max_samples=32, fallback_factor=256)
# A quarter of the default limits: some grasps overflow, and the fallback is the default program.
QUARTER = Settings(max_clusters=96, max_crossings=1024, max_samples=512, fallback_factor=4)


def grasps(mesh, seed: int, n: int = N_GRASPS, cone: float = math.radians(30.0)):
    """`n` surface points and approaches within `cone` of the inward normal."""
    surface = to_trimesh(mesh)
    points, faces = trimesh.sample.sample_surface(surface, n, seed=seed)
    rng = np.random.default_rng(seed)
    inward = -np.asarray(surface.face_normals)[faces]
    tilt = rng.normal(size=inward.shape) * math.tan(cone) / 2
    approach = inward + tilt - np.sum(tilt * inward, axis=1, keepdims=True) * inward
    return jnp.asarray(points, jnp.float32), jnp.asarray(approach, jnp.float32)


@pytest.fixture(scope="module")
def meshes(request):
    objects = default_objects()
    found = {name: objects[name] for name in ("cube", "torus")}
    try:
        folder = request.getfixturevalue("ycb_fixture_dir")
    except pytest.skip.Exception:
        return found  # the embedded objects alone
    return found | dict(sorted(load_folder(folder, budget=False).items())[:4])


@jax.jit
def _brute_force(mesh, center, approach):
    """First hits of every profile ray against every face of the mesh (no culling)."""
    layout = pad_layout(GRIPPER)
    frame = frame_from_approach(approach)
    triangles = (mesh.triangles - center) @ frame.T
    directions = np.stack([np.cos(layout.spoke_angles), np.sin(layout.spoke_angles)], 1)
    points = layout.profile_radii[None, :, None] * directions[:, None, :]
    h = GRIPPER.band_height
    # Faces turned towards the rays only, as in `projection` (meshes are wound outwards).
    xy = triangles[:, :, :2]
    centroid = jnp.mean(xy, axis=1)
    radius2 = jnp.max(jnp.sum((xy - centroid[:, None]) ** 2, axis=-1), axis=1)
    e1, e2 = xy[:, 1] - xy[:, 0], xy[:, 2] - xy[:, 0]
    facing = (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]) < -1e-3 * radius2
    height, hit = vertical_ray_heights(
        jnp.asarray(points.reshape(-1, 2), jnp.float32), triangles, mesh.valid & facing, -h, h
    )
    return height.reshape(points.shape[:2]), hit.reshape(points.shape[:2])


@jax.jit
def _profiles(mesh, centers, approaches):
    frames = jax.vmap(frame_from_approach)(approaches)
    return surface_profiles(mesh, centers, frames, GRIPPER, SETTINGS)


def test_profiles_match_brute_force_ray_casting(meshes):
    """Same hits and heights as casting every ray against every face, on real and embedded meshes."""
    for seed, (name, mesh) in enumerate(meshes.items()):
        centers, approaches = grasps(mesh, seed)
        profiles = _profiles(mesh, centers, approaches)
        heights, hits = profiles.heights, profiles.hits
        assert not np.any(profiles.overflow), name
        assert np.all(np.where(hits, profiles.slope_min <= profiles.slope_max, True)), name
        for i in range(N_GRASPS):
            expected, expected_hit = _brute_force(mesh, centers[i], approaches[i])
            np.testing.assert_array_equal(hits[i], expected_hit, err_msg=f"{name} grasp {i}")
            np.testing.assert_allclose(
                np.where(hits[i], heights[i], 0.0),
                np.where(expected_hit, expected, 0.0),
                atol=1e-6,
                err_msg=f"{name} grasp {i}",
            )


@jax.jit
def _dense_spokes(mesh, center, approach, radii):
    """First hits along the spokes of `_SPOKES` at `radii`, every face tested (no culling)."""
    frame = frame_from_approach(approach)
    triangles = (mesh.triangles - center) @ frame.T
    angles = 2 * math.pi * np.asarray(_SPOKES) / pad_layout(GRIPPER).n_spokes
    directions = np.stack([np.cos(angles), np.sin(angles)], 1)
    points = radii[None, :, None] * directions[:, None, :]
    xy = triangles[:, :, :2]
    centroid = jnp.mean(xy, axis=1)
    radius2 = jnp.max(jnp.sum((xy - centroid[:, None]) ** 2, axis=-1), axis=1)
    e1, e2 = xy[:, 1] - xy[:, 0], xy[:, 2] - xy[:, 0]
    facing = (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]) < -1e-3 * radius2
    h = GRIPPER.band_height
    height, hit = vertical_ray_heights(points.reshape(-1, 2), triangles, mesh.valid & facing, -h, h)
    return height.reshape(points.shape[:2]), hit.reshape(points.shape[:2])


_SPOKES = (0, 8, 17, 30)


# One program (eagerly, each of the walk's operations would compile on its own).
_follow = jax.jit(follow_faces, static_argnames=("jump", "hops"))


def _walks_against_dense_rays(mesh, centers, approaches, start):
    """`follow_faces` from radius `start` on the spokes of `_SPOKES` against rays every 20 µm
    along them: the same end and the same arc length (the polyline of the dense rays). Returns
    how many spokes were compared and how many of those end before the pad's rim."""
    profiles = _profiles(mesh, centers, approaches)
    end = GRIPPER.pad_radius
    dense = np.arange(start, end, 20e-6, dtype=np.float32)
    n_spokes = pad_layout(GRIPPER).n_spokes
    height = np.zeros((len(centers), n_spokes), np.float32)
    going = np.zeros((len(centers), n_spokes), bool)
    expected = {}
    for i in range(len(centers)):
        z, hit = (np.asarray(x) for x in _dense_spokes(mesh, centers[i], approaches[i], dense))
        for j, spoke in enumerate(_SPOKES):
            if not hit[j, 0]:
                continue
            continuous = hit[j] & (np.abs(z[j] - z[j, 0]) <= GRIPPER.band_height)
            continuous[1:] &= np.abs(np.diff(z[j])) <= GRIPPER.link_step
            n = int(np.cumprod(continuous).sum())
            arc = np.sum(np.hypot(np.diff(dense[:n]), np.diff(z[j, :n])))
            # The rays stop up to a step before the surface does: up to a step of the last face.
            slope = abs(z[j, n - 1] - z[j, n - 2]) / 20e-6
            height[i, spoke], going[i, spoke] = z[j, 0], True
            expected[i, spoke] = (dense[n - 1], arc, 25e-6 * math.hypot(1, slope), n < len(dense))
    r = jnp.full(height.shape, start)
    band = (jnp.full(height.shape, -GRIPPER.band_height), jnp.full(height.shape, 0.03))
    r_end, _, walked, dropped = _follow(
        profiles.faces,
        r,
        jnp.asarray(height),
        jnp.full(height.shape, end),
        band,
        jump=GRIPPER.link_step,
        going=jnp.asarray(going),
        hops=400,
    )
    assert not np.any(dropped)
    ended = 0
    for (i, spoke), (r_dense, arc, last_step, stops) in expected.items():
        ended += stops
        assert -1e-6 <= float(r_end[i, spoke]) - r_dense <= 25e-6, (i, spoke)
        assert -1e-5 <= float(walked[i, spoke]) - arc <= 0.002 * arc + last_step, (i, spoke)
    return len(expected), ended


def test_following_faces_walks_the_surface_rays_would_sample(meshes):
    """From a profile sample to the end of the surface (a miss, a jump of more than Δd, the band),
    on the embedded torus's curved sides, as the dense rays see it."""
    mesh = meshes["torus"]
    centers, approaches = grasps(mesh, seed=3, n=4, cone=math.radians(20.0))
    compared, ended = _walks_against_dense_rays(mesh, centers, approaches, start=0.010)
    assert compared >= 8
    assert ended >= 2  # some walks end on the surface, not at the pad's rim


def test_following_faces_takes_a_face_that_enters_in_front_of_the_one_followed():
    """A floor with a flap 0.5 mm above it over 5 mm <= x <= 8 mm (a fold or sliver of a scan):
    the flap enters the spoke in front of the floor's face, midway along it, and hides it. The
    walk steps onto the flap where it enters and back onto the floor where it ends, as the dense
    rays do (following the floor's face to its end would walk 1 mm less)."""
    w = 0.05
    floor = [(-w, -w, 0.0), (w, -w, 0.0), (w, w, 0.0), (-w, w, 0.0)]
    flap = [(0.005, -w, 5e-4), (0.008, -w, 5e-4), (0.008, w, 5e-4), (0.005, w, 5e-4)]
    quads = np.array([(0, 1, 2), (0, 2, 3)])  # counter-clockwise seen from +z: faces up
    with pytest.warns(UserWarning, match="watertight"):
        mesh = mesh_from_arrays(np.array(floor + flap), np.concatenate([quads, quads + 4]))
    # Top-down grasps, the spokes at 0° and 64° crossing the flap (those at 136° and 240° not).
    centers = jnp.asarray([(0.0, y, 0.0) for y in (-0.01, 0.0, 0.01)], jnp.float32)
    approaches = jnp.tile(jnp.asarray([0.0, 0.0, -1.0]), (3, 1))
    compared, ended = _walks_against_dense_rays(mesh, centers, approaches, start=0.002)
    assert compared == 12 and ended == 0


def test_a_batch_list_keeps_its_entries_in_order_across_scan_rows():
    """One list for a batch, grasp after grasp: `_compact` keeps the True entries' indices in
    order and `_expand` lays items out slot after slot, cut at the size, with running counts,
    against numpy, over lists several scan rows long (each row offset by the rows before)."""
    rng = np.random.default_rng(0)
    n = 3 * projection._ROW + 100
    mask = rng.random(n) < 0.3
    compact = jax.jit(projection._compact, static_argnums=1)
    for size in (2048, 200):
        idx, valid, count = (np.asarray(x) for x in compact(mask, size))
        expected = np.flatnonzero(mask)[:size]
        np.testing.assert_array_equal(count, np.cumsum(mask))
        assert valid.sum() == len(expected)
        np.testing.assert_array_equal(idx[valid], expected)
    counts = rng.integers(0, 4, n) * (rng.random(n) < 0.5)
    payload = rng.integers(0, 32, n)
    expand = jax.jit(projection._expand, static_argnums=(1, 3))
    for size in (int(counts.sum()) + 10, 1500):
        item, carried, rank, valid, ends = (np.asarray(x) for x in expand(counts, size, payload, 5))
        expected = np.repeat(np.arange(n), counts)[:size]
        np.testing.assert_array_equal(ends, np.cumsum(counts))
        assert valid.sum() == len(expected)
        np.testing.assert_array_equal(item[valid], expected)
        np.testing.assert_array_equal(carried[valid], payload[expected])
        np.testing.assert_array_equal(
            rank[valid], np.arange(len(expected)) - (ends - counts)[expected]
        )


def test_following_faces_goes_over_every_filled_block(meshes):
    """The walks go over their list block by block, as far as it is filled: with two blocks of
    entries that cover nothing in front of the faces, the same radii, heights and arcs."""
    mesh = meshes["torus"]
    centers, approaches = grasps(mesh, seed=3, n=4, cone=math.radians(20.0))
    profiles = _profiles(mesh, centers, approaches)
    k = 10  # from the profile sample at 10 mm
    start = jnp.full(profiles.heights.shape[:2], float(profile_radii(GRIPPER)[k]))
    height, going = profiles.heights[..., k], profiles.hits[..., k]
    limit = jnp.full(start.shape, GRIPPER.pad_radius)
    band = (jnp.full(start.shape, -GRIPPER.band_height), jnp.full(start.shape, 0.03))
    listed, dropped = jax.jit(projection._faces_ahead)(profiles.faces, [(start, limit, going)])
    assert not np.any(dropped) and int(listed.count) > 0
    pad = 2 * projection._BLOCK
    padded = projection._Listed(
        *(
            jnp.concatenate([jnp.full(pad, fill, x.dtype), x])
            for x, fill in zip(
                (listed.entry, listed.exit, listed.z0, listed.slope, listed.cell),
                (NO_HIT, 0.0, 0.0, 0.0, 0),
            )
        ),
        count=listed.count + pad,
    )
    walk = jax.jit(projection._walk_faces, static_argnames=("jump", "hops"))
    walks = [
        walk(x, start, height, limit, band, jump=GRIPPER.link_step, going=going, hops=16)
        for x in (listed, padded)
    ]
    assert np.sum(np.asarray(walks[0][2]) > 1e-3) >= 8  # spokes walked a millimetre or more
    for x, y in zip(*walks):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_a_grasp_overflows_where_its_part_of_the_batch_list_ends_beyond_it(meshes):
    """The batch's lists fill grasp after grasp: the kernel flags exactly the grasps that
    `budget.first_pass_overflow` finds from their demands, and a grasp that needs more than its
    share fits where the grasps before it needed less."""
    mesh = meshes["torus"]
    centers, approaches = grasps(mesh, 5)
    demand = np.asarray(_profiles(mesh, centers, approaches).demand)  # nothing overflows there
    limits = tuple(int(x) for x in 0.8 * demand.mean(axis=0))
    small = Settings(max_clusters=limits[0], max_crossings=limits[1], max_samples=limits[2])
    frames = jax.vmap(frame_from_approach)(approaches)
    profiles = jax.jit(surface_profiles, static_argnames=("gripper", "settings"))(
        mesh, centers, frames, GRIPPER, small
    )
    expected = first_pass_overflow(demand, limits, batch_size=N_GRASPS)
    assert 0 < np.sum(expected) < N_GRASPS // 2, demand
    assert np.any(demand[~expected] > np.array(limits)), demand
    np.testing.assert_array_equal(np.asarray(profiles.overflow), expected)
    np.testing.assert_array_equal(np.asarray(profiles.demand)[~expected], demand[~expected])


@pytest.mark.slow  # two more compiles; the host-side fallback is tested below by default
def test_overflowing_grasps_are_recomputed_in_the_program(meshes):
    """With limits nothing fits in, the in-program fallback gives the default limits' pads."""
    mesh = meshes["torus"]
    centers, approaches = grasps(mesh, 7)
    rolls = jnp.zeros(N_GRASPS)
    default = jax.jit(project_pads, static_argnames=("gripper", "settings"))
    expected = default(mesh, centers, approaches, rolls, GRIPPER, SETTINGS)
    recovered = default(mesh, centers, approaches, rolls, GRIPPER, TINY)
    assert not np.any(expected.overflow) and not np.any(recovered.overflow)
    np.testing.assert_array_equal(recovered.vertex_contact, expected.vertex_contact)
    np.testing.assert_allclose(recovered.vertices, expected.vertices, atol=1e-7)
    # Without room to fall back, the overflow is reported.
    stuck = Settings(max_clusters=4, max_crossings=32, max_samples=32, fallback_factor=1)
    assert np.all(default(mesh, centers, approaches, rolls, GRIPPER, stuck).overflow)


@pytest.mark.slow  # `test_quality` checks batched against single grasps end to end
def test_batched_projection_equals_single(meshes):
    mesh = meshes["cube"]
    centers, approaches = grasps(mesh, 3)
    rolls = jnp.linspace(0.0, 1.0, N_GRASPS)
    batched = project_pads(mesh, centers, approaches, rolls, GRIPPER, SETTINGS)
    single = jax.jit(project_pad, static_argnames=("gripper", "settings"))
    for i in range(0, N_GRASPS, 5):
        one = single(mesh, centers[i], approaches[i], GRIPPER, SETTINGS, rolls[i])
        np.testing.assert_array_equal(one.vertex_contact, batched.vertex_contact[i])
        # Float32 round-off only: the walks sum arc lengths hop by hop, fused differently in the
        # two programs (one vertex of 1,758 was 1.06e-7 m apart).
        np.testing.assert_allclose(one.vertices, batched.vertices[i], atol=5e-7)


def test_quality_is_unchanged_by_the_fallback(meshes):
    """`grasp_quality` redoes overflowing grasps at `Settings.fallback()`: same q, no overflow."""
    mesh = meshes["torus"]
    # One batch (32) for the first pass and for the redone grasps: they share programs.
    centers, approaches = grasps(mesh, 11, n=SETTINGS.batch_size)
    assert QUARTER.fallback() == dataclasses.replace(SETTINGS.for_mesh(mesh), fallback_factor=1)
    rolls = jnp.zeros(SETTINGS.batch_size)
    first_pass = _batch_jit(mesh, centers, approaches, rolls, GRIPPER, QUARTER.fallback(), False)
    assert not np.any(first_pass.overflow)
    small = dataclasses.replace(QUARTER, fallback_factor=1)  # what `grasp_quality` runs first
    assert np.any(_batch_jit(mesh, centers, approaches, rolls, GRIPPER, small, False).overflow)
    # The reference: the full-size lists in one pass (nothing overflowed there).
    recovered = grasp_quality(mesh, centers, approaches, settings=QUARTER)
    assert not np.any(recovered.overflow)
    np.testing.assert_allclose(recovered.q, first_pass.q, atol=1e-6)
    np.testing.assert_array_equal(recovered.n_contact, first_pass.n_contact)


def test_fallback_settings():
    bigger = Settings(
        max_clusters=8, max_crossings=16, max_samples=32, fallback_factor=3
    ).fallback()
    assert (bigger.max_clusters, bigger.max_crossings, bigger.max_samples) == (24, 48, 96)
    assert bigger.fallback_factor == 1 and bigger.fallback() == bigger


@pytest.mark.parametrize(
    "field, value",
    [("max_clusters", 0), ("max_samples", -1), ("fallback_factor", 0), ("qp_iterations", 1.5)],
)
def test_invalid_settings_raise(field, value):
    with pytest.raises(ValueError, match=field):
        Settings(**{field: value})

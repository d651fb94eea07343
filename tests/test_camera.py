"""The virtual depth camera: intrinsics checks, poses, exact depth against analytic and float64
ray casts, occlusion, windows, the tile budget, noise and back-projection."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from vacgrasp_jax.world.camera import (
    Camera,
    RenderSettings,
    add_depth_noise,
    depth_to_points,
    look_at,
    observe,
    render_depth,
    scene_triangles,
)
from vacgrasp_jax.world.meshes import mesh_from_arrays
from vacgrasp_jax.world.objects import make_object

CAMERA = Camera()
N_FACES = 4096  # every test scene is padded to this, so the renders share one compile


def _box(lo, hi):
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    tm = trimesh.creation.box(extents=hi - lo)
    return mesh_from_arrays(tm.vertices + (lo + hi) / 2, tm.faces)


def _scene(meshes, poses=None):
    """Meshes as one triangle soup padded to N_FACES faces."""
    if poses is None:
        poses = np.broadcast_to(np.eye(4), (len(meshes), 4, 4))
    triangles, valid = scene_triangles(meshes, jnp.asarray(poses))
    pad = N_FACES - triangles.shape[0]
    return jnp.pad(triangles, ((0, pad), (0, 0), (0, 0))), jnp.pad(valid, (0, pad))


def _rays(pose, camera=CAMERA):
    """(h, w, 3) WCS ray directions with CCS z = 1, so the ray parameter is the depth."""
    v, u = np.mgrid[0 : camera.height, 0 : camera.width].astype(np.float64)
    local = np.stack(
        [(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones_like(u)], -1
    )
    return local @ np.asarray(pose, np.float64)[:3, :3].T


def _slab(origin, directions, lo, hi, box_pose=np.eye(4)):
    """Entry and exit ray parameters of an oriented box (float64); NaN where the ray misses."""
    rotation, translation = box_pose[:3, :3], box_pose[:3, 3]
    o = (origin - translation) @ rotation
    d = directions @ rotation
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - o) / d, (hi - o) / d
    enter = np.nanmax(np.minimum(t1, t2), axis=-1)
    leave = np.nanmin(np.maximum(t1, t2), axis=-1)
    miss = enter > leave
    return np.where(miss, np.nan, enter), np.where(miss, np.nan, leave)


def _depth_reference(triangles, valid, pose, pixels, camera=CAMERA):
    """float64 brute-force Möller–Trumbore depth at (m, 2) (row, col) pixels; 0 for no hit."""
    tri = np.asarray(triangles, np.float64)[np.asarray(valid)]
    pose = np.asarray(pose, np.float64)
    p = (tri - pose[:3, 3]) @ pose[:3, :3]
    a, e1, e2 = p[:, 0], p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    out = np.zeros(len(pixels))
    for i, (row, col) in enumerate(pixels):
        d = np.array([(col - camera.cx) / camera.fx, (row - camera.cy) / camera.fy, 1.0])
        h = np.cross(d, e2)
        det = np.sum(e1 * h, axis=1)
        inv = 1.0 / np.where(det != 0, det, 1.0)
        s = -a
        bu = np.sum(s * h, axis=1) * inv
        q = np.cross(s, e1)
        bv = (q @ d) * inv
        t = np.sum(e2 * q, axis=1) * inv
        hit = (det != 0) & (bu >= 0) & (bv >= 0) & (bu + bv <= 1)
        hit &= (t >= camera.near) & (t <= camera.far)
        out[i] = t[hit].min() if hit.any() else 0.0
    return out


@pytest.mark.parametrize(
    "field, value",
    [
        ("width", 0),
        ("height", 2.5),
        ("fx", -1.0),
        ("fy", 0.0),
        ("near", 0.0),
        ("far", 0.05),
        ("noise", -1e-3),
        ("cx", float("nan")),
    ],
)
def test_camera_rejects_bad_parameters(field, value):
    with pytest.raises(ValueError, match=f"Camera: invalid {field}"):
        Camera(**{field: value})


@pytest.mark.parametrize("field, value", [("block_size", 0), ("max_blocks", 1.5)])
def test_render_settings_reject_bad_parameters(field, value):
    with pytest.raises(ValueError, match=f"RenderSettings: invalid {field}"):
        RenderSettings(**{field: value})


def test_look_at_axes():
    eye, target = np.array([0.3, -0.4, 0.5]), np.array([0.05, 0.02, 0.1])
    pose = np.asarray(look_at(eye, target), np.float64)
    rotation = pose[:3, :3]
    np.testing.assert_allclose(rotation.T @ rotation, np.eye(3), atol=1e-6)
    assert np.linalg.det(rotation) == pytest.approx(1.0, abs=1e-6)
    np.testing.assert_allclose(pose[:3, 3], eye, atol=1e-7)
    np.testing.assert_allclose(pose[3], [0, 0, 0, 1])
    forward = (target - eye) / np.linalg.norm(target - eye)
    np.testing.assert_allclose(rotation[:, 2], forward, atol=1e-6)  # +z looks at the target
    assert abs(rotation[:, 0] @ [0, 0, 1]) < 1e-6  # image rows stay level
    # A point above the target appears above the image centre (+y is down in the image).
    above = (np.array([0.05, 0.02, 0.2]) - eye) @ rotation
    assert above[1] < 0


def test_look_at_straight_down_uses_world_y_as_up():
    pose = np.asarray(look_at([0.1, 0.2, 1.0], [0.1, 0.2, 0.0]))
    np.testing.assert_allclose(pose[:3, :3], np.diag([1.0, -1.0, -1.0]), atol=1e-6)


def test_box_depth_is_exact():
    """A tilted box seen obliquely: every pixel against the analytic slab intersection."""
    lo, hi = np.array([-0.06, -0.04, -0.01]), np.array([0.06, 0.04, 0.01])
    angle = np.radians(25.0)
    box_pose = np.eye(4)
    box_pose[:3, :3] = [
        [1, 0, 0],
        [0, np.cos(angle), -np.sin(angle)],
        [0, np.sin(angle), np.cos(angle)],
    ]
    box_pose[:3, 3] = [0.01, 0.02, 0.05]
    triangles, valid = _scene([_box(lo, hi)], box_pose[None])
    pose = look_at([0.12, -0.25, 0.4], [0.0, 0.0, 0.03])
    depth, overflow = render_depth(triangles, valid, pose)
    depth = np.asarray(depth)
    assert not overflow

    eye, rays = np.asarray(pose, np.float64)[:3, 3], _rays(pose)
    enter, _ = _slab(eye, rays, lo, hi, box_pose)
    # Pixels whose ray passes within 1e-5 m of an edge may go either way.
    grown, _ = _slab(eye, rays, lo - 1e-5, hi + 1e-5, box_pose)
    shrunk, _ = _slab(eye, rays, lo + 1e-5, hi - 1e-5, box_pose)
    sure_hit, sure_miss = ~np.isnan(shrunk), np.isnan(grown)
    assert sure_hit.sum() > 15_000
    # Within float32 rounding, but for pixels next to a crease, where a steep face's 1e-5
    # barycentric edge slack reaches over the crease (~2e-6 m here).
    error = np.abs(depth[sure_hit] - enter[sure_hit])
    assert np.percentile(error, 99) < 1e-6 and error.max() < 5e-6
    assert np.all(depth[sure_miss] == 0.0)
    assert np.all(sure_hit | sure_miss | (depth == 0) | (np.abs(depth - grown) < 1e-3))


def test_faces_behind_the_camera_and_crossing_the_near_plane():
    """Inside a closed room every wall triangle crosses the near plane or lies behind the camera,
    and a tilted plate in front of the lens crosses it: the depth is the first surface along each
    ray (plate front or the room's wall), and 0 where that surface is nearer than `near`: the
    plate's part in front of the near plane hides the wall behind it, as on a real sensor."""
    lo, hi = np.array([-1.0, -1.2, -0.4]), np.array([1.1, 0.9, 1.3])
    eye = np.array([0.2, 0.1, 0.3])
    pose = look_at(eye, [1.0, 0.6, 0.0])
    rotation = np.asarray(pose, np.float64)[:3, :3]
    # Tilted 60° about an axis 30° off the image rows, so that the plate's crossing of the near
    # plane runs obliquely through its pixel boxes.
    c, s = np.cos(np.radians(60)), np.sin(np.radians(60))
    c2, s2 = np.cos(np.radians(30)), np.sin(np.radians(30))
    plate_pose = np.eye(4)
    plate_pose[:3, :3] = (
        rotation
        @ np.array([[c2, -s2, 0], [s2, c2, 0], [0, 0, 1]])
        @ [[1, 0, 0], [0, c, -s], [0, s, c]]
    )
    plate_pose[:3, 3] = eye + CAMERA.near * rotation[:, 2]  # depths 0.1 ± 0.043 m
    plate_lo, plate_hi = np.array([-0.05, -0.05, -0.002]), np.array([0.05, 0.05, 0.002])
    triangles, valid = _scene(
        [_box(lo, hi), _box(plate_lo, plate_hi)], np.stack([np.eye(4), plate_pose])
    )
    depth, overflow = render_depth(triangles, valid, pose)
    depth = np.asarray(depth)
    assert not overflow

    rays = _rays(pose)
    _, wall = _slab(eye, rays, lo, hi)
    front, back = _slab(eye, rays, plate_lo, plate_hi, plate_pose)
    expected = np.where(np.isnan(front), wall, np.where(front >= CAMERA.near, front, 0.0))
    # Rays grazing the plate's rim or its crossing of the near plane may go either way.
    grown = _slab(eye, rays, plate_lo - 1e-5, plate_hi + 1e-5, plate_pose)
    shrunk = _slab(eye, rays, plate_lo + 1e-5, plate_hi - 1e-5, plate_pose)
    clear = np.isnan(grown[0]) | ~np.isnan(shrunk[0])
    for t in (front, back):
        clear &= np.isnan(t) | (np.abs(t - CAMERA.near) > 1e-5)
    assert clear.mean() > 0.99
    np.testing.assert_allclose(depth[clear], expected[clear], rtol=2e-5, atol=0)
    on_plate = np.abs(expected - wall) > 0.1
    assert 20_000 < np.sum(on_plate & clear) < 0.9 * depth.size  # the plate is seen, and clipped
    too_near = clear & ~np.isnan(front) & (front < CAMERA.near)
    assert too_near.sum() > 20_000 and np.all(depth[too_near] == 0.0)  # no wall seen through it


def test_self_occluding_object_matches_float64_ray_cast():
    tm = make_object("torus")
    torus = mesh_from_arrays(tm.vertices, tm.faces)
    triangles, valid = _scene([torus])
    pose = look_at([0.05, -0.2, 0.25], [0.0, 0.0, 0.0])
    depth, overflow = render_depth(triangles, valid, pose)
    depth = np.asarray(depth)
    assert not overflow
    rng = np.random.default_rng(0)
    seen = np.argwhere(depth > 0)
    assert len(seen) > 20_000
    # Random pixels everywhere, on the object, and on its silhouette (seen next to unseen).
    edge = (depth > 0) & (np.roll(depth, 1, axis=1) == 0)
    pixels = np.concatenate(
        [
            rng.integers(0, [CAMERA.height, CAMERA.width], size=(100, 2)),
            seen[rng.choice(len(seen), 200, replace=False)],
            np.argwhere(edge)[:50],
        ]
    )
    expected = _depth_reference(triangles, valid, pose, pixels)
    got = depth[pixels[:, 0], pixels[:, 1]]
    both = (expected > 0) & (got > 0)
    assert np.mean((expected > 0) == (got > 0)) >= 0.99  # edge pixels may flip
    np.testing.assert_allclose(got[both], expected[both], rtol=0, atol=1e-5)
    assert np.median(np.abs(got[both] - expected[both])) < 1e-6


def test_hidden_object_is_not_rendered_and_order_does_not_matter():
    plate = _box([-0.1, -0.1, 0.05], [0.1, 0.1, 0.06])
    hidden = _box([-0.03, -0.03, 0.0], [0.03, 0.03, 0.045])  # under the plate
    pose = look_at([0.02, 0.03, 0.5], [0.0, 0.0, 0.0])
    alone, _ = render_depth(*_scene([plate]), pose)
    both, _ = render_depth(*_scene([plate, hidden]), pose)
    swapped, _ = render_depth(*_scene([hidden, plate]), pose)
    np.testing.assert_array_equal(np.asarray(both), np.asarray(alone))
    np.testing.assert_array_equal(np.asarray(swapped), np.asarray(alone))
    # ... while on its own it would be seen.
    only, _ = render_depth(*_scene([hidden]), pose)
    assert np.sum(np.asarray(only) > 0) > 1000
    points, valid = depth_to_points(both, pose)
    points = np.asarray(points)[np.asarray(valid)]
    assert np.all(points[:, 2] > 0.0599)


def test_nearer_object_hides_the_farther_one():
    back = _box([-0.05, -0.05, 0.0], [0.05, 0.05, 0.02])
    front = _box([-0.02, -0.02, 0.0], [0.02, 0.02, 0.08])
    pose = look_at([0.0, 0.0, 0.5], [0.0, 0.0, 0.0])
    depth = np.asarray(render_depth(*_scene([back, front]), pose)[0])
    # Straight down the optical axis: the front box's top at z = 0.08, not the back box at 0.02.
    assert depth[240, 320] == pytest.approx(0.42, abs=1e-6)
    assert depth[240, 320 + 60] == pytest.approx(0.48, abs=1e-6)  # 0.048 m off axis: back box


def test_window_is_a_crop_of_the_full_image():
    triangles, valid = _scene([_box([-0.05, -0.04, 0.0], [0.05, 0.04, 0.03])])
    pose = look_at([0.1, -0.2, 0.35], [0.0, 0.0, 0.0])
    full = np.asarray(render_depth(triangles, valid, pose)[0])
    full_points, _ = depth_to_points(jnp.asarray(full), pose)
    full_points = np.asarray(full_points).reshape(CAMERA.height, CAMERA.width, 3)
    size = (64, 96)
    for row0, col0 in [(200, 280), (150, 330), (440, 600)]:  # the last one hangs off the image
        origin = jnp.array([row0, col0])
        window, overflow = render_depth(
            triangles,
            valid,
            pose,
            settings=RenderSettings(max_blocks=8192),
            origin=origin,
            size=size,
        )
        window = np.asarray(window)
        assert window.shape == size and not overflow
        crop = full[row0 : row0 + size[0], col0 : col0 + size[1]]
        h, w = crop.shape
        # The same hits; depths agree to float32 rounding (edge functions are window-relative).
        assert np.sum((window[:h, :w] > 0) != (crop > 0)) <= 2
        np.testing.assert_allclose(window[:h, :w], crop, rtol=1e-6, atol=0)
        assert np.all(window[h:] == 0) and np.all(window[:, w:] == 0)
        points, _ = depth_to_points(jnp.asarray(window), pose, origin=origin)
        points = np.asarray(points).reshape(*size, 3)[:h, :w]
        np.testing.assert_allclose(points, full_points[row0 : row0 + h, col0 : col0 + w], atol=1e-6)
    assert np.sum(full[200:264, 280:376] > 0) > 1000


def test_budget_overflow_is_flagged():
    """40 stacked plates over a window need ~2 · 40 · 384 tiles, more than the 8192 allowed."""
    layers = [trimesh.creation.box(extents=[0.2, 0.2, 0.001]) for _ in range(40)]
    for k, layer in enumerate(layers):
        layer.apply_translation([0.0, 0.0, 0.002 * k])
    stack = trimesh.util.concatenate(layers)
    triangles, valid = _scene([mesh_from_arrays(stack.vertices, stack.faces)])
    pose = look_at([0.0, 0.0, 0.4], [0.0, 0.0, 0.0])
    window = dict(origin=jnp.array([200, 280]), size=(64, 96))
    depth, overflow = render_depth(
        triangles, valid, pose, settings=RenderSettings(max_blocks=8192), **window
    )
    assert overflow
    assert np.all(np.asarray(depth) > 0)  # what was drawn is still drawn


def test_points_lie_on_the_surface_and_noise_has_sigma():
    top = 0.03
    triangles, valid = _scene([_box([-1.0, -1.0, 0.0], [1.0, 1.0, top])])
    pose = look_at([0.05, -0.1, 0.6], [0.0, 0.0, 0.0])
    depth, _ = render_depth(triangles, valid, pose)
    assert np.all(np.asarray(depth) > 0)  # the table fills the view
    points, mask = depth_to_points(depth, pose)
    assert np.all(np.asarray(mask))
    np.testing.assert_allclose(np.asarray(points)[:, 2], top, atol=2e-6)

    sigma = 0.002
    hole = depth.at[:10].set(0.0)
    noisy = np.asarray(add_depth_noise(hole, jax.random.key(0), sigma))
    assert np.all(noisy[:10] == 0.0)
    residual = (noisy - np.asarray(hole))[10:].ravel()
    assert residual.std() == pytest.approx(sigma, rel=0.01)
    assert abs(residual.mean()) < 5 * sigma / np.sqrt(residual.size)

    # `observe` applies the camera's σ_C and moves the points along their rays.
    obs = observe(triangles, valid, pose, jax.random.key(1))
    assert not obs.overflow and np.all(np.asarray(obs.valid))
    eye = np.asarray(pose)[:3, 3]
    ray = np.asarray(points) - eye
    moved = np.asarray(obs.points) - np.asarray(points)
    along = np.sum(moved * ray, axis=1) / np.linalg.norm(ray, axis=1)
    np.testing.assert_allclose(np.linalg.norm(moved, axis=1), np.abs(along), rtol=1e-3, atol=1e-6)
    dz = (np.asarray(obs.depth) - np.asarray(depth)).ravel()
    assert dz.std() == pytest.approx(CAMERA.noise, rel=0.01)


def test_scene_triangles_applies_poses_and_checks_shapes():
    box = _box([-0.01, -0.01, 0.0], [0.01, 0.01, 0.02])
    pose = np.eye(4)
    pose[:3, 3] = [0.1, 0.2, 0.3]
    triangles, valid = scene_triangles([box, box], jnp.stack([jnp.eye(4), jnp.asarray(pose)]))
    n = box.n_faces
    assert triangles.shape == (2 * n, 3, 3) and valid.shape == (2 * n,)
    np.testing.assert_allclose(
        np.asarray(triangles[n:])[np.asarray(box.valid)],
        np.asarray(box.triangles)[np.asarray(box.valid)] + pose[:3, 3],
        atol=1e-7,
    )
    with pytest.raises(ValueError, match="poses must be"):
        scene_triangles([box], jnp.eye(4))
    with pytest.raises(ValueError, match="no meshes"):
        scene_triangles([], jnp.zeros((0, 4, 4)))


def test_noise_level_is_traced_one_program_for_every_sigma():
    """σ_C is the one traced leaf of `Camera`: a jitted `observe`, the renderer and the
    back-projection compile once for every noise level, and the noisy depth is the clean one plus
    σ times the key's standard normal draw, as before the noise was traced."""
    from vacgrasp_jax.world import camera as camera_module

    triangles, valid = _scene([_box([-1.0, -1.0, 0.0], [1.0, 1.0, 0.03])])
    pose = look_at([0.05, -0.1, 0.6], [0.0, 0.0, 0.0])
    key = jax.random.key(5)
    clean, _ = render_depth(triangles, valid, pose)
    draw = np.asarray(jax.random.normal(key, clean.shape, jnp.float32))
    clean = np.asarray(clean)
    programs = {
        name: getattr(camera_module, name)._cache_size()
        for name in ("_render_depth_jit", "_depth_to_points_jit", "add_depth_noise")
    }

    @jax.jit
    def view(camera, key):
        return observe(triangles, valid, pose, key, camera)

    for sigma in (0.002, 0.004, 0.008):
        camera = CAMERA.replace(noise=sigma)
        obs = view(camera, key)
        # Within a few float32 ulps (XLA fuses the multiply-add, and the whole view under jit).
        expected = np.where(clean > 0, clean + sigma * draw.astype(np.float64), 0.0)
        np.testing.assert_allclose(np.asarray(obs.depth), expected, rtol=0, atol=1e-6)
        assert np.all((np.asarray(obs.depth) > 0) == (clean > 0))
        # The composition of the jitted stages, not traced as a whole, agrees.
        eager = observe(triangles, valid, pose, key, camera)
        np.testing.assert_allclose(np.asarray(eager.depth), expected, rtol=0, atol=1e-6)
        np.testing.assert_allclose(np.asarray(eager.points), np.asarray(obs.points), atol=1e-6)
    assert view._cache_size() == 1
    for name, before in programs.items():
        assert getattr(camera_module, name)._cache_size() <= before + 1, name
    # Cameras batched over their noise level (a (3,) leaf) under `vmap`.
    cameras = CAMERA.replace(noise=jnp.array([0.0, 0.002, 0.004]))
    batch = jax.vmap(lambda c: add_depth_noise(jnp.asarray(clean), key, c.noise))(cameras)
    np.testing.assert_array_equal(np.asarray(batch[0]), clean)
    np.testing.assert_allclose(np.asarray(batch[1]), clean + 0.002 * draw * (clean > 0), atol=1e-6)
    with pytest.raises(ValueError, match="invalid noise"):
        CAMERA.replace(noise=jnp.float32(-0.001))
    # Lowering puts placeholders in the leaf; they pass the check.
    assert "tensor<f32>" in jax.jit(lambda c: c.noise * 2).lower(CAMERA).as_text()

"""Depth patches: binning, band and fill conventions on hand-made clouds, and patches of rendered
scenes (flat plate, step, occlusion, noise); vmap == loop."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from vacgrasp_jax.geometry import frame_from_approach
from vacgrasp_jax.types import Gripper
from vacgrasp_jax.world.camera import (
    depth_to_points,
    look_at,
    observe,
    render_depth,
    scene_triangles,
)
from vacgrasp_jax.world.meshes import mesh_from_arrays
from vacgrasp_jax.world.patches import (
    PATCH_SIZE,
    cell_centers,
    empty_patch,
    patch_from_points,
    patches_from_points,
    rotate_patches,
)

GRIPPER = Gripper()
R, H = GRIPPER.pad_radius, GRIPPER.band_height
CELL = 2 * R / PATCH_SIZE
N_FACES = 4096
DOWN = jnp.array([0.0, 0.0, -1.0])
patch_jit = jax.jit(patch_from_points, static_argnames="gripper")


def _box(lo, hi):
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    tm = trimesh.creation.box(extents=hi - lo)
    return mesh_from_arrays(tm.vertices + (lo + hi) / 2, tm.faces)


def _scene(meshes):
    triangles, valid = scene_triangles(meshes, jnp.broadcast_to(jnp.eye(4), (len(meshes), 4, 4)))
    pad = N_FACES - triangles.shape[0]
    return jnp.pad(triangles, ((0, pad), (0, 0), (0, 0))), jnp.pad(valid, (0, pad))


def _cloud(meshes, eye, target):
    """Noise-free points of a scene seen from `eye`."""
    pose = look_at(eye, target)
    depth, overflow = render_depth(*_scene(meshes), pose)
    assert not overflow
    return depth_to_points(depth, pose)


def _gcs_points(local, center=np.zeros(3), frame=np.eye(3)):
    """WCS points of GCS coordinates `local` (n, 3) for a given grasp."""
    return jnp.asarray(np.asarray(local) @ np.asarray(frame) + np.asarray(center), jnp.float32)


def test_empty_cloud_gives_the_fill():
    points = jnp.zeros((50, 3))
    patch = patch_jit(points, jnp.zeros(50, bool), jnp.zeros(3), jnp.eye(3), GRIPPER)
    fill = empty_patch(GRIPPER)
    np.testing.assert_array_equal(np.asarray(patch), fill)
    assert patch.shape == (3, PATCH_SIZE, PATCH_SIZE)
    np.testing.assert_allclose(fill[2], H)
    # x varies along columns, y along rows, from −r_G upwards.
    np.testing.assert_allclose(fill[0, 5], cell_centers(GRIPPER), atol=1e-9)
    np.testing.assert_allclose(fill[1, :, 7], cell_centers(GRIPPER), atol=1e-9)
    assert fill[0, 0, 0] == pytest.approx(-R + CELL / 2)


def test_cells_means_band_and_footprint():
    local = np.array(
        [
            [-R + 0.1 * CELL, -R + 0.2 * CELL, 0.004],  # cell (0, 0) ...
            [-R + 0.7 * CELL, -R + 0.9 * CELL, 0.006],  # ... twice: mean
            [R, R, -0.002],  # the footprint's far corner belongs to cell (23, 23)
            [0.3 * CELL, -0.5 * CELL, H + 1e-4],  # too deep: dropped, cell (11, 12) stays fill
            [2.5 * CELL, 1.5 * CELL, -0.2],  # in front of the band: z clipped to −H, cell (13, 14)
            [R + 1e-4, 0.0, 0.0],  # outside the footprint: ignored
            [0.0, -R - 1e-4, 0.0],  # outside the footprint: ignored
            [np.nan, 0.0, 0.0],  # not finite: ignored
            [5.5 * CELL, 5.5 * CELL, 0.01],  # invalid point: ignored
        ]
    )
    valid = jnp.array([True] * 8 + [False])
    patch = np.asarray(patch_jit(_gcs_points(local), valid, jnp.zeros(3), jnp.eye(3), GRIPPER))
    fill = empty_patch(GRIPPER)
    expected = fill.copy()
    expected[:, 0, 0] = [-R + 0.4 * CELL, -R + 0.55 * CELL, 0.005]
    expected[:, 23, 23] = [R, R, -0.002]
    expected[:, 13, 14] = [2.5 * CELL, 1.5 * CELL, -H]
    np.testing.assert_allclose(patch, expected, atol=1e-7)


def test_frame_and_roll_orient_the_grid():
    """A grasp at an arbitrary pose sees the same GCS cloud as the identity grasp, and a roll of
    +90° turns the grid: GCS x' = y, y' = −x, so cell (i, j) moves to (23 − j, i)."""
    rng = np.random.default_rng(1)
    local = np.concatenate(
        [rng.uniform(-R, R, (400, 2)), rng.uniform(-0.01, 0.01, (400, 1))], axis=1
    )
    center = np.array([0.3, -0.1, 0.2])
    approach = np.array([0.2, -0.5, -1.0])
    frame = np.asarray(frame_from_approach(jnp.asarray(approach)))
    valid = jnp.ones(400, bool)
    reference = patch_jit(_gcs_points(local), valid, jnp.zeros(3), jnp.eye(3), GRIPPER)
    posed = patch_jit(_gcs_points(local, center, frame), valid, center, frame, GRIPPER)
    np.testing.assert_allclose(np.asarray(posed), np.asarray(reference), atol=2e-6)

    rolled_frame = frame_from_approach(jnp.asarray(approach), np.pi / 2)
    rolled = np.asarray(
        patch_jit(_gcs_points(local, center, frame), valid, center, rolled_frame, GRIPPER)
    )
    reference = np.asarray(reference)
    i, j = np.meshgrid(np.arange(PATCH_SIZE), np.arange(PATCH_SIZE), indexing="ij")
    np.testing.assert_allclose(rolled[2, PATCH_SIZE - 1 - j, i], reference[2, i, j], atol=1e-6)
    np.testing.assert_allclose(rolled[0, PATCH_SIZE - 1 - j, i], reference[1, i, j], atol=1e-6)


def test_quarter_turns_of_a_patch_are_the_patches_at_the_turned_rolls():
    """`rotate_patches(p, k)` is the patch the builder makes at roll + k·90°, on a rendered scene
    (a box with a step, seen obliquely: empty cells, a band edge), at two rolls, per-patch turns."""
    meshes = [
        _box([-0.05, -0.05, 0.0], [0.05, 0.05, 0.02]),
        _box([0.0, -0.05, 0.02], [0.05, 0.05, 0.03]),
    ]
    points, valid = _cloud(meshes, eye=np.array([0.15, -0.1, 0.5]), target=np.zeros(3))
    approach = jnp.array([0.2, -0.1, -1.0])
    center = jnp.array([0.005, 0.004, 0.02])
    for roll in (0.0, 0.7):
        rolls = roll + np.arange(4) * np.pi / 2
        frames = jnp.stack([frame_from_approach(approach, r) for r in rolls])
        patches = patches_from_points(points, valid, jnp.tile(center, (4, 1)), frames, GRIPPER)
        assert float(jnp.ptp(patches[0, 2])) > 0.005  # the step is in view
        turned = rotate_patches(jnp.tile(patches[:1], (4, 1, 1, 1)), jnp.arange(4))
        np.testing.assert_allclose(np.asarray(turned), np.asarray(patches), atol=1e-6)
        assert float(jnp.abs(patches[1] - patches[0]).max()) > 0.005  # the turn moved something
        np.testing.assert_allclose(rotate_patches(patches[1:2], 3), patches[:1], atol=1e-6)


def test_vmap_equals_loop():
    rng = np.random.default_rng(2)
    points = jnp.asarray(rng.uniform(-0.04, 0.04, (3000, 3)), jnp.float32)
    valid = jnp.asarray(rng.random(3000) < 0.8)
    centers = jnp.asarray(rng.uniform(-0.01, 0.01, (6, 3)), jnp.float32)
    approaches = rng.normal(size=(6, 3))
    frames = jax.jit(jax.vmap(frame_from_approach))(jnp.asarray(approaches, jnp.float32))
    batch = np.asarray(patches_from_points(points, valid, centers, frames, GRIPPER))
    assert batch.shape == (6, 3, PATCH_SIZE, PATCH_SIZE)
    for k in range(6):
        single = patch_jit(points, valid, centers[k], frames[k], GRIPPER)
        np.testing.assert_allclose(batch[k], np.asarray(single), atol=1e-7)
    assert 0.3 < np.mean(batch[:, 2] < H) < 1.0  # some cells filled, some empty


def test_flat_plate_seen_from_above_gives_a_flat_patch():
    top = 0.05
    points, valid = _cloud(
        [_box([-0.1, -0.1, 0.04], [0.1, 0.1, top])], [0.01, -0.02, 0.35], [0, 0, 0]
    )
    center = jnp.array([0.01, 0.005, top])
    patch = np.asarray(patch_jit(points, valid, center, frame_from_approach(DOWN), GRIPPER))
    np.testing.assert_allclose(patch[2], 0.0, atol=2e-6)  # every cell seen, all at the contact
    # x, y: the mean of a cell's points lies inside the cell, near its centre.
    centers = cell_centers(GRIPPER)
    np.testing.assert_allclose(
        patch[0], np.broadcast_to(centers[None], patch[0].shape), atol=0.3 * CELL
    )
    np.testing.assert_allclose(
        patch[1], np.broadcast_to(centers[:, None], patch[1].shape), atol=0.3 * CELL
    )


def test_step_shows_at_the_right_cells():
    """Two boxes meet at world x = 0, the left one 1 cm taller; from above, GCS x = world x, so
    columns 0–11 read the contact height and columns 12–23 read 1 cm deeper."""
    high, low = 0.05, 0.04
    boxes = [_box([-0.1, -0.1, 0.0], [0.0, 0.1, high]), _box([0.0, -0.1, 0.0], [0.1, 0.1, low])]
    # Camera over the high side: the step's wall faces away from it.
    points, valid = _cloud(boxes, [-0.01, 0.0, 0.35], [-0.01, 0.0, 0.0])
    center = jnp.array([0.0, 0.003, high])
    frame = frame_from_approach(DOWN)
    np.testing.assert_allclose(np.asarray(frame[0]), [1, 0, 0], atol=1e-7)
    patch = np.asarray(patch_jit(points, valid, center, frame, GRIPPER))
    np.testing.assert_allclose(patch[2, :, :12], 0.0, atol=2e-6)
    np.testing.assert_allclose(patch[2, :, 12:], high - low, atol=2e-6)

    # Rolled by 90°, the same step runs along the rows instead: GCS y = −world x.
    rolled = np.asarray(
        patch_jit(points, valid, center, frame_from_approach(DOWN, np.pi / 2), GRIPPER)
    )
    np.testing.assert_allclose(rolled[2, :12], high - low, atol=2e-6)
    np.testing.assert_allclose(rolled[2, 12:], 0.0, atol=2e-6)


def test_hidden_object_is_not_in_the_patch():
    """Grasped from below, a plate hides a box the camera above cannot see; a patch built from
    the surface itself would show the box, the camera's patch does not."""
    plate = _box([-0.1, -0.1, 0.046], [0.1, 0.1, 0.05])
    hidden = _box([-0.01, -0.03, 0.02], [0.03, 0.03, 0.046])  # in the band, under the plate
    eye, target = [0.0, 0.01, 0.4], [0.0, 0.0, 0.0]
    center, frame = jnp.array([0.0, 0.0, 0.046]), frame_from_approach(jnp.array([0.0, 0.0, 1.0]))
    both = patch_jit(*_cloud([plate, hidden], eye, target), center, frame, GRIPPER)
    alone = patch_jit(*_cloud([plate], eye, target), center, frame, GRIPPER)
    np.testing.assert_array_equal(np.asarray(both), np.asarray(alone))
    np.testing.assert_allclose(np.asarray(both)[2], 0.004, atol=2e-6)  # the plate's top only
    # Seen from below, the box is there.
    below = patch_jit(*_cloud([plate, hidden], [0.0, 0.01, -0.3], target), center, frame, GRIPPER)
    assert np.sum(np.asarray(below)[2] < -0.02) > 100


def test_noisy_patch_of_a_plate():
    """With σ_C = 2 mm, each cell averages its points' noise: cells scatter about 0 by roughly
    σ_C / √(points per cell)."""
    top = 0.05
    triangles, valid = _scene([_box([-0.1, -0.1, 0.04], [0.1, 0.1, top])])
    pose = look_at([0.0, 0.0, 0.3], [0.0, 0.0, 0.0])
    obs = observe(triangles, valid, pose, jax.random.key(3))
    patch = np.asarray(
        patch_jit(
            obs.points, obs.valid, jnp.array([0.0, 0.0, top]), frame_from_approach(DOWN), GRIPPER
        )
    )
    per_cell = (CELL / (0.25 / 615.0)) ** 2  # pixels per cell at 25 cm
    spread = patch[2].std()
    assert abs(patch[2].mean()) < 3 * spread / PATCH_SIZE
    assert 0.5 < spread / (0.002 / np.sqrt(per_cell)) < 1.5


def test_quarter_turn_averaging_is_turn_invariant():
    from vacgrasp_jax.learn.checkpoint import QuarterTurns

    def lopsided(patches):  # a "network" that sees the patch's left half only
        return jnp.sum(patches[:, 2, :, :12], axis=(-2, -1)) + jnp.sum(patches[:, 0, :3], (-2, -1))

    patches = jax.random.normal(jax.random.key(0), (5, 3, 24, 24))
    averaged = QuarterTurns(lopsided)
    turned = rotate_patches(patches, jnp.array([1, 2, 3, 0, 1]))
    assert not np.allclose(lopsided(turned), lopsided(patches))
    np.testing.assert_allclose(averaged(turned), averaged(patches), rtol=1e-5, atol=1e-5)
    expected = np.mean([lopsided(rotate_patches(patches, k)) for k in range(4)], axis=0)
    np.testing.assert_allclose(averaged(patches), expected, rtol=1e-5, atol=1e-4)
    assert averaged(patches[0]).shape == ()

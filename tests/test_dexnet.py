"""Dex-Net 3.0's analytic suction model (`grasping.dexnet`) on exact depth images, ray cast
analytically here (boxes and a cylinder; a slow test checks them against the project's
rasteriser): a table with a box, two boxes with a gap, a thin cylinder and a steeply tilted slab,
seen straight from above by a 160 × 120 camera. Every image has the same size and every call the
same candidate count (`N`), so each config compiles once for the file.
"""

from __future__ import annotations

import functools
import math

import clarabel
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from scipy import sparse

from vacgrasp_jax.grasping.dexnet import (
    DexNet3Config,
    DexNet3Result,
    dexnet3_quality,
    suction_wrench_qp,
)
from vacgrasp_jax.world.camera import (
    Camera,
    RenderSettings,
    look_at,
    render_depth,
    scene_triangles,
)
from vacgrasp_jax.world.meshes import mesh_from_arrays

CAMERA = Camera(width=160, height=120, fx=150.0, fy=150.0, cx=79.5, cy=59.5, noise=0.0)
N = 8  # candidates per call (padded by repeating the first)
DOWN = (0.0, 0.0, -1.0)
TILT = math.radians(60.0)
# The slab's top normal (tilted about world y) and the centre of its top face.
TILT_NORMAL = np.array([math.sin(TILT), 0.0, math.cos(TILT)])
TILT_CENTRE = np.array([0.0, 0.0, 0.12]) + 0.01 * TILT_NORMAL
# Friction-limited: a weak vacuum and no torque (centre of mass right behind the contact), so
# only the friction cone can fail. mg = 4.9 N < V; at 60° the tangential 4.2 N > μ/√3 (V − 2.5 N)
# = 2.2 N.
FRICTION_ONLY = DexNet3Config(vacuum_force=10.0, mass=0.5, com_depth=0.0, n_perturbations=0)


def _box(extents, centre, rotation=np.eye(3)):
    """A box solid: (half extents, centre, rotation box-to-world)."""
    return ("box", np.asarray(extents) / 2, np.asarray(centre, float), np.asarray(rotation))


def _hits(solid, origin, rays):
    """Ray parameters (R,) of the first entry into `solid` (inf where missed); rays (R, 3) from
    `origin`, both in the world frame."""
    kind, size, centre, rotation = solid
    o = (origin - centre) @ rotation  # in the solid's frame
    d = rays @ rotation
    with np.errstate(divide="ignore", invalid="ignore"):
        if kind == "box":  # slabs
            t1, t2 = (-size - o) / d, (size - o) / d
            near = np.nanmax(np.minimum(t1, t2), axis=1)
            far = np.nanmin(np.maximum(t1, t2), axis=1)
            return np.where((near <= far) & (far > 0), near, np.inf)
        # Cylinder of radius size[0] and half length size[1] along its y axis: the side, then caps.
        a = d[:, 0] ** 2 + d[:, 2] ** 2
        b = o[0] * d[:, 0] + o[2] * d[:, 2]
        c = o[0] ** 2 + o[2] ** 2 - size[0] ** 2
        t = (-b - np.sqrt(b * b - a * c)) / a
        on_side = np.abs(o[1] + t * d[:, 1]) <= size[1]
        return np.where(np.isfinite(t) & on_side & (t > 0), t, np.inf)


def _depth_image(solids, pose):
    """Exact depth image (CCS z of the first hit) of the solids, seen by CAMERA at `pose`."""
    v, u = np.mgrid[0 : CAMERA.height, 0 : CAMERA.width].astype(float)
    rays_c = np.stack(
        [(u - CAMERA.cx) / CAMERA.fx, (v - CAMERA.cy) / CAMERA.fy, np.ones_like(u)], -1
    ).reshape(-1, 3)
    rays = rays_c @ pose[:3, :3].T  # world directions with unit CCS z: t is the depth
    t = np.min([_hits(s, pose[:3, 3], rays) for s in solids], axis=0)
    return np.where(np.isfinite(t), t, 0.0).reshape(CAMERA.height, CAMERA.width).astype(np.float32)


@pytest.fixture(scope="module")
def scenes() -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """name -> (depth (120, 160) [m], camera-to-world pose), each on a table top at z = 0."""
    table = _box([0.8, 0.8, 0.01], [0.0, 0.0, -0.005])
    c, s = math.cos(TILT), math.sin(TILT)
    tilt = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])  # about world y
    parts = {
        "box": [_box([0.15, 0.10, 0.05], [0.0, 0.0, 0.025])],
        # Two 6 × 10 × 5 cm boxes, 8 mm apart along x.
        "gap": [
            _box([0.06, 0.10, 0.05], [-0.034, 0.0, 0.025]),
            _box([0.06, 0.10, 0.05], [0.034, 0.0, 0.025]),
        ],
        # Radius 8 mm, 12 cm long along world y, lying on the table.
        "cylinder": [("cylinder", np.array([0.008, 0.06]), np.array([0.0, 0.0, 0.008]), np.eye(3))],
        "tilted": [_box([0.16, 0.12, 0.02], [0.0, 0.0, 0.12], tilt)],
    }
    eye = np.array([0.004, -0.003, 0.40])
    pose = np.asarray(look_at(eye, eye - np.array([0.0, 0.0, 1.0])), float)
    return {name: (_depth_image([table, *solids], pose), pose) for name, solids in parts.items()}


@pytest.mark.slow
def test_analytic_depth_matches_the_renderer(scenes):
    """The analytic images are what the project's rasteriser sees (the box scene)."""
    tm = trimesh.creation.box(extents=[0.15, 0.10, 0.05])
    tm.apply_translation([0.0, 0.0, 0.025])
    top = trimesh.creation.box(extents=[0.8, 0.8, 0.01])
    top.apply_translation([0.0, 0.0, -0.005])
    meshes = [mesh_from_arrays(m.vertices, m.faces) for m in (top, tm)]
    triangles, valid = scene_triangles(meshes, jnp.tile(jnp.eye(4)[None], (2, 1, 1)))
    depth, pose = scenes["box"]
    rendered, overflow = render_depth(
        triangles, valid, pose, CAMERA, RenderSettings(max_blocks=16384)
    )
    assert not overflow
    close = np.abs(np.asarray(rendered) - depth) < 1e-5
    assert close.mean() > 0.995  # all but pixel centres on silhouette edges


def score(scenes, name, centers, approaches, config=DexNet3Config()) -> DexNet3Result:
    """The model on `len(centers)` ≤ N candidates of scene `name` (padded to N rows)."""
    depth, pose = scenes[name]
    centers = np.asarray(centers, np.float32).reshape(-1, 3)
    approaches = np.broadcast_to(np.asarray(approaches, np.float32), centers.shape)
    n = len(centers)
    pad = lambda a: np.concatenate([a, np.repeat(a[:1], N - n, axis=0)])  # noqa: E731
    result = dexnet3_quality(depth, CAMERA, pose, pad(centers), pad(approaches), config)
    return jax.tree.map(lambda x: np.asarray(x)[:n], result)


def test_flat_box_top_seals_and_resists(scenes):
    centers = [[0.0, 0.0, 0.05], [0.02, -0.01, 0.05], [-0.03, 0.015, 0.05]]
    r = score(scenes, "box", centers, DOWN)
    assert np.all(r.seal) and np.all(r.resisted)
    assert np.all(r.max_stretch < 0.01)
    assert not np.any(r.hole | r.cone_collision | r.missing)
    assert np.all(r.scores >= 0.99)
    # The cup pulls the nominal weight straight up: f_z = −m g, no friction, no torque.
    np.testing.assert_allclose(r.contact_wrench[:, 2], -0.25 * 9.81, rtol=1e-4)
    np.testing.assert_allclose(r.contact_wrench[:, [0, 1, 3, 4, 5]], 0.0, atol=1e-5)
    np.testing.assert_allclose(r.com, np.asarray(centers) - [0.0, 0.0, 0.02], atol=1e-3)


def test_box_edge_does_not_seal(scenes):
    # The cup centred on the long and on the short edge of the box top, and on its corner.
    centers = [[0.075, 0.0, 0.05], [0.0, 0.05, 0.05], [0.075, 0.05, 0.05]]
    r = score(scenes, "box", centers, DOWN)
    assert not np.any(r.seal)
    assert np.all(r.scores == 0.0)
    assert np.all(r.max_stretch > 0.5)  # the springs across the edge reach the table 5 cm down


def test_gap_between_boxes_is_a_hole(scenes):
    r = score(scenes, "gap", [[0.0, 0.0, 0.05], [0.0, 0.02, 0.05]], DOWN)
    assert np.all(r.hole) and not np.any(r.seal)
    assert np.all(r.scores == 0.0)
    # Well inside one box: seals.
    r = score(scenes, "gap", [[0.034, 0.0, 0.05]], DOWN)
    assert r.seal[0] and not r.hole[0]


def test_thin_cylinder_does_not_seal(scenes):
    # Radius 8 mm, well below the 25 mm cup: the ring falls past its flanks to the table.
    r = score(scenes, "cylinder", [[0.0, 0.0, 0.016], [0.0, 0.03, 0.016]], DOWN)
    assert not np.any(r.seal)
    assert np.all(r.max_stretch > 0.1)
    assert np.all(r.scores == 0.0)


def test_steep_tilt_seals_but_does_not_resist(scenes):
    """A 60° slab, approached along its normal: the cup seals, but with the default constants the
    torque of the weight about the estimated centre of mass (com_depth·m·g·sin 60°) exceeds what
    the ring's elastic limit and the residual tolerance allow."""
    r = score(scenes, "tilted", [TILT_CENTRE], -TILT_NORMAL)
    assert r.seal[0] and not r.resisted[0] and r.scores[0] == 0.0
    assert r.max_stretch[0] < 0.02
    assert r.residual[0] ** 2 > DexNet3Config().wrench_norm_thresh


N_QP = 10  # problems per batched QP call (one compile per config)


@functools.lru_cache
def _batched_qp(config: DexNet3Config):
    return jax.jit(jax.vmap(lambda a, t: suction_wrench_qp(a, t, config)))


def test_steep_tilt_beyond_the_friction_cone_does_not_resist():
    """With a weak vacuum (V = 10 N) and no moment arm, a 0.5 kg load is held from above and at a
    10° tilt, but slides once the approach is tilted 60° from the vertical: tangential
    m g sin θ = 4.2 N exceeds μ/√3 (V − m g cos θ) = 2.2 N."""
    weight = 0.5 * 9.81
    angles = np.radians([0.0, 10.0, 60.0, 90.0])
    # The load the cup must apply, in the contact frame (z = approach, x along the slope).
    targets = np.zeros((N_QP, 6))
    targets[:4, 0] = weight * np.sin(angles)
    targets[:4, 2] = -weight * np.cos(angles)
    _, residual2 = _batched_qp(FRICTION_ONLY)(
        jnp.zeros((N_QP, 3)), jnp.asarray(targets, jnp.float32)
    )
    resisted = np.asarray(residual2[:4]) < FRICTION_ONLY.wrench_norm_thresh
    assert resisted.tolist() == [True, True, False, False]


@pytest.mark.slow
def test_steep_tilt_friction_on_the_image(scenes):
    """The friction-limited case on the rendered slab and box (a second compile)."""
    r = score(scenes, "tilted", [TILT_CENTRE], -TILT_NORMAL, FRICTION_ONLY)
    assert r.seal[0] and not r.resisted[0] and r.scores[0] == 0.0
    flat = score(scenes, "box", [[0.0, 0.0, 0.05]], DOWN, FRICTION_ONLY)
    assert flat.seal[0] and flat.resisted[0] and flat.scores[0] == 1.0


def test_batch_shapes_and_finite(scenes):
    depth, pose = scenes["box"]
    rng = np.random.default_rng(0)
    centers = np.concatenate(
        [rng.uniform([-0.1, -0.08, 0.0], [0.1, 0.08, 0.05], (N - 1, 3)), [[5.0, 5.0, 0.0]]]
    ).astype(np.float32)  # the last one far outside the image
    approaches = rng.normal(size=(N, 3)) + [0.0, 0.0, -3.0]
    approaches /= np.linalg.norm(approaches, axis=1, keepdims=True)
    r = dexnet3_quality(depth, CAMERA, pose, centers, approaches.astype(np.float32))
    for name in ("seal", "scores", "resisted", "hole", "cone_collision", "missing"):
        assert getattr(r, name).shape == (N,), name
    assert r.contact_wrench.shape == (N, 6) and r.com.shape == (N, 3)
    for name in ("scores", "residual", "contact_wrench", "com"):
        assert np.all(np.isfinite(np.asarray(getattr(r, name)))), name
    q = np.asarray(r.scores)
    assert np.all((q >= 0) & (q <= 1)) and np.all(q[~np.asarray(r.seal)] == 0)
    assert bool(r.missing[-1]) and not bool(r.seal[-1])


def test_bad_inputs(scenes):
    depth, pose = scenes["box"]
    c = np.zeros((N, 3), np.float32)
    with pytest.raises(ValueError, match="depth"):
        dexnet3_quality(depth[:-1], CAMERA, pose, c, c)
    with pytest.raises(ValueError, match="N, 3"):
        dexnet3_quality(depth, CAMERA, pose, c, c[:, :2])
    with pytest.raises(ValueError, match="stretch_limit"):
        DexNet3Config(stretch_limit=0.0)


# ---------------------------------------------------------------------------------------------------
# The wrench QP against Clarabel.


def _clarabel_qp(arm, target, config: DexNet3Config):
    """min ‖G α − w‖² over the suction-ring wrench set, by Clarabel (float64)."""
    s = config.torque_scaling
    cross = np.array([[0, -arm[2], arm[1]], [arm[2], 0, -arm[0]], [-arm[1], arm[0], 0]])
    g = np.block([[np.eye(3), np.zeros((3, 3))], [s * cross, s * np.eye(3)]])
    w = np.concatenate([target[:3], s * target[3:]])
    k_f = config.friction / math.sqrt(3)
    k_z = config.cup_radius * config.friction / math.sqrt(3)
    tau = math.pi * config.cup_radius * config.elastic_limit / math.sqrt(2)
    v = config.vacuum_force
    rows, b = [], []
    for index, k in ((0, k_f), (1, k_f), (5, k_z)):  # |x| ≤ k (V + f_z)
        for sign in (1.0, -1.0):
            row = np.zeros(6)
            row[index], row[2] = sign, -k
            rows.append(row)
            b.append(k * v)
    for index in (3, 4):
        for sign in (1.0, -1.0):
            row = np.zeros(6)
            row[index] = sign
            rows.append(row)
            b.append(tau)
    row = np.zeros(6)
    row[2] = -1.0
    rows.append(row)
    b.append(v)
    P = sparse.csc_matrix(np.triu(2.0 * g.T @ g))
    q = -2.0 * g.T @ w
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = settings.tol_gap_rel = 1e-12
    solver = clarabel.DefaultSolver(
        P,
        q,
        sparse.csc_matrix(np.array(rows)),
        np.array(b),
        [clarabel.NonnegativeConeT(11)],
        settings,
    )
    sol = solver.solve()
    assert sol.status == clarabel.SolverStatus.Solved
    x = np.asarray(sol.x)
    return x, float(np.sum((g @ x - w) ** 2))


@pytest.mark.parametrize(
    "config",
    [
        FRICTION_ONLY,
        DexNet3Config(torque_scaling=10.0, elastic_limit=0.5),
    ],
)
def test_wrench_qp_matches_clarabel(config):
    rng = np.random.default_rng(1)
    cases = [
        (np.array([0.0, 0.0, -0.02]), np.array([0.0, 0.0, -2.0, 0.0, 0.0, 0.0])),  # pull, holds
        (np.array([0.0, 0.0, -0.02]), np.array([3.0, 0.0, -1.0, 0.0, 0.0, 0.0])),  # slides
        (np.array([0.0, 0.0, -0.02]), np.array([0.0, 0.0, -12.0, 0.0, 0.0, 0.0])),  # pull > V
        (np.array([0.01, -0.005, -0.02]), np.array([0.5, 0.2, -2.0, 0.0, 0.0, 0.0])),
        (np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.05])),  # twist
    ]
    while len(cases) < N_QP:
        cases.append(
            (rng.normal(scale=0.02, size=3), rng.normal(scale=[2, 2, 3, 0.02, 0.02, 0.02]))
        )
    arms = jnp.asarray(np.array([a for a, _ in cases]), jnp.float32)
    targets = jnp.asarray(np.array([t for _, t in cases]), jnp.float32)
    alpha, residual2 = _batched_qp(config)(arms, targets)
    for i, (arm, target) in enumerate(cases):
        x, ref = _clarabel_qp(arm, target, config)
        assert float(residual2[i]) == pytest.approx(ref, rel=1e-3, abs=1e-6), i
        # The forces (well determined) agree too.
        np.testing.assert_allclose(
            np.asarray(alpha[i, :3]), x[:3], atol=2e-3 * (1 + abs(x[:3]).max())
        )
    # Some cases are resisted and some are not.
    resisted = np.asarray(residual2) < config.wrench_norm_thresh
    assert resisted.any() and not resisted.all()

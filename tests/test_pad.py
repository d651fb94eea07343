"""Step 1: the pad layout (paper IV-A, IV-H) and the `Gripper` parameter checks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vacgrasp_jax.sim.pad import (
    pad_layout,
    rest_vertices,
    sealed_radius,
    triangle_corners,
    vertex_index,
)
from vacgrasp_jax.types import Gripper


def _check_layout(gripper: Gripper, n_spokes: int, n_inner: int, n_outer: int) -> None:
    """Every property of the layout that follows from the gripper alone."""
    layout = pad_layout(gripper)
    r_v, r_g = gripper.vacuum_radius, gripper.pad_radius
    step = min(gripper.radial_step, gripper.link_step)
    n_rings = n_inner + n_outer

    # Spokes: evenly spaced, at most Δθ apart (also across the 2π wrap).
    assert layout.n_spokes == n_spokes
    gaps = np.diff(np.concatenate([layout.spoke_angles, [layout.spoke_angles[0] + 2 * math.pi]]))
    np.testing.assert_allclose(gaps, 2 * math.pi / n_spokes, rtol=1e-12)
    assert gaps.max() <= gripper.spoke_step * (1 + 1e-12)

    # Rings: arc steps ≤ min(Δr, Δd), a ring at exactly r_v (4), the last at r_G (3).
    arcs = layout.ring_arcs
    assert layout.n_rings == n_rings
    steps = np.diff(np.concatenate([[0.0], arcs]))
    assert np.all(steps > 0)
    assert steps.max() <= step * (1 + 1e-12)
    assert arcs[n_inner - 1] == pytest.approx(r_v, abs=1e-15)
    assert arcs[-1] == pytest.approx(r_g, abs=1e-15)
    assert np.sum(arcs <= r_v * (1 + 1e-12)) == n_inner

    # Profile rays: from the centre to r_G, at most `profile_step` apart.
    radii = layout.profile_radii
    assert radii[0] == 0.0 and radii[-1] == pytest.approx(r_g, abs=1e-15)
    assert np.diff(radii).max() <= gripper.profile_step * (1 + 1e-12)

    # Vertices: the centre, then spoke-major; vertex_index agrees with the rest positions.
    assert layout.n_vertices == 1 + n_spokes * n_rings
    rest = rest_vertices(layout.spoke_angles, arcs)
    np.testing.assert_array_equal(rest[0], 0.0)
    spoke, ring = np.meshgrid(np.arange(n_spokes), np.arange(1, n_rings + 1), indexing="ij")
    index = vertex_index(spoke, ring, n_rings)
    np.testing.assert_array_equal(index.ravel(), np.arange(1, layout.n_vertices))
    np.testing.assert_allclose(layout.arc_length[index], arcs[ring - 1], rtol=0, atol=1e-15)
    np.testing.assert_allclose(
        rest[index][..., :2],
        arcs[ring - 1][..., None]
        * np.stack([np.cos(layout.spoke_angles), np.sin(layout.spoke_angles)], -1)[:, None],
        atol=1e-15,
    )
    assert layout.arc_length[0] == 0.0

    # Triangles: a fan at the centre and two per quad, all wound with the rest normal +z.
    tri = layout.triangles
    assert layout.n_triangles == n_spokes * (2 * n_rings - 1)
    assert tri.min() >= 0 and tri.max() < layout.n_vertices
    normals = np.cross(rest[tri[:, 1]] - rest[tri[:, 0]], rest[tri[:, 2]] - rest[tri[:, 0]])
    np.testing.assert_allclose(normals[:, :2], 0.0, atol=1e-18)
    assert np.all(normals[:, 2] > 0)
    # Together they tile the regular n_spokes-gon of circumradius r_G, without gaps or overlaps.
    area = 0.5 * normals[:, 2].sum()
    polygon = 0.5 * n_spokes * r_g**2 * math.sin(2 * math.pi / n_spokes)
    assert area == pytest.approx(polygon, rel=1e-12)
    edges = np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert counts.max() == 2  # manifold: every edge is shared by at most two triangles
    # Every triangle joins neighbouring spokes and rings only.
    ring_of = np.concatenate([[0], np.tile(np.arange(1, n_rings + 1), n_spokes)])
    spoke_of = np.concatenate([[-1], np.repeat(np.arange(n_spokes), n_rings)])
    ring_span = ring_of[tri].max(axis=1) - ring_of[tri].min(axis=1)
    assert ring_span.max() == 1
    for t in tri:
        spokes = {int(s) for s in spoke_of[t] if s >= 0}
        assert len(spokes) == 2
        a, b = sorted(spokes)
        assert b - a == 1 or (a, b) == (0, n_spokes - 1)

    # Reg.V: exactly the triangles with all three arc lengths ≤ r_v.
    expected = np.all(layout.arc_length[tri] <= r_v * (1 + 1e-12), axis=1)
    np.testing.assert_array_equal(layout.in_vacuum, expected)
    assert layout.in_vacuum.sum() == n_spokes * (2 * n_inner - 1)
    vacuum = 0.5 * normals[layout.in_vacuum, 2].sum()
    assert vacuum == pytest.approx(0.5 * n_spokes * r_v**2 * math.sin(2 * math.pi / n_spokes))


def test_default_pad_layout():
    gripper = Gripper()
    # Δθ = 0.045π → ⌈2π / Δθ⌉ = 45 spokes; Δr = Δd = 2 mm → 10 rings to r_v = 20 mm, 3 to 25 mm.
    _check_layout(gripper, n_spokes=45, n_inner=10, n_outer=3)
    layout = pad_layout(gripper)
    assert layout.n_vertices == 586
    assert layout.n_triangles == 1125
    assert 2 * math.pi / layout.n_spokes <= 0.045 * math.pi


def test_pad_layout_is_cached_per_gripper():
    assert pad_layout(Gripper()) is pad_layout(Gripper())
    assert pad_layout(Gripper(vacuum_radius=0.01, pad_radius=0.015)) is not pad_layout(Gripper())


@pytest.mark.parametrize(
    ("kwargs", "n_spokes", "n_inner", "n_outer"),
    [
        # A 10/15 mm cup: rings scale with the radii, spokes stay at Δθ.
        (dict(vacuum_radius=0.010, pad_radius=0.015), 45, 5, 3),
        # Finer radial steps: min(Δr, Δd) sets the ring spacing.
        (dict(vacuum_radius=0.010, pad_radius=0.015, radial_step=0.001), 45, 10, 5),
        (dict(vacuum_radius=0.010, pad_radius=0.015, link_step=0.0015), 45, 7, 4),
        # Coarser spokes, and r_v = r_G (no outer band).
        (dict(spoke_step=math.pi / 8), 16, 10, 3),
        (dict(vacuum_radius=0.025, pad_radius=0.025), 45, 13, 0),
    ],
)
def test_custom_pad_layout(kwargs, n_spokes, n_inner, n_outer):
    _check_layout(Gripper(**kwargs), n_spokes, n_inner, n_outer)


@pytest.mark.parametrize(
    "kwargs", [{}, dict(vacuum_radius=0.010, pad_radius=0.015), dict(spoke_step=math.pi / 8)]
)
def test_triangle_corners_read_the_layout(kwargs):
    """The grid's slices give each triangle's corners in the layout's order: `values[triangles]`,
    bit for bit, for per-vertex values with trailing axes and without."""
    gripper = Gripper(**kwargs)
    layout = pad_layout(gripper)
    values = np.random.default_rng(0).normal(size=(layout.n_vertices, 3)).astype(np.float32)
    for x in (values, values[:, 0]):
        corners = triangle_corners(x, gripper)
        for k in range(3):
            np.testing.assert_array_equal(np.asarray(corners[k]), x[layout.triangles[:, k]])


def test_custom_gripper_scales_the_pad():
    small, default = Gripper(vacuum_radius=0.010, pad_radius=0.015), Gripper()
    assert small.pad_area == pytest.approx(math.pi * 0.015**2)
    assert small.vacuum_area == pytest.approx(math.pi * 0.010**2)
    assert default.pad_area == pytest.approx(math.pi * 0.025**2)
    layout = pad_layout(small)
    rest = rest_vertices(layout.spoke_angles, layout.ring_arcs)
    assert np.linalg.norm(rest[:, :2], axis=1).max() == pytest.approx(0.015)
    assert layout.arc_length[layout.triangles[layout.in_vacuum]].max() == pytest.approx(0.010)


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(vacuum_radius=0.0),
        dict(vacuum_radius=-0.01),
        dict(vacuum_radius=math.nan),
        dict(vacuum_radius=0.03),  # larger than r_G
        dict(pad_radius=0.015),  # smaller than r_v
        dict(pad_radius=math.inf),
        dict(band_height=0.0),
        dict(band_height=-0.01),
        dict(spoke_step=0.0),
        dict(spoke_step=math.pi),  # more than π/2 leaves fewer than 4 spokes
        dict(radial_step=0.0),
        dict(link_step=-0.002),
        dict(friction=-0.1),
        dict(friction=math.nan),
        dict(weight_spread=1.0),
        dict(weight_spread=-0.1),
        dict(profile_step=0.0),
        dict(profile_step=0.002),  # must be finer than the link step
        dict(infeasible_penalty=0.0),
    ],
)
def test_invalid_gripper_raises(kwargs):
    with pytest.raises(ValueError, match="Gripper"):
        Gripper(**kwargs)


def test_sealed_radius_is_the_least_reach_of_a_spoke():
    gripper = Gripper()
    layout = pad_layout(gripper)
    full = np.ones(layout.n_vertices, bool)
    assert float(sealed_radius(full, gripper)) == pytest.approx(gripper.vacuum_radius)
    # One spoke off the surface from its 4th ring on: the ring closes at the 3rd ring's arc.
    cut = full.copy()
    cut[vertex_index(np.array(5), np.arange(4, layout.n_rings + 1), layout.n_rings)] = False
    assert float(sealed_radius(cut, gripper)) == pytest.approx(layout.ring_arcs[2])
    # A gap that reopens further out does not count: contact must reach out without a break.
    gap = full.copy()
    gap[vertex_index(np.array(9), np.array(2), layout.n_rings)] = False
    assert float(sealed_radius(gap, gripper)) == pytest.approx(layout.ring_arcs[0])
    # Off the surface outside Reg.V only: a full seal. The centre off it: none.
    outer = full.copy()
    outer[vertex_index(np.array(0), np.array(layout.n_rings), layout.n_rings)] = False
    assert float(sealed_radius(outer, gripper)) == pytest.approx(gripper.vacuum_radius)
    centre = full.copy()
    centre[0] = False
    assert float(sealed_radius(centre, gripper)) == 0.0

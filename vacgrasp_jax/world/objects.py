"""The embedded default object set: procedural, watertight meshes that need no downloaded files.

Seventeen objects of 6–25 cm, in metres, spanning the three NSVR clutter-complexity classes of paper
eq. (14) / Table I. Each lies with its base on z = 0, its bounding box centred in xy, and outward
normals. Triangles are near-uniform, with every edge at most `MAX_EDGE` (6 mm) and most edges
4–6 mm, so each is small against the 25 mm pad and contact resolution does not depend on which
object is grasped.

Three boolean-free constructions cover the set (shapely is not installed, so nothing here
triangulates general polygons):
  * `_revolve`: a profile (r, z) swept about z, with ring point counts proportional to the radius
    and hexagonal discs on flat ends, so triangles stay near-equilateral from the axis to the rim;
  * `_lattice_prism`: an extrusion of a polygon that is a union of equilateral triangles (the star),
    its caps cut into a regular triangular lattice;
  * `_rectilinear_prism`: an extrusion of a union of axis-aligned rectangles, meshed on a grid.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import trimesh

from vacgrasp_jax.types import Mesh
from vacgrasp_jax.world.meshes import mesh_from_arrays

__all__ = ["MAX_EDGE", "OBJECT_NAMES", "default_objects", "embedded_mesh", "make_object"]

MAX_EDGE = 0.006
# Point spacing of the constructions [m]; below MAX_EDGE so that few diagonals need a split.
_SPACING = 0.0055
# Rows of near-equilateral triangles are √3/2 of the point spacing apart.
_ROW = _SPACING * math.sqrt(3.0) / 2.0
# Grid spacing of rectilinear prisms: a cell's diagonal stays within MAX_EDGE.
_GRID = MAX_EDGE / math.sqrt(2.0)
# How sharply a flat disc's hexagonal rings round off into the rim circle (see `_disc_ring`).
_DISC_BLEND = 4.0


# -------------------------------------------------------------------------------------------------
# Constructions.


def _resample(points: np.ndarray, step: float, closed: bool = False) -> np.ndarray:
    """Polyline (n, d) with every segment split into equal pieces no longer than `step`.

    Corners are kept exactly; a closed polyline's last point is not repeated.
    """
    points = np.asarray(points, dtype=np.float64)
    ends = np.roll(points, -1, axis=0) if closed else points[1:]
    starts = points if closed else points[:-1]
    out = []
    for start, end in zip(starts, ends, strict=True):
        n = max(1, math.ceil(np.linalg.norm(end - start) / step))
        out.append(start + (end - start) * (np.arange(n) / n)[:, None])
    if not closed:
        out.append(points[-1:])
    return np.concatenate(out)


def _strip(
    ring_a: np.ndarray, ring_b: np.ndarray, offset_a: int, offset_b: int
) -> list[tuple[int, int, int]]:
    """Triangles joining two closed rings of points (n_a, 3), (n_b, 3), both counter-clockwise.

    Starts from the point of b nearest a's first point, then walks both rings at once, always
    closing the triangle with the shorter new diagonal. A one-point ring (a pole) gives a fan.
    Every triangle is (a, a', b) or (a, b', b), so the winding is consistent.
    """
    n_a, n_b = len(ring_a), len(ring_b)
    start = int(np.argmin(np.linalg.norm(ring_b - ring_a[0], axis=1)))

    def a(i: int) -> int:
        return offset_a + i % n_a

    def b(j: int) -> int:
        return offset_b + (start + j) % n_b

    faces = []
    i = j = 0
    while i < n_a or j < n_b:
        if j == n_b:
            advance_a = True
        elif i == n_a:
            advance_a = False
        else:
            diagonal_a = np.linalg.norm(ring_a[(i + 1) % n_a] - ring_b[(start + j) % n_b])
            diagonal_b = np.linalg.norm(ring_a[i % n_a] - ring_b[(start + j + 1) % n_b])
            advance_a = diagonal_a <= diagonal_b
        if advance_a:
            faces.append((a(i), a(i + 1), b(j)))
            i += 1
        else:
            faces.append((a(i), b(j + 1), b(j)))
            j += 1
    return faces


def _loft(rings: list[np.ndarray], closed: bool) -> trimesh.Trimesh:
    """Closed surface through a sequence of rings of points (n_i, 3).

    An open sequence must start and end with one-point rings (poles); a closed sequence also joins
    the last ring to the first (a torus-like surface).
    """
    offsets = np.concatenate([[0], np.cumsum([len(ring) for ring in rings])])
    pairs = [(k, k + 1) for k in range(len(rings) - 1)]
    if closed:
        pairs.append((len(rings) - 1, 0))
    faces = []
    for k, m in pairs:
        faces.extend(_strip(rings[k], rings[m], int(offsets[k]), int(offsets[m])))
    faces = np.asarray(faces, dtype=np.int64)
    # Fans around poles repeat the pole's index; those triangles have no area.
    keep = (
        (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    )
    return _finish(np.concatenate(rings), faces[keep])


def _revolve(profile: list[tuple[float, float]], closed: bool = False) -> trimesh.Trimesh:
    """Solid of revolution about z of a profile of (r, z) corners [m].

    An open profile must start and end on the axis (r = 0); a closed one is a loop (ring, tube).
    """
    samples = _resample(np.asarray(profile), _ROW, closed=closed)
    disc_k, disc_n = _disc_rings(samples, closed)
    rings = []
    count, phase = 0, 0.0
    for index, (r, z) in enumerate(samples):
        if r < 1e-12:
            rings.append(np.array([[0.0, 0.0, z]]))
            count, phase = 0, 0.0
            continue
        if disc_k[index]:
            rings.append(_disc_ring(disc_k[index], disc_n[index], r, z))
            count, phase = len(rings[-1]), 0.0
            continue
        # Point counts change in steps of six with sextant boundaries aligned, and rings of equal
        # count are staggered by half a step, so a diagonal spans about half a step.
        n = _ring_count(count, 2.0 * math.pi * r / _SPACING)
        phase = (phase + 0.5) % (n / 6) if n == count else phase * n / max(count, 1)
        count = n
        angle = 2.0 * math.pi * (np.arange(n) + phase) / n
        rings.append(np.column_stack([r * np.cos(angle), r * np.sin(angle), np.full(n, z)]))
    return _loft(rings, closed=closed)


def _ring_count(previous: int, needed: float) -> int:
    """Points on the next ring: `previous` ± a multiple of six, at least `needed` (and >= 6)."""
    if previous == 0:
        return 6 * max(1, math.ceil(needed / 6.0))
    if previous >= needed:
        return max(6, previous - 6 * math.floor((previous - needed) / 6.0))
    return previous + 6 * math.ceil((needed - previous) / 6.0)


def _disc_rings(samples: np.ndarray, closed: bool) -> tuple[np.ndarray, np.ndarray]:
    """Ring number k (1 next to the pole) of each profile sample on a flat disc at an end of an
    open profile, and that disc's number of rings; 0 for samples elsewhere."""
    disc_k = np.zeros(len(samples), int)
    disc_n = np.zeros(len(samples), int)
    if closed:
        return disc_k, disc_n
    for order in (np.arange(len(samples)), np.arange(len(samples))[::-1]):
        pole = samples[order[0]]
        run = 1
        while run < len(order) and abs(samples[order[run], 1] - pole[1]) < 1e-12:
            run += 1
        if pole[0] < 1e-12 and run > 1:
            disc_k[order[1:run]] = np.arange(1, run)
            disc_n[order[1:run]] = run - 1
    return disc_k, disc_n


def _disc_ring(k: int, n_rings: int, r: float, z: float) -> np.ndarray:
    """Ring k of a flat disc of n_rings rings: (6k, 3) points, counter-clockwise.

    Concentric circles of 6k points are not an equilateral lattice: the points line up along six
    spokes into 1:1 rectangles whose diagonals are √2 steps long. Concentric hexagons are one, so
    the rings are hexagons of their circle's area that round off into the rim circle only over the
    last few rings.
    """
    t = np.arange(6 * k) / (6 * k)
    circle = r * np.column_stack([np.cos(2.0 * math.pi * t), np.sin(2.0 * math.pi * t)])
    corner_radius = r * math.sqrt(2.0 * math.pi / (3.0 * math.sqrt(3.0)))
    corner_angles = np.arange(7) * math.pi / 3.0
    corners = corner_radius * np.column_stack([np.cos(corner_angles), np.sin(corner_angles)])
    side, step = np.divmod(np.arange(6 * k), k)
    hexagon = corners[side] + (corners[side + 1] - corners[side]) * (step / k)[:, None]
    weight = (k / n_rings) ** _DISC_BLEND
    xy = (1.0 - weight) * hexagon + weight * circle
    return np.column_stack([xy, np.full(len(t), z)])


def _lattice_prism(triangles: np.ndarray, n_split: int, height: float) -> trimesh.Trimesh:
    """Extrusion along z of a polygon given as counter-clockwise triangles (m, 3, 2) [m].

    Each triangle is cut into n_split² similar ones (a regular lattice when the triangles are
    equilateral); the side walls are rows of quads on the outline's lattice points.
    """
    i, j = np.meshgrid(np.arange(n_split + 1), np.arange(n_split + 1), indexing="ij")
    inside = i + j <= n_split
    i, j = i[inside], j[inside]
    index = -np.ones((n_split + 1, n_split + 1), int)
    index[i, j] = np.arange(len(i))
    # Lattice point (i, j) of a triangle (p, q, s) is p + (i (q − p) + j (s − p)) / n_split.
    cells = []
    for a in range(n_split):
        for b in range(n_split - a):
            cells.append((index[a, b], index[a + 1, b], index[a, b + 1]))
            if a + b + 1 < n_split:
                cells.append((index[a + 1, b], index[a + 1, b + 1], index[a, b + 1]))
    cells = np.asarray(cells)
    p, q, s = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    points = (
        p[:, None]
        + (i[None, :, None] * (q - p)[:, None] + j[None, :, None] * (s - p)[:, None]) / n_split
    )
    cap = trimesh.Trimesh(
        np.column_stack([points.reshape(-1, 2), np.zeros(points.size // 2)]),
        (cells[None] + len(i) * np.arange(len(triangles))[:, None, None]).reshape(-1, 3),
        process=False,
    )
    cap.merge_vertices()
    cap_vertices, cap_faces = np.asarray(cap.vertices), np.asarray(cap.faces)

    # Outline edges are the directed cap edges whose reverse is not a cap edge.
    edges = np.concatenate([cap_faces[:, [0, 1]], cap_faces[:, [1, 2]], cap_faces[:, [2, 0]]])
    reverse = {(int(u), int(v)) for v, u in edges}
    outline = np.array([e for e in edges if (int(e[0]), int(e[1])) not in reverse])

    # Quads as tall as their diagonal allows: fewer, squarer wall triangles.
    spacing = np.linalg.norm(
        cap_vertices[outline[:, 1]] - cap_vertices[outline[:, 0]], axis=1
    ).max()
    n_levels = max(1, math.ceil(height / math.sqrt(MAX_EDGE**2 - spacing**2)))
    levels = np.linspace(0.0, height, n_levels + 1)
    n_cap = len(cap_vertices)
    vertices = np.concatenate(
        [np.column_stack([cap_vertices[:, :2], np.full(n_cap, z)]) for z in levels]
    )
    bottom = cap_faces[:, ::-1]
    top = cap_faces + n_levels * n_cap
    walls = []
    for level in range(n_levels):
        u, v = outline[:, 0] + level * n_cap, outline[:, 1] + level * n_cap
        # Counter-clockwise outline: (u, v, v↑) faces outward.
        walls += [np.column_stack([u, v, v + n_cap]), np.column_stack([u, v + n_cap, u + n_cap])]
    return _finish(vertices, np.concatenate([bottom, top, *walls]))


def _rectilinear_prism(
    rectangles: list[tuple[float, float, float, float]], height: float
) -> trimesh.Trimesh:
    """Extrusion along z of a union of axis-aligned rectangles (x0, y0, x1, y1) [m].

    The solid is a block of grid cells whose lines include every rectangle edge; its surface is the
    set of cell faces between an inside and an outside cell, each split into two right triangles.
    """

    def axis(values: list[float]) -> np.ndarray:
        knots = np.unique(np.round(values, 12))
        return _resample(knots[:, None], _GRID)[:, 0]

    xs = axis([v for r in rectangles for v in (r[0], r[2])])
    ys = axis([v for r in rectangles for v in (r[1], r[3])])
    zs = axis([0.0, height])
    cx, cy = 0.5 * (xs[1:] + xs[:-1]), 0.5 * (ys[1:] + ys[:-1])
    inside_xy = np.zeros((len(cx), len(cy)), bool)
    for x0, y0, x1, y1 in rectangles:
        inside_xy |= ((cx > x0) & (cx < x1))[:, None] & ((cy > y0) & (cy < y1))[None, :]
    inside = np.pad(np.repeat(inside_xy[:, :, None], len(zs) - 1, axis=2), 1)
    # Padded cell i spans grid[i]..grid[i + 1] (the outer padding cells are empty slabs).
    grids = [np.concatenate([[v[0]], v, [v[-1]]]) for v in (xs, ys, zs)]

    quads = []
    for ax in range(3):
        lo = np.take(inside, np.arange(inside.shape[ax] - 1), axis=ax)
        hi = np.take(inside, np.arange(1, inside.shape[ax]), axis=ax)
        # (u, v, ax) is a cyclic, right-handed order: u → v counter-clockwise faces +ax.
        u, v = (ax + 1) % 3, (ax + 2) % 3
        for facing_up, mask in ((True, lo & ~hi), (False, hi & ~lo)):
            idx = np.argwhere(mask)
            corners = np.zeros((len(idx), 4, 3))
            corners[:, :, ax] = grids[ax][idx[:, ax] + 1][:, None]
            u0, u1 = grids[u][idx[:, u]], grids[u][idx[:, u] + 1]
            v0, v1 = grids[v][idx[:, v]], grids[v][idx[:, v] + 1]
            corners[:, :, u] = np.stack([u0, u1, u1, u0], axis=1)
            corners[:, :, v] = np.stack([v0, v0, v1, v1], axis=1)
            quads.append(corners if facing_up else corners[:, ::-1])
    quads = np.concatenate(quads)
    triangles = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    mesh = trimesh.Trimesh(
        triangles.reshape(-1, 3), np.arange(3 * len(triangles)).reshape(-1, 3), process=False
    )
    mesh.merge_vertices()
    return _finish(np.asarray(mesh.vertices), np.asarray(mesh.faces))


def _finish(vertices: np.ndarray, faces: np.ndarray) -> trimesh.Trimesh:
    """Outward winding, every edge <= MAX_EDGE, base on z = 0, bounding box centred in xy."""
    faces = np.asarray(faces, dtype=np.int64)
    t = vertices[faces]
    if np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() < 0:
        faces = faces[:, ::-1]
    # Splits only the few edges the constructions leave over MAX_EDGE, sharing midpoints, so the
    # mesh stays watertight.
    vertices, faces = trimesh.remesh.subdivide_to_size(vertices, faces, max_edge=MAX_EDGE)
    low, high = vertices.min(axis=0), vertices.max(axis=0)
    vertices = vertices - np.array([0.5 * (low[0] + high[0]), 0.5 * (low[1] + high[1]), low[2]])
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    mesh.merge_vertices()
    return mesh


def _lay_down(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Turn an object standing along z onto its side (axis along y), base back on z = 0."""
    mesh.apply_transform(trimesh.transformations.rotation_matrix(math.pi / 2, [1.0, 0.0, 0.0]))
    return _finish(np.asarray(mesh.vertices), np.asarray(mesh.faces))


def _arc(
    center: tuple[float, float], radius: float, start: float, stop: float, n: int
) -> list[tuple[float, float]]:
    """n + 1 points (r, z) on a circular arc from angle `start` to `stop` [rad]."""
    angles = np.linspace(start, stop, n + 1)
    return [(center[0] + radius * math.cos(a), center[1] + radius * math.sin(a)) for a in angles]


# -------------------------------------------------------------------------------------------------
# The objects (all dimensions in metres).


def _cube() -> trimesh.Trimesh:
    return _rectilinear_prism([(0.0, 0.0, 0.06, 0.06)], 0.06)


def _box() -> trimesh.Trimesh:
    return _rectilinear_prism([(0.0, 0.0, 0.05, 0.10)], 0.15)


def _sphere() -> trimesh.Trimesh:
    return _revolve(_arc((0.0, 0.04), 0.04, -math.pi / 2, math.pi / 2, 24))


def _can() -> trimesh.Trimesh:
    return _revolve([(0.0, 0.0), (0.033, 0.0), (0.033, 0.10), (0.0, 0.10)])


def _capsule() -> trimesh.Trimesh:
    r, length = 0.025, 0.07
    bottom = _arc((0.0, r), r, -math.pi / 2, 0.0, 12)
    top = _arc((0.0, r + length), r, 0.0, math.pi / 2, 12)
    return _lay_down(_revolve(bottom + top))


def _cone() -> trimesh.Trimesh:
    return _revolve([(0.0, 0.0), (0.04, 0.0), (0.0, 0.08)])


def _bottle() -> trimesh.Trimesh:
    # Body r 3.5 cm, a quarter-ellipse shoulder down to the neck (r 1.3 cm), a lip at the top.
    shoulder = [
        (0.013 + 0.022 * math.cos(a), 0.13 + 0.04 * math.sin(a))
        for a in np.linspace(0.0, math.pi / 2, 13)
    ]
    return _revolve(
        [
            (0.0, 0.0),
            (0.035, 0.0),
            *shoulder,
            (0.013, 0.19),
            (0.015, 0.19),
            (0.015, 0.20),
            (0.0, 0.20),
        ]
    )


def _cup() -> trimesh.Trimesh:
    # U profile: 4 mm wall, 6 mm floor, open at the top (concave).
    return _revolve(
        [(0.0, 0.0), (0.04, 0.0), (0.04, 0.09), (0.036, 0.09), (0.036, 0.006), (0.0, 0.006)]
    )


def _bowl() -> trimesh.Trimesh:
    # A flat foot, then a 4 mm spherical shell (outer radius 8.5 cm) up to a rim at r ≈ 8 cm.
    outer = _arc((0.0, 0.085), 0.085, -math.pi / 2 + 0.36, -0.36, 16)
    inner = _arc((0.0, 0.085), 0.081, -0.36, -math.pi / 2, 16)
    return _revolve([(0.0, 0.0), (outer[0][0], 0.0), *outer, *inner[:-1], (0.0, inner[-1][1])])


def _torus() -> trimesh.Trimesh:
    return _revolve(_arc((0.05, 0.012), 0.012, -math.pi, math.pi, 24)[:-1], closed=True)


def _plate() -> trimesh.Trimesh:
    return _revolve([(0.0, 0.0), (0.10, 0.0), (0.10, 0.01), (0.0, 0.01)])


def _tube() -> trimesh.Trimesh:
    # 3 mm wall, lying on its side.
    loop = [(0.017, 0.0), (0.02, 0.0), (0.02, 0.15), (0.017, 0.15)]
    return _lay_down(_revolve(loop, closed=True))


def _flat_bar() -> trimesh.Trimesh:
    return _rectilinear_prism([(0.0, 0.0, 0.20, 0.04)], 0.015)


def _ruler() -> trimesh.Trimesh:
    return _rectilinear_prism([(0.0, 0.0, 0.25, 0.03)], 0.004)


def _l_bracket() -> trimesh.Trimesh:
    return _rectilinear_prism([(0.0, 0.0, 0.10, 0.02), (0.0, 0.0, 0.02, 0.08)], 0.04)


def _cross() -> trimesh.Trimesh:
    return _rectilinear_prism([(-0.06, -0.015, 0.06, 0.015), (-0.015, -0.06, 0.015, 0.06)], 0.03)


def _star() -> trimesh.Trimesh:
    # Regular hexagram (tips at 5.2 cm): a hexagon of 3 cm sides and six equilateral tips, i.e.
    # twelve equilateral triangles. Adversarial: sharp tips and reflex corners under the pad.
    side = 0.03
    valley = side * np.column_stack(
        [np.cos(np.pi / 6 + np.arange(6) * np.pi / 3), np.sin(np.pi / 6 + np.arange(6) * np.pi / 3)]
    )
    tips = (
        math.sqrt(3.0)
        * side
        * np.column_stack([np.cos(np.arange(6) * np.pi / 3), np.sin(np.arange(6) * np.pi / 3)])
    )
    triangles = []
    for k in range(6):
        here, before = valley[k], valley[k - 1]
        triangles.append((np.zeros(2), before, here))
        triangles.append((before, tips[k], here))
    return _lattice_prism(np.asarray(triangles), math.ceil(side / _SPACING), 0.025)


_BUILDERS = {
    "cube": _cube,
    "box": _box,
    "sphere": _sphere,
    "can": _can,
    "capsule": _capsule,
    "cone": _cone,
    "bottle": _bottle,
    "torus": _torus,
    "flat_bar": _flat_bar,
    "l_bracket": _l_bracket,
    "cross": _cross,
    "star": _star,
    "cup": _cup,
    "bowl": _bowl,
    "plate": _plate,
    "tube": _tube,
    "ruler": _ruler,
}

OBJECT_NAMES: tuple[str, ...] = tuple(_BUILDERS)


def make_object(name: str) -> trimesh.Trimesh:
    """A fresh watertight mesh of the named default object [m], base on z = 0, centred in xy.

    Raises:
      KeyError: `name` is not in `OBJECT_NAMES`.
    """
    if name not in _BUILDERS:
        raise KeyError(f"unknown object {name!r}; known: {', '.join(OBJECT_NAMES)}")
    return _BUILDERS[name]()


def embedded_mesh(name: str) -> tuple[trimesh.Trimesh, Mesh]:
    """One embedded object built alone (faster than the whole default set), as a trimesh and as
    the `Mesh` `default_objects` holds.

    Raises:
      KeyError: `name` is not in `OBJECT_NAMES`.
    """
    tm = make_object(name)
    # Coarse (2k–8k faces, at most 435 clusters): the default list sizes, one program per face
    # bucket for all of them, as before budgets were measured where quality is computed.
    return tm, mesh_from_arrays(tm.vertices, tm.faces, units="m", name=name, budget=False)


@functools.lru_cache(maxsize=1)
def _default_meshes() -> tuple[tuple[str, Mesh], ...]:
    return tuple((name, embedded_mesh(name)[1]) for name in OBJECT_NAMES)


def default_objects() -> dict[str, Mesh]:
    """The default object set as validated `Mesh`es, in `OBJECT_NAMES` order.

    Built once per process (`functools.lru_cache`); each call returns a new dict of the same
    immutable `Mesh`es, so callers may edit their dict freely.
    """
    return dict(_default_meshes())

"""Mesh input: loading, validation, units, size buckets, bounding spheres and NSVR.

Every mesh enters the pipeline through `mesh_from_arrays` (directly, or via `load_mesh` /
`load_folder`), which validates it on the host and returns a `Mesh` of fixed-shape float32 arrays in
metres. Faces are padded to a power-of-two size bucket so that meshes of similar size share one jit
compile; the padding is masked by `Mesh.valid` and has negative bounding-sphere radii so that
culling drops it.

The host-side helpers (`surface_area`, `volume`, `nsvr`, ...) work on the valid faces of a `Mesh` in
float64 NumPy; `nsvr` is the clutter-complexity measure of paper eq. (14).
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import trimesh

from vacgrasp_jax.errors import VacgraspError
from vacgrasp_jax.types import CLUSTER_SIZE, DEFAULT_LIMITS, Mesh

__all__ = [
    "MESH_SUFFIXES",
    "MeshError",
    "MeshWarning",
    "bucket_size",
    "load_folder",
    "load_mesh",
    "load_trimesh",
    "mesh_files",
    "mesh_extent",
    "mesh_from_arrays",
    "nsvr",
    "nsvr_class",
    "surface_area",
    "to_trimesh",
    "volume",
]

UNIT_SCALE = {"m": 1.0, "mm": 1e-3}
_UNIT_WORDS = {"m": "metres", "mm": "millimetres"}
# Plausible largest bounding-box extent of a graspable object [m]; outside it the declared unit is
# almost surely wrong (DESIGN.md 2: an implausible size is an error, not a guess).
MIN_EXTENT = 0.005
MAX_EXTENT = 5.0
# NSVR class boundaries (paper Table I): Basic < 2.6 <= Typical < 3.5 <= Complex.
NSVR_TYPICAL = 2.6
NSVR_COMPLEX = 3.5
MIN_BUCKET = 1024

# File suffixes `load_folder` treats as meshes (trimesh's mesh readers, less point clouds).
MESH_SUFFIXES = frozenset(
    f".{fmt}" for fmt in trimesh.exchange.load.mesh_formats() if fmt not in ("xyz", "stl_ascii")
)
# YCB object folders, in order of preference.
YCB_CANDIDATES = (
    "google_16k/nontextured.stl",
    "google_16k/textured.obj",
    "tsdf/nontextured.stl",
)


class MeshError(VacgraspError, ValueError):
    """A mesh (file or arrays) that cannot be used; the message names the source and the problem."""


class MeshWarning(UserWarning):
    """A mesh that is usable but suspect (not watertight, skipped while loading a folder)."""


def bucket_size(n: int) -> int:
    """Padded face count for `n` faces: max(1024, the next power of two >= n)."""
    n = int(n)
    if n < 0:
        raise ValueError(f"bucket_size: n must be >= 0, got {n}")
    return max(MIN_BUCKET, 1 << max(n - 1, 0).bit_length())


def mesh_from_arrays(
    vertices: np.ndarray,
    faces: np.ndarray,
    units: str = "m",
    name: str = "<arrays>",
    budget: bool = True,
) -> Mesh:
    """Validate a vertex/face mesh and pack it into a padded `Mesh` [m].

    Args:
      vertices: (n_vertices, 3) positions in `units`.
      faces: (n_faces, 3) integer vertex indices.
      units: "m" or "mm"; millimetre meshes are scaled by 1e-3.
      name: source named in error and warning messages.
      budget: True: the projection's list sizes are measured where quality is first computed
        (`sim.budget.measured`, ~0.1 s a mesh after a first compile, and a compile of the kernel
        per budget); False: the mesh uses `types.DEFAULT_LIMITS`, never measured (one program
        for every such mesh of a face bucket).

    Returns:
      `Mesh` with `bucket_size(n_kept)` faces; zero-area faces are dropped.

    Raises:
      MeshError: empty, non-finite, out-of-range indices, only degenerate faces, or a size
        implausible for `units` (the message suggests the other unit).

    Warns:
      MeshWarning: the mesh is not watertight (it is still returned).
    """
    vertices, faces = _validate(vertices, faces, units, name)
    mesh = _pack(vertices[faces])
    return mesh if budget else mesh.replace(budget=DEFAULT_LIMITS)


def load_mesh(path: str | Path, units: str = "m", budget: bool = True) -> Mesh:
    """Load any mesh file trimesh reads (obj, stl, ply, off, glb, ...) into a `Mesh` [m].

    A scene with several geometries is concatenated with its transforms applied.

    Args:
      path: mesh file.
      units: "m" or "mm", the unit of the file's coordinates.
      budget: as for `mesh_from_arrays`.

    Raises:
      MeshError: missing or unreadable file, a file with no triangle mesh in it, or any failure of
        `mesh_from_arrays`'s validation.
    """
    vertices, faces = _read_arrays(Path(path))
    return mesh_from_arrays(vertices, faces, units=units, name=str(path), budget=budget)


def load_trimesh(path: str | Path, units: str = "m") -> trimesh.Trimesh:
    """Read and validate a mesh file as `load_mesh` does, as a `trimesh.Trimesh` [m].

    The same checks, units and clean-up (degenerate faces dropped, inside-out meshes turned), in
    float64 and without `load_mesh`'s padding and face clustering (which only the JAX kernels
    need): for host-side uses such as physics.

    Raises:
      MeshError: as `load_mesh`.
    """
    vertices, faces = _validate(*_read_arrays(Path(path)), units, str(path))
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    mesh.remove_unreferenced_vertices()
    return mesh


def mesh_files(path: str | Path) -> dict[str, Path]:
    """name -> mesh file of a folder in `load_folder`'s layouts, sorted by name.

    Raises:
      MeshError: the folder does not exist, holds no mesh files, or two files share a name.
    """
    folder = Path(path)
    if not folder.is_dir():
        raise MeshError(f"{folder}: folder not found")
    files = _find_mesh_files(folder)
    if not files:
        raise MeshError(
            f"{folder}: no mesh files (flat <name>.{{obj,stl,ply,...}} or YCB "
            "<name>/google_16k/nontextured.stl)"
        )
    return dict(sorted(files.items()))


def load_folder(
    path: str | Path, units: str = "m", on_error: str = "raise", budget: bool = True
) -> dict[str, Mesh]:
    """Load every mesh in a folder, ordered by name.

    Two layouts are recognised (and may be mixed):
      flat: `<path>/<name>.<ext>` for any mesh suffix in `MESH_SUFFIXES`; other files (README.md,
        manifest.csv, LICENSE*, ...) are ignored;
      YCB: `<path>/<name>/google_16k/nontextured.stl`, else `<name>/google_16k/textured.obj`, else
        `<name>/tsdf/nontextured.stl`.

    Args:
      path: the folder.
      units: "m" or "mm", applied to every file.
      on_error: "raise" re-raises the first file's MeshError; "skip" warns (MeshWarning naming the
        file) and goes on.
      budget: as for `load_mesh`.

    Returns:
      name -> `Mesh`, sorted by name.

    Raises:
      MeshError: the folder does not exist, holds no mesh files, two files share a name, none of
        them loaded, or (on_error="raise") a file failed.
    """
    if on_error not in ("raise", "skip"):
        raise ValueError(f"load_folder: on_error must be 'raise' or 'skip', got {on_error!r}")
    folder = Path(path)
    files = mesh_files(folder)
    meshes = {}
    for name, file in sorted(files.items()):
        try:
            meshes[name] = load_mesh(file, units=units, budget=budget)
        except MeshError as error:
            if on_error == "raise":
                raise
            warnings.warn(f"skipped {file}: {error}", MeshWarning, stacklevel=2)
    if not meshes:
        raise MeshError(f"{folder}: none of its {len(files)} mesh files could be loaded")
    return meshes


def pose_mesh(mesh: Mesh, pose: jax.Array) -> Mesh:
    """`mesh` moved by a similarity transform: p ↦ A p + t with `pose` = [[A, t], [0, 1]] and
    A = s R (R a rotation, s > 0 a uniform scale). Traceable; the face order (clusters) is kept.

    Args:
      mesh: the object in its own frame [m].
      pose: (4, 4) object-to-world transform, rotation times uniform scale in its top-left block.
    """
    pose = jnp.asarray(pose, mesh.triangles.dtype)
    a, t = pose[:3, :3], pose[:3, 3]
    scale = jnp.linalg.norm(a[:, 0])
    move = lambda x: x @ a.T + t  # noqa: E731
    return Mesh(
        triangles=jnp.where(mesh.valid[:, None, None], move(mesh.triangles), 0.0),
        valid=mesh.valid,
        centers=move(mesh.centers),
        radii=jnp.where(mesh.radii >= 0, mesh.radii * scale, mesh.radii),
        cluster_centers=move(mesh.cluster_centers),
        cluster_radii=jnp.where(
            mesh.cluster_radii >= 0, mesh.cluster_radii * scale, mesh.cluster_radii
        ),
        budget=mesh.budget,
    )


def to_trimesh(mesh: Mesh) -> trimesh.Trimesh:
    """The valid faces of `mesh` as a `trimesh.Trimesh` with coincident vertices merged [m]."""
    triangles = _valid_triangles(mesh)
    faces = np.arange(3 * len(triangles)).reshape(-1, 3)
    result = trimesh.Trimesh(triangles.reshape(-1, 3), faces, process=False)
    result.merge_vertices()
    return result


def surface_area(mesh: Mesh) -> float:
    """Total area of the valid faces [m²]."""
    t = _valid_triangles(mesh)
    return float(0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1).sum())


def volume(mesh: Mesh) -> float:
    """Enclosed volume [m³]: |Σ signed tetrahedron volumes| against the origin (closed meshes)."""
    t = _valid_triangles(mesh)
    return float(abs(np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum()) / 6.0)


def nsvr(mesh: Mesh) -> float:
    """Normalised surface-to-volume ratio √A / ∛V (paper eq. 14), unit-free; inf for zero volume."""
    v = volume(mesh)
    if v <= 0.0:
        return math.inf
    return math.sqrt(surface_area(mesh)) / math.cbrt(v)


def nsvr_class(value: float) -> str:
    """Clutter-complexity class of an NSVR value (Table I): "Basic", "Typical" or "Complex"."""
    if math.isnan(value):
        raise ValueError("nsvr_class: NSVR is NaN")
    if value < NSVR_TYPICAL:
        return "Basic"
    if value < NSVR_COMPLEX:
        return "Typical"
    return "Complex"


def mesh_extent(mesh: Mesh) -> np.ndarray:
    """(3,) axis-aligned bounding-box size of the valid faces [m]."""
    points = _valid_triangles(mesh).reshape(-1, 3)
    return points.max(axis=0) - points.min(axis=0)


# -------------------------------------------------------------------------------------------------
# Host-side internals.


def _validate(
    vertices: np.ndarray, faces: np.ndarray, units: str, name: str
) -> tuple[np.ndarray, np.ndarray]:
    """Checks and cleans one mesh; returns (vertices [m] float64, non-degenerate faces int64)."""
    if units not in UNIT_SCALE:
        raise MeshError(f"{name}: units must be 'm' or 'mm', got {units!r}")
    try:
        vertices = np.asarray(vertices, dtype=np.float64)
        faces_raw = np.asarray(faces)
    except (TypeError, ValueError) as error:
        problem = str(error).replace("\n", " ")
        raise MeshError(f"{name}: vertices/faces are not numeric arrays ({problem})") from None
    if vertices.size == 0 or faces_raw.size == 0:
        raise MeshError(f"{name}: empty mesh ({len(vertices)} vertices, {len(faces_raw)} faces)")
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise MeshError(f"{name}: vertices must have shape (n, 3), got {vertices.shape}")
    if faces_raw.ndim != 2 or faces_raw.shape[1] != 3:
        raise MeshError(f"{name}: faces must have shape (n, 3) (triangles), got {faces_raw.shape}")
    if not np.issubdtype(faces_raw.dtype, np.integer):
        if not np.all(np.isfinite(faces_raw)) or np.any(faces_raw != np.round(faces_raw)):
            raise MeshError(f"{name}: face indices are not integers")
    faces = faces_raw.astype(np.int64)
    bad = ~np.isfinite(vertices).all(axis=1)
    if bad.any():
        raise MeshError(f"{name}: {int(bad.sum())} vertices have NaN or infinite coordinates")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise MeshError(
            f"{name}: face indices out of range [0, {len(vertices)}) "
            f"(min {faces.min()}, max {faces.max()})"
        )

    vertices = vertices * UNIT_SCALE[units]
    used = vertices[np.unique(faces)]
    extent = float((used.max(axis=0) - used.min(axis=0)).max())
    if not MIN_EXTENT <= extent <= MAX_EXTENT:
        raise MeshError(f"{name}: {_size_problem(extent, units)}")

    triangles = vertices[faces]
    areas = 0.5 * np.linalg.norm(
        np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0]), axis=1
    )
    # Zero area up to round-off at the mesh's own scale; such faces carry no contact and would only
    # give undefined normals downstream.
    good = areas > 1e-12 * extent**2
    if not good.any():
        raise MeshError(f"{name}: all {len(faces)} faces are degenerate (zero area)")
    faces = faces[good]

    check = trimesh.Trimesh(vertices, faces, process=False)
    check.merge_vertices()
    if not check.is_watertight:
        warnings.warn(
            f"{name}: mesh is not watertight (open boundary or non-manifold edges); "
            "volume and NSVR are unreliable",
            MeshWarning,
            stacklevel=3,
        )
    elif check.volume < 0:
        # Closed but wound inwards: the projection casts rays only against faces turned towards
        # them, so an inside-out mesh would never be touched. Turn it the right way out.
        faces = faces[:, ::-1]
    return vertices, faces


def _size_problem(extent: float, units: str) -> str:
    """The message for a largest extent [m] outside [MIN_EXTENT, MAX_EXTENT], with a unit hint."""
    problem = (
        f"largest extent {extent:.4g} m is implausible for units={units!r} "
        f"(expected {MIN_EXTENT}..{MAX_EXTENT} m)"
    )
    raw = extent / UNIT_SCALE[units]
    for other, scale in UNIT_SCALE.items():
        if other != units and MIN_EXTENT <= raw * scale <= MAX_EXTENT:
            return f"{problem}; pass units={other!r} if the file is in {_UNIT_WORDS[other]}"
    return problem


def _read_arrays(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and faces of all triangle meshes in a file (scenes concatenated, transformed)."""
    if not path.is_file():
        raise MeshError(f"{path}: file not found")
    try:
        loaded = trimesh.load(path, process=False)
    except Exception as error:  # trimesh's readers raise anything from ValueError to struct.error
        raise MeshError(
            f"{path}: could not read mesh file ({type(error).__name__}: {error})"
        ) from None
    if isinstance(loaded, trimesh.Scene):
        geometries = list(loaded.dump(concatenate=False))
    else:
        geometries = [loaded]
    meshes = [g for g in geometries if isinstance(g, trimesh.Trimesh) and len(g.faces)]
    if not meshes:
        kinds = sorted({type(g).__name__ for g in geometries})
        found = f" (found {', '.join(kinds)})" if kinds else ""
        raise MeshError(f"{path}: no triangle mesh in file{found}")
    vertices, faces, offset = [], [], 0
    for mesh in meshes:
        vertices.append(np.asarray(mesh.vertices, dtype=np.float64))
        faces.append(np.asarray(mesh.faces, dtype=np.int64) + offset)
        offset += len(mesh.vertices)
    return np.concatenate(vertices), np.concatenate(faces)


def _find_mesh_files(folder: Path) -> dict[str, Path]:
    """name -> file for the flat and YCB layouts; raises MeshError on duplicate names."""
    files: dict[str, Path] = {}

    def add(name: str, file: Path) -> None:
        if name in files:
            raise MeshError(f"{folder}: two meshes are named {name!r} ({files[name]}, {file})")
        files[name] = file

    for entry in sorted(folder.iterdir()):
        if entry.name.startswith("."):
            continue
        if entry.is_file() and entry.suffix.lower() in MESH_SUFFIXES:
            add(entry.stem, entry)
        elif entry.is_dir():
            for candidate in YCB_CANDIDATES:
                if (entry / candidate).is_file():
                    add(entry.name, entry / candidate)
                    break
    return files


def _cluster_order(points: np.ndarray, size: int = CLUSTER_SIZE) -> np.ndarray:
    """Indices that group (n, 3) points into compact blocks of `size` (recursive median splits)."""
    leaves = []

    def split(idx):
        if len(idx) <= size:
            leaves.append(idx)
            return
        pts = points[idx]
        axis = int(np.argmax(pts.max(axis=0) - pts.min(axis=0)))
        idx = idx[np.argsort(pts[:, axis], kind="stable")]
        left = size * ((len(idx) // size + 1) // 2)  # keep every leaf but the last one full
        split(idx[:left])
        split(idx[left:])

    split(np.arange(len(points)))
    return np.concatenate(leaves)


def _pack(triangles: np.ndarray) -> Mesh:
    """(n, 3, 3) triangles [m] -> padded float32 `Mesh` with bounding spheres and clusters."""
    n = len(triangles)
    n_bucket = bucket_size(n)
    # Spheres are computed from the float32 vertices the kernels will see, so they contain them.
    tri32 = triangles.astype(np.float32)
    centers, radii = _bounding_spheres(tri32.astype(np.float64))
    order = _cluster_order(centers.astype(np.float64))
    tri32, centers, radii = tri32[order], centers[order], radii[order]

    padded = np.zeros((n_bucket, 3, 3), np.float32)
    padded[:n] = tri32
    valid = np.zeros(n_bucket, bool)
    valid[:n] = True
    padded_centers = np.zeros((n_bucket, 3), np.float32)
    padded_centers[:n] = centers
    padded_radii = np.full(n_bucket, -1.0, np.float32)
    padded_radii[:n] = radii

    # Cluster spheres enclose their members' spheres; all-padding clusters get radius -1.
    c = padded_centers.reshape(-1, CLUSTER_SIZE, 3).astype(np.float64)
    r = padded_radii.reshape(-1, CLUSTER_SIZE).astype(np.float64)
    member = valid.reshape(-1, CLUSTER_SIZE)
    count = np.maximum(member.sum(axis=1, keepdims=True), 1)
    cluster_centers = (np.where(member[..., None], c, 0.0).sum(axis=1) / count).astype(np.float32)
    reach = np.linalg.norm(c - cluster_centers[:, None].astype(np.float64), axis=2) + r
    cluster_radii = np.where(member.any(axis=1), np.where(member, reach, 0.0).max(axis=1), -1.0)
    cluster_radii = np.nextafter(cluster_radii.astype(np.float32), np.float32(np.inf))
    return Mesh(
        triangles=jnp.asarray(padded),
        valid=jnp.asarray(valid),
        centers=jnp.asarray(padded_centers),
        radii=jnp.asarray(padded_radii),
        cluster_centers=jnp.asarray(cluster_centers),
        cluster_radii=jnp.asarray(cluster_radii),
    )


def _bounding_spheres(triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Minimal enclosing sphere of each triangle: (n, 3) float32 centres, (n,) float32 radii [m].

    Acute triangles: the circumcentre. Right and obtuse ones: the midpoint of the longest edge.
    """
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    # Edge opposite each vertex, and the vertex angles' cosines' signs.
    ab, bc, ca = b - a, c - b, a - c
    acute = (
        (np.einsum("ij,ij->i", ab, -ca) > 0)
        & (np.einsum("ij,ij->i", bc, -ab) > 0)
        & (np.einsum("ij,ij->i", ca, -bc) > 0)
    )
    lengths = np.stack([np.linalg.norm(e, axis=1) for e in (ab, bc, ca)], axis=1)
    longest = np.argmax(lengths, axis=1)
    starts = np.stack([a, b, c], axis=1)
    ends = np.stack([b, c, a], axis=1)
    rows = np.arange(len(triangles))
    centers = 0.5 * (starts[rows, longest] + ends[rows, longest])

    # Circumcentre, u = a − c, v = b − c: c + ((|u|² v − |v|² u) × (u × v)) / (2 |u × v|²).
    u, v = a - c, b - c
    w = np.cross(u, v)
    w2 = np.einsum("ij,ij->i", w, w)
    numerator = np.cross(
        np.einsum("ij,ij->i", u, u)[:, None] * v - np.einsum("ij,ij->i", v, v)[:, None] * u, w
    )
    safe = np.where(acute, w2, 1.0)
    circum = c + numerator / (2.0 * safe[:, None])
    centers = np.where(acute[:, None], circum, centers).astype(np.float32)

    distances = np.linalg.norm(triangles - centers.astype(np.float64)[:, None, :], axis=2)
    # Round up so float32 round-off never leaves a vertex outside its sphere.
    radii = np.nextafter(distances.max(axis=1).astype(np.float32), np.float32(np.inf))
    return centers, radii


def _valid_triangles(mesh: Mesh) -> np.ndarray:
    """(n_valid, 3, 3) float64 triangles of a `Mesh` [m]."""
    return np.asarray(mesh.triangles, dtype=np.float64)[np.asarray(mesh.valid)]

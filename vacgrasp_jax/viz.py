"""Figures: one grasp in the gripper frame, like the paper's Fig. 5; a planned depth image with
its quality map and best grasps, like Fig. 10; a clutter scene from the top and the side;
learning curves.

Matplotlib is driven through its object API with the Agg canvas, so nothing here needs a display or
touches pyplot's global state (figures are not kept alive by pyplot either).
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import jax
import numpy as np
import trimesh
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import PolyCollection
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Patch
from mpl_toolkits.mplot3d.art3d import Poly3DCollection

from vacgrasp_jax.sim.pad import pad_layout
from vacgrasp_jax.sim.quality import GraspDetails, grasp_details
from vacgrasp_jax.types import Gripper, Mesh, Settings
from vacgrasp_jax.world.meshes import MeshError, MeshWarning, mesh_from_arrays

__all__ = [
    "crop_mesh",
    "plot_grasp",
    "plot_learning_curves",
    "plot_plan",
    "plot_round",
    "plot_scene",
    "plot_success_against",
    "plot_success_by_level",
]

REG_V_COLOR = "#2ca02c"  # green: contact triangles inside Reg.V
OUTER_COLOR = "#ff9f1c"  # orange: contact triangles outside Reg.V
OBJECT_COLOR = "#b0b0b0"
# Object triangles are drawn out to this multiple of r_G around the pad axis.
VIEW_MARGIN = 1.4


def crop_mesh(mesh: Mesh, center: np.ndarray, gripper: Gripper = Gripper()) -> Mesh:
    """The faces of `mesh` that the pad can reach from `center`, as a new (smaller) `Mesh`.

    Projection only ray casts faces that meet the pad's cylinder (radius r_G, height ±H about the
    contact point, in GCS). Each such face's bounding sphere centre lies within
    √((r_G + ρ)² + (H + ρ)²) of the contact point whatever the approach, so the crop keeps every face
    the pad can touch and gives the same contact as the full mesh, unless culling overflows its
    fixed candidate budget on the full mesh (the crop then has fewer candidates to drop). A smaller
    mesh falls into a smaller size bucket, so figures of different objects share few compiles of
    `grasp_details`.

    Args:
      mesh: the object [m].
      center: (3,) contact point [m].
      gripper: sets the reach (r_G, H).
    Returns:
      the cropped `Mesh`, or `mesh` itself when cropping would not shrink its size bucket or leaves
      no usable mesh (e.g. nothing within reach).
    """
    valid = np.asarray(mesh.valid)
    triangles = np.asarray(mesh.triangles)[valid]
    centers = np.asarray(mesh.centers)[valid]
    radii = np.asarray(mesh.radii)[valid]
    distance = np.linalg.norm(centers - np.asarray(center, np.float64), axis=1)
    # The 1e-6 m slack covers float32 rounding of the kernel's own test.
    reach = np.hypot(gripper.pad_radius + radii, gripper.band_height + radii) + 1e-6
    near = triangles[distance <= reach]
    if len(near) == 0 or len(near) > mesh.n_faces // 2:
        return mesh
    faces = np.arange(3 * len(near)).reshape(-1, 3)
    try:
        with warnings.catch_warnings():
            # A crop is open by construction; the watertightness warning is meant for whole objects.
            warnings.simplefilter("ignore", MeshWarning)
            # The default list sizes: one program for every crop of a face bucket (a budget
            # measured per crop would compile one per picture).
            cropped = mesh_from_arrays(
                near.reshape(-1, 3), faces, units="m", name="<crop>", budget=False
            )
    except MeshError:  # e.g. a crop smaller than the plausible-object size check allows
        return mesh
    return cropped if cropped.n_faces < mesh.n_faces else mesh


def _title_lines(details: GraspDetails) -> str:
    r = details.result
    n_contact = int(r.n_contact)
    n_vacuum = int(
        np.sum(np.asarray(details.pad.triangle_contact) & np.asarray(details.pad.in_vacuum))
    )
    feasible = "yes" if bool(r.feasible) else "no"
    line = (
        f"q = {float(r.q):.3f}   feasible: {feasible}   p = {float(r.pressure):.3f}   "
        f"contact triangles: {n_contact} ({n_vacuum} in Reg.V)"
    )
    if bool(r.overflow):
        line += "   [overflow]"
    return line


def _grasp_axes(ax, gripper: Gripper, view_radius: float, pad_tris, object_tris) -> None:
    """`plot_grasp`'s scale and orientation: the rest footprint (r_G, r_v) at z = 0, the approach
    axis, limits that hold the pad in contact (`pad_tris`) and the object, +z down, the legend."""
    to_mm = 1e3
    # Rest footprint (r_G, r_v) at z = 0 and the approach axis, for scale and orientation.
    angle = np.linspace(0.0, 2.0 * math.pi, 97)
    for radius, style in ((gripper.pad_radius, "--"), (gripper.vacuum_radius, ":")):
        ax.plot(
            radius * to_mm * np.cos(angle),
            radius * to_mm * np.sin(angle),
            0.0 * angle,
            "k" + style,
            linewidth=0.8,
        )
    band = gripper.band_height * to_mm
    ax.plot([0.0, 0.0], [0.0, 0.0], [-0.5 * band, 0.0], color="tab:blue", linewidth=1.5)

    extent = view_radius * to_mm
    z_values = [-0.5 * band, 0.0]
    if len(pad_tris):
        z_values.extend(pad_tris[..., 2].ravel() * to_mm)
    if len(object_tris):
        z_values.extend(np.clip(object_tris[..., 2].ravel() * to_mm, -band, band))
    z_low, z_high = float(np.min(z_values)), float(np.max(z_values))
    z_high = max(z_high, z_low + 1.0)
    ax.set_xlim(-extent, extent)
    ax.set_ylim(-extent, extent)
    ax.set_zlim(z_high, z_low)  # inverted: +z (the approach, into the object) points down
    ax.set_box_aspect((1.0, 1.0, max((z_high - z_low) / (2.0 * extent), 0.15)))
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("y [mm]")
    ax.set_zlabel("z, approach [mm]")
    ax.view_init(elev=30.0, azim=-60.0)
    ax.legend(
        handles=[
            Patch(facecolor=REG_V_COLOR, label="contact, Reg.V"),
            Patch(facecolor=OUTER_COLOR, label="contact, outside Reg.V"),
            Patch(facecolor=OBJECT_COLOR, alpha=0.5, label="object surface"),
        ],
        loc="upper left",
        fontsize=8,
    )


def plot_grasp(
    mesh: Mesh,
    center: np.ndarray,
    approach: np.ndarray,
    gripper: Gripper = Gripper(),
    *,
    roll: float = 0.0,
    path: str | Path | None = None,
    title: str | None = None,
    settings: Settings = Settings(),
) -> Figure:
    """3-D view of one grasp in the gripper frame (GCS), like the paper's Fig. 5.

    Shows the object surface near the pad (light grey, semi-transparent) and the deformed pad's
    contact triangles: green inside Reg.V, orange outside it. Axes are in millimetres; +z, the
    approach, points down the page, so the gripper comes from above. The grasp is evaluated with
    `grasp_details` on `crop_mesh(mesh, center)` (same contact, cheaper compile).

    Args:
      mesh: the object [m].
      center: (3,) contact point in WCS [m].
      approach: (3,) approach direction in WCS (into the object).
      gripper: pad geometry and physics.
      roll: pad roll about the approach [rad].
      path: if given, the figure is also saved there as PNG.
      title: first title line (the second line always gives q, feasibility, p and contact counts).
      settings: numerical settings.
    Returns:
      the matplotlib `Figure` (Agg canvas).
    """
    center = np.asarray(center, np.float64).reshape(3)
    approach = np.asarray(approach, np.float64).reshape(3)
    local = crop_mesh(mesh, center, gripper)
    details = jax.device_get(
        grasp_details(local, center, approach, gripper, roll=roll, settings=settings)
    )
    pad = details.pad
    frame = np.asarray(pad.frame, np.float64)
    origin = np.asarray(pad.center, np.float64)
    to_mm = 1e3

    # Object triangles in GCS, kept where they can touch the pad's footprint and band.
    valid = np.asarray(local.valid)
    object_tris = (np.asarray(local.triangles, np.float64)[valid] - origin) @ frame.T
    centroid = object_tris.mean(axis=1)
    view_radius = VIEW_MARGIN * gripper.pad_radius
    shown = (np.hypot(centroid[:, 0], centroid[:, 1]) <= view_radius) & (
        np.abs(centroid[:, 2]) <= gripper.band_height
    )
    object_tris = object_tris[shown]

    layout = pad_layout(gripper)
    pad_tris = np.asarray(pad.vertices, np.float64)[layout.triangles]
    contact = np.asarray(pad.triangle_contact)
    in_vacuum = np.asarray(pad.in_vacuum)

    fig = Figure(figsize=(6.4, 5.6), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(projection="3d")
    if len(object_tris):
        ax.add_collection3d(
            Poly3DCollection(
                object_tris * to_mm,
                facecolor=OBJECT_COLOR,
                edgecolor="none",
                alpha=0.35,
            )
        )
    for mask, color in ((contact & in_vacuum, REG_V_COLOR), (contact & ~in_vacuum, OUTER_COLOR)):
        if mask.any():
            ax.add_collection3d(
                Poly3DCollection(
                    pad_tris[mask] * to_mm,
                    facecolor=color,
                    edgecolor="k",
                    linewidth=0.15,
                    alpha=0.95,
                )
            )

    _grasp_axes(ax, gripper, view_radius, pad_tris[contact], object_tris)
    heading = _title_lines(details)
    fig.suptitle(heading if title is None else f"{title}\n{heading}", fontsize=9)
    if path is not None:
        fig.savefig(path, format="png")
    return fig


def read_learning_curve(run_dir: str | Path) -> dict[str, np.ndarray]:
    """A run's validation records (metrics.jsonl) as arrays: patches seen, val R², MSE, MAE, time.

    Patches seen = step × the run's batch size; a resumed run's repeated steps keep the last record.
    """
    import json

    run_dir = Path(run_dir)
    batch = json.loads((run_dir / "checkpoints" / "train_config.json").read_text())["batch_size"]
    records = {}
    with open(run_dir / "metrics.jsonl") as f:
        for line in f:
            record = json.loads(line)
            if record.get("kind") == "val":
                records[record["step"]] = record
    steps = sorted(records)
    return {
        "patches": np.array(steps, float) * batch,
        "r2": np.array([records[s]["val_r2"] for s in steps], float),
        "mse": np.array([records[s]["val_mse"] for s in steps], float),
        "mae": np.array([records[s]["val_mae"] for s in steps], float),
    }


def plot_learning_curves(runs: dict[str, str | Path], path: str | Path, *, title: str = "") -> Path:
    """Validation R² and MSE against patches seen, every run on the same two axes; a PNG."""
    figure = Figure(figsize=(10, 4), layout="constrained")
    FigureCanvasAgg(figure)
    ax_r2, ax_mse = figure.subplots(1, 2)
    for label, run_dir in runs.items():
        curve = read_learning_curve(run_dir)
        ax_r2.plot(curve["patches"], curve["r2"], marker=".", label=label)
        ax_mse.plot(curve["patches"], curve["mse"], marker=".", label=label)
    for ax, name in ((ax_r2, "validation R²"), (ax_mse, "validation MSE")):
        ax.set_xlabel("training patches seen")
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
    ax_r2.legend(fontsize=8, loc="lower right")
    ax_mse.set_yscale("log")
    if title:
        figure.suptitle(title)
    path = Path(path)
    figure.savefig(path, dpi=120)
    return path


def _rate_bars(rows):
    """Success rates [%] and their Wilson intervals' distances below and above, of benchmark
    rows (`benchmark.summarize`)."""
    rate = np.array([np.nan if r["success_rate"] is None else r["success_rate"] for r in rows])
    low = np.array([r["ci_low"] for r in rows])
    high = np.array([r["ci_high"] for r in rows])
    return rate, np.stack([np.nan_to_num(rate - low), np.nan_to_num(high - rate)])


def plot_success_against(panels, path: str | Path, *, title: str = "") -> Path:
    """Success rate against a swept quantity (the paper's Fig. 16 form), one panel each, one
    line per series, with 95 % Wilson intervals; a PNG.

    Args:
      panels: [(x label, {series label: [(x, benchmark row), ...]})].
      path: where the PNG goes.
    """
    figure = Figure(figsize=(5.2 * len(panels), 4), layout="constrained")
    FigureCanvasAgg(figure)
    axes = np.atleast_1d(figure.subplots(1, len(panels)))
    for ax, (xlabel, series) in zip(axes, panels):
        for label, points in series.items():
            x = np.array([p[0] for p in points], float)
            rate, error = _rate_bars([p[1] for p in points])
            ax.errorbar(x, rate, yerr=error, marker="o", capsize=3, label=label)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("grasp success rate [%]")
        ax.set_ylim(0, 105)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    if title:
        figure.suptitle(title)
    path = Path(path)
    figure.savefig(path, dpi=120)
    return path


def plot_success_by_level(series, path: str | Path, *, references=None, title: str = "") -> Path:
    """Success rate per clutter level (the paper's Fig. 17 form): grouped bars, one per series,
    with 95 % Wilson intervals, and reference values (the paper's) as markers; a PNG.

    Args:
      series: {label: [benchmark row per level]} (rows of `benchmark.summarize`, the same levels
        in each).
      references: {label: {level: success rate [%]}}.
      path: where the PNG goes.
    """
    labels = list(series)
    levels = [r["level"] for r in series[labels[0]]]
    figure = Figure(figsize=(max(6.0, 1.1 * len(levels) + 2), 4), layout="constrained")
    FigureCanvasAgg(figure)
    ax = figure.subplots()
    width = 0.8 / len(labels)
    for i, label in enumerate(labels):
        rate, error = _rate_bars(series[label])
        x = np.arange(len(levels)) + (i - (len(labels) - 1) / 2) * width
        ax.bar(x, rate, width, yerr=error, capsize=2, label=label)
    for marker, (label, values) in zip("_x+", (references or {}).items()):
        x = [levels.index(lv) for lv in values if lv in levels]
        y = [values[lv] for lv in values if lv in levels]
        ax.scatter(x, y, marker=marker, s=160, color="k", zorder=5, label=label)
    ax.set_xticks(range(len(levels)), [f"L{lv}" for lv in levels])
    ax.set_ylabel("grasp success rate [%]")
    ax.set_ylim(0, 105)
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=8, loc="lower left")
    if title:
        ax.set_title(title)
    path = Path(path)
    figure.savefig(path, dpi=120)
    return path


def plot_scene(scene, library, path: str | Path | None = None, title: str | None = None) -> Figure:
    """A clutter scene from the top (x–y) and from the side (x–z, looking along +y), in cm.

    Each object is drawn in its own colour, shaded by its faces' slope, with its index in
    `scene.objects` written at its centre in the top view; the table is the grey square (top) and
    line (side).

    Args:
      scene: a `scenes.Scene`.
      library: name -> `trimesh.Trimesh` of its meshes (`scenes.scene_library(scene)`).
      path: if given, the figure is also saved there as PNG.
      title: the heading (default: level, classes, seed and object count).
    Returns:
      the matplotlib `Figure` (Agg canvas).
    """
    from matplotlib import colormaps

    half = float(scene.config.get("physics", {}).get("table_size", 0.8)) / 2
    colors = colormaps["tab10"]
    to_cm = 100.0
    fig = Figure(figsize=(11.0, 5.6), dpi=100)
    FigureCanvasAgg(fig)
    top, side = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    light = np.array([0.3, -0.4, 0.87])
    light /= np.linalg.norm(light)
    views = {  # view: (axes, screen axes, depth axis, depth sign toward the viewer)
        "top": (top, (0, 1), 2, 1.0),
        "side": (side, (0, 2), 1, -1.0),
    }
    polygons = {name: [] for name in views}
    depths = {name: [] for name in views}
    shades = {name: [] for name in views}
    labels = []
    z_top = 0.0
    for index, obj in enumerate(scene.objects):
        mesh = library[obj.name]
        rotation = trimesh.transformations.quaternion_matrix(obj.quaternion)[:3, :3]
        vertices = (np.asarray(mesh.vertices, np.float64) * obj.scale) @ rotation.T + obj.position
        triangles = vertices[np.asarray(mesh.faces)]
        normals = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-30)
        base = np.asarray(colors(index % 10)[:3])
        brightness = 0.45 + 0.55 * np.clip(normals @ light, 0.0, 1.0)
        z_top = max(z_top, float(vertices[:, 2].max()))
        for name, (_, screen, depth_axis, toward) in views.items():
            facing = normals[:, depth_axis] * toward > 0  # back faces are hidden anyway
            polygons[name].append(triangles[facing][:, :, list(screen)] * to_cm)
            depths[name].append(triangles[facing][:, :, depth_axis].max(axis=1) * toward)
            shades[name].append(brightness[facing, None] * base)
        labels.append((index, vertices.mean(axis=0)))
    for name, (ax, _, _, _) in views.items():
        if polygons[name]:
            order = np.argsort(np.concatenate(depths[name]), kind="stable")  # far first
            ax.add_collection(
                PolyCollection(
                    np.concatenate(polygons[name])[order],
                    facecolors=np.concatenate(shades[name])[order],
                    edgecolors="none",
                    antialiased=False,
                )
            )
    table = dict(color="0.85", zorder=0)
    top.fill([-half * to_cm, half * to_cm, half * to_cm, -half * to_cm],
             [-half * to_cm, -half * to_cm, half * to_cm, half * to_cm], **table)  # fmt: skip
    side.fill([-half * to_cm, half * to_cm, half * to_cm, -half * to_cm], [-2, -2, 0, 0], **table)
    for index, center in labels:
        top.text(center[0] * to_cm, center[1] * to_cm, str(index), ha="center", va="center",
                 fontsize=8, color="k", zorder=5)  # fmt: skip
    margin = 2.0
    top.set_xlim(-half * to_cm - margin, half * to_cm + margin)
    top.set_ylim(-half * to_cm - margin, half * to_cm + margin)
    side.set_xlim(-half * to_cm - margin, half * to_cm + margin)
    side.set_ylim(-2.0, max(z_top * to_cm + margin, 10.0))
    for ax, ylabel in ((top, "y [cm]"), (side, "z [cm]")):
        ax.set_aspect("equal")
        ax.set_xlabel("x [cm]")
        ax.set_ylabel(ylabel)
    top.set_title("top", fontsize=9)
    side.set_title("side (looking along +y)", fontsize=9)
    heading = title or (
        f"Level {scene.level} ({scene.complexity}, {scene.distribution}), seed {scene.seed}: "
        f"{len(scene.objects)} objects"
    )
    fig.suptitle(heading, fontsize=10)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, format="png")
    return fig


# Outcome colours of `plot_round`: success, a failed seal or lift, a collision or a miss.
_OUTCOME_COLORS = {"success": "tab:green", "no seal": "tab:orange", "dropped": "tab:red",
                   "lifted others": "tab:purple", "collision": "tab:blue"}  # fmt: skip


def plot_round(scene, library, attempts, path: str | Path | None = None, title=None) -> Figure:
    """A round of the clutter benchmark: the initial scene (`plot_scene`) with every attempted
    grasp numbered in order and coloured by its outcome (green success; orange no seal; red
    dropped; purple lifted others; blue collision; black anything else: missed, no candidate).

    Args:
      scene: the round's initial `scenes.Scene`.
      library: its meshes by name.
      attempts: the round's attempts as dicts (`loop.Attempt.to_dict`).
      path: if given, the figure is also saved there as PNG.
    """
    fig = plot_scene(scene, library, title=title)
    top = fig.axes[0]
    seen = {}
    for k, attempt in enumerate(attempts):
        if attempt.get("point") is None:
            continue
        reason = attempt["outcome"].get("reason", "")
        color = _OUTCOME_COLORS.get(reason, "k")
        x, y = attempt["point"][0] * 100, attempt["point"][1] * 100
        handle = top.scatter([x], [y], s=40, facecolors="none", edgecolors=color, linewidths=1.5,
                             zorder=6)  # fmt: skip
        top.annotate(str(k + 1), (x, y), xytext=(3, 3), textcoords="offset points", fontsize=7,
                     color=color, zorder=7)  # fmt: skip
        seen.setdefault(reason, handle)
    if seen:
        top.legend(list(seen.values()), list(seen), fontsize=7, loc="upper right")
    if path is not None:
        fig.savefig(path, format="png")
    return fig


def plot_plan(
    depth: np.ndarray,
    plan,
    camera,
    *,
    camera_pose: np.ndarray | None = None,
    top: int = 5,
    path: str | Path | None = None,
    title: str | None = None,
    gripper: Gripper = Gripper(),
) -> Figure:
    """A planned depth image (`planning.plan_grasps`), like the paper's Fig. 10: the depth in grey
    (near is light, no return black), the predicted quality map over it (jet, q̂ from 0 to 1) and
    the `top` best grasps: the pad's footprint (radius r_G at the contact's depth), a line from
    the contact point back along the approach (3 cm), and the rank (1 = best, in white).

    Args:
      depth: (H, W) the planned image [m].
      plan: its `GraspPlan`.
      camera: the image's `Camera` (intrinsics).
      camera_pose: the camera-to-world pose the plan was made with (a "world" plan); None for a
        "camera" plan.
      path: if given, the figure is also saved there as PNG.
    Returns:
      the matplotlib `Figure` (Agg canvas).
    """
    depth = np.asarray(depth, np.float64)
    quality_map = np.asarray(plan.quality_map, np.float64)
    h, w = depth.shape
    fig = Figure(figsize=(min(12.0, 1.8 + 5.0 * w / h), 5.4), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    shown = np.ma.masked_less_equal(depth, 0.0)
    grey = ax.imshow(shown, cmap="gray_r", interpolation="nearest")
    grey.cmap.set_bad("black")
    heat = ax.imshow(
        np.ma.masked_invalid(quality_map), cmap="jet", vmin=0.0, vmax=1.0, alpha=0.55,
        interpolation="nearest",
    )  # fmt: skip
    fig.colorbar(heat, ax=ax, fraction=0.046, pad=0.03, label="predicted quality q̂")

    points = np.asarray(plan.centers, np.float64)
    approaches = np.asarray(plan.approaches, np.float64)
    if plan.frame == "world":
        if camera_pose is None:
            raise ValueError("plot_plan: a world-frame plan needs its camera_pose")
        pose = np.asarray(camera_pose, np.float64)
        points = (points - pose[:3, 3]) @ pose[:3, :3]
        approaches = approaches @ pose[:3, :3]

    def pixel(p):
        z = max(p[2], 1e-6)
        return camera.fx * p[0] / z + camera.cx, camera.fy * p[1] / z + camera.cy

    n = min(top, plan.n_valid)
    quality = np.asarray(plan.scores)
    for rank in reversed(range(n)):  # the best drawn last, on top
        color = "white" if rank == 0 else "magenta"
        u, v = pixel(points[rank])
        radius = camera.fx * gripper.pad_radius / max(points[rank][2], 1e-6)
        ax.add_patch(Circle((u, v), radius, fill=False, edgecolor=color, linewidth=1.4))
        u0, v0 = pixel(points[rank] - 0.03 * approaches[rank])
        ax.plot([u0, u], [v0, v], color=color, linewidth=1.2)
        ax.plot([u], [v], "o", color=color, markersize=3)
        ax.annotate(
            f"{rank + 1}: {quality[rank]:.2f}", (u + radius * 0.75, v - radius * 0.75),
            color=color, fontsize=8, fontweight="bold",
        )  # fmt: skip
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    ax.set_xlabel("column [px]")
    ax.set_ylabel("row [px]")
    mode = "SE(3)" if plan.mode == "se3" else "SE(2)"
    best = f"best q̂ = {quality[0]:.3f}" if n else "no grasp"
    heading = f"{plan.n_valid} candidates, {mode}, {best}"
    ax.set_title(heading if title is None else f"{title}\n{heading}", fontsize=9)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, format="png")
    return fig

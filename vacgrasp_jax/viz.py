"""Figures: one grasp in the gripper frame, like the paper's Fig. 5; a planned depth image with
its quality map and best grasps, like Fig. 10.

Matplotlib is driven through its object API with the Agg canvas, so nothing here needs a display or
touches pyplot's global state (figures are not kept alive by pyplot either).
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import jax
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Patch
from mpl_toolkits.mplot3d.art3d import Poly3DCollection

from vacgrasp_jax.meshes import MeshError, MeshWarning, mesh_from_arrays
from vacgrasp_jax.pad import pad_layout
from vacgrasp_jax.quality import GraspDetails, grasp_details
from vacgrasp_jax.types import Gripper, Mesh, Settings

__all__ = ["crop_mesh", "plot_grasp", "plot_plan"]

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
            cropped = mesh_from_arrays(near.reshape(-1, 3), faces, units="m", name="<crop>")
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
    if contact.any():
        z_values.extend(pad_tris[contact][..., 2].ravel() * to_mm)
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
    heading = _title_lines(details)
    fig.suptitle(heading if title is None else f"{title}\n{heading}", fontsize=9)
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

    points = np.asarray(plan.points, np.float64)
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
    quality = np.asarray(plan.quality)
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

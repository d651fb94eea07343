"""vacgrasp_jax: differentiable grasp quality of a soft vacuum gripper, in JAX."""

from vacgrasp_jax.meshes import (
    MeshError,
    MeshWarning,
    load_folder,
    load_mesh,
    mesh_from_arrays,
    nsvr,
    nsvr_class,
    to_trimesh,
)
from vacgrasp_jax.objects import OBJECT_NAMES, default_objects, make_object
from vacgrasp_jax.pad import PadLayout, pad_layout
from vacgrasp_jax.projection import project_pad
from vacgrasp_jax.qp import QPSolution, solve_weights
from vacgrasp_jax.quality import GraspDetails, grasp_details, grasp_quality
from vacgrasp_jax.reference import grasp_quality_reference, solve_weights_reference
from vacgrasp_jax.types import GraspResult, Gripper, Mesh, PadContact, Settings
from vacgrasp_jax.wrench import GraspMatrix, grasp_matrix

__all__ = [
    "OBJECT_NAMES",
    "GraspDetails",
    "GraspMatrix",
    "GraspResult",
    "Gripper",
    "Mesh",
    "MeshError",
    "MeshWarning",
    "PadContact",
    "PadLayout",
    "QPSolution",
    "Settings",
    "default_objects",
    "grasp_details",
    "grasp_matrix",
    "grasp_quality",
    "grasp_quality_reference",
    "load_folder",
    "load_mesh",
    "make_object",
    "mesh_from_arrays",
    "nsvr",
    "nsvr_class",
    "pad_layout",
    "project_pad",
    "solve_weights",
    "solve_weights_reference",
    "to_trimesh",
]

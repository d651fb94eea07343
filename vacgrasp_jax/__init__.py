"""vacgrasp_jax: differentiable grasp quality of a soft vacuum gripper, in JAX."""

from vacgrasp_jax.cache import enable_compilation_cache
from vacgrasp_jax.data.config import (
    ConfigError,
    SynthesisConfig,
    config_to_dict,
    dataclass_from_dict,
    load_config,
)
from vacgrasp_jax.data.dataset import DatasetError, DatasetWriter, open_dataset
from vacgrasp_jax.data.synthesis import synthesize
from vacgrasp_jax.devices import use_cpu_cores
from vacgrasp_jax.grasping.dexnet import DexNet3Config, DexNet3Result, dexnet3_quality
from vacgrasp_jax.grasping.judge import (
    JudgeConfig,
    JudgeWorld,
    OracleScores,
    Outcome,
    judge_grasp,
    oracle_quality,
)
from vacgrasp_jax.grasping.physics import PhysicsConfig, PhysicsError
from vacgrasp_jax.grasping.planning import DepthImageError, GraspPlan, plan_grasps, read_depth_image
from vacgrasp_jax.grasping.refine_network import (
    NetworkRefineResult,
    refine_plan,
    refine_with_network,
)
from vacgrasp_jax.grasping.scenes import (
    Scene,
    SceneConfig,
    SceneError,
    level_of,
    level_parts,
    load_scene,
    make_level,
    make_scene,
    remove_object,
    save_scene,
)
from vacgrasp_jax.learn.checkpoint import CheckpointError, Predictor, load_model
from vacgrasp_jax.learn.export import ExportError, check_onnx, export_onnx
from vacgrasp_jax.learn.models import (
    GACNN,
    ModelConfig,
    class_activation_map,
    create_model,
    describe,
    model_config,
)
from vacgrasp_jax.learn.onnx_predictor import OnnxModelError, OnnxPredictor
from vacgrasp_jax.learn.train import TrainConfig, train
from vacgrasp_jax.sim.design import DesignPath, design_value_and_grad, mean_quality, optimize_design
from vacgrasp_jax.sim.pad import PadLayout, pad_layout
from vacgrasp_jax.sim.projection import project_pad
from vacgrasp_jax.sim.qp import QPSolution, solve_weights
from vacgrasp_jax.sim.quality import GraspDetails, grasp_details, grasp_quality
from vacgrasp_jax.sim.reference import grasp_quality_reference, solve_weights_reference
from vacgrasp_jax.sim.refine import RefineResult, refine_grasps
from vacgrasp_jax.sim.wrench import GraspMatrix, grasp_matrix
from vacgrasp_jax.types import (
    GraspResult,
    Gripper,
    GripperDesign,
    GripperParams,
    Mesh,
    PadContact,
    Settings,
)
from vacgrasp_jax.world.camera import (
    Camera,
    Observation,
    RenderSettings,
    add_depth_noise,
    depth_to_points,
    look_at,
    observe,
    render_depth,
    scene_triangles,
)
from vacgrasp_jax.world.meshes import (
    MeshError,
    MeshWarning,
    load_folder,
    load_mesh,
    mesh_from_arrays,
    nsvr,
    nsvr_class,
    pose_mesh,
    to_trimesh,
)
from vacgrasp_jax.world.objects import OBJECT_NAMES, default_objects, make_object
from vacgrasp_jax.world.observation import (
    GraspObservation,
    footprint_window,
    observe_grasps,
    patches_from_depth,
    window_clouds,
)
from vacgrasp_jax.world.patches import (
    PATCH_SIZE,
    empty_patch,
    patch_from_points,
    patches_from_points,
    soft_patches_from_points,
)

__all__ = [
    "GACNN",
    "OBJECT_NAMES",
    "PATCH_SIZE",
    "Camera",
    "CheckpointError",
    "ConfigError",
    "DatasetError",
    "DatasetWriter",
    "DepthImageError",
    "DexNet3Config",
    "DexNet3Result",
    "DesignPath",
    "ExportError",
    "GraspDetails",
    "GraspMatrix",
    "GraspObservation",
    "GraspPlan",
    "NetworkRefineResult",
    "GraspResult",
    "Gripper",
    "JudgeConfig",
    "JudgeWorld",
    "GripperDesign",
    "GripperParams",
    "Mesh",
    "MeshError",
    "MeshWarning",
    "ModelConfig",
    "Observation",
    "OnnxModelError",
    "OnnxPredictor",
    "OracleScores",
    "Outcome",
    "PadContact",
    "PadLayout",
    "PhysicsConfig",
    "PhysicsError",
    "Predictor",
    "QPSolution",
    "RefineResult",
    "RenderSettings",
    "Scene",
    "SceneConfig",
    "SceneError",
    "Settings",
    "SynthesisConfig",
    "TrainConfig",
    "add_depth_noise",
    "check_onnx",
    "class_activation_map",
    "config_to_dict",
    "create_model",
    "dataclass_from_dict",
    "default_objects",
    "depth_to_points",
    "describe",
    "dexnet3_quality",
    "enable_compilation_cache",
    "design_value_and_grad",
    "empty_patch",
    "export_onnx",
    "footprint_window",
    "grasp_details",
    "grasp_matrix",
    "grasp_quality",
    "grasp_quality_reference",
    "judge_grasp",
    "level_of",
    "level_parts",
    "load_config",
    "load_folder",
    "load_mesh",
    "load_model",
    "load_scene",
    "look_at",
    "make_level",
    "make_object",
    "make_scene",
    "mean_quality",
    "mesh_from_arrays",
    "model_config",
    "nsvr",
    "nsvr_class",
    "observe",
    "observe_grasps",
    "open_dataset",
    "oracle_quality",
    "optimize_design",
    "pad_layout",
    "patch_from_points",
    "patches_from_depth",
    "patches_from_points",
    "plan_grasps",
    "pose_mesh",
    "project_pad",
    "read_depth_image",
    "refine_grasps",
    "refine_plan",
    "refine_with_network",
    "soft_patches_from_points",
    "window_clouds",
    "remove_object",
    "render_depth",
    "save_scene",
    "scene_triangles",
    "solve_weights",
    "solve_weights_reference",
    "synthesize",
    "to_trimesh",
    "train",
    "use_cpu_cores",
]

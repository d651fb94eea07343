"""One base class for the library's errors, each still the built-in error it was."""

from __future__ import annotations

import pytest

from vacgrasp_jax.data.config import ConfigError
from vacgrasp_jax.data.dataset import DatasetError
from vacgrasp_jax.data.synthesis import DiskSpaceError
from vacgrasp_jax.errors import VacgraspError
from vacgrasp_jax.grasping.benchmark import BenchmarkError
from vacgrasp_jax.grasping.physics import PhysicsError
from vacgrasp_jax.grasping.planning import DepthImageError
from vacgrasp_jax.grasping.scenes import SceneError
from vacgrasp_jax.learn.checkpoint import CheckpointError
from vacgrasp_jax.learn.export import ExportError
from vacgrasp_jax.learn.onnx_predictor import OnnxModelError
from vacgrasp_jax.world.meshes import MeshError


@pytest.mark.parametrize(
    ("error", "builtin"),
    [
        (ConfigError, ValueError),
        (DatasetError, ValueError),
        (DiskSpaceError, ValueError),
        (BenchmarkError, ValueError),
        (PhysicsError, RuntimeError),
        (DepthImageError, ValueError),
        (SceneError, ValueError),
        (CheckpointError, ValueError),
        (ExportError, ValueError),
        (OnnxModelError, ValueError),
        (MeshError, ValueError),
    ],
)
def test_every_error_is_a_vacgrasp_error_and_what_it_was(error, builtin):
    assert issubclass(error, VacgraspError) and issubclass(error, builtin)


def test_the_cli_reports_a_library_error_it_does_not_name_in_one_line(capsys, monkeypatch):
    from vacgrasp_jax.cli import main
    from vacgrasp_jax.cli import quality as quality_commands

    def fail(args):
        raise SceneError(
            "scene.json: the mesh of 'mug' differs from the one the scene was made with"
        )

    monkeypatch.setattr(quality_commands, "_cmd_objects", fail)
    assert main(["objects"]) == 2
    err = capsys.readouterr().err
    assert (
        err
        == "vacgrasp: error: scene.json: the mesh of 'mug' differs from the one the scene was made with\n"
    )

"""Clutter training data: candidates seen as the benchmark sees them, labelled as its judge scores
them, written as a dataset that resumes to the same bytes.

Compile budget: the view test uses two boxes (the judge tests' 1024-face bucket, the quality kernel
compiled once per process); the end-to-end run makes real scenes and is marked slow.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from vacgrasp_jax.data.config import ConfigError
from vacgrasp_jax.data.dataset import DatasetWarning, open_dataset
from vacgrasp_jax.grasping.clutter_data import (
    ClutterDataConfig,
    ObjectsSection,
    ScenesSection,
    ViewsSection,
    load_clutter_config,
    synthesize_clutter,
    training_library,
    view_records,
)
from vacgrasp_jax.grasping.judge import JudgeWorld
from vacgrasp_jax.grasping.physics import Body, collision_shape, mesh_hash
from vacgrasp_jax.grasping.scenes import Scene, SceneObject
from vacgrasp_jax.grasping.view import ViewConfig

UPRIGHT = (1.0, 0.0, 0.0, 0.0)


def _scene(boxes: dict[str, tuple[tuple[float, float, float], tuple[float, float]]]):
    """Boxes standing on the table: name -> (size, xy); the scene, its library and its judge."""
    library, objects, bodies = {}, [], []
    for name, (size, xy) in boxes.items():
        mesh = trimesh.creation.box(size)
        library[name] = mesh
        position = (xy[0], xy[1], size[2] / 2)
        objects.append(SceneObject(name, mesh_hash(mesh), 1.0, 1.0, position, UPRIGHT))
        shape = collision_shape(mesh, name, pieces="hull")
        bodies.append(Body(shape, 1.0, np.array(position), np.array(UPRIGHT)))
    scene = Scene(level=2, seed=0, source="custom", objects=tuple(objects))
    return scene, library, JudgeWorld([library[n] for n in boxes], bodies)


@pytest.mark.slow  # ~25 s: a rendered view judged candidate by candidate
def test_a_view_is_labelled_by_the_oracle_at_its_own_candidates():
    # A low wide box and a tall one beside it: grasps on the low box near the tall one collide
    # or see it in front, and must carry the oracle's label, row by row.
    scene, library, world = _scene(
        {"low": ((0.12, 0.12, 0.04), (0.0, 0.0)), "tall": ((0.05, 0.05, 0.15), (0.095, 0.0))}
    )
    ids = {"low": 3, "tall": 7}
    records = view_records(
        scene, library, ViewConfig(), "se3", 48, (1, 2), ids, seed=11, world=world
    )
    n = len(records["q"])
    assert 0 < n <= 48
    assert records["patch"].shape == (n, 3, 24, 24)
    again = world.oracle_quality(records["center"], records["approach"])
    np.testing.assert_allclose(records["q"], again.q, atol=1e-6)
    np.testing.assert_allclose(records["pressure"], again.pressure, atol=1e-6)
    # Each row's target is the box under its contact point (its object id, its pose).
    on_tall = np.abs(records["center"][:, 0] - 0.095) < 0.025 - 1e-3
    on_tall &= records["center"][:, 2] > 0.1
    on_low = (np.abs(records["center"][:, 0]) < 0.06 - 1e-3) & (records["center"][:, 2] < 0.05)
    assert on_tall.any() and on_low.any()
    assert np.all(records["object_id"][on_tall] == 7)
    assert np.all(records["object_id"][on_low] == 3)
    np.testing.assert_allclose(
        records["object_pose"][on_tall][:, :3, 3], [[0.095, 0, 0.075]] * on_tall.sum(), atol=1e-6
    )
    # Each patch is its own contact's: the binned cloud's height at its centre bins is the
    # contact's (empty bins hold the fill value).
    centre = np.abs(records["patch"][:, 2, 11:13, 11:13].reshape(n, -1)).min(axis=1)
    flat = on_low & (records["approach"][:, 2] < -0.99)
    assert flat.any() and np.median(centre[flat]) < 0.004
    # Some candidates on the low box are spoilt by the tall one (q = 0 with a seal on it alone),
    # and most of the low box's centre seals.
    spoilt = on_low & (records["q"] == 0) & (records["feasible"])
    assert spoilt.any()
    assert np.mean(records["q"][on_low & (np.abs(records["center"][:, 0]) < 0.03)] > 0.3) > 0.5
    assert np.all(records["seed"] == 11)
    assert np.all(records["camera_pose"] == ViewConfig().pose())


def test_config_errors_name_the_key():
    for override, key in (
        ("scenes.levels=[0]", "scenes.levels"),
        ("views.per_scene=0", "views.per_scene"),
        ("views.noise=[]", "views.noise"),
        ("views.modes=[]", "views.modes"),
        ("scenes.first_seed=-1", "scenes.first_seed"),
    ):
        with pytest.raises(ConfigError, match=key):
            load_clutter_config(None, [override])


def test_each_view_has_its_noise_mode_and_mask_threshold():
    config = ClutterDataConfig(
        views=ViewsSection(noise=(0.002, 0.008), modes=("se3", "se2", "se3"))
    )
    assert [config.view_config(v).camera.noise for v in range(3)] == [0.002, 0.008, 0.002]
    assert config.view_config(1).object_threshold == pytest.approx(0.032)
    assert config.view_config(0).object_threshold == pytest.approx(ViewConfig().object_threshold)
    assert [config.mode(v) for v in range(4)] == ["se3", "se2", "se3", "se3"]


def test_the_held_out_objects_stay_unseen(tmp_path):
    split = tmp_path / "split.toml"
    split.write_text('[split]\ntest_objects = ["cup", "torus"]\n')
    config = ClutterDataConfig(
        objects=ObjectsSection(names=("cup", "torus", "bowl", "box"), train_from=str(split))
    )
    assert list(training_library(config)) == ["bowl", "box"]


@pytest.mark.slow  # ~40 s: real scenes settled by MuJoCo, the quality kernel for each mesh bucket
def test_synthesis_resumes_to_the_same_bytes(tmp_path):
    config = ClutterDataConfig(
        objects=ObjectsSection(names=("box", "can", "bowl")),
        scenes=ScenesSection(levels=(1, 2), n_clutters=1, n_objects=3, pieces="hull"),
        views=ViewsSection(per_scene=2, n_candidates=16),
    )
    first = synthesize_clutter(config, tmp_path / "a")
    assert first["units"] == first["computed_views"] == 4
    again = synthesize_clutter(config, tmp_path / "a")
    assert again["computed_views"] == 0
    # A run killed after its first scene ends, resumed, with the bytes of an uninterrupted one.
    manifest = json.loads((tmp_path / "a" / "manifest.json").read_text())
    partial = tmp_path / "b"
    synthesize_clutter(
        ClutterDataConfig(objects=config.objects, scenes=config.scenes, views=config.views),
        partial,
    )
    for unit in manifest["units"][2:]:
        (partial / unit["file"]).unlink()
    with pytest.warns(DatasetWarning, match="missing|checksum|match"):
        resumed = synthesize_clutter(config, partial)
    assert resumed["computed_views"] == 2
    for unit in manifest["units"]:
        assert (partial / unit["file"]).read_bytes() == (tmp_path / "a" / unit["file"]).read_bytes()
    records = next(open_dataset(tmp_path / "a", split="train").iter_batches(64, min_q=None))
    assert len(records["q"]) == first["records"]


def test_a_clutter_without_a_layout_is_listed_not_fatal(tmp_path, monkeypatch):
    from vacgrasp_jax.grasping import clutter_data
    from vacgrasp_jax.grasping.scenes import SceneError

    def no_layout(level, seed, *args, **kwargs):  # as make_scene fails after its attempts
        raise SceneError(f"level {level} seed {seed}: no layout kept the isolated rules")

    monkeypatch.setattr(clutter_data, "make_scene", no_layout)
    config = ClutterDataConfig(
        objects=ObjectsSection(names=("box", "can")),
        scenes=ScenesSection(levels=(1,), n_clutters=2),
    )
    totals = synthesize_clutter(config, tmp_path / "d")
    assert totals["units"] == totals["computed_views"] == 0
    manifest = json.loads((tmp_path / "d" / "manifest.json").read_text())
    assert list(manifest["skipped"]) == ["level 1 seed 1000", "level 1 seed 1001"]
    assert "no layout" in manifest["skipped"]["level 1 seed 1000"]

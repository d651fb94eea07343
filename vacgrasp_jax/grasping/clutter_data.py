"""Training data that look like the benchmark: labelled patches of candidates in clutter scenes.

Single-object synthesis (`data.synthesis`) shows the network one object seen by a randomly placed
camera. The benchmark shows it a top-down view of a clutter, neighbours in the patches. This module
makes grasps the way the benchmark meets them and labels them the way its judge scores them:

  1. Scenes: Table I clutters (`scenes.make_scene`) of the *training* objects only (the test
     objects of a synthesis config's split stay unseen), with seeds from `scenes.first_seed` on
     (the benchmark's scenes have seeds 0, 1, …).
  2. Views: `views.per_scene` views of each clutter by the benchmark's static camera
     (`observe.observe_scene`); between two views one object, drawn at random, is removed and the
     rest settle again (`scenes.remove_object`), as in a round. View v has depth noise
     σ = `views.noise[v mod len]` (its object mask at 4 σ above the table) and candidates of mode
     `views.modes[v mod len]`.
  3. Candidates and patches: `planning.plan_grasps` draws `views.n_candidates` object pixels and
     cuts their patches exactly as every benchmark method does.
  4. Labels: `judge.oracle_quality` on the true meshes: q of the pad on the target alone, 0 where
     the candidate misses, the body collides on the path from the pre-grasp pose, a neighbour (or
     the table) lies in front of the target within the sealed ring, or the seal is weaker than the
     target's weight. `pressure` is the pad's p on the target, `feasible` is q > 0 before the
     seal; `object_id` indexes the dataset's object list (−1: missed).

Each view is one work unit of a `dataset.DatasetWriter` dataset (all in the "train" split, every
candidate stored), whose seed is a function of the experiment seed, the level, the clutter and the
view: a killed run resumes with the scenes it has not finished and ends with the same bytes. Its
records mix with single-object data in training (`experiment.DataConfig.mix`).

    vacgrasp synthesize-clutter --config experiments/clutter_ycb_bench.toml \
        --set objects.source=/path/to/ycb-bench --out data/clutter-ds
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Literal

import jax
import numpy as np

from vacgrasp_jax.data.config import ConfigError, config_to_dict, load_config
from vacgrasp_jax.data.dataset import DatasetWriter, empty_records
from vacgrasp_jax.grasping import benchmark
from vacgrasp_jax.grasping.judge import JudgeConfig, JudgeWorld
from vacgrasp_jax.grasping.planning import plan_grasps
from vacgrasp_jax.grasping.scenes import (
    Scene,
    SceneConfig,
    SceneError,
    make_scene,
    object_library,
    remove_object,
)
from vacgrasp_jax.grasping.view import ViewConfig, object_pose, observe_scene, scene_faces
from vacgrasp_jax.types import Gripper

__all__ = ["ClutterDataConfig", "load_clutter_config", "synthesize_clutter", "view_records"]


@dataclasses.dataclass(frozen=True)
class ObjectsSection:
    """[objects]: the meshes the clutters are drawn from.

    Attributes:
      source: "embedded" or a mesh folder (as synthesis' `objects.source`).
      names: the objects to draw from; empty: all of the folder but `train_from`'s test objects.
      train_from: a synthesis config (TOML) whose `split.test_objects` are left out, so the
        benchmark's held-out objects stay unseen.
      units: the folder's unit.
    """

    source: str = "embedded"
    names: tuple[str, ...] = ()
    train_from: str = ""
    units: Literal["m", "mm"] = "m"


@dataclasses.dataclass(frozen=True)
class ScenesSection(benchmark.ScenesSection):
    """[scenes]: the benchmark's scene section (`benchmark.ScenesSection`), with its own defaults:
    clutter k of a level has seed first_seed + k, from 1000 (the benchmark's start at 0)."""

    n_clutters: int = 4
    first_seed: int = 1000


@dataclasses.dataclass(frozen=True)
class ViewsSection:
    """[views]: what is seen of each clutter.

    Attributes:
      per_scene: views of each clutter, one object removed between two (at most its objects).
      n_candidates: candidates per view (every one stored, whatever its label).
      noise: [m] depth noise σ of view v: noise[v mod len].
      modes: candidate mode of view v: modes[v mod len] ("se3", "se2").
      height: [m] the static camera above the table (the benchmark's).
    """

    per_scene: int = 4
    n_candidates: int = 256
    noise: tuple[float, ...] = (0.002, 0.004, 0.008)
    modes: tuple[Literal["se3", "se2"], ...] = ("se3", "se2")
    height: float = 0.85


@dataclasses.dataclass(frozen=True)
class ClutterDataConfig:
    """A clutter-data experiment (TOML; see the module doc and experiments/clutter_ycb_bench.toml)."""

    seed: int = 0
    objects: ObjectsSection = ObjectsSection()
    scenes: ScenesSection = ScenesSection()
    views: ViewsSection = ViewsSection()

    def __post_init__(self):
        self.scenes.check()
        for key, value in (
            ("views.per_scene", self.views.per_scene),
            ("views.n_candidates", self.views.n_candidates),
        ):
            if value < 1:
                raise ConfigError(f"{key}: must be >= 1, got {value}")
        if self.scenes.first_seed < 0:
            raise ConfigError(f"scenes.first_seed: must be >= 0, got {self.scenes.first_seed}")
        if not self.views.noise or not all(0 <= s < 0.05 for s in self.views.noise):
            raise ConfigError(f"views.noise: σ values in [0, 0.05) m, got {list(self.views.noise)}")
        if not self.views.modes:
            raise ConfigError("views.modes: name at least one of se3, se2")
        if not self.views.height > 0:
            raise ConfigError(f"views.height: must be > 0, got {self.views.height}")

    def view_config(self, view: int) -> ViewConfig:
        """The static camera of view `view`: its noise, the object mask at 4 σ (at least the
        benchmark's 8 mm)."""
        base = ViewConfig()
        sigma = float(self.views.noise[view % len(self.views.noise)])
        return dataclasses.replace(
            base,
            camera=base.camera.replace(noise=sigma),
            height=self.views.height,
            object_threshold=max(base.object_threshold, 4 * sigma),
        )

    def mode(self, view: int) -> str:
        return self.views.modes[view % len(self.views.modes)]

    def scene_config(self) -> SceneConfig:
        return self.scenes.scene_config()


def draw_order(points, approaches, patches) -> np.ndarray:
    """A `plan_grasps` scorer that ranks candidates in their draw order (valid rows first, in
    order): every candidate drawn, none preferred."""
    return -np.arange(len(points), dtype=np.float32)


def load_clutter_config(path, overrides: Sequence[str] = ()) -> ClutterDataConfig:
    """`ClutterDataConfig` from a TOML file (None: the defaults) and `key=value` overrides."""
    return load_config(path, overrides, schema=ClutterDataConfig)


def training_library(config: ClutterDataConfig):
    """Name -> mesh of the objects the clutters may hold (sorted; the dataset's object ids)."""
    section = config.objects
    folder = None if section.source == "embedded" else section.source
    if folder is not None and not Path(folder).is_dir():
        raise SceneError(f"objects.source: {folder} is not a folder")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        library = object_library(folder, units=section.units)
    names = list(section.names) or sorted(library)
    missing = [n for n in names if n not in library]
    if missing:
        raise SceneError(f"objects.names: {missing} not in {section.source}")
    if section.train_from:
        from vacgrasp_jax.data.config import SynthesisConfig

        held_out = set(load_config(section.train_from, schema=SynthesisConfig).split.test_objects)
        names = [n for n in names if n not in held_out]
    if not names:
        raise SceneError("objects: no training object left")
    return {n: library[n] for n in sorted(names)}


def _unit_id(config: ClutterDataConfig, level: int, clutter: int, view: int) -> int:
    return (level * config.scenes.n_clutters + clutter) * config.views.per_scene + view


def _seeds(config: ClutterDataConfig, level: int, clutter: int, view: int) -> tuple[int, ...]:
    """(noise, candidates, removal) seeds of a view."""
    sequence = np.random.SeedSequence([config.seed, level, clutter, view])
    return tuple(int(s) for s in sequence.generate_state(3))


def view_records(
    scene: Scene,
    library,
    view: ViewConfig,
    mode: str,
    n_candidates: int,
    seeds: tuple[int, int],
    object_ids: dict[str, int],
    seed: int,
    judge: JudgeConfig = JudgeConfig(),
    n_faces: int = 0,
    world: JudgeWorld | None = None,
) -> dict[str, np.ndarray]:
    """The labelled candidates of one view of `scene` as dataset records (see the module doc).

    Args:
      scene, library: the clutter as it is now and its meshes by name.
      view: the static camera (its noise σ included).
      mode: "se3" or "se2" candidates; n_candidates: how many `plan_grasps` draws.
      seeds: (depth noise, candidate draw) seeds.
      object_ids: name -> the dataset's object id.
      seed: stored in every record's `seed` field (`synthesize_clutter`: the unit id, from which,
        with the config, the view's seeds derive: `_seeds`).
      judge: the judge whose oracle labels; world: its world of `scene`, if already built.
    Returns:
      `dataset.SCHEMA` records, one per valid candidate in draw order (none when the view has no
      object pixel).
    """
    seen = observe_scene(scene, library, view, seeds[0], n_faces)
    records = empty_records(0)
    if not seen.mask.any():
        return records
    if world is None:
        world = JudgeWorld.from_scene(scene, library, config=judge)

    plan = jax.device_get(plan_grasps(
        seen.depth, seen.camera, scorer=draw_order, n_candidates=n_candidates, mode=mode,
        seed=seeds[1], camera_pose=seen.pose, mask=seen.mask, gripper=Gripper(), map_stride=16,
    ))  # fmt: skip
    n = plan.n_valid
    points, approaches = np.asarray(plan.centers[:n]), np.asarray(plan.approaches[:n])
    scores = world.oracle_quality(points, approaches)
    records = empty_records(n)
    records["patch"] = np.asarray(plan.patches[:n], np.float32)
    records["q"] = scores.q.astype(np.float32)
    records["feasible"] = scores.q_raw > 0
    records["pressure"] = scores.pressure.astype(np.float32)
    names = [o.name for o in scene.objects]
    targets = scores.target
    records["object_id"] = np.array(
        [object_ids[names[t]] if t >= 0 else -1 for t in targets], np.int32
    )
    for i, t in enumerate(targets):
        if t >= 0:
            o = scene.objects[t]
            records["scale"][i] = o.scale
            records["object_pose"][i] = object_pose(o.position, o.quaternion)
    records["camera_pose"][:] = seen.pose
    records["center"] = points.astype(np.float32)
    records["approach"] = approaches.astype(np.float32)
    records["roll"][:] = 0.0  # the patches' frames are `frame_from_approach` at roll 0
    records["seed"][:] = seed
    records["index"] = np.arange(n, dtype=np.int32)
    return records


def synthesize_clutter(
    config: ClutterDataConfig,
    out: str | Path,
    progress: Callable[[str], None] | None = None,
) -> dict:
    """Write the clutter dataset of `config` to `out` (resumed when it exists; see the module doc).

    A clutter that cannot be laid out (`scenes.make_scene` finds no layout for the objects it
    drew) is listed among the manifest's skipped inputs.

    Returns the manifest's totals plus "computed_views" and "seconds".
    Raises:
      SceneError: no training objects.
      DatasetError: `out` holds another dataset, or cannot be written.
    """
    say = progress or (lambda _: None)
    library = training_library(config)
    names = list(library)
    object_ids = {n: i for i, n in enumerate(names)}
    scene_config = config.scene_config()
    per_scene = config.views.per_scene
    clock = time.perf_counter()
    computed = 0
    with DatasetWriter(out, config_to_dict(config), metadata={"objects": names}) as writer:
        for level in config.scenes.levels:
            for k in range(config.scenes.n_clutters):
                ids = [_unit_id(config, level, k, v) for v in range(per_scene)]
                if set(ids) <= writer.done_units():
                    continue
                say(f"level {level}, clutter {k + 1}/{config.scenes.n_clutters}")
                seed = config.scenes.first_seed + k
                try:
                    scene = make_scene(level, seed, library, scene_config)
                except SceneError as error:  # no layout for these objects: listed, not fatal
                    writer.skip(f"level {level} seed {seed}", error)
                    say(f"skipped: {error}")
                    continue
                n_faces = scene_faces(scene, library)
                for v, unit in enumerate(ids):
                    noise, draw, removal = _seeds(config, level, k, v)
                    records = view_records(
                        scene, library, config.view_config(v), config.mode(v),
                        config.views.n_candidates, (noise, draw), object_ids, unit,
                        n_faces=n_faces,
                    )  # fmt: skip
                    writer.write_unit(unit, "train", records)
                    computed += 1
                    if v + 1 == per_scene or len(scene.objects) <= 1:
                        break
                    index = int(np.random.default_rng(removal).integers(len(scene.objects)))
                    scene = remove_object(scene, index, library)
        totals = writer.finish()
    return {**totals, "computed_views": computed, "seconds": time.perf_counter() - clock}

"""The clutter-removal benchmark: the paper's Table II (static grasping, Levels 1–9) in simulation.

`run_benchmark(config, out)` makes every scene first and saves it (`out/scenes/`), so every
method sees the same clutters, then runs one round (`loop.run_round`) per method and scene, and
writes:

  config.json            the resolved config (a restart with another config is refused)
  scenes/L{level}-{k}.json       the initial scenes
  rounds/{method}/L{level}-{k}.json   each finished round with all its attempts
  attempts.jsonl         every attempt, one JSON line each (method, level, clutter, …)
  table.csv, table.md    per method × level: attempts, successes, grasp success rate with its
                         95 % Wilson interval, objects, removed, declutter rate, and the paper's
                         Table II figure beside it
  timings.csv            per method: median seconds of each stage of a control step
  pictures/{method}/L{level}-{k}.png  the initial scene (top and side), attempts numbered and
                         coloured by outcome

With an `[approach]` section the gripper moves to the grasp in the scene (`reactive`). Its
`mode`, `offset_mm` and `conveyor_mm_s` may be lists: every combination (a condition) runs on
the same clutters with the same seeds, its rounds under `rounds/{method}/{condition}/` (and its
pictures likewise), a row each in the tables, and

  levels.png             success per level, a bar per method and condition, the paper's figures
                         as markers (the Fig. 17 form)
  motion.png, motion.md  where an offset or a speed is swept: success over all levels against
                         it, a line per mode (the Fig. 16 form)
  videos/…/L{level}-{k}.gif  the first `videos` rounds filmed (`video.record_round`)

A round's file is written atomically when it ends: killed and restarted with the same config and
folder, the benchmark skips finished rounds and ends with the same files (rounds are
deterministic given their seeds). Rounds are independent: `backend="ray"` runs them on Ray
workers (each loads the models once).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import itertools
import json
import math
import os
import statistics
import warnings
from collections import Counter
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Literal

import numpy as np

from vacgrasp_jax._deprecation import warn
from vacgrasp_jax.data.config import ConfigError, config_to_dict, load_config
from vacgrasp_jax.errors import VacgraspError
from vacgrasp_jax.files import atomic_write_bytes, write_json
from vacgrasp_jax.grasping.collision import CollisionConfig
from vacgrasp_jax.grasping.judge import JudgeConfig
from vacgrasp_jax.grasping.loop import Env, RoundConfig, RoundResult, run_round
from vacgrasp_jax.grasping.policies import METHODS, make_policy
from vacgrasp_jax.grasping.reactive import ApproachConfig, ApproachError
from vacgrasp_jax.grasping.scenes import (
    LEVELS,
    Scene,
    SceneConfig,
    load_scene,
    make_scene,
    object_library,
    save_scene,
)
from vacgrasp_jax.grasping.view import ViewConfig

__all__ = [
    "PAPER_TABLE_II",
    "BenchmarkConfig",
    "BenchmarkError",
    "run_benchmark",
    "summarize",
    "wilson_interval",
]

# Paper Table II, static grasping success rates [%] at Levels 1–9; None: "< 33.3 %".
PAPER_TABLE_II = {
    "center": (100.0, 64.1, 46.3, 83.3, None, None, 59.5, None, None),
    "dexnet3": (100.0, 90.9, 80.6, 84.7, 67.6, 51.0, 66.7, 48.1, None),
    "cnn-se2": (100.0, 92.6, 82.0, 92.6, 72.5, 60.2, 73.5, 59.5, 48.5),
    "cnn-se3": (100.0, 96.2, 83.3, 94.3, 73.5, 61.7, 76.9, 61.7, 49.0),
    "gacnn-se2": (100.0, 100.0, 94.3, 96.2, 84.7, 71.4, 90.9, 74.6, 63.3),
    "gacnn-se3": (100.0, 100.0, 96.2, 96.2, 86.2, 73.5, 92.6, 76.9, 64.1),
}


# Paper Fig. 17 (text): multi-view's gain [points] over the static camera's GA-CNN SE(3), at the
# levels where the paper states it.
PAPER_MULTIVIEW_GAIN = {5: 4.7, 6: 9.8, 8: 3.7, 9: 4.4}


class BenchmarkError(VacgraspError, ValueError):
    """A benchmark that cannot run as configured (one line)."""


@dataclasses.dataclass(frozen=True)
class ObjectsSection:
    """[objects]: where the clutters' meshes come from.

    Attributes:
      source: "embedded", or a mesh folder (as synthesis' `objects.source`).
      names: the objects to draw from; empty: `held_out_from`'s test objects, or all.
      held_out_from: a synthesis config (TOML) whose `split.test_objects` are the default objects:
        the networks never trained on them. Relative paths are taken from the working directory.
      units: the folder's unit.
    """

    source: str = "embedded"
    names: tuple[str, ...] = ()
    held_out_from: str = ""
    units: Literal["m", "mm"] = "m"


@dataclasses.dataclass(frozen=True)
class ScenesSection:
    """[scenes]: Table I clutters (see `scenes.SceneConfig`).

    Attributes:
      levels: the levels to run.
      n_clutters: clutters per level (paper: 5).
      n_objects: objects per clutter (paper: 10).
      first_seed: scene k of a level has seed first_seed + k.
      scale: [min, max] uniform rescaling of each object.
      pieces: collision shapes, "coacd" or "hull".
    """

    levels: tuple[int, ...] = LEVELS
    n_clutters: int = 5
    n_objects: int = 10
    first_seed: int = 0
    scale: tuple[float, float] = (0.8, 1.2)
    pieces: Literal["coacd", "hull"] = "coacd"

    def check(self) -> None:
        """Raise `ConfigError` (key `scenes.…`) for levels outside 1–9 or counts below 1."""
        bad_levels = [lv for lv in self.levels if lv not in LEVELS]
        if bad_levels or not self.levels:
            raise ConfigError(f"scenes.levels: must be among 1–9, got {list(self.levels)}")
        for key, value in (("n_clutters", self.n_clutters), ("n_objects", self.n_objects)):
            if value < 1:
                raise ConfigError(f"scenes.{key}: must be >= 1, got {value}")

    def scene_config(self) -> SceneConfig:
        return SceneConfig(
            n_objects=self.n_objects,
            n_clutters=self.n_clutters,
            scale=tuple(self.scale),
            pieces=self.pieces,
        )


@dataclasses.dataclass(frozen=True)
class MethodsSection:
    """[methods]: the policies compared and their models.

    Attributes:
      names: methods (`policies.METHODS`).
      gacnn, cnn: the networks: a bundled model name ("gacnn", "cnn") or a run/checkpoint folder.
      n_candidates: candidates per view (the paper's loop: up to 5,000).
      collision_filter: every method ranks only candidates its gripper reaches without collision
        with the observed cloud and the table (`grasping.collision`).
      max_tilt_deg: [deg] the filter's largest approach angle from straight down.
      clearance_mm: [mm] the filter checks the gripper's body this much wider than it is.
    """

    names: tuple[str, ...] = METHODS
    gacnn: str = "gacnn"
    cnn: str = "cnn"
    n_candidates: int = 512
    collision_filter: bool = True
    max_tilt_deg: float = 45.0
    clearance_mm: float = 5.0


@dataclasses.dataclass(frozen=True)
class RoundsSection:
    """[rounds]: see `loop.RoundConfig`."""

    max_consecutive_failures: int = 2
    max_attempts: int = 0


@dataclasses.dataclass(frozen=True)
class CameraSection:
    """[camera]: the static camera (`view.ViewConfig`): height above the table [m], depth noise
    σ [m]."""

    height: float = 0.85
    noise: float = 0.002


@dataclasses.dataclass(frozen=True)
class JudgeSection:
    """[judge]: the judge's seal and path (`judge.JudgeConfig`, the same for every method).

    Attributes:
      seal_model: "ring" (the enclosed contact ring) or "pressure" (p ≥ min_pressure).
      min_pressure: the "pressure" model's cut.
      pre_grasp: [m] the pad's distance from the contact at the pre-grasp pose.
    """

    seal_model: Literal["ring", "pressure"] = "ring"
    min_pressure: float = 0.8
    pre_grasp: float = 0.05


Mode = Literal["teleport", "open", "closed", "wrist", "multiview"]

# A benchmark mode: the approach's loop, where its global choice is planned, and the wrist
# camera's tilt at its home pose: straight down where it is the only camera (an SE(2) grasp
# approaches along the camera's axis); beside the static camera above, 30° aside, to see the
# objects' sides that the static camera cannot.
_MODES = {
    "open": ("open", "static", 0.0),
    "closed": ("closed", "static", 0.0),
    "wrist": ("closed", "wrist", 0.0),
    "multiview": ("closed", "both", 30.0),
}


@dataclasses.dataclass(frozen=True)
class Condition:
    """One way the benchmark's methods get to their grasps: a mode and how things move.

    `name` tells the benchmark's conditions apart in its tables and folders (the values of the
    swept keys, e.g. "closed-1.33mm"); "" where the benchmark has one condition."""

    mode: str
    offset_mm: float = 0.0
    conveyor_mm_s: float = 0.0
    name: str = ""


def _listed(value) -> tuple:
    return value if isinstance(value, tuple) else (value,)


@dataclasses.dataclass(frozen=True)
class ApproachSection:
    """[approach]: how the gripper gets to the chosen grasp (`reactive.ApproachConfig`).

    `mode`, `offset_mm` and `conveyor_mm_s` take one value or a list: the benchmark runs every
    combination of them (its conditions, `conditions`) on the same clutters, side by side.

    Attributes:
      mode: "teleport" (the judge puts the pad on the static camera's choice: the static
        benchmark), "open" (the gripper moves there in the scene, blind: the static camera only),
        "closed" (the static camera's global choice, then re-planning on the wrist camera's views
        at `rate`), "wrist" (the wrist camera only: the global choice from its home view too) or
        "multiview" (the global choice from both cameras' views, then the wrist camera's).
      rate: control steps a second [Hz].
      speed: [m/s] the gripper's largest speed.
      offset_mm: the paper's ‖P_σ‖, a random planar offset of the gripper a control step [mm].
      conveyor_mm_s: [mm/s] the whole clutter slides along +x at this speed during each
        approach (objects that really move).
      n_candidates: candidates a wrist view.
      force_threshold: [N] the contact force that stops the descent.
      realtime: charge each control step's measured planning time to the simulated clock
        (`ApproachConfig.realtime`; a run then depends on the machine's speed).
    """

    mode: Mode | tuple[Mode, ...] = "teleport"
    rate: float = 15.0
    speed: float = 0.25
    offset_mm: float | tuple[float, ...] = 0.0
    conveyor_mm_s: float | tuple[float, ...] = 0.0
    n_candidates: int = 64
    force_threshold: float = 5.0
    realtime: bool = False

    def conditions(self) -> tuple[Condition, ...]:
        """Every combination of the listed modes, offsets and conveyor speeds (teleport once:
        nothing moves under a teleported pad)."""
        axes = (_listed(self.mode), _listed(self.offset_mm), _listed(self.conveyor_mm_s))
        for key, values in zip(("mode", "offset_mm", "conveyor_mm_s"), axes):
            if not values or len(set(values)) != len(values):
                raise ConfigError(f"approach.{key}: give at least one value, each once")
        out = []
        for mode, offset, conveyor in itertools.product(*axes):
            if mode == "teleport":
                if any(c.mode == "teleport" for c in out):
                    continue
                offset = conveyor = 0.0
            parts = [mode] if len(axes[0]) > 1 else []
            if mode != "teleport":
                parts += [f"{offset:g}mm"] if len(axes[1]) > 1 else []
                parts += [f"{conveyor:g}mm_s"] if len(axes[2]) > 1 else []
            out.append(Condition(mode, offset, conveyor, "-".join(parts)))
        return tuple(out)

    def config(self, condition: Condition | None = None) -> ApproachConfig | None:
        """The approach of `condition` (default: the first), None for "teleport"."""
        condition = condition or self.conditions()[0]
        if condition.mode == "teleport":
            return None
        loop, first_view, tilt = _MODES[condition.mode]
        return ApproachConfig(
            mode=loop, first_view=first_view, home_tilt_deg=tilt, rate=self.rate, speed=self.speed,
            offset_mm=condition.offset_mm, conveyor=(condition.conveyor_mm_s / 1000.0, 0.0),
            n_candidates=self.n_candidates, force_threshold=self.force_threshold,
            realtime=self.realtime,
        )  # fmt: skip


@dataclasses.dataclass(frozen=True)
class BenchmarkConfig:
    seed: int = 0
    objects: ObjectsSection = ObjectsSection()
    scenes: ScenesSection = ScenesSection()
    methods: MethodsSection = MethodsSection()
    rounds: RoundsSection = RoundsSection()
    camera: CameraSection = CameraSection()
    judge: JudgeSection = JudgeSection()
    approach: ApproachSection = ApproachSection()

    def __post_init__(self):
        bad = [m for m in self.methods.names if m not in METHODS]
        if bad:
            raise ConfigError(f"methods.names: unknown {bad} (known: {', '.join(METHODS)})")
        if len(set(self.methods.names)) != len(self.methods.names):
            raise ConfigError("methods.names: a method is listed twice")
        self.scenes.check()
        for key, value in (
            ("methods.n_candidates", self.methods.n_candidates),
            ("rounds.max_consecutive_failures", self.rounds.max_consecutive_failures),
        ):
            if value < 1:
                raise ConfigError(f"{key}: must be >= 1, got {value}")
        if not 0 < self.methods.max_tilt_deg <= 180:
            raise ConfigError(
                f"methods.max_tilt_deg: must be in (0, 180], got {self.methods.max_tilt_deg}"
            )
        for key, value in (
            ("methods.clearance_mm", self.methods.clearance_mm),
            ("judge.pre_grasp", self.judge.pre_grasp),
            ("judge.min_pressure", self.judge.min_pressure),
        ):
            if not value >= 0:
                raise ConfigError(f"{key}: must be >= 0, got {value}")
        try:
            for condition in self.approach.conditions():
                self.approach.config(condition)
        except ApproachError as error:
            raise ConfigError(f"approach: {str(error).removeprefix('ApproachConfig: ')}") from None

    def scene_config(self) -> SceneConfig:
        return self.scenes.scene_config()

    def judge_config(self) -> JudgeConfig:
        j = self.judge
        return JudgeConfig(
            seal_model=j.seal_model, min_pressure=j.min_pressure, pre_grasp=j.pre_grasp
        )

    def collision_config(self) -> CollisionConfig | None:
        if not self.methods.collision_filter:
            return None
        tilt = math.radians(self.methods.max_tilt_deg)
        clearance = self.methods.clearance_mm / 1000.0
        return CollisionConfig(judge=self.judge_config(), max_tilt=tilt, clearance=clearance)

    def view_config(self) -> ViewConfig:
        base = ViewConfig()
        camera = base.camera.replace(noise=float(self.camera.noise))
        return dataclasses.replace(base, camera=camera, height=self.camera.height)


def load_benchmark_config(path: str | os.PathLike | None, overrides: Sequence[str] = ()):
    """`BenchmarkConfig` from a TOML file (None: the defaults) and `key=value` overrides."""
    return load_config(path, overrides, schema=BenchmarkConfig)


# -------------------------------------------------------------------------------------------------
# Statistics.


def wilson_interval(successes: int, trials: int, z: float = 1.959964) -> tuple[float, float]:
    """The 95 % Wilson score interval of a success rate (0, 1 for no trials)."""
    if trials == 0:
        return 0.0, 1.0
    p = successes / trials
    denominator = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denominator
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denominator
    return max(0.0, centre - half), min(1.0, centre + half)


# -------------------------------------------------------------------------------------------------
# Objects, scenes, models.


def _objects(config: BenchmarkConfig):
    section = config.objects
    folder = None if section.source == "embedded" else section.source
    if folder is not None and not Path(folder).is_dir():
        raise BenchmarkError(f"objects.source: {folder} is not a folder")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        library = object_library(folder, units=section.units)
    names = list(section.names)
    if not names and section.held_out_from:
        from vacgrasp_jax.data.config import SynthesisConfig

        path = Path(section.held_out_from)
        names = list(load_config(path, schema=SynthesisConfig).split.test_objects)
        if not names:
            raise BenchmarkError(f"objects.held_out_from: {path} names no test objects")
    if names:
        missing = [n for n in names if n not in library]
        if missing:
            raise BenchmarkError(f"objects: {missing} not in {section.source}")
        library = {n: library[n] for n in sorted(names)}
    return library, section.source


def _scene_path(out: Path, level: int, k: int) -> Path:
    return out / "scenes" / f"L{level}-{k}.json"


def _make_scenes(config, library, source, out: Path, say) -> dict[tuple[int, int], Scene]:
    scene_config = config.scene_config()
    scenes = {}
    for level in config.scenes.levels:
        for k in range(config.scenes.n_clutters):
            path = _scene_path(out, level, k)
            if path.exists():
                scenes[level, k] = load_scene(path)
                continue
            say(f"scene: level {level}, clutter {k + 1}/{config.scenes.n_clutters}")
            scene = make_scene(level, config.scenes.first_seed + k, library, scene_config)
            scene = dataclasses.replace(scene, source=source)
            path.parent.mkdir(parents=True, exist_ok=True)
            save_scene(scene, path)
            scenes[level, k] = scene
    return scenes


_MODELS: dict[str, object] = {}


def _models(config: BenchmarkConfig) -> dict[str, object]:
    from vacgrasp_jax.learn.checkpoint import load_model

    wanted = {m.partition("-")[0] for m in config.methods.names} & {"gacnn", "cnn"}
    models = {}
    for network in sorted(wanted):
        where = getattr(config.methods, network)
        if where not in _MODELS:
            _MODELS[where] = load_model(where)
        models[network] = _MODELS[where]
    return models


def _round_seed(config: BenchmarkConfig, level: int, k: int) -> int:
    return int(np.random.SeedSequence([config.seed, level, k]).generate_state(1)[0])


# -------------------------------------------------------------------------------------------------
# Rounds.


def _round_path(out: Path, method: str, level: int, k: int, condition: str = "") -> Path:
    return out / "rounds" / method / condition / f"L{level}-{k}.json"


def _arms(config: BenchmarkConfig):
    """(method, condition) of every row of the tables, in order."""
    return [(m, c) for m in config.methods.names for c in config.approach.conditions()]


def _video_path(out: Path, method: str, level: int, k: int, condition: str = "") -> Path:
    return out / "videos" / method / condition / f"L{level}-{k}.gif"


def _run_one(config: BenchmarkConfig, library, scene: Scene, method: str, level: int, k: int,
             condition: Condition | None = None, video: Path | None = None):  # fmt: skip
    """One round as its record; with `video`, its video written there (`video.record_round`)."""
    condition = condition or config.approach.conditions()[0]
    policy = make_policy(
        method,
        models=_models(config),
        n_candidates=config.methods.n_candidates,
        collision=config.collision_config(),
    )
    approach = config.approach.config(condition)
    wrist = None
    if approach is not None and approach.mode == "closed":
        wrist = make_policy(
            method,
            models=_models(config),
            n_candidates=approach.n_candidates,
            collision=config.collision_config(),
        )
    env = Env(
        library=library,
        view=config.view_config(),
        judge=config.judge_config(),
        approach=approach,
        wrist_policy=wrist,
    )
    rounds = RoundConfig(
        max_consecutive_failures=config.rounds.max_consecutive_failures,
        max_attempts=config.rounds.max_attempts,
    )
    seed = _round_seed(config, level, k)
    if video is not None:
        from vacgrasp_jax.grasping.video import record_round

        result = record_round(policy, scene, env, video, rounds, seed=seed)
    else:
        result = run_round(policy, scene, env, rounds, seed=seed)
    return _round_record(result, method, level, k, scene, condition.name)


def _round_record(result: RoundResult, method: str, level: int, k: int, scene: Scene,
                  condition: str = "") -> dict:  # fmt: skip
    return {
        "method": method,
        "condition": condition,
        "level": level,
        "clutter": k,
        "scene_seed": scene.seed,
        "objects": result.objects,
        "removed": list(result.removed),
        "successes": result.successes,
        "attempts": [a.to_dict() for a in result.attempts],
        "ended": result.ended,
    }


def _every(config, scenes):
    """Every round, as (method, condition, level, clutter, scene), levels first."""
    for level in config.scenes.levels:
        for k in range(config.scenes.n_clutters):
            for method, condition in _arms(config):
                yield method, condition, level, k, scenes[level, k]


def _pending(config, out: Path, scenes):
    for method, condition, level, k, scene in _every(config, scenes):
        if not _round_path(out, method, level, k, condition.name).exists():
            yield method, condition, level, k, scene


def run_benchmark(
    config: BenchmarkConfig,
    out: str | os.PathLike,
    *,
    backend: Literal["local", "ray"] = "local",
    workers: int = 1,
    progress: Callable[[str], None] | None = None,
    bar: Callable[[int, int], Callable[[], None]] | None = None,
    videos: int = 0,
) -> dict:
    """Run (or resume) the benchmark into `out`; returns the summary (see `summarize`).

    Args:
      config: the benchmark.
      out: its folder (made if missing; a folder of another config is refused).
      backend: "local" (this process) or "ray" (rounds on Ray workers); "serial", its name
        before 0.2, still means "local", with a DeprecationWarning.
      workers: Ray workers.
      progress: called with a line of text at each stage.
      bar: called once with (rounds done, rounds in all); returns a callable to call after each
        round (a tqdm bar's `update`).
      videos: the first this many rounds (levels first, then clutters, methods and conditions)
        are also written as videos, `videos/{method}/[{condition}/]L{level}-{k}.gif`
        (`video.record_round`); a finished round without its video is run again to make it
        (rounds are deterministic given their seeds).
    Raises:
      BenchmarkError: the folder holds another config, bad objects, no Ray.
    """
    if backend == "serial":
        warn('run_benchmark: backend "serial" is deprecated; use "local"')
        backend = "local"
    if backend not in ("local", "ray"):
        raise BenchmarkError(f"backend must be 'local' or 'ray', got {backend!r}")
    say = progress or (lambda _: None)
    out = Path(out)
    resolved = config_to_dict(config)
    saved = out / "config.json"
    if saved.exists():
        if json.loads(saved.read_text()) != resolved:
            raise BenchmarkError(
                f"{out} holds a benchmark of another config (config.json differs): use another --out"
            )
    else:
        write_json(saved, resolved)
    library, source = _objects(config)
    scenes = _make_scenes(config, library, source, out, say)
    todo = list(_pending(config, out, scenes))
    filmed = list(itertools.islice(_every(config, scenes), videos))
    keys = {(m, c.name, lv, k) for m, c, lv, k, _ in filmed}
    total = len(config.scenes.levels) * config.scenes.n_clutters * len(_arms(config))
    tick = bar(total - len(todo), total) if bar is not None else (lambda: None)
    if backend == "ray" and todo:
        _run_ray(config, library, todo, out, workers, tick)
    else:
        for method, condition, level, k, scene in todo:
            label = f"{method} {condition.name}".strip()
            say(f"round: {label}, level {level}, clutter {k + 1}")
            video = None
            if (method, condition.name, level, k) in keys:
                video = _video_path(out, method, level, k, condition.name)
            record = _run_one(config, library, scene, method, level, k, condition, video)
            write_json(_round_path(out, method, level, k, condition.name), record)
            tick()
    for method, condition, level, k, scene in filmed:
        video = _video_path(out, method, level, k, condition.name)
        if not video.exists():
            label = f"{method} {condition.name}".strip()
            say(f"video: {label}, level {level}, clutter {k + 1}")
            _run_one(config, library, scene, method, level, k, condition, video)
    return write_results(config, out, library)


def _run_ray(config, library, todo, out: Path, workers: int, tick) -> None:
    try:
        import ray
    except ImportError:
        raise BenchmarkError("backend 'ray' needs Ray: pip install 'vacgrasp_jax[ray]'") from None
    ray.init(num_cpus=max(1, workers), ignore_reinit_error=True, log_to_driver=False)
    remote = ray.remote(_run_one)
    config_ref, library_ref = ray.put(config), ray.put(library)
    pending = {
        remote.remote(config_ref, library_ref, scene, method, level, k, condition): (
            method, level, k, condition.name
        )
        for method, condition, level, k, scene in todo
    }  # fmt: skip
    while pending:
        done, _ = ray.wait(list(pending), num_returns=1)
        method, level, k, name = pending.pop(done[0])
        write_json(_round_path(out, method, level, k, name), ray.get(done[0]))
        tick()


# -------------------------------------------------------------------------------------------------
# Results.


def _records(config: BenchmarkConfig, out: Path) -> list[dict]:
    records = []
    for method, condition in _arms(config):
        for level in config.scenes.levels:
            for k in range(config.scenes.n_clutters):
                path = _round_path(out, method, level, k, condition.name)
                if path.exists():
                    record = json.loads(path.read_text())
                    record.setdefault("condition", "")
                    records.append(record)
    return records


def summarize(config: BenchmarkConfig, records: list[dict]) -> list[dict]:
    """Rows per method × condition × level (and over all levels, level "all")."""
    rows = []
    for method, condition in _arms(config):
        mine = [
            r for r in records
            if r["method"] == method and r.get("condition", "") == condition.name
        ]  # fmt: skip
        for level in (*config.scenes.levels, "all"):
            group = [r for r in mine if level == "all" or r["level"] == level]
            attempts = sum(len(r["attempts"]) for r in group)
            successes = sum(r["successes"] for r in group)
            # Attempts at an object no grasp of the pad holds (`JudgeWorld.holdable`).
            beyond = sum(
                a["outcome"].get("target_holdable") is False for r in group for a in r["attempts"]
            )
            objects = sum(r["objects"] for r in group)
            removed = sum(len(r["removed"]) for r in group)
            low, high = wilson_interval(successes, attempts)
            paper = PAPER_TABLE_II.get(method)
            paper_value = "" if paper is None or level == "all" else paper[level - 1]
            rows.append(
                {
                    "method": method,
                    "condition": condition.name,
                    "mode": condition.mode,
                    "offset_mm": condition.offset_mm,
                    "conveyor_mm_s": condition.conveyor_mm_s,
                    "level": level,
                    "rounds": len(group),
                    "attempts": attempts,
                    "successes": successes,
                    "success_rate": round(100 * successes / attempts, 1) if attempts else None,
                    "beyond_gripper": beyond,
                    "success_rate_holdable": round(100 * successes / (attempts - beyond), 1)
                    if attempts > beyond
                    else None,
                    "ci_low": round(100 * low, 1),
                    "ci_high": round(100 * high, 1),
                    "objects": objects,
                    "removed": removed,
                    "declutter_rate": round(100 * removed / objects, 1) if objects else None,
                    "paper_success_rate": "<33.3" if paper_value is None else paper_value,
                    "failures": _failures(group),
                    "candidates": _median(
                        [a["n_candidates"] for r in group for a in r["attempts"]]
                    ),
                }
            )
    return rows


def _failures(records: list[dict]) -> str:
    """The failed attempts' reasons, most frequent first: "no seal 3, missed 1"."""
    reasons = Counter(
        a["outcome"].get("reason", "?") for r in records for a in r["attempts"]
        if not a["outcome"].get("success", False)
    )  # fmt: skip
    return ", ".join(f"{reason} {n}" for reason, n in reasons.most_common())


def _label(method: str, condition: Condition, config: BenchmarkConfig) -> str:
    name = condition.name
    return (
        " · ".join(filter(None, (method if len(config.methods.names) > 1 else "", name))) or method
    )


def _motion_panels(config: BenchmarkConfig, rows: list[dict]):
    """The Fig. 16 form: for each swept motion (offset, conveyor), success over all levels
    against it, one series per method and mode, the other motion at its first value."""
    section = config.approach
    offsets, conveyors = _listed(section.offset_mm), _listed(section.conveyor_mm_s)
    swept = [(key, label, other, first)
             for key, label, values, other, first in (
                 ("offset_mm", "‖P_σ‖ [mm / control step]", offsets, "conveyor_mm_s", conveyors[0]),
                 ("conveyor_mm_s", "conveyor [mm/s]", conveyors, "offset_mm", offsets[0]))
             if len(values) > 1]  # fmt: skip
    panels = []
    for key, xlabel, other, first in swept:
        series = {}
        for method in config.methods.names:
            for mode in _listed(section.mode):
                if mode == "teleport":
                    continue
                points = [
                    (r[key], r) for r in rows
                    if r["method"] == method and r["mode"] == mode and r["level"] == "all"
                    and r[other] == first
                ]  # fmt: skip
                label = f"{method} {mode}" if len(config.methods.names) > 1 else mode
                series[label] = sorted(points, key=lambda p: p[0])
        panels.append((xlabel, series))
    return panels


def _motion_md(panels) -> str:
    lines = ["Grasp success over all levels against how things move (95 % Wilson interval).", ""]
    for xlabel, series in panels:
        lines += [f"| {xlabel} | series | successes / attempts | success rate [%] | failures |",
                  "|---|---|---|---|---|"]  # fmt: skip
        for label, points in series.items():
            for x, r in points:
                rate = "–" if r["success_rate"] is None else (
                    f"{r['success_rate']:.1f} ({r['ci_low']:.0f}–{r['ci_high']:.0f})"
                )  # fmt: skip
                lines.append(f"| {x:g} | {label} | {r['successes']}/{r['attempts']} | {rate} | "
                             f"{r['failures'] or '—'} |")  # fmt: skip
        lines.append("")
    return "\n".join(lines)


def _figures(config: BenchmarkConfig, out: Path, rows: list[dict]) -> None:
    """With more than one condition: success per level, one bar per method and condition
    (`levels.png`, the Fig. 17 form); with a motion swept, success against it (`motion.png` and
    `motion.md`, the Fig. 16 form)."""
    from vacgrasp_jax.viz import plot_success_against, plot_success_by_level

    arms = _arms(config)
    if len(arms) < 2:
        return
    series = {
        _label(method, condition, config): [
            r
            for r in rows
            if r["method"] == method and r["condition"] == condition.name and r["level"] != "all"
        ]  # fmt: skip
        for method, condition in arms
    }
    references = {}
    for method in config.methods.names:
        paper = PAPER_TABLE_II.get(method)
        if paper is None:
            continue
        static = {lv: v for lv, v in zip(LEVELS, paper) if v is not None}
        references[f"paper, {method} (Table II)"] = static
        if method == "gacnn-se3" and "multiview" in _listed(config.approach.mode):
            references["paper, multi-view (Fig. 17)"] = {
                lv: static[lv] + gain for lv, gain in PAPER_MULTIVIEW_GAIN.items()
            }
    plot_success_by_level(series, out / "levels.png", references=references)
    panels = _motion_panels(config, rows)
    if panels:
        plot_success_against(panels, out / "motion.png")
        atomic_write_bytes(out / "motion.md", _motion_md(panels).encode())


def _median(values):
    return statistics.median(values) if values else None


def _table_md(config: BenchmarkConfig, rows: list[dict]) -> str:
    levels = list(config.scenes.levels)
    head = "| method | " + " | ".join(f"L{lv}" for lv in levels) + " | all (DR) |"
    lines = [
        "Grasp success rate [%] (95 % Wilson interval) / the paper's Table II; last column: all "
        "levels, with the declutter rate.",
        "",
        head,
        "|---" * (len(levels) + 2) + "|",
    ]
    for method, condition in _arms(config):
        cells = []
        for lv in (*levels, "all"):
            row = next(
                r for r in rows
                if r["method"] == method and r["condition"] == condition.name and r["level"] == lv
            )  # fmt: skip
            if row["success_rate"] is None:
                cell = "–"
            else:
                cell = f"{row['success_rate']:.1f} ({row['ci_low']:.0f}–{row['ci_high']:.0f})"
            if lv == "all":
                dr = row["declutter_rate"]
                cell += f" (DR {dr:.0f})" if dr is not None else ""
            elif row["paper_success_rate"] != "":
                cell += f" / {row['paper_success_rate']}"
            cells.append(cell)
        label = f"{method} · {condition.name}" if condition.name else method
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    beyond = [r for r in rows if r["level"] == "all" and r["beyond_gripper"]]
    if beyond:
        lines += [
            "",
            "Attempts at objects beyond the gripper (no grasp of the pad holds them, "
            "`JudgeWorld.holdable`), and the success rate without them:",
            "",
        ]
        lines += [
            f"- {' · '.join(filter(None, (r['method'], r['condition'])))}: "
            f"{r['beyond_gripper']} of {r['attempts']} attempts; "
            f"{r['success_rate_holdable']} %"
            for r in beyond
        ]
    return "\n".join(lines) + "\n"


def _timings(config: BenchmarkConfig, records: list[dict]) -> list[dict]:
    rows = []
    for method, condition in _arms(config):
        attempts = [
            a for r in records
            if r["method"] == method and r["condition"] == condition.name for a in r["attempts"]
        ]  # fmt: skip
        stages = sorted({s for a in attempts for s in a["seconds"]})
        for stage in stages:
            values = [a["seconds"][stage] for a in attempts if stage in a["seconds"]]
            rows.append(
                {"method": method, "condition": condition.name, "stage": stage,
                 "median_s": round(_median(values), 4), "count": len(values)}
            )  # fmt: skip
    return rows


def _csv(rows: list[dict]) -> bytes:
    if not rows:
        return b""
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(rows[0]), lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return buffer.getvalue().encode()


def write_results(config: BenchmarkConfig, out: str | os.PathLike, library=None) -> dict:
    """Write attempts.jsonl, the tables, timings and pictures from the finished rounds in `out`."""
    out = Path(out)
    records = _records(config, out)
    lines = []
    for r in records:
        for a in r["attempts"]:
            head = {"method": r["method"], "condition": r["condition"], "level": r["level"],
                    "clutter": r["clutter"]}  # fmt: skip
            lines.append(json.dumps({**head, **a}))
    atomic_write_bytes(out / "attempts.jsonl", ("\n".join(lines) + "\n").encode())
    rows = summarize(config, records)
    atomic_write_bytes(out / "table.csv", _csv(rows))
    atomic_write_bytes(out / "table.md", _table_md(config, rows).encode())
    atomic_write_bytes(out / "timings.csv", _csv(_timings(config, records)))
    _figures(config, out, rows)
    if library is not None:
        _pictures(out, records, library)
    return {"rows": rows, "rounds": len(records)}


def _pictures(out: Path, records: list[dict], library) -> None:
    from vacgrasp_jax.viz import plot_round

    for r in records:
        path = out / "pictures" / r["method"] / r["condition"] / f"L{r['level']}-{r['clutter']}.png"
        if path.exists():
            continue
        path.parent.mkdir(parents=True, exist_ok=True)
        scene = load_scene(_scene_path(out, r["level"], r["clutter"]))
        label = " ".join(filter(None, (r["method"], r["condition"])))
        plot_round(scene, library, r["attempts"], path, title=f"{label}, level {r['level']}, "
                   f"clutter {r['clutter'] + 1}: {r['successes']}/{len(r['attempts'])} grasps")  # fmt: skip

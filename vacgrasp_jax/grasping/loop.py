"""The control step and a round of clutter removal.

A control step is `state, attempt = step(policy, state, env)`: observe the scene from the static
camera (or the wrist camera's home, or both: `ApproachConfig.first_view`), let the policy rank
grasps, choose the best, act (the judge executes it on the true scene) and, on success, remove the object and let the rest settle again (`scenes.remove_object`). Each
stage is timed. A failed attempt leaves the scene as it was (the judge lifts on a copy of the
physics), so the next step sees the same objects with a fresh noise and candidate draw.

A round (`run_round`) steps until the table is empty, after `max_consecutive_failures` failures in
a row (2, as VGN/GIGA), or after `max_attempts` attempts (default 2 × the objects: a method that
fails every other grasp still has room to clear the table). Every random draw of a round comes
from its seed: the same scene, policy, seed and library versions give the same attempts.
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import trimesh

from vacgrasp_jax.files import json_safe
from vacgrasp_jax.grasping.judge import JudgeConfig, JudgeWorld
from vacgrasp_jax.grasping.policies import Policy
from vacgrasp_jax.grasping.reactive import (
    ApproachConfig,
    approach_attempt,
    first_views,
    plan_views,
    shifted,
)
from vacgrasp_jax.grasping.scenes import Scene, remove_object
from vacgrasp_jax.grasping.view import ViewConfig, scene_faces

__all__ = ["Attempt", "Env", "RoundConfig", "RoundResult", "RoundState", "run_round", "step"]


@dataclasses.dataclass(frozen=True)
class RoundConfig:
    """When a round ends.

    Attributes:
      max_consecutive_failures: failures in a row that end it (VGN/GIGA: 2).
      max_attempts: attempts at most; 0 = twice the scene's objects.
    """

    max_consecutive_failures: int = 2
    max_attempts: int = 0


@dataclasses.dataclass(frozen=True)
class Env:
    """What a step needs besides the policy and the scene.

    Attributes:
      library: the scene's meshes by name, each in its own frame [m].
      view: the static camera.
      judge: the judge's gripper (pad and body), lift and thresholds.
      cache_dir: the collision-shape cache (`physics.convex_decomposition`).
      approach: None: the judge puts the pad on the chosen point (the static benchmark); else
        the gripper moves there in the scene (`reactive.approach_attempt`), in open or closed
        loop, and is judged where it got to.
      wrist_policy: the policy planning on the wrist views in closed loop.
      on_step: called after each control step of an approach (`reactive.approach_attempt`).
    """

    library: Mapping[str, trimesh.Trimesh]
    view: ViewConfig = ViewConfig()
    judge: JudgeConfig = JudgeConfig()
    cache_dir: str | os.PathLike | None | bool = True
    approach: ApproachConfig | None = None
    wrist_policy: Policy | None = None
    on_step: Callable | None = None


@dataclasses.dataclass(frozen=True)
class RoundState:
    """A round in progress: the scene as it is now and the counters."""

    scene: Scene
    seed: int
    attempts: int = 0
    consecutive_failures: int = 0
    removed: tuple[str, ...] = ()
    world: Any = None  # the judge's world of `scene` (rebuilt after a removal)
    n_faces: int = 0  # the round's first scene's faces: one render program for the round


@dataclasses.dataclass(frozen=True)
class Attempt:
    """One grasp attempt, as JSON data (`to_dict`)."""

    index: int
    objects: int
    point: tuple[float, ...] | None
    approach: tuple[float, ...] | None
    score: float | None
    n_candidates: int
    outcome: dict
    seconds: dict
    n_rejected: dict = dataclasses.field(default_factory=dict)  # by the collision filter

    @property
    def success(self) -> bool:
        return bool(self.outcome.get("success", False))

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class RoundResult:
    """A finished round: its attempts and why it ended ("cleared", "failures", "budget")."""

    attempts: tuple[Attempt, ...]
    objects: int
    removed: tuple[str, ...]
    ended: str

    @property
    def successes(self) -> int:
        return sum(a.success for a in self.attempts)


def _attempt_seeds(seed: int, attempt: int) -> tuple[int, int]:
    """Two independent seeds of an attempt: the camera's depth noise, and the policy's draws.

    One seed for both made the candidates exactly the pixels of largest noise (the Gumbel draw of
    `planning` and the noise of `camera.add_depth_noise` read the same random numbers)."""
    noise, plan = np.random.SeedSequence([int(seed), int(attempt)]).generate_state(2)
    return int(noise), int(plan)


def step(policy: Policy, state: RoundState, env: Env) -> tuple[RoundState, Attempt]:
    """One control step (observe → rank → choose → act → remove); see the module doc."""
    seconds: dict[str, float] = {}
    clock = time.perf_counter()

    def lap(stage: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        seconds[stage] = round(now - clock, 4)
        clock = now

    noise_seed, plan_seed = _attempt_seeds(state.seed, state.attempts)
    world = state.world
    if world is None:
        world = JudgeWorld.from_scene(
            state.scene, env.library, config=env.judge, cache_dir=env.cache_dir
        )
        lap("world")
    views = first_views(state.scene, env.library, env.view, env.approach, noise_seed, state.n_faces)
    lap("observe")
    ranked = plan_views(policy, views, plan_seed, world)
    for stage, s in ranked.seconds.items():
        if stage != "total":
            seconds[f"plan.{stage}"] = round(s, 4)
    lap("plan")
    moved = None
    if ranked.empty:
        outcome = {"success": False, "reason": "no candidate", "target": None}
        point = approach = score = None
    else:
        point, approach, score = ranked.centers[0], ranked.approaches[0], ranked.scores[0]
        if env.approach is not None:
            late = seconds.get("observe", 0.0) + seconds["plan"]
            moved, outcome = _move_and_judge(state, env, (point, approach), plan_seed, late, lap)
        else:
            outcome = json_safe(world.judge(point, approach).to_dict())
        for stage, s in outcome.pop("stage_s", {}).items():
            seconds[f"judge.{stage}"] = round(s, 4)
        lap("judge")
        if outcome["target"] is not None:
            # Beyond the gripper: no grasp of the pad holds this object (`JudgeWorld.holdable`;
            # the benchmark's bookkeeping, not the judge's: timed apart, once per object).
            outcome["target_name"] = state.scene.objects[outcome["target"]].name
            outcome["target_holdable"] = world.holdable(outcome["target"])
            lap("holdable")
    attempt = Attempt(
        index=state.attempts,
        objects=len(state.scene.objects),
        point=None if point is None else tuple(float(x) for x in point),
        approach=None if approach is None else tuple(float(x) for x in approach),
        score=None if score is None else float(score),
        n_candidates=ranked.n_candidates,
        n_rejected=dict(ranked.n_rejected),
        outcome=outcome,
        seconds=seconds,
    )
    if moved is not None:
        # The gripper moved things: the round goes on in the scene it left.
        state = dataclasses.replace(state, scene=moved[0])
        world = moved[1]
    if attempt.success:
        target = int(outcome["target"])
        name = state.scene.objects[target].name
        scene = remove_object(state.scene, target, env.library, cache_dir=env.cache_dir)
        lap("remove")
        state = dataclasses.replace(
            state,
            scene=scene,
            attempts=state.attempts + 1,
            consecutive_failures=0,
            removed=(*state.removed, name),
            world=None,
        )
    else:
        state = dataclasses.replace(
            state,
            attempts=state.attempts + 1,
            consecutive_failures=state.consecutive_failures + 1,
            world=world,
        )
    return state, attempt


def _move_and_judge(state: RoundState, env: Env, first, seed: int, late: float, lap):
    """Move the gripper to the grasp `first`, planned `late` seconds ago, and judge it where it
    got to (`Env.approach`): (the scene the round goes on in, its judge's world where the judged
    one serves, else None), and the outcome with the approach's log."""
    result = approach_attempt(
        state.scene, env.library, first, env.wrist_policy, env.approach, env.judge, env.view,
        seed=seed, cache_dir=env.cache_dir, late=late, on_step=env.on_step,
    )  # fmt: skip
    lap("approach")
    world = JudgeWorld.from_scene(
        result.scene, env.library, config=env.judge, cache_dir=env.cache_dir
    )
    if result.stopped == "collision":
        outcome = {"success": False, "reason": "collision", "target": None}
    else:
        outcome = json_safe(world.judge(result.center, result.approach).to_dict())
    outcome["approach"] = json_safe(
        {"stopped": result.stopped, "collided": result.collided, "reached": result.center,
         "reached_approach": result.approach, "steps": result.steps}
    )  # fmt: skip
    # On a conveyor the robot follows the belt between attempts: the next attempt starts with
    # the clutter back where the static camera saw it, less what the gripper did to it.
    if result.carried.any():
        return (shifted(result.scene, -result.carried), None), outcome
    return (result.scene, world), outcome


def run_round(
    policy: Policy,
    scene: Scene,
    env: Env,
    config: RoundConfig = RoundConfig(),
    seed: int = 0,
    on_attempt: Callable[[Attempt], None] | None = None,
) -> RoundResult:
    """Clear one clutter with one policy (see the module doc for when it ends)."""
    budget = config.max_attempts or 2 * len(scene.objects)
    state = RoundState(scene=scene, seed=seed, n_faces=scene_faces(scene, env.library))
    attempts: list[Attempt] = []
    # Objects that left the table while others were removed count as not removed.
    ended = "cleared"
    while state.scene.objects:
        if state.consecutive_failures >= config.max_consecutive_failures:
            ended = "failures"
            break
        if state.attempts >= budget:
            ended = "budget"
            break
        state, attempt = step(policy, state, env)
        attempts.append(attempt)
        if on_attempt is not None:
            on_attempt(attempt)
    return RoundResult(tuple(attempts), len(scene.objects), state.removed, ended)

"""Reactive grasping: a gripper that moves in the scene, a wrist camera, and a control loop.

`loop.step` plans once from the static camera and the judge puts the pad on the chosen point.
Here the pad gets there. One attempt (`approach_attempt`):

  1. The global choice comes from the static camera's view, as in `loop.step` (the same policy,
     seeds and collision filter), or (`first_view`) from the wrist camera's view at its home pose
     above the clutter (`home_pose`), or from both views' candidates pooled (`first_views`).
  2. The gripper (`physics.GripperBody`: the pad and cushion, and the rigid body behind them, the
     judge's `JudgeConfig` geometry) starts `start_distance` back along that grasp's approach and
     moves in the MuJoCo scene as a kinematic body at most `speed` fast, its speed changing by at
     most `accel` · dt a step. It pushes what it meets.
  3. At `rate` control steps a second, in closed loop: the wrist camera (`WRIST_L515`, mounted at
     `camera_offset` in the gripper's frame, looking along the approach) renders the scene as it
     now is; the policy plans on the pixels within `scope` of the current target (the paper's
     local window, about twice the pad), `n_candidates` of them, after moving the target with the
     object under it (the shift of its mask region's centroid since the last view); the new
     target is the best
     candidate, or among those within `tie` of the best the one nearest the last target, and the
     target moves toward it by `smoothing`; the gripper turns to the target's approach at once.
     Nearer than the camera's minimum range nothing is seen, and the target goes on at the
     object's estimated velocity. In open loop the target stays the static choice.
  4. Force–torque contact: the force the scene exerts on the gripper along its approach (MuJoCo's
     contact forces) stops the descent at `force_threshold`, and the vacuum goes on. The rigid
     body touching anything, the gripper reaching below the table, or the force coming more than
     a cushion's height (H) before the target, is a collision.
  5. The judge (`JudgeWorld.judge`) decides seal, lift and hold from where the pad got to, on
     the scene as the gripper left it.

Moving objects, the paper's protocol (eq. 15): each control step adds a planar offset of
`offset_mm` in a random direction to where the gripper really is, away from where the robot
believes it is (as the paper added it to the commanded pose). The wrist camera sees from the real
pose and the robot back-projects with the believed one, so in closed loop the target moves with
the offsets; in open loop nothing corrects them.

Objects that really move: with `conveyor` the whole clutter slides on the table at a constant
planar velocity during the approach. The target moves with the object under it between views,
and where the camera is too near to see, on at the object's estimated velocity.

Real time (`realtime`): a control step lasts as long as its observation and planning took where
that is longer than 1/`rate`, and the world (the conveyor, the gripper's motion) moves on
meanwhile, as dynamic-grasping benchmarks charge a planner's compute. A real-time attempt depends
on the machine's speed; otherwise everything random comes from the attempt's seed, and an attempt
is deterministic given it.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections import Counter
from typing import Literal

import numpy as np
from scipy import ndimage

from vacgrasp_jax.errors import VacgraspError
from vacgrasp_jax.geometry import frame_from_approach
from vacgrasp_jax.grasping.judge import JudgeConfig, JudgeWorld
from vacgrasp_jax.grasping.physics import GripperBody, _Simulation
from vacgrasp_jax.grasping.policies import RankedGrasps, collision_free
from vacgrasp_jax.grasping.scenes import Scene, scene_bodies
from vacgrasp_jax.grasping.view import SceneView, ViewConfig, observe_scene
from vacgrasp_jax.world.camera import Camera, look_at

__all__ = [
    "WRIST_L515",
    "WRIST_L515_HOME",
    "ApproachConfig",
    "ApproachError",
    "ApproachResult",
    "approach_attempt",
    "first_views",
    "gripper_body",
    "home_pose",
    "judge_reached",
    "near_the_path",
    "plan_views",
    "shifted",
    "wrist_pose",
]

# A RealSense L515-like depth camera at a quarter of its 1024 × 768 depth resolution (70° × 55°
# field of view) and its documented minimum range, 0.25 m.
WRIST_L515 = Camera(
    width=256,
    height=192,
    fx=128 / math.tan(math.radians(35.0)),
    fy=96 / math.tan(math.radians(27.5)),
    cx=127.5,
    cy=95.5,
    near=0.25,
    far=9.0,
    noise=0.002,
)


# The same camera at half its depth resolution, for the view from its home pose that a global
# choice is planned on (the whole table, once an attempt): 2.2 mm a pixel from 0.8 m.
WRIST_L515_HOME = WRIST_L515.replace(width=512, height=384, fx=2 * WRIST_L515.fx,
                                     fy=2 * WRIST_L515.fy, cx=255.5, cy=191.5)  # fmt: skip


class ApproachError(VacgraspError, ValueError):
    """A bad approach configuration."""


@dataclasses.dataclass(frozen=True)
class ApproachConfig:
    """How the gripper moves and looks (see the module doc). Lengths [m], times [s].

    Attributes:
      mode: "closed" (the wrist camera re-plans at every step) or "open" (the static choice).
      first_view: where the global choice is planned: "static" (the static camera), "wrist"
        (the wrist camera at `home_pose`: the wrist camera only) or "both" (the two views'
        candidates pooled, each checked against both clouds: multi-view).
      home_distance: [m] the wrist camera's distance from the table's centre at its home pose
        (0.8 m: its 70° × 55° sees the whole 0.8 m table).
      home_camera: the wrist camera's intrinsics there (its half resolution: the view is taken
        once an attempt).
      home_tilt_deg: [deg] its tilt there from straight down, toward +y (tilted, it sees the
        objects' sides facing -y, which a static camera above does not; an SE(2) grasp planned
        on its view approaches along its axis).
      realtime: charge each step's measured observation and planning time to the simulated
        clock where it is longer than a control step (see the module doc).
      rate: control steps a second of simulated time.
      speed: the gripper's largest speed [m/s] (the paper's 250 mm/s).
      accel: its largest change of speed [m/s²].
      start_distance: where it starts, back along the first grasp's approach from its contact.
      force_threshold: [N] the contact force along the approach that stops the descent.
      overshoot: it stops this far past the target without reaching the force (nothing there).
      camera: the wrist camera's intrinsics, range and noise.
      camera_offset: (3,) its position in the gripper's frame (origin the pad's centre, +z the
        approach): beside the body and behind the pad.
      scope: [m] the wrist view's candidates lie within this of the current target.
      cull: [m] the wrist view renders only the objects whose bounding spheres come within this
        of the approach's line (what the scope and the path's collision check can see).
      n_candidates: candidates a wrist view.
      tie: candidates within this of the best score are ties, broken by nearness to the target.
      track_window: [m] the target first moves with the object under it: the shift of the
        centroid of its region of the object mask, within this of the target, between views
        (where the region's size changes by more than 30 %, it is taken as another region).
      smoothing: the share of the way the target moves toward a new choice each step.
      offset_mm: the paper's ‖P_σ‖ [mm], a random planar offset of the real gripper a step.
      conveyor: (2,) [m/s] the whole clutter slides on the table at this planar velocity
        during the approach (objects that really move; the static view was taken before).
      velocity_gain: the share of each view's object shift that updates the object's estimated
        planar velocity (an exponential average), with which the target goes on moving where
        the camera is too near to see (0: it holds there).
      max_steps: an attempt gives up after this many control steps.
    """

    mode: Literal["closed", "open"] = "closed"
    first_view: Literal["static", "wrist", "both"] = "static"
    home_distance: float = 0.80
    home_camera: Camera = WRIST_L515_HOME
    home_tilt_deg: float = 0.0
    realtime: bool = False
    rate: float = 15.0
    speed: float = 0.25
    accel: float = 2.0
    start_distance: float = 0.30
    force_threshold: float = 5.0
    overshoot: float = 0.03
    camera: Camera = WRIST_L515
    camera_offset: tuple[float, float, float] = (0.0, 0.07, -0.22)
    scope: float = 0.05
    cull: float = 0.12
    n_candidates: int = 64
    tie: float = 0.02
    track_window: float = 0.15
    smoothing: float = 0.5
    offset_mm: float = 0.0
    conveyor: tuple[float, float] = (0.0, 0.0)
    velocity_gain: float = 0.5
    max_steps: int = 120

    def __post_init__(self):
        problems = []
        if self.mode not in ("closed", "open"):
            problems.append(f"mode must be 'closed' or 'open', got {self.mode!r}")
        if self.first_view not in ("static", "wrist", "both"):
            problems.append(
                f"first_view must be 'static', 'wrist' or 'both', got {self.first_view!r}"
            )
        if not 0 <= self.home_tilt_deg < 90:
            problems.append(f"home_tilt_deg must be in [0, 90), got {self.home_tilt_deg!r}")
        names = ("rate", "speed", "accel", "start_distance", "force_threshold", "scope", "cull",
                 "home_distance")  # fmt: skip
        for name in names:
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                problems.append(f"{name} must be > 0, got {value!r}")
        if not 0 <= self.velocity_gain <= 1:
            problems.append(f"velocity_gain must be in [0, 1], got {self.velocity_gain!r}")
        if len(self.conveyor) != 2 or not all(math.isfinite(v) for v in self.conveyor):
            problems.append(f"conveyor must be two finite speeds, got {self.conveyor!r}")
        if not 0 < self.smoothing <= 1:
            problems.append(f"smoothing must be in (0, 1], got {self.smoothing!r}")
        if not (math.isfinite(self.offset_mm) and self.offset_mm >= 0):
            problems.append(f"offset_mm must be >= 0, got {self.offset_mm!r}")
        if self.n_candidates < 1 or self.max_steps < 1:
            problems.append("n_candidates and max_steps must be >= 1")
        if problems:
            raise ApproachError("ApproachConfig: " + "; ".join(problems))

    @property
    def dt(self) -> float:
        return 1.0 / self.rate


@dataclasses.dataclass
class ApproachResult:
    """One attempt's approach: where the pad got to and why it stopped, and each control step.

    Attributes:
      center: (3,) the pad's centre when it stopped (the real one) [m].
      approach: (3,) its approach then.
      stopped: "contact" (the force threshold), "overshoot" (past the target without it),
        "collision" (the body touched something, or the gripper the table), or "steps".
      collided: what the gripper ran into, where it did: "table" or an object's index.
      steps: one record a control step: time [s], the real pad's centre and the gripper's
        approach (its pose, up to the round pad's roll), the target, the chosen candidate's
        score (None where the wrist saw nothing new), the wrench on the gripper (force (3,) [N],
        torque (3,) about the pad's centre [N m]), and the seconds its observation and planning
        took.
      scene: the scene as the gripper left it (objects it pushed moved, the conveyor's ride
        included).
      carried: (3,) [m] how far the conveyor carried the clutter during the approach.
    """

    center: np.ndarray
    approach: np.ndarray
    stopped: str
    collided: list
    steps: list[dict]
    scene: Scene
    carried: np.ndarray


def gripper_body(judge: JudgeConfig) -> GripperBody:
    """The judge's gripper geometry as a body that moves in the scene."""
    return GripperBody(
        pad_radius=judge.gripper.pad_radius,
        cushion=judge.gripper.band_height,
        body_radius=judge.body_radius,
        body_length=judge.body_length,
    )


def wrist_pose(center, frame, offset) -> np.ndarray:
    """(4, 4) camera-to-world pose of the wrist camera of a gripper whose pad's centre is at
    `center` (3,) with grasp frame `frame` (3, 3, rows the GCS axes): the camera looks along the
    approach (its +z), its image x along the grasp's x, from `offset` in the grasp frame."""
    frame = np.asarray(frame, np.float64)
    pose = np.eye(4)
    pose[:3, :3] = frame.T
    pose[:3, 3] = np.asarray(center, np.float64) + frame.T @ np.asarray(offset, np.float64)
    return pose


def _quaternion(frame: np.ndarray) -> np.ndarray:
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(frame.T, np.float64).reshape(-1))
    return q


def _posed(scene: Scene, sim: _Simulation) -> Scene:
    """The scene with its objects where the simulation has them."""
    objects = []
    for i, o in enumerate(scene.objects):
        position, quaternion = sim.pose(i)
        objects.append(
            dataclasses.replace(o, position=tuple(map(float, position)),
                                quaternion=tuple(map(float, quaternion)))
        )  # fmt: skip
    return dataclasses.replace(scene, objects=tuple(objects))


def near_the_path(scene: Scene, library, target, distance: float) -> Scene:
    """The scene's objects whose bounding spheres come within `distance` of the line through the
    target (center, approach): all that a wrist view of the target's neighbourhood and of the
    gripper's path needs (fewer faces to render)."""
    center, approach = (np.asarray(x, np.float64) for x in target)
    kept = []
    for o in scene.objects:
        sphere = library[o.name].bounding_sphere.primitive
        offset = np.asarray(o.position) + o.scale * np.asarray(sphere.center) - center
        # The sphere's centre in the world, up to the object's rotation of its centre: bound it.
        reach = o.scale * (sphere.radius + np.linalg.norm(sphere.center))
        across = np.linalg.norm(offset - np.dot(offset, approach) * approach)
        if across <= reach + distance:
            kept.append(o)
    return dataclasses.replace(scene, objects=tuple(kept))


def _object_at(observed, point, window: float):
    """The centroid (2,) [m] and size [pixels] of the object under `point` in a wrist view: the
    connected region of the object mask, within `window` of the point, holding the object pixel
    nearest it (None where the view has no object pixel there)."""
    near = observed.mask & (np.linalg.norm(observed.points - point, axis=-1) < window)
    if not near.any():
        return None
    labels, _ = ndimage.label(near, structure=np.ones((3, 3), bool))
    rows, cols = np.nonzero(near)
    nearest = np.argmin(np.linalg.norm(observed.points[rows, cols] - point, axis=1))
    region = labels == labels[rows[nearest], cols[nearest]]
    return observed.points[region][:, :2].mean(axis=0), int(region.sum())


def _track(target, ranked, config: ApproachConfig):
    """The next target (center, approach) and the chosen score, from a wrist view's ranked
    candidates."""
    center, approach = target
    best = ranked.scores[0]
    ties = np.flatnonzero(ranked.scores >= best - config.tie)
    pick = ties[np.argmin(np.linalg.norm(ranked.centers[ties] - center, axis=1))]
    a = config.smoothing
    new_center = center + a * (ranked.centers[pick] - center)
    new_approach = approach + a * (ranked.approaches[pick] - approach)
    return (new_center, new_approach / np.linalg.norm(new_approach)), float(ranked.scores[pick])


def home_pose(config: ApproachConfig) -> np.ndarray:
    """(4, 4) camera-to-world pose of the wrist camera at its home: `home_distance` from the
    table's centre, tilted `home_tilt_deg` from straight down toward +y, looking at the centre."""
    tilt = math.radians(config.home_tilt_deg)
    eye = config.home_distance * np.array([0.0, -math.sin(tilt), math.cos(tilt)])
    return np.asarray(look_at(eye, np.zeros(3)), np.float64)


def first_views(scene: Scene, library, view: ViewConfig, config: ApproachConfig | None,
                seed: int, n_faces: int = 0) -> list[SceneView]:  # fmt: skip
    """The views the global choice is planned on (`config.first_view`; None: the static
    camera's): the static camera's, the wrist camera's at `home_pose`, or both. `seed` is the
    static view's noise; the wrist's is drawn from it."""
    which = "static" if config is None else config.first_view
    views = []
    if which in ("static", "both"):
        views.append(observe_scene(scene, library, view, seed, n_faces))
    if which in ("wrist", "both"):
        wrist = dataclasses.replace(view, camera=config.home_camera)
        noise = int(np.random.SeedSequence([seed, 1]).generate_state(1)[0])
        views.append(observe_scene(scene, library, wrist, noise, n_faces, pose=home_pose(config)))
    return views


def plan_views(policy, views: list[SceneView], seed: int, truth=None) -> RankedGrasps:
    """The policy's grasps on `views`, pooled best first. With more than one view each view's
    grasps are also checked against the other views' clouds (the policy's collision filter):
    the gripper must clear everything any camera saw."""
    if len(views) == 1:
        return policy(views[0], seed, truth)
    collision = getattr(policy, "collision", None)
    rankings = []
    for i, mine in enumerate(views):
        ranked = policy(mine, (seed + i) % 2**31, truth)
        for other in views[:i] + views[i + 1 :]:
            ranked = collision_free(ranked, other, collision)
        rankings.append(ranked)
    scores = np.concatenate([r.scores for r in rankings])
    order = np.argsort(-scores, kind="stable")
    total_seconds, total_rejected = Counter(), Counter()
    for r in rankings:
        total_seconds.update(r.seconds)
        total_rejected.update(r.n_rejected)
    return RankedGrasps(
        centers=np.concatenate([r.centers for r in rankings])[order],
        approaches=np.concatenate([r.approaches for r in rankings])[order],
        scores=scores[order],
        n_candidates=sum(r.n_candidates for r in rankings),
        seconds=dict(total_seconds),
        n_rejected=dict(total_rejected),
    )


def approach_attempt(
    scene: Scene,
    library,
    first: tuple[np.ndarray, np.ndarray],
    wrist_policy,
    config: ApproachConfig = ApproachConfig(),
    judge: JudgeConfig = JudgeConfig(),
    view: ViewConfig = ViewConfig(),
    seed: int = 0,
    cache_dir=True,
    late: float = 0.0,
    on_step=None,
) -> ApproachResult:
    """Move the gripper from `start_distance` behind the grasp `first` (center, approach), the
    global choice, until contact (see the module doc); `wrist_policy` plans on the wrist views in
    closed loop (any `policies.Policy`; its `n_candidates` should be `config`'s).

    `late` [s]: how long ago the global choice's view was taken (real time: the conveyor went
    on meanwhile). `on_step(record, wrist_view, ranked, sim)` is called after each control step
    with its log record, the wrist view and its ranked candidates (None where there was none),
    and the simulation (`video.record_round` draws them)."""
    if config.mode == "closed" and wrist_policy is None:
        raise ApproachError("approach_attempt: the closed loop needs a wrist_policy")
    rng = np.random.default_rng(np.random.SeedSequence([seed, 7]))
    if dataclasses.is_dataclass(wrist_policy) and hasattr(wrist_policy, "batch_size"):
        # A planned policy predicts its candidates in fixed batches: one batch of this size.
        batch = min(wrist_policy.batch_size, config.n_candidates)
        wrist_policy = dataclasses.replace(wrist_policy, batch_size=batch)
    bodies = scene_bodies(scene, library, cache_dir)
    body = gripper_body(judge)
    sim = _Simulation(bodies, judge.physics, gripper=body)
    timestep = judge.physics.timestep
    wrist = dataclasses.replace(view, camera=config.camera)
    target = (np.asarray(first[0], np.float64), np.asarray(first[1], np.float64))
    target = (target[0], target[1] / np.linalg.norm(target[1]))
    believed = target[0] - config.start_distance * target[1]  # the pad's centre
    drift, velocity, seen_object = np.zeros(3), np.zeros(3), None
    belt = np.array([*config.conveyor, 0.0])  # [m/s]
    carried = np.zeros(3)
    if config.realtime and late > 0 and belt.any():
        carried = belt * late
        sim.shift(carried)
    speed, steps, collided, stopped, clock = 0.0, [], [], "steps", 0.0
    dt = config.dt  # the last control step's length: the time between two views
    frame = np.asarray(frame_from_approach(target[1]))
    for _ in range(config.max_steps):
        record = {"t": round(clock, 6)}
        tic = time.perf_counter()
        real = believed + drift
        camera = wrist_pose(real, frame, config.camera_offset)
        score = observed = ranked = None
        if config.mode == "closed":
            seen = float(np.dot(target[0] - camera[:3, 3], camera[:3, 2]))
            if seen > config.camera.near + 0.01:
                local = near_the_path(_posed(scene, sim), library, target, config.cull)
                observed = observe_scene(
                    local, library, wrist, int(rng.integers(2**31)),
                    pose=camera, seen_from=wrist_pose(believed, frame, config.camera_offset),
                )  # fmt: skip
                # The object under the target moved with the world: the target with it.
                found = _object_at(observed, target[0], config.track_window)
                if found is not None and seen_object is not None:
                    (was, size), (now, n) = seen_object, found
                    if abs(n - size) <= 0.3 * size:  # the same region, not a merge or split
                        shift = np.array([*(now - was), 0.0])
                        target = (target[0] + shift, target[1])
                        gain = config.velocity_gain
                        velocity = (1 - gain) * velocity + gain * shift / dt
                seen_object = found
                near = np.linalg.norm(observed.points - target[0], axis=-1) < config.scope
                observed = dataclasses.replace(observed, mask=observed.mask & near)
                ranked = wrist_policy(observed, int(rng.integers(2**31)))
                if not ranked.empty:
                    target, score = _track(target, ranked, config)
                    frame = np.asarray(frame_from_approach(target[1]))
            else:  # too near to see: the target goes on as the object has been moving
                target = (target[0] + velocity * config.dt, target[1])
        plan_s = time.perf_counter() - tic
        record["plan_s"] = round(plan_s, 4)
        # A control step lasts 1/rate, or in real time as long as the step's planning took.
        dt = max(config.dt, plan_s) if config.realtime else config.dt
        substeps = max(1, round(dt / timestep))
        # Toward the target, aiming `overshoot` past it along the approach: contact stops the
        # pad before that where there is a surface.
        goal = target[0] + config.overshoot * target[1]
        to_go = goal - believed
        distance = float(np.linalg.norm(to_go))
        speed = min(config.speed, speed + config.accel * dt,
                    math.sqrt(2 * config.accel * distance))  # fmt: skip
        start = believed.copy()
        believed = believed + to_go * min(1.0, speed * dt / max(distance, 1e-12))
        arrived = distance <= speed * dt + 1e-9
        if config.offset_mm > 0:
            angle = rng.uniform(0, 2 * math.pi)
            drift = drift + config.offset_mm * 1e-3 * np.array(
                [math.cos(angle), math.sin(angle), 0]
            )
        quaternion = _quaternion(frame)
        wrench = np.zeros(6)
        for j in range(substeps):
            pad = start + drift + (believed - start) * (j + 1) / substeps
            sim.set_gripper(pad, quaternion)
            if belt.any():
                sim.shift(belt * timestep)
                carried = carried + belt * timestep
            sim.mujoco.mj_step(sim.model, sim.data)
            wrench, touches = sim.gripper_contacts(about=pad)
            force = wrench[:3]
            hits = ["table" if o is None else o for part, o in touches if part == "body"]
            below = _lowest(pad, frame, body) < 0.0
            if hits or below:
                collided = (["table"] if below else []) + sorted(set(hits), key=str)
                stopped = "collision"
                break
            if -float(np.dot(force, target[1])) >= config.force_threshold:
                # Pressed back more than a cushion's height before the target: something in the
                # way, not the target.
                if float(np.dot(target[0] - pad, target[1])) > judge.gripper.band_height:
                    collided = sorted({"table" if o is None else o for _, o in touches}, key=str)
                    stopped = "collision"
                else:
                    stopped = "contact"
                break
        clock += substeps * timestep
        real = pad
        record.update(center=[round(float(x), 5) for x in real],
                      approach=[round(float(x), 5) for x in frame[2]],
                      target=[round(float(x), 5) for x in target[0]], score=score,
                      force=[round(float(x), 3) for x in wrench[:3]],
                      torque=[round(float(x), 4) for x in wrench[3:]])  # fmt: skip
        steps.append(record)
        if on_step is not None:
            on_step(record, observed, ranked, sim)
        if stopped == "steps" and arrived:
            stopped = "overshoot"
        if stopped != "steps":
            break
    return ApproachResult(
        real, frame[2].copy(), stopped, collided, steps, _posed(scene, sim), carried
    )


def shifted(scene: Scene, delta) -> Scene:
    """The scene with every object moved by `delta` (3,) [m] (a conveyor's ride undone)."""
    objects = tuple(
        dataclasses.replace(o, position=tuple(float(p + d) for p, d in zip(o.position, delta)))
        for o in scene.objects
    )
    return dataclasses.replace(scene, objects=objects)


def _lowest(center, frame, body: GripperBody) -> float:
    """The lowest z of the gripper's two cylinders (their rims, front and back) [m]."""
    z = np.asarray(frame[2])
    lowest = math.inf
    for radius, near, far in ((body.pad_radius, 0.0, body.cushion),
                              (body.body_radius, body.cushion, body.cushion + body.body_length)):  # fmt: skip
        rim = radius * math.sqrt(max(0.0, 1.0 - z[2] ** 2))
        for s in (near, far):
            lowest = min(lowest, float(center[2] - s * z[2]) - rim)
    return lowest


def judge_reached(result: ApproachResult, library, judge: JudgeConfig = JudgeConfig(),
                  cache_dir=True):  # fmt: skip
    """The judge's verdict on the pad where it stopped, on the scene as the gripper left it."""
    world = JudgeWorld.from_scene(result.scene, library, config=judge, cache_dir=cache_dir)
    return world.judge(result.center, result.approach)

"""Grasp policies: one observation in, ranked grasps out (paper Section VII-B's methods).

Every policy is called as `policy(view, seed, truth=None) -> RankedGrasps`, where `view` is the
static camera's `view.SceneView`; only the oracle reads `truth` (the judge's world of true
meshes). All of them draw their candidates, approaches and patches through `planning.plan_grasps`
(the patch builder of dataset synthesis) and differ only in how they score them:

  gacnn-se2, gacnn-se3, cnn-se2, cnn-se3: the trained network's q̂ (`load_model`: a bundled name
      or a run folder), approach top-down (SE(2)) or minus the mean normal of the cloud within r_G
      (SE(3));
  dexnet3: Dex-Net 3.0's analytic suction model (seal, then wrench resistance) on the observed
      depth image (`grasping.dexnet`), SE(3) approaches as Dex-Net's (along the surface normal);
      its quality saturates at 1 on most seals, so ties go to the tighter seal (`dexnet_score`);
  center: the paper's first baseline, a grasp at the clutter's geometric centre: on an
      orthographic height map of the object points (`height_map`, seen from above, so not the
      perspective image's centroid, which the sides of objects pull away), the largest connected
      region is the clutter (an isolated object alone; touching or stacked objects merge into
      one), and the grasp is top-down at its cell nearest to its centroid (the nearest the
      gripper reaches without collision);
  oracle: our simulator on the true scene meshes (`judge.oracle_quality`), SE(3): an upper
      bound on what the candidates allow, not a competitor;
  gacnn-se3-refine, gacnn-se2-refine (and the cnn-*-refine twins): the network's plan with its
      best `refine_top_k` (8) candidates refined by gradient ascent on q̂ through the patch
      builder (`grasping.refine_network.refine_plan`: 10 steps, the approach within 15° of the start's,
      no mesh) and ranked again. From SE(2) starts the ascent tilts the top-down approach and
      raises the simulator's q; from SE(3) starts, already along the estimated normal, it does
      not (docs/refinement.md, "Through the network").

Candidates come from the view's object mask (points observed above the table); `n_candidates`
is configurable and every result records how many were real (`n_candidates` of the result).
Every method ranks only the candidates its gripper reaches without collision with the observed
cloud and the table, from the judge's pre-grasp pose (`grasping.collision`; `collision=None`
turns the filter off); the result counts the candidates it rejected (`n_rejected`).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any, Protocol

import jax
import numpy as np
from scipy import ndimage

from vacgrasp_jax._deprecation import rename_fields
from vacgrasp_jax.grasping.collision import CollisionConfig, CollisionFilter
from vacgrasp_jax.grasping.planning import plan_grasps
from vacgrasp_jax.grasping.view import SceneView
from vacgrasp_jax.types import Gripper

__all__ = [
    "METHODS",
    "Policy",
    "RankedGrasps",
    "center_policy",
    "make_policy",
    "network_policy",
    "scorer_policy",
    "suctionnet_array",
]

METHODS = (
    "gacnn-se3",
    "gacnn-se2",
    "cnn-se3",
    "cnn-se2",
    "dexnet3",
    "center",
    "oracle",
    "gacnn-se3-refine",
    "cnn-se3-refine",
    "gacnn-se2-refine",
    "cnn-se2-refine",
)
# Candidates the *-refine methods refine (10 steps of `refine_with_network` each).
REFINE_TOP_K = 8
# [m] cell of Center's height map: about two pixels of the static camera on a 10 cm top, so that
# every cell of a top face holds points.
CENTER_CELL = 0.004
# Weight of Dex-Net's tie-breaking seal margin (`dexnet_score`): below its quality's 1/8 steps.
DEXNET_TIE = 0.01
# Center tries at most this many cells nearest the centroid for one the gripper reaches.
CENTER_TRIES = 64


@dataclasses.dataclass(frozen=True)
class RankedGrasps:
    """Grasps of one view, best first, in the world frame.

    Attributes:
      centers: (k, 3) contact points [m].
      approaches: (k, 3) unit approach directions (into the surface).
      scores: (k,) the policy's scores (q̂, Dex-Net's quality, q, …), descending.
      n_candidates: candidates that were scored (real ones: fewer when the mask is small).
      seconds: {stage: seconds} of the call.
      n_rejected: {reason: count} of the scored candidates the collision filter rejected.
    """

    centers: np.ndarray
    approaches: np.ndarray
    scores: np.ndarray
    n_candidates: int
    seconds: dict[str, float]
    n_rejected: dict[str, int] = dataclasses.field(default_factory=dict)

    @property
    def empty(self) -> bool:
        return self.centers.shape[0] == 0


rename_fields(RankedGrasps, points="centers")


class Policy(Protocol):
    name: str

    def __call__(self, view: SceneView, seed: int, truth: Any = None) -> RankedGrasps: ...


def _empty() -> RankedGrasps:
    return RankedGrasps(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), 0, {})


def _ranked(plan) -> RankedGrasps:
    host = jax.device_get(plan)
    keep = np.asarray(host.valid)
    return RankedGrasps(
        centers=np.asarray(host.centers)[keep],
        approaches=np.asarray(host.approaches)[keep],
        scores=np.asarray(host.scores)[keep],
        n_candidates=int(keep.sum()),
        seconds=plan.timings(),
    )


def collision_free(
    grasps: RankedGrasps, view: SceneView, config: CollisionConfig | None
) -> RankedGrasps:
    """`grasps` less those whose gripper collides with the view's cloud or the table (in order;
    `config` None: all of them), the rejections counted by reason and the filter's time added
    (to those of earlier filters: grasps may be checked against several views' clouds)."""
    if config is None or grasps.empty:
        return grasps
    clock = time.perf_counter()
    reasons = CollisionFilter.from_view(view, config).reasons(grasps.centers, grasps.approaches)
    keep = reasons == ""
    kinds, counts = np.unique(reasons[~keep], return_counts=True)
    elapsed = time.perf_counter() - clock
    seconds = dict(grasps.seconds)
    seconds["collision"] = seconds.get("collision", 0.0) + elapsed
    seconds["total"] = seconds.get("total", 0.0) + elapsed
    rejected = dict(grasps.n_rejected)
    for kind, count in zip(kinds, counts):
        rejected[str(kind)] = rejected.get(str(kind), 0) + int(count)
    return dataclasses.replace(
        grasps,
        centers=grasps.centers[keep],
        approaches=grasps.approaches[keep],
        scores=grasps.scores[keep],
        seconds=seconds,
        n_rejected=rejected,
    )


@dataclasses.dataclass(frozen=True)
class _Planned:
    name: str
    mode: str
    n_candidates: int
    gripper: Gripper
    predictor: Any = None
    scorer: Callable | None = None  # (view, truth) -> a plan_grasps scorer
    batch_size: int = 256
    refine_top_k: int = 0  # > 0: refine the best candidates through the network (refine_plan)
    collision: CollisionConfig | None = CollisionConfig()

    def __call__(self, view: SceneView, seed: int, truth: Any = None) -> RankedGrasps:
        if not view.mask.any():
            return _empty()
        plan = plan_grasps(
            view.depth,
            view.camera,
            self.predictor,
            scorer=None if self.scorer is None else self.scorer(view, truth),
            n_candidates=self.n_candidates,
            mode=self.mode,
            seed=seed,
            camera_pose=view.pose,
            mask=view.mask,
            gripper=self.gripper,
            batch_size=self.batch_size,
            map_stride=16,
        )
        if self.refine_top_k and plan.n_valid:
            from vacgrasp_jax.grasping.refine_network import refine_plan

            clock = time.perf_counter()
            plan, result = refine_plan(
                plan,
                view.depth,
                view.camera,
                self.predictor,
                top_k=self.refine_top_k,
                camera_pose=view.pose,
                gripper=self.gripper,
            )
            jax.block_until_ready(result.q_hat)
            seconds = (*plan.seconds, ("refine", time.perf_counter() - clock))
            plan = plan.replace(seconds=seconds)
        return collision_free(_ranked(plan), view, self.collision)


def network_policy(
    name: str,
    predictor: Any,
    mode: str,
    n_candidates: int = 512,
    gripper: Gripper = Gripper(),
    refine_top_k: int = 0,
    collision: CollisionConfig | None = CollisionConfig(),
) -> Policy:
    """A trained network's policy (`predictor`: `load_model(...)` or a function of patches);
    `refine_top_k` > 0 refines that many of the best candidates through the network (a JAX
    `Predictor` then); `collision` the collision filter (None: off)."""
    return _Planned(
        name,
        mode,
        n_candidates,
        gripper,
        predictor=predictor,
        refine_top_k=refine_top_k,
        collision=collision,
    )


def scorer_policy(
    name: str,
    scorer: Callable[[SceneView, Any], Callable],
    mode: str = "se3",
    n_candidates: int = 512,
    gripper: Gripper = Gripper(),
    collision: CollisionConfig | None = CollisionConfig(),
) -> Policy:
    """A policy scoring the candidates with `scorer(view, truth)(points, approaches, patches)`."""
    return _Planned(name, mode, n_candidates, gripper, scorer=scorer, collision=collision)


def height_map(view: SceneView, cell: float = CENTER_CELL):
    """An orthographic height map of the view's object points (its mask), seen from above.

    Returns (occupied (rows, cols) bool, top (rows, cols) [m], origin (2,) [m]), or None without
    object points: cells of `cell` over the points' box on the table, cell (i, j) covering world
    x ∈ origin_x + [j, j + 1) · cell, y ∈ origin_y + [i, i + 1) · cell, each holding the highest z
    of its points (−inf where empty); single empty cells inside a region are closed.
    """
    points = view.points[view.mask].astype(np.float64)
    if not len(points):
        return None
    origin = points[:, :2].min(axis=0)
    index = np.floor((points[:, :2] - origin) / cell).astype(np.int64)
    top = np.full(tuple(index.max(axis=0)[::-1] + 1), -np.inf)
    np.maximum.at(top, (index[:, 1], index[:, 0]), points[:, 2])
    seen = np.isfinite(top)
    occupied = ndimage.binary_closing(seen, np.ones((3, 3), bool), border_value=0) | seen
    # A closed cell takes its highest neighbour's height.
    filled = ndimage.maximum_filter(np.where(seen, top, -np.inf), size=3, mode="constant",
                                    cval=-np.inf)  # fmt: skip
    return occupied, np.where(seen, top, filled), origin


@dataclasses.dataclass(frozen=True)
class _Center:
    name: str = "center"
    collision: CollisionConfig | None = CollisionConfig()
    cell: float = CENTER_CELL

    def __call__(self, view: SceneView, seed: int, truth: Any = None) -> RankedGrasps:
        cells = height_map(view, self.cell)
        if cells is None:
            return _empty()
        occupied, top, origin = cells
        labels, _ = ndimage.label(occupied, structure=np.ones((3, 3), bool))
        sizes = np.bincount(labels.ravel())[1:]
        rows, cols = np.nonzero(labels == 1 + int(np.argmax(sizes)))
        # The region's cells by their distance from its centroid on the table; the nearest that
        # the gripper reaches is the grasp.
        order = np.argsort((rows - rows.mean()) ** 2 + (cols - cols.mean()) ** 2, kind="stable")
        rows, cols = rows[order][:CENTER_TRIES], cols[order][:CENTER_TRIES]
        points = np.stack(
            [
                origin[0] + (cols + 0.5) * self.cell,
                origin[1] + (rows + 0.5) * self.cell,
                top[rows, cols],
            ],
            axis=1,
        )
        approaches = np.tile([0.0, 0.0, -1.0], (len(points), 1))  # top-down
        ranked = RankedGrasps(points, approaches, -np.arange(len(points), dtype=float), 1, {})
        free = collision_free(ranked, view, self.collision)
        return dataclasses.replace(
            free,
            centers=free.centers[:1],
            approaches=free.approaches[:1],
            scores=np.ones(min(1, len(free.centers))),
        )


def center_policy(collision: CollisionConfig | None = CollisionConfig()) -> Policy:
    """The paper's Center baseline (see the module doc)."""
    return _Center(collision=collision)


def dexnet_score(result, config) -> np.ndarray:
    """Dex-Net 3.0's quality with ties broken by the seal's margin: quality + `DEXNET_TIE` ×
    (1 − largest perimeter stretch / the stretch limit), clipped to [0, 1]. The quality is a
    fraction of 8 perturbed grasps (steps of 1/8) and saturates at 1 on most seals; the margin
    (a flatter, tighter ring first) orders the ties without reordering different qualities."""
    stretch = np.asarray(result.max_stretch, np.float64)  # inf (or large) where a vertex misses
    margin = np.clip(1.0 - stretch / config.stretch_limit, 0.0, 1.0)
    return np.asarray(result.scores, np.float64) + DEXNET_TIE * margin


def _dexnet_scorer(config):
    from vacgrasp_jax.grasping.dexnet import dexnet3_quality

    def scorer(view: SceneView, truth: Any):
        def score(points, approaches, patches):
            result = dexnet3_quality(view.depth, view.camera, view.pose, points, approaches, config)
            return dexnet_score(result, config)

        return score

    return scorer


def _oracle_scorer(view: SceneView, truth: Any):
    from vacgrasp_jax.grasping.judge import oracle_quality

    if truth is None:
        raise ValueError("the oracle policy needs the true scene (truth=JudgeWorld)")

    def score(points, approaches, patches):
        return np.asarray(oracle_quality(truth, np.asarray(points), np.asarray(approaches)).q)

    return score


def make_policy(
    method: str,
    *,
    models: dict[str, Any] | None = None,
    n_candidates: int = 512,
    gripper: Gripper = Gripper(),
    dexnet_config: Any = None,
    collision: CollisionConfig | None = CollisionConfig(),
) -> Policy:
    """The policy of a `METHODS` name.

    Args:
      method: one of `METHODS`.
      models: {"gacnn": predictor, "cnn": predictor} for the network methods.
      n_candidates: candidates per view.
      gripper: the pad (r_G of patches and SE(3) normals).
      dexnet_config: `dexnet.DexNet3Config` (None: its defaults).
      collision: the collision filter of every method (None: off); its `judge` should be the
        judge's, so the filter and the judge check one path.
    Raises:
      ValueError: an unknown method, or a network method without its model.
    """
    if method == "center":
        return center_policy(collision)
    if method == "dexnet3":
        if dexnet_config is None:
            from vacgrasp_jax.grasping.dexnet import DexNet3Config

            dexnet_config = DexNet3Config()
        scorer = _dexnet_scorer(dexnet_config)
        return scorer_policy(method, scorer, "se3", n_candidates, gripper, collision)
    if method == "oracle":
        return scorer_policy(method, _oracle_scorer, "se3", n_candidates, gripper, collision)
    network, _, mode = method.partition("-")
    mode, _, refine = mode.partition("-")
    if network in ("gacnn", "cnn") and mode in ("se2", "se3") and refine in ("", "refine"):
        if not models or network not in models:
            raise ValueError(f"method {method!r} needs the {network!r} model")
        top_k = REFINE_TOP_K if refine else 0
        return network_policy(
            method, models[network], mode, n_candidates, gripper, top_k, collision
        )
    raise ValueError(f"unknown method {method!r} (one of {', '.join(METHODS)})")


def suctionnet_array(grasps: RankedGrasps, camera_pose: np.ndarray) -> np.ndarray:
    """Grasps as SuctionNet-1Billion's (N, 7) float32 array: score, the unit surface normal towards
    the camera (minus the approach), the contact point [m], both in the camera frame (OpenCV axes)
    of `camera_pose` (4, 4 camera-to-world); save with `np.save` for its evaluation tools."""
    rotation = np.asarray(camera_pose, np.float64)[:3, :3]
    origin = np.asarray(camera_pose, np.float64)[:3, 3]
    normals = -np.asarray(grasps.approaches, np.float64) @ rotation
    points = (np.asarray(grasps.centers, np.float64) - origin) @ rotation
    scores = np.asarray(grasps.scores, np.float64)[:, None]
    return np.concatenate([scores, normals, points], axis=1).astype(np.float32)

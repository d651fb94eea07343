"""Grasp policies: one observation in, ranked grasps out (paper Section VII-B's methods).

Every policy is called as `policy(view, seed, truth=None) -> RankedGrasps`, where `view` is the
static camera's `observe.SceneView`; only the oracle reads `truth` (the judge's world of true
meshes). All of them draw their candidates, approaches and patches through `planning.plan_grasps`
(the patch builder of dataset synthesis) and differ only in how they score them:

  gacnn-se2, gacnn-se3, cnn-se2, cnn-se3: the trained network's q̂ (`load_model`: a bundled name
      or a run folder), approach top-down (SE(2)) or minus the mean normal of the cloud within r_G
      (SE(3));
  dexnet3: Dex-Net 3.0's analytic suction model (seal, then wrench resistance) on the observed
      depth image (`grasping.dexnet`), SE(3) approaches as Dex-Net's (along the surface normal);
  center: the paper's first baseline, a grasp at the clutter's geometric centre: the largest
      connected region of object pixels is the clutter (an isolated object alone; touching or
      stacked objects merge into one), and the grasp is top-down at its pixel nearest (in the
      image) to its centroid;
  oracle: our simulator on the true scene meshes (`judge.oracle_quality`), SE(3): an upper
      bound on what the candidates allow, not a competitor;
  gacnn-se3-refine, gacnn-se2-refine (and the cnn-*-refine twins): the network's plan with its
      best `refine_top_k` (8) candidates refined by gradient ascent on q̂ through the patch
      builder (`grasping.refine.refine_plan`: 10 steps, the approach within 15° of the start's,
      no mesh) and ranked again. From SE(2) starts the ascent tilts the top-down approach and
      raises the simulator's q; from SE(3) starts, already along the estimated normal, it does
      not (README, "Through the network").

Candidates come from the view's object mask (points observed above the table); `n_candidates`
is configurable and every result records how many were real (`n_candidates` of the result).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any, Protocol

import jax
import numpy as np
from scipy import ndimage

from vacgrasp_jax.grasping.observe import SceneView
from vacgrasp_jax.grasping.planning import plan_grasps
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


@dataclasses.dataclass(frozen=True)
class RankedGrasps:
    """Grasps of one view, best first, in the world frame.

    Attributes:
      points: (k, 3) contact points [m].
      approaches: (k, 3) unit approach directions (into the surface).
      scores: (k,) the policy's scores (q̂, Dex-Net's quality, q, …), descending.
      n_candidates: candidates that were scored (real ones: fewer when the mask is small).
      seconds: {stage: seconds} of the call.
    """

    points: np.ndarray
    approaches: np.ndarray
    scores: np.ndarray
    n_candidates: int
    seconds: dict[str, float]

    @property
    def empty(self) -> bool:
        return self.points.shape[0] == 0


class Policy(Protocol):
    name: str

    def __call__(self, view: SceneView, seed: int, truth: Any = None) -> RankedGrasps: ...


def _ranked(plan) -> RankedGrasps:
    host = jax.device_get(plan)
    keep = np.asarray(host.valid)
    return RankedGrasps(
        points=np.asarray(host.points)[keep],
        approaches=np.asarray(host.approaches)[keep],
        scores=np.asarray(host.quality)[keep],
        n_candidates=int(keep.sum()),
        seconds=plan.timings(),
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

    def __call__(self, view: SceneView, seed: int, truth: Any = None) -> RankedGrasps:
        if not view.mask.any():
            return RankedGrasps(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), 0, {})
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
            from vacgrasp_jax.grasping.refine import refine_plan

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
        return _ranked(plan)


def network_policy(
    name: str,
    predictor: Any,
    mode: str,
    n_candidates: int = 512,
    gripper: Gripper = Gripper(),
    refine_top_k: int = 0,
) -> Policy:
    """A trained network's policy (`predictor`: `load_model(...)` or a function of patches);
    `refine_top_k` > 0 refines that many of the best candidates through the network (a JAX
    `Predictor` then)."""
    return _Planned(
        name, mode, n_candidates, gripper, predictor=predictor, refine_top_k=refine_top_k
    )


def scorer_policy(
    name: str,
    scorer: Callable[[SceneView, Any], Callable],
    mode: str = "se3",
    n_candidates: int = 512,
    gripper: Gripper = Gripper(),
) -> Policy:
    """A policy scoring the candidates with `scorer(view, truth)(points, approaches, patches)`."""
    return _Planned(name, mode, n_candidates, gripper, scorer=scorer)


@dataclasses.dataclass(frozen=True)
class _Center:
    name: str = "center"

    def __call__(self, view: SceneView, seed: int, truth: Any = None) -> RankedGrasps:
        labels, count = ndimage.label(view.mask)
        if count == 0:
            return RankedGrasps(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), 0, {})
        sizes = np.bincount(labels.ravel())[1:]
        rows, cols = np.nonzero(labels == 1 + int(np.argmax(sizes)))
        d2 = (rows - rows.mean()) ** 2 + (cols - cols.mean()) ** 2
        k = int(np.argmin(d2))
        point = view.points[rows[k], cols[k]].astype(np.float64)
        approach = np.asarray(view.pose[:3, 2], np.float64)  # the viewing axis: top-down
        return RankedGrasps(point[None], approach[None], np.ones(1), 1, {})


def center_policy() -> Policy:
    """The paper's Center baseline (see the module doc)."""
    return _Center()


def _dexnet_scorer(config):
    from vacgrasp_jax.grasping.dexnet import dexnet3_quality

    def scorer(view: SceneView, truth: Any):
        def score(points, approaches, patches):
            result = dexnet3_quality(view.depth, view.camera, view.pose, points, approaches, config)
            return result.quality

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
) -> Policy:
    """The policy of a `METHODS` name.

    Args:
      method: one of `METHODS`.
      models: {"gacnn": predictor, "cnn": predictor} for the network methods.
      n_candidates: candidates per view.
      gripper: the pad (r_G of patches and SE(3) normals).
      dexnet_config: `dexnet.DexNet3Config` (None: its defaults).
    Raises:
      ValueError: an unknown method, or a network method without its model.
    """
    if method == "center":
        return center_policy()
    if method == "dexnet3":
        if dexnet_config is None:
            from vacgrasp_jax.grasping.dexnet import DexNet3Config

            dexnet_config = DexNet3Config()
        return scorer_policy(method, _dexnet_scorer(dexnet_config), "se3", n_candidates, gripper)
    if method == "oracle":
        return scorer_policy(method, _oracle_scorer, "se3", n_candidates, gripper)
    network, _, mode = method.partition("-")
    mode, _, refine = mode.partition("-")
    if network in ("gacnn", "cnn") and mode in ("se2", "se3") and refine in ("", "refine"):
        if not models or network not in models:
            raise ValueError(f"method {method!r} needs the {network!r} model")
        top_k = REFINE_TOP_K if refine else 0
        return network_policy(method, models[network], mode, n_candidates, gripper, top_k)
    raise ValueError(f"unknown method {method!r} (one of {', '.join(METHODS)})")


def suctionnet_array(grasps: RankedGrasps, camera_pose: np.ndarray) -> np.ndarray:
    """Grasps as SuctionNet-1Billion's (N, 7) float32 array: score, the unit surface normal towards
    the camera (minus the approach), the contact point [m], both in the camera frame (OpenCV axes)
    of `camera_pose` (4, 4 camera-to-world); save with `np.save` for its evaluation tools."""
    rotation = np.asarray(camera_pose, np.float64)[:3, :3]
    origin = np.asarray(camera_pose, np.float64)[:3, 3]
    normals = -np.asarray(grasps.approaches, np.float64) @ rotation
    points = (np.asarray(grasps.points, np.float64) - origin) @ rotation
    scores = np.asarray(grasps.scores, np.float64)[:, None]
    return np.concatenate([scores, normals, points], axis=1).astype(np.float32)

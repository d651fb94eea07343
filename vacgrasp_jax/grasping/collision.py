"""Collision-aware candidates: the gripper's path from its pre-grasp pose against the observed cloud.

The paper integrated a collision-avoidance algorithm into every benchmark method (VII-B); GPD and
GraspNet test the gripper's volume against the observed cloud. A candidate grasp (contact c,
approach a into the surface, world frame) is free when

  1. its approach lies within `max_tilt` (45°) of straight down (world −z): an arm reaches an
     object on a table from above;
  2. no observed point lies in the gripper's swept body, padded by `clearance`: within
     `body_radius` + `clearance` of the approach line, from H before the pad's plane (the
     cushion's band: it yields to what lies there, as the judge allows) back to the back of the
     body at the pre-grasp pose (`approach_from`). It takes `min_points` such points to make a
     collision, so a stray return does not;
  3. the swept body stays above the table plane z = 0 (under the objects the table is not seen,
     but it is known: the view's object mask rests on the same plane).

The volume is the judge's (`JudgeConfig`: pad, band H, body radius and length, `pre_grasp`), so
the filter and the judge check one path, the same for every method. What the filter cannot see
(the far side of objects, the table under them) the judge still finds on the true scene.

The cloud goes into a k-d tree once per view (scipy's `cKDTree`), and each candidate queries balls
along its path: the cost grows with the points near the path, not with the cloud.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy.spatial import cKDTree

from vacgrasp_jax._deprecation import renamed
from vacgrasp_jax.grasping.judge import JudgeConfig

__all__ = ["CollisionConfig", "CollisionFilter"]


@dataclasses.dataclass(frozen=True)
class CollisionConfig:
    """The collision filter's gripper and tolerances (SI units).

    Attributes:
      judge: the judge's gripper and pre-grasp distance: the volume checked.
      max_tilt: [rad] largest angle between an approach and straight down.
      clearance: [m] the body is checked this much wider than it is, as planners pad a
        gripper's volume: the cloud is sparse on surfaces the camera sees obliquely (a mug's
        inner wall below its two-pixel rim), so a body that grazes one by a few mm finds too few
        points in it. The cushion's band is not widened.
      min_points: observed points inside the swept body that make a collision.
    """

    judge: JudgeConfig = JudgeConfig()
    max_tilt: float = math.radians(45.0)
    clearance: float = 0.005
    min_points: int = 3

    def __post_init__(self):
        if not 0.0 < self.max_tilt <= math.pi:
            raise ValueError(f"CollisionConfig: max_tilt must be in (0, π], got {self.max_tilt}")
        if self.min_points < 1:
            raise ValueError(f"CollisionConfig: min_points must be >= 1, got {self.min_points}")
        if not self.clearance >= 0.0:
            raise ValueError(f"CollisionConfig: clearance must be >= 0, got {self.clearance}")


class CollisionFilter:
    """The observed cloud of one view, ready to check candidates against.

    Args:
      points: (N, 3) observed points in the world frame [m] (a view's valid pixels).
      config: the gripper and tolerances.
    """

    def __init__(self, points: np.ndarray, config: CollisionConfig = CollisionConfig()):
        self.points = np.asarray(points, np.float64).reshape(-1, 3)
        self.config = config
        self.tree = cKDTree(self.points)

    @classmethod
    def from_view(cls, view, config: CollisionConfig = CollisionConfig()) -> CollisionFilter:
        """The filter of an `view.SceneView` (every valid pixel: objects and table)."""
        return cls(view.points[view.valid], config)

    @renamed(contacts="centers")
    def reasons(self, centers: np.ndarray, approaches: np.ndarray) -> np.ndarray:
        """(n,) why each candidate is rejected: "" (free), "tilt", "table" or "cloud"."""
        centers = np.asarray(centers, np.float64).reshape(-1, 3)
        approaches = np.asarray(approaches, np.float64).reshape(-1, 3)
        approaches = approaches / np.linalg.norm(approaches, axis=1, keepdims=True)
        judge = self.config.judge
        radius = judge.body_radius + self.config.clearance
        near, far = judge.gripper.band_height, judge.approach_from
        out = np.full(len(centers), "", dtype=object)
        out[-approaches[:, 2] < math.cos(self.config.max_tilt)] = "tilt"

        # The swept body's lowest point: an end of its axis, less the radius across it.
        across = radius * np.sqrt(np.clip(1.0 - approaches[:, 2] ** 2, 0.0, 1.0))
        lowest = np.minimum(
            centers[:, 2] - near * approaches[:, 2], centers[:, 2] - far * approaches[:, 2]
        )
        out[(out == "") & (lowest - across < 0.0)] = "table"

        # Balls along each remaining candidate's path that cover its body.
        todo = np.flatnonzero(out == "")
        step = radius
        depths = np.arange(near + step / 2, far + step / 2, step)
        ball = math.hypot(radius, step / 2)
        centres = centers[todo, None, :] - depths[None, :, None] * approaches[todo, None, :]
        found = self.tree.query_ball_point(centres.reshape(-1, 3), ball)
        for row, i in enumerate(todo):
            near_path = found[row * len(depths) : (row + 1) * len(depths)]
            index = np.unique(np.concatenate([np.asarray(f, np.int64) for f in near_path]))
            if len(index) < self.config.min_points:
                continue
            offset = self.points[index] - centers[i]
            s = offset @ approaches[i]
            across2 = np.sum(offset * offset, axis=1) - s * s
            inside = (s < -near) & (s >= -far) & (across2 <= radius * radius)
            if np.count_nonzero(inside) >= self.config.min_points:
                out[i] = "cloud"
        return out

    @renamed(contacts="centers")
    def free(self, centers: np.ndarray, approaches: np.ndarray) -> np.ndarray:
        """(n,) bool, the candidate's gripper reaches it without collision (see the module doc)."""
        return self.reasons(centers, approaches) == ""

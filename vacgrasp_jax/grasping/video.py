"""A video of a clutter-removal round: the static view and the wrist view side by side, with the
candidates' scores and the target drawn on them, and a 3-D view of the gripper moving.

`record_round(policy, scene, env, path)` runs `loop.run_round` and writes a frame for each
attempt's global choice (the first view it was planned on, the static camera's or the wrist
camera's at its home, with the candidates coloured by score and the chosen grasp ringed), one for
each control step of its approach (the wrist camera's view of the local scope, its candidates and
the target; the gripper in the MuJoCo scene), and one of its verdict. A GIF needs nothing more; an MP4 needs `imageio` with its ffmpeg
(`pip install 'vacgrasp_jax[video]'`).

The 3-D view is MuJoCo's renderer, which needs OpenGL: headless, `MUJOCO_GL=egl` (set before
MuJoCo is first imported; the command line does it) and `pyopengl` (in the `video` extra). Where
it cannot render, the panel draws the gripper's path from the side instead, with a warning.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import warnings
from pathlib import Path

import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from vacgrasp_jax.errors import VacgraspError
from vacgrasp_jax.grasping.loop import Env, RoundConfig, RoundResult, run_round

__all__ = ["VideoError", "check_path", "headless_gl", "record_round", "write_video"]

_SUFFIXES = (".gif", ".mp4")


class VideoError(VacgraspError, ValueError):
    """A video that cannot be written (one line)."""


def headless_gl() -> None:
    """Let MuJoCo render without a display (EGL) where no display and no `MUJOCO_GL` are set:
    call before MuJoCo is first imported."""
    if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
        os.environ.setdefault("MUJOCO_GL", "egl")


def check_path(path) -> Path:
    """`path` as a Path, if it names a GIF or an MP4 whose writer is installed."""
    path = Path(path)
    if path.suffix.lower() not in _SUFFIXES:
        raise VideoError(f"{path}: a video is a .gif or an .mp4")
    if path.suffix.lower() == ".mp4":
        try:
            import imageio_ffmpeg  # noqa: F401
        except ImportError:
            raise VideoError(
                f"{path}: an MP4 needs imageio-ffmpeg: pip install 'vacgrasp_jax[video]' "
                "(or write a .gif)"
            ) from None
    return path


def write_video(frames: list[np.ndarray], path, fps: float = 15.0, holds=None) -> Path:
    """Write (H, W, 3) uint8 frames as a GIF (Pillow) or an MP4 (imageio-ffmpeg), atomically;
    frame i shown for holds[i] frames' time (default 1)."""
    path = check_path(path)
    if not frames:
        raise VideoError(f"{path}: no frames")
    holds = [1] * len(frames) if holds is None else list(holds)
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(f".{path.name}.partial{path.suffix}")
    if path.suffix.lower() == ".gif":
        from PIL import Image

        images = [Image.fromarray(f) for f in frames]
        durations = [round(1000 * h / fps) for h in holds]
        images[0].save(partial, save_all=True, append_images=images[1:], duration=durations,
                       loop=0)  # fmt: skip
    else:
        import imageio.v3 as iio

        held = np.stack([f for f, h in zip(frames, holds) for _ in range(h)])
        iio.imwrite(partial, held, fps=fps, codec="libx264", macro_block_size=8)
    os.replace(partial, path)
    return path


def _project(view, points) -> np.ndarray:
    """(n, 2) pixel coordinates (u, v) of world points in a view (its believed pose)."""
    pose = np.asarray(view.pose, np.float64)
    local = (np.asarray(points, np.float64) - pose[:3, 3]) @ pose[:3, :3]
    z = np.maximum(local[:, 2], 1e-6)
    camera = view.camera
    return np.stack([camera.fx * local[:, 0] / z + camera.cx,
                     camera.fy * local[:, 1] / z + camera.cy], axis=1)  # fmt: skip


def _draw_view(ax, view, ranked, target, title: str, zoom: bool = False) -> None:
    ax.set_title(title, fontsize=9)
    ax.set_axis_off()
    if view is None:
        ax.text(0.5, 0.5, "nearer than the camera's range:\nthe target goes on blind",
                ha="center", va="center", fontsize=8, transform=ax.transAxes)  # fmt: skip
        return
    depth = np.where(view.depth > 0, view.depth, np.nan)
    ax.imshow(depth, cmap="gray_r", interpolation="nearest")
    if ranked is not None and not ranked.empty:
        uv = _project(view, ranked.centers)
        dots = ax.scatter(uv[:, 0], uv[:, 1], c=ranked.scores, cmap="viridis", vmin=0, vmax=1,
                          s=10, edgecolors="none")  # fmt: skip
        ax.figure.colorbar(dots, ax=ax, fraction=0.035, pad=0.01)
    if target is not None:
        u, v = _project(view, np.asarray(target)[None])[0]
        ax.scatter([u], [v], s=120, facecolors="none", edgecolors="r", linewidths=1.5)
    if zoom and view.mask.any():  # the clutter, not the whole table
        rows, cols = np.nonzero(view.mask)
        margin = 0.25 * max(np.ptp(rows), np.ptp(cols)) + 10
        ax.set_xlim(cols.min() - margin, cols.max() + margin)
        ax.set_ylim(rows.max() + margin, rows.min() - margin)
    else:
        ax.set_xlim(0, view.camera.width)
        ax.set_ylim(view.camera.height, 0)


class _Recorder:
    """Collects the frames of a round: wraps the global policy (its views and grasps), receives
    the approach's control steps (`Env.on_step`) and each attempt's end."""

    def __init__(self, policy, size: tuple[int, int]):
        self.policy, self.size, self.frames, self.holds = policy, size, [], []
        self.name = policy.name
        self.collision = getattr(policy, "collision", None)
        self.views, self.path, self.last = [], [], None
        self._renderer, self._warned = None, False

    def __call__(self, view, seed, truth=None):
        ranked = self.policy(view, seed, truth)
        self.views.append((view, ranked))
        return ranked

    def _chosen(self):
        """The global choice: the best grasp over the attempt's views."""
        best = [(r.scores[0], r.centers[0]) for _, r in self.views if not r.empty]
        return max(best, key=lambda b: b[0])[1] if best else None

    def on_step(self, record, wrist, ranked, sim) -> None:
        if not self.path:
            self._frame("the global choice", None, None, self._chosen(), None, hold=8)
        self.path.append(record["center"])
        self.last = (wrist, ranked, record["target"], sim)
        title = (f"t = {record['t']:.2f} s, force {np.linalg.norm(record['force']):.1f} N, "
                 f"q̂ {'–' if record['score'] is None else format(record['score'], '.2f')}")  # fmt: skip
        self._frame(title, wrist, ranked, record["target"], sim)

    def on_attempt(self, attempt) -> None:
        verdict = "success" if attempt.success else attempt.outcome.get("reason", "failure")
        title = f"attempt {attempt.index + 1}: {verdict}"
        if self.last is None:  # no approach (the pad teleported): the choice and its verdict
            self._frame(title, None, None, self._chosen(), None, hold=15)
        else:
            self._frame(title, *self.last, hold=15)
        self.views, self.path, self.last = [], [], None

    def _frame(self, title, wrist, ranked, target, sim, hold: int = 1) -> None:
        width, height = self.size
        figure = Figure(figsize=(3 * width / 100, height / 100 + 0.3), dpi=100)
        FigureCanvasAgg(figure)
        axes = figure.subplots(1, 3)
        first, plan = self.views[0] if self.views else (None, None)
        _draw_view(axes[0], first, plan, target, "first view", zoom=True)
        if sim is None:
            axes[1].set_axis_off()
        else:
            _draw_view(axes[1], wrist, ranked, target, "wrist view")
        self._scene_panel(axes[2], sim, target)
        figure.suptitle(title, fontsize=9)
        figure.subplots_adjust(left=0.01, right=0.99, bottom=0.01, top=0.86, wspace=0.08)
        figure.canvas.draw()
        frame = np.asarray(figure.canvas.buffer_rgba())[..., :3].copy()
        self.frames.append(frame)
        self.holds.append(hold)

    def _scene_panel(self, ax, sim, target) -> None:
        ax.set_axis_off()
        if sim is None:
            return
        image = self._render(sim, target)
        if image is not None:
            ax.imshow(image)
            ax.set_title("the gripper in the scene", fontsize=9)
            return
        path = np.asarray(self.path)
        ax.set_axis_on()
        ax.plot(path[:, 0] * 100, path[:, 2] * 100, "b.-", label="pad's centre")
        ax.scatter([target[0] * 100], [target[2] * 100], c="r", label="target")
        ax.axhline(0, color="0.5")
        ax.set_xlabel("x [cm]", fontsize=8)
        ax.set_ylabel("z [cm]", fontsize=8)
        ax.set_aspect("equal", adjustable="datalim")
        ax.legend(fontsize=7)
        ax.set_title("the gripper's path, from the side", fontsize=9)

    def _render(self, sim, target):
        """MuJoCo's view of the simulation, or None where it cannot render (warned once)."""
        mujoco = sim.mujoco
        try:
            if self._renderer is None or self._renderer[0] is not sim.model:
                if self._renderer is not None:  # the last attempt's simulation: its GL context
                    self._renderer[1].close()
                width, height = self.size
                renderer = mujoco.Renderer(sim.model, height, width)
                sim.model.vis.headlight.ambient[:] = 0.45  # the default leaves the scene dark
                sim.model.vis.headlight.diffuse[:] = 0.7
                palette = colormaps["tab10"]
                for i, body in enumerate(sim.body_ids):
                    for g in np.flatnonzero(sim.model.geom_bodyid == body):
                        sim.model.geom_rgba[g] = (*palette(i % 10)[:3], 1.0)
                self._renderer = (sim.model, renderer)
            camera = mujoco.MjvCamera()
            camera.lookat[:] = target
            camera.distance, camera.azimuth, camera.elevation = 0.7, 135.0, -30.0
            renderer = self._renderer[1]
            renderer.update_scene(sim.data, camera=camera)
            return renderer.render()
        except Exception as error:  # no OpenGL here: the side view instead
            if not self._warned:
                warnings.warn(f"the video's 3-D view cannot render ({error}); drawing the "
                              "gripper's path instead", stacklevel=2)  # fmt: skip
                self._warned = True
            self._renderer = None
            return None


def record_round(
    policy,
    scene,
    env: Env,
    path,
    config: RoundConfig = RoundConfig(),
    seed: int = 0,
    fps: float = 15.0,
    size: tuple[int, int] = (320, 240),
) -> RoundResult:
    """Run one round (`loop.run_round`) and write its video to `path` (.gif or .mp4): a frame
    for each attempt's global choice, held half a second, then one a control step of its
    approach (see the module doc). Returns the round, the same as `run_round`'s."""
    path = check_path(path)
    recorder = _Recorder(policy, size)
    step_env = dataclasses.replace(env, on_step=recorder.on_step)
    try:
        result = run_round(recorder, scene, step_env, config, seed=seed,
                           on_attempt=recorder.on_attempt)  # fmt: skip
    finally:
        if recorder._renderer is not None:
            recorder._renderer[1].close()
    write_video(recorder.frames, path, fps=fps, holds=recorder.holds)
    return result

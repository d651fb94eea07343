"""The video of a round (`grasping.video`): the frames it holds, the files it writes, its errors."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import trimesh
from helpers import standing_scene, toward
from PIL import Image

from vacgrasp_jax.grasping import video
from vacgrasp_jax.grasping.loop import Env, RoundConfig
from vacgrasp_jax.grasping.policies import scorer_policy
from vacgrasp_jax.grasping.reactive import ApproachConfig


@pytest.mark.slow  # a round filmed (~25 s)
def test_a_rounds_video_holds_each_choice_each_control_step_and_each_verdict(tmp_path):
    scene, library = standing_scene(("box", trimesh.creation.box([0.08, 0.08, 0.06]), (0, 0)))
    policy = scorer_policy("toward", toward(np.array([0.0, 0.0, 0.06])), "se2", 32, collision=None)
    env = Env(library=library, approach=ApproachConfig(mode="closed"), wrist_policy=policy)
    path = tmp_path / "round.gif"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # no OpenGL here: the 3-D panel draws the path instead
        result = video.record_round(policy, scene, env, path, RoundConfig(max_attempts=1), size=(160, 120))  # fmt: skip
    assert result.successes == 1
    steps = len(result.attempts[0].outcome["approach"]["steps"])
    gif = Image.open(path)
    assert gif.n_frames == 1 + steps + 1  # the choice, each control step, the verdict
    assert gif.size == (480, 150)
    assert gif.info["duration"] == pytest.approx(8000 / 15, abs=10)  # held 8 frames (GIF: 10 ms)
    gif.seek(1 + steps // 2)
    frame = np.asarray(gif.convert("RGB"))
    assert frame[:, 320:].std() > 10  # the scene panel is drawn
    assert not list(tmp_path.glob(".*partial*"))


def test_bad_video_paths_are_one_line_errors(tmp_path, monkeypatch):
    with pytest.raises(video.VideoError, match="gif"):
        video.check_path(tmp_path / "round.avi")
    import builtins

    real = builtins.__import__

    def no_ffmpeg(name, *args, **kwargs):
        if name == "imageio_ffmpeg":
            raise ImportError(name)
        return real(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_ffmpeg)
    with pytest.raises(video.VideoError, match=r"vacgrasp_jax\[video\]"):
        video.check_path(tmp_path / "round.mp4")
    with pytest.raises(video.VideoError, match="no frames"):
        video.write_video([], tmp_path / "round.gif")

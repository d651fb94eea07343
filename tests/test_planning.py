"""Depth in, grasps out: `plan_grasps` and `vacgrasp plan` on depth images the project's own
renderer makes of an embedded object, with a freshly initialised `tiny` network saved through the
checkpoint code.

The scene: the embedded box lying on its side (a 15 × 10 cm top face at z = 5 cm), seen by a
160 × 120 camera straight from above and obliquely. Every call has the same image size, candidate
count and window sizes, so the planner's programs compile once for the file.
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from helpers import small_model
from PIL import Image

from vacgrasp_jax.cli import main
from vacgrasp_jax.grasping import planning
from vacgrasp_jax.grasping.planning import DepthImageError, plan_grasps, read_depth_image
from vacgrasp_jax.learn.checkpoint import RunCheckpoints, load_model
from vacgrasp_jax.learn.models import create_model
from vacgrasp_jax.learn.train import TrainConfig
from vacgrasp_jax.types import Gripper
from vacgrasp_jax.world.camera import (
    Camera,
    RenderSettings,
    add_depth_noise,
    depth_to_points,
    look_at,
    render_depth,
    scene_triangles,
)
from vacgrasp_jax.world.meshes import mesh_from_arrays
from vacgrasp_jax.world.objects import make_object
from vacgrasp_jax.world.observation import patches_from_depth
from vacgrasp_jax.world.patches import patches_from_points

CAMERA = Camera(width=160, height=120, fx=150.0, fy=150.0, cx=79.5, cy=59.5, noise=0.0)
INTRINSICS = (CAMERA.fx, CAMERA.fy, CAMERA.cx, CAMERA.cy)
N = 64
R_G = Gripper().pad_radius
# The model of test_train / test_evaluate (the `tiny` preset cut to two stages).
MODEL = small_model()
# The box (5 × 10 × 15 cm, upright) turned onto its side: x' = z − 7.5 cm, z' = 2.5 cm − x.
BOX_POSE = np.array(
    [[0.0, 0.0, 1.0, -0.075], [0.0, 1.0, 0.0, 0.0], [-1.0, 0.0, 0.0, 0.025], [0, 0, 0, 1.0]]
)
BOX_CENTRE = np.array([0.0, 0.0, 0.025])
BOX_HALF = np.array([0.075, 0.05, 0.025])


def box_distance(points: np.ndarray) -> np.ndarray:
    """Distance of WCS points to the posed box's surface (exact for a box)."""
    q = np.abs(points - BOX_CENTRE) - BOX_HALF
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
    return np.abs(outside + np.minimum(q.max(axis=-1), 0.0))


def inner_top(points: np.ndarray) -> np.ndarray:
    """On the top face, with the pad's whole disc (r_G) on it."""
    margin = BOX_HALF[:2] - R_G - 0.003
    return (np.abs(points[..., 2] - 0.05) < 1e-4) & np.all(
        np.abs(points[..., :2]) <= margin, axis=-1
    )


@pytest.fixture(scope="module")
def images() -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """name -> (depth (120, 160) [m], camera-to-world pose): "down" looks straight down from
    33 cm above the top face, "oblique" from the side at about 45°."""
    tm = make_object("box")
    mesh = mesh_from_arrays(tm.vertices, tm.faces)
    triangles, valid = scene_triangles([mesh], jnp.asarray(BOX_POSE[None], jnp.float32))
    eye = np.array([0.01, -0.005, 0.38])
    poses = {
        "down": look_at(eye, eye - np.array([0.0, 0.0, 1.0])),
        "oblique": look_at([0.14, -0.22, 0.3], [0.0, 0.0, 0.03]),
    }
    out = {}
    for name, pose in poses.items():
        depth, overflow = render_depth(
            triangles, valid, pose, CAMERA, RenderSettings(max_blocks=16384)
        )
        assert not overflow
        out[name] = (np.asarray(depth), np.asarray(pose))
    # The straight-down camera is the planner's default frame: image right = world x.
    np.testing.assert_allclose(out["down"][1][:3, :3], planning.DOWN_LOOKING_POSE[:3, :3])
    return out


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """A run folder holding a freshly initialised `tiny` network, saved as training saves one."""
    root = tmp_path_factory.mktemp("plan") / "tiny"
    _, params, batch_stats = nnx.split(create_model(MODEL, seed=0), nnx.Param, nnx.BatchStat)
    checkpoints = RunCheckpoints(root / "checkpoints")
    checkpoints.write_configs(MODEL, TrainConfig(preset="tiny", steps=1).to_dict())
    checkpoints.save("best", 0, {"params": params, "batch_stats": batch_stats}, {"step": 0})
    checkpoints.wait()
    checkpoints.close()
    return root


@pytest.fixture(scope="module")
def predictor(run_dir):
    return load_model(run_dir)


def _world(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    return points @ pose[:3, :3].T + pose[:3, 3]


def test_se2_plan_in_the_camera_frame(images, predictor):
    depth, pose = images["down"]
    plan = plan_grasps(depth, INTRINSICS, predictor, n_candidates=N, mode="se2", seed=0)
    assert plan.frame == "camera" and plan.mode == "se2" and plan.n_valid == N
    q = np.asarray(plan.scores)
    assert np.all(np.diff(q) <= 0) and np.all((q > 0) & (q < 1))
    # q̂ is the network's on the returned patches.
    np.testing.assert_allclose(q, np.asarray(predictor.predict(plan.patches)), atol=1e-6)
    # Top-down: every approach is the viewing axis, camera +z.
    np.testing.assert_array_equal(np.asarray(plan.approaches), np.tile([0.0, 0.0, 1.0], (N, 1)))
    points = np.asarray(plan.centers, np.float64)
    assert np.all(box_distance(_world(points, pose)) < 2e-5)
    rows, cols = np.asarray(plan.pixels).T
    # The contact is the pixel's point moved onto its neighbours' mean plane: on this noise-free
    # box top, the pixel's point up to float32 round-off of the mean.
    np.testing.assert_allclose(points[:, 2], depth[rows, cols], rtol=0, atol=2e-6)
    np.testing.assert_allclose(CAMERA.fx * points[:, 0] / points[:, 2] + CAMERA.cx, cols, atol=1e-3)
    np.testing.assert_allclose(CAMERA.fy * points[:, 1] / points[:, 2] + CAMERA.cy, rows, atol=1e-3)
    # The quality map holds candidates' q̂ on the object and nothing off it.
    quality_map = np.asarray(plan.quality_map)
    assert quality_map.shape == depth.shape
    assert np.all(np.isnan(quality_map[depth == 0]))
    shown = quality_map[np.isfinite(quality_map)]
    assert shown.size > 0.8 * np.sum(depth > 0)
    assert np.all(np.isin(shown, q))
    assert dict(plan.seconds).keys() >= {"cloud", "candidates", "patches", "predict", "rank"}


def test_se3_approaches_are_the_top_face_normal(images, predictor):
    """Candidates drawn where the pad's disc lies on the flat top (a mask): the approach is minus
    its normal, world −z, exactly on a noise-free image and within 2° under 2 mm depth noise."""
    depth, pose = images["oblique"]
    points, _ = depth_to_points(depth, pose, CAMERA)
    mask = inner_top(np.asarray(points).reshape(*depth.shape, 3))
    assert mask.sum() > 2 * N
    plan = plan_grasps(
        depth, INTRINSICS, predictor, n_candidates=N, mode="se3", camera_pose=pose, mask=mask
    )
    assert plan.frame == "world" and plan.n_valid == N
    approaches = np.asarray(plan.approaches)
    np.testing.assert_allclose(approaches, np.tile([0.0, 0.0, -1.0], (N, 1)), atol=1e-4)
    assert np.all(inner_top(np.asarray(plan.centers)))

    noisy = np.asarray(add_depth_noise(jnp.asarray(depth), jax.random.key(0), 0.002))
    plan = plan_grasps(
        noisy, INTRINSICS, predictor, n_candidates=N, mode="se3", camera_pose=pose, mask=mask
    )
    angle = np.degrees(np.arccos(np.clip(-np.asarray(plan.approaches)[:, 2], -1.0, 1.0)))
    assert plan.n_valid > N // 2 and np.all(angle[np.asarray(plan.valid)] < 2.0)
    # SE(2) from the same camera approaches along its (tilted) viewing axis.
    plan = plan_grasps(depth, INTRINSICS, predictor, n_candidates=N, camera_pose=pose, mask=mask)
    np.testing.assert_allclose(np.asarray(plan.approaches), np.tile(pose[:3, 2], (N, 1)), atol=1e-6)


def test_patches_are_the_synthesis_patch_builders(images, predictor):
    """The planner's patches (windows of the image) equal `patches_from_points` — the builder
    dataset synthesis uses — on the whole cloud of the image, at the plan's frames."""
    depth, pose = images["oblique"]
    plan = plan_grasps(depth, INTRINSICS, predictor, n_candidates=N, mode="se3", camera_pose=pose)
    points, valid = depth_to_points(depth, pose, CAMERA)
    expected = patches_from_points(points, valid, plan.centers, plan.frames)
    np.testing.assert_allclose(np.asarray(plan.patches), np.asarray(expected), rtol=0, atol=1e-6)
    whole = patches_from_depth(depth, pose, plan.centers, plan.frames, CAMERA)
    np.testing.assert_allclose(np.asarray(plan.patches), np.asarray(whole), rtol=0, atol=1e-6)
    # Frames are orthonormal with the approach as z, and the patches see the surface.
    frames = np.asarray(plan.frames)
    np.testing.assert_allclose(
        frames @ frames.transpose(0, 2, 1), np.tile(np.eye(3), (N, 1, 1)), atol=1e-5
    )
    np.testing.assert_allclose(frames[:, 2], np.asarray(plan.approaches), atol=1e-6)
    centre = np.asarray(plan.patches)[:, 2, 9:15, 9:15].reshape(N, -1)
    assert np.all(np.any(centre < Gripper().band_height, axis=1))


def test_one_set_of_programs_serves_every_call(images, predictor):
    """Other images, modes, seeds and poses of the same size compile nothing new."""
    stages = [
        planning._cloud, planning._sample, planning._approach, planning._rank, patches_from_depth,
    ]  # fmt: skip
    depth, pose = images["down"]
    plan_grasps(depth, INTRINSICS, predictor, n_candidates=N, seed=1)
    before = [stage._cache_size() for stage in stages]
    for name, mode, seed in (("oblique", "se3", 2), ("down", "se3", 3), ("oblique", "se2", 4)):
        depth, pose = images[name]
        plan = plan_grasps(
            depth, INTRINSICS, predictor, n_candidates=N, mode=mode, seed=seed,
            camera_pose=pose if name == "oblique" else None,
        )  # fmt: skip
        assert plan.n_valid == N
    assert [stage._cache_size() for stage in stages] == before


def test_plan_grasps_rejects_bad_input(images, predictor):
    depth, _ = images["down"]
    cases = [
        (dict(depth=np.zeros_like(depth)), "no valid depth"),
        (dict(depth=-depth), "negative"),
        (dict(depth=depth[0]), r"\(H, W\) image"),
        (dict(intrinsics=(150.0, 0.0, 79.5, 59.5)), "invalid intrinsics"),
        (dict(intrinsics=(150.0, 150.0, 79.5)), "fx, fy, cx, cy"),
        (dict(mode="se4"), "mode"),
        (dict(n_candidates=0), "n_candidates"),
        (dict(mask=np.ones((3, 3), bool)), "mask"),
        (dict(intrinsics=CAMERA.replace(width=100)), "the camera is"),
    ]
    for change, message in cases:
        args = {"depth": depth, "intrinsics": INTRINSICS, **change}
        with pytest.raises(ValueError, match=message):
            plan_grasps(args.pop("depth"), args.pop("intrinsics"), predictor, **args)


# --- the command line -----------------------------------------------------------------------------


def _plan_cli(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(["plan", *argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def _intrinsics() -> list[str]:
    return ["--intrinsics", *(f"{v:g}" for v in INTRINSICS)]


def test_cli_plan_on_a_16_bit_png(images, run_dir, tmp_path, capsys):
    depth, pose = images["down"]
    png = tmp_path / "depth.png"
    Image.fromarray(np.round(depth * 1000.0).astype(np.uint16)).save(png)
    out = tmp_path / "out"
    args = ["--depth", str(png), *_intrinsics(), "--model", str(run_dir), "--candidates", str(N)]
    code, stdout, stderr = _plan_cli(capsys, *args, "--out", str(out))
    assert code == 0, stderr
    assert "best q̂" in stdout and "grasps.json" in stdout
    report = json.loads((out / "grasps.json").read_text())
    assert report["frame"] == "camera" and report["mode"] == "se2"
    grasps = report["grasps"]
    assert len(grasps) == N and [g["rank"] for g in grasps] == list(range(1, N + 1))
    q = [g["q_hat"] for g in grasps]
    assert q == sorted(q, reverse=True)
    points = np.array([g["point"] for g in grasps])
    # Millimetre depths: the points lie within half a millimetre (along the ray) of the surface.
    assert np.all(box_distance(_world(points, pose)) < 6e-4)
    approaches = np.array([g["approach"] for g in grasps])
    np.testing.assert_array_equal(approaches, np.tile([0.0, 0.0, 1.0], (N, 1)))
    image = (out / "plan.png").read_bytes()
    assert image[:8] == b"\x89PNG\r\n\x1a\n" and len(image) > 5000
    assert set(report["seconds"]) >= {"cloud", "candidates", "approach", "patches", "predict"}


def test_cli_plan_se3_on_a_npy(images, run_dir, tmp_path, capsys):
    depth, pose = images["oblique"]
    npy = tmp_path / "depth.npy"
    np.save(npy, np.where(depth > 0, depth, np.nan))  # NaN holes read as no return
    out = tmp_path / "out"
    args = ["--depth", str(npy), *_intrinsics(), "--model", str(run_dir), "--se3"]
    code, _, stderr = _plan_cli(capsys, *args, "--candidates", str(N), "--out", str(out))
    assert code == 0, stderr
    report = json.loads((out / "grasps.json").read_text())
    assert report["mode"] == "se3" and len(report["grasps"]) == N
    points = _world(np.array([g["point"] for g in report["grasps"]]), pose)
    approaches = np.array([g["approach"] for g in report["grasps"]]) @ pose[:3, :3].T
    np.testing.assert_allclose(np.linalg.norm(approaches, axis=1), 1.0, atol=1e-5)
    # Contacts lie on the box; within a pixel or two of a crease, the mean plane of the contact's
    # own face (the noise filter of `_approach`) may cut the crease by a fraction of a millimetre.
    distance = box_distance(points)
    assert np.median(distance) < 2e-6 and np.all(distance < 1e-3)
    on_top = inner_top(points)
    assert np.all(distance[on_top] < 2e-5)
    np.testing.assert_allclose(
        approaches[on_top], np.tile([0, 0, -1.0], (on_top.sum(), 1)), atol=1e-4
    )
    # Every approach points into the surface, away from the camera.
    assert np.all(np.sum(approaches * (points - pose[:3, 3]), axis=1) > 0)


def _bad_inputs(tmp: Path, run_dir: Path) -> list[tuple[list[str], str]]:
    good = tmp / "good.npy"
    np.save(good, np.full((12, 16), 0.4, np.float32))
    np.save(tmp / "rgb.npy", np.ones((12, 16, 3), np.float32))
    np.save(tmp / "int.npy", np.full((12, 16), 400, np.int32))
    np.save(tmp / "zeros.npy", np.zeros((12, 16), np.float32))
    Image.fromarray(np.full((12, 16), 40, np.uint8)).save(tmp / "eight.png")
    Image.fromarray(np.zeros((12, 16), np.uint16)).save(tmp / "holes.png")
    (tmp / "depth.txt").write_text("0.4")
    (tmp / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\nnot a png")
    intrinsics = ["--intrinsics", "15", "15", "7.5", "5.5"]
    model = ["--model", str(run_dir), "--out", str(tmp / "out")]
    return [
        (["--depth", str(tmp / "missing.png"), *intrinsics, *model], "file not found"),
        (["--depth", str(tmp / "rgb.npy"), *intrinsics, *model], "expected a 2-D depth image"),
        (["--depth", str(tmp / "int.npy"), *intrinsics, *model], "expected float depth"),
        (["--depth", str(tmp / "zeros.npy"), *intrinsics, *model], "no valid depth"),
        (["--depth", str(tmp / "eight.png"), *intrinsics, *model], "16-bit PNG"),
        (["--depth", str(tmp / "holes.png"), *intrinsics, *model], "no valid depth"),
        (["--depth", str(tmp / "broken.png"), *intrinsics, *model], "unreadable PNG"),
        (["--depth", str(tmp / "depth.txt"), *intrinsics, *model], "unsupported depth image"),
        (["--depth", str(tmp), *intrinsics, *model], "is a folder"),
        (["--depth", str(good), "--intrinsics", "0", "15", "7.5", "5.5", *model], "focal lengths"),
        (["--depth", str(good), "--intrinsics", "15", "-1", "7.5", "5.5", *model], "focal lengths"),
        (["--depth", str(good), "--intrinsics", "15", "15", "7.5", *model], "expected 4 arguments"),
        (["--depth", str(good), "--intrinsics", "15", "nan", "7", "5", *model], "must be finite"),
        (["--depth", str(good), *intrinsics, "--model", str(tmp / "nowhere"), "--out", str(tmp / "o")], "--model"),
        (["--depth", str(good), *intrinsics, "--model", "no-such-model", "--out", str(tmp / "o")], "--model no-such-model"),
        (["--depth", str(good), *intrinsics, *model, "--max-depth", "0.1"], "no pixel"),
        (["--depth", str(good), *intrinsics, *model, "--candidates", "0"], "positive integer"),
        (["--depth", str(good), *intrinsics, *model, "--se2", "--se3"], "not allowed with"),
    ]  # fmt: skip


def test_cli_plan_bad_input_is_one_line_and_exit_2(tmp_path, run_dir, capsys):
    for argv, message in _bad_inputs(tmp_path, run_dir):
        code, stdout, stderr = _plan_cli(capsys, *argv)
        lines = stderr.strip().splitlines()
        assert code == 2 and stdout == "", (argv, stderr)
        assert len(lines) == 1 and lines[0].startswith("vacgrasp: error: "), (argv, stderr)
        assert message in lines[0] and "Traceback" not in stderr, (argv, lines[0])
    assert not (tmp_path / "out" / "grasps.json").exists()


def test_cli_plan_passes_model_names_to_load_model(
    images, predictor, tmp_path, capsys, monkeypatch
):
    """`--model NAME` reaches `checkpoint.load_model` unchanged (bundled names work as soon as
    `load_model` knows them); the default is "gacnn"."""
    from vacgrasp_jax.learn import checkpoint

    asked = []
    monkeypatch.setattr(checkpoint, "load_model", lambda name: asked.append(name) or predictor)
    npy = tmp_path / "depth.npy"
    np.save(npy, images["down"][0])
    common = ["--depth", str(npy), *_intrinsics(), "--candidates", str(N)]
    assert _plan_cli(capsys, *common, "--model", "cnn", "--out", str(tmp_path / "a"))[0] == 0
    assert _plan_cli(capsys, *common, "--out", str(tmp_path / "b"))[0] == 0
    assert asked == ["cnn", "gacnn"]


def test_read_depth_image_units(tmp_path):
    millimetres = np.array([[0, 400, 1234], [65535, 1, 0]], np.uint16)
    Image.fromarray(millimetres).save(tmp_path / "d.png")
    np.testing.assert_array_equal(
        read_depth_image(tmp_path / "d.png"), millimetres / np.float32(1000)
    )
    np.save(tmp_path / "d.npy", np.array([[0.4, np.inf], [-0.0, 0.5]]))
    expected = np.array([[0.4, 0.0], [0.0, 0.5]], np.float32)
    np.testing.assert_array_equal(read_depth_image(tmp_path / "d.npy"), expected)
    np.save(tmp_path / "neg.npy", np.array([[0.4, -0.1]]))
    with pytest.raises(DepthImageError, match="negative"):
        read_depth_image(tmp_path / "neg.npy")


def test_candidate_draw_is_independent_of_the_depth_noise():
    """A control step's two seeds (`loop._attempt_seeds`): candidates drawn on a noisy flat plane
    carry the noise of any N pixels (mean ~0), and the contacts are nearer the true plane than
    their pixels. With one seed for both, the draw picked the pixels of largest noise."""
    from vacgrasp_jax.grasping.loop import _attempt_seeds

    sigma, plane = 0.002, 0.33
    flat = jnp.full((CAMERA.height, CAMERA.width), plane, jnp.float32)
    noise_seed, plan_seed = _attempt_seeds(7, 3)
    assert noise_seed != plan_seed

    def drawn_noise(noise_seed, plan_seed):
        noisy = np.asarray(add_depth_noise(flat, jax.random.key(noise_seed), sigma))
        plan = plan_grasps(
            noisy, INTRINSICS, scorer=lambda p, a, x: jnp.zeros(len(p)), n_candidates=N,
            seed=plan_seed,
        )  # fmt: skip
        rows, cols = np.asarray(plan.pixels).T
        return noisy[rows, cols] - plane, np.asarray(plan.centers)[:, 2] - plane

    pixels, contacts = drawn_noise(noise_seed, plan_seed)
    assert abs(pixels.mean()) < 4 * sigma / np.sqrt(N)
    assert np.sqrt(np.mean(contacts**2)) < 0.5 * np.sqrt(np.mean(pixels**2))
    shared, _ = drawn_noise(noise_seed, noise_seed)
    assert shared.mean() > 1.5 * sigma  # the bug this guards against

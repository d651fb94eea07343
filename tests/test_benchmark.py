"""The clutter benchmark: statistics, the SuctionNet export, the center policy, rounds (deterministic
given their seed) and the benchmark's files (resumed after a kill to the same bytes)."""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest
import trimesh

from vacgrasp_jax.cli import main
from vacgrasp_jax.data.config import ConfigError
from vacgrasp_jax.grasping.benchmark import (
    PAPER_TABLE_II,
    ApproachSection,
    BenchmarkConfig,
    BenchmarkError,
    JudgeSection,
    MethodsSection,
    ObjectsSection,
    RoundsSection,
    ScenesSection,
    run_benchmark,
    summarize,
    wilson_interval,
    write_results,
)
from vacgrasp_jax.grasping.loop import Env, RoundConfig, run_round
from vacgrasp_jax.grasping.policies import (
    CENTER_CELL,
    RankedGrasps,
    center_policy,
    suctionnet_array,
)
from vacgrasp_jax.grasping.scenes import Scene, SceneObject, load_scene, scene_library
from vacgrasp_jax.grasping.view import SceneView, ViewConfig, observe_scene

# Two cheap rounds: the center policy on two Basic levels, three objects each, hull shapes.
CONFIG = BenchmarkConfig(
    objects=ObjectsSection(source="embedded"),
    scenes=ScenesSection(levels=(1, 2), n_clutters=1, n_objects=3, pieces="hull"),
    methods=MethodsSection(names=("center",)),
    rounds=RoundsSection(max_attempts=4),
)


def test_wilson_interval_known_values():
    low, high = wilson_interval(5, 10)
    assert low == pytest.approx(0.2366, abs=1e-4) and high == pytest.approx(0.7634, abs=1e-4)
    low, high = wilson_interval(0, 10)
    assert low == 0.0 and high == pytest.approx(0.2775, abs=1e-4)
    low, high = wilson_interval(50, 50)
    assert high == pytest.approx(1.0) and low == pytest.approx(0.9287, abs=1e-4)
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_suctionnet_rows_are_in_the_camera_frame():
    pose = ViewConfig(height=0.65).pose().astype(np.float64)  # straight down from 0.65 m
    grasps = RankedGrasps(
        centers=np.array([[0.1, 0.2, 0.05]]),
        approaches=np.array([[0.0, 0.0, -1.0]]),
        scores=np.array([0.8]),
        n_candidates=1,
        seconds={},
    )
    rows = suctionnet_array(grasps, pose)
    assert rows.shape == (1, 7) and rows.dtype == np.float32
    assert rows[0, 0] == pytest.approx(0.8)
    # The normal points back at the camera: minus the camera's viewing axis (+z in OpenCV).
    np.testing.assert_allclose(rows[0, 1:4], [0.0, 0.0, -1.0], atol=1e-6)
    # World (0.1, 0.2, 0.05) seen from (0, 0, 0.65) looking down, image up = world +y.
    np.testing.assert_allclose(rows[0, 4:7], [0.1, -0.2, 0.60], atol=1e-6)


def test_center_policy_aims_at_the_centre_of_the_largest_clutter():
    h, w = 40, 60
    spacing = 0.002  # the static camera's pixel on a 10 cm top
    mask = np.zeros((h, w), bool)
    mask[5:10, 5:10] = True  # a small object
    mask[20:35, 30:50] = True  # the clutter: an L of two touching objects
    mask[20:25, 50:58] = True
    rows, cols = np.mgrid[:h, :w]
    points = np.stack([cols * spacing, -rows * spacing, np.where(mask, 0.05, 0.0)], -1).astype(
        np.float32
    )
    view = SceneView(
        depth=np.ones((h, w), np.float32),
        points=points,
        valid=np.ones((h, w), bool),
        mask=mask,
        camera=ViewConfig().camera,
        pose=ViewConfig().pose(),
        overflow=False,
    )
    ranked = center_policy(collision=None)(view, 0)
    big = np.argwhere(mask[:, 25:]) + [0, 25]
    centroid = np.array([big[:, 1].mean() * spacing, -big[:, 0].mean() * spacing])
    # On the table, within one height-map cell of the clutter's centroid, on the clutter's top.
    assert np.linalg.norm(ranked.centers[0, :2] - centroid) <= CENTER_CELL
    assert ranked.centers[0, 2] == pytest.approx(0.05)
    np.testing.assert_allclose(ranked.approaches[0], [0, 0, -1], atol=1e-6)
    empty = dataclasses.replace(view, mask=np.zeros((h, w), bool))
    assert center_policy()(empty, 0).empty


def test_center_policy_takes_the_centre_on_the_table_not_in_the_image():
    """A 6 × 6 × 20 cm column off the camera's axis: the image shows its top and one long side, so
    the centroid of its pixels lies 3 cm off the top; on the height map it is the top's centre."""
    column = trimesh.creation.box((0.06, 0.06, 0.2))
    obj = SceneObject("column", "", 1.0, 1.0, (0.25, 0.2, 0.1), (1.0, 0.0, 0.0, 0.0))
    scene = Scene(level=1, seed=0, source="test", objects=(obj,))
    view = observe_scene(scene, {"column": column}, seed=1)
    rows, cols = np.nonzero(view.mask)
    pixel = view.points[int(np.round(rows.mean())), int(np.round(cols.mean()))]
    assert np.linalg.norm(pixel[:2] - [0.25, 0.2]) > 0.01  # the image's centroid is off the top
    ranked = center_policy()(view, 0)
    np.testing.assert_allclose(ranked.centers[0, :2], [0.25, 0.2], atol=CENTER_CELL)
    assert ranked.centers[0, 2] == pytest.approx(0.2, abs=0.01)


def test_summary_rows_count_and_compare_with_the_paper():
    config = dataclasses.replace(CONFIG, methods=MethodsSection(names=("center", "gacnn-se3")))
    attempts = [{"n_candidates": 1, "outcome": {"success": s}} for s in (True, False, True)]
    records = [
        {"method": "center", "level": 1, "objects": 3, "removed": ["a", "b"], "successes": 2,
         "attempts": attempts},
        {"method": "center", "level": 2, "objects": 3, "removed": [], "successes": 0,
         "attempts": attempts[1:2]},
    ]  # fmt: skip
    rows = {(r["method"], r["level"]): r for r in summarize(config, records)}
    one = rows["center", 1]
    assert (one["attempts"], one["successes"], one["success_rate"]) == (3, 2, 66.7)
    assert one["declutter_rate"] == 66.7 and one["paper_success_rate"] == 100.0
    assert rows["center", 2]["paper_success_rate"] == PAPER_TABLE_II["center"][1]
    overall = rows["center", "all"]
    assert (overall["attempts"], overall["removed"], overall["objects"]) == (4, 2, 6)
    assert rows["gacnn-se3", 1]["attempts"] == 0 and rows["gacnn-se3", 1]["success_rate"] is None
    # An attempt at an object beyond the gripper is counted apart.
    beyond = {"n_candidates": 1, "outcome": {"success": False, "target_holdable": False}}
    records[0]["attempts"] = [*attempts, beyond]
    one = {(r["method"], r["level"]): r for r in summarize(config, records)}["center", 1]
    assert (one["attempts"], one["beyond_gripper"], one["success_rate"]) == (4, 1, 50.0)
    assert one["success_rate_holdable"] == 66.7


def test_conditions_are_every_combination_of_the_listed_values():
    one = ApproachSection(mode="closed", offset_mm=1.33).conditions()
    assert [(c.mode, c.offset_mm, c.name) for c in one] == [("closed", 1.33, "")]
    section = ApproachSection(mode=("closed", "teleport", "open"), offset_mm=(0.0, 2.67))
    names = [c.name for c in section.conditions()]
    assert names == ["closed-0mm", "closed-2.67mm", "teleport", "open-0mm", "open-2.67mm"]
    wrist = ApproachSection(mode="wrist").config()
    assert (wrist.mode, wrist.first_view, wrist.home_tilt_deg) == ("closed", "wrist", 0.0)
    both = ApproachSection(mode="multiview").config()
    assert (both.mode, both.first_view, both.home_tilt_deg) == ("closed", "both", 30.0)
    assert ApproachSection().config() is None  # teleport
    with pytest.raises(ConfigError, match="offset_mm"):
        ApproachSection(offset_mm=(1.0, 1.0)).conditions()
    with pytest.raises(ConfigError, match="rate"):
        dataclasses.replace(CONFIG, approach=ApproachSection(mode=("open", "closed"), rate=0.0))


def test_a_sweep_writes_its_figures_and_the_motion_table(tmp_path):
    """Rounds of two modes at two offsets: the tables get a row each, with its failures, and
    levels.png, motion.png and motion.md are written (from the round files alone)."""
    approach = ApproachSection(mode=("wrist", "open"), offset_mm=(0.0, 2.67))
    config = dataclasses.replace(
        CONFIG, methods=MethodsSection(names=("gacnn-se2",)), approach=approach
    )
    win = {"n_candidates": 64, "seconds": {}, "outcome": {"success": True}}
    lost = {"n_candidates": 64, "seconds": {}, "outcome": {"success": False, "reason": "missed"}}
    for c, attempts in zip(approach.conditions(), ([win, win], [win, lost], [win], [lost, lost])):
        for level in (1, 2):
            record = {"method": "gacnn-se2", "condition": c.name, "level": level, "clutter": 0,
                      "objects": 3, "removed": ["a"], "successes": sum(a is win for a in attempts),
                      "attempts": attempts}  # fmt: skip
            path = tmp_path / "rounds" / "gacnn-se2" / c.name / f"L{level}-0.json"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(record))
    summary = write_results(config, tmp_path)
    rows = {(r["condition"], r["level"]): r for r in summary["rows"]}
    assert rows["open-2.67mm", "all"]["successes"] == 0
    assert rows["open-2.67mm", "all"]["failures"] == "missed 4"
    assert rows["wrist-2.67mm", 1]["success_rate"] == 50.0
    assert (tmp_path / "levels.png").stat().st_size > 0
    assert (tmp_path / "motion.png").stat().st_size > 0
    motion = (tmp_path / "motion.md").read_text()
    assert "| 2.67 | wrist | 2/4 | 50.0 (15–85) | missed 2 |" in motion
    assert "| 0 | open | 2/2 | 100.0 (34–100) | — |" in motion
    assert "gacnn-se2 · open-2.67mm" in (tmp_path / "table.md").read_text()


def test_bad_configs_are_refused_in_one_line():
    with pytest.raises(ConfigError, match="unknown"):
        dataclasses.replace(CONFIG, methods=MethodsSection(names=("gqcnn",)))
    with pytest.raises(ConfigError, match="levels"):
        dataclasses.replace(CONFIG, scenes=ScenesSection(levels=(0, 10)))
    with pytest.raises(ConfigError, match="max_tilt_deg"):
        dataclasses.replace(CONFIG, methods=MethodsSection(max_tilt_deg=0.0))
    with pytest.raises(ConfigError, match="clearance_mm"):
        dataclasses.replace(CONFIG, methods=MethodsSection(clearance_mm=-1.0))
    with pytest.raises(ConfigError, match="pre_grasp"):
        dataclasses.replace(CONFIG, judge=JudgeSection(pre_grasp=-0.1))


def _untimed(path):
    """The attempts of an attempts.jsonl without their wall times (all that may differ)."""
    lines = [json.loads(line) for line in path.read_text().splitlines()]
    return [{k: v for k, v in a.items() if k != "seconds"} for a in lines]


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "run"
    summary = run_benchmark(CONFIG, out)
    return out, summary


@pytest.mark.slow  # a whole benchmark run (~70 s), shared by these four
def test_benchmark_writes_its_files(finished):
    out, summary = finished
    assert summary["rounds"] == 2
    for name in ("config.json", "attempts.jsonl", "table.csv", "table.md", "timings.csv"):
        assert (out / name).stat().st_size > 0, name
    lines = (out / "attempts.jsonl").read_text().splitlines()
    records = [
        json.loads(p.read_text()) for p in sorted((out / "rounds" / "center").glob("*.json"))
    ]
    assert len(lines) == sum(len(r["attempts"]) for r in records) > 0
    for r in records:
        assert len(r["attempts"]) <= 4 and r["ended"] in ("cleared", "failures", "budget")
        assert (out / "pictures" / "center" / f"L{r['level']}-0.png").exists()
        assert len(r["removed"]) == r["successes"]
    table = (out / "table.md").read_text()
    assert "| center |" in table and "/ 100.0" in table  # ours beside the paper's 100 % at L1


@pytest.mark.slow  # a whole benchmark run (~70 s), shared by these four
def test_a_finished_rounds_video_is_made_without_changing_it(finished, tmp_path):
    """`videos=1` on a finished run: the first round runs again to be filmed (the pad teleports
    here: its choice and verdict a frame each), and its files stay the same."""
    out, _ = finished
    again = tmp_path / "again"
    shutil.copytree(out, again)
    run_benchmark(CONFIG, again, videos=1)
    gif = again / "videos" / "center" / "L1-0.gif"
    assert gif.stat().st_size > 0
    assert not (again / "videos" / "center" / "L2-0.gif").exists()
    for name in ("table.md", "table.csv"):
        assert (again / name).read_bytes() == (out / name).read_bytes()
    assert _untimed(again / "attempts.jsonl") == _untimed(out / "attempts.jsonl")


@pytest.mark.slow  # a whole benchmark run (~70 s), shared by these four
def test_round_is_deterministic_given_its_seed(finished):
    out, _ = finished
    scene = load_scene(out / "scenes" / "L1-0.json")
    env = Env(library=scene_library(scene))
    first = run_round(center_policy(), scene, env, RoundConfig(max_attempts=2), seed=7)
    again = run_round(center_policy(), scene, env, RoundConfig(max_attempts=2), seed=7)
    assert [a.outcome for a in first.attempts] == [a.outcome for a in again.attempts]
    assert len(first.attempts) == 2
    assert [a.point for a in first.attempts] == [a.point for a in again.attempts]


@pytest.mark.slow  # a whole benchmark run (~70 s), shared by these four
def test_resume_after_a_kill_gives_the_same_files(finished, tmp_path):
    out, _ = finished
    resumed = tmp_path / "resumed"
    # A run killed during its second round: its scenes and first round are on disk, nothing else.
    (resumed / "rounds" / "center").mkdir(parents=True)
    shutil.copytree(out / "scenes", resumed / "scenes")
    shutil.copy(out / "config.json", resumed / "config.json")
    shutil.copy(out / "rounds" / "center" / "L1-0.json", resumed / "rounds" / "center")
    run_benchmark(CONFIG, resumed)
    for name in ("table.csv", "table.md"):
        assert (resumed / name).read_bytes() == (out / name).read_bytes(), name

    assert _untimed(resumed / "attempts.jsonl") == _untimed(out / "attempts.jsonl")


@pytest.mark.slow  # ~1 min: a Ray cluster of two workers, each compiling its own programs
def test_ray_backend_gives_the_local_results(finished, tmp_path):
    """Rounds on Ray workers: the same attempts and tables as the local run (the scenes are
    made first, in the driver, so both see the same ones)."""
    pytest.importorskip(
        "ray", reason="the Ray backend needs the ray extra: pip install -e '.[ray]'"
    )
    import ray

    out, _ = finished
    try:
        run_benchmark(CONFIG, tmp_path / "ray", backend="ray", workers=2)
    finally:
        ray.shutdown()
    for name in ("table.csv", "table.md"):
        assert (tmp_path / "ray" / name).read_bytes() == (out / name).read_bytes(), name

    assert _untimed(tmp_path / "ray" / "attempts.jsonl") == _untimed(out / "attempts.jsonl")


@pytest.mark.slow  # a whole benchmark run (~70 s), shared by these four
def test_another_config_in_the_same_folder_is_refused(finished):
    out, _ = finished
    other = dataclasses.replace(CONFIG, seed=1)
    with pytest.raises(BenchmarkError, match="another config"):
        run_benchmark(other, out)


def test_cli_benchmark_errors_are_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('[methods]\nnames = ["gqcnn"]\n')
    assert main(["benchmark", "--config", str(bad), "--out", str(tmp_path / "o")]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown" in err[0]
    folder = tmp_path / "x.toml"
    folder.write_text("[objects]\nsource = 'no/such/folder'\n")
    assert main(["benchmark", "--config", str(folder), "--out", str(tmp_path / "o2")]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a folder" in err[0]


def test_dexnet_ties_go_to_the_tighter_seal():
    from types import SimpleNamespace

    from vacgrasp_jax.grasping.dexnet import DexNet3Config
    from vacgrasp_jax.grasping.policies import dexnet_score

    result = SimpleNamespace(
        scores=np.array([1.0, 1.0, 0.875, 0.0]), max_stretch=np.array([0.05, 0.01, 0.0, np.inf])
    )
    score = dexnet_score(result, DexNet3Config())
    assert list(np.argsort(-score)) == [1, 0, 2, 3]  # ties by stretch, qualities kept in order
    assert score[3] == 0.0 and np.all(score[:3] - result.scores[:3] <= 0.01 + 1e-12)

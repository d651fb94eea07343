"""The `vacgrasp` command line, run in-process (JAX compiles are shared across tests), plus the
surface grasp sampler the demo relies on.

Objects are chosen from one mesh size bucket (cube, can: 4096 faces), and the demo's batch is 32
grasps, so the file's programs are those test_quality and test_projection compile already.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vacgrasp_jax.cli import COMMANDS, main
from vacgrasp_jax.cli import quality as quality_commands
from vacgrasp_jax.world.objects import OBJECT_NAMES, make_object
from vacgrasp_jax.world.sampling import sample_surface_grasps

REPO = Path(__file__).resolve().parents[1]
# A flat top grasp on the cube (side 60 mm, base on z = 0).
POSE = ["--center", "0", "0", "0.06", "--approach", "0", "0", "-1"]
RESULT_KEYS = {
    "q",
    "feasible",
    "pressure",
    "contact_area",
    "vacuum_area",
    "n_contact",
    "wrench",
    "violation",
    "overflow",
}


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    captured = capsys.readouterr()
    return code, captured.out, captured.err


# --- objects ---------------------------------------------------------------------------------------


def test_objects_table_lists_every_object(capsys):
    code, out, _ = run(capsys, "objects")
    assert code == 0
    for name in OBJECT_NAMES:
        assert name in out
    assert "NSVR" in out and "Complex" in out


def test_objects_json(capsys):
    code, out, _ = run(capsys, "objects", "--json")
    assert code == 0
    rows = json.loads(out)
    assert [r["name"] for r in rows] == list(OBJECT_NAMES)
    for row in rows:
        assert row["faces"] > 0 and len(row["extent_mm"]) == 3
        assert row["class"] in ("Basic", "Typical", "Complex")


def test_module_entry_point():
    """`python -m vacgrasp_jax` is the command line (its commands are tested in-process; `objects`
    here spent ~8 s measuring every object's list sizes in a fresh process)."""
    proc = subprocess.run(
        [sys.executable, "-m", "vacgrasp_jax", "--help"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("usage: vacgrasp ") and "synthesize" in proc.stdout


# --- quality ---------------------------------------------------------------------------------------


def test_quality_text_and_json(capsys):
    code, out, _ = run(capsys, "quality", "cube", *POSE)
    assert code == 0
    for label in ("q ", "feasible", "pressure p", "cm²", "A_cov", "contact triangles", "overflow"):
        assert label in out

    code, out, _ = run(capsys, "quality", "cube", *POSE, "--json")
    assert code == 0
    info = json.loads(out)
    assert RESULT_KEYS <= info.keys()
    assert 0.0 < info["q"] <= 1.0
    # A flat top contact: well above the no-contact value e^-1.
    assert info["q"] > 0.5 and info["feasible"] and info["n_contact"] > 0
    assert len(info["wrench"]) == 4


@pytest.mark.slow  # ~8 s, a reference program of its own; test_reference checks the solver
def test_quality_clarabel_matches_jax(capsys):
    pytest.importorskip("vacgrasp_jax.sim.reference")
    code, out, err = run(capsys, "quality", "cube", *POSE, "--solver", "clarabel", "--json")
    assert code == 0, err
    reference = json.loads(out)
    assert RESULT_KEYS <= reference.keys() and reference["solver"] == "clarabel"
    _, out, _ = run(capsys, "quality", "cube", *POSE, "--json")
    assert reference["q"] == pytest.approx(json.loads(out)["q"], abs=5e-3)


@pytest.mark.slow  # ~10 s, a mesh bucket of its own; test_meshes reads files, the tests above the CLI
def test_quality_mesh_file(capsys, tmp_path):
    path = tmp_path / "cube.stl"
    make_object("cube").export(path)
    code, out, err = run(capsys, "quality", str(path), *POSE, "--json")
    assert code == 0, err
    assert 0.5 < json.loads(out)["q"] <= 1.0


# --- bad input -------------------------------------------------------------------------------------


DYNAMIC = str(Path(__file__).resolve().parents[1] / "experiments" / "benchmark_dynamic_quick.toml")


def _bad_inputs(tmp_path: Path) -> dict[str, list[str]]:
    """argv of each bad-input case; `garbage.obj` and `a_file` are created by the test."""
    garbage = tmp_path / "garbage.obj"
    a_file = tmp_path / "a_file"
    return {
        "missing file": ["quality", str(tmp_path / "missing.stl"), *POSE],
        "unreadable file": ["quality", str(garbage), *POSE],
        "folder as mesh": ["quality", str(tmp_path), *POSE],
        "unknown object": ["quality", "no_such_object", *POSE],
        "zero approach": "quality cube --center 0 0 0.06 --approach 0 0 0".split(),
        "nan center": "quality cube --center 0 nan 0.06 --approach 0 0 -1".split(),
        "inf approach": "quality cube --center 0 0 0.06 --approach 0 0 -inf".split(),
        "nan roll": ["quality", "cube", *POSE, "--roll", "nan"],
        "two values": ["quality", "cube", "--center", "0", "0", "--approach", "0", "0", "-1"],
        "not a number": [
            "quality",
            "cube",
            "--center",
            "0",
            "0",
            "x",
            "--approach",
            "0",
            "0",
            "-1",
        ],
        "bad solver": ["quality", "cube", *POSE, "--solver", "cplex"],
        "no command": [],
        "unknown command": ["frobnicate"],
        "unknown demo object": ["demo", "--objects", "cube,nope", "--out", str(tmp_path / "d")],
        "zero grasps": ["demo", "--grasps", "0", "--out", str(tmp_path / "d")],
        "unwritable demo out": ["demo", "--grasps", "2", "--out", str(a_file / "sub")],
        "demo out is a file": ["demo", "--grasps", "2", "--out", str(a_file)],
        "unwritable show out": ["show-grasp", "cube", *POSE, "--out", str(a_file / "g.png")],
        "approach rate 0": [
            "benchmark",
            "--config",
            DYNAMIC,
            "--set",
            "approach.rate=0",
            "--out",
            str(tmp_path / "b"),
        ],
        "unknown approach mode": [
            "benchmark",
            "--config",
            DYNAMIC,
            "--set",
            "approach.mode=teleportation",
            "--out",
            str(tmp_path / "b"),
        ],
        "no videos": [
            "benchmark",
            "--config",
            DYNAMIC,
            "--video",
            "0",
            "--out",
            str(tmp_path / "b"),
        ],
        "a mode twice": [
            "benchmark",
            "--config",
            DYNAMIC,
            "--set",
            'approach.mode=["open", "open"]',
            "--out",
            str(tmp_path / "b"),
        ],
    }


BAD_CASES = list(_bad_inputs(Path("/nonexistent")))


@pytest.mark.parametrize("case", BAD_CASES)
def test_bad_input_is_one_line_error(capsys, tmp_path, case):
    (tmp_path / "garbage.obj").write_text("this is not a mesh\n")
    (tmp_path / "a_file").write_text("x")
    code, out, err = run(capsys, *_bad_inputs(tmp_path)[case])
    assert code == 2
    assert "Traceback" not in err and out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vacgrasp: error: "), err


@pytest.mark.parametrize(
    ("raised", "code"), [(RuntimeError("solver blew up"), 1), (KeyboardInterrupt(), 130)]
)
def test_runtime_failure_and_interrupt(capsys, monkeypatch, raised, code):
    def fail(args):
        raise raised

    monkeypatch.setattr(quality_commands, "_cmd_objects", fail)
    result, _, err = run(capsys, "objects")
    assert result == code
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vacgrasp: error: ") and "Traceback" not in err


def test_help_lists_every_command_and_each_has_its_own(capsys):
    code, out, _ = run(capsys, "--help")
    assert code == 0
    for name in COMMANDS:
        assert f"  {name} " in out, name
    code, out, _ = run(capsys, "benchmark", "--help")
    assert code == 0 and "--config" in out and "--set" in out and "--backend" in out
    code, _, err = run(capsys, "no-such-command")
    assert code == 2 and err.startswith("vacgrasp: error: ") and "no-such-command" in err


def test_a_command_imports_only_its_own_module():
    """`vacgrasp objects --help` loads the quality commands' module, not the other commands'."""
    probe = (
        "import sys; from vacgrasp_jax.cli import main; main(['objects', '--help']); "
        "print(sorted(m for m in sys.modules if m.startswith('vacgrasp_jax.cli.')))"
    )
    out = (
        subprocess.run(
            [sys.executable, "-c", probe], capture_output=True, text=True, check=True, cwd=REPO
        )
        .stdout.strip()
        .splitlines()[-1]
    )
    assert out == "['vacgrasp_jax.cli._common', 'vacgrasp_jax.cli.quality']", out


# --- pictures and the demo -------------------------------------------------------------------------


@pytest.mark.slow  # ~7 s; the demo test writes grasp pictures by default
def test_show_grasp_writes_png(capsys, tmp_path):
    out = tmp_path / "pictures" / "grasp.png"
    code, _, err = run(capsys, "show-grasp", "cube", *POSE, "--out", str(out))
    assert code == 0, err
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert out.stat().st_size > 10_000


@pytest.mark.slow  # ~40 s: the demo end to end, pictures included
def test_demo_writes_results_and_pictures(capsys, tmp_path):
    out = tmp_path / "demo"
    code, stdout, err = run(
        capsys, "demo", "--grasps", "32", "--objects", "cube,can", "--out", str(out)
    )
    assert code == 0, err
    assert "cube" in stdout and "can" in stdout and "grasps/s" in stdout
    assert "compile" in stdout  # the header says how throughput was measured
    assert "[2/2] can" in err  # progress goes to stderr
    results = json.loads((out / "results.json").read_text())
    assert [r["name"] for r in results["objects"]] == ["cube", "can"]
    for record in results["objects"]:
        assert 0.0 < record["mean_q"] <= record["best_q"] <= 1.0
        assert 0.0 <= record["feasible_fraction"] <= 1.0
        assert record["grasps_per_s"] > 0
        figure = out / record["figure"]
        assert figure.name == f"best_{record['name']}.png" and figure.stat().st_size > 10_000


# --- the demo's grasp sampler ----------------------------------------------------------------------


def test_sampling_is_deterministic_and_on_the_surface():
    tm = make_object("cube")
    c1, a1 = sample_surface_grasps(tm, 200, seed=3, cone_angle=0.2)
    c2, a2 = sample_surface_grasps(tm, 200, seed=3, cone_angle=0.2)
    np.testing.assert_array_equal(c1, c2)
    np.testing.assert_array_equal(a1, a2)
    assert c1.shape == a1.shape == (200, 3)
    np.testing.assert_allclose(np.linalg.norm(a1, axis=1), 1.0, atol=1e-12)
    # Cube centred in xy, base on z = 0, side 60 mm: every point lies on one of its faces.
    local = c1 - [0.0, 0.0, 0.03]
    np.testing.assert_allclose(np.abs(local).max(axis=1), 0.03, atol=1e-9)


def test_sampling_cone_is_uniform_on_the_cap():
    tm = make_object("cube")
    cone = math.radians(15.0)
    centers, approaches = sample_surface_grasps(tm, 4000, seed=0, cone_angle=cone)
    # On the cube (centred in xy, 0 <= z <= 60 mm) the outward normal is the axis of the largest
    # centred coordinate.
    local = centers - [0.0, 0.0, 0.03]
    axis = np.argmax(np.abs(local), axis=1)
    normals = np.zeros_like(local)
    normals[np.arange(len(local)), axis] = np.sign(local[np.arange(len(local)), axis])
    cos_tilt = np.sum(approaches * -normals, axis=1)
    assert cos_tilt.min() >= math.cos(cone) - 1e-9
    # Uniform on the cap: cos(tilt) uniform on [cos α, 1], so u below is uniform on [0, 1]
    # (mean 1/2, σ of the mean 0.0046 at n = 4000; a uniform *angle* would give mean ≈ 1/3).
    u = (1.0 - cos_tilt) / (1.0 - math.cos(cone))
    assert u.mean() == pytest.approx(0.5, abs=0.025)
    assert np.mean(u < 0.25) == pytest.approx(0.25, abs=0.03)
    straight = sample_surface_grasps(tm, 50, seed=0, cone_angle=0.0)[1]
    assert np.all(np.abs(straight).max(axis=1) == pytest.approx(1.0))


def test_sampling_visible_from_keeps_facing_faces():
    tm = make_object("cube")
    eye = np.array([0.0, 0.0, 1.0])
    centers, approaches = sample_surface_grasps(tm, 100, seed=1, visible_from=eye)
    # Seen from straight above only the top face points at the eye; approaches go into the object.
    np.testing.assert_allclose(centers[:, 2], 0.06, atol=1e-9)
    assert np.all(np.sum((eye - centers) * approaches, axis=1) < 0)
    with pytest.raises(ValueError):
        sample_surface_grasps(tm, 0, seed=0)
    with pytest.raises(ValueError):
        sample_surface_grasps(tm, 5, seed=0, cone_angle=2.0)

"""Dataset synthesis: plans, records, determinism across devices and Ray workers, kill -9 resume."""

from __future__ import annotations

import itertools
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from vacgrasp_jax.data.config import config_from_dict, load_config
from vacgrasp_jax.data.dataset import DatasetError, open_dataset
from vacgrasp_jax.data.synthesis import plan_units, split_objects, synthesize, unit_seed

REPO = Path(__file__).resolve().parents[1]
TINY = {
    "seed": 3,
    "objects": {"names": ["box", "can", "cup"]},
    "grasps": {"count": 48, "unit_size": 8},
    "split": {"test_objects": ["cup"]},
}


def _toml(path: Path, data: dict) -> Path:
    lines = [f"seed = {data['seed']}"]
    for section, values in data.items():
        if isinstance(values, dict):
            lines.append(f"[{section}]")
            lines += [f"{k} = {json.dumps(v)}" for k, v in values.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


def _files(folder: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()
    }


def _env(**extra: str) -> dict[str, str]:
    env = dict(os.environ)
    env.setdefault("JAX_PLATFORMS", "cpu")
    env.update(extra)
    return env


@pytest.fixture(scope="session")
def tiny_config():
    return config_from_dict(TINY)


@pytest.fixture(scope="session")
def reference(tmp_path_factory, tiny_config) -> Path:
    """The tiny dataset, made uninterrupted in this process (one CPU device)."""
    out = tmp_path_factory.mktemp("reference") / "ds"
    totals = synthesize(tiny_config, out, quiet=True)
    assert totals["grasps"] == 48 and totals["units"] == 6
    return out


def test_plan_is_object_wise_and_seeds_are_independent(tiny_config):
    names = ["box", "can", "cup"]
    units = plan_units(names, tiny_config)
    assert sum(u.size for u in units) == 48 and len({u.unit_id for u in units}) == len(units)
    assert {u.split for u in units if u.object_id == 2} == {"test"}
    assert {u.split for u in units if u.object_id < 2} == {"train"}
    seeds = {u.seed for u in units}
    assert len(seeds) == len(units)
    # A unit's seed depends only on (experiment seed, object, chunk).
    assert units[3].seed == unit_seed(3, units[3].object_id, units[3].chunk)
    assert unit_seed(4, 0, 0) != unit_seed(3, 0, 0)
    # A seeded fractional split holds out whole objects, the same ones every time.
    cfg = config_from_dict({"seed": 1, "split": {"test_fraction": 0.3}})
    split = split_objects([f"o{i}" for i in range(10)], cfg)
    assert sum(v == "test" for v in split.values()) == 3
    assert split == split_objects([f"o{i}" for i in range(10)], cfg)


def test_plan_is_lazy_at_any_size():
    """10¹¹ grasps are 3.9·10⁸ units: planned at once, each unit made when asked for."""
    cfg = config_from_dict({"seed": 3, "grasps": {"count": 10**11}})
    names = [f"o{i}" for i in range(17)]
    start = time.perf_counter()
    plan = plan_units(names, cfg)
    last = plan[-1]
    assert len(plan) == len(plan.ids) == sum(-(-c // 256) for c in plan.counts) > 3 * 10**8
    assert plan.n_grasps == 10**11 and last.object_id == 16 and last.size == plan.counts[16] % 256
    assert plan.get(last.unit_id) == last and last.unit_id in plan.ids and last in plan
    assert plan.get(last.unit_id + 1) is None and last.unit_id + 1 not in plan.ids
    assert last.seed == unit_seed(3, 16, last.chunk)
    assert [u.unit_id for u in plan[:3]] == list(itertools.islice(plan.ids, 3)) == [0, 1, 2]
    assert plan.grasps_of([0, 1, last.unit_id, -1]) == 512 + last.size
    assert time.perf_counter() - start < 1.0


def _size_for_cli(tmp_path: Path, **overrides) -> Path:
    return _toml(tmp_path / "tiny.toml", {**TINY, "grasps": {**TINY["grasps"], **overrides}})


def test_absurd_run_is_refused_at_once(tmp_path, capsys, monkeypatch):
    """10¹¹ grasps (~711 TB): one error line naming the size and the free space, within seconds,
    before any mesh is loaded or anything is written."""
    from vacgrasp_jax.cli import main
    from vacgrasp_jax.data import synthesis

    def no_meshes(config):
        raise AssertionError("meshes were loaded")

    monkeypatch.setattr(synthesis, "load_objects", no_meshes)
    config = _size_for_cli(tmp_path, count=10**11, unit_size=256)
    out = tmp_path / "new" / "ds"
    start = time.perf_counter()
    code = main(["synthesize", "--config", str(config), "--out", str(out), "--quiet"])
    seconds = time.perf_counter() - start
    captured = capsys.readouterr()
    assert code == 2 and seconds < 5.0 and captured.out == ""
    [line] = captured.err.strip().splitlines()
    size = synthesis.plan_size(load_config(config), out)
    assert line.startswith("vacgrasp: error: ") and "Traceback" not in line
    assert synthesis.format_bytes(size.total_bytes) in line and "711 TB" in line
    assert f"{synthesis.format_bytes(size.free_bytes)[:-3]}" in line and " free" in line
    assert not (tmp_path / "new").exists()


def test_big_run_on_a_big_disk_is_announced_at_once(tmp_path, monkeypatch):
    """Were the disk big enough, 10¹¹ grasps would be announced in well under a second."""
    from vacgrasp_jax.data import synthesis

    class Stop(Exception):
        pass

    def stop(config):
        raise Stop

    monkeypatch.setattr(synthesis.shutil, "disk_usage", lambda path: shutil_usage(10**16))
    monkeypatch.setattr(synthesis, "load_objects", stop)
    said = []
    cfg = config_from_dict({**TINY, "grasps": {"count": 10**11, "unit_size": 256}})
    start = time.perf_counter()
    with pytest.raises(Stop):
        synthesize(cfg, tmp_path / "ds", quiet=True, progress=said.append)
    assert time.perf_counter() - start < 1.0
    assert said == [
        f"synthesising 100,000,000,000 grasps of 3 objects in 390,625,002 units into "
        f"{tmp_path / 'ds'}: 711 TB on disk (10 PB free on {tmp_path})"
    ]


def shutil_usage(free: int):
    import shutil

    return shutil._ntuple_diskusage(free, 0, free)


def test_cli_announces_size_and_time(reference, tmp_path, capsys):
    """The tiny run through the CLI (in-process: the reference's programs are compiled): the size
    line first, the projected time after the first units, and the reference's bytes."""
    from vacgrasp_jax.cli import main

    out = tmp_path / "ds"
    code = main(["synthesize", "--config", str(_toml(tmp_path / "tiny.toml", TINY)), "--out", str(out), "--quiet"])  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 0, err
    assert err[0] == (
        f"synthesising 48 grasps of 3 objects in 6 units into {out}: 358 kB on disk "
        f"({err[0].split('(')[1]}"
    )
    assert " free on " in err[0]
    # Measured on box's second unit; can's mesh size bucket (4,096 faces) is still to compile.
    assert err[1].startswith("projected time: ") and ": 32 grasps left at " in err[1]
    assert (
        "(measured on unit 2 of this run)" in err[1]
        and "for each of 1 more mesh size bucket" in err[1]
    )
    assert len(err) == 2
    assert _files(out) == _files(reference)


def test_records_are_consistent(reference):
    ds = open_dataset(reference)
    ds.verify()
    assert ds.counts()["records"] == 48
    centres = []
    assert ds.metadata["objects"] == ["box", "can", "cup"]
    for unit in ds.units:
        r = ds.load_unit(unit.unit)
        n = len(r["q"])
        assert n == 8 and np.all((r["q"] > 0) & (r["q"] <= 1))
        assert np.all(np.isfinite(r["patch"])) and r["patch"].shape == (n, 3, 24, 24)
        assert len(set(r["seed"].tolist())) == 1 and list(r["index"]) == list(range(n))
        # Contact points lie on the posed object, which rests on the table (z >= 0) ...
        assert np.all(r["center"][:, 2] >= -1e-5)
        # ... and in front of the unit's camera (CCS z > 0).
        cam = r["camera_pose"][0]
        local = (r["center"] - cam[:3, 3]) @ cam[:3, :3]
        assert np.all(local[:, 2] > 0.1)
        centres.append(r["patch"][:, 2, 11:13, 11:13].mean(axis=(1, 2)))
        assert np.allclose(np.linalg.norm(r["approach"], axis=1), 1, atol=1e-5)
    # The patch centre sees the contact surface: its z is near 0 (noise σ = 2 mm, averaged) for
    # most grasps (not all: near an edge or a rim the centre cells also hold the surface beyond).
    assert np.mean(np.abs(np.concatenate(centres)) < 0.002) >= 0.6
    units = {u.unit: u.split for u in ds.units}
    assert sorted(set(units.values())) == ["test", "train"]


@pytest.mark.slow
def test_same_bytes_with_two_devices(reference, tmp_path):
    """A run on two (forced) CPU devices writes exactly the bytes of the one-device run."""
    config = _toml(tmp_path / "tiny.toml", TINY)
    out = tmp_path / "two"
    code = (
        "import jax, sys; assert len(jax.devices()) == 2, jax.devices();"
        "from vacgrasp_jax.cli import main; sys.exit(main(sys.argv[1:]))"
    )
    # The suite's XLA flags kept (conftest's emitters): other emitters give other float bits.
    flags = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
    env = _env(XLA_FLAGS=flags.strip())
    run = subprocess.run(
        [sys.executable, "-c", code, "synthesize", "--config", str(config), "--out", str(out), "--quiet"],
        env=env, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr
    assert _files(out) == _files(reference)


@pytest.mark.slow  # ~1 min: two subprocess runs; keeps the default suite under 5 minutes
def test_kill_and_resume_gives_the_same_dataset(reference, tmp_path):
    """kill -9 in the middle of a run, then the same command again: the same bytes, manifest too."""
    config = _toml(tmp_path / "tiny.toml", TINY)
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "vacgrasp_jax", "synthesize", "--config", str(config), "--out", str(out), "--quiet"]  # fmt: skip
    proc = subprocess.Popen(cmd, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and proc.poll() is None:
        if len(list((out / "shards").glob("*.npz"))) >= 2:
            break
        time.sleep(0.05)
    assert proc.poll() is None, "the run ended before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    partial = open_dataset(out, allow_incomplete=True)
    assert not partial.complete and 0 < len(partial.units) < 6
    run = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr
    assert _files(out) == _files(reference)


def test_corrupted_shard_is_detected(reference, tmp_path):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(reference, copy)
    shard = sorted((copy / "shards").glob("*.npz"))[1]
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF
    shard.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match=shard.name):
        open_dataset(copy).verify()


@pytest.mark.slow
def test_ray_workers_make_the_same_dataset(reference, tmp_path, tiny_config):
    pytest.importorskip("ray", reason="Ray is an optional extra: pip install 'vacgrasp_jax[ray]'")
    outputs = {}
    for workers in (1, 2):
        out = tmp_path / f"ray{workers}"
        code = "import sys; from vacgrasp_jax.cli import main; sys.exit(main(sys.argv[1:]))"
        config = _toml(tmp_path / "tiny.toml", TINY)
        run = subprocess.run(
            [sys.executable, "-c", code, "synthesize", "--config", str(config), "--out", str(out),
             "--backend", "ray", "--workers", str(workers), "--quiet"],
            env=_env(), capture_output=True, text=True, timeout=900,
        )  # fmt: skip
        assert run.returncode == 0, run.stderr[-2000:]
        outputs[workers] = _files(out)
    assert outputs[1] == outputs[2] == _files(reference)


def _cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "vacgrasp_jax", *args], cwd=cwd, env=_env(),
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip


def test_cli_bad_config_and_output(tmp_path, capsys, monkeypatch):
    """One-line errors and exit 2 (in-process `main`; `test_cli` runs the installed command)."""
    from vacgrasp_jax.cli import main

    monkeypatch.chdir(tmp_path)

    def run(*argv: str) -> tuple[int, str]:
        code = main(list(argv))
        return code, capsys.readouterr().err

    bad = tmp_path / "bad.toml"
    bad.write_text("[grasps]\ncout = 5\n")
    code, err = run("synthesize", "--config", str(bad), "--out", str(tmp_path / "o"))
    assert code == 2 and "did you mean 'count'" in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    good = _toml(tmp_path / "good.toml", TINY)
    code, err = run("synthesize", "--config", str(good), "--set", "grasps.count=ten", "--out", str(tmp_path / "o"))  # fmt: skip
    assert code == 2 and "grasps.count" in err
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    code, err = run("synthesize", "--config", str(good), "--out", str(blocker / "ds"))
    last = err.strip().splitlines()[-1]
    assert code == 2 and last.startswith("vacgrasp: error:") and "Traceback" not in err


@pytest.mark.slow  # ~13 s (a synthesis program of its own); keeps the default suite under 5 minutes
def test_broken_mesh_is_skipped_and_recorded(tmp_path):
    folder = tmp_path / "meshes"
    folder.mkdir()
    import trimesh

    trimesh.creation.box((0.06, 0.05, 0.04)).export(folder / "brick.stl")
    (folder / "broken.obj").write_text("v nan 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    cfg = config_from_dict(
        {"objects": {"source": str(folder)}, "grasps": {"count": 8, "unit_size": 8}, "split": {"test_fraction": 0.0}}
    )  # fmt: skip
    with pytest.warns(UserWarning, match="broken.obj"):
        totals = synthesize(cfg, tmp_path / "ds", quiet=True)
    assert totals["grasps"] == 8
    ds = open_dataset(tmp_path / "ds")
    assert ds.metadata["objects"] == ["brick"]
    assert any("broken.obj" in source for source in ds.skipped)


def test_shipped_experiments_load():
    """Every shipped experiment file loads with the loader its command uses."""
    from vacgrasp_jax.data.design_study import load_design_config
    from vacgrasp_jax.grasping.benchmark import load_benchmark_config
    from vacgrasp_jax.grasping.clutter_data import load_clutter_config
    from vacgrasp_jax.learn.experiment import load_experiment

    for path in sorted((REPO / "experiments").glob("*.toml")):
        if path.name.startswith("benchmark"):
            assert load_benchmark_config(path).methods.names
        elif path.name.startswith("design"):
            assert load_design_config(path).steps >= 1
        elif path.name.startswith("clutter"):
            assert load_clutter_config(path).objects.train_from
        else:
            cfg = load_experiment(path) if path.name.startswith("train") else load_config(path)
            assert cfg.grasps.count >= 1
    paper = load_config(REPO / "experiments" / "paper.toml")
    assert paper.grasps.count >= 100_000


def test_ycb_bench_split_holds_out_every_nsvr_class(ycb_bench_dir):
    """The learned model's dataset holds out objects of every class (Table I) for the clutter
    benchmark, by our NSVR (eq. 14) of the meshes themselves."""
    from vacgrasp_jax.world.meshes import load_mesh, nsvr, nsvr_class

    cfg = load_config(REPO / "experiments" / "ycb_bench.toml")
    assert cfg.grasps.count >= 200_000
    classes = {}
    for name in cfg.split.test_objects:
        classes.setdefault(
            nsvr_class(nsvr(load_mesh(ycb_bench_dir / f"{name}.obj", budget=False))), []
        ).append(name)
    assert set(classes) == {"Basic", "Typical", "Complex"}, classes
    assert len(list(ycb_bench_dir.glob("*.obj"))) - len(cfg.split.test_objects) >= 25


def test_table_can_be_left_out_of_the_scene():
    from vacgrasp_jax.data.synthesis import Synthesizer, load_objects

    for table, faces in ((True, 2), (False, 0)):
        cfg = config_from_dict({"objects": {"names": ["box"]}, "scene": {"table": table}})
        meshes, _ = load_objects(cfg)
        assert int(Synthesizer(cfg, meshes).table.valid.sum()) == faces

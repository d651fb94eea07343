"""Do two revisions give the same results? q on the fixture meshes bit for bit, a quick dataset's
bytes, and the quick clutter benchmark's attempts: the check a change that should change no
result (a refactoring) is held to.

    python benchmarks/same_results.py [--baseline REV] [--meshes DIR] [--skip-benchmark]

Each side runs in processes of its own with `PYTHONPATH` at its tree: the working tree, and
`REV` (default: HEAD) extracted by `git archive`. The same inputs for both:
  q          `grasp_quality` (default settings) on 128 random grasps per mesh of DIR (the YCB
             fixture meshes; area-weighted, approach within 20° of the inward normal, seed = the
             mesh's index), loaded with `load_mesh`; every field of `GraspResult` compared bit
             for bit, and the gradient of Σq in the contact points and approaches (8 grasps of
             the first three meshes);
  dataset    `python -m vacgrasp_jax synthesize --config experiments/quick.toml` (each side's
             own file): every file's SHA-256;
  benchmark  `python -m vacgrasp_jax benchmark --config experiments/benchmark_quick.toml`: the
             attempts of every round (rounds/**.json and attempts.jsonl, their timings left
             out) and the tables (table.md, table.csv); its stage medians summed are printed
             beside (timings.csv), as a change that keeps results can still slow a stage.
Prints one line per check and exits 1 where one differs.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_MESHES = ROOT.parent / "shared" / "meshes" / "ycb-fixture"
sys.path.insert(0, str(ROOT / "benchmarks"))


def q_worker(meshes: Path, out: Path) -> None:
    import jax
    import jax.numpy as jnp

    import vacgrasp_jax
    from vacgrasp_jax import grasp_quality, load_mesh, to_trimesh
    from vacgrasp_jax.world.sampling import sample_surface_grasps

    print(f"  q from {Path(vacgrasp_jax.__file__).parent}", flush=True)
    arrays = {}
    files = sorted(meshes.glob("*.obj"))
    for i, path in enumerate(files):
        mesh = load_mesh(path)
        c, d = sample_surface_grasps(to_trimesh(mesh), 128, seed=i, cone_angle=np.radians(20.0))
        result = grasp_quality(mesh, c, d)
        for key, leaf in jax.tree_util.tree_leaves_with_path(result):
            arrays[f"{path.stem}{jax.tree_util.keystr(key)}"] = np.asarray(leaf)
        if i < 3:
            grad = jax.jit(
                jax.grad(lambda c, d, m=mesh: grasp_quality(m, c, d).q.sum(), argnums=(0, 1))
            )(jnp.asarray(c[:8]), jnp.asarray(d[:8]))
            arrays[f"{path.stem}/dq_dc"], arrays[f"{path.stem}/dq_dd"] = map(np.asarray, grad)
    np.savez(out, **arrays)


def _run(tree: Path, args: list[str], cwd: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(tree), "VACGRASP_CACHE": "off"}
    subprocess.run([sys.executable, *args], cwd=cwd, env=env, check=True)


def _digests(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def _without_timings(value):
    if isinstance(value, dict):
        return {
            k: _without_timings(v)
            for k, v in value.items()
            if not (k in ("seconds", "stage_s", "time", "wall_s") or k.endswith("_s"))
        }
    if isinstance(value, list):
        return [_without_timings(v) for v in value]
    return value


def _attempts(folder: Path) -> dict[str, object]:
    """A benchmark folder's rounds (their timings left out), attempts and tables."""
    rounds = {
        str(p.relative_to(folder)): _without_timings(json.loads(p.read_text()))
        for p in sorted((folder / "rounds").rglob("*.json"))
    }
    lines = (folder / "attempts.jsonl").read_text().splitlines()
    attempts = [_without_timings(json.loads(line)) for line in lines]
    tables = {name: (folder / name).read_text() for name in ("table.md", "table.csv")}
    return {"rounds": rounds, "attempts": attempts, "tables": tables}


def _stage_seconds(folder: Path) -> float:
    """The benchmark's stage medians summed (timings.csv): not compared, printed, so that a change
    that keeps the results but slows a stage (a compile per pose, say) shows."""
    rows = (folder / "timings.csv").read_text().splitlines()[1:]
    return sum(float(row.split(",")[2]) for row in rows)


def _compare_benchmarks(old: dict, new: dict) -> str:
    rounds = sorted(k for k in old["rounds"].keys() | new["rounds"].keys()
                    if old["rounds"].get(k) != new["rounds"].get(k))  # fmt: skip
    verdict = "identical" if not rounds else f"DIFFER: {rounds}"
    attempts = "identical" if old["attempts"] == new["attempts"] else "DIFFER"
    tables = "identical" if old["tables"] == new["tables"] else "DIFFER"
    return (
        f"benchmark: {len(new['rounds'])} rounds {verdict}; {len(new['attempts'])} attempts "
        f"{attempts}; tables {tables}"
    )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", default="HEAD", help="git revision to compare with")
    parser.add_argument("--meshes", type=Path, default=DEFAULT_MESHES)
    parser.add_argument("--skip-benchmark", action="store_true", help="leave the benchmark out")
    parser.add_argument("--q-worker", nargs=2, metavar=("MESHES", "OUT"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.q_worker:
        q_worker(Path(args.q_worker[0]), Path(args.q_worker[1]))
        return 0
    if not args.meshes.is_dir():
        print(f"same_results: no meshes at {args.meshes}", file=sys.stderr)
        return 2
    from bench_quality import extract_revision

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        commit = extract_revision(args.baseline, tmp)
        trees = {"old": tmp / "tree", "new": ROOT}
        print(f"old: {args.baseline} = {commit[:12]}; new: the working tree")
        same = True
        found = {}
        for side, tree in trees.items():
            out = tmp / f"{side}-q.npz"
            _run(tree, [__file__, "--q-worker", str(args.meshes), str(out)], tree)
            found[side] = np.load(out)
        old, new = found["old"], found["new"]
        differ = sorted(
            k for k in set(old.files) | set(new.files)
            if k not in old.files or k not in new.files
            or not np.array_equal(old[k], new[k], equal_nan=True)
        )  # fmt: skip
        print(f"q: {len(new.files)} arrays, {'identical' if not differ else f'DIFFER: {differ}'}")
        same &= not differ

        digests = {}
        for side, tree in trees.items():
            out = tmp / f"{side}-dataset"
            config = tree / "experiments" / "quick.toml"
            cli = ["-m", "vacgrasp_jax", "synthesize", "--config", str(config), "--out", str(out)]
            _run(tree, [*cli, "--quiet"], tmp)
            digests[side] = _digests(out)
        differ = sorted(k for k in digests["old"].keys() | digests["new"].keys()
                        if digests["old"].get(k) != digests["new"].get(k))  # fmt: skip
        verdict = "identical" if not differ else f"DIFFER: {differ}"
        print(f"dataset: {len(digests['new'])} files, {verdict}")
        same &= not differ

        if not args.skip_benchmark:
            attempts, seconds = {}, {}
            for side, tree in trees.items():
                out = tmp / f"{side}-benchmark"
                config = tree / "experiments" / "benchmark_quick.toml"
                cli = ["-m", "vacgrasp_jax", "benchmark", "--config", str(config)]
                _run(tree, [*cli, "--out", str(out), "--quiet"], tmp)
                attempts[side], seconds[side] = _attempts(out), _stage_seconds(out)
            print(_compare_benchmarks(attempts["old"], attempts["new"]))
            print(f"  stage medians summed: old {seconds['old']:.2f} s, new {seconds['new']:.2f} s")
            same &= attempts["old"] == attempts["new"]
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())

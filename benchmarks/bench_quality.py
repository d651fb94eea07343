"""Grasps per second of today's kernel, the working tree's, and Embree casting the same rays.

    python benchmarks/bench_quality.py [--meshes DIR] [--objects N] [--grasps B] [--repeats K]
                                       [--baseline REV] [--reference-grasps R] [--no-embree]
                                       [--cpu-devices D]
    python benchmarks/bench_quality.py --stages [MESH] [--grasps B] [--repeats K]

    e.g. python benchmarks/bench_quality.py --objects 2 --grasps 256 --reference-grasps 0
         python benchmarks/bench_quality.py --stages --grasps 256

The Embree column needs the `bench` extra: `pip install -e '.[bench]'` (embreex). Without it the
comparison stops with exit status 2 and says so; `--no-embree` leaves that column out on purpose.

Comparison (the default mode), per mesh of the YCB bench set (first N by name):
  old     `vacgrasp_jax` at git revision REV (default 74d5f7b), extracted with `git archive` into a
          temporary folder;
  new     the working tree's `vacgrasp_jax` (the package in the tree this script is in);
  embree  the kernel's profile rays alone, through trimesh's Embree intersector: the ray-casting
          limit the kernel is compared to.
Old and new each run in a worker process of their own (this script with `--worker ROOT`,
`PYTHONPATH=ROOT`), so both are treated alike. Both get the same grasps (area-weighted surface
points, approach within 15° of the inward normal, sampled here once with seed = mesh index and
passed through an .npz) and make the same call, `grasp_quality(mesh, centers, approaches)` with
default settings, each loading the mesh file with its own `load_mesh`. A first call compiles
(untimed); then K rounds, each timing one old call, one new call (who goes first alternates) and
one Embree call, so machine noise hits all three alike. Rates are grasps / median time.

Embree rays: for each grasp, one ray along the approach from every profile sample of the pad,
n_spokes × n_profile of them (45 × 26 = 1,170 with the default `Gripper`): origin
c − H d + r (cos θ x + sin θ y), with θ in `pad_layout(Gripper()).spoke_angles`, r in
`profile_radii`, (x, y, d) the rows of `geometry.frame_from_approach(d, 0)` (the roll
`grasp_quality` uses by default) and H = `Gripper().band_height`. All grasps' rays go in one
`RayMeshIntersector.intersects_first` call per mesh (first hit only); the BVH is built and the call
made once before timing, and the rays are built outside the timed region. Embree reports the first
face at any distance, the kernel only faces turned towards the ray within |z| <= H: the same rays.
With `--cpu-devices D` both workers see the CPU as D JAX devices (`vacgrasp_jax.devices`); the new
`grasp_quality` splits each batch across them, the old one runs on the first alone.
`intersects_first` wraps Embree's query in NumPy copies and normalisation that cost about as much
again: the summary adds the query alone (`scene.run`) and the cores each column kept busy
(process CPU time / wall time).

Columns: faces (valid faces), old / new / embree g/s, new/old, new/embree; ovf1 new: grasps whose
first pass overflowed the candidate lists (read as `grasp_quality(..., settings=Settings(
fallback_factor=1))`, "n/a" where that cannot be set) and are redone at the fallback limits;
ovf new: `result.overflow`, after that fallback; q old, q new: mean q; max|dq|: largest |q_new −
q_old| over the grasps; clarabel g/s (unless --reference-grasps 0): `grasp_quality_reference` of
the new tree on the first R grasps, timed once after a compiling call.

--stages: the working tree's kernel (in this process) on one mesh (default: the first), B grasps, its stages each
jitted on its own and run as `batch_quality` runs them (chunks of `Settings.batch_size` grasps, one
chunk after another under `lax.map`): culling + profile casting (`projection.surface_profiles`),
the spoke walk (`projection.walk_spokes`), grasp matrix (`wrench.grasp_matrix`) and the QP
(`qp.solve_weights`), each stage fed the previous one's output (the pads from `project_pads`
without fallback). What is left of `project_pads` and of the first-pass `grasp_quality` is printed
as residuals (XLA fuses across stages in the whole program, so a residual can be negative). With
embreex, the profile heights are also checked against Embree's first hits of the same rays.

Timings on a shared machine are indicative only; compare figures from the same run.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
import traceback
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ROOT.parent / "shared" / "meshes" / "ycb-bench"
BASELINE = "74d5f7b"
CONE_DEGREES = 15.0
# YCB object folders, in order of preference (as `meshes.load_folder` reads them).
YCB_FILES = ("google_16k/nontextured.stl", "google_16k/textured.obj", "tsdf/nontextured.stl")
INSTALL_HINT = "pip install -e '.[bench]'   (or: pip install 'embreex>=2.17')"


# --------------------------------------------------------------------------------------------
# The worker: one per kernel, importing `vacgrasp_jax` from the tree it is given.


class _Kernel:
    """The commands a worker serves, on the `vacgrasp_jax` it imported (any revision)."""

    def __init__(self, package):
        self.vg = package

    def load(self, mesh: str, grasps: str) -> dict:
        import jax

        self.mesh = self.vg.load_mesh(mesh)
        with np.load(grasps) as data:
            self.centers, self.approaches = data["centers"], data["approaches"]
        start = time.perf_counter()
        self.result = self.vg.grasp_quality(self.mesh, self.centers, self.approaches)
        jax.block_until_ready(self.result.q)
        return {"first_call_s": time.perf_counter() - start}

    def time(self) -> dict:
        import jax

        start, cpu = time.perf_counter(), time.process_time()
        jax.block_until_ready(self.vg.grasp_quality(self.mesh, self.centers, self.approaches).q)
        return {"seconds": time.perf_counter() - start, "cpu": time.process_time() - cpu}

    def finish(self, out: str, reference: int = 0) -> dict:
        q = np.asarray(self.result.q, np.float64)
        np.savez(out, q=q)
        reply = {
            "mean_q": float(np.mean(q)),
            "overflow": _mean_overflow(self.result),
            "first_pass_overflow": self._first_pass_overflow(),
            "reference_rate": None,
        }
        if reference:
            c, a = self.centers[:reference], self.approaches[:reference]
            self.vg.grasp_quality_reference(self.mesh, c, a)  # compiles its projection
            start = time.perf_counter()
            self.vg.grasp_quality_reference(self.mesh, c, a)
            reply["reference_rate"] = len(c) / (time.perf_counter() - start)
        return reply

    def _first_pass_overflow(self) -> float | None:
        """Share of grasps that overflow before the fallback: the kernel run with no fallback."""
        try:
            settings = self.vg.Settings(fallback_factor=1)
        except (AttributeError, TypeError, ValueError):
            return None
        result = self.vg.grasp_quality(self.mesh, self.centers, self.approaches, settings=settings)
        return _mean_overflow(result)


def _mean_overflow(result) -> float | None:
    overflow = getattr(result, "overflow", None)
    return None if overflow is None else float(np.mean(np.asarray(overflow)))


def serve(root: str) -> None:
    """Answer JSON-line commands on stdin, one JSON line each on stdout, until "quit" or EOF."""
    replies = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)  # whatever else prints goes to stderr, not into the replies
    sys.stdout = sys.stderr
    sys.path.insert(0, root)
    import jax

    import vacgrasp_jax

    where = Path(vacgrasp_jax.__file__).resolve()
    if not where.is_relative_to(Path(root).resolve()):
        replies.write(
            json.dumps({"error": f"imported vacgrasp_jax from {where}, not {root}"}) + "\n"
        )
        return
    replies.write(
        json.dumps(
            {
                "file": str(where),
                "jax": jax.__version__,
                "device": jax.devices()[0].platform,
                "devices": len(jax.local_devices()),
            }
        )
        + "\n"
    )
    kernel = _Kernel(vacgrasp_jax)
    for line in sys.stdin:
        command = json.loads(line)
        name = command.pop("cmd")
        if name == "quit":
            break
        try:
            reply = getattr(kernel, name)(**command)
        except Exception as error:  # reported to the parent, which stops
            traceback.print_exc()
            reply = {"error": f"{type(error).__name__}: {error}"}
        replies.write(json.dumps(reply) + "\n")


class WorkerError(RuntimeError):
    pass


class Worker:
    """A worker process running the `vacgrasp_jax` under `root`."""

    def __init__(self, label: str, root: Path, cpu_devices: int = 1):
        self.label = label
        paths = [str(root)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(paths))
        if cpu_devices > 1:  # the CPU as that many JAX devices (`vacgrasp_jax.devices`)
            flags = env.get("XLA_FLAGS", "")
            env["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={cpu_devices}"
        self.proc = subprocess.Popen(
            [sys.executable, str(Path(__file__).resolve()), "--worker", str(root)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            env=env,
        )
        self.hello: dict | None = None

    def ready(self) -> dict:
        if self.hello is None:
            self.hello = self._read()
        return self.hello

    def ask(self, cmd: str, **args) -> dict:
        self.proc.stdin.write(json.dumps({"cmd": cmd, **args}) + "\n")
        self.proc.stdin.flush()
        return self._read()

    def _read(self) -> dict:
        line = self.proc.stdout.readline()
        if not line:
            raise WorkerError(f"{self.label} worker exited (status {self.proc.wait()})")
        reply = json.loads(line)
        if "error" in reply:
            raise WorkerError(f"{self.label} worker: {reply['error']}")
        return reply

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self.proc.stdin.write(json.dumps({"cmd": "quit"}) + "\n")
                self.proc.stdin.close()
                self.proc.wait(timeout=30)
            except (OSError, subprocess.TimeoutExpired):
                self.proc.kill()
                self.proc.wait()


# --------------------------------------------------------------------------------------------
# Meshes, grasps, revisions.


def mesh_files(folder: Path) -> dict[str, Path]:
    """name -> file, for the flat (`<name>.<ext>`) and YCB (`<name>/google_16k/...`) layouts."""
    import trimesh

    suffixes = {f".{fmt}" for fmt in trimesh.exchange.load.mesh_formats()}
    files = {}
    for entry in sorted(folder.iterdir()):
        if entry.is_file() and entry.suffix.lower() in suffixes:
            files[entry.stem] = entry
        elif entry.is_dir():
            found = [entry / f for f in YCB_FILES if (entry / f).is_file()]
            if found:
                files[entry.name] = found[0]
    return dict(sorted(files.items()))


def sample_grasps(tm, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    from vacgrasp_jax.world.sampling import sample_surface_grasps

    return sample_surface_grasps(tm, n, seed=seed, cone_angle=np.radians(CONE_DEGREES))


def _git(*args: str) -> str:
    return subprocess.run(
        ["git", "-C", str(ROOT), *args], check=True, capture_output=True, text=True
    ).stdout.strip()


def extract_revision(rev: str, into: Path) -> str:
    """The tree of `rev` under `into` (by `git archive`); returns the full commit hash."""
    try:
        commit = _git("rev-parse", "--verify", "--quiet", f"{rev}^{{commit}}")
    except subprocess.CalledProcessError:
        raise SystemExit(
            f"bench_quality: --baseline {rev!r} is not a git revision of {ROOT}"
        ) from None
    archive = into / "tree.tar"
    _git("archive", "--format=tar", f"--output={archive}", commit)
    with tarfile.open(archive) as tar:
        tar.extractall(into / "tree", filter="data")
    archive.unlink()
    return commit


# --------------------------------------------------------------------------------------------
# Embree: the same profile rays, cast alone.


def require_embree() -> str:
    """embreex's version; exits with status 2 and the install line where it is missing."""
    if importlib.util.find_spec("embreex") is None:
        print(
            "bench_quality: embreex is not installed, so the Embree column cannot be measured.\n"
            f"  install it with: {INSTALL_HINT}\n  or run with --no-embree to leave that column out.",
            file=sys.stderr,
        )
        raise SystemExit(2)
    from importlib.metadata import version

    return version("embreex")


def profile_rays(centers: np.ndarray, approaches: np.ndarray):
    """Origins and unit directions (B, n_spokes, n_profile, 3) of the rays the kernel casts for
    grasps at `centers` (B, 3) with `approaches` (B, 3), roll 0 (see the module doc)."""
    import jax
    import jax.numpy as jnp

    from vacgrasp_jax import Gripper
    from vacgrasp_jax.geometry import frame_from_approach
    from vacgrasp_jax.sim.pad import pad_layout

    gripper = Gripper()
    layout = pad_layout(gripper)
    rolls = jnp.zeros(len(approaches))
    frames = jax.vmap(frame_from_approach)(jnp.asarray(approaches, float), rolls)
    frames = np.asarray(frames, np.float64)
    x, y, d = (frames[:, None, None, i] for i in range(3))  # (B, 1, 1, 3) each
    theta = np.asarray(layout.spoke_angles)[None, :, None, None]
    r = np.asarray(layout.profile_radii)[None, None, :, None]
    origins = (
        centers[:, None, None]
        - gripper.band_height * d
        + r * (np.cos(theta) * x + np.sin(theta) * y)
    )
    return origins, np.broadcast_to(d, origins.shape)


class EmbreeRays:
    """All grasps' profile rays on one mesh, cast through trimesh's Embree intersector."""

    def __init__(self, tm, centers: np.ndarray, approaches: np.ndarray):
        from trimesh.ray.ray_pyembree import RayMeshIntersector

        self.tm = tm
        self.intersector = RayMeshIntersector(tm)
        origins, directions = profile_rays(centers, approaches)
        self.shape = origins.shape[:-1]
        self.origins = np.ascontiguousarray(origins.reshape(-1, 3))
        self.directions = np.ascontiguousarray(directions.reshape(-1, 3))
        self.intersector.intersects_first(self.origins, self.directions)  # builds the BVH

    def time(self) -> dict:
        """Seconds and process CPU seconds of the `intersects_first` call."""
        start, cpu = time.perf_counter(), time.process_time()
        self.intersector.intersects_first(self.origins, self.directions)
        return {"seconds": time.perf_counter() - start, "cpu": time.process_time() - cpu}

    def time_raw(self) -> float | None:
        """Seconds of the Embree query alone, without trimesh's wrapping around it (copies,
        normalising the directions, the result arrays); None where that is not reachable."""
        run = getattr(getattr(self.intersector, "_scene", None), "run", None)
        if run is None:
            return None
        start = time.perf_counter()
        run(self.origins, self.directions)
        return time.perf_counter() - start

    def heights(self, band_height: float):
        """GCS heights (B, n_spokes, n_profile) of the first hits (inf where none), and whether
        that hit is a face turned away from the ray."""
        tri, ray, where = self.intersector.intersects_id(
            self.origins, self.directions, multiple_hits=False, return_locations=True
        )
        along = np.sum((where - self.origins[ray]) * self.directions[ray], axis=1)
        heights = np.full(len(self.origins), np.inf)
        heights[ray] = along - band_height
        back = np.zeros(len(self.origins), bool)
        back[ray] = np.sum(self.tm.face_normals[tri] * self.directions[ray], axis=1) > 0
        return heights.reshape(self.shape), back.reshape(self.shape)


# --------------------------------------------------------------------------------------------
# Comparison mode.


def _fmt(x, spec: str, width: int) -> str:
    return f"{'n/a':>{width}s}" if x is None or not np.isfinite(x) else f"{x:{width}{spec}}"


COLUMNS = (  # header, width
    ("mesh", 22),
    ("faces", 6),
    ("old g/s", 8),
    ("new g/s", 8),
    ("embree g/s", 10),
    ("new/old", 7),
    ("new/emb", 7),
    ("ovf1 new", 8),
    ("ovf new", 7),
    ("q old", 6),
    ("q new", 6),
    ("max|dq|", 8),
)


def _ratio(a, b):
    return None if a is None or b is None or not b else a / b


def compare(args) -> None:
    from vacgrasp_jax import load_mesh, to_trimesh

    embree_version = None if args.no_embree else require_embree()
    if not args.meshes.is_dir():
        raise SystemExit(f"bench_quality: no meshes at {args.meshes}")
    files = mesh_files(args.meshes)
    names = list(files)[: args.objects or None]
    if not names:
        raise SystemExit(f"bench_quality: no mesh files in {args.meshes}")
    with tempfile.TemporaryDirectory(prefix="bench_quality_") as tmp:
        tmp = Path(tmp)
        commit = extract_revision(args.baseline, tmp)
        k = args.cpu_devices
        workers = {"old": Worker("old", tmp / "tree", k), "new": Worker("new", ROOT, k)}
        try:
            hello = {label: w.ready() for label, w in workers.items()}
            _print_header(args, names, commit, hello, embree_version)
            rows = []
            for i, name in enumerate(names):
                mesh = load_mesh(files[name])
                tm = to_trimesh(mesh)
                centers, approaches = sample_grasps(tm, args.grasps, seed=i)
                grasps = tmp / f"grasps-{i}.npz"
                np.savez(grasps, centers=centers, approaches=approaches)
                rows.append(
                    _measure(args, i, name, files[name], tm, grasps, centers, approaches, workers)
                )
                _print_row(args, name, rows[-1])
        except WorkerError as error:
            raise SystemExit(f"bench_quality: {error}") from None
        finally:
            for worker in workers.values():
                worker.close()
    _print_summary(args, rows)


def _measure(args, i, name, file, tm, grasps, centers, approaches, workers) -> dict:
    """One mesh: load and compile in both workers, then K rounds of old, new, Embree."""
    for worker in workers.values():
        worker.ask("load", mesh=str(file), grasps=str(grasps))
    embree = None if args.no_embree else EmbreeRays(tm, centers, approaches)
    times = {"old": [], "new": [], "embree": []}
    raw = []
    for round_ in range(args.repeats):
        order = ("old", "new") if (i + round_) % 2 == 0 else ("new", "old")
        for label in order:
            times[label].append(workers[label].ask("time"))
        if embree is not None:
            times["embree"].append(embree.time())
            raw.append(embree.time_raw())
    row = {"faces": len(tm.faces)}
    for label, worker in workers.items():
        out = grasps.with_name(f"q-{label}-{i}.npz")
        reference = args.reference_grasps if label == "new" else 0
        row[label] = worker.ask("finish", out=str(out), reference=reference)
        with np.load(out) as data:
            row[label]["q"] = data["q"]
    for label, runs in times.items():
        seconds = [run["seconds"] for run in runs]
        row[f"{label}_rate"] = args.grasps / statistics.median(seconds) if runs else None
        # Cores kept busy: process CPU time over wall time (Embree's query runs on one thread).
        row[f"{label}_cores"] = (
            statistics.median(r["cpu"] / r["seconds"] for r in runs) if runs else None
        )
    raw = [t for t in raw if t is not None]
    row["raw_rate"] = args.grasps / statistics.median(raw) if raw else None
    row["max_dq"] = float(np.max(np.abs(row["new"]["q"] - row["old"]["q"])))
    return row


def _print_header(args, names, commit, hello, embree_version) -> None:
    dirty = _git("status", "--porcelain", "--", "vacgrasp_jax")
    head = _git("rev-parse", "--short", "HEAD")
    new, old = hello["new"], hello["old"]
    print(
        f"jax {new['jax']} on {new['device']} ({new.get('devices', 1)} device(s) in each worker), "
        f"{len(names)} meshes, {args.grasps} grasps each (approach within {CONE_DEGREES:g}° of "
        f"the inward normal), median of {args.repeats} runs"
    )
    print(f"old: {args.baseline} = {commit[:12]}, vacgrasp_jax from {Path(old['file']).parent}")
    print(
        f"new: working tree (HEAD {head}{', vacgrasp_jax modified' if dirty else ''}), "
        f"vacgrasp_jax from {Path(new['file']).parent}"
    )
    if embree_version:
        from vacgrasp_jax import Gripper
        from vacgrasp_jax.sim.pad import pad_layout

        layout = pad_layout(Gripper())
        n_spokes, n_profile = layout.n_spokes, len(layout.profile_radii)
        print(
            f"embree: embreex {embree_version} through trimesh RayMeshIntersector.intersects_first, "
            f"{n_spokes} spokes × {n_profile} profile radii = {n_spokes * n_profile} rays per grasp, "
            f"{args.grasps * n_spokes * n_profile:,} rays per call"
        )
    else:
        print("embree: left out (--no-embree)")
    header = " ".join(f"{h:<{w}s}" if h == "mesh" else f"{h:>{w}s}" for h, w in COLUMNS)
    if args.reference_grasps:
        header += f" {'clarabel g/s':>12s} {'new/clar':>8s}"
    print(header, flush=True)


def _print_row(args, name: str, row: dict) -> None:
    old, new = row["old"], row["new"]
    cells = [
        f"{name:<22s}",
        f"{row['faces']:6d}",
        _fmt(row["old_rate"], ".1f", 8),
        _fmt(row["new_rate"], ".1f", 8),
        _fmt(row["embree_rate"], ".1f", 10),
        _fmt(_ratio(row["new_rate"], row["old_rate"]), ".2f", 7),
        _fmt(_ratio(row["new_rate"], row["embree_rate"]), ".3f", 7),
        _fmt(new["first_pass_overflow"], ".1%", 8),
        _fmt(new["overflow"], ".1%", 7),
        _fmt(old["mean_q"], ".3f", 6),
        _fmt(new["mean_q"], ".3f", 6),
        _fmt(row["max_dq"], ".1e", 8),
    ]
    if args.reference_grasps:
        ref = new["reference_rate"]
        cells += [_fmt(ref, ".2f", 12), _fmt(_ratio(row["new_rate"], ref), ".1f", 8)]
    print(" ".join(cells), flush=True)


def _print_summary(args, rows: list[dict]) -> None:
    def median(values):
        values = [v for v in values if v is not None]
        return statistics.median(values) if values else None

    old, new, emb = (median(r[f"{k}_rate"] for r in rows) for k in ("old", "new", "embree"))
    cells = [
        f"{'median':<22s}",
        f"{'':6s}",
        _fmt(old, ".1f", 8),
        _fmt(new, ".1f", 8),
        _fmt(emb, ".1f", 10),
        _fmt(_ratio(new, old), ".2f", 7),
        _fmt(_ratio(new, emb), ".3f", 7),
    ]
    if args.reference_grasps:
        cells += [f"{'':39s}", _fmt(median(r["new"]["reference_rate"] for r in rows), ".2f", 12)]
    print(" ".join(cells))
    print(
        f"medians: old {_fmt(old, '.1f', 0)}, new {_fmt(new, '.1f', 0)}, "
        f"embree {_fmt(emb, '.1f', 0)} grasps/s; ratios of medians: new/old "
        f"{_fmt(_ratio(new, old), '.2f', 0)}, new/embree {_fmt(_ratio(new, emb), '.3f', 0)} "
        f"(medians of the per-mesh ratios: "
        f"{_fmt(median(_ratio(r['new_rate'], r['old_rate']) for r in rows), '.2f', 0)}, "
        f"{_fmt(median(_ratio(r['new_rate'], r['embree_rate']) for r in rows), '.3f', 0)})"
    )
    raw = median(r["raw_rate"] for r in rows)
    cores = {k: median(r[f"{k}_cores"] for r in rows) for k in ("old", "new", "embree")}
    print(
        f"embree's query alone (scene.run, without trimesh's wrapping): {_fmt(raw, '.1f', 0)} "
        f"grasps/s median, new/that {_fmt(_ratio(new, raw), '.3f', 0)}; cores busy (CPU time / "
        f"wall time, median): old {_fmt(cores['old'], '.2f', 0)}, new "
        f"{_fmt(cores['new'], '.2f', 0)}, embree {_fmt(cores['embree'], '.2f', 0)}"
    )
    first = median(r["new"]["first_pass_overflow"] for r in rows)
    print(
        f"overflow, median over meshes: new first pass {_fmt(first, '.1%', 0)}, after fallback "
        f"old {_fmt(median(r['old']['overflow'] for r in rows), '.1%', 0)}, "
        f"new {_fmt(median(r['new']['overflow'] for r in rows), '.1%', 0)}; "
        f"max|dq| over all meshes {max(r['max_dq'] for r in rows):.1e}"
    )


# --------------------------------------------------------------------------------------------
# Stages mode: where the working tree's kernel spends its time, on one mesh.


def _chunked(fn, size: int, split: bool = True, merge: bool = True):
    """jit of `fn(mesh, *batch)` over chunks of `size` grasps, one after another (`lax.map`), as
    `quality.batch_quality` runs its kernel; every leaf of `batch` has a leading axis of grasps
    (without `split`: of chunks), and so has the result (without `merge`: of chunks, for
    results with lists shared by a chunk)."""
    import jax

    def run(mesh, *batch):
        chunks = batch
        if split:
            chunks = jax.tree.map(lambda x: x.reshape(-1, size, *x.shape[1:]), batch)
        out = jax.lax.map(lambda xs: fn(mesh, *xs), chunks)
        if not merge:
            return out
        return jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:]), out)

    return jax.jit(run)


class _Rounds:
    """Calls run once to compile (timed apart), then timed in rounds, every call once per round,
    so that machine noise spreads over all of them alike."""

    def __init__(self):
        self.calls: dict[str, tuple] = {}
        self.compile_s: dict[str, float] = {}

    def first(self, label: str, fn, *args):
        import jax

        start = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        self.compile_s[label] = time.perf_counter() - start
        self.calls[label] = (fn, args)
        return out

    def run(self, repeats: int) -> dict[str, float]:
        """Median seconds of each call over `repeats` rounds."""
        import jax

        times = {label: [] for label in self.calls}
        for _ in range(repeats):
            for label, (fn, args) in self.calls.items():
                start = time.perf_counter()
                jax.block_until_ready(fn(*args))
                times[label].append(time.perf_counter() - start)
        return {label: statistics.median(t) for label, t in times.items()}


def stages(args) -> None:
    import jax
    import jax.numpy as jnp

    from vacgrasp_jax import Gripper, Settings, grasp_quality, load_mesh, to_trimesh
    from vacgrasp_jax.geometry import frame_from_approach
    from vacgrasp_jax.sim import projection
    from vacgrasp_jax.sim.budget import measured
    from vacgrasp_jax.sim.projection import project_pads, surface_profiles, walk_spokes
    from vacgrasp_jax.sim.qp import solve_weights
    from vacgrasp_jax.sim.wrench import grasp_matrix

    files = mesh_files(args.meshes) if args.meshes.is_dir() else {}
    name = args.stages or next(iter(files), None)
    if name not in files:
        raise SystemExit(f"bench_quality: no mesh {name!r} in {args.meshes}")
    gripper, settings = Gripper(), Settings()
    chunk = settings.batch_size
    n = max(chunk, args.grasps // chunk * chunk)  # whole chunks, as `_chunked` needs
    mesh = measured(load_mesh(files[name]))  # the budget grasp_quality would measure
    tm = to_trimesh(mesh)
    centers_np, approaches_np = sample_grasps(tm, n, seed=0)
    centers, approaches = jnp.asarray(centers_np, float), jnp.asarray(approaches_np, float)
    grasps = (centers, approaches, jnp.zeros(n, centers.dtype))  # roll 0, as grasp_quality's

    def profiles(mesh, c, a, r):
        frames = jax.vmap(frame_from_approach)(a, r)
        profile = surface_profiles(mesh, c, frames, gripper, settings)
        if isinstance(profile, tuple) or not hasattr(profile, "faces"):
            return profile
        # The mesh's triangles ride along unbatched: dropped here, given back in `walk`.
        return profile.replace(faces=profile.faces.replace(triangles=None))

    def walk(mesh, profile):
        if isinstance(profile, tuple):  # (heights, hits, overflow), as at 74d5f7b
            return jax.vmap(walk_spokes, in_axes=(0, 0, None))(*profile[:2], gripper)
        if hasattr(profile, "faces"):
            profile = profile.replace(faces=profile.faces.replace(triangles=mesh.triangles))
        return walk_spokes(profile, gripper)  # batched since the walk follows faces

    def pads(mesh, c, a, r):
        return project_pads(mesh, c, a, r, gripper, settings, fallback=False)

    def matrices(mesh, pad):
        return jax.vmap(lambda p: grasp_matrix(p, gripper))(pad)

    def weights(mesh, gm):
        def solve(g):
            return solve_weights(g.matrix, g.contact, g.pressure, gripper, settings.qp_iterations)

        return jax.vmap(solve)(gm)

    single = dataclasses.replace(settings, fallback_factor=1)
    rounds = _Rounds()
    # Where a chunk's grasps share their lists (one per chunk, `FacesAlong.grasp`), the profiles
    # stay in chunks between the two stages.
    shared = "grasp" in getattr(getattr(projection, "FacesAlong", None), "__dataclass_fields__", {})
    profile = rounds.first("profiles", _chunked(profiles, chunk, merge=not shared), mesh, *grasps)
    rounds.first("walk", _chunked(walk, chunk, split=not shared), mesh, profile)
    pad = rounds.first("pads", _chunked(pads, chunk), mesh, *grasps)
    gm = rounds.first("matrix", _chunked(matrices, chunk), mesh, pad)
    rounds.first("qp", _chunked(weights, chunk), mesh, gm)
    rounds.first(
        "first pass", lambda: grasp_quality(*(mesh, centers_np, approaches_np), settings=single).q
    )
    rounds.first("default", lambda: grasp_quality(mesh, centers_np, approaches_np).q)
    t = rounds.run(args.repeats)
    if isinstance(profile, tuple):
        heights, hits, overflow = profile
    else:
        heights, hits, overflow = (
            x.reshape(n, *x.shape[2 if shared else 1 :])
            for x in (profile.heights, profile.hits, profile.overflow)
        )

    total = t["first pass"]
    rows = [
        ("culling + profiles (surface_profiles)", "profiles", t["profiles"]),
        ("spoke walk (walk_spokes)", "walk", t["walk"]),
        ("pad assembly (project_pads - the above)", None, t["pads"] - t["profiles"] - t["walk"]),
        ("grasp matrix (grasp_matrix)", "matrix", t["matrix"]),
        ("QP (solve_weights)", "qp", t["qp"]),
        ("rest (first pass - the above)", None, total - t["pads"] - t["matrix"] - t["qp"]),
        ("grasp_quality, first pass only (= 100%)", "first pass", total),
        ("grasp_quality, default (with fallback)", "default", t["default"]),
    ]
    print(
        f"jax {jax.__version__} on {jax.devices()[0].platform}; stages of vacgrasp_jax at {ROOT} "
        f"on {name} ({len(tm.faces)} faces), {n} grasps in chunks of {chunk}, median of "
        f"{args.repeats} rounds"
    )
    print(f"{'stage':42s} {'compile s':>9s} {'ms/grasp':>9s} {'share':>7s}")
    for label, key, seconds in rows:
        compile_s = rounds.compile_s.get(key)
        print(
            f"{label:42s} {_fmt(compile_s, '.1f', 9)} {1e3 * seconds / n:9.3f} {seconds / total:7.1%}"
        )
    print(
        f"default: {n / t['default']:.1f} grasps/s; projection alone (project_pads, no fallback): "
        f"{1e3 * t['pads'] / n:.3f} ms/grasp; first-pass overflow: "
        f"{float(np.mean(np.asarray(overflow))):.1%} of grasps (redone by the default call)"
    )
    _check_rays(tm, centers_np, approaches_np, *map(np.asarray, (heights, hits, overflow)), gripper)


def _check_rays(tm, centers, approaches, heights, hits, overflow, gripper) -> None:
    """Do the kernel's first-pass profiles equal Embree's first hits of the same rays (within the
    band)? Grasps that overflowed are left out: their candidate lists were cut short."""
    if importlib.util.find_spec("embreex") is None:
        print(f"ray check skipped: embreex is not installed ({INSTALL_HINT})")
        return
    embree = EmbreeRays(tm, centers, approaches)
    if embree.shape != heights.shape:
        print(f"ray check skipped: Embree rays {embree.shape} vs kernel profiles {heights.shape}")
        return
    h = gripper.band_height
    embree_heights, back = embree.heights(h)
    in_band = np.abs(embree_heights) <= h
    close = np.abs(np.where(hits, heights, 0.0) - np.where(in_band, embree_heights, 0.0)) <= 1e-5
    agree = np.where(hits | in_band, hits & in_band & close, True)[~overflow]
    back = back[~overflow]
    print(
        f"ray check on the {int(np.sum(~overflow))} grasps without overflow ({agree.size:,} rays): "
        f"kernel profile = Embree first hit (within 10 µm, or neither within |z| <= H) on "
        f"{np.mean(agree):.3%}; of the {int(np.sum(~agree))} others, {int(np.sum(~agree & back))} "
        "are Embree hits on a face turned away from the ray (the kernel skips those)"
    )


# --------------------------------------------------------------------------------------------


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--meshes", type=Path, default=DEFAULT)
    parser.add_argument("--objects", type=int, default=8, help="first N meshes by name (0: all)")
    parser.add_argument("--grasps", type=int, default=1024, help="grasps per mesh")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per mesh (median)")
    parser.add_argument(
        "--baseline", default=BASELINE, help=f"git revision of the old kernel (default {BASELINE})"
    )
    parser.add_argument(
        "--reference-grasps", type=int, default=16, help="Clarabel grasps per mesh (0: no column)"
    )
    parser.add_argument("--no-embree", action="store_true", help="leave the Embree column out")
    parser.add_argument(
        "--cpu-devices",
        type=int,
        default=1,
        help="present the CPU to both workers as this many JAX devices (default 1; the new "
        "kernel spreads batches across them, see vacgrasp_jax.devices)",
    )
    parser.add_argument(
        "--stages",
        nargs="?",
        const="",
        default=None,
        metavar="MESH",
        help="time the new kernel's stages on MESH (default: the first mesh) instead",
    )
    parser.add_argument("--worker", metavar="ROOT", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        return serve(args.worker)
    if args.grasps < 1 or args.repeats < 1 or args.reference_grasps < 0 or args.cpu_devices < 1:
        parser.error("--grasps, --repeats and --cpu-devices must be >= 1, --reference-grasps >= 0")
    sys.path.insert(0, str(ROOT))  # the working tree's vacgrasp_jax, whatever is installed
    if args.stages is not None:
        stages(args)
    else:
        compare(args)


if __name__ == "__main__":
    main()

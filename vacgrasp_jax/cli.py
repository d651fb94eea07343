"""The `vacgrasp` command line: thin wrappers over the library (quality, objects, show-grasp, demo,
synthesize, train, models, evaluate, export, plan, scene make / show).

Every failure ends as one line `vacgrasp: error: …` on stderr: exit code 2 for bad input (arguments,
mesh files, object names, output folders), 1 for failures while computing, 130 on Ctrl-C.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import sys
import time
import warnings
import zlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

PROG = "vacgrasp"
DEMO_CONE_DEG = 15.0
EXIT_RUNTIME = 1
EXIT_USAGE = 2
EXIT_INTERRUPT = 130


class CliError(Exception):
    """A failure to report as one line; `code` is the exit status."""

    def __init__(self, message: str, code: int = EXIT_USAGE):
        super().__init__(message)
        self.code = code


class _Parser(argparse.ArgumentParser):
    """argparse that reports usage errors as one `vacgrasp: error:` line (no usage dump)."""

    def error(self, message: str):  # noqa: D102 (argparse API)
        raise CliError(message, EXIT_USAGE)


def _error(message: str) -> None:
    print(f"{PROG}: error: {' '.join(str(message).split())}", file=sys.stderr)


def _progress(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    # One line per warning, without the source line Python's default format appends.
    print(f"{PROG}: warning: {' '.join(str(message).split())}", file=sys.stderr)


# ---------------------------------------------------------------------------------------------------
# Input validation helpers.


def _vector(values: Sequence[float], name: str, nonzero: bool = False) -> np.ndarray:
    """(3,) float64 from parsed values; finite, and not the zero vector when `nonzero`."""
    vector = np.asarray(values, dtype=np.float64)
    if vector.shape != (3,):
        raise CliError(f"{name} needs 3 values, got {vector.size}")
    if not np.all(np.isfinite(vector)):
        raise CliError(f"{name} must be finite, got {vector.tolist()}")
    if nonzero and not np.linalg.norm(vector) > 0.0:
        raise CliError(f"{name} must not be the zero vector")
    return vector


def _finite(value: float, name: str) -> float:
    if not math.isfinite(value):
        raise CliError(f"{name} must be finite, got {value}")
    return float(value)


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def _nonnegative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {value}")
    return value


def _object_names(text: str | None) -> list[str]:
    """Comma-separated embedded object names (all of them for None), checked and deduplicated."""
    from vacgrasp_jax.world.objects import OBJECT_NAMES

    if text is None:
        return list(OBJECT_NAMES)
    names = [name.strip() for name in text.split(",") if name.strip()]
    if not names:
        raise CliError("--objects is empty")
    unknown = [name for name in names if name not in OBJECT_NAMES]
    if unknown:
        raise CliError(f"unknown object(s) {', '.join(unknown)}; known: {', '.join(OBJECT_NAMES)}")
    return list(dict.fromkeys(names))


def _embedded_mesh(name: str):
    """(trimesh, Mesh) of one embedded object, built alone (faster than the whole default set)."""
    from vacgrasp_jax.world.meshes import mesh_from_arrays
    from vacgrasp_jax.world.objects import make_object

    tm = make_object(name)
    return tm, mesh_from_arrays(tm.vertices, tm.faces, units="m", name=name)


def _resolve_mesh(spec: str, units: str):
    """`Mesh` and a description for MESH: an existing file path, else an embedded object name."""
    from vacgrasp_jax.world.meshes import MeshError, load_mesh
    from vacgrasp_jax.world.objects import OBJECT_NAMES

    path = Path(spec)
    if path.exists():
        if path.is_dir():
            raise CliError(f"{spec}: is a folder, not a mesh file")
        try:
            mesh = load_mesh(path, units=units)
        except MeshError as error:
            raise CliError(str(error)) from None
        except OSError as error:
            raise CliError(f"{spec}: cannot read ({error.strerror or error})") from None
        return mesh, f"{spec} (file, units {units})"
    if spec in OBJECT_NAMES:
        if units != "m":
            raise CliError(
                f"--units does not apply to the embedded object {spec!r} (it is in metres)"
            )
        return _embedded_mesh(spec)[1], f"{spec} (embedded object)"
    looks_like_path = any(sep in spec for sep in ("/", os.sep)) or Path(spec).suffix != ""
    if looks_like_path:
        raise CliError(f"{spec}: file not found")
    raise CliError(
        f"{spec!r} is neither a mesh file nor an embedded object; known objects: "
        f"{', '.join(OBJECT_NAMES)}"
    )


def _writable_dir(path: Path, what: str) -> Path:
    """Create `path` (and parents) if needed and check that files can be written in it."""
    from vacgrasp_jax.data.dataset import DatasetError, writable_folder

    try:
        return writable_folder(path)
    except DatasetError as error:
        raise CliError(f"{what} {error}") from None


def _config(loader, args: argparse.Namespace):
    """`loader(args.config, args.set)`, its errors as one line."""
    from vacgrasp_jax.data.config import ConfigError

    try:
        return loader(args.config, args.set)
    except (ConfigError, OSError) as error:
        raise CliError(str(error)) from None


def _output_folder(path: str) -> Path:
    """`--out` of a command that resumes into its folder: a folder, or nothing there yet."""
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise CliError(f"{out}: output is not a folder")
    return out


def _writable_file(path: Path, what: str) -> Path:
    if path.is_dir():
        raise CliError(f"{what} {path}: is a folder")
    _writable_dir(path.parent if str(path.parent) else Path("."), what)
    return path


def _pose_args(args: argparse.Namespace) -> tuple[np.ndarray, np.ndarray, float]:
    center = _vector(args.center, "--center")
    approach = _vector(args.approach, "--approach", nonzero=True)
    roll = _finite(args.roll, "--roll")
    return center, approach / np.linalg.norm(approach), roll


# ---------------------------------------------------------------------------------------------------
# Result formatting.


def _result_dict(result) -> dict[str, Any]:
    """A `GraspResult` (unbatched) as plain JSON types, SI units (areas in m²)."""
    return {
        "q": float(result.q),
        "feasible": bool(result.feasible),
        "pressure": float(result.pressure),
        "contact_area": float(result.contact_area),
        "vacuum_area": float(result.vacuum_area),
        "n_contact": int(result.n_contact),
        "wrench": [float(x) for x in np.asarray(result.wrench)],
        "violation": float(result.violation),
        "overflow": bool(result.overflow),
    }


def _format_result(info: dict[str, Any]) -> str:
    wrench = ", ".join(f"{x:+.4f}" for x in info["wrench"])
    rows = [
        ("mesh", info["mesh"]),
        ("center", "[" + ", ".join(f"{x:.4f}" for x in info["center"]) + "] m"),
        ("approach", "[" + ", ".join(f"{x:.4f}" for x in info["approach"]) + "] (unit)"),
        ("roll", f"{info['roll']:.4f} rad"),
        ("solver", info["solver"]),
        ("q", f"{info['q']:.4f}"),
        ("feasible", "yes" if info["feasible"] else "no"),
        ("pressure p", f"{info['pressure']:.4f}"),
        ("contact area", f"{info['contact_area'] * 1e4:.3f} cm²"),
        ("A_cov (Reg.V)", f"{info['vacuum_area'] * 1e4:.3f} cm²"),
        ("contact triangles", str(info["n_contact"])),
        ("wrench GW/A^G", f"[{wrench}] (Fx, Fy, Fz, Tz [m])"),
        ("violation", f"{info['violation']:.3g}"),
        (
            "overflow",
            "yes (culling dropped triangles; raise Settings.max_*)" if info["overflow"] else "no",
        ),
    ]
    width = max(len(key) for key, _ in rows)
    return "\n".join(f"{key:<{width}}  {value}" for key, value in rows)


# ---------------------------------------------------------------------------------------------------
# Commands.


def _cmd_quality(args: argparse.Namespace) -> int:
    center, approach, roll = _pose_args(args)
    mesh, description = _resolve_mesh(args.mesh, args.units)
    if args.solver == "clarabel":
        try:
            # Lazy: the Clarabel reference is optional for everything else.
            from vacgrasp_jax.sim.reference import grasp_quality_reference
        except ImportError as error:
            raise CliError(f"--solver clarabel is not available ({error})", EXIT_RUNTIME) from None
        result = grasp_quality_reference(mesh, center, approach, roll=roll)
    else:
        from vacgrasp_jax.sim.quality import grasp_quality

        result = grasp_quality(mesh, center, approach, roll=roll)
    info = {
        "mesh": description,
        "center": center.tolist(),
        "approach": approach.tolist(),
        "roll": roll,
        "solver": args.solver,
        **_result_dict(result),
    }
    print(json.dumps(info) if args.json else _format_result(info))
    return 0


def _object_rows() -> list[dict[str, Any]]:
    from vacgrasp_jax.world.meshes import mesh_extent, nsvr, nsvr_class
    from vacgrasp_jax.world.objects import default_objects

    rows = []
    for name, mesh in default_objects().items():
        value = nsvr(mesh)
        rows.append(
            {
                "name": name,
                "faces": int(np.asarray(mesh.valid).sum()),
                "extent_mm": [round(float(x) * 1e3, 1) for x in mesh_extent(mesh)],
                "nsvr": round(value, 3),
                "class": nsvr_class(value),
            }
        )
    return rows


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    lines = [
        "  ".join(
            h.ljust(w) if i == 0 else h.rjust(w)
            for i, (h, w) in enumerate(zip(header, widths, strict=True))
        )
    ]
    lines.append("  ".join("-" * w for w in widths))
    for row in rows:
        lines.append(
            "  ".join(
                c.ljust(w) if i == 0 else c.rjust(w)
                for i, (c, w) in enumerate(zip(row, widths, strict=True))
            )
        )
    return "\n".join(lines)


def _cmd_objects(args: argparse.Namespace) -> int:
    rows = _object_rows()
    if args.json:
        print(json.dumps(rows))
        return 0
    body = [
        [
            r["name"],
            str(r["faces"]),
            "×".join(f"{x:.0f}" for x in r["extent_mm"]),
            f"{r['nsvr']:.2f}",
            r["class"],
        ]
        for r in rows
    ]
    print(_table(["object", "faces", "extent [mm]", "NSVR", "class"], body))
    return 0


def _cmd_show_grasp(args: argparse.Namespace) -> int:
    center, approach, roll = _pose_args(args)
    out = _writable_file(Path(args.out), "--out")
    mesh, description = _resolve_mesh(args.mesh, args.units)
    from vacgrasp_jax.viz import plot_grasp

    plot_grasp(mesh, center, approach, roll=roll, path=out, title=description)
    print(out)
    return 0


class _CompileClock:
    """Seconds JAX spent tracing, lowering and compiling, from `jax.monitoring` duration events.

    `seconds` sums the `/jax/core/compile/` events: tracing, lowering, and XLA compiling or, for a
    program found in the persistent compile cache, loading it (JAX times both as
    `backend_compile_duration`). Cache hits are counted apart (`cache_hits`, `cache_seconds`), so
    a warm cache does not pass for a fast compiler. The listeners are registered once per process
    (jax.monitoring has no public unregister), and only sum events while a clock is running.
    """

    _registered = False
    _active: list[_CompileClock] = []

    def __init__(self):
        self.seconds = 0.0
        self.cache_hits = 0
        self.cache_seconds = 0.0

    @classmethod
    def _duration(cls, event: str, duration: float, **_: Any) -> None:
        for clock in cls._active:
            if event.startswith("/jax/core/compile/"):
                clock.seconds += duration
            elif event == "/jax/compilation_cache/cache_retrieval_time_sec":
                clock.cache_seconds += duration

    @classmethod
    def _event(cls, event: str, **_: Any) -> None:
        if event == "/jax/compilation_cache/cache_hits":
            for clock in cls._active:
                clock.cache_hits += 1

    def __enter__(self) -> _CompileClock:
        if not _CompileClock._registered:
            import jax.monitoring

            jax.monitoring.register_event_duration_secs_listener(_CompileClock._duration)
            jax.monitoring.register_event_listener(_CompileClock._event)
            _CompileClock._registered = True
        _CompileClock._active.append(self)
        return self

    def __exit__(self, *exc) -> None:
        _CompileClock._active.remove(self)


def _object_seed(seed: int, name: str) -> int:
    # Per-object streams keyed by name: an object's grasps do not depend on which others are run.
    return int(np.random.SeedSequence([seed, zlib.crc32(name.encode())]).generate_state(1)[0])


def _cmd_demo(args: argparse.Namespace) -> int:
    import jax

    from vacgrasp_jax.sim.quality import grasp_quality
    from vacgrasp_jax.types import Gripper, Settings
    from vacgrasp_jax.viz import plot_grasp
    from vacgrasp_jax.world.meshes import nsvr, nsvr_class
    from vacgrasp_jax.world.sampling import sample_surface_grasps

    names = _object_names(args.objects)
    out = _writable_dir(Path(args.out), "--out")
    gripper, settings = Gripper(), Settings()
    cone = math.radians(DEMO_CONE_DEG)
    start = time.perf_counter()
    _progress(
        f"{PROG} demo: {len(names)} objects × {args.grasps} grasps (cone {DEMO_CONE_DEG:g}°, "
        f"seed {args.seed}) on {jax.devices()[0].platform}; output in {out}"
    )

    records = []
    for index, name in enumerate(names, 1):
        tm, mesh = _embedded_mesh(name)
        centers, approaches = sample_surface_grasps(
            tm, args.grasps, _object_seed(args.seed, name), cone_angle=cone
        )
        with _CompileClock() as clock:
            t0 = time.perf_counter()
            result = jax.block_until_ready(
                grasp_quality(mesh, centers, approaches, gripper, settings=settings)
            )
            wall = time.perf_counter() - t0
        result = jax.device_get(result)
        run = max(wall - clock.seconds, 1e-9)
        q = np.asarray(result.q)
        best = int(np.argmax(q))
        figure = f"best_{name}.png"
        with _CompileClock() as plot_clock:
            t1 = time.perf_counter()
            plot_grasp(
                mesh,
                centers[best],
                approaches[best],
                gripper,
                path=out / figure,
                title=f"{name}: best of {args.grasps} grasps",
                settings=settings,
            )
            plot_s = time.perf_counter() - t1
        value = nsvr(mesh)
        record = {
            "name": name,
            "faces": int(np.asarray(mesh.valid).sum()),
            "bucket": mesh.n_faces,
            "nsvr": value,
            "class": nsvr_class(value),
            "best_q": float(q[best]),
            "mean_q": float(q.mean()),
            "feasible_fraction": float(np.mean(result.feasible)),
            "overflow_fraction": float(np.mean(result.overflow)),
            "grasps_per_s": args.grasps / run,
            "run_s": run,
            "compile_s": clock.seconds,
            "plot_s": plot_s,
            "plot_compile_s": plot_clock.seconds,
            "cache_hits": clock.cache_hits + plot_clock.cache_hits,
            "cache_load_s": clock.cache_seconds + plot_clock.cache_seconds,
            "best_grasp": {
                "center": centers[best].tolist(),
                "approach": approaches[best].tolist(),
                **_result_dict(jax.tree.map(lambda x, i=best: x[i], result)),
            },
            "figure": figure,
        }
        records.append(record)
        compiled = f" (+ compile {clock.seconds:.1f} s)" if clock.seconds > 0.05 else ""
        plot_compiled = (
            f" incl. compile {plot_clock.seconds:.1f} s" if plot_clock.seconds > 0.05 else ""
        )
        _progress(
            f"[{index}/{len(names)}] {name}: {args.grasps} grasps in {run:.2f} s{compiled}, "
            f"best q {record['best_q']:.3f}, plot {plot_s:.1f} s{plot_compiled}"
        )

    total = time.perf_counter() - start
    summary = {
        "command": "demo",
        "grasps": args.grasps,
        "seed": args.seed,
        "cone_deg": DEMO_CONE_DEG,
        "gripper": _dataclass_dict(gripper),
        "settings": _dataclass_dict(settings),
        "platform": jax.devices()[0].platform,
        "total_s": total,
        "objects": records,
    }
    (out / "results.json").write_text(json.dumps(summary, indent=2) + "\n")

    print(
        f"vacgrasp demo: {args.grasps} grasps per object, approach cone {DEMO_CONE_DEG:g}°, "
        f"seed {args.seed}.\n"
        "grasps/s: one batched grasp_quality call per object, excluding JIT compile time "
        "(jax.monitoring compile events subtracted)."
    )
    body = [
        [
            r["name"],
            f"{r['nsvr']:.2f}",
            r["class"],
            f"{r['best_q']:.3f}",
            f"{r['mean_q']:.3f}",
            f"{100 * r['feasible_fraction']:.0f}",
            f"{r['grasps_per_s']:.0f}",
        ]
        for r in records
    ]
    print(_table(["object", "NSVR", "class", "best q", "mean q", "feasible %", "grasps/s"], body))
    compile_total = sum(r["compile_s"] + r["plot_compile_s"] for r in records)
    hits = sum(r["cache_hits"] for r in records)
    cached = (
        f", including {sum(r['cache_load_s'] for r in records):.1f} s loading {hits} programs "
        "from the compile cache"
        if hits
        else ""
    )
    print(
        f"total {total:.1f} s (of which JIT compile {compile_total:.1f} s{cached}); "
        f"results in {out / 'results.json'}"
    )
    return 0


def _dataclass_dict(value) -> dict[str, Any]:
    import dataclasses

    return {f.name: getattr(value, f.name) for f in dataclasses.fields(value)}


# ---------------------------------------------------------------------------------------------------
# Parser and entry point.


def _cmd_synthesize(args: argparse.Namespace) -> int:
    from vacgrasp_jax.data.config import load_config
    from vacgrasp_jax.data.dataset import DatasetError
    from vacgrasp_jax.data.synthesis import synthesize
    from vacgrasp_jax.world.meshes import MeshError

    config = _config(load_config, args)
    out = _output_folder(args.out)
    try:
        # Announces the size on disk, then the projected time; refuses a run its disk cannot hold.
        totals = synthesize(
            config, out, backend=args.backend, workers=args.workers, quiet=args.quiet,
            progress=_progress,
        )  # fmt: skip
    except (DatasetError, MeshError, ValueError) as error:
        raise CliError(str(error)) from None
    except PermissionError as error:
        raise CliError(f"{out}: cannot write: {error.strerror}") from None
    except ImportError as error:
        raise CliError(str(error)) from None
    rate = totals["computed_grasps"] / max(totals["seconds"], 1e-9)
    summary = {k: totals[k] for k in ("grasps", "kept", "discarded", "bytes", "seconds")}
    summary["stats"] = totals["stats"]
    if args.json:
        print(json.dumps(summary))
    else:
        print(
            f"{out}: {totals['grasps']} grasps ({totals['kept']} with q > {config.grasps.q_min}, "
            f"{totals['discarded']} discarded), {totals['bytes'] / 1e6:.1f} MB, "
            f"{totals['computed_grasps']} computed in {totals['seconds']:.1f} s ({rate:.0f} grasps/s)"
        )
    return 0


def _cmd_synthesize_clutter(args: argparse.Namespace) -> int:
    from vacgrasp_jax.data.config import ConfigError
    from vacgrasp_jax.data.dataset import DatasetError
    from vacgrasp_jax.grasping.clutter_data import load_clutter_config, synthesize_clutter
    from vacgrasp_jax.grasping.physics import PhysicsError
    from vacgrasp_jax.grasping.scenes import SceneError

    config = _config(load_clutter_config, args)
    out = _output_folder(args.out)
    try:
        totals = synthesize_clutter(config, out, progress=None if args.quiet else _progress)
    except (DatasetError, SceneError, PhysicsError, ConfigError) as error:
        raise CliError(str(error)) from None
    except PermissionError as error:
        raise CliError(f"{out}: cannot write: {error.strerror}") from None
    if args.json:
        print(json.dumps(totals))
    else:
        print(
            f"{out}: {totals['grasps']} grasps in {totals['units']} views ({totals['kept']} with "
            f"q > 0.3), {totals['bytes'] / 1e6:.1f} MB; {totals['computed_views']} views "
            f"computed in {totals['seconds']:.1f} s"
        )
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    from vacgrasp_jax.data.config import ConfigError
    from vacgrasp_jax.data.dataset import DatasetError
    from vacgrasp_jax.learn.checkpoint import CheckpointError
    from vacgrasp_jax.learn.experiment import load_experiment, run_experiment
    from vacgrasp_jax.world.meshes import MeshError

    experiment = _config(load_experiment, args)
    out = _writable_dir(Path(args.out), "run folder")
    try:
        results = run_experiment(experiment, out, resume=not args.restart, progress=_progress)
    except (CheckpointError, ConfigError, DatasetError, MeshError) as error:
        raise CliError(str(error)) from None
    summary = {
        name: {
            "step": r.step,
            "best_val_mse": r.best_val_mse,
            "best_step": r.best_step,
            "last_val": r.last_val,
        }
        for name, r in results.items()
    }
    if args.json:
        print(json.dumps(summary))
    else:
        for name, r in summary.items():
            val = r["last_val"] or {}
            print(
                f"{out / name}: {r['step']} steps, val MSE {val.get('val_mse', float('nan')):.4f}, "
                f"mean |error| {val.get('val_mae', float('nan')):.4f}, R² {val.get('val_r2', float('nan')):.3f}"
            )
    return 0


def _cmd_models(args: argparse.Namespace) -> int:
    from vacgrasp_jax.learn.models import PRESETS, describe

    for name in args.presets or sorted(PRESETS):
        if name not in PRESETS:
            raise CliError(f"unknown model preset {name!r}; known: {', '.join(sorted(PRESETS))}")
        describe(PRESETS[name])
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from vacgrasp_jax.data.dataset import DatasetError
    from vacgrasp_jax.learn.checkpoint import CheckpointError
    from vacgrasp_jax.learn.evaluate import evaluate_runs

    runs = {}
    for item in args.runs:
        name, sep, folder = item.partition("=")
        if not sep or not name or not folder:
            raise CliError(f"--run {item!r}: expected NAME=RUN_FOLDER")
        runs[name] = folder
    try:
        noise = tuple(float(x) for x in args.noise.split(","))
        batches = tuple(int(x) for x in args.latency_batches.split(","))
    except ValueError:
        raise CliError("--noise and --latency-batches take comma-separated numbers") from None
    out = _writable_dir(Path(args.out), "report folder")
    try:
        report = evaluate_runs(
            runs, args.data, out, noise_levels=noise,
            max_grasps=None if args.max_grasps <= 0 else args.max_grasps,
            map_object=args.map_object, map_grid=args.map_grid, latency_batches=batches,
            which=args.which, seed=args.seed,
        )  # fmt: skip
    except (CheckpointError, DatasetError) as error:
        raise CliError(str(error)) from None
    print(json.dumps(report["summary"], indent=2, default=float))
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from vacgrasp_jax.learn.checkpoint import CheckpointError, load_model
    from vacgrasp_jax.learn.export import (
        EXTRA_HINT,
        ExportError,
        check_onnx,
        check_patches,
        export_onnx,
        require_onnx,
    )
    from vacgrasp_jax.learn.onnx_predictor import OnnxModelError

    try:
        require_onnx()
        if args.check:
            import onnxruntime  # noqa: F401
    except ExportError as error:
        raise CliError(str(error)) from None
    except ImportError:
        raise CliError(f"--check needs onnxruntime (--check 0 skips it): {EXTRA_HINT}") from None
    path = _writable_file(Path(args.onnx), "--onnx")
    try:
        predictor = load_model(args.model, which=args.which)
    except CheckpointError as error:
        raise CliError(str(error)) from None
    try:
        export_onnx(predictor, path)
    except ExportError as error:
        raise CliError(str(error)) from None
    config = predictor.model_config
    info = {
        "onnx": str(path),
        "model": args.model,
        "network": "GA-CNN" if config.cbam else "CNN",
        "preset": config.name,
        "step": predictor.step,
        "bytes": path.stat().st_size,
        "checked_patches": args.check,
        "max_abs_diff": None,
    }
    if args.check:
        try:
            diff = check_onnx(predictor, path, check_patches(args.check))
        except OnnxModelError as error:
            raise CliError(str(error), EXIT_RUNTIME) from None
        info["max_abs_diff"] = diff
        # A guard against a wrong graph, not a precision claim (float32 agrees to ~1e-7); the
        # ONNX graph computes in float32 where a bf16 model's JAX forward does not.
        tolerance = 1e-4 if config.dtype == "float32" else 5e-2
        if not diff <= tolerance:
            raise CliError(
                f"{path}: ONNX Runtime and JAX differ by {diff:.3g} on {args.check} patches "
                f"(tolerance {tolerance:g}); the file is written, but do not deploy it",
                EXIT_RUNTIME,
            )
    if args.json:
        print(json.dumps(info))
    else:
        check = (
            f"; ONNX Runtime vs JAX on {args.check} patches: max |Δq̂| {info['max_abs_diff']:.2g}"
            if args.check
            else ""
        )
        print(
            f"{path}: {info['network']} {config.name}, step {predictor.step}, "
            f"{info['bytes'] / 1e6:.2f} MB, input patches (B, 3, 24, 24) -> q_hat (B,){check}"
        )
    return 0


def _level(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = None
    if value is None or not 1 <= value <= 9:
        raise argparse.ArgumentTypeError(f"expected a level 1–9 (Table I), got {text!r}")
    return value


def _objects_folder(text: str | None) -> Path | None:
    if text is None:
        return None
    folder = Path(text)
    if not folder.is_dir():
        raise CliError(f"--objects {text}: folder not found")
    return folder


def _cmd_scene_make(args: argparse.Namespace) -> int:
    from vacgrasp_jax.grasping.physics import PhysicsConfig, PhysicsError
    from vacgrasp_jax.grasping.scenes import SceneConfig, SceneError, make_scene, save_scene

    folder = _objects_folder(args.objects)
    out = _writable_file(Path(args.out), "--out")
    lo, hi = (_finite(x, "--scale") for x in args.scale)
    table = _finite(args.table_size, "--table-size")
    if not table > 0:
        raise CliError(f"--table-size must be > 0, got {table}")
    try:
        config = SceneConfig(
            n_objects=args.count, scale=(lo, hi), pieces=args.pieces,
            physics=PhysicsConfig(table_size=table),
        )  # fmt: skip
    except SceneError as error:
        raise CliError(str(error)) from None
    start = time.perf_counter()
    try:
        scene = make_scene(
            args.level, args.seed, objects=None if folder is None else args.objects,
            config=config, progress=None if args.quiet else _progress,
        )  # fmt: skip
    except SceneError as error:
        raise CliError(str(error)) from None
    except PhysicsError as error:
        raise CliError(str(error), EXIT_RUNTIME) from None
    save_scene(scene, out)
    last = scene.log[-1]
    dropped = sum(len(entry["dropped"]) for entry in scene.log[-1:])
    print(
        f"{out}: Level {scene.level} ({scene.complexity}, {scene.distribution}), seed "
        f"{scene.seed}: {len(scene.objects)} objects at rest after {last['sim_time']:.2f} s "
        f"simulated ({last['steps']} steps, attempt {last['attempt']})"
        + (f", {dropped} left the table" if dropped else "")
        + f"; {time.perf_counter() - start:.1f} s"
    )
    return 0


def _cmd_scene_show(args: argparse.Namespace) -> int:
    from vacgrasp_jax.grasping.scenes import SceneError, load_scene, scene_library

    out = _writable_file(Path(args.out), "--out")
    folder = _objects_folder(args.objects)
    try:
        scene = load_scene(args.scene)
        library = scene_library(scene, None if folder is None else args.objects)
    except SceneError as error:
        raise CliError(str(error)) from None
    from vacgrasp_jax.viz import plot_scene

    plot_scene(scene, library, path=out)
    print(out)
    return 0


# The frame `vacgrasp plan` reports in (planning.plan_grasps without a camera pose).
PLAN_FRAME = (
    "camera frame (OpenCV): x right and y down in the image, z along the viewing axis, away "
    "from the camera; metres"
)


def _cmd_benchmark(args: argparse.Namespace) -> int:
    from vacgrasp_jax.grasping.benchmark import (
        BenchmarkError,
        load_benchmark_config,
        run_benchmark,
    )
    from vacgrasp_jax.grasping.physics import PhysicsError
    from vacgrasp_jax.grasping.scenes import SceneError
    from vacgrasp_jax.learn.checkpoint import CheckpointError

    config = _config(load_benchmark_config, args)
    out = _output_folder(args.out)
    bars = []

    def bar(done: int, total: int):
        if args.quiet:
            return lambda: None
        from tqdm import tqdm

        bars.append(tqdm(total=total, initial=done, unit="round", file=sys.stderr))
        return lambda: bars[0].update(1)

    try:
        summary = run_benchmark(
            config, out, backend=args.backend, workers=args.workers, bar=bar,
            progress=None if args.quiet else _progress,
        )  # fmt: skip
    except (BenchmarkError, CheckpointError, SceneError, PhysicsError) as error:
        raise CliError(str(error)) from None
    except PermissionError as error:
        raise CliError(f"{out}: cannot write: {error.strerror}") from None
    finally:
        for b in bars:
            b.close()
    if args.json:
        print(json.dumps(summary))
    else:
        print((out / "table.md").read_text(), end="")
        print(f"{out}: {summary['rounds']} rounds; table.csv, table.md, attempts.jsonl, pictures/")
    return 0


def _cmd_plan(args: argparse.Namespace) -> int:
    from vacgrasp_jax.grasping.planning import DepthImageError, plan_grasps, read_depth_image
    from vacgrasp_jax.learn.checkpoint import CheckpointError, load_model

    fx, fy, cx, cy = (_finite(v, "--intrinsics") for v in args.intrinsics)
    if fx <= 0 or fy <= 0:
        raise CliError(f"--intrinsics: focal lengths must be positive, got fx={fx:g}, fy={fy:g}")
    if args.max_depth is not None and not (math.isfinite(args.max_depth) and args.max_depth > 0):
        raise CliError(f"--max-depth must be a positive number of metres, got {args.max_depth}")
    try:
        depth = read_depth_image(args.depth)
    except DepthImageError as error:
        raise CliError(str(error)) from None
    mask = None
    if args.max_depth is not None:
        mask = (depth > 0) & (depth <= args.max_depth)
        if not mask.any():
            raise CliError(f"--max-depth {args.max_depth:g}: no pixel of {args.depth} is that near")
    out = _writable_dir(Path(args.out), "--out")
    try:
        # A run folder today; bundled model names go to `load_model` as they are.
        predictor = load_model(args.model)
    except (CheckpointError, ValueError, OSError) as error:
        raise CliError(f"--model {args.model}: {error}") from None
    try:
        plan = plan_grasps(
            depth, (fx, fy, cx, cy), predictor, n_candidates=args.candidates, mode=args.mode,
            seed=args.seed, mask=mask,
        )  # fmt: skip
    except ValueError as error:
        raise CliError(str(error)) from None
    from vacgrasp_jax.viz import plot_plan
    from vacgrasp_jax.world.camera import Camera

    grasps = plan.to_records()
    report = {
        "frame": "camera",
        "frame_axes": PLAN_FRAME,
        "mode": plan.mode,
        "model": str(args.model),
        "depth": str(args.depth),
        "image": {"height": depth.shape[0], "width": depth.shape[1]},
        "intrinsics": {"fx": fx, "fy": fy, "cx": cx, "cy": cy},
        "candidates": args.candidates,
        "seed": args.seed,
        "max_depth": args.max_depth,
        "grasps": grasps,
        "seconds": plan.timings(),
    }
    (out / "grasps.json").write_text(json.dumps(report, indent=2) + "\n")
    camera = Camera(width=depth.shape[1], height=depth.shape[0], fx=fx, fy=fy, cx=cx, cy=cy)
    plot_plan(depth, plan, camera, path=out / "plan.png", title=Path(args.depth).name)
    if grasps:
        best = grasps[0]
        point = ", ".join(f"{x:.4f}" for x in best["point"])
        approach = ", ".join(f"{x:.3f}" for x in best["approach"])
        print(
            f"{len(grasps)} grasps ({plan.mode.upper()}), best q̂ {best['q_hat']:.3f} at "
            f"[{point}] m, approach [{approach}] (camera frame); {plan.timings()['total']:.2f} s"
        )
    else:
        print("no grasp candidates")
    print(f"wrote {out / 'grasps.json'} and {out / 'plan.png'}")
    return 0


def _add_pose(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "mesh",
        metavar="MESH",
        help="mesh file (obj, stl, ply, ...) or embedded object name (`vacgrasp objects`)",
    )
    parser.add_argument(
        "--center",
        nargs=3,
        type=float,
        required=True,
        metavar=("X", "Y", "Z"),
        help="contact point c in the mesh frame [m]",
    )
    parser.add_argument(
        "--approach",
        nargs=3,
        type=float,
        required=True,
        metavar=("DX", "DY", "DZ"),
        help="approach direction d, into the object (any length > 0)",
    )
    parser.add_argument(
        "--roll", type=float, default=0.0, help="pad roll about d [rad] (default 0)"
    )
    parser.add_argument(
        "--units",
        choices=("m", "mm"),
        default="m",
        help="unit of the mesh file's coordinates (default m)",
    )


def _cmd_design(args: argparse.Namespace) -> int:
    from vacgrasp_jax.sim.design import load_design_config, run_design

    try:
        config = load_design_config(args.config)
    except ValueError as error:
        raise CliError(str(error)) from None
    if config.meshes != "embedded" and not Path(config.meshes).is_dir():
        raise CliError(f"{args.config}: mesh folder {config.meshes} not found")
    record = run_design(config, args.out)
    best, grid = record["gradient_best"], record["grid_best"]
    print(
        f"best by gradient: r_v = {best['vacuum_radius'] * 1e3:.1f} mm, "
        f"r_G = {best['pad_radius'] * 1e3:.1f} mm, mean q = {best['mean_q']:.4f}; "
        f"grid best: r_v = {grid['vacuum_radius'] * 1e3:.1f} mm, "
        f"r_G = {grid['pad_radius'] * 1e3:.1f} mm, mean q = {grid['mean_q']:.4f}"
    )
    print(f"wrote {Path(args.out) / 'design.png'}, design.json, config.json")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The `vacgrasp` argument parser (usage errors raise `CliError`)."""
    parser = _Parser(prog=PROG, description="Grasp quality of a soft vacuum gripper (JAX).")
    no_cache = "do not use JAX's persistent compile cache (also: VACGRASP_CACHE=off)"
    parser.add_argument("--no-cache", action="store_true", help=no_cache)
    # Also accepted after the command; SUPPRESS keeps the command's parser from resetting it.
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--no-cache", action="store_true", default=argparse.SUPPRESS, help=no_cache)
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    add_command = functools.partial(commands.add_parser, parents=[common])

    quality = add_command("quality", help="grasp quality of one grasp on a mesh")
    _add_pose(quality)
    quality.add_argument(
        "--solver",
        choices=("jax", "clarabel"),
        default="jax",
        help="jax: the jit-compiled kernel; clarabel: exact QP on the host",
    )
    quality.add_argument("--json", action="store_true", help="print one JSON object (SI units)")
    quality.set_defaults(run=_cmd_quality)

    design = add_command(
        "design", help="best cup radii for an object set by gradient (experiments/design_cup.toml)"
    )
    design.add_argument("--config", required=True, type=Path, help="design experiment TOML")
    design.add_argument("--out", required=True, type=Path, help="output folder")
    design.set_defaults(run=_cmd_design)

    objects = add_command("objects", help="list the embedded objects")
    objects.add_argument("--json", action="store_true", help="print a JSON list")
    objects.set_defaults(run=_cmd_objects)

    show = add_command("show-grasp", help="save a picture of one grasp (GCS, like Fig. 5)")
    _add_pose(show)
    show.add_argument("--out", default="grasp.png", help="PNG file to write (default grasp.png)")
    show.set_defaults(run=_cmd_show_grasp)

    demo = add_command("demo", help="score random grasps on every embedded object")
    demo.add_argument("--grasps", type=_positive_int, default=300, help="grasps per object (300)")
    demo.add_argument("--out", default="out/demo", help="output folder (default out/demo)")
    demo.add_argument("--seed", type=int, default=0, help="sampling seed (default 0)")
    demo.add_argument(
        "--objects",
        default=None,
        help="comma-separated object names (default: all embedded objects)",
    )
    demo.set_defaults(run=_cmd_demo)

    synth = add_command(
        "synthesize", help="synthesise a labelled dataset of depth patches from a config"
    )
    synth.add_argument("--config", required=True, help="experiment TOML (see experiments/)")
    synth.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config value, e.g. --set grasps.count=1000 (repeatable)",
    )
    synth.add_argument("--out", required=True, help="dataset folder (resumed when it exists)")
    synth.add_argument(
        "--backend",
        choices=("local", "ray"),
        default="local",
        help="local devices or a Ray cluster",
    )
    synth.add_argument("--workers", type=_positive_int, default=2, help="Ray workers (default 2)")
    synth.add_argument("--quiet", action="store_true", help="no progress bar")
    synth.add_argument("--json", action="store_true", help="print the totals as JSON")
    synth.set_defaults(run=_cmd_synthesize)

    clutter = add_command(
        "synthesize-clutter",
        help="synthesise labelled candidates in clutter scenes, as the benchmark sees them",
    )
    clutter.add_argument(
        "--config", required=True, help="TOML (experiments/clutter_ycb_bench.toml)"
    )
    clutter.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="override a config value"
    )
    clutter.add_argument("--out", required=True, help="dataset folder (resumed when it exists)")
    clutter.add_argument("--quiet", action="store_true", help="no progress lines")
    clutter.add_argument("--json", action="store_true", help="print the totals as JSON")
    clutter.set_defaults(run=_cmd_synthesize_clutter)

    train = add_command(
        "train", help="train the GA-CNN and the CNN (from a dataset, or synthesising as it goes)"
    )
    train.add_argument(
        "--config", required=True, help="training experiment TOML (see experiments/)"
    )
    train.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="override a config value"
    )
    train.add_argument(
        "--out", required=True, help="run folder (resumed when it holds checkpoints)"
    )
    train.add_argument("--restart", action="store_true", help="do not resume; start over")
    train.add_argument("--json", action="store_true", help="print the results as JSON")
    train.set_defaults(run=_cmd_train)

    models = add_command("models", help="parameter and layer counts of the GA-CNN and CNN presets")
    models.add_argument("presets", nargs="*", help="presets to describe (default: all)")
    models.set_defaults(run=_cmd_models)

    ev = add_command(
        "evaluate", help="evaluate trained networks on a dataset's held-out objects (report folder)"
    )
    ev.add_argument(
        "--run",
        dest="runs",
        action="append",
        required=True,
        metavar="NAME=FOLDER",
        help="a trained network's run folder (repeatable)",
    )
    ev.add_argument("--data", required=True, help="dataset folder (its test split is used)")
    ev.add_argument("--out", required=True, help="report folder (JSON + PNG)")
    ev.add_argument("--noise", default="0.002,0.004,0.008", help="camera noise levels σ_C [m]")
    ev.add_argument("--max-grasps", type=int, default=2400, help="test grasps used (0: all)")
    ev.add_argument("--map-object", default=None, help="object of the 2-D quality map")
    ev.add_argument("--map-grid", type=_positive_int, default=32, help="quality-map grid size")
    ev.add_argument("--latency-batches", default="1,256,4096", help="batch sizes timed")
    ev.add_argument("--which", choices=("best", "latest"), default="best", help="checkpoint")
    ev.add_argument("--seed", type=int, default=0, help="seed of the map's camera noise")
    ev.set_defaults(run=_cmd_evaluate)

    export = add_command(
        "export", help="write a trained network as ONNX, to run without JAX (the onnx extra)"
    )
    export.add_argument(
        "--model",
        required=True,
        help="a shipped model (gacnn, cnn) or a run folder of a trained network",
    )
    export.add_argument("--onnx", required=True, metavar="FILE", help="ONNX file to write")
    export.add_argument("--which", choices=("best", "latest"), default="best", help="checkpoint")
    export.add_argument(
        "--check",
        type=_nonnegative_int,
        default=32,
        metavar="N",
        help="compare ONNX Runtime with JAX on N synthetic patches (default 32; 0: skip)",
    )
    export.add_argument("--json", action="store_true", help="print one JSON object")
    export.set_defaults(run=_cmd_export)
    scene = add_command("scene", help="clutter scenes of Level 1–9 (make, show)")
    scene_commands = scene.add_subparsers(dest="scene_command", metavar="ACTION", required=True)
    make = scene_commands.add_parser(
        "make", parents=[common], help="make a settled clutter scene (JSON)"
    )
    make.add_argument(
        "--level", type=_level, required=True,
        help="Table I level 1–9: 3·complexity + distribution + 1",
    )  # fmt: skip
    make.add_argument("--seed", type=_nonnegative_int, default=0, help="scene seed (default 0)")
    make.add_argument(
        "--objects", default=None, metavar="FOLDER",
        help="mesh folder to draw objects from (default: the embedded objects)",
    )  # fmt: skip
    make.add_argument("--count", type=_positive_int, default=10, help="objects (default 10)")
    make.add_argument(
        "--scale", nargs=2, type=float, default=(0.8, 1.2), metavar=("MIN", "MAX"),
        help="uniform rescaling range (default 0.8 1.2)",
    )  # fmt: skip
    make.add_argument(
        "--table-size", type=float, default=0.8, metavar="M",
        help="side of the square table, the workspace [m] (default 0.8)",
    )  # fmt: skip
    make.add_argument(
        "--pieces", choices=("coacd", "hull"), default="coacd",
        help="collision shapes: convex decomposition (cached) or one convex hull per object",
    )  # fmt: skip
    make.add_argument("--out", default="scene.json", help="scene file (default scene.json)")
    make.add_argument("--quiet", action="store_true", help="no progress lines")
    make.set_defaults(run=_cmd_scene_make)
    show = scene_commands.add_parser(
        "show", parents=[common], help="picture of a scene from the top and the side (PNG)"
    )
    show.add_argument("scene", metavar="SCENE", help="scene file (from `vacgrasp scene make`)")
    show.add_argument(
        "--objects", default=None, metavar="FOLDER",
        help="mesh folder (default: the one recorded in the scene)",
    )  # fmt: skip
    show.add_argument("--out", default="scene.png", help="PNG file (default scene.png)")
    show.set_defaults(run=_cmd_scene_show)
    plan = add_command(
        "plan",
        help="rank vacuum grasps on a depth image with a trained network (depth in, grasps out)",
    )
    plan.add_argument(
        "--depth", required=True, metavar="IMAGE",
        help="depth image: a 16-bit PNG in millimetres or a .npy in metres (0 = no return)",
    )  # fmt: skip
    plan.add_argument(
        "--intrinsics", nargs=4, type=float, required=True, metavar=("FX", "FY", "CX", "CY"),
        help="pinhole intrinsics of the depth image [pixels]",
    )  # fmt: skip
    plan.add_argument(
        "--model", default="gacnn", metavar="NAME_OR_RUN_DIR",
        help="a trained run folder (`vacgrasp train --out`), or a bundled model name (default gacnn)",
    )  # fmt: skip
    modes = plan.add_mutually_exclusive_group()
    modes.add_argument(
        "--se2", dest="mode", action="store_const", const="se2",
        help="approach along the camera's viewing axis (top-down; the default)",
    )  # fmt: skip
    modes.add_argument(
        "--se3", dest="mode", action="store_const", const="se3",
        help="approach against the mean surface normal within the pad's radius",
    )  # fmt: skip
    plan.set_defaults(mode="se2")
    plan.add_argument(
        "--candidates", type=_positive_int, default=256, metavar="N",
        help="candidate contact points drawn from the image (256)",
    )  # fmt: skip
    plan.add_argument("--seed", type=int, default=0, help="seed of the candidate draw (0)")
    plan.add_argument(
        "--max-depth", type=float, default=None, metavar="M",
        help="draw candidates only where the depth is at most M metres (e.g. above the table)",
    )  # fmt: skip
    plan.add_argument("--out", required=True, help="output folder: grasps.json and plan.png")
    plan.set_defaults(run=_cmd_plan)

    bench = add_command(
        "benchmark", help="the clutter-removal benchmark (paper Table II) in simulation"
    )
    bench.add_argument(
        "--config", required=True, help="benchmark TOML (experiments/benchmark_levels.toml)"
    )
    bench.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="override a config value"
    )
    bench.add_argument("--out", required=True, help="results folder (resumed when it exists)")
    bench.add_argument("--backend", choices=("serial", "ray"), default="serial",
                       help="rounds in this process or on Ray workers")  # fmt: skip
    bench.add_argument("--workers", type=_positive_int, default=2, help="Ray workers (default 2)")
    bench.add_argument("--quiet", action="store_true", help="no progress bar")
    bench.add_argument("--json", action="store_true", help="print the summary as JSON")
    bench.set_defaults(run=_cmd_benchmark)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run `vacgrasp` with `argv` (default sys.argv[1:]); returns the exit status.

    JAX's persistent compile cache is on (`vacgrasp_jax.cache`) unless `--no-cache` or
    `VACGRASP_CACHE=off`.
    """
    try:
        with warnings.catch_warnings():
            warnings.showwarning = _show_warning
            args = build_parser().parse_args(argv)
            if not args.no_cache:
                from vacgrasp_jax.cache import enable_compilation_cache

                enable_compilation_cache()
            return args.run(args)
    except CliError as error:
        _error(error)
        return error.code
    except SystemExit as exit_:  # --help / --version from argparse
        return exit_.code if isinstance(exit_.code, int) else 0
    except KeyboardInterrupt:
        _error("interrupted")
        return EXIT_INTERRUPT
    except Exception as error:  # noqa: BLE001 — the CLI promises one line, never a traceback
        _error(f"{type(error).__name__}: {error}")
        return EXIT_RUNTIME

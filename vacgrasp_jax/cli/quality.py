"""`vacgrasp quality`, `objects`, `show-grasp` and `demo`: one grasp, the embedded objects, a
picture, and the main job."""

from __future__ import annotations

import argparse
import json
import math
import time
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from vacgrasp_jax.cli._common import (
    EXIT_RUNTIME,
    PROG,
    CliError,
    _add_pose,
    _dataclass_dict,
    _embedded_mesh,
    _format_result,
    _object_names,
    _pose_args,
    _positive_int,
    _progress,
    _resolve_mesh,
    _result_dict,
    _table,
    _writable_dir,
    _writable_file,
)

DEMO_CONE_DEG = 15.0


def add_quality(parser: argparse.ArgumentParser, common: argparse.ArgumentParser) -> None:
    _add_pose(parser)
    parser.add_argument(
        "--solver",
        choices=("jax", "clarabel"),
        default="jax",
        help="jax: the jit-compiled kernel; clarabel: exact QP on the host",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object (SI units)")
    parser.set_defaults(run=_cmd_quality)


def add_objects(parser: argparse.ArgumentParser, common: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print a JSON list")
    parser.set_defaults(run=_cmd_objects)


def add_show_grasp(parser: argparse.ArgumentParser, common: argparse.ArgumentParser) -> None:
    _add_pose(parser)
    parser.add_argument("--out", default="grasp.png", help="PNG file to write (default grasp.png)")
    parser.set_defaults(run=_cmd_show_grasp)


def add_demo(parser: argparse.ArgumentParser, common: argparse.ArgumentParser) -> None:
    parser.add_argument("--grasps", type=_positive_int, default=300, help="grasps per object (300)")
    parser.add_argument("--out", default="out/demo", help="output folder (default out/demo)")
    parser.add_argument("--seed", type=int, default=0, help="sampling seed (default 0)")
    parser.add_argument(
        "--objects",
        default=None,
        help="comma-separated object names (default: all embedded objects)",
    )
    parser.set_defaults(run=_cmd_demo)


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

    from vacgrasp_jax.files import write_json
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
    write_json(out / "results.json", summary)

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

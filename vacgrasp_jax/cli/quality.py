"""`vacgrasp quality`, `objects`, `show-grasp` and `demo`: one grasp, the embedded objects, a
picture, and the main job."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from vacgrasp_jax.cli._common import (
    EXIT_RUNTIME,
    PROG,
    CliError,
    _add_pose,
    _format_result,
    _object_names,
    _pose_args,
    _positive_int,
    _progress,
    _resolve_mesh,
    _table,
    _writable_dir,
    _writable_file,
)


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
    from vacgrasp_jax.demo import result_record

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
        **result_record(result),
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


def _cmd_demo(args: argparse.Namespace) -> int:
    from vacgrasp_jax.demo import CONE_DEG, run_demo

    names = _object_names(args.objects)
    out = _writable_dir(Path(args.out), "--out")
    summary = run_demo(
        names, args.grasps, args.seed, out, progress=lambda line: _progress(f"{PROG} {line}")
    )
    records = summary["objects"]
    print(
        f"vacgrasp demo: {args.grasps} grasps per object, approach cone {CONE_DEG:g}°, "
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
        f"total {summary['total_s']:.1f} s (of which JIT compile {compile_total:.1f} s{cached}); "
        f"results in {out / 'results.json'}"
    )
    return 0

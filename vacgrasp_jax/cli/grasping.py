"""`vacgrasp scene`, `plan` and `benchmark`: clutter scenes, depth in and grasps out, and the
clutter-removal benchmark."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

from vacgrasp_jax.cli._common import (
    EXIT_RUNTIME,
    PROG,
    CliError,
    _config,
    _experiment_arguments,
    _finite,
    _nonnegative_int,
    _output_folder,
    _positive_int,
    _progress,
    _writable_dir,
    _writable_file,
)

# The frame `vacgrasp plan` reports in (planning.plan_grasps without a camera pose).
PLAN_FRAME = (
    "camera frame (OpenCV): x right and y down in the image, z along the viewing axis, away "
    "from the camera; metres"
)


def add_scene(parser: argparse.ArgumentParser, common: argparse.ArgumentParser) -> None:
    actions = parser.add_subparsers(dest="scene_command", metavar="ACTION", required=True)
    make = actions.add_parser("make", parents=[common], help="make a settled clutter scene (JSON)")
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
    show = actions.add_parser(
        "show", parents=[common], help="picture of a scene from the top and the side (PNG)"
    )
    show.add_argument("scene", metavar="SCENE", help="scene file (from `vacgrasp scene make`)")
    show.add_argument(
        "--objects", default=None, metavar="FOLDER",
        help="mesh folder (default: the one recorded in the scene)",
    )  # fmt: skip
    show.add_argument("--out", default="scene.png", help="PNG file (default scene.png)")
    show.set_defaults(run=_cmd_scene_show)


def add_plan(parser: argparse.ArgumentParser, common: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--depth", required=True, metavar="IMAGE",
        help="depth image: a 16-bit PNG in millimetres or a .npy in metres (0 = no return)",
    )  # fmt: skip
    parser.add_argument(
        "--intrinsics", nargs=4, type=float, required=True, metavar=("FX", "FY", "CX", "CY"),
        help="pinhole intrinsics of the depth image [pixels]",
    )  # fmt: skip
    parser.add_argument(
        "--model", default="gacnn", metavar="NAME_OR_RUN_DIR",
        help="a trained run folder (`vacgrasp train --out`), or a bundled model name (default gacnn)",
    )  # fmt: skip
    modes = parser.add_mutually_exclusive_group()
    modes.add_argument(
        "--se2", dest="mode", action="store_const", const="se2",
        help="approach along the camera's viewing axis (top-down; the default)",
    )  # fmt: skip
    modes.add_argument(
        "--se3", dest="mode", action="store_const", const="se3",
        help="approach against the mean surface normal within the pad's radius",
    )  # fmt: skip
    parser.set_defaults(mode="se2")
    parser.add_argument(
        "--candidates", type=_positive_int, default=256, metavar="N",
        help="candidate contact points drawn from the image (256)",
    )  # fmt: skip
    parser.add_argument("--seed", type=int, default=0, help="seed of the candidate draw (0)")
    parser.add_argument(
        "--max-depth", type=float, default=None, metavar="M",
        help="draw candidates only where the depth is at most M metres (e.g. above the table)",
    )  # fmt: skip
    parser.add_argument("--out", required=True, help="output folder: grasps.json and plan.png")
    parser.set_defaults(run=_cmd_plan)


def add_benchmark(parser: argparse.ArgumentParser, common: argparse.ArgumentParser) -> None:
    _experiment_arguments(
        parser,
        config="benchmark TOML (experiments/benchmark_levels.toml)",
        out="results folder (resumed when it exists)",
        json_help="print the summary as JSON",
    )
    parser.add_argument("--backend", choices=("local", "ray", "serial"), default="local",
                        help="rounds in this process or on Ray workers (serial: old name of local)")  # fmt: skip
    parser.add_argument("--workers", type=_positive_int, default=2, help="Ray workers (default 2)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument(
        "--video", type=_positive_int, default=0, metavar="N",
        help="also write the first N rounds as videos (videos/…/L{level}-{k}.gif): the static "
        "and wrist views with the candidates and the target, and the gripper in the scene",
    )  # fmt: skip
    parser.set_defaults(run=_cmd_benchmark)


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
    from vacgrasp_jax.grasping.scenes import SceneConfig, make_scene, save_scene

    folder = _objects_folder(args.objects)
    out = _writable_file(Path(args.out), "--out")
    lo, hi = (_finite(x, "--scale") for x in args.scale)
    table = _finite(args.table_size, "--table-size")
    if not table > 0:
        raise CliError(f"--table-size must be > 0, got {table}")
    config = SceneConfig(
        n_objects=args.count, scale=(lo, hi), pieces=args.pieces,
        physics=PhysicsConfig(table_size=table),
    )  # fmt: skip
    start = time.perf_counter()
    try:
        scene = make_scene(
            args.level, args.seed, objects=None if folder is None else args.objects,
            config=config, progress=None if args.quiet else _progress,
        )  # fmt: skip
    except PhysicsError as error:  # a failure while computing, not bad input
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
    from vacgrasp_jax.grasping.scenes import load_scene, scene_library

    out = _writable_file(Path(args.out), "--out")
    folder = _objects_folder(args.objects)
    scene = load_scene(args.scene)
    library = scene_library(scene, None if folder is None else args.objects)
    from vacgrasp_jax.viz import plot_scene

    plot_scene(scene, library, path=out)
    print(out)
    return 0


def _cmd_benchmark(args: argparse.Namespace) -> int:
    from vacgrasp_jax.grasping.benchmark import (
        load_benchmark_config,
        run_benchmark,
    )

    if args.backend == "serial":
        print(
            f"{PROG}: warning: --backend serial is deprecated; use --backend local", file=sys.stderr
        )
        args.backend = "local"
    config = _config(load_benchmark_config, args)
    out = _output_folder(args.out)
    if args.video:
        from vacgrasp_jax.grasping.video import headless_gl

        headless_gl()  # before MuJoCo is first imported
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
            progress=None if args.quiet else _progress, videos=args.video,
        )  # fmt: skip
    except PermissionError as error:
        raise CliError(f"{out}: cannot write: {error.strerror}") from None
    finally:
        for b in bars:
            b.close()
    if args.json:
        print(json.dumps(summary))
    else:
        print((out / "table.md").read_text(), end="")
        written = ["table.csv", "table.md", "attempts.jsonl", "pictures/"]
        written += [name for name in ("levels.png", "motion.png", "motion.md")
                    if (out / name).exists()]  # fmt: skip
        written += ["videos/"] if args.video else []
        print(f"{out}: {summary['rounds']} rounds; {', '.join(written)}")
    return 0


def _cmd_plan(args: argparse.Namespace) -> int:
    from vacgrasp_jax.grasping.planning import plan_grasps, read_depth_image
    from vacgrasp_jax.learn.checkpoint import CheckpointError, load_model

    fx, fy, cx, cy = (_finite(v, "--intrinsics") for v in args.intrinsics)
    if fx <= 0 or fy <= 0:
        raise CliError(f"--intrinsics: focal lengths must be positive, got fx={fx:g}, fy={fy:g}")
    if args.max_depth is not None and not (math.isfinite(args.max_depth) and args.max_depth > 0):
        raise CliError(f"--max-depth must be a positive number of metres, got {args.max_depth}")
    depth = read_depth_image(args.depth)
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
    from vacgrasp_jax.files import write_json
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
    write_json(out / "grasps.json", report)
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

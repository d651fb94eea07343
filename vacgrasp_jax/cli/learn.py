"""`vacgrasp train`, `models`, `evaluate` and `export`: the networks."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from vacgrasp_jax.cli._common import (
    EXIT_RUNTIME,
    CliError,
    _config,
    _experiment_arguments,
    _nonnegative_int,
    _positive_int,
    _progress,
    _writable_dir,
    _writable_file,
)


def add_train(parser: argparse.ArgumentParser, common: argparse.ArgumentParser) -> None:
    _experiment_arguments(
        parser,
        config="training experiment TOML (see experiments/)",
        out="run folder (resumed when it holds checkpoints)",
        json_help="print the results as JSON",
    )
    parser.add_argument("--restart", action="store_true", help="do not resume; start over")
    parser.set_defaults(run=_cmd_train)


def add_models(parser: argparse.ArgumentParser, common: argparse.ArgumentParser) -> None:
    parser.add_argument("presets", nargs="*", help="presets to describe (default: all)")
    parser.set_defaults(run=_cmd_models)


def add_evaluate(parser: argparse.ArgumentParser, common: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--run",
        dest="runs",
        action="append",
        required=True,
        metavar="NAME=FOLDER",
        help="a trained network's run folder (repeatable)",
    )
    parser.add_argument("--data", required=True, help="dataset folder (its test split is used)")
    parser.add_argument("--out", required=True, help="report folder (JSON + PNG)")
    parser.add_argument("--noise", default="0.002,0.004,0.008", help="camera noise levels σ_C [m]")
    parser.add_argument("--max-grasps", type=int, default=2400, help="test grasps used (0: all)")
    parser.add_argument("--map-object", default=None, help="object of the 2-D quality map")
    parser.add_argument("--map-grid", type=_positive_int, default=32, help="quality-map grid size")
    parser.add_argument("--latency-batches", default="1,256,4096", help="batch sizes timed")
    parser.add_argument("--which", choices=("best", "latest"), default="best", help="checkpoint")
    parser.add_argument("--seed", type=int, default=0, help="seed of the map's camera noise")
    parser.set_defaults(run=_cmd_evaluate)


def add_export(parser: argparse.ArgumentParser, common: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--model",
        required=True,
        help="a shipped model (gacnn, cnn) or a run folder of a trained network",
    )
    parser.add_argument("--onnx", required=True, metavar="FILE", help="ONNX file to write")
    parser.add_argument("--which", choices=("best", "latest"), default="best", help="checkpoint")
    parser.add_argument(
        "--check",
        type=_nonnegative_int,
        default=32,
        metavar="N",
        help="compare ONNX Runtime with JAX on N synthetic patches (default 32; 0: skip)",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(run=_cmd_export)


def _cmd_train(args: argparse.Namespace) -> int:
    from vacgrasp_jax.learn.experiment import load_experiment, run_experiment

    experiment = _config(load_experiment, args)
    out = _writable_dir(Path(args.out), "run folder")
    results = run_experiment(experiment, out, resume=not args.restart, progress=_progress)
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
    report = evaluate_runs(
        runs, args.data, out, noise_levels=noise,
        max_grasps=None if args.max_grasps <= 0 else args.max_grasps,
        map_object=args.map_object, map_grid=args.map_grid, latency_batches=batches,
        which=args.which, seed=args.seed,
    )  # fmt: skip
    print(json.dumps(report["summary"], indent=2, default=float))
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from vacgrasp_jax.learn.checkpoint import load_model
    from vacgrasp_jax.learn.export import (
        EXTRA_HINT,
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
    except ImportError:
        raise CliError(f"--check needs onnxruntime (--check 0 skips it): {EXTRA_HINT}") from None
    path = _writable_file(Path(args.onnx), "--onnx")
    predictor = load_model(args.model, which=args.which)
    export_onnx(predictor, path)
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

"""`vacgrasp synthesize` and `synthesize-clutter`: labelled datasets, of single objects and of
clutter as the benchmark sees it."""

from __future__ import annotations

import argparse
import json

from vacgrasp_jax.cli._common import (
    CliError,
    _config,
    _experiment_arguments,
    _output_folder,
    _positive_int,
    _progress,
)


def add_synthesize(parser: argparse.ArgumentParser, common: argparse.ArgumentParser) -> None:
    _experiment_arguments(
        parser,
        config="experiment TOML (see experiments/)",
        out="dataset folder (resumed when it exists)",
        json_help="print the totals as JSON",
    )
    parser.add_argument(
        "--backend",
        choices=("local", "ray"),
        default="local",
        help="local devices or a Ray cluster",
    )
    parser.add_argument("--workers", type=_positive_int, default=2, help="Ray workers (default 2)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(run=_cmd_synthesize)


def add_synthesize_clutter(
    parser: argparse.ArgumentParser, common: argparse.ArgumentParser
) -> None:
    _experiment_arguments(
        parser,
        config="TOML (experiments/clutter_ycb_bench.toml)",
        out="dataset folder (resumed when it exists)",
        json_help="print the totals as JSON",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress lines")
    parser.set_defaults(run=_cmd_synthesize_clutter)


def _cmd_synthesize(args: argparse.Namespace) -> int:
    from vacgrasp_jax.data.config import load_config
    from vacgrasp_jax.data.synthesis import synthesize

    config = _config(load_config, args)
    out = _output_folder(args.out)
    try:
        # Announces the size on disk, then the projected time; refuses a run its disk cannot hold.
        totals = synthesize(
            config, out, backend=args.backend, workers=args.workers, quiet=args.quiet,
            progress=_progress,
        )  # fmt: skip
    except ValueError as error:  # a DatasetError or MeshError too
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
    from vacgrasp_jax.grasping.clutter_data import load_clutter_config, synthesize_clutter
    from vacgrasp_jax.types import Q_MIN  # the writer's default cut

    config = _config(load_clutter_config, args)
    out = _output_folder(args.out)
    try:
        totals = synthesize_clutter(config, out, progress=None if args.quiet else _progress)
    except PermissionError as error:
        raise CliError(f"{out}: cannot write: {error.strerror}") from None
    if args.json:
        print(json.dumps(totals))
    else:
        print(
            f"{out}: {totals['grasps']} grasps in {totals['units']} views ({totals['kept']} with "
            f"q > {Q_MIN}), {totals['bytes'] / 1e6:.1f} MB; {totals['computed_views']} views "
            f"computed in {totals['seconds']:.1f} s"
        )
    return 0

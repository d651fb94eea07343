"""`vacgrasp design`: the best cup radii for an object set, by gradient."""

from __future__ import annotations

import argparse
from pathlib import Path

from vacgrasp_jax.cli._common import CliError, _config, _experiment_arguments


def add_design(parser: argparse.ArgumentParser, common: argparse.ArgumentParser) -> None:
    _experiment_arguments(
        parser, config="design experiment TOML (experiments/design_cup.toml)", out="output folder"
    )
    parser.set_defaults(run=_cmd_design)


def _cmd_design(args: argparse.Namespace) -> int:
    from vacgrasp_jax.data.design_study import load_design_config, run_design

    config = _config(load_design_config, args)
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

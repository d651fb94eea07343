"""The `vacgrasp` command line: thin wrappers over the library, one module per group of commands.

`COMMANDS` is the table of commands: each names the module that builds its arguments and runs
it, imported only when that command runs (as pip does), so `vacgrasp --help` and a command's
start import nothing the command does not use.

Every failure ends as one line `vacgrasp: error: …` on stderr: exit code 2 for bad input
(arguments, mesh files, object names, configs, output folders, and any `VacgraspError` the
library raises), 1 for failures while computing, 130 on Ctrl-C.
"""

from __future__ import annotations

import argparse
import importlib
import warnings
from collections.abc import Sequence

from vacgrasp_jax.cli._common import (
    EXIT_INTERRUPT,
    EXIT_RUNTIME,
    EXIT_USAGE,
    PROG,
    CliError,
    _error,
    _Parser,
    _show_warning,
)
from vacgrasp_jax.errors import VacgraspError

__all__ = ["COMMANDS", "CliError", "build_parser", "main"]

# command: (module in vacgrasp_jax.cli, one line of help). The module's `add_<command>` (dashes as
# underscores) adds the command's arguments and sets its `run`.
COMMANDS: dict[str, tuple[str, str]] = {
    "quality": ("quality", "grasp quality of one grasp on a mesh"),
    "objects": ("quality", "list the embedded objects"),
    "show-grasp": ("quality", "save a picture of one grasp (GCS, like Fig. 5)"),
    "demo": ("quality", "score random grasps on every embedded object"),
    "synthesize": ("synthesize", "synthesise a labelled dataset of depth patches from a config"),
    "synthesize-clutter": (
        "synthesize",
        "synthesise labelled candidates in clutter scenes, as the benchmark sees them",
    ),
    "train": ("learn", "train the GA-CNN and the CNN (from a dataset, or synthesising as it goes)"),
    "models": ("learn", "parameter and layer counts of the GA-CNN and CNN presets"),
    "evaluate": (
        "learn",
        "evaluate trained networks on a dataset's held-out objects (report folder)",
    ),
    "export": ("learn", "write a trained network as ONNX, to run without JAX (the onnx extra)"),
    "scene": ("grasping", "clutter scenes of Level 1–9 (make, show)"),
    "plan": ("grasping", "rank vacuum grasps on a depth image with a trained network"),
    "benchmark": ("grasping", "the clutter-removal benchmark (paper Table II) in simulation"),
    "design": ("design", "best cup radii for an object set by gradient"),
}
_NO_CACHE = "do not use JAX's persistent compile cache (also: VACGRASP_CACHE=off)"


def _top_parser() -> argparse.ArgumentParser:
    """`vacgrasp [--no-cache] COMMAND …`: the command's own arguments are parsed after it is known."""
    listing = "\n".join(f"  {name:<20}{text}" for name, (_, text) in COMMANDS.items())
    parser = _Parser(
        prog=PROG,
        description="Grasp quality of a soft vacuum gripper (JAX).",
        epilog=f"commands:\n{listing}\n\n`{PROG} COMMAND --help` shows a command's options.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--no-cache", action="store_true", help=_NO_CACHE)
    parser.add_argument("command", metavar="COMMAND", choices=list(COMMANDS), help="see below")
    parser.add_argument("arguments", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    return parser


def build_parser(command: str) -> argparse.ArgumentParser:
    """The argument parser of one command (usage errors raise `CliError`); imports its module."""
    module_name, text = COMMANDS[command]
    module = importlib.import_module(f"vacgrasp_jax.cli.{module_name}")
    # Also accepted after the command; SUPPRESS keeps the command's parser from resetting it.
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "--no-cache", action="store_true", default=argparse.SUPPRESS, help=_NO_CACHE
    )
    parser = _Parser(prog=f"{PROG} {command}", description=text, parents=[common])
    getattr(module, "add_" + command.replace("-", "_"))(parser, common)
    return parser


def _parse(argv: Sequence[str]) -> argparse.Namespace:
    top = _top_parser().parse_args(argv)
    args = build_parser(top.command).parse_args(top.arguments)
    args.command = top.command
    args.no_cache = top.no_cache or getattr(args, "no_cache", False)
    return args


def main(argv: Sequence[str] | None = None) -> int:
    """Run `vacgrasp` with `argv` (default sys.argv[1:]); returns the exit status.

    JAX's persistent compile cache is on (`vacgrasp_jax.cache`) unless `--no-cache` or
    `VACGRASP_CACHE=off`.
    """
    import sys

    try:
        with warnings.catch_warnings():
            warnings.showwarning = _show_warning
            args = _parse(sys.argv[1:] if argv is None else list(argv))
            if not args.no_cache:
                from vacgrasp_jax.cache import enable_compilation_cache

                enable_compilation_cache()
            return args.run(args)
    except CliError as error:
        _error(error)
        return error.code
    except VacgraspError as error:  # bad input, found by the library: its one line
        _error(error)
        return EXIT_USAGE
    except SystemExit as exit_:  # --help / --version from argparse
        return exit_.code if isinstance(exit_.code, int) else 0
    except KeyboardInterrupt:
        _error("interrupted")
        return EXIT_INTERRUPT
    except Exception as error:  # noqa: BLE001 — the CLI promises one line, never a traceback
        _error(f"{type(error).__name__}: {error}")
        return EXIT_RUNTIME

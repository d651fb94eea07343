"""What every command shares: the one-line error contract, argument types, input checks, the
`--config/--set/--out/--json` skeleton of the experiment commands, and result formatting."""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

PROG = "vacgrasp"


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


def _resolve_mesh(spec: str, units: str):
    """`Mesh` and a description for MESH: an existing file path, else an embedded object name."""
    from vacgrasp_jax.world.meshes import load_mesh
    from vacgrasp_jax.world.objects import OBJECT_NAMES, embedded_mesh

    path = Path(spec)
    if path.exists():
        if path.is_dir():
            raise CliError(f"{spec}: is a folder, not a mesh file")
        try:
            mesh = load_mesh(path, units=units)  # a MeshError is reported by `main`
        except OSError as error:
            raise CliError(f"{spec}: cannot read ({error.strerror or error})") from None
        return mesh, f"{spec} (file, units {units})"
    if spec in OBJECT_NAMES:
        if units != "m":
            raise CliError(
                f"--units does not apply to the embedded object {spec!r} (it is in metres)"
            )
        return embedded_mesh(spec)[1], f"{spec} (embedded object)"
    looks_like_path = any(sep in spec for sep in ("/", os.sep)) or Path(spec).suffix != ""
    if looks_like_path:
        raise CliError(f"{spec}: file not found")
    raise CliError(
        f"{spec!r} is neither a mesh file nor an embedded object; known objects: "
        f"{', '.join(OBJECT_NAMES)}"
    )


def _writable_dir(path: Path, what: str) -> Path:
    """Create `path` (and parents) if needed and check that files can be written in it."""
    from vacgrasp_jax.files import FolderError, writable_folder

    try:
        return writable_folder(path)
    except FolderError as error:
        raise CliError(f"{what} {error}") from None


def _config(loader, args: argparse.Namespace):
    """`loader(args.config, args.set)`, its errors as one line (a `ConfigError` is one already)."""
    try:
        return loader(args.config, args.set)
    except OSError as error:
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


def _experiment_arguments(
    parser: argparse.ArgumentParser, config: str, out: str, json_help: str | None = None
) -> None:
    """`--config FILE`, `--set KEY=VALUE` (repeatable), `--out FOLDER` and, with `json_help`,
    `--json`: the skeleton of every command that runs an experiment config."""
    parser.add_argument("--config", required=True, help=config)
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config value, e.g. --set seed=1 (repeatable)",
    )
    parser.add_argument("--out", required=True, help=out)
    if json_help is not None:
        parser.add_argument("--json", action="store_true", help=json_help)


# ---------------------------------------------------------------------------------------------------
# Result formatting.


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

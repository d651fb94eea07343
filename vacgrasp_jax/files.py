"""Files on the ground floor: folders checked for writing, atomic writes, and JSON as every layer
writes it (`write_json`; datasets' manifests and experiments in one canonical form,
`canonical_json`)."""

from __future__ import annotations

import contextlib
import json
import math
import os
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from vacgrasp_jax.errors import VacgraspError

__all__ = [
    "FolderError",
    "atomic_write_bytes",
    "canonical_json",
    "json_safe",
    "remove_temp_files",
    "writable_folder",
    "write_json",
]

# Suffix of the temporary files `atomic_write_bytes` writes beside their target.
TMP_SUFFIX = ".tmp"


class FolderError(VacgraspError, ValueError):
    """A folder that is a file, or cannot be created or written."""


def _fsync_dir(path: Path) -> None:
    # Make a rename durable; not possible (or needed) everywhere.
    with contextlib.suppress(OSError, AttributeError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def writable_folder(path: str | Path) -> Path:
    """Create the folder `path` (and parents) if needed and check that files can be written in it.

    Raises:
      FolderError: `path` is a file, or the folder cannot be created or written.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise FolderError(f"{path}: exists and is not a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
        # os.access is unreliable (root, ACLs, read-only mounts): try to write for real.
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as error:
        raise FolderError(f"{path}: not writable ({error.strerror or error})") from None
    return path


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write `data` to `path` so that readers (and a crash) see the old file or the new, never a part.

    The data go to `.<name>.<random>.tmp` in the same folder, are fsynced, and replace `path`
    with `os.replace`; the folder is fsynced after.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=TMP_SUFFIX)
    try:
        with os.fdopen(fd, "wb") as file:
            file.write(data)
            file.flush()
            os.fsync(file.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    _fsync_dir(path.parent)


def remove_temp_files(folder: Path) -> None:
    """Delete what interrupted `atomic_write_bytes` calls left in `folder`."""
    if not folder.is_dir():
        return
    for entry in folder.iterdir():
        if entry.name.startswith(".") and entry.name.endswith(TMP_SUFFIX) and entry.is_file():
            with contextlib.suppress(OSError):
                entry.unlink()


def json_safe(value: Any) -> Any:
    """JSON data from nested mappings and sequences of NumPy scalars and arrays, paths and numbers;
    NaN and infinities become None (JSON has neither)."""
    if isinstance(value, Mapping):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Path):
        return str(value)
    return value


def write_json(path: str | Path, data: Any, *, sort_keys: bool = False) -> None:
    """Write `data` (through `json_safe`) to `path` atomically, indented, creating its folder."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(json_safe(data), indent=2, sort_keys=sort_keys) + "\n"
    atomic_write_bytes(path, text.encode())


def canonical_json(value: Any) -> bytes:
    """The one byte form of JSON data that files compared by their bytes use (sorted keys, ASCII,
    no NaN)."""
    return (
        json.dumps(value, sort_keys=True, indent=1, ensure_ascii=True, allow_nan=False) + "\n"
    ).encode()

"""JAX's persistent compilation cache in a user cache folder: compile once per machine.

A fresh process compiles every program again (the demo spends ~20 s doing so on 2 CPU cores, a
synthesis run about as long before its first unit). With the cache on, XLA's executables are saved to
disk and the next process loads them instead; tracing and lowering still run in every process.

Nothing here runs at import: the library never changes JAX's global config by itself. The
`vacgrasp` command line calls `enable_compilation_cache()` at start (off with `--no-cache` or
`VACGRASP_CACHE=off`); library users call it themselves.

Folder: `$VACGRASP_CACHE_DIR`, else `$XDG_CACHE_HOME/vacgrasp_jax/jax`, else
`~/.cache/vacgrasp_jax/jax`. JAX keys entries on the program, the jax/jaxlib version, the backend
and the compile flags, so one folder serves every version and device; it is not pruned (delete it
to reclaim the space). Like any JAX compilation cache it is trusted code: do not point it at a
folder that others can write.
"""

from __future__ import annotations

import os
import tempfile
import warnings
from pathlib import Path

__all__ = [
    "CACHE_DIR_ENV",
    "CACHE_SWITCH_ENV",
    "cache_switched_off",
    "default_cache_dir",
    "enable_compilation_cache",
]

CACHE_DIR_ENV = "VACGRASP_CACHE_DIR"
CACHE_SWITCH_ENV = "VACGRASP_CACHE"
_OFF = ("0", "off", "false", "no")
# Folders already warned about as unwritable (one warning per folder and process).
_warned: set[str] = set()


def default_cache_dir() -> Path:
    """`$VACGRASP_CACHE_DIR`, else `$XDG_CACHE_HOME/vacgrasp_jax/jax`, else `~/.cache/vacgrasp_jax/jax`."""
    if os.environ.get(CACHE_DIR_ENV):
        return Path(os.environ[CACHE_DIR_ENV]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base).expanduser() / "vacgrasp_jax" / "jax"


def cache_switched_off() -> bool:
    """`VACGRASP_CACHE` is one of 0, off, false, no (any case)."""
    return os.environ.get(CACHE_SWITCH_ENV, "").strip().lower() in _OFF


def enable_compilation_cache(path: str | os.PathLike | None = None) -> Path | None:
    """Save compiled XLA programs to `path` and load them from there in later processes.

    Sets `jax_compilation_cache_dir`, and caches every program whatever its compile time or size
    (`jax_persistent_cache_min_compile_time_secs = 0`,
    `jax_persistent_cache_min_entry_size_bytes = -1`: JAX's defaults skip programs that compile in
    under a second, most of ours on a fast machine). Call it before the first compile: JAX opens
    its cache once per process.

    Args:
      path: the cache folder (created if needed); default `default_cache_dir()`.
    Returns:
      the folder, or None when `VACGRASP_CACHE=off` (nothing is set) or when the folder cannot be
      created or written (warns once per folder; JAX then compiles as without a cache).
    """
    if cache_switched_off():
        return None
    folder = Path(path).expanduser() if path is not None else default_cache_dir()
    try:
        folder.mkdir(parents=True, exist_ok=True)
        # os.access is unreliable (root, ACLs, read-only mounts): try to write for real.
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as error:
        if str(folder) not in _warned:
            _warned.add(str(folder))
            warnings.warn(
                f"compile cache {folder}: not writable ({error.strerror or error}); compiling "
                f"without it (set {CACHE_DIR_ENV} to another folder, or {CACHE_SWITCH_ENV}=off)",
                RuntimeWarning,
                stacklevel=2,
            )
        return None
    import jax

    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    return folder

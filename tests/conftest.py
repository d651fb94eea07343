"""Shared fixtures: real YCB meshes from the sibling `shared/` folder, when it is there."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

# Compiling is most of the suite's time. XLA CPU's loop emitters compile the kernels in about half
# the time of its default fusion emitters (and run them ~30% slower); results agree to float32
# round-off (|Δq| ≤ 6e-6 over 1,024 YCB grasps). The suite uses them, the library and the
# benchmarks keep XLA's defaults. Not where XLA_FLAGS already chooses the emitters, nor where this
# XLA does not know the flag (an unknown flag aborts): a subprocess tries it first (~1 s).
_LOOP_EMITTERS = "--xla_cpu_use_fusion_emitters=false"


def _compile_faster() -> None:
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_use_fusion_emitters" in flags:
        return
    flags = f"{flags} {_LOOP_EMITTERS}".strip()
    probe = [sys.executable, "-c", "import jax.numpy as jnp; jnp.zeros(1).block_until_ready()"]
    env = {**os.environ, "XLA_FLAGS": flags, "JAX_PLATFORMS": "cpu"}
    if subprocess.run(probe, env=env, capture_output=True, timeout=300).returncode == 0:
        os.environ["XLA_FLAGS"] = flags  # read when JAX starts its backend, after this import


_compile_faster()

import jax  # noqa: E402
import pytest  # noqa: E402

REPO = Path(__file__).resolve().parents[1]

# The CLI tests run `main` in-process, and `main` turns on JAX's persistent compile cache in the
# user's cache folder for the whole process; the suite stays hermetic unless asked
# (VACGRASP_CACHE=on shares the cache). Subprocesses inherit the setting.
os.environ.setdefault("VACGRASP_CACHE", "off")


def shared_meshes_dir() -> Path:
    """`$VACGRASP_MESHES`, else `../shared/meshes` beside the repository."""
    return Path(os.environ.get("VACGRASP_MESHES", REPO.parent / "shared" / "meshes"))


def _mesh_folder(name: str, what: str) -> Path:
    """The shared mesh folder `name`, or a skip that says where it was looked for."""
    path = shared_meshes_dir() / name
    if not path.is_dir():
        pytest.skip(
            f"YCB {what} meshes not found at {path} (set VACGRASP_MESHES to the meshes folder)"
        )
    return path


@pytest.fixture(scope="session")
def ycb_fixture_dir() -> Path:
    return _mesh_folder("ycb-fixture", "fixture")


@pytest.fixture(scope="session")
def ycb_bench_dir() -> Path:
    return _mesh_folder("ycb-bench", "bench")


@pytest.fixture
def x64():
    """float64 for one test, restored afterwards (no module flips global config, DESIGN §2)."""
    previous = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", previous)

"""CPU cores as JAX devices (`devices.use_cpu_cores`) and batched quality spread across them."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vacgrasp_jax.devices import DEVICE_COUNT_FLAG, use_cpu_cores
from vacgrasp_jax.sim.quality import grasp_quality
from vacgrasp_jax.world.objects import default_objects
from vacgrasp_jax.world.sampling import sample_surface_grasps


def test_a_device_count_already_in_xla_flags_is_kept(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", f"--foo {DEVICE_COUNT_FLAG}=3")
    assert use_cpu_cores(2) == 3
    assert os.environ["XLA_FLAGS"] == f"--foo {DEVICE_COUNT_FLAG}=3"


def test_too_late_warns_and_reports_the_devices_there_are():
    jnp.zeros(1).block_until_ready()  # JAX has started (with the suite's own XLA_FLAGS)
    flags = os.environ.get("XLA_FLAGS", "")
    assert DEVICE_COUNT_FLAG not in flags
    count = len(jax.devices("cpu"))
    with pytest.warns(RuntimeWarning, match="already started"):
        assert use_cpu_cores(count + 1) == count
    assert os.environ.get("XLA_FLAGS", "") == flags


CHILD = textwrap.dedent(
    """
    import sys
    import numpy as np
    from vacgrasp_jax.devices import use_cpu_cores
    assert use_cpu_cores(2) == 2
    import jax
    from vacgrasp_jax.sim.quality import grasp_quality
    from vacgrasp_jax.world.objects import default_objects
    assert len(jax.local_devices()) == 2
    with np.load(sys.argv[1]) as data:
        q = grasp_quality(default_objects()["cube"], data["centers"], data["approaches"]).q
    np.save(sys.argv[2], np.asarray(q))
    """
)


@pytest.mark.slow  # ~15 s: a fresh process compiles the kernel once per device
def test_two_cpu_devices_give_the_one_device_bits(tmp_path):
    """64 grasps on two CPU devices (32 each, at once) are the one-device results, bit for bit."""
    mesh = default_objects()["cube"]
    from vacgrasp_jax.world.meshes import to_trimesh

    centers, approaches = sample_surface_grasps(to_trimesh(mesh), 64, seed=4, cone_angle=0.3)
    np.savez(tmp_path / "grasps.npz", centers=centers, approaches=approaches)
    proc = subprocess.run(
        [sys.executable, "-c", CHILD, str(tmp_path / "grasps.npz"), str(tmp_path / "q.npy")],
        env={**os.environ, "JAX_PLATFORMS": "cpu"},
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    # Here: one device, the same 32-grasp program twice.
    halves = [grasp_quality(mesh, centers[i : i + 32], approaches[i : i + 32]).q for i in (0, 32)]
    np.testing.assert_array_equal(np.load(tmp_path / "q.npy"), np.concatenate(halves))

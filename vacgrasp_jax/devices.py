"""CPU cores as JAX devices, so that batched quality uses more than one of them.

XLA does not spread one program evenly over a CPU's cores: the quality kernel kept 1.25–1.85 cores
of a 2-core machine busy, the less the busier the machine. XLA can present the CPU as several
devices instead
(`--xla_force_host_platform_device_count`); `grasp_quality` then splits large batches across them,
one part per device, and they run at once. Each part is the one-device program, so results are
the same bits whatever the device count, but each device compiles its own copy of it (the
persistent compile cache keeps both).

The flag must be set before JAX starts its backends (before the first computation in the
process); `use_cpu_cores` does that, or set `XLA_FLAGS` yourself. Nothing here runs at import.
"""

from __future__ import annotations

import os
import warnings

__all__ = ["DEVICE_COUNT_FLAG", "use_cpu_cores"]

DEVICE_COUNT_FLAG = "--xla_force_host_platform_device_count"


def _backends_started() -> bool:
    from jax._src import xla_bridge

    return bool(xla_bridge.backends_are_initialized())


def use_cpu_cores(n: int | None = None) -> int:
    """Present the CPU to JAX as `n` devices (default: the cores this process may use).

    Call before the first JAX computation of the process. Where `XLA_FLAGS` already sets the
    device count, or JAX has started, nothing changes (the latter warns).

    Returns:
      the number of CPU devices JAX will have (or has).
    """
    if n is None:
        n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    n = max(int(n or 1), 1)
    flags = os.environ.get("XLA_FLAGS", "")
    if DEVICE_COUNT_FLAG in flags:
        value = flags.split(DEVICE_COUNT_FLAG + "=", 1)[-1].split()[0]
        return int(value) if value.isdigit() else 1
    if _backends_started():
        import jax

        count = len(jax.devices("cpu"))
        if count != n:
            warnings.warn(
                f"use_cpu_cores({n}): JAX has already started with {count} CPU device(s); call it "
                "before the first computation",
                RuntimeWarning,
                stacklevel=2,
            )
        return count
    os.environ["XLA_FLAGS"] = f"{flags} {DEVICE_COUNT_FLAG}={n}".strip()
    return n

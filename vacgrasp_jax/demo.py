"""The main job (`vacgrasp demo`): random grasps scored on embedded objects, each object's best
grasp drawn, and what it cost — grasps per second without the compiles, which `CompileClock`
reads from JAX's own events."""

from __future__ import annotations

import dataclasses
import math
import time
import zlib
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

from vacgrasp_jax.files import write_json
from vacgrasp_jax.sim.quality import grasp_quality
from vacgrasp_jax.types import GraspResult, Gripper, Settings
from vacgrasp_jax.viz import plot_grasp
from vacgrasp_jax.world.meshes import nsvr, nsvr_class
from vacgrasp_jax.world.objects import embedded_mesh
from vacgrasp_jax.world.sampling import sample_surface_grasps

__all__ = ["CONE_DEG", "CompileClock", "object_seed", "result_record", "run_demo"]

# Half-angle of the demo's approach cone about the inward normal [deg].
CONE_DEG = 15.0


class CompileClock:
    """Seconds JAX spent tracing, lowering and compiling, from `jax.monitoring` duration events.

    `seconds` sums the `/jax/core/compile/` events: tracing, lowering, and XLA compiling or, for a
    program found in the persistent compile cache, loading it (JAX times both as
    `backend_compile_duration`). Cache hits are counted apart (`cache_hits`, `cache_seconds`), so
    a warm cache does not pass for a fast compiler. The listeners are registered once per process
    (jax.monitoring has no public unregister), and only sum events while a clock is running.
    """

    _registered = False
    _active: list[CompileClock] = []

    def __init__(self):
        self.seconds = 0.0
        self.cache_hits = 0
        self.cache_seconds = 0.0

    @classmethod
    def _duration(cls, event: str, duration: float, **_: Any) -> None:
        for clock in cls._active:
            if event.startswith("/jax/core/compile/"):
                clock.seconds += duration
            elif event == "/jax/compilation_cache/cache_retrieval_time_sec":
                clock.cache_seconds += duration

    @classmethod
    def _event(cls, event: str, **_: Any) -> None:
        if event == "/jax/compilation_cache/cache_hits":
            for clock in cls._active:
                clock.cache_hits += 1

    def __enter__(self) -> CompileClock:
        if not CompileClock._registered:
            import jax.monitoring

            jax.monitoring.register_event_duration_secs_listener(CompileClock._duration)
            jax.monitoring.register_event_listener(CompileClock._event)
            CompileClock._registered = True
        CompileClock._active.append(self)
        return self

    def __exit__(self, *exc) -> None:
        CompileClock._active.remove(self)


def object_seed(seed: int, name: str) -> int:
    """Per-object streams keyed by name: an object's grasps do not depend on which others run."""
    return int(np.random.SeedSequence([seed, zlib.crc32(name.encode())]).generate_state(1)[0])


def result_record(result: GraspResult) -> dict[str, Any]:
    """A `GraspResult` (unbatched) as plain JSON types, SI units (areas in m²)."""
    return {
        "q": float(result.q),
        "feasible": bool(result.feasible),
        "pressure": float(result.pressure),
        "contact_area": float(result.contact_area),
        "vacuum_area": float(result.vacuum_area),
        "n_contact": int(result.n_contact),
        "wrench": [float(x) for x in np.asarray(result.wrench)],
        "violation": float(result.violation),
        "overflow": bool(result.overflow),
    }


def _fields(value) -> dict[str, Any]:
    return {f.name: getattr(value, f.name) for f in dataclasses.fields(value)}


def _one_object(name, n_grasps, seed, out: Path, gripper, settings) -> dict[str, Any]:
    """Score `n_grasps` random grasps on embedded object `name`, draw its best; its record."""
    tm, mesh = embedded_mesh(name)
    centers, approaches = sample_surface_grasps(
        tm, n_grasps, object_seed(seed, name), cone_angle=math.radians(CONE_DEG)
    )
    with CompileClock() as clock:
        t0 = time.perf_counter()
        result = jax.block_until_ready(
            grasp_quality(mesh, centers, approaches, gripper, settings=settings)
        )
        wall = time.perf_counter() - t0
    result = jax.device_get(result)
    run = max(wall - clock.seconds, 1e-9)
    q = np.asarray(result.q)
    best = int(np.argmax(q))
    figure = f"best_{name}.png"
    with CompileClock() as plot_clock:
        t1 = time.perf_counter()
        plot_grasp(
            mesh,
            centers[best],
            approaches[best],
            gripper,
            path=out / figure,
            title=f"{name}: best of {n_grasps} grasps",
            settings=settings,
        )
        plot_s = time.perf_counter() - t1
    value = nsvr(mesh)
    return {
        "name": name,
        "faces": int(np.asarray(mesh.valid).sum()),
        "bucket": mesh.n_faces,
        "nsvr": value,
        "class": nsvr_class(value),
        "best_q": float(q[best]),
        "mean_q": float(q.mean()),
        "feasible_fraction": float(np.mean(result.feasible)),
        "overflow_fraction": float(np.mean(result.overflow)),
        "grasps_per_s": n_grasps / run,
        "run_s": run,
        "compile_s": clock.seconds,
        "plot_s": plot_s,
        "plot_compile_s": plot_clock.seconds,
        "cache_hits": clock.cache_hits + plot_clock.cache_hits,
        "cache_load_s": clock.cache_seconds + plot_clock.cache_seconds,
        "best_grasp": {
            "center": centers[best].tolist(),
            "approach": approaches[best].tolist(),
            **result_record(jax.tree.map(lambda x: x[best], result)),
        },
        "figure": figure,
    }


def run_demo(
    names: Sequence[str],
    n_grasps: int,
    seed: int,
    out: str | Path,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """The demo on the embedded objects `names` (see `world.objects.OBJECT_NAMES`): `n_grasps`
    random grasps each within `CONE_DEG` of the inward normal (seeded per object by
    `object_seed`), scored by one batched `grasp_quality` call, and each object's best grasp
    drawn to `out/best_<name>.png`. Writes `out/results.json` (the returned summary: per object
    the qualities, grasps per second without compiles, compile and plot seconds)."""
    out = Path(out)
    say = progress or (lambda _: None)
    gripper, settings = Gripper(), Settings()
    start = time.perf_counter()
    say(
        f"demo: {len(names)} objects × {n_grasps} grasps (cone {CONE_DEG:g}°, seed {seed}) on "
        f"{jax.devices()[0].platform}; output in {out}"
    )
    records = []
    for index, name in enumerate(names, 1):
        record = _one_object(name, n_grasps, seed, out, gripper, settings)
        records.append(record)
        compile_s, plot_compile_s = record["compile_s"], record["plot_compile_s"]
        compiled = f" (+ compile {compile_s:.1f} s)" if compile_s > 0.05 else ""
        plot_compiled = f" incl. compile {plot_compile_s:.1f} s" if plot_compile_s > 0.05 else ""
        say(
            f"[{index}/{len(names)}] {name}: {n_grasps} grasps in {record['run_s']:.2f} s"
            f"{compiled}, best q {record['best_q']:.3f}, plot {record['plot_s']:.1f} s"
            f"{plot_compiled}"
        )
    summary = {
        "command": "demo",
        "grasps": n_grasps,
        "seed": seed,
        "cone_deg": CONE_DEG,
        "gripper": _fields(gripper),
        "settings": _fields(settings),
        "platform": jax.devices()[0].platform,
        "total_s": time.perf_counter() - start,
        "objects": records,
    }
    write_json(out / "results.json", summary)
    return summary

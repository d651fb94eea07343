"""End-to-end dataset synthesis throughput on the YCB bench meshes, with the split between stages.

    python benchmarks/bench_synthesis.py [--meshes DIR] [--objects N] [--units-per-object K] [--unit-size U]

Runs on whatever JAX device is there (CPU here; on a GPU machine the same command is the GPU
benchmark, sized to finish in a few minutes). One run: first every object's units are computed
once to compile (through the same calls, not timed), then timed end to end — host sampling, camera render + patches,
grasp quality, shard writing — into a temporary dataset, with each stage timed on its own.
Prints grasps/s, the share of each stage and the projected time for one million grasps.
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

from vacgrasp_jax.data.config import config_from_dict, config_to_dict
from vacgrasp_jax.data.dataset import DatasetWriter
from vacgrasp_jax.data.synthesis import (
    Synthesizer,
    _first_visible,
    _key_data,
    _records,
    _sample_unit,
    label_on_host,
    load_objects,
    plan_units,
)

DEFAULT = Path(__file__).resolve().parents[2] / "shared" / "meshes" / "ycb-bench"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--meshes", type=Path, default=DEFAULT)
    parser.add_argument("--objects", type=int, default=8, help="first N meshes by name (0: all)")
    parser.add_argument("--units-per-object", type=int, default=2)
    parser.add_argument("--unit-size", type=int, default=256)
    args = parser.parse_args()
    if not args.meshes.is_dir():
        raise SystemExit(f"bench_synthesis: no meshes at {args.meshes}")
    probe = config_from_dict({"objects": {"source": str(args.meshes)}})
    names = list(load_objects(probe)[0])[: args.objects or None]
    count = len(names) * args.units_per_object * args.unit_size
    config = config_from_dict(
        {
            "objects": {"source": str(args.meshes), "names": names},
            "grasps": {"count": count, "unit_size": args.unit_size},
        }
    )
    meshes, _ = load_objects(config)
    synth = Synthesizer(config, meshes)
    units = plan_units(names, config)
    device = jax.devices()[0]
    print(
        f"jax {jax.__version__} on {device.platform} ({device.device_kind}), {len(names)} meshes, {count} grasps, units of {args.unit_size}"
    )

    stages = {"sample": 0.0, "render+patch": 0.0, "quality": 0.0, "write": 0.0}
    size = args.unit_size
    with tempfile.TemporaryDirectory() as tmp:
        writer = DatasetWriter(
            Path(tmp) / "ds", config_to_dict(config), metadata={"objects": names}
        )
        # The first unit of each object compiles (one program per face bucket) and warms caches,
        # through the very calls that are timed: the timed run starts after the last of them.
        warm = [next(u for u in units if u.object_id == i) for i in range(len(names))]
        for timed, unit in [(False, u) for u in warm] + [(True, u) for u in units]:
            if timed and unit == units[0]:
                start = time.perf_counter()
                stages = dict.fromkeys(stages, 0.0)
            mesh = synth.meshes[unit.object_id]
            t0 = time.perf_counter()
            draw = _sample_unit(
                unit.seed, synth.surface(unit.object_id), config, math.ceil(1.25 * size)
            )
            t1 = time.perf_counter()
            patches, visible, camera_pose, _ = jax.block_until_ready(
                synth._observe(mesh, synth.table, draw["object_pose"], draw["eye"], draw["look"], draw["center"],
                               draw["approach"], draw["roll"], _key_data(unit.seed))
            )  # fmt: skip
            pick = _first_visible(np.asarray(visible), size)
            t2 = time.perf_counter()
            result = jax.block_until_ready(
                label_on_host(mesh, draw["object_pose"], *(draw[k][pick] for k in ("center", "approach", "roll")),
                              gripper=config.gripper, settings=config.settings)
            )  # fmt: skip
            t3 = time.perf_counter()
            records = _records(unit, draw, pick[: unit.size], patches, camera_pose, result)
            if timed:
                writer.write_unit(unit.unit_id, unit.split, records)
            t4 = time.perf_counter()
            for key, dt in zip(stages, (t1 - t0, t2 - t1, t3 - t2, t4 - t3)):
                stages[key] += dt
        total = time.perf_counter() - start
        writer.finish()
    rate = count / total
    print(f"end to end: {count} grasps in {total:.1f} s = {rate:.1f} grasps/s")
    for key, dt in stages.items():
        print(f"  {key:13s} {dt:7.1f} s  {dt / total:6.1%}  {dt / count * 1e3:7.3f} ms/grasp")
    print(f"projected for 1M grasps: {1e6 / rate / 3600:.2f} h ({1e6 / rate / 60:.0f} min)")


if __name__ == "__main__":
    main()

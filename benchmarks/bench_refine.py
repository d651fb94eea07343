"""Random best-of-N vs gradient refinement of the top k vs a Dex-Net-style CEM, at equal compute.

    python benchmarks/bench_refine.py [--meshes DIR] [--objects N] [--trials T] [--budget E]
                                      [--top-k K] [--out docs/bench_refine.png]

Every method gets, per trial (an object and a seed), the same budget of E quality evaluations,
a gradient evaluation counted as the measured cost of one `value_and_grad` step relative to one
forward evaluation (measured in this run, on the same batch shapes), so the budgets are also
roughly equal in wall time; the wall time each method used is reported beside.

  random   E grasps sampled as synthesis samples them (area-weighted surface point, approach
           uniform in the 30° cone about the inward face normal); the best q.
  refine   E/2 random grasps, then the top K refined by `refine_grasps` (Adam, the same 30° cone
           about the surface normal) for as many steps as the other half of the budget pays for;
           the best q of the sample and the refined grasps.
  cem      the cross-entropy method as Dex-Net samples grasps: 4 rounds of E/4; round 1 random,
           then the top 25% (elites) are refitted as a Gaussian mixture (one component per elite,
           the elites' spread as covariance, shrinking by half per round) and resampled; centres
           are put back on the surface (nearest surface point, trimesh) and approaches into the
           30° cone about that face's inward normal; the best q seen.

The q reached is each method's best grasp re-evaluated (same kernel and settings), outside the
timed region. Reported: median, 90th percentile and mean of the q reached
over all (object, trial) pairs, the share of trials where refine beats random, and seconds per
trial. All meshes share one `Settings` (the largest list sizes of the set) so that one forward
and one gradient program serve every mesh.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import jax.numpy as jnp  # noqa: E402

from vacgrasp_jax import Gripper, Settings, load_folder, to_trimesh  # noqa: E402
from vacgrasp_jax.sim.budget import measured  # noqa: E402
from vacgrasp_jax.sim.refine import evaluate_grasps, refine_grasps  # noqa: E402
from vacgrasp_jax.world.sampling import cone_directions, sample_surface_grasps  # noqa: E402

DEFAULT = ROOT.parent / "shared" / "meshes" / "ycb-bench"
CONE = math.radians(30.0)


def shared_settings(meshes) -> Settings:
    budgets = np.array([m.budget for m in meshes if m.budget is not None])
    top = budgets.max(axis=0) if len(budgets) else (None, None, None)
    return Settings(
        max_clusters=int(top[0]), max_crossings=int(top[1]), max_samples=int(top[2])
    ).for_mesh(meshes[0])


def forward(mesh, centers, approaches, settings):
    sq, _ = evaluate_grasps(
        mesh,
        jnp.asarray(centers, jnp.float32),
        jnp.asarray(approaches, jnp.float32),
        Gripper(),
        settings,
        CONE,
    )
    return np.asarray(sq.q)


def on_surface(tm, points, directions, fallback_points, rng):
    """Points cast onto the surface along their directions (Embree, first hit from 5 cm before
    the point), and directions put into the 30° cone about the hit face's inward normal; a ray
    that misses keeps the elite's point it was drawn from."""
    d = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    origins = points - 0.05 * d
    locations, index_ray, index_tri = tm.ray.intersects_location(origins, d, multiple_hits=False)
    out_c = np.array(fallback_points, dtype=float)
    face = np.full(len(points), -1)
    out_c[index_ray] = locations
    face[index_ray] = index_tri
    inward = np.where(face[:, None] >= 0, -tm.face_normals[np.maximum(face, 0)], d)
    cos = np.sum(d * inward, 1)
    out = cos < math.cos(CONE)
    if np.any(out):
        tangent = d[out] - cos[out, None] * inward[out]
        norm = np.linalg.norm(tangent, axis=1, keepdims=True)
        tangent = np.where(
            norm > 1e-9,
            tangent / np.maximum(norm, 1e-12),
            cone_directions(inward[out], CONE, rng) - inward[out],
        )
        tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)
        d[out] = math.cos(CONE) * inward[out] + math.sin(CONE) * tangent
    return out_c, d


def cem(mesh, tm, seed, budget, settings, rounds=4):
    rng = np.random.default_rng(seed + 7919)
    per = budget // rounds
    c, d = sample_surface_grasps(tm, per, seed, CONE)
    best_q, best = -1.0, None
    spread_c, spread_d = None, None
    for r in range(rounds):
        q = forward(mesh, c, d, settings)
        i = int(np.argmax(q))
        if q[i] > best_q:
            best_q, best = float(q[i]), (c[i], d[i])
        if r == rounds - 1:
            break
        elite = np.argsort(-q)[: max(per // 4, 1)]
        ec, ed = c[elite], d[elite]
        if spread_c is None:
            spread_c = ec.std(0) + 1e-3
            spread_d = ed.std(0) + 1e-2
        else:
            spread_c, spread_d = spread_c * 0.5, spread_d * 0.5
        pick = rng.integers(0, len(elite), per)
        nc = ec[pick] + rng.normal(size=(per, 3)) * spread_c
        nd = ed[pick] + rng.normal(size=(per, 3)) * spread_d
        c, d = on_surface(tm, nc, nd, ec[pick], rng)
    return best


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--meshes", type=Path, default=DEFAULT)
    parser.add_argument("--objects", type=int, default=35)
    parser.add_argument("--trials", type=int, default=3)
    parser.add_argument("--budget", type=int, default=64)
    parser.add_argument("--top-k", type=int, default=4)
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "bench_refine.png")
    args = parser.parse_args(argv)
    if not args.meshes.is_dir():
        print(f"bench_refine: no meshes at {args.meshes}", file=sys.stderr)
        return 2
    meshes = {n: measured(m) for n, m in load_folder(args.meshes).items()}
    names = sorted(meshes)[: args.objects]
    settings = shared_settings([meshes[n] for n in names])
    print(
        f"{len(names)} objects, {args.trials} trials each, budget {args.budget} evaluations; "
        f"settings {settings.max_clusters}/{settings.max_crossings}/{settings.max_samples}"
    )
    e, k = args.budget, args.top_k

    # Cost of a gradient step relative to a forward evaluation, on the shapes used below.
    mesh0, tm0 = meshes[names[0]], to_trimesh(meshes[names[0]])
    c, d = sample_surface_grasps(tm0, e, 0, CONE)
    forward(mesh0, c, d, settings)  # compile
    forward(mesh0, c[: e // 2], d[: e // 2], settings)
    refine_grasps(mesh0, c[:k], d[:k], steps=1, settings=settings, cone_angle=CONE)
    t = time.perf_counter()
    for _ in range(3):
        forward(mesh0, c, d, settings)
    per_forward = (time.perf_counter() - t) / (3 * e)
    t = time.perf_counter()
    refine_grasps(
        mesh0, c[:k], d[:k], steps=8, settings=settings, cone_angle=CONE
    ).q.block_until_ready()
    per_step = ((time.perf_counter() - t) / k - per_forward) / 8
    ratio = per_step / per_forward
    steps = max(int(round((e - e // 2) / (k * ratio))), 1)
    # Compile every shape the trials use before any timing.
    forward(mesh0, c[: e // 4], d[: e // 4], settings)
    refine_grasps(mesh0, c[:k], d[:k], steps=steps, settings=settings, cone_angle=CONE)
    cem(mesh0, tm0, 0, e, settings)
    print(
        f"forward {per_forward * 1e3:.2f} ms/grasp, gradient step {per_step * 1e3:.2f} ms/grasp "
        f"(ratio {ratio:.2f}): refine top {k} of {e // 2} for {steps} steps"
    )

    rows = {"random": [], "refine": [], "cem": []}
    times = {m: 0.0 for m in rows}
    improved = []
    for name in names:
        mesh = meshes[name]
        tm = to_trimesh(mesh)
        for trial in range(args.trials):
            seed = 1000 * trial + names.index(name)
            best = {}
            t = time.perf_counter()
            c, d = sample_surface_grasps(tm, e, seed, CONE)
            q = forward(mesh, c, d, settings)
            i = int(np.argmax(q))
            best["random"] = (c[i], d[i])
            times["random"] += time.perf_counter() - t

            t = time.perf_counter()
            c2, d2 = sample_surface_grasps(tm, e // 2, seed, CONE)
            q2 = forward(mesh, c2, d2, settings)
            top = np.argsort(-q2)[:k]
            r = refine_grasps(
                mesh, c2[top], d2[top], steps=steps, settings=settings, cone_angle=CONE
            )
            j = int(np.argmax(np.asarray(r.q)))
            best["refine"] = (np.asarray(r.centers)[j], np.asarray(r.approaches)[j])
            times["refine"] += time.perf_counter() - t
            improved.append(float(np.max(np.asarray(r.q)) - np.max(q2)))

            t = time.perf_counter()
            best["cem"] = cem(mesh, tm, seed, e, settings)
            times["cem"] += time.perf_counter() - t

            # Re-evaluated with the shared settings' program (no recompiles per mesh budget).
            for m, (bc, bd) in best.items():
                rows[m].append(
                    float(forward(mesh, np.stack([bc] * 4), np.stack([bd] * 4), settings)[0])
                )
        print(
            f"  {name:28s} random {np.mean(rows['random'][-args.trials :]):.3f} "
            f"refine {np.mean(rows['refine'][-args.trials :]):.3f} "
            f"cem {np.mean(rows['cem'][-args.trials :]):.3f}",
            flush=True,
        )

    n = len(rows["random"])
    print(f"\n{n} trials ({len(names)} objects × {args.trials}), budget {e} evaluations each\n")
    print("| method | q median | q p90 | q p10 | q mean | s / trial |")
    print("|---|---|---|---|---|---|")
    for m, v in rows.items():
        v = np.array(v)
        print(
            f"| {m} | {np.median(v):.3f} | {np.percentile(v, 90):.3f} | "
            f"{np.percentile(v, 10):.3f} | {v.mean():.3f} | {times[m] / n:.3f} |"
        )
    ref, rnd = np.array(rows["refine"]), np.array(rows["random"])
    print(
        f"\nrefine > random in {np.mean(ref > rnd + 1e-4):.0%} of trials, < in "
        f"{np.mean(ref < rnd - 1e-4):.0%}; refinement's gain over its own sample's best: "
        f"mean {np.mean(improved):.3f}"
    )

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10, 4))
    data = [np.array(rows[m]) for m in rows]
    ax.boxplot(data, tick_labels=[f"{m}\n{times[m] / n:.2f} s/trial" for m in rows], whis=(10, 90))
    ax.set_ylabel("q reached (best grasp)")
    ax.set_title(f"YCB bench, {n} trials, {e} evaluations each")
    for m, v in rows.items():
        v = np.sort(v)
        bx.plot(v, np.linspace(0, 1, len(v)), label=m)
    bx.set_xlabel("q reached")
    bx.set_ylabel("fraction of trials ≤ q")
    bx.legend()
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=120)
    print(f"plot: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Accuracy against CPU speed of trained presets: the Pareto picture of the learned model.

    python benchmarks/pareto_models.py RUN [RUN ...] [--bundled] [--runs 5]
                                       [--out docs/model_pareto.png] [--json FILE]

Each RUN is a training run folder (`vacgrasp train --out RUN`: one sub-folder per network) or one
network's folder. For every network found, its best-on-validation checkpoint is loaded and
measured in this one process: validation R² and MAE (the run's own validation set: a fixed sample
of the held-out objects' grasps), patches it trained on, training patches/s and wall time (its
`metrics.jsonl`), and inference patches/s at batch 256 (the jitted eval-mode forward, median of
`--runs` timed calls after a compiling one). `--bundled` adds the shipped `gacnn` and `cnn`.
Printed as a markdown table; the picture puts R² against inference patches/s, one marker per
network, the front of the points no other point beats in both drawn as a line.
"""

from __future__ import annotations

import argparse
import json
import logging
import statistics
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
logging.getLogger("matplotlib.font_manager").setLevel(logging.ERROR)
import matplotlib.pyplot as plt  # noqa: E402
from bench_models import _median_seconds, _patches  # noqa: E402  (this folder's timing helpers)

from vacgrasp_jax.learn.checkpoint import load_model  # noqa: E402
from vacgrasp_jax.learn.models import count_params_analytic  # noqa: E402

BATCH = 256


def _network_dirs(run: Path) -> list[Path]:
    if (run / "checkpoints").is_dir():
        return [run]
    found = sorted(p for p in run.iterdir() if (p / "checkpoints").is_dir())
    if not found:
        raise SystemExit(f"pareto_models: no network run under {run}")
    return found


def _training(folder: Path) -> dict:
    """Training patches/s and wall time from a run's metrics.jsonl (None where absent)."""
    path = folder / "metrics.jsonl"
    if not path.is_file():
        return {"train_patches_per_s": None, "train_minutes": None}
    records = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    train = [r for r in records if r.get("kind") == "train"]
    rates = [r["patches_per_s"] for r in train if r.get("patches_per_s")]
    times = [r["time"] for r in records if "time" in r]
    return {
        "train_patches_per_s": statistics.median(rates) if rates else None,
        "train_minutes": (max(times) - min(times)) / 60 if len(times) > 1 else None,
    }


def _inference_rate(predictor, runs: int) -> float:
    """Patches/s of `predictor.predict` at batch 256, as `bench_models` times it."""
    patches = _patches(BATCH)
    return BATCH / _median_seconds(lambda: predictor.predict(patches), runs)


def measure(label: str, where: str | Path, folder: Path | None, runs: int) -> dict:
    predictor = load_model(where)
    config = predictor.model_config
    train = predictor.train_config
    meta = predictor.meta
    meta = meta.get("checkpoint", meta)  # a bundled model keeps its run's record there
    row = {
        "label": label,
        "preset": config.name,
        "network": "GA-CNN" if config.cbam else "CNN",
        "params": count_params_analytic(config),
        "step": predictor.step,
        "patches_seen": predictor.step * int(train.get("batch_size") or BATCH),
        "val_r2": meta.get("val_r2"),
        "val_mae": meta.get("val_mae"),
        "infer_patches_per_s": _inference_rate(predictor, runs),
    }
    row.update(_training(folder) if folder is not None else {})
    return row


def _front(points: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """The points no other point beats in both speed and accuracy, by speed."""
    return sorted(
        p for p in points if not any(o[0] >= p[0] and o[1] >= p[1] and o != p for o in points)
    )


def plot(rows: list[dict], out: Path) -> None:
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    for network, marker in (("GA-CNN", "o"), ("CNN", "s")):
        mine = [r for r in rows if r["network"] == network]
        ax.scatter(
            [r["infer_patches_per_s"] for r in mine],
            [r["val_r2"] for r in mine],
            marker=marker,
            label=network,
        )
        for r in mine:
            ax.annotate(
                f"{r['label']} ({r['patches_seen'] / 1000:.0f}k)",
                (r["infer_patches_per_s"], r["val_r2"]),
                textcoords="offset points",
                xytext=(5, 4),
                fontsize=7,
            )
    front = _front([(r["infer_patches_per_s"], r["val_r2"]) for r in rows])
    ax.plot(*zip(*front), "k--", lw=0.8, label="front")
    ax.set_xscale("log")
    ax.set_xlabel(f"CPU inference [patches/s, batch {BATCH}]")
    ax.set_ylabel("validation R² (held-out objects)")
    ax.set_title("Presets: accuracy against CPU speed")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=130)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs_dirs", nargs="*", type=Path, metavar="RUN")
    parser.add_argument("--bundled", action="store_true", help="add the shipped gacnn and cnn")
    parser.add_argument("--runs", type=int, default=5, help="timed inference calls")
    parser.add_argument("--out", type=Path, default=Path("docs/model_pareto.png"))
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()

    rows = []
    for run in args.runs_dirs:
        for folder in _network_dirs(run):
            rows.append(measure(f"{run.name}/{folder.name}", folder, folder, args.runs))
    if args.bundled:
        for name in ("gacnn", "cnn"):
            rows.append(measure(f"bundled {name}", name, None, args.runs))
    if not rows:
        raise SystemExit("pareto_models: give run folders or --bundled")
    print(
        "| run | preset | network | parameters | patches seen | train [patches/s] | "
        "train [min] | val R² | val MAE | infer b=256 [patches/s] |"
    )
    print("|---|---|---|---:|---:|---:|---:|---:|---:|---:|")
    fmt = lambda v, f: "" if v is None else format(v, f)  # noqa: E731
    for r in rows:
        print(
            f"| {r['label']} | {r['preset']} | {r['network']} | {r['params']:,} | "
            f"{r['patches_seen']:,} | {fmt(r.get('train_patches_per_s'), ',.0f')} | "
            f"{fmt(r.get('train_minutes'), '.1f')} | {fmt(r['val_r2'], '.3f')} | "
            f"{fmt(r['val_mae'], '.4f')} | {r['infer_patches_per_s']:,.0f} |"
        )
    plot(rows, args.out)
    print(f"picture: {args.out}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()

"""Ship a training run's networks as the package's bundled weights (`load_model("gacnn")`).

    python experiments/bundle_weights.py RUN_DIR [--report REPORT_DIR] [--dest DIR]

RUN_DIR is a `vacgrasp train` output with `gacnn/` and `cnn/` (experiments/train_clutter.toml);
each network's best checkpoint is written to vacgrasp_jax/weights/<network>/ with its configs, the
SHA-256 of the training datasets' manifests (which fix every grasp they hold), its validation
metrics and, with --report, the held-out figures of `vacgrasp evaluate` (report.json).
"""

from __future__ import annotations

import argparse
import hashlib
import json
from pathlib import Path

from vacgrasp_jax.learn.checkpoint import BUNDLED, WEIGHTS_DIR, bundle_model


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--report", type=Path, help="a `vacgrasp evaluate` output folder")
    parser.add_argument("--dest", type=Path, default=WEIGHTS_DIR)
    args = parser.parse_args(argv)

    experiment = json.loads((args.run_dir / "experiment.json").read_text())
    dataset = Path(experiment["data"]["source"])
    manifest = (dataset / "manifest.json").read_bytes()
    config = json.loads((dataset / "config.json").read_text())
    extra = {
        "dataset": {
            "name": dataset.name,
            "manifest_sha256": hashlib.sha256(manifest).hexdigest(),
            "split_totals": json.loads(manifest).get("split_totals"),
            "test_objects": config["split"]["test_objects"],
        }
    }
    mix = experiment["data"].get("mix", [])
    if mix:  # the folders mixed into every batch (experiment.DataConfig.mix)
        extra["mix"] = [
            {
                "name": Path(folder).name,
                "fraction": fraction,
                "manifest_sha256": hashlib.sha256(
                    (Path(folder) / "manifest.json").read_bytes()
                ).hexdigest(),
            }
            for folder, fraction in zip(mix, experiment["data"]["mix_fractions"])
        ]
    report = json.loads((args.report / "report.json").read_text()) if args.report else {}
    labels = {"gacnn": "ga-cnn", "cnn": "cnn"}
    for network in BUNDLED:
        held_out = report.get("summary", {}).get("networks", {}).get(labels[network])
        folder = bundle_model(
            args.run_dir / network,
            network,
            dest=args.dest / network,
            extra={**extra, **({"held_out": held_out} if held_out else {})},
        )
        size = sum(f.stat().st_size for f in folder.iterdir())
        print(f"{network}: {folder} ({size / 1e6:.2f} MB)")


if __name__ == "__main__":
    main()

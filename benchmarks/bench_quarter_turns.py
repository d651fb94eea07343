"""Fig. 8's R² with and without averaging q̂ over the four quarter turns of each patch.

The held-out test grasps of a dataset (q > 0.3, round-robin over the test objects, as `vacgrasp
evaluate` takes them) are re-synthesised at each camera noise, and every model predicts them
plain and through `checkpoint.QuarterTurns`:

  python benchmarks/bench_quarter_turns.py --data data/ycb-bench-32k-s2 --max-grasps 8192 \\
      --models gacnn cnn experiments/weights/single-object/gacnn
"""

from __future__ import annotations

import argparse

from vacgrasp_jax.data.dataset import open_dataset
from vacgrasp_jax.learn.checkpoint import QuarterTurns, load_model
from vacgrasp_jax.learn.evaluate import _predict, load_test_grasps, regression_metrics, resynthesize


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", required=True, help="a dataset folder with a test split")
    parser.add_argument("--models", nargs="+", default=["gacnn", "cnn"], help="names or folders")
    parser.add_argument("--max-grasps", type=int, default=8192)
    parser.add_argument("--noise", type=float, nargs="+", default=[0.002, 0.004, 0.008])
    args = parser.parse_args()

    dataset = open_dataset(args.data, split="test")
    grasps = load_test_grasps(dataset, max_grasps=args.max_grasps)
    models = {name: load_model(name) for name in args.models}
    print(f"{len(grasps['q'])} held-out grasps of {args.data}")
    print(
        "| model | σ_C [mm] | R² | R², quarter turns | mean \\|error\\| | mean \\|error\\|, quarter turns |"
    )
    print("|---|---|---|---|---|---|")
    for sigma in args.noise:
        redone = resynthesize(dataset, grasps, sigma)
        for name, model in models.items():
            plain = regression_metrics(redone["q"], _predict(model, redone["patch"]))
            turned = regression_metrics(redone["q"], _predict(QuarterTurns(model), redone["patch"]))
            print(
                f"| {name} | {sigma * 1e3:g} | {plain['r2']:.3f} | {turned['r2']:.3f} | "
                f"{plain['mae']:.4f} | {turned['mae']:.4f} |"
            )


if __name__ == "__main__":
    main()

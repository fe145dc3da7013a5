"""A.4 against bn-scale (lit.plan.criteria): PCKh@0.5 right after pruning to the same MACs, no fine-tuning.

    python bench/criterion_bench.py [MODEL ...] [--budgets 0.5,0.3] [--samples 400]

Default models: the bundled (sparsity-trained) SHG. For a model trained without sparsity,
train one first: python examples/train_shg.py --minutes 6 -o /tmp/dense_shg.pt
Each row: the model, the MACs budget (share of the original's), and per criterion the
threshold bisected to meet it, the MACs actually left, and PCKh@0.5 on held-out samples.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from lit import EXAMPLE_MODEL, load, prune  # noqa: E402
from lit.plan.criteria import CRITERIA  # noqa: E402

from examples.evaluate import VALIDATION_SEED, evaluate  # noqa: E402
from examples.synthetic_pose import batch  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("models", nargs="*", type=Path, default=[Path(EXAMPLE_MODEL)])
    parser.add_argument("--budgets", default="0.5,0.3,0.2", help="MACs left, comma-separated")
    parser.add_argument("--samples", type=int, default=400)
    args = parser.parse_args()
    torch.set_num_threads(2)
    budgets = [float(b) for b in args.budgets.split(",")]
    print(f"{'model':28} {'budget':>6} " + " ".join(f"{c + ' thresh':>14} {'MACs':>5} {'PCKh':>6}" for c in CRITERIA))
    for path in args.models:
        loaded = load(path)
        example = batch(1, VALIDATION_SEED, size=loaded.input_shape[-1])[0]
        full = evaluate(loaded.module, args.samples, example.shape[-1])["pckh@0.5"]
        print(f"{path.name:28} {'1.00':>6} " + " ".join(f"{'-':>14} {'100%':>5} {full:6.2f}" for _ in CRITERIA))
        for budget in budgets:
            cells = []
            for criterion in CRITERIA:
                result = prune(loaded.module, example, round_to=8, target_macs=budget, criterion=criterion)
                pckh = evaluate(result.model, args.samples, example.shape[-1])["pckh@0.5"]
                cells.append(f"{result.plan.threshold:14.4g} {result.macs_after / result.macs_before:5.0%} {pckh:6.2f}")
            print(f"{path.name:28} {budget:6.2f} " + " ".join(cells), flush=True)


if __name__ == "__main__":
    main()

"""ONNX Runtime speed of the bundled example model before and after `lit prune` (0.05, round-to 8)
and merging, for one frame and for a batch of 8, in both regimes (hot: spinning on; nospin) on --threads and
on 1 thread, each model in its own blocks of back-to-back runs, the blocks alternating (lit.cost.timing).

    python bench/example_speed_bench.py [--repeats 50]

(Fine-tuning changes weights, not widths, so it does not change these timings.)
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from lit.apply.batchnorm_merge import merge_batchnorm  # noqa: E402
from lit.apply.pruning import prune  # noqa: E402
from lit.cost.timing import Timing, ort_latencies  # noqa: E402
from lit.formats.registry import load  # noqa: E402
from lit.onnx.runtime import HOT, NOSPIN  # noqa: E402

from examples.synthetic_pose import batch  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    loaded = load(ROOT / "lit" / "data" / "example_shg.pt")
    size = loaded.input_shape[-1]
    frame = batch(1, 5, size)[0]
    result = prune(loaded.module, frame, 0.05, 8)
    final = merge_batchnorm(result.model, frame).model
    print(f"bundled SHG: MACs/sample {result.macs_before / 1e6:.0f}M -> {result.macs_after / 1e6:.0f}M "
          f"({result.macs_before / result.macs_after:.2f}x fewer)")
    print(f"timing: {Timing(HOT, args.threads, 1, args.repeats).describe()} (and the same nospin / 1 thread)")
    for n in (1, 8):
        x = batch(n, 5, size)[0]
        for threads in sorted({args.threads, 1}, reverse=True):
            for regime in (HOT, NOSPIN):
                t = ort_latencies({"original": loaded.module, "pruned+merged": final}, x, args.repeats, threads, regime)
                print(f"batch {n}, {threads} thread(s), {regime.name}: original {t['original'] * 1e3:.2f} ms, "
                      f"pruned+merged {t['pruned+merged'] * 1e3:.2f} ms, speedup {t['original'] / t['pruned+merged']:.2f}x")


if __name__ == "__main__":
    main()

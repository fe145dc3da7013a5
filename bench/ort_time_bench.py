"""Where ONNX Runtime's time goes, before and after pruning: per-operator kernel time from ORT's
profiler, and what is left outside the kernels, with 2 threads (this machine's cores) and 1.

    python bench/ort_time_bench.py [MODEL] [--thresh 0.05] [--round-to 8] [--runs 200]

Both models exported as ``lit export`` writes them (BatchNorm merged, folding on), run on one real
2x128x128 frame.
"""
from __future__ import annotations

import argparse
import collections
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from lit import EXAMPLE_MODEL, load, prune  # noqa: E402
from lit.cost.ort_profile import profile_onnx  # noqa: E402
from lit.onnx.io import export_deployed  # noqa: E402

from examples.evaluate import VALIDATION_SEED  # noqa: E402
from examples.synthetic_pose import batch  # noqa: E402


def profile(path: Path, feed: dict, threads: int, runs: int) -> tuple[float, float, collections.Counter, int]:
    """(wall ms per run, kernel ms per run, kernel ms by operator type, nodes), at ORT's full optimization."""
    wall, nodes = profile_onnx(path, feed, threads, runs, warmup=20, optimize="all")
    by_op = collections.Counter()
    for node in nodes:
        by_op[node.op] += node.ms
    return wall, sum(by_op.values()), by_op, len(nodes)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model", nargs="?", type=Path, default=Path(EXAMPLE_MODEL))
    parser.add_argument("--thresh", type=float, default=0.05)
    parser.add_argument("--round-to", type=int, default=8)
    parser.add_argument("--runs", type=int, default=200)
    args = parser.parse_args()
    loaded = load(args.model)
    example = batch(1, VALIDATION_SEED, size=loaded.input_shape[-1])[0]
    pruned = prune(loaded.module, example, args.thresh, args.round_to)
    models = {"original": loaded.module, "pruned": pruned.model}
    print(f"MACs {pruned.macs_before / 1e6:.1f} M -> {pruned.macs_after / 1e6:.1f} M "
          f"({pruned.macs_before / pruned.macs_after:.2f}x fewer)")
    with tempfile.TemporaryDirectory() as tmp:
        paths = {}
        for name, model in models.items():
            paths[name] = Path(tmp) / f"{name}.onnx"
            export_deployed(model, example, paths[name])
        feed = {"input": example.numpy()}
        for threads in (2, 1):
            rows = {name: profile(path, feed, threads, args.runs) for name, path in paths.items()}
            (w0, k0, ops0, n0), (w1, k1, ops1, n1) = rows["original"], rows["pruned"]
            print(f"\n{threads} thread(s): wall {w0:.2f} -> {w1:.2f} ms ({w0 / w1:.2f}x), kernels {k0:.2f} -> {k1:.2f} ms "
                  f"({k0 / k1:.2f}x), outside kernels {w0 - k0:.2f} -> {w1 - k1:.2f} ms, nodes {n0} -> {n1}")
            for op in sorted(ops0, key=lambda o: -ops0[o])[:6]:
                print(f"  {op:16} {ops0[op]:6.2f} -> {ops1.get(op, 0.0):6.2f} ms")


if __name__ == "__main__":
    main()

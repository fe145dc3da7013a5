"""BatchNorm merging on the default SHG: eager PyTorch and ONNX Runtime latency, as ratios.

    python bench/merge_bench.py [--threads 2] [--repeats 20]

Paired, interleaved runs in one process: unmerged vs merged in PyTorch (eager), and in
ONNX Runtime with graph optimizations off (what lit check runs) vs on (ORT_ENABLE_ALL,
which folds BatchNorm itself). Also the fp32 error of the merged model against the
unmerged one, relative to the largest output, which sets lit check's default tolerance.
"""
from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import torch

from lit.apply.batchnorm_merge import merge_batchnorm
from lit.cost.timing import blocked
from lit.models.hourglass import DEFAULT_INPUT_SHAPE
from lit.onnx.io import export, ort_session, parity_check

from common import randomized_shg


def error_vs_depth() -> None:
    """lit check's own measure (merged ONNX in ORT, optimizations off, vs unmerged PyTorch) as networks deepen."""
    print("\nfp32 error of merged ONNX vs unmerged PyTorch (lit check's measure), 8 samples of 2x128x128:")
    print(f"{'stacks':>6} {'depth':>5} {'convs':>5} {'max |err| / max |ref|':>22}")
    x = torch.randn(8, 2, 128, 128)
    for stacks, depth in [(1, 1), (1, 2), (1, 4), (2, 4), (4, 4)]:
        model = randomized_shg(stacks=stacks, depth=depth)
        merged = merge_batchnorm(model, x[:1]).model
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "m.onnx"
            export(merged, x[:1], path)
            (row,) = parity_check(model, path, x.numpy(), rtol=1e-4, atol_scale=1e-4)
        convs = sum(isinstance(m, torch.nn.Conv2d) for m in model.modules())
        print(f"{stacks:6d} {depth:5d} {convs:5d} {row.max_rel_error:22.2e}")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=20)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    model = randomized_shg()
    x = torch.randn(*DEFAULT_INPUT_SHAPE)
    result = merge_batchnorm(model, x)
    merged = result.model
    with torch.no_grad():
        ref, got = model(x), merged(x)
    rel = float((ref - got).abs().max() / ref.abs().max())
    convs = sum(isinstance(m, torch.nn.Conv2d) for m in model.modules())
    print(f"default SHG: {convs} convs, {len(result.folded)} BN folded, graph ops {result.layers_before} -> {result.layers_after}")
    print(f"merged vs unmerged fp32 error: {rel:.2e} of the largest output")

    with torch.no_grad():
        eager = blocked({"unmerged": lambda: model(x), "merged": lambda: merged(x)}, args.repeats)
    print(f"PyTorch eager ({args.threads} threads): unmerged {eager['unmerged'] * 1e3:.1f} ms, "
          f"merged {eager['merged'] * 1e3:.1f} ms, speedup {eager['unmerged'] / eager['merged']:.2f}x")

    with tempfile.TemporaryDirectory() as tmp:
        unmerged_onnx, merged_onnx = Path(tmp) / "u.onnx", Path(tmp) / "m.onnx"
        export(model, x, unmerged_onnx, tidy=True)  # a standard file: BatchNormalization nodes, no scaffolding
        export(merged, x, merged_onnx)
        feed = {"input": x.numpy()}
        sessions = {
            "unmerged, ORT opt off": ort_session(unmerged_onnx, optimize=False, threads=args.threads),
            "merged, ORT opt off": ort_session(merged_onnx, optimize=False, threads=args.threads),
            "unmerged, ORT opt on": ort_session(unmerged_onnx, optimize=True, threads=args.threads),
            "merged, ORT opt on": ort_session(merged_onnx, optimize=True, threads=args.threads),
        }
        ort_times = blocked({k: (lambda s=s: s.run(None, feed)) for k, s in sessions.items()}, args.repeats)
    base = ort_times["unmerged, ORT opt off"]
    for name, t in ort_times.items():
        print(f"ONNX Runtime {name:22}: {t * 1e3:7.1f} ms   speedup vs unmerged/off {base / t:.2f}x")
    error_vs_depth()


if __name__ == "__main__":
    main()

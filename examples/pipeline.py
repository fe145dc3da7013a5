"""The whole job on the bundled model: inspect -> prune -> short fine-tune -> merge -> export -> check.

    python examples/pipeline.py [MODEL] [--json results.json] [--plots DIR] [--quick]

Prints a table (parameters, MACs, PCKh@0.5, median error, ONNX Runtime latency per stage) and
writes, with --json, exactly {"original"|"pruned"|"finetuned"|"merged": {"params", "macs",
"pckh@0.5", "median_error", "ort_ms", "ort_ms_1thread"}, "check": {"max_rel_err"}} (ONNX
Runtime with 2 threads, this machine's cores, and with 1). Every stage is timed as it is deployed:
exported as ``lit export`` writes it (BatchNorm merged, exporter folding on), all ORT optimizations,
paired in one process; so the speedup is against the original as deployed, not an unmerged export. --quick runs the same
mechanics small (for CI) and asserts them, not the accuracy.
"""
from __future__ import annotations

import argparse
import copy
import json
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from lit.apply.batchnorm_merge import merge_batchnorm  # noqa: E402
from lit.apply.pruning import prune  # noqa: E402
from lit.cost.inspection import analyze  # noqa: E402
from lit.cost.timing import ort_latencies  # noqa: E402
from lit.formats.registry import load  # noqa: E402
from lit.graph.tracing import trace  # noqa: E402
from lit.onnx.io import export, parity_check  # noqa: E402
from lit.plan.macs import count_macs, count_params  # noqa: E402
from lit.presentation import summary_lines  # noqa: E402

from examples.evaluate import VALIDATION_SEED, evaluate, plot_curves  # noqa: E402
from examples.synthetic_pose import batch  # noqa: E402
from examples.train_shg import train  # noqa: E402

BUNDLED = ROOT / "lit" / "data" / "example_shg.pt"


def measure(model, example, samples: int) -> tuple[dict, np.ndarray]:
    size = example.shape[-1]
    result = evaluate(model, samples, size)
    row = {"params": count_params(model), "macs": count_macs(trace(model, example)),
           "pckh@0.5": round(result["pckh@0.5"], 2), "median_error": round(result["median_error"], 4)}
    return row, result["errors"]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model", nargs="?", type=Path, default=BUNDLED)
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--plots", type=Path, default=None, help="folder for the PCKh curves")
    parser.add_argument("--thresh", type=float, default=0.05)
    parser.add_argument("--round-to", type=int, default=8)
    parser.add_argument("--finetune-minutes", type=float, default=3.0)
    parser.add_argument("--samples", type=int, default=400, help="validation samples per evaluation")
    parser.add_argument("--quick", action="store_true", help="small and fast; asserts the mechanics (CI)")
    args = parser.parse_args()
    samples, repeats = (40, 3) if args.quick else (args.samples, 100)
    torch.set_num_threads(2)

    loaded = load(args.model)
    model = loaded.module
    example = batch(1, VALIDATION_SEED, size=loaded.input_shape[-1])[0]  # a real image, for tracing and timing
    reports = analyze(loaded.layers(), args.thresh)
    unused = sum(len(r.unused_channels) for r in reports)
    total = sum(r.layer.channels for r in reports)
    print(f"inspect: {len(reports)} layers, {unused} of {total} input channels unused at {args.thresh}")

    rows, errors = {}, {}
    rows["original"], errors["original"] = measure(model, example, samples)
    pruned = prune(model, example, args.thresh, args.round_to)
    print("\n".join(summary_lines(pruned)[-4:]))
    rows["pruned"], errors["pruned"] = measure(pruned.model, example, samples)

    finetuned = copy.deepcopy(pruned.model)
    if args.quick:
        train(finetuned, steps=3, batch_size=4, lr=2e-4, size=example.shape[-1], seed=7, log_every=1)
    else:
        train(finetuned, minutes=args.finetune_minutes, lr=2e-4, size=example.shape[-1], seed=7)
    rows["finetuned"], errors["finetuned"] = measure(finetuned, example, samples)

    merge = merge_batchnorm(finetuned, example)
    print(f"merge: folded {len(merge.folded)} BatchNorm, graph ops {merge.layers_before} -> {merge.layers_after}")
    rows["merged"], errors["merged"] = measure(merge.model, example, samples)
    models = {"original": model, "pruned": pruned.model, "finetuned": finetuned, "merged": merge.model}
    for threads, key in ((2, "ort_ms"), (1, "ort_ms_1thread")):
        for stage, seconds in ort_latencies(models, example, repeats, threads=threads).items():
            rows[stage][key] = round(seconds * 1e3, 3)

    with tempfile.TemporaryDirectory() as tmp:
        onnx_path = Path(tmp) / "final.onnx"
        export(merge.model, example, onnx_path)
        inputs = np.random.default_rng(0).standard_normal((8, *example.shape[1:])).astype(np.float32)
        comparison = parity_check(finetuned, onnx_path, inputs, rtol=1e-4, atol_scale=1e-4)
    check = {"max_rel_err": max(c.max_rel_error for c in comparison)}

    print(f"\n{'stage':10} {'params':>10} {'MMAC':>8} {'PCKh@0.5':>9} {'median err':>11} {'ORT ms':>8} {'1 thread':>9}")
    for stage, r in rows.items():
        print(f"{stage:10} {r['params']:10,} {r['macs'] / 1e6:8.1f} {r['pckh@0.5']:9.2f} {r['median_error']:11.4f} "
              f"{r['ort_ms']:8.2f} {r['ort_ms_1thread']:9.2f}")
    print(f"check (merged ONNX vs fine-tuned PyTorch): max rel err {check['max_rel_err']:.2e}, "
          f"{'match' if all(c.passed for c in comparison) else 'MISMATCH'}")
    o, m = rows["original"], rows["merged"]
    print(f"original -> final: {100 * (1 - m['params'] / o['params']):.1f}% fewer parameters, "
          f"{o['ort_ms'] / m['ort_ms']:.2f}x faster in ONNX Runtime, both as deployed "
          f"({o['ort_ms_1thread'] / m['ort_ms_1thread']:.2f}x on 1 thread), PCKh@0.5 {o['pckh@0.5']:.2f} -> {m['pckh@0.5']:.2f}")

    document = {**rows, "check": check}
    if args.json:
        args.json.write_text(json.dumps(document, indent=1))
        print(f"wrote {args.json}")
    if args.plots:
        args.plots.mkdir(parents=True, exist_ok=True)
        for stage in ("original", "merged"):
            plot_curves(errors[stage], args.plots / f"pckh_{stage}.png", f"{stage}: S_p per joint")
        print(f"wrote {args.plots}/pckh_original.png, pckh_merged.png")

    if args.quick:  # the mechanics, not the accuracy
        assert rows["pruned"]["params"] < rows["original"]["params"], "pruning removed nothing"
        assert rows["merged"]["params"] <= rows["finetuned"]["params"]
        assert not any(isinstance(x, torch.nn.BatchNorm2d) for x in merge.model.modules()), "a BN was not folded"
        assert abs(rows["merged"]["pckh@0.5"] - rows["finetuned"]["pckh@0.5"]) <= 100.0 / (8 * samples) + 1e-9
        assert all(c.passed for c in comparison), "merged ONNX does not match"
        print("quick: mechanics OK")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

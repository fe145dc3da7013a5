"""Pruning the default SHG with about half of its channels planted dead.

    python bench/prune_bench.py [--repeats 15] [--threads 2] [--no-torch-pruning]

Prints: prune time; ONNX Runtime latency original vs pruned (paired, one process) against
the MAC reduction for several --round-to values (which sets LIT's default); and a side by
side with Torch-Pruning (pip install torch-pruning) at the same parameter budget.
"""
from __future__ import annotations

import argparse
import copy
import time

import torch

from lit.apply.pruning import prune
from lit.cost.timing import ort_latencies
from lit.graph.tracing import trace
from lit.models.hourglass import DEFAULT_INPUT_SHAPE
from lit.plan.macs import count_macs, count_params

from common import plant_dead_channels, randomized_shg


def output_error(reference: torch.nn.Module, candidate: torch.nn.Module, x: torch.Tensor) -> float:
    with torch.no_grad():
        a, b = reference(x), candidate(x)
    return float((a - b).abs().max() / a.abs().max())


def torch_pruning_at_budget(model, x, target_params: int):
    """Torch-Pruning (L1 group magnitude, global ranking) with the pruning ratio searched by bisection
    until its parameter count meets LIT's. Returns the model and the number of trials it took."""
    import torch_pruning as tp

    def run(ratio: float):
        candidate = copy.deepcopy(model)
        pruner = tp.pruner.MetaPruner(candidate, x, importance=tp.importance.GroupMagnitudeImportance(p=1),
                                      pruning_ratio=ratio, global_pruning=True,
                                      ignored_layers=[candidate.scores[-1]], round_to=8)
        pruner.step()
        return candidate.eval()

    low, high, trials, best = 0.0, 0.95, 0, None
    while trials < 12:
        trials += 1
        mid = (low + high) / 2
        candidate = run(mid)
        params = count_params(candidate)
        if best is None or abs(params - target_params) < abs(count_params(best) - target_params):
            best = candidate
        if abs(params - target_params) / target_params < 0.01:
            break
        low, high = (mid, high) if params > target_params else (low, mid)
    return best, trials


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--no-torch-pruning", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    model = plant_dead_channels(randomized_shg(), 0.55)  # 0.55: pruned widths like 115, 58, 29
    x = torch.randn(*DEFAULT_INPUT_SHAPE)

    timings = []
    for _ in range(3):
        t0 = time.perf_counter()
        prune(model, x, 0.05, round_to=8)
        timings.append(time.perf_counter() - t0)
    print(f"prune time, default SHG, {args.threads} threads: {min(timings):.2f} s (best of 3; goal < 2 s)")

    results = {r: prune(model, x, 0.05, round_to=r) for r in (1, 2, 4, 8, 16)}
    models = {"original": model, **{f"round-to {r}": res.model for r, res in results.items()}}
    latency = ort_latencies(models, x, repeats=args.repeats, threads=args.threads)
    base_macs = results[1].macs_before
    print(f"\nONNX Runtime ({args.threads} threads, ORT_ENABLE_ALL), original {latency['original'] * 1e3:.1f} ms, "
          f"{base_macs / 1e9:.2f} GMAC, {results[1].params_before:,} params")
    print(f"{'round-to':>8} {'params':>10} {'GMAC':>6} {'MAC ratio':>9} {'ms':>7} {'speedup':>8} {'speedup/MAC ratio':>18} {'output err':>11}")
    for r, res in results.items():
        mac_ratio = res.macs_before / res.macs_after
        speedup = latency["original"] / latency[f"round-to {r}"]
        print(f"{r:8d} {res.params_after:10,} {res.macs_after / 1e9:6.2f} {mac_ratio:9.2f} "
              f"{latency[f'round-to {r}'] * 1e3:7.1f} {speedup:8.2f} {speedup / mac_ratio:18.0%} "
              f"{res.max_output_change:11.1e}")

    if args.no_torch_pruning:
        return
    lit_result = results[8]
    t0 = time.perf_counter()
    tp_model, trials = torch_pruning_at_budget(model, x, lit_result.params_after)
    tp_seconds = time.perf_counter() - t0
    latency = ort_latencies({"original": model, "LIT": lit_result.model, "Torch-Pruning": tp_model}, x,
                            repeats=args.repeats, threads=args.threads)
    tp_macs = count_macs(trace(tp_model, x))
    print(f"\nSame parameter budget, both round-to 8 (latency: ONNX Runtime, {args.threads} threads):")
    print(f"{'':14} {'params':>10} {'GMAC':>6} {'output err':>11} {'ms':>7} {'speedup':>8}  tuning")
    print(f"{'LIT':14} {lit_result.params_after:10,} {lit_result.macs_after / 1e9:6.2f} "
          f"{lit_result.max_output_change:11.1e} {latency['LIT'] * 1e3:7.1f} "
          f"{latency['original'] / latency['LIT']:8.2f}  none: --thresh 0.05 default, one run")
    print(f"{'Torch-Pruning':14} {count_params(tp_model):10,} {tp_macs / 1e9:6.2f} "
          f"{output_error(model, tp_model, x):11.1e} {latency['Torch-Pruning'] * 1e3:7.1f} "
          f"{latency['original'] / latency['Torch-Pruning']:8.2f}  pruning ratio bisected in {trials} runs "
          f"({tp_seconds:.0f} s), output layer excluded by hand")


if __name__ == "__main__":
    main()

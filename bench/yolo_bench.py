"""Ultralytics YOLO as the user holds it (issue 26): every architecture of the installed Ultralytics built from
its yaml (random init, eval mode), dead channels planted (40% of the conv+BN blocks with half their output
channels exactly zero, readers' columns zeroed where the channel is zero), pruned by ``lit.prune`` at a
threshold only exact zeros pass, on the model object itself (no wrapper).

    pip install ultralytics==8.4.190       (AGPL-3.0: a bench extra, never a LIT dependency)
    python bench/yolo_bench.py [--only yolov8n.yaml ...] [--producer-only] [--latency]

Per model: exact or not (pruned vs planted original, max relative output change), planted channels removed
(all, and outside attention blocks), parameters and MACs removed, prune seconds (trace, plan, slice and
self-check, 2 cores), and the main reasons channels were kept. ``--producer-only`` plants the channels dead
at their producer only (BatchNorm weight and bias zero, readers untouched: what network slimming leaves).
``--latency``: ONNX Runtime latency before/after (both exported as ``lit export`` writes them, paired)
for yolov8n and yolo11n with about half of each block's channels dead. Run it on an otherwise idle machine.
"""
from __future__ import annotations

import argparse
import copy
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
import lit  # noqa: E402
from lit.apply.pruning import prune_planned  # noqa: E402
from lit.errors import LitBug, LitError  # noqa: E402
from lit.graph.channel_graph import trace_for_channels  # noqa: E402
from lit.modes import evaluating  # noqa: E402
from lit.onnx.io import export_deployed  # noqa: E402
from lit.plan.planner import Planner  # noqa: E402

import yolo_models  # noqa: E402

ATTENTION = ("Attn", "Attention", "PSA", "AIFI", "Transformer", "Decoder", "A2C2f")


def in_attention(model, bn_name: str) -> bool:
    """Whether a planted block sits inside an attention module (reported apart: the issue's stretch)."""
    parts = bn_name.split(".")
    return any(any(word in type(model.get_submodule(".".join(parts[:i]))).__name__ for word in ATTENTION)
               for i in range(1, len(parts)))


def row(name: str, producer_only: bool) -> dict:
    model = yolo_models.build(name)
    shape = yolo_models.input_shape(name)
    planted = yolo_models.plant(model, shape, readers=not producer_only)
    x = torch.randn(*shape, generator=torch.Generator().manual_seed(1))
    start = time.perf_counter()
    with evaluating(model):
        planner = Planner(trace_for_channels(model, x))
        result = prune_planned(planner, model, x, threshold=1e-6)
    seconds = time.perf_counter() - start
    keep = result.plan.keep
    total, removed = yolo_models.planted_removed(planted, keep)
    tied = tied_to_live(planner, planted, keep)
    outside = {k: v for k, v in planted.items() if not in_attention(model, k)}
    total_out, removed_out = yolo_models.planted_removed(outside, keep)
    change = result.max_output_change
    if change >= 1e-5:  # a discrete choice (RT-DETR's top-k) flipped by float32 rounding: compare in float64
        change = float64_change(model, result.model, x)
    reasons = Counter(g.frozen.split(": ", 1)[-1][:60] for g in result.plan.groups if g.frozen)
    return {"model": name, "class": type(model).__name__, "change": change,
            "float64": change != result.max_output_change,
            "planted": removed / max(1, total), "outside": removed_out / max(1, total_out),
            "dead": removed / max(1, total - tied),
            "params": 1 - result.params_after / result.params_before,
            "macs": 1 - result.macs_after / result.macs_before, "seconds": seconds,
            "kept": "; ".join(f"{n}x {r}" for r, n in reasons.most_common(3))}


def tied_to_live(planner: Planner, planted: dict[str, list[int]], keep: dict[str, list[int]]) -> int:
    """Planted channels kept because a live channel shares their class (a residual add, RepConv's branch sum):
    not dead in the function the model computes, so no exact prune can take them."""
    graph, scores = planner.graph, planner.usage.scores(set())
    frozen = graph.frozen_classes()
    count = 0
    for name, channels in planted.items():
        kept = set(keep.get(name, range(len(graph.layers[name].outputs))))
        for c in channels:
            root = graph.find(graph.layers[name].outputs[c])
            count += c in kept and root not in frozen and scores.get(root, 0.0) > 0
    return count


def float64_change(model, pruned, x) -> float:
    from lit.apply.outputs import max_relative_change

    with torch.no_grad():
        return max_relative_change(copy.deepcopy(model).double()(x.double()), copy.deepcopy(pruned).double()(x.double()))


def latency(name: str) -> str:
    """Paired ORT latency of the planted and pruned model, both exported as ``lit export`` writes them."""
    from lit.cost.timing import blocked
    from lit.onnx.runtime import ort_session

    model = yolo_models.build(name)
    shape = (1, 3, 640, 640)
    yolo_models.plant(model, shape, fraction=1.0, readers=False)  # half of every block's channels dead
    x = torch.randn(*shape)
    result = lit.prune(model, x, threshold=1e-6, round_to=8)
    pruned = result.model
    with tempfile.TemporaryDirectory() as folder:
        paths = [Path(folder) / "original.onnx", Path(folder) / "pruned.onnx"]
        for m, path in zip((model, pruned), paths):
            export_deployed(m, x, path)
        sessions = [ort_session(p, optimize=True, threads=2) for p in paths]
        feed = {sessions[0].get_inputs()[0].name: x.numpy()}
        times = blocked({"original": lambda: sessions[0].run(None, feed),
                        "pruned": lambda: sessions[1].run(None, feed)}, repeats=20)
    before, after = times["original"], times["pruned"]
    macs = 1 - result.macs_after / result.macs_before
    return f"| {name} | {macs:.0%} | {before * 1e3:.1f} ms | {after * 1e3:.1f} ms | {before / after:.2f}x |"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", nargs="*", default=None)
    parser.add_argument("--producer-only", action="store_true")
    parser.add_argument("--latency", action="store_true")
    parser.add_argument("--latency-only", action="store_true")
    args = parser.parse_args()
    if not yolo_models.available():
        sys.exit("yolo_bench needs ultralytics installed (pip install ultralytics==8.4.190)")
    if not args.latency_only:
        print("| model | class | outcome | planted removed | outside attention | of those dead in the function "
              "| params removed | MACs removed | prune s | kept because |")
        print("|---|---|---|---|---|---|---|---|---|---|")
    exact = wrong = refused = 0
    for name in [] if args.latency_only else args.only or yolo_models.ARCHITECTURES:
        try:
            r = row(name, args.producer_only)
        except LitBug as exc:
            wrong += 1
            print(f"| {name} | | INTERNAL ERROR ({str(exc)[:100]}) | | | | | | | |", flush=True)
            continue
        except LitError as exc:
            refused += 1
            print(f"| {name} | | refused ({str(exc)[:100]}) | | | | | | | |", flush=True)
            continue
        ok = r["change"] < 1e-5
        exact += ok
        wrong += not ok
        print(f"| {name} | {r['class']} | {'exact' if ok else 'WRONG'} ({r['change']:.0e}{', float64' if r['float64'] else ''}) | {r['planted']:.0%} "
              f"| {r['outside']:.0%} | {r['dead']:.0%} | {r['params']:.1%} | {r['macs']:.1%} | {r['seconds']:.1f} | {r['kept']} |",
              flush=True)
    if not args.latency_only:
        print(f"\n{exact} exact, {wrong} wrong, {refused} refused")
    if args.latency or args.latency_only:
        print("\n| model (640x640, half of each block dead) | MACs removed | original | pruned | speedup |\n"
              "|---|---|---|---|---|")
        for name in ("yolov8n.yaml", "yolo11n.yaml"):
            print(latency(name), flush=True)


if __name__ == "__main__":
    main()

"""Depth and exact fusion at export (issue 40): what `lit export`'s exact rewrites give, against the same model
exported without them, in ONNX Runtime on this machine.

    python bench/fusion_bench.py [--models tv/convnext_tiny timm/convnext_atto ...] [--repeats 100]

Per model: ``export_deployed`` with and without the exact rewrites (lit/onnx/constant_branches.py: a branch a
prune left constant is dropped; lit/onnx/fusion.py: a per-channel scale folded into the layer before it), what
they did, each file's node count, and both files timed in alternating blocks of back-to-back runs (all ORT
optimizations, 2 threads, hot), paired in one process; `lit check` of the rewritten file against the model.
"depth:" before a zoo name first empties every residual branch whose inner channels can all go (BatchNorm scale
and shift zero on them, as sparsity training leaves a branch it removes), then prunes (threshold 0.05): the
silent stubs' branches are what the export drops. Run it on an otherwise idle machine.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import onnx
import torch
from torch import nn

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))
import lit  # noqa: E402
from lit.cost.timing import Timing, file_latencies  # noqa: E402
from lit.onnx.io import export_deployed  # noqa: E402
from lit.onnx.runtime import HOT  # noqa: E402

DEFAULT = ["tv/convnext_tiny", "timm/convnext_atto", "depth:tv/resnet18", "depth:tv/resnet50"]


def emptied_branches(model: nn.Module, example: torch.Tensor, every: int = 2) -> nn.Module:
    """Every ``every``-th residual block's first inner BatchNorm zeroed (scale and shift): its inner channels are
    then constant zeros, the prune empties the group and keeps a silent stub."""
    from lit.graph.channel_graph import build_channel_graph, trace_for_channels

    graph = build_channel_graph(trace_for_channels(model, example))
    frozen = graph.frozen_classes()
    norms = [name for name, m in model.named_modules() if isinstance(m, nn.BatchNorm2d) and name.endswith("bn1")]
    with torch.no_grad():
        for name in norms[::every]:
            producer = name.removesuffix("bn1") + "conv1"
            use = graph.layers.get(producer)
            if use is not None and not any(graph.find(i) in frozen for i in use.outputs):
                module = model.get_submodule(name)
                module.weight.zero_()
                module.bias.zero_()
    return model


def build(name: str) -> tuple[nn.Module, torch.Tensor]:
    import model_zoo

    depth = name.startswith("depth:")
    builder, shape = model_zoo.ZOO[name.removeprefix("depth:")]
    model, example = builder().eval(), torch.randn(shape)
    if depth:
        model = lit.prune(emptied_branches(model, example), example, threshold=0.05, round_to=8).model
    return model, example


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="*", default=DEFAULT)
    parser.add_argument("--repeats", type=int, default=100)
    args = parser.parse_args()
    torch.set_num_threads(2)
    print(f"timed: {Timing(HOT, 2, 1, args.repeats).describe()}")
    print("| model | rewrites | nodes | plain ms | rewritten ms | speed-up | `lit check` |")
    print("|---|---|---|---|---|---|---|")
    for name in args.models:
        model, example = build(name)
        with tempfile.TemporaryDirectory() as tmp:
            paths = {"plain": Path(tmp) / "plain.onnx", "rewritten": Path(tmp) / "rewritten.onnx"}
            export_deployed(model, example, paths["plain"], exact_rewrites=False)
            _, done = export_deployed(model, example, paths["rewritten"])
            nodes = [len(onnx.load(str(paths[k])).graph.node) for k in ("plain", "rewritten")]
            times = file_latencies(paths, example, args.repeats, 2)
            check = lit.check_onnx(model, paths["rewritten"], torch.randn(2, *example.shape[1:]))
        note = done.rewrites_note.removeprefix("; ").replace("; ", ", ") or "none"
        print(f"| {name} | {note} | {nodes[0]} -> {nodes[1]} | {times['plain'] * 1e3:.2f} | "
              f"{times['rewritten'] * 1e3:.2f} | {times['plain'] / times['rewritten']:.2f}x | "
              f"{'pass' if all(c.passed for c in check) else 'FAIL'} |", flush=True)


if __name__ == "__main__":
    main()

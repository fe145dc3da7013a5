"""``lit inspect`` = ``lit prune``, whichever door (issue 36): over the zoo's torchvision/timm architectures with
dead channels planted (as bench/zoo_bench.py plants them), the filters ``lit.inspect`` says the prune keeps against
the filters the pruned model actually has, layer by layer, from the torch model and from its ONNX export
(TorchScript-based, opset 17).

    python bench/inspect_equals_prune_bench.py [--only NAME ...] [--no-onnx]

"pruned has" is read off the written model itself (the pruned module's layer widths; the pruned file's weight
shapes), not from the plan, so a row that agrees says the column a user reads is what comes out.
Prints one row per architecture and door, then the summary: rows equal / rows compared.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

import lit  # noqa: E402
from lit.errors import LitBug, LitError  # noqa: E402
from lit.formats.weighted_layers import layers_of_module, layers_of_onnx  # noqa: E402

import model_zoo  # noqa: E402


def _planted(name: str, seed: int = 0):
    builder, shape = model_zoo.ZOO[name]
    torch.manual_seed(seed)
    model = model_zoo.randomize_norms(builder().eval(), seed)
    example = torch.randn(*shape, generator=torch.Generator().manual_seed(seed))
    model_zoo.plant_dead_channels(model, example, seed=seed)
    return model, example


def _compare(seen, written_layers) -> tuple[int, int, int, list[str]]:
    """(filters inspect says are kept, filters the written model has, layers compared, names that differ)."""
    has = {layer.name: layer.filters for layer in written_layers}
    said = {r.layer.name: seen.removable[r.layer.name].kept_outputs for r in seen.reports if r.layer.name in seen.removable}
    common = sorted(set(said) & set(has))
    differ = [n for n in common if said[n] != has[n]]
    return sum(said[n] for n in common), sum(has[n] for n in common), len(common), differ


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--only", nargs="*", default=None)
    parser.add_argument("--no-onnx", action="store_true")
    args = parser.parse_args()
    if not model_zoo.available():
        sys.exit("this bench needs torchvision and timm installed")
    print("| model | door | layers | inspect: prune keeps | pruned model has | equal | s |")
    print("|---|---|---|---|---|---|---|")
    equal = compared = 0
    for name in args.only or list(model_zoo.ZOO):
        model, example = _planted(name)
        doors = ["torch"] + ([] if args.no_onnx else ["onnx"])
        for door in doors:
            start = time.perf_counter()
            try:
                if door == "torch":
                    seen = lit.inspect(model, example, 1e-6, 1)
                    written = layers_of_module(lit.prune(model, example, 1e-6, 1).model)
                else:
                    with tempfile.TemporaryDirectory() as tmp:
                        path = Path(tmp) / "m.onnx"
                        torch.onnx.export(model, (example,), str(path), dynamo=False, opset_version=17,
                                          input_names=["input"])
                        seen = lit.inspect(path, threshold=1e-6, round_to=1)
                        written = layers_of_onnx(lit.prune(path, threshold=1e-6, round_to=1).model)
            except LitBug as exc:  # LIT's own failure: counted, and the bench goes on
                print(f"| {name} | {door} | INTERNAL ERROR: {str(exc)[:80]} | | | **no** | |", flush=True)
                compared += 1
                continue
            except LitError as exc:
                print(f"| {name} | {door} | refused: {str(exc)[:80]} | | | | |", flush=True)
                continue
            said, has, layers, differ = _compare(seen, written)
            compared += 1
            equal += not differ and layers > 0
            verdict = "yes" if not differ and layers else f"**no** ({', '.join(differ[:3])})"
            print(f"| {name} | {door} | {layers} | {said:,} | {has:,} | {verdict} | {time.perf_counter() - start:.1f} |",
                  flush=True)
    print(f"\n{equal} of {compared} rows: inspect's 'prune keeps' is what the pruned model has, layer by layer")


if __name__ == "__main__":
    main()

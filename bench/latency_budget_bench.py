"""Latency as the budget (issue 40): ``lit.prune(model, x, budget=lit.Budget.latency_ms(T))`` on the bundled SHG
and two zoo models, T at 50% and 30% of each original's measured latency (2 threads, hot).

Per row: the target, what the search measured for the plan it chose and what it had predicted before measuring
it, then the chosen plan re-measured independently (its own export, alternating blocks against the original,
in the same regime, the same exporter): within 5% of the target and at most the target is the goal; a
prediction within 10% of the measurement. Run it on an otherwise idle machine.

    python bench/latency_budget_bench.py [--repeats 50]
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
import warnings
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

import lit  # noqa: E402
from lit.cost.timing import Timing, file_latencies  # noqa: E402
from lit.onnx.io import export_deployed  # noqa: E402
from lit.onnx.runtime import HOT  # noqa: E402

import model_zoo  # noqa: E402


def models():
    loaded = lit.load(lit.EXAMPLE_MODEL)
    yield "bundled SHG", loaded.module, torch.randn(loaded.input_shape)
    for name in ("tv/resnet18", "tv/mobilenet_v2"):
        build, shape = model_zoo.ZOO[name]
        torch.manual_seed(0)
        yield name, model_zoo.randomize_norms(build()), torch.randn(shape)


def deployed_ms(named: dict, x, repeats: int) -> dict[str, float]:
    """Each model exported deployed by the exporter the search times with (TorchScript-based), timed hot in
    alternating blocks."""
    with tempfile.TemporaryDirectory() as tmp:
        paths = {name: Path(tmp) / f"{name}.onnx" for name in named}
        for name, model in named.items():
            export_deployed(model, x, paths[name], exporter="torchscript")
        return {name: s * 1e3 for name, s in file_latencies(paths, x, repeats).items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=50)
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    print(f"timing: {Timing(HOT, 2, 1, args.repeats).describe()}")
    print("| model | original ms | target ms | chosen: MACs left, round-to | search measured | predicted | "
          "re-measured | re-measured / target | search s |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, model, x in models():
        original = deployed_ms({"original": model}, x, args.repeats)["original"]
        for share in (0.5, 0.3):
            target = original * share
            start = time.perf_counter()
            try:
                result = lit.prune(model, x, budget=lit.Budget.latency_ms(target))
            except lit.LitError as exc:
                print(f"| {name} | {original:.2f} | {target:.2f} | refused: {exc} | | | | | |")
                continue
            seconds = time.perf_counter() - start
            chosen = result.latency.chosen
            again = deployed_ms({"original": model, "pruned": result.model}, x, args.repeats)
            predicted = f"{chosen.predicted_ms:.2f}" if chosen.predicted_ms else "-"
            print(f"| {name} | {original:.2f} | {target:.2f} | {result.macs_after / result.macs_before:.0%}, "
                  f"{result.plan.round_to} | {chosen.ms:.2f} | {predicted} | {again['pruned']:.2f} | "
                  f"{again['pruned'] / target:.2f} | {seconds:.0f} |", flush=True)


if __name__ == "__main__":
    main()

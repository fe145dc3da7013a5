"""The narrowing ceiling (issue 29): how fast each model runs with every prunable channel class removed,
against itself, in ONNX Runtime on this machine — what pruning widths can reach at most here.

    python bench/ceiling_bench.py [--models example tv/resnet18 ... yolov8n.yaml] [--repeats 100]

``lit.cost.ceiling.narrowing_ceiling`` per model (what ``lit inspect --time`` prints): the model and its narrowest
networks (every prunable class removed, widths rounded up to 1, 8 and 16), each exported as ``lit export``
writes it, all ORT optimizations, 2 threads, paired in one process; the fastest is the ceiling. Models:
"example" is the bundled SHG (a real image at 128x128), zoo names are tests/model_zoo.py's (random init,
their zoo input), ``*.yaml`` Ultralytics' (``pip install ultralytics``, 320x320). Run it on an otherwise idle
machine; a 2-thread latency here drifts by about 15% within a minute, so the ratio moves between runs.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))
from lit.cost.ceiling import narrowing_ceiling  # noqa: E402

DEFAULT = ["example", "tv/resnet18", "tv/googlenet", "tv/efficientnet_b0", "tv/densenet121", "tv/mobilenet_v2",
           "timm/res2net50_14w_8s", "timm/ghostnet_100", "timm/mobilevit_xxs", "yolov8n.yaml", "yolo11n.yaml"]


def build(name: str) -> tuple[torch.nn.Module, torch.Tensor]:
    if name == "example":
        from lit import EXAMPLE_MODEL, load

        from examples.evaluate import VALIDATION_SEED
        from examples.synthetic_pose import batch

        return load(EXAMPLE_MODEL).module, batch(1, VALIDATION_SEED, size=128)[0]
    if name.endswith(".yaml"):
        import yolo_models

        with yolo_models.quiet():
            return yolo_models.build(name).eval(), torch.randn(yolo_models.input_shape(name, 320))
    import model_zoo

    builder, shape = model_zoo.ZOO[name]
    return builder().eval(), torch.randn(shape)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="*", default=DEFAULT)
    parser.add_argument("--repeats", type=int, default=100)
    args = parser.parse_args()
    torch.set_num_threads(2)
    print("| model | model ms | narrowest ms | ceiling | fastest rounding | its MACs | with depth ms | depth ceiling "
          "| seconds |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name in args.models:
        start = time.perf_counter()
        model, example = build(name)
        ceiling = narrowing_ceiling(model, example, threads=2, repeats=args.repeats, depth=True)
        if ceiling is None:
            print(f"| {name} | no narrowest network could be exported | | | | | |", flush=True)
            continue
        deep = (f"{ceiling.depth_ms:.2f} | {ceiling.model_ms / ceiling.depth_ms:.1f}x" if ceiling.depth_ms
                else "not exported | ")
        print(f"| {name} | {ceiling.model_ms:.2f} | {ceiling.narrowest_ms:.2f} | {ceiling.speedup:.1f}x | "
              f"{ceiling.round_to} | {ceiling.macs_share:.1%} | {deep} | {time.perf_counter() - start:.0f} |",
              flush=True)


if __name__ == "__main__":
    main()

"""Parity of the ONNX prune with the torch prune (issue 27): each model with dead channels planted, pruned
by ``lit.prune`` in PyTorch, and then exported by both exporters (TorchScript-based with constant folding on
and off, torch.export-based as ``lit export --no-merge`` writes it) and pruned as ONNX at the same threshold.

    python bench/onnx_parity_bench.py [--models tv/resnet18 timm/resnet18 ...] [--yolo yolov8n.yaml ...]

Prints, per model and exporter: the share of parameters the torch prune removes, the share of its layers'
parameters the ONNX prune removes (counted on LIT's import, where every layer's tensors count once for it, as
torch counts them) and of the file's float weights (an exporter that writes one tensor for equal ones, the
BatchNorm vectors of a random init, counts it once there), the output
change (ONNX Runtime, the file as given vs pruned) and the outcome (exact, refused with its reason, or an
internal error). Ultralytics (AGPL-3.0, a bench extra, never a LIT dependency) plants as issue 26 does:
40% of the conv+BN blocks with half their channels zero, their readers' columns zeroed where the input
channel is exactly zero on random inputs.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import onnx
import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
import lit  # noqa: E402
from lit.errors import LitBug, LitError  # noqa: E402
from lit.onnx.prune_file import prune_onnx  # noqa: E402

import yolo_models  # noqa: E402
from model_zoo import ZOO, import_vision, plant_dead_channels, randomize_norms  # noqa: E402

EXPORTS = ("torchscript-folded", "torchscript", "dynamo")
DEFAULT = ["tv/resnet18", "tv/mobilenet_v2", "tv/efficientnet_b0", "tv/regnet_x_400mf", "timm/resnet18",
           "timm/mobilenetv3_large_100", "timm/cspresnet50", "timm/ghostnet_100"]


def export(model: nn.Module, x: torch.Tensor, path: Path, how: str) -> None:
    if how == "dynamo":
        lit.export_onnx(model, x, path, exporter="dynamo", fold=False)
        return
    torch.onnx.export(model, (x,), str(path), dynamo=False, do_constant_folding=how == "torchscript-folded",
                      opset_version=17, input_names=["input"], dynamic_axes={"input": {0: "batch"}})


def row(name: str, model: nn.Module, x: torch.Tensor, folder: Path) -> None:
    params = sum(p.numel() for p in model.parameters())
    try:
        torch_removed = 1 - sum(p.numel() for p in lit.prune(model, x, 1e-6, 1).model.parameters()) / params
        torch_text = f"{torch_removed:.1%}"
    except LitError as exc:
        torch_text = f"refused ({str(exc)[:60]})"
    for how in EXPORTS:
        path = folder / f"{name.replace('/', '_')}.{how}.onnx"
        try:
            export(model, x, path, how)
        except Exception as exc:  # the exporter's refusal, not LIT's
            print(f"| {name} | {how} | {torch_text} | export failed: {str(exc)[:60]} | | | |")
            continue
        start = time.perf_counter()
        try:
            result = prune_onnx(onnx.load(str(path)), None, 1e-6, 1)
            outcome = "exact"
            layers = f"{1 - result.result.params_after / result.result.params_before:.1%}"
            removed = f"{layers} | {1 - result.weights_after / result.weights_before:.1%}"
            change = f"{result.result.max_output_change:.1e}"
        except LitBug as exc:
            outcome, removed, change = f"INTERNAL ERROR ({str(exc)[:80]})", " | ", ""
        except LitError as exc:
            outcome, removed, change = f"refused ({str(exc)[:80]})", " | ", ""
        except Exception as exc:
            outcome, removed, change = f"INTERNAL ERROR ({type(exc).__name__}: {str(exc)[:80]})", " | ", ""
        seconds = time.perf_counter() - start
        print(f"| {name} | {how} | {torch_text} | {removed} | {change} | {outcome} | {seconds:.1f} |", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="*", default=DEFAULT)
    parser.add_argument("--yolo", nargs="*", default=[])
    args = parser.parse_args()
    print("| model | exporter | torch prune removes | ONNX prune removes (layers) | (file weights) | output change "
          "| outcome | prune s |")
    print("|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as folder:
        for name in args.models:
            builder, shape = ZOO[name]
            torch.manual_seed(0)
            model = randomize_norms(builder().eval(), 0)
            x = torch.randn(*shape)
            plant_dead_channels(model, x)
            row(name, model, x, Path(folder))
        if args.yolo:
            import_vision("torchvision")  # Ultralytics imports it; its compiled ops are not needed here
            for name in args.yolo:
                model = yolo_models.build(name)
                x = torch.randn(1, 3, 64, 64)
                yolo_models.plant(model, x.shape)
                row(name, model, x, Path(folder))


if __name__ == "__main__":
    main()

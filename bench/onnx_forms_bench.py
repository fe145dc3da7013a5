"""One model, one answer, whichever door (issue 36): each model with dead channels planted, pruned by
``lit.prune`` in PyTorch, then exported (TorchScript-based, opset 17, dynamic batch) and rewritten the ways
users' files are: onnxslim (Ultralytics' ``export(simplify=True)``), onnx-simplifier, ONNX Runtime's
offline optimization at BASIC and EXTENDED, float16 (onnxconverter-common, keep_io_types; and the model itself in
float16 through the exporter, as Ultralytics' export(half=True) writes on a GPU), opsets 11 and 21; each file pruned
as ONNX at the same threshold (1e-6, round-to 1).

    python bench/onnx_forms_bench.py [--models tv/resnet18 ...] [--yolo yolov8n.yaml ...] [--plant readers|producers|constants]
                                     [--forms plain float16 half-export ...]

``--plant readers`` zeroes readers' columns (as the zoo bench does); ``producers`` zeroes BatchNorm weight and
bias of 40% of the channels, readers untouched; ``constants`` zeroes the weight and sets the bias in [0.1, 0.5]
(what network slimming leaves: a constant channel, removable where its readers fold it into their biases). Prints per model and form: the
share of weights each prune removes (torch: parameters; ONNX: float weights in the file), the output change
(ONNX Runtime, the file as given vs pruned), the outcome, and the prune's time against the torch prune's,
both in this process (machine otherwise idle for the time column to mean anything).
"""
from __future__ import annotations

import argparse
import copy
import sys
import tempfile
import time
from pathlib import Path

import onnx
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
import lit  # noqa: E402
from lit.errors import LitBug, LitError  # noqa: E402
from lit.onnx.prune_file import prune_onnx  # noqa: E402

import yolo_models  # noqa: E402
from model_zoo import ZOO, import_vision, plant_dead_channels, randomize_norms  # noqa: E402

DEFAULT = ["tv/resnet18", "tv/mobilenet_v2", "tv/efficientnet_b0", "tv/densenet121", "tv/convnext_tiny"]


def _ort(level_name: str):
    def optimize(src: Path, dst: Path) -> None:
        import onnxruntime

        options = onnxruntime.SessionOptions()
        options.graph_optimization_level = getattr(onnxruntime.GraphOptimizationLevel, level_name)
        options.optimized_model_filepath = str(dst)
        onnxruntime.InferenceSession(str(src), options, providers=["CPUExecutionProvider"])
    return optimize


def _slim(src: Path, dst: Path) -> None:
    import onnxslim

    onnx.save(onnxslim.slim(onnx.load(str(src))), str(dst))


def _simplify(src: Path, dst: Path) -> None:
    import onnxsim

    onnx.save(onnxsim.simplify(onnx.load(str(src)))[0], str(dst))


def _half(src: Path, dst: Path) -> None:
    from onnxconverter_common import float16

    onnx.save(float16.convert_float_to_float16(onnx.load(str(src)), keep_io_types=True), str(dst))


# "half-export": the model itself in float16 through the exporter, input too (Ultralytics' export(half=True) on a GPU)
FORMS = {"plain": None, "onnxslim": _slim, "onnxsim": _simplify, "ort-basic": _ort("ORT_ENABLE_BASIC"),
         "ort-extended": _ort("ORT_ENABLE_EXTENDED"), "float16": _half, "half-export": "half", "opset11": 11,
         "opset21": 21}


def plant_producers(model: torch.nn.Module, fraction: float = 0.4, seed: int = 0, constant: bool = False) -> None:
    """BatchNorm weight zero on ``fraction`` of each BatchNorm's channels, and bias zero (or, ``constant``, a bias
    in [0.1, 0.5]: the channel is then a non-zero constant, what network slimming's L1 on the weight leaves)."""
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d) and m.affine:
                dead = torch.rand(m.num_features, generator=generator) < fraction
                m.weight[dead] = 0.0
                m.bias[dead] = 0.1 + 0.4 * torch.rand(int(dead.sum()), generator=generator) if constant else 0.0


def plant(model: torch.nn.Module, x: torch.Tensor, how: str, yolo: bool = False) -> None:
    if how == "readers":
        yolo_models.plant(model, x.shape) if yolo else plant_dead_channels(model, x)
    else:
        plant_producers(model, constant=how == "constants")


def export(model, x, path: Path, opset: int = 17) -> None:
    torch.onnx.export(model, (x,), str(path), dynamo=False, opset_version=opset, input_names=["input"],
                      dynamic_axes={"input": {0: "batch"}})


def row(name: str, model, x, folder: Path, forms: list[str]) -> None:
    params = sum(p.numel() for p in model.parameters())
    start = time.perf_counter()
    torch_removed = 1 - sum(p.numel() for p in lit.prune(model, x, 1e-6, 1).model.parameters()) / params
    torch_seconds = time.perf_counter() - start
    print(f"| {name} | torch | {torch_removed:.1%} | | exact | {torch_seconds:.1f} s |", flush=True)
    plain = folder / "plain.onnx"
    export(model, x, plain)
    for form in forms:
        how, path = FORMS[form], folder / f"{form}.onnx"
        try:
            if how is None:
                path = plain
            elif how == "half":
                export(copy.deepcopy(model).half(), x.half(), path)
            elif isinstance(how, int):
                export(model, x, path, how)
            else:
                how(plain, path)
        except Exception as exc:  # the tool's own failure, not LIT's
            print(f"| {name} | {form} | | | tool failed: {str(exc)[:60]} | |")
            continue
        start = time.perf_counter()
        try:
            result = prune_onnx(onnx.load(str(path)), None, 1e-6, 1)
            removed = f"{1 - result.weights_after / result.weights_before:.1%}"
            outcome, change = "exact", f"{result.result.max_output_change:.1e}"
        except LitBug as exc:
            outcome, removed, change = f"INTERNAL ERROR ({str(exc)[:80]})", "", ""
        except LitError as exc:
            outcome, removed, change = f"refused ({str(exc)[:80]})", "", ""
        except Exception as exc:
            outcome, removed, change = f"INTERNAL ERROR ({type(exc).__name__}: {str(exc)[:80]})", "", ""
        seconds = time.perf_counter() - start
        print(f"| {name} | {form} | {removed} | {change} | {outcome} | {seconds:.1f} s ({seconds / torch_seconds:.1f}x) |",
              flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="*", default=DEFAULT)
    parser.add_argument("--yolo", nargs="*", default=[])
    parser.add_argument("--plant", choices=("readers", "producers", "constants"), default="readers")
    parser.add_argument("--forms", nargs="*", default=list(FORMS), choices=list(FORMS))
    args = parser.parse_args()
    print("| model | form | weights removed | output change | outcome | prune time (vs torch) |")
    print("|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as folder:
        for name in args.models:
            builder, shape = ZOO[name]
            torch.manual_seed(0)
            model = randomize_norms(builder().eval(), 0)
            x = torch.randn(*shape)
            plant(model, x, args.plant)
            row(name, model, x, Path(folder), args.forms)
        if args.yolo:
            import_vision("torchvision")  # Ultralytics imports it; its compiled ops are not needed here
            for name in args.yolo:
                model = yolo_models.build(name)
                x = torch.randn(1, 3, 320, 320)
                plant(model, x, args.plant, yolo=True)
                row(name, model, x, Path(folder), args.forms)


if __name__ == "__main__":
    main()

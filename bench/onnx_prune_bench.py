"""Pruning ONNX files directly (issue 21): files written by torch's own exporters, and trained networks
nobody here wrote.

    python bench/onnx_prune_bench.py [--repeats 30]

Rows:
- torchvision ResNet-18 and MobileNetV2 (random init, BatchNorm statistics randomized) with dead
  channels planted in every reader, exported by torch's TorchScript-based and torch.export-based
  exporters with their defaults (BatchNorm folded by the exporter), pruned at a threshold only exact
  zeros pass;
- the trained PaddleOCR models in the rapidocr-onnxruntime wheel (det, cls, rec: weights in
  Constant nodes, dynamic spatial dims), pruned at the default threshold 0.05;
both at `lit prune`'s default round-to 8 (the channels given back are zero ones: still exact).
Columns: weights and conv/linear output channels before -> after, prune time (import, plan,
write-back, both proofs), the largest output change against the input file in ONNX Runtime (at the
values the proofs compare), and ONNX Runtime latency before/after (all optimizations on, 2
threads, in alternating blocks in one process, hot: a ratio, measured with the machine otherwise idle).
"""
from __future__ import annotations

import argparse
import contextlib
import importlib.util
import io
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import onnx
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from lit.cost.timing import blocked  # noqa: E402
from lit.onnx.io import ort_session  # noqa: E402
from lit.onnx.prune_file import onnx_input_shapes, prune_onnx, weight_count  # noqa: E402

import model_zoo  # noqa: E402


def channels(proto) -> int:
    """Output channels of every Conv, ConvTranspose and Gemm/MatMul by a constant."""
    from lit.onnx.access import OnnxGraph

    constants = OnnxGraph(proto).constants
    total = 0
    for node in proto.graph.node:
        weight = constants.get(node.input[1]) if len(node.input) > 1 else None
        if weight is None or weight.ndim < 2:
            continue
        if node.op_type == "Conv":
            total += weight.shape[0]
        elif node.op_type == "ConvTranspose":
            total += weight.shape[1]
        elif node.op_type in ("Gemm", "MatMul"):
            transposed = any(a.name == "transB" and a.i for a in node.attribute)
            total += weight.shape[0] if transposed else weight.shape[1]
    return total


def planted(name: str, path: Path, dynamo: bool) -> tuple[Path, None, float]:
    builder, shape = model_zoo.ZOO[name]
    torch.manual_seed(0)
    model = model_zoo.randomize_norms(builder().eval(), 0)
    example = torch.randn(*shape)
    model_zoo.plant_dead_channels(model, example)
    kwargs = dict(dynamic_shapes=({0: torch.export.Dim("batch")},)) if dynamo else dict(
        dynamic_axes={"input": {0: "batch"}, "output": {0: "batch"}})
    with contextlib.redirect_stdout(io.StringIO()):  # the torch.export-based exporter reports its steps
        torch.onnx.export(model, (example,), str(path), dynamo=dynamo, input_names=["input"],
                          output_names=["output"], **kwargs)
    return path, None, 1e-6


def ocr(file: str, shape: tuple[int, ...]):
    spec = importlib.util.find_spec("rapidocr_onnxruntime")
    if spec is None:
        return None
    return Path(spec.submodule_search_locations[0]) / "models" / file, shape, 0.05


def latency(proto, shape):
    session = ort_session(proto.SerializeToString(), optimize=True, threads=2)
    feed = {session.get_inputs()[0].name: np.random.default_rng(0).standard_normal(shape).astype(np.float32)}
    return lambda: session.run(None, feed)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=30)
    args = parser.parse_args()
    print("| file | exporter / source | weights | channels | prune s | output change | ORT ms before -> after | speedup |")
    print("|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        cases = []
        if model_zoo.available():
            for name in ("tv/resnet18", "tv/mobilenet_v2"):
                for dynamo in (False, True):
                    path = Path(tmp) / f"{name.replace('/', '_')}_{dynamo}.onnx"
                    cases.append((name, "torch.export" if dynamo else "TorchScript", lambda n=name, p=path, d=dynamo:
                                  planted(n, p, d)))
        for file, shape in (("ch_PP-OCRv4_det_infer.onnx", (1, 3, 320, 320)),
                            ("ch_ppocr_mobile_v2.0_cls_infer.onnx", (1, 3, 48, 192)),
                            ("ch_PP-OCRv4_rec_infer.onnx", (1, 3, 48, 320))):
            cases.append((file.split("_infer")[0], "PaddleOCR (rapidocr-onnxruntime)", lambda f=file, s=shape: ocr(f, s)))
        for name, source, make in cases:
            made = make()
            if made is None:
                continue
            path, shape, threshold = made
            proto = onnx.load(str(path))
            start = time.perf_counter()
            done = prune_onnx(proto, shape, threshold, round_to=8)  # lit prune's default
            seconds = time.perf_counter() - start
            (shape,) = onnx_input_shapes(proto, shape)
            times = blocked({"before": latency(proto, shape),
                            "after": latency(done.proto, shape)}, args.repeats)
            w0, w1, c0, c1 = weight_count(proto), weight_count(done.proto), channels(proto), channels(done.proto)
            print(f"| {name} | {source} | {w0:,} -> {w1:,} ({1 - w1 / w0:.0%} fewer) | {c0:,} -> {c1:,} | "
                  f"{seconds:.1f} | {done.result.max_output_change:.1e} | {1e3 * times['before']:.2f} -> "
                  f"{1e3 * times['after']:.2f} | {times['before'] / times['after']:.2f}x |", flush=True)


if __name__ == "__main__":
    main()

"""Sparsity inside Ultralytics' own trainer (issue 29): yolov8n and yolo11n trained from their yaml on a
synthetic detection set (tests/yolo_models.write_dataset: bright rectangles of two classes on noise), dense
and with ``lit.sparsity.ultralytics_callbacks(target_macs=0.5)``, the same epochs and settings; the LIT run's
best.pt (Ultralytics' EMA copy) pruned by ``lit prune`` at exact zeros.

    pip install ultralytics==8.4.190       (AGPL-3.0: a bench extra, never a LIT dependency)
    python bench/yolo_sparsity_bench.py [--models yolov8n.yaml yolo11n.yaml] [--epochs 30] [--images 96]

Prints per model: mAP50 on the validation images of the dense run, of the LIT run, and of its pruned file
(Ultralytics' own val), MACs, the prune's output change, and ONNX Runtime latency of dense vs pruned (both
exported as ``lit export`` writes them (BatchNorm merged, folding on), all optimizations, 2 threads, alternating blocks in one process, hot). CPU only;
run it on an otherwise idle machine.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
import lit  # noqa: E402
from lit.cost.timing import blocked  # noqa: E402
from lit.formats.checkpoint import save  # noqa: E402
from lit.onnx.io import export_deployed  # noqa: E402
from lit.onnx.runtime import ort_session  # noqa: E402

import yolo_models  # noqa: E402


def train(name: str, data: Path, folder: Path, run: str, epochs: int, imgsz: int, callbacks=None) -> Path:
    from ultralytics import YOLO

    model = YOLO(name)
    for event, callback in (callbacks or {}).items():
        model.add_callback(event, callback)
    model.train(data=str(data), epochs=epochs, imgsz=imgsz, batch=8, nbs=8, workers=0, device="cpu",
                project=str(folder), name=run, exist_ok=True, plots=False, amp=False, verbose=False, seed=0)
    return folder / run / "weights" / "best.pt"


def map50(weights: Path, data: Path, imgsz: int) -> float:
    from ultralytics import YOLO

    return float(YOLO(str(weights)).val(data=str(data), imgsz=imgsz, batch=8, workers=0, device="cpu", plots=False,
                                         verbose=False).box.map50)


def latency(dense: Path, slim: Path, imgsz: int, folder: Path) -> tuple[float, float]:
    x = torch.randn(1, 3, imgsz, imgsz)
    paths = []
    for weights in (dense, slim):
        model = lit.load(weights, trust_pickle=True).module
        path = folder / f"{weights.parent.parent.name}.onnx"
        export_deployed(model, x, path)
        paths.append(path)
    sessions = [ort_session(p, optimize=True, threads=2) for p in paths]
    feed = {sessions[0].get_inputs()[0].name: x.numpy()}
    times = blocked({"dense": lambda: sessions[0].run(None, feed), "slim": lambda: sessions[1].run(None, feed)}, 30)
    return times["dense"], times["slim"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="*", default=["yolov8n.yaml", "yolo11n.yaml"])
    parser.add_argument("--epochs", type=int, default=30)
    parser.add_argument("--images", type=int, default=96)
    parser.add_argument("--imgsz", type=int, default=96)
    args = parser.parse_args()
    if not yolo_models.available():
        sys.exit("yolo_sparsity_bench needs ultralytics installed (pip install ultralytics==8.4.190)")
    print("| model | mAP50 dense | mAP50 LIT (50% MACs) | mAP50 pruned | MACs dense -> pruned | output change "
          "| ORT ms dense -> pruned | speedup |")
    print("|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp, yolo_models.quiet(), yolo_models.pure_torch_nms():
        folder = Path(tmp)
        data = yolo_models.write_dataset(folder / "data", images=args.images, size=args.imgsz)
        for name in args.models:
            stem = name.removesuffix(".yaml")
            dense = train(name, data, folder, f"{stem}-dense", args.epochs, args.imgsz)
            callbacks = lit.sparsity.ultralytics_callbacks(target_macs=0.5)
            sparse = train(name, data, folder, f"{stem}-lit", args.epochs, args.imgsz, callbacks)
            loaded = lit.load(sparse, trust_pickle=True)
            x = torch.randn(1, 3, args.imgsz, args.imgsz, generator=torch.Generator().manual_seed(0))
            result = lit.prune(loaded.module, x, threshold=1e-9)
            slim = folder / f"{stem}-slim" / "weights" / "best.pt"
            slim.parent.mkdir(parents=True)
            save(loaded.saved_like(result.model, x.shape), slim)
            scores = [map50(w, data, args.imgsz) for w in (dense, sparse, slim)]
            before, after = latency(dense, slim, args.imgsz, folder)
            print(f"| {stem} | {scores[0]:.3f} | {scores[1]:.3f} | {scores[2]:.3f} | {result.macs_before / 1e6:.0f}M -> "
                  f"{result.macs_after / 1e6:.0f}M ({result.macs_after / result.macs_before:.0%}) "
                  f"| {result.max_output_change:.1e} | {before * 1e3:.2f} -> {after * 1e3:.2f} | {before / after:.2f}x |",
                  flush=True)


if __name__ == "__main__":
    main()

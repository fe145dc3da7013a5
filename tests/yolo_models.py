"""Ultralytics YOLO as its users hold it, for tests and benchmarks (issue 26): models built from the yaml
files of the installed Ultralytics (random init, nothing downloaded), dead channels planted as the issue
plants them, and a tiny synthetic detection data set in YOLO format.

Ultralytics is AGPL-3.0: a test/bench extra, never a LIT dependency and never imported by ``lit``.
"""
from __future__ import annotations

import contextlib
import importlib.util
from pathlib import Path

import numpy as np
import torch
from torch import nn

# the 16 architectures of issue 26: (yaml name, input shape)
ARCHITECTURES = [
    "yolov5nu.yaml", "yolov6n.yaml", "yolov8n.yaml", "yolov8s.yaml", "yolov9t.yaml", "yolov10n.yaml",
    "yolo11n.yaml", "yolo12n.yaml", "yolo26n.yaml", "yolov8n-seg.yaml", "yolov8n-pose.yaml", "yolov8n-obb.yaml",
    "yolov8n-cls.yaml", "yolo11n-seg.yaml", "yolo11n-pose.yaml", "rtdetr-l.yaml",
]


def available() -> bool:
    return importlib.util.find_spec("ultralytics") is not None


def input_shape(name: str, size: int = 320) -> tuple[int, int, int, int]:
    return (1, 3, 224, 224) if "-cls" in name else (1, 3, size, size)


def build(name: str, seed: int = 0) -> nn.Module:
    """The Ultralytics model object (DetectionModel, SegmentationModel, ...) of a yaml, in eval mode, its random
    init drawn from ``seed`` (the caller's random state is left as it was), so every run plants alike."""
    from ultralytics import RTDETR, YOLO

    with quiet(), torch.random.fork_rng():
        torch.manual_seed(seed)
        return (RTDETR if name.startswith("rtdetr") else YOLO)(name).model.eval()


@contextlib.contextmanager
def quiet():
    """Ultralytics' logger at warnings only."""
    from ultralytics.utils import LOGGER

    level = LOGGER.level
    LOGGER.setLevel(40)
    try:
        yield
    finally:
        LOGGER.setLevel(level)


def conv_bn_blocks(model: nn.Module) -> dict[str, nn.Module]:
    """Every module with a ``conv`` (Conv2d) and a ``bn`` (BatchNorm2d): Ultralytics' Conv and its kin."""
    return {name: m for name, m in model.named_modules()
            if isinstance(getattr(m, "conv", None), nn.Conv2d) and isinstance(getattr(m, "bn", None), nn.BatchNorm2d)}


def plant(model: nn.Module, shape, fraction: float = 0.4, seed: int = 0, readers: bool = True) -> dict[str, list[int]]:
    """Make ``fraction`` of the conv+BN blocks have half their output channels exactly zero (BatchNorm weight
    and bias 0: the activation after it gives 0); with ``readers``, also zero every plain conv's input
    columns where its input channel is exactly zero on two random inputs. Returns BN name -> planted channels."""
    generator = torch.Generator().manual_seed(seed)
    planted: dict[str, list[int]] = {}
    with torch.no_grad():
        for name, block in conv_bn_blocks(model).items():
            if torch.rand(1, generator=generator).item() < fraction:
                dead = torch.randperm(block.bn.num_features, generator=generator)[: block.bn.num_features // 2]
                block.bn.weight[dead] = 0
                block.bn.bias[dead] = 0
                planted[f"{name}.bn"] = sorted(dead.tolist())
        if readers:
            _zero_readers_of_zero_inputs(model, shape)
    return planted


def _zero_readers_of_zero_inputs(model: nn.Module, shape) -> None:
    seen: dict[nn.Module, torch.Tensor] = {}

    def record(conv, args):
        peak = args[0].abs().amax(dim=(0, 2, 3))
        seen[conv] = torch.maximum(seen.get(conv, torch.zeros_like(peak)), peak)

    hooks = [c.register_forward_pre_hook(record) for c in model.modules() if isinstance(c, nn.Conv2d) and c.groups == 1]
    for s in range(2):
        model(torch.randn(*shape, generator=torch.Generator().manual_seed(100 + s)))
    for hook in hooks:
        hook.remove()
    for conv, peak in seen.items():
        conv.weight[:, peak == 0] = 0


def planted_removed(planted: dict[str, list[int]], keep: dict[str, list[int]]) -> tuple[int, int]:
    """(planted channels, how many of them a plan removed): ``keep`` is the plan's kept positions per layer."""
    total = sum(len(v) for v in planted.values())
    removed = sum(len(set(v) - set(keep[name])) for name, v in planted.items() if name in keep)
    return total, removed


@contextlib.contextmanager
def pure_torch_nms():
    """``torchvision.ops.nms`` replaced, for the duration, by Ultralytics' own pure-torch ``TorchNMS.nms``:
    torchvision's compiled ops are not built for the CPU torch wheel used here, and Ultralytics' predict,
    val and train call ``torchvision.ops.nms`` (torchvision imported with tests/model_zoo.import_vision)."""
    from model_zoo import import_vision

    torchvision = import_vision("torchvision")
    from ultralytics.utils.nms import TorchNMS

    original = torchvision.ops.nms
    torchvision.ops.nms = TorchNMS.nms
    try:
        yield
    finally:
        torchvision.ops.nms = original


def write_dataset(root: Path, images: int = 8, size: int = 64, seed: int = 0) -> Path:
    """A tiny detection set in YOLO format (bright rectangles of two classes on noise) and its data yaml."""
    from PIL import Image

    rng = np.random.default_rng(seed)
    for split in ("train", "val"):
        (root / "images" / split).mkdir(parents=True, exist_ok=True)
        (root / "labels" / split).mkdir(parents=True, exist_ok=True)
        for index in range(images):
            picture = rng.integers(0, 60, (size, size, 3), dtype=np.uint8)
            lines = []
            for _ in range(int(rng.integers(1, 3))):
                cls = int(rng.integers(0, 2))
                w, h = rng.integers(size // 6, size // 2, 2)
                x0, y0 = rng.integers(0, size - w), rng.integers(0, size - h)
                picture[y0:y0 + h, x0:x0 + w] = (230, 40, 40) if cls == 0 else (40, 230, 40)
                lines.append(f"{cls} {(x0 + w / 2) / size:.5f} {(y0 + h / 2) / size:.5f} {w / size:.5f} {h / size:.5f}")
            Image.fromarray(picture).save(root / "images" / split / f"{index}.png")
            (root / "labels" / split / f"{index}.txt").write_text("\n".join(lines) + "\n")
    data = root / "data.yaml"
    data.write_text(f"path: {root}\ntrain: images/train\nval: images/val\nnames:\n  0: red\n  1: green\n")
    return data

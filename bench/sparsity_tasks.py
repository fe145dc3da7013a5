"""The tasks of bench/sparsity_bench.py: data that installs offline, models written here, a plain loop.

- ``digits``: scikit-learn's handwritten digits (1,797 real 8x8 scans, shipped in its wheel), 10
  classes, a fixed 1,347 / 450 split, 440 steps of batch 64; metric: test accuracy (%).
- ``pose``: the synthetic depth + IR pose data of examples/synthetic_pose.py at 64x64, 8 heatmaps, 1,000 steps;
  metric: PCKh@0.5 (%) on 200 held-out samples (examples/evaluate.py).

Models take a width multiplier, so that the same design narrowed to a budget can be trained from
scratch: a BatchNorm ResNet (``resnet``), a MobileNetV2-style net of depthwise inverted residuals
(``mobilenet``), LIT's Stacked Hourglass (``shg``).
"""
from __future__ import annotations

import math
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from lit.models.hourglass import StackedHourglass  # noqa: E402


def _w(channels: int, width: float) -> int:
    return max(1, round(channels * width))


def _bn_conv(cin: int, cout: int, kernel: int = 3, stride: int = 1, groups: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, kernel, stride, kernel // 2, groups=groups, bias=False),
                         nn.BatchNorm2d(cout))


class BasicBlock(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int):
        super().__init__()
        self.conv1, self.conv2 = _bn_conv(cin, cout, 3, stride), _bn_conv(cout, cout)
        self.skip = _bn_conv(cin, cout, 1, stride) if stride != 1 or cin != cout else nn.Identity()

    def forward(self, x):
        return F.relu(self.conv2(F.relu(self.conv1(x))) + self.skip(x))


class ResNet(nn.Module):
    """CIFAR-style ResNet: stem, three stages of two basic blocks (16-32-64 at width 1), pooled linear head."""

    def __init__(self, width: float = 1.0, classes: int = 10, in_channels: int = 1):
        super().__init__()
        c1, c2, c3 = _w(16, width), _w(32, width), _w(64, width)
        self.stem = _bn_conv(in_channels, c1)
        self.stages = nn.Sequential(BasicBlock(c1, c1, 1), BasicBlock(c1, c1, 1), BasicBlock(c1, c2, 2),
                                    BasicBlock(c2, c2, 1), BasicBlock(c2, c3, 2), BasicBlock(c3, c3, 1))
        self.fc = nn.Linear(c3, classes)

    def forward(self, x):
        return self.fc(self.stages(F.relu(self.stem(x))).mean((2, 3)))


class InvertedResidual(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int, expand: int = 4):
        super().__init__()
        mid = cin * expand
        self.expand, self.depthwise = _bn_conv(cin, mid, 1), _bn_conv(mid, mid, 3, stride, groups=mid)
        self.project = _bn_conv(mid, cout, 1)
        self.residual = stride == 1 and cin == cout

    def forward(self, x):
        y = self.project(F.relu6(self.depthwise(F.relu6(self.expand(x)))))
        return x + y if self.residual else y


class MobileNet(nn.Module):
    """MobileNetV2-style: stem, inverted residuals 16-24-32 (expansion 4, depthwise 3x3), 1x1 to 128, head."""

    def __init__(self, width: float = 1.0, classes: int = 10, in_channels: int = 1):
        super().__init__()
        c1, c2, c3, last = _w(16, width), _w(24, width), _w(32, width), _w(128, width)
        self.stem = _bn_conv(in_channels, c1)
        self.blocks = nn.Sequential(InvertedResidual(c1, c1, 1), InvertedResidual(c1, c2, 2),
                                    InvertedResidual(c2, c2, 1), InvertedResidual(c2, c3, 2),
                                    InvertedResidual(c3, c3, 1))
        self.last = _bn_conv(c3, last, 1)
        self.fc = nn.Linear(last, classes)

    def forward(self, x):
        return self.fc(F.relu6(self.last(self.blocks(F.relu6(self.stem(x))))).mean((2, 3)))


def shg(width: float = 1.0) -> StackedHourglass:
    """LIT's SHG, one stack, depth 3, 64 features (stem 16) at width 1; every width scaled alike."""
    stem_res = [_w(64, width), _w(32, width), _w(32, width)]
    return StackedHourglass(in_channels=2, joints=8, stacks=1, depth=3, features=_w(64, width), blocks=1,
                            stem=_w(16, width), widths={"stem_res1": stem_res, "stem_res2": stem_res})


@dataclass
class Task:
    name: str
    models: dict[str, Callable[[float], nn.Module]]
    train_x: torch.Tensor
    train_y: torch.Tensor
    batch_size: int
    steps: int
    loss: Callable[[nn.Module, torch.Tensor, torch.Tensor], torch.Tensor]
    metric: Callable[[nn.Module], float]
    lr: dict[str, float]  # per optimizer: what a user of this loop would start from
    output_layers: Callable[[nn.Module], list[nn.Module]]  # the layers Torch-Pruning must leave whole

    @property
    def example(self) -> torch.Tensor:
        return self.train_x[:1]

    def batches(self, seed: int):
        """An endless, seeded stream of training batches (the same for every run of one seed)."""
        generator = torch.Generator().manual_seed(seed)
        while True:
            order = torch.randperm(len(self.train_x), generator=generator)
            for start in range(0, len(order) - self.batch_size + 1, self.batch_size):
                index = order[start:start + self.batch_size]
                yield self.train_x[index], self.train_y[index]


def digits_task() -> Task:
    from sklearn.datasets import load_digits

    data = load_digits()
    x = torch.tensor(data.images, dtype=torch.float32).unsqueeze(1) / 16.0
    y = torch.tensor(data.target, dtype=torch.long)
    order = torch.randperm(len(x), generator=torch.Generator().manual_seed(0))
    test, train = order[:450], order[450:]
    mean, std = x[train].mean(), x[train].std()
    x = (x - mean) / std

    def accuracy(model: nn.Module) -> float:
        model.eval()
        with torch.no_grad():
            return 100.0 * float((model(x[test]).argmax(1) == y[test]).float().mean())

    return Task("digits", {"resnet": lambda w: ResNet(w), "mobilenet": lambda w: MobileNet(w)},
                x[train], y[train], 64, 440, lambda m, a, b: F.cross_entropy(m(a), b), accuracy,
                {"adam": 2e-3, "sgd": 0.05}, lambda m: [m.fc])


def pose_task(samples: int = 2048, size: int = 64) -> Task:
    from examples.evaluate import evaluate
    from examples.synthetic_pose import batch

    images, heatmaps, _ = batch(samples, seed=0, size=size)

    def loss(model, a, b):
        return F.mse_loss(model(a), b) * 1000.0  # examples/train_shg.py's gain: [0, 1] heatmaps give tiny MSEs

    return Task("pose", {"shg": shg}, images, heatmaps, 16, 1000, loss,
                lambda m: evaluate(m, 200, size)["pckh@0.5"], {"adam": 2e-3, "sgd": 0.02}, lambda m: list(m.scores))


def learning_rate(optimizer: str, base: float, step: int, total: int) -> float:
    """Adam: constant, as most quick loops are; SGD: cosine from ``base`` to 0 over ``total`` steps."""
    return base if optimizer == "adam" else base * 0.5 * (1 + math.cos(math.pi * step / total))


def make_optimizer(optimizer: str, model: nn.Module, lr: float) -> torch.optim.Optimizer:
    if optimizer == "adam":
        return torch.optim.Adam(model.parameters(), lr=lr)
    return torch.optim.SGD(model.parameters(), lr=lr, momentum=0.9, weight_decay=5e-4, nesterov=True)


def seeded(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed)

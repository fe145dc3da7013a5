"""Small models of our own, written the way Ultralytics (and many others) write theirs (issue 26): a
``forward(x, *args, **kwargs)`` top level with defaulted flags, ``list(x.chunk(2, 1))`` with a stored part
width, a head with a cache guarded by the input shape, in-place slice assignment, a branch on tensor values.
Importable by name, so that pickles of them load in a fresh ``lit`` process (tests/helpers.run_lit)."""
from __future__ import annotations

import torch
from torch import nn


class ConvBN(nn.Module):
    def __init__(self, cin: int, cout: int, k: int = 3):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, k, padding=k // 2, bias=False)
        self.bn = nn.BatchNorm2d(cout)
        self.act = nn.SiLU()

    def forward(self, x):
        return self.act(self.bn(self.conv(x)))


class SplitBlock(nn.Module):
    """C2f's shape: cv1 makes 2c channels, cut in two equal parts; the second runs through a residual block;
    cv2 reads all of them. ``self.c`` is the part width, which ``forward_split`` reads."""

    def __init__(self, cin: int, cout: int, hidden: int):
        super().__init__()
        self.c = hidden
        self.cv1 = ConvBN(cin, 2 * hidden, 1)
        self.m = nn.ModuleList([ConvBN(hidden, hidden)])
        self.cv2 = ConvBN(3 * hidden, cout, 1)

    def forward(self, x):
        y = list(self.cv1(x).chunk(2, 1))
        y.extend(m(y[-1]) for m in self.m)
        return self.cv2(torch.cat(y, 1))

    def forward_split(self, x):
        y = list(self.cv1(x).split((self.c, self.c), 1))
        y.extend(m(y[-1]) for m in self.m)
        return self.cv2(torch.cat(y, 1))


class CachedHead(nn.Module):
    """A grid cache rebuilt when the input shape changes (Detect's anchors), and in-place slice writes."""

    def __init__(self, cin: int, outputs: int = 4):
        super().__init__()
        self.conv = nn.Conv2d(cin, outputs, 1)
        self.shape = None
        self.grid = torch.empty(0)

    def forward(self, x):
        y = self.conv(x)
        if self.shape != x.shape:
            h, w = x.shape[2:]
            self.grid = torch.arange(h * w).type_as(x).view(1, 1, h, w)
            self.shape = x.shape
        y = y.clone()
        y[:, 0::2] = y[:, 0::2] + self.grid
        return y


class ValueBranch(nn.Module):
    """A branch on tensor values: the example must not decide it, so this module is kept whole."""

    def __init__(self, channels: int):
        super().__init__()
        self.conv = nn.Conv2d(channels, channels, 3, padding=1)

    def forward(self, x):
        return self.conv(x) if x.mean() > 0 else x


class WrittenLikeYolo(nn.Module):
    def __init__(self, width: int = 16):
        super().__init__()
        self.stem = ConvBN(3, width)
        self.block = SplitBlock(width, width, width // 2)
        self.branch = ValueBranch(width)
        self.neck = ConvBN(width, width)
        self.head = CachedHead(width)

    def forward(self, x, *args, **kwargs):
        return self.predict(x, *args, **kwargs)

    def predict(self, x, profile: bool = False, visualize: bool = False):
        if profile:
            raise RuntimeError("profiling is not traced")
        x = self.neck(self.branch(self.block(self.stem(x))))
        return self.head(x)


def kill_at_producer(block: ConvBN, channels: list[int]) -> None:
    """BatchNorm weight and bias zero: SiLU(0) = 0, so these channels are zero for every input."""
    with torch.no_grad():
        block.bn.weight[channels] = 0
        block.bn.bias[channels] = 0


def randomize_statistics(model: nn.Module, seed: int = 0) -> nn.Module:
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.running_mean.normal_(0, 0.1, generator=generator)
                m.running_var.uniform_(0.5, 1.5, generator=generator)
                m.weight.uniform_(0.5, 1.5, generator=generator)
                m.bias.normal_(0, 0.1, generator=generator)
    return model.eval()

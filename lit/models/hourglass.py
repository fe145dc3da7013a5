"""Stacked Hourglass (Newell et al. 2016) as used in the thesis, with a width for every module.

Conv -> BN -> ReLU order throughout, so every BatchNorm directly follows a convolution.
Widths are per module path (``named_modules()`` names): a residual module is
``[out, mid1, mid2]`` (mid1, mid2: the outputs of its first two convs, the bottleneck of
figure 7.4), a conv-BN-ReLU is ``[out]``. Paths not given use the Newell widths
(``features`` out, half of it as bottleneck). A residual module has a skip convolution
(the thick border of figure 7.4) when its input and output widths differ in the default
network or in the given one, so a pruned network and ``StackedHourglass(**config)``
built from its recorded config have the same module tree. ``batchnorm=False`` builds the
BN-merged form (convs with bias, nn.Identity where the BatchNorms were).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

DEFAULT_INPUT_SHAPE = (1, 2, 256, 256)


def _conv_norm(cin: int, cout: int, kernel: int, stride: int, batchnorm: bool) -> tuple[nn.Conv2d, nn.Module]:
    """Conv without bias + BN, or (a BN-merged network) conv with bias + Identity."""
    conv = nn.Conv2d(cin, cout, kernel, stride, kernel // 2, bias=not batchnorm)
    return conv, nn.BatchNorm2d(cout) if batchnorm else nn.Identity()


class ConvBNReLU(nn.Module):
    def __init__(self, cin: int, cout: int, kernel: int, stride: int = 1, batchnorm: bool = True):
        super().__init__()
        self.conv, self.bn = _conv_norm(cin, cout, kernel, stride, batchnorm)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.bn(self.conv(x)))


class Residual(nn.Module):
    """1x1 -> 3x3 -> 1x1 bottleneck plus identity or 1x1-conv skip, ReLU after the add."""

    def __init__(self, cin: int, out: int, mid1: int, mid2: int, skip_conv: bool, batchnorm: bool = True):
        super().__init__()
        if not skip_conv and cin != out:
            raise ValueError(f"identity residual needs equal widths, got {cin} -> {out}")
        self.conv1, self.bn1 = _conv_norm(cin, mid1, 1, 1, batchnorm)
        self.conv2, self.bn2 = _conv_norm(mid1, mid2, 3, 1, batchnorm)
        self.conv3, self.bn3 = _conv_norm(mid2, out, 1, 1, batchnorm)
        self.skip = nn.Sequential(*_conv_norm(cin, out, 1, 1, batchnorm)) if skip_conv else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.bn1(self.conv1(x)))
        y = F.relu(self.bn2(self.conv2(y)))
        y = self.bn3(self.conv3(y))
        return F.relu(y + (x if self.skip is None else self.skip(x)))


class _Builder:
    """Creates modules with the configured widths, tracking actual and default widths."""

    def __init__(self, widths: dict[str, list[int]], batchnorm: bool):
        self.batchnorm = batchnorm
        self.widths = {k: [int(v) for v in vs] for k, vs in widths.items()}
        self.used: set[str] = set()

    def _spec(self, path: str, default: list[int]) -> list[int]:
        spec = self.widths.get(path, default)
        if len(spec) != len(default) or min(spec) < 1:
            raise ValueError(f"width of {path} must be {len(default)} positive ints, got {spec}")
        self.used.add(path)
        return spec

    def residual(self, path: str, cin: tuple[int, int], out_default: int) -> tuple[Residual, tuple[int, int]]:
        out, mid1, mid2 = self._spec(path, [out_default, out_default // 2, out_default // 2])
        skip = cin[1] != out_default or cin[0] != out
        return Residual(cin[0], out, mid1, mid2, skip, self.batchnorm), (out, out_default)

    def block(self, path: str, cin: tuple[int, int], out_default: int, count: int) -> tuple[nn.Sequential, tuple[int, int]]:
        modules = []
        for i in range(count):
            module, cin = self.residual(f"{path}.{i}", cin, out_default)
            modules.append(module)
        return nn.Sequential(*modules), cin

    def conv(self, path: str, cin: tuple[int, int], out_default: int, kernel: int, stride: int = 1):
        (out,) = self._spec(path, [out_default])
        return ConvBNReLU(cin[0], out, kernel, stride, self.batchnorm), (out, out_default)


class Hourglass(nn.Module):
    def __init__(self, build: _Builder, path: str, depth: int, cin: tuple[int, int], features: int, blocks: int):
        super().__init__()
        self.up1, up = build.block(f"{path}.up1", cin, features, blocks)
        self.low1, low = build.block(f"{path}.low1", cin, features, blocks)
        if depth > 1:
            self.low2 = Hourglass(build, f"{path}.low2", depth - 1, low, features, blocks)
            low = self.low2.out_width
        else:
            self.low2, low = build.block(f"{path}.low2", low, features, blocks)
        self.low3, low = build.block(f"{path}.low3", low, features, blocks)
        if up[0] != low[0]:
            raise ValueError(f"{path}: up1 width {up[0]} and low3 width {low[0]} must match (they are added)")
        self.out_width = up

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        low = self.low3(self.low2(self.low1(F.max_pool2d(x, 2))))
        return self.up1(x) + F.interpolate(low, scale_factor=2.0, mode="nearest")


class StackedHourglass(nn.Module):
    """Input (N, in_channels, H, W), H and W divisible by 4 * 2**depth; output heatmaps (N, joints, H/4, W/4)."""

    def __init__(self, in_channels: int = 2, joints: int = 8, stacks: int = 1, depth: int = 4,
                 features: int = 256, blocks: int = 1, stem: int = 64, widths: dict | None = None,
                 batchnorm: bool = True):
        super().__init__()
        if min(in_channels, joints, stacks, depth, features, blocks, stem) < 1:
            raise ValueError("all sizes must be positive")
        self.config = dict(in_channels=in_channels, joints=joints, stacks=stacks, depth=depth,
                           features=features, blocks=blocks, stem=stem)
        build = _Builder(widths or {}, batchnorm)
        width = (in_channels, in_channels)
        self.stem_conv, width = build.conv("stem_conv", width, stem, 7, 2)
        self.stem_res1, width = build.residual("stem_res1", width, 128)
        self.stem_res2, width = build.residual("stem_res2", width, 128)
        self.stem_res3, width = build.residual("stem_res3", width, features)
        self.hourglasses, self.heads, self.lins = nn.ModuleList(), nn.ModuleList(), nn.ModuleList()
        self.scores, self.merge_features, self.merge_scores = nn.ModuleList(), nn.ModuleList(), nn.ModuleList()
        for i in range(stacks):
            hourglass = Hourglass(build, f"hourglasses.{i}", depth, width, features, blocks)
            head, head_width = build.block(f"heads.{i}", hourglass.out_width, features, blocks)
            lin, lin_width = build.conv(f"lins.{i}", head_width, features, 1)
            self.hourglasses.append(hourglass)
            self.heads.append(head)
            self.lins.append(lin)
            self.scores.append(nn.Conv2d(lin_width[0], joints, 1))
            if i < stacks - 1:
                self.merge_features.append(nn.Conv2d(lin_width[0], width[0], 1))
                self.merge_scores.append(nn.Conv2d(joints, width[0], 1))
        unknown = set(build.widths) - build.used
        if unknown:
            raise ValueError(f"widths given for modules that do not exist: {sorted(unknown)}")

    def forward_stacks(self, x: torch.Tensor) -> list[torch.Tensor]:
        """Heatmaps of every stack, for intermediate supervision."""
        x = self.stem_res1(self.stem_conv(x))
        x = self.stem_res3(self.stem_res2(F.max_pool2d(x, 2)))
        outputs = []
        for i, hourglass in enumerate(self.hourglasses):
            features = self.lins[i](self.heads[i](hourglass(x)))
            heatmaps = self.scores[i](features)
            outputs.append(heatmaps)
            if i < len(self.merge_features):
                x = x + self.merge_features[i](features) + self.merge_scores[i](heatmaps)
        return outputs

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.forward_stacks(x)[-1]

    def widths(self) -> dict[str, list[int]]:
        """Every module's actual width, read from its layers (figure 7.5 as data)."""
        found: dict[str, list[int]] = {}
        for name, module in self.named_modules():
            if isinstance(module, Residual):
                found[name] = [module.conv3.out_channels, module.conv1.out_channels, module.conv2.out_channels]
            elif isinstance(module, ConvBNReLU):
                found[name] = [module.conv.out_channels]
        return found

    def current_config(self) -> dict:
        """The config that rebuilds this network as it is now: pruned widths, BN merged or not."""
        batchnorm = any(isinstance(m, nn.BatchNorm2d) for m in self.modules())
        return {**self.config, "widths": self.widths(), "batchnorm": batchnorm}

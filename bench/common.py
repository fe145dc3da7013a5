"""Shared by the benchmarks: the default SHG with trained-looking statistics, planted dead channels.
Timing is lit.cost.timing.blocked (alternating blocks of back-to-back runs, a named regime); timing sessions are lit.onnx.io.ort_session(..., optimize, threads)."""
from __future__ import annotations

import torch
from torch import nn

from lit.models.hourglass import Residual, StackedHourglass


def randomized_shg(seed: int = 0, **config) -> StackedHourglass:
    """An SHG whose BatchNorms carry non-trivial statistics, so folding and slicing change real numbers."""
    torch.manual_seed(seed)
    model = StackedHourglass(**config)
    for m in model.modules():
        if isinstance(m, nn.BatchNorm2d):
            m.running_mean.normal_(0, 0.1)
            m.running_var.uniform_(0.5, 1.5)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.normal_(0, 0.1)
    return model.eval()


def _dead(count: int, fraction: float, generator: torch.Generator) -> list[int]:
    return torch.randperm(count, generator=generator)[: round(count * fraction)].tolist()


def plant_dead_channels(model: StackedHourglass, fraction: float = 0.5, seed: int = 0) -> StackedHourglass:
    """Zero every reader's weights of a random `fraction` of the bottleneck channels and of the
    hourglass residual stream: those channels become exactly unused."""
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, Residual):
                m.conv2.weight[:, _dead(m.conv2.in_channels, fraction, generator)] = 0.0
                m.conv3.weight[:, _dead(m.conv3.in_channels, fraction, generator)] = 0.0
        readers = [m.conv1 for name, m in model.named_modules()
                   if isinstance(m, Residual) and m.skip is None and not name.startswith("stem")]
        readers += [lin.conv for lin in model.lins]
        stream_dead = _dead(readers[0].in_channels, fraction, generator)
        for conv in readers:
            conv.weight[:, stream_dead] = 0.0
    return model

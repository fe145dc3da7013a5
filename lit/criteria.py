"""Importance criteria: how much each reader's input column matters, as a patch-activation matrix.

The pruner's backtrace (lit.prune) turns these matrices into A.4 channel significance and
removes a class no reader finds significant. The criterion only decides *which* classes go;
whatever it picks, the pruned model computes what the masked original computes.

- ``a4`` (default): the reader's own weights, appendix A.4 (sum |W| per patch).
- ``bn-scale``: A.4 times what flows in — each column weighted by the scale
  |gamma| / sqrt(var + eps) of the BatchNorm that makes the channel (network slimming, Liu et
  al. 2017). A reader with any input channel not made by a BatchNorm falls back to A.4, so the
  columns it compares are always in the same units.
"""
from __future__ import annotations

import numpy as np
from torch import fx, nn

from lit.channels import ChannelGraph, LayerUse
from lit.errors import LitError
from lit.kinds import PER_CHANNEL
from lit.trace import source_module

CRITERIA = ("a4", "bn-scale")


def check_criterion(criterion: str) -> str:
    if criterion not in CRITERIA:
        raise LitError(f"unknown criterion {criterion!r}; choose one of {', '.join(CRITERIA)}")
    return criterion


def batchnorm_scales(gm: fx.GraphModule, graph: ChannelGraph) -> dict[int, float]:
    """Channel class -> the largest |gamma| / sqrt(running_var + eps) of the BatchNorms it passes through."""
    scales: dict[int, float] = {}
    for use in graph.layers.values():
        module = source_module(gm, use.name)
        if use.kind is not PER_CHANNEL or not isinstance(module, nn.modules.batchnorm._BatchNorm):
            continue
        if module.running_var is None:
            continue
        gamma = module.weight.detach().abs() if module.weight is not None else 1.0
        scale = (gamma / (module.running_var.detach() + module.eps).sqrt()).double().cpu().numpy()
        for channel, value in zip(use.outputs, np.broadcast_to(scale, (len(use.outputs),))):
            root = graph.find(channel)
            scales[root] = max(scales.get(root, 0.0), float(value))
    return scales


def reader_patches(module: nn.Module, graph: ChannelGraph, use: LayerUse, criterion: str = "a4",
                   scales: dict[int, float] | None = None) -> np.ndarray:
    """The (F, C/groups) importance matrix of one reader (``module``, recorded in the graph as ``use``)."""
    patches = use.kind.patches(module)
    groups = len(use.inputs) // patches.shape[1]  # the matrix has a column per channel of one group
    if criterion == "a4" or scales is None:
        return patches
    weights = [scales.get(graph.find(i)) for i in use.inputs]
    if any(w is None for w in weights):
        return patches
    filters, per_group = patches.shape
    by_channel = np.asarray(weights, dtype=np.float64).reshape(groups, 1, per_group)  # channel g*per + local
    return (patches.reshape(groups, filters // groups, per_group) * by_channel).reshape(filters, per_group)

"""Importance criteria: how much each reader's input column matters, as a patch-activation matrix.

The pruner's backtrace (lit.prune) turns these matrices into A.4 channel significance and
removes a class no reader finds significant. The criterion only decides *which* classes go;
whatever it picks, the pruned model computes what the masked original computes.

- ``A4`` ("a4", default): the reader's own weights, appendix A.4 (sum |W| per patch).
- ``BnScale`` ("bn-scale"): A.4 times what flows in — each column weighted by the scale
  |gamma| / sqrt(var + eps) of the BatchNorm that makes the channel (network slimming, Liu et
  al. 2017). A reader with any input channel not made by a BatchNorm falls back to A.4, so the
  columns it compares are always in the same units.

A criterion is an object (``Criterion``: ``prepare`` once, ``patches`` per reader); wherever a plan is
made, a name from ``CRITERIA`` or an object of your own is accepted.
"""
from __future__ import annotations

import numpy as np
from torch import fx, nn

from lit.errors import LitError
from lit.graph.channels import ChannelGraph, LayerUse
from lit.graph.kinds import PER_CHANNEL
from lit.graph.tracing import source_module


class Criterion:
    """How much each reader's input column matters: ``prepare`` once per traced model, then ``patches``
    per reader, a (F, C/groups) matrix in A.4's units. A criterion only decides *which* classes go."""

    name = "criterion"

    def prepare(self, gm: fx.GraphModule, graph: ChannelGraph) -> None:
        """Whatever the criterion reads from the whole model (the default reads nothing)."""

    def patches(self, module: nn.Module, graph: ChannelGraph, use: LayerUse) -> np.ndarray:
        return use.kind.patches(module)


class A4(Criterion):
    """Appendix A.4: the reader's own weights (sum |W| per patch)."""

    name = "a4"


class BnScale(Criterion):
    """A.4 times what flows in: each column weighted by the scale |gamma| / sqrt(var + eps) of the BatchNorm
    that makes the channel (network slimming). A reader with any input channel not made by a BatchNorm
    falls back to A.4, so the columns it compares are always in the same units."""

    name = "bn-scale"

    def __init__(self) -> None:
        self.scales: dict[int, float] = {}

    def prepare(self, gm: fx.GraphModule, graph: ChannelGraph) -> None:
        self.scales = batchnorm_scales(gm, graph)

    def patches(self, module: nn.Module, graph: ChannelGraph, use: LayerUse) -> np.ndarray:
        patches = use.kind.patches(module)
        weights = [self.scales.get(graph.find(i)) for i in use.inputs]
        if any(w is None for w in weights):
            return patches
        groups = len(use.inputs) // patches.shape[1]  # the matrix has a column per channel of one group
        filters, per_group = patches.shape
        by_channel = np.asarray(weights, dtype=np.float64).reshape(groups, 1, per_group)  # channel g*per + local
        return (patches.reshape(groups, filters // groups, per_group) * by_channel).reshape(filters, per_group)


CRITERIA = {criterion.name: criterion for criterion in (A4, BnScale)}  # --criterion's names


def criterion_named(criterion: str | Criterion) -> Criterion:
    """A criterion object: one given, or a fresh one of a name in ``CRITERIA``."""
    if isinstance(criterion, Criterion):
        return criterion
    if criterion not in CRITERIA:
        raise LitError(f"unknown criterion {criterion!r}; choose one of {', '.join(CRITERIA)}")
    return CRITERIA[criterion]()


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

"""The usage backtrace (thesis §7.3.3): which channel classes no reader finds significant.

Importance is seen from the readers: a class is used when any layer reading it through a weight
column gives it significance >= threshold (A.4, or another criterion of ``lit.plan.criteria``),
computed over the filters that layer still keeps. Removing filters lowers what the layers before
see, so the removal is iterated to a fixed point: from the output back to the input.
"""
from __future__ import annotations

import numpy as np
from torch import fx

from lit.graph.channels import ChannelGraph
from lit.graph.constants import ReaderConstants, reader_constants
from lit.graph.tracing import source_module
from lit.plan.criteria import Criterion, criterion_named
from lit.significance import significance_from_patches


class Usage:
    """Per reader: its importance matrix (F, C/groups), computed once. Columns of input channels that are
    constant for every input (``lit.graph.constants``: dead at their producer) count as zero where the constant
    is zero (they multiply nothing) or the reader folds it into its bias (``constants``: what a plan folds)."""

    def __init__(self, gm: fx.GraphModule, graph: ChannelGraph, criterion: str | Criterion = "a4"):
        self.graph = graph
        criterion = criterion_named(criterion)
        criterion.prepare(gm, graph)
        self.constants: dict[str, ReaderConstants] = reader_constants(gm)
        self.readers = []  # (use, patches (F, C/groups), groups)
        for use in graph.layers.values():
            if use.kind.reads_channels:
                module = source_module(gm, use.name)
                patches = criterion.patches(module, graph, use)
                constant = self.constants.get(use.name)
                if constant is not None and use.dim == 1 and len(constant.values) == len(use.inputs):
                    patches = _without_zero_inputs(patches, constant.unused)
                self.readers.append((use, patches, getattr(module, "groups", 1)))

    def scores(self, removed: set[int]) -> dict[int, float]:
        """Class -> highest channel significance any reader gives it, over the filters it keeps."""
        find = self.graph.find
        best: dict[int, float] = {}
        for use, patches, groups in self.readers:
            kept = np.array([find(i) not in removed for i in use.outputs])
            if not kept.any():
                sig = np.zeros(len(use.inputs))
            elif groups == 1:
                sig = significance_from_patches(patches[kept]).channel_significance
            else:  # a filter reads only its group's channels: zero the removed filters' patches instead
                sig = significance_from_patches(patches * kept[:, None], groups).channel_significance
            for pos, i in enumerate(use.inputs):
                root = find(i)
                if sig[pos] > best.get(root, -1.0):
                    best[root] = float(sig[pos])
        return best


def _without_zero_inputs(patches: np.ndarray, zero: np.ndarray) -> np.ndarray:
    """Zero the patches on the input channels ``zero`` (channel c is column c % (C/groups) of the
    filters of group c // (C/groups))."""
    filters, per_group = patches.shape
    groups = len(zero) // per_group
    blocks = patches.reshape(groups, filters // groups, per_group).copy()
    blocks[zero.reshape(groups, per_group)[:, None, :].repeat(filters // groups, axis=1)] = 0.0
    return blocks.reshape(filters, per_group)


def backtrace(usage: Usage, graph: ChannelGraph, threshold: float,
              max_rounds: int = 50) -> tuple[set[int], dict[int, float]]:
    """Iterate to a fixed point: a class is removed when no reader gives it significance >= threshold
    over the filters that reader keeps in the previous round. Returns (removed classes, scores).

    Each round starts from scratch, because the max-normalization of A.4 lets a channel look unused
    only while a stronger one (read by filters that later go) is present. Should rounds ever cycle,
    the classes removed in every round of the cycle are removed: keeping more is always exact."""
    candidates = {graph.find(i) for use in graph.layers.values() for i in (*use.inputs, *use.outputs)}
    candidates -= set(graph.frozen_classes())
    removed: set[int] = set()
    history: list[frozenset[int]] = [frozenset()]
    for _ in range(max_rounds):
        scores = usage.scores(removed)
        nxt = frozenset(c for c in candidates if scores.get(c, 0.0) < threshold)
        if nxt == removed:
            return set(removed), scores
        if nxt in history:
            cycle = history[history.index(nxt):]
            removed = set(frozenset.intersection(*cycle))
            return removed, usage.scores(removed)
        history.append(nxt)
        removed = set(nxt)
    return removed, usage.scores(removed)

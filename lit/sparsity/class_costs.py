"""What removing channel classes saves: the share of MACs (or parameters) a prune would leave.

The share is computed from the plan that removes exactly the given classes (``Planner.plan_removing``,
the same rounding — ``round_to``, the one the prune will use — and equal-group rules as ``lit prune``), without
a backtrace: the backtrace can only
remove more (classes nobody reads once these are gone), so this share is an upper bound of what
``lit prune`` then leaves, and the controller that uses it never undershoots its reach.
"""
from __future__ import annotations

from collections import Counter

import numpy as np
import torch
from torch import fx

from lit.graph.channels import ChannelGraph
from lit.graph.tracing import source_model
from lit.plan.macs import count_params, layer_macs, layer_params
from lit.plan.planner import Planner


class ClassCosts:
    """Per sliced layer its cost (MACs per sample, or own parameters), and per class what removing it alone
    saves."""

    def __init__(self, gm: fx.GraphModule, graph: ChannelGraph, roots: list[int], measure: str = "macs",
                 round_to: int = 1):
        self.planner = Planner(gm, graph=graph)
        self.roots, self.round_to = roots, round_to
        if measure == "macs":
            cost = layer_macs(gm)
            self.total = float(sum(cost.values()))
        else:
            cost = layer_params(gm)
            self.total = float(count_params(source_model(gm)))
        self.layer_cost = {name: float(cost[name]) for name in graph.layers if cost.get(name)}
        roots = self.planner.roots  # each layer's class roots, found once (Planner.roots)
        self.saving = self._savings(graph, roots.layers)
        # per costed layer: its kind, and the class positions of its inputs and outputs (numpy, for share_left)
        self._index = {root: k for k, root in enumerate(sorted({r for ins, outs in roots.layers.values()
                                                                 for r in (*ins, *outs)}))}
        self._layers = [(cost, graph.layers[name].kind, *(np.array([self._index[r] for r in side], dtype=np.int64)
                                                           for side in roots.layers[name]))
                        for name, cost in self.layer_cost.items()]

    def _savings(self, graph: ChannelGraph, layer_roots: dict[str, tuple[list[int], list[int]]]) -> torch.Tensor:
        """Per class (in ``self.roots`` order), the cost it alone takes out of every layer that holds it
        (``layer_roots``: per layer, the class roots of its inputs and outputs)."""
        position = {root: k for k, root in enumerate(self.roots)}
        saving = torch.zeros(len(self.roots), dtype=torch.float64)
        for name, cost in self.layer_cost.items():
            use = graph.layers[name]
            ins, outs = (Counter(side) for side in layer_roots[name])
            for root in set(ins) | set(outs):
                if root in position:
                    kept_in = 1 - ins[root] / max(1, len(use.inputs))
                    kept_out = 1 - outs[root] / max(1, len(use.outputs))
                    saving[position[root]] += cost * (1 - use.kind.kept_share(kept_in, kept_out))
        return saving

    def removed_when_rounded(self, removed: set[int], scores: dict[int, float]) -> set[int]:
        """Of the classes ``removed``, those the prune removes at ``round_to`` (rounding gives the others back) or
        reads as zeros (the stub of a group it empties: trained away too, so `lit export` drops the branch)."""
        return self.planner.read_as_removed(removed, scores, self.round_to)

    def share_left(self, removed: set[int], scores: dict[int, float] | None = None) -> float:
        """The share of the cost a prune of the classes ``removed`` (roots) would leave, at most."""
        if not self.total:
            return 1.0
        gone = np.zeros(len(self._index), dtype=bool)  # what the plan removing ``removed`` removes, per class
        rounded = self.planner.rounded_removal(removed, scores or {}, self.round_to)
        gone[[self._index[r] for r in rounded if r in self._index]] = True
        saved = 0.0
        for cost, kind, ins, outs in self._layers:  # Planner.plan_removing's kept shares, counted without the plan
            kept_in = 1.0 - gone[ins].sum() / len(ins) if len(ins) else 1.0
            kept_out = 1.0 - gone[outs].sum() / len(outs) if len(outs) else 1.0
            saved += cost * (1 - kind.kept_share(kept_in, kept_out))
        return (self.total - saved) / self.total

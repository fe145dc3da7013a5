"""``lit.explain``: what the channel graph made of a model, node by node, for rule authors and tests.

For every node of the traced model: what it calls, which rule handled it, the channel class of
each channel of its output, and why any of those classes must be kept. A rule can be tested in
isolation this way: build a two-layer model around the op, explain it, assert on the classes.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from lit.graph.channel_graph import Builder, NodeRecord, trace_for_channels
from lit.graph.channels import ChannelGraph
from lit.modes import evaluating
from lit.rules import RULES, RuleTable


@dataclass
class Explanation:
    records: list[NodeRecord]
    graph: ChannelGraph

    def _record(self, node: str) -> NodeRecord:
        for record in self.records:
            if record.node == node:
                return record
        raise KeyError(f"no node {node!r}; nodes: {', '.join(r.node for r in self.records)}")

    def rule(self, node: str) -> str:
        """The name of the rule that handled ``node`` ("keep" when none did)."""
        return self._record(node).rule

    def classes(self, node: str) -> list[int]:
        """The channel class of each channel of ``node``'s output, in channel order ([] for no channels)."""
        chans = self._record(node).channels
        return [self.graph.find(i) for i in chans.ids] if chans is not None else []

    def kept(self, node: str) -> dict[int, str]:
        """Class -> why it is kept, for the classes of ``node``'s output that must be kept."""
        frozen = self.graph.frozen_classes()
        return {c: frozen[c] for c in dict.fromkeys(self.classes(node)) if c in frozen}

    def __str__(self) -> str:
        lines = [f"{'node':24} {'calls':28} {'rule':18} {'channels':>8} {'classes':>7} {'kept':>5}  why kept"]
        for record in self.records:
            classes = self.classes(record.node)
            kept = self.kept(record.node)
            why = "; ".join(sorted(set(kept.values()))[:2])
            lines.append(f"{record.node[:24]:24} {record.op.split(': ')[-1][:28]:28} {record.rule[:18]:18} "
                         f"{len(classes):>8} {len(set(classes)):>7} {len(kept):>5}  {why}")
        return "\n".join(lines)


@dataclass
class ChannelGroup:
    """The channel group a layer's input belongs to: who produces those channels, who else reads them."""

    producers: list[str]
    readers: list[str]  # the other layers reading any of these channels
    kept: str | None  # why these channels are never removed, if they are not


def channel_groups(graph: ChannelGraph) -> dict[str, ChannelGroup]:
    """Per layer that reads channels (conv, linear): its input's channel group."""
    find, frozen = graph.find, graph.frozen_classes()
    producers_of: dict[int, list[str]] = {}
    for name, ids in graph.spaces.items():
        for cls in {find(i) for i in ids}:
            producers_of.setdefault(cls, []).append(name)
    readers = {name: {find(i) for i in use.inputs} for name, use in graph.layers.items() if use.kind.conv_or_linear}
    readers_of: dict[int, list[str]] = {}
    for name, classes in readers.items():
        for cls in classes:
            readers_of.setdefault(cls, []).append(name)
    groups = {}
    for name, classes in readers.items():
        producers = sorted({p for c in classes for p in producers_of.get(c, [])})
        others = sorted({r for c in classes for r in readers_of.get(c, [])} - {name})
        reasons = sorted({frozen[c] for c in classes if c in frozen})
        groups[name] = ChannelGroup(producers, others, "; ".join(reasons[:2]) or None)
    return groups


def explain(model: nn.Module, example: torch.Tensor, rules: RuleTable | None = None) -> Explanation:
    """Trace ``model`` on ``example`` and walk it with ``rules`` (default: ``lit.rules.RULES``, with every
    registered rule); ``model`` is left as it was."""
    table = rules or RULES
    with evaluating(model):
        gm = trace_for_channels(model, example, table)
    builder = Builder(gm, table)
    graph = builder.run()
    return Explanation(builder.records, graph)

"""Traced graph -> channel spaces and the ties between them (DESIGN.md, pruning semantics).

Every channel of every tensor gets an id; a tensor's ids sit on one of its dimensions
(``Channels.dim``: 1 for NCHW, moved by permute/transpose/reshape). A convolution or linear
layer creates fresh ids for its filters (a *space*); per-channel ops pass ids through;
elementwise ops between tensors *tie* ids position by position (union-find), so a residual
add makes one class of every channel it joins; concat along channels concatenates id
lists, split/chunk/slicing is its inverse; a depthwise conv passes its ids through. Any op
not understood *keeps* (freezes) the ids it touches, and so do the model's inputs and
outputs: unknown means keep, never a guess.

What each op does is one entry in the tables of ``lit.rules``. The pruner's self-check
(``lit.prune.self_check``) proves on every prune that the rules held.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from torch import fx

from lit.trace import output_shape, source_module


@dataclass
class LayerUse:
    """A module the pruner may slice, with the channel ids at each position of its input and output."""

    name: str
    role: str  # "dense" (conv/linear, groups=1) | "grouped" (conv, 1 < groups) | "depthwise" | "per_channel"
    inputs: list[int]
    outputs: list[int]
    dim: int = 1  # the dimension of its input/output that holds the channels (Linear on (N, L, C): 2)


@dataclass
class Channels:
    """The channel ids of one tensor, and the dimension they sit on."""

    ids: list[int]
    dim: int = 1


class UnionFind:
    """Disjoint sets over 0..n-1; the smallest member is each set's root."""

    def __init__(self, size: int = 0):
        self.parent = list(range(size))

    def add(self, count: int) -> list[int]:
        start = len(self.parent)
        self.parent.extend(range(start, start + count))
        return list(range(start, start + count))

    def find(self, i: int) -> int:
        while self.parent[i] != i:
            self.parent[i] = self.parent[self.parent[i]]
            i = self.parent[i]
        return i

    def union(self, a: int, b: int) -> None:
        ra, rb = self.find(a), self.find(b)
        if ra != rb:
            self.parent[max(ra, rb)] = min(ra, rb)


@dataclass
class ChannelGraph:
    ids: UnionFind = field(default_factory=UnionFind)  # every channel id; tied ids share a class
    frozen: dict[int, str] = field(default_factory=dict)  # id -> why it must be kept
    layers: dict[str, LayerUse] = field(default_factory=dict)
    spaces: dict[str, list[int]] = field(default_factory=dict)  # producer module -> its filters' ids
    equal: list[list[list[int]]] = field(default_factory=list)  # segments that must keep equal widths (groups)

    def fresh(self, count: int) -> list[int]:
        return self.ids.add(count)

    def find(self, i: int) -> int:
        return self.ids.find(i)

    def tie(self, a: list[int], b: list[int]) -> None:
        for x, y in zip(a, b):
            self.ids.union(x, y)

    def freeze(self, ids: list[int], why: str) -> None:
        for i in ids:
            self.frozen.setdefault(i, why)

    def frozen_classes(self) -> dict[int, str]:
        """Root -> reason, after all ties are made."""
        found: dict[int, str] = {}
        for i, why in self.frozen.items():
            found.setdefault(self.find(i), why)
        return found


class Builder:
    """Walks the graph once, asking the rule tables what each node does to channel ids."""

    def __init__(self, gm: fx.GraphModule):
        self.gm = gm
        self.graph = ChannelGraph()
        self.chans: dict[fx.Node, Channels] = {}
        self.parts: dict[fx.Node, list[Channels | None]] = {}  # tuple-valued nodes (split, chunk)
        self.param_readers: set[fx.Node] = set()  # nodes whose rule accounted for the parameters they read

    # -- what rules use ------------------------------------------------------------------
    def module(self, name: str):
        return source_module(self.gm, name)

    def shape(self, node) -> tuple[int, ...] | None:
        return output_shape(node) if isinstance(node, fx.Node) else None

    def tensor_operands(self, node: fx.Node) -> list[fx.Node]:
        """Every operand that is a tensor, with channel ids or not (a constant, a 1-D parameter)."""
        found: list[fx.Node] = []
        fx.node.map_arg((node.args, node.kwargs),
                        lambda n: found.append(n) if n not in found and (n in self.chans or self.shape(n)) else None)
        return found

    def new(self, node: fx.Node, frozen_why: str | None = None) -> Channels | None:
        shape = self.shape(node)
        if shape is None or len(shape) < 2:
            return None
        chans = Channels(self.graph.fresh(shape[1]))
        if frozen_why:
            self.graph.freeze(chans.ids, frozen_why)
        return chans

    def keep(self, node: fx.Node, why: str) -> Channels | None:
        """The unknown-op answer: every channel in and out of ``node`` is kept."""
        for arg in self.tensor_operands(node):
            if arg in self.chans:
                self.graph.freeze(self.chans[arg].ids, why)
        fx.node.map_arg((node.args, node.kwargs), lambda n: self._keep_parts(n, why))
        return self.new(node, why)

    def _keep_parts(self, node: fx.Node, why: str) -> None:
        for part in self.parts.get(node, []):
            if part is not None:
                self.graph.freeze(part.ids, why)

    def record(self, name: str, role: str, inputs: list[int], outputs: list[int], dim: int = 1) -> None:
        """Note a sliceable module; a module called again must see the same channels."""
        seen = self.graph.layers.get(name)
        if seen is None:
            self.graph.layers[name] = LayerUse(name, role, inputs, outputs, dim)
        elif seen.dim != dim or len(seen.inputs) != len(inputs) or len(seen.outputs) != len(outputs):
            self.graph.freeze([*seen.inputs, *seen.outputs, *inputs, *outputs], f"{name}: called in two layouts")
        else:
            self.graph.tie(seen.inputs, inputs)
            self.graph.tie(seen.outputs, outputs)

    # -- the walk --------------------------------------------------------------------------
    def run(self) -> ChannelGraph:
        from lit.rules import rule_for

        for node in self.gm.graph.nodes:
            if node.op == "placeholder":
                chans = self.new(node, "model input")
            elif node.op == "get_attr":
                chans = self.new(node, f"constant tensor {node.target}")
            elif node.op == "output":
                self.keep(node, "model output")
                continue
            else:
                if self.shape(node) is None and not self.tensor_operands(node) and not self._reads_parts(node):
                    continue  # shape arithmetic and the like
                rule, what = rule_for(self, node)
                chans = rule(self, node) if rule is not None else self.keep(node, f"{what} is not understood")
            if chans is not None:
                self.chans[node] = chans
        self._keep_parameters_read_elsewhere()
        return self.graph

    def _reads_parts(self, node: fx.Node) -> bool:
        found = []
        fx.node.map_arg((node.args, node.kwargs), lambda n: found.append(n) if n in self.parts else None)
        return bool(found)

    def _keep_parameters_read_elsewhere(self) -> None:
        """A sliced module's parameter read outside what its rule accounted for (weight sharing,
        computed weights) would be sliced under that reader too: such a module keeps its channels."""
        for node in self.gm.graph.nodes:
            if node.op != "get_attr" or all(user in self.param_readers for user in node.users):
                continue
            owner = node.target.rpartition(".")[0]
            use = self.graph.layers.get(owner)
            if use is not None:
                why = f"{owner}: its {node.target.rpartition('.')[2]} is read outside the module"
                self.graph.freeze(use.inputs, why)
                self.graph.freeze(use.outputs, why)


def build_channel_graph(gm: fx.GraphModule) -> ChannelGraph:
    """Channel spaces, ties and frozen channels of a traced (shape-propagated) model."""
    return Builder(gm).run()

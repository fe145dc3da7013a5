"""The walk: a traced model -> its channel graph (docs/design.md, "The channel graph").

Every channel of every tensor gets an id (``lit.graph.channels``); a tensor's ids sit on one of its
dimensions (1 for NCHW, moved by permute/transpose/reshape). A convolution or linear layer
creates fresh ids for its filters (a *space*); per-channel ops pass ids through; elementwise
ops between tensors *tie* ids position by position, so a residual add makes one class of every
channel it joins; concat concatenates id lists, split/slicing is its inverse. Any op not
understood *keeps* (freezes) the ids it touches, and so do the model's inputs and outputs and
every submodule torch.fx could not trace: unknown means keep, never a guess.

What each op does is a rule in a ``lit.rules.RuleTable``, handed to the walk (the default
table, ``lit.rules.RULES``, holds the built-in rules; ``lit.register_rule`` returns a new table with more).
The pruner's self-check (``lit.apply.self_check``) proves on every prune that the rules held.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import fx, nn

from lit.graph.channels import ChannelGraph, Channels, LayerUse
from lit.graph.kinds import LayerKind
from lit.graph.tracing import output_shape, source_module, trace, untraced_submodules
from lit.rules import RULES, RuleTable


@dataclass
class NodeRecord:
    """What the walk did at one node (``lit.explain`` shows these)."""

    node: str
    op: str  # what the node calls: a module class, a function, a method
    rule: str  # the rule that handled it ("keep" for anything not understood)
    channels: Channels | None  # the channel ids of its output (None: no channels)


class Builder:
    """Walks the graph once, asking the rule table what each node does to channel ids. Rules call the
    methods below (``keep``, ``new``, ``record``, ``shape``, ``module``) and read ``chans``."""

    def __init__(self, gm: fx.GraphModule, rules: RuleTable):
        self.gm = gm
        self.rules = rules
        self.graph = ChannelGraph()
        self.chans: dict[fx.Node, Channels] = {}
        self.parts: dict[fx.Node, list[Channels | None]] = {}  # tuple-valued nodes (split, chunk)
        self.param_readers: set[fx.Node] = set()  # nodes whose rule accounted for the parameters they read
        self.records: list[NodeRecord] = []
        self.recorded_now: list[str] = []  # the layers the current node's rule recorded

    # -- what rules use ------------------------------------------------------------------
    def module(self, name: str) -> nn.Module:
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
        """Fresh ids for the node's output channels (dim 1), frozen when ``frozen_why`` is given."""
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

    def record(self, name: str, kind: LayerKind, inputs: list[int], outputs: list[int], dim: int = 1) -> None:
        """Note a sliceable module of ``kind``; a module called again must see the same channels."""
        self.recorded_now.append(name)
        seen = self.graph.layers.get(name)
        if seen is None:
            self.graph.layers[name] = LayerUse(name, kind, inputs, outputs, dim)
        elif seen.kind is not kind or seen.dim != dim or len(seen.inputs) != len(inputs) \
                or len(seen.outputs) != len(outputs):
            self.graph.freeze([*seen.inputs, *seen.outputs, *inputs, *outputs], f"{name}: called in two layouts")
        else:
            self.graph.tie(seen.inputs, inputs)
            self.graph.tie(seen.outputs, outputs)

    # -- the walk --------------------------------------------------------------------------
    def run(self) -> ChannelGraph:
        untraced = untraced_submodules(self.gm)
        for node in self.gm.graph.nodes:
            if node.op == "placeholder":
                chans, rule, what = self.new(node, "model input"), "model input", "input"
            elif node.op == "get_attr":
                chans, rule, what = self.new(node, f"constant tensor {node.target}"), "constant", str(node.target)
            elif node.op == "output":
                self.keep(node, "model output")
                continue
            elif node.op == "call_module" and node.target in untraced:
                module = type(self.module(node.target)).__name__
                why = f"{node.target}: {module} could not be traced ({untraced[node.target]})"
                chans, rule, what = self.keep(node, why), "keep", module
            else:
                if self.shape(node) is None and not self.tensor_operands(node) and not self._reads_parts(node):
                    continue  # shape arithmetic and the like
                found, what = self.rules.lookup(self, node)
                rule = getattr(found, "__name__", "rule") if found is not None else "keep"
                self.recorded_now = []
                chans = found(self, node) if found is not None else self.keep(node, f"{what} is not understood")
                if found is not None and not (getattr(found, "__module__", None) or "").startswith("lit."):
                    self._check_contract(node, rule, chans)
            if chans is not None:
                self.chans[node] = chans
            self.records.append(NodeRecord(node.name, what, rule, chans))
        self._keep_parameters_read_elsewhere()
        return self.graph

    def _check_contract(self, node: fx.Node, rule: str, chans: Channels | None) -> None:
        """A rule of the user's must account for every tensor operand (tie, map, record or keep it); one it
        left alone is kept, so that a rule that forgets an operand costs channels, never a wrong model.
        (LIT's own rules are held to this by tests/test_rules_each.py.)"""
        find = self.graph.find
        accounted = {find(i) for i in (chans.ids if chans is not None else [])}
        accounted |= {find(i) for part in self.parts.get(node, []) if part is not None for i in part.ids}
        accounted |= {find(i) for name in self.recorded_now for i in self.graph.layers[name].inputs}
        frozen = set(self.graph.frozen_classes())
        for arg in self.tensor_operands(node):
            ids = self.chans[arg].ids if arg in self.chans else []
            if any(find(i) not in accounted and find(i) not in frozen for i in ids):
                self.graph.freeze(ids, f"{node.name}: rule {rule} did not account for operand {arg.name}")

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


def build_channel_graph(gm: fx.GraphModule, rules: RuleTable | None = None) -> ChannelGraph:
    """Channel spaces, ties and frozen channels of a traced (shape-propagated) model."""
    return Builder(gm, rules or RULES).run()


def trace_for_channels(model: nn.Module, example: torch.Tensor, rules: RuleTable | None = None) -> fx.GraphModule:
    """``lit.graph.tracing.trace`` with every module class the rule table has a rule for kept whole (its rule
    says what it does), as the channel graph needs it."""
    return trace(model, example, leaf_types=(rules or RULES).module_types())

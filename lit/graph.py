"""Traced graph -> channel spaces and the ties between them (DESIGN.md, pruning semantics).

Every channel of every tensor gets an id (the ids of a tensor sit on its dimension 1). A
convolution or linear layer creates fresh ids for its filters (a *space*); per-channel ops
pass ids through; elementwise ops between tensors *tie* ids position by position
(union-find), so a residual add makes one class of every channel it joins; concat along
channels concatenates id lists; a depthwise conv passes its ids through. Any op this module
does not understand *keeps* (freezes) the ids it touches, and so do the model's inputs and
outputs: unknown means keep, never a guess.

What each op does is one entry in one of three tables at the bottom of this file
(MODULE_RULES, FUNCTION_RULES, METHOD_RULES): adding support for an op is adding an entry.
Every rule must account for *every* tensor operand of the op: an operand a rule does not
tie or map is frozen. The pruner's self-check (prune.self_check) proves the rules held on
every prune.
"""
from __future__ import annotations

import math
import operator
from dataclasses import dataclass, field
from typing import Callable

import torch
import torch.nn.functional as F
from torch import fx, nn

from lit.layers import module_layout
from lit.trace import output_shape


@dataclass
class LayerUse:
    """A module the pruner may slice, with the channel ids at each position of its input and output."""

    name: str
    role: str  # "dense" (conv/linear, groups=1) | "depthwise" | "per_channel" (BN, PReLU...)
    inputs: list[int]
    outputs: list[int]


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


Ids = "list[int] | None"
Rule = Callable[["_Builder", fx.Node], Ids]


class _Builder:
    """Walks the graph once, asking the rule tables what each node does to channel ids."""

    def __init__(self, gm: fx.GraphModule):
        self.gm = gm
        self.graph = ChannelGraph()
        self.ids: dict[fx.Node, list[int]] = {}

    # -- what rules use ------------------------------------------------------------------
    def shape(self, node) -> tuple[int, ...] | None:
        return output_shape(node) if isinstance(node, fx.Node) else None

    def tensor_operands(self, node: fx.Node) -> list[fx.Node]:
        """Every operand that is a tensor, with channel ids or not (a constant, a 1-D parameter)."""
        found: list[fx.Node] = []
        fx.node.map_arg((node.args, node.kwargs),
                        lambda n: found.append(n) if n not in found and (n in self.ids or self.shape(n)) else None)
        return found

    def new_ids(self, node: fx.Node, frozen_why: str | None = None) -> Ids:
        shape = self.shape(node)
        if shape is None or len(shape) < 2:
            return None
        ids = self.graph.fresh(shape[1])
        if frozen_why:
            self.graph.freeze(ids, frozen_why)
        return ids

    def keep(self, node: fx.Node, why: str) -> Ids:
        """The unknown-op answer: every channel in and out of ``node`` is kept."""
        for arg in self.tensor_operands(node):
            if arg in self.ids:
                self.graph.freeze(self.ids[arg], why)
        return self.new_ids(node, why)

    def record(self, name: str, role: str, inputs: list[int], outputs: list[int]) -> None:
        """Note a sliceable module; a module called again must see the same channels."""
        seen = self.graph.layers.get(name)
        if seen is None:
            self.graph.layers[name] = LayerUse(name, role, inputs, outputs)
        else:
            self.graph.tie(seen.inputs, inputs)
            self.graph.tie(seen.outputs, outputs)

    # -- the walk --------------------------------------------------------------------------
    def rule_for(self, node: fx.Node) -> tuple[Rule | None, str]:
        if node.op == "call_module":
            module = self.gm.get_submodule(node.target)
            if _exact_layout(module) is not None:
                return dense_layer, node.target
            return MODULE_RULES.get(type(module)), f"{node.target}: {type(module).__name__}"
        if node.op == "call_method":
            return METHOD_RULES.get(node.target), f"{node.name}: .{node.target}()"
        name = getattr(node.target, "__name__", str(node.target))
        return FUNCTION_RULES.get(node.target), f"{node.name}: {name}"

    def run(self) -> ChannelGraph:
        for node in self.gm.graph.nodes:
            if node.op == "placeholder":
                ids = self.new_ids(node, "model input")
            elif node.op == "get_attr":
                ids = self.new_ids(node, f"constant tensor {node.target}")
            elif node.op == "output":
                self.keep(node, "model output")
                continue
            else:
                if self.shape(node) is None and not self.tensor_operands(node):
                    continue  # shape arithmetic and the like
                rule, what = self.rule_for(node)
                ids = rule(self, node) if rule is not None else self.keep(node, f"{what} is not understood")
            if ids is not None:
                self.ids[node] = ids
        self._keep_parameters_read_elsewhere()
        return self.graph

    def _keep_parameters_read_elsewhere(self) -> None:
        """A sliced module's parameter read outside its own call (weight sharing, F.conv2d(x, m.weight))
        would be sliced under that reader too: such a module keeps all its channels."""
        for node in self.gm.graph.nodes:
            if node.op != "get_attr":
                continue
            owner = node.target.rpartition(".")[0]
            use = self.graph.layers.get(owner)
            if use is not None:
                why = f"{owner}: its {node.target.rpartition('.')[2]} is read outside the module"
                self.graph.freeze(use.inputs, why)
                self.graph.freeze(use.outputs, why)


# -- rules ------------------------------------------------------------------------------------
# Each takes the builder and a node and returns the ids of the node's output (None: no channels).

def metadata(b: _Builder, node: fx.Node) -> Ids:
    """x.shape, x.size(2), x.dim(): reads no channel values."""
    return None


def elementwise(b: _Builder, node: fx.Node) -> Ids:
    """Output channel c depends on channel c of each operand: ties every operand that carries the
    output's channels (same rank and channel count; spatial broadcasting is fine). An operand that
    broadcasts across channels keeps its own channels; a per-channel operand without ids (a constant
    of shape (C,1,1)) is not sliced, so the output keeps its channels."""
    out = b.shape(node)
    if out is None or len(out) < 2:
        return b.keep(node, f"{node.name}: elementwise op without a channel dimension")
    channels, result, unsliced_operand = out[1], None, False
    for arg in b.tensor_operands(node):
        shape, ids = b.shape(arg), b.ids.get(arg)
        if ids is not None and shape is not None and len(shape) == len(out) and shape[1] == channels:
            if result is None:
                result = ids
            else:
                b.graph.tie(result, ids)
            continue
        if ids is not None:
            b.graph.freeze(ids, f"{node.name}: operand does not carry the output's channels")
        position = None if shape is None else 1 - (len(out) - len(shape))
        if shape is None or (position is not None and position >= 0 and shape[position] != 1):
            unsliced_operand = True
    if result is None:
        return b.new_ids(node, f"{node.name}: no operand carries the output's channels")
    if unsliced_operand and channels > 1:
        b.graph.freeze(result, f"{node.name}: a per-channel operand LIT does not slice")
    return result


def first_operand(b: _Builder, node: fx.Node) -> Ids:
    """Values of the first operand only (dtype/device casts: x.to(y), x.type_as(y) read y's dtype)."""
    x = node.args[0] if node.args else None
    x_shape, out = b.shape(x), b.shape(node)
    if x in b.ids and x_shape and out and len(out) == len(x_shape) and out[1] == x_shape[1]:
        return b.ids[x]
    return b.keep(node, f"{node.name}: changes the channel layout")


def pad(b: _Builder, node: fx.Node) -> Ids:
    amounts = node.args[1] if len(node.args) > 1 else node.kwargs.get("pad")
    shape = b.shape(node.args[0]) if node.args else None
    if not isinstance(amounts, (list, tuple)) or shape is None or len(amounts) > 2 * (len(shape) - 2):
        return b.keep(node, f"{node.name}: padding over channels")
    return elementwise(b, node)


def _along_channels(dim, shape) -> bool:
    """Whether an op along ``dim`` mixes channels (None: PyTorch's implicit dim, often 1)."""
    return dim is None or shape is None or len(shape) < 2 or dim % len(shape) == 1


def softmax_module(b: _Builder, node: fx.Node) -> Ids:
    module = b.gm.get_submodule(node.target)
    if _along_channels(module.dim, b.shape(node.args[0]) if node.args else None):
        return b.keep(node, f"{node.target}: {type(module).__name__} over channels")
    return single_input_module(b, node)


def softmax_function(b: _Builder, node: fx.Node) -> Ids:
    dim = node.args[1] if len(node.args) > 1 else node.kwargs.get("dim")
    if not isinstance(dim, int) or _along_channels(dim, b.shape(node.args[0])):
        return b.keep(node, f"{node.name}: softmax over channels")
    return elementwise(b, node)


def single_input_module(b: _Builder, node: fx.Node) -> Ids:
    """A module rule's precondition: called on one tensor, nothing else (else: keep)."""
    if len(node.args) != 1 or node.kwargs or node.args[0] not in b.ids:
        return b.keep(node, f"{node.target}: called with unusual arguments")
    return elementwise(b, node)


def per_channel_module(b: _Builder, node: fx.Node) -> Ids:
    """BatchNorm, InstanceNorm, PReLU: one parameter entry per channel, sliced with the channel."""
    if len(node.args) != 1 or node.kwargs or node.args[0] not in b.ids:
        return b.keep(node, f"{node.target}: called with unusual arguments")
    module = b.gm.get_submodule(node.target)
    x_ids = b.ids[node.args[0]]
    if isinstance(module, nn.PReLU) and module.num_parameters == 1:
        return x_ids
    count = module.num_parameters if isinstance(module, nn.PReLU) else module.num_features
    if len(x_ids) != count or b.shape(node)[1] != count:
        return b.keep(node, f"{node.target}: channel count differs from its input")
    b.record(node.target, "per_channel", x_ids, x_ids)
    return x_ids


def dense_layer(b: _Builder, node: fx.Node) -> Ids:
    """Conv/ConvTranspose/Linear: a new space of filters reading the input's channels."""
    if len(node.args) != 1 or node.kwargs or node.args[0] not in b.ids:
        return b.keep(node, f"{node.target}: called with unusual arguments")
    name, module = node.target, b.gm.get_submodule(node.target)
    x_ids, layout, groups = b.ids[node.args[0]], module_layout(module), getattr(module, "groups", 1)
    in_shape = b.shape(node.args[0])
    if layout == "linear" and (in_shape is None or len(in_shape) != 2 or len(x_ids) != module.in_features):
        return b.keep(node, f"{name}: Linear over a non-channel dimension")
    if layout != "linear" and len(x_ids) != module.in_channels:
        return b.keep(node, f"{name}: input channels differ from in_channels")
    if groups == 1:
        out_ids = b.graph.spaces.get(name) or b.graph.fresh(
            module.out_features if layout == "linear" else module.out_channels)
        b.graph.spaces[name] = out_ids
        b.record(name, "dense", x_ids, out_ids)
        return out_ids
    if layout == "conv" and groups == module.in_channels == module.out_channels:
        b.record(name, "depthwise", x_ids, x_ids)
        return x_ids
    return b.keep(node, f"{name}: grouped convolution (groups={groups})")


def concat(b: _Builder, node: fx.Node) -> Ids:
    tensors = node.args[0] if node.args else node.kwargs.get("tensors")
    dim = node.args[1] if len(node.args) > 1 else node.kwargs.get("dim", 0)
    out = b.shape(node)
    if (not isinstance(tensors, (list, tuple)) or not isinstance(dim, int) or out is None or len(out) < 2
            or any(t not in b.ids or len(b.shape(t) or ()) != len(out) for t in tensors)):
        return b.keep(node, f"{node.name}: concatenation not understood")
    parts = [b.ids[t] for t in tensors]
    if dim % len(out) == 1:
        return [i for part in parts for i in part]
    for part in parts[1:]:  # along another dim, channel c of every part lands in channel c
        if len(part) != len(parts[0]):
            return b.keep(node, f"{node.name}: concatenation not understood")
        b.graph.tie(parts[0], part)
    return parts[0]


def reshape(b: _Builder, node: fx.Node) -> Ids:
    """Flatten/view that only drops size-1 spatial dims keeps channels in place."""
    x = node.args[0] if node.args else None
    before, after = b.shape(x), b.shape(node)
    if (x in b.ids and before and after and len(before) >= 2 and len(after) >= 2 and before[:2] == after[:2]
            and math.prod(before[2:]) == 1 and math.prod(after[2:]) == 1):
        return b.ids[x]
    return b.keep(node, f"{node.name}: reshape over channels")


def flatten_module(b: _Builder, node: fx.Node) -> Ids:
    if len(node.args) != 1 or node.kwargs:
        return b.keep(node, f"{node.target}: called with unusual arguments")
    return reshape(b, node)


def reduction(b: _Builder, node: fx.Node) -> Ids:
    """mean/sum/amax over spatial dims keep channels where they are; over batch or channels: keep."""
    x = node.args[0] if node.args else None
    dims = node.args[1] if len(node.args) > 1 else node.kwargs.get("dim")
    shape_in, shape_out = b.shape(x), b.shape(node)
    if x not in b.ids or dims is None or shape_in is None or shape_out is None or len(shape_out) < 2:
        return b.keep(node, f"{node.name}: reduction over channels")
    dims = [dims] if isinstance(dims, int) else list(dims)
    if not all(isinstance(d, int) for d in dims) or any(d % len(shape_in) in (0, 1) for d in dims):
        return b.keep(node, f"{node.name}: reduction over channels")
    if len(b.tensor_operands(node)) != 1:
        return b.keep(node, f"{node.name}: reduction with tensor arguments")
    return b.ids[x]


def _exact_layout(module: nn.Module):
    """Only torch.nn's own layer classes are dense layers here: a subclass may compute anything."""
    return module_layout(module) if type(module).__module__.startswith("torch.nn.modules") else None


# -- the tables ---------------------------------------------------------------------------------

_ELEMENTWISE_MODULES = (
    nn.ReLU, nn.ReLU6, nn.LeakyReLU, nn.ELU, nn.SELU, nn.CELU, nn.GELU, nn.SiLU, nn.Mish, nn.Sigmoid, nn.Tanh,
    nn.Hardswish, nn.Hardsigmoid, nn.Hardtanh, nn.Softplus, nn.Identity, nn.Dropout, nn.Dropout1d, nn.Dropout2d,
    nn.Dropout3d, nn.AlphaDropout, nn.MaxPool1d, nn.MaxPool2d, nn.MaxPool3d, nn.AvgPool1d, nn.AvgPool2d,
    nn.AvgPool3d, nn.AdaptiveAvgPool1d, nn.AdaptiveAvgPool2d, nn.AdaptiveAvgPool3d, nn.AdaptiveMaxPool1d,
    nn.AdaptiveMaxPool2d, nn.AdaptiveMaxPool3d, nn.Upsample, nn.UpsamplingNearest2d, nn.UpsamplingBilinear2d,
    nn.ZeroPad1d, nn.ZeroPad2d, nn.ZeroPad3d, nn.ConstantPad1d, nn.ConstantPad2d, nn.ConstantPad3d,
    nn.ReflectionPad1d, nn.ReflectionPad2d, nn.ReplicationPad1d, nn.ReplicationPad2d, nn.ReplicationPad3d,
)
_PER_CHANNEL_MODULES = (nn.BatchNorm1d, nn.BatchNorm2d, nn.BatchNorm3d, nn.SyncBatchNorm, nn.InstanceNorm1d,
                        nn.InstanceNorm2d, nn.InstanceNorm3d, nn.PReLU)

MODULE_RULES: dict[type, Rule] = {
    **{cls: single_input_module for cls in _ELEMENTWISE_MODULES},
    **{cls: per_channel_module for cls in _PER_CHANNEL_MODULES},
    nn.Softmax: softmax_module, nn.LogSoftmax: softmax_module,
    nn.Flatten: flatten_module,
}

_ELEMENTWISE_FUNCTIONS = (
    F.relu, F.relu_, F.relu6, F.leaky_relu, F.elu, F.selu, F.celu, F.gelu, F.silu, F.mish, F.hardswish,
    F.hardsigmoid, F.hardtanh, F.softplus, F.sigmoid, F.tanh, torch.relu, torch.relu_, torch.sigmoid, torch.tanh,
    torch.abs, torch.neg, torch.exp, torch.clamp, torch.clip, F.dropout, F.dropout1d, F.dropout2d, F.dropout3d,
    F.max_pool1d, F.max_pool2d, F.max_pool3d, F.avg_pool1d, F.avg_pool2d, F.avg_pool3d,
    F.adaptive_avg_pool1d, F.adaptive_avg_pool2d, F.adaptive_avg_pool3d, F.adaptive_max_pool1d,
    F.adaptive_max_pool2d, F.adaptive_max_pool3d, F.interpolate, F.upsample, operator.neg,
    operator.add, operator.sub, operator.mul, operator.truediv, operator.iadd, operator.isub, operator.imul,
    torch.add, torch.sub, torch.mul, torch.div, torch.maximum, torch.minimum,
)

FUNCTION_RULES: dict[Callable, Rule] = {
    **{fn: elementwise for fn in _ELEMENTWISE_FUNCTIONS},
    getattr: metadata,
    F.pad: pad,
    F.softmax: softmax_function, F.log_softmax: softmax_function, torch.softmax: softmax_function,
    torch.cat: concat, torch.concat: concat, torch.concatenate: concat,
    torch.flatten: reshape, torch.reshape: reshape, torch.squeeze: reshape,
    torch.mean: reduction, torch.sum: reduction, torch.amax: reduction,
}

METHOD_RULES: dict[str, Rule] = {
    **{name: elementwise for name in (
        "relu", "relu_", "sigmoid", "sigmoid_", "tanh", "tanh_", "abs", "neg", "exp", "clamp", "clamp_", "clip",
        "add", "sub", "mul", "div", "add_", "sub_", "mul_", "div_", "maximum", "minimum")},
    **{name: first_operand for name in ("contiguous", "clone", "detach", "float", "to", "type_as")},
    **{name: metadata for name in ("size", "dim", "numel", "type", "get_device")},
    **{name: reshape for name in ("flatten", "view", "reshape", "squeeze")},
    **{name: reduction for name in ("mean", "sum", "amax")},
    "softmax": softmax_function, "log_softmax": softmax_function,
}


def build_channel_graph(gm: fx.GraphModule) -> ChannelGraph:
    """Channel spaces, ties and frozen channels of a traced (shape-propagated) model."""
    return _Builder(gm).run()

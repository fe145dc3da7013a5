"""Traced graph -> channel spaces and the ties between them (DESIGN.md, pruning semantics).

Every channel of every tensor gets an id. A convolution or linear layer creates fresh ids
for its filters (a *space*); per-channel ops pass ids through; elementwise ops between
tensors *tie* ids position by position (union-find), so a residual add makes one class
of every channel it joins; concat along channels concatenates id lists; a depthwise conv
passes its ids through. Any op this module does not understand *freezes* the ids it
touches (they are always kept), and so do the model's inputs and outputs.

The result says, for every module to slice, which channel ids sit at which position of
its input and output; the pruner decides per class, and slices by position.
"""
from __future__ import annotations

import math
import operator
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import fx, nn

from lit.layers import module_layout
from lit.trace import output_shape

# ops that keep each channel where it is (elementwise in channels)
_PASS_MODULES = (
    nn.ReLU, nn.ReLU6, nn.LeakyReLU, nn.ELU, nn.SELU, nn.CELU, nn.GELU, nn.SiLU, nn.Mish, nn.Sigmoid, nn.Tanh,
    nn.Hardswish, nn.Hardsigmoid, nn.Hardtanh, nn.Softplus, nn.Identity, nn.Dropout, nn.Dropout1d, nn.Dropout2d,
    nn.Dropout3d, nn.AlphaDropout, nn.MaxPool1d, nn.MaxPool2d, nn.MaxPool3d, nn.AvgPool1d, nn.AvgPool2d,
    nn.AvgPool3d, nn.AdaptiveAvgPool1d, nn.AdaptiveAvgPool2d, nn.AdaptiveAvgPool3d, nn.AdaptiveMaxPool1d,
    nn.AdaptiveMaxPool2d, nn.AdaptiveMaxPool3d, nn.Upsample, nn.UpsamplingNearest2d, nn.UpsamplingBilinear2d,
    nn.ZeroPad1d, nn.ZeroPad2d, nn.ZeroPad3d, nn.ConstantPad1d, nn.ConstantPad2d, nn.ConstantPad3d,
    nn.ReflectionPad1d, nn.ReflectionPad2d, nn.ReplicationPad1d, nn.ReplicationPad2d, nn.ReplicationPad3d,
)
_PASS_FUNCTIONS = {
    F.relu, F.relu_, F.relu6, F.leaky_relu, F.elu, F.selu, F.celu, F.gelu, F.silu, F.mish, F.hardswish,
    F.hardsigmoid, F.hardtanh, F.softplus, F.sigmoid, F.tanh, torch.relu, torch.relu_, torch.sigmoid, torch.tanh,
    torch.abs, torch.neg, torch.exp, torch.clamp, torch.clip, F.dropout, F.dropout1d, F.dropout2d, F.dropout3d,
    F.max_pool1d, F.max_pool2d, F.max_pool3d, F.avg_pool1d, F.avg_pool2d, F.avg_pool3d,
    F.adaptive_avg_pool1d, F.adaptive_avg_pool2d, F.adaptive_avg_pool3d, F.adaptive_max_pool1d,
    F.adaptive_max_pool2d, F.adaptive_max_pool3d, F.interpolate, F.upsample, operator.neg, torch.nn.functional.pad,
}
_PASS_METHODS = {"relu", "relu_", "sigmoid", "tanh", "abs", "neg", "exp", "clamp", "clip", "contiguous", "clone",
                 "detach", "float", "to", "type_as", "sigmoid_", "tanh_", "clamp_"}
_BINARY = {operator.add, operator.sub, operator.mul, operator.truediv, operator.iadd, operator.isub,
           operator.imul, torch.add, torch.sub, torch.mul, torch.div, torch.maximum, torch.minimum}
_BINARY_METHODS = {"add", "sub", "mul", "div", "add_", "sub_", "mul_", "div_", "maximum", "minimum"}
_RESHAPES = {torch.flatten, torch.reshape, torch.squeeze}
_RESHAPE_METHODS = {"flatten", "view", "reshape", "squeeze"}
_REDUCTIONS = {torch.mean, torch.sum, torch.amax}
_REDUCTION_METHODS = {"mean", "sum", "amax"}
_METADATA_METHODS = {"size", "dim", "numel", "type", "get_device"}
_CAT = {torch.cat, torch.concat, torch.concatenate}
_PER_CHANNEL = (nn.BatchNorm1d, nn.BatchNorm2d, nn.BatchNorm3d, nn.InstanceNorm1d, nn.InstanceNorm2d,
                nn.InstanceNorm3d, nn.PReLU)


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


class _Builder:
    def __init__(self, gm: fx.GraphModule):
        self.gm = gm
        self.graph = ChannelGraph()
        self.ids: dict[fx.Node, list[int]] = {}

    # -- helpers ------------------------------------------------------------------------
    def _shape(self, node) -> tuple[int, ...] | None:
        return output_shape(node) if isinstance(node, fx.Node) else None

    def _tensor_args(self, node: fx.Node) -> list[fx.Node]:
        found = []
        fx.node.map_arg((node.args, node.kwargs), lambda n: found.append(n) if n in self.ids else None)
        return found

    def _new(self, node: fx.Node, frozen_why: str | None = None) -> list[int] | None:
        shape = self._shape(node)
        if shape is None or len(shape) < 2:
            return None
        ids = self.graph.fresh(shape[1])
        if frozen_why:
            self.graph.freeze(ids, frozen_why)
        return ids

    def unknown(self, node: fx.Node, why: str) -> list[int] | None:
        for arg in self._tensor_args(node):
            self.graph.freeze(self.ids[arg], why)
        return self._new(node, why)

    def _record(self, name: str, role: str, inputs: list[int], outputs: list[int]) -> None:
        """Note a sliceable module; a module called again must see the same channels."""
        seen = self.graph.layers.get(name)
        if seen is None:
            self.graph.layers[name] = LayerUse(name, role, inputs, outputs)
        else:
            self.graph.tie(seen.inputs, inputs)
            self.graph.tie(seen.outputs, outputs)

    # -- node kinds ---------------------------------------------------------------------
    def module(self, node: fx.Node) -> list[int] | None:
        module = self.gm.get_submodule(node.target)
        x = node.args[0] if node.args else None
        x_ids = self.ids.get(x)
        if x_ids is None or len(node.args) != 1 or node.kwargs:
            return self.unknown(node, f"{node.target}: called with unusual arguments")
        layout = module_layout(module)
        if layout is not None:
            return self._layer(node, module, layout, x_ids)
        if isinstance(module, _PER_CHANNEL):
            if isinstance(module, nn.PReLU) and module.num_parameters == 1:
                return x_ids
            if len(x_ids) != _channel_count(module):
                return self.unknown(node, f"{node.target}: channel count differs from its input")
            self._record(node.target, "per_channel", x_ids, x_ids)
            return x_ids
        if isinstance(module, _PASS_MODULES):
            return x_ids
        if isinstance(module, (nn.Softmax, nn.LogSoftmax)) and _acts_off_channels(module.dim, self._shape(x)):
            return x_ids
        if isinstance(module, nn.Flatten):
            return self._reshape(node, x)
        return self.unknown(node, f"{node.target}: {type(module).__name__} is not understood")

    def _layer(self, node, module, layout, x_ids) -> list[int] | None:
        name, groups = node.target, getattr(module, "groups", 1)
        in_shape = self._shape(node.args[0])
        if layout == "linear" and (in_shape is None or len(in_shape) != 2 or len(x_ids) != module.in_features):
            return self.unknown(node, f"{name}: Linear over a non-channel dimension")
        if layout != "linear" and len(x_ids) != (module.in_channels):
            return self.unknown(node, f"{name}: input channels differ from in_channels")
        if groups == 1:
            out_ids = self.graph.spaces.get(name) or self.graph.fresh(
                module.out_features if layout == "linear" else module.out_channels)
            self.graph.spaces[name] = out_ids
            self._record(name, "dense", x_ids, out_ids)
            return out_ids
        if layout == "conv" and groups == module.in_channels == module.out_channels:
            self._record(name, "depthwise", x_ids, x_ids)
            return x_ids
        return self.unknown(node, f"{name}: grouped convolution (groups={groups})")

    def _reshape(self, node: fx.Node, x: fx.Node) -> list[int] | None:
        """Flatten/view that only drops size-1 spatial dims keeps channels in place."""
        before, after = self._shape(x), self._shape(node)
        if (before and after and len(before) >= 2 and len(after) >= 2 and before[:2] == after[:2]
                and math.prod(before[2:]) == 1 and math.prod(after[2:]) == 1):
            return self.ids[x]
        return self.unknown(node, f"{node.name}: reshape over channels")

    def binary(self, node: fx.Node) -> list[int] | None:
        out_shape = self._shape(node)
        if out_shape is None or len(out_shape) < 2:
            return self.unknown(node, f"{node.name}: elementwise op without a channel dimension")
        aligned, out_ids = [], None
        for arg in self._tensor_args(node):
            shape = self._shape(arg)
            if shape is not None and len(shape) == len(out_shape) and shape[1] == out_shape[1]:
                aligned.append(self.ids[arg])
            else:  # broadcast across channels: its own channels are used in a way we do not slice
                self.graph.freeze(self.ids[arg], f"{node.name}: broadcast across channels")
        for ids in aligned:
            if out_ids is None:
                out_ids = ids
            else:
                self.graph.tie(out_ids, ids)
        return out_ids if out_ids is not None else self._new(node, f"{node.name}: broadcast across channels")

    def cat(self, node: fx.Node) -> list[int] | None:
        tensors = node.args[0] if node.args else node.kwargs.get("tensors")
        dim = node.args[1] if len(node.args) > 1 else node.kwargs.get("dim", 0)
        out_shape = self._shape(node)
        if (not isinstance(tensors, (list, tuple)) or out_shape is None or len(out_shape) < 2
                or any(t not in self.ids for t in tensors)):
            return self.unknown(node, f"{node.name}: concatenation not understood")
        parts = [self.ids[t] for t in tensors]
        if dim in (1, 1 - len(out_shape)):
            return [i for part in parts for i in part]
        for part in parts[1:]:
            self.graph.tie(parts[0], part)
        return parts[0]

    def reduction(self, node: fx.Node) -> list[int] | None:
        x = node.args[0]
        dims = node.args[1] if len(node.args) > 1 else node.kwargs.get("dim")
        shape_in, shape_out = self._shape(x), self._shape(node)
        if dims is None or shape_in is None or shape_out is None or len(shape_out) < 2:
            return self.unknown(node, f"{node.name}: reduction over channels")
        dims = [dims] if isinstance(dims, int) else list(dims)
        if any(d % len(shape_in) in (0, 1) for d in dims):
            return self.unknown(node, f"{node.name}: reduction over channels")
        return self.ids[x]

    def function(self, node: fx.Node) -> list[int] | None:
        target = node.target
        is_method = node.op == "call_method"
        x = node.args[0] if node.args else None
        if target is getattr or (is_method and target in _METADATA_METHODS):
            return None  # x.shape, x.size(2): reads no channel values
        if (target in _PASS_METHODS if is_method else target in _PASS_FUNCTIONS) and x in self.ids:
            if target is F.pad and not _pad_is_spatial(node, self._shape(x)):
                return self.unknown(node, f"{node.name}: padding over channels")
            same = self._shape(x) and self._shape(node) and self._shape(x)[1] == self._shape(node)[1]
            return self.ids[x] if same else self.unknown(node, f"{node.name}: changes the channel count")
        if target in _BINARY_METHODS if is_method else target in _BINARY:
            return self.binary(node)
        if not is_method and target in _CAT:
            return self.cat(node)
        if (target in _RESHAPE_METHODS if is_method else target in _RESHAPES) and x in self.ids:
            return self._reshape(node, x)
        if (target in _REDUCTION_METHODS if is_method else target in _REDUCTIONS) and x in self.ids:
            return self.reduction(node)
        name = target if isinstance(target, str) else getattr(target, "__name__", str(target))
        return self.unknown(node, f"{node.name}: {name} is not understood")

    def run(self) -> ChannelGraph:
        for node in self.gm.graph.nodes:
            if node.op == "placeholder":
                ids = self._new(node, "model input")
            elif node.op == "get_attr":
                ids = self._new(node, f"constant tensor {node.target}")
            elif node.op == "call_module":
                ids = self.module(node)
            elif node.op in ("call_function", "call_method"):
                shape = self._shape(node)
                if shape is None and not self._tensor_args(node):
                    continue  # shape arithmetic and the like
                ids = self.function(node)
            elif node.op == "output":
                self.unknown(node, "model output")
                continue
            else:
                ids = self.unknown(node, f"{node.op} node")
            if ids is not None:
                self.ids[node] = ids
        return self.graph


def _acts_off_channels(dim: int | None, shape: tuple[int, ...] | None) -> bool:
    """Whether an op along `dim` leaves channels independent (None: PyTorch's implicit dim, often 1)."""
    return dim is not None and shape is not None and len(shape) > 1 and dim % len(shape) != 1


def _channel_count(module: nn.Module) -> int:
    return module.num_parameters if isinstance(module, nn.PReLU) else module.num_features


def _pad_is_spatial(node: fx.Node, shape) -> bool:
    pad = node.args[1] if len(node.args) > 1 else node.kwargs.get("pad")
    return isinstance(pad, (list, tuple)) and shape is not None and len(pad) <= 2 * (len(shape) - 2)


def build_channel_graph(gm: fx.GraphModule) -> ChannelGraph:
    """Channel spaces, ties and frozen channels of a traced (shape-propagated) model."""
    return _Builder(gm).run()

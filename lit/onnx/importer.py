"""ONNX -> torch.fx: a graph the pruner already understands (docs/design.md, "ONNX").

Each ONNX node becomes one of:
- a torch layer holding the node's constant weights (Conv, ConvTranspose, Gemm and MatMul by a
  constant, BatchNormalization, PRelu, Mul/Add/Sub/Div by a per-channel constant): the layers the
  plan slices, each remembering which initializer or Constant node its tensors came from;
- ``ChannelPieces``: Split, or a Slice, along the channels (the plan gives each piece its own width);
- a torch op whose channel rule LIT has (Add/Sub/Mul/Div/Max/Min of two tensors, Concat, Flatten,
  GlobalAveragePool, ReduceMean, Reshape to (N, -1));
- ``OnnxPointwise`` / ``OnnxSpatial`` (``lit.onnx.ops``): an op that treats every channel alike and on its own
  (activations, scalar arithmetic, pools, Resize, Pad over the spatial dims), computed by ONNX Runtime
  itself (a one-node model), so nothing about its arithmetic is reimplemented;
- ``OnnxOp``: everything else, also computed by ONNX Runtime and kept whole (its
  channels are never pruned): unknown means keep.
The torch graph is only for planning; the pruned file is the (normalized) ONNX graph with smaller tensors.
"""
from __future__ import annotations

import math
import operator
import re
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import fx, nn

from lit.families import CONVS, TRANSPOSED_CONVS
from lit.onnx.access import STANDARD_DOMAINS, OnnxGraph, attributes, outer_scope, value_shapes
from lit.onnx.ops import BINARY, ChannelConstant, ChannelPieces, OnnxOp, OnnxPointwise, OnnxSpatial

POINTWISE = {"Relu", "Sigmoid", "Tanh", "LeakyRelu", "Elu", "Selu", "Celu", "HardSigmoid", "HardSwish", "Clip",
             "Softplus", "Softsign", "Abs", "Neg", "Exp", "Log", "Sqrt", "Reciprocal", "Erf", "Floor", "Ceil",
             "Round", "Sign", "Identity", "Dropout", "Cast", "Mish", "Gelu", "ThresholdedRelu", "Shrink",
             "Add", "Sub", "Mul", "Div", "Pow", "Max", "Min"}  # the last ones with scalar constants only
SPATIAL = {"MaxPool", "AveragePool", "LpPool", "Resize", "Upsample", "Pad", "GlobalMaxPool", "GlobalLpPool"}
CHANNEL_CONSTANT = {"Add", "Sub", "Mul", "Div"}


@dataclass
class Source:
    """Where a torch layer's tensors live in the ONNX file: tensor role -> (value name, original shape)."""

    node: int  # index of the ONNX node
    tensors: dict[str, tuple[str, tuple[int, ...]]] = field(default_factory=dict)
    taken_in: tuple[int, ...] = ()  # the other nodes the layer stands for (a GroupNorm's reshapes and norm)


@dataclass
class ImportedOnnx:
    module: fx.GraphModule
    sources: dict[str, Source]  # torch layer name -> its ONNX tensors
    input_name: str
    values: dict[str, str] = field(default_factory=dict)  # ONNX value name -> fx node name
    flattens: dict[str, str] = field(default_factory=dict)  # Reshape shape constant -> the value it flattens
    resized: dict[str, str] = field(default_factory=dict)  # Resize sizes constant -> the value it resizes
    reshapes: dict[int, str] = field(default_factory=dict)  # Reshape node -> its output (its shape written anew)


class _Importer:
    def __init__(self, proto, shapes: dict[str, tuple], outputs: list[str] | None):
        self.proto, self.shapes, self.onnx = proto, shapes, OnnxGraph(proto)
        self.ranks = {name: len(shape) for name, shape in shapes.items()}
        self.flattens: dict[str, str] = {}  # Reshape-to-(N, -1) shape constant -> the value it reshapes
        self.resized: dict[str, str] = {}  # Resize output-sizes constant -> the value it resizes
        self.reshapes: dict[int, str] = {}  # Reshape node -> its output value, whose pruned shape the file gets
        self.outputs = outputs or self.onnx.outputs
        self.constants, self.uses, self.opset = self.onnx.constants, self.onnx.uses, self.onnx.opset
        self.graph, self.root, self.values = fx.Graph(), nn.Module(), {}
        self.sources: dict[str, Source] = {}
        self.consumed: set[int] = set()  # nodes a layer took in (a MatMul's bias Add): their outputs are its

    def weight(self, name: str) -> np.ndarray | None:
        """A float32 constant only this node reads (so slicing it changes nothing else)."""
        value = self.constants.get(name)
        if value is None or value.dtype != np.float32 or self.uses.get(name, 0) != 1:
            return None
        return value

    def name_for(self, index: int, node, path: str | None = None) -> str:
        """A unique module name: a layer's module path where the file records one (``layer1.0.conv1``),
        else the node's own name (``p2o.Conv.3`` -> ``p2o_Conv_3``)."""
        if path:
            parts = [_identifier(p) for p in path.split(".")]
            if all(parts) and not self._taken(parts):
                return ".".join(parts)
        name = _identifier(node.name) or f"{node.op_type.lower()}_{index}"
        name = name if name[0].isalpha() else f"n{name}"
        while self._taken([name]):
            name = f"{name}_{index}"
        return name

    def _taken(self, parts: list[str]) -> bool:
        """Whether the path is in use, or needs a container where a layer sits."""
        module = self.root
        for part in parts:
            if part not in module._modules:
                return hasattr(module, part) or type(module) is not nn.Module
            module = module._modules[part]
        return True

    def _add(self, name: str, module: nn.Module) -> None:
        parent = self.root
        *path, last = name.split(".")
        for part in path:
            if part not in parent._modules:
                parent.add_module(part, nn.Module())
            parent = parent._modules[part]
        parent.add_module(last, module)

    def add_layer(self, index: int, node, module: nn.Module, tensors: dict, inputs: list[str],
                  taken_in: tuple[int, ...] = ()):
        name = self.name_for(index, node, self.onnx.layer_name(node, index))
        self._add(name, module)
        self.sources[name] = Source(index, {role: (v, tuple(self.constants[v].shape)) for role, v in tensors.items()},
                                    taken_in)
        return self.graph.call_module(name, tuple(self.values[i] for i in inputs))

    def constant(self, name: str):
        """A constant of the file as a tensor the imported graph holds (a buffer; LIT's rules keep its channels)."""
        attribute = f"constant_{len(self.root._buffers)}"
        self.root.register_buffer(attribute, torch.from_numpy(self.constants[name].copy()))
        return self.graph.get_attr(attribute)

    def opaque(self, index: int, node, kind: type[OnnxOp] = OnnxOp, follows: str | None = None):
        name = self.name_for(index, node)
        needed = [*node.input, *outer_scope(node)]
        version = next((o.version for o in self.proto.opset_import if o.domain == node.domain), 1)
        module = kind(node, {n: self.constants[n] for n in needed if n in self.constants}, self.opset, version, follows)
        self._add(name, module)
        return self.graph.call_module(name, tuple(self.values[n] for n in module.variable))

    def run(self) -> ImportedOnnx:
        inputs = [self.onnx.input().name]
        self.values[inputs[0]] = self.graph.placeholder(re.sub(r"\W", "_", inputs[0]) or "input")
        for index, node in enumerate(self.proto.graph.node):
            if node.op_type == "Constant" and node.output[0] in self.constants or index in self.consumed:
                continue
            # an op outside the ONNX standard (ONNX Runtime's com.microsoft ops): computed by ONNX Runtime, its
            # channels kept; one ORT has no kernel for fails the import check, and the file is refused
            result = (self.convert(index, node) if node.domain in STANDARD_DOMAINS
                      else self.fused_matmul(node) or self.opaque(index, node))
            module = self._module_of(result)
            pieces = (isinstance(module, ChannelPieces) and not module.single) or (
                result.op == "call_function" and result.target is torch.split)
            if sum(1 for n in node.output if n) == 1 and node.output[0] and not pieces:
                self.values[node.output[0]] = result
                continue
            pick = operator.getitem if pieces else _item
            for k, name in enumerate(node.output):
                if name:
                    self.values[name] = self.graph.call_function(pick, (result, k))
        results = [self.values[name] for name in self.outputs]
        self.graph.output(results[0] if len(results) == 1 else tuple(results))
        names = {value: node.name for value, node in self.values.items()}
        return ImportedOnnx(fx.GraphModule(self.root, self.graph), self.sources, inputs[0], names, self.flattens,
                            self.resized, self.reshapes)

    def _module_of(self, result) -> nn.Module | None:
        return self.root.get_submodule(result.target) if result.op == "call_module" else None

    def convert(self, index: int, node):
        op, ins = node.op_type, list(node.input)
        variable = [n for n in ins if n and n not in self.constants]
        layer = LAYERS.get(op)
        made = layer(self, index, node, attributes(node)) if layer else None
        if made is not None:
            return made
        if op in BINARY and len(variable) == 2 and len(ins) == 2:
            return self.graph.call_function(BINARY[op], (self.values[ins[0]], self.values[ins[1]]))
        if op == "Concat" and variable and all(n in variable or self.constants[n].dtype.kind == "f" for n in ins):
            axis = attributes(node)["axis"]  # a constant part (ViT's class token): a tensor of the graph's own
            return self.graph.call_function(torch.cat, ([self.values[n] if n in variable else self.constant(n)
                                                         for n in ins], axis))
        if op == "MatMul" and len(variable) == 2 == len(ins):  # attention's q @ k and attn @ v
            return self.graph.call_function(torch.matmul, (self.values[ins[0]], self.values[ins[1]]))
        shaped = self.shape_op(node, variable) or self.dims_op(index, node, variable)
        if shaped is not None:
            return shaped
        scalar_rest = len(variable) == 1 and all(self.constants[n].size == 1 for n in ins if n and n != variable[0])
        same_shape = self.shapes.get(node.output[0]) == self.shapes.get(variable[0]) if variable else False
        if op in POINTWISE and scalar_rest and len(node.output) == 1 and (ins[0] == variable[0] or same_shape):
            # a scalar first (0.5 * x, 1 - x) is as elementwise, where the output keeps the tensor's shape
            return self.opaque(index, node, OnnxPointwise)
        sized = op == "Resize" and len(ins) > 3 and bool(ins[3])  # output sizes given: N and C among them
        spatial = (op in SPATIAL and (not sized or self.sizes_follow(ins[0], ins[3]))) or (
            op == "Slice" and self.slices_spatial_dims(node))
        if spatial and ins and ins[0] == variable[0] and len(variable) == 1 and len(node.output) == 1:
            if sized:
                self.resized[ins[3]] = ins[0]
            return self.opaque(index, node, OnnxSpatial, follows=ins[3] if sized else None)  # its rule: N, C stay
        return self.opaque(index, node)

    def sizes_follow(self, value: str, sizes_name: str) -> bool:
        """Whether a Resize's constant output ``sizes`` (the normal form folds ``Shape(x)[:2]`` into them) begin
        with ``value``'s own N and C, and only this Resize reads them: then N and C follow the input when
        channels go (``OnnxOp.follows``, and the written file's constant, lit.onnx.prune_file.write_back)."""
        sizes, shape = self.constants.get(sizes_name), self.shapes.get(value)
        return (sizes is not None and shape is not None and sizes.ndim == 1 and len(sizes) == len(shape) >= 3
                and self.uses.get(sizes_name) == 1 and [int(v) for v in sizes[:2]] == list(shape[:2]))

    def slices_spatial_dims(self, node) -> bool:
        """A Slice whose axes are all after the channels (a crop): N and C pass, in order."""
        rank = self.ranks.get(node.input[0])
        attrs = attributes(node)
        axes = attrs.get("axes") if "axes" in attrs else (
            self.constants.get(node.input[3]) if len(node.input) > 3 and node.input[3] else None)
        if rank is None or axes is None:
            return False
        return all(int(a) % rank >= 2 for a in np.asarray(axes).reshape(-1))

    def flattens_to_rows(self, value: str, shape_name: str, allowzero: int) -> bool:
        """Whether Reshape(value, shape) is flatten(value, 1): at every batch size for shape (0, -1), (-1, F) or
        (0, F) with F the size of one sample, at the one batch size the file runs for (N, F) with N the batch
        literal (the dynamo exporter's); the written file gets F anew after the prune."""
        target, shape = self.constants.get(shape_name), self.shapes.get(value)
        if target is None or target.shape != (2,) or self.uses.get(shape_name) != 1 or not shape or len(shape) < 2:
            return False
        if any(d is None for d in shape[1:]):
            return False
        first, second = (int(v) for v in target)
        per_sample = math.prod(shape[1:])
        return ((first == 0 and not allowzero and second in (-1, per_sample)) or (first == -1 and second == per_sample)
                or (first == shape[0] and first > 0 and second in (-1, per_sample)))

    def shape_op(self, node, variable: list[str]):
        """Flatten, Reshape to (N, -1), GlobalAveragePool, ReduceMean: torch ops with LIT rules."""
        op, attrs = node.op_type, attributes(node)
        if len(variable) != 1 or node.input[0] != variable[0]:
            return None
        x, rank = self.values[variable[0]], self.ranks.get(variable[0])
        if op == "Flatten" and attrs.get("axis", 1) == 1:
            return self.graph.call_function(torch.flatten, (x, 1))
        if op == "Transpose" and rank and "perm" in attrs:  # channels-last blocks (ConvNeXt, ViT MLPs)
            return self.graph.call_method("permute", (x, *attrs["perm"]))
        if op == "Reshape" and self.flattens_to_rows(variable[0], node.input[1], attrs.get("allowzero", 0)):
            self.flattens[node.input[1]] = variable[0]
            return self.graph.call_function(torch.flatten, (x, 1))
        if op == "GlobalAveragePool" and rank and rank >= 3:
            return self.graph.call_function(torch.mean, (x, tuple(range(2, rank))), {"keepdim": True})
        if op == "ReduceMean" and rank:
            axes = attrs.get("axes")
            if axes is None and len(node.input) > 1:
                axes = self.constants[node.input[1]].tolist()
            if axes:
                axes = tuple(sorted(a % rank for a in axes))
                return self.graph.call_function(torch.mean, (x, axes), {"keepdim": bool(attrs.get("keepdims", 1))})
        return None


    def fused_matmul(self, node):
        """ONNX Runtime's FusedMatMul (its rewrite of attention's ``q @ k.T * scale``), transposes of the two matrix
        dims only: torch's matmul of the (transposed) operands times alpha. Others: None (computed by ORT)."""
        attrs, ins = attributes(node), list(node.input)
        if (node.op_type != "FusedMatMul" or node.domain != "com.microsoft" or len(ins) != 2
                or any(n in self.constants for n in ins) or attrs.get("transBatchA", 0) or attrs.get("transBatchB", 0)):
            return None
        a, b = (self.values[n] for n in ins)
        if attrs.get("transA", 0):
            a = self.graph.call_function(torch.transpose, (a, -2, -1))
        if attrs.get("transB", 0):
            b = self.graph.call_function(torch.transpose, (b, -2, -1))
        product = self.graph.call_function(torch.matmul, (a, b))
        alpha = float(attrs.get("alpha", 1.0))
        return product if alpha == 1.0 else self.graph.call_function(torch.mul, (product, alpha))

    def dims_op(self, index: int, node, variable: list[str]):
        """Reshape to constant sizes, Softmax along one axis, Split / Slice / Squeeze / Unsqueeze off the channels:
        attention's head split and merge as torch ops with LIT rules. A Reshape's channel-carrying sizes are written
        computed from its input's shape (each merged dim the product of the dims it merges, a split dim's outer part
        the rest of it), so the rules let them follow a prune, and the written file gets its constant anew from the
        pruned graph's shape there (``ImportedOnnx.reshapes``); its -1 and copied 0 entries stay as they were."""
        op, attrs, ins = node.op_type, attributes(node), list(node.input)
        if not variable or ins[0] != variable[0] or len(variable) != 1 or sum(1 for o in node.output if o) < 1:
            return None
        x, rank, shape = self.values[ins[0]], self.ranks.get(ins[0]), self.shapes.get(ins[0])
        if not rank or shape is None or any(not isinstance(d, int) for d in shape):
            return None
        if op == "Softmax" and len(node.output) == 1:
            axis = attrs.get("axis", -1 if self.opset >= 13 else 1) % rank
            if self.opset >= 13 or axis == rank - 1:  # before opset 13 it flattens the dims from axis on
                return self.graph.call_function(torch.softmax, (x, axis))
            return None
        if op == "Reshape" and len(ins) == 2 and ins[1] in self.constants and len(node.output) == 1:
            after = self.shapes.get(node.output[0])
            if after is None or any(not isinstance(d, int) for d in after) or not after:
                return None
            sizes = _following_sizes(self.graph, x, tuple(shape), tuple(after))
            self.reshapes[index] = node.output[0]
            return self.graph.call_function(torch.reshape, (x, sizes))
        axes = attrs.get("axes")
        if axes is None and len(ins) > 1 and ins[1] and op in ("Squeeze", "Unsqueeze"):
            axes = self.constants.get(ins[1])
            if axes is None:
                return None
        if op in ("Squeeze", "Unsqueeze") and axes is not None and len(node.output) == 1:
            axes = [int(a) for a in np.asarray(axes).reshape(-1)]
            out_rank = rank + (len(axes) if op == "Unsqueeze" else -len(axes))
            axes = sorted(a % (out_rank if op == "Unsqueeze" else rank) for a in axes)
            if op == "Squeeze":
                return self.graph.call_function(torch.squeeze, (x, tuple(axes)))
            for a in axes:
                x = self.graph.call_function(torch.unsqueeze, (x, a))
            return x
        if op == "Slice" and self.opset >= 10 and len(node.output) == 1:  # along dim 0 ((3, N, heads, ..) of qkv)
            names = [*ins[1:], "", "", ""][:4]
            bounds = [self.constants.get(n) if n else None for n in names]
            if any(n and b is None for n, b in zip(names, bounds)) or bounds[2] is None:
                return None
            starts, ends, axes = ([int(v) for v in np.asarray(b).reshape(-1)] for b in bounds[:3])
            steps = [1] if bounds[3] is None else [int(v) for v in np.asarray(bounds[3]).reshape(-1)]
            if [a % rank for a in axes] != [0] or steps != [1]:
                return None
            start, end = (min(max(v + shape[0] if v < 0 else v, 0), shape[0]) for v in (starts[0], ends[0]))
            return self.graph.call_function(operator.getitem, (x, (slice(start, end),))) if start < end else None
        axis = attrs.get("axis", 0) % rank
        index_value = self.constants.get(ins[1]) if op == "Gather" and len(ins) == 2 else None
        if index_value is not None and index_value.ndim == 0 and index_value.dtype.kind == "i" and len(node.output) == 1:
            picked = int(index_value) % shape[axis]  # x[:, 0]: a ViT's class token
            return self.graph.call_function(operator.getitem, (x, (*[slice(None)] * axis, picked)))
        if op == "Split" and axis != 1:
            sizes = attrs.get("split")
            if sizes is None and len(ins) > 1 and ins[1]:
                sizes = self.constants.get(ins[1])
            if sizes is None:
                count = attrs.get("num_outputs", len(node.output))
                part = -(-shape[axis] // count)
                sizes = [min(part, shape[axis] - k * part) for k in range(count)]
            sizes = [int(v) for v in np.asarray(sizes).reshape(-1)]
            if len(sizes) == len(node.output) and sum(sizes) == shape[axis] and min(sizes) > 0:
                return self.graph.call_function(torch.split, (x, sizes, axis))
        return None


def _following_sizes(graph: fx.Graph, x: fx.Node, before: tuple[int, ...], after: tuple[int, ...]) -> tuple:
    """Sizes for ``x.reshape`` from ``before`` to ``after`` (row-major), each aligned run of dims written from
    ``x``'s own shape: a dim kept as it is, a merge as the product of the dims it merges, a split with its
    second-innermost part (the heads of (heads, head size), of (3, heads, head size)) the rest of the dim and
    the others literal. Runs that regroup several dims into several stay literal (LIT's reshape rule keeps them)."""
    shape = graph.call_function(getattr, (x, "shape"))

    def dim(k: int):
        return graph.call_function(operator.getitem, (shape, k))

    sizes: list = list(after)
    i = j = 0
    while i < len(before) or j < len(after):
        start_i, start_j = i, j
        left, right = 1, 1
        if i < len(before):
            left, i = before[i], i + 1
        if j < len(after):
            right, j = after[j], j + 1
        while left != right and (i < len(before) or j < len(after)):
            if left < right and i < len(before) or j >= len(after):
                left, i = left * before[i], i + 1
            else:
                right, j = right * after[j], j + 1
        ins, outs = list(range(start_i, i)), list(range(start_j, j))
        if left != right or not ins or not outs or (len(ins) > 1 and len(outs) > 1):
            continue
        if len(outs) == 1:
            size = dim(ins[0])
            for k in ins[1:]:
                size = graph.call_function(operator.mul, (size, dim(k)))
            sizes[outs[0]] = size
        elif after[outs[-1]] > 1 and len(outs) >= 2:
            carrier = outs[-2]
            rest = math.prod(after[k] for k in outs if k != carrier)
            sizes[carrier] = graph.call_function(operator.floordiv, (dim(ins[0]), rest))
    return tuple(sizes)


def _identifier(text: str) -> str:
    part = re.sub(r"\W", "_", text).strip("_")
    return part if not part or part[0].isalpha() or part.isdigit() else f"n{part}"


def _item(values, k: int):
    return values[k]


def _conv(imp: _Importer, index, node, attrs, transposed: bool = False):
    weight = imp.weight(node.input[1]) if len(node.input) > 1 else None
    bias = imp.weight(node.input[2]) if len(node.input) > 2 and node.input[2] else None
    if weight is None or (len(node.input) > 2 and node.input[2] and bias is None) or weight.ndim not in (3, 4, 5):
        return None
    dims = weight.ndim - 2
    pads = attrs.get("pads", [0] * 2 * dims)
    if attrs.get("auto_pad", b"NOTSET") not in (b"NOTSET", b"VALID") or pads[:dims] != pads[dims:]:
        return None
    if transposed and (attrs.get("output_shape") or attrs.get("auto_pad", b"NOTSET") != b"NOTSET"):
        return None
    groups, kernel = attrs.get("group", 1), weight.shape[2:]
    common = dict(stride=attrs.get("strides", [1] * dims), padding=pads[:dims],
                  dilation=attrs.get("dilations", [1] * dims), groups=groups, bias=bias is not None)
    if transposed:
        layer = TRANSPOSED_CONVS[dims - 1](
            weight.shape[0], weight.shape[1] * groups, kernel, output_padding=attrs.get("output_padding", [0] * dims),
            **common)
    else:
        layer = CONVS[dims - 1](weight.shape[1] * groups, weight.shape[0], kernel, **common)
    with torch.no_grad():
        layer.weight.copy_(torch.from_numpy(weight.copy()))
        if bias is not None:
            layer.bias.copy_(torch.from_numpy(bias.copy()))
    tensors = {"weight": node.input[1], **({"bias": node.input[2]} if bias is not None else {})}
    return imp.add_layer(index, node, layer.eval(), tensors, [node.input[0]])


def _channel_width(imp: _Importer, value: str) -> int | None:
    shape = imp.shapes.get(value)
    return shape[1] if shape and len(shape) >= 2 and isinstance(shape[1], int) else None


def _split(imp: _Importer, index, node, attrs):
    """Split along the channels into pieces of known sizes (attribute, input, or equal parts)."""
    width, rank = _channel_width(imp, node.input[0]), imp.ranks.get(node.input[0])
    if width is None or node.input[0] in imp.constants or attrs.get("axis", 0) % rank != 1:
        return None
    sizes = attrs.get("split")
    if sizes is None and len(node.input) > 1 and node.input[1]:
        sizes = imp.constants.get(node.input[1])
        if sizes is None:
            return None
    if sizes is None:  # equal parts (the last one smaller), as ONNX defines it
        count = attrs.get("num_outputs", len(node.output))
        size = -(-width // count)
        sizes = [min(size, width - k * size) for k in range(count)]
    sizes = [int(s) for s in np.asarray(sizes).reshape(-1)]
    if len(sizes) != len(node.output) or sum(sizes) != width or min(sizes) < 0:
        return None
    starts = np.cumsum([0, *sizes[:-1]]).tolist()
    module = ChannelPieces(width, [(a, a + n) for a, n in zip(starts, sizes)], single=False)
    return imp.add_layer(index, node, module, {}, [node.input[0]])


def _slice(imp: _Importer, index, node, attrs):
    """Slice of one contiguous range of the channels, step 1, constant bounds."""
    width, rank = _channel_width(imp, node.input[0]), imp.ranks.get(node.input[0])
    if width is None or node.input[0] in imp.constants:
        return None
    if imp.opset < 10:
        bounds = [attrs.get("starts"), attrs.get("ends"), attrs.get("axes"), None]
    else:
        names = [*node.input[1:], "", "", ""][:4]
        if any(n and n not in imp.constants for n in names):
            return None
        bounds = [imp.constants[n] if n else None for n in names]
    starts, ends, axes, steps = (None if b is None else [int(v) for v in np.asarray(b).reshape(-1)] for b in bounds)
    axes = axes if axes is not None else list(range(len(starts or [])))
    if starts is None or ends is None or len(starts) != 1 or [a % rank for a in axes] != [1] or (steps or [1]) != [1]:
        return None
    start, end = (min(max(v + width if v < 0 else v, 0), width) for v in (starts[0], ends[0]))
    if start >= end:
        return None
    return imp.add_layer(index, node, ChannelPieces(width, [(start, end)], single=True), {}, [node.input[0]])


def _linear(imp: _Importer, index, node, attrs):
    matmul = node.op_type == "MatMul"
    weight = imp.weight(node.input[1])
    if weight is None or weight.ndim != 2 or node.input[0] in imp.constants:
        return None
    if not matmul and (attrs.get("transA", 0) or attrs.get("alpha", 1.0) != 1.0 or attrs.get("beta", 1.0) != 1.0):
        return None
    bias = imp.weight(node.input[2]) if not matmul and len(node.input) > 2 and node.input[2] else None
    bias_add = _bias_add(imp, node, weight.shape[1]) if matmul else None
    if bias_add is not None:
        bias = imp.weight(bias_add[1])
    if not matmul and len(node.input) > 2 and node.input[2] and (bias is None or bias.size != (
            weight.shape[0] if attrs.get("transB", 0) else weight.shape[1]) or bias.ndim > 2):
        return None
    rows = weight if (not matmul and attrs.get("transB", 0)) else weight.T  # torch's (out, in)
    layer = nn.Linear(rows.shape[1], rows.shape[0], bias=bias is not None)
    with torch.no_grad():
        layer.weight.copy_(torch.from_numpy(np.ascontiguousarray(rows)))
        if bias is not None:
            layer.bias.copy_(torch.from_numpy(bias.reshape(-1)))
    bias_name = bias_add[1] if bias_add is not None else (node.input[2] if bias is not None else None)
    tensors = {"weight" if rows is weight else "weight.T": node.input[1], **({"bias": bias_name} if bias_name else {})}
    made = imp.add_layer(index, node, layer.eval(), tensors, [node.input[0]])
    if bias_add is not None:  # the Add's output is the layer's: later readers of it read the Linear
        imp.consumed.add(bias_add[0])
        imp.values[imp.proto.graph.node[bias_add[0]].output[0]] = made
    return made


def _bias_add(imp: _Importer, node, width: int) -> tuple[int, str] | None:
    """(index, constant) of the Add of a per-output constant (shape (width,)) that alone reads a MatMul's
    output: the exporters' Linear on channels-last tensors (ConvNeXt, ViT MLPs) is MatMul + Add."""
    readers = imp.onnx.readers.get(node.output[0], [])
    if len(readers) != 1 or imp.uses.get(node.output[0]) != 1 or node.output[0] in imp.outputs:
        return None
    add = imp.proto.graph.node[readers[0]]
    if add.op_type != "Add" or len(add.input) != 2:
        return None
    constant = next((name for name in add.input if name != node.output[0]), None)
    value = imp.weight(constant) if constant else None
    if value is None or value.shape != (width,) or node.output[0] not in add.input:
        return None
    return readers[0], constant


def _batchnorm(imp: _Importer, index, node, attrs):
    arrays = [imp.weight(name) for name in node.input[1:5]]
    rank = imp.ranks.get(node.input[0])
    if any(a is None or a.ndim != 1 for a in arrays) or attrs.get("training_mode", 0) or len(node.output) > 1 \
            or rank not in (2, 3, 4, 5):
        return None
    layer = (nn.BatchNorm1d, nn.BatchNorm1d, nn.BatchNorm2d, nn.BatchNorm3d)[rank - 2](
        arrays[0].shape[0], eps=attrs.get("epsilon", 1e-5))
    with torch.no_grad():
        for tensor, array in zip((layer.weight, layer.bias, layer.running_mean, layer.running_var), arrays):
            tensor.copy_(torch.from_numpy(array.copy()))
    tensors = dict(zip(("weight", "bias", "running_mean", "running_var"), node.input[1:5]))
    return imp.add_layer(index, node, layer.eval(), tensors, [node.input[0]])


def _per_channel_value(imp: _Importer, name: str, rank: int | None) -> np.ndarray | None:
    """A constant of shape (C, 1, ..) or (1, C, 1, ..) that broadcasts one value per channel of an
    (N, C, ...) tensor, as (C, 1, ..): what PerChannel slices on dim 0."""
    value = imp.weight(name)
    if value is None or not rank or rank < 2 or value.size < 2:
        return None
    shape = list(value.shape)
    if len(shape) == rank:
        shape = shape[1:] if shape[0] == 1 else None
    if shape is None or len(shape) != rank - 1 or any(s != 1 for s in shape[1:]):
        return None
    return value.reshape(shape)


def _channel_constant(imp: _Importer, index, node, attrs):
    ins = list(node.input)
    if len(ins) != 2:
        return None
    first = ins[0] in imp.constants
    x, c = (ins[1], ins[0]) if first else (ins[0], ins[1])
    if x in imp.constants:
        return None
    value = _per_channel_value(imp, c, imp.ranks.get(x))
    if value is None:
        return None
    return imp.add_layer(index, node, ChannelConstant(node.op_type, value, first), {"value": c}, [x])


def _prelu(imp: _Importer, index, node, attrs):
    value = _per_channel_value(imp, node.input[1], imp.ranks.get(node.input[0]))
    if value is None or value.ndim < 1:
        return None
    layer = nn.PReLU(value.shape[0])
    with torch.no_grad():
        layer.weight.copy_(torch.from_numpy(value.reshape(-1)))
    return imp.add_layer(index, node, layer.eval(), {"weight": node.input[1]}, [node.input[0]])


INSTANCE_NORMS = {3: nn.InstanceNorm1d, 4: nn.InstanceNorm2d, 5: nn.InstanceNorm3d}


def _instance_norm(imp: _Importer, index, node, attrs):
    """InstanceNormalization with its own scale and B: torch's InstanceNorm (affine), sliced per channel."""
    rank = imp.ranks.get(node.input[0])
    scale, bias = (imp.weight(n) if n else None for n in [*node.input[1:3], "", ""][:2])
    if scale is None or bias is None or scale.ndim != 1 or bias.shape != scale.shape or rank not in INSTANCE_NORMS:
        return None
    layer = INSTANCE_NORMS[rank](scale.shape[0], eps=attrs.get("epsilon", 1e-5), affine=True)
    with torch.no_grad():
        layer.weight.copy_(torch.from_numpy(scale.copy()))
        layer.bias.copy_(torch.from_numpy(bias.copy()))
    return imp.add_layer(index, node, layer.eval(), {"weight": node.input[1], "bias": node.input[2]}, [node.input[0]])


def _depth_to_space(imp: _Importer, index, node, attrs):
    """DepthToSpace in CRD order is torch's pixel_shuffle (DCR interleaves the channels otherwise: kept whole)."""
    if attrs.get("mode", b"DCR") != b"CRD" or imp.ranks.get(node.input[0]) != 4:
        return None
    return imp.graph.call_function(torch.pixel_shuffle, (imp.values[node.input[0]], attrs["blocksize"]))


def _only_reader(imp: _Importer, value: str, op_type: str):
    """(index, node) of the one node that reads ``value`` when it is an ``op_type`` and nothing else reads it."""
    readers = imp.onnx.readers.get(value, [])
    if len(readers) != 1 or imp.uses.get(value) != 1 or value in imp.outputs:
        return None
    found = imp.proto.graph.node[readers[0]]
    return (readers[0], found) if found.op_type == op_type else None


def _group_norm(imp: _Importer, index, node, attrs):
    """The exporters' GroupNorm: Reshape(x, (N, G, -1)) -> InstanceNormalization(scale 1, B 0) -> Reshape back to
    x's shape -> Mul by the per-channel weight -> Add the per-channel bias, taken in as one nn.GroupNorm (whole
    groups go; the written file gets G, the norm's G-long scale and B and a literal shape anew)."""
    x, shape = node.input[0], imp.shapes.get(node.input[0])
    target = imp.constants.get(node.input[1]) if len(node.input) > 1 else None
    if x in imp.constants or target is None or shape is None or len(shape) < 3 or not isinstance(shape[1], int):
        return None
    target = [int(v) for v in np.asarray(target).reshape(-1)]
    if len(target) != 3 or target[0] not in (0, shape[0]) or target[2] != -1 or target[1] < 1 \
            or shape[1] % target[1] or attrs.get("allowzero", 0) and target[0] == 0:
        return None
    groups = target[1]
    chain, value = [], node.output[0]
    for op_type in ("InstanceNormalization", "Reshape", "Mul", "Add"):
        found = _only_reader(imp, value, op_type)
        if found is None:
            return None
        chain.append(found)
        value = found[1].output[0]
    (norm_index, norm), (back_index, back), (mul_index, mul), (add_index, add) = chain
    ones, zeros = (imp.constants.get(n) for n in [*norm.input[1:3], "", ""][:2])
    if ones is None or zeros is None or ones.shape != (groups,) or not (ones == 1).all() or (zeros != 0).any():
        return None
    back_to = imp.constants.get(back.input[1])
    producer = imp.onnx.producer.get(back.input[1])
    if not ((producer is not None and producer.op_type == "Shape" and list(producer.input) == [x]
             and len(attributes(producer)) == 0)
            or (back_to is not None and [int(v) for v in back_to] == list(shape))):
        return None
    rank = len(shape)
    weight_name, bias_name = (next((n for n in op.input if n != prev), None)
                              for op, prev in ((mul, back.output[0]), (add, mul.output[0])))
    weight, bias = (_per_channel_value(imp, n, rank) if n else None for n in (weight_name, bias_name))
    if weight is None or bias is None or weight.shape[0] != shape[1] or bias.shape[0] != shape[1]:
        return None
    layer = nn.GroupNorm(groups, shape[1], eps=attributes(norm).get("epsilon", 1e-5))
    with torch.no_grad():
        layer.weight.copy_(torch.from_numpy(weight.reshape(-1).copy()))
        layer.bias.copy_(torch.from_numpy(bias.reshape(-1).copy()))
    imp.consumed.update((norm_index, back_index, mul_index, add_index))
    if producer is not None and producer.op_type == "Shape" and imp.uses.get(back.input[1]) == 1:
        imp.consumed.add(list(imp.proto.graph.node).index(producer))  # read by the reshape back alone
    made = imp.add_layer(index, node, layer.eval(), {"weight": weight_name, "bias": bias_name}, [x],
                         taken_in=(norm_index, back_index))
    imp.values[add.output[0]] = made
    return made


LAYERS = {"InstanceNormalization": _instance_norm, "DepthToSpace": _depth_to_space, "Reshape": _group_norm,
          "Conv": _conv, "ConvTranspose": lambda *a: _conv(*a, transposed=True), "Gemm": _linear,
          "MatMul": _linear, "BatchNormalization": _batchnorm, "PRelu": _prelu, "Split": _split, "Slice": _slice,
          **{op: _channel_constant for op in CHANNEL_CONSTANT}}


def with_outputs(imported: ImportedOnnx, values: list[str]) -> ImportedOnnx:
    """The imported graph with its outputs moved to the ONNX ``values`` (what the proofs compare): the ops after
    them, which only those values feed, are dropped. Changes ``imported``'s graph in place and returns it."""
    graph = imported.module.graph
    nodes = {node.name: node for node in graph.nodes}
    results = [nodes[imported.values[v]] for v in values]
    output = next(node for node in graph.nodes if node.op == "output")
    output.args = (results[0] if len(results) == 1 else tuple(results),)
    graph.eliminate_dead_code()
    imported.module.recompile()
    return imported


def import_onnx(proto, input_shape: tuple[int, ...], outputs: list[str] | None = None) -> ImportedOnnx:
    """The torch.fx graph of ``proto`` at ``input_shape``, with the ONNX origin of every layer's tensors;
    its outputs are the graph's, or the values named in ``outputs`` (the ops after them are left out)."""
    shapes = value_shapes(proto, input_shape)
    if any(node.domain not in STANDARD_DOMAINS for node in proto.graph.node):
        shapes = _shapes_past_runtime_ops(proto, shapes, input_shape)
    return _Importer(proto, shapes, outputs).run()


def _shapes_past_runtime_ops(proto, shapes: dict[str, tuple], input_shape: tuple[int, ...]) -> dict[str, tuple]:
    """ONNX shape inference stops at ONNX Runtime's own ops (FusedMatMul in an ORT-optimized file): the values
    after them get their shapes from one ONNX Runtime run of the file at ``input_shape``."""
    from onnx import helper

    from lit.onnx.runtime import run_values

    open_values = [name for node in proto.graph.node for name in node.output
                   if name and (name not in shapes or None in shapes[name])]
    dtype = helper.tensor_dtype_to_np_dtype(OnnxGraph(proto).input().type.tensor_type.elem_type)
    if not open_values or any(not isinstance(d, int) for d in input_shape) or dtype.kind != "f":
        return shapes
    arrays = run_values(proto, [np.zeros(input_shape, dtype)], open_values)[0]
    return {**shapes, **{name: tuple(a.shape) for name, a in zip(open_values, arrays)}}

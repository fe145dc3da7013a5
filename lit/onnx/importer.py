"""ONNX -> torch.fx: a graph the pruner already understands (docs/design.md, "ONNX").

Each ONNX node becomes one of:
- a torch layer holding the node's constant weights (``lit.onnx.import_layers``: Conv, Gemm, the norms, ...):
  the layers the plan slices, each remembering which initializer or Constant node its tensors came from;
- ``ChannelPieces``: Split, or a Slice, along the channels (the plan gives each piece its own width);
- attention's ops (Reshape to constant sizes, MatMul of two tensors, Softmax, Gather, ORT's FusedMatMul);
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

from lit.onnx.access import STANDARD_DOMAINS, OnnxGraph, attributes, outer_scope, value_shapes
from lit.onnx.import_layers import LAYERS
from lit.onnx.import_shapes import dims_op, fused_matmul
from lit.onnx.ops import BINARY, ChannelPieces, OnnxOp, OnnxPointwise, OnnxShape, OnnxSpatial

POINTWISE = {"Relu", "Sigmoid", "Tanh", "LeakyRelu", "Elu", "Selu", "Celu", "HardSigmoid", "HardSwish", "Clip",
             "Softplus", "Softsign", "Abs", "Neg", "Exp", "Log", "Sqrt", "Reciprocal", "Erf", "Floor", "Ceil",
             "Round", "Sign", "Identity", "Dropout", "Cast", "Mish", "Gelu", "ThresholdedRelu", "Shrink", "IsNaN",
             "IsInf", "Not",
             "Add", "Sub", "Mul", "Div", "Pow", "Max", "Min"}  # the last ones with scalar constants only
SPATIAL = {"MaxPool", "AveragePool", "LpPool", "Resize", "Upsample", "Pad", "GlobalMaxPool", "GlobalLpPool"}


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
    input_names: list[str]  # the file's inputs, in order: the graph module's positional inputs
    values: dict[str, str] = field(default_factory=dict)  # ONNX value name -> fx node name
    resized: dict[str, str] = field(default_factory=dict)  # Resize sizes constant -> the value it resizes
    reshapes: dict[int, str] = field(default_factory=dict)  # Reshape node -> its output (its sizes written anew)


class _Importer:
    def __init__(self, proto, shapes: dict[str, tuple], outputs: list[str] | None):
        self.proto, self.shapes, self.onnx = proto, shapes, OnnxGraph(proto)
        self.ranks = {name: len(shape) for name, shape in shapes.items()}
        self.resized: dict[str, str] = {}  # Resize output-sizes constant -> the value it resizes
        self.reshapes: dict[int, str] = {}  # Reshape node -> its output value, whose pruned shape the file gets
        self.outputs = outputs or self.onnx.outputs
        self.constants, self.uses, self.opset = self.onnx.constants, self.onnx.uses, self.onnx.opset
        self.graph, self.root, self.values = fx.Graph(), nn.Module(), {}
        self.sources: dict[str, Source] = {}
        self.consumed: set[int] = set()  # nodes a layer took in (a MatMul's bias Add): their outputs are its
        self.first_output_only: set[int] = set()  # nodes whose other outputs nothing reads (an LSTM's Y_h, Y_c)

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
        inputs = [value.name for value in self.onnx.inputs()]
        for k, name in enumerate(inputs):
            self.values[name] = self.graph.placeholder(re.sub(r"\W", "_", name) or f"input_{k}")
        for index, node in enumerate(self.proto.graph.node):
            if node.op_type == "Constant" and node.output[0] in self.constants or index in self.consumed:
                continue
            # an op outside the ONNX standard (ONNX Runtime's com.microsoft ops): computed by ONNX Runtime, its
            # channels kept; one ORT has no kernel for fails the import check, and the file is refused
            result = (self.convert(index, node) if node.domain in STANDARD_DOMAINS
                      else fused_matmul(self, node) or self.opaque(index, node))
            module = self._module_of(result)
            pieces = (isinstance(module, ChannelPieces) and not module.single) or (
                result.op == "call_function" and result.target is torch.split)
            if (sum(1 for n in node.output if n) == 1 or index in self.first_output_only) and node.output[0] \
                    and not pieces:
                self.values[node.output[0]] = result
                continue
            pick = operator.getitem if pieces else _item
            for k, name in enumerate(node.output):
                if name:
                    self.values[name] = self.graph.call_function(pick, (result, k))
        results = [self.values[name] for name in self.outputs]
        self.graph.output(results[0] if len(results) == 1 else tuple(results))
        names = {value: node.name for value, node in self.values.items()}
        return ImportedOnnx(fx.GraphModule(self.root, self.graph), self.sources, inputs, names, self.resized,
                            self.reshapes)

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
        if op in BINARY and len(variable) == 1 == len(ins) - 1 and \
                self.constants[next(n for n in ins if n not in variable)].size > 1:
            # a constant that is not one per channel (the layer table takes those): a causal mask added to the
            # scores; LIT's rule keeps the channels it would have to slice
            return self.graph.call_function(BINARY[op], tuple(self.values[n] if n in variable else self.constant(n)
                                                              for n in ins))
        if op == "Concat" and variable and all(n in variable or self.constants[n].dtype.kind == "f" for n in ins):
            axis = attributes(node)["axis"]  # a constant part (ViT's class token): a tensor of the graph's own
            return self.graph.call_function(torch.cat, ([self.values[n] if n in variable else self.constant(n)
                                                         for n in ins], axis))
        if op == "Where" and variable and len(ins) == 3:  # masked attention scores; a constant branch is a buffer
            return self.graph.call_function(torch.where, tuple(self.values[n] if n in variable else self.constant(n)
                                                               for n in ins))
        if op == "MatMul" and len(variable) == 2 == len(ins):  # attention's q @ k and attn @ v
            return self.graph.call_function(torch.matmul, (self.values[ins[0]], self.values[ins[1]]))
        shaped = self.shape_op(index, node, variable) or dims_op(self, index, node, variable)
        if shaped is not None:
            return shaped
        if op == "Shape" and len(variable) == 1 and self.reads_no_channel_count(node):
            return self.opaque(index, node, OnnxShape)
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

    def reads_no_channel_count(self, node) -> bool:
        """Whether a Shape node's dims reach nothing but readers of dims other than 1 (``Gather`` of constant
        indices, ``Slice`` of constant bounds): then no value computed from it changes when channels go."""
        rank = self.ranks.get(node.input[0])
        if not rank:
            return False
        attrs = attributes(node)
        start, end = (v % rank if v < 0 else min(v, rank) for v in (attrs.get("start", 0), attrs.get("end", rank)))
        taken = list(range(start, end))
        if 1 not in taken:
            return True
        for k in self.onnx.readers.get(node.output[0], []):
            reader = self.proto.graph.node[k]
            ins = list(reader.input)
            if node.output[0] in self.outputs or ins[0] != node.output[0] or ins.count(node.output[0]) != 1:
                return False
            if reader.op_type == "Gather" and len(ins) == 2 and ins[1] in self.constants:
                picked = [taken[int(i)] for i in np.asarray(self.constants[ins[1]]).reshape(-1)]
            elif reader.op_type == "Slice" and all(n in self.constants for n in ins[1:] if n) and len(ins) in (3, 4):
                first, last = (int(np.asarray(self.constants[n]).reshape(-1)[0]) for n in ins[1:3])
                picked = taken[first:last]
            else:
                return False
            if 1 in picked:
                return False
        return True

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

    def shape_op(self, index: int, node, variable: list[str]):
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
            self.reshapes[index] = node.output[0]  # its sample size written anew, as any Reshape's sizes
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


def _identifier(text: str) -> str:
    part = re.sub(r"\W", "_", text).strip("_")
    return part if not part or part[0].isalpha() or part.isdigit() else f"n{part}"


def _item(values, k: int):
    return values[k]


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


def import_onnx(proto, input_shapes: list[tuple[int, ...]], outputs: list[str] | None = None) -> ImportedOnnx:
    """The torch.fx graph of ``proto`` at ``input_shapes`` (one per graph input), with the ONNX origin of every
    layer's tensors; its outputs are the graph's, or the values named in ``outputs`` (the ops after them are left
    out)."""
    return _Importer(proto, _shapes_past_inference(proto, value_shapes(proto, input_shapes), input_shapes),
                     outputs).run()


def _shapes_past_inference(proto, shapes: dict[str, tuple], input_shapes: list[tuple[int, ...]]) -> dict[str, tuple]:
    """ONNX shape inference stops at ONNX Runtime's own ops (FusedMatMul in an ORT-optimized file) and at sizes it
    cannot compute (a Slice to a length read from the input's shape: BERT's position ids at a dynamic length): the
    values it leaves open get their shapes from one ONNX Runtime run of the file at ``input_shapes``."""
    from lit.onnx.file_inputs import zeros_feed
    from lit.onnx.runtime import run_values

    open_values = [name for node in proto.graph.node for name in node.output
                   if name and (name not in shapes or None in shapes[name])]
    if not open_values or any(not isinstance(d, int) for shape in input_shapes for d in shape):
        return shapes
    try:
        arrays = run_values(proto, [zeros_feed(proto, input_shapes)], open_values)[0]
    except Exception:  # onnxruntime's untyped errors: the shapes stay open, and what needs them is kept
        return shapes
    return {**shapes, **{name: tuple(a.shape) for name, a in zip(open_values, arrays)}}

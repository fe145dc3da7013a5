"""The ONNX layer table (docs/design.md, "ONNX"): each maker takes one ONNX node whose weights are constants
of the file and gives the torch layer the plan slices (Conv, ConvTranspose, Gemm and MatMul by a constant,
BatchNormalization, InstanceNormalization, PRelu, the exporters' GroupNorm, Mul/Add/Sub/Div by a per-channel
constant), ``ChannelPieces`` (Split, or a Slice, along the channels) or a torch op with a LIT rule (DepthToSpace);
None where the node is not that, and the importer goes on to its other forms. ``imp`` is the importer walking
the file (``lit.onnx.importer._Importer``: its constants, shapes and ``add_layer``).
"""
from __future__ import annotations

import operator

import numpy as np
import torch
from torch import nn

from lit.families import CONVS, TRANSPOSED_CONVS
from lit.onnx.access import attributes
from lit.onnx.ops import ChannelConstant, ChannelPieces

CHANNEL_CONSTANT = {"Add", "Sub", "Mul", "Div"}


def _conv(imp, index, node, attrs, transposed: bool = False):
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


def _channel_width(imp, value: str) -> int | None:
    shape = imp.shapes.get(value)
    return shape[1] if shape and len(shape) >= 2 and isinstance(shape[1], int) else None


def _pieces_axis(imp, value: str, axis: int) -> tuple[int, int] | None:
    """(axis, width) where a Split or Slice of ``value`` along ``axis`` may cut the channels: dim 1 (N, C, ...), or
    the last dim of a tensor of rank 3 or more (a transformer's (N, tokens, C)); None for the batch or a dim of
    unknown size."""
    shape = imp.shapes.get(value)
    if not shape or len(shape) < 2:
        return None
    axis %= len(shape)
    if not (axis == 1 or (axis == len(shape) - 1 and len(shape) >= 3)) or not isinstance(shape[axis], int):
        return None
    return axis, shape[axis]


def split_sizes(imp, node, attrs, width: int) -> list[int] | None:
    """A Split's part sizes over a dim of ``width``: its ``split`` attribute, its constant second input, or equal
    parts (the last one smaller) as ONNX defines them; None where the sizes are computed."""
    sizes = attrs.get("split")
    if sizes is None and len(node.input) > 1 and node.input[1]:
        sizes = imp.constants.get(node.input[1])
        if sizes is None:
            return None
    if sizes is None:
        count = attrs.get("num_outputs", len(node.output))
        size = -(-width // count)
        sizes = [min(size, width - k * size) for k in range(count)]
    return [int(s) for s in np.asarray(sizes).reshape(-1)]


def slice_bounds(imp, node, attrs) -> list[list[int] | None] | None:
    """A Slice's (starts, ends, axes, steps) as written, each a list of ints or None where not given; None where
    a bound is computed."""
    if imp.opset < 10:
        bounds = [attrs.get("starts"), attrs.get("ends"), attrs.get("axes"), None]
    else:
        names = [*node.input[1:], "", "", ""][:4]
        if any(n and n not in imp.constants for n in names):
            return None
        bounds = [imp.constants[n] if n else None for n in names]
    return [None if b is None else [int(v) for v in np.asarray(b).reshape(-1)] for b in bounds]


def _split(imp, index, node, attrs):
    """Split along the channels into pieces of known sizes (attribute, input, or equal parts)."""
    found = _pieces_axis(imp, node.input[0], attrs.get("axis", 0))
    if found is None or node.input[0] in imp.constants:
        return None
    axis, width = found
    sizes = split_sizes(imp, node, attrs, width)
    if sizes is None or len(sizes) != len(node.output) or sum(sizes) != width or min(sizes) < 0:
        return None
    starts = np.cumsum([0, *sizes[:-1]]).tolist()
    module = ChannelPieces(width, [(a, a + n) for a, n in zip(starts, sizes)], single=False, axis=axis)
    return imp.add_layer(index, node, module, {}, [node.input[0]])


def _slice(imp, index, node, attrs):
    """Slice of one contiguous range of the channels, step 1, constant bounds."""
    if node.input[0] in imp.constants:
        return None
    bounds = slice_bounds(imp, node, attrs)
    if bounds is None:
        return None
    starts, ends, axes, steps = bounds
    axes = axes if axes is not None else list(range(len(starts or [])))
    found = _pieces_axis(imp, node.input[0], axes[0]) if len(axes) == 1 else None
    if found is None or starts is None or ends is None or len(starts) != 1 or (steps or [1]) != [1]:
        return None
    axis, width = found
    start, end = (min(max(v + width if v < 0 else v, 0), width) for v in (starts[0], ends[0]))
    if start >= end:
        return None
    return imp.add_layer(index, node, ChannelPieces(width, [(start, end)], single=True, axis=axis), {},
                         [node.input[0]])


def _linear(imp, index, node, attrs):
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


def _only_reader(imp, value: str, op_type: str):
    """(index, node) of the one node that reads ``value`` when it is an ``op_type`` and nothing else reads it."""
    readers = imp.onnx.readers.get(value, [])
    if len(readers) != 1 or imp.uses.get(value) != 1 or value in imp.outputs:
        return None
    found = imp.proto.graph.node[readers[0]]
    return (readers[0], found) if found.op_type == op_type else None


def _bias_add(imp, node, width: int) -> tuple[int, str] | None:
    """(index, constant) of the Add of a per-output constant (shape (width,)) that alone reads a MatMul's
    output: the exporters' Linear on channels-last tensors (ConvNeXt, ViT MLPs) is MatMul + Add."""
    found = _only_reader(imp, node.output[0], "Add")
    if found is None or len(found[1].input) != 2:
        return None
    index, add = found
    constant = next((name for name in add.input if name != node.output[0]), None)
    value = imp.weight(constant) if constant else None
    if value is None or value.shape != (width,) or node.output[0] not in add.input:
        return None
    return index, constant


def _batchnorm(imp, index, node, attrs):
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


def _per_channel_value(imp, name: str, rank: int | None) -> np.ndarray | None:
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


def _channel_constant(imp, index, node, attrs):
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


def _prelu(imp, index, node, attrs):
    value = _per_channel_value(imp, node.input[1], imp.ranks.get(node.input[0]))
    if value is None or value.ndim < 1:
        return None
    layer = nn.PReLU(value.shape[0])
    with torch.no_grad():
        layer.weight.copy_(torch.from_numpy(value.reshape(-1)))
    return imp.add_layer(index, node, layer.eval(), {"weight": node.input[1]}, [node.input[0]])


INSTANCE_NORMS = {3: nn.InstanceNorm1d, 4: nn.InstanceNorm2d, 5: nn.InstanceNorm3d}


def _instance_norm(imp, index, node, attrs):
    """InstanceNormalization with its own scale and B: torch's InstanceNorm (affine), sliced per channel."""
    rank = imp.ranks.get(node.input[0])
    scale, bias = (imp.weight(n) if n else None for n in [*node.input[1:3], "", ""][:2])
    if scale is None or bias is None or scale.ndim != 1 or bias.shape != scale.shape or rank not in INSTANCE_NORMS \
            or _channel_width(imp, node.input[0]) != scale.shape[0]:
        return None
    layer = INSTANCE_NORMS[rank](scale.shape[0], eps=attrs.get("epsilon", 1e-5), affine=True)
    with torch.no_grad():
        layer.weight.copy_(torch.from_numpy(scale.copy()))
        layer.bias.copy_(torch.from_numpy(bias.copy()))
    return imp.add_layer(index, node, layer.eval(), {"weight": node.input[1], "bias": node.input[2]}, [node.input[0]])


def _depth_to_space(imp, index, node, attrs):
    """DepthToSpace in CRD order is torch's pixel_shuffle (DCR interleaves the channels otherwise: kept whole)."""
    if attrs.get("mode", b"DCR") != b"CRD" or imp.ranks.get(node.input[0]) != 4:
        return None
    return imp.graph.call_function(torch.pixel_shuffle, (imp.values[node.input[0]], attrs["blocksize"]))


def _group_norm(imp, index, node, attrs):
    """The exporters' GroupNorm: Reshape(x, (N, G, -1)) -> InstanceNormalization(scale 1, B 0) -> Reshape back to
    x's shape -> Mul by the per-channel weight -> Add the per-channel bias (or neither, a simplifier having folded
    them into the next Conv), taken in as one nn.GroupNorm (whole groups go; the written file gets G, the norm's
    G-long scale and B and a literal shape anew)."""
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
        if found is None and op_type in ("InstanceNormalization", "Reshape"):
            return None
        if found is None:  # no affine after it (onnxslim folds GroupNorm's Mul and Add into the next Conv)
            break
        chain.append(found)
        value = found[1].output[0]
    if len(chain) == 3:  # a Mul without its Add: not the pattern
        return None
    (norm_index, norm), (back_index, back) = chain[:2]
    ones, zeros = (imp.constants.get(n) for n in [*norm.input[1:3], "", ""][:2])
    if ones is None or zeros is None or ones.shape != (groups,) or not (ones == 1).all() or (zeros != 0).any():
        return None
    back_to = imp.constants.get(back.input[1])
    producer = imp.onnx.producer.get(back.input[1])
    if not ((producer is not None and producer.op_type == "Shape" and list(producer.input) == [x]
             and len(attributes(producer)) == 0)
            or (back_to is not None and [int(v) for v in back_to] == list(shape))):
        return None
    eps, tensors = attributes(norm).get("epsilon", 1e-5), {}
    layer = nn.GroupNorm(groups, shape[1], eps=eps, affine=len(chain) == 4)
    if len(chain) == 4:
        (_, mul), (_, add) = chain[2:]
        weight_name, bias_name = (next((n for n in op.input if n != prev), None)
                                  for op, prev in ((mul, back.output[0]), (add, mul.output[0])))
        weight, bias = (_per_channel_value(imp, n, len(shape)) if n else None for n in (weight_name, bias_name))
        if weight is None or bias is None or weight.shape[0] != shape[1] or bias.shape[0] != shape[1]:
            return None
        with torch.no_grad():
            layer.weight.copy_(torch.from_numpy(weight.reshape(-1).copy()))
            layer.bias.copy_(torch.from_numpy(bias.reshape(-1).copy()))
        tensors = {"weight": weight_name, "bias": bias_name}
    imp.consumed.update(k for k, _ in chain)
    if producer is not None and producer.op_type == "Shape" and imp.uses.get(back.input[1]) == 1:
        imp.consumed.add(list(imp.proto.graph.node).index(producer))  # read by the reshape back alone
    made = imp.add_layer(index, node, layer.eval(), tensors, [x], taken_in=(norm_index, back_index))
    imp.values[chain[-1][1].output[0]] = made
    return made


# torch's gate blocks, each read from ONNX's: LSTM torch (i, f, g, o) from ONNX (i, o, f, c); GRU torch (r, z, n)
# from ONNX (z, r, h)
TORCH_GATES = {"LSTM": [0, 2, 3, 1], "GRU": [1, 0, 2]}


def gate_order(array: np.ndarray, hidden: int, order: list[int]) -> np.ndarray:
    """``array``'s gate blocks (``hidden`` rows each, along dim 0) in ``order``."""
    return np.concatenate([array[k * hidden:(k + 1) * hidden] for k in order])


def _zero_state(imp, name: str) -> bool:
    """Whether an initial state input is absent or zero: a constant of zeros, or one expanded to the batch (the
    TorchScript exporter's ``Expand`` of torch's default zero state)."""
    if not name:
        return True
    producer = imp.onnx.producer.get(name)
    if name not in imp.constants and producer is not None and producer.op_type == "Expand":
        name = producer.input[0]
    value = imp.constants.get(name)
    return value is not None and value.dtype.kind == "f" and not value.any()


def _recurrent(imp, index, node, attrs):
    """LSTM / GRU as torch computes them (one layer, forward or bidirectional, default activations, no peepholes,
    sequence lengths or clip, a zero initial state; a GRU resetting after its linear map, as torch's does) whose
    Y alone is read: nn.LSTM / nn.GRU (gates reordered) and Y's (seq, directions, batch, hidden) layout made from
    torch's output, so the recurrent rule removes hidden units and the written file gets W, R, B and hidden_size
    anew (``lit.onnx.write_back``)."""
    op, ins = node.op_type, [*node.input, "", "", "", "", ""][:7]
    rank = imp.ranks.get(ins[0])
    W, R = imp.weight(ins[1]), imp.weight(ins[2])
    B = imp.weight(ins[3]) if ins[3] else None
    directions = {b"forward": 1, b"bidirectional": 2}.get(attrs.get("direction", b"forward"))
    states = [ins[5], ins[6]] if op == "LSTM" else [ins[5]]
    unread = all(not name or (not imp.onnx.readers.get(name) and name not in imp.outputs) for name in node.output[1:])
    if (rank != 3 or W is None or R is None or (ins[3] and B is None) or ins[4] or directions is None
            or W.ndim != 3 or W.shape[0] != directions or attrs.get("layout", 0) or "clip" in attrs
            or any(k.startswith("activation") for k in attrs) or attrs.get("input_forget", 0)
            or (op == "LSTM" and len(node.input) > 7) or (op == "GRU" and attrs.get("linear_before_reset", 0) != 1)
            or not all(_zero_state(imp, n) for n in states) or not unread or not node.output[0]):
        return None
    hidden, gates = R.shape[2], len(TORCH_GATES[op])
    if (W.shape[1] != gates * hidden or R.shape != (directions, gates * hidden, hidden)
            or attrs.get("hidden_size", hidden) != hidden or (B is not None and B.shape != (directions, 2 * gates * hidden))):
        return None  # shapes that do not fit each other: computed by ONNX Runtime as the file says, kept
    layer = (nn.LSTM if op == "LSTM" else nn.GRU)(W.shape[2], hidden, bias=B is not None,
                                                   bidirectional=directions == 2)
    order = TORCH_GATES[op]
    with torch.no_grad():
        for d, suffix in enumerate(["", "_reverse"][:directions]):
            getattr(layer, f"weight_ih_l0{suffix}").copy_(torch.from_numpy(gate_order(W[d], hidden, order)))
            getattr(layer, f"weight_hh_l0{suffix}").copy_(torch.from_numpy(gate_order(R[d], hidden, order)))
            if B is not None:
                getattr(layer, f"bias_ih_l0{suffix}").copy_(torch.from_numpy(gate_order(B[d, :gates * hidden], hidden, order)))
                getattr(layer, f"bias_hh_l0{suffix}").copy_(torch.from_numpy(gate_order(B[d, gates * hidden:], hidden, order)))
    made = imp.add_layer(index, node, layer.eval(), {}, [ins[0]])
    imp.first_output_only.add(index)
    graph = imp.graph
    sequence = graph.call_function(operator.getitem, (made, 0))  # (seq, batch, directions * hidden)
    shape = graph.call_function(getattr, (sequence, "shape"))
    sizes = (graph.call_function(operator.getitem, (shape, 0)), graph.call_function(operator.getitem, (shape, 1)),
             directions, -1)
    split = graph.call_function(torch.reshape, (sequence, sizes))
    return graph.call_function(torch.permute, (split, (0, 2, 1, 3)))  # ONNX's Y: (seq, directions, batch, hidden)


LAYERS = {"LSTM": _recurrent, "GRU": _recurrent, "InstanceNormalization": _instance_norm, "DepthToSpace": _depth_to_space, "Reshape": _group_norm,
          "Conv": _conv, "ConvTranspose": lambda *a: _conv(*a, transposed=True), "Gemm": _linear,
          "MatMul": _linear, "BatchNormalization": _batchnorm, "PRelu": _prelu, "Split": _split, "Slice": _slice,
          **{op: _channel_constant for op in CHANNEL_CONSTANT}}

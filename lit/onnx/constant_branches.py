"""Depth: a branch whose output is provably one constant per channel is removed whole (issue 40).

Pattern: a Conv, ConvTranspose, MatMul or Gemm whose constant weight is all zero (what a prune's silent stub
leaves once BatchNorm is folded: ``PrunePlan.silent``), or one that reads an all-zero value: its output is its
bias, or zeros, at every position. From there the constant is followed through ops that compute each channel
alone from it and constants (activations, BatchNormalization, arithmetic with constants), each run in ONNX
Runtime on the per-channel values, so nothing about their arithmetic is reimplemented.
Check: the constant reaches an elementwise Add, Sub, Mul, Div, Max or Min whose other operand has that op's
output shape (the skip of a residual block), so broadcasting the per-channel constant gives the same output.
Rewrite: that operand becomes the constant, of shape (1, C, 1, ...) (or (1, ..., C) channels last); an Add of
zeros or a Mul by ones passes the other operand on. The branch's nodes, which nothing reads now, go.
For finite inputs (a zero weight times an infinity is NaN in the original).
"""
from __future__ import annotations

import numpy as np

from lit.onnx.access import STANDARD_DOMAINS, OnnxGraph, attributes, value_shapes
from lit.onnx.file_inputs import file_inputs
from lit.onnx.rewrites import bypass, copy_model, remove_unused

# ops that compute each channel alone from their one variable input and constants (lit.onnx.importer's POINTWISE)
_PER_CHANNEL = {"Relu", "Sigmoid", "Tanh", "LeakyRelu", "Elu", "Selu", "Celu", "HardSigmoid", "HardSwish", "Clip",
                "Softplus", "Softsign", "Abs", "Neg", "Exp", "Identity", "Dropout", "Mish", "Gelu", "Erf", "PRelu",
                "BatchNormalization", "Add", "Sub", "Mul", "Div", "Max", "Min", "Pow", "Sqrt", "Reciprocal"}
_SINKS = {"Add", "Sub", "Mul", "Div", "Max", "Min"}


def drop_constant_branches(proto) -> tuple[object, int]:
    """``proto`` with every constant branch folded into the op that reads it (see the module docstring), and how
    many ops now read a constant there; ``proto`` itself is not changed (returned as it is when nothing applies)."""
    graph = OnnxGraph(proto)
    shapes = _shapes_at_batch_two(proto)
    known: dict[str, np.ndarray] = {}  # value -> its per-channel constant, broadcastable to the value's shape
    sinks: list[tuple[int, int, np.ndarray]] = []  # (node, input position, the constant it reads there)
    for k, node in enumerate(proto.graph.node):
        if node.domain not in STANDARD_DOMAINS or len([o for o in node.output if o]) != 1:
            continue
        made = _source(node, graph.constants, known, shapes)
        if made is None:
            made = _through(node, graph.constants, known, shapes, graph.opset)
        if made is not None:
            known[node.output[0]] = made
            continue
        sink = _sink(node, known, shapes)
        if sink is not None:
            sinks.append((k, *sink))
    if not sinks:
        return proto, 0
    return _rewritten(proto, sinks), len(sinks)


def _shapes_at_batch_two(proto) -> dict[str, tuple]:
    """Every value's shape with a dynamic batch taken as 2, so a broadcast over the batch shows (other dynamic
    dims stay unknown, and an op that reads one is not rewritten)."""
    batch = [tuple(2 if k == 0 and not isinstance(d, int) else (d if isinstance(d, int) else None)
                   for k, d in enumerate(given.dims)) for given in file_inputs(proto)]
    if any(None in shape for shape in batch):
        return value_shapes(proto)
    return value_shapes(proto, batch)


def _channel_shape(rank: int, width: int, last: bool) -> tuple[int, ...]:
    shape = [1] * rank
    shape[-1 if last else 1] = width
    return tuple(shape)


def _source(node, constants: dict, known: dict, shapes: dict) -> np.ndarray | None:
    """The constant a layer with all-zero weights (or an all-zero input) writes: its bias, or zeros."""
    op, ins = node.op_type, list(node.input)
    rank = len(shapes.get(node.output[0]) or ())
    if op not in ("Conv", "ConvTranspose", "MatMul", "Gemm") or len(ins) < 2 or rank < 2:
        return None
    weight = constants.get(ins[1])
    zero_input = ins[0] in known and not known[ins[0]].any()
    if weight is None or weight.ndim < 2 or not (zero_input or not weight.any()):
        return None
    bias = constants.get(ins[2]) if len(ins) > 2 and ins[2] else None
    if len(ins) > 2 and ins[2] and bias is None:
        return None  # a computed bias
    dtype = weight.dtype
    if op == "Conv":
        width, last = weight.shape[0], False
    elif op == "ConvTranspose":
        width, last = weight.shape[1] * attributes(node).get("group", 1), False
    elif op == "MatMul":
        width, last = weight.shape[-1], True
    else:
        attrs = attributes(node)
        width, last = weight.shape[0 if attrs.get("transB", 0) else 1], True
        bias = None if bias is None else attrs.get("beta", 1.0) * bias
    if bias is not None and (bias.size != width or (bias.ndim and bias.shape[-1] != width)):
        return None  # not one number per output channel (a Gemm's C of the output's full shape)
    constant = np.zeros(width, dtype) if bias is None else np.asarray(bias, dtype).reshape(-1)
    return constant.reshape(_channel_shape(rank, width, last))


def _through(node, constants: dict, known: dict, shapes: dict, opset: int) -> np.ndarray | None:
    """The constant an op that computes each channel alone makes of a known one (run in ONNX Runtime)."""
    import torch

    from lit.onnx.ops import OnnxOp

    variable = [n for n in node.input if n and n not in constants]
    if node.op_type not in _PER_CHANNEL or len(variable) != 1 or variable[0] not in known:
        return None
    value = known[variable[0]]
    rest = [constants[n] for n in node.input if n and n in constants]
    full = shapes.get(node.output[0])
    aligned = node.op_type == "BatchNormalization"  # its vectors are per channel by definition
    if full is None or any(r.ndim > len(full) or (r.size > 1 and not aligned and _spans_more(r, value, len(full)))
                           for r in rest):
        return None  # a constant operand that varies along more than the channels: not per channel
    try:
        with torch.no_grad():
            result = OnnxOp(node, {n: constants[n] for n in node.input if n in constants}, opset)(
                torch.from_numpy(np.ascontiguousarray(value)))
    except Exception:  # onnxruntime's untyped errors: an op it cannot run on these values is not followed
        return None
    result = np.asarray(result)
    return result if result.ndim == len(full) and result.size == value.size else None


def _spans_more(constant: np.ndarray, value: np.ndarray, rank: int) -> bool:
    """Whether a constant operand is more than one number per channel of ``value`` (right-aligned broadcast)."""
    padded = (1,) * (rank - constant.ndim) + tuple(constant.shape)
    return any(c > 1 and v == 1 for c, v in zip(padded, value.shape))


def _sink(node, known: dict, shapes: dict) -> tuple[int, np.ndarray] | None:
    """(the position of the known constant, it) where an elementwise op reads it beside an operand of the output's
    full shape: the branch can end there."""
    ins = list(node.input)
    if node.op_type not in _SINKS or len(ins) != 2 or sum(n in known for n in ins) != 1:
        return None
    position = 0 if ins[0] in known else 1
    other, out = shapes.get(ins[1 - position]), shapes.get(node.output[0])
    if other is None or out is None or None in out or other != out:
        return None
    if len(known[ins[position]].shape) > len(out):
        return None
    return position, known[ins[position]]


def _rewritten(proto, sinks: list[tuple[int, int, np.ndarray]]):
    from onnx import numpy_helper

    out = copy_model(proto)
    graph_outputs = {o.name for o in out.graph.output}
    renames: dict[str, str] = {}
    dropped = []
    for k, position, constant in sinks:
        node = out.graph.node[k]
        identity = {"Add": not constant.any(), "Sub": position == 1 and not constant.any(),
                    "Mul": bool((constant == 1).all()), "Div": position == 1 and bool((constant == 1).all())}
        passes = identity.get(node.op_type, False)
        if passes and node.output[0] not in graph_outputs:
            renames[node.output[0]] = node.input[1 - position]
            dropped.append(node)
            continue
        name = f"{node.name or node.output[0]}.constant_branch"
        out.graph.initializer.append(numpy_helper.from_array(np.ascontiguousarray(constant), name))
        node.input[position] = name
    bypass(out, dropped, renames)
    return remove_unused(out)

"""Exact fusion (issue 40): a per-channel scale after a layer is folded into the layer's weights.

Pattern: ``Mul(y, c)`` with ``c`` a constant holding one number per channel of ``y``, where ``y`` is made by a
Conv or ConvTranspose (channels on dim 1), or by a MatMul/Gemm by a constant (channels last), optionally through
the Add of its constant bias and a Transpose (ConvNeXt's layer scale after its channels-last Linear and the
permute back).
Check: every op on the way has that one reader, the layer's weight and bias are constants, ``c`` varies along the
one axis that holds the layer's output channels, and so does the bias.
Rewrite: the layer reads copies of its weight (its output-channel rows or columns) and bias multiplied by ``c`` (a
tensor other nodes share stays as it is for them); the Mul goes, its readers read the layer's chain instead. Same outputs up to float rounding (``lit check`` proves the export).
"""
from __future__ import annotations

import numpy as np

from lit.onnx.access import STANDARD_DOMAINS, OnnxGraph, attributes
from lit.onnx.rewrites import bypass, copy_model, remove_unused


def fold_channel_scales(proto) -> tuple[object, int]:
    """``proto`` with every per-channel scale after a layer folded into it (see the module docstring), and how many;
    ``proto`` itself is not changed (returned as it is when nothing applies)."""
    graph = OnnxGraph(proto)
    folds = []
    for k, node in enumerate(proto.graph.node):
        if node.op_type == "Mul" and node.domain in STANDARD_DOMAINS and len(node.input) == 2:
            found = _fold(graph, node)
            if found is not None:
                folds.append((k, *found))
    if not folds:
        return proto, 0
    out = copy_model(proto)
    renames: dict[str, str] = {}
    constants = graph.constants
    for k, tensors, scale, chain_end in folds:
        for reader, position, axis in tensors:  # fresh copies: a shared initializer stays as it is for the others
            node = out.graph.node[reader]
            node.input[position] = _scaled_copy(out, node.input[position], constants[node.input[position]], scale,
                                                axis)
        renames[out.graph.node[k].output[0]] = chain_end
    bypass(out, [out.graph.node[k] for k, *_ in folds], renames)
    return remove_unused(out), len(folds)


def _fold(graph: OnnxGraph, mul) -> tuple[list[tuple[int, int, int | None]], np.ndarray, str] | None:
    """(the layer's tensors, each as (node index, input position, axis of its output channels), the per-channel
    scale, the value the Mul's readers read instead), or None where the pattern or its check fails."""
    constants, producer, uses = graph.constants, graph.producer, graph.uses
    if sum(n in constants for n in mul.input) != 1 or mul.output[0] in graph.outputs:
        return None
    value = next(n for n in mul.input if n not in constants)
    scale = constants[next(n for n in mul.input if n in constants)]
    if not np.issubdtype(scale.dtype, np.floating) or scale.ndim == 0 or scale.size < 2:
        return None
    chain = value
    perm = None
    node = producer.get(chain)
    if node is not None and node.op_type == "Transpose" and uses.get(chain) == 1:
        perm = attributes(node).get("perm")
        chain = node.input[0]
        node = producer.get(chain)
    bias = None
    if node is not None and node.op_type == "Add" and uses.get(chain) == 1 and \
            sum(n in constants for n in node.input) == 1:
        position = next(p for p, n in enumerate(node.input) if n in constants)
        bias = (graph.node_index[node.output[0]], position, node.input[position])
        chain = node.input[1 - position]
        node = producer.get(chain)
    if node is None or uses.get(chain) != 1 or node.domain not in STANDARD_DOMAINS:
        return None
    layer = _layer_tensors(graph, node)
    if layer is None:
        return None
    tensors, width, last = layer
    out_rank = constants[node.input[1]].ndim if not last else None
    if not _scales_channels(scale, width, out_rank, last, perm):
        return None
    if bias is not None:  # added before any Transpose: it must hold the layer's channels where they are
        if not _scales_channels(constants[bias[2]], width, out_rank, last, None):
            return None
        tensors = [*tensors, (bias[0], bias[1], None)]
    return tensors, scale.reshape(-1), value


def _layer_tensors(graph: OnnxGraph, node) -> tuple[list[tuple[int, int, int | None]], int, bool] | None:
    """The constant weight (and bias) of a layer node, each as (node index, input position, output-channel axis),
    its output width, and whether its output holds the channels last."""
    constants, at = graph.constants, graph.node_index[node.output[0]]
    ins = list(node.input)
    if len(ins) < 2 or ins[1] not in constants or ins[0] in constants:
        return None
    weight = constants[ins[1]]
    attrs = attributes(node)
    if node.op_type == "Conv":
        axis, width, last = 0, weight.shape[0], False
    elif node.op_type == "ConvTranspose" and attrs.get("group", 1) == 1:
        axis, width, last = 1, weight.shape[1], False
    elif node.op_type == "MatMul" and weight.ndim == 2:
        axis, width, last = 1, weight.shape[1], True
    elif node.op_type == "Gemm" and weight.ndim == 2 and not attrs.get("transA", 0):
        axis = 0 if attrs.get("transB", 0) else 1
        width, last = weight.shape[axis], True
    else:
        return None
    tensors = [(at, 1, axis)]
    if len(ins) > 2 and ins[2]:  # a Conv's B is (F,); a Gemm's C broadcasts: it must vary along the columns
        bias = constants.get(ins[2])
        if bias is None or bias.size != width or (bias.ndim and bias.shape[-1] != width):
            return None
        tensors.append((at, 2, None))
    return tensors, width, last


def _scales_channels(scale: np.ndarray, width: int, out_rank: int | None, last: bool, perm) -> bool:
    """Whether the scale's one varying axis, right-aligned against the Mul's other operand (the layer's output of
    rank ``out_rank``, or the Transpose's through ``perm``), is the layer's output channels (dim 1, or the last)."""
    varying = [a for a, size in enumerate(scale.shape) if size != 1]
    if len(varying) != 1 or scale.shape[varying[0]] != width:
        return False
    if perm is not None:
        out_rank = len(perm)
    if out_rank is None:  # a MatMul's output rank is its input's: the channels are last however many dims
        return last and varying[0] == scale.ndim - 1
    axis = varying[0] + out_rank - scale.ndim
    if axis < 0:
        return False
    source = perm[axis] if perm is not None else axis
    return source == (out_rank - 1 if last else 1)


def _scaled_copy(proto, name: str, array: np.ndarray, scale: np.ndarray, axis: int | None) -> str:
    """A new initializer: ``array`` multiplied by ``scale`` along ``axis`` (its output channels; None for a bias:
    its one axis that holds them all), in float64, in its own dtype; returns its name."""
    from onnx import numpy_helper

    if axis is None:
        axis = next(a for a, size in enumerate(array.shape) if size == array.size)
    shape = [1] * array.ndim
    shape[axis] = array.shape[axis]
    scaled = (array.astype(np.float64) * scale.astype(np.float64).reshape(shape)).astype(array.dtype)
    fresh = f"{name}.scaled"
    while any(t.name == fresh for t in proto.graph.initializer):
        fresh += "_"
    proto.graph.initializer.append(numpy_helper.from_array(np.ascontiguousarray(scaled), fresh))
    return fresh

"""BatchNorm folding inside an ONNX file (`lit merge MODEL.onnx`), in float64, the same formulas as
``lit.merge`` (docs/design.md, "Merge"): s = scale / sqrt(var + eps), W' = W * s[f],
b' = (b - mean) * s + B. A BatchNormalization is folded when its input is made by a Conv or
ConvTranspose with constant weights that nothing else reads; every other one is listed with why.
"""
from __future__ import annotations

import numpy as np

from lit.apply.batchnorm_merge import MergeResult
from lit.errors import LitBug
from lit.onnx.access import OnnxGraph, attributes
from lit.onnx.file_inputs import feeds
from lit.onnx.prune_file import onnx_input_shapes, proof_values, worst_change
from lit.onnx.rewrites import fold_constants
from lit.onnx.runtime import run_values
from lit.onnx.write_back import set_constant

MERGE_TOLERANCE = 1e-4  # merged vs original in ONNX Runtime, of the largest compared value


def _why_not(node, producer, uses, constants, outputs) -> str | None:
    source = producer.get(node.input[0])
    if source is None or source.op_type not in ("Conv", "ConvTranspose"):
        return f"its input is made by {source.op_type if source else 'the graph input'}, not a Conv"
    if uses.get(node.input[0], 0) != 1 or node.input[0] in outputs:
        return "the Conv's output is also read elsewhere"
    weights = [n for n in source.input[1:] if n]
    if any(n not in constants or uses.get(n, 0) != 1 for n in weights) or any(
            n not in constants for n in node.input[1:5]):
        return "weights that are not constants, or constants shared with other nodes"
    if len([o for o in node.output if o]) != 1:
        return "training-mode outputs"
    return None


def merge_onnx(proto, input_shape: tuple[int, ...] | None = None) -> MergeResult:
    """A merged copy of ``proto`` (``MergeResult.model``), folded (conv node, batchnorm node) and kept (node, why)."""
    from onnx import numpy_helper

    merged = fold_constants(proto)  # a copy: weights shared or computed on their way in become initializers
    if merged is proto:
        merged = type(proto)()
        merged.CopyFrom(proto)
    view = OnnxGraph(merged)
    graph, constants, uses, outputs = merged.graph, view.constants, view.uses, set(view.outputs)
    producer = view.producer
    folded, kept, dropped = [], [], []
    for node in graph.node:
        if node.op_type != "BatchNormalization":
            continue
        why = _why_not(node, producer, uses, constants, outputs)
        if why:
            kept.append((node.name or node.output[0], why))
            continue
        conv = producer[node.input[0]]
        scale, shift, mean, var = (constants[n].astype(np.float64) for n in node.input[1:5])
        eps = attributes(node).get("epsilon", 1e-5)
        s = scale / np.sqrt(var + eps)
        weight = constants[conv.input[1]].astype(np.float64)
        group = attributes(conv).get("group", 1)
        if conv.op_type == "Conv":
            weight = weight * s.reshape(-1, *[1] * (weight.ndim - 1))
        else:  # ConvTranspose (Cin, Cout/g, k): output channel o is column o % (Cout/g) of group o // (Cout/g)
            per = weight.shape[1]
            grouped = weight.reshape(group, -1, per, *weight.shape[2:])
            weight = (grouped * s.reshape(group, 1, per, *[1] * (weight.ndim - 2))).reshape(weight.shape)
        bias = constants[conv.input[2]].astype(np.float64) if len(conv.input) > 2 and conv.input[2] else 0.0
        dtype = constants[conv.input[1]].dtype
        set_constant(merged, conv.input[1], weight.astype(dtype))
        new_bias = ((bias - mean) * s + shift).astype(dtype)
        if len(conv.input) > 2 and conv.input[2]:
            set_constant(merged, conv.input[2], new_bias)
        else:
            name = f"{conv.input[1]}.folded_bias"
            graph.initializer.append(numpy_helper.from_array(new_bias, name))
            while len(conv.input) < 3:
                conv.input.append("")
            conv.input[2] = name
        conv.output[0] = node.output[0]
        dropped.append(node)
        folded.append((conv.name or conv.output[0], node.name or node.output[0]))
    for node in dropped:
        graph.node.remove(node)
    del graph.value_info[:]
    inputs = feeds(proto, onnx_input_shapes(proto, input_shape))
    touched = {n for node in proto.graph.node if node.op_type in ("Conv", "ConvTranspose", "BatchNormalization")
               for n in node.input[1:]}
    values = proof_values(proto, touched)
    change = worst_change(run_values(proto, inputs, values), run_values(merged, inputs, values))
    if not change <= MERGE_TOLERANCE:
        raise LitBug(f"the merged ONNX file differs from the input by {change:.2e} of the largest value; "
                     "nothing written")
    return MergeResult(merged, folded, kept, len(proto.graph.node), len(merged.graph.node), change)

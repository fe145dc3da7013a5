"""The ONNX ops attention is made of, as torch ops with LIT rules (docs/design.md, "ONNX"): a Reshape to
constant sizes (or to Concat(a computed batch, constants)) written with its channel-carrying sizes computed from
its input's shape, Softmax along one axis, Gather of one index, Split / Slice / Squeeze / Unsqueeze off the
channels, and ONNX Runtime's FusedMatMul. ``imp`` is the importer walking the file (``lit.onnx.importer``);
each function gives the fx node it made, or None where the node is not that.
"""
from __future__ import annotations

import math
import operator

import numpy as np
import torch
from torch import fx

from lit.onnx.access import attributes
from lit.onnx.import_layers import slice_bounds, split_sizes


def fused_matmul(imp, node):
    """ONNX Runtime's FusedMatMul (its rewrite of attention's ``q @ k.T * scale``), transposes of the two matrix
    dims only: torch's matmul of the (transposed) operands times alpha. Others: None (computed by ORT)."""
    attrs, ins = attributes(node), list(node.input)
    if (node.op_type != "FusedMatMul" or node.domain != "com.microsoft" or len(ins) != 2
            or any(n in imp.constants for n in ins) or attrs.get("transBatchA", 0) or attrs.get("transBatchB", 0)):
        return None
    a, b = (imp.values[n] for n in ins)
    if attrs.get("transA", 0):
        a = imp.graph.call_function(torch.transpose, (a, -2, -1))
    if attrs.get("transB", 0):
        b = imp.graph.call_function(torch.transpose, (b, -2, -1))
    product = imp.graph.call_function(torch.matmul, (a, b))
    alpha = float(attrs.get("alpha", 1.0))
    return product if alpha == 1.0 else imp.graph.call_function(torch.mul, (product, alpha))


def batch_then_constants(imp, name: str) -> bool:
    """Whether a Reshape's sizes ``name`` are ``Concat`` of one computed element first (a dynamic batch, from a
    ``Shape``) and constants after it (the exporters' ``x.view(x.shape[0], ...)``), read by that Reshape alone:
    the written file gets the constants anew (``lit.onnx.write_back``), the batch stays computed."""
    producer = imp.onnx.producer.get(name)
    if producer is None or producer.op_type != "Concat" or attributes(producer).get("axis") != 0 \
            or name in imp.constants or not producer.input or imp.uses.get(name) != 1:
        return False
    first, *rest = producer.input
    return first not in imp.constants and imp.shapes.get(first) == (1,) and all(n in imp.constants for n in rest)


def dims_op(imp, index: int, node, variable: list[str]):
    """Reshape to constant sizes, Softmax along one axis, Split / Slice / Squeeze / Unsqueeze off the channels:
    attention's head split and merge as torch ops with LIT rules. A Reshape's channel-carrying sizes are written
    computed from its input's shape (each merged dim the product of the dims it merges, a split dim's outer part
    the rest of it), so the rules let them follow a prune, and the written file gets its constant anew from the
    pruned graph's shape there (``ImportedOnnx.reshapes``); its -1 and copied 0 entries stay as they were."""
    op, attrs, ins = node.op_type, attributes(node), list(node.input)
    batch_computed = op == "Reshape" and len(ins) == 2 and batch_then_constants(imp, ins[1])
    if batch_computed:  # Concat(the batch, computed; constants): the shape's own nodes are read no further here
        variable = [ins[0]]
    if not variable or ins[0] != variable[0] or len(variable) != 1 or sum(1 for o in node.output if o) < 1:
        return None
    x, rank, shape = imp.values[ins[0]], imp.ranks.get(ins[0]), imp.shapes.get(ins[0])
    if not rank or shape is None or any(not isinstance(d, int) for d in shape):
        return None
    if op == "Softmax" and len(node.output) == 1:
        axis = attrs.get("axis", -1 if imp.opset >= 13 else 1) % rank
        if imp.opset >= 13 or axis == rank - 1:  # before opset 13 it flattens the dims from axis on
            return imp.graph.call_function(torch.softmax, (x, axis))
        return None
    if op == "Reshape" and len(ins) == 2 and (ins[1] in imp.constants or batch_computed) and len(node.output) == 1:
        after = list(imp.shapes.get(node.output[0]) or [])
        if batch_computed and after and after[0] is None and all(isinstance(d, int) for d in after[1:]):
            after[0] = math.prod(shape) // max(1, math.prod(after[1:]))  # the batch at the import's shape
        if not after or any(not isinstance(d, int) for d in after) or math.prod(after) != math.prod(shape):
            return None
        sizes = _following_sizes(imp.graph, x, tuple(shape), tuple(after), _selected_axis(imp, node.output[0]))
        imp.reshapes[index] = node.output[0]
        return imp.graph.call_function(torch.reshape, (x, sizes))
    axes = attrs.get("axes")
    if axes is None and len(ins) > 1 and ins[1] and op in ("Squeeze", "Unsqueeze"):
        axes = imp.constants.get(ins[1])
        if axes is None:
            return None
    if op in ("Squeeze", "Unsqueeze") and axes is not None and len(node.output) == 1:
        axes = [int(a) for a in np.asarray(axes).reshape(-1)]
        out_rank = rank + (len(axes) if op == "Unsqueeze" else -len(axes))
        axes = sorted(a % (out_rank if op == "Unsqueeze" else rank) for a in axes)
        if op == "Squeeze":
            return imp.graph.call_function(torch.squeeze, (x, tuple(axes)))
        for a in axes:
            x = imp.graph.call_function(torch.unsqueeze, (x, a))
        return x
    if op == "Slice" and imp.opset >= 10 and len(node.output) == 1:  # along dim 0 ((3, N, heads, ..) of qkv)
        bounds = slice_bounds(imp, node, attrs)
        if bounds is None or any(b is None for b in bounds[:3]):
            return None
        starts, ends, axes, steps = bounds
        if [a % rank for a in axes] != [0] or (steps if steps is not None else [1]) != [1]:
            return None
        start, end = (min(max(v + shape[0] if v < 0 else v, 0), shape[0]) for v in (starts[0], ends[0]))
        return imp.graph.call_function(operator.getitem, (x, (slice(start, end),))) if start < end else None
    axis = attrs.get("axis", 0) % rank
    index_value = imp.constants.get(ins[1]) if op == "Gather" and len(ins) == 2 else None
    if index_value is not None and index_value.ndim == 0 and index_value.dtype.kind == "i" and len(node.output) == 1:
        picked = int(index_value) % shape[axis]  # x[:, 0]: a ViT's class token
        return imp.graph.call_function(operator.getitem, (x, (*[slice(None)] * axis, picked)))
    if op == "Split" and axis != 1:
        sizes = split_sizes(imp, node, attrs, shape[axis])
        if sizes is not None and len(sizes) == len(node.output) and sum(sizes) == shape[axis] and min(sizes) > 0:
            return imp.graph.call_function(torch.split, (x, sizes, axis))
    return None


_AXIS_KEEPING = {"Identity", "Cast"}


def _selected_axis(imp, value: str, depth: int = 0) -> int | None:
    """The axis of ``value`` whose entries its readers pick one by one (a Gather of one constant index), followed
    through Identity, Cast, Unsqueeze, Transpose and Squeeze: nn.MultiheadAttention's exports select q, k and v so
    from (.., 3, E). None where no reader does."""
    if depth > 6:
        return None
    rank = imp.ranks.get(value)
    for k in imp.onnx.readers.get(value, []):
        node = imp.proto.graph.node[k]
        if not node.input or node.input[0] != value or not node.output:
            continue
        attrs, op = attributes(node), node.op_type
        if op == "Gather" and len(node.input) > 1 and getattr(imp.constants.get(node.input[1]), "ndim", 1) == 0:
            return attrs.get("axis", 0) % rank if rank else None
        if op not in (*_AXIS_KEEPING, "Transpose", "Unsqueeze", "Squeeze"):
            continue  # no other reader is followed
        axes = attrs.get("axes")
        if axes is None and len(node.input) > 1 and op in ("Squeeze", "Unsqueeze"):
            axes = imp.constants.get(node.input[1])
        axes = None if axes is None else [int(a) for a in np.asarray(axes).reshape(-1)]
        found = _selected_axis(imp, node.output[0], depth + 1)
        if found is None or not rank:
            continue
        if op in _AXIS_KEEPING:
            return found
        if op == "Transpose" and attrs.get("perm") is not None:
            return list(attrs["perm"])[found]
        if op == "Unsqueeze" and axes is not None:
            added = sorted(a % (rank + len(axes)) for a in axes)
            if found in added:
                continue
            return found - sum(a < found for a in added)
        if op == "Squeeze" and axes is not None:
            removed = sorted(a % rank for a in axes)
            return next((d for d in range(rank) if d not in removed and d - sum(a < d for a in removed) == found), None)
    return None


def _following_sizes(graph: fx.Graph, x: fx.Node, before: tuple[int, ...], after: tuple[int, ...],
                     parts_axis: int | None = None) -> tuple:
    """Sizes for ``x.reshape`` from ``before`` to ``after`` (row-major), each aligned run of dims written from
    ``x``'s own shape: a dim kept as it is, a merge as the product of the dims it merges, a split with its
    second-innermost part (the heads of (heads, head size), of (3, heads, head size); of a leading dim split in
    two, its second part: the heads a batch had folded in) the rest of the dim and the others literal; where the
    output dim ``parts_axis`` is a selector of parts (nn.MultiheadAttention's packed (3, E): q, k and v are picked
    from it), the innermost part. A dim of size 1 at the start of a run of several into several (a batch of 1) is
    no part of it. Runs that regroup several dims into several stay literal (LIT's reshape rule keeps them)."""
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
        while len(ins) > 1 and len(outs) > 1 and before[ins[0]] == 1:  # not in a merge: the fold rule reads its
            ins.pop(0)  # product of every dim it merges
        while len(outs) > 1 and len(ins) > 1 and after[outs[0]] == 1:
            outs.pop(0)
        if left != right or not ins or not outs or (len(ins) > 1 and len(outs) > 1):
            continue
        if len(outs) == 1:
            size = dim(ins[0])
            for k in ins[1:]:
                size = graph.call_function(operator.mul, (size, dim(k)))
            sizes[outs[0]] = size
        elif after[outs[-1]] > 1 and len(outs) >= 2:
            # the leading dim split in two is a batch the heads were folded into ((N*heads, ..) -> (N, heads, ..),
            # the dynamo exporter's attention): the heads are its second part; else (heads, head size)
            carrier = outs[1] if ins == [0] and len(outs) == 2 else outs[-2]
            if parts_axis in outs[:-1]:
                carrier = outs[-1]
            rest = math.prod(after[k] for k in outs if k != carrier)
            sizes[carrier] = graph.call_function(operator.floordiv, (dim(ins[0]), rest))
    return tuple(sizes)

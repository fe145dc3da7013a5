"""Rewrite rules for what other tools do to an exporter's file (issue 36): simplifiers and ONNX Runtime share
equal tensors and fuse ops, converters store float16. Each is a pattern, a check and a rewrite, like
``lit.onnx.rewrites`` (tests beside each in tests/test_onnx_rewrites.py).

- ``plain_fused_ops``: ONNX Runtime's offline-optimized files hold ``com.microsoft.FusedConv`` and
  ``FusedGemm``, a Conv or Gemm with an activation (and FusedConv's optional sum) in one node, and
  ``QuickGelu``, ``BiasGelu`` and ``Gelu``; each is written back as the standard ops it stands for;
- ``gemm_over_last_axis``: onnx-simplifier writes a Linear over the last axis of a rank-3+ tensor as Reshape to
  rows, Gemm, Reshape back, with the channel counts as literals; it is written back as the MatMul (+ Add) the
  exporters write;
- ``unshare_constants``: a float constant read by several nodes (onnxslim, onnx-simplifier and ONNX
  Runtime deduplicate equal tensors, so one initializer can be the weight of several Convs) gets one copy
  per reader, so each reader's tensor can be sliced on its own; ``share_equal_copies`` undoes it for
  the copies that come out of a prune unchanged;
- ``float32_twin`` (not part of the normal form): the same graph computed in float32 (a float16 file's
  tensors and casts widened), which LIT plans on; the pruned tensors go back in the file's dtype.
"""
from __future__ import annotations

import numpy as np

from lit.onnx.access import OnnxGraph, outer_scope, tensor_array
from lit.onnx.rewrites import copy_model, remove_unused

FUSED_OPS = {"FusedConv": "Conv", "FusedGemm": "Gemm"}
_FUSED_ACTIVATION_ATTRIBUTES = {"activation", "activation_params", "activation_alpha", "activation_beta",
                                "activation_gamma"}


def _activation_nodes(node, x: str, y: str, opset: int) -> list | None:
    """The standard node(s) computing ``y`` = the fused node's activation of ``x``; None for one not known."""
    from onnx import helper, numpy_helper

    attrs = {a.name: helper.get_attribute_value(a) for a in node.attribute}
    kind = attrs.get("activation", b"").decode()
    params = list(attrs.get("activation_params", []))
    if not params and "activation_alpha" in attrs:
        params = [attrs["activation_alpha"], attrs.get("activation_beta", 0.0), attrs.get("activation_gamma", 0.0)]
    if kind in ("Relu", "Tanh", "Sigmoid"):
        return [helper.make_node(kind, [x], [y])]
    if kind == "LeakyRelu":
        return [helper.make_node(kind, [x], [y], alpha=params[0] if params else 0.01)]
    if kind == "HardSigmoid":
        alpha, beta = (params + [0.2, 0.5][len(params):])[:2]
        return [helper.make_node(kind, [x], [y], alpha=alpha, beta=beta)]
    if kind == "Clip" and len(params) >= 2 and opset >= 11:
        low, high = (helper.make_node("Constant", [], [f"{y}.lit_{n}"], value=numpy_helper.from_array(
            np.array(v, np.float32))) for n, v in (("min", params[0]), ("max", params[1])))
        return [low, high, helper.make_node("Clip", [x, low.output[0], high.output[0]], [y])]
    return None


def _quick_gelu_nodes(node) -> list:
    """com.microsoft.QuickGelu(x) = x * Sigmoid(alpha * x) (alpha 1.702 unless given), in standard ops."""
    from onnx import helper, numpy_helper

    alpha = next((a.f for a in node.attribute if a.name == "alpha"), 1.702)
    x, y = node.input[0], node.output[0]
    scale = helper.make_node("Constant", [], [f"{y}.lit_alpha"], value=numpy_helper.from_array(np.array(alpha, np.float32)))
    return [scale, helper.make_node("Mul", [x, scale.output[0]], [f"{y}.lit_scaled"]),
            helper.make_node("Sigmoid", [f"{y}.lit_scaled"], [f"{y}.lit_gate"]),
            helper.make_node("Mul", [x, f"{y}.lit_gate"], [y], name=node.name)]


def _bias_gelu_nodes(node, opset: int) -> list:
    """com.microsoft.BiasGelu(x, b) = Gelu(x + b), and com.microsoft.Gelu(x) (ONNX Runtime's EXTENDED rewrite of a
    ViT's MLP activation): the exact (erf) Gelu x * 0.5 * (1 + erf(x / sqrt(2))), in standard ops."""
    from onnx import helper, numpy_helper

    y = node.output[0]
    if node.op_type == "Gelu":
        summed, nodes = node.input[0], []
    else:
        summed = f"{y}.lit_sum"
        nodes = [helper.make_node("Add", list(node.input[:2]), [summed], name=node.name)]
    if opset >= 20:
        return nodes + [helper.make_node("Gelu", [summed], [y], name=node.name)]
    constants = {"root2": np.sqrt(2.0), "one": 1.0, "half": 0.5}
    made = [helper.make_node("Constant", [], [f"{y}.lit_{k}"], value=numpy_helper.from_array(np.array(v, np.float32)))
            for k, v in constants.items()]
    return nodes + made + [helper.make_node("Div", [summed, f"{y}.lit_root2"], [f"{y}.lit_scaled"]),
                           helper.make_node("Erf", [f"{y}.lit_scaled"], [f"{y}.lit_erf"]),
                           helper.make_node("Add", [f"{y}.lit_erf", f"{y}.lit_one"], [f"{y}.lit_gate"]),
                           helper.make_node("Mul", [summed, f"{y}.lit_gate"], [f"{y}.lit_product"]),
                           helper.make_node("Mul", [f"{y}.lit_product", f"{y}.lit_half"], [y])]


def plain_fused_ops(proto):
    """Pattern: ``com.microsoft.FusedConv`` (y = act(Conv(x, w, b) + z)), ``FusedGemm`` (y = act(Gemm(a, b,
    c))), ``QuickGelu`` (y = x * Sigmoid(alpha * x)), ``BiasGelu`` or ``Gelu`` (the erf Gelu). Check: the activation is one of ONNX's own (Relu, Tanh, Sigmoid, LeakyRelu, HardSigmoid, Clip) or
    none. Rewrite: the standard Conv or Gemm with the node's other attributes, an Add of z, the activation."""
    from onnx import helper

    fused = [k for k, n in enumerate(proto.graph.node)
             if n.domain == "com.microsoft" and (n.op_type in FUSED_OPS or n.op_type in ("QuickGelu", "BiasGelu")
                                                 or (n.op_type == "Gelu" and len(n.input) == 1))]
    if not fused:
        return proto
    opset = OnnxGraph(proto).opset
    out, rewritten = copy_model(proto), {}
    for k in fused:
        node = out.graph.node[k]
        if node.op_type in ("QuickGelu", "BiasGelu", "Gelu"):
            rewritten[k] = _quick_gelu_nodes(node) if node.op_type == "QuickGelu" else _bias_gelu_nodes(node, opset)
            continue
        y, inner = node.output[0], f"{node.output[0]}.lit_linear"
        inputs = list(node.input)
        extra = inputs[3] if node.op_type == "FusedConv" and len(inputs) > 3 and inputs[3] else None
        attrs = [a for a in node.attribute if a.name not in _FUSED_ACTIVATION_ATTRIBUTES]
        has_activation = any(a.name == "activation" for a in node.attribute)
        summed = f"{y}.lit_sum" if extra and has_activation else y
        linear_out = inner if extra or has_activation else y
        linear = helper.make_node(FUSED_OPS[node.op_type], inputs[:3], [linear_out], name=node.name)
        linear.attribute.extend(attrs)
        linear.metadata_props.extend(node.metadata_props)
        nodes = [linear]
        if extra:
            nodes.append(helper.make_node("Add", [linear_out, extra], [summed]))
        if has_activation:
            activation = _activation_nodes(node, summed if extra else linear_out, y, opset)
            if activation is None:
                continue
            nodes += activation
        rewritten[k] = nodes
    if not rewritten:
        return proto
    nodes = [n for k, node in enumerate(out.graph.node) for n in rewritten.get(k, [node])]
    del out.graph.node[:]
    out.graph.node.extend(nodes)
    if not any(n.domain == "com.microsoft" for n in nodes):
        kept = [o for o in out.opset_import if o.domain != "com.microsoft"]
        del out.opset_import[:]
        out.opset_import.extend(kept)
    return out


def gemm_over_last_axis(proto):
    """Pattern: ``Reshape(x, [-1, K]) -> Gemm(., B, C) -> Reshape(., s)``, onnx-simplifier's form of a Linear
    over the last axis of a rank-r tensor x (ConvNeXt's channels-last MLP, every ViT-style MLP). Check: x's
    last dim is K, ``s`` gives back x's leading dims with the Gemm's N last, the Gemm is a plain A·B + C (no
    transA, alpha = beta = 1, C one value per output or none) and nothing else reads the two values between.
    Rewrite: ``MatMul(x, B) (+ C)``, what the exporters write for it, whose channels LIT reads (the Reshapes'
    literal K and N would otherwise keep every unit)."""
    from onnx import helper, numpy_helper

    graph = OnnxGraph(proto)
    gemms = [k for k, n in enumerate(proto.graph.node) if n.op_type == "Gemm" and n.domain in ("", "ai.onnx")]
    if not gemms:
        return proto
    try:
        from lit.onnx.access import value_shapes

        shapes = value_shapes(proto)
    except Exception:  # inference is a help here: a file it cannot type keeps its Gemms
        return proto
    constants, producer, readers, uses = graph.constants, graph.producer, graph.readers, graph.uses
    rewritten, dropped, added = {}, set(), []
    for k in gemms:
        gemm = proto.graph.node[k]
        attrs = {a.name: helper.get_attribute_value(a) for a in gemm.attribute}
        before, weight = producer.get(gemm.input[0]), gemm.input[1]
        after = [proto.graph.node[j] for j in readers.get(gemm.output[0], [])]
        if (attrs.get("transA", 0) or attrs.get("alpha", 1.0) != 1.0 or attrs.get("beta", 1.0) != 1.0
                or before is None or before.op_type != "Reshape" or len(after) != 1 or after[0].op_type != "Reshape"
                or weight not in constants or uses.get(gemm.input[0]) != 1 or uses.get(gemm.output[0]) != 1):
            continue
        x, rows_shape, back_shape = before.input[0], constants.get(before.input[1]), constants.get(after[0].input[1])
        b = constants[weight].T if attrs.get("transB", 0) else constants[weight]
        bias = constants.get(gemm.input[2]) if len(gemm.input) > 2 and gemm.input[2] else None
        x_shape = shapes.get(x)
        if rows_shape is None or back_shape is None or x_shape is None or len(x_shape) < 3 or b.ndim != 2:
            continue
        if len(gemm.input) > 2 and gemm.input[2] and (bias is None or bias.size != b.shape[1]):
            continue
        if not _collapses_rows(x_shape, rows_shape, b.shape[0]) or not _restores_rows(x_shape, back_shape, b.shape[1]):
            continue
        product = after[0].output[0] if bias is None else f"{gemm.output[0]}.lit_product"
        b_name = weight if not attrs.get("transB", 0) else f"{weight}.lit_transposed"
        if b_name != weight and b_name not in {t.name for t in added}:  # a shared weight: transposed once
            added.append(numpy_helper.from_array(np.ascontiguousarray(b), b_name))
        matmul = helper.make_node("MatMul", [x, b_name], [product], name=gemm.name)
        matmul.metadata_props.extend(gemm.metadata_props)
        nodes = [matmul]
        if bias is not None:
            bias_name = f"{gemm.input[2]}.lit_row"
            if bias_name not in {t.name for t in added}:  # one bias shared by several Gemms: one row, read by each
                added.append(numpy_helper.from_array(bias.reshape(-1), bias_name))
            nodes.append(helper.make_node("Add", [product, bias_name], [after[0].output[0]]))
        rewritten[k] = nodes
        dropped.update({id(before), id(after[0])})
    if not rewritten:
        return proto
    out = copy_model(proto)
    nodes = [n for k, node in enumerate(proto.graph.node) if id(node) not in dropped for n in rewritten.get(k, [node])]
    del out.graph.node[:]
    out.graph.node.extend(nodes)
    out.graph.initializer.extend(added)
    del out.graph.value_info[:]
    return remove_unused(out)


def _collapses_rows(x_shape: tuple, rows_shape: np.ndarray, k: int) -> bool:
    """``Reshape(x, rows_shape)`` is (every row of x, K) with K x's last dim."""
    rows = [int(v) for v in rows_shape.reshape(-1)]
    if len(rows) != 2 or rows[1] != k or x_shape[-1] != k:
        return False
    leading = x_shape[:-1]
    return rows[0] == -1 or (None not in leading and rows[0] == int(np.prod(leading)))


def _restores_rows(x_shape: tuple, back_shape: np.ndarray, n: int) -> bool:
    """``Reshape(rows, back_shape)`` gives back x's leading dims (a symbolic one as the one -1) with N last."""
    back = [int(v) for v in back_shape.reshape(-1)]
    if len(back) != len(x_shape) or back[-1] != n or 0 in back:
        return False
    open_dims = [i for i, d in enumerate(x_shape[:-1]) if d is None]
    if len(open_dims) > 1:
        return False
    return all(want == -1 if d is None else want == d or (want == -1 and not open_dims and back.count(-1) == 1)
               for want, d in zip(back[:-1], x_shape[:-1]))


COPY_MARK = ".lit_copy"  # name of a constant's copy for one of its readers: "<name>.lit_copy<k>"


def unshare_constants(proto):
    """Pattern: a floating-point initializer or Constant read by more than one node input of the main graph.
    Check: no subgraph reads it and it is not a graph output (those reads could not be renamed). Rewrite:
    the first reader keeps it; every further read gets its own initializer ``<name>.lit_copy<k>``, equal in
    value, so that slicing one reader's tensor changes no other."""
    from onnx import numpy_helper

    graph = OnnxGraph(proto)
    inner = {n for node in proto.graph.node for n in outer_scope(node)} | set(graph.outputs)
    slots: dict[str, list[tuple[int, int]]] = {}
    for k, node in enumerate(proto.graph.node):
        for j, name in enumerate(node.input):
            if name in graph.constants and name not in inner and graph.constants[name].dtype.kind == "f":
                slots.setdefault(name, []).append((k, j))
    shared = {name: places for name, places in slots.items() if len(places) > 1}
    if not shared:
        return proto
    out = copy_model(proto)
    for name, places in shared.items():
        value = graph.constants[name]
        for copy, (k, j) in enumerate(places[1:], start=1):
            copy_name = f"{name}{COPY_MARK}{copy}"
            out.graph.initializer.append(numpy_helper.from_array(value, copy_name))
            out.graph.node[k].input[j] = copy_name
    return out


def share_equal_copies(proto):
    """Pattern: initializers ``<name>.lit_copy<k>`` that ``unshare_constants`` made. Check: equal in type,
    shape and bytes to ``<name>`` or to an earlier copy of it (a prune left both alike). Rewrite: their
    readers read that one again, and the copy goes."""
    groups: dict[str, list] = {}
    for tensor in proto.graph.initializer:
        groups.setdefault(tensor.name.split(COPY_MARK)[0], []).append(tensor)
    renames: dict[str, str] = {}
    for tensors in groups.values():
        if len(tensors) < 2:
            continue
        kept: list = []
        for tensor in sorted(tensors, key=lambda t: (COPY_MARK in t.name, t.name)):
            value = tensor_array(tensor)
            key = (tensor.data_type, value.shape, value.tobytes())
            same = next((k for k in kept if k[0] == key), None)
            if same is not None and COPY_MARK in tensor.name:
                renames[tensor.name] = same[1]
            else:
                kept.append((key, tensor.name))
    if not renames:
        return proto
    out = copy_model(proto)
    for node in out.graph.node:
        for j, name in enumerate(node.input):
            if name in renames:
                node.input[j] = renames[name]
    return remove_unused(out)


LOW_PRECISION = {10: "float16", 16: "bfloat16"}  # TensorProto.FLOAT16, BFLOAT16


def low_precision(proto) -> str | None:
    """The file's low-precision float type when any of its constants is stored in it ("float16", "bfloat16"),
    else None."""
    types = {t.data_type for t in proto.graph.initializer}
    types |= {a.t.data_type for n in proto.graph.node if n.op_type == "Constant" for a in n.attribute if a.name == "value"}
    return next((name for code, name in LOW_PRECISION.items() if code in types), None)


def float32_twin(proto):
    """Pattern: a graph with float16 or bfloat16 tensors (onnxconverter-common's ``convert_float_to_float16``, a
    model exported in bfloat16). Rewrite: the same nodes in the same order, every such initializer, Constant, Cast
    target and declared value type widened to float32 (exactly: both are subsets of float32): the computation the
    file describes, without its rounding. Node indices and
    value names are the file's, so a plan made on the twin writes back into the file."""
    import onnx
    from onnx import numpy_helper

    low, full = (onnx.TensorProto.FLOAT16, onnx.TensorProto.BFLOAT16), onnx.TensorProto.FLOAT
    out = copy_model(proto)
    for k, tensor in enumerate(out.graph.initializer):
        if tensor.data_type in low:
            out.graph.initializer[k].CopyFrom(numpy_helper.from_array(tensor_array(tensor).astype(np.float32), tensor.name))
    for node in out.graph.node:
        for attr in node.attribute:
            if attr.type == onnx.AttributeProto.TENSOR and attr.t.data_type in low:
                attr.t.CopyFrom(numpy_helper.from_array(tensor_array(attr.t).astype(np.float32), attr.t.name))
            if node.op_type == "Cast" and attr.name == "to" and attr.i in low:
                attr.i = full
    for info in [*out.graph.input, *out.graph.output, *out.graph.value_info]:
        if info.type.tensor_type.elem_type in low:
            info.type.tensor_type.elem_type = full
    return out

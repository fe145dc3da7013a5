"""Rewrite rules that bring any exporter's ONNX to one normal form before LIT reads it.

Exporters write the same model differently: the TorchScript-based one shares equal initializers
behind Identity nodes, the torch.export-based one computes a bias-less Conv's zero bias from the
weight's Shape and writes ``Constant(value_ints=...)``, a flatten becomes a Reshape to a shape
computed from ``Shape(x)``. Each rule below is one of those patterns: what it matches, the check
that makes the rewrite exact, the rewrite (tests/test_onnx_rewrites.py has a test beside each).
``normalize`` applies them all; every command on an ONNX file starts from its result, and every
proof compares against the file as given.

- ``plain_fused_ops``: ONNX Runtime's offline-optimized files hold ``com.microsoft.FusedConv`` and
  ``FusedGemm``, a Conv or Gemm with an activation (and FusedConv's optional sum) in one node, and
  ``QuickGelu``; each is written back as the standard ops it stands for;
- ``static_shapes``: ``Shape(x)`` (or one element of it, ``Gather(Shape(x), k)``) over dims that
  shape inference gives as numbers in the file as written (the batch stays symbolic where it is)
  becomes a Constant: the file computes that number already (a chunk's split point from the channel
  count, a head's grid size), and ``fold_constants`` then folds what is computed from it;
- ``fold_constants``: a node whose inputs are all constants is computed once (by ONNX Runtime) and
  its value becomes an initializer where a non-constant node reads it; each reader of a value shared
  through Identity nodes gets its own copy, so slicing one reader's tensor changes no other.
- ``unshare_constants``: a float constant read by several nodes (onnxslim, onnx-simplifier and ONNX
  Runtime deduplicate equal tensors, so one initializer can be the weight of several Convs) gets one copy
  per reader, so each reader's tensor can be sliced on its own; ``share_equal_copies`` undoes it for
  the copies that come out of a prune unchanged;
- ``sequence_splits``: ``SplitToSequence`` read only by ``SequenceAt`` at constant positions (the
  torch.export-based exporter's ``x.chunk(2, 1)``) is a plain ``Split`` with those outputs;
- ``flatten_computed_reshapes``: ``Reshape(x, s)`` whose output is (N, everything else) at two batch
  sizes is ``Flatten(x, 1)``, which stays right when the channels of x change.
- ``remove_unused``: nodes and initializers nothing reads any more.

``float32_twin`` is not part of the normal form: it is the same graph computed in float32 (a float16
file's tensors and casts widened), which LIT plans on; the pruned tensors go back in the file's dtype.
"""
from __future__ import annotations

import math

import numpy as np

from lit.onnx.graph import (
    STANDARD_DOMAINS,
    OnnxGraph,
    outer_scope,
    reads,
    subgraphs,
    tensor_array,
    value_shapes,
    value_types,
)

# random ops would change with every fold; quantization ops are the file's number format, not scaffolding
NOT_FOLDED = {"RandomNormal", "RandomUniform", "RandomNormalLike", "RandomUniformLike", "Multinomial", "Bernoulli",
              "QuantizeLinear", "DequantizeLinear", "DynamicQuantizeLinear"}


def _copy(proto):
    import onnx

    out = onnx.ModelProto()
    out.CopyFrom(proto)
    return out


def _foldable(node, known: set[str], types: dict[str, int]) -> bool:
    if node.domain not in STANDARD_DOMAINS or node.op_type in NOT_FOLDED or subgraphs(node):
        return False
    if node.op_type == "CastLike":  # only the second input's element type is read
        return node.input[0] in known and node.input[1] in types
    return all(name in known for name in node.input if name)


def _evaluate(nodes: list, proto, wanted: list[str], types: dict[str, int]) -> dict[str, np.ndarray] | None:
    """The values ``wanted`` of a graph made of constant ``nodes`` (no inputs), by ONNX Runtime; None
    when it cannot compute them (the fold is then skipped: nothing is guessed)."""
    import onnx
    from onnx import helper

    from lit.onnx.runtime import ort_session

    body, made = [], {name for node in nodes for name in node.output}
    for node in nodes:
        if node.op_type == "CastLike" and node.input[1] not in made:
            node = helper.make_node("Cast", [node.input[0]], list(node.output), to=types[node.input[1]])
        body.append(node)
    needed = {name for node in body for name in node.input if name}
    initializers = [t for t in proto.graph.initializer if t.name in needed]
    graph = helper.make_graph(body, "fold", [], [onnx.ValueInfoProto(name=n) for n in wanted], initializers)
    model = helper.make_model(graph, opset_imports=list(proto.opset_import), ir_version=proto.ir_version)
    model.functions.extend(proto.functions)
    try:
        session = ort_session(model.SerializeToString())
        return dict(zip(wanted, session.run(wanted, {})))
    except Exception:  # no kernel, a type ORT refuses: keep the nodes as they are
        return None


def _declared_shapes(proto) -> dict[str, tuple[int | None, ...]]:
    """Shapes as the file's own inference gives them; none where it cannot type the file (the rules that
    ask then change nothing)."""
    try:
        return value_shapes(proto)
    except Exception:  # inference is a help here, not a check: a file it cannot type is still a file
        return {}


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


def plain_fused_ops(proto):
    """Pattern: ``com.microsoft.FusedConv`` (y = act(Conv(x, w, b) + z)), ``FusedGemm`` (y = act(Gemm(a, b,
    c))) or ``QuickGelu`` (y = x * Sigmoid(alpha * x)). Check: the activation is one of ONNX's own (Relu, Tanh, Sigmoid, LeakyRelu, HardSigmoid, Clip) or
    none. Rewrite: the standard Conv or Gemm with the node's other attributes, an Add of z, the activation."""
    from onnx import helper

    fused = [k for k, n in enumerate(proto.graph.node)
             if n.domain == "com.microsoft" and (n.op_type in FUSED_OPS or n.op_type == "QuickGelu")]
    if not fused:
        return proto
    opset = OnnxGraph(proto).opset
    out, rewritten = _copy(proto), {}
    for k in fused:
        node = out.graph.node[k]
        if node.op_type == "QuickGelu":
            rewritten[k] = _quick_gelu_nodes(node)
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


def static_shapes(proto):
    """Pattern: ``Shape(x)`` with ``start``/``end``, or ``Gather(Shape(x), k)`` with constant k. Check: those
    dims of x are numbers in the file's own shape inference. Rewrite: a Constant of them."""
    from onnx import helper

    graph = OnnxGraph(proto)
    shapes_nodes = [k for k, n in enumerate(proto.graph.node) if n.op_type == "Shape" and n.domain in STANDARD_DOMAINS]
    if not shapes_nodes:
        return proto
    dims = _declared_shapes(proto)
    replaced: dict[int, list[int]] = {}
    for k in shapes_nodes:
        node = proto.graph.node[k]
        known = dims.get(node.input[0])
        if known is None:
            continue
        attrs = {a.name: a.i for a in node.attribute}
        start, end = attrs.get("start", 0), attrs.get("end", len(known))
        picked = known[slice(start, end)]
        if None not in picked:
            replaced[k] = picked
            continue
        for j in graph.readers.get(node.output[0], []):
            reader = proto.graph.node[j]
            if reader.op_type != "Gather" or reader.input[0] != node.output[0] or reader.input[1] not in graph.constants:
                continue
            index = graph.constants[reader.input[1]]
            axis = next((a.i for a in reader.attribute if a.name == "axis"), 0)
            values = [picked[int(i)] if -len(picked) <= int(i) < len(picked) else None for i in index.reshape(-1)]
            if axis == 0 and None not in values:
                replaced[j] = values if index.ndim else values[0]
    if not replaced:
        return proto
    out = _copy(proto)
    for k, values in replaced.items():
        node = out.graph.node[k]
        constant = helper.make_node("Constant", [], [node.output[0]], name=node.name,
                                    value=helper.make_tensor(node.output[0], 7, np.shape(values), np.ravel(values)))
        out.graph.node[k].CopyFrom(constant)
    return remove_unused(out)


def fold_constants(proto):
    """Pattern: nodes whose every input is a constant. Check: ONNX Runtime computes them. Rewrite: each
    value such a node makes that a non-constant node (or a graph output) reads becomes an initializer."""
    from onnx import numpy_helper

    graph = OnnxGraph(proto)
    types = value_types(proto) if any(n.op_type == "CastLike" for n in proto.graph.node) else {}
    known = set(graph.constants)
    folded_at: set[int] = set()
    for k, node in enumerate(proto.graph.node):
        if _foldable(node, known, types):
            folded_at.add(k)
            known.update(n for n in node.output if n)
    if not folded_at:
        return proto
    folded = [node for k, node in enumerate(proto.graph.node) if k in folded_at]
    kept = [node for k, node in enumerate(proto.graph.node) if k not in folded_at]
    made = {n for node in folded for n in node.output if n}
    frontier = sorted({n for node in kept for n in reads(node) if n in made} | (set(graph.outputs) & made))
    values = _evaluate(folded, proto, frontier, types) if frontier else {}
    if values is None:
        return proto
    out = _copy(proto)
    del out.graph.node[:]
    out.graph.node.extend(kept)
    out.graph.initializer.extend(numpy_helper.from_array(np.asarray(values[n]), n) for n in frontier)
    return remove_unused(out)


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
    out = _copy(proto)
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
    out = _copy(proto)
    for node in out.graph.node:
        for j, name in enumerate(node.input):
            if name in renames:
                node.input[j] = renames[name]
    return remove_unused(out)


def sequence_splits(proto):
    """Pattern: ``SplitToSequence(x, split)`` whose every reader is ``SequenceAt(seq, k)``, k constant.
    Check: the sizes are known (a constant list, or a constant piece size over a dim that shape inference
    gives as a number). Rewrite: ``Split(x, sizes)``, output k being what ``SequenceAt(seq, k)`` made."""
    from onnx import helper, numpy_helper

    graph = OnnxGraph(proto)
    found = [k for k, n in enumerate(proto.graph.node) if n.op_type == "SplitToSequence" and len(n.input) > 1
             and n.input[1] in graph.constants]
    if not found or graph.opset < 13:  # Split takes its sizes as an input from opset 13
        return proto
    dims, out, removed = _declared_shapes(proto), _copy(proto), set()
    for k in found:
        node = out.graph.node[k]
        axis = next((a.i for a in node.attribute if a.name == "axis"), 0)
        split = graph.constants[node.input[1]]
        known = dims.get(node.input[0])
        if split.ndim == 1:
            sizes = [int(v) for v in split]
        elif known is not None and isinstance(known[axis], int) and int(split) > 0:
            width, size = known[axis], int(split)
            sizes = [size] * (width // size) + ([width % size] if width % size else [])
        else:
            continue
        picks = {}
        for j in graph.readers.get(node.output[0], []):
            reader = out.graph.node[j]
            index = graph.constants.get(reader.input[1]) if reader.op_type == "SequenceAt" else None
            if index is None or index.ndim or reader.input[0] != node.output[0]:
                picks = None
                break
            picks.setdefault(int(index) % len(sizes), []).append(j)
        if not picks or node.output[0] in graph.outputs:
            continue
        names = [f"{node.output[0]}.piece{p}" for p in range(len(sizes))]
        for p, js in picks.items():
            names[p] = out.graph.node[js[0]].output[0]
            for j in js[1:]:  # a second read of the same piece: an Identity of the first
                out.graph.node[j].CopyFrom(helper.make_node("Identity", [names[p]], list(out.graph.node[j].output)))
            removed.add(js[0])
        sizes_name = f"{node.output[0]}.sizes"
        out.graph.initializer.append(numpy_helper.from_array(np.array(sizes, np.int64), sizes_name))
        split_node = helper.make_node("Split", [node.input[0], sizes_name], names, name=node.name, axis=axis)
        split_node.metadata_props.extend(node.metadata_props)
        node.CopyFrom(split_node)
    for j in sorted(removed, reverse=True):
        del out.graph.node[j]
    return remove_unused(out) if removed else proto


def flatten_computed_reshapes(proto, input_shape: tuple[int, ...]):
    """Pattern: ``Reshape(x, s)`` with ``s`` computed in the graph. Check: run at two batch sizes (one
    where the file fixes the batch), its output is (N, prod(x's other dims)) for both. Rewrite:
    ``Flatten(x, axis=1)``; the nodes that computed ``s`` go when nothing else reads them."""
    from onnx import helper

    from lit.onnx.runtime import run_values

    graph = OnnxGraph(proto)
    candidates = [k for k, node in enumerate(proto.graph.node) if node.op_type == "Reshape"
                  and len(node.input) > 1 and node.input[1] not in graph.constants]
    if not candidates:
        return proto
    graph_input = graph.input().type.tensor_type
    dynamic = bool(graph_input.shape.dim) and not graph_input.shape.dim[0].HasField("dim_value")
    dtype = helper.tensor_dtype_to_np_dtype(graph_input.elem_type)
    inputs = [np.zeros((b, *input_shape[1:]), dtype) for b in ((2, 3) if dynamic else (input_shape[0],))]
    names = [name for k in candidates for name in (proto.graph.node[k].input[0], proto.graph.node[k].output[0])]
    try:
        runs = run_values(proto, inputs, names)
    except Exception:  # a file ORT cannot run at this shape is refused later, with the reason
        return proto
    flattened = [k for j, k in enumerate(candidates)
                 if all(_is_flatten(run[2 * j].shape, run[2 * j + 1].shape, x.shape[0]) for x, run in zip(inputs, runs))]
    if not flattened:
        return proto
    out = _copy(proto)
    for k in flattened:
        node = out.graph.node[k]
        flatten = helper.make_node("Flatten", [node.input[0]], list(node.output), name=node.name, axis=1)
        flatten.metadata_props.extend(node.metadata_props)
        out.graph.node[k].CopyFrom(flatten)
    return remove_unused(out)


def _is_flatten(before: tuple, after: tuple, batch: int) -> bool:
    return len(before) >= 2 and before[0] == batch and tuple(after) == (batch, math.prod(before[1:]))


def remove_unused(proto):
    """Pattern: nodes none of whose outputs is read, initializers nobody reads. Rewrite: gone (ONNX's
    standard ops have no side effects)."""
    out = _copy(proto)
    while True:
        graph = OnnxGraph(out)
        dead = [k for k, node in enumerate(out.graph.node)
                if node.domain in STANDARD_DOMAINS and not any(graph.uses.get(n) for n in node.output if n)]
        if not dead:
            break
        for k in reversed(dead):
            del out.graph.node[k]
    uses, inputs = OnnxGraph(out).uses, {i.name for i in out.graph.input}
    kept = [t for t in out.graph.initializer if uses.get(t.name) or t.name in inputs]
    if len(kept) != len(out.graph.initializer):
        del out.graph.initializer[:]
        out.graph.initializer.extend(kept)
    return out


LOW_PRECISION = {10: "float16"}  # TensorProto.FLOAT16; bfloat16 has too few ONNX Runtime CPU kernels to prove with


def low_precision(proto) -> str | None:
    """The file's low-precision float type when any of its constants is stored in it ("float16"), else None."""
    types = {t.data_type for t in proto.graph.initializer}
    types |= {a.t.data_type for n in proto.graph.node if n.op_type == "Constant" for a in n.attribute if a.name == "value"}
    return next((name for code, name in LOW_PRECISION.items() if code in types), None)


def float32_twin(proto):
    """Pattern: a graph with float16 tensors (onnxconverter-common's ``convert_float_to_float16``). Rewrite:
    the same nodes in the same order, every float16 initializer, Constant, Cast target and declared value
    type widened to float32: the computation the file describes, without its rounding. Node indices and
    value names are the file's, so a plan made on the twin writes back into the file."""
    import onnx
    from onnx import numpy_helper

    half, full = onnx.TensorProto.FLOAT16, onnx.TensorProto.FLOAT
    out = _copy(proto)
    for k, tensor in enumerate(out.graph.initializer):
        if tensor.data_type == half:
            out.graph.initializer[k].CopyFrom(numpy_helper.from_array(tensor_array(tensor).astype(np.float32), tensor.name))
    for node in out.graph.node:
        for attr in node.attribute:
            if attr.type == onnx.AttributeProto.TENSOR and attr.t.data_type == half:
                attr.t.CopyFrom(numpy_helper.from_array(tensor_array(attr.t).astype(np.float32), attr.t.name))
            if node.op_type == "Cast" and attr.name == "to" and attr.i == half:
                attr.i = full
    for info in [*out.graph.input, *out.graph.output, *out.graph.value_info]:
        if info.type.tensor_type.elem_type == half:
            info.type.tensor_type.elem_type = full
    return out


def normalize(proto, input_shape: tuple[int, ...]):
    """The file in LIT's normal form (see the module's docstring); the input proto is not changed."""
    plain = plain_fused_ops(proto)
    return unshare_constants(flatten_computed_reshapes(sequence_splits(fold_constants(static_shapes(plain))), input_shape))

"""Rewrite rules that bring any exporter's ONNX to one normal form before LIT reads it.

Exporters write the same model differently: the TorchScript-based one shares equal initializers
behind Identity nodes, the torch.export-based one computes a bias-less Conv's zero bias from the
weight's Shape and writes ``Constant(value_ints=...)``, a flatten becomes a Reshape to a shape
computed from ``Shape(x)``. Each rule below is one of those patterns: what it matches, the check
that makes the rewrite exact, the rewrite (tests/test_onnx_rewrites.py has a test beside each).
``lit.onnx.normal_form.normalize`` applies them and the rules for other tools' files
(``lit.onnx.tool_rewrites``); every command on an ONNX file starts from its result, and every proof
compares against the file as given.

- ``static_shapes``: ``Shape(x)`` (or one element of it, ``Gather(Shape(x), k)``) over dims that
  shape inference gives as numbers in the file as written (the batch stays symbolic where it is)
  becomes a Constant: the file computes that number already (a chunk's split point from the channel
  count, a head's grid size), and ``fold_constants`` then folds what is computed from it;
- ``fold_constants``: a node whose inputs are all constants is computed once (by ONNX Runtime) and
  its value becomes an initializer where a non-constant node reads it; each reader of a value shared
  through Identity nodes gets its own copy, so slicing one reader's tensor changes no other.
- ``sequence_splits``: ``SplitToSequence`` read only by ``SequenceAt`` at constant positions (the
  torch.export-based exporter's ``x.chunk(2, 1)``) is a plain ``Split`` with those outputs;
- ``flatten_computed_reshapes``: ``Reshape(x, s)`` whose output is (N, everything else) at two batch
  sizes is ``Flatten(x, 1)``, which stays right when the channels of x change.
- ``computed_sizes_as_constants``: ``Reshape(x, s)`` with ``s`` computed from the dynamic dims: ``s`` as constants,
  copied dims (0) and one -1, where that gives the same shapes at every size (an attention's ``(L, N*heads, D)``).
- ``remove_unused``: nodes and initializers nothing reads any more.
"""
from __future__ import annotations

import math

import numpy as np

from lit.onnx.access import (
    STANDARD_DOMAINS,
    OnnxGraph,
    attributes,
    reads,
    subgraphs,
    value_shapes,
    value_types,
)

# random ops would change with every fold; quantization ops are the file's number format, not scaffolding
NOT_FOLDED = {"RandomNormal", "RandomUniform", "RandomNormalLike", "RandomUniformLike", "Multinomial", "Bernoulli",
              "QuantizeLinear", "DequantizeLinear", "DynamicQuantizeLinear"}


def copy_model(proto):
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
    out = copy_model(proto)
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
    out = copy_model(proto)
    del out.graph.node[:]
    out.graph.node.extend(kept)
    out.graph.initializer.extend(numpy_helper.from_array(np.asarray(values[n]), n) for n in frontier)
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
    dims, out, removed = _declared_shapes(proto), copy_model(proto), set()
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


def flatten_computed_reshapes(proto, input_shapes: list[tuple[int, ...]]):
    """Pattern: ``Reshape(x, s)`` with ``s`` computed in the graph. Check: run at two batch sizes (one
    where the file fixes the batch), its output is (N, prod(x's other dims)) for both. Rewrite:
    ``Flatten(x, axis=1)``; the nodes that computed ``s`` go when nothing else reads them."""
    from onnx import helper

    from lit.onnx.file_inputs import file_inputs, zeros_feed
    from lit.onnx.runtime import run_values

    graph = OnnxGraph(proto)
    candidates = [k for k, node in enumerate(proto.graph.node) if node.op_type == "Reshape"
                  and len(node.input) > 1 and node.input[1] not in graph.constants]
    if not candidates:
        return proto
    dynamic = all(given.dynamic_batch for given in file_inputs(proto))
    batches = (2, 3) if dynamic else (input_shapes[0][0],)
    names = [name for k in candidates for name in (proto.graph.node[k].input[0], proto.graph.node[k].output[0])]
    try:
        runs = run_values(proto, [zeros_feed(proto, input_shapes, b) for b in batches], names)
    except Exception:  # a file ORT cannot run at this shape is refused later, with the reason
        return proto
    flattened = [k for j, k in enumerate(candidates)
                 if all(_is_flatten(run[2 * j].shape, run[2 * j + 1].shape, b) for b, run in zip(batches, runs))]
    if not flattened:
        return proto
    out = copy_model(proto)
    for k in flattened:
        node = out.graph.node[k]
        flatten = helper.make_node("Flatten", [node.input[0]], list(node.output), name=node.name, axis=1)
        flatten.metadata_props.extend(node.metadata_props)
        out.graph.node[k].CopyFrom(flatten)
    return remove_unused(out)


def computed_sizes_as_constants(proto, input_shapes: list[tuple[int, ...]]):
    """Pattern: ``Reshape(x, s)`` with ``s`` computed from the file's dynamic dims (its batch, a sequence length).
    Check: run once at every dynamic dim's planned size (at least 2) and once more with each dynamic dim (those of
    one name together) one larger: each entry of ``s`` is the same number every time (a literal), or x's own dim at
    that position every time (0: copy it), and at most one entry is neither. Rewrite: ``s`` as that constant, the
    one other entry -1: what the file computes at every size (the TorchScript exporter's attention views, its
    ``(L, N*heads, D)``), and sizes LIT's importer can follow and write anew."""
    from onnx import numpy_helper

    from lit.onnx.runtime import run_values

    graph = OnnxGraph(proto)
    candidates = [k for k, node in enumerate(proto.graph.node) if node.op_type == "Reshape" and len(node.input) > 1
                  and node.input[1] not in graph.constants and not attributes(node).get("allowzero", 0)]
    feeds = _dynamic_dim_feeds(proto, input_shapes) if candidates else []
    if len(feeds) < 2:
        return proto
    names = [name for k in candidates for name in (proto.graph.node[k].input[0], proto.graph.node[k].output[0])]
    try:
        runs = run_values(proto, feeds, names)
    except Exception:  # a file ORT cannot run at these shapes is refused later, with the reason
        return proto
    sizes: dict[int, list[int]] = {}
    for j, k in enumerate(candidates):
        found = _constant_sizes(*[(run[2 * j].shape, run[2 * j + 1].shape) for run in runs])
        if found is not None:
            sizes[k] = found
    if not sizes:
        return proto
    out = copy_model(proto)
    for k, found in sizes.items():
        node = out.graph.node[k]
        name = f"{node.output[0]}.sizes"
        out.graph.initializer.append(numpy_helper.from_array(np.array(found, np.int64), name))
        node.input[1] = name
    return remove_unused(out)


def _dynamic_dim_feeds(proto, input_shapes: list[tuple[int, ...]]) -> list[list[np.ndarray]]:
    """Zeros at every dynamic dim's planned size (at least 2), then one run per dynamic dim (a name's dims
    together) one larger; nothing for a file without dynamic dims."""
    from lit.onnx.file_inputs import file_inputs, zeros_feed

    inputs = file_inputs(proto)
    groups: dict[object, list[tuple[int, int]]] = {}
    for i, given in enumerate(inputs):
        for d, dim in enumerate(given.dims):
            if not isinstance(dim, int):
                groups.setdefault(dim if dim is not None else (i, d), []).append((i, d))
    if not groups or len(input_shapes) != len(inputs):
        return []
    base = [list(shape) for shape in input_shapes]
    for members in groups.values():
        for i, d in members:
            base[i][d] = max(2, base[i][d])
    variants = [base]
    for members in groups.values():
        grown = [list(shape) for shape in base]
        for i, d in members:
            grown[i][d] += 1
        variants.append(grown)
    return [zeros_feed(proto, [tuple(shape) for shape in shapes]) for shapes in variants]


def _constant_sizes(*runs: tuple[tuple, tuple]) -> list[int] | None:
    """The sizes (literals, 0 for a dim copied from the input, one -1) that give each run's output shape from its
    input shape; None where more than one entry is neither."""
    after, others = runs[0][1], runs[1:]
    if any(len(a) != len(after) for _, a in others):
        return None
    found: list[int] = []
    for j, size in enumerate(after):
        if all(a[j] == size for _, a in others):
            if size == 0:  # a literal 0 would copy the input's dim
                return None
            found.append(int(size))
        elif all(j < len(b) and a[j] == b[j] for b, a in runs):
            found.append(0)
        else:
            found.append(-1)
    return found if found.count(-1) <= 1 else None


def _is_flatten(before: tuple, after: tuple, batch: int) -> bool:
    return len(before) >= 2 and before[0] == batch and tuple(after) == (batch, math.prod(before[1:]))


def bypass(proto, dropped: list, renames: dict[str, str]) -> None:
    """Drop the nodes ``dropped`` from ``proto`` (in place); every node that read a value of ``renames`` reads what
    it maps to instead (followed through chains of renames)."""
    for node in dropped:
        proto.graph.node.remove(node)
    for node in proto.graph.node:
        for i, name in enumerate(node.input):
            while name in renames:
                name = renames[name]
            node.input[i] = name


def remove_unused(proto):
    """Pattern: nodes none of whose outputs is read, initializers nobody reads. Rewrite: gone (ONNX's
    standard ops have no side effects)."""
    out = copy_model(proto)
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

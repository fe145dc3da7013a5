"""The graph-access layer: every read of an ONNX graph's structure goes through here.

``OnnxGraph`` answers what the importer, the pruner, the merger and the inspector ask of a file:
its constants (initializers and Constant nodes in every attribute form), which node makes a value,
how often each value is read (subgraphs' outer-scope reads and graph outputs count), the graph
inputs, the opset. ``value_shapes`` runs ONNX shape inference at a fixed input shape. ``onnx`` is
imported where it is used (it costs a second at start-up).
"""
from __future__ import annotations

import ast
from functools import cached_property

import numpy as np

from lit.errors import LitError, first_line

STANDARD_DOMAINS = ("", "ai.onnx")


def is_float(dtype: np.dtype) -> bool:
    """A floating-point element type, bfloat16 (ml_dtypes', not a numpy floating type) included."""
    return bool(np.issubdtype(dtype, np.floating)) or np.dtype(dtype).name == "bfloat16"


def tensor_array(tensor) -> np.ndarray:
    """An ONNX tensor's values; a damaged one (data that does not fill its shape...) is bad input."""
    from onnx import numpy_helper

    try:
        return numpy_helper.to_array(tensor)
    except Exception as exc:  # onnx raises ValueError, TypeError... for damaged tensors
        raise LitError(f"tensor {tensor.name or '(unnamed)'} is damaged ({first_line(exc)})") from exc


def _sparse_array(sparse) -> np.ndarray:
    values = tensor_array(sparse.values)
    indices = tensor_array(sparse.indices).astype(np.int64)
    dense = np.zeros(int(np.prod(sparse.dims)), dtype=values.dtype)
    if indices.ndim == 2:  # (nnz, rank) coordinates
        indices = np.ravel_multi_index(tuple(indices.T), tuple(sparse.dims))
    dense[indices.reshape(-1)] = values.reshape(-1)
    return dense.reshape(tuple(sparse.dims))


def constant_array(node) -> np.ndarray | None:
    """A Constant node's value, whichever attribute holds it (None for a node that is not a readable one)."""
    for attr in node.attribute:
        if attr.name == "value":
            return tensor_array(attr.t)
        if attr.name == "sparse_value":
            return _sparse_array(attr.sparse_tensor)
        if attr.name == "value_float":
            return np.array(attr.f, dtype=np.float32)
        if attr.name == "value_floats":
            return np.array(list(attr.floats), dtype=np.float32)
        if attr.name == "value_int":
            return np.array(attr.i, dtype=np.int64)
        if attr.name == "value_ints":
            return np.array(list(attr.ints), dtype=np.int64)
        if attr.name == "value_string":
            return np.array(attr.s.decode("utf-8", "replace"), dtype=object)
        if attr.name == "value_strings":
            return np.array([s.decode("utf-8", "replace") for s in attr.strings], dtype=object)
    return None


def attributes(node) -> dict:
    from onnx import helper

    return {a.name: helper.get_attribute_value(a) for a in node.attribute}


def subgraphs(node) -> list:
    from onnx import AttributeProto

    found = [a.g for a in node.attribute if a.type == AttributeProto.GRAPH]
    return found + [g for a in node.attribute if a.type == AttributeProto.GRAPHS for g in a.graphs]


def outer_scope(node) -> list[str]:
    """Values a node's subgraphs (If, Loop, Scan) read from the graph around them."""
    found: list[str] = []
    for graph in subgraphs(node):
        local = {i.name for i in graph.input} | {t.name for t in graph.initializer}
        for inner in graph.node:
            for name in [*inner.input, *outer_scope(inner)]:
                if name and name not in local and name not in found:
                    found.append(name)
            local.update(inner.output)
    return found


def reads(node) -> list[str]:
    """Every value a node reads: its inputs and its subgraphs' outer-scope values."""
    return [n for n in [*node.input, *outer_scope(node)] if n]


class OnnxGraph:
    """Read access to a ModelProto's main graph. Built once per proto; the proto must not change under it."""

    def __init__(self, proto):
        self.proto = proto
        self.graph = proto.graph

    @cached_property
    def constants(self) -> dict[str, np.ndarray]:
        """Every initializer and Constant node output, as arrays."""
        found = {init.name: tensor_array(init) for init in self.graph.initializer}
        for node in self.graph.node:
            if node.op_type == "Constant" and node.output and node.domain in STANDARD_DOMAINS:
                value = constant_array(node)
                if value is not None:
                    found[node.output[0]] = value
        return found

    @cached_property
    def producer(self) -> dict[str, object]:
        """Value name -> the node that makes it."""
        return {name: node for node in self.graph.node for name in node.output if name}

    @cached_property
    def node_index(self) -> dict[str, int]:
        """Value name -> the index of the node that makes it."""
        return {name: k for k, node in enumerate(self.graph.node) for name in node.output if name}

    @cached_property
    def readers(self) -> dict[str, list[int]]:
        """Value name -> indices of the nodes that read it (inputs and subgraphs' outer-scope reads)."""
        found: dict[str, list[int]] = {}
        for k, node in enumerate(self.graph.node):
            for name in dict.fromkeys(reads(node)):
                found.setdefault(name, []).append(k)
        return found

    @cached_property
    def uses(self) -> dict[str, int]:
        """How often each value is read: node inputs, subgraph outer-scope reads, graph outputs."""
        counts: dict[str, int] = {}
        for node in self.graph.node:
            for name in reads(node):
                counts[name] = counts.get(name, 0) + 1
        for out in self.graph.output:
            counts[out.name] = counts.get(out.name, 0) + 1
        return counts

    @cached_property
    def opset(self) -> int:
        return next((o.version for o in self.proto.opset_import if o.domain in STANDARD_DOMAINS), 13)

    @property
    def outputs(self) -> list[str]:
        return [o.name for o in self.graph.output]

    def inputs(self) -> list:
        """The graph inputs that are not initializers (lit.onnx.file_inputs says what each one is)."""
        initial = {t.name for t in self.graph.initializer}
        return [i for i in self.graph.input if i.name not in initial]

    def float_weights(self) -> int:
        """Float entries of every initializer and Constant: the file's weights."""
        return int(sum(a.size for a in self.constants.values() if is_float(a.dtype)))

    def layer_name(self, node, index: int) -> str:
        """A readable name for a layer node: the module path the exporter recorded (torch.export-based
        exporter's name scopes, or a weight named ``<module>.weight``), else the node's own name. Unique among
        the nodes: where several share a module path (torchvision's Swin applies its qkv and proj weights with
        F.linear inside one module, beside its bias Adds), the second and later are ``<path>#2``, ``#3``...,
        the conv/linear nodes numbered first in graph order (one conv in its scope keeps the plain path), so
        inspect's rows and prune's plan never fold two layers into one name."""
        base = self._base_layer_name(node, index)
        occurrence = self._occurrences.get(index, 1)
        return base if occurrence == 1 else f"{base}#{occurrence}"

    @cached_property
    def _occurrences(self) -> dict[int, int]:
        """Node index -> which occurrence of its base name it is (1 for the first), conv/linear nodes first."""
        layers = [node.op_type in ("Conv", "ConvTranspose", "Gemm", "MatMul") for node in self.graph.node]
        order = [k for k, is_layer in enumerate(layers) if is_layer] + [k for k, is_layer in enumerate(layers)
                                                                          if not is_layer]
        seen: dict[str, int] = {}
        found = {}
        for k in order:
            base = self._base_layer_name(self.graph.node[k], k)
            seen[base] = seen.get(base, 0) + 1
            found[k] = seen[base]
        return found

    def _base_layer_name(self, node, index: int) -> str:
        for prop in node.metadata_props:
            if prop.key == "pkg.torch.onnx.name_scopes":
                try:
                    scopes = [str(s) for s in ast.literal_eval(prop.value)]
                except (ValueError, SyntaxError):  # metadata is free text: unreadable means unused
                    continue
                modules = [s for s in scopes[:-1] if s]  # the last scope is the op itself
                if modules:
                    return modules[-1]
        weight = node.input[1] if len(node.input) > 1 else ""
        if weight.endswith(".weight") and weight in self.constants:
            return weight.removesuffix(".weight")
        if node.name.startswith("/") and node.name.count("/") > 1:  # TorchScript's /model.0/conv/Conv
            return _scope_path(node.name.strip("/").split("/")[:-1])
        return node.name or weight or f"{node.op_type.lower()}_{index}"


def _scope_path(scopes: list[str]) -> str:
    """The module path TorchScript's scopes name. A scope is a child's name (``/model.0/conv/Conv``: model.0.conv),
    or extends the scope before it, both relative to the same parent (``/features/features.1/conv/conv.0/Conv``:
    features.1.conv.0)."""
    path = parent = previous = ""
    for scope in scopes:
        if not (previous and scope.startswith(previous + ".")):
            parent = path
        path, previous = f"{parent}.{scope}" if parent else scope, scope
    return path


def value_shapes(proto, input_shapes: list[tuple[int, ...]] | None = None) -> dict[str, tuple[int | None, ...]]:
    """Every value's shape (None for a dim inference leaves open), from ONNX shape inference with the inputs
    fixed to ``input_shapes`` (one per graph input, in order; or as the file declares them, a dynamic batch
    staying open)."""
    import onnx

    model = onnx.ModelProto()
    model.CopyFrom(proto)
    if input_shapes is not None:
        for graph_input, shape in zip(OnnxGraph(model).inputs(), input_shapes):
            dims = graph_input.type.tensor_type.shape.dim
            for dim, size in zip(dims, shape):
                dim.Clear()
                dim.dim_value = size
        del model.graph.value_info[:]
    inferred = onnx.shape_inference.infer_shapes(model, data_prop=input_shapes is not None)
    shapes = {}
    for info in [*inferred.graph.input, *inferred.graph.value_info, *inferred.graph.output]:
        if info.type.tensor_type.HasField("shape"):
            shapes[info.name] = tuple(d.dim_value if d.HasField("dim_value") else None
                                      for d in info.type.tensor_type.shape.dim)
    return shapes


def value_types(proto) -> dict[str, int]:
    """Every value's element type (ONNX TensorProto enum) that shape inference knows."""
    import onnx

    try:
        inferred = onnx.shape_inference.infer_shapes(proto)
    except Exception:  # inference is a help here, not a check: a file it cannot type is still a file
        inferred = proto
    infos = [*inferred.graph.input, *inferred.graph.value_info, *inferred.graph.output]
    return {i.name: i.type.tensor_type.elem_type for i in infos if i.type.tensor_type.elem_type}

"""An ONNX file's inputs: what each one is (name, declared dims, element type) and what LIT feeds it.

A file may take several inputs (a language model's token ids and attention mask) and integer ones. Every
command on a file plans at one shape per input and proves on inputs drawn here, which follow the file's own
declarations:
- a float input gets a normal draw;
- an integer input read as the indices of a Gather on a constant (an embedding's token ids, a type id) is drawn
  below the smallest such table's size, so every lookup is in range; any other integer or bool input (an
  attention mask, a flag) is drawn from {0, 1};
- the second proof run takes batch 2 where the file's batch is dynamic, so a size the pruned file computes from
  its input is checked too.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lit.onnx.access import OnnxGraph

# ops that pass an integer input's values on unchanged (as indices they keep their range)
_VALUE_KEEPING = {"Cast", "Identity", "Unsqueeze", "Squeeze", "Reshape", "Flatten", "Expand", "Slice", "Transpose",
                  "Concat", "Tile"}


@dataclass(frozen=True)
class FileInput:
    name: str
    dims: tuple[int | str | None, ...]  # a declared size, a named dynamic dim, or None (unnamed, or no shape given)
    dtype: np.dtype

    @property
    def dynamic_batch(self) -> bool:
        return bool(self.dims) and not isinstance(self.dims[0], int)

    @property
    def is_float(self) -> bool:
        return self.dtype.kind == "f"


def file_inputs(proto) -> list[FileInput]:
    """The graph inputs that are not initializers, in the file's order."""
    from onnx import helper

    graph = OnnxGraph(proto)
    found = []
    for value in graph.inputs():
        tensor = value.type.tensor_type
        dims = tuple(d.dim_value if d.HasField("dim_value") and d.dim_value > 0 else (d.dim_param or None)
                     for d in tensor.shape.dim)
        found.append(FileInput(value.name, dims, np.dtype(helper.tensor_dtype_to_np_dtype(tensor.elem_type))))
    return found


def index_bound(graph: OnnxGraph, name: str) -> int | None:
    """For an integer input: the size of the smallest constant table a Gather looks its values up in (through ops
    that keep its values), or None where no Gather reads it so."""
    nodes, constants = graph.graph.node, graph.constants
    bounds, seen, frontier = [], {name}, [name]
    while frontier:
        value = frontier.pop()
        for k in graph.readers.get(value, []):
            node = nodes[k]
            if node.op_type == "Gather" and len(node.input) > 1 and node.input[1] == value:
                data = constants.get(node.input[0])
                axis = next((a.i for a in node.attribute if a.name == "axis"), 0)
                if data is not None and data.ndim and -data.ndim <= axis < data.ndim:
                    bounds.append(int(data.shape[axis]))
            elif node.op_type in _VALUE_KEEPING and node.input and node.input[0] == value:
                for out in node.output:
                    if out and out not in seen:
                        seen.add(out)
                        frontier.append(out)
    return min(bounds) if bounds else None


def feeds(proto, shapes: list[tuple[int, ...]], seed: int = 0) -> list[list[np.ndarray]]:
    """The two proof runs (see the module docstring): per run, one array per input, in the file's order."""
    inputs = file_inputs(proto)
    batch = 2 if inputs and all(i.dynamic_batch for i in inputs) else None
    graph = OnnxGraph(proto) if any(i.dtype.kind in "iu" for i in inputs) else None
    bounds = {i.name: index_bound(graph, i.name) for i in inputs if i.dtype.kind in "iu"}  # looked up once
    generator = np.random.default_rng(seed)
    runs = []
    for shaped in (list(shapes), [(batch, *s[1:]) if batch else s for s in shapes]):
        runs.append([_draw(given, shape, bounds.get(given.name), generator) for given, shape in zip(inputs, shaped)])
    return runs


def _draw(given: FileInput, shape: tuple[int, ...], bound: int | None, generator) -> np.ndarray:
    if given.is_float:
        return generator.standard_normal(shape).astype(given.dtype)
    return generator.integers(0, bound or 2, shape).astype(given.dtype)


def zeros_feed(proto, shapes: list[tuple[int, ...]], batch: int | None = None) -> list[np.ndarray]:
    """One run of zeros (index 0 is in every table), at ``batch`` where given."""
    return [np.zeros((batch, *s[1:]) if batch else s, given.dtype) for given, s in zip(file_inputs(proto), shapes)]

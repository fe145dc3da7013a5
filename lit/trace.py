"""torch.fx tracing with shapes: the one graph the merger and the pruner both read."""
from __future__ import annotations

import torch
from torch import fx, nn
from torch.fx.passes.shape_prop import ShapeProp

from lit.errors import LitError, first_line


def require_shape(shape: tuple[int, ...] | None, source: str) -> tuple[int, ...]:
    if shape is None:
        raise LitError(f"{source} records no input shape; pass --input-shape, e.g. --input-shape 1,3,224,224")
    return shape


def example_input(shape: tuple[int, ...] | None, source: str, seed: int = 0) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    return torch.randn(*require_shape(shape, source), generator=generator)


def trace(model: nn.Module, example: torch.Tensor) -> fx.GraphModule:
    """Symbolically trace ``model`` (torch.nn layers stay leaves) and record every node's output shape."""
    try:
        graph = fx.Tracer().trace(model)
    except Exception as exc:
        raise LitError(f"cannot trace {type(model).__name__} with torch.fx ({first_line(exc)}); "
                       "data-dependent control flow or untraceable Python in forward()") from exc
    module = fx.GraphModule(model, graph)
    module.meta["source"] = model  # get_attr-only owners (a BN read through F.batch_norm) are plain Modules in gm
    try:
        with torch.no_grad():
            ShapeProp(module).propagate(example)
    except Exception as exc:
        raise LitError(f"the model does not run on an input of shape {tuple(example.shape)} "
                       f"({first_line(exc)}); pass the right --input-shape") from exc
    return module


def source_module(gm: fx.GraphModule, name: str) -> nn.Module:
    """The model's own submodule ``name`` (with its class), not GraphModule's attribute holder."""
    return gm.meta.get("source", gm).get_submodule(name)


def output_shape(node: fx.Node) -> tuple[int, ...] | None:
    meta = node.meta.get("tensor_meta")
    return tuple(meta.shape) if meta is not None and hasattr(meta, "shape") else None


def compute_nodes(module: fx.GraphModule) -> list[fx.Node]:
    """The graph's operations, as a deployment engine would count layers (Identity modules excluded)."""
    skipped = {"placeholder", "output", "get_attr"}
    found = []
    for node in module.graph.nodes:
        if node.op in skipped:
            continue
        if node.op == "call_module" and isinstance(module.get_submodule(node.target), nn.Identity):
            continue
        if node.op == "call_function" and getattr(node.target, "__name__", "") in ("getattr", "getitem", "size"):
            continue
        if node.op == "call_method" and node.target in ("size", "dim"):
            continue
        found.append(node)
    return found


def call_sites(module: fx.GraphModule) -> dict[str, list[fx.Node]]:
    sites: dict[str, list[fx.Node]] = {}
    for node in module.graph.nodes:
        if node.op == "call_module":
            sites.setdefault(node.target, []).append(node)
    return sites

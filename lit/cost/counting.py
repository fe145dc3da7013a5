"""What each layer costs, counted: MACs and activation memory per sample (from the traced shapes) and
parameters, also after a plan without building the model."""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import torch
from torch import fx, nn

from lit.graph.tracing import source_module, trace
from lit.modes import evaluating
from lit.plan.macs import count_params, layer_calls, own_params
from lit.plan.prune_plan import PrunePlan


@dataclass
class LayerCost:
    name: str
    macs: int  # multiply-accumulates per sample, over every call of the layer
    params: int  # weight + bias
    activation_bytes: int  # the layer's output at the example input (every call)
    time_ms: float | None = None  # ONNX Runtime, per run at the example input; None: not measured or no node


def layer_costs(model: nn.Module, example: torch.Tensor, gm: fx.GraphModule | None = None) -> list[LayerCost]:
    """Per conv/linear module of ``model``, in the order the network runs them (``gm``: a trace of
    ``model`` on ``example`` already at hand)."""
    if gm is None:
        with evaluating(model):
            gm = trace(model, example)
    costs: dict[str, LayerCost] = {}
    for node in gm.graph.nodes:
        calls = layer_calls(gm, node)
        for k, (owner, macs) in enumerate(calls):
            if owner is None:
                continue
            if owner not in costs:
                costs[owner] = LayerCost(owner, 0, own_params(source_module(gm, owner)), 0)
            costs[owner].macs += macs
            costs[owner].activation_bytes += _output_bytes(node) if k == len(calls) - 1 else 0
    return list(costs.values())


def _output_bytes(node: fx.Node) -> int:
    meta = node.meta.get("tensor_meta")
    if meta is None or not hasattr(meta, "shape"):
        return 0
    return math.prod(meta.shape) * torch.empty((), dtype=meta.dtype).element_size()


def planned_costs(costs: list[LayerCost], the_plan: PrunePlan) -> list[LayerCost]:
    """What each layer would cost after ``the_plan`` (exact for MACs and parameters; activations scale
    with the kept output channels), without building the pruned model."""
    after = []
    for cost in costs:
        share = the_plan.kept_cost_share(cost.name)
        kept_out = the_plan.kept_shares(cost.name)[1] if cost.name in the_plan.layers else 1.0
        after.append(LayerCost(cost.name, round(cost.macs * share), round(cost.params * share),
                               round(cost.activation_bytes * kept_out)))
    return after


def onnx_costs(proto, input_shape: tuple[int, ...] | None = None) -> tuple[list[LayerCost], int]:
    """``layer_costs`` of an ONNX model, each layer under the file's name for it (as ``lit inspect`` names it),
    and the file's weight count: counted on LIT's import of the file's normal form, the graph the ONNX prune
    plans on, at ``input_shape`` (the file's own, a dynamic batch as 1, by default)."""
    from lit.graph.channel_graph import trace_for_channels
    from lit.onnx.ops import onnx_rules
    from lit.onnx.prune_file import layer_names, open_onnx, weight_count

    opened = open_onnx(proto, input_shape)
    imported, example = opened.imported, opened.example
    with evaluating(imported.module):
        gm = trace_for_channels(imported.module, example, onnx_rules())
        costs = layer_costs(imported.module, example, gm)
    names = layer_names(opened.work, imported)
    return [replace(c, name=names.get(c.name, c.name)) for c in costs], weight_count(proto)


def model_costs(model: nn.Module, example: torch.Tensor) -> tuple[list[LayerCost], int]:
    """``layer_costs`` and the model's parameter count, with the model left as it was."""
    with evaluating(model):
        return layer_costs(model, example), count_params(model)

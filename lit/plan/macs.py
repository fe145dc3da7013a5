"""Counting: parameters, and multiply-accumulates per sample from the traced shapes, before a prune and
(exactly, without building it) after one."""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import fx, nn

from lit.formats.weighted_layers import module_layout
from lit.graph.tracing import layer_owner, node_arg, output_shape, source_model
from lit.plan.prune_plan import PrunePlan

_FUNCTIONAL_LAYOUTS = {F.linear: "linear", F.conv1d: "conv", F.conv2d: "conv", F.conv3d: "conv",
                       F.conv_transpose1d: "transposed", F.conv_transpose2d: "transposed",
                       F.conv_transpose3d: "transposed"}


def count_params(model: nn.Module) -> int:
    """Every parameter entry of ``model``."""
    return sum(p.numel() for p in model.parameters())


def own_params(module: nn.Module) -> int:
    """The parameter entries ``module`` holds itself (not its submodules')."""
    return sum(p.numel() for p in module.parameters(recurse=False))


def count_macs(gm: fx.GraphModule) -> int:
    """Multiply-accumulates of every conv/linear call for one sample, from the traced shapes (module calls
    and functional calls on a module's own weight alike)."""
    return int(sum(node_macs(gm, node) for node in gm.graph.nodes))


def node_macs(gm: fx.GraphModule, node: fx.Node) -> int:
    """The MACs of one conv/linear call for one sample (0 for every other node)."""
    return sum(macs for _, macs in layer_calls(gm, node))


def layer_calls(gm: fx.GraphModule, node: fx.Node) -> list[tuple[str | None, int]]:
    """The conv/linear layers one node applies, each with the MACs it does for one sample: a conv/linear call is
    one (its owning module; None for a weight no module owns); an nn.MultiheadAttention call is two, its q/k/v
    projections under the module's own name (as the plan names that layer) and ``<name>.out_proj``. Nothing for
    every other node."""
    if node.op == "call_module" and isinstance(gm.get_submodule(node.target), nn.MultiheadAttention):
        return _multihead_calls(node, gm.get_submodule(node.target))
    macs = _layer_call_macs(gm, node)
    return [(layer_owner(gm, node), macs)] if macs else []


def _multihead_calls(node: fx.Node, module: nn.MultiheadAttention) -> list[tuple[str, int]]:
    """q, k and v each projected at its own length, the output at the query's (positions per sample: every dim
    but the first and the features, as a Linear on the same tensor counts them); its attention products are not a
    layer's and are not counted, as nowhere else."""
    shapes = [output_shape(a) if isinstance(a, fx.Node) else None
              for a in (node_arg(node, i, n) for i, n in enumerate(("query", "key", "value")))]
    if any(s is None or len(s) < 2 for s in shapes):
        return []
    if module._qkv_same_embed_dim:
        weights = [w.shape for w in module.in_proj_weight.chunk(3)]
    else:
        weights = [module.q_proj_weight.shape, module.k_proj_weight.shape, module.v_proj_weight.shape]
    positions = [math.prod(s[1:-1]) for s in shapes]
    projected = sum(p * w[0] * w[1] for p, w in zip(positions, weights))
    out = module.out_proj.weight.shape
    return [(node.target, projected), (f"{node.target}.out_proj", positions[0] * out[0] * out[1])]


def _layer_call_macs(gm: fx.GraphModule, node: fx.Node) -> int:
    weight, layout = _layer_weight(gm, node)
    if weight is None:
        return 0
    out, inp = output_shape(node), output_shape(node.args[0]) if isinstance(node.args[0], fx.Node) else None
    if out is None or inp is None:
        return 0
    if layout == "transposed":  # every input position scatters into F/g * k outputs
        return math.prod(inp[1:]) * weight.shape[1] * math.prod(weight.shape[2:])
    if layout == "linear":
        return math.prod(out[1:]) * weight.shape[1]
    return math.prod(out[1:]) * weight.shape[1] * math.prod(weight.shape[2:])


def _layer_weight(gm: fx.GraphModule, node: fx.Node):
    if node.op == "call_module":
        module = gm.get_submodule(node.target)
        layout = module_layout(module)
        return (module.weight, layout) if layout is not None and node.args else (None, None)
    if node.op == "call_function" and node.target in _FUNCTIONAL_LAYOUTS and len(node.args) > 1:
        weight = node.args[1]
        if isinstance(weight, fx.Node) and isinstance(output_shape(weight), tuple):
            return torch.empty(output_shape(weight), device="meta"), _FUNCTIONAL_LAYOUTS[node.target]
    return None, None


def layer_macs(gm: fx.GraphModule) -> dict[str | None, int]:
    """MACs per sample of every conv/linear call, summed per owning module (None: a call no module owns)."""
    found: dict[str | None, int] = {}
    for node in gm.graph.nodes:
        for owner, macs in layer_calls(gm, node):
            found[owner] = found.get(owner, 0) + macs
    return found


def layer_params(gm: fx.GraphModule) -> dict[str, int]:
    """The parameters each module of the traced model holds itself."""
    model = source_model(gm)
    return {name: own for name, module in model.named_modules() if (own := own_params(module))}


def kept_cost(costs: dict[str | None, float], the_plan: PrunePlan) -> float:
    """What of per-module ``costs`` (MACs or parameters) a model pruned by ``the_plan`` keeps."""
    return sum(cost * the_plan.kept_cost_share(name) for name, cost in costs.items())


def plan_macs(gm: fx.GraphModule, the_plan: PrunePlan) -> int:
    """The MACs a model pruned by ``the_plan`` would have, without building it (exact: each layer's
    MACs scale with its kept inputs and outputs)."""
    return int(round(kept_cost(layer_macs(gm), the_plan)))


def plan_params(gm: fx.GraphModule, the_plan: PrunePlan) -> int:
    """The parameter count a model pruned by ``the_plan`` would have, without building it."""
    return int(round(kept_cost(layer_params(gm), the_plan)))

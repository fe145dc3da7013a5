"""BatchNorm folding (DESIGN.md, merge semantics; thesis §6.2.3 with its formulas corrected).

In eval mode BN computes ``y = gamma * (x - mean) / sqrt(var + eps) + beta``. Folded into
the layer before it: ``s = gamma / sqrt(var + eps)``, ``W' = W * s[f]``,
``b' = (b - mean) * s + beta``. A BN is folded only when the graph shows it directly
reads a Conv/ConvTranspose/Linear whose output nothing else reads; the folded BN is
replaced by nn.Identity, so the user's module tree and forward code stay as they are.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass, field

import torch
from torch import fx, nn

from lit.layers import module_layout
from lit.trace import call_sites, compute_nodes, output_shape, trace

_BATCHNORM = (nn.BatchNorm1d, nn.BatchNorm2d, nn.BatchNorm3d)


@dataclass
class MergeResult:
    model: nn.Module
    folded: list[tuple[str, str]] = field(default_factory=list)  # (layer, batchnorm)
    kept: list[tuple[str, str]] = field(default_factory=list)  # (batchnorm, why)
    layers_before: int = 0
    layers_after: int = 0


def fold_scale_shift(bn: nn.modules.batchnorm._BatchNorm) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-channel (s, t) with BN(x) = s * x + t, from eval statistics, in float64."""
    var, mean = bn.running_var.double(), bn.running_mean.double()
    gamma = bn.weight.double() if bn.weight is not None else torch.ones_like(var)
    beta = bn.bias.double() if bn.bias is not None else torch.zeros_like(var)
    scale = gamma / torch.sqrt(var + bn.eps)
    return scale, beta - mean * scale


def fold_into(layer: nn.Module, bn: nn.modules.batchnorm._BatchNorm) -> None:
    """Fold ``bn`` into ``layer`` in place (exact up to float rounding)."""
    scale, shift = fold_scale_shift(bn)
    weight = layer.weight.detach().double()
    layout = module_layout(layer)
    if layout == "transposed":  # (C, F/g, *k): output channel g*F/g + j lives at [group g rows, j]
        groups = layer.groups
        c, f_per_group = weight.shape[:2]
        view = weight.reshape(groups, c // groups, f_per_group, *weight.shape[2:])
        view = view * scale.reshape(groups, 1, f_per_group, *[1] * (weight.dim() - 2))
        weight = view.reshape(weight.shape)
    else:  # conv (F, C/g, *k) and linear (F, C)
        weight = weight * scale.reshape(-1, *[1] * (weight.dim() - 1))
    bias = layer.bias.detach().double() if layer.bias is not None else torch.zeros_like(scale)
    dtype = layer.weight.dtype
    layer.weight = nn.Parameter(weight.to(dtype), requires_grad=layer.weight.requires_grad)
    layer.bias = nn.Parameter((bias * scale + shift).to(dtype))


def _why_not_foldable(gm: fx.GraphModule, bn_node: fx.Node, sites: dict[str, list[fx.Node]]) -> str | None:
    bn = gm.get_submodule(bn_node.target)
    if bn.running_mean is None or bn.running_var is None:
        return "no running statistics (track_running_stats=False)"
    if len(sites[bn_node.target]) > 1:
        return "module is called more than once"
    source = bn_node.args[0] if bn_node.args else None
    if not isinstance(source, fx.Node) or source.op != "call_module":
        return f"input is not a layer output ({getattr(source, 'name', source)})"
    layer = gm.get_submodule(source.target)
    layout = module_layout(layer)
    if layout is None:
        return f"follows {type(layer).__name__}, not a conv or linear layer"
    if len(sites[source.target]) > 1:
        return f"{source.target} is called more than once"
    if len(source.users) != 1:
        return f"{source.target}'s output is also read elsewhere"
    shape = output_shape(source)
    if layout == "linear" and (shape is None or len(shape) != 2):
        return "Linear output is not (N, features), so BN's channel is not the Linear's feature"
    return None


def merge_batchnorm(model: nn.Module, example: torch.Tensor) -> MergeResult:
    """Return a folded deep copy of ``model`` (in eval mode); ``model`` itself is untouched."""
    merged = copy.deepcopy(model).eval()
    gm = trace(merged, example)
    sites = call_sites(gm)
    result = MergeResult(merged, layers_before=len(compute_nodes(gm)))
    for node in gm.graph.nodes:
        if node.op != "call_module" or not isinstance(gm.get_submodule(node.target), _BATCHNORM):
            continue
        why = _why_not_foldable(gm, node, sites)
        if why:
            result.kept.append((node.target, why))
            continue
        layer_name = node.args[0].target
        fold_into(merged.get_submodule(layer_name), merged.get_submodule(node.target))
        merged.set_submodule(node.target, nn.Identity())
        result.folded.append((layer_name, node.target))
    result.layers_after = len(compute_nodes(trace(merged, example)))
    return result

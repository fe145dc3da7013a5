"""BatchNorm folding (docs/design.md, "Merge"; thesis §6.2.3 with its formulas corrected).

In eval mode BN computes ``y = gamma * (x - mean) / sqrt(var + eps) + beta``. Folded into
the layer before it: ``s = gamma / sqrt(var + eps)``, ``W' = W * s[f]``,
``b' = (b - mean) * s + beta``. A BN is folded only when the graph shows it directly
reads a Conv/ConvTranspose/Linear whose output nothing else reads. A folded BN module
called as a module is replaced by nn.Identity, so the user's module tree and forward code
stay as they are; one applied by its own forward() through F.batch_norm (timm's
BatchNormAct2d, which also applies an activation) becomes an exact identity (mean 0,
var 1, gamma 1, beta 0, eps 0) and keeps the rest of its forward; the ONNX export drops it.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass, field

import torch
from torch import fx, nn

from lit.apply.outputs import max_relative_change
from lit.errors import LitBug
from lit.formats.weighted_layers import module_layout
from lit.graph.tracing import (
    batch_norm_owner,
    compute_nodes,
    layer_owner,
    output_shape,
    source_module,
    trace,
    untraced_submodules,
)
from lit.inputs import as_inputs
from lit.modes import evaluating

MERGE_TOLERANCE = 1e-4  # of the largest output; folding in float64 stays orders of magnitude below


@dataclass
class MergeResult:
    """What a merge did, whichever door (``lit.merge``): ``model`` is the merged copy, an ``nn.Module`` or, for an
    ONNX model, a ``ModelProto`` (layers then count its nodes)."""

    model: object
    folded: list[tuple[str, str]] = field(default_factory=list)  # (layer, batchnorm)
    kept: list[tuple[str, str]] = field(default_factory=list)  # (batchnorm, why)
    layers_before: int = 0
    layers_after: int = 0
    max_output_change: float = 0.0  # merged vs unmerged on the example input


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


def make_identity(bn: nn.modules.batchnorm._BatchNorm) -> None:
    """BN parameters that make F.batch_norm return its input exactly: (x - 0) / sqrt(1 + 0) * 1 + 0."""
    with torch.no_grad():
        bn.running_mean.zero_()
        bn.running_var.fill_(1.0)
        if bn.weight is not None:
            bn.weight.fill_(1.0)
        if bn.bias is not None:
            bn.bias.zero_()
    bn.eps = 0.0


def _uses(gm: fx.GraphModule) -> dict[str, int]:
    """How many graph nodes apply each layer or BatchNorm (module calls and functional forms)."""
    counts: dict[str, int] = {}
    for node in gm.graph.nodes:
        for owner in (layer_owner(gm, node), batch_norm_owner(gm, node)):
            if owner is not None:
                counts[owner] = counts.get(owner, 0) + 1
    return counts


def _reads_only_metadata(node: fx.Node) -> bool:
    """x.shape, x.ndim, x.size(): no values (timm's BatchNormAct2d checks x.ndim before the BN)."""
    return (node.op == "call_function" and node.target is getattr) or \
        (node.op == "call_method" and node.target in ("size", "dim"))


def _why_not_foldable(gm: fx.GraphModule, bn_node: fx.Node, bn_name: str, uses: dict[str, int]) -> str | None:
    bn = source_module(gm, bn_name)
    if bn.running_mean is None or bn.running_var is None:
        return "no running statistics (track_running_stats=False)"
    if uses[bn_name] > 1:
        return "module is called more than once"
    source = bn_node.args[0] if bn_node.args else None
    layer_name = layer_owner(gm, source) if isinstance(source, fx.Node) else None
    if layer_name is None:
        what = type(gm.get_submodule(source.target)).__name__ if isinstance(source, fx.Node) and \
            source.op == "call_module" else getattr(source, "name", source)
        return f"follows {what}, not a conv or linear layer"
    if uses[layer_name] > 1:
        return f"{layer_name} is called more than once"
    if len([u for u in source.users if not _reads_only_metadata(u)]) != 1:
        return f"{layer_name}'s output is also read elsewhere"
    shape = output_shape(source)
    if module_layout(source_module(gm, layer_name)) == "linear" and (shape is None or len(shape) != 2):
        return "Linear output is not (N, features), so BN's channel is not the Linear's feature"
    return None


def merge_batchnorm(model: nn.Module, example) -> MergeResult:
    """Return a folded deep copy of ``model`` (in eval mode); ``model`` itself is untouched (its mode too). Every
    BatchNorm the graph shows is folded or listed with the reason; the merged model is checked
    against the original on ``example`` (a tensor, tuple or dict: ``lit.inputs``)."""
    merged, example = copy.deepcopy(model).eval(), as_inputs(example)
    gm = trace(merged, example)
    uses = _uses(gm)
    result = MergeResult(merged, layers_before=len(compute_nodes(gm)))
    for node in gm.graph.nodes:
        bn_name = batch_norm_owner(gm, node)
        if bn_name is None:
            continue
        why = _why_not_foldable(gm, node, bn_name, uses)
        if why:
            result.kept.append((bn_name, why))
            continue
        layer_name = layer_owner(gm, node.args[0])
        bn = merged.get_submodule(bn_name)
        fold_into(merged.get_submodule(layer_name), bn)
        if node.op == "call_module":
            merged.set_submodule(bn_name, nn.Identity())
        else:
            make_identity(bn)
        result.folded.append((layer_name, bn_name))
    for leaf in untraced_submodules(gm):
        for name, module in merged.get_submodule(leaf).named_modules():
            if isinstance(module, nn.modules.batchnorm._BatchNorm):
                result.kept.append((f"{leaf}.{name}" if name else leaf, f"inside {leaf}, which could not be traced"))
    folded_bns = {bn for _, bn in result.folded}  # each folded BN's node is an identity now: the export drops it
    result.layers_after = result.layers_before - sum(batch_norm_owner(gm, n) in folded_bns for n in gm.graph.nodes)
    with torch.no_grad(), evaluating(model):
        result.max_output_change = max_relative_change(example.run(model), example.run(merged))
    if result.max_output_change > MERGE_TOLERANCE:
        raise LitBug(f"merging changed the output by {result.max_output_change:.2e} of its largest value")
    return result

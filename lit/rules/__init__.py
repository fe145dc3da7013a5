"""The op rules of the channel graph: what each op does to channel ids (docs/design.md, "Rules").

``RULES`` is the default table, every built-in rule, and read-only: no call anywhere changes it. The
walk (``lit.graph.channel_graph``) asks a table about each node; anything it has no rule for keeps its
channels. ``python -m lit.rules`` prints the default table (docs/supported_ops.md is that output).

Teaching LIT an op of your own gives you a table of your own, which you pass where you prune::

    rules = lit.register_rule(MyLayerScale, lit.rules.per_channel_module)   # one entry per channel, sliced
    rules = lit.register_rule(MyActivation, lit.rules.pointwise_module, rules)  # each channel stays where it is
    result = lit.prune(model, example, rules=rules)       # also lit.explain(..., rules=), ChannelSparsity(rules=)

Every prune is still proved by its self-check, so a wrong rule ends in an error, never in a
wrong model; ``lit.explain`` shows what the rules made of a model.
"""
from __future__ import annotations

import operator

import torch
import torch.nn.functional as F
from torch import nn

from lit.families import BATCH_NORMS, DENSE_LAYERS, INSTANCE_NORMS, LAYER_FUNCTIONS
from lit.models.attention import HeadsMultiheadAttention
from lit.rules.attention import matmul, multihead_attention_module, scaled_dot_product_attention
from lit.rules.base import Rule
from lit.rules.pointwise import (
    elementwise,
    eval_identity,
    first_operand,
    keep_norm,
    metadata,
    pad,
    pointwise_module,
    softmax_function,
    softmax_module,
    spatial,
    spatial_module,
)
from lit.rules.reshape import reshape
from lit.rules.shapes import (
    concat,
    flatten_module,
    getitem,
    movedim,
    permute,
    pixel_shuffle,
    pixel_shuffle_module,
    reduction,
    split,
    stack,
    transpose,
)
from lit.rules.table import RuleTable
from lit.rules.weighted import (
    addmm_on_own_weight,
    batch_norm_function,
    dense_module,
    group_norm,
    layer_function,
    per_channel_module,
    recurrent_module,
)

__all__ = [
    "RULES", "Rule", "RuleTable", "register_rule",
    "pointwise_module", "spatial_module", "per_channel_module", "dense_module", "keep_norm",
    "elementwise", "spatial", "first_operand", "metadata", "reshape", "keep",
]

_POINTWISE_MODULES = (
    nn.ReLU, nn.ReLU6, nn.LeakyReLU, nn.ELU, nn.SELU, nn.CELU, nn.GELU, nn.SiLU, nn.Mish, nn.Sigmoid, nn.Tanh,
    nn.Hardswish, nn.Hardsigmoid, nn.Hardtanh, nn.Softplus, nn.Identity, nn.Dropout, nn.Dropout1d, nn.Dropout2d,
    nn.Dropout3d, nn.AlphaDropout,
)
_SPATIAL_MODULES = (
    nn.MaxPool1d, nn.MaxPool2d, nn.MaxPool3d, nn.AvgPool1d, nn.AvgPool2d,
    nn.AvgPool3d, nn.AdaptiveAvgPool1d, nn.AdaptiveAvgPool2d, nn.AdaptiveAvgPool3d, nn.AdaptiveMaxPool1d,
    nn.AdaptiveMaxPool2d, nn.AdaptiveMaxPool3d, nn.Upsample, nn.UpsamplingNearest2d, nn.UpsamplingBilinear2d,
    nn.ZeroPad1d, nn.ZeroPad2d, nn.ZeroPad3d, nn.ConstantPad1d, nn.ConstantPad2d, nn.ConstantPad3d,
    nn.ReflectionPad1d, nn.ReflectionPad2d, nn.ReplicationPad1d, nn.ReplicationPad2d, nn.ReplicationPad3d,
)
_PER_CHANNEL_MODULES = (*BATCH_NORMS, *INSTANCE_NORMS, nn.PReLU)
_POINTWISE_FUNCTIONS = (
    F.relu, F.relu_, F.relu6, F.leaky_relu, F.elu, F.selu, F.celu, F.gelu, F.silu, F.mish, F.hardswish,
    F.hardsigmoid, F.hardtanh, F.softplus, F.sigmoid, F.tanh, torch.relu, torch.relu_, torch.sigmoid, torch.tanh,
    torch.abs, torch.neg, torch.exp, torch.clamp, torch.clip, F.dropout, F.dropout1d, F.dropout2d, F.dropout3d,
    operator.neg, operator.add, operator.sub, operator.mul, operator.truediv, operator.iadd, operator.isub,
    operator.imul, torch.add, torch.sub, torch.mul, torch.div, torch.maximum, torch.minimum, torch.pow, operator.pow,
    torch.where, torch.isnan, torch.isinf, torch.logical_not,
)
_SPATIAL_FUNCTIONS = (
    F.max_pool1d, F.max_pool2d, F.max_pool3d, F.avg_pool1d, F.avg_pool2d, F.avg_pool3d,
    F.adaptive_avg_pool1d, F.adaptive_avg_pool2d, F.adaptive_avg_pool3d, F.adaptive_max_pool1d,
    F.adaptive_max_pool2d, F.adaptive_max_pool3d, F.interpolate, F.upsample,
    torch.max_pool1d, torch.max_pool2d, torch.max_pool3d, torch.avg_pool1d, torch.adaptive_avg_pool1d,
    torch.adaptive_max_pool1d,
)


def _builtin_table() -> RuleTable:
    table = RuleTable()
    entries: list[tuple[object, Rule]] = [
        *[(cls, pointwise_module) for cls in _POINTWISE_MODULES],
        *[(cls, spatial_module) for cls in _SPATIAL_MODULES],
        *[(cls, per_channel_module) for cls in _PER_CHANNEL_MODULES],
        *[(cls, dense_module) for cls in DENSE_LAYERS],
        (nn.Softmax, softmax_module), (nn.LogSoftmax, softmax_module), (nn.Flatten, flatten_module),
        (nn.PixelShuffle, pixel_shuffle_module), (nn.PixelUnshuffle, pixel_shuffle_module),
        (nn.LayerNorm, keep_norm), (nn.GroupNorm, group_norm), (nn.LSTM, recurrent_module), (nn.GRU, recurrent_module),
        (nn.MultiheadAttention, multihead_attention_module), (HeadsMultiheadAttention, multihead_attention_module),
        *[(fn, elementwise) for fn in _POINTWISE_FUNCTIONS],
        *[(fn, spatial) for fn in _SPATIAL_FUNCTIONS],
        (getattr, metadata), (operator.getitem, getitem), (F.pad, pad),
        (F.softmax, softmax_function), (F.log_softmax, softmax_function), (torch.softmax, softmax_function),
        (F.pixel_shuffle, pixel_shuffle), (F.pixel_unshuffle, pixel_shuffle),  # torch.pixel_shuffle is the same
        (torch.cat, concat), (torch.stack, stack), (torch.concat, concat), (torch.concatenate, concat),
        *[(fn, split) for fn in (torch.split, torch.chunk, torch.unbind, torch.tensor_split)],
        *[(fn, reshape) for fn in (torch.flatten, torch.reshape, torch.squeeze, torch.unsqueeze)],
        (torch.permute, permute), (torch.transpose, transpose), (torch.swapaxes, transpose), (torch.movedim, movedim),
        (torch.mean, reduction), (torch.sum, reduction), (torch.amax, reduction),
        (operator.matmul, matmul), (torch.matmul, matmul), (torch.bmm, matmul),
        (F.scaled_dot_product_attention, scaled_dot_product_attention),
        (F.batch_norm, batch_norm_function), (torch.addmm, addmm_on_own_weight),
        *[(fn, layer_function) for fn in LAYER_FUNCTIONS],
        (F.layer_norm, keep_norm), (F.group_norm, group_norm), (F.normalize, keep_norm),
        # library functions torch.fx keeps as calls (torch.fx.wrap), by qualified name: LIT does not import them
        ("torchvision.ops.stochastic_depth.stochastic_depth", eval_identity),
    ]
    methods: list[tuple[tuple[str, ...], Rule]] = [
        (("relu", "relu_", "sigmoid", "sigmoid_", "tanh", "tanh_", "abs", "neg", "exp", "clamp", "clamp_", "clip",
          "add", "sub", "mul", "div", "add_", "sub_", "mul_", "div_", "maximum", "minimum", "pow"), elementwise),
        (("contiguous", "clone", "detach", "float", "to", "type_as"), first_operand),
        (("size", "dim", "numel", "type", "get_device"), metadata),
        (("flatten", "view", "reshape", "squeeze", "unsqueeze"), reshape),
        (("mean", "sum", "amax"), reduction),
        (("split", "chunk", "unbind", "tensor_split"), split),
        (("permute",), permute), (("transpose", "swapaxes"), transpose), (("movedim",), movedim),
        (("softmax", "log_softmax"), softmax_function), (("matmul", "bmm"), matmul),
    ]
    for op, rule in entries:
        table.register(op, rule)
    for names, rule in methods:
        for name in names:
            table.register(f".{name}", rule)
    return table


RULES = _builtin_table().freeze()


def register_rule(op, rule: Rule, table: RuleTable | None = None) -> RuleTable:
    """A new rule table: ``table`` (default ``RULES``) with ``op`` handled by ``rule``; neither table given nor
    the default changes. ``op`` is an ``nn.Module`` subclass (kept whole by the tracer), a function, a
    qualified function name, or ``".method"``; ``rule`` is one of ``lit.rules``' rules or a function
    ``(builder, node) -> Channels | None`` (see docs/design.md). Pass the table as ``rules=``."""
    extended = (table or RULES).copy()
    extended.register(op, rule)
    extended.user_ops = (*extended.user_ops, getattr(op, "__qualname__", str(op)))
    return extended


def registered_rules_hint(table: RuleTable | None) -> str:
    """What a failed proof should say when the user's rules took part."""
    if table is None or not table.user_ops:
        return ""
    return f" (rules added with lit.register_rule may be wrong: {', '.join(table.user_ops[:3])})"


def keep(b, node):
    """Keep every channel in and out: what LIT does with an op it has no rule for, stated explicitly."""
    return b.keep(node, f"{node.name}: kept by its registered rule")

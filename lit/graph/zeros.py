"""Channels that are zero for every input: dead at their producer (issue 26).

A conv or linear filter whose weights and bias are all zero, or a BatchNorm whose weight and bias are
zero (what network slimming leaves), makes its channel exactly zero whatever the input; ops with
f(0) = 0 per channel (ReLU, SiLU, GELU, pooling, upsampling, ...) keep it zero, a sum is zero where
every operand is, a concatenation or chunk moves the zeros with their channels. A reader's weights on
such a channel multiply zero: the criterion (``lit.plan.backtrace.Usage``) counts them as zero, so the
channel is unused under the default criterion too. Anything not in these tables proves nothing: no
channel is called zero that is not zero for every input.

A module of any other class may say so itself: a method ``maps_zero_to_zero(shape) -> bool`` that is True
only when, for inputs of ``shape``, every channel that is zero everywhere comes out zero everywhere (the
ONNX importer's per-element and spatial ops answer it by running ONNX Runtime on zeros).
"""
from __future__ import annotations

import math
import operator

import numpy as np
import torch
import torch.nn.functional as F
from torch import fx, nn

from lit.families import BATCH_NORMS, CONVS
from lit.graph.tracing import layer_owner, node_arg, output_shape, source_module

_ZERO_TO_ZERO_MODULES = (
    nn.ReLU, nn.ReLU6, nn.LeakyReLU, nn.ELU, nn.SELU, nn.CELU, nn.GELU, nn.SiLU, nn.Mish, nn.Tanh, nn.Hardswish,
    nn.Hardtanh, nn.PReLU, nn.Softshrink, nn.Hardshrink, nn.Tanhshrink, nn.Identity, nn.Dropout, nn.Dropout1d,
    nn.Dropout2d, nn.Dropout3d, nn.MaxPool1d, nn.MaxPool2d, nn.MaxPool3d, nn.AvgPool1d, nn.AvgPool2d,
    nn.AvgPool3d, nn.AdaptiveAvgPool1d, nn.AdaptiveAvgPool2d, nn.AdaptiveAvgPool3d, nn.AdaptiveMaxPool1d,
    nn.AdaptiveMaxPool2d, nn.AdaptiveMaxPool3d, nn.Upsample, nn.UpsamplingNearest2d, nn.UpsamplingBilinear2d,
    nn.ZeroPad1d, nn.ZeroPad2d, nn.ZeroPad3d,
)
_ZERO_TO_ZERO_FUNCTIONS = (
    F.relu, F.relu_, F.relu6, F.leaky_relu, F.elu, F.selu, F.celu, F.gelu, F.silu, F.mish, F.hardswish, F.tanh,
    F.hardtanh, torch.relu, torch.relu_, torch.tanh, torch.abs, torch.neg, operator.neg, F.dropout, F.dropout1d,
    F.dropout2d, F.dropout3d, F.max_pool1d, F.max_pool2d, F.max_pool3d, F.avg_pool1d, F.avg_pool2d, F.avg_pool3d,
    F.adaptive_avg_pool1d, F.adaptive_avg_pool2d, F.adaptive_avg_pool3d, F.adaptive_max_pool1d,
    F.adaptive_max_pool2d, F.adaptive_max_pool3d, F.interpolate,
)
_ZERO_TO_ZERO_METHODS = ("relu", "relu_", "tanh", "abs", "neg", "contiguous", "clone", "detach", "float", "to",
                         "type_as")
_SPLIT_METHODS = ("split", "chunk", "tensor_split")
_SPLIT_FUNCTIONS = (torch.split, torch.chunk, torch.tensor_split)
_PRODUCTS = (operator.mul, operator.imul, torch.mul)  # of two tensors: zero where either factor is
_SUMS = (operator.add, operator.sub, operator.iadd, operator.isub, torch.add, torch.sub)
_SCALINGS = (operator.mul, operator.imul, operator.truediv, torch.mul, torch.div)


def zero_channels(gm: fx.GraphModule) -> dict[fx.Node, np.ndarray]:
    """Node -> a bool per channel (dim 1): True where the channel is zero for every input. Only nodes with
    at least one such channel are listed."""
    zeros: dict[fx.Node, np.ndarray] = {}
    parts: dict[fx.Node, list[np.ndarray]] = {}
    for node in gm.graph.nodes:
        shape = output_shape(node)
        if node.op == "call_method" and node.target in _SPLIT_METHODS or node.op == "call_function" \
                and node.target in _SPLIT_FUNCTIONS:
            parts[node] = _parts(node, zeros)
            continue
        if node.op == "call_function" and node.target is operator.getitem and node.args[0] in parts:
            pieces, index = parts[node.args[0]], node.args[1]
            mask = pieces[index] if isinstance(index, int) and -len(pieces) <= index < len(pieces) else None
        elif shape is None or len(shape) < 2:
            continue
        else:
            mask = _mask(gm, node, zeros, shape[1])
        if mask is not None and mask.any():
            zeros[node] = mask
    return zeros


def _input_mask(zeros: dict, arg, width: int) -> np.ndarray:
    mask = zeros.get(arg) if isinstance(arg, fx.Node) else None
    return mask if mask is not None and len(mask) == width else np.zeros(width, dtype=bool)


def _mask(gm: fx.GraphModule, node: fx.Node, zeros: dict, width: int) -> np.ndarray | None:
    x = node.args[0] if node.args else None
    if _flattens_from_channels(gm, node) and isinstance(x, fx.Node) and output_shape(x):
        before = output_shape(x)
        return np.repeat(_input_mask(zeros, x, before[1]), math.prod(before[2:]))
    if node.op == "call_module":
        module = source_module(gm, node.target)
        linear_on_features = type(module) is nn.Linear and len(output_shape(node)) == 2
        if type(module) in CONVS or linear_on_features:
            return _zero_filters(module.weight, module.bias)
        if type(module) in BATCH_NORMS and not module.training:
            return _batch_norm_zeros(module, _input_mask(zeros, x, width))
        if type(module) in _ZERO_TO_ZERO_MODULES and (not isinstance(module, nn.Hardtanh)
                                                      or module.min_val <= 0 <= module.max_val):
            return _input_mask(zeros, x, width)
        if _declares_zero_to_zero(module, x):
            return _input_mask(zeros, x, width)
        return None
    if node.op == "call_method" and node.target in _ZERO_TO_ZERO_METHODS or _reduces_within_channels(node):
        return _input_mask(zeros, x, width)
    if node.op != "call_function":
        return None
    if node.target in _ZERO_TO_ZERO_FUNCTIONS:
        return _input_mask(zeros, x, width)
    if node.target in _SUMS:
        operands = node.args[:2]
        if all(isinstance(a, fx.Node) and output_shape(a) == output_shape(node) for a in operands):
            return np.logical_and(*[_input_mask(zeros, a, width) for a in operands])
        return None
    if node.target in _SCALINGS and isinstance(x, fx.Node) and isinstance(node.args[1], (int, float)):
        return _input_mask(zeros, x, width)
    if node.target in _PRODUCTS and all(isinstance(a, fx.Node) for a in node.args[:2]):
        return _product_zeros(node, zeros, width)
    if node.target in (torch.cat, torch.concat) and node_arg(node, 1, "dim", 0) in (1, -len(output_shape(node)) + 1):
        tensors = node_arg(node, 0, "tensors")
        widths = [output_shape(t)[1] if isinstance(t, fx.Node) and output_shape(t) else None for t in tensors]
        if None in widths or sum(widths) != width:
            return None
        return np.concatenate([_input_mask(zeros, t, w) for t, w in zip(tensors, widths)])
    return None


_REDUCTIONS = (torch.mean, torch.sum, torch.amax, torch.amin)


def _product_zeros(node: fx.Node, zeros: dict, width: int) -> np.ndarray | None:
    """x * y (SiLU's x * sigmoid(x), a squeeze-excitation gate of shape (N, C, 1, 1)): a channel is zero where
    either factor's is, each factor having the output's channels (or broadcasting one value over them). The
    factors are finite, as the model's own outputs must be: 0 * inf is the one case this does not cover."""
    masks = []
    for factor in node.args[:2]:
        shape = output_shape(factor)
        if shape is None or len(shape) != len(output_shape(node)) or shape[1] not in (width, 1):
            return None
        masks.append(_input_mask(zeros, factor, width) if shape[1] == width else np.zeros(width, dtype=bool))
    return np.logical_or(*masks)


def _reduces_within_channels(node: fx.Node) -> bool:
    """``x.mean((2, 3))``, ``torch.amax(x, -1, keepdim=True)``: a mean, sum, max or min over dims after the
    channels keeps each channel to itself, and a zero channel's reduction is zero."""
    is_reduction = (node.op == "call_method" and node.target in ("mean", "sum", "amax", "amin")) or \
        (node.op == "call_function" and node.target in _REDUCTIONS)
    x = node.args[0] if node.args else None
    shape = output_shape(x) if is_reduction and isinstance(x, fx.Node) else None
    dims = node_arg(node, 1, "dim", None)
    if shape is None or dims is None:
        return False
    dims = (dims,) if isinstance(dims, int) else tuple(dims)
    return bool(dims) and all(isinstance(d, int) and d % len(shape) >= 2 for d in dims)


def _declares_zero_to_zero(module: nn.Module, x) -> bool:
    """The module's own ``maps_zero_to_zero(shape)`` (see the module docstring), for its one input."""
    probe = getattr(module, "maps_zero_to_zero", None)
    shape = output_shape(x) if isinstance(x, fx.Node) else None
    if not callable(probe) or shape is None:
        return False
    try:
        return bool(probe(tuple(shape)))
    except Exception:  # a user's method that fails proves nothing
        return False


def _flattens_from_channels(gm: fx.GraphModule, node: fx.Node) -> bool:
    """x.flatten(1), torch.flatten(x, 1), nn.Flatten(): channel c becomes a block of positions."""
    if node.op == "call_module":
        module = source_module(gm, node.target)
        return type(module) is nn.Flatten and module.start_dim == 1 and module.end_dim == -1
    is_flatten = (node.op == "call_method" and node.target == "flatten") or \
        (node.op == "call_function" and node.target is torch.flatten)
    return is_flatten and node_arg(node, 1, "start_dim", 0) == 1 and node_arg(node, 2, "end_dim", -1) == -1


def _parts(node: fx.Node, zeros: dict) -> list[np.ndarray]:
    """The masks of a split's parts (along dim 1; along any other dim every part keeps the whole mask)."""
    pieces = node.meta.get("tensor_meta")
    x, dim = node.args[0], node_arg(node, 2, "dim", 0)
    shape = output_shape(x) if isinstance(x, fx.Node) else None
    if not isinstance(pieces, (list, tuple)) or shape is None or not isinstance(dim, int):
        return []
    mask = _input_mask(zeros, x, shape[1])
    if dim % len(shape) != 1:
        return [mask] * len(pieces)
    bounds = np.cumsum([0] + [p.shape[1] for p in pieces])
    return [mask[a:b] for a, b in zip(bounds[:-1], bounds[1:])]


def _zero_filters(weight: torch.Tensor, bias: torch.Tensor | None) -> np.ndarray:
    flat = weight.detach().reshape(weight.shape[0], -1)
    mask = (flat == 0).all(dim=1)
    if bias is not None:
        mask &= bias.detach() == 0
    return mask.cpu().numpy()


def _batch_norm_zeros(module: nn.modules.batchnorm._BatchNorm, input_zero: np.ndarray) -> np.ndarray | None:
    """Eval-mode BatchNorm: y = (x - mean) / sqrt(var + eps) * w + b. Zero for every x where w = b = 0;
    where x is zero, zero when the constant it gives, b - mean * w / sqrt(var + eps), is."""
    if module.running_mean is None or module.running_var is None:
        return None
    weight = module.weight.detach() if module.weight is not None else torch.ones_like(module.running_mean)
    bias = module.bias.detach() if module.bias is not None else torch.zeros_like(module.running_mean)
    scaled_away = ((weight == 0) & (bias == 0)).cpu().numpy()
    constant = bias - module.running_mean * weight / torch.sqrt(module.running_var + module.eps)
    return scaled_away | (input_zero & (constant == 0).cpu().numpy())


def zero_reader_inputs(gm: fx.GraphModule) -> dict[str, np.ndarray]:
    """Conv/linear module -> a bool per input channel: True where every call of it reads a channel that is
    zero for every input. Modules with no such channel are not listed."""
    zeros = zero_channels(gm)
    masks: dict[str, list[np.ndarray | None]] = {}
    for node in gm.graph.nodes:
        name = layer_owner(gm, node)
        if name is not None:
            x = node.args[0] if node.args else None
            shape = output_shape(x) if isinstance(x, fx.Node) else None
            masks.setdefault(name, []).append(_input_mask(zeros, x, shape[1]) if shape and len(shape) >= 2 else None)
    found = {}
    for name, calls in masks.items():
        if all(mask is not None and len(mask) == len(calls[0]) for mask in calls):
            mask = np.logical_and.reduce(calls)
            if mask.any():
                found[name] = mask
    return found

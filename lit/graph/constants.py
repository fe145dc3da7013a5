"""Channels that are constant for every input: dead at their producer (issues 26, 36).

A conv or linear filter whose weights are all zero makes its channel equal to its bias whatever the input; a
BatchNorm with weight zero makes it its bias (what network slimming leaves). Ops that compute each channel from
itself alone (activations, pooling, upsampling, a BatchNorm, ...) map a constant channel to a constant, found by
running the op itself on a tensor holding the constants (so a zero-padding op or an average pool counting its
padding, which make a constant non-constant at the borders, are seen as such); a sum of constants is a
constant, a product is zero where either factor is, a concatenation or chunk moves the constants with their
channels. Anything not in these tables proves nothing: no channel is called constant that is not constant for
every input.

A channel that is constant zero is unused: a reader's weights on it multiply zero, so the criterion
(``lit.plan.backtrace.Usage``) counts them as zero. A constant non-zero channel is unused too where every
reader can fold it exactly into its own bias (``reader_constants``): a conv or linear layer that adds
``weight[:, c] * value`` at every output position, which a conv does only when it pads with something other
than zeros or not at all (zero padding makes the constant's contribution smaller at the borders).

A module of any other class may say it computes each channel from that channel alone: a method
``acts_per_channel(shape) -> bool`` that is True only when, for inputs of ``shape``, it does (the ONNX
importer's per-element and spatial ops, which run in ONNX Runtime).
"""
from __future__ import annotations

import math
import operator
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import fx, nn

from lit.families import BATCH_NORMS, CONVS, LAYER_FUNCTIONS
from lit.graph.tracing import layer_owner, node_arg, output_shape, source_module

_PER_CHANNEL_MODULES = (
    nn.ReLU, nn.ReLU6, nn.LeakyReLU, nn.ELU, nn.SELU, nn.CELU, nn.GELU, nn.SiLU, nn.Mish, nn.Tanh, nn.Hardswish,
    nn.Hardtanh, nn.PReLU, nn.Softshrink, nn.Hardshrink, nn.Tanhshrink, nn.Sigmoid, nn.Hardsigmoid, nn.Identity,
    nn.Dropout, nn.Dropout1d, nn.Dropout2d, nn.Dropout3d, nn.MaxPool1d, nn.MaxPool2d, nn.MaxPool3d, nn.AvgPool1d,
    nn.AvgPool2d, nn.AvgPool3d, nn.AdaptiveAvgPool1d, nn.AdaptiveAvgPool2d, nn.AdaptiveAvgPool3d,
    nn.AdaptiveMaxPool1d, nn.AdaptiveMaxPool2d, nn.AdaptiveMaxPool3d, nn.Upsample, nn.UpsamplingNearest2d,
    nn.UpsamplingBilinear2d, nn.ZeroPad1d, nn.ZeroPad2d, nn.ZeroPad3d, *BATCH_NORMS,
)
_PER_CHANNEL_FUNCTIONS = (
    F.relu, F.relu_, F.relu6, F.leaky_relu, F.elu, F.selu, F.celu, F.gelu, F.silu, F.mish, F.hardswish, F.tanh,
    F.hardtanh, F.sigmoid, F.hardsigmoid, torch.relu, torch.relu_, torch.tanh, torch.sigmoid, torch.abs, torch.neg,
    operator.neg, F.dropout, F.dropout1d, F.dropout2d, F.dropout3d, F.max_pool1d, F.max_pool2d, F.max_pool3d,
    F.avg_pool1d, F.avg_pool2d, F.avg_pool3d, F.adaptive_avg_pool1d, F.adaptive_avg_pool2d, F.adaptive_avg_pool3d,
    F.adaptive_max_pool1d, F.adaptive_max_pool2d, F.adaptive_max_pool3d, F.interpolate,
)
_PER_CHANNEL_METHODS = ("relu", "relu_", "tanh", "sigmoid", "abs", "neg", "contiguous", "clone", "detach", "float",
                        "to")
_NOT_ZERO_AT_ZERO = (nn.Sigmoid, nn.Hardsigmoid, *BATCH_NORMS, F.sigmoid, F.hardsigmoid, torch.sigmoid, "sigmoid")
_SPLIT_METHODS = ("split", "chunk", "tensor_split")
_SPLIT_FUNCTIONS = (torch.split, torch.chunk, torch.tensor_split)
_PRODUCTS = (operator.mul, operator.imul, torch.mul)  # of two tensors: zero where either factor is
_SUMS = (operator.add, operator.sub, operator.iadd, operator.isub, torch.add, torch.sub)
_SCALINGS = (operator.mul, operator.imul, operator.truediv, torch.mul, torch.div)
_REDUCTIONS = (torch.mean, torch.sum, torch.amax, torch.amin)

NOT_CONSTANT = np.nan  # a channel's entry where it is not constant


def constant_channels(gm: fx.GraphModule) -> dict[fx.Node, np.ndarray]:
    """Node -> per channel (dim 1) the value it has for every input, NaN where it is not constant. Only nodes
    with at least one constant channel are listed."""
    found: dict[fx.Node, np.ndarray] = {}
    parts: dict[fx.Node, list[np.ndarray]] = {}
    for node in gm.graph.nodes:
        shape = output_shape(node)
        if node.op == "call_method" and node.target in _SPLIT_METHODS or node.op == "call_function" \
                and node.target in _SPLIT_FUNCTIONS:
            parts[node] = _parts(node, found)
            continue
        if node.op == "call_function" and node.target is operator.getitem and node.args[0] in parts:
            pieces, index = parts[node.args[0]], node.args[1]
            values = pieces[index] if isinstance(index, int) and -len(pieces) <= index < len(pieces) else None
        elif shape is None or len(shape) < 2:
            continue
        else:
            values = _values(gm, node, found, shape[1])
        if values is not None and not np.isnan(values).all():
            found[node] = values
    return found


def zero_channels(gm: fx.GraphModule) -> dict[fx.Node, np.ndarray]:
    """Node -> a bool per channel (dim 1): True where the channel is zero for every input. Only nodes with
    at least one such channel are listed."""
    return {node: values == 0 for node, values in constant_channels(gm).items() if (values == 0).any()}


def _unknown(width: int) -> np.ndarray:
    return np.full(width, NOT_CONSTANT)


def _input_values(found: dict, arg, width: int) -> np.ndarray:
    values = found.get(arg) if isinstance(arg, fx.Node) else None
    return values if values is not None and len(values) == width else _unknown(width)


def _values(gm: fx.GraphModule, node: fx.Node, found: dict, width: int) -> np.ndarray | None:
    x = node.args[0] if node.args else None
    if _flattens_from_channels(gm, node) and isinstance(x, fx.Node) and output_shape(x):
        before = output_shape(x)
        return np.repeat(_input_values(found, x, before[1]), math.prod(before[2:]))
    if node.op == "call_module":
        module = source_module(gm, node.target)
        linear_on_features = type(module) is nn.Linear and len(output_shape(node)) == 2
        if type(module) in CONVS or linear_on_features:
            return _filter_constants(module.weight, module.bias)
        if type(module) in BATCH_NORMS and module.training:
            return None
        if type(module) in BATCH_NORMS and module.weight is not None:  # weight 0: its bias, whatever comes in
            scaled_away = np.where((module.weight.detach() == 0).cpu().numpy(), module.bias.detach().cpu().numpy()
                                   if module.bias is not None else 0.0, NOT_CONSTANT)
            evaluated = _evaluated(node, module, found, width)
            return np.where(np.isnan(scaled_away), _unknown(width) if evaluated is None else evaluated, scaled_away)
        if type(module) in _PER_CHANNEL_MODULES:
            return _per_channel(node, module, found, width, type(module) not in _NOT_ZERO_AT_ZERO and (
                not isinstance(module, nn.Hardtanh) or module.min_val <= 0 <= module.max_val))
        if _declares_per_channel(module, x):
            return _evaluated(node, module, found, width)
        return None
    if node.op == "call_method" and node.target == "type_as" and isinstance(x, fx.Node) and \
            (x.meta.get("tensor_meta") is not None and node.meta["tensor_meta"].dtype == x.meta["tensor_meta"].dtype):
        return _input_values(found, x, width)
    if node.op == "call_method" and node.target in _PER_CHANNEL_METHODS or _reduces_within_channels(node):
        return _per_channel(node, None, found, width, node.target not in _NOT_ZERO_AT_ZERO)
    if node.op != "call_function":
        return None
    if node.target in _PER_CHANNEL_FUNCTIONS:
        return _per_channel(node, None, found, width, node.target not in _NOT_ZERO_AT_ZERO)
    if node.target in _SUMS:
        operands = node.args[:2]
        if all(isinstance(a, fx.Node) and output_shape(a) == output_shape(node) for a in operands):
            return _evaluated(node, None, found, width)
        return None
    if node.target in _SCALINGS and isinstance(x, fx.Node) and isinstance(node.args[1], (int, float)):
        return _evaluated(node, None, found, width)
    if node.target in _PRODUCTS and all(isinstance(a, fx.Node) for a in node.args[:2]):
        return _product_constants(node, found, width)
    if node.target in (torch.cat, torch.concat) and node_arg(node, 1, "dim", 0) in (1, -len(output_shape(node)) + 1):
        tensors = node_arg(node, 0, "tensors")
        widths = [output_shape(t)[1] if isinstance(t, fx.Node) and output_shape(t) else None for t in tensors]
        if None in widths or sum(widths) != width:
            return None
        return np.concatenate([_input_values(found, t, w) for t, w in zip(tensors, widths)])
    return None


def _per_channel(node: fx.Node, module: nn.Module | None, found: dict, width: int, zero_at_zero: bool):
    """An op of the tables above: its constants evaluated (``_evaluated``); where it cannot be run on its own
    (an argument computed in the graph, a size say), an op with f(0) = 0 still keeps its input's zero channels,
    and where they are its only constants, nothing is run."""
    x = node.args[0] if node.args else None
    inputs = _input_values(found, x, width) if isinstance(x, fx.Node) else None
    zeros = None if inputs is None else np.where(inputs == 0, 0.0, NOT_CONSTANT)
    others = [a for a in (*node.args[1:], *node.kwargs.values()) if isinstance(a, fx.Node)]
    if zero_at_zero and inputs is not None and not others and np.isnan(inputs[inputs != 0]).all():
        return zeros  # zeros only (a dead channel): nothing to run
    values = _evaluated(node, module, found, width)
    return zeros if values is None and zero_at_zero else values


def _filled(values: np.ndarray, shape: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor:
    """A tensor of ``shape`` whose channel c holds ``values[c]`` everywhere (0 where it is not constant)."""
    per_channel = torch.from_numpy(np.nan_to_num(values, nan=0.0)).to(dtype)
    return per_channel.reshape(1, -1, *([1] * (len(shape) - 2))).expand(shape).contiguous()


def _evaluated(node: fx.Node, module: nn.Module | None, found: dict, width: int) -> np.ndarray | None:
    """The constants of an op that computes each output channel from the same input channel alone (every tensor
    operand of the output's shape): the op run on tensors holding its operands' constants, each output channel
    constant where it reads constants and comes out equal at every position. Nothing is run where no operand
    has a constant channel (the common case costs nothing)."""
    operands = [a for a in (*node.args, *node.kwargs.values()) if isinstance(a, fx.Node)]
    values = {a: _input_values(found, a, width) for a in operands}
    if not operands or all(np.isnan(v).all() for v in values.values()):
        return None
    metas = {a: a.meta.get("tensor_meta") for a in operands}
    if any(m is None or not hasattr(m, "shape") or not m.dtype.is_floating_point or len(m.shape) < 2
           or m.shape[1] != width for m in metas.values()):
        return None
    filled = {a: _filled(values[a], tuple(metas[a].shape), metas[a].dtype) for a in operands}
    args = fx.node.map_arg(node.args, lambda a: filled[a])
    kwargs = fx.node.map_arg(node.kwargs, lambda a: filled[a])
    try:
        with torch.no_grad():
            if module is not None:
                out = module(*args, **kwargs)
            elif node.op == "call_method":
                out = getattr(args[0], node.target)(*args[1:], **kwargs)
            else:
                out = node.target(*args, **kwargs)
    except Exception:  # an op that cannot run on its own here proves nothing
        return None
    if not isinstance(out, torch.Tensor) or out.dim() < 2 or out.shape[1] != width or not out.is_floating_point():
        return None
    flat = out.detach().transpose(0, 1).reshape(width, -1).double()
    constant = (flat == flat[:, :1]).all(dim=1).numpy() & torch.isfinite(flat[:, 0]).numpy()
    read = np.logical_and.reduce([~np.isnan(v) for v in values.values()])
    return np.where(constant & read, flat[:, 0].numpy(), NOT_CONSTANT)


def _product_constants(node: fx.Node, found: dict, width: int) -> np.ndarray | None:
    """x * y (SiLU's x * sigmoid(x), a squeeze-excitation gate of shape (N, C, 1, 1)): zero where either factor
    is, the product of the two constants where both are, each factor having the output's channels (or
    broadcasting one value over them). The factors are finite, as the model's own outputs must be: 0 * inf is
    the one case this does not cover."""
    factors = []
    for factor in node.args[:2]:
        shape = output_shape(factor)
        if shape is None or len(shape) != len(output_shape(node)) or shape[1] not in (width, 1):
            return None
        factors.append(_input_values(found, factor, width) if shape[1] == width else _unknown(width))
    a, b = factors
    same_shapes = output_shape(node.args[0]) == output_shape(node.args[1]) == output_shape(node)
    both = _evaluated(node, None, found, width) if same_shapes and not np.isnan(a + b).all() else None
    product = both if both is not None else _unknown(width)
    return np.where((a == 0) | (b == 0), 0.0, product)


def _reduces_within_channels(node: fx.Node) -> bool:
    """``x.mean((2, 3))``, ``torch.amax(x, -1, keepdim=True)``: a mean, sum, max or min over dims after the
    channels keeps each channel to itself, and a constant channel's reduction is a constant."""
    is_reduction = (node.op == "call_method" and node.target in ("mean", "sum", "amax", "amin")) or \
        (node.op == "call_function" and node.target in _REDUCTIONS)
    x = node.args[0] if node.args else None
    shape = output_shape(x) if is_reduction and isinstance(x, fx.Node) else None
    dims = node_arg(node, 1, "dim", None)
    if shape is None or dims is None:
        return False
    dims = (dims,) if isinstance(dims, int) else tuple(dims)
    return bool(dims) and all(isinstance(d, int) and d % len(shape) >= 2 for d in dims)


def _declares_per_channel(module: nn.Module, x) -> bool:
    """The module's own ``acts_per_channel(shape)`` (see the module docstring), for its one input."""
    probe = getattr(module, "acts_per_channel", None)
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


def _parts(node: fx.Node, found: dict) -> list[np.ndarray]:
    """The constants of a split's parts (along dim 1; along any other dim every part keeps them all)."""
    pieces = node.meta.get("tensor_meta")
    x, dim = node.args[0], node_arg(node, 2, "dim", 0)
    shape = output_shape(x) if isinstance(x, fx.Node) else None
    if not isinstance(pieces, (list, tuple)) or shape is None or len(shape) < 2 or not isinstance(dim, int):
        return []  # a split of a 1-D tensor (a packed bias) has no channels
    values = _input_values(found, x, shape[1])
    if dim % len(shape) != 1:
        return [values] * len(pieces)
    bounds = np.cumsum([0] + [p.shape[1] for p in pieces])
    return [values[a:b] for a, b in zip(bounds[:-1], bounds[1:])]


def _filter_constants(weight: torch.Tensor, bias: torch.Tensor | None) -> np.ndarray:
    """A filter of zero weights outputs its bias (0 without one) at every position; any other, no constant."""
    zero_rows = (weight.detach().reshape(weight.shape[0], -1) == 0).all(dim=1).cpu().numpy()
    value = bias.detach().double().cpu().numpy() if bias is not None else np.zeros(len(zero_rows))
    return np.where(zero_rows, value, NOT_CONSTANT)


@dataclass(frozen=True)
class ReaderConstants:
    """What one conv/linear layer reads that is constant: per input position its value (NaN: not constant),
    and why a non-zero constant cannot be folded into its bias (None: it can, exactly)."""

    values: np.ndarray
    fold_refused: str | None

    @property
    def unused(self) -> np.ndarray:
        """The input positions the layer's weights may be counted as zero on: zeros, and foldable constants."""
        return (self.values == 0) | (~np.isnan(self.values) if self.fold_refused is None else False)


def reader_constants(gm: fx.GraphModule) -> dict[str, ReaderConstants]:
    """Conv/linear module -> what its input holds that is constant for every input (every call of it reading the
    same constants), and whether it can fold them into its bias. Modules reading no constant are not listed."""
    found = constant_channels(gm)
    calls: dict[str, list[tuple[np.ndarray | None, str | None]]] = {}
    for node in gm.graph.nodes:
        name = layer_owner(gm, node)
        if name is not None:
            x = node.args[0] if node.args else None
            shape = output_shape(x) if isinstance(x, fx.Node) else None
            values = _input_values(found, x, shape[1]) if shape and len(shape) >= 2 else None
            calls.setdefault(name, []).append((values, _fold_refused(gm, node, name)))
    readers = {}
    for name, seen in calls.items():
        first = seen[0][0]
        if any(values is None or len(values) != len(first) for values, _ in seen):
            continue
        agreed = np.where(np.logical_and.reduce([values == first for values, _ in seen]), first, NOT_CONSTANT)
        if not np.isnan(agreed).all():
            refusals = [why for _, why in seen if why]
            readers[name] = ReaderConstants(agreed, refusals[0] if refusals else None)
    return readers


def _fold_refused(gm: fx.GraphModule, node: fx.Node, name: str) -> str | None:
    """Why this call of layer ``name`` cannot fold a constant input channel into its bias exactly (None: it can:
    a conv or linear layer's own forward, or F.conv*/F.linear given the layer's bias, without zero padding)."""
    module = source_module(gm, name)
    if node.op == "call_module":
        if type(module) not in (*CONVS, nn.Linear):  # a transposed conv's borders read fewer inputs; a subclass's
            return f"{name} is a {type(module).__name__}: LIT folds constants into a Conv or Linear's bias only"
        padded = type(module) in CONVS and module.padding_mode == "zeros" and any(module._reversed_padding_repeated_twice)
    else:
        if LAYER_FUNCTIONS.get(node.target) is not type(module) or node_arg(node, 2, "bias") is None:
            return f"{name} is called without its bias"
        padding = node_arg(node, 4, "padding", 0)
        padded = node.target is not F.linear and padding != "valid" and (
            padding == "same" and any(k > 1 for k in module.kernel_size) or
            isinstance(padding, int) and padding > 0 or isinstance(padding, (tuple, list)) and any(padding))
    if padded:
        return f"{name} pads with zeros, so a constant input is not constant at its borders"
    return None


def add_constant_inputs(module: nn.Module, positions: list[int], values: list[float]) -> None:
    """A conv (any groups) or linear layer reading constant ``values`` on input channels ``positions`` at every
    position it reads (no zero padding: lit.graph.constants checked): each filter of the channel's group adds
    its weights on that channel, summed over the kernel, times the value."""
    weight = module.weight.detach().double()
    groups = getattr(module, "groups", 1)
    per_in, per_out = weight.shape[1], weight.shape[0] // groups
    summed = weight.reshape(weight.shape[0], per_in, -1).sum(-1)  # (F, C/g)
    delta = torch.zeros(weight.shape[0], dtype=torch.float64)
    for c, value in zip(positions, values):
        rows = slice(c // per_in * per_out, (c // per_in + 1) * per_out)
        delta[rows] += summed[rows, c % per_in] * value
    with torch.no_grad():
        if module.bias is None:
            module.bias = nn.Parameter(delta.to(module.weight.dtype), requires_grad=module.weight.requires_grad)
        else:
            module.bias.add_(delta.to(module.bias.dtype))

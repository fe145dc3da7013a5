"""The op rules of the channel graph: what each op does to channel ids. One entry per op.

A rule takes the graph builder and an fx node and returns the ``Channels`` of the node's
output (or None: no channels, e.g. ``x.shape``). Every rule accounts for *every* tensor
operand of its op: an operand it does not tie or map is frozen (``Builder.keep``). The
tables at the bottom are the whole vocabulary; ``supported_ops_markdown()`` prints them for
the README. Anything not in a table is kept.
"""
from __future__ import annotations

import math
import operator
from typing import Callable

import torch
import torch.nn.functional as F
from torch import fx, nn

from lit.graph import Builder, Channels
from lit.layers import module_layout
from lit.trace import batch_norm_owner, layer_owner, node_arg

Rule = Callable[[Builder, fx.Node], "Channels | None"]


def _norm(dim: int, rank: int) -> int:
    return dim % rank


# -- pointwise and elementwise ------------------------------------------------------------------

def metadata(b: Builder, node: fx.Node) -> Channels | None:
    """x.shape, x.size(2), x.dim(): read no channel values."""
    return None


def elementwise(b: Builder, node: fx.Node) -> Channels | None:
    """Elementwise ops (add, mul, clamp...): operands carrying the output's channels are tied position by position.

    Output channel c depends on channel c of each operand: ties every operand that carries the
    output's channels on the same (broadcast-aligned) dimension. An operand that broadcasts across
    channels keeps its own channels; a per-channel operand without ids (a constant of shape (C,1,1))
    is not sliced, so the output keeps its channels."""
    out = b.shape(node)
    if out is None or len(out) < 2:
        return b.keep(node, f"{node.name}: elementwise op without a channel dimension")
    result: Channels | None = None
    carriers = []
    for arg in b.tensor_operands(node):
        shape, chans = b.shape(arg), b.chans.get(arg)
        if chans is not None and shape is not None:
            position = chans.dim + len(out) - len(shape)
            if shape[chans.dim] == out[position] and (result is None or position == result.dim):
                if result is None:
                    result = Channels(chans.ids, position)
                else:
                    b.graph.tie(result.ids, chans.ids)
                continue
        carriers.append(arg)
    if result is None:
        return b.keep(node, f"{node.name}: no operand carries the output's channels")
    for arg in carriers:  # broadcast operands: their own channels are used in a way we do not slice
        shape, chans = b.shape(arg), b.chans.get(arg)
        if chans is not None:
            b.graph.freeze(chans.ids, f"{node.name}: operand does not carry the output's channels")
        position = None if shape is None else result.dim - (len(out) - len(shape))
        if out[result.dim] > 1 and (shape is None or (position is not None and position >= 0 and shape[position] != 1)):
            b.graph.freeze(result.ids, f"{node.name}: a per-channel operand LIT does not slice")
    return result


def first_operand(b: Builder, node: fx.Node) -> Channels | None:
    """Casts and copies: the first operand's channels (x.to(y), x.type_as(y) read only y's dtype)."""
    x = node.args[0] if node.args else None
    x_shape, out = b.shape(x), b.shape(node)
    if x in b.chans and x_shape and out and out == x_shape:
        return b.chans[x]
    return b.keep(node, f"{node.name}: changes the channel layout")


def spatial(b: Builder, node: fx.Node) -> Channels | None:
    """Pooling, upsampling, padding over the dims after the channels (N, C, ...): channels stay."""
    x = node.args[0] if node.args else None
    chans, shape, out = b.chans.get(x), b.shape(x), b.shape(node)
    if chans is None or chans.dim != 1 or shape is None or out is None or len(out) < 3 or out[:2] != shape[:2]:
        return b.keep(node, f"{node.name}: over the channel dimension")
    if len(b.tensor_operands(node)) != 1:
        return b.keep(node, f"{node.name}: tensor arguments")
    return chans


def pad(b: Builder, node: fx.Node) -> Channels | None:
    """F.pad over spatial dims only: as spatial; padding the channels: keep."""
    amounts = node_arg(node, 1, "pad")
    shape = b.shape(node.args[0]) if node.args else None
    if not isinstance(amounts, (list, tuple)) or shape is None or len(amounts) > 2 * (len(shape) - 2):
        return b.keep(node, f"{node.name}: padding over channels")
    return spatial(b, node)


def _along_channels(dim, chans: Channels | None, shape) -> bool:
    """Whether an op along ``dim`` mixes channels (None: PyTorch's implicit dim, often the channels)."""
    return not isinstance(dim, int) or chans is None or shape is None or _norm(dim, len(shape)) == chans.dim


def softmax_function(b: Builder, node: fx.Node) -> Channels | None:
    """softmax along another dim: elementwise for channels; along the channels: keep."""
    x = node.args[0] if node.args else None
    if _along_channels(node_arg(node, 1, "dim"), b.chans.get(x), b.shape(x)):
        return b.keep(node, f"{node.name}: softmax over channels")
    return elementwise(b, node)


def eval_identity(b: Builder, node: fx.Node) -> Channels | None:
    """Eval-mode identities (stochastic_depth with training=False): x itself."""
    if node_arg(node, 3, "training", True) is not False:
        return b.keep(node, f"{node.name}: active in training mode")
    x = node.args[0] if node.args else None
    return b.chans[x] if x in b.chans else b.keep(node, f"{node.name}: unusual arguments")


# -- modules ------------------------------------------------------------------------------------

def _one_tensor_call(b: Builder, node: fx.Node) -> bool:
    return len(node.args) == 1 and not node.kwargs and node.args[0] in b.chans


def pointwise_module(b: Builder, node: fx.Node) -> Channels | None:
    """Activations, dropout, identity: each channel stays where it is."""
    if not _one_tensor_call(b, node):
        return b.keep(node, f"{node.target}: called with unusual arguments")
    return elementwise(b, node)


def spatial_module(b: Builder, node: fx.Node) -> Channels | None:
    """Pooling, upsampling, padding over the dims after the channels: each channel stays where it is."""
    if not _one_tensor_call(b, node):
        return b.keep(node, f"{node.target}: called with unusual arguments")
    return spatial(b, node)


def softmax_module(b: Builder, node: fx.Node) -> Channels | None:
    """Softmax along another dim passes channels; along the channels: keep."""
    module = b.module(node.target)
    x = node.args[0] if node.args else None
    if not _one_tensor_call(b, node) or _along_channels(module.dim, b.chans.get(x), b.shape(x)):
        return b.keep(node, f"{node.target}: {type(module).__name__} over channels")
    return elementwise(b, node)


def _per_channel(b: Builder, node: fx.Node, owner: str, x: fx.Node) -> Channels | None:
    """BatchNorm, InstanceNorm, PReLU: one parameter entry per channel (dim 1), sliced with the channel."""
    module = b.module(owner)
    chans = b.chans.get(x)
    if isinstance(module, nn.PReLU) and module.num_parameters == 1 and chans is not None:
        return chans
    count = module.num_parameters if isinstance(module, nn.PReLU) else module.num_features
    if chans is None or chans.dim != 1 or len(chans.ids) != count or b.shape(node) != b.shape(x):
        return b.keep(node, f"{owner}: channel count differs from its input")
    b.record(owner, "per_channel", chans.ids, chans.ids)
    return chans


def per_channel_module(b: Builder, node: fx.Node) -> Channels | None:
    """BatchNorm, InstanceNorm, PReLU: sliced with the channels they scale."""
    if not _one_tensor_call(b, node):
        return b.keep(node, f"{node.target}: called with unusual arguments")
    return _per_channel(b, node, node.target, node.args[0])


def _dense(b: Builder, node: fx.Node, name: str, x: fx.Node) -> Channels | None:
    """Conv/ConvTranspose/Linear ``name`` reading ``x``: a new space of filters. An input whose channel
    ids are not on the dimension the layer reads is kept (its own ids frozen): the filters still prune."""
    module = b.module(name)
    chans, shape = b.chans.get(x), b.shape(x)
    layout, groups = module_layout(module), getattr(module, "groups", 1)
    if shape is None or len(shape) < 2:
        return b.keep(node, f"{name}: input without channels")
    if layout == "linear":
        dim, width_in, width = len(shape) - 1, module.in_features, module.out_features
    else:
        dim, width_in, width = 1, module.in_channels, module.out_channels
    if chans is None or chans.dim != dim or len(chans.ids) != width_in:
        if chans is not None:
            b.graph.freeze(chans.ids, f"{name}: reads a dimension that does not hold these channels")
        chans = Channels(b.graph.fresh(width_in), dim)
        b.graph.freeze(chans.ids, f"{name}: input channels of unknown origin")
    if groups == 1:
        out_ids = b.graph.spaces.get(name) or b.graph.fresh(width)
        b.graph.spaces[name] = out_ids
        b.record(name, "dense", chans.ids, out_ids, dim)
        return Channels(out_ids, dim)
    if layout == "conv" and groups == module.in_channels == module.out_channels:
        b.record(name, "depthwise", chans.ids, chans.ids)
        return chans
    if layout != "conv":
        return b.keep(node, f"{name}: grouped transposed convolution (groups={groups})")
    # grouped: pruned within each group, every group keeping the same width (in and out)
    out_ids = b.graph.spaces.get(name) or b.graph.fresh(width)
    b.graph.spaces[name] = out_ids
    b.record(name, "grouped", chans.ids, out_ids)
    for ids in (chans.ids, out_ids):
        size = len(ids) // groups
        b.graph.equal.append([ids[g * size:(g + 1) * size] for g in range(groups)])
    return Channels(out_ids, 1)


def dense_module(b: Builder, node: fx.Node) -> Channels | None:
    """Conv, ConvTranspose, Linear: read channels (columns), make a new prunable space (filters); depthwise
    ties in and out, grouped prunes per group with equal widths."""
    if not _one_tensor_call(b, node):
        return b.keep(node, f"{node.target}: called with unusual arguments")
    return _dense(b, node, node.target, node.args[0])


# -- functional forms on a module's own parameters -----------------------------------------------

def batch_norm_function(b: Builder, node: fx.Node) -> Channels | None:
    """F.batch_norm on one BatchNorm's own tensors (timm's BatchNormAct2d): sliced like the module."""
    owner = batch_norm_owner(b.gm, node)
    if owner is None or not node.args:
        return b.keep(node, f"{node.name}: batch_norm on tensors that are not one BatchNorm's own")
    return _claimed(b, node, owner, _per_channel(b, node, owner, node.args[0]))


def layer_function(b: Builder, node: fx.Node) -> Channels | None:
    """F.linear / F.conv*d on one layer's own weight (timm's Linear, Conv2dSame): as the module; computed weights: keep."""
    owner = layer_owner(b.gm, node)
    if owner is None or (node.target is not F.linear and nodenode_arg(node, 6, "groups", 1) != b.module(owner).groups):
        return b.keep(node, f"{node.name}: a weight that is not one layer's own")
    return _claimed(b, node, owner, _dense(b, node, owner, node.args[0]))


def _claimed(b: Builder, node: fx.Node, owner: str, chans: Channels | None) -> Channels | None:
    """The parameters ``node`` read are accounted for, where its owner became a sliceable layer."""
    if owner in b.graph.layers:
        b.param_readers.add(node)
    return chans


# -- moving and cutting the channel dimension ----------------------------------------------------

def _moved(b: Builder, node: fx.Node, what: str, make_order) -> Channels | None:
    """The channels of a dim permutation: ``make_order(rank)`` gives the new order of the input dims
    (None when the arguments are not plain ints)."""
    x = node.args[0] if node.args else None
    chans, shape = b.chans.get(x), b.shape(x)
    order = make_order(len(shape)) if chans is not None and shape is not None else None
    if order is None:
        return b.keep(node, f"{node.name}: {what} not understood")
    return Channels(chans.ids, order.index(chans.dim))


def permute(b: Builder, node: fx.Node) -> Channels | None:
    """permute: the channels move to their new dimension."""
    dims = node.args[1:] if node.op == "call_method" else node_arg(node, 1, "dims")
    if dims and len(dims) == 1 and isinstance(dims[0], (list, tuple)):
        dims = dims[0]
    ints = bool(dims) and all(isinstance(d, int) for d in dims)
    return _moved(b, node, "permute", lambda rank: [_norm(d, rank) for d in dims] if ints else None)


def transpose(b: Builder, node: fx.Node) -> Channels | None:
    """transpose/swapaxes: the channels move with their dimension."""
    d0, d1 = node_arg(node, 1, "dim0"), node_arg(node, 2, "dim1")

    def order(rank):
        if not isinstance(d0, int) or not isinstance(d1, int):
            return None
        swapped = list(range(rank))
        swapped[_norm(d0, rank)], swapped[_norm(d1, rank)] = _norm(d1, rank), _norm(d0, rank)
        return swapped
    return _moved(b, node, "transpose", order)


def movedim(b: Builder, node: fx.Node) -> Channels | None:
    """movedim: the channels move with their dimension."""
    source, dest = node_arg(node, 1, "source"), node_arg(node, 2, "destination")

    def order(rank):
        if not isinstance(source, int) or not isinstance(dest, int):
            return None
        moved = list(range(rank))
        moved.insert(_norm(dest, rank), moved.pop(_norm(source, rank)))
        return moved
    return _moved(b, node, "movedim", order)


def _reshaped_ids(before: tuple, after: tuple, chans: Channels) -> tuple[list[int], int] | None:
    """Where a row-major reshape puts the channels: the output dim that holds a contiguous block of
    input dims containing the channel dim (same outer size before it), and each of its positions' id.
    The batch dim is never part of the block, so the answer holds for every batch size."""
    d = chans.dim
    for out_dim in range(1, len(after)):
        outer = math.prod(after[:out_dim])
        for start in range(1, d + 1):
            if math.prod(before[:start]) != outer:
                continue
            for end in range(d + 1, len(before) + 1):
                if math.prod(before[start:end]) == after[out_dim]:
                    inner = math.prod(before[d + 1:end])
                    ids = [chans.ids[(i // inner) % before[d]] for i in range(after[out_dim])]
                    return ids, out_dim
    return None


def reshape(b: Builder, node: fx.Node) -> Channels | None:
    """view/reshape/flatten/(un)squeeze: channels land where row-major order puts them; a literal channel count: keep.

    A flatten of (N, C, H, W) into (N, C*H*W) maps channel c to its H*W positions (a Linear after it
    prunes whole channels). A literal size for that dimension would stop fitting once channels go."""
    x = node.args[0] if node.args else None
    chans, before, after = b.chans.get(x), b.shape(x), b.shape(node)
    if chans is None or before is None or after is None or len(after) < 1:
        return b.keep(node, f"{node.name}: reshape not understood")
    mapped = _reshaped_ids(before, after, chans)
    if mapped is None:
        return b.keep(node, f"{node.name}: reshape over channels")
    ids, out_dim = mapped
    sizes = _literal_sizes(node)
    if sizes is not None and out_dim < len(sizes) and isinstance(sizes[out_dim], int) and sizes[out_dim] != -1 \
            and len(chans.ids) > 1:
        return b.keep(node, f"{node.name}: reshape to a literal channel count")
    return Channels(ids, out_dim)


def _literal_sizes(node: fx.Node):
    """The target sizes of view/reshape as written (ints are literals, nodes computed), else None."""
    name = node.target if node.op == "call_method" else getattr(node.target, "__name__", "")
    if name not in ("view", "reshape"):
        return None
    sizes = node.args[1:] if node.op == "call_method" else node.args[1:2]
    if len(sizes) == 1 and isinstance(sizes[0], (list, tuple)):
        sizes = sizes[0]
    return list(sizes) if not isinstance(sizes, fx.Node) else None


def reduction(b: Builder, node: fx.Node) -> Channels | None:
    """mean/sum/amax over other dims: channels stay apart; over the channels or the batch: keep."""
    x = node.args[0] if node.args else None
    dims = node_arg(node, 1, "dim")
    chans, shape_in, shape_out = b.chans.get(x), b.shape(x), b.shape(node)
    if chans is None or dims is None or shape_in is None or shape_out is None or len(b.tensor_operands(node)) != 1:
        return b.keep(node, f"{node.name}: reduction over channels")
    dims = [dims] if isinstance(dims, int) else list(dims)
    if not all(isinstance(d, int) for d in dims):
        return b.keep(node, f"{node.name}: reduction over channels")
    dims = [_norm(d, len(shape_in)) for d in dims]
    if chans.dim in dims or 0 in dims:
        return b.keep(node, f"{node.name}: reduction over channels")
    keepdim = len(shape_out) == len(shape_in)
    return Channels(chans.ids, chans.dim if keepdim else chans.dim - sum(d < chans.dim for d in dims))


def concat(b: Builder, node: fx.Node) -> Channels | None:
    """cat along the channels concatenates the id lists (U-Net skips); along another dim it ties the parts."""
    tensors = node_arg(node, 0, "tensors")
    dim = node_arg(node, 1, "dim", 0)
    out = b.shape(node)
    if (not isinstance(tensors, (list, tuple)) or not isinstance(dim, int) or out is None or len(out) < 2
            or any(t not in b.chans or len(b.shape(t) or ()) != len(out) for t in tensors)):
        return b.keep(node, f"{node.name}: concatenation not understood")
    parts = [b.chans[t] for t in tensors]
    channel_dim = parts[0].dim
    if any(p.dim != channel_dim for p in parts):
        return b.keep(node, f"{node.name}: concatenation of tensors with channels on different dims")
    if _norm(dim, len(out)) == channel_dim:
        return Channels([i for part in parts for i in part.ids], channel_dim)
    for part in parts[1:]:  # along another dim, channel c of every part lands in channel c
        if len(part.ids) != len(parts[0].ids):
            return b.keep(node, f"{node.name}: concatenation not understood")
        b.graph.tie(parts[0].ids, part.ids)
    return parts[0]


def split(b: Builder, node: fx.Node) -> Channels | None:
    """split/chunk/unbind/tensor_split along another dim: every part carries the channels; along them: keep.

    Along the channels, the sizes are numbers in the user's forward() that must keep fitting."""
    x = node.args[0] if node.args else None
    chans, shape = b.chans.get(x), b.shape(x)
    name = node.target if node.op == "call_method" else node.target.__name__
    dim = node_arg(node, 1 if name == "unbind" else 2, "dim", 0)
    pieces = node.meta.get("tensor_meta")
    if chans is None or shape is None or not isinstance(dim, int) or not isinstance(pieces, (list, tuple)):
        b.keep(node, f"{node.name}: {name} not understood")
        return None
    dim = _norm(dim, len(shape))
    if dim == chans.dim:
        b.graph.freeze(chans.ids, f"{node.name}: {name} along channels (its sizes are fixed in forward())")
        b.parts[node] = [None] * len(pieces)
        return None
    if name == "unbind":
        b.parts[node] = [Channels(chans.ids, chans.dim - (dim < chans.dim))] * len(pieces)
    else:
        b.parts[node] = [chans] * len(pieces)
    return None


def getitem(b: Builder, node: fx.Node) -> Channels | None:
    """x[...]: a part of a split, or basic indexing that leaves the channel dim whole; slicing the channels: keep.

    Dims that an int removes or None adds move the channels; the channel dim's own bounds are fixed
    numbers in forward()."""
    source, index = node.args[0], node.args[1]
    if source in b.parts:
        parts = b.parts[source]
        part = parts[index] if isinstance(index, int) and -len(parts) <= index < len(parts) else None
        return part if part is not None else b.new(node, f"{node.name}: part of a split along channels")
    chans, shape = b.chans.get(source), b.shape(source)
    if chans is None or shape is None:
        return b.keep(node, f"{node.name}: indexing not understood")
    items = list(index) if isinstance(index, tuple) else [index]
    if any(isinstance(i, fx.Node) or not isinstance(i, (int, slice, type(None), type(Ellipsis))) for i in items) \
            or any(isinstance(i, slice) and any(isinstance(v, fx.Node) for v in (i.start, i.stop, i.step))
                   for i in items):
        return b.keep(node, f"{node.name}: indexing with tensors or computed bounds")
    if items.count(Ellipsis) > 1:
        return b.keep(node, f"{node.name}: indexing not understood")
    if Ellipsis in items:
        at = items.index(Ellipsis)
        consumed = sum(i is not None for i in items if i is not Ellipsis)
        items[at:at + 1] = [slice(None)] * (len(shape) - consumed)
    in_dim, out_dim = 0, 0
    for item in items:
        if item is None:
            out_dim += 1
            continue
        if in_dim == chans.dim:
            if isinstance(item, slice) and item == slice(None) and out_dim >= 1:
                return Channels(chans.ids, out_dim)
            return b.keep(node, f"{node.name}: indexing the channel dimension (fixed bounds in forward())")
        in_dim += 1
        out_dim += isinstance(item, slice)
    if in_dim <= chans.dim and out_dim + (chans.dim - in_dim) >= 1:  # after every index: untouched
        return Channels(chans.ids, out_dim + (chans.dim - in_dim))
    return b.keep(node, f"{node.name}: indexing not understood")


def flatten_module(b: Builder, node: fx.Node) -> Channels | None:
    """nn.Flatten: as reshape."""
    if not _one_tensor_call(b, node):
        return b.keep(node, f"{node.target}: called with unusual arguments")
    return reshape(b, node)


def untraced_module(b: Builder, node: fx.Node) -> Channels | None:
    """A submodule torch.fx could not trace: run whole, its inputs and outputs kept."""
    why = b.gm.meta["untraced"][node.target]
    return b.keep(node, f"{node.target}: {type(b.module(node.target)).__name__} could not be traced ({why})")


def keep_norm(b: Builder, node: fx.Node) -> Channels | None:
    """LayerNorm, GroupNorm, normalize: keep (a zero channel still changes the others' mean and variance).

    Removing a channel from their input changes their output, so the channels they normalize are kept
    (the output has the input's layout)."""
    x = node.args[0] if node.args else None
    chans = b.keep(node, f"{node.name}: normalizes across channels")
    if x in b.chans and b.shape(x) == b.shape(node):
        return b.chans[x]  # frozen by keep(); the output keeps the input's layout
    return chans


# -- the tables ---------------------------------------------------------------------------------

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
_PER_CHANNEL_MODULES = (nn.BatchNorm1d, nn.BatchNorm2d, nn.BatchNorm3d, nn.SyncBatchNorm, nn.InstanceNorm1d,
                        nn.InstanceNorm2d, nn.InstanceNorm3d, nn.PReLU)
_DENSE_MODULES = (nn.Conv1d, nn.Conv2d, nn.Conv3d, nn.ConvTranspose1d, nn.ConvTranspose2d, nn.ConvTranspose3d,
                  nn.Linear)

MODULE_RULES: dict[type, Rule] = {
    **{cls: pointwise_module for cls in _POINTWISE_MODULES},
    **{cls: spatial_module for cls in _SPATIAL_MODULES},
    **{cls: per_channel_module for cls in _PER_CHANNEL_MODULES},
    **{cls: dense_module for cls in _DENSE_MODULES},
    nn.Softmax: softmax_module, nn.LogSoftmax: softmax_module,
    nn.Flatten: flatten_module,
    nn.LayerNorm: keep_norm, nn.GroupNorm: keep_norm,
}

_POINTWISE_FUNCTIONS = (
    F.relu, F.relu_, F.relu6, F.leaky_relu, F.elu, F.selu, F.celu, F.gelu, F.silu, F.mish, F.hardswish,
    F.hardsigmoid, F.hardtanh, F.softplus, F.sigmoid, F.tanh, torch.relu, torch.relu_, torch.sigmoid, torch.tanh,
    torch.abs, torch.neg, torch.exp, torch.clamp, torch.clip, F.dropout, F.dropout1d, F.dropout2d, F.dropout3d,
    operator.neg, operator.add, operator.sub, operator.mul, operator.truediv, operator.iadd, operator.isub,
    operator.imul, torch.add, torch.sub, torch.mul, torch.div, torch.maximum, torch.minimum,
)
_SPATIAL_FUNCTIONS = (
    F.max_pool1d, F.max_pool2d, F.max_pool3d, F.avg_pool1d, F.avg_pool2d, F.avg_pool3d,
    F.adaptive_avg_pool1d, F.adaptive_avg_pool2d, F.adaptive_avg_pool3d, F.adaptive_max_pool1d,
    F.adaptive_max_pool2d, F.adaptive_max_pool3d, F.interpolate, F.upsample,
)

FUNCTION_RULES: dict[Callable, Rule] = {
    **{fn: elementwise for fn in _POINTWISE_FUNCTIONS},
    **{fn: spatial for fn in _SPATIAL_FUNCTIONS},
    getattr: metadata, operator.getitem: getitem,
    F.pad: pad,
    F.softmax: softmax_function, F.log_softmax: softmax_function, torch.softmax: softmax_function,
    torch.cat: concat, torch.concat: concat, torch.concatenate: concat,
    torch.split: split, torch.chunk: split, torch.unbind: split, torch.tensor_split: split,
    torch.flatten: reshape, torch.reshape: reshape, torch.squeeze: reshape, torch.unsqueeze: reshape,
    torch.permute: permute, torch.transpose: transpose, torch.swapaxes: transpose, torch.movedim: movedim,
    torch.mean: reduction, torch.sum: reduction, torch.amax: reduction,
    F.batch_norm: batch_norm_function, F.linear: layer_function,
    F.conv1d: layer_function, F.conv2d: layer_function, F.conv3d: layer_function,
    F.layer_norm: keep_norm, F.group_norm: keep_norm, F.normalize: keep_norm,
}

# library functions torch.fx keeps as calls (torch.fx.wrap), looked up by qualified name: LIT does not
# import the library
NAMED_FUNCTION_RULES: dict[str, Rule] = {
    "torchvision.ops.stochastic_depth.stochastic_depth": eval_identity,
}

METHOD_RULES: dict[str, Rule] = {
    **{name: elementwise for name in (
        "relu", "relu_", "sigmoid", "sigmoid_", "tanh", "tanh_", "abs", "neg", "exp", "clamp", "clamp_", "clip",
        "add", "sub", "mul", "div", "add_", "sub_", "mul_", "div_", "maximum", "minimum")},
    **{name: first_operand for name in ("contiguous", "clone", "detach", "float", "to", "type_as")},
    **{name: metadata for name in ("size", "dim", "numel", "type", "get_device")},
    **{name: reshape for name in ("flatten", "view", "reshape", "squeeze", "unsqueeze")},
    **{name: reduction for name in ("mean", "sum", "amax")},
    **{name: split for name in ("split", "chunk", "unbind", "tensor_split")},
    "permute": permute, "transpose": transpose, "swapaxes": transpose, "movedim": movedim,
    "softmax": softmax_function, "log_softmax": softmax_function,
}


def _exact_type(module: nn.Module) -> type | None:
    """Only torch.nn's own classes have rules: a subclass may compute anything in its forward()."""
    return type(module) if type(module).__module__.startswith("torch.nn.modules") else None


def rule_for(b: Builder, node: fx.Node) -> tuple[Rule | None, str]:
    if node.op == "call_module":
        module = b.module(node.target)
        if node.target in b.gm.meta.get("untraced", {}):
            return untraced_module, node.target
        return MODULE_RULES.get(_exact_type(module)), f"{node.target}: {type(module).__name__}"
    if node.op == "call_method":
        return METHOD_RULES.get(node.target), f"{node.name}: .{node.target}()"
    name = getattr(node.target, "__name__", str(node.target))
    qualified = f"{getattr(node.target, '__module__', '')}.{getattr(node.target, '__qualname__', name)}"
    return FUNCTION_RULES.get(node.target) or NAMED_FUNCTION_RULES.get(qualified), f"{node.name}: {name}"


def supported_ops_markdown() -> str:
    """The rule tables as a markdown table: docs/supported_ops.md is this (python -m lit.rules)."""
    by_rule: dict[str, list[str]] = {}
    for cls, rule in MODULE_RULES.items():
        by_rule.setdefault(_rule_name(rule), []).append(f"nn.{cls.__name__}")
    for fn, rule in FUNCTION_RULES.items():
        by_rule.setdefault(_rule_name(rule), []).append(_function_name(fn))
    for name, rule in NAMED_FUNCTION_RULES.items():
        by_rule.setdefault(_rule_name(rule), []).append(name.rsplit(".", 1)[-1])
    for name, rule in METHOD_RULES.items():
        by_rule.setdefault(_rule_name(rule), []).append(f".{name}()")
    lines = ["| rule | what it does to channels | ops |", "|---|---|---|"]
    for rule_name, ops in by_rule.items():
        doc = " ".join((_RULES_BY_NAME[rule_name].__doc__ or "").strip().split("\n\n")[0].split())
        lines.append(f"| {rule_name} | {doc} | {', '.join(f'`{o}`' for o in ops)} |")
    return "\n".join(lines)


def _rule_name(rule: Rule) -> str:
    return getattr(rule, "__name__", "rule").replace("<lambda>", "flatten_module")


def _function_name(fn) -> str:
    name = getattr(fn, "__name__", str(fn))
    if getattr(F, name, None) is fn:
        return f"F.{name}"
    if getattr(operator, name, None) is fn:
        return f"operator.{name}"
    return f"torch.{name}" if getattr(torch, name, None) is fn else name


_RULES_BY_NAME = {_rule_name(r): r for r in (*MODULE_RULES.values(), *FUNCTION_RULES.values(),
                                             *NAMED_FUNCTION_RULES.values(), *METHOD_RULES.values())}


if __name__ == "__main__":
    print("# Ops the channel graph understands\n\nGenerated from the rule tables in `lit/rules.py` by "
          "`python -m lit.rules > docs/supported_ops.md`; anything else keeps its channels.\n")
    print(supported_ops_markdown())

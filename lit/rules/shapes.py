"""Rules for ops that move or cut the channel dimension: permute/transpose/movedim, flatten modules (the reshape
rule itself is lit.rules.reshape), reductions, concatenation, split/chunk and indexing."""
from __future__ import annotations

from typing import TYPE_CHECKING

from torch import fx

from lit.graph.channels import Channels
from lit.graph.kinds import PIECES
from lit.graph.tracing import node_arg
from lit.rules.base import norm_dim, one_tensor_call
from lit.rules.reshape import reshape, size_attribute

if TYPE_CHECKING:
    from lit.graph.channel_graph import Builder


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
    return _moved(b, node, "permute", lambda rank: [norm_dim(d, rank) for d in dims] if ints else None)


def transpose(b: Builder, node: fx.Node) -> Channels | None:
    """transpose/swapaxes: the channels move with their dimension."""
    d0, d1 = node_arg(node, 1, "dim0"), node_arg(node, 2, "dim1")

    def order(rank):
        if not isinstance(d0, int) or not isinstance(d1, int):
            return None
        swapped = list(range(rank))
        swapped[norm_dim(d0, rank)], swapped[norm_dim(d1, rank)] = norm_dim(d1, rank), norm_dim(d0, rank)
        return swapped
    return _moved(b, node, "transpose", order)


def movedim(b: Builder, node: fx.Node) -> Channels | None:
    """movedim: the channels move with their dimension."""
    source, dest = node_arg(node, 1, "source"), node_arg(node, 2, "destination")

    def order(rank):
        if not isinstance(source, int) or not isinstance(dest, int):
            return None
        moved = list(range(rank))
        moved.insert(norm_dim(dest, rank), moved.pop(norm_dim(source, rank)))
        return moved
    return _moved(b, node, "movedim", order)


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
    dims = [norm_dim(d, len(shape_in)) for d in dims]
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
    if norm_dim(dim, len(out)) == channel_dim:
        return Channels([i for part in parts for i in part.ids], channel_dim)
    for part in parts[1:]:  # along another dim, channel c of every part lands in channel c
        if len(part.ids) != len(parts[0].ids):
            return b.keep(node, f"{node.name}: concatenation not understood")
        b.graph.tie(parts[0].ids, part.ids)
    return parts[0]


def stack(b: Builder, node: fx.Node) -> Channels | None:
    """stack along a new dim: channel c of every part lands in channel c (the parts are tied), which moves one
    dim on when the new dim is before it."""
    tensors = node_arg(node, 0, "tensors")
    dim = node_arg(node, 1, "dim", 0)
    out = b.shape(node)
    if (not isinstance(tensors, (list, tuple)) or not tensors or not isinstance(dim, int) or out is None
            or any(t not in b.chans for t in tensors)):
        return b.keep(node, f"{node.name}: stack not understood")
    parts = [b.chans[t] for t in tensors]
    if any(p.dim != parts[0].dim or len(p.ids) != len(parts[0].ids) for p in parts):
        return b.keep(node, f"{node.name}: stack of tensors with different channels")
    for part in parts[1:]:
        b.graph.tie(parts[0].ids, part.ids)
    new_dim = norm_dim(dim, len(out))
    return Channels(parts[0].ids, parts[0].dim + (new_dim <= parts[0].dim))


def split(b: Builder, node: fx.Node) -> Channels | None:
    """split/chunk/unbind/tensor_split along another dim: every part carries the channels. Along them,
    ``chunk(n)`` / ``tensor_split(x, n)`` into equal parts: each part its own channels, all keeping the
    same count (the pruned forward() cuts the narrower tensor into n equal parts again); ``split(self.size)``
    into equal parts of a width the module holds in an int attribute its forward() read: the same, the attribute
    set to the kept count. Other split sizes, unbind and unequal parts are numbers in the user's forward() that
    must keep fitting: keep."""
    x = node.args[0] if node.args else None
    chans, shape = b.chans.get(x), b.shape(x)
    name = node.target if node.op == "call_method" else node.target.__name__
    dim = node_arg(node, 1 if name == "unbind" else 2, "dim", 0)
    pieces = node.meta.get("tensor_meta")
    if chans is None or shape is None or not isinstance(dim, int) or not isinstance(pieces, (list, tuple)):
        b.keep(node, f"{node.name}: {name} not understood")
        return None
    dim = norm_dim(dim, len(shape))
    if dim == chans.dim:
        widths = [piece.shape[dim] for piece in pieces]
        count = node_arg(node, 1, "chunks" if name == "chunk" else "sections")
        equal = len(set(widths)) == 1 and len(widths) > 1
        counted = name in ("chunk", "tensor_split") and isinstance(count, int)
        size = node_arg(node, 1, "split_size_or_sections" if node.op == "call_function" else "split_size")
        stored = size_attribute(b, node, widths[0]) if equal else None  # the part width the module keeps
        if equal and (counted or name == "split" and size == widths[0] and stored is not None):
            # equal parts, computed from the width (chunk) or of a width the module keeps in an attribute it
            # read (GPT-2's split(self.split_size)): any width works if every part keeps the same count
            parts = [chans.ids[i * widths[0]:(i + 1) * widths[0]] for i in range(len(widths))]
            b.graph.equal.append(parts)
            if stored is not None:  # C2f's self.c, GPT-2's self.split_size: set to the kept count
                b.graph.sized_attributes.append((*stored, parts[0]))
            b.parts[node] = [Channels(part, dim) for part in parts]
            return None
        b.graph.freeze(chans.ids, f"{node.name}: {name} along channels (its sizes are fixed in forward())")
        b.parts[node] = [None] * len(pieces)
        return None
    if name == "unbind":
        b.parts[node] = [Channels(chans.ids, chans.dim - (dim < chans.dim))] * len(pieces)
    else:
        b.parts[node] = [chans] * len(pieces)
    return None


def pieces_module(b: Builder, node: fx.Node) -> Channels | None:
    """A module that cuts its input's channels (dim ``module.axis``) into pieces (``module.pieces``: (start, stop)
    each, ``module.width`` the input's channel count; ``module.single``: it returns its one piece, not a
    tuple): each output carries its piece's channels, and the bounds follow the channels the plan keeps. Pieces
    of another dim (a channels-last layout's guess that did not hold) each carry the channels as they are."""
    module = b.module(node.target)
    chans = b.chans.get(node.args[0]) if node.args else None
    if one_tensor_call(b, node) and chans.dim != module.axis:
        if module.single:
            return chans
        b.parts[node] = [chans] * len(module.pieces)
        return None
    if not one_tensor_call(b, node) or len(chans.ids) != module.width:
        return b.keep(node, f"{node.target}: pieces of a tensor that does not hold these channels")
    parts = [Channels(chans.ids[start:stop], chans.dim) for start, stop in module.pieces]
    b.record(node.target, PIECES, chans.ids, [i for part in parts for i in part.ids])
    if module.single:
        return parts[0]
    b.parts[node] = parts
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


def pixel_shuffle(b: Builder, node: fx.Node) -> Channels | None:
    """pixel_shuffle(x, r): output channel k is input channels k*r*r .. k*r*r + r*r - 1 moved into space, so
    those r*r are tied into one class; pixel_unshuffle: each input channel becomes r*r output channels. The
    module forms (nn.PixelShuffle) and the functions alike; channels off dim 1: keep."""
    x = node.args[0] if node.args else None
    chans, before, after = b.chans.get(x), b.shape(x), b.shape(node)
    if chans is None or chans.dim != 1 or before is None or after is None or len(before) < 4 or len(after) != len(before):
        return b.keep(node, f"{node.name}: pixel shuffle not understood")
    if after[1] < before[1]:  # shuffle: r*r inputs per output
        block = before[1] // after[1]
        groups = [chans.ids[k * block:(k + 1) * block] for k in range(after[1])]
        for group in groups:
            b.graph.tie_all(group)
        return Channels([group[0] for group in groups], 1)
    block = after[1] // before[1]
    return Channels([i for i in chans.ids for _ in range(block)], 1)


def pixel_shuffle_module(b: Builder, node: fx.Node) -> Channels | None:
    """nn.PixelShuffle / nn.PixelUnshuffle: as the functions."""
    if not one_tensor_call(b, node):
        return b.keep(node, f"{node.target}: called with unusual arguments")
    return pixel_shuffle(b, node)


def flatten_module(b: Builder, node: fx.Node) -> Channels | None:
    """nn.Flatten: as reshape."""
    if not one_tensor_call(b, node):
        return b.keep(node, f"{node.target}: called with unusual arguments")
    return reshape(b, node)


"""Rules for ops that move or cut the channel dimension: permute/transpose/movedim, reshape and flatten,
reductions, concatenation, split/chunk and indexing."""
from __future__ import annotations

import math
import operator
from typing import TYPE_CHECKING

from torch import fx

from lit.graph.channels import Channels
from lit.graph.kinds import PIECES
from lit.graph.tracing import attributes_read, node_arg, output_shape, source_module
from lit.rules.base import norm_dim, one_tensor_call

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


def _reshaped_ids(before: tuple, after: tuple, chans: Channels) -> tuple[list[int], int] | None:
    """Where a row-major reshape puts the channels: the output dim that holds a contiguous block of
    input dims containing the channel dim (same outer size before it), and each of its positions' id.
    The batch dim is never part of the block, so the answer holds for every batch size; channels on dim 0 (heads a
    batch was folded into, ``_folds_into_batch``) are that block themselves."""
    d = chans.dim
    for out_dim in range(0 if d == 0 else 1, len(after)):
        outer = math.prod(after[:out_dim])
        for start in range(0 if d == 0 else 1, d + 1):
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
    sizes = _literal_sizes(node)
    if mapped is None and _folds_into_batch(node, before, after, chans, sizes):
        return Channels(chans.ids * math.prod(before[:chans.dim]), 0)  # the heads once per sample
    if mapped is None and chans.dim == 0:
        mapped = _unfolded_from_batch(before, after, chans)
    if mapped is None:
        return _split_channels(b, node, before, after, chans, sizes)
    ids, out_dim = mapped
    if sizes is not None and out_dim < len(sizes) and isinstance(sizes[out_dim], fx.Node) \
            and not _follows(sizes[out_dim], x) and len(chans.ids) > 1:
        return b.keep(node, f"{node.name}: reshape to the channel count of another tensor")
    if sizes is not None and out_dim < len(sizes) and isinstance(sizes[out_dim], int) and sizes[out_dim] != -1 \
            and len(chans.ids) > 1:
        sized_by = _size_attribute(b, node, sizes[out_dim]) if len(ids) == sizes[out_dim] else None
        if sized_by is None:
            return b.keep(node, f"{node.name}: reshape to a literal channel count")
        b.graph.sized_attributes.append((*sized_by, ids))
    return Channels(ids, out_dim)


def _folds_into_batch(node: fx.Node, before: tuple, after: tuple, chans: Channels, sizes) -> bool:
    """(N, heads, ...) -> (N*heads, ...), the batch of one product per head (the dynamo exporter's attention): the
    channels land on dim 0, once per sample (as a flatten's repeat once per position), where the merged size is
    written -1 or as the product of exactly those dims of the input's own shape, so it follows at every batch
    size. A literal factor there (N * 4) would not follow once heads go."""
    d = chans.dim
    if d < 1 or tuple(after) != (math.prod(before[:d + 1]), *before[d + 1:]) or sizes is None \
            or len(sizes) != len(after):
        return False
    return sizes[0] == -1 or _dims_product(sizes[0], node.args[0], len(before)) == set(range(d + 1))


def _unfolded_from_batch(before: tuple, after: tuple, chans: Channels) -> tuple[list[int], int] | None:
    """The way back, (N*heads, ...) -> (N, heads, ...): channels on dim 0 that repeat once per sample land on dim 1."""
    if len(after) != len(before) + 1 or tuple(after[2:]) != tuple(before[1:]) or after[0] * after[1] != before[0]:
        return None
    width = after[1]
    if any(channel != chans.ids[i % width] for i, channel in enumerate(chans.ids)):
        return None
    return chans.ids[:width], 1


def _dims_product(size, x: fx.Node, rank: int) -> set[int] | None:
    """The dims of ``x`` whose sizes multiply to ``size`` (``x.shape[0] * x.shape[1]``, ``x.size(0)``), each once;
    None for anything else (a literal factor, another tensor's shape)."""
    if not isinstance(size, fx.Node):
        return None
    if size.op == "call_function" and size.target is operator.mul and len(size.args) == 2:
        left, right = (_dims_product(a, x, rank) for a in size.args)
        return None if left is None or right is None or left & right else left | right
    if size.op == "call_function" and size.target is operator.getitem and isinstance(size.args[1], int):
        shape = size.args[0]
        if isinstance(shape, fx.Node) and shape.op == "call_function" and shape.target is getattr \
                and shape.args == (x, "shape"):
            return {norm_dim(size.args[1], rank)}
    if size.op == "call_method" and size.target == "size" and size.args[:1] == (x,) and len(size.args) == 2 \
            and isinstance(size.args[1], int):
        return {norm_dim(size.args[1], rank)}
    return None


_SHAPE_ARITHMETIC = ("add", "sub", "mul", "floordiv", "truediv", "getitem", "neg")


def _follows(size: fx.Node, x: fx.Node) -> bool:
    """Whether a size computed in forward() reads only ``x``'s own shape (``C = x.shape[1]``, ``x.size(-1) // 8``):
    then it follows ``x`` when channels go. A size read from another tensor's shape (the block's input, in
    ``(v @ attn).view(B, C, H, W)``) would not."""
    def sources(n) -> set | None:
        if not isinstance(n, fx.Node):
            return set()
        if n.op == "call_function" and n.target is getattr and len(n.args) > 1 and n.args[1] == "shape":
            return {n.args[0]}
        if n.op == "call_method" and n.target == "size":
            return {n.args[0]}
        if n.op == "call_function" and getattr(n.target, "__name__", "") in _SHAPE_ARITHMETIC:
            found: set = set()
            for arg in n.args:
                more = sources(arg)
                if more is None:
                    return None
                found |= more
            return found
        return None

    found = sources(size)
    return found is not None and found <= {x}


def _split_channels(b: Builder, node: fx.Node, before: tuple, after: tuple, chans: Channels, sizes) -> Channels | None:
    """A view that splits the channel dim into several (C -> (H, D): attention heads; 3C -> (3, H, D): fused q, k, v).

    The one output dim whose size the forward leaves to the tensor (written -1, or computed) carries the
    channels: every channel with the same coordinate there is tied into one class (a head is removed whole),
    and the dims written as literal numbers (the head size) never change. Anything else: keep."""
    d, x = chans.dim, node.args[0]
    starts = [s for s in range(1, len(after)) if math.prod(after[:s]) == math.prod(before[:d])]
    start = starts[-1] if starts else None  # after any dims of size 1 (a batch of 1 beside the channels)
    end = None if start is None else next((e for e in range(start + 2, len(after) + 1)
                                           if math.prod(after[start:e]) == before[d]), None)
    if end is None or sizes is None or len(sizes) != len(after) or math.prod(after[end:]) != math.prod(before[d + 1:]):
        return b.keep(node, f"{node.name}: reshape over channels")
    free = [j for j in range(start, end) if (isinstance(sizes[j], fx.Node) and _follows(sizes[j], x)) or sizes[j] == -1]
    sized_by = None
    if not free:  # every size written as a number: the outermost that is one attribute of the module (num_heads)
        written = list(sizes[start:end])
        backed = [(j, found) for j in range(start, end)
                  if (written.count(sizes[j]) == 1 or getattr(sizes[j], "attribute", None))  # (3, 3, 64): the
                  and (found := _size_attribute(b, node, sizes[j])) is not None]  # num_heads the forward read
        free, sized_by = ([backed[0][0]], backed[0][1]) if backed else ([], None)
    if len(free) != 1 or not all(isinstance(sizes[j], int) for j in range(start, end) if j != free[0]):
        return b.keep(node, f"{node.name}: reshape splits the channels into literal sizes")
    carrier = free[0]
    inner, width = math.prod(after[carrier + 1:end]), after[carrier]
    groups: dict[int, list[int]] = {}
    for i, channel in enumerate(chans.ids):
        groups.setdefault((i // inner) % width, []).append(channel)
    for members in groups.values():
        b.graph.tie_all(members)
    heads = [groups[k][0] for k in range(width)]
    if sized_by is not None:
        b.graph.sized_attributes.append((*sized_by, heads))
    return Channels(heads, carrier)


def _size_attribute(b: Builder, node: fx.Node, value) -> tuple[str, str] | None:
    """The module whose forward() ``node`` is in, and its one int attribute equal to ``value`` (timm's
    ``self.num_heads``, ``self.attn_dim``): the size a reshape was written with, which the plan then sets to
    the kept count. Where several are equal to it, the one of them that forward() read while it was traced
    (GPT-2's ``split_size``, not its ``embed_dim``). None when the value is no such attribute, or several were
    read (which one is it?)."""
    stack = node.meta.get("nn_module_stack") or {}
    if not stack or not isinstance(value, int) or isinstance(value, bool) or value < 2:
        return None
    owner = list(stack.values())[-1][0]
    try:
        module = source_module(b.gm, owner)
    except AttributeError:
        return None
    read = getattr(value, "attribute", None)  # the tracer's ReadInt: the attribute this size was read from
    if read is not None and type(vars(module).get(read)) is int and vars(module)[read] == value:
        return owner, read
    names = [k for k, v in vars(module).items() if type(v) is int and v == value and not k.startswith("_")]
    if len(names) > 1:
        names = [k for k in names if k in attributes_read(b.gm, owner)]
    return (owner, names[0]) if len(names) == 1 else None


def _literal_sizes(node: fx.Node):
    """The target sizes of view/reshape as written (ints are literals, nodes computed), else None. A size
    tuple computed in forward() is read element by element where it can be (``x.size()[:-1] + (self.nf,)``,
    GPT-2's Conv1D): each element from a shape is that shape's node (``_follows`` reads where it comes
    from), each literal an int — so a literal channel count inside it is seen, not taken as computed."""
    name = node.target if node.op == "call_method" else getattr(node.target, "__name__", "")
    if name not in ("view", "reshape"):
        return None
    sizes = node.args[1:] if node.op == "call_method" else node.args[1:2]
    if len(sizes) == 1 and isinstance(sizes[0], (list, tuple, fx.Node)):
        sizes = sizes[0]
    return _size_elements(sizes)


def _size_elements(sizes) -> list | None:
    """The elements of a size sequence: a tuple or list as written, ``shape``/``size()`` of a tensor (its rank
    from the trace), a slice of one, or the ``+`` of two; None for anything else."""
    if isinstance(sizes, (list, tuple)):
        return list(sizes)
    if not isinstance(sizes, fx.Node):
        return None
    if sizes.op == "call_function" and sizes.target is operator.add and len(sizes.args) == 2:
        left, right = (_size_elements(a) for a in sizes.args)
        return None if left is None or right is None else left + right
    if sizes.op == "call_function" and sizes.target is operator.getitem and isinstance(sizes.args[1], slice):
        whole = _size_elements(sizes.args[0])
        return None if whole is None else [sizes] * len(whole[sizes.args[1]])
    source = None
    if sizes.op == "call_method" and sizes.target == "size" and len(sizes.args) == 1:
        source = sizes.args[0]
    elif sizes.op == "call_function" and sizes.target is getattr and sizes.args[1:] == ("shape",):
        source = sizes.args[0]
    shape = output_shape(source) if isinstance(source, fx.Node) else None
    return None if shape is None else [sizes] * len(shape)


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
        stored = _size_attribute(b, node, widths[0]) if equal else None  # the part width the module keeps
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


"""The reshape rule: where view/reshape/flatten/(un)squeeze put the channels, and when the sizes a forward() wrote
follow a prune (computed from the tensor's own shape, -1, or a module attribute the plan rewrites): flattens
before a Linear, attention's heads split off the channels and folded into the batch, and back."""
from __future__ import annotations

import math
import operator
from typing import TYPE_CHECKING

from torch import fx

from lit.graph.channels import Channels
from lit.graph.tracing import attributes_read, output_shape, source_module
from lit.rules.base import norm_dim

if TYPE_CHECKING:
    from lit.graph.channel_graph import Builder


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
    Heads folded into the batch ((N, heads, ..) -> (N*heads, ..), sized -1 or from the input's own shape) land on
    dim 0 once per sample, and come back off it.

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
        sized_by = size_attribute(b, node, sizes[out_dim]) if len(ids) == sizes[out_dim] else None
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
                  and (found := size_attribute(b, node, sizes[j])) is not None]  # num_heads the forward read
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


def size_attribute(b: Builder, node: fx.Node, value) -> tuple[str, str] | None:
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

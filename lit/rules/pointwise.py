"""Rules for ops that keep each channel where it is: activations, elementwise arithmetic, pooling and
upsampling, padding, softmax over other dims, eval-mode identities; and norms across channels (kept)."""
from __future__ import annotations

from typing import TYPE_CHECKING

from torch import fx

from lit.graph.channels import Channels
from lit.graph.tracing import node_arg
from lit.rules.base import along_channels, one_tensor_call

if TYPE_CHECKING:
    from lit.graph.channel_graph import Builder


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


def softmax_function(b: Builder, node: fx.Node) -> Channels | None:
    """softmax along another dim: elementwise for channels; along the channels: keep."""
    x = node.args[0] if node.args else None
    if along_channels(node_arg(node, 1, "dim"), b.chans.get(x), b.shape(x)):
        return b.keep(node, f"{node.name}: softmax over channels")
    return elementwise(b, node)


def eval_identity(b: Builder, node: fx.Node) -> Channels | None:
    """Eval-mode identities (stochastic_depth with training=False): x itself."""
    if node_arg(node, 3, "training", True) is not False:
        return b.keep(node, f"{node.name}: active in training mode")
    x = node.args[0] if node.args else None
    return b.chans[x] if x in b.chans else b.keep(node, f"{node.name}: unusual arguments")


def pointwise_module(b: Builder, node: fx.Node) -> Channels | None:
    """Activations, dropout, identity: each channel stays where it is."""
    if not one_tensor_call(b, node):
        return b.keep(node, f"{node.target}: called with unusual arguments")
    return elementwise(b, node)


def spatial_module(b: Builder, node: fx.Node) -> Channels | None:
    """Pooling, upsampling, padding over the dims after the channels: each channel stays where it is."""
    if not one_tensor_call(b, node):
        return b.keep(node, f"{node.target}: called with unusual arguments")
    return spatial(b, node)


def softmax_module(b: Builder, node: fx.Node) -> Channels | None:
    """Softmax along another dim passes channels; along the channels: keep."""
    module = b.module(node.target)
    x = node.args[0] if node.args else None
    if not one_tensor_call(b, node) or along_channels(module.dim, b.chans.get(x), b.shape(x)):
        return b.keep(node, f"{node.target}: {type(module).__name__} over channels")
    return elementwise(b, node)


def keep_norm(b: Builder, node: fx.Node) -> Channels | None:
    """LayerNorm, GroupNorm, normalize: keep (a zero channel still changes the others' mean and variance).

    Removing a channel from their input changes their output, so the channels they normalize are kept
    (the output has the input's layout)."""
    x = node.args[0] if node.args else None
    chans = b.keep(node, f"{node.name}: normalizes across channels")
    if x in b.chans and b.shape(x) == b.shape(node):
        return b.chans[x]  # frozen by keep(); the output keeps the input's layout
    return chans


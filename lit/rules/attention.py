"""Rules for the products attention is made of: matmul (``q @ k.transpose(-2, -1)``, ``attn @ v``) and
``F.scaled_dot_product_attention``.

After a view splits the channels into heads (``lit.rules.shapes``: one class per head, on the heads dim),
every product of attention is a batch of independent matrix products, one per head: head h of the output
depends on head h of each operand only. So channels on a *batch* dim of a product are tied across the
operands and passed to the output; a head goes whole or not at all, with its q, k and v rows and its
columns of the output projection. Channels on a matrix dim pass where they index rows (of the first
operand) or columns (of the second); on the contracted dim they are summed over: keep.
"""
from __future__ import annotations

import operator
from typing import TYPE_CHECKING

from torch import fx

from lit.graph.channels import Channels
from lit.graph.kinds import DENSE, MULTIHEAD
from lit.graph.tracing import node_arg

if TYPE_CHECKING:
    from lit.graph.channel_graph import Builder


def _batched(b: Builder, node: fx.Node, operands: list, out_rank: int) -> Channels | None:
    """Channels on one batch dim (right-aligned, before the two matrix dims) of every operand that has any
    there, each of the output's length: tied, at the output's dim. None when that is not the case."""
    result: Channels | None = None
    on_matrix_dims = []
    for arg in operands:
        chans, shape = b.chans.get(arg), b.shape(arg)
        if shape is None:
            return None
        position = None if chans is None else chans.dim + out_rank - len(shape)
        if chans is None or chans.dim >= len(shape) - 2:
            if chans is not None:
                on_matrix_dims.append(chans)
            continue
        if result is None:
            result = Channels(chans.ids, position)
        elif position != result.dim or len(chans.ids) != len(result.ids):
            return None
        else:
            b.graph.tie(result.ids, chans.ids)
    for arg in operands if result is not None else ():  # an operand as wide there without those channels would
        chans, shape = b.chans.get(arg), b.shape(arg)  # keep its width when heads go: no heads then
        dim = result.dim - (out_rank - len(shape))
        if 0 <= dim < len(shape) - 2 and shape[dim] != 1 and (chans is None or chans.dim != dim):
            return None
    for chans in on_matrix_dims if result is not None else ():  # one operand's matrix, the same for every head
        b.graph.freeze(chans.ids, f"{node.name}: mixed by a product over heads")
    return result


def matmul(b: Builder, node: fx.Node) -> Channels | None:
    """``a @ b`` / torch.matmul / bmm: batch dims (attention heads) tied and passed; rows of ``a`` and columns
    of ``b`` passed; channels summed over (the contracted dim): keep."""
    if len(node.args) != 2 or node.kwargs:
        return b.keep(node, f"{node.name}: matmul not understood")
    a, w = node.args
    out = b.shape(node)
    shape_a, shape_w = b.shape(a), b.shape(w)
    if out is None or shape_a is None or shape_w is None or len(shape_a) < 2 or len(shape_w) < 2:
        return b.keep(node, f"{node.name}: matmul not understood")
    chans_a, chans_w = b.chans.get(a), b.chans.get(w)
    heads = _batched(b, node, [a, w], len(out))
    if heads is not None:
        return heads
    rows_a = chans_a is not None and chans_a.dim == len(shape_a) - 2 and len(shape_a) == len(out)
    cols_w = chans_w is not None and chans_w.dim == len(shape_w) - 1
    if rows_a and (chans_w is None or len(chans_w.ids) <= 1):
        return Channels(chans_a.ids, len(out) - 2)
    if cols_w and (chans_a is None or len(chans_a.ids) <= 1):
        return Channels(chans_w.ids, len(out) - 1)
    return b.keep(node, f"{node.name}: matmul over the channels")


def scaled_dot_product_attention(b: Builder, node: fx.Node) -> Channels | None:
    """F.scaled_dot_product_attention(q, k, v, attn_mask=...): heads on a batch dim of q, k and v are tied
    and passed (a mask broadcast over the heads is read as it is); anything else: keep."""
    q, k, v = (node_arg(node, i, name) for i, name in enumerate(("query", "key", "value")))
    mask = node_arg(node, 3, "attn_mask")
    out = b.shape(node)
    if out is None or not all(isinstance(t, fx.Node) for t in (q, k, v)):
        return b.keep(node, f"{node.name}: attention not understood")
    heads = _batched(b, node, [q, k, v], len(out))
    if heads is None or b.chans.get(q) is None or b.chans[q].dim + len(out) - len(b.shape(q)) != heads.dim:
        return b.keep(node, f"{node.name}: attention over the channels")
    if isinstance(mask, fx.Node):
        shape = b.shape(mask)
        position = None if shape is None else heads.dim - (len(out) - len(shape))
        if shape is None or (position is not None and position >= 0 and shape[position] != 1):
            b.graph.freeze(heads.ids, f"{node.name}: a mask per head")
    return heads


def multihead_attention_module(b: Builder, node: fx.Node) -> Channels | None:
    """nn.MultiheadAttention called on batched (query, key, value) with packed projections, no masks, no bias_k /
    add_zero_attn, and only its attention output read (not the weights): its heads are classes (a head's q, k and v
    units one class, ``multihead``) read by the output projection (a dense layer), so a head whose columns there
    are unused goes; its inputs and its output width stay (``embed_dim`` is both). Anything else: kept whole, saying
    why."""
    module = b.module(node.target)
    args = [node_arg(node, i, name) for i, name in enumerate(
        ("query", "key", "value", "key_padding_mask", "need_weights", "attn_mask", "average_attn_weights",
         "is_causal"))]
    query, key, value, padding, _, mask, _, causal = args
    shapes = [b.shape(t) for t in (query, key, value)]
    weights_read = any(not (u.op == "call_function" and u.target is operator.getitem and (u.args[1] == 0 or not u.users))
                       for u in node.users)
    why = None
    if not module._qkv_same_embed_dim or module.bias_k is not None or module.add_zero_attn:
        why = "separate q/k/v projections, bias_k or add_zero_attn"
    elif padding is not None or mask is not None or causal not in (None, False):
        why = "masks"
    elif weights_read:
        why = "its attention weights are read"
    elif any(s is None or len(s) != 3 for s in shapes):
        why = "unbatched or unknown inputs"
    if why is not None:
        why = f"{node.target}: nn.MultiheadAttention with {why}: its heads are kept"
        b.keep(node, why)
        output = Channels(b.graph.fresh(module.embed_dim), len(shapes[0]) - 1 if shapes[0] else 2)
        b.graph.freeze(output.ids, why)
        b.parts[node] = [output, None]  # (attention output, weights): what reads the output sees the reason
        return None
    kept = f"{node.target}: nn.MultiheadAttention's embed_dim is its input and output width"
    for t in {query, key, value}:
        if b.chans.get(t) is not None:
            b.graph.freeze(b.chans[t].ids, kept)
    width = module.in_proj_weight.shape[0] // 3
    units = b.graph.spaces.get(node.target) or b.graph.fresh(width)  # the heads' units: a producer's space
    b.graph.spaces[node.target] = units
    for head in range(width // module.head_dim):
        b.graph.tie_all(units[head * module.head_dim:(head + 1) * module.head_dim])
    inputs = b.chans[query].ids if b.chans.get(query) is not None and len(b.chans[query].ids) == module.embed_dim \
        else b.graph.fresh(module.embed_dim)
    b.graph.freeze(inputs, kept)
    b.record(node.target, MULTIHEAD, inputs, units)
    projection = f"{node.target}.out_proj"
    output = b.graph.spaces.get(projection) or b.graph.fresh(module.embed_dim)
    b.graph.spaces[projection] = output
    b.graph.freeze(output, kept)
    b.record(projection, DENSE, units, output, dim=2)
    b.parts[node] = [Channels(output, 2), None]
    return None

"""Rules for the modules the pruner slices: conv, transposed conv and linear layers (readers and makers
of channels) and per-channel modules (BatchNorm, InstanceNorm, PReLU), as modules or as F.conv*/F.linear/
F.batch_norm on a module's own tensors. Each records its module with a layer kind (``lit.graph.kinds``)."""
from __future__ import annotations

import operator
from typing import TYPE_CHECKING

import torch.nn.functional as F
from torch import fx, nn

from lit.formats.weighted_layers import module_layout
from lit.graph.channels import Channels
from lit.graph.kinds import DENSE, DENSE_IN_OUT, DEPTHWISE, GROUP_NORM, GROUPED, PER_CHANNEL, RECURRENT
from lit.graph.tracing import batch_norm_owner, layer_owner, node_arg, param_owner
from lit.rules.base import one_tensor_call
from lit.rules.pointwise import keep_norm

if TYPE_CHECKING:
    from lit.graph.channel_graph import Builder


def _per_channel(b: Builder, node: fx.Node, owner: str, x: fx.Node) -> Channels | None:
    """BatchNorm, InstanceNorm, PReLU: one parameter entry per channel (dim 1), sliced with the channel."""
    module = b.module(owner)
    chans = b.chans.get(x)
    if isinstance(module, nn.PReLU) and module.num_parameters == 1 and chans is not None:
        return chans
    count = PER_CHANNEL.widths(module)[0]
    if chans is None or chans.dim != 1 or len(chans.ids) != count or b.shape(node) != b.shape(x):
        return b.keep(node, f"{owner}: channel count differs from its input")
    b.record(owner, PER_CHANNEL, chans.ids, chans.ids)
    return chans


def per_channel_module(b: Builder, node: fx.Node) -> Channels | None:
    """BatchNorm, InstanceNorm, PReLU: sliced with the channels they scale.

    For a module of your own whose tensors hold one entry per channel on their first dim (a learned
    scale of shape (C,) or (C, 1, 1)) and whose forward() scales or shifts each channel by its own
    entries: ``lit.register_rule(MyScale, lit.rules.per_channel_module)``."""
    if not one_tensor_call(b, node):
        return b.keep(node, f"{node.target}: called with unusual arguments")
    return _per_channel(b, node, node.target, node.args[0])


def group_norm(b: Builder, node: fx.Node) -> Channels | None:
    """GroupNorm (the module, or F.group_norm on one GroupNorm's own weight and bias): a channel changes its
    group's mean and variance, so each group's channels are tied into one class and go only together; the
    groups are independent of each other (a module without affine tensors too: only ``num_groups`` follows). One read
    any other way: keep."""
    x = node.args[0] if node.args else None
    if node.op == "call_module":
        owner = node.target if one_tensor_call(b, node) else None
    else:
        params = [node_arg(node, 2, "weight"), node_arg(node, 3, "bias")]
        owner = param_owner(b.gm, params, ("weight", "bias"), (nn.GroupNorm,)) if params[0] is not None else None
        if owner is not None and node_arg(node, 1, "num_groups") != b.module(owner).num_groups:
            owner = None
    module = b.module(owner) if owner is not None else None
    chans = b.chans.get(x)
    if (module is None or (not module.affine and node.op != "call_module") or chans is None or chans.dim != 1
            or len(chans.ids) != module.num_channels or b.shape(node) != b.shape(x)):
        return keep_norm(b, node)
    size = module.num_channels // module.num_groups
    for g in range(module.num_groups):
        b.graph.tie_all(chans.ids[g * size:(g + 1) * size])
    b.record(owner, GROUP_NORM, chans.ids, chans.ids)
    return _claimed(b, node, owner, chans) if node.op != "call_module" else chans


def recurrent_module(b: Builder, node: fx.Node) -> Channels | None:
    """nn.LSTM / nn.GRU, called on its input alone, whose sequence output (``[0]``) is all that is read: hidden unit
    j is one class in every layer (the module has one ``hidden_size``) and each direction keeps the same count;
    it is read by the module's readers, by every later layer's input weights and by its own recurrent weights
    (the ``recurrent`` kind). An initial state, a projection, or the final state read: keep."""
    module = b.module(node.target)
    x = node.args[0] if node.args else None
    shape = b.shape(x)
    users_ok = all(u.op == "call_function" and u.target is operator.getitem and u.args[1] == 0 for u in node.users)
    if not one_tensor_call(b, node) or getattr(module, "proj_size", 0) or shape is None or not users_ok:
        return b.keep(node, f"{node.target}: {type(module).__name__} with a state, a projection or outputs beyond "
                            "its sequence")
    chans, dim = b.chans.get(x), len(shape) - 1
    if chans.dim != dim or len(chans.ids) != module.input_size:
        b.graph.freeze(chans.ids, f"{node.target}: reads a dimension that does not hold these channels")
        chans = Channels(b.graph.fresh(module.input_size), dim)
        b.graph.freeze(chans.ids, f"{node.target}: input channels of unknown origin")
    directions = 2 if module.bidirectional else 1
    out_ids = b.graph.spaces.get(node.target) or b.graph.fresh(module.hidden_size * directions)
    b.graph.spaces[node.target] = out_ids
    b.record(node.target, RECURRENT, chans.ids + out_ids, out_ids, dim)
    if directions == 2:
        b.graph.equal.append([out_ids[:module.hidden_size], out_ids[module.hidden_size:]])
    b.parts[node] = [Channels(out_ids, dim), None]
    return None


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
        b.record(name, DENSE, chans.ids, out_ids, dim)
        return Channels(out_ids, dim)
    if layout == "conv" and groups == module.in_channels == module.out_channels:
        b.record(name, DEPTHWISE, chans.ids, chans.ids)
        return chans
    if layout != "conv":
        return b.keep(node, f"{name}: grouped transposed convolution (groups={groups})")
    # grouped: pruned within each group, every group keeping the same width (in and out)
    out_ids = b.graph.spaces.get(name) or b.graph.fresh(width)
    b.graph.spaces[name] = out_ids
    b.record(name, GROUPED, chans.ids, out_ids)
    for ids in (chans.ids, out_ids):
        size = len(ids) // groups
        b.graph.equal.append([ids[g * size:(g + 1) * size] for g in range(groups)])
    return Channels(out_ids, 1)


def dense_module(b: Builder, node: fx.Node) -> Channels | None:
    """Conv, ConvTranspose, Linear: read channels (columns), make a new prunable space (filters); depthwise
    ties in and out, grouped prunes per group with equal widths."""
    if not one_tensor_call(b, node):
        return b.keep(node, f"{node.target}: called with unusual arguments")
    return _dense(b, node, node.target, node.args[0])


def addmm_on_own_weight(b: Builder, node: fx.Node) -> Channels | None:
    """``torch.addmm(bias, x, weight)`` on one module's own bias and 2-D weight, x of shape (rows, in): a linear
    layer whose weight is stored (in, out) (GPT-2's Conv1D), recorded as ``dense_in_out``. Anything else
    (scaled by beta/alpha, computed tensors, x's channels elsewhere): keep."""
    if len(node.args) != 3 or node.kwargs.get("beta", 1) != 1 or node.kwargs.get("alpha", 1) != 1:
        return b.keep(node, f"{node.name}: addmm with scales or extra arguments")
    bias, x, weight = node.args
    owner = param_owner(b.gm, [weight, bias], ("weight", "bias"), (nn.Module,))
    shape, chans = b.shape(x), b.chans.get(x)
    if owner is None or shape is None or len(shape) != 2 or b.module(owner).weight.dim() != 2:
        return b.keep(node, f"{node.name}: addmm on tensors that are not one module's own (in, out) weight")
    width_in, width = DENSE_IN_OUT.widths(b.module(owner))
    if chans is None or chans.dim != 1 or len(chans.ids) != width_in:
        if chans is not None:
            b.graph.freeze(chans.ids, f"{owner}: reads a dimension that does not hold these channels")
        chans = Channels(b.graph.fresh(width_in), 1)
        b.graph.freeze(chans.ids, f"{owner}: input channels of unknown origin")
    out_ids = b.graph.spaces.get(owner) or b.graph.fresh(width)
    b.graph.spaces[owner] = out_ids
    b.record(owner, DENSE_IN_OUT, chans.ids, out_ids, 1)
    return _claimed(b, node, owner, Channels(out_ids, 1))


def batch_norm_function(b: Builder, node: fx.Node) -> Channels | None:
    """F.batch_norm on one BatchNorm's own tensors (timm's BatchNormAct2d): sliced like the module."""
    owner = batch_norm_owner(b.gm, node)
    if owner is None or not node.args:
        return b.keep(node, f"{node.name}: batch_norm on tensors that are not one BatchNorm's own")
    return _claimed(b, node, owner, _per_channel(b, node, owner, node.args[0]))


def layer_function(b: Builder, node: fx.Node) -> Channels | None:
    """F.linear / F.conv*d on one layer's own weight (timm's Linear, Conv2dSame): as the module; computed weights: keep."""
    owner = layer_owner(b.gm, node)
    if owner is None or (node.target is not F.linear and node_arg(node, 6, "groups", 1) != b.module(owner).groups):
        return b.keep(node, f"{node.name}: a weight that is not one layer's own")
    return _claimed(b, node, owner, _dense(b, node, owner, node.args[0]))


def _claimed(b: Builder, node: fx.Node, owner: str, chans: Channels | None) -> Channels | None:
    """The parameters ``node`` read are accounted for, where its owner became a sliceable layer."""
    if owner in b.graph.layers:
        b.param_readers.add(node)
    return chans


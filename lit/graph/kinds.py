"""Layer kinds: how a sliceable module's tensors hold its channels (docs/design.md, "Layer kinds").

The channel graph records every module the pruner may slice with one of these kinds. A kind
owns everything that depends on how the module's tensors are laid out: its widths, slicing it
(the prune), zeroing its input columns (the self-check's masked original), folding a constant input
channel into its bias, the share of its
MACs and parameters a plan keeps, its A.4 patch activations, and which entries of which
tensors hold each channel (sparsity training). Adding a kind is one class in this file and
one line in ``KINDS``; a rule (``lit.rules``) decides which modules are of which kind.

- ``dense``: conv, transposed conv or linear with groups=1: a column per input channel, a row
  per filter (a reader: its columns decide what the backtrace keeps; a conv or linear folds a constant input
  channel into its bias when the plan removes it).
- ``dense_in_out``: a linear layer whose weight is stored (in, out), applied by ``torch.addmm`` (GPT-2's Conv1D).
- ``grouped``: a conv with 1 < groups < channels: the same, block-diagonal, per group.
- ``depthwise``: groups == in == out channels: channel c in, channel c out.
- ``per_channel``: one entry per channel on dim 0 of each own tensor (BatchNorm, InstanceNorm,
  PReLU, a learned per-channel scale).
- ``group_norm``: per channel, and the channel count of each group: removed in whole groups only
  (the channel graph ties a group's channels into one class), ``num_groups`` follows.
- ``recurrent``: an LSTM or GRU (stacked too): its inputs are the input features, then its own hidden units
  (the recurrent columns, and every later layer's input columns: a unit goes only when nobody reads it in any
  layer, its own gates included), its outputs the hidden units of each direction; a unit's rows go in every
  gate of every layer.
- ``multihead``: nn.MultiheadAttention's q, k, v projections: outputs the heads' units (a head one class);
  its output projection is a dense layer of its own.
- ``pieces``: no tensors, but bounds: a split or slice along the channels (ONNX Split/Slice) whose
  sizes follow the channels each piece keeps.
"""
from __future__ import annotations

import torch
from torch import nn

from lit.formats.weighted_layers import module_layout
from lit.graph.constants import add_constant_inputs
from lit.graph.kind_base import KINDS, ChannelEntries, LayerKind, _long, _parameter
from lit.graph.kind_base import kind_named as kind_named  # where a saved plan's kinds are read back
from lit.graph.sequence_kinds import MultiheadHeads, Recurrent
from lit.significance import patch_activation


def _weight_axes(module: nn.Module) -> tuple[int, int]:
    """(output axis, input axis) of a conv/linear weight: ConvTranspose stores (C, F/g, *k)."""
    return (1, 0) if module_layout(module) == "transposed" else (0, 1)


class Dense(LayerKind):
    name = "dense"
    reads_channels = True

    def slice(self, module, rows, cols):
        out_axis, in_axis = _weight_axes(module)
        module.weight = _parameter(module.weight, (out_axis, rows), (in_axis, cols))
        module.bias = _parameter(module.bias, (0, rows))
        self._set_widths(module, len(cols), len(rows))

    def zero_inputs(self, module, positions):
        with torch.no_grad():
            module.weight.index_fill_(_weight_axes(module)[1], _long(positions), 0.0)

    def fold_inputs(self, module, positions, values):
        if module_layout(module) == "transposed":  # refused: its outputs' borders read fewer inputs
            return super().fold_inputs(module, positions, values)
        add_constant_inputs(module, positions, values)

    def patches(self, module):
        return patch_activation(module.weight, module_layout(module), 1)[0]

    def entries(self, module, producers):
        out_axis, in_axis = _weight_axes(module)
        found = [ChannelEntries(module.weight, in_axis, "in")]
        if producers:
            found.append(ChannelEntries(module.weight, out_axis, "out"))
            if module.bias is not None:
                found.append(ChannelEntries(module.bias, 0, "out"))
        return found


class DenseInOut(LayerKind):
    """A linear layer whose 2-D weight is stored (in, out) and applied as ``torch.addmm(bias, x, weight)``
    (GPT-2's Conv1D: the graph shows the use, whatever the class). The module's own int attribute for its
    output width, where its forward() reads one, is a sized attribute of the plan (``ChannelGraph``), not
    set here."""

    name = "dense_in_out"
    reads_channels = True

    def widths(self, module):
        return int(module.weight.shape[0]), int(module.weight.shape[1])

    def slice(self, module, rows, cols):
        module.weight = _parameter(module.weight, (1, rows), (0, cols))
        module.bias = _parameter(module.bias, (0, rows))

    def zero_inputs(self, module, positions):
        with torch.no_grad():
            module.weight.index_fill_(0, _long(positions), 0.0)

    def patches(self, module):
        return patch_activation(module.weight.t(), "linear", 1)[0]

    def entries(self, module, producers):
        found = [ChannelEntries(module.weight, 0, "in")]
        if producers:
            found.append(ChannelEntries(module.weight, 1, "out"))
            if module.bias is not None:
                found.append(ChannelEntries(module.bias, 0, "out"))
        return found


class Grouped(LayerKind):
    """A conv with groups: pruned within each group, every group keeping the same width (the channel
    graph adds that constraint), so the sliced weight stays block-diagonal."""

    name = "grouped"
    reads_channels = True

    def slice(self, module, rows, cols):
        groups, weight = module.groups, module.weight.detach()
        per_in, per_out = module.in_channels // groups, module.out_channels // groups
        blocks = []
        for g in range(groups):
            filters = [f for f in rows if f // per_out == g]
            local = [c - g * per_in for c in cols if c // per_in == g]
            blocks.append(weight[filters][:, local])
        module.weight = nn.Parameter(torch.cat(blocks).clone(), requires_grad=True)
        module.bias = _parameter(module.bias, (0, rows))
        self._set_widths(module, len(cols), len(rows))

    def zero_inputs(self, module, positions):
        groups, weight = module.groups, module.weight
        per_in = weight.shape[1]  # (F, C/g, *k): channel c is column c % per_in of group c // per_in
        with torch.no_grad():
            by_group = weight.view(groups, weight.shape[0] // groups, *weight.shape[1:])
            for g in sorted({c // per_in for c in positions}):
                by_group[g].index_fill_(1, _long([c - g * per_in for c in positions if c // per_in == g]), 0.0)

    def fold_inputs(self, module, positions, values):
        add_constant_inputs(module, positions, values)

    def patches(self, module):
        return patch_activation(module.weight, module_layout(module), module.groups)[0]

    def entries(self, module, producers):
        found = [ChannelEntries(module.weight, 1, "in", module.groups)]
        if producers:
            found.append(ChannelEntries(module.weight, 0, "out"))
            if module.bias is not None:
                found.append(ChannelEntries(module.bias, 0, "out"))
        return found


class Depthwise(LayerKind):
    """groups == in == out: filter c reads channel c alone, so input and output are one class."""

    name = "depthwise"

    def slice(self, module, rows, cols):
        module.weight, module.bias = _parameter(module.weight, (0, rows)), _parameter(module.bias, (0, rows))
        module.in_channels = module.out_channels = module.groups = len(rows)

    def kept_share(self, kept_in, kept_out):
        return kept_out

    def entries(self, module, producers):
        found = [ChannelEntries(module.weight, 0, "in")]
        if producers and module.bias is not None:
            found.append(ChannelEntries(module.bias, 0, "in"))
        return found


_WIDTH_ATTRIBUTES = ("num_features", "num_parameters", "num_channels")  # torch.nn's names for a channel count


class PerChannel(LayerKind):
    """One entry per channel on dim 0 of each of the module's own tensors of that length (BatchNorm's
    weight, bias and running statistics; PReLU's weight; a learned per-channel scale of shape (C, 1, 1))."""

    name = "per_channel"
    conv_or_linear = False

    def widths(self, module):
        for attribute in _WIDTH_ATTRIBUTES:
            if isinstance(getattr(module, attribute, None), int):
                return getattr(module, attribute), getattr(module, attribute)
        own = self._own_tensors(module, None)
        width = own[0][1].shape[0] if own else 0
        return width, width

    @staticmethod
    def _own_tensors(module: nn.Module, width: int | None) -> list[tuple[str, torch.Tensor]]:
        found = [*module.named_parameters(recurse=False), *module.named_buffers(recurse=False)]
        return [(n, t) for n, t in found if t is not None and t.dim() >= 1 and (width is None or t.shape[0] == width)]

    def slice(self, module, rows, cols):
        width = self.widths(module)[0]
        index = _long(rows)
        for name, tensor in self._own_tensors(module, width):
            kept = tensor.detach().index_select(0, index).clone()
            if isinstance(tensor, nn.Parameter):
                setattr(module, name, nn.Parameter(kept, requires_grad=tensor.requires_grad))
            else:
                setattr(module, name, kept)
        for attribute in _WIDTH_ATTRIBUTES:
            if getattr(module, attribute, None) == width:
                setattr(module, attribute, len(rows))

    def kept_share(self, kept_in, kept_out):
        return kept_out

    def entries(self, module, producers):
        if not producers:
            return []
        width = self.widths(module)[0]
        return [ChannelEntries(p, 0, "in") for _, p in self._own_tensors(module, width) if isinstance(p, nn.Parameter)]


class GroupNormKind(PerChannel):
    """GroupNorm: per-channel weight and bias, normalized within groups of equal size. A group is removed
    whole (its channels are one class) or not at all, so the group size stays and ``num_groups`` follows."""

    name = "group_norm"

    def slice(self, module, rows, cols):
        size = module.num_channels // module.num_groups
        super().slice(module, rows, cols)
        module.num_groups = len(rows) // size


class Pieces(LayerKind):
    """A module that cuts its input's channels into contiguous pieces (``module.pieces``: (start, stop)
    per output): its inputs are every channel, its outputs the channels the pieces hold, in order.
    Slicing recomputes the bounds from the kept channels, so each piece may lose its own."""

    name = "pieces"
    conv_or_linear = False

    def widths(self, module):
        return module.width, sum(stop - start for start, stop in module.pieces)

    def slice(self, module, rows, cols):
        kept = set(cols)
        before = [sum(1 for c in range(start) if c in kept) for start, _ in module.pieces]
        sizes = [sum(1 for c in range(start, stop) if c in kept) for start, stop in module.pieces]
        module.pieces = [(b, b + n) for b, n in zip(before, sizes)]
        module.width = len(cols)

    def kept_share(self, kept_in, kept_out):
        return 0.0  # no weights, no MACs

    def entries(self, module, producers):
        return []


DENSE, GROUPED, DEPTHWISE, PER_CHANNEL, PIECES = Dense(), Grouped(), Depthwise(), PerChannel(), Pieces()
GROUP_NORM, RECURRENT, DENSE_IN_OUT, MULTIHEAD = GroupNormKind(), Recurrent(), DenseInOut(), MultiheadHeads()
KINDS.update({kind.name: kind for kind in (DENSE, DENSE_IN_OUT, GROUPED, DEPTHWISE, PER_CHANNEL, GROUP_NORM, RECURRENT,
                                           PIECES, MULTIHEAD)})

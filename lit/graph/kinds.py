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
- ``pieces``: no tensors, but bounds: a split or slice along the channels (ONNX Split/Slice) whose
  sizes follow the channels each piece keeps.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Literal

import numpy as np
import torch
from torch import nn

from lit.formats.weighted_layers import module_layout
from lit.graph.constants import add_constant_inputs
from lit.significance import patch_activation

Side = Literal["in", "out"]


@dataclass(frozen=True)
class ChannelEntries:
    """The entries of one tensor that hold channels: position p of ``side``'s channels is index p of
    ``axis`` (for a grouped conv's columns: input channel c is column c % (C/g) of group c // (C/g))."""

    tensor: torch.Tensor
    axis: int
    side: Side
    groups: int = 1


def _parameter(t: torch.Tensor | None, *index: tuple[int, list[int]]) -> nn.Parameter | None:
    if t is None:
        return None
    for axis, positions in index:
        t = t.index_select(axis, torch.tensor(positions, dtype=torch.long))
    return nn.Parameter(t.detach().clone(), requires_grad=True)


def _long(positions: list[int]) -> torch.Tensor:
    return torch.tensor(positions, dtype=torch.long)


class LayerKind:
    """The base: a kind's name (what plans record), whether it reads channels through a weight column
    (the backtrace's readers), and the operations every kind provides."""

    name: ClassVar[str]
    reads_channels: ClassVar[bool] = False  # a column per input channel, compared by the criterion
    conv_or_linear: ClassVar[bool] = True  # one of the layers the analyzer reports (not a per-channel op)

    def widths(self, module: nn.Module) -> tuple[int, int]:
        """(input channels, output channels) of ``module`` as it is now."""
        if module_layout(module) == "linear":
            return module.in_features, module.out_features
        return module.in_channels, module.out_channels

    def _set_widths(self, module: nn.Module, inputs: int, outputs: int) -> None:
        if module_layout(module) == "linear":
            module.in_features, module.out_features = inputs, outputs
        else:
            module.in_channels, module.out_channels = inputs, outputs

    def slice(self, module: nn.Module, rows: list[int], cols: list[int]) -> None:
        """Cut ``module`` down, in place, to the kept output positions (rows) and input positions (cols)."""
        raise NotImplementedError

    def zero_inputs(self, module: nn.Module, positions: list[int]) -> None:
        """Zero, in place, every weight that reads input channels ``positions`` (readers only)."""
        raise NotImplementedError(f"a {self.name} layer has no input columns")

    def fold_inputs(self, module: nn.Module, positions: list[int], values: list[float]) -> None:
        """Add, in place, to the layer's bias (given one if it has none) what input channels ``positions`` add to
        every output when each holds its constant of ``values`` (lit.graph.constants; before they are sliced off)."""
        raise NotImplementedError(f"a {self.name} layer cannot fold a constant input into a bias")

    def kept_share(self, kept_in: float, kept_out: float) -> float:
        """The share of the layer's MACs and parameters left when it keeps these shares of its channels."""
        return kept_in * kept_out

    def patches(self, module: nn.Module) -> np.ndarray:
        """A.4 patch activation (F, C/groups) of a reader's weight."""
        raise NotImplementedError(f"a {self.name} layer has no input columns")

    def entries(self, module: nn.Module, producers: bool) -> list[ChannelEntries]:
        """Where the module's tensors hold channels: what reads a channel, and with ``producers`` also
        what makes one (filter rows, biases, per-channel scales) — the groups of sparsity training."""
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"<layer kind {self.name}>"

    def __reduce__(self):  # a kind pickles as its name, so a copied plan still holds the one instance
        return kind_named, (self.name,)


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


class Recurrent(LayerKind):
    """nn.LSTM / nn.GRU (any layer count, either direction count, no projection). Positions: inputs are the
    ``input_size`` features, then each direction's hidden units (what the recurrent weights, and every layer
    after the first, read); outputs are each direction's hidden units. One position is unit j of its direction
    in *every* layer (a module has one ``hidden_size``), so a unit goes only when no layer reads it: the next
    layer's input columns, its own recurrent columns, and the module's readers for the last layer. Every
    direction keeps the same count (the channel graph says so)."""

    name = "recurrent"
    reads_channels = True
    conv_or_linear = False

    @staticmethod
    def _directions(module) -> list[str]:
        return ["", "_reverse"] if module.bidirectional else [""]

    @staticmethod
    def _gates(module) -> int:
        return module.weight_ih_l0.shape[0] // module.hidden_size

    def widths(self, module):
        hidden = module.hidden_size * len(self._directions(module))
        return module.input_size + hidden, hidden

    def _combined(self, module) -> torch.Tensor:
        """|weight| of every gate row (layer-major, then direction) against every input position: layer 0's input
        weights read the features, a later layer's read the units of every direction, the recurrent weights
        their own direction's units. Magnitudes, so two weights on one position (a later layer's input and
        recurrent columns of the same unit) never cancel."""
        size, directions = module.hidden_size, self._directions(module)
        blocks = []
        for layer in range(module.num_layers):
            for d, suffix in enumerate(directions):
                ih = getattr(module, f"weight_ih_l{layer}{suffix}").detach().abs()
                hh = getattr(module, f"weight_hh_l{layer}{suffix}").detach().abs()
                row = torch.zeros(ih.shape[0], module.input_size + size * len(directions))
                if layer == 0:
                    row[:, :module.input_size] = ih
                else:
                    row[:, module.input_size:] = ih
                own = module.input_size + d * size
                row[:, own:own + size] += hh
                blocks.append(row)
        return torch.cat(blocks)

    def slice(self, module, rows, cols):
        size, directions, gates = module.hidden_size, self._directions(module), self._gates(module)
        features = [c for c in cols if c < module.input_size]
        for layer in range(module.num_layers):
            for d, suffix in enumerate(directions):
                units = [r - d * size for r in rows if d * size <= r < (d + 1) * size]
                gate_rows = [g * size + u for g in range(gates) for u in units]
                for kind in ("weight_ih", "weight_hh", "bias_ih", "bias_hh"):
                    tensor = getattr(module, f"{kind}_l{layer}{suffix}", None)
                    if tensor is None:
                        continue
                    index = [(0, gate_rows)]
                    if kind == "weight_ih":
                        index.append((1, features if layer == 0 else rows))  # a later layer reads every kept unit
                    elif kind == "weight_hh":
                        index.append((1, units))
                    setattr(module, f"{kind}_l{layer}{suffix}", _parameter(tensor, *index))
        module.hidden_size = len(rows) // len(directions)
        module.input_size = len(features)
        module._init_flat_weights()  # the parameter list the RNN kernel reads

    def zero_inputs(self, module, positions):
        size, directions = module.hidden_size, self._directions(module)
        features = [p for p in positions if p < module.input_size]
        units = [p - module.input_size for p in positions if p >= module.input_size]  # (direction, unit) positions
        with torch.no_grad():
            for layer in range(module.num_layers):
                for d, suffix in enumerate(directions):
                    ih = getattr(module, f"weight_ih_l{layer}{suffix}")
                    ih.index_fill_(1, _long(features if layer == 0 else units), 0.0)
                    own = [u - d * size for u in units if d * size <= u < (d + 1) * size]
                    getattr(module, f"weight_hh_l{layer}{suffix}").index_fill_(1, _long(own), 0.0)

    def patches(self, module):
        """A.4 per (unit, input position): the unit's gate rows in every layer are its patch, as a kernel is a
        filter's."""
        directions, gates, size = len(self._directions(module)), self._gates(module), module.hidden_size
        combined = self._combined(module)  # (layers * directions * gates * size, inputs)
        per_unit = combined.reshape(module.num_layers, directions, gates, size, -1).permute(1, 3, 4, 0, 2)
        return patch_activation(per_unit.reshape(directions * size, combined.shape[1], -1), "conv", 1)[0]

    def entries(self, module, producers):
        return []  # several tensors per position: sparsity training does not drive recurrent units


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
GROUP_NORM, RECURRENT, DENSE_IN_OUT = GroupNormKind(), Recurrent(), DenseInOut()
KINDS: dict[str, LayerKind] = {kind.name: kind for kind in (DENSE, DENSE_IN_OUT, GROUPED, DEPTHWISE, PER_CHANNEL,
                                                            GROUP_NORM, RECURRENT, PIECES)}


def kind_named(name: str) -> LayerKind:
    """The kind a saved plan names."""
    if name not in KINDS:
        raise KeyError(f"layer kind {name!r} (known: {', '.join(KINDS)})")
    return KINDS[name]

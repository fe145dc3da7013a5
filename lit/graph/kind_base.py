"""What every layer kind is (``lit.graph.kinds`` has the kinds and their registry): ``LayerKind``, the operations
a kind provides, and ``ChannelEntries``, where a module's tensors hold its channels."""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Literal

import numpy as np
import torch
from torch import nn

from lit.formats.weighted_layers import module_layout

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


KINDS: dict[str, LayerKind] = {}  # name -> the one instance of each kind (lit.graph.kinds fills it)


def kind_named(name: str) -> LayerKind:
    """The kind a saved plan names (lit.graph.kinds, which every door imports, has registered them)."""
    if name not in KINDS:
        raise KeyError(f"layer kind {name!r} (known: {', '.join(KINDS)})")
    return KINDS[name]

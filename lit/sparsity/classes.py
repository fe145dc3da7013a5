"""The tensor entries of every prunable channel class: what sparsity training measures and scales.

One slice per tensor that holds channels (the layer kinds' ``entries``: each reader's input
columns, depthwise filters and, with producers, filter rows, biases, BatchNorm scale and shift).
Per class the parts give its norm, its first-order importance from the gradients, and a
per-class multiplication of every entry, in place and deterministic (DDP ranks stay identical).
"""
from __future__ import annotations

import torch
from torch import fx, nn

from lit.graph.channels import ChannelGraph
from lit.graph.tracing import source_module


class ClassSlice:
    """One tensor's entries that belong to channel classes, along one axis (grouped convs: per group)."""

    def __init__(self, param: nn.Parameter, axis: int, classes: torch.Tensor, groups: int = 1):
        self.param, self.axis, self.classes, self.groups = param, axis, classes, groups
        self.held = classes >= 0  # positions that belong to a prunable class

    def _view(self, tensor: torch.Tensor) -> torch.Tensor:
        """(entries along the classes, rest) — for grouped conv columns (F, C/g, k): (C, F/g * k)."""
        if self.groups > 1:  # column c = group c // (C/g), local c % (C/g): rows of that group only
            f, per, *kernel = tensor.shape
            grouped = tensor.reshape(self.groups, f // self.groups, per, -1)
            return grouped.permute(0, 2, 1, 3).reshape(self.groups * per, -1)
        return tensor.movedim(self.axis, 0).reshape(tensor.shape[self.axis], -1)

    def squares(self) -> torch.Tensor:
        return self._view(self.param.detach()).double().pow(2).sum(1)

    def gradient_dot(self) -> torch.Tensor | None:
        """Per position, sum of gradient x weight: the first-order change of the loss per unit of scaling the
        channel, so removing it changes the loss by about minus this (Molchanov et al. 2019)."""
        grad = self.param.grad
        if grad is None:
            return None
        return self._view(grad.detach().double() * self.param.detach().double()).sum(1)

    def zero(self, positions: torch.Tensor) -> None:
        """Set the entries at ``positions`` (along the classes' axis; not for grouped columns) to zero."""
        with torch.no_grad():
            self.param.index_fill_(self.axis, positions, 0.0)

    def scale(self, factors: torch.Tensor) -> None:
        with torch.no_grad():
            if self.groups > 1:
                f, per = self.param.shape[:2]
                factor = factors.reshape(self.groups, 1, per, *[1] * (self.param.dim() - 2))
                view = self.param.view(self.groups, f // self.groups, per, *self.param.shape[2:])
                view.mul_(factor.to(self.param.dtype))
            else:
                shape = [1] * self.param.dim()
                shape[self.axis] = -1
                self.param.mul_(factors.reshape(shape).to(self.param.dtype))


FLUSH_EVERY = 256


def flush_tiny(param: nn.Parameter) -> None:
    """Zero entries 2^80 below the tensor's largest: entries no gradient restores (rows of filters nothing
    reads any more) can be scaled until they are subnormal, and subnormal weights make a CPU run the
    unpruned model ~2.4x slower (measured, ONNX Runtime). They cannot move any float32 sum their
    tensor's largest entry takes part in."""
    with torch.no_grad():
        magnitude = param.abs()
        param.masked_fill_(magnitude < float(magnitude.max()) * 2.0**-80, 0.0)


class ClassParts:
    """Every tensor entry of every prunable class of ``graph`` (classes numbered by ``index``)."""

    def __init__(self, gm: fx.GraphModule, graph: ChannelGraph, index: dict[int, int], include_producers: bool,
                 model: nn.Module | None = None):
        """``model``: the tensors of another copy of the traced model (same module names and shapes)."""
        self.count = len(index)
        self.slices: list[ClassSlice] = []
        for use in graph.layers.values():
            module = model.get_submodule(use.name) if model is not None else source_module(gm, use.name)
            for entry in use.kind.entries(module, include_producers):
                ids = use.inputs if entry.side == "in" else use.outputs
                classes = torch.tensor([index.get(graph.find(i), -1) for i in ids], dtype=torch.long)
                self.slices.append(ClassSlice(entry.tensor, entry.axis, classes, entry.groups))
        pieces = torch.zeros(self.count, dtype=torch.float64)  # per class: how many tensors hold it
        for part in self.slices:
            pieces.index_add_(0, part.classes[part.held], torch.ones(int(part.held.sum()), dtype=torch.float64))
        self.sqrt_pieces = pieces.sqrt()
        self.params = list({id(part.param): part.param for part in self.slices}.values())
        self._scaling: tuple[torch.Tensor, list] | None = None  # the last factors, and what they touch (scale)
        self._calls = 0

    def _per_class(self, values) -> torch.Tensor:
        total = torch.zeros(self.count, dtype=torch.float64)
        for part in self.slices:
            value = values(part)
            if value is not None:
                total.index_add_(0, part.classes[part.held], value[part.held])
        return total

    def norms(self) -> torch.Tensor:
        """Per class, the L2 norm of all its entries (0 exactly when the class is at zero)."""
        return self._per_class(ClassSlice.squares).sqrt()

    def relative_norms(self) -> torch.Tensor:
        """Per class, sqrt(sum over its tensors of (its norm there / that tensor's RMS class norm)^2): measured
        against each layer's own scale, because a layer followed by BatchNorm computes the same function at
        any scale."""
        def relative(part: ClassSlice) -> torch.Tensor:
            squares = part.squares()
            alive = squares[part.held & (squares > 0)]
            return squares / alive.mean() if len(alive) else squares
        return self._per_class(relative).sqrt()

    def gradient_dots(self) -> torch.Tensor:
        """Per class, sum of gradient x weight over every entry: minus the loss change of removing it, to
        first order (zero for every class where no gradient is at hand)."""
        return self._per_class(ClassSlice.gradient_dot)

    def scale(self, factors: torch.Tensor) -> None:
        """Multiply every entry of class k by ``factors[k]``, then flush subnormal leftovers. A training calls this
        after every step with factors that change only while classes fade out (the recovery's are all 0 or 1):
        which tensors to touch, and how, is worked out when they change; the flush runs then too, and every
        ``FLUSH_EVERY`` calls (weight decay takes millions of steps to make a weight subnormal)."""
        if self._scaling is None or not torch.equal(self._scaling[0], factors):
            work = []
            for part in self.slices:
                column = torch.ones(len(part.classes), dtype=torch.float64)
                column[part.held] = factors[part.classes[part.held]]
                if not bool((column == 1).all()):
                    only_zeros = part.groups == 1 and bool(((column == 0) | (column == 1)).all())
                    work.append((part, column, (column == 0).nonzero().flatten() if only_zeros else None))
            self._scaling, self._calls = (factors.clone(), work), 0
        self._calls += 1
        for part, column, zeros in self._scaling[1]:
            if zeros is None:
                part.scale(column)
            else:  # zeros alone (the recovery's case): those entries only
                part.zero(zeros)
        if self._calls == 1 or self._calls % FLUSH_EVERY == 0:
            for param in {id(part.param): part.param for part, _, _ in self._scaling[1]}.values():  # once each
                flush_tiny(param)

"""Channel-class sparsity training (DESIGN.md, sparsity): proximal group lasso over the channel
classes of LIT's channel graph, so that whole classes reach exact zeros that ``lit prune``
then removes without changing the output.

One group per prunable channel class: every weight that reads it (each reader's input
column, depthwise filters) and, with ``include_producers``, what makes it (filter rows,
biases, BatchNorm scale and shift). After each optimizer step::

    sparsity = lit.sparsity.ChannelSparsity(model, example, strength=1e-3)
    ...
    optimizer.step()
    sparsity.step(lr)             # group soft-thresholding: w_g *= max(0, 1 - strength*lr*sqrt(|g|) / ||w_g||)
    print(sparsity.summary())     # share of classes at zero, MACs a prune would leave

Frozen classes (model inputs and outputs, unknown ops) are never penalized. The step is
deterministic arithmetic on the parameters, so DistributedDataParallel ranks, whose
parameters are identical after every optimizer step, stay bit-identical.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from lit.graph import ChannelGraph, LayerUse, build_channel_graph
from lit.layers import module_layout
from lit.trace import source_module, trace


@dataclass
class SparsitySummary:
    classes: int  # prunable channel classes
    zero_classes: int  # classes whose every reader weight is exactly zero
    macs_before: int
    macs_if_pruned: int  # what `lit prune` at a threshold only exact zeros pass would leave
    strength: float

    @property
    def zero_share(self) -> float:
        return self.zero_classes / self.classes if self.classes else 0.0

    def __str__(self) -> str:
        return (f"{self.zero_classes}/{self.classes} channel classes at zero ({100 * self.zero_share:.0f}%), "
                f"MACs if pruned {self.macs_if_pruned / max(1, self.macs_before):.0%} of {self.macs_before:,}, "
                f"strength {self.strength:.3g}")


class _Slices:
    """One parameter's entries that belong to channel classes, along one axis (grouped convs: per group)."""

    def __init__(self, param: nn.Parameter, axis: int, classes: torch.Tensor, groups: int = 1):
        self.param, self.axis, self.classes, self.groups = param, axis, classes, groups

    def _view(self, tensor: torch.Tensor) -> torch.Tensor:
        """(entries along the classes, rest) — for grouped conv columns (F, C/g, k): (C, F/g * k)."""
        if self.groups > 1:  # column c = group c // (C/g), local c % (C/g): rows of that group only
            f, per, *kernel = tensor.shape
            grouped = tensor.reshape(self.groups, f // self.groups, per, -1)
            return grouped.permute(0, 2, 1, 3).reshape(self.groups * per, -1)
        return tensor.movedim(self.axis, 0).reshape(tensor.shape[self.axis], -1)

    def squares(self) -> torch.Tensor:
        return self._view(self.param.detach()).double().pow(2).sum(1)

    def sizes(self) -> torch.Tensor:
        return torch.full((len(self.classes),), self._view(self.param.detach()).shape[1], dtype=torch.float64)

    def scale(self, factors: torch.Tensor) -> None:
        with torch.no_grad():
            shape = [1] * self.param.dim()
            if self.groups > 1:
                f, per = self.param.shape[:2]
                factor = factors.reshape(self.groups, 1, per, *[1] * (self.param.dim() - 2))
                view = self.param.view(self.groups, f // self.groups, per, *self.param.shape[2:])
                view.mul_(factor.to(self.param.dtype))
                return
            shape[self.axis] = -1
            self.param.mul_(factors.reshape(shape).to(self.param.dtype))


class ChannelSparsity:
    """Proximal group lasso over channel classes; see the module docstring."""

    def __init__(self, model: nn.Module, example: torch.Tensor, strength: float = 1e-3,
                 include_producers: bool = False, target_macs: float | None = None, steer_every: int = 50):
        self.model = model.module if isinstance(model, nn.parallel.DistributedDataParallel) else model
        self.example = example
        self.strength = float(strength)
        self.target_macs, self.steer_every, self.steps = target_macs, steer_every, 0
        was_training = self.model.training
        gm = trace(self.model.eval(), example)
        self.model.train(was_training)
        graph = build_channel_graph(gm)
        self.classes = self._prunable_classes(graph)
        self.readers: list[_Slices] = []
        self.producers: list[_Slices] = []
        for use in graph.layers.values():
            self._collect(gm, graph, use, include_producers)
        sizes = torch.zeros(len(self.classes), dtype=torch.float64)
        for part in self.readers + self.producers:
            mask = part.classes >= 0
            sizes.index_add_(0, part.classes[mask], part.sizes()[mask])
        self.sqrt_sizes = sizes.sqrt()

    @staticmethod
    def _prunable_classes(graph: ChannelGraph) -> dict[int, int]:
        frozen = graph.frozen_classes()
        roots = sorted({graph.find(i) for use in graph.layers.values() for i in use.inputs} - set(frozen))
        return {root: index for index, root in enumerate(roots)}

    def _index(self, graph: ChannelGraph, ids: list[int]) -> torch.Tensor:
        return torch.tensor([self.classes.get(graph.find(i), -1) for i in ids], dtype=torch.long)

    def _collect(self, gm, graph: ChannelGraph, use: LayerUse, include_producers: bool) -> None:
        module = source_module(gm, use.name)
        layout = module_layout(module)
        if use.role in ("dense", "grouped"):
            groups = module.groups if use.role == "grouped" else 1
            axis = 0 if layout == "transposed" else 1
            self.readers.append(_Slices(module.weight, axis, self._index(graph, use.inputs), groups))
            if include_producers:
                rows = self._index(graph, use.outputs)
                self.producers.append(_Slices(module.weight, 1 if layout == "transposed" else 0, rows))
                if module.bias is not None:
                    self.producers.append(_Slices(module.bias, 0, rows))
        elif use.role == "depthwise":
            self.readers.append(_Slices(module.weight, 0, self._index(graph, use.inputs)))
            if include_producers and module.bias is not None:
                self.producers.append(_Slices(module.bias, 0, self._index(graph, use.inputs)))
        elif use.role == "per_channel" and include_producers:
            for param in (getattr(module, "weight", None), getattr(module, "bias", None)):
                if isinstance(param, nn.Parameter):
                    self.producers.append(_Slices(param, 0, self._index(graph, use.inputs)))

    def group_norms(self) -> torch.Tensor:
        squares = torch.zeros(len(self.classes), dtype=torch.float64)
        for part in self.readers + self.producers:
            mask = part.classes >= 0
            squares.index_add_(0, part.classes[mask], part.squares()[mask])
        return squares.sqrt()

    def step(self, lr: float) -> None:
        """The proximal step of group lasso; call it right after ``optimizer.step()``."""
        if not self.classes:
            return
        norms = self.group_norms()
        threshold = self.strength * float(lr) * self.sqrt_sizes
        factors = torch.where(norms > threshold, 1.0 - threshold / norms.clamp_min(1e-300), torch.zeros_like(norms))
        for part in self.readers + self.producers:
            column = torch.ones(len(part.classes), dtype=torch.float64)
            mask = part.classes >= 0
            column[mask] = factors[part.classes[mask]]
            part.scale(column)
        self.steps += 1
        if self.target_macs is not None and self.steps % self.steer_every == 0:
            self._steer()

    def _steer(self) -> None:
        """Multiplicative steering of the strength towards the requested share of MACs left."""
        now = self.summary()
        self.strength *= 1.25 if now.macs_if_pruned > self.target_macs * now.macs_before else 0.8

    def summary(self) -> SparsitySummary:
        from lit.prune import count_macs, plan_macs, plan as make_plan

        was_training = self.model.training
        try:
            gm = trace(self.model.eval(), self.example)
            the_plan = make_plan(gm, threshold=1e-12, round_to=1)
            zero = int((self.group_norms() == 0).sum())
            return SparsitySummary(len(self.classes), zero, count_macs(gm), plan_macs(gm, the_plan), self.strength)
        finally:
            self.model.train(was_training)


def zero_share(model: nn.Module, example: torch.Tensor) -> float:
    """Convenience: the share of prunable channel classes of ``model`` that are exactly zero."""
    return ChannelSparsity(model, example).summary().zero_share


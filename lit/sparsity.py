"""Channel-class sparsity training (docs/design.md, "Sparsity training"): proximal group lasso over the channel
classes of LIT's channel graph, so that whole classes reach exact zeros that ``lit prune``
then removes without changing the output.

One group per prunable channel class: every weight that reads it (each reader's input
column, depthwise filters) and, with ``include_producers``, what makes it (filter rows,
biases, BatchNorm scale and shift). After each optimizer step::

    sparsity = lit.sparsity.ChannelSparsity(model, example, strength=20)
    ...
    optimizer.step()
    sparsity.step(lr)             # group soft-thresholding: w_g *= max(0, 1 - strength*lr*sqrt(k_g) / r_g)
    print(sparsity.summary())     # share of classes at zero, MACs a prune would leave

r_g is the class's norm measured piece by piece against each layer's own scale (the RMS
class norm of that weight; ``relative_norms``) and k_g the number of pieces, so a typical
class shrinks by strength*lr of its layer's scale per step, and the weakest reach zero
first. A class at zero stays at zero. ``settle(threshold)`` zeroes what ``lit prune
--thresh threshold`` would still remove, for the last stretch of training and after it.

Frozen classes (model inputs and outputs, unknown ops) are never penalized. The step is
deterministic arithmetic on the parameters, so DistributedDataParallel ranks, whose
parameters are identical after every optimizer step, stay bit-identical. ``target_macs``
(a share of the original's) may be changed between steps, e.g. lowered on a schedule.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from lit.backtrace import Usage, backtrace
from lit.channels import LayerUse
from lit.graph import build_channel_graph, trace_for_channels
from lit.macs import count_macs, plan_macs
from lit.modes import evaluating
from lit.planner import Planner
from lit.significance import DEFAULT_THRESHOLD
from lit.trace import source_module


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


def _flush_tiny(param: nn.Parameter) -> None:
    """Zero entries 2^80 below the tensor's largest: the shrink keeps scaling entries no gradient restores
    (rows of filters nothing reads any more) until they are subnormal, and subnormal weights make a CPU
    run the unpruned model ~2.4x slower (measured, ONNX Runtime). They cannot move any float32 sum
    their tensor's largest entry takes part in."""
    with torch.no_grad():
        magnitude = param.abs()
        param.masked_fill_(magnitude < float(magnitude.max()) * 2.0**-80, 0.0)


class ChannelSparsity:
    """Proximal group lasso over channel classes; see the module docstring."""

    def __init__(self, model: nn.Module, example: torch.Tensor, strength: float = 20.0,
                 include_producers: bool = False, target_macs: float | None = None, steer_every: int = 50):
        self.model = model.module if isinstance(model, nn.parallel.DistributedDataParallel) else model
        self.strength = float(strength)
        self.target_macs, self.steer_every, self.steps = target_macs, steer_every, 0
        with evaluating(self.model):
            self.gm = trace_for_channels(self.model, example)  # shares the model's modules: sees every update
        self.graph = build_channel_graph(self.gm)
        self.classes = {root: index for index, root in enumerate(self.graph.prunable_classes())}
        self.parts: list[_Slices] = []  # every tensor entry that holds a class
        for use in self.graph.layers.values():
            self._collect(use, include_producers)
        pieces = torch.zeros(len(self.classes), dtype=torch.float64)  # per class: how many weights hold it
        for part in self.parts:
            held = part.classes[part.classes >= 0]
            pieces.index_add_(0, held, torch.ones(len(held), dtype=torch.float64))
        self.sqrt_pieces = pieces.sqrt()
        self.dead = torch.zeros(len(self.classes), dtype=torch.bool)  # at zero, and kept there

    def _index(self, ids: list[int]) -> torch.Tensor:
        return torch.tensor([self.classes.get(self.graph.find(i), -1) for i in ids], dtype=torch.long)

    def _collect(self, use: LayerUse, include_producers: bool) -> None:
        """One slice of class entries per tensor of ``use`` that holds channels (its kind says which)."""
        module = source_module(self.gm, use.name)
        for entry in use.kind.entries(module, include_producers):
            classes = self._index(use.inputs if entry.side == "in" else use.outputs)
            self.parts.append(_Slices(entry.tensor, entry.axis, classes, entry.groups))

    def group_norms(self) -> torch.Tensor:
        """Per class, the L2 norm of all its weights (0 exactly when the class is at zero)."""
        squares = torch.zeros(len(self.classes), dtype=torch.float64)
        for part in self.parts:
            mask = part.classes >= 0
            squares.index_add_(0, part.classes[mask], part.squares()[mask])
        return squares.sqrt()

    def relative_norms(self) -> torch.Tensor:
        """Per class, sqrt(sum over its pieces of (its norm in the piece / the piece's RMS class norm)^2).

        Measured against each layer's own scale, because a layer followed by BatchNorm computes the same
        function at any scale: an absolute penalty only shrinks whole layers (and, under Adam, whose step
        does not shrink with them, ends in noise) instead of choosing channels within them."""
        relative = torch.zeros(len(self.classes), dtype=torch.float64)
        for part in self.parts:
            mask = part.classes >= 0
            squares = part.squares()[mask]
            alive = squares[squares > 0]
            if len(alive):
                relative.index_add_(0, part.classes[mask], squares / alive.mean())
        return relative.sqrt()

    def step(self, lr: float) -> None:
        """The proximal step of group lasso; call it right after ``optimizer.step()``."""
        if not self.classes:
            return
        norms = self.relative_norms()
        threshold = self.strength * float(lr) * self.sqrt_pieces
        factors = torch.where(norms > threshold, 1.0 - threshold / norms.clamp_min(1e-300), torch.zeros_like(norms))
        self.dead |= factors == 0
        self._scale(factors.masked_fill(self.dead, 0.0))
        self.steps += 1
        if self.target_macs is not None and self.steps % self.steer_every == 0:
            self._steer()

    def _scale(self, factors: torch.Tensor) -> None:
        for part in self.parts:
            column = torch.ones(len(part.classes), dtype=torch.float64)
            mask = part.classes >= 0
            column[mask] = factors[part.classes[mask]]
            part.scale(column)
        for param in {id(part.param): part.param for part in self.parts}.values():  # once each, shared or not
            _flush_tiny(param)

    def settle(self, threshold: float = DEFAULT_THRESHOLD) -> int:
        """Set to zero (and keep there) every class that ``lit prune --thresh threshold`` would remove, so
        that prune changes nothing. Call it for the last stretch of training (the network adapts to the
        removal while it trains on) and once after the last step. Returns how many classes it zeroed."""
        removed, _ = backtrace(Usage(self.gm, self.graph), self.graph, threshold)  # today's weights
        newly = [self.classes[root] for root in removed if root in self.classes and not self.dead[self.classes[root]]]
        if newly:
            self.dead[torch.tensor(newly, dtype=torch.long)] = True
            self._scale((~self.dead).double())
        return len(newly)

    def _steer(self) -> None:
        """Multiplicative steering of the strength towards the requested share of MACs left: up by a quarter
        while above it; halved once there, so that training then recovers under a near-zero penalty
        (classes at zero stay at zero)."""
        now = self.summary()
        self.strength *= 1.25 if now.macs_if_pruned > self.target_macs * now.macs_before else 0.5

    def summary(self) -> SparsitySummary:
        # the traced copy shares the model's weights; the channel graph depends on the structure only
        the_plan = Planner(self.gm, graph=self.graph).plan(threshold=1e-12, round_to=1)
        zero = int((self.group_norms() == 0).sum())
        return SparsitySummary(len(self.classes), zero, count_macs(self.gm), plan_macs(self.gm, the_plan),
                               self.strength)


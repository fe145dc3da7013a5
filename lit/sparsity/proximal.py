"""The expert mode: proximal group lasso at a fixed strength (``ChannelPenalty(model, example, strength=S)``).

After each optimizer step every class's entries shrink by ``1 - strength * lr * sqrt(k) / r``, r its
norm relative to each layer's own scale and k the number of tensors holding it (zero where that
is negative). Its effect depends on the learning rate, the optimizer and the number of steps, which
is why the default is the schedule (``lit.sparsity.schedule``): measured in issue 19, no single
strength kept accuracy across Adam and SGD loops.
"""
from __future__ import annotations

import torch
from torch import nn

from lit.errors import LitError
from lit.rules import RuleTable
from lit.sparsity.base import ChannelTraining, SparsitySummary
from lit.sparsity.classes import ClassParts


def shrink_factors(parts: ClassParts, strength: float, lr: float) -> torch.Tensor:
    """Per class, the factor of one proximal step of group lasso (0: the class reaches zero)."""
    norms = parts.relative_norms()
    threshold = strength * float(lr) * parts.sqrt_pieces
    return torch.where(norms > threshold, 1.0 - threshold / norms.clamp_min(1e-300), torch.zeros_like(norms))


class ChannelPenalty(ChannelTraining):
    """The expert mode: after each optimizer step, ``step(lr)`` shrinks every channel class by one proximal
    step of group lasso at ``strength`` (no target, no schedule: the effect depends on the learning rate,
    the optimizer and the steps). ``include_producers``: also shrink what makes a class (filters, biases,
    BatchNorm); ``rules``: as for ``ChannelSparsity``. A class that reaches zero is kept there."""

    def __init__(self, model: nn.Module, example: torch.Tensor, strength: float, *, include_producers: bool = False,
                 rules: RuleTable | None = None):
        if isinstance(strength, bool) or not isinstance(strength, int | float) or strength < 0:
            raise LitError(f"strength must be a number >= 0, got {strength!r}")
        self.strength = float(strength)
        super().__init__(model, example, include_producers, rules)

    def step(self, lr: float | None = None) -> None:
        """Call right after ``optimizer.step()`` with the optimizer's current learning rate."""
        super().step(lr)

    def _step(self, lr: float | None) -> None:
        if lr is None:
            raise LitError("ChannelPenalty needs the optimizer's current learning rate: step(lr)")
        factors = shrink_factors(self.parts, self.strength, lr)
        self.dead |= factors == 0
        self.parts.scale(factors.masked_fill(self.dead, 0.0))

    def summary(self) -> SparsitySummary:
        return self._summary(self.strength, None)

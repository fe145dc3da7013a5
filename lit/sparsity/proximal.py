"""The expert mode: proximal group lasso at a fixed strength (``ChannelSparsity(..., strength=S)``).

After each optimizer step every class's entries shrink by ``1 - strength * lr * sqrt(k) / r``, r its
norm relative to each layer's own scale and k the number of tensors holding it (zero where that
is negative). Its effect depends on the learning rate, the optimizer and the number of steps, which
is why the default is the schedule (``lit.sparsity.schedule``): measured in issue 19, no single
strength kept accuracy across Adam and SGD loops.
"""
from __future__ import annotations

import torch

from lit.sparsity.classes import ClassParts


def shrink_factors(parts: ClassParts, strength: float, lr: float) -> torch.Tensor:
    """Per class, the factor of one proximal step of group lasso (0: the class reaches zero)."""
    norms = parts.relative_norms()
    threshold = strength * float(lr) * parts.sqrt_pieces
    return torch.where(norms > threshold, 1.0 - threshold / norms.clamp_min(1e-300), torch.zeros_like(norms))

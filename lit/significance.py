"""Appendix A.4 on one weight tensor: patch, channel and filter activation and significance.

Pure maths, no I/O. Every other part of LIT (report, viewer, pruner) calls this module.

For a layer with F filters and C input channels in ``groups`` groups, in the
filter-major layout ``W[f, c_local, *kernel]`` (c_local indexes the C/groups channels
of filter f's group):

    A[f, c] = sum |W[f, c, ...]|        patch activation
    A_c     = sum_f A[f, c]             over the filters whose group contains c
    A_f     = sum_c A[f, c]
    M_c     = A_c / max A_c,  M_f = A_f / max A_f   (0 for an all-zero layer)

A channel or filter is unused when its significance is strictly below the threshold.
Non-finite weights are left out of the sums and counted; a channel or filter that holds
one is never reported unused, since nothing can be said about it.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from lit.errors import LitError

Layout = Literal["conv", "transposed", "linear"]
DEFAULT_THRESHOLD = 0.05
_CHUNK_ELEMENTS = 1 << 21  # bounds the temporary |W| copy to ~8 MB per step (and keeps it in cache)


@dataclass(frozen=True)
class Significance:
    """Per-layer result of A.4; arrays are float64 numpy."""

    patch_activation: np.ndarray  # (F, C // groups)
    channel_activation: np.ndarray  # (C,)
    filter_activation: np.ndarray  # (F,)
    channel_significance: np.ndarray  # (C,)
    filter_significance: np.ndarray  # (F,)
    groups: int
    nonfinite_weights: int
    nonfinite_channels: np.ndarray  # bool (C,)
    nonfinite_filters: np.ndarray  # bool (F,)

    def unused_channels(self, threshold: float = DEFAULT_THRESHOLD) -> np.ndarray:
        return np.flatnonzero((self.channel_significance < threshold) & ~self.nonfinite_channels)

    def unused_filters(self, threshold: float = DEFAULT_THRESHOLD) -> np.ndarray:
        return np.flatnonzero((self.filter_significance < threshold) & ~self.nonfinite_filters)


def check_threshold(threshold: float) -> float:
    if not 0.0 <= threshold <= 1.0:
        raise LitError(f"--thresh must lie in [0, 1], got {threshold}")
    return threshold


def all_finite(tensor: torch.Tensor) -> bool:
    """True when no NaN/Inf: min and max carry them, in one pass and without a mask copy."""
    if tensor.numel() == 0 or not tensor.is_floating_point():
        return True
    low, high = torch.aminmax(tensor.detach())
    return bool(torch.isfinite(low) and torch.isfinite(high))


def filter_major(weight: torch.Tensor, layout: Layout, groups: int = 1) -> torch.Tensor:
    """Return the weight as (F, C // groups, *kernel) whatever the layer kind."""
    if layout == "linear":
        return weight.reshape(weight.shape[0], weight.shape[1], 1, 1)
    if layout == "conv":
        return weight
    if layout == "transposed":  # stored as (C, F // groups, *kernel)
        c, f_per_group, *kernel = weight.shape
        w = weight.reshape(groups, c // groups, f_per_group, *kernel).transpose(1, 2)
        return w.reshape(groups * f_per_group, c // groups, *kernel)
    raise ValueError(f"unknown layout {layout!r}")


def patch_activation(weight: torch.Tensor, layout: Layout, groups: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """A[f, c] over finite weights, and the bool mask of patches that hold a non-finite weight."""
    w = filter_major(torch.as_tensor(weight).detach(), layout, groups)
    w = w.reshape(w.shape[0], w.shape[1], -1)
    filters, channels, kernel = w.shape
    step = max(1, _CHUNK_ELEMENTS // max(1, channels * kernel))
    fast_dtype = torch.float64 if w.dtype == torch.float64 else torch.float32
    activation = torch.empty((filters, channels), dtype=fast_dtype)
    scratch = torch.empty((min(step, filters), channels, kernel), dtype=fast_dtype)  # reused: stays in cache
    for start in range(0, filters, step):  # patch sums of a few weights are exact enough in fp32
        block = w[start : start + step]
        magnitude = scratch[: block.shape[0]]
        torch.abs(block.to(fast_dtype), out=magnitude)
        torch.sum(magnitude, dim=2, out=activation[start : start + step])
    activation = activation.to(torch.float64)
    nonfinite = torch.zeros((filters, channels), dtype=torch.bool)
    if all_finite(activation):
        return activation.numpy(), nonfinite.numpy()
    for f in torch.nonzero(~torch.isfinite(activation).all(dim=1)).flatten().tolist():
        row = w[f].to(torch.float64)  # NaN/Inf weights (or fp32 overflow): redo this filter exactly
        bad = ~torch.isfinite(row)
        nonfinite[f] = bad.any(dim=1)
        activation[f] = row.masked_fill(bad, 0.0).abs_().sum(dim=1)
    return activation.numpy(), nonfinite.numpy()


def _normalize(activation: np.ndarray) -> np.ndarray:
    peak = activation.max() if activation.size else 0.0
    if not np.isfinite(peak) or peak <= 0.0:
        return np.zeros_like(activation)
    return activation / peak


def significance_from_patches(patches: np.ndarray, groups: int = 1, nonfinite_patches: np.ndarray | None = None) -> Significance:
    """A.4 from a patch-activation matrix (F, C // groups); used again by the pruner on kept filters."""
    filters, channels_per_group = patches.shape
    if filters % groups:
        raise ValueError(f"{filters} filters do not split into {groups} groups")
    grouped = patches.reshape(groups, filters // groups, channels_per_group)
    channel_activation = grouped.sum(axis=1).reshape(-1)
    filter_activation = patches.sum(axis=1)
    if nonfinite_patches is None:
        nonfinite_patches = np.zeros_like(patches, dtype=bool)
    bad = nonfinite_patches.reshape(groups, filters // groups, channels_per_group)
    return Significance(
        patch_activation=patches,
        channel_activation=channel_activation,
        filter_activation=filter_activation,
        channel_significance=_normalize(channel_activation),
        filter_significance=_normalize(filter_activation),
        groups=groups,
        nonfinite_weights=0,
        nonfinite_channels=bad.any(axis=1).reshape(-1),
        nonfinite_filters=nonfinite_patches.any(axis=1),
    )


def significance(weight: torch.Tensor | np.ndarray, layout: Layout = "conv", groups: int = 1) -> Significance:
    """A.4 for one layer's weight tensor in its native layout (see ``filter_major``)."""
    weight = torch.as_tensor(weight).detach()
    if weight.dim() < 2:
        raise ValueError(f"a weight needs at least 2 dimensions, got shape {tuple(weight.shape)}")
    patches, nonfinite = patch_activation(weight, layout, groups)
    result = significance_from_patches(patches, groups, nonfinite)
    count = int((~torch.isfinite(weight)).sum()) if nonfinite.any() else 0
    return Significance(**{**result.__dict__, "nonfinite_weights": count})

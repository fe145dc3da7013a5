"""LIT's own architectures. A LIT checkpoint names one of these; nothing else is ever built from a file."""
from __future__ import annotations

from torch import nn

from lit.errors import LitError
from lit.models.hourglass import StackedHourglass

REGISTRY: dict[str, type[nn.Module]] = {"StackedHourglass": StackedHourglass}


def build(architecture: str, config: dict) -> nn.Module:
    cls = REGISTRY.get(architecture)
    if cls is None:
        known = ", ".join(sorted(REGISTRY))
        raise LitError(f"unknown architecture {architecture!r} in checkpoint (LIT knows: {known})")
    try:
        return cls(**config)
    except (TypeError, ValueError) as exc:
        raise LitError(f"invalid {architecture} config in checkpoint: {exc}") from exc

"""A model's output, whatever its structure (a tensor, tuples, lists, dicts, NamedTuples, nested):
its tensor leaves, in order, each with a name. Prune, merge, export and check all compare leaves."""
from __future__ import annotations

import torch
from torch.utils import _pytree as pytree


def _key_text(key) -> str:
    for attr in ("key", "idx", "name"):
        if hasattr(key, attr):
            return str(getattr(key, attr))
    return str(key)


def named_leaves(output) -> list[tuple[str, torch.Tensor]]:
    """(name, tensor) per tensor leaf: ``output`` for a lone tensor, ``output_0``... for a tuple,
    dict keys joined by ``.`` for dicts (``out``, ``aux.0``)."""
    if isinstance(output, torch.Tensor):
        return [("output", output)]
    leaves, _ = pytree.tree_flatten_with_path(output)
    named = []
    for path, leaf in leaves:
        if not isinstance(leaf, torch.Tensor):
            continue
        parts = [_key_text(k) for k in path]
        if parts and all(p.isdigit() for p in parts[:1]):
            name = "output_" + "_".join(parts)
        else:
            name = ".".join(parts) or "output"
        named.append((name, leaf))
    return named


def leaves(output) -> list[torch.Tensor]:
    return [t for _, t in named_leaves(output)]


def max_relative_change(reference, candidate) -> float:
    """max |a - b| / max |a| over every leaf (inf when the structures or shapes differ)."""
    if not same_structure(reference, candidate):
        return float("inf")
    worst = 0.0
    for a, b in zip(leaves(reference), leaves(candidate)):
        if a.numel() == 0:
            continue
        a64, b64 = a.detach().double(), b.detach().double()
        worst = max(worst, float((a64 - b64).abs().max() / a64.abs().max().clamp_min(1e-30)))
    return worst


def same_structure(reference, candidate) -> bool:
    ref, got = leaves(reference), leaves(candidate)
    return len(ref) == len(got) and all(a.shape == b.shape for a, b in zip(ref, got))

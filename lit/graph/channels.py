"""The channel graph's data model: channel ids, the classes that tie them, the layers that hold them.

A leaf module (docs/design.md, "The channel graph"): the walk that fills a ``ChannelGraph``
(``lit.graph.channel_graph``), the op rules (``lit.rules``), the pruner and sparsity training all read these
types; nothing here knows about torch.fx or about any op.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from lit.graph.kinds import LayerKind


@dataclass
class Channels:
    """The channel ids of one tensor, and the dimension they sit on (1 for NCHW)."""

    ids: list[int]
    dim: int = 1


@dataclass
class LayerUse:
    """A module the pruner may slice: its kind, and the channel ids at each position of its input and
    output (on dimension ``dim`` of both: a Linear on (N, L, C) has dim 2)."""

    name: str
    kind: LayerKind
    inputs: list[int]
    outputs: list[int]
    dim: int = 1


class UnionFind:
    """Disjoint sets over 0..n-1; the smallest member is each set's root."""

    def __init__(self, size: int = 0):
        self.parent = list(range(size))

    def add(self, count: int) -> list[int]:
        start = len(self.parent)
        self.parent.extend(range(start, start + count))
        return list(range(start, start + count))

    def find(self, i: int) -> int:
        while self.parent[i] != i:
            self.parent[i] = self.parent[self.parent[i]]
            i = self.parent[i]
        return i

    def union(self, a: int, b: int) -> None:
        ra, rb = self.find(a), self.find(b)
        if ra != rb:
            self.parent[max(ra, rb)] = min(ra, rb)


@dataclass
class ChannelGraph:
    """Every channel id of a model, the classes that tie them (a class is pruned as one), the channels
    that must be kept and why, and the sliceable layers."""

    ids: UnionFind = field(default_factory=UnionFind)  # every channel id; tied ids share a class
    frozen: dict[int, str] = field(default_factory=dict)  # id -> why it must be kept
    layers: dict[str, LayerUse] = field(default_factory=dict)
    spaces: dict[str, list[int]] = field(default_factory=dict)  # producer module -> its filters' ids
    equal: list[list[list[int]]] = field(default_factory=list)  # segments that must keep equal widths (groups)
    sized_attributes: list[tuple[str, str, list[int]]] = field(default_factory=list)  # (module, int attribute,
    # the ids it counts): a size the module's forward() reads from that attribute (a reshape's num_heads, GPT-2
    # Conv1D's nf, the part width a chunk's module stores: C2f's self.c); the plan sets it to the kept count

    def fresh(self, count: int) -> list[int]:
        return self.ids.add(count)

    def find(self, i: int) -> int:
        return self.ids.find(i)

    def tie(self, a: list[int], b: list[int]) -> None:
        for x, y in zip(a, b):
            self.ids.union(x, y)

    def tie_all(self, ids: list[int]) -> None:
        """One class of all of ``ids`` (a head, a GroupNorm group, a pixel-shuffle block: they go together)."""
        self.tie(ids[:1] * max(0, len(ids) - 1), ids[1:])

    def freeze(self, ids: list[int], why: str) -> None:
        for i in ids:
            self.frozen.setdefault(i, why)

    def frozen_classes(self) -> dict[int, str]:
        """Root -> reason, after all ties are made."""
        found: dict[int, str] = {}
        for i, why in self.frozen.items():
            found.setdefault(self.find(i), why)
        return found

    def prunable_classes(self) -> list[int]:
        """The classes some sliceable layer reads that nothing froze, in id order."""
        frozen = self.frozen_classes()
        return sorted({self.find(i) for use in self.layers.values() for i in use.inputs} - set(frozen))

"""Plans from the backtrace: rounding widths, equal group widths, and the budget search.

``Planner`` holds what every plan of one traced model needs (the channel graph and each reader's
importance matrix), so plans for many thresholds are cheap: the budget search and the viewer's
pruning curve ask for dozens.
"""
from __future__ import annotations

import math
from functools import cached_property

import numpy as np
from torch import fx

from lit.errors import LitError
from lit.graph.channel_graph import build_channel_graph
from lit.graph.channels import ChannelGraph, UnionFind
from lit.plan.backtrace import Usage, backtrace
from lit.plan.budget import Budget
from lit.plan.criteria import Criterion, criterion_named
from lit.plan.macs import plan_macs, plan_params
from lit.plan.prune_plan import Group, PrunePlan
from lit.rules import RuleTable
from lit.significance import check_threshold

DEFAULT_ROUND_TO = 8  # measured, bench/prune_bench.py: multiples of 8 turn 83% of the MAC saving into speed


def _groups(graph: ChannelGraph) -> list[list[str]]:
    """Producer spaces joined when they share a class: the rows of the report."""
    names = list(graph.spaces)
    spaces, owner = UnionFind(len(names)), {}
    for index, name in enumerate(names):
        for i in graph.spaces[name]:
            spaces.union(index, owner.setdefault(graph.find(i), index))
    grouped: dict[int, list[str]] = {}
    for index, name in enumerate(names):
        grouped.setdefault(spaces.find(index), []).append(name)
    return list(grouped.values())


def _round_up(classes: list[int], removed: set[int], scores: dict[int, float], round_to: int,
              stubs: bool = True) -> int | None:
    """Give back the most significant removed classes of a group (``classes``: its class roots) until its width is
    a multiple of round_to (and at least 1): keeping more is always exact. With ``stubs``, a group with every class
    removed keeps one, its stub, returned (its readers read it as zeros: ``PrunePlan.silent``)."""
    kept = sum(c not in removed for c in classes)
    if not kept and classes and stubs:
        stub = max(classes, key=lambda c: scores.get(c, 0.0))
        removed.discard(stub)
        return stub
    target = max(1, math.ceil(kept / round_to) * round_to) if kept else max(1, round_to)
    if min(target, len(classes)) <= kept:  # a multiple already (the common case: nothing to sort)
        return None
    spare = sorted((c for c in classes if c in removed), key=lambda c: -scores.get(c, 0.0))
    for c in spare[: min(target, len(classes)) - kept]:
        removed.discard(c)
    return None


def _equalize(equal: list[list[list[int]]], removed: set[int], scores: dict[int, float]) -> None:
    """Grouped convolutions keep the same width in every group (``equal``: per constraint, each segment's class
    roots): give back the most significant removed classes of the narrower groups until every constraint holds
    (keeping more is always exact; it ends, at the latest, with everything kept)."""
    changed = True
    while changed:
        changed = False
        for segments in equal:
            counts = [sum(r not in removed for r in seg) for seg in segments]
            target = max(counts)
            for seg, count in zip(segments, counts):
                spare = sorted({r for r in seg if r in removed}, key=lambda c: -scores.get(c, 0.0))
                for cls in spare:
                    if count >= target:
                        break
                    removed.discard(cls)
                    count += sum(r == cls for r in seg)
                    changed = True


def check_round_to(round_to: int) -> int:
    if round_to < 1:
        raise LitError(f"--round-to must be at least 1, got {round_to}")
    return round_to


class _Roots:
    """A channel graph's class roots as plans read them: per producer space, per layer (inputs, outputs), per group
    of spaces its sorted classes, per equal-width constraint its segments, and the frozen classes."""

    def __init__(self, graph: ChannelGraph, member_sets: list[list[str]]):
        find = graph.find
        self.spaces = {name: [find(i) for i in ids] for name, ids in graph.spaces.items()}
        self.layers = {name: ([find(i) for i in use.inputs], [find(i) for i in use.outputs])
                       for name, use in graph.layers.items()}
        self.group_classes = [sorted({r for m in members for r in self.spaces[m]}) for members in member_sets]
        self.equal = [[[find(i) for i in seg] for seg in segments] for segments in graph.equal]
        self.frozen = graph.frozen_classes()


class Planner:
    """The channel graph and every reader's patch activations of one traced model, computed once; plans
    for any threshold come from them (the budget search asks for many)."""

    def __init__(self, gm: fx.GraphModule, criterion: str | Criterion = "a4", graph: ChannelGraph | None = None,
                 rules: RuleTable | None = None):
        self.gm, self.rules = gm, rules
        self.graph = graph or build_channel_graph(gm, rules)  # a graph of the same gm may be passed in: it is reused
        self.criterion = criterion_named(criterion)
        self.member_sets = _groups(self.graph)

    @cached_property
    def usage(self) -> Usage:
        """Every reader's importance matrix: computed at the first plan (the channel graph alone is cheaper)."""
        return Usage(self.gm, self.graph, self.criterion)

    @cached_property
    def roots(self) -> _Roots:
        """The class root of every channel a plan counts, found once (plans are made by the hundred: the sparsity
        training's controller, the budget search, the viewer's curve)."""
        return _Roots(self.graph, self.member_sets)

    def plan(self, threshold: float, round_to: int = 1) -> PrunePlan:
        check_threshold(threshold)
        check_round_to(round_to)
        removed, scores = backtrace(self.usage, self.graph, threshold)
        return self.plan_removing(removed, scores, round_to, threshold)

    def rounded_removal(self, removed: set[int], scores: dict[int, float], round_to: int = 1) -> set[int]:
        """Of the classes ``removed``, those a plan removes once widths are rounded up to ``round_to`` and grouped
        convolutions equalized (the most significant by ``scores`` are given back)."""
        return self._rounded(removed, scores, round_to)[0]

    def read_as_removed(self, removed: set[int], scores: dict[int, float], round_to: int = 1) -> set[int]:
        """``rounded_removal`` and the stubs of the groups it empties: every class the prune's readers ignore (a
        stub stays, but read as zeros), so what sparsity training drives to zero (an emptied branch whole)."""
        kept_removed, stubs = self._rounded(removed, scores, round_to)
        return kept_removed | stubs

    def _rounded(self, removed: set[int], scores: dict[int, float], round_to: int,
                 stubs: bool = True) -> tuple[set[int], set[int]]:
        """``rounded_removal`` and the stubs of the groups it empties (each keeps its most significant class)."""
        removed, found = set(removed), set()
        for classes in self.roots.group_classes:
            stub = _round_up(classes, removed, scores, round_to, stubs)
            if stub is not None:
                found.add(stub)
        _equalize(self.roots.equal, removed, scores)
        return removed, found

    def plan_removing(self, removed: set[int], scores: dict[int, float], round_to: int = 1,
                      threshold: float = 0.0, stubs: bool = True) -> PrunePlan:
        """The plan that removes the classes ``removed`` (class roots), widths rounded up to ``round_to`` and
        grouped convolutions equalized, both by giving back the removed classes with the highest ``scores``; a group
        it empties keeps a silent stub (``stubs=False``: its round_to most significant classes, read as they are)."""
        graph, roots = self.graph, self.roots
        removed, stub_classes = self._rounded(removed, scores, round_to, stubs)
        frozen = roots.frozen
        groups = []
        for members in self.member_sets:
            reasons = sorted({frozen[r] for m in members for r in roots.spaces[m] if r in frozen})
            kept = {m: [p for p, r in enumerate(roots.spaces[m]) if r not in removed] for m in members}
            groups.append(Group(members, len(roots.spaces[members[0]]), len(kept[members[0]]), kept,
                                "; ".join(reasons[:3]) or None))
        keep_in = {n: [p for p, r in enumerate(ins) if r not in removed] for n, (ins, _) in roots.layers.items()}
        keep_out = {n: [p for p, r in enumerate(outs) if r not in removed] for n, (_, outs) in roots.layers.items()}
        silent = {n: found for n, (ins, _) in roots.layers.items() if graph.layers[n].kind.reads_channels
                  and (found := [p for p, r in enumerate(ins) if r in stub_classes])}
        # a stub is read as removed: a constant it holds folds into its readers' biases as a removed channel's would
        read = {n: [p for p in kept if p not in silent.get(n, ())] for n, kept in keep_in.items()}
        return PrunePlan(threshold, round_to, groups, graph.layers, keep_in, keep_out, self.criterion.name,
                         self._sized_attributes(removed), *self._folds(read), silent)

    def _folds(self, keep_in: dict[str, list[int]]) -> tuple[dict[str, dict[int, float]], dict[str, str]]:
        """Per reader, the removed inputs that hold a non-zero constant it folds into its bias (the only readers
        whose columns on them counted as zero: ``Usage``); and per reader that keeps a constant input because it
        cannot fold it, why."""
        folds, refused = {}, {}
        for name, constant in self.usage.constants.items():
            use = self.graph.layers.get(name)
            if use is None or not use.kind.reads_channels or use.dim != 1 or len(constant.values) != len(use.inputs):
                continue  # a depthwise conv's input goes with its output: nothing is left to fold into
            kept = set(keep_in[name])
            non_zero = [p for p, v in enumerate(constant.values) if not np.isnan(v) and v != 0]
            if constant.fold_refused and any(p in kept for p in non_zero):
                refused[name] = constant.fold_refused
            elif not constant.fold_refused:
                fold = {p: float(constant.values[p]) for p in non_zero if p not in kept}
                if fold:
                    folds[name] = fold
        return folds, refused

    def _sized_attributes(self, removed: set[int]) -> dict[str, dict[str, int]]:
        """The int attributes the kept widths change (``ChannelGraph.sized_attributes``: each the one attribute
        of its module equal to the size a forward() read; with none, or several, the rule recorded nothing)."""
        found: dict[str, dict[str, int]] = {}
        for owner, attribute, ids in self.graph.sized_attributes:
            new = sum(self.graph.find(i) not in removed for i in ids)
            if new != len(ids):
                found.setdefault(owner, {})[attribute] = new
        return found

    def for_budget(self, budget: Budget, round_to: int = 1) -> PrunePlan:
        """The plan with the lowest threshold whose MACs (or parameters) are at most the budget's share of the
        original's: bisection over the threshold (plans are cheap), to the resolution one channel makes."""
        if budget.measure == "latency":
            raise LitError("a latency budget is met by measuring the deployed model: lit.prune(..., "
                           "budget=lit.Budget.latency_ms(T)) or `lit prune --target-ms T`")
        target = budget.share
        size = (lambda p: plan_macs(self.gm, p)) if budget.measure == "macs" else (lambda p: plan_params(self.gm, p))
        full = size(self.plan(0.0, round_to))
        low, high = 0.0, 1.0
        best = self.plan(high, round_to)
        if size(best) > target * full:
            raise LitError(f"no threshold reaches {budget}: even threshold 1 leaves "
                           f"{size(best) / full:.0%} (the rest is kept: frozen channels, see the plan)")
        for _ in range(30):
            middle = (low + high) / 2
            candidate = self.plan(middle, round_to)
            if size(candidate) <= target * full:
                high, best = middle, candidate
            else:
                low = middle
        return best


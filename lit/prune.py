"""Usage backtrace -> plan -> rebuilt modules (DESIGN.md, pruning semantics; thesis §7.3.3).

Importance is A.4 channel significance, seen from the consumers: a channel class is used
when any dense layer reading it gives it significance >= threshold, computed over the
filters that layer still keeps. Removing filters lowers what the layers before see, so
the plan is iterated until nothing changes: the backtrace from the output to the input.
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from torch import fx, nn

from lit.criteria import batchnorm_scales, check_criterion, reader_patches
from lit.errors import LitBug, LitError, first_line
from lit.graph import ChannelGraph, LayerUse, UnionFind, build_channel_graph
from lit.layers import module_layout
from lit.outputs import max_relative_change, same_structure
from lit.report import check_threshold
from lit.significance import DEFAULT_THRESHOLD, significance_from_patches
from lit.trace import layer_owner, output_shape, source_module, trace

READERS = ("dense", "grouped")  # roles whose weight has a column per input channel
DEFAULT_ROUND_TO = 8  # measured, bench/prune_bench.py: multiples of 8 turn 87% of the MAC saving into speed


@dataclass
class Group:
    """Channel spaces tied together (a residual stream, one conv's filters...), pruned as one."""

    members: list[str]  # producer modules whose filters live in this group
    width_before: int
    width_after: int
    kept: dict[str, list[int]]  # member -> kept filter indices
    frozen: str | None = None  # why it could not be pruned


@dataclass
class PrunePlan:
    threshold: float
    round_to: int
    groups: list[Group]
    layers: dict[str, LayerUse] = field(repr=False, default_factory=dict)  # the modules to slice
    keep: dict[str, list[int]] = field(repr=False, default_factory=dict)  # per layer: kept input positions
    keep_out: dict[str, list[int]] = field(repr=False, default_factory=dict)  # per layer: kept output positions
    criterion: str = "a4"  # what the threshold was compared with (lit.criteria)

    @property
    def removes_anything(self) -> bool:
        return any(g.width_after < g.width_before for g in self.groups)

    def layers_json(self) -> dict:
        """Per sliced module: its role, channel dim, full widths and kept positions (what apply_plan needs)."""
        return {name: {"role": use.role, "dim": use.dim, "inputs": len(use.inputs), "outputs": len(use.outputs),
                       "keep_in": self.keep[name], "keep_out": self.keep_out[name]}
                for name, use in self.layers.items()}

    def to_json(self) -> dict:
        """threshold, round_to, groups and layers: what `lit prune --plan` writes (with the totals)."""
        return {"threshold": self.threshold, "round_to": self.round_to, "criterion": self.criterion,
                "groups": [{"members": g.members, "width_before": g.width_before, "width_after": g.width_after,
                            "kept": g.kept, "frozen": g.frozen} for g in self.groups],
                "layers": self.layers_json()}

    @classmethod
    def from_json(cls, doc: dict) -> "PrunePlan":
        """The plan as `lit prune --plan` writes it (or ``to_json``): enough to reshape a fresh model."""
        try:
            layers, keep, keep_out = {}, {}, {}
            for name, entry in doc["layers"].items():
                layers[name] = LayerUse(name, entry["role"], list(range(int(entry["inputs"]))),
                                        list(range(int(entry["outputs"]))), int(entry.get("dim", 1)))
                keep[name], keep_out[name] = [int(i) for i in entry["keep_in"]], [int(i) for i in entry["keep_out"]]
            groups = [Group(g["members"], g["width_before"], g["width_after"], g["kept"], g.get("frozen"))
                      for g in doc.get("groups", [])]
            return cls(float(doc.get("threshold", 0.0)), int(doc.get("round_to", 1)), groups, layers, keep, keep_out,
                       str(doc.get("criterion", "a4")))
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise LitError(f"not a LIT prune plan (missing or bad {exc}); write one with `lit prune --plan`") from exc


@dataclass
class PruneResult:
    model: nn.Module
    plan: PrunePlan
    params_before: int
    params_after: int
    macs_before: int
    macs_after: int
    max_output_change: float  # max |pruned - original| / max |original| on the example input
    self_check_error: float = 0.0  # max |pruned - masked original| / max |masked original|: the proof, ~0


def count_params(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def count_macs(gm: fx.GraphModule) -> int:
    """Multiply-accumulates of every conv/linear call for one sample, from the traced shapes (module calls
    and functional calls on a module's own weight alike)."""
    return int(sum(_node_macs(gm, node) for node in gm.graph.nodes))


def _node_macs(gm: fx.GraphModule, node: fx.Node) -> int:
    weight, layout = _layer_weight(gm, node)
    if weight is None:
        return 0
    out, inp = output_shape(node), output_shape(node.args[0]) if isinstance(node.args[0], fx.Node) else None
    if out is None or inp is None:
        return 0
    if layout == "transposed":  # every input position scatters into F/g * k outputs
        return math.prod(inp[1:]) * weight.shape[1] * math.prod(weight.shape[2:])
    if layout == "linear":
        return math.prod(out[1:]) * weight.shape[1]
    return math.prod(out[1:]) * weight.shape[1] * math.prod(weight.shape[2:])


_FUNCTIONAL_LAYOUTS = {F.linear: "linear", F.conv1d: "conv", F.conv2d: "conv", F.conv3d: "conv",
                       F.conv_transpose1d: "transposed", F.conv_transpose2d: "transposed",
                       F.conv_transpose3d: "transposed"}


def _layer_weight(gm: fx.GraphModule, node: fx.Node):
    if node.op == "call_module":
        module = gm.get_submodule(node.target)
        layout = module_layout(module)
        return (module.weight, layout) if layout is not None and node.args else (None, None)
    if node.op == "call_function" and node.target in _FUNCTIONAL_LAYOUTS and len(node.args) > 1:
        weight = node.args[1]
        if isinstance(weight, fx.Node) and isinstance(output_shape(weight), tuple):
            return torch.empty(output_shape(weight), device="meta"), _FUNCTIONAL_LAYOUTS[node.target]
    return None, None


class Usage:
    """Per dense layer: its patch-activation matrix (F, C), computed once."""

    def __init__(self, gm: fx.GraphModule, graph: ChannelGraph, criterion: str = "a4"):
        self.graph = graph
        scales = batchnorm_scales(gm, graph) if check_criterion(criterion) == "bn-scale" else None
        self.dense = []  # (use, patches (F, C/groups), groups): every layer that reads channels with a weight
        for use in graph.layers.values():
            if use.role not in READERS:
                continue
            module = source_module(gm, use.name)
            groups = getattr(module, "groups", 1) if use.role == "grouped" else 1
            self.dense.append((use, reader_patches(module, graph, use, groups, criterion, scales), groups))

    def scores(self, removed: set[int]) -> dict[int, float]:
        """Class -> highest channel significance any consumer gives it, over the filters it keeps."""
        find = self.graph.find
        best: dict[int, float] = {}
        for use, patches, groups in self.dense:
            kept = np.array([find(i) not in removed for i in use.outputs])
            if not kept.any():
                sig = np.zeros(len(use.inputs))
            elif groups == 1:
                sig = significance_from_patches(patches[kept]).channel_significance
            else:  # a filter reads only its group's channels: zero the removed filters' patches instead
                sig = significance_from_patches(patches * kept[:, None], groups).channel_significance
            for pos, i in enumerate(use.inputs):
                root = find(i)
                if sig[pos] > best.get(root, -1.0):
                    best[root] = float(sig[pos])
        return best


def _all_classes(graph: ChannelGraph) -> set[int]:
    return {graph.find(i) for use in graph.layers.values() for i in (*use.inputs, *use.outputs)}


def backtrace(usage: Usage, graph: ChannelGraph, threshold: float, max_rounds: int = 50) -> tuple[set[int], dict[int, float]]:
    """Iterate to a fixed point: a class is removed when no consumer gives it significance >= threshold
    over the filters that consumer keeps in the previous round.

    Each round starts from scratch, because the max-normalization of A.4 lets a channel look unused
    only while a stronger one (read by filters that later go) is present. Should rounds ever cycle,
    the classes removed in every round of the cycle are removed: keeping more is always exact."""
    candidates = _all_classes(graph) - set(graph.frozen_classes())
    removed: set[int] = set()
    history: list[frozenset[int]] = [frozenset()]
    for _ in range(max_rounds):
        scores = usage.scores(removed)
        nxt = frozenset(c for c in candidates if scores.get(c, 0.0) < threshold)
        if nxt == removed:
            return set(removed), scores
        if nxt in history:
            cycle = history[history.index(nxt):]
            removed = set(frozenset.intersection(*cycle))
            return removed, usage.scores(removed)
        history.append(nxt)
        removed = set(nxt)
    return removed, usage.scores(removed)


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


def _round_up(graph: ChannelGraph, members: list[str], removed: set[int], scores: dict[int, float],
              round_to: int) -> None:
    """Give back the most significant removed classes until the group width is a multiple of round_to
    (and at least 1): keeping more is always exact."""
    classes = sorted({graph.find(i) for m in members for i in graph.spaces[m]})
    kept = [c for c in classes if c not in removed]
    target = max(1, math.ceil(len(kept) / round_to) * round_to) if kept else max(1, round_to)
    target = min(target, len(classes))
    spare = sorted((c for c in classes if c in removed), key=lambda c: -scores.get(c, 0.0))
    for c in spare[: max(0, target - len(kept))]:
        removed.discard(c)


def _equalize(graph: ChannelGraph, removed: set[int], scores: dict[int, float]) -> None:
    """Grouped convolutions keep the same width in every group: give back the most significant removed
    classes of the narrower groups until every constraint holds (keeping more is always exact; it ends,
    at the latest, with everything kept)."""
    find = graph.find
    changed = True
    while changed:
        changed = False
        for segments in graph.equal:
            counts = [sum(find(i) not in removed for i in seg) for seg in segments]
            target = max(counts)
            for seg, count in zip(segments, counts):
                spare = sorted({find(i) for i in seg if find(i) in removed}, key=lambda c: -scores.get(c, 0.0))
                for cls in spare:
                    if count >= target:
                        break
                    removed.discard(cls)
                    count += sum(find(i) == cls for i in seg)
                    changed = True


def check_round_to(round_to: int) -> int:
    if round_to < 1:
        raise LitError(f"--round-to must be at least 1, got {round_to}")
    return round_to


class Planner:
    """The channel graph and every reader's patch activations of one traced model, computed once; plans
    for any threshold come from them (the budget search asks for many)."""

    def __init__(self, gm: fx.GraphModule, criterion: str = "a4", graph: ChannelGraph | None = None):
        self.gm = gm
        self.graph = graph or build_channel_graph(gm)  # a graph of the same gm may be passed in: it is reused
        self.criterion = criterion
        self.usage = Usage(gm, self.graph, criterion)
        self.member_sets = _groups(self.graph)

    def plan(self, threshold: float, round_to: int = 1) -> PrunePlan:
        check_threshold(threshold)
        check_round_to(round_to)
        graph = self.graph
        removed, scores = backtrace(self.usage, graph, threshold)
        for members in self.member_sets:
            _round_up(graph, members, removed, scores, round_to)
        _equalize(graph, removed, scores)
        frozen = graph.frozen_classes()
        find = graph.find
        groups = []
        for members in self.member_sets:
            space = graph.spaces[members[0]]
            reasons = sorted({frozen[find(i)] for m in members for i in graph.spaces[m] if find(i) in frozen})
            kept = {m: [p for p, i in enumerate(graph.spaces[m]) if find(i) not in removed] for m in members}
            groups.append(Group(members, len(space), len(kept[members[0]]), kept, "; ".join(reasons[:3]) or None))
        keep_in = {n: [p for p, i in enumerate(u.inputs) if find(i) not in removed] for n, u in graph.layers.items()}
        keep_out = {n: [p for p, i in enumerate(u.outputs) if find(i) not in removed] for n, u in graph.layers.items()}
        return PrunePlan(threshold, round_to, groups, graph.layers, keep_in, keep_out, self.criterion)

    def for_budget(self, target: float, measure: str = "macs", round_to: int = 1) -> PrunePlan:
        """The plan with the lowest threshold whose MACs (or parameters) are at most ``target`` of the
        original's: bisection over the threshold (plans are cheap), to the resolution one channel makes."""
        if not 0 < target <= 1:
            raise LitError(f"the budget must be a fraction in (0, 1], got {target}")
        size = (lambda p: plan_macs(self.gm, p)) if measure == "macs" else (lambda p: plan_params(self.gm, p))
        full = size(self.plan(0.0, round_to))
        low, high = 0.0, 1.0
        best = self.plan(high, round_to)
        if size(best) > target * full:
            raise LitError(f"no threshold reaches {target:.0%} of the {measure}: even threshold 1 leaves "
                           f"{size(best) / full:.0%} (the rest is kept: frozen channels, see the plan)")
        for _ in range(30):
            middle = (low + high) / 2
            candidate = self.plan(middle, round_to)
            if size(candidate) <= target * full:
                high, best = middle, candidate
            else:
                low = middle
        return best


def plan(gm: fx.GraphModule, threshold: float, round_to: int = 1, criterion: str = "a4") -> PrunePlan:
    return Planner(gm, criterion).plan(threshold, round_to)


def _planned_fraction(the_plan: PrunePlan, name: str | None) -> float:
    if name is None or name not in the_plan.layers:
        return 1.0
    use = the_plan.layers[name]
    kept_in = len(the_plan.keep[name]) / max(1, len(use.inputs))
    kept_out = len(the_plan.keep_out[name]) / max(1, len(use.outputs))
    return kept_out if use.role in ("depthwise", "per_channel") else kept_in * kept_out


def plan_macs(gm: fx.GraphModule, the_plan: PrunePlan) -> int:
    """The MACs a model pruned by ``the_plan`` would have, without building it (exact: each layer's
    MACs scale with its kept inputs and outputs)."""
    total = 0.0
    for node in gm.graph.nodes:
        macs = _node_macs(gm, node)
        if macs:
            total += macs * _planned_fraction(the_plan, layer_owner(gm, node))
    return int(round(total))


def plan_params(gm: fx.GraphModule, the_plan: PrunePlan) -> int:
    """The parameter count a model pruned by ``the_plan`` would have, without building it."""
    model = gm.meta.get("source", gm)
    total = 0.0
    for name, module in model.named_modules():
        own = sum(p.numel() for p in module.parameters(recurse=False))
        total += own * _planned_fraction(the_plan, name) if own else 0
    return int(round(total))


def _slice(module: nn.Module, use: LayerUse, rows: list[int], cols: list[int]) -> None:
    """Cut one module down to the kept output positions (rows) and input positions (cols)."""
    r, c = torch.tensor(rows, dtype=torch.long), torch.tensor(cols, dtype=torch.long)

    def param(t, *index):
        if t is None:
            return None
        for dim, idx in index:
            t = t.index_select(dim, idx)
        return nn.Parameter(t.detach().clone(), requires_grad=True)

    if use.role == "per_channel":
        if isinstance(module, nn.PReLU):
            module.weight, module.num_parameters = param(module.weight, (0, r)), len(rows)
            return
        module.weight, module.bias = param(module.weight, (0, r)), param(module.bias, (0, r))
        for buffer in ("running_mean", "running_var"):
            if getattr(module, buffer, None) is not None:
                setattr(module, buffer, getattr(module, buffer).index_select(0, r).clone())
        module.num_features = len(rows)
        return
    layout = module_layout(module)
    if use.role == "grouped":
        module.weight, module.bias = _grouped_weight(module, rows, cols), param(module.bias, (0, r))
        module.in_channels, module.out_channels = len(cols), len(rows)
    elif use.role == "depthwise":
        module.weight, module.bias = param(module.weight, (0, r)), param(module.bias, (0, r))
        module.in_channels = module.out_channels = module.groups = len(rows)
    elif layout == "transposed":
        module.weight, module.bias = param(module.weight, (0, c), (1, r)), param(module.bias, (0, r))
        module.in_channels, module.out_channels = len(cols), len(rows)
    elif layout == "linear":
        module.weight, module.bias = param(module.weight, (0, r), (1, c)), param(module.bias, (0, r))
        module.in_features, module.out_features = len(cols), len(rows)
    else:
        module.weight, module.bias = param(module.weight, (0, r), (1, c)), param(module.bias, (0, r))
        module.in_channels, module.out_channels = len(cols), len(rows)


def _grouped_weight(conv: nn.Module, rows: list[int], cols: list[int]) -> nn.Parameter:
    """Group g keeps its rows (filters) and its columns (input channels, local to the group)."""
    groups, weight = conv.groups, conv.weight.detach()
    per_in, per_out = conv.in_channels // groups, conv.out_channels // groups
    blocks = []
    for g in range(groups):
        filters = [f for f in rows if f // per_out == g]
        local = [c - g * per_in for c in cols if c // per_in == g]
        blocks.append(weight[filters][:, local])
    return nn.Parameter(torch.cat(blocks).clone(), requires_grad=True)


def apply_plan(model: nn.Module, the_plan: "PrunePlan | dict") -> nn.Module:
    """Reshape a freshly built ``model`` (your own ``MyNet()``) to a saved plan, so that the pruned
    state_dict loads into it with ``strict=True``. Returns a sliced copy; ``model`` is untouched."""
    if isinstance(the_plan, dict):
        the_plan = PrunePlan.from_json(the_plan)
    for name, use in the_plan.layers.items():
        try:
            module = model.get_submodule(name)
        except AttributeError as exc:
            raise LitError(f"the plan names {name!r}, which this model does not have") from exc
        if _width(module, use, "in") != len(use.inputs) or _width(module, use, "out") != len(use.outputs):
            raise LitError(f"the plan's {name} ({len(use.inputs)} -> {len(use.outputs)} channels) does not fit "
                           f"this model's {type(module).__name__}; build the model the plan was made from")
    return apply(model, the_plan)


def _width(module: nn.Module, use: LayerUse, side: str) -> int:
    if use.role == "per_channel":
        return module.num_parameters if isinstance(module, nn.PReLU) else module.num_features
    if module_layout(module) == "linear":
        return module.in_features if side == "in" else module.out_features
    return module.in_channels if side == "in" else module.out_channels


def apply(model: nn.Module, the_plan: PrunePlan) -> nn.Module:
    """A deep copy of ``model`` with every planned module sliced; the module tree is unchanged."""
    pruned = copy.deepcopy(model)
    for name, use in the_plan.layers.items():
        rows, cols = the_plan.keep_out[name], the_plan.keep[name]
        if len(rows) == len(use.outputs) and len(cols) == len(use.inputs):
            continue
        _slice(pruned.get_submodule(name), use, rows, cols)
    return pruned


SELF_CHECK_TOLERANCE = 1e-5  # of the largest output; float32 rounding of a sound prune stays far below
_DOUBLE_TOLERANCE = 1e-9  # the same comparison in float64, to tell rounding from a wrong graph


@dataclass
class SelfCheck:
    """Translation validation of one prune: the pruned model against the *masked original* (the original
    with every removed channel's input columns zeroed in every dense reader, nothing else changed).
    If the channel graph is sound they compute the same function."""

    max_error: float  # max |pruned - masked| / max |masked| over the inputs and output leaves (float32)
    passed: bool
    first_divergence: str | None = None  # the first planned layer whose kept activations differ


def zero_input_columns(module: nn.Module, positions: list[int]) -> None:
    """Zero the weights reading input channels ``positions`` (conv, grouped conv, transposed conv, linear)."""
    groups = getattr(module, "groups", 1)
    with torch.no_grad():
        if module_layout(module) == "transposed":  # (C, F/g, *k)
            module.weight.index_fill_(0, torch.tensor(positions, dtype=torch.long), 0.0)
            return
        if groups == 1:  # conv (F, C, *k), linear (F, C)
            module.weight.index_fill_(1, torch.tensor(positions, dtype=torch.long), 0.0)
            return
        per_in = module.weight.shape[1]  # grouped (F, C/g, *k): channel c is column c % per_in of group c // per_in
        by_group = module.weight.view(groups, module.weight.shape[0] // groups, *module.weight.shape[1:])
        for g in sorted({c // per_in for c in positions}):
            local = torch.tensor([c - g * per_in for c in positions if c // per_in == g], dtype=torch.long)
            by_group[g].index_fill_(1, local, 0.0)


def masked_original(model: nn.Module, the_plan: PrunePlan) -> nn.Module:
    """A copy of ``model`` in which every dense layer ignores the channels the plan removes."""
    masked = copy.deepcopy(model).eval()
    for name, use in the_plan.layers.items():
        kept = set(the_plan.keep[name])
        removed = [p for p in range(len(use.inputs)) if p not in kept]
        if use.role in READERS and removed:
            zero_input_columns(masked.get_submodule(name), removed)
    return masked


def _run_all(model: nn.Module, inputs: list[torch.Tensor]) -> list:
    with torch.no_grad():
        return [model(x) for x in inputs]


def _worst_change(references: list, candidates: list) -> float:
    return max(max_relative_change(a, b) for a, b in zip(references, candidates))


def _in_double(masked: nn.Module, pruned: nn.Module, inputs: list[torch.Tensor]) -> float | None:
    """The same comparison in float64; None where the model cannot run in double."""
    try:
        doubles = [x.double() for x in inputs]
        return _worst_change(_run_all(copy.deepcopy(masked).double(), doubles),
                             _run_all(copy.deepcopy(pruned).double(), doubles))
    except Exception:
        return None


def first_divergence(masked: nn.Module, pruned: nn.Module, the_plan: PrunePlan, x: torch.Tensor,
                     tolerance: float = SELF_CHECK_TOLERANCE) -> str | None:
    """The first planned layer (in graph order) whose output, at the positions it keeps, differs."""
    seen: dict[str, list[torch.Tensor]] = {}
    hooks = []
    for name in the_plan.layers:
        for model in (masked, pruned):
            record = lambda _m, _i, out, name=name: seen.setdefault(name, []).append(out)
            hooks.append(model.get_submodule(name).register_forward_hook(record))
    try:
        with torch.no_grad():
            masked(x)
            pruned(x)
    except Exception:
        return None
    finally:
        for hook in hooks:
            hook.remove()
    for name in the_plan.layers:
        outs = seen.get(name, [])
        if len(outs) != 2 or not all(isinstance(t, torch.Tensor) for t in outs):
            continue
        index = torch.tensor(the_plan.keep_out[name], dtype=torch.long)
        reference = outs[0].index_select(the_plan.layers[name].dim, index)
        if max_relative_change(reference, outs[1]) > tolerance:
            return name
    return None


def self_check(model: nn.Module, pruned: nn.Module, the_plan: PrunePlan, inputs: list[torch.Tensor],
               tolerance: float = SELF_CHECK_TOLERANCE) -> SelfCheck:
    masked = masked_original(model, the_plan)
    try:
        error = _worst_change(_run_all(masked, inputs), _run_all(pruned, inputs))
    except Exception:
        return SelfCheck(float("inf"), False, first_divergence(masked, pruned, the_plan, inputs[0], tolerance))
    if error <= tolerance:
        return SelfCheck(error, True)
    double_error = _in_double(masked, pruned, inputs)
    if double_error is not None and double_error <= _DOUBLE_TOLERANCE:
        return SelfCheck(error, True)  # float32 rounding amplified by the network, not a wrong graph
    return SelfCheck(error, False, first_divergence(masked, pruned, the_plan, inputs[0], tolerance))


def second_input(example: torch.Tensor, seed: int = 1) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    return torch.randn(example.shape, generator=generator, dtype=example.dtype)


def prune(model: nn.Module, example: torch.Tensor, threshold: float = DEFAULT_THRESHOLD, round_to: int = 1,
          target_macs: float | None = None, target_params: float | None = None, criterion: str = "a4") -> PruneResult:
    """Plan, apply and prove: the pruned model must compute what the masked original computes, on
    ``example`` and on a second seeded input (``SelfCheck``); otherwise LitBug is raised and nothing
    is returned. ``max_output_change`` is what the threshold cost (pruned vs the original).
    ``criterion`` picks the importance (lit.criteria: "a4", the default, or "bn-scale").

    With ``target_macs`` (or ``target_params``), a fraction of the original's, the threshold is the
    lowest that meets the budget (``result.plan.threshold``) and ``threshold`` is ignored."""
    model = model.eval()
    gm = trace(model, example)
    planner = Planner(gm, criterion)
    if target_macs is not None and target_params is not None:
        raise LitError("give one budget: --target-macs or --target-params")
    if target_macs is not None or target_params is not None:
        measure = "macs" if target_macs is not None else "params"
        the_plan = planner.for_budget(target_macs if target_macs is not None else target_params, measure, round_to)
    else:
        the_plan = planner.plan(threshold, round_to)
    pruned = apply(model, the_plan).eval()
    with torch.no_grad():
        reference = model(example)
        try:
            got = pruned(example)
        except Exception as exc:
            raise LitBug(f"the pruned model does not run ({first_line(exc, 160)}): an op rule of the channel "
                         "graph is wrong for this model; nothing written") from exc
    if not same_structure(reference, got):
        raise LitBug("the pruned model's outputs differ in structure or shape from the original's; nothing written")
    proof = self_check(model, pruned, the_plan, [example, second_input(example)])
    if not proof.passed:
        where = f", first at layer {proof.first_divergence}" if proof.first_divergence else ""
        raise LitBug(f"self-check failed: the pruned model differs from the masked original by "
                     f"{proof.max_error:.2e} of its largest output{where}; nothing written")
    return PruneResult(pruned, the_plan, count_params(model), count_params(pruned), count_macs(gm),
                       plan_macs(gm, the_plan), max_relative_change(reference, got), proof.max_error)


def members_text(members: list[str], limit: int = 3) -> str:
    more = f" +{len(members) - limit} more" if len(members) > limit else ""
    return ", ".join(members[:limit]) + more


def summary_lines(result: PruneResult) -> list[str]:
    """The terminal summary: one row per group, then totals."""
    groups = result.plan.groups
    width = max([len(members_text(g.members)) for g in groups] + [6])
    lines = [f"{'group (producer layers)':{width}}  {'width':>13}  note"]
    for g in groups:
        change = f"{g.width_before} -> {g.width_after}"
        lines.append(f"{members_text(g.members):{width}}  {change:>13}  {'kept: ' + g.frozen if g.frozen else ''}")
    pct = lambda a, b: 100.0 * (a - b) / a if a else 0.0
    lines.append(f"parameters {result.params_before:,} -> {result.params_after:,} "
                 f"({pct(result.params_before, result.params_after):.1f}% removed)")
    lines.append(f"MACs/sample {result.macs_before:,} -> {result.macs_after:,} "
                 f"({pct(result.macs_before, result.macs_after):.1f}% removed)")
    lines.append(f"output change on the example input: {result.max_output_change:.2e} of its largest value")
    lines.append(f"self-check (pruned vs masked original, 2 inputs): {result.self_check_error:.1e} - exact")
    return lines


def to_json(result: PruneResult, model_name: str) -> dict:
    plan = result.plan.to_json()
    doc = {
        "model": model_name, "threshold": plan.pop("threshold"), "round_to": plan.pop("round_to"),
        "params_before": result.params_before, "params_after": result.params_after,
        "macs_before": result.macs_before, "macs_after": result.macs_after,
        "max_output_change": result.max_output_change,
        "self_check_error": result.self_check_error,
        **plan,
    }
    if hasattr(result.model, "current_config"):
        doc["architecture"] = result.model.current_config()
    return doc

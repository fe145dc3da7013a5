"""``lit.prune``: plan, apply and prove (docs/design.md, "Pruning"; thesis §7.3.3).

The pieces live one concept to a module: the channel graph (``lit.graph.channel_graph``, ``lit.rules``,
``lit.graph.kinds``), the backtrace (``lit.plan.backtrace``), plans and budgets (``lit.plan.planner``,
``lit.plan.prune_plan``), counting (``lit.plan.macs``), slicing (``lit.apply.surgery``) and the proof
(``lit.apply.self_check``). This module puts them together; ``lit.presentation`` formats the result.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from lit.apply.outputs import max_relative_change, same_structure
from lit.apply.self_check import self_check
from lit.apply.surgery import apply
from lit.errors import LitBug, first_line
from lit.graph.channel_graph import trace_for_channels
from lit.inputs import as_inputs
from lit.modes import evaluating
from lit.plan.budget import Budget, budget_of
from lit.plan.criteria import Criterion
from lit.plan.macs import count_macs, count_params, plan_macs, plan_params
from lit.plan.planner import Planner
from lit.plan.prune_plan import PrunePlan
from lit.rules import RuleTable, registered_rules_hint
from lit.significance import DEFAULT_THRESHOLD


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
    proved_in: str = "PyTorch"  # where the self-check ran (an ONNX file's: ONNX Runtime)
    latency: object | None = None  # for a latency budget, what the search measured (lit.cost.latency_budget)


def prune(model: nn.Module, example, threshold: float = DEFAULT_THRESHOLD, round_to: int = 1,
          target_macs: float | None = None, target_params: float | None = None, criterion: str | Criterion = "a4",
          rules: RuleTable | None = None, budget: Budget | None = None) -> PruneResult:
    """Plan, apply and prove: the pruned model must compute what the masked original computes, on
    ``example`` and on a second seeded input (``SelfCheck``); otherwise LitBug is raised and nothing
    is returned. ``example`` is what the model is called on: a tensor, a tuple of positional inputs or a dict
    of keyword inputs (``lit.inputs``; integer token ids and masks included). ``max_output_change`` is what the threshold cost (pruned vs the original).
    ``criterion`` picks the importance (lit.plan.criteria: "a4", the default, "bn-scale", or a Criterion object of
    your own); ``rules`` the op rule table (default: ``lit.rules.RULES``).

    With a ``budget`` (``lit.Budget.macs(0.3)``; ``target_macs=0.3`` / ``target_params=`` say the same), the
    threshold is the lowest that meets it (``result.plan.threshold``) and ``threshold`` is ignored. ``model``
    is left as it was (its mode included); the pruned copy is in eval mode."""
    budget, example = budget_of(budget, target_macs, target_params), as_inputs(example)
    with evaluating(model):
        planner = Planner(trace_for_channels(model, example, rules), criterion, rules=rules)
        return prune_planned(planner, model, example, threshold, round_to, budget)


def prune_planned(planner: Planner, model: nn.Module, example, threshold: float = DEFAULT_THRESHOLD,
                  round_to: int = 1, budget: Budget | None = None) -> PruneResult:
    """``prune`` with a planner of ``model`` traced on ``example`` already at hand (the viewer keeps one
    per model: one trace for its prune preview, pruning curve and channel groups)."""
    return prove(planner, model, example, plan_for(planner, threshold, round_to, budget))


def prove(planner: Planner, model: nn.Module, example, the_plan: PrunePlan) -> PruneResult:
    """Apply ``the_plan`` (made by ``planner``, traced from ``model``) and prove it: the pruned model must run, give
    outputs of the original's structure and pass the self-check; otherwise LitBug and nothing is returned."""
    example = as_inputs(example)
    with evaluating(model):
        pruned = apply(model, the_plan).eval()
        with torch.no_grad():
            reference = example.run(model)
            try:
                got = example.run(pruned)
            except Exception as exc:  # any failure of the sliced model is a wrong rule: reported as a bug
                raise LitBug(f"the pruned model does not run ({first_line(exc, 160)}): an op rule of the channel "
                             f"graph is wrong for this model{registered_rules_hint(planner.rules)}; nothing written") from exc
        if not same_structure(reference, got):
            raise LitBug("the pruned model's outputs differ in structure or shape from the original's; "
                         "nothing written")
        proof = self_check(model, pruned, the_plan, [example, example.redrawn()])
    if not proof.passed:
        where = f", first at layer {proof.first_divergence}" if proof.first_divergence else ""
        raise LitBug(f"self-check failed: the pruned model differs from the masked original by "
                     f"{proof.max_error:.2e} of its largest output{where}{registered_rules_hint(planner.rules)}; nothing written")
    return counted(planner, model, pruned, the_plan, max_relative_change(reference, got), proof.max_error)


def plan_for(planner: Planner, threshold: float, round_to: int, budget: Budget | None) -> PrunePlan:
    """The plan at ``threshold``, or the budget's (then the threshold is the lowest that meets it)."""
    return planner.for_budget(budget, round_to) if budget is not None else planner.plan(threshold, round_to)


def counted(planner: Planner, model: nn.Module, pruned: nn.Module, the_plan: PrunePlan, change: float, error: float,
            proved_in: str = "PyTorch") -> PruneResult:
    """A proved prune's result: the plan, the counts before and after, the output change and the proof."""
    gm = planner.gm
    return PruneResult(pruned, the_plan, count_params(model), count_params(pruned), count_macs(gm),
                       plan_macs(gm, the_plan), change, error, proved_in)


def prune_alike(model: nn.Module, the_plan: PrunePlan, example) -> tuple[nn.Module, float]:
    """Apply a plan made for another copy of the same architecture (an EMA copy of the weights) to ``model``,
    proved by the self-check like any prune. Returns the pruned copy and its output change against ``model``
    (what removing those channels costs this copy's weights)."""
    example = as_inputs(example)
    with evaluating(model):
        pruned = apply(model, the_plan).eval()
        proof = self_check(model, pruned, the_plan, [example, example.redrawn()])
        if not proof.passed:
            raise LitBug(f"self-check failed on a copy pruned with the same plan ({proof.max_error:.2e}); nothing written")
        with torch.no_grad():
            return pruned, max_relative_change(example.run(model), example.run(pruned))


CURVE_THRESHOLDS = (0.0, 0.01, 0.02, 0.03, 0.05, 0.075, 0.1, 0.15, 0.2, 0.3, 0.4, 0.5)


@dataclass(frozen=True)
class CurvePoint:
    threshold: float
    params_left: float  # share of the parameters a prune at this threshold leaves (exact, from the plan)
    macs_left: float
    output_change: float  # on the example input, the plan applied and run


def pruning_curve(planner: Planner, model: nn.Module, example, round_to: int = 1,
                  thresholds: tuple[float, ...] = CURVE_THRESHOLDS) -> list[CurvePoint]:
    """What a prune of ``model`` (traced into ``planner``) leaves at each threshold; ``model`` is left as it was."""
    gm, example = planner.gm, as_inputs(example)
    macs0, params0 = plan_macs(gm, planner.plan(0.0, 1)), count_params(model)
    with torch.no_grad(), evaluating(model):
        reference = example.run(model)
        points = []
        for threshold in thresholds:
            the_plan = planner.plan(threshold, round_to)
            change = max_relative_change(reference, example.run(apply(model, the_plan).eval()))
            points.append(CurvePoint(threshold, plan_params(gm, the_plan) / params0, plan_macs(gm, the_plan) / macs0,
                                     change))
    return points

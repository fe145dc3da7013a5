"""What ``lit prune`` would remove, per layer, for ``lit inspect``, its JSON and the viewer (issue 36): the plan of
the same code path as the prune itself (lit.plan.planner for a torch model, lit.onnx.prune_file for an ONNX
file), so the figure inspect shows is the figure prune writes. A.4's "unused filters" scores a layer's own
weights; prune removes a filter when nothing reads its output channel — the two differ, and where prune keeps
what A.4 calls unused, the reason is named (a frozen group's reason, or the round-to)."""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from lit.plan.prune_plan import PrunePlan


@dataclass(frozen=True)
class Removable:
    """One layer's channels under the plan: kept inputs and outputs of how many, and why outputs are kept."""

    kept_inputs: int
    inputs: int
    kept_outputs: int
    outputs: int
    why_kept: str | None  # the group's frozen reason; None when every kept output is in use


def removable_in_plan(plan: PrunePlan, names: dict[str, str] | None = None) -> dict[str, Removable]:
    """Per sliced layer of ``plan`` (named by ``names`` where given): its kept channels and why."""
    frozen = {member: group.frozen for group in plan.groups if group.frozen for member in group.members}
    found = {}
    for name, use in plan.layers.items():  # every sliced layer: inspect's rows pick the conv/linear ones
        found[(names or {}).get(name, name)] = Removable(len(plan.keep[name]), len(use.inputs),
                                                         len(plan.keep_out[name]), len(use.outputs), frozen.get(name))
    return found


def removable_in_module(model: nn.Module, example: torch.Tensor, threshold: float, round_to: int) -> tuple[
        dict[str, Removable], PrunePlan]:
    """The plan ``lit prune --thresh threshold --round-to round_to`` makes for a torch model, per layer."""
    from lit.graph.channel_graph import trace_for_channels
    from lit.modes import evaluating
    from lit.plan.planner import Planner

    with evaluating(model):
        plan = Planner(trace_for_channels(model, example)).plan(threshold, round_to)
    return removable_in_plan(plan), plan


def removable_in_onnx(proto, input_shape: tuple[int, ...] | None, threshold: float, round_to: int) -> tuple[
        dict[str, Removable], PrunePlan]:
    """The plan ``lit prune`` makes for an ONNX file (the ONNX prune itself), keyed by the file's layer names."""
    from lit.onnx.prune_file import prune_onnx

    done = prune_onnx(proto, input_shape, threshold, round_to)
    return removable_in_plan(done.result.plan, done.layer_names), done.result.plan

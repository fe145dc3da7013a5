"""The self-check: translation validation of every prune (docs/design.md, "The self-check").

The pruned model is compared with the *masked original*: the original with every removed
channel's input columns zeroed in every reader, nothing else changed (a constant channel a reader folds into
its bias is left as it is there: the pruned reader's bias must then make up for it exactly). If the channel graph and
its rules are sound, the two compute the same function; LIT writes nothing when they do not.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
from torch import nn

from lit.apply.outputs import max_relative_change
from lit.inputs import ModelInputs, as_inputs
from lit.plan.prune_plan import PrunePlan

SELF_CHECK_TOLERANCE = 1e-5  # of the largest output; float32 rounding of a sound prune stays far below
_DOUBLE_TOLERANCE = 1e-9  # the same comparison in float64, to tell rounding from a wrong graph
# ... where the plan folds constants into biases: those biases are stored in the model's dtype, so the pruned model
# carries float32's rounding of them even in float64 (a wrong fold or graph is off by far more)
_FOLDED_DOUBLE_TOLERANCE = 1e-6


@dataclass
class SelfCheck:
    """Translation validation of one prune: the pruned model against the *masked original* (the original
    with every removed channel's input columns zeroed in every dense reader, nothing else changed).
    If the channel graph is sound they compute the same function."""

    max_error: float  # max |pruned - masked| / max |masked| over the inputs and output leaves (float32)
    passed: bool
    first_divergence: str | None = None  # the first planned layer whose kept activations differ


def masked_original(model: nn.Module, the_plan: PrunePlan) -> nn.Module:
    """A copy of ``model`` in which every dense layer ignores the channels the plan removes, except those it folds
    into its bias (constant channels: the layer reads them as the original does, so the proof checks the fold)."""
    masked = copy.deepcopy(model).eval()
    for name, use in the_plan.layers.items():
        kept = (set(the_plan.keep[name]) - set(the_plan.silent.get(name, ()))) | set(the_plan.folds.get(name, ()))
        removed = [p for p in range(len(use.inputs)) if p not in kept]
        if use.kind.reads_channels and removed:
            use.kind.zero_inputs(masked.get_submodule(name), removed)
    return masked


def _run_all(model: nn.Module, inputs: list[ModelInputs]) -> list:
    with torch.no_grad():
        return [x.run(model) for x in inputs]


def _worst_change(references: list, candidates: list) -> float:
    return max(max_relative_change(a, b) for a, b in zip(references, candidates))


def _in_double(masked: nn.Module, pruned: nn.Module, inputs: list[ModelInputs]) -> float | None:
    """The same comparison in float64; None where the model cannot run in double."""
    try:
        doubles = [x.double() for x in inputs]  # integer inputs (token ids) stay integers
        return _worst_change(_run_all(copy.deepcopy(masked).double(), doubles),
                             _run_all(copy.deepcopy(pruned).double(), doubles))
    except Exception:  # a model that cannot run in float64 (a dtype-fixed op) has no float64 answer
        return None


def first_divergence(masked: nn.Module, pruned: nn.Module, the_plan: PrunePlan, x: ModelInputs,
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
            x.run(masked)
            x.run(pruned)
    except Exception:  # hooks on the user's modules: any failure means no layer can be named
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


def self_check(model: nn.Module, pruned: nn.Module, the_plan: PrunePlan, inputs: list[ModelInputs],
               tolerance: float = SELF_CHECK_TOLERANCE) -> SelfCheck:
    inputs = [as_inputs(x) for x in inputs]
    masked = masked_original(model, the_plan)
    try:
        error = _worst_change(_run_all(masked, inputs), _run_all(pruned, inputs))
    except Exception:  # any failure of the pruned model is a failed proof
        return SelfCheck(float("inf"), False, first_divergence(masked, pruned, the_plan, inputs[0], tolerance))
    if error <= tolerance:
        return SelfCheck(error, True)
    double_error = _in_double(masked, pruned, inputs)
    if double_error is not None and double_error <= (_FOLDED_DOUBLE_TOLERANCE if the_plan.folds else _DOUBLE_TOLERANCE):
        return SelfCheck(error, True)  # float32 rounding amplified by the network, not a wrong graph
    return SelfCheck(error, False, first_divergence(masked, pruned, the_plan, inputs[0], tolerance))




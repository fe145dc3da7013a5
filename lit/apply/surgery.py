"""Applying a plan: the same module tree with every planned module sliced by its layer kind."""
from __future__ import annotations

import copy

from torch import nn

from lit.errors import LitError
from lit.plan.prune_plan import PrunePlan


def apply(model: nn.Module, the_plan: PrunePlan) -> nn.Module:
    """A deep copy of ``model`` with every planned module sliced; ``model`` is untouched."""
    pruned = copy.deepcopy(model)
    for name, use in the_plan.layers.items():
        rows, cols = the_plan.keep_out[name], the_plan.keep[name]
        if len(rows) == len(use.outputs) and len(cols) == len(use.inputs):
            continue
        fold = the_plan.folds.get(name)
        if fold:  # constant inputs the plan removes: what they added goes into the bias first
            use.kind.fold_inputs(pruned.get_submodule(name), list(fold), list(fold.values()))
        use.kind.slice(pruned.get_submodule(name), rows, cols)
        silent = the_plan.silent.get(name)
        if silent:  # an emptied group's stub: read as the zeros its unused channels are taken to be
            use.kind.zero_inputs(pruned.get_submodule(name), [cols.index(p) for p in silent])
    _set_attributes(pruned, the_plan)
    return pruned


def _set_attributes(model: nn.Module, the_plan: PrunePlan) -> None:
    for name, values in the_plan.attributes.items():
        for attribute, value in values.items():
            setattr(model.get_submodule(name), attribute, value)


def apply_plan(model: nn.Module, the_plan: PrunePlan | dict) -> nn.Module:
    """Reshape a freshly built ``model`` (your own ``MyNet()``) to a saved plan, so that the pruned
    state_dict loads into it with ``strict=True``. Returns a sliced copy; ``model`` is untouched."""
    if isinstance(the_plan, dict):
        the_plan = PrunePlan.from_json(the_plan)
    for name, use in the_plan.layers.items():
        try:
            module = model.get_submodule(name)
        except AttributeError as exc:
            raise LitError(f"the plan names {name!r}, which this model does not have") from exc
        try:
            widths = use.kind.widths(module)
        except AttributeError:
            widths = None
        if widths != (len(use.inputs), len(use.outputs)):
            raise LitError(f"the plan's {name} ({len(use.inputs)} -> {len(use.outputs)} channels) does not fit "
                           f"this model's {type(module).__name__}; build the model the plan was made from")
    return apply(model, the_plan)

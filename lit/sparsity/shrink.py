"""Train the slim network once the removals end: the model pruned (exactly: the removed classes are zero)
and the optimizer moved onto it with its state sliced alike (``ChannelSparsity.shrink``).

Which entries of each tensor a prune keeps is read off the prune itself: the plan is applied to a copy of
the model whose every parameter holds its own flat indices (in float64, exact to 2**53), so the pruned
copy holds, entry by entry, where each kept value came from. Any slicing a layer kind does (grouped
convs, pieces, per-channel tensors) is followed without knowing it; a parameter whose pruned values are
not indices (computed, not sliced) starts its optimizer state afresh.
"""
from __future__ import annotations

import copy
from collections import defaultdict

import torch
from torch import nn

from lit.apply.surgery import apply
from lit.plan.prune_plan import PrunePlan


def kept_indices(model: nn.Module, the_plan: PrunePlan) -> dict[str, torch.Tensor | None]:
    """Per parameter of the pruned model (by name): the flat indices, in the original parameter, of its
    entries (None where the prune computed the values instead of slicing them)."""
    indexed = copy.deepcopy(model).double()
    with torch.no_grad():
        for parameter in indexed.parameters():
            parameter.copy_(torch.arange(parameter.numel(), dtype=torch.float64).view_as(parameter))
    original = dict(indexed.named_parameters())
    found = {}
    for name, parameter in apply(indexed, the_plan).named_parameters():
        values = parameter.detach()
        sliced = (name in original and bool((values == values.round()).all())
                  and (values.numel() == 0 or (0 <= float(values.min()) and float(values.max()) < original[name].numel())))
        found[name] = values.long() if sliced else None
    return found


def move_optimizer(optimizer: torch.optim.Optimizer, model: nn.Module, slim: nn.Module,
                   indices: dict[str, torch.Tensor | None]) -> None:
    """Point ``optimizer`` at ``slim``'s parameters in place of ``model``'s (same names), each state tensor
    shaped like its parameter sliced as the parameter was; other state (a step count) kept. Parameters the
    optimizer holds that are not ``model``'s stay; one whose indices are None starts afresh."""
    names = {id(p): name for name, p in model.named_parameters()}
    new_parameters = dict(slim.named_parameters())
    state = defaultdict(dict)
    for group in optimizer.param_groups:
        moved = []
        for parameter in group["params"]:
            name = names.get(id(parameter))
            if name is None or name not in new_parameters:
                moved.append(parameter)
                if parameter in optimizer.state:
                    state[parameter] = optimizer.state[parameter]
                continue
            target, where = new_parameters[name], indices.get(name)
            moved.append(target)
            old = optimizer.state.get(parameter, {})
            if old and where is not None:
                state[target] = {key: _sliced(value, parameter, target, where) for key, value in old.items()}
        group["params"] = moved
    optimizer.state = state


def _sliced(value, parameter: torch.Tensor, target: torch.Tensor, where: torch.Tensor):
    if isinstance(value, torch.Tensor) and value.shape == parameter.shape and value.dim() > 0:
        return value.reshape(-1)[where.reshape(-1)].view_as(target).clone()
    return value

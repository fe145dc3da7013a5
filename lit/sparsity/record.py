"""What a sparsity training records on the model for the prune that follows (issue 40): the rounding it planned
with and its budget. A prune at another rounding gives channels back (planned at 1, a 50% training pruned at 8
kept 54%), so ``lit prune`` on the trained checkpoint uses the recorded rounding unless told otherwise, and says
so. The record is a plain attribute of the model (a dict of numbers and strings): it travels in a pickled model
and its EMA copy (Ultralytics saves that); a state_dict does not see it, so Lightning's callback saves it as its
own state, which Lightning writes into the .ckpt beside the weights.
"""
from __future__ import annotations

from collections.abc import Callable

from torch import nn

from lit.formats.loaded import TRAINING_RECORD as ATTRIBUTE


def record(model: nn.Module, round_to: int, budget) -> None:
    """Record on ``model`` that it was trained toward ``budget`` (a ``lit.Budget``) planned at ``round_to``."""
    setattr(model, ATTRIBUTE, {"round_to": int(round_to), "budget": budget.to_json(), "budget_text": str(budget)})


def copy_record(source: nn.Module, target: nn.Module) -> None:
    """The same record on another copy of the model (the EMA a trainer saves)."""
    found = recorded(source)
    if found is not None:
        setattr(target, ATTRIBUTE, dict(found))


def recorded(model: nn.Module, beside: dict | None = None) -> dict | None:
    """The record on ``model``, or in ``beside`` (what a trainer saved next to a state_dict, under ATTRIBUTE); None
    without one, or with one that is not a record (a file's own attribute of that name)."""
    found = getattr(model, ATTRIBUTE, None)
    found = found if isinstance(found, dict) else (beside or {}).get(ATTRIBUTE)
    if not isinstance(found, dict):
        return None
    round_to = found.get("round_to")
    if isinstance(round_to, bool) or not isinstance(round_to, int) or round_to < 1:
        return None
    return found


def prune_rounding(model: nn.Module, given: int | None, default: int | None, say: Callable[[str], None],
                   beside: dict | None = None) -> int | None:
    """The rounding a prune of ``model`` uses: ``given`` (the user's --round-to), else the one its sparsity training
    recorded (on the model, or ``beside`` it in the file), else ``default``; said when a record is there."""
    found = recorded(model, beside)
    if found is None:
        return given if given is not None else default
    trained = found["round_to"]
    budget = found.get("budget_text") or "its budget"
    if given is None:
        say(f"round-to {trained}: what the sparsity training toward {budget} planned with (recorded in the model; "
            "--round-to overrides)")
        return trained
    if trained % given:  # given divides trained: the trained widths are multiples of it already
        say(f"note: the sparsity training toward {budget} planned at round-to {trained}; round-to {given} gives "
            "channels back, so more than that budget may be kept")
    return given

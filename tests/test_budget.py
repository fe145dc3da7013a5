"""Issue 37: a budget is one value (lit.Budget), parsed once at the edge and passed whole."""
import pytest
import torch

import lit
from lit.errors import LitError
from lit.plan.budget import Budget

from zoo import TinyUNet


def test_a_budget_value_and_its_shorthand_make_the_same_plan():
    torch.manual_seed(0)
    model, x = TinyUNet().eval(), torch.randn(1, 3, 32, 32)
    by_value = lit.prune(model, x, budget=Budget.macs(0.5), round_to=1)
    by_shorthand = lit.prune(model, x, target_macs=0.5, round_to=1)
    assert by_value.macs_after <= 0.5 * by_value.macs_before
    assert by_value.plan.threshold == by_shorthand.plan.threshold and by_value.macs_after == by_shorthand.macs_after
    by_params = lit.prune(model, x, budget=lit.Budget.params(0.5), round_to=1)
    assert by_params.params_after <= 0.5 * by_params.params_before
    assert str(lit.Budget.params(0.25)) == "25% of the parameters"


@pytest.mark.parametrize("make, message", [
    (lambda: lit.Budget.macs(0.0), r"in \(0, 1\], got 0.0"),
    (lambda: lit.Budget.macs(True), r"in \(0, 1\]"),
    (lambda: lit.Budget("latency", 0.5), "measures one of macs, params"),
    (lambda: lit.Budget.from_shares(0.5, 0.5, ("--target-macs", "--target-params")),
     "give one budget: --target-macs or --target-params"),
    (lambda: lit.Budget.from_shares(1.5, None, ("--target-macs", "--target-params")), "--target-macs must be a share"),
])
def test_bad_budgets_say_what_is_wrong(make, message):
    with pytest.raises(LitError, match=message):
        make()


def test_a_budget_and_a_shorthand_together_are_refused():
    with pytest.raises(LitError, match="give one budget"):
        lit.prune(TinyUNet().eval(), torch.randn(1, 3, 32, 32), budget=lit.Budget.macs(0.5), target_macs=0.5)

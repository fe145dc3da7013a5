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
    (lambda: lit.Budget("seconds", 0.5), "measures one of macs, params, latency"),
    (lambda: lit.Budget.latency_ms(0), "a latency budget is a positive number of milliseconds"),
    (lambda: lit.Budget.latency_ms(float("inf")), "a latency budget is a positive number"),
    (lambda: lit.Budget.latency_ms(5, regime="cold"), "runs hot or nospin"),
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


def test_a_latency_budget_is_met_by_measuring_and_says_what_it_measured():
    """No timed assertion: only budgets no machine can miss (any time at all) or meet (no time at all)."""
    from lit.cost.latency_budget import LatencySearch

    torch.manual_seed(0)
    model, x = TinyUNet().eval(), torch.randn(1, 3, 32, 32)
    generous = lit.prune(model, x, budget=lit.Budget.latency_ms(1e6, threads=1))
    assert isinstance(generous.latency, LatencySearch) and not generous.plan.removes_anything
    assert generous.latency.chosen.ms == generous.latency.original_ms
    assert "latency budget 1000000.00 ms" in generous.latency.lines()[0] and "1 thread(s)" in generous.latency.timing
    with pytest.raises(LitError, match="no prune reaches 0.00 ms: the fastest measured runs"):
        lit.prune(model, x, budget=lit.Budget.latency_ms(1e-9, threads=1))
    with pytest.raises(LitError, match="measuring the deployed model"):
        lit.apply.pruning.prune(model, x, budget=lit.Budget.latency_ms(5))
    assert str(lit.Budget.latency_ms(5, regime="nospin")) == "5.00 ms per run (nospin, 2 thread(s))"


def test_the_cli_refuses_a_latency_budget_for_an_onnx_file_in_one_line(tmp_path):
    from helpers import run_lit

    torch.manual_seed(0)
    path = tmp_path / "m.onnx"
    torch.onnx.export(TinyUNet().eval(), (torch.randn(1, 3, 32, 32),), str(path), dynamo=False, input_names=["input"])
    done = run_lit("prune", path, "--target-ms", "1", "--dry-run")
    assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1 and "--target-ms" in done.stderr

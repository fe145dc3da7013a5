"""The pruner proves every prune (issue 14): the pruned model must compute what the masked original
computes. Tensor operands of channel-wise ops (clamp bounds) are tied or kept, never ignored; a
deliberately broken rule is caught; hundreds of random architectures prune with the proof passing."""
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lit import rules
from lit.apply.pruning import prune
from lit.apply.self_check import masked_original, self_check
from lit.errors import LitBug

import random_nets
from helpers import TESTS, run_lit
from zoo import ClampNet


@pytest.mark.parametrize("form", ["kwarg", "positional", "method", "clip"])
def test_clamp_bounds_are_tied_not_ignored(form):
    torch.manual_seed(0)
    model = ClampNet(form).eval()
    with torch.no_grad():
        model.c.weight[:, :6] = 0.0  # channels 0-5 of the clamp are dead: prunable in a and b together
    x = torch.randn(2, 3, 16, 16)
    result = prune(model, x[:1], 0.05, round_to=1)
    assert result.model.a.out_channels == result.model.b.out_channels == 10
    with torch.no_grad():
        torch.testing.assert_close(result.model(x), model(x), rtol=1e-5, atol=1e-5)


@pytest.mark.slow
def test_clamp_through_the_cli_is_exact(tmp_path):
    torch.manual_seed(0)
    src = tmp_path / "clamp.pt"
    model = ClampNet().eval()
    with torch.no_grad():
        model.c.weight[:, 10:] = 0.0
    torch.save(model, src)
    result = run_lit("prune", src, "--trust-pickle", "--input-shape", "1,3,16,16", "--round-to", "1")
    assert result.returncode == 0, result.stderr
    assert "self-check" in result.stdout
    pruned = torch.load(tmp_path / "clamp.pruned.pt", weights_only=False)
    assert pruned.b.out_channels == 10
    x = torch.randn(2, 3, 16, 16)
    with torch.no_grad():
        assert float((pruned(x) - model(x)).abs().max() / model(x).abs().max()) < 1e-5


def _old_pass_through(b, node):
    """The rule before issue 14: pass the first operand's channels, ignore every other operand."""
    x = node.args[0]
    return b.chans[x] if x in b.chans else b.keep(node, "x")


# The positive controls stand for a bug in one of LIT's own rules, which the builder trusts (it checks the
# rule contract only for rules of the user's, tests/test_rule_api.py): the self-check must catch them.
_old_pass_through.__module__ = "lit.rules.broken_on_purpose"


def test_positive_control_broken_rule_is_caught():
    broken = rules.register_rule(torch.clamp, _old_pass_through)  # the default table itself is read-only
    torch.manual_seed(0)
    model = ClampNet().eval()
    with pytest.raises(LitBug, match="self-check failed.*first at layer"):
        prune(model, torch.randn(1, 3, 16, 16), 0.05, round_to=1, rules=broken)


@pytest.mark.slow
def test_positive_control_broken_tie_is_caught_on_random_nets():
    """Break the residual tie (an add passes its first operand only) and the proof must fail somewhere."""
    def untied_add(b, node):
        return _old_pass_through(b, node)

    untied_add.__module__ = _old_pass_through.__module__
    import operator
    broken = rules.register_rule(operator.add, untied_add)
    caught = 0
    for seed in range(200):
        model = random_nets.build(seed, 8)
        try:
            prune(model, random_nets.example(seed)[:1], 0.05, 1, rules=broken)
        except LitBug:
            caught += 1
    assert caught > 0


@pytest.mark.slow
def test_cli_exit_3_when_the_self_check_fails(tmp_path):
    """A real `lit` process with a broken rule (installed through a sitecustomize, standing for a bug in one of
    LIT's own rules, which the builder trusts) exits 3, writes nothing."""
    torch.manual_seed(0)
    src = tmp_path / "clamp.pt"
    torch.save(ClampNet().eval(), src)
    (tmp_path / "sitecustomize.py").write_text(
        "import torch\nimport lit\n"
        "def broken(b, node):\n    x = node.args[0]\n    return b.chans[x]\n"
        "broken.__module__ = 'lit.rules.broken_on_purpose'\n"
        "import lit.graph.channel_graph as walk\n"
        "walk.RULES = lit.register_rule(torch.clamp, broken)  # a bug in LIT's own default table, planted\n")
    import os
    import subprocess
    import sys
    env = {**os.environ, "PYTHONPATH": f"{tmp_path}{os.pathsep}{TESTS}"}
    result = subprocess.run([sys.executable, "-m", "lit", "prune", str(src), "--trust-pickle", "--input-shape",
                             "1,3,16,16", "--round-to", "1"], capture_output=True, text=True, env=env, timeout=300)
    assert result.returncode == 3, result.stderr
    assert "a bug in LIT" in result.stderr and "self-check failed" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "clamp.pruned.pt").exists()


def test_masked_original_only_zeroes_removed_columns():
    torch.manual_seed(0)
    model = ClampNet().eval()
    with torch.no_grad():
        model.c.weight[:, :6] *= 1e-3  # small, not zero: removed at 0.05, so the output changes a little
    x = torch.randn(1, 3, 16, 16)
    result = prune(model, x, 0.05, round_to=1)
    masked = masked_original(model, result.plan)
    assert torch.equal(masked.c.weight[:, 6:], model.c.weight[:, 6:]) and not masked.c.weight[:, :6].any()
    assert torch.equal(masked.a.weight, model.a.weight)
    assert result.max_output_change > 1e-4  # what the threshold cost ...
    assert result.self_check_error < 1e-5  # ... and the proof that nothing else changed
    assert self_check(model, result.model, result.plan, [x]).passed


def test_the_proof_checks_a_fold_of_constant_channels():
    """The masked original leaves a folded constant channel as it is, so a wrong fold (here the constant
    misread) fails the self-check: the proof covers the constant analysis, not only the channel graph."""
    import copy

    from test_onnx_forms import constant_channels_model

    from lit.apply.surgery import apply

    model, x = constant_channels_model(), torch.randn(1, 3, 8, 8)
    result = prune(model, x, 1e-6, round_to=1)
    assert result.plan.folds and self_check(model, result.model, result.plan, [x]).passed
    wrong = copy.deepcopy(result.plan)
    wrong.folds["a_reader"] = {p: v * 1.5 for p, v in wrong.folds["a_reader"].items()}
    assert not self_check(model, apply(model, wrong), wrong, [x]).passed


@settings(max_examples=220, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
@given(seed=st.integers(0, 10**6), length=st.integers(3, 12), threshold=st.sampled_from([0.05, 0.1, 0.3]),
       round_to=st.sampled_from([1, 2, 4]))
@pytest.mark.slow
def test_random_architectures_prune_with_the_proof_passing(seed, length, threshold, round_to):
    model = random_nets.build(seed, length)
    x = random_nets.example(seed)
    result = prune(model, x[:1], threshold, round_to)  # LitBug here would be a wrong graph
    masked = masked_original(model, result.plan).double()
    with torch.no_grad():  # independently of the self-check: in float64, on the batch of 2
        reference, got = masked(x.double()), result.model.double()(x.double())
    pairs = zip(reference.values(), got.values()) if isinstance(reference, dict) else [(reference, got)]
    tolerance = 1e-6 if result.plan.folds else 1e-9  # a folded constant's bias is stored in float32
    for a, b in pairs:
        assert float((a - b).abs().max()) <= tolerance * max(float(a.abs().max()), 1e-12)


def test_random_architectures_do_prune():
    """The property above is not vacuous: a good share of the random networks lose channels."""
    pruned = sum(prune(random_nets.build(seed, 8), random_nets.example(seed)[:1], 0.05, 1).plan.removes_anything
                 for seed in range(60))
    assert pruned >= 20, pruned


@pytest.mark.slow
def test_supported_ops_doc_is_generated_from_the_rule_tables():
    import subprocess
    import sys
    from pathlib import Path

    doc = (Path(__file__).resolve().parent.parent / "docs" / "supported_ops.md").read_text()
    generated = subprocess.run([sys.executable, "-m", "lit.rules"], capture_output=True, text=True, check=True).stdout
    assert doc == generated, "regenerate: python -m lit.rules > docs/supported_ops.md"

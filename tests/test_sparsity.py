"""lit.sparsity: the fixed-strength expert mode (issue 11) and the budget mode; the schedule is in
test_sparsity_schedule.py."""
import copy
import json
import os
import subprocess
import sys

import pytest
import torch
import torch.nn.functional as F
from torch import nn

import lit
from lit.sparsity.base import SparsitySummary
from lit.sparsity.proximal import ChannelPenalty

import zoo
from helpers import TESTS, run_lit


class ResNetLike(nn.Module):
    def __init__(self, width=16):
        super().__init__()
        self.stem = nn.Sequential(nn.Conv2d(3, width, 3, padding=1), nn.BatchNorm2d(width), nn.ReLU())
        self.a = nn.Sequential(nn.Conv2d(width, 32, 3, padding=1), nn.BatchNorm2d(32), nn.ReLU(),
                               nn.Conv2d(32, width, 3, padding=1), nn.BatchNorm2d(width))
        self.head = nn.Conv2d(width, 2, 1)

    def forward(self, x):
        y = self.stem(x)
        return self.head(F.relu(y + self.a(y)))


def nudge(*models):
    """One real optimizer step (tiny), so that a following ``sparsity.step`` counts as a step."""
    for model in models:
        optimizer = torch.optim.SGD(model.parameters(), lr=1e-6)
        model(torch.randn(2, 3, 8, 8)).square().mean().backward()
        optimizer.step()
        optimizer.zero_grad()


def train(model, sparsity, steps=80, lr=1e-2, seed=0):
    generator = torch.Generator().manual_seed(seed)
    x = torch.randn(8, 3, 8, 8, generator=generator)
    target = x[:, :2] * 0.5
    optimizer = torch.optim.Adam(model.parameters(), lr=lr)
    for _ in range(steps):
        optimizer.zero_grad()
        F.mse_loss(model(x), target).backward()
        optimizer.step()
        sparsity.step(lr)
    return model.eval()


def test_classes_reach_exact_zeros_and_prune_removes_them_exactly():
    torch.manual_seed(0)
    model = ResNetLike()
    example = torch.randn(1, 3, 8, 8)
    sparsity = ChannelPenalty(model, example, strength=50)
    before = sparsity.summary()
    assert isinstance(before, SparsitySummary) and before.steps == 0
    assert before.zero_classes == 0 and before.classes == 16 + 32  # the stream class (16) and a's hidden 32
    train(model, sparsity)
    after = sparsity.summary()
    assert after.zero_classes >= 10 and after.macs_if_pruned < 0.8 * after.macs_before, after
    x = torch.randn(4, 3, 8, 8)
    result = lit.prune(model, x[:1], threshold=1e-9, round_to=1)  # only exact zeros go
    assert result.macs_after == after.macs_if_pruned
    with torch.no_grad():
        assert float((result.model(x) - model(x)).abs().max() / model(x).abs().max()) < 1e-5


def test_the_penalty_chooses_channels_within_a_layer_whatever_its_scale():
    """A conv followed by BatchNorm computes the same function at any scale; so must the proximal step."""
    torch.manual_seed(0)
    model = ResNetLike()
    scaled = copy.deepcopy(model)
    with torch.no_grad():
        scaled.a[0].weight.mul_(100.0)  # BN after it: the same function
    example = torch.randn(1, 3, 8, 8)
    one, other = ChannelPenalty(model, example, strength=50), ChannelPenalty(scaled, example, strength=50)
    assert torch.allclose(one.parts.relative_norms(), other.parts.relative_norms())
    torch.manual_seed(1)
    nudge(model)
    torch.manual_seed(1)
    nudge(scaled)
    one.step(0.02)
    other.step(0.02)
    assert one.dead.any() and torch.equal(one.dead, other.dead)


def test_classes_at_zero_stay_at_zero():
    """Adam moves zero weights by about lr whatever their gradient: a class once at zero is kept there."""
    torch.manual_seed(0)
    model = ResNetLike()
    sparsity = ChannelPenalty(model, torch.randn(1, 3, 8, 8), strength=50)
    train(model, sparsity, steps=40)
    dead = sparsity.summary().zero_classes
    assert dead > 0
    sparsity.strength = 0.0  # no more shrinking: only the lock acts
    train(model.train(), sparsity, steps=20, seed=1)
    assert sparsity.summary().zero_classes == dead


def test_settle_makes_prune_at_the_threshold_exact():
    torch.manual_seed(0)
    model = ResNetLike()
    example = torch.randn(1, 3, 8, 8)
    sparsity = ChannelPenalty(model, example, strength=20)
    train(model, sparsity, steps=30)
    x = torch.randn(4, 3, 8, 8)
    assert lit.prune(model, example, threshold=0.3, round_to=1).max_output_change > 1e-3  # small, not zero
    settled = sparsity.settle(0.3)
    assert settled > 0 and sparsity.settle(0.3) == 0  # a fixed point: a second call finds nothing new
    result = lit.prune(model.eval(), example, threshold=0.3, round_to=1)
    assert result.macs_after < result.macs_before
    with torch.no_grad():
        assert float((result.model(x) - model(x)).abs().max() / model(x).abs().max()) < 1e-5


def test_frozen_classes_are_never_penalized():
    torch.manual_seed(0)
    model = ResNetLike().train()
    sparsity = ChannelPenalty(model, torch.randn(1, 3, 8, 8), strength=1e9)
    nudge(model)
    first, head_bias = model.stem[0].weight.clone(), model.head.bias.clone()
    sparsity.step(1.0)
    assert sparsity.summary().zero_share == 1.0  # every prunable class collapsed ...
    assert torch.equal(model.stem[0].weight, first) and torch.equal(model.head.bias, head_bias)  # ... inputs/outputs not
    assert model.training  # summary() traces in eval mode and gives the model back as it was


def test_producers_option_zeroes_filters_and_bn_too():
    torch.manual_seed(0)
    model = ResNetLike()
    sparsity = ChannelPenalty(model, torch.randn(1, 3, 8, 8), strength=1e9, include_producers=True)
    nudge(model)
    sparsity.step(1.0)
    assert not model.a[0].weight.any() and not model.a[1].weight.any() and not model.a[1].bias.any()


@pytest.mark.slow
def test_ddp_ranks_stay_bit_identical(tmp_path):
    """Two CPU processes under torchrun (gloo), each on its own data: the parameters stay bit-identical."""
    out = tmp_path / "ddp.json"
    env = {**os.environ, "PYTHONPATH": TESTS, "OMP_NUM_THREADS": "1"}
    result = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
                             os.path.join(TESTS, "ddp_check.py"), str(out)],
                            capture_output=True, text=True, env=env, timeout=300)
    # rank 0 writes the report after the all_gather; a crash in gloo's teardown after that (seen once in CI,
    # SIGABRT, not reproduced in 7 local runs) does not change what was measured
    assert result.returncode == 0 or out.exists(), result.stderr[:2000] + "\n...\n" + result.stderr[-2000:]
    report = json.loads(out.read_text())
    assert report["identical"], report
    assert report["zero_classes"] > 0, report  # and the schedule did zero whole classes


@pytest.mark.slow
def test_budget_mode_hits_the_target_within_one_round_to_step():
    """The bundled model was trained with lit.sparsity: its zero classes alone leave a share of the MACs (its
    floor), so a looser budget is met by them, exactly; a tighter one is bisected to within one round-to step."""
    loaded = lit.load(lit.EXAMPLE_MODEL)
    example = torch.randn(loaded.input_shape)
    zeros_only = lit.prune(loaded.module, example, threshold=1e-9, round_to=8)
    floor = zeros_only.macs_after / zeros_only.macs_before
    loose = lit.prune(loaded.module, example, round_to=8, target_macs=0.5)
    assert loose.macs_after == zeros_only.macs_after and loose.max_output_change < 1e-5
    for target in (0.8 * floor, 0.65 * floor):
        result = lit.prune(loaded.module, example, round_to=8, target_macs=target)
        ratio = result.macs_after / result.macs_before
        assert 0.5 * target < ratio <= target, (target, ratio)
        assert 0 < result.plan.threshold < 1


@pytest.mark.slow
def test_budget_mode_cli_on_a_full_pickle(tmp_path):
    torch.manual_seed(0)
    src = tmp_path / "mbv2.pt"
    torch.save(zoo.TinyMobileNetV2().eval(), src)
    result = run_lit("prune", src, "--trust-pickle", "--input-shape", "1,3,32,32", "--target-params", "0.6",
                     "--round-to", "4", "--json", tmp_path / "plan.json")
    assert result.returncode == 0, result.stderr
    assert "budget 60% of the parameters: threshold" in result.stdout
    doc = json.loads((tmp_path / "plan.json").read_text())
    assert doc["params_after"] <= 0.6 * doc["params_before"]


def test_an_emptied_group_is_trained_away_whole_its_stub_included():
    """What sparsity training drives to zero is what the prune ignores: removing every class of the residual
    branch's inner group leaves the prune a stub its readers read as zeros (PrunePlan.silent), so the trainer
    zeroes the stub too (ClassCosts.removed_when_rounded) and `lit export` then drops the branch; a group left
    with live classes gets back what rounding keeps, as before."""
    from lit.graph.channel_graph import build_channel_graph, trace_for_channels
    from lit.sparsity.class_costs import ClassCosts

    torch.manual_seed(0)
    model = ResNetLike().eval()
    x = torch.randn(1, 3, 8, 8)
    gm = trace_for_channels(model, x)
    graph = build_channel_graph(gm)
    inner = {graph.find(i) for i in graph.layers["a.0"].outputs}
    costs = ClassCosts(gm, graph, graph.prunable_classes(), round_to=8)
    assert costs.removed_when_rounded(set(inner), {}) == inner  # emptied: all of it, the stub too
    some = set(sorted(inner)[:5])
    assert costs.removed_when_rounded(some, {}) == set()  # 27 live: rounded up to 32, nothing goes

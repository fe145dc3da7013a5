"""Issue 11: channel-class sparsity training (lit.sparsity) and the budget mode."""
import json
import os
import subprocess
import sys

import torch
import torch.nn.functional as F
from torch import nn

import lit
import zoo
from conftest import TESTS, run_lit
from lit.sparsity import ChannelSparsity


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
    sparsity = ChannelSparsity(model, example, strength=0.3)
    before = sparsity.summary()
    assert before.zero_classes == 0 and before.classes == 16 + 32  # the stream class (16) and a's hidden 32
    train(model, sparsity)
    after = sparsity.summary()
    assert after.zero_classes >= 10 and after.macs_if_pruned < 0.8 * after.macs_before, after
    x = torch.randn(4, 3, 8, 8)
    result = lit.prune(model, x[:1], threshold=1e-9, round_to=1)  # only exact zeros go
    assert result.macs_after == after.macs_if_pruned
    with torch.no_grad():
        assert float((result.model(x) - model(x)).abs().max() / model(x).abs().max()) < 1e-5


def test_frozen_classes_are_never_penalized():
    torch.manual_seed(0)
    model = ResNetLike().train()
    sparsity = ChannelSparsity(model, torch.randn(1, 3, 8, 8), strength=1e9)
    first, head_bias = model.stem[0].weight.clone(), model.head.bias.clone()
    sparsity.step(1.0)
    assert sparsity.summary().zero_share == 1.0  # every prunable class collapsed ...
    assert torch.equal(model.stem[0].weight, first) and torch.equal(model.head.bias, head_bias)  # ... inputs/outputs not
    assert model.training  # summary() traces in eval mode and gives the model back as it was


def test_producers_option_zeroes_filters_and_bn_too():
    torch.manual_seed(0)
    model = ResNetLike()
    sparsity = ChannelSparsity(model, torch.randn(1, 3, 8, 8), strength=1e9, include_producers=True)
    sparsity.step(1.0)
    assert not model.a[0].weight.any() and not model.a[1].weight.any() and not model.a[1].bias.any()


def test_ddp_ranks_stay_bit_identical(tmp_path):
    """Two CPU processes under torchrun (gloo), each on its own data: the parameters stay bit-identical."""
    out = tmp_path / "ddp.json"
    env = {**os.environ, "PYTHONPATH": TESTS, "OMP_NUM_THREADS": "1"}
    result = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
                             os.path.join(TESTS, "ddp_check.py"), str(out)],
                            capture_output=True, text=True, env=env, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    report = json.loads(out.read_text())
    assert report["identical"], report
    assert report["zero_classes"] > 0, report  # and the proximal step did zero whole classes


def test_budget_mode_hits_the_target_within_one_round_to_step():
    loaded = lit.load(lit.EXAMPLE_MODEL)
    example = torch.randn(loaded.input_shape)
    for target in (0.5, 0.3):
        result = lit.prune(loaded.module, example, round_to=8, target_macs=target)
        ratio = result.macs_after / result.macs_before
        assert ratio <= target and ratio > target - 0.08, (target, ratio)
        assert 0 < result.plan.threshold < 1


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

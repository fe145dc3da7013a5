"""Issue 11, part 3: the bn-scale criterion (lit.plan.criteria) beside A.4."""
import json

import pytest
import torch
from torch import nn

import lit
from lit.graph.channel_graph import trace_for_channels
from lit.plan.planner import Planner

from helpers import run_lit


class ConvBN(nn.Module):
    def __init__(self):
        super().__init__()
        self.a = nn.Conv2d(3, 16, 3, padding=1)
        self.bn = nn.BatchNorm2d(16)
        self.b = nn.Conv2d(16, 4, 3, padding=1)

    def forward(self, x):
        return self.b(torch.relu(self.bn(self.a(x))))


def silenced(model: ConvBN, channels: list[int]) -> ConvBN:
    """BatchNorm scale ~0 on ``channels`` (what flows in is nearly constant), the reader's columns large."""
    with torch.no_grad():
        model.bn.weight[channels] = 1e-4
        model.bn.running_var.uniform_(0.5, 2.0)
        model.b.weight[:, channels] *= 3.0
    return model.eval()


def test_bn_scale_removes_what_the_batchnorm_silences_and_a4_keeps_it():
    torch.manual_seed(0)
    model = silenced(ConvBN(), [1, 5, 9])
    example = torch.randn(1, 3, 8, 8)
    gm = trace_for_channels(model, example)
    assert Planner(gm).plan(0.05).groups[0].width_after == 16  # the reader's weights alone: all used
    slim = Planner(gm, "bn-scale").plan(0.05)
    kept = next(g for g in slim.groups if "a" in g.members).kept["a"]
    assert sorted(set(range(16)) - set(kept)) == [1, 5, 9]
    assert slim.criterion == "bn-scale" and slim.to_json()["criterion"] == "bn-scale"
    result = lit.prune(model, example, 0.05, criterion="bn-scale")  # the self-check proves the slicing
    assert result.params_after < result.params_before and result.self_check_error < 1e-5


def test_readers_of_channels_no_batchnorm_makes_fall_back_to_a4():
    torch.manual_seed(0)
    model = nn.Sequential(nn.Conv2d(3, 16, 3), nn.ReLU(), nn.Conv2d(16, 8, 3), nn.ReLU(), nn.Conv2d(8, 2, 1)).eval()
    with torch.no_grad():
        model[2].weight[:, [2, 3]] = 0.0
    gm = trace_for_channels(model, torch.randn(1, 3, 12, 12))
    a4, scaled = Planner(gm).plan(0.05), Planner(gm, "bn-scale").plan(0.05)
    assert [g.kept for g in a4.groups] == [g.kept for g in scaled.groups]
    assert a4.groups[0].width_after == 14


@pytest.mark.slow
def test_cli_criterion_flag(tmp_path):
    torch.manual_seed(0)
    src = tmp_path / "net.pt"
    torch.save(silenced(ConvBN(), [0, 2]), src)
    result = run_lit("prune", src, "--trust-pickle", "--input-shape", "1,3,8,8", "--round-to", "1",
                     "--criterion", "bn-scale", "--json", tmp_path / "plan.json")
    assert result.returncode == 0, result.stderr
    doc = json.loads((tmp_path / "plan.json").read_text())
    assert doc["criterion"] == "bn-scale" and doc["params_after"] < doc["params_before"]
    bad = run_lit("prune", src, "--trust-pickle", "--input-shape", "1,3,8,8", "--criterion", "l2")
    assert bad.returncode == 2 and "invalid choice" in bad.stderr


def test_unknown_criterion_is_bad_input():
    model = ConvBN().eval()
    with pytest.raises(lit.LitError, match="unknown criterion"):
        lit.prune(model, torch.randn(1, 3, 8, 8), criterion="l2")


def test_a_criterion_of_your_own_is_an_object_the_planner_takes():
    """issue 28: criteria are values; a user's (here: every column equally important) plans like a built-in."""
    import numpy as np

    from lit.plan.criteria import Criterion

    class Flat(Criterion):
        name = "flat"

        def patches(self, module, graph, use):
            shape = use.kind.patches(module).shape
            return np.ones(shape)

    model = nn.Sequential(nn.Conv2d(3, 8, 1), nn.ReLU(), nn.Conv2d(8, 4, 1)).eval()
    with torch.no_grad():
        model[2].weight[:, :3] *= 1e-4  # A.4 calls these unused; the flat criterion never does
    x = torch.randn(1, 3, 4, 4)
    assert lit.prune(model, x, threshold=0.05).model[2].in_channels == 5
    flat = lit.prune(model, x, threshold=0.05, criterion=Flat())
    assert flat.model[2].in_channels == 8 and flat.plan.criterion == "flat"

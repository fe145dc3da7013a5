"""Issue 20: a library call leaves the caller's model as it was (mode, weights, buffers, hooks)."""
import pytest
import torch
from torch import nn

import lit
from lit.api import analyze, check_onnx


class Net(nn.Module):
    def __init__(self):
        super().__init__()
        self.a = nn.Conv2d(3, 8, 3, padding=1)
        self.bn = nn.BatchNorm2d(8)
        self.b = nn.Conv2d(8, 4, 1)
        self.frozen = nn.BatchNorm2d(4)

    def forward(self, x):
        return self.frozen(self.b(torch.relu(self.bn(self.a(x)))))


def _state(model: nn.Module) -> dict:
    return {k: v.clone() for k, v in model.state_dict().items()}


@pytest.fixture()
def model():
    torch.manual_seed(0)
    net = Net()
    with torch.no_grad():
        net.b.weight[:, :3] = 0.0  # something to prune
    net.train()
    net.frozen.eval()  # a mixed-mode model: the call must give each module its own mode back
    net.calls = []
    net.a.register_forward_hook(lambda m, i, o: net.calls.append("a"))
    return net


def _assert_untouched(net: Net, state: dict) -> None:
    assert net.training and net.a.training and net.bn.training and not net.frozen.training
    after = net.state_dict()
    assert after.keys() == state.keys()
    for key, value in state.items():
        assert torch.equal(after[key], value), key
    assert len(net.a._forward_hooks) == 1


def test_every_api_call_leaves_the_model_as_it_was(model, tmp_path):
    x = torch.randn(1, 3, 8, 8)
    state = _state(model)
    result = lit.prune(model, x, threshold=1e-6, round_to=1)
    assert result.model.b.in_channels == 5 and not result.model.training
    _assert_untouched(model, state)

    merged = lit.merge(model, x)
    assert ("a", "bn") in merged.folded
    _assert_untouched(model, state)

    lit.export_onnx(model, x, tmp_path / "m.onnx")
    _assert_untouched(model, state)
    rows = check_onnx(model, tmp_path / "m.onnx")
    assert rows and all(r.passed for r in rows)
    _assert_untouched(model, state)

    assert len(analyze(model)) == 2 and lit.explain(model, x).rule("bn") == "per_channel_module"
    reshaped = lit.apply_plan(Net(), result.plan)
    assert reshaped.b.in_channels == 5
    _assert_untouched(model, state)

    sparsity = lit.ChannelSparsity(model, x, target_macs=0.5, total_steps=10)
    assert sparsity.summary().classes == 8
    _assert_untouched(model, state)
    assert model.calls, "the hook is still the caller's: it ran when LIT ran the model"


def test_a_lazy_module_initialized_by_the_trace_stays_consistent():
    """Attributes a forward() sets are put back (tests/test_written_like_yolo.py), but a lazy module's first
    call initializes it in place: it keeps that state, whole (class, weights, in_channels), and runs."""
    model = nn.Sequential(nn.LazyConv2d(8, 3), nn.ReLU(), nn.Conv2d(8, 4, 1)).eval()
    x = torch.randn(1, 3, 8, 8)
    lit.prune(model, x, threshold=1e-6)
    assert type(model[0]) is nn.Conv2d and model[0].in_channels == 3 and model[0].weight.shape == (8, 3, 3, 3)
    assert model(x).shape == (1, 4, 6, 6)

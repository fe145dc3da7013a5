"""BatchNorm folding against the unfolded model, on random statistics (negative gamma, odd eps)."""
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from lit.apply.batchnorm_merge import merge_batchnorm


def randomize_bn(model: nn.Module, seed: int = 0) -> nn.Module:
    generator = torch.Generator().manual_seed(seed)
    for m in model.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm) and m.running_mean is not None:
            n = m.num_features
            m.running_mean.copy_(torch.randn(n, generator=generator))
            m.running_var.copy_(torch.rand(n, generator=generator) * 2 + 0.1)
            if m.affine:
                m.weight.data.copy_(torch.randn(n, generator=generator))  # about half negative
                m.bias.data.copy_(torch.randn(n, generator=generator))
    return model.eval()


def assert_merged_equal(model, x, folded: int, kept: int = 0):
    model = randomize_bn(model)
    with torch.no_grad():
        expected = model(x)
    result = merge_batchnorm(model, x[:1])
    assert len(result.folded) == folded and len(result.kept) == kept, (result.folded, result.kept)
    with torch.no_grad():
        got = result.model(x)
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5 * expected.abs().max().item())
    remaining = sum(isinstance(m, nn.modules.batchnorm._BatchNorm) for m in result.model.modules())
    assert remaining == kept
    return result


@pytest.mark.parametrize("bias", [True, False])
@pytest.mark.parametrize("dims", [1, 2, 3])
def test_conv_bn(dims, bias):
    conv = [nn.Conv1d, nn.Conv2d, nn.Conv3d][dims - 1]
    bn = [nn.BatchNorm1d, nn.BatchNorm2d, nn.BatchNorm3d][dims - 1]
    model = nn.Sequential(conv(4, 6, 3, bias=bias, groups=2), bn(6, eps=1e-3), nn.ReLU())
    assert_merged_equal(model, torch.randn(3, 4, *[7] * dims), folded=1)


@pytest.mark.parametrize("dims,groups", [(1, 1), (2, 1), (2, 2), (3, 2)])
def test_transposed_conv_bn(dims, groups):
    conv = [nn.ConvTranspose1d, nn.ConvTranspose2d, nn.ConvTranspose3d][dims - 1]
    bn = [nn.BatchNorm1d, nn.BatchNorm2d, nn.BatchNorm3d][dims - 1]
    model = nn.Sequential(conv(4, 6, 2, stride=2, groups=groups), bn(6, eps=0.1))
    assert_merged_equal(model, torch.randn(2, 4, *[5] * dims), folded=1)


def test_linear_bn():
    model = nn.Sequential(nn.Linear(5, 7, bias=False), nn.BatchNorm1d(7, eps=1e-2), nn.Linear(7, 2))
    assert_merged_equal(model, torch.randn(4, 5), folded=1)


class Functional(nn.Module):
    """Residual add and functional ops in forward: the merger must work from the graph."""

    def __init__(self):
        super().__init__()
        self.conv1, self.bn1 = nn.Conv2d(3, 8, 3, padding=1), nn.BatchNorm2d(8)
        self.conv2 = nn.Conv2d(8, 8, 3, padding=1, bias=False)
        self.after_relu = nn.BatchNorm2d(8)  # Conv -> ReLU -> BN: not foldable
        self.shared = nn.Conv2d(8, 8, 1)
        self.bn_a, self.bn_b = nn.BatchNorm2d(8), nn.BatchNorm2d(8)  # both read `shared`: not foldable
        self.add_bn = nn.BatchNorm2d(8)  # after an add: not foldable

    def forward(self, x):
        y = F.relu(self.bn1(self.conv1(x)))
        y = self.after_relu(F.relu(self.conv2(y)))
        s = self.shared(y)
        z = self.bn_a(s) + self.bn_b(s)
        return self.add_bn(z + y)


def test_unfoldable_patterns_kept_and_still_correct():
    result = assert_merged_equal(Functional(), torch.randn(2, 3, 9, 9), folded=1, kept=4)
    reasons = dict(result.kept)
    assert "not a conv or linear" in reasons["after_relu"] or "not a layer" in reasons["after_relu"]
    assert "also read elsewhere" in reasons["bn_a"] and "also read elsewhere" in reasons["bn_b"]
    assert result.folded == [("conv1", "bn1")]
    assert result.layers_after == result.layers_before - 1  # bn1's node: the export drops the identity


def test_bn_without_running_stats_is_kept():
    model = nn.Sequential(nn.Conv2d(3, 4, 3), nn.BatchNorm2d(4, track_running_stats=False))
    result = merge_batchnorm(model, torch.randn(1, 3, 6, 6))
    assert result.folded == [] and "running statistics" in result.kept[0][1]


def test_linear_on_sequence_is_not_folded():
    # BatchNorm1d on (N, L, F) normalizes L, not the Linear's features
    model = nn.Sequential(nn.Linear(5, 6), nn.BatchNorm1d(4)).eval()
    result = merge_batchnorm(model, torch.randn(2, 4, 5))
    assert result.folded == [] and "Linear output" in result.kept[0][1]


def test_original_model_is_untouched(small_shg):
    before = {k: v.clone() for k, v in small_shg.state_dict().items()}
    merge_batchnorm(small_shg, torch.randn(1, 2, 64, 64))
    after = small_shg.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)


def test_batchnorm_subclass_with_activation_folds_and_keeps_its_activation(tmp_path):
    import onnx

    from lit.onnx.io import export

    import zoo

    model = randomize_bn(zoo.PartlyTraceable())
    x = torch.randn(2, 3, 8, 8)
    with torch.no_grad():
        expected = model(x)
    result = merge_batchnorm(model, x[:1])
    assert sorted(result.folded) == [("conv1", "bn1"), ("conv2", "bn2")] and result.kept == []
    assert isinstance(result.model.bn1, zoo.BatchNormAct)  # the class and its ReLU stay
    with torch.no_grad():
        torch.testing.assert_close(result.model(x), expected, rtol=1e-5, atol=1e-5 * expected.abs().max().item())
    path = tmp_path / "m.onnx"
    export(result.model, x[:1], path)
    ops = [n.op_type for n in onnx.load(str(path)).graph.node]
    assert "BatchNormalization" not in ops and ops.count("Relu") == 2

"""A.4 against hand-computed cases and against the layer's real behaviour."""
import numpy as np
import pytest
import torch
from torch import nn

from lit.significance import significance


def reference_patches(weight: np.ndarray, layout: str, groups: int) -> np.ndarray:
    """Full (F, C) patch-activation matrix, written with plain loops; zero outside a filter's group."""
    if layout == "transposed":
        c_total, f_per_group = weight.shape[:2]
        f_total = f_per_group * groups
        full = np.zeros((f_total, c_total))
        for c in range(c_total):
            g = c // (c_total // groups)
            for j in range(f_per_group):
                full[g * f_per_group + j, c] = np.abs(weight[c, j]).sum()
        return full
    f_total, c_per_group = weight.shape[:2]
    full = np.zeros((f_total, c_per_group * groups))
    for f in range(f_total):
        g = f // (f_total // groups)
        for j in range(c_per_group):
            full[f, g * c_per_group + j] = np.abs(weight[f, j]).sum()
    return full


def check_against_reference(weight, layout, groups):
    full = reference_patches(weight.numpy().astype(np.float64), layout, groups)
    sig = significance(weight, layout, groups)
    a_c, a_f = full.sum(axis=0), full.sum(axis=1)
    np.testing.assert_allclose(sig.channel_activation, a_c, rtol=1e-6)
    np.testing.assert_allclose(sig.filter_activation, a_f, rtol=1e-6)
    np.testing.assert_allclose(sig.channel_significance, a_c / a_c.max(), rtol=1e-6)
    np.testing.assert_allclose(sig.filter_significance, a_f / a_f.max(), rtol=1e-6)


def test_hand_computed_1x1():
    # filters x channels, 1x1 kernel: A[f, c] = |w|
    w = torch.tensor([[1.0, -2.0, 0.0], [3.0, 0.0, 0.01]]).reshape(2, 3, 1, 1)
    sig = significance(w, "conv")
    np.testing.assert_allclose(sig.channel_activation, [4.0, 2.0, 0.01])
    np.testing.assert_allclose(sig.filter_activation, [3.0, 3.01])
    np.testing.assert_allclose(sig.channel_significance, [1.0, 0.5, 0.0025])
    np.testing.assert_allclose(sig.filter_significance, [3.0 / 3.01, 1.0])
    assert sig.unused_channels(0.05).tolist() == [2]
    assert sig.unused_filters(0.05).tolist() == []


def test_threshold_is_strict():
    w = torch.tensor([[1.0, 0.05]]).reshape(1, 2, 1, 1)
    sig = significance(w, "conv")
    assert sig.unused_channels(0.05).tolist() == []  # exactly at the threshold counts as used
    assert sig.unused_channels(0.0500001).tolist() == [1]


def test_patch_sums_over_kernel():
    w = torch.zeros(1, 2, 3, 3)
    w[0, 0] = (torch.arange(9.0) - 4).reshape(3, 3)  # |.| sums to 20
    w[0, 1, 1, 1] = 5.0
    sig = significance(w, "conv")
    np.testing.assert_allclose(sig.patch_activation, [[20.0, 5.0]])


@pytest.mark.parametrize("module", [
    nn.Conv1d(6, 4, 3), nn.Conv2d(6, 4, 3), nn.Conv3d(6, 4, 2),
    nn.Conv2d(6, 4, 3, groups=2), nn.Conv2d(6, 6, 3, groups=6), nn.Conv2d(4, 8, 3, groups=4),
])
def test_conv_kinds_match_reference(module):
    check_against_reference(module.weight.detach(), "conv", module.groups)


@pytest.mark.parametrize("module", [
    nn.ConvTranspose1d(6, 4, 3), nn.ConvTranspose2d(6, 4, 3), nn.ConvTranspose3d(3, 5, 2),
    nn.ConvTranspose2d(6, 4, 3, groups=2), nn.ConvTranspose2d(4, 4, 3, groups=4),
])
def test_transposed_kinds_match_reference(module):
    check_against_reference(module.weight.detach(), "transposed", module.groups)


def test_linear_is_a_1x1_patch():
    w = torch.tensor([[1.0, 2.0], [0.0, -4.0], [1.0, 0.0]])
    sig = significance(w, "linear")
    np.testing.assert_allclose(sig.channel_activation, [2.0, 6.0])
    np.testing.assert_allclose(sig.filter_activation, [3.0, 4.0, 1.0])


def test_grouped_channel_counts_only_own_group():
    conv = nn.Conv2d(4, 4, 1, groups=2, bias=False)
    with torch.no_grad():
        conv.weight.copy_(torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0]).reshape(4, 2, 1, 1))
    sig = significance(conv.weight, "conv", 2)
    # group 0: filters 0,1 read channels 0,1; group 1: filters 2,3 read channels 2,3
    np.testing.assert_allclose(sig.channel_activation, [1 + 3, 2 + 4, 5 + 7, 6 + 8])


def test_all_zero_layer_gives_zero_not_nan():
    sig = significance(torch.zeros(3, 2, 3, 3), "conv")
    assert np.all(sig.channel_significance == 0) and np.all(sig.filter_significance == 0)
    assert sig.unused_channels().tolist() == [0, 1]


def test_nonfinite_weights_are_counted_not_propagated():
    w = torch.ones(3, 4, 1, 1)
    w[1, 2, 0, 0] = float("nan")
    w[2, 0, 0, 0] = float("inf")
    w[:, 3] = 0.0
    sig = significance(w, "conv")
    assert sig.nonfinite_weights == 2
    assert np.all(np.isfinite(sig.channel_significance)) and np.all(np.isfinite(sig.filter_significance))
    assert sig.nonfinite_channels.tolist() == [True, False, True, False]
    assert sig.unused_channels().tolist() == [3]  # dead channel found; the NaN/Inf ones are never "unused"


def test_zero_significance_channel_really_does_not_matter():
    torch.manual_seed(0)
    conv = nn.Conv2d(5, 7, 3, padding=1)
    with torch.no_grad():
        conv.weight[:, 3] = 0.0
    sig = significance(conv.weight, "conv")
    assert sig.unused_channels().tolist() == [3]
    x = torch.randn(2, 5, 8, 8)
    y = x.clone()
    y[:, 3] = torch.randn(2, 8, 8) * 100
    torch.testing.assert_close(conv(x), conv(y))


def test_large_layer_chunked_matches_whole_tensor_sums():
    torch.manual_seed(1)
    w = torch.randn(700, 300, 3, 3)
    sig = significance(w, "conv")
    np.testing.assert_allclose(sig.channel_activation, w.double().abs().sum(dim=(0, 2, 3)).numpy(), rtol=1e-6)
    np.testing.assert_allclose(sig.filter_activation, w.double().abs().sum(dim=(1, 2, 3)).numpy(), rtol=1e-6)

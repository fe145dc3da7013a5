"""lit_app/figures.py on its own: shapes, white at zero, bars aligned with rows and columns,
histograms that count what they claim, pooling that keeps the strongest weight."""
import matplotlib
import numpy as np
import pytest
import torch
from matplotlib.patches import StepPatch
from torch import nn

from lit.formats.weighted_layers import layers_of_module
from lit.significance import significance
from lit_app import figures


def layer_of(module):
    return layers_of_module(module)[0]


def test_matrix_layout_rows_are_channels_columns_are_filters():
    conv = nn.Conv2d(3, 5, (2, 4), bias=False)
    with torch.no_grad():
        conv.weight.copy_(torch.arange(5 * 3 * 2 * 4, dtype=torch.float32).reshape(5, 3, 2, 4))
    image = figures.weight_image(layer_of(conv))
    assert image.pixels.shape == (3 * 2, 5 * 4) and image.cell == (2, 4) and not image.downsampled
    f, c, i, j = 4, 1, 1, 2
    assert image.pixels[c * 2 + i, f * 4 + j] == conv.weight[f, c, i, j].item()


@pytest.mark.parametrize("module", [nn.Conv2d(6, 4, 3, groups=2), nn.ConvTranspose2d(4, 6, 3, groups=2)])
def test_grouped_patches_are_zero_outside_the_group(module):
    layer = layer_of(module)
    full = figures.full_patches(layer)
    assert full.shape[:2] == (layer.filters, layer.channels)
    half_f, half_c = layer.filters // 2, layer.channels // 2
    assert torch.all(full[:half_f, half_c:] == 0) and torch.all(full[half_f:, :half_c] == 0)
    assert torch.all(full[:half_f, :half_c] != 0)


def test_white_exactly_at_zero_in_the_rendered_matrix():
    cmap, norm = figures.WEIGHT_CMAP, matplotlib.colors.Normalize(-2.0, 2.0)
    assert cmap(norm(0.0))[:3] == (1.0, 1.0, 1.0)
    assert cmap(norm(2.0))[0] > 0.7 > cmap(norm(2.0))[2]  # positive is red
    assert cmap(norm(-2.0))[2] > 0.7 > cmap(norm(-2.0))[0]  # negative is blue
    conv = nn.Conv2d(4, 4, 1, bias=False)
    with torch.no_grad():
        conv.weight.copy_(torch.tensor([[1.0, 0.0, -1.0, 0.5]] * 4).reshape(4, 4, 1, 1))
    layer = layer_of(conv)
    fig = figures.layer_figure(layer, significance(layer.weight), 0.05)
    fig.canvas.draw()
    pixels = np.asarray(fig.canvas.buffer_rgba())
    ax = fig.axes[0]

    def colour_at(filter_index, channel_index):
        x, y = ax.transData.transform((filter_index + 0.5, channel_index + 0.5))
        return pixels[int(pixels.shape[0] - y), int(x), :3]

    assert tuple(colour_at(2, 1)) == (255, 255, 255)  # W[f=2, c=1] == 0
    assert colour_at(2, 0)[0] > 200 and colour_at(2, 0)[2] < 100  # W = +1: red
    assert colour_at(0, 2)[2] > 200 and colour_at(0, 2)[0] < 100  # W = -1: blue


def test_bars_align_with_matrix_rows_and_columns():
    conv = nn.Conv2d(7, 5, 3)
    with torch.no_grad():
        conv.weight[:, 3] = 0.0
    layer = layer_of(conv)
    sig = significance(layer.weight)
    fig = figures.layer_figure(layer, sig, 0.05)
    ax_b, ax_d, ax_e = fig.axes[:3]
    assert ax_d.get_ylim() == ax_b.get_ylim() == (7, 0)
    assert ax_e.get_xlim() == ax_b.get_xlim() == (0, 5)
    channel_bars = [p for p in ax_d.patches if isinstance(p, StepPatch)][0]
    filter_bars = [p for p in ax_e.patches if isinstance(p, StepPatch)][0]
    np.testing.assert_array_equal(channel_bars.get_data().edges, np.arange(8))
    np.testing.assert_allclose(channel_bars.get_data().values, sig.channel_significance)
    np.testing.assert_array_equal(filter_bars.get_data().edges, np.arange(6))
    marked = [p for p in ax_d.patches if isinstance(p, StepPatch)][1].get_data().values
    assert marked.tolist() == [0, 0, 0, 1, 0, 0, 0]  # the unused channel is marked on its own row
    assert "1 unused" in ax_d.get_title()


@pytest.mark.parametrize("threshold", [0.05, 0.3, 0.0])
def test_usage_histogram_counts(threshold):
    values = np.array([0.0, 0.01, 0.049, 0.05, 0.2, 0.31, 0.5, 0.99, 1.0])
    fig = figures.usage_histogram(values, threshold, "channels", "F")
    heights = [p.get_height() for p in fig.axes[0].patches]
    assert sum(heights) == len(values)
    expected_unused = int((values < threshold).sum())
    if threshold > 0:
        assert heights[0] == expected_unused
    assert f"{expected_unused} of {len(values)} unused" in fig.axes[0].get_title()


def test_weight_distribution_histogram_and_fit():
    torch.manual_seed(0)
    w = torch.randn(64, 32, 3, 3)
    w[0, 0, 0, 0] = float("nan")
    fig = figures.weight_distribution(w)
    ax = fig.axes[0]
    assert sum(p.get_height() for p in ax.patches) == w.numel() - 1  # the NaN is left out
    (line,) = ax.get_lines()
    assert line.get_linestyle() == ":" and line.get_color() == "r"


def test_large_layer_pooled_keeps_strongest_weight_with_sign():
    conv = nn.Conv2d(700, 600, 3, bias=False)
    with torch.no_grad():
        conv.weight.mul_(0.01)
        conv.weight[123, 456, 1, 2] = -5.0
    image = figures.weight_image(layer_of(conv), max_pixels=512)
    assert image.downsampled and max(image.pixels.shape) <= 512
    assert image.pixels.min() == -5.0 and image.limit == 5.0
    row, col = (456 * 3 + 1) // image.block[0], (123 * 3 + 2) // image.block[1]
    assert image.pixels[row, col] == -5.0


def test_png_bytes():
    fig = figures.usage_histogram(np.array([0.1, 0.9]), 0.05, "filters", "H")
    data = figures.to_png(fig)
    assert data[:8] == b"\x89PNG\r\n\x1a\n"

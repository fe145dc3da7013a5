"""The figures of the layer page (thesis figure 6.7), as matplotlib Figures; no Streamlit here.

Letters as in the thesis: (B) weight matrix, (C) colour key, (D) channel significance,
(E) filter significance, (F) channel usage histogram, (G) |w| distribution with a fitted
normal, (H) filter usage histogram. One figure per plot, Agg backend; `to_png` closes it.
"""
from __future__ import annotations

import io
import math
from dataclasses import dataclass

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from matplotlib.colors import LinearSegmentedColormap  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from lit.layers import Layer  # noqa: E402
from lit.significance import Significance, filter_major  # noqa: E402

# odd N: the middle entry, where 0 lands with symmetric limits, is exactly white
WEIGHT_CMAP = LinearSegmentedColormap.from_list("lit_weights", [(0.13, 0.35, 0.80), (1, 1, 1), (0.80, 0.10, 0.10)], N=255)
USED, UNUSED = "#4c72b0", "#dd8452"
MAX_PIXELS = 1024  # per axis of the weight matrix image; beyond it, max-|w| pooling


@dataclass
class MatrixImage:
    """The weight matrix as pixels: channel c spans rows [c*kh, (c+1)*kh), filter f columns [f*kw, (f+1)*kw)."""

    pixels: np.ndarray  # signed weights, possibly pooled
    channels: int
    filters: int
    cell: tuple[int, int]  # (kh, kw) of one patch
    block: tuple[int, int]  # pooling block (1, 1) when shown at full resolution
    limit: float  # symmetric colour limit

    @property
    def downsampled(self) -> bool:
        return self.block != (1, 1)


def full_patches(layer: Layer) -> torch.Tensor:
    """(F, C, kh, kw) with zeros where a filter's group does not read the channel."""
    w = filter_major(layer.weight.detach().float(), layer.layout, layer.groups)
    filters, per_group = w.shape[:2]
    kernel = w.shape[2:]
    kw = kernel[-1] if kernel else 1
    kh = math.prod(kernel[:-1]) if len(kernel) > 1 else 1
    w = w.reshape(filters, per_group, kh, kw)
    if layer.groups == 1:
        return w
    full = torch.zeros(filters, per_group * layer.groups, kh, kw)
    group_of_filter = torch.arange(filters) // (filters // layer.groups)
    columns = group_of_filter[:, None] * per_group + torch.arange(per_group)[None, :]
    full[torch.arange(filters)[:, None], columns] = w
    return full


def weight_image(layer: Layer, max_pixels: int = MAX_PIXELS) -> MatrixImage:
    w = full_patches(layer)
    filters, channels, kh, kw = w.shape
    pixels = w.permute(1, 2, 0, 3).reshape(channels * kh, filters * kw)
    finite = torch.nan_to_num(pixels, nan=0.0, posinf=0.0, neginf=0.0)
    block = (max(1, math.ceil(pixels.shape[0] / max_pixels)), max(1, math.ceil(pixels.shape[1] / max_pixels)))
    if block != (1, 1):  # keep each block's strongest weight, with its sign
        x = finite[None, None]
        high = F.max_pool2d(x, block, ceil_mode=True)[0, 0]
        low = -F.max_pool2d(-x, block, ceil_mode=True)[0, 0]
        finite = torch.where(high >= -low, high, low)
    limit = float(finite.abs().max()) or 1.0
    return MatrixImage(finite.numpy(), channels, filters, (kh, kw), block, limit)


def layer_figure(layer: Layer, sig: Significance, threshold: float, image: MatrixImage | None = None) -> Figure:
    """(B) weight matrix with (C) colour key, (D) channel bars beside its rows, (E) filter bars below its columns."""
    image = image or weight_image(layer)
    fig = plt.figure(figsize=(10, 8), layout="constrained")
    grid = fig.add_gridspec(2, 3, width_ratios=[5, 1.2, 0.25], height_ratios=[5, 1.2])
    ax_b = fig.add_subplot(grid[0, 0])
    ax_d = fig.add_subplot(grid[0, 1], sharey=ax_b)
    ax_e = fig.add_subplot(grid[1, 0], sharex=ax_b)
    ax_c = fig.add_subplot(grid[0, 2])
    shown = ax_b.imshow(image.pixels, cmap=WEIGHT_CMAP, vmin=-image.limit, vmax=image.limit, aspect="auto",
                        interpolation="nearest", extent=(0, image.filters, image.channels, 0))
    ax_b.set_ylabel("input channel")
    ax_b.set_title("(B) weights" + (f" — max-|w| pooled {image.block[0]}x{image.block[1]}" if image.downsampled else ""))
    ax_b.tick_params(labelbottom=False)
    fig.colorbar(shown, cax=ax_c, label="(C) weight")

    edges_c, edges_f = np.arange(image.channels + 1), np.arange(image.filters + 1)
    unused_c = sig.unused_channels(threshold)
    unused_f = sig.unused_filters(threshold)
    ax_d.stairs(sig.channel_significance, edges_c, orientation="horizontal", fill=True, color=USED)
    ax_d.stairs(_only(sig.channel_significance, unused_c, 1.0), edges_c, orientation="horizontal", fill=True,
                color=UNUSED, alpha=0.5)
    ax_d.axvline(threshold, color="k", lw=0.8, ls="--")
    ax_d.set_xlim(0, 1)
    ax_d.set_title(f"(D) channels\n{len(unused_c)} unused", fontsize=9)
    ax_d.tick_params(labelleft=False)

    ax_e.stairs(sig.filter_significance, edges_f, fill=True, color=USED)
    ax_e.stairs(_only(sig.filter_significance, unused_f, 1.0), edges_f, fill=True, color=UNUSED, alpha=0.5)
    ax_e.axhline(threshold, color="k", lw=0.8, ls="--")
    ax_e.set_ylim(1, 0)
    ax_e.set_xlabel(f"filter (output channel) — (E) significance, {len(unused_f)} unused")
    ax_b.set_xlim(0, image.filters)
    ax_b.set_ylim(image.channels, 0)
    for axis in (ax_b.xaxis, ax_b.yaxis):
        axis.set_major_locator(MaxNLocator(integer=True))
    return fig


def _only(values: np.ndarray, indices: np.ndarray, fill: float) -> np.ndarray:
    """A full-height marker at the given indices (the unused ones), zero elsewhere."""
    marked = np.zeros_like(values)
    marked[indices] = fill
    return marked


def usage_histogram(significance: np.ndarray, threshold: float, what: str, letter: str) -> Figure:
    """(F)/(H): how many channels or filters have each significance; bins start at the threshold."""
    fig, ax = plt.subplots(figsize=(4.5, 3), layout="constrained")
    edges = usage_bins(threshold)
    counts, _ = np.histogram(np.clip(significance, 0.0, 1.0), bins=edges)
    colours = [UNUSED] + [USED] * (len(counts) - 1) if threshold > 0 else [USED] * len(counts)
    ax.bar(edges[:-1], counts, width=np.diff(edges), align="edge", color=colours, edgecolor="white")
    unused = int((significance < threshold).sum())
    ax.set_title(f"({letter}) {what} usage: {unused} of {len(significance)} unused", fontsize=10)
    ax.set_xlabel("significance")
    ax.set_ylabel(what)
    ax.set_xlim(0, 1)
    return fig


def usage_bins(threshold: float, width: float = 0.05) -> np.ndarray:
    """First bin [0, threshold) holds exactly the unused ones; then bins of `width` up to 1 (inclusive)."""
    start = [0.0, threshold] if threshold > 0 else [0.0]
    rest = np.arange(threshold + width, 1.0, width) if threshold < 1 else np.array([])
    edges = np.unique(np.concatenate([start, rest, [1.0 + 1e-9]]))
    return edges


def weight_distribution(weight: torch.Tensor) -> Figure:
    """(G) histogram of |w| with a fitted normal (red dotted), as in the thesis."""
    values = weight.detach().float().abs().flatten()
    if not torch.isfinite(values).all():  # masking copies: only when there is something to drop
        values = values[torch.isfinite(values)]
    fig, ax = plt.subplots(figsize=(4.5, 3), layout="constrained")
    if values.numel():
        top = float(values.max()) or 1.0
        counts = torch.histc(values, bins=60, min=0.0, max=top).numpy()  # one pass, also for 10^8 weights
        edges = np.linspace(0.0, top, 61)
        ax.bar(edges[:-1], counts, width=np.diff(edges), align="edge", color="#8c8c8c")
        mean, std = float(values.mean()), float(values.std()) if values.numel() > 1 else 0.0
        if std > 0:
            x = np.linspace(0.0, top, 200)
            pdf = np.exp(-0.5 * ((x - mean) / std) ** 2) / (std * math.sqrt(2 * math.pi))
            ax.plot(x, pdf * values.numel() * (edges[1] - edges[0]), "r:", lw=2, label=f"N({mean:.3g}, {std:.3g}²)")
            ax.legend(fontsize=8)
    ax.set_title("(G) weight distribution |w|", fontsize=10)
    ax.set_xlabel("|w|")
    return fig


def unused_fraction_chart(names: list[str], channel_fraction: list[float], filter_fraction: list[float]) -> Figure:
    """Overview: share of unused channels and filters per layer, in network order."""
    fig, ax = plt.subplots(figsize=(10, 3.2), layout="constrained")
    x = np.arange(len(names))
    ax.bar(x - 0.2, channel_fraction, 0.4, label="channels", color=USED)
    ax.bar(x + 0.2, filter_fraction, 0.4, label="filters", color=UNUSED)
    ax.set_ylabel("unused fraction")
    ax.set_ylim(0, 1)
    ax.set_xlabel("layer (network order)")
    ax.legend(fontsize=8)
    if len(names) <= 40:
        ax.set_xticks(x, names, rotation=90, fontsize=6)
    return fig


def to_png(fig: Figure, dpi: int = 100) -> bytes:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=dpi)
    plt.close(fig)
    return buffer.getvalue()

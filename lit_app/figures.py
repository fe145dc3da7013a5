"""The figures of the layer page (thesis figure 6.7), as matplotlib Figures; no Streamlit here.

Letters as in the thesis: (B) weight matrix, (C) colour key, (D) channel significance,
(E) filter significance, (F) channel usage histogram, (G) |w| distribution with a fitted
normal, (H) filter usage histogram. One Figure per plot, drawn by Agg; pyplot is never used
(no global figure registry: figures can be drawn from the viewer's prefetch thread).
"""
from __future__ import annotations

import io
import math
import threading
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import LinearSegmentedColormap
from matplotlib.figure import Figure
from matplotlib.patches import StepPatch
from matplotlib.ticker import MaxNLocator

from lit.apply.pruning import CurvePoint
from lit.formats.weighted_layers import Layer
from lit.significance import Significance, all_finite, filter_major

# odd N: the middle entry, where 0 lands with symmetric limits, is exactly white
WEIGHT_CMAP = LinearSegmentedColormap.from_list("lit_weights", [(0.13, 0.35, 0.80), (1, 1, 1), (0.80, 0.10, 0.10)], N=255)
USED, UNUSED = "#4c72b0", "#dd8452"
_DRAWING = threading.Lock()  # Agg's text rendering shares font objects between threads (the viewer's prefetch)
MAX_PIXELS = 768  # per axis: about what the matrix axes show on screen; beyond it, max-|w| pooling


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
    if not all_finite(w):
        w = torch.nan_to_num(w, nan=0.0, posinf=0.0, neginf=0.0)
    if channels * kh <= max_pixels and filters * kw <= max_pixels:
        pixels = w.permute(1, 2, 0, 3).reshape(channels * kh, filters * kw)
        block = (1, 1)
    else:  # one pixel per block of patches: its strongest weight, with its sign (max-|w| pooling)
        bc, bf = math.ceil(channels * kh / max_pixels), math.ceil(filters * kw / max_pixels)
        bc, bf = math.ceil(bc / kh) if kh > 1 else bc, math.ceil(bf / kw) if kw > 1 else bf
        bc, bf = max(bc, 1), max(bf, 1)
        padded = F.pad(w, (0, 0, 0, 0, 0, (-channels) % bc, 0, (-filters) % bf))
        blocks = padded.reshape(padded.shape[0] // bf, bf, padded.shape[1] // bc, bc, kh * kw)
        high, low = blocks.amax(dim=(1, 3, 4)), blocks.amin(dim=(1, 3, 4))
        pixels = torch.where(high >= -low, high, low).T  # (channel blocks, filter blocks)
        block = (bc * kh, bf * kw)  # in weights per pixel, for the page's note
    limit = float(pixels.abs().max()) or 1.0
    return MatrixImage(pixels.contiguous().numpy(), channels, filters, (kh, kw), block, limit)


def _figure(**kwargs) -> Figure:
    """A Figure on its own Agg canvas: no pyplot, no global registry."""
    fig = Figure(**kwargs)
    FigureCanvasAgg(fig)
    return fig


def layer_figure(layer: Layer, sig: Significance, threshold: float, image: MatrixImage | None = None) -> Figure:
    """(B) weight matrix with (C) colour key, (D) channel bars beside its rows, (E) filter bars below its columns."""
    image = image or weight_image(layer)
    fig = _figure(figsize=(10, 8))  # fixed margins: constrained layout costs more than the drawing
    grid = fig.add_gridspec(2, 3, width_ratios=[5, 1.2, 0.25], height_ratios=[5, 1.2], left=0.08, right=0.92,
                            bottom=0.07, top=0.94, wspace=0.08, hspace=0.1)
    ax_b = fig.add_subplot(grid[0, 0])
    ax_d = fig.add_subplot(grid[0, 1], sharey=ax_b)
    ax_e = fig.add_subplot(grid[1, 0], sharex=ax_b)
    ax_c = fig.add_subplot(grid[0, 2])
    shown = ax_b.imshow(image.pixels, cmap=WEIGHT_CMAP, vmin=-image.limit, vmax=image.limit, aspect="auto",
                        interpolation="nearest", extent=(0, image.filters, image.channels, 0))
    ax_b.set_ylabel("input channel")
    ax_b.set_title("(B) weights" + (f" — max-|w| pooled {image.block[0]}x{image.block[1]}" if image.downsampled else ""))
    ax_b.tick_params(labelbottom=False)
    fig.colorbar(shown, cax=ax_c).set_label("(C) weight")

    edges_c, edges_f = np.arange(image.channels + 1), np.arange(image.filters + 1)
    unused_c = sig.unused_channels(threshold)
    unused_f = sig.unused_filters(threshold)
    _stairs(ax_d, sig.channel_significance, edges_c, "horizontal", USED)
    _stairs(ax_d, _only(sig.channel_significance, unused_c, 1.0), edges_c, "horizontal", UNUSED, alpha=0.5)
    ax_d.axvline(threshold, color="k", lw=0.8, ls="--")
    ax_d.set_xlim(0, 1)
    ax_d.set_title(f"(D) channels\n{len(unused_c)} unused", fontsize=9)
    ax_d.tick_params(labelleft=False)

    _stairs(ax_e, sig.filter_significance, edges_f, "vertical", USED)
    _stairs(ax_e, _only(sig.filter_significance, unused_f, 1.0), edges_f, "vertical", UNUSED, alpha=0.5)
    ax_e.axhline(threshold, color="k", lw=0.8, ls="--")
    ax_e.set_ylim(1, 0)
    ax_e.set_xlabel(f"filter (output channel) — (E) significance, {len(unused_f)} unused")
    ax_b.set_xlim(0, image.filters)
    ax_b.set_ylim(image.channels, 0)
    for axis in (ax_b.xaxis, ax_b.yaxis):
        axis.set_major_locator(MaxNLocator(integer=True))
    return fig


def _stairs(ax, values, edges, orientation: str, colour: str, alpha: float = 1.0) -> None:
    """One filled step path per bar series: one artist for thousands of bars. Added without
    autoscaling (the limits are set from the matrix), which is what makes large layers fast."""
    ax.add_artist(StepPatch(values, edges, orientation=orientation, fill=True, color=colour, alpha=alpha))


def _only(values: np.ndarray, indices: np.ndarray, fill: float) -> np.ndarray:
    """A full-height marker at the given indices (the unused ones), zero elsewhere."""
    marked = np.zeros_like(values)
    marked[indices] = fill
    return marked


def _small_figure():
    fig = _figure(figsize=(4.5, 3))
    ax = fig.subplots()
    fig.subplots_adjust(left=0.16, right=0.97, bottom=0.17, top=0.88)
    return fig, ax


def usage_histogram(significance: np.ndarray, threshold: float, what: str, letter: str) -> Figure:
    """(F)/(H): how many channels or filters have each significance; bins start at the threshold."""
    fig, ax = _small_figure()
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
    fig, ax = _small_figure()
    stats = _abs_histogram(weight.detach().reshape(-1), bins=60)
    if stats is not None:
        counts, edges, mean, std, count = stats
        ax.bar(edges[:-1], counts, width=np.diff(edges), align="edge", color="#8c8c8c")
        if std > 0:
            x = np.linspace(edges[0], edges[-1], 200)
            pdf = np.exp(-0.5 * ((x - mean) / std) ** 2) / (std * math.sqrt(2 * math.pi))
            ax.plot(x, pdf * count * (edges[1] - edges[0]), "r:", lw=2, label=f"N({mean:.3g}, {std:.3g}²)")
            ax.legend(fontsize=8)
    ax.set_title("(G) weight distribution |w|", fontsize=10)
    ax.set_xlabel("|w|")
    return fig


def _abs_histogram(flat: torch.Tensor, bins: int, chunk: int = 1 << 21):
    """Histogram, mean and std of the finite |w|, one pass in cache-sized chunks (no full |W| copy)."""
    flat = flat.float()
    if not all_finite(flat):  # rare: drop NaN/Inf once, up front
        flat = flat[torch.isfinite(flat)]
    if flat.numel() == 0:
        return None
    low, high = torch.aminmax(flat)
    top = max(-float(low), float(high)) or 1.0
    counts = torch.zeros(bins, dtype=torch.float64)
    total = total_sq = 0.0
    for start in range(0, flat.numel(), chunk):
        part = flat[start : start + chunk].abs()
        counts += torch.histc(part, bins=bins, min=0.0, max=top).double()
        total += float(part.sum(dtype=torch.float64))
        total_sq += float(torch.dot(part, part))
    mean = total / flat.numel()
    std = math.sqrt(max(total_sq / flat.numel() - mean * mean, 0.0))
    return counts.numpy(), np.linspace(0.0, top, bins + 1), mean, std, flat.numel()


def unused_fraction_chart(names: list[str], channel_fraction: list[float], filter_fraction: list[float]) -> Figure:
    """Overview: share of unused channels and filters per layer, in network order."""
    fig = _figure(figsize=(10, 3.2), layout="constrained")
    ax = fig.subplots()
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


def pruning_curve(points: list[CurvePoint], threshold: float) -> Figure:
    """Parameters and MACs left, and the output change, against the threshold; the current one marked."""
    fig = _figure(figsize=(7, 3.2), layout="constrained")
    ax = fig.subplots()
    x = [p.threshold for p in points]
    ax.plot(x, [p.params_left for p in points], color=USED, label="parameters left")
    ax.plot(x, [p.macs_left for p in points], color=UNUSED, label="MACs left")
    ax.set_xlabel("threshold")
    ax.set_ylabel("share of the original")
    ax.set_ylim(0, 1.02)
    ax.axvline(threshold, color="black", linewidth=1, linestyle="--", label=f"threshold {threshold:.3g}")
    change = ax.twinx()
    change.plot(x, [max(p.output_change, 1e-9) for p in points], color="grey", linestyle=":", label="output change")
    change.set_yscale("log")
    change.set_ylabel("output change (max rel.)")
    lines = ax.get_lines() + change.get_lines()
    ax.legend(lines, [line.get_label() for line in lines], fontsize=8, loc="lower left")
    return fig


def width_profile(groups: list[dict]) -> Figure:
    """Per channel group in network order: width before (outline) and after (filled); kept groups hatched."""
    fig = _figure(figsize=(10, 3.2), layout="constrained")
    ax = fig.subplots()
    x = np.arange(len(groups))
    ax.bar(x, [g["before"] for g in groups], 0.8, facecolor="none", edgecolor="grey", label="before")
    kept = [bool(g["kept because"]) for g in groups]
    ax.bar(x, [g["after"] for g in groups], 0.8, color=[UNUSED if k else USED for k in kept],
           hatch=None, label="after")
    ax.bar([i for i, k in zip(x, kept) if k], [g["after"] for g, k in zip(groups, kept) if k], 0.8,
           facecolor="none", edgecolor="black", hatch="//", label="kept (see the table)")
    ax.set_xlabel("channel group (network order)")
    ax.set_ylabel("width")
    ax.legend(fontsize=8)
    if len(groups) <= 40:
        ax.set_xticks(x, [g["members"].split(",")[0] for g in groups], rotation=90, fontsize=6)
    return fig


def to_png(fig: Figure, dpi: int = 100) -> bytes:
    buffer = io.BytesIO()
    with _DRAWING:
        fig.savefig(buffer, format="png", dpi=dpi, pil_kwargs={"compress_level": 1})  # a third faster than 6
    return buffer.getvalue()


def cost_bars(names: list[str], macs_share: list[float], time_share: list[float] | None = None) -> Figure:
    """Where the MACs (and, when measured, ONNX Runtime's time) go: one bar per layer, in network order."""
    fig = _figure(figsize=(10, 3.2), layout="constrained")
    ax = fig.subplots()
    x = np.arange(len(names))
    width = 0.4 if time_share is not None else 0.8
    ax.bar(x - (0.2 if time_share is not None else 0.0), macs_share, width, label="MACs", color=USED)
    if time_share is not None:
        ax.bar(x + 0.2, [t or 0.0 for t in time_share], width, label="ONNX Runtime time", color=UNUSED)
    ax.set_ylabel("share of the model (%)")
    ax.set_xlabel("layer (network order)")
    ax.legend(fontsize=8)
    if len(names) <= 40:
        ax.set_xticks(x, names, rotation=90, fontsize=6)
    return fig


def unused_chart(rows: list[dict]) -> bytes:
    """The overview's unused fraction per layer, as PNG bytes (rows: ``lit_app.data.overview_rows``)."""
    return to_png(unused_fraction_chart([r["layer"] for r in rows], [r["unused channels %"] / 100 for r in rows],
                                        [r["unused filters %"] / 100 for r in rows]))

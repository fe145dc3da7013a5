"""Whole-model report: one record per weighted layer, as JSON or as a terminal table."""
from __future__ import annotations

from dataclasses import dataclass

from lit.errors import LitError
from lit.layers import Layer
from lit.significance import DEFAULT_THRESHOLD, Significance, significance


@dataclass
class LayerReport:
    layer: Layer
    significance: Significance
    threshold: float

    @property
    def unused_channels(self) -> list[int]:
        return self.significance.unused_channels(self.threshold).tolist()

    @property
    def unused_filters(self) -> list[int]:
        return self.significance.unused_filters(self.threshold).tolist()

    def to_json(self) -> dict:
        layer, sig = self.layer, self.significance
        return {
            "name": layer.name,
            "type": layer.type,
            "channels": layer.channels,
            "filters": layer.filters,
            "kernel": layer.kernel,
            "groups": layer.groups,
            "params": layer.params,
            "channel_significance": [round(float(v), 6) for v in sig.channel_significance],
            "filter_significance": [round(float(v), 6) for v in sig.filter_significance],
            "unused_channels": self.unused_channels,
            "unused_filters": self.unused_filters,
        }  # exactly the schema of issue 2; NaN/Inf counts are in the table and the viewer


def check_threshold(threshold: float) -> float:
    if not 0.0 <= threshold <= 1.0:
        raise LitError(f"--thresh must lie in [0, 1], got {threshold}")
    return threshold


def analyze(layers: list[Layer], threshold: float = DEFAULT_THRESHOLD) -> list[LayerReport]:
    check_threshold(threshold)
    return [LayerReport(layer, significance(layer.weight, layer.layout, layer.groups), threshold) for layer in layers]


def to_json(model_name: str, reports: list[LayerReport], threshold: float) -> dict:
    return {"model": model_name, "threshold": threshold, "layers": [r.to_json() for r in reports]}


def format_table(reports: list[LayerReport]) -> str:
    header = ("layer", "type", "channels", "filters", "kernel", "groups", "used ch", "used flt", "params")
    rows = []
    for r in reports:
        layer = r.layer
        used_c = layer.channels - len(r.unused_channels)
        used_f = layer.filters - len(r.unused_filters)
        note = f"  ({r.significance.nonfinite_weights} non-finite)" if r.significance.nonfinite_weights else ""
        rows.append((layer.name + note, layer.type, str(layer.channels), str(layer.filters),
                     "x".join(map(str, layer.kernel)), str(layer.groups),
                     f"{used_c}/{layer.channels}", f"{used_f}/{layer.filters}", f"{layer.params:,}"))
    total_c = sum(r.layer.channels for r in reports)
    total_f = sum(r.layer.filters for r in reports)
    used_c = total_c - sum(len(r.unused_channels) for r in reports)
    used_f = total_f - sum(len(r.unused_filters) for r in reports)
    rows.append((f"total ({len(reports)} layers)", "", str(total_c), str(total_f), "", "",
                 f"{used_c}/{total_c}", f"{used_f}/{total_f}", f"{sum(r.layer.params for r in reports):,}"))
    widths = [max(len(row[i]) for row in [header, *rows]) for i in range(len(header))]
    align = lambda row: "  ".join(c.ljust(w) if i < 2 else c.rjust(w) for i, (c, w) in enumerate(zip(row, widths)))
    lines = [align(header), "  ".join("-" * w for w in widths)]
    lines += [align(row) for row in rows[:-1]] + ["  ".join("-" * w for w in widths), align(rows[-1])]
    return "\n".join(lines)


def require_layers(layers: list[Layer], source: str) -> list[Layer]:
    if not layers:
        raise LitError(f"{source}: no convolution or linear layers to inspect")
    return layers

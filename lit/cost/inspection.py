"""Whole-model report: one record per weighted layer, as JSON or as a terminal table."""
from __future__ import annotations

from dataclasses import dataclass, field

from lit import units
from lit.cost.ceiling import NarrowingCeiling
from lit.cost.counting import LayerCost
from lit.cost.ort_profile import TimeProfile, with_times
from lit.errors import LitError
from lit.formats.provenance import produced_by
from lit.formats.weighted_layers import Layer
from lit.significance import DEFAULT_THRESHOLD, Significance, check_threshold, significance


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


def analyze(layers: list[Layer], threshold: float = DEFAULT_THRESHOLD) -> list[LayerReport]:
    check_threshold(threshold)
    return [LayerReport(layer, significance(layer.weight, layer.layout, layer.groups), threshold) for layer in layers]


@dataclass
class Inspection:
    """``lit inspect`` as data (``lit.inspect``): A.4 significance per layer beside what ``lit prune`` at the same
    threshold and round-to keeps, from the prune's own plan (``removable``, by layer name; empty with
    ``not_planned`` saying why where there is no plan)."""

    reports: list[LayerReport]
    threshold: float
    round_to: int
    removable: dict = field(default_factory=dict)  # layer name -> lit.cost.removable.Removable
    plan: object = None  # the PrunePlan
    not_planned: str | None = None

    def table(self, width: int | None = None) -> str:
        return format_table(self.reports, width=width, removable=self.removable)

    def to_json(self, model_name: str = "model") -> dict:
        return to_json(model_name, self.reports, self.threshold, removable=self.removable)

    def kept_outputs(self) -> int:
        """Filters (output channels) the prune keeps, over the conv/linear layers reported."""
        return sum(self.removable[r.layer.name].kept_outputs for r in self.reports if r.layer.name in self.removable)


COST_KEYS = {"macs": "MACs", "macs_share": "MACs %", "params_share": "params %",
             "activation_kb": "activation KB", "activation_share": "activation %", "ort_ms": "ORT ms",
             "ort_share": "ORT %"}  # JSON key -> cost_rows column; shares in percent


@dataclass
class ModelCost:
    """The per-layer cost of a model (lit.cost.counting, lit.cost.ort_profile), for the report: None entries where a figure is unknown."""

    layers: list[LayerCost]
    params: int  # the whole model's
    input_shape: tuple  # the input's shape; for an ONNX file of several inputs, one shape per input
    time: TimeProfile | None = None
    ceiling: NarrowingCeiling | None = None  # with the time: how fast the narrowest prune of it runs

    def time_lines(self, onnx_file: bool) -> list[str]:
        """What was timed, in words (an ONNX file as given; a torch model as `lit export` deploys it), and the
        narrowing ceiling where it was measured."""
        lines = []
        if self.time is not None:
            what = "the file as given" if onnx_file else "the model as `lit export` deploys it (BatchNorm merged)"
            lines.append(f"ONNX Runtime, {what}, input {list(self.input_shape)}: {self.time.total_ms:.2f} ms per run "
                         "profiled with graph optimizations up to 'extended' (the per-layer times); with all of them "
                         f"{self.time.deployed_line()}")
        if self.ceiling is not None:
            lines.append(self.ceiling.sentence())
        return lines

    def rows(self) -> dict[str, dict]:
        layers = with_times(self.layers, self.time) if self.time else self.layers
        return {row["layer"]: row for row in cost_rows(layers, self.params, self.time.total_ms if self.time else None)}

    def summary(self) -> dict:
        time = None if self.time is None else {
            "run_ms": round(self.time.total_ms, 4), "deployed_run_ms": round(self.time.deployed_ms, 4),
            "deployed_run_ms_nospin": None if self.time.deployed_nospin_ms is None else round(self.time.deployed_nospin_ms, 4),
            "timing": self.time.timing,
            "level": "extended", "threads": self.time.threads, "runs": self.time.runs, "machine": self.time.machine}
        ceiling = None if self.ceiling is None else {
            "model_ms": round(self.ceiling.model_ms, 4), "narrowest_ms": round(self.ceiling.narrowest_ms, 4),
            "round_to": self.ceiling.round_to, "macs_share": round(self.ceiling.macs_share, 4)}
        return {"input_shape": list(self.input_shape), "macs": sum(c.macs for c in self.layers),
                "params": self.params, "ort": time, "narrowing_ceiling": ceiling}


def file_cost(proto, input_shape: tuple[int, ...] | None, timed: bool) -> ModelCost:
    """An ONNX model's per-layer cost (``lit.cost.counting.onnx_costs``: the graph the ONNX prune plans on, the
    file's layer names), and with ``timed`` ONNX Runtime's time of the file as given."""
    from lit.cost.counting import onnx_costs
    from lit.cost.ort_profile import measure_file_time
    from lit.onnx.prune_file import onnx_input_shapes

    costs, weights = onnx_costs(proto, input_shape)
    shapes = onnx_input_shapes(proto, input_shape)
    return ModelCost(costs, weights, shapes[0] if len(shapes) == 1 else tuple(shapes),
                     measure_file_time(proto, input_shape) if timed else None)


def to_json(model_name: str, reports: list[LayerReport], threshold: float, cost: ModelCost | None = None,
            removable: dict | None = None) -> dict:
    """The report document; every layer carries the cost fields, null where the model has no architecture
    and input shape to count them from (and ``ort_*`` null unless time was measured)."""
    rows = cost.rows() if cost else {}
    layers = []
    for r in reports:
        row = rows.get(r.layer.name, {})
        kept = (removable or {}).get(r.layer.name)
        layers.append({**r.to_json(), **{key: row.get(column) for key, column in COST_KEYS.items()},
                       "prune_kept_inputs": kept.kept_inputs if kept else None,
                       "prune_kept_outputs": kept.kept_outputs if kept else None,
                       "prune_kept_why": kept.why_kept if kept else None})
    return {"model": model_name, "threshold": threshold, "cost": cost.summary() if cost else None, "layers": layers,
            "produced_by": produced_by({"threshold": threshold})}


def format_table(reports: list[LayerReport], cost: ModelCost | None = None, width: int | None = None,
                 removable: dict | None = None) -> str:
    """The terminal table: one row per layer (its name shortened in the middle to fit ``width``, the terminal's
    by default), counts in SI units; ``to_json`` keeps the raw numbers."""
    header = ("layer", "type", "used in", "used out") + (("prune keeps",) if removable else ()) + ("params",)
    costs = cost.rows() if cost else {}
    timed = cost is not None and cost.time is not None
    if cost:
        header += ("MACs", "MACs %", "act") + (("ORT ms", "ORT %") if timed else ())
    rows = []
    for r in reports:
        layer = r.layer
        used_c = layer.channels - len(r.unused_channels)
        used_f = layer.filters - len(r.unused_filters)
        note = f" ({r.significance.nonfinite_weights} non-finite)" if r.significance.nonfinite_weights else ""
        kind = f"{layer.type} {'x'.join(map(str, layer.kernel))}" + (f" g{layer.groups}" if layer.groups > 1 else "")
        row = (layer.name + note, kind, f"{used_c}/{layer.channels}", f"{used_f}/{layer.filters}")
        if removable:
            kept = removable.get(layer.name)
            row += (f"{kept.kept_outputs}/{kept.outputs}" + ("*" if kept.why_kept else "") if kept else "-",)
        row += (units.count(layer.params),)
        if cost:
            c = costs.get(layer.name, {})
            kb = c.get("activation KB")
            row += (units.count(c.get("MACs")), _cell(c.get("MACs %")), units.size(None if kb is None else int(kb * 1024)))
            row += (_cell(c.get("ORT ms")), _cell(c.get("ORT %"))) if timed else ()
        rows.append(row)
    total_c = sum(r.layer.channels for r in reports)
    total_f = sum(r.layer.filters for r in reports)
    used_c = total_c - sum(len(r.unused_channels) for r in reports)
    used_f = total_f - sum(len(r.unused_filters) for r in reports)
    total = (f"total ({len(reports)} layers)", "", f"{used_c}/{total_c}", f"{used_f}/{total_f}")
    if removable:
        kept = [removable[r.layer.name] for r in reports if r.layer.name in removable]
        total += (f"{sum(k.kept_outputs for k in kept)}/{sum(k.outputs for k in kept)}",)
    total += (units.count(sum(r.layer.params for r in reports)),)
    if cost:
        total += (units.count(sum(c.get("MACs") or 0 for c in costs.values())), "", "")
        total += (f"{cost.time.total_ms:.2f}/run", "") if timed else ()
    return units.table(header, rows, width, left=2, footer=total)


def prune_view_line(plan, threshold: float) -> str:
    """What the 'prune keeps' column is, and why prune keeps what it keeps (the most common frozen reasons)."""
    from collections import Counter

    reasons = Counter(g.frozen.split(": ", 1)[-1] for g in plan.groups if g.frozen)
    why = "; ".join(f"{reason} ({n})" for reason, n in reasons.most_common(3))
    import textwrap

    text = (f"prune keeps: the outputs `lit prune --thresh {threshold:g} --round-to {plan.round_to}` keeps (it removes "
            f"what nothing reads; A.4's used in/out score the layer's own weights). * kept whole"
            + (f": {units.shorten(why, 160)}" if why else ""))
    return textwrap.fill(text, min(units.terminal_width(), 100))


def _cell(value) -> str:
    return "-" if value is None else f"{value:g}"


def require_layers(layers: list[Layer], source: str) -> list[Layer]:
    if not layers:
        raise LitError(f"{source}: no convolution or linear layers to inspect")
    return layers


def cost_rows(costs: list[LayerCost], model_params: int, run_ms: float | None = None) -> list[dict]:
    """Table rows with each figure's share of the model (MACs and activations: of the layers listed, which
    hold every conv/linear MAC; parameters: of the whole model; time: of a whole run, ``run_ms``)."""
    macs = sum(c.macs for c in costs) or 1
    activations = sum(c.activation_bytes for c in costs) or 1
    timed = [c.time_ms for c in costs if c.time_ms is not None]
    total_time = run_ms or sum(timed) or 1.0
    rows = []
    for c in costs:
        row = {"layer": c.name, "MACs": c.macs, "MACs %": round(100 * c.macs / macs, 2),
               "params": c.params, "params %": round(100 * c.params / max(1, model_params), 2),
               "activation KB": round(c.activation_bytes / 1024, 1),
               "activation %": round(100 * c.activation_bytes / activations, 2)}
        if timed:
            row["ORT ms"] = None if c.time_ms is None else round(c.time_ms, 4)
            row["ORT %"] = None if c.time_ms is None else round(100 * c.time_ms / total_time, 2)
        rows.append(row)
    return rows

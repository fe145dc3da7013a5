"""What the viewer shows, computed without Streamlit: overview rows, comparisons, prune previews,
and opening models (uploads only in formats that never unpickle)."""
from __future__ import annotations

import hashlib
import io
import json
import tempfile
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import torch

from lit.apply.pruning import CurvePoint, prune_planned
from lit.cost.inspection import LayerReport, to_json
from lit.errors import LitError
from lit.formats.loaded import LoadedModel
from lit.formats.registry import load, upload_suffix
from lit.graph.channel_graph import trace_for_channels
from lit.graph.tracing import example_input
from lit.models.hourglass import DEFAULT_INPUT_SHAPE, StackedHourglass
from lit.modes import evaluating
from lit.plan.budget import Budget
from lit.plan.planner import Planner
from lit.presentation import members_text
from lit.presentation import to_json as plan_json

BUNDLED_EXAMPLE = Path(__file__).resolve().parent.parent / "lit" / "data" / "example_shg.pt"


@dataclass
class OpenedModel:
    loaded: LoadedModel
    label: str
    key: str  # identifies the content, for caches
    note: str | None = None  # shown prominently, e.g. "untrained"


def open_path(path: str | Path, trust_pickle: bool = False, arch: dict | None = None,
              input_shape: tuple[int, ...] | None = None) -> OpenedModel:
    """``arch``: {"spec": "pkg.mod:Net", "kwargs": {...}, "plan": path or None, "input_shape": [...]}, for
    state_dicts (lit view --arch): the user's code builds the model, the file fills it. ``input_shape``:
    the example input of a model that records none (lit view --input-shape)."""
    loaded = load(path, trust_pickle)
    if input_shape:
        loaded = replace(loaded, input_shape=tuple(input_shape))
    if arch:
        from lit.formats.user_code import attach_architecture

        loaded = attach_architecture(loaded, arch["spec"], arch.get("kwargs"), arch.get("plan"))
        if arch.get("input_shape"):
            loaded = replace(loaded, input_shape=tuple(arch["input_shape"]))
    key = open_path_key(path, trust_pickle) + (json.dumps(arch) if arch else "") + str(input_shape or "")
    return OpenedModel(loaded, str(path), key)


def open_default() -> OpenedModel:
    """The bundled trained example, or, where it is missing, a freshly built default SHG."""
    if BUNDLED_EXAMPLE.exists():
        opened = open_path(BUNDLED_EXAMPLE)
        opened.label = f"bundled example: {BUNDLED_EXAMPLE.name}"
        return opened
    torch.manual_seed(0)
    model = StackedHourglass().eval()
    loaded = LoadedModel(Path("untrained-shg.pt"), "checkpoint", module=model, architecture="StackedHourglass",
                         config=model.current_config(), input_shape=DEFAULT_INPUT_SHAPE)
    return OpenedModel(loaded, "default Stacked Hourglass", "default-untrained",
                       note="UNTRAINED: freshly initialized default SHG (no example checkpoint found)")


def open_upload(name: str, data: bytes) -> OpenedModel:
    """Open uploaded bytes without ever unpickling: `trust_pickle` is always False here."""
    suffix = upload_suffix(name)
    digest = hashlib.sha256(data).hexdigest()[:16]
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / f"upload{suffix}"
        path.write_bytes(data)
        loaded = load(path, trust_pickle=False, upload=True)  # everything is read into memory here
    return OpenedModel(replace(loaded, path=Path(name)), f"upload: {name}", f"upload:{digest}")


def overview_rows(reports: list[LayerReport]) -> list[dict]:
    rows = []
    for r in reports:
        layer = r.layer
        used_c, used_f = layer.channels - len(r.unused_channels), layer.filters - len(r.unused_filters)
        rows.append({
            "layer": layer.name, "type": layer.type, "channels": layer.channels, "filters": layer.filters,
            "kernel": "x".join(map(str, layer.kernel)), "groups": layer.groups,
            "used channels": used_c, "used filters": used_f,
            "unused channels %": round(100.0 * (1 - used_c / layer.channels), 1) if layer.channels else 0.0,
            "unused filters %": round(100.0 * (1 - used_f / layer.filters), 1) if layer.filters else 0.0,
            "params": layer.params,
        })
    return rows


def compare_rows(a: list[LayerReport], b: list[LayerReport]) -> list[dict]:
    """Layer by layer, matched by name (the pruner and the merger keep names)."""
    by_name = {r.layer.name: r for r in b}
    rows = []
    for r in a:
        other = by_name.get(r.layer.name)
        row = {"layer": r.layer.name, "A channels": r.layer.channels, "A filters": r.layer.filters,
               "A used filters": r.layer.filters - len(r.unused_filters), "A params": r.layer.params}
        if other is None:
            row.update({"B channels": None, "B filters": None, "B used filters": None, "B params": None})
        else:
            row.update({"B channels": other.layer.channels, "B filters": other.layer.filters,
                        "B used filters": other.layer.filters - len(other.unused_filters),
                        "B params": other.layer.params})
        rows.append(row)
    names_a = {r.layer.name for r in a}
    for r in b:
        if r.layer.name not in names_a:
            rows.append({"layer": r.layer.name, "A channels": None, "A filters": None, "A used filters": None,
                         "A params": None, "B channels": r.layer.channels, "B filters": r.layer.filters,
                         "B used filters": r.layer.filters - len(r.unused_filters), "B params": r.layer.params})
    return rows


def report_json(label: str, reports: list[LayerReport], threshold: float) -> str:
    return json.dumps(to_json(label, reports, threshold), indent=1)


@dataclass
class PrunePreview:
    groups: list[dict]
    params: tuple[int, int]
    macs: tuple[int, int]
    output_change: float
    model_bytes: bytes | None
    plan_json: str
    removes_anything: bool
    threshold: float = 0.0  # the threshold used (found by the budget search when a budget was given)
    round_to: int = 1
    self_check_error: float = 0.0
    pruned: object = None  # the pruned nn.Module (an ONNX file's: its ModelProto), for the compare view
    plan: object = None  # the PrunePlan, for the per-layer cost before and after
    layer_names: dict = field(default_factory=dict)  # an ONNX file's: plan layer -> the file's layer name


@dataclass
class ModelGraph:
    """One model's trace, channel graph and planner, made once and shared by the prune preview, the
    pruning curve and the channel-group panel."""

    example: torch.Tensor
    planner: Planner


def model_graph(loaded: LoadedModel) -> ModelGraph:
    if not loaded.prunable:
        raise LitError(f"a {loaded.kind} file has no architecture to prune")
    example = example_input(loaded.input_shape, loaded.path.name)
    with evaluating(loaded.module):
        return ModelGraph(example, Planner(trace_for_channels(loaded.module, example)))


def prune_preview(loaded: LoadedModel, graph: ModelGraph, threshold: float, round_to: int,
                  target_macs: float | None = None) -> PrunePreview:
    budget = Budget.macs(target_macs) if target_macs is not None else None
    result = prune_planned(graph.planner, loaded.module, graph.example, threshold, round_to, budget)
    buffer = io.BytesIO()
    # the file's own layout and dtype (a training checkpoint's other copies of the model are left out: the
    # preview prunes one model; `lit prune` prunes them alike)
    torch.save(loaded.saved_like(result.model, loaded.input_shape, {"pruned_from": loaded.path.name}), buffer)
    groups = [{"members": members_text(g.members), "before": g.width_before, "after": g.width_after,
               "kept because": g.frozen or ""} for g in result.plan.groups]
    return PrunePreview(groups, (result.params_before, result.params_after), (result.macs_before, result.macs_after),
                        result.max_output_change, buffer.getvalue() if result.plan.removes_anything else None,
                        json.dumps(plan_json(result, loaded.path.name), indent=1), result.plan.removes_anything,
                        result.plan.threshold, round_to, result.self_check_error, result.model, result.plan)


def onnx_prune_preview(loaded: LoadedModel, threshold: float, round_to: int,
                       target_macs: float | None = None) -> PrunePreview:
    """What `lit prune FILE.onnx` at these settings writes: the ONNX prune itself (normal form, import, plan,
    proof in ONNX Runtime), the pruned file's bytes to download; group names are the file's layer names."""
    from lit.onnx.prune_file import prune_onnx

    budget = Budget.macs(target_macs) if target_macs is not None else None
    done = prune_onnx(loaded.onnx_model, None, threshold, round_to, budget=budget)
    result, names = done.result, done.layer_names
    groups = [{"members": members_text([names.get(m, m) for m in g.members]), "before": g.width_before,
               "after": g.width_after, "kept because": g.frozen or ""} for g in result.plan.groups]
    return PrunePreview(groups, (done.weights_before, done.weights_after), (result.macs_before, result.macs_after),
                        result.max_output_change,
                        done.proto.SerializeToString() if result.plan.removes_anything else None,
                        json.dumps(plan_json(result, loaded.path.name), indent=1), result.plan.removes_anything,
                        result.plan.threshold, round_to, result.self_check_error, done.proto, result.plan, names)


def curve_csv(points: list[CurvePoint]) -> str:
    keys = [f.name for f in fields(CurvePoint)]
    return "\n".join([",".join(keys)] + [",".join(f"{getattr(p, k):.6g}" for k in keys) for p in points]) + "\n"


def preview_as_model(opened: OpenedModel, preview: PrunePreview) -> OpenedModel:
    """The pruned preview as model B of the compare view (in memory: nothing is unpickled)."""
    onnx_file = opened.loaded.onnx_model is not None
    loaded = LoadedModel(Path(f"{opened.loaded.path.stem}.pruned"), opened.loaded.kind,
                         module=None if onnx_file else preview.pruned, onnx_model=preview.pruned if onnx_file else None,
                         input_shape=opened.loaded.input_shape)
    return OpenedModel(loaded, f"pruned preview of {opened.label} (threshold {preview.threshold:.3g})",
                       preview_key(opened, preview))


def preview_key(opened: OpenedModel, preview: PrunePreview) -> str:
    """Cache key of a pruned preview: the model's, and the threshold and round-to that made the plan."""
    return f"{opened.key}:preview:{preview.threshold}:{preview.round_to}"


def open_path_key(path: str | Path, trust_pickle: bool) -> str:
    """Cache key of a file: changes when the file does."""
    path = Path(path)
    try:
        stat = path.stat()
    except OSError:
        return f"{path}:missing"
    return f"{path.resolve()}:{stat.st_mtime_ns}:{stat.st_size}:{trust_pickle}"

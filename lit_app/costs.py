"""The viewer's cost view: where the MACs, parameters, activation memory and time go, layer by layer,
in the Overview, the layer header and, before and after, the prune preview."""
from __future__ import annotations

import streamlit as st

from lit.cost.counting import planned_costs
from lit.cost.inspection import cost_rows
from lit.cost.ort_profile import TimeProfile, with_times
from lit.errors import LitError
from lit_app import cache, data, figures
from lit_app.views import table

TIME_KEY = "measure_time"  # session: the models (and previews) whose ONNX Runtime time the user asked for


def _timed(key: str) -> bool:
    """Whether the user asked for the time of ``key`` (a model's, or a prune preview's): timing takes seconds,
    so it is measured only where asked (once, cached), never because another page was timed (issue 38)."""
    return key in st.session_state.get(TIME_KEY, set())


def _ask_for_time(label: str, key: str) -> None:
    """The button: its callback runs before the page's next run, so that one run measures (no second rerun)."""
    st.button(label, key=f"{TIME_KEY}_button_{label}", on_click=_ask, args=(key,))


def _ask(key: str) -> None:
    st.session_state[TIME_KEY] = {*st.session_state.get(TIME_KEY, set()), key}


def _time_caption(profile: TimeProfile, what: str, as_given: bool = False) -> None:
    how = "the file as given" if as_given else "exported as it is deployed (`lit export`: BatchNorm merged)"
    st.caption(f"ONNX Runtime time of {what}, {how}: "
               f"{profile.total_ms:.2f} ms per run at the example input, mean of "
               f"{profile.runs} profiled runs on {profile.machine}, {profile.threads} thread(s), spinning on, graph optimizations "
               "up to 'extended' (BatchNorm and activations fused into the convolutions, each layer's node keeps "
               "its name). ORT % is of that run; the rest is pooling, adds, resizes and time outside kernels. "
               f"With every optimization (the NCHWc layout pass, which renames the nodes it rewrites, so its time "
               f"cannot be attributed per layer) the whole run takes {profile.deployed_line()}."
               + (f" {len(profile.unmapped)} layer nodes could not be named." if profile.unmapped else ""))


def overview_rows(opened: data.OpenedModel, rows: list[dict]) -> tuple[list[dict], TimeProfile | None]:
    """The Overview's rows with each layer's cost columns added (a torch model with its architecture, or an ONNX
    file: the cost needs a graph)."""
    if not _has_graph(opened):
        return rows, None
    try:
        costs, params = cache.cached_costs(opened.key, opened)
    except LitError as exc:
        st.caption(f"per-layer cost: {exc}")
        return rows, None
    profile = _time_of(opened) if _timed(opened.key) else None
    if profile:
        costs = with_times(costs, profile)
    by_name = {row["layer"]: row for row in cost_rows(costs, params, profile.total_ms if profile else None)}
    merged = []
    for row in rows:  # what and how much is unused, then what it costs, then the details
        cost = {k: v for k, v in by_name.get(row["layer"], {}).items() if k not in row}
        merged.append({**{k: row[k] for k in FIRST if k in row}, **cost, **row})
    return merged, profile


FIRST = ("layer", "type", "unused channels %", "unused filters %")


def _has_graph(opened: data.OpenedModel) -> bool:
    return opened.loaded.prunable or opened.loaded.onnx_model is not None


def overview_section(opened: data.OpenedModel, rows: list[dict], profile: TimeProfile | None) -> None:
    """Below the Overview table: the picture of where the cost goes, and the time button or its caption."""
    if "MACs" not in (rows[0] if rows else {}):
        if _has_graph(opened):
            return  # the trace failed: overview_rows said why
        st.info(f"Per-layer MACs, activations and time need the architecture: a {opened.loaded.kind} file has "
                "none (open a LIT checkpoint, a full pickle with --trust-pickle, or pass --arch).")
        return
    chart = cache.chart(opened.key, "cost", (profile is not None,), lambda: figures.to_png(figures.cost_bars(
        [r["layer"] for r in rows], [r.get("MACs %", 0.0) for r in rows], [r.get("ORT %") for r in rows] if profile
        else None)))
    st.image(chart, caption="where the MACs" + (" and the time" if profile else "") + " go, per layer")
    st.download_button("cost chart PNG", chart, "cost_per_layer.png", "image/png", on_click="ignore")
    if profile:
        _time_caption(profile, "this model", as_given=opened.loaded.onnx_model is not None)
    else:
        _ask_for_time("Measure ONNX Runtime time per layer", opened.key)


def layer_line(opened: data.OpenedModel, name: str) -> None:
    """The layer header's cost: MACs and activation memory per sample, each as a share of the model."""
    if not _has_graph(opened):
        return
    try:
        costs, _ = cache.cached_costs(opened.key, opened)
    except LitError:
        return  # the channel-group panel below says why the model cannot be traced
    row = next((r for r in cost_rows(costs, 1) if r["layer"] == name), None)
    if row is not None:
        st.markdown(f"cost: **{row['MACs']:,} MACs** per sample ({row['MACs %']}% of the model) · "
                    f"output {row['activation KB']:,} KB ({row['activation %']}% of the layers' activations)")


def _time_of(opened: data.OpenedModel, preview: data.PrunePreview | None = None) -> TimeProfile:
    """ONNX Runtime's profile of the model, or of its pruned preview, at the model's example input (cached); an
    ONNX file's, of the file as given."""
    if opened.loaded.onnx_model is not None and preview is None:
        return cache.cached_file_time(opened.key, opened)
    example = cache.cached_model_graph(opened.key, opened).example
    if preview is None:
        return cache.cached_time(opened.key, opened.loaded.module, example)
    return cache.cached_time(data.preview_key(opened, preview), preview.pruned, example)


def prune_section(opened: data.OpenedModel, preview: data.PrunePreview) -> None:
    """Per layer before and after the prune preview, so the user sees which layers got cheaper."""
    costs, _ = cache.cached_costs(opened.key, opened)
    after = planned_costs(costs, preview.plan)
    before_time = after_time = None
    if _timed(data.preview_key(opened, preview)):
        before_time, after_time = _time_of(opened), _time_of(opened, preview)
    rows = []
    for b, a in zip(costs, after):
        row = {"layer": b.name, "MACs before": b.macs, "MACs after": a.macs,
               "MACs saved %": round(100 * (1 - a.macs / b.macs), 1) if b.macs else 0.0,
               "params before": b.params, "params after": a.params,
               "activation KB before": round(b.activation_bytes / 1024, 1),
               "activation KB after": round(a.activation_bytes / 1024, 1)}
        if before_time and after_time:
            row["ORT ms before"] = _rounded(before_time.per_layer.get(b.name))
            row["ORT ms after"] = _rounded(after_time.per_layer.get(b.name))
        rows.append(row)
    st.markdown("**Cost per layer, before and after** (sort by *MACs saved %*)")
    table(rows, key="prune_costs")
    if before_time and after_time:
        st.caption(f"whole run, every ORT optimization on, hot: {before_time.deployed_ms:.2f} ms before, "
                   f"{after_time.deployed_ms:.2f} ms after ({before_time.deployed_ms / after_time.deployed_ms:.2f}x)"
                   + (f"; nospin {before_time.deployed_nospin_ms:.2f} -> {after_time.deployed_nospin_ms:.2f} ms "
                      f"({before_time.deployed_nospin_ms / after_time.deployed_nospin_ms:.2f}x)"
                      if before_time.deployed_nospin_ms and after_time.deployed_nospin_ms else "")
                   + f"; at the profiled level {before_time.total_ms:.2f} -> {after_time.total_ms:.2f} ms; "
                   f"{after_time.timing}")
        _time_caption(after_time, "the pruned preview")
    else:
        _ask_for_time("Measure ONNX Runtime time, before and after", data.preview_key(opened, preview))


def _rounded(value: float | None) -> float | None:
    return None if value is None else round(value, 4)

"""The viewer's computations behind Streamlit's caches, in one module: the page script (app.py) and
its prefetch thread call the same functions, so they fill the same caches."""
from __future__ import annotations

import json
import threading

import streamlit as st
import torch
from torch import nn

from lit.apply.pruning import CurvePoint, pruning_curve
from lit.cost.counting import LayerCost, layer_costs, onnx_costs
from lit.cost.inspection import LayerReport
from lit.cost.ort_profile import TimeProfile, measure_file_time, measure_time
from lit.plan.explain import ChannelGroup, channel_groups
from lit.plan.macs import count_params
from lit.significance import Significance, check_threshold, significance
from lit_app import data, figures


@st.cache_resource(max_entries=6, show_spinner="Loading model…")
def cached_path_model(path: str, key: str, trust_pickle: bool, arch: str | None = None,
                      input_shape: str | None = None) -> data.OpenedModel:
    shape = tuple(int(d) for d in input_shape.split(",")) if input_shape else None
    return data.open_path(path, trust_pickle, json.loads(arch) if arch else None, shape)


@st.cache_resource(max_entries=1)
def cached_default_model() -> data.OpenedModel:
    return data.open_default()


@st.cache_resource(max_entries=6, show_spinner="Reading upload…")
def cached_upload(name: str, digest: str, _payload: bytes) -> data.OpenedModel:
    return data.open_upload(name, _payload)


def layer_named(opened: data.OpenedModel, name: str):
    return next(layer for layer in opened.loaded.layers() if layer.name == name)


@st.cache_resource(max_entries=4096, show_spinner=False)
def cached_significance(model_key: str, name: str, _opened: data.OpenedModel) -> Significance:
    """A.4 does not depend on the threshold: computed once per layer, shared read-only (no copy per hit)."""
    layer = layer_named(_opened, name)
    return significance(layer.weight, layer.layout, layer.groups)


@st.cache_data(max_entries=256, show_spinner=False)
def layer_pngs(model_key: str, name: str, threshold: float, _opened: data.OpenedModel) -> dict:
    layer = layer_named(_opened, name)
    sig = cached_significance(model_key, name, _opened)
    image = cached_image(model_key, name, _opened)
    return {
        "matrix": figures.to_png(figures.layer_figure(layer, sig, threshold, image)),
        "channels": figures.to_png(figures.usage_histogram(sig.channel_significance, threshold, "channels", "F")),
        "filters": figures.to_png(figures.usage_histogram(sig.filter_significance, threshold, "filters", "H")),
        "weights": cached_distribution(model_key, name, _opened),
        "unused_channels": len(sig.unused_channels(threshold)),
        "unused_filters": len(sig.unused_filters(threshold)),
        "nonfinite": sig.nonfinite_weights,
        "block": image.block,
        "pixels": image.pixels.shape,
    }


@st.cache_data(max_entries=32, show_spinner=False)
def cached_image(model_key: str, name: str, _opened: data.OpenedModel) -> figures.MatrixImage:
    layer = layer_named(_opened, name)
    return figures.weight_image(layer)


@st.cache_data(max_entries=64, show_spinner=False)
def cached_distribution(model_key: str, name: str, _opened: data.OpenedModel) -> bytes:
    layer = layer_named(_opened, name)
    return figures.to_png(figures.weight_distribution(layer.weight))


def layer_reports(model_key: str, threshold: float, _opened: data.OpenedModel) -> list[LayerReport]:
    check_threshold(threshold)
    return [LayerReport(layer, cached_significance(model_key, layer.name, _opened), threshold)
            for layer in _opened.loaded.layers()]


@st.cache_resource(max_entries=6, show_spinner="Tracing the channel graph…")
def cached_model_graph(model_key: str, _opened: data.OpenedModel) -> data.ModelGraph:
    """One trace and channel graph per model, for the three computations below."""
    return data.model_graph(_opened.loaded)


@st.cache_data(max_entries=16, show_spinner="Planning the pruned model…")
def cached_prune(model_key: str, threshold: float, round_to: int, _opened: data.OpenedModel,
                 target_macs: float | None = None) -> data.PrunePreview:
    return data.prune_preview(_opened.loaded, cached_model_graph(model_key, _opened), threshold, round_to, target_macs)


@st.cache_data(max_entries=16, show_spinner="Pruning the ONNX file: normal form, import, plan, proof in ONNX Runtime…")
def cached_onnx_prune(model_key: str, threshold: float, round_to: int, _opened: data.OpenedModel,
                      target_macs: float | None = None) -> data.PrunePreview:
    return data.onnx_prune_preview(_opened.loaded, threshold, round_to, target_macs)


@st.cache_resource(max_entries=16, show_spinner="Planning what lit prune keeps…")
def cached_kept(model_key: str, threshold: float, round_to: int, _opened: data.OpenedModel) -> dict:
    """Per layer, what `lit prune` at these settings keeps, for the Overview: a torch model's plan only (no
    slicing, no proof); an ONNX file's from its prune preview (the ONNX prune is one step), by the file's names."""
    from lit.cost.removable import removable_in_plan

    if _opened.loaded.onnx_model is not None:
        preview = cached_onnx_prune(model_key, threshold, round_to, _opened)
        return removable_in_plan(preview.plan, preview.layer_names)
    return removable_in_plan(cached_model_graph(model_key, _opened).planner.plan(threshold, round_to))


def cached_preview(opened: data.OpenedModel, threshold: float, round_to: int,
                   target_macs: float | None = None) -> data.PrunePreview:
    """The prune preview whichever door: a torch model's, or an ONNX file's (the ONNX prune itself)."""
    prune = cached_onnx_prune if opened.loaded.onnx_model is not None else cached_prune
    return prune(opened.key, threshold, round_to, opened, target_macs)


@st.cache_resource(max_entries=6, show_spinner="Tracing the channel graph…")
def cached_channel_groups(model_key: str, _opened: data.OpenedModel) -> dict[str, ChannelGroup]:
    return channel_groups(cached_model_graph(model_key, _opened).planner.graph)


@st.cache_resource(max_entries=6, show_spinner=False)
def cached_costs(model_key: str, _opened: data.OpenedModel) -> tuple[list[LayerCost], int]:
    """Per-layer MACs, parameters and activation bytes from the model's one trace, and its parameter count (an
    ONNX file's: counted on the graph its prune plans on, under the file's layer names, and its weight count)."""
    if _opened.loaded.onnx_model is not None:
        return onnx_costs(_opened.loaded.onnx_model)
    graph = cached_model_graph(model_key, _opened)
    module = _opened.loaded.module
    return layer_costs(module, graph.example, graph.planner.gm), count_params(module)


@st.cache_resource(max_entries=12, show_spinner="Measuring in ONNX Runtime (export, then profiled runs)…")
def cached_time(model_key: str, _module, _example) -> TimeProfile:
    """ONNX Runtime's per-layer time of one model (the original or a pruned preview, by ``model_key``), measured
    alone: the prefetch waits meanwhile (a second busy thread on 2 cores distorts every figure)."""
    with ALONE:
        return measure_time(_module, _example)


@st.cache_resource(max_entries=6, show_spinner="Measuring the file in ONNX Runtime (profiled runs)…")
def cached_file_time(model_key: str, _opened: data.OpenedModel) -> TimeProfile:
    """ONNX Runtime's per-layer time of an ONNX file as given, measured alone (as ``cached_time``)."""
    with ALONE:
        return measure_file_time(_opened.loaded.onnx_model)


@st.cache_data(max_entries=64, show_spinner=False)
def chart(model_key: str, name: str, settings: tuple, _draw) -> bytes:
    """A page's chart as PNG bytes, drawn once per model, chart and the settings it depends on (the Overview,
    Prune preview and Report redrew theirs on every run of the page: 0.2-0.5 s each here)."""
    return _draw()


@st.cache_data(max_entries=8, show_spinner="Computing the pruning curve…")
def cached_curve(model_key: str, round_to: int, _opened: data.OpenedModel) -> list[CurvePoint]:
    graph = cached_model_graph(model_key, _opened)
    return pruning_curve(graph.planner, _opened.loaded.module, graph.example, round_to)



_in_flight: set[tuple] = set()
_in_flight_lock = threading.Lock()
ALONE = threading.Lock()  # held by a timing, and by each prefetch step: a timing never runs beside one
RUN_KEY = "lit_page_runs"  # the session's page runs: a prefetch for one run stops once the user has moved on


def count_page_run() -> None:
    """Called at the start of every run of the page script (app.main)."""
    st.session_state[RUN_KEY] = st.session_state.get(RUN_KEY, 0) + 1


PREFETCH_DELAY_S = 3.0  # let the page load its own pictures first: on 2 cores, drawing meanwhile slows it


def _quietly(key: tuple, work) -> None:
    """One prefetch step, unless it is under way already; never beside a timing; a failure is the page's to
    show when it computes the same (a prefetch never fails the page)."""
    with _in_flight_lock:
        if key in _in_flight:
            return
        _in_flight.add(key)
    try:
        with ALONE:
            work()
    except Exception:  # noqa: BLE001 - see the docstring
        pass
    finally:
        with _in_flight_lock:
            _in_flight.discard(key)


_ONNX_WARM = threading.Event()


def _warm_onnx() -> None:
    """The process's first ONNX export and ONNX Runtime sessions (onnx and onnxruntime imported, the exporter's
    first run) on a tiny model, once: the user's first 'Measure ONNX Runtime time' then pays for their model only
    (the bundled model: 3.4 s on a cold process, 1.65 s warm, here)."""
    if not _ONNX_WARM.is_set():
        measure_time(nn.Sequential(nn.Conv2d(1, 2, 1)).eval(), torch.zeros(1, 1, 4, 4))
        _ONNX_WARM.set()


def _draw_quietly(opened: data.OpenedModel, names: list[str], threshold: float, round_to: int | None,
                  delay: float = 0.0, run: int | None = None) -> None:
    threading.Event().wait(delay)
    for name in names:
        _quietly((opened.key, name, threshold), lambda name=name: layer_pngs(opened.key, name, threshold, opened))
    if round_to is None or not (opened.loaded.prunable or opened.loaded.onnx_model is not None):
        return
    pages = [((opened.key, "preview", threshold, round_to), lambda: cached_preview(opened, threshold, round_to))]
    if opened.loaded.prunable:
        pages.append(((opened.key, "curve", round_to), lambda: cached_curve(opened.key, round_to, opened)))
        pages.append((("warm onnx",), _warm_onnx))
    for key, work in pages:  # seconds each: only while the user is still on the page that asked (the same run)
        if st.session_state.get(RUN_KEY) != run:
            return
        _quietly(key, work)


def prefetch(opened: data.OpenedModel, names: list[str], threshold: float, round_to: int | None = None) -> None:
    """Draw these layers' pages in a background thread while the user looks at this one, then (with
    ``round_to``) the prune preview and its pruning curve at these settings, the slowest pages, while the user
    is still on this page: a click elsewhere stops the prefetch before its next step, so the user's own request
    never waits for work nobody asked for (the cache's per-key lock makes a page asked for meanwhile wait for
    this work instead of repeating it)."""
    from streamlit.runtime.scriptrunner import add_script_run_ctx, get_script_run_ctx

    thread = threading.Thread(target=_draw_quietly, daemon=True, name="lit-prefetch",
                              args=(opened, names, threshold, round_to, PREFETCH_DELAY_S, st.session_state.get(RUN_KEY)))
    add_script_run_ctx(thread, get_script_run_ctx(suppress_warning=True))
    thread.start()

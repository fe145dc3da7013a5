"""Widget logic of the viewer through Streamlit's AppTest (the real app script, in process)."""
import sys
from pathlib import Path

import pytest
import streamlit as st
import torch
from streamlit.testing.v1 import AppTest

import lit
from lit import units
from lit.errors import LitError
from lit.formats.registry import load
from lit.graph.tracing import example_input
from lit_app import data

from helpers import GRADED_LAYER, Marker

APP = str(Path(__file__).resolve().parent.parent / "lit_app" / "app.py")


def start(monkeypatch, *argv) -> AppTest:
    monkeypatch.setattr(sys, "argv", [APP, *map(str, argv)])
    app = AppTest.from_file(APP, default_timeout=120)
    app.run()
    assert not app.exception, app.exception
    return app


def header(app) -> str:
    return next(m.value for m in app.markdown if "used channels → used filters" in m.value)


@pytest.mark.slow
def test_threshold_slider_changes_unused_counts(monkeypatch, graded_ckpt):
    app = start(monkeypatch, graded_ckpt)
    app.selectbox(key="layer").set_value(GRADED_LAYER).run()
    assert app.subheader[0].value == f"(A) {GRADED_LAYER}"
    assert "16/16 →" in header(app)
    app.slider(key="threshold").set_value(0.3).run()
    assert "12/16 →" in header(app)  # channels 0-3 have significance 1/16 .. 4/16 < 0.3
    app.slider(key="threshold").set_value(0.0).run()
    assert "16/16 →" in header(app)


@pytest.mark.slow
def test_previous_next_navigation(monkeypatch, graded_ckpt):
    app = start(monkeypatch, graded_ckpt)
    names = app.selectbox(key="layer").options
    assert app.selectbox(key="layer").value == names[0]
    next_button = next(b for b in app.button if "next" in b.label)
    next_button.click().run()
    assert app.selectbox(key="layer").value == names[1]
    prev_button = next(b for b in app.button if "previous" in b.label)
    prev_button.click().run()
    prev_button = next(b for b in app.button if "previous" in b.label)
    prev_button.click().run()
    assert app.selectbox(key="layer").value == names[-1]  # wraps around


def test_the_layer_chosen_is_still_open_after_another_tab(monkeypatch, graded_ckpt):
    """issue 38: Streamlit drops a widget's key while its tab is not drawn; the chosen layer must survive that."""
    app = start(monkeypatch, graded_ckpt)
    names = app.selectbox(key="layer").options
    next(b for b in app.button if "next" in b.label).click().run()
    next(b for b in app.button if "next" in b.label).click().run()
    assert app.selectbox(key="layer").value == names[2]
    app.session_state["view"] = "Overview"
    app.run()
    app.session_state["view"] = "Layer"
    app.run()
    assert not app.exception and app.selectbox(key="layer").value == names[2]


@pytest.mark.slow
def test_overview_and_prune_preview(monkeypatch, graded_ckpt):
    app = start(monkeypatch, graded_ckpt)
    app.session_state["view"] = "Overview"
    app.run()
    assert any("layers" in m.value and "input channels unused" in m.value for m in app.markdown)
    app.slider(key="threshold").set_value(0.7).run()  # the random-init SHG is dense: little goes below 0.5
    app.number_input(key="round_to").set_value(1).run()
    overview = app.dataframe[0].value  # what lit prune keeps, beside A.4's used filters (issue 36)
    pruned_here = lit.prune(load(graded_ckpt).module, example_input(load(graded_ckpt).input_shape, "x"), 0.7, round_to=1)
    assert list(overview["prune keeps filters"]) == [len(pruned_here.plan.keep_out[name]) for name in overview["layer"]]
    app.session_state["view"] = "Prune preview"
    app.run()
    assert not app.exception
    labels = [m.label for m in app.metric]
    assert labels == ["parameters", "MACs / sample", "output change", "self-check"]
    loaded = load(graded_ckpt)
    expected = lit.prune(loaded.module, example_input(loaded.input_shape, "x"), 0.7, round_to=1)
    assert expected.params_after < expected.params_before
    assert app.metric[0].value == units.count(expected.params_after)  # readable, as the CLI prints it
    assert len(app.get("image")) == 2  # the pruning curve and the width profile
    assert [b.label for b in app.get("download_button")][:2] == ["curve PNG", "curve CSV"]


def test_pruning_curve_is_monotone_and_exact_where_nothing_goes(small_ckpt):
    from lit.apply.pruning import pruning_curve
    from lit.formats.registry import load
    from lit_app import data

    loaded = load(small_ckpt)
    graph = data.model_graph(loaded)
    before = {k: v.clone() for k, v in loaded.module.state_dict().items()}
    points = pruning_curve(graph.planner, loaded.module, graph.example, round_to=1)
    assert points[0].threshold == 0.0 and points[0].params_left == 1.0 and points[0].output_change == 0.0
    assert all(a.macs_left >= b.macs_left for a, b in zip(points, points[1:]))
    assert points[-1].macs_left < 1.0 and points[-1].output_change > 0
    assert all(torch.equal(v, loaded.module.state_dict()[k]) for k, v in before.items())
    assert data.curve_csv(points).splitlines()[0] == "threshold,params_left,macs_left,output_change"


@pytest.mark.slow
def test_compare_with_the_pruned_preview_in_one_click(monkeypatch, graded_ckpt):
    app = start(monkeypatch, graded_ckpt)
    app.slider(key="threshold").set_value(0.7).run()
    app.number_input(key="round_to").set_value(1).run()
    app.session_state["view"] = "Compare"
    app.run()
    app.button(key="compare_preview").click().run()
    assert not app.exception and not app.error
    assert any("pruned preview of" in m.value for m in app.markdown)
    table = app.dataframe[0].value
    loaded = load(graded_ckpt)
    assert list(table["layer"]) == [layer.name for layer in loaded.layers()]
    pruned = lit.prune(loaded.module, example_input(loaded.input_shape, "x"), 0.7, round_to=1).model
    expected = {layer.name for layer in lit.load(graded_ckpt).layers()
                if pruned.get_submodule(layer.name).weight.shape[1] < layer.weight.shape[1]}
    assert expected and set(table[table["B channels"] < table["A channels"]]["layer"]) == expected


@pytest.mark.slow
def test_prune_preview_to_a_macs_budget(monkeypatch, small_ckpt):
    app = start(monkeypatch, small_ckpt)
    app.session_state["view"] = "Prune preview"
    app.run()
    app.toggle(key="use_budget").set_value(True).run()
    app.slider(key="budget").set_value(0.5).run()
    assert not app.exception and not app.error
    macs = app.metric[1]
    assert float(macs.delta.split("%")[0]) <= -50.0  # at most half the MACs left
    assert any("lowest that leaves at most 50%" in c.value for c in app.caption)


def test_broken_model_shows_a_message_not_a_trace(monkeypatch, tmp_path):
    broken = tmp_path / "broken.pt"
    broken.write_bytes(b"PK\x03\x04 not really a zip")
    app = start(monkeypatch, broken)
    assert app.error and "not a readable PyTorch file" in app.error[0].value


def test_default_model_without_argument(monkeypatch):
    app = start(monkeypatch)
    assert app.subheader[0].value.startswith("(A) ")
    label = app.caption[0].value
    assert "bundled example" in label or any("UNTRAINED" in w.value for w in app.warning)


def test_upload_never_unpickles(tmp_path):
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.pt"
    torch.save({"weights": Marker(str(marker))}, evil)
    with pytest.raises(LitError, match="--trust-pickle"):
        data.open_upload("evil.pt", evil.read_bytes())
    assert not marker.exists()
    with pytest.raises(LitError, match="uploads must be"):
        data.open_upload("evil.pkl", evil.read_bytes())


def test_upload_of_a_checkpoint_opens(graded_ckpt):
    opened = data.open_upload("graded.pt", graded_ckpt.read_bytes())
    assert opened.loaded.kind == "checkpoint" and GRADED_LAYER in [layer.name for layer in opened.loaded.layers()]


@pytest.mark.slow
def test_onnx_model_and_compare_view(monkeypatch, graded_ckpt, tmp_path):
    from lit.apply.pruning import prune
    from lit.cli import main
    from lit.formats.checkpoint import save_model_checkpoint

    from helpers import SMALL_SHAPE

    onnx_path, pruned_path = tmp_path / "graded.onnx", tmp_path / "pruned.pt"
    assert main(["export", str(graded_ckpt), "-o", str(onnx_path), "--no-merge"]) == 0
    app = start(monkeypatch, onnx_path)
    assert not app.error, app.error[0].value
    assert app.caption[0].value.endswith("onnx") and app.subheader[0].value.startswith("(A) ")

    with torch.no_grad():  # model B: the stem conv's filters 0-2 read by nobody, then pruned away
        model = data.open_path(graded_ckpt).loaded.module
        model.stem_res1.conv1.weight[:, :3] = 0.0
        model.stem_res1.skip[0].weight[:, :3] = 0.0
    save_model_checkpoint(prune(model, torch.randn(*SMALL_SHAPE), 0.05, 1).model, pruned_path, SMALL_SHAPE)
    app = start(monkeypatch, graded_ckpt, "--compare", pruned_path)
    app.session_state["view"] = "Compare"
    app.run()
    assert not app.exception and not app.error
    rows = app.dataframe[0].value
    first = rows[rows["layer"] == "stem_conv.conv"].iloc[0]
    assert (first["A filters"], first["B filters"]) == (16, 13)
    graded = rows[rows["layer"] == GRADED_LAYER].iloc[0]
    assert (graded["A channels"], graded["B channels"]) == (16, 13)


@pytest.mark.slow
def test_report_view_is_a_document_with_html_and_json_downloads(monkeypatch, graded_ckpt):
    app = start(monkeypatch, graded_ckpt)
    app.slider(key="threshold").set_value(0.3).run()
    app.session_state["view"] = "Report"
    app.run()
    assert not app.exception and not app.error
    assert [b.label for b in app.get("download_button")] == ["report (.html)", "report (.json)"]
    page = app.get("html")[0].proto.body
    assert "LIT report" in page and "threshold 0.3" in page and "stem_conv.conv" in page
    assert page.count("data:image/png;base64,") == 3  # pruning curve, width profile, unused fraction
    assert "Kept because" in page and "model output" in page
    assert not any(c for c in app.code)  # no raw JSON on the page any more


def test_report_json_keeps_the_inspect_schema(graded_ckpt):
    import json

    from lit.cost.inspection import analyze
    from lit.formats.registry import load
    from lit_app import data

    loaded = load(graded_ckpt)
    doc = json.loads(data.report_json("graded", analyze(loaded.layers(), 0.3), 0.3))
    assert doc["threshold"] == 0.3 and any(layer["name"] == "stem_conv.conv" for layer in doc["layers"])


def test_report_html_totals_come_from_the_reports_and_the_label_is_escaped(graded_ckpt):
    from lit.cost.inspection import analyze
    from lit.formats.registry import load
    from lit_app.report_html import report_html

    reports = analyze(load(graded_ckpt).layers(), 0.3)
    unused, total = sum(len(r.unused_channels) for r in reports), sum(r.layer.channels for r in reports)
    page = report_html("<b>graded</b>", reports, data.overview_rows(reports), 0.3, {}, None)
    assert 0 < unused < total and f"{unused} of {total} input channels unused at threshold 0.3" in page
    assert "&lt;b&gt;graded&lt;/b&gt;" in page and "<b>graded</b>" not in page
    assert page.count("<tr>") == len(reports) + 1 and "$" not in page
    styles = page.split("<style>")[1].split("</style>")[0]  # scoped: shown in the viewer, it must not restyle it
    rules = [rule.split("{")[0] for rule in styles.split("}") if "{" in rule]
    assert rules and all(".lit-report" in selector for selector in rules) and "LIT 0" in page  # and says who made it


@pytest.mark.slow
def test_state_dict_with_arch_gets_a_prune_preview(monkeypatch, tmp_path):
    """lit view unet.pt --arch zoo:TinyUNet --input-shape ...: the viewer prunes a state_dict."""
    import json

    import torch

    import zoo

    torch.manual_seed(0)
    model = zoo.TinyUNet()
    with torch.no_grad():
        model.up.weight[:8] = 0.0  # half of mid's filters feed nobody: prunable at the default round-to 8
    torch.save(model.state_dict(), tmp_path / "unet.pt")
    monkeypatch.syspath_prepend(str(Path(__file__).parent))
    arch = json.dumps({"spec": "zoo:TinyUNet", "kwargs": None, "plan": None, "input_shape": [1, 3, 16, 16]})
    app = start(monkeypatch, tmp_path / "unet.pt", "--arch", arch)
    app.session_state["view"] = "Prune preview"
    app.run()
    assert not app.exception and not app.error
    assert app.metric[0].label == "parameters" and "-" in app.metric[0].delta


@pytest.mark.slow
def test_channel_group_of_a_residual_stream_and_navigation(monkeypatch, small_ckpt):
    """A layer reading the SHG's residual stream: its producers and other readers, clickable."""
    from lit.formats.registry import load
    from lit.plan.explain import channel_groups
    from lit_app import data

    groups = channel_groups(data.model_graph(load(small_ckpt)).planner.graph)
    stream_reader = next(n for n, g in groups.items() if len(g.producers) > 1 and len(g.readers) > 1)
    group = groups[stream_reader]
    assert all(p in groups or p.endswith("conv") or "." in p for p in group.producers)
    assert groups["stem_conv.conv"].kept and "model input" in groups["stem_conv.conv"].kept
    app = start(monkeypatch, small_ckpt)
    app.session_state["layer"] = stream_reader
    app.run()
    assert any("Channel group of this layer's input" in e.label for e in app.expander)
    target = group.readers[0]
    app.button(key=f"goto:Also read by:{target}").click().run()
    assert app.session_state["layer"] == target and app.subheader[0].value == f"(A) {target}"


def _join_prefetch() -> None:
    import threading

    for thread in threading.enumerate():
        if thread.name == "lit-prefetch":
            thread.join(60)


@pytest.mark.slow
def test_the_layer_page_prefetches_its_neighbours(monkeypatch, small_ckpt):
    """While one layer is shown, the next and previous are drawn in the background into the same cache:
    pressing next then draws nothing new for the page itself."""
    from lit_app import figures

    _join_prefetch()  # earlier tests' prefetches draw their own models
    drawn = []
    real = figures.layer_figure
    monkeypatch.setattr(figures, "layer_figure", lambda layer, *a, **k: drawn.append(layer.name) or real(layer, *a, **k))
    app = start(monkeypatch, small_ckpt)
    names = app.selectbox(key="layer").options
    _join_prefetch()
    assert sorted(drawn) == sorted([names[0], names[1], names[-1]])
    next(b for b in app.button if "next" in b.label).click().run()
    assert app.selectbox(key="layer").value == names[1] and not app.exception
    _join_prefetch()
    assert sorted(drawn) == sorted([names[0], names[1], names[-1], names[2]])  # only the new neighbour


def test_the_prune_preview_says_what_it_did_with_constant_channels(monkeypatch, tmp_path):
    """The viewer says what `lit prune` says of constant channels: folded into which readers' biases, and which
    reader kept them and why (issue 36: one answer whichever door)."""
    from test_onnx_forms import constant_channels_model

    path = tmp_path / "constants.onnx"
    torch.onnx.export(constant_channels_model(), (torch.randn(1, 3, 8, 8),), str(path), dynamo=False,
                      input_names=["input"])
    app = start(monkeypatch, path)
    app.number_input(key="round_to").set_value(1).run()
    app.session_state["view"] = "Prune preview"
    app.run()
    assert not app.exception and not app.error, app.error
    captions = [c.value for c in app.caption]
    assert any(c.startswith("constant channels folded into their readers' biases: 5 input channel(s)") for c in captions)
    assert any("pads with zeros, so a constant input is not constant at its borders" in c for c in captions)


def test_an_onnx_file_gets_the_prune_preview_lit_prune_writes(monkeypatch, tmp_path):
    """Issue 36: the prune preview of an ONNX file is the ONNX prune itself, its pruned file to download."""
    import onnx

    import zoo

    torch.manual_seed(0)
    model = zoo.TinyUNet().eval()
    with torch.no_grad():
        model.dec1[0].weight[:, [9, 10, 19]] = 0.0
    path = tmp_path / "unet.onnx"
    torch.onnx.export(model, (torch.randn(1, 3, 32, 32),), str(path), dynamo=False, input_names=["input"])
    app = start(monkeypatch, path)
    app.number_input(key="round_to").set_value(1).run()
    app.session_state["view"] = "Prune preview"
    app.run()
    assert not app.exception and not app.error, app.error
    metrics = {m.label: m.value for m in app.metric}
    expected = lit.prune(path, threshold=0.05, round_to=1)
    assert metrics["MACs / sample"] == units.count(expected.macs_after)
    assert expected.plan.removes_anything and float(metrics["self-check"]) < 1e-4
    labels = [b.label for b in app.get("download_button")]
    assert labels == ["pruned model (.onnx)", "plan (.json)"]
    assert isinstance(expected.model, onnx.ModelProto)

    # the other pages work on the file as on a torch model: the Overview's 'prune keeps', Compare, the Report
    seen = lit.inspect(path, threshold=0.05, round_to=1)
    app.session_state["view"] = "Overview"
    app.run()
    assert not app.exception and not app.error, app.error
    rows = app.dataframe[0].value
    assert dict(zip(rows["layer"], rows["prune keeps filters"])) == {
        name: r.kept_outputs for name, r in seen.removable.items() if name in set(rows["layer"])}
    assert (rows["prune keeps filters"] < rows["filters"]).any()
    from lit.cost.counting import model_costs  # the file's cost columns: the torch model's, per layer name

    torch_macs = {c.name: c.macs for c in model_costs(model, torch.randn(1, 3, 32, 32))[0]}
    assert dict(zip(rows["layer"], rows["MACs"])) == {name: torch_macs[name] for name in rows["layer"]}
    next(b for b in app.button if b.label == "Measure ONNX Runtime time per layer").click().run()
    assert not app.exception and not app.error, app.error
    timed = app.dataframe[0].value
    assert timed["ORT ms"].notna().all() and any("the file as given" in c.value for c in app.caption)
    app.session_state["view"] = "Compare"
    app.run()
    next(b for b in app.button if b.key == "compare_preview").click().run()
    assert not app.exception and not app.error, app.error
    compared = app.dataframe[0].value
    assert (compared["B filters"] < compared["A filters"]).sum() == (rows["prune keeps filters"] < rows["filters"]).sum()
    app.session_state["view"] = "Report"
    app.run()
    assert not app.exception and not app.error, app.error
    page = app.get("html")[0].proto.body
    assert "Prune at threshold 0.05" in page and page.count("data:image/png;base64,") == 2  # width profile, unused


def test_time_is_measured_where_asked_and_not_because_another_page_was(monkeypatch, graded_ckpt):
    """Issue 38: timing takes seconds. Measuring the model's time on the Overview used to turn timing on for the
    whole session, so the next prune preview profiled the pruned model too without being asked."""
    app = start(monkeypatch, graded_ckpt)
    app.session_state["view"] = "Overview"
    app.run()
    next(b for b in app.button if b.label == "Measure ONNX Runtime time per layer").click().run()
    assert not app.exception and not app.error, app.error
    assert "ORT ms" in app.dataframe[0].value.columns
    app.session_state["view"] = "Prune preview"
    app.run()
    costs = app.dataframe[-1].value
    assert "MACs saved %" in costs.columns and "ORT ms after" not in costs.columns
    next(b for b in app.button if b.label == "Measure ONNX Runtime time, before and after").click().run()
    assert not app.exception and not app.error, app.error
    assert {"ORT ms before", "ORT ms after"} <= set(app.dataframe[-1].value.columns)


def test_the_prune_preview_is_computed_while_the_user_reads_a_layer(monkeypatch, graded_ckpt):
    """Issue 38: the slowest page (the prune and its proof, then the pruning curve) is computed by the layer page's
    prefetch thread, so opening the Prune preview afterwards finds it done (computed once, in that thread)."""
    import threading

    from lit_app import cache

    made = []
    original = data.prune_preview

    def recording(*args, **kwargs):
        made.append(threading.current_thread().name)
        return original(*args, **kwargs)

    for thread in [t for t in threading.enumerate() if t.name == "lit-prefetch"]:
        thread.join(120)  # an earlier test's prefetch, for a model of the same bytes: let it end ...
    st.cache_resource.clear()  # ... and forget what it computed, so that this one is computed here
    monkeypatch.setattr(data, "prune_preview", recording)
    monkeypatch.setattr(cache, "PREFETCH_DELAY_S", 0.0)
    app = start(monkeypatch, graded_ckpt)
    for thread in [t for t in threading.enumerate() if t.name == "lit-prefetch"]:
        thread.join(120)
    assert made == ["lit-prefetch"]
    app.session_state["view"] = "Prune preview"
    app.run()
    assert not app.exception and not app.error, app.error
    assert made == ["lit-prefetch"] and any(m.label == "MACs / sample" for m in app.metric)


def test_the_prefetch_stops_once_the_user_has_moved_on(monkeypatch, graded_ckpt):
    """A click elsewhere before the prefetch's delay is over: the preview is not computed in the background (the
    user's own page would wait for it), and the Overview the user went to is what runs."""
    import threading

    from lit_app import cache

    made = []
    original = data.prune_preview
    monkeypatch.setattr(data, "prune_preview", lambda *a, **k: made.append(1) or original(*a, **k))
    monkeypatch.setattr(cache, "PREFETCH_DELAY_S", 2.0)
    app = start(monkeypatch, graded_ckpt)
    app.session_state["view"] = "Overview"
    app.run()
    for thread in [t for t in threading.enumerate() if t.name == "lit-prefetch"]:
        thread.join(120)
    assert not app.exception and made == []

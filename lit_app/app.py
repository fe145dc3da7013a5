"""LIT viewer: `lit view [MODEL]` serves this page (streamlit run lit_app/app.py -- MODEL ...)."""
from __future__ import annotations

import hashlib
import sys

import streamlit as st

from lit.errors import LitBug, LitError
from lit.planner import DEFAULT_ROUND_TO
from lit.significance import DEFAULT_THRESHOLD
from lit_app import cache, costs, data, figures
from lit_app.startup import app_args, open_from_args

VIEWS = ["Layer", "Overview", "Prune preview", "Compare", "Report"]


def go_to_layer(name: str) -> None:
    st.session_state["layer"] = name


def channel_group_panel(opened: data.OpenedModel, name: str) -> None:
    """Which layers share this layer's input channels: why a channel unused here may still be kept."""
    if not opened.loaded.prunable:
        return
    try:
        group = cache.cached_channel_groups(opened.key, opened).get(name)
    except LitError as exc:
        st.caption(f"channel group: {exc}")
        return
    if group is None:
        return
    with st.expander(f"Channel group of this layer's input: {len(group.producers)} producer(s), "
                     f"{len(group.readers)} other reader(s){' · kept' if group.kept else ''}"):
        if group.kept:
            st.markdown(f"**Kept because:** {group.kept}")
        elif group.readers:
            st.markdown("A channel goes only when **every** reader below leaves it unused.")
        for title, names in (("Produced by", group.producers), ("Also read by", group.readers)):
            if names:
                st.markdown(f"**{title}:**")
                cols = st.columns(4)
                for i, other in enumerate(names[:16]):
                    cols[i % 4].button(other, key=f"goto:{title}:{other}", on_click=go_to_layer, args=(other,),
                                       use_container_width=True)
                if len(names) > 16:
                    st.caption(f"… and {len(names) - 16} more")


def open_main(args) -> data.OpenedModel:
    upload = st.session_state.get("upload")
    if upload is not None:
        payload = upload.getvalue()
        return cache.cached_upload(upload.name, hashlib.sha256(payload).hexdigest(), payload)
    return open_from_args(args)


def fail(message: str) -> None:
    st.error(message)
    st.stop()


def sidebar(args) -> tuple[float, int]:
    with st.sidebar:
        st.header("LIT")
        threshold = st.slider("Unused below significance", 0.0, 1.0, DEFAULT_THRESHOLD, 0.01, key="threshold",
                              help="A.4: a channel or filter is unused when its significance is below this")
        round_to = st.number_input("Prune: round widths to a multiple of", 1, 256, DEFAULT_ROUND_TO, key="round_to")
        st.file_uploader(f"Open another model (max {args.max_upload_mb} MB)", type=[s.lstrip(".") for s in data.SAFE_UPLOAD_SUFFIXES],
                         key="upload", max_upload_size=args.max_upload_mb,
                         help="LIT checkpoints, state_dicts, .safetensors and .onnx; never unpickled")
        st.caption(f"Uploads: up to {args.max_upload_mb} MB, read without unpickling.")
    return threshold, int(round_to)


def step_layer(names: list[str], delta: int) -> None:
    current = st.session_state.get("layer", names[0])
    index = names.index(current) if current in names else 0
    st.session_state["layer"] = names[(index + delta) % len(names)]


def layer_view(opened: data.OpenedModel, threshold: float) -> None:
    layers = opened.loaded.layers()
    names = [layer.name for layer in layers]
    if st.session_state.get("layer") not in names:
        st.session_state["layer"] = names[0]
    left, prev, nxt = st.columns([6, 1, 1], vertical_alignment="bottom")
    left.selectbox("Layer (type to search)", names, key="layer")
    prev.button("◀ previous", on_click=step_layer, args=(names, -1), use_container_width=True)
    nxt.button("next ▶", on_click=step_layer, args=(names, 1), use_container_width=True)
    name = st.session_state["layer"]
    layer = layers[names.index(name)]
    shown = cache.layer_pngs(opened.key, name, threshold, opened)
    kh_kw = "x".join(map(str, layer.kernel))
    used_c, used_f = layer.channels - shown["unused_channels"], layer.filters - shown["unused_filters"]
    st.subheader(f"(A) {name}")
    st.markdown(f"**{layer.type}** ({layer.channels}, {layer.filters}, {kh_kw}) — "
                f"used channels → used filters: **{used_c}/{layer.channels} → {used_f}/{layer.filters}**"
                f" · groups {layer.groups} · {layer.params:,} parameters")
    group_slot = st.container()  # filled last: the pictures below go to the browser first
    if shown["nonfinite"]:
        st.warning(f"{shown['nonfinite']} NaN/Inf weights in this layer (left out of the sums; never marked unused)")
    if shown["block"] != (1, 1):
        st.info(f"Large layer: the weight matrix is shown max-|w| pooled in blocks of "
                f"{shown['block'][0]}x{shown['block'][1]} weights to fit the screen "
                f"({shown['pixels'][0]}x{shown['pixels'][1]} pixels); significance uses every weight.")
    st.image(shown["matrix"], caption="(B) weights · (C) colour key · (D) channel and (E) filter significance")
    st.download_button("weight matrix PNG", shown["matrix"], f"{name}_matrix.png", "image/png", on_click="ignore")
    cols = st.columns(3)
    for col, key, caption in zip(cols, ["channels", "weights", "filters"],
                                 ["(F) channel usage", "(G) weight distribution", "(H) filter usage"]):
        col.image(shown[key], caption=caption)
        col.download_button(f"{caption} PNG", shown[key], f"{name}_{key}.png", "image/png", on_click="ignore")
    with group_slot:
        costs.layer_line(opened, name)
        channel_group_panel(opened, name)
    index = names.index(name)
    cache.prefetch(opened, [names[(index + 1) % len(names)], names[index - 1]], threshold)


def open_selected_row() -> None:
    state = st.session_state.get("overview_table")
    rows = state.selection.rows if state is not None else []
    if rows:
        st.session_state["layer"] = st.session_state["overview_names"][rows[0]]
        st.session_state["view"] = "Layer"


def overview_view(opened: data.OpenedModel, threshold: float) -> None:
    reports = cache.layer_reports(opened.key, threshold, opened)
    rows, profile = costs.overview_rows(opened, data.overview_rows(reports))
    st.session_state["overview_names"] = [r["layer"] for r in rows]
    total_c = sum(r["channels"] for r in rows)
    unused_c = total_c - sum(r["used channels"] for r in rows)
    st.markdown(f"**{len(rows)} layers**, {sum(r['params'] for r in rows):,} parameters, "
                f"{unused_c} of {total_c} input channels unused at threshold {threshold:.2f}. "
                "Click a column to sort, a row to open that layer.")
    st.dataframe(rows, key="overview_table", on_select=open_selected_row, selection_mode="single-row",
                 hide_index=True)
    costs.overview_section(opened, rows, profile)
    chart = unused_chart(rows)
    st.image(chart, caption="unused fraction per layer")
    st.download_button("chart PNG", chart, "unused_fraction.png", "image/png", on_click="ignore")


def prune_view(opened: data.OpenedModel, threshold: float, round_to: int) -> None:
    if not opened.loaded.prunable:
        st.info(f"A {opened.loaded.kind} file has no architecture to prune: open a LIT checkpoint "
                "or a full pickled model (lit view MODEL --trust-pickle).")
        return
    target = None
    if st.toggle("prune to a MACs budget instead of the threshold", key="use_budget"):
        target = st.slider("MACs left (share of the original)", 0.05, 1.0, 0.5, 0.05, key="budget")
    try:
        preview = cache.cached_prune(opened.key, threshold, round_to, opened, target)
    except (LitError, LitBug) as exc:
        st.error(str(exc))
        return
    (p0, p1), (m0, m1) = preview.params, preview.macs
    a, b, c, d = st.columns(4)
    a.metric("parameters", f"{p1:,}", f"{100 * (p1 - p0) / p0:.1f}% of {p0:,}")
    b.metric("MACs / sample", f"{m1 / 1e9:.2f} G", f"{100 * (m1 - m0) / m0:.1f}% of {m0 / 1e9:.2f} G")
    c.metric("output change", f"{preview.output_change:.1e}", help="max |pruned − original| / max |original|")
    d.metric("self-check", f"{preview.self_check_error:.0e}",
             help="max |pruned − masked original|: the proof that the pruned model computes the same function "
                  "as the original with the removed channels zeroed")
    if target is not None:
        st.caption(f"threshold {preview.threshold:.4g} is the lowest that leaves at most {target:.0%} of the MACs")
    if not preview.removes_anything:
        st.success(f"Nothing unused at threshold {threshold:.2f}.")
    curve = cache.cached_curve(opened.key, round_to, opened)
    curve_png = figures.to_png(figures.pruning_curve(curve, preview.threshold))
    st.image(curve_png, caption="pruning curve: what each threshold leaves, and what it costs")
    st.download_button("curve PNG", curve_png, "pruning_curve.png", "image/png", on_click="ignore")
    st.download_button("curve CSV", data.curve_csv(curve), "pruning_curve.csv", "text/csv", on_click="ignore")
    profile_png = figures.to_png(figures.width_profile(preview.groups))
    st.image(profile_png, caption="width profile: each channel group before and after (the slim architecture)")
    st.dataframe(preview.groups, hide_index=True)
    costs.prune_section(opened, preview)
    stem = opened.loaded.path.stem
    if preview.model_bytes:
        st.download_button("pruned model (.pt)", preview.model_bytes, f"{stem}.pruned.pt", on_click="ignore")
    st.download_button("plan (.json)", preview.plan_json, f"{stem}.plan.json", "application/json", on_click="ignore")


def compare_view(opened: data.OpenedModel, args, threshold: float, round_to: int) -> None:
    other = None
    upload = st.file_uploader("Model B (safe formats only)", type=[s.lstrip(".") for s in data.SAFE_UPLOAD_SUFFIXES],
                              key="compare_upload", max_upload_size=args.max_upload_mb)
    try:
        if upload is not None:
            payload = upload.getvalue()
            other = cache.cached_upload(upload.name, hashlib.sha256(payload).hexdigest(), payload)
        elif args.compare:
            other = cache.cached_path_model(args.compare, data.open_path_key(args.compare, args.trust_pickle),
                                      args.trust_pickle)
    except LitError as exc:
        st.error(str(exc))
        return
    if other is None and st.button("Compare with the pruned preview", key="compare_preview"):
        try:
            preview = cache.cached_prune(opened.key, threshold, round_to, opened)
        except (LitError, LitBug) as exc:
            st.error(str(exc))
            return
        other = data.preview_as_model(opened, preview) if opened.loaded.prunable else None
    if other is None:
        st.info("Upload model B, compare with the pruned preview (the button), or start with "
                "`lit view A --compare B`.")
        return
    st.markdown(f"A: **{opened.label}** · B: **{other.label}**")
    rows = data.compare_rows(cache.layer_reports(opened.key, threshold, opened), cache.layer_reports(other.key, threshold, other))
    st.dataframe(rows, hide_index=True)


def unused_chart(rows: list[dict]) -> bytes:
    return figures.to_png(figures.unused_fraction_chart(
        [r["layer"] for r in rows], [r["unused channels %"] / 100 for r in rows],
        [r["unused filters %"] / 100 for r in rows]))


def report_view(opened: data.OpenedModel, threshold: float, round_to: int) -> None:
    """The report as a document on the page, and the same as one self-contained HTML file."""
    reports = cache.layer_reports(opened.key, threshold, opened)
    rows, _ = costs.overview_rows(opened, data.overview_rows(reports))
    pictures, preview = {"unused": unused_chart(rows)}, None
    if opened.loaded.prunable:
        try:
            preview = cache.cached_prune(opened.key, threshold, round_to, opened)
            pictures["curve"] = figures.to_png(figures.pruning_curve(cache.cached_curve(opened.key, round_to, opened),
                                                                     preview.threshold))
            pictures["profile"] = figures.to_png(figures.width_profile(preview.groups))
        except (LitError, LitBug) as exc:
            st.error(str(exc))
    page = data.report_html(opened.label, rows, threshold, pictures, preview)
    stem = opened.loaded.path.stem
    left, right = st.columns(2)
    left.download_button("report (.html)", page, f"{stem}.lit.html", "text/html", on_click="ignore")
    right.download_button("report (.json)", data.report_json(opened.label, reports, threshold), f"{stem}.lit.json",
                          "application/json", on_click="ignore")
    st.html(page)


def main() -> None:
    st.set_page_config(page_title="LIT — Layer Inspection Tool", layout="wide")
    args = app_args(sys.argv[1:])
    threshold, round_to = sidebar(args)
    try:
        opened = open_main(args)
        if not opened.loaded.layers():
            fail(f"{opened.label}: no convolution or linear layers to inspect")
    except LitError as exc:
        fail(str(exc))
    st.title("LIT — Layer Inspection Tool")
    st.caption(f"{opened.label} · {opened.loaded.kind}")
    if opened.note:
        st.warning(opened.note)
    view = st.segmented_control("View", VIEWS, default="Layer", key="view", label_visibility="collapsed") or "Layer"
    if view == "Layer":
        layer_view(opened, threshold)
    elif view == "Overview":
        overview_view(opened, threshold)
    elif view == "Prune preview":
        prune_view(opened, threshold, round_to)
    elif view == "Compare":
        compare_view(opened, args, threshold, round_to)
    else:
        report_view(opened, threshold, round_to)


main()

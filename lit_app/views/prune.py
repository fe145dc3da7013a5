"""What a prune at the sidebar's threshold (or a MACs budget) leaves: totals, the proof, the pruning curve,
the width profile, the costs after, and the pruned model and plan to download."""
from __future__ import annotations

import streamlit as st

from lit import units
from lit.errors import LitBug, LitError
from lit_app import cache, costs, data, figures
from lit_app.views import Page, table

TITLE = "Prune preview"


def render(page: Page) -> None:
    opened, threshold, round_to = page.opened, page.threshold, page.round_to
    onnx_file = opened.loaded.onnx_model is not None
    if not opened.loaded.prunable and not onnx_file:
        st.info(f"A {opened.loaded.kind} file has no architecture to prune: open a LIT checkpoint "
                "or a full pickled model (lit view MODEL --trust-pickle).")
        return
    target = None
    if st.toggle("prune to a MACs budget instead of the threshold", key="use_budget"):
        target = st.slider("MACs left (share of the original)", 0.05, 1.0, 0.5, 0.05, key="budget")
    try:
        preview = cache.cached_preview(opened, threshold, round_to, target)
    except (LitError, LitBug) as exc:
        st.error(str(exc))
        return
    if onnx_file:
        _onnx_preview(opened, preview, threshold, target)
        return
    (p0, p1), (m0, m1) = preview.params, preview.macs
    a, b, c, d = st.columns(4)
    # fewer parameters and MACs are better: a reduction shows in the colour of "better" (delta_color inverse)
    a.metric("parameters", units.count(p1), f"{100 * (p1 - p0) / p0:.1f}% of {units.count(p0)} (whole model)",
             delta_color="inverse" if p1 != p0 else "off")
    b.metric("MACs / sample", units.count(m1), f"{100 * (m1 - m0) / m0:.1f}% of {units.count(m0)}",
             delta_color="inverse" if m1 != m0 else "off")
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
    table(preview.groups)
    costs.prune_section(opened, preview)
    stem = opened.loaded.path.stem
    if preview.model_bytes:
        st.download_button("pruned model (.pt)", preview.model_bytes, f"{stem}.pruned.pt", on_click="ignore")
    st.download_button("plan (.json)", preview.plan_json, f"{stem}.plan.json", "application/json", on_click="ignore")


def _onnx_preview(opened, preview, threshold: float, target: float | None) -> None:
    """An ONNX file's preview is `lit prune FILE.onnx` itself: the file's weights, the proof in ONNX Runtime,
    the pruned file to download. (The pruning curve would need one ONNX prune per threshold: not drawn.)"""
    (w0, w1), (m0, m1) = preview.params, preview.macs
    a, b, c, d = st.columns(4)
    a.metric("weights in the file", units.count(w1), f"{100 * (w1 - w0) / w0:.1f}% of {units.count(w0)}",
             delta_color="inverse" if w1 != w0 else "off")
    b.metric("MACs / sample", units.count(m1), f"{100 * (m1 - m0) / m0:.1f}% of {units.count(m0)}",
             delta_color="inverse" if m1 != m0 else "off")
    c.metric("output change", f"{preview.output_change:.1e}", help="max |pruned − original| / max |original|, "
             "in ONNX Runtime")
    d.metric("self-check", f"{preview.self_check_error:.0e}", help="the pruned file against the masked original, "
             "in ONNX Runtime: the proof")
    if target is not None:
        st.caption(f"threshold {preview.threshold:.4g} is the lowest that leaves at most {target:.0%} of the MACs")
    if not preview.removes_anything:
        st.success(f"Nothing unused at threshold {threshold:.2f}; the groups below say what is kept and why.")
    st.image(figures.to_png(figures.width_profile(preview.groups)),
             caption="width profile: each channel group before and after (the file's layer names)")
    table(preview.groups)
    stem = opened.loaded.path.stem
    if preview.model_bytes:
        st.download_button("pruned model (.onnx)", preview.model_bytes, f"{stem}.pruned.onnx", on_click="ignore")
    st.download_button("plan (.json)", preview.plan_json, f"{stem}.plan.json", "application/json", on_click="ignore")
    st.caption("The same prune `lit prune` writes for this file. The pruning curve and the compare view need one "
               "ONNX prune per point; from the command line: `lit prune FILE.onnx --thresh T --dry-run`.")

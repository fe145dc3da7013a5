"""What a prune at the sidebar's threshold (or a MACs budget) leaves: totals, the proof, the pruning curve,
the width profile, the costs after, and the pruned model and plan to download."""
from __future__ import annotations

import streamlit as st

from lit import units
from lit.errors import LitBug, LitError
from lit.presentation import constant_lines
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
    _metrics(preview, onnx_file)
    if target is not None:
        st.caption(f"threshold {preview.threshold:.4g} is the lowest that leaves at most {target:.0%} of the MACs")
    if not preview.removes_anything:
        st.success(f"Nothing unused at threshold {threshold:.2f}; the groups below say what is kept and why.")
    if not onnx_file:  # the curve re-plans per threshold: a torch model's planner, one ONNX prune per point
        curve = cache.cached_curve(opened.key, round_to, opened)
        curve_png = cache.chart(opened.key, "curve", (round_to, preview.threshold),
                                lambda: figures.to_png(figures.pruning_curve(curve, preview.threshold)))
        st.image(curve_png, caption="pruning curve: what each threshold leaves, and what it costs")
        st.download_button("curve PNG", curve_png, "pruning_curve.png", "image/png", on_click="ignore")
        st.download_button("curve CSV", data.curve_csv(curve), "pruning_curve.csv", "text/csv", on_click="ignore")
    profile_png = cache.chart(data.preview_key(opened, preview), "profile", (),
                              lambda: figures.to_png(figures.width_profile(preview.groups)))
    names = "the file's layer names" if onnx_file else "the slim architecture"
    st.image(profile_png, caption=f"width profile: each channel group before and after ({names})")
    table(preview.groups)
    for line in constant_lines(preview.plan) if preview.plan is not None else ():  # what `lit prune` says of them
        st.caption(line)
    if not onnx_file:
        costs.prune_section(opened, preview)
    stem, suffix = opened.loaded.path.stem, ".onnx" if onnx_file else ".pt"
    if preview.model_bytes:
        st.download_button(f"pruned model ({suffix})", preview.model_bytes, f"{stem}.pruned{suffix}", on_click="ignore")
    st.download_button("plan (.json)", preview.plan_json, f"{stem}.plan.json", "application/json", on_click="ignore")
    if onnx_file:
        st.caption("The same prune `lit prune` writes for this file, proved in ONNX Runtime. The pruning curve needs "
                   "one ONNX prune per point; from the command line: `lit prune FILE.onnx --thresh T --dry-run`.")


def _metrics(preview, onnx_file: bool) -> None:
    """Weights and MACs before and after (a reduction in the colour of "better": delta_color inverse), the
    output change and the self-check; an ONNX file's weights are the file's, its proof ONNX Runtime's."""
    (p0, p1), (m0, m1) = preview.params, preview.macs
    a, b, c, d = st.columns(4)
    label, whole = ("weights in the file", "") if onnx_file else ("parameters", " (whole model)")
    a.metric(label, units.count(p1), f"{100 * (p1 - p0) / p0:.1f}% of {units.count(p0)}{whole}",
             delta_color="inverse" if p1 != p0 else "off")
    b.metric("MACs / sample", units.count(m1), f"{100 * (m1 - m0) / m0:.1f}% of {units.count(m0)}",
             delta_color="inverse" if m1 != m0 else "off")
    where = ", in ONNX Runtime" if onnx_file else ""
    c.metric("output change", f"{preview.output_change:.1e}", help=f"max |pruned − original| / max |original|{where}")
    d.metric("self-check", f"{preview.self_check_error:.0e}",
             help=f"max |pruned − masked original|{where}: the proof that the pruned model computes the same "
                  "function as the original with the removed channels zeroed")

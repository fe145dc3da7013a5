"""The report as a document on the page, and the same as one self-contained HTML (and JSON) file."""
from __future__ import annotations

import streamlit as st

from lit.errors import LitBug, LitError
from lit_app import cache, costs, data, figures
from lit_app.report_html import report_html
from lit_app.views import Page

TITLE = "Report"


def render(page: Page) -> None:
    opened, threshold, round_to = page.opened, page.threshold, page.round_to
    reports = cache.layer_reports(opened.key, threshold, opened)
    rows, _ = costs.overview_rows(opened, data.overview_rows(reports))
    pictures = {"unused": cache.chart(opened.key, "unused", (threshold,), lambda: figures.unused_chart(rows))}
    preview = None
    if opened.loaded.prunable or opened.loaded.onnx_model is not None:
        try:
            preview = cache.cached_preview(opened, threshold, round_to)
            if opened.loaded.prunable:  # the curve re-plans a torch model per threshold; an ONNX file's is not drawn
                curve = cache.cached_curve(opened.key, round_to, opened)
                pictures["curve"] = cache.chart(opened.key, "curve", (round_to, preview.threshold),
                                                lambda: figures.to_png(figures.pruning_curve(curve, preview.threshold)))
            pictures["profile"] = cache.chart(data.preview_key(opened, preview), "profile", (),
                                              lambda: figures.to_png(figures.width_profile(preview.groups)))
        except (LitError, LitBug) as exc:
            st.error(str(exc))
    html = report_html(opened.label, reports, rows, threshold, pictures, preview)
    stem = opened.loaded.path.stem
    left, right = st.columns(2)
    left.download_button("report (.html)", html, f"{stem}.lit.html", "text/html", on_click="ignore")
    right.download_button("report (.json)", data.report_json(opened.label, reports, threshold), f"{stem}.lit.json",
                          "application/json", on_click="ignore")
    st.html(html)

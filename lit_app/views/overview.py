"""Every layer in one table (click a row to open it), costs, and the unused fraction per layer."""
from __future__ import annotations

import streamlit as st

from lit import units
from lit.errors import LitError
from lit_app import cache, costs, data, figures
from lit_app.views import Page, layer, table

TITLE = "Overview"


def open_selected_row() -> None:
    state = st.session_state.get("overview_table")
    rows = state.selection.rows if state is not None else []
    if rows:
        layer.go_to_layer(st.session_state["overview_names"][rows[0]])
        st.session_state["view"] = layer.TITLE


def render(page: Page) -> None:
    opened, threshold = page.opened, page.threshold
    reports = cache.layer_reports(opened.key, threshold, opened)
    rows, profile = costs.overview_rows(opened, data.overview_rows(reports))
    if opened.loaded.prunable or opened.loaded.onnx_model is not None:  # what `lit prune` keeps (issue 36)
        try:
            kept = cache.cached_kept(opened.key, threshold, page.round_to, opened)
        except LitError:
            kept = {}
        for row in rows:
            found = kept.get(row["layer"])
            row["prune keeps filters"] = found.kept_outputs if found else None
    st.session_state["overview_names"] = [r["layer"] for r in rows]
    total_c = sum(r["channels"] for r in rows)
    unused_c = total_c - sum(r["used channels"] for r in rows)
    st.markdown(f"**{len(rows)} layers**, {units.count(sum(r['params'] for r in rows))} parameters in their conv/linear "
                "weights, "
                f"{unused_c} of {total_c} input channels unused at threshold {threshold:.2f}. "
                "Click a column to sort, a row to open that layer.")
    table(rows, key="overview_table", on_select=open_selected_row, selection_mode="single-row")
    costs.overview_section(opened, rows, profile)
    chart = cache.chart(opened.key, "unused", (threshold,), lambda: figures.unused_chart(rows))
    st.image(chart, caption="unused fraction per layer")
    st.download_button("chart PNG", chart, "unused_fraction.png", "image/png", on_click="ignore")

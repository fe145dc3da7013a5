"""The viewer's views, one module each: its ``TITLE`` and ``render(page)``. Adding a view is one new module
here and one entry in ``views()``."""
from __future__ import annotations

from dataclasses import dataclass

from lit_app import data


@dataclass
class Page:
    """What every view is given: the open model, the page's arguments and the sidebar's settings."""

    opened: data.OpenedModel
    args: object  # lit_app.startup.app_args
    threshold: float
    round_to: int


_COUNT_WORDS = ("params", "MACs")  # columns of counts: shown as 1.6M, sorted as numbers


def table(rows: list[dict], **options) -> object:
    """``st.dataframe`` with counts shown in SI units (``1.6M``) and sorted as numbers (issue 38)."""
    import streamlit as st

    columns = {key: st.column_config.NumberColumn(format="compact") for key in (rows[0] if rows else {})
               if any(key == word or key.startswith(word + " ") for word in _COUNT_WORDS)}
    return st.dataframe(rows, column_config=columns, hide_index=True, **options)


def views() -> list:
    from lit_app.views import compare, layer, overview, prune, report

    return [layer, overview, prune, compare, report]

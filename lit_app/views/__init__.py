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


def views() -> list:
    from lit_app.views import compare, layer, overview, prune, report

    return [layer, overview, prune, compare, report]

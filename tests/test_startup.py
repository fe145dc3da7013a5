"""Issue 22: `lit view` computes the first page and its neighbours before printing the URL (lit_app.startup)."""
import sys
from pathlib import Path

import pytest
from streamlit.testing.v1 import AppTest

from lit_app import figures
from lit_app.startup import warm_first_page

APP = str(Path(__file__).resolve().parent.parent / "lit_app" / "app.py")


@pytest.mark.slow
def test_the_first_visit_draws_nothing_the_warm_start_drew(monkeypatch, small_ckpt):
    drawn = []
    real = figures.layer_figure
    monkeypatch.setattr(figures, "layer_figure", lambda layer, *a, **k: drawn.append(layer.name) or real(layer, *a, **k))
    warm_first_page([str(small_ckpt)])
    assert len(drawn) == 3  # the first layer and the two that next and previous open
    warmed = list(drawn)
    monkeypatch.setattr(sys, "argv", [APP, str(small_ckpt)])
    app = AppTest.from_file(APP, default_timeout=120)
    app.run()
    assert not app.exception and app.selectbox(key="layer").value == warmed[0]
    next(b for b in app.button if "next" in b.label).click().run()
    assert drawn[:3] == warmed and app.selectbox(key="layer").value == warmed[1]
    assert not set(drawn[3:]) & set(warmed), "the page drew again what the warm start had drawn"


def test_a_model_that_fails_is_left_for_the_page_to_report(tmp_path):
    broken = tmp_path / "broken.pt"
    broken.write_bytes(b"not a model")
    warm_first_page([str(broken)])  # no exception: the page shows the error itself

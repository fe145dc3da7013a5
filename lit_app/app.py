"""LIT viewer: `lit view [MODEL]` serves this page (streamlit run lit_app/app.py -- MODEL ...)."""
from __future__ import annotations

import hashlib
import sys

import streamlit as st

from lit.errors import LitError
from lit.formats.registry import upload_suffixes
from lit.plan.planner import DEFAULT_ROUND_TO
from lit.significance import DEFAULT_THRESHOLD
from lit_app import cache, data
from lit_app.startup import app_args, open_from_args
from lit_app.views import Page, views

VIEWS = {view.TITLE: view for view in views()}  # lit_app/views: one module a view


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
        st.file_uploader(f"Open another model (max {args.max_upload_mb} MB)", type=[s.lstrip(".") for s in upload_suffixes()],
                         key="upload", max_upload_size=args.max_upload_mb,
                         help="LIT checkpoints, state_dicts, .safetensors and .onnx; never unpickled")
        st.caption(f"Uploads: up to {args.max_upload_mb} MB, read without unpickling.")
    return threshold, int(round_to)


def main() -> None:
    st.set_page_config(page_title="LIT — Layer Inspection Tool", layout="wide")
    cache.count_page_run()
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
    titles = list(VIEWS)
    view = st.segmented_control("View", titles, default=titles[0], key="view", label_visibility="collapsed")
    VIEWS[view or titles[0]].render(Page(opened, args, threshold, round_to))


main()

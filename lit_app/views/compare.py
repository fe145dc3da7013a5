"""Model A against model B (an upload, `--compare B`, or the pruned preview), layer by layer."""
from __future__ import annotations

import hashlib

import streamlit as st

from lit.errors import LitBug, LitError
from lit.formats.registry import upload_suffixes
from lit_app import cache, data
from lit_app.views import Page, table

TITLE = "Compare"


def render(page: Page) -> None:
    opened, args, threshold, round_to = page.opened, page.args, page.threshold, page.round_to
    other = None
    upload = st.file_uploader("Model B (safe formats only)", type=[s.lstrip(".") for s in upload_suffixes()],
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
            preview = cache.cached_preview(opened, threshold, round_to)
        except (LitError, LitBug) as exc:
            st.error(str(exc))
            return
        prunable = opened.loaded.prunable or opened.loaded.onnx_model is not None
        other = data.preview_as_model(opened, preview) if prunable else None
    if other is None:
        st.info("Upload model B, compare with the pruned preview (the button), or start with "
                "`lit view A --compare B`.")
        return
    st.markdown(f"A: **{opened.label}** · B: **{other.label}**")
    rows = data.compare_rows(cache.layer_reports(opened.key, threshold, opened), cache.layer_reports(other.key, threshold, other))
    table(rows)

"""(A)-(H) of figure 6.7 for one layer: weight matrix, significance bars, usage histograms, weight
distribution; its cost line and channel group."""
from __future__ import annotations

import streamlit as st

from lit.errors import LitError
from lit_app import cache, costs, data
from lit_app.views import Page

TITLE = "Layer"


# "layer" is the selectbox's key, which Streamlit drops while another tab shows (the widget is not drawn);
# "chosen_layer" keeps the choice across tabs, so the Layer tab reopens on the layer last chosen (issue 38)
CHOSEN = "chosen_layer"


def go_to_layer(name: str) -> None:
    st.session_state["layer"] = st.session_state[CHOSEN] = name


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


def step_layer(names: list[str], delta: int) -> None:
    current = st.session_state.get("layer", names[0])
    index = names.index(current) if current in names else 0
    go_to_layer(names[(index + delta) % len(names)])


def render(page: Page) -> None:
    opened, threshold = page.opened, page.threshold
    layers = opened.loaded.layers()
    names = [layer.name for layer in layers]
    if st.session_state.get("layer") not in names:
        chosen = st.session_state.get(CHOSEN)
        st.session_state["layer"] = chosen if chosen in names else names[0]
    left, prev, nxt = st.columns([6, 1, 1], vertical_alignment="bottom")
    left.selectbox("Layer (type to search)", names, key="layer")
    prev.button("◀ previous", on_click=step_layer, args=(names, -1), use_container_width=True)
    nxt.button("next ▶", on_click=step_layer, args=(names, 1), use_container_width=True)
    name = st.session_state[CHOSEN] = st.session_state["layer"]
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
    cache.prefetch(opened, [names[(index + 1) % len(names)], names[index - 1]], threshold, page.round_to)

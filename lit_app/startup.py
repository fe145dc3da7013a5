"""What the page's first run needs, shared by the page (app.py) and by `lit view`, which computes the
first page into the caches before it prints the URL (so the browser's first visit only fetches it)."""
from __future__ import annotations

import argparse

from lit.significance import DEFAULT_THRESHOLD
from lit_app import cache, data

DEFAULT_UPLOAD_MB = 200


def app_args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="lit-viewer")
    parser.add_argument("model", nargs="?")
    parser.add_argument("--trust-pickle", action="store_true")
    parser.add_argument("--compare", default=None)
    parser.add_argument("--max-upload-mb", type=int, default=DEFAULT_UPLOAD_MB)
    parser.add_argument("--arch", default=None, help="JSON: spec, kwargs, plan, input_shape (from lit view --arch)")
    parser.add_argument("--input-shape", default=None, help="e.g. 1,3,224,224, for a model that records none")
    return parser.parse_known_args(argv)[0]


def open_from_args(args: argparse.Namespace) -> data.OpenedModel:
    """The model the command line names, or the bundled example (uploads are the page's own)."""
    if args.model:
        return cache.cached_path_model(args.model, data.open_path_key(args.model, args.trust_pickle),
                                       args.trust_pickle, args.arch, args.input_shape)
    return cache.cached_default_model()


def warm_first_page(argv: list[str]) -> None:
    """Compute what the first visit shows (the first layer's pictures at the default threshold, its cost
    line and channel group), and its two neighbours that "next" and "previous" open, into the caches the
    page reads. Any failure is left for the page to show."""
    try:
        opened = open_from_args(app_args(argv))
        layers = opened.loaded.layers()
        if not layers:
            return
        cache.layer_pngs(opened.key, layers[0].name, DEFAULT_THRESHOLD, opened)
        if opened.loaded.prunable:
            cache.cached_costs(opened.key, opened)
            cache.cached_channel_groups(opened.key, opened)
        for layer in dict.fromkeys([layers[1 % len(layers)].name, layers[-1].name]):  # once each, in order
            cache.layer_pngs(opened.key, layer, DEFAULT_THRESHOLD, opened)
    except Exception:  # noqa: BLE001 - the page reports what went wrong, in the page
        pass

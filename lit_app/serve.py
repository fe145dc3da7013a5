"""Serve the viewer in this process (what `lit view` runs): the heavy imports happen before the URL
is printed, and signals reach the server directly, so stopping `lit view` leaves no orphan."""
from __future__ import annotations

import contextlib
import logging
import os
import threading
import time
import urllib.request
from pathlib import Path

APP = Path(__file__).resolve().parent / "app.py"


def prepare_imports() -> None:
    """What the viewer's first script run would otherwise pay for: importing torch, matplotlib and the
    page's modules, and the first-call costs behind them (torch.fx tracing and the first convolution,
    the font cache of the first figure): a tiny model is traced and a tiny figure drawn."""
    import torch

    from lit.graph.channel_graph import build_channel_graph, trace_for_channels
    from lit_app import data, figures  # noqa: F401

    tiny = torch.nn.Sequential(torch.nn.Conv2d(2, 4, 3), torch.nn.BatchNorm2d(4), torch.nn.ReLU(), torch.nn.Conv2d(4, 2, 1))
    build_channel_graph(trace_for_channels(tiny.eval(), torch.zeros(1, 2, 8, 8)))
    figures.to_png(figures.usage_histogram(torch.rand(8).numpy(), 0.05, "channels", "F"))


def serve(app_args: list[str], host: str, port: int, max_upload_mb: int) -> None:
    """Import, compute the first page into the page's caches, start Streamlit's server, and print the URL
    once it answers; then serve until stopped. (The work is done before the browser can ask: on 2 cores,
    anything done while the browser loads the page slows that load, measured by bench/view_bench.py.)"""
    with _quiet_warm_up():
        prepare_imports()
        from lit_app.startup import warm_first_page

        warm_first_page(app_args)
    from streamlit import config
    from streamlit.web import bootstrap

    flags = {"server_port": port, "server_address": host, "server_headless": True,
             "browser_gatherUsageStats": False, "server_maxUploadSize": max_upload_mb,
             "global_developmentMode": False, "client_toolbarMode": "minimal",
             "logger_hideWelcomeMessage": True}  # LIT prints its own URL line, once the server answers
    os.environ["STREAMLIT_BROWSER_GATHER_USAGE_STATS"] = "false"
    config._main_script_path = str(APP)
    bootstrap.load_config_options(flag_options=flags)
    shown = f"[{host}]" if ":" in host else host
    announce = threading.Thread(target=_announce_when_up, args=(f"http://{shown}:{port}", _probe_url(host, port)),
                                daemon=True, name="lit-announce")
    announce.start()
    _quiet_start_line()
    bootstrap.run(str(APP), False, app_args, flags)


def _quiet_start_line() -> None:
    """Streamlit's server announces its own address at INFO ("Uvicorn server started on ...") before LIT prints
    the URL; LIT's line replaces it (as ``logger_hideWelcomeMessage`` hides the welcome): that one logger says only
    warnings and errors, every other is as Streamlit sets it."""
    import importlib

    name = "streamlit.web.server.starlette.starlette_server"
    try:
        importlib.import_module(name)
    except ImportError:  # another Streamlit server: nothing to quiet
        return
    logging.getLogger(name).setLevel(logging.WARNING)


# What LIT's own warm-up makes Streamlit say: its caches and session code run before the server exists, on
# purpose (the first page is ready when the URL is printed). Only these loggers, only then: nothing of the
# user's is hidden.
_WARM_UP_LOGGERS = ("streamlit.runtime.caching.cache_data_api", "streamlit.runtime.scriptrunner_utils.script_run_context",
                    "streamlit.runtime.caching.cache_resource_api", "streamlit.runtime.state.session_state_proxy")


@contextlib.contextmanager
def _quiet_warm_up():
    import importlib

    for name in _WARM_UP_LOGGERS:  # Streamlit sets each logger's level when its module makes it: make them first
        importlib.import_module(name)
    loggers = [logging.getLogger(name) for name in _WARM_UP_LOGGERS]
    levels = [logger.level for logger in loggers]
    for logger in loggers:
        logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        for logger, level in zip(loggers, levels):
            logger.setLevel(level)


def _probe_url(host: str, port: int) -> str:
    """Where this machine reaches the server: a wildcard bind answers on loopback."""
    local = {"0.0.0.0": "127.0.0.1", "::": "[::1]", "": "127.0.0.1"}.get(host)
    return f"http://{local or (f'[{host}]' if ':' in host else host)}:{port}/_stcore/health"


def _announce_when_up(url: str, health: str, timeout_s: float = 120.0) -> None:
    """Print the URL only once the server answers its health check, so a browser opened at once gets
    the page, not "connection refused"."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            with urllib.request.urlopen(health, timeout=1.0) as response:
                if response.status == 200:
                    break
        except OSError:
            pass
        time.sleep(0.02)
    print(f"LIT viewer: {url}  (Ctrl-C to stop)", flush=True)

"""Serve the viewer in this process (what `lit view` runs): the heavy imports happen before the URL
is printed, and signals reach the server directly, so stopping `lit view` leaves no orphan."""
from __future__ import annotations

import os
from pathlib import Path

APP = Path(__file__).resolve().parent / "app.py"


def prepare_imports() -> None:
    """What the viewer's first script run would otherwise pay for: importing torch, matplotlib and the
    page's modules, and the first-call costs behind them (torch.fx tracing and the first convolution,
    the font cache of the first figure): a tiny model is traced and a tiny figure drawn."""
    import torch

    from lit.graph import build_channel_graph, trace_for_channels
    from lit_app import data, figures  # noqa: F401

    tiny = torch.nn.Sequential(torch.nn.Conv2d(2, 4, 3), torch.nn.BatchNorm2d(4), torch.nn.ReLU(), torch.nn.Conv2d(4, 2, 1))
    build_channel_graph(trace_for_channels(tiny.eval(), torch.zeros(1, 2, 8, 8)))
    figures.to_png(figures.usage_histogram(torch.rand(8).numpy(), 0.05, "channels", "F"))


def serve(app_args: list[str], host: str, port: int, max_upload_mb: int) -> None:
    """Print the URL once everything is imported, then run Streamlit's server until stopped."""
    prepare_imports()
    from streamlit import config
    from streamlit.web import bootstrap

    flags = {"server_port": port, "server_address": host, "server_headless": True,
             "browser_gatherUsageStats": False, "server_maxUploadSize": max_upload_mb,
             "global_developmentMode": False, "client_toolbarMode": "minimal"}
    os.environ["STREAMLIT_BROWSER_GATHER_USAGE_STATS"] = "false"
    config._main_script_path = str(APP)
    bootstrap.load_config_options(flag_options=flags)
    shown = f"[{host}]" if ":" in host else host
    print(f"LIT viewer: http://{shown}:{port}  (Ctrl-C to stop)", flush=True)
    bootstrap.run(str(APP), False, app_args, flags)

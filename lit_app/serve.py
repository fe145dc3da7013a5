"""Serve the viewer in this process (what `lit view` runs): the heavy imports happen before the URL
is printed, and signals reach the server directly, so stopping `lit view` leaves no orphan."""
from __future__ import annotations

import os
from pathlib import Path

APP = Path(__file__).resolve().parent / "app.py"


def prepare_imports() -> None:
    """What the viewer's first script run would otherwise import (torch, matplotlib, the page's modules)."""
    import matplotlib.backends.backend_agg  # noqa: F401

    import lit.prune  # noqa: F401
    import lit_app.cache  # noqa: F401


def serve(app_args: list[str], host: str, port: int, max_upload_mb: int) -> None:
    """Print the URL once everything is imported, then run Streamlit's server until stopped; meanwhile
    a thread draws the first page into the caches the page script reads (``warm_start``)."""
    prepare_imports()
    import threading

    from streamlit import config
    from streamlit.web import bootstrap

    from lit.significance import DEFAULT_THRESHOLD
    from lit_app.cache import warm_start

    flags = {"server_port": port, "server_address": host, "server_headless": True,
             "browser_gatherUsageStats": False, "server_maxUploadSize": max_upload_mb,
             "global_developmentMode": False, "client_toolbarMode": "minimal"}
    os.environ["STREAMLIT_BROWSER_GATHER_USAGE_STATS"] = "false"
    config._main_script_path = str(APP)
    bootstrap.load_config_options(flag_options=flags)
    shown = f"[{host}]" if ":" in host else host
    print(f"LIT viewer: http://{shown}:{port}  (Ctrl-C to stop)", flush=True)
    threading.Thread(target=warm_start, args=(app_args, DEFAULT_THRESHOLD), daemon=True, name="lit-warm").start()
    bootstrap.run(str(APP), False, app_args, flags)

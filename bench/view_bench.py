"""Time from opening the viewer's URL to a settled page, in headless Chromium (Debian's chromium).

    python bench/view_bench.py

For the default SHG and for a single 2048x2048x3x3 layer (goal: under 2 s). "cold" is the
first visit after the server started (Python imports, model load, analysis, figures);
"warm" a new browser context afterwards (Streamlit's caches hold the results); "next
layer" is pressing next on a settled page, to a layer never drawn before: the time to
render one layer, which is what the 2 s goal is about.
"""
from __future__ import annotations

import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import torch
from playwright.sync_api import sync_playwright

from lit.checkpoint import save_model_checkpoint
from lit.models.hourglass import DEFAULT_INPUT_SHAPE, StackedHourglass

SETTLED = """() => document.querySelectorAll('[data-stale="true"]').length === 0
    && [...document.images].length >= 4 && [...document.images].every(i => i.complete && i.naturalWidth > 0)"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def serve(model: Path) -> tuple[subprocess.Popen, str]:
    port = free_port()
    process = subprocess.Popen([sys.executable, "-m", "lit", "view", str(model), "--port", str(port)],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}/"
    for _ in range(300):
        try:
            urllib.request.urlopen(url + "_stcore/health", timeout=1)
            return process, url
        except OSError:
            time.sleep(0.2)
    raise RuntimeError("viewer did not start")


def visit(browser, url: str, step: bool) -> tuple[float, float | None]:
    context = browser.new_context(viewport={"width": 1400, "height": 1400})
    page = context.new_page()
    t0 = time.perf_counter()
    page.goto(url)
    page.get_by_text("used channels → used filters").wait_for(timeout=120_000)
    page.wait_for_function(SETTLED, timeout=120_000)
    opened = time.perf_counter() - t0
    stepped = None
    if step:
        first = page.locator("h3").first.inner_text()
        t0 = time.perf_counter()
        page.get_by_role("button", name="next ▶").click()
        page.wait_for_function(f"() => document.querySelector('h3') && document.querySelector('h3').innerText !== {first!r}",
                               timeout=120_000)
        page.wait_for_function(SETTLED, timeout=120_000)
        stepped = time.perf_counter() - t0
    context.close()
    return opened, stepped


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        shg = Path(tmp) / "shg.pt"
        save_model_checkpoint(StackedHourglass(), shg, DEFAULT_INPUT_SHAPE)
        big = Path(tmp) / "big_layers.pt"
        big_layers = torch.nn.Sequential(torch.nn.Conv2d(2048, 2048, 3), torch.nn.Conv2d(2048, 2048, 3))
        torch.save(big_layers.state_dict(), big)
        rows = []
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path="/usr/bin/chromium",
                                        args=["--no-sandbox", "--disable-gpu", "--disable-background-networking"])
            for name, model in [("default SHG", shg), ("2048x2048x3x3 layers", big)]:
                process, url = serve(model)
                try:
                    cold, _ = visit(browser, url, step=False)
                    warm, next_layer = visit(browser, url, step=True)
                finally:
                    process.terminate()
                rows.append((name, cold, warm, next_layer))
            browser.close()
    print(f"{'model':24} {'cold open s':>12} {'warm open s':>12} {'next layer s':>13}")
    for name, cold, warm, next_layer in rows:
        print(f"{name:24} {cold:12.2f} {warm:12.2f} {next_layer:13.2f}")


if __name__ == "__main__":
    main()

"""Time from opening the viewer's URL to a settled page, in headless Chromium (Debian's chromium).

    python bench/view_bench.py
    python bench/view_bench.py --walk 3 [--dwell 5]   # every step on the bundled model (issue 38); --dwell: seconds
                                                      # a reader spends on each page before the next click

For the default SHG and for two 2048x2048x3x3 layers. "first visit" is from the moment
`lit view` prints its URL to a settled page (model load, analysis, figures; `lit view` has
done the heavy imports before printing, and draws the first page while the browser loads),
median of 5 fresh servers (goals: 2.5 s and 3 s); "from command" is the same visit timed
from starting `lit view`, what a user who opens the URL at once waits in all; "warm" a new
browser context afterwards (Streamlit's caches hold the results); "next layer" is pressing
next on that warm page, whose neighbours the page has prefetched (it starts drawing them a
second after a layer is shown; goal 1 s); "on demand" is pressing next at once on the first
visit's settled page, before any prefetch: the layer is drawn while you wait (median of 5).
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

from lit import EXAMPLE_MODEL
from lit.formats.checkpoint import save_model_checkpoint
from lit.models.hourglass import DEFAULT_INPUT_SHAPE, StackedHourglass

SETTLED = """() => document.querySelectorAll('[data-stale="true"]').length === 0
    && [...document.images].length >= 4 && [...document.images].every(i => i.complete && i.naturalWidth > 0)"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def serve(model: Path) -> tuple[subprocess.Popen, str, float, float]:
    """Start `lit view`; returns when it has printed its URL (and the moments it started and printed)."""
    port = free_port()
    started = time.perf_counter()
    process = subprocess.Popen([sys.executable, "-m", "lit", "view", str(model), "--port", str(port)],
                               stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    for line in process.stdout:
        if line.startswith("LIT viewer:"):
            return process, f"http://127.0.0.1:{port}/", started, time.perf_counter()
    raise RuntimeError("viewer did not start")


def wait_until_up(url: str) -> None:
    for _ in range(1200):
        try:
            urllib.request.urlopen(url + "_stcore/health", timeout=1)
            return
        except OSError:
            time.sleep(0.05)
    raise RuntimeError("viewer did not come up")


def press_next(page) -> float:
    first = page.locator("h3").first.inner_text()
    t0 = time.perf_counter()
    page.get_by_role("button", name="next ▶").click()
    page.wait_for_function(f"() => document.querySelector('h3') && document.querySelector('h3').innerText !== {first!r}",
                           timeout=120_000)
    page.wait_for_function(SETTLED, timeout=120_000)
    return time.perf_counter() - t0


def opened_page(browser, url: str):
    """A fresh browser context's page on ``url``, once the layer page has settled; (context, page)."""
    context = browser.new_context(viewport={"width": 1400, "height": 1400})
    page = context.new_page()
    page.goto(url)
    page.get_by_text("used channels → used filters").wait_for(timeout=120_000)
    page.wait_for_function(SETTLED, timeout=120_000)
    return context, page


def first_visit(browser, model: Path) -> tuple[float, float, float]:
    """(URL printed -> settled, command -> settled, next pressed at once -> settled: drawn on demand, before
    the page's prefetch has started)."""
    process, url, started, printed = serve(model)
    try:
        wait_until_up(url)
        context, page = opened_page(browser, url)
        now = time.perf_counter()
        on_demand = press_next(page)
        context.close()
        return now - printed, now - started, on_demand
    finally:
        process.terminate()
        process.wait(30)


def visit(browser, url: str, step: bool) -> tuple[float, float | None]:
    context = browser.new_context(viewport={"width": 1400, "height": 1400})
    page = context.new_page()
    t0 = time.perf_counter()
    page.goto(url)
    page.get_by_text("used channels → used filters").wait_for(timeout=120_000)
    page.wait_for_function(SETTLED, timeout=120_000)
    opened = time.perf_counter() - t0
    stepped = press_next(page) if step else None
    context.close()
    return opened, stepped


IDLE = """() => document.querySelectorAll('[data-stale="true"]').length === 0
    && [...document.images].every(i => i.complete) && !document.querySelector('[data-testid="stSpinner"]')"""


def _tab(page, name: str):
    return page.locator("[data-testid='stButtonGroup']").get_by_text(name, exact=True)


def walk(browser, model: Path, dwell: float = 0.0) -> list[tuple[str, float]]:
    """Each step a newcomer takes on ``model``, from the click to a settled page (the text the step shows
    visible, nothing stale, no spinner, every picture loaded), in one fresh server; ``dwell`` seconds on each
    settled page before the next click (a reader looking at it: the viewer's prefetch works meanwhile)."""
    process, url, _, printed = serve(model)
    steps: list[tuple[str, float]] = []

    def timed(name: str, action, shows) -> None:
        time.sleep(dwell)
        t0 = time.perf_counter()
        action()
        shows().wait_for(timeout=180_000)
        page.wait_for_function(IDLE, timeout=180_000)
        steps.append((name, time.perf_counter() - t0))

    try:
        wait_until_up(url)
        context, page = opened_page(browser, url)
        steps.append(("first visit (URL printed -> settled)", time.perf_counter() - printed))
        time.sleep(dwell)
        steps.append(("next layer", press_next(page)))
        timed("Overview", lambda: _tab(page, "Overview").click(), lambda: page.get_by_text("unused fraction per layer"))
        timed("measure ONNX Runtime time", lambda: page.get_by_role("button", name="Measure ONNX Runtime time per layer")
              .click(), lambda: page.get_by_text("ONNX Runtime time of this model"))
        timed("Prune preview", lambda: _tab(page, "Prune preview").click(), lambda: page.get_by_text("width profile:"))
        timed("Compare tab", lambda: _tab(page, "Compare").click(),
              lambda: page.get_by_role("button", name="Compare with the pruned preview"))
        timed("compare with the pruned preview", lambda: page.get_by_role(
            "button", name="Compare with the pruned preview").click(), lambda: page.get_by_text("pruned preview of"))
        timed("Report", lambda: _tab(page, "Report").click(), lambda: page.get_by_role("heading", name="Kept because"))
        timed("back to the Layer page", lambda: _tab(page, "Layer").click(),
              lambda: page.get_by_text("used channels → used filters"))
        context.close()
        return steps
    finally:
        process.terminate()
        process.wait(30)


def main_walk(walks: int, dwell: float) -> None:
    """``--walk N [--dwell S]``: every step of the viewer on the bundled model, N fresh servers; median and range."""
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path="/usr/bin/chromium",
                                    args=["--no-sandbox", "--disable-gpu", "--disable-background-networking"])
        runs = [walk(browser, EXAMPLE_MODEL, dwell) for _ in range(walks)]
        browser.close()
    print(f"| step (bundled model, {walks} fresh walks, {dwell:g} s on each page) | median s | range s |")
    print("|---|---|---|")
    for k, (name, _) in enumerate(runs[0]):
        times = sorted(run[k][1] for run in runs)
        print(f"| {name} | {times[len(times) // 2]:.2f} | {times[0]:.2f}-{times[-1]:.2f} |")


def main() -> None:
    if "--walk" in sys.argv:
        walks = int(sys.argv[sys.argv.index("--walk") + 1]) if len(sys.argv) > sys.argv.index("--walk") + 1 else 3
        dwell = float(sys.argv[sys.argv.index("--dwell") + 1]) if "--dwell" in sys.argv else 0.0
        return main_walk(walks, dwell)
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
            for name, model in [("bundled example", EXAMPLE_MODEL), ("default SHG", shg),
                                ("2048x2048x3x3 layers", big)]:
                visits = [first_visit(browser, model) for _ in range(5)]
                firsts = sorted(v[0] for v in visits)
                from_command = sorted(v[1] for v in visits)[2]
                on_demand = sorted(v[2] for v in visits)[2]
                process, url, _, _ = serve(model)
                try:
                    wait_until_up(url)
                    visit(browser, url, step=False)
                    warm, next_layer = visit(browser, url, step=True)
                finally:
                    process.terminate()
                rows.append((name, firsts[2], firsts[0], firsts[-1], from_command, warm, next_layer, on_demand))
            browser.close()
    print(f"{'model':24} {'first visit s (median of 5, range)':>36} {'from command s':>15} {'warm open s':>12} "
          f"{'next layer s':>13} {'on demand s':>12}")
    for name, median, low, high, from_command, warm, next_layer, on_demand in rows:
        print(f"{name:24} {median:18.2f} ({low:.2f}-{high:.2f}) {from_command:15.2f} {warm:12.2f} {next_layer:13.2f} "
              f"{on_demand:12.2f}")


if __name__ == "__main__":
    main()

"""The real thing: `lit view` serving the app, driven in headless Chromium through Playwright."""
import os
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from helpers import GRADED_LAYER, TESTS

pytestmark = pytest.mark.slow
CHROMIUM = "/usr/bin/chromium"
ARTIFACTS = Path(__file__).resolve().parent / "artifacts"
if not Path(CHROMIUM).exists():
    if os.environ.get("CI"):
        raise RuntimeError("CI needs Debian's chromium for the browser tests (.ci/run installs it)")
    pytest.skip("Debian's chromium is not installed (apt-get install chromium)", allow_module_level=True)

from playwright.sync_api import expect, sync_playwright  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Viewer:
    def __init__(self, *args):
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}/"
        self.process = subprocess.Popen([sys.executable, "-m", "lit", "view", *map(str, args), "--port", str(self.port)],
                                        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                        env={**os.environ, "PYTHONPATH": TESTS})
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(f"lit view exited: {self.process.stdout.read()}")
            try:
                urllib.request.urlopen(self.url + "_stcore/health", timeout=2)
                return
            except OSError:
                time.sleep(0.3)
        self.close()
        raise RuntimeError("lit view did not come up within 90 s")

    def close(self):
        self.process.terminate()
        try:
            self.process.wait(10)
        except subprocess.TimeoutExpired:
            self.process.kill()


@pytest.fixture(scope="module")
def browser():
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM,
                              args=["--no-sandbox", "--disable-gpu", "--disable-background-networking"])
        yield b
        b.close()


def settle(page, timeout=60_000):
    """Wait until Streamlit has finished re-running: it marks elements still being redrawn stale."""
    page.wait_for_function("() => document.querySelectorAll('[data-stale=\"true\"]').length === 0", timeout=timeout)


def header(page):
    return page.get_by_text("used channels → used filters")


def opened(page, viewer):
    """``page`` on the viewer, once the layer page's header shows."""
    page.goto(viewer.url)
    expect(header(page)).to_be_visible(timeout=90_000)
    return page


def test_pick_layer_and_move_threshold(browser, graded_ckpt):
    viewer = Viewer(graded_ckpt)
    try:
        page = opened(browser.new_page(viewport={"width": 1400, "height": 1400}), viewer)
        page.get_by_role("combobox").first.click()
        page.keyboard.type(GRADED_LAYER)
        page.keyboard.press("Enter")
        expect(page.get_by_role("heading", name=f"(A) {GRADED_LAYER}")).to_be_visible(timeout=60_000)
        expect(header(page)).to_contain_text("16/16 →", timeout=60_000)
        slider = page.get_by_role("slider").first
        slider.focus()
        for _ in range(25):  # 0.05 -> 0.30 in steps of 0.01
            page.keyboard.press("ArrowRight")
        expect(slider).to_have_value("0.3", timeout=30_000)
        expect(header(page)).to_contain_text("12/16 →", timeout=60_000)
        settle(page)
        images = page.locator("img")
        expect(images.first).to_be_visible(timeout=30_000)
        # decoding a picture can finish after the page settles on a loaded machine, and a late rerun replaces an
        # image whose old URL then reads as broken: wait until every image on the page has decoded, then look
        page.wait_for_function("() => document.images.length >= 4 && "
                               "[...document.images].every(i => i.complete && i.naturalWidth > 0)", timeout=60_000)
        widths = page.eval_on_selector_all("img", "images => images.map(i => i.complete ? i.naturalWidth : 0)")
        assert len(widths) >= 4 and min(widths) > 0, widths  # matrix, two histograms, weights: all decoded
        ARTIFACTS.mkdir(exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "viewer.png"))
    finally:
        viewer.close()


def test_the_url_answers_the_moment_it_is_printed():
    """A browser opened at once on the printed URL gets the page, not "connection refused"; and nothing LIT's own
    warm-up triggers is printed before it (issue 38): the URL is the first line."""
    port = free_port()
    process = subprocess.Popen([sys.executable, "-m", "lit", "view", "--port", str(port)], stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, text=True)
    try:
        lines = [process.stdout.readline() for _ in range(1)]
        while not lines[-1].startswith("LIT viewer:") and lines[-1] and len(lines) < 50:
            lines.append(process.stdout.readline())
        assert lines[-1].startswith(f"LIT viewer: http://127.0.0.1:{port}"), lines
        assert len(lines) == 1, lines  # no WARNING, and no second announcement of the address by Streamlit
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/_stcore/health", timeout=5) as response:
            assert response.status == 200  # asked once, at once: no retry
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=5) as response:
            assert response.status == 200 and b"<html" in response.read().lower()
    finally:
        process.terminate()
        process.wait(10)


def test_cli_refuses_a_broken_model_before_serving(tmp_path):
    broken = tmp_path / "broken.onnx"
    broken.write_bytes(b"garbage")
    result = subprocess.run([sys.executable, "-m", "lit", "view", str(broken), "--port", str(free_port())],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and "ONNX" in result.stderr and "LIT viewer" not in result.stdout


def test_two_sessions_do_not_share_state_and_uploads_are_limited(browser, graded_ckpt, tmp_path):
    import torch

    import zoo

    other = tmp_path / "unet.pt"
    torch.save(zoo.TinyUNet().state_dict(), other)  # a safe format: a plain state_dict
    too_big = tmp_path / "big.safetensors"
    too_big.write_bytes(b"\0" * (2 * 1024 * 1024 + 10))
    viewer = Viewer(graded_ckpt, "--max-upload-mb", "1")
    try:
        a = opened(browser.new_context().new_page(), viewer)
        b = opened(browser.new_context().new_page(), viewer)
        a.locator("input[type=file]").first.set_input_files(str(other))
        expect(a.get_by_text("upload: unet.pt")).to_be_visible(timeout=60_000)
        expect(a.get_by_role("heading", name="(A) enc1.0")).to_be_visible(timeout=60_000)
        slider = a.get_by_role("slider").first
        slider.focus()
        for _ in range(10):
            a.keyboard.press("ArrowRight")
        expect(slider).to_have_value("0.15", timeout=30_000)
        settle(a)
        b.reload()
        expect(header(b)).to_be_visible(timeout=90_000)
        expect(b.get_by_text("upload: unet.pt")).to_have_count(0)
        expect(b.get_by_text(str(graded_ckpt))).to_be_visible()
        expect(b.get_by_role("slider").first).to_have_value("0.05")
        b.locator("input[type=file]").first.set_input_files(str(too_big))
        expect(b.get_by_text("1.0MB or smaller", exact=False)).to_be_visible(timeout=30_000)
        expect(b.get_by_text(str(graded_ckpt))).to_be_visible()  # still showing its own model
    finally:
        viewer.close()


def test_stopping_lit_view_stops_the_server(graded_ckpt):
    viewer = Viewer(graded_ckpt)
    viewer.close()
    time.sleep(1)
    with pytest.raises(OSError):  # nothing left listening: no orphaned Streamlit server
        urllib.request.urlopen(viewer.url + "_stcore/health", timeout=2)


def view_tab(page, name: str):
    """One option of the view switch (a segmented control) at the top of the page."""
    return page.locator("[data-testid='stButtonGroup']").get_by_text(name, exact=True)


def has_columns(page, names: list[str]) -> None:
    """The page's table shows these column headers (the grid renders them for assistive technology)."""
    script = ("names => { const shown = [...document.querySelectorAll('[role=columnheader]')].map(c => c.innerText);"
              " return names.every(n => shown.includes(n)); }")
    page.wait_for_function(script, arg=names, timeout=60_000)


def test_each_view_in_the_browser(browser, graded_ckpt):
    """Overview chart, prune preview's pruning curve and width profile, compare with the preview, report; a
    screenshot of each tab goes to tests/artifacts/ (docs/viewer.md shows them)."""
    viewer = Viewer(graded_ckpt)
    ARTIFACTS.mkdir(exist_ok=True)

    def shot(name: str) -> None:
        settle(page)
        page.screenshot(path=str(ARTIFACTS / f"viewer_{name}.png"))

    try:
        page = opened(browser.new_page(viewport={"width": 1400, "height": 1400}), viewer)
        shot("layer")
        view_tab(page, "Overview").click()
        expect(page.get_by_text("unused fraction per layer")).to_be_visible(timeout=60_000)
        expect(page.get_by_text("where the MACs go, per layer")).to_be_visible(timeout=60_000)
        has_columns(page, ["MACs", "MACs %", "params %", "activation KB"])
        page.get_by_role("button", name="Measure ONNX Runtime time per layer").click()
        expect(page.get_by_text("ONNX Runtime time of this model")).to_be_visible(timeout=90_000)
        expect(page.get_by_text("where the MACs and the time go, per layer")).to_be_visible(timeout=60_000)
        has_columns(page, ["ORT ms", "ORT %"])
        shot("overview")
        view_tab(page, "Prune preview").click()
        expect(page.get_by_text("pruning curve:")).to_be_visible(timeout=90_000)
        expect(page.get_by_text("width profile:")).to_be_visible(timeout=60_000)
        settle(page)
        assert page.locator("img").count() >= 2
        shot("prune")
        view_tab(page, "Compare").click()
        page.get_by_role("button", name="Compare with the pruned preview").click()
        expect(page.get_by_text("pruned preview of")).to_be_visible(timeout=90_000)
        shot("compare")
        view_tab(page, "Report").click()
        expect(page.get_by_role("heading", name="Kept because")).to_be_visible(timeout=90_000)
        settle(page)
        assert page.locator("figure img").count() == 3  # the report's own pictures, inlined
        shot("report")
    finally:
        viewer.close()

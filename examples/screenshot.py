"""Make docs/viewer.png (and, with --views, docs/viewer_prune.png and docs/viewer_report.png): serve
`lit view` on the bundled model and photograph it in headless Chromium.

    python examples/screenshot.py [--layer NAME] [--out docs/viewer.png] [--views]
"""
from __future__ import annotations

import argparse
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

from playwright.sync_api import sync_playwright

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--model", type=Path, default=ROOT / "lit" / "data" / "example_shg.pt")
    parser.add_argument("--layer", default="hourglasses.0.low2.up1.0.conv2")
    parser.add_argument("--threshold-steps", type=int, default=0, help="arrow presses on the threshold slider")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "viewer.png")
    parser.add_argument("--views", action="store_true", help="also the Overview's cost, the prune preview, the report")
    args = parser.parse_args()
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = subprocess.Popen([sys.executable, "-m", "lit", "view", str(args.model), "--port", str(port)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}/"
    try:
        for _ in range(300):
            try:
                urllib.request.urlopen(url + "_stcore/health", timeout=1)
                break
            except OSError:
                time.sleep(0.2)
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path="/usr/bin/chromium",
                                        args=["--no-sandbox", "--disable-gpu", "--disable-background-networking"])
            page = browser.new_page(viewport={"width": 1500, "height": 1250})
            page.goto(url)
            page.get_by_text("used channels → used filters").wait_for(timeout=120_000)
            page.get_by_role("combobox").first.click()
            page.keyboard.type(args.layer)
            page.keyboard.press("Enter")
            page.get_by_role("heading", name=f"(A) {args.layer}").wait_for(timeout=60_000)
            for _ in range(args.threshold_steps):
                page.get_by_role("slider").first.press("ArrowRight")
            time.sleep(1.0)
            page.wait_for_function("() => document.querySelectorAll('[data-stale=\"true\"]').length === 0")
            args.out.parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(args.out))
            if args.views:
                page.locator("[data-testid='stButtonGroup']").get_by_text("Overview", exact=True).click()
                page.get_by_role("button", name="Measure ONNX Runtime time per layer").click()
                page.get_by_text("ONNX Runtime time of this model").wait_for(timeout=120_000)
                time.sleep(1.0)
                page.wait_for_function("() => document.querySelectorAll('[data-stale=\"true\"]').length === 0")
                page.screenshot(path=str(args.out.parent / "viewer_cost.png"))
                print(f"wrote {args.out.parent / 'viewer_cost.png'}")
                for view, out in (("Prune preview", "viewer_prune.png"), ("Report", "viewer_report.png")):
                    page.locator("[data-testid='stButtonGroup']").get_by_text(view, exact=True).click()
                    page.get_by_text("width profile" if view == "Prune preview" else "Kept because").first.wait_for(
                        timeout=120_000)
                    time.sleep(1.0)
                    page.wait_for_function("() => document.querySelectorAll('[data-stale=\"true\"]').length === 0")
                    page.screenshot(path=str(args.out.parent / out), full_page=view == "Prune preview")
                    print(f"wrote {args.out.parent / out}")
            browser.close()
    finally:
        server.terminate()
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

"""CI: the wheel, installed in a fresh virtual environment (not editable), works on its own:
`lit --version`, the main job on the bundled model, and `lit view` to a settled page in Chromium.
Run by .ci/run with the dev environment's python (it drives the browser with playwright)."""
from __future__ import annotations

import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def run(*command, cwd=None) -> str:
    result = subprocess.run([str(c) for c in command], capture_output=True, text=True, cwd=cwd, timeout=900)
    if result.returncode != 0:
        sys.exit(f"wheel smoke: {' '.join(map(str, command))} failed:\n{result.stdout}\n{result.stderr}")
    return result.stdout


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        run(sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", tmp / "dist", ROOT)
        wheel = next((tmp / "dist").glob("layer_inspection_tool-*.whl"))
        run(sys.executable, "-m", "venv", tmp / "venv")
        pip, lit = tmp / "venv" / "bin" / "pip", tmp / "venv" / "bin" / "lit"
        run(pip, "install", "-q", "--disable-pip-version-check", "torch==2.13.0", wheel)
        print(run(lit, "--version", cwd=tmp).strip())
        bundled = run(tmp / "venv" / "bin" / "python", "-c", "import lit; print(lit.EXAMPLE_MODEL)", cwd=tmp).strip()
        assert "site-packages" in bundled, bundled  # the installed copy, not this checkout
        print(run(lit, "prune", bundled, "-o", tmp / "slim.pt", cwd=tmp).strip().splitlines()[-1])
        view_settles(lit, tmp)
    print("wheel smoke: passed")


def view_settles(lit: Path, cwd: Path) -> None:
    from playwright.sync_api import expect, sync_playwright

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = subprocess.Popen([str(lit), "view", "--port", str(port)], cwd=cwd, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    try:
        url, deadline = f"http://127.0.0.1:{port}/", time.monotonic() + 120
        while True:
            try:
                urllib.request.urlopen(url + "_stcore/health", timeout=2)
                break
            except OSError:
                if time.monotonic() > deadline or server.poll() is not None:
                    sys.exit("wheel smoke: lit view did not come up")
                time.sleep(0.5)
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path="/usr/bin/chromium",
                                        args=["--no-sandbox", "--disable-gpu", "--disable-background-networking"])
            page = browser.new_page()
            page.goto(url)
            expect(page.get_by_text("used channels → used filters")).to_be_visible(timeout=120_000)
            browser.close()
        print("lit view: the bundled model's layer page settled")
    finally:
        server.terminate()
        server.wait(20)


if __name__ == "__main__":
    main()

"""The demo in a real browser: ``mono3r demo`` is started on a free local port, Playwright drives
Debian's ``chromium`` through it with the committed example photos, and the page must show the
summary, the downloads and the 3D canvas.

    python bench/demo_check.py [--chromium PATH] [--out DIR]

Needs ``pip install 'mono3r[demo]' playwright`` (no browser download: it uses the system one).
Prints one line per check and exits 1 if one fails.
"""

from __future__ import annotations

import argparse
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(url: str, seconds: float) -> None:
    end = time.time() + seconds
    while time.time() < end:
        try:
            with urllib.request.urlopen(url, timeout=2):
                return
        except OSError:
            time.sleep(0.5)
    raise TimeoutError(f"{url} did not answer within {seconds:.0f} s")


def main() -> int:
    from playwright.sync_api import sync_playwright

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--chromium", default=shutil.which("chromium") or "chromium", help="browser binary")
    p.add_argument("--out", help="keep the screenshot here (default: a temporary folder)")
    a = p.parse_args()
    out = Path(a.out or tempfile.mkdtemp(prefix="demo_check_"))
    out.mkdir(parents=True, exist_ok=True)
    photos = sorted(str(f) for f in (REPO / "examples" / "room").glob("*.png"))
    port = free_port()
    url = f"http://127.0.0.1:{port}/"
    server = subprocess.Popen(
        [sys.executable, "-m", "mono3r.cli", "demo", "--port", str(port), "--no-browser"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    checks = []
    try:
        wait_for(url, 120)
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=a.chromium, args=["--no-sandbox"])
            page = browser.new_page(viewport={"width": 1280, "height": 1000})
            page.goto(url)
            page.locator("input[type=file]").first.set_input_files(photos)
            page.wait_for_timeout(2000)
            t0 = time.time()
            page.locator("#reconstruct").click()
            page.locator("#summary").get_by_text("views").wait_for(timeout=300_000)
            dt = time.time() - t0
            page.wait_for_timeout(3000)
            page.screenshot(path=str(out / "demo.png"), full_page=True)
            summary = page.locator("#summary").inner_text()
            links = page.locator("#downloads a").count()
            canvas = page.locator("#result3d canvas").count()
            browser.close()
        checks = [
            ("the summary appears", f"{len(photos)} views" in summary, f"{summary.strip()[:90]!r} after {dt:.0f} s"),
            ("five downloads are offered", links >= 5, f"{links} download links"),
            ("the 3D result is drawn", canvas >= 1, f"{canvas} canvas in the 3D panel"),
        ]
    finally:
        server.terminate()
        server.wait(timeout=30)
    for name, ok, detail in checks:
        print(f"{'PASS' if ok else 'FAIL'}  {name}: {detail}")
    print(f"screenshot in {out}")
    return 0 if checks and all(ok for _, ok, _ in checks) else 1


if __name__ == "__main__":
    sys.exit(main())

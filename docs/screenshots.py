"""Screenshots of the guided demo for docs/DASHBOARD.md, in Debian's Chromium (headless, no network).

    python docs/screenshots.py [ENV_ID ...]      # default: the three bundled envs

Starts `streamlit run dashboard/app.py` on a free local port, opens the guided demo by deep link
(`/guided?env=...&dataset=training&metric=v_goal`), waits for the headline and the video, and
writes docs/screenshots/guided_<env>.png (1400 px wide, scaled to 3/4 and reduced to 128 colours
to stay small in git).
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "docs" / "screenshots"
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
        "--disable-component-update", "--disable-sync",
        "--host-resolver-rules=MAP * ~NOTFOUND , EXCLUDE 127.0.0.1, EXCLUDE localhost",
        "--autoplay-policy=no-user-gesture-required"]
ENVS = ["Acrobot-v1", "LunarLander-v3", "LunarLanderContinuous-v3"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def shrink(path: Path) -> None:
    from PIL import Image

    im = Image.open(path).convert("RGB")
    im = im.resize((im.width * 3 // 4, im.height * 3 // 4), Image.LANCZOS)
    im.quantize(colors=128, method=Image.Quantize.MEDIANCUT).save(path, optimize=True)


def main() -> int:
    from playwright.sync_api import expect, sync_playwright

    envs = sys.argv[1:] or ENVS
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "streamlit", "run", str(ROOT / "dashboard" / "app.py"),
                             "--server.headless", "true", "--server.address", "127.0.0.1", "--server.port", str(port),
                             "--browser.gatherUsageStats", "false", "--server.fileWatcherType", "none"],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            try:
                if urllib.request.urlopen(f"http://127.0.0.1:{port}/_stcore/health", timeout=2).read() == b"ok":
                    break
            except OSError:
                time.sleep(0.2)  # polling the health endpoint
        OUT.mkdir(parents=True, exist_ok=True)
        with sync_playwright() as p:
            browser = p.chromium.launch_persistent_context(tempfile.mkdtemp(), executable_path="/usr/bin/chromium",
                                                           headless=True, args=ARGS, viewport={"width": 1400, "height": 2200})
            for env_id in envs:
                page = browser.new_page()
                page.goto(f"http://127.0.0.1:{port}/guided?env={env_id}&dataset=training&metric=v_goal")
                expect(page.get_by_text("In one line").first).to_be_visible(timeout=300_000)
                expect(page.get_by_test_id("stStatusWidget")).to_have_count(0, timeout=300_000)
                expect(page.locator("video")).to_be_visible(timeout=300_000)
                page.wait_for_function("document.querySelector('video').currentTime > 2", timeout=60_000)
                path = OUT / f"guided_{env_id}.png"
                page.screenshot(path=str(path))
                page.close()
                shrink(path)
                print(f"wrote {path.relative_to(ROOT)} ({os.path.getsize(path) // 1024} KB)", flush=True)
            browser.close()
    finally:
        proc.kill()
    return 0


if __name__ == "__main__":
    sys.exit(main())

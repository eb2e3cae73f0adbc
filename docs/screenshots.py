"""Screenshots of the guided demo for docs/DASHBOARD.md, in Debian's Chromium (headless, no network).

    python docs/screenshots.py [ENV_ID ...]      # default: the three bundled envs
    python docs/screenshots.py --bring-your-own  # Bring your own, a zipped Minari dataset uploaded
    python docs/screenshots.py --training        # Across training, a moment replayed by checkpoints
    python docs/screenshots.py --versus          # Counterfactuals, a training checkpoint beside the agent

Starts `streamlit run dashboard/app.py` on a free local port, opens the guided demo by deep link
(`/guided?env=...&dataset=training&metric=v_goal`), waits for the headline and the video, and
writes docs/screenshots/guided_<env>.png: the first screen a presenter's 1280x720 window shows, reduced
to 128 colours to stay small in git. ``--bring-your-own`` exports the bundled LunarLander-v3 frozen dataset as a
Minari dataset (one episode's seed left out), uploads it zipped on Bring your own and writes
docs/screenshots/bring_your_own.png (needs `pip install 'xrl[minari]'`).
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


def shrink(path: Path, scale: bool = True) -> None:
    from PIL import Image

    im = Image.open(path).convert("RGB")
    if scale:
        im = im.resize((im.width * 3 // 4, im.height * 3 // 4), Image.LANCZOS)
    im.quantize(colors=128, method=Image.Quantize.MEDIANCUT).save(path, optimize=True)


def minari_zip(folder: Path) -> Path:
    """The bundled LunarLander-v3 frozen dataset as a zipped Minari dataset, episode 3 without its seed."""
    import zipfile
    from dataclasses import replace

    sys.path.insert(0, str(ROOT))
    from xrl_core.data.assets import bundled
    from xrl_core.data.dataset import Dataset, load_dataset
    from xrl_core.data.minari_io import export_minari

    ds = load_dataset(bundled("LunarLander-v3").dataset("frozen"))
    trajs = list(ds.trajectories)
    trajs[3] = replace(trajs[3], seed=None)
    out = export_minari(Dataset(ds.env_id, trajs, kind=ds.kind, agent_sha256=ds.agent_sha256), folder / "frozen-v0",
                        dataset_id="xrl/LunarLander-v3/frozen-v0")
    path = folder / "lander-frozen-minari.zip"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        for f in sorted(out.rglob("*")):
            if f.is_file():
                zf.write(f, f"frozen-v0/{f.relative_to(out).as_posix()}")
    return path


def shoot_bring_your_own(browser, port: int, expect) -> None:
    page = browser.new_page()
    page.set_viewport_size({"width": 1400, "height": 1000})
    page.goto(f"http://127.0.0.1:{port}/bring_your_own?env=LunarLander-v3")
    expect(page.get_by_text("Environment of your agent and data").first).to_be_visible(timeout=300_000)
    expect(page.get_by_test_id("stStatusWidget")).to_have_count(0, timeout=300_000)
    page.get_by_role("tab", name="Upload a dataset").click()
    page.locator("input[type=file]").last.set_input_files(str(minari_zip(Path(tempfile.mkdtemp()))))
    expect(page.get_by_text("no reset seed")).to_be_visible(timeout=300_000)
    expect(page.get_by_test_id("stStatusWidget")).to_have_count(0, timeout=300_000)
    path = OUT / "bring_your_own.png"
    page.screenshot(path=str(path))
    page.close()
    shrink(path)
    print(f"wrote {path.relative_to(ROOT)} ({os.path.getsize(path) // 1024} KB)", flush=True)


def shoot_training(browser, port: int, expect) -> None:
    """The "Across training" page on the bundled LunarLander-v3 data, its moment replayed (1280 px wide)."""
    page = browser.new_page()
    page.set_viewport_size({"width": 1280, "height": 1400})
    page.goto(f"http://127.0.0.1:{port}/training?env=LunarLander-v3&dataset=training&metric=v_goal")
    expect(page.get_by_text("Each point is a recorded episode").first).to_be_visible(timeout=300_000)
    expect(page.get_by_test_id("stStatusWidget")).to_have_count(0, timeout=300_000)
    page.get_by_role("button", name="Replay this moment with these checkpoints").click()
    expect(page.get_by_text("over training").first).to_be_visible(timeout=300_000)
    expect(page.get_by_test_id("stStatusWidget")).to_have_count(0, timeout=300_000)
    page.wait_for_function("document.querySelector('video') && document.querySelector('video').currentTime > 2",
                           timeout=60_000)
    path = OUT / "across_training.png"
    page.screenshot(path=str(path))
    page.close()
    shrink(path, scale=False)
    print(f"wrote {path.relative_to(ROOT)} ({os.path.getsize(path) // 1024} KB)", flush=True)


def shoot_versus(browser, port: int, expect) -> None:
    """The Counterfactuals page's "Compare with another agent" on the bundled LunarLander-v3 data: the first
    training checkpoint beside the final agent from the default critical state (1280 px wide)."""
    page = browser.new_page()
    page.set_viewport_size({"width": 1280, "height": 1100})
    page.goto(f"http://127.0.0.1:{port}/counterfactuals?env=LunarLander-v3&dataset=training&metric=v_goal")
    expect(page.get_by_text("Compare with another agent").first).to_be_visible(timeout=300_000)
    expect(page.get_by_test_id("stStatusWidget")).to_have_count(0, timeout=300_000)
    page.locator("summary").filter(has_text="Compare with another agent").click()
    page.get_by_role("button", name="Play both from step").click(timeout=120_000)
    expect(page.get_by_text("First panel: the original episode; then this agent").first).to_be_visible(timeout=600_000)
    expect(page.get_by_test_id("stStatusWidget")).to_have_count(0, timeout=300_000)
    video = page.locator("video").last
    video.scroll_into_view_if_needed()
    page.wait_for_function("[...document.querySelectorAll('video')].some(v => v.currentTime > 2)", timeout=120_000)
    page.get_by_text("The other agent").first.evaluate("e => e.scrollIntoView({block: 'start'})")
    page.wait_for_timeout(500)
    path = OUT / "compare_agents.png"
    page.screenshot(path=str(path))
    page.close()
    shrink(path, scale=False)
    print(f"wrote {path.relative_to(ROOT)} ({os.path.getsize(path) // 1024} KB)", flush=True)


def main() -> int:
    from playwright.sync_api import expect, sync_playwright

    byo = "--bring-your-own" in sys.argv[1:]
    training = "--training" in sys.argv[1:]
    versus = "--versus" in sys.argv[1:]
    envs = [a for a in sys.argv[1:] if a not in ("--bring-your-own", "--training", "--versus")] or (
        [] if byo or training or versus else ENVS)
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
                                                           headless=True, args=ARGS, viewport={"width": 1280, "height": 720})
            for env_id in envs:
                page = browser.new_page()
                page.goto(f"http://127.0.0.1:{port}/guided?env={env_id}&dataset=training&metric=v_goal")
                expect(page.get_by_text("At its most decisive moment").first).to_be_visible(timeout=300_000)
                expect(page.get_by_test_id("stStatusWidget")).to_have_count(0, timeout=300_000)
                expect(page.locator("video")).to_be_visible(timeout=300_000)
                page.wait_for_function("document.querySelector('video').currentTime > 2", timeout=60_000)
                path = OUT / f"guided_{env_id}.png"
                page.screenshot(path=str(path))
                page.close()
                shrink(path, scale=False)
                print(f"wrote {path.relative_to(ROOT)} ({os.path.getsize(path) // 1024} KB)", flush=True)
            if byo:
                shoot_bring_your_own(browser, port, expect)
            if training:
                shoot_training(browser, port, expect)
            if versus:
                shoot_versus(browser, port, expect)
            browser.close()
    finally:
        proc.kill()
    return 0


if __name__ == "__main__":
    sys.exit(main())

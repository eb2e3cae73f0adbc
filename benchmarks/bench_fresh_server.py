"""Fresh-server timings of the dashboard, as a presenter meets them (issue 26).

    python benchmarks/bench_fresh_server.py [--repeats N] [--pages trajectory,compare] [--no-guided]
                                            [--compare-assets DIR]

For each bundled env: a new `streamlit run dashboard/app.py` with an empty XRL_CACHE_DIR, then the
guided demo opened by its URL in a fresh Chromium page (1280x720, the browser's default autoplay
policy): seconds from the request until its video plays (currentTime > 0.5 s). Then, on another
fresh server per page, the first view of every other page: seconds until its run has finished
(Streamlit's running indicator gone). Writes benchmarks/out/fresh_server.json and prints a table.
``--compare-assets DIR`` measures each page on a server with ``XRL_ASSETS=DIR`` too (another assets folder,
say a copy without ``episode_inputs/``), interleaved with the bundled one, fresh server by fresh server, so
a busy machine's load falls on both alike. Needs Debian's chromium and the playwright package (the test extra). Times are the machine's: run it
on a quiet machine and say so when quoting.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "benchmarks" / "out" / "fresh_server.json"
ENVS = ["Acrobot-v1", "LunarLander-v3", "LunarLanderContinuous-v3"]
# The other pages, by URL path, and a text each shows once drawn.
PAGES = {"": "The paper's pick", "compare": "Metric comparison", "ranking": "Ranked trajectories",
         "trajectory": "One trajectory", "counterfactuals": "Counterfactuals", "fidelity": "Can I trust this metric?",
         "bring_your_own": "Bring your own", "downloads": "Downloads"}
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
        "--disable-component-update", "--disable-sync",
        "--host-resolver-rules=MAP * ~NOTFOUND , EXCLUDE 127.0.0.1, EXCLUDE localhost"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def fresh_server(assets: str | None = None):
    """A new server on a new empty cache (and ``XRL_ASSETS=assets`` if given); its URL once healthy."""
    port = free_port()
    env = dict(os.environ, XRL_CACHE_DIR=tempfile.mkdtemp(prefix="xrl-bench-cache-"), SDL_VIDEODRIVER="dummy")
    if assets:
        env["XRL_ASSETS"] = assets
    proc = subprocess.Popen([sys.executable, "-m", "streamlit", "run", "dashboard/app.py", "--server.headless", "true",
                             "--server.address", "127.0.0.1", "--server.port", str(port),
                             "--browser.gatherUsageStats", "false", "--server.fileWatcherType", "none"],
                            cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        url = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            try:
                if urllib.request.urlopen(url + "/_stcore/health", timeout=2).read() == b"ok":
                    break
            except OSError:
                time.sleep(0.1)  # polling the health endpoint
        yield url
    finally:
        proc.terminate()
        proc.wait(timeout=15)


def guided_seconds(browser, url: str, env_id: str, expect) -> float:
    page = browser.new_page()
    started = time.perf_counter()
    page.goto(f"{url}/guided?env={env_id}&dataset=training&metric=v_goal")
    page.wait_for_function("() => { const v = document.querySelector('video'); return v && v.currentTime > 0.5; }",
                           timeout=300_000)
    seconds = time.perf_counter() - started
    page.close()
    return seconds


def page_seconds(browser, url: str, path: str, text: str, expect) -> float:
    page = browser.new_page()
    started = time.perf_counter()
    page.goto(f"{url}/{path}")
    expect(page.get_by_text(text).first).to_be_visible(timeout=300_000)
    expect(page.get_by_test_id("stStatusWidget")).to_have_count(0, timeout=300_000)
    seconds = time.perf_counter() - started
    page.close()
    return seconds


def main() -> int:
    from playwright.sync_api import expect, sync_playwright

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=1, help="fresh servers per measurement (default 1)")
    p.add_argument("--pages", help="only these pages, comma-separated (overview, compare, ranking, ...)")
    p.add_argument("--no-guided", action="store_true", help="skip the guided demo's video timings")
    p.add_argument("--compare-assets", help="also measure each page with XRL_ASSETS=this folder, interleaved")
    args = p.parse_args()
    pages = {k: v for k, v in PAGES.items() if not args.pages or (k or "overview") in args.pages.split(",")}
    out: dict = {"load_average_before": list(os.getloadavg()), "cpus": os.cpu_count(), "guided_s": {}, "pages_s": {},
                 "compare_assets": args.compare_assets, "pages_compare_s": {}}
    with sync_playwright() as pw:
        browser = pw.chromium.launch_persistent_context(tempfile.mkdtemp(), executable_path="/usr/bin/chromium",
                                                        headless=True, args=ARGS,
                                                        viewport={"width": 1280, "height": 720})
        for env_id in ENVS if not args.no_guided else []:
            for _ in range(args.repeats):
                with fresh_server() as url:
                    out["guided_s"].setdefault(env_id, []).append(round(guided_seconds(browser, url, env_id, expect), 2))
            print(f"guided demo, {env_id}: {out['guided_s'][env_id]} s", flush=True)
        for path, text in pages.items():
            name = path or "overview"
            for _ in range(args.repeats):
                with fresh_server() as url:
                    out["pages_s"].setdefault(name, []).append(round(page_seconds(browser, url, path, text, expect), 2))
                if args.compare_assets:
                    with fresh_server(args.compare_assets) as url:
                        out["pages_compare_s"].setdefault(name, []).append(
                            round(page_seconds(browser, url, path, text, expect), 2))
            print(f"first view of {name}: {out['pages_s'][name]} s"
                  + (f"; with {args.compare_assets}: {out['pages_compare_s'][name]} s" if args.compare_assets else ""),
                  flush=True)
        browser.close()
    out["load_average_after"] = list(os.getloadavg())
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(out, indent=1))
    print(f"wrote {OUT.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

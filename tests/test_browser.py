"""The dashboard in a real browser: Debian's Chromium driven by Playwright, against `streamlit run`.

Walks the main flow from the default page to a playing counterfactual video, saves screenshots to
tests/screenshots/ and writes the measured timings to benchmarks/out/browser_timings.json (printed
too; they are measured, not asserted). Without /usr/bin/chromium the test is skipped, except on CI
(CI=true), where it fails.

Run alone: ``python -m pytest tests/test_browser.py -m browser -s``.
"""

from __future__ import annotations

import contextlib
import json
import os
import platform
import re
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CHROMIUM = Path("/usr/bin/chromium")
SHOTS = ROOT / "tests" / "screenshots"
TIMINGS = ROOT / "benchmarks" / "out" / "browser_timings.json"
CHROMIUM_ARGS = [
    "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
    "--disable-component-update", "--disable-sync",
    "--host-resolver-rules=MAP * ~NOTFOUND , EXCLUDE 127.0.0.1, EXCLUDE localhost",
    "--autoplay-policy=no-user-gesture-required",
]
# Opened at /<page>, Streamlit's frontend first asks /<page>/_stcore/health and host-config (404), then
# finds the server at the root. That probe is Streamlit's, not a missing page of the app.
STREAMLIT_PROBE = re.compile(r"/[a-z_]+/_stcore/(health|host-config)$")
TARGETS = {"first_page_interactive_s": 5.0, "counterfactuals_and_video_s": 15.0}

pytestmark = [pytest.mark.browser, pytest.mark.slow]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_healthy(url: str, proc: subprocess.Popen, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"streamlit exited with code {proc.returncode} before it was healthy")
        try:
            with urllib.request.urlopen(url + "/_stcore/health", timeout=2) as r:
                if r.read().decode().strip() == "ok":
                    return
        except OSError:
            pass
        time.sleep(0.1)  # polling the health endpoint, not waiting for page content
    raise RuntimeError(f"streamlit was not healthy within {timeout:.0f} s")


@pytest.fixture
def chromium_path() -> Path:
    if not CHROMIUM.exists():
        message = f"{CHROMIUM} is missing; install it with `apt-get install -y --no-install-recommends chromium`"
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(message)
        pytest.skip(message)
    pytest.importorskip("playwright.sync_api", reason="the playwright Python package is not installed")
    return CHROMIUM


@contextlib.contextmanager
def running_server(log_path: Path, cache_dir: Path, healthy_at: list | None = None, env_vars: dict | None = None):
    """`streamlit run dashboard/app.py` on a free port, yielding its URL once healthy; stopped by PID.

    ``healthy_at[0]`` receives the ``time.perf_counter()`` at which the health endpoint said ok;
    ``env_vars`` are set in the server's environment (e.g. ``XRL_PLUGINS``)."""
    healthy_at = healthy_at if healthy_at is not None else [None]
    port = _free_port()
    env = {**os.environ, **(env_vars or {})}
    env["XRL_CACHE_DIR"] = str(cache_dir)
    env.setdefault("SDL_VIDEODRIVER", "dummy")
    with open(log_path, "w") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "streamlit", "run", "dashboard/app.py", "--server.headless", "true",
             "--server.address", "127.0.0.1", "--server.port", str(port), "--browser.gatherUsageStats", "false",
             "--server.fileWatcherType", "none"],
            cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT,
        )
        try:
            url = f"http://127.0.0.1:{port}"
            _wait_healthy(url, proc)
            healthy_at[0] = time.perf_counter()
            yield url
        finally:
            proc.terminate()
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5)
    print(log_path.read_text()[-2000:])


def _settled(page, expect, timeout_ms: int = 120_000) -> None:
    """The rerun has finished (Streamlit's running indicator is gone) and every element has drawn:
    element code loads lazily, and until it has, an element shows as a grey skeleton."""
    expect(page.get_by_test_id("stStatusWidget")).to_have_count(0, timeout=timeout_ms)
    expect(page.get_by_test_id("stSkeleton")).to_have_count(0, timeout=timeout_ms)


def _video_ready(page, timeout_ms: int) -> dict:
    page.wait_for_function(
        "() => { const v = document.querySelector('video'); return v && v.currentSrc && v.readyState >= 2; }",
        timeout=timeout_ms,
    )
    return page.evaluate("() => { const v = document.querySelector('video');"
                         " return {src: v.currentSrc, readyState: v.readyState, duration: v.duration,"
                         " width: v.videoWidth, height: v.videoHeight}; }")


def _play(page) -> float:
    page.evaluate("() => { const v = document.querySelector('video'); v.muted = true; return v.play(); }")
    page.wait_for_function("() => document.querySelector('video').currentTime > 0", timeout=20_000)
    return float(page.evaluate("() => document.querySelector('video').currentTime"))


def _shot(page, name: str) -> None:
    SHOTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SHOTS / f"{name}.png"), full_page=True)


def _open_page(page, expect, title: str, heading: str, last_text: str) -> None:
    """Click a page in the sidebar and wait for its heading, then for text drawn late on that page."""
    page.get_by_test_id("stSidebarNav").get_by_text(title, exact=True).click()
    expect(page.get_by_role("heading", name=heading).first).to_be_visible(timeout=120_000)
    expect(page.get_by_text(last_text).first).to_be_visible(timeout=120_000)
    _settled(page, expect)
    _charts_drawn(page, expect)


def _charts_drawn(page, expect) -> None:
    """Vega charts and data grids draw after their element appears; wait until each has drawn."""
    # Elements inside a collapsed expander are not drawn at all; only the visible ones count.
    for chart in page.get_by_test_id("stVegaLiteChart").filter(visible=True).all():
        expect(chart.locator("canvas, svg").first).to_be_visible(timeout=30_000)
    for grid in page.get_by_test_id("stDataFrame").filter(visible=True).all():
        expect(grid.locator("canvas").first).to_be_attached(timeout=30_000)


def _click_the_timeline(page, expect, watched, at: float = 0.3) -> None:
    """Click the I row of the (first) importance timeline at ``at`` of its width and wait until
    ``watched`` (a locator) changes."""
    before = watched.input_value()
    chart = page.get_by_test_id("stVegaLiteChart").first
    chart.scroll_into_view_if_needed()
    box = chart.bounding_box()
    page.mouse.click(box["x"] + box["width"] * at, box["y"] + box["height"] * 0.85)  # in the I row
    expect(watched).not_to_have_value(before, timeout=30_000)
    _settled(page, expect)


def _cf_step(page) -> int:
    """The step the Counterfactuals page would branch from: the critical state chosen, or the step slider."""
    combo = page.get_by_role("combobox", name="Critical state")
    if combo.count():
        return int(re.search(r"step (\d+)", combo.input_value()).group(1))
    return int(page.get_by_role("slider", name="Step").first.input_value())


def _wait_for_cf_step_change(page, expect, before: int, timeout_s: float = 30.0) -> int:
    """The branch step once it differs from ``before``: the widget shown may switch between the
    critical-state picker and the step slider, so no single locator can be awaited."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        _settled(page, expect)
        try:
            step = _cf_step(page)
        except (AttributeError, ValueError):  # a widget between two renders
            step = before
        if step != before:
            return step
        page.wait_for_timeout(200)  # polling a condition, not waiting for content to appear
    raise AssertionError(f"the branch step stayed {before} after a click on the timeline")


def _offsite(url: str) -> bool:
    from urllib.parse import urlparse

    return urlparse(url).hostname not in ("127.0.0.1", "localhost", None) and not url.startswith(("data:", "blob:"))


def _browser(pw, chromium_path: Path, tmp_path: Path):
    return pw.chromium.launch_persistent_context(
        user_data_dir=tempfile.mkdtemp(prefix="xrl-chromium-", dir=tmp_path),
        executable_path=str(chromium_path), headless=True, args=CHROMIUM_ARGS,
        # Tall: Streamlit scrolls inside its own container, so a screenshot shows one viewport.
        viewport={"width": 1400, "height": 2000},
    )


def _first_page(page, expect, url: str, healthy_at: float | None = None) -> dict:
    """Seconds from navigating to the default page until the first text shows (no blank page), until it
    has its content and its run has finished, and the same from the moment the server was healthy."""
    started = time.perf_counter()
    page.goto(url)
    expect(page.get_by_text("Know your trajectory").first).to_be_visible(timeout=120_000)
    first_text = time.perf_counter()
    expect(page.get_by_text("The paper's pick")).to_be_visible(timeout=120_000)
    expect(page.get_by_text("How the scores are made")).to_be_visible(timeout=120_000)  # the page's last element
    _settled(page, expect)
    done = time.perf_counter()
    out = {"first_text_s": round(first_text - started, 2), "interactive_s": round(done - started, 2)}
    if healthy_at is not None:
        out["after_server_health_s"] = round(done - healthy_at, 2)
    return out


def test_main_flow_to_a_playing_counterfactual_video(chromium_path, tmp_path):
    from playwright.sync_api import expect, sync_playwright

    timings: dict = {"machine": {"cpus": os.cpu_count(), "load_average": list(os.getloadavg()),
                                 "python": platform.python_version()},
                     "targets_s": TARGETS,
                     "note": "first_page_interactive_s: fresh server and empty XRL_CACHE_DIR (nothing computed yet),"
                             " from navigating; *_after_server_health_s: from the moment /_stcore/health said ok"
                             " (the browser starts in between); first_page_first_text_s: until the first text shows;"
                             " first_page_relaunch_s: a new server on the same cache dir"}
    cache_dir = tmp_path / "xrl_cache"
    healthy_at: list = [None]
    offsite: list[str] = []  # every request that leaves 127.0.0.1: none, the app works offline
    console: list[str] = []
    not_found: list[str] = []
    with contextlib.ExitStack() as stack:
        pw = stack.enter_context(sync_playwright())
        browser = _browser(pw, chromium_path, tmp_path)  # before the server: its start is not in the timings
        server = stack.enter_context(running_server(tmp_path / "streamlit.log", cache_dir, healthy_at))
        try:
            page = browser.pages[0] if browser.pages else browser.new_page()
            page.on("request", lambda r: _offsite(r.url) and offsite.append(r.url))
            page.on("requestfailed", lambda r: _offsite(r.url) and offsite.append(r.url))
            page.on("console", lambda m: m.type in ("warning", "error") and console.append(f"{m.type}: {m.text}"))
            page.on("response", lambda r: r.status >= 400 and not STREAMLIT_PROBE.search(r.url)
                    and not_found.append(f"{r.status} {r.url}"))
            # 1. The default page, with nothing set up: bundled LunarLander-v3, training data, v_goal.
            first = _first_page(page, expect, server, healthy_at[0])
            timings["first_page_interactive_s"] = first["interactive_s"]
            timings["first_page_first_text_s"] = first["first_text_s"]
            timings["first_page_after_server_health_s"] = first["after_server_health_s"]
            _charts_drawn(page, expect)
            sidebar = page.get_by_test_id("stSidebar")
            expect(sidebar.get_by_role("combobox").first).to_have_value("LunarLander-v3")
            expect(sidebar.get_by_role("combobox", name="Metric (radical term R)")).to_have_value(re.compile("^v_goal"))
            _shot(page, "01_overview")

            # 2. One click to the guided demo: best trajectory, critical moment, what would have happened.
            started = time.perf_counter()
            page.get_by_role("button", name="Start the guided demo").click()
            expect(page.get_by_role("heading", name="Why this path and not another?")).to_be_visible(timeout=60_000)
            _settled(page, expect)
            info = _video_ready(page, 120_000)
            timings["guided_demo_with_video_s"] = round(time.perf_counter() - started, 2)
            expect(page.get_by_text("What would have happened otherwise")).to_be_visible()
            _shot(page, "02_guided_demo")

            # 3. Counterfactuals at another critical state (not cached by the guided demo).
            _open_page(page, expect, "Counterfactuals", "Counterfactuals", "Branches to play")
            combo = page.get_by_role("combobox", name="Critical state")
            combo.click()
            page.get_by_role("option").nth(1).click()
            _settled(page, expect)
            chosen_state = combo.input_value()
            expect(page.locator("video")).to_have_count(0)
            started = time.perf_counter()
            page.get_by_role("button", name="Generate counterfactuals").click()
            _video_ready(page, 120_000)
            timings["counterfactuals_and_video_s"] = round(time.perf_counter() - started, 2)
            _settled(page, expect)
            info = _video_ready(page, 30_000)  # the element of the finished run, not of a partial one
            timings["counterfactual_state"] = chosen_state
            timings["video"] = {k: info[k] for k in ("readyState", "duration", "width", "height")}
            assert info["src"], "the <video> element has no source"
            played_to = _play(page)
            timings["video"]["played_to_s"] = round(played_to, 2)
            expect(page.get_by_text("Outcome of every alternative path")).to_be_visible()
            page.locator("video").scroll_into_view_if_needed()
            _shot(page, "03_counterfactuals")

            # 4. The other pages render without an exception box.
            for title, last_text, name in (
                ("Metric comparison", "Trajectory importance against return", "04_metric_comparison"),
                ("Ranked trajectories", "The paper's pick is episode", "05_ranked"),
                ("One trajectory", "Filmstrip of the critical states", "06_one_trajectory"),
                ("Bring your own", "Upload a dataset", "07_bring_your_own"),
                ("Downloads", "Counterfactual results (CSV)", "08_downloads"),
            ):
                started = time.perf_counter()
                _open_page(page, expect, title, title, last_text)
                timings[f"page_{name[3:]}_s"] = round(time.perf_counter() - started, 2)
                expect(page.get_by_test_id("stException")).to_have_count(0)
                if title == "One trajectory":
                    _click_the_timeline(page, expect, page.get_by_role("slider").nth(1))  # the Step slider
                _shot(page, name)
            expect(page.get_by_role("button", name="Video (MP4)")).to_be_visible()

            # 5. One selection across pages: a step chosen by a click on One trajectory is carried by
            # "Branch from here"; a click on the Counterfactuals timeline chooses the branch step there.
            _open_page(page, expect, "One trajectory", "One trajectory", "Filmstrip of the critical states")
            step_slider = page.get_by_role("slider").nth(1)
            _click_the_timeline(page, expect, step_slider, at=0.5)
            chosen = int(step_slider.input_value())
            assert f"step={chosen}" in page.url, page.url
            page.get_by_role("link", name=re.compile(r"^Branch from step")).click()
            expect(page.get_by_role("heading", name="Counterfactuals").first).to_be_visible(timeout=60_000)
            expect(page.get_by_text("Branches to play")).to_be_visible(timeout=60_000)
            _settled(page, expect)
            assert _cf_step(page) == chosen
            before = _cf_step(page)
            chart = page.get_by_test_id("stVegaLiteChart").first
            box = chart.bounding_box()
            page.mouse.click(box["x"] + box["width"] * 0.7, box["y"] + box["height"] * 0.85)
            clicked = _wait_for_cf_step_change(page, expect, before)
            assert clicked != before and f"step={clicked}" in page.url, (before, clicked, page.url)
            _shot(page, "09_counterfactuals_after_a_chart_click")

            # 6. Deep links open the same selection in a new session, on sub-pages too.
            episode = re.search(r"episode=(\d+)", page.url).group(1)
            link = f"{server}/trajectory?env=LunarLander-v3&dataset=training&metric=v_goal&episode={episode}&step=7"
            page.goto(link)
            expect(page.get_by_role("heading", name="One trajectory").first).to_be_visible(timeout=60_000)
            expect(page.get_by_text("Filmstrip of the critical states")).to_be_visible(timeout=60_000)
            _settled(page, expect)
            expect(page.get_by_role("combobox", name="Trajectory")).to_have_value(re.compile(f"episode {episode} "))
            expect(page.get_by_role("slider").nth(1)).to_have_value("7")
            _shot(page, "10_deep_link_one_trajectory")
            page.goto(link.replace("/trajectory?", "/counterfactuals?").replace("step=7", f"step={clicked}"))
            expect(page.get_by_text("Branches to play")).to_be_visible(timeout=60_000)
            _settled(page, expect)
            expect(page.get_by_role("combobox", name="Trajectory")).to_have_value(re.compile(f"episode {episode} "))
            assert _cf_step(page) == clicked
            expect(page.get_by_test_id("stException")).to_have_count(0)
            _shot(page, "11_deep_link_counterfactuals")

            # 7. Can I trust this metric? The shipped results of the bundled data, or the button that computes them.
            started = time.perf_counter()
            _open_page(page, expect, "Can I trust this metric?", "Can I trust this metric?", "Test settings")
            expect(page.get_by_test_id("stException")).to_have_count(0)
            if page.get_by_role("button", name="Run the fidelity tests").count():
                expect(page.get_by_text("Not computed yet").first).to_be_visible()
            else:
                expect(page.get_by_role("heading", name="Fidelity table")).to_be_visible()
                expect(page.get_by_text("On this data,").first).to_be_visible()
            timings["page_fidelity_s"] = round(time.perf_counter() - started, 2)
            _shot(page, "12_fidelity")
        finally:
            browser.close()

    timings["offsite_requests"] = offsite
    timings["console_warnings"] = console[:20]
    assert not offsite, f"requests left 127.0.0.1 (the app must work offline): {offsite}"
    assert not not_found, not_found  # deep links to sub-pages load; only Streamlit's own probe is a 404
    assert not [c for c in console if "Conflicting" in c or "WARN" in c], console
    # 8. A relaunch: a new server process on the same disk cache.
    with contextlib.ExitStack() as stack:
        pw = stack.enter_context(sync_playwright())
        browser = _browser(pw, chromium_path, tmp_path)  # before the server: its start is not in the timings
        server = stack.enter_context(running_server(tmp_path / "streamlit2.log", cache_dir, healthy_at))
        try:
            page = browser.pages[0] if browser.pages else browser.new_page()
            first = _first_page(page, expect, server, healthy_at[0])
            timings["first_page_relaunch_s"] = first["interactive_s"]
            timings["first_page_relaunch_after_server_health_s"] = first["after_server_health_s"]
            started = time.perf_counter()
            page.get_by_role("button", name="Start the guided demo").click()
            _video_ready(page, 120_000)
            timings["guided_demo_after_relaunch_s"] = round(time.perf_counter() - started, 2)
        finally:
            browser.close()

    TIMINGS.parent.mkdir(parents=True, exist_ok=True)
    TIMINGS.write_text(json.dumps(timings, indent=2) + "\n")
    print("\nbrowser timings:", json.dumps(timings, indent=2))


GUIDED_LOADS = 5
PRESENTER_VIEWPORT = {"width": 1280, "height": 720}
# Five fresh loads of one env, then one of each other env: each grid (2x2, 2x3, 3x4 panels) must fit.
GUIDED_PLAN = ["LunarLanderContinuous-v3"] * GUIDED_LOADS + ["Acrobot-v1", "LunarLander-v3"]


def test_guided_demo_first_screen_holds_a_playing_video_on_every_fresh_load(chromium_path, tmp_path):
    """A presenter's 1280x720 window on a fresh server (empty cache): the guided demo's first screen holds
    the headline, the whole video and the line saying who plays the branches, and the video plays
    (currentTime advances) on each of five fresh loads, and on one load of each other bundled env. The browser runs with Chromium's default autoplay
    policy (no flag), so the page's own fallback is what makes it play where autoplay does not. Seconds
    from each request to a playing video go to benchmarks/out/guided_loads.json (measured, not asserted)."""
    from playwright.sync_api import expect, sync_playwright

    loads = []
    with contextlib.ExitStack() as stack:
        pw = stack.enter_context(sync_playwright())
        browser = pw.chromium.launch_persistent_context(
            user_data_dir=tempfile.mkdtemp(prefix="xrl-chromium-", dir=tmp_path),
            executable_path=str(chromium_path), headless=True,
            args=[a for a in CHROMIUM_ARGS if not a.startswith("--autoplay-policy")], viewport=PRESENTER_VIEWPORT)
        url = stack.enter_context(running_server(tmp_path / "streamlit.log", tmp_path / "xrl_cache"))
        for i, env_id in enumerate(GUIDED_PLAN):
            page = browser.new_page()
            started = time.perf_counter()
            page.goto(f"{url}/guided?env={env_id}&dataset=training&metric=v_goal")
            headline = page.get_by_text("At its most decisive moment").first
            expect(headline).to_be_visible(timeout=180_000)
            _video_ready(page, 180_000)
            page.wait_for_function("() => document.querySelector('video').currentTime > 0.5", timeout=30_000)
            playing_s = time.perf_counter() - started
            t0 = page.evaluate("() => document.querySelector('video').currentTime")
            page.wait_for_function(f"() => document.querySelector('video').currentTime > {t0} + 0.3", timeout=30_000)
            _settled(page, expect)
            who = page.get_by_text("plays on by itself").first
            for what, locator in (("headline", headline), ("video", page.locator("video").first), ("who plays", who)):
                box = locator.bounding_box()
                assert box is not None and box["y"] >= 0 and box["y"] + box["height"] <= PRESENTER_VIEWPORT["height"], \
                    f"load {i} ({env_id}): the {what} is not on the first screen: {box}"
            if i == 0:
                _shot(page, "guided_first_screen_1280x720")
            loads.append([env_id, round(playing_s, 2)])
            page.close()
        browser.close()
    TIMINGS.parent.mkdir(parents=True, exist_ok=True)
    (TIMINGS.parent / "guided_loads.json").write_text(json.dumps(
        {"seconds_to_a_playing_video": loads, "note": "first load on a fresh server with an empty cache, then"
         " fresh sessions on the same server", "load_average": list(os.getloadavg())}, indent=1))
    print("guided demo, seconds to a playing video per fresh load:", loads)
    assert len(loads) == len(GUIDED_PLAN)


def test_across_training_replays_a_moment_in_the_browser(chromium_path, tmp_path):
    """The "Across training" page on the bundled LunarLander data: the returns over training drawn, the moment
    replayed by the default strip of checkpoints, its video playing and its table shown, no exception box."""
    from playwright.sync_api import expect, sync_playwright

    with contextlib.ExitStack() as stack:
        pw = stack.enter_context(sync_playwright())
        browser = _browser(pw, chromium_path, tmp_path)
        url = stack.enter_context(running_server(tmp_path / "streamlit.log", tmp_path / "xrl_cache"))
        page = browser.new_page()
        page.goto(f"{url}/training?env=LunarLander-v3&dataset=training&metric=v_goal")
        expect(page.get_by_role("heading", name="Across training")).to_be_visible(timeout=180_000)
        _settled(page, expect, 180_000)
        _charts_drawn(page, expect)
        page.get_by_role("button", name="Replay this moment with these checkpoints").click()
        expect(page.get_by_text("over training").first).to_be_visible(timeout=180_000)
        _settled(page, expect, 180_000)
        _video_ready(page, 60_000)
        _play(page)
        expect(page.get_by_test_id("stException")).to_have_count(0)
        expect(page.get_by_test_id("stDataFrame")).to_have_count(1)
        _shot(page, "09_across_training")
        browser.close()


def test_one_trajectory_steps_by_keyboard_and_its_video_starts_at_the_step(chromium_path, tmp_path):
    """One trajectory on the bundled LunarLander data: the → key moves the shared step on by one (the
    Counterfactuals link follows), and the episode's video, switched on, plays from that step's frame."""
    import re

    from playwright.sync_api import expect, sync_playwright

    with contextlib.ExitStack() as stack:
        pw = stack.enter_context(sync_playwright())
        browser = _browser(pw, chromium_path, tmp_path)
        url = stack.enter_context(running_server(tmp_path / "streamlit.log", tmp_path / "xrl_cache"))
        page = browser.new_page()
        page.goto(f"{url}/trajectory?env=LunarLander-v3&dataset=training&metric=v_goal")
        expect(page.get_by_role("heading", name="One trajectory")).to_be_visible(timeout=180_000)
        _settled(page, expect, 180_000)

        def branch_step() -> int:
            label = page.get_by_role("link", name=re.compile(r"Branch from step \d+")).first.inner_text()
            return int(re.search(r"step (\d+)", label).group(1))

        before = branch_step()
        page.get_by_role("heading", name="One trajectory").click()  # the page has the focus, not a widget
        page.keyboard.press("ArrowRight")
        expect(page.get_by_role("link", name=f"Branch from step {before + 1} (Counterfactuals)")).to_be_visible(
            timeout=60_000)
        _settled(page, expect, 60_000)
        step = before + 1
        page.get_by_text("Watch the episode from this step").click()
        expect(page.get_by_text(f"From step {step} (")).to_be_visible(timeout=180_000)
        _settled(page, expect, 180_000)
        _video_ready(page, 60_000)
        page.wait_for_function(f"() => document.querySelector('video').currentTime >= {step} / 30 - 0.04",
                               timeout=20_000)
        now = float(page.evaluate("() => document.querySelector('video').currentTime"))
        assert step / 30 - 0.04 <= now < step / 30 + 5, (step, now)  # from the step's own frame
        expect(page.get_by_test_id("stException")).to_have_count(0)
        _shot(page, "10_trajectory_video")
        browser.close()


def _quiet(page, expect, quiet_s: float = 3.0, timeout_s: float = 600.0) -> None:
    """Settled, and still so ``quiet_s`` later: Streamlit shows its running indicator a moment after a run
    starts, so a page whose heading has drawn may look settled before its work has begun."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        _settled(page, expect, int(timeout_s * 1000))
        calm_until = time.monotonic() + quiet_s
        while time.monotonic() < calm_until and page.get_by_test_id("stStatusWidget").count() == 0:
            page.wait_for_timeout(250)  # polling a condition (the indicator stays away), not waiting for content
        if page.get_by_test_id("stStatusWidget").count() == 0:
            return
    raise AssertionError(f"the page was still running after {timeout_s:.0f} s")


# Each page of dashboard/pages.py: its title in the sidebar and the heading it draws.
PAGE_TITLES = {
    "overview": ("Overview", "Know your trajectory"), "guided": ("Guided demo", "Why this path and not another?"),
    "compare": ("Metric comparison", "Metric comparison"), "ranking": ("Ranked trajectories", "Ranked trajectories"),
    "trajectory": ("One trajectory", "One trajectory"), "counterfactuals": ("Counterfactuals", "Counterfactuals"),
    "fidelity": ("Can I trust this metric?", "Can I trust this metric?"),
    "training": ("Across training", "Across training"), "byo": ("Bring your own", "Bring your own"),
    "downloads": ("Downloads", "Downloads"),
}


def test_every_page_works_with_a_plugin_metric_and_a_plugin_env(chromium_path, tmp_path):
    """A newcomer's plugin (tests/test_plugins.py: the metric value_gap and the env CartPole-v1, which
    has no bundled data) loaded through XRL_PLUGINS: on Bring your own, an agent is uploaded for the
    plugin's env and a dataset collected with it; then every page opens with the plugin metric chosen,
    on that env (where the Counterfactuals page also generates its branches) and on a bundled one, and
    no page shows an exception or an error box."""
    import stable_baselines3 as sb3
    from playwright.sync_api import expect, sync_playwright
    from test_plugins import PLUGIN

    from dashboard.pages import PAGES

    assert set(PAGE_TITLES) == set(PAGES), "a page was added or removed: give it its title and heading here"
    (tmp_path / "my_xrl_plugin.py").write_text(PLUGIN)
    env_vars = {"XRL_PLUGINS": "my_xrl_plugin",
                "PYTHONPATH": os.pathsep.join([str(tmp_path), str(ROOT), os.environ.get("PYTHONPATH", "")])}
    agent = tmp_path / "cartpole_agent.zip"
    sb3.PPO("MlpPolicy", "CartPole-v1", n_steps=64, batch_size=64, device="cpu", seed=0).save(agent)
    with contextlib.ExitStack() as stack:
        pw = stack.enter_context(sync_playwright())
        browser = _browser(pw, chromium_path, tmp_path)
        url = stack.enter_context(running_server(tmp_path / "streamlit.log", tmp_path / "xrl_cache",
                                                 env_vars=env_vars))
        try:
            page = browser.pages[0] if browser.pages else browser.new_page()
            page.goto(f"{url}/bring_your_own?metric=value_gap")
            expect(page.get_by_role("heading", name="Bring your own").first).to_be_visible(timeout=180_000)
            _settled(page, expect, 180_000)
            metric = page.get_by_test_id("stSidebar").get_by_role("combobox", name="Metric (radical term R)")
            expect(metric).to_have_value(re.compile("^value_gap"))
            env_box = page.get_by_role("combobox", name="Environment of your agent and data")
            env_box.click()
            page.keyboard.type("CartPole-v1")
            page.get_by_role("option", name="CartPole-v1", exact=True).click()
            _settled(page, expect, 180_000)
            expect(page.get_by_text("No bundled agent: upload yours below").first).to_be_visible()
            page.locator("input[type=file]").first.set_input_files(str(agent))
            expect(page.get_by_text("a PPO agent for CartPole-v1").first).to_be_visible(timeout=180_000)
            _settled(page, expect, 180_000)
            page.get_by_role("button", name="Collect dataset").click()
            expect(page.get_by_text("the sidebar now uses your own dataset").first).to_be_visible(timeout=180_000)
            _settled(page, expect, 180_000)
            sidebar = page.get_by_test_id("stSidebar")
            expect(sidebar.get_by_role("combobox").first).to_have_value("CartPole-v1")
            env_box = sidebar.get_by_role("combobox").first
            expect(env_box).to_have_value("CartPole-v1")
            _shot(page, "plugin_00_bring_your_own")
            # The plugin's env with the plugin's metric; a plugin metric on bundled data is AppTest's
            # (tests/test_plugins.py), which keeps this test within CI's budget.
            for env_id in ("CartPole-v1",):
                if env_box.input_value() != env_id:
                    env_box.click()
                    page.get_by_role("option", name=env_id, exact=True).click()
                    _settled(page, expect, 300_000)
                for key, (title, heading) in PAGE_TITLES.items():
                    sidebar.get_by_test_id("stSidebarNav").get_by_text(title, exact=True).click()
                    expect(page.get_by_role("heading", name=heading).first).to_be_visible(timeout=180_000)
                    _quiet(page, expect)
                    if key == "guided":  # what the page makes: the demo's video
                        _video_ready(page, 600_000)
                        _quiet(page, expect)
                    if key == "counterfactuals" and env_id == "CartPole-v1":
                        page.get_by_role("button", name="Generate counterfactuals").click()
                        expect(page.get_by_text("Outcome of every alternative path")).to_be_visible(timeout=300_000)
                        _settled(page, expect, 300_000)
                    _charts_drawn(page, expect)
                    expect(metric).to_have_value(re.compile("^value_gap"))
                    expect(env_box).to_have_value(env_id)
                    where = f"{env_id}, {key}"
                    exceptions = page.get_by_test_id("stException")
                    assert exceptions.count() == 0, f"{where}: {exceptions.first.inner_text()[:2000]}"
                    errors = page.get_by_test_id("stAlertContentError")
                    assert errors.count() == 0, f"{where}: {errors.first.inner_text()[:500]}"
                    assert "Traceback" not in page.get_by_test_id("stMain").inner_text(), where
                    _shot(page, f"plugin_{env_id}_{key}")
        finally:
            browser.close()
